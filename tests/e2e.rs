//! The whole policy ([`acg::vla::VlaPolicy`]: saved-policy folder, camera PNGs + task + state in
//! robot units → actions in robot units) against LeRobot 0.4.4's whole pipeline
//! (`tools/make_e2e_fixtures.py`: PIL, the folder's preprocessor, the policy's chunk with the noise
//! injected, vanilla and ACG, the postprocessor), every case of tests/fixtures/e2e_{smolvla,pi0,pi05}/,
//! on the CPU and on a GPU adapter (Mesa's lavapipe in CI). Without an adapter the GPU test prints a
//! notice and passes, unless `ACG_REQUIRE_GPU=1` makes it fail.

mod common;

use std::collections::BTreeMap;
use std::path::PathBuf;

use acg::device::{parse_device, DeviceOptions};
use acg::gpu::{GpuBackend, GpuOptions};
use acg::pipeline::Overflow;
use acg::vla::{VlaCheckpoint, VlaOptions, VlaPolicy};
use acg::{Guidance, Noise, SampleOptions};

use common::e2e::{e2e_cases, E2eCase};
use common::rel_l2;

/// The bounds: f32 on the CPU, and on lavapipe (another summation order in every kernel).
const TOL_CPU: f64 = 1e-4;
const TOL_GPU: f64 = 1e-3;
/// bf16 weights on the CPU against LeRobot's f32 run (tests/vlm.rs measures the prefix + expert's
/// bf16 error on the same folders: ≤ 4.8e-3 vanilla, ≤ 8.1e-3 ACG).
const TOL_BF16: f64 = 1e-2;
const TOL_BF16_ACG: f64 = 2e-2;

fn options(c: &E2eCase, guidance: Guidance) -> SampleOptions {
    SampleOptions { steps: Some(c.steps), guidance, ..Default::default() }
}

/// (vanilla, ACG) relative L2 of one case on an opened policy; checks the shape and the timings.
fn run_case(p: &mut VlaPolicy, c: &E2eCase) -> (f64, f64) {
    let raw = c.raw();
    let noise = Noise::Given(c.noise.clone());
    assert_eq!(c.noise_shape, [c.batch, p.horizon(), p.noise_dim()], "{}: noise shape", c.name);
    p.pipeline_mut().overflow = Overflow::Refuse;
    let van = options(c, Guidance::vanilla());
    if c.truncate_task {
        // The doors refuse an over-long task by default; LeRobot's truncation on request.
        let e = p.select_action(&raw, &noise, &van).unwrap_err().to_string();
        assert!(e.contains("max_length") && !e.contains('\n'), "{}: {e}", c.name);
        p.pipeline_mut().overflow = Overflow::Truncate;
    }
    let got = p.select_action(&raw, &noise, &van).unwrap();
    let a = &got.actions;
    assert_eq!(
        (a.batch, a.horizon, a.dim),
        (c.batch, p.horizon(), c.action_dim),
        "{}: actions shape",
        c.name
    );
    let t = got.timings;
    assert!(t.prefix_ms > 0.0 && t.loop_ms > 0.0, "{}: timings {t:?}", c.name);
    let sum = t.prepare_ms + t.prefix_ms + t.loop_ms + t.post_ms;
    assert!((t.total_ms - sum).abs() <= 1e-9 * sum.max(1.0), "{}: total {t:?}", c.name);
    assert_eq!(p.last_timings(), Some(t));
    let acg = p.select_action(&raw, &noise, &options(c, Guidance::acg(c.acg_scale, c.acg_blocks.clone())));
    let acg = acg.unwrap();
    (rel_l2(&a.data, &c.actions), rel_l2(&acg.actions.data, &c.actions_acg))
}

