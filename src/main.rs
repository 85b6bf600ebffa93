//! The `acg` command line: sample, info, bench, eval, demo. Errors exit non-zero with one line on stderr.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand};

use acg::bench::time_chunks;
use acg::checkpoint::Checkpoint;
use acg::cpu::{CpuOptions, CpuPrecision};
use acg::device::{AnyPolicy, DeviceChoice};
use acg::gpu::{GpuBackend, GpuOptions, Precision};
use acg::guidance::{parse_blocks, DEFAULT_BLOCKS, DEFAULT_ENSEMBLE, DEFAULT_SCALE, DEFAULT_SIGMA};
use acg::metrics::{atv, jerk_rms};
use acg::observation::{read_noise, write_f32};
use acg::sampler::check_request;
use acg::synthetic::{random_observation, random_weights};
use acg::{
    Error, Guidance, GuidanceKind, HeadConfig, ModelWeights, Noise, Observation, Result, SampleOptions,
};

/// The model `acg demo` runs when given none: shipped with the repository (GR00T-N1 format).
const DEFAULT_MODEL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/demo-model");

#[derive(Parser)]
#[command(name = "acg", version, about = "GR00T-N1 action head with Action Coherence Guidance")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(clap::Args)]
struct GuidanceArgs {
    /// vanilla | acg | incoherent | acg-sequential
    #[arg(long, default_value = "acg")]
    guidance: String,
    /// s in v = s·v − (s−1)·v_IC (s = 1 + λ; 1 is vanilla).
    #[arg(long, default_value_t = DEFAULT_SCALE)]
    scale: f32,
    /// 0-based blocks to perturb (self-attention blocks for acg/incoherent).
    #[arg(long, default_value = "7,9,11")]
    blocks: String,
    /// σ of wng's noise and of the smoothing filters.
    #[arg(long, default_value_t = DEFAULT_SIGMA)]
    sigma: f32,
    /// Noise draws averaged by `ensemble`.
    #[arg(long, default_value_t = DEFAULT_ENSEMBLE)]
    n: usize,
}

