//! Model families behind one small trait, so that the sampler and the guidance code never learn a
//! model's internals.
//!
//! A family (a folder here) turns its checkpoint tensors into backend weights and answers one
//! question per denoising step: *the velocity of each guidance stream at the current actions*. The
//! streams differ only by the perturbation the guidance asks for ([`Stream`]): identity attention
//! for the action rows of chosen self-attention blocks (ACG), unconditional conditioning (CFG),
//! noise added to chosen blocks' inputs (WNG). A family evaluates the streams side by side, as one
//! batch, and is free to share everything they compute alike (GR00T runs the blocks before the
//! first perturbed one once and forks after). Everything else — the Euler update and its direction
//! in time, velocity smoothing, priors, ensembles, the guidance weights — belongs to
//! [`crate::sampler`].
//!
//! Adding a family means adding a folder with a config parser, its tensor list and an
//! [`ActionModel`] implementation, and one arm in [`ModelConfig`] and [`build`].

pub mod expert;
pub mod gr00t;
pub mod pi0;
pub mod smolvla;

use std::collections::HashMap;
use std::path::Path;

use crate::backend::{Backend, Tensor};
use crate::error::{Error, Result};
use crate::observation::Observation;
use crate::weights::{HostTensor, TensorFiles};

pub use expert::{ExpertArch, ExpertKind};
pub use gr00t::HeadConfig;
pub use pi0::Pi0Config;
pub use smolvla::SmolVlaConfig;

/// The role of one stream in a velocity evaluation. Streams are evaluated side by side in one batch;
/// they compute the same thing until the first block where their roles differ.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    Coherent,
    /// ACG: identity attention map for the action rows in the plan's blocks.
    Incoherent,
    /// CFG: the unconditional conditioning (e.g. VL tokens of an empty instruction).
    Uncond,
    /// WNG: the plan's noise is added to the inputs of the plan's blocks.
    Noised,
}

/// Streams one evaluation holds side by side (ACG's coherent + incoherent, CFG's two, WNG's two):
/// what every family sizes its workspaces for.
pub(crate) const MAX_STREAMS: usize = 2;

/// The stream invariants every family's `velocity` relies on: 1..=[`MAX_STREAMS`] streams, the
/// incoherent ones last (they fork off the shared prefix). The sampler never asks otherwise, so a
/// violation is an internal error.
pub(crate) fn check_streams(streams: &[Stream]) -> Result<()> {
    if streams.is_empty() || streams.len() > MAX_STREAMS {
        return Err(Error::Internal(format!(
            "{} streams in one evaluation (1..={MAX_STREAMS})",
            streams.len()
        )));
    }
    if let Some(i) = streams.iter().position(|s| *s == Stream::Incoherent) {
        if streams[i..].iter().any(|s| *s != Stream::Incoherent) {
            return Err(Error::Internal("incoherent streams must come last".into()));
        }
    }
    Ok(())
}

/// What a velocity evaluation's streams need besides their roles.
#[derive(Debug, Clone, Copy, Default)]
pub struct EvalPlan<'a> {
    /// The blocks the guidance acts on (identity attention, WNG noise or feature smoothing).
    pub blocks: &'a [usize],
    /// WNG: `[N, blocks, batch, block_tokens, block_width]` noise for the `Noised` stream (already ×σ).
    pub wng_noise: Option<&'a [f32]>,
    /// Gaussian filter σ along the tokens of the plan's blocks' inputs (`smooth-feature`).
    pub smooth_feature: Option<f32>,
    /// Whether a stream reads the unconditional conditioning (CFG): only then is it uploaded and
    /// its per-chunk work done.
    pub uncond: bool,
}

/// Which way a family integrates its flow.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimeDirection {
    /// GR00T: t = 0 is noise, t = 1 is data, `x ← x + v/N`.
    NoiseToData,
    /// π0, SmolVLA: t = 1 is noise, t = 0 is data, `x ← x − v/N`.
    DataToNoise,
}

