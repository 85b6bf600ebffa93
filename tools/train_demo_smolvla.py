#!/usr/bin/env python3
"""Train the second demo model: a tiny SmolVLA-shaped action expert (LeRobot 0.4.4's own SmolVLA
modules), by LeRobot's flow matching, on the press task's demonstrations, on the CPU.

    cargo run --release --example make_demos -- --out /tmp/demos_smolvla.safetensors --prefix 8,2,16
    /work/pyenv-lerobot/bin/python tools/train_demo_smolvla.py --demos /tmp/demos_smolvla.safetensors \
        --out assets/demo-smolvla [--acg target/release/acg]

The policy is LeRobot's `SmolVLAPolicy` built by tools/lerobot_vla.py (upstream module files, a
tiny SmolVLM config built locally, no hub): text model hidden 96, 4 heads x 16, 2 KV heads,
8 layers kept (`num_vlm_layers`), expert width 0.75 x 96 = 72, cross-attention layers with
self-attention every 2nd layer (0, 2, 4, 6), chunk T = 16, max_action_dim 8 (2 used: x, y
position commands), 10 Euler steps. The VLM itself is never run: the prefix K/V the expert reads
are the toy VLM's of src/sim/encode.rs (one token per button, one state token; per-layer fixed
random projections to K and V; keys RoPE-rotated at positions 0..P with SmolVLA's `apply_rope`),
computed here from the features and projections `make_demos --prefix 8,2,16` writes, after checking
that they equal the prefix the Rust side builds in closed loop (`prefix_check_*`). Only the expert
and the action/time projections are trained; the VLM's (random) weights are saved untouched, as
the checkpoint layout wants them, and never read by the engine.

Training is LeRobot's `VLAFlowMatching.forward` on that prefix: t = Beta(1.5, 1) * 0.999 + 0.001,
x_t = t noise + (1 - t) actions, target u_t = noise - actions, MSE over all max_action_dim dims,
the velocity from the upstream `denoise_step` with the prefix as `past_key_values`. The instruction
is dropped (the unconditional prefix: no `chosen` flag) for 15 % of samples, so CFG has an
unconditional model.

Writes the LeRobot saved-policy folder (config.json type smolvla, model.safetensors,
vlm_config.json) and training.json (the run's record) to --out, and, with --acg, checks
that the Rust engine's `acg sample` reproduces the PyTorch sampler (lerobot_vla.sample) on one
held-out observation for vanilla, acg and incoherent (default ACG layers, s = 3). `--check-only`
trains nothing and runs both checks on the checkpoint already in --out:

    /work/pyenv-lerobot/bin/python tools/train_demo_smolvla.py --demos /tmp/demos_smolvla.safetensors \
        --out assets/demo-smolvla --check-only --acg target/release/acg
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import lerobot_vla as lv  # noqa: E402

LAYERS, KV_HEADS, HEAD_DIM = 8, 2, 16
T_CHUNK, A_MAX, A_REAL, S_MAX, S_REAL = 16, 8, 2, 8, 4
N_STEPS = 10
IMG = 32

TOY_SMOLVLM = dict(
    text_config=dict(model_type="llama", vocab_size=64, hidden_size=96, intermediate_size=128,
                     num_hidden_layers=LAYERS, num_attention_heads=4, num_key_value_heads=KV_HEADS,
                     head_dim=HEAD_DIM, rms_norm_eps=1e-5, rope_theta=100000.0,
                     max_position_embeddings=128, tie_word_embeddings=False, attention_bias=False,
                     pad_token_id=0),
    vision_config=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                       image_size=IMG, patch_size=8, num_channels=3),
    scale_factor=2, image_token_id=63, pad_token_id=0,
)


def make_config(ns):
    T = ns.types
    inp = {"observation.state": T.PolicyFeature(T.FeatureType.STATE, (S_REAL,)),
           "observation.images.top": T.PolicyFeature(T.FeatureType.VISUAL, (3, IMG, IMG))}
    out = {"action": T.PolicyFeature(T.FeatureType.ACTION, (A_REAL,))}
    return ns.Config(num_steps=N_STEPS, vlm_model_name="acg-demo/press-task-toy-vlm", load_vlm_weights=False,
                     num_vlm_layers=LAYERS, num_expert_layers=-1, self_attn_every_n_layers=2,
                     expert_width_multiplier=0.75, resize_imgs_with_padding=(IMG, IMG),
                     attention_mode="cross_attn", chunk_size=T_CHUNK, n_action_steps=T_CHUNK,
                     max_state_dim=S_MAX, max_action_dim=A_MAX, input_features=inp, output_features=out,
                     device="cpu", tokenizer_max_length=6)


# ------------------------------------------------------------------------------------------
# The toy VLM prefix (src/sim/encode.rs: prefix_kv)
# ------------------------------------------------------------------------------------------


def toy_prefix(feats: torch.Tensor, wk: torch.Tensor, wv: torch.Tensor, apply_rope):
    """feats [B, P, F], wk/wv [L, G*d, F] -> keys, values [L, B, P, G, d]; keys RoPE-rotated at
    positions 0..P with SmolVLA's own apply_rope."""
    B, P, _ = feats.shape
    k = torch.einsum("lwf,bpf->lbpw", wk, feats).reshape(LAYERS, B, P, KV_HEADS, HEAD_DIM)
    v = torch.einsum("lwf,bpf->lbpw", wv, feats).reshape(LAYERS, B, P, KV_HEADS, HEAD_DIM)
    pos = torch.arange(P)[None, :].expand(B, P)
    k = torch.stack([apply_rope(k[l], pos) for l in range(LAYERS)])
    return k, v


