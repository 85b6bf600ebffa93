//! The GPU backend, on any adapter wgpu reaches (Vulkan, Metal, DX12).
//!
//! Op calls only *record*: each appends a dispatch (or a buffer copy) to the pending command list,
//! and [`Backend::read`] encodes the whole list into one command encoder, submits it once and maps
//! the requested rows back. Per-dispatch parameters live in small uniform buffers created on first
//! use and cached by their bytes, and bind groups are cached by their buffers, so in steady state a
//! chunk allocates nothing and writes only its inputs. (A command list rather than a live encoder
//! lets consecutive dispatches share one compute pass without borrowing the encoder across calls.)
//!
//! `queue.write_buffer` data lands before the next submission runs, so [`Backend::write`] first
//! submits whatever is pending: recorded work never sees data written after it was recorded.
//!
//! Errors (validation, out of memory, device loss) cannot be returned from the op methods, so they
//! are recorded and returned by the next `read`/`write`/`tensor`; once the device is lost or an
//! error was seen, every later call fails with it.

mod kernels;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use wgpu::util::DeviceExt;

use crate::backend::{
    check_linear_sizes, Activation, AttnSpec, Backend, BiasRows, Epilogue, Linear, Modulation, RowGroup,
    Tensor, WeightLayout,
};
use crate::error::{Error, Result};
use kernels::{Kernels, MatmulKey};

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

/// Kinds of compute pipeline, the key of the bind-group cache.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Kernel {
    Matmul(MatmulKey),
    Norm,
    NormInPlace,
    Attention,
    CopyWithin,
    AddBiasAct,
    Activation,
    GuidedEuler,
    AddRows,
    MixRows,
}

enum Cmd {
    Dispatch { kernel: Kernel, bind_group: wgpu::BindGroup, groups: [u32; 3] },
    Copy { src: usize, src_off: u64, dst: usize, dst_off: u64, size: u64 },
}

/// One uploaded linear: a buffer per matrix (category-specific weights are E matrices of up to
/// 19 MB each for N1-2B, together more than one binding may hold), in [`device_layout`].
struct Weights {
    mats: Vec<usize>,
    in_dim: usize,
    out_dim: usize,
    f16: bool,
}

/// Largest dimension of a dispatch grid (WebGPU's minimum `max_compute_workgroups_per_dimension`).
const MAX_GRID: u32 = 65535;

/// A 2-D grid of `n` workgroups (shaders recover the flat index and skip the overshoot).
fn grid(n: u32) -> [u32; 3] {
    if n <= MAX_GRID {
        [n.max(1), 1, 1]
    } else {
        [MAX_GRID, n.div_ceil(MAX_GRID), 1]
    }
}

fn act_id(a: Activation) -> u32 {
    match a {
        Activation::None => 0,
        Activation::GeluTanh => 1,
        Activation::Silu => 2,
        Activation::Relu => 3,
    }
}

/// The matmul's weight layout (see matmul.wgsl): K-quad-major `[K/4][N]` vec4s along K when K % 4 == 0,
/// else `[K][N]`, so that the threads of a warp, which hold consecutive output columns, read
/// consecutive addresses.
fn device_layout(m: &[f32], layout: WeightLayout, k: usize, n: usize, out: &mut Vec<f32>) {
    use rayon::prelude::*;
    out.clear();
    out.resize(k * n, 0.0);
    let at = |col: usize, kk: usize| match layout {
        WeightLayout::OutIn => m[col * k + kk],
        WeightLayout::InOut => m[kk * n + col],
    };
    if n == 0 {
        return;
    }
    let quad = if k.is_multiple_of(4) { 4 } else { 1 };
    out.par_chunks_mut(n * quad).enumerate().for_each(|(kq, row)| {
        for col in 0..n {
            for j in 0..quad {
                row[col * quad + j] = at(col, kq * quad + j);
            }
        }
    });
}

/// Buffer sizes are padded so that every binding holds at least one vec4.
fn padded(bytes: u64) -> u64 {
    bytes.max(16).div_ceil(16) * 16
}

fn u32s(v: &[u32]) -> Vec<u8> {
    bytemuck::cast_slice(v).to_vec()
}

