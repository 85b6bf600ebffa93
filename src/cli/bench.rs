//! `acg bench`: whole chunks timed per guidance, on a checkpoint or random weights of a released
//! model's size.

use std::path::Path;

use acg::bench::time_interleaved;
use acg::checkpoint::{expected_tensors, Checkpoint};
use acg::device::DeviceChoice;
use acg::error::escape;
use acg::io::{available_memory, human_bytes};
use acg::models::{ExpertKind, ModelConfig, Pi0Config, SmolVlaConfig};
use acg::sampler::{check_request, MAX_BATCH, MAX_STEPS};
use acg::synthetic::{random_expert_weights, random_observation, random_prefix_observation, random_weights};
use acg::{Error, Guidance, GuidanceKind, HeadConfig, ModelSpec, ModelWeights, Noise, Result, SampleOptions};

use super::args::{DeviceArgs, GuidanceArgs};
use super::{load, print_note};

/// Most VL tokens of `acg bench`'s random observations (real backbones give a few hundred).
const MAX_BENCH_VL_TOKENS: usize = 16_384;
/// Most timed chunks per guidance of `acg bench`.
const MAX_BENCH_REPS: usize = 10_000;

/// The `--synthetic` models.
const SYNTHETIC: &str = "n1-2b, n1.5-3b, n1.6-3b, n1.7, tiny, smolvla, pi0 or pi05";

/// The config and embodiment count of a `--synthetic` model.
fn synthetic_config(name: &str) -> Result<(ModelConfig, usize)> {
    match name {
        "n1-2b" => Ok((ModelConfig::Gr00t(HeadConfig::n1_2b()), 32)),
        "n1.5-3b" => Ok((ModelConfig::Gr00t(HeadConfig::n1_5_3b()), 32)),
        "n1.6-3b" => Ok((ModelConfig::Gr00t(HeadConfig::n1_6_3b()), 32)),
        "n1.7" | "n1.7-3b" => Ok((ModelConfig::Gr00t(HeadConfig::n1_7_3b()), 32)),
        "tiny" => Ok((ModelConfig::Gr00t(HeadConfig::tiny()), 4)),
        "smolvla" => Ok((ModelConfig::SmolVla(SmolVlaConfig::base()), 1)),
        "pi0" => Ok((ModelConfig::Pi0(Pi0Config::base(ExpertKind::Pi0)), 1)),
        "pi05" => Ok((ModelConfig::Pi0(Pi0Config::base(ExpertKind::Pi05)), 1)),
        other => Err(Error::InvalidArgument(format!(
            "unknown --synthetic model `{}` (expected {SYNTHETIC})",
            escape(other)
        ))),
    }
}

/// `acg bench`'s default tokens per observation: GR00T's VL tokens, or the experts' prefix
/// length at three 256-token cameras (π0/π0.5; SmolVLA: 64 per camera) and a prompt (48 tokens;
/// π0.5: 200, its state tokenized in) — docs/models/vla-experts.md.
fn default_bench_tokens(config: &ModelConfig) -> usize {
    match config.expert_arch().map(|a| a.kind) {
        None => 100,
        Some(ExpertKind::SmolVla) => 241,
        Some(ExpertKind::Pi0) => 816,
        Some(ExpertKind::Pi05) => 968,
    }
}

/// `acg bench`'s sizes (steps and tokens default to the model's).
pub(super) struct BenchSize {
    pub(super) steps: Option<usize>,
    pub(super) vl_tokens: Option<usize>,
    pub(super) batch: usize,
    pub(super) reps: usize,
}

impl BenchSize {
    fn validate(&self) -> Result<()> {
        for (flag, v, max) in [
            ("--steps", self.steps.unwrap_or(1), MAX_STEPS),
            ("--vl-tokens", self.vl_tokens.unwrap_or(1), MAX_BENCH_VL_TOKENS),
            ("--batch", self.batch, MAX_BATCH),
            ("--reps", self.reps, MAX_BENCH_REPS),
        ] {
            if !(1..=max).contains(&v) {
                return Err(Error::InvalidArgument(format!("{flag} must be in 1..={max}, found {v}")));
            }
        }
        Ok(())
    }
}

