//! The VLM prefix of SmolVLA, π0 and π0.5: images, tokens (and SmolVLA's state) → the per-layer
//! key/value cache the action expert reads, exactly as LeRobot 0.4.4's `sample_actions` stores it
//! after its prefix pass (docs/models/vlm.md is the spec).
//!
//! The networks are reusable pieces written once against the [`Backend`] contract, outside the
//! expert's forward pass: a SigLIP encoder ([`vit`]), the connectors ([`connector`]: SmolVLM's
//! pixel shuffle + `modality_projection`, PaliGemma's projector), a decoder LM in its Llama and
//! Gemma flavours ([`lm`]); one file per family's prefix assembly ([`smolvla`], [`pi0`]: token
//! order, masks, positions, scaling). What needs no device stays on the host: the im2col of the
//! patches, the token-embedding rows (read from the memory-mapped table), the row plan.
//!
//! ```no_run
//! # fn main() -> acg::Result<()> {
//! use acg::vlm::{PrefixInputs, VlmCheckpoint, VlmModel};
//! let dir = std::path::Path::new("checkpoints/my-smolvla");
//! let ck = acg::checkpoint::Checkpoint::open(dir)?;
//! let mut policy = acg::Policy::new(acg::cpu::CpuBackend::new(), ck.load()?)?;
//! policy.attach_vlm(VlmCheckpoint::open(dir, &ck.model, None)?.load()?)?;
//! # let (images, image_masks, tokens, token_mask, state) = (vec![], vec![], vec![], vec![], vec![]);
//! let inputs = PrefixInputs {
//!     batch: 1, cameras: 3, height: 512, width: 512,
//!     images: &images,            // [B, n_cams, 3, H, W] f32: resized, padded, scaled to [-1, 1]
//!     image_masks: &image_masks,  // [B, n_cams] bool
//!     lang_len: 48, tokens: &tokens, token_mask: &token_mask,  // [B, L] i64, bool
//!     state: Some(&state),        // [B, ≤ max_state_dim] normalised (SmolVLA, π0; None for π0.5)
//! };
//! let obs = policy.prefix_observation(&inputs)?;  // prefix K/V (+ π0's state) as an Observation
//! let actions = policy.sample(&obs, &acg::Noise::Seed(0), &Default::default())?;
//! # Ok(()) }
//! ```

pub mod config;
mod connector;
mod lm;
mod pi0;
mod smolvla;
mod vit;
pub mod weights;

use std::collections::HashMap;

pub use config::{ImageSpecialTokens, VlmConfig};
pub use weights::{EmbeddingTable, VlmCheckpoint, VlmWeights};

use crate::backend::{Backend, Epilogue, Linear, RowGroup, Tensor};
use crate::error::{Error, Result};
use crate::models::expert::ExpertKind;
use crate::observation::{Observation, Prefix};
use config::PrefixStyle;

/// One prefix pass's inputs, as LeRobot's model receives them (after the user-facing pipeline:
/// image resizing/padding and the [-1, 1] scaling, tokenisation, state normalisation).
#[derive(Debug, Clone, Copy)]
pub struct PrefixInputs<'a> {
    /// B, observations.
    pub batch: usize,
    /// The cameras the model receives, in `input_features` order (absent ones given as masked
    /// images where upstream adds them: π0's −1 images, SmolVLA's `empty_cameras`).
    pub cameras: usize,
    pub height: usize,
    pub width: usize,
    /// `[B, cameras, 3, H, W]`: what `prepare_images` / `_preprocess_images` give, in [-1, 1].
    pub images: &'a [f32],
    /// `[B, cameras]`: false = the camera is padding for that item (its tokens are masked).
    pub image_masks: &'a [bool],
    /// L, language tokens per item.
    pub lang_len: usize,
    /// `[B, L]` token ids of the VLM's tokenizer (`observation.language.tokens`).
    pub tokens: &'a [i64],
    /// `[B, L]`: true = a real token (`observation.language.attention_mask`).
    pub token_mask: &'a [bool],
    /// `[B, state_dim]`, state_dim ≤ `max_state_dim`, normalised (zero-padded here): SmolVLA's
    /// `state_proj` token and π0's expert state (returned in the observation); π0.5 takes none
    /// (its state is in the prompt).
    pub state: Option<&'a [f32]>,
}