pub struct GpuBackend {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    limits: wgpu::Limits,
    precision: Precision,
    kernels: Kernels,
    /// Every buffer: tensors, weight matrices, uniforms, the dummy table.
    bufs: Vec<wgpu::Buffer>,
    /// Tensor id → buffer index.
    tensors: Vec<usize>,
    weights: Vec<Weights>,
    params: HashMap<Vec<u8>, usize>,
    bind_groups: HashMap<(Kernel, Vec<(u32, usize)>), wgpu::BindGroup>,
    cmds: Vec<Cmd>,
    staging: Option<(wgpu::Buffer, u64)>,
    dummy: usize,
    /// First error seen (recorded by ops, the uncaptured-error handler or the device-lost callback).
    failure: Arc<Mutex<Option<String>>>,
}

/// Runs `f` inside validation, out-of-memory and internal error scopes and returns what they caught.
fn scoped<T>(device: &wgpu::Device, f: impl FnOnce() -> T) -> (T, Option<String>) {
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

impl GpuBackend {
    /// Opens the adapter chosen by `opts` (and `WGPU_BACKEND` / `WGPU_ADAPTER_NAME`) and compiles
    /// every kernel. Fails with [`Error::Gpu`] when there is no adapter, and with
    /// [`Error::Unsupported`] when f16 weights are asked of an adapter without SHADER_F16.
    pub fn new(opts: &GpuOptions) -> Result<Self> {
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

        let failure = Arc::new(Mutex::new(None::<String>));
        let f = failure.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            f.lock().unwrap().get_or_insert_with(|| e.to_string());
        }));
        let f = failure.clone();
        device.set_device_lost_callback(move |reason, msg| {
            f.lock().unwrap().get_or_insert_with(|| format!("device lost ({reason:?}): {msg}"));
        });

        let matmul_cols = match std::env::var("ACG_GPU_MATMUL_COLS") {
            Err(_) => kernels::MATMUL_COLS,
            Ok(v) => {
                v.parse().ok().filter(|c| kernels::MATMUL_COLS_CHOICES.contains(c)).ok_or_else(|| {
                    Error::InvalidArgument(format!(
                        "ACG_GPU_MATMUL_COLS={v}: expected one of {:?}",
                        kernels::MATMUL_COLS_CHOICES
                    ))
                })?
            }
        };
        let (kernels, err) = scoped(&device, || Kernels::new(&device, f16, matmul_cols));
        if let Some(e) = err {
            return Err(Error::Gpu(format!("compiling the kernels: {e}")));
        }
        let dummy = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("dummy"),
            size: 16,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        Ok(GpuBackend {
            device,
            queue,
            info,
            limits,
            precision: opts.precision,
            kernels,
            bufs: vec![dummy],
            tensors: Vec::new(),
            weights: Vec::new(),
            params: HashMap::new(),
            bind_groups: HashMap::new(),
            cmds: Vec::new(),
            staging: None,
            dummy: 0,
            failure,
        })
    }

    /// One line for `acg info` / `bench`: adapter, backend, driver and what the kernels use.
    pub fn adapter_summary(&self) -> String {
        let i = &self.info;
        let driver = match (i.driver.is_empty(), i.driver_info.is_empty()) {
            (true, _) => "unknown driver".to_string(),
            (false, true) => i.driver.clone(),
            (false, false) => format!("{} {}", i.driver, i.driver_info),
        };
        let features = match self.precision {
            Precision::F16 => "SHADER_F16",
            Precision::F32 => "none",
        };
        format!(
            "{} ({:?}, {:?}, {driver}); features used: {features}; weights {}; matmul {} columns/workgroup; \
             max storage binding {} MiB",
            i.name,
            i.backend,
            i.device_type,
            self.precision,
            self.kernels.matmul_cols,
            self.limits.max_storage_buffer_binding_size >> 20
        )
    }

    /// (buffers, bind groups) created so far: a steady-state chunk must not grow either.
    #[doc(hidden)]
    pub fn resource_counts(&self) -> (usize, usize) {
        (self.bufs.len(), self.bind_groups.len())
    }

    /// Destroys the device as a driver reset would, so tests can check that a lost device gives
    /// errors rather than panics.
    #[doc(hidden)]
    pub fn simulate_device_loss(&self) {
        self.device.destroy();
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Whether the adapter is a software rasteriser on the CPU (e.g. Mesa's llvmpipe/lavapipe): correct
    /// but far slower than the CPU backend, so `--device auto` does not pick it.
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    fn check(&self) -> Result<()> {
        match &*self.failure.lock().unwrap() {
            Some(e) => Err(Error::Gpu(e.clone())),
            None => Ok(()),
        }
    }

    fn fail(&self, msg: String) {
        self.failure.lock().unwrap().get_or_insert(msg);
    }

    fn pipeline(&self, k: Kernel) -> &wgpu::ComputePipeline {
        let ks = &self.kernels;
        match k {
            Kernel::Matmul(m) => &ks.matmul[&m],
            Kernel::Norm => &ks.norm,
            Kernel::NormInPlace => &ks.norm_inplace,
            Kernel::Attention => &ks.attention,
            Kernel::CopyWithin => &ks.copy_within,
            Kernel::AddBiasAct => &ks.add_bias_act,
            Kernel::Activation => &ks.activation,
            Kernel::GuidedEuler => &ks.guided_euler,
            Kernel::AddRows => &ks.add_rows,
            Kernel::MixRows => &ks.mix_rows,
        }
    }

    /// The uniform buffer holding `bytes`, created on first use.
    fn param(&mut self, bytes: Vec<u8>) -> usize {
        if let Some(&i) = self.params.get(&bytes) {
            return i;
        }
        let (buf, err) = scoped(&self.device, || {
            self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("params"),
                contents: &bytes,
                usage: wgpu::BufferUsages::UNIFORM,
            })
        });
        if let Some(e) = err {
            self.fail(format!("creating a parameter buffer: {e}"));
        }
        self.bufs.push(buf);
        let i = self.bufs.len() - 1;
        self.params.insert(bytes, i);
        i
    }

    /// Records one dispatch of `kernel` over `entries` (binding number, buffer index).
    fn dispatch(&mut self, kernel: Kernel, entries: Vec<(u32, usize)>, groups: [u32; 3]) {
        let key = (kernel, entries);
        let bind_group = match self.bind_groups.get(&key) {
            Some(bg) => bg.clone(),
            None => {
                let layout = self.pipeline(kernel).get_bind_group_layout(0);
                let list: Vec<wgpu::BindGroupEntry> = key
                    .1
                    .iter()
                    .map(|&(binding, b)| wgpu::BindGroupEntry {
                        binding,
                        resource: self.bufs[b].as_entire_binding(),
                    })
                    .collect();
                let (bg, err) = scoped(&self.device, || {
                    self.device.create_bind_group(&wgpu::BindGroupDescriptor {
                        label: None,
                        layout: &layout,
                        entries: &list,
                    })
                });
                if let Some(e) = err {
                    self.fail(format!("creating a bind group for {kernel:?}: {e}"));
                }
                self.bind_groups.insert(key, bg.clone());
                bg
            }
        };
        self.cmds.push(Cmd::Dispatch { kernel, bind_group, groups });
    }

    fn buf(&self, t: Tensor) -> usize {
        self.tensors[t.id]
    }

    /// Encodes the pending commands (consecutive dispatches share one compute pass).
    fn encode(&mut self) -> wgpu::CommandEncoder {
        let mut enc =
            self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("chunk") });
        let cmds = std::mem::take(&mut self.cmds);
        let mut i = 0;
        while i < cmds.len() {
            match &cmds[i] {
                Cmd::Copy { src, src_off, dst, dst_off, size } => {
                    enc.copy_buffer_to_buffer(&self.bufs[*src], *src_off, &self.bufs[*dst], *dst_off, *size);
                    i += 1;
                }
                Cmd::Dispatch { .. } => {
                    let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: None,
                        timestamp_writes: None,
                    });
                    while let Some(Cmd::Dispatch { kernel, bind_group, groups }) = cmds.get(i) {
                        pass.set_pipeline(self.pipeline(*kernel));
                        pass.set_bind_group(0, bind_group, &[]);
                        pass.dispatch_workgroups(groups[0], groups[1], groups[2]);
                        i += 1;
                    }
                }
            }
        }
        enc
    }

    /// Submits whatever is pending.
    fn flush(&mut self) -> Result<()> {
        if self.cmds.is_empty() {
            return Ok(());
        }
        let (_, err) = scoped(&self.device.clone(), || {
            let enc = self.encode();
            self.queue.submit([enc.finish()]);
        });
        if let Some(e) = err {
            self.fail(format!("submitting: {e}"));
        }
        self.check()
    }

    fn new_buffer(&mut self, bytes: u64, usage: wgpu::BufferUsages, label: &str) -> Result<usize> {
        if bytes > self.limits.max_buffer_size {
            return Err(Error::Gpu(format!(
                "{label} needs a {bytes}-byte buffer, more than the adapter's {} bytes",
                self.limits.max_buffer_size
            )));
        }
        let (buf, err) = scoped(&self.device, || {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size: padded(bytes),
                usage,
                mapped_at_creation: false,
            })
        });
        if let Some(e) = err {
            return Err(Error::Gpu(format!("allocating {label} ({bytes} bytes): {e}")));
        }
        self.bufs.push(buf);
        Ok(self.bufs.len() - 1)
    }

    fn upload_matrix(&mut self, bytes: &[u8]) -> Result<usize> {
        let size = padded(bytes.len() as u64);
        if size > self.limits.max_storage_buffer_binding_size {
            return Err(Error::Gpu(format!(
                "a {size}-byte weight matrix exceeds the adapter's {}-byte storage binding",
                self.limits.max_storage_buffer_binding_size
            )));
        }
        let (buf, err) = scoped(&self.device, || {
            let buf = self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("weights"),
                size,
                usage: wgpu::BufferUsages::STORAGE,
                mapped_at_creation: true,
            });
            if let Ok(mut view) = buf.slice(..bytes.len() as u64).get_mapped_range_mut() {
                view.copy_from_slice(bytes);
            }
            buf.unmap();
            buf
        });
        if let Some(e) = err {
            return Err(Error::Gpu(format!("uploading weights: {e}")));
        }
        self.bufs.push(buf);
        Ok(self.bufs.len() - 1)
    }

    fn matmul_dispatch(
        &mut self,
        x: Tensor,
        w: &Linear,
        groups: &[RowGroup],
        epi: Epilogue,
        out: Tensor,
        index: usize,
    ) {
        let ws = &self.weights[w.weight];
        let (k, n, f16, mat, out_dim) =
            (ws.in_dim as u32, ws.out_dim as u32, ws.f16, ws.mats[index], ws.out_dim);
        let vec4 = k % 4 == 0;
        let m: u32 = groups.iter().map(|g| g.rows as u32).sum();
        if m == 0 || n == 0 {
            return;
        }
        // As few tiles as the largest tile allows, then rows balanced across them.
        let max_tile = *kernels::MATMUL_TILE_ROWS.last().unwrap();
        let tiles = m.div_ceil(max_tile);
        let tile_rows = m.div_ceil(tiles);
        let rows = *kernels::MATMUL_TILE_ROWS.iter().find(|&&r| r >= tile_rows).unwrap();
        let key = MatmulKey { vec4, f16, rows };
        let mut p = vec![
            if vec4 { k / 4 } else { k },
            n,
            m,
            groups.len() as u32,
            act_id(epi.act),
            epi.accumulate as u32,
            (index * out_dim) as u32,
            tile_rows,
        ];
        let mut first = 0;
        for g in groups {
            p.extend([g.x_row as u32, g.out_row as u32, g.rows as u32, first]);
            first += g.rows as u32;
        }
        p.resize(8 + 4 * kernels::MAX_GROUPS, 0);
        let param = self.param(u32s(&p));
        let entries = vec![(0, self.buf(x)), (1, mat), (2, self.buf(w.bias)), (3, self.buf(out)), (4, param)];
        self.dispatch(Kernel::Matmul(key), entries, [n.div_ceil(self.kernels.matmul_cols), 1, 1]);
    }

    fn copy(&mut self, src: Tensor, src_row: usize, dst: Tensor, dst_row: usize, rows: usize) {
        let c = src.cols as u64;
        let size = rows as u64 * c * 4;
        if size == 0 {
            return;
        }
        let (s, d) = (self.buf(src), self.buf(dst));
        if s == d {
            let count = (rows * src.cols) as u32;
            let p = self.param(u32s(&[(src_row * src.cols) as u32, (dst_row * dst.cols) as u32, count, 0]));
            self.dispatch(Kernel::CopyWithin, vec![(0, s), (1, p)], grid(count.div_ceil(kernels::ELEM_WG)));
        } else {
            self.cmds.push(Cmd::Copy {
                src: s,
                src_off: src_row as u64 * c * 4,
                dst: d,
                dst_off: dst_row as u64 * c * 4,
                size,
            });
        }
    }
}

