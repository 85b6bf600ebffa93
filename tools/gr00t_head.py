"""Independent PyTorch reference of the GR00T-N1 flow-matching action head, plus ACG.

Built from diffusers' own building blocks (Attention, FeedForward, Timesteps,
TimestepEmbedding), mirroring the published GR00T-N1 code
(gr00t/model/action_head/flow_matching_action_head.py and cross_attention_dit.py),
restricted to what the N1 action head uses at inference:

    h = [state_token ; action_tokens]                      [B, 1+T, D]
    16 DiT blocks (even: cross-attention to vl_embeds, odd: self-attention)
    y = proj_out_2(LN(h) * (1 + scale) + shift)            [B, 1+T, H]
    v = action_decoder(y)[:, -T:]                          [B, T, A]

`state_dict()` keys of `Gr00tActionHead`, prefixed with `action_head.`, are exactly
the checkpoint tensor names (see `PREFIX`, `load_checkpoint`).

Action Coherence Guidance (ACG): the incoherent field v_IC is the same network where,
in the chosen (odd, self-attention) blocks, the attention map is the identity, i.e.
the attention output is to_out(to_v(n)). This is implemented with a custom diffusers
attention processor (`IdentityAttnProcessor`) set on those blocks for a plain second
full forward pass, like the ACG paper's reference code:
    v_ACG = s * v - (s - 1) * v_IC.

Everything is computed in float32 (16-bit checkpoints are upcast on load). A head cast with
`.to(torch.bfloat16)` runs in that dtype throughout (tools/bench_torch.py --dtype bf16): the
sampler casts its inputs to the parameters' dtype, which is float32 for every fixture.
"""

from __future__ import annotations

import contextlib
import json
import os
from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from diffusers.models.attention import FeedForward
from diffusers.models.attention_processor import Attention, AttnProcessor2_0
from diffusers.models.embeddings import TimestepEmbedding, Timesteps

PREFIX = "action_head."
DEFAULT_ACG_BLOCKS = (7, 9, 11)
DEFAULT_ACG_SCALE = 3.0
DEFAULT_PRIOR_BETA = 0.7


# --------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------


@dataclass
class HeadConfig:
    action_dim: int = 32  # A
    action_horizon: int = 16  # T
    hidden_size: int = 1024  # H
    input_embedding_dim: int = 1536  # D
    max_state_dim: int = 64
    max_num_embodiments: int = 32  # E
    num_inference_timesteps: int = 16  # N
    num_timestep_buckets: int = 1000
    add_pos_embed: bool = True
    max_seq_len: int = 1024
    num_layers: int = 16
    num_attention_heads: int = 32
    attention_head_dim: int = 48
    output_dim: int = 1024  # = hidden_size
    interleave_self_attention: bool = True
    norm_type: str = "ada_norm"
    dropout: float = 0.2  # no-op at inference
    final_dropout: bool = True
    attention_bias: bool = True

    def __post_init__(self):
        inner = self.num_attention_heads * self.attention_head_dim
        if inner != self.input_embedding_dim:
            raise ValueError(
                f"heads*head_dim = {inner} != input_embedding_dim = {self.input_embedding_dim}"
            )
        if self.norm_type != "ada_norm":
            raise ValueError(f"only norm_type 'ada_norm' is supported, got {self.norm_type!r}")

    @classmethod
    def from_gr00t_config(cls, cfg: dict) -> "HeadConfig":
        """Build from a GR00T `config.json` dict (top-level or `action_head_cfg`)."""
        ah = cfg.get("action_head_cfg", cfg)
        dm = ah.get("diffusion_model_cfg", {}) or {}
        if dm.get("positional_embeddings") not in (None, "none"):
            raise ValueError("diffusion_model_cfg.positional_embeddings must be null for GR00T-N1")
        return cls(
            action_dim=ah["action_dim"],
            action_horizon=ah["action_horizon"],
            hidden_size=ah["hidden_size"],
            input_embedding_dim=ah["input_embedding_dim"],
            max_state_dim=ah["max_state_dim"],
            max_num_embodiments=ah.get("max_num_embodiments", 32),
            num_inference_timesteps=ah.get("num_inference_timesteps", 16) or 16,
            num_timestep_buckets=ah.get("num_timestep_buckets", 1000),
            add_pos_embed=ah.get("add_pos_embed", True),
            max_seq_len=ah.get("max_seq_len", 1024),
            num_layers=dm.get("num_layers", 16),
            num_attention_heads=dm.get("num_attention_heads", 32),
            attention_head_dim=dm.get("attention_head_dim", 48),
            output_dim=dm.get("output_dim", ah["hidden_size"]),
            interleave_self_attention=dm.get("interleave_self_attention", True),
            norm_type=dm.get("norm_type", "ada_norm"),
            dropout=dm.get("dropout", 0.2),
            final_dropout=dm.get("final_dropout", True),
            attention_bias=dm.get("attention_bias", True),
        )


