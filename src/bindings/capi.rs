//! The C ABI: `include/acg.h` (generated from this file by cbindgen, see `cbindgen.toml`), built
//! into `libacg.so` / `libacg.a` by `cargo build --release`.
//!
//! Everything here is a thin layer over the Rust library: a C observation becomes an
//! [`Observation`] that borrows the caller's arrays (nothing is copied but the noise), the options
//! become a [`Guidance`] through [`Guidance::resolve`] (the CLI's defaults), and errors become a
//! status code by [`Error::class`] plus a message, the CLI's, for [`acg_last_error`].
//!
//! No panic crosses the boundary: every entry point runs its body under `catch_unwind`, and a policy
//! that panicked mid-sample is refused afterwards (its buffers may be half-written).
//!
//! Threads: a policy may be used from any thread, by one thread at a time (one policy per thread, or
//! a mutex around a shared one); different policies run in parallel. The last error is per thread.

use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use crate::device::{parse_device, AnyPolicy};
use crate::error::{Error, ErrorClass, Result};
use crate::guidance::{Guidance, GuidanceKind, GuidanceParams};
use crate::observation::Observation;
use crate::sampler::{Noise, Prior, SampleOptions};

/// Status of a call. `ACG_STATUS_OK` is 0; on any other value `acg_last_error()` has the message.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AcgStatus {
    Ok = 0,
    /// Bad input: observation, guidance, argument, config, checkpoint contents or a NULL pointer.
    ErrInput = 1,
    /// A file could not be read.
    ErrIo = 2,
    /// The device: no usable GPU, a GPU failure, or something this build does not support.
    ErrDevice = 3,
    /// A bug in the engine (a broken invariant of acg's own, or a caught panic), never the
    /// caller's input. A policy that reported it must be freed.
    ErrInternal = 4,
}

/// A loaded policy (opaque). Create with `acg_policy_load`, release with `acg_policy_free`.
pub struct AcgPolicy {
    inner: AnyPolicy,
    /// Set when a call panicked while holding the policy: its state is no longer trusted.
    poisoned: bool,
}

/// What a caller needs to shape its inputs and output buffer.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
pub struct AcgModelInfo {
    /// T, actions per chunk.
    pub horizon: usize,
    /// A, width of one action.
    pub action_dim: usize,
    /// Most state dims (`state_dim` may be smaller: zero-padded).
    pub max_state_dim: usize,
    /// D, the width of the VL tokens (`vl_embeds` [B, S, D]).
    pub vl_width: usize,
    /// Embodiment ids are 0 .. num_embodiments-1.
    pub num_embodiments: usize,
    /// Euler steps when `AcgSampleOptions.steps` is 0.
    pub default_steps: usize,
    /// Blocks of the denoising network (0-based indices for `AcgSampleOptions.blocks`).
    pub num_blocks: usize,
}

/// One batch of B observations. The arrays are row-major and are read in place during
/// `acg_policy_sample` (not retained afterwards).
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct AcgObservation {
    /// B ≥ 1.
    pub batch: usize,
    /// S ≥ 1, VL tokens per observation.
    pub vl_tokens: usize,
    /// D, must equal `AcgModelInfo.vl_width`.
    pub vl_width: usize,
    /// [B, S, D].
    pub vl_embeds: *const f32,
    /// ≤ `AcgModelInfo.max_state_dim`.
    pub state_dim: usize,
    /// [B, state_dim].
    pub state: *const f32,
    /// [B].
    pub embodiment_id: *const i64,
    /// Optional [B, uncond_tokens, D]: the backbone's tokens for an empty instruction (guidance
    /// "cfg"); NULL when absent.
    pub vl_embeds_uncond: *const f32,
    pub uncond_tokens: usize,
    /// Optional [B, S], non-zero = a real token; NULL when absent.
    pub vl_attention_mask: *const u8,
    /// Optional [B, S], non-zero = an image token (GR00T-N1.6/N1.7); NULL when absent.
    pub image_mask: *const u8,
}

