//! `ACG_PROFILE=1`: where a CPU chunk's time goes, per backend op and shape.
//!
//! When the variable is set (to anything but `0` or empty) when a [`super::CpuBackend`] is made,
//! every op it runs is timed (wall clock, and the process's CPU time over the same interval) and
//! the totals are printed to stderr when the backend is dropped, one line per (op, shape), the
//! biggest first, then one line per op. `busy` is CPU time ÷ (wall × threads): how much of the
//! pool the op kept working (rayon's waiting workers spin for a while before they sleep, so this
//! is an upper bound; a product whose columns split unevenly, or a single-threaded op, shows up
//! below 100 %). Nothing is timed, and nothing is allocated, when it is unset.
//!
//! The backend's ops are called from one thread (the model's forward), so the table needs no
//! lock; the timing itself costs two `clock_gettime` calls per op (~100 ns, next to ops of
//! 10 µs – 10 ms).

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// (op, shape) rows printed, the biggest first.
const MAX_ROWS: usize = 40;

/// Whether `ACG_PROFILE` asks for a profile.
fn requested() -> bool {
    std::env::var("ACG_PROFILE").is_ok_and(|v| !v.is_empty() && v != "0")
}

#[derive(Default)]
struct Entry {
    calls: u64,
    wall_ns: u128,
    cpu_ns: u128,
}

/// The running totals of one backend; printed when the last handle to it is dropped (the
/// backend's: the timers' handles live only while their op runs).
pub(super) struct Profile {
    entries: HashMap<(&'static str, String), Entry>,
    born: Instant,
    label: String,
}

/// A backend's handle on its profile (`None`: not profiling).
pub(super) type Shared = Option<Arc<Mutex<Profile>>>;

/// The start of one timed op.
struct Mark {
    wall: Instant,
    cpu_ns: u128,
}

/// Times one op from [`timer`] until it is dropped (so that every return path of the op counts).
pub(super) struct Timer {
    profile: Shared,
    op: &'static str,
    shape: String,
    mark: Option<Mark>,
}

/// A [`Timer`] for `op`; `shape` is only called when profiling.
#[inline]
pub(super) fn timer(profile: &Shared, op: &'static str, shape: impl FnOnce() -> String) -> Timer {
    match profile {
        None => Timer { profile: None, op, shape: String::new(), mark: None },
        Some(p) => Timer { profile: Some(p.clone()), op, shape: shape(), mark: Some(Profile::start()) },
    }
}

impl Drop for Timer {
    fn drop(&mut self) {
        if let (Some(p), Some(m)) = (self.profile.take(), self.mark.take()) {
            let shape = std::mem::take(&mut self.shape);
            if let Ok(mut p) = p.lock() {
                p.record(m, self.op, || shape);
            }
        }
    }
}

impl Drop for Profile {
    fn drop(&mut self) {
        if !self.entries.is_empty() {
            eprint!("{}", self.report());
        }
    }
}

/// This process's CPU time (all threads), in ns; 0 where it cannot be read.
fn process_cpu_ns() -> u128 {
    #[cfg(unix)]
    {
        let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: `ts` is a valid, writable timespec; the clock id is a constant libc defines.
        if unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) } == 0 {
            return ts.tv_sec as u128 * 1_000_000_000 + ts.tv_nsec as u128;
        }
    }
    0
}

impl Profile {
    /// A new profile when `ACG_PROFILE` asks for one.
    pub(super) fn shared_if_requested(label: impl FnOnce() -> String) -> Shared {
        requested().then(|| {
            Arc::new(Mutex::new(Profile { entries: HashMap::new(), born: Instant::now(), label: label() }))
        })
    }

    fn start() -> Mark {
        Mark { wall: Instant::now(), cpu_ns: process_cpu_ns() }
    }

    /// Adds the op started at `m` under `(op, shape())`.
    fn record(&mut self, m: Mark, op: &'static str, shape: impl FnOnce() -> String) {
        let wall = m.wall.elapsed().as_nanos();
        let cpu = process_cpu_ns().saturating_sub(m.cpu_ns);
        let e = self.entries.entry((op, shape())).or_default();
        e.calls += 1;
        e.wall_ns += wall;
        e.cpu_ns += cpu;
    }

    /// The table [`Profile`]'s documentation describes.
    fn report(&self) -> String {
        use std::fmt::Write;
        let threads = rayon::current_num_threads().max(1) as f64;
        let total: u128 = self.entries.values().map(|e| e.wall_ns).sum();
        let life = self.born.elapsed().as_nanos();
        let mut s = String::new();
        let _ = writeln!(
            s,
            "ACG_PROFILE {}: {:.1} ms in ops over a backend lifetime of {:.1} ms ({threads} threads)",
            self.label,
            total as f64 / 1e6,
            life as f64 / 1e6
        );
        let line = |s: &mut String, op: &str, shape: &str, e: &Entry| {
            let _ = writeln!(
                s,
                "  {:<18} {:<34} {:>8} calls {:>10.1} ms {:>5.1} % {:>8.1} µs/call  busy {:>3.0} %",
                op,
                shape,
                e.calls,
                e.wall_ns as f64 / 1e6,
                100.0 * e.wall_ns as f64 / total.max(1) as f64,
                e.wall_ns as f64 / 1e3 / e.calls.max(1) as f64,
                100.0 * e.cpu_ns as f64 / (e.wall_ns.max(1) as f64 * threads)
            );
        };
        let mut rows: Vec<_> = self.entries.iter().collect();
        rows.sort_by_key(|e| std::cmp::Reverse(e.1.wall_ns));
        // The biggest rows: past these the shapes are a long tail of small ops (the per-op lines
        // below still count them).
        for ((op, shape), e) in rows.iter().take(MAX_ROWS) {
            line(&mut s, op, shape, e);
        }
        if rows.len() > MAX_ROWS {
            let _ = writeln!(s, "  ({} smaller (op, shape) rows not shown)", rows.len() - MAX_ROWS);
        }
        let mut per_op: HashMap<&str, Entry> = HashMap::new();
        for ((op, _), e) in &self.entries {
            let t = per_op.entry(op).or_default();
            t.calls += e.calls;
            t.wall_ns += e.wall_ns;
            t.cpu_ns += e.cpu_ns;
        }
        let mut ops: Vec<_> = per_op.into_iter().collect();
        ops.sort_by_key(|e| std::cmp::Reverse(e.1.wall_ns));
        let _ = writeln!(s, "  -- per op --");
        for (op, e) in &ops {
            line(&mut s, op, "(all shapes)", e);
        }
        s
    }
}
