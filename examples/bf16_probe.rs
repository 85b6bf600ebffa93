//! Times every bf16 kernel this machine runs (`acg::cpu::bf16`) against the f32 skinny kernel
//! (`acg::cpu::gemm::matmul_xwt`) on the DiT's linear-layer shapes, with the weights streamed from
//! DRAM as in the engine (whose weight set is far larger than any cache).
//!
//! ```text
//! cargo run --release --example bf16_probe [reps] [--warm] [--cold-mb MB] [--floor GBPS]
//!     [--only amx,avx512,...] [--shapes 1536x1536,6144x1536,...] [--m 17,34] [--single]
//! ```
//!
//! Each cell is timed `reps` times (default 20), one call per sample, all implementations
//! interleaved call by call so that background load on the shared machine hits them alike; the
//! median and the best sample are printed. Cold (default): each implementation cycles through
//! enough copies of the weight (≥ `--cold-mb`, default 1536 MB, per implementation) that every
//! call reads its weights from DRAM; `--warm` reuses one copy (cache-resident).
//!
//! Printed per kernel: ms, GB/s of weights streamed (bf16: 2 bytes per weight, f32: 4) and that
//! bandwidth as a fraction of the memory floor (`--floor`, default 24.6 GB/s, the VM's measured
//! read bandwidth), and the time relative to the f32 kernel. A plain 2-thread read of the same
//! cold buffers (`read`) is timed in the same loop as the in-run bandwidth ceiling.
//!
//! `--single` runs everything on one thread and times it in that thread's CPU time (Linux), which
//! other processes' load does not inflate: per-core rates for comparing kernels on a busy machine.

use std::sync::OnceLock;
use std::time::Instant;

use acg::cpu::bf16::{matmul_with, Epilogue, Kernel, PackedBf16};
use acg::cpu::gemm::matmul_xwt;
use rayon::prelude::*;

fn sorted(mut v: Vec<f64>) -> Vec<f64> {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v
}

/// Sums a buffer of u64 on all threads (the compiler vectorises it): a pure read stream.
fn read_all(buf: &[u64]) -> u64 {
    buf.par_chunks(1 << 16)
        .map(|c| c.iter().fold(0u64, |a, &b| a.wrapping_add(b)))
        .reduce(|| 0, u64::wrapping_add)
}

/// Seconds: this thread's CPU time with `--single` on Linux, else wall-clock time.
fn now(cpu_time: bool) -> f64 {
    #[cfg(target_os = "linux")]
    if cpu_time {
        let mut t = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: clock_gettime writes one timespec, which `t` is.
        unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
        return t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9;
    }
    let _ = cpu_time;
    static START: OnceLock<Instant> = OnceLock::new();
    START.get_or_init(Instant::now).elapsed().as_secs_f64()
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|a| a == "--single") {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("1-thread pool");
        pool.install(|| run(&args, true));
    } else {
        run(&args, false);
    }
}

