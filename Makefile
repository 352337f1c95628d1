# make demo : set up .venv (pinned) and run the main job on the embedded model
# make test : set up .venv (pinned, with test tools) and run the whole suite
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test venv clean

$(STAMP): requirements.txt requirements-test.txt constraints.txt setup.py setup.cfg package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q pip==26.3
	$(PY) -m pip install -q -r requirements.txt -r requirements-test.txt -c constraints.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(PY) -m stfm_ros.demo --out out/demo

test: $(STAMP)
	$(PY) -m pytest test -q -p no:cacheprovider

clean:
	rm -rf $(VENV) build install log out
