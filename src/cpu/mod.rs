//! The CPU backend: executes each [`Backend`] call eagerly on host memory, using both cores.
//!
//! Weights are stored `[count, out, in]` (category-specific ones are transposed at upload) so that a
//! single small-M kernel, `y = x·Wᵀ`, streams every weight row once for all rows of the batch.
//!
//! Two weight precisions ([`CpuPrecision`]): f32 (the default, exact to PyTorch f32 within 1e-4)
//! and bf16, where every linear's weights are packed once into [`bf16::PackedBf16`] (from the
//! checkpoint's bf16 bits as they are, without an f32 copy) and multiplied by the bf16 kernels
//! (AMX / AVX512-BF16 / widening; see [`bf16`]) with the bias, activation and residual add fused
//! into the product. Activations, LayerNorm, attention, the tables and the Euler update stay f32
//! in both.

pub mod bf16;
pub mod gemm;
mod ops;
mod profile;

use crate::backend::{
    check_linear_sizes, checks, Activation, AttnSpec, Backend, BiasRows, Epilogue, Linear, Norm, NormScale,
    RowGroup, TableRow, Tensor, WeightLayout,
};
use crate::error::{Error, Result};
use crate::weights::HostData;

/// What the CPU backend stores weights in (and multiplies them in).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CpuPrecision {
    /// f32 weights and products.
    #[default]
    F32,
    /// bf16 weights (half the memory and the bytes streamed per step), f32 accumulation; matmul
    /// inputs rounded to bf16 by the kernels with bf16 arithmetic (AMX, AVX512-BF16).
    Bf16,
}

impl std::fmt::Display for CpuPrecision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            CpuPrecision::F32 => "f32",
            CpuPrecision::Bf16 => "bf16",
        })
    }
}

impl std::str::FromStr for CpuPrecision {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "f32" | "fp32" | "float32" => Ok(CpuPrecision::F32),
            "bf16" | "bfloat16" => Ok(CpuPrecision::Bf16),
            _ => Err(Error::InvalidArgument(format!("unknown CPU precision `{s}`: expected f32 or bf16"))),
        }
    }
}

/// Options of [`CpuBackend::with_options`].
#[derive(Debug, Clone, Copy, Default)]
pub struct CpuOptions {
    pub precision: CpuPrecision,
    /// The bf16 kernel (bf16 only): `None` takes `ACG_CPU_KERNEL` if set, else the best this
    /// machine runs ([`bf16::Kernel::best`]).
    pub kernel: Option<bf16::Kernel>,
}

/// One linear's weights as stored: `count` matrices `[out, in]`.
enum Weights {
    F32(Vec<f32>),
    Bf16(Vec<bf16::PackedBf16>),
}

pub struct CpuBackend {
    tensors: Vec<Vec<f32>>,
    shapes: Vec<(usize, usize)>,
    weights: Vec<Weights>,
    /// First invalid op call (a model bug), returned by the next `tensor`/`write`/`read`, as the GPU
    /// backend does: op methods cannot return errors.
    failure: Option<String>,
    precision: CpuPrecision,
    /// The bf16 kernel, fixed at construction.
    kernel: bf16::Kernel,
    /// `ACG_PROFILE=1`'s per-op timings (see [`profile`]), printed when the backend is dropped.
    profile: profile::Shared,
}

impl Default for CpuBackend {
    fn default() -> Self {
        Self::new()
    }
}

impl CpuBackend {
    /// An f32 backend.
    pub fn new() -> Self {
        CpuBackend {
            tensors: Vec::new(),
            shapes: Vec::new(),
            weights: Vec::new(),
            failure: None,
            precision: CpuPrecision::F32,
            kernel: bf16::Kernel::Portable,
            profile: profile::Profile::shared_if_requested(|| "cpu f32".into()),
        }
    }

    /// A backend of the given precision. For bf16, the kernel is checked here: an
    /// `ACG_CPU_KERNEL` that is no kernel's name, or a kernel this machine cannot run, is an error
    /// naming it.
    pub fn with_options(opts: &CpuOptions) -> Result<Self> {
        let kernel = match opts.precision {
            CpuPrecision::F32 => bf16::Kernel::Portable,
            CpuPrecision::Bf16 => match opts.kernel {
                Some(k) if k.available() => k,
                Some(k) => {
                    return Err(Error::Unsupported(format!(
                        "the {} bf16 kernel cannot run on this machine",
                        k.name()
                    )))
                }
                None => bf16::Kernel::from_env()?.unwrap_or_else(bf16::Kernel::best),
            },
        };
        let profile = profile::Profile::shared_if_requested(|| match opts.precision {
            CpuPrecision::F32 => "cpu f32".into(),
            CpuPrecision::Bf16 => format!("cpu bf16 ({} kernel)", kernel.name()),
        });
        Ok(CpuBackend { precision: opts.precision, kernel, profile, ..CpuBackend::new() })
    }

