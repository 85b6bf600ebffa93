//! Closed-loop evaluation on the simulated tasks of [`crate::sim`]: each method (a guidance) rolls
//! out the same scenes with the same noise; every action chunk is executed open-loop, as in the ACG
//! paper. Reported per method: success rate (mean ± std over seeds), ATV of the executed commands,
//! JerkRMS of the end-effector during the approach phase, and latency per chunk.

mod plot;

use std::time::Instant;

use crate::device::AnyPolicy;
use crate::error::{Error, Result};
use crate::guidance::{Guidance, GuidanceKind};
use crate::metrics::{atv, jerk_rms};
use crate::models::ModelSpec;
use crate::observation::Observation;
use crate::sampler::{check_request, Noise, SampleOptions};
use crate::sim::{encode_observation, Env, Outcome, TaskSpec};

pub use plot::{check_plot_path, write_plot};

/// Most episodes per seed: scene seeds of consecutive seeds are 100 000 apart, so more would
/// repeat the next seed's scenes.
pub const MAX_EPISODES: usize = 100_000;
/// Most seeds (scene sets) of one evaluation.
pub const MAX_SEEDS: usize = 1_000;
/// Highest first seed index (keeps every scene seed far inside u64).
pub const MAX_FIRST_SEED: usize = 1_000_000;
/// Most methods (guidances) of one evaluation.
pub const MAX_METHODS: usize = 64;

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
    /// Wall time of each chunk's sampling (ms).
    pub chunk_ms: Vec<f64>,
}

/// All episodes of one method.
#[derive(Debug, Clone)]
pub struct MethodResult {
    pub guidance: Guidance,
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
        // Per episode: the trajectory (≤ max_steps + 1 points), one latency per chunk, the buttons.
        let per_episode = 24 * (self.task.max_steps as u64 + 1) + 16 * self.task.buttons as u64 + 256;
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

/// The observation the task encodes for a model of `spec` (the first scene of the first seed).
fn task_observation(spec: &ModelSpec, opts: &EvalOptions) -> Result<Observation<'static>> {
    let width = spec.config.gr00t().map(|c| c.dit.cross_attention_dim).ok_or_else(|| {
        Error::Unsupported(format!(
            "the {} task encodes GR00T observations; this model is {}",
            opts.task.name, spec.info.variant
        ))
    })?;
    if spec.info.action_dim < 2 {
        return Err(Error::InvalidArgument(format!(
            "the model's action_dim is {}, the {} task needs 2 (x, y)",
            spec.info.action_dim, opts.task.name
        )));
    }
    Ok(encode_observation(&Env::new(opts.task.clone(), scene_seed(opts.first_seed, 0)), width))
}

/// Everything an evaluation can check before it runs: the options, and every method's request
/// against the model with the task's observations (guidance, steps, shapes). `evaluate` calls it;
/// the CLI calls it before it loads the weights or prints anything.
pub fn check(spec: &ModelSpec, opts: &EvalOptions, guidances: &[Guidance]) -> Result<()> {
    opts.validate(guidances.len())?;
    let obs = task_observation(spec, opts)?;
    for g in guidances {
        let so = SampleOptions { steps: opts.steps, guidance: g.clone(), ..Default::default() };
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
        label(&self.guidance)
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

/// Rolls out one episode: observe, sample a chunk, execute all of it open-loop, repeat.
pub(crate) fn run_episode(
    policy: &mut AnyPolicy,
    task: &TaskSpec,
    scene: u64,
    opts: &SampleOptions,
) -> Result<Episode> {
    let width = policy.config().map(|c| c.dit.cross_attention_dim).ok_or_else(|| {
        Error::Unsupported(format!(
            "the press task encodes GR00T observations; this model is {}",
            policy.info().variant
        ))
    })?;
    let mut env = Env::new(task.clone(), scene);
    let mut chunk_ms = Vec::new();
    while !env.done() {
        let obs = encode_observation(&env, width);
        let t0 = Instant::now();
        let actions = policy.sample(&obs, &Noise::Seed(noise_seed(scene, chunk_ms.len())), opts)?;
        chunk_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        if actions.dim < 2 {
            return Err(Error::InvalidArgument(format!(
                "the model's action_dim is {}, the press task needs 2 (x, y)",
                actions.dim
            )));
        }
        for row in actions.item(0).chunks_exact(actions.dim) {
            if env.step([row[0] as f64, row[1] as f64]).is_some() {
                break;
            }
        }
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
        trajectory: env.trajectory.clone(),
        chunk_ms,
    })
}

/// Evaluates every guidance on the same scenes and noise, after [`check`]ing everything.
/// `progress` gets one line per seed of each method (for stderr).
pub fn evaluate(
    policy: &mut AnyPolicy,
    opts: &EvalOptions,
    guidances: &[Guidance],
    progress: &mut dyn FnMut(&str),
) -> Result<Vec<MethodResult>> {
    check(policy.spec(), opts, guidances)?;
    let mut out = Vec::new();
    for g in guidances {
        let so = SampleOptions { steps: opts.steps, guidance: g.clone(), ..Default::default() };
        let mut res = MethodResult { guidance: g.clone(), episodes: Vec::new() };
        for s in 0..opts.seeds {
            let t0 = Instant::now();
            let mut eps = Vec::with_capacity(opts.episodes);
            for ep in 0..opts.episodes {
                eps.push(run_episode(policy, &opts.task, scene_seed(opts.first_seed + s, ep), &so)?);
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

/// The results as a table like the paper's.
pub fn format_table(results: &[MethodResult], opts: &EvalOptions) -> String {
    let mut s = format!(
        "task {} ({} buttons, press radius {}, speed < {} units/s for {} steps, {} Hz, {} s max): \
         {} episodes × {} seeds (from seed {}) per method, chunks executed open-loop\n",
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
    );
    s += &format!(
        "{:<28} {:>16} {:>9} {:>12} {:>10} {:>11}\n",
        "method", "success %", "ATV", "JerkRMS", "ms/chunk", "wrong/tout"
    );
    for r in results {
        let (m, sd) = r.success();
        let (w, t) = r.failures();
        s += &format!(
            "{:<28} {:>16} {:>9.3} {:>12.1} {:>10.1} {:>11}\n",
            r.label(),
            format!("{m:.1} ± {sd:.1}"),
            r.atv(),
            r.jerk_rms(),
            r.latency_ms(),
            format!("{w}/{t}")
        );
    }
    s += "ATV: mean |Δ command| per control step ÷ dt (units/s) over executed commands; JerkRMS: \
          end-effector, approach phase (until within 2 press radii of the target), units/s³.\n";
    s
}
