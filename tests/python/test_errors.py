"""Every engine error is a Python exception of its class (mapped by the acg::Error variant) with
the CLI's message: ValueError for bad input, OSError for files, RuntimeError for the device."""

import json
import os
import shutil
import subprocess

import acg
import numpy as np
import pytest

from conftest import FIXTURES, ROOT


@pytest.fixture(scope="module")
def policy():
    return acg.Policy(FIXTURES / "f32")


def cli_error(args):
    """The CLI's one-line error for the same request, without its `acg: ` prefix (None when no CLI
    binary has been built)."""
    exe = ROOT / "target" / "release" / "acg"
    if not exe.exists():
        return None
    out = subprocess.run([str(exe), *args], capture_output=True, text=True)
    assert out.returncode != 0
    return out.stderr.strip().removeprefix("acg: ")


# ---------------------------------------------------------------- ValueError: bad input


def test_bad_observation_is_value_error_with_the_cli_message(policy, obs_b1, tmp_path):
    vl, state, ids = obs_b1
    with pytest.raises(ValueError) as e:
        policy.sample(vl, state, np.array([9]))
    msg = str(e.value)
    assert msg == "observation: embodiment_id[0] = 9 is out of range: the model has 4 embodiments (0..3)"
    # The CLI says the same for the same observation.
    from safetensors.numpy import save_file

    obs = tmp_path / "obs.safetensors"
    save_file({"vl_embeds": vl, "state": state, "embodiment_id": np.array([9], np.int64)}, str(obs))
    cli = cli_error(["sample", "--model", str(FIXTURES / "f32"), "--input", str(obs), "--out",
                     str(tmp_path / "out.safetensors"), "--device", "cpu"])
    if cli is not None:
        assert cli == msg


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"guidance": "bogus"}, "unknown guidance `bogus`"),
        ({"blocks": [8]}, "perturbed block 8 is a cross-attention block"),
        ({"blocks": [99]}, "perturbed block 99 is out of range"),
        ({"blocks": [-1]}, "perturbed block -1 is not a non-negative integer"),
        ({"scale": float("nan")}, "scale must be finite"),
        ({"steps": 0}, "steps must be at least 1, found 0"),
        ({"steps": -2}, "steps must be a non-negative integer"),
        ({"guidance": "vanilla", "scale": 2.0}, "`scale` does not apply to guidance `vanilla`"),
        ({"guidance": "acg", "sigma": 0.5}, "`sigma` does not apply to guidance `acg`"),
        ({"guidance": "acg", "n": 3}, "`n` does not apply to guidance `acg`"),
        ({"guidance": "cfg"}, "`cfg` needs unconditional VL tokens"),
        ({"guidance": "ensemble", "n": 0}, "ensemble n must be in 1..=64, found 0"),
        ({"seed": 1, "noise": np.zeros((1, 16, 8), np.float32)}, "give noise or seed, not both"),
        ({"noise": np.zeros((1, 8, 16), np.float32)}, r"noise: shape \(1, 8, 16\) does not fit"),
        ({"noise": np.full((1, 16, 8), np.nan, np.float32)}, "noise has a non-finite value"),
        ({"seed": -1}, "seed must be a non-negative integer"),
        ({"prior_offset": 3}, "prior_offset and prior_beta need a prior"),
        ({"prior": np.zeros((1, 16, 8), np.float32), "prior_offset": 16}, r"prior offset h = 16 must be below the horizon T = 16"),
        ({"prior": np.zeros((1, 16, 8), np.float32), "prior_beta": -1.0}, "prior beta must be a finite non-negative number"),
        ({"prior": np.zeros((2, 16, 8), np.float32)}, r"prior: shape \(2, 16, 8\) must be the previous chunk"),
        ({"image_mask": np.ones((1, 7), bool)}, "image_mask is read by the GR00T-N1.6/N1.7 AlternateVLDiT heads only; this is a GR00T-N1 head"),
        ({"vl_attention_mask": np.array([[1, 1, 0, 1, 1, 1, 1]])}, "marks token 2 of item 0 as padding"),
        ({"vl_attention_mask": np.ones((7, 1), bool)}, r"vl_attention_mask: expected shape \[B, S\]"),
    ],
)
def test_bad_arguments_are_value_errors(policy, obs_b1, kwargs, match):
    with pytest.raises(ValueError, match=match):
        policy.sample(*obs_b1, **kwargs)


def test_an_all_true_mask_is_accepted(policy, obs_b1):
    a = policy.sample(*obs_b1, vl_attention_mask=np.ones((1, 7), np.uint8))
    np.testing.assert_array_equal(a, policy.sample(*obs_b1))


