//! The GR00T action head written once against [`Backend`]: weight upload, the per-schedule tables,
//! the per-chunk precompute and one velocity evaluation for a set of guidance streams.
//!
//! Every variant runs this one forward pass; the config's switches add its pieces: N1.5/N1.6/N1.7's
//! affine `vlln` and N1.5/N1.7's VL self-attention (per chunk, on the VL tokens), N1.5's future
//! tokens (between the state and the action tokens), C-wide cross-attention K/V, and the
//! AlternateVLDiT's key masks (per chunk: `image_mask & vl_attention_mask` for the image blocks,
//! `!image_mask & vl_attention_mask` for the others). CFG's unconditional tokens get the same
//! per-chunk work with their own masks.
//!
//! Rows of every activation are `[stream][batch item][token]`. A velocity evaluation for the streams
//! `[coherent, incoherent]` runs the blocks before the first perturbed block on the coherent rows only,
//! then copies the residual stream into the incoherent rows (the fork) and runs every later block on
//! both streams at once, so each weight is read once per step for all rows.

use std::collections::HashMap;

use super::config::{BlockKind, HeadConfig};
use crate::backend::{
    Activation, AttnSpec, Backend, BiasRows, Epilogue, Linear, Modulation, Norm, NormKind, NormScale,
    RowGroup, TableRow, Tensor, WeightLayout,
};
use crate::error::{Error, Result};
use crate::filter::gaussian_filter_matrix;
use crate::models::{check_streams, EvalPlan, ModelWeights, Stream, MAX_STREAMS};
use crate::observation::Observation;

/// LayerNorm epsilon inside the DiT blocks (`norm1`, `norm3`).
const BLOCK_LN_EPS: f32 = 1e-5;
/// LayerNorm epsilon of the DiT output (`norm_out`).
const OUT_LN_EPS: f32 = 1e-6;
/// LayerNorm epsilon of `vlln` and of the VL self-attention blocks (torch's `nn.LayerNorm` default).
const VL_LN_EPS: f32 = 1e-5;
/// Width of diffusers' `Timesteps` projection that feeds the timestep embedder.
const TIMESTEP_CHANNELS: usize = 256;

struct Block {
    kind: BlockKind,
    norm1: Linear,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    ff1: Linear,
    ff2: Linear,
}

struct Weights {
    state1: Linear,
    state2: Linear,
    act1: Linear,
    /// The half of `action_encoder.W2` that multiplies the action features (no bias).
    act2_actions: Linear,
    /// The half of `action_encoder.W2` that multiplies the sinusoid, with W2's bias: only used to
    /// build the per-step tables.
    act2_tau: Linear,
    act3: Linear,
    dec1: Linear,
    dec2: Linear,
    t1: Linear,
    t2: Linear,
    blocks: Vec<Block>,
    proj1: Linear,
    proj2: Linear,
    pos: Option<Tensor>,
    /// `vlln` (weight, bias), each `[1, C]`.
    vlln: Option<(Tensor, Tensor)>,
    vl_blocks: Vec<VlBlock>,
    /// N1.5's future tokens `[F, D]`.
    future: Option<Tensor>,
}

/// One VL self-attention block (diffusers' `BasicTransformerBlock` with affine LayerNorms, no time
/// conditioning, GELU-tanh FF of width 4C).
struct VlBlock {
    /// LayerNorm (weight, bias) before the attention and before the FF, each `[1, C]`.
    norm1: (Tensor, Tensor),
    norm3: (Tensor, Tensor),
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    ff1: Linear,
    ff2: Linear,
}

/// An affine LayerNorm from (weight, bias) tensors.
fn affine_ln(wb: (Tensor, Tensor)) -> Norm {
    Norm {
        kind: NormKind::Layer,
        eps: VL_LN_EPS,
        scale: NormScale::Weight(TableRow::of(wb.0)),
        bias: Some(TableRow::of(wb.1)),
        modulation: None,
    }
}

/// Everything that depends only on the step count N: per-step timestep tables on the backend.
pub struct Tables {
    pub steps: usize,
    /// Per block: `[N, 2D]` of (scale, shift) for norm1's AdaLN.
    ada: Vec<Tensor>,
    /// `[N, 2D]` of (shift, scale) for the output modulation.
    out_mod: Tensor,
    /// `[E·N, D]`: the sinusoid's contribution through W2 plus W2's bias, row `e·N + step`.
    tau: Tensor,
}

/// One set of VL tokens (the observation's, or CFG's unconditional ones) and what a chunk derives
/// from them, shared by every step and every stream that reads them.
struct VlSet {
    /// S, tokens per item.
    tokens: usize,
    /// `[batch·S, C]`: the raw backbone features as uploaded (kept, so that the reference schedule
    /// can recompute the rest).
    raw: Tensor,
    /// `[batch·S, C]`: after vlln and the VL self-attention (`raw` itself when the head has neither).
    feat: Tensor,
    /// Cross-attention (K, V) per block (None for self-attention blocks).
    kv: Vec<Option<(Tensor, Tensor)>>,
    /// AlternateVLDiT key masks `[batch, S]` (1 = attended): (non-image blocks, image blocks).
    masks: Option<(Tensor, Tensor)>,
}

