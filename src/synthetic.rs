//! Random weights and observations of a given head shape, built in memory (no file), for benchmarks
//! and tests that need a model of a size no fixture ships (`acg bench --synthetic n1-2b`).

use std::collections::HashMap;

use rayon::prelude::*;

use crate::models::gr00t::{expected_tensors, HeadConfig};
use crate::models::{ModelConfig, ModelWeights};
use crate::observation::Observation;
use crate::sampler::gaussian_noise;
use crate::weights::HostTensor;

/// SplitMix64: a fast, well-mixed generator; these weights only need to be O(1)-scaled and varied.
fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Uniform values with standard deviation `std`, from a per-tensor seed.
fn uniform(seed: u64, n: usize, std: f32) -> Vec<f32> {
    // Uniform(-a, a) has std a/sqrt(3).
    let a = std * 3f32.sqrt();
    const CHUNK: usize = 1 << 16;
    let mut v = vec![0f32; n];
    v.par_chunks_mut(CHUNK).enumerate().for_each(|(c, out)| {
        let mut s = seed ^ (c as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
        for x in out.iter_mut() {
            let u = (splitmix(&mut s) >> 40) as f32 / (1u64 << 24) as f32;
            *x = (2.0 * u - 1.0) * a;
        }
    });
    v
}

/// Random weights for `cfg` with `e` embodiments: each weight ~ 1/sqrt(fan_in), biases and AdaLN
/// projections small, so activations stay O(1) through the blocks.
pub fn random_weights(cfg: &HeadConfig, e: usize, seed: u64) -> ModelWeights {
    let mut tensors = HashMap::new();
    for (i, (name, shape)) in expected_tensors(cfg, e).into_iter().enumerate() {
        let n: usize = shape.iter().product();
        let fan_in = match shape.len() {
            3 => shape[1],
            2 if name.ends_with(".weight") && !name.starts_with("position") => shape[1],
            _ => 1,
        };
        let mut std = if name.ends_with(".bias") || name.ends_with(".b") {
            0.05
        } else if name.starts_with("position") {
            0.5
        } else {
            1.0 / (fan_in as f32).sqrt()
        };
        if name.contains("norm1.linear")
            || name.contains("proj_out_1")
            || name.contains("to_out")
            || name.contains("ff.net.2")
        {
            std *= 0.5;
        }
        let data = uniform(seed.wrapping_add(i as u64 * 0x1000_0001), n, std);
        tensors.insert(name, HostTensor::f32(shape, data));
    }
    ModelWeights { config: ModelConfig::Gr00t(cfg.clone()), num_embodiments: e, tensors, recommended: None }
}

/// A random observation batch for `cfg` (standard normal VL tokens and state, embodiments 0, 1, …).
pub fn random_observation(
    cfg: &HeadConfig,
    e: usize,
    batch: usize,
    vl_tokens: usize,
    seed: u64,
) -> Observation {
    let w = cfg.dit.cross_attention_dim;
    let vl = gaussian_noise(seed, batch * vl_tokens * w);
    let state = gaussian_noise(seed ^ 0x5555, batch * cfg.max_state_dim);
    let ids = (0..batch).map(|b| (b % e) as i64).collect();
    Observation::new(vl, [batch, vl_tokens, w], state, cfg.max_state_dim, ids).expect("shapes built to agree")
}