    pub fn precision(&self) -> CpuPrecision {
        self.precision
    }

    /// The bf16 kernel in use (meaningful with [`CpuPrecision::Bf16`]).
    pub fn bf16_kernel(&self) -> bf16::Kernel {
        self.kernel
    }

    /// Bytes of weights held (what a full pass streams at most).
    pub fn weight_bytes(&self) -> usize {
        self.weights
            .iter()
            .map(|w| match w {
                Weights::F32(v) => 4 * v.len(),
                Weights::Bf16(m) => m.iter().map(|p| p.packed_bytes()).sum(),
            })
            .sum()
    }

    fn check(&self, t: Tensor) {
        debug_assert_eq!(self.shapes[t.id], (t.rows, t.cols), "tensor handle out of date");
    }

    /// Moves a tensor's storage out so it can be written while others are read; see `put`.
    fn take(&mut self, t: Tensor) -> Vec<f32> {
        self.check(t);
        std::mem::take(&mut self.tensors[t.id])
    }
    fn put(&mut self, t: Tensor, data: Vec<f32>) {
        self.tensors[t.id] = data;
    }

    /// Records the first failed check; true when the op may run.
    fn ok(&mut self, check: std::result::Result<(), String>) -> bool {
        match check {
            Ok(()) => self.failure.is_none(),
            Err(e) => {
                self.failure.get_or_insert(e);
                false
            }
        }
    }

    fn failed(&self) -> Result<()> {
        match &self.failure {
            Some(e) => Err(Error::Internal(e.clone())),
            None => Ok(()),
        }
    }

    /// `table[row, col..col + n]`.
    fn vector(&self, v: TableRow, n: usize) -> &[f32] {
        &self.tensors[v.table.id][v.row * v.table.cols + v.col..][..n]
    }
}

/// Packs `count` matrices of a linear for the bf16 kernels, straight from the stored dtype (bf16
/// bits are kept; f32 is rounded to nearest even; f16 goes through f32, exactly, then is rounded).
fn pack_bf16(
    weight: &HostData,
    layout: WeightLayout,
    count: usize,
    in_dim: usize,
    out_dim: usize,
) -> Result<Vec<bf16::PackedBf16>> {
    let per = in_dim * out_dim;
    (0..count)
        .map(|c| {
            let r = c * per..(c + 1) * per;
            match (weight, layout) {
                (HostData::Bf16(v), WeightLayout::OutIn) => {
                    bf16::PackedBf16::from_bf16_bits(&v[r], out_dim, in_dim)
                }
                (HostData::Bf16(v), WeightLayout::InOut) => {
                    bf16::PackedBf16::from_bf16_bits_kn(&v[r], in_dim, out_dim)
                }
                (HostData::F32(v), WeightLayout::OutIn) => bf16::PackedBf16::from_f32(&v[r], out_dim, in_dim),
                (HostData::F32(v), WeightLayout::InOut) => {
                    bf16::PackedBf16::from_f32_kn(&v[r], in_dim, out_dim)
                }
                (HostData::F16(v), layout) => {
                    let f: Vec<f32> = v[r].iter().map(|&b| half::f16::from_bits(b).to_f32()).collect();
                    match layout {
                        WeightLayout::OutIn => bf16::PackedBf16::from_f32(&f, out_dim, in_dim),
                        WeightLayout::InOut => bf16::PackedBf16::from_f32_kn(&f, in_dim, out_dim),
                    }
                }
            }
        })
        .collect()
}

impl Backend for CpuBackend {
    fn device_name(&self) -> String {
        let threads = rayon::current_num_threads();
        match self.precision {
            CpuPrecision::F32 => format!("cpu ({threads} threads)"),
            CpuPrecision::Bf16 => {
                format!("cpu ({threads} threads, bf16 weights, {} kernel)", self.kernel.name())
            }
        }
    }

