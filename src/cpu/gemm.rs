//! Skinny matrix product `y = x · Wᵀ (+ y)` for the CPU backend.
//!
//! Every linear layer of the model is applied to a handful of rows (17–34
//! tokens per step) with the weight stored PyTorch-style as `[n_out, k_in]`
//! row-major.  What matters at that shape is
//!
//! * streaming each weight byte from memory once per call, split between
//!   the cores so that each owns a disjoint range of output columns, and
//! * keeping the FMA units busy while doing so, so that a batched call (two
//!   guidance streams, m = 34) costs as little as possible over m = 17.
//!
//! # AVX-512 kernel
//!
//! The obvious kernel for this layout (both operands contiguous along `k`)
//! is a block of dot products, reduced horizontally at the end.  Measured on
//! the target (2-core AVX-512 Xeon) it stalls at ~55 % of the FMA peak:
//! every FMA needs a full vector of *both* operands, and whichever one is
//! not L1-resident (the x rows, or the weight tile once `k` is large) comes
//! from L2 at one cache line per 4–6 FMAs.
//!
//! Instead, a tile of 16 weight rows × 128 `k` is first repacked into an L1
//! buffer so that each 16-lane vector holds *4 weight rows × 4 consecutive
//! k* (a "4×4 interleave": two rounds of 128-bit-lane shuffles per 16×16
//! block).  The micro-kernel multiplies such a vector by a 128-bit
//! broadcast of `x[r][p..p+4]`, so one 16-byte load of `x` feeds four FMAs
//! (one per weight-row group) and the weights come from L1; a 6 × 16 output
//! block lives in 24 zmm accumulators (lanes = 4 rows × 4 k-phases, folded
//! once at the end).  The x rows are also repacked once per call, into the
//! order the kernel reads them (6-row blocks, quad-interleaved, zero padded),
//! so that the inner loop streams one contiguous buffer.  Packing costs two
//! shuffles per 16 weights, 6–12 % of the FMA time at m = 34 / 17, and makes
//! the kernel insensitive to the weights' alignment.
//!
//! Accumulators survive across `k` chunks in a small per-task scratch, so
//! any `k` works with the same 8 KB packing buffer.  The next chunk's
//! weights are software-prefetched in small batches while the current one
//! is multiplied, which overlaps the memory stream with the arithmetic.
//!
//! # Other paths
//!
//! AVX2 + FMA, and CPUs with neither, use the plain dot-product tiling
//! (8 lanes), which is simpler and good enough there.  Large `m` (above
//! `SKINNY_M_MAX`, or `SKINNY_M_MAX_AVX512` for the AVX-512 kernel) is a
//! compute-bound GEMM and goes to the `gemm` crate.

use std::cell::RefCell;

use rayon::prelude::*;

/// Up to this many rows of `x` the skinny kernels are used; above it the
/// `gemm` crate's packed GEMM takes over.  128 covers two guidance streams of
/// the real-size GR00T-N1.5/N1.6/N1.7 heads (2 × 49 / 51 / 41 rows) and their
/// ~100-token per-chunk products: measured with `examples/gemm_probe --cold
/// --m 41,82,102` on the 2-core AVX-512 VM (k, n of the DiT's linears), the
/// skinny kernel is 1.3–2.0× faster than the crate at m = 82 and 1.1–1.5× at
/// m = 102, and ACG on a real-size N1.7 head went from 2.05× to 1.61× vanilla.
const SKINNY_M_MAX: usize = 128;

/// The same crossover for the AVX-512 kernel, which stays ahead of the `gemm` crate far beyond
/// the skinny shapes: measured interleaved on the 2-core AVX-512 KVM guest (weights streamed
/// from memory, medians of 30), it took 0.45–0.72× the crate's time at m = 100 (the VLA experts'
/// two ACG streams of 50 action rows: k, n = 720×4096, 1024×8192, 2048×1024, 1024×2048) and
/// 0.6–0.8× at m = 150…800 (SmolVLA's per-chunk cross-attention K/V, M = B·P).
const SKINNY_M_MAX_AVX512: usize = 1024;

/// Below this many multiply-adds (~40 µs on one AVX-512 core) a call stays on
/// the calling thread: waking the pool and putting it back to sleep costs tens
/// of microseconds on a VM. Measured on the 2-core KVM guest, tiny head
/// (D = 64), 16 steps: 2^18 → 30.8 ms per vanilla chunk, 2^21 → 11.9 ms; the
/// GR00T-N1-2B-sized products (≥ 40 M multiply-adds) are unaffected.
const PARALLEL_MIN_FMAS: usize = 1 << 21;

/// Instruction set used by the skinny kernel.  Kept as a value (rather than
/// only a compile-time choice) so that tests can run every path on one
/// machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Isa {
    /// 16-lane `f32` with masked loads (x86-64 with AVX-512F).
    Avx512,
    /// 8-lane `f32` with FMA (x86-64 with AVX2 + FMA).
    Avx2Fma,
    /// Plain Rust, left to the autovectoriser; any CPU.
    Portable,
}

impl Isa {
    /// Best instruction set this CPU supports.  `is_x86_feature_detected!`
    /// caches its answer, so calling this per product is cheap.
    fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                return Isa::Avx2Fma;
            }
        }
        Isa::Portable
    }

    /// Whether this CPU can run the path (tests skip the ones it cannot).
    #[cfg(test)]
    fn available(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => {
                std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }
}

/// y[i*ldy + j] (= or +=) Σ_p x[i*k + p] · w[j*k + p]  for i < m, j < n.
/// `accumulate == false` overwrites y, `true` adds to it. Uses both cores (rayon global pool).
///
/// `x` is `[m, k]` row-major, `w` is `[n, k]` row-major (PyTorch's
/// `[out, in]` layout), `y` is `[m, ldy]` row-major with `ldy ≥ n`; only
/// the first `n` entries of each `y` row are touched.
///
/// # Panics
/// If a slice is too short for the given shape (checked once per call, so
/// that the unchecked inner loops can never go out of bounds).
#[allow(clippy::too_many_arguments)]
pub fn matmul_xwt(
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    y: &mut [f32],
    ldy: usize,
    accumulate: bool,
) {
    let isa = Isa::detect();
    let skinny_m_max = if isa == Isa::Avx512 { SKINNY_M_MAX_AVX512 } else { SKINNY_M_MAX };
    matmul_xwt_with(isa, skinny_m_max, x, m, k, w, n, y, ldy, accumulate);
}

