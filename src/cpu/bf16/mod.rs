//! bf16 skinny matrix product for the CPU backend: `y (=|+=) act(x · Wᵀ + b)` with the weight held
//! in bf16 (packed once, at load) and f32 accumulation; the kernels with bf16 arithmetic also round
//! `x` to bf16 per call.
//!
//! # Semantics (every kernel)
//!
//! * `W` is packed by [`PackedBf16`]: from f32 with round-to-nearest-even, or from bf16 bits as
//!   stored; subnormal bf16 become signed zeros.
//! * The kernels with bf16 arithmetic (AMX, AVX512-BF16; [`Kernel::rounds_inputs`]) round each
//!   `x` element the same way ([`round_bf16`]): the product is that of the two bf16 matrices, with
//!   every partial sum in f32 (the products of two bf16 are exact in f32). The widening kernels
//!   (AVX-512F, AVX2, portable) multiply the f32 `x` by the widened weights instead: rounding `x`
//!   would cost them time and buy nothing, and it doubles the error against f32 (measured on the
//!   golden cases: worst relative L2 5.4e-3 with `x` rounded, 3.9e-3 without). Within each group
//!   the kernels differ only in the order of the f32 additions.
//! * [`Epilogue`]: `y = act(acc + bias)` or, with `accumulate`, `y += act(acc + bias)` (the
//!   residual add), applied per 16-column tile while the accumulators are hot, so no extra pass
//!   over `y` is made. `act` is [`crate::backend::Activation`], evaluated exactly as the f32 path's
//!   `bias_act` does.
//!
//! # Kernels
//!
//! Chosen per call by [`Kernel::selected`]: a programmatic override ([`set_kernel_override`]),
//! else `ACG_CPU_KERNEL=amx|avx512bf16|avx512|avx2|portable`, else the best the CPU (and, for
//! AMX, the OS) allows ([`Kernel::best`]). All of them read the same packed layout (see [`pack`]).
//!
//! * [`Kernel::Amx`] (`amx.rs`): `TDPBF16PS` on 16×16 f32 C tiles. `x` is the A operand, packed
//!   per call into contiguous 16-row × 32-k tiles (the last row tile configured with its real row
//!   count), the packed weight tile the B operand. One A load is shared by up to 4 n-blocks
//!   (`m ≤ 16`) or 2 (`m ≤ 32`); larger `m` runs 3–4 row tiles per n-block, further groups of
//!   ≤ 64 rows as further passes. The module documentation has the register plan and what was
//!   measured. Tile state is requested from Linux once per process
//!   (`arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`); if refused, AMX is unavailable.
//! * [`Kernel::Avx512Bf16`] (`avx512bf16.rs`): `VDPBF16PS`, one zmm = 16 columns × one k-pair of
//!   the weights, times a broadcast pair of one `x` row; 6 rows × 4 n-blocks of accumulators.
//!   Measured on Sapphire Rapids, a `VDPBF16PS` issues every 1.5 TSC cycles against 0.4 for an f32
//!   FMA: half the multiply-adds per cycle, so this kernel trails the widening AVX-512 one there
//!   (it is ordered before it for CPUs without AMX where it may issue at the FMA rate; not
//!   measured here).
//! * [`Kernel::Avx512`], [`Kernel::Avx2`], [`Kernel::Portable`] (`fallback.rs`): the weight pair
//!   widened to two f32 vectors (shift / mask), FMA with broadcast f32 `x` scalars.
//!
//! The vector kernels walk `k` in chunks of 128 so that the chunk's weights for all row blocks stay
//! in L1 (the f32 kernel's scheme, see [`super::gemm`]), prefetching the next chunk into L2.
//!
//! # Threads
//!
//! Output columns are split into panels (whole n-blocks) over the rayon pool, as the f32 kernel
//! does; a product below [`PARALLEL_MIN_MACS`] stays on the calling thread.
//!
//! # Use by the backend
//!
//! `CpuBackend` with `CpuPrecision::Bf16` packs each linear once (`PackedBf16::from_bf16_bits`
//! for checkpoint bf16 — no f32 copy; `_kn` variants for `[in, out]` storage), keeps biases f32,
//! fixes the kernel at construction ([`Kernel::from_env`], so a bad `ACG_CPU_KERNEL` is an error
//! there) and calls [`matmul_with`] with the layer's epilogue.

