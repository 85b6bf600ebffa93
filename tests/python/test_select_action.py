"""`acg.Policy.select_action`: the whole saved policy (SmolVLA, π0, π0.5) from numpy images, the task
and the state in robot units, against LeRobot 0.4.4's whole pipeline (the end-to-end goldens of
tools/make_e2e_fixtures.py, tests/fixtures/e2e_<family>/), vanilla and ACG, ≤ 1e-4; the timings; the
argument errors."""

import json
import struct
import zlib

import acg
import numpy as np
import pytest
from safetensors.numpy import load_file

from conftest import ROOT, rel_l2

FAMILIES = ["smolvla", "pi0", "pi05"]
TOL = 1e-4


def read_png(path):
    """An 8-bit RGB, non-interlaced PNG (as PIL writes the fixtures) as uint8 [H, W, 3]."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, idat, w, h = 8, b"", 0, 0
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos : pos + 4])
        kind, body = data[pos + 4 : pos + 8], data[pos + 8 : pos + 8 + n]
        if kind == b"IHDR":
            w, h, depth, color, _, _, interlace = struct.unpack(">IIBBBBB", body)
            assert (depth, color, interlace) == (8, 2, 0), path
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    raw, stride = zlib.decompress(idat), w * 3
    out = np.zeros((h, stride), np.int32)
    for y in range(h):
        f, line = raw[y * (stride + 1)], np.frombuffer(raw, np.uint8, stride, y * (stride + 1) + 1).astype(np.int32)
        prev = out[y - 1] if y else np.zeros(stride, np.int32)
        cur = np.zeros(stride, np.int32)
        for x in range(stride):
            a = cur[x - 3] if x >= 3 else 0
            b, c = prev[x], (prev[x - 3] if x >= 3 else 0)
            if f == 0:
                p = 0
            elif f == 1:
                p = a
            elif f == 2:
                p = b
            elif f == 3:
                p = (a + b) // 2
            else:
                pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                p = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            cur[x] = (line[x] + p) & 0xFF
        out[y] = cur
    return out.astype(np.uint8).reshape(h, w, 3)


def e2e_cases(family):
    d = ROOT / "tests" / "fixtures" / f"e2e_{family}"
    meta = json.loads((d / "cases.json").read_text())
    tensors = load_file(str(d / "cases.safetensors"))
    out = []
    for c in meta:
        t = {k[len(c["name"]) + 1 :]: v for k, v in tensors.items() if k.startswith(c["name"] + ".")}
        imgs = {
            cam: np.stack([read_png(d / "png" / f"{c['name']}.{cam}.{b}.png") for b in range(c["batch"])])
            for cam in c["cameras"]
        }
        out.append((family, c, t, imgs))
    return out


CASES = [x for f in FAMILIES for x in e2e_cases(f)]
_policies = {}


def policy(folder):
    if folder not in _policies:
        _policies[folder] = acg.Policy(ROOT / folder)
    return _policies[folder]


@pytest.mark.parametrize("family,c,t,imgs", CASES, ids=[f"{x[0]}-{x[1]['name']}" for x in CASES])
def test_select_action_matches_lerobot(family, c, t, imgs):
    p = policy(c["folder"])
    assert p.config["end_to_end"] and p.config["robot_action_dim"] == c["action_dim"]
    # B = 1 cases as single frames [H, W, 3] and a string task; B = 2 batched with a list of tasks.
    if c["batch"] == 1:
        images, task, state = {k: v[0] for k, v in imgs.items()}, c["tasks"][0], t["state"][0]
    else:
        images, task, state = imgs, c["tasks"], t["state"]
    kw = dict(noise=t["noise"], steps=c["steps"], truncate_task=c["truncate_task"])
    if c["truncate_task"]:
        with pytest.raises(ValueError, match="max_length"):
            p.select_action(images, task, state, guidance="vanilla", noise=t["noise"], steps=c["steps"])
    van = p.select_action(images, task, state, guidance="vanilla", **kw)
    assert van.dtype == np.float32 and van.shape == t["actions"].shape
    assert rel_l2(van, t["actions"]) <= TOL
    tm = p.last_timings()
    assert tm["prefix_ms"] > 0 and tm["loop_ms"] > 0
    assert abs(tm["total_ms"] - (tm["prepare_ms"] + tm["prefix_ms"] + tm["loop_ms"] + tm["post_ms"])) < 1e-6
    assert set(tm["prefix_stages"]) == {"host_ms", "vision_ms", "connector_ms", "lm_ms", "readback_ms"}
    acg_ = p.select_action(
        images, task, state, guidance="acg", scale=c["acg"]["scale"], blocks=c["acg"]["blocks"], **kw
    )
    assert rel_l2(acg_, t["actions_acg"]) <= TOL


def test_float_chw_images_give_the_same_actions():
    family, c, t, imgs = next(x for x in CASES if x[0] == "smolvla" and x[1]["name"] == "b2")
    p = policy(c["folder"])
    chw = {k: (v.astype(np.float32) / 255).transpose(0, 3, 1, 2) for k, v in imgs.items()}
    a = p.select_action(chw, c["tasks"], t["state"], noise=t["noise"], guidance="vanilla")
    b = p.select_action(imgs, c["tasks"], t["state"], noise=t["noise"], guidance="vanilla")
    np.testing.assert_array_equal(a, b)


def test_errors():
    family, c, t, imgs = next(x for x in CASES if x[0] == "pi0" and x[1]["name"] == "b1")
    p = policy(c["folder"])
    one = {k: v[0] for k, v in imgs.items()}
    task, state = c["tasks"][0], t["state"][0]
    with pytest.raises(ValueError, match="camera `left`"):
        p.select_action({"left": one["top"]}, task, state)
    with pytest.raises(ValueError, match="state: value 1 of item 0 is NaN"):
        p.select_action(one, task, np.array([0.1, np.nan, 0.2, 0.3], np.float32))
    with pytest.raises(ValueError, match="uint8 images are HWC"):
        p.select_action({"top": one["top"].transpose(2, 0, 1).copy()}, task, state)
    with pytest.raises(ValueError, match="no task"):
        p.select_action(one, None, state)
    with pytest.raises(ValueError, match="noise"):
        p.select_action(one, task, state, noise=np.zeros((1, 2, 3), np.float32))
    with pytest.raises(ValueError, match="`cfg` needs an unconditional prompt"):
        p.select_action(one, task, state, guidance="cfg")
    gr00t = acg.Policy(ROOT / "tests" / "fixtures" / "tiny" / "f32")
    assert not gr00t.config["end_to_end"]
    with pytest.raises(ValueError, match="select_action needs a whole saved policy"):
        gr00t.select_action(one, task, state)
    assert gr00t.last_timings() is None