fn run(args: &[String], single: bool) {
    let warm = args.iter().any(|a| a == "--warm");
    let opt =
        |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)?.parse::<f64>().ok());
    let cold_mb = opt("--cold-mb").unwrap_or(1536.0);
    let floor = opt("--floor").unwrap_or(24.6);
    let reps: usize = args
        .iter()
        .enumerate()
        .filter(|(i, a)| !a.starts_with("--") && (*i == 0 || !args[i - 1].starts_with("--")))
        .find_map(|(_, a)| a.parse().ok())
        .unwrap_or(20);
    let list = |name: &str| args.iter().position(|a| a == name).and_then(|i| args.get(i + 1)).cloned();
    let only = list("--only");
    let kernels: Vec<Kernel> = Kernel::ALL
        .into_iter()
        .filter(|k| k.available() && only.as_ref().is_none_or(|o| o.split(',').any(|n| n == k.name())))
        .collect();
    for k in Kernel::ALL.iter().filter(|k| !k.available()) {
        println!("kernel {} not available on this machine: skipped", k.name());
    }
    println!(
        "threads {}{}, {reps} samples per cell, median (best); weights {}; floor {floor} GB/s",
        rayon::current_num_threads(),
        if single { " (thread CPU time)" } else { "" },
        if warm {
            "reused (cache-warm)".to_string()
        } else {
            format!("cold ({cold_mb} MB cycled per implementation)")
        }
    );

    let shapes: Vec<(usize, usize)> = match list("--shapes") {
        Some(s) => s
            .split(',')
            .map(|kn| {
                let (k, n) = kn.split_once('x').expect("--shapes KxN,...");
                (k.parse().expect("K"), n.parse().expect("N"))
            })
            .collect(),
        None => vec![(1536, 1536), (1536, 3072), (1536, 6144), (6144, 1536)],
    };
    let ms: Vec<usize> = match list("--m") {
        Some(s) => s.split(',').map(|m| m.parse().expect("--m takes row counts")).collect(),
        None => vec![17, 34],
    };
    for &(k, n) in &shapes {
        let w32: Vec<f32> = (0..n * k).map(|i| ((i % 97) as f32 - 48.0) * 0.001).collect();
        let copies = |bytes: usize| if warm { 1 } else { ((cold_mb * 1e6) as usize).div_ceil(bytes).max(2) };
        let c16 = copies(2 * n * k);
        let c32 = copies(4 * n * k);
        let t = Instant::now();
        let packed: Vec<PackedBf16> = (0..c16).map(|_| PackedBf16::from_f32(&w32, n, k).unwrap()).collect();
        let f32s: Vec<Vec<f32>> = (0..c32).map(|_| w32.clone()).collect();
        // The read baseline: the same number of bytes as one bf16 weight, from its own cold copies.
        let reads: Vec<Vec<u64>> = (0..c16).map(|_| vec![1u64; n * k / 4]).collect();
        println!(
            "\nk={k} n={n}: {:.1} MB bf16 / {:.1} MB f32 per weight, {c16}/{c32} copies (set up in {:.1} s)",
            2e-6 * (n * k) as f64,
            4e-6 * (n * k) as f64,
            t.elapsed().as_secs_f64()
        );
        println!(
            "  {:>3} {:<11} {:>15} {:>7} {:>7} {:>8}",
            "m", "kernel", "ms med (best)", "GB/s", "floor", "÷ f32"
        );
        for &m in &ms {
            let x: Vec<f32> = (0..m * k).map(|i| ((i % 13) as f32 - 6.0) * 0.01).collect();
            let mut y = vec![0f32; m * n];
            let mut y32 = vec![0f32; m * n];
            // Warm-up (page faults, pool start-up, AMX permission) and a sanity check vs f32.
            matmul_xwt(&x, m, k, &f32s[0], n, &mut y32, n, false);
            for &kern in &kernels {
                matmul_with(kern, &x, m, &packed[0], &mut y, n, &Epilogue::STORE);
                let err = y.iter().zip(&y32).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                let big = y32.iter().map(|a| a.abs()).fold(0f32, f32::max);
                assert!(err <= 2e-2 * big.max(1e-3), "{}: max error {err} vs max |y| {big}", kern.name());
            }
            let _ = read_all(&reads[0]);
            let n_impl = kernels.len() + 2;
            let mut times = vec![Vec::with_capacity(reps); n_impl];
            let mut sink = 0u64;
            for r in 0..reps {
                for (i, &kern) in kernels.iter().enumerate() {
                    let w = &packed[(r * n_impl + i) % c16];
                    let t = now(single);
                    matmul_with(kern, &x, m, w, &mut y, n, &Epilogue::STORE);
                    times[i].push(now(single) - t);
                }
                let t = now(single);
                matmul_xwt(&x, m, k, &f32s[(r * n_impl + kernels.len()) % c32], n, &mut y32, n, false);
                times[kernels.len()].push(now(single) - t);
                let t = now(single);
                sink = sink.wrapping_add(read_all(&reads[(r * n_impl + kernels.len() + 1) % c16]));
                times[kernels.len() + 1].push(now(single) - t);
            }
            std::hint::black_box(sink);
            let f32_med = sorted(times[kernels.len()].clone())[reps / 2];
            let names: Vec<&str> = kernels.iter().map(|k| k.name()).chain(["f32 (gemm)", "read"]).collect();
            for (i, name) in names.iter().enumerate() {
                let s = sorted(times[i].clone());
                let (med, best) = (s[reps / 2], s[0]);
                let bytes = if i == kernels.len() { 4 * n * k } else { 2 * n * k } as f64;
                let gbs = bytes / med / 1e9;
                println!(
                    "  {m:>3} {name:<11} {:>6.3} ({:>6.3}) {gbs:>7.1} {:>6.0}% {:>7.2}x",
                    med * 1e3,
                    best * 1e3,
                    100.0 * gbs / floor,
                    med / f32_med
                );
            }
        }
    }
}
