//! The ops: [`GpuBackend`] and its [`Backend`] implementation, each op one or a few recorded
//! dispatches with typed parameters (see [`super::params`]).

use bytemuck::Zeroable;

use super::device::{Device, GpuOptions, Precision};
use super::kernels::{self, AttnKey, Kernel, Kernels, MatmulKey};
use super::params::{
    ActParams, AttentionParams, BiasParams, EulerParams, GatedActParams, GatedResidualParams, IdentityParams,
    KernelParams, MatmulParams, MixParams, NormParams, PixelShuffleParams, RangeParams, RopeParams,
    ScaleParams, Vec4F, Vec4U,
};
use super::recorder::Recorder;
use crate::backend::{
    check_linear_sizes, checks, Activation, AttnSpec, Backend, BiasRows, Epilogue, Linear, Norm, NormKind,
    NormScale, RowGroup, TableRow, Tensor, WeightLayout,
};
use crate::error::{Error, Result};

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

/// The activation's id in common.wgsl.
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

pub struct GpuBackend {
    rec: Recorder,
    kernels: Kernels,
    precision: Precision,
    /// Tensor id → buffer index.
    tensors: Vec<usize>,
    weights: Vec<Weights>,
}

impl GpuBackend {
    /// Opens the adapter chosen by `opts` (and `WGPU_BACKEND` / `WGPU_ADAPTER_NAME`) and compiles
    /// every kernel. Fails with [`Error::Gpu`] when there is no adapter, and with
    /// [`Error::Unsupported`] when f16 weights are asked of an adapter without SHADER_F16.
    pub fn new(opts: &GpuOptions) -> Result<Self> {
        let dev = Device::open(opts)?;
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
        let f16 = opts.precision == Precision::F16;
        let (kernels, err) = dev.scoped(|| Kernels::new(&dev.device, f16, matmul_cols));
        let kernels = kernels.map_err(|e| Error::Gpu(format!("preparing the kernels: {e}")))?;
        if let Some(e) = err {
            return Err(Error::Gpu(format!("compiling the kernels: {e}")));
        }
        Ok(GpuBackend {
            rec: Recorder::new(dev),
            kernels,
            precision: opts.precision,
            tensors: Vec::new(),
            weights: Vec::new(),
        })
    }

