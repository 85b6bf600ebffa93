//! Guidance: how the velocity of each Euler step is formed from one or more evaluations of the network.
//!
//! Conventions (the ACG paper's reference code): the guided field is `v = s·v − (s−1)·v_IC`, where
//! `s = 1 + λ` of the paper's `(1+λ)·v − λ·v_IC`; `s = 1` is vanilla sampling. Perturbed blocks are
//! 0-based block indices of the model and must be self-attention blocks ([`ModelInfo`] says which).

use std::fmt;
use std::str::FromStr;

use crate::error::{Error, Result};
use crate::filter::filter_radius;
use crate::models::ModelInfo;

pub const DEFAULT_SCALE: f32 = 3.0;
/// GR00T-N1's default perturbed blocks (the 4th–6th self-attention blocks of 16); a model's own
/// default is [`ModelInfo::default_acg_blocks`].
pub use crate::models::gr00t::DEFAULT_ACG_BLOCKS as DEFAULT_BLOCKS;
/// σ of white-noise guidance and of the smoothing baselines (the ACG authors' code default).
pub const DEFAULT_SIGMA: f32 = 1.0;
/// Noise draws averaged by the ensemble baseline.
pub const DEFAULT_ENSEMBLE: usize = 2;
/// Most noise draws one ensemble chunk takes (they run as one batch).
pub const MAX_ENSEMBLE: usize = 64;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum GuidanceKind {
    /// Plain flow integration, one pass per step.
    Vanilla,
    /// Action Coherence Guidance, engine schedule: shared prefix, both streams batched, cached K/V.
    Acg,
    /// The incoherent field alone (identity attention in the perturbed blocks), for analysis.
    Incoherent,
    /// ACG as the reference code runs it: two full independent passes per step, nothing shared.
    AcgSequential,
    /// Classifier-free guidance `v_u + s·(v_c − v_u)`, v_u from the observation's `vl_embeds_uncond`.
    Cfg,
    /// White-noise guidance: v_IC from N(0, σ²) added to the chosen blocks' inputs; combined as ACG.
    Wng,
    /// `n` independent noise draws in one batch, final actions averaged.
    Ensemble,
    /// Gaussian filter (σ) of the predicted velocity along the time axis, every step.
    SmoothAction,
    /// Gaussian filter (σ) along the token axis of the chosen blocks' inputs.
    SmoothFeature,
}

impl GuidanceKind {
    pub const ALL: [GuidanceKind; 9] = [
        GuidanceKind::Vanilla,
        GuidanceKind::Acg,
        GuidanceKind::Incoherent,
        GuidanceKind::AcgSequential,
        GuidanceKind::Cfg,
        GuidanceKind::Wng,
        GuidanceKind::Ensemble,
        GuidanceKind::SmoothAction,
        GuidanceKind::SmoothFeature,
    ];
    pub fn name(self) -> &'static str {
        match self {
            GuidanceKind::Vanilla => "vanilla",
            GuidanceKind::Acg => "acg",
            GuidanceKind::Incoherent => "incoherent",
            GuidanceKind::AcgSequential => "acg-sequential",
            GuidanceKind::Cfg => "cfg",
            GuidanceKind::Wng => "wng",
            GuidanceKind::Ensemble => "ensemble",
            GuidanceKind::SmoothAction => "smooth-action",
            GuidanceKind::SmoothFeature => "smooth-feature",
        }
    }
    /// One line on what the kind does and which parameters it reads (for `--help`).
    pub fn summary(self) -> &'static str {
        match self {
            GuidanceKind::Vanilla => "plain flow integration, one network pass per step",
            GuidanceKind::Acg => {
                "Action Coherence Guidance s·v − (s−1)·v_IC, both passes batched on a shared prefix (--scale, --blocks)"
            }
            GuidanceKind::Incoherent => "v_IC alone: identity attention in --blocks (for analysis)",
            GuidanceKind::AcgSequential => {
                "ACG as two full independent passes per step, the reference code's schedule (--scale, --blocks)"
            }
            GuidanceKind::Cfg => {
                "classifier-free guidance v_u + s·(v_c − v_u), v_u from the input's vl_embeds_uncond or prefix_{keys,values,mask}_uncond (--scale)"
            }
            GuidanceKind::Wng => {
                "white-noise guidance s·v − (s−1)·v_WN, N(0, σ²) added to --blocks' inputs (--scale, --sigma)"
            }
            GuidanceKind::Ensemble => "--n noise draws (1..=64) in one batch, actions averaged",
            GuidanceKind::SmoothAction => "Gaussian filter (σ = --sigma) of the velocity along time, every step",
            GuidanceKind::SmoothFeature => "Gaussian filter (σ = --sigma) along the tokens of --blocks' inputs",
        }
    }
    /// Whether the block list matters for this kind.
    pub fn uses_blocks(self) -> bool {
        matches!(
            self,
            GuidanceKind::Acg
                | GuidanceKind::Incoherent
                | GuidanceKind::AcgSequential
                | GuidanceKind::Wng
                | GuidanceKind::SmoothFeature
        )
    }
    /// Whether the scale `s` matters for this kind.
    pub fn uses_scale(self) -> bool {
        matches!(
            self,
            GuidanceKind::Acg | GuidanceKind::AcgSequential | GuidanceKind::Cfg | GuidanceKind::Wng
        )
    }
    /// Whether σ matters for this kind.
    pub fn uses_sigma(self) -> bool {
        matches!(self, GuidanceKind::Wng | GuidanceKind::SmoothAction | GuidanceKind::SmoothFeature)
    }
    /// Whether the draw count `n` matters for this kind.
    pub fn uses_n(self) -> bool {
        self == GuidanceKind::Ensemble
    }
    /// Whether the blocks must be self-attention blocks (their attention map is replaced).
    pub fn needs_self_attention_blocks(self) -> bool {
        matches!(self, GuidanceKind::Acg | GuidanceKind::Incoherent | GuidanceKind::AcgSequential)
    }
}

