//! The SigLIP vision encoder (SmolVLM's and PaliGemma's towers) on a [`Backend`].
//!
//! Per image: the `Conv2d(3, D, patch, stride = patch)` patch embedding as a linear over the
//! patches flattened in (channel, row, column) order — the im2col runs on the host, where the
//! images are — plus the position embedding row of each patch; then per layer
//! `x += out_proj(MHA(LN₁(x)))`, `x += fc2(gelu_tanh(fc1(LN₂(x))))` (LayerNorms with weight and
//! bias, eps from the config; attention bidirectional over the image's patches, scale 1/√d); then
//! the post-LayerNorm. Images are batched along the rows: image i holds rows `i·n ..+n`.

use super::config::{PositionIds, VisionConfig};
use super::weights::VlmWeights;
use crate::backend::{
    Activation, AttnSpec, Backend, Epilogue, Linear, Norm, NormScale, RowGroup, TableRow, Tensor,
    WeightLayout,
};
use crate::error::{Error, Result};

struct Layer {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    fc1: Linear,
    fc2: Linear,
}

pub(crate) struct Vit {
    pub cfg: VisionConfig,
    patch: Linear,
    /// The position table `[N², D]` as stored (N = the config's patches per side).
    pos_table: Vec<f32>,
    layers: Vec<Layer>,
    /// `[4L + 2, D]`: LN₁ weight, LN₁ bias, LN₂ weight, LN₂ bias per layer, then the post-LN's.
    norms: Tensor,
    /// Position rows per grid side (built when a side is first seen).
    pos: std::collections::HashMap<usize, Tensor>,
}

/// Buffers for up to `rows` patch rows.
pub(crate) struct VitWork {
    pub rows: usize,
    pub patches: Tensor,
    pub x: Tensor,
    nrm: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    att: Tensor,
    f1: Tensor,
}

pub(crate) fn linear<B: Backend + ?Sized>(
    be: &mut B,
    w: &mut VlmWeights,
    name: &str,
    bias: bool,
) -> Result<Linear> {
    let t = w.take(&format!("{name}.weight"))?;
    let out_dim = t.shape[0];
    let in_dim: usize = t.shape[1..].iter().product();
    let b = if bias { w.take(&format!("{name}.bias"))?.into_f32() } else { vec![0.0; out_dim] };
    be.upload_weights(t.data, b, WeightLayout::OutIn, 1, in_dim, out_dim)
}

impl Vit {
    pub fn new<B: Backend>(be: &mut B, w: &mut VlmWeights) -> Result<Self> {
        let cfg = w.config.vision.clone();
        let patch = linear(be, w, "vision.patch", true)?;
        let mut layers = Vec::with_capacity(cfg.layers);
        let mut norm_rows = Vec::with_capacity((4 * cfg.layers + 2) * cfg.hidden);
        for i in 0..cfg.layers {
            let p = format!("vision.{i}");
            layers.push(Layer {
                q: linear(be, w, &format!("{p}.self_attn.q_proj"), true)?,
                k: linear(be, w, &format!("{p}.self_attn.k_proj"), true)?,
                v: linear(be, w, &format!("{p}.self_attn.v_proj"), true)?,
                o: linear(be, w, &format!("{p}.self_attn.out_proj"), true)?,
                fc1: linear(be, w, &format!("{p}.mlp.fc1"), true)?,
                fc2: linear(be, w, &format!("{p}.mlp.fc2"), true)?,
            });
            for n in ["layer_norm1.weight", "layer_norm1.bias", "layer_norm2.weight", "layer_norm2.bias"] {
                norm_rows.extend(w.take(&format!("{p}.{n}"))?.into_f32());
            }
        }
        norm_rows.extend(w.take("vision.post_layernorm.weight")?.into_f32());
        norm_rows.extend(w.take("vision.post_layernorm.bias")?.into_f32());
        let norms = be.tensor(4 * cfg.layers + 2, cfg.hidden)?;
        be.write(norms, &norm_rows)?;
        let pos_table = w.take("vision.pos")?.into_f32();
        Ok(Vit { cfg, patch, pos_table, layers, norms, pos: Default::default() })
    }

    /// Patches per image of a `side × side` image.
    pub fn patches_per_image(&self, side: usize) -> usize {
        (side / self.cfg.patch).pow(2)
    }

