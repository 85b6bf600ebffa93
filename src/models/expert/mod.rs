//! What the prefix-KV action experts share: SmolVLA's and π0/π0.5's action experts are both
//! decoder stacks (Llama- or Gemma-shaped) whose action rows attend to the VLM prefix's cached
//! keys/values. The user's stack runs the VLM prefix once per chunk and hands over that cache
//! ([`crate::observation::Prefix`]); the engine runs the expert's denoising loop.
//!
//! A family (`models/smolvla`, `models/pi0`) parses its config into an [`ExpertArch`] and names its
//! tensors ([`Naming`]); everything else is here, written once:
//! - the architecture description, the tensor list it implies and its validation against a
//!   checkpoint ([`expected_tensors`], [`validate`]);
//! - the time sinusoid (in f64, as LeRobot computes it), the step times, the RoPE angle tables of
//!   both conventions, ACG's default layers;
//! - the observation checks for the prefix contract ([`check_observation`]);
//! - the forward pass on a [`crate::backend::Backend`] with the per-chunk work, the [prefix; own]
//!   attention set-up and the shared-prefix fork of the guidance streams ([`forward`]).

pub mod forward;

use std::collections::BTreeSet;

use safetensors::Dtype;

use crate::backend::Activation;
use crate::error::{Error, Result};
use crate::models::{ModelInfo, Recommendation, TimeDirection};
use crate::observation::{Observation, Prefix};
use crate::weights::TensorFiles;

/// Which expert.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ExpertKind {
    /// LeRobot's SmolVLA: a narrowed SmolVLM2 text stack, cross- and self-attention layers.
    SmolVla,
    /// π0: Gemma-300M-shaped expert, state row + action rows, time MLP on the action tokens.
    Pi0,
    /// π0.5: the same expert with adaRMS time conditioning, state in the prefix.
    Pi05,
}

impl ExpertKind {
    pub fn name(self) -> &'static str {
        match self {
            ExpertKind::SmolVla => "SmolVLA",
            ExpertKind::Pi0 => "π0",
            ExpertKind::Pi05 => "π0.5",
        }
    }
    /// The `type` of LeRobot's config.json.
    pub fn config_type(self) -> &'static str {
        match self {
            ExpertKind::SmolVla => "smolvla",
            ExpertKind::Pi0 => "pi0",
            ExpertKind::Pi05 => "pi05",
        }
    }
}

/// How the expert's RMSNorms scale.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NormStyle {
    /// `y = w ⊙ n` (LlamaRMSNorm: SmolVLA).
    Weight,
    /// `y = (1 + w) ⊙ n` (GemmaRMSNorm: π0).
    OnePlusWeight,
    /// `y = n ⊙ (1 + scale) + shift`, `[scale | shift | gate] = dense(cond)`; the gate multiplies
    /// the residual branch (openpi's adaRMS: π0.5).
    AdaRms,
}

/// How RoPE angles are computed in f32 (the two differ only in rounding; each family builds its
/// table as its reference does).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RopeStyle {
    /// SmolVLA's `apply_rope`: `θ = p / 10000^((2/d)·i)`.
    SmolVla,
    /// transformers' GemmaRotaryEmbedding: `θ = p · (1 / 10000^(2i/d))`.
    Gemma,
}

/// Everything the forward pass needs to know about an expert (from the family's config).
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertArch {
    pub kind: ExpertKind,
    /// L: layers of the expert = layers of the prefix cache.
    pub layers: usize,
    /// Per layer: self-attention over [prefix; own rows] (true) or cross-attention to the prefix
    /// K/V through the layer's own k/v projections (false: SmolVLA's cross layers).
    pub self_attention: Vec<bool>,
    /// W, the expert's width.
    pub width: usize,
    /// H query heads, G key/value heads, d dims per head (the VLM's attention geometry).
    pub heads: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    /// F, the gated MLP's hidden width.
    pub mlp_dim: usize,
    /// T (`chunk_size`) and A (`max_action_dim`).
    pub horizon: usize,
    pub action_dim: usize,
    /// π0: the state width `state_proj` takes (`max_state_dim`); 0 for the others.
    pub max_state_dim: usize,
    pub norm: NormStyle,
    pub eps: f32,
    /// The gated MLP's activation: SiLU (SmolVLA) or GELU-tanh (Gemma).
    pub act: Activation,
    pub rope: RopeStyle,
    pub min_period: f64,
    pub max_period: f64,
    pub default_steps: usize,
    /// SmolVLA: the action rows attend to each other causally; π0/π0.5: bidirectionally.
    pub causal: bool,
}

