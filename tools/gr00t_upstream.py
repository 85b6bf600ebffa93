"""The upstream GR00T-N1.5 / N1.6 / N1.7 action heads, loaded from their own source files, plus the
guidance kinds of this project applied *around* them.

Nothing here re-implements a network: every tensor op of a velocity evaluation runs in the upstream
modules. This file only
  * imports the few upstream files directly with importlib, with the lerobot-/gr00t-internal imports
    they make replaced by small local stubs (`load_n1_5`, `load_n1_6`, `load_n1_7`);
  * builds an upstream head from a config dict and a state dict (`build_head`);
  * runs the Euler loop of the upstream `get_action` with the noise injected (`upstream_get_action`,
    which calls the upstream method itself) and the same loop with two or more guidance streams
    (`sample`, whose per-step body is a line-for-line copy of the upstream loop body, checked
    bit-for-bit against `upstream_get_action` by the fixture script);
  * perturbs the upstream network for the guidance streams: identity attention in chosen DiT
    self-attention blocks (ACG), other VL tokens (CFG), noise added to chosen blocks' inputs (WNG).

Where the upstream code is (see tools/README.md):
  N1.5  LeRobot 0.4.4 wheel:  lerobot/policies/groot/action_head/{flow_matching_action_head,
        cross_attention_dit,action_encoder}.py
  N1.7  LeRobot 0.6.1 wheel:  lerobot/policies/groot/{groot_n1_7.py, action_head/cross_attention_dit.py}
  N1.6  NVIDIA/Isaac-GR00T checkout: gr00t/model/gr00t_n1d6/gr00t_n1d6.py, gr00t/model/modules/dit.py,
        gr00t/configs/model/gr00t_n1d6.py (+ gr00t/model/modules/embodiment_conditioned_mlp.py when the
        checkout has it; otherwise the identical CategorySpecificMLP / MultiEmbodimentActionEncoder of
        the LeRobot 0.4.4 N1.5 file are used, which is recorded in `SOURCES`).
Run with LeRobot's pins (torch 2.10, diffusers 0.35, transformers 4.57): /work/pyenv-lerobot.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.machinery
import importlib.util
import io
import os
import sys
import types
from typing import Dict, Iterable, List, Optional, Sequence

import torch

DEFAULT_LEROBOT_044 = os.environ.get("ACG_LEROBOT_044", "/work/upstream/lerobot-0.4.4")
DEFAULT_LEROBOT_061 = os.environ.get("ACG_LEROBOT_061", "/work/upstream/lerobot-0.6.1")
DEFAULT_ISAAC_GR00T = os.environ.get("ACG_ISAAC_GR00T", "/work/upstream/isaac-gr00t")

VARIANTS = ("n1.5", "n1.6", "n1.7")

# source file -> sha256, filled by the loaders (written into the fixtures' meta for provenance)
SOURCES: Dict[str, str] = {}


# --------------------------------------------------------------------------------------
# Loading upstream files with local stubs
# --------------------------------------------------------------------------------------


def _sha256(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _package(name: str, path: Optional[str] = None) -> types.ModuleType:
    """An empty package module (its __init__.py is never executed)."""
    m = types.ModuleType(name)
    m.__path__ = [path] if path else []
    sys.modules[name] = m
    return m


def _load_file(name: str, path: str) -> types.ModuleType:
    if not os.path.isfile(path):
        raise FileNotFoundError(f"upstream source file not found: {path}")
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    # The upstream constructors print parameter counts; keep stdout for our own reports.
    with contextlib.redirect_stdout(io.StringIO()):
        spec.loader.exec_module(mod)
    SOURCES[os.path.abspath(path)] = _sha256(path)
    return mod


@contextlib.contextmanager
def _private_modules(*prefixes: str):
    """Modules registered under `prefixes` while loading are removed from sys.modules afterwards, so
    two upstream trees that use the same package names (LeRobot 0.4.4 and 0.6.1) can be loaded in
    one process; the loaded module objects stay alive through the references we keep."""
    before = set(sys.modules)
    saved = {k: sys.modules[k] for k in before if k.split(".")[0] in prefixes}
    for k in saved:
        del sys.modules[k]
    try:
        yield
    finally:
        for k in list(sys.modules):
            if k not in before and k.split(".")[0] in prefixes:
                del sys.modules[k]
        sys.modules.update(saved)


def _lerobot_import_utils() -> types.ModuleType:
    iu = types.ModuleType("lerobot.utils.import_utils")
    iu._transformers_available = True
    iu._diffusers_available = True
    iu.require_package = lambda *a, **k: None
    sys.modules["lerobot.utils.import_utils"] = iu
    return iu


_CACHE: Dict[str, types.SimpleNamespace] = {}


def load_n1_5(lerobot_root: str = DEFAULT_LEROBOT_044) -> types.SimpleNamespace:
    """LeRobot 0.4.4's GR00T-N1.5 head modules: FlowmatchingActionHead(+Config), DiT,
    SelfAttentionTransformer."""
    key = "n1.5:" + lerobot_root
    if key in _CACHE:
        return _CACHE[key]
    d = os.path.join(lerobot_root, "lerobot", "policies", "groot", "action_head")
    with _private_modules("lerobot"):
        _package("lerobot")
        _package("lerobot.utils")
        _lerobot_import_utils()
        _package("lerobot.policies")
        _package("lerobot.policies.groot", os.path.dirname(d))
        _package("lerobot.policies.groot.action_head", d)
        enc = _load_file("lerobot.policies.groot.action_head.action_encoder", os.path.join(d, "action_encoder.py"))
        dit = _load_file("lerobot.policies.groot.action_head.cross_attention_dit",
                         os.path.join(d, "cross_attention_dit.py"))
        fm = _load_file("lerobot.policies.groot.action_head.flow_matching_action_head",
                        os.path.join(d, "flow_matching_action_head.py"))
    ns = types.SimpleNamespace(variant="n1.5", enc=enc, dit=dit, fm=fm,
                               Config=fm.FlowmatchingActionHeadConfig, Head=fm.FlowmatchingActionHead)
    _CACHE[key] = ns
    return ns


def load_n1_7(lerobot_root: str = DEFAULT_LEROBOT_061) -> types.SimpleNamespace:
    """LeRobot 0.6.1's GR00T-N1.7 head: GR00TN17ActionHead, GR00TN17Config, AlternateVLDiT."""
    key = "n1.7:" + lerobot_root
    if key in _CACHE:
        return _CACHE[key]
    g = os.path.join(lerobot_root, "lerobot", "policies", "groot")
    with _private_modules("lerobot"):
        _package("lerobot")
        _package("lerobot.utils")
        _lerobot_import_utils()
        _package("lerobot.policies")
        _package("lerobot.policies.groot", g)
        _package("lerobot.policies.groot.action_head", os.path.join(g, "action_head"))
        # configuration_groot.py pulls in LeRobot's config system (draccus); groot_n1_7.py only needs
        # these two image-size constants from it (values copied from configuration_groot.py).
        cg = types.ModuleType("lerobot.policies.groot.configuration_groot")
        cg.N1_7_DEFAULT_IMAGE_TARGET_SIZE = (256, 256)
        cg.N1_7_DEFAULT_IMAGE_CROP_SIZE = (230, 230)
        sys.modules[cg.__name__] = cg
        dit = _load_file("lerobot.policies.groot.action_head.cross_attention_dit",
                         os.path.join(g, "action_head", "cross_attention_dit.py"))
        n17 = _load_file("lerobot.policies.groot.groot_n1_7", os.path.join(g, "groot_n1_7.py"))
    ns = types.SimpleNamespace(variant="n1.7", dit=dit, mod=n17, Config=n17.GR00TN17Config,
                               Head=n17.GR00TN17ActionHead)
    _CACHE[key] = ns
    return ns


