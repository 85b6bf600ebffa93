//! The GR00T action head written once against [`Backend`]: weight upload, the per-schedule tables,
//! the per-chunk precompute and one velocity evaluation for a set of guidance streams.
//!
//! Rows of every activation are `[stream][batch item][token]`. A velocity evaluation for the streams
//! `[coherent, incoherent]` runs the blocks before the first perturbed block on the coherent rows only,
//! then copies the residual stream into the incoherent rows (the fork) and runs every later block on
//! both streams at once, so each weight is read once per step for all rows.

use std::collections::HashMap;

use super::config::HeadConfig;
use crate::backend::{
    Activation, AttnSpec, Backend, BiasRows, Epilogue, Linear, Modulation, RowGroup, Tensor, WeightLayout,
};
use crate::error::{Error, Result};
use crate::filter::gaussian_filter_matrix;
use crate::models::{EvalPlan, ModelWeights, Stream};
use crate::observation::Observation;

/// LayerNorm epsilon inside the DiT blocks (`norm1`, `norm3`).
const BLOCK_LN_EPS: f32 = 1e-5;
/// LayerNorm epsilon of the DiT output (`norm_out`).
const OUT_LN_EPS: f32 = 1e-6;
/// Width of diffusers' `Timesteps` projection that feeds the timestep embedder.
const TIMESTEP_CHANNELS: usize = 256;

struct Block {
    cross: bool,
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

/// Buffers for one (batch, VL tokens, unconditional VL tokens) shape, allocated once and reused.
struct Workspace {
    vl: Tensor,
    /// CFG's unconditional VL tokens and their K/V per cross block (absent when S' = 0).
    vl_uncond: Option<Tensor>,
    kv_uncond: Vec<Option<(Tensor, Tensor)>>,
    state: Tensor,
    state_hidden: Tensor,
    state_tok: Tensor,
    /// Cross-attention (K, V) per block (None for self-attention blocks).
    kv: Vec<Option<(Tensor, Tensor)>>,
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
        let cfg = hw.config.gr00t().cloned().ok_or_else(|| {
            Error::InvalidArgument("internal: GR00T model built from another family's weights".into())
        })?;
        let d = cfg.d();
        let mut blocks = Vec::with_capacity(cfg.dit.num_layers);
        for i in 0..cfg.dit.num_layers {
            let p = format!("model.transformer_blocks.{i}");
            blocks.push(Block {
                cross: cfg.is_cross_block(i),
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
        let pos = if cfg.add_pos_embed {
            let p = hw.take("position_embedding.weight")?;
            let t = be.tensor(p.shape[0], p.shape[1])?;
            be.write(t, &p.into_f32())?;
            Some(t)
        } else {
            None
        };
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
        let (d, h, t, l) = (cfg.d(), cfg.hidden_size, cfg.action_horizon, cfg.seq_len());
        let cross = self.w.blocks.iter().filter(|b| b.cross).count();
        let rows = 2 * batch * l;
        batch * (s + su) * cfg.dit.cross_attention_dim
            + 2 * cross * batch * (s + su) * d
            + batch * (cfg.max_state_dim + h + d)
            + 2 * batch * t * d
            + rows * 10 * d
            + 4 * batch * t * h
    }

    fn ensure_workspace<B: Backend>(&mut self, be: &mut B, key: ShapeKey) -> Result<()> {
        if self.workspaces.contains_key(&key) {
            return Ok(());
        }
        let (batch, s, su) = key;
        let cfg = &self.config;
        let (d, h, t, l) = (cfg.d(), cfg.hidden_size, cfg.action_horizon, cfg.seq_len());
        let dc = cfg.dit.cross_attention_dim;
        // Room for two streams: every guidance of this engine evaluates at most two at once.
        let rows = MAX_STREAMS * batch * l;
        let kv_cache = |be: &mut B, tokens: usize| -> Result<Vec<Option<(Tensor, Tensor)>>> {
            let mut kv = Vec::with_capacity(self.w.blocks.len());
            for blk in &self.w.blocks {
                kv.push(match blk.cross && tokens > 0 {
                    true => Some((be.tensor(batch * tokens, d)?, be.tensor(batch * tokens, d)?)),
                    false => None,
                });
            }
            Ok(kv)
        };
        let kv = kv_cache(be, s)?;
        let kv_uncond = kv_cache(be, su)?;
        let ws = Workspace {
            vl: be.tensor(batch * s, dc)?,
            vl_uncond: if su > 0 { Some(be.tensor(batch * su, dc)?) } else { None },
            kv_uncond,
            state: be.tensor(batch, cfg.max_state_dim)?,
            state_hidden: be.tensor(batch, h)?,
            state_tok: be.tensor(batch, d)?,
            kv,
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
        let (sd, dc) = (cfg.max_state_dim, cfg.dit.cross_attention_dim);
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
            be.write(ws.vl, &obs.vl_embeds)?;
        } else {
            be.write(ws.vl, &repeat(&obs.vl_embeds, obs.vl_tokens))?;
        }
        if let (Some(dst), Some((data, s)), true) = (ws.vl_uncond, &obs.vl_uncond, plan.uncond) {
            be.write(dst, &repeat(data, *s))?;
        }
        be.write(ws.state, &state)?;
        self.chunk = Some(Chunk { key, steps, embodiment, noise, smooth_l });
        if !deferred {
            self.refresh_conditioning(be)?;
        }
        Ok(())
    }

    fn pass<'a>(&'a self, plan: &'a EvalPlan<'a>) -> Result<Pass<'a>> {
        let chunk = self
            .chunk
            .as_ref()
            .ok_or_else(|| Error::InvalidArgument("internal: velocity before begin_chunk".into()))?;
        Ok(Pass {
            cfg: &self.config,
            w: &self.w,
            tabs: &self.tables[&chunk.steps],
            ws: &self.workspaces[&chunk.key],
            chunk,
            plan,
        })
    }

