//! The prefix-KV expert (SmolVLA, π0, π0.5) written once against [`Backend`]: weight upload, the
//! per-schedule time tables, the per-chunk work and one velocity evaluation for a set of guidance
//! streams.
//!
//! Rows of every activation are `[stream][batch item][action row]` (T rows per item). The cached
//! part of each layer's attention is the chunk's prefix K/V, uploaded once per chunk as
//! `[batch item][prefix token]` rows per layer (π0: plus one row holding the state row's K/V,
//! computed once per chunk — the state row depends on neither x nor t and attends to nothing that
//! does, so it is the same in every step and every stream). A velocity evaluation for the streams
//! `[coherent, incoherent]` runs the layers before the first perturbed one on the coherent rows
//! only, then copies the residual stream into the incoherent rows (the fork) and runs every later
//! layer on both streams at once, so each weight is read once per step for all rows.
//!
//! Per chunk (`begin_chunk` / `refresh_conditioning`): the prefix K/V and pad mask of every layer
//! (padded tokens zeroed), the RoPE tables of every item (positions continue at the item's number
//! of valid prefix tokens), SmolVLA's cross-attention K/V (`prefix · Wk_lᵀ`, `prefix · Wv_lᵀ`),
//! π0's state row through all layers, for the conditional prefix and, for CFG, the unconditional
//! one. Per step count (cached): the time embeddings (f64 → f32) and their linears — the time half
//! of `action_time_mlp_in` (SmolVLA, π0) or π0.5's condition and its (2L + 1) adaRMS tables.

use std::collections::HashMap;

use super::{rope_row, step_time, time_embedding, ExpertArch, ExpertKind, NormStyle};
use crate::backend::{
    Activation, AttnSpec, Backend, BiasRows, Epilogue, Linear, Modulation, Norm, NormKind, NormScale, OwnKv,
    RowGroup, TableRow, Tensor, WeightLayout,
};
use crate::error::{Error, Result};
use crate::filter::gaussian_filter_matrix;
use crate::models::{check_streams, EvalPlan, ModelWeights, Stream, MAX_STREAMS};
use crate::observation::{Observation, Prefix};

/// Where a norm's scale comes from.
#[derive(Debug, Clone, Copy)]
enum NormW {
    /// Row of the norm-weight table, `w ⊙ n`.
    Weight(usize),
    /// Row of the norm-weight table, `(1 + w) ⊙ n`.
    OnePlus(usize),
    /// Index of the adaRMS modulation table (rows = steps, `[scale | shift | gate]`).
    Ada(usize),
}

struct Layer {
    self_attention: bool,
    norm_in: NormW,
    norm_post: NormW,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    /// `gate_proj` and `up_proj` fused: `[2F, W]`.
    gate_up: Linear,
    down: Linear,
}

enum TimeWeights {
    /// SmolVLA, π0: `action_time_mlp_out(silu(action_time_mlp_in(cat(a, temb))))`, the input
    /// linear split into the half that multiplies the action embedding (no bias) and the half
    /// that multiplies the time embedding (with the bias; per-step table).
    ActionTime { actions: Linear, time: Linear, out: Linear },
    /// π0.5: `cond = silu(time_mlp_out(silu(time_mlp_in(temb))))` and the adaRMS `dense` linears
    /// of every norm (input, post-attention per layer, then the final norm).
    Ada { mlp_in: Linear, mlp_out: Linear, dense: Vec<Linear> },
}

struct Weights {
    in_proj: Linear,
    out_proj: Linear,
    state_proj: Option<Linear>,
    time: TimeWeights,
    layers: Vec<Layer>,
    final_norm: NormW,
    /// `[2L + 1, W]`: input, post-attention norm weights of each layer, then the final norm's
    /// (absent under adaRMS).
    norms: Option<Tensor>,
}

/// Everything that depends only on the step count N.
struct Tables {
    /// `[N, W]`: the time half of `action_time_mlp_in` plus its bias, per step.
    time: Option<Tensor>,
    /// π0.5: `[N, 3W]` per norm: `[scale | shift | gate]`.
    mods: Vec<Tensor>,
}

/// One prefix (the conditional one, or CFG's unconditional one) on the backend.
struct PrefixSet {
    /// P, the prefix tokens.
    tokens: usize,
    /// Rows per item of the cached part: P, plus π0's state row.
    len: usize,
    /// `[B, len]`: 1 valid, 0 padding.
    mask: Tensor,
    /// Per layer `[B·len, G·d]`: self-attention layers the prefix's K/V as given (π0: and the
    /// state row's at row P of each item); cross-attention layers their projection.
    k: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Cross-attention layers: the prefix's K/V as given, `[B·P, G·d]` (projected per chunk).
    raw: Vec<Option<(Tensor, Tensor)>>,
    /// `[B·T, d]`: RoPE of action row j of item b at position `n_valid(b) + j` (π0: `+ 1`).
    rope: Tensor,
    /// π0: `[B, d]`, the state row's position `n_valid(b)`.
    rope_state: Option<Tensor>,
}

