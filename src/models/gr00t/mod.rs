//! The GR00T family's flow-matching action heads: GR00T-N1, N1.5, N1.6 and N1.7 as variants of one
//! forward pass, distinguished by the switches of [`HeadConfig`] (VL LayerNorm, VL self-attention,
//! future tokens, cross-attention width, AlternateVLDiT key masks).
//!
//! - [`config`]: the checkpoint layouts' `config.json` → [`HeadConfig`].
//! - [`weights`]: the tensors a config implies, and their validation against a checkpoint.
//! - [`forward`]: the network written once against [`Backend`], with the per-chunk precompute (VL
//!   LayerNorm and self-attention, cross K/V, key masks) and the shared-prefix fork of the guidance
//!   streams.

pub mod config;
pub(crate) mod forward;
pub mod weights;

pub use config::{BaseModel, BlockKind, DitConfig, HeadConfig, TensorLayout, Variant, VlSelfAttentionConfig};
pub use weights::expected_tensors;

use crate::backend::{Backend, Tensor};
use crate::error::{Error, Result};
use crate::models::{
    ActionModel, EvalPlan, ModelInfo, ModelSpec, ModelWeights, Recommendation, Stream, TimeDirection,
};
use crate::observation::Observation;

/// ACG's default perturbed blocks for a 16-layer GR00T head: the 4th–6th of its 8 self-attention
/// blocks (the ACG paper's choice). Other depths scale it ([`HeadConfig::default_acg_blocks`]:
/// 15, 19, 23 for the 32-layer N1.6/N1.7).
pub const DEFAULT_ACG_BLOCKS: [usize; 3] = [7, 9, 11];

/// Every action-head tensor of an Isaac-GR00T checkpoint starts with this; the rest is the backbone.
pub const TENSOR_PREFIX: &str = "action_head.";
/// The same in LeRobot's saved policies (the policy keeps the GR00T model in `_groot_model`).
pub const LEROBOT_TENSOR_PREFIX: &str = "_groot_model.action_head.";

/// The sampler's view of a GR00T head.
pub fn model_info(c: &HeadConfig, num_embodiments: usize, recommended: Option<&Recommendation>) -> ModelInfo {
    ModelInfo {
        variant: c.variant_name().to_string(),
        horizon: c.action_horizon,
        action_dim: c.action_dim,
        default_steps: c.num_inference_timesteps,
        num_blocks: c.dit.num_layers,
        self_attention_blocks: (0..c.dit.num_layers).filter(|&i| !c.is_cross_block(i)).collect(),
        default_acg_blocks: recommended.map(|r| r.blocks.clone()).unwrap_or_else(|| c.default_acg_blocks()),
        recommended_scale: recommended.map(|r| r.scale),
        block_tokens: c.seq_len(),
        block_width: c.d(),
        num_embodiments,
        time: TimeDirection::NoiseToData,
    }
}

