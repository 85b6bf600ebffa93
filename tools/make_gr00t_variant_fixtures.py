#!/usr/bin/env python3
"""Write the tiny GR00T-N1.5 / N1.6 / N1.7 golden fixtures from the upstream PyTorch modules.

    /work/pyenv-lerobot/bin/python tools/make_gr00t_variant_fixtures.py \
        [--out tests/fixtures] [--variants n1.5,n1.6,n1.7] \
        [--lerobot-044 /work/upstream/lerobot-0.4.4] [--lerobot-061 /work/upstream/lerobot-0.6.1] \
        [--isaac-gr00t /work/upstream/isaac-gr00t]

Deterministic (seeded, 1 thread) and rerunnable. Per variant it writes tests/fixtures/gr00t_n1_5/,
gr00t_n1_6/, gr00t_n1_7/ (layouts: tools/README.md):
    f32/        config.json as the real Isaac-GR00T checkpoints have it + model.safetensors
    bf16/       the same weights rounded to bf16 (N1.6: two shards + model.safetensors.index.json)
    lerobot/    (N1.5, N1.7) LeRobot's saved-policy layout: config.json `type: groot` +
                model.safetensors with the `_groot_model.` key prefix (same weights as f32/)
    cases.json, cases.safetensors   golden cases (schema of tests/fixtures/tiny)
    edge.json, edge.safetensors     inputs whose handling is a policy choice (see README)
    debug.safetensors               intermediates of one velocity evaluation
    meta.json                       variant, tiny config summary, default ACG blocks, sources (sha256)

Every expected output comes from the upstream head (tools/gr00t_upstream.py) loaded back from the
written checkpoint; vanilla outputs are additionally checked bit-for-bit against the upstream
`get_action` itself. Nothing is written for a variant whose self-checks fail (the script exits 1).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys

import torch
from safetensors import safe_open
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gr00t_upstream as gu  # noqa: E402

SEED = 20251214
HEAD = "action_head."
LEROBOT_PREFIX = "_groot_model."
ACG_SCALE = 3.0


def default_acg_blocks(num_layers: int):
    """Proposed default ACG blocks for an L-layer interleaved DiT: the depth-proportional image of
    GR00T-N1's 7, 9, 11 of 16, i.e. 2*floor((b+1)*L/32) - 1 for b in (7, 9, 11), deduplicated.
    L = 16: 7, 9, 11;  L = 32: 15, 19, 23;  L = 12: 5, 7;  L = 8: 3, 5 (docs/models/gr00t-variants.md)."""
    return sorted({2 * ((b + 1) * num_layers // 32) - 1 for b in (7, 9, 11)})


# --------------------------------------------------------------------------------------
# Tiny configs in the real config.json layouts
# --------------------------------------------------------------------------------------

# Tiny sizes: D = 24 (3 heads x 8) inside the DiT; backbone_embedding_dim `bed` != D (the real heads
# have 2048 vs 1536) so that vlln, the VL self-attention (vl_heads x vl_head_dim = bed) and the
# cross-attention K/V widths all differ from D. E = 3 embodiments. N1.5 gets bed = 20 so that its
# folder (f32 + bf16 + LeRobot f32 copies of 16 blocks) stays < 2 MB.
D, HEADS, HEAD_DIM = 24, 3, 8
HID = 16  # hidden_size = DiT output_dim
E = 3

TINY = {
    "n1.5": dict(A=6, T=16, S_max=10, layers=16, vl_layers=2, future=4, max_seq_len=32, steps=4,
                 bed=20, vl_heads=2, vl_head_dim=10),
    "n1.6": dict(A=7, T=12, S_max=9, layers=16, vl_layers=0, future=0, max_seq_len=16, steps=4,
                 bed=32, vl_heads=2, vl_head_dim=16),
    "n1.7": dict(A=8, T=10, S_max=8, layers=12, vl_layers=2, future=0, max_seq_len=16, steps=4,
                 bed=32, vl_heads=2, vl_head_dim=16),
}

FOLDER = {"n1.5": "gr00t_n1_5", "n1.6": "gr00t_n1_6", "n1.7": "gr00t_n1_7"}


def n1_5_config(t: dict, torch_dtype: str) -> dict:
    """GR00T-N1.5-3B's config.json (nvidia/GR00T-N1.5-3B) with tiny sizes; key set as released
    (plus max_num_embodiments, which the released file leaves at FlowmatchingActionHeadConfig's 32)."""
    return {
        "action_dim": t["A"],
        "action_head_cfg": {
            "action_dim": t["A"],
            "action_horizon": t["T"],
            "add_pos_embed": True,
            "backbone_embedding_dim": t["bed"],
            "diffusion_model_cfg": {
                "attention_head_dim": HEAD_DIM,
                "cross_attention_dim": t["bed"],
                "dropout": 0.2,
                "final_dropout": True,
                "interleave_self_attention": True,
                "norm_type": "ada_norm",
                "num_attention_heads": HEADS,
                "num_layers": t["layers"],
                "output_dim": HID,
                "positional_embeddings": None,
            },
            "hidden_size": HID,
            "input_embedding_dim": D,
            "max_action_dim": t["A"],
            "max_num_embodiments": E,
            "max_seq_len": t["max_seq_len"],
            "max_state_dim": t["S_max"],
            "model_dtype": "float32",
            "noise_beta_alpha": 1.5,
            "noise_beta_beta": 1.0,
            "noise_s": 0.999,
            "num_inference_timesteps": t["steps"],
            "num_target_vision_tokens": t["future"],
            "num_timestep_buckets": 1000,
            "tune_diffusion_model": True,
            "tune_projector": True,
            "use_vlln": True,
            "vl_self_attention_cfg": {
                "attention_head_dim": t["vl_head_dim"],
                "dropout": 0.2,
                "final_dropout": True,
                "num_attention_heads": t["vl_heads"],
                "num_layers": t["vl_layers"],
                "positional_embeddings": None,
            },
        },
        "action_horizon": t["T"],
        "architectures": ["GR00T_N1_5"],
        "attn_implementation": None,
        "backbone_cfg": {
            "eagle_path": "NVEagle/eagle_er-qwen3_1_7B-Siglip2_400M_stage1_5_128gpu_er_v7_1mlp_nops",
            "load_bf16": False,
            "project_to_dim": None,
            "reproject_vision": False,
            "select_layer": 12,
            "tune_llm": False,
            "tune_visual": True,
            "use_flash_attention": True,
        },
        "hidden_size": t["bed"],
        "model_dtype": "float32",
        "model_type": "gr00t_n1_5",
        "torch_dtype": torch_dtype,
        "transformers_version": "4.51.3",
    }


def _jsonable(v):
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, list):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    return v