/// Buffers for one (batch, P, P') shape, allocated once and reused.
struct Workspace {
    /// The conditional prefix, then (CFG) the unconditional one.
    sets: Vec<PrefixSet>,
    /// SmolVLA cross-attention layers: `[T, d]`, queries at positions j.
    rope_cross: Option<Tensor>,
    /// SmolVLA: the causal `[T, T]` mask of the action rows over each other.
    own_mask: Option<Tensor>,
    /// π0: the padded state `[B, S]` and the state row's residual stream `[B, W]`.
    state: Option<(Tensor, Tensor)>,
    h: Tensor,
    nrm: Tensor,
    y: Tensor,
    q: Tensor,
    k: Tensor,
    v: Tensor,
    att: Tensor,
    gu: Tensor,
    act: Tensor,
    e1: Tensor,
    e2: Tensor,
}

/// Workspace key: (batch rows, P, P' of the unconditional prefix or 0).
type ShapeKey = (usize, usize, usize);

fn shape_key(obs: &Observation, batch: usize, plan: &EvalPlan) -> ShapeKey {
    let p = obs.prefix.as_ref().map_or(0, |p| p.tokens);
    let pu = match plan.uncond {
        true => obs.prefix_uncond.as_ref().map_or(0, |u| u.tokens),
        false => 0,
    };
    (batch, p, pu)
}

struct Chunk {
    key: ShapeKey,
    steps: usize,
    /// WNG noise on the backend, `[N·blocks·batch·T, W]`.
    noise: Option<Tensor>,
    /// The T × T token filter of `smooth-feature`.
    smooth: Option<Tensor>,
}

/// An expert on a backend.
pub struct Model {
    pub arch: ExpertArch,
    w: Weights,
    tables: HashMap<usize, Tables>,
    workspaces: HashMap<ShapeKey, Workspace>,
    filters: HashMap<u32, Tensor>,
    noise_bufs: HashMap<usize, Tensor>,
    chunk: Option<Chunk>,
}

fn take_linear<B: Backend + ?Sized>(
    be: &mut B,
    hw: &mut ModelWeights,
    name: &str,
    bias: bool,
) -> Result<Linear> {
    let w = hw.take(&format!("{name}.weight"))?;
    let (out_dim, in_dim) = (w.shape[0], w.shape[1]);
    let b = if bias { hw.take(&format!("{name}.bias"))?.into_f32() } else { vec![0.0; out_dim] };
    be.upload_weights(w.data, b, WeightLayout::OutIn, 1, in_dim, out_dim)
}