@pytest.mark.parametrize(
    "which,value,match",
    [
        ("vl", np.zeros((7, 64), np.float32), r"vl_embeds: expected 3 dimensions \[B, S, D\], found shape \(7, 64\)"),
        ("vl", np.zeros((1, 7, 64), np.int64), "vl_embeds must be a float array, found dtype int64"),
        ("vl", np.zeros((1, 7, 32), np.float32), r"vl_embeds width is 32, the GR00T-N1 head expects 64 \(the width of its cross-attention K/V inputs\)"),
        ("vl", np.full((1, 7, 64), np.inf, np.float32), "vl_embeds has a non-finite value inf at flat index 0"),
        ("state", np.zeros((1, 13), np.float32), "state has 13 dims, wider than the model's max_state_dim 12"),
        ("state", np.zeros((2, 10), np.float32), r"state holds 20 values, expected \[B = 1, 10\]"),
        ("ids", np.array([0.0]), "embodiment_id must be an integer array, found dtype float64"),
        ("ids", np.array(0), r"embodiment_id: expected 1 dimension \[B\], found shape \(\)"),
        ("vl", "not an array", "vl_embeds must be a float array"),
    ],
)
def test_bad_input_arrays_are_value_errors(policy, obs_b1, which, value, match):
    vl, state, ids = obs_b1
    args = {"vl": vl, "state": state, "ids": ids}
    args[which] = value
    with pytest.raises(ValueError, match=match):
        policy.sample(args["vl"], args["state"], args["ids"])


def test_bad_checkpoint_contents_are_value_errors(tmp_path):
    for f in (FIXTURES / "f32").iterdir():
        shutil.copy(f, tmp_path / f.name)
    (tmp_path / "config.json").write_text("{ not json")
    with pytest.raises(ValueError, match="config.json: unreadable JSON"):
        acg.Policy(tmp_path)
    cfg = json.loads((FIXTURES / "f32" / "config.json").read_text())
    del cfg["action_head_cfg"]["action_dim"]
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="missing key `action_head_cfg.action_dim`"):
        acg.Policy(tmp_path)


def test_bad_device_and_precision_are_value_errors():
    with pytest.raises(ValueError, match="unknown device `tpu`"):
        acg.Policy(FIXTURES / "f32", device="tpu")
    with pytest.raises(ValueError, match="unknown precision `f8`"):
        acg.Policy(FIXTURES / "f32", precision="f8")
    with pytest.raises(ValueError, match="precision f16 is the GPU backend's 16-bit format"):
        acg.Policy(FIXTURES / "f32", device="cpu", precision="f16")
    with pytest.raises(ValueError, match="precision bf16 is the CPU backend's 16-bit format"):
        acg.Policy(FIXTURES / "f32", device="gpu", precision="bf16")


# ---------------------------------------------------------------- OSError: files


def test_unreadable_files_are_os_errors(tmp_path):
    (tmp_path / "model.safetensors").write_bytes(b"")
    with pytest.raises(OSError) as e:
        acg.Policy(tmp_path)  # no config.json
    assert isinstance(e.value, FileNotFoundError)
    assert str(e.value).startswith(str(tmp_path / "config.json") + ": ")
    assert not isinstance(e.value, ValueError)


def test_a_missing_folder_names_itself():
    # A missing folder is a file error: FileNotFoundError (an OSError), as the README promises.
    with pytest.raises(FileNotFoundError, match="does not exist: not a checkpoint folder") as e:
        acg.Policy(FIXTURES / "no-such-model")
    assert not isinstance(e.value, ValueError)


def test_a_file_instead_of_a_folder_is_bad_input(tmp_path):
    f = tmp_path / "model.safetensors"
    f.write_bytes(b"")
    with pytest.raises(ValueError, match="not a checkpoint folder"):
        acg.Policy(f)


# ---------------------------------------------------------------- RuntimeError: the device


def test_a_missing_gpu_is_a_runtime_error(monkeypatch):
    # No adapter has this name: the GPU backend reports it as a device error.
    monkeypatch.setenv("WGPU_ADAPTER_NAME", "no-such-adapter-acg-test")
    monkeypatch.setenv("XDG_RUNTIME_DIR", os.environ.get("XDG_RUNTIME_DIR", "/tmp"))
    with pytest.raises(RuntimeError) as e:
        acg.Policy(FIXTURES / "f32", device="gpu")
    assert str(e.value).startswith("GPU: ")
    assert "no-such-adapter-acg-test" in str(e.value)
