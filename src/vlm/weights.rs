//! The VLM's tensors in LeRobot's saved policy: their names, the list a config implies, the
//! validation against the files, and the token-embedding table, which stays memory-mapped (only the
//! rows of a request's tokens are ever read: PaliGemma's is 257152 × 2048).

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use safetensors::Dtype;

use super::config::{ConnectorConfig, PrefixStyle, VlmConfig};
use crate::error::{Error, Result};
use crate::models::expert::ExpertKind;
use crate::models::ModelConfig;
use crate::weights::{HostData, HostTensor, TensorFiles};

/// Where a family keeps its VLM in LeRobot's `model.safetensors`.
struct Layout {
    /// Vision tower (`embeddings.…`, `encoder.layers.{i}.…`, `post_layernorm.…`).
    vision: &'static str,
    /// Connector / projector prefix.
    connector: &'static str,
    /// Text model (`layers.{l}.…`).
    text: &'static str,
    /// The token embedding, under each name it may be saved as (exactly one must be present).
    embed: &'static [&'static str],
    /// Tensors of the VLM the prefix never uses (the final norm, the LM head).
    unused: &'static [&'static str],
    /// Everything under these prefixes belongs to the VLM.
    wanted: &'static [&'static str],
}

const SMOLVLM: Layout = Layout {
    vision: "model.vlm_with_expert.vlm.model.vision_model.",
    connector: "model.vlm_with_expert.vlm.model.connector.modality_projection.proj.",
    text: "model.vlm_with_expert.vlm.model.text_model.",
    embed: &["model.vlm_with_expert.vlm.model.text_model.embed_tokens.weight"],
    unused: &[
        "model.vlm_with_expert.vlm.model.text_model.norm.weight",
        "model.vlm_with_expert.vlm.lm_head.weight",
    ],
    wanted: &["model.vlm_with_expert.vlm.", "model.state_proj."],
};

/// A saved π0 holds only one of PaliGemma's tied pair: `lm_head.weight` (safetensors keeps the
/// first name of shared storage); transformers' own saves keep `embed_tokens.weight`.
const PALIGEMMA: Layout = Layout {
    vision: "model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.",
    connector: "model.paligemma_with_expert.paligemma.model.multi_modal_projector.linear.",
    text: "model.paligemma_with_expert.paligemma.model.language_model.",
    embed: &[
        "model.paligemma_with_expert.paligemma.lm_head.weight",
        "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight",
    ],
    unused: &["model.paligemma_with_expert.paligemma.model.language_model.norm.weight"],
    wanted: &["model.paligemma_with_expert.paligemma."],
};

fn layout(kind: ExpertKind) -> &'static Layout {
    match kind {
        ExpertKind::SmolVla => &SMOLVLM,
        ExpertKind::Pi0 | ExpertKind::Pi05 => &PALIGEMMA,
    }
}

/// Whether a tensor (full name) belongs to the VLM prefix of `kind` (used or known-unused).
pub fn is_vlm_tensor(kind: ExpertKind, full: &str) -> bool {
    layout(kind).wanted.iter().any(|p| full.starts_with(p))
}