    fn tensor(&mut self, rows: usize, cols: usize) -> Result<Tensor> {
        let _t = profile::timer(&self.profile, "tensor", || format!("{rows} × {cols}"));
        self.failed()?;
        let len = rows
            .checked_mul(cols)
            .ok_or_else(|| Error::InvalidArgument(format!("tensor {rows}×{cols} is too large")))?;
        self.tensors.push(vec![0.0; len]);
        self.shapes.push((rows, cols));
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
        check_linear_sizes(&weight, &bias, count, in_dim, out_dim)?;
        let w = match self.precision {
            CpuPrecision::F32 => {
                let weight = weight.into_f32();
                Weights::F32(match layout {
                    WeightLayout::OutIn => weight,
                    WeightLayout::InOut => ops::transpose_each(&weight, count, in_dim, out_dim),
                })
            }
            CpuPrecision::Bf16 => Weights::Bf16(pack_bf16(&weight, layout, count, in_dim, out_dim)?),
        };
        self.weights.push(w);
        let b = self.tensor(count, out_dim)?;
        self.put(b, bias);
        Ok(Linear { weight: self.weights.len() - 1, bias: b, count, in_dim, out_dim })
    }

    fn write(&mut self, t: Tensor, data: &[f32]) -> Result<()> {
        let _t = profile::timer(&self.profile, "write", || format!("{} values", data.len()));
        self.failed()?;
        self.check(t);
        let dst = &mut self.tensors[t.id];
        if data.len() > dst.len() || !data.len().is_multiple_of(t.cols) {
            return Err(Error::Internal(format!(
                "writing {} values into a {}×{} tensor",
                data.len(),
                t.rows,
                t.cols
            )));
        }
        dst[..data.len()].copy_from_slice(data);
        Ok(())
    }

    fn read(&mut self, t: Tensor, rows: usize) -> Result<Vec<f32>> {
        let _t = profile::timer(&self.profile, "read", || format!("{rows} × {}", t.cols));
        self.failed()?;
        self.check(t);
        Ok(self.tensors[t.id][..rows * t.cols].to_vec())
    }

    fn linear(&mut self, x: Tensor, w: &Linear, groups: &[RowGroup], epi: Epilogue, out: Tensor) {
        let _t = profile::timer(&self.profile, "linear", || {
            let rows: usize = groups.iter().map(|g| g.rows).sum();
            let g = if groups.len() > 1 { format!(" in {} groups", groups.len()) } else { String::new() };
            format!("{rows} × {} → {}{g}", w.in_dim, w.out_dim)
        });
        debug_assert_eq!(x.cols, w.in_dim);
        debug_assert_eq!(out.cols, w.out_dim);
        let mut y = self.take(out);
        let xs = &self.tensors[x.id];
        let bias = &self.tensors[w.bias.id];
        let (k, n) = (w.in_dim, w.out_dim);
        let ws = match &self.weights[w.weight] {
            Weights::F32(ws) => ws,
            Weights::Bf16(mats) => {
                for g in groups.iter().filter(|g| g.rows > 0) {
                    let xg = &xs[g.x_row * k..(g.x_row + g.rows) * k];
                    let yg = &mut y[g.out_row * n..(g.out_row + g.rows) * n];
                    let e = bf16::Epilogue {
                        bias: Some(&bias[g.index * n..(g.index + 1) * n]),
                        act: epi.act,
                        accumulate: epi.accumulate,
                    };
                    // The epilogue runs per tile inside the kernel: no second pass over `y`.
                    bf16::matmul_with(self.kernel, xg, g.rows, &mats[g.index], yg, n, &e);
                }
                self.put(out, y);
                return;
            }
        };
        for g in groups {
            if g.rows == 0 {
                continue;
            }
            let xg = &xs[g.x_row * k..(g.x_row + g.rows) * k];
            let wg = &ws[g.index * k * n..(g.index + 1) * k * n];
            let bg = &bias[g.index * n..(g.index + 1) * n];
            let yg = &mut y[g.out_row * n..(g.out_row + g.rows) * n];
            if epi.accumulate && epi.act != Activation::None {
                let mut tmp = vec![0.0; g.rows * n];
                gemm::matmul_xwt(xg, g.rows, k, wg, n, &mut tmp, n, false);
                ops::bias_act(&mut tmp, bg, epi.act);
                yg.iter_mut().zip(&tmp).for_each(|(a, b)| *a += b);
            } else {
                gemm::matmul_xwt(xg, g.rows, k, wg, n, yg, n, epi.accumulate);
                ops::bias_act(yg, bg, epi.act);
            }
        }
        self.put(out, y);
    }