#[derive(Subcommand)]
enum Cmd {
    /// Sample one action chunk per observation.
    Sample {
        #[arg(long)]
        model: PathBuf,
        /// safetensors with vl_embeds [B,S,D], state [B,state_dim], embodiment_id [B].
        #[arg(long)]
        input: PathBuf,
        /// Where to write `actions` [B,T,A].
        #[arg(long)]
        out: PathBuf,
        /// safetensors with `noise` [B,T,A] (else seeded noise).
        #[arg(long, conflicts_with = "seed")]
        noise: Option<PathBuf>,
        #[arg(long)]
        seed: Option<u64>,
        /// Euler steps (default: the config's num_inference_timesteps).
        #[arg(long)]
        steps: Option<usize>,
        #[command(flatten)]
        g: GuidanceArgs,
        #[arg(long, default_value = "auto")]
        device: String,
        /// Weight storage: f32; f16 on the GPU (needs SHADER_F16); bf16 on the CPU. f32 accumulation.
        #[arg(long, default_value = "f32")]
        precision: String,
        /// Control period in seconds for the printed metrics (1 = per control step).
        #[arg(long, default_value_t = 1.0)]
        dt: f64,
    },
    /// Describe a checkpoint.
    Info {
        #[arg(long)]
        model: PathBuf,
    },
    /// Time whole chunks per guidance.
    Bench {
        #[arg(long, conflicts_with = "synthetic", required_unless_present = "synthetic")]
        model: Option<PathBuf>,
        /// n1-2b | tiny: random weights of that size, built in memory.
        #[arg(long)]
        synthetic: Option<String>,
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Weight storage: f32; f16 on the GPU (needs SHADER_F16); bf16 on the CPU. f32 accumulation.
        #[arg(long, default_value = "f32")]
        precision: String,
        #[arg(long, default_value_t = 16)]
        steps: usize,
        #[arg(long, default_value_t = 100)]
        vl_tokens: usize,
        #[arg(long, default_value_t = 1)]
        batch: usize,
        #[arg(long, default_value = "vanilla,acg,acg-sequential")]
        guidance: String,
        #[arg(long, default_value_t = 5)]
        reps: usize,
        #[arg(long, default_value_t = DEFAULT_SCALE)]
        scale: f32,
        #[arg(long, default_value = "7,9,11")]
        blocks: String,
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Closed-loop rollouts on a simulated task, one table row per guidance (chunks run open-loop).
    Eval {
        /// GR00T checkpoint folder (default: the built-in demo model, trained on `press`).
        #[arg(long)]
        model: Option<PathBuf>,
        /// press | press-fine | press-easy (see docs/eval.md)
        #[arg(long, default_value = "press")]
        task: String,
        /// Comma-separated: vanilla, acg, incoherent, cfg, wng, ensemble, smooth-action, smooth-feature, acg-sequential.
        #[arg(long, default_value = "vanilla,acg,incoherent")]
        guidance: String,
        /// Episodes per seed.
        #[arg(long, default_value_t = 50)]
        episodes: usize,
        /// Seeds (scene sets); success is mean ± std over them.
        #[arg(long, default_value_t = 3)]
        seeds: usize,
        /// Write a figure (.svg or .png) of one episode's trajectories per method and bar charts.
        #[arg(long)]
        plot: Option<PathBuf>,
        #[arg(long, default_value = "auto")]
        device: String,
        /// Weight storage: f32; f16 on the GPU (needs SHADER_F16); bf16 on the CPU. f32 accumulation.
        #[arg(long, default_value = "f32")]
        precision: String,
        /// Guidance scale (default: the model's config.json `acg.scale`, else 3).
        #[arg(long)]
        scale: Option<f32>,
        /// Perturbed blocks (default: the model's config.json `acg.blocks`, else 7,9,11).
        #[arg(long)]
        blocks: Option<String>,
        #[arg(long, default_value_t = DEFAULT_SIGMA)]
        sigma: f32,
        #[arg(long, default_value_t = DEFAULT_ENSEMBLE)]
        n: usize,
        /// Euler steps (default: the config's num_inference_timesteps).
        #[arg(long)]
        steps: Option<usize>,
        /// Index of the first seed (another value gives disjoint scene sets).
        #[arg(long, default_value_t = 0)]
        first_seed: usize,
    },
    /// Vanilla vs ACG vs incoherent in closed loop on the built-in demo model: table and figure.
    Demo {
        /// Another GR00T checkpoint folder instead of the built-in one.
        #[arg(long)]
        model: Option<PathBuf>,
        #[arg(long, default_value = "auto")]
        device: String,
        /// Weight storage: f32; f16 on the GPU (needs SHADER_F16); bf16 on the CPU. f32 accumulation.
        #[arg(long, default_value = "f32")]
        precision: String,
    },
}

/// Where to run: the `--device` and `--precision` flags.
struct Dev {
    device: String,
    precision: String,
}

/// Mesa's Vulkan drivers complain on stderr when XDG_RUNTIME_DIR is unset (harmless, but it would
/// break the one-line error contract): give them a private one, as a desktop session would.
fn ensure_runtime_dir() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_some() {
        return;
    }
    let user = std::env::var("USER").unwrap_or_else(|_| "user".into());
    let dir = std::env::temp_dir().join(format!("acg-runtime-{user}"));
    if std::fs::create_dir_all(&dir).is_ok() {
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o700));
        }
        // Single-threaded here: nothing else reads the environment yet.
        std::env::set_var("XDG_RUNTIME_DIR", &dir);
    }
}

fn main() -> ExitCode {
    ensure_runtime_dir();
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) if !e.use_stderr() => {
            // --help and --version.
            print!("{e}");
            return ExitCode::SUCCESS;
        }
        Err(e) => {
            let msg = e.to_string();
            let line = msg.lines().next().unwrap_or("invalid arguments").trim_start_matches("error: ");
            eprintln!("acg: {line} (see acg --help)");
            return ExitCode::from(2);
        }
    };
    match run(cli.cmd) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("acg: {}", e.to_string().replace('\n', " "));
            ExitCode::FAILURE
        }
    }
}

