//! The one observation encoding of the press task, for demonstrations and closed loop alike.
//!
//! - state `[x, y, vx/2, vy/2]` of the end-effector (`STATE_DIM` = 4);
//! - VL tokens: one per button, features `[bx, by, chosen, 1]`, mapped to the model's VL width by a
//!   fixed seeded random projection (standing in for the backbone's embedding of image + instruction);
//! - the unconditional version (for CFG) has every `chosen` flag at 0: the scene without the
//!   instruction.
//!
//! For the prefix-KV experts (SmolVLA, π0, π0.5), a toy, fixed "VLM" stands in for the prefix pass
//! ([`encode_prefix_observation`]): the prefix is one token per button, features
//! `[bx, by, chosen, 1, 0, 0, 0, 0, 0]`, then one state token `[0, 0, 0, 0, x, y, vx/2, vy/2, 1]`
//! (SmolVLA and π0.5 put the state in the prefix; for π0, whose expert reads `state` itself, the
//! state token stays and `state` is given as well). Layer l's keys and values are fixed seeded random
//! projections of those features, `K_l = W_k,l · f`, `V_l = W_v,l · f` (`W` entries N(0, 1),
//! [`prefix_projections`]), and the keys are RoPE-rotated at the prefix positions 0..P (every token
//! valid), with the family's rotate-half formula ([`crate::models::expert::rope_row`]), as the OBS
//! contract wants. `tools/train_demo_smolvla.py` computes the same prefix from the features and the
//! projections `make_demos --prefix` writes, and checks it against this function's output.

use super::press::Env;
use crate::models::expert::{rope_row, ExpertArch, RopeStyle};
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
    Observation::new(vl, [1, s, width], state_of(env).to_vec(), STATE_DIM, vec![0])
        .and_then(|o| o.with_uncond(un, s))
        .expect("shapes built to agree")
}

/// Features per token of the toy VLM prefix.
pub const PREFIX_FEATURES: usize = 9;
/// Seed of the toy VLM's projections (layer l: keys `PREFIX_SEED + 2l`, values `PREFIX_SEED + 2l + 1`).
pub const PREFIX_SEED: u64 = 0xAC6_0002;

/// How a model family observes the task.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// GR00T: VL tokens of width `width`, the state, embodiment 0 ([`encode_observation`]).
    VlTokens { width: usize },
    /// The prefix-KV experts: the toy VLM's per-layer K/V ([`encode_prefix_observation`]).
    Prefix(PrefixEncoding),
}

/// The prefix shape an expert consumes, and how its keys are rotated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PrefixEncoding {
    pub layers: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub rope: RopeStyle,
    /// Whether the expert reads `state` itself (π0) besides the prefix's state token.
    pub state: bool,
}

impl PrefixEncoding {
    /// The prefix an expert of architecture `a` reads.
    pub fn for_expert(a: &ExpertArch) -> Self {
        PrefixEncoding {
            layers: a.layers,
            kv_heads: a.kv_heads,
            head_dim: a.head_dim,
            rope: a.rope,
            state: a.state_row(),
        }
    }
    pub fn kv_width(&self) -> usize {
        self.kv_heads * self.head_dim
    }
}

impl Encoding {
    /// The observation of `env`'s current state, with CFG's unconditional part attached.
    pub fn encode(&self, env: &Env) -> Observation<'static> {
        match self {
            Encoding::VlTokens { width } => encode_observation(env, *width),
            Encoding::Prefix(p) => encode_prefix_observation(env, p),
        }
    }
}

/// The state `[x, y, vx/2, vy/2]` of [`encode_observation`].
fn state_of(env: &Env) -> [f32; STATE_DIM] {
    [env.pos[0] as f32, env.pos[1] as f32, (env.vel[0] / 2.0) as f32, (env.vel[1] / 2.0) as f32]
}