    fn norm(&mut self, x: Tensor, rows: usize, n: &Norm, out: Tensor) {
        let _t = profile::timer(&self.profile, "norm", || format!("{rows} × {}", x.cols));
        if !self.ok(checks::norm(x, rows, n, out)) {
            return;
        }
        let mut y = self.take(out);
        let src = if x == out { &y.clone() } else { &self.tensors[x.id] };
        let d = x.cols;
        let args = ops::NormArgs {
            kind: n.kind,
            eps: n.eps,
            scale: match n.scale {
                NormScale::None => None,
                NormScale::Weight(w) => Some((self.vector(w, d), false)),
                NormScale::OnePlusWeight(w) => Some((self.vector(w, d), true)),
            },
            bias: n.bias.map(|b| self.vector(b, d)),
            modulation: n.modulation.map(|m| {
                let row = TableRow { table: m.table, row: m.row, col: 0 };
                (
                    self.vector(TableRow { col: m.scale_col, ..row }, d),
                    self.vector(TableRow { col: m.shift_col, ..row }, d),
                )
            }),
        };
        ops::norm(&src[..rows * d], d, &args, &mut y[..rows * d]);
        self.put(out, y);
    }

    fn attention(&mut self, q: Tensor, k: Tensor, v: Tensor, out: Tensor, spec: &AttnSpec) {
        let _t = profile::timer(&self.profile, "attention", || {
            let keys = spec.kv_len + if spec.own.is_some() { spec.q_len } else { 0 };
            format!(
                "{}×{} q, {keys} keys, {}/{} heads × {}",
                spec.n_seq, spec.q_len, spec.heads, spec.kv_heads, spec.head_dim
            )
        });
        if !self.ok(checks::attention(q, k, v, out, spec)) {
            return;
        }
        let mut o = self.take(out);
        let t = &self.tensors;
        let args = ops::AttnArgs {
            q: (&t[q.id], q.cols),
            k: (&t[k.id], k.cols),
            v: (&t[v.id], v.cols),
            key_mask: spec.key_mask.map(|m| &t[m.id][..]),
            own: spec.own.map(|own| {
                (
                    (&t[own.k.id][..], own.k.cols),
                    (&t[own.v.id][..], own.v.cols),
                    own.mask.map(|m| &t[m.id][..]),
                )
            }),
        };
        ops::attention(&args, &mut o, out.cols, spec);
        self.put(out, o);
    }

    fn rope(&mut self, x: Tensor, row0: usize, rows: usize, heads: usize, table: Tensor) {
        let _t = profile::timer(&self.profile, "rope", || format!("{rows} × {}", x.cols));
        if !self.ok(checks::rope(x, row0, rows, heads, table)) {
            return;
        }
        let mut d = self.take(x);
        ops::rope(&mut d, x.cols, row0, rows, heads, &self.tensors[table.id], table.cols);
        self.put(x, d);
    }

    fn gated_activation(&mut self, x: Tensor, rows: usize, act: Activation, out: Tensor) {
        let _t = profile::timer(&self.profile, "gated_activation", || format!("{rows} × {}", out.cols));
        if !self.ok(checks::gated_activation(x, rows, out)) {
            return;
        }
        let mut o = self.take(out);
        let f = out.cols;
        ops::gated_activation(&self.tensors[x.id][..rows * 2 * f], &mut o[..rows * f], f, act);
        self.put(out, o);
    }

    fn gated_residual(&mut self, y: Tensor, dst: Tensor, rows: usize, gate: TableRow) {
        let _t = profile::timer(&self.profile, "gated_residual", || format!("{rows} × {}", dst.cols));
        if !self.ok(checks::gated_residual(y, dst, rows, gate)) {
            return;
        }
        let mut d = self.take(dst);
        let c = dst.cols;
        let g = self.vector(gate, c);
        let ys = &self.tensors[y.id][..rows * c];
        for (dr, yr) in d[..rows * c].chunks_mut(c).zip(ys.chunks(c)) {
            dr.iter_mut().zip(yr).zip(g).for_each(|((d, y), g)| *d += y * g);
        }
        self.put(dst, d);
    }

