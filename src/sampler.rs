//! The sampling loop's public face: a [`Policy`] checks a request, turns the guidance into a
//! [`Schedule`] of guidance streams and runs the Euler integration, driving a model family through
//! [`ActionModel`] on its backend.
//!
//! One chunk: check the request ([`check_request`], also what the CLI calls before it touches a
//! device) → draw or take the initial noise → the model's per-chunk work → N × [velocity of every
//! stream (one batched evaluation) → optional smoothing → `x += dt·Σ_s w_s·v_s`] → read back,
//! check finiteness → average ensemble draws. The model family decides the direction of time (the
//! sign of dt); nothing here depends on its internals.

use std::collections::HashMap;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::backend::{Backend, Tensor};
use crate::checkpoint::load_checkpoint;
use crate::cpu::CpuBackend;
use crate::error::{Error, Result};
use crate::filter::gaussian_filter_matrix;
use crate::guidance::{Guidance, GuidanceKind};
use crate::models::{build, ActionModel, EvalPlan, ModelInfo, ModelSpec, ModelWeights, Stream};
use crate::observation::Observation;

pub use crate::limits::MAX_STEPS;
/// Most rows one chunk runs at once: observation items × ensemble draws.
pub const MAX_BATCH: usize = 4096;

/// Where the initial noise of a chunk comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum Noise {
    /// `[B, T, A]` row-major (`[n·B, T, A]`, draw-major, for an ensemble of n).
    Given(Vec<f32>),
    /// Standard normal noise from a seeded ChaCha8 generator: same seed, same actions.
    Seed(u64),
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct SampleOptions {
    /// Euler steps (1..=[`MAX_STEPS`]); `None` takes the model's default.
    pub steps: Option<usize>,
    pub guidance: Guidance,
    /// WNG only: the noise added to the chosen blocks' inputs, `[N, blocks, B, L, D]` (L, D: the
    /// model's block tokens and width), already scaled by σ. `None` draws σ·N(0, 1) from the chunk's
    /// seed (or seed 0 with given noise).
    pub wng_noise: Option<Vec<f32>>,
    /// Self-GAD: pull the chunk toward the not yet executed part of the previous one. Combines
    /// with every guidance.
    pub prior: Option<Prior>,
}

/// Self-GAD's prior: the previous chunk and how far execution has moved since.
///
/// Every Euler step becomes `x ← x + dt·v − β·g(x)` with `g_j = 2·0.5^j·(x_j − prior_{j+h})/(T − h)`
/// for rows j < T − h and 0 for later rows: the gradient of
/// `L = 1/(T−h)·Σ_{j<T−h} 0.5^j·‖x_j − prior_{j+h}‖²` at the current sample, per batch item (the
/// authors' GR00T code takes the same closed form through autograd; here the shift h is explicit
/// and the normalisation per sample).
#[derive(Debug, Clone, PartialEq)]
pub struct Prior {
    /// `[B, T, A]`, the previous chunk of each observation item, in the policy's action space.
    pub actions: Vec<f32>,
    /// h: actions of the previous chunk executed since it was sampled (0 ≤ h < T).
    pub offset: usize,
    /// β, the pull's strength (finite, ≥ 0).
    pub beta: f32,
}

/// Self-GAD's default strength β (the authors' code).
pub const DEFAULT_PRIOR_BETA: f32 = 0.7;

impl Prior {
    /// A prior with the defaults: h = T/2 (receding horizon executing half a chunk), β = 0.7.
    pub fn new(actions: Vec<f32>, horizon: usize) -> Self {
        Prior { actions, offset: horizon / 2, beta: DEFAULT_PRIOR_BETA }
    }

