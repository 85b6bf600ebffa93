//! Observations (what the backbone hands the action head), noise and action chunks, and their
//! safetensors files as the CLI reads and writes them.
//!
//! An [`Observation`] holds every family's inputs; a family reads the fields it needs and its
//! [`crate::models::ModelSpec::check_observation`] says clearly when one is missing or does not fit.
//! [`Observation::validate`] checks what needs no model: finiteness and mask shapes.
//!
//! Two kinds of observation files exist: GR00T's (`vl_embeds`, `state`, `embodiment_id`, …) and the
//! prefix-KV experts' (SmolVLA, π0, π0.5: `prefix_keys`, `prefix_values`, `prefix_mask`, π0's
//! `state`, CFG's `_uncond` trio; see [`Prefix`]). A file holds one kind.
//!
//! The float inputs are [`Cow`]s: an observation built from a file or from vectors owns them, one
//! built over a caller's memory (the Python and C bindings: a numpy array, a `const float*`) borrows
//! them for as long as the observation lives, so the large VL token array is read where it lies.

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;

use safetensors::{Dtype, SafeTensors};

use crate::error::{Error, Result};

/// A batch of B observations, owning its float data (`Observation<'static>`) or borrowing it.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation<'a> {
    pub batch: usize,
    pub vl_tokens: usize,
    pub vl_width: usize,
    /// `[B, S, vl_width]` row-major.
    pub vl_embeds: Cow<'a, [f32]>,
    pub state_dim: usize,
    /// `[B, state_dim]`; zero-padded to the model's `max_state_dim` at sampling.
    pub state: Cow<'a, [f32]>,
    /// `[B]`.
    pub embodiment_id: Vec<i64>,
    /// Optional `vl_embeds_uncond` `[B, S', vl_width]` for classifier-free guidance: the backbone's
    /// tokens for an empty instruction. `(data, S')`.
    pub vl_uncond: Option<(Cow<'a, [f32]>, usize)>,
    /// Optional `vl_attention_mask` `[B, S]`: which VL tokens are real (false: padding).
    pub vl_attention_mask: Option<Vec<bool>>,
    /// Optional `image_mask` `[B, S]`: which VL tokens are image tokens (GR00T-N1.6/N1.7).
    pub image_mask: Option<Vec<bool>>,
    /// Optional `vl_attention_mask_uncond` `[B, S']`: the mask of `vl_embeds_uncond` (CFG).
    pub vl_attention_mask_uncond: Option<Vec<bool>>,
    /// Optional `image_mask_uncond` `[B, S']`: the image tokens of `vl_embeds_uncond` (CFG).
    pub image_mask_uncond: Option<Vec<bool>>,
    /// SmolVLA / π0 / π0.5: the VLM prefix's per-layer key/value cache (then `vl_tokens` is 0).
    pub prefix: Option<Prefix>,
    /// CFG for the prefix-KV experts: the unconditional prompt's prefix (same layers and heads,
    /// its own length P').
    pub prefix_uncond: Option<Prefix>,
}

/// The VLM prefix's per-layer key/value cache, as LeRobot's `sample_actions` holds it after its
/// prefix pass: `keys`, `values` `[L, B, P, G, d]` row-major (L layers, B items, P tokens, G KV
/// heads of d dims; keys already rotated by RoPE at the prefix positions, values not), and the
/// pad mask `[B, P]` (true = a real token). Padded tokens' K/V are never read (the engine zeroes
/// them on upload), so they may hold anything.
#[derive(Debug, Clone, PartialEq)]
pub struct Prefix {
    pub layers: usize,
    pub batch: usize,
    pub tokens: usize,
    pub kv_heads: usize,
    pub head_dim: usize,
    pub keys: Vec<f32>,
    pub values: Vec<f32>,
    pub mask: Vec<bool>,
}