    fn copy_rows(&mut self, src: Tensor, src_row: usize, dst: Tensor, dst_row: usize, rows: usize) {
        let _t = profile::timer(&self.profile, "copy_rows", || format!("{rows} × {}", src.cols));
        debug_assert_eq!(src.cols, dst.cols);
        let c = src.cols;
        if src.id == dst.id {
            self.tensors[dst.id].copy_within(src_row * c..(src_row + rows) * c, dst_row * c);
        } else {
            let mut d = self.take(dst);
            d[dst_row * c..(dst_row + rows) * c]
                .copy_from_slice(&self.tensors[src.id][src_row * c..(src_row + rows) * c]);
            self.put(dst, d);
        }
    }

    fn add_bias_act(&mut self, x: Tensor, table: Tensor, groups: &[BiasRows], act: Activation) {
        let _t = profile::timer(&self.profile, "add_bias_act", || {
            format!("{} × {}", groups.iter().map(|g| g.rows).sum::<usize>(), x.cols)
        });
        let mut d = self.take(x);
        let tab = &self.tensors[table.id];
        let c = x.cols;
        for g in groups {
            let b = &tab[g.table_row * c..(g.table_row + 1) * c];
            ops::bias_act(&mut d[g.x_row * c..(g.x_row + g.rows) * c], b, act);
        }
        self.put(x, d);
    }

    fn add_rows(&mut self, src: Tensor, src_row: usize, dst: Tensor, dst_row: usize, rows: usize) {
        let _t = profile::timer(&self.profile, "add_rows", || format!("{rows} × {}", src.cols));
        debug_assert_eq!(src.cols, dst.cols);
        let c = src.cols;
        let mut d = self.take(dst);
        let s = &self.tensors[src.id][src_row * c..(src_row + rows) * c];
        d[dst_row * c..(dst_row + rows) * c].iter_mut().zip(s).for_each(|(a, b)| *a += b);
        self.put(dst, d);
    }

    fn mix_rows(&mut self, x: Tensor, m: Tensor, starts: &[usize], out: Tensor) {
        let _t =
            profile::timer(&self.profile, "mix_rows", || format!("{} × {}", starts.len() * m.rows, x.cols));
        debug_assert_eq!(m.rows, m.cols);
        let mut o = self.take(out);
        ops::mix_rows(&self.tensors[x.id], &self.tensors[m.id], m.rows, x.cols, starts, &mut o);
        self.put(out, o);
    }

    fn activation(&mut self, x: Tensor, rows: usize, act: Activation, out: Tensor) {
        let _t = profile::timer(&self.profile, "activation", || format!("{rows} × {}", x.cols));
        let mut d = self.take(out);
        if x != out {
            d[..rows * x.cols].copy_from_slice(&self.tensors[x.id][..rows * x.cols]);
        }
        let zero = vec![0.0; x.cols];
        ops::bias_act(&mut d[..rows * x.cols], &zero, act);
        self.put(out, d);
    }

    fn scale(&mut self, x: Tensor, rows: usize, factor: f32, out: Tensor) {
        let _t = profile::timer(&self.profile, "scale", || format!("{rows} × {}", x.cols));
        if !self.ok(checks::scale(x, rows, factor, out)) {
            return;
        }
        let n = rows * x.cols;
        if x == out {
            self.tensors[x.id][..n].iter_mut().for_each(|v| *v *= factor);
        } else {
            let mut o = self.take(out);
            o[..n].iter_mut().zip(&self.tensors[x.id][..n]).for_each(|(o, v)| *o = v * factor);
            self.put(out, o);
        }
    }

    fn pixel_shuffle(&mut self, x: Tensor, images: usize, side: usize, factor: usize, out: Tensor) {
        let _t =
            profile::timer(&self.profile, "pixel_shuffle", || format!("{images} × {side}² × {}", x.cols));
        if !self.ok(checks::pixel_shuffle(x, images, side, factor, out)) {
            return;
        }
        let mut o = self.take(out);
        ops::pixel_shuffle(&self.tensors[x.id], x.cols, images, side, factor, &mut o);
        self.put(out, o);
    }

    fn guided_euler(&mut self, a: Tensor, v: Tensor, weights: &[f32], dt: f32) {
        let _t = profile::timer(&self.profile, "guided_euler", || format!("{} × {}", a.rows, a.cols));
        let mut ad = self.take(a);
        let vd = &self.tensors[v.id];
        let n = a.rows * a.cols;
        for (i, x) in ad[..n].iter_mut().enumerate() {
            let mut acc = 0.0f32;
            for (s, &w) in weights.iter().enumerate() {
                acc += w * vd[s * n + i];
            }
            *x += dt * acc;
        }
        self.put(a, ad);
    }
}

#[cfg(test)]
mod tests;