/// Scratch of the VL self-attention, for `rows` = batch·max(S, S') tokens.
struct VlScratch {
    nrm: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    att: Tensor,
    ff: Tensor,
}

/// Buffers for one (batch, VL tokens, unconditional VL tokens) shape, allocated once and reused.
struct Workspace {
    vl: VlSet,
    /// CFG's unconditional tokens (absent when S' = 0).
    vl_uncond: Option<VlSet>,
    vl_scratch: Option<VlScratch>,
    state: Tensor,
    state_hidden: Tensor,
    state_tok: Tensor,
    enc1: Tensor,
    enc2: Tensor,
    h: Tensor,
    nrm: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    att: Tensor,
    ff: Tensor,
    y: Tensor,
    dec: Tensor,
}

/// Workspace key: (batch rows, VL tokens, unconditional VL tokens).
type ShapeKey = (usize, usize, usize);

fn shape_key(obs: &Observation, batch: usize, plan: &EvalPlan) -> ShapeKey {
    let su = match plan.uncond {
        true => obs.vl_uncond.as_ref().map_or(0, |u| u.1),
        false => 0,
    };
    (batch, obs.vl_tokens, su)
}

/// What the current chunk was begun with.
struct Chunk {
    key: ShapeKey,
    steps: usize,
    /// Embodiment of each batch row.
    embodiment: Vec<usize>,
    /// WNG noise on the backend, `[N·blocks·batch·L, D]`.
    noise: Option<Tensor>,
    /// The L × L token filter of `smooth-feature`.
    smooth_l: Option<Tensor>,
}

pub struct Model {
    pub config: HeadConfig,
    pub num_embodiments: usize,
    w: Weights,
    tables: HashMap<usize, Tables>,
    workspaces: HashMap<ShapeKey, Workspace>,
    /// Gaussian filter matrices by (size, σ bits).
    filters: HashMap<(usize, u32), Tensor>,
    /// WNG noise buffers by row count.
    noise_bufs: HashMap<usize, Tensor>,
    chunk: Option<Chunk>,
}

fn linear<B: Backend + ?Sized>(be: &mut B, hw: &mut ModelWeights, name: &str) -> Result<Linear> {
    let w = hw.take(&format!("{name}.weight"))?;
    let b = hw.take(&format!("{name}.bias"))?;
    let (out_dim, in_dim) = (w.shape[0], w.shape[1]);
    be.upload_weights(w.data, b.into_f32(), WeightLayout::OutIn, 1, in_dim, out_dim)
}

fn cat_linear<B: Backend + ?Sized>(be: &mut B, hw: &mut ModelWeights, name: &str) -> Result<Linear> {
    let w = hw.take(&format!("{name}.W"))?;
    let b = hw.take(&format!("{name}.b"))?;
    let (e, in_dim, out_dim) = (w.shape[0], w.shape[1], w.shape[2]);
    be.upload_weights(w.data, b.into_f32(), WeightLayout::InOut, e, in_dim, out_dim)
}

/// Splits `action_encoder.W2` `[E, 2D, D]` into the action half and the sinusoid half, in the
/// stored dtype.
fn split_w2<B: Backend + ?Sized>(be: &mut B, hw: &mut ModelWeights, d: usize) -> Result<(Linear, Linear)> {
    let w = hw.take("action_encoder.W2.W")?;
    let bias = hw.take("action_encoder.W2.b")?.into_f32();
    let e = w.shape[0];
    let (top, bot) = w.data.split_chunks(2 * d * d, d * d);
    let actions = be.upload_weights(top, vec![0.0; e * d], WeightLayout::InOut, e, d, d)?;
    let tau = be.upload_weights(bot, bias, WeightLayout::InOut, e, d, d)?;
    Ok((actions, tau))
}

/// diffusers `Timesteps(256, flip_sin_to_cos=True, downscale_freq_shift=1)`, in f32 as torch computes it.
pub fn timestep_sinusoid(bucket: usize) -> Vec<f32> {
    let half = TIMESTEP_CHANNELS / 2;
    let neg_ln = -(10000f64.ln() as f32);
    let mut e = vec![0f32; TIMESTEP_CHANNELS];
    for k in 0..half {
        let f = (neg_ln * k as f32 / (half - 1) as f32).exp();
        let arg = bucket as f32 * f;
        e[k] = arg.cos();
        e[half + k] = arg.sin();
    }
    e
}

/// GR00T's action-encoder sinusoid (sin first, divisor D/2), in f32 as torch computes it.
pub fn action_sinusoid(bucket: usize, d: usize) -> Vec<f32> {
    let half = d / 2;
    let c = 10000f32.ln() / half as f32;
    let mut e = vec![0f32; d];
    for j in 0..half {
        let g = (-(j as f32) * c).exp();
        let arg = bucket as f32 * g;
        e[j] = arg.sin();
        e[half + j] = arg.cos();
    }
    e
}

/// Time bucket of step `i` of `n`: Python's `int(i / float(n) * buckets)`.
pub fn time_bucket(i: usize, n: usize, buckets: usize) -> usize {
    (i as f64 / n as f64 * buckets as f64).floor() as usize
}