/// Every tensor the prefix runs, by canonical short name (`vision.…`, `connector.…`, `text.…`,
/// `state_proj.…`), with its full name in the file and its shape. The embedding table is not listed
/// (see [`VlmCheckpoint`]).
pub fn expected_tensors(c: &VlmConfig) -> Vec<(String, String, Vec<usize>)> {
    let lay = layout(c.kind);
    let (v, t) = (&c.vision, &c.text);
    let mut out = Vec::new();
    let mut push = |short: String, full: String, shape: Vec<usize>| out.push((short, full, shape));
    let d = v.hidden;
    push(
        "vision.patch.weight".into(),
        format!("{}embeddings.patch_embedding.weight", lay.vision),
        vec![d, 3, v.patch, v.patch],
    );
    push("vision.patch.bias".into(), format!("{}embeddings.patch_embedding.bias", lay.vision), vec![d]);
    push(
        "vision.pos".into(),
        format!("{}embeddings.position_embedding.weight", lay.vision),
        vec![v.grid() * v.grid(), d],
    );
    for i in 0..v.layers {
        let f = format!("{}encoder.layers.{i}.", lay.vision);
        for (n, o, inp) in [
            ("self_attn.q_proj", d, d),
            ("self_attn.k_proj", d, d),
            ("self_attn.v_proj", d, d),
            ("self_attn.out_proj", d, d),
            ("mlp.fc1", v.intermediate, d),
            ("mlp.fc2", d, v.intermediate),
        ] {
            push(format!("vision.{i}.{n}.weight"), format!("{f}{n}.weight"), vec![o, inp]);
            push(format!("vision.{i}.{n}.bias"), format!("{f}{n}.bias"), vec![o]);
        }
        for n in ["layer_norm1", "layer_norm2"] {
            push(format!("vision.{i}.{n}.weight"), format!("{f}{n}.weight"), vec![d]);
            push(format!("vision.{i}.{n}.bias"), format!("{f}{n}.bias"), vec![d]);
        }
    }
    push("vision.post_layernorm.weight".into(), format!("{}post_layernorm.weight", lay.vision), vec![d]);
    push("vision.post_layernorm.bias".into(), format!("{}post_layernorm.bias", lay.vision), vec![d]);
    match c.connector {
        ConnectorConfig::PixelShuffle { factor } => push(
            "connector.weight".into(),
            format!("{}weight", lay.connector),
            vec![t.hidden, d * factor * factor],
        ),
        ConnectorConfig::Projector => {
            push("connector.weight".into(), format!("{}weight", lay.connector), vec![t.hidden, d]);
            push("connector.bias".into(), format!("{}bias", lay.connector), vec![t.hidden]);
        }
    }
    let (q, kv) = (t.heads * t.head_dim, t.kv_heads * t.head_dim);
    for l in 0..t.layers {
        let f = format!("{}layers.{l}.", lay.text);
        for (n, o, inp) in [
            ("self_attn.q_proj", q, t.hidden),
            ("self_attn.k_proj", kv, t.hidden),
            ("self_attn.v_proj", kv, t.hidden),
            ("self_attn.o_proj", t.hidden, q),
            ("mlp.gate_proj", t.intermediate, t.hidden),
            ("mlp.up_proj", t.intermediate, t.hidden),
            ("mlp.down_proj", t.hidden, t.intermediate),
        ] {
            push(format!("text.{l}.{n}.weight"), format!("{f}{n}.weight"), vec![o, inp]);
        }
        for n in ["input_layernorm", "post_attention_layernorm"] {
            push(format!("text.{l}.{n}.weight"), format!("{f}{n}.weight"), vec![t.hidden]);
        }
    }
    if let PrefixStyle::SmolVla { max_state_dim, .. } = c.prefix {
        push("state_proj.weight".into(), "model.state_proj.weight".into(), vec![t.hidden, max_state_dim]);
        push("state_proj.bias".into(), "model.state_proj.bias".into(), vec![t.hidden]);
    }
    out
}

/// The token-embedding table: rows read on demand, in the file's dtype, converted to f32.
pub enum EmbeddingTable {
    /// A checkpoint's table, memory-mapped.
    Mapped { files: TensorFiles, name: String, rows: usize, cols: usize },
    /// A table held in memory (synthetic weights, tests).
    Host { rows: usize, cols: usize, data: HostData },
}

impl EmbeddingTable {
    pub fn rows(&self) -> usize {
        match self {
            EmbeddingTable::Mapped { rows, .. } | EmbeddingTable::Host { rows, .. } => *rows,
        }
    }
    pub fn cols(&self) -> usize {
        match self {
            EmbeddingTable::Mapped { cols, .. } | EmbeddingTable::Host { cols, .. } => *cols,
        }
    }
    /// Rows `ids` (each < [`EmbeddingTable::rows`]) as f32, concatenated.
    pub fn gather(&self, ids: &[usize]) -> Result<Vec<f32>> {
        match self {
            EmbeddingTable::Mapped { files, name, cols, .. } => files.read_rows(name, ids, *cols),
            EmbeddingTable::Host { cols, data, .. } => {
                let mut out = Vec::with_capacity(ids.len() * cols);
                for &i in ids {
                    let r = i * cols..(i + 1) * cols;
                    match data {
                        HostData::F32(v) => out.extend_from_slice(&v[r]),
                        HostData::Bf16(v) => {
                            out.extend(v[r].iter().map(|&b| half::bf16::from_bits(b).to_f32()))
                        }
                        HostData::F16(v) => {
                            out.extend(v[r].iter().map(|&b| half::f16::from_bits(b).to_f32()))
                        }
                    }
                }
                Ok(out)
            }
        }
    }
}