/// [`matmul_xwt`] on the calling thread alone: for callers that already run one task per core
/// (the attention's heads), where a nested split of every small product would only add the pool's
/// wake-up and join costs.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul_xwt_serial(
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    y: &mut [f32],
    ldy: usize,
    accumulate: bool,
) {
    let isa = Isa::detect();
    let skinny_m_max = if isa == Isa::Avx512 { SKINNY_M_MAX_AVX512 } else { SKINNY_M_MAX };
    matmul_xwt_impl(isa, skinny_m_max, false, x, m, k, w, n, y, ldy, accumulate);
}

/// `y[i*ldy + j] = Σ_p x[i*ldx + p] · w[p*ldw + j]` for `i < m`, `j < n`: the product with a
/// weight stored `[k, n]` (rows along the *output*), on the calling thread. The attention's
/// `P·V`, with `V` read in place (one key per row) instead of transposed for [`matmul_xwt`]: a
/// transpose of the π0 prefix's V (867 keys × 256) writes one cache line per value.
///
/// # Panics
/// If a slice is too short for the shape.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul_xw_serial(
    x: &[f32],
    m: usize,
    k: usize,
    ldx: usize,
    w: &[f32],
    ldw: usize,
    n: usize,
    y: &mut [f32],
    ldy: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        ldx >= k
            && ldw >= n
            && ldy >= n
            && x.len() >= (m - 1) * ldx + k
            && (k == 0 || w.len() >= (k - 1) * ldw + n)
            && y.len() >= (m - 1) * ldy + n,
        "matmul_xw: slices too short for m={m} k={k} n={n} ldx={ldx} ldw={ldw} ldy={ldy}"
    );
    #[cfg(target_arch = "x86_64")]
    if Isa::detect() == Isa::Avx512 {
        // SAFETY: AVX-512F detected; the assert bounds every access.
        unsafe { xw_avx512::run(x.as_ptr(), m, k, ldx, w.as_ptr(), ldw, n, y.as_mut_ptr(), ldy) };
        return;
    }
    for i in 0..m {
        let yr = &mut y[i * ldy..][..n];
        yr.fill(0.0);
        for p in 0..k {
            let xv = x[i * ldx + p];
            yr.iter_mut().zip(&w[p * ldw..][..n]).for_each(|(a, &b)| *a += xv * b);
        }
    }
}

/// [`matmul_xw_serial`]'s AVX-512 kernel: blocks of 6 rows × 64 columns in 24 zmm accumulators;
/// per `p`, 4 (masked) loads of a weight row and 6 broadcast `x` values feed 24 FMAs.
#[cfg(target_arch = "x86_64")]
mod xw_avx512 {
    use super::row_blocks;
    use std::arch::x86_64::*;

    const R: usize = 6;
    const NV: usize = 4;