def load_n1_6(isaac_root: str = DEFAULT_ISAAC_GR00T,
              lerobot_root_for_mlp: str = DEFAULT_LEROBOT_044) -> types.SimpleNamespace:
    """Isaac-GR00T's GR00T-N1.6 head (Gr00tN1d6ActionHead, Gr00tN1d6Config, AlternateVLDiT), read from
    an Isaac-GR00T checkout at `isaac_root`."""
    key = "n1.6:" + isaac_root
    if key in _CACHE:
        return _CACHE[key]
    need = [os.path.join(isaac_root, p) for p in ("gr00t/model/modules/dit.py",
                                                   "gr00t/model/gr00t_n1d6/gr00t_n1d6.py",
                                                   "gr00t/configs/model/gr00t_n1d6.py")]
    missing = [p for p in need if not os.path.isfile(p)]
    if missing:
        raise FileNotFoundError(
            "GR00T-N1.6 needs the Isaac-GR00T sources (NVIDIA/Isaac-GR00T on GitHub, branch "
            "n1.6-release or later); missing: " + ", ".join(missing) + ". Pass --isaac-gr00t DIR.")
    mlp_path = os.path.join(isaac_root, "gr00t/model/modules/embodiment_conditioned_mlp.py")
    with _private_modules("gr00t", "tree"):
        _package("gr00t", os.path.join(isaac_root, "gr00t"))
        _package("gr00t.configs", os.path.join(isaac_root, "gr00t/configs"))
        cm = _package("gr00t.configs.model", os.path.join(isaac_root, "gr00t/configs/model"))
        cm.register_model_config = lambda *a, **k: None  # the registry in its __init__.py
        _package("gr00t.model", os.path.join(isaac_root, "gr00t/model"))
        _package("gr00t.model.modules", os.path.join(isaac_root, "gr00t/model/modules"))
        _package("gr00t.model.gr00t_n1d6", os.path.join(isaac_root, "gr00t/model/gr00t_n1d6"))
        eb = types.ModuleType("gr00t.model.modules.eagle_backbone")
        eb.EagleBackbone = None  # the VLM backbone is not part of the action head
        sys.modules[eb.__name__] = eb
        if "tree" not in sys.modules:
            try:
                import tree  # noqa: F401  (dm-tree; only Gr00tN1d6.prepare_input uses it)
            except ImportError:
                stub = types.ModuleType("tree")
                # A spec, so that importlib.util.find_spec("tree") (torch._dynamo's import-time
                # scan) sees a module rather than raising "tree.__spec__ is None".
                stub.__spec__ = importlib.machinery.ModuleSpec("tree", None)
                sys.modules["tree"] = stub
        if os.path.isfile(mlp_path):
            _load_file("gr00t.model.modules.embodiment_conditioned_mlp", mlp_path)
            mlp_source = mlp_path
        else:
            # Same classes, same math (W [E,in,out], ReLU MLP; swish + sin|cos encoding), from the
            # N1.5 file that Isaac-GR00T's embodiment_conditioned_mlp.py was split out of.
            n15 = load_n1_5(lerobot_root_for_mlp)
            m = types.ModuleType("gr00t.model.modules.embodiment_conditioned_mlp")
            m.CategorySpecificMLP = n15.fm.CategorySpecificMLP
            m.MultiEmbodimentActionEncoder = n15.fm.MultiEmbodimentActionEncoder
            sys.modules[m.__name__] = m
            mlp_source = os.path.join(lerobot_root_for_mlp,
                                      "lerobot/policies/groot/action_head/flow_matching_action_head.py")
        dit = _load_file("gr00t.model.modules.dit", need[0])
        cfg = _load_file("gr00t.configs.model.gr00t_n1d6", need[2])
        n16 = _load_file("gr00t.model.gr00t_n1d6.gr00t_n1d6", need[1])
    ns = types.SimpleNamespace(variant="n1.6", dit=dit, mod=n16, Config=cfg.Gr00tN1d6Config,
                               Head=n16.Gr00tN1d6ActionHead, mlp_source=mlp_source)
    _CACHE[key] = ns
    return ns