impl Model {
    /// Uploads the weights (moving them out of `hw`).
    pub fn new<B: Backend>(be: &mut B, arch: ExpertArch, mut hw: ModelWeights) -> Result<Self> {
        let (w, f, nl) = (arch.width, arch.mlp_dim, arch.layers);
        let ada = arch.norm == NormStyle::AdaRms;
        // Norm weights of the non-adaptive norms: rows 2l, 2l + 1, then 2L.
        let mut norm_rows = Vec::new();
        let mut norm_of = |hw: &mut ModelWeights, name: &str, index: usize| -> Result<NormW> {
            if ada {
                return Ok(NormW::Ada(index));
            }
            norm_rows.extend(hw.take(&format!("{name}.weight"))?.into_f32());
            Ok(match arch.norm {
                NormStyle::Weight => NormW::Weight(index),
                _ => NormW::OnePlus(index),
            })
        };
        let mut layers = Vec::with_capacity(nl);
        for l in 0..nl {
            let p = format!("expert.layers.{l}");
            let norm_in = norm_of(&mut hw, &format!("{p}.input_layernorm"), 2 * l)?;
            let norm_post = norm_of(&mut hw, &format!("{p}.post_attention_layernorm"), 2 * l + 1)?;
            let gate = hw.take(&format!("{p}.mlp.gate_proj.weight"))?;
            let up = hw.take(&format!("{p}.mlp.up_proj.weight"))?;
            let gate_up = be.upload_weights(
                gate.data.concat(up.data),
                vec![0.0; 2 * f],
                WeightLayout::OutIn,
                1,
                w,
                2 * f,
            )?;
            layers.push(Layer {
                self_attention: arch.self_attention[l],
                norm_in,
                norm_post,
                q: take_linear(be, &mut hw, &format!("{p}.self_attn.q_proj"), false)?,
                k: take_linear(be, &mut hw, &format!("{p}.self_attn.k_proj"), false)?,
                v: take_linear(be, &mut hw, &format!("{p}.self_attn.v_proj"), false)?,
                o: take_linear(be, &mut hw, &format!("{p}.self_attn.o_proj"), false)?,
                gate_up,
                down: take_linear(be, &mut hw, &format!("{p}.mlp.down_proj"), false)?,
            });
        }
        let final_norm = norm_of(&mut hw, "expert.norm", 2 * nl)?;
        let norms = match norm_rows.is_empty() {
            true => None,
            false => {
                let t = be.tensor(2 * nl + 1, w)?;
                be.write(t, &norm_rows)?;
                Some(t)
            }
        };
        let time = match arch.kind {
            ExpertKind::SmolVla | ExpertKind::Pi0 => {
                let m = hw.take("action_time_mlp_in.weight")?;
                let bias = hw.take("action_time_mlp_in.bias")?.into_f32();
                // Each row of [W, 2W]: the first W columns multiply the action embedding.
                let (actions, time) = m.data.split_chunks(2 * w, w);
                TimeWeights::ActionTime {
                    actions: be.upload_weights(actions, vec![0.0; w], WeightLayout::OutIn, 1, w, w)?,
                    time: be.upload_weights(time, bias, WeightLayout::OutIn, 1, w, w)?,
                    out: take_linear(be, &mut hw, "action_time_mlp_out", true)?,
                }
            }
            ExpertKind::Pi05 => {
                let mut dense = Vec::with_capacity(2 * nl + 1);
                for l in 0..nl {
                    for n in ["input_layernorm", "post_attention_layernorm"] {
                        dense.push(take_linear(be, &mut hw, &format!("expert.layers.{l}.{n}.dense"), true)?);
                    }
                }
                dense.push(take_linear(be, &mut hw, "expert.norm.dense", true)?);
                TimeWeights::Ada {
                    mlp_in: take_linear(be, &mut hw, "time_mlp_in", true)?,
                    mlp_out: take_linear(be, &mut hw, "time_mlp_out", true)?,
                    dense,
                }
            }
        };
        let state_proj = match arch.state_row() {
            true => Some(take_linear(be, &mut hw, "state_proj", true)?),
            false => None,
        };
        let weights = Weights {
            in_proj: take_linear(be, &mut hw, "action_in_proj", true)?,
            out_proj: take_linear(be, &mut hw, "action_out_proj", true)?,
            state_proj,
            time,
            layers,
            final_norm,
            norms,
        };
        Ok(Model {
            arch,
            w: weights,
            tables: HashMap::new(),
            workspaces: HashMap::new(),
            filters: HashMap::new(),
            noise_bufs: HashMap::new(),
            chunk: None,
        })
    }

    /// Builds (once per step count) the time embeddings of the N steps and everything computed
    /// from them alone; all N steps go through each linear as one M = N product.
    fn ensure_tables<B: Backend>(&mut self, be: &mut B, steps: usize) -> Result<()> {
        if self.tables.contains_key(&steps) {
            return Ok(());
        }
        let (a, n) = (&self.arch, steps);
        let w = a.width;
        let temb: Vec<f32> =
            (0..n).flat_map(|i| time_embedding(step_time(i, n), w, a.min_period, a.max_period)).collect();
        let all = RowGroup::all(n);
        let tsin = be.tensor(n, w)?;
        be.write(tsin, &temb)?;
        let tables = match &self.w.time {
            TimeWeights::ActionTime { time, .. } => {
                let t = be.tensor(n, w)?;
                be.linear(tsin, time, &all, Epilogue::NONE, t);
                Tables { time: Some(t), mods: Vec::new() }
            }
            TimeWeights::Ada { mlp_in, mlp_out, dense } => {
                let hidden = be.tensor(n, w)?;
                be.linear(tsin, mlp_in, &all, Epilogue::act(Activation::Silu), hidden);
                let cond = be.tensor(n, w)?;
                be.linear(hidden, mlp_out, &all, Epilogue::act(Activation::Silu), cond);
                let mut mods = Vec::with_capacity(dense.len());
                for d in dense {
                    let t = be.tensor(n, 3 * w)?;
                    be.linear(cond, d, &all, Epilogue::NONE, t);
                    mods.push(t);
                }
                Tables { time: None, mods }
            }
        };
        self.tables.insert(steps, tables);
        Ok(())
    }

    fn table_values(&self, steps: usize) -> usize {
        let w = self.arch.width;
        match &self.w.time {
            TimeWeights::ActionTime { .. } => 2 * steps * w,
            TimeWeights::Ada { dense, .. } => steps * (3 * w + 3 * w * dense.len()),
        }
    }

    /// Rows per item of a prefix set's cached part.
    fn cache_len(&self, tokens: usize) -> usize {
        tokens + self.arch.state_row() as usize
    }