/// Where a main row of the prefix comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Source {
    /// Token `token` of computed image `image` (the connector's output).
    Image { image: usize, token: usize },
    /// A token embedding, ·√width when `scaled` (language tokens; not SmolVLA's special tokens).
    Token { id: usize, scaled: bool },
}

/// One pass's layout: per item its valid main tokens in order with their place in the padded
/// prefix, the state rows' places (SmolVLA), the images to encode (item, camera).
pub(crate) struct Plan {
    pub rows: lm::Rows,
    /// P, the padded prefix length (the cache's and mask's).
    pub p_out: usize,
    pub main: Vec<Vec<(Source, usize)>>,
    pub state_pos: Option<Vec<usize>>,
    pub images: Vec<(usize, usize)>,
}

/// Device buffers, grown to the largest pass seen.
#[derive(Default)]
struct Work {
    vit: Option<vit::VitWork>,
    /// Shuffled features and the connector's output (`[images · tokens, …]`), with their rows.
    conn: Option<(usize, Tensor, Tensor)>,
    lm: Option<lm::LmWork>,
    /// K and V caches, `[L · R, G·d]`, with their rows.
    cache: Option<(usize, Tensor, Tensor)>,
    /// SmolVLA's state input `[B, max_state_dim]`, with its rows.
    state: Option<(usize, Tensor)>,
    tables: HashMap<lm::Rows, lm::RowTables>,
}

/// Where one pass's time went, in milliseconds of wall clock. On the CPU every op runs when called,
/// so the stages are what they say; on the GPU ops are only recorded, the whole pass executes at the
/// read-back, and the device time is all in `readback_ms`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PrefixTimings {
    /// Checks, the row plan, im2col, the embedding rows and every host → device write.
    pub host_ms: f64,
    /// The vision tower (patch embedding, encoder layers, post-LayerNorm).
    pub vision_ms: f64,
    /// The connector, the image tokens' copies and SmolVLA's state token.
    pub connector_ms: f64,
    /// The text layers (their K/V into the cache).
    pub lm_ms: f64,
    /// Reading the cache back and laying it out `[L, B, P, G, d]`.
    pub readback_ms: f64,
}

impl PrefixTimings {
    pub fn total_ms(&self) -> f64 {
        self.host_ms + self.vision_ms + self.connector_ms + self.lm_ms + self.readback_ms
    }
}

/// A checkpoint's VLM prefix networks on a backend (weights uploaded once; buffers reused).
pub struct VlmModel {
    config: VlmConfig,
    vit: vit::Vit,
    connector: connector::Connector,
    lm: lm::Lm,
    state_proj: Option<Linear>,
    embeddings: EmbeddingTable,
    /// √width as f32 (the language tokens' scale).
    lang_scale: f32,
    work: Work,
    timings: Option<PrefixTimings>,
}

impl VlmModel {
    /// Uploads the weights (moving them out of `w`).
    pub fn new<B: Backend>(be: &mut B, mut w: VlmWeights) -> Result<Self> {
        let vit = vit::Vit::new(be, &mut w)?;
        let connector = connector::Connector::new(be, &mut w)?;
        let lm = lm::Lm::new(be, &mut w)?;
        let state_proj = match w.config.prefix {
            PrefixStyle::SmolVla { .. } => Some(vit::linear(be, &mut w, "state_proj", true)?),
            PrefixStyle::Pi0 => None,
        };
        if let Some(extra) = w.tensors.keys().next() {
            return Err(Error::Internal(format!("VLM tensor `{extra}` was loaded but not used")));
        }
        let lang_scale = (w.config.text.hidden as f64).sqrt() as f32;
        Ok(VlmModel {
            config: w.config,
            vit,
            connector,
            lm,
            state_proj,
            embeddings: w.embeddings,
            lang_scale,
            work: Work::default(),
            timings: None,
        })
    }

