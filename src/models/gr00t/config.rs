//! The GR00T action head's hyper-parameters, read from the checkpoint layouts people hold:
//!
//! - Isaac-GR00T folders, told apart by `model_type` (docs/models/gr00t-variants.md §1):
//!   `gr00t_n1` and `gr00t_n1_5` nest the head under `action_head_cfg`, `Gr00tN1d6` and `Gr00tN1d7`
//!   are flat;
//! - LeRobot's saved policy (`"type": "groot"`), whose `config.json` carries no head keys: the head
//!   is the one of `base_model_path`'s own config (a folder, resolved against the checkpoint folder,
//!   or a released model id, whose published config is built in here).
//!
//! Only what the forward pass needs is kept. The four variants are one shape family: a variant is
//! a set of switches on the same forward pass (VL LayerNorm, VL self-attention, future tokens,
//! cross-attention width, the AlternateVLDiT key masks), so everything downstream reads the switches,
//! never the variant's name. The number of embodiments is taken from the tensors (fine-tunes grow it
//! without touching the config).
//!
//! Absent keys take the upstream class defaults, except where those would silently build another
//! network than the checkpoint's (then the key is required, with a message saying why): e.g. an
//! absent `positional_embeddings` means diffusers' sinusoidal embedding upstream, which this engine
//! does not implement.

use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::error::{Error, Result};

/// Which GR00T head a config describes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Variant {
    N1,
    N1_5,
    N1_6,
    N1_7,
}

impl Variant {
    pub fn name(self) -> &'static str {
        match self {
            Variant::N1 => "GR00T-N1",
            Variant::N1_5 => "GR00T-N1.5",
            Variant::N1_6 => "GR00T-N1.6",
            Variant::N1_7 => "GR00T-N1.7",
        }
    }
}

/// Where a checkpoint keeps the head's tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TensorLayout {
    /// Isaac-GR00T: `action_head.*`.
    Isaac,
    /// LeRobot's saved policy: `_groot_model.action_head.*`.
    LeRobot,
}

impl TensorLayout {
    pub fn prefix(self) -> &'static str {
        match self {
            TensorLayout::Isaac => super::TENSOR_PREFIX,
            TensorLayout::LeRobot => super::LEROBOT_TENSOR_PREFIX,
        }
    }
}

/// What one DiT block attends to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BlockKind {
    /// Self-attention over the DiT sequence (the blocks ACG may perturb).
    SelfAttention,
    /// Cross-attention to every VL token (N1, N1.5, N1.6/N1.7 without the alternate DiT).
    CrossAll,
    /// AlternateVLDiT: cross-attention to the non-image tokens (`!image_mask & vl_attention_mask`).
    CrossNonImage,
    /// AlternateVLDiT: cross-attention to the image tokens (`image_mask & vl_attention_mask`).
    CrossImage,
}

