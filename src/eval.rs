//! Closed-loop evaluation on the simulated tasks of [`crate::sim`]: each method (a guidance, with or
//! without Self-GAD's prior) rolls out the same scenes with the same noise. Each action chunk is
//! executed open-loop, whole (as in the ACG paper) or its first K actions before replanning
//! (receding horizon, the Self-GAD setting). Reported per method: success rate (mean ± std over
//! seeds), ATV of the executed commands, JerkRMS of the end-effector during the approach phase, and
//! latency per chunk. [`sweep`] runs one method over a range of one ACG parameter.

mod plot;
pub mod sweep;

use std::time::Instant;

use crate::device::AnyPolicy;
use crate::error::{Error, Result};
use crate::guidance::{Guidance, GuidanceKind};
use crate::metrics::{atv, jerk_rms};
use crate::models::{ModelConfig, ModelSpec};
use crate::observation::Observation;
use crate::sampler::{check_request, Actions, Noise, Prior, SampleOptions, DEFAULT_PRIOR_BETA};
use crate::sim::{Encoding, Env, Outcome, PrefixEncoding, TaskSpec};

pub use plot::{check_plot_path, write_plot, write_sweep_plot};
pub use sweep::{Sweep, SweepKey, SweepSpec};

/// Most episodes per seed: scene seeds of consecutive seeds are 100 000 apart, so more would
/// repeat the next seed's scenes.
pub const MAX_EPISODES: usize = 100_000;
/// Most seeds (scene sets) of one evaluation.
pub const MAX_SEEDS: usize = 1_000;
/// Highest first seed index (keeps every scene seed far inside u64).
pub const MAX_FIRST_SEED: usize = 1_000_000;
/// Most methods (guidances) of one evaluation.
pub const MAX_METHODS: usize = 64;
/// The method name that adds Self-GAD's prior: `selfgad` alone (vanilla guidance) or `KIND+selfgad`.
pub const SELFGAD: &str = "selfgad";

/// What an evaluation compares: a guidance, optionally with Self-GAD's prior (each chunk pulled
/// toward the not yet executed part of the previous one; never on an episode's first chunk). The
/// prior is an evaluation-level choice: the library's [`Guidance`] stays what it is, and the
/// sampler takes the prior through [`SampleOptions::prior`].
#[derive(Debug, Clone, PartialEq)]
pub struct Method {
    pub guidance: Guidance,
    /// Self-GAD's β, when the method has the prior (its offset h is the executed actions, K).
    pub prior_beta: Option<f32>,
}

impl From<Guidance> for Method {
    fn from(guidance: Guidance) -> Self {
        Method { guidance, prior_beta: None }
    }
}

impl Method {
    /// The guidance with Self-GAD's prior of strength `beta`.
    pub fn with_prior(guidance: Guidance, beta: f32) -> Self {
        Method { guidance, prior_beta: Some(beta) }
    }
    /// Self-GAD on its own: vanilla guidance with the default prior (β = 0.7).
    pub fn selfgad() -> Self {
        Method::with_prior(Guidance::vanilla(), DEFAULT_PRIOR_BETA)
    }
    /// The method's name with its parameters where they matter: `selfgad β=0.7`,
    /// `acg s=3 [9] + selfgad β=0.7`, or the guidance's [`label`].
    pub fn label(&self) -> String {
        match (self.prior_beta, self.guidance.kind) {
            (None, _) => label(&self.guidance),
            (Some(b), GuidanceKind::Vanilla) => format!("{SELFGAD} β={b}"),
            (Some(b), _) => format!("{} + {SELFGAD} β={b}", label(&self.guidance)),
        }
    }
}

/// Splits a method name of `--guidance` into its guidance kind and whether it adds Self-GAD's
/// prior: `selfgad` is vanilla with the prior, `KIND+selfgad` any kind with it (`acg+selfgad`).
pub fn parse_method(name: &str) -> Result<(GuidanceKind, bool)> {
    let name = name.trim();
    if name == SELFGAD {
        return Ok((GuidanceKind::Vanilla, true));
    }
    let (kind, prior) = match name.strip_suffix(SELFGAD).and_then(|k| k.strip_suffix('+')) {
        Some(k) => (k.trim(), true),
        None => (name, false),
    };
    match kind.parse::<GuidanceKind>() {
        Ok(k) => Ok((k, prior)),
        Err(_) => Err(Error::Guidance(format!(
            "unknown guidance `{kind}` (expected one of: {}; or {SELFGAD}, or KIND+{SELFGAD} such as acg+{SELFGAD})",
            GuidanceKind::ALL.map(|k| k.name()).join(", ")
        ))),
    }
}

