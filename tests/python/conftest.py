"""Shared helpers of the Python tests: the golden cases of tests/fixtures/tiny (made by
tools/make_fixtures.py and tools/make_baseline_fixtures.py from PyTorch), read with numpy."""

import json
import os
import pathlib

import numpy as np
import pytest
from safetensors.numpy import load_file

ROOT = pathlib.Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "fixtures" / "tiny"

# Which keyword arguments each guidance takes (acg.Policy.sample refuses the others).
USES_SCALE = {"acg", "acg-sequential", "cfg", "wng"}
USES_BLOCKS = {"acg", "acg-sequential", "incoherent", "wng", "smooth-feature"}
USES_SIGMA = {"wng", "smooth-action", "smooth-feature"}


def load_cases(stem):
    meta = json.loads((FIXTURES / f"{stem}.json").read_text())
    tensors = load_file(str(FIXTURES / f"{stem}.safetensors"))
    cases = []
    for c in meta:
        name = c["name"]
        t = {k[len(name) + 1 :]: v for k, v in tensors.items() if k.startswith(name + ".")}
        cases.append((c, t))
    return cases


def sample_kwargs(case, t):
    """The keyword arguments of acg.Policy.sample that reproduce a fixture case."""
    g = case["guidance"]
    kw = {"guidance": g, "steps": case["steps"], "noise": t["noise"]}
    if g in USES_SCALE:
        kw["scale"] = case["scale"]
    if g in USES_BLOCKS:
        kw["blocks"] = case["blocks"]
    if g in USES_SIGMA:
        kw["sigma"] = case["sigma"]
    if g == "ensemble":
        kw["n"] = case["n"]
    if "vl_embeds_uncond" in t:
        kw["vl_embeds_uncond"] = t["vl_embeds_uncond"]
    if "prior" in t:
        kw.update(prior=t["prior"], prior_offset=case["prior_offset"], prior_beta=case["prior_beta"])
    return kw


def rel_l2(a, b):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="session")
def tiny_dir():
    return FIXTURES / "f32"


@pytest.fixture(scope="session")
def obs_b1():
    d = load_file(str(FIXTURES / "obs_b1.safetensors"))
    return d["vl_embeds"], d["state"], d["embodiment_id"]


# CI sets ACG_NO_SKIPS=1: a skipped test there is a check that did not run, so it fails the session
# (locally a skip is reported with its reason and passes).
_skipped = []


def pytest_runtest_logreport(report):
    if report.skipped:
        _skipped.append(report.nodeid)


def pytest_collectreport(report):
    if report.skipped:
        _skipped.append(report.nodeid)


def pytest_sessionfinish(session, exitstatus):
    if os.environ.get("ACG_NO_SKIPS") == "1" and _skipped and session.exitstatus == 0:
        print(f"\nACG_NO_SKIPS=1: {len(_skipped)} skipped: " + ", ".join(_skipped))
        session.exitstatus = 1