/// Every case of a family on one device; the worst (vanilla, ACG) error.
fn family(name: &str, device: &DeviceOptions, tol: f64, tol_acg: f64) -> (f64, f64) {
    let mut policies: BTreeMap<PathBuf, VlaPolicy> = BTreeMap::new();
    let mut worst = (0f64, 0f64);
    let cases = e2e_cases(name);
    assert_eq!(cases.len(), 5, "{name}: cases");
    for c in &cases {
        let p = policies.entry(c.folder.clone()).or_insert_with(|| {
            VlaPolicy::open(&c.folder, &VlaOptions { device: device.clone(), ..Default::default() }).unwrap()
        });
        let (van, acg) = run_case(p, c);
        println!(
            "{name}/{} on {}: vanilla {van:.2e}, ACG {acg:.2e} ({:?})",
            c.name,
            p.policy().device_name(),
            p.last_timings().unwrap()
        );
        assert!(van <= tol, "{name}/{}: vanilla actions relative L2 {van:.3e} > {tol:e}", c.name);
        assert!(acg <= tol_acg, "{name}/{}: ACG actions relative L2 {acg:.3e} > {tol_acg:e}", c.name);
        worst = (worst.0.max(van), worst.1.max(acg));
    }
    worst
}

fn cpu() -> DeviceOptions {
    parse_device("cpu", "f32").unwrap()
}

#[test]
fn smolvla_end_to_end_matches_lerobot_on_the_cpu() {
    family("smolvla", &cpu(), TOL_CPU, TOL_CPU);
}

#[test]
fn pi0_end_to_end_matches_lerobot_on_the_cpu() {
    family("pi0", &cpu(), TOL_CPU, TOL_CPU);
}

#[test]
fn pi05_end_to_end_matches_lerobot_on_the_cpu() {
    family("pi05", &cpu(), TOL_CPU, TOL_CPU);
}

/// A GPU backend for the test, or None (with a printed notice) when there is no adapter.
fn gpu() -> Option<DeviceOptions> {
    match GpuBackend::new(&GpuOptions::default()) {
        Ok(g) => {
            println!("adapter: {}", g.adapter_summary());
            Some(parse_device("gpu", "f32").unwrap())
        }
        Err(e) => {
            if std::env::var("ACG_REQUIRE_GPU").as_deref() == Ok("1") {
                panic!("ACG_REQUIRE_GPU=1 but the GPU backend failed to start: {e}");
            }
            eprintln!("\n**** SKIPPED: no GPU adapter ({e}) ****\n");
            None
        }
    }
}

#[test]
fn every_family_end_to_end_matches_lerobot_on_the_gpu() {
    let Some(device) = gpu() else { return };
    for name in ["smolvla", "pi0", "pi05"] {
        let (van, acg) = family(name, &device, TOL_GPU, TOL_GPU);
        println!("{name} on the GPU: worst vanilla {van:.2e}, ACG {acg:.2e}");
    }
}

/// bf16 weights on the CPU (AMX where there is one): the whole chunk stays close to LeRobot's f32
/// run, and the path really changes the arithmetic.
#[test]
fn bf16_weights_end_to_end_stay_close_to_lerobot() {
    let device = parse_device("cpu", "bf16").unwrap();
    for name in ["smolvla", "pi0", "pi05"] {
        let c = e2e_cases(name).into_iter().find(|c| c.name == "b2").unwrap();
        let mut p =
            VlaPolicy::open(&c.folder, &VlaOptions { device: device.clone(), ..Default::default() }).unwrap();
        assert!(p.policy().device_name().contains("bf16 weights"), "{}", p.policy().device_name());
        let (van, acg) = run_case(&mut p, &c);
        println!("{name}/b2 bf16 ({}): vanilla {van:.2e}, ACG {acg:.2e}", p.policy().device_name());
        assert!(van <= TOL_BF16 && acg <= TOL_BF16_ACG, "{name}: bf16 {van:.2e} / {acg:.2e}");
        assert!(van > 1e-7, "{name}: bf16 actions identical to f32's ({van:e})");
    }
}

