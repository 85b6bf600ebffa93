//! The whole VLA policy (SmolVLA, π0, π0.5) from a LeRobot saved-policy folder: camera images, the
//! task and the state in robot units in, the action chunk in robot units out, as LeRobot 0.4.4's
//! `select_action` path computes it — the folder's preprocessor ([`crate::pipeline`]), the VLM
//! prefix ([`crate::vlm`]), the expert's sampling loop with any guidance ([`crate::sampler`]) and
//! the postprocessor. Every door (the `acg act` command, Python's `Policy.select_action`, C's
//! `acg_policy_select_action`) is this type.
//!
//! Two phases, so that a caller can check everything before touching a device:
//! [`VlaCheckpoint::open`] reads the folder's config, processor files, tokenizer and tensor
//! headers (no weight is read); [`VlaCheckpoint::check`] runs the input pipeline on the host and
//! checks the prefix inputs, the guidance, the steps and the noise against the model;
//! [`VlaCheckpoint::load`] then uploads the weights onto the chosen backend. [`VlaPolicy::open`]
//! does both at once.
//!
//! ```no_run
//! # fn main() -> acg::Result<()> {
//! use acg::pipeline::{CameraFrames, Image, RawObservation, Task};
//! use acg::vla::{VlaOptions, VlaPolicy};
//! let mut policy = VlaPolicy::open("checkpoints/my-smolvla".as_ref(), &VlaOptions::default())?;
//! let top = Image::from_png("top.png".as_ref())?;
//! let obs = RawObservation {
//!     batch: 1,
//!     cameras: vec![CameraFrames { name: "top".into(), frames: vec![top], padding: None }],
//!     task: Task::Text(vec!["pick up the red cube".into()]),
//!     state: Some(vec![0.1, 0.2, 0.3, 0.4, 0.5, 0.6]),
//! };
//! let guidance = policy.resolve_guidance(acg::GuidanceKind::Acg, &Default::default())?;
//! let opts = acg::SampleOptions { guidance, ..Default::default() };
//! let chunk = policy.select_action(&obs, &acg::Noise::Seed(0), &opts)?;
//! // chunk.actions: [1, T, A_out] in robot units; chunk.timings: prefix and loop apart.
//! println!("{} actions, prefix {:.1} ms, loop {:.1} ms", chunk.actions.horizon,
//!          chunk.timings.prefix_ms, chunk.timings.loop_ms);
//! # Ok(()) }
//! ```

use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::checkpoint::Checkpoint;
use crate::device::{AnyPolicy, DeviceOptions};
use crate::error::{Error, Result};
use crate::guidance::{Guidance, GuidanceKind, GuidanceParams};
use crate::models::{ModelInfo, ModelSpec};
use crate::pipeline::{InputPipeline, ModelInputs, Overflow, RawObservation};
use crate::sampler::{check_chunk, Actions, Noise, Request, SampleOptions};
use crate::vlm::{PrefixInputs, PrefixTimings, VlmCheckpoint};

/// How a saved-policy folder is opened.
#[derive(Debug, Clone, Default)]
pub struct VlaOptions {
    /// The backend and its weight precision.
    pub device: DeviceOptions,
    /// The VLM's `tokenizer.json` when the folder has none (its `tokenizer_config.json` is read
    /// beside it); overrides the folder's.
    pub tokenizer: Option<PathBuf>,
    /// A task longer than the tokenizer's `max_length`: refused (the default) or cut as LeRobot.
    pub overflow: Overflow,
}

/// Where one chunk's time went, in milliseconds of wall clock, measured around each phase (each
/// ends with its results on the host, so on a GPU the device time is inside the phase too).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ChunkTimings {
    /// The input pipeline on the host: image resize/pad/scale, tokenisation, normalisation (the
    /// images come decoded), and the checks.
    pub prepare_ms: f64,
    /// The VLM prefix: vision tower, connector, language model → the K/V cache.
    pub prefix_ms: f64,
    /// The expert's sampling: the per-chunk setup (cross-attention K/V, tables) and the Euler
    /// loop with its guidance.
    pub loop_ms: f64,
    /// Unpadding and un-normalising the actions.
    pub post_ms: f64,
    /// The sum of the four.
    pub total_ms: f64,
    /// The prefix's stages (see [`PrefixTimings`]).
    pub prefix_stages: PrefixTimings,
}