def n1_6_config(t: dict, torch_dtype: str, up) -> dict:
    """A flat Gr00tN1d6 config.json: every Gr00tN1d6Config field at its default, the released
    GR00T-N1.6-3B values where they differ (state_dropout_prob 0.8, use_relative_action,
    apply_sincos_state_encoding, 50/128/128 shrunk), tiny sizes."""
    cfg = {}
    for f in dataclasses.fields(up.Config):
        if f.default is not dataclasses.MISSING:
            cfg[f.name] = _jsonable(f.default)
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            cfg[f.name] = _jsonable(f.default_factory())  # type: ignore[misc]
    cfg.update({
        "architectures": ["Gr00tN1d6"],
        "model_type": "Gr00tN1d6",
        "model_dtype": "bfloat16",
        "backbone_embedding_dim": t["bed"],
        "max_state_dim": t["S_max"],
        "max_action_dim": t["A"],
        "action_horizon": t["T"],
        "hidden_size": HID,
        "input_embedding_dim": D,
        "max_seq_len": t["max_seq_len"],
        "max_num_embodiments": E,
        "num_inference_timesteps": t["steps"],
        "state_dropout_prob": 0.8,
        "use_relative_action": True,
        "apply_sincos_state_encoding": True,
        "diffusion_model_cfg": {
            "positional_embeddings": None,
            "num_layers": t["layers"],
            "num_attention_heads": HEADS,
            "attention_head_dim": HEAD_DIM,
            "norm_type": "ada_norm",
            "dropout": 0.2,
            "final_dropout": True,
            "output_dim": HID,
            "interleave_self_attention": True,
        },
        "torch_dtype": torch_dtype,
        "transformers_version": "4.51.3",
    })
    return cfg


def n1_7_config(t: dict, torch_dtype: str, up) -> dict:
    """A flat Gr00tN1d7 config.json: LeRobot's GR00T_N1_7_DEFAULTS ("mirrors the public N1.7
    checkpoint config") + architectures/model_type/use_vl_self_attention as the released file has
    them, tiny sizes."""
    cfg = _jsonable(dict(up.mod.GR00T_N1_7_DEFAULTS))
    cfg.update({
        "architectures": ["Gr00tN1d7"],
        "model_type": "Gr00tN1d7",
        "use_vl_self_attention": True,
        "backbone_embedding_dim": t["bed"],
        "max_state_dim": t["S_max"],
        "max_action_dim": t["A"],
        "action_horizon": t["T"],
        "hidden_size": HID,
        "input_embedding_dim": D,
        "max_seq_len": t["max_seq_len"],
        "max_num_embodiments": E,
        "num_inference_timesteps": t["steps"],
        "diffusion_model_cfg": {
            "positional_embeddings": None,
            "num_layers": t["layers"],
            "num_attention_heads": HEADS,
            "attention_head_dim": HEAD_DIM,
            "norm_type": "ada_norm",
            "dropout": 0.2,
            "final_dropout": True,
            "output_dim": HID,
            "interleave_self_attention": True,
        },
        "vl_self_attention_cfg": {
            "positional_embeddings": None,
            "num_layers": t["vl_layers"],
            "num_attention_heads": t["vl_heads"],
            "attention_head_dim": t["vl_head_dim"],
            "dropout": 0.2,
            "final_dropout": True,
        },
        "torch_dtype": torch_dtype,
        "transformers_version": "4.57.6",
    })
    return cfg


def isaac_config(variant: str, t: dict, torch_dtype: str, up) -> dict:
    if variant == "n1.5":
        return n1_5_config(t, torch_dtype)
    if variant == "n1.6":
        return n1_6_config(t, torch_dtype, up)
    return n1_7_config(t, torch_dtype, up)


def _features(state_dim: int, action_dim: int, image_shape) -> tuple:
    inp = {
        "observation.images.front": {"type": "VISUAL", "shape": list(image_shape)},
        "observation.state": {"type": "STATE", "shape": [state_dim]},
    }
    out = {"action": {"type": "ACTION", "shape": [action_dim]}}
    return inp, out


def lerobot_config(variant: str, t: dict, base_model_path: str) -> dict:
    """config.json of a LeRobot saved GrootPolicy (draccus dump of GrootConfig: `type` first, then the
    PreTrainedConfig fields, then GrootConfig's), as LeRobot 0.4.4 (N1.5) / 0.6.1 (N1.7) write it.
    LeRobot builds the head from `base_model_path`'s config.json; here that is the sibling Isaac-style
    folder (a relative path, resolved against this folder by the engine)."""
    if variant == "n1.5":
        inp, out = _features(t["S_max"] - 2, t["A"] - 1, (3, 224, 224))
        return {
            "type": "groot",
            "n_obs_steps": 1,
            "input_features": inp,
            "output_features": out,
            "device": "cuda",
            "use_amp": False,
            "use_peft": False,
            "push_to_hub": False,
            "repo_id": None,
            "private": None,
            "tags": None,
            "license": None,
            "pretrained_path": None,
            "chunk_size": t["T"],
            "n_action_steps": t["T"],
            "max_state_dim": t["S_max"],
            "max_action_dim": t["A"],
            "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"},
            "image_size": [224, 224],
            "base_model_path": base_model_path,
            "tokenizer_assets_repo": "lerobot/eagle2hg-processor-groot-n1p5",
            "embodiment_tag": "new_embodiment",
            "tune_llm": False,
            "tune_visual": False,
            "tune_projector": True,
            "tune_diffusion_model": True,
            "lora_rank": 0,
            "lora_alpha": 16,
            "lora_dropout": 0.1,
            "lora_full_model": False,
            "optimizer_lr": 0.0001,
            "optimizer_betas": [0.95, 0.999],
            "optimizer_eps": 1e-08,
            "optimizer_weight_decay": 1e-05,
            "warmup_ratio": 0.05,
            "use_bf16": True,
            "video_backend": "decord",
            "balance_dataset_weights": True,
            "balance_trajectory_weights": True,
            "dataset_paths": None,
            "output_dir": "./tmp/gr00t",
            "save_steps": 1000,
            "max_steps": 10000,
            "batch_size": 32,
            "dataloader_num_workers": 8,
            "report_to": "wandb",
            "resume": False,
        }
    inp, out = _features(t["S_max"] - 2, t["A"] - 2, (3, 256, 256))
    return {
        "type": "groot",
        "n_obs_steps": 1,
        "input_features": inp,
        "output_features": out,
        "device": "cuda",
        "use_amp": False,
        "use_peft": False,
        "push_to_hub": False,
        "repo_id": None,
        "private": None,
        "tags": None,
        "license": None,
        "pretrained_path": None,
        "pretrained_revision": None,
        "chunk_size": t["T"],
        "n_action_steps": t["T"],
        "max_state_dim": t["S_max"],
        "max_action_dim": t["A"],
        "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "IDENTITY", "ACTION": "IDENTITY"},
        "base_model_path": base_model_path,
        "action_decode_transform": None,
        "embodiment_tag": "new_embodiment",
        "tune_llm": False,
        "tune_visual": False,
        "tune_projector": True,
        "tune_diffusion_model": True,
        "tune_vlln": True,
        "tune_top_llm_layers": 0,
        "num_inference_timesteps": None,
        "rtc_ramp_rate": None,
        "use_flash_attention": False,
        "use_relative_actions": False,
        "relative_exclude_joints": [],
        "optimizer_lr": 0.0001,
        "optimizer_betas": [0.9, 0.999],
        "optimizer_eps": 1e-08,
        "optimizer_weight_decay": 1e-05,
        "warmup_ratio": 0.05,
        "use_bf16": True,
        "model_params_fp32": True,
        "image_size": [256, 256],
        "tokenizer_assets_repo": None,
        "lora_rank": 0,
        "lora_alpha": 16,
        "lora_dropout": 0.1,
        "lora_full_model": False,
        "video_backend": "decord",
        "balance_dataset_weights": True,
        "balance_trajectory_weights": True,
        "dataset_paths": None,
        "output_dir": "./tmp/gr00t",
        "save_steps": 1000,
        "max_steps": 10000,
        "batch_size": 32,
        "dataloader_num_workers": 8,
        "report_to": "wandb",
        "resume": False,
    }


