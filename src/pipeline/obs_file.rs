//! The OBS-file form of a raw observation, for batches (`acg act --obs OBS.safetensors`; the
//! format is documented in docs/models/vla-inputs.md): one safetensors file holding
//!
//! - `images.NAME`, one per camera given (NAME as in `--image NAME=…`, or the full
//!   `observation.images.NAME`): uint8 `[B, H, W, 3]` (RGB, as a camera or a PNG gives it) or float
//!   (F32, BF16, F16) `[B, 3, H, W]` in [0, 1] (what LeRobot's preprocessor takes);
//! - `images.NAME.padding_mask`, optional, `[B]` of bool, u8, i32 or i64 (SmolVLA: false = that
//!   item has no image from this camera);
//! - `state`, float `[B, state_dim]` in robot units;
//! - the task: the metadata entry `task`, a JSON list of B strings (or one string for every item),
//!   or `--task TEXT` for every item, or the caller's own tokens: `tokens` i64 or i32 `[B, L]`
//!   with `token_mask` `[B, L]` (bool, u8, i32 or i64).
//!
//! Every tensor must agree on B; a tensor of any other name is an error (a misspelt camera
//! would otherwise be silently missing).

use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use super::{CameraFrames, Image, RawObservation, Task};
use crate::error::{escape, Error, Result};
use crate::observation::{float_tensor, mask_tensor, parse};

/// The prefix of a camera's tensor.
pub const IMAGES: &str = "images.";
/// The suffix of a camera's padding mask.
pub const PADDING_MASK: &str = ".padding_mask";