/// Sampling options; `acg_sample_options_init` fills the defaults (the CLI's), and a NULL options
/// pointer means the same. A field left at its "default" value takes the model's default; a
/// parameter set for a guidance that does not use it is an error.
#[repr(C)]
#[derive(Debug, Clone, Copy)]
pub struct AcgSampleOptions {
    /// "vanilla", "acg", "incoherent", "acg-sequential", "cfg", "wng", "ensemble",
    /// "smooth-action", "smooth-feature"; NULL = "acg".
    pub guidance: *const c_char,
    /// Euler steps; 0 = the model's default.
    pub steps: usize,
    /// s in v = s·v − (s−1)·v_IC; NaN = the checkpoint's recommendation, else 3.
    pub scale: f32,
    /// 0-based blocks to perturb, `num_blocks` of them; NULL = the checkpoint's recommendation,
    /// else the model's default.
    pub blocks: *const usize,
    pub num_blocks: usize,
    /// σ of "wng" and the smoothing filters; NaN = 1.
    pub sigma: f32,
    /// Draws of "ensemble"; 0 = 2.
    pub n: usize,
    /// Optional initial noise [B, T, A] ([n·B, T, A] for "ensemble"), `noise_len` floats; NULL =
    /// standard normal noise drawn from `seed`.
    pub noise: *const f32,
    pub noise_len: usize,
    pub seed: u64,
    /// Self-GAD: optional previous chunk [B, T, A], `prior_len` floats; NULL = no prior.
    pub prior: *const f32,
    pub prior_len: usize,
    /// h, actions of the previous chunk executed since it was sampled; SIZE_MAX = T/2.
    pub prior_offset: usize,
    /// β, the pull's strength; NaN = 0.7.
    pub prior_beta: f32,
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(msg: &str) {
    // A message with an interior NUL (a path, say) is cut there rather than lost.
    let bytes: Vec<u8> = msg.bytes().take_while(|&b| b != 0).collect();
    let c = CString::new(bytes).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

fn status_of(e: &Error) -> AcgStatus {
    match e.class() {
        ErrorClass::Input => AcgStatus::ErrInput,
        ErrorClass::Io => AcgStatus::ErrIo,
        ErrorClass::Device => AcgStatus::ErrDevice,
        ErrorClass::Internal => AcgStatus::ErrInternal,
    }
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    let what = p
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into());
    format!("internal error (a bug in acg, please report it): {what}")
}

/// Runs `f`, turning an error or a panic into a status and the thread's last error.
fn guard(f: impl FnOnce() -> Result<()>) -> AcgStatus {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => AcgStatus::Ok,
        Ok(Err(e)) => {
            set_last_error(&e.to_string().replace('\n', " "));
            status_of(&e)
        }
        Err(p) => {
            set_last_error(&panic_message(p.as_ref()));
            AcgStatus::ErrInternal
        }
    }
}

fn null(what: &str) -> Error {
    Error::InvalidArgument(format!("{what} is NULL"))
}

/// An optional C string: NULL gives `default`.
///
/// # Safety
/// `p` is NULL or points to a NUL-terminated string valid for the call.
unsafe fn c_str<'a>(p: *const c_char, what: &str, default: &'a str) -> Result<&'a str> {
    if p.is_null() {
        return Ok(default);
    }
    // SAFETY: non-NULL, and the caller guarantees NUL termination and validity for the call.
    let s = unsafe { CStr::from_ptr(p) };
    s.to_str().map_err(|_| Error::InvalidArgument(format!("{what} is not valid UTF-8")))
}

/// `len` elements at `p` as a slice (`len` = 0 needs no pointer).
///
/// # Safety
/// When `len` > 0, `p` points to `len` initialised elements that stay valid and unmodified for `'a`.
unsafe fn slice<'a, T>(p: *const T, len: usize, what: &str) -> Result<&'a [T]> {
    if len == 0 {
        return Ok(&[]);
    }
    if p.is_null() {
        return Err(null(what));
    }
    if !(p as usize).is_multiple_of(std::mem::align_of::<T>()) {
        return Err(Error::InvalidArgument(format!("{what} is not aligned for its element type")));
    }
    if len.checked_mul(std::mem::size_of::<T>()).is_none_or(|b| b > isize::MAX as usize) {
        return Err(Error::InvalidArgument(format!("{what}: {len} elements is too many")));
    }
    // SAFETY: non-NULL, aligned, the byte size fits isize, and the caller guarantees `len`
    // initialised elements valid for 'a.
    Ok(unsafe { std::slice::from_raw_parts(p, len) })
}

fn product(dims: &[usize], what: &str) -> Result<usize> {
    dims.iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| Error::InvalidArgument(format!("{what}: shape {dims:?} overflows the address space")))
}

