"""examples/python/lerobot_groot.py runs and shows acg giving LeRobot's GR00T head's actions.

It needs torch, diffusers and transformers at LeRobot 0.4.4's pins and the LeRobot 0.4.4 sources,
which .ci/run installs into a venv of their own (examples/python/requirements-lerobot.txt, plus
acg) and names in ACG_LEROBOT_PYTHON."""

import os
import subprocess

import pytest

from conftest import ROOT

EXAMPLE = ROOT / "examples" / "python" / "lerobot_groot.py"
PYTHON = os.environ.get("ACG_LEROBOT_PYTHON")

needs_lerobot_venv = pytest.mark.skipif(
    not PYTHON, reason="ACG_LEROBOT_PYTHON is not set (.ci/run sets it to its LeRobot venv's python)"
)


def run(variant):
    r = subprocess.run([PYTHON, str(EXAMPLE), "--variant", variant], capture_output=True, text=True, timeout=600)
    print(r.stdout)
    print(r.stderr)
    return r


@needs_lerobot_venv
def test_the_example_matches_lerobots_get_action_on_an_n1_equivalent_head():
    r = run("n1")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    match = [l for l in lines if "relative L2" in l]
    assert len(match) == 2, r.stdout
    assert all(" OK" in l for l in match) and "MISMATCH" not in r.stdout, r.stdout
    assert "use_vlln=False, num_target_vision_tokens=0" in r.stdout
    assert "ACG (s = 3.0" in r.stdout


@needs_lerobot_venv
def test_the_example_on_lerobots_n1_5_head():
    r = run("n1.5")
    assert r.returncode == 0, r.stdout + r.stderr
    match = [l for l in r.stdout.splitlines() if "relative L2" in l]
    assert len(match) == 2, r.stdout
    assert all(" OK" in l for l in match) and "MISMATCH" not in r.stdout, r.stdout
    assert "use_vlln=True, num_target_vision_tokens=4" in r.stdout
    assert "ACG (s = 3.0" in r.stdout
