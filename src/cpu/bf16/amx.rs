//! The AMX kernel: `TDPBF16PS` on 16×16 f32 accumulator tiles.
//!
//! `x` is the A operand: per call it is packed *tile-major* (each 16-row × 32-k tile one
//! contiguous KiB, zero padded), so that an A load reads 16 consecutive lines. The packed weight
//! tile is the B operand. Every tile register holds 16 rows × 64 bytes except that the last row
//! tile of `x` is configured with only its real rows (17 rows load 16 + 1 lines, not 32).
//!
//! What limits this kernel at skinny `m` is not the multiplier (one `TDPBF16PS` per ~14 TSC cycles,
//! measured) but the A loads: every weight tile needs the `x` tiles of the same k-block, and those
//! come from L2 once `x` outgrows L1. Measured single-threaded (thread CPU time) at 34 × 1536 →
//! 6144 with the first version (x row-major, one n-block per pass, padded rows): 6.8 GB/s of
//! weights, 10.2 GB/s with the A loads removed, 10.9 GB/s for a plain read. So a pass shares each
//! A load between as many weight tiles as the 8 tile registers allow:
//!
//! * `m ≤ 16` ("wide", 1 row tile): C = `tmm0..3`, 4 n-blocks per pass, A = `tmm4`, B alternating
//!   `tmm6`/`tmm7`: one A load per 4 weight tiles.
//! * `m ≤ 32` ("wide", 2 row tiles): C = `tmm0..3` (2 × 2), A = `tmm4`, `tmm5`, B = `tmm6`, `tmm7`:
//!   one A pair per 2 weight tiles.
//! * `m ≤ 48` ("tall", 3 row tiles): C = `tmm0..2`, full A tiles alternating `tmm4`/`tmm5`, the
//!   partial last one in `tmm3`, B alternating `tmm6`/`tmm7` between k-blocks.
//! * `m ≤ 64` ("tall", 4 row tiles, last one zero padded); larger `m` in groups of ≤ 4 row tiles,
//!   each group a further pass over the panel's weights (then from L2/L3 rather than DRAM).
//!
//! Measured after these changes (same conditions): 17 rows 10–12 GB/s, i.e. the plain read's
//! rate; 34 rows 8–9.6 GB/s. With the weights warm in L2 (1536 × 256), one weight tile costs
//! ~24 ns at 17 rows and ~44 ns at 34 rows (3 `TDPBF16PS` + 4 tile loads): the tile unit's chain,
//! not the multiplier, is what remains at 34 rows. Tried and dropped: FMA-ing the rows past the
//! last full tile with AVX-512 from the weight tile already in L1, instead of a partial tile
//! (the x broadcasts saturate the load ports: 35 ns per tile at 17 rows, and no better cold);
//! software-pipelining the next B load ahead of the current products (slower cold); 3 row tiles
//! × 2 n-blocks with one A and one B register, for two weight streams (within noise). Cold,
//! single-threaded, 1536 → 6144, per weight tile against a plain read of the same bytes: 16–17
//! rows 87 vs 78–85 ns, 32 rows 103 vs 88, 34 rows 115–130 vs 70–87, 48 rows 150 vs 88.
//!
//! Registers alternate because tile registers are not renamed: reloading the register an
//! in-flight `TDPBF16PS` reads would wait for it. The weight streams are software-prefetched
//! [`PF_TILES`] tiles ahead on the first group's pass.
//!
//! The instructions are emitted with `asm!` (the AMX intrinsics are not stable). Only this module
//! touches tile registers, always between its own `ldtilecfg` and `tilerelease` within one call on
//! one thread, so no other code can observe or disturb the tile state.

use core::arch::asm;
use std::arch::x86_64::*;
use std::sync::OnceLock;

use super::pack::{PackedBf16, BLOCK_K, BLOCK_N, TILE_ELEMS};
use super::{epilogue_avx512, row_blocks, RawEpi};

