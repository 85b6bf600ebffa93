//! The tensors a GR00T head config implies, and their validation against a checkpoint's headers.

use std::collections::BTreeSet;

use safetensors::Dtype;

use super::config::{BaseModel, HeadConfig, Variant};
use crate::error::{Error, Result};
use crate::weights::TensorFiles;

/// Every tensor the head needs (names without the layout's prefix, e.g. `action_head.`), with its
/// shape, for a config and E embodiments. The single source of truth for validation, synthetic
/// weights and the fixtures' tests.
pub fn expected_tensors(cfg: &HeadConfig, e: usize) -> Vec<(String, Vec<usize>)> {
    let (a, h, d) = (cfg.action_dim, cfg.hidden_size, cfg.d());
    let c = cfg.vl_width();
    let mut v: Vec<(String, Vec<usize>)> = Vec::new();
    let mut cat = |name: &str, i: usize, o: usize| {
        v.push((format!("{name}.W"), vec![e, i, o]));
        v.push((format!("{name}.b"), vec![e, o]));
    };
    cat("state_encoder.layer1", cfg.state_width(), h);
    cat("state_encoder.layer2", h, d);
    cat("action_encoder.W1", a, d);
    cat("action_encoder.W2", 2 * d, d);
    cat("action_encoder.W3", d, d);
    cat("action_decoder.layer1", h, h);
    cat("action_decoder.layer2", h, a);
    let mut lin = |name: &str, i: usize, o: usize| {
        v.push((format!("{name}.weight"), vec![o, i]));
        v.push((format!("{name}.bias"), vec![o]));
    };
    lin("model.timestep_encoder.timestep_embedder.linear_1", 256, d);
    lin("model.timestep_encoder.timestep_embedder.linear_2", d, d);
    for i in 0..cfg.dit.num_layers {
        let p = format!("model.transformer_blocks.{i}");
        let kv_in = if cfg.is_cross_block(i) { c } else { d };
        lin(&format!("{p}.norm1.linear"), d, 2 * d);
        lin(&format!("{p}.attn1.to_q"), d, d);
        lin(&format!("{p}.attn1.to_k"), kv_in, d);
        lin(&format!("{p}.attn1.to_v"), kv_in, d);
        lin(&format!("{p}.attn1.to_out.0"), d, d);
        lin(&format!("{p}.ff.net.0.proj"), d, 4 * d);
        lin(&format!("{p}.ff.net.2"), 4 * d, d);
    }
    lin("model.proj_out_1", d, 2 * d);
    lin("model.proj_out_2", d, h);
    if cfg.use_vlln {
        v.push(("vlln.weight".into(), vec![c]));
        v.push(("vlln.bias".into(), vec![c]));
    }
    if let Some(sa) = &cfg.vl_self_attention {
        for j in 0..sa.num_layers {
            let p = format!("vl_self_attention.transformer_blocks.{j}");
            for norm in ["norm1", "norm3"] {
                v.push((format!("{p}.{norm}.weight"), vec![c]));
                v.push((format!("{p}.{norm}.bias"), vec![c]));
            }
            for lin in ["to_q", "to_k", "to_v", "to_out.0"] {
                v.push((format!("{p}.attn1.{lin}.weight"), vec![c, c]));
                v.push((format!("{p}.attn1.{lin}.bias"), vec![c]));
            }
            v.push((format!("{p}.ff.net.0.proj.weight"), vec![4 * c, c]));
            v.push((format!("{p}.ff.net.0.proj.bias"), vec![4 * c]));
            v.push((format!("{p}.ff.net.2.weight"), vec![c, 4 * c]));
            v.push((format!("{p}.ff.net.2.bias"), vec![c]));
        }
    }
    if cfg.num_future_tokens > 0 {
        v.push(("future_tokens.weight".into(), vec![cfg.num_future_tokens, d]));
    }
    if cfg.mask_token {
        v.push(("mask_token".into(), vec![1, 1, d]));
    }
    if cfg.add_pos_embed {
        v.push(("position_embedding.weight".into(), vec![cfg.max_seq_len, d]));
    }
    v
}

/// The structural features of a head that tell the variants apart, as the tensors show them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Signature {
    future_tokens: bool,
    vl_self_attention: bool,
    vlln: bool,
    mask_token: bool,
}

