//! Everything between the user and the VLA networks: LeRobot's input pipeline for SmolVLA, π0 and
//! π0.5 (camera images, the task string, the state) and its output step (the actions in robot
//! units), reproduced on the host from a saved-policy folder.
//!
//! [`InputPipeline::from_folder`] reads what LeRobot's `select_action` path reads besides the
//! weights: `config.json` (the cameras in the order of `input_features`, the image size, the empty
//! cameras, the state and action features), the saved processor pipelines
//! (`policy_preprocessor.json`, `policy_postprocessor.json` and their stats; [`processor`]) and the
//! VLM's tokenizer (`tokenizer.json` + `tokenizer_config.json`, in the folder or given; [`tokenize`]).
//! [`InputPipeline::prepare`] turns a [`RawObservation`] into [`ModelInputs`] — exactly the
//! tensors LeRobot's `sample_actions` receives after its preprocessor and the policy's own
//! `prepare_images` / `_preprocess_images` / `prepare_state` — and
//! [`InputPipeline::postprocess`] turns the sampler's `[B, T, max_action_dim]` chunk into the
//! `[B, T, A_out]` actions of the postprocessor (the first `output_features.action.shape[0]`
//! columns, un-normalised).
//!
//! The steps run in the saved order, so π0.5's state prompt sees the normalised state (its
//! normalizer precedes it) and SmolVLA's newline is appended before tokenising.

pub mod cameras;
pub mod image;
pub mod obs_file;
pub mod processor;
pub mod tokenize;

use std::path::{Path, PathBuf};

use serde::Deserialize;
use serde_json::Value;

use crate::error::{escape, Error, Result};
use crate::models::expert::ExpertKind;
pub use cameras::{Camera, CameraSet, PreparedImages};
pub use image::{Fit, Image, Pixels};
use processor::{FeatureType, Normalizer, PreStep, Processors};
pub use tokenize::{Padding, TaskTokenizer, TokenizeOptions, Tokens};

/// The prefix of a camera's key in `input_features`.
pub const IMAGE_KEY_PREFIX: &str = "observation.images.";
/// The state's key.
pub const STATE_KEY: &str = "observation.state";
/// The action's key in `output_features` and the stats.
pub const ACTION_KEY: &str = "action";
/// The tokenizer file looked for in the policy folder.
pub const TOKENIZER_FILE: &str = "tokenizer.json";
/// The longest token sequence accepted from a caller that tokenises itself.
pub const MAX_TOKENS: usize = 16_384;
/// The most cameras a policy may have.
pub const MAX_CAMERAS: usize = 64;

/// One camera's frames for a batch.
#[derive(Debug, Clone)]
pub struct CameraFrames<'a> {
    /// The camera's NAME (`observation.images.NAME`), or its full key.
    pub name: String,
    /// One frame per batch item.
    pub frames: Vec<Image<'a>>,
    /// SmolVLA's `observation.images.NAME_padding_mask` `[B]` (false: the item has no image from
    /// this camera); `None` = every item has one.
    pub padding: Option<Vec<bool>>,
}

/// The task of each item: text (tokenised here) or the caller's own token ids and mask.
#[derive(Debug, Clone)]
pub enum Task {
    Text(Vec<String>),
    Tokens { ids: Vec<i64>, mask: Vec<bool>, len: usize },
}

/// One chunk's observation as the user has it.
#[derive(Debug, Clone)]
pub struct RawObservation<'a> {
    pub batch: usize,
    pub cameras: Vec<CameraFrames<'a>>,
    pub task: Task,
    /// `[B, state_dim]` in robot units (state_dim = `input_features["observation.state"].shape[0]`).
    pub state: Option<Vec<f32>>,
}

/// What the VLM prefix and the expert take, as LeRobot's `sample_actions` receives it.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelInputs {
    pub batch: usize,
    /// `[B, n_cams, 3, H, W]`: resized, padded and scaled to [−1, 1] (π0's padding at −3).
    pub images: Vec<f32>,
    /// `[B, n_cams]`: false for an empty camera.
    pub image_masks: Vec<bool>,
    pub n_cams: usize,
    pub height: usize,
    pub width: usize,
    /// The camera keys in the order of `images` (`None` for an empty camera).
    pub cameras: Vec<Option<String>>,
    /// `[B, L]` token ids and mask.
    pub tokens: Vec<i64>,
    pub token_mask: Vec<bool>,
    pub lang_len: usize,
    /// `[B, max_state_dim]`, normalised and zero-padded: SmolVLA's `state_proj` token and π0's
    /// expert state; `None` for π0.5 (its state is in the tokens).
    pub state: Option<Vec<f32>>,
    pub max_state_dim: usize,
}

