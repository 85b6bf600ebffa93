//! Host-side weights as the files hold them, and the safetensors files of a checkpoint folder.
//!
//! [`TensorFiles`] memory-maps `model.safetensors` (or the shards of `model.safetensors.index.json`)
//! and indexes the headers of the tensors a model family asks for; nothing else of the files is
//! ever read, so a backbone's gigabytes are never paged in. [`HostTensor`] keeps the file's dtype
//! (f32, bf16 or f16): a backend converts once, to what it stores, so a bf16 checkpoint never needs
//! an f32 copy of every weight on the host.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};

use crate::error::{Error, Result};

/// A tensor's values in the dtype they were stored in (little-endian bits for the 16-bit types).
#[derive(Debug, Clone, PartialEq)]
pub enum HostData {
    F32(Vec<f32>),
    Bf16(Vec<u16>),
    F16(Vec<u16>),
}

impl HostData {
    pub fn len(&self) -> usize {
        match self {
            HostData::F32(v) => v.len(),
            HostData::Bf16(v) | HostData::F16(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The values as f32 (exact: every bf16 and f16 value is an f32).
    pub fn to_f32(&self) -> Vec<f32> {
        match self {
            HostData::F32(v) => v.clone(),
            HostData::Bf16(v) => v.iter().map(|&b| half::bf16::from_bits(b).to_f32()).collect(),
            HostData::F16(v) => v.iter().map(|&b| half::f16::from_bits(b).to_f32()).collect(),
        }
    }
    /// Like [`HostData::to_f32`], without a copy when the data already is f32.
    pub fn into_f32(self) -> Vec<f32> {
        match self {
            HostData::F32(v) => v,
            other => other.to_f32(),
        }
    }
    pub fn dtype_name(&self) -> &'static str {
        match self {
            HostData::F32(_) => "F32",
            HostData::Bf16(_) => "BF16",
            HostData::F16(_) => "F16",
        }
    }
    /// Splits every run of `chunk` values into its first `at` values and the rest, gathering each
    /// side in order (e.g. the halves of stacked matrices), in the stored dtype.
    pub fn split_chunks(self, chunk: usize, at: usize) -> (HostData, HostData) {
        fn split<T: Copy>(v: &[T], chunk: usize, at: usize) -> (Vec<T>, Vec<T>) {
            let n = v.len() / chunk.max(1);
            let (mut a, mut b) = (Vec::with_capacity(n * at), Vec::with_capacity(n * (chunk - at)));
            for c in v.chunks_exact(chunk) {
                a.extend_from_slice(&c[..at]);
                b.extend_from_slice(&c[at..]);
            }
            (a, b)
        }
        match self {
            HostData::F32(v) => {
                let (a, b) = split(&v, chunk, at);
                (HostData::F32(a), HostData::F32(b))
            }
            HostData::Bf16(v) => {
                let (a, b) = split(&v, chunk, at);
                (HostData::Bf16(a), HostData::Bf16(b))
            }
            HostData::F16(v) => {
                let (a, b) = split(&v, chunk, at);
                (HostData::F16(a), HostData::F16(b))
            }
        }
    }

    /// Index of the first NaN or infinity, if any.
    pub fn first_non_finite(&self) -> Option<usize> {
        match self {
            HostData::F32(v) => v.iter().position(|x| !x.is_finite()),
            // Exponent bits all ones: infinity or NaN.
            HostData::Bf16(v) => v.iter().position(|&b| b & 0x7F80 == 0x7F80),
            HostData::F16(v) => v.iter().position(|&b| b & 0x7C00 == 0x7C00),
        }
    }
    fn value_at(&self, i: usize) -> f32 {
        match self {
            HostData::F32(v) => v[i],
            HostData::Bf16(v) => half::bf16::from_bits(v[i]).to_f32(),
            HostData::F16(v) => half::f16::from_bits(v[i]).to_f32(),
        }
    }
}

/// A host tensor, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: HostData,
}

impl HostTensor {
    pub fn f32(shape: Vec<usize>, data: Vec<f32>) -> Self {
        HostTensor { shape, data: HostData::F32(data) }
    }
    pub fn to_f32(&self) -> Vec<f32> {
        self.data.to_f32()
    }
    pub fn into_f32(self) -> Vec<f32> {
        self.data.into_f32()
    }
}

/// Where one indexed tensor lives and what its header says.
#[derive(Debug, Clone)]
pub struct TensorInfo {
    pub file: usize,
    pub dtype: Dtype,
    pub shape: Vec<usize>,
}

/// The memory-mapped safetensors files of a checkpoint folder and the headers of the tensors a model
/// family selected (by full name).
pub struct TensorFiles {
    pub dir: PathBuf,
    files: Vec<(PathBuf, memmap2::Mmap)>,
    tensors: BTreeMap<String, TensorInfo>,
}

impl TensorFiles {
    /// Maps the folder's safetensors files and indexes every tensor whose full name `keep` accepts.
    /// Shards of an index that hold no such tensor are never opened (they may even be absent).
    pub fn open(dir: &Path, keep: &dyn Fn(&str) -> bool) -> Result<Self> {
        let shard_names = shard_files(dir, keep)?;
        let mut files = Vec::new();
        let mut tensors = BTreeMap::new();
        for (fi, name) in shard_names.iter().enumerate() {
            let path = dir.join(name);
            let mmap = map_file(&path)?;
            let st = SafeTensors::deserialize(&mmap)
                .map_err(|e| Error::checkpoint(&path, describe_st_error(&e)))?;
            for (tname, view) in st.tensors() {
                if !keep(&tname) {
                    continue;
                }
                if let Some(prev) = tensors.get(&tname).map(|t: &TensorInfo| t.file) {
                    let prev_path: &PathBuf = &dir.join(&shard_names[prev]);
                    return Err(Error::tensor(
                        &path,
                        &tname,
                        format!("also present in {}", prev_path.display()),
                    ));
                }
                tensors.insert(
                    tname,
                    TensorInfo { file: fi, dtype: view.dtype(), shape: view.shape().to_vec() },
                );
            }
            drop(st);
            files.push((path, mmap));
        }
        Ok(TensorFiles { dir: dir.to_path_buf(), files, tensors })
    }

