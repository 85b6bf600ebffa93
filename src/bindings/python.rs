//! The Python module `acg` (native part `acg._acg`), built by `pip install .` (maturin, feature
//! `python`). A thin layer over the Rust library: numpy arrays become an [`Observation`] that
//! borrows them (C-contiguous float32 arrays are read in place; other float arrays are converted
//! once by numpy), keyword arguments become a [`Guidance`] through [`Guidance::resolve`] (the
//! CLI's defaults), and errors become Python exceptions by [`Error::class`], carrying the CLI's
//! message. The GIL is released while a chunk is sampled. `Policy.sample` takes GR00T
//! observations; `Policy.sample_prefix` the prefix-KV experts' (SmolVLA, π0, π0.5), whose prefix
//! cache is copied into the observation once per call; `Policy.select_action` the whole SmolVLA /
//! π0 / π0.5 policy of a LeRobot saved-policy folder ([`VlaPolicy`]: camera images, task, state in
//! robot units → actions in robot units), with `Policy.last_timings()` for where its time went.

use std::path::PathBuf;
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

use numpy::{
    IntoPyArray, PyArray1, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn,
    PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::exceptions::{
    PyFileNotFoundError, PyOSError, PyPermissionError, PyRuntimeError, PyRuntimeWarning, PyValueError,
};
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyDict, PyList};

use crate::device::{parse_device, AnyPolicy};
use crate::error::{Error, ErrorClass};
use crate::guidance::{Guidance, GuidanceKind, GuidanceParams, DEFAULT_SCALE};
use crate::models::ModelInfo;
use crate::observation::Observation;
use crate::pipeline::{CameraFrames, Image, Overflow, RawObservation, Task};
use crate::sampler::{Actions, Noise, Prior, SampleOptions};
use crate::vla::{ChunkTimings, VlaCheckpoint, VlaPolicy};

/// The engine error as the Python exception of its class, with the CLI's message.
fn to_py(e: Error) -> PyErr {
    let msg = e.to_string().replace('\n', " ");
    match (e.class(), &e) {
        (ErrorClass::Io, Error::Io { source, .. }) => match source.kind() {
            std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(msg),
            std::io::ErrorKind::PermissionDenied => PyPermissionError::new_err(msg),
            _ => PyOSError::new_err(msg),
        },
        (ErrorClass::Io, _) => PyOSError::new_err(msg),
        (ErrorClass::Input, _) => PyValueError::new_err(msg),
        (ErrorClass::Device | ErrorClass::Internal, _) => PyRuntimeError::new_err(msg),
    }
}

fn value_error(msg: String) -> PyErr {
    PyValueError::new_err(msg)
}

/// A shape as Python prints it: `(2, 3)`, `(4,)`, `()`.
fn py_shape(s: &[usize]) -> String {
    match s {
        [one] => format!("({one},)"),
        _ => format!("({})", s.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    }
}

/// `numpy.<name>` (looked up once per process).
fn numpy_fn<'py>(py: Python<'py>, name: &'static str) -> PyResult<&'py Bound<'py, PyAny>> {
    static ASARRAY: PyOnceLock<Py<PyAny>> = PyOnceLock::new();
    static CONTIGUOUS: PyOnceLock<Py<PyAny>> = PyOnceLock::new();
    let cell = match name {
        "asarray" => &ASARRAY,
        _ => &CONTIGUOUS,
    };
    let attr = match name {
        "asarray" => "asarray",
        _ => "ascontiguousarray",
    };
    cell.import(py, "numpy", attr)
}

/// `numpy.ascontiguousarray(a, dtype=T)`: `a` itself when it already is one.
fn contiguous_as<'py, T: numpy::Element>(a: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let py = a.py();
    let kw = PyDict::new(py);
    kw.set_item("dtype", numpy::dtype::<T>(py))?;
    Ok(numpy_fn(py, "ascontiguousarray")?.call((a,), Some(&kw))?.cast_into::<PyArrayDyn<T>>()?)
}

/// `x` as a numpy array (no copy for an ndarray; numpy.asarray for anything else: lists, torch
/// CPU tensors, …), with its dtype kind checked against `kinds` ('f' float, 'i'/'u' integer,
/// 'b' bool).
fn as_ndarray<'py>(
    x: &Bound<'py, PyAny>,
    name: &str,
    kinds: &[u8],
    what: &str,
) -> PyResult<Bound<'py, PyUntypedArray>> {
    let arr = match x.cast::<PyUntypedArray>() {
        Ok(a) => a.clone(),
        Err(_) => {
            let np = x.py().import("numpy")?;
            let a = np
                .call_method1("asarray", (x,))
                .map_err(|e| value_error(format!("{name}: cannot be read as a numpy array ({e})")))?;
            a.cast_into::<PyUntypedArray>()
                .map_err(|_| value_error(format!("{name}: numpy.asarray did not give an array")))?
        }
    };
    let dt = arr.dtype();
    if !kinds.contains(&dt.kind()) {
        return Err(value_error(format!("{name} must be {what}, found dtype {}", dt.str()?)));
    }
    Ok(arr)
}

fn check_ndim(name: &str, shape: &[usize], ndim: usize, dims: &str) -> PyResult<()> {
    if shape.len() != ndim {
        return Err(value_error(format!(
            "{name}: expected {ndim} dimension{} {dims}, found shape {}",
            if ndim == 1 { "" } else { "s" },
            py_shape(shape)
        )));
    }
    Ok(())
}

/// A float input as a C-contiguous float32 array: the caller's own array when it already is one
/// (read in place), else numpy's float32 copy. With `ndim`, the rank is checked (`dims` names the
/// axes in the message).
fn f32_input<'py>(
    x: &Bound<'py, PyAny>,
    name: &str,
    ndim: Option<(usize, &str)>,
) -> PyResult<PyReadonlyArrayDyn<'py, f32>> {
    let arr = match x.cast::<PyArrayDyn<f32>>() {
        Ok(a) if a.is_c_contiguous() => a.clone(),
        _ => contiguous_as::<f32>(as_ndarray(x, name, b"f", "a float array")?.as_any())?,
    };
    if let Some((n, dims)) = ndim {
        check_ndim(name, arr.shape(), n, dims)?;
    }
    arr.try_readonly().map_err(|e| value_error(format!("{name}: {e}")))
}