# --------------------------------------------------------------------------------------
# Projectors (category-specific, i.e. per-embodiment, linears)
# --------------------------------------------------------------------------------------


def swish(x: torch.Tensor) -> torch.Tensor:
    return x * torch.sigmoid(x)


class CategorySpecificLinear(nn.Module):
    """y = bmm(x, W[ids]) + b[ids];  W [E, in, out], b [E, out]."""

    def __init__(self, num_categories: int, input_dim: int, output_dim: int):
        super().__init__()
        self.W = nn.Parameter(torch.zeros(num_categories, input_dim, output_dim))
        self.b = nn.Parameter(torch.zeros(num_categories, output_dim))

    def forward(self, x: torch.Tensor, cat_ids: torch.Tensor) -> torch.Tensor:
        return torch.bmm(x, self.W[cat_ids]) + self.b[cat_ids].unsqueeze(1)


class CategorySpecificMLP(nn.Module):
    def __init__(self, num_categories: int, input_dim: int, hidden_dim: int, output_dim: int):
        super().__init__()
        self.layer1 = CategorySpecificLinear(num_categories, input_dim, hidden_dim)
        self.layer2 = CategorySpecificLinear(num_categories, hidden_dim, output_dim)

    def forward(self, x: torch.Tensor, cat_ids: torch.Tensor) -> torch.Tensor:
        return self.layer2(F.relu(self.layer1(x, cat_ids)), cat_ids)


def sinusoidal_encoding(timesteps: torch.Tensor, embedding_dim: int) -> torch.Tensor:
    """GR00T's SinusoidalPositionalEncoding: [sin(t g_j) ..., cos(t g_j) ...],
    g_j = exp(-j * ln(10000) / (D/2)), computed in f32 exactly like the published code."""
    timesteps = timesteps.float()
    half_dim = embedding_dim // 2
    exponent = -torch.arange(half_dim, dtype=torch.float, device=timesteps.device) * (
        torch.log(torch.tensor(10000.0)) / half_dim
    )
    freqs = timesteps.unsqueeze(-1) * exponent.exp()
    return torch.cat([torch.sin(freqs), torch.cos(freqs)], dim=-1)


class MultiEmbodimentActionEncoder(nn.Module):
    def __init__(self, action_dim: int, hidden_size: int, num_embodiments: int):
        super().__init__()
        self.hidden_size = hidden_size
        self.W1 = CategorySpecificLinear(num_embodiments, action_dim, hidden_size)
        self.W2 = CategorySpecificLinear(num_embodiments, 2 * hidden_size, hidden_size)
        self.W3 = CategorySpecificLinear(num_embodiments, hidden_size, hidden_size)

    def forward(self, actions: torch.Tensor, timesteps: torch.Tensor, cat_ids: torch.Tensor):
        # actions [B, T, A]; timesteps [B] (one discrete bucket per item); cat_ids [B]
        B, T, _ = actions.shape
        timesteps = timesteps.unsqueeze(1).expand(-1, T)
        a_emb = self.W1(actions, cat_ids)
        tau_emb = sinusoidal_encoding(timesteps, self.hidden_size).to(dtype=a_emb.dtype)
        x = torch.cat([a_emb, tau_emb], dim=-1)
        x = swish(self.W2(x, cat_ids))
        return self.W3(x, cat_ids)