impl ExpertArch {
    /// π0: the expert's suffix starts with a state row.
    pub fn state_row(&self) -> bool {
        self.kind == ExpertKind::Pi0
    }
    pub fn q_width(&self) -> usize {
        self.heads * self.head_dim
    }
    pub fn kv_width(&self) -> usize {
        self.kv_heads * self.head_dim
    }
    pub fn self_attention_layers(&self) -> Vec<usize> {
        (0..self.layers).filter(|&l| self.self_attention[l]).collect()
    }

    /// Internal consistency and bounds, checked before any tensor is looked at; messages name
    /// the quantity (the family prefixes where it came from).
    pub fn validate(&self) -> std::result::Result<(), String> {
        let positive = [
            ("layers", self.layers),
            ("width", self.width),
            ("heads", self.heads),
            ("kv_heads", self.kv_heads),
            ("head_dim", self.head_dim),
            ("mlp_dim", self.mlp_dim),
            ("chunk_size", self.horizon),
            ("max_action_dim", self.action_dim),
            ("steps", self.default_steps),
        ];
        for (k, v) in positive {
            if v == 0 {
                return Err(format!("{k} must be positive, found 0"));
            }
        }
        let limits = [
            ("layers", self.layers, 1024),
            ("width", self.width, 1 << 16),
            ("heads", self.heads, 1024),
            ("head_dim", self.head_dim, 1 << 12),
            ("mlp_dim", self.mlp_dim, 1 << 18),
            ("chunk_size", self.horizon, 1 << 12),
            ("max_action_dim", self.action_dim, 1 << 12),
            ("max_state_dim", self.max_state_dim, 1 << 14),
            ("steps", self.default_steps, crate::limits::MAX_STEPS),
        ];
        for (k, v, max) in limits {
            if v > max {
                return Err(format!("{k} = {v} is beyond any supported model (max {max})"));
            }
        }
        if !self.heads.is_multiple_of(self.kv_heads) {
            return Err(format!(
                "{} attention heads are not a multiple of {} key/value heads",
                self.heads, self.kv_heads
            ));
        }
        if !self.head_dim.is_multiple_of(2) {
            return Err(format!("head_dim {} must be even (RoPE rotates halves)", self.head_dim));
        }
        if !self.width.is_multiple_of(2) {
            return Err(format!(
                "the expert width {} must be even (sin/cos halves of the time embedding)",
                self.width
            ));
        }
        if !(self.min_period > 0.0
            && self.max_period > 0.0
            && self.min_period.is_finite()
            && self.max_period.is_finite())
        {
            return Err(format!(
                "min_period {} and max_period {} must be positive numbers",
                self.min_period, self.max_period
            ));
        }
        if self.self_attention.len() != self.layers {
            return Err("internal: one attention kind per layer".into());
        }
        Ok(())
    }
}

/// How a family names its tensors in LeRobot's `model.safetensors`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Naming {
    /// The expert's layers and final norm (`…layers.{l}.…`, `…norm.…`): the canonical `expert.`.
    pub expert: &'static str,
    /// Alternative file names of canonical tensors (canonical short name, full name), e.g.
    /// openpi-converted π0 checkpoints' `model.time_mlp_in.*` for `action_time_mlp_in.*`.
    pub alternates: &'static [(&'static str, &'static str)],
    /// Full-name prefixes the engine reads and validates (everything under them must be expected).
    pub wanted: &'static [&'static str],
    /// Full-name prefixes under `wanted` that are nevertheless skipped (the expert's unused
    /// `lm_head` / `embed_tokens`).
    pub skipped: &'static [&'static str],
}