    /// One line for `acg info` / `bench`: adapter, backend, driver and what the kernels use.
    pub fn adapter_summary(&self) -> String {
        let i = &self.rec.dev.info;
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
            self.rec.dev.limits.max_storage_buffer_binding_size >> 20
        )
    }

    /// (buffers, bind groups) created so far: a steady-state chunk must not grow either.
    #[doc(hidden)]
    pub fn resource_counts(&self) -> (usize, usize) {
        self.rec.resource_counts()
    }

    /// Destroys the device as a driver reset would, so tests can check that a lost device gives
    /// errors rather than panics.
    #[doc(hidden)]
    pub fn simulate_device_loss(&self) {
        self.rec.dev.device.destroy();
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Whether the adapter is a software rasteriser on the CPU (e.g. Mesa's llvmpipe/lavapipe): correct
    /// but far slower than the CPU backend, so `--device auto` does not pick it.
    pub fn is_software(&self) -> bool {
        self.rec.dev.info.device_type == wgpu::DeviceType::Cpu
    }

    fn buf(&self, t: Tensor) -> usize {
        self.tensors[t.id]
    }

    /// Records a failed check (returned by the next fallible call); true when the op may run.
    fn ok(&self, check: std::result::Result<(), String>) -> bool {
        match check {
            Ok(()) => true,
            Err(e) => {
                self.rec.dev.fail_internal(e);
                false
            }
        }
    }

    /// The buffer and first value of a table row.
    fn vector(&self, v: TableRow) -> (usize, u32) {
        (self.buf(v.table), (v.row * v.table.cols + v.col) as u32)
    }

    /// The attention kernel over the normal rows `0..rows` of sequences `seq0..seq0 + n_seqs`.
    #[allow(clippy::too_many_arguments)]
    fn attention_dispatch(
        &mut self,
        q: Tensor,
        k: Tensor,
        v: Tensor,
        out: Tensor,
        s: &AttnSpec,
        seq0: usize,
        n_seqs: usize,
        rows: usize,
    ) {
        let group = s.group();
        let hd = kernels::ATTN_VARIANTS.iter().map(|v| v.0).find(|&h| h as usize >= s.head_dim).unwrap_or(0);
        let mut vec4 = s.head_dim.is_multiple_of(4) && q.cols.is_multiple_of(4) && k.cols.is_multiple_of(4);
        if let Some(own) = s.own {
            vec4 &= own.k.cols.is_multiple_of(4);
        }
        let key = AttnKey { hd, vec4 };
        let slots = rows * group;
        let wgs = slots.div_ceil(key.slots() as usize);
        let dummy = self.rec.dummy;
        let (own_k, own_v, own_mask) = match s.own {
            Some(o) => (o.k, o.v, o.mask),
            None => (q, v, None),
        };
        let p = AttentionParams {
            q_len: s.q_len as u32,
            kv_len: s.kv_len as u32,
            n_kv_seq: s.n_kv_seq.max(1) as u32,
            own_len: if s.own.is_some() { s.q_len as u32 } else { 0 },
            group: group as u32,
            head_dim: s.head_dim as u32,
            seq0: 0,
            rows: rows as u32,
            slots_per_wg: slots.div_ceil(wgs) as u32,
            q_row0: s.q_row0 as u32,
            has_key_mask: s.key_mask.is_some() as u32,
            has_own_mask: own_mask.is_some() as u32,
            scale: 1.0 / (s.head_dim as f32).sqrt(),
            q_stride: q.cols as u32,
            k_stride: k.cols as u32,
            v_stride: v.cols as u32,
            own_k_stride: own_k.cols as u32,
            own_v_stride: own_v.cols as u32,
            o_stride: out.cols as u32,
            _pad0: 0,
        };
        let (own_k, own_v) = match s.own {
            Some(o) => (self.buf(o.k), self.buf(o.v)),
            None => (dummy, dummy),
        };
        let bufs = [
            self.buf(q),
            if s.kv_len > 0 { self.buf(k) } else { dummy },
            if s.kv_len > 0 { self.buf(v) } else { dummy },
            own_k,
            own_v,
            s.key_mask.map_or(dummy, |m| self.buf(m)),
            own_mask.map_or(dummy, |m| self.buf(m)),
            self.buf(out),
        ];
        // A grid dimension holds at most MAX_GRID workgroups.
        let mut j = 0;
        while j < n_seqs {
            let n = (n_seqs - j).min(MAX_GRID as usize);
            let p = AttentionParams { seq0: (seq0 + j) as u32, ..p };
            self.run(Kernel::Attention(key), &p, &bufs, [wgs as u32, s.kv_heads as u32, n as u32]);
            j += n;
        }
    }

    /// Records `kernel` with its parameters and buffers (bindings 0, 1, …).
    fn run<P: KernelParams>(&mut self, kernel: Kernel, params: &P, bufs: &[usize], groups: [u32; 3]) {
        self.rec.dispatch(kernel, self.kernels.get(kernel), params, bufs, groups);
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
        let mut p = MatmulParams {
            k_vec: if vec4 { k / 4 } else { k },
            n,
            m,
            n_groups: groups.len() as u32,
            act: act_id(epi.act),
            accumulate: epi.accumulate as u32,
            bias_off: (index * out_dim) as u32,
            tile_rows,
            groups: Zeroable::zeroed(),
        };
        let mut first = 0;
        for (slot, g) in p.groups.iter_mut().zip(groups) {
            *slot = Vec4U([g.x_row as u32, g.out_row as u32, g.rows as u32, first]);
            first += g.rows as u32;
        }
        let bufs = [self.buf(x), mat, self.buf(w.bias), self.buf(out)];
        let groups = [n.div_ceil(self.kernels.matmul_cols), 1, 1];
        self.run(Kernel::Matmul(MatmulKey { vec4, f16, rows }), &p, &bufs, groups);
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
            let p = RangeParams {
                src_off: (src_row * src.cols) as u32,
                dst_off: (dst_row * dst.cols) as u32,
                count,
                ..Zeroable::zeroed()
            };
            self.run(Kernel::CopyWithin, &p, &[s], grid(count.div_ceil(kernels::ELEM_WG)));
        } else {
            self.rec.copy(s, src_row as u64 * c * 4, d, dst_row as u64 * c * 4, size);
        }
    }
}

