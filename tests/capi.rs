//! The C ABI (src/bindings/capi.rs, include/acg.h) called as C calls it: raw pointers, status codes, the
//! thread's last error. The C compiler's side (header, symbols, the example under valgrind) is
//! checked by .ci/run.

mod common;

use std::ffi::{CStr, CString};
use std::ptr::{null, null_mut};

use acg::capi::*;
use common::{cases, model_dir, prior_cases, rel_l2};

fn last_error() -> String {
    // SAFETY: acg_last_error returns a NUL-terminated string owned by this thread.
    unsafe { CStr::from_ptr(acg_last_error()) }.to_string_lossy().into_owned()
}

fn load(dir: &std::path::Path) -> (*mut AcgPolicy, AcgStatus) {
    let d = CString::new(dir.to_str().unwrap()).unwrap();
    let mut st = AcgStatus::ErrInternal;
    // SAFETY: valid strings (NULL device/precision = defaults) and a writable status.
    let p = unsafe { acg_policy_load(d.as_ptr(), null(), null(), &mut st) };
    (p, st)
}

fn options() -> AcgSampleOptions {
    let mut o = std::mem::MaybeUninit::<AcgSampleOptions>::uninit();
    // SAFETY: init writes every field.
    unsafe {
        acg_sample_options_init(o.as_mut_ptr());
        o.assume_init()
    }
}

struct CObs {
    obs: AcgObservation,
    _ids: Vec<i64>,
}

fn c_obs(o: &acg::Observation) -> CObs {
    let ids = o.embodiment_id.clone();
    let obs = AcgObservation {
        batch: o.batch,
        vl_tokens: o.vl_tokens,
        vl_width: o.vl_width,
        vl_embeds: o.vl_embeds.as_ptr(),
        state_dim: o.state_dim,
        state: o.state.as_ptr(),
        embodiment_id: ids.as_ptr(),
        vl_embeds_uncond: null(),
        uncond_tokens: 0,
        vl_attention_mask: null(),
        image_mask: null(),
    };
    CObs { obs, _ids: ids }
}

#[test]
fn golden_cases_through_the_c_abi() {
    let (p, st) = load(&model_dir("f32"));
    assert_eq!(st, AcgStatus::Ok, "{}", last_error());
    let mut info = AcgModelInfo::default();
    // SAFETY: live policy, writable info.
    assert_eq!(unsafe { acg_policy_info(p, &mut info) }, AcgStatus::Ok);
    assert_eq!((info.horizon, info.action_dim, info.max_state_dim, info.vl_width), (16, 8, 12, 64));
    let mut n = 0;
    for case in cases().iter().chain(prior_cases().iter()).filter(|c| c.model == "f32") {
        let o = c_obs(&case.obs);
        let kind = CString::new(case.guidance.kind.name()).unwrap();
        let mut opts = options();
        opts.guidance = kind.as_ptr();
        opts.steps = case.steps;
        if case.guidance.kind.uses_scale() {
            opts.scale = case.guidance.scale;
        }
        if case.guidance.kind.uses_blocks() {
            opts.blocks = case.guidance.blocks.as_ptr();
            opts.num_blocks = case.guidance.blocks.len();
        }
        opts.noise = case.noise.as_ptr();
        opts.noise_len = case.noise.len();
        if let Some(p) = &case.prior {
            opts.prior = p.actions.as_ptr();
            opts.prior_len = p.actions.len();
            opts.prior_offset = p.offset;
            opts.prior_beta = p.beta;
        }
        let mut out = vec![f32::NAN; case.expected.len()];
        // SAFETY: every pointer is live for the call and sized as its field says.
        let st = unsafe { acg_policy_sample(p, &o.obs, &opts, out.as_mut_ptr(), out.len()) };
        assert_eq!(st, AcgStatus::Ok, "{}: {}", case.name, last_error());
        let err = rel_l2(&out, &case.expected);
        assert!(err <= 1e-4, "{}: relative L2 {err:.3e}", case.name);
        n += 1;
    }
    assert!(n >= 16, "{n} cases");
    // SAFETY: from acg_policy_load, not used afterwards.
    unsafe { acg_policy_free(p) };
}

