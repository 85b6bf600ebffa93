//! The operations every model family drives. Each family's forward pass ([`crate::models`]) and the
//! sampling schedule ([`crate::sampler`]) are written once against this trait; the CPU backend executes each call eagerly, the GPU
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

/// A vector read from one row of a tensor: `table[row, col..col + n]`, n given by the op (a norm's
/// width, a gate's width). Lets a model keep many per-layer vectors in one table tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TableRow {
    pub table: Tensor,
    pub row: usize,
    pub col: usize,
}

impl TableRow {
    /// Row 0 of `t` from column 0 (a `[1, D]` weight).
    pub fn of(t: Tensor) -> Self {
        TableRow { table: t, row: 0, col: 0 }
    }
}

/// Which statistic a [`Norm`] divides by (over the row's D values, accumulated in f64 on the CPU
/// and f32 on the GPU, as torch upcasts to f32; eps inside the square root).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NormKind {
    /// LayerNorm: `n = (x − mean(x)) / sqrt(var(x) + eps)`, biased variance (torch's `nn.LayerNorm`).
    Layer,
    /// RMSNorm: `n = x / sqrt(mean(x²) + eps)` (Llama's and Gemma's RMSNorm, openpi's adaRMS).
    Rms,
}

/// The elementwise scale of a [`Norm`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum NormScale {
    /// No weight (GR00T's AdaLN and `norm_out`, openpi's adaRMS, `elementwise_affine=False`).
    None,
    /// `n · w`: torch's `nn.LayerNorm` weight, Llama/SmolVLM's `LlamaRMSNorm`.
    Weight(TableRow),
    /// `n · (1 + w)`: Gemma's `GemmaRMSNorm` (π0, π0.5), whose weights are stored around 0.
    OnePlusWeight(TableRow),
}

/// One normalisation of D = `x.cols` values per row: `y = n · scale + bias`, then, with a
/// modulation, `y = y · (1 + T[row, scale_col..]) + T[row, shift_col..]` (n from [`NormKind`]).
///
/// Who uses what:
/// - GR00T-N1/N1.5/N1.6/N1.7 DiT blocks: `Layer`, no weight, AdaLN-modulated (eps 1e-5), and the
///   output `norm_out` (eps 1e-6) modulated from `proj_out_1` ([`Backend::layer_norm`]);
/// - GR00T-N1.5+ `vlln` and the VL self-attention blocks: `Layer` with `Weight` and `bias` (eps 1e-5);
/// - SmolVLA (Llama expert): `Rms` with `Weight` (eps = the config's `rms_norm_eps`, 1e-5);
/// - π0 (Gemma expert): `Rms` with `OnePlusWeight` (eps 1e-6);
/// - π0.5 (adaRMS expert): `Rms`, no weight, modulated from the time-conditioned table whose row
///   holds (scale, shift, gate); the gate goes to [`Backend::gated_residual`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Norm {
    pub kind: NormKind,
    pub eps: f32,
    pub scale: NormScale,
    /// Added after the scale (LayerNorm's affine bias).
    pub bias: Option<TableRow>,
    pub modulation: Option<Modulation>,
}

impl Norm {
    /// LayerNorm without affine parameters or modulation.
    pub fn layer(eps: f32) -> Self {
        Norm { kind: NormKind::Layer, eps, scale: NormScale::None, bias: None, modulation: None }
    }
    /// RMSNorm without weight or modulation.
    pub fn rms(eps: f32) -> Self {
        Norm { kind: NormKind::Rms, eps, scale: NormScale::None, bias: None, modulation: None }
    }
}

