"""The committed Meta-World models (assets/metaworld-gr00t-n15, assets/metaworld-smolvla) load in
acg and reproduce their trainer's PyTorch sampler: check.safetensors holds held-out inputs (the
normalised state, the task row), the noise, and the actions of tools/train_metaworld.py's sampler
(LeRobot 0.4.4's modules) for vanilla, ACG (s = 3, the model's default blocks), incoherent and CFG.
The engine's inputs are built by acg.metaworld.models from the model's task embedding, as the
harness builds them, so the SmolVLA case also checks the numpy prefix against the trainer's."""

import pathlib

import numpy as np
import pytest
from safetensors.numpy import load_file

from acg.metaworld.models import MetaworldModel

ROOT = pathlib.Path(__file__).resolve().parents[2]
MODELS = ["metaworld-gr00t-n15", "metaworld-smolvla"]
TOL = 1e-4


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("guidance", ["vanilla", "acg", "incoherent", "cfg"])
def test_engine_matches_trainer(name, guidance):
    d = ROOT / "assets" / name
    m = MetaworldModel(str(d))
    chk = load_file(str(d / "check.safetensors"))
    blocks = [int(b) for b in chk["blocks"]]
    assert blocks == m.default_blocks
    kw = {}
    if guidance == "acg":
        kw = dict(scale=float(chk["scale"][0]), blocks=blocks)
    elif guidance == "incoherent":
        kw = dict(blocks=blocks)
    elif guidance == "cfg":
        kw = dict(scale=float(chk["scale"][0]))
    want = chk[f"actions_{guidance}"]
    for i in range(want.shape[0]):
        got = m.sample_state(chk["state"][i], int(chk["task_index"][i]), guidance, noise=chk["noise"][i], **kw)
        rel = np.linalg.norm(got - want[i]) / np.linalg.norm(want[i])
        assert rel <= TOL, f"{name} {guidance} item {i}: rel L2 {rel:.2e}"
        assert np.abs(got - want[i]).max() <= TOL * max(1.0, np.abs(want[i]).max())