    fn workspace_values(&self, (batch, p, pu): ShapeKey) -> usize {
        let a = &self.arch;
        let (w, kv, d, t) = (a.width, a.kv_width(), a.head_dim, a.horizon);
        let rows = MAX_STREAMS * batch * t;
        let cross = a.self_attention.iter().filter(|s| !**s).count();
        let set = |tokens: usize| {
            let len = self.cache_len(tokens);
            batch * len
                + 2 * a.layers * batch * len * kv
                + 2 * cross * batch * tokens * kv
                + batch * t * d
                + batch * d
        };
        let sets = set(p) + if pu > 0 { set(pu) } else { 0 };
        sets + t * d
            + t * t
            + batch * (a.max_state_dim + w)
            + rows * (3 * w + 2 * a.q_width() + 2 * kv + 3 * a.mlp_dim)
            + 2 * batch * t * w
    }

    fn ensure_workspace<B: Backend>(&mut self, be: &mut B, key: ShapeKey) -> Result<()> {
        if self.workspaces.contains_key(&key) {
            return Ok(());
        }
        let (batch, p, pu) = key;
        let a = &self.arch;
        let (w, kv, d, t) = (a.width, a.kv_width(), a.head_dim, a.horizon);
        let rows = MAX_STREAMS * batch * t;
        let mut sets = Vec::new();
        for tokens in [p, pu] {
            if tokens == 0 {
                continue;
            }
            let len = self.cache_len(tokens);
            let (mut k, mut v, mut raw) = (Vec::new(), Vec::new(), Vec::new());
            for &self_attn in &a.self_attention {
                let cache_rows = if self_attn { batch * len } else { batch * tokens };
                k.push(be.tensor(cache_rows, kv)?);
                v.push(be.tensor(cache_rows, kv)?);
                raw.push(match self_attn {
                    true => None,
                    false => Some((be.tensor(batch * tokens, kv)?, be.tensor(batch * tokens, kv)?)),
                });
            }
            sets.push(PrefixSet {
                tokens,
                len,
                mask: be.tensor(batch, len)?,
                k,
                v,
                raw,
                rope: be.tensor(batch * t, d)?,
                rope_state: if a.state_row() { Some(be.tensor(batch, d)?) } else { None },
            });
        }
        let rope_cross = match a.self_attention.iter().any(|s| !*s) {
            true => {
                let tab = be.tensor(t, d)?;
                let rows: Vec<f32> = (0..t).flat_map(|j| rope_row(a.rope, j, d)).collect();
                be.write(tab, &rows)?;
                Some(tab)
            }
            false => None,
        };
        let own_mask = match a.causal {
            true => {
                let m = be.tensor(t, t)?;
                let causal: Vec<f32> = (0..t * t).map(|x| if x % t <= x / t { 1.0 } else { 0.0 }).collect();
                be.write(m, &causal)?;
                Some(m)
            }
            false => None,
        };
        let state = match a.state_row() {
            true => Some((be.tensor(batch, a.max_state_dim)?, be.tensor(batch, w)?)),
            false => None,
        };
        let ws = Workspace {
            sets,
            rope_cross,
            own_mask,
            state,
            h: be.tensor(rows, w)?,
            nrm: be.tensor(rows, w)?,
            y: be.tensor(rows, w)?,
            q: be.tensor(rows, a.q_width())?,
            k: be.tensor(rows, kv)?,
            v: be.tensor(rows, kv)?,
            att: be.tensor(rows, a.q_width())?,
            gu: be.tensor(rows, 2 * a.mlp_dim)?,
            act: be.tensor(rows, a.mlp_dim)?,
            e1: be.tensor(batch * t, w)?,
            e2: be.tensor(batch * t, w)?,
        };
        self.workspaces.insert(key, ws);
        Ok(())
    }

    fn filter<B: Backend>(&mut self, be: &mut B, sigma: Option<f32>) -> Result<Option<Tensor>> {
        let Some(sigma) = sigma else { return Ok(None) };
        if let Some(t) = self.filters.get(&sigma.to_bits()) {
            return Ok(Some(*t));
        }
        let n = self.arch.horizon;
        let t = be.tensor(n, n)?;
        be.write(t, &gaussian_filter_matrix(n, sigma))?;
        self.filters.insert(sigma.to_bits(), t);
        Ok(Some(t))
    }

    /// Backend bytes a chunk of this shape would add to what is allocated.
    pub fn workspace_bytes(&self, obs: &Observation, batch: usize, steps: usize, plan: &EvalPlan) -> u64 {
        let key = shape_key(obs, batch, plan);
        let mut values = 0u64;
        if !self.workspaces.contains_key(&key) {
            values += self.workspace_values(key) as u64;
        }
        if !self.tables.contains_key(&steps) {
            values += self.table_values(steps) as u64;
        }
        // The host copies of one layer's prefix while it is uploaded.
        values += 2 * (batch * self.cache_len(key.1.max(key.2)) * self.arch.kv_width()) as u64;
        values * 4
    }