/// The top-level projections' prefix in LeRobot's files.
const TOP: &str = "model.";

impl Naming {
    /// Whether a tensor (full name) is one the engine runs.
    pub fn wants(&self, full: &str) -> bool {
        self.wanted.iter().any(|p| full.starts_with(p)) && !self.skipped.iter().any(|p| full.starts_with(p))
    }
    /// The primary full name of a canonical short name.
    pub fn full(&self, short: &str) -> String {
        match short.strip_prefix("expert.") {
            Some(rest) => format!("{}{rest}", self.expert),
            None => format!("{TOP}{short}"),
        }
    }
    fn candidates(&self, short: &str) -> Vec<String> {
        let mut v = vec![self.full(short)];
        v.extend(self.alternates.iter().filter(|(s, _)| *s == short).map(|(_, f)| f.to_string()));
        v
    }
}

/// Every tensor the expert needs, by canonical short name (`expert.layers.{l}.…`, `expert.norm.…`,
/// top-level projections without `model.`), with its shape. The single source of truth for
/// validation, synthetic weights and tests.
pub fn expected_tensors(a: &ExpertArch) -> Vec<(String, Vec<usize>)> {
    let (w, f, q, kv) = (a.width, a.mlp_dim, a.q_width(), a.kv_width());
    let mut v: Vec<(String, Vec<usize>)> = Vec::new();
    let mut lin = |name: &str, i: usize, o: usize, bias: bool| {
        v.push((format!("{name}.weight"), vec![o, i]));
        if bias {
            v.push((format!("{name}.bias"), vec![o]));
        }
    };
    lin("action_in_proj", a.action_dim, w, true);
    lin("action_out_proj", w, a.action_dim, true);
    match a.kind {
        ExpertKind::SmolVla | ExpertKind::Pi0 => {
            lin("action_time_mlp_in", 2 * w, w, true);
            lin("action_time_mlp_out", w, w, true);
        }
        ExpertKind::Pi05 => {
            lin("time_mlp_in", w, w, true);
            lin("time_mlp_out", w, w, true);
        }
    }
    if a.state_row() {
        lin("state_proj", a.max_state_dim, w, true);
    }
    let norm = |v: &mut Vec<(String, Vec<usize>)>, name: String| match a.norm {
        NormStyle::AdaRms => {
            v.push((format!("{name}.dense.weight"), vec![3 * w, w]));
            v.push((format!("{name}.dense.bias"), vec![3 * w]));
        }
        _ => v.push((format!("{name}.weight"), vec![w])),
    };
    for l in 0..a.layers {
        let p = format!("expert.layers.{l}");
        let kv_in = if a.self_attention[l] { w } else { kv };
        norm(&mut v, format!("{p}.input_layernorm"));
        norm(&mut v, format!("{p}.post_attention_layernorm"));
        for (name, i, o) in [
            ("self_attn.q_proj", w, q),
            ("self_attn.k_proj", kv_in, kv),
            ("self_attn.v_proj", kv_in, kv),
            ("self_attn.o_proj", q, w),
            ("mlp.gate_proj", w, f),
            ("mlp.up_proj", w, f),
            ("mlp.down_proj", f, w),
        ] {
            v.push((format!("{p}.{name}.weight"), vec![o, i]));
        }
    }
    norm(&mut v, "expert.norm".into());
    v
}