/// An integer or boolean input as i64 values (these inputs are small: ids and masks), C order.
fn int_input<'py>(
    x: &Bound<'py, PyAny>,
    name: &str,
    kinds: &[u8],
    what: &str,
    ndim: usize,
    dims: &str,
) -> PyResult<(Vec<i64>, Vec<usize>)> {
    let arr = match x.cast::<PyArrayDyn<i64>>() {
        Ok(a) if a.is_c_contiguous() => a.clone(),
        _ => contiguous_as::<i64>(as_ndarray(x, name, kinds, what)?.as_any())?,
    };
    check_ndim(name, arr.shape(), ndim, dims)?;
    let shape = arr.shape().to_vec();
    let r = arr.try_readonly().map_err(|e| value_error(format!("{name}: {e}")))?;
    let v = r.as_slice().map_err(|e| value_error(format!("{name}: {e}")))?.to_vec();
    Ok((v, shape))
}

fn slice<'a>(a: &'a PyReadonlyArrayDyn<'_, f32>, name: &str) -> PyResult<&'a [f32]> {
    a.as_slice().map_err(|e| value_error(format!("{name}: {e}")))
}

/// A Python integer argument that must be ≥ 0 (pyo3's own conversion would raise OverflowError).
fn non_negative(x: Option<i128>, name: &str, max: u128) -> PyResult<Option<u128>> {
    match x {
        None => Ok(None),
        Some(v) if v >= 0 && (v as u128) <= max => Ok(Some(v as u128)),
        Some(v) => Err(value_error(format!("{name} must be a non-negative integer ≤ {max}, found {v}"))),
    }
}

/// Nanoseconds since the first call that asked (one origin for every policy in the process).
fn now_ns() -> u64 {
    static ORIGIN: OnceLock<Instant> = OnceLock::new();
    ORIGIN.get_or_init(Instant::now).elapsed().as_nanos() as u64
}

/// What the last `sample` call saw, for tests and debugging (`Policy._debug_last_call`).
#[derive(Debug, Clone, Copy, Default)]
struct CallRecord {
    /// Addresses of the float data the engine read.
    vl_embeds: usize,
    state: usize,
    vl_embeds_uncond: usize,
    /// When the call began (arguments parsed by pyo3), when the engine's sample began and ended
    /// (GIL released), when the GIL was held again, and when the result array was made
    /// ([`now_ns`]).
    call_ns: u64,
    enter_ns: u64,
    exit_ns: u64,
    attached_ns: u64,
    return_ns: u64,
}

/// A loaded action-head policy.
///
/// ``acg.Policy(model_dir, device="cpu", precision="f32")`` loads a checkpoint folder
/// (``config.json`` + ``model.safetensors`` or shards; only the action head's tensors are read).
///
/// ``device``: ``"cpu"``, ``"gpu"`` (a wgpu adapter; ``RuntimeError`` when none is usable) or
/// ``"auto"`` (a hardware GPU when usable, else the CPU, with a ``RuntimeWarning`` saying why).
/// ``precision``: ``"f32"`` (both backends), ``"f16"`` (GPU weight storage) or ``"bf16"`` (CPU
/// weights in bf16 through the AMX / AVX512-BF16 kernels); products accumulate in f32. With
/// ``device="auto"`` either 16-bit name picks the running backend's 16-bit format.
///
/// Thread safety: ``sample`` releases the GIL, so policies in different threads run in parallel;
/// calls on one policy from several threads are serialised by a lock.
#[pyclass(module = "acg", name = "Policy", frozen)]
struct PyPolicy {
    inner: Mutex<Inner>,
    /// Why the folder is not a whole saved policy (`select_action` says it), when it is not.
    not_whole: Option<String>,
    /// The whole policy's cameras and robot action width (`config`).
    whole: Option<(Vec<String>, usize)>,
    last_timings: Mutex<Option<ChunkTimings>>,
    info: ModelInfo,
    /// (vl_width, max_state_dim, hidden_size, embedding_dim) of a GR00T head.
    dims: Option<(usize, usize, usize, usize)>,
    device: String,
    last_call: Mutex<Option<CallRecord>>,
}

/// The action head alone, or the whole saved policy (which holds its head).
// One per Python object: the size difference is irrelevant.
#[allow(clippy::large_enum_variant)]
enum Inner {
    Head(AnyPolicy),
    Whole(VlaPolicy),
}

impl Inner {
    fn policy(&mut self) -> &mut AnyPolicy {
        match self {
            Inner::Head(p) => p,
            Inner::Whole(v) => v.policy_mut(),
        }
    }
}

#[pymethods]
impl PyPolicy {
    #[new]
    #[pyo3(signature = (model_dir, device = "cpu", precision = "f32", *, tokenizer = None))]
    fn new(
        py: Python<'_>,
        model_dir: PathBuf,
        device: &str,
        precision: &str,
        tokenizer: Option<PathBuf>,
    ) -> PyResult<Self> {
        let d = parse_device(device, precision).map_err(to_py)?;
        // A LeRobot saved policy (SmolVLA, π0, π0.5 with its VLM, processor files, tokenizer) is
        // loaded whole, for select_action; anything else as its action head alone, unless a
        // tokenizer was given (the caller asked for the whole policy).
        let (inner, note, not_whole) = py
            .detach(|| match VlaCheckpoint::open(&model_dir, tokenizer.as_deref()) {
                Ok(ck) => ck.load(&d).map(|v| {
                    let note = v.device_note().map(str::to_string);
                    (Inner::Whole(v), note, None)
                }),
                Err(e) if tokenizer.is_some() => Err(e),
                Err(why) => AnyPolicy::open_with(&model_dir, d.choice, &d.gpu, &d.cpu)
                    .map(|(p, note)| (Inner::Head(p), note, Some(why.to_string().replace('\n', " ")))),
            })
            .map_err(to_py)?;
        if let Some(n) = note {
            let msg = std::ffi::CString::new(n.replace('\0', " "))?;
            PyErr::warn(py, py.get_type::<PyRuntimeWarning>().as_any(), &msg, 1)?;
        }
        let (head, whole) = match &inner {
            Inner::Head(p) => (p, None),
            Inner::Whole(v) => {
                let cams = v.pipeline().camera_set.names().into_iter().map(String::from).collect();
                (v.policy(), Some((cams, v.action_dim())))
            }
        };
        let info = head.info().clone();
        let dims =
            head.config().map(|c| (c.vl_width(), c.state_width(), c.hidden_size, c.input_embedding_dim));
        let device = head.device_name();
        Ok(PyPolicy {
            inner: Mutex::new(inner),
            not_whole,
            whole,
            last_timings: Mutex::new(None),
            info,
            dims,
            device,
            last_call: Mutex::new(None),
        })
    }