def kv_dict(keys, values):
    return {l: {"key_states": keys[l], "value_states": values[l]} for l in range(keys.shape[0])}


# ------------------------------------------------------------------------------------------


def init_(policy, gen):
    """Expert and projections: linear weights N(0, 1/fan_in) (o_proj, down_proj 0.5x), biases 0,
    RMSNorm weights 1. The VLM side keeps its (random) construction-time values."""
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if "lm_expert" not in name and not name.startswith("model.action_") :
                continue
            if p.ndim >= 2:
                small = name.endswith(("o_proj.weight", "down_proj.weight"))
                p.copy_(torch.randn(p.shape, generator=gen) * ((0.5 if small else 1.0) / math.sqrt(p.shape[1])))
            elif name.endswith("bias"):
                p.zero_()
            else:
                p.fill_(1.0)


def trainable(policy):
    return [(n, p) for n, p in policy.named_parameters()
            if "lm_expert" in n or n.startswith(("model.action_in_proj", "model.action_out_proj",
                                                 "model.action_time_mlp"))]


def sample_time(n, gen):
    # LeRobot's VLAFlowMatching.sample_time: Beta(1.5, 1.0) * 0.999 + 0.001 (t = 1 is noise).
    u = torch.distributions.Beta(torch.tensor(1.5), torch.tensor(1.0)).sample((n,))
    return u * 0.999 + 0.001


