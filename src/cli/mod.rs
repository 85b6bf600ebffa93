//! The `acg` command line: sample, act, info, bench, eval, demo.
//!
//! Every command checks everything it can before it computes or prints anything: the arguments
//! against their limits, the checkpoint, the inputs, the request against the model, and that each
//! output can be written and names no file the command reads. An error then exits non-zero with
//! one line on stderr; outputs are written atomically (see [`acg::io`]).
//!
//! This file holds the clap definitions and the dispatch; each command lives in its own file, and
//! the argument groups shared by several commands (device, guidance, prior) in [`args`].

mod act;
mod args;
mod bench;
mod demo;
mod eval;
mod info;
mod sample;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};

use acg::checkpoint::Checkpoint;
use acg::device::AnyPolicy;
use acg::error::escape;
use acg::eval::EvalOptions;
use acg::sampler::{MAX_BATCH, MAX_STEPS};
use acg::sim::TaskSpec;
use acg::{GuidanceKind, ModelWeights, Result};

use args::{Dev, DeviceArgs, GuidanceArgs, PriorArgs};
use bench::BenchSize;
use eval::EvalExtra;

/// The model `acg demo` and `acg eval` run when given none: shipped with the repository.
const DEFAULT_MODEL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/demo-model");

#[derive(Parser)]
#[command(
    name = "acg",
    version,
    about = "Flow-matching VLA action heads (GR00T-N1..N1.7, SmolVLA, π0, π0.5) with Action Coherence Guidance"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Sample one action chunk per observation.
    Sample {
        /// Checkpoint folder: config.json and model.safetensors (or the shards of its index).
        #[arg(long)]
        model: PathBuf,
        /// safetensors with vl_embeds [B,S,D], state [B,state_dim], embodiment_id [B] (GR00T), or
        /// prefix_keys, prefix_values [L,B,P,G,d] and prefix_mask [B,P] (SmolVLA, π0 + state, π0.5).
        #[arg(long)]
        input: PathBuf,
        /// Where to write `actions` [B,T,A] (atomically; never a file the command reads).
        #[arg(long)]
        out: PathBuf,
        /// safetensors with `noise` [B,T,A] (else seeded noise).
        #[arg(long, conflicts_with = "seed")]
        noise: Option<PathBuf>,
        /// Seed of the initial noise when no --noise is given [default: 0].
        #[arg(long, allow_negative_numbers = true)]
        seed: Option<u64>,
        /// Euler steps, 1..=10000 (default: the config's num_inference_timesteps).
        #[arg(long, allow_negative_numbers = true)]
        steps: Option<usize>,
        #[command(flatten)]
        g: GuidanceArgs,
        #[command(flatten)]
        prior: PriorArgs,
        #[command(flatten)]
        dev: DeviceArgs,
        /// Control period in seconds for the printed metrics (1 = per control step).
        #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
        dt: f64,
    },
    /// The whole SmolVLA / π0 / π0.5 policy of a LeRobot saved-policy folder: camera images, the
    /// task and the state in robot units → one chunk of actions in robot units.
    Act(act::ActArgs),
    /// Describe a checkpoint.
    Info {
        /// Checkpoint folder.
        #[arg(long)]
        model: PathBuf,
    },
    /// Time whole chunks per guidance.
    Bench {
        /// Checkpoint folder (its recommended ACG settings are the defaults).
        #[arg(long, conflicts_with = "synthetic", required_unless_present = "synthetic")]
        model: Option<PathBuf>,
        /// n1-2b | n1.5-3b | n1.6-3b | n1.7 | tiny | smolvla | pi0 | pi05: random weights of that
        /// size, built in memory (the released GR00T heads' configs; N1.6/N1.7 observations get
        /// image and text tokens; smolvla: SmolVLA-base's expert; pi0, pi05: the gemma_300m expert).
        #[arg(long)]
        synthetic: Option<String>,
        #[command(flatten)]
        dev: DeviceArgs,
        #[command(flatten)]
        g: GuidanceArgs,
        /// Euler steps per chunk, 1..=10000 [default: the model's: 16 for GR00T-N1, 4 for N1.5+,
        /// 10 for the VLA experts].
        #[arg(long, allow_negative_numbers = true)]
        steps: Option<usize>,
        /// VL tokens (GR00T) or prefix tokens P (SmolVLA, π0, π0.5) per observation, 1..=16384
        /// [default: 100; smolvla 241, pi0 816, pi05 968 (3 cameras + prompt)].
        #[arg(long, allow_negative_numbers = true)]
        vl_tokens: Option<usize>,
        /// Observations per chunk, 1..=4096 (× ensemble draws).
        #[arg(long, default_value_t = 1, allow_negative_numbers = true)]
        batch: usize,
        /// Timed chunks per guidance, 1..=10000 (after one warm-up chunk each), interleaved: round
        /// r runs one chunk of every guidance in turn.
        #[arg(long, default_value_t = 5, allow_negative_numbers = true)]
        reps: usize,
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Closed-loop rollouts on a simulated task, one table row per method (or per swept value).
    Eval {
        /// Checkpoint folder: GR00T, or a LeRobot SmolVLA/π0/π0.5 policy, observing the task through
        /// the toy VLM prefix of src/sim/encode.rs (default: the built-in demo model, trained on `press`).
        #[arg(long)]
        model: Option<PathBuf>,
        /// press | press-fine | press-easy (see docs/eval.md)
        #[arg(long, default_value = "press")]
        task: String,
        #[command(flatten)]
        g: GuidanceArgs,
        /// Episodes per seed, 1..=100000.
        #[arg(long, default_value_t = 50, allow_negative_numbers = true)]
        episodes: usize,
        /// Seeds (scene sets), 1..=1000; success is mean ± std over them.
        #[arg(long, default_value_t = 3, allow_negative_numbers = true)]
        seeds: usize,
        /// Index of the first seed, 0..=1000000 (another value gives disjoint scene sets).
        #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
        first_seed: usize,
        /// Euler steps, 1..=10000 (default: the config's num_inference_timesteps).
        #[arg(long, allow_negative_numbers = true)]
        steps: Option<usize>,
        /// K: execute the first K actions of each chunk, then replan, 1..=T [default: T, the
        /// whole chunk open-loop]; Self-GAD's offset h is K
        #[arg(long, allow_negative_numbers = true)]
        execute: Option<usize>,
        /// Self-GAD's β for the selfgad methods, finite and ≥ 0 [default: 0.7]
        #[arg(long, allow_negative_numbers = true)]
        prior_beta: Option<f32>,
        /// Ablation sweep of one parameter of the --guidance method (one; default acg), each value
        /// on the same episodes: scale=1,1.5,2,3 | layers=1,2,3 (blocks counted from the first of
        /// --blocks) | position=1,3,5 (the first block, as many as --blocks has)
        #[arg(long)]
        sweep: Option<String>,
        /// Write a figure (.svg or .png): one episode's trajectories per method and bar charts, or
        /// with --sweep success and JerkRMS against the swept value.
        #[arg(long)]
        plot: Option<PathBuf>,
        #[command(flatten)]
        dev: DeviceArgs,
    },
    /// Vanilla vs ACG vs incoherent in closed loop on the built-in demo model: table and figure.
    Demo {
        /// Another GR00T checkpoint folder instead of the built-in one.
        #[arg(long)]
        model: Option<PathBuf>,
        #[command(flatten)]
        dev: DeviceArgs,
    },
}

