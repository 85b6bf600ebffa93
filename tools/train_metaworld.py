#!/usr/bin/env python3
"""Train the Meta-World models: one multi-task policy per family, by each family's own flow-matching
objective, on the 39-d state and a learned task embedding, from LeRobot 0.4.4's modules.

    python -m acg.metaworld collect --tasks all --episodes 40 --out /tmp/mw-demos.npz
    python tools/train_metaworld.py --family gr00t   --demos /tmp/mw-demos.npz --out assets/metaworld-gr00t-n15
    python tools/train_metaworld.py --family smolvla --demos /tmp/mw-demos.npz --out assets/metaworld-smolvla

Families (the networks are LeRobot 0.4.4's own classes, loaded from its source files):
  gr00t    LeRobot's GR00T-N1.5 `FlowmatchingActionHead` (tools/gr00t_upstream.py): 16 interleaved
           DiT blocks, width 64 (4 heads x 16), a 2-layer VL self-attention, 4 future tokens,
           backbone width 32, T = 16, A = 4, max_state_dim 39, 4 Euler steps. The loss is the
           head's own `forward` (Beta(1.5, 1) time, x_t = (1 - t) noise + t a, MSE to a - noise).
  smolvla  LeRobot's `SmolVLAPolicy` (tools/lerobot_vla.py; a tiny SmolVLM text config, 8 layers,
           expert width 72, cross-attention with self-attention every 2nd layer), T = 16, A = 4,
           10 Euler steps; the loss is LeRobot's flow matching through the upstream `denoise_step`
           (t ~ Beta(1.5, 1) * 0.999 + 0.001, x_t = t noise + (1 - t) a, MSE to noise - a).

The task embedding in place of the VLM's tokens (a trained VLM is not available, and this is a
state-based benchmark): a learned table `task_tokens` [tasks + 1, S, F], row `tasks` being the
"no instruction" embedding, used for 15 % of the training samples, so CFG has an unconditional
model (its uncond input is that row).
  gr00t    the S = 4 task tokens are the backbone features (`vl_embeds`, F = 32) the head's vlln,
           VL self-attention and cross-attention read; the state goes to the head's state encoder.
  smolvla  the prefix the expert reads is [task tokens (S = 2); one state token = W_s state + b_s]
           (F = 96), and each layer's keys and values are learned linear maps of these tokens
           (no RoPE on the keys: the prefix's keys are whatever the VLM would cache, and this
           stand-in is trained with the expert). This replaces SmolVLA's VLM prefix pass (which is
           where upstream SmolVLA puts its state, too).
Both also store the demos' state mean/std (the state is normalised); actions are Meta-World's,
already in [-1, 1]. All of it is written to `metaworld.safetensors` next to the checkpoint
(`metaworld.json` says what is what); acg.metaworld computes the inputs from it in numpy.

Writes the checkpoint in the family's real layout (gr00t: Isaac-GR00T's config.json with
`action_head_cfg` + model.safetensors with `action_head.*`; smolvla: LeRobot's saved policy,
config.json type smolvla + model.safetensors + vlm_config.json), the side files above, and
`check.safetensors`: a few held-out inputs, their noise and this trainer's PyTorch sampler's
actions (vanilla, acg, incoherent, cfg), which tests/python/test_metaworld_models.py compares
the engine with (<= 1e-4).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from safetensors.torch import save_file

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

T_CHUNK, A_DIM, S_DIM = 16, 4, 39

GR00T_HEAD = {
    "action_dim": A_DIM, "action_horizon": T_CHUNK, "add_pos_embed": True, "backbone_embedding_dim": 32,
    "diffusion_model_cfg": {"attention_head_dim": 16, "cross_attention_dim": 32, "dropout": 0.0,
                            "final_dropout": True, "interleave_self_attention": True, "norm_type": "ada_norm",
                            "num_attention_heads": 4, "num_layers": 16, "output_dim": 64,
                            "positional_embeddings": None},
    "hidden_size": 64, "input_embedding_dim": 64, "max_action_dim": A_DIM, "max_num_embodiments": 1,
    "max_seq_len": 32, "max_state_dim": S_DIM, "model_dtype": "float32", "noise_beta_alpha": 1.5,
    "noise_beta_beta": 1.0, "noise_s": 0.999, "num_inference_timesteps": 4, "num_timestep_buckets": 1000,
    "tune_diffusion_model": True, "tune_projector": True, "use_vlln": True, "num_target_vision_tokens": 4,
    "vl_self_attention_cfg": {"attention_head_dim": 8, "dropout": 0.0, "final_dropout": True,
                              "num_attention_heads": 4, "num_layers": 2, "positional_embeddings": None},
}
GR00T_TOKENS, GR00T_F = 4, 32

SMOL_LAYERS, SMOL_KV, SMOL_HD, SMOL_F, SMOL_TOKENS, SMOL_STEPS = 8, 2, 16, 96, 2, 10
TOY_SMOLVLM = dict(
    text_config=dict(model_type="llama", vocab_size=64, hidden_size=SMOL_F, intermediate_size=128,
                     num_hidden_layers=SMOL_LAYERS, num_attention_heads=4, num_key_value_heads=SMOL_KV,
                     head_dim=SMOL_HD, rms_norm_eps=1e-5, rope_theta=100000.0, max_position_embeddings=128,
                     tie_word_embeddings=False, attention_bias=False, pad_token_id=0),
    vision_config=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                       image_size=32, patch_size=8, num_channels=3),
    scale_factor=2, image_token_id=63, pad_token_id=0,
)


# ------------------------------------------------------------------ data


def load_demos(path):
    # The .npz of acg.metaworld.collect.save (read here directly: training needs no acg build).
    z = np.load(path)
    d = {k: z[k] for k in ("states", "actions", "task_index", "episode_index")}
    d["meta"] = json.loads(bytes(z["meta"]).decode())
    ep = d["episode_index"]
    n = ep.shape[0]
    # last row of each row's episode
    ends = np.zeros(n, np.int64)
    last = n - 1
    for i in range(n - 1, -1, -1):
        if i < n - 1 and ep[i] != ep[i + 1]:
            last = i
        ends[i] = last
    idx = np.minimum(np.arange(n)[:, None] + np.arange(T_CHUNK)[None, :], ends[:, None])
    states = torch.from_numpy(d["states"]).float()
    mean = states.mean(0)
    std = states.std(0)
    std = torch.where(std < 1e-3, torch.ones_like(std), std)
    return {
        "states": (states - mean) / std, "mean": mean, "std": std,
        "chunks": torch.from_numpy(d["actions"][idx]).float(),  # [n, T, 4], padded with the last action
        "task": torch.from_numpy(d["task_index"]).long(), "tasks": d["meta"]["tasks"],
        "episode": torch.from_numpy(ep).long(), "meta": d["meta"],
    }


# ------------------------------------------------------------------ GR00T-N1.5 (LeRobot's head)


class Gr00tFamily:
    name = "gr00t"

    def __init__(self, n_tasks, gen):
        if "ACG_LEROBOT_044" not in os.environ:
            # gr00t_upstream's default is the dev machine's unpacked wheel; prefer an installed
            # lerobot==0.4.4 (located, not imported)
            import importlib.util

            spec = importlib.util.find_spec("lerobot")
            if spec is not None and spec.origin:
                os.environ["ACG_LEROBOT_044"] = str(Path(spec.origin).resolve().parent.parent)
        import gr00t_upstream as gu

        self.gu = gu
        self.cfg_json = {"action_head_cfg": GR00T_HEAD, "action_dim": A_DIM, "action_horizon": T_CHUNK,
                         "architectures": ["GR00T_N1_5"], "model_type": "gr00t_n1_5", "model_dtype": "float32"}
        self.head = gu.build_head("n1.5", self.cfg_json)
        self.cfg_json["action_head_cfg"] = head_config_dict(self.head)
        self.task_tokens = torch.nn.Parameter(torch.randn(n_tasks + 1, GR00T_TOKENS, GR00T_F, generator=gen))
        self.steps = GR00T_HEAD["num_inference_timesteps"]

    def parameters(self):
        return list(self.head.parameters()) + [self.task_tokens]

    def train(self, on):
        self.head.train(on)

    def loss(self, states, task_rows, chunks):
        gu = self.gu
        B = states.shape[0]
        bo = gu.backbone_output(self.task_tokens[task_rows])
        ai = gu._batch_feature({"state": states[:, None, :], "embodiment_id": torch.zeros(B, dtype=torch.long),
                                "action": chunks, "action_mask": torch.ones_like(chunks)})
        return self.head(bo, ai)["loss"]

    def save(self, out: Path):
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(self.cfg_json, indent=2, sort_keys=True) + "\n")
        sd = {f"action_head.{k}": v.detach().contiguous() for k, v in self.head.state_dict().items()}
        save_file(sd, str(out / "model.safetensors"))

    def side(self):
        return {"task_tokens": self.task_tokens.detach().contiguous()}

    @torch.no_grad()
    def sample(self, states, task_rows, noise, guidance, scale, blocks, null_row):
        vl = self.task_tokens[task_rows]
        kw = {}
        if guidance == "cfg":
            kw["vl_embeds_uncond"] = self.task_tokens[torch.full_like(task_rows, null_row)]
        return self.gu.sample(self.head, "n1.5", vl, states, torch.zeros(states.shape[0], dtype=torch.long), noise,
                              self.steps, guidance=guidance, scale=scale, blocks=blocks, **kw)

    def default_blocks(self):
        return [7, 9, 11]


def head_config_dict(head) -> dict:
    """As examples/python/lerobot_groot.py: every field of the head's config (defaults included)."""
    from transformers import PretrainedConfig

    c = head.config
    own = set(PretrainedConfig().to_dict())
    keys = {f.name for f in dataclasses.fields(type(c))} | (set(c.to_dict()) - own)
    return {k: getattr(c, k) for k in sorted(keys) if hasattr(c, k)}


