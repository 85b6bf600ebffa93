//! π0 / π0.5 configs: LeRobot's `config.json` (`type: pi0` / `pi05`) and the Gemma variant sizes
//! (LeRobot's closed `get_gemma_config` table, then `gemma_variants.json` next to config.json).

use std::path::Path;

use serde_json::Value;

use crate::backend::Activation;
use crate::error::{Error, Result};
use crate::models::expert::{
    common_checks, json_f64, json_str, json_usize, ExpertArch, ExpertKind, NormStyle, RopeStyle,
};

/// Gemma RMSNorm's epsilon (transformers' GemmaConfig default, which openpi's expert keeps).
pub const GEMMA_RMS_EPS: f32 = 1e-6;

/// One row of LeRobot's `get_gemma_config` table.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GemmaVariant {
    pub name: String,
    pub width: usize,
    pub depth: usize,
    pub mlp_dim: usize,
    pub num_heads: usize,
    pub num_kv_heads: usize,
    pub head_dim: usize,
}

/// LeRobot 0.4.4's `get_gemma_config` (openpi's `gemma.get_config`): (name, width, depth,
/// mlp_dim, heads, kv_heads, head_dim).
pub const BUILTIN_VARIANTS: [(&str, usize, usize, usize, usize, usize, usize); 2] =
    [("gemma_300m", 1024, 18, 4096, 8, 1, 256), ("gemma_2b", 2048, 18, 16_384, 8, 1, 256)];

fn builtin(name: &str) -> Option<GemmaVariant> {
    BUILTIN_VARIANTS.iter().find(|v| v.0 == name).map(
        |&(n, width, depth, mlp_dim, num_heads, num_kv_heads, head_dim)| GemmaVariant {
            name: n.into(),
            width,
            depth,
            mlp_dim,
            num_heads,
            num_kv_heads,
            head_dim,
        },
    )
}

#[derive(Debug, Clone, PartialEq)]
pub struct Pi0Config {
    pub paligemma: GemmaVariant,
    pub expert: GemmaVariant,
    /// `float32` or `bfloat16` (the stored dtype; the engine computes in f32 either way).
    pub dtype: String,
    pub action_feature_dim: Option<usize>,
    /// `image_resolution` (height, width): the size the prefix's images have (LeRobot resizes to it).
    pub image_resolution: (usize, usize),
    /// `tokenizer_max_length`.
    pub tokenizer_max_length: usize,
    /// `empty_cameras`: extra always-missing cameras (masked −1 images).
    pub empty_cameras: usize,
    pub arch: ExpertArch,
}

impl Pi0Config {
    /// Parses config.json's root for `kind` (π0 or π0.5); `dir` holds `gemma_variants.json`.
    pub fn from_json(root: &Value, dir: Option<&Path>, kind: ExpertKind) -> Result<Self> {
        let cfg_path = dir.map(|d| d.join("config.json")).unwrap_or_else(|| "config.json".into());
        let cfg_err = |msg: String| Error::Config { path: cfg_path.clone(), msg };
        let s = "";
        let us = |k: &str, d: usize| json_usize(root, s, k).map(|v| v.unwrap_or(d)).map_err(cfg_err);
        let chunk_size = us("chunk_size", 50)?;
        let max_action_dim = us("max_action_dim", 32)?;
        let max_state_dim = us("max_state_dim", 32)?;
        let steps = us("num_inference_steps", 10)?;
        let min_period = json_f64(root, s, "min_period").map_err(cfg_err)?.unwrap_or(4e-3);
        let max_period = json_f64(root, s, "max_period").map_err(cfg_err)?.unwrap_or(4.0);
        let dtype = json_str(root, s, "dtype").map_err(cfg_err)?.unwrap_or("float32").to_string();
        if dtype != "float32" && dtype != "bfloat16" {
            return Err(cfg_err(format!(
                "`dtype` must be \"float32\" or \"bfloat16\", found \"{}\"",
                crate::error::escape(&dtype)
            )));
        }
        common_checks(root, max_action_dim).map_err(cfg_err)?;
        let pg = json_str(root, s, "paligemma_variant").map_err(cfg_err)?.unwrap_or("gemma_2b").to_string();
        let ex =
            json_str(root, s, "action_expert_variant").map_err(cfg_err)?.unwrap_or("gemma_300m").to_string();
        let paligemma = variant(&pg, "paligemma_variant", dir, &cfg_path)?;
        let expert = variant(&ex, "action_expert_variant", dir, &cfg_path)?;
        // The expert's layer l attends over [prefix K/V of PaliGemma layer l; its own]: the two
        // stacks must agree on depth and attention geometry.
        if paligemma.depth != expert.depth
            || paligemma.num_kv_heads != expert.num_kv_heads
            || paligemma.head_dim != expert.head_dim
        {
            return Err(cfg_err(format!(
                "paligemma_variant `{}` (depth {}, {} KV heads × {}) and action_expert_variant `{}` (depth {}, {} × {}) must have the same depth, KV heads and head_dim",
                paligemma.name, paligemma.depth, paligemma.num_kv_heads, paligemma.head_dim,
                expert.name, expert.depth, expert.num_kv_heads, expert.head_dim
            )));
        }
        let arch = ExpertArch {
            kind,
            layers: expert.depth,
            self_attention: vec![true; expert.depth],
            width: expert.width,
            heads: expert.num_heads,
            kv_heads: expert.num_kv_heads,
            head_dim: expert.head_dim,
            mlp_dim: expert.mlp_dim,
            horizon: chunk_size,
            action_dim: max_action_dim,
            max_state_dim: if kind == ExpertKind::Pi0 { max_state_dim } else { 0 },
            norm: if kind == ExpertKind::Pi05 { NormStyle::AdaRms } else { NormStyle::OnePlusWeight },
            eps: GEMMA_RMS_EPS,
            act: Activation::GeluTanh,
            rope: RopeStyle::Gemma,
            min_period,
            max_period,
            default_steps: steps,
            causal: false,
        };
        arch.validate().map_err(cfg_err)?;
        if kind == ExpertKind::Pi0 && max_state_dim == 0 {
            return Err(cfg_err(
                "`max_state_dim` must be positive for π0 (its expert embeds the state)".into(),
            ));
        }
        let action_feature_dim =
            root.pointer("/output_features/action/shape/0").and_then(|v| v.as_u64()).map(|v| v as usize);
        // LeRobot's default (224, 224); PI0Pytorch refuses a non-square one.
        let image_resolution = match root.get("image_resolution") {
            None | Some(Value::Null) => (224, 224),
            Some(v) => v
                .as_array()
                .filter(|a| a.len() == 2)
                .and_then(|a| Some((a[0].as_u64()? as usize, a[1].as_u64()? as usize)))
                .filter(|&(h, w)| h == w && h > 0 && h <= 1 << 14)
                .ok_or_else(|| {
                    cfg_err(format!(
                        "`image_resolution` must be [size, size] (PaliGemma takes square images), found {v}"
                    ))
                })?,
        };
        let tokenizer_max_length = match kind {
            ExpertKind::Pi05 => us("tokenizer_max_length", 200)?,
            _ => us("tokenizer_max_length", 48)?,
        };
        let empty_cameras = us("empty_cameras", 0)?;
        Ok(Pi0Config {
            paligemma,
            expert,
            dtype,
            action_feature_dim,
            image_resolution,
            tokenizer_max_length,
            empty_cameras,
            arch,
        })
    }

