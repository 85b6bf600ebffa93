//! scipy's `gaussian_filter1d` as a matrix along one axis: the smoothing baselines filter the
//! velocity along time and block inputs along tokens with it.

/// scipy's `gaussian_filter1d` radius for σ (truncate = 4): `int(4σ + 0.5)`.
pub fn filter_radius(sigma: f32) -> u64 {
    (4.0 * sigma as f64 + 0.5).floor().min(u64::MAX as f64) as u64
}

/// The `n × n` matrix of scipy's `gaussian_filter1d(x, sigma, mode="reflect", truncate=4.0)` along
/// an axis of length n (σ = 0 is the identity). Radii beyond n reflect repeatedly, as scipy does.
pub fn gaussian_filter_matrix(n: usize, sigma: f32) -> Vec<f32> {
    let mut m = vec![0f32; n * n];
    if sigma == 0.0 {
        (0..n).for_each(|i| m[i * n + i] = 1.0);
        return m;
    }
    let sd = sigma as f64;
    let radius = (4.0 * sd + 0.5) as i64;
    let w: Vec<f64> = (-radius..=radius).map(|x| (-0.5 / (sd * sd) * (x * x) as f64).exp()).collect();
    let total: f64 = w.iter().sum();
    // scipy's "reflect": (d c b a | a b c d | d c b a), repeated for kernels longer than the axis.
    let reflect = |i: i64| -> usize {
        let p = 2 * n as i64;
        let k = i.rem_euclid(p);
        (if k >= n as i64 { p - 1 - k } else { k }) as usize
    };
    for i in 0..n as i64 {
        for (t, wt) in w.iter().enumerate() {
            let j = reflect(i + t as i64 - radius);
            m[i as usize * n + j] += (wt / total) as f32;
        }
    }
    m
}