impl Backend for GpuBackend {
    fn device_name(&self) -> String {
        format!("gpu: {} ({:?}, {} weights)", self.info.name, self.info.backend, self.precision)
    }

    fn tensor(&mut self, rows: usize, cols: usize) -> Result<Tensor> {
        self.check()?;
        let bytes = (rows as u64)
            .checked_mul(cols as u64)
            .and_then(|n| n.checked_mul(4))
            .ok_or_else(|| Error::InvalidArgument(format!("tensor {rows}×{cols} is too large")))?;
        if bytes > self.limits.max_storage_buffer_binding_size {
            return Err(Error::Gpu(format!(
                "a {rows}×{cols} tensor ({bytes} bytes) exceeds the adapter's {}-byte storage binding",
                self.limits.max_storage_buffer_binding_size
            )));
        }
        let b = self.new_buffer(
            bytes,
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::COPY_SRC,
            "tensor",
        )?;
        self.tensors.push(b);
        Ok(Tensor { id: self.tensors.len() - 1, rows, cols })
    }

    fn upload_weights(
        &mut self,
        weight: crate::weights::HostData,
        bias: Vec<f32>,
        layout: WeightLayout,
        count: usize,
        in_dim: usize,
        out_dim: usize,
    ) -> Result<Linear> {
        self.check()?;
        let per = in_dim * out_dim;
        check_linear_sizes(&weight, &bias, count, in_dim, out_dim)?;
        let weight = weight.into_f32();
        let f16 = self.precision == Precision::F16;
        let mut mats = Vec::with_capacity(count);
        let mut t = Vec::new();
        for m in weight.chunks_exact(per.max(1)).take(count) {
            device_layout(m, layout, in_dim, out_dim, &mut t);
            let m = &t[..];
            let id = if f16 {
                let h: Vec<u16> = m.iter().map(|&v| half::f16::from_f32(v).to_bits()).collect();
                self.upload_matrix(bytemuck::cast_slice(&h))?
            } else {
                self.upload_matrix(bytemuck::cast_slice(m))?
            };
            mats.push(id);
        }
        drop(weight);
        let b = self.tensor(count, out_dim)?;
        self.write(b, &bias)?;
        self.weights.push(Weights { mats, in_dim, out_dim, f16 });
        Ok(Linear { weight: self.weights.len() - 1, bias: b, count, in_dim, out_dim })
    }