/// What to run.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub task: TaskSpec,
    /// Episodes per seed.
    pub episodes: usize,
    /// Independent seeds (scene sets); success is reported as mean ± std over them.
    pub seeds: usize,
    /// Euler steps (`None`: the model's default).
    pub steps: Option<usize>,
    /// Index of the first seed (seeds `first_seed .. first_seed + seeds` run): another offset gives
    /// scene sets disjoint from the default ones, e.g. to confirm a setting tuned on seeds 0..3.
    pub first_seed: usize,
    /// K: actions executed of each chunk before the next is sampled (1..=T; `None`: all T, the
    /// chunk open-loop). Self-GAD's offset h is K.
    pub execute: Option<usize>,
}

/// One rolled-out episode.
#[derive(Debug, Clone)]
pub struct Episode {
    pub scene_seed: u64,
    pub outcome: Outcome,
    pub steps: usize,
    /// ATV of the executed commands (units/s).
    pub atv: f64,
    /// JerkRMS of the end-effector positions in the approach phase (units/s³), when that phase has
    /// at least 4 positions.
    pub jerk_rms: Option<f64>,
    pub buttons: Vec<[f64; 2]>,
    pub target: usize,
    pub trajectory: Vec<[f64; 2]>,
    /// The commands executed, one per control step (after the task's clamping).
    pub commands: Vec<[f64; 2]>,
    /// Wall time of each chunk's sampling (ms); one entry per chunk.
    pub chunk_ms: Vec<f64>,
}

/// All episodes of one method.
#[derive(Debug, Clone)]
pub struct MethodResult {
    pub method: Method,
    /// `episodes[seed][episode]`.
    pub episodes: Vec<Vec<Episode>>,
}

impl EvalOptions {
    /// Checks the counts against their limits and that the results of `methods` methods fit in
    /// memory (every episode's trajectory is kept for the table and the figure).
    pub fn validate(&self, methods: usize) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidArgument(m));
        if !(1..=MAX_EPISODES).contains(&self.episodes) {
            return bad(format!("--episodes must be in 1..={MAX_EPISODES}, found {}", self.episodes));
        }
        if !(1..=MAX_SEEDS).contains(&self.seeds) {
            return bad(format!("--seeds must be in 1..={MAX_SEEDS}, found {}", self.seeds));
        }
        if self.first_seed > MAX_FIRST_SEED {
            return bad(format!("--first-seed must be at most {MAX_FIRST_SEED}, found {}", self.first_seed));
        }
        if !(1..=MAX_METHODS).contains(&methods) {
            return bad(format!("an evaluation takes 1..={MAX_METHODS} methods, found {methods}"));
        }
        // Per episode: the trajectory and the commands (≤ max_steps + 1 points each), one latency
        // per chunk (at most one chunk per step), the buttons.
        let per_episode = 40 * (self.task.max_steps as u64 + 1) + 16 * self.task.buttons as u64 + 256;
        let bytes = (methods * self.seeds * self.episodes) as u64 * per_episode;
        if let Some(avail) = crate::io::available_memory() {
            if bytes > avail / 2 {
                return bad(format!(
                    "{methods} methods × {} seeds × {} episodes keep about {} of results, more than half the {} of memory available",
                    self.seeds,
                    self.episodes,
                    crate::io::human_bytes(bytes),
                    crate::io::human_bytes(avail)
                ));
            }
        }
        Ok(())
    }
}

/// How the task encodes observations for a model of `spec`: GR00T's VL tokens at its width, or the
/// toy VLM prefix of the prefix-KV experts (SmolVLA, π0, π0.5) at their layers, heads and RoPE.
pub fn task_encoding(spec: &ModelSpec) -> Encoding {
    match &spec.config {
        ModelConfig::Gr00t(c) => Encoding::VlTokens { width: c.dit.cross_attention_dim },
        ModelConfig::SmolVla(c) => Encoding::Prefix(PrefixEncoding::for_expert(&c.arch)),
        ModelConfig::Pi0(c) => Encoding::Prefix(PrefixEncoding::for_expert(&c.arch)),
    }
}