    /// Uploads one prefix set: each layer's K/V rows of batch row b from item `b % B_obs`, padded
    /// tokens zeroed (they are never attended, and zeros keep every backend's arithmetic finite);
    /// the mask and the RoPE tables.
    fn upload_prefix<B: Backend>(&self, be: &mut B, p: &Prefix, set: &PrefixSet, batch: usize) -> Result<()> {
        let a = &self.arch;
        let (kv, d, t) = (a.kv_width(), a.head_dim, a.horizon);
        let (len, tokens) = (set.len, set.tokens);
        let items = p.batch;
        for l in 0..a.layers {
            for (data, dst) in [(&p.keys, 0), (&p.values, 1)] {
                let mut host = vec![0f32; batch * len * kv];
                for b in 0..batch {
                    let i = b % items;
                    let src = &data[((l * items + i) * tokens) * kv..][..tokens * kv];
                    for (tok, row) in src.chunks(kv).enumerate() {
                        if p.mask[i * tokens + tok] {
                            host[(b * len + tok) * kv..][..kv].copy_from_slice(row);
                        }
                    }
                }
                let target = match &set.raw[l] {
                    // Cross layers: the cache as given, projected per chunk ([B·P] rows, no state slot).
                    Some((rk, rv)) => {
                        debug_assert_eq!(len, tokens);
                        if dst == 0 {
                            *rk
                        } else {
                            *rv
                        }
                    }
                    None if dst == 0 => set.k[l],
                    None => set.v[l],
                };
                be.write(target, &host)?;
            }
        }
        let mut mask = vec![0f32; batch * len];
        let mut rope = Vec::with_capacity(batch * t * d);
        let mut rope_state = Vec::new();
        let offset = a.state_row() as usize;
        for b in 0..batch {
            let i = b % items;
            for tok in 0..tokens {
                mask[b * len + tok] = p.mask[i * tokens + tok] as u8 as f32;
            }
            if a.state_row() {
                mask[b * len + tokens] = 1.0;
            }
            let n_valid = p.n_valid(i);
            for j in 0..t {
                rope.extend(rope_row(a.rope, n_valid + offset + j, d));
            }
            rope_state.extend(rope_row(a.rope, n_valid, d));
        }
        be.write(set.mask, &mask)?;
        be.write(set.rope, &rope)?;
        if let Some(rs) = set.rope_state {
            be.write(rs, &rope_state)?;
        }
        Ok(())
    }

    /// Uploads one chunk's inputs and, unless `deferred`, computes the per-chunk work. Batch row b
    /// reads observation item `b % obs.batch` (ensemble draws are consecutive copies of the batch).
    pub fn begin_chunk<B: Backend>(
        &mut self,
        be: &mut B,
        obs: &Observation,
        batch: usize,
        steps: usize,
        plan: &EvalPlan,
        deferred: bool,
    ) -> Result<()> {
        let prefix = obs.prefix.as_ref().ok_or_else(|| {
            Error::Observation(format!(
                "the {} expert needs prefix_keys / prefix_values",
                self.arch.kind.name()
            ))
        })?;
        let key = shape_key(obs, batch, plan);
        self.ensure_tables(be, steps)?;
        self.ensure_workspace(be, key)?;
        let smooth = self.filter(be, plan.smooth_feature)?;
        let noise = match plan.wng_noise {
            Some(n) => {
                let rows = n.len() / self.arch.width;
                if !self.noise_bufs.contains_key(&rows) {
                    let buf = be.tensor(rows, self.arch.width)?;
                    self.noise_bufs.insert(rows, buf);
                }
                let buf = self.noise_bufs[&rows];
                be.write(buf, n)?;
                Some(buf)
            }
            None => None,
        };
        let ws = &self.workspaces[&key];
        self.upload_prefix(be, prefix, &ws.sets[0], batch)?;
        if key.2 > 0 {
            let u = obs.prefix_uncond.as_ref().expect("the key has an unconditional prefix");
            self.upload_prefix(be, u, &ws.sets[1], batch)?;
        }
        if let Some((state, _)) = ws.state {
            let s = self.arch.max_state_dim;
            let mut host = vec![0f32; batch * s];
            for b in 0..batch {
                let i = b % obs.batch;
                host[b * s..][..obs.state_dim]
                    .copy_from_slice(&obs.state[i * obs.state_dim..][..obs.state_dim]);
            }
            be.write(state, &host)?;
        }
        self.chunk = Some(Chunk { key, steps, noise, smooth });
        if !deferred {
            self.refresh_conditioning(be)?;
        }
        Ok(())
    }