/// The C observation as a borrowing [`Observation`].
///
/// # Safety
/// The pointers in `o` point to arrays of the sizes its fields give, valid for `'a`.
unsafe fn observation<'a>(o: &AcgObservation) -> Result<Observation<'a>> {
    let (b, s, d) = (o.batch, o.vl_tokens, o.vl_width);
    // SAFETY: the caller guarantees B·S·D floats at vl_embeds, valid for 'a.
    let vl = unsafe { slice(o.vl_embeds, product(&[b, s, d], "vl_embeds")?, "vl_embeds")? };
    // SAFETY: the caller guarantees B·state_dim floats at state, valid for 'a.
    let state = unsafe { slice(o.state, product(&[b, o.state_dim], "state")?, "state")? };
    // SAFETY: the caller guarantees B ids at embodiment_id, valid for the call (copied here).
    let ids = unsafe { slice(o.embodiment_id, b, "embodiment_id")? };
    let mut obs = Observation::new(vl, [b, s, d], state, o.state_dim, ids.to_vec())?;
    if !o.vl_embeds_uncond.is_null() {
        let n = product(&[b, o.uncond_tokens, d], "vl_embeds_uncond")?;
        // SAFETY: non-NULL, so the caller guarantees B·uncond_tokens·D floats, valid for 'a.
        let u = unsafe { slice(o.vl_embeds_uncond, n, "vl_embeds_uncond")? };
        obs = obs.with_uncond(u, o.uncond_tokens)?;
    }
    for (name, p) in [("vl_attention_mask", o.vl_attention_mask), ("image_mask", o.image_mask)] {
        if !p.is_null() {
            // SAFETY: the caller guarantees a [B, S] mask behind a non-NULL pointer.
            let m = unsafe { slice(p, product(&[b, s], name)?, name)? };
            obs = obs.with_mask(name, m.iter().map(|&x| x != 0).collect())?;
        }
    }
    Ok(obs)
}

/// The C options as [`SampleOptions`] and [`Noise`] for a model.
///
/// # Safety
/// The pointers in `o` are NULL or point to what its fields say, valid for the call.
unsafe fn options(o: &AcgSampleOptions, info: &crate::ModelInfo) -> Result<(SampleOptions, Noise)> {
    // SAFETY: the caller guarantees a NUL-terminated guidance name or NULL.
    let kind: GuidanceKind = unsafe { c_str(o.guidance, "guidance", "acg")? }.parse()?;
    let blocks = match o.blocks.is_null() {
        true => None,
        // SAFETY: the caller guarantees `num_blocks` indices behind a non-NULL pointer.
        false => Some(unsafe { slice(o.blocks, o.num_blocks, "blocks")? }.to_vec()),
    };
    let params = GuidanceParams {
        scale: (!o.scale.is_nan()).then_some(o.scale),
        blocks,
        sigma: (!o.sigma.is_nan()).then_some(o.sigma),
        n: (o.n != 0).then_some(o.n),
    };
    let guidance = Guidance::resolve(kind, &params, info)?;
    let noise = match o.noise.is_null() {
        true => Noise::Seed(o.seed),
        // The initial actions are the integration's own state: this is the one input copied.
        // SAFETY: the caller guarantees `noise_len` floats behind a non-NULL pointer.
        false => Noise::Given(unsafe { slice(o.noise, o.noise_len, "noise")? }.to_vec()),
    };
    let prior = match o.prior.is_null() {
        true if o.prior_offset != usize::MAX || !o.prior_beta.is_nan() => {
            return Err(Error::InvalidArgument(
                "prior_offset and prior_beta need a prior (the previous chunk)".into(),
            ))
        }
        true => None,
        false => {
            // SAFETY: the caller guarantees `prior_len` floats behind a non-NULL pointer.
            let actions = unsafe { slice(o.prior, o.prior_len, "prior")? }.to_vec();
            let mut p = Prior::new(actions, info.horizon);
            if o.prior_offset != usize::MAX {
                p.offset = o.prior_offset;
            }
            if !o.prior_beta.is_nan() {
                p.beta = o.prior_beta;
            }
            Some(p)
        }
    };
    let steps = (o.steps != 0).then_some(o.steps);
    Ok((SampleOptions { steps, guidance, prior, ..Default::default() }, noise))
}

/// Fills `opts` with the defaults: guidance "acg", the model's steps, scale and blocks, seed 0, no
/// prior.
///
/// # Safety
/// `opts` is NULL (nothing happens) or points to writable `AcgSampleOptions`.
#[no_mangle]
pub unsafe extern "C" fn acg_sample_options_init(opts: *mut AcgSampleOptions) {
    if opts.is_null() {
        return;
    }
    let d = AcgSampleOptions {
        guidance: std::ptr::null(),
        steps: 0,
        scale: f32::NAN,
        blocks: std::ptr::null(),
        num_blocks: 0,
        sigma: f32::NAN,
        n: 0,
        noise: std::ptr::null(),
        noise_len: 0,
        seed: 0,
        prior: std::ptr::null(),
        prior_len: 0,
        prior_offset: usize::MAX,
        prior_beta: f32::NAN,
    };
    // SAFETY: non-NULL and writable by the caller's contract; `write` needs no valid old value.
    unsafe { opts.write(d) };
}