    fn check(&self, batch: usize, t: usize, a: usize) -> Result<()> {
        if self.actions.len() != batch * t * a {
            return Err(Error::Observation(format!(
                "prior holds {} values, expected [B, T, A] = [{batch}, {t}, {a}]",
                self.actions.len()
            )));
        }
        if let Some(i) = self.actions.iter().position(|x| !x.is_finite()) {
            return Err(Error::Observation(format!(
                "prior has a non-finite value {} at flat index {i}",
                self.actions[i]
            )));
        }
        if self.offset >= t {
            return Err(Error::InvalidArgument(format!(
                "prior offset h = {} must be below the horizon T = {t} (0 ≤ h < T)",
                self.offset
            )));
        }
        if !(self.beta.is_finite() && self.beta >= 0.0) {
            return Err(Error::InvalidArgument(format!(
                "prior beta must be a finite non-negative number, found {}",
                self.beta
            )));
        }
        Ok(())
    }

    /// The shifted prior `P[j] = prior[j + h]` (0 beyond T − h) per batch row (row b reads item
    /// b % items), negated, and the T × T diagonal of the pull's coefficients `−β·c_j/dt`, so that
    /// the Euler update's `dt·(coef ⊙ (x − P))` is the step's `−β·g(x)`.
    fn tables(&self, items: usize, batch: usize, t: usize, a: usize, dt: f32) -> (Vec<f32>, Vec<f32>) {
        let h = self.offset;
        let mut neg = vec![0f32; batch * t * a];
        for b in 0..batch {
            let src = &self.actions[(b % items) * t * a..][..t * a];
            let dst = &mut neg[b * t * a..][..t * a];
            for j in 0..t - h {
                for k in 0..a {
                    dst[j * a + k] = -src[(j + h) * a + k];
                }
            }
        }
        let mut diag = vec![0f32; t * t];
        for j in 0..t - h {
            let c = 2.0 * 0.5f64.powi(j as i32) / (t - h) as f64;
            diag[j * t + j] = (-(self.beta as f64) * c / dt as f64) as f32;
        }
        (neg, diag)
    }
}

/// An action chunk per observation: `[B, T, A]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Actions {
    pub batch: usize,
    pub horizon: usize,
    pub dim: usize,
    pub data: Vec<f32>,
}

impl Actions {
    /// The `[T, A]` chunk of batch item `b`.
    pub fn item(&self, b: usize) -> &[f32] {
        let n = self.horizon * self.dim;
        &self.data[b * n..(b + 1) * n]
    }
}

/// `n` standard normal values from `seed` (Box–Muller on ChaCha8, stable across platforms).
pub fn gaussian_noise(seed: u64, n: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(n + 1);
    while out.len() < n {
        // 1 - u keeps the log's argument in (0, 1].
        let u1: f64 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random::<f64>();
        let r = (-2.0 * u1.ln()).sqrt();
        let th = std::f64::consts::TAU * u2;
        out.push((r * th.cos()) as f32);
        out.push((r * th.sin()) as f32);
    }
    out.truncate(n);
    out
}

/// A request that passed every check, with the values the checks settled.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    pub steps: usize,
    /// Ensemble draws (1 for every other guidance).
    pub draws: usize,
    /// Rows of the chunk: draws × observation items.
    pub batch: usize,
}

/// Checks everything about a request that needs no device: the observation on its own and against
/// the model, the guidance, the step count, the batch size and the noise. The CLI calls it before
/// loading weights; [`Policy::sample`] calls it again (cheap) so the library is as safe as the CLI.
pub fn check_request(
    spec: &ModelSpec,
    obs: &Observation,
    noise: &Noise,
    opts: &SampleOptions,
) -> Result<Request> {
    obs.validate()?;
    spec.check_observation(obs)?;
    if opts.guidance.kind == GuidanceKind::Cfg {
        opts.guidance.validate(&spec.info)?;
        spec.check_uncond(obs)?;
    }
    check_chunk(&spec.info, obs.batch, noise, opts)
}

