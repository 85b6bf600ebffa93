//! The GR00T family's flow-matching action head (GR00T-N1 today; N1.5, N1.6 and N1.7 are variants
//! of the same forward pass, distinguished by [`HeadConfig`]).
//!
//! - [`config`]: `config.json`'s `action_head_cfg` → [`HeadConfig`].
//! - [`weights`]: the tensors a config implies, and their validation against a checkpoint.
//! - [`forward`]: the network written once against [`Backend`], with the per-chunk precompute and
//!   the shared-prefix fork of the guidance streams.

pub mod config;
pub(crate) mod forward;
pub mod weights;

pub use config::{DitConfig, HeadConfig, VlPreprocess};
pub use weights::expected_tensors;

use crate::backend::{Backend, Tensor};
use crate::error::{Error, Result};
use crate::models::{
    ActionModel, EvalPlan, ModelInfo, ModelSpec, ModelWeights, Recommendation, Stream, TimeDirection,
};
use crate::observation::Observation;

/// ACG's default perturbed blocks for a GR00T head: the 4th–6th self-attention blocks of GR00T-N1's 16
/// (the ACG paper's choice).
pub const DEFAULT_ACG_BLOCKS: [usize; 3] = [7, 9, 11];

/// Every action-head tensor of a GR00T checkpoint starts with this; the rest is the backbone.
pub const TENSOR_PREFIX: &str = "action_head.";

/// The sampler's view of a GR00T head.
pub fn model_info(c: &HeadConfig, num_embodiments: usize, recommended: Option<&Recommendation>) -> ModelInfo {
    ModelInfo {
        variant: c.variant_name().to_string(),
        horizon: c.action_horizon,
        action_dim: c.action_dim,
        default_steps: c.num_inference_timesteps,
        num_blocks: c.dit.num_layers,
        self_attention_blocks: (0..c.dit.num_layers).filter(|&i| !c.is_cross_block(i)).collect(),
        default_acg_blocks: recommended
            .map(|r| r.blocks.clone())
            .unwrap_or_else(|| DEFAULT_ACG_BLOCKS.to_vec()),
        recommended_scale: recommended.map(|r| r.scale),
        block_tokens: c.seq_len(),
        block_width: c.d(),
        num_embodiments,
        time: TimeDirection::NoiseToData,
    }
}

/// Checks an observation's GR00T inputs against the head.
pub fn check_observation(cfg: &HeadConfig, info: &ModelInfo, obs: &Observation) -> Result<()> {
    let e = info.num_embodiments;
    let err = |m: String| Error::Observation(m);
    if obs.vl_width != cfg.dit.cross_attention_dim {
        return Err(err(format!(
            "vl_embeds width is {}, the model's cross-attention expects {}",
            obs.vl_width, cfg.dit.cross_attention_dim
        )));
    }
    if obs.state_dim > cfg.max_state_dim {
        return Err(err(format!(
            "state has {} dims, wider than the model's max_state_dim {}",
            obs.state_dim, cfg.max_state_dim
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