/// The toy prefix's token features `[P, PREFIX_FEATURES]`, P = buttons + 1: the buttons, then the
/// state. Without the instruction every `chosen` flag is 0.
pub fn prefix_features(env: &Env, with_instruction: bool) -> Vec<f32> {
    let mut out = Vec::with_capacity((env.buttons.len() + 1) * PREFIX_FEATURES);
    for (b, c) in env.buttons.iter().enumerate() {
        let chosen = if with_instruction && b == env.target { 1.0 } else { 0.0 };
        out.extend_from_slice(&[c[0] as f32, c[1] as f32, chosen, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    }
    let s = state_of(env);
    out.extend_from_slice(&[0.0, 0.0, 0.0, 0.0, s[0], s[1], s[2], s[3], 1.0]);
    out
}

/// The toy VLM's key and value projections, each `[layers, kv_width, PREFIX_FEATURES]`, entries
/// N(0, 1).
pub fn prefix_projections(layers: usize, kv_width: usize) -> (Vec<f32>, Vec<f32>) {
    let n = kv_width * PREFIX_FEATURES;
    let (mut k, mut v) = (Vec::with_capacity(layers * n), Vec::with_capacity(layers * n));
    for l in 0..layers as u64 {
        k.extend(gaussian_noise(PREFIX_SEED + 2 * l, n));
        v.extend(gaussian_noise(PREFIX_SEED + 2 * l + 1, n));
    }
    (k, v)
}

/// The toy prefix K/V `[L, 1, P, G, d]` of `features` `[P, PREFIX_FEATURES]`: per layer the
/// projections, then RoPE on the keys at positions 0..P.
pub fn prefix_kv(features: &[f32], p: &PrefixEncoding, proj: &(Vec<f32>, Vec<f32>)) -> (Vec<f32>, Vec<f32>) {
    let f = PREFIX_FEATURES;
    let tokens = features.len() / f;
    let (w, d) = (p.kv_width(), p.head_dim);
    let ropes: Vec<Vec<f32>> = (0..tokens).map(|pos| rope_row(p.rope, pos, d)).collect();
    let (mut keys, mut values) =
        (Vec::with_capacity(p.layers * tokens * w), Vec::with_capacity(p.layers * tokens * w));
    for l in 0..p.layers {
        let (wk, wv) = (&proj.0[l * w * f..][..w * f], &proj.1[l * w * f..][..w * f]);
        for (t, x) in features.chunks_exact(f).enumerate() {
            let dot = |m: &[f32], r: usize| m[r * f..][..f].iter().zip(x).map(|(a, b)| a * b).sum::<f32>();
            let k: Vec<f32> = (0..w).map(|r| dot(wk, r)).collect();
            let (h, rope) = (d / 2, &ropes[t]);
            for head in k.chunks_exact(d) {
                let (x1, x2) = head.split_at(h);
                keys.extend((0..h).map(|i| x1[i] * rope[i] - x2[i] * rope[h + i]));
                keys.extend((0..h).map(|i| x2[i] * rope[i] + x1[i] * rope[h + i]));
            }
            values.extend((0..w).map(|r| dot(wv, r)));
        }
    }
    (keys, values)
}

/// The observation of `env`'s current state for a prefix-KV expert: the toy VLM's prefix (all
/// tokens valid), CFG's unconditional prefix (no `chosen` flag), and `state` where the expert reads
/// it (π0).
pub fn encode_prefix_observation(env: &Env, p: &PrefixEncoding) -> Observation<'static> {
    let proj = prefix_projections(p.layers, p.kv_width());
    let tokens = env.buttons.len() + 1;
    let shape = [p.layers, 1, tokens, p.kv_heads, p.head_dim];
    let (k, v) = prefix_kv(&prefix_features(env, true), p, &proj);
    let (ku, vu) = prefix_kv(&prefix_features(env, false), p, &proj);
    let mut o = Observation::from_prefix(k, v, shape, vec![true; tokens])
        .and_then(|o| o.with_prefix_uncond(ku, vu, shape, vec![true; tokens]))
        .expect("shapes built to agree");
    if p.state {
        o = o.with_state(state_of(env).to_vec(), STATE_DIM).expect("state shape");
    }
    o
}
