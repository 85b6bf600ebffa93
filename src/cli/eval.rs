//! `acg eval`: closed-loop rollouts on a simulated task, one table row per method or swept value.

use std::path::{Path, PathBuf};
use std::time::Instant;

use acg::checkpoint::Checkpoint;
use acg::device::DeviceChoice;
use acg::eval::{check_plot_path, EvalOptions, Sweep, SweepKey, SweepSpec};
use acg::sampler::DEFAULT_PRIOR_BETA;
use acg::{Error, Result};

use super::args::{check_prior_beta, DeviceArgs, GuidanceArgs};
use super::{load, model_inputs, print_note, DEFAULT_MODEL};

/// `eval`'s options beyond [`EvalOptions`].
pub(super) struct EvalExtra<'a> {
    pub(super) prior_beta: Option<f32>,
    pub(super) sweep: Option<&'a str>,
    pub(super) plot: Option<&'a Path>,
}

pub(super) fn eval(
    model: Option<&Path>,
    g: &GuidanceArgs,
    dev: &DeviceArgs,
    opts: &EvalOptions,
    extra: &EvalExtra,
) -> Result<()> {
    let dev = dev.parse(DeviceChoice::Auto)?;
    // The sweep's syntax needs no model: check it first.
    let sweep_spec = extra.sweep.map(str::parse::<SweepSpec>).transpose()?;
    let beta = check_prior_beta(extra.prior_beta.unwrap_or(DEFAULT_PRIOR_BETA))?;
    let dir = model.map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from(DEFAULT_MODEL));
    let ck = Checkpoint::open(&dir)?;
    let spec = ck.spec();
    let defaults = if sweep_spec.is_some() { "acg" } else { "vanilla,acg,incoherent" };
    let methods = g.methods(defaults, &spec.info, beta)?;
    if extra.prior_beta.is_some() && methods.iter().all(|m| m.prior_beta.is_none()) {
        return Err(Error::InvalidArgument(
            "--prior-beta applies to the selfgad methods, and --guidance has none (e.g. --guidance acg,acg+selfgad)"
                .into(),
        ));
    }
    let sweep = match &sweep_spec {
        Some(ss) => {
            if methods.len() != 1 {
                return Err(Error::InvalidArgument(format!(
                    "--sweep varies one method, --guidance lists {} (`{}`)",
                    methods.len(),
                    g.guidance.as_deref().unwrap_or_default()
                )));
            }
            if ss.key == SweepKey::Scale && g.scale.is_some() {
                return Err(Error::InvalidArgument(
                    "--scale and --sweep scale both set the scale: give one".into(),
                ));
            }
            Some(Sweep::new(ss, &methods[0], &spec.info)?)
        }
        None => None,
    };
    let methods = sweep.as_ref().map(Sweep::methods).unwrap_or(methods);
    // Everything is checked before the banner: a bad --plot found after a long run would waste it.
    acg::eval::check(&spec, opts, &methods)?;
    if let Some(p) = extra.plot {
        check_plot_path("--plot", p, &model_inputs(&ck))?;
    }
    let (mut policy, note) = load(&mut || ck.load(), &dev)?;
    print_note(note);
    eprintln!("acg eval: {} on {}", dir.display(), policy.device_name());
    let t0 = Instant::now();
    let results = acg::eval::evaluate(&mut policy, opts, &methods, &mut |l| eprintln!("  {l}"))?;
    println!("model {} on {}", dir.display(), policy.device_name());
    match &sweep {
        Some(sw) => print!("{}", acg::eval::sweep::format_sweep_table(sw, &results, opts)),
        None => print!("{}", acg::eval::format_table(&results, opts)),
    }
    if let Some(p) = extra.plot {
        match &sweep {
            Some(sw) => {
                let sub = format!("{} on {}", acg::eval::run_summary(opts), policy.device_name());
                acg::eval::write_sweep_plot(p, sw, &results, &sub)?
            }
            None => acg::eval::write_plot(p, &results, opts.task.press_radius, 0)?,
        }
        println!("figure: {}", p.display());
    }
    eprintln!("acg eval: {:.1} s", t0.elapsed().as_secs_f64());
    Ok(())
}