#[cfg(target_arch = "x86_64")]
mod amx;
#[cfg(target_arch = "x86_64")]
mod avx512bf16;
mod chunked;
mod fallback;
pub mod pack;

use std::cell::RefCell;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

use rayon::prelude::*;

use crate::backend::Activation;
use crate::error::{Error, Result};
pub use pack::{bf16_to_f32, f32_to_bf16, round_bf16, PackedBf16, BLOCK_K, BLOCK_N};

/// Below this many multiply-adds a product stays on the calling thread (as the f32 kernel's
/// `PARALLEL_MIN_FMAS`: waking the pool costs tens of µs on a VM).
pub const PARALLEL_MIN_MACS: usize = 1 << 21;

/// A bf16 matmul kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// AMX `TDPBF16PS` tiles (Sapphire Rapids and later; needs Linux's tile-state permission).
    Amx,
    /// AVX512-BF16 `VDPBF16PS` (Cooper Lake, Sapphire Rapids, Zen 4 and later).
    Avx512Bf16,
    /// AVX-512F: bf16 widened to f32, FMA.
    Avx512,
    /// AVX2 + FMA: bf16 widened to f32, FMA.
    Avx2,
    /// Plain Rust, any CPU.
    Portable,
}

impl Kernel {
    /// Every kernel, best first.
    pub const ALL: [Kernel; 5] =
        [Kernel::Amx, Kernel::Avx512Bf16, Kernel::Avx512, Kernel::Avx2, Kernel::Portable];

    /// The name used by `ACG_CPU_KERNEL`.
    pub fn name(self) -> &'static str {
        match self {
            Kernel::Amx => "amx",
            Kernel::Avx512Bf16 => "avx512bf16",
            Kernel::Avx512 => "avx512",
            Kernel::Avx2 => "avx2",
            Kernel::Portable => "portable",
        }
    }

    /// Parses a name of [`Kernel::name`].
    pub fn parse(s: &str) -> Result<Kernel> {
        Kernel::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| {
            let names: Vec<_> = Kernel::ALL.iter().map(|k| k.name()).collect();
            Error::InvalidArgument(format!("ACG_CPU_KERNEL={s}: expected one of {}", names.join(", ")))
        })
    }

    /// Whether this machine can run the kernel. For AMX this asks Linux for the tile state once
    /// per process (the answer is cached).
    pub fn available(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            match self {
                Kernel::Portable => true,
                Kernel::Avx2 => has!("avx2") && has!("fma"),
                Kernel::Avx512 => has!("avx512f"),
                Kernel::Avx512Bf16 => has!("avx512f") && has!("avx512bf16"),
                Kernel::Amx => has!("avx512f") && amx::usable(),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self == Kernel::Portable
        }
    }

    /// Whether the kernel rounds `x` to bf16 (the ones with bf16 arithmetic); the widening ones
    /// multiply the f32 `x` by the widened weights.
    pub fn rounds_inputs(self) -> bool {
        matches!(self, Kernel::Amx | Kernel::Avx512Bf16)
    }

    /// The best kernel this machine can run.
    pub fn best() -> Kernel {
        Kernel::ALL.into_iter().find(|k| k.available()).unwrap_or(Kernel::Portable)
    }

    /// `ACG_CPU_KERNEL` parsed and checked against this machine: `Ok(None)` when unset, an error
    /// naming the value when it is not a kernel name or the machine cannot run it.
    pub fn from_env() -> Result<Option<Kernel>> {
        let Ok(v) = std::env::var("ACG_CPU_KERNEL") else { return Ok(None) };
        let k = Kernel::parse(v.trim())?;
        if !k.available() {
            return Err(Error::Unsupported(format!(
                "ACG_CPU_KERNEL={v}: this CPU (or OS) cannot run the {} kernel; available: {}",
                k.name(),
                Kernel::ALL.iter().filter(|k| k.available()).map(|k| k.name()).collect::<Vec<_>>().join(", ")
            )));
        }
        Ok(Some(k))
    }

    /// The kernel [`matmul`] uses: the override if set, else `ACG_CPU_KERNEL` (read once; an
    /// invalid or unrunnable value is reported once on stderr and ignored), else [`Kernel::best`].
    pub fn selected() -> Kernel {
        match OVERRIDE.load(Ordering::Relaxed) {
            NO_OVERRIDE => {}
            i => return Kernel::ALL[i as usize],
        }
        static DEFAULT: OnceLock<Kernel> = OnceLock::new();
        *DEFAULT.get_or_init(|| match Kernel::from_env() {
            Ok(Some(k)) => k,
            Ok(None) => Kernel::best(),
            Err(e) => {
                let best = Kernel::best();
                eprintln!("acg: {e}; using {}", best.name());
                best
            }
        })
    }
}