/// Rows of `x` per A / C tile.
pub(super) const TILE_M: usize = 16;
/// C tiles per pass.
const MAX_C: usize = 4;
/// Software-prefetch distance, in 1 KiB weight tiles, into L2 (T1): measured against T0 and no
/// prefetch at 8, 16 and 32 tiles (single thread, 34 × 1536 → 6144, cold): T1 at 16 was best by
/// a few per cent, within the noise of the shared VM; T0 ties up L1 fill buffers that the `x`
/// tile loads need.
const PF_TILES: usize = 16;

/// Linux's `arch_prctl` request for permission to use an extended state component.
const ARCH_REQ_XCOMP_PERM: libc::c_ulong = 0x1023;
/// ... and the query of the components permitted.
const ARCH_GET_XCOMP_PERM: libc::c_ulong = 0x1022;
/// XSAVE state component 18: the AMX tile data.
const XFEATURE_XTILEDATA: libc::c_ulong = 18;

/// Whether AMX-BF16 can be used: the CPU has AMX-TILE and AMX-BF16, the OS enables the tile
/// state in XCR0, and Linux grants this process the tile data permission (asked once; a refusal
/// — an old kernel, a seccomp filter, a sigaltstack too small — makes AMX unavailable and the
/// other kernels take over).
pub(super) fn usable() -> bool {
    static USABLE: OnceLock<bool> = OnceLock::new();
    *USABLE.get_or_init(|| cpu_has_amx() && os_grants_tiles())
}

fn cpu_has_amx() -> bool {
    // CPUID is safe to call on x86-64; leaf 0 gives the highest leaf.
    let max_leaf = __cpuid(0).eax;
    if max_leaf < 7 {
        return false;
    }
    let l7 = __cpuid_count(7, 0);
    let (amx_bf16, amx_tile) = (l7.edx & (1 << 22) != 0, l7.edx & (1 << 24) != 0);
    let osxsave = __cpuid(1).ecx & (1 << 27) != 0;
    if !(amx_bf16 && amx_tile && osxsave) {
        return false;
    }
    // XCR0 bits 17 (XTILECFG) and 18 (XTILEDATA): the OS manages the tile state.
    // SAFETY: OSXSAVE is set, so XGETBV is enabled; `xcr0` has the `xsave` target feature.
    let xcr0 = unsafe { xcr0() };
    xcr0 & (0b11 << 17) == 0b11 << 17
}

/// # Safety
/// CPUID.1:ECX.OSXSAVE is set.
#[target_feature(enable = "xsave")]
unsafe fn xcr0() -> u64 {
    _xgetbv(0)
}

#[cfg(target_os = "linux")]
fn os_grants_tiles() -> bool {
    // SAFETY: arch_prctl with these codes only reads/writes the kernel's per-process permission
    // bitmap and the u64 we pass for the query; an unknown code fails with EINVAL.
    unsafe {
        if libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) != 0 {
            return false;
        }
        let mut perm: u64 = 0;
        if libc::syscall(libc::SYS_arch_prctl, ARCH_GET_XCOMP_PERM, &mut perm as *mut u64) != 0 {
            return false;
        }
        perm & (1 << XFEATURE_XTILEDATA) != 0
    }
}

/// Other OSes: not attempted (Windows and macOS need their own protocols; none is tested).
#[cfg(not(target_os = "linux"))]
fn os_grants_tiles() -> bool {
    false
}