    /// The per-chunk work: the state token and the cross-attention K/V of every cross block.
    pub fn refresh_conditioning<B: Backend>(&mut self, be: &mut B) -> Result<()> {
        let plan = EvalPlan::default();
        let pass = self.pass(&plan)?;
        pass.state_token(be);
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
        if streams.is_empty() || streams.len() > MAX_STREAMS {
            return Err(Error::InvalidArgument(format!(
                "internal: {} streams in one evaluation (1..={MAX_STREAMS})",
                streams.len()
            )));
        }
        self.pass(plan)?.velocity(be, step, x, streams, out, slot);
        Ok(())
    }
}

/// Streams one evaluation holds side by side (ACG's coherent + incoherent, CFG's two, WNG's two).
const MAX_STREAMS: usize = 2;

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
    fn vl_tokens(&self) -> usize {
        self.chunk.key.1
    }
    fn uncond_tokens(&self) -> usize {
        self.chunk.key.2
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

    /// Cross-attention K/V of the VL tokens (and CFG's unconditional ones) for every cross block.
    fn cross_kv<B: Backend>(&self, be: &mut B) {
        let sets = [
            (Some(self.ws.vl), &self.ws.kv, self.vl_tokens()),
            (self.ws.vl_uncond, &self.ws.kv_uncond, self.uncond_tokens()),
        ];
        for (vl, kvs, tokens) in sets {
            let Some(vl) = vl else { continue };
            let all = RowGroup::all(self.batch() * tokens);
            for (blk, kv) in self.w.blocks.iter().zip(kvs) {
                if let Some((k, v)) = kv {
                    be.linear(vl, &blk.k, &all, Epilogue::NONE, *k);
                    be.linear(vl, &blk.v, &all, Epilogue::NONE, *v);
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
            if blk.cross {
                be.linear(ws.nrm, &blk.q, &all, Epilogue::NONE, ws.q);
                // Runs of streams reading the same K/V: conditional ones, then CFG's unconditional.
                let mut s0 = 0;
                while s0 < active {
                    let uncond = streams[s0] == Stream::Uncond;
                    let run =
                        streams[s0..active].iter().take_while(|r| (**r == Stream::Uncond) == uncond).count();
                    let (kv, kv_len) = if uncond {
                        (ws.kv_uncond[i], self.uncond_tokens())
                    } else {
                        (ws.kv[i], self.vl_tokens())
                    };
                    let (k, v) = kv.expect("cross block has a K/V cache");
                    let spec = AttnSpec {
                        q_row0: s0 * seq_rows,
                        ..AttnSpec::new(run * bsz, l, bsz, kv_len, heads, head_dim)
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
