//! The AVX512-BF16 kernel: `VDPBF16PS` with the packed weight pair-row as one operand.
//!
//! A 64-byte pair-row of the packing is 16 columns × one pair of `k` — exactly a `__m512bh` whose
//! lane `c` is `(W[c][2p], W[c][2p+1])`. Broadcasting the pair `(x[r][2p], x[r][2p+1])` to all 16
//! lanes (one 32-bit broadcast) makes one `VDPBF16PS` add both products of a pair to 16 columns of
//! one row. A register block is [`R`] rows × [`NB`] n-blocks: 24 accumulators, 4 weight vectors,
//! the broadcast.

use std::arch::x86_64::*;

use super::chunked::{drive, Block, ACC_LD};
use super::pack::PackedBf16;
use super::{epilogue_avx512, RawEpi};

/// n-blocks (of 16 columns) per register block.
pub(super) const NB: usize = 4;
/// Rows per register block.
const R: usize = 6;

/// A panel: n-blocks `jb0..jb1`, all rows. `xp` is `x` as bf16, `[m, kp]`, zero padded.
///
/// # Safety
/// The CPU supports AVX-512F and AVX512-BF16; otherwise as [`drive`] with 2-byte elements.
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
    drive(micro, epilogue_avx512, NB, R, 2, xp as *const u8, kp, m, w, jb0, jb1, y, ldy, epi)
}

/// # Safety
/// As [`super::chunked::Micro`], on a CPU with AVX-512F and AVX512-BF16.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn micro(b: &Block) {
    match b.nx {
        1 => block::<1>(b),
        2 => block::<2>(b),
        3 => block::<3>(b),
        4 => block::<4>(b),
        5 => block::<5>(b),
        _ => block::<6>(b),
    }
}

/// # Safety
/// As [`micro`], with `b.nx == NX`.
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn block<const NX: usize>(b: &Block) {
    let mut acc = [[_mm512_setzero_ps(); NB]; NX];
    if !b.first {
        for (r, a) in acc.iter_mut().enumerate() {
            for (c, v) in a.iter_mut().enumerate() {
                *v = _mm512_loadu_ps(b.acc.add(r * ACC_LD + c * 16));
            }
        }
    }
    let wp: [*const u16; NB] = core::array::from_fn(|c| b.w.add(c.min(b.nb - 1) * b.wstride));
    let x = b.x as *const u16;
    let ldx = b.ldx / 2;
    for p in 0..b.pairs {
        let wv: [__m512bh; NB] = core::array::from_fn(|c| {
            core::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(wp[c].add(p * 32) as *const _))
        });
        for (r, a) in acc.iter_mut().enumerate() {
            let pair = (x.add(r * ldx + 2 * p) as *const i32).read_unaligned();
            let xv = core::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(pair));
            for (v, &wc) in a.iter_mut().zip(wv.iter()) {
                *v = _mm512_dpbf16_ps(*v, xv, wc);
            }
        }
    }
    for (r, a) in acc.iter().enumerate() {
        for (c, v) in a.iter().enumerate() {
            _mm512_storeu_ps(b.acc.add(r * ACC_LD + c * 16), *v);
        }
    }
}

/// `dst[i] = f32_to_bf16(src[i])` with `VCVTNEPS2BF16` (bit-identical to the scalar rounding).
///
/// # Safety
/// The CPU supports AVX-512F and AVX512-BF16; `dst` is at least as long as `src`... or shorter:
/// `min(src.len(), dst.len())` values are converted.
#[target_feature(enable = "avx512f,avx512bf16")]
pub(super) unsafe fn convert_row(src: &[f32], dst: &mut [u16]) {
    let len = src.len().min(dst.len());
    let full = len - len % 16;
    let mut i = 0;
    while i < full {
        let h: __m256bh = _mm512_cvtneps_pbh(_mm512_loadu_ps(src.as_ptr().add(i)));
        _mm256_storeu_si256(
            dst.as_mut_ptr().add(i) as *mut __m256i,
            core::mem::transmute::<__m256bh, __m256i>(h),
        );
        i += 16;
    }
    for j in full..len {
        dst[j] = super::f32_to_bf16(src[j]);
    }
}
