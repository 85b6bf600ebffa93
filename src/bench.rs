//! Chunk-latency measurement shared by `acg bench` and `acg demo`: warm-up, then timed whole chunks.

use std::time::Instant;

use crate::device::AnyPolicy;
use crate::error::Result;
use crate::observation::Observation;
use crate::sampler::{Noise, SampleOptions};

/// Latency statistics of one configuration, in milliseconds per chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct Timing {
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub reps: usize,
}

/// Nearest-rank percentile of sorted samples.
pub(crate) fn percentile(sorted: &[f64], p: f64) -> f64 {
    assert!(!sorted.is_empty());
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// Times `reps` chunks after `warmup` untimed ones (the first call builds tables and buffers).
pub fn time_chunks(
    policy: &mut AnyPolicy,
    obs: &Observation,
    opts: &SampleOptions,
    warmup: usize,
    reps: usize,
) -> Result<Timing> {
    for i in 0..warmup {
        policy.sample(obs, &Noise::Seed(i as u64), opts)?;
    }
    let mut ms = Vec::with_capacity(reps);
    for i in 0..reps {
        let t = Instant::now();
        policy.sample(obs, &Noise::Seed(1000 + i as u64), opts)?;
        ms.push(t.elapsed().as_secs_f64() * 1e3);
    }
    ms.sort_by(|a, b| a.total_cmp(b));
    Ok(Timing { p50_ms: percentile(&ms, 50.0), p95_ms: percentile(&ms, 95.0), reps })
}

#[cfg(test)]
mod tests {
    use super::percentile;

    #[test]
    fn nearest_rank() {
        let s = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0];
        assert_eq!(percentile(&s, 50.0), 5.0);
        assert_eq!(percentile(&s, 95.0), 10.0);
        assert_eq!(percentile(&[7.0], 95.0), 7.0);
    }
}
