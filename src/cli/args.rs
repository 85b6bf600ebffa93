//! The argument groups shared by several commands (where to run, the guidance, Self-GAD's prior)
//! and their resolution against the model.

use std::path::PathBuf;

use acg::device::DeviceChoice;
use acg::eval::{parse_method, Method};
use acg::guidance::parse_blocks;
use acg::{Error, Guidance, GuidanceKind, GuidanceParams, ModelInfo, Result};

/// Where to run: shared by every command that loads a model.
#[derive(clap::Args)]
pub(super) struct DeviceArgs {
    /// cpu | gpu | auto (a hardware GPU when one is usable, else the CPU) [default: auto; bench: cpu]
    #[arg(long)]
    pub(super) device: Option<String>,
    /// Weight storage: f32; f16 on the GPU (needs SHADER_F16); bf16 on the CPU. f32 accumulation.
    #[arg(long, default_value = "f32")]
    pub(super) precision: String,
}

/// The backend choice and both backends' options.
pub(super) type Dev = acg::device::DeviceOptions;

impl DeviceArgs {
    /// `--precision` per backend: see [`acg::device::parse_device`].
    pub(super) fn parse(&self, default: DeviceChoice) -> Result<Dev> {
        let device = self.device.clone().unwrap_or_else(|| default.name().to_string());
        acg::device::parse_device(&device, &self.precision)
    }
}

/// The guidance and its parameters: shared by `sample`, `bench` and `eval`. Defaults of --scale
/// and --blocks are the checkpoint's recommended ACG settings (config.json `acg`), else 3 and
/// 7,9,11.
#[derive(clap::Args)]
pub(super) struct GuidanceArgs {
    /// Guidance kind (sample) or comma-separated kinds (bench, eval); see the list below
    /// [default: sample acg; bench vanilla,acg,acg-sequential; eval vanilla,acg,incoherent]
    #[arg(long)]
    pub(super) guidance: Option<String>,
    /// s in v = s·v − (s−1)·v_IC, any finite number (s = 1 + λ; 1 is vanilla)
    /// [default: the checkpoint's recommendation, else 3]
    #[arg(long, allow_negative_numbers = true)]
    pub(super) scale: Option<f32>,
    /// 0-based blocks to perturb, e.g. 7,9,11 (self-attention blocks for acg, incoherent)
    /// [default: the checkpoint's recommendation, else 7,9,11]
    #[arg(long, allow_negative_numbers = true)]
    pub(super) blocks: Option<String>,
    /// σ ≥ 0 of wng's noise and of the smoothing filters, whose radius ⌊4σ + 0.5⌋ may not exceed
    /// the filtered axis [default: 1]
    #[arg(long, allow_negative_numbers = true)]
    pub(super) sigma: Option<f32>,
    /// Noise draws averaged by `ensemble`, 1..=64 [default: 2]
    #[arg(long, allow_negative_numbers = true)]
    pub(super) n: Option<usize>,
}

impl GuidanceArgs {
    /// The guidances asked for, parameters defaulting to the model's recommendation
    /// ([`Guidance::resolve`], as the bindings do). With one kind, a parameter it does not use is an
    /// error; in a list, each kind takes the parameters it uses (`--scale` applies to the acg and
    /// cfg of `vanilla,acg,cfg`), and a parameter no listed kind uses is an error.
    pub(super) fn build(&self, default_kinds: &str, info: &ModelInfo) -> Result<Vec<Guidance>> {
        let list = self.guidance.as_deref().unwrap_or(default_kinds);
        let kinds: Vec<GuidanceKind> =
            list.split(',').map(|name| name.trim().parse()).collect::<Result<_>>()?;
        no_repeats(list, &kinds)?;
        self.resolve_all(list, &kinds, info)
    }

