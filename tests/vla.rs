//! The SmolVLA, π0 and π0.5 action experts on the CPU against LeRobot's own modules (golden
//! fixtures from `tools/make_vla_fixtures.py`), and what the families share with the sampler.

mod common;

use std::collections::HashMap;

use acg::{GuidanceKind, Noise, Policy};
use common::{rel_l2, vla_cases, vla_dir};

/// f32 on both sides (bf16 checkpoints: the same bf16 values upcast); only summation order and
/// libm rounding differ.
const TOL: f64 = 1e-4;

const FAMILIES: [&str; 3] = ["smolvla", "pi0", "pi05"];

#[test]
fn every_vla_golden_case_matches_lerobot() {
    for family in FAMILIES {
        let mut policies: HashMap<String, Policy> = HashMap::new();
        let all = vla_cases(family);
        assert!(all.len() >= 11, "{family}: fixture cases missing");
        let mut worst = 0f64;
        for case in &all {
            let p = policies
                .entry(case.model.clone())
                .or_insert_with(|| Policy::load(&vla_dir(family).join(&case.model)).expect("fixture loads"));
            let got = p.sample(&case.obs, &Noise::Given(case.noise.clone()), &case.options()).unwrap();
            let err = rel_l2(&got.data, &case.expected);
            worst = worst.max(err);
            println!("{family:<8} {:<28} {:<10} rel L2 {err:.2e}", case.name, case.guidance.kind);
            assert!(err <= TOL, "{family} {}: relative L2 {err:.3e} > {TOL:e}", case.name);
        }
        println!("{family}: worst rel L2 {worst:.2e} over {} cases", all.len());
    }
}