# --------------------------------------------------------------------------------------
# Random weights: activations O(1) through all blocks, every parameter (LayerNorm affine too) random
# --------------------------------------------------------------------------------------


def init_random_(head, gen: torch.Generator) -> None:
    """All normal, mean 0 unless said:
    - nn.Linear weight [out,in]: std 1/sqrt(in), bias std 0.05; AdaLN `norm1.linear` and `proj_out_1`
      weight std 0.5/sqrt(in), bias 0.1; residual-branch outputs `to_out.0`, `ff.net.2` std 0.5/sqrt(in)
    - LayerNorm weight 1 + 0.2 N(0,1), bias 0.1 N(0,1) (vlln and the VL self-attention norms)
    - category-specific W [E,in,out] std 1/sqrt(in), b std 0.1
    - position_embedding, future_tokens, mask_token std 0.5
    """
    with torch.no_grad():
        for name, p in head.named_parameters():
            def randn(std, mean=0.0):
                return torch.randn(p.shape, generator=gen, dtype=torch.float32) * std + mean

            leaf = name.rsplit(".", 1)[-1]
            is_ln = (name.startswith("vlln.") or ".norm1." in name or ".norm3." in name) and p.dim() == 1 \
                and "norm1.linear" not in name
            if name in ("position_embedding.weight", "future_tokens.weight", "mask_token"):
                p.copy_(randn(0.5))
            elif is_ln and leaf == "weight":
                p.copy_(randn(0.2, 1.0))
            elif is_ln and leaf == "bias":
                p.copy_(randn(0.1))
            elif leaf == "W":
                p.copy_(randn(1.0 / math.sqrt(p.shape[1])))
            elif leaf == "b":
                p.copy_(randn(0.1))
            elif leaf == "weight" and p.dim() == 2:
                small = ("norm1.linear" in name or "proj_out_1" in name or "to_out.0" in name
                         or "ff.net.2" in name)
                p.copy_(randn((0.5 if small else 1.0) / math.sqrt(p.shape[1])))
            elif leaf == "bias":
                ada = "norm1.linear" in name or "proj_out_1" in name
                p.copy_(randn(0.1 if ada else 0.05))
            else:
                raise RuntimeError(f"unhandled parameter {name} {tuple(p.shape)}")


def backbone_tensors(variant: str, gen: torch.Generator, dtype: torch.dtype) -> dict:
    """A few VLM tensors with the real checkpoints' names (never read by the engine), one int64."""
    r = lambda *s: torch.randn(*s, generator=gen).to(dtype)  # noqa: E731
    if variant == "n1.5":
        return {
            "backbone.eagle_model.language_model.model.embed_tokens.weight": r(12, 8),
            "backbone.eagle_model.vision_model.vision_model.embeddings.patch_embedding.weight": r(8, 3, 2, 2),
            "backbone.eagle_model.mlp1.0.weight": r(16),
            "backbone.eagle_model.vision_model.vision_model.embeddings.position_ids":
                torch.arange(6, dtype=torch.int64)[None, :],
        }
    if variant == "n1.6":
        return {
            "backbone.model.language_model.model.embed_tokens.weight": r(12, 8),
            "backbone.model.vision_model.vision_model.embeddings.patch_embedding.weight": r(8, 3, 2, 2),
            "backbone.model.mlp1.0.weight": r(16),
            "backbone.model.vision_model.vision_model.embeddings.position_ids":
                torch.arange(6, dtype=torch.int64)[None, :],
        }
    return {
        "backbone.model.model.language_model.embed_tokens.weight": r(12, 8),
        "backbone.model.lm_head.weight": r(12, 8),
        "backbone.model.model.visual.patch_embed.proj.weight": r(8, 3, 2, 2, 2),
        "backbone.model.model.visual.pos_embed.weight": r(4, 8),
    }


# --------------------------------------------------------------------------------------
# Checkpoint I/O
# --------------------------------------------------------------------------------------


def _clear_dir(d: str) -> None:
    if os.path.isdir(d):
        shutil.rmtree(d)
    os.makedirs(d)


def _write_json(path: str, obj) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")


def write_single(d: str, tensors: dict, cfg_json: dict) -> None:
    _clear_dir(d)
    _write_json(os.path.join(d, "config.json"), cfg_json)
    save_file({k: v.contiguous() for k, v in tensors.items()}, os.path.join(d, "model.safetensors"),
              metadata={"format": "pt"})


def write_sharded(d: str, tensors: dict, cfg_json: dict) -> None:
    """Two shards, action head split across both: backbone + timestep encoder + DiT blocks 0..7 in
    shard 1, the rest in shard 2 (real GR00T checkpoints are sharded the same way, by size)."""
    _clear_dir(d)
    _write_json(os.path.join(d, "config.json"), cfg_json)
    names = ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"]
    shards = [{}, {}]
    for k, v in tensors.items():
        first = k.startswith("backbone.") or k.startswith(HEAD + "model.timestep_encoder.")
        if k.startswith(HEAD + "model.transformer_blocks."):
            first = int(k.split(".")[3]) < 8
        shards[0 if first else 1][k] = v.contiguous()
    weight_map, total = {}, 0
    for name, shard in zip(names, shards):
        save_file(shard, os.path.join(d, name), metadata={"format": "pt"})
        for k, v in shard.items():
            weight_map[k] = name
            total += v.numel() * v.element_size()
    _write_json(os.path.join(d, "model.safetensors.index.json"),
                {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))})