/// How the pipeline treats a task longer than the tokenizer's `max_length`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Overflow {
    /// An error naming the item and both lengths (the doors' default: truncation silently drops
    /// the end of the instruction, and SmolVLA's / π0's newline).
    #[default]
    Refuse,
    /// Cut it as LeRobot does (`truncation=True`).
    Truncate,
}

/// The saved-policy folder's input and output pipeline (see the module docs).
pub struct InputPipeline {
    pub family: ExpertKind,
    /// The cameras (in `input_features` order) and the image preparation.
    pub camera_set: CameraSet,
    /// `observation.state`'s width, if the config has a state feature.
    pub state_dim: Option<usize>,
    pub max_state_dim: usize,
    pub max_action_dim: usize,
    /// `output_features.action.shape[0]`: the columns returned.
    pub action_dim: usize,
    pub processors: Processors,
    tokenizer: std::result::Result<TaskTokenizer, (PathBuf, String)>,
    pub overflow: Overflow,
    pub folder: PathBuf,
}

impl std::fmt::Debug for InputPipeline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("InputPipeline")
            .field("family", &self.family)
            .field("cameras", &self.camera_set.cameras)
            .field("folder", &self.folder)
            .finish()
    }
}

/// `input_features` / `output_features` in document order (the camera order of LeRobot's
/// `config.image_features`).
struct Ordered(Vec<(String, Value)>);

impl<'de> Deserialize<'de> for Ordered {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Ordered;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an object")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut m: A,
            ) -> std::result::Result<Ordered, A::Error> {
                let mut v = Vec::new();
                while let Some((k, x)) = m.next_entry::<String, Value>()? {
                    v.push((k, x));
                }
                Ok(Ordered(v))
            }
            fn visit_unit<E>(self) -> std::result::Result<Ordered, E> {
                Ok(Ordered(Vec::new()))
            }
        }
        d.deserialize_any(V)
    }
}

#[derive(Deserialize)]
struct FeatureOrder {
    #[serde(default)]
    input_features: Option<Ordered>,
}

fn usize_field(root: &Value, key: &str, default: usize, err: &dyn Fn(String) -> Error) -> Result<usize> {
    match root.get(key) {
        None | Some(Value::Null) => Ok(default),
        Some(v) => v.as_u64().map(|v| v as usize).ok_or_else(|| err(format!("`{key}` is not a size"))),
    }
}

fn pair_field(root: &Value, key: &str, err: &dyn Fn(String) -> Error) -> Result<Option<(usize, usize)>> {
    match root.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(v) => {
            let a = v.as_array().filter(|a| a.len() == 2);
            let p = a.and_then(|a| Some((a[0].as_u64()? as usize, a[1].as_u64()? as usize)));
            match p {
                Some((x, y))
                    if x > 0 && y > 0 && x <= image::MAX_IMAGE_SIDE && y <= image::MAX_IMAGE_SIDE =>
                {
                    Ok(Some((x, y)))
                }
                _ => Err(err(format!("`{key}` must be two positive sizes ≤ {}", image::MAX_IMAGE_SIDE))),
            }
        }
    }
}