    /// The released π0 / π0.5 shapes (PaliGemma gemma_2b + expert gemma_300m, chunk 50, 32
    /// action and state dims, 10 steps).
    pub fn base(kind: ExpertKind) -> Self {
        let root = serde_json::json!({"type": kind.config_type()});
        Pi0Config::from_json(&root, None, kind).expect("the built-in π0 config is valid")
    }
}

/// The side file of a π0 / π0.5 checkpoint folder with Gemma variants the built-in table lacks.
pub const GEMMA_VARIANTS_FILE: &str = "gemma_variants.json";

/// A Gemma variant by name: the built-in table first, then `gemma_variants.json`
/// (`{"variants": {name: {width, depth, mlp_dim, num_heads, num_kv_heads, head_dim}}}`), else an
/// error naming the variant. A file entry for a built-in name must agree with the table.
fn variant(name: &str, key: &str, dir: Option<&Path>, cfg_path: &Path) -> Result<GemmaVariant> {
    let file = dir.map(|d| d.join(GEMMA_VARIANTS_FILE)).filter(|p| crate::io::exists(p));
    let from_file = match &file {
        Some(p) => {
            let root = crate::models::read_config_json(p)?;
            let err = |msg: String| Error::Config { path: p.clone(), msg };
            match root.get("variants").and_then(|v| v.get(name)) {
                None => None,
                Some(v) => {
                    let scope = format!("variants.{name}.");
                    let need = |k: &str| -> Result<usize> {
                        json_usize(v, &scope, k)
                            .map_err(err)?
                            .ok_or_else(|| err(format!("missing key `{scope}{k}`")))
                    };
                    let g = GemmaVariant {
                        name: name.into(),
                        width: need("width")?,
                        depth: need("depth")?,
                        mlp_dim: need("mlp_dim")?,
                        num_heads: need("num_heads")?,
                        num_kv_heads: need("num_kv_heads")?,
                        head_dim: need("head_dim")?,
                    };
                    // Its sizes are checked here, so that a bad one names this file, not config.json:
                    // the expert's own checks on a released arch with this variant's sizes.
                    let probe = ExpertArch {
                        layers: g.depth,
                        self_attention: vec![true; g.depth.min(1025)],
                        width: g.width,
                        heads: g.num_heads,
                        kv_heads: g.num_kv_heads,
                        head_dim: g.head_dim,
                        mlp_dim: g.mlp_dim,
                        ..Pi0Config::base(ExpertKind::Pi0).arch
                    };
                    probe
                        .validate()
                        .map_err(|m| err(format!("variant `{}`: {m}", crate::error::escape(name))))?;
                    Some(g)
                }
            }
        }
        None => None,
    };
    match (builtin(name), from_file) {
        (Some(b), Some(f)) if b != f => Err(Error::Config {
            path: file.expect("read"),
            msg: format!("variant `{name}` disagrees with LeRobot's built-in sizes {b:?}"),
        }),
        (Some(b), _) => Ok(b),
        (None, Some(f)) => Ok(f),
        (None, None) => Err(Error::Config {
            path: cfg_path.to_path_buf(),
            msg: format!(
                "`{key}` \"{}\" is not a known Gemma variant (built-in: gemma_300m, gemma_2b; others go in gemma_variants.json next to config.json)",
                crate::error::escape(name)
            ),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_shapes() {
        for kind in [ExpertKind::Pi0, ExpertKind::Pi05] {
            let c = Pi0Config::base(kind);
            let a = &c.arch;
            assert_eq!(
                (a.layers, a.width, a.mlp_dim, a.heads, a.kv_heads, a.head_dim),
                (18, 1024, 4096, 8, 1, 256)
            );
            assert_eq!(crate::models::expert::default_acg_layers(a), vec![8, 9, 10]);
        }
    }
}