/// The checks of [`check_request`] that need no observation, only its batch size B: the guidance
/// against the model, the step count, the rows (B × ensemble draws), the noise's shape and
/// values, the prior's and WNG noise's shapes. Callers that build the observation later (the
/// whole-policy door, [`crate::vla`], whose prefix is computed) run it before any device work.
pub fn check_chunk(
    info: &ModelInfo,
    obs_batch: usize,
    noise: &Noise,
    opts: &SampleOptions,
) -> Result<Request> {
    let g = &opts.guidance;
    g.validate(info)?;
    let steps = opts.steps.unwrap_or(info.default_steps);
    if steps == 0 {
        return Err(Error::InvalidArgument("steps must be at least 1, found 0".into()));
    }
    if steps > MAX_STEPS {
        return Err(Error::InvalidArgument(format!("steps must be at most {MAX_STEPS}, found {steps}")));
    }
    let draws = if g.kind == GuidanceKind::Ensemble { g.n } else { 1 };
    let batch = draws * obs_batch;
    if batch > MAX_BATCH {
        let what = if draws > 1 {
            format!("{obs_batch} observations × {draws} draws")
        } else {
            format!("{obs_batch} observations")
        };
        return Err(Error::InvalidArgument(format!(
            "a chunk of {what} = {batch} rows exceeds the limit of {MAX_BATCH}"
        )));
    }
    let (t, a) = (info.horizon, info.action_dim);
    if let Noise::Given(v) = noise {
        if v.len() != batch * t * a {
            let shape = if draws > 1 {
                format!("[n·B, T, A] = [{batch}, {t}, {a}] ({draws} draws)")
            } else {
                format!("[B, T, A] = [{batch}, {t}, {a}]")
            };
            return Err(Error::Observation(format!("noise holds {} values, expected {shape}", v.len())));
        }
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(Error::Observation(format!(
                "noise has a non-finite value {} at flat index {i}",
                v[i]
            )));
        }
    }
    if let Some(p) = &opts.prior {
        p.check(obs_batch, t, a)?;
    }
    if let (GuidanceKind::Wng, Some(v)) = (g.kind, &opts.wng_noise) {
        let len = wng_len(info, steps, g.blocks.len(), batch);
        if v.len() != len {
            return Err(Error::InvalidArgument(format!(
                "wng_noise holds {} values, expected [N, blocks, B, L, D] = [{steps}, {}, {batch}, {}, {}]",
                v.len(),
                g.blocks.len(),
                info.block_tokens,
                info.block_width
            )));
        }
    }
    Ok(Request { steps, draws, batch })
}

fn wng_len(info: &ModelInfo, steps: usize, blocks: usize, batch: usize) -> usize {
    steps * blocks * batch * info.block_tokens * info.block_width
}

/// How a chunk's velocity evaluations are scheduled and combined.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    /// Streams evaluated together each step, `Coherent` ones first.
    pub streams: Vec<Stream>,
    /// Evaluate the streams as separate full passes, recomputing everything (the reference schedule).
    pub sequential: bool,
    /// Euler weights of the streams' velocities.
    pub weights: Vec<f32>,
    /// Gaussian filter σ of the velocity along time, every step (`smooth-action`).
    pub smooth_action: Option<f32>,
    /// Gaussian filter σ along the tokens of the guidance's blocks' inputs (`smooth-feature`).
    pub smooth_feature: Option<f32>,
    /// The blocks the guidance acts on (empty when it acts on none).
    pub blocks: Vec<usize>,
}