    /// # Safety
    /// AVX-512F; `x` holds rows `< m` of `k` floats at stride `ldx`, `w` rows `< k` of `n` at
    /// stride `ldw`, `y` rows `< m` of `n` at stride `ldy`.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn run(
        x: *const f32,
        m: usize,
        k: usize,
        ldx: usize,
        w: *const f32,
        ldw: usize,
        n: usize,
        y: *mut f32,
        ldy: usize,
    ) {
        let mut j0 = 0;
        while j0 < n {
            let cols = (n - j0).min(16 * NV);
            let masks: [u16; NV] = core::array::from_fn(|c| {
                let left = cols.saturating_sub(16 * c);
                if left >= 16 {
                    0xffff
                } else {
                    ((1u32 << left) - 1) as u16
                }
            });
            for (i0, nx) in row_blocks(m, R) {
                let args = (x.add(i0 * ldx), k, ldx, w.add(j0), ldw, masks, y.add(i0 * ldy + j0), ldy);
                match nx {
                    1 => block::<1>(args),
                    2 => block::<2>(args),
                    3 => block::<3>(args),
                    4 => block::<4>(args),
                    5 => block::<5>(args),
                    _ => block::<6>(args),
                }
            }
            j0 += cols;
        }
    }

    type Args = (*const f32, usize, usize, *const f32, usize, [u16; NV], *mut f32, usize);

    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn block<const NX: usize>((x, k, ldx, w, ldw, masks, y, ldy): Args) {
        let mut acc = [[_mm512_setzero_ps(); NV]; NX];
        for p in 0..k {
            let wr = w.add(p * ldw);
            let wv: [__m512; NV] = core::array::from_fn(|c| {
                if masks[c] == 0 {
                    _mm512_setzero_ps()
                } else {
                    _mm512_maskz_loadu_ps(masks[c], wr.add(16 * c))
                }
            });
            for (r, a) in acc.iter_mut().enumerate() {
                let xv = _mm512_set1_ps(*x.add(r * ldx + p));
                for (a, v) in a.iter_mut().zip(wv.iter()) {
                    *a = _mm512_fmadd_ps(xv, *v, *a);
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            for (c, v) in a.iter().enumerate() {
                if masks[c] != 0 {
                    _mm512_mask_storeu_ps(y.add(r * ldy + 16 * c), masks[c], *v);
                }
            }
        }
    }
}

/// [`matmul_xwt`] with the instruction set and the skinny/`gemm` crossover
/// chosen by the caller (tests force every path through here).
#[allow(clippy::too_many_arguments)]
fn matmul_xwt_with(
    isa: Isa,
    skinny_m_max: usize,
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    y: &mut [f32],
    ldy: usize,
    accumulate: bool,
) {
    matmul_xwt_impl(isa, skinny_m_max, true, x, m, k, w, n, y, ldy, accumulate);
}

/// The product on the given path; `allow_parallel == false` keeps it on the calling thread.
#[allow(clippy::too_many_arguments)]
fn matmul_xwt_impl(
    isa: Isa,
    skinny_m_max: usize,
    allow_parallel: bool,
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    y: &mut [f32],
    ldy: usize,
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    debug_assert!(ldy >= n, "matmul_xwt: ldy {ldy} < n {n}");
    debug_assert!(x.len() >= m * k, "matmul_xwt: x has {} < {m}×{k}", x.len());
    debug_assert!(w.len() >= n * k, "matmul_xwt: w has {} < {n}×{k}", w.len());
    debug_assert!(y.len() >= (m - 1) * ldy + n, "matmul_xwt: y has {} < ({m}-1)×{ldy}+{n}", y.len());
    // The debug asserts name the offending slice; this one backs them up in
    // release builds because the kernels use raw pointers, and a safe
    // function must not turn a short slice into an out-of-bounds access.
    // It costs one comparison chain per call.
    assert!(
        ldy >= n && x.len() >= m * k && w.len() >= n * k && y.len() >= (m - 1) * ldy + n,
        "matmul_xwt: slices too short for m={m} k={k} n={n} ldy={ldy}"
    );

    if k == 0 {
        // Empty sum: the product is zero.
        if !accumulate {
            for row in y.chunks_mut(ldy).take(m) {
                row[..n].fill(0.0);
            }
        }
        return;
    }

    if m > skinny_m_max {
        gemm_crate(x, m, k, w, n, y, ldy, accumulate, allow_parallel);
        return;
    }

    let parallel = allow_parallel && m * n * k >= PARALLEL_MIN_FMAS && rayon::current_num_threads() > 1;
    let y = SyncPtr(y.as_mut_ptr());
    // SAFETY (all three arms): the assert above bounds every access made for
    // a panel `[j0, j1) ⊆ [0, n)` to `x[..m*k]`, `w[..n*k]` and
    // `y[..(m-1)*ldy + n]`; panels are disjoint, so concurrent tasks write
    // disjoint columns of `y`; the ISA was detected (or checked by the test).
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => {
            let kp = k.next_multiple_of(16);
            with_packed_x(x, m, k, kp, |xp| {
                for_panels(n, avx512::TILE_N, parallel, |j0, j1| unsafe {
                    avx512::panel(xp.as_ptr(), m, kp, k, w.as_ptr(), j0, j1, y.get(), ldy, accumulate)
                })
            });
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma => for_panels(n, avx2::TILE_W, parallel, |j0, j1| unsafe {
            avx2::panel(x.as_ptr(), m, k, w.as_ptr(), j0, j1, y.get(), ldy, accumulate)
        }),
        _ => for_panels(n, portable::TILE_W, parallel, |j0, j1| unsafe {
            portable::panel(x.as_ptr(), m, k, w.as_ptr(), j0, j1, y.get(), ldy, accumulate)
        }),
    }
}

/// Calls `run(j0, j1)` over a partition of the output columns `0..n`.
///
/// In parallel, the columns are cut into panels (multiples of the kernel's
/// tile width `granule`), one rayon task each; every panel's weight rows
/// are streamed from memory once by whichever core runs it.  Several
/// panels per thread rather than exactly one let a core slowed down by
/// other processes hand work to the other one.
fn for_panels(n: usize, granule: usize, parallel: bool, run: impl Fn(usize, usize) + Sync) {
    if !parallel {
        run(0, n);
        return;
    }
    let panels_wanted = rayon::current_num_threads() * 8;
    let panel = n.div_ceil(panels_wanted).next_multiple_of(granule).clamp(granule, 256.max(granule));
    (0..n.div_ceil(panel)).into_par_iter().with_max_len(1).for_each(|p| {
        let j0 = p * panel;
        run(j0, (j0 + panel).min(n));
    });
}

/// `*mut f32` that may cross threads.  Tasks write disjoint columns of `y`,
/// so sharing the base pointer is sound.
#[derive(Clone, Copy)]
struct SyncPtr(*mut f32);
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}