/// What the sampler and the guidance code may know about a model.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInfo {
    /// E.g. "GR00T-N1".
    pub variant: String,
    /// T, actions per chunk.
    pub horizon: usize,
    /// A, width of one action.
    pub action_dim: usize,
    /// Euler steps when the caller gives none.
    pub default_steps: usize,
    /// Blocks (layers) of the denoising network, 0-based.
    pub num_blocks: usize,
    /// Blocks whose self-attention ACG may replace by the identity map.
    pub self_attention_blocks: Vec<usize>,
    /// ACG's perturbed blocks when the caller gives none (the checkpoint's recommendation, else the
    /// family's default).
    pub default_acg_blocks: Vec<usize>,
    /// The checkpoint's recommended ACG scale, if it has one.
    pub recommended_scale: Option<f32>,
    /// Rows and width of one item's input to a block (WNG noise and feature smoothing act on them).
    pub block_tokens: usize,
    pub block_width: usize,
    /// Embodiments the weights hold (1 for families without embodiment-specific weights).
    pub num_embodiments: usize,
    pub time: TimeDirection,
}

impl ModelInfo {
    /// The Euler step size for `steps` steps, signed by the family's time direction.
    pub fn dt(&self, steps: usize) -> f32 {
        let dt = 1.0 / steps as f32;
        match self.time {
            TimeDirection::NoiseToData => dt,
            TimeDirection::DataToNoise => -dt,
        }
    }
    pub fn is_self_attention_block(&self, b: usize) -> bool {
        self.self_attention_blocks.contains(&b)
    }
}

/// What can be known of a model from its config and its tensors' headers, before any weight is
/// read or any device touched: enough to validate a whole request up front.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSpec {
    pub config: ModelConfig,
    pub info: ModelInfo,
}

impl ModelSpec {
    pub fn new(config: ModelConfig, num_embodiments: usize, recommended: Option<&Recommendation>) -> Self {
        let info = match &config {
            ModelConfig::Gr00t(c) => gr00t::model_info(c, num_embodiments, recommended),
            ModelConfig::SmolVla(SmolVlaConfig { arch, .. }) | ModelConfig::Pi0(Pi0Config { arch, .. }) => {
                expert::model_info(arch, recommended)
            }
        };
        ModelSpec { config, info }
    }

    /// Checks an observation's fields against the model (the observation's own consistency and
    /// finiteness are [`Observation::validate`]'s); every failure names the tensor, shape or value.
    pub fn check_observation(&self, obs: &Observation) -> Result<()> {
        match &self.config {
            ModelConfig::Gr00t(c) => gr00t::check_observation(c, &self.info, obs),
            ModelConfig::SmolVla(SmolVlaConfig { arch, .. }) | ModelConfig::Pi0(Pi0Config { arch, .. }) => {
                expert::check_observation(arch, obs)
            }
        }
    }

    /// CFG's unconditional conditioning: checks that the observation carries the one this family
    /// reads (GR00T `vl_embeds_uncond`, the experts' `prefix_*_uncond`).
    pub fn check_uncond(&self, obs: &Observation) -> Result<()> {
        match &self.config {
            ModelConfig::Gr00t(_) if obs.vl_uncond.is_none() => Err(Error::Observation(
                "`cfg` needs unconditional VL tokens: the observation has no vl_embeds_uncond [B, S', D]".into(),
            )),
            ModelConfig::SmolVla(_) | ModelConfig::Pi0(_) if obs.prefix_uncond.is_none() => {
                Err(Error::Observation(format!(
                    "`cfg` needs the unconditional prompt's prefix: the observation has no prefix_keys_uncond / prefix_values_uncond [L, B, P', G, d] and prefix_mask_uncond [B, P'] ({} expert)",
                    self.info.variant
                )))
            }
            _ => Ok(()),
        }
    }
}

/// A model family on a backend, as the sampler drives it.
pub trait ActionModel<B: Backend> {
    fn spec(&self) -> &ModelSpec;

