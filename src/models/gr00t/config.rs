//! The GR00T action head's hyper-parameters, read from a GR00T `config.json` (`action_head_cfg`).
//!
//! Only what the forward pass needs is kept. The config describes the *shape family*; the number of
//! embodiments is taken from the tensors (fine-tunes grow it without touching the config).
//!
//! GR00T-N1.5 differs by learned future tokens between the state and action tokens, a LayerNorm and
//! self-attention stack on the VL tokens and 2048-wide cross-attention K/V. `num_future_tokens`,
//! `cross_attention_dim` and [`VlPreprocess`] are the seams for it; the model code already uses them,
//! so adding N1.5 is loading three more tensor groups, not a rework.

use serde_json::Value;

/// How VL tokens are transformed before they reach the DiT's cross-attention.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VlPreprocess {
    /// GR00T-N1: the backbone output enters as it is.
    None,
}

#[derive(Debug, Clone, PartialEq)]
pub struct DitConfig {
    pub num_layers: usize,
    pub num_attention_heads: usize,
    pub attention_head_dim: usize,
    pub output_dim: usize,
    pub interleave_self_attention: bool,
    /// Width of the VL tokens that cross-attention K/V read (N1: the DiT width).
    pub cross_attention_dim: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct HeadConfig {
    pub action_dim: usize,
    pub action_horizon: usize,
    pub hidden_size: usize,
    pub input_embedding_dim: usize,
    pub max_state_dim: usize,
    /// As written in the config; the loaded model takes E from the tensors.
    pub max_num_embodiments: usize,
    pub num_inference_timesteps: usize,
    pub num_timestep_buckets: usize,
    pub add_pos_embed: bool,
    pub max_seq_len: usize,
    /// Learned tokens between the state token and the action tokens (N1: 0, N1.5: 32).
    pub num_future_tokens: usize,
    pub vl_preprocess: VlPreprocess,
    pub dit: DitConfig,
}

impl HeadConfig {
    /// D, the DiT token width (= heads × head_dim).
    pub fn d(&self) -> usize {
        self.input_embedding_dim
    }
    /// Tokens before the action tokens in the DiT sequence: the state token and any future tokens.
    pub fn prefix_tokens(&self) -> usize {
        1 + self.num_future_tokens
    }
    /// Length of the DiT sequence.
    pub fn seq_len(&self) -> usize {
        self.prefix_tokens() + self.action_horizon
    }
    /// Whether DiT block `i` attends to the VL tokens (otherwise it self-attends).
    pub fn is_cross_block(&self, i: usize) -> bool {
        !(self.dit.interleave_self_attention && i % 2 == 1)
    }

    /// The variant's name, for `acg info` and messages.
    pub fn variant_name(&self) -> &'static str {
        match self.vl_preprocess {
            VlPreprocess::None => "GR00T-N1",
        }
    }

    /// GR00T-N1-2B's action head (the released checkpoint's values).
    pub fn n1_2b() -> Self {
        HeadConfig {
            action_dim: 32,
            action_horizon: 16,
            hidden_size: 1024,
            input_embedding_dim: 1536,
            max_state_dim: 64,
            max_num_embodiments: 32,
            num_inference_timesteps: 16,
            num_timestep_buckets: 1000,
            add_pos_embed: true,
            max_seq_len: 1024,
            num_future_tokens: 0,
            vl_preprocess: VlPreprocess::None,
            dit: DitConfig {
                num_layers: 16,
                num_attention_heads: 32,
                attention_head_dim: 48,
                output_dim: 1024,
                interleave_self_attention: true,
                cross_attention_dim: 1536,
            },
        }
    }