# --------------------------------------------------------------------------------------
# DiT (cross_attention_dit.py)
# --------------------------------------------------------------------------------------


class TimestepEncoder(nn.Module):
    def __init__(self, embedding_dim: int):
        super().__init__()
        self.time_proj = Timesteps(num_channels=256, flip_sin_to_cos=True, downscale_freq_shift=1)
        self.timestep_embedder = TimestepEmbedding(in_channels=256, time_embed_dim=embedding_dim)

    def forward(self, timesteps: torch.Tensor) -> torch.Tensor:
        dtype = next(self.parameters()).dtype
        return self.timestep_embedder(self.time_proj(timesteps).to(dtype))


class AdaLayerNorm(nn.Module):
    """LN(x) * (1 + scale) + shift with (scale, shift) = chunk(linear(silu(temb)), 2): scale first."""

    def __init__(self, embedding_dim: int, norm_eps: float = 1e-5):
        super().__init__()
        self.silu = nn.SiLU()
        self.linear = nn.Linear(embedding_dim, 2 * embedding_dim)
        self.norm = nn.LayerNorm(embedding_dim, norm_eps, elementwise_affine=False)

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        scale, shift = self.linear(self.silu(temb)).chunk(2, dim=1)
        return self.norm(x) * (1 + scale[:, None]) + shift[:, None]


class BasicTransformerBlock(nn.Module):
    def __init__(self, cfg: HeadConfig, cross_attention_dim: Optional[int]):
        super().__init__()
        dim = cfg.input_embedding_dim
        self.norm1 = AdaLayerNorm(dim)
        self.attn1 = Attention(
            query_dim=dim,
            heads=cfg.num_attention_heads,
            dim_head=cfg.attention_head_dim,
            dropout=cfg.dropout,
            bias=cfg.attention_bias,
            cross_attention_dim=cross_attention_dim,
            upcast_attention=False,
            out_bias=True,
        )
        self.norm3 = nn.LayerNorm(dim, 1e-5, elementwise_affine=False)
        self.ff = FeedForward(
            dim,
            dropout=cfg.dropout,
            activation_fn="gelu-approximate",
            final_dropout=cfg.final_dropout,
        )
        self.final_dropout = nn.Dropout(cfg.dropout) if cfg.final_dropout else None

    def forward(self, hidden_states, encoder_hidden_states, temb):
        n = self.norm1(hidden_states, temb)
        attn_output = self.attn1(n, encoder_hidden_states=encoder_hidden_states)
        if self.final_dropout is not None:
            attn_output = self.final_dropout(attn_output)
        hidden_states = hidden_states + attn_output
        hidden_states = hidden_states + self.ff(self.norm3(hidden_states))
        return hidden_states


class DiT(nn.Module):
    def __init__(self, cfg: HeadConfig):
        super().__init__()
        self.cfg = cfg
        D = cfg.input_embedding_dim
        self.timestep_encoder = TimestepEncoder(D)
        blocks = []
        for i in range(cfg.num_layers):
            is_self = cfg.interleave_self_attention and i % 2 == 1
            blocks.append(BasicTransformerBlock(cfg, cross_attention_dim=None if is_self else D))
        self.transformer_blocks = nn.ModuleList(blocks)
        self.norm_out = nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)
        self.proj_out_1 = nn.Linear(D, 2 * D)
        self.proj_out_2 = nn.Linear(D, cfg.output_dim)

    def is_self_attention_block(self, idx: int) -> bool:
        return self.cfg.interleave_self_attention and idx % 2 == 1

    def forward(self, hidden_states, encoder_hidden_states, timestep):
        temb = self.timestep_encoder(timestep)
        hidden_states = hidden_states.contiguous()
        encoder_hidden_states = encoder_hidden_states.contiguous()
        for idx, block in enumerate(self.transformer_blocks):
            ctx = None if self.is_self_attention_block(idx) else encoder_hidden_states
            hidden_states = block(hidden_states, ctx, temb)
        shift, scale = self.proj_out_1(F.silu(temb)).chunk(2, dim=1)  # shift first here
        hidden_states = self.norm_out(hidden_states) * (1 + scale[:, None]) + shift[:, None]
        return self.proj_out_2(hidden_states)