    /// Backend bytes a chunk of `batch` rows (draws × observation items) and `steps` steps would
    /// allocate beyond what is already allocated (an estimate that errs high: the sampler refuses a
    /// chunk that cannot fit before allocating anything).
    fn workspace_bytes(&self, obs: &Observation, batch: usize, steps: usize, plan: &EvalPlan) -> u64;

    /// Uploads a chunk's conditioning — batch row b reads observation item `b % obs.batch` — and
    /// computes everything that is constant over the chunk (per-step tables for `steps`, cross K/V,
    /// …), unless `deferred` (the reference schedule recomputes it per pass through
    /// [`ActionModel::refresh_conditioning`]).
    fn begin_chunk(
        &mut self,
        be: &mut B,
        obs: &Observation,
        batch: usize,
        steps: usize,
        plan: &EvalPlan,
        deferred: bool,
    ) -> Result<()>;

    /// Recomputes the per-chunk work, as a schedule without sharing (the reference code's) does
    /// before every network pass.
    fn refresh_conditioning(&mut self, be: &mut B) -> Result<()>;

    /// The velocity of each of `streams` at `x` (`[batch·T, A]`) for step `step`, written to rows
    /// `(slot + s)·batch·T ..` of `out` for stream s.
    #[allow(clippy::too_many_arguments)]
    fn velocity(
        &mut self,
        be: &mut B,
        step: usize,
        x: Tensor,
        streams: &[Stream],
        plan: &EvalPlan,
        out: Tensor,
        slot: usize,
    ) -> Result<()>;
}

/// A checkpoint's model family and its configuration, as read from `config.json`.
#[derive(Debug, Clone, PartialEq)]
pub enum ModelConfig {
    Gr00t(HeadConfig),
    /// LeRobot's SmolVLA (`type: smolvla`).
    SmolVla(SmolVlaConfig),
    /// LeRobot's π0 and π0.5 (`type: pi0` / `pi05`; `arch.kind` says which).
    Pi0(Pi0Config),
}

impl ModelConfig {
    /// Recognises the family from a `config.json` root. Errors are messages naming the key.
    /// (SmolVLA's and π0's side files are not read: see [`ModelConfig::from_json_in`].)
    pub fn from_json(root: &serde_json::Value) -> std::result::Result<Self, String> {
        match Self::from_json_in(root, None) {
            Ok(c) => Ok(c),
            Err(Error::Config { msg, .. }) => Err(msg),
            Err(e) => Err(e.to_string()),
        }
    }

    /// Recognises the family from a `config.json` root in checkpoint folder `dir`, whose side files
    /// (SmolVLA's `vlm_config.json`, π0's `gemma_variants.json`) complete it. LeRobot's
    /// saved policies say their family in `type`; GR00T checkpoints have an `action_head_cfg`.
    pub fn from_json_in(root: &serde_json::Value, dir: Option<&Path>) -> Result<Self> {
        let cfg_path = || dir.map(|d| d.join("config.json")).unwrap_or_else(|| "config.json".into());
        match root.get("type").and_then(|t| t.as_str()) {
            Some("smolvla") => return SmolVlaConfig::from_json(root, dir).map(ModelConfig::SmolVla),
            Some("pi0") => return Pi0Config::from_json(root, dir, ExpertKind::Pi0).map(ModelConfig::Pi0),
            Some("pi05") => return Pi0Config::from_json(root, dir, ExpertKind::Pi05).map(ModelConfig::Pi0),
            _ => {}
        }
        check_policy_type(root).map_err(|msg| Error::Config { path: cfg_path(), msg })?;
        gr00t::config::HeadConfig::from_json(root)
            .map(ModelConfig::Gr00t)
            .map_err(|msg| Error::Config { path: cfg_path(), msg })
    }

    /// Recognises the family from the `config.json` at `config_path` (already parsed as `root`),
    /// following references to other files the layout makes (LeRobot's GR00T policies take their
    /// head config from `base_model_path`). Errors name the file they concern.
    /// SmolVLA's and π0's side files are read from the same folder.
    pub fn from_config_file(root: &serde_json::Value, config_path: &Path) -> Result<Self> {
        if matches!(root.get("type").and_then(|t| t.as_str()), Some("smolvla" | "pi0" | "pi05")) {
            return Self::from_json_in(root, config_path.parent());
        }
        check_policy_type(root).map_err(|msg| Error::Config { path: config_path.to_path_buf(), msg })?;
        gr00t::config::HeadConfig::from_config_file(root, config_path).map(ModelConfig::Gr00t)
    }