impl InputPipeline {
    /// Reads a saved-policy folder's pipeline; `tokenizer` overrides the folder's `tokenizer.json`
    /// (its `tokenizer_config.json` is read beside it). A missing tokenizer is an error only when
    /// a text task is given ([`InputPipeline::require_tokenizer`]).
    pub fn from_folder(folder: &Path, tokenizer: Option<&Path>) -> Result<Self> {
        let cfg_path = folder.join("config.json");
        let text = crate::io::read_text(&cfg_path, crate::io::MAX_JSON_BYTES)?;
        let root: Value = serde_json::from_str(&text)
            .map_err(|e| Error::Config { path: cfg_path.clone(), msg: format!("unreadable JSON: {e}") })?;
        let err = |msg: String| Error::Config { path: cfg_path.clone(), msg };
        let family = match root.get("type").and_then(Value::as_str) {
            Some("smolvla") => ExpertKind::SmolVla,
            Some("pi0") => ExpertKind::Pi0,
            Some("pi05") => ExpertKind::Pi05,
            other => {
                return Err(err(format!(
                    "`type` {}: the input pipeline is LeRobot's SmolVLA / π0 / π0.5 (smolvla, pi0, pi05)",
                    other.map(|t| format!("\"{}\"", escape(t))).unwrap_or_else(|| "absent".into())
                )))
            }
        };
        let order: FeatureOrder =
            serde_json::from_str(&text).map_err(|e| err(format!("`input_features`: {e}")))?;
        let inputs = order.input_features.map(|o| o.0).unwrap_or_default();
        let mut cameras = Vec::new();
        let mut state_dim = None;
        for (key, f) in &inputs {
            let kind = f.get("type").and_then(Value::as_str);
            let shape: Option<Vec<usize>> = f
                .get("shape")
                .and_then(Value::as_array)
                .and_then(|a| a.iter().map(|d| d.as_u64().map(|d| d as usize)).collect());
            match kind {
                Some("VISUAL") => cameras.push(Camera::from_key(key)),
                Some("STATE") if key == STATE_KEY => {
                    let s = shape.filter(|s| s.len() == 1).ok_or_else(|| {
                        err(format!("`input_features.{STATE_KEY}.shape` must be [state_dim]"))
                    })?;
                    state_dim = Some(s[0]);
                }
                _ => {}
            }
        }
        if cameras.is_empty() {
            return Err(err(
                "`input_features` has no VISUAL feature: the VLM needs at least one camera".into()
            ));
        }
        if cameras.len() > MAX_CAMERAS {
            return Err(err(format!(
                "`input_features` has {} cameras, more than {MAX_CAMERAS}",
                cameras.len()
            )));
        }
        let e: &dyn Fn(String) -> Error = &err;
        let max_state_dim = usize_field(&root, "max_state_dim", 32, e)?;
        let max_action_dim = usize_field(&root, "max_action_dim", 32, e)?;
        let action_dim = root
            .pointer("/output_features/action/shape")
            .and_then(Value::as_array)
            .filter(|a| a.len() == 1)
            .and_then(|a| a[0].as_u64())
            .map(|v| v as usize)
            .ok_or_else(|| err("`output_features.action.shape` must be [action_dim]: the postprocessor returns those columns".into()))?;
        if action_dim == 0 || action_dim > max_action_dim {
            return Err(err(format!(
                "`output_features.action.shape[0]` = {action_dim} must be in 1..=max_action_dim ({max_action_dim})"
            )));
        }
        if let Some(s) = state_dim {
            if s > max_state_dim && family != ExpertKind::Pi05 {
                return Err(err(format!(
                    "`observation.state` has {s} values, more than max_state_dim {max_state_dim}: LeRobot's pad_vector cannot fit it"
                )));
            }
        }
        let (fit, empty_cameras) = match family {
            ExpertKind::SmolVla => {
                if root.get("adapt_to_pi_aloha").and_then(Value::as_bool) == Some(true) {
                    return Err(err("`adapt_to_pi_aloha` is true: the Aloha joint/gripper conversion is not implemented by the engine".into()));
                }
                let fit = match pair_field(&root, "resize_imgs_with_padding", e)? {
                    Some((w, h)) => Fit::SmolVla { height: h, width: w },
                    None if root.get("resize_imgs_with_padding").is_some() => Fit::SmolVlaAsIs,
                    None => Fit::SmolVla { height: 512, width: 512 },
                };
                (fit, usize_field(&root, "empty_cameras", 0, e)?)
            }
            _ => {
                let (h, w) = pair_field(&root, "image_resolution", e)?.unwrap_or((224, 224));
                (Fit::Pi0 { height: h, width: w }, 0)
            }
        };
        let processors = Processors::from_folder(folder)?;
        let tok_path = tokenizer.map(Path::to_path_buf).unwrap_or_else(|| folder.join(TOKENIZER_FILE));
        let tokenizer = if crate::io::exists(&tok_path) || tokenizer.is_some() {
            Ok(TaskTokenizer::from_file(&tok_path)?)
        } else {
            Err((tok_path, "absent".to_string()))
        };
        let p = InputPipeline {
            family,
            camera_set: CameraSet { family, cameras, fit, empty_cameras },
            state_dim,
            max_state_dim,
            max_action_dim,
            action_dim,
            processors,
            tokenizer,
            overflow: Overflow::Refuse,
            folder: folder.to_path_buf(),
        };
        p.check_processors()?;
        Ok(p)
    }

