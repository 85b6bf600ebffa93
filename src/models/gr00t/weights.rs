//! The tensors a GR00T head config implies, and their validation against a checkpoint's headers.

use std::collections::BTreeSet;

use safetensors::Dtype;

use super::{HeadConfig, TENSOR_PREFIX};
use crate::error::{Error, Result};
use crate::weights::TensorFiles;

/// Every tensor the head needs (names without the `action_head.` prefix), with its shape, for a
/// config and E embodiments. The single source of truth for validation, synthetic weights and the
/// fixtures' tests.
pub fn expected_tensors(cfg: &HeadConfig, e: usize) -> Vec<(String, Vec<usize>)> {
    let (a, h, d, sd) = (cfg.action_dim, cfg.hidden_size, cfg.d(), cfg.max_state_dim);
    let mut v: Vec<(String, Vec<usize>)> = Vec::new();
    let mut cat = |name: &str, i: usize, o: usize| {
        v.push((format!("{name}.W"), vec![e, i, o]));
        v.push((format!("{name}.b"), vec![e, o]));
    };
    cat("state_encoder.layer1", sd, h);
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
        let kv_in = if cfg.is_cross_block(i) { cfg.dit.cross_attention_dim } else { d };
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
    if cfg.add_pos_embed {
        v.push(("position_embedding.weight".into(), vec![cfg.max_seq_len, d]));
    }
    v
}

/// Checks every action-head tensor of `files` against the config. Returns E and, for every tensor
/// to load, (short name, full name).
pub(crate) fn validate(cfg: &HeadConfig, files: &TensorFiles) -> Result<(usize, Vec<(String, String)>)> {
    let full = |n: &str| format!("{TENSOR_PREFIX}{n}");
    let probe = "state_encoder.layer1.W";
    let info = files.get(&full(probe)).ok_or_else(|| {
        Error::checkpoint(
            &files.dir,
            format!("missing action-head tensor `{}` (no action_head.* tensors at all?)", full(probe)),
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
                    cfg.max_state_dim, cfg.hidden_size, info.shape
                ),
            ))
        }
    };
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
                " (category-specific tensors must agree on E with state_encoder.layer1.W)"
            } else {
                " (config.json and tensors disagree)"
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
            "unexpected action-head tensor: the config does not describe it (wrong config, or an unsupported head variant)",
        ));
    }
    // E below the config's max_num_embodiments is fine (fine-tunes trim); ids ≥ E are rejected at
    // sampling time.
    Ok((e, expected.into_iter().map(|(n, _)| (n.clone(), full(&n))).collect()))
}