def read_tensors(d: str, prefix: str) -> dict:
    """Tensors named prefix* from model.safetensors or the shards of the index, prefix removed."""
    index = os.path.join(d, "model.safetensors.index.json")
    if os.path.exists(index):
        with open(index) as f:
            wm = json.load(f)["weight_map"]
        files = sorted(set(wm.values()))
    else:
        files = ["model.safetensors"]
    out = {}
    for fn in files:
        with safe_open(os.path.join(d, fn), framework="pt") as f:
            for k in f.keys():
                if k.startswith(prefix):
                    out[k[len(prefix):]] = f.get_tensor(k)
    return out


def load_checkpoint(d: str, variant: str, up_kw: dict):
    """(head, raw tensors): an upstream head built from a written folder the way its layout says:
    Isaac-style config.json directly; LeRobot `type: groot` through base_model_path's config.json
    and the `_groot_model.action_head.` tensors."""
    with open(os.path.join(d, "config.json")) as f:
        cfg = json.load(f)
    if cfg.get("type") == "groot":
        base = cfg["base_model_path"]
        base = base if os.path.isabs(base) else os.path.normpath(os.path.join(d, base))
        with open(os.path.join(base, "config.json")) as f:
            head_cfg = json.load(f)
        tensors = read_tensors(d, LEROBOT_PREFIX + HEAD)
        if cfg.get("num_inference_timesteps") is not None:  # LeRobot 0.6.1's override knob
            head_cfg = dict(head_cfg, num_inference_timesteps=cfg["num_inference_timesteps"])
    else:
        head_cfg = cfg
        tensors = read_tensors(d, HEAD)
    head = gu.build_head(variant, head_cfg, {k: v.float() for k, v in tensors.items()}, **up_kw)
    return head, tensors


# --------------------------------------------------------------------------------------
# Observations
# --------------------------------------------------------------------------------------


def _mask_u8(rows):
    return torch.tensor(rows, dtype=torch.uint8)


def make_obs(gen, variant: str, t: dict):
    """Named observations (B = 2, embodiments 0 and 2 unless said). Raw VL features are
    2 N(0,1) + 0.5 so that vlln has something to normalise. N1.6/N1.7 observations carry
    vl_attention_mask and image_mask (u8, 1 = real token / image token)."""
    def vl(B, S):
        return torch.randn(B, S, t["bed"], generator=gen) * 2.0 + 0.5

    def st(B, sd):
        return torch.randn(B, sd, generator=gen)

    obs = {}
    S = 14
    # item 0: 3 text, 6 image, 5 text; item 1: 2 text, 4 image, 2 text, 4 image, 2 text
    img = [[0, 0, 0, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0],
           [0, 0, 1, 1, 1, 1, 0, 0, 1, 1, 1, 1, 0, 0]]
    ones = [[1] * S, [1] * S]
    obs["b2"] = dict(vl_embeds=vl(2, S), state=st(2, t["S_max"] - 2),
                     embodiment_id=torch.tensor([0, 2], dtype=torch.int64))
    if variant != "n1.5":
        obs["b2"]["vl_attention_mask"] = _mask_u8(ones)
        obs["b2"]["image_mask"] = _mask_u8(img)
        # padding: item 0 right-padded by 3 (its last text tokens), item 1 left-padded by 2; the
        # padded rows hold arbitrary features (a real backbone computes something there too).
        m = dict(obs["b2"])
        m["vl_attention_mask"] = _mask_u8([[1] * 11 + [0] * 3, [0] * 2 + [1] * 12])
        m["image_mask"] = _mask_u8([[0, 0, 0, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0],
                                    [0, 0, 1, 1, 1, 1, 0, 0, 1, 1, 1, 1, 0, 0]])
        obs["b2m"] = m
        # unconditional observation for CFG: other tokens, another count, its own masks
        obs["uncond"] = dict(vl_embeds=vl(2, 6), vl_attention_mask=_mask_u8([[1] * 6, [1] * 5 + [0]]),
                             image_mask=_mask_u8([[0, 1, 1, 1, 0, 0], [0, 0, 1, 1, 1, 0]]))
        # edge: item 1 has no image token at all (its image blocks see no key)
        e = dict(obs["b2"])
        e["image_mask"] = _mask_u8([img[0], [0] * S])
        obs["noimg"] = e
    else:
        obs["uncond"] = dict(vl_embeds=vl(2, 6))
    return obs


def make_noise(gen, B, t):
    return torch.randn(B, t["T"], t["A"], generator=gen)


# --------------------------------------------------------------------------------------
# Cases
# --------------------------------------------------------------------------------------


def case_list(variant: str, t: dict):
    """(name, model, guidance, scale, blocks, steps, obs, extra)."""
    L = t["layers"]
    d = default_acg_blocks(L)
    other = {"n1.5": [1, 5, 13], "n1.6": [3, 13], "n1.7": [1, 9, 11]}[variant]
    N = t["steps"]
    c = [
        ("vanilla", "f32", "vanilla", 1.0, [], N, "b2", {}),
        ("vanilla_8steps", "f32", "vanilla", 1.0, [], 8, "b2", {}),
        ("acg", "f32", "acg", ACG_SCALE, d, N, "b2", {}),
        (f"acg_s2_blocks_{'_'.join(map(str, other))}", "f32", "acg", 2.0, other, N, "b2", {}),
        ("acg_8steps", "f32", "acg", ACG_SCALE, d, 8, "b2", {}),
        ("acg_s1", "f32", "acg", 1.0, d, N, "b2", {}),
        ("incoherent", "f32", "incoherent", 1.0, d, N, "b2", {}),
        ("cfg_s2", "f32", "cfg", 2.0, [], N, "b2", {"uncond": "uncond"}),
        ("wng", "f32", "wng", ACG_SCALE, [2] + d, N, "b2", {"sigma": 0.5}),
        ("smooth_action", "f32", "smooth-action", 1.0, [], N, "b2", {"sigma": 1.0}),
        ("bf16_vanilla", "bf16", "vanilla", 1.0, [], N, "b2", {}),
        ("bf16_acg", "bf16", "acg", ACG_SCALE, d, N, "b2", {}),
    ]
    if variant in ("n1.5", "n1.7"):
        c += [("lerobot_vanilla", "lerobot", "vanilla", 1.0, [], N, "b2", {}),
              ("lerobot_acg", "lerobot", "acg", ACG_SCALE, d, N, "b2", {})]
    if variant != "n1.5":
        c += [
            ("masked_vanilla", "f32", "vanilla", 1.0, [], N, "b2m", {}),
            ("masked_acg", "f32", "acg", ACG_SCALE, d, N, "b2m", {}),
            ("masked_incoherent", "f32", "incoherent", 1.0, d, N, "b2m", {}),
            ("masked_vanilla_bool", "f32", "vanilla", 1.0, [], N, "b2m", {"mask_dtype": "bool"}),
            ("masked_vanilla_i64", "f32", "vanilla", 1.0, [], N, "b2m", {"mask_dtype": "i64"}),
            ("bf16_masked_acg", "bf16", "acg", ACG_SCALE, d, N, "b2m", {}),
        ]
    return c