/// The observation the task encodes for a model of `spec` (the first scene of the first seed).
fn task_observation(spec: &ModelSpec, opts: &EvalOptions) -> Result<Observation<'static>> {
    if spec.info.action_dim < 2 {
        return Err(Error::InvalidArgument(format!(
            "the model's action_dim is {}, the {} task needs 2 (x, y)",
            spec.info.action_dim, opts.task.name
        )));
    }
    // The task's encoder builds no VL masks, and these heads need them: say that the task cannot
    // feed the head, rather than blame a mask the user never gave.
    if spec.config.gr00t().is_some_and(|c| c.uses_masks()) {
        return Err(Error::Unsupported(format!(
            "the {} task cannot feed this {} head: its built-in encoder (src/sim/encode.rs) builds no \
             vl_attention_mask / image_mask, which the head's alternating cross-attention needs \
             (`acg sample` takes an OBS file that has them)",
            opts.task.name, spec.info.variant
        )));
    }
    Ok(task_encoding(spec).encode(&Env::new(opts.task.clone(), scene_seed(opts.first_seed, 0))))
}

/// K, the actions executed per chunk, checked against the model's horizon T.
fn executed(spec: &ModelSpec, opts: &EvalOptions) -> Result<usize> {
    let t = spec.info.horizon;
    match opts.execute {
        None => Ok(t),
        Some(k) if (1..=t).contains(&k) => Ok(k),
        Some(k) => Err(Error::InvalidArgument(format!(
            "--execute must be in 1..={t} (the model's horizon T), found {k}"
        ))),
    }
}