impl Model {
    /// Uploads the weights (moving them out of `hw`, so peak host memory stays one copy).
    pub fn new<B: Backend>(be: &mut B, mut hw: ModelWeights) -> Result<Self> {
        let cfg = hw
            .config
            .gr00t()
            .cloned()
            .ok_or_else(|| Error::Internal("GR00T model built from another family's weights".into()))?;
        let d = cfg.d();
        let mut blocks = Vec::with_capacity(cfg.dit.num_layers);
        for i in 0..cfg.dit.num_layers {
            let p = format!("model.transformer_blocks.{i}");
            blocks.push(Block {
                kind: cfg.block_kind(i),
                norm1: linear(be, &mut hw, &format!("{p}.norm1.linear"))?,
                q: linear(be, &mut hw, &format!("{p}.attn1.to_q"))?,
                k: linear(be, &mut hw, &format!("{p}.attn1.to_k"))?,
                v: linear(be, &mut hw, &format!("{p}.attn1.to_v"))?,
                out: linear(be, &mut hw, &format!("{p}.attn1.to_out.0"))?,
                ff1: linear(be, &mut hw, &format!("{p}.ff.net.0.proj"))?,
                ff2: linear(be, &mut hw, &format!("{p}.ff.net.2"))?,
            });
        }
        let (act2_actions, act2_tau) = split_w2(be, &mut hw, d)?;
        // Small tensors the ops read as rows (position and future tokens, LayerNorm parameters).
        let rows = |be: &mut B, hw: &mut ModelWeights, name: &str, width: usize| -> Result<Tensor> {
            let p = hw.take(name)?;
            let v = p.into_f32();
            let t = be.tensor(v.len() / width, width)?;
            be.write(t, &v)?;
            Ok(t)
        };
        let pos = match cfg.add_pos_embed {
            true => Some(rows(be, &mut hw, "position_embedding.weight", d)?),
            false => None,
        };
        let c = cfg.vl_width();
        let vlln = match cfg.use_vlln {
            true => Some((rows(be, &mut hw, "vlln.weight", c)?, rows(be, &mut hw, "vlln.bias", c)?)),
            false => None,
        };
        let future = match cfg.num_future_tokens {
            0 => None,
            _ => Some(rows(be, &mut hw, "future_tokens.weight", d)?),
        };
        let mut vl_blocks = Vec::new();
        for j in 0..cfg.vl_self_attention.as_ref().map_or(0, |v| v.num_layers) {
            let p = format!("vl_self_attention.transformer_blocks.{j}");
            let ln = |be: &mut B, hw: &mut ModelWeights, n: &str| -> Result<(Tensor, Tensor)> {
                Ok((rows(be, hw, &format!("{p}.{n}.weight"), c)?, rows(be, hw, &format!("{p}.{n}.bias"), c)?))
            };
            let norm1 = ln(be, &mut hw, "norm1")?;
            let norm3 = ln(be, &mut hw, "norm3")?;
            vl_blocks.push(VlBlock {
                norm1,
                norm3,
                q: linear(be, &mut hw, &format!("{p}.attn1.to_q"))?,
                k: linear(be, &mut hw, &format!("{p}.attn1.to_k"))?,
                v: linear(be, &mut hw, &format!("{p}.attn1.to_v"))?,
                out: linear(be, &mut hw, &format!("{p}.attn1.to_out.0"))?,
                ff1: linear(be, &mut hw, &format!("{p}.ff.net.0.proj"))?,
                ff2: linear(be, &mut hw, &format!("{p}.ff.net.2"))?,
            });
        }
        // N1.6's mask token only replaces dropped states in training: validated, never uploaded.
        if cfg.mask_token {
            hw.take("mask_token")?;
        }
        let w = Weights {
            state1: cat_linear(be, &mut hw, "state_encoder.layer1")?,
            state2: cat_linear(be, &mut hw, "state_encoder.layer2")?,
            act1: cat_linear(be, &mut hw, "action_encoder.W1")?,
            act2_actions,
            act2_tau,
            act3: cat_linear(be, &mut hw, "action_encoder.W3")?,
            dec1: cat_linear(be, &mut hw, "action_decoder.layer1")?,
            dec2: cat_linear(be, &mut hw, "action_decoder.layer2")?,
            t1: linear(be, &mut hw, "model.timestep_encoder.timestep_embedder.linear_1")?,
            t2: linear(be, &mut hw, "model.timestep_encoder.timestep_embedder.linear_2")?,
            blocks,
            proj1: linear(be, &mut hw, "model.proj_out_1")?,
            proj2: linear(be, &mut hw, "model.proj_out_2")?,
            pos,
            vlln,
            vl_blocks,
            future,
        };
        Ok(Model {
            config: cfg,
            num_embodiments: hw.num_embodiments,
            w,
            tables: HashMap::new(),
            workspaces: HashMap::new(),
            filters: HashMap::new(),
            noise_bufs: HashMap::new(),
            chunk: None,
        })
    }

