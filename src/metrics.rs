//! Coherence metrics of an action chunk (ACG paper, Sec. IV-C).
//!
//! A chunk is `T` rows of `M` action dimensions, row-major. `dt` is the control period in seconds.

use crate::error::{Error, Result};

fn check(chunk: &[f32], dims: usize, dt: f64, min_t: usize, what: &str) -> Result<usize> {
    if !(dt.is_finite() && dt > 0.0) {
        return Err(Error::InvalidArgument(format!(
            "{what}: dt must be a positive number of seconds, found {dt}"
        )));
    }
    if dims == 0 || !chunk.len().is_multiple_of(dims) {
        return Err(Error::InvalidArgument(format!(
            "{what}: chunk of {} values is not a whole number of rows of {dims} action dims",
            chunk.len()
        )));
    }
    let t = chunk.len() / dims;
    if t < min_t {
        return Err(Error::InvalidArgument(format!("{what} needs at least {min_t} time steps, found {t}")));
    }
    Ok(t)
}

/// Action total variation: `1/(M(T−1)) Σ_t Σ_j |a_{t+1,j} − a_{t,j}| / dt` (dt = 1: per control step).
pub fn atv(chunk: &[f32], dims: usize, dt: f64) -> Result<f64> {
    let t = check(chunk, dims, dt, 2, "ATV")?;
    let mut sum = 0.0f64;
    for s in 0..t - 1 {
        for j in 0..dims {
            sum += (chunk[(s + 1) * dims + j] as f64 - chunk[s * dims + j] as f64).abs();
        }
    }
    Ok(sum / ((dims * (t - 1)) as f64) / dt)
}

/// RMS jerk: `sqrt(1/(T−3) Σ_t ‖Δ³ a_t / dt³‖²)`, Δ³ the third forward difference along time.
pub fn jerk_rms(chunk: &[f32], dims: usize, dt: f64) -> Result<f64> {
    let t = check(chunk, dims, dt, 4, "JerkRMS")?;
    let dt3 = dt * dt * dt;
    let mut sum = 0.0f64;
    for s in 0..t - 3 {
        let mut norm2 = 0.0f64;
        for j in 0..dims {
            let a = |k: usize| chunk[(s + k) * dims + j] as f64;
            let d3 = (a(3) - 3.0 * a(2) + 3.0 * a(1) - a(0)) / dt3;
            norm2 += d3 * d3;
        }
        sum += norm2;
    }
    Ok((sum / (t - 3) as f64).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atv_by_hand() {
        // Two dims, three steps: |1-0|+|3-1| + |0-2|+|0-0| = 1+2+2+0 = 5 over M(T-1) = 4.
        let c = [0.0, 2.0, 1.0, 0.0, 3.0, 0.0];
        assert!((atv(&c, 2, 1.0).unwrap() - 1.25).abs() < 1e-12);
        assert!((atv(&c, 2, 0.1).unwrap() - 12.5).abs() < 1e-9);
    }

    #[test]
    fn jerk_by_hand() {
        // a_t = t³ has third difference 6 everywhere: RMS 6 at dt = 1, 6/dt³ otherwise.
        let c: Vec<f32> = (0..6).map(|t| (t * t * t) as f32).collect();
        assert!((jerk_rms(&c, 1, 1.0).unwrap() - 6.0).abs() < 1e-9);
        assert!((jerk_rms(&c, 1, 0.5).unwrap() - 48.0).abs() < 1e-9);
        // A quadratic has no jerk.
        let q: Vec<f32> = (0..8).map(|t| (t * t) as f32).collect();
        assert!(jerk_rms(&q, 1, 1.0).unwrap().abs() < 1e-12);
        // Two dims: third differences (6, 0) at each of the T-3 steps: norm 6.
        let two: Vec<f32> = (0..5).flat_map(|t| [(t * t * t) as f32, 1.0]).collect();
        assert!((jerk_rms(&two, 2, 1.0).unwrap() - 6.0).abs() < 1e-9);
        // One lone spike: Δ³ over [0,0,0,1,0,0,0] = 1,-3,3,-1 → RMS sqrt(20/4).
        let spike = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0];
        assert!((jerk_rms(&spike, 1, 1.0).unwrap() - (20.0f64 / 4.0).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn too_short_or_ragged_is_an_error() {
        assert!(jerk_rms(&[0.0; 3], 1, 1.0).unwrap_err().to_string().contains("at least 4"));
        assert!(atv(&[0.0; 1], 1, 1.0).unwrap_err().to_string().contains("at least 2"));
        assert!(atv(&[0.0; 5], 2, 1.0).unwrap_err().to_string().contains("whole number"));
        assert!(atv(&[0.0; 4], 1, 0.0).unwrap_err().to_string().contains("dt must be a positive"));
        assert!(jerk_rms(&[0.0; 4], 1, f64::NAN).unwrap_err().to_string().contains("dt must be a positive"));
    }
}