    fn pass<'a>(&'a self, plan: &'a EvalPlan<'a>) -> Result<Pass<'a>> {
        let chunk =
            self.chunk.as_ref().ok_or_else(|| Error::Internal("velocity before begin_chunk".into()))?;
        Ok(Pass {
            a: &self.arch,
            w: &self.w,
            tabs: &self.tables[&chunk.steps],
            ws: &self.workspaces[&chunk.key],
            chunk,
            plan,
        })
    }

    /// The per-chunk work: SmolVLA's cross-attention K/V, π0's state row, for each prefix set.
    pub fn refresh_conditioning<B: Backend>(&mut self, be: &mut B) -> Result<()> {
        let plan = EvalPlan::default();
        let pass = self.pass(&plan)?;
        for set in &pass.ws.sets {
            pass.cross_kv(be, set);
            pass.state_row(be, set);
        }
        Ok(())
    }

    /// One velocity evaluation of `streams` at step `step` (see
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
        let pass = self.pass(plan)?;
        if streams.contains(&Stream::Uncond) && pass.ws.sets.len() < 2 {
            return Err(Error::Internal("an unconditional stream without an unconditional prefix".into()));
        }
        pass.velocity(be, step, x, streams, out, slot);
        Ok(())
    }
}

/// Borrowed view of one chunk's state, so the per-step code reads as the equations.
struct Pass<'a> {
    a: &'a ExpertArch,
    w: &'a Weights,
    tabs: &'a Tables,
    ws: &'a Workspace,
    chunk: &'a Chunk,
    plan: &'a EvalPlan<'a>,
}

/// The first layer where streams of these roles compute something different.
fn fork_layer(streams: &[Stream], blocks: &[usize]) -> usize {
    let mut fork = usize::MAX;
    for s in &streams[1..] {
        let f = match s {
            Stream::Coherent => usize::MAX,
            Stream::Incoherent | Stream::Noised => blocks.iter().copied().min().unwrap_or(usize::MAX),
            // Every layer reads the prefix.
            Stream::Uncond => 0,
        };
        fork = fork.min(f);
    }
    fork
}

/// Runs of consecutive streams that read the same prefix set: (first stream, count, set).
fn runs(streams: &[Stream]) -> Vec<(usize, usize, usize)> {
    let set = |s: &Stream| (*s == Stream::Uncond) as usize;
    let mut out: Vec<(usize, usize, usize)> = Vec::new();
    for (i, s) in streams.iter().enumerate() {
        match out.last_mut() {
            Some(r) if r.2 == set(s) => r.1 += 1,
            _ => out.push((i, 1, set(s))),
        }
    }
    out
}