impl BlockKind {
    pub fn is_cross(self) -> bool {
        self != BlockKind::SelfAttention
    }
    pub fn describe(self) -> &'static str {
        match self {
            BlockKind::SelfAttention => "self-attention",
            BlockKind::CrossAll => "all VL tokens",
            BlockKind::CrossNonImage => "non-image tokens",
            BlockKind::CrossImage => "image tokens",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct DitConfig {
    pub num_layers: usize,
    pub num_attention_heads: usize,
    pub attention_head_dim: usize,
    pub output_dim: usize,
    pub interleave_self_attention: bool,
    /// C: width of the VL tokens that cross-attention K/V read (N1: the DiT width D; N1.5+: the
    /// backbone's `backbone_embedding_dim`).
    pub cross_attention_dim: usize,
}

/// The VL self-attention stack (N1.5, N1.7): pre-LN transformer blocks of width C = heads × head_dim
/// on the VL tokens, once per chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct VlSelfAttentionConfig {
    pub num_layers: usize,
    pub num_attention_heads: usize,
    pub attention_head_dim: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct HeadConfig {
    pub variant: Variant,
    pub tensor_layout: TensorLayout,
    /// A: action width (N1/N1.5 `action_dim`, N1.6/N1.7 `max_action_dim`).
    pub action_dim: usize,
    pub action_horizon: usize,
    pub hidden_size: usize,
    pub input_embedding_dim: usize,
    pub max_state_dim: usize,
    /// N1.7: states of this many control steps are flattened into the one state token.
    pub state_history_length: usize,
    /// As written in the config; the loaded model takes E from the tensors.
    pub max_num_embodiments: usize,
    pub num_inference_timesteps: usize,
    pub num_timestep_buckets: usize,
    pub add_pos_embed: bool,
    pub max_seq_len: usize,
    /// Learned tokens between the state token and the action tokens (N1.5: 32, else 0).
    pub num_future_tokens: usize,
    /// `vlln`: affine LayerNorm (eps 1e-5) of the VL tokens before anything reads them.
    pub use_vlln: bool,
    pub vl_self_attention: Option<VlSelfAttentionConfig>,
    /// AlternateVLDiT (N1.6, N1.7): cross block i attends to the non-image tokens when
    /// `i % (2n) == 0`, else to the image tokens. `None`: every cross block sees every token.
    pub attend_text_every_n_blocks: Option<usize>,
    /// N1.6 trained with state dropout holds a `mask_token` [1, 1, D]: loaded, never used (it only
    /// replaces dropped states in training).
    pub mask_token: bool,
    pub dit: DitConfig,
    /// LeRobot layout: where the head config came from (the base config file, or the released
    /// model id whose published config was used).
    pub base_model: Option<BaseModel>,
}

/// The head config of a LeRobot saved policy.
#[derive(Debug, Clone, PartialEq)]
pub enum BaseModel {
    /// `base_model_path`'s `config.json`.
    Folder(PathBuf),
    /// A released model id with no local config: its published config, with A, S_max and E taken
    /// from the tensors (fine-tunes resize them).
    Released(String),
}

/// Released models whose config a LeRobot policy may name by id (`base_model_path`).
pub const RELEASED_BASES: [&str; 2] = ["nvidia/GR00T-N1.5-3B", "nvidia/GR00T-N1.7-3B"];

impl HeadConfig {
    /// D, the DiT token width (= heads × head_dim).
    pub fn d(&self) -> usize {
        self.input_embedding_dim
    }
    /// C, the width of the VL tokens (`vl_embeds`).
    pub fn vl_width(&self) -> usize {
        self.dit.cross_attention_dim
    }
    /// Input width of the state encoder: `max_state_dim × state_history_length`.
    pub fn state_width(&self) -> usize {
        self.max_state_dim * self.state_history_length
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
    /// What DiT block `i` attends to (upstream's rule, literally: `i % (2n) == 0` is non-image).
    pub fn block_kind(&self, i: usize) -> BlockKind {
        if !self.is_cross_block(i) {
            return BlockKind::SelfAttention;
        }
        match self.attend_text_every_n_blocks {
            None => BlockKind::CrossAll,
            Some(n) if i.is_multiple_of(2 * n) => BlockKind::CrossNonImage,
            Some(_) => BlockKind::CrossImage,
        }
    }
    /// Whether the head reads `vl_attention_mask` and `image_mask` (the AlternateVLDiT).
    pub fn uses_masks(&self) -> bool {
        self.attend_text_every_n_blocks.is_some()
    }
    /// The blocks of each kind.
    pub fn blocks_of(&self, kind: BlockKind) -> Vec<usize> {
        (0..self.dit.num_layers).filter(|&i| self.block_kind(i) == kind).collect()
    }

    /// The variant's name, for `acg info` and messages.
    pub fn variant_name(&self) -> &'static str {
        self.variant.name()
    }

    /// ACG's default blocks for this depth: the depth-proportional image of the paper's 7, 9, 11 on
    /// 16 layers, `{2·⌊(b+1)·L/32⌋ − 1 : b ∈ 7, 9, 11}` (L = 16: 7, 9, 11; 32: 15, 19, 23; 12: 5, 7).
    /// Block b of a 16-layer DiT covers blocks 2b, 2b+1 of a 32-layer one, whose self-attention block
    /// is 2b+1: the same count of perturbed blocks at the same relative depth, and the same
    /// shared-prefix fraction (so the same ACG/vanilla cost). Not validated on a trained 32-layer
    /// policy; a checkpoint's `acg` recommendation overrides it.
    pub fn default_acg_blocks(&self) -> Vec<usize> {
        let l = self.dit.num_layers;
        let mut v = Vec::new();
        for b in super::DEFAULT_ACG_BLOCKS {
            let k = (b + 1) * l / 32;
            if k == 0 {
                continue;
            }
            let blk = 2 * k - 1;
            if blk < l && !self.is_cross_block(blk) && !v.contains(&blk) {
                v.push(blk);
            }
        }
        if v.is_empty() {
            // Too shallow for the rule: the 16-layer default (refused by the guidance checks if it
            // does not fit, as a wrong request would be).
            v = super::DEFAULT_ACG_BLOCKS.to_vec();
        }
        v
    }

    /// GR00T-N1-2B's action head (the released checkpoint's values).
    pub fn n1_2b() -> Self {
        HeadConfig {
            variant: Variant::N1,
            tensor_layout: TensorLayout::Isaac,
            action_dim: 32,
            action_horizon: 16,
            hidden_size: 1024,
            input_embedding_dim: 1536,
            max_state_dim: 64,
            state_history_length: 1,
            max_num_embodiments: 32,
            num_inference_timesteps: 16,
            num_timestep_buckets: 1000,
            add_pos_embed: true,
            max_seq_len: 1024,
            num_future_tokens: 0,
            use_vlln: false,
            vl_self_attention: None,
            attend_text_every_n_blocks: None,
            mask_token: false,
            dit: DitConfig {
                num_layers: 16,
                num_attention_heads: 32,
                attention_head_dim: 48,
                output_dim: 1024,
                interleave_self_attention: true,
                cross_attention_dim: 1536,
            },
            base_model: None,
        }
    }

    /// GR00T-N1.5-3B's action head (nvidia/GR00T-N1.5-3B's config.json).
    pub fn n1_5_3b() -> Self {
        HeadConfig {
            variant: Variant::N1_5,
            num_inference_timesteps: 4,
            num_future_tokens: 32,
            use_vlln: true,
            vl_self_attention: Some(VlSelfAttentionConfig {
                num_layers: 4,
                num_attention_heads: 32,
                attention_head_dim: 64,
            }),
            dit: DitConfig { cross_attention_dim: 2048, ..Self::n1_2b().dit },
            ..Self::n1_2b()
        }
    }

    /// GR00T-N1.6-3B's action head (nvidia/GR00T-N1.6-3B's config.json; trained with state dropout,
    /// so it holds a mask token).
    pub fn n1_6_3b() -> Self {
        HeadConfig {
            variant: Variant::N1_6,
            action_dim: 128,
            action_horizon: 50,
            max_state_dim: 128,
            num_inference_timesteps: 4,
            use_vlln: true,
            attend_text_every_n_blocks: Some(2),
            mask_token: true,
            dit: DitConfig { num_layers: 32, cross_attention_dim: 2048, ..Self::n1_2b().dit },
            ..Self::n1_2b()
        }
    }

    /// GR00T-N1.7-3B's action head (nvidia/GR00T-N1.7-3B's config.json, which LeRobot 0.6.1's
    /// `GR00T_N1_7_DEFAULTS` mirror).
    pub fn n1_7_3b() -> Self {
        HeadConfig {
            variant: Variant::N1_7,
            action_dim: 132,
            action_horizon: 40,
            max_state_dim: 132,
            num_inference_timesteps: 4,
            use_vlln: true,
            vl_self_attention: Some(VlSelfAttentionConfig {
                num_layers: 4,
                num_attention_heads: 32,
                attention_head_dim: 64,
            }),
            attend_text_every_n_blocks: Some(2),
            dit: DitConfig { num_layers: 32, cross_attention_dim: 2048, ..Self::n1_2b().dit },
            ..Self::n1_2b()
        }
    }

    /// A small head of the same architecture (16 interleaved blocks) for tests and quick benches.
    pub fn tiny() -> Self {
        HeadConfig {
            action_dim: 8,
            hidden_size: 32,
            input_embedding_dim: 64,
            max_state_dim: 12,
            max_num_embodiments: 4,
            max_seq_len: 32,
            dit: DitConfig {
                num_layers: 16,
                num_attention_heads: 4,
                attention_head_dim: 16,
                output_dim: 32,
                interleave_self_attention: true,
                cross_attention_dim: 64,
            },
            ..Self::n1_2b()
        }
    }

    /// Parses an Isaac-GR00T `config.json` root (the variant from `model_type`); errors are
    /// messages naming the key.
    pub fn from_json(root: &Value) -> std::result::Result<Self, String> {
        let variant = variant_of(root)?;
        let cfg = match variant {
            Variant::N1 => parse_n1(root)?,
            Variant::N1_5 => parse_n1_5(root)?,
            Variant::N1_6 | Variant::N1_7 => parse_flat(root, variant)?,
        };
        cfg.validate()?;
        Ok(cfg)
    }

    /// Parses a checkpoint's `config.json` at `config_path`: an Isaac-GR00T layout, or LeRobot's
    /// saved policy (`"type": "groot"`), whose head config is `base_model_path`'s.
    pub fn from_config_file(root: &Value, config_path: &Path) -> Result<Self> {
        let cfg_err = |path: &Path, msg: String| Error::Config { path: path.to_path_buf(), msg };
        if root.get("type").and_then(Value::as_str) != Some("groot") {
            return Self::from_json(root).map_err(|m| cfg_err(config_path, m));
        }
        // LeRobot: the policy's config has no head keys; LeRobot rebuilds the head from the base
        // model's config (`GR00TN15.from_pretrained(base_model_path)` / `GR00TN17.from_pretrained`).
        let base = match root.get("base_model_path") {
            Some(Value::String(s)) if !s.is_empty() => s.clone(),
            other => {
                return Err(cfg_err(
                    config_path,
                    format!(
                        "LeRobot groot policy without a `base_model_path` (found {}): the head config is the base model's",
                        other.unwrap_or(&Value::Null)
                    ),
                ))
            }
        };
        let dir = config_path.parent().unwrap_or(Path::new("."));
        // Relative paths are the checkpoint folder's (LeRobot resolves them against its working
        // directory, which makes a saved folder depend on where it is run from).
        let base_dir = dir.join(&base);
        let base_config = base_dir.join("config.json");
        let mut cfg = if crate::io::exists(&base_config) {
            let base_root = super::super::read_config_json(&base_config)?;
            let mut cfg = Self::from_json(&base_root).map_err(|m| cfg_err(&base_config, m))?;
            cfg.base_model = Some(BaseModel::Folder(base_config.clone()));
            cfg
        } else if let Some(released) = released_config(&base) {
            HeadConfig { base_model: Some(BaseModel::Released(base.clone())), ..released }
        } else {
            let shown = crate::error::escape(&base);
            let why = if crate::io::exists(&base_dir) {
                format!("{} has no config.json", crate::error::shown(&base_dir))
            } else {
                format!("{} does not exist", crate::error::shown(&base_config))
            };
            return Err(cfg_err(
                config_path,
                format!(
                    "`base_model_path` = \"{shown}\": the head config is the base model's, but {why} \
                     (a relative path is taken from this checkpoint folder), and it is none of the \
                     released models whose config is built in ({})",
                    RELEASED_BASES.join(", ")
                ),
            ));
        };
        if !matches!(cfg.variant, Variant::N1_5 | Variant::N1_7) {
            return Err(cfg_err(
                config_path,
                format!(
                    "LeRobot groot policies hold GR00T-N1.5 (LeRobot ≤ 0.5) or GR00T-N1.7 (LeRobot 0.6) heads, \
                     but base_model_path's config describes a {} head",
                    cfg.variant.name()
                ),
            ));
        }
        cfg.tensor_layout = TensorLayout::LeRobot;
        // LeRobot 0.6's `num_inference_timesteps` (null by default) overrides the base config's.
        match root.get("num_inference_timesteps") {
            None | Some(Value::Null) => {}
            Some(_) => {
                cfg.num_inference_timesteps =
                    usize_key(root, "", "num_inference_timesteps").map_err(|m| cfg_err(config_path, m))?
            }
        }
        cfg.validate().map_err(|m| cfg_err(config_path, m))?;
        Ok(cfg)
    }

    /// Internal consistency of the numbers (shapes are checked against the tensors at load).
    pub fn validate(&self) -> std::result::Result<(), String> {
        let mut positive = vec![
            ("action_dim", self.action_dim),
            ("action_horizon", self.action_horizon),
            ("hidden_size", self.hidden_size),
            ("input_embedding_dim", self.input_embedding_dim),
            ("max_state_dim", self.max_state_dim),
            ("state_history_length", self.state_history_length),
            ("num_inference_timesteps", self.num_inference_timesteps),
            ("num_timestep_buckets", self.num_timestep_buckets),
            ("diffusion_model_cfg.num_layers", self.dit.num_layers),
            ("diffusion_model_cfg.num_attention_heads", self.dit.num_attention_heads),
            ("diffusion_model_cfg.attention_head_dim", self.dit.attention_head_dim),
            ("backbone_embedding_dim", self.dit.cross_attention_dim),
        ];
        if let Some(n) = self.attend_text_every_n_blocks {
            positive.push(("attend_text_every_n_blocks", n));
        }
        if let Some(v) = &self.vl_self_attention {
            positive.push(("vl_self_attention_cfg.num_attention_heads", v.num_attention_heads));
            positive.push(("vl_self_attention_cfg.attention_head_dim", v.attention_head_dim));
        }
        for (k, v) in positive {
            if v == 0 {
                return Err(format!("`{k}` must be positive, found 0"));
            }
        }
        // Guards against configs that would make us allocate absurd amounts before the tensor checks.
        let mut limits = vec![
            ("action_dim", self.action_dim, 1 << 12),
            ("action_horizon", self.action_horizon, 1 << 12),
            ("hidden_size", self.hidden_size, 1 << 16),
            ("input_embedding_dim", self.input_embedding_dim, 1 << 16),
            ("max_state_dim", self.max_state_dim, 1 << 14),
            ("state_history_length", self.state_history_length, 1 << 10),
            ("max_state_dim × state_history_length", self.state_width(), 1 << 16),
            ("num_inference_timesteps", self.num_inference_timesteps, crate::limits::MAX_STEPS),
            // Time buckets are sinusoid arguments in f32: beyond 2^20 they stop being exact.
            ("num_timestep_buckets", self.num_timestep_buckets, 1 << 20),
            ("max_seq_len", self.max_seq_len, 1 << 20),
            ("diffusion_model_cfg.num_layers", self.dit.num_layers, 1024),
            ("backbone_embedding_dim", self.dit.cross_attention_dim, 1 << 16),
            ("num_target_vision_tokens", self.num_future_tokens, 1 << 12),
        ];
        if let Some(v) = &self.vl_self_attention {
            limits.push(("vl_self_attention_cfg.num_layers", v.num_layers, 1024));
        }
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
        if let Some(v) = &self.vl_self_attention {
            let inner = v.num_attention_heads * v.attention_head_dim;
            if inner != self.dit.cross_attention_dim {
                return Err(format!(
                    "vl_self_attention_cfg: num_attention_heads × attention_head_dim = {} × {} = {inner} \
                     but the VL tokens are backbone_embedding_dim = {} wide",
                    v.num_attention_heads, v.attention_head_dim, self.dit.cross_attention_dim
                ));
            }
        }
        if self.attend_text_every_n_blocks.is_some() && !self.dit.interleave_self_attention {
            return Err("use_alternate_vl_dit needs diffusion_model_cfg.interleave_self_attention = true \
                 (AlternateVLDiT refuses anything else)"
                .into());
        }
        Ok(())
    }
}

/// The released config of a model id a LeRobot policy may name.
fn released_config(id: &str) -> Option<HeadConfig> {
    match id {
        "nvidia/GR00T-N1.5-3B" => Some(HeadConfig::n1_5_3b()),
        "nvidia/GR00T-N1.7-3B" => Some(HeadConfig::n1_7_3b()),
        _ => None,
    }
}

/// The variant of an Isaac-GR00T config, from `model_type` (spellings as LeRobot 0.6.1's detector
/// accepts them, case-insensitive, `-` read as `_`).
fn variant_of(root: &Value) -> std::result::Result<Variant, String> {
    let Some(mt) = root.get("model_type") else {
        // Older GR00T-N1 exports carry no model_type; N1.5's head keys then say which it is.
        let head = root
            .get("action_head_cfg")
            .ok_or("no `model_type` and no `action_head_cfg` object (is this a GR00T checkpoint?)")?;
        let n1_5 = N1_5_KEYS.iter().any(|k| head.get(*k).is_some_and(|v| !v.is_null()));
        return Ok(if n1_5 { Variant::N1_5 } else { Variant::N1 });
    };
    let s = mt.as_str().ok_or_else(|| format!("`model_type` must be a string, found {mt}"))?;
    let norm = s.to_ascii_lowercase().replace('-', "_");
    Ok(match norm.as_str() {
        "gr00t_n1" => Variant::N1,
        "gr00t_n1_5" | "gr00tn1_5" | "gr00t_n15" | "gr00t_n1d5" | "gr00tn1d5" => Variant::N1_5,
        "gr00tn1d6" | "gr00t_n1d6" | "gr00t_n1_6" => Variant::N1_6,
        "gr00tn1d7" | "gr00t_n1d7" | "gr00t_n1_7" => Variant::N1_7,
        _ => {
            return Err(format!(
                "`model_type` = \"{}\" is not a GR00T head this engine runs (gr00t_n1, gr00t_n1_5, Gr00tN1d6, Gr00tN1d7)",
                crate::error::escape(s)
            ))
        }
    })
}

/// Keys only N1.5's `action_head_cfg` has.
const N1_5_KEYS: [&str; 3] = ["use_vlln", "vl_self_attention_cfg", "num_target_vision_tokens"];

fn parse_n1(root: &Value) -> std::result::Result<HeadConfig, String> {
    let head =
        root.get("action_head_cfg").ok_or("no `action_head_cfg` object (is this a GR00T checkpoint?)")?;
    if !head.is_object() {
        return Err("`action_head_cfg` is not an object".into());
    }
    // N1.5 heads carry these: a gr00t_n1 config that sets one is contradictory.
    for key in N1_5_KEYS {
        if let Some(v) = head.get(key) {
            let active = match v {
                Value::Bool(b) => *b,
                Value::Null => false,
                Value::Number(n) => n.as_u64() != Some(0),
                _ => true,
            };
            if active {
                return Err(format!(
                    "`action_head_cfg.{key}` is set but `model_type` is gr00t_n1: GR00T-N1 heads have no VL \
                     LayerNorm, VL self-attention or future tokens (a GR00T-N1.5 config has model_type gr00t_n1_5)"
                ));
            }
        }
    }
    let scope = "action_head_cfg";
    let dit = head.get("diffusion_model_cfg").ok_or("no `action_head_cfg.diffusion_model_cfg` object")?;
    let d = usize_key(head, scope, "input_embedding_dim")?;
    let hidden = usize_key(head, scope, "hidden_size")?;
    let cross = match dit.get("cross_attention_dim") {
        None | Some(Value::Null) => d,
        Some(_) => usize_key(dit, "diffusion_model_cfg", "cross_attention_dim")?,
    };
    let dit = parse_dit(dit, DitDefaults::N1 { output_dim: hidden }, cross)?;
    Ok(HeadConfig {
        variant: Variant::N1,
        tensor_layout: TensorLayout::Isaac,
        action_dim: usize_key(head, scope, "action_dim")?,
        action_horizon: usize_key(head, scope, "action_horizon")?,
        hidden_size: hidden,
        input_embedding_dim: d,
        max_state_dim: usize_key(head, scope, "max_state_dim")?,
        state_history_length: 1,
        max_num_embodiments: usize_or(head, scope, "max_num_embodiments", 32)?,
        num_inference_timesteps: usize_or(head, scope, "num_inference_timesteps", 16)?,
        num_timestep_buckets: usize_or(head, scope, "num_timestep_buckets", 1000)?,
        add_pos_embed: bool_or(head, scope, "add_pos_embed", true)?,
        max_seq_len: usize_or(head, scope, "max_seq_len", 1024)?,
        num_future_tokens: 0,
        use_vlln: false,
        vl_self_attention: None,
        attend_text_every_n_blocks: None,
        mask_token: false,
        dit,
        base_model: None,
    })
}

/// N1.5: `FlowmatchingActionHeadConfig` nested under `action_head_cfg`.
fn parse_n1_5(root: &Value) -> std::result::Result<HeadConfig, String> {
    let head = root
        .get("action_head_cfg")
        .ok_or("no `action_head_cfg` object (GR00T-N1.5 nests its head config)")?;
    if !head.is_object() {
        return Err("`action_head_cfg` is not an object".into());
    }
    let scope = "action_head_cfg";
    let d = usize_or(head, scope, "input_embedding_dim", 1536)?;
    let hidden = usize_or(head, scope, "hidden_size", 1024)?;
    let c = usize_or(head, scope, "backbone_embedding_dim", 1536)?;
    let dit_json =
        head.get("diffusion_model_cfg").ok_or("no `action_head_cfg.diffusion_model_cfg` object")?;
    // DiT(**diffusion_model_cfg): without cross_attention_dim its K/V would read D-wide tokens, not
    // the C-wide ones vlln emits.
    let cross =
        match dit_json.get("cross_attention_dim") {
            None | Some(Value::Null) => return Err(
                "missing key `diffusion_model_cfg.cross_attention_dim` (GR00T-N1.5's cross-attention reads \
                        backbone_embedding_dim-wide VL tokens; upstream would build D-wide K/V without it)"
                    .into(),
            ),
            Some(_) => usize_key(dit_json, "diffusion_model_cfg", "cross_attention_dim")?,
        };
    if cross != c {
        return Err(format!(
            "diffusion_model_cfg.cross_attention_dim = {cross} but backbone_embedding_dim = {c}: the DiT's K/V read \
             the backbone_embedding_dim-wide VL tokens"
        ));
    }
    let dit = parse_dit(dit_json, DitDefaults::Class, cross)?;
    let use_vlln = bool_or(head, scope, "use_vlln", true)?;
    // use_vlln switches both vlln and the VL self-attention (FlowmatchingActionHead.__init__).
    let vl_self_attention = if use_vlln {
        match head.get("vl_self_attention_cfg") {
            None | Some(Value::Null) => {
                return Err("`action_head_cfg.use_vlln` is true but there is no `vl_self_attention_cfg` \
                            (upstream builds SelfAttentionTransformer(**vl_self_attention_cfg))"
                    .into())
            }
            Some(v) => parse_vl_self_attention(v)?,
        }
    } else {
        None
    };
    let num_inference_timesteps =
        match head.get("num_inference_timesteps") {
            None | Some(Value::Null) => return Err(
                "missing key `action_head_cfg.num_inference_timesteps` (GR00T-N1.5's config class has no \
                        default: upstream get_action would fail)"
                    .into(),
            ),
            Some(_) => usize_key(head, scope, "num_inference_timesteps")?,
        };
    Ok(HeadConfig {
        variant: Variant::N1_5,
        tensor_layout: TensorLayout::Isaac,
        action_dim: usize_key(head, scope, "action_dim")?,
        action_horizon: usize_key(head, scope, "action_horizon")?,
        hidden_size: hidden,
        input_embedding_dim: d,
        max_state_dim: usize_key(head, scope, "max_state_dim")?,
        state_history_length: 1,
        max_num_embodiments: usize_or(head, scope, "max_num_embodiments", 32)?,
        num_inference_timesteps,
        num_timestep_buckets: usize_or(head, scope, "num_timestep_buckets", 1000)?,
        add_pos_embed: bool_or(head, scope, "add_pos_embed", true)?,
        max_seq_len: usize_or(head, scope, "max_seq_len", 1024)?,
        num_future_tokens: usize_or(head, scope, "num_target_vision_tokens", 32)?,
        use_vlln,
        vl_self_attention,
        attend_text_every_n_blocks: None,
        mask_token: false,
        dit,
        base_model: None,
    })
}

/// N1.6 (`Gr00tN1d6Config`) and N1.7 (`GR00TN17Config`): flat configs.
fn parse_flat(root: &Value, variant: Variant) -> std::result::Result<HeadConfig, String> {
    let scope = "";
    let n16 = variant == Variant::N1_6;
    // The class defaults (N1.6: Gr00tN1d6Config's fields; N1.7: GR00T_N1_7_DEFAULTS).
    let (def_sd, def_ad, def_t, def_dropout) = if n16 { (29, 29, 16, 0.0) } else { (132, 132, 40, 0.2) };
    let c = usize_or(root, scope, "backbone_embedding_dim", 2048)?;
    let hidden = usize_or(root, scope, "hidden_size", 1024)?;
    let dit = match root.get("diffusion_model_cfg") {
        None | Some(Value::Null) => DitConfig {
            num_layers: 32,
            num_attention_heads: 32,
            attention_head_dim: 48,
            output_dim: 1024,
            interleave_self_attention: true,
            cross_attention_dim: c,
        },
        Some(v) => {
            // The head passes cross_attention_dim = backbone_embedding_dim itself; a second one in
            // the dict is a TypeError upstream.
            if v.get("cross_attention_dim").is_some() {
                return Err("`diffusion_model_cfg.cross_attention_dim` is set, but the head passes \
                            backbone_embedding_dim as the DiT's cross_attention_dim (upstream refuses a second value)"
                    .into());
            }
            parse_dit(v, DitDefaults::Class, c)?
        }
    };
    let alternate = bool_or(root, scope, "use_alternate_vl_dit", true)?;
    // N1.7 builds the VL self-attention iff its cfg is non-empty with num_layers > 0 (independent of
    // use_vlln; the `use_vl_self_attention` key is read by no head code); N1.6 has none.
    let vl_self_attention = match (n16, root.get("vl_self_attention_cfg")) {
        (true, _) | (false, None | Some(Value::Null)) => None,
        (false, Some(v)) if v.as_object().is_some_and(|o| o.is_empty()) => None,
        (false, Some(v)) => parse_vl_self_attention(v)?,
    };
    let dropout = match root.get("state_dropout_prob") {
        None | Some(Value::Null) => def_dropout,
        Some(v) => v.as_f64().ok_or_else(|| format!("`state_dropout_prob` must be a number, found {v}"))?,
    };
    Ok(HeadConfig {
        variant,
        tensor_layout: TensorLayout::Isaac,
        action_dim: usize_or(root, scope, "max_action_dim", def_ad)?,
        action_horizon: usize_or(root, scope, "action_horizon", def_t)?,
        hidden_size: hidden,
        input_embedding_dim: usize_or(root, scope, "input_embedding_dim", 1536)?,
        max_state_dim: usize_or(root, scope, "max_state_dim", def_sd)?,
        state_history_length: if n16 { 1 } else { usize_or(root, scope, "state_history_length", 1)? },
        max_num_embodiments: usize_or(root, scope, "max_num_embodiments", 32)?,
        num_inference_timesteps: usize_or(root, scope, "num_inference_timesteps", 4)?,
        num_timestep_buckets: usize_or(root, scope, "num_timestep_buckets", 1000)?,
        add_pos_embed: bool_or(root, scope, "add_pos_embed", true)?,
        max_seq_len: usize_or(root, scope, "max_seq_len", 1024)?,
        num_future_tokens: 0,
        use_vlln: bool_or(root, scope, "use_vlln", true)?,
        vl_self_attention,
        attend_text_every_n_blocks: match alternate {
            true => Some(usize_or(root, scope, "attend_text_every_n_blocks", 2)?),
            false => None,
        },
        // Only N1.6 creates the parameter (N1.7 zeroes dropped states instead).
        mask_token: n16 && dropout > 0.0,
        dit,
        base_model: None,
    })
}

/// Defaults of the DiT keys when absent.
enum DitDefaults {
    /// This engine's N1 parser (unchanged): layer count and heads required, output_dim = hidden_size.
    N1 { output_dim: usize },
    /// The upstream `DiT` class's own defaults (N1.5, N1.6, N1.7 build `DiT(**diffusion_model_cfg)`).
    Class,
}

fn parse_dit(dit: &Value, defaults: DitDefaults, cross: usize) -> std::result::Result<DitConfig, String> {
    let s = "diffusion_model_cfg";
    if !dit.is_object() {
        return Err(format!("`{s}` is not an object"));
    }
    check_unsupported(dit, s)?;
    if let Some(norm) = dit.get("norm_type") {
        if norm.as_str() != Some("ada_norm") {
            return Err(format!("`{s}.norm_type` is {norm}, only \"ada_norm\" is supported"));
        }
    }
    let cfg = match defaults {
        DitDefaults::N1 { output_dim } => DitConfig {
            num_layers: usize_key(dit, s, "num_layers")?,
            num_attention_heads: usize_key(dit, s, "num_attention_heads")?,
            attention_head_dim: usize_key(dit, s, "attention_head_dim")?,
            output_dim: usize_or(dit, s, "output_dim", output_dim)?,
            interleave_self_attention: bool_or(dit, s, "interleave_self_attention", false)?,
            cross_attention_dim: cross,
        },
        DitDefaults::Class => DitConfig {
            num_layers: usize_or(dit, s, "num_layers", 12)?,
            num_attention_heads: usize_or(dit, s, "num_attention_heads", 8)?,
            attention_head_dim: usize_or(dit, s, "attention_head_dim", 64)?,
            output_dim: usize_or(dit, s, "output_dim", 26)?,
            interleave_self_attention: bool_or(dit, s, "interleave_self_attention", false)?,
            cross_attention_dim: cross,
        },
    };
    Ok(cfg)
}

fn parse_vl_self_attention(v: &Value) -> std::result::Result<Option<VlSelfAttentionConfig>, String> {
    let s = "vl_self_attention_cfg";
    if !v.is_object() {
        return Err(format!("`{s}` is not an object"));
    }
    check_unsupported(v, s)?;
    // SelfAttentionTransformer's class defaults.
    let cfg = VlSelfAttentionConfig {
        num_layers: usize_or(v, s, "num_layers", 12)?,
        num_attention_heads: usize_or(v, s, "num_attention_heads", 8)?,
        attention_head_dim: usize_or(v, s, "attention_head_dim", 64)?,
    };
    Ok((cfg.num_layers > 0).then_some(cfg))
}

/// Keys of a `DiT` / `SelfAttentionTransformer` dict that would build another network than the one
/// implemented: refused with the value found rather than run wrongly.
fn check_unsupported(obj: &Value, scope: &str) -> std::result::Result<(), String> {
    match obj.get("positional_embeddings") {
        Some(Value::Null) => {}
        None => {
            return Err(format!(
                "`{scope}.positional_embeddings` is absent, which upstream reads as \"sinusoidal\" (the class \
                 default: a sinusoidal embedding added to every block's input); this engine does not implement \
                 it; every released GR00T config sets null"
            ))
        }
        Some(v) => {
            return Err(format!(
                "`{scope}.positional_embeddings` is {v}: only null (no positional embedding in the blocks) is supported"
            ))
        }
    }
    let fixed: [(&str, Value); 5] = [
        ("attention_bias", Value::Bool(true)),
        ("activation_fn", Value::String("gelu-approximate".into())),
        ("norm_elementwise_affine", Value::Bool(scope == "vl_self_attention_cfg")),
        ("upcast_attention", Value::Bool(false)),
        ("norm_eps", serde_json::json!(1e-5)),
    ];
    for (key, want) in fixed {
        match obj.get(key) {
            None | Some(Value::Null) => {}
            Some(v) if v == &want || (v.as_f64().is_some() && v.as_f64() == want.as_f64()) => {}
            Some(v) => return Err(format!("`{scope}.{key}` is {v}: only {want} is supported")),
        }
    }
    Ok(())
}

fn usize_key(obj: &Value, scope: &str, key: &str) -> std::result::Result<usize, String> {
    let name = if scope.is_empty() { key.to_string() } else { format!("{scope}.{key}") };
    match obj.get(key) {
        None => Err(format!("missing key `{name}`")),
        Some(v) => v
            .as_u64()
            .map(|x| x as usize)
            .ok_or_else(|| format!("`{name}` must be a non-negative integer, found {v}")),
    }
}

fn usize_or(obj: &Value, scope: &str, key: &str, default: usize) -> std::result::Result<usize, String> {
    match obj.get(key) {
        None | Some(Value::Null) => Ok(default),
        Some(_) => usize_key(obj, scope, key),
    }
}

fn bool_or(obj: &Value, scope: &str, key: &str, default: bool) -> std::result::Result<bool, String> {
    let name = if scope.is_empty() { key.to_string() } else { format!("{scope}.{key}") };
    match obj.get(key) {
        None | Some(Value::Null) => Ok(default),
        Some(v) => v.as_bool().ok_or_else(|| format!("`{name}` must be true or false, found {v}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_acg_blocks_follow_depth() {
        let at = |l: usize| {
            let mut c = HeadConfig::n1_2b();
            c.dit.num_layers = l;
            c.default_acg_blocks()
        };
        assert_eq!(at(16), vec![7, 9, 11]);
        assert_eq!(at(32), vec![15, 19, 23]);
        assert_eq!(at(12), vec![5, 7]);
        assert_eq!(at(8), vec![3, 5]);
    }

    #[test]
    fn alternation_is_upstreams_rule() {
        let c = HeadConfig::n1_6_3b();
        assert_eq!(c.blocks_of(BlockKind::CrossNonImage), (0..32).step_by(4).collect::<Vec<_>>());
        assert_eq!(c.blocks_of(BlockKind::CrossImage), (2..32).step_by(4).collect::<Vec<_>>());
        let c3 = HeadConfig { attend_text_every_n_blocks: Some(3), ..c };
        assert_eq!(c3.blocks_of(BlockKind::CrossNonImage)[..3], [0, 6, 12]);
        assert_eq!(c3.blocks_of(BlockKind::CrossImage)[..4], [2, 4, 8, 10]);
    }

    #[test]
    fn released_configs_are_consistent() {
        for c in [HeadConfig::n1_2b(), HeadConfig::n1_5_3b(), HeadConfig::n1_6_3b(), HeadConfig::n1_7_3b()] {
            c.validate().unwrap();
        }
        assert_eq!(HeadConfig::n1_5_3b().seq_len(), 49);
        assert_eq!(HeadConfig::n1_6_3b().seq_len(), 51);
        assert_eq!(HeadConfig::n1_7_3b().seq_len(), 41);
    }
}
