"""tools/lerobot_prefix_obs.py on the committed tiny fixture policies: the OBS tensors it writes
equal the ones tools/make_vla_fixtures.py captured, and replaying them through the upstream
denoise loop gives the fixture's expected actions.

    /work/pyenv-lerobot/bin/python -m pytest tests/python -k smolvla
    /work/pyenv-openpi/bin/python  -m pytest tests/python -k "pi0 or pi05"

π0/π0.5 need the openpi-patched transformers (tools/setup_openpi_env.sh); in another venv their
tests are reported as skipped, with the reason; so are SmolVLA's under transformers < 4.57.1
(LeRobot's pin; the SmolVLM prefix differs under 4.53.2).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

# The engine's own Python tests (.ci/run) run in a venv without torch: there this module is
# reported as skipped, with this reason.
torch = pytest.importorskip("torch", reason="the LeRobot prefix-OBS helper test needs torch (run it in /work/pyenv-lerobot)")
from safetensors.torch import load_file  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tools"))
import lerobot_prefix_obs as po  # noqa: E402
import lerobot_vla as lv  # noqa: E402

FIX = ROOT / "tests" / "fixtures"
# The fixtures' K/V were captured by the same LeRobot code on another CPU (AVX-512); PyTorch's f32
# kernels round differently per instruction set, which after the VLM's layers shows up as max |diff|
# of about 2e-6 on values of order 1 (measured on an AVX2-only AMD EPYC).
KV_TOL = 1e-5


def _needs_family(family):
    if family == "smolvla":
        import transformers
        from packaging.version import Version
        if Version(transformers.__version__.split("+")[0]) < Version("4.57.1"):
            pytest.skip(f"smolvla needs transformers >= 4.57.1 (found {transformers.__version__})")
        return
    try:
        from transformers.models.siglip import check
        ok = check.check_whether_transformers_replace_is_installed_correctly()
    except ImportError:
        ok = False
    if not ok:
        pytest.skip(f"{family} needs the openpi-patched transformers (tools/setup_openpi_env.sh)")


def _batches(family):
    raw = load_file(str(FIX / family / "prefix_batch.safetensors"))
    out = {"batch": {}, "uncond": {}}
    for k, v in raw.items():
        which, key = k.split(".", 1)
        if key.endswith("attention_mask") or key.endswith("padding_mask"):
            v = v.bool()
        out[which][key] = v
    return out["batch"], out["uncond"]


def _case(family, name):
    t = load_file(str(FIX / family / "cases.safetensors"))
    cases = {c["name"]: c for c in json.loads((FIX / family / "cases.json").read_text())}
    return cases[name], {k.split(".", 1)[1]: v for k, v in t.items() if k.split(".", 1)[0] == name}


@pytest.mark.parametrize("family", ["smolvla", "pi0", "pi05"])
@pytest.mark.parametrize("model", ["f32", "bf16"])
def test_prefix_obs_matches_fixture(family, model, tmp_path):
    _needs_family(family)
    torch.set_num_threads(1)
    _, policy = lv.load_policy(FIX / family / model)
    batch, uncond = _batches(family)
    case_name = "vanilla_b2" if model == "f32" else "bf16_vanilla_b2"
    case, want = _case(family, case_name)
    out = tmp_path / "obs.safetensors"
    po.write_prefix_obs(policy, batch, out, uncond_batch=uncond if model == "f32" else None)
    got = load_file(str(out))
    expect_keys = {"prefix_keys", "prefix_values", "prefix_mask"}
    if family == "pi0":
        expect_keys.add("state")
    if model == "f32":
        expect_keys |= {"prefix_keys_uncond", "prefix_values_uncond", "prefix_mask_uncond"}
    assert set(got) == expect_keys
    L, B, P, kvh, hd = want["prefix_keys"].shape
    assert got["prefix_keys"].dtype == torch.float32 and got["prefix_mask"].dtype == torch.uint8
    assert tuple(got["prefix_keys"].shape) == (L, B, P, kvh, hd) == tuple(got["prefix_values"].shape)
    assert tuple(got["prefix_mask"].shape) == (B, P)
    for k in ("prefix_keys", "prefix_values"):
        diff = (got[k] - want[k]).abs().max().item()
        assert diff <= KV_TOL, f"{k}: max |diff| {diff}"
    assert torch.equal(got["prefix_mask"], want["prefix_mask"])
    assert not bool(got["prefix_mask"].all()), "the fixture batch has padding"
    if family == "pi0":
        sd = want["state"].shape[1]
        assert torch.equal(got["state"][:, :sd], want["state"])
        assert bool((got["state"][:, sd:] == 0).all())
    if model == "f32":
        _, cfg_want = _case(family, "cfg_b2_s3")
        for k in ("prefix_keys_uncond", "prefix_values_uncond"):
            assert (got[k] - cfg_want[k]).abs().max().item() <= KV_TOL
        assert torch.equal(got["prefix_mask_uncond"], cfg_want["prefix_mask_uncond"])
    # The written OBS drives the upstream denoise loop to the fixture's expected actions.
    obs = lv.Obs(got["prefix_keys"], got["prefix_values"], got["prefix_mask"], got.get("state"))
    acts = lv.sample(policy, family, obs, want["noise"], case["steps"])
    diff = (acts - want["actions"]).abs().max().item()
    assert diff <= 1e-5, f"actions: max |diff| {diff}"


def test_cli_smolvla(tmp_path):
    """The CLI on a saved fixture policy (stub loader), batch file in LeRobot's key names."""
    _needs_family("smolvla")
    from safetensors.torch import save_file
    batch, _ = _batches("smolvla")
    bf = tmp_path / "batch.safetensors"
    save_file({k: (v.to(torch.uint8) if v.dtype == torch.bool else v).contiguous() for k, v in batch.items()}, str(bf))
    out = tmp_path / "obs.safetensors"
    r = subprocess.run([sys.executable, str(ROOT / "tools" / "lerobot_prefix_obs.py"), "--policy",
                        str(FIX / "smolvla" / "f32"), "--batch", str(bf), "--out", str(out), "--stub-lerobot"],
                       capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    assert "prefix_keys: float32 [4, 2, 15, 2, 16]" in r.stdout
    _, want = _case("smolvla", "vanilla_b2")
    got = load_file(str(out))
    assert (got["prefix_keys"] - want["prefix_keys"]).abs().max().item() <= KV_TOL


def test_rejects_unprepared_batch():
    _needs_family("smolvla")
    _, policy = lv.load_policy(FIX / "smolvla" / "f32")
    batch, _ = _batches("smolvla")
    del batch["observation.language.tokens"]
    with pytest.raises(KeyError, match="observation.language.tokens"):
        po.prefix_obs(policy, batch)


def _acg_binary():
    """The engine's CLI (`cargo build --release`, or ACG_BIN)."""
    exe = Path(os.environ.get("ACG_BIN", ROOT / "target" / "release" / "acg"))
    if not exe.is_file():
        pytest.skip(f"the acg binary is not built ({exe}; run `cargo build --release` or set ACG_BIN)")
    return exe


@pytest.mark.parametrize("family", ["smolvla", "pi0", "pi05"])
@pytest.mark.parametrize("guidance", ["vanilla", "cfg"])
def test_engine_samples_the_helper_obs_to_the_golden_actions(family, guidance, tmp_path):
    """The OBS file the helper writes loads through the engine (`acg sample`, i.e.
    Observation::from_file) and samples to the fixture's expected actions (LeRobot's)."""
    _needs_family(family)
    exe = _acg_binary()
    from safetensors.torch import save_file
    torch.set_num_threads(1)
    _, policy = lv.load_policy(FIX / family / "f32")
    batch, uncond = _batches(family)
    obs = tmp_path / "obs.safetensors"
    # cfg reads the unconditional prefix; `acg sample` refuses one that another guidance would ignore.
    po.write_prefix_obs(policy, batch, obs, uncond_batch=uncond if guidance == "cfg" else None)
    name = "vanilla_b2" if guidance == "vanilla" else "cfg_b2_s3"
    case, want = _case(family, name)
    noise = tmp_path / "noise.safetensors"
    save_file({"noise": want["noise"].contiguous()}, str(noise))
    out = tmp_path / "actions.safetensors"
    args = [str(exe), "sample", "--model", str(FIX / family / "f32"), "--input", str(obs), "--noise", str(noise),
            "--out", str(out), "--guidance", guidance, "--device", "cpu"]
    if guidance != "vanilla":  # a parameter the kind does not use is an error
        args += ["--scale", str(case["scale"])]
    r = subprocess.run(args, capture_output=True, text=True, env={**os.environ, "XDG_RUNTIME_DIR": str(tmp_path)})
    assert r.returncode == 0, r.stderr
    got = load_file(str(out))["actions"]
    rel = ((got - want["actions"]).norm() / want["actions"].norm()).item()
    assert rel <= 1e-4, f"{family} {guidance}: engine vs LeRobot rel L2 {rel:.2e}"
