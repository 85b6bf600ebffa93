"""`acg.Policy.sample_prefix`: the SmolVLA, π0 and π0.5 golden cases (tests/fixtures/<family>,
made by tools/make_vla_fixtures.py from LeRobot 0.4.4's own modules) through numpy, ≤ 1e-4, and its
argument errors."""

import json

import acg
import numpy as np
import pytest
from safetensors.numpy import load_file

from conftest import ROOT, USES_BLOCKS, USES_SCALE, rel_l2

FAMILIES = ["smolvla", "pi0", "pi05"]
TOL = 1e-4


def vla_cases(family):
    d = ROOT / "tests" / "fixtures" / family
    meta = json.loads((d / "cases.json").read_text())
    tensors = load_file(str(d / "cases.safetensors"))
    out = []
    for c in meta:
        t = {k[len(c["name"]) + 1 :]: v for k, v in tensors.items() if k.startswith(c["name"] + ".")}
        out.append((family, c, t))
    return out


CASES = [x for f in FAMILIES for x in vla_cases(f)]
_policies = {}


def policy(family, model):
    key = (family, model)
    if key not in _policies:
        _policies[key] = acg.Policy(ROOT / "tests" / "fixtures" / family / model)
    return _policies[key]


def kwargs_of(c, t):
    kw = {"guidance": c["guidance"], "steps": c["steps"], "noise": t["noise"]}
    if c["guidance"] in USES_SCALE:
        kw["scale"] = c["scale"]
    if c["guidance"] in USES_BLOCKS and c["blocks"]:
        kw["blocks"] = c["blocks"]
    if c["guidance"] == "ensemble":
        kw["n"] = c["n"]
    if "prefix_keys_uncond" in t:
        kw.update(prefix_keys_uncond=t["prefix_keys_uncond"], prefix_values_uncond=t["prefix_values_uncond"],
                  prefix_mask_uncond=t["prefix_mask_uncond"])
    return kw


@pytest.mark.parametrize("family,case,t", CASES, ids=[f"{f}-{c['name']}" for f, c, _ in CASES])
def test_golden_case_matches_lerobot(family, case, t):
    p = policy(family, case["model"])
    got = p.sample_prefix(t["prefix_keys"], t["prefix_values"], t["prefix_mask"], t.get("state"),
                          **kwargs_of(case, t))
    assert got.dtype == np.float32
    assert got.shape == t["actions"].shape
    err = rel_l2(got, t["actions"])
    assert err <= TOL, f"{family} {case['name']}: relative L2 {err:.3e} > {TOL}"


def test_every_family_ran():
    assert {f for f, _, _ in CASES} == set(FAMILIES) and len(CASES) >= 35


def _base(family="pi0"):
    _, c, t = next(x for x in CASES if x[0] == family and x[1]["name"] == "vanilla_b2")
    return policy(family, "f32"), t


@pytest.mark.parametrize(
    "change,match",
    [
        (lambda t: {"prefix_keys": t["prefix_keys"][0]}, r"prefix_keys: expected 5 dimensions \[L, B, P, G, d\]"),
        (lambda t: {"prefix_values": t["prefix_values"][:, :, :-1]}, r"prefix_values: shape \(4, 2, 13, 1, 16\) must equal the shape of prefix_keys, \(4, 2, 14, 1, 16\)"),
        (lambda t: {"prefix_mask": t["prefix_mask"][:, :-1]}, r"prefix_mask: expected shape \[B, P\]"),
        (lambda t: {"prefix_mask": t["prefix_mask"].astype(np.float32)}, "prefix_mask must be a bool or integer array"),
        (lambda t: {"prefix_keys": np.full_like(t["prefix_keys"], np.nan)}, "non-finite"),
        (lambda t: {"state": None}, "state"),
        (lambda t: {"prefix_keys_uncond": t["prefix_keys"]}, "give all three of prefix_keys_uncond"),
    ],
)
def test_bad_prefix_inputs_are_value_errors(change, match):
    p, t = _base()
    args = {k: t[k] for k in ("prefix_keys", "prefix_values", "prefix_mask", "state")}
    extra = change(t)
    kw = {k: v for k, v in extra.items() if k.endswith("_uncond")}
    args.update({k: v for k, v in extra.items() if not k.endswith("_uncond")})
    with pytest.raises(ValueError, match=match):
        p.sample_prefix(args["prefix_keys"], args["prefix_values"], args["prefix_mask"], args["state"],
                        guidance="vanilla", **kw)


def test_gr00t_inputs_and_prefix_inputs_are_not_mixed():
    _, t = _base("smolvla")
    gr00t = acg.Policy(ROOT / "tests" / "fixtures" / "tiny" / "f32")
    with pytest.raises(ValueError, match="prefix"):
        gr00t.sample_prefix(t["prefix_keys"], t["prefix_values"], t["prefix_mask"], guidance="vanilla")
