//! The AMX kernel: `TDPBF16PS` on 16×16 f32 accumulator tiles.
//!
//! Tile registers (all configured 16 rows × 64 bytes):
//! * `tmm0..tmm3`: C, one per 16-row tile of `x` (up to 64 rows per pass over the weights);
//! * `tmm4`, `tmm5`: A, the `x` tile (16 rows × 32 bf16), alternating between row tiles;
//! * `tmm6`, `tmm7`: B, the packed weight tile, alternating between k-blocks.
//!
//! Tile registers are not renamed, so loading the register that the previous `TDPBF16PS` still
//! reads would wait for it; alternating two registers per operand lets each load overlap the
//! previous product. With 4 C tiles a pass covers 64 rows of `x`; larger `m` (N1.5's 98 rows) takes
//! further passes over the same n-block, whose weights (16 columns × k, ≤ 200 KB) are then in L2.
//!
//! The weight stream (one contiguous stretch per panel) is software-prefetched [`PF_TILES`] tiles
//! ahead, on the first pass only.
//!
//! The instructions are emitted with `asm!` (the AMX intrinsics are not stable). Only this module
//! touches tile registers, always between its own `ldtilecfg` and `tilerelease` in one call on one
//! thread, so no other code can observe or disturb the tile state.

use core::arch::asm;
use std::arch::x86_64::*;
use std::sync::OnceLock;

use super::pack::{PackedBf16, BLOCK_K, BLOCK_N, TILE_ELEMS};
use super::{epilogue_avx512, row_blocks, RawEpi};

/// Rows of `x` per A / C tile.
pub(super) const TILE_M: usize = 16;
/// C tiles per pass.
const MAX_C: usize = 4;
/// Software-prefetch distance, in 1 KiB weight tiles.
const PF_TILES: usize = 8;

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

/// 16×16 f32 C tiles staged for the epilogue.
#[repr(C, align(64))]
struct Stage([[f32; TILE_M * BLOCK_N]; MAX_C]);

macro_rules! tileloadd {
    ($t:literal, $p:expr, $s:expr) => {
        asm!(concat!("tileloadd tmm", $t, ", [{p} + {s}*1]"), p = in(reg) $p, s = in(reg) $s,
             options(nostack, preserves_flags))
    };
}

/// Loads tile register `t` (4..=7) with 16 rows of 64 bytes, `stride` bytes apart.
///
/// # Safety
/// Inside [`panel`]'s configured region; the 16 rows are readable.
#[inline(always)]
unsafe fn load(t: usize, p: *const u16, stride: usize) {
    match t {
        4 => tileloadd!(4, p, stride),
        5 => tileloadd!(5, p, stride),
        6 => tileloadd!(6, p, stride),
        _ => tileloadd!(7, p, stride),
    }
}