    /// Samples one action chunk per observation; returns a float32 array ``[B, T, A]``.
    ///
    /// Inputs (numpy arrays or anything ``numpy.asarray`` reads, e.g. torch CPU tensors):
    ///
    /// - ``vl_embeds``: float ``[B, S, D]``, the backbone's tokens (D = ``config["vl_width"]``).
    /// - ``state``: float ``[B, state_dim]``, state_dim ≤ ``config["max_state_dim"]`` (zero-padded).
    /// - ``embodiment_id``: integer ``[B]``.
    /// - ``noise``: float ``[B, T, A]`` initial actions (``[n·B, T, A]``, draw-major, for
    ///   ``ensemble``); default: standard normal noise from ``seed`` (default 0, as the CLI: the
    ///   same seed gives the same actions, so pass a new seed per call for fresh noise).
    /// - ``vl_embeds_uncond``: float ``[B, S', D]``, the tokens of an empty instruction (``cfg``).
    /// - ``vl_attention_mask``: bool/int ``[B, S]``, non-zero = a real token. GR00T-N1 heads attend
    ///   to every token: a mask marking padding is refused there.
    /// - ``image_mask``: bool/int ``[B, S]``, non-zero = an image token (GR00T-N1.6/N1.7 heads,
    ///   which require both masks).
    /// - ``vl_attention_mask_uncond``, ``image_mask_uncond``: the same ``[B, S']`` for
    ///   ``vl_embeds_uncond`` (required with it by GR00T-N1.6/N1.7).
    ///
    /// C-contiguous float32 arrays are read in place, without a copy; other float arrays are
    /// converted once; integer, bool or complex arrays are refused for float inputs.
    ///
    /// Guidance (the CLI's ``--guidance`` names and defaults): ``"vanilla"``, ``"acg"``,
    /// ``"incoherent"``, ``"acg-sequential"``, ``"cfg"``, ``"wng"``, ``"ensemble"``,
    /// ``"smooth-action"``, ``"smooth-feature"``. ``scale`` and ``blocks`` default to the
    /// checkpoint's recommended ACG settings (``config["acg_defaults"]``), else 3.0 and the
    /// model's default blocks; ``sigma`` to 1.0, ``n`` to 2, ``steps`` to the config's
    /// ``num_inference_timesteps``. A parameter the chosen guidance does not use is an error.
    ///
    /// Self-GAD: ``prior`` is the previous chunk, float ``[B, T, A]``; every Euler step is pulled
    /// toward its part not yet executed, ``prior_offset`` h actions on (default T/2), with strength
    /// ``prior_beta`` β (default 0.7). Combines with every guidance.
    ///
    /// Errors: ``ValueError`` for bad input (shapes, values, guidance, arguments), ``OSError`` for
    /// files, ``RuntimeError`` for the device; the message is the CLI's.
    #[pyo3(signature = (vl_embeds, state, embodiment_id, *, noise=None, seed=None, steps=None,
        guidance="acg", scale=None, blocks=None, sigma=None, n=None, vl_embeds_uncond=None,
        vl_attention_mask=None, image_mask=None, vl_attention_mask_uncond=None, image_mask_uncond=None,
        prior=None, prior_offset=None, prior_beta=None))]
    #[allow(clippy::too_many_arguments)]
    fn sample<'py>(
        &self,
        py: Python<'py>,
        vl_embeds: &Bound<'py, PyAny>,
        state: &Bound<'py, PyAny>,
        embodiment_id: &Bound<'py, PyAny>,
        noise: Option<&Bound<'py, PyAny>>,
        seed: Option<i128>,
        steps: Option<i128>,
        guidance: &str,
        scale: Option<f64>,
        blocks: Option<Vec<i128>>,
        sigma: Option<f64>,
        n: Option<i128>,
        vl_embeds_uncond: Option<&Bound<'py, PyAny>>,
        vl_attention_mask: Option<&Bound<'py, PyAny>>,
        image_mask: Option<&Bound<'py, PyAny>>,
        vl_attention_mask_uncond: Option<&Bound<'py, PyAny>>,
        image_mask_uncond: Option<&Bound<'py, PyAny>>,
        prior: Option<&Bound<'py, PyAny>>,
        prior_offset: Option<i128>,
        prior_beta: Option<f64>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let call_ns = now_ns();
        check_prior_args(prior, prior_offset, prior_beta)?;
        let g = resolve_guidance(&self.info, guidance, scale, blocks, sigma, n)?;
        let steps = non_negative(steps, "steps", usize::MAX as u128)?.map(|v| v as usize);
        let seed = non_negative(seed, "seed", u64::MAX as u128)?.map(|v| v as u64);

        let vl = f32_input(vl_embeds, "vl_embeds", Some((3, "[B, S, D]")))?;
        let st = f32_input(state, "state", Some((2, "[B, state_dim]")))?;
        let (ids, _) = int_input(embodiment_id, "embodiment_id", b"iu", "an integer array", 1, "[B]")?;
        let vs = vl.shape().to_vec();
        let mut obs = Observation::new(
            slice(&vl, "vl_embeds")?,
            [vs[0], vs[1], vs[2]],
            slice(&st, "state")?,
            st.shape()[1],
            ids,
        )
        .map_err(to_py)?;
        let uncond = vl_embeds_uncond
            .map(|u| f32_input(u, "vl_embeds_uncond", Some((3, "[B, S', D]"))))
            .transpose()?;
        if let Some(u) = &uncond {
            let us = u.shape();
            if us[0] != vs[0] || us[2] != vs[2] {
                return Err(value_error(format!(
                    "vl_embeds_uncond: shape {} must be [B = {}, S', D = {}]",
                    py_shape(us),
                    vs[0],
                    vs[2]
                )));
            }
            obs = obs.with_uncond(slice(u, "vl_embeds_uncond")?, us[1]).map_err(to_py)?;
        }
        let su = uncond.as_ref().map(|u| u.shape()[1]);
        for (name, m, tokens, of) in [
            ("vl_attention_mask", vl_attention_mask, Some(vs[1]), "[B, S] (of vl_embeds)"),
            ("image_mask", image_mask, Some(vs[1]), "[B, S] (of vl_embeds)"),
            ("vl_attention_mask_uncond", vl_attention_mask_uncond, su, "[B, S'] (of vl_embeds_uncond)"),
            ("image_mask_uncond", image_mask_uncond, su, "[B, S'] (of vl_embeds_uncond)"),
        ] {
            let Some(m) = m else { continue };
            let Some(tokens) = tokens else {
                return Err(value_error(format!("{name} needs vl_embeds_uncond, which was not given")));
            };
            let (v, shape) = int_input(m, name, b"biu", "a bool or integer array", 2, "[B, S]")?;
            if shape != [vs[0], tokens] {
                return Err(value_error(format!(
                    "{name}: expected shape {of} = {}, found {}",
                    py_shape(&[vs[0], tokens]),
                    py_shape(&shape)
                )));
            }
            obs = obs.with_mask(name, v.into_iter().map(|x| x != 0).collect()).map_err(to_py)?;
        }
        let noise = noise_arg(&self.info, noise, seed, &g, vs[0])?;
        let prior = prior_arg(&self.info, prior, prior_offset, prior_beta, vs[0])?;
        let opts = SampleOptions { steps, guidance: g, prior, ..Default::default() };

        let obs = &obs;
        let (result, enter_ns, exit_ns) = self.run(py, obs, &noise, &opts)?;
        let attached_ns = now_ns();
        let out = actions_array(py, result)?;
        let rec = CallRecord {
            vl_embeds: obs.vl_embeds.as_ptr() as usize,
            state: obs.state.as_ptr() as usize,
            vl_embeds_uncond: obs.vl_uncond.as_ref().map_or(0, |(u, _)| u.as_ptr() as usize),
            call_ns,
            enter_ns,
            exit_ns,
            attached_ns,
            return_ns: now_ns(),
        };
        if let Ok(mut l) = self.last_call.lock() {
            *l = Some(rec);
        }
        Ok(out)
    }

    /// One action chunk per observation for the prefix-KV experts (SmolVLA, π0, π0.5), float32
    /// ``[B, T, A]``: the observation is the VLM prefix's per-layer key/value cache as LeRobot's
    /// ``sample_actions`` holds it after its prefix pass (README, "The OBS contract for SmolVLA,
    /// π0 and π0.5").
    ///
    /// ``prefix_keys``, ``prefix_values``: float ``[L, B, P, G, d]`` (the expert's L layers, G KV
    /// heads of d dims; keys already rotated by RoPE at the prefix positions, values not);
    /// ``prefix_mask``: bool or integer ``[B, P]`` (true = a real token); ``state``: float
    /// ``[B, state_dim]`` where the model puts state in the suffix (π0), else None. For
    /// ``guidance="cfg"`` the unconditional prompt's ``prefix_keys_uncond``,
    /// ``prefix_values_uncond`` ``[L, B, P', G, d]`` and ``prefix_mask_uncond`` ``[B, P']``. Every
    /// other argument is as in ``sample``. The prefix arrays are copied once per call (the engine
    /// uploads them, zeroing padded tokens).
    #[pyo3(signature = (prefix_keys, prefix_values, prefix_mask, state=None, *, noise=None, seed=None,
        steps=None, guidance="acg", scale=None, blocks=None, sigma=None, n=None, prefix_keys_uncond=None,
        prefix_values_uncond=None, prefix_mask_uncond=None, prior=None, prior_offset=None, prior_beta=None))]
    #[allow(clippy::too_many_arguments)]
    fn sample_prefix<'py>(
        &self,
        py: Python<'py>,
        prefix_keys: &Bound<'py, PyAny>,
        prefix_values: &Bound<'py, PyAny>,
        prefix_mask: &Bound<'py, PyAny>,
        state: Option<&Bound<'py, PyAny>>,
        noise: Option<&Bound<'py, PyAny>>,
        seed: Option<i128>,
        steps: Option<i128>,
        guidance: &str,
        scale: Option<f64>,
        blocks: Option<Vec<i128>>,
        sigma: Option<f64>,
        n: Option<i128>,
        prefix_keys_uncond: Option<&Bound<'py, PyAny>>,
        prefix_values_uncond: Option<&Bound<'py, PyAny>>,
        prefix_mask_uncond: Option<&Bound<'py, PyAny>>,
        prior: Option<&Bound<'py, PyAny>>,
        prior_offset: Option<i128>,
        prior_beta: Option<f64>,
    ) -> PyResult<Bound<'py, PyAny>> {
        check_prior_args(prior, prior_offset, prior_beta)?;
        let g = resolve_guidance(&self.info, guidance, scale, blocks, sigma, n)?;
        let steps = non_negative(steps, "steps", usize::MAX as u128)?.map(|v| v as usize);
        let seed = non_negative(seed, "seed", u64::MAX as u128)?.map(|v| v as u64);
        let (k, v, shape, m) = prefix_arrays(prefix_keys, prefix_values, prefix_mask, "")?;
        let batch = shape[1];
        let mut obs = Observation::from_prefix(k, v, shape, m).map_err(to_py)?;
        if let Some(st) = state {
            let st = f32_input(st, "state", Some((2, "[B, state_dim]")))?;
            obs = obs.with_state(slice(&st, "state")?.to_vec(), st.shape()[1]).map_err(to_py)?;
        }
        match (prefix_keys_uncond, prefix_values_uncond, prefix_mask_uncond) {
            (None, None, None) => {}
            (Some(k), Some(v), Some(m)) => {
                let (k, v, shape, m) = prefix_arrays(k, v, m, "_uncond")?;
                obs = obs.with_prefix_uncond(k, v, shape, m).map_err(to_py)?;
            }
            _ => return Err(value_error(
                "give all three of prefix_keys_uncond, prefix_values_uncond and prefix_mask_uncond, or none"
                    .into(),
            )),
        }
        let noise = noise_arg(&self.info, noise, seed, &g, batch)?;
        let prior = prior_arg(&self.info, prior, prior_offset, prior_beta, batch)?;
        let opts = SampleOptions { steps, guidance: g, prior, ..Default::default() };
        let (result, ..) = self.run(py, &obs, &noise, &opts)?;
        actions_array(py, result)
    }

    /// One action chunk per observation from the whole saved policy (SmolVLA, π0, π0.5: a LeRobot
    /// ``save_pretrained`` folder with its VLM, processor files and ``tokenizer.json``), as LeRobot's
    /// ``select_action`` path computes it — preprocessor, VLM prefix, the expert's sampling with
    /// any guidance, postprocessor: float32 ``[B, T, A_out]`` in robot units (the whole chunk that
    /// ``select_action`` queues; A_out = ``config["robot_action_dim"]``).
    ///
    /// - ``images``: ``{name: array}``, one per camera (``name`` as in ``observation.images.name``
    ///   of the config's ``input_features``; ``config["cameras"]`` lists them): uint8 HWC
    ///   ``[H, W, 3]`` (a camera frame) or float CHW ``[3, H, W]`` in [0, 1] (what LeRobot's
    ///   preprocessor takes), or batched ``[B, …]``. A camera left out is an empty camera, as
    ///   upstream.
    /// - ``task``: the instruction, a string (every item) or a list of B strings; or give your own
    ///   ``tokens`` (integer ``[B, L]``) and ``token_mask`` (bool/int ``[B, L]``) instead.
    /// - ``state``: float ``[state_dim]`` or ``[B, state_dim]`` in robot units.
    /// - ``image_padding``: optional ``{name: bool [B]}`` (SmolVLA: false = that item has no image).
    /// - ``noise``: float ``[B, T, max_action_dim]`` (the draw LeRobot's ``sample_actions`` makes),
    ///   or ``seed`` (default 0); ``steps``, ``guidance``, ``scale``, ``blocks``, ``sigma``, ``n`` as in
    ///   ``sample`` (``cfg`` and a prior are not available here).
    /// - ``truncate_task``: cut a task longer than the tokenizer's max length as LeRobot does
    ///   (default: ``ValueError``).
    ///
    /// ``last_timings()`` then says where the chunk's time went. The GIL is released while it runs.
    #[pyo3(signature = (images, task=None, state=None, *, tokens=None, token_mask=None, image_padding=None,
        noise=None, seed=None, steps=None, guidance="acg", scale=None, blocks=None, sigma=None, n=None,
        truncate_task=false))]
    #[allow(clippy::too_many_arguments)]
    fn select_action<'py>(
        &self,
        py: Python<'py>,
        images: &Bound<'py, PyDict>,
        task: Option<&Bound<'py, PyAny>>,
        state: Option<&Bound<'py, PyAny>>,
        tokens: Option<&Bound<'py, PyAny>>,
        token_mask: Option<&Bound<'py, PyAny>>,
        image_padding: Option<&Bound<'py, PyDict>>,
        noise: Option<&Bound<'py, PyAny>>,
        seed: Option<i128>,
        steps: Option<i128>,
        guidance: &str,
        scale: Option<f64>,
        blocks: Option<Vec<i128>>,
        sigma: Option<f64>,
        n: Option<i128>,
        truncate_task: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        if let Some(why) = &self.not_whole {
            return Err(value_error(format!(
                "select_action needs a whole saved policy (SmolVLA, π0, π0.5 with its VLM, processor files and tokenizer), and this folder is not one: {why}"
            )));
        }
        let g = resolve_guidance(&self.info, guidance, scale, blocks, sigma, n)?;
        let steps = non_negative(steps, "steps", usize::MAX as u128)?.map(|v| v as usize);
        let seed = non_negative(seed, "seed", u64::MAX as u128)?.map(|v| v as u64);
        // The batch: from batched images or a 2-D state (they must agree), else 1.
        let mut batch: Option<(usize, String)> = None;
        let mut agree = |b: usize, what: &str| -> PyResult<()> {
            match &batch {
                Some((want, first)) if *want != b => {
                    Err(value_error(format!("{what} has batch {b}, but {first} has {want}")))
                }
                Some(_) => Ok(()),
                None => {
                    batch = Some((b, what.to_string()));
                    Ok(())
                }
            }
        };
        let mut cams: Vec<(String, Vec<Image<'static>>)> = Vec::new();
        for (k, v) in images.iter() {
            let name: String =
                k.extract().map_err(|_| value_error("images: keys must be camera names (str)".into()))?;
            let what = format!("images[{name:?}]");
            let arr = as_ndarray(&v, &what, b"uf", "uint8 HWC [H, W, 3] or float CHW [3, H, W]")?;
            let frames = if arr.dtype().kind() == b'u' {
                if arr.dtype().itemsize() != 1 {
                    return Err(value_error(format!(
                        "{what}: integer images must be uint8, found dtype {}",
                        arr.dtype().str()?
                    )));
                }
                let a = contiguous_as::<u8>(arr.as_any())?;
                let shape = a.shape().to_vec();
                let (b, h, w) = match shape[..] {
                    [h, w, 3] => (None, h, w),
                    [b, h, w, 3] => (Some(b), h, w),
                    _ => {
                        return Err(value_error(format!(
                            "{what}: uint8 images are HWC [H, W, 3] or [B, H, W, 3], found shape {}",
                            py_shape(&shape)
                        )))
                    }
                };
                let r = a.try_readonly().map_err(|e| value_error(format!("{what}: {e}")))?;
                let data = r.as_slice().map_err(|e| value_error(format!("{what}: {e}")))?;
                let per = h * w * 3;
                let count = b.unwrap_or(1);
                if let Some(b) = b {
                    agree(b, &what)?;
                }
                (0..count)
                    .map(|i| {
                        Image::u8_hwc(
                            data[i * per..(i + 1) * per].to_vec(),
                            h,
                            w,
                            &format!("camera `{name}`"),
                        )
                    })
                    .collect::<crate::Result<Vec<_>>>()
                    .map_err(to_py)?
            } else {
                let a = f32_input(&v, &what, None)?;
                let shape = a.shape().to_vec();
                let (b, h, w) = match shape[..] {
                    [3, h, w] => (None, h, w),
                    [b, 3, h, w] => (Some(b), h, w),
                    _ => {
                        return Err(value_error(format!(
                        "{what}: float images are CHW [3, H, W] or [B, 3, H, W] in [0, 1], found shape {}",
                        py_shape(&shape)
                    )))
                    }
                };
                let data = slice(&a, &what)?;
                let per = 3 * h * w;
                let count = b.unwrap_or(1);
                if let Some(b) = b {
                    agree(b, &what)?;
                }
                (0..count)
                    .map(|i| {
                        Image::f32_chw(
                            data[i * per..(i + 1) * per].to_vec(),
                            h,
                            w,
                            &format!("camera `{name}`"),
                        )
                    })
                    .collect::<crate::Result<Vec<_>>>()
                    .map_err(to_py)?
            };
            cams.push((name, frames));
        }
        let state = match state {
            None => None,
            Some(x) => {
                let a = f32_input(x, "state", None)?;
                match a.shape() {
                    [_] => {}
                    [b, _] => agree(*b, "state")?,
                    s => {
                        return Err(value_error(format!(
                            "state: expected [state_dim] or [B, state_dim], found shape {}",
                            py_shape(s)
                        )))
                    }
                }
                Some(slice(&a, "state")?.to_vec())
            }
        };
        let task = match (task, tokens, token_mask) {
            (Some(_), Some(_), _) | (Some(_), _, Some(_)) => {
                return Err(value_error("give task or tokens + token_mask, not both".into()))
            }
            (Some(t), None, None) => {
                if let Ok(one) = t.extract::<String>() {
                    Task::Text(vec![one])
                } else {
                    let list: Vec<String> = t
                        .extract()
                        .map_err(|_| value_error("task: expected a string or a list of strings".into()))?;
                    agree(list.len(), "task")?;
                    Task::Text(list)
                }
            }
            (None, Some(ids), Some(mask)) => {
                let (ids, shape) = int_input(ids, "tokens", b"iu", "an integer array", 2, "[B, L]")?;
                let (m, ms) = int_input(mask, "token_mask", b"biu", "a bool or integer array", 2, "[B, L]")?;
                if ms != shape {
                    return Err(value_error(format!(
                        "token_mask: shape {} must equal the shape of tokens, {}",
                        py_shape(&ms),
                        py_shape(&shape)
                    )));
                }
                agree(shape[0], "tokens")?;
                Task::Tokens { ids, mask: m.into_iter().map(|x| x != 0).collect(), len: shape[1] }
            }
            (None, None, None) => {
                return Err(value_error("no task: give task=\"…\" (or tokens and token_mask)".into()))
            }
            _ => return Err(value_error("tokens and token_mask go together".into())),
        };
        let b = batch.as_ref().map_or(1, |x| x.0);
        let task = match task {
            Task::Text(t) if t.len() == 1 && b > 1 => Task::Text(vec![t[0].clone(); b]),
            t => t,
        };
        let mut padding: Vec<(String, Vec<bool>)> = Vec::new();
        if let Some(pd) = image_padding {
            for (k, v) in pd.iter() {
                let name: String = k
                    .extract()
                    .map_err(|_| value_error("image_padding: keys must be camera names".into()))?;
                let (m, _) =
                    int_input(&v, &format!("image_padding[{name:?}]"), b"biu", "a bool array", 1, "[B]")?;
                padding.push((name, m.into_iter().map(|x| x != 0).collect()));
            }
        }
        let mut cameras = Vec::new();
        for (name, frames) in cams {
            let pad = padding.iter().position(|(n, _)| *n == name).map(|i| padding.remove(i).1);
            cameras.push(CameraFrames { name, frames, padding: pad });
        }
        if let Some((name, _)) = padding.first() {
            return Err(value_error(format!("image_padding[{name:?}]: no image of that camera was given")));
        }
        let obs = RawObservation { batch: b, cameras, task, state };
        let noise = noise_arg(&self.info, noise, seed, &g, b)?;
        let opts = SampleOptions { steps, guidance: g, ..Default::default() };
        let chunk = py.detach(|| {
            let mut p = self.inner.lock().map_err(|_| {
                PyRuntimeError::new_err(
                    "this policy hit an internal error in an earlier call and cannot be used: load it again",
                )
            })?;
            let Inner::Whole(v) = &mut *p else {
                return Err(PyRuntimeError::new_err("internal: not a whole policy"));
            };
            v.pipeline_mut().overflow = if truncate_task { Overflow::Truncate } else { Overflow::Refuse };
            v.select_action(&obs, &noise, &opts).map_err(to_py)
        })?;
        if let Ok(mut l) = self.last_timings.lock() {
            *l = Some(chunk.timings);
        }
        actions_array(py, chunk.actions)
    }

    /// Where the last ``select_action`` chunk's time went, in milliseconds of wall clock, or None
    /// before the first: ``prepare_ms`` (the input pipeline on the host), ``prefix_ms`` (the VLM
    /// prefix), ``loop_ms`` (the expert's sampling loop with its guidance), ``post_ms``
    /// (un-normalising), ``total_ms`` (their sum), and ``prefix_stages`` (``host_ms``,
    /// ``vision_ms``, ``connector_ms``, ``lm_ms``, ``readback_ms``; on a GPU the device time is
    /// all in ``readback_ms``).
    fn last_timings<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(t) = self.last_timings.lock().ok().and_then(|l| *l) else { return Ok(None) };
        let d = PyDict::new(py);
        d.set_item("prepare_ms", t.prepare_ms)?;
        d.set_item("prefix_ms", t.prefix_ms)?;
        d.set_item("loop_ms", t.loop_ms)?;
        d.set_item("post_ms", t.post_ms)?;
        d.set_item("total_ms", t.total_ms)?;
        let s = PyDict::new(py);
        let p = t.prefix_stages;
        s.set_item("host_ms", p.host_ms)?;
        s.set_item("vision_ms", p.vision_ms)?;
        s.set_item("connector_ms", p.connector_ms)?;
        s.set_item("lm_ms", p.lm_ms)?;
        s.set_item("readback_ms", p.readback_ms)?;
        d.set_item("prefix_stages", s)?;
        Ok(Some(d))
    }

    /// The model: ``variant``, ``family``, the dimensions (``horizon`` T, ``action_dim`` A,
    /// ``max_state_dim``, ``vl_width`` D, ``hidden_size``, ``embedding_dim``), ``default_steps``,
    /// ``num_embodiments``, ``num_blocks``, ``self_attention_blocks`` (the blocks ACG may perturb),
    /// ``recommended_acg`` (the checkpoint's ``{"scale", "blocks"}`` or None) and ``acg_defaults``
    /// (what ``sample`` uses when given no scale/blocks), ``device``.
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let i = &self.info;
        let d = PyDict::new(py);
        d.set_item("family", "gr00t")?;
        d.set_item("variant", &i.variant)?;
        d.set_item("horizon", i.horizon)?;
        d.set_item("action_dim", i.action_dim)?;
        if let Some((vl, state, hidden, emb)) = self.dims {
            d.set_item("max_state_dim", state)?;
            d.set_item("vl_width", vl)?;
            d.set_item("hidden_size", hidden)?;
            d.set_item("embedding_dim", emb)?;
        }
        d.set_item("default_steps", i.default_steps)?;
        d.set_item("num_embodiments", i.num_embodiments)?;
        d.set_item("num_blocks", i.num_blocks)?;
        d.set_item("self_attention_blocks", PyList::new(py, &i.self_attention_blocks)?)?;
        let rec = match i.recommended_scale {
            Some(s) => {
                let r = PyDict::new(py);
                r.set_item("scale", s)?;
                r.set_item("blocks", PyList::new(py, &i.default_acg_blocks)?)?;
                r.into_any()
            }
            None => py.None().into_bound(py),
        };
        d.set_item("recommended_acg", rec)?;
        let def = PyDict::new(py);
        def.set_item("scale", i.recommended_scale.unwrap_or(DEFAULT_SCALE))?;
        def.set_item("blocks", PyList::new(py, &i.default_acg_blocks)?)?;
        d.set_item("acg_defaults", def)?;
        d.set_item("device", &self.device)?;
        // The whole saved policy (select_action): its cameras and the actions' robot width.
        d.set_item("end_to_end", self.whole.is_some())?;
        if let Some((cams, a)) = &self.whole {
            d.set_item("cameras", PyList::new(py, cams)?)?;
            d.set_item("robot_action_dim", *a)?;
        }
        Ok(d)
    }

    /// The device the policy runs on (e.g. ``"cpu (2 threads)"`` or the GPU adapter's name).
    #[getter]
    fn device(&self) -> &str {
        &self.device
    }

    /// Debugging aid: what the engine saw in the last ``sample`` call, or None — the addresses of
    /// the float data it read (``vl_embeds``, ``state``, ``vl_embeds_uncond``; compare with
    /// ``array.ctypes.data`` to see that no copy was made) and when (nanoseconds on one monotonic
    /// clock shared by all policies of the process) the call began (``call_ns``), the engine's
    /// sampling began and ended with the GIL released (``enter_ns``, ``exit_ns``), the GIL was held
    /// again (``attached_ns``) and the result array was made (``return_ns``).
    #[getter]
    fn _debug_last_call<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyDict>>> {
        let Some(r) = self.last_call.lock().ok().and_then(|l| *l) else { return Ok(None) };
        let d = PyDict::new(py);
        d.set_item("vl_embeds", r.vl_embeds)?;
        d.set_item("state", r.state)?;
        d.set_item("vl_embeds_uncond", (r.vl_embeds_uncond != 0).then_some(r.vl_embeds_uncond))?;
        d.set_item("call_ns", r.call_ns)?;
        d.set_item("enter_ns", r.enter_ns)?;
        d.set_item("exit_ns", r.exit_ns)?;
        d.set_item("attached_ns", r.attached_ns)?;
        d.set_item("return_ns", r.return_ns)?;
        Ok(Some(d))
    }

    fn __repr__(&self) -> String {
        format!(
            "acg.Policy({}, T={}, A={}, {} steps, on {})",
            self.info.variant, self.info.horizon, self.info.action_dim, self.info.default_steps, self.device
        )
    }
}