    /// The tokenizer, or the error naming where it was looked for.
    pub fn require_tokenizer(&self) -> Result<&TaskTokenizer> {
        self.tokenizer.as_ref().map_err(|(p, why)| {
            Error::checkpoint(
                p,
                format!(
                    "{why}: the VLM's tokenizer is needed to tokenise the task — put the VLM's tokenizer.json and tokenizer_config.json{} in the policy folder, pass --tokenizer FILE, or give token ids",
                    self.processors
                        .tokenizer_step()
                        .and_then(|t| t.tokenizer_name.as_deref())
                        .map(|n| format!(" (from {})", escape(n)))
                        .unwrap_or_default()
                ),
            )
        })
    }

    /// Cross-checks the processor files against config.json: every stat a step will read exists.
    fn check_processors(&self) -> Result<()> {
        let pre = &self.processors;
        if pre.tokenizer_step().is_none() {
            return Err(Error::Config {
                path: pre.pre_file.clone(),
                msg: "no `tokenizer_processor` step: the policy's preprocessor tokenises the task".into(),
            });
        }
        if self.family == ExpertKind::Pi05
            && !pre.pre.iter().any(|s| matches!(s, PreStep::Pi05StatePrompt { .. }))
        {
            return Err(Error::Config {
                path: pre.pre_file.clone(),
                msg: "no `pi05_prepare_state_tokenizer_processor_step`: π0.5's preprocessor writes the state into the prompt".into(),
            });
        }
        for step in &pre.pre {
            if let PreStep::Normalizer(n) = step {
                if let Some(d) = self.state_dim {
                    if n.touches(STATE_KEY) {
                        n.check(STATE_KEY, FeatureType::State, &[1, d])?;
                    }
                }
            }
        }
        let un = pre.unnormalizer.as_ref().ok_or_else(|| Error::Config {
            path: pre.post_file.clone(),
            msg: "no `unnormalizer_processor` step: the actions could not be returned in robot units".into(),
        })?;
        // LeRobot's _normalize_action: the ACTION mode of norm_map and the `action` stats, whatever
        // the step's features say.
        un.check(ACTION_KEY, FeatureType::Action, &[1, 1, self.action_dim])?;
        Ok(())
    }

    /// A user's camera NAME (or full key) as the policy's key, after the preprocessor's rename map.
    fn renamed_key(&self, name: &str) -> String {
        let mut key = if name.starts_with(IMAGE_KEY_PREFIX) {
            name.to_string()
        } else {
            format!("{IMAGE_KEY_PREFIX}{name}")
        };
        for step in &self.processors.pre {
            if let PreStep::Rename(map) = step {
                if let Some((_, to)) = map.iter().find(|(from, _)| *from == key) {
                    key = to.clone();
                }
            }
        }
        key
    }

    /// The tokenizer step's options with the pipeline's overflow rule.
    fn tokenize_options(&self) -> TokenizeOptions {
        let t = self.processors.tokenizer_step().expect("checked when loading");
        TokenizeOptions {
            max_length: t.max_length,
            padding: t.padding,
            pad_left: t.pad_left,
            truncation: t.truncation,
        }
    }

    /// `tokenizer_max_length` as the saved tokenizer step has it.
    pub fn max_length(&self) -> usize {
        self.tokenize_options().max_length
    }