/// The VLM's host weights: every tensor of [`expected_tensors`] by short name, and the table.
pub struct VlmWeights {
    pub config: VlmConfig,
    pub tensors: HashMap<String, HostTensor>,
    pub embeddings: EmbeddingTable,
}

impl VlmWeights {
    /// Removes and returns a tensor (weights move into the backend without a copy).
    pub fn take(&mut self, name: &str) -> Result<HostTensor> {
        self.tensors
            .remove(name)
            .ok_or_else(|| Error::Internal(format!("VLM tensor `{name}` was not loaded")))
    }
}

/// The VLM part of an opened checkpoint folder: config and validated headers, nothing read yet.
pub struct VlmCheckpoint {
    pub config: VlmConfig,
    files: TensorFiles,
    /// (short name, full name) of every tensor to load.
    selected: Vec<(String, String)>,
    /// The embedding table's full name and shape.
    embed: (String, usize, usize),
}

impl VlmCheckpoint {
    /// Opens the VLM tensors of the checkpoint folder `dir` (whose config.json gave `model`) and
    /// validates them against the VLM config: every expected tensor present, F32/BF16/F16, the
    /// expected shape, the embedding table once under one of its names, nothing unexpected under
    /// the VLM's prefixes. `tokenizer` overrides the folder's tokenizer.json (SmolVLA's special
    /// tokens). Errors name the file and tensor.
    pub fn open(dir: &Path, model: &ModelConfig, tokenizer: Option<&Path>) -> Result<Self> {
        let config = VlmConfig::from_model(model, Some(dir), tokenizer)?;
        let kind = config.kind;
        let files = TensorFiles::open(dir, &|n| is_vlm_tensor(kind, n)).map_err(|e| match e {
            Error::Checkpoint { path, msg } if msg.contains("names none of the model's tensors") => {
                Error::Checkpoint {
                    path,
                    msg: format!(
                        "{msg}: the VLM's tensors are not in this checkpoint (an expert-only export?)"
                    ),
                }
            }
            e => e,
        })?;
        let lay = layout(kind);
        let family = kind.name();
        let mut used = BTreeSet::new();
        let mut selected = Vec::new();
        let check = |full: &str, info: &crate::weights::TensorInfo, shape: &[usize]| -> Result<()> {
            if !matches!(info.dtype, Dtype::F32 | Dtype::BF16 | Dtype::F16) {
                return Err(Error::tensor(
                    files.path_of(info),
                    full,
                    format!("unsupported dtype {:?} (expected F32, BF16 or F16)", info.dtype),
                ));
            }
            if info.shape != shape {
                return Err(Error::tensor(
                    files.path_of(info),
                    full,
                    format!(
                        "expected shape {shape:?}, found {:?} (the VLM config ({}) and the tensors disagree)",
                        info.shape, config.source
                    ),
                ));
            }
            Ok(())
        };
        for (short, full, shape) in expected_tensors(&config) {
            let Some(info) = files.get(&full) else {
                return Err(Error::checkpoint(
                    dir,
                    format!("missing {family} VLM tensor `{full}` (expected shape {shape:?})"),
                ));
            };
            check(&full, info, &shape)?;
            used.insert(full.clone());
            selected.push((short, full));
        }
        let found: Vec<&str> = lay.embed.iter().copied().filter(|n| files.get(n).is_some()).collect();
        let embed = match found.as_slice() {
            [one] => {
                let info = files.get(one).expect("found");
                let (rows, cols) = match info.shape.as_slice() {
                    [r, c] if *c == config.text.hidden && *r > 0 => (*r, *c),
                    s => {
                        return Err(Error::tensor(
                            files.path_of(info),
                            one,
                            format!("expected shape [vocab, {}], found {s:?}", config.text.hidden),
                        ))
                    }
                };
                check(one, info, &[rows, cols])?;
                used.insert(one.to_string());
                (one.to_string(), rows, cols)
            }
            [] => {
                return Err(Error::checkpoint(
                    dir,
                    format!("missing {family} token embedding: none of `{}`", lay.embed.join("`, `")),
                ))
            }
            [a, b, ..] => {
                let info = files.get(b).expect("found");
                return Err(Error::tensor(
                    files.path_of(info),
                    b,
                    format!("names the token embedding as `{a}` does: keep one of them"),
                ));
            }
        };
        for n in lay.unused {
            used.insert(n.to_string());
        }
        if let Some((extra, info)) = files.iter().find(|(n, _)| !used.contains(n.as_str())) {
            return Err(Error::tensor(
                files.path_of(info),
                extra,
                format!(
                    "unexpected {family} VLM tensor: the VLM config ({}) does not describe it",
                    config.source
                ),
            ));
        }
        Ok(VlmCheckpoint { config, files, selected, embed })
    }

