//! Ablation sweeps of ACG's parameters, like the paper's hyperparameter figure: one method over a
//! list of values of one parameter, every value on the same episodes.
//!
//! - `scale=1,1.5,2,3`: the guidance scale s (s = 1 is vanilla exactly);
//! - `layers=1,2,3,4`: how many self-attention blocks are perturbed, consecutive ones counted from
//!   the base method's first block (the recommended one unless `--blocks` says otherwise; on the
//!   demo model from block 9: `[9]`, `[9, 11]`, `[9, 11, 13]`, …);
//! - `position=1,3,5,…`: the first perturbed self-attention block, the count fixed at the base
//!   method's (the length of its block list).
//!
//! A sweep also runs a reference: the base method without ACG (vanilla, with the base's Self-GAD
//! prior if it has one), drawn as a line across the figure.

use std::str::FromStr;

use super::{table_header, EvalOptions, Method, MethodResult, MAX_METHODS, METRICS_NOTE};
use crate::error::{escape, Error, Result};
use crate::guidance::{describe_blocks, Guidance, GuidanceKind};
use crate::models::ModelInfo;

/// The parameter a sweep varies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SweepKey {
    Scale,
    Layers,
    Position,
}

impl SweepKey {
    pub const ALL: [SweepKey; 3] = [SweepKey::Scale, SweepKey::Layers, SweepKey::Position];
    pub fn name(self) -> &'static str {
        match self {
            SweepKey::Scale => "scale",
            SweepKey::Layers => "layers",
            SweepKey::Position => "position",
        }
    }
    /// The figure's x-axis title.
    pub fn axis(self) -> &'static str {
        match self {
            SweepKey::Scale => "guidance scale s",
            SweepKey::Layers => "perturbed self-attention blocks",
            SweepKey::Position => "first perturbed block",
        }
    }
}

/// A `--sweep KEY=V1,V2,…` as written, its syntax checked (values are numbers, none twice);
/// [`Sweep::new`] checks it against the model and the base method.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepSpec {
    pub key: SweepKey,
    /// The values, in the order given.
    pub values: Vec<f64>,
}

fn bad(msg: String) -> Error {
    Error::InvalidArgument(msg)
}

impl FromStr for SweepSpec {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let keys = SweepKey::ALL.map(|k| k.name()).join(", ");
        let Some((key, list)) = s.split_once('=') else {
            return Err(bad(format!(
                "--sweep `{}`: expected KEY=V1,V2,… with KEY one of {keys} (e.g. --sweep scale=1,2,3)",
                escape(s)
            )));
        };
        let key = SweepKey::ALL.into_iter().find(|k| k.name() == key.trim()).ok_or_else(|| {
            bad(format!("--sweep: unknown key `{}` (expected one of: {keys})", escape(key.trim())))
        })?;
        let name = key.name();
        if list.trim().is_empty() {
            return Err(bad(format!("--sweep {name}: no values (e.g. --sweep {name}={})", example(key))));
        }
        let mut values: Vec<f64> = Vec::new();
        for part in list.split(',') {
            let p = part.trim();
            if p.is_empty() {
                return Err(bad(format!("--sweep {name}: empty value in `{}`", escape(list))));
            }
            let v = match key {
                SweepKey::Scale => match p.parse::<f32>() {
                    Ok(v) if v.is_finite() => v as f64,
                    Ok(v) => {
                        return Err(bad(format!(
                            "--sweep scale: value `{}` is not finite ({v} as f32)",
                            escape(p)
                        )))
                    }
                    Err(_) => {
                        return Err(bad(format!("--sweep scale: value `{}` is not a number", escape(p))))
                    }
                },
                SweepKey::Layers | SweepKey::Position => match p.parse::<u32>() {
                    Ok(v) => v as f64,
                    Err(_) => {
                        return Err(bad(format!(
                            "--sweep {name}: value `{}` is not a non-negative integer",
                            escape(p)
                        )))
                    }
                },
            };
            if key == SweepKey::Layers && v < 1.0 {
                return Err(bad("--sweep layers: value 0: at least one block must be perturbed".into()));
            }
            if values.contains(&v) {
                return Err(bad(format!("--sweep {name}: value {v} is listed twice")));
            }
            values.push(v);
        }
        // One method per value plus the reference.
        if values.len() >= MAX_METHODS {
            return Err(bad(format!(
                "--sweep {name}: {} values, at most {} (with the reference, {MAX_METHODS} methods)",
                values.len(),
                MAX_METHODS - 1
            )));
        }
        Ok(SweepSpec { key, values })
    }
}