def loss_fn(model, keys, values, act, t, noise):
    te = t[:, None, None]
    x_t = te * noise + (1 - te) * act
    u_t = noise - act
    mask = torch.ones(act.shape[0], keys.shape[2], dtype=torch.bool)
    v_t = model.denoise_step(prefix_pad_masks=mask, past_key_values=kv_dict(keys, values), x_t=x_t, timestep=t)
    return F.mse_loss(u_t, v_t)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--demos", required=True)
    ap.add_argument("--out", default="assets/demo-smolvla")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--drop-instruction", type=float, default=0.15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--minutes", type=float, default=0.0, help="stop after this wall time (0: no limit)")
    ap.add_argument("--acg", default=None, help="the acg binary: check the engine against PyTorch")
    ap.add_argument("--check-only", action="store_true",
                    help="train nothing: check the toy prefix against the Rust side's and, with --acg, "
                         "the engine against PyTorch on the checkpoint already in --out")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    gen = torch.Generator().manual_seed(a.seed)

    ns = lv.load_family("smolvla")
    apply_rope = ns.expert_mod.apply_rope
    d = load_file(a.demos)
    feats, feats_u, act = d["prefix_features"], d["prefix_features_uncond"], d["actions"]
    wk, wv = d["prefix_proj_k"], d["prefix_proj_v"]
    if tuple(wk.shape[:2]) != (LAYERS, KV_HEADS * HEAD_DIM) or act.shape[1:] != (T_CHUNK, A_MAX):
        raise SystemExit(f"demos made for another shape: proj {tuple(wk.shape)}, actions {tuple(act.shape)} "
                         f"(want --prefix {LAYERS},{KV_HEADS},{HEAD_DIM} --horizon {T_CHUNK} --action-dim {A_MAX})")
    # The Rust closed-loop prefix vs the one computed here.
    c = d["prefix_check_keys"].shape[1]
    k, v = toy_prefix(feats[:c], wk, wv, apply_rope)
    ku, _ = toy_prefix(feats_u[:c], wk, wv, apply_rope)
    worst = 0.0
    for name, got, want in (("keys", k, d["prefix_check_keys"]), ("values", v, d["prefix_check_values"]),
                            ("keys_uncond", ku, d["prefix_check_keys_uncond"])):
        err = ((got - want).abs().max() / want.abs().max()).item()
        worst = max(worst, err)
        print(f"toy prefix {name}: max |python - rust| / max |rust| = {err:.1e}")
    if worst > 1e-6:
        raise SystemExit("the toy VLM prefix differs between src/sim/encode.rs and this script")

    n = act.shape[0]
    perm = torch.randperm(n, generator=gen)
    n_val = min(1024, n // 10)
    val, tr = perm[:n_val], perm[n_val:]
    if a.check_only:
        if a.acg:
            check_engine(Path(a.out), feats[val[:1]], wk, wv, apply_rope, a.acg, act[val[:1]])
        return
    print(f"demos: {n} samples, prefix features {tuple(feats.shape)}, actions {tuple(act.shape)}; "
          f"train {len(tr)}, val {n_val}", flush=True)

    cfg = make_config(ns)
    vc = lv.smolvlm_config_from_dict(TOY_SMOLVLM)
    policy = lv.build_policy(ns, cfg, vlm_config=vc)
    init_(policy, gen)
    params = trainable(policy)
    for p in policy.parameters():
        p.requires_grad_(False)
    for _, p in params:
        p.requires_grad_(True)
    n_params = sum(p.numel() for _, p in params)
    print(f"trainable (expert + action/time projections): {n_params} parameters", flush=True)
    model = policy.model
    policy.train()
    opt = torch.optim.AdamW([p for _, p in params], lr=a.lr, weight_decay=1e-4, betas=(0.9, 0.95))
    warm = 100
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1 + math.cos(math.pi * min(s, a.steps) / a.steps)))
    vgen = torch.Generator().manual_seed(123)
    v_t = sample_time(n_val, vgen)
    v_noise = torch.randn(act[val].shape, generator=vgen)
    vk, vv = toy_prefix(feats[val], wk, wv, apply_rope)

    def val_loss():
        policy.eval()
        with torch.no_grad():
            l = loss_fn(model, vk, vv, act[val], v_t, v_noise).item()
        policy.train()
        return l

    t0 = time.time()
    ema = None
    step = 0
    for step in range(1, a.steps + 1):
        idx = tr[torch.randint(len(tr), (a.batch,), generator=gen)]
        f = feats[idx].clone()
        drop = torch.rand(a.batch, generator=gen) < a.drop_instruction
        f[drop] = feats_u[idx][drop]
        bk, bv = toy_prefix(f, wk, wv, apply_rope)
        t = sample_time(a.batch, gen)
        noise = torch.randn(act[idx].shape, generator=gen)
        loss = loss_fn(model, bk, bv, act[idx], t, noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for _, p in params], 1.0)
        opt.step()
        sched.step()
        ema = loss.item() if ema is None else 0.98 * ema + 0.02 * loss.item()
        if step % 100 == 0 or step == 1:
            print(f"step {step:5d}  loss {ema:.4f}  lr {sched.get_last_lr()[0]:.2e}  "
                  f"{time.time() - t0:6.0f} s", flush=True)
        if step % 500 == 0:
            print(f"  val loss {val_loss():.4f}", flush=True)
        if a.minutes and time.time() - t0 > a.minutes * 60:
            print(f"time limit reached at step {step}", flush=True)
            break
    train_s = time.time() - t0
    final_val = val_loss()
    print(f"trained {step} steps in {train_s:.0f} s; train loss (EMA) {ema:.4f}, val loss {final_val:.4f}")

    policy.eval()
    out = Path(a.out)
    lv.save_policy(policy, out, extra_json={lv.SMOLVLM_CONFIG_FILE: vc.to_dict()})
    rec = {"task": "press", "steps": step, "planned_steps": a.steps, "batch": a.batch, "lr": a.lr,
           "drop_instruction": a.drop_instruction, "samples": n, "trainable_parameters": n_params,
           "train_loss_ema": round(ema, 5), "val_loss": round(final_val, 5), "seconds": round(train_s),
           "threads": a.threads}
    # Not in config.json: LeRobot's config parser refuses unknown keys.
    with open(out / "training.json", "w") as fh:
        json.dump(rec, fh, indent=2)
        fh.write("\n")
    print(f"wrote {out}")
    if a.acg:
        check_engine(out, feats[val[:1]], wk, wv, apply_rope, a.acg, act[val[:1]])