    fn write(&mut self, t: Tensor, data: &[f32]) -> Result<()> {
        self.check()?;
        if data.len() > t.rows * t.cols || !data.len().is_multiple_of(t.cols.max(1)) {
            return Err(Error::InvalidArgument(format!(
                "internal: writing {} values into a {}×{} tensor",
                data.len(),
                t.rows,
                t.cols
            )));
        }
        if data.is_empty() {
            return Ok(());
        }
        // Queue writes land before the next submission: recorded work must not see this data.
        self.flush()?;
        self.queue.write_buffer(&self.bufs[self.tensors[t.id]], 0, bytemuck::cast_slice(data));
        self.check()
    }

    fn read(&mut self, t: Tensor, rows: usize) -> Result<Vec<f32>> {
        self.check()?;
        if rows > t.rows {
            return Err(Error::InvalidArgument(format!(
                "internal: reading {rows} rows of a {}×{} tensor",
                t.rows, t.cols
            )));
        }
        let size = (rows * t.cols * 4) as u64;
        if size == 0 {
            self.flush()?;
            return Ok(Vec::new());
        }
        if self.staging.as_ref().is_none_or(|(_, s)| *s < size) {
            let (buf, err) = scoped(&self.device, || {
                self.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("staging"),
                    size: padded(size),
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                })
            });
            if let Some(e) = err {
                return Err(Error::Gpu(format!("allocating the read-back buffer: {e}")));
            }
            self.staging = Some((buf, padded(size)));
        }
        let src = self.buf(t);
        let staging = self.staging.as_ref().unwrap().0.clone();
        let device = self.device.clone();
        let (_, err) = scoped(&device, || {
            let mut enc = self.encode();
            enc.copy_buffer_to_buffer(&self.bufs[src], 0, &staging, 0, size);
            self.queue.submit([enc.finish()]);
        });
        if let Some(e) = err {
            self.fail(format!("submitting: {e}"));
        }
        self.check()?;
        let slice = staging.slice(..size);
        let mapped = Arc::new(Mutex::new(None));
        let m = mapped.clone();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            *m.lock().unwrap() = Some(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Gpu(format!("waiting for the GPU: {e}")))?;
        self.check()?;
        match mapped.lock().unwrap().take() {
            Some(Ok(())) => {}
            Some(Err(e)) => return Err(Error::Gpu(format!("reading results back: {e}"))),
            None => return Err(Error::Gpu("reading results back: the map never completed".into())),
        }
        let out = {
            let view =
                slice.get_mapped_range().map_err(|e| Error::Gpu(format!("reading results back: {e}")))?;
            bytemuck::cast_slice::<u8, f32>(&view).to_vec()
        };
        staging.unmap();
        Ok(out)
    }

    fn linear(&mut self, x: Tensor, w: &Linear, groups: &[RowGroup], epi: Epilogue, out: Tensor) {
        debug_assert_eq!(x.cols, w.in_dim);
        debug_assert_eq!(out.cols, w.out_dim);
        // One dispatch per matrix used, so each matrix is streamed once for all of its rows.
        let mut seen: Vec<usize> = Vec::new();
        for g in groups {
            if !seen.contains(&g.index) {
                seen.push(g.index);
            }
        }
        for index in seen {
            let gs: Vec<RowGroup> =
                groups.iter().filter(|g| g.index == index && g.rows > 0).copied().collect();
            for chunk in gs.chunks(kernels::MAX_GROUPS) {
                self.matmul_dispatch(x, w, chunk, epi, out, index);
            }
        }
    }

    fn layer_norm(&mut self, x: Tensor, rows: usize, eps: f32, modulation: Option<Modulation>, out: Tensor) {
        if rows == 0 {
            return;
        }
        let (has, table, scale, shift) = match modulation {
            Some(m) => {
                (1, self.buf(m.table), m.row * m.table.cols + m.scale_col, m.row * m.table.cols + m.shift_col)
            }
            None => (0, self.dummy, 0, 0),
        };
        let p = self.param(u32s(&[
            x.cols as u32,
            has,
            scale as u32,
            shift as u32,
            eps.to_bits(),
            rows as u32,
            0,
            0,
        ]));
        let (kernel, mut entries) =
            if x == out { (Kernel::NormInPlace, vec![]) } else { (Kernel::Norm, vec![(0, self.buf(x))]) };
        entries.extend([(1, self.buf(out)), (2, table), (3, p)]);
        self.dispatch(kernel, entries, grid(rows as u32));
    }

    fn attention(&mut self, q: Tensor, k: Tensor, v: Tensor, out: Tensor, spec: &AttnSpec) {
        let s = spec;
        let q_row0 = s.q_row0;
        if s.head_dim > kernels::MAX_HEAD_DIM {
            self.fail(format!(
                "attention head_dim {} exceeds the kernel's {}",
                s.head_dim,
                kernels::MAX_HEAD_DIM
            ));
            return;
        }
        let full = s.identity_from.min(s.n_seq);
        if full > 0 && s.q_len > 0 {
            let p = self.param(u32s(&[
                s.q_len as u32,
                s.kv_len as u32,
                s.n_kv_seq as u32,
                (s.heads * s.head_dim) as u32,
                s.head_dim as u32,
                (1.0 / (s.head_dim as f32).sqrt()).to_bits(),
                q_row0 as u32,
                0,
            ]));
            let entries =
                vec![(0, self.buf(q)), (1, self.buf(k)), (2, self.buf(v)), (3, self.buf(out)), (4, p)];
            self.dispatch(Kernel::Attention, entries, [s.q_len as u32, s.heads as u32, full as u32]);
        }
        if s.n_seq > full {
            // Identity attention map: the output rows are the sequence's own V rows.
            let r0 = q_row0 + full * s.q_len;
            self.copy(v, r0, out, r0, (s.n_seq - full) * s.q_len);
        }
    }

    fn copy_rows(&mut self, src: Tensor, src_row: usize, dst: Tensor, dst_row: usize, rows: usize) {
        debug_assert_eq!(src.cols, dst.cols);
        self.copy(src, src_row, dst, dst_row, rows);
    }

    fn add_bias_act(&mut self, x: Tensor, table: Tensor, groups: &[BiasRows], act: Activation) {
        let cols = x.cols as u32;
        let gs: Vec<&BiasRows> = groups.iter().filter(|g| g.rows > 0).collect();
        for chunk in gs.chunks(kernels::MAX_GROUPS) {
            let most = chunk.iter().map(|g| g.rows as u32 * cols).max().unwrap_or(0);
            let x_wgs = most.div_ceil(kernels::ELEM_WG);
            let mut p = vec![cols, act_id(act), x_wgs, 0];
            for g in chunk {
                p.extend([g.x_row as u32, g.rows as u32, g.table_row as u32, 0]);
            }
            p.resize(4 + 4 * kernels::MAX_GROUPS, 0);
            let p = self.param(u32s(&p));
            let entries = vec![(2, self.buf(x)), (3, self.buf(table)), (4, p)];
            self.dispatch(Kernel::AddBiasAct, entries, [x_wgs, chunk.len() as u32, 1]);
        }
    }

    fn add_rows(&mut self, src: Tensor, src_row: usize, dst: Tensor, dst_row: usize, rows: usize) {
        debug_assert_eq!(src.cols, dst.cols);
        let count = (rows * src.cols) as u32;
        if count == 0 {
            return;
        }
        let p = self.param(u32s(&[(src_row * src.cols) as u32, (dst_row * dst.cols) as u32, count, 0]));
        let entries = vec![(10, self.buf(src)), (11, self.buf(dst)), (12, p)];
        self.dispatch(Kernel::AddRows, entries, grid(count.div_ceil(kernels::ELEM_WG)));
    }

    fn mix_rows(&mut self, x: Tensor, m: Tensor, starts: &[usize], out: Tensor) {
        debug_assert_eq!(m.rows, m.cols);
        let (n, cols) = (m.rows as u32, x.cols as u32);
        if n == 0 || cols == 0 {
            return;
        }
        let x_wgs = (n * cols).div_ceil(kernels::ELEM_WG);
        for chunk in starts.chunks(kernels::MAX_MIX_STARTS) {
            let mut p = vec![n, cols, 0, 0];
            p.extend(chunk.iter().map(|&g| g as u32));
            p.resize(4 + kernels::MAX_MIX_STARTS, 0);
            let p = self.param(u32s(&p));
            let entries = vec![(13, self.buf(x)), (14, self.buf(m)), (15, self.buf(out)), (16, p)];
            self.dispatch(Kernel::MixRows, entries, [x_wgs, chunk.len() as u32, 1]);
        }
    }

    fn activation(&mut self, x: Tensor, rows: usize, act: Activation, out: Tensor) {
        if x != out {
            self.copy(x, 0, out, 0, rows);
        }
        let count = (rows * x.cols) as u32;
        if act == Activation::None || count == 0 {
            return;
        }
        let p = self.param(u32s(&[count, act_id(act), 0, 0]));
        self.dispatch(
            Kernel::Activation,
            vec![(5, self.buf(out)), (6, p)],
            grid(count.div_ceil(kernels::ELEM_WG)),
        );
    }

    fn guided_euler(&mut self, a: Tensor, v: Tensor, weights: &[f32], dt: f32) {
        let count = (a.rows * a.cols) as u32;
        if count == 0 {
            return;
        }
        for (c, ws) in weights.chunks(kernels::MAX_STREAMS).enumerate() {
            let mut w = [0f32; 4];
            w[..ws.len()].copy_from_slice(ws);
            let p = self.param(u32s(&[
                count,
                ws.len() as u32,
                dt.to_bits(),
                c as u32 * kernels::MAX_STREAMS as u32 * count,
                w[0].to_bits(),
                w[1].to_bits(),
                w[2].to_bits(),
                w[3].to_bits(),
            ]));
            let entries = vec![(7, self.buf(a)), (8, self.buf(v)), (9, p)];
            self.dispatch(Kernel::GuidedEuler, entries, grid(count.div_ceil(kernels::ELEM_WG)));
        }
    }
}