    /// Whether a tensor (full name) belongs to the part of the checkpoint this engine runs.
    pub fn wants(&self, full_name: &str) -> bool {
        match self {
            ModelConfig::Gr00t(c) => full_name.starts_with(c.tensor_layout.prefix()),
            ModelConfig::SmolVla(_) => smolvla::NAMING.wants(full_name),
            ModelConfig::Pi0(c) => pi0::naming(c.arch.kind).wants(full_name),
        }
    }

    /// Validates the indexed tensors against the config; returns E and the full names to read, each
    /// with the family's short name. Sizes the config leaves to the tensors (a released base model's
    /// resized widths) are settled here.
    pub(crate) fn validate(&mut self, files: &TensorFiles) -> Result<(usize, Vec<(String, String)>)> {
        match self {
            ModelConfig::Gr00t(c) => gr00t::weights::validate(c, files),
            ModelConfig::SmolVla(c) => Ok((1, expert::validate(&c.arch, &smolvla::NAMING, files)?)),
            ModelConfig::Pi0(c) => Ok((1, expert::validate(&c.arch, pi0::naming(c.arch.kind), files)?)),
        }
    }

    /// Config files besides the checkpoint folder `dir`'s own `config.json` that the config was
    /// read from: GR00T's base model config, SmolVLA's `vlm_config.json`, π0's
    /// `gemma_variants.json` (each where present).
    pub fn other_config_files(&self, dir: &Path) -> Vec<std::path::PathBuf> {
        let side = |name: &str| {
            let p = dir.join(name);
            if crate::io::exists(&p) {
                vec![p]
            } else {
                Vec::new()
            }
        };
        match self {
            ModelConfig::Gr00t(c) => match &c.base_model {
                Some(gr00t::BaseModel::Folder(p)) => vec![p.clone()],
                _ => Vec::new(),
            },
            ModelConfig::SmolVla(_) => side(smolvla::config::VLM_CONFIG_FILE),
            ModelConfig::Pi0(_) => side(pi0::config::GEMMA_VARIANTS_FILE),
        }
    }

    pub fn gr00t(&self) -> Option<&HeadConfig> {
        match self {
            ModelConfig::Gr00t(c) => Some(c),
            _ => None,
        }
    }

    /// The prefix-KV expert's architecture (SmolVLA, π0, π0.5).
    pub fn expert_arch(&self) -> Option<&ExpertArch> {
        match self {
            ModelConfig::Gr00t(_) => None,
            ModelConfig::SmolVla(c) => Some(&c.arch),
            ModelConfig::Pi0(c) => Some(&c.arch),
        }
    }

    /// A one-line description (for `acg info`).
    pub fn variant(&self) -> String {
        match self {
            ModelConfig::Gr00t(c) => c.variant_name().to_string(),
            ModelConfig::SmolVla(_) | ModelConfig::Pi0(_) => {
                self.expert_arch().map(|a| a.kind.name().to_string()).unwrap_or_default()
            }
        }
    }
}

/// A model's host weights by the family's tensor names (GR00T: without the `action_head.` prefix).
#[derive(Debug, Clone)]
pub struct ModelWeights {
    pub config: ModelConfig,
    /// E, taken from the tensors (fine-tunes grow or trim it without touching the config).
    pub num_embodiments: usize,
    pub tensors: HashMap<String, HostTensor>,
    /// The checkpoint's recommended ACG settings, if any.
    pub recommended: Option<Recommendation>,
}

impl ModelWeights {
    pub fn spec(&self) -> ModelSpec {
        ModelSpec::new(self.config.clone(), self.num_embodiments, self.recommended.as_ref())
    }