impl fmt::Display for GuidanceKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for GuidanceKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        GuidanceKind::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| {
            Error::Guidance(format!(
                "unknown guidance `{s}` (expected one of: {})",
                GuidanceKind::ALL.map(|k| k.name()).join(", ")
            ))
        })
    }
}

/// A guidance choice with its parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Guidance {
    pub kind: GuidanceKind,
    /// s in `v = s·v − (s−1)·v_IC`.
    pub scale: f32,
    /// 0-based blocks: for ACG, self-attention blocks whose attention map is replaced by the identity
    /// in the incoherent pass; for WNG and feature smoothing, the blocks whose inputs are perturbed.
    pub blocks: Vec<usize>,
    /// σ of WNG's noise and of the smoothing filters.
    pub sigma: f32,
    /// Noise draws of the ensemble.
    pub n: usize,
}

impl Default for Guidance {
    fn default() -> Self {
        Guidance::acg(DEFAULT_SCALE, DEFAULT_BLOCKS.to_vec())
    }
}

/// Guidance parameters as a caller gives them (the CLI's flags, the bindings' arguments): `None`
/// takes the model's default, see [`Guidance::resolve`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GuidanceParams {
    pub scale: Option<f32>,
    pub blocks: Option<Vec<usize>>,
    pub sigma: Option<f32>,
    pub n: Option<usize>,
}

impl Guidance {
    /// The guidance a caller asked for, with the model's defaults for what it left out: the scale is
    /// the checkpoint's recommended ACG scale, else [`DEFAULT_SCALE`]; the blocks are
    /// [`ModelInfo::default_acg_blocks`] (the checkpoint's recommendation, else the family's
    /// default); σ and n take [`DEFAULT_SIGMA`] and [`DEFAULT_ENSEMBLE`]. A parameter given for a
    /// kind that does not use it is an error rather than silently dropped. The result is validated
    /// against the model.
    pub fn resolve(kind: GuidanceKind, p: &GuidanceParams, info: &ModelInfo) -> Result<Guidance> {
        let given = [
            ("scale", p.scale.is_some(), kind.uses_scale(), "acg, acg-sequential, cfg and wng"),
            (
                "blocks",
                p.blocks.is_some(),
                kind.uses_blocks(),
                "acg, acg-sequential, incoherent, wng and smooth-feature",
            ),
            ("sigma", p.sigma.is_some(), kind.uses_sigma(), "wng, smooth-action and smooth-feature"),
            ("n", p.n.is_some(), kind.uses_n(), "ensemble"),
        ];
        for (name, is_given, used, users) in given {
            if is_given && !used {
                return Err(Error::Guidance(format!(
                    "`{name}` does not apply to guidance `{kind}` (only {users} use it)"
                )));
            }
        }
        let g = Guidance {
            kind,
            scale: p.scale.unwrap_or(info.recommended_scale.unwrap_or(DEFAULT_SCALE)),
            blocks: match (&p.blocks, kind.uses_blocks()) {
                (Some(b), _) => b.clone(),
                (None, true) => info.default_acg_blocks.clone(),
                (None, false) => Vec::new(),
            },
            sigma: p.sigma.unwrap_or(DEFAULT_SIGMA),
            n: p.n.unwrap_or(DEFAULT_ENSEMBLE),
        };
        g.validate(info)?;
        Ok(g)
    }

