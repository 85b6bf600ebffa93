//! `acg info`: what a checkpoint holds and how the engine reads it.

use std::path::Path;

use acg::checkpoint::Checkpoint;
use acg::error::escape;
use acg::gpu::{GpuBackend, GpuOptions};
use acg::guidance::DEFAULT_SCALE;
use acg::models::gr00t::{BaseModel, BlockKind, TensorLayout, LEROBOT_TENSOR_PREFIX, TENSOR_PREFIX};
use acg::models::ModelConfig;
use acg::{HeadConfig, ModelInfo, ModelSpec, Result};

use super::one_line;

pub(super) fn info(model: &Path) -> Result<()> {
    let ck = Checkpoint::open(model)?;
    let spec = ck.spec();
    println!("checkpoint: {}", ck.dir.display());
    for f in ck.files() {
        println!("  file: {}", f.display());
    }
    let what = if spec.config.gr00t().is_some() { "action head" } else { "action expert" };
    println!(
        "{what}: {}, {} parameters ({})",
        spec.info.variant,
        ck.num_parameters(),
        ck.dtypes().into_iter().collect::<Vec<_>>().join(", ")
    );
    match &spec.config {
        ModelConfig::Gr00t(c) => info_gr00t(&ck, &spec, c),
        ModelConfig::SmolVla(_) | ModelConfig::Pi0(_) => info_expert(&spec.config, &spec.info),
    }
    let scale = spec.info.recommended_scale.unwrap_or(DEFAULT_SCALE);
    let from = if spec.info.recommended_scale.is_some() {
        "the checkpoint's recommendation"
    } else {
        "the engine's defaults"
    };
    println!("  ACG defaults: scale {scale}, blocks {:?} ({from})", spec.info.default_acg_blocks);
    if spec.config.expert_arch().is_some() {
        match acg::vlm::VlmCheckpoint::open(model, &spec.config, None) {
            Ok(vlm) => vlm.describe().iter().for_each(|l| println!("{l}")),
            Err(e) => println!("VLM prefix: not runnable from this folder ({})", one_line(&e.to_string())),
        }
    }
    let skipped = ck.skipped_groups();
    if !skipped.is_empty() {
        let (n, p): (usize, u64) = skipped.iter().fold((0, 0), |(n, p), g| (n + g.1, p + g.2));
        let owner = if spec.config.gr00t().is_some() {
            "not run by the engine: the backbone"
        } else {
            "not read by the expert: the VLM prefix's, read by it when it runs, and unused ones"
        };
        println!("skipped ({owner}): {n} tensors, {p} parameters");
        for (prefix, count, params, unknown) in &skipped {
            let more = if *unknown { " (+ tensors of shards never opened)" } else { "" };
            println!("  {prefix}: {count} tensors, {params} parameters{more}");
        }
    }
    println!("devices: cpu ({} threads)", rayon::current_num_threads());
    match GpuBackend::new(&GpuOptions::default()) {
        Ok(gpu) => println!("         gpu: {}", gpu.adapter_summary()),
        Err(e) => println!("         gpu: unavailable ({})", one_line(&e.to_string())),
    }
    Ok(())
}

/// `acg info`'s lines for a SmolVLA / π0 / π0.5 expert.
fn info_expert(config: &ModelConfig, info: &ModelInfo) {
    let Some(a) = config.expert_arch() else { return };
    match config {
        ModelConfig::SmolVla(c) => println!(
            "  VLM {} (text config from {}): {} layers kept; expert width {} = {} × {}, SwiGLU {}",
            escape(&c.vlm_model_name),
            escape(&c.text.source),
            a.layers,
            a.width,
            c.expert_width_multiplier,
            c.text.hidden_size,
            a.mlp_dim
        ),
        ModelConfig::Pi0(c) => println!(
            "  PaliGemma {} (prefix side), expert {}: width {}, GeGLU {}; stored dtype {}",
            c.paligemma.name, c.expert.name, a.width, a.mlp_dim, c.dtype
        ),
        ModelConfig::Gr00t(_) => {}
    }
    let action_cols = match config {
        ModelConfig::SmolVla(c) => c.action_feature_dim,
        ModelConfig::Pi0(c) => c.action_feature_dim,
        ModelConfig::Gr00t(_) => None,
    };
    println!(
        "  chunk T = {}, max_action_dim A = {}{}{}",
        a.horizon,
        a.action_dim,
        action_cols.map(|n| format!(" (LeRobot keeps the first {n})")).unwrap_or_default(),
        if a.state_row() {
            format!(", max_state_dim = {} (state row)", a.max_state_dim)
        } else {
            String::new()
        }
    );
    println!(
        "  {} layers: {} heads, {} KV heads × {} dims; RMSNorm eps {:e}",
        a.layers, a.heads, a.kv_heads, a.head_dim, a.eps
    );
    let cross: Vec<usize> = (0..a.layers).filter(|&l| !a.self_attention[l]).collect();
    if !cross.is_empty() {
        println!("  cross-attention layers (prefix K/V through the expert's k/v projections): {cross:?}");
    }
    println!("  self-attention layers (perturbable by ACG): {:?}", info.self_attention_blocks);
    println!(
        "  OBS: prefix_keys / prefix_values [L = {}, B, P, G = {}, d = {}], prefix_mask [B, P]{}",
        a.layers,
        a.kv_heads,
        a.head_dim,
        if a.state_row() { format!(", state [B, ≤ {}]", a.max_state_dim) } else { String::new() }
    );
    println!("  default steps N = {} (t from 1 to 0, dt = −1/N)", a.default_steps);
}