fn example(key: SweepKey) -> &'static str {
    match key {
        SweepKey::Scale => "1,1.5,2,3,4,6",
        SweepKey::Layers => "1,2,3,4",
        SweepKey::Position => "1,3,5,7,9",
    }
}

/// One value of a sweep and the method it runs.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepPoint {
    pub value: f64,
    pub method: Method,
}

/// A sweep checked against a model: one method per value, and the reference.
#[derive(Debug, Clone, PartialEq)]
pub struct Sweep {
    pub key: SweepKey,
    pub base: Method,
    pub points: Vec<SweepPoint>,
    /// The base method without ACG: vanilla guidance, the base's prior.
    pub reference: Method,
}

impl Sweep {
    /// The methods of `spec` around `base` (its scale, blocks and prior), every one checked against
    /// the model: a key that does not apply to the base's guidance, blocks out of range and values
    /// that are not self-attention blocks are errors naming the value.
    pub fn new(spec: &SweepSpec, base: &Method, info: &ModelInfo) -> Result<Sweep> {
        let g = &base.guidance;
        let name = spec.key.name();
        let applies = match spec.key {
            SweepKey::Scale => matches!(
                g.kind,
                GuidanceKind::Acg | GuidanceKind::AcgSequential | GuidanceKind::Wng | GuidanceKind::Cfg
            ),
            SweepKey::Layers | SweepKey::Position => g.kind.needs_self_attention_blocks(),
        };
        if !applies {
            let which = match spec.key {
                SweepKey::Scale => "acg, acg-sequential, wng or cfg",
                _ => "acg, acg-sequential or incoherent",
            };
            return Err(bad(format!(
                "--sweep {name} does not apply to `{}`: it sweeps {which} (optionally +selfgad)",
                base.label()
            )));
        }
        g.validate(info)?;
        let sa = &info.self_attention_blocks;
        let last = sa.last().copied().unwrap_or(0);
        let with_blocks = |blocks: Vec<usize>| Method {
            guidance: Guidance { blocks, ..g.clone() },
            prior_beta: base.prior_beta,
        };
        let mut points = Vec::with_capacity(spec.values.len());
        for &v in &spec.values {
            let method = match spec.key {
                SweepKey::Scale => {
                    Method { guidance: Guidance { scale: v as f32, ..g.clone() }, ..base.clone() }
                }
                SweepKey::Layers => {
                    let first = g.blocks[0];
                    let i0 = sa.iter().position(|&b| b == first).expect("validated: a self-attention block");
                    let n = v as usize;
                    if i0 + n > sa.len() {
                        return Err(bad(format!(
                            "--sweep layers: {n} self-attention blocks from block {first} run past the model's last one ({last}): \
                             at most {} from block {first} (start earlier with --blocks)",
                            sa.len() - i0
                        )));
                    }
                    with_blocks(sa[i0..i0 + n].to_vec())
                }
                SweepKey::Position => {
                    let p = v as usize;
                    let n = g.blocks.len();
                    if p >= info.num_blocks {
                        return Err(bad(format!(
                            "--sweep position: block {p} is out of range: the model has {} blocks (0..{})",
                            info.num_blocks,
                            info.num_blocks.saturating_sub(1)
                        )));
                    }
                    let Some(i0) = sa.iter().position(|&b| b == p) else {
                        return Err(bad(format!(
                            "--sweep position: block {p} is not a self-attention block (those are {})",
                            describe_blocks(sa)
                        )));
                    };
                    if i0 + n > sa.len() {
                        return Err(bad(format!(
                            "--sweep position: {n} consecutive self-attention blocks from block {p} run past the model's last one ({last})"
                        )));
                    }
                    with_blocks(sa[i0..i0 + n].to_vec())
                }
            };
            method.guidance.validate(info)?;
            points.push(SweepPoint { value: v, method });
        }
        let reference = Method { guidance: Guidance::vanilla(), prior_beta: base.prior_beta };
        Ok(Sweep { key: spec.key, base: base.clone(), points, reference })
    }