    pub fn get(&self, name: &str) -> Option<&TensorInfo> {
        self.tensors.get(name)
    }

    /// Every indexed tensor, by full name.
    pub fn iter(&self) -> impl Iterator<Item = (&String, &TensorInfo)> {
        self.tensors.iter()
    }

    pub fn path_of(&self, info: &TensorInfo) -> &Path {
        &self.files[info.file].0
    }

    pub fn files(&self) -> impl Iterator<Item = &Path> {
        self.files.iter().map(|(p, _)| p.as_path())
    }

    /// Reads the tensors named (full names) in their stored dtype, checking every value is finite.
    /// These are the only pages of the files that get read.
    pub fn read(&self, names: &[&str]) -> Result<Vec<HostTensor>> {
        let mut parsed = Vec::with_capacity(self.files.len());
        for (path, mmap) in &self.files {
            parsed.push(
                SafeTensors::deserialize(mmap).map_err(|e| Error::checkpoint(path, describe_st_error(&e)))?,
            );
        }
        let mut out = Vec::with_capacity(names.len());
        for &full in names {
            let info = self.tensors.get(full).ok_or_else(|| {
                Error::InvalidArgument(format!("internal: tensor `{full}` was not indexed"))
            })?;
            let path = self.path_of(info);
            let view = parsed[info.file]
                .tensor(full)
                .map_err(|e| Error::tensor(path, full, describe_st_error(&e)))?;
            let data = host_data(view.dtype(), view.data()).map_err(|m| Error::tensor(path, full, m))?;
            if let Some(bad) = data.first_non_finite() {
                return Err(Error::tensor(
                    path,
                    full,
                    format!("non-finite value {} at flat index {bad}", data.value_at(bad)),
                ));
            }
            out.push(HostTensor { shape: info.shape.clone(), data });
        }
        Ok(out)
    }
}

/// The safetensors files of a folder: the index's shards holding a kept tensor, or the single
/// `model.safetensors`.
fn shard_files(dir: &Path, keep: &dyn Fn(&str) -> bool) -> Result<Vec<String>> {
    let index = dir.join("model.safetensors.index.json");
    if index.exists() {
        let text = std::fs::read_to_string(&index).map_err(|e| Error::io(&index, e))?;
        let root: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::checkpoint(&index, format!("unreadable JSON: {e}")))?;
        let map = root
            .get("weight_map")
            .and_then(|m| m.as_object())
            .ok_or_else(|| Error::checkpoint(&index, "no `weight_map` object"))?;
        let mut shards = BTreeSet::new();
        for (tensor, file) in map {
            let file = file.as_str().ok_or_else(|| {
                Error::checkpoint(&index, format!("weight_map[`{tensor}`] is not a file name"))
            })?;
            // Only shards holding wanted tensors matter; the backbone's shards may even be absent.
            if keep(tensor) {
                if file.contains('/') || file.contains('\\') || file == ".." {
                    return Err(Error::checkpoint(
                        &index,
                        format!("shard name `{file}` must be a plain file name"),
                    ));
                }
                if !dir.join(file).is_file() {
                    return Err(Error::checkpoint(
                        &index,
                        format!("shard `{file}` (named for `{tensor}`) is absent from {}", dir.display()),
                    ));
                }
                shards.insert(file.to_string());
            }
        }
        if shards.is_empty() {
            return Err(Error::checkpoint(&index, "weight_map names none of the model's tensors"));
        }
        Ok(shards.into_iter().collect())
    } else {
        let single = dir.join("model.safetensors");
        if !single.is_file() {
            return Err(Error::checkpoint(
                dir,
                "neither model.safetensors nor model.safetensors.index.json found",
            ));
        }
        Ok(vec!["model.safetensors".to_string()])
    }
}