fn run(cmd: Cmd) -> Result<()> {
    match cmd {
        Cmd::Sample { model, input, out, noise, seed, steps, g, device, precision, dt } => {
            sample(&model, &input, &out, noise.as_deref(), seed, steps, &g, &Dev { device, precision }, dt)
        }
        Cmd::Info { model } => info(&model),
        Cmd::Bench {
            model,
            synthetic,
            device,
            precision,
            steps,
            vl_tokens,
            batch,
            guidance,
            reps,
            scale,
            blocks,
            json,
        } => {
            let blocks = parse_blocks(&blocks)?;
            bench(
                model.as_deref(),
                synthetic.as_deref(),
                &Dev { device, precision },
                steps,
                vl_tokens,
                batch,
                &guidance,
                reps,
                scale,
                blocks,
                json,
            )
        }
        Cmd::Eval {
            model,
            task,
            guidance,
            episodes,
            seeds,
            plot,
            device,
            precision,
            scale,
            blocks,
            sigma,
            n,
            steps,
            first_seed,
        } => {
            let dir = model.unwrap_or_else(|| PathBuf::from(DEFAULT_MODEL));
            let rec = acg::eval::recommended_acg(&dir);
            let scale = scale.or(rec.as_ref().map(|r| r.0)).unwrap_or(DEFAULT_SCALE);
            let blocks = match blocks {
                Some(b) => parse_blocks(&b)?,
                None => rec.map(|r| r.1).unwrap_or_else(|| DEFAULT_BLOCKS.to_vec()),
            };
            let mut gs = Vec::new();
            for name in guidance.split(',') {
                let kind: GuidanceKind = name.trim().parse()?;
                gs.push(Guidance { kind, scale, blocks: blocks.clone(), sigma, n });
            }
            let opts = acg::eval::EvalOptions {
                task: acg::sim::TaskSpec::by_name(&task)?,
                episodes,
                seeds,
                steps,
                first_seed,
            };
            eval(&dir, &Dev { device, precision }, &opts, &gs, plot.as_deref())
        }
        Cmd::Demo { model, device, precision } => demo(model.as_deref(), &Dev { device, precision }),
    }
}