# ------------------------------------------------------------------ SmolVLA (LeRobot's policy)


class SmolvlaFamily:
    name = "smolvla"

    def __init__(self, n_tasks, gen):
        import lerobot_vla as lv

        self.lv = lv
        ns = lv.load_family("smolvla")
        T = ns.types
        inp = {"observation.state": T.PolicyFeature(T.FeatureType.STATE, (S_DIM,)),
               "observation.images.top": T.PolicyFeature(T.FeatureType.VISUAL, (3, 32, 32))}
        outp = {"action": T.PolicyFeature(T.FeatureType.ACTION, (A_DIM,))}
        cfg = ns.Config(num_steps=SMOL_STEPS, vlm_model_name="acg-metaworld/task-embedding-prefix",
                        load_vlm_weights=False, num_vlm_layers=SMOL_LAYERS, num_expert_layers=-1,
                        self_attn_every_n_layers=2, expert_width_multiplier=0.75, resize_imgs_with_padding=(32, 32),
                        attention_mode="cross_attn", chunk_size=T_CHUNK, n_action_steps=T_CHUNK,
                        max_state_dim=S_DIM, max_action_dim=A_DIM, input_features=inp, output_features=outp,
                        device="cpu", tokenizer_max_length=6)
        self.vc = lv.smolvlm_config_from_dict(TOY_SMOLVLM)
        with contextlib.redirect_stdout(io.StringIO()):
            self.policy = lv.build_policy(ns, cfg, vlm_config=self.vc)
        self.train_params = [p for n, p in self.policy.named_parameters()
                             if "lm_expert" in n or n.startswith(("model.action_in_proj", "model.action_out_proj",
                                                                  "model.action_time_mlp"))]
        for p in self.policy.parameters():
            p.requires_grad_(False)
        for p in self.train_params:
            p.requires_grad_(True)
        W = SMOL_KV * SMOL_HD
        self.task_tokens = torch.nn.Parameter(torch.randn(n_tasks + 1, SMOL_TOKENS, SMOL_F, generator=gen))
        self.state_w = torch.nn.Parameter(torch.randn(SMOL_F, S_DIM, generator=gen) / math.sqrt(S_DIM))
        self.state_b = torch.nn.Parameter(torch.zeros(SMOL_F))
        self.wk = torch.nn.Parameter(torch.randn(SMOL_LAYERS, W, SMOL_F, generator=gen) / math.sqrt(SMOL_F))
        self.wv = torch.nn.Parameter(torch.randn(SMOL_LAYERS, W, SMOL_F, generator=gen) / math.sqrt(SMOL_F))
        self.steps = SMOL_STEPS

    def parameters(self):
        return self.train_params + [self.task_tokens, self.state_w, self.state_b, self.wk, self.wv]

    def train(self, on):
        self.policy.train(on)

    def prefix(self, states, task_rows):
        """keys, values [L, B, P, G, d] of the prefix [task tokens; state token]."""
        tok = torch.cat([self.task_tokens[task_rows], (states @ self.state_w.T + self.state_b)[:, None]], dim=1)
        B, P, _ = tok.shape
        k = torch.einsum("lwf,bpf->lbpw", self.wk, tok).reshape(SMOL_LAYERS, B, P, SMOL_KV, SMOL_HD)
        v = torch.einsum("lwf,bpf->lbpw", self.wv, tok).reshape(SMOL_LAYERS, B, P, SMOL_KV, SMOL_HD)
        return k, v

    def loss(self, states, task_rows, chunks):
        k, v = self.prefix(states, task_rows)
        B = chunks.shape[0]
        t = torch.distributions.Beta(torch.tensor(1.5), torch.tensor(1.0)).sample((B,)) * 0.999 + 0.001
        noise = torch.randn_like(chunks)
        te = t[:, None, None]
        x_t = te * noise + (1 - te) * chunks
        mask = torch.ones(B, k.shape[2], dtype=torch.bool)
        kv = {l: {"key_states": k[l], "value_states": v[l]} for l in range(SMOL_LAYERS)}
        v_t = self.policy.model.denoise_step(prefix_pad_masks=mask, past_key_values=kv, x_t=x_t, timestep=t)
        return F.mse_loss(noise - chunks, v_t)

    def save(self, out: Path):
        self.lv.save_policy(self.policy, out, extra_json={self.lv.SMOLVLM_CONFIG_FILE: self.vc.to_dict()})

    def side(self):
        return {"task_tokens": self.task_tokens.detach().contiguous(),
                "state_proj_weight": self.state_w.detach().contiguous(),
                "state_proj_bias": self.state_b.detach().contiguous(),
                "prefix_k_proj": self.wk.detach().contiguous(), "prefix_v_proj": self.wv.detach().contiguous()}

    @torch.no_grad()
    def sample(self, states, task_rows, noise, guidance, scale, blocks, null_row):
        lv = self.lv
        k, v = self.prefix(states, task_rows)
        obs = lv.Obs(k, v, torch.ones(states.shape[0], k.shape[2], dtype=torch.bool))
        obs_u = None
        if guidance == "cfg":
            ku, vu = self.prefix(states, torch.full_like(task_rows, null_row))
            obs_u = lv.Obs(ku, vu, obs.mask)
        return lv.sample(self.policy, "smolvla", obs, noise, self.steps, guidance, scale=scale, layers=blocks,
                         obs_uncond=obs_u)

    def default_blocks(self):
        return self.lv.default_acg_layers(self.policy, "smolvla")