    /// Builds (once per step count) every table that depends only on the time bucket: the timestep
    /// embedding, each block's AdaLN (scale, shift), the output (shift, scale) and the action-encoder
    /// sinusoid through W2. All N steps go through each linear as one M = N product.
    fn ensure_tables<B: Backend>(&mut self, be: &mut B, steps: usize) -> Result<()> {
        if self.tables.contains_key(&steps) {
            return Ok(());
        }
        let cfg = &self.config;
        let (d, n, e) = (cfg.d(), steps, self.num_embodiments);
        let buckets: Vec<usize> = (0..n).map(|i| time_bucket(i, n, cfg.num_timestep_buckets)).collect();
        let sin_t: Vec<f32> = buckets.iter().flat_map(|&b| timestep_sinusoid(b)).collect();
        let sin_a: Vec<f32> = buckets.iter().flat_map(|&b| action_sinusoid(b, d)).collect();
        let all = RowGroup::all(n);

        let tsin = be.tensor(n, TIMESTEP_CHANNELS)?;
        be.write(tsin, &sin_t)?;
        let hidden = be.tensor(n, d)?;
        be.linear(tsin, &self.w.t1, &all, Epilogue::act(Activation::Silu), hidden);
        let temb = be.tensor(n, d)?;
        be.linear(hidden, &self.w.t2, &all, Epilogue::NONE, temb);
        // Every consumer of temb (AdaLN and the output modulation) takes silu(temb).
        be.activation(temb, n, Activation::Silu, temb);

        let mut ada = Vec::with_capacity(self.w.blocks.len());
        for blk in &self.w.blocks {
            let t = be.tensor(n, 2 * d)?;
            be.linear(temb, &blk.norm1, &all, Epilogue::NONE, t);
            ada.push(t);
        }
        let out_mod = be.tensor(n, 2 * d)?;
        be.linear(temb, &self.w.proj1, &all, Epilogue::NONE, out_mod);

        let asin = be.tensor(n, d)?;
        be.write(asin, &sin_a)?;
        let tau = be.tensor(e * n, d)?;
        let groups: Vec<RowGroup> =
            (0..e).map(|ei| RowGroup { x_row: 0, out_row: ei * n, rows: n, index: ei }).collect();
        be.linear(asin, &self.w.act2_tau, &groups, Epilogue::NONE, tau);
        self.tables.insert(steps, Tables { steps, ada, out_mod, tau });
        Ok(())
    }

    /// f32 values of the tables for `steps` steps, and of their temporaries.
    fn table_values(&self, steps: usize) -> usize {
        let (d, e) = (self.config.d(), self.num_embodiments);
        let blocks = self.w.blocks.len();
        steps * (TIMESTEP_CHANNELS + 3 * d + 2 * d * (blocks + 1) + e * d)
    }

    /// f32 values of the workspace for (batch, S, S'), with room for two streams.
    fn workspace_values(&self, (batch, s, su): ShapeKey) -> usize {
        let cfg = &self.config;
        let (d, h, t, l, c) = (cfg.d(), cfg.hidden_size, cfg.action_horizon, cfg.seq_len(), cfg.vl_width());
        let cross = self.w.blocks.iter().filter(|b| b.kind.is_cross()).count();
        let rows = 2 * batch * l;
        let preprocess = self.w.vlln.is_some() || !self.w.vl_blocks.is_empty();
        let vl_rows = batch * (s + su);
        let mut v = vl_rows * c * if preprocess { 2 } else { 1 }
            + 2 * cross * vl_rows * d
            + batch * (cfg.state_width() + h + d)
            + 2 * batch * t * d
            + rows * 10 * d
            + 4 * batch * t * h;
        if !self.w.vl_blocks.is_empty() {
            v += batch * s.max(su) * 9 * c;
        }
        if cfg.uses_masks() {
            v += 2 * vl_rows;
        }
        v
    }

    fn ensure_workspace<B: Backend>(&mut self, be: &mut B, key: ShapeKey) -> Result<()> {
        if self.workspaces.contains_key(&key) {
            return Ok(());
        }
        let (batch, s, su) = key;
        let cfg = &self.config;
        let (d, h, t, l, c) = (cfg.d(), cfg.hidden_size, cfg.action_horizon, cfg.seq_len(), cfg.vl_width());
        // Room for two streams: every guidance of this engine evaluates at most two at once.
        let rows = MAX_STREAMS * batch * l;
        let preprocess = self.w.vlln.is_some() || !self.w.vl_blocks.is_empty();
        let vl_set = |be: &mut B, tokens: usize| -> Result<VlSet> {
            let raw = be.tensor(batch * tokens, c)?;
            let feat = if preprocess { be.tensor(batch * tokens, c)? } else { raw };
            let mut kv = Vec::with_capacity(self.w.blocks.len());
            for blk in &self.w.blocks {
                kv.push(match blk.kind.is_cross() {
                    true => Some((be.tensor(batch * tokens, d)?, be.tensor(batch * tokens, d)?)),
                    false => None,
                });
            }
            let masks = match cfg.uses_masks() {
                true => Some((be.tensor(batch, tokens)?, be.tensor(batch, tokens)?)),
                false => None,
            };
            Ok(VlSet { tokens, raw, feat, kv, masks })
        };
        let vl = vl_set(be, s)?;
        let vl_uncond = if su > 0 { Some(vl_set(be, su)?) } else { None };
        let vl_scratch = if self.w.vl_blocks.is_empty() {
            None
        } else {
            let r = batch * s.max(su);
            Some(VlScratch {
                nrm: be.tensor(r, c)?,
                q: be.tensor(r, c)?,
                k: be.tensor(r, c)?,
                v: be.tensor(r, c)?,
                att: be.tensor(r, c)?,
                ff: be.tensor(r, 4 * c)?,
            })
        };
        let ws = Workspace {
            vl,
            vl_uncond,
            vl_scratch,
            state: be.tensor(batch, cfg.state_width())?,
            state_hidden: be.tensor(batch, h)?,
            state_tok: be.tensor(batch, d)?,
            enc1: be.tensor(batch * t, d)?,
            enc2: be.tensor(batch * t, d)?,
            h: be.tensor(rows, d)?,
            nrm: be.tensor(rows, d)?,
            q: be.tensor(rows, d)?,
            k: be.tensor(rows, d)?,
            v: be.tensor(rows, d)?,
            att: be.tensor(rows, d)?,
            ff: be.tensor(rows, 4 * d)?,
            y: be.tensor(MAX_STREAMS * batch * t, h)?,
            dec: be.tensor(MAX_STREAMS * batch * t, h)?,
        };
        self.workspaces.insert(key, ws);
        Ok(())
    }