/// One chunk: the actions in robot units and where the time went.
#[derive(Debug, Clone)]
pub struct VlaChunk {
    /// `[B, T, A_out]`, A_out = `output_features.action.shape[0]`.
    pub actions: Actions,
    pub timings: ChunkTimings,
}

/// One chunk's inputs after every host-side check: what the VLM prefix and the expert take.
#[derive(Debug, Clone)]
pub struct PreparedChunk {
    pub inputs: ModelInputs,
    /// The steps, draws and rows the chunk will run.
    pub request: Request,
    prepare_ms: f64,
}

impl PreparedChunk {
    /// The prefix pass's view of the inputs.
    pub fn prefix_inputs(&self) -> PrefixInputs<'_> {
        prefix_inputs(&self.inputs)
    }
}

/// The prefix pass's view of the pipeline's output.
pub fn prefix_inputs(x: &ModelInputs) -> PrefixInputs<'_> {
    PrefixInputs {
        batch: x.batch,
        cameras: x.n_cams,
        height: x.height,
        width: x.width,
        images: &x.images,
        image_masks: &x.image_masks,
        lang_len: x.lang_len,
        tokens: &x.tokens,
        token_mask: &x.token_mask,
        state: x.state.as_deref(),
    }
}

/// The request-level checks both phases share: what the end-to-end door cannot take, then the
/// input pipeline, the prefix inputs against the VLM, and the chunk against the expert.
fn check(
    pipeline: &mut InputPipeline,
    info: &ModelInfo,
    vlm_check: &dyn Fn(&PrefixInputs) -> Result<()>,
    obs: &RawObservation,
    noise: &Noise,
    opts: &SampleOptions,
) -> Result<PreparedChunk> {
    let clock = Instant::now();
    if opts.guidance.kind == GuidanceKind::Cfg {
        return Err(Error::Guidance(
            "`cfg` needs an unconditional prompt's prefix, which the end-to-end policy does not build: \
             compute both prefixes and use `acg sample` with an OBS holding prefix_*_uncond"
                .into(),
        ));
    }
    if opts.prior.is_some() {
        return Err(Error::InvalidArgument(
            "a Self-GAD prior is not taken by the end-to-end policy (it lives in the normalised, padded \
             action space): use `acg sample` on the prefix OBS"
                .into(),
        ));
    }
    let inputs = pipeline.prepare(obs)?;
    vlm_check(&prefix_inputs(&inputs))?;
    let request = check_chunk(info, obs.batch, noise, opts)?;
    Ok(PreparedChunk { inputs, request, prepare_ms: clock.elapsed().as_secs_f64() * 1e3 })
}

/// The agreements between the folder's files that the door relies on.
fn check_agreement(pipeline: &InputPipeline, spec: &ModelSpec, dir: &Path) -> Result<()> {
    let info = &spec.info;
    if pipeline.max_action_dim != info.action_dim {
        return Err(Error::Config {
            path: dir.join("config.json"),
            msg: format!(
                "`max_action_dim` {} disagrees with the expert's action width {} (its tensors)",
                pipeline.max_action_dim, info.action_dim
            ),
        });
    }
    Ok(())
}

/// A saved-policy folder opened and validated, its weights not yet read (see the module docs).
pub struct VlaCheckpoint {
    ck: Checkpoint,
    vlm: VlmCheckpoint,
    pipeline: InputPipeline,
    spec: ModelSpec,
    tokenizer: Option<PathBuf>,
}