/// Reads an OBS file (see the module docs); `task` is the command line's `--task`, for every item.
pub fn read_obs_file(path: &Path, task: Option<&str>) -> Result<RawObservation<'static>> {
    let bytes = crate::io::read_input(path)?;
    let st = parse(path, &bytes)?;
    let (_, meta) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| Error::checkpoint(path, format!("not a readable safetensors file: {e}")))?;
    let mut names: Vec<String> = st.names().into_iter().map(str::to_string).collect();
    names.sort();
    let mut batch = Batch(None);
    let mut agree = |name: &str, b: usize| batch.agree(path, name, b);
    // Cameras first, their masks after.
    let mut cameras: Vec<CameraFrames<'static>> = Vec::new();
    for name in names.iter().filter(|n| n.starts_with(IMAGES) && !n.ends_with(PADDING_MASK)) {
        let cam = &name[IMAGES.len()..];
        if cam.is_empty() {
            return Err(Error::tensor(path, name, "names no camera (expected images.NAME)"));
        }
        let v = st.tensor(name).expect("listed");
        let shape = v.shape().to_vec();
        let frames: Vec<Image<'static>> = match v.dtype() {
            Dtype::U8 => {
                if shape.len() != 4 || shape[3] != 3 {
                    return Err(Error::tensor(
                        path,
                        name,
                        format!("uint8 images must be [B, H, W, 3] (RGB), found shape {shape:?}"),
                    ));
                }
                let (b, h, w) = (shape[0], shape[1], shape[2]);
                agree(name, b)?;
                let n = h * w * 3;
                (0..b)
                    .map(|i| Image::u8_hwc(v.data()[i * n..(i + 1) * n].to_vec(), h, w, &item(path, name, i)))
                    .collect::<Result<_>>()?
            }
            Dtype::F32 | Dtype::BF16 | Dtype::F16 => {
                let (data, shape) = float_tensor(path, &st, name, 4)?;
                if shape[1] != 3 {
                    return Err(Error::tensor(
                        path,
                        name,
                        format!("float images must be [B, 3, H, W] (RGB) in [0, 1], found shape {shape:?}"),
                    ));
                }
                let (b, h, w) = (shape[0], shape[2], shape[3]);
                agree(name, b)?;
                let n = 3 * h * w;
                (0..b)
                    .map(|i| Image::f32_chw(data[i * n..(i + 1) * n].to_vec(), h, w, &item(path, name, i)))
                    .collect::<Result<_>>()?
            }
            other => {
                return Err(Error::tensor(
                    path,
                    name,
                    format!(
                    "unsupported dtype {other:?} (images are U8 [B, H, W, 3] or F32/BF16/F16 [B, 3, H, W])"
                ),
                ))
            }
        };
        cameras.push(CameraFrames { name: cam.to_string(), frames, padding: None });
    }
    for name in names.iter().filter(|n| n.starts_with(IMAGES) && n.ends_with(PADDING_MASK)) {
        let cam = &name[IMAGES.len()..name.len() - PADDING_MASK.len()];
        let Some(c) = cameras.iter_mut().find(|c| c.name == cam) else {
            return Err(Error::tensor(path, name, format!("no `images.{}` beside it", escape(cam))));
        };
        let b = c.frames.len();
        let v = st.tensor(name).expect("listed");
        if v.shape().len() != 1 {
            return Err(Error::tensor(path, name, format!("must be [B], found shape {:?}", v.shape())));
        }
        let mut m = mask_tensor(path, &st, name, [1, v.shape()[0]], "[B]")?;
        agree(name, m.len())?;
        m.truncate(b);
        c.padding = Some(m);
    }
    let state = match st.tensor("state") {
        Ok(_) => {
            let (s, shape) = float_tensor(path, &st, "state", 2)?;
            agree("state", shape[0])?;
            Some(s)
        }
        Err(_) => None,
    };
    let has = |n: &str| names.iter().any(|x| x == n);
    let meta_task = meta.metadata().as_ref().and_then(|m| m.get("task"));
    let given = [meta_task.is_some(), task.is_some(), has("tokens") || has("token_mask")];
    if given.iter().filter(|&&g| g).count() > 1 {
        return Err(Error::checkpoint(
            path,
            "the task is given more than once: use one of the metadata `task`, --task TEXT, or the tensors tokens + token_mask",
        ));
    }
    let mut one_text = false;
    let task = if let Some(text) = meta_task {
        let list: Vec<String> =
            match serde_json::from_str::<serde_json::Value>(text) {
                Ok(serde_json::Value::String(s)) => {
                    one_text = true;
                    vec![s]
                }
                Ok(serde_json::Value::Array(a)) if a.iter().all(|x| x.is_string()) => {
                    a.into_iter().map(|x| x.as_str().expect("checked").to_string()).collect()
                }
                _ => return Err(Error::checkpoint(
                    path,
                    "metadata `task` must be a JSON list of B strings (or one JSON string for every item)",
                )),
            };
        Task::Text(list)
    } else if let Some(t) = task {
        one_text = true;
        Task::Text(vec![t.to_string()])
    } else if has("tokens") || has("token_mask") {
        let v =
            st.tensor("tokens").map_err(|_| Error::tensor(path, "tokens", "missing beside token_mask"))?;
        let shape = v.shape().to_vec();
        if shape.len() != 2 {
            return Err(Error::tensor(path, "tokens", format!("must be [B, L], found shape {shape:?}")));
        }
        agree("tokens", shape[0])?;
        let ids: Vec<i64> = match v.dtype() {
            Dtype::I64 => {
                v.data().chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().expect("8"))).collect()
            }
            Dtype::I32 => v
                .data()
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().expect("4")) as i64)
                .collect(),
            other => {
                return Err(Error::tensor(
                    path,
                    "tokens",
                    format!("unsupported dtype {other:?} (expected I64 or I32)"),
                ))
            }
        };
        if !has("token_mask") {
            return Err(Error::tensor(path, "token_mask", "missing beside tokens (1 = a real token)"));
        }
        let mask = mask_tensor(path, &st, "token_mask", [shape[0], shape[1]], "B, L of tokens")?;
        Task::Tokens { ids, mask, len: shape[1] }
    } else {
        return Err(Error::checkpoint(
            path,
            "no task: give --task TEXT, the metadata `task` (a JSON list of B strings), or the tensors tokens + token_mask",
        ));
    };
    if let Some(n) = names
        .iter()
        .find(|n| !(n.starts_with(IMAGES) || ["state", "tokens", "token_mask"].contains(&n.as_str())))
    {
        return Err(Error::tensor(
            path,
            n,
            "is not part of an OBS file (images.NAME, images.NAME.padding_mask, state, tokens, token_mask)",
        ));
    }
    if cameras.is_empty() {
        return Err(Error::checkpoint(path, "no camera image: the file needs images.NAME tensors"));
    }
    let batch = match (&task, batch.0) {
        (_, Some((b, _))) => b,
        (Task::Text(t), None) => t.len(),
        _ => 1,
    };
    let mut task = task;
    if let (Task::Text(t), true) = (&mut task, one_text) {
        *t = vec![t[0].clone(); batch];
    }
    if let Task::Text(t) = &task {
        if t.len() != batch {
            return Err(Error::checkpoint(
                path,
                format!("metadata `task` has {} strings for a batch of {batch}", t.len()),
            ));
        }
    }
    Ok(RawObservation { batch, cameras, task, state })
}

/// B as the first tensor had it; every later one must agree.
struct Batch(Option<(usize, String)>);

impl Batch {
    fn agree(&mut self, path: &Path, name: &str, b: usize) -> Result<usize> {
        match &self.0 {
            Some((want, first)) if *want != b => Err(Error::tensor(
                path,
                name,
                format!("has batch {b}, but `{}` has {want}: every tensor is [B, …]", escape(first)),
            )),
            Some((want, _)) => Ok(*want),
            None => {
                self.0 = Some((b, name.to_string()));
                Ok(b)
            }
        }
    }
}

fn item(path: &Path, name: &str, i: usize) -> String {
    format!("{}: tensor `{}` item {i}", crate::error::shown(path), escape(name))
}