/// A seed gives the same chunk as that seed's noise given explicitly, and the same twice.
#[test]
fn a_seed_is_reproducible() {
    let c = e2e_cases("smolvla").into_iter().find(|c| c.name == "b1").unwrap();
    let mut p = VlaPolicy::open(&c.folder, &VlaOptions::default()).unwrap();
    let opts = options(&c, Guidance::vanilla());
    let a = p.select_action(&c.raw(), &Noise::Seed(7), &opts).unwrap().actions.data;
    let b = p.select_action(&c.raw(), &Noise::Seed(7), &opts).unwrap().actions.data;
    assert_eq!(a, b);
    let n = acg::sampler::gaussian_noise(7, c.batch * p.horizon() * p.noise_dim());
    let g = p.select_action(&c.raw(), &Noise::Given(n), &opts).unwrap().actions.data;
    assert_eq!(a, g);
}

fn one_line(e: acg::Error) -> String {
    let s = e.to_string();
    println!("{s}");
    assert!(!s.contains('\n'), "one line: {s}");
    s
}

/// Everything wrong with a request is found by the checkpoint's checks, before any weight is read
/// or a device is touched, in one line naming the camera, tensor or file.
#[test]
fn bad_requests_are_refused_before_any_device_work() {
    let c = e2e_cases("pi0").into_iter().find(|c| c.name == "b2").unwrap();
    let mut ck = VlaCheckpoint::open(&c.folder, None).unwrap();
    let van = options(&c, Guidance::vanilla());
    let noise = Noise::Given(c.noise.clone());
    assert!(ck.check(&c.raw(), &noise, &van).is_ok());
    let e = one_line(ck.check(&c.raw(), &Noise::Given(vec![0.0; 7]), &van).unwrap_err());
    assert!(e.contains("noise holds 7 values"), "{e}");
    let mut bad = c.noise.clone();
    bad[3] = f32::NAN;
    let e = one_line(ck.check(&c.raw(), &Noise::Given(bad), &van).unwrap_err());
    assert!(e.contains("noise") && e.contains("NaN"), "{e}");
    let mut raw = c.raw();
    raw.cameras[1].name = "left".into();
    let e = one_line(ck.check(&raw, &noise, &van).unwrap_err());
    assert!(e.contains("camera `left`"), "{e}");
    let mut raw = c.raw();
    raw.state.as_mut().unwrap()[1] = f32::INFINITY;
    let e = one_line(ck.check(&raw, &noise, &van).unwrap_err());
    assert!(e.contains("state") && e.contains("inf"), "{e}");
    let e = one_line(ck.check(&c.raw(), &noise, &options(&c, Guidance::acg(3.0, vec![99]))).unwrap_err());
    assert!(e.contains("99"), "{e}");
    let cfg = Guidance { scale: 3.0, ..Guidance::new(acg::GuidanceKind::Cfg) };
    let e = one_line(ck.check(&c.raw(), &noise, &options(&c, cfg)).unwrap_err());
    assert!(e.contains("`cfg` needs an unconditional prompt"), "{e}");
    let steps = SampleOptions { steps: Some(0), ..van.clone() };
    let e = one_line(ck.check(&c.raw(), &noise, &steps).unwrap_err());
    assert!(e.contains("steps"), "{e}");

    // Folders: not a VLA policy, no such folder, an expert-only export.
    let gr00t = common::model_dir("f32");
    let e = one_line(VlaCheckpoint::open(&gr00t, None).err().unwrap());
    assert!(e.contains("config.json"), "{e}");
    let e = one_line(VlaCheckpoint::open(&c.folder.join("nope"), None).err().unwrap());
    assert!(e.contains("nope") && e.contains("does not exist"), "{e}");
    let e = one_line(VlaCheckpoint::open(&common::vla_dir("pi0").join("f32"), None).err().unwrap());
    assert!(e.contains("policy_preprocessor.json"), "{e}");
}
