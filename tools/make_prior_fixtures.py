#!/usr/bin/env python3
"""Write the Self-GAD (prior guidance, issue 11) golden cases on the committed tiny GR00T-N1 model.

    /work/pyenv/bin/python tools/make_prior_fixtures.py [--dir tests/fixtures/tiny]

Writes only tests/fixtures/tiny/prior.json and prior.safetensors (refuses to touch anything else),
reading the f32 checkpoint that tools/make_fixtures.py wrote and the inputs of its case `vanilla_b2`
(B = 2, embodiments 0 and 3). Deterministic (seeded) and rerunnable.

Step rule (tools/gr00t_head.py, `prior_gradient`): x <- x + v/N - beta * g(x), with
g_j = 2 * 0.5^j * (x_j - prior_{j+h}) / (T - h) for j < T - h and 0 for later rows, per sample, at the
step's current x; v is the step's velocity of the case's guidance (vanilla or ACG).

Checks (abort before writing): the closed-form g equals autograd on L at random points and along a
whole sampling run; beta = 0 reproduces `vanilla_b2` / `acg_b2` of cases.safetensors bit-for-bit; every
case differs from its prior-free run; h = T - 1 moves only row 0's gradient; a batch of 2 equals its
items run alone; bad priors (shape, h out of range, non-finite) are rejected.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import torch
from safetensors import safe_open
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gr00t_head as g  # noqa: E402

SEED = 20251111


def rel(a, b):
    return float((a - b).norm() / b.norm())


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--dir", default=os.path.join(here, "..", "tests", "fixtures", "tiny"))
    args = ap.parse_args()
    d = os.path.abspath(args.dir)
    torch.manual_seed(SEED)
    torch.use_deterministic_algorithms(True)

    head = g.load_checkpoint(os.path.join(d, "f32"))
    T, A = head.cfg.action_horizon, head.cfg.action_dim
    with safe_open(os.path.join(d, "cases.safetensors"), framework="pt") as f:
        base = {k: f.get_tensor(f"vanilla_b2.{k}") for k in ("vl_embeds", "state", "embodiment_id", "noise", "actions")}
        acg_b2 = f.get_tensor("acg_b2.actions")
    vl, st, ids, noise = base["vl_embeds"], base["state"], base["embodiment_id"], base["noise"]
    B = vl.shape[0]

    # The prior: the previous chunk, i.e. what the same policy sampled from other noise (vanilla).
    gen = torch.Generator().manual_seed(SEED)
    prior_noise = torch.randn(B, T, A, generator=gen)
    prior = head.sample(vl, st, ids, prior_noise, steps=16, guidance="vanilla").clone()

    blocks = list(g.DEFAULT_ACG_BLOCKS)
    # (name, guidance, scale, blocks, steps, h, beta)
    cases = [
        ("vanilla_prior", "vanilla", 1.0, [], 16, T // 2, g.DEFAULT_PRIOR_BETA),
        ("acg_prior", "acg", 3.0, blocks, 16, T // 2, g.DEFAULT_PRIOR_BETA),
        ("vanilla_prior_h4_beta0p3", "vanilla", 1.0, [], 16, 4, 0.3),
        ("acg_prior_h12_beta1p5", "acg", 3.0, blocks, 16, 12, 1.5),
        ("vanilla_prior_h0_4steps", "vanilla", 1.0, [], 4, 0, g.DEFAULT_PRIOR_BETA),
        ("acg_prior_s2_blocks_1_5_13_h15", "acg", 2.0, [1, 5, 13], 16, 15, g.DEFAULT_PRIOR_BETA),
    ]

    checks = []

    def check(desc, ok):
        checks.append(ok)
        print(("ok   " if ok else "FAIL ") + desc)

    # closed form == autograd at random points, for every h
    worst = 0.0
    for h in range(T):
        x = torch.randn(B, T, A, generator=gen) * 2.0
        worst = max(worst, float((g.prior_gradient(x, prior, h) - g.prior_gradient_autograd(x, prior, h)).abs().max()))
    check(f"closed-form g == autograd of L for h = 0..{T - 1} (max abs diff {worst:.1e})", worst < 1e-6)
    x = torch.randn(B, T, A, generator=gen)
    gh = g.prior_gradient(x, prior, T - 1)
    check("h = T-1: only row 0 has a gradient", bool((gh[:, 1:] == 0).all() and (gh[:, 0] != 0).all()))
    # one sample's loss does not depend on another's rows: per-sample normalisation
    x2 = x.clone()
    x2[1] += 5.0
    check("per sample: item 0's gradient ignores item 1", torch.equal(g.prior_gradient(x2, prior, 8)[0],
                                                                       g.prior_gradient(x, prior, 8)[0]))

    out_json, out_st, results = [], {}, {}
    for name, guidance, scale, bl, steps, h, beta in cases:
        acts = head.sample(vl, st, ids, noise, steps=steps, guidance=guidance, scale=scale, blocks=bl,
                           prior=prior, prior_offset=h, prior_beta=beta)
        assert acts.shape == noise.shape and torch.isfinite(acts).all(), name
        results[name] = acts
        auto = head.sample(vl, st, ids, noise, steps=steps, guidance=guidance, scale=scale, blocks=bl,
                           prior=prior, prior_offset=h, prior_beta=beta, prior_grad=g.prior_gradient_autograd)
        check(f"{name}: whole run with autograd g == closed form (max abs diff "
              f"{float((auto - acts).abs().max()):.1e})", torch.allclose(auto, acts, atol=1e-5, rtol=0))
        free = head.sample(vl, st, ids, noise, steps=steps, guidance=guidance, scale=scale, blocks=bl)
        dd = rel(acts, free)
        check(f"{name}: the prior changes the actions (rel diff {dd:.4f} > 1e-3)", dd > 1e-3)
        worst = 0.0
        for bi in range(B):
            one = head.sample(vl[bi:bi + 1], st[bi:bi + 1], ids[bi:bi + 1], noise[bi:bi + 1], steps=steps,
                              guidance=guidance, scale=scale, blocks=bl, prior=prior[bi:bi + 1],
                              prior_offset=h, prior_beta=beta)
            worst = max(worst, float((one[0] - acts[bi]).abs().max()))
        check(f"{name}: batch of 2 == items alone (max abs diff {worst:.1e})", worst < 1e-5)
        out_json.append({"name": name, "model": "f32", "guidance": guidance, "scale": float(scale),
                         "blocks": list(bl), "steps": steps, "prior_offset": h, "prior_beta": float(beta),
                         "batch": B, "vl_tokens": int(vl.shape[1]), "state_dim": int(st.shape[1]),
                         "embodiment_id": ids.tolist(), "obs": "b2"})
        for k, v in (("vl_embeds", vl), ("state", st), ("embodiment_id", ids), ("noise", noise),
                     ("prior", prior), ("actions", acts)):
            out_st[f"{name}.{k}"] = v.clone().contiguous()

    # beta = 0 is the plain sampler (the committed cases)
    z = head.sample(vl, st, ids, noise, steps=16, prior=prior, prior_offset=8, prior_beta=0.0)
    check("beta = 0 == vanilla_b2 of cases.safetensors bit-for-bit", torch.equal(z, base["actions"]))
    z = head.sample(vl, st, ids, noise, steps=16, guidance="acg", blocks=blocks, prior=prior, prior_offset=8,
                    prior_beta=0.0)
    check("beta = 0 with ACG == acg_b2 of cases.safetensors bit-for-bit", torch.equal(z, acg_b2))
    check("h and beta change the result",
          rel(results["vanilla_prior_h4_beta0p3"], results["vanilla_prior"]) > 1e-3)
    for desc, kw in (("h = T rejected", dict(prior=prior, prior_offset=T)),
                     ("h = -1 rejected", dict(prior=prior, prior_offset=-1)),
                     ("prior of the wrong shape rejected", dict(prior=prior[:, :-1], prior_offset=2)),
                     ("non-finite prior rejected", dict(prior=prior * float("nan"), prior_offset=2))):
        try:
            head.sample(vl, st, ids, noise, steps=1, **kw)
            check(desc, False)
        except ValueError:
            check(desc, True)
    for name in ("vanilla_prior", "acg_prior"):
        a = results[name]
        print(f"  {name}: rms {float(a.pow(2).mean().sqrt()):.3f}; first-row distance to prior row h: "
              f"{float((a[:, 0] - prior[:, T // 2]).norm()):.3f} (prior-free "
              f"{float(((base['actions'] if name == 'vanilla_prior' else acg_b2)[:, 0] - prior[:, T // 2]).norm()):.3f})")
    if not all(checks):
        raise SystemExit("self-consistency checks failed; nothing written")

    for fn in ("prior.json", "prior.safetensors"):
        p = os.path.join(d, fn)
        if os.path.exists(p):
            print(f"  rewriting {p} (this script's own output)")
    with open(os.path.join(d, "prior.json"), "w") as f:
        json.dump(out_json, f, indent=1)
        f.write("\n")
    save_file(out_st, os.path.join(d, "prior.safetensors"))
    with safe_open(os.path.join(d, "prior.safetensors"), framework="pt") as f:
        for c in out_json:
            assert torch.equal(f.get_tensor(f"{c['name']}.actions"), results[c["name"]])
    size = sum(os.path.getsize(os.path.join(d, fn)) for fn in ("prior.json", "prior.safetensors"))
    print(f"wrote {len(out_json)} prior cases to {d} ({size / 1e3:.1f} kB)")


if __name__ == "__main__":
    main()