def load_variant(variant: str, lerobot_044=DEFAULT_LEROBOT_044, lerobot_061=DEFAULT_LEROBOT_061,
                 isaac=DEFAULT_ISAAC_GR00T) -> types.SimpleNamespace:
    if variant == "n1.5":
        return load_n1_5(lerobot_044)
    if variant == "n1.6":
        return load_n1_6(isaac, lerobot_044)
    if variant == "n1.7":
        return load_n1_7(lerobot_061)
    raise ValueError(f"unknown variant {variant!r}")


# --------------------------------------------------------------------------------------
# Building a head
# --------------------------------------------------------------------------------------


def head_kwargs(variant: str, config_json: dict) -> dict:
    """The upstream config kwargs from a checkpoint's config.json (the Isaac-GR00T-style one):
    N1.5 nests the head under `action_head_cfg`; N1.6/N1.7 configs are flat."""
    if variant == "n1.5":
        return dict(config_json["action_head_cfg"])
    drop = ("architectures", "model_type", "transformers_version", "torch_dtype", "dtype")
    return {k: v for k, v in config_json.items() if k not in drop}


def build_head(variant: str, config_json: dict, state_dict: Optional[Dict[str, torch.Tensor]] = None,
               **load_kw):
    """The upstream action head for `config_json`, in eval mode, with `state_dict` (names without the
    `action_head.` prefix) loaded strictly, f32."""
    up = load_variant(variant, **load_kw)
    with contextlib.redirect_stdout(io.StringIO()):
        cfg = up.Config(**head_kwargs(variant, config_json))
        head = up.Head(cfg)
    head = head.float().eval()
    if state_dict is not None:
        head.load_state_dict({k: v.float() for k, v in state_dict.items()}, strict=True)
    return head