fn guidance_from(g: &GuidanceArgs) -> Result<Guidance> {
    let kind: GuidanceKind = g.guidance.parse()?;
    let blocks = if kind.uses_blocks() { parse_blocks(&g.blocks)? } else { Vec::new() };
    Ok(Guidance { kind, scale: g.scale, blocks, sigma: g.sigma, n: g.n })
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

fn load_policy(model: &Path, dev: &Dev) -> Result<AnyPolicy> {
    let ck = Checkpoint::open(model)?;
    load_policy_from(&mut || ck.load(), dev)
}

/// `--precision` per backend: f32 on both; f16 is the GPU's 16-bit format and bf16 the CPU's.
/// With `--device auto` either 16-bit name asks for 16-bit weights on whichever backend runs
/// (f16 on a GPU, bf16 on the CPU); naming the other backend's format with an explicit device is
/// an error rather than a silent f32 run.
fn parse_dev(dev: &Dev) -> Result<(DeviceChoice, GpuOptions, CpuOptions)> {
    let choice: DeviceChoice = dev.device.parse()?;
    let (gpu, cpu) = match dev.precision.as_str() {
        "f32" | "fp32" | "float32" => (Precision::F32, CpuPrecision::F32),
        "bf16" | "bfloat16" if choice == DeviceChoice::Gpu => {
            return Err(Error::InvalidArgument(
                "--precision bf16 is the CPU backend's 16-bit format; on the GPU use --precision f16".into(),
            ))
        }
        "f16" | "fp16" | "float16" | "half" if choice == DeviceChoice::Cpu => {
            return Err(Error::InvalidArgument(
                "--precision f16 is the GPU backend's 16-bit format; on the CPU use --precision bf16".into(),
            ))
        }
        "bf16" | "bfloat16" | "f16" | "fp16" | "float16" | "half" => (Precision::F16, CpuPrecision::Bf16),
        other => {
            return Err(Error::InvalidArgument(format!(
                "unknown precision `{other}`: expected f32, f16 (GPU) or bf16 (CPU)"
            )))
        }
    };
    Ok((
        choice,
        GpuOptions { precision: gpu, ..Default::default() },
        CpuOptions { precision: cpu, kernel: None },
    ))
}

fn load_policy_from(source: &mut dyn FnMut() -> Result<ModelWeights>, dev: &Dev) -> Result<AnyPolicy> {
    let (choice, opts, cpu) = parse_dev(dev)?;
    let (policy, note) = AnyPolicy::new_with(source, choice, &opts, &cpu)?;
    if let Some(n) = note {
        eprintln!("acg: {n}");
    }
    Ok(policy)
}

#[allow(clippy::too_many_arguments)]
fn sample(
    model: &Path,
    input: &Path,
    out: &Path,
    noise: Option<&Path>,
    seed: Option<u64>,
    steps: Option<usize>,
    g: &GuidanceArgs,
    dev: &Dev,
    dt: f64,
) -> Result<()> {
    if !(dt.is_finite() && dt > 0.0) {
        return Err(Error::InvalidArgument(format!("--dt must be a positive number of seconds, found {dt}")));
    }
    for given in [Some(input), noise].into_iter().flatten() {
        if same_file(given, out) {
            return Err(Error::InvalidArgument(format!(
                "--out {} would overwrite the input {}",
                out.display(),
                given.display()
            )));
        }
    }
    let guidance = guidance_from(g)?;
    let obs = Observation::from_file(input)?;
    // Everything checkable against the config is checked before a device is touched.
    let ck = Checkpoint::open(model)?;
    let spec = ck.spec();
    let noise = match noise {
        Some(p) => {
            let (data, shape) = read_noise(p)?;
            let draws = if guidance.kind == GuidanceKind::Ensemble { guidance.n } else { 1 };
            let want = [draws * obs.batch, spec.info.horizon, spec.info.action_dim];
            if shape != want {
                return Err(Error::tensor(
                    p,
                    "noise",
                    format!(
                        "shape {shape:?} does not fit the observation batch and model: expected {want:?}"
                    ),
                ));
            }
            Noise::Given(data)
        }
        None => Noise::Seed(seed.unwrap_or(0)),
    };
    let opts = SampleOptions { steps, guidance, ..Default::default() };
    check_request(&spec, &obs, &noise, &opts)?;
    let mut policy = load_policy_from(&mut || ck.load(), dev)?;
    let t0 = Instant::now();
    let actions = policy.sample(&obs, &noise, &opts)?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    write_f32(out, "actions", &[actions.batch, actions.horizon, actions.dim], &actions.data)?;
    println!(
        "{} chunk(s) [{}, {}, {}] → {} ({}, {}, {} steps, {ms:.1} ms on {})",
        actions.batch,
        actions.batch,
        actions.horizon,
        actions.dim,
        out.display(),
        opts.guidance.kind,
        describe_guidance(&opts.guidance),
        opts.steps.unwrap_or(spec.info.default_steps),
        policy.device_name()
    );
    for b in 0..actions.batch {
        let c = actions.item(b);
        println!(
            "  item {b}: ATV {:.5}  JerkRMS {:.5}  (dt = {dt} s)",
            atv(c, actions.dim, dt)?,
            jerk_rms(c, actions.dim, dt)?
        );
    }
    Ok(())
}

fn describe_guidance(g: &Guidance) -> String {
    match g.kind {
        GuidanceKind::Vanilla => "no guidance".into(),
        GuidanceKind::Incoherent => format!("identity attention in blocks {:?}", g.blocks),
        _ => format!("s = {}, blocks {:?}", g.scale, g.blocks),
    }
}

fn info(model: &Path) -> Result<()> {
    let ck = Checkpoint::open(model)?;
    let spec = ck.spec();
    let c = ck.gr00t_config().ok_or_else(|| Error::Unsupported("internal: not a GR00T checkpoint".into()))?;
    println!("checkpoint: {}", ck.dir.display());
    for f in ck.files() {
        println!("  file: {}", f.display());
    }
    println!(
        "action head: {}, {} parameters ({})",
        spec.info.variant,
        ck.num_parameters(),
        ck.dtypes().into_iter().collect::<Vec<_>>().join(", ")
    );
    println!(
        "  embodiments E = {} (config max_num_embodiments = {})",
        ck.num_embodiments, c.max_num_embodiments
    );
    println!(
        "  action_dim A = {}, action_horizon T = {}, max_state_dim = {}",
        c.action_dim, c.action_horizon, c.max_state_dim
    );
    println!(
        "  DiT: {} blocks, {} heads × {} = D {}, hidden H = {}, cross-attention K/V width {}",
        c.dit.num_layers,
        c.dit.num_attention_heads,
        c.dit.attention_head_dim,
        c.d(),
        c.hidden_size,
        c.dit.cross_attention_dim
    );
    println!("  self-attention blocks (perturbable by ACG): {:?}", spec.info.self_attention_blocks);
    println!("  default steps N = {}, time buckets = {}", c.num_inference_timesteps, c.num_timestep_buckets);
    let scale = spec.info.recommended_scale.unwrap_or(DEFAULT_SCALE);
    let from = if spec.info.recommended_scale.is_some() {
        "the checkpoint's recommendation"
    } else {
        "the engine's defaults"
    };
    println!("  ACG defaults: scale {scale}, blocks {:?} ({from})", spec.info.default_acg_blocks);
    println!("devices: cpu ({} threads)", rayon::current_num_threads());
    match GpuBackend::new(&GpuOptions::default()) {
        Ok(gpu) => println!("         gpu: {}", gpu.adapter_summary()),
        Err(e) => println!("         gpu: unavailable ({e})"),
    }
    Ok(())
}

fn synthetic_weights(name: &str) -> Result<ModelWeights> {
    match name {
        "n1-2b" => Ok(random_weights(&HeadConfig::n1_2b(), 32, 7)),
        "tiny" => Ok(random_weights(&HeadConfig::tiny(), 4, 7)),
        other => Err(Error::InvalidArgument(format!(
            "unknown --synthetic model `{other}` (expected n1-2b or tiny)"
        ))),
    }
}

#[allow(clippy::too_many_arguments)]
fn bench(
    model: Option<&Path>,
    synthetic: Option<&str>,
    dev: &Dev,
    steps: usize,
    vl_tokens: usize,
    batch: usize,
    guidance: &str,
    reps: usize,
    scale: f32,
    blocks: Vec<usize>,
    json: bool,
) -> Result<()> {
    if steps == 0 || vl_tokens == 0 || batch == 0 || reps == 0 {
        return Err(Error::InvalidArgument(
            "--steps, --vl-tokens, --batch and --reps must be at least 1".into(),
        ));
    }
    let kinds: Vec<GuidanceKind> = guidance.split(',').map(|s| s.trim().parse()).collect::<Result<_>>()?;
    let ck = model.map(Checkpoint::open).transpose()?;
    let mut source = || -> Result<ModelWeights> {
        match (&ck, synthetic) {
            (Some(ck), _) => ck.load(),
            (None, Some(s)) => synthetic_weights(s),
            (None, None) => Err(Error::InvalidArgument("give --model DIR or --synthetic n1-2b|tiny".into())),
        }
    };
    let label = model
        .map(|m| m.display().to_string())
        .unwrap_or_else(|| format!("synthetic {}", synthetic.unwrap_or("")));
    let mut policy = load_policy_from(&mut source, dev)?;
    let cfg = policy
        .config()
        .cloned()
        .ok_or_else(|| Error::Unsupported("bench builds GR00T observations".into()))?;
    let obs = random_observation(&cfg, policy.num_embodiments(), batch, vl_tokens, 11);
    if !json {
        println!("model: {label}; device: {}; steps {steps}, batch {batch}, {vl_tokens} VL tokens; 1 warm-up + {reps} timed chunks", policy.device_name());
        if let Some(a) = policy.adapter_summary() {
            println!("adapter: {a}");
        }
        println!("{:<16} {:>12} {:>12} {:>10}", "guidance", "p50 ms", "p95 ms", "÷ vanilla");
    }
    let mut vanilla_p50 = None;
    for kind in kinds {
        let opts = SampleOptions {
            steps: Some(steps),
            guidance: Guidance { scale, blocks: blocks.clone(), ..Guidance::new(kind) },
            ..Default::default()
        };
        let t = time_chunks(&mut policy, &obs, &opts, 1, reps)?;
        if kind == GuidanceKind::Vanilla {
            vanilla_p50 = Some(t.p50_ms);
        }
        if json {
            println!(
                "{}",
                serde_json::json!({"guidance": kind.name(), "device": policy.device_name(),
                    "precision": policy.precision(), "steps": steps,
                    "batch": batch, "vl_tokens": vl_tokens, "p50_ms": t.p50_ms, "p95_ms": t.p95_ms})
            );
        } else {
            let ratio = vanilla_p50.map(|v| format!("{:.2}×", t.p50_ms / v)).unwrap_or_else(|| "-".into());
            println!("{:<16} {:>12.1} {:>12.1} {:>10}", kind.name(), t.p50_ms, t.p95_ms, ratio);
        }
    }
    Ok(())
}

fn eval(
    dir: &Path,
    device: &Dev,
    opts: &acg::eval::EvalOptions,
    gs: &[Guidance],
    plot: Option<&Path>,
) -> Result<()> {
    let spec = Checkpoint::open(dir)?.spec();
    for g in gs {
        g.validate(&spec.info)?;
    }
    let mut policy = load_policy(dir, device)?;
    eprintln!("acg eval: {} on {}", dir.display(), policy.device_name());
    let t0 = Instant::now();
    let results = acg::eval::evaluate(&mut policy, opts, gs, &mut |l| eprintln!("  {l}"))?;
    println!("model {} on {}", dir.display(), policy.device_name());
    print!("{}", acg::eval::format_table(&results, opts));
    if let Some(p) = plot {
        acg::eval::write_plot(p, &results, opts.task.press_radius, 0)?;
        println!("figure: {}", p.display());
    }
    eprintln!("acg eval: {:.1} s", t0.elapsed().as_secs_f64());
    Ok(())
}

/// The closed-loop demo: a few episodes of the press task, vanilla vs ACG vs incoherent.
fn demo(model: Option<&Path>, device: &Dev) -> Result<()> {
    let dir = model.map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from(DEFAULT_MODEL));
    let (scale, blocks) =
        acg::eval::recommended_acg(&dir).unwrap_or_else(|| (DEFAULT_SCALE, DEFAULT_BLOCKS.to_vec()));
    let mut policy = load_policy(&dir, device)?;
    let info = policy.info().clone();
    println!("acg demo: {} on {}", dir.display(), policy.device_name());
    println!(
        "  {}: {} blocks, D = {}, T = {}, A = {}, {} steps; ACG s = {scale}, blocks {blocks:?}",
        info.variant, info.num_blocks, info.block_width, info.horizon, info.action_dim, info.default_steps
    );
    let opts = acg::eval::EvalOptions {
        task: acg::sim::TaskSpec::press(),
        episodes: 10,
        seeds: 3,
        steps: None,
        first_seed: 0,
    };
    let gs = [Guidance::vanilla(), Guidance::acg(scale, blocks.clone()), Guidance::incoherent(blocks)];
    let results = acg::eval::evaluate(&mut policy, &opts, &gs, &mut |l| eprintln!("  {l}"))?;
    println!();
    print!("{}", acg::eval::format_table(&results, &opts));
    let plot = PathBuf::from("acg-demo.svg");
    acg::eval::write_plot(&plot, &results, opts.task.press_radius, 0)?;
    let shown = std::env::current_dir().map(|d| d.join(&plot)).unwrap_or(plot);
    println!("figure: {}", shown.display());
    println!("full evaluation: acg eval --episodes 50 --seeds 3 --plot eval.svg");
    Ok(())
}