const NO_OVERRIDE: u8 = u8::MAX;
static OVERRIDE: AtomicU8 = AtomicU8::new(NO_OVERRIDE);

/// Forces [`matmul`] / [`matmul_fused`] onto one kernel process-wide (`None`: back to
/// [`Kernel::selected`]'s default). Errors if this machine cannot run it.
pub fn set_kernel_override(kernel: Option<Kernel>) -> Result<()> {
    match kernel {
        None => OVERRIDE.store(NO_OVERRIDE, Ordering::Relaxed),
        Some(k) if k.available() => {
            let i = Kernel::ALL.iter().position(|&a| a == k).expect("kernel listed in ALL");
            OVERRIDE.store(i as u8, Ordering::Relaxed);
        }
        Some(k) => {
            return Err(Error::Unsupported(format!(
                "the {} bf16 kernel cannot run on this machine",
                k.name()
            )))
        }
    }
    Ok(())
}

/// What a product does with its accumulators: `y = act(acc + bias)`, or `y += act(acc + bias)`
/// with `accumulate`. `bias` (if any) has at least `n` entries.
#[derive(Clone, Copy, Debug)]
pub struct Epilogue<'a> {
    pub bias: Option<&'a [f32]>,
    pub act: Activation,
    pub accumulate: bool,
}

impl Epilogue<'_> {
    /// `y = acc`.
    pub const STORE: Epilogue<'static> = Epilogue { bias: None, act: Activation::None, accumulate: false };
    /// `y += acc`.
    pub const ACCUMULATE: Epilogue<'static> =
        Epilogue { bias: None, act: Activation::None, accumulate: true };
}

/// `y[i*ldy + j] (= or +=) Σ_p x'[i*k + p] · W[j][p]` for `i < m`, `j < n` (`k = w.k()`,
/// `n = w.n()`; `x' = bf16(x)` where the kernel [rounds inputs](Kernel::rounds_inputs), else `x`),
/// with the [selected](Kernel::selected) kernel. Only the first `n` entries of each
/// `y` row are touched.
///
/// # Panics
/// If a slice is too short for the shape (a caller bug; checked once per call).
pub fn matmul(x: &[f32], m: usize, w: &PackedBf16, y: &mut [f32], ldy: usize, accumulate: bool) {
    let epi = if accumulate { Epilogue::ACCUMULATE } else { Epilogue::STORE };
    matmul_with(Kernel::selected(), x, m, w, y, ldy, &epi);
}

/// [`matmul`] with a bias / activation / residual epilogue fused in.
pub fn matmul_fused(x: &[f32], m: usize, w: &PackedBf16, y: &mut [f32], ldy: usize, epi: &Epilogue) {
    matmul_with(Kernel::selected(), x, m, w, y, ldy, epi);
}