/// Applies a per-chunk metric to a ``[T, A]`` chunk (→ float) or each chunk of ``[B, T, A]``
/// (→ float64 array ``[B]``).
impl PyPolicy {
    /// Samples with the GIL released; returns the actions and when the engine was entered and left.
    fn run(
        &self,
        py: Python<'_>,
        obs: &Observation,
        noise: &Noise,
        opts: &SampleOptions,
    ) -> PyResult<(Actions, u64, u64)> {
        py.detach(|| {
            let mut p = self.inner.lock().map_err(|_| {
                PyRuntimeError::new_err(
                    "this policy hit an internal error in an earlier call and cannot be used: load it again",
                )
            })?;
            let enter_ns = now_ns();
            let r = p.policy().sample(obs, noise, opts);
            let exit_ns = now_ns();
            r.map(|a| (a, enter_ns, exit_ns)).map_err(to_py)
        })
    }
}

/// The actions as a numpy float32 array `[B, T, A]` (the vector is moved, not copied).
fn actions_array(py: Python<'_>, a: Actions) -> PyResult<Bound<'_, PyAny>> {
    let shape = (a.batch, a.horizon, a.dim);
    Ok(numpy::ndarray::Array3::from_shape_vec(shape, a.data)
        .map_err(|e| PyRuntimeError::new_err(format!("internal: actions shape: {e}")))?
        .into_pyarray(py)
        .into_any())
}

/// The guidance of `sample`'s keyword arguments, defaults resolved as the CLI does.
fn resolve_guidance(
    info: &ModelInfo,
    guidance: &str,
    scale: Option<f64>,
    blocks: Option<Vec<i128>>,
    sigma: Option<f64>,
    n: Option<i128>,
) -> PyResult<Guidance> {
    let kind: GuidanceKind = guidance.parse().map_err(to_py)?;
    let blocks = blocks
        .map(|b| {
            b.into_iter()
                .map(|x| {
                    usize::try_from(x).map_err(|_| {
                        value_error(format!("perturbed block {x} is not a non-negative integer"))
                    })
                })
                .collect::<PyResult<Vec<usize>>>()
        })
        .transpose()?;
    let params = GuidanceParams {
        scale: scale.map(|s| s as f32),
        blocks,
        sigma: sigma.map(|s| s as f32),
        n: non_negative(n, "n", usize::MAX as u128)?.map(|v| v as usize),
    };
    Guidance::resolve(kind, &params, info).map_err(to_py)
}

fn check_prior_args(
    prior: Option<&Bound<'_, PyAny>>,
    offset: Option<i128>,
    beta: Option<f64>,
) -> PyResult<()> {
    if prior.is_none() && (offset.is_some() || beta.is_some()) {
        return Err(value_error("prior_offset and prior_beta need a prior (the previous chunk)".into()));
    }
    Ok(())
}

/// The initial noise: given (`[n·B, T, A]` for the ensemble, else `[B, T, A]`; copied, being the
/// integration's own state) or drawn from `seed` (default 0, as in the CLI).
fn noise_arg(
    info: &ModelInfo,
    noise: Option<&Bound<'_, PyAny>>,
    seed: Option<u64>,
    g: &Guidance,
    batch: usize,
) -> PyResult<Noise> {
    match (noise, seed) {
        (Some(_), Some(_)) => Err(value_error("give noise or seed, not both".into())),
        (Some(x), None) => {
            let a = f32_input(x, "noise", Some((3, "[B, T, A]")))?;
            let draws = if g.kind == GuidanceKind::Ensemble { g.n } else { 1 };
            let want = [draws * batch, info.horizon, info.action_dim];
            if a.shape() != want {
                return Err(value_error(format!(
                    "noise: shape {} does not fit the observation batch and model: expected {}",
                    py_shape(a.shape()),
                    py_shape(&want)
                )));
            }
            Ok(Noise::Given(slice(&a, "noise")?.to_vec()))
        }
        (None, s) => Ok(Noise::Seed(s.unwrap_or(0))),
    }
}

/// Self-GAD's prior `[B, T, A]` with its offset h and strength β.
fn prior_arg(
    info: &ModelInfo,
    prior: Option<&Bound<'_, PyAny>>,
    prior_offset: Option<i128>,
    prior_beta: Option<f64>,
    batch: usize,
) -> PyResult<Option<Prior>> {
    let Some(x) = prior else { return Ok(None) };
    let a = f32_input(x, "prior", Some((3, "[B, T, A]")))?;
    let want = [batch, info.horizon, info.action_dim];
    if a.shape() != want {
        return Err(value_error(format!(
            "prior: shape {} must be the previous chunk [B, T, A] = {}",
            py_shape(a.shape()),
            py_shape(&want)
        )));
    }
    let mut p = Prior::new(slice(&a, "prior")?.to_vec(), info.horizon);
    if let Some(h) = non_negative(prior_offset, "prior_offset", usize::MAX as u128)? {
        p.offset = h as usize;
    }
    if let Some(b) = prior_beta {
        p.beta = b as f32;
    }
    Ok(Some(p))
}

/// A prefix set's keys, values, `[L, B, P, G, d]` and mask, as `Observation::from_prefix` takes them.
type PrefixParts = (Vec<f32>, Vec<f32>, [usize; 5], Vec<bool>);

/// One prefix set (`suffix` "" or "_uncond"): keys and values float `[L, B, P, G, d]` of one
/// shape, the mask `[B, P]`.
fn prefix_arrays(
    keys: &Bound<'_, PyAny>,
    values: &Bound<'_, PyAny>,
    mask: &Bound<'_, PyAny>,
    suffix: &str,
) -> PyResult<PrefixParts> {
    let (kn, vn, mn) =
        (format!("prefix_keys{suffix}"), format!("prefix_values{suffix}"), format!("prefix_mask{suffix}"));
    let k = f32_input(keys, &kn, Some((5, "[L, B, P, G, d]")))?;
    let v = f32_input(values, &vn, Some((5, "[L, B, P, G, d]")))?;
    if v.shape() != k.shape() {
        return Err(value_error(format!(
            "{vn}: shape {} must equal the shape of {kn}, {}",
            py_shape(v.shape()),
            py_shape(k.shape())
        )));
    }
    let ks = k.shape();
    let shape = [ks[0], ks[1], ks[2], ks[3], ks[4]];
    let (m, ms) = int_input(mask, &mn, b"biu", "a bool or integer array", 2, "[B, P]")?;
    if ms != [shape[1], shape[2]] {
        return Err(value_error(format!(
            "{mn}: expected shape [B, P] = {} (of {kn}), found {}",
            py_shape(&[shape[1], shape[2]]),
            py_shape(&ms)
        )));
    }
    Ok((slice(&k, &kn)?.to_vec(), slice(&v, &vn)?.to_vec(), shape, m.into_iter().map(|x| x != 0).collect()))
}

fn per_chunk<'py>(
    actions: &Bound<'py, PyAny>,
    dt: f64,
    f: fn(&[f32], usize, f64) -> crate::Result<f64>,
) -> PyResult<Bound<'py, PyAny>> {
    let py = actions.py();
    let a = f32_input(actions, "actions", None)?;
    if !matches!(a.shape().len(), 2 | 3) {
        return Err(value_error(format!(
            "actions: expected a chunk [T, A] or a batch of chunks [B, T, A], found shape {}",
            py_shape(a.shape())
        )));
    }
    let data = slice(&a, "actions")?;
    match *a.shape() {
        [_, dim] => Ok(f(data, dim, dt).map_err(to_py)?.into_pyobject(py)?.into_any()),
        [b, t, dim] => {
            let per = t * dim;
            let v = (0..b)
                .map(|i| f(&data[i * per..(i + 1) * per], dim, dt))
                .collect::<crate::Result<Vec<f64>>>()
                .map_err(to_py)?;
            Ok(PyArray1::from_vec(py, v).into_any())
        }
        _ => unreachable!("rank checked above"),
    }
}