def check_engine(folder, feat, wk, wv, apply_rope, acg, demo):
    """acg sample on one held-out observation vs lerobot_vla.sample (LeRobot's denoise_step)."""
    ns, policy = lv.load_policy(folder)
    keys, values = toy_prefix(feat, wk, wv, apply_rope)
    mask = torch.ones(1, keys.shape[2], dtype=torch.bool)
    obs = lv.Obs(keys, values, mask)
    noise = torch.randn((1, T_CHUNK, A_MAX), generator=torch.Generator().manual_seed(7))
    layers = lv.default_acg_layers(policy, "smolvla")
    worst = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        obs_path = os.path.join(tmp, "obs.safetensors")
        save_file({"prefix_keys": keys.contiguous(), "prefix_values": values.contiguous(),
                   "prefix_mask": mask.to(torch.uint8), "noise": noise}, obs_path)
        for kind in ("vanilla", "acg", "incoherent"):
            o = os.path.join(tmp, f"{kind}.safetensors")
            extra = {"vanilla": [], "incoherent": ["--blocks", ",".join(map(str, layers))],
                     "acg": ["--scale", "3", "--blocks", ",".join(map(str, layers))]}[kind]
            subprocess.run([acg, "sample", "--model", str(folder), "--input", obs_path, "--noise", obs_path,
                            "--out", o, "--guidance", kind, "--device", "cpu", *extra], check=True,
                           stdout=subprocess.DEVNULL)
            got = load_file(o)["actions"]
            want = lv.sample(policy, "smolvla", obs, noise, N_STEPS, kind, scale=3.0, layers=layers)
            rel = ((got - want).norm() / want.norm()).item()
            worst = max(worst, rel)
            print(f"engine vs PyTorch, {kind:<10} (layers {layers}): rel L2 {rel:.2e}, "
                  f"max |diff| {(got - want).abs().max().item():.2e}")
    van = lv.sample(policy, "smolvla", obs, noise, N_STEPS)
    print(f"vanilla vs the demonstration's chunk (x, y): mean |diff| "
          f"{(van[0, :, :2] - demo[0, :, :2]).abs().mean().item():.4f}")
    if worst > 1e-4:
        raise SystemExit("MISMATCH between the engine and the PyTorch sampler")
    print("OK: the Rust engine matches the PyTorch sampler")


if __name__ == "__main__":
    main()
