"""The Meta-World harness through the installed package (`pip install .[metaworld]`): one task,
2 episodes, vanilla and ACG on each committed model, and its bad-input lines."""

import json
import os
import pathlib
import shutil
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
GR00T = ROOT / "assets" / "metaworld-gr00t-n15"
SMOLVLA = ROOT / "assets" / "metaworld-smolvla"
FIELDS = ("task", "method", "seed", "episodes", "success_rate", "jerk_rms", "atv", "ms_per_chunk")


def harness(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "acg.metaworld", "eval", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


@pytest.mark.parametrize("model", [GR00T, SMOLVLA], ids=["gr00t", "smolvla"])
def test_smoke(model, tmp_path):
    out = tmp_path / "r.jsonl"
    r = harness("--model", model, "--tasks", "button-press-v3", "--methods", "vanilla,acg", "--episodes", 2,
                "--seeds", 1, "--first-seed", 0, "--max-steps", 150, "--json", out, "--no-progress")
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [(x["task"], x["method"], x["seed"]) for x in rows] == [("button-press-v3", "vanilla", 0),
                                                                  ("button-press-v3", "acg", 0)]
    for x in rows:
        for k in FIELDS:
            assert k in x, k
        assert x["episodes"] == 2
        assert x["success_rate"] in (0.0, 0.5, 1.0)
        assert x["jerk_rms"] > 0 and x["atv"] > 0 and x["ms_per_chunk"] > 0
    assert rows[1]["scale"] == 3.0
    assert "per difficulty group" in r.stdout and "button-press-v3" in r.stdout


def one_line_error(r, *needles):
    assert r.returncode == 1, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def test_unknown_task():
    one_line_error(harness("--model", GR00T, "--tasks", "button-press-v3,button-pres-v3"),
                   "unknown task 'button-pres-v3'")


@pytest.mark.parametrize("k", [0, 17, -1])
def test_execute_outside_horizon(k):
    one_line_error(harness("--model", GR00T, "--tasks", "reach-v3", "--execute", k), f"--execute {k}", "1..16")


def test_selfgad_needs_receding_horizon():
    one_line_error(harness("--model", GR00T, "--tasks", "reach-v3", "--methods", "selfgad"), "--execute K < T")


def test_model_state_size_mismatch(tmp_path):
    d = tmp_path / "m"
    shutil.copytree(GR00T, d)
    meta = json.loads((d / "metaworld.json").read_text())
    meta["state_dim"] = 18
    (d / "metaworld.json").write_text(json.dumps(meta))
    one_line_error(harness("--model", d, "--tasks", "reach-v3"), "state is 18-d", "39-d")


def test_model_action_size_mismatch(tmp_path):
    # the press demo model (8 action dims) with this model's side files
    d = tmp_path / "m"
    shutil.copytree(ROOT / "assets" / "demo-model", d)
    for f in ("metaworld.json", "metaworld.safetensors"):
        shutil.copy(GR00T / f, d / f)
    one_line_error(harness("--model", d, "--tasks", "reach-v3"), "action_dim is 8", "4-d")


def test_not_a_metaworld_model():
    one_line_error(harness("--model", ROOT / "assets" / "demo-model", "--tasks", "reach-v3"), "no metaworld.json")


def test_tune_seeds_must_be_held_out():
    one_line_error(harness("--model", GR00T, "--tasks", "reach-v3", "--methods", "acg-tuned", "--seeds", 3,
                           "--first-seed", 899), "overlap")