/// Checks the indexed tensors (those [`Naming::wants`]) against the architecture: every expected
/// tensor present once (under its name or an alternate), dtype F32/BF16/F16 (mixed is fine: π0's
/// bf16 checkpoints keep norms in f32), the expected shape, and nothing else under the wanted
/// prefixes. Returns (canonical short name, full name) of every tensor to load.
pub(crate) fn validate(
    arch: &ExpertArch,
    naming: &Naming,
    files: &TensorFiles,
) -> Result<Vec<(String, String)>> {
    let expected = expected_tensors(arch);
    let mut used = BTreeSet::new();
    let mut out = Vec::with_capacity(expected.len());
    let family = arch.kind.name();
    if !files.iter().any(|_| true) {
        return Err(Error::checkpoint(
            &files.dir,
            format!(
                "no {family} expert tensors at all (none named {}…): not a LeRobot {} checkpoint?",
                naming.expert,
                arch.kind.config_type()
            ),
        ));
    }
    for (short, shape) in &expected {
        let found: Vec<String> =
            naming.candidates(short).into_iter().filter(|n| files.get(n).is_some()).collect();
        let full = match found.as_slice() {
            [] => {
                let alts = naming.candidates(short);
                let also =
                    if alts.len() > 1 { format!(", or `{}`", alts[1..].join("`, `")) } else { String::new() };
                return Err(Error::checkpoint(
                    &files.dir,
                    format!(
                        "missing {family} tensor `{}`{also} (expected shape {shape:?})",
                        naming.full(short)
                    ),
                ));
            }
            [one] => one.clone(),
            [a, b, ..] => {
                let info = files.get(b).expect("found");
                return Err(Error::tensor(
                    files.path_of(info),
                    b,
                    format!("names the same tensor as `{a}`: keep one of them"),
                ));
            }
        };
        let info = files.get(&full).expect("found");
        if !matches!(info.dtype, Dtype::F32 | Dtype::BF16 | Dtype::F16) {
            return Err(Error::tensor(
                files.path_of(info),
                &full,
                format!("unsupported dtype {:?} (expected F32, BF16 or F16)", info.dtype),
            ));
        }
        if &info.shape != shape {
            return Err(Error::tensor(
                files.path_of(info),
                &full,
                format!(
                    "expected shape {shape:?}, found {:?} (the config and the tensors disagree)",
                    info.shape
                ),
            ));
        }
        used.insert(full.clone());
        out.push((short.clone(), full));
    }
    if let Some((extra, info)) = files.iter().find(|(n, _)| !used.contains(n.as_str())) {
        return Err(Error::tensor(
            files.path_of(info),
            extra,
            format!(
                "unexpected {family} tensor: the config does not describe it (wrong config, or an unsupported variant)"
            ),
        ));
    }
    Ok(out)
}

/// `create_sinusoidal_pos_embedding(t, dim, min_period, max_period)` of LeRobot/openpi, computed
/// in f64 as they do (the f32 step time promoted), then rounded to f32: `[sin φ_k…, cos φ_k…]` with
/// `φ_k = t · (1/period_k · 2 · π)`, `period_k = min·(max/min)^(k/(dim/2 − 1))`.
pub fn time_embedding(t: f32, dim: usize, min_period: f64, max_period: f64) -> Vec<f32> {
    let half = dim / 2;
    let mut e = vec![0f32; dim];
    for k in 0..half {
        // torch.linspace(0, 1, half) in f64 (its vectorised kernel may differ in the last bit,
        // ~1e-16, far below what reaches the f32 result).
        let frac = if half > 1 { k as f64 / (half - 1) as f64 } else { 0.0 };
        let period = min_period * (max_period / min_period).powf(frac);
        let phi = (1.0 / period * 2.0 * std::f64::consts::PI) * t as f64;
        e[k] = phi.sin() as f32;
        e[half + k] = phi.cos() as f32;
    }
    e
}

/// The time of Euler step `i` of `n`: LeRobot's `1.0 + i·dt` with `dt = −1/n` in Python floats,
/// then an f32 tensor.
pub fn step_time(i: usize, n: usize) -> f32 {
    (1.0 + i as f64 * (-1.0 / n as f64)) as f32
}

/// One row of a RoPE table for position `pos`: `[cos θ_0 … cos θ_{d/2−1}, sin θ_0 … sin θ_{d/2−1}]`,
/// in f32 as the family's reference computes it.
pub fn rope_row(style: RopeStyle, pos: usize, d: usize) -> Vec<f32> {
    let half = d / 2;
    let mut row = vec![0f32; d];
    for i in 0..half {
        let theta = match style {
            RopeStyle::SmolVla => {
                let exponent = (2.0f32 / d as f32) * i as f32;
                pos as f32 / 10_000f32.powf(exponent)
            }
            RopeStyle::Gemma => {
                let inv = 1.0f32 / 10_000f32.powf((2 * i) as f32 / d as f32);
                pos as f32 * inv
            }
        };
        row[i] = theta.cos();
        row[half + i] = theta.sin();
    }
    row
}