def edge_list(variant: str, t: dict):
    N = t["steps"]
    if variant == "n1.5":
        return [("mask_ignored", "f32", "vanilla", 1.0, [], N, "b2", {"ignored_mask": True})]
    return [("no_image_tokens", "f32", "vanilla", 1.0, [], N, "noimg", {}),
            ("no_image_tokens_acg", "f32", "acg", ACG_SCALE, default_acg_blocks(t["layers"]), N, "noimg", {})]


def _mask_as(m: torch.Tensor, dtype: str) -> torch.Tensor:
    return {"u8": m.to(torch.uint8), "bool": m.to(torch.bool), "i64": m.to(torch.int64)}[dtype]


def rel(a, b):
    return float((a - b).norm() / b.norm())


def run_case(head, variant, t, case, obs, noise, wng_noise):
    name, model, guidance, scale, blocks, steps, ok, extra = case
    o = obs[ok]
    kw = dict(vl_attention_mask=o.get("vl_attention_mask"), image_mask=o.get("image_mask"))
    if guidance == "cfg":
        u = obs[extra["uncond"]]
        kw.update(vl_embeds_uncond=u["vl_embeds"], vl_attention_mask_uncond=u.get("vl_attention_mask"),
                  image_mask_uncond=u.get("image_mask"))
    if guidance == "wng":
        kw["wng_noise"] = wng_noise
    if "sigma" in extra:
        kw["sigma"] = extra["sigma"]
    return gu.sample(head, variant, o["vl_embeds"], o["state"], o["embodiment_id"], noise, steps,
                     guidance=guidance, scale=scale, blocks=blocks, **kw)


# --------------------------------------------------------------------------------------
# Debug intermediates
# --------------------------------------------------------------------------------------


def debug_intermediates(head, variant, o, noise, blocks) -> dict:
    """Item 0 of `vanilla` at step 0 (bucket 0): the per-chunk features and every block's output."""
    out = {}
    sl = slice(0, 1)
    vl = o["vl_embeds"][sl]
    vm = o.get("vl_attention_mask")
    im = o.get("image_mask")
    vm = vm[sl] if vm is not None else None
    im = im[sl] if im is not None else None
    ids = o["embodiment_id"][sl].long()
    with torch.no_grad():
        out["vlln_out"] = head.vlln(vl.float())
        bo, sf = gu.encode_chunk(head, variant, vl, o["state"][sl], ids, vm, im)
        out["vl_features"] = bo["backbone_features"]  # after vlln (+ VL self-attention)
        out["state_token"] = sf
        ts = torch.zeros(1, dtype=torch.long)
        out["temb"] = head.model.timestep_encoder(ts)
        captured = {}
        hooks = [blk.register_forward_hook(lambda m, a, r, i=i: captured.__setitem__(i, r))
                 for i, blk in enumerate(head.model.transformer_blocks)]
        pre = head.model.transformer_blocks[0].register_forward_pre_hook(
            lambda m, a: captured.__setitem__("in", a[0]))
        try:
            out["velocity"] = gu.velocity(head, variant, noise[sl], ts, sf, bo, ids)
        finally:
            for h in hooks:
                h.remove()
            pre.remove()
        out["block_input"] = captured["in"]
        for i in range(len(head.model.transformer_blocks)):
            out[f"block_{i:02d}_out"] = captured[i]
        with gu.incoherent_attention(head, blocks):
            out["velocity_incoherent_" + "_".join(map(str, blocks))] = gu.velocity(
                head, variant, noise[sl], ts, sf, bo, ids)
    return {k: v.detach().float().contiguous() for k, v in out.items()}


# --------------------------------------------------------------------------------------
# One variant
# --------------------------------------------------------------------------------------


class Checks:
    def __init__(self, variant):
        self.variant, self.items = variant, []

    def __call__(self, desc, ok):
        self.items.append((desc, bool(ok)))
        print(f"  {'ok  ' if ok else 'FAIL'} [{self.variant}] {desc}")

    @property
    def ok(self):
        return all(ok for _, ok in self.items)


