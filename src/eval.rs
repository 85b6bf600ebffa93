//! Closed-loop evaluation on the simulated tasks of [`crate::sim`]: each method (a guidance) rolls
//! out the same scenes with the same noise; every action chunk is executed open-loop, as in the ACG
//! paper. Reported per method: success rate (mean ± std over seeds), ATV of the executed commands,
//! JerkRMS of the end-effector during the approach phase, and latency per chunk.

mod plot;

use std::path::Path;
use std::time::Instant;

use crate::device::AnyPolicy;
use crate::error::{Error, Result};
use crate::guidance::{Guidance, GuidanceKind};
use crate::metrics::{atv, jerk_rms};
use crate::sampler::{Noise, SampleOptions};
use crate::sim::{encode_observation, Env, Outcome, TaskSpec};

pub use plot::write_plot;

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
    /// Set when the engine does not implement this guidance (nothing was run).
    pub unsupported: Option<String>,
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
pub fn scene_seed(s: usize, ep: usize) -> u64 {
    1_000_000 + 100_000 * s as u64 + ep as u64
}

/// The noise seed of chunk `c` of the episode of scene `scene`: the same for every method.
fn noise_seed(scene: u64, c: usize) -> u64 {
    scene.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (c as u64).wrapping_mul(0xD1B5_4A32_D192_ED03)
}

/// Rolls out one episode: observe, sample a chunk, execute all of it open-loop, repeat.
pub fn run_episode(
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

/// Evaluates every guidance on the same scenes and noise. `progress` gets one line per seed of
/// each method (for stderr). A guidance the engine does not implement is reported, not run.
pub fn evaluate(
    policy: &mut AnyPolicy,
    opts: &EvalOptions,
    guidances: &[Guidance],
    progress: &mut dyn FnMut(&str),
) -> Result<Vec<MethodResult>> {
    if opts.episodes == 0 || opts.seeds == 0 {
        return Err(Error::InvalidArgument("--episodes and --seeds must be at least 1".into()));
    }
    let mut out = Vec::new();
    for g in guidances {
        // `..Default::default()`: main's SampleOptions carries more (guidance-specific) fields.
        #[allow(clippy::needless_update)]
        let so = SampleOptions { steps: opts.steps, guidance: g.clone(), ..Default::default() };
        let mut res = MethodResult { guidance: g.clone(), episodes: Vec::new(), unsupported: None };
        'seeds: for s in 0..opts.seeds {
            let t0 = Instant::now();
            let mut eps = Vec::with_capacity(opts.episodes);
            for ep in 0..opts.episodes {
                match run_episode(policy, &opts.task, scene_seed(opts.first_seed + s, ep), &so) {
                    Ok(e) => eps.push(e),
                    Err(Error::Unsupported(m)) => {
                        progress(&format!("{}: not run: {m}", res.label()));
                        res.unsupported = Some(m);
                        res.episodes.clear();
                        break 'seeds;
                    }
                    Err(e) => return Err(e),
                }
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
        if let Some(m) = &r.unsupported {
            s += &format!("{:<28} not run: {m}\n", r.label());
            continue;
        }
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

/// The ACG scale and blocks a checkpoint recommends in its config.json (`"acg": {"scale", "blocks"}`).
pub fn recommended_acg(model_dir: &Path) -> Option<(f32, Vec<usize>)> {
    let text = std::fs::read_to_string(model_dir.join("config.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    let a = v.get("acg")?;
    let scale = a.get("scale")?.as_f64()? as f32;
    let blocks =
        a.get("blocks")?.as_array()?.iter().map(|b| b.as_u64().map(|x| x as usize)).collect::<Option<_>>()?;
    Some((scale, blocks))
}