/// [`matmul_fused`] on a given kernel (tests and benchmarks force each one through here).
///
/// # Panics
/// If a slice is too short for the shape, or the machine cannot run `kernel` (check
/// [`Kernel::available`] first).
pub fn matmul_with(
    kernel: Kernel,
    x: &[f32],
    m: usize,
    w: &PackedBf16,
    y: &mut [f32],
    ldy: usize,
    epi: &Epilogue,
) {
    let (n, k) = (w.n(), w.k());
    if m == 0 || n == 0 {
        return;
    }
    // The kernels use raw pointers: a safe function must not turn a short slice into an
    // out-of-bounds access, so this is checked in release builds too (once per call).
    assert!(
        ldy >= n && x.len() >= m * k && y.len() >= (m - 1) * ldy + n && epi.bias.is_none_or(|b| b.len() >= n),
        "bf16 matmul: slices too short for m={m} k={k} n={n} ldy={ldy} (x {}, y {}, bias {:?})",
        x.len(),
        y.len(),
        epi.bias.map(|b| b.len())
    );
    assert!(kernel.available(), "bf16 matmul: the {} kernel cannot run on this machine", kernel.name());
    let raw = RawEpi::new(epi);
    let yp = SyncPtr(y.as_mut_ptr());

    if k == 0 {
        // Empty sum: every accumulator is zero; the epilogue still applies (act(bias)).
        let zeros = [0f32; BLOCK_N];
        for i in 0..m {
            for j0 in (0..n).step_by(BLOCK_N) {
                let cols = BLOCK_N.min(n - j0);
                // SAFETY: row i < m, columns j0..j0+cols < n, inside the asserted `y`.
                unsafe {
                    epilogue_portable(
                        zeros.as_ptr(),
                        0,
                        1,
                        cols,
                        yp.get().add(i * ldy + j0),
                        ldy,
                        &raw.at(j0),
                    )
                };
            }
        }
        return;
    }

    let parallel = m * n * k >= PARALLEL_MIN_MACS && rayon::current_num_threads() > 1;
    let kp = w.kb() * BLOCK_K;
    let nblocks = w.nblocks();
    match kernel {
        #[cfg(target_arch = "x86_64")]
        Kernel::Amx => {
            let len = m.div_ceil(amx::TILE_M) * w.kb() * pack::TILE_ELEMS;
            with_buf(&X_BF16, len, |xp| {
                amx::pack_x(x, m, k, w.kb(), xp);
                let xp = &*xp;
                for_panels(nblocks, 1, parallel, |jb0, jb1| {
                    // SAFETY: AMX was checked available (CPU, OS permission, AVX-512F); `xp` is
                    // `pack_x`'s layout for m and kb; the panel's n-blocks lie in `w`; the assert
                    // above bounds `y`'s rows < m and columns < n, and panels are disjoint.
                    unsafe { amx::panel(xp.as_ptr(), m, w, jb0, jb1, yp.get(), ldy, &raw) }
                })
            });
        }
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512Bf16 => with_x_bf16(x, m, k, m, kp, |xp| {
            for_panels(nblocks, avx512bf16::NB, parallel, |jb0, jb1| {
                // SAFETY: as for AMX, with AVX512-BF16 checked available; `xp` holds `m × kp` bf16.
                unsafe { avx512bf16::panel(xp.as_ptr(), kp, m, w, jb0, jb1, yp.get(), ldy, &raw) }
            })
        }),
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => with_x_f32(x, m, k, kp, |xp| {
            for_panels(nblocks, fallback::avx512::NB, parallel, |jb0, jb1| {
                // SAFETY: as above, AVX-512F checked; `xp` holds `m × kp` f32.
                unsafe { fallback::avx512::panel(xp.as_ptr(), kp, m, w, jb0, jb1, yp.get(), ldy, &raw) }
            })
        }),
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2 => with_x_f32(x, m, k, kp, |xp| {
            for_panels(nblocks, fallback::avx2::NB, parallel, |jb0, jb1| {
                // SAFETY: as above, AVX2 + FMA checked; `xp` holds `m × kp` f32.
                unsafe { fallback::avx2::panel(xp.as_ptr(), kp, m, w, jb0, jb1, yp.get(), ldy, &raw) }
            })
        }),
        _ => with_x_f32(x, m, k, kp, |xp| {
            for_panels(nblocks, fallback::portable::NB, parallel, |jb0, jb1| {
                // SAFETY: `xp` holds `m × kp` f32; bounds as above.
                unsafe { fallback::portable::panel(xp.as_ptr(), kp, m, w, jb0, jb1, yp.get(), ldy, &raw) }
            })
        }),
    }
}

