//! `acg act`: the whole SmolVLA / π0 / π0.5 policy of a LeRobot saved-policy folder on camera
//! images, a task and the state in robot units ([`acg::vla`]), one chunk of actions in robot units
//! written to a safetensors file. Every check (arguments, folder, images, noise, the request
//! against the model, the output path) runs before the weights are read.

use std::path::PathBuf;

use acg::device::DeviceChoice;
use acg::io::check_output;
use acg::observation::{read_noise, write_f32};
use acg::pipeline::obs_file::read_obs_file;
use acg::pipeline::{CameraFrames, Image, Overflow, RawObservation, Task};
use acg::vla::VlaCheckpoint;
use acg::{Error, GuidanceKind, Noise, Result, SampleOptions};

use super::args::{DeviceArgs, GuidanceArgs};
use super::print_note;
use super::sample::describe_guidance;

/// `acg act`'s arguments.
#[derive(clap::Args)]
pub(super) struct ActArgs {
    /// A LeRobot saved-policy folder (SmolVLA, π0, π0.5) with the VLM's tensors, its processor
    /// files and the VLM's tokenizer.json.
    #[arg(long)]
    model: PathBuf,
    /// NAME=FILE.png, one per camera: NAME is the suffix of `observation.images.NAME` in
    /// config.json's input_features; 8-bit RGB PNG. Repeat for each camera.
    #[arg(long = "image", value_name = "NAME=FILE.png")]
    images: Vec<String>,
    /// The task instruction (with --obs: for every item, unless the file holds the tasks).
    #[arg(long, allow_hyphen_values = true)]
    task: Option<String>,
    /// The state in robot units, comma-separated (`observation.state`'s width), e.g. -0.1,0.2,0.3
    #[arg(long, allow_hyphen_values = true, value_name = "V1,V2,…")]
    state: Option<String>,
    /// A batch instead: safetensors with images.NAME (u8 [B,H,W,3] or float [B,3,H,W]), state
    /// [B,state_dim] and the tasks (docs/models/vla-inputs.md).
    #[arg(long, conflicts_with_all = ["images", "state"])]
    obs: Option<PathBuf>,
    /// The VLM's tokenizer.json when the folder has none (tokenizer_config.json is read beside it).
    #[arg(long)]
    tokenizer: Option<PathBuf>,
    /// Cut a task longer than the tokenizer's max_length as LeRobot does (default: refused).
    #[arg(long)]
    truncate_task: bool,
    /// safetensors with `noise` [B,T,max_action_dim] (the draw LeRobot's sample_actions makes).
    #[arg(long, conflicts_with = "seed")]
    noise: Option<PathBuf>,
    /// Seed of the initial noise when no --noise is given [default: 0].
    #[arg(long)]
    seed: Option<u64>,
    /// Euler steps, 1..=10000 (default: the config's num_steps).
    #[arg(long, allow_negative_numbers = true)]
    steps: Option<usize>,
    #[command(flatten)]
    g: GuidanceArgs,
    #[command(flatten)]
    dev: DeviceArgs,
    /// Where to write `actions` f32 [B,T,A_out] in robot units (atomically; never a file read).
    #[arg(long)]
    out: PathBuf,
    /// Print one JSON object (shape, guidance, device, prefix_ms, loop_ms, total_ms, …) instead of
    /// the summary line.
    #[arg(long)]
    json: bool,
}

/// `--state v1,v2,…` as numbers (negative numbers, `nan` and `inf` parse; the pipeline refuses
/// non-finite values naming the position).
fn parse_state(s: &str) -> Result<Vec<f32>> {
    if s.trim().is_empty() {
        return Err(Error::InvalidArgument(
            "--state is empty: give the state's values, comma-separated".into(),
        ));
    }
    s.split(',')
        .enumerate()
        .map(|(i, v)| {
            v.trim().parse::<f32>().map_err(|_| {
                Error::InvalidArgument(format!(
                    "--state: value {i} `{}` is not a number",
                    acg::error::escape(v.trim())
                ))
            })
        })
        .collect()
}

/// `--image NAME=FILE.png` as (NAME, FILE).
fn parse_image(s: &str) -> Result<(String, PathBuf)> {
    match s.split_once('=') {
        Some((name, file)) if !name.is_empty() && !file.is_empty() => {
            Ok((name.to_string(), PathBuf::from(file)))
        }
        _ => Err(Error::InvalidArgument(format!(
            "--image `{}`: expected NAME=FILE.png (NAME: a camera of the policy's input_features)",
            acg::error::escape(s)
        ))),
    }
}