/// Multi-head attention (softmax scale `1/sqrt(head_dim)`) of `n_seq` query sequences of `q_len` rows,
/// consecutive in `q` and `out` from row `q_row0`: query row i of sequence j is row
/// `q_row0 + j·q_len + i`. Every row of a sequence attends to
///
/// 1. the *cached* part: key/value sequence `j % n_kv_seq`, rows `(j % n_kv_seq)·kv_len ..+kv_len` of
///    `k` and `v` (so the streams and batch items of a batch can share one cache), optionally
///    masked per key by `key_mask` (`[n_kv_seq, kv_len]`, 0 = masked, anything else = attended);
/// 2. then, with `own`, the sequence's *own* part: rows `q_row0 + j·q_len ..+q_len` of `own.k` and
///    `own.v` (the same rows as its queries), optionally masked by `own.mask` (`[q_len, q_len]`,
///    row = query i, column = own key t, 0 = masked; shared by all sequences).
///
/// Heads: query head h (columns `h·head_dim..` of `q` and `out`) reads K/V head
/// `h / (heads / kv_heads)` (columns `that·head_dim..` of `k`, `v`, `own.k`, `own.v`): `kv_heads ==
/// heads` is multi-head attention, 1 multi-query (π0), any divisor of `heads` grouped-query
/// (SmolVLA). Row strides are each tensor's own `cols`.
///
/// The softmax runs over the unmasked keys of both parts together; a row with no unmasked key gets
/// zeros, never NaN (torch would give a uniform average: models reject such inputs first). The CPU
/// backend reads no masked key of the cached part (masked own keys may be read with weight 0); the
/// GPU backend may read masked keys' K/V rows (with weight 0), so those rows must hold finite
/// values, as any tensor written or computed before does.
///
/// Identity map (ACG's incoherent streams): rows `i >= identity_row0` of sequences
/// `j >= identity_from` output their own V, `out[row, h·hd..] = V[row, kvh(h)·hd..]`, with V = `own.v`,
/// or `v` itself when there is no own part (GR00T's self-attention, written as a cache over the
/// sequences themselves: `n_kv_seq == n_seq`, `kv_len == q_len`). Their Q/K rows are neither needed
/// nor read; the rows before `identity_row0` attend normally (π0's state row) and read the K/V
/// their masks admit.
///
/// `out` must be a tensor other than `q`, `k`, `v`, `own.k`, `own.v` and the masks.
///
/// Who uses what:
/// - GR00T cross-attention: cached part = the VL K/V (`n_kv_seq` = batch), no own part; N1.6/N1.7's
///   AlternateVLDiT sets `key_mask` to image (or non-image) tokens & the backbone mask;
/// - GR00T self-attention: cached part over the sequences themselves (see above), identity from the
///   incoherent streams on;
/// - SmolVLA cross-attention layers: cached = the VLM prefix K/V through the expert's k/v
///   projections, `key_mask` = the prefix padding, `kv_heads` = the config's KV heads;
/// - SmolVLA self-attention layers: cached = the prefix K/V with its padding mask, `own` = the action
///   tokens with the causal `[q_len, q_len]` mask;
/// - π0: cached = the PaliGemma prefix K/V (padding mask), `own` = state + action tokens with the
///   block-causal mask (the state row sees no action row), `kv_heads = 1`, `head_dim = 256`,
///   `identity_row0 = 1` (the state row stays normal);
/// - π0.5: as π0 with the action tokens only (`own.mask` `None`: all attend), `identity_row0 = 0`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AttnSpec {
    pub n_seq: usize,
    pub q_len: usize,
    pub n_kv_seq: usize,
    /// Rows per cached key/value sequence (0: no cached part).
    pub kv_len: usize,
    pub heads: usize,
    /// K/V heads; divides `heads`.
    pub kv_heads: usize,
    pub head_dim: usize,
    pub identity_from: usize,
    /// First row of an identity sequence that uses the identity map (0: all of them).
    pub identity_row0: usize,
    pub q_row0: usize,
    /// `[n_kv_seq, kv_len]`, 0 = masked.
    pub key_mask: Option<Tensor>,
    pub own: Option<OwnKv>,
}

/// The own part of an attention: K/V rows at the queries' rows, and an optional `[q_len, q_len]`
/// mask (0 = masked); see [`AttnSpec`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct OwnKv {
    pub k: Tensor,
    pub v: Tensor,
    pub mask: Option<Tensor>,
}

