//! The one observation encoding of the press task, for demonstrations and closed loop alike.
//!
//! - state `[x, y, vx/2, vy/2]` of the end-effector (`STATE_DIM` = 4);
//! - VL tokens: one per button, features `[bx, by, chosen, 1]`, mapped to the model's VL width by a
//!   fixed seeded random projection (standing in for the backbone's embedding of image + instruction);
//! - the unconditional version (for CFG) has every `chosen` flag at 0: the scene without the
//!   instruction.

use super::press::Env;
use crate::observation::Observation;
use crate::sampler::gaussian_noise;

pub const STATE_DIM: usize = 4;
/// Features per button token.
pub const TOKEN_FEATURES: usize = 4;
/// Seed of the fixed projection of token features to the VL width.
pub const PROJECTION_SEED: u64 = 0xAC6_0001;

/// `[width, TOKEN_FEATURES]`, entries N(0, 1).
pub(crate) fn projection(width: usize) -> Vec<f32> {
    gaussian_noise(PROJECTION_SEED, width * TOKEN_FEATURES)
}

fn tokens(env: &Env, width: usize, proj: &[f32], with_instruction: bool) -> Vec<f32> {
    let mut out = Vec::with_capacity(env.buttons.len() * width);
    for (b, c) in env.buttons.iter().enumerate() {
        let chosen = if with_instruction && b == env.target { 1.0 } else { 0.0 };
        let f = [c[0] as f32, c[1] as f32, chosen, 1.0];
        for r in 0..width {
            let row = &proj[r * TOKEN_FEATURES..][..TOKEN_FEATURES];
            out.push(row.iter().zip(&f).map(|(w, x)| w * x).sum());
        }
    }
    out
}

/// The observation of `env`'s current state for a model of VL width `width` (embodiment 0), with
/// its unconditional tokens attached.
pub fn encode_observation(env: &Env, width: usize) -> Observation<'static> {
    let proj = projection(width);
    let s = env.buttons.len();
    let vl = tokens(env, width, &proj, true);
    let un = tokens(env, width, &proj, false);
    let state =
        vec![env.pos[0] as f32, env.pos[1] as f32, (env.vel[0] / 2.0) as f32, (env.vel[1] / 2.0) as f32];
    Observation::new(vl, [1, s, width], state, STATE_DIM, vec![0])
        .and_then(|o| o.with_uncond(un, s))
        .expect("shapes built to agree")
}
