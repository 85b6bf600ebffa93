//! The file system's edges, in one place so every command behaves the same:
//!
//! - **Checked reads** ([`open_regular`], [`read_bytes`], [`read_text`], [`read_input`]): only a
//!   regular file (after following symlinks) is read. A FIFO would block the open or the read
//!   forever, a character device such as `/dev/zero` would stream forever and a directory cannot be
//!   read; each is refused with a message saying what it is ("is a FIFO", "is a directory",
//!   "symlink loop", …) before anything is opened for reading.
//! - **Atomic writes** ([`write_atomic`], [`write_atomic_with`]): an output is written to a
//!   temporary file in its own folder, flushed to disk and renamed over the target, so a crash or
//!   a full disk leaves the old file or the new one, never half of one.
//! - **Output checks** ([`check_output`]): before any work, an output must name no file the command
//!   reads (compared by device and inode, so a hard link or a symlink to an input is caught) and its
//!   folder must take new files.
//! - **Available memory** ([`available_memory`]): the least of what the OS, the cgroup and the
//!   address-space limit allow, for the estimates made before large allocations.

use std::fs::{File, Metadata, OpenOptions};
use std::io::{self, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use crate::error::{Error, Result};

/// Largest JSON file read (config.json, the shard index): real ones are kilobytes to a few MB.
pub const MAX_JSON_BYTES: u64 = 256 << 20;

/// Reading an observation or noise file holds its bytes and the decoded f32 values (twice the
/// bytes for 16-bit inputs) at once: about this many times the file size.
const INPUT_MEMORY_FACTOR: u64 = 3;

fn err(path: &Path, msg: impl Into<String>) -> Error {
    Error::io(path, io::Error::other(msg.into()))
}

/// What a file is, for messages: "is a FIFO", "is a directory", "is a file", ….
pub fn describe_type(ft: &std::fs::FileType) -> &'static str {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_fifo() {
            return "is a FIFO";
        }
        if ft.is_char_device() {
            return "is a character device";
        }
        if ft.is_block_device() {
            return "is a block device";
        }
        if ft.is_socket() {
            return "is a socket";
        }
    }
    if ft.is_dir() {
        "is a directory"
    } else if ft.is_file() {
        "is a file"
    } else {
        "is not a regular file"
    }
}

fn not_regular(path: &Path, ft: &std::fs::FileType) -> Error {
    err(path, format!("{}, not a regular file", describe_type(ft)))
}

/// An error of `stat`/`open`, with a symlink loop and a dangling symlink named as such.
fn describe_io(path: &Path, e: io::Error) -> Error {
    #[cfg(unix)]
    {
        if e.raw_os_error() == Some(libc::ELOOP) {
            return err(path, "symlink loop (too many levels of symbolic links)");
        }
    }
    if e.kind() == io::ErrorKind::NotFound {
        if let Ok(l) = std::fs::symlink_metadata(path) {
            if l.file_type().is_symlink() {
                let to = std::fs::read_link(path).map(|t| t.display().to_string()).unwrap_or_default();
                return err(path, format!("dangling symlink (to {to})"));
            }
        }
    }
    Error::io(path, e)
}

/// Metadata after following symlinks.
pub fn stat(path: &Path) -> Result<Metadata> {
    std::fs::metadata(path).map_err(|e| describe_io(path, e))
}

/// Whether anything (a file, a folder, a FIFO, a symlink even dangling) is at `path`.
pub fn exists(path: &Path) -> bool {
    std::fs::symlink_metadata(path).is_ok()
}

/// Opens a regular file (after following symlinks) for reading; returns it and its length.
/// Anything else is refused, saying what it is, without blocking.
pub fn open_regular(path: &Path) -> Result<(File, u64)> {
    let m = stat(path)?;
    if !m.is_file() {
        return Err(not_regular(path, &m.file_type()));
    }
    let mut o = OpenOptions::new();
    o.read(true);
    #[cfg(unix)]
    {
        // A FIFO swapped in between the check and the open must not block the open; reads of a
        // regular file ignore the flag.
        use std::os::unix::fs::OpenOptionsExt;
        o.custom_flags(libc::O_NONBLOCK);
    }
    let f = o.open(path).map_err(|e| describe_io(path, e))?;
    // The opened file is what gets read: check it again, race-free.
    let m = f.metadata().map_err(|e| Error::io(path, e))?;
    if !m.is_file() {
        return Err(not_regular(path, &m.file_type()));
    }
    Ok((f, m.len()))
}