    fn filter<B: Backend>(&mut self, be: &mut B, n: usize, sigma: Option<f32>) -> Result<Option<Tensor>> {
        let Some(sigma) = sigma else { return Ok(None) };
        if let Some(t) = self.filters.get(&(n, sigma.to_bits())) {
            return Ok(Some(*t));
        }
        let t = be.tensor(n, n)?;
        be.write(t, &gaussian_filter_matrix(n, sigma))?;
        self.filters.insert((n, sigma.to_bits()), t);
        Ok(Some(t))
    }

    /// Backend bytes a chunk of this shape would add to what is allocated (see
    /// [`crate::models::ActionModel::workspace_bytes`]).
    pub fn workspace_bytes(&self, obs: &Observation, batch: usize, steps: usize, plan: &EvalPlan) -> u64 {
        let key = shape_key(obs, batch, plan);
        let mut values = 0u64;
        if !self.workspaces.contains_key(&key) {
            values += self.workspace_values(key) as u64;
        }
        if !self.tables.contains_key(&steps) {
            values += self.table_values(steps) as u64;
        }
        values * 4
    }

    /// Uploads one chunk's inputs and, unless `deferred`, computes the per-chunk work (state token,
    /// cross-attention K/V). Batch row b reads observation item `b % obs.batch` (ensemble draws are
    /// consecutive copies of the batch).
    pub fn begin_chunk<B: Backend>(
        &mut self,
        be: &mut B,
        obs: &Observation,
        batch: usize,
        steps: usize,
        plan: &EvalPlan,
        deferred: bool,
    ) -> Result<()> {
        let cfg = &self.config;
        let (sd, dc) = (cfg.state_width(), cfg.vl_width());
        let l = cfg.seq_len();
        let key = shape_key(obs, batch, plan);
        let item = |b: usize| b % obs.batch;
        let mut state = vec![0f32; batch * sd];
        for b in 0..batch {
            state[b * sd..][..obs.state_dim]
                .copy_from_slice(&obs.state[item(b) * obs.state_dim..][..obs.state_dim]);
        }
        let embodiment: Vec<usize> = (0..batch).map(|b| obs.embodiment_id[item(b)] as usize).collect();
        let repeat = |data: &[f32], tokens: usize| -> Vec<f32> {
            let per = tokens * dc;
            (0..batch).flat_map(|b| data[item(b) * per..][..per].iter().copied()).collect()
        };
        self.ensure_tables(be, steps)?;
        self.ensure_workspace(be, key)?;
        let smooth_l = self.filter(be, l, plan.smooth_feature)?;
        let noise = match plan.wng_noise {
            Some(n) => {
                let rows = n.len() / self.config.d();
                if !self.noise_bufs.contains_key(&rows) {
                    let buf = be.tensor(rows, self.config.d())?;
                    self.noise_bufs.insert(rows, buf);
                }
                let buf = self.noise_bufs[&rows];
                be.write(buf, n)?;
                Some(buf)
            }
            None => None,
        };
        let ws = &self.workspaces[&key];
        if batch == obs.batch {
            be.write(ws.vl.raw, &obs.vl_embeds)?;
        } else {
            be.write(ws.vl.raw, &repeat(&obs.vl_embeds, obs.vl_tokens))?;
        }
        write_masks(be, &ws.vl, batch, obs.batch, &obs.vl_attention_mask, &obs.image_mask)?;
        if let (Some(set), Some((data, s)), true) = (&ws.vl_uncond, &obs.vl_uncond, plan.uncond) {
            be.write(set.raw, &repeat(data, *s))?;
            write_masks(be, set, batch, obs.batch, &obs.vl_attention_mask_uncond, &obs.image_mask_uncond)?;
        }
        be.write(ws.state, &state)?;
        self.chunk = Some(Chunk { key, steps, embodiment, noise, smooth_l });
        if !deferred {
            self.refresh_conditioning(be)?;
        }
        Ok(())
    }