impl Prefix {
    /// Checks that the pieces agree: `shape` = [L, B, P, G, d] with no zero, keys and values of
    /// that many values, a `[B, P]` mask.
    pub fn new(keys: Vec<f32>, values: Vec<f32>, shape: [usize; 5], mask: Vec<bool>) -> Result<Self> {
        Self::named(keys, values, shape, mask, "")
    }

    fn named(
        keys: Vec<f32>,
        values: Vec<f32>,
        shape: [usize; 5],
        mask: Vec<bool>,
        suffix: &str,
    ) -> Result<Self> {
        let [layers, batch, tokens, kv_heads, head_dim] = shape;
        let obs = |m: String| Error::Observation(m);
        if shape.contains(&0) {
            return Err(obs(format!(
                "prefix_keys{suffix} shape {shape:?} ([L, B, P, G, d]) has a zero dimension"
            )));
        }
        let need = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        for (name, data) in [("prefix_keys", &keys), ("prefix_values", &values)] {
            if need != Some(data.len()) {
                let need = need.map(|n| n.to_string()).unwrap_or_else(|| "more than can be addressed".into());
                return Err(obs(format!(
                    "{name}{suffix} holds {} values, shape [L, B, P, G, d] = {shape:?} needs {need}",
                    data.len()
                )));
            }
        }
        if Some(mask.len()) != batch.checked_mul(tokens) {
            return Err(obs(format!(
                "prefix_mask{suffix} holds {} values, expected [B, P] = [{batch}, {tokens}]",
                mask.len()
            )));
        }
        Ok(Prefix { layers, batch, tokens, kv_heads, head_dim, keys, values, mask })
    }

    /// `[L, B, P, G, d]`.
    pub fn shape(&self) -> [usize; 5] {
        [self.layers, self.batch, self.tokens, self.kv_heads, self.head_dim]
    }

    /// Valid (unmasked) tokens of item `b`: where the expert's RoPE positions continue.
    pub fn n_valid(&self, b: usize) -> usize {
        self.mask[b * self.tokens..(b + 1) * self.tokens].iter().filter(|&&m| m).count()
    }

    /// The first non-finite value in a valid token's key or value: (tensor, flat index, value).
    fn first_non_finite(&self) -> Option<(&'static str, usize, f32)> {
        let row = self.kv_heads * self.head_dim;
        for (name, data) in [("prefix_keys", &self.keys), ("prefix_values", &self.values)] {
            for (r, chunk) in data.chunks(row).enumerate() {
                let (b, p) = ((r / self.tokens) % self.batch, r % self.tokens);
                if !self.mask[b * self.tokens + p] {
                    continue;
                }
                if let Some(i) = chunk.iter().position(|x| !x.is_finite()) {
                    return Some((name, r * row + i, chunk[i]));
                }
            }
        }
        None
    }
}