pub(super) fn bench(
    model: Option<&Path>,
    synthetic: Option<&str>,
    dev: &DeviceArgs,
    g: &GuidanceArgs,
    size: &BenchSize,
    json: bool,
) -> Result<()> {
    size.validate()?;
    let dev = dev.parse(DeviceChoice::Cpu)?;
    let (ck, spec, synthetic_cfg) = match (model, synthetic) {
        (Some(m), _) => {
            let ck = Checkpoint::open(m)?;
            let spec = ck.spec();
            (Some(ck), spec, None)
        }
        (None, Some(s)) => {
            let (cfg, e) = synthetic_config(s)?;
            let spec = ModelSpec::new(cfg.clone(), e, None);
            (None, spec, Some(cfg))
        }
        (None, None) => {
            return Err(Error::InvalidArgument(format!("give --model DIR or --synthetic ({SYNTHETIC})")))
        }
    };
    let gs = g.build("vanilla,acg,acg-sequential", &spec.info)?;
    let steps = size.steps.unwrap_or(spec.info.default_steps);
    let tokens = size.vl_tokens.unwrap_or(default_bench_tokens(&spec.config));
    let with_uncond = gs.iter().any(|g| g.kind == GuidanceKind::Cfg);
    // The random observation, and synthetic weights, are built in memory: refuse what cannot fit.
    let per_set = match (&spec.config, spec.config.expert_arch()) {
        (ModelConfig::Gr00t(c), _) => (size.batch * tokens * c.dit.cross_attention_dim) as u64,
        (_, Some(a)) => (2 * a.layers * size.batch * tokens * a.kv_width()) as u64,
        (_, None) => 0,
    };
    let mut bytes = 4 * per_set * if with_uncond { 2 } else { 1 };
    if let Some(c) = &synthetic_cfg {
        let params: u64 = match (c, c.expert_arch()) {
            (ModelConfig::Gr00t(h), _) => expected_tensors(h, spec.info.num_embodiments)
                .iter()
                .map(|(_, s)| s.iter().product::<usize>() as u64)
                .sum(),
            (_, Some(a)) => acg::models::expert::expected_tensors(a)
                .iter()
                .map(|(_, s)| s.iter().product::<usize>() as u64)
                .sum(),
            (_, None) => 0,
        };
        bytes += 4 * params;
    }
    if let Some(avail) = available_memory() {
        if bytes > avail {
            return Err(Error::InvalidArgument(format!(
                "the benchmark's inputs need about {} of memory, more than the {} available",
                human_bytes(bytes),
                human_bytes(avail)
            )));
        }
    }
    let obs = match (&spec.config, spec.config.expert_arch()) {
        (ModelConfig::Gr00t(cfg), _) => {
            let mut obs = random_observation(cfg, spec.info.num_embodiments, size.batch, tokens, 11);
            if with_uncond {
                let u = obs.vl_embeds.clone();
                let masks = (obs.vl_attention_mask.clone(), obs.image_mask.clone());
                obs = obs.with_uncond(u, tokens)?;
                if let (Some(a), Some(i)) = masks {
                    obs = obs.with_mask("vl_attention_mask_uncond", a)?.with_mask("image_mask_uncond", i)?;
                }
            }
            obs
        }
        (_, Some(a)) => {
            let mut obs = random_prefix_observation(a, size.batch, tokens, 11);
            if with_uncond {
                let p = obs.prefix.clone().expect("a prefix observation");
                let shape = p.shape();
                obs = obs.with_prefix_uncond(p.keys, p.values, shape, p.mask)?;
            }
            obs
        }
        (_, None) => return Err(Error::Unsupported("bench: no observation for this model".into())),
    };
    let opts_for =
        |g: &Guidance| SampleOptions { steps: Some(steps), guidance: g.clone(), ..Default::default() };
    for g in &gs {
        check_request(&spec, &obs, &Noise::Seed(0), &opts_for(g))?;
    }
    let mut source = || -> Result<ModelWeights> {
        match (&ck, &synthetic_cfg) {
            (Some(ck), _) => ck.load(),
            (None, Some(ModelConfig::Gr00t(h))) => Ok(random_weights(h, spec.info.num_embodiments, 7)),
            (None, Some(c)) => Ok(random_expert_weights(c, 7)),
            (None, None) => {
                Err(Error::InvalidArgument(format!("give --model DIR or --synthetic ({SYNTHETIC})")))
            }
        }
    };
    let label = model
        .map(|m| m.display().to_string())
        .unwrap_or_else(|| format!("synthetic {}", synthetic.unwrap_or("")));
    let (mut policy, note) = load(&mut source, &dev)?;
    print_note(note);
    let (batch, vl_tokens) = (size.batch, tokens);
    if !json {
        println!(
            "model: {label}; device: {}; steps {steps}, batch {batch}, {vl_tokens} {} tokens; 1 warm-up each, then {} interleaved rounds",
            policy.device_name(),
            if spec.config.gr00t().is_some() { "VL" } else { "prefix" },
            size.reps
        );
        if let Some(a) = policy.adapter_summary() {
            println!("adapter: {a}");
        }
        println!("{:<16} {:>12} {:>12} {:>10}", "guidance", "p50 ms", "p95 ms", "÷ vanilla");
    }
    // Interleaved rounds (one chunk of each guidance in turn): the shared machine's drift hits all
    // alike, and the ratio to vanilla is the median of same-round ratios.
    let opts: Vec<SampleOptions> = gs.iter().map(opts_for).collect();
    let timings = time_interleaved(&mut policy, &obs, &opts, size.reps)?;
    let first_is_vanilla = gs.first().map(|g| g.kind) == Some(GuidanceKind::Vanilla);
    for (g, (t, ratio)) in gs.iter().zip(&timings) {
        let ratio = first_is_vanilla.then_some(*ratio);
        if json {
            // A parameter the kind does not use is null (vanilla has no scale).
            let (scale, blocks) =
                (g.kind.uses_scale().then_some(g.scale), g.kind.uses_blocks().then_some(&g.blocks));
            println!(
                "{}",
                serde_json::json!({"guidance": g.kind.name(), "device": policy.device_name(),
                    "precision": policy.precision(), "steps": steps,
                    "batch": batch, "vl_tokens": vl_tokens, "scale": scale, "blocks": blocks,
                    "p50_ms": t.p50_ms, "p95_ms": t.p95_ms, "ratio_to_vanilla": ratio,
                    "variant": spec.info.variant})
            );
        } else {
            let ratio = ratio.map(|r| format!("{r:.2}×")).unwrap_or_else(|| "-".into());
            println!("{:<16} {:>12.1} {:>12.1} {:>10}", g.kind.name(), t.p50_ms, t.p95_ms, ratio);
        }
    }
    Ok(())
}