/// `C[c] += A[a] · B[b]` (c < 4, a ∈ {4, 5}, b ∈ {6, 7}).
///
/// # Safety
/// Inside [`panel`]'s configured region.
#[inline(always)]
unsafe fn dp(c: usize, a: usize, b: usize) {
    macro_rules! d {
        ($c:literal, $a:literal, $b:literal) => {
            asm!(concat!("tdpbf16ps tmm", $c, ", tmm", $a, ", tmm", $b), options(nostack, preserves_flags))
        };
    }
    match (c, a, b) {
        (0, 4, 6) => d!(0, 4, 6),
        (0, 4, _) => d!(0, 4, 7),
        (0, _, 6) => d!(0, 5, 6),
        (0, _, _) => d!(0, 5, 7),
        (1, 4, 6) => d!(1, 4, 6),
        (1, 4, _) => d!(1, 4, 7),
        (1, _, 6) => d!(1, 5, 6),
        (1, _, _) => d!(1, 5, 7),
        (2, 4, 6) => d!(2, 4, 6),
        (2, 4, _) => d!(2, 4, 7),
        (2, _, 6) => d!(2, 5, 6),
        (2, _, _) => d!(2, 5, 7),
        (3, 4, 6) => d!(3, 4, 6),
        (3, 4, _) => d!(3, 4, 7),
        (3, _, 6) => d!(3, 5, 6),
        (_, _, _) => d!(3, 5, 7),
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

/// Stores C tile `c` (< 4) as 16 rows of 16 f32, `stride` bytes apart.
///
/// # Safety
/// Inside [`panel`]'s configured region; the 16 rows are writable.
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

/// One pass: `NT` C tiles (rows `16·NT` of `x` from `xg`) over all `kb` k-blocks of one n-block
/// (`wblk`), left in `tmm0..NT`.
///
/// # Safety
/// Inside [`panel`]'s configured region; `xg` has `16·NT` rows of `kp = 32·kb` bf16 (`ldx` bytes
/// apart), `wblk` `kb` tiles. Prefetches (never faulting) stop at `pf_end`.
#[inline(always)]
unsafe fn pass<const NT: usize>(
    xg: *const u16,
    ldx: usize,
    wblk: *const u16,
    kb: usize,
    pf_end: Option<*const u16>,
) {
    for c in 0..NT {
        zero(c);
    }
    let x_tile = TILE_M * ldx / 2;
    let step = |t: usize, b: usize| {
        let wt = wblk.add(t * TILE_ELEMS);
        if let Some(end) = pf_end {
            let pf = wt.wrapping_add(PF_TILES * TILE_ELEMS);
            if pf < end {
                for l in 0..16 {
                    _mm_prefetch::<_MM_HINT_T0>(pf.add(l * 32) as *const i8);
                }
            }
        }
        load(b, wt, 64);
        let xa = xg.add(t * BLOCK_K);
        for r in 0..NT {
            let a = 4 + (r & 1);
            load(a, xa.add(r * x_tile), ldx);
            dp(r, a, b);
        }
    };
    let mut t = 0;
    while t + 2 <= kb {
        step(t, 6);
        step(t + 1, 7);
        t += 2;
    }
    if t < kb {
        step(t, 6);
    }
}

/// All rows of `x` × n-blocks `jb0..jb1` of `w`, epilogue included.
///
/// `xp` is `x` as bf16, `[⌈m/16⌉·16, kp]` row-major, zero padded (`kp = 32·w.kb()`).
///
/// # Safety
/// AMX is [`usable`] and the CPU has AVX-512F; `xp` holds `⌈m/16⌉·16 · kp` u16; `jb1 ≤
/// w.nblocks()`; `y` holds rows `< m` (stride `ldy`) of columns `< w.n()`, and no other thread
/// touches columns `16·jb0 .. 16·jb1` of them meanwhile; `epi.bias`, if set, holds `w.n()` floats.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn panel(
    xp: *const u16,
    kp: usize,
    m: usize,
    w: &PackedBf16,
    jb0: usize,
    jb1: usize,
    y: *mut f32,
    ldy: usize,
    epi: &RawEpi,
) {
    let mut cfg = TileCfg { palette: 1, start_row: 0, _reserved: [0; 14], colsb: [0; 16], rows: [0; 16] };
    for t in 0..8 {
        cfg.colsb[t] = 64;
        cfg.rows[t] = 16;
    }
    asm!("ldtilecfg [{}]", in(reg) &cfg, options(nostack, preserves_flags));

    let (kb, n) = (w.kb(), w.n());
    let tiles = w.tiles().as_ptr();
    let ldx = kp * 2;
    let row_tiles = m.div_ceil(TILE_M);
    let pf_end = tiles.add(jb1 * kb * TILE_ELEMS);
    let mut stage = core::mem::MaybeUninit::<Stage>::uninit();
    let st = stage.as_mut_ptr() as *mut f32;
    for jb in jb0..jb1 {
        let wblk = tiles.add(jb * kb * TILE_ELEMS);
        let cols = BLOCK_N.min(n - jb * BLOCK_N);
        let e = epi.at(jb * BLOCK_N);
        for (g, (t0, nt)) in row_blocks(row_tiles, MAX_C).enumerate() {
            let xg = xp.add(t0 * TILE_M * kp);
            let pf = if g == 0 { Some(pf_end) } else { None };
            match nt {
                1 => pass::<1>(xg, ldx, wblk, kb, pf),
                2 => pass::<2>(xg, ldx, wblk, kb, pf),
                3 => pass::<3>(xg, ldx, wblk, kb, pf),
                _ => pass::<4>(xg, ldx, wblk, kb, pf),
            }
            for c in 0..nt {
                store(c, st.add(c * TILE_M * BLOCK_N), 64);
            }
            for c in 0..nt {
                let row0 = (t0 + c) * TILE_M;
                let rows = TILE_M.min(m - row0);
                epilogue_avx512(
                    st.add(c * TILE_M * BLOCK_N),
                    BLOCK_N,
                    rows,
                    cols,
                    y.add(row0 * ldy + jb * BLOCK_N),
                    ldy,
                    &e,
                );
            }
        }
    }
    asm!("tilerelease", options(nostack, preserves_flags));
}