impl<'a> Observation<'a> {
    /// Builds an observation, checking that the pieces agree with each other. The float data may be
    /// owned (`Vec<f32>`) or borrowed (`&[f32]`, read in place).
    pub fn new(
        vl_embeds: impl Into<Cow<'a, [f32]>>,
        vl_shape: [usize; 3],
        state: impl Into<Cow<'a, [f32]>>,
        state_dim: usize,
        embodiment_id: Vec<i64>,
    ) -> Result<Self> {
        let (vl_embeds, state) = (vl_embeds.into(), state.into());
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
            prefix: None,
            prefix_uncond: None,
            vl_attention_mask_uncond: None,
            image_mask_uncond: None,
        })
    }

    /// An observation for the prefix-KV experts (SmolVLA, π0, π0.5): the VLM prefix's K/V cache
    /// `[L, B, P, G, d]` and its `[B, P]` pad mask. Add π0's state with [`Observation::with_state`]
    /// and CFG's unconditional prefix with [`Observation::with_prefix_uncond`].
    pub fn from_prefix(keys: Vec<f32>, values: Vec<f32>, shape: [usize; 5], mask: Vec<bool>) -> Result<Self> {
        let prefix = Prefix::new(keys, values, shape, mask)?;
        let batch = prefix.batch;
        Ok(Observation {
            batch,
            vl_tokens: 0,
            vl_width: 0,
            vl_embeds: Cow::Owned(Vec::new()),
            state_dim: 0,
            state: Cow::Owned(Vec::new()),
            embodiment_id: vec![0; batch],
            vl_uncond: None,
            vl_attention_mask: None,
            image_mask: None,
            vl_attention_mask_uncond: None,
            image_mask_uncond: None,
            prefix: Some(prefix),
            prefix_uncond: None,
        })
    }

    /// Sets the robot state `[B, state_dim]` (π0 puts it in the expert's suffix; zero-padded to
    /// the model's `max_state_dim` at sampling).
    pub fn with_state(mut self, state: impl Into<Cow<'a, [f32]>>, state_dim: usize) -> Result<Self> {
        let state = state.into();
        if self.batch.checked_mul(state_dim) != Some(state.len()) || state_dim == 0 {
            return Err(Error::Observation(format!(
                "state holds {} values, expected [B = {}, state_dim ≥ 1]{}",
                state.len(),
                self.batch,
                if state_dim > 0 { format!(" with state_dim {state_dim}") } else { String::new() }
            )));
        }
        self.state = state;
        self.state_dim = state_dim;
        Ok(self)
    }

    /// Adds CFG's unconditional prefix `[L, B, P', G, d]` and mask `[B, P']` (same L, B, G, d as
    /// the conditional prefix; P' may differ).
    pub fn with_prefix_uncond(
        mut self,
        keys: Vec<f32>,
        values: Vec<f32>,
        shape: [usize; 5],
        mask: Vec<bool>,
    ) -> Result<Self> {
        let u = Prefix::named(keys, values, shape, mask, "_uncond")?;
        let Some(c) = &self.prefix else {
            return Err(Error::Observation(
                "prefix_keys_uncond given without the conditional prefix_keys".into(),
            ));
        };
        let (cs, us) = (c.shape(), u.shape());
        if cs[0] != us[0] || cs[1] != us[1] || cs[3] != us[3] || cs[4] != us[4] {
            return Err(Error::Observation(format!(
                "prefix_keys_uncond shape {us:?} must be [L = {}, B = {}, P', G = {}, d = {}] (as prefix_keys {cs:?})",
                cs[0], cs[1], cs[3], cs[4]
            )));
        }
        self.prefix_uncond = Some(u);
        Ok(self)
    }

    /// Whether the observation carries unconditional conditioning for CFG (GR00T's
    /// `vl_embeds_uncond` or the experts' unconditional prefix).
    pub fn has_uncond(&self) -> bool {
        self.vl_uncond.is_some() || self.prefix_uncond.is_some()
    }

    /// Adds a `[B, S]` mask over the VL tokens: `vl_attention_mask` (true = a real token) or
    /// `image_mask` (true = an image token); or a `[B, S']` one over the unconditional tokens
    /// (`vl_attention_mask_uncond`, `image_mask_uncond`; add those tokens first).
    pub fn with_mask(mut self, name: &str, mask: Vec<bool>) -> Result<Self> {
        let uncond = name.ends_with("_uncond");
        let (tokens, s) = match (uncond, &self.vl_uncond) {
            (false, _) => (self.vl_tokens, "S"),
            (true, Some((_, su))) => (*su, "S'"),
            (true, None) => {
                return Err(Error::Observation(format!(
                    "{name} is given but there is no vl_embeds_uncond it could describe"
                )))
            }
        };
        if Some(mask.len()) != self.batch.checked_mul(tokens) {
            return Err(Error::Observation(format!(
                "{name} holds {} values, expected [B = {}, {s} = {tokens}]",
                mask.len(),
                self.batch,
            )));
        }
        match name {
            "vl_attention_mask" => self.vl_attention_mask = Some(mask),
            "image_mask" => self.image_mask = Some(mask),
            "vl_attention_mask_uncond" => self.vl_attention_mask_uncond = Some(mask),
            "image_mask_uncond" => self.image_mask_uncond = Some(mask),
            other => return Err(Error::Internal(format!("unknown mask `{other}`"))),
        }
        Ok(self)
    }

    /// What needs no model: every value finite, and the masks' sizes (the constructors check them;
    /// the fields are public).
    pub fn validate(&self) -> Result<()> {
        let su = self.vl_uncond.as_ref().map(|u| u.1);
        for (name, m, tokens) in [
            ("vl_attention_mask", &self.vl_attention_mask, Some(self.vl_tokens)),
            ("image_mask", &self.image_mask, Some(self.vl_tokens)),
            ("vl_attention_mask_uncond", &self.vl_attention_mask_uncond, su),
            ("image_mask_uncond", &self.image_mask_uncond, su),
        ] {
            let Some(m) = m else { continue };
            match tokens {
                Some(s) if Some(m.len()) == self.batch.checked_mul(s) => {}
                Some(s) => {
                    return Err(Error::Observation(format!(
                        "{name} holds {} values, expected [B = {}, {s}]",
                        m.len(),
                        self.batch
                    )))
                }
                None => {
                    return Err(Error::Observation(format!(
                        "{name} is given but there is no vl_embeds_uncond it could describe"
                    )))
                }
            }
        }
        let mut sets: Vec<(&str, &[f32])> = vec![("vl_embeds", &self.vl_embeds), ("state", &self.state)];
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
        for (suffix, p) in [("", &self.prefix), ("_uncond", &self.prefix_uncond)] {
            if let Some((name, i, x)) = p.as_ref().and_then(Prefix::first_non_finite) {
                return Err(Error::Observation(format!(
                    "{name}{suffix} has a non-finite value {x} at flat index {i} (a valid prefix token)"
                )));
            }
        }
        Ok(())
    }

    /// Adds unconditional VL tokens `[B, S', vl_width]` (for `cfg`), owned or borrowed.
    pub fn with_uncond(mut self, vl_uncond: impl Into<Cow<'a, [f32]>>, tokens: usize) -> Result<Self> {
        let vl_uncond = vl_uncond.into();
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
        // Masks of replaced unconditional tokens no longer describe them.
        self.vl_attention_mask_uncond = None;
        self.image_mask_uncond = None;
        Ok(self)
    }

    /// Reads `vl_embeds` [B, S, D], `state` [B, state_dim] and `embodiment_id` [B] (i64 or i32), and
    /// the optional `vl_embeds_uncond` [B, S', D], `vl_attention_mask`, `image_mask` [B, S] and
    /// `vl_attention_mask_uncond`, `image_mask_uncond` [B, S'] (bool, u8, i32 or i64; nonzero = true).
    pub fn from_file(path: &Path) -> Result<Observation<'static>> {
        let bytes = crate::io::read_input(path)?;
        let st = parse(path, &bytes)?;
        // A file with any prefix_* tensor and no vl_embeds is a prefix observation, even when it
        // lacks prefix_keys: the error then names what it lacks, not GR00T's vl_embeds.
        let prefix = |n: &&str| n.starts_with("prefix_");
        if st.names().contains(&"prefix_keys")
            || (!st.names().contains(&"vl_embeds") && st.names().iter().any(prefix))
        {
            return prefix_from_file(path, &st);
        }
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
                let m = mask_tensor(path, &st, name, [vs[0], vs[1]], "B, S of vl_embeds")?;
                obs = obs.with_mask(name, m)?;
            }
        }
        for name in ["vl_attention_mask_uncond", "image_mask_uncond"] {
            if st.names().contains(&name) {
                let Some(su) = obs.vl_uncond.as_ref().map(|u| u.1) else {
                    return Err(Error::tensor(path, name, "is given but the file has no vl_embeds_uncond"));
                };
                let m = mask_tensor(path, &st, name, [vs[0], su], "B, S' of vl_embeds_uncond")?;
                obs = obs.with_mask(name, m)?;
            }
        }
        Ok(obs)
    }

    /// Writes the observation in the format [`Observation::from_file`] reads.
    pub fn save(&self, path: &Path) -> Result<()> {
        if let Some(p) = &self.prefix {
            let mut ts = Vec::new();
            for (suffix, p) in [("", Some(p)), ("_uncond", self.prefix_uncond.as_ref())] {
                let Some(p) = p else { continue };
                let names = [
                    format!("prefix_keys{suffix}"),
                    format!("prefix_values{suffix}"),
                    format!("prefix_mask{suffix}"),
                ];
                let [k, v, m] = names;
                ts.push((k, Dtype::F32, p.shape().to_vec(), f32_bytes(&p.keys)));
                ts.push((v, Dtype::F32, p.shape().to_vec(), f32_bytes(&p.values)));
                ts.push((m, Dtype::U8, vec![p.batch, p.tokens], p.mask.iter().map(|&b| b as u8).collect()));
            }
            if self.state_dim > 0 {
                ts.push((
                    "state".into(),
                    Dtype::F32,
                    vec![self.batch, self.state_dim],
                    f32_bytes(&self.state),
                ));
            }
            let ts = ts.iter().map(|(n, d, s, b)| (n.as_str(), *d, s.clone(), b.clone())).collect();
            return write_tensors(path, ts);
        }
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
        let su = self.vl_uncond.as_ref().map_or(0, |u| u.1);
        for (name, m, s) in [
            ("vl_attention_mask", &self.vl_attention_mask, self.vl_tokens),
            ("image_mask", &self.image_mask, self.vl_tokens),
            ("vl_attention_mask_uncond", &self.vl_attention_mask_uncond, su),
            ("image_mask_uncond", &self.image_mask_uncond, su),
        ] {
            if let Some(m) = m {
                ts.push((name, Dtype::U8, vec![self.batch, s], m.iter().map(|&b| b as u8).collect()));
            }
        }
        write_tensors(path, ts)
    }
}