# ------------------------------------------------------------------ training


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--family", choices=("gr00t", "smolvla"), required=True)
    ap.add_argument("--demos", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--cpu-minutes", type=float, default=20.0,
                    help="stop after this much CPU time of the process (0: no limit); on a shared machine the "
                         "wall time is longer")
    ap.add_argument("--minutes", type=float, default=0.0, help="also stop after this wall time (0: no limit)")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--drop-instruction", type=float, default=0.15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    gen = torch.Generator().manual_seed(a.seed)

    d = load_demos(a.demos)
    n_tasks = len(d["tasks"])
    null_row = n_tasks
    n = d["states"].shape[0]
    # Validation: whole episodes (every 10th), so no chunk of a validation episode is trained on.
    is_val = (d["episode"] % 10) == 9
    val = torch.nonzero(is_val).flatten()
    tr = torch.nonzero(~is_val).flatten()
    print(f"demos: {n} rows, {int(d['episode'].max()) + 1} episodes, {n_tasks} tasks; train {len(tr)}, val {len(val)}",
          flush=True)
    fam = (Gr00tFamily if a.family == "gr00t" else SmolvlaFamily)(n_tasks, gen)
    params = fam.parameters()
    n_params = sum(p.numel() for p in params)
    print(f"{a.family}: {n_params} trainable parameters", flush=True)
    opt = torch.optim.AdamW(params, lr=a.lr, weight_decay=1e-4, betas=(0.9, 0.95))
    warm = 200
    budget = a.minutes * 60
    cpu_budget = a.cpu_minutes * 60
    t0, c0 = time.time(), time.process_time()

    def progress(s):
        """How far through the run: the furthest of the step, CPU-time and wall-time budgets, so the
        cosine learning rate reaches 0 at whichever ends the run."""
        p = min(s, a.steps) / a.steps
        if cpu_budget:
            p = max(p, (time.process_time() - c0) / cpu_budget)
        if budget:
            p = max(p, (time.time() - t0) / budget)
        return min(p, 1.0)

    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1 + math.cos(math.pi * progress(s))))

    vsel = val[torch.randperm(len(val), generator=torch.Generator().manual_seed(1))[:512]]

    def val_loss():
        fam.train(False)
        torch.manual_seed(123)
        with torch.no_grad():
            l = fam.loss(d["states"][vsel], d["task"][vsel], d["chunks"][vsel]).item()
        fam.train(True)
        return l

    fam.train(True)
    ema, step = None, 0
    for step in range(1, a.steps + 1):
        idx = tr[torch.randint(len(tr), (a.batch,), generator=gen)]
        rows = d["task"][idx].clone()
        rows[torch.rand(a.batch, generator=gen) < a.drop_instruction] = null_row
        loss = fam.loss(d["states"][idx], rows, d["chunks"][idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        ema = loss.item() if ema is None else 0.98 * ema + 0.02 * loss.item()
        if step % 200 == 0 or step == 1:
            print(f"step {step:6d}  loss {ema:.4f}  lr {sched.get_last_lr()[0]:.2e}  {time.time() - t0:6.0f} s "
                  f"(CPU {time.process_time() - c0:6.0f} s)",
                  flush=True)
        if step % 1000 == 0:
            print(f"  val loss {val_loss():.4f}", flush=True)
        if progress(step) >= 1.0 and step < a.steps:
            print(f"time limit reached at step {step} (wall {time.time() - t0:.0f} s, "
                  f"CPU {time.process_time() - c0:.0f} s)", flush=True)
            break
    train_s = time.time() - t0
    cpu_s = time.process_time() - c0
    final_val = val_loss()
    print(f"trained {step} steps in {train_s:.0f} s (CPU {cpu_s:.0f} s); train loss (EMA) {ema:.4f}, val loss {final_val:.4f}", flush=True)

    fam.train(False)
    out = Path(a.out)
    fam.save(out)
    side = fam.side()
    side.update(state_mean=d["mean"].contiguous(), state_std=d["std"].contiguous())
    save_file(side, str(out / "metaworld.safetensors"))
    blocks = fam.default_blocks()
    meta = {
        "family": a.family, "tasks": d["tasks"], "null_task_row": null_row, "state_dim": S_DIM,
        "action_dim": A_DIM, "horizon": T_CHUNK, "steps": fam.steps, "acg_blocks": blocks,
        "prefix": ("vl_embeds = task_tokens[task]" if a.family == "gr00t" else
                   "tokens = [task_tokens[task]; state_proj_weight @ state + state_proj_bias]; "
                   "keys[l] = tokens @ prefix_k_proj[l].T, values[l] = tokens @ prefix_v_proj[l].T, "
                   "reshaped to [P, kv_heads, head_dim]"),
        "state": "(obs - state_mean) / state_std",
        **({"kv_heads": SMOL_KV, "head_dim": SMOL_HD} if a.family == "smolvla" else {}),
        "training": {"steps": step, "planned_steps": a.steps, "batch": a.batch, "lr": a.lr,
                     "drop_instruction": a.drop_instruction, "rows": n, "train_rows": len(tr),
                     "val_rows": len(val), "trainable_parameters": n_params, "train_loss_ema": round(ema, 5),
                     "val_loss": round(final_val, 5), "seconds": round(train_s), "cpu_seconds": round(cpu_s), "threads": a.threads,
                     "demos": d["meta"]["summary"], "noise": d["meta"]["noise"]},
    }
    (out / "metaworld.json").write_text(json.dumps(meta, indent=2) + "\n")

    # The check: 4 held-out rows, the PyTorch sampler of this family on them.
    crow = val[torch.randperm(len(val), generator=torch.Generator().manual_seed(7))[:4]]
    st, tk = d["states"][crow].contiguous(), d["task"][crow].contiguous()
    noise = torch.randn((len(crow), T_CHUNK, A_DIM), generator=torch.Generator().manual_seed(7))
    chk = {"state": st, "task_index": tk.to(torch.int64), "noise": noise, "scale": torch.tensor([3.0]),
           "blocks": torch.tensor(blocks, dtype=torch.int64)}
    for g in ("vanilla", "acg", "incoherent", "cfg"):
        chk[f"actions_{g}"] = fam.sample(st, tk, noise, g, 3.0, blocks, null_row).contiguous()
    save_file(chk, str(out / "check.safetensors"))
    print(f"wrote {out}", flush=True)


if __name__ == "__main__":
    main()