impl VlaCheckpoint {
    /// Opens `dir` (LeRobot's `save_pretrained` folder of SmolVLA, π0 or π0.5, with the VLM's
    /// tensors): config.json, the expert's and the VLM's tensor headers, the processor files and
    /// their stats, the tokenizer (`tokenizer` overrides the folder's `tokenizer.json`; a missing
    /// one is an error only when a text task is given). Reads no weight.
    pub fn open(dir: &Path, tokenizer: Option<&Path>) -> Result<Self> {
        let ck = Checkpoint::open(dir)?;
        let pipeline = InputPipeline::from_folder(dir, tokenizer)?;
        let vlm = VlmCheckpoint::open(dir, &ck.model, tokenizer)?;
        let spec = ck.spec();
        check_agreement(&pipeline, &spec, dir)?;
        Ok(VlaCheckpoint { ck, vlm, pipeline, spec, tokenizer: tokenizer.map(Path::to_path_buf) })
    }

    /// Every file the policy is read from (for output checks: an output never names one): the
    /// checkpoint's, every other file of the folder (processor files, stats, tokenizer, VLM
    /// config), and a `--tokenizer` override with the `tokenizer_config.json` beside it.
    pub fn read_paths(&self) -> Vec<PathBuf> {
        let mut v = self.ck.read_paths();
        if let Ok(dir) = std::fs::read_dir(&self.ck.dir) {
            v.extend(dir.flatten().map(|e| e.path()).filter(|p| p.is_file()));
        }
        if let Some(t) = &self.tokenizer {
            v.push(t.clone());
            v.push(t.with_file_name("tokenizer_config.json"));
        }
        v.sort();
        v.dedup();
        v
    }

    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    pub fn pipeline(&self) -> &InputPipeline {
        &self.pipeline
    }

    /// The pipeline, e.g. to set its [`Overflow`] rule.
    pub fn pipeline_mut(&mut self) -> &mut InputPipeline {
        &mut self.pipeline
    }

    /// Guidance from a kind and the caller's parameters, with the checkpoint's defaults
    /// ([`Guidance::resolve`]).
    pub fn resolve_guidance(&self, kind: GuidanceKind, params: &GuidanceParams) -> Result<Guidance> {
        Guidance::resolve(kind, params, &self.spec.info)
    }

    /// Every check of a chunk that needs no device: the input pipeline on the host, the prefix
    /// inputs against the VLM, the guidance, steps and noise against the expert.
    pub fn check(
        &mut self,
        obs: &RawObservation,
        noise: &Noise,
        opts: &SampleOptions,
    ) -> Result<PreparedChunk> {
        let vlm = &self.vlm;
        check(&mut self.pipeline, &self.spec.info, &|x| vlm.check(x), obs, noise, opts)
    }

    /// Uploads the expert and the VLM onto the chosen backend.
    pub fn load(self, device: &DeviceOptions) -> Result<VlaPolicy> {
        let ck = &self.ck;
        let (mut policy, note) =
            AnyPolicy::new_with(&mut || ck.load(), device.choice, &device.gpu, &device.cpu)?;
        policy.attach_vlm(self.vlm.load()?)?;
        Ok(VlaPolicy { policy, pipeline: self.pipeline, note, last: None })
    }
}

/// A whole VLA policy on a backend (see the module docs). `Send`: it may move between threads,
/// and is used by one at a time.
pub struct VlaPolicy {
    policy: AnyPolicy,
    pipeline: InputPipeline,
    note: Option<String>,
    last: Option<ChunkTimings>,
}

impl VlaPolicy {
    /// [`VlaCheckpoint::open`] then [`VlaCheckpoint::load`].
    pub fn open(dir: &Path, opts: &VlaOptions) -> Result<Self> {
        let mut ck = VlaCheckpoint::open(dir, opts.tokenizer.as_deref())?;
        ck.pipeline.overflow = opts.overflow;
        ck.load(&opts.device)
    }

    /// With `--device auto`: why the CPU was used, for stderr (None otherwise).
    pub fn device_note(&self) -> Option<&str> {
        self.note.as_deref()
    }

    /// The expert and its VLM on their backend.
    pub fn policy(&self) -> &AnyPolicy {
        &self.policy
    }

