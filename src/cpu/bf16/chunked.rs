//! The loop nest shared by the vector kernels (AVX512-BF16 and the widening ones).
//!
//! For each group of up to `NB` n-blocks (16 columns each), `k` is walked in chunks of
//! [`KC_PAIRS`] pairs (128 inputs): a chunk's weights (≤ 4 n-blocks × 4 KiB) and the chunk of every
//! row of `x` stay in L1 while all the row blocks multiply them. Accumulators are parked in a
//! per-panel scratch between chunks; after the last chunk the epilogue reads them from there.
//! While a chunk is multiplied, each row block requests its share of the *next* chunk's weight
//! lines into L2, so the memory stream runs under the arithmetic in small batches (measured on
//! the f32 kernel, see `super::super::gemm`: one burst per chunk was slower than none).

use super::pack::{PackedBf16, BLOCK_N, TILE_ELEMS};
use super::{row_blocks, RawEpi};

/// Pairs of `k` per chunk.
pub(super) const KC_PAIRS: usize = 64;
/// Floats per row of the accumulator scratch: room for 4 n-blocks.
pub(super) const ACC_LD: usize = 4 * BLOCK_N;

/// One micro-kernel call: rows `x[0..nx]` × n-blocks `w[0..nb]`, pairs `0..pairs` of the chunk.
pub(super) struct Block {
    /// First row of `x` at the chunk's first pair (element type per kernel: bf16 or f32).
    pub x: *const u8,
    /// Bytes between rows of `x`.
    pub ldx: usize,
    pub nx: usize,
    /// n-block 0 of the group at the chunk's first pair; pair `p` of n-block `b` is the 32 u16 at
    /// `w + b·wstride + 32·p`.
    pub w: *const u16,
    pub wstride: usize,
    /// Valid n-blocks (≥ 1). A kernel that always computes its full width reads block
    /// `min(b, nb − 1)` for the others; those columns are never stored.
    pub nb: usize,
    pub pairs: usize,
    /// `nx` rows of [`ACC_LD`] f32: loaded unless `first`, stored back always.
    pub acc: *mut f32,
    pub first: bool,
}

/// A micro-kernel.
///
/// # Safety (of calling one)
/// The CPU supports its instruction set, and every pointer of the [`Block`] is valid as described.
pub(super) type Micro = unsafe fn(&Block);
/// An epilogue ([`super::epilogue_impl`] compiled for some instruction set).
pub(super) type Epi = unsafe fn(*const f32, usize, usize, usize, *mut f32, usize, &RawEpi);

/// Runs a panel (n-blocks `jb0..jb1`, all `m` rows) through `micro`.
///
/// `xp` is `x` packed by the caller: `m` rows of `kp = 32·w.kb()` elements of `xsize` bytes.
///
/// # Safety
/// `micro` and `epi_fn` can run on this CPU; `xp` holds `m·kp` elements; `jb1 ≤ w.nblocks()`;
/// `y` holds rows `< m` (stride `ldy`) of columns `< w.n()`, and no other thread touches columns
/// `16·jb0 .. 16·jb1` meanwhile; `epi.bias`, if set, holds `w.n()` floats; `nb_max ≤ 4`.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn drive(
    micro: Micro,
    epi_fn: Epi,
    nb_max: usize,
    r_max: usize,
    xsize: usize,
    xp: *const u8,
    kp: usize,
    m: usize,
    w: &PackedBf16,
    jb0: usize,
    jb1: usize,
    y: *mut f32,
    ldy: usize,
    epi: &RawEpi,
) {
    debug_assert!(nb_max <= ACC_LD / BLOCK_N);
    let (kb, n) = (w.kb(), w.n());
    let tiles = w.tiles().as_ptr();
    let pairs_total = kb * BLOCK_N;
    let n_chunks = pairs_total.div_ceil(KC_PAIRS);
    let n_rb = m.div_ceil(r_max);
    let mut scratch = vec![0f32; n_rb * r_max * ACC_LD];
    let wstride = kb * TILE_ELEMS;
    let ldx = kp * xsize;

    let mut jg = jb0;
    while jg < jb1 {
        let nb = nb_max.min(jb1 - jg);
        let wg = tiles.add(jg * wstride);
        let cols = (nb * BLOCK_N).min(n - jg * BLOCK_N);
        let e = epi.at(jg * BLOCK_N);
        for c in 0..n_chunks {
            let p0 = c * KC_PAIRS;
            let pairs = KC_PAIRS.min(pairs_total - p0);
            // The chunk after this one: (first n-block pointer, n-blocks, first pair, pairs).
            let next = if c + 1 < n_chunks {
                Some((wg, nb, p0 + KC_PAIRS, KC_PAIRS.min(pairs_total - p0 - KC_PAIRS)))
            } else if jg + nb < jb1 {
                Some((
                    tiles.add((jg + nb) * wstride),
                    nb_max.min(jb1 - jg - nb),
                    0,
                    KC_PAIRS.min(pairs_total),
                ))
            } else {
                None
            };
            let last = c + 1 == n_chunks;
            for (bi, (i0, nx)) in row_blocks(m, r_max).enumerate() {
                // One weight line per pair and n-block; row block `bi` takes every n_rb-th.
                #[cfg(target_arch = "x86_64")]
                if let Some((nw, nnb, np0, npairs)) = next {
                    use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T1};
                    for l in (bi..nnb * npairs).step_by(n_rb) {
                        let (b, p) = (l / npairs, l % npairs);
                        _mm_prefetch::<_MM_HINT_T1>(nw.add(b * wstride + (np0 + p) * 32) as *const i8);
                    }
                }
                let acc = scratch.as_mut_ptr().add(bi * r_max * ACC_LD);
                micro(&Block {
                    x: xp.add((i0 * kp + 2 * p0) * xsize),
                    ldx,
                    nx,
                    w: wg.add(p0 * 32),
                    wstride,
                    nb,
                    pairs,
                    acc,
                    first: c == 0,
                });
                if last {
                    epi_fn(acc, ACC_LD, nx, cols, y.add(i0 * ldy + jg * BLOCK_N), ldy, &e);
                }
            }
        }
        jg += nb;
    }
}
