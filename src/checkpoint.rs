//! Opening a checkpoint folder: `config.json` plus `model.safetensors` or the shards listed in
//! `model.safetensors.index.json`.
//!
//! The config decides the model family ([`ModelConfig`]); the family decides which tensors it
//! runs (GR00T: the `action_head.*` ones), and only those are indexed and read, from memory-mapped
//! files: the backbone's gigabytes are never paged in. Everything is validated (names, shapes,
//! dtypes, config agreement) before a single weight is converted, so a bad file fails fast with an
//! error naming the problem.

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::models::{read_config_json, ModelConfig, ModelWeights, Recommendation};
use crate::weights::TensorFiles;

pub use crate::models::gr00t::expected_tensors;
pub use crate::weights::{HostData, HostTensor};

/// An opened (memory-mapped, header-validated) checkpoint whose weights are not yet read.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub model: ModelConfig,
    /// E, from the tensors.
    pub num_embodiments: usize,
    /// The `acg` settings the checkpoint's config.json recommends, if any.
    pub recommended: Option<Recommendation>,
    files: TensorFiles,
    /// (family's short name, full name) of every tensor to load.
    selected: Vec<(String, String)>,
}

impl Checkpoint {
    /// Opens and fully validates a checkpoint folder; reads headers only.
    pub fn open(dir: &Path) -> Result<Self> {
        const EXPECTED: &str =
            "not a checkpoint folder (expected a directory with config.json and model.safetensors)";
        let what = match crate::io::stat(dir) {
            Ok(m) if m.is_dir() => None,
            Ok(m) => Some(crate::io::describe_type(&m.file_type())),
            // A missing folder is a file error (OSError / ACG_STATUS_ERR_IO, as the README
            // promises for files), with the same one-line message as a folder of the wrong kind.
            Err(Error::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => {
                let msg = format!("does not exist: {EXPECTED}");
                return Err(Error::io(dir, std::io::Error::new(std::io::ErrorKind::NotFound, msg)));
            }
            Err(e) => return Err(e),
        };
        if let Some(what) = what {
            return Err(Error::checkpoint(dir, format!("{what}: {EXPECTED}")));
        }
        let config_path = dir.join("config.json");
        let root = read_config_json(&config_path)?;
        let cfg_err = |msg: String| Error::Config { path: config_path.clone(), msg };
        let mut model = ModelConfig::from_config_file(&root, &config_path)?;
        let recommended = Recommendation::from_json(&root).map_err(cfg_err)?;
        let files = TensorFiles::open(dir, &|name| model.wants(name))?;
        let (num_embodiments, selected) = model.validate(&files)?;
        let ck = Checkpoint { dir: dir.to_path_buf(), model, num_embodiments, recommended, files, selected };
        // A recommendation is every command's default: one that does not fit the model is as
        // broken as a malformed one.
        if let Some(r) = &ck.recommended {
            crate::guidance::Guidance::acg(r.scale, r.blocks.clone()).validate(&ck.spec().info).map_err(
                |e| Error::Config { path: config_path.clone(), msg: format!("`acg` recommendation: {e}") },
            )?;
        }
        Ok(ck)
    }

    /// The model as far as its config and headers tell: enough to check a request.
    pub fn spec(&self) -> crate::models::ModelSpec {
        crate::models::ModelSpec::new(self.model.clone(), self.num_embodiments, self.recommended.as_ref())
    }

    /// The GR00T head config (every checkpoint this engine opens today is a GR00T one).
    pub fn gr00t_config(&self) -> Option<&crate::models::HeadConfig> {
        self.model.gr00t()
    }

    /// Reads every selected tensor in its stored dtype (the only pages of the files that get read).
    pub fn load(&self) -> Result<ModelWeights> {
        let full: Vec<&str> = self.selected.iter().map(|(_, f)| f.as_str()).collect();
        let read = self.files.read(&full)?;
        let tensors: HashMap<_, _> = self.selected.iter().map(|(s, _)| s.clone()).zip(read).collect();
        Ok(ModelWeights {
            config: self.model.clone(),
            num_embodiments: self.num_embodiments,
            tensors,
            recommended: self.recommended.clone(),
        })
    }

    /// Dtypes found among the model's tensors (for `acg info`).
    pub fn dtypes(&self) -> BTreeSet<String> {
        self.selected
            .iter()
            .filter_map(|(_, f)| self.files.get(f))
            .map(|t| format!("{:?}", t.dtype))
            .collect()
    }

    /// Number of the model's parameters.
    pub fn num_parameters(&self) -> usize {
        self.selected
            .iter()
            .filter_map(|(_, f)| self.files.get(f))
            .map(|t| t.shape.iter().product::<usize>())
            .sum()
    }

    /// The tensors of the folder the model does not run, grouped by name prefix (up to the first
    /// numbered component, at most 5 components): (prefix, tensors, parameters where the headers were
    /// read, whether some of the group's shapes are unknown because only an index names them).
    pub fn skipped_groups(&self) -> Vec<(String, usize, u64, bool)> {
        let mut groups: std::collections::BTreeMap<String, (usize, u64, bool)> = Default::default();
        for (name, shape) in self.files.skipped() {
            let parts: Vec<&str> = name.split('.').collect();
            let cut = parts.iter().position(|p| p.chars().all(|c| c.is_ascii_digit())).unwrap_or(parts.len());
            let cut = cut.min(5).min(parts.len().saturating_sub(1)).max(1);
            let key = format!("{}.*", parts[..cut].join("."));
            let g = groups.entry(key).or_default();
            g.0 += 1;
            match shape {
                Some(s) => g.1 += s.iter().product::<usize>() as u64,
                None => g.2 = true,
            }
        }
        groups.into_iter().map(|(k, (n, p, u))| (k, n, p, u)).collect()
    }

    /// The safetensors files holding the model's tensors.
    pub fn files(&self) -> impl Iterator<Item = &Path> {
        self.files.files()
    }

    /// Every file the model is read from: config.json, the index if any, and the shards (the CLI
    /// never lets an output overwrite one of them).
    pub fn read_paths(&self) -> Vec<PathBuf> {
        let mut v = vec![self.dir.join("config.json")];
        v.extend(self.model.other_config_files(&self.dir));
        let index = self.dir.join("model.safetensors.index.json");
        if crate::io::exists(&index) {
            v.push(index);
        }
        v.extend(self.files().map(Path::to_path_buf));
        v
    }
}

/// Opens, validates and loads a checkpoint folder in one call.
pub fn load_checkpoint(dir: &Path) -> Result<ModelWeights> {
    Checkpoint::open(dir)?.load()
}
