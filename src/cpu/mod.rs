//! The CPU backend: executes each [`Backend`] call eagerly on host memory, using both cores.
//!
//! Weights are stored `[count, out, in]` (category-specific ones are transposed at upload) so that a
//! single small-M kernel, `y = x·Wᵀ`, streams every weight row once for all rows of the batch.

pub mod bf16;
pub mod gemm;
mod ops;

use crate::backend::{
    check_linear_sizes, Activation, AttnSpec, Backend, BiasRows, Epilogue, Linear, Modulation, RowGroup,
    Tensor, WeightLayout,
};
use crate::error::{Error, Result};

#[derive(Default)]
pub struct CpuBackend {
    tensors: Vec<Vec<f32>>,
    shapes: Vec<(usize, usize)>,
    weights: Vec<Vec<f32>>,
}

impl CpuBackend {
    pub fn new() -> Self {
        Self::default()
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
}

impl Backend for CpuBackend {
    fn device_name(&self) -> String {
        let threads = rayon::current_num_threads();
        format!("cpu ({threads} threads)")
    }

    fn tensor(&mut self, rows: usize, cols: usize) -> Result<Tensor> {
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
        let weight = weight.into_f32();
        let w = match layout {
            WeightLayout::OutIn => weight,
            WeightLayout::InOut => ops::transpose_each(&weight, count, in_dim, out_dim),
        };
        self.weights.push(w);
        let b = self.tensor(count, out_dim)?;
        self.put(b, bias);
        Ok(Linear { weight: self.weights.len() - 1, bias: b, count, in_dim, out_dim })
    }

    fn write(&mut self, t: Tensor, data: &[f32]) -> Result<()> {
        self.check(t);
        let dst = &mut self.tensors[t.id];
        if data.len() > dst.len() || !data.len().is_multiple_of(t.cols) {
            return Err(Error::InvalidArgument(format!(
                "internal: writing {} values into a {}×{} tensor",
                data.len(),
                t.rows,
                t.cols
            )));
        }
        dst[..data.len()].copy_from_slice(data);
        Ok(())
    }

    fn read(&mut self, t: Tensor, rows: usize) -> Result<Vec<f32>> {
        self.check(t);
        Ok(self.tensors[t.id][..rows * t.cols].to_vec())
    }

    fn linear(&mut self, x: Tensor, w: &Linear, groups: &[RowGroup], epi: Epilogue, out: Tensor) {
        debug_assert_eq!(x.cols, w.in_dim);
        debug_assert_eq!(out.cols, w.out_dim);
        let mut y = self.take(out);
        let xs = &self.tensors[x.id];
        let ws = &self.weights[w.weight];
        let bias = &self.tensors[w.bias.id];
        let (k, n) = (w.in_dim, w.out_dim);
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

    fn layer_norm(&mut self, x: Tensor, rows: usize, eps: f32, modulation: Option<Modulation>, out: Tensor) {
        let mut y = self.take(out);
        let src = if x == out { &y.clone() } else { &self.tensors[x.id] };
        let m = modulation.map(|m| {
            let tab = &self.tensors[m.table.id];
            let row = &tab[m.row * m.table.cols..(m.row + 1) * m.table.cols];
            (&row[m.scale_col..m.scale_col + x.cols], &row[m.shift_col..m.shift_col + x.cols])
        });
        ops::layer_norm(&src[..rows * x.cols], x.cols, eps, m, &mut y[..rows * x.cols]);
        self.put(out, y);
    }

    fn attention(&mut self, q: Tensor, k: Tensor, v: Tensor, out: Tensor, spec: &AttnSpec) {
        let mut o = self.take(out);
        ops::attention(&self.tensors[q.id], &self.tensors[k.id], &self.tensors[v.id], &mut o, spec);
        self.put(out, o);
    }

    fn copy_rows(&mut self, src: Tensor, src_row: usize, dst: Tensor, dst_row: usize, rows: usize) {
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
        debug_assert_eq!(src.cols, dst.cols);
        let c = src.cols;
        let mut d = self.take(dst);
        let s = &self.tensors[src.id][src_row * c..(src_row + rows) * c];
        d[dst_row * c..(dst_row + rows) * c].iter_mut().zip(s).for_each(|(a, b)| *a += b);
        self.put(dst, d);
    }

    fn mix_rows(&mut self, x: Tensor, m: Tensor, starts: &[usize], out: Tensor) {
        debug_assert_eq!(m.rows, m.cols);
        let mut o = self.take(out);
        ops::mix_rows(&self.tensors[x.id], &self.tensors[m.id], m.rows, x.cols, starts, &mut o);
        self.put(out, o);
    }

    fn activation(&mut self, x: Tensor, rows: usize, act: Activation, out: Tensor) {
        let mut d = self.take(out);
        if x != out {
            d[..rows * x.cols].copy_from_slice(&self.tensors[x.id][..rows * x.cols]);
        }
        let zero = vec![0.0; x.cols];
        ops::bias_act(&mut d[..rows * x.cols], &zero, act);
        self.put(out, d);
    }

    fn guided_euler(&mut self, a: Tensor, v: Tensor, weights: &[f32], dt: f32) {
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
