#!/usr/bin/env python3
"""acg as a drop-in for LeRobot's GR00T action head.

What it shows, end to end, on a tiny random head (seconds on a CPU):

1. It builds LeRobot 0.4.4's GR00T action head (`FlowmatchingActionHead`, the N1.5 head of
   `lerobot/policies/groot/action_head/`) from LeRobot's own source files — loaded directly, with
   the few lerobot-internal imports they make served by local stand-in modules, so nothing of
   LeRobot's policy stack (draccus, the Eagle backbone, the hub) is imported.
2. It saves the head's weights as a checkpoint folder in the GR00T layout (`config.json` with
   `action_head_cfg`, `model.safetensors` with the `action_head.*` tensors), as `export_checkpoint`
   does for a real fine-tune.
3. It loads that folder with `acg.Policy` and checks that `policy.sample(backbone_features, …)`
   gives the actions of the head's own `get_action` for the same noise (relative L2 ≤ 1e-4), then
   samples with ACG, which LeRobot's head cannot do.
4. It swaps the engine into the head's place (`use_acg`) and checks that LeRobot's call path
   (`model.action_head.get_action(backbone_output, action_input)`) now runs in acg and still gives
   the same actions.

Variants (--variant):
  n1.5  (default) LeRobot's head as GR00T-N1.5 checkpoints configure it (LeRobot's default
        `use_vlln=True`: the VL LayerNorm, a VL self-attention stack, future tokens).
  n1    LeRobot's head with `use_vlln=False` and `num_target_vision_tokens=0`: no VL LayerNorm /
        self-attention and no future tokens, which is exactly a GR00T-N1 head.

Swapping it into a real fine-tune (a LeRobot `GrootPolicy`, e.g. from `lerobot-train
--policy.type=groot`); the backbone keeps running in PyTorch, the action head runs in acg:

    from lerobot.policies.groot.modeling_groot import GrootPolicy
    policy = GrootPolicy.from_pretrained("outputs/train/my_groot/checkpoints/last/pretrained_model")
    export_checkpoint(policy._groot_model.action_head, "my-groot-head")       # once
    use_acg(policy._groot_model, "my-groot-head", guidance="acg", scale=3.0)  # ACG on
    action = policy.select_action(batch)                                      # as before

(The engine also opens LeRobot's saved policy folder itself — `config.json` with `"type": "groot"`
and `_groot_model.action_head.*` tensors, see README's checkpoint section — so `export_checkpoint`
is only needed where the head should be shipped alone.)

Run:  python examples/python/lerobot_groot.py [--variant n1|n1.5] [--lerobot DIR]
Needs torch, diffusers and transformers at LeRobot 0.4.4's pins, `acg` (pip install .) and the
LeRobot 0.4.4 sources: --lerobot DIR (the folder holding `lerobot/`), else $ACG_LEROBOT, else the
installed `lerobot` package (`pip install --no-deps lerobot==0.4.4` is enough: it is never imported).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.util
import io
import json
import os
import pathlib
import sys
import tempfile
import types

import numpy as np
import torch
from safetensors.torch import save_file
from transformers import PretrainedConfig
from transformers.feature_extraction_utils import BatchFeature

import acg

TOL = 1e-4
HEAD_FILES = ("action_encoder", "cross_attention_dit", "flow_matching_action_head")


# ------------------------------------------------------------------ LeRobot's head, from its files


def lerobot_root(arg: str | None) -> pathlib.Path:
    """The folder that holds LeRobot 0.4.4's `lerobot/` package."""
    if arg or os.environ.get("ACG_LEROBOT"):
        return pathlib.Path(arg or os.environ["ACG_LEROBOT"])
    spec = importlib.util.find_spec("lerobot")  # finds the package without importing it
    if spec is None or not spec.submodule_search_locations:
        sys.exit("LeRobot 0.4.4 not found: pip install --no-deps lerobot==0.4.4, or pass --lerobot DIR")
    return pathlib.Path(list(spec.submodule_search_locations)[0]).parent