# --------------------------------------------------------------------------------------
# ACG: identity-attention processor
# --------------------------------------------------------------------------------------


class IdentityAttnProcessor:
    """Attention with the identity attention map: out = to_out(to_v(hidden_states)).

    Only valid for self-attention (the value of token i is token i's own value)."""

    def __call__(
        self,
        attn: Attention,
        hidden_states: torch.Tensor,
        encoder_hidden_states: Optional[torch.Tensor] = None,
        attention_mask: Optional[torch.Tensor] = None,
        temb: Optional[torch.Tensor] = None,
        *args,
        **kwargs,
    ) -> torch.Tensor:
        if encoder_hidden_states is not None:
            raise ValueError("identity attention is only defined for self-attention blocks")
        out = attn.to_v(hidden_states)
        out = attn.to_out[0](out)
        out = attn.to_out[1](out)
        if attn.residual_connection:
            out = out + hidden_states
        return out / attn.rescale_output_factor


def check_acg_blocks(dit: DiT, blocks: Iterable[int]) -> List[int]:
    blocks = sorted(set(int(b) for b in blocks))
    for b in blocks:
        if not 0 <= b < len(dit.transformer_blocks):
            raise ValueError(f"ACG block {b} out of range 0..{len(dit.transformer_blocks) - 1}")
        if not dit.is_self_attention_block(b):
            raise ValueError(f"ACG block {b} is not a self-attention block (must be odd)")
    return blocks


@contextlib.contextmanager
def incoherent_attention(dit: DiT, blocks: Iterable[int]):
    """Temporarily set IdentityAttnProcessor on the chosen self-attention blocks."""
    blocks = check_acg_blocks(dit, blocks)
    saved = {b: dit.transformer_blocks[b].attn1.processor for b in blocks}
    try:
        for b in blocks:
            dit.transformer_blocks[b].attn1.set_processor(IdentityAttnProcessor())
        yield
    finally:
        for b, p in saved.items():
            dit.transformer_blocks[b].attn1.set_processor(p)


# --------------------------------------------------------------------------------------
# Self-GAD prior term (issue 11)
# --------------------------------------------------------------------------------------
#
# The previous chunk's actions `prior` [B, T, A], of which h have been executed since, pull the new
# chunk's first T - h rows towards the prior's rows h..T-1, with weights halving along the chunk:
#   L_b(x) = 1/(T - h) * sum_{j < T-h} 0.5^j * ||x_{b,j} - prior_{b,j+h}||^2          (per sample b)
#   g(x)   = dL_b/dx_b:  g_{b,j} = 2 * 0.5^j * (x_{b,j} - prior_{b,j+h}) / (T - h) for j < T - h, else 0
# and each Euler step is x <- x + v/N - beta * g(x), g at the step's current x (before the update).
# The authors' GR00T-N1 code (rhea-mal/guided_N1, flow_matching_action_head.py) takes this gradient
# through autograd, compares rows of equal index (the caller shifts the prior) and averages the loss
# over the batch too; here the shift h is explicit and the normalisation is per sample (issue 11).


def check_prior(prior: torch.Tensor, h: int, shape) -> None:
    if tuple(prior.shape) != tuple(shape):
        raise ValueError(f"prior has shape {tuple(prior.shape)}, expected {tuple(shape)} (= noise)")
    T = shape[1]
    if not 0 <= h < T:
        raise ValueError(f"prior_offset {h} out of range 0..{T - 1}")
    if not torch.isfinite(prior).all():
        raise ValueError("prior has non-finite values")


def prior_gradient(x: torch.Tensor, prior: torch.Tensor, h: int) -> torch.Tensor:
    """Closed-form g(x) of the Self-GAD loss above: [B, T, A], zero for rows j >= T - h."""
    T = x.shape[1]
    n = T - h
    j = torch.arange(n, dtype=torch.float32, device=x.device)
    w = (2.0 * torch.pow(torch.tensor(0.5, dtype=torch.float32), j) / n).view(1, n, 1)
    g = torch.zeros_like(x)
    g[:, :n] = w * (x[:, :n] - prior[:, h:])
    return g