impl Backend for GpuBackend {
    fn device_name(&self) -> String {
        let i = &self.rec.dev.info;
        format!("gpu: {} ({:?}, {} weights)", i.name, i.backend, self.precision)
    }

    fn tensor(&mut self, rows: usize, cols: usize) -> Result<Tensor> {
        self.rec.dev.check()?;
        let bytes = (rows as u64)
            .checked_mul(cols as u64)
            .and_then(|n| n.checked_mul(4))
            .ok_or_else(|| Error::InvalidArgument(format!("tensor {rows}×{cols} is too large")))?;
        let max = self.rec.dev.limits.max_storage_buffer_binding_size;
        if bytes > max {
            return Err(Error::Gpu(format!(
                "a {rows}×{cols} tensor ({bytes} bytes) exceeds the adapter's {max}-byte storage binding"
            )));
        }
        let b = self.rec.new_buffer(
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
        self.rec.dev.check()?;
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
                self.rec.upload_matrix(bytemuck::cast_slice(&h))?
            } else {
                self.rec.upload_matrix(bytemuck::cast_slice(m))?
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
        self.rec.dev.check()?;
        if data.len() > t.rows * t.cols || !data.len().is_multiple_of(t.cols.max(1)) {
            return Err(Error::Internal(format!(
                "writing {} values into a {}×{} tensor",
                data.len(),
                t.rows,
                t.cols
            )));
        }
        if data.is_empty() {
            return Ok(());
        }
        self.rec.write(self.buf(t), bytemuck::cast_slice(data))
    }

    fn read(&mut self, t: Tensor, rows: usize) -> Result<Vec<f32>> {
        self.rec.dev.check()?;
        if rows > t.rows {
            return Err(Error::Internal(format!("reading {rows} rows of a {}×{} tensor", t.rows, t.cols)));
        }
        self.rec.read(self.buf(t), (rows * t.cols * 4) as u64)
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

    fn norm(&mut self, x: Tensor, rows: usize, n: &Norm, out: Tensor) {
        if rows == 0 || !self.ok(checks::norm(x, rows, n, out)) {
            return;
        }
        let dummy = self.rec.dummy;
        let ((w, w_off), scale_mode) = match n.scale {
            NormScale::None => ((dummy, 0), 0),
            NormScale::Weight(w) => (self.vector(w), 1),
            NormScale::OnePlusWeight(w) => (self.vector(w), 2),
        };
        let (b, b_off) = n.bias.map_or((dummy, 0), |b| self.vector(b));
        let (table, scale_off, shift_off) = match n.modulation {
            Some(m) => {
                let row = m.row * m.table.cols;
                (self.buf(m.table), (row + m.scale_col) as u32, (row + m.shift_col) as u32)
            }
            None => (dummy, 0, 0),
        };
        let p = NormParams {
            cols: x.cols as u32,
            rows: rows as u32,
            kind: match n.kind {
                NormKind::Layer => 0,
                NormKind::Rms => 1,
            },
            scale_mode,
            has_bias: n.bias.is_some() as u32,
            has_mod: n.modulation.is_some() as u32,
            w_off,
            b_off,
            scale_off,
            shift_off,
            eps: n.eps,
            _pad0: 0,
        };
        let in_place = x == out;
        let (dst, src) = (self.buf(out), self.buf(x));
        let bufs: &[usize] = if in_place { &[dst, w, b, table] } else { &[dst, w, b, table, src] };
        self.run(Kernel::Norm { in_place }, &p, bufs, grid(rows as u32));
    }

    fn attention(&mut self, q: Tensor, k: Tensor, v: Tensor, out: Tensor, spec: &AttnSpec) {
        let s = spec;
        if !self.ok(checks::attention(q, k, v, out, s)) {
            return;
        }
        if s.head_dim > kernels::MAX_HEAD_DIM {
            self.rec.dev.fail(format!(
                "attention head_dim {} exceeds the kernel's {}",
                s.head_dim,
                kernels::MAX_HEAD_DIM
            ));
            return;
        }
        if s.q_len == 0 || s.n_seq == 0 || s.head_dim == 0 {
            return;
        }
        let full = s.identity_from.min(s.n_seq);
        if full > 0 {
            self.attention_dispatch(q, k, v, out, s, 0, full, s.q_len);
        }
        let id_seqs = s.n_seq - full;
        let normal_rows = s.identity_row0.min(s.q_len);
        if id_seqs > 0 && normal_rows > 0 {
            self.attention_dispatch(q, k, v, out, s, full, id_seqs, normal_rows);
        }
        let id_rows = s.q_len - normal_rows;
        if id_seqs == 0 || id_rows == 0 {
            return;
        }
        // Identity attention map: the rows' own V (of their K/V head).
        let src = s.own.map_or(v, |o| o.v);
        let r0 = s.q_row0 + full * s.q_len;
        let width = s.heads * s.head_dim;
        if s.group() == 1 && normal_rows == 0 && src.cols == width && out.cols == width {
            // Whole rows, contiguous: one copy (GR00T's self-attention).
            self.copy(src, r0, out, r0, id_seqs * s.q_len);
        } else {
            let count = (id_seqs * id_rows * width) as u32;
            let p = IdentityParams {
                count,
                q_len: s.q_len as u32,
                row0: r0 as u32,
                identity_row0: normal_rows as u32,
                rows_per_seq: id_rows as u32,
                heads: s.heads as u32,
                group: s.group() as u32,
                head_dim: s.head_dim as u32,
                v_stride: src.cols as u32,
                o_stride: out.cols as u32,
                ..Zeroable::zeroed()
            };
            let bufs = [self.buf(src), self.buf(out)];
            self.run(Kernel::AttnIdentity, &p, &bufs, grid(count.div_ceil(kernels::ELEM_WG)));
        }
    }

    fn rope(&mut self, x: Tensor, row0: usize, rows: usize, heads: usize, table: Tensor) {
        if !self.ok(checks::rope(x, row0, rows, heads, table)) {
            return;
        }
        let half = table.cols / 2;
        let count = (rows * heads * half) as u32;
        if count == 0 {
            return;
        }
        let p = RopeParams {
            count,
            cols: x.cols as u32,
            row0: row0 as u32,
            heads: heads as u32,
            half: half as u32,
            table_rows: table.rows as u32,
            ..Zeroable::zeroed()
        };
        let bufs = [self.buf(x), self.buf(table)];
        self.run(Kernel::Rope, &p, &bufs, grid(count.div_ceil(kernels::ELEM_WG)));
    }

    fn gated_activation(&mut self, x: Tensor, rows: usize, act: Activation, out: Tensor) {
        if !self.ok(checks::gated_activation(x, rows, out)) {
            return;
        }
        let count = (rows * out.cols) as u32;
        if count == 0 {
            return;
        }
        let p = GatedActParams { count, f: out.cols as u32, act: act_id(act), ..Zeroable::zeroed() };
        let bufs = [self.buf(x), self.buf(out)];
        self.run(Kernel::GatedActivation, &p, &bufs, grid(count.div_ceil(kernels::ELEM_WG)));
    }

    fn gated_residual(&mut self, y: Tensor, dst: Tensor, rows: usize, gate: TableRow) {
        if !self.ok(checks::gated_residual(y, dst, rows, gate)) {
            return;
        }
        let count = (rows * dst.cols) as u32;
        if count == 0 {
            return;
        }
        let (table, g_off) = self.vector(gate);
        let p = GatedResidualParams { count, cols: dst.cols as u32, g_off, ..Zeroable::zeroed() };
        let bufs = [self.buf(y), self.buf(dst), table];
        self.run(Kernel::GatedResidual, &p, &bufs, grid(count.div_ceil(kernels::ELEM_WG)));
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
            let mut p = BiasParams { cols, act: act_id(act), x_wgs, ..Zeroable::zeroed() };
            for (slot, g) in p.groups.iter_mut().zip(chunk) {
                *slot = Vec4U([g.x_row as u32, g.rows as u32, g.table_row as u32, 0]);
            }
            let bufs = [self.buf(x), self.buf(table)];
            self.run(Kernel::AddBiasAct, &p, &bufs, [x_wgs, chunk.len() as u32, 1]);
        }
    }

    fn add_rows(&mut self, src: Tensor, src_row: usize, dst: Tensor, dst_row: usize, rows: usize) {
        debug_assert_eq!(src.cols, dst.cols);
        let count = (rows * src.cols) as u32;
        if count == 0 {
            return;
        }
        let p = RangeParams {
            src_off: (src_row * src.cols) as u32,
            dst_off: (dst_row * dst.cols) as u32,
            count,
            ..Zeroable::zeroed()
        };
        let bufs = [self.buf(src), self.buf(dst)];
        self.run(Kernel::AddRows, &p, &bufs, grid(count.div_ceil(kernels::ELEM_WG)));
    }

    fn mix_rows(&mut self, x: Tensor, m: Tensor, starts: &[usize], out: Tensor) {
        debug_assert_eq!(m.rows, m.cols);
        let (n, cols) = (m.rows as u32, x.cols as u32);
        if n == 0 || cols == 0 {
            return;
        }
        let x_wgs = (n * cols).div_ceil(kernels::ELEM_WG);
        for chunk in starts.chunks(kernels::MAX_MIX_STARTS) {
            let mut p = MixParams { n, cols, ..Zeroable::zeroed() };
            for (i, &g) in chunk.iter().enumerate() {
                p.starts[i / 4].0[i % 4] = g as u32;
            }
            let bufs = [self.buf(x), self.buf(m), self.buf(out)];
            self.run(Kernel::MixRows, &p, &bufs, [x_wgs, chunk.len() as u32, 1]);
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
        let p = ActParams { count, act: act_id(act), ..Zeroable::zeroed() };
        let bufs = [self.buf(out)];
        self.run(Kernel::Activation, &p, &bufs, grid(count.div_ceil(kernels::ELEM_WG)));
    }

    fn scale(&mut self, x: Tensor, rows: usize, factor: f32, out: Tensor) {
        if !self.ok(checks::scale(x, rows, factor, out)) {
            return;
        }
        let count = (rows * x.cols) as u32;
        if count == 0 {
            return;
        }
        let p = ScaleParams { count, factor, ..Zeroable::zeroed() };
        let groups = grid(count.div_ceil(kernels::ELEM_WG));
        if x == out {
            self.run(Kernel::Scale { in_place: true }, &p, &[self.buf(x)], groups);
        } else {
            let bufs = [self.buf(x), self.buf(out)];
            self.run(Kernel::Scale { in_place: false }, &p, &bufs, groups);
        }
    }

    fn pixel_shuffle(&mut self, x: Tensor, images: usize, side: usize, factor: usize, out: Tensor) {
        if !self.ok(checks::pixel_shuffle(x, images, side, factor, out)) {
            return;
        }
        let count = (images * side * side * x.cols) as u32;
        if count == 0 {
            return;
        }
        let p = PixelShuffleParams { count, c: x.cols as u32, side: side as u32, factor: factor as u32 };
        let bufs = [self.buf(x), self.buf(out)];
        self.run(Kernel::PixelShuffle, &p, &bufs, grid(count.div_ceil(kernels::ELEM_WG)));
    }

    fn guided_euler(&mut self, a: Tensor, v: Tensor, weights: &[f32], dt: f32) {
        let count = (a.rows * a.cols) as u32;
        if count == 0 {
            return;
        }
        for (c, ws) in weights.chunks(kernels::MAX_STREAMS).enumerate() {
            let mut w = [0f32; 4];
            w[..ws.len()].copy_from_slice(ws);
            let p = EulerParams {
                count,
                streams: ws.len() as u32,
                dt,
                v_off: c as u32 * kernels::MAX_STREAMS as u32 * count,
                weights: Vec4F(w),
            };
            let bufs = [self.buf(a), self.buf(v)];
            self.run(Kernel::GuidedEuler, &p, &bufs, grid(count.div_ceil(kernels::ELEM_WG)));
        }
    }
}