/// The proposed default ACG layers (docs/models/vla-experts.md): SmolVLA, the self-attention
/// layers l with ⌈3L/8⌉ ≤ l < ⌈3L/4⌉ (6, 8, 10 of 16: the ordinal places of GR00T-N1's 7, 9, 11);
/// π0/π0.5, the layers with ⌈4L/9⌉ ≤ l < ⌈11L/18⌉ (8, 9, 10 of 18: just past the middle, 8 layers
/// shared by both streams before the fork). When the range holds no self-attention layer, the
/// middle one.
pub fn default_acg_layers(a: &ExpertArch) -> Vec<usize> {
    let l = a.layers;
    let (lo, hi) = match a.kind {
        ExpertKind::SmolVla => ((3 * l).div_ceil(8), (3 * l).div_ceil(4)),
        ExpertKind::Pi0 | ExpertKind::Pi05 => ((4 * l).div_ceil(9), (11 * l).div_ceil(18)),
    };
    let sa = a.self_attention_layers();
    let v: Vec<usize> = sa.iter().copied().filter(|&x| lo <= x && x < hi).collect();
    match (v.is_empty(), sa.is_empty()) {
        (false, _) => v,
        (true, true) => Vec::new(),
        (true, false) => vec![sa[sa.len() / 2]],
    }
}

/// The sampler's view of an expert.
pub fn model_info(a: &ExpertArch, recommended: Option<&Recommendation>) -> ModelInfo {
    ModelInfo {
        variant: a.kind.name().to_string(),
        horizon: a.horizon,
        action_dim: a.action_dim,
        default_steps: a.default_steps,
        num_blocks: a.layers,
        self_attention_blocks: a.self_attention_layers(),
        default_acg_blocks: recommended.map(|r| r.blocks.clone()).unwrap_or_else(|| default_acg_layers(a)),
        recommended_scale: recommended.map(|r| r.scale),
        // A layer's input that WNG and feature smoothing act on: the T action rows (π0's state
        // row is per-chunk work, constant over the steps).
        block_tokens: a.horizon,
        block_width: a.width,
        num_embodiments: 1,
        time: TimeDirection::DataToNoise,
    }
}

/// Checks an observation against the prefix contract of an expert: the prefix K/V (and CFG's
/// unconditional one) of the expert's `[L, B, P, G, d]`, at least one valid token per item, π0's
/// state (and no state for the others), no GR00T inputs.
pub fn check_observation(a: &ExpertArch, obs: &Observation) -> Result<()> {
    let err = |m: String| Error::Observation(m);
    let family = a.kind.name();
    let want = format!("[L = {}, B, P, G = {}, d = {}]", a.layers, a.kv_heads, a.head_dim);
    if obs.vl_tokens > 0 {
        return Err(err(format!(
            "vl_embeds is a GR00T input; a {family} checkpoint takes prefix_keys / prefix_values {want} and prefix_mask [B, P] (the VLM prefix's K/V cache)"
        )));
    }
    let Some(p) = &obs.prefix else {
        return Err(err(format!(
            "missing prefix_keys / prefix_values {want} and prefix_mask [B, P]: the {family} expert reads the VLM prefix's K/V cache"
        )));
    };
    let check = |p: &Prefix, suffix: &str| -> Result<()> {
        let s = p.shape();
        if s[0] != a.layers || s[3] != a.kv_heads || s[4] != a.head_dim {
            return Err(err(format!(
                "prefix_keys{suffix} has shape {s:?}, the {family} expert expects {want}"
            )));
        }
        if s[1] != obs.batch {
            return Err(err(format!(
                "prefix_keys{suffix} has batch {}, the observation {}",
                s[1], obs.batch
            )));
        }
        if let Some(b) = (0..p.batch).find(|&b| p.n_valid(b) == 0) {
            return Err(err(format!(
                "prefix_mask{suffix}: item {b} has no valid prefix token (every item needs at least one)"
            )));
        }
        Ok(())
    };
    check(p, "")?;
    if let Some(u) = &obs.prefix_uncond {
        check(u, "_uncond")?;
    }
    match (a.state_row(), obs.state_dim) {
        (true, 0) => {
            return Err(err(format!(
                "π0 needs `state` [B, state_dim ≤ {}] (its expert's suffix starts with the state row)",
                a.max_state_dim
            )))
        }
        (true, sd) if sd > a.max_state_dim => {
            return Err(err(format!(
                "state has {sd} dims, wider than the model's max_state_dim {}",
                a.max_state_dim
            )))
        }
        (false, sd) if sd > 0 => {
            let why = match a.kind {
                ExpertKind::SmolVla => "SmolVLA's state is a prefix token",
                _ => "π0.5's state is tokenized into the prompt",
            };
            return Err(err(format!(
                "`state` is given, but {why}: it is already in prefix_keys/prefix_values (remove it from the observation)"
            )));
        }
        _ => {}
    }
    Ok(())
}