def prior_loss(x: torch.Tensor, prior: torch.Tensor, h: int) -> torch.Tensor:
    """L_b(x) per sample, [B]."""
    T = x.shape[1]
    n = T - h
    w = torch.tensor([0.5 ** j for j in range(n)], dtype=x.dtype, device=x.device).view(1, n, 1)
    return (w * (x[:, :n] - prior[:, h:]) ** 2).sum(dim=(1, 2)) / n


def prior_gradient_autograd(x: torch.Tensor, prior: torch.Tensor, h: int) -> torch.Tensor:
    """g(x) through autograd, as the authors' code takes it: grad of sum_b L_b(x) w.r.t. x (the samples
    do not interact, so this is each sample's own gradient)."""
    # clone() outside inference mode makes ordinary tensors of the sampler's inference tensors
    with torch.inference_mode(False), torch.enable_grad():
        xg = x.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(prior_loss(xg, prior.clone(), h).sum(), xg)
    return g


# --------------------------------------------------------------------------------------
# Action head
# --------------------------------------------------------------------------------------


class Gr00tActionHead(nn.Module):
    """state_dict() keys == checkpoint names without the `action_head.` prefix."""

    def __init__(self, cfg: HeadConfig):
        super().__init__()
        self.cfg = cfg
        D, H, E = cfg.input_embedding_dim, cfg.hidden_size, cfg.max_num_embodiments
        self.model = DiT(cfg)
        self.state_encoder = CategorySpecificMLP(E, cfg.max_state_dim, H, D)
        self.action_encoder = MultiEmbodimentActionEncoder(cfg.action_dim, D, E)
        self.action_decoder = CategorySpecificMLP(E, H, H, cfg.action_dim)
        if cfg.add_pos_embed:
            self.position_embedding = nn.Embedding(cfg.max_seq_len, D)
        self.eval()

    # -- pieces ------------------------------------------------------------------------
    def pad_state(self, state: torch.Tensor) -> torch.Tensor:
        """[B, state_dim] (state_dim <= max_state_dim) -> zero-padded [B, 1, max_state_dim]."""
        if state.dim() == 2:
            state = state[:, None, :]
        sd = state.shape[-1]
        if sd > self.cfg.max_state_dim:
            raise ValueError(f"state_dim {sd} > max_state_dim {self.cfg.max_state_dim}")
        if sd < self.cfg.max_state_dim:
            state = F.pad(state, (0, self.cfg.max_state_dim - sd))
        return state.to(self.param_dtype())

    def param_dtype(self) -> torch.dtype:
        """float32 unless the head was cast (the bf16 benchmark)."""
        return next(self.parameters()).dtype

    def encode_state(self, state: torch.Tensor, embodiment_id: torch.Tensor) -> torch.Tensor:
        return self.state_encoder(self.pad_state(state), embodiment_id)  # [B, 1, D]

    def velocity(
        self,
        actions: torch.Tensor,  # [B, T, A]
        timestep: torch.Tensor,  # [B] int64 bucket
        state_features: torch.Tensor,  # [B, 1, D]
        vl_embeds: torch.Tensor,  # [B, S, D]
        embodiment_id: torch.Tensor,  # [B] int64
    ) -> torch.Tensor:
        action_features = self.action_encoder(actions, timestep, embodiment_id)
        if self.cfg.add_pos_embed:
            pos_ids = torch.arange(action_features.shape[1], dtype=torch.long, device=actions.device)
            action_features = action_features + self.position_embedding(pos_ids).unsqueeze(0)
        sa_embs = torch.cat((state_features, action_features), dim=1)
        model_output = self.model(sa_embs, vl_embeds, timestep)
        pred = self.action_decoder(model_output, embodiment_id)
        return pred[:, -self.cfg.action_horizon :]

    # -- sampler -----------------------------------------------------------------------
    @torch.inference_mode()
    def sample(
        self,
        vl_embeds: torch.Tensor,
        state: torch.Tensor,
        embodiment_id: torch.Tensor,
        noise: torch.Tensor,
        steps: Optional[int] = None,
        guidance: str = "vanilla",
        scale: float = DEFAULT_ACG_SCALE,
        blocks: Sequence[int] = DEFAULT_ACG_BLOCKS,
        prior: Optional[torch.Tensor] = None,
        prior_offset: Optional[int] = None,
        prior_beta: float = DEFAULT_PRIOR_BETA,
        prior_grad=None,
    ) -> torch.Tensor:
        """Euler flow-matching sampler. guidance in {vanilla, acg, incoherent}.

        With `prior` [B, T, A] (Self-GAD, see `prior_gradient`), every step becomes
        x <- x + v/N - prior_beta * g(x), g taken at the x the step's velocity was evaluated at;
        `prior_offset` h defaults to T // 2; `prior_grad` replaces the closed-form `prior_gradient`
        (e.g. by `prior_gradient_autograd`, for cross-checks). Without a prior the loop is unchanged."""
        if guidance not in ("vanilla", "acg", "incoherent"):
            raise ValueError(f"unknown guidance {guidance!r}")
        if guidance != "vanilla":
            blocks = check_acg_blocks(self.model, blocks)
        if prior is not None:
            T = self.cfg.action_horizon
            h = T // 2 if prior_offset is None else int(prior_offset)
            check_prior(prior, h, noise.shape)
            prior = prior.float()
        num_steps = int(steps or self.cfg.num_inference_timesteps)
        vl_embeds = vl_embeds.to(self.param_dtype())
        embodiment_id = embodiment_id.long()
        B = vl_embeds.shape[0]
        state_features = self.encode_state(state, embodiment_id)
        actions = noise.to(self.param_dtype()).clone()
        dt = 1.0 / num_steps
        for i in range(num_steps):
            t_cont = i / float(num_steps)
            tb = int(t_cont * self.cfg.num_timestep_buckets)
            ts = torch.full((B,), tb, dtype=torch.long, device=vl_embeds.device)
            if guidance in ("vanilla", "acg"):
                v = self.velocity(actions, ts, state_features, vl_embeds, embodiment_id)
            if guidance in ("acg", "incoherent"):
                with incoherent_attention(self.model, blocks):
                    v_ic = self.velocity(actions, ts, state_features, vl_embeds, embodiment_id)
            if guidance == "acg":
                v = scale * v - (scale - 1.0) * v_ic
            elif guidance == "incoherent":
                v = v_ic
            if prior is None:
                actions = actions + dt * v
            else:
                g = (prior_grad or prior_gradient)(actions, prior, h)
                actions = actions + dt * v - prior_beta * g
        return actions


