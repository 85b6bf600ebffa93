//! Where receding-horizon execution and Self-GAD change the press task's trajectories: per method,
//! the command step at chunk boundaries vs inside chunks, how close and how calm the end-effector is
//! once it has arrived, and why the time-outs time out. The same scenes and noise as `acg eval`.
//!
//! ```text
//! cargo run --release --example receding -- [MODEL] [EPISODES] [SEEDS]
//! ```

use acg::checkpoint::Checkpoint;
use acg::device::AnyPolicy;
use acg::eval::{evaluate, Episode, EvalOptions, Method};
use acg::sim::{Outcome, TaskSpec};
use acg::Guidance;

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

/// |Δ command| (units per control step) at the first command of each chunk after the first, and
/// inside chunks.
fn steps(e: &Episode, k: usize) -> (Vec<f64>, Vec<f64>) {
    let (mut at, mut inside) = (Vec::new(), Vec::new());
    for i in 1..e.commands.len() {
        let d = dist(e.commands[i], e.commands[i - 1]);
        if i % k == 0 {
            at.push(d)
        } else {
            inside.push(d)
        }
    }
    (at, inside)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let model = args.get(1).cloned().unwrap_or_else(|| "assets/demo-model".into());
    let episodes = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(50);
    let seeds = args.get(3).and_then(|a| a.parse().ok()).unwrap_or(3);
    let ck = Checkpoint::open(model.as_ref()).unwrap();
    let info = ck.spec().info;
    let mut policy =
        AnyPolicy::Cpu(acg::Policy::new(acg::cpu::CpuBackend::new(), ck.load().unwrap()).unwrap());
    let task = TaskSpec::press();
    let acg = Guidance::acg(info.recommended_scale.unwrap_or(3.0), info.default_acg_blocks.clone());
    let runs: Vec<(Option<usize>, Vec<Method>)> = vec![
        (None, vec![Guidance::vanilla().into(), acg.clone().into()]),
        (
            Some(8),
            vec![
                Guidance::vanilla().into(),
                acg.clone().into(),
                Method::selfgad(),
                Method::with_prior(acg, 0.7),
            ],
        ),
    ];
    println!(
        "{:<38} {:>7} {:>9} {:>9} {:>7} {:>5} {:>7} {:>7} {:>7} {:>8} {:>8} {:>8} {:>6}",
        "method (K)",
        "succ %",
        "|Δa| chk",
        "|Δa| in",
        "arrive",
        "tout",
        "off cm",
        "in r %",
        "slow %",
        "end cm",
        "end v",
        "past cm",
        "both"
    );
    // Scene seeds of the first method's time-outs, for the overlap column.
    let mut first_touts: Option<Vec<u64>> = None;
    for (k, methods) in runs {
        let opts =
            EvalOptions { task: task.clone(), episodes, seeds, steps: None, first_seed: 0, execute: k };
        let res = evaluate(&mut policy, &opts, &methods, &mut |l| eprintln!("  {l}")).unwrap();
        let k = k.unwrap_or(info.horizon);
        for r in &res {
            let all: Vec<&Episode> = r.episodes.iter().flatten().collect();
            let (mut at, mut inside) = (Vec::new(), Vec::new());
            let (mut arrive, mut off, mut inr, mut slow) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            let (mut end_off, mut end_v, mut past) = (Vec::new(), Vec::new(), Vec::new());
            let touts: Vec<u64> =
                all.iter().filter(|e| e.outcome == Outcome::Timeout).map(|e| e.scene_seed).collect();
            let both =
                first_touts.get_or_insert_with(|| touts.clone()).iter().filter(|s| touts.contains(s)).count();
            for e in &all {
                let (a, i) = steps(e, k);
                at.extend(a);
                inside.extend(i);
                // Time-outs after arriving (within 2 radii): the distance to the button, and how
                // often each of the press condition's two parts holds.
                let g = e.buttons[e.target];
                let Some(t0) = e.trajectory.iter().position(|p| dist(*p, g) < 2.0 * task.press_radius) else {
                    continue;
                };
                arrive.push(t0 as f64);
                if e.outcome != Outcome::Timeout {
                    continue;
                }
                let n = e.trajectory.len();
                end_off.push(100.0 * dist(e.trajectory[n - 1], g));
                end_v.push(dist(e.trajectory[n - 1], e.trajectory[n - 2]) / task.dt);
                // The final offset along the approach direction (start → button): > 0 is beyond
                // the button, as an overshoot would leave it.
                let (p0, p) = (e.trajectory[0], e.trajectory[n - 1]);
                let d = dist(g, p0).max(1e-9);
                past.push(100.0 * ((p[0] - g[0]) * (g[0] - p0[0]) + (p[1] - g[1]) * (g[1] - p0[1])) / d);
                for t in t0.max(1)..e.trajectory.len() {
                    let d = dist(e.trajectory[t], g);
                    let v = dist(e.trajectory[t], e.trajectory[t - 1]) / task.dt;
                    off.push(100.0 * d);
                    inr.push((d < task.press_radius) as u8 as f64 * 100.0);
                    slow.push((v < task.press_speed) as u8 as f64 * 100.0);
                }
            }
            let succ = 100.0 * all.iter().filter(|e| e.outcome == Outcome::Success).count() as f64
                / all.len() as f64;
            println!(
                "{:<38} {:>7.1} {:>9.4} {:>9.4} {:>7.1} {:>5} {:>7.2} {:>7.1} {:>7.1} {:>8.2} {:>8.3} {:>8.2} {:>6}",
                format!("{} (K = {k})", r.label()),
                succ,
                mean(&at),
                mean(&inside),
                mean(&arrive),
                touts.len(),
                mean(&off),
                mean(&inr),
                mean(&slow),
                mean(&end_off),
                mean(&end_v),
                mean(&past),
                both
            );
        }
    }
    println!(
        "|Δa| chk / in: mean command step (units per control step) at the first command of a chunk / inside chunks; \
         arrive: steps until within 2 press radii; time-outs after arriving: off = mean distance to the button (cm), \
         in r = share of steps within the press radius, slow = share of steps below the press speed; \
         end cm / end v = distance to the button (cm) and speed (units/s) at the time-out; \
         past cm = the final offset along the approach direction (> 0: beyond the button); \
         both = time-out scenes shared with the first method (vanilla, K = 16)."
    );
}
