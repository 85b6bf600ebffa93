//! Observations (what the backbone hands the action head), noise and action chunks, and their
//! safetensors files as the CLI reads and writes them.
//!
//! An [`Observation`] holds every family's inputs; a family reads the fields it needs and its
//! [`crate::models::ModelSpec::check_observation`] says clearly when one is missing or does not fit.
//! [`Observation::validate`] checks what needs no model: finiteness and mask shapes.

use std::collections::HashMap;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use crate::error::{Error, Result};

/// A batch of B observations.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    pub batch: usize,
    pub vl_tokens: usize,
    pub vl_width: usize,
    /// `[B, S, vl_width]` row-major.
    pub vl_embeds: Vec<f32>,
    pub state_dim: usize,
    /// `[B, state_dim]`; zero-padded to the model's `max_state_dim` at sampling.
    pub state: Vec<f32>,
    /// `[B]`.
    pub embodiment_id: Vec<i64>,
    /// Optional `vl_embeds_uncond` `[B, S', vl_width]` for classifier-free guidance: the backbone's
    /// tokens for an empty instruction. `(data, S')`.
    pub vl_uncond: Option<(Vec<f32>, usize)>,
    /// Optional `vl_attention_mask` `[B, S]`: which VL tokens are real (false: padding).
    pub vl_attention_mask: Option<Vec<bool>>,
    /// Optional `image_mask` `[B, S]`: which VL tokens are image tokens (GR00T-N1.6/N1.7).
    pub image_mask: Option<Vec<bool>>,
}

impl Observation {
    /// Builds an observation, checking that the pieces agree with each other.
    pub fn new(
        vl_embeds: Vec<f32>,
        vl_shape: [usize; 3],
        state: Vec<f32>,
        state_dim: usize,
        embodiment_id: Vec<i64>,
    ) -> Result<Self> {
        let [batch, vl_tokens, vl_width] = vl_shape;
        let obs = |m: String| Error::Observation(m);
        if batch == 0 || vl_tokens == 0 || vl_width == 0 {
            return Err(obs(format!(
                "vl_embeds shape {vl_shape:?} has a zero dimension (need B ≥ 1 observations of S ≥ 1 tokens)"
            )));
        }
        let need = batch.checked_mul(vl_tokens).and_then(|n| n.checked_mul(vl_width));
        if need != Some(vl_embeds.len()) {
            let need = need.map(|n| n.to_string()).unwrap_or_else(|| "more than can be addressed".into());
            return Err(obs(format!(
                "vl_embeds holds {} values, shape {vl_shape:?} needs {need}",
                vl_embeds.len()
            )));
        }
        if batch.checked_mul(state_dim) != Some(state.len()) {
            return Err(obs(format!(
                "state holds {} values, expected [B = {batch}, {state_dim}]",
                state.len()
            )));
        }
        if embodiment_id.len() != batch {
            return Err(obs(format!(
                "embodiment_id has {} entries, vl_embeds has B = {batch}",
                embodiment_id.len()
            )));
        }
        Ok(Observation {
            batch,
            vl_tokens,
            vl_width,
            vl_embeds,
            state_dim,
            state,
            embodiment_id,
            vl_uncond: None,
            vl_attention_mask: None,
            image_mask: None,
        })
    }

    /// Adds a `[B, S]` mask over the VL tokens: `vl_attention_mask` (true = a real token) or
    /// `image_mask` (true = an image token).
    pub fn with_mask(mut self, name: &str, mask: Vec<bool>) -> Result<Self> {
        if Some(mask.len()) != self.batch.checked_mul(self.vl_tokens) {
            return Err(Error::Observation(format!(
                "{name} holds {} values, expected [B = {}, S = {}]",
                mask.len(),
                self.batch,
                self.vl_tokens
            )));
        }
        match name {
            "vl_attention_mask" => self.vl_attention_mask = Some(mask),
            "image_mask" => self.image_mask = Some(mask),
            other => return Err(Error::Observation(format!("internal: unknown mask `{other}`"))),
        }
        Ok(self)
    }

    /// What needs no model: every value finite. (Shapes agree by construction.)
    pub fn validate(&self) -> Result<()> {
        let mut sets = vec![("vl_embeds", &self.vl_embeds), ("state", &self.state)];
        if let Some((u, _)) = &self.vl_uncond {
            sets.push(("vl_embeds_uncond", u));
        }
        for (name, data) in sets {
            if let Some(i) = data.iter().position(|x| !x.is_finite()) {
                return Err(Error::Observation(format!(
                    "{name} has a non-finite value {} at flat index {i}",
                    data[i]
                )));
            }
        }
        Ok(())
    }

