//! The dozen operations the model code drives. The forward pass and the sampling schedule are written
//! once in [`crate::model`] against this trait; the CPU backend executes each call eagerly, the GPU
//! backend records them into one command buffer per chunk and runs them at [`Backend::read`].
//!
//! Tensors are handles into backend-owned storage: 2-D row-major `[rows, cols]` f32 activations.
//! A sequence batch is laid out `[stream][batch item][token]` along the rows, so "the first n rows"
//! is the coherent stream and a fork is one row copy.

use crate::error::{Error, Result};
use crate::weights::HostData;

/// A handle to a backend tensor of `rows × cols` f32 (activation or bias table).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Tensor {
    pub id: usize,
    pub rows: usize,
    pub cols: usize,
}

/// A linear layer's weights on the backend: `count` matrices (1 for `nn.Linear`, E for a
/// category-specific linear) mapping `in_dim → out_dim`, and a bias tensor `[count, out_dim]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Linear {
    pub weight: usize,
    pub bias: Tensor,
    pub count: usize,
    pub in_dim: usize,
    pub out_dim: usize,
}

/// How host weights are laid out when uploaded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightLayout {
    /// `nn.Linear`: `[count, out, in]`, y = x Wᵀ + b.
    OutIn,
    /// GR00T's category-specific linear: `[count, in, out]`, y = x W + b.
    InOut,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Activation {
    None,
    /// GELU with the tanh approximation (diffusers' "gelu-approximate").
    GeluTanh,
    /// SiLU / swish.
    Silu,
    Relu,
}

/// What a linear does with its result.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Epilogue {
    pub act: Activation,
    /// `out += act(xWᵀ + b)` instead of `out = act(xWᵀ + b)`: the residual add.
    pub accumulate: bool,
}

impl Epilogue {
    pub const NONE: Epilogue = Epilogue { act: Activation::None, accumulate: false };
    pub const RESIDUAL: Epilogue = Epilogue { act: Activation::None, accumulate: true };
    pub const fn act(act: Activation) -> Self {
        Epilogue { act, accumulate: false }
    }
}

/// A run of rows that one matrix of a linear maps: `rows` input rows from `x_row` to output rows
/// from `out_row`, with matrix `index` (the embodiment for category-specific linears, else 0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RowGroup {
    pub x_row: usize,
    pub out_row: usize,
    pub rows: usize,
    pub index: usize,
}

impl RowGroup {
    pub fn all(rows: usize) -> [RowGroup; 1] {
        [RowGroup { x_row: 0, out_row: 0, rows, index: 0 }]
    }
}

/// AdaLN modulation read from a table: `out = LN(x) · (1 + T[row, scale_col..+D]) + T[row, shift_col..+D]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Modulation {
    pub table: Tensor,
    pub row: usize,
    pub scale_col: usize,
    pub shift_col: usize,
}

/// Multi-head attention over `n_seq` query sequences of `q_len` rows each, consecutive in `q` and
/// `out` from row `q_row0`. Query sequence j reads key/value sequence `j % n_kv_seq` (`kv_len` rows
/// each, from row 0 of `k` and `v`), which lets the streams of a batch share one cross-attention K/V
/// cache. Sequences `j >= identity_from` use the identity attention map: their output is their own
/// V rows (the same rows of `v` as their queries, so `kv_len == q_len`), and their Q/K rows are
/// neither needed nor read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AttnSpec {
    pub n_seq: usize,
    pub q_len: usize,
    pub n_kv_seq: usize,
    pub kv_len: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub identity_from: usize,
    pub q_row0: usize,
}

/// One row of a bias table added to a run of rows, then an activation: `x[r] = act(x[r] + T[row])`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct BiasRows {
    pub x_row: usize,
    pub rows: usize,
    pub table_row: usize,
}