    /// LeRobot's preprocessor and the policy's input preparation (see the module docs). Nothing of
    /// the observation is modified; every problem is one error naming the camera, item or tensor.
    pub fn prepare(&mut self, obs: &RawObservation) -> Result<ModelInputs> {
        let b = obs.batch;
        if b == 0 || b > crate::sampler::MAX_BATCH {
            return Err(Error::InvalidArgument(format!(
                "batch of {b} observations: must be 1..={}",
                crate::sampler::MAX_BATCH
            )));
        }
        // ---- images, in the policy's camera order (normalised first where the policy does).
        let norms: Vec<&Normalizer> = self
            .processors
            .pre
            .iter()
            .filter_map(|s| if let PreStep::Normalizer(n) = s { Some(n) } else { None })
            .collect();
        let normalize = |cam: &Camera, chw: &mut [f32], h: usize, w: usize| -> Result<()> {
            for n in &norms {
                if n.touches(&cam.key) {
                    n.apply(&cam.key, FeatureType::Visual, chw, &[1, 3, h, w], false)?;
                }
            }
            Ok(())
        };
        let renamed: Vec<(String, &CameraFrames)> =
            obs.cameras.iter().map(|cf| (self.renamed_key(&cf.name), cf)).collect();
        let imgs = self.camera_set.prepare(b, &renamed, &normalize)?;
        // ---- state: checked, then carried through the steps.
        let mut state = match (&obs.state, self.state_dim) {
            (Some(s), Some(d)) => {
                if s.len() != b * d {
                    return Err(Error::InvalidArgument(format!(
                        "state: {} values for a batch of {b} × {d} (`observation.state` has {d})",
                        s.len()
                    )));
                }
                if let Some(i) = s.iter().position(|v| !v.is_finite()) {
                    return Err(Error::InvalidArgument(format!(
                        "state: value {} of item {} is {}, not finite",
                        i % d,
                        i / d,
                        s[i]
                    )));
                }
                Some(s.clone())
            }
            (Some(_), None) => {
                return Err(Error::InvalidArgument(
                    "state: given, but config.json has no `observation.state` feature".into(),
                ))
            }
            (None, _) if matches!(obs.task, Task::Tokens { .. }) && self.family == ExpertKind::Pi05 => None,
            (None, _) => {
                return Err(Error::InvalidArgument(format!(
                    "state: missing: {} needs `observation.state` ({} values per item)",
                    self.family.name(),
                    self.state_dim.map_or("?".into(), |d| d.to_string())
                )))
            }
        };
        if self.family == ExpertKind::Pi05 && state.is_some() && matches!(obs.task, Task::Tokens { .. }) {
            return Err(Error::InvalidArgument(
                "state: π0.5 takes its state inside the prompt: give a task string with the state, or token ids that already hold the state prompt, not both".into(),
            ));
        }
        let d = self.state_dim.unwrap_or(0);

        // ---- the preprocessor's steps, in their saved order.
        let mut texts: Option<Vec<String>> = match &obs.task {
            Task::Text(t) => {
                if t.len() != b {
                    return Err(Error::InvalidArgument(format!(
                        "task: {} strings for a batch of {b}",
                        t.len()
                    )));
                }
                Some(t.clone())
            }
            Task::Tokens { .. } => None,
        };
        let mut tokens: Option<Tokens> = None;
        let mut prompt_note = "";
        for step in self.processors.pre.clone() {
            match step {
                PreStep::Rename(_) => {}
                PreStep::NewLine => {
                    if let Some(t) = texts.as_mut() {
                        t.iter_mut().for_each(|s| *s = tokenize::with_newline(s));
                    }
                }
                PreStep::Normalizer(n) => {
                    if let Some(s) = state.as_mut() {
                        if n.touches(STATE_KEY) {
                            n.apply(STATE_KEY, FeatureType::State, s, &[b, d], false)?;
                        }
                    }
                }
                PreStep::Pi05StatePrompt { max_state_dim } => {
                    if let (Some(t), Some(s)) = (texts.as_mut(), state.as_ref()) {
                        let width = d.max(max_state_dim);
                        for (item, task) in t.iter_mut().enumerate() {
                            let mut row = s[item * d..(item + 1) * d].to_vec();
                            row.resize(width, 0.0);
                            *task = tokenize::pi05_prompt(task, &row);
                        }
                        prompt_note = " (the π0.5 prompt: the task and the binned state)";
                    }
                }
                PreStep::Tokenizer(_) => {
                    if let Some(t) = texts.as_ref() {
                        let opts = self.tokenize_options();
                        let overflow = self.overflow;
                        self.require_tokenizer()?;
                        let tok = self.tokenizer.as_mut().expect("required above");
                        let out = tok.encode(t, &opts)?;
                        if overflow == Overflow::Refuse {
                            if let Some(item) = out.truncated.iter().position(|&x| x) {
                                let n = tok.count(&t[item])?;
                                let nl = if matches!(self.family, ExpertKind::SmolVla | ExpertKind::Pi0) {
                                    " with the newline the policy appends"
                                } else {
                                    ""
                                };
                                return Err(Error::InvalidArgument(format!(
                                    "task{}: {n} tokens{nl}{prompt_note}, more than the tokenizer's max_length {}: LeRobot would cut it to its first {} tokens, dropping the end of the instruction — shorten it, or allow truncation (--truncate-task) to get LeRobot's result",
                                    if b == 1 { String::new() } else { format!(" of item {item}") },
                                    opts.max_length,
                                    opts.max_length
                                )));
                            }
                        }
                        tokens = Some(out);
                    }
                }
            }
        }
        let tokens = match (&obs.task, tokens) {
            (_, Some(t)) => t,
            (Task::Tokens { ids, mask, len }, None) => {
                let len = *len;
                if len > MAX_TOKENS || ids.len() != b * len || mask.len() != b * len {
                    return Err(Error::InvalidArgument(format!(
                        "tokens: ids ({}) and mask ({}) must both be [B = {b}, L] with L ≤ {MAX_TOKENS} (L = {len})",
                        ids.len(),
                        mask.len()
                    )));
                }
                let vocab = self.tokenizer.as_ref().ok().map(|t| t.vocab_size());
                if let Some(i) = ids.iter().position(|&x| x < 0 || vocab.is_some_and(|v| x as usize >= v)) {
                    return Err(Error::InvalidArgument(format!(
                        "tokens: id {} at item {}, position {} is outside the vocabulary (0..{})",
                        ids[i],
                        i / len.max(1),
                        i % len.max(1),
                        vocab.map_or("?".into(), |v| v.to_string())
                    )));
                }
                Tokens { batch: b, len, ids: ids.clone(), mask: mask.clone(), truncated: vec![false; b] }
            }
            (Task::Text(_), None) => unreachable!("the tokenizer step is checked when loading"),
        };

        // ---- the policy's prepare_state: zero-padded to max_state_dim (π0.5: in the prompt).
        let state = match (self.family, state) {
            (ExpertKind::Pi05, _) | (_, None) => None,
            (_, Some(s)) => {
                let m = self.max_state_dim;
                let mut out = vec![0f32; b * m];
                for item in 0..b {
                    out[item * m..item * m + d].copy_from_slice(&s[item * d..(item + 1) * d]);
                }
                Some(out)
            }
        };
        Ok(ModelInputs {
            batch: b,
            images: imgs.images,
            image_masks: imgs.masks,
            n_cams: imgs.n_cams,
            height: imgs.height,
            width: imgs.width,
            cameras: imgs.order,
            lang_len: tokens.len,
            tokens: tokens.ids,
            token_mask: tokens.mask,
            state,
            max_state_dim: self.max_state_dim,
        })
    }

    /// The postprocessor on the sampler's chunk `[B, T, max_action_dim]`: the first `action_dim`
    /// columns (the policy's unpadding), un-normalised → `[B, T, action_dim]` in robot units.
    pub fn postprocess(&self, actions: &[f32], batch: usize, horizon: usize) -> Result<Vec<f32>> {
        let (a, m) = (self.action_dim, self.max_action_dim);
        if actions.len() != batch * horizon * m {
            return Err(Error::InvalidArgument(format!(
                "actions: {} values for [B = {batch}, T = {horizon}, max_action_dim = {m}]",
                actions.len()
            )));
        }
        let mut out: Vec<f32> = actions.chunks_exact(m).flat_map(|row| row[..a].iter().copied()).collect();
        let un = self.processors.unnormalizer.as_ref().expect("checked when loading");
        un.apply(ACTION_KEY, FeatureType::Action, &mut out, &[batch, horizon, a], true)?;
        Ok(out)
    }
}