impl SyncPtr {
    /// A method rather than field access, so that closures capture the
    /// whole (`Sync`) wrapper instead of the raw pointer field.
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// Splits `m` rows of `x` into `ceil(m / max)` blocks of near-equal size
/// (e.g. 17 → 6,6,5 and 34 → 6,6,6,6,5,5 for `max = 6`): uneven blocks
/// would leave one small, poorly-vectorised tile per weight tile.
#[inline(always)]
fn row_blocks(m: usize, max: usize) -> impl Iterator<Item = (usize, usize)> {
    let nb = m.div_ceil(max);
    let base = m / nb;
    let extra = m % nb;
    (0..nb).map(move |b| {
        let start = b * base + b.min(extra);
        (start, base + usize::from(b < extra))
    })
}

thread_local! {
    /// Reused per calling thread: the packed `x` is up to 64 × k floats
    /// (hundreds of KB), and allocating it per call would mean an mmap and
    /// fresh page faults every time.
    static X_PACK: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` on `x` repacked for the AVX-512 kernel: rows in blocks of
/// [`avx512::TILE_M`] (as [`row_blocks`]); block `(i0, nx)` occupies
/// `[i0*kp, (i0+nx)*kp)` and holds, for each quad `q` of `k`, the `nx` rows'
/// `x[i][4q..4q+4]` back to back, zero past `k`.  64-byte aligned.
#[cfg(target_arch = "x86_64")]
fn with_packed_x<R>(x: &[f32], m: usize, k: usize, kp: usize, f: impl FnOnce(&[f32]) -> R) -> R {
    let len = m * kp;
    let pack = |buf: &mut Vec<f32>| -> usize {
        // Grown only when needed and never cleared: every element of the
        // packed range is overwritten below (data or padding zero), so the
        // old contents need no memset.
        if buf.len() < len + 16 {
            buf.resize(len + 16, 0.0);
        }
        let off = buf.as_ptr().align_offset(64).min(16);
        let dst = &mut buf[off..off + len];
        for (i0, nx) in row_blocks(m, avx512::TILE_M) {
            let blk = &mut dst[i0 * kp..(i0 + nx) * kp];
            let rows = &x[i0 * k..(i0 + nx) * k];
            // Quad-major so that the writes are sequential; the `nx` row
            // reads are parallel streams.
            for (q, out) in blk.chunks_exact_mut(nx * 4).enumerate() {
                let p = 4 * q;
                if p + 4 <= k {
                    for (r, o) in out.chunks_exact_mut(4).enumerate() {
                        // SAFETY: r < nx and p + 4 <= k, so the four floats
                        // lie in row r of `rows` (length nx*k).  Checked
                        // indexing here costs as much as the whole copy.
                        unsafe {
                            core::ptr::copy_nonoverlapping(rows.as_ptr().add(r * k + p), o.as_mut_ptr(), 4)
                        };
                    }
                } else {
                    for (r, o) in out.chunks_exact_mut(4).enumerate() {
                        for (l, v) in o.iter_mut().enumerate() {
                            *v = if p + l < k { rows[r * k + p + l] } else { 0.0 };
                        }
                    }
                }
            }
        }
        off
    };
    X_PACK.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            let off = pack(&mut buf);
            f(&buf[off..off + len])
        }
        // Re-entered on this thread (a rayon worker running another
        // product while waiting for ours): use a private buffer.
        Err(_) => {
            let mut buf = Vec::new();
            let off = pack(&mut buf);
            f(&buf[off..off + len])
        }
    })
}

/// The AVX-512 path.
///
/// The AVX-512 intrinsics are stable since Rust 1.89: hence the crate's `rust-version`.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::row_blocks;
    use std::arch::x86_64::*;

    /// Weight rows per tile: four groups of four rows, one zmm per group.
    pub(super) const TILE_N: usize = 16;
    /// Rows of `x` per register block: 6 × 4 accumulators + 4 weight
    /// vectors + 1 broadcast = 29 of the 32 zmm registers.
    pub(super) const TILE_M: usize = 6;
    /// `k` per packed chunk.  At 128 the packed weights (8 KB), the `x`
    /// chunk of all 34 rows (17 KB) and the accumulator scratch (9 KB) all
    /// stay in the 48 KB L1; 256 measured slower (x spills to L2), 64
    /// about the same (more scratch traffic).
    const KC: usize = 128;

    /// The packed weight chunk; see [`pack_w`] for the layout.
    #[repr(C, align(64))]
    struct PackBuf([f32; TILE_N * KC]);

    /// One panel (weight rows `j0..j1`, all `m` rows of `x`).
    ///
    /// `xp` is `x` packed by `super::with_packed_x` with row length `kp`.
    ///
    /// # Safety
    /// The CPU supports AVX-512F; `xp` holds `m*kp` floats, `w` holds
    /// `j1*k`, `y` holds `(m-1)*ldy + j1`, and no other thread touches
    /// columns `j0..j1` of `y` meanwhile.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn panel(
        xp: *const f32,
        m: usize,
        kp: usize,
        k: usize,
        w: *const f32,
        j0: usize,
        j1: usize,
        y: *mut f32,
        ldy: usize,
        accumulate: bool,
    ) {
        let n_chunks = k.div_ceil(KC);
        // Accumulators of every row block, parked between k chunks (unused
        // when k fits one chunk).
        let mut scratch = if n_chunks > 1 {
            vec![[_mm512_setzero_ps(); 4]; m.div_ceil(TILE_M) * TILE_M]
        } else {
            Vec::new()
        };
        // Uninitialised on purpose (saves an 8 KB memset per panel): the
        // kernel only reads the part `pack_w` has just written.
        let mut buf = core::mem::MaybeUninit::<PackBuf>::uninit();
        let wbuf = buf.as_mut_ptr() as *mut f32;

        let mut j = j0;
        while j < j1 {
            let nw = (j1 - j).min(TILE_N);
            for c in 0..n_chunks {
                let k0 = c * KC;
                let len = (k - k0).min(KC);
                // The chunk after this one in this task's order (rows,
                // row count, k start, k length), to be prefetched.
                let next = if c + 1 < n_chunks {
                    Some((j, nw, k0 + KC, (k - k0 - KC).min(KC)))
                } else if j + nw < j1 {
                    Some((j + nw, (j1 - j - nw).min(TILE_N), 0, k.min(KC)))
                } else {
                    None
                };
                pack_w(w, k, j, nw, k0, len, wbuf);
                let quads = len.div_ceil(16) * 4;
                let nb = m.div_ceil(TILE_M);
                for (bi, (i0, nx)) in row_blocks(m, TILE_M).enumerate() {
                    // Each row block requests its share of the next chunk's
                    // weight lines into L2 before computing, so the memory
                    // stream runs under the arithmetic in small batches.
                    // Measured at m=34, k=1536, n=6144 on both cores: 2.0 ms,
                    // against 3.0 ms with hardware prefetch alone; one burst
                    // for the whole chunk was slower than none.
                    if let Some((nj, nnw, nk0, nlen)) = next {
                        for r in (bi..nnw).step_by(nb) {
                            let row = w.add((nj + r) * k + nk0);
                            for p in (0..nlen).step_by(16) {
                                _mm_prefetch::<_MM_HINT_T1>(row.add(p) as *const i8);
                            }
                        }
                    }
                    let args = (
                        xp.add(i0 * kp + k0 * nx),
                        wbuf as *const f32,
                        quads,
                        scratch.as_mut_ptr().wrapping_add(bi * TILE_M),
                        c == 0,
                        c + 1 == n_chunks,
                        y.add(i0 * ldy + j),
                        ldy,
                        nw,
                        accumulate,
                    );
                    match nx {
                        1 => block::<1>(args),
                        2 => block::<2>(args),
                        3 => block::<3>(args),
                        4 => block::<4>(args),
                        5 => block::<5>(args),
                        _ => block::<6>(args),
                    }
                }
            }
            j += nw;
        }
    }

    /// Packs weight rows `j..j+nw` (zero rows up to 16), `k` range
    /// `k0..k0+len` (zero up to a multiple of 16) into `buf`:
    /// for each quad `q` (4 consecutive k) and row group `g` (4 rows), one
    /// 16-float vector `[w[4g][4q..4q+4], w[4g+1][..], w[4g+2][..], w[4g+3][..]]`
    /// at `buf[(4q + g) * 16]`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn pack_w(w: *const f32, k: usize, j: usize, nw: usize, k0: usize, len: usize, buf: *mut f32) {
        let steps = len.div_ceil(16);
        for s in 0..steps {
            let rem = len - 16 * s;
            let mask: u16 = if rem >= 16 { 0xffff } else { (1u16 << rem) - 1 };
            let p = k0 + 16 * s;
            for g in 0..4 {
                let r: [__m512; 4] = core::array::from_fn(|i| {
                    let row = 4 * g + i;
                    if row < nw {
                        _mm512_maskz_loadu_ps(mask, w.add((j + row) * k + p))
                    } else {
                        _mm512_setzero_ps()
                    }
                });
                // Two rounds of 128-bit-lane shuffles: first pair up rows
                // (0,1) and (2,3) by half, then pick lane q of each row.
                let a = _mm512_shuffle_f32x4::<0x44>(r[0], r[1]); // r0.q0 r0.q1 r1.q0 r1.q1
                let b = _mm512_shuffle_f32x4::<0xEE>(r[0], r[1]); // r0.q2 r0.q3 r1.q2 r1.q3
                let c = _mm512_shuffle_f32x4::<0x44>(r[2], r[3]);
                let d = _mm512_shuffle_f32x4::<0xEE>(r[2], r[3]);
                let out = [
                    _mm512_shuffle_f32x4::<0x88>(a, c), // r0.q0 r1.q0 r2.q0 r3.q0
                    _mm512_shuffle_f32x4::<0xDD>(a, c), // r0.q1 r1.q1 r2.q1 r3.q1
                    _mm512_shuffle_f32x4::<0x88>(b, d),
                    _mm512_shuffle_f32x4::<0xDD>(b, d),
                ];
                for (q, v) in out.into_iter().enumerate() {
                    _mm512_store_ps(buf.add(((4 * s + q) * 4 + g) * 16), v);
                }
            }
        }
    }

    /// Arguments of [`block`], as one tuple so that the `NX` dispatch in
    /// [`panel`] stays readable.
    type BlockArgs =
        (*const f32, *const f32, usize, *mut [__m512; 4], bool, bool, *mut f32, usize, usize, bool);

    /// `NX` rows of `x` (packed, starting at this chunk) × the packed weight
    /// chunk, `quads` steps of 4 k.  Starts from zero on the first chunk
    /// (else from `scratch`), and on the last chunk folds the accumulators
    /// and writes `nw` columns of `NX` rows of `y`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn block<const NX: usize>(
        (xq, wb, quads, scratch, first, last, y, ldy, nw, accumulate): BlockArgs,
    ) {
        let mut acc = [[_mm512_setzero_ps(); 4]; NX];
        if !first {
            for (r, a) in acc.iter_mut().enumerate() {
                *a = *scratch.add(r);
            }
        }
        for q in 0..quads {
            let wv: [__m512; 4] = core::array::from_fn(|g| _mm512_load_ps(wb.add((4 * q + g) * 16)));
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let xv = _mm512_broadcast_f32x4(_mm_load_ps(xq.add((q * NX + r) * 4)));
                for (a, v) in acc_r.iter_mut().zip(wv.iter()) {
                    *a = _mm512_fmadd_ps(xv, *v, *a);
                }
            }
        }
        if !last {
            for (r, a) in acc.iter().enumerate() {
                *scratch.add(r) = *a;
            }
            return;
        }
        let mask: u16 = if nw >= 16 { 0xffff } else { (1u16 << nw) - 1 };
        for (r, a) in acc.iter().enumerate() {
            let mut out = fold(*a);
            let dst = y.add(r * ldy);
            if accumulate {
                out = _mm512_add_ps(out, _mm512_maskz_loadu_ps(mask, dst));
            }
            _mm512_mask_storeu_ps(dst, mask, out);
        }
    }

    /// Folds the four accumulators of one `x` row into its 16 outputs.
    /// Accumulator `g`, 128-bit lane `i`, holds the 4 k-phases of weight row
    /// `4g + i`: two rounds of pairwise adds (an AVX-512 `hadd`) sum the
    /// phases, leaving row `4g + i` in lane `4i + g`, and one permute puts
    /// the rows in order.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn fold(a: [__m512; 4]) -> __m512 {
        let hadd = |u: __m512, v: __m512| {
            _mm512_add_ps(_mm512_shuffle_ps::<0x88>(u, v), _mm512_shuffle_ps::<0xDD>(u, v))
        };
        let h = hadd(hadd(a[0], a[1]), hadd(a[2], a[3]));
        let idx = _mm512_setr_epi32(0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15);
        _mm512_permutexvar_ps(idx, h)
    }
}

/// The AVX2 + FMA path.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::row_blocks;
    use std::arch::x86_64::*;

    /// Weight rows per tile.  3 × 4 accumulators + 3 weight vectors + 1 `x`
    /// vector = all 16 ymm registers.
    pub(super) const TILE_W: usize = 3;
    const TILE_X: usize = 4;

    /// One panel with 8-lane dot-product tiles: `NW` weight rows × `NX` x
    /// rows, one accumulator per pair along `k`, reduced at the end.
    ///
    /// # Safety
    /// The CPU supports AVX2 and FMA; `x` holds `m*k` floats, `w` holds
    /// `j1*k`, `y` holds `(m-1)*ldy + j1`, and no other thread touches
    /// columns `j0..j1` of `y` meanwhile.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn panel(
        x: *const f32,
        m: usize,
        k: usize,
        w: *const f32,
        j0: usize,
        j1: usize,
        y: *mut f32,
        ldy: usize,
        accumulate: bool,
    ) {
        let mut j = j0;
        while j < j1 {
            let nw = (j1 - j).min(TILE_W);
            for (i0, nx) in row_blocks(m, TILE_X) {
                let args = (x.add(i0 * k), k, w.add(j * k), y.add(i0 * ldy + j), ldy, accumulate);
                match (nw, nx) {
                    (1, 1) => tile_avx2::<1, 1>(args),
                    (1, 2) => tile_avx2::<1, 2>(args),
                    (1, 3) => tile_avx2::<1, 3>(args),
                    (1, _) => tile_avx2::<1, 4>(args),
                    (2, 1) => tile_avx2::<2, 1>(args),
                    (2, 2) => tile_avx2::<2, 2>(args),
                    (2, 3) => tile_avx2::<2, 3>(args),
                    (2, _) => tile_avx2::<2, 4>(args),
                    (_, 1) => tile_avx2::<3, 1>(args),
                    (_, 2) => tile_avx2::<3, 2>(args),
                    (_, 3) => tile_avx2::<3, 3>(args),
                    (_, _) => tile_avx2::<3, 4>(args),
                }
            }
            j += nw;
        }
    }

    type TileArgs = (*const f32, usize, *const f32, *mut f32, usize, bool);

    /// The last partial vector of `k` goes through `maskload`, which does
    /// not fault on masked-off lanes: no scalar tail, no over-read.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn tile_avx2<const NW: usize, const NX: usize>((x, k, w, y, ldy, accumulate): TileArgs) {
        let mut acc = [[_mm256_setzero_ps(); NW]; NX];
        let step = |acc: &mut [[__m256; NW]; NX], p: usize, mask: Option<__m256i>| {
            let load = |ptr: *const f32| match mask {
                None => _mm256_loadu_ps(ptr),
                Some(mk) => _mm256_maskload_ps(ptr, mk),
            };
            let wv: [__m256; NW] = core::array::from_fn(|c| load(w.add(c * k + p)));
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let xv = load(x.add(r * k + p));
                for (a, v) in acc_r.iter_mut().zip(wv.iter()) {
                    *a = _mm256_fmadd_ps(xv, *v, *a);
                }
            }
        };
        let kv = k & !7;
        let mut p = 0;
        while p < kv {
            step(&mut acc, p, None);
            p += 8;
        }
        if p < k {
            // Lanes below `k - p` get an all-ones (negative) mask element.
            let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            step(&mut acc, p, Some(_mm256_cmpgt_epi32(_mm256_set1_epi32((k - p) as i32), lane)));
        }
        for (r, acc_r) in acc.iter().enumerate() {
            // Three rounds of hadd fold up to four accumulators at once.
            let mut v = [_mm256_setzero_ps(); 4];
            v[..NW].copy_from_slice(acc_r);
            let h = _mm256_hadd_ps(_mm256_hadd_ps(v[0], v[1]), _mm256_hadd_ps(v[2], v[3]));
            let sums = _mm_add_ps(_mm256_castps256_ps128(h), _mm256_extractf128_ps::<1>(h));
            let mut s = [0f32; 4];
            _mm_storeu_ps(s.as_mut_ptr(), sums);
            let dst = y.add(r * ldy);
            for (c, &v) in s.iter().enumerate().take(NW) {
                *dst.add(c) = if accumulate { *dst.add(c) + v } else { v };
            }
        }
    }
}

/// Plain-Rust kernel for CPUs without the x86 paths: dot-product tiles of
/// 4 × 4, eight independent lanes per accumulator to give the
/// autovectoriser (and the FP pipeline) independent chains.
mod portable {
    use super::row_blocks;

    pub(super) const TILE_W: usize = 4;
    const TILE_X: usize = 4;
    const LANES: usize = 8;

    /// # Safety
    /// `x` holds `m*k` floats, `w` holds `j1*k`, `y` holds
    /// `(m-1)*ldy + j1`, and no other thread touches columns `j0..j1` of
    /// `y` meanwhile.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn panel(
        x: *const f32,
        m: usize,
        k: usize,
        w: *const f32,
        j0: usize,
        j1: usize,
        y: *mut f32,
        ldy: usize,
        accumulate: bool,
    ) {
        let mut j = j0;
        while j < j1 {
            let nw = (j1 - j).min(TILE_W);
            let ws: [&[f32]; TILE_W] = core::array::from_fn(|c| {
                if c < nw {
                    core::slice::from_raw_parts(w.add((j + c) * k), k)
                } else {
                    &[]
                }
            });
            for (i0, nx) in row_blocks(m, TILE_X) {
                let xs: [&[f32]; TILE_X] = core::array::from_fn(|r| {
                    if r < nx {
                        core::slice::from_raw_parts(x.add((i0 + r) * k), k)
                    } else {
                        &[]
                    }
                });
                let sums = match (nw, nx) {
                    (4, 4) => tile::<4, 4>(&xs, &ws, k),
                    _ => tile_dyn(&xs[..nx], &ws[..nw], k),
                };
                for (r, row) in sums.iter().enumerate().take(nx) {
                    let dst = y.add((i0 + r) * ldy + j);
                    for (c, &v) in row.iter().enumerate().take(nw) {
                        *dst.add(c) = if accumulate { *dst.add(c) + v } else { v };
                    }
                }
            }
            j += nw;
        }
    }

    /// Full 4 × 4 tile with compile-time bounds (the common case), so the
    /// lane loops vectorise and the accumulators stay in registers.
    #[inline]
    fn tile<const NW: usize, const NX: usize>(
        xs: &[&[f32]; TILE_X],
        ws: &[&[f32]; TILE_W],
        k: usize,
    ) -> [[f32; TILE_W]; TILE_X] {
        let mut acc = [[[0f32; LANES]; NW]; NX];
        let kv = k - k % LANES;
        for p in (0..kv).step_by(LANES) {
            for r in 0..NX {
                let xv = &xs[r][p..p + LANES];
                for c in 0..NW {
                    let wv = &ws[c][p..p + LANES];
                    for l in 0..LANES {
                        acc[r][c][l] += xv[l] * wv[l];
                    }
                }
            }
        }
        let mut out = [[0f32; TILE_W]; TILE_X];
        for r in 0..NX {
            for c in 0..NW {
                let tail: f32 = (kv..k).map(|q| xs[r][q] * ws[c][q]).sum();
                out[r][c] = acc[r][c].iter().sum::<f32>() + tail;
            }
        }
        out
    }

    /// Edge tiles (fewer rows or columns): plain dot products.
    fn tile_dyn(xs: &[&[f32]], ws: &[&[f32]], k: usize) -> [[f32; TILE_W]; TILE_X] {
        let mut out = [[0f32; TILE_W]; TILE_X];
        for (r, xr) in xs.iter().enumerate() {
            for (c, wc) in ws.iter().enumerate() {
                let mut acc = [0f32; LANES];
                let kv = k - k % LANES;
                for (xa, wa) in xr[..kv].chunks_exact(LANES).zip(wc[..kv].chunks_exact(LANES)) {
                    for l in 0..LANES {
                        acc[l] += xa[l] * wa[l];
                    }
                }
                let tail: f32 = (kv..k).map(|q| xr[q] * wc[q]).sum();
                out[r][c] = acc.iter().sum::<f32>() + tail;
            }
        }
        out
    }
}

/// Large-`m` products through the `gemm` crate.  Its convention is
/// `dst = alpha·dst + beta·lhs·rhs` (`dst` read only when `read_dst`), with
/// explicit column/row strides: `x` is `lhs` (m×k, cs 1, rs k) and `Wᵀ` is
/// `rhs` (k×n) read straight from the `[n, k]` storage as cs k, rs 1.
#[allow(clippy::too_many_arguments)]
fn gemm_crate(
    x: &[f32],
    m: usize,
    k: usize,
    w: &[f32],
    n: usize,
    y: &mut [f32],
    ldy: usize,
    accumulate: bool,
    allow_parallel: bool,
) {
    let par = if allow_parallel { gemm::Parallelism::Rayon(0) } else { gemm::Parallelism::None };
    // SAFETY: the caller asserted that every strided access stays inside
    // the three slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            y.as_mut_ptr(),
            1,
            ldy as isize,
            accumulate,
            x.as_ptr(),
            1,
            k as isize,
            w.as_ptr(),
            k as isize,
            1,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic values in [-1, 1) without pulling in an RNG crate.
    fn fill(len: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// Checks one shape against an f64 reference.  The tolerance is relative
    /// to ‖x_i‖·‖w_j‖ (the scale of the terms being summed), since the
    /// result itself can cancel to near zero.
    #[allow(clippy::too_many_arguments)]
    fn check(isa: Isa, skinny_m_max: usize, m: usize, k: usize, n: usize, ldy: usize, accumulate: bool) {
        let x = fill(m * k, (m * 31 + k) as u64);
        let w = fill(n * k, (n * 17 + k + 5) as u64);
        let y0 = fill(m * ldy, (m + n + k) as u64);
        let mut y = y0.clone();
        matmul_xwt_with(isa, skinny_m_max, &x, m, k, &w, n, &mut y, ldy, accumulate);

        let norm = |v: &[f32]| v.iter().map(|&a| (a as f64) * (a as f64)).sum::<f64>().sqrt();
        for i in 0..m {
            let xi = &x[i * k..(i + 1) * k];
            for j in 0..ldy {
                let got = y[i * ldy + j] as f64;
                if j >= n {
                    // Padding past n must be left alone.
                    assert_eq!(
                        got,
                        y0[i * ldy + j] as f64,
                        "{isa:?} m{m} k{k} n{n}: padding ({i},{j}) written"
                    );
                    continue;
                }
                let wj = &w[j * k..(j + 1) * k];
                let mut want: f64 = xi.iter().zip(wj).map(|(&a, &b)| a as f64 * b as f64).sum();
                if accumulate {
                    want += y0[i * ldy + j] as f64;
                }
                let scale =
                    norm(xi) * norm(wj) + if accumulate { (y0[i * ldy + j] as f64).abs() } else { 0.0 };
                let err = (got - want).abs() / scale.max(1e-30);
                assert!(
                    err <= 1e-5,
                    "{isa:?} m={m} k={k} n={n} ldy={ldy} acc={accumulate}: y[{i},{j}] = {got}, want {want} (rel err {err:e})"
                );
            }
        }
    }

    fn sweep(isa: Isa, skinny_m_max: usize) {
        if !isa.available() {
            eprintln!("skipping {isa:?}: not supported by this CPU");
            return;
        }
        for &m in &[1, 2, 3, 5, 17, 34, 65, 130] {
            for &k in &[1, 7, 16, 33, 100, 1536] {
                for &n in &[1, 5, 64, 100, 257] {
                    for accumulate in [false, true] {
                        check(isa, skinny_m_max, m, k, n, n, accumulate);
                        check(isa, skinny_m_max, m, k, n, n + 3, accumulate);
                    }
                }
            }
        }
    }

    // The skinny kernels are forced for every m (crossover usize::MAX) so
    // that m = 65 and 130 exercise them too; the crate path has its own test.
    #[test]
    fn avx512_matches_reference() {
        sweep(Isa::Avx512, usize::MAX);
    }

    #[test]
    fn avx2_matches_reference() {
        sweep(Isa::Avx2Fma, usize::MAX);
    }

    #[test]
    fn portable_matches_reference() {
        sweep(Isa::Portable, usize::MAX);
    }

    #[test]
    fn gemm_crate_path_matches_reference() {
        // Crossover 0: every m goes to the gemm crate.
        sweep(Isa::Portable, 0);
    }

    #[test]
    fn public_entry_point_and_model_shapes() {
        // Engine-sized products through the public function (multi-task
        // split, both crossover sides).
        for &(m, k, n) in
            &[(17, 1536, 1536), (34, 1536, 3072), (34, 6144, 1536), (64, 1536, 1000), (200, 384, 96)]
        {
            for accumulate in [false, true] {
                let x = fill(m * k, 1);
                let w = fill(n * k, 2);
                let mut y = fill(m * n, 3);
                let y0 = y.clone();
                matmul_xwt(&x, m, k, &w, n, &mut y, n, accumulate);
                for (i, j) in [(0, 0), (m - 1, n - 1), (m / 2, n / 3), (m - 1, 0), (0, n - 1)] {
                    let mut want: f64 = (0..k).map(|p| x[i * k + p] as f64 * w[j * k + p] as f64).sum();
                    if accumulate {
                        want += y0[i * n + j] as f64;
                    }
                    let got = y[i * n + j] as f64;
                    assert!(
                        (got - want).abs() <= 1e-5 * (k as f64),
                        "m{m} k{k} n{n}: ({i},{j}) {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn misaligned_operands() {
        // Weights inside a larger buffer (the engine slices per-category
        // weights out of one allocation) need not be 16- or 64-byte aligned.
        let (m, k, n) = (17, 1536, 100);
        let xb = fill(m * k + 3, 7);
        let wb = fill(n * k + 3, 8);
        for isa in [Isa::Avx512, Isa::Avx2Fma, Isa::Portable] {
            if !isa.available() {
                continue;
            }
            for (xo, wo) in [(1, 3), (3, 1), (2, 2)] {
                let (x, w) = (&xb[xo..xo + m * k], &wb[wo..wo + n * k]);
                let mut y = vec![0f32; m * n];
                matmul_xwt_with(isa, usize::MAX, x, m, k, w, n, &mut y, n, false);
                for (i, j) in [(0, 0), (16, 99), (5, 37)] {
                    let want: f64 = (0..k).map(|p| x[i * k + p] as f64 * w[j * k + p] as f64).sum();
                    assert!(
                        (y[i * n + j] as f64 - want).abs() < 1e-3,
                        "{isa:?} offsets {xo},{wo}: ({i},{j})"
                    );
                }
            }
        }
    }

    #[test]
    fn concurrent_and_nested_calls() {
        // Products issued from inside rayon tasks: workers may run another
        // product while waiting for their own, which re-enters the
        // per-thread x buffer.
        let (k, n) = (640, 700);
        let w = fill(n * k, 11);
        (0..12usize).into_par_iter().for_each(|t| {
            let m = 1 + t * 3;
            let x = fill(m * k, t as u64);
            let mut y = vec![0f32; m * n];
            matmul_xwt(&x, m, k, &w, n, &mut y, n, false);
            for (i, j) in [(0, 0), (m - 1, n - 1), (m / 2, n / 2)] {
                let want: f64 = (0..k).map(|p| x[i * k + p] as f64 * w[j * k + p] as f64).sum();
                assert!((y[i * n + j] as f64 - want).abs() < 1e-3, "task {t}: ({i},{j})");
            }
        });
    }

    #[test]
    fn matmul_xw_matches_reference() {
        // [k, n] weights read in place, strided operands, every row-block and column-mask case.
        for &(m, k, n) in
            &[(1, 1, 1), (5, 7, 3), (7, 33, 16), (13, 100, 64), (50, 291, 64), (56, 867, 256), (3, 9, 70)]
        {
            let (ldx, ldw, ldy) = (k + 3, n + 5, n + 2);
            let x = fill(m * ldx, (m + k) as u64);
            let w = fill(k * ldw, (k + n) as u64);
            let mut y = fill(m * ldy, 9);
            let y0 = y.clone();
            matmul_xw_serial(&x, m, k, ldx, &w, ldw, n, &mut y, ldy);
            for i in 0..m {
                for j in 0..ldy {
                    let got = y[i * ldy + j] as f64;
                    if j >= n {
                        assert_eq!(got, y0[i * ldy + j] as f64, "m{m} k{k} n{n}: padding ({i},{j}) written");
                        continue;
                    }
                    let want: f64 = (0..k).map(|p| x[i * ldx + p] as f64 * w[p * ldw + j] as f64).sum();
                    let scale: f64 =
                        (0..k).map(|p| (x[i * ldx + p] as f64 * w[p * ldw + j] as f64).abs()).sum();
                    assert!(
                        (got - want).abs() <= 1e-5 * scale.max(1e-30),
                        "m{m} k{k} n{n}: ({i},{j}) {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn k_zero_and_empty() {
        let mut y = vec![5f32; 6];
        matmul_xwt(&[], 2, 0, &[], 3, &mut y, 3, true);
        assert_eq!(y, vec![5f32; 6]);
        matmul_xwt(&[], 2, 0, &[], 3, &mut y, 3, false);
        assert_eq!(y, vec![0f32; 6]);
        matmul_xwt(&[], 0, 4, &[], 3, &mut [], 3, false);
        matmul_xwt(&[], 2, 4, &[], 0, &mut [], 0, false);
    }

    #[test]
    fn row_blocks_cover_rows_evenly() {
        for m in 1..80 {
            let blocks: Vec<_> = row_blocks(m, 6).collect();
            assert_eq!(blocks.iter().map(|b| b.1).sum::<usize>(), m);
            let mut next = 0;
            for &(s, len) in &blocks {
                assert_eq!(s, next);
                assert!((1..=6).contains(&len));
                next += len;
            }
            let (lo, hi) =
                (blocks.iter().map(|b| b.1).min().unwrap(), blocks.iter().map(|b| b.1).max().unwrap());
            assert!(hi - lo <= 1);
        }
    }
}