/// The contract of [`Backend::upload_weights`]' sizes, checked by every backend.
pub fn check_linear_sizes(
    weight: &HostData,
    bias: &[f32],
    count: usize,
    in_dim: usize,
    out_dim: usize,
) -> Result<()> {
    if weight.len() != count * in_dim * out_dim || bias.len() != count * out_dim {
        return Err(Error::InvalidArgument(format!(
            "internal: linear {count}×{in_dim}→{out_dim} given {} weights and {} biases",
            weight.len(),
            bias.len()
        )));
    }
    Ok(())
}

pub trait Backend {
    /// Human-readable name of the device (for `info` and `bench`).
    fn device_name(&self) -> String;

    /// A new zero-filled tensor.
    fn tensor(&mut self, rows: usize, cols: usize) -> Result<Tensor>;
    /// Uploads `count` matrices of `in_dim → out_dim` plus biases `[count, out_dim]`, from the dtype
    /// the checkpoint stored them in (the backend converts once, to what it computes with).
    fn upload_weights(
        &mut self,
        weight: HostData,
        bias: Vec<f32>,
        layout: WeightLayout,
        count: usize,
        in_dim: usize,
        out_dim: usize,
    ) -> Result<Linear>;
    /// [`Backend::upload_weights`] from f32 values.
    fn upload_linear(
        &mut self,
        weight: Vec<f32>,
        bias: Vec<f32>,
        layout: WeightLayout,
        count: usize,
        in_dim: usize,
        out_dim: usize,
    ) -> Result<Linear> {
        self.upload_weights(HostData::F32(weight), bias, layout, count, in_dim, out_dim)
    }
    /// Overwrites a tensor's leading rows with host data (`data.len()` a multiple of `cols`).
    fn write(&mut self, t: Tensor, data: &[f32]) -> Result<()>;
    /// Waits for everything recorded so far and returns the first `rows` rows of a tensor.
    fn read(&mut self, t: Tensor, rows: usize) -> Result<Vec<f32>>;

    /// `out[g.out_row + r] = epi(x[g.x_row + r] · W[g.index]ᵀ + b[g.index])` for every group.
    fn linear(&mut self, x: Tensor, w: &Linear, groups: &[RowGroup], epi: Epilogue, out: Tensor);
    /// LayerNorm without affine parameters over the first `rows` rows, optionally AdaLN-modulated.
    fn layer_norm(&mut self, x: Tensor, rows: usize, eps: f32, modulation: Option<Modulation>, out: Tensor);
    /// Fused multi-head attention (softmax scale 1/sqrt(head_dim)); see [`AttnSpec`].
    fn attention(&mut self, q: Tensor, k: Tensor, v: Tensor, out: Tensor, spec: &AttnSpec);
    /// `dst[dst_row..+rows] = src[src_row..+rows]` (same width). `src` may be `dst` if the ranges are disjoint.
    fn copy_rows(&mut self, src: Tensor, src_row: usize, dst: Tensor, dst_row: usize, rows: usize);
    /// `x[r] = act(x[r] + table[g.table_row])` for the rows of every group.
    fn add_bias_act(&mut self, x: Tensor, table: Tensor, groups: &[BiasRows], act: Activation);
    /// `dst[dst_row..+rows] += src[src_row..+rows]` (same width, different tensors).
    fn add_rows(&mut self, src: Tensor, src_row: usize, dst: Tensor, dst_row: usize, rows: usize);
    /// Token mixing along rows: for each start row g, `out[g+i] = Σ_j m[i, j] · x[g+j]` with `m` an
    /// `n × n` tensor (e.g. a Gaussian filter along time). `out` differs from `x`.
    fn mix_rows(&mut self, x: Tensor, m: Tensor, starts: &[usize], out: Tensor);
    /// Elementwise activation of the first `rows` rows: `out = act(x)`.
    fn activation(&mut self, x: Tensor, rows: usize, act: Activation, out: Tensor);
    /// The guided Euler update: `a[r] += dt · Σ_s weights[s] · v[s·R + r]` over the R = `a.rows` rows.
    fn guided_euler(&mut self, a: Tensor, v: Tensor, weights: &[f32], dt: f32);
}