# --------------------------------------------------------------------------------------
# Checkpoint I/O
# --------------------------------------------------------------------------------------


def prefixed_state_dict(head: Gr00tActionHead) -> Dict[str, torch.Tensor]:
    return {PREFIX + k: v for k, v in head.state_dict().items()}


def _checkpoint_files(ckpt_dir: str) -> Dict[str, List[str]]:
    """shard file -> list of action_head tensor names in it."""
    index = os.path.join(ckpt_dir, "model.safetensors.index.json")
    if os.path.exists(index):
        with open(index) as f:
            weight_map = json.load(f)["weight_map"]
        out: Dict[str, List[str]] = {}
        for name, shard in weight_map.items():
            if name.startswith(PREFIX):
                out.setdefault(shard, []).append(name)
        return out
    from safetensors import safe_open

    path = "model.safetensors"
    with safe_open(os.path.join(ckpt_dir, path), framework="pt") as f:
        return {path: [k for k in f.keys() if k.startswith(PREFIX)]}


def load_checkpoint(ckpt_dir: str) -> Gr00tActionHead:
    """Load a GR00T checkpoint folder: config.json + model.safetensors or shards.
    Only `action_head.*` tensors are read (lazily); they are upcast to float32."""
    from safetensors import safe_open

    with open(os.path.join(ckpt_dir, "config.json")) as f:
        cfg_json = json.load(f)
    tensors: Dict[str, torch.Tensor] = {}
    for shard, names in _checkpoint_files(ckpt_dir).items():
        with safe_open(os.path.join(ckpt_dir, shard), framework="pt") as f:
            for n in names:
                tensors[n[len(PREFIX) :]] = f.get_tensor(n).to(torch.float32)
    cfg = HeadConfig.from_gr00t_config(cfg_json)
    # E is read from the tensors' first dimension (some fine-tunes differ from the config).
    if "state_encoder.layer1.W" in tensors:
        cfg.max_num_embodiments = tensors["state_encoder.layer1.W"].shape[0]
    head = Gr00tActionHead(cfg)
    head.load_state_dict(tensors, strict=True)
    return head.float().eval()


