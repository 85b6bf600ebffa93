//! Benchmark of `acg::cpu::gemm::matmul_xwt` against the `gemm` crate on the
//! engine's linear-layer shapes: `y[m, n] = x[m, k] · W[n, k]ᵀ`.
//!
//! ```text
//! cargo run --release --example gemm_probe [reps] [--cold] [--m 17,34] [--shapes 1536x1536,...]
//! ```
//!
//! `--m` lists the row counts (default 17, 34: GR00T-N1's one and two streams; GR00T-N1.5/N1.6/N1.7
//! run 49/51/41 rows per stream).
//!
//! Each configuration is timed `reps` times (default 30), one call per
//! sample, the two implementations interleaved call by call so that
//! background load hits both alike; the median is reported (the machine is
//! shared), with the best sample alongside.
//!
//! By default the same `W` is reused, so after the first call it sits in the
//! last-level cache (9–38 MB).  `--cold` cycles through enough copies of `W`
//! (≥ 640 MB in all, each implementation on a different copy) that every
//! call streams its weights from DRAM, as the engine's multi-GB weight set
//! does.

use std::time::Instant;

use acg::cpu::gemm::matmul_xwt;

/// The `gemm` crate on the same transposed-RHS layout as the engine:
/// rhs(p, j) = w[j*k + p], i.e. column stride k, row stride 1.
fn gemm_crate(x: &[f32], m: usize, k: usize, w: &[f32], n: usize, y: &mut [f32]) {
    assert!(x.len() >= m * k && w.len() >= n * k && y.len() >= m * n);
    // SAFETY: the assert bounds every strided access inside the slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            y.as_mut_ptr(),
            1,
            n as isize,
            false,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::Rayon(2),
        );
    }
}

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let cold = args.iter().any(|a| a == "--cold");
    let reps: usize = args
        .iter()
        .enumerate()
        .filter(|(i, a)| !a.starts_with("--") && (*i == 0 || !args[i - 1].starts_with("--")))
        .find_map(|(_, a)| a.parse().ok())
        .unwrap_or(30);
    let ms: Vec<usize> = match args.iter().position(|a| a == "--m") {
        Some(i) => args[i + 1].split(',').map(|m| m.parse().expect("--m takes row counts")).collect(),
        None => vec![17, 34],
    };
    // `--shapes KxN,...` (default: GR00T-N1's DiT linears). The VLA experts' (SmolVLA: 720 wide,
    // MLP 2048; π0/π0.5's gemma_300m: 1024 wide, MLP 4096, 8 × 256 query heads):
    // 720x960,720x320,960x720,720x2048,2048x720,1024x2048,1024x256,2048x1024,1024x4096,4096x1024.
    let shapes: Vec<(usize, usize)> = match args.iter().position(|a| a == "--shapes") {
        Some(i) => args[i + 1]
            .split(',')
            .map(|kn| {
                let (k, n) = kn.split_once('x').expect("--shapes KxN,...");
                (k.parse().expect("K"), n.parse().expect("N"))
            })
            .collect(),
        None => vec![(1536, 1536), (1536, 3072), (1536, 6144), (6144, 1536)],
    };
    println!(
        "threads: {}, {reps} samples per cell, median (best); weights {}",
        rayon::current_num_threads(),
        if cold { "cold (streamed from DRAM)" } else { "reused (cache-warm)" }
    );
    println!(
        "{:>3} {:>5} {:>5} | {:>15} {:>7} | {:>15} {:>7} | {:>7}",
        "m", "k", "n", "gemm ms", "GFLOP/s", "matmul_xwt ms", "GFLOP/s", "speedup"
    );
    for &(k, n) in &shapes {
        let copies = if cold { (640usize << 20).div_ceil(n * k * 4).max(2) } else { 1 };
        let ws: Vec<Vec<f32>> = (0..copies)
            .map(|c| (0..n * k).map(|i| (((i + c) % 97) as f32 - 48.0) * 0.001).collect())
            .collect();
        let mut per_m = Vec::new();
        for &m in &ms {
            let x: Vec<f32> = (0..m * k).map(|i| ((i % 13) as f32 - 6.0) * 0.01).collect();
            let mut y_ref = vec![0f32; m * n];
            let mut y = vec![0f32; m * n];
            // Warm-up (page faults, pool start-up) and a correctness check.
            gemm_crate(&x, m, k, &ws[0], n, &mut y_ref);
            matmul_xwt(&x, m, k, &ws[0], n, &mut y, n, false);
            let max_err = y.iter().zip(&y_ref).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            let max_ref = y_ref.iter().map(|a| a.abs()).fold(0f32, f32::max);
            assert!(max_err <= 1e-4 * max_ref.max(1.0), "mismatch: {max_err} (max |y| {max_ref})");

            let (mut t_gemm, mut t_xwt) = (Vec::new(), Vec::new());
            for r in 0..reps {
                let t = Instant::now();
                gemm_crate(&x, m, k, &ws[(2 * r) % copies], n, &mut y_ref);
                t_gemm.push(t.elapsed().as_secs_f64());
                let t = Instant::now();
                matmul_xwt(&x, m, k, &ws[(2 * r + 1) % copies], n, &mut y, n, false);
                t_xwt.push(t.elapsed().as_secs_f64());
            }
            let (tg, tx) = (sorted(t_gemm), sorted(t_xwt));
            let (mg, mx) = (tg[reps / 2], tx[reps / 2]);
            let gf = |t: f64| 2.0 * (m * n * k) as f64 / t / 1e9;
            println!(
                "{m:>3} {k:>5} {n:>5} | {:>6.3} ({:>6.3}) {:>7.1} | {:>6.3} ({:>6.3}) {:>7.1} | {:>6.2}x",
                mg * 1e3,
                tg[0] * 1e3,
                gf(mg),
                mx * 1e3,
                tx[0] * 1e3,
                gf(mx),
                mg / mx
            );
            per_m.push((mg, mx));
        }
        if per_m.len() == 2 {
            println!(
                "                m={} / m={} time:  gemm {:.2}x           matmul_xwt {:.2}x",
                ms[1],
                ms[0],
                per_m[1].0 / per_m[0].0,
                per_m[1].1 / per_m[0].1
            );
        }
    }
}