    /// What `evaluate` runs: every point's method in order, then the reference.
    pub fn methods(&self) -> Vec<Method> {
        self.points.iter().map(|p| p.method.clone()).chain(std::iter::once(self.reference.clone())).collect()
    }

    /// A point's value as written in tables and on the axis.
    pub fn value_text(&self, i: usize) -> String {
        match self.key {
            // Scales are parsed as f32: print the f32's shortest form (1.1, not 1.100000023841858).
            SweepKey::Scale => format!("{}", self.points[i].value as f32),
            SweepKey::Layers | SweepKey::Position => format!("{}", self.points[i].value),
        }
    }

    /// The swept method without the swept parameter: `acg [9]` for a scale sweep, `acg s=3` for
    /// the others (with ` + selfgad β=…` when it has the prior).
    pub fn swept_label(&self) -> String {
        let g = &self.base.guidance;
        let prior = self.base.prior_beta.map(|b| format!(" + selfgad β={b}")).unwrap_or_default();
        match self.key {
            SweepKey::Scale => format!("{} {:?}{prior}", g.kind, g.blocks),
            SweepKey::Layers | SweepKey::Position => format!("{} s={}{prior}", g.kind, g.scale),
        }
    }

    /// One line on what is swept around what.
    pub fn describe(&self) -> String {
        let g = &self.base.guidance;
        let prior = match self.base.prior_beta {
            Some(b) => format!(" + selfgad β={b}"),
            None => String::new(),
        };
        match self.key {
            SweepKey::Scale => format!("scale s of {} {:?}{prior} (s = 1 is vanilla)", g.kind, g.blocks),
            SweepKey::Layers => format!(
                "perturbed self-attention blocks of {} s={}{prior}, consecutive from block {}",
                g.kind, g.scale, g.blocks[0]
            ),
            SweepKey::Position => format!(
                "first perturbed self-attention block of {} s={}{prior}, {} block(s)",
                g.kind,
                g.scale,
                g.blocks.len()
            ),
        }
    }
}

/// The sweep's table: per value, success (mean ± std over seeds), ATV, JerkRMS (mean ± std over
/// seeds), latency and failures; the reference last. `results` are [`Sweep::methods`]' in order.
pub fn format_sweep_table(sweep: &Sweep, results: &[MethodResult], opts: &EvalOptions) -> String {
    let mut s = table_header(opts, "value");
    s += &format!("sweep: {}; reference: {}\n", sweep.describe(), sweep.reference.label());
    s += &format!(
        "{:<9} {:<32} {:>14} {:>8} {:>15} {:>9} {:>10}\n",
        sweep.key.name(),
        "method",
        "success %",
        "ATV",
        "JerkRMS",
        "ms/chunk",
        "wrong/tout"
    );
    for (i, r) in results.iter().enumerate() {
        let value = if i < sweep.points.len() { sweep.value_text(i) } else { "ref".into() };
        let (m, sd) = r.success();
        let (jm, jsd) = r.jerk_rms_over_seeds();
        let (w, t) = r.failures();
        s += &format!(
            "{:<9} {:<32} {:>14} {:>8.3} {:>15} {:>9.1} {:>10}\n",
            value,
            r.label(),
            format!("{m:.1} ± {sd:.1}"),
            r.atv(),
            format!("{jm:.1} ± {jsd:.1}"),
            r.latency_ms(),
            format!("{w}/{t}")
        );
    }
    s += METRICS_NOTE;
    s += "JerkRMS here: mean ± std over seeds of each seed's mean.\n";
    s
}