    fn pass<'a>(&'a self, plan: &'a EvalPlan<'a>) -> Result<Pass<'a>> {
        let chunk =
            self.chunk.as_ref().ok_or_else(|| Error::Internal("velocity before begin_chunk".into()))?;
        Ok(Pass {
            cfg: &self.config,
            w: &self.w,
            tabs: &self.tables[&chunk.steps],
            ws: &self.workspaces[&chunk.key],
            chunk,
            plan,
        })
    }

    /// The per-chunk work: the state token, the VL tokens' vlln and self-attention, and the
    /// cross-attention K/V of every cross block (the key masks were written with the inputs).
    pub fn refresh_conditioning<B: Backend>(&mut self, be: &mut B) -> Result<()> {
        let plan = EvalPlan::default();
        let pass = self.pass(&plan)?;
        pass.state_token(be);
        pass.vl_features(be);
        pass.cross_kv(be);
        Ok(())
    }

    /// One velocity evaluation of `streams` at step `step` of the current chunk (see
    /// [`crate::models::ActionModel::velocity`]).
    #[allow(clippy::too_many_arguments)]
    pub fn velocity<B: Backend>(
        &mut self,
        be: &mut B,
        step: usize,
        x: Tensor,
        streams: &[Stream],
        plan: &EvalPlan,
        out: Tensor,
        slot: usize,
    ) -> Result<()> {
        check_streams(streams)?;
        self.pass(plan)?.velocity(be, step, x, streams, out, slot);
        Ok(())
    }
}

/// Uploads a VL set's key masks, batch row b from observation item `b % items`: the non-image
/// blocks attend to `!image & real`, the image blocks to `image & real` (AlternateVLDiT).
fn write_masks<B: Backend>(
    be: &mut B,
    set: &VlSet,
    batch: usize,
    items: usize,
    real: &Option<Vec<bool>>,
    image: &Option<Vec<bool>>,
) -> Result<()> {
    let Some((non_image_t, image_t)) = set.masks else { return Ok(()) };
    let (Some(real), Some(image)) = (real, image) else {
        return Err(Error::Internal("masks missing after the observation checks".into()));
    };
    let s = set.tokens;
    let mut non_img = vec![0f32; batch * s];
    let mut img = vec![0f32; batch * s];
    for b in 0..batch {
        let src = (b % items) * s;
        for t in 0..s {
            let (r, i) = (real[src + t], image[src + t]);
            non_img[b * s + t] = (r && !i) as u8 as f32;
            img[b * s + t] = (r && i) as u8 as f32;
        }
    }
    be.write(non_image_t, &non_img)?;
    be.write(image_t, &img)
}

/// Borrowed view of one chunk's state, so the per-step code reads as the equations.
struct Pass<'a> {
    cfg: &'a HeadConfig,
    w: &'a Weights,
    tabs: &'a Tables,
    ws: &'a Workspace,
    chunk: &'a Chunk,
    plan: &'a EvalPlan<'a>,
}

/// The first block where streams of these roles compute something different.
fn fork_block(cfg: &HeadConfig, streams: &[Stream], blocks: &[usize]) -> usize {
    let mut fork = usize::MAX;
    for s in &streams[1..] {
        let f = match s {
            Stream::Coherent => usize::MAX,
            Stream::Incoherent | Stream::Noised => blocks.iter().copied().min().unwrap_or(usize::MAX),
            Stream::Uncond => (0..cfg.dit.num_layers).find(|&i| cfg.is_cross_block(i)).unwrap_or(usize::MAX),
        };
        fork = fork.min(f);
    }
    fork
}

