#!/usr/bin/env python3
"""Re-implements docs/models/vla-experts.md in plain torch — no LeRobot, no transformers — and checks
every case of tests/fixtures/{smolvla,pi0,pi05}/ against it. If this passes, the spec (tensor names,
norms, RoPE, masks, time embedding, time convention, identity attention, guidance) is complete
enough to implement the experts from it.

    /work/pyenv-lerobot/bin/python tools/check_vla_reference.py [--family smolvla|pi0|pi05]

Reads only what the engine reads: config.json, vlm_config.json / gemma_variants.json, the expert's
and projections' tensors of model.safetensors (upcast to f32), and the OBS tensors of each case.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parent.parent
GEMMA = {"gemma_300m": dict(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
         "gemma_2b": dict(width=2048, depth=18, mlp_dim=16384, num_heads=8, num_kv_heads=1, head_dim=256)}
BIG_NEG_PI = -2.3819763e38


def temb(t: float, dim: int, min_p: float, max_p: float, bsize: int) -> torch.Tensor:
    """Sinusoidal time embedding, in float64 then f32 (spec: Time embedding)."""
    frac = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64)
    period = min_p * (max_p / min_p) ** frac
    phi = (1.0 / period * 2 * math.pi)[None, :] * torch.tensor([t] * bsize, dtype=torch.float32)[:, None]
    return torch.cat([torch.sin(phi), torch.cos(phi)], dim=1).float()


def rms(x, eps):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + eps)


def rope_smol(x, pos):  # x [B,S,h,d], pos [B,S]
    d = x.shape[-1]
    ts = 10000 ** ((2.0 / d) * torch.arange(d // 2, dtype=torch.float32))
    rad = (pos.float()[..., None] / ts)[..., None, :]
    c, s = torch.cos(rad), torch.sin(rad)
    x1, x2 = x[..., :d // 2], x[..., d // 2:]
    return torch.cat([x1 * c - x2 * s, x2 * c + x1 * s], dim=-1)


def rope_gemma(x, pos):
    d = x.shape[-1]
    inv = 1.0 / (10000 ** (torch.arange(0, d, 2, dtype=torch.int64).float() / d))
    f = pos.float()[..., None] * inv
    emb = torch.cat([f, f], dim=-1)[..., None, :]
    c, s = emb.cos(), emb.sin()
    rot = torch.cat([-x[..., d // 2:], x[..., :d // 2]], dim=-1)
    return x * c + rot * s


def attend(q, k, v, mask, additive: bool, identity_from=None):
    """q [B,S,H,d], k/v [B,K,G,d], mask [B,S,K] bool -> [B,S,H·d]; rows >= identity_from of the
    query sequence get their own V (the last S key rows) instead."""
    B, S, H, d = q.shape
    G = k.shape[2]
    rep = H // G
    kk = k.repeat_interleave(rep, dim=2)
    vv = v.repeat_interleave(rep, dim=2)
    sc = torch.einsum("bshd,bkhd->bhsk", q, kk) * d ** -0.5
    m = mask[:, None]
    sc = sc + torch.where(m, 0.0, BIG_NEG_PI) if additive else torch.where(m, sc, torch.finfo(torch.float32).min)
    out = torch.einsum("bhsk,bkhd->bshd", sc.softmax(-1), vv)
    if identity_from is not None:
        own = vv[:, -S:]
        out = out.clone()
        out[:, identity_from:] = own[:, identity_from:]
    return out.reshape(B, S, H * d)


class Expert:
    def __init__(self, folder: Path):
        self.cfg = json.loads((folder / "config.json").read_text())
        self.family = self.cfg["type"]
        c = self.cfg
        keep = ("model.action_", "model.state_proj", "model.time_mlp", "model.vlm_with_expert.lm_expert.",
                "model.paligemma_with_expert.gemma_expert.model.")
        with safe_open(str(folder / "model.safetensors"), "pt") as f:
            self.w = {k: f.get_tensor(k).float() for k in f.keys() if k.startswith(keep)}
        if self.family == "smolvla":
            tc = json.loads((folder / "vlm_config.json").read_text())["text_config"]
            self.H, self.G, self.d = tc["num_attention_heads"], tc["num_key_value_heads"], tc["head_dim"]
            self.eps = tc["rms_norm_eps"]
            self.W = int(tc["hidden_size"] * c["expert_width_multiplier"])
            self.L = c["num_vlm_layers"]
            self.pre = "model.vlm_with_expert.lm_expert."
            n, cross = c["self_attn_every_n_layers"], "cross" in c["attention_mode"]
            self.self_layers = [l for l in range(self.L) if not cross or (n > 0 and l % n == 0)]
        else:
            vf = folder / "gemma_variants.json"
            table = dict(GEMMA, **(json.loads(vf.read_text())["variants"] if vf.is_file() else {}))
            e = table[c["action_expert_variant"]]
            self.H, self.G, self.d, self.W, self.L = e["num_heads"], e["num_kv_heads"], e["head_dim"], e["width"], e["depth"]
            self.eps = 1e-6
            self.pre = "model.paligemma_with_expert.gemma_expert.model."
            self.self_layers = list(range(self.L))
        self.steps = c.get("num_steps", c.get("num_inference_steps"))

    def lin(self, name, x):
        y = x @ self.w[name + ".weight"].T
        b = self.w.get(name + ".bias")
        return y if b is None else y + b

    def velocity(self, x, t, obs, ident=()):
        fam, W, B, T = self.family, self.W, x.shape[0], x.shape[1]
        keys, vals, mask = obs["prefix_keys"], obs["prefix_values"], obs["prefix_mask"].bool()
        nval = mask.sum(1)
        c = self.cfg
        te = temb(t, W, c["min_period"], c["max_period"], B)
        cond = None
        if fam == "pi05":
            h = self.lin("model.action_in_proj", x)
            cond = torch.nn.functional.silu(self.lin("model.time_mlp_out", torch.nn.functional.silu(self.lin("model.time_mlp_in", te))))
        else:
            a = self.lin("model.action_in_proj", x)
            h = self.lin("model.action_time_mlp_in", torch.cat([a, te[:, None].expand(B, T, W)], dim=2))
            h = self.lin("model.action_time_mlp_out", torch.nn.functional.silu(h))
            if fam == "pi0":
                st = obs["state"]
                st = torch.nn.functional.pad(st, (0, c["max_state_dim"] - st.shape[1]))
                h = torch.cat([self.lin("model.state_proj", st)[:, None], h], dim=1)
        S = h.shape[1]
        j = torch.arange(S)[None]
        pos = nval[:, None] + j
        own = torch.ones(S, S, dtype=torch.bool)
        if fam == "smolvla":
            own = torch.tril(own)
        elif fam == "pi0":
            own[0, 1:] = False
        row0 = 1 if fam == "pi0" else 0

        def norm(prefix, x):
            n = rms(x, self.eps)
            if fam == "smolvla":
                return self.w[prefix + ".weight"] * n, None
            if fam == "pi0":
                return n * (1 + self.w[prefix + ".weight"]), None
            sc, sh, g = self.lin(prefix + ".dense", cond)[:, None].chunk(3, dim=-1)
            return n * (1 + sc) + sh, g

        for l in range(self.L):
            p = f"{self.pre}layers.{l}."
            u, g1 = norm(p + "input_layernorm", h)
            q = self.lin(p + "self_attn.q_proj", u).view(B, S, self.H, self.d)
            idf = row0 if l in ident else None
            if l in self.self_layers:
                k = self.lin(p + "self_attn.k_proj", u).view(B, S, self.G, self.d)
                v = self.lin(p + "self_attn.v_proj", u).view(B, S, self.G, self.d)
                rope = rope_smol if fam == "smolvla" else rope_gemma
                q, k = rope(q, pos), rope(k, pos)
                K, V = torch.cat([keys[l], k], 1), torch.cat([vals[l], v], 1)
                m = torch.cat([mask[:, None, :].expand(B, S, -1), own[None].expand(B, S, S)], dim=2)
            else:  # SmolVLA cross-attention layer
                if l in ident:
                    raise ValueError(f"layer {l} is a cross-attention layer")
                P = keys.shape[2]
                K = self.lin(p + "self_attn.k_proj", keys[l].reshape(B, P, -1)).view(B, P, self.G, self.d)
                V = self.lin(p + "self_attn.v_proj", vals[l].reshape(B, P, -1)).view(B, P, self.G, self.d)
                q = rope_smol(q, j.expand(B, S))
                m = mask[:, None, :].expand(B, S, P)
            att = attend(q, K, V, m, additive=fam != "smolvla", identity_from=idf)
            o = self.lin(p + "self_attn.o_proj", att)
            h = h + (o if g1 is None else o * g1)
            u2, g2 = norm(p + "post_attention_layernorm", h)
            gate, up = self.lin(p + "mlp.gate_proj", u2), self.lin(p + "mlp.up_proj", u2)
            act = torch.nn.functional.silu(gate) if fam == "smolvla" else torch.nn.functional.gelu(gate, approximate="tanh")
            y = self.lin(p + "mlp.down_proj", act * up)
            h = h + (y if g2 is None else y * g2)
        y, _ = norm(self.pre + "norm", h)
        return self.lin("model.action_out_proj", y[:, -T:])

    def sample(self, case, t):
        obs = {k: t[f"{case['name']}.{k}"] for k in ("prefix_keys", "prefix_values", "prefix_mask", "state")
               if f"{case['name']}.{k}" in t}
        unc = {k.replace("_uncond", ""): t[f"{case['name']}.{k}"] for k in
               ("prefix_keys_uncond", "prefix_values_uncond", "prefix_mask_uncond") if f"{case['name']}.{k}" in t}
        if "state" in obs:
            unc["state"] = obs["state"]
        x = t[f"{case['name']}.noise"]
        g, s, blocks, n = case["guidance"], case["scale"], case["blocks"], case["steps"]
        if g == "ensemble":
            obs = {k: (v.repeat(1, case["n"], 1, 1, 1) if v.ndim == 5 else v.repeat(case["n"], 1)) for k, v in obs.items()}
        dt = -1.0 / n
        for i in range(n):
            ti = 1.0 + i * dt
            if g in ("vanilla", "ensemble"):
                v = self.velocity(x, ti, obs)
            elif g == "acg":
                v = s * self.velocity(x, ti, obs) - (s - 1.0) * self.velocity(x, ti, obs, blocks)
            elif g == "incoherent":
                v = self.velocity(x, ti, obs, blocks)
            elif g == "cfg":
                vu = self.velocity(x, ti, unc)
                v = vu + s * (self.velocity(x, ti, obs) - vu)
            else:
                raise ValueError(g)
            x = x + dt * v
        if g == "ensemble":
            B = case["batch"]
            x = x.view(case["n"], B, *x.shape[1:]).mean(0)
        return x


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--family", choices=("smolvla", "pi0", "pi05"), action="append")
    args = ap.parse_args()
    torch.set_num_threads(1)
    worst_all, bad = 0.0, 0
    with torch.no_grad():
        for fam in args.family or ("smolvla", "pi0", "pi05"):
            d = ROOT / "tests" / "fixtures" / fam
            cases = json.loads((d / "cases.json").read_text())
            t = load_file(str(d / "cases.safetensors"))
            experts = {m: Expert(d / m) for m in ("f32", "bf16")}
            for c in cases:
                got = experts[c["model"]].sample(c, t)
                want = t[f"{c['name']}.actions"]
                err = float((got - want).abs().max())
                scale = float(want.abs().max())
                ok = err <= 1e-4 * max(1.0, scale)
                bad += not ok
                worst_all = max(worst_all, err)
                print(f"{'ok  ' if ok else 'FAIL'} {fam:8s} {c['name']:34s} max|diff| {err:.2e} (|actions| ≤ {scale:.2f})")
    print(f"{'all cases match' if not bad else f'{bad} case(s) differ'}; worst max|diff| {worst_all:.2e}")
    sys.exit(1 if bad else 0)


if __name__ == "__main__":
    main()