impl Pass<'_> {
    fn batch(&self) -> usize {
        self.chunk.key.0
    }

    fn norm_spec(&self, n: NormW, step: usize) -> Norm {
        let a = self.a;
        let table = |row| TableRow { table: self.w.norms.expect("norm weights"), row, col: 0 };
        match n {
            NormW::Weight(r) => Norm { scale: NormScale::Weight(table(r)), ..Norm::rms(a.eps) },
            NormW::OnePlus(r) => Norm { scale: NormScale::OnePlusWeight(table(r)), ..Norm::rms(a.eps) },
            NormW::Ada(i) => Norm {
                kind: NormKind::Rms,
                modulation: Some(Modulation {
                    table: self.tabs.mods[i],
                    row: step,
                    scale_col: 0,
                    shift_col: a.width,
                }),
                ..Norm::rms(a.eps)
            },
        }
    }

    /// `dst += lin(x)` on the first `rows` rows, or, under adaRMS, `dst += lin(x) ⊙ gate` with the
    /// gate third of norm `n`'s modulation row (through `tmp`).
    #[allow(clippy::too_many_arguments)]
    fn residual<B: Backend>(
        &self,
        be: &mut B,
        x: Tensor,
        lin: &Linear,
        rows: usize,
        n: NormW,
        step: usize,
        dst: Tensor,
    ) {
        let all = RowGroup::all(rows);
        match n {
            NormW::Ada(i) => {
                be.linear(x, lin, &all, Epilogue::NONE, self.ws.y);
                let gate = TableRow { table: self.tabs.mods[i], row: step, col: 2 * self.a.width };
                be.gated_residual(self.ws.y, dst, rows, gate);
            }
            _ => be.linear(x, lin, &all, Epilogue::RESIDUAL, dst),
        }
    }

    /// The gated MLP of a layer on the first `rows` rows of `h`: `h += down(act(gate(u)) ⊙ up(u))`,
    /// `u = norm_post(h)`.
    fn mlp<B: Backend>(&self, be: &mut B, layer: &Layer, h: Tensor, rows: usize, step: usize) {
        let ws = self.ws;
        be.norm(h, rows, &self.norm_spec(layer.norm_post, step), ws.nrm);
        be.linear(ws.nrm, &layer.gate_up, &RowGroup::all(rows), Epilogue::NONE, ws.gu);
        be.gated_activation(ws.gu, rows, self.a.act, ws.act);
        self.residual(be, ws.act, &layer.down, rows, layer.norm_post, step, h);
    }

    /// SmolVLA's cross-attention layers: the prefix's K/V through the layer's k/v projections.
    fn cross_kv<B: Backend>(&self, be: &mut B, set: &PrefixSet) {
        let all = RowGroup::all(self.batch() * set.tokens);
        for (l, layer) in self.w.layers.iter().enumerate() {
            if let Some((rk, rv)) = set.raw[l] {
                be.linear(rk, &layer.k, &all, Epilogue::NONE, set.k[l]);
                be.linear(rv, &layer.v, &all, Epilogue::NONE, set.v[l]);
            }
        }
    }

    /// π0's state row through every layer over its prefix: its K/V of each layer go to row P of
    /// each item's cached part, where the action rows read them every step.
    fn state_row<B: Backend>(&self, be: &mut B, set: &PrefixSet) {
        let (Some(proj), Some((state, hs)), Some(rope)) = (&self.w.state_proj, self.ws.state, set.rope_state)
        else {
            return;
        };
        let (a, ws, bsz) = (self.a, self.ws, self.batch());
        let all = RowGroup::all(bsz);
        be.linear(state, proj, &all, Epilogue::NONE, hs);
        for (l, layer) in self.w.layers.iter().enumerate() {
            be.norm(hs, bsz, &self.norm_spec(layer.norm_in, 0), ws.nrm);
            be.linear(ws.nrm, &layer.q, &all, Epilogue::NONE, ws.q);
            be.linear(ws.nrm, &layer.k, &all, Epilogue::NONE, ws.k);
            be.linear(ws.nrm, &layer.v, &all, Epilogue::NONE, ws.v);
            be.rope(ws.q, 0, bsz, a.heads, rope);
            be.rope(ws.k, 0, bsz, a.kv_heads, rope);
            for b in 0..bsz {
                be.copy_rows(ws.k, b, set.k[l], b * set.len + set.tokens, 1);
                be.copy_rows(ws.v, b, set.v[l], b * set.len + set.tokens, 1);
            }
            if l + 1 == self.w.layers.len() {
                // The last layer's output of the state row is never read.
                break;
            }
            let spec = AttnSpec {
                kv_heads: a.kv_heads,
                key_mask: Some(set.mask),
                ..AttnSpec::new(bsz, 1, bsz, set.len, a.heads, a.head_dim)
            };
            be.attention(ws.q, set.k[l], set.v[l], ws.att, &spec);
            self.residual(be, ws.att, &layer.o, bsz, layer.norm_in, 0, hs);
            self.mlp(be, layer, hs, bsz, 0);
        }
    }

    /// The action rows' input to the first layer, into rows `0..B·T` of `h`.
    fn embed<B: Backend>(&self, be: &mut B, step: usize, x: Tensor) {
        let (ws, w) = (self.ws, self.w);
        let rows = self.batch() * self.a.horizon;
        let all = RowGroup::all(rows);
        match &w.time {
            TimeWeights::ActionTime { actions, out, .. } => {
                be.linear(x, &w.in_proj, &all, Epilogue::NONE, ws.e1);
                be.linear(ws.e1, actions, &all, Epilogue::NONE, ws.e2);
                let time = self.tabs.time.expect("action-time table");
                be.add_bias_act(
                    ws.e2,
                    time,
                    &[BiasRows { x_row: 0, rows, table_row: step }],
                    Activation::Silu,
                );
                be.linear(ws.e2, out, &all, Epilogue::NONE, ws.h);
            }
            TimeWeights::Ada { .. } => be.linear(x, &w.in_proj, &all, Epilogue::NONE, ws.h),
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
        let (a, ws, plan) = (self.a, self.ws, self.plan);
        let (bsz, t) = (self.batch(), a.horizon);
        let seq_rows = bsz * t;
        self.embed(be, step, x);

        let fork = if streams.len() > 1 { fork_layer(streams, plan.blocks) } else { usize::MAX };
        let mut active = if fork == usize::MAX { streams.len() } else { 1 };
        for (l, layer) in self.w.layers.iter().enumerate() {
            if l == fork {
                for s in 1..streams.len() {
                    be.copy_rows(ws.h, 0, ws.h, s * seq_rows, seq_rows);
                }
                active = streams.len();
            }
            let rows = active * seq_rows;
            let chosen = plan.blocks.iter().position(|&b| b == l);
            if let (Some(j), Some(noise)) = (chosen, self.chunk.noise) {
                let src = (step * plan.blocks.len() + j) * seq_rows;
                for (s, role) in streams[..active].iter().enumerate() {
                    if *role == Stream::Noised {
                        be.add_rows(noise, src, ws.h, s * seq_rows, seq_rows);
                    }
                }
            }
            if let (Some(_), Some(m)) = (chosen, self.chunk.smooth) {
                let starts: Vec<usize> = (0..active * bsz).map(|j| j * t).collect();
                be.mix_rows(ws.h, m, &starts, ws.nrm);
                be.copy_rows(ws.nrm, 0, ws.h, 0, rows);
            }
            self.attention_block(be, layer, l, step, &streams[..active], chosen.is_some());
            self.mlp(be, layer, ws.h, rows, step);
        }
        let rows = active * seq_rows;
        be.norm(ws.h, rows, &self.norm_spec(self.w.final_norm, step), ws.nrm);
        let g = [RowGroup { x_row: 0, out_row: slot * seq_rows, rows, index: 0 }];
        be.linear(ws.nrm, &self.w.out_proj, &g, Epilogue::NONE, out);
    }

    /// `h += o_proj(attention)` of one layer for the `streams` (all active), with the identity map
    /// for the incoherent streams' action rows when the layer is `chosen`.
    fn attention_block<B: Backend>(
        &self,
        be: &mut B,
        layer: &Layer,
        l: usize,
        step: usize,
        streams: &[Stream],
        chosen: bool,
    ) {
        let (a, ws) = (self.a, self.ws);
        let (bsz, t) = (self.batch(), a.horizon);
        let seq_rows = bsz * t;
        let rows = streams.len() * seq_rows;
        let all = RowGroup::all(rows);
        be.norm(ws.h, rows, &self.norm_spec(layer.norm_in, step), ws.nrm);
        if layer.self_attention {
            // Incoherent streams (last) of a chosen layer output their own V: Q and K only for the rest.
            let identity = chosen && streams.contains(&Stream::Incoherent);
            let full = match identity {
                true => streams.iter().take_while(|s| **s != Stream::Incoherent).count(),
                false => streams.len(),
            };
            if full > 0 {
                let qk = RowGroup::all(full * seq_rows);
                be.linear(ws.nrm, &layer.q, &qk, Epilogue::NONE, ws.q);
                be.linear(ws.nrm, &layer.k, &qk, Epilogue::NONE, ws.k);
            }
            be.linear(ws.nrm, &layer.v, &all, Epilogue::NONE, ws.v);
            for (s0, n, si) in runs(streams) {
                let set = &self.ws.sets[si];
                let n_full = full.saturating_sub(s0).min(n);
                if n_full > 0 {
                    be.rope(ws.q, s0 * seq_rows, n_full * seq_rows, a.heads, set.rope);
                    be.rope(ws.k, s0 * seq_rows, n_full * seq_rows, a.kv_heads, set.rope);
                }
                let spec = AttnSpec {
                    kv_heads: a.kv_heads,
                    identity_from: n_full * bsz,
                    q_row0: s0 * seq_rows,
                    key_mask: Some(set.mask),
                    own: Some(OwnKv { k: ws.k, v: ws.v, mask: ws.own_mask }),
                    ..AttnSpec::new(n * bsz, t, bsz, set.len, a.heads, a.head_dim)
                };
                be.attention(ws.q, set.k[l], set.v[l], ws.att, &spec);
            }
        } else {
            be.linear(ws.nrm, &layer.q, &all, Epilogue::NONE, ws.q);
            be.rope(ws.q, 0, rows, a.heads, ws.rope_cross.expect("cross-attention RoPE table"));
            for (s0, n, si) in runs(streams) {
                let set = &self.ws.sets[si];
                let spec = AttnSpec {
                    kv_heads: a.kv_heads,
                    q_row0: s0 * seq_rows,
                    key_mask: Some(set.mask),
                    ..AttnSpec::new(n * bsz, t, bsz, set.tokens, a.heads, a.head_dim)
                };
                be.attention(ws.q, set.k[l], set.v[l], ws.att, &spec);
            }
        }
        self.residual(be, ws.att, &layer.o, rows, layer.norm_in, step, ws.h);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_fork_where_their_roles_differ() {
        use Stream::*;
        assert_eq!(fork_layer(&[Coherent, Incoherent], &[8, 9, 10]), 8);
        assert_eq!(fork_layer(&[Coherent, Uncond], &[]), 0);
        assert_eq!(fork_layer(&[Coherent, Noised], &[3, 1]), 1);
        assert_eq!(fork_layer(&[Coherent], &[2]), usize::MAX);
        assert_eq!(runs(&[Coherent, Uncond]), vec![(0, 1, 0), (1, 1, 1)]);
        assert_eq!(runs(&[Coherent, Incoherent]), vec![(0, 2, 0)]);
        assert_eq!(runs(&[Uncond]), vec![(0, 1, 1)]);
    }
}