    /// A kind with every parameter at its default.
    pub fn new(kind: GuidanceKind) -> Self {
        Guidance {
            kind,
            scale: DEFAULT_SCALE,
            blocks: DEFAULT_BLOCKS.to_vec(),
            sigma: DEFAULT_SIGMA,
            n: DEFAULT_ENSEMBLE,
        }
    }
    pub fn vanilla() -> Self {
        Guidance::new(GuidanceKind::Vanilla)
    }
    pub fn acg(scale: f32, blocks: Vec<usize>) -> Self {
        Guidance { scale, blocks, ..Guidance::new(GuidanceKind::Acg) }
    }
    pub fn incoherent(blocks: Vec<usize>) -> Self {
        Guidance { blocks, ..Guidance::new(GuidanceKind::Incoherent) }
    }
    pub fn acg_sequential(scale: f32, blocks: Vec<usize>) -> Self {
        Guidance { scale, blocks, ..Guidance::new(GuidanceKind::AcgSequential) }
    }

    /// Checks the parameters against a model; every failure names the offending value.
    pub fn validate(&self, info: &ModelInfo) -> Result<()> {
        if !self.scale.is_finite() {
            return Err(Error::Guidance(format!("scale must be finite, found {}", self.scale)));
        }
        let filter_axis = match self.kind {
            GuidanceKind::SmoothAction => Some(("the action horizon T", info.horizon)),
            GuidanceKind::SmoothFeature => Some(("a block input's token count", info.block_tokens)),
            _ => None,
        };
        let sigma_used = matches!(self.kind, GuidanceKind::Wng) || filter_axis.is_some();
        if sigma_used && !(self.sigma.is_finite() && self.sigma >= 0.0) {
            return Err(Error::Guidance(format!(
                "sigma must be a finite non-negative number, found {}",
                self.sigma
            )));
        }
        if let Some((what, n)) = filter_axis {
            // Beyond the axis length a wider filter only repeats the reflection: refusing it keeps
            // the filter's cost bounded by the axis, whatever σ a caller passes.
            let radius = filter_radius(self.sigma);
            if radius > n as u64 {
                return Err(Error::Guidance(format!(
                    "sigma {} gives a filter radius of {radius} (⌊4σ + 0.5⌋), longer than {what} ({n}): use sigma < {}",
                    self.sigma,
                    (n as f64 + 0.5) / 4.0
                )));
            }
        }
        if self.kind == GuidanceKind::Ensemble && !(1..=MAX_ENSEMBLE).contains(&self.n) {
            return Err(Error::Guidance(format!(
                "ensemble n must be in 1..={MAX_ENSEMBLE}, found {}",
                self.n
            )));
        }
        if !self.kind.uses_blocks() {
            return Ok(());
        }
        if self.blocks.is_empty() {
            return Err(Error::Guidance(format!(
                "`{}` needs at least one perturbed block (e.g. {})",
                self.kind,
                info.default_acg_blocks.iter().map(|b| b.to_string()).collect::<Vec<_>>().join(",")
            )));
        }
        let n = info.num_blocks;
        for (i, &b) in self.blocks.iter().enumerate() {
            if b >= n {
                return Err(Error::Guidance(format!(
                    "perturbed block {b} is out of range: the model has {n} blocks (0..{})",
                    n - 1
                )));
            }
            if self.kind.needs_self_attention_blocks() && !info.is_self_attention_block(b) {
                let which = match info.self_attention_blocks.is_empty() {
                    true => "; this model has none".to_string(),
                    false => format!(": {}", describe_blocks(&info.self_attention_blocks)),
                };
                return Err(Error::Guidance(format!(
                    "perturbed block {b} is a cross-attention block; only self-attention blocks can be perturbed{which}"
                )));
            }
            if self.blocks[..i].contains(&b) {
                return Err(Error::Guidance(format!("perturbed block {b} is listed twice")));
            }
        }
        Ok(())
    }
}

/// "odd indices 1..15" for an interleaved model, else the list.
pub(crate) fn describe_blocks(blocks: &[usize]) -> String {
    let odd = blocks.iter().enumerate().all(|(i, &b)| b == 2 * i + 1);
    match (odd, blocks.first(), blocks.last()) {
        (true, Some(a), Some(z)) if blocks.len() > 2 => format!("odd indices {a}..{z}"),
        _ => format!("{blocks:?}"),
    }
}

/// Parses a block list such as `7,9,11`.
pub fn parse_blocks(s: &str) -> Result<Vec<usize>> {
    let s = s.trim();
    if s.is_empty() {
        return Err(Error::Guidance("empty perturbed-block list (e.g. --blocks 7,9,11)".into()));
    }
    s.split(',')
        .map(|p| {
            p.trim().parse::<usize>().map_err(|_| {
                Error::Guidance(format!(
                    "perturbed block `{}` is not a non-negative integer (in `{s}`)",
                    p.trim()
                ))
            })
        })
        .collect()
}