fn read_open(path: &Path, f: File, len: u64, max: u64) -> Result<Vec<u8>> {
    let mut v = Vec::new();
    v.try_reserve_exact(len.min(max) as usize)
        .map_err(|_| err(path, format!("cannot allocate {} to read the file", human_bytes(len))))?;
    // `take` bounds the read even if the file grows meanwhile.
    f.take(max.saturating_add(1)).read_to_end(&mut v).map_err(|e| Error::io(path, e))?;
    if v.len() as u64 > max {
        return Err(err(path, format!("the file grew beyond {} while being read", human_bytes(max))));
    }
    Ok(v)
}

/// Reads a regular file of at most `max` bytes.
pub fn read_bytes(path: &Path, max: u64) -> Result<Vec<u8>> {
    let (f, len) = open_regular(path)?;
    if len > max {
        return Err(err(
            path,
            format!("the file is {}, more than the {} this file may be", human_bytes(len), human_bytes(max)),
        ));
    }
    read_open(path, f, len, max)
}

/// Reads a regular UTF-8 text file of at most `max` bytes.
pub fn read_text(path: &Path, max: u64) -> Result<String> {
    String::from_utf8(read_bytes(path, max)?).map_err(|e| {
        err(path, format!("not UTF-8 text (invalid byte at offset {})", e.utf8_error().valid_up_to()))
    })
}

/// Reads an input file (an observation, noise) whole, refusing one that does not fit the memory
/// available (the bytes and the decoded values are held at once), instead of aborting.
pub fn read_input(path: &Path) -> Result<Vec<u8>> {
    let (f, len) = open_regular(path)?;
    let need = len.saturating_mul(INPUT_MEMORY_FACTOR);
    if let Some(avail) = available_memory() {
        if need > avail {
            return Err(err(
                path,
                format!(
                    "the file is {}; reading it needs about {} of memory, more than the {} available",
                    human_bytes(len),
                    human_bytes(need),
                    human_bytes(avail)
                ),
            ));
        }
    }
    // Files of procfs and the like report length 0: read a little of them, to fail as non-safetensors.
    read_open(path, f, len, len.max(1 << 20))
}

/// `12.3 MiB`, `4.0 GiB`, `512 bytes`.
pub fn human_bytes(n: u64) -> String {
    const UNITS: [&str; 5] = ["KiB", "MiB", "GiB", "TiB", "PiB"];
    if n < 1024 {
        return format!("{n} bytes");
    }
    let mut v = n as f64 / 1024.0;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    format!("{v:.1} {}", UNITS[u])
}

/// Whether two paths name the same existing file: same device and inode on Unix (so a hard link
/// or a symlink to a file is that file); equal canonical paths elsewhere.
pub fn same_file(a: &Path, b: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        match (std::fs::metadata(a), std::fs::metadata(b)) {
            (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
            _ => false,
        }
    }
    #[cfg(not(unix))]
    {
        match (a.canonicalize(), b.canonicalize()) {
            (Ok(x), Ok(y)) => x == y,
            _ => false,
        }
    }
}

/// The file an output path writes: the target of an existing symlink (so the link is kept and
/// the same-file check sees what is really written), else the path itself.
fn output_target(path: &Path) -> Result<PathBuf> {
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_symlink() => {
            stat(path)?;
            path.canonicalize().map_err(|e| describe_io(path, e))
        }
        _ => Ok(path.to_path_buf()),
    }
}