def dit_of(head) -> torch.nn.Module:
    return head.model


def is_self_attention_block(head, idx: int) -> bool:
    """N1.5 DiT: odd blocks when interleave_self_attention; AlternateVLDiT: always odd blocks."""
    dit = dit_of(head)
    return idx % 2 == 1 and bool(dit.config.interleave_self_attention)


def cross_block_kind(head, variant: str, idx: int) -> str:
    """'self', 'all' (N1.5: every VL token), 'non_image' or 'image' (AlternateVLDiT)."""
    if is_self_attention_block(head, idx):
        return "self"
    if variant == "n1.5" or not getattr(head.config, "use_alternate_vl_dit", False):
        return "all"
    n = dit_of(head).attend_text_every_n_blocks
    return "non_image" if idx % (2 * n) == 0 else "image"


# --------------------------------------------------------------------------------------
# Observations as the upstream head takes them
# --------------------------------------------------------------------------------------


def _batch_feature(d: dict):
    from transformers.feature_extraction_utils import BatchFeature

    return BatchFeature(data=dict(d))


def backbone_output(vl_embeds: torch.Tensor, vl_attention_mask: Optional[torch.Tensor] = None,
                    image_mask: Optional[torch.Tensor] = None, dtype: torch.dtype = torch.float32):
    """What the backbone hands the head: raw features [B,S,backbone_embedding_dim] (before vlln) and,
    for N1.6/N1.7, the bool masks (True = real token / image token)."""
    d = {"backbone_features": vl_embeds.to(dtype)}
    B, S, _ = vl_embeds.shape
    if vl_attention_mask is None:
        vl_attention_mask = torch.ones(B, S, dtype=torch.bool)
    d["backbone_attention_mask"] = vl_attention_mask.to(torch.bool)
    if image_mask is not None:
        d["image_mask"] = image_mask.to(torch.bool)
    return _batch_feature(d)


def head_dtype(head) -> torch.dtype:
    return next(head.parameters()).dtype