impl Signature {
    fn of_config(cfg: &HeadConfig) -> Self {
        Signature {
            future_tokens: cfg.num_future_tokens > 0,
            vl_self_attention: cfg.vl_self_attention.is_some(),
            vlln: cfg.use_vlln,
            mask_token: cfg.mask_token,
        }
    }
    /// The variant whose released checkpoints have these features.
    fn looks_like(self) -> &'static str {
        if self.future_tokens {
            Variant::N1_5.name()
        } else if self.mask_token {
            Variant::N1_6.name()
        } else if self.vl_self_attention {
            Variant::N1_7.name()
        } else if self.vlln {
            Variant::N1_6.name()
        } else {
            Variant::N1.name()
        }
    }
}

/// Where a config came from, for messages.
fn config_source(cfg: &HeadConfig) -> String {
    match &cfg.base_model {
        None => "config.json".into(),
        Some(BaseModel::Folder(p)) => format!("the base config {}", crate::error::shown(p)),
        Some(BaseModel::Released(id)) => format!("the released config of {id}"),
    }
}

/// Checks every head tensor of `files` against the config. Returns E and, for every tensor to load,
/// (short name, full name). For a LeRobot policy whose base is a released model id, A and S_max are
/// first taken from the tensors (fine-tunes resize them) and written into `cfg`.
pub(crate) fn validate(cfg: &mut HeadConfig, files: &TensorFiles) -> Result<(usize, Vec<(String, String)>)> {
    let prefix = cfg.tensor_layout.prefix();
    let full = |n: &str| format!("{prefix}{n}");
    let source = config_source(cfg);
    let probe = "state_encoder.layer1.W";
    let info = files.get(&full(probe)).ok_or_else(|| {
        Error::checkpoint(
            &files.dir,
            format!("missing action-head tensor `{}` (no {prefix}* tensors at all?)", full(probe)),
        )
    })?;
    let e = match info.shape.first() {
        Some(&e) if info.shape.len() == 3 && e > 0 => e,
        _ => {
            return Err(Error::tensor(
                files.path_of(info),
                full(probe),
                format!(
                    "expected shape [E, {}, {}], found {:?}",
                    cfg.state_width(),
                    cfg.hidden_size,
                    info.shape
                ),
            ))
        }
    };
    if matches!(cfg.base_model, Some(BaseModel::Released(_))) {
        take_sizes_from_tensors(cfg, files)?;
    }
    check_signature(cfg, files, &source)?;
    let expected = expected_tensors(cfg, e);
    let names: BTreeSet<String> = expected.iter().map(|(n, _)| full(n)).collect();
    for (name, shape) in &expected {
        let Some(info) = files.get(&full(name)) else {
            return Err(Error::checkpoint(
                &files.dir,
                format!("missing action-head tensor `{}` (expected shape {shape:?})", full(name)),
            ));
        };
        if !matches!(info.dtype, Dtype::F32 | Dtype::BF16 | Dtype::F16) {
            return Err(Error::tensor(
                files.path_of(info),
                full(name),
                format!("unsupported dtype {:?} (expected F32, BF16 or F16)", info.dtype),
            ));
        }
        if &info.shape != shape {
            let cat = name.ends_with(".W") || name.ends_with(".b");
            let hint = if cat && info.shape.first() != Some(&e) {
                " (category-specific tensors must agree on E with state_encoder.layer1.W)".to_string()
            } else {
                format!(" ({source} and tensors disagree)")
            };
            return Err(Error::tensor(
                files.path_of(info),
                full(name),
                format!("expected shape {shape:?}, found {:?}{hint}", info.shape),
            ));
        }
    }
    if let Some((extra, info)) = files.iter().find(|(n, _)| !names.contains(n.as_str())) {
        return Err(Error::tensor(
            files.path_of(info),
            extra,
            format!(
                "unexpected action-head tensor: {source} ({} head) does not describe it (wrong config, or an \
                 unsupported head variant)",
                cfg.variant_name()
            ),
        ));
    }
    // E below the config's max_num_embodiments is fine (fine-tunes trim); ids ≥ E are rejected at
    // sampling time.
    Ok((e, expected.into_iter().map(|(n, _)| (n.clone(), full(&n))).collect()))
}