# --------------------------------------------------------------------------------------
# Baselines of the ACG paper (same network, other guidance)
# --------------------------------------------------------------------------------------
#
# Added for tools/make_baseline_fixtures.py; nothing above is changed by it. Semantics
# (T = action horizon, L = 1 + T tokens in the DiT sequence, state token first):
#   cfg             v = v_u + s (v_c - v_u); v_u: same network, same state/actions/timestep,
#                   encoder_hidden_states = vl_embeds_uncond [B, S', D] (S' may differ from S).
#   wng             v = s v - (s - 1) v_IC; v_IC: hidden_states += wng_noise[i, j] at the input of
#                   block blocks[j] (before norm1, so the residual carries it), i = Euler step.
#                   wng_noise [N_steps, len(blocks), B, L, D] is already multiplied by sigma.
#   ensemble        noise [n B, T, A], draw-major (row d B + b = draw d of item b); each draw
#                   sampled with vanilla guidance; result = mean over the n draws.
#   smooth-action   every step, before the Euler update:
#                   v <- gaussian_filter1d(v, sigma, axis=T, mode='reflect', truncate=4.0).
#   smooth-feature  before each block k in blocks: hidden_states <- gaussian_filter1d(
#                   hidden_states, sigma, axis=token (all L tokens), mode='reflect', truncate=4.0);
#                   the smoothed tensor replaces the residual stream. One stream, no combination.
# The filter is scipy's, applied to float32 arrays (scipy filters in float64 internally and
# returns float32 for float32 input). sigma = 0 is the identity (scipy's gaussian_filter1d
# itself would divide by zero).

BASELINE_GUIDANCE = ("cfg", "wng", "ensemble", "smooth-action", "smooth-feature")


def gaussian_filter1d_f32(x: torch.Tensor, sigma: float, dim: int) -> torch.Tensor:
    """scipy.ndimage.gaussian_filter1d(x, sigma, axis=dim, mode='reflect', truncate=4.0) on the
    float32 numpy copy of x; float32 result (kernel radius int(4 sigma + 0.5))."""
    import numpy as np
    from scipy.ndimage import gaussian_filter1d

    if sigma == 0:
        return x.clone()
    a = np.ascontiguousarray(x.detach().to("cpu", torch.float32).numpy())
    y = gaussian_filter1d(a, float(sigma), axis=dim, mode="reflect", truncate=4.0)
    assert y.dtype == np.float32 and y.shape == a.shape
    return torch.from_numpy(np.ascontiguousarray(y)).to(x.device)


@contextlib.contextmanager
def block_input_hooks(dit: DiT, fns: Dict[int, "callable"]):
    """Temporarily replace the input hidden_states of block k by fns[k](hidden_states)
    (forward pre-hooks; the block's residual stream starts from the replaced tensor)."""
    handles = []
    try:
        for k, fn in fns.items():
            if not 0 <= k < len(dit.transformer_blocks):
                raise ValueError(f"block {k} out of range 0..{len(dit.transformer_blocks) - 1}")

            def hook(module, args, fn=fn):
                return (fn(args[0]),) + tuple(args[1:])

            handles.append(dit.transformer_blocks[k].register_forward_pre_hook(hook))
        yield
    finally:
        for h in handles:
            h.remove()


def _check_blocks_any(dit: DiT, blocks: Sequence[int]) -> List[int]:
    blocks = [int(b) for b in blocks]
    if not blocks:
        raise ValueError("at least one block is needed")
    if len(set(blocks)) != len(blocks):
        raise ValueError(f"duplicate block in {blocks}")
    for b in blocks:
        if not 0 <= b < len(dit.transformer_blocks):
            raise ValueError(f"block {b} out of range 0..{len(dit.transformer_blocks) - 1}")
    return blocks