    /// (parameters, bytes as stored) of the tensors the prefix runs, embedding table included.
    pub fn size(&self) -> (u64, u64) {
        let mut params = 0u64;
        let mut bytes = 0u64;
        let names = self.selected.iter().map(|(_, f)| f.as_str()).chain([self.embed.0.as_str()]);
        for n in names {
            if let Some(t) = self.files.get(n) {
                let p = t.shape.iter().product::<usize>() as u64;
                params += p;
                bytes += p * t.dtype.bitsize() as u64 / 8;
            }
        }
        (params, bytes)
    }

    /// (parameters, bytes) of the embedding table alone (memory-mapped, not loaded).
    pub fn embedding_size(&self) -> (u64, u64) {
        let t = self.files.get(&self.embed.0).expect("validated");
        let p = (self.embed.1 * self.embed.2) as u64;
        (p, p * t.dtype.bitsize() as u64 / 8)
    }

    /// Dtypes of the VLM's tensors (for `acg info`).
    pub fn dtypes(&self) -> BTreeSet<String> {
        self.selected
            .iter()
            .filter_map(|(_, f)| self.files.get(f))
            .map(|t| format!("{:?}", t.dtype))
            .collect()
    }

    /// `acg info`'s lines: the networks, their parameters and bytes as stored, and the memory
    /// the loaded weights take in f32 and in 16 bits (the embedding table stays mapped).
    pub fn describe(&self) -> Vec<String> {
        let c = &self.config;
        let (v, t) = (&c.vision, &c.text);
        let conn = match c.connector {
            ConnectorConfig::PixelShuffle { factor } => {
                format!("pixel shuffle ×{factor} + modality_projection")
            }
            ConnectorConfig::Projector => "multi_modal_projector".into(),
        };
        let flavour = match t.flavour {
            super::config::LmFlavour::Llama => "Llama",
            super::config::LmFlavour::Gemma => "Gemma",
        };
        let side = v.image_size;
        let (params, bytes) = self.size();
        let (ep, eb) = self.embedding_size();
        let mb = |b: u64| crate::io::human_bytes(b);
        vec![
            format!(
                "VLM prefix ({}): SigLIP {} layers × {} ({} heads, MLP {}), {side}² images in {}² patches → {} tokens per camera; {conn}; {flavour} {} layers × {} ({} heads, {} KV × {}, MLP {})",
                c.kind.name(),
                v.layers,
                v.hidden,
                v.heads,
                v.intermediate,
                v.patch,
                c.tokens_per_image(side),
                t.layers,
                t.hidden,
                t.heads,
                t.kv_heads,
                t.head_dim,
                t.intermediate
            ),
            format!("  VLM config: {}", c.source),
            format!(
                "  VLM tensors: {params} parameters, {} as stored ({}); token embedding {} × {} ({} of it) stays memory-mapped",
                mb(bytes),
                self.dtypes().into_iter().collect::<Vec<_>>().join(", "),
                self.embed.1,
                self.embed.2,
                mb(eb)
            ),
            format!(
                "  VLM memory when loaded: {} in f32, {} with 16-bit weights (bf16 CPU / f16 GPU), plus its per-pass buffers",
                mb((params - ep) * 4),
                mb((params - ep) * 2)
            ),
        ]
    }

    /// Reads every tensor but the embedding table (which stays mapped) in its stored dtype.
    /// Token ids the embedding table holds (the text model's vocabulary), from its header.
    pub fn vocab_size(&self) -> usize {
        self.embed.1
    }

    /// [`super::check_inputs`] against this checkpoint, before any weight is read.
    pub fn check(&self, x: &super::PrefixInputs) -> Result<()> {
        super::check_inputs(&self.config, self.vocab_size(), x)
    }

    pub fn load(self) -> Result<VlmWeights> {
        let full: Vec<&str> = self.selected.iter().map(|(_, f)| f.as_str()).collect();
        let read = self.files.read(&full)?;
        let tensors = self.selected.iter().map(|(s, _)| s.clone()).zip(read).collect();
        let (name, rows, cols) = self.embed;
        Ok(VlmWeights {
            config: self.config,
            tensors,
            embeddings: EmbeddingTable::Mapped { files: self.files, name, rows, cols },
        })
    }
}