    /// `kinds` (as listed in `list`) with the parameters asked for: see [`GuidanceArgs::build`].
    fn resolve_all(&self, list: &str, kinds: &[GuidanceKind], info: &ModelInfo) -> Result<Vec<Guidance>> {
        let given = GuidanceParams {
            scale: self.scale,
            blocks: self.blocks.as_deref().map(parse_blocks).transpose()?,
            sigma: self.sigma,
            n: self.n,
        };
        if kinds.len() == 1 {
            return Ok(vec![Guidance::resolve(kinds[0], &given, info)?]);
        }
        let unused = [
            ("scale", given.scale.is_some(), kinds.iter().any(|k| k.uses_scale())),
            ("blocks", given.blocks.is_some(), kinds.iter().any(|k| k.uses_blocks())),
            ("sigma", given.sigma.is_some(), kinds.iter().any(|k| k.uses_sigma())),
            ("n", given.n.is_some(), kinds.iter().any(|k| k.uses_n())),
        ];
        if let Some((name, ..)) = unused.iter().find(|(_, is_given, used)| *is_given && !used) {
            return Err(Error::Guidance(format!(
                "`--{name}` applies to none of the guidance kinds `{list}`"
            )));
        }
        kinds
            .iter()
            .map(|&kind| {
                let params = GuidanceParams {
                    scale: given.scale.filter(|_| kind.uses_scale()),
                    blocks: given.blocks.clone().filter(|_| kind.uses_blocks()),
                    sigma: given.sigma.filter(|_| kind.uses_sigma()),
                    n: given.n.filter(|_| kind.uses_n()),
                };
                Guidance::resolve(kind, &params, info)
            })
            .collect()
    }

    /// `eval`'s methods: guidance kinds, `selfgad` and `KIND+selfgad` (Self-GAD's prior of
    /// strength `beta`); each kind's parameters resolve as in [`GuidanceArgs::build`].
    pub(super) fn methods(&self, default_kinds: &str, info: &ModelInfo, beta: f32) -> Result<Vec<Method>> {
        let list = self.guidance.as_deref().unwrap_or(default_kinds);
        let parsed: Vec<(GuidanceKind, bool)> = list.split(',').map(parse_method).collect::<Result<_>>()?;
        no_repeats(list, &parsed)?;
        let kinds: Vec<GuidanceKind> = parsed.iter().map(|p| p.0).collect();
        let gs = self.resolve_all(list, &kinds, info)?;
        Ok(gs
            .into_iter()
            .zip(parsed)
            .map(|(guidance, (_, prior))| Method { guidance, prior_beta: prior.then_some(beta) })
            .collect())
    }
}

/// A `--guidance` list naming one kind or method twice (`vanilla,vanilla`, `selfgad,vanilla+selfgad`)
/// is an error: each is one row of the table, and a repeat would only be run twice.
fn no_repeats<T: PartialEq>(list: &str, items: &[T]) -> Result<()> {
    let names: Vec<&str> = list.split(',').map(str::trim).collect();
    for (j, item) in items.iter().enumerate() {
        if let Some(i) = items[..j].iter().position(|x| x == item) {
            return Err(Error::Guidance(format!(
                "`--guidance {}` lists the same method twice (`{}` and `{}`)",
                acg::error::escape(list),
                acg::error::escape(names[i]),
                acg::error::escape(names[j])
            )));
        }
    }
    Ok(())
}

/// Self-GAD's prior for `sample`.
#[derive(clap::Args)]
pub(super) struct PriorArgs {
    /// Self-GAD: safetensors with `prior` [B,T,A], the previous chunk (or `actions`: a previous
    /// `sample --out`); this chunk's first T − h actions are pulled toward its last T − h (combines
    /// with any --guidance)
    #[arg(long)]
    pub(super) prior: Option<PathBuf>,
    /// h, actions of the prior executed since it was sampled, 0 ≤ h < T [default: T/2]
    #[arg(long, allow_negative_numbers = true)]
    pub(super) prior_offset: Option<usize>,
    /// β, the pull's strength, finite and ≥ 0 [default: 0.7]
    #[arg(long, allow_negative_numbers = true)]
    pub(super) prior_beta: Option<f32>,
}

/// A `--prior-beta` value: finite and non-negative.
pub(super) fn check_prior_beta(beta: f32) -> Result<f32> {
    if beta.is_finite() && beta >= 0.0 {
        Ok(beta)
    } else {
        Err(Error::InvalidArgument(format!(
            "--prior-beta must be a finite non-negative number, found {beta}"
        )))
    }
}