def load_lerobot_head(root: pathlib.Path) -> types.SimpleNamespace:
    """LeRobot's action-head modules, executed from their files under their own module names. The
    lerobot-internal imports they make resolve to empty package modules (whose __init__.py files
    are never run) and to one stand-in: `lerobot.utils.import_utils._transformers_available`."""
    d = root / "lerobot" / "policies" / "groot" / "action_head"
    missing = [f for f in HEAD_FILES if not (d / f"{f}.py").is_file()]
    if missing:
        sys.exit(f"{d}: LeRobot's GR00T action head files are missing: {missing}")

    def package(name, path=None):
        m = types.ModuleType(name)
        m.__path__ = [str(path)] if path else []
        sys.modules[name] = m

    for name, path in [("lerobot", None), ("lerobot.utils", None), ("lerobot.policies", None),
                       ("lerobot.policies.groot", d.parent), ("lerobot.policies.groot.action_head", d)]:
        package(name, path)
    iu = types.ModuleType("lerobot.utils.import_utils")
    iu._transformers_available = True  # transformers is installed: the head imports its classes
    sys.modules[iu.__name__] = iu
    mods = {}
    for f in HEAD_FILES:
        name = f"lerobot.policies.groot.action_head.{f}"
        spec = importlib.util.spec_from_file_location(name, d / f"{f}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
        mods[f] = mod
    fm = mods["flow_matching_action_head"]
    return types.SimpleNamespace(Config=fm.FlowmatchingActionHeadConfig, Head=fm.FlowmatchingActionHead, dir=d)


def tiny_head_config(variant: str) -> dict:
    """A small `action_head_cfg` of the real architecture (16 interleaved DiT blocks). The VL tokens
    are 48 wide (the backbone's projection), the DiT 64 wide."""
    cfg = {
        "action_dim": 6,
        "action_horizon": 16,
        "add_pos_embed": True,
        "backbone_embedding_dim": 48,
        "diffusion_model_cfg": {
            "attention_head_dim": 16,
            "cross_attention_dim": 48,
            "dropout": 0.2,
            "final_dropout": True,
            "interleave_self_attention": True,
            "norm_type": "ada_norm",
            "num_attention_heads": 4,
            "num_layers": 16,
            "output_dim": 32,
            "positional_embeddings": None,
        },
        "hidden_size": 32,
        "input_embedding_dim": 64,
        "max_action_dim": 6,
        "max_num_embodiments": 3,
        "max_seq_len": 32,
        "max_state_dim": 10,
        "model_dtype": "float32",
        "noise_beta_alpha": 1.5,
        "noise_beta_beta": 1.0,
        "noise_s": 0.999,
        "num_inference_timesteps": 8,
        "num_timestep_buckets": 1000,
        "tune_diffusion_model": True,
        "tune_projector": True,
    }
    if variant == "n1":
        # No VL LayerNorm / self-attention, no future tokens: LeRobot's head is then a GR00T-N1 head.
        cfg.update(use_vlln=False, vl_self_attention_cfg=None, num_target_vision_tokens=0)
    else:
        cfg.update(
            use_vlln=True,
            num_target_vision_tokens=4,
            vl_self_attention_cfg={"attention_head_dim": 12, "dropout": 0.2, "final_dropout": True,
                                   "num_attention_heads": 4, "num_layers": 2, "positional_embeddings": None},
        )
    return cfg


def build_head(up: types.SimpleNamespace, cfg: dict, seed: int = 0):
    """LeRobot's head for `cfg` in eval mode, every parameter random (LeRobot initialises biases and
    LayerNorm affines to constants; random ones make the comparison check every tensor)."""
    torch.manual_seed(seed)
    with contextlib.redirect_stdout(io.StringIO()):  # the constructors print parameter counts
        head = up.Head(up.Config(**cfg))
    with torch.no_grad():
        for p in head.parameters():
            p.copy_(0.2 * torch.randn_like(p))
    return head.eval()


# ------------------------------------------------------------------ checkpoint export, drop-in


def head_config_dict(head) -> dict:
    """The head's `action_head_cfg`: every field of its FlowmatchingActionHeadConfig (defaults
    included) and the extra keys it was built with (e.g. `max_state_dim`), without
    PretrainedConfig's own bookkeeping keys."""
    c = head.config
    own = set(PretrainedConfig().to_dict())
    keys = {f.name for f in dataclasses.fields(type(c))} | (set(c.to_dict()) - own)
    return {k: getattr(c, k) for k in sorted(keys) if hasattr(c, k)}


def export_checkpoint(head, out_dir) -> pathlib.Path:
    """Writes a LeRobot GR00T action head as a checkpoint folder acg loads: `config.json` with the
    head's `action_head_cfg` and `model.safetensors` with its tensors under `action_head.` (the
    names GR00T checkpoints use). Tensors with no elements are left out: they hold no weights (an
    N1-equivalent head's `future_tokens` table has 0 rows)."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = head_config_dict(head)
    variant_n15 = bool(cfg.get("use_vlln")) or int(cfg.get("num_target_vision_tokens") or 0) > 0
    config = {
        "action_head_cfg": cfg,
        "action_dim": cfg["action_dim"],
        "action_horizon": cfg["action_horizon"],
        "architectures": ["GR00T_N1_5" if variant_n15 else "GR00T_N1"],
        "model_type": "gr00t_n1_5" if variant_n15 else "gr00t_n1",
        "model_dtype": "float32",
    }
    (out / "config.json").write_text(json.dumps(config, indent=2, sort_keys=True))
    tensors = {f"action_head.{k}": v.detach().contiguous().cpu()
               for k, v in head.state_dict().items() if v.numel() > 0}
    save_file(tensors, str(out / "model.safetensors"))
    return out


class AcgActionHead:
    """Stands in for `FlowmatchingActionHead.get_action`: same arguments (LeRobot's backbone output
    and action input), same result (`BatchFeature(action_pred=[B, T, A])`), computed by acg.

    The initial noise is drawn with `torch.randn` exactly as LeRobot's `get_action` draws it, so a
    seeded torch run gives the same actions as before the swap (with `guidance="vanilla"`). The
    backbone's attention mask is not passed, as LeRobot's `get_action` does not use it either."""

    def __init__(self, checkpoint_dir, device="cpu", **sample_kwargs):
        self.policy = acg.Policy(checkpoint_dir, device=device)
        self.sample_kwargs = sample_kwargs

    def get_action(self, backbone_output, action_input):
        vl = backbone_output["backbone_features"]
        c = self.policy.config
        noise = torch.randn(size=(vl.shape[0], c["horizon"], c["action_dim"]), dtype=vl.dtype, device=vl.device)
        state = action_input["state"]
        state = state[:, 0] if state.dim() == 3 else state  # LeRobot passes [B, 1, max_state_dim]
        actions = self.policy.sample(
            vl.detach().float().cpu().numpy(),
            state.detach().float().cpu().numpy(),
            action_input["embodiment_id"].detach().cpu().numpy(),
            noise=noise.float().cpu().numpy(),
            **self.sample_kwargs,
        )
        return BatchFeature(data={"action_pred": torch.from_numpy(actions).to(device=vl.device, dtype=vl.dtype)})


def use_acg(groot_model, checkpoint_dir, device="cpu", **sample_kwargs) -> AcgActionHead:
    """Makes `groot_model.action_head.get_action` (LeRobot's GR00TN15, i.e.
    `GrootPolicy._groot_model`, or anything holding the head as `.action_head`) run in acg, with
    `sample_kwargs` (guidance, scale, blocks, steps, …) for every chunk."""
    stand_in = AcgActionHead(checkpoint_dir, device=device, **sample_kwargs)
    groot_model.action_head.get_action = stand_in.get_action
    return stand_in


# ------------------------------------------------------------------ the demonstration


def rel_l2(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variant", choices=["n1", "n1.5"], default="n1.5")
    ap.add_argument("--lerobot", help="folder holding LeRobot 0.4.4's lerobot/ package")
    ap.add_argument("--out", help="checkpoint folder to write (default: a temporary one)")
    args = ap.parse_args()

    root = lerobot_root(args.lerobot)
    up = load_lerobot_head(root)
    cfg = tiny_head_config(args.variant)
    head = build_head(up, cfg)
    print(f"LeRobot head: {up.dir / 'flow_matching_action_head.py'}")
    print(f"  FlowmatchingActionHead, variant {args.variant}: use_vlln={cfg['use_vlln']}, "
          f"num_target_vision_tokens={cfg['num_target_vision_tokens']}, "
          f"{sum(p.numel() for p in head.parameters())} parameters")

    tmp = tempfile.TemporaryDirectory()
    ckpt = export_checkpoint(head, args.out or pathlib.Path(tmp.name) / "lerobot-groot-head")
    print(f"checkpoint: {ckpt} (config.json, model.safetensors)")
    policy = acg.Policy(ckpt, device="cpu")
    print(f"acg.Policy: {policy}")

    # Backbone output and action input as LeRobot's GR00TN15.get_action hands them to the head.
    g = torch.Generator().manual_seed(1)
    b, s = 2, 11
    backbone_output = BatchFeature(data={
        "backbone_features": torch.randn(b, s, cfg["backbone_embedding_dim"], generator=g),
        "backbone_attention_mask": torch.ones(b, s, dtype=torch.long),
    })
    action_input = BatchFeature(data={
        "state": torch.randn(b, 1, cfg["max_state_dim"], generator=g),
        "embodiment_id": torch.tensor([0, 2]),
    })
    vl = backbone_output["backbone_features"].numpy()
    state = action_input["state"][:, 0].numpy()
    ids = action_input["embodiment_id"].numpy()

    # The same noise on both sides: get_action draws it with torch.randn right after the seed.
    torch.manual_seed(123)
    noise = torch.randn(b, cfg["action_horizon"], cfg["action_dim"]).numpy()
    torch.manual_seed(123)
    # LeRobot's get_action replaces backbone_output["backbone_features"] in place with the
    # vlln + VL self-attention output (process_backbone_output): give it a copy, so that the raw
    # backbone features stay what the engine (and the swapped call below) take.
    ref = head.get_action(BatchFeature(data=dict(backbone_output)), action_input)["action_pred"].numpy()

    ours = policy.sample(vl, state, ids, noise=noise, guidance="vanilla")
    err = rel_l2(ours, ref)
    ok = err <= TOL
    print(f"policy.sample(backbone_features, …, guidance='vanilla') vs LeRobot get_action, same noise:")
    print(f"  actions {list(ours.shape)}, relative L2 {err:.2e} (max |Δ| {np.abs(ours - ref).max():.2e}) "
          f"{'OK' if ok else 'MISMATCH'} (≤ {TOL:g})")

    acg_actions = policy.sample(vl, state, ids, noise=noise)  # guidance="acg", the checkpoint's defaults
    d = policy.config["acg_defaults"]
    print(f"ACG (s = {d['scale']}, blocks {d['blocks']}): JerkRMS per chunk "
          f"vanilla {np.round(acg.jerk_rms(ours), 3).tolist()} → acg {np.round(acg.jerk_rms(acg_actions), 3).tolist()}")

    # The drop-in: LeRobot's call path, now served by acg.
    model = types.SimpleNamespace(action_head=head)  # stands for GrootPolicy._groot_model
    use_acg(model, ckpt, guidance="vanilla")
    torch.manual_seed(123)
    swapped = model.action_head.get_action(backbone_output, action_input)["action_pred"].numpy()
    err2 = rel_l2(swapped, ref)
    ok2 = err2 <= TOL
    print(f"after use_acg(...): model.action_head.get_action runs in acg: relative L2 to LeRobot's "
          f"{err2:.2e} {'OK' if ok2 else 'MISMATCH'}")
    return 0 if ok and ok2 else 1


if __name__ == "__main__":
    sys.exit(main())