/// The 64-byte `ldtilecfg` operand (palette 1).
#[repr(C, align(64))]
struct TileCfg {
    palette: u8,
    start_row: u8,
    _reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl TileCfg {
    /// All 8 registers 16 rows × 64 bytes, then `rows[t] = r` for each `(t, r)` of `partial`.
    fn new(partial: &[(usize, usize)]) -> Self {
        let mut c = TileCfg { palette: 1, start_row: 0, _reserved: [0; 14], colsb: [0; 16], rows: [0; 16] };
        for t in 0..8 {
            c.colsb[t] = 64;
            c.rows[t] = TILE_M as u8;
        }
        for &(t, r) in partial {
            c.rows[t] = r as u8;
        }
        c
    }

    /// # Safety
    /// The CPU has AMX and the OS granted the tile state ([`usable`]).
    #[inline(always)]
    unsafe fn load(&self) {
        asm!("ldtilecfg [{}]", in(reg) self, options(nostack, preserves_flags));
    }
}

/// 16×16 f32 C tiles staged for the epilogue.
#[repr(C, align(64))]
struct Stage([[f32; TILE_M * BLOCK_N]; MAX_C]);

/// Loads tile register `t` (3..=7) with rows of 64 bytes, `stride` bytes apart.
///
/// # Safety
/// Inside [`panel`]'s configured region; the configured rows are readable.
#[inline(always)]
unsafe fn load(t: usize, p: *const u16, stride: usize) {
    macro_rules! l {
        ($t:literal) => {
            asm!(concat!("tileloadd tmm", $t, ", [{p} + {s}*1]"), p = in(reg) p, s = in(reg) stride,
                 options(nostack, preserves_flags))
        };
    }
    match t {
        3 => l!(3),
        4 => l!(4),
        5 => l!(5),
        6 => l!(6),
        _ => l!(7),
    }
}

/// `C[c] += A[a] · B[b]` (c < 4, a ∈ {3, 4, 5}, b ∈ {6, 7}).
///
/// # Safety
/// Inside [`panel`]'s configured region, with rows/columns that agree.
#[inline(always)]
unsafe fn dp(c: usize, a: usize, b: usize) {
    macro_rules! d {
        ($c:literal, $a:literal, $b:literal) => {
            asm!(concat!("tdpbf16ps tmm", $c, ", tmm", $a, ", tmm", $b), options(nostack, preserves_flags))
        };
    }
    macro_rules! by_b {
        ($c:literal, $a:literal) => {
            if b == 6 {
                d!($c, $a, 6)
            } else {
                d!($c, $a, 7)
            }
        };
    }
    macro_rules! by_a {
        ($c:literal) => {
            match a {
                3 => by_b!($c, 3),
                4 => by_b!($c, 4),
                _ => by_b!($c, 5),
            }
        };
    }
    match c {
        0 => by_a!(0),
        1 => by_a!(1),
        2 => by_a!(2),
        _ => by_a!(3),
    }
}

/// Zeroes C tile `c` (< 4).
///
/// # Safety
/// Inside [`panel`]'s configured region.
#[inline(always)]
unsafe fn zero(c: usize) {
    match c {
        0 => asm!("tilezero tmm0", options(nostack, preserves_flags)),
        1 => asm!("tilezero tmm1", options(nostack, preserves_flags)),
        2 => asm!("tilezero tmm2", options(nostack, preserves_flags)),
        _ => asm!("tilezero tmm3", options(nostack, preserves_flags)),
    }
}

/// Stores C tile `c` (< 4), its configured rows of 16 f32, `stride` bytes apart.
///
/// # Safety
/// Inside [`panel`]'s configured region; the rows are writable.
#[inline(always)]
unsafe fn store(c: usize, p: *mut f32, stride: usize) {
    macro_rules! s {
        ($t:literal) => {
            asm!(concat!("tilestored [{p} + {s}*1], tmm", $t), p = in(reg) p, s = in(reg) stride,
                 options(nostack, preserves_flags))
        };
    }
    match c {
        0 => s!(0),
        1 => s!(1),
        2 => s!(2),
        _ => s!(3),
    }
}

/// Prefetches the 16 lines of the weight tile `PF_TILES` after `wt` into L2, unless past `end`.
#[inline(always)]
unsafe fn prefetch_ahead(wt: *const u16, end: *const u16) {
    let pf = wt.wrapping_add(PF_TILES * TILE_ELEMS);
    if pf < end {
        for l in 0..16 {
            _mm_prefetch::<_MM_HINT_T1>(pf.add(l * 32) as *const i8);
        }
    }
}

/// What one pass works on: the group's `x` tiles (tile `(r, t)` at `x + (r·kb + t)·512`), `kb`
/// k-blocks, n-block 0 of the pass at `w` (n-block `b` at `w + b·kb·512`), the prefetch limit.
#[derive(Clone, Copy)]
struct PassArgs {
    x: *const u16,
    kb: usize,
    w: *const u16,
    pf_end: Option<*const u16>,
}

/// "Wide" pass: `NT ≤ 2` row tiles, all A tiles of a k-block loaded once and shared by `NB`
/// n-blocks (`NT·NB ≤ 4`); C tiles by [`c_tile`], A `r` is `tmm(4 + r)`, n-block `b`'s B
/// alternates `tmm6` / `tmm7`.
///
/// # Safety
/// Inside [`panel`]'s configured region (configured for this pass's rows); the tiles exist.
#[inline(always)]
unsafe fn pass_wide<const NT: usize, const NB: usize>(a: PassArgs) {
    for r in 0..NT {
        for b in 0..NB {
            zero(c_tile(NT, r, b));
        }
    }
    let wstride = a.kb * TILE_ELEMS;
    for t in 0..a.kb {
        for r in 0..NT {
            load(4 + r, a.x.add((r * a.kb + t) * TILE_ELEMS), 64);
        }
        for b in 0..NB {
            let wt = a.w.add(b * wstride + t * TILE_ELEMS);
            if let Some(end) = a.pf_end {
                prefetch_ahead(wt, end);
            }
            let breg = 6 + (b & 1);
            load(breg, wt, 64);
            for r in 0..NT {
                dp(c_tile(NT, r, b), 4 + r, breg);
            }
        }
    }
}

/// "Tall" pass: `NT ∈ {3, 4}` row tiles × one n-block; C tile `r` is `tmm r`, A alternates
/// `tmm4` / `tmm5` (the partial last tile of `NT = 3` uses `tmm3`), B alternates `tmm6` / `tmm7`
/// between k-blocks.
///
/// # Safety
/// As [`pass_wide`].
#[inline(always)]
unsafe fn pass_tall<const NT: usize>(a: PassArgs, partial: bool) {
    for c in 0..NT {
        zero(c);
    }
    let step = |t: usize, breg: usize| {
        let wt = a.w.add(t * TILE_ELEMS);
        if let Some(end) = a.pf_end {
            prefetch_ahead(wt, end);
        }
        load(breg, wt, 64);
        for r in 0..NT {
            let areg = if NT == 3 && partial && r == 2 { 3 } else { 4 + (r & 1) };
            load(areg, a.x.add((r * a.kb + t) * TILE_ELEMS), 64);
            dp(r, areg, breg);
        }
    };
    let mut t = 0;
    while t + 2 <= a.kb {
        step(t, 6);
        step(t + 1, 7);
        t += 2;
    }
    if t < a.kb {
        step(t, 6);
    }
}

/// All rows of `x` × n-blocks `jb0..jb1` of `w`, epilogue included.
///
/// `xp` is `x` packed by [`pack_x`].
///
/// # Safety
/// AMX is [`usable`] and the CPU has AVX-512F; `xp` holds [`pack_x`]'s layout for these `m` and
/// `w.kb()`; `jb1 ≤ w.nblocks()`; `y` holds rows `< m` (stride `ldy`) of columns `< w.n()`, and no
/// other thread touches columns `16·jb0 .. 16·jb1` of them meanwhile; `epi.bias`, if set, holds
/// `w.n()` floats.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn panel(
    xp: *const u16,
    m: usize,
    w: &PackedBf16,
    jb0: usize,
    jb1: usize,
    y: *mut f32,
    ldy: usize,
    epi: &RawEpi,
) {
    let (kb, n) = (w.kb(), w.n());
    let tiles = w.tiles().as_ptr();
    let wstride = kb * TILE_ELEMS;
    let pf_end = tiles.add(jb1 * wstride);
    let row_tiles = m.div_ceil(TILE_M);
    let mut stage = core::mem::MaybeUninit::<Stage>::uninit();
    let st = stage.as_mut_ptr() as *mut f32;

    for (g, (t0, nt)) in row_blocks(row_tiles, MAX_C).enumerate() {
        let rows_of = |r: usize| TILE_M.min(m - (t0 + r) * TILE_M);
        let last = rows_of(nt - 1);
        let partial = last < TILE_M;
        // The registers that hold the last row tile get its real row count (except with 4 row
        // tiles, which leave no spare register for a partial A: that tile is zero padded).
        let cfg = match nt {
            1 => TileCfg::new(&[(0, last), (1, last), (2, last), (3, last), (4, last)]),
            2 => TileCfg::new(&[(2, last), (3, last), (5, last)]),
            3 if partial => TileCfg::new(&[(2, last), (3, last)]),
            _ => TileCfg::new(&[]),
        };
        cfg.load();
        let x = xp.add(t0 * kb * TILE_ELEMS);
        let pf = if g == 0 { Some(pf_end) } else { None };
        let mut jb = jb0;
        while jb < jb1 {
            let a = PassArgs { x, kb, w: tiles.add(jb * wstride), pf_end: pf };
            let nb = match (nt, jb1 - jb) {
                (1, left) if left >= 4 => {
                    pass_wide::<1, 4>(a);
                    4
                }
                (1, 3) => {
                    pass_wide::<1, 3>(a);
                    3
                }
                (1, 2) => {
                    pass_wide::<1, 2>(a);
                    2
                }
                (1, _) => {
                    pass_wide::<1, 1>(a);
                    1
                }
                (2, left) if left >= 2 => {
                    pass_wide::<2, 2>(a);
                    2
                }
                (2, _) => {
                    pass_wide::<2, 1>(a);
                    1
                }
                (3, _) => {
                    pass_tall::<3>(a, partial);
                    1
                }
                _ => {
                    pass_tall::<4>(a, partial);
                    1
                }
            };
            for r in 0..nt {
                for b in 0..nb {
                    let c = c_tile(nt, r, b);
                    store(c, st.add(c * TILE_M * BLOCK_N), 64);
                }
            }
            for r in 0..nt {
                let row0 = (t0 + r) * TILE_M;
                for b in 0..nb {
                    let c = c_tile(nt, r, b);
                    let j0 = (jb + b) * BLOCK_N;
                    let cols = BLOCK_N.min(n - j0);
                    let acc = st.add(c * TILE_M * BLOCK_N);
                    epilogue_avx512(acc, BLOCK_N, rows_of(r), cols, y.add(row0 * ldy + j0), ldy, &epi.at(j0));
                }
            }
            jb += nb;
        }
    }
    asm!("tilerelease", options(nostack, preserves_flags));
}