def build_variant(variant: str, out_root: str, up_kw: dict) -> bool:
    t = TINY[variant]
    up = gu.load_variant(variant, **up_kw)
    folder = os.path.join(out_root, FOLDER[variant])
    tmp = folder + ".tmp"
    _clear_dir(tmp)
    print(f"== {variant}: {FOLDER[variant]} (D={D}, backbone_embedding_dim={t['bed']}, {t['layers']} DiT layers, "
          f"VL self-attention {t['vl_layers']} layers, T={t['T']}, A={t['A']}, max_state_dim={t['S_max']})")

    gen = torch.Generator().manual_seed(SEED + VARIANTS_SEED[variant])
    head0 = gu.build_head(variant, isaac_config(variant, t, "float32", up), **up_kw)
    init_random_(head0, gen)
    sd = {HEAD + k: v.detach().clone() for k, v in head0.state_dict().items()}
    nparam = sum(v.numel() for v in sd.values())
    bb_state = gen.get_state()
    for dname, dtype, tdt in (("f32", torch.float32, "float32"), ("bf16", torch.bfloat16, "bfloat16")):
        gen.set_state(bb_state)
        tensors = backbone_tensors(variant, gen, dtype)
        tensors.update({k: v.to(dtype) for k, v in sd.items()})
        cfg = isaac_config(variant, t, tdt, up)
        if dname == "bf16" and variant == "n1.6":
            write_sharded(os.path.join(tmp, dname), tensors, cfg)
        else:
            write_single(os.path.join(tmp, dname), tensors, cfg)
    if variant in ("n1.5", "n1.7"):
        gen.set_state(bb_state)
        bb = backbone_tensors(variant, gen, torch.float32)
        tensors = {LEROBOT_PREFIX + k: v for k, v in bb.items()}
        tensors.update({LEROBOT_PREFIX + k: v for k, v in sd.items()})
        d = os.path.join(tmp, "lerobot")
        _clear_dir(d)
        _write_json(os.path.join(d, "config.json"), lerobot_config(variant, t, "../f32"))
        save_file({k: v.contiguous() for k, v in tensors.items()}, os.path.join(d, "model.safetensors"))

    chk = Checks(variant)
    models = {}
    raw = {}
    for m in ("f32", "bf16") + (("lerobot",) if variant in ("n1.5", "n1.7") else ()):
        models[m], raw[m] = load_checkpoint(os.path.join(tmp, m), variant, up_kw)
    chk("f32 checkpoint loads back bit-identical to the generated weights",
        all(torch.equal(models["f32"].state_dict()[k[len(HEAD):]], v) for k, v in sd.items()))
    chk("bf16 checkpoint == f32 rounded to bf16 (every action-head tensor)",
        all(raw["bf16"][k].dtype == torch.bfloat16 and torch.equal(raw["bf16"][k], raw["f32"][k].to(torch.bfloat16))
            for k in raw["f32"]) and set(raw["bf16"]) == set(raw["f32"]))
    if "lerobot" in models:
        chk("LeRobot layout holds the f32 tensors under `_groot_model.action_head.`",
            set(raw["lerobot"]) == set(raw["f32"]) and all(torch.equal(raw["lerobot"][k], raw["f32"][k]) for k in raw["f32"]))

    ogen = torch.Generator().manual_seed(SEED + 100 + VARIANTS_SEED[variant])
    obs = make_obs(ogen, variant, t)
    noise = make_noise(ogen, 2, t)
    L = 1 + t["future"] + t["T"]
    wblocks = [2] + default_acg_blocks(t["layers"])
    wng_noise = 0.5 * torch.randn(t["steps"], len(wblocks), 2, L, D, generator=ogen)

    cases_json, cases_st, results = [], {}, {}
    edge_json, edge_st = [], {}

    def record(case, acts, js, st):
        name, model, guidance, scale, blocks, steps, ok, extra = case
        o = obs[ok]
        entry = {"name": name, "model": model, "guidance": guidance, "scale": float(scale),
                 "blocks": list(blocks), "steps": int(steps)}
        if "sigma" in extra:
            entry["sigma"] = float(extra["sigma"])
        entry.update({"batch": int(o["vl_embeds"].shape[0]), "vl_tokens": int(o["vl_embeds"].shape[1]),
                      "state_dim": int(o["state"].shape[1]), "embodiment_id": o["embodiment_id"].tolist(),
                      "obs": ok})
        st[f"{name}.vl_embeds"] = o["vl_embeds"]
        st[f"{name}.state"] = o["state"]
        st[f"{name}.embodiment_id"] = o["embodiment_id"]
        st[f"{name}.noise"] = noise
        st[f"{name}.actions"] = acts.contiguous()
        mdt = extra.get("mask_dtype", "u8")
        if "vl_attention_mask" in o:
            st[f"{name}.vl_attention_mask"] = _mask_as(o["vl_attention_mask"], mdt)
            st[f"{name}.image_mask"] = _mask_as(o["image_mask"], mdt)
            entry["mask_dtype"] = mdt
        if extra.get("ignored_mask"):
            st[f"{name}.vl_attention_mask"] = _mask_u8([[1] * 10 + [0] * 4, [0] * 3 + [1] * 11])
            entry["mask_dtype"] = "u8"
        if guidance == "cfg":
            u = obs[extra["uncond"]]
            st[f"{name}.vl_embeds_uncond"] = u["vl_embeds"]
            entry["vl_tokens_uncond"] = int(u["vl_embeds"].shape[1])
            if "vl_attention_mask" in u:
                st[f"{name}.vl_attention_mask_uncond"] = _mask_as(u["vl_attention_mask"], mdt)
                st[f"{name}.image_mask_uncond"] = _mask_as(u["image_mask"], mdt)
        if guidance == "wng":
            st[f"{name}.wng_noise"] = wng_noise.contiguous()
        js.append(entry)

    for case in case_list(variant, t):
        acts = run_case(models[case[1]], variant, t, case, obs, noise, wng_noise)
        assert acts.shape == noise.shape and torch.isfinite(acts).all(), case[0]
        results[case[0]] = acts
        record(case, acts, cases_json, cases_st)
    edge_results = {}
    for case in edge_list(variant, t):
        acts = run_case(models[case[1]], variant, t, case, obs, noise, wng_noise)
        edge_results[case[0]] = acts
        record(case, acts, edge_json, edge_st)
        edge_json[-1]["note"] = EDGE_NOTES[case[0]]

    r = results
    m = models["f32"]
    # -- the sampler is the upstream get_action -------------------------------------------------
    for name, case in ((c[0], c) for c in case_list(variant, t) if c[2] == "vanilla"):
        o = obs[case[6]]
        ref = gu.upstream_get_action(models[case[1]], variant, o["vl_embeds"], o["state"], o["embodiment_id"],
                                     noise, case[5], o.get("vl_attention_mask"), o.get("image_mask"))
        chk(f"{name}: Euler loop == upstream get_action bit-for-bit", torch.equal(ref, r[name]))
    o2 = obs["b2"]
    chk("acg s=1 == vanilla bit-for-bit", torch.equal(r["acg_s1"], r["vanilla"]))
    pairs = [("acg", "vanilla"), (case_list(variant, t)[3][0], "acg"), ("incoherent", "vanilla"),
             ("acg_8steps", "vanilla_8steps"), ("vanilla_8steps", "vanilla"), ("cfg_s2", "vanilla"),
             ("wng", "vanilla"), ("smooth_action", "vanilla"), ("bf16_acg", "bf16_vanilla")]
    if variant != "n1.5":
        pairs += [("masked_vanilla", "vanilla"), ("masked_acg", "masked_vanilla"),
                  ("masked_incoherent", "incoherent")]
    for a, b in pairs:
        d = rel(r[a], r[b])
        chk(f"rel diff {a} vs {b} = {d:.4f} > 1e-2", d > 1e-2)
    for a, b in (("bf16_vanilla", "vanilla"), ("bf16_acg", "acg")):
        d = rel(r[a], r[b])
        chk(f"rel diff {a} vs {b} = {d:.5f}: bf16 rounding, small but nonzero", 0 < d < 0.1)
    if "lerobot" in models:
        chk("LeRobot layout gives the f32 results bit-for-bit",
            torch.equal(r["lerobot_vanilla"], r["vanilla"]) and torch.equal(r["lerobot_acg"], r["acg"]))
    if variant != "n1.5":
        chk("mask dtypes u8 / bool / i64 give the same result",
            torch.equal(r["masked_vanilla_bool"], r["masked_vanilla"]) and torch.equal(r["masked_vanilla_i64"], r["masked_vanilla"]))

    with torch.no_grad():
        bo, sf = gu.encode_chunk(m, variant, o2["vl_embeds"], o2["state"], o2["embodiment_id"],
                                 o2.get("vl_attention_mask"), o2.get("image_mask"))
        ts = torch.zeros(2, dtype=torch.long)
        v = gu.velocity(m, variant, noise, ts, sf, bo, o2["embodiment_id"])
        with gu.incoherent_attention(m, default_acg_blocks(t["layers"])):
            vic = gu.velocity(m, variant, noise, ts, sf, bo, o2["embodiment_id"])
        v2 = gu.velocity(m, variant, noise, ts, sf, bo, o2["embodiment_id"])
        chk("attention processors restored after the incoherent pass", torch.equal(v, v2))
        print(f"    step-0 rms |v| {float(v.pow(2).mean().sqrt()):.3f}, |v_ic| {float(vic.pow(2).mean().sqrt()):.3f}, "
              f"|v - v_ic| {float((v - vic).pow(2).mean().sqrt()):.3f}")
        try:
            gu.check_acg_blocks(m, [2])
            chk("an even (cross-attention) ACG block is rejected", False)
        except ValueError:
            chk("an even (cross-attention) ACG block is rejected", True)
        # CFG with uncond = cond is vanilla; WNG with zero noise is vanilla
        ccfg = gu.sample(m, variant, o2["vl_embeds"], o2["state"], o2["embodiment_id"], noise, t["steps"],
                         guidance="cfg", scale=2.0, vl_attention_mask=o2.get("vl_attention_mask"),
                         image_mask=o2.get("image_mask"), vl_embeds_uncond=o2["vl_embeds"],
                         vl_attention_mask_uncond=o2.get("vl_attention_mask"), image_mask_uncond=o2.get("image_mask"))
        chk("cfg with uncond = cond == vanilla", torch.allclose(ccfg, r["vanilla"], atol=1e-5))
        w0 = gu.sample(m, variant, o2["vl_embeds"], o2["state"], o2["embodiment_id"], noise, t["steps"],
                       guidance="wng", scale=3.0, blocks=wblocks, vl_attention_mask=o2.get("vl_attention_mask"),
                       image_mask=o2.get("image_mask"), wng_noise=torch.zeros_like(wng_noise))
        chk("wng with zero noise == vanilla", torch.allclose(w0, r["vanilla"], atol=1e-5))
        # batch consistency: every B = 2 case equals its items run alone
        for case in case_list(variant, t):
            name, model, guidance, scale, blocks, steps, ok, extra = case
            if name.startswith(("bf16_", "lerobot_", "masked_vanilla_")):
                continue
            o = obs[ok]
            worst = 0.0
            for bi in range(2):
                sub = {k: v[bi:bi + 1] for k, v in o.items()}
                subobs = dict(obs, **{ok: sub})
                if guidance == "cfg":
                    subobs[extra["uncond"]] = {k: v[bi:bi + 1] for k, v in obs[extra["uncond"]].items()}
                single = run_case(models[model], variant, t, case, subobs, noise[bi:bi + 1],
                                  wng_noise[:, :, bi:bi + 1] if guidance == "wng" else None)
                worst = max(worst, float((single[0] - r[name][bi]).abs().max()))
            chk(f"{name}: batch of 2 == items alone (max abs diff {worst:.2e})", worst < 1e-5)

        if variant != "n1.5":
            om = obs["b2m"]
            # padded tokens' features: ignored by N1.6 (masked in cross-attention), not by N1.7
            # (VL self-attention runs over all S tokens, unmasked)
            pad = om["vl_attention_mask"] == 0
            junk = om["vl_embeds"].clone()
            junk[pad] = junk[pad] * -3.0 + 7.0
            alt = gu.sample(m, variant, junk, om["state"], om["embodiment_id"], noise, t["steps"],
                            vl_attention_mask=om["vl_attention_mask"], image_mask=om["image_mask"])
            d = rel(alt, r["masked_vanilla"])
            if variant == "n1.6":
                chk(f"N1.6: features of padded tokens do not matter (rel diff {d:.2e} < 1e-6)", d < 1e-6)
            else:
                chk(f"N1.7: features of padded tokens matter through the unmasked VL self-attention "
                    f"(rel diff {d:.3f} > 1e-3)", d > 1e-3)
            # the image / non-image split matters
            swapped = gu.sample(m, variant, o2["vl_embeds"], o2["state"], o2["embodiment_id"], noise, t["steps"],
                                vl_attention_mask=o2["vl_attention_mask"], image_mask=1 - o2["image_mask"])
            d = rel(swapped, r["vanilla"])
            chk(f"swapping image / non-image tokens changes the output (rel diff {d:.3f} > 1e-2)", d > 1e-2)
            # no image token: torch 2.10's SDPA gives a zero attention output for a row with no key
            chk("no_image_tokens: finite output", torch.isfinite(edge_results["no_image_tokens"]).all())
            # cross-check the N1.6 Isaac-GR00T head against LeRobot 0.6.1's AlternateVLDiT head
            if variant == "n1.6":
                n17 = gu.load_n1_7(up_kw.get("lerobot_061", gu.DEFAULT_LEROBOT_061))
                cfg = isaac_config("n1.6", t, "float32", up)
                cfg17 = {k: v for k, v in cfg.items() if k in n17.mod.GR00T_N1_7_DEFAULTS}
                cfg17["vl_self_attention_cfg"] = {"num_layers": 0}
                h17 = gu.build_head("n1.7", cfg17, {k: v for k, v in m.state_dict().items() if k != "mask_token"},
                                    lerobot_061=up_kw.get("lerobot_061", gu.DEFAULT_LEROBOT_061))
                a = gu.sample(h17, "n1.7", om["vl_embeds"], om["state"], om["embodiment_id"], noise, t["steps"],
                              guidance="acg", blocks=default_acg_blocks(t["layers"]),
                              vl_attention_mask=om["vl_attention_mask"], image_mask=om["image_mask"])
                chk("N1.6 (Isaac-GR00T source) == LeRobot 0.6.1 AlternateVLDiT head on the same weights "
                    f"(masked_acg, max abs diff {float((a - r['masked_acg']).abs().max()):.1e})",
                    torch.allclose(a, r["masked_acg"], atol=1e-6, rtol=0))
        else:
            chk("N1.5 ignores vl_attention_mask (mask_ignored == vanilla)",
                torch.equal(edge_results["mask_ignored"], r["vanilla"]))

    dbg = debug_intermediates(m, variant, obs["b2"], noise, default_acg_blocks(t["layers"]))
    rms = {k: float(v.pow(2).mean().sqrt()) for k, v in dbg.items()}
    print("    activation rms: " + ", ".join(f"{k}={v:.2f}" for k, v in rms.items()
                                            if k.startswith("block_") or k in ("vl_features", "velocity")))
    chk("activations O(1) through the blocks (rms in [0.2, 20])",
        all(0.2 < v < 20 for k, v in rms.items() if k.startswith("block_")))
    for nm in ("vanilla", "acg"):
        a = r[nm]
        print(f"    {nm}: actions rms {float(a.pow(2).mean().sqrt()):.3f}, min {float(a.min()):.3f}, max {float(a.max()):.3f}")

    if not chk.ok:
        shutil.rmtree(tmp)
        print(f"  {variant}: self-checks FAILED, nothing written")
        return False

    save_file({k: v.clone().contiguous() for k, v in cases_st.items()}, os.path.join(tmp, "cases.safetensors"))
    _write_json(os.path.join(tmp, "cases.json"), cases_json)
    save_file({k: v.clone().contiguous() for k, v in edge_st.items()}, os.path.join(tmp, "edge.safetensors"))
    _write_json(os.path.join(tmp, "edge.json"), edge_json)
    save_file(dbg, os.path.join(tmp, "debug.safetensors"))
    blocks_info = {str(i): gu.cross_block_kind(m, variant, i) for i in range(t["layers"])}
    # the upstream files this variant's numbers come from (N1.6 also: the LeRobot 0.6.1 cross-check)
    used = {"n1.5": ("lerobot/policies/groot/action_head/",),
            "n1.6": ("gr00t/", "flow_matching_action_head.py", "groot_n1_7.py", "0.6.1"),
            "n1.7": ("groot_n1_7.py", "0.6.1")}[variant]
    if variant == "n1.5":
        keep = [p for p in gu.SOURCES if up.fm.__file__ and os.path.dirname(p) == os.path.dirname(up.fm.__file__)]
    elif variant == "n1.7":
        keep = [p for p in gu.SOURCES if os.path.dirname(p) in (os.path.dirname(up.mod.__file__),
                                                                 os.path.dirname(up.dit.__file__))]
    else:
        keep = [p for p in gu.SOURCES if any(u in p for u in used)]
    srcs = {os.path.relpath(p, "/work/upstream") if p.startswith("/work/upstream") else p: gu.SOURCES[p]
            for p in sorted(keep)}
    meta = {
        "variant": variant,
        "seed": SEED + VARIANTS_SEED[variant],
        "action_head_parameters": nparam,
        "tiny": {"input_embedding_dim": D, "num_attention_heads": HEADS, "attention_head_dim": HEAD_DIM,
                 "backbone_embedding_dim": t["bed"], "vl_self_attention_heads": t["vl_heads"],
                 "vl_self_attention_head_dim": t["vl_head_dim"], "hidden_size": HID, "num_embodiments": E,
                 "action_dim": t["A"], "action_horizon": t["T"], "max_state_dim": t["S_max"],
                 "num_layers": t["layers"], "vl_self_attention_layers": t["vl_layers"],
                 "future_tokens": t["future"], "max_seq_len": t["max_seq_len"],
                 "num_inference_timesteps": t["steps"], "dit_sequence_length": L},
        "default_acg_blocks": default_acg_blocks(t["layers"]),
        "block_kinds": blocks_info,
        "torch": torch.__version__,
        "sources_sha256": srcs,
        "n1_6_embodiment_mlp_source": getattr(up, "mlp_source", None),
    }
    _write_json(os.path.join(tmp, "meta.json"), meta)

    # reload check of what was written
    with safe_open(os.path.join(tmp, "cases.safetensors"), framework="pt") as f:
        for cj in cases_json:
            assert torch.equal(f.get_tensor(f"{cj['name']}.actions"), results[cj["name"]])
    total = 0
    for root, _, files in os.walk(tmp):
        for fn in files:
            os.chmod(os.path.join(root, fn), 0o644)
            total += os.path.getsize(os.path.join(root, fn))
    if total >= 2_000_000:
        for root, _, files in os.walk(tmp):
            for fn in files:
                print(f"    {os.path.relpath(os.path.join(root, fn), tmp)}: {os.path.getsize(os.path.join(root, fn))}")
        shutil.rmtree(tmp)
        print(f"  FAIL [{variant}] fixture folder would be {total / 1e6:.2f} MB (limit 2 MB), nothing written")
        return False
    if os.path.isdir(folder):
        shutil.rmtree(folder)
    os.rename(tmp, folder)
    print(f"  {variant}: wrote {len(cases_json)} cases + {len(edge_json)} edge cases to {folder} "
          f"({total / 1e6:.2f} MB, {nparam} action-head parameters)")
    return True