def pad_state(head, state: torch.Tensor) -> torch.Tensor:
    """[B, state_dim] zero-padded to the state encoder's input width, as [B, 1, width] (the upstream
    processors pad the same way; N1.7's width is max_state_dim * state_history_length)."""
    width = head.state_encoder.layer1.W.shape[1]
    if state.dim() == 2:
        state = state[:, None, :]
    if state.shape[-1] > width:
        raise ValueError(f"state_dim {state.shape[-1]} > state encoder input {width}")
    return torch.nn.functional.pad(state.to(head_dtype(head)), (0, width - state.shape[-1]))


def action_input(head, state: torch.Tensor, embodiment_id: torch.Tensor):
    return _batch_feature({"state": pad_state(head, state), "embodiment_id": embodiment_id.long()})


# --------------------------------------------------------------------------------------
# The upstream sampler itself, with the noise injected
# --------------------------------------------------------------------------------------


@contextlib.contextmanager
def injected_randn(noise: torch.Tensor):
    """The upstream get_action draws its initial actions with torch.randn(size=(B,T,A), dtype=...,
    device=...); return `noise` from that one call instead."""
    real = torch.randn
    calls = []

    def fake(*args, **kwargs):
        size = kwargs.get("size", args[0] if args else None)
        if tuple(size) != tuple(noise.shape):
            raise AssertionError(f"unexpected torch.randn{tuple(size)} in get_action (noise {tuple(noise.shape)})")
        calls.append(1)
        return noise.clone().to(kwargs.get("dtype") or torch.float32)

    torch.randn = fake
    try:
        yield calls
    finally:
        torch.randn = real
    if len(calls) != 1:
        raise AssertionError(f"get_action called torch.randn {len(calls)} times")


@torch.no_grad()
def upstream_get_action(head, variant: str, vl_embeds, state, embodiment_id, noise, steps: int,
                        vl_attention_mask=None, image_mask=None) -> torch.Tensor:
    """The upstream `get_action` (vlln, VL self-attention, state encoder and the Euler loop) with the
    initial noise injected and `num_inference_timesteps` = steps."""
    dtype = head_dtype(head)
    bo = backbone_output(vl_embeds, vl_attention_mask, image_mask if variant != "n1.5" else None, dtype)
    ai = action_input(head, state, embodiment_id)
    saved = head.num_inference_timesteps
    head.num_inference_timesteps = int(steps)
    try:
        with injected_randn(noise.to(dtype)):
            out = head.get_action(bo, ai)
    finally:
        head.num_inference_timesteps = saved
    return out["action_pred"].float()


# --------------------------------------------------------------------------------------
# Perturbations of the upstream network
# --------------------------------------------------------------------------------------


class IdentityAttnProcessor:
    """Attention with the identity attention map: out = to_out(to_v(hidden_states)); Q and K unused.
    Only defined for self-attention (a token's value is its own)."""

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None,
                 *args, **kwargs):
        if encoder_hidden_states is not None:
            raise ValueError("identity attention is only defined for self-attention blocks")
        out = attn.to_v(hidden_states)
        out = attn.to_out[0](out)
        out = attn.to_out[1](out)
        if attn.residual_connection:
            out = out + hidden_states
        return out / attn.rescale_output_factor


def check_acg_blocks(head, blocks: Iterable[int]) -> List[int]:
    blocks = sorted(set(int(b) for b in blocks))
    n = len(dit_of(head).transformer_blocks)
    for b in blocks:
        if not 0 <= b < n:
            raise ValueError(f"ACG block {b} out of range 0..{n - 1}")
        if not is_self_attention_block(head, b):
            raise ValueError(f"ACG block {b} is not a self-attention block (must be odd)")
    return blocks


@contextlib.contextmanager
def incoherent_attention(head, blocks: Iterable[int]):
    """Identity attention in the chosen DiT self-attention blocks (their attn1 processor swapped)."""
    blocks = check_acg_blocks(head, blocks)
    tb = dit_of(head).transformer_blocks
    saved = {b: tb[b].attn1.processor for b in blocks}
    try:
        for b in blocks:
            tb[b].attn1.set_processor(IdentityAttnProcessor())
        yield
    finally:
        for b, p in saved.items():
            tb[b].attn1.set_processor(p)