impl AttnSpec {
    /// Multi-head attention over a cached part: `kv_heads = heads`, no masks, no own part, no
    /// identity sequences, queries from row 0. Set other fields with struct update syntax.
    pub fn new(
        n_seq: usize,
        q_len: usize,
        n_kv_seq: usize,
        kv_len: usize,
        heads: usize,
        head_dim: usize,
    ) -> Self {
        AttnSpec {
            n_seq,
            q_len,
            n_kv_seq,
            kv_len,
            heads,
            kv_heads: heads,
            head_dim,
            identity_from: n_seq,
            identity_row0: 0,
            q_row0: 0,
            key_mask: None,
            own: None,
        }
    }

    /// Query heads per K/V head.
    pub fn group(&self) -> usize {
        self.heads / self.kv_heads.max(1)
    }

    /// Whether row i of sequence j uses the identity map.
    pub fn is_identity(&self, j: usize, i: usize) -> bool {
        j >= self.identity_from && i >= self.identity_row0
    }

    /// Checks the spec against the tensors it reads and writes (a model bug otherwise, which the
    /// backends report as an error at the next read).
    pub fn check(&self, q: Tensor, k: Tensor, v: Tensor, out: Tensor) -> std::result::Result<(), String> {
        let s = self;
        let bad = |m: String| Err(format!("attention {s:?}: {m}"));
        if s.heads == 0 || s.kv_heads == 0 || !s.heads.is_multiple_of(s.kv_heads) {
            return bad(format!("kv_heads {} does not divide heads {}", s.kv_heads, s.heads));
        }
        let inputs = [Some(q), Some(k), Some(v), s.key_mask, s.own.map(|o| o.k), s.own.map(|o| o.v)];
        if inputs.iter().flatten().chain(s.own.and_then(|o| o.mask).as_ref()).any(|t| t.id == out.id) {
            return bad("out is also an input".into());
        }
        let (qw, kvw) = (s.heads * s.head_dim, s.kv_heads * s.head_dim);
        let q_rows = s.q_row0 + s.n_seq * s.q_len;
        let normal = s.identity_from.min(s.n_seq) > 0 || (s.identity_from < s.n_seq && s.identity_row0 > 0);
        let identity = s.identity_from < s.n_seq && s.identity_row0 < s.q_len;
        if out.cols < qw || out.rows < q_rows {
            return bad(format!("out is {}×{}", out.rows, out.cols));
        }
        if normal && (q.cols < qw || q.rows < q_rows) {
            return bad(format!("q is {}×{}", q.rows, q.cols));
        }
        if normal && s.kv_len > 0 {
            let rows = s.n_kv_seq * s.kv_len;
            if s.n_kv_seq == 0 || k.cols < kvw || v.cols < kvw || k.rows < rows || v.rows < rows {
                return bad(format!("k is {}×{}, v {}×{}", k.rows, k.cols, v.rows, v.cols));
            }
            if let Some(m) = s.key_mask {
                if m.rows < s.n_kv_seq || m.cols != s.kv_len {
                    return bad(format!("key mask is {}×{}", m.rows, m.cols));
                }
            }
        }
        match s.own {
            Some(o) => {
                if o.k.cols < kvw || o.v.cols < kvw || o.k.rows < q_rows || o.v.rows < q_rows {
                    return bad(format!("own k is {}×{}, v {}×{}", o.k.rows, o.k.cols, o.v.rows, o.v.cols));
                }
                if let Some(m) = o.mask {
                    if m.rows != s.q_len || m.cols != s.q_len {
                        return bad(format!("own mask is {}×{}", m.rows, m.cols));
                    }
                }
            }
            None if identity && (v.cols < kvw || v.rows < q_rows) => {
                return bad(format!("identity rows read v ({}×{}) at the query rows", v.rows, v.cols));
            }
            None => {}
        }
        Ok(())
    }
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
        return Err(Error::Internal(format!(
            "linear {count}×{in_dim}→{out_dim} given {} weights and {} biases",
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
    /// Normalises the first `rows` rows of `x` into `out` (which may be `x`); see [`Norm`].
    fn norm(&mut self, x: Tensor, rows: usize, norm: &Norm, out: Tensor);
    /// LayerNorm without affine parameters over the first `rows` rows, optionally AdaLN-modulated
    /// (GR00T's DiT blocks): [`Backend::norm`] with [`Norm::layer`].
    fn layer_norm(&mut self, x: Tensor, rows: usize, eps: f32, modulation: Option<Modulation>, out: Tensor) {
        self.norm(x, rows, &Norm { modulation, ..Norm::layer(eps) }, out);
    }
    /// Fused multi-head attention; see [`AttnSpec`].
    fn attention(&mut self, q: Tensor, k: Tensor, v: Tensor, out: Tensor, spec: &AttnSpec);
    /// Rotary position embedding in place, rotate-half convention (LeRobot's `apply_rope`,
    /// transformers' `rotate_half`): on rows `row0 .. row0 + rows` of `x`, for each of `heads` heads
    /// (columns `h·d ..+d`, d = `table.cols`, even) with x1 = its first d/2 values and x2 the rest,
    /// `x1 ← x1·cos − x2·sin`, `x2 ← x2·cos + x1·sin`, where row `row0 + r` reads
    /// `[cos_0..cos_{d/2−1}, sin_0..sin_{d/2−1}]` from row `r % table.rows` of `table` (one row per
    /// position of a sequence, repeated over the streams of a batch). The model builds the table from
    /// its positions in f32 as torch does (`radians = pos / 10000^(2i/d)`).
    ///
    /// SmolVLA: queries and keys of the VLM prefix, and of the expert in self-attention layers; in
    /// cross-attention layers the expert's queries only, their positions restarted at 0 (the cached
    /// keys were rotated in the prefix pass). π0/π0.5: queries and keys of prefix and suffix.
    fn rope(&mut self, x: Tensor, row0: usize, rows: usize, heads: usize, table: Tensor);
    /// Gated MLP activation of a fused gate|up projection: for the first `rows` rows and j < F =
    /// `out.cols`, `out[r, j] = act(x[r, j]) · x[r, F + j]` (`x.cols == 2F`, `out` another tensor).
    /// SmolVLA (Llama MLP): SiLU; π0/π0.5 (Gemma GeGLU): GELU-tanh.
    fn gated_activation(&mut self, x: Tensor, rows: usize, act: Activation, out: Tensor);
    /// Gated residual: `dst[r] += y[r] ⊙ g` for the first `rows` rows, with
    /// g = `gate.table[gate.row, gate.col ..+D]`, D = `dst.cols` = `y.cols` (`y` another tensor).
    /// π0.5's adaRMS blocks, after attention and after the MLP, with the gate third of the
    /// modulation row (openpi's `_gated_residual`: no sigmoid).
    fn gated_residual(&mut self, y: Tensor, dst: Tensor, rows: usize, gate: TableRow);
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
    /// `out[r] = factor · x[r]` for the first `rows` rows (`out` may be `x`): SmolVLA's
    /// `img_emb · √width` of the connector's output.
    fn scale(&mut self, x: Tensor, rows: usize, factor: f32, out: Tensor);
    /// Space-to-depth of square token grids (SmolVLM/Idefics3's connector `pixel_shuffle`): `x`
    /// holds `images` grids of `side × side` tokens of C = `x.cols` values, row-major (token
    /// `(i, y, x)` at row `i·side² + y·side + x`); with f = `factor` (dividing `side`) and s = side/f,
    /// `out` gets `images · s²` rows of `f²·C`:
    /// `out[i·s² + y'·s + x', (a·f + b)·C + c] = x[i·side² + (y'·f + a)·side + x'·f + b, c]`,
    /// the f × f block of tokens under output token (y', x') concatenated row by row.
    fn pixel_shuffle(&mut self, x: Tensor, images: usize, side: usize, factor: usize, out: Tensor);
}

/// The checks of the newer ops' arguments, shared by both backends. A failure is a model bug: the
/// op records it and does nothing, and the next `read`/`write`/`tensor` returns it as an error.
pub mod checks {
    use super::{AttnSpec, Norm, NormScale, TableRow, Tensor};

    fn vector(what: &str, v: TableRow, n: usize) -> Result<(), String> {
        if v.row >= v.table.rows || v.col + n > v.table.cols {
            return Err(format!(
                "{what} reads {n} values from row {} column {} of a {}×{} tensor",
                v.row, v.col, v.table.rows, v.table.cols
            ));
        }
        Ok(())
    }

    pub fn norm(x: Tensor, rows: usize, n: &Norm, out: Tensor) -> Result<(), String> {
        if rows > x.rows || rows > out.rows || x.cols != out.cols {
            return Err(format!(
                "norm of {rows} rows of {}×{} into {}×{}",
                x.rows, x.cols, out.rows, out.cols
            ));
        }
        let tables = [
            match n.scale {
                NormScale::Weight(w) | NormScale::OnePlusWeight(w) => Some(w.table),
                NormScale::None => None,
            },
            n.bias.map(|b| b.table),
            n.modulation.map(|m| m.table),
        ];
        if tables.iter().flatten().any(|t| t.id == out.id) {
            return Err("a norm's weight, bias or modulation table is its output".into());
        }
        if let NormScale::Weight(w) | NormScale::OnePlusWeight(w) = n.scale {
            vector("norm weight", w, x.cols)?;
        }
        if let Some(b) = n.bias {
            vector("norm bias", b, x.cols)?;
        }
        if let Some(m) = n.modulation {
            vector(
                "norm modulation scale",
                TableRow { table: m.table, row: m.row, col: m.scale_col },
                x.cols,
            )?;
            vector(
                "norm modulation shift",
                TableRow { table: m.table, row: m.row, col: m.shift_col },
                x.cols,
            )?;
        }
        Ok(())
    }

    pub fn attention(q: Tensor, k: Tensor, v: Tensor, out: Tensor, s: &AttnSpec) -> Result<(), String> {
        s.check(q, k, v, out)
    }

    pub fn rope(x: Tensor, row0: usize, rows: usize, heads: usize, table: Tensor) -> Result<(), String> {
        let d = table.cols;
        if table.id == x.id
            || d == 0
            || !d.is_multiple_of(2)
            || table.rows == 0
            || heads * d > x.cols
            || row0 + rows > x.rows
        {
            return Err(format!(
                "rope on rows {row0}..{} of {heads} heads of a {}×{} tensor with a {}×{d} table",
                row0 + rows,
                x.rows,
                x.cols,
                table.rows
            ));
        }
        Ok(())
    }

    pub fn gated_activation(x: Tensor, rows: usize, out: Tensor) -> Result<(), String> {
        if x.cols != 2 * out.cols || rows > x.rows || rows > out.rows || x.id == out.id {
            return Err(format!(
                "gated activation of {rows} rows of {}×{} into {}×{}",
                x.rows, x.cols, out.rows, out.cols
            ));
        }
        Ok(())
    }

    pub fn scale(x: Tensor, rows: usize, factor: f32, out: Tensor) -> Result<(), String> {
        if x.cols != out.cols || rows > x.rows || rows > out.rows || !factor.is_finite() {
            return Err(format!(
                "scale of {rows} rows of {}×{} by {factor} into {}×{}",
                x.rows, x.cols, out.rows, out.cols
            ));
        }
        Ok(())
    }

    pub fn pixel_shuffle(
        x: Tensor,
        images: usize,
        side: usize,
        factor: usize,
        out: Tensor,
    ) -> Result<(), String> {
        let ok = factor > 0
            && side.is_multiple_of(factor)
            && x.id != out.id
            && images.checked_mul(side * side).is_some_and(|r| r <= x.rows)
            && out.cols == x.cols * factor * factor
            && images * (side / factor).pow(2) <= out.rows;
        if !ok {
            return Err(format!(
                "pixel shuffle of {images} grids of {side}×{side} by {factor} from {}×{} into {}×{}",
                x.rows, x.cols, out.rows, out.cols
            ));
        }
        Ok(())
    }

    pub fn gated_residual(y: Tensor, dst: Tensor, rows: usize, gate: TableRow) -> Result<(), String> {
        if y.cols != dst.cols || rows > y.rows || rows > dst.rows || y.id == dst.id || gate.table.id == dst.id
        {
            return Err(format!(
                "gated residual of {rows} rows of {}×{} into {}×{}",
                y.rows, y.cols, dst.rows, dst.cols
            ));
        }
        vector("gate", gate, dst.cols)
    }
}