/// A released base's config with the action and state widths of the tensors.
fn take_sizes_from_tensors(cfg: &mut HeadConfig, files: &TensorFiles) -> Result<()> {
    let prefix = cfg.tensor_layout.prefix();
    for (name, dim) in [("state_encoder.layer1.W", 1usize), ("action_encoder.W1.W", 1)] {
        let full = format!("{prefix}{name}");
        let info = files
            .get(&full)
            .ok_or_else(|| Error::checkpoint(&files.dir, format!("missing action-head tensor `{full}`")))?;
        let Some(&n) = info.shape.get(dim).filter(|_| info.shape.len() == 3) else {
            return Err(Error::tensor(
                files.path_of(info),
                &full,
                format!("expected 3 dimensions [E, in, out], found {:?}", info.shape),
            ));
        };
        if name.starts_with("state") {
            if n == 0 || !n.is_multiple_of(cfg.state_history_length) {
                return Err(Error::tensor(
                    files.path_of(info),
                    &full,
                    format!(
                        "input width {n} is not a positive multiple of state_history_length {}",
                        cfg.state_history_length
                    ),
                ));
            }
            cfg.max_state_dim = n / cfg.state_history_length;
        } else {
            cfg.action_dim = n;
        }
    }
    cfg.validate().map_err(|m| Error::checkpoint(&files.dir, m))
}

/// Refuses, with one message naming the variants, weights of another head variant than the config's
/// (e.g. a GR00T-N1.6 config over GR00T-N1.5 tensors), before the tensor-by-tensor checks would
/// report the first of many shape differences.
fn check_signature(cfg: &HeadConfig, files: &TensorFiles, source: &str) -> Result<()> {
    let prefix = cfg.tensor_layout.prefix();
    let has = |n: &str| files.get(&format!("{prefix}{n}")).is_some();
    let vl_sa = format!("{prefix}vl_self_attention.");
    let found = Signature {
        future_tokens: has("future_tokens.weight"),
        vl_self_attention: files.iter().any(|(n, _)| n.starts_with(&vl_sa)),
        vlln: has("vlln.weight"),
        mask_token: has("mask_token"),
    };
    let want = Signature::of_config(cfg);
    let features: [(&str, bool, bool, &str); 4] = [
        ("future tokens", want.future_tokens, found.future_tokens, "future_tokens.weight"),
        ("VL self-attention", want.vl_self_attention, found.vl_self_attention, "vl_self_attention.*"),
        ("VL LayerNorm", want.vlln, found.vlln, "vlln.weight"),
        ("mask token", want.mask_token, found.mask_token, "mask_token"),
    ];
    if let Some((what, w, _, tensor)) = features.iter().find(|(_, w, f, _)| w != f) {
        let (kind, has) = if *w { ("missing", "has") } else { ("unexpected", "has no") };
        let hint = if *what == "mask token" {
            " (a GR00T-N1.6 head holds a mask token iff its state_dropout_prob > 0)"
        } else {
            ""
        };
        return Err(Error::checkpoint(
            &files.dir,
            format!(
                "{kind} action-head tensor `{prefix}{tensor}`: {source} describes a {} head, which {has} {what}; \
                 these weights look like a {} head (wrong config for these weights?){hint}",
                cfg.variant_name(),
                found.looks_like()
            ),
        ));
    }
    let blocks = format!("{prefix}model.transformer_blocks.");
    let layers = files
        .iter()
        .filter_map(|(n, _)| n.strip_prefix(&blocks)?.split('.').next()?.parse::<usize>().ok())
        .max()
        .map_or(0, |m| m + 1);
    if layers != cfg.dit.num_layers {
        return Err(Error::checkpoint(
            &files.dir,
            format!(
                "{source} and tensors disagree: it describes {} DiT blocks (diffusion_model_cfg.num_layers), \
                 the tensors hold {layers} ({blocks}0..{})",
                cfg.dit.num_layers,
                layers.saturating_sub(1)
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The released heads' parameter counts, as the upstream modules count them (spec §7,
    /// `tools/bench_torch_variants.py --count-only`): the synthetic benchmark heads have those shapes.
    #[test]
    fn released_heads_have_upstreams_parameter_counts() {
        let count = |c: &HeadConfig| -> usize {
            expected_tensors(c, 32).iter().map(|(_, s)| s.iter().product::<usize>()).sum()
        };
        assert_eq!(count(&HeadConfig::n1_5_3b()), 1_068_806_144);
        assert_eq!(count(&HeadConfig::n1_6_3b()), 1_418_625_536);
        assert_eq!(count(&HeadConfig::n1_7_3b()), 1_620_515_968);
    }
}