/// A prefix set as read from a file: keys, values, `[L, B, P, G, d]`, mask.
type PrefixParts = (Vec<f32>, Vec<f32>, [usize; 5], Vec<bool>);

/// The prefix-KV experts' observation file (see [`Observation::from_file`]).
fn prefix_from_file(path: &Path, st: &SafeTensors) -> Result<Observation<'static>> {
    for gr00t in ["vl_embeds", "vl_embeds_uncond", "embodiment_id", "vl_attention_mask", "image_mask"] {
        if st.names().contains(&gr00t) {
            return Err(Error::tensor(
                path,
                gr00t,
                "is a GR00T input, but the file holds prefix_keys (SmolVLA / π0 / π0.5): one observation file is for one model family",
            ));
        }
    }
    let set = |suffix: &str| -> Result<PrefixParts> {
        let (kn, vn, mn) = (
            format!("prefix_keys{suffix}"),
            format!("prefix_values{suffix}"),
            format!("prefix_mask{suffix}"),
        );
        let (k, ks) = float_tensor(path, st, &kn, 5)?;
        let (v, vs) = float_tensor(path, st, &vn, 5)?;
        if vs != ks {
            return Err(Error::tensor(
                path,
                &vn,
                format!("shape {vs:?} differs from {kn}'s {ks:?} (both [L, B, P, G, d])"),
            ));
        }
        let m = mask_tensor(path, st, &mn, [ks[1], ks[2]], &format!("B, P of {kn}"))?;
        Ok((k, v, [ks[0], ks[1], ks[2], ks[3], ks[4]], m))
    };
    let (k, v, shape, m) = set("")?;
    let mut obs = Observation::from_prefix(k, v, shape, m)?;
    if st.names().contains(&"state") {
        let (state, ss) = float_tensor(path, st, "state", 2)?;
        if ss[0] != shape[1] {
            return Err(Error::tensor(
                path,
                "state",
                format!("batch {} differs from prefix_keys' batch {}", ss[0], shape[1]),
            ));
        }
        obs = obs.with_state(state, ss[1])?;
    }
    let uncond = ["prefix_keys_uncond", "prefix_values_uncond", "prefix_mask_uncond"];
    let present: Vec<&str> = uncond.iter().copied().filter(|n| st.names().contains(n)).collect();
    if !present.is_empty() {
        if let Some(missing) = uncond.iter().find(|n| !present.contains(n)) {
            return Err(Error::tensor(
                path,
                missing,
                format!(
                    "missing: the file has {} (CFG's unconditional prefix needs all three)",
                    present.join(", ")
                ),
            ));
        }
        let (k, v, shape_u, m) = set("_uncond")?;
        if shape_u[1] != shape[1] {
            return Err(Error::tensor(
                path,
                "prefix_keys_uncond",
                format!("batch {} differs from prefix_keys' batch {}", shape_u[1], shape[1]),
            ));
        }
        obs = obs.with_prefix_uncond(k, v, shape_u, m)?;
    }
    Ok(obs)
}

