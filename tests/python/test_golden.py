"""The golden cases through the Python API: same actions as the PyTorch reference (≤ 1e-4
relative L2), for every checkpoint dtype and guidance the fixtures hold."""

import acg
import numpy as np
import pytest

from conftest import FIXTURES, load_cases, rel_l2, sample_kwargs

TOL = 1e-4

CASES = load_cases("cases") + load_cases("prior") + [
    # WNG's cases fix the noise added inside the blocks, which the Python API does not take (it is
    # drawn from the seed): they are checked by the Rust tests (tests/baselines.rs) only.
    (c, t)
    for c, t in load_cases("baselines")
    if c["guidance"] != "wng"
]

_policies = {}


def policy(model):
    if model not in _policies:
        _policies[model] = acg.Policy(FIXTURES / model)
    return _policies[model]


@pytest.mark.parametrize("case,t", CASES, ids=[c["name"] for c, _ in CASES])
def test_golden_case_matches_pytorch(case, t):
    got = policy(case["model"]).sample(t["vl_embeds"], t["state"], t["embodiment_id"], **sample_kwargs(case, t))
    assert got.dtype == np.float32
    assert got.shape == t["actions"].shape
    err = rel_l2(got, t["actions"])
    assert err <= TOL, f"{case['name']}: relative L2 {err:.3e} > {TOL}"


BF16_CASES = [(c, t) for c, t in load_cases("cases") if c["guidance"] in ("vanilla", "acg")]


@pytest.mark.parametrize("case,t", BF16_CASES, ids=[c["name"] for c, _ in BF16_CASES])
def test_cpu_bf16_is_within_5e_3_of_pytorch_f32(case, t):
    # precision="bf16" on the CPU: bf16 weights (and matmul inputs on AMX / AVX512-BF16), f32
    # accumulation (issue 9's accuracy target, as tests/golden.rs checks it for every kernel).
    key = case["model"] + "/bf16"
    if key not in _policies:
        _policies[key] = acg.Policy(FIXTURES / case["model"], device="cpu", precision="bf16")
    got = _policies[key].sample(t["vl_embeds"], t["state"], t["embodiment_id"], **sample_kwargs(case, t))
    err = rel_l2(got, t["actions"])
    assert err <= 5e-3, f"{case['name']} in bf16: relative L2 {err:.3e} > 5e-3"


def test_every_fixture_case_ran():
    # 17 core cases, 6 Self-GAD prior cases and 12 baselines minus the 2 WNG ones.
    assert len(CASES) >= 33


def test_prior_defaults_are_half_a_chunk_and_beta_0_7():
    case, t = next((c, t) for c, t in load_cases("prior") if c["name"] == "vanilla_prior")
    assert (case["prior_offset"], case["prior_beta"]) == (8, 0.7)  # T = 16
    p = policy("f32")
    got = p.sample(t["vl_embeds"], t["state"], t["embodiment_id"], guidance="vanilla", steps=16,
                   noise=t["noise"], prior=t["prior"])
    assert rel_l2(got, t["actions"]) <= TOL


def test_inputs_of_other_dtypes_and_layouts_give_the_same_actions():
    case, t = next((c, t) for c, t in load_cases("cases") if c["name"] == "acg_b2")
    p = policy("f32")
    kw = sample_kwargs(case, t)
    ref = p.sample(t["vl_embeds"], t["state"], t["embodiment_id"], **kw)
    # float64, Fortran order, a strided view, Python lists and int32 ids: converted, same result.
    vl64 = t["vl_embeds"].astype(np.float64)
    vl_f = np.asfortranarray(t["vl_embeds"])
    wide = np.zeros(t["vl_embeds"].shape[:2] + (2 * t["vl_embeds"].shape[2],), np.float32)
    wide[..., ::2] = t["vl_embeds"]
    for vl in (vl64, vl_f, wide[..., ::2]):
        got = p.sample(vl, t["state"].tolist(), t["embodiment_id"].astype(np.int32), **kw)
        np.testing.assert_array_equal(got, ref)


def test_seeded_noise_is_deterministic_and_seed_dependent(obs_b1):
    p = policy("f32")
    a = p.sample(*obs_b1, seed=5)
    b = p.sample(*obs_b1, seed=5)
    c = p.sample(*obs_b1, seed=6)
    np.testing.assert_array_equal(a, b)
    assert rel_l2(a, c) > 1e-2


def test_defaults_are_the_cli_defaults(obs_b1):
    """No guidance arguments = acg, scale 3, blocks 7,9,11 on a checkpoint without a
    recommendation, seed 0, the config's steps."""
    p = policy("f32")
    assert p.config["acg_defaults"] == {"scale": 3.0, "blocks": [7, 9, 11]}
    assert p.config["recommended_acg"] is None
    a = p.sample(*obs_b1)
    b = p.sample(*obs_b1, guidance="acg", scale=3.0, blocks=(7, 9, 11), seed=0, steps=16)
    np.testing.assert_array_equal(a, b)


def test_recommended_acg_settings_are_the_defaults(tmp_path, obs_b1):
    import json
    import shutil

    for f in (FIXTURES / "f32").iterdir():
        shutil.copy(f, tmp_path / f.name)
    cfg = json.loads((tmp_path / "config.json").read_text())
    cfg["acg"] = {"scale": 2.0, "blocks": [1, 5, 13]}
    (tmp_path / "config.json").write_text(json.dumps(cfg))
    p = acg.Policy(tmp_path)
    assert p.config["recommended_acg"] == {"scale": 2.0, "blocks": [1, 5, 13]}
    a = p.sample(*obs_b1, seed=3)
    b = policy("f32").sample(*obs_b1, seed=3, scale=2.0, blocks=[1, 5, 13])
    np.testing.assert_array_equal(a, b)


def test_config_describes_the_model():
    c = policy("f32").config
    assert c["variant"] == "GR00T-N1"
    assert (c["horizon"], c["action_dim"], c["max_state_dim"], c["vl_width"]) == (16, 8, 12, 64)
    assert c["default_steps"] == 16 and c["num_blocks"] == 16 and c["num_embodiments"] == 4
    assert c["self_attention_blocks"] == list(range(1, 16, 2))
    assert c["device"].startswith("cpu")


def test_metrics_per_chunk():
    t = np.arange(6, dtype=np.float32)
    cube = np.stack([t**3, np.ones(6, np.float32)], axis=1)  # [T=6, A=2]: third difference (6, 0)
    assert acg.jerk_rms(cube) == pytest.approx(6.0)
    assert acg.jerk_rms(cube, dt=0.5) == pytest.approx(48.0)
    batch = np.stack([cube, 2 * cube])  # [B=2, T, A]
    j = acg.jerk_rms(batch)
    assert isinstance(j, np.ndarray) and j.shape == (2,)
    np.testing.assert_allclose(j, [6.0, 12.0])
    # ATV of [[0,2],[1,0],[3,0]]: (1+2+2+0) / (A(T-1) = 4).
    c = np.array([[0, 2], [1, 0], [3, 0]], np.float32)
    assert acg.atv(c) == pytest.approx(1.25)
    np.testing.assert_allclose(acg.atv(np.stack([c, c]), dt=0.1), [12.5, 12.5])
    with pytest.raises(ValueError, match="at least 4 time steps"):
        acg.jerk_rms(np.zeros((3, 2), np.float32))
    with pytest.raises(ValueError, match=r"\[T, A\] or a batch"):
        acg.atv(np.zeros(5, np.float32))