@contextlib.contextmanager
def block_input_hooks(head, fns: Dict[int, "callable"]):
    """Replace the input hidden_states of DiT block k by fns[k](hidden_states) (forward pre-hooks; the
    upstream loops call every block as block(hidden_states, attention_mask=..., ...))."""
    tb = dit_of(head).transformer_blocks
    handles = []
    try:
        for k, fn in fns.items():
            if not 0 <= k < len(tb):
                raise ValueError(f"block {k} out of range 0..{len(tb) - 1}")

            def hook(module, args, fn=fn):
                return (fn(args[0]),) + tuple(args[1:])

            handles.append(tb[k].register_forward_pre_hook(hook))
        yield
    finally:
        for h in handles:
            h.remove()


def gaussian_filter1d_f32(x: torch.Tensor, sigma: float, dim: int) -> torch.Tensor:
    """scipy.ndimage.gaussian_filter1d(x, sigma, axis=dim, mode='reflect', truncate=4.0) on the
    float32 numpy copy (as tools/gr00t_head.py); sigma = 0 is the identity."""
    import numpy as np
    from scipy.ndimage import gaussian_filter1d

    if sigma == 0:
        return x.clone()
    a = np.ascontiguousarray(x.detach().float().numpy())
    y = gaussian_filter1d(a, float(sigma), axis=dim, mode="reflect", truncate=4.0)
    return torch.from_numpy(np.ascontiguousarray(y))


# --------------------------------------------------------------------------------------
# One velocity evaluation: the body of the upstream get_action loop
# --------------------------------------------------------------------------------------


def velocity(head, variant: str, actions, timesteps_tensor, state_features, bo, embodiment_id):
    """v(actions, t) exactly as one iteration of the upstream get_action loop computes it (the lines
    below are the loop bodies of FlowmatchingActionHead.get_action (N1.5), Gr00tN1d6ActionHead.
    get_action_with_features (N1.6) and GR00TN17ActionHead.get_action_with_features (N1.7))."""
    vl_embeds = bo["backbone_features"]
    device = vl_embeds.device
    action_features = head.action_encoder(actions, timesteps_tensor, embodiment_id)
    if head.config.add_pos_embed:
        pos_ids = torch.arange(action_features.shape[1], dtype=torch.long, device=device)
        action_features = action_features + head.position_embedding(pos_ids).unsqueeze(0)
    if variant == "n1.5":
        future_tokens = head.future_tokens.weight.unsqueeze(0).expand(vl_embeds.shape[0], -1, -1)
        sa_embs = torch.cat((state_features, future_tokens, action_features), dim=1)
        model_output = head.model(hidden_states=sa_embs, encoder_hidden_states=vl_embeds,
                                  timestep=timesteps_tensor)
    else:
        sa_embs = torch.cat((state_features, action_features), dim=1)
        if head.config.use_alternate_vl_dit:
            model_output = head.model(hidden_states=sa_embs, encoder_hidden_states=vl_embeds,
                                      timestep=timesteps_tensor, image_mask=bo["image_mask"],
                                      backbone_attention_mask=bo["backbone_attention_mask"])
        else:
            model_output = head.model(hidden_states=sa_embs, encoder_hidden_states=vl_embeds,
                                      timestep=timesteps_tensor)
    pred = head.action_decoder(model_output, embodiment_id)
    return pred[:, -head.action_horizon:]


def encode_chunk(head, variant: str, vl_embeds, state, embodiment_id, vl_attention_mask=None,
                 image_mask=None):
    """The per-chunk part of get_action: process_backbone_output (vlln, VL self-attention) and the
    state encoder (through the upstream methods)."""
    bo = backbone_output(vl_embeds, vl_attention_mask, image_mask if variant != "n1.5" else None,
                         head_dtype(head))
    ai = action_input(head, state, embodiment_id)
    if variant == "n1.5":
        bo = head.process_backbone_output(bo)
        state_features = head.state_encoder(ai.state, ai.embodiment_id)
    else:
        feats = head._encode_features(bo, ai)
        bo["backbone_features"] = feats.backbone_features
        state_features = feats.state_features
    return bo, state_features