impl Schedule {
    /// The streams and weights a guidance asks for.
    pub fn for_guidance(g: &Guidance) -> Schedule {
        let s = g.scale;
        let blocks = if g.kind.uses_blocks() { g.blocks.clone() } else { Vec::new() };
        let one = |streams: Vec<Stream>| Schedule {
            weights: vec![1.0; streams.len()],
            streams,
            sequential: false,
            smooth_action: None,
            smooth_feature: None,
            blocks: blocks.clone(),
        };
        let pair =
            |second: Stream| Schedule { weights: vec![s, 1.0 - s], ..one(vec![Stream::Coherent, second]) };
        match g.kind {
            // s = 1 is vanilla exactly: skip the second pass rather than multiply it by zero.
            GuidanceKind::Acg | GuidanceKind::AcgSequential | GuidanceKind::Wng | GuidanceKind::Cfg
                if s == 1.0 =>
            {
                one(vec![Stream::Coherent])
            }
            GuidanceKind::Vanilla | GuidanceKind::Ensemble => one(vec![Stream::Coherent]),
            GuidanceKind::Incoherent => one(vec![Stream::Incoherent]),
            GuidanceKind::Acg => pair(Stream::Incoherent),
            GuidanceKind::AcgSequential => Schedule { sequential: true, ..pair(Stream::Incoherent) },
            GuidanceKind::Cfg => pair(Stream::Uncond),
            GuidanceKind::Wng => pair(Stream::Noised),
            GuidanceKind::SmoothAction => {
                Schedule { smooth_action: Some(g.sigma), ..one(vec![Stream::Coherent]) }
            }
            GuidanceKind::SmoothFeature => {
                Schedule { smooth_feature: Some(g.sigma), ..one(vec![Stream::Coherent]) }
            }
        }
    }
}

impl Schedule {
    /// What the model needs to know of this schedule.
    pub fn plan<'a>(&'a self, wng_noise: Option<&'a [f32]>) -> EvalPlan<'a> {
        EvalPlan {
            blocks: &self.blocks,
            wng_noise,
            smooth_feature: self.smooth_feature,
            uncond: self.streams.contains(&Stream::Uncond),
        }
    }
}

/// One chunk's inputs, settled.
struct Run<'a> {
    obs: &'a Observation<'a>,
    req: &'a Request,
    schedule: &'a Schedule,
    x0: &'a [f32],
    wng: Option<&'a [f32]>,
    prior: Option<&'a Prior>,
}

/// The sampler's own backend buffers for one (batch rows, slots) shape. A slot is `batch·T` rows
/// of the velocity buffers: one per stream, plus one for Self-GAD's pull when there is a prior.
#[derive(Debug, Clone, Copy)]
struct Buffers {
    /// `[batch·T, A]`: the actions being integrated.
    x: Tensor,
    /// `[slots·batch·T, A]`: each stream's velocity, and its filtered copy.
    vel: Tensor,
    vel_smooth: Tensor,
    /// `[slots·batch·T, A]`: `x − P` in the prior's slot.
    diff: Tensor,
    /// `[batch·T, A]`: the negated shifted prior `−P`.
    neg_prior: Tensor,
}

/// A loaded model on a backend, ready to sample chunks. A policy is `Send` (when its backend is):
/// it may move to another thread, and is used by one thread at a time (`sample` takes `&mut self`).
pub struct Policy<B: Backend = CpuBackend> {
    backend: B,
    model: Box<dyn ActionModel<B> + Send>,
    buffers: HashMap<(usize, usize), Buffers>,
    /// Gaussian filter matrices along T, by σ bits.
    filters: HashMap<u32, Tensor>,
    /// The T × T diagonal of Self-GAD's coefficients (rewritten per chunk).
    prior_diag: Option<Tensor>,
    /// The checkpoint's VLM prefix on the same backend (SmolVLA, π0, π0.5), once attached.
    vlm: Option<crate::vlm::VlmModel>,
}

impl Policy<CpuBackend> {
    /// Loads a checkpoint folder onto the CPU.
    pub fn load(dir: &Path) -> Result<Self> {
        Policy::new(CpuBackend::new(), load_checkpoint(dir)?)
    }
}

impl<B: Backend + 'static> Policy<B> {
    /// Builds the weights' model on `backend`, moving the weights into it.
    pub fn new(mut backend: B, weights: ModelWeights) -> Result<Self> {
        let model = build(&mut backend, weights)?;
        Ok(Policy {
            backend,
            model,
            buffers: HashMap::new(),
            filters: HashMap::new(),
            prior_diag: None,
            vlm: None,
        })
    }
}

