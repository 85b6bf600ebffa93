//! Bounds shared by the model configs and the sampler (a leaf module, so that both can name them
//! without importing each other).

/// Most Euler steps a chunk takes: the sampler's limit and every config's bound on its default
/// step count (`num_inference_timesteps`, `num_steps`).
pub const MAX_STEPS: usize = 10_000;