/// The list of guidance kinds, one line each, after the options of the commands that take one.
fn guidance_help() -> String {
    let mut s = String::from("Guidance kinds (--guidance):\n");
    for k in GuidanceKind::ALL {
        s += &format!("  {:<15} {}\n", k.name(), k.summary());
    }
    s += &format!(
        "Limits: --steps ≤ {MAX_STEPS}; a chunk's rows (observations × ensemble draws) ≤ {MAX_BATCH}; \
         smoothing radius ⌊4σ + 0.5⌋ ≤ the filtered axis."
    );
    s
}

fn cli_command() -> clap::Command {
    let help = guidance_help();
    let eval_help = format!(
        "{help}\nMethods of eval's --guidance: every kind above; `selfgad` (vanilla with Self-GAD's prior: \
         each chunk pulled toward the previous one's unexecuted actions, h = --execute K < T, β = --prior-beta); \
         `KIND+selfgad` (e.g. acg+selfgad)."
    );
    Cli::command()
        .mut_subcommand("sample", |c| c.after_help(help.clone()))
        .mut_subcommand("act", |c| c.after_help(help.clone()))
        .mut_subcommand("bench", |c| c.after_help(help.clone()))
        .mut_subcommand("eval", |c| c.after_help(eval_help))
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

/// The first paragraph of a clap error (up to its usage), on one line: "the following required
/// arguments were not provided:" keeps the indented names that follow it.
fn clap_error_line(msg: &str) -> String {
    let para: Vec<&str> = msg.lines().take_while(|l| !l.trim().is_empty()).map(str::trim).collect();
    let line = para.join(" ");
    let line = line.trim_start_matches("error: ");
    if line.is_empty() {
        "invalid arguments".into()
    } else {
        line.to_string()
    }
}

/// One line for stderr: line breaks become spaces, other control characters are escaped.
fn one_line(msg: &str) -> String {
    escape(&msg.replace("\r\n", " ").replace('\n', " "))
}

pub(crate) fn main() -> ExitCode {
    ensure_runtime_dir();
    let parsed = cli_command().try_get_matches().and_then(|m| Cli::from_arg_matches(&m));
    let cli = match parsed {
        Ok(c) => c,
        Err(e) if !e.use_stderr() => {
            // --help and --version.
            print!("{e}");
            return ExitCode::SUCCESS;
        }
        Err(e) => {
            eprintln!("acg: {} (see acg --help)", one_line(&clap_error_line(&e.to_string())));
            return ExitCode::from(2);
        }
    };
    match run(cli.cmd) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("acg: {}", one_line(&e.to_string()));
            ExitCode::FAILURE
        }
    }
}