/// RMS jerk ``sqrt(1/(T−3) Σ_t ‖Δ³a_t / dt³‖²)`` of each chunk: a ``[T, A]`` chunk gives a float, a
/// ``[B, T, A]`` batch a float64 array ``[B]`` (one value per chunk). ``dt`` is the control period
/// in seconds (1.0: per control step). Needs T ≥ 4.
#[pyfunction]
#[pyo3(signature = (actions, dt = 1.0))]
fn jerk_rms<'py>(actions: &Bound<'py, PyAny>, dt: f64) -> PyResult<Bound<'py, PyAny>> {
    per_chunk(actions, dt, crate::metrics::jerk_rms)
}

/// Action total variation ``1/(A(T−1)) Σ_t Σ_j |a_{t+1,j} − a_{t,j}| / dt`` of each chunk: a
/// ``[T, A]`` chunk gives a float, a ``[B, T, A]`` batch a float64 array ``[B]`` (one value per
/// chunk). ``dt`` is the control period in seconds (1.0: per control step). Needs T ≥ 2.
#[pyfunction]
#[pyo3(signature = (actions, dt = 1.0))]
fn atv<'py>(actions: &Bound<'py, PyAny>, dt: f64) -> PyResult<Bound<'py, PyAny>> {
    per_chunk(actions, dt, crate::metrics::atv)
}

#[pymodule]
fn _acg(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyPolicy>()?;
    m.add_function(wrap_pyfunction!(jerk_rms, m)?)?;
    m.add_function(wrap_pyfunction!(atv, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("GUIDANCE_KINDS", GuidanceKind::ALL.map(|k| k.name()).to_vec())?;
    Ok(())
}