pub(super) fn act(a: &ActArgs) -> Result<()> {
    let dev = a.dev.parse(DeviceChoice::Auto)?;
    // The observation's own form first (no file needed to find these).
    let images: Vec<(String, PathBuf)> = a.images.iter().map(|s| parse_image(s)).collect::<Result<_>>()?;
    let state = a.state.as_deref().map(parse_state).transpose()?;
    if a.obs.is_none() {
        if images.is_empty() {
            return Err(Error::InvalidArgument(
                "no camera image: give --image NAME=FILE.png for each camera (or --obs OBS.safetensors)"
                    .into(),
            ));
        }
        if a.task.is_none() {
            return Err(Error::InvalidArgument("no task: give --task \"TEXT\"".into()));
        }
    }
    let mut ck = VlaCheckpoint::open(&a.model, a.tokenizer.as_deref())?;
    if a.truncate_task {
        ck.pipeline_mut().overflow = Overflow::Truncate;
    }
    let guidance = {
        let mut gs = a.g.build("acg", &ck.spec().info)?;
        if gs.len() != 1 {
            return Err(Error::InvalidArgument(format!(
                "act takes one --guidance kind, found {} (`{}`)",
                gs.len(),
                a.g.guidance.as_deref().unwrap_or_default()
            )));
        }
        gs.remove(0)
    };
    let mut inputs: Vec<(String, PathBuf)> =
        ck.read_paths().into_iter().map(|p| ("a file of the model".to_string(), p)).collect();
    for (name, file) in &images {
        inputs.push((format!("camera `{}`'s image", acg::error::escape(name)), file.clone()));
    }
    if let Some(p) = &a.obs {
        inputs.push(("the observation".into(), p.clone()));
    }
    if let Some(p) = &a.noise {
        inputs.push(("the noise".into(), p.clone()));
    }
    check_output("--out", &a.out, &inputs)?;
    let obs = match &a.obs {
        Some(p) => read_obs_file(p, a.task.as_deref())?,
        None => {
            let cameras = images
                .iter()
                .map(|(name, file)| {
                    let img = Image::from_png(file).map_err(|e| match e {
                        Error::InvalidArgument(m) => {
                            Error::InvalidArgument(format!("camera `{}`: {m}", acg::error::escape(name)))
                        }
                        e => e,
                    })?;
                    Ok(CameraFrames { name: name.clone(), frames: vec![img], padding: None })
                })
                .collect::<Result<Vec<_>>>()?;
            RawObservation {
                batch: 1,
                cameras,
                task: Task::Text(vec![a.task.clone().expect("checked above")]),
                state,
            }
        }
    };
    let (t, m) = (ck.spec().info.horizon, ck.spec().info.action_dim);
    let noise = match &a.noise {
        Some(p) => {
            let (data, shape) = read_noise(p)?;
            let draws = if guidance.kind == GuidanceKind::Ensemble { guidance.n } else { 1 };
            let want = [draws.saturating_mul(obs.batch), t, m];
            if shape != want {
                return Err(Error::tensor(
                    p,
                    "noise",
                    format!(
                        "shape {shape:?} does not fit the observation batch and model: expected [B, T, max_action_dim] = {want:?}"
                    ),
                ));
            }
            Noise::Given(data)
        }
        None => Noise::Seed(a.seed.unwrap_or(0)),
    };
    let opts = SampleOptions { steps: a.steps, guidance, ..Default::default() };
    let prepared = ck.check(&obs, &noise, &opts)?;
    drop(obs);
    let steps = prepared.request.steps;
    let mut policy = ck.load(&dev)?;
    let chunk = policy.run(&prepared, &noise, &opts)?;
    let x = &chunk.actions;
    write_f32(&a.out, "actions", &[x.batch, x.horizon, x.dim], &x.data)?;
    print_note(policy.device_note().map(str::to_string));
    let tm = chunk.timings;
    let device = policy.policy().device_name();
    if a.json {
        println!(
            "{}",
            serde_json::json!({"out": a.out.display().to_string(), "batch": x.batch, "horizon": x.horizon,
                "action_dim": x.dim, "guidance": opts.guidance.kind.name(), "scale": opts.guidance.scale,
                "blocks": opts.guidance.blocks, "steps": steps, "device": device,
                "precision": policy.policy().precision(), "prepare_ms": tm.prepare_ms,
                "prefix_ms": tm.prefix_ms, "loop_ms": tm.loop_ms, "post_ms": tm.post_ms,
                "total_ms": tm.total_ms})
        );
    } else {
        println!(
            "{} chunk(s) [{}, {}, {}] in robot units → {} ({}, {}, {steps} steps on {device}): prefix {:.1} ms + loop {:.1} ms, total {:.1} ms",
            x.batch,
            x.batch,
            x.horizon,
            x.dim,
            a.out.display(),
            opts.guidance.kind,
            describe_guidance(&opts.guidance),
            tm.prefix_ms,
            tm.loop_ms,
            tm.total_ms
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_values() {
        assert_eq!(parse_state("-0.5, 1,2e-3").unwrap(), vec![-0.5, 1.0, 2e-3]);
        assert!(parse_state("nan").unwrap()[0].is_nan());
        assert!(parse_state("1,,2").unwrap_err().to_string().contains("value 1 ``"));
        assert!(parse_state("").is_err());
        assert!(parse_image("top=a.png").is_ok());
        assert!(parse_image("=a.png").is_err() && parse_image("top").is_err());
    }
}