/// Calls `run(jb0, jb1)` over a partition of the n-blocks `0..nblocks`: in parallel, about 8
/// panels per thread (multiples of `granule` n-blocks) so that a core slowed by other processes
/// hands work to the other; each panel's weights are one contiguous stretch of the packing.
fn for_panels(nblocks: usize, granule: usize, parallel: bool, run: impl Fn(usize, usize) + Sync) {
    if !parallel {
        run(0, nblocks);
        return;
    }
    let wanted = rayon::current_num_threads() * 8;
    let panel = nblocks.div_ceil(wanted).next_multiple_of(granule).clamp(granule, 16.max(granule));
    (0..nblocks.div_ceil(panel)).into_par_iter().with_max_len(1).for_each(|p| {
        let jb0 = p * panel;
        run(jb0, (jb0 + panel).min(nblocks));
    });
}

/// `*mut f32` that may cross threads: panels write disjoint columns of `y`.
#[derive(Clone, Copy)]
struct SyncPtr(*mut f32);
// SAFETY: only ever used to write disjoint column ranges from different tasks.
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}
impl SyncPtr {
    /// A method so that closures capture the whole `Sync` wrapper, not the raw field.
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// The epilogue as the kernels see it: the bias as a raw pointer (null for none) so that it can
/// be offset by a panel's first column and shared between threads.
#[derive(Clone, Copy)]
pub(super) struct RawEpi {
    bias: *const f32,
    act: Activation,
    accumulate: bool,
}
// SAFETY: the bias is only read, and outlives the call that made the `RawEpi`.
unsafe impl Send for RawEpi {}
unsafe impl Sync for RawEpi {}

impl RawEpi {
    fn new(e: &Epilogue) -> Self {
        RawEpi {
            bias: e.bias.map_or(core::ptr::null(), |b| b.as_ptr()),
            act: e.act,
            accumulate: e.accumulate,
        }
    }
    /// The epilogue for columns from `j0` on.
    #[inline]
    fn at(&self, j0: usize) -> RawEpi {
        RawEpi { bias: if self.bias.is_null() { self.bias } else { self.bias.wrapping_add(j0) }, ..*self }
    }
}

/// `y[r][c] (= | +=) act(acc[r][c] + bias[c])` for `r < rows`, `c < cols`; `acc` rows are `lda`
/// floats apart. One loop per (activation, bias, accumulate) case so that each vectorises; the
/// activations are the f32 path's ([`super::ops::activate`]), so both paths agree on them.
///
/// # Safety
/// `acc` holds `rows` rows of `cols` floats at stride `lda`, `y` likewise at stride `ldy` (not
/// aliasing `acc`), and `epi.bias`, if not null, holds `cols` floats.
#[inline(always)]
unsafe fn epilogue_impl(
    acc: *const f32,
    lda: usize,
    rows: usize,
    cols: usize,
    y: *mut f32,
    ldy: usize,
    epi: &RawEpi,
) {
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn rows_with<const ACC: bool>(
        acc: *const f32,
        lda: usize,
        rows: usize,
        cols: usize,
        y: *mut f32,
        ldy: usize,
        bias: *const f32,
        f: impl Fn(f32) -> f32,
    ) {
        for r in 0..rows {
            let a = core::slice::from_raw_parts(acc.add(r * lda), cols);
            let d = core::slice::from_raw_parts_mut(y.add(r * ldy), cols);
            if bias.is_null() {
                for (d, &a) in d.iter_mut().zip(a) {
                    *d = if ACC { *d + f(a) } else { f(a) };
                }
            } else {
                let b = core::slice::from_raw_parts(bias, cols);
                for ((d, &a), &b) in d.iter_mut().zip(a).zip(b) {
                    *d = if ACC { *d + f(a + b) } else { f(a + b) };
                }
            }
        }
    }
    use super::ops::activate;
    macro_rules! go {
        ($f:expr) => {
            if epi.accumulate {
                rows_with::<true>(acc, lda, rows, cols, y, ldy, epi.bias, $f)
            } else {
                rows_with::<false>(acc, lda, rows, cols, y, ldy, epi.bias, $f)
            }
        };
    }
    match epi.act {
        Activation::None => go!(|v| v),
        Activation::Relu => go!(|v: f32| v.max(0.0)),
        Activation::Silu => go!(|v| activate(v, Activation::Silu)),
        Activation::GeluTanh => go!(|v| activate(v, Activation::GeluTanh)),
    }
}

/// [`epilogue_impl`] compiled for any CPU.
///
/// # Safety
/// As [`epilogue_impl`].
unsafe fn epilogue_portable(
    acc: *const f32,
    lda: usize,
    rows: usize,
    cols: usize,
    y: *mut f32,
    ldy: usize,
    epi: &RawEpi,
) {
    epilogue_impl(acc, lda, rows, cols, y, ldy, epi)
}

/// [`epilogue_impl`] compiled with AVX-512F (16 lanes for the activations).
///
/// # Safety
/// As [`epilogue_impl`], and the CPU supports AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn epilogue_avx512(
    acc: *const f32,
    lda: usize,
    rows: usize,
    cols: usize,
    y: *mut f32,
    ldy: usize,
    epi: &RawEpi,
) {
    epilogue_impl(acc, lda, rows, cols, y, ldy, epi)
}