    /// The expert and its VLM, e.g. to sample from a prefix OBS of one's own.
    pub fn policy_mut(&mut self) -> &mut AnyPolicy {
        &mut self.policy
    }

    pub fn pipeline(&self) -> &InputPipeline {
        &self.pipeline
    }

    pub fn pipeline_mut(&mut self) -> &mut InputPipeline {
        &mut self.pipeline
    }

    pub fn info(&self) -> &ModelInfo {
        self.policy.info()
    }

    /// T, actions per chunk.
    pub fn horizon(&self) -> usize {
        self.info().horizon
    }

    /// A_out, the action columns returned (`output_features.action.shape[0]`).
    pub fn action_dim(&self) -> usize {
        self.pipeline.action_dim
    }

    /// The width of the noise the sampler draws, `max_action_dim` (NOISE is `[B, T, max_action_dim]`).
    pub fn noise_dim(&self) -> usize {
        self.info().action_dim
    }

    /// Guidance from a kind and the caller's parameters, with the checkpoint's defaults.
    pub fn resolve_guidance(&self, kind: GuidanceKind, params: &GuidanceParams) -> Result<Guidance> {
        Guidance::resolve(kind, params, self.info())
    }

    /// Every check of a chunk that needs no device ([`VlaCheckpoint::check`]).
    pub fn check(
        &mut self,
        obs: &RawObservation,
        noise: &Noise,
        opts: &SampleOptions,
    ) -> Result<PreparedChunk> {
        let vlm = self.policy.vlm().expect("attached when loaded");
        let info = self.policy.info();
        check(&mut self.pipeline, info, &|x| vlm.check(x), obs, noise, opts)
    }

    /// Runs a checked chunk: the VLM prefix, the expert's sampling, the postprocessor.
    pub fn run(&mut self, chunk: &PreparedChunk, noise: &Noise, opts: &SampleOptions) -> Result<VlaChunk> {
        let clock = Instant::now();
        let obs = self.policy.prefix_observation(&chunk.prefix_inputs())?;
        let prefix_ms = clock.elapsed().as_secs_f64() * 1e3;
        let clock = Instant::now();
        let raw = self.policy.sample(&obs, noise, opts)?;
        let loop_ms = clock.elapsed().as_secs_f64() * 1e3;
        drop(obs);
        let clock = Instant::now();
        let data = self.pipeline.postprocess(&raw.data, raw.batch, raw.horizon)?;
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            let per = raw.horizon * self.pipeline.action_dim;
            return Err(Error::InvalidArgument(format!(
                "the actions became non-finite when un-normalised (item {}, step {}, column {}): check the postprocessor's action stats",
                i / per,
                i % per / self.pipeline.action_dim,
                i % self.pipeline.action_dim
            )));
        }
        let post_ms = clock.elapsed().as_secs_f64() * 1e3;
        let actions = Actions { batch: raw.batch, horizon: raw.horizon, dim: self.pipeline.action_dim, data };
        let timings = ChunkTimings {
            prepare_ms: chunk.prepare_ms,
            prefix_ms,
            loop_ms,
            post_ms,
            total_ms: chunk.prepare_ms + prefix_ms + loop_ms + post_ms,
            prefix_stages: self.policy.vlm().and_then(|v| v.last_timings()).unwrap_or_default(),
        };
        self.last = Some(timings);
        Ok(VlaChunk { actions, timings })
    }

    /// [`VlaPolicy::check`] then [`VlaPolicy::run`]: one chunk from a raw observation.
    pub fn select_action(
        &mut self,
        obs: &RawObservation,
        noise: &Noise,
        opts: &SampleOptions,
    ) -> Result<VlaChunk> {
        let chunk = self.check(obs, noise, opts)?;
        self.run(&chunk, noise, opts)
    }

    /// The timings of the last chunk that completed.
    pub fn last_timings(&self) -> Option<ChunkTimings> {
        self.last
    }
}

const _: () = {
    const fn assert_send<T: Send>() {}
    assert_send::<VlaPolicy>();
};