/// The C tile of row tile `r`, n-block `b` in a pass over `nt` row tiles: 1 row tile → `tmm b`
/// (b < 4); 2 → `tmm(2r + b)` (b < 2), so that the partial row tile's C tiles are always
/// `tmm2`/`tmm3` whatever the pass width; 3 or 4 → `tmm r`.
#[inline(always)]
fn c_tile(nt: usize, r: usize, b: usize) -> usize {
    match nt {
        1 => b,
        2 => 2 * r + b,
        _ => r,
    }
}

/// Packs `x` (`m × k` f32) for [`panel`]: row tile `r` (rows `16r..16r+16`), k-block `t` is the
/// contiguous 16 × 32 bf16 tile at `(r·kb + t)·512`; rows ≥ m and k ≥ `k` are zero.
pub(super) fn pack_x(x: &[f32], m: usize, k: usize, kb: usize, out: &mut [u16]) {
    let row_tiles = m.div_ceil(TILE_M);
    debug_assert!(out.len() >= row_tiles * kb * TILE_ELEMS);
    let mut row = vec![0u16; kb * BLOCK_K];
    for i in 0..row_tiles * TILE_M {
        let (r, ii) = (i / TILE_M, i % TILE_M);
        if i < m {
            super::convert_row_bf16(&x[i * k..(i + 1) * k], &mut row[..k]);
            row[k..].fill(0);
        } else {
            row.fill(0);
        }
        for t in 0..kb {
            let dst = (r * kb + t) * TILE_ELEMS + ii * BLOCK_K;
            out[dst..dst + BLOCK_K].copy_from_slice(&row[t * BLOCK_K..(t + 1) * BLOCK_K]);
        }
    }
}
