//! LeRobot's π0 and π0.5 action experts (openpi's PaliGemma-with-expert): a Gemma-shaped expert
//! (gemma_300m: RMSNorm `(1 + w)`, GeGLU, multi-query attention with one KV head of 256 dims)
//! whose layers all attend jointly over [prefix; suffix]. π0's suffix is the state row and the
//! action rows (time MLP on the action tokens, block-causal mask); π0.5 has only the action rows,
//! conditions every norm on the time through adaRMS and gates the residual branches. The forward
//! pass is the shared prefix-KV expert ([`crate::models::expert`]); this folder holds the config
//! (with the Gemma variant table) and the tensor names.

pub mod config;

pub use config::{GemmaVariant, Pi0Config};

use crate::models::expert::{ExpertKind, Naming};

const EXPERT: &str = "model.paligemma_with_expert.gemma_expert.model.";
const SKIPPED: &[&str] = &["model.paligemma_with_expert.gemma_expert.model.embed_tokens."];

/// π0: `model.action_in_proj`, `model.action_time_mlp_{in,out}` (or openpi's `model.time_mlp_*`),
/// `model.state_proj`, `model.action_out_proj`, and the expert under
/// `model.paligemma_with_expert.gemma_expert.model.`. The PaliGemma VLM
/// (`model.paligemma_with_expert.paligemma.*`) and the expert's unused `lm_head` are skipped.
pub const NAMING_PI0: Naming = Naming {
    expert: EXPERT,
    alternates: &[
        ("action_time_mlp_in.weight", "model.time_mlp_in.weight"),
        ("action_time_mlp_in.bias", "model.time_mlp_in.bias"),
        ("action_time_mlp_out.weight", "model.time_mlp_out.weight"),
        ("action_time_mlp_out.bias", "model.time_mlp_out.bias"),
    ],
    wanted: &["model.action_", "model.time_mlp_", "model.state_proj.", EXPERT],
    skipped: SKIPPED,
};

/// π0.5: as π0 without `state_proj` (flagged if present: a π0 checkpoint labelled π0.5), with
/// `model.time_mlp_{in,out}` (or `model.action_time_mlp_*`) and adaRMS `dense` norms.
pub const NAMING_PI05: Naming = Naming {
    expert: EXPERT,
    alternates: &[
        ("time_mlp_in.weight", "model.action_time_mlp_in.weight"),
        ("time_mlp_in.bias", "model.action_time_mlp_in.bias"),
        ("time_mlp_out.weight", "model.action_time_mlp_out.weight"),
        ("time_mlp_out.bias", "model.action_time_mlp_out.bias"),
    ],
    wanted: &["model.action_", "model.time_mlp_", "model.state_proj.", EXPERT],
    skipped: SKIPPED,
};

pub fn naming(kind: ExpertKind) -> &'static Naming {
    match kind {
        ExpertKind::Pi05 => &NAMING_PI05,
        _ => &NAMING_PI0,
    }
}