/// Everything an evaluation can check before it runs: the options, K against the horizon, and
/// every method's request against the model with the task's observations (guidance, steps,
/// shapes, and for Self-GAD the prior's β and h = K). `evaluate` calls it; the CLI calls it before
/// it loads the weights or prints anything.
pub fn check(spec: &ModelSpec, opts: &EvalOptions, methods: &[Method]) -> Result<()> {
    opts.validate(methods.len())?;
    let k = executed(spec, opts)?;
    let obs = task_observation(spec, opts)?;
    let (t, a) = (spec.info.horizon, spec.info.action_dim);
    for m in methods {
        let prior = match m.prior_beta {
            None => None,
            Some(b) if !(b.is_finite() && b >= 0.0) => {
                return Err(Error::InvalidArgument(format!(
                    "--prior-beta must be a finite non-negative number, found {b}"
                )))
            }
            Some(_) if k == t => {
                return Err(Error::InvalidArgument(format!(
                    "`{}` needs --execute K < T = {t}: Self-GAD pulls each chunk toward the T − K actions \
                     of the previous one not yet executed, and K = T leaves none (the paper executes 8 of 16)",
                    m.label()
                )))
            }
            Some(beta) => Some(Prior { actions: vec![0.0; t * a], offset: k, beta }),
        };
        let so =
            SampleOptions { steps: opts.steps, guidance: m.guidance.clone(), prior, ..Default::default() };
        check_request(spec, &obs, &Noise::Seed(0), &so)?;
    }
    Ok(())
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// Population standard deviation (0 for one value).
fn std(v: &[f64]) -> f64 {
    let m = mean(v);
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

impl MethodResult {
    pub fn label(&self) -> String {
        self.method.label()
    }
    fn all(&self) -> impl Iterator<Item = &Episode> {
        self.episodes.iter().flatten()
    }
    /// Success rate of each seed, in [0, 1].
    pub fn success_per_seed(&self) -> Vec<f64> {
        self.episodes
            .iter()
            .map(|s| {
                s.iter().filter(|e| e.outcome == Outcome::Success).count() as f64 / s.len().max(1) as f64
            })
            .collect()
    }
    /// (mean, std) over seeds of the success rate, in percent.
    pub fn success(&self) -> (f64, f64) {
        let s: Vec<f64> = self.success_per_seed().iter().map(|x| 100.0 * x).collect();
        (mean(&s), std(&s))
    }
    pub fn atv(&self) -> f64 {
        mean(&self.all().map(|e| e.atv).collect::<Vec<_>>())
    }
    pub fn jerk_rms(&self) -> f64 {
        mean(&self.all().filter_map(|e| e.jerk_rms).collect::<Vec<_>>())
    }
    /// (mean, std) over seeds of each seed's mean JerkRMS (seeds without a value left out).
    pub fn jerk_rms_over_seeds(&self) -> (f64, f64) {
        let per: Vec<f64> = self
            .episodes
            .iter()
            .map(|s| mean(&s.iter().filter_map(|e| e.jerk_rms).collect::<Vec<_>>()))
            .filter(|x| x.is_finite())
            .collect();
        (mean(&per), std(&per))
    }
    /// Mean ms per chunk over all chunks.
    pub fn latency_ms(&self) -> f64 {
        mean(&self.all().flat_map(|e| e.chunk_ms.iter().copied()).collect::<Vec<_>>())
    }
    /// (wrong-button presses, time-outs) over all episodes.
    pub fn failures(&self) -> (usize, usize) {
        let wrong = self.all().filter(|e| matches!(e.outcome, Outcome::WrongButton(_))).count();
        let timeout = self.all().filter(|e| e.outcome == Outcome::Timeout).count();
        (wrong, timeout)
    }
}

/// A method's name with its parameters where they matter.
pub fn label(g: &Guidance) -> String {
    match g.kind {
        GuidanceKind::Vanilla => "vanilla".into(),
        GuidanceKind::Incoherent => format!("incoherent {:?}", g.blocks),
        GuidanceKind::Acg | GuidanceKind::AcgSequential | GuidanceKind::Wng => {
            format!("{} s={} {:?}", g.kind, g.scale, g.blocks)
        }
        GuidanceKind::Cfg => format!("cfg s={}", g.scale),
        GuidanceKind::Ensemble => format!("ensemble n={}", g.n),
        GuidanceKind::SmoothAction => format!("smooth-action σ={}", g.sigma),
        GuidanceKind::SmoothFeature => format!("smooth-feature σ={} {:?}", g.sigma, g.blocks),
    }
}

/// The scene seed of episode `ep` of seed `s`: disjoint from the demonstrations' seeds (< 1e6).
pub(crate) fn scene_seed(s: usize, ep: usize) -> u64 {
    1_000_000 + 100_000 * s as u64 + ep as u64
}

/// The noise seed of chunk `c` of the episode of scene `scene`: the same for every method.
fn noise_seed(scene: u64, c: usize) -> u64 {
    scene.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (c as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)
}

/// Draws one chunk for an observation, its initial noise and Self-GAD's prior.
pub(crate) type SampleChunk<'a> = dyn FnMut(&Observation, &Noise, Option<Prior>) -> Result<Actions> + 'a;

/// Rolls out one episode of `task` on scene `scene`: observe, sample a chunk, execute its first
/// `execute` actions (all of them when that is the horizon), repeat until the episode ends. With
/// `prior_beta`, every chunk after the first gets the previous chunk as Self-GAD's prior with
/// h = `execute` (the actions of it executed since). `sample` draws a chunk for an observation, its
/// noise and prior; `encoding` is how the model observes the task.
pub(crate) fn rollout(
    task: &TaskSpec,
    scene: u64,
    encoding: &Encoding,
    execute: usize,
    prior_beta: Option<f32>,
    sample: &mut SampleChunk,
) -> Result<Episode> {
    let mut env = Env::new(task.clone(), scene);
    let mut chunk_ms = Vec::new();
    let mut previous: Option<Vec<f32>> = None;
    while !env.done() {
        let obs = encoding.encode(&env);
        let prior = match (prior_beta, &previous) {
            (Some(beta), Some(p)) => Some(Prior { actions: p.clone(), offset: execute, beta }),
            _ => None,
        };
        let t0 = Instant::now();
        let actions = sample(&obs, &Noise::Seed(noise_seed(scene, chunk_ms.len())), prior)?;
        chunk_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        if actions.dim < 2 {
            return Err(Error::InvalidArgument(format!(
                "the model's action_dim is {}, the press task needs 2 (x, y)",
                actions.dim
            )));
        }
        for row in actions.item(0).chunks_exact(actions.dim).take(execute) {
            if env.step([row[0] as f64, row[1] as f64]).is_some() {
                break;
            }
        }
        previous = Some(actions.item(0).to_vec());
    }
    let cmds: Vec<f32> = env.commands.iter().flat_map(|c| [c[0] as f32, c[1] as f32]).collect();
    let dt = task.dt;
    let atv = if env.commands.len() >= 2 { atv(&cmds, 2, dt)? } else { 0.0 };
    let end = env.approach_end();
    let approach: Vec<f32> = env.trajectory[..=end].iter().flat_map(|p| [p[0] as f32, p[1] as f32]).collect();
    let jerk = if end + 1 >= 4 { Some(jerk_rms(&approach, 2, dt)?) } else { None };
    Ok(Episode {
        scene_seed: scene,
        outcome: env.outcome.expect("episode finished"),
        steps: env.t,
        atv,
        jerk_rms: jerk,
        buttons: env.buttons.clone(),
        target: env.target,
        trajectory: env.trajectory,
        commands: env.commands,
        chunk_ms,
    })
}

/// Rolls out one episode with `policy`, sampling with `opts` (its prior replaced by Self-GAD's,
/// see [`rollout`]).
pub(crate) fn run_episode(
    policy: &mut AnyPolicy,
    task: &TaskSpec,
    scene: u64,
    opts: &SampleOptions,
    execute: usize,
    prior_beta: Option<f32>,
) -> Result<Episode> {
    let encoding = task_encoding(policy.spec());
    let mut so = opts.clone();
    rollout(task, scene, &encoding, execute, prior_beta, &mut |obs, noise, prior| {
        so.prior = prior;
        policy.sample(obs, noise, &so)
    })
}

/// Evaluates every method on the same scenes and noise, after [`check`]ing everything.
/// `progress` gets one line per seed of each method (for stderr).
pub fn evaluate(
    policy: &mut AnyPolicy,
    opts: &EvalOptions,
    methods: &[Method],
    progress: &mut dyn FnMut(&str),
) -> Result<Vec<MethodResult>> {
    check(policy.spec(), opts, methods)?;
    let k = executed(policy.spec(), opts)?;
    let mut out = Vec::new();
    for m in methods {
        let so = SampleOptions { steps: opts.steps, guidance: m.guidance.clone(), ..Default::default() };
        let mut res = MethodResult { method: m.clone(), episodes: Vec::new() };
        for s in 0..opts.seeds {
            let t0 = Instant::now();
            let mut eps = Vec::with_capacity(opts.episodes);
            for ep in 0..opts.episodes {
                let scene = scene_seed(opts.first_seed + s, ep);
                eps.push(run_episode(policy, &opts.task, scene, &so, k, m.prior_beta)?);
            }
            let ok = eps.iter().filter(|e| e.outcome == Outcome::Success).count();
            progress(&format!(
                "{}: seed {}/{}: {ok}/{} succeeded ({:.1} s)",
                res.label(),
                s + 1,
                opts.seeds,
                opts.episodes,
                t0.elapsed().as_secs_f64()
            ));
            res.episodes.push(eps);
        }
        out.push(res);
    }
    Ok(out)
}

/// The first line of a table: the task, the episodes, and how chunks are executed.
pub(crate) fn table_header(opts: &EvalOptions, per: &str) -> String {
    let chunks = match opts.execute {
        None => "chunks executed open-loop".to_string(),
        Some(k) => format!("first {k} actions of each chunk executed, then replanned"),
    };
    format!(
        "task {} ({} buttons, press radius {}, speed < {} units/s for {} steps, {} Hz, {} s max): \
         {} episodes × {} seeds (from seed {}) per {per}, {chunks}\n",
        opts.task.name,
        opts.task.buttons,
        opts.task.press_radius,
        opts.task.press_speed,
        opts.task.hold_steps,
        (1.0 / opts.task.dt).round(),
        opts.task.max_steps as f64 * opts.task.dt,
        opts.episodes,
        opts.seeds,
        opts.first_seed
    )
}

/// One line on what ran, for a figure: task, episodes × seeds, how chunks were executed.
pub fn run_summary(opts: &EvalOptions) -> String {
    let chunks = match opts.execute {
        None => "chunks executed open-loop".to_string(),
        Some(k) => format!("first {k} actions of each chunk executed"),
    };
    format!(
        "task {}, {} episodes × {} seeds (from seed {}) per value, {chunks}",
        opts.task.name, opts.episodes, opts.seeds, opts.first_seed
    )
}

pub(crate) const METRICS_NOTE: &str =
    "ATV: mean |Δ command| per control step ÷ dt (units/s) over executed commands; \
     JerkRMS: end-effector, approach phase (until within 2 press radii of the target), units/s³.\n";

/// The results as a table like the paper's.
pub fn format_table(results: &[MethodResult], opts: &EvalOptions) -> String {
    let mut s = table_header(opts, "method");
    s += &format!(
        "{:<32} {:>16} {:>9} {:>12} {:>10} {:>11}\n",
        "method", "success %", "ATV", "JerkRMS", "ms/chunk", "wrong/tout"
    );
    for r in results {
        let (m, sd) = r.success();
        let (w, t) = r.failures();
        s += &format!(
            "{:<32} {:>16} {:>9.3} {:>12.1} {:>10.1} {:>11}\n",
            r.label(),
            format!("{m:.1} ± {sd:.1}"),
            r.atv(),
            r.jerk_rms(),
            r.latency_ms(),
            format!("{w}/{t}")
        );
    }
    s += METRICS_NOTE;
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The receding-horizon loop executes exactly the first K actions of every chunk (fewer only in
    /// the chunk where the episode ends), and hands each chunk after the first the previous chunk
    /// as the prior with h = K and the method's β; without β, or on the first chunk, no prior.
    #[test]
    fn receding_horizon_executes_k_actions_and_passes_h_equal_k() {
        let task = TaskSpec::press();
        let (t, a) = (16, 3);
        for (k, beta) in [(8, Some(0.7f32)), (7, Some(0.25)), (16, None), (1, None), (5, None)] {
            let mut chunks: Vec<Vec<f32>> = Vec::new();
            let mut priors: Vec<Option<Prior>> = Vec::new();
            let mut seeds: Vec<u64> = Vec::new();
            // Chunk c's row j commands (0.0001·(100·c + j), −0.8): inside the workspace for up to
            // 120 chunks and far below every button (they lie at y ≥ −0.3), so the episode runs to
            // its time-out.
            let ep =
                rollout(&task, 5, &Encoding::VlTokens { width: 8 }, k, beta, &mut |obs, noise, prior| {
                    assert_eq!(obs.batch, 1);
                    if let Noise::Seed(s) = noise {
                        seeds.push(*s);
                    }
                    let c = chunks.len();
                    let mut data = vec![0f32; t * a];
                    for j in 0..t {
                        data[j * a] = 0.0001 * (100 * c + j) as f32;
                        data[j * a + 1] = -0.8;
                        data[j * a + 2] = 99.0;
                    }
                    chunks.push(data.clone());
                    priors.push(prior);
                    Ok(Actions { batch: 1, horizon: t, dim: a, data })
                })
                .unwrap();
            assert_eq!(ep.outcome, Outcome::Timeout, "K = {k}");
            let steps = task.max_steps;
            assert_eq!(ep.commands.len(), steps);
            assert_eq!(chunks.len(), steps.div_ceil(k), "K = {k}: one chunk per K steps");
            assert_eq!(ep.chunk_ms.len(), chunks.len());
            for (i, cmd) in ep.commands.iter().enumerate() {
                let (c, j) = (i / k, i % k);
                let want = chunks[c][j * a] as f64;
                assert!((cmd[0] - want).abs() < 1e-9 && (cmd[1] + 0.8).abs() < 1e-6, "K = {k}, step {i}");
            }
            assert!(priors[0].is_none(), "no prior on an episode's first chunk");
            for c in 1..chunks.len() {
                match (beta, &priors[c]) {
                    (Some(b), Some(p)) => {
                        assert_eq!((p.offset, p.beta), (k, b), "K = {k}, chunk {c}");
                        assert_eq!(p.actions, chunks[c - 1], "chunk {c}'s prior is chunk {}", c - 1);
                    }
                    (None, None) => {}
                    (b, p) => panic!("K = {k}, chunk {c}: β {b:?} but prior {p:?}"),
                }
            }
            // Each chunk's noise is the scene's and the chunk index's: the same for every method.
            let want: Vec<u64> = (0..chunks.len()).map(|c| noise_seed(5, c)).collect();
            assert_eq!(seeds, want);
        }
    }

    #[test]
    fn method_names_parse() {
        assert_eq!(parse_method("selfgad").unwrap(), (GuidanceKind::Vanilla, true));
        assert_eq!(parse_method(" acg+selfgad ").unwrap(), (GuidanceKind::Acg, true));
        assert_eq!(parse_method("acg").unwrap(), (GuidanceKind::Acg, false));
        assert_eq!(parse_method("cfg+selfgad").unwrap(), (GuidanceKind::Cfg, true));
        for bad in ["selfgad+acg", "+selfgad", "acgselfgad", "selfgad+selfgad", ""] {
            let e = parse_method(bad).unwrap_err().to_string();
            assert!(e.contains("unknown guidance") && e.contains("KIND+selfgad"), "{bad}: {e}");
        }
        assert_eq!(Method::selfgad().label(), "selfgad β=0.7");
        assert_eq!(
            Method::with_prior(Guidance::acg(3.0, vec![9]), 0.5).label(),
            "acg s=3 [9] + selfgad β=0.5"
        );
        assert_eq!(Method::from(Guidance::vanilla()).label(), "vanilla");
    }
}