impl Pass<'_> {
    fn batch(&self) -> usize {
        self.chunk.key.0
    }

    fn per_item(&self, rows: usize, x_stride: usize, out_stride: usize, out_offset: usize) -> Vec<RowGroup> {
        (0..self.batch())
            .map(|b| RowGroup {
                x_row: b * x_stride,
                out_row: b * out_stride + out_offset,
                rows,
                index: self.chunk.embodiment[b],
            })
            .collect()
    }

    /// State token `layer2(relu(layer1(state)))`: depends on neither the step nor the actions.
    fn state_token<B: Backend>(&self, be: &mut B) {
        let g = self.per_item(1, 1, 1, 0);
        be.linear(self.ws.state, &self.w.state1, &g, Epilogue::act(Activation::Relu), self.ws.state_hidden);
        be.linear(self.ws.state_hidden, &self.w.state2, &g, Epilogue::NONE, self.ws.state_tok);
    }

    /// The VL sets this chunk uses: the observation's and, for CFG, the unconditional ones.
    fn vl_sets(&self) -> impl Iterator<Item = &VlSet> {
        std::iter::once(&self.ws.vl).chain(self.ws.vl_uncond.as_ref())
    }

    /// vlln and the VL self-attention of every VL set (N1.5/N1.7; N1.6 has vlln only, N1 neither):
    /// `feat = SA(vlln(raw))`, each item's tokens attending to all of that item's tokens, padding
    /// included (upstream passes no mask to these blocks).
    fn vl_features<B: Backend>(&self, be: &mut B) {
        let w = self.w;
        if w.vlln.is_none() && w.vl_blocks.is_empty() {
            return;
        }
        let bsz = self.batch();
        for set in self.vl_sets() {
            let rows = bsz * set.tokens;
            match w.vlln {
                Some(wb) => be.norm(set.raw, rows, &affine_ln(wb), set.feat),
                None => be.copy_rows(set.raw, 0, set.feat, 0, rows),
            }
            let Some(sc) = &self.ws.vl_scratch else { continue };
            let Some(sa) = &self.cfg.vl_self_attention else { continue };
            let all = RowGroup::all(rows);
            let spec = AttnSpec::new(
                bsz,
                set.tokens,
                bsz,
                set.tokens,
                sa.num_attention_heads,
                sa.attention_head_dim,
            );
            for blk in &w.vl_blocks {
                be.norm(set.feat, rows, &affine_ln(blk.norm1), sc.nrm);
                be.linear(sc.nrm, &blk.q, &all, Epilogue::NONE, sc.q);
                be.linear(sc.nrm, &blk.k, &all, Epilogue::NONE, sc.k);
                be.linear(sc.nrm, &blk.v, &all, Epilogue::NONE, sc.v);
                be.attention(sc.q, sc.k, sc.v, sc.att, &spec);
                be.linear(sc.att, &blk.out, &all, Epilogue::RESIDUAL, set.feat);
                be.norm(set.feat, rows, &affine_ln(blk.norm3), sc.nrm);
                be.linear(sc.nrm, &blk.ff1, &all, Epilogue::act(Activation::GeluTanh), sc.ff);
                be.linear(sc.ff, &blk.ff2, &all, Epilogue::RESIDUAL, set.feat);
            }
        }
    }

    /// Cross-attention K/V of the VL features (and CFG's unconditional ones) for every cross block:
    /// one K/V over all S tokens per block; the AlternateVLDiT's blocks differ only by key mask.
    fn cross_kv<B: Backend>(&self, be: &mut B) {
        for set in self.vl_sets() {
            let all = RowGroup::all(self.batch() * set.tokens);
            for (blk, kv) in self.w.blocks.iter().zip(&set.kv) {
                if let Some((k, v)) = kv {
                    be.linear(set.feat, &blk.k, &all, Epilogue::NONE, *k);
                    be.linear(set.feat, &blk.v, &all, Epilogue::NONE, *v);
                }
            }
        }
    }

    /// One velocity evaluation of `streams` at `step` from the actions `x`, written to `out` rows
    /// from `slot·B·T`.
    fn velocity<B: Backend>(
        &self,
        be: &mut B,
        step: usize,
        x: Tensor,
        streams: &[Stream],
        out: Tensor,
        slot: usize,
    ) {
        let (cfg, w, ws, tabs, plan) = (self.cfg, self.w, self.ws, self.tabs, self.plan);
        let (bsz, d, t, l) = (self.batch(), cfg.d(), cfg.action_horizon, cfg.seq_len());
        let prefix = cfg.prefix_tokens();
        let heads = cfg.dit.num_attention_heads;
        let head_dim = cfg.dit.attention_head_dim;
        let seq_rows = bsz * l;

        // Action tokens: swish(a·W1[e] + b1) → ·W2 (+ per-step sinusoid table) → ·W3 + b3 + pos.
        let g_bt = self.per_item(t, t, t, 0);
        be.linear(x, &w.act1, &g_bt, Epilogue::NONE, ws.enc1);
        be.linear(ws.enc1, &w.act2_actions, &g_bt, Epilogue::NONE, ws.enc2);
        let tau_rows: Vec<BiasRows> = (0..bsz)
            .map(|b| BiasRows {
                x_row: b * t,
                rows: t,
                table_row: self.chunk.embodiment[b] * tabs.steps + step,
            })
            .collect();
        be.add_bias_act(ws.enc2, tabs.tau, &tau_rows, Activation::Silu);
        for b in 0..bsz {
            be.copy_rows(ws.state_tok, b, ws.h, b * l, 1);
            if let Some(future) = w.future {
                be.copy_rows(future, 0, ws.h, b * l + 1, cfg.num_future_tokens);
            }
            if let Some(pos) = w.pos {
                be.copy_rows(pos, 0, ws.h, b * l + prefix, t);
            }
        }
        let epi = if w.pos.is_some() { Epilogue::RESIDUAL } else { Epilogue::NONE };
        be.linear(ws.enc2, &w.act3, &self.per_item(t, t, l, prefix), epi, ws.h);

        // Until the streams' roles differ they compute the same: run one, fork after.
        let fork = if streams.len() > 1 { fork_block(cfg, streams, plan.blocks) } else { usize::MAX };
        let mut active = if fork == usize::MAX { streams.len() } else { 1 };
        for (i, blk) in w.blocks.iter().enumerate() {
            if i == fork {
                for s in 1..streams.len() {
                    be.copy_rows(ws.h, 0, ws.h, s * seq_rows, seq_rows);
                }
                active = streams.len();
            }
            let rows = active * seq_rows;
            let n_seq = active * bsz;
            let all = RowGroup::all(rows);
            let chosen = plan.blocks.iter().position(|&b| b == i);
            if let (Some(j), Some(noise)) = (chosen, self.chunk.noise) {
                let src = (step * plan.blocks.len() + j) * seq_rows;
                for (s, role) in streams[..active].iter().enumerate() {
                    if *role == Stream::Noised {
                        be.add_rows(noise, src, ws.h, s * seq_rows, seq_rows);
                    }
                }
            }
            if let (Some(_), Some(m)) = (chosen, self.chunk.smooth_l) {
                let starts: Vec<usize> = (0..n_seq).map(|j| j * l).collect();
                be.mix_rows(ws.h, m, &starts, ws.nrm);
                be.copy_rows(ws.nrm, 0, ws.h, 0, rows);
            }
            let m = Modulation { table: tabs.ada[i], row: step, scale_col: 0, shift_col: d };
            be.layer_norm(ws.h, rows, BLOCK_LN_EPS, Some(m), ws.nrm);
            if blk.kind.is_cross() {
                be.linear(ws.nrm, &blk.q, &all, Epilogue::NONE, ws.q);
                // Runs of streams reading the same K/V: conditional ones, then CFG's unconditional.
                let mut s0 = 0;
                while s0 < active {
                    let uncond = streams[s0] == Stream::Uncond;
                    let run =
                        streams[s0..active].iter().take_while(|r| (**r == Stream::Uncond) == uncond).count();
                    let set = match uncond {
                        true => ws.vl_uncond.as_ref().expect("CFG's unconditional tokens were uploaded"),
                        false => &ws.vl,
                    };
                    let (k, v) = set.kv[i].expect("cross block has a K/V cache");
                    let key_mask = match (blk.kind, set.masks) {
                        (BlockKind::CrossNonImage, Some((m, _))) => Some(m),
                        (BlockKind::CrossImage, Some((_, m))) => Some(m),
                        _ => None,
                    };
                    let spec = AttnSpec {
                        q_row0: s0 * seq_rows,
                        key_mask,
                        ..AttnSpec::new(run * bsz, l, bsz, set.tokens, heads, head_dim)
                    };
                    be.attention(ws.q, k, v, ws.att, &spec);
                    s0 += run;
                }
            } else {
                // Incoherent streams (last) of a chosen block: output = V, so Q and K only for the rest.
                let identity = chosen.is_some() && streams[..active].contains(&Stream::Incoherent);
                let full_seqs = match identity {
                    true => streams[..active].iter().take_while(|s| **s != Stream::Incoherent).count() * bsz,
                    false => n_seq,
                };
                debug_assert!(streams[full_seqs / bsz.max(1)..active]
                    .iter()
                    .all(|s| !identity || *s == Stream::Incoherent));
                if full_seqs > 0 {
                    let qk = RowGroup::all(full_seqs * l);
                    be.linear(ws.nrm, &blk.q, &qk, Epilogue::NONE, ws.q);
                    be.linear(ws.nrm, &blk.k, &qk, Epilogue::NONE, ws.k);
                }
                be.linear(ws.nrm, &blk.v, &all, Epilogue::NONE, ws.v);
                let spec = AttnSpec {
                    identity_from: full_seqs,
                    ..AttnSpec::new(n_seq, l, n_seq, l, heads, head_dim)
                };
                be.attention(ws.q, ws.k, ws.v, ws.att, &spec);
            }
            be.linear(ws.att, &blk.out, &all, Epilogue::RESIDUAL, ws.h);
            be.layer_norm(ws.h, rows, BLOCK_LN_EPS, None, ws.nrm);
            be.linear(ws.nrm, &blk.ff1, &all, Epilogue::act(Activation::GeluTanh), ws.ff);
            be.linear(ws.ff, &blk.ff2, &all, Epilogue::RESIDUAL, ws.h);
        }

        // Output modulation and decoder on the action rows only (the state row's velocity is dropped).
        let rows = active * seq_rows;
        let n_seq = active * bsz;
        let m = Modulation { table: tabs.out_mod, row: step, scale_col: d, shift_col: 0 };
        be.layer_norm(ws.h, rows, OUT_LN_EPS, Some(m), ws.nrm);
        let action_rows: Vec<RowGroup> = (0..n_seq)
            .map(|j| RowGroup { x_row: j * l + prefix, out_row: j * t, rows: t, index: 0 })
            .collect();
        be.linear(ws.nrm, &w.proj2, &action_rows, Epilogue::NONE, ws.y);
        let dec_rows: Vec<RowGroup> = (0..n_seq)
            .map(|j| RowGroup {
                x_row: j * t,
                out_row: j * t,
                rows: t,
                index: self.chunk.embodiment[j % bsz],
            })
            .collect();
        be.linear(ws.y, &w.dec1, &dec_rows, Epilogue::act(Activation::Relu), ws.dec);
        let vel_rows: Vec<RowGroup> =
            dec_rows.iter().map(|g| RowGroup { out_row: g.out_row + slot * bsz * t, ..*g }).collect();
        be.linear(ws.dec, &w.dec2, &vel_rows, Epilogue::NONE, out);
    }
}
