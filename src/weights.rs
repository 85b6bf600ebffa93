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

use crate::error::{escape, shown as shown_path, Error, Result};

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

    /// `self` followed by `other` (e.g. stacked `[n, k]` matrices), in their dtype when both share
    /// it, else in f32.
    pub fn concat(self, other: HostData) -> HostData {
        match (self, other) {
            (HostData::F32(mut a), HostData::F32(b)) => {
                a.extend(b);
                HostData::F32(a)
            }
            (HostData::Bf16(mut a), HostData::Bf16(b)) => {
                a.extend(b);
                HostData::Bf16(a)
            }
            (HostData::F16(mut a), HostData::F16(b)) => {
                a.extend(b);
                HostData::F16(a)
            }
            (a, b) => {
                let mut v = a.into_f32();
                v.extend(b.into_f32());
                HostData::F32(v)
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
    /// The tensors the model family does not run (a VLM, a backbone): name and shape from the
    /// headers of the opened files, shape `None` for those only an index names (shards holding no
    /// wanted tensor are never opened). Listed by `acg info`, never read.
    skipped: Vec<(String, Option<Vec<usize>>)>,
}

impl TensorFiles {
    /// Maps the folder's safetensors files and indexes every tensor whose full name `keep` accepts.
    /// Shards of an index that hold no such tensor are never opened (they may even be absent).
    pub fn open(dir: &Path, keep: &dyn Fn(&str) -> bool) -> Result<Self> {
        let (shard_names, mut skipped) = shard_files(dir, keep)?;
        let mut files = Vec::new();
        let mut tensors = BTreeMap::new();
        for (fi, name) in shard_names.iter().enumerate() {
            let path = dir.join(name);
            let mmap = map_file(&path)?;
            check_header(&path, &mmap)?;
            let st = SafeTensors::deserialize(&mmap)
                .map_err(|e| Error::checkpoint(&path, describe_st_error(&e)))?;
            for (tname, view) in st.tensors() {
                if !keep(&tname) {
                    skipped.push((tname, Some(view.shape().to_vec())));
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
        skipped.sort();
        Ok(TensorFiles { dir: dir.to_path_buf(), files, tensors, skipped })
    }

    /// Tensors of the folder the model does not run (see the field).
    pub fn skipped(&self) -> &[(String, Option<Vec<usize>>)] {
        &self.skipped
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
        let bytes: u64 = names
            .iter()
            .filter_map(|n| self.tensors.get(*n))
            .map(|t| (t.shape.iter().product::<usize>() as u64).saturating_mul(t.dtype.bitsize() as u64) / 8)
            .fold(0u64, u64::saturating_add);
        if let Some(avail) = crate::io::available_memory() {
            if bytes > avail {
                return Err(Error::checkpoint(
                    &self.dir,
                    format!(
                        "loading the model's {} tensors needs about {} of memory, more than the {} available",
                        names.len(),
                        crate::io::human_bytes(bytes),
                        crate::io::human_bytes(avail)
                    ),
                ));
            }
        }
        let mut parsed = Vec::with_capacity(self.files.len());
        for (path, mmap) in &self.files {
            parsed.push(
                SafeTensors::deserialize(mmap).map_err(|e| Error::checkpoint(path, describe_st_error(&e)))?,
            );
        }
        let mut out = Vec::with_capacity(names.len());
        for &full in names {
            let info = self
                .tensors
                .get(full)
                .ok_or_else(|| Error::Internal(format!("tensor `{full}` was not indexed")))?;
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

impl TensorFiles {
    /// Rows `ids` of the 2-D tensor `full` (`cols` wide), converted to f32 and concatenated: only
    /// those rows' pages are read (a token-embedding table stays mapped). Every value is checked
    /// finite; an id beyond the table is an internal error (callers check ids first).
    pub fn read_rows(&self, full: &str, ids: &[usize], cols: usize) -> Result<Vec<f32>> {
        let info = self
            .tensors
            .get(full)
            .ok_or_else(|| Error::Internal(format!("tensor `{full}` was not indexed")))?;
        let path = self.path_of(info);
        let rows = info.shape.first().copied().unwrap_or(0);
        if info.shape.len() != 2 || info.shape[1] != cols {
            return Err(Error::Internal(format!("`{full}` is {:?}, not [rows, {cols}]", info.shape)));
        }
        let st = SafeTensors::deserialize(&self.files[info.file].1)
            .map_err(|e| Error::checkpoint(path, describe_st_error(&e)))?;
        let view = st.tensor(full).map_err(|e| Error::tensor(path, full, describe_st_error(&e)))?;
        let width = view.dtype().bitsize() / 8 * cols;
        let mut out = Vec::with_capacity(ids.len() * cols);
        for &i in ids {
            if i >= rows {
                return Err(Error::Internal(format!("row {i} of `{full}` ({rows} rows)")));
            }
            let data = host_data(view.dtype(), &view.data()[i * width..(i + 1) * width])
                .map_err(|m| Error::tensor(path, full, m))?;
            if let Some(bad) = data.first_non_finite() {
                return Err(Error::tensor(
                    path,
                    full,
                    format!("non-finite value {} in row {i} (column {bad})", data.value_at(bad)),
                ));
            }
            out.extend(data.into_f32());
        }
        Ok(out)
    }
}

/// Skipped tensors: name and, where a header was read, shape.
type SkippedNames = Vec<(String, Option<Vec<usize>>)>;

/// The safetensors files of a folder: the index's shards holding a kept tensor, or the single
/// `model.safetensors`; and the skipped tensors that live only in shards never opened. A name that
/// exists but is no regular file (a folder, a FIFO, a symlink loop, a device) is reported as what
/// it is.
fn shard_files(dir: &Path, keep: &dyn Fn(&str) -> bool) -> Result<(Vec<String>, SkippedNames)> {
    let index = dir.join("model.safetensors.index.json");
    if crate::io::exists(&index) {
        let text = crate::io::read_text(&index, crate::io::MAX_JSON_BYTES)?;
        let root: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| Error::checkpoint(&index, format!("unreadable JSON: {e}")))?;
        let map = root
            .get("weight_map")
            .and_then(|m| m.as_object())
            .ok_or_else(|| Error::checkpoint(&index, "no `weight_map` object"))?;
        let mut shards = BTreeSet::new();
        let mut unopened = Vec::new();
        for (raw_tensor, file) in map {
            let tensor = escape(raw_tensor);
            let file = file.as_str().ok_or_else(|| {
                Error::checkpoint(&index, format!("weight_map[`{tensor}`] is not a file name"))
            })?;
            // Only shards holding wanted tensors matter; the backbone's shards may even be absent.
            if keep(raw_tensor) {
                let shown = escape(file);
                if file.is_empty() || file.contains('/') || file.contains('\\') || file == ".." || file == "."
                {
                    return Err(Error::checkpoint(
                        &index,
                        format!("shard name `{shown}` must be a plain file name"),
                    ));
                }
                if file.contains('\0') {
                    return Err(Error::checkpoint(
                        &index,
                        format!("shard name `{shown}` contains a NUL byte"),
                    ));
                }
                if !crate::io::exists(&dir.join(file)) {
                    return Err(Error::checkpoint(
                        &index,
                        format!("shard `{shown}` (named for `{tensor}`) is absent from {}", shown_path(dir)),
                    ));
                }
                shards.insert(file.to_string());
            } else {
                unopened.push((raw_tensor.clone(), file.to_string()));
            }
        }
        if shards.is_empty() {
            return Err(Error::checkpoint(&index, "weight_map names none of the model's tensors"));
        }
        // Skipped tensors in opened shards are listed with their shapes when the shard is read.
        let skipped =
            unopened.into_iter().filter(|(_, f)| !shards.contains(f)).map(|(n, _)| (n, None)).collect();
        Ok((shards.into_iter().collect(), skipped))
    } else {
        let single = dir.join("model.safetensors");
        if !crate::io::exists(&single) {
            return Err(Error::checkpoint(
                dir,
                "neither model.safetensors nor model.safetensors.index.json found",
            ));
        }
        Ok((vec!["model.safetensors".to_string()], Vec::new()))
    }
}

fn map_file(path: &Path) -> Result<memmap2::Mmap> {
    let (file, len) = crate::io::open_regular(path)?;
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

/// The safetensors crate's header limit.
const MAX_HEADER_BYTES: u64 = 100_000_000;

/// The top level of a safetensors header: every entry in file order, and the first name listed
/// twice (serde's maps keep one of them silently, and the crate's parser does so too).
struct HeaderEntries {
    entries: Vec<(String, serde_json::Value)>,
    duplicate: Option<String>,
}

impl<'de> serde::Deserialize<'de> for HeaderEntries {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Visit;
        impl<'de> serde::de::Visitor<'de> for Visit {
            type Value = HeaderEntries;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a JSON object of tensors")
            }
            fn visit_map<M: serde::de::MapAccess<'de>>(
                self,
                mut m: M,
            ) -> std::result::Result<HeaderEntries, M::Error> {
                let mut seen = std::collections::HashSet::new();
                let mut out = HeaderEntries { entries: Vec::new(), duplicate: None };
                while let Some(k) = m.next_key::<String>()? {
                    let v: serde_json::Value = m.next_value()?;
                    if !seen.insert(k.clone()) {
                        out.duplicate.get_or_insert(k);
                        continue;
                    }
                    out.entries.push((k, v));
                }
                Ok(out)
            }
        }
        d.deserialize_map(Visit)
    }
}

/// One tensor's header entry.
#[derive(serde::Deserialize)]
struct RawEntry {
    dtype: Dtype,
    shape: Vec<usize>,
    data_offsets: (usize, usize),
}

/// Validates a safetensors file's header ourselves before the safetensors crate parses it, so that
/// every problem names its tensor: a name listed twice, an unknown dtype, a shape whose size in
/// bytes disagrees with its data offsets, offsets that overlap, leave gaps or run past the end.
pub(crate) fn check_header(path: &Path, buf: &[u8]) -> Result<()> {
    let bad = |m: String| Error::checkpoint(path, m);
    if buf.len() < 8 {
        return Err(bad(format!(
            "truncated safetensors file: {} bytes, shorter than its 8-byte header length",
            buf.len()
        )));
    }
    let n = u64::from_le_bytes(buf[..8].try_into().expect("8 bytes"));
    if n > MAX_HEADER_BYTES {
        return Err(bad(format!(
            "absurd header length {n} (larger than 100 MB): not a safetensors file, or corrupted"
        )));
    }
    let n = n as usize;
    let Some(header) = buf.get(8..8 + n) else {
        return Err(bad(format!(
            "header length {n} exceeds the file size ({} bytes): truncated or not a safetensors file",
            buf.len()
        )));
    };
    let parsed: HeaderEntries = serde_json::from_slice(header)
        .map_err(|e| bad(format!("not a safetensors file: unreadable JSON header: {e}")))?;
    if let Some(name) = parsed.duplicate {
        return Err(Error::tensor(path, name, "listed twice in the file's header"));
    }
    let data_len = buf.len() - 8 - n;
    let mut spans = Vec::new();
    for (name, v) in parsed.entries {
        if name == "__metadata__" {
            continue;
        }
        let e: RawEntry = serde_json::from_value(v)
            .map_err(|e| Error::tensor(path, &name, format!("malformed header entry: {e}")))?;
        let numel = e.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        let bits = numel.and_then(|n| n.checked_mul(e.dtype.bitsize()));
        let Some(bits) = bits.filter(|b| b % 8 == 0) else {
            return Err(Error::tensor(
                path,
                &name,
                format!(
                    "shape {:?} of dtype {:?} is not a whole number of addressable bytes",
                    e.shape, e.dtype
                ),
            ));
        };
        let (start, end) = e.data_offsets;
        if end < start || end - start != bits / 8 {
            return Err(Error::tensor(
                path,
                &name,
                format!(
                    "shape {:?} of dtype {:?} needs {} bytes, but its data_offsets [{start}, {end}] span {}",
                    e.shape,
                    e.dtype,
                    bits / 8,
                    end as i128 - start as i128
                ),
            ));
        }
        spans.push((start, end, name));
    }
    spans.sort();
    let mut at = 0usize;
    let mut prev: Option<&str> = None;
    for (start, end, name) in &spans {
        if *start != at {
            let what = if *start < at { "overlap" } else { "leave a gap after" };
            let other = prev
                .map(|p| format!("tensor `{}` (which ends at {at})", escape(p)))
                .unwrap_or_else(|| "the start of the data section (byte 0)".into());
            return Err(Error::tensor(
                path,
                name,
                format!("its data_offsets [{start}, {end}] {what} {other}"),
            ));
        }
        if *end > data_len {
            return Err(Error::tensor(
                path,
                name,
                format!(
                    "truncated safetensors file: the tensor's data ends at byte {end} of the data section, which holds {data_len}"
                ),
            ));
        }
        at = *end;
        prev = Some(name);
    }
    if at != data_len {
        return Err(bad(format!(
            "{} bytes after the last tensor's data: corrupted, or not a safetensors file",
            data_len - at
        )));
    }
    Ok(())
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