    /// Adds unconditional VL tokens `[B, S', vl_width]` (for `cfg`).
    pub fn with_uncond(mut self, vl_uncond: Vec<f32>, tokens: usize) -> Result<Self> {
        let need = self.batch.checked_mul(tokens).and_then(|n| n.checked_mul(self.vl_width));
        if tokens == 0 || need != Some(vl_uncond.len()) {
            return Err(Error::Observation(format!(
                "vl_embeds_uncond holds {} values, expected [B = {}, S' = {tokens} ≥ 1, {}]",
                vl_uncond.len(),
                self.batch,
                self.vl_width
            )));
        }
        self.vl_uncond = Some((vl_uncond, tokens));
        Ok(self)
    }

    /// Reads `vl_embeds` [B, S, D], `state` [B, state_dim] and `embodiment_id` [B] (i64 or i32).
    pub fn from_file(path: &Path) -> Result<Self> {
        let bytes = crate::io::read_input(path)?;
        let st = parse(path, &bytes)?;
        let (vl, vs) = float_tensor(path, &st, "vl_embeds", 3)?;
        let (state, ss) = float_tensor(path, &st, "state", 2)?;
        let ids = int_tensor(path, &st, "embodiment_id")?;
        if ss[0] != vs[0] {
            return Err(Error::tensor(
                path,
                "state",
                format!("batch {} differs from vl_embeds' batch {}", ss[0], vs[0]),
            ));
        }
        if ids.len() != vs[0] {
            return Err(Error::tensor(
                path,
                "embodiment_id",
                format!("has {} entries, vl_embeds has batch {}", ids.len(), vs[0]),
            ));
        }
        let mut obs = Observation::new(vl, [vs[0], vs[1], vs[2]], state, ss[1], ids)?;
        if st.names().contains(&"vl_embeds_uncond") {
            let (u, us) = float_tensor(path, &st, "vl_embeds_uncond", 3)?;
            if us[0] != vs[0] || us[2] != vs[2] {
                return Err(Error::tensor(
                    path,
                    "vl_embeds_uncond",
                    format!("shape {us:?} must be [B = {}, S', {}]", vs[0], vs[2]),
                ));
            }
            obs = obs.with_uncond(u, us[1])?;
        }
        for name in ["vl_attention_mask", "image_mask"] {
            if st.names().contains(&name) {
                let m = bool_tensor(path, &st, name, [vs[0], vs[1]])?;
                obs = obs.with_mask(name, m)?;
            }
        }
        Ok(obs)
    }

    /// Writes the observation in the format [`Observation::from_file`] reads.
    pub fn save(&self, path: &Path) -> Result<()> {
        let ids: Vec<u8> = self.embodiment_id.iter().flat_map(|x| x.to_le_bytes()).collect();
        let vl = f32_bytes(&self.vl_embeds);
        let st = f32_bytes(&self.state);
        let mut ts = vec![
            ("vl_embeds", Dtype::F32, vec![self.batch, self.vl_tokens, self.vl_width], vl),
            ("state", Dtype::F32, vec![self.batch, self.state_dim], st),
            ("embodiment_id", Dtype::I64, vec![self.batch], ids),
        ];
        if let Some((u, s)) = &self.vl_uncond {
            ts.push(("vl_embeds_uncond", Dtype::F32, vec![self.batch, *s, self.vl_width], f32_bytes(u)));
        }
        for (name, m) in [("vl_attention_mask", &self.vl_attention_mask), ("image_mask", &self.image_mask)] {
            if let Some(m) = m {
                ts.push((
                    name,
                    Dtype::U8,
                    vec![self.batch, self.vl_tokens],
                    m.iter().map(|&b| b as u8).collect(),
                ));
            }
        }
        write_tensors(path, ts)
    }
}

/// Reads `noise` f32 [B, T, A].
pub fn read_noise(path: &Path) -> Result<(Vec<f32>, [usize; 3])> {
    let bytes = crate::io::read_input(path)?;
    let st = parse(path, &bytes)?;
    let (data, s) = float_tensor(path, &st, "noise", 3)?;
    Ok((data, [s[0], s[1], s[2]]))
}

