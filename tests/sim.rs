//! The simulated press task, its scripted expert, the observation encoding and closed-loop eval.

use std::path::Path;

use acg::checkpoint::Checkpoint;
use acg::device::AnyPolicy;
use acg::eval::{evaluate, format_table, write_plot, EvalOptions, Method, Sweep, SweepSpec};
use acg::sim::{encode_observation, expert_plan, Env, ExpertNoise, Outcome, TaskSpec, STATE_DIM};
use acg::Guidance;

fn run_expert(seed: u64, noise: &ExpertNoise) -> Env {
    let spec = TaskSpec::press();
    let mut env = Env::new(spec.clone(), seed);
    let plan = expert_plan(&env, noise, seed, spec.max_steps + 16);
    while !env.done() {
        env.step(plan[env.t]);
    }
    env
}

#[test]
fn task_is_deterministic_per_seed() {
    let a = Env::new(TaskSpec::press(), 42);
    let b = Env::new(TaskSpec::press(), 42);
    assert_eq!((a.buttons.clone(), a.target, a.pos), (b.buttons.clone(), b.target, b.pos));
    let c = Env::new(TaskSpec::press(), 43);
    assert_ne!(a.buttons, c.buttons);
    // Buttons keep their separation and lie in the workspace.
    for s in 0..200 {
        let e = Env::new(TaskSpec::press(), s);
        assert_eq!(e.buttons.len(), 4);
        assert!(e.target < 4);
        for (i, p) in e.buttons.iter().enumerate() {
            assert!(p[0].abs() <= 0.8 && (-0.3..=0.8).contains(&p[1]));
            for q in &e.buttons[i + 1..] {
                assert!(((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() >= 0.4);
            }
        }
    }
    // The same commands give the same trajectory, the noisy expert the same plan.
    let x = run_expert(7, &ExpertNoise::teleop());
    let y = run_expert(7, &ExpertNoise::teleop());
    assert_eq!(x.trajectory, y.trajectory);
    assert_eq!(x.outcome, y.outcome);
}

#[test]
fn scripted_expert_succeeds() {
    for s in 0..100 {
        assert_eq!(run_expert(s, &ExpertNoise::none()).outcome, Some(Outcome::Success), "clean, seed {s}");
    }
    let ok =
        (0..100).filter(|&s| run_expert(s, &ExpertNoise::teleop()).outcome == Some(Outcome::Success)).count();
    assert!(ok >= 95, "noisy expert succeeded in {ok}/100");
    // The noise is there: the noisy plan is much jerkier than the clean one.
    let jerk = |e: &Env| {
        let c: Vec<f32> = e.commands.iter().flat_map(|c| [c[0] as f32, c[1] as f32]).collect();
        acg::metrics::jerk_rms(&c, 2, 0.05).unwrap()
    };
    let (clean, noisy) = (run_expert(3, &ExpertNoise::none()), run_expert(3, &ExpertNoise::teleop()));
    assert!(jerk(&noisy) > 5.0 * jerk(&clean), "{} vs {}", jerk(&noisy), jerk(&clean));
}

#[test]
fn press_needs_position_speed_and_hold() {
    let spec = TaskSpec::press();
    let mut env = Env::new(spec.clone(), 5);
    let g = env.buttons[env.target];
    // At rest on the target: success exactly after hold_steps steps.
    env.pos = g;
    for k in 1..spec.hold_steps {
        assert_eq!(env.step(g), None, "step {k}");
    }
    assert_eq!(env.step(g), Some(Outcome::Success));
    assert_eq!(env.step([0.0, 0.0]), Some(Outcome::Success), "a finished episode stays finished");

    // Just outside the radius: never pressed, times out.
    let mut env = Env::new(spec.clone(), 5);
    let off = [g[0] + 1.5 * spec.press_radius, g[1]];
    env.pos = off;
    let mut out = None;
    while out.is_none() {
        out = env.step(off);
    }
    assert_eq!(out, Some(Outcome::Timeout));
    assert_eq!(env.t, spec.max_steps);

    // On the target but too fast (sweeping across it): no press.
    let mut env = Env::new(spec.clone(), 5);
    env.pos = g;
    env.vel = [3.0, 0.0];
    assert!(!env.pressing(env.target));

    // Resting on another button: a wrong press.
    let mut env = Env::new(spec.clone(), 5);
    let other = (env.target + 1) % spec.buttons;
    let b = env.buttons[other];
    env.pos = b;
    let mut out = None;
    while out.is_none() {
        out = env.step(b);
    }
    assert_eq!(out, Some(Outcome::WrongButton(other)));

    // Non-finite commands are ignored (the last command holds).
    let mut env = Env::new(spec, 5);
    let p = env.pos;
    env.step([f64::NAN, 0.0]);
    assert!(env.pos.iter().all(|x| x.is_finite()));
    assert!((env.pos[0] - p[0]).abs() < 1e-9);
}

#[test]
fn observation_encoding_shape() {
    let env = Env::new(TaskSpec::press(), 11);
    let o = encode_observation(&env, 64);
    assert_eq!((o.batch, o.vl_tokens, o.vl_width, o.state_dim), (1, 4, 64, STATE_DIM));
    assert_eq!(o.vl_embeds.len(), 4 * 64);
    assert_eq!(o.state[..2], [env.pos[0] as f32, env.pos[1] as f32]);
    let (u, s) = o.vl_uncond.clone().expect("unconditional tokens for CFG");
    assert_eq!((s, u.len()), (4, 4 * 64));
    // Only the instructed button's token differs without the instruction.
    for b in 0..4 {
        let same = o.vl_embeds[b * 64..][..64] == u[b * 64..][..64];
        assert_eq!(same, b != env.target, "token {b}");
    }
    assert_eq!(encode_observation(&env, 64), o, "deterministic");
    assert_eq!(encode_observation(&env, 32).vl_width, 32);
}

#[test]
fn eval_smoke_vanilla() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo-model");
    let weights = Checkpoint::open(&dir).unwrap().load().unwrap();
    let mut policy = AnyPolicy::Cpu(acg::Policy::new(acg::cpu::CpuBackend::new(), weights).unwrap());
    let opts = EvalOptions {
        task: TaskSpec::press(),
        episodes: 2,
        seeds: 1,
        steps: None,
        first_seed: 0,
        execute: None,
    };
    let mut lines = Vec::new();
    let vanilla = [Method::from(Guidance::vanilla())];
    let res = evaluate(&mut policy, &opts, &vanilla, &mut |l| lines.push(l.to_string())).unwrap();
    assert_eq!(res.len(), 1);
    assert_eq!(res[0].episodes[0].len(), 2);
    assert!(res[0].atv().is_finite() && res[0].jerk_rms().is_finite() && res[0].latency_ms() > 0.0);
    let (m, sd) = res[0].success();
    assert!((0.0..=100.0).contains(&m) && sd == 0.0);
    assert_eq!(lines.len(), 1, "{lines:?}");
    // Same scenes and noise: the same rollouts.
    let again = evaluate(&mut policy, &opts, &vanilla, &mut |_| {}).unwrap();
    assert_eq!(again[0].episodes[0][1].trajectory, res[0].episodes[0][1].trajectory);
    let table = format_table(&res, &opts);
    assert!(table.contains("vanilla") && table.contains("success %"), "{table}");
    let tmp = tempfile::tempdir().unwrap();
    let svg = tmp.path().join("eval.svg");
    write_plot(&svg, &res, opts.task.press_radius, 0).unwrap();
    assert!(std::fs::read_to_string(&svg).unwrap().starts_with("<svg"));
    let png = tmp.path().join("eval.png");
    write_plot(&png, &res, opts.task.press_radius, 0).unwrap();
    assert_eq!(&std::fs::read(&png).unwrap()[1..4], b"PNG");
    assert!(write_plot(&tmp.path().join("eval.jpg"), &res, 0.04, 0).is_err());
}

fn demo_policy() -> AnyPolicy {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo-model");
    let weights = Checkpoint::open(&dir).unwrap().load().unwrap();
    AnyPolicy::Cpu(acg::Policy::new(acg::cpu::CpuBackend::new(), weights).unwrap())
}

/// Receding horizon in the library: K actions per chunk, so ⌈steps / K⌉ chunks per episode; Self-GAD
/// has no prior on the first chunk (its first K commands are vanilla's exactly: same scene, same
/// noise) and pulls every later chunk (the episode then differs).
#[test]
fn evaluate_receding_horizon_with_selfgad() {
    let mut policy = demo_policy();
    let opts = EvalOptions {
        task: TaskSpec::press(),
        episodes: 2,
        seeds: 1,
        steps: None,
        first_seed: 0,
        execute: Some(8),
    };
    let methods = [Method::from(Guidance::vanilla()), Method::selfgad()];
    let res = evaluate(&mut policy, &opts, &methods, &mut |_| {}).unwrap();
    for r in &res {
        for e in &r.episodes[0] {
            assert_eq!(e.chunk_ms.len(), e.steps.div_ceil(8), "{}: {} steps", r.label(), e.steps);
            assert_eq!(e.commands.len(), e.steps);
        }
    }
    for ep in 0..2 {
        let (v, g) = (&res[0].episodes[0][ep], &res[1].episodes[0][ep]);
        assert_eq!(v.commands[..8], g.commands[..8], "episode {ep}: the first chunk has no prior");
        assert_ne!(v.commands, g.commands, "episode {ep}: the prior changed nothing");
    }
    let table = format_table(&res, &opts);
    assert!(
        table.contains("first 8 actions of each chunk executed") && table.contains("selfgad β=0.7"),
        "{table}"
    );
    // K = T is the open-loop default, exactly.
    let open = EvalOptions { execute: None, ..opts.clone() };
    let full = EvalOptions { execute: Some(16), ..opts };
    let a = evaluate(&mut policy, &open, &methods[..1], &mut |_| {}).unwrap();
    let b = evaluate(&mut policy, &full, &methods[..1], &mut |_| {}).unwrap();
    assert_eq!(a[0].episodes[0][1].commands, b[0].episodes[0][1].commands);
}

/// The sweeps build the blocks the paper varies, on the demo model (recommended ACG: s = 3, [9]).
#[test]
fn sweeps_build_the_methods_they_name() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo-model");
    let info = Checkpoint::open(&dir).unwrap().spec().info;
    let base = Method::from(Guidance::acg(3.0, vec![9]));
    let blocks = |spec: &str, base: &Method| -> Vec<Vec<usize>> {
        let sw = Sweep::new(&spec.parse::<SweepSpec>().unwrap(), base, &info).unwrap();
        assert_eq!(sw.reference.guidance.kind, acg::GuidanceKind::Vanilla);
        assert_eq!(sw.reference.prior_beta, base.prior_beta);
        assert_eq!(sw.methods().len(), sw.points.len() + 1);
        sw.points.iter().map(|p| p.method.guidance.blocks.clone()).collect()
    };
    assert_eq!(
        blocks("layers=1,2,3,4", &base),
        vec![vec![9], vec![9, 11], vec![9, 11, 13], vec![9, 11, 13, 15]]
    );
    assert_eq!(blocks("position=1,5,15", &base), vec![vec![1], vec![5], vec![15]]);
    let three = Method::from(Guidance::acg(3.0, vec![7, 9, 11]));
    assert_eq!(blocks("position=1,11", &three), vec![vec![1, 3, 5], vec![11, 13, 15]]);
    assert_eq!(
        blocks("layers=1,6", &Method::from(Guidance::acg(3.0, vec![5]))),
        vec![vec![5], vec![5, 7, 9, 11, 13, 15]]
    );
    let sw = Sweep::new(
        &"scale=1,1.5,6".parse().unwrap(),
        &Method::with_prior(Guidance::acg(3.0, vec![9]), 0.7),
        &info,
    )
    .unwrap();
    let scales: Vec<f32> = sw.points.iter().map(|p| p.method.guidance.scale).collect();
    assert_eq!(scales, [1.0, 1.5, 6.0]);
    assert!(sw.points.iter().all(|p| p.method.guidance.blocks == [9] && p.method.prior_beta == Some(0.7)));
    assert_eq!(sw.reference.label(), "selfgad β=0.7");
}