/// Checks an observation's GR00T inputs against the head.
///
/// Masks: the AlternateVLDiT heads (N1.6, N1.7) require `vl_attention_mask` and `image_mask` (and,
/// with `vl_embeds_uncond`, their `_uncond` twins), and refuse masks that leave an item without a
/// key in some cross blocks (torch 2.10 gives those rows a zero attention output, older torch NaN;
/// a real observation always has image and text tokens). N1 and N1.5 attend to every VL token,
/// padding included, as their upstream `get_action` does, so they refuse a mask that marks padding
/// (and any image mask) instead of dropping it silently.
pub fn check_observation(cfg: &HeadConfig, info: &ModelInfo, obs: &Observation) -> Result<()> {
    let e = info.num_embodiments;
    let err = |m: String| Error::Observation(m);
    let variant = cfg.variant_name();
    if obs.prefix.is_some() || obs.vl_tokens == 0 {
        return Err(err(format!(
            "the observation holds a VLM prefix K/V cache (prefix_keys: SmolVLA / π0 / π0.5 input), but {variant} checkpoints take vl_embeds [B, S, {}], state and embodiment_id",
            cfg.vl_width()
        )));
    }
    if obs.vl_width != cfg.vl_width() {
        let what = match cfg.use_vlln {
            false => "the width of its cross-attention K/V inputs",
            true => "backbone_embedding_dim: the raw backbone features, before vlln",
        };
        return Err(err(format!(
            "vl_embeds width is {}, the {variant} head expects {} ({what})",
            obs.vl_width,
            cfg.vl_width()
        )));
    }
    if cfg.state_history_length > 1 && obs.state_dim != cfg.state_width() {
        return Err(err(format!(
            "state has {} dims, but the {variant} head stacks {} control steps of max_state_dim {}: give the \
             flattened [state_history_length × max_state_dim] = {} values (each step zero-padded to {})",
            obs.state_dim,
            cfg.state_history_length,
            cfg.max_state_dim,
            cfg.state_width(),
            cfg.max_state_dim
        )));
    }
    if obs.state_dim > cfg.state_width() {
        return Err(err(format!(
            "state has {} dims, wider than the model's max_state_dim {}",
            obs.state_dim,
            cfg.state_width()
        )));
    }
    for (b, &id) in obs.embodiment_id.iter().enumerate() {
        if id < 0 || id as usize >= e {
            return Err(err(format!(
                "embodiment_id[{b}] = {id} is out of range: the model has {e} embodiments (0..{})",
                e - 1
            )));
        }
    }
    if !cfg.uses_masks() {
        // A mask this head cannot apply is refused rather than dropped: the actions would silently
        // depend on padding tokens the caller meant to hide (upstream ignores the mask; an all-ones
        // mask, which changes nothing, is accepted).
        for (name, m, tokens) in [
            ("vl_attention_mask", &obs.vl_attention_mask, obs.vl_tokens),
            (
                "vl_attention_mask_uncond",
                &obs.vl_attention_mask_uncond,
                obs.vl_uncond.as_ref().map_or(1, |u| u.1),
            ),
        ] {
            if let Some(i) = m.as_ref().and_then(|m| m.iter().position(|&real| !real)) {
                return Err(err(format!(
                    "{name} marks token {} of item {} as padding, but {variant} heads attend to every VL \
                     token (as the upstream get_action does): drop the padding tokens or pass no mask",
                    i % tokens,
                    i / tokens,
                )));
            }
        }
        for (name, m) in [("image_mask", &obs.image_mask), ("image_mask_uncond", &obs.image_mask_uncond)] {
            if m.is_some() {
                return Err(err(format!(
                    "{name} is read by the GR00T-N1.6/N1.7 AlternateVLDiT heads only; this is a {variant} head: \
                     pass no {name}"
                )));
            }
        }
        return Ok(());
    }
    let mut sets = vec![("", obs.vl_tokens, &obs.vl_attention_mask, &obs.image_mask)];
    if let Some((_, su)) = &obs.vl_uncond {
        sets.push(("_uncond", *su, &obs.vl_attention_mask_uncond, &obs.image_mask_uncond));
    }
    for (suffix, tokens, att, img) in sets {
        let (att, img) = match (att, img) {
            (Some(a), Some(i)) => (a, i),
            (a, _) => {
                let missing = if a.is_none() { "vl_attention_mask" } else { "image_mask" };
                let of = if suffix.is_empty() { "vl_embeds" } else { "vl_embeds_uncond" };
                return Err(err(format!(
                    "the {variant} head needs `{missing}{suffix}` [B, S{}] (bool, u8 or i64; 1 = {}) for {of}: its \
                     cross-attention blocks alternate between the image tokens (`image_mask & vl_attention_mask`) \
                     and the other tokens (`!image_mask & vl_attention_mask`)",
                    if suffix.is_empty() { "" } else { "'" },
                    if missing == "image_mask" { "an image token" } else { "a real token, 0 = padding" },
                )));
            }
        };
        for b in 0..obs.batch {
            let row = b * tokens..(b + 1) * tokens;
            let (a, i) = (&att[row.clone()], &img[row]);
            let image = a.iter().zip(i).filter(|(a, i)| **a && **i).count();
            let other = a.iter().zip(i).filter(|(a, i)| **a && !**i).count();
            for (kind, n, what) in
                [(BlockKind::CrossImage, image, "image"), (BlockKind::CrossNonImage, other, "non-image")]
            {
                let blocks = cfg.blocks_of(kind);
                if n == 0 && !blocks.is_empty() {
                    return Err(err(format!(
                        "item {b} of vl_embeds{suffix} has no {what} token that vl_attention_mask{suffix} keeps \
                         (image_mask{suffix} & vl_attention_mask{suffix}): the {variant} head's {what} \
                         cross-attention blocks {blocks:?} would attend to no key"
                    )));
                }
            }
        }
    }
    Ok(())
}

/// A GR00T head on a backend.
pub struct Gr00tModel {
    spec: ModelSpec,
    model: forward::Model,
}

impl Gr00tModel {
    pub fn new<B: Backend>(be: &mut B, weights: ModelWeights) -> Result<Self> {
        let spec = weights.spec();
        let model = forward::Model::new(be, weights)?;
        Ok(Gr00tModel { spec, model })
    }

    pub fn config(&self) -> &HeadConfig {
        &self.model.config
    }
}

impl<B: Backend> ActionModel<B> for Gr00tModel {
    fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    fn workspace_bytes(&self, obs: &Observation, batch: usize, steps: usize, plan: &EvalPlan) -> u64 {
        self.model.workspace_bytes(obs, batch, steps, plan)
    }

    fn begin_chunk(
        &mut self,
        be: &mut B,
        obs: &Observation,
        batch: usize,
        steps: usize,
        plan: &EvalPlan,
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
        x: Tensor,
        streams: &[Stream],
        plan: &EvalPlan,
        out: Tensor,
        slot: usize,
    ) -> Result<()> {
        self.model.velocity(be, step, x, streams, plan, out, slot)
    }
}
