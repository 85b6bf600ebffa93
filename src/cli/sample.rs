//! `acg sample`: one action chunk per observation, written to a safetensors file.

use std::path::Path;
use std::time::Instant;

use acg::checkpoint::Checkpoint;
use acg::device::DeviceChoice;
use acg::io::check_output;
use acg::metrics::{atv, jerk_rms};
use acg::observation::{read_noise, read_prior, write_f32};
use acg::sampler::{check_request, Prior, DEFAULT_PRIOR_BETA};
use acg::{Error, Guidance, GuidanceKind, Noise, Observation, Result, SampleOptions};

use super::args::{check_prior_beta, DeviceArgs, GuidanceArgs, PriorArgs};
use super::{load, model_inputs, print_note};

#[allow(clippy::too_many_arguments)]
pub(super) fn sample(
    model: &Path,
    input: &Path,
    out: &Path,
    noise: Option<&Path>,
    seed: Option<u64>,
    steps: Option<usize>,
    g: &GuidanceArgs,
    pa: &PriorArgs,
    dev: &DeviceArgs,
    dt: f64,
) -> Result<()> {
    if !(dt.is_finite() && dt > 0.0) {
        return Err(Error::InvalidArgument(format!("--dt must be a positive number of seconds, found {dt}")));
    }
    if pa.prior.is_none() {
        for (flag, given) in
            [("--prior-offset", pa.prior_offset.is_some()), ("--prior-beta", pa.prior_beta.is_some())]
        {
            if given {
                return Err(Error::InvalidArgument(format!(
                    "{flag} needs --prior PRIOR.safetensors (Self-GAD's previous chunk)"
                )));
            }
        }
    }
    let beta = check_prior_beta(pa.prior_beta.unwrap_or(DEFAULT_PRIOR_BETA))?;
    let dev = dev.parse(DeviceChoice::Auto)?;
    // Everything checkable against the config is checked before a device is touched.
    let ck = Checkpoint::open(model)?;
    let spec = ck.spec();
    let mut gs = g.build("acg", &spec.info)?;
    if gs.len() != 1 {
        return Err(Error::InvalidArgument(format!(
            "sample takes one --guidance kind, found {} (`{}`)",
            gs.len(),
            g.guidance.as_deref().unwrap_or_default()
        )));
    }
    let guidance = gs.remove(0);
    let mut inputs = model_inputs(&ck);
    inputs.push(("the observation".into(), input.to_path_buf()));
    if let Some(p) = noise {
        inputs.push(("the noise".into(), p.to_path_buf()));
    }
    if let Some(p) = &pa.prior {
        inputs.push(("the prior".into(), p.clone()));
    }
    let (t, a) = (spec.info.horizon, spec.info.action_dim);
    let offset = pa.prior_offset.unwrap_or(t / 2);
    if pa.prior.is_some() && offset >= t {
        return Err(Error::InvalidArgument(format!(
            "--prior-offset must be below the model's horizon T = {t} (0 ≤ h < T), found {offset}"
        )));
    }
    check_output("--out", out, &inputs)?;
    let obs = Observation::from_file(input)?;
    // cfg's unconditional inputs under another guidance would be read by nothing: refuse them rather
    // than ignore them (the user meant some guidance to use them).
    if guidance.kind != GuidanceKind::Cfg {
        let given = match (&obs.vl_uncond, &obs.prefix_uncond) {
            (Some(_), _) => Some("vl_embeds_uncond"),
            (_, Some(_)) => Some("prefix_keys_uncond / prefix_values_uncond / prefix_mask_uncond"),
            _ => None,
        };
        if let Some(names) = given {
            return Err(Error::Guidance(format!(
                "{} has {names}, cfg's unconditional input, which `{}` does not read: pass --guidance cfg, \
                 or an observation without them",
                acg::error::shown(input),
                guidance.kind
            )));
        }
    }
    let prior = match &pa.prior {
        Some(p) => {
            let (actions, shape) = read_prior(p)?;
            let want = [obs.batch, t, a];
            if shape != want {
                return Err(Error::tensor(
                    p,
                    "prior",
                    format!(
                        "shape {shape:?} does not fit the observation batch and model: expected [B, T, A] = {want:?}"
                    ),
                ));
            }
            Some(Prior { actions, offset, beta })
        }
        None => None,
    };
    let noise = match noise {
        Some(p) => {
            let (data, shape) = read_noise(p)?;
            let draws = if guidance.kind == GuidanceKind::Ensemble { guidance.n } else { 1 };
            let want = [draws.saturating_mul(obs.batch), spec.info.horizon, spec.info.action_dim];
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
    let opts = SampleOptions { steps, guidance, prior, ..Default::default() };
    check_request(&spec, &obs, &noise, &opts)?;
    let (mut policy, note) = load(&mut || ck.load(), &dev)?;
    let t0 = Instant::now();
    let actions = policy.sample(&obs, &noise, &opts)?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let mut lines = Vec::with_capacity(actions.batch);
    for b in 0..actions.batch {
        let c = actions.item(b);
        lines.push(format!(
            "  item {b}: ATV {:.5}  JerkRMS {:.5}  (dt = {dt} s)",
            atv(c, actions.dim, dt)?,
            jerk_rms(c, actions.dim, dt)?
        ));
    }
    write_f32(out, "actions", &[actions.batch, actions.horizon, actions.dim], &actions.data)?;
    print_note(note);
    let with_prior = match &opts.prior {
        Some(p) => format!(", Self-GAD prior h = {}, β = {}", p.offset, p.beta),
        None => String::new(),
    };
    println!(
        "{} chunk(s) [{}, {}, {}] → {} ({}, {}{with_prior}, {} steps, {ms:.1} ms on {})",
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
    for l in lines {
        println!("{l}");
    }
    Ok(())
}

pub(super) fn describe_guidance(g: &Guidance) -> String {
    match g.kind {
        GuidanceKind::Vanilla => "no guidance".into(),
        GuidanceKind::Incoherent => format!("identity attention in blocks {:?}", g.blocks),
        GuidanceKind::Ensemble => format!("n = {}", g.n),
        GuidanceKind::Cfg => format!("s = {}", g.scale),
        GuidanceKind::SmoothAction => format!("σ = {}", g.sigma),
        GuidanceKind::SmoothFeature => format!("σ = {}, blocks {:?}", g.sigma, g.blocks),
        GuidanceKind::Wng => format!("s = {}, σ = {}, blocks {:?}", g.scale, g.sigma, g.blocks),
        GuidanceKind::Acg | GuidanceKind::AcgSequential => format!("s = {}, blocks {:?}", g.scale, g.blocks),
    }
}