VARIANTS_SEED = {"n1.5": 15, "n1.6": 16, "n1.7": 17}

EDGE_NOTES = {
    "mask_ignored": "N1.5 get_action passes no VL mask: upstream ignores vl_attention_mask (expected == "
                    "vanilla's actions). An engine may instead reject the mask for N1.5.",
    "no_image_tokens": "item 1 has no image token, so the image cross-attention blocks see no key: torch 2.10 "
                       "SDPA returns 0 for such a row (then + to_out bias); older torch returned NaN. "
                       "An engine may reject such inputs instead.",
    "no_image_tokens_acg": "as no_image_tokens, with ACG",
}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    here = os.path.dirname(os.path.abspath(__file__))
    ap.add_argument("--out", default=os.path.join(here, "..", "tests", "fixtures"))
    ap.add_argument("--variants", default="n1.5,n1.6,n1.7")
    ap.add_argument("--lerobot-044", default=gu.DEFAULT_LEROBOT_044)
    ap.add_argument("--lerobot-061", default=gu.DEFAULT_LEROBOT_061)
    ap.add_argument("--isaac-gr00t", default=gu.DEFAULT_ISAAC_GR00T,
                    help="Isaac-GR00T checkout (for N1.6): gr00t/model/gr00t_n1d6/gr00t_n1d6.py etc.")
    args = ap.parse_args()
    torch.manual_seed(SEED)
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    up_kw = dict(lerobot_044=args.lerobot_044, lerobot_061=args.lerobot_061, isaac=args.isaac_gr00t)
    ok = True
    for v in [x for x in args.variants.split(",") if x]:
        if v not in gu.VARIANTS:
            raise SystemExit(f"unknown variant {v!r}")
        ok &= build_variant(v, os.path.abspath(args.out), up_kw)
    if not ok:
        raise SystemExit("self-checks failed")


if __name__ == "__main__":
    main()
