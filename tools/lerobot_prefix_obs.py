#!/usr/bin/env python3
"""Run a LeRobot SmolVLA / π0 / π0.5 policy's VLM prefix and write the engine's OBS file.

The prefix pass is LeRobot's own: the policy's input preparation (`prepare_images` /
`_preprocess_images`, `prepare_state`) and then `model.sample_actions` itself, stopped right
before its first denoising step. What the expert's layers read is captured on the way:

* `prefix_keys`, `prefix_values` f32 [L, B, P, kv_heads, head_dim]: the KV cache the VLM forward
  fills (SmolVLA: `past_key_values[l]["key_states" | "value_states"]`; π0/π0.5: the DynamicCache
  layers, transposed from [B, kv_heads, P, head_dim]). Keys are post-RoPE (rotated at the prefix
  positions cumsum(prefix_mask) − 1); values have no RoPE. For SmolVLA these are the VLM's keys and
  values *before* the expert's cross-attention k_proj / v_proj.
* `prefix_mask` u8 [B, P]: the prefix pad mask (`embed_prefix`'s pad_masks; 1 = valid token).
* `state` f32 [B, max_state_dim] (π0 only, which embeds state in the expert's suffix): the padded
  state passed to `sample_actions`.
* with an unconditional batch (for CFG): the same three tensors with suffix `_uncond`.

Library use (any LeRobot 0.4.x policy object, or one loaded by tools/lerobot_vla.load_policy):

    from lerobot_prefix_obs import prefix_obs, write_prefix_obs
    obs = prefix_obs(policy, batch)           # dict of tensors
    write_prefix_obs(policy, batch, "obs.safetensors", uncond_batch=None)

`batch` is what `policy.predict_action_chunk` takes after LeRobot's preprocessor: keys
`observation.images.*` [B, 3, H, W] in [0, 1], `observation.state` [B, state_dim],
`observation.language.tokens` [B, L] and `observation.language.attention_mask` [B, L].

CLI:

    python tools/lerobot_prefix_obs.py --policy DIR --batch BATCH.safetensors --out OBS.safetensors
                                       [--uncond-batch UNCOND.safetensors] [--stub-lerobot]

`--policy` is a saved-policy folder (or a hub id when the real LeRobot is installed); with
`--stub-lerobot` (or when `import lerobot` fails) the folder is loaded by tools/lerobot_vla.py from
LeRobot's module files (the test-size fixture policies need this; their VLM configs are local).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Dict, Optional

import torch

LANG_TOKENS = "observation.language.tokens"
LANG_MASK = "observation.language.attention_mask"


class _PrefixDone(Exception):
    """Raised from the first denoise_step to stop sample_actions after its prefix pass."""


def policy_family(policy) -> str:
    name = getattr(policy, "name", None) or getattr(policy.config, "type", None)
    if name not in ("smolvla", "pi0", "pi05"):
        raise ValueError(f"not a SmolVLA / π0 / π0.5 policy: {type(policy).__name__} (name {name!r})")
    return name


def prefix_inputs(policy, batch: Dict[str, torch.Tensor]) -> dict:
    """The arguments of model.sample_actions, prepared exactly as predict_action_chunk does."""
    fam = policy_family(policy)
    batch = dict(batch)
    for k in (LANG_TOKENS, LANG_MASK):
        if k not in batch:
            raise KeyError(f"batch has no {k!r} (run LeRobot's preprocessor / tokenizer first)")
    if fam == "smolvla":
        batch = policy._prepare_batch(batch)
        images, img_masks = policy.prepare_images(batch)
        return dict(images=images, img_masks=img_masks, lang_tokens=batch[LANG_TOKENS],
                    lang_masks=batch[LANG_MASK], state=policy.prepare_state(batch))
    images, img_masks = policy._preprocess_images(batch)
    if fam == "pi0":
        return dict(images=images, img_masks=img_masks, lang_tokens=batch[LANG_TOKENS],
                    lang_masks=batch[LANG_MASK], state=policy.prepare_state(batch))
    return dict(images=images, img_masks=img_masks, tokens=batch[LANG_TOKENS], masks=batch[LANG_MASK])


@torch.no_grad()
def capture_prefix(model, family: str, inputs: dict) -> dict:
    """Run model.sample_actions(**inputs) up to its first denoise_step; return the captured
    prefix KV cache (as the upstream object), the prefix pad mask and the sample_actions inputs."""
    cap = {}
    inner = model.vlm_with_expert if family == "smolvla" else model.paligemma_with_expert
    orig_forward, orig_embed = inner.forward, model.embed_prefix

    def embed_prefix(*a, **k):
        out = orig_embed(*a, **k)
        cap["prefix_mask"] = out[1]
        return out

    def forward(*a, **k):
        out = orig_forward(*a, **k)
        embeds = k.get("inputs_embeds")
        if embeds is not None and embeds[1] is None:  # the prefix call
            cap["kv"] = out[1]
        return out

    def denoise_step(*a, **k):
        raise _PrefixDone()

    if "state" in inputs:
        bsize = inputs["state"].shape[0]
    else:
        bsize = inputs["tokens"].shape[0]
    cfg = model.config
    noise = torch.zeros(bsize, cfg.chunk_size, cfg.max_action_dim, dtype=torch.float32,
                        device=next(model.parameters()).device)
    model.embed_prefix, inner.forward, model.denoise_step = embed_prefix, forward, denoise_step
    try:
        if family == "smolvla":
            model.sample_actions(noise=noise, **inputs)
        else:
            model.sample_actions(noise=noise, num_steps=1, **inputs)
    except _PrefixDone:
        pass
    else:
        raise RuntimeError("sample_actions never reached denoise_step")
    finally:
        del model.embed_prefix, inner.forward, model.denoise_step
    if "kv" not in cap or "prefix_mask" not in cap:
        raise RuntimeError("the prefix pass was not captured (unexpected upstream code path)")
    return cap


def kv_to_tensors(family: str, kv) -> tuple:
    """Upstream KV cache -> f32 [L, B, P, kv_heads, head_dim] keys and values."""
    if family == "smolvla":
        ls = sorted(kv.keys())
        if ls != list(range(len(ls))):
            raise RuntimeError(f"unexpected cache layers {ls}")
        k = torch.stack([kv[l]["key_states"] for l in ls])
        v = torch.stack([kv[l]["value_states"] for l in ls])
    else:
        n = len(kv)
        k = torch.stack([kv[l][0].transpose(1, 2) for l in range(n)])
        v = torch.stack([kv[l][1].transpose(1, 2) for l in range(n)])
    return k.float().contiguous(), v.float().contiguous()


def prefix_obs(policy, batch: Dict[str, torch.Tensor], uncond_batch: Optional[Dict[str, torch.Tensor]] = None) -> dict:
    """OBS tensors of one chunk: prefix_keys, prefix_values, prefix_mask (+ state for π0,
    + the `_uncond` trio for an unconditional batch)."""
    fam = policy_family(policy)
    out = {}
    for suffix, b in (("", batch), ("_uncond", uncond_batch)):
        if b is None:
            continue
        inputs = prefix_inputs(policy, b)
        cap = capture_prefix(policy.model, fam, inputs)
        k, v = kv_to_tensors(fam, cap["kv"])
        out["prefix_keys" + suffix] = k
        out["prefix_values" + suffix] = v
        out["prefix_mask" + suffix] = cap["prefix_mask"].to(torch.uint8).contiguous()
        if fam == "pi0" and suffix == "":
            out["state"] = inputs["state"].float().contiguous()
    return out


def write_prefix_obs(policy, batch, path, uncond_batch=None) -> dict:
    from safetensors.torch import save_file
    obs = prefix_obs(policy, batch, uncond_batch)
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    save_file({k: t.cpu() for k, t in obs.items()}, str(tmp))
    os.replace(tmp, path)
    return obs


def _load(policy_path: str, stub: bool):
    if not stub:
        try:
            import lerobot  # noqa: F401
            from lerobot.configs.policies import PreTrainedConfig
            from lerobot.policies.factory import get_policy_class
            cfg = PreTrainedConfig.from_pretrained(policy_path)
            policy = get_policy_class(cfg.type).from_pretrained(policy_path, config=cfg)
            return policy.eval()
        except ImportError:
            pass
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import lerobot_vla
    return lerobot_vla.load_policy(Path(policy_path))[1]


def _read_batch(path):
    """A batch file: LeRobot's batch keys; masks may be stored as u8/i64 (safetensors has bool too)."""
    from safetensors.torch import load_file
    b = load_file(path)
    for k in list(b):
        if k.endswith("attention_mask") or k.endswith("_padding_mask"):
            b[k] = b[k].bool()
    return b


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", required=True, help="saved-policy folder (or hub id with real LeRobot)")
    ap.add_argument("--batch", required=True, help="safetensors with the preprocessed batch")
    ap.add_argument("--uncond-batch", help="safetensors with the unconditional batch (CFG)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--stub-lerobot", action="store_true",
                    help="load the policy from LeRobot's module files (tools/lerobot_vla.py)")
    args = ap.parse_args(argv)
    policy = _load(args.policy, args.stub_lerobot)
    batch = _read_batch(args.batch)
    unc = _read_batch(args.uncond_batch) if args.uncond_batch else None
    obs = write_prefix_obs(policy, batch, args.out, unc)
    for k, t in obs.items():
        print(f"{k}: {str(t.dtype).replace('torch.', '')} {list(t.shape)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
