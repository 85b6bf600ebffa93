//! Device setup: the options, picking the adapter, opening the device with the adapter's own limits,
//! and the error plumbing (error scopes, and the first error the device reported).

use std::sync::{Arc, Mutex};

use crate::error::{Error, Result};

/// How the DiT's weights are stored on the device (activations and accumulation stay f32).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    #[default]
    F32,
    /// Half the weight bytes to stream; needs the adapter's SHADER_F16.
    F16,
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::F32 => "f32",
            Precision::F16 => "f16",
        })
    }
}

impl std::str::FromStr for Precision {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "f32" | "fp32" | "float32" => Ok(Precision::F32),
            "f16" | "fp16" | "float16" | "half" => Ok(Precision::F16),
            _ => Err(Error::InvalidArgument(format!("unknown precision `{s}`: expected f32 or f16"))),
        }
    }
}

#[derive(Debug, Clone, Default)]
pub struct GpuOptions {
    /// Weight storage precision.
    pub precision: Precision,
    /// Use the first adapter whose name contains this (case-insensitive); `None` reads
    /// `WGPU_ADAPTER_NAME`, and without it takes wgpu's default (high-performance) adapter.
    pub adapter: Option<String>,
}

/// An open device and its queue, with the first error it reported.
///
/// Errors (validation, out of memory, device loss) cannot be returned from the op methods, so they
/// are recorded here and returned by the next call that can fail; once the device is lost or an
/// error was seen, every later call fails with it.
pub struct Device {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    /// First error seen (recorded by ops, the uncaptured-error handler or the device-lost callback).
    failure: Arc<Mutex<Option<Failure>>>,
}

/// A recorded error: the GPU's, or an op's failed argument check (a bug of ours, not the device's).
enum Failure {
    Gpu(String),
    Internal(String),
}

/// Runs `f` inside validation, out-of-memory and internal error scopes and returns what they caught.
pub fn scoped<T>(device: &wgpu::Device, f: impl FnOnce() -> T) -> (T, Option<String>) {
    let internal = device.push_error_scope(wgpu::ErrorFilter::Internal);
    let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let value = f();
    let errs = [
        pollster::block_on(validation.pop()),
        pollster::block_on(oom.pop()),
        pollster::block_on(internal.pop()),
    ];
    let msg = errs.into_iter().flatten().next().map(|e| e.to_string());
    (value, msg)
}

async fn pick_adapter(instance: &wgpu::Instance, want: Option<String>) -> Result<wgpu::Adapter> {
    let adapters = instance.enumerate_adapters(wgpu::Backends::all()).await;
    if adapters.is_empty() {
        return Err(Error::Gpu(
            "no GPU adapter found (no Vulkan, Metal or DX12 driver; WGPU_BACKEND may exclude it)".into(),
        ));
    }
    if let Some(name) = want {
        let lower = name.to_lowercase();
        let names: Vec<String> = adapters
            .iter()
            .map(|a| {
                let i = a.get_info();
                format!("{} ({:?})", i.name, i.backend)
            })
            .collect();
        return adapters.into_iter().find(|a| a.get_info().name.to_lowercase().contains(&lower)).ok_or_else(
            || {
                Error::Gpu(format!(
                    "no GPU adapter's name contains `{name}`; available: {}",
                    names.join(", ")
                ))
            },
        );
    }
    instance
        .request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::from_env()
                .unwrap_or(wgpu::PowerPreference::HighPerformance),
            ..Default::default()
        })
        .await
        .map_err(|e| Error::Gpu(format!("no usable GPU adapter: {e}")))
}

impl Device {
    /// Opens the adapter chosen by `opts` (and `WGPU_BACKEND` / `WGPU_ADAPTER_NAME`). Fails with
    /// [`Error::Gpu`] when there is no adapter, and with [`Error::Unsupported`] when f16 weights are
    /// asked of an adapter without SHADER_F16.
    pub fn open(opts: &GpuOptions) -> Result<Device> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let want = opts
            .adapter
            .clone()
            .or_else(|| std::env::var("WGPU_ADAPTER_NAME").ok())
            .filter(|s| !s.is_empty());
        let adapter = pollster::block_on(pick_adapter(&instance, want))?;
        let info = adapter.get_info();
        let f16 = opts.precision == Precision::F16;
        if f16 && !adapter.features().contains(wgpu::Features::SHADER_F16) {
            return Err(Error::Unsupported(format!(
                "f16 weights need SHADER_F16, which {} ({:?}) lacks: use f32",
                info.name, info.backend
            )));
        }
        let features = if f16 { wgpu::Features::SHADER_F16 } else { wgpu::Features::empty() };
        // The adapter's own limits: N1-2B's largest matrix binding (ff1, 38 MB in f32) fits WebGPU's
        // defaults, but a bigger head or a larger batch may not.
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("acg"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Gpu(format!("{}: cannot open the device: {e}", info.name)))?;

        let failure = Arc::new(Mutex::new(None::<Failure>));
        let f = failure.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            f.lock().unwrap().get_or_insert_with(|| Failure::Gpu(e.to_string()));
        }));
        let f = failure.clone();
        device.set_device_lost_callback(move |reason, msg| {
            f.lock().unwrap().get_or_insert_with(|| Failure::Gpu(format!("device lost ({reason:?}): {msg}")));
        });
        Ok(Device { device, queue, info, limits, failure })
    }

    /// The first recorded error, if any.
    pub fn check(&self) -> Result<()> {
        match &*self.failure.lock().unwrap() {
            Some(Failure::Gpu(e)) => Err(Error::Gpu(e.clone())),
            Some(Failure::Internal(e)) => Err(Error::Internal(e.clone())),
            None => Ok(()),
        }
    }

    /// Records an error to be returned by the next fallible call (the first one wins).
    pub fn fail(&self, msg: String) {
        self.failure.lock().unwrap().get_or_insert(Failure::Gpu(msg));
    }

    /// Records a failed argument check of an op ([`crate::backend::checks`]): a bug in acg.
    pub fn fail_internal(&self, msg: String) {
        self.failure.lock().unwrap().get_or_insert(Failure::Internal(msg));
    }

    /// Runs `f` in error scopes (see [`scoped`]).
    pub fn scoped<T>(&self, f: impl FnOnce() -> T) -> (T, Option<String>) {
        scoped(&self.device, f)
    }
}