    /// Removes and returns a tensor (the model moves weights into the backend without copying).
    pub fn take(&mut self, name: &str) -> Result<HostTensor> {
        self.tensors.remove(name).ok_or_else(|| Error::Internal(format!("tensor `{name}` was not loaded")))
    }
}

/// The LeRobot policy types (`config.json` `type`) this engine runs.
const POLICY_TYPES: [&str; 4] = ["smolvla", "pi0", "pi05", "groot"];

/// A LeRobot `type` this engine does not run (`smolvla2`, `act`) is named as such, rather than
/// read as a GR00T config that lacks GR00T's keys. Isaac-GR00T configs (`model_type` or
/// `action_head_cfg`) are left to the GR00T reader whatever else they hold.
fn check_policy_type(root: &serde_json::Value) -> std::result::Result<(), String> {
    let Some(t) = root.get("type") else { return Ok(()) };
    if root.get("model_type").is_some() || root.get("action_head_cfg").is_some() {
        return Ok(());
    }
    match t.as_str() {
        Some(s) if POLICY_TYPES.contains(&s) => Ok(()),
        _ => Err(format!(
            "`type` = {} is not a policy type this engine runs (expected one of: {})",
            crate::error::escape(&t.to_string()),
            POLICY_TYPES.join(", ")
        )),
    }
}

/// ACG settings a checkpoint's `config.json` recommends (`"acg": {"scale": 3.0, "blocks": [9]}`).
#[derive(Debug, Clone, PartialEq)]
pub struct Recommendation {
    pub scale: f32,
    pub blocks: Vec<usize>,
}

impl Recommendation {
    /// Reads the optional `acg` object; present but malformed is an error naming the key.
    pub fn from_json(root: &serde_json::Value) -> std::result::Result<Option<Self>, String> {
        let Some(a) = root.get("acg") else { return Ok(None) };
        if a.is_null() {
            return Ok(None);
        }
        let scale = a.get("scale").and_then(|s| s.as_f64()).filter(|s| s.is_finite()).ok_or_else(|| {
            format!(
                "`acg.scale` must be a finite number, found {}",
                a.get("scale").unwrap_or(&serde_json::Value::Null)
            )
        })?;
        let blocks = a
            .get("blocks")
            .and_then(|b| b.as_array())
            .and_then(|b| b.iter().map(|x| x.as_u64().map(|v| v as usize)).collect::<Option<Vec<_>>>())
            .filter(|b| !b.is_empty())
            .ok_or_else(|| {
                format!(
                    "`acg.blocks` must be a non-empty list of block indices, found {}",
                    a.get("blocks").unwrap_or(&serde_json::Value::Null)
                )
            })?;
        if let Some(key) =
            a.as_object().and_then(|o| o.keys().find(|k| !matches!(k.as_str(), "scale" | "blocks")))
        {
            return Err(format!(
                "unknown key `acg.{}` (the `acg` object takes scale and blocks)",
                crate::error::escape(key)
            ));
        }
        Ok(Some(Recommendation { scale: scale as f32, blocks }))
    }
}

/// Builds the family's model on a backend, moving the weights into it. Models are `Send` so that a
/// policy can be handed to another thread (the Python and C bindings do).
pub fn build<B: Backend + 'static>(
    be: &mut B,
    weights: ModelWeights,
) -> Result<Box<dyn ActionModel<B> + Send>> {
    match weights.config {
        ModelConfig::Gr00t(_) => Ok(Box::new(gr00t::Gr00tModel::new(be, weights)?)),
        ModelConfig::SmolVla(_) | ModelConfig::Pi0(_) => Ok(Box::new(expert::ExpertModel::new(be, weights)?)),
    }
}

/// Reads and parses a checkpoint's `config.json` (a regular file: a FIFO or a folder is refused).
pub fn read_config_json(path: &Path) -> Result<serde_json::Value> {
    let text = crate::io::read_text(path, crate::io::MAX_JSON_BYTES)?;
    serde_json::from_str(&text)
        .map_err(|e| Error::Config { path: path.into(), msg: format!("unreadable JSON: {e}") })
}