/// [`epilogue_impl`] compiled with AVX2 + FMA.
///
/// # Safety
/// As [`epilogue_impl`], and the CPU supports AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn epilogue_avx2(
    acc: *const f32,
    lda: usize,
    rows: usize,
    cols: usize,
    y: *mut f32,
    ldy: usize,
    epi: &RawEpi,
) {
    epilogue_impl(acc, lda, rows, cols, y, ldy, epi)
}

/// Splits `m` rows into `⌈m/max⌉` blocks of near-equal size (17 → 6, 6, 5 for `max = 6`).
#[inline(always)]
fn row_blocks(m: usize, max: usize) -> impl Iterator<Item = (usize, usize)> {
    let nb = m.div_ceil(max);
    let base = m / nb;
    let extra = m % nb;
    (0..nb).map(move |b| (b * base + b.min(extra), base + usize::from(b < extra)))
}

thread_local! {
    /// Per calling thread, reused: the packed `x` is up to ~100 × k values, and allocating it per
    /// call would mean fresh page faults every time.
    static X_BF16: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
    static X_F32: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Runs `f` with the buffer of `cell` grown to `len` (a private buffer when re-entered: a rayon
/// worker may run another product while waiting for its own).
fn with_buf<T: Copy + Default, R>(
    cell: &'static std::thread::LocalKey<RefCell<Vec<T>>>,
    len: usize,
    f: impl FnOnce(&mut [T]) -> R,
) -> R {
    cell.with(|c| match c.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, T::default());
            }
            f(&mut buf[..len])
        }
        Err(_) => f(&mut vec![T::default(); len]),
    })
}

/// `x` as bf16, `[mp, kp]` row-major, rows ≥ m and columns ≥ k zero.
fn with_x_bf16<R>(x: &[f32], m: usize, k: usize, mp: usize, kp: usize, f: impl FnOnce(&[u16]) -> R) -> R {
    with_buf(&X_BF16, mp * kp, |buf| {
        for (i, row) in buf.chunks_exact_mut(kp).enumerate() {
            if i < m {
                convert_row_bf16(&x[i * k..(i + 1) * k], &mut row[..k]);
                row[k..].fill(0);
            } else {
                row.fill(0);
            }
        }
        f(buf)
    })
}

/// `x` copied as f32 rows of `kp`, columns ≥ k zero (the widening kernels read whole k-blocks).
fn with_x_f32<R>(x: &[f32], m: usize, k: usize, kp: usize, f: impl FnOnce(&[f32]) -> R) -> R {
    with_buf(&X_F32, m * kp, |buf| {
        for (i, row) in buf.chunks_exact_mut(kp).enumerate() {
            row[..k].copy_from_slice(&x[i * k..(i + 1) * k]);
            row[k..].fill(0.0);
        }
        f(buf)
    })
}

/// One row f32 → bf16 bits ([`f32_to_bf16`]); `VCVTNEPS2BF16` where available (bit-identical,
/// tested), which keeps the per-call conversion of `x` far below the product's time.
pub(super) fn convert_row_bf16(src: &[f32], dst: &mut [u16]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512bf16") && std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: features checked; the function reads `src` and writes `dst` within their lengths.
        unsafe { avx512bf16::convert_row(src, dst) };
        return;
    }
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = f32_to_bf16(s);
    }
}

#[cfg(test)]
mod tests;