    pub fn config(&self) -> &VlmConfig {
        &self.config
    }

    /// The stage times of the last pass that completed.
    pub fn last_timings(&self) -> Option<PrefixTimings> {
        self.timings
    }

    /// Token ids the embedding table holds (the text model's vocabulary).
    pub fn vocab_size(&self) -> usize {
        self.embeddings.rows()
    }

    /// Checks a pass's inputs against the model, before any device work; every failure names
    /// the tensor, item, camera and value ([`check_inputs`]).
    pub fn check(&self, x: &PrefixInputs) -> Result<()> {
        check_inputs(&self.config, self.vocab_size(), x)
    }

    fn plan(&self, x: &PrefixInputs) -> Plan {
        let t = self.config.tokens_per_image(x.height);
        match &self.config.prefix {
            PrefixStyle::SmolVla { special_tokens, prefix_length, .. } => {
                smolvla::plan(x, t, *special_tokens, *prefix_length)
            }
            PrefixStyle::Pi0 => pi0::plan(x, t),
        }
    }

    /// Backend bytes a pass over these inputs would add to what is allocated (an estimate that
    /// errs high; the pass is refused when it exceeds the memory available).
    pub fn workspace_bytes(&self, x: &PrefixInputs) -> u64 {
        let plan = self.plan(x);
        let (n_img, side) = (plan.images.len(), x.height);
        let img_rows = n_img * self.vit.patches_per_image(side);
        let tok_rows = n_img * self.config.tokens_per_image(side);
        let r = plan.rows.total();
        let w = &self.work;
        let mut v = 0usize;
        if w.vit.as_ref().is_none_or(|t| t.rows < img_rows) {
            v += self.vit.work_values(img_rows);
        }
        if w.conn.as_ref().is_none_or(|t| t.0 < tok_rows) {
            v += tok_rows
                * (self.connector.shuffled_cols(self.config.vision.hidden) + self.config.text.hidden);
        }
        if w.lm.as_ref().is_none_or(|t| t.rows < r) {
            v += self.lm.work_values(r);
        }
        // Host copies: the patches, the embeddings, the read-back caches and the output.
        let kv = self.lm.kv_width();
        v += img_rows * 3 * self.config.vision.patch.pow(2)
            + r * self.config.text.hidden
            + 2 * self.config.text.layers * (r + x.batch * plan.p_out) * kv;
        4 * v as u64
    }