    /// The position embedding rows of a `side × side` image's patches (`[n, D]`, built once per side).
    fn positions<B: Backend>(&mut self, be: &mut B, side: usize) -> Result<Tensor> {
        if let Some(t) = self.pos.get(&side) {
            return Ok(*t);
        }
        let (n, big_n, d) = (side / self.cfg.patch, self.cfg.grid(), self.cfg.hidden);
        let ids: Vec<usize> = match self.cfg.positions {
            PositionIds::Arange if n == big_n => (0..n * n).collect(),
            PositionIds::Arange => {
                return Err(Error::Internal(format!(
                    "a {side}-pixel image on a {}-pixel SigLIP tower",
                    self.cfg.image_size
                )))
            }
            PositionIds::SmolVlmBuckets { bf16 } => super::config::smolvlm_position_ids(n, big_n, bf16),
        };
        let rows: Vec<f32> =
            ids.iter().flat_map(|&i| self.pos_table[i * d..(i + 1) * d].iter().copied()).collect();
        let t = be.tensor(n * n, d)?;
        be.write(t, &rows)?;
        self.pos.insert(side, t);
        Ok(t)
    }

    pub fn work<B: Backend>(&self, be: &mut B, rows: usize) -> Result<VitWork> {
        let (d, f, p) = (self.cfg.hidden, self.cfg.intermediate, self.cfg.patch);
        Ok(VitWork {
            rows,
            patches: be.tensor(rows, 3 * p * p)?,
            x: be.tensor(rows, d)?,
            nrm: be.tensor(rows, d)?,
            q: be.tensor(rows, d)?,
            k: be.tensor(rows, d)?,
            v: be.tensor(rows, d)?,
            att: be.tensor(rows, d)?,
            f1: be.tensor(rows, f)?,
        })
    }

    /// Values a [`VitWork`] of `rows` rows holds.
    pub fn work_values(&self, rows: usize) -> usize {
        let (d, f, p) = (self.cfg.hidden, self.cfg.intermediate, self.cfg.patch);
        rows * (3 * p * p + 6 * d + f)
    }

    /// im2col of `images` (each `[3, side, side]`, consecutive) into `[images · n, 3·p·p]` rows in
    /// the conv weight's (channel, kernel row, kernel column) order.
    pub fn im2col(&self, images: &[&[f32]], side: usize) -> Vec<f32> {
        let p = self.cfg.patch;
        let n = side / p;
        let k = 3 * p * p;
        let mut out = vec![0f32; images.len() * n * n * k];
        for (i, img) in images.iter().enumerate() {
            for (py, px) in (0..n).flat_map(|y| (0..n).map(move |x| (y, x))) {
                let row = &mut out[((i * n + py) * n + px) * k..][..k];
                for c in 0..3 {
                    for ky in 0..p {
                        let src = &img[(c * side + py * p + ky) * side + px * p..][..p];
                        row[(c * p + ky) * p..][..p].copy_from_slice(src);
                    }
                }
            }
        }
        out
    }

    /// The tower over `images` images whose patches are in `ws.patches` (written by the caller):
    /// the post-LayerNorm features go to `out` (`[images · n, D]`, may be `ws.x`).
    pub fn forward<B: Backend>(
        &mut self,
        be: &mut B,
        ws: &VitWork,
        images: usize,
        side: usize,
        out: Tensor,
    ) -> Result<()> {
        let n = self.patches_per_image(side);
        let rows = images * n;
        let pos = self.positions(be, side)?;
        let c = &self.cfg;
        let (d, heads) = (c.hidden, c.heads);
        let all = RowGroup::all(rows);
        be.linear(ws.patches, &self.patch, &all, Epilogue::NONE, ws.x);
        for i in 0..images {
            be.add_rows(pos, 0, ws.x, i * n, n);
        }
        let ln = |row: usize| Norm {
            scale: NormScale::Weight(TableRow { table: self.norms, row, col: 0 }),
            bias: Some(TableRow { table: self.norms, row: row + 1, col: 0 }),
            ..Norm::layer(c.eps as f32)
        };
        let spec = AttnSpec::new(images, n, images, n, heads, d / heads);
        for (l, layer) in self.layers.iter().enumerate() {
            be.norm(ws.x, rows, &ln(4 * l), ws.nrm);
            be.linear(ws.nrm, &layer.q, &all, Epilogue::NONE, ws.q);
            be.linear(ws.nrm, &layer.k, &all, Epilogue::NONE, ws.k);
            be.linear(ws.nrm, &layer.v, &all, Epilogue::NONE, ws.v);
            be.attention(ws.q, ws.k, ws.v, ws.att, &spec);
            be.linear(ws.att, &layer.o, &all, Epilogue::RESIDUAL, ws.x);
            be.norm(ws.x, rows, &ln(4 * l + 2), ws.nrm);
            be.linear(ws.nrm, &layer.fc1, &all, Epilogue::act(Activation::GeluTanh), ws.f1);
            be.linear(ws.f1, &layer.fc2, &all, Epilogue::RESIDUAL, ws.x);
        }
        be.norm(ws.x, rows, &ln(4 * self.layers.len()), out);
        Ok(())
    }
}
