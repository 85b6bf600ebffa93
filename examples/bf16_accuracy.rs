//! What bf16 costs in accuracy at full size: the CPU backend in bf16 against the same backend in
//! f32, on random GR00T-N1-2B-shaped weights (`acg::synthetic`), for vanilla and ACG chunks.
//!
//! ```text
//! cargo run --release --example bf16_accuracy [cases]
//! ```
//!
//! Prints the relative L2 error of the actions per case (observation and noise seeds vary) and the
//! worst one. Needs about 9 GB of memory (both policies, and the f32 weights while packing).

use acg::cpu::{CpuBackend, CpuOptions, CpuPrecision};
use acg::synthetic::{random_observation, random_weights};
use acg::{Guidance, HeadConfig, Noise, Policy, SampleOptions};

fn main() {
    let cases: u64 = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(3);
    let cfg = HeadConfig::n1_2b();
    let e = 32;
    // The same seed twice gives the same weights, without holding a clone.
    let mut f32p = Policy::new(CpuBackend::new(), random_weights(&cfg, e, 7)).unwrap();
    let opts = CpuOptions { precision: CpuPrecision::Bf16, kernel: None };
    let mut bf = Policy::new(CpuBackend::with_options(&opts).unwrap(), random_weights(&cfg, e, 7)).unwrap();
    use acg::backend::Backend;
    println!(
        "N1-2B size, random weights; {} vs {}",
        bf.backend().device_name(),
        f32p.backend().device_name()
    );
    let rel = |a: &[f32], b: &[f32]| {
        let num: f64 = a.iter().zip(b).map(|(&x, &y)| (x as f64 - y as f64).powi(2)).sum();
        let den: f64 = b.iter().map(|&y| (y as f64).powi(2)).sum();
        (num / den).sqrt()
    };
    let mut worst: f64 = 0.0;
    for c in 0..cases {
        let obs = random_observation(&cfg, e, 1, 100, 100 + c);
        for g in [Guidance::vanilla(), Guidance::acg(3.0, vec![7, 9, 11])] {
            let o = SampleOptions { steps: Some(16), guidance: g.clone(), ..Default::default() };
            let want = f32p.sample(&obs, &Noise::Seed(c), &o).unwrap();
            let got = bf.sample(&obs, &Noise::Seed(c), &o).unwrap();
            let err = rel(&got.data, &want.data);
            worst = worst.max(err);
            println!("case {c} {:<8} rel L2 bf16 vs f32: {err:.2e}", g.kind.name());
        }
    }
    println!("worst: {worst:.2e}");
}