impl<B: Backend> Policy<B> {
    pub fn spec(&self) -> &ModelSpec {
        self.model.spec()
    }
    pub fn info(&self) -> &ModelInfo {
        &self.model.spec().info
    }
    /// The GR00T head config, for GR00T policies.
    pub fn config(&self) -> Option<&crate::models::HeadConfig> {
        self.model.spec().config.gr00t()
    }
    pub fn num_embodiments(&self) -> usize {
        self.info().num_embodiments
    }
    /// Uploads a checkpoint's VLM prefix networks onto this policy's backend (see [`crate::vlm`]);
    /// its family must be the expert's.
    pub fn attach_vlm(&mut self, weights: crate::vlm::VlmWeights) -> Result<()> {
        let want = self.model.spec().config.expert_arch().map(|a| a.kind);
        if want != Some(weights.config.kind) {
            return Err(Error::InvalidArgument(format!(
                "a {} VLM prefix cannot feed a {} model",
                weights.config.kind.name(),
                self.model.spec().info.variant
            )));
        }
        self.vlm = Some(crate::vlm::VlmModel::new(&mut self.backend, weights)?);
        Ok(())
    }

    /// The attached VLM prefix, if any.
    pub fn vlm(&self) -> Option<&crate::vlm::VlmModel> {
        self.vlm.as_ref()
    }