/// Loads a checkpoint folder (config.json + model.safetensors or shards). `device`: "cpu", "gpu" or
/// "auto" (NULL = "cpu"); `precision`: "f32", "f16" (GPU weight storage) or "bf16" (CPU weights; NULL = "f32"). Returns
/// NULL on failure, with the status in `*status` (when `status` is not NULL) and the message in
/// `acg_last_error()`.
///
/// # Safety
/// `dir` is a NUL-terminated path; `device` and `precision` are NULL or NUL-terminated; `status` is
/// NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn acg_policy_load(
    dir: *const c_char,
    device: *const c_char,
    precision: *const c_char,
    status: *mut AcgStatus,
) -> *mut AcgPolicy {
    let mut out: *mut AcgPolicy = std::ptr::null_mut();
    let st = guard(|| {
        if dir.is_null() {
            return Err(null("dir"));
        }
        // SAFETY: the caller guarantees NUL-terminated strings (or NULL for the optional two).
        let (dir, device, precision) = unsafe {
            (c_str(dir, "dir", "")?, c_str(device, "device", "cpu")?, c_str(precision, "precision", "f32")?)
        };
        let d = parse_device(device, precision)?;
        let (inner, note) = AnyPolicy::open_with(Path::new(dir), d.choice, &d.gpu, &d.cpu)?;
        if let Some(n) = note {
            // The CLI prints `--device auto`'s fallback on stderr too.
            eprintln!("acg: {n}");
        }
        out = Box::into_raw(Box::new(AcgPolicy { inner, poisoned: false }));
        Ok(())
    });
    if !status.is_null() {
        // SAFETY: non-NULL and writable by the caller's contract.
        unsafe { status.write(st) };
    }
    out
}

/// Releases a policy (NULL is allowed and does nothing).
///
/// # Safety
/// `policy` is NULL or came from `acg_policy_load` and is not used afterwards.
#[no_mangle]
pub unsafe extern "C" fn acg_policy_free(policy: *mut AcgPolicy) {
    if policy.is_null() {
        return;
    }
    // Dropping the backend's buffers should not panic; if it does, the memory is leaked instead of
    // unwinding into C.
    let _ = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: the pointer came from Box::into_raw in acg_policy_load and ownership returns here.
        drop(unsafe { Box::from_raw(policy) });
    }));
}

/// Describes the model: shapes of the inputs and of the output.
///
/// # Safety
/// `policy` is NULL or a live policy; `info` is NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn acg_policy_info(policy: *const AcgPolicy, info: *mut AcgModelInfo) -> AcgStatus {
    guard(|| {
        // SAFETY: NULL or a live policy by the caller's contract; only read here.
        let p = unsafe { policy.as_ref() }.ok_or_else(|| null("policy"))?;
        if info.is_null() {
            return Err(null("info"));
        }
        let m = p.inner.info();
        let (vl_width, max_state_dim) =
            p.inner.config().map(|c| (c.vl_width(), c.state_width())).unwrap_or((0, 0));
        let i = AcgModelInfo {
            horizon: m.horizon,
            action_dim: m.action_dim,
            max_state_dim,
            vl_width,
            num_embodiments: m.num_embodiments,
            default_steps: m.default_steps,
            num_blocks: m.num_blocks,
        };
        // SAFETY: non-NULL and writable by the caller's contract.
        unsafe { info.write(i) };
        Ok(())
    })
}