/// Reads an optional JSON value as a non-negative integer; `scope.key` names it in errors.
pub(crate) fn json_usize(
    obj: &serde_json::Value,
    scope: &str,
    key: &str,
) -> std::result::Result<Option<usize>, String> {
    match obj.get(key) {
        None | Some(serde_json::Value::Null) => Ok(None),
        Some(v) => v
            .as_u64()
            .map(|x| Some(x as usize))
            .ok_or_else(|| format!("`{scope}{key}` must be a non-negative integer, found {v}")),
    }
}

/// Reads an optional JSON integer (may be negative).
pub(crate) fn json_i64(
    obj: &serde_json::Value,
    scope: &str,
    key: &str,
) -> std::result::Result<Option<i64>, String> {
    match obj.get(key) {
        None | Some(serde_json::Value::Null) => Ok(None),
        Some(v) => {
            v.as_i64().map(Some).ok_or_else(|| format!("`{scope}{key}` must be an integer, found {v}"))
        }
    }
}

/// Reads an optional finite JSON number.
pub(crate) fn json_f64(
    obj: &serde_json::Value,
    scope: &str,
    key: &str,
) -> std::result::Result<Option<f64>, String> {
    match obj.get(key) {
        None | Some(serde_json::Value::Null) => Ok(None),
        Some(v) => v
            .as_f64()
            .filter(|x| x.is_finite())
            .map(Some)
            .ok_or_else(|| format!("`{scope}{key}` must be a finite number, found {v}")),
    }
}

/// Reads an optional JSON string.
pub(crate) fn json_str<'a>(
    obj: &'a serde_json::Value,
    scope: &str,
    key: &str,
) -> std::result::Result<Option<&'a str>, String> {
    match obj.get(key) {
        None | Some(serde_json::Value::Null) => Ok(None),
        Some(v) => v.as_str().map(Some).ok_or_else(|| format!("`{scope}{key}` must be a string, found {v}")),
    }
}

/// Reads an optional JSON bool.
pub(crate) fn json_bool(
    obj: &serde_json::Value,
    scope: &str,
    key: &str,
) -> std::result::Result<Option<bool>, String> {
    match obj.get(key) {
        None | Some(serde_json::Value::Null) => Ok(None),
        Some(v) => {
            v.as_bool().map(Some).ok_or_else(|| format!("`{scope}{key}` must be true or false, found {v}"))
        }
    }
}