    /// The prefix K/V cache of one pass: [`Prefix`] `[L, B, P, G, d]` (keys post-RoPE) with its
    /// `[B, P]` pad mask, as LeRobot's `sample_actions` stores it; masked tokens' K/V are zeros.
    pub fn prefix<B: Backend>(&mut self, be: &mut B, x: &PrefixInputs) -> Result<Prefix> {
        let clock = std::time::Instant::now();
        let mut lap = {
            let mut last = clock;
            move || {
                let now = std::time::Instant::now();
                let ms = (now - last).as_secs_f64() * 1e3;
                last = now;
                ms
            }
        };
        self.check(x)?;
        let need = self.workspace_bytes(x);
        if let Some(avail) = crate::io::available_memory() {
            if need > avail {
                return Err(Error::InvalidArgument(format!(
                    "the VLM prefix of {} items × {} cameras needs about {} of memory, more than the {} available",
                    x.batch,
                    x.cameras,
                    crate::io::human_bytes(need),
                    crate::io::human_bytes(avail)
                )));
            }
        }
        let plan = self.plan(x);
        let side = x.height;
        let n_img = plan.images.len();
        let np = self.vit.patches_per_image(side);
        let t_img = self.config.tokens_per_image(side);
        let (d, kv, layers) = (self.config.text.hidden, self.lm.kv_width(), self.config.text.layers);
        let rows = plan.rows;
        let r = rows.total();
        let main = rows.batch * rows.main;

        // Buffers (grown when a pass needs more rows than any before).
        let w = &mut self.work;
        if n_img > 0 && w.vit.as_ref().is_none_or(|t| t.rows < n_img * np) {
            w.vit = Some(self.vit.work(be, n_img * np)?);
        }
        if n_img > 0 && w.conn.as_ref().is_none_or(|t| t.0 < n_img * t_img) {
            let cols = self.connector.shuffled_cols(self.config.vision.hidden);
            w.conn = Some((n_img * t_img, be.tensor(n_img * t_img, cols)?, be.tensor(n_img * t_img, d)?));
        }
        if w.lm.as_ref().is_none_or(|t| t.rows < r) {
            w.lm = Some(self.lm.work(be, r)?);
        }
        if w.cache.as_ref().is_none_or(|t| t.0 < layers * r) {
            w.cache = Some((layers * r, be.tensor(layers * r, kv)?, be.tensor(layers * r, kv)?));
        }
        if let std::collections::hash_map::Entry::Vacant(e) = w.tables.entry(rows) {
            e.insert(self.lm.tables(be, rows)?);
        }

        // Host side, written before anything is recorded: the patches, the main rows' token
        // embeddings (zeros where image tokens go), SmolVLA's state, the mask and positions.
        if n_img > 0 {
            let img = 3 * side * side;
            let pix: Vec<&[f32]> =
                plan.images.iter().map(|&(b, c)| &x.images[(b * x.cameras + c) * img..][..img]).collect();
            be.write(w.vit.as_ref().expect("sized").patches, &self.vit.im2col(&pix, side))?;
        }
        let mut h = vec![0f32; main * d];
        let mut ids = Vec::new();
        let mut at = Vec::new();
        for (b, list) in plan.main.iter().enumerate() {
            for (t, (src, _)) in list.iter().enumerate() {
                if let Source::Token { id, scaled } = *src {
                    ids.push(id);
                    at.push((b * rows.main + t, scaled));
                }
            }
        }
        let emb = self.embeddings.gather(&ids)?;
        for (&(dst, scaled), e) in at.iter().zip(emb.chunks(d)) {
            let out = &mut h[dst * d..(dst + 1) * d];
            match scaled {
                true => out.iter_mut().zip(e).for_each(|(o, v)| *o = v * self.lang_scale),
                false => out.copy_from_slice(e),
            }
        }
        let lmw = w.lm.as_ref().expect("sized");
        be.write(lmw.h, &h)?;
        drop(h);
        if let (Some(proj), Some(s)) = (&self.state_proj, x.state) {
            let m = proj.in_dim;
            if w.state.as_ref().is_none_or(|t| t.0 < x.batch) {
                w.state = Some((x.batch, be.tensor(x.batch, m)?));
            }
            let sd = s.len() / x.batch;
            let mut padded = vec![0f32; x.batch * m];
            for b in 0..x.batch {
                padded[b * m..b * m + sd].copy_from_slice(&s[b * sd..(b + 1) * sd]);
            }
            be.write(w.state.as_ref().expect("sized").1, &padded)?;
        }
        let valid: Vec<usize> = plan.main.iter().map(Vec::len).collect();
        let tabs = &w.tables[&rows];
        self.lm.fill_tables(be, rows, tabs, &valid)?;

        // Device: vision tower, connector, image tokens into place, state token, the LM.
        let mut t = PrefixTimings { host_ms: lap(), ..Default::default() };
        if n_img > 0 {
            let vw = w.vit.as_ref().expect("sized");
            self.vit.forward(be, vw, n_img, side, vw.x)?;
            t.vision_ms = lap();
            let (_, shuffled, tokens) = *w.conn.as_ref().expect("sized");
            self.connector.forward(be, vw.x, n_img, side / self.config.vision.patch, shuffled, tokens);
            for (b, list) in plan.main.iter().enumerate() {
                for (t, (src, _)) in list.iter().enumerate() {
                    // One copy per image: its tokens are consecutive in the plan.
                    if let Source::Image { image, token: 0 } = *src {
                        be.copy_rows(tokens, image * t_img, lmw.h, b * rows.main + t, t_img);
                    }
                }
            }
        }
        if let (Some(proj), Some((_, st))) = (&self.state_proj, w.state) {
            let g = [RowGroup { x_row: 0, out_row: main, rows: x.batch, index: 0 }];
            be.linear(st, proj, &g, Epilogue::NONE, lmw.h);
        }
        t.connector_ms = lap();
        let (_, kc, vc) = *w.cache.as_ref().expect("sized");
        self.lm.forward(be, lmw, rows, tabs, kc, vc);
        t.lm_ms = lap();
        let k_rows = be.read(kc, layers * r)?;
        let v_rows = be.read(vc, layers * r)?;

        // The padded [L, B, P, G, d] layout and its mask.
        let p = plan.p_out;
        let mut keys = vec![0f32; layers * x.batch * p * kv];
        let mut values = vec![0f32; keys.len()];
        let mut mask = vec![false; x.batch * p];
        let mut place = |src_row: usize, b: usize, pos: usize| {
            mask[b * p + pos] = true;
            for l in 0..layers {
                let s = (l * r + src_row) * kv;
                let o = ((l * x.batch + b) * p + pos) * kv;
                keys[o..o + kv].copy_from_slice(&k_rows[s..s + kv]);
                values[o..o + kv].copy_from_slice(&v_rows[s..s + kv]);
            }
        };
        for (b, list) in plan.main.iter().enumerate() {
            for (t, &(_, pos)) in list.iter().enumerate() {
                place(b * rows.main + t, b, pos);
            }
        }
        if let Some(sp) = &plan.state_pos {
            for (b, &pos) in sp.iter().enumerate() {
                place(main + b, b, pos);
            }
        }
        let g = self.config.text.kv_heads;
        let prefix = Prefix::new(keys, values, [layers, x.batch, p, g, self.config.text.head_dim], mask)?;
        t.readback_ms = lap();
        self.timings = Some(t);
        Ok(prefix)
    }

