"""The README's "setting parameters at runtime without ros2cli" example works from the venv.

The python block after the README's ``set-parameters-example`` marker runs as written, in its own
process, against a live matcher_node (root namespace, the session's isolated DDS domain), and the
node then holds the values it set.
"""

from __future__ import annotations

import re
import subprocess
import sys
from typing import Iterator

import pytest
from conftest import REPO, matcher_node_process

from stfm_ros.peer import NodePeer

TIMEOUT = 60.0


def readme_example() -> str:
    text = (REPO / "README.md").read_text()
    found = re.search(r"<!-- set-parameters-example[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert found, "README.md has no set-parameters-example block"
    return found.group(1)


@pytest.fixture(scope="module")
def peer(spawn, rclpy_context) -> Iterator[NodePeer]:
    peer = NodePeer(rclpy_context, "", node_name="stfm_readme_peer")
    with matcher_node_process(spawn, "/", ["-p", "weights:=sift"], peer, lambda: peer.wait(
            lambda: peer.params.wait_for_services(timeout_sec=0.0), "the node's parameter services", TIMEOUT)):
        yield peer


def test_the_readme_set_parameters_example_sets_them(peer):
    assert peer.get("match_threshold", TIMEOUT) != 0.3
    result = subprocess.run([sys.executable, "-c", readme_example()], cwd=REPO, capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["set", "set"], result.stdout
    assert peer.get("match_threshold", TIMEOUT) == 0.3 and peer.get("sync_slop", TIMEOUT) == 0.03