    /// A small head of the same architecture (16 interleaved blocks) for tests and quick benches.
    pub fn tiny() -> Self {
        HeadConfig {
            action_dim: 8,
            action_horizon: 16,
            hidden_size: 32,
            input_embedding_dim: 64,
            max_state_dim: 12,
            max_num_embodiments: 4,
            num_inference_timesteps: 16,
            num_timestep_buckets: 1000,
            add_pos_embed: true,
            max_seq_len: 32,
            num_future_tokens: 0,
            vl_preprocess: VlPreprocess::None,
            dit: DitConfig {
                num_layers: 16,
                num_attention_heads: 4,
                attention_head_dim: 16,
                output_dim: 32,
                interleave_self_attention: true,
                cross_attention_dim: 64,
            },
        }
    }

    /// Parses the config from the JSON root; errors are messages naming the key.
    pub fn from_json(root: &Value) -> std::result::Result<Self, String> {
        let head =
            root.get("action_head_cfg").ok_or("no `action_head_cfg` object (is this a GR00T checkpoint?)")?;
        if !head.is_object() {
            return Err("`action_head_cfg` is not an object".into());
        }
        // N1.5 heads carry these; refuse them clearly rather than run a wrong network.
        for key in ["use_vlln", "vl_self_attention_cfg", "num_target_vision_tokens"] {
            if let Some(v) = head.get(key) {
                let active = match v {
                    Value::Bool(b) => *b,
                    Value::Null => false,
                    Value::Number(n) => n.as_u64() != Some(0),
                    _ => true,
                };
                if active {
                    return Err(format!(
                        "`action_head_cfg.{key}` is set: GR00T-N1.5 heads are not supported yet (only GR00T-N1)"
                    ));
                }
            }
        }
        let dit = head.get("diffusion_model_cfg").ok_or("no `action_head_cfg.diffusion_model_cfg` object")?;
        let d = usize_key(head, "action_head_cfg", "input_embedding_dim")?;
        let cfg = HeadConfig {
            action_dim: usize_key(head, "action_head_cfg", "action_dim")?,
            action_horizon: usize_key(head, "action_head_cfg", "action_horizon")?,
            hidden_size: usize_key(head, "action_head_cfg", "hidden_size")?,
            input_embedding_dim: d,
            max_state_dim: usize_key(head, "action_head_cfg", "max_state_dim")?,
            max_num_embodiments: usize_or(head, "action_head_cfg", "max_num_embodiments", 32)?,
            num_inference_timesteps: usize_or(head, "action_head_cfg", "num_inference_timesteps", 16)?,
            num_timestep_buckets: usize_or(head, "action_head_cfg", "num_timestep_buckets", 1000)?,
            add_pos_embed: bool_or(head, "action_head_cfg", "add_pos_embed", true)?,
            max_seq_len: usize_or(head, "action_head_cfg", "max_seq_len", 1024)?,
            num_future_tokens: 0,
            vl_preprocess: VlPreprocess::None,
            dit: DitConfig {
                num_layers: usize_key(dit, "diffusion_model_cfg", "num_layers")?,
                num_attention_heads: usize_key(dit, "diffusion_model_cfg", "num_attention_heads")?,
                attention_head_dim: usize_key(dit, "diffusion_model_cfg", "attention_head_dim")?,
                output_dim: usize_or(
                    dit,
                    "diffusion_model_cfg",
                    "output_dim",
                    usize_key(head, "action_head_cfg", "hidden_size")?,
                )?,
                interleave_self_attention: bool_or(
                    dit,
                    "diffusion_model_cfg",
                    "interleave_self_attention",
                    false,
                )?,
                cross_attention_dim: match dit.get("cross_attention_dim") {
                    None | Some(Value::Null) => d,
                    Some(_) => usize_key(dit, "diffusion_model_cfg", "cross_attention_dim")?,
                },
            },
        };
        if let Some(norm) = dit.get("norm_type") {
            if norm.as_str() != Some("ada_norm") {
                return Err(format!(
                    "`diffusion_model_cfg.norm_type` is {norm}, only \"ada_norm\" is supported"
                ));
            }
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Internal consistency of the numbers (shapes are checked against the tensors at load).
    pub fn validate(&self) -> std::result::Result<(), String> {
        let positive = [
            ("action_dim", self.action_dim),
            ("action_horizon", self.action_horizon),
            ("hidden_size", self.hidden_size),
            ("input_embedding_dim", self.input_embedding_dim),
            ("max_state_dim", self.max_state_dim),
            ("num_inference_timesteps", self.num_inference_timesteps),
            ("num_timestep_buckets", self.num_timestep_buckets),
            ("diffusion_model_cfg.num_layers", self.dit.num_layers),
            ("diffusion_model_cfg.num_attention_heads", self.dit.num_attention_heads),
            ("diffusion_model_cfg.attention_head_dim", self.dit.attention_head_dim),
        ];
        for (k, v) in positive {
            if v == 0 {
                return Err(format!("`{k}` must be positive, found 0"));
            }
        }
        // Guards against configs that would make us allocate absurd amounts before the tensor checks.
        let limits = [
            ("action_dim", self.action_dim, 1 << 12),
            ("action_horizon", self.action_horizon, 1 << 12),
            ("hidden_size", self.hidden_size, 1 << 16),
            ("input_embedding_dim", self.input_embedding_dim, 1 << 16),
            ("max_state_dim", self.max_state_dim, 1 << 14),
            ("num_inference_timesteps", self.num_inference_timesteps, 10_000),
            // Time buckets are sinusoid arguments in f32: beyond 2^20 they stop being exact.
            ("num_timestep_buckets", self.num_timestep_buckets, 1 << 20),
            ("max_seq_len", self.max_seq_len, 1 << 20),
            ("diffusion_model_cfg.num_layers", self.dit.num_layers, 1024),
        ];
        for (k, v, max) in limits {
            if v > max {
                return Err(format!("`{k}` = {v} is beyond any supported model (max {max})"));
            }
        }
        let inner = self.dit.num_attention_heads * self.dit.attention_head_dim;
        if inner != self.input_embedding_dim {
            return Err(format!(
                "num_attention_heads × attention_head_dim = {} × {} = {inner} but input_embedding_dim = {}",
                self.dit.num_attention_heads, self.dit.attention_head_dim, self.input_embedding_dim
            ));
        }
        if self.dit.output_dim != self.hidden_size {
            return Err(format!(
                "diffusion_model_cfg.output_dim = {} but hidden_size = {} (the action decoder reads the DiT output)",
                self.dit.output_dim, self.hidden_size
            ));
        }
        if !self.input_embedding_dim.is_multiple_of(2) {
            return Err(format!(
                "input_embedding_dim = {} must be even (sin/cos halves of the action sinusoid)",
                self.input_embedding_dim
            ));
        }
        if self.add_pos_embed && self.max_seq_len < self.action_horizon {
            return Err(format!(
                "max_seq_len = {} is shorter than action_horizon = {}",
                self.max_seq_len, self.action_horizon
            ));
        }
        Ok(())
    }
}

fn usize_key(obj: &Value, scope: &str, key: &str) -> std::result::Result<usize, String> {
    match obj.get(key) {
        None => Err(format!("missing key `{scope}.{key}`")),
        Some(v) => v
            .as_u64()
            .map(|x| x as usize)
            .ok_or_else(|| format!("`{scope}.{key}` must be a non-negative integer, found {v}")),
    }
}

fn usize_or(obj: &Value, scope: &str, key: &str, default: usize) -> std::result::Result<usize, String> {
    match obj.get(key) {
        None | Some(Value::Null) => Ok(default),
        Some(_) => usize_key(obj, scope, key),
    }
}

fn bool_or(obj: &Value, scope: &str, key: &str, default: bool) -> std::result::Result<bool, String> {
    match obj.get(key) {
        None | Some(Value::Null) => Ok(default),
        Some(v) => v.as_bool().ok_or_else(|| format!("`{scope}.{key}` must be true or false, found {v}")),
    }
}
