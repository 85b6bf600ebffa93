//! The CPU path against PyTorch + diffusers (golden fixtures from `tools/make_fixtures.py`).

mod common;

use std::collections::HashMap;

use acg::backend::Backend;
use acg::checkpoint::load_checkpoint;
use acg::cpu::bf16::Kernel;
use acg::cpu::{CpuBackend, CpuOptions, CpuPrecision};
use acg::{GuidanceKind, Noise, Policy};
use common::{cases, model_dir, prior_cases, rel_l2};

/// f32 weights, f32 compute on both sides: only summation order differs.
const TOL: f64 = 1e-4;

#[test]
fn every_golden_case_matches_pytorch() {
    let mut policies: HashMap<String, Policy> = HashMap::new();
    let all = cases();
    assert!(all.len() >= 12, "fixture cases missing");
    for case in &all {
        let p = policies
            .entry(case.model.clone())
            .or_insert_with(|| Policy::load(&model_dir(&case.model)).expect("fixture loads"));
        let got = p.sample(&case.obs, &Noise::Given(case.noise.clone()), &case.options()).unwrap();
        let err = rel_l2(&got.data, &case.expected);
        println!("{:<28} {:<10} rel L2 {err:.2e}", case.name, case.guidance.kind);
        assert!(err <= TOL, "{}: relative L2 {err:.3e} > {TOL:e}", case.name);
    }
}

#[test]
fn sequential_schedule_gives_the_same_actions() {
    let mut p = Policy::load(&model_dir("f32")).unwrap();
    for case in cases().iter().filter(|c| c.model == "f32" && c.guidance.kind == GuidanceKind::Acg) {
        let mut opts = case.options();
        let fast = p.sample(&case.obs, &Noise::Given(case.noise.clone()), &opts).unwrap();
        opts.guidance.kind = GuidanceKind::AcgSequential;
        let seq = p.sample(&case.obs, &Noise::Given(case.noise.clone()), &opts).unwrap();
        let err = rel_l2(&fast.data, &seq.data);
        assert!(err <= 1e-5, "{}: acg vs acg-sequential rel L2 {err:.3e}", case.name);
        assert!(rel_l2(&seq.data, &case.expected) <= TOL, "{}: sequential vs torch", case.name);
    }
}

/// bf16 weights (and matmul inputs, on the kernels that round them) on the CPU (everything else
/// f32), against the same PyTorch f32 outputs: the accuracy target of the bf16 path (PyTorch's own
/// full-bf16 head lands at 7e-3 to 1.1e-2 on N1-2B-sized cases).
const TOL_BF16: f64 = 5e-3;

fn bf16_policy(model: &str, kernel: Option<Kernel>) -> Policy {
    let opts = CpuOptions { precision: CpuPrecision::Bf16, kernel };
    Policy::new(CpuBackend::with_options(&opts).unwrap(), load_checkpoint(&model_dir(model)).unwrap())
        .unwrap()
}

#[test]
fn every_golden_case_matches_pytorch_in_bf16() {
    let mut policies: HashMap<String, Policy> = HashMap::new();
    let mut worst: f64 = 0.0;
    for case in &cases() {
        let p = policies.entry(case.model.clone()).or_insert_with(|| bf16_policy(&case.model, None));
        let got = p.sample(&case.obs, &Noise::Given(case.noise.clone()), &case.options()).unwrap();
        let err = rel_l2(&got.data, &case.expected);
        worst = worst.max(err);
        println!(
            "{:<28} {:<10} bf16 ({}) rel L2 {err:.2e}",
            case.name,
            case.guidance.kind,
            p.backend().device_name()
        );
        assert!(err <= TOL_BF16, "{}: bf16 relative L2 {err:.3e} > {TOL_BF16:e}", case.name);
        // The bf16 path must actually run (a silent f32 run would pass the bound too).
        let device = p.backend().device_name();
        assert!(device.contains("bf16 weights"), "{}: not the bf16 path: {device}", case.name);
        // And change the arithmetic where it can: f32 weights are rounded, and kernels with bf16
        // arithmetic round the inputs too. (Weights stored as bf16 times f32 inputs is exactly
        // what the f32 path computes.)
        if case.model == "f32" || Kernel::selected().rounds_inputs() {
            assert!(err > 1e-6, "{}: bf16 result identical to f32 ({err:e})", case.name);
        }
    }
    println!("worst bf16 rel L2 {worst:.2e}");
}

#[test]
fn every_bf16_kernel_runs_the_golden_cases() {
    // Every case, not a sample: the 4-step ACG case is the one closest to the bound.
    let all = cases();
    let picked: Vec<_> = all.iter().filter(|c| c.model == "f32").collect();
    for kernel in Kernel::ALL {
        if !kernel.available() {
            println!("bf16 kernel `{}` skipped: not supported by this CPU/OS", kernel.name());
            continue;
        }
        let mut p = bf16_policy("f32", Some(kernel));
        for case in &picked {
            let got = p.sample(&case.obs, &Noise::Given(case.noise.clone()), &case.options()).unwrap();
            let err = rel_l2(&got.data, &case.expected);
            println!("{:<28} {:<10} {:<10} rel L2 {err:.2e}", case.name, case.guidance.kind, kernel.name());
            assert!(err <= TOL_BF16, "{} on {}: relative L2 {err:.3e}", case.name, kernel.name());
        }
    }
}

#[test]
fn every_prior_case_matches_pytorch() {
    let mut p = Policy::load(&model_dir("f32")).unwrap();
    let all = prior_cases();
    assert!(all.len() >= 4, "prior fixture cases missing");
    for case in &all {
        assert_eq!(case.model, "f32");
        let got = p.sample(&case.obs, &Noise::Given(case.noise.clone()), &case.options()).unwrap();
        let err = rel_l2(&got.data, &case.expected);
        let prior = case.prior.as_ref().expect("prior case has a prior");
        println!(
            "{:<28} {:<10} h {} β {} rel L2 {err:.2e}",
            case.name, case.guidance.kind, prior.offset, prior.beta
        );
        assert!(err <= TOL, "{}: relative L2 {err:.3e} > {TOL:e}", case.name);
    }
}