fn map_file(path: &Path) -> Result<memmap2::Mmap> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    if len < 8 {
        return Err(Error::checkpoint(
            path,
            format!("truncated safetensors file: {len} bytes, shorter than its 8-byte header length"),
        ));
    }
    // SAFETY: the map is read-only; the usual caveat of mmap (another process truncating the file while
    // we read) is the same one every safetensors loader accepts.
    unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))
}

pub(crate) fn describe_st_error(e: &safetensors::SafeTensorError) -> String {
    use safetensors::SafeTensorError as E;
    match e {
        E::HeaderTooLarge => {
            "absurd header length (larger than 100 MB): not a safetensors file, or corrupted".into()
        }
        E::HeaderTooSmall => "header length too small: truncated or not a safetensors file".into(),
        E::InvalidHeaderLength => {
            "header length exceeds the file size: truncated or not a safetensors file".into()
        }
        E::MetadataIncompleteBuffer => {
            "truncated safetensors file: data section shorter than the header declares".into()
        }
        other => format!("invalid safetensors file: {other}"),
    }
}

/// Little-endian bytes of one dtype, kept in that dtype.
fn host_data(dtype: Dtype, bytes: &[u8]) -> std::result::Result<HostData, String> {
    let bits = || -> Vec<u16> { bytes.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect() };
    match dtype {
        Dtype::F32 => Ok(HostData::F32(
            bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        )),
        Dtype::BF16 => Ok(HostData::Bf16(bits())),
        Dtype::F16 => Ok(HostData::F16(bits())),
        other => Err(format!("unsupported dtype {other:?} (expected F32, BF16 or F16)")),
    }
}