/// Reads `prior` f32 [B, T, A] (Self-GAD's previous chunk; bf16 and f16 are accepted too), every
/// value finite.
pub fn read_prior(path: &Path) -> Result<(Vec<f32>, [usize; 3])> {
    let bytes = crate::io::read_input(path)?;
    let st = parse(path, &bytes)?;
    let (data, s) = float_tensor(path, &st, "prior", 3)?;
    if let Some(i) = data.iter().position(|x| !x.is_finite()) {
        return Err(Error::tensor(
            path,
            "prior",
            format!("has a non-finite value {} at flat index {i}", data[i]),
        ));
    }
    Ok((data, [s[0], s[1], s[2]]))
}

/// Writes one f32 tensor under `name` (e.g. `actions` [B, T, A] or `noise`).
pub fn write_f32(path: &Path, name: &str, shape: &[usize], data: &[f32]) -> Result<()> {
    write_tensors(path, vec![(name, Dtype::F32, shape.to_vec(), f32_bytes(data))])
}

fn f32_bytes(d: &[f32]) -> Vec<u8> {
    d.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn write_tensors(path: &Path, ts: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)>) -> Result<()> {
    let views: Vec<(String, safetensors::tensor::TensorView)> = ts
        .iter()
        .map(|(n, dt, shape, data)| {
            safetensors::tensor::TensorView::new(*dt, shape.clone(), data)
                .map(|v| (n.to_string(), v))
                .map_err(|e| Error::InvalidArgument(format!("internal: tensor `{n}`: {e}")))
        })
        .collect::<Result<_>>()?;
    let bytes = safetensors::serialize(views, None::<HashMap<String, String>>)
        .map_err(|e| Error::InvalidArgument(format!("{}: cannot serialise: {e}", path.display())))?;
    crate::io::write_atomic(path, &bytes)
}

fn parse<'a>(path: &Path, bytes: &'a [u8]) -> Result<SafeTensors<'a>> {
    crate::weights::check_header(path, bytes)?;
    SafeTensors::deserialize(bytes)
        .map_err(|e| Error::checkpoint(path, format!("not a readable safetensors file: {e}")))
}

fn float_tensor(path: &Path, st: &SafeTensors, name: &str, rank: usize) -> Result<(Vec<f32>, Vec<usize>)> {
    let v = st.tensor(name).map_err(|_| {
        let names: Vec<String> = st.names().into_iter().map(crate::error::escape).collect();
        Error::tensor(path, name, format!("missing (file has: {})", names.join(", ")))
    })?;
    if v.shape().len() != rank {
        return Err(Error::tensor(
            path,
            name,
            format!("expected {rank} dimensions, found shape {:?}", v.shape()),
        ));
    }
    let b = v.data();
    let data: Vec<f32> = match v.dtype() {
        Dtype::F32 => b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        Dtype::BF16 => b.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        Dtype::F16 => b.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        other => {
            return Err(Error::tensor(
                path,
                name,
                format!("unsupported dtype {other:?} (expected F32, BF16 or F16)"),
            ))
        }
    };
    Ok((data, v.shape().to_vec()))
}

fn int_tensor(path: &Path, st: &SafeTensors, name: &str) -> Result<Vec<i64>> {
    let v = st.tensor(name).map_err(|_| Error::tensor(path, name, "missing"))?;
    if v.shape().len() != 1 {
        return Err(Error::tensor(path, name, format!("expected shape [B], found {:?}", v.shape())));
    }
    let b = v.data();
    match v.dtype() {
        Dtype::I64 => {
            Ok(b.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes"))).collect())
        }
        Dtype::I32 => {
            Ok(b.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().expect("4 bytes")) as i64).collect())
        }
        other => Err(Error::tensor(path, name, format!("unsupported dtype {other:?} (expected I64 or I32)"))),
    }
}

/// A `[B, S]` mask of bool, u8 or i64 (non-zero = true).
fn bool_tensor(path: &Path, st: &SafeTensors, name: &str, shape: [usize; 2]) -> Result<Vec<bool>> {
    let v = st.tensor(name).map_err(|_| Error::tensor(path, name, "missing"))?;
    if v.shape() != shape {
        return Err(Error::tensor(
            path,
            name,
            format!("expected shape {shape:?} (B, S of vl_embeds), found {:?}", v.shape()),
        ));
    }
    let b = v.data();
    match v.dtype() {
        Dtype::BOOL | Dtype::U8 => Ok(b.iter().map(|&x| x != 0).collect()),
        Dtype::I64 => {
            Ok(b.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")) != 0).collect())
        }
        Dtype::I32 => {
            Ok(b.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().expect("4 bytes")) != 0).collect())
        }
        other => Err(Error::tensor(
            path,
            name,
            format!("unsupported dtype {other:?} (expected BOOL, U8, I32 or I64)"),
        )),
    }
}