/// `acg info`'s lines for a GR00T head.
fn info_gr00t(ck: &Checkpoint, spec: &ModelSpec, c: &HeadConfig) {
    match (&c.tensor_layout, &c.base_model) {
        (TensorLayout::Isaac, _) => println!("  layout: Isaac-GR00T ({TENSOR_PREFIX}*)"),
        (TensorLayout::LeRobot, base) => {
            let from = match base {
                Some(BaseModel::Folder(p)) => format!("base config {}", p.display()),
                Some(BaseModel::Released(id)) => {
                    format!("the released config of {id}, widths from the tensors")
                }
                None => "the policy's config".into(),
            };
            println!("  layout: LeRobot saved policy ({LEROBOT_TENSOR_PREFIX}*), head config from {from}")
        }
    }
    println!(
        "  embodiments E = {} (config max_num_embodiments = {})",
        ck.num_embodiments, c.max_num_embodiments
    );
    let history = match c.state_history_length {
        1 => String::new(),
        n => format!(" × state_history_length {n} = {}", c.state_width()),
    };
    println!(
        "  action_dim A = {}, action_horizon T = {}, max_state_dim = {}{history}",
        c.action_dim, c.action_horizon, c.max_state_dim
    );
    let vl_sa = match &c.vl_self_attention {
        Some(v) => {
            format!("{} blocks, {} heads × {}", v.num_layers, v.num_attention_heads, v.attention_head_dim)
        }
        None => "none".into(),
    };
    println!(
        "  VL tokens: width C = {}; vlln (affine LayerNorm): {}; VL self-attention (once per chunk): {vl_sa}",
        c.vl_width(),
        if c.use_vlln { "yes" } else { "no" },
    );
    println!(
        "  DiT: {} blocks, {} heads × {} = D {}, hidden H = {}, cross-attention K/V width {}",
        c.dit.num_layers,
        c.dit.num_attention_heads,
        c.dit.attention_head_dim,
        c.d(),
        c.hidden_size,
        c.dit.cross_attention_dim
    );
    let future = match c.num_future_tokens {
        0 => String::new(),
        f => format!(" + {f} future tokens"),
    };
    println!("  DiT sequence: state token{future} + {} action tokens = {}", c.action_horizon, c.seq_len());
    for kind in [BlockKind::CrossAll, BlockKind::CrossNonImage, BlockKind::CrossImage] {
        let blocks = c.blocks_of(kind);
        if !blocks.is_empty() {
            println!("  cross-attention to {}: blocks {blocks:?}", kind.describe());
        }
    }
    match c.attend_text_every_n_blocks {
        Some(n) => println!(
            "  AlternateVLDiT (attend_text_every_n_blocks = {n}): observations need vl_attention_mask and image_mask [B, S]"
        ),
        None => println!(
            "  observation masks: not used (every VL token is attended to, as upstream; a padding mask is refused)"
        ),
    }
    if c.mask_token {
        println!("  mask_token: present (training-time state dropout; unused at inference)");
    }
    println!("  self-attention blocks (perturbable by ACG): {:?}", spec.info.self_attention_blocks);
    println!("  default steps N = {}, time buckets = {}", c.num_inference_timesteps, c.num_timestep_buckets);
}