/// Samples one action chunk per observation into `out`, which must hold exactly B·T·A floats
/// (`[B, T, A]` row-major). `opts` NULL = the defaults. On failure `out` is left unspecified.
///
/// # Safety
/// `policy` is a live policy used by no other thread during the call; `obs` (and `opts` when not
/// NULL) point to valid structs whose arrays hold what their fields say; `out` points to `out_len`
/// writable floats.
#[no_mangle]
pub unsafe extern "C" fn acg_policy_sample(
    policy: *mut AcgPolicy,
    obs: *const AcgObservation,
    opts: *const AcgSampleOptions,
    out: *mut f32,
    out_len: usize,
) -> AcgStatus {
    // SAFETY: NULL or a live policy that no other thread uses during the call (the documented
    // contract), so a unique reference is sound.
    let Some(p) = (unsafe { policy.as_mut() }) else {
        set_last_error("policy is NULL");
        return AcgStatus::ErrInput;
    };
    if p.poisoned {
        set_last_error(
            "this policy hit an internal error earlier and cannot be used: free it and load again",
        );
        return AcgStatus::ErrInternal;
    }
    let st = guard(|| {
        // SAFETY: NULL or a valid struct by the caller's contract.
        let o = unsafe { obs.as_ref() }.ok_or_else(|| null("obs"))?;
        let mut defaults = std::mem::MaybeUninit::<AcgSampleOptions>::uninit();
        let opts = match opts.is_null() {
            // SAFETY: non-NULL points to a valid struct by the caller's contract.
            false => unsafe { &*opts },
            // SAFETY: acg_sample_options_init writes every field of the struct.
            true => unsafe {
                acg_sample_options_init(defaults.as_mut_ptr());
                defaults.assume_init_ref()
            },
        };
        // SAFETY: the caller guarantees the observation's and options' arrays for the call.
        let observation = unsafe { observation(o)? };
        let (sample_opts, noise) = unsafe { options(opts, p.inner.info())? };
        let (t, a) = (p.inner.info().horizon, p.inner.info().action_dim);
        let want = product(&[o.batch, t, a], "out")?;
        if out_len != want {
            return Err(Error::InvalidArgument(format!(
                "out holds {out_len} floats, the actions are [B, T, A] = [{}, {t}, {a}] = {want} floats",
                o.batch
            )));
        }
        if out.is_null() {
            return Err(null("out"));
        }
        let actions = p.inner.sample(&observation, &noise, &sample_opts)?;
        debug_assert_eq!(actions.data.len(), want);
        // SAFETY: `out` is non-NULL with `out_len` = actions.data.len() writable floats by the
        // caller's contract, and cannot overlap the engine's own buffer.
        unsafe { std::ptr::copy_nonoverlapping(actions.data.as_ptr(), out, want) };
        Ok(())
    });
    if st == AcgStatus::ErrInternal {
        p.poisoned = true;
    }
    st
}

/// The message of this thread's most recent failed call ("" before any). The string stays valid
/// until the next failing call on the same thread.
#[no_mangle]
pub extern "C" fn acg_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// RMS jerk of one chunk of `horizon` rows × `action_dim` columns (row-major), per control period
/// `dt` (1 = per control step), into `*out`.
///
/// # Safety
/// `chunk` points to horizon·action_dim floats; `out` is writable.
#[no_mangle]
pub unsafe extern "C" fn acg_jerk_rms(
    chunk: *const f32,
    horizon: usize,
    action_dim: usize,
    dt: f64,
    out: *mut f64,
) -> AcgStatus {
    // SAFETY: forwarded caller contract.
    unsafe { metric(crate::metrics::jerk_rms, chunk, horizon, action_dim, dt, out) }
}

/// Action total variation of one chunk (see `acg_jerk_rms` for the arguments).
///
/// # Safety
/// As `acg_jerk_rms`.
#[no_mangle]
pub unsafe extern "C" fn acg_atv(
    chunk: *const f32,
    horizon: usize,
    action_dim: usize,
    dt: f64,
    out: *mut f64,
) -> AcgStatus {
    // SAFETY: forwarded caller contract.
    unsafe { metric(crate::metrics::atv, chunk, horizon, action_dim, dt, out) }
}

/// # Safety
/// As `acg_jerk_rms`.
unsafe fn metric(
    f: fn(&[f32], usize, f64) -> Result<f64>,
    chunk: *const f32,
    horizon: usize,
    action_dim: usize,
    dt: f64,
    out: *mut f64,
) -> AcgStatus {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        // SAFETY: the caller guarantees horizon·action_dim floats at `chunk`.
        let c = unsafe { slice(chunk, product(&[horizon, action_dim], "chunk")?, "chunk")? };
        let v = f(c, action_dim, dt)?;
        // SAFETY: non-NULL and writable by the caller's contract.
        unsafe { out.write(v) };
        Ok(())
    })
}

/// The library version ("0.1.0"), a static string.
#[no_mangle]
pub extern "C" fn acg_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each error class has its own status: a bug of ours is never reported as the caller's input.
    #[test]
    fn each_error_class_has_its_status() {
        let io = Error::io("x", std::io::Error::from(std::io::ErrorKind::NotFound));
        assert_eq!(status_of(&io), AcgStatus::ErrIo);
        assert_eq!(status_of(&Error::InvalidArgument("x".into())), AcgStatus::ErrInput);
        assert_eq!(status_of(&Error::Gpu("x".into())), AcgStatus::ErrDevice);
        assert_eq!(status_of(&Error::Internal("x".into())), AcgStatus::ErrInternal);
    }
}