fn folder_of(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

static COUNTER: AtomicU64 = AtomicU64::new(0);

/// A new, empty, uniquely named file in `dir` (removed on drop unless kept). The name keeps the
/// extension of `like`, for writers that pick a format by extension.
struct TempFile {
    path: PathBuf,
    keep: bool,
}

impl TempFile {
    fn create(dir: &Path, like: &Path) -> io::Result<TempFile> {
        let ext = like
            .extension()
            .and_then(|e| e.to_str())
            .filter(|e| e.len() <= 16 && e.chars().all(|c| c.is_ascii_alphanumeric()))
            .map(|e| format!(".{e}"))
            .unwrap_or_default();
        let mut tries = 0;
        loop {
            let n = COUNTER.fetch_add(1, Ordering::Relaxed);
            let path = dir.join(format!(".acg-tmp-{}-{n}{ext}", std::process::id()));
            match OpenOptions::new().write(true).create_new(true).open(&path) {
                Ok(_) => return Ok(TempFile { path, keep: false }),
                // A leftover of a killed process with the same id: try the next name.
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists && tries < 1000 => tries += 1,
                Err(e) => return Err(e),
            }
        }
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        if !self.keep {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Checks, before any work, that `path` can take the output `flag` names: it is none of `inputs`
/// (each `(what, path)`; compared by device and inode), not a folder or a special file, not
/// read-only, and its folder exists and takes new files (tried by creating and removing one).
/// Returns the file that will be written (an existing symlink's target).
pub fn check_output(flag: &str, path: &Path, inputs: &[(String, PathBuf)]) -> Result<PathBuf> {
    let shown = path.display();
    let bad = |msg: String| Error::InvalidArgument(format!("{flag} {shown}: {msg}"));
    if path.as_os_str().is_empty() {
        return Err(Error::InvalidArgument(format!("{flag}: empty path")));
    }
    if path.file_name().is_none() || path.as_os_str().to_string_lossy().ends_with(std::path::MAIN_SEPARATOR) {
        return Err(bad("names a folder, not a file".into()));
    }
    let target = output_target(path)?;
    for (what, input) in inputs {
        if same_file(&target, input) {
            return Err(Error::InvalidArgument(format!(
                "{flag} {shown} would overwrite the input {} ({what}): an output never replaces a file the command reads",
                input.display()
            )));
        }
    }
    match std::fs::metadata(&target) {
        Ok(m) if !m.is_file() => {
            return Err(bad(format!("{}, not a regular file", describe_type(&m.file_type()))))
        }
        Ok(m) if m.permissions().readonly() => return Err(bad("the file is read-only".into())),
        Ok(_) => {}
        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
        Err(e) => return Err(describe_io(path, e)),
    }
    let dir = folder_of(&target);
    match std::fs::metadata(&dir) {
        Ok(m) if m.is_dir() => {}
        Ok(_) => return Err(bad(format!("{} is not a folder", dir.display()))),
        Err(e) if e.kind() == io::ErrorKind::NotFound => {
            return Err(bad(format!("the folder {} does not exist", dir.display())))
        }
        Err(e) => return Err(describe_io(&dir, e)),
    }
    TempFile::create(&dir, &target)
        .map_err(|e| bad(format!("cannot create files in the folder {}: {e}", dir.display())))?;
    Ok(target)
}

/// Writes `bytes` to `path` atomically (see [`write_atomic_with`]).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |tmp| {
        let mut f = OpenOptions::new().write(true).truncate(true).open(tmp).map_err(|e| Error::io(tmp, e))?;
        f.write_all(bytes).map_err(|e| Error::io(tmp, e))
    })
}

/// Writes a file atomically: `write` fills a new temporary file in the target's folder (its name
/// keeps the target's extension), which is flushed to disk and then renamed over the target. A
/// crash, a full disk or an error in `write` leaves the old file (or none) and no temporary file.
/// An existing symlink is kept and its target replaced; an existing file's permissions are kept.
pub fn write_atomic_with(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let target = output_target(path)?;
    let dir = folder_of(&target);
    let mut tmp = TempFile::create(&dir, &target).map_err(|e| {
        Error::io(path, io::Error::new(e.kind(), format!("cannot create a file in {}: {e}", dir.display())))
    })?;
    write(&tmp.path)?;
    // Data on disk before the name points at it: otherwise a crash right after the rename can
    // leave an empty file under the new name on some file systems.
    File::open(&tmp.path).and_then(|f| f.sync_all()).map_err(|e| Error::io(path, e))?;
    if let Ok(m) = std::fs::metadata(&target) {
        let _ = std::fs::set_permissions(&tmp.path, m.permissions());
    }
    std::fs::rename(&tmp.path, &target).map_err(|e| Error::io(path, e))?;
    tmp.keep = true;
    // The rename itself on disk; best effort (some file systems refuse to sync a folder).
    #[cfg(unix)]
    {
        if let Ok(d) = File::open(&dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Host memory this process can still allocate, where the OS says: the least of `MemAvailable`,
/// the cgroup's limit minus its usage, and the address-space limit (`ulimit -v`) minus the
/// address space in use.
pub fn available_memory() -> Option<u64> {
    let mut best: Option<u64> = None;
    let mut take = |v: Option<u64>| {
        if let Some(v) = v {
            best = Some(best.map_or(v, |b| b.min(v)));
        }
    };
    take(meminfo_available());
    take(cgroup_available());
    take(address_space_available());
    best
}

fn meminfo_available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb.saturating_mul(1024))
}

fn read_u64(path: &str) -> Option<u64> {
    std::fs::read_to_string(path).ok()?.trim().parse().ok()
}

/// A counter of a cgroup's `memory.stat`.
fn stat_counter(path: &str, key: &str) -> Option<u64> {
    let text = std::fs::read_to_string(path).ok()?;
    text.lines().find_map(|l| l.strip_prefix(key)?.strip_prefix(' ')?.trim().parse().ok())
}

/// The cgroup's limit minus its working set (usage less the inactive page cache, which the kernel
/// reclaims before it fails an allocation — as container runtimes count it).
fn cgroup_available() -> Option<u64> {
    // cgroup v2 ("max" when unlimited does not parse), then v1 (unlimited is a huge number).
    let (max, usage, inactive) = if let Some(max) = read_u64("/sys/fs/cgroup/memory.max") {
        (
            max,
            read_u64("/sys/fs/cgroup/memory.current"),
            stat_counter("/sys/fs/cgroup/memory.stat", "inactive_file"),
        )
    } else {
        let max = read_u64("/sys/fs/cgroup/memory/memory.limit_in_bytes").filter(|&m| m < 1 << 60)?;
        (
            max,
            read_u64("/sys/fs/cgroup/memory/memory.usage_in_bytes"),
            stat_counter("/sys/fs/cgroup/memory/memory.stat", "total_inactive_file"),
        )
    };
    let working_set = usage.unwrap_or(0).saturating_sub(inactive.unwrap_or(0));
    Some(max.saturating_sub(working_set))
}

#[cfg(target_os = "linux")]
fn address_space_available() -> Option<u64> {
    let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit only writes the struct it is given, which lives on this stack frame.
    if unsafe { libc::getrlimit(libc::RLIMIT_AS, &mut lim) } != 0 || lim.rlim_cur == libc::RLIM_INFINITY {
        return None;
    }
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb: u64 =
        status.lines().find(|l| l.starts_with("VmSize:"))?.split_whitespace().nth(1)?.parse().ok()?;
    // rlim_t is u64 on 64-bit Linux but not on every target.
    #[allow(clippy::unnecessary_cast)]
    let limit = lim.rlim_cur as u64;
    Some(limit.saturating_sub(kb.saturating_mul(1024)))
}

#[cfg(not(target_os = "linux"))]
fn address_space_available() -> Option<u64> {
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn failed_write_keeps_the_old_file_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.bin");
        std::fs::write(&p, b"old").unwrap();
        let e = write_atomic_with(&p, |tmp| {
            std::fs::write(tmp, b"half").unwrap();
            Err(Error::InvalidArgument("disk full".into()))
        });
        assert!(e.is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "a temporary file was left");
        write_atomic(&p, b"new").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[cfg(unix)]
    #[test]
    fn a_symlinked_output_keeps_the_link() {
        let dir = tempfile::tempdir().unwrap();
        let real = dir.path().join("real.bin");
        let link = dir.path().join("link.bin");
        std::fs::write(&real, b"old").unwrap();
        std::os::unix::fs::symlink(&real, &link).unwrap();
        write_atomic(&link, b"new").unwrap();
        assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink());
        assert_eq!(std::fs::read(&real).unwrap(), b"new");
    }

    #[test]
    fn cgroup_counters_parse() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("memory.stat");
        std::fs::write(&p, "active_file 5\ninactive_file 1234\ninactive_anon 9\n").unwrap();
        assert_eq!(stat_counter(p.to_str().unwrap(), "inactive_file"), Some(1234));
        assert_eq!(stat_counter(p.to_str().unwrap(), "file"), None);
    }

    #[test]
    fn available_memory_is_known_and_cheap() {
        let t = std::time::Instant::now();
        for _ in 0..100 {
            available_memory();
        }
        let per_call = t.elapsed() / 100;
        #[cfg(target_os = "linux")]
        assert!(available_memory().is_some_and(|m| m > 0));
        // Called once per chunk: it must stay far below a chunk's time.
        assert!(per_call < std::time::Duration::from_millis(5), "{per_call:?} per call");
    }

    #[test]
    fn sizes_read_well() {
        assert_eq!(human_bytes(512), "512 bytes");
        assert_eq!(human_bytes(3 << 20), "3.0 MiB");
        assert_eq!(human_bytes(u64::MAX), "16384.0 PiB");
    }
}