fn run(cmd: Cmd) -> Result<()> {
    match cmd {
        Cmd::Sample { model, input, out, noise, seed, steps, g, prior, dev, dt } => {
            sample::sample(&model, &input, &out, noise.as_deref(), seed, steps, &g, &prior, &dev, dt)
        }
        Cmd::Act(a) => act::act(&a),
        Cmd::Info { model } => info::info(&model),
        Cmd::Bench { model, synthetic, dev, g, steps, vl_tokens, batch, reps, json } => bench::bench(
            model.as_deref(),
            synthetic.as_deref(),
            &dev,
            &g,
            &BenchSize { steps, vl_tokens, batch, reps },
            json,
        ),
        Cmd::Eval {
            model,
            task,
            g,
            episodes,
            seeds,
            first_seed,
            steps,
            execute,
            prior_beta,
            sweep,
            plot,
            dev,
        } => {
            let task = TaskSpec::by_name(&task)?;
            let opts = EvalOptions { task, episodes, seeds, steps, first_seed, execute };
            let extra = EvalExtra { prior_beta, sweep: sweep.as_deref(), plot: plot.as_deref() };
            eval::eval(model.as_deref(), &g, &dev, &opts, &extra)
        }
        Cmd::Demo { model, dev } => demo::demo(model.as_deref(), &dev),
    }
}

/// Every file a checkpoint is read from, for the output checks.
fn model_inputs(ck: &Checkpoint) -> Vec<(String, PathBuf)> {
    ck.read_paths().into_iter().map(|p| ("a file of the model".to_string(), p)).collect()
}

/// Loads the weights onto the device. The `--device auto` note (for stderr) is returned, for the
/// caller to print once nothing can fail any more before its first output, so that the note never
/// precedes an error line.
fn load(source: &mut dyn FnMut() -> Result<ModelWeights>, dev: &Dev) -> Result<(AnyPolicy, Option<String>)> {
    AnyPolicy::new_with(source, dev.choice, &dev.gpu, &dev.cpu)
}

fn print_note(note: Option<String>) {
    if let Some(n) = note {
        eprintln!("acg: {}", one_line(&n));
    }
}