/// The LeRobot config keys every expert shares: `rtc_config` must not be enabled (real-time
/// chunking is not supported), `output_features.action.shape[0]` (if given) must fit.
pub(crate) fn common_checks(root: &serde_json::Value, action_dim: usize) -> std::result::Result<(), String> {
    if let Some(rtc) = root.get("rtc_config").filter(|v| !v.is_null()) {
        if json_bool(rtc, "rtc_config.", "enabled")? == Some(true) {
            return Err(
                "`rtc_config.enabled` is true: real-time chunking is not supported by this engine".into()
            );
        }
    }
    if let Some(shape) = root.pointer("/output_features/action/shape").and_then(|s| s.as_array()) {
        if let Some(n) = shape.first().and_then(|n| n.as_u64()) {
            if n as usize > action_dim {
                return Err(format!(
                    "`output_features.action.shape` [{n}] is wider than max_action_dim {action_dim}"
                ));
            }
        }
    }
    Ok(())
}

/// A prefix-KV expert on a backend, as the sampler drives it.
pub struct ExpertModel {
    spec: crate::models::ModelSpec,
    model: forward::Model,
}

impl ExpertModel {
    pub fn new<B: crate::backend::Backend>(be: &mut B, weights: crate::models::ModelWeights) -> Result<Self> {
        let spec = weights.spec();
        let arch = weights
            .config
            .expert_arch()
            .cloned()
            .ok_or_else(|| Error::Internal("expert model built from another family's weights".into()))?;
        let model = forward::Model::new(be, arch, weights)?;
        Ok(ExpertModel { spec, model })
    }
}

impl<B: crate::backend::Backend> crate::models::ActionModel<B> for ExpertModel {
    fn spec(&self) -> &crate::models::ModelSpec {
        &self.spec
    }

    fn workspace_bytes(
        &self,
        obs: &Observation,
        batch: usize,
        steps: usize,
        plan: &crate::models::EvalPlan,
    ) -> u64 {
        self.model.workspace_bytes(obs, batch, steps, plan)
    }

    fn begin_chunk(
        &mut self,
        be: &mut B,
        obs: &Observation,
        batch: usize,
        steps: usize,
        plan: &crate::models::EvalPlan,
        deferred: bool,
    ) -> Result<()> {
        self.model.begin_chunk(be, obs, batch, steps, plan, deferred)
    }

    fn refresh_conditioning(&mut self, be: &mut B) -> Result<()> {
        self.model.refresh_conditioning(be)
    }

    fn velocity(
        &mut self,
        be: &mut B,
        step: usize,
        x: crate::backend::Tensor,
        streams: &[crate::models::Stream],
        plan: &crate::models::EvalPlan,
        out: crate::backend::Tensor,
        slot: usize,
    ) -> Result<()> {
        self.model.velocity(be, step, x, streams, plan, out, slot)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn time_embedding_matches_the_reference_formula() {
        // t = 1: φ_0 = 2π/min_period; the last frequency uses max_period exactly.
        let e = time_embedding(1.0, 8, 4e-3, 4.0);
        let phi0 = 2.0 * std::f64::consts::PI / 4e-3;
        assert_eq!(e[0], phi0.sin() as f32);
        assert_eq!(e[4], phi0.cos() as f32);
        let phi3 = 2.0 * std::f64::consts::PI / 4.0;
        assert_eq!(e[3], phi3.sin() as f32);
        assert_eq!(time_embedding(0.0, 4, 4e-3, 4.0), vec![0.0, 0.0, 1.0, 1.0]);
    }

    #[test]
    fn step_times_run_from_one_down() {
        assert_eq!(step_time(0, 10), 1.0);
        assert_eq!(step_time(5, 10), 0.5);
        assert_eq!(step_time(9, 10), (1.0f64 - 0.9f64) as f32);
    }

    #[test]
    fn rope_rows_are_cos_then_sin() {
        for style in [RopeStyle::SmolVla, RopeStyle::Gemma] {
            let r = rope_row(style, 0, 6);
            assert_eq!(r, vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
            let r = rope_row(style, 3, 4);
            assert!((r[0] - 3f32.cos()).abs() < 1e-6 && (r[2] - 3f32.sin()).abs() < 1e-6);
            assert!((r[1] - 0.03f32.cos()).abs() < 1e-6 && (r[3] - 0.03f32.sin()).abs() < 1e-6);
        }
    }
}