#[test]
fn errors_are_status_codes_with_the_cli_message() {
    // A folder that does not exist: a file error (the README promises ERR_IO for files).
    let (p, st) = load(std::path::Path::new("/nonexistent-acg-model"));
    assert!(p.is_null());
    assert_eq!(st, AcgStatus::ErrIo);
    assert!(last_error().contains("does not exist: not a checkpoint folder"), "{}", last_error());
    // A path that is a file, not a folder: bad input.
    let file = tempfile::NamedTempFile::new().unwrap();
    let (p, st) = load(file.path());
    assert!(p.is_null());
    assert_eq!(st, AcgStatus::ErrInput);
    assert!(last_error().contains("not a checkpoint folder"), "{}", last_error());
    // A folder without config.json: a file error.
    let tmp = tempfile::tempdir().unwrap();
    let (p, st) = load(tmp.path());
    assert!(p.is_null());
    assert_eq!(st, AcgStatus::ErrIo);
    assert!(last_error().starts_with(&format!("{}: ", tmp.path().join("config.json").display())));
    // A GPU that does not exist: a device error (also with a NULL status pointer).
    let d = CString::new(model_dir("f32").to_str().unwrap()).unwrap();
    let dev = CString::new("gpu").unwrap();
    std::env::set_var("WGPU_ADAPTER_NAME", "no-such-adapter-acg-capi-test");
    let mut st = AcgStatus::Ok;
    // SAFETY: valid strings, writable status.
    let p = unsafe { acg_policy_load(d.as_ptr(), dev.as_ptr(), null(), &mut st) };
    std::env::remove_var("WGPU_ADAPTER_NAME");
    assert!(p.is_null());
    assert_eq!(st, AcgStatus::ErrDevice, "{}", last_error());
    assert!(last_error().starts_with("GPU: "), "{}", last_error());

    let (p, _) = load(&model_dir("f32"));
    let case = &cases()[0];
    let o = c_obs(&case.obs);
    let mut out = vec![0f32; 16 * 8];
    let sample = |obs: *const AcgObservation, opts: *const AcgSampleOptions, out: &mut [f32], len: usize| {
        // SAFETY: the pointers are live (or NULL, which the call must refuse).
        unsafe { acg_policy_sample(p, obs, opts, out.as_mut_ptr(), len) }
    };
    // NULL options = the defaults.
    assert_eq!(sample(&o.obs, null(), &mut out, 128), AcgStatus::Ok, "{}", last_error());
    assert_eq!(sample(null(), null(), &mut out, 128), AcgStatus::ErrInput);
    assert_eq!(last_error(), "obs is NULL");
    assert_eq!(sample(&o.obs, null(), &mut out, 127), AcgStatus::ErrInput);
    assert!(last_error().contains("out holds 127 floats, the actions are [B, T, A] = [1, 16, 8] = 128"));
    let mut opts = options();
    let vanilla = CString::new("vanilla").unwrap();
    opts.guidance = vanilla.as_ptr();
    opts.scale = 2.0;
    assert_eq!(sample(&o.obs, &opts, &mut out, 128), AcgStatus::ErrInput);
    assert_eq!(last_error(), "guidance: `scale` does not apply to guidance `vanilla` (only acg, acg-sequential, cfg and wng use it)");
    let mut opts = options();
    opts.prior_beta = 0.5;
    assert_eq!(sample(&o.obs, &opts, &mut out, 128), AcgStatus::ErrInput);
    assert_eq!(last_error(), "prior_offset and prior_beta need a prior (the previous chunk)");
    let mut bad = o.obs;
    let ids = [7i64];
    bad.embodiment_id = ids.as_ptr();
    assert_eq!(sample(&bad, null(), &mut out, 128), AcgStatus::ErrInput);
    assert_eq!(
        last_error(),
        "observation: embodiment_id[0] = 7 is out of range: the model has 4 embodiments (0..3)"
    );
    bad = o.obs;
    bad.vl_embeds = null();
    assert_eq!(sample(&bad, null(), &mut out, 128), AcgStatus::ErrInput);
    assert_eq!(last_error(), "vl_embeds is NULL");
    // SAFETY: NULL is allowed; then a policy from acg_policy_load.
    unsafe {
        acg_policy_free(null_mut());
        acg_policy_free(p);
    }
}

#[test]
fn the_last_error_is_per_thread() {
    let (p, _) = load(std::path::Path::new("/nonexistent-acg-model-main"));
    assert!(p.is_null());
    let other = std::thread::spawn(|| {
        let before = last_error();
        let (p, _) = load(std::path::Path::new("/nonexistent-acg-model-thread"));
        assert!(p.is_null());
        (before, last_error())
    })
    .join()
    .unwrap();
    assert_eq!(other.0, "", "a new thread starts with no error");
    assert!(other.1.contains("nonexistent-acg-model-thread"));
    assert!(last_error().contains("nonexistent-acg-model-main"), "{}", last_error());
}

#[test]
fn metrics_through_the_c_abi() {
    let c: Vec<f32> = (0..6).map(|t| (t * t * t) as f32).collect();
    let mut v = 0.0;
    // SAFETY: 6 floats, writable out.
    assert_eq!(unsafe { acg_jerk_rms(c.as_ptr(), 6, 1, 1.0, &mut v) }, AcgStatus::Ok);
    assert!((v - 6.0).abs() < 1e-9);
    // SAFETY: as above.
    assert_eq!(unsafe { acg_atv(c.as_ptr(), 6, 1, 0.0, &mut v) }, AcgStatus::ErrInput);
    assert!(last_error().contains("dt must be a positive"));
    // SAFETY: a static string.
    assert_eq!(unsafe { CStr::from_ptr(acg_version()) }.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
}