GUIDANCE = ("vanilla", "acg", "incoherent", "cfg", "wng", "smooth-action")


@torch.no_grad()
def sample(head, variant: str, vl_embeds, state, embodiment_id, noise, steps: int,
           guidance: str = "vanilla", scale: float = 3.0, blocks: Sequence[int] = (),
           vl_attention_mask=None, image_mask=None,
           vl_embeds_uncond=None, vl_attention_mask_uncond=None, image_mask_uncond=None,
           wng_noise=None, sigma: float = 1.0) -> torch.Tensor:
    """The upstream Euler loop (t_i = i/N, bucket int(i/N * num_timestep_buckets), a += v/N) with the
    step's velocity from the guidance streams:
      vanilla        v
      acg            s v - (s - 1) v_IC     v_IC: identity attention in `blocks`
      incoherent     v_IC
      cfg            v_u + s (v_c - v_u)    v_u: the head on vl_embeds_uncond (+ its masks)
      wng            s v - (s - 1) v_WN     v_WN: block k's input += wng_noise[i, j] (k = blocks[j])
      smooth-action  gaussian_filter1d(v, sigma) along T (scipy, reflect, truncate 4)
    """
    if guidance not in GUIDANCE:
        raise ValueError(f"unknown guidance {guidance!r}")
    if guidance in ("acg", "incoherent"):
        blocks = check_acg_blocks(head, blocks)
    embodiment_id = embodiment_id.long()
    bo, state_features = encode_chunk(head, variant, vl_embeds, state, embodiment_id, vl_attention_mask,
                                      image_mask)
    if guidance == "cfg":
        bo_u, _ = encode_chunk(head, variant, vl_embeds_uncond, state, embodiment_id,
                               vl_attention_mask_uncond, image_mask_uncond)
    if guidance == "wng":
        L = 1 + (head.future_tokens.weight.shape[0] if variant == "n1.5" else 0) + head.action_horizon
        want = (int(steps), len(blocks), vl_embeds.shape[0], L, head.input_embedding_dim)
        if wng_noise is None or tuple(wng_noise.shape) != want:
            raise ValueError(f"wng needs wng_noise of shape {want}")
    batch_size = vl_embeds.shape[0]
    device = vl_embeds.device
    # f32 for the fixtures; a bf16 head (benchmark) runs the whole loop in bf16 like get_action
    actions = noise.to(head_dtype(head)).clone()
    num_steps = int(steps)
    dt = 1.0 / num_steps
    for t in range(num_steps):
        t_cont = t / float(num_steps)
        t_discretized = int(t_cont * head.num_timestep_buckets)
        timesteps_tensor = torch.full(size=(batch_size,), fill_value=t_discretized, device=device)

        def vel(b=bo):
            return velocity(head, variant, actions, timesteps_tensor, state_features, b, embodiment_id)

        if guidance == "vanilla":
            v = vel()
        elif guidance in ("acg", "incoherent"):
            with incoherent_attention(head, blocks):
                v_ic = vel()
            v = v_ic if guidance == "incoherent" else scale * vel() - (scale - 1.0) * v_ic
        elif guidance == "cfg":
            v_c = vel()
            v_u = vel(bo_u)
            v = v_u + scale * (v_c - v_u)
        elif guidance == "wng":
            v = vel()
            fns = {k: (lambda h, e=wng_noise[t, j].to(actions.dtype): h + e) for j, k in enumerate(blocks)}
            with block_input_hooks(head, fns):
                v_wn = vel()
            v = scale * v - (scale - 1.0) * v_wn
        else:  # smooth-action
            v = gaussian_filter1d_f32(vel(), sigma, dim=1)
        actions = actions + dt * v
    return actions
