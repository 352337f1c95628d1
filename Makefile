# make demo : set up .venv (pinned) and run the main job on the embedded model
# make test : set up .venv (pinned, with test tools), run ruff and mypy, and the whole suite
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# tf2_msgs (the /tf message) has no wheel: built from the rosidl wheels into the venv
TF2_MSGS := $(VENV)/.tf2_msgs

.PHONY: demo test venv clean

$(STAMP): requirements.txt requirements-train.txt requirements-eval.txt requirements-peers.txt requirements-test.txt \
		constraints.txt setup.py setup.cfg package.xml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q pip==26.3
	$(PY) -m pip install -q -r requirements.txt -r requirements-test.txt -c constraints.txt
	# the peers without their declared dependencies (why: requirements-peers.txt)
	$(PY) -m pip install -q --no-deps -r requirements-peers.txt -c constraints.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

$(TF2_MSGS): $(STAMP) requirements-interfaces.txt scripts/build_tf2_msgs.sh $(wildcard scripts/tf2_msgs/* scripts/tf2_msgs/msg/*)
	bash scripts/build_tf2_msgs.sh $(VENV)
	touch $(TF2_MSGS)

venv: $(STAMP) $(TF2_MSGS)

demo: $(STAMP) $(TF2_MSGS)
	$(PY) -m stfm_ros.demo --out out/demo

# lint and import order (ruff.toml), the type check of stfm_core (mypy.ini), then the suite
test: $(STAMP) $(TF2_MSGS)
	$(PY) -m ruff check .
	$(PY) -m mypy
	$(PY) -m pytest test -q -p no:cacheprovider

clean:
	rm -rf $(VENV) build install log out