    /// [`VlmModel::prefix`] as an observation for the expert: the prefix K/V and mask, with π0's
    /// state (zero-padded by the sampler) attached.
    pub fn observation<B: Backend>(&mut self, be: &mut B, x: &PrefixInputs) -> Result<Observation<'static>> {
        let p = self.prefix(be, x)?;
        let shape = p.shape();
        let obs = Observation::from_prefix(p.keys, p.values, shape, p.mask)?;
        match (self.config.kind, x.state) {
            (ExpertKind::Pi0, Some(s)) => obs.with_state(s.to_vec(), s.len() / x.batch),
            _ => Ok(obs),
        }
    }
}

/// Checks one prefix pass's inputs against a VLM config whose embedding table has `vocab` rows,
/// before any device work (on a loaded [`VlmModel`] or an opened [`VlmCheckpoint`]); every failure
/// names the tensor, item, camera and value.
pub fn check_inputs(config: &VlmConfig, vocab: usize, x: &PrefixInputs) -> Result<()> {
    let bad = |m: String| Err(Error::Observation(m));
    let (b, c, h, w, l) = (x.batch, x.cameras, x.height, x.width, x.lang_len);
    if b == 0 || c == 0 {
        return bad(format!("the prefix needs at least one item and one camera, got batch {b}, cameras {c}"));
    }
    if b > crate::sampler::MAX_BATCH || c > 64 || l > 1 << 16 {
        return bad(format!(
            "batch {b}, cameras {c} or language length {l} is beyond the supported bounds ({}, 64, 65536)",
            crate::sampler::MAX_BATCH
        ));
    }
    config.check_image_size(h, w).map_err(Error::Observation)?;
    let img = 3 * h * w;
    if Some(x.images.len()) != b.checked_mul(c).and_then(|n| n.checked_mul(img)) {
        return bad(format!(
            "images hold {} values, expected [B = {b}, cameras = {c}, 3, {h}, {w}]",
            x.images.len()
        ));
    }
    if x.image_masks.len() != b * c {
        return bad(format!(
            "image_masks hold {} values, expected [B = {b}, cameras = {c}]",
            x.image_masks.len()
        ));
    }
    if x.tokens.len() != b * l || x.token_mask.len() != b * l {
        return bad(format!(
            "tokens hold {} and token_mask {} values, expected [B = {b}, L = {l}]",
            x.tokens.len(),
            x.token_mask.len()
        ));
    }
    for (i, chunk) in x.images.chunks(img).enumerate() {
        if !x.image_masks[i] {
            continue;
        }
        if let Some(p) = chunk.iter().position(|v| !v.is_finite()) {
            return bad(format!(
                "images[item {}, camera {}] has a non-finite value {} at [{}, {}, {}]",
                i / c,
                i % c,
                chunk[p],
                p / (h * w),
                p / w % h,
                p % w
            ));
        }
    }
    for (i, (&t, &m)) in x.tokens.iter().zip(x.token_mask).enumerate() {
        if m && (t < 0 || t as u64 >= vocab as u64) {
            return bad(format!(
                "tokens[item {}, {}] = {t} is not a token id of the VLM's vocabulary (0..{vocab})",
                i / l.max(1),
                i % l.max(1)
            ));
        }
    }
    let kind = config.kind;
    let max_state = match config.prefix {
        PrefixStyle::SmolVla { max_state_dim, .. } => Some(max_state_dim),
        PrefixStyle::Pi0 => None,
    };
    match (kind, x.state) {
        (ExpertKind::Pi05, Some(_)) => {
            return bad("π0.5 takes no state: its state is binned into the prompt's tokens".into())
        }
        (ExpertKind::Pi05, None) => {}
        (_, None) => {
            let why =
                if kind == ExpertKind::SmolVla { "its last prefix token" } else { "the expert's suffix" };
            return bad(format!("{} needs the normalised state [B, state_dim] ({why})", kind.name()));
        }
        (_, Some(s)) => {
            if s.is_empty() || !s.len().is_multiple_of(b) {
                return bad(format!("state holds {} values, expected [B = {b}, state_dim ≥ 1]", s.len()));
            }
            let sd = s.len() / b;
            if let Some(m) = max_state.filter(|&m| sd > m) {
                return bad(format!("state has {sd} dims, wider than the model's max_state_dim {m}"));
            }
            if let Some(p) = s.iter().position(|v| !v.is_finite()) {
                return bad(format!("state[item {}, {}] is {}", p / sd, p % sd, s[p]));
            }
        }
    }
    if let PrefixStyle::Pi0 = config.prefix {
        for i in 0..b {
            let any = x.image_masks[i * c..(i + 1) * c].iter().any(|&m| m)
                || x.token_mask[i * l..(i + 1) * l].iter().any(|&m| m);
            if !any {
                return bad(format!(
                    "item {i} has no valid prefix token (every camera masked and no language token)"
                ));
            }
        }
    }
    if let PrefixStyle::SmolVla { special_tokens: Some(s), .. } = config.prefix {
        if s.fake_image.max(s.global_image) >= vocab {
            return Err(Error::InvalidArgument(format!(
                "the image special tokens' ids {} / {} are outside the {vocab}-token embedding table",
                s.fake_image, s.global_image
            )));
        }
    }
    Ok(())
}

// Policies move between threads (the bindings do it): keep the prefix model `Send`.
const _: () = {
    const fn assert_send<T: Send>() {}
    assert_send::<VlmModel>();
};