@torch.inference_mode()
def sample_baseline(
    head: Gr00tActionHead,
    vl_embeds: torch.Tensor,  # [B, S, D]
    state: torch.Tensor,  # [B, state_dim]
    embodiment_id: torch.Tensor,  # [B]
    noise: torch.Tensor,  # [B, T, A]; ensemble: [n B, T, A] draw-major
    guidance: str,
    steps: Optional[int] = None,
    scale: float = DEFAULT_ACG_SCALE,
    blocks: Sequence[int] = DEFAULT_ACG_BLOCKS,
    sigma: float = 1.0,
    n: int = 1,
    vl_embeds_uncond: Optional[torch.Tensor] = None,  # cfg: [B, S', D]
    wng_noise: Optional[torch.Tensor] = None,  # wng: [N_steps, len(blocks), B, L, D], sigma-scaled
) -> torch.Tensor:
    """Euler sampler for the paper's baselines (see the section comment above). Returns [B, T, A]."""
    if guidance not in BASELINE_GUIDANCE:
        raise ValueError(f"unknown baseline guidance {guidance!r}")
    num_steps = int(steps or head.cfg.num_inference_timesteps)
    vl_embeds = vl_embeds.float()
    embodiment_id = embodiment_id.long()
    B = vl_embeds.shape[0]
    T = head.cfg.action_horizon

    if guidance == "ensemble":
        if noise.shape[0] != n * B:
            raise ValueError(f"ensemble noise has {noise.shape[0]} rows, expected n*B = {n * B}")
        draws = [head.sample(vl_embeds, state, embodiment_id, noise[d * B:(d + 1) * B],
                             steps=num_steps, guidance="vanilla") for d in range(n)]
        return torch.stack(draws, 0).mean(0)

    if noise.shape[0] != B:
        raise ValueError(f"noise has {noise.shape[0]} rows, expected B = {B}")
    if guidance == "cfg":
        if vl_embeds_uncond is None or vl_embeds_uncond.shape[0] != B:
            raise ValueError("cfg needs vl_embeds_uncond [B, S', D]")
        vl_embeds_uncond = vl_embeds_uncond.float()
    if guidance in ("wng", "smooth-feature"):
        blocks = _check_blocks_any(head.model, blocks)
    if guidance == "wng":
        want = (num_steps, len(blocks), B, 1 + T, head.cfg.input_embedding_dim)
        if wng_noise is None or tuple(wng_noise.shape) != want:
            raise ValueError(f"wng needs wng_noise of shape {want}")
        wng_noise = wng_noise.float()

    state_features = head.encode_state(state, embodiment_id)
    actions = noise.float().clone()
    dt = 1.0 / num_steps
    for i in range(num_steps):
        t_cont = i / float(num_steps)
        tb = int(t_cont * head.cfg.num_timestep_buckets)
        ts = torch.full((B,), tb, dtype=torch.long, device=vl_embeds.device)

        def vel(vl):
            return head.velocity(actions, ts, state_features, vl, embodiment_id)

        if guidance == "cfg":
            v_c = vel(vl_embeds)
            v_u = vel(vl_embeds_uncond)
            v = v_u + scale * (v_c - v_u)
        elif guidance == "wng":
            v = vel(vl_embeds)
            fns = {k: (lambda h, e=wng_noise[i, j]: h + e) for j, k in enumerate(blocks)}
            with block_input_hooks(head.model, fns):
                v_ic = vel(vl_embeds)
            v = scale * v - (scale - 1.0) * v_ic
        elif guidance == "smooth-action":
            v = gaussian_filter1d_f32(vel(vl_embeds), sigma, dim=1)
        else:  # smooth-feature
            fns = {k: (lambda h: gaussian_filter1d_f32(h, sigma, dim=1)) for k in blocks}
            with block_input_hooks(head.model, fns):
                v = vel(vl_embeds)
        actions = actions + dt * v
    return actions