    /// Runs the attached VLM prefix on this policy's backend: the observation [`Policy::sample`]
    /// takes (prefix K/V cache and mask, π0's state).
    pub fn prefix_observation(&mut self, inputs: &crate::vlm::PrefixInputs) -> Result<Observation<'static>> {
        let vlm = self.vlm.as_mut().ok_or_else(|| {
            Error::InvalidArgument("this policy has no VLM prefix attached (Policy::attach_vlm)".into())
        })?;
        vlm.observation(&mut self.backend, inputs)
    }

    pub fn backend(&self) -> &B {
        &self.backend
    }

    /// Checks an observation against the model; every failure names the tensor and value.
    pub fn validate(&self, obs: &Observation) -> Result<()> {
        obs.validate()?;
        self.spec().check_observation(obs)
    }

    /// Samples one action chunk per observation.
    pub fn sample(&mut self, obs: &Observation, noise: &Noise, opts: &SampleOptions) -> Result<Actions> {
        let req = check_request(self.spec(), obs, noise, opts)?;
        let schedule = Schedule::for_guidance(&opts.guidance);
        self.check_memory(obs, &req, &schedule, opts)?;
        let x0 = match noise {
            Noise::Seed(s) => gaussian_noise(*s, req.batch * self.info().horizon * self.info().action_dim),
            Noise::Given(v) => v.clone(),
        };
        let wng = self.wng_noise(noise, &req, opts);
        let run = Run {
            obs,
            req: &req,
            schedule: &schedule,
            x0: &x0,
            wng: wng.as_deref(),
            prior: opts.prior.as_ref(),
        };
        let data = self.integrate(&run, None)?;
        if let Some(bad) = data.iter().position(|v| !v.is_finite()) {
            return Err(self.non_finite_error(&run, opts, bad));
        }
        Ok(self.average_draws(obs, &req, data))
    }

    /// Refuses a chunk whose working memory cannot fit, before allocating any of it.
    fn check_memory(
        &self,
        obs: &Observation,
        req: &Request,
        schedule: &Schedule,
        opts: &SampleOptions,
    ) -> Result<()> {
        let info = self.info();
        let rows = (req.batch * info.horizon * info.action_dim) as u64;
        let plan = schedule.plan(None);
        let mut bytes = self.model.workspace_bytes(obs, req.batch, req.steps, &plan);
        let slots = schedule.streams.len() + opts.prior.is_some() as usize;
        if !self.buffers.contains_key(&(req.batch, slots)) {
            bytes += 4 * rows * (2 + 3 * slots as u64);
        }
        if opts.guidance.kind == GuidanceKind::Wng {
            // Host copy and backend buffer.
            bytes += 8 * wng_len(info, req.steps, opts.guidance.blocks.len(), req.batch) as u64;
        }
        // The initial noise, the result and the mean on the host.
        bytes += 12 * rows;
        if let Some(avail) = crate::io::available_memory() {
            if bytes > avail {
                return Err(Error::InvalidArgument(format!(
                    "this chunk needs about {:.1} GiB of working memory ({} rows, {} steps), more than the {:.1} GiB available",
                    bytes as f64 / (1u64 << 30) as f64,
                    req.batch,
                    req.steps,
                    avail as f64 / (1u64 << 30) as f64
                )));
            }
        }
        Ok(())
    }

    /// WNG's block noise: given, or seeded from a stream of its own.
    fn wng_noise(&self, noise: &Noise, req: &Request, opts: &SampleOptions) -> Option<Vec<f32>> {
        let g = &opts.guidance;
        if g.kind != GuidanceKind::Wng || g.scale == 1.0 {
            return None;
        }
        if let Some(v) = &opts.wng_noise {
            return Some(v.clone());
        }
        let seed = match noise {
            Noise::Seed(s) => s ^ 0x574E_4700_0000_0000,
            Noise::Given(_) => 0x574E_4700_0000_0000,
        };
        let len = wng_len(self.info(), req.steps, g.blocks.len(), req.batch);
        Some(gaussian_noise(seed, len).into_iter().map(|x| x * g.sigma).collect())
    }

    fn buffers(&mut self, batch: usize, slots: usize) -> Result<Buffers> {
        if let Some(b) = self.buffers.get(&(batch, slots)) {
            return Ok(*b);
        }
        let (t, a) = (self.info().horizon, self.info().action_dim);
        let rows = batch * t;
        let b = Buffers {
            x: self.backend.tensor(rows, a)?,
            vel: self.backend.tensor(slots * rows, a)?,
            vel_smooth: self.backend.tensor(slots * rows, a)?,
            diff: self.backend.tensor(slots * rows, a)?,
            neg_prior: self.backend.tensor(rows, a)?,
        };
        self.buffers.insert((batch, slots), b);
        Ok(b)
    }

    fn time_filter(&mut self, sigma: Option<f32>) -> Result<Option<Tensor>> {
        let Some(sigma) = sigma else { return Ok(None) };
        if let Some(t) = self.filters.get(&sigma.to_bits()) {
            return Ok(Some(*t));
        }
        let n = self.info().horizon;
        let t = self.backend.tensor(n, n)?;
        self.backend.write(t, &gaussian_filter_matrix(n, sigma))?;
        self.filters.insert(sigma.to_bits(), t);
        Ok(Some(t))
    }

    /// Runs the Euler loop from `run.x0` and returns the final `[batch·T, A]` actions. With `trace`,
    /// also reads the actions back after every step and stops at the first step that leaves a
    /// non-finite value, reporting its index there.
    fn integrate(&mut self, run: &Run, mut trace: Option<&mut Option<usize>>) -> Result<Vec<f32>> {
        let (req, schedule) = (run.req, run.schedule);
        let (t, a, steps, batch) = (self.info().horizon, self.info().action_dim, req.steps, req.batch);
        let dt = self.info().dt(steps);
        let n_streams = schedule.streams.len();
        let slots = n_streams + run.prior.is_some() as usize;
        let bufs = self.buffers(batch, slots)?;
        let smooth_t = self.time_filter(schedule.smooth_action)?;
        let plan = schedule.plan(run.wng);
        let mut weights = schedule.weights.clone();
        let prior_diag = match run.prior {
            Some(p) => {
                let (neg, diag) = p.tables(run.obs.batch, batch, t, a, dt);
                self.backend.write(bufs.neg_prior, &neg)?;
                let d = match self.prior_diag {
                    Some(d) => d,
                    None => *self.prior_diag.insert(self.backend.tensor(t, t)?),
                };
                self.backend.write(d, &diag)?;
                // The pull's slot enters the update with weight 1: its coefficients carry −β/dt.
                weights.push(1.0);
                Some(d)
            }
            None => None,
        };
        self.backend.write(bufs.x, run.x0)?;
        self.model.begin_chunk(&mut self.backend, run.obs, batch, steps, &plan, schedule.sequential)?;
        let be = &mut self.backend;
        let stream_starts: Vec<usize> = (0..n_streams * batch).map(|j| j * t).collect();
        let prior_off = n_streams * batch * t;
        let prior_starts: Vec<usize> = (0..batch).map(|b| prior_off + b * t).collect();
        for step in 0..steps {
            if schedule.sequential {
                for (i, s) in schedule.streams.iter().enumerate() {
                    self.model.refresh_conditioning(be)?;
                    self.model.velocity(be, step, bufs.x, std::slice::from_ref(s), &plan, bufs.vel, i)?;
                }
            } else {
                self.model.velocity(be, step, bufs.x, &schedule.streams, &plan, bufs.vel, 0)?;
            }
            let vel = match smooth_t {
                Some(m) => {
                    be.mix_rows(bufs.vel, m, &stream_starts, bufs.vel_smooth);
                    bufs.vel_smooth
                }
                None => bufs.vel,
            };
            if let Some(diag) = prior_diag {
                // Self-GAD's pull, from the sample before this step's update: coef ⊙ (x − P).
                be.copy_rows(bufs.x, 0, bufs.diff, prior_off, batch * t);
                be.add_rows(bufs.neg_prior, 0, bufs.diff, prior_off, batch * t);
                be.mix_rows(bufs.diff, diag, &prior_starts, vel);
            }
            be.guided_euler(bufs.x, vel, &weights, dt);
            if let Some(found) = trace.as_deref_mut() {
                let x = be.read(bufs.x, batch * t)?;
                if x.iter().any(|v| !v.is_finite()) {
                    *found = Some(step);
                    return Ok(x);
                }
            }
        }
        self.backend.read(bufs.x, batch * t)
    }

    /// The error for a chunk whose actions came out non-finite: re-runs it (deterministic) reading
    /// the actions after every step, to name the step where they first stopped being finite.
    fn non_finite_error(&mut self, run: &Run, opts: &SampleOptions, first_bad: usize) -> Error {
        let mut step = None;
        let traced = self.integrate(run, Some(&mut step));
        let (obs, req) = (run.obs, run.req);
        let g = &opts.guidance;
        let with_prior = if opts.prior.is_some() { " with a Self-GAD prior" } else { "" };
        let guidance = match g.kind {
            GuidanceKind::Vanilla | GuidanceKind::Ensemble | GuidanceKind::Incoherent => {
                format!("`{}`", g.kind)
            }
            GuidanceKind::SmoothAction | GuidanceKind::SmoothFeature => {
                format!("`{}` (σ = {})", g.kind, g.sigma)
            }
            _ => format!("`{}` (s = {})", g.kind, g.scale),
        };
        let at = match (traced, step) {
            (Ok(_), Some(i)) => format!("at step {} of {}", i + 1, req.steps),
            _ => format!("by the end of the {} steps", req.steps),
        };
        let per = self.info().horizon * self.info().action_dim;
        Error::InvalidArgument(format!(
            "the actions became non-finite (NaN or ±inf, first in item {}) {at} under guidance {guidance}{with_prior}: \
             no actions were returned; lower the scale or σ, or check the inputs",
            (first_bad / per) % obs.batch
        ))
    }

    /// The ensemble's mean over its draws (draw-major rows); other guidance has one draw.
    fn average_draws(&self, obs: &Observation, req: &Request, data: Vec<f32>) -> Actions {
        let (t, a) = (self.info().horizon, self.info().action_dim);
        let per = obs.batch * t * a;
        let data = if req.draws > 1 {
            let mut mean = vec![0f32; per];
            for d in 0..req.draws {
                mean.iter_mut().zip(&data[d * per..(d + 1) * per]).for_each(|(m, x)| *m += x);
            }
            mean.iter_mut().for_each(|m| *m /= req.draws as f32);
            mean
        } else {
            data
        };
        Actions { batch: obs.batch, horizon: t, dim: a, data }
    }
}