/// Reads `noise` f32 [B, T, A].
pub fn read_noise(path: &Path) -> Result<(Vec<f32>, [usize; 3])> {
    let bytes = crate::io::read_input(path)?;
    let st = parse(path, &bytes)?;
    let (data, s) = float_tensor(path, &st, "noise", 3)?;
    Ok((data, [s[0], s[1], s[2]]))
}

/// Reads `prior` f32 [B, T, A] (Self-GAD's previous chunk; bf16 and f16 are accepted too), every
/// value finite; a file without `prior` may give it as `actions` (a previous `acg sample --out`).
pub fn read_prior(path: &Path) -> Result<(Vec<f32>, [usize; 3])> {
    let bytes = crate::io::read_input(path)?;
    let st = parse(path, &bytes)?;
    // `actions` is what `acg sample --out` writes: the previous chunk, as Self-GAD wants it.
    let name =
        if !st.names().contains(&"prior") && st.names().contains(&"actions") { "actions" } else { "prior" };
    let (data, s) = float_tensor(path, &st, name, 3)?;
    if let Some(i) = data.iter().position(|x| !x.is_finite()) {
        return Err(Error::tensor(
            path,
            name,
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
                .map_err(|e| Error::Internal(format!("tensor `{n}`: {e}")))
        })
        .collect::<Result<_>>()?;
    let bytes = safetensors::serialize(views, None::<HashMap<String, String>>)
        .map_err(|e| Error::InvalidArgument(format!("{}: cannot serialise: {e}", path.display())))?;
    crate::io::write_atomic(path, &bytes)
}

pub(crate) fn parse<'a>(path: &Path, bytes: &'a [u8]) -> Result<SafeTensors<'a>> {
    crate::weights::check_header(path, bytes)?;
    SafeTensors::deserialize(bytes)
        .map_err(|e| Error::checkpoint(path, format!("not a readable safetensors file: {e}")))
}

pub(crate) fn float_tensor(
    path: &Path,
    st: &SafeTensors,
    name: &str,
    rank: usize,
) -> Result<(Vec<f32>, Vec<usize>)> {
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

/// A 2-D mask of bool, u8, i32 or i64 (non-zero = true) of `shape`, described as `what`.
pub(crate) fn mask_tensor(
    path: &Path,
    st: &SafeTensors,
    name: &str,
    shape: [usize; 2],
    what: &str,
) -> Result<Vec<bool>> {
    let v = st.tensor(name).map_err(|_| {
        let names: Vec<String> = st.names().into_iter().map(crate::error::escape).collect();
        Error::tensor(path, name, format!("missing (file has: {})", names.join(", ")))
    })?;
    if v.shape() != shape {
        return Err(Error::tensor(
            path,
            name,
            format!("expected shape {shape:?} ({what}), found {:?}", v.shape()),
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
