//! The widening kernels, for CPUs without bf16 arithmetic: each 32-bit lane of a packed pair-row
//! holds `(W[c][2p], W[c][2p+1])` as the low and high halves, so `lane << 16` is the even weight
//! as an f32 and `lane & 0xffff0000` the odd one; both are FMA'd with the broadcast f32
//! `x[r][2p]`, `x[r][2p+1]` (not rounded to bf16: see the parent module). `x` is copied as f32
//! `[m, kp]` so the broadcasts come straight from memory.

/// AVX-512F: 16 columns per vector; 5 rows × 4 n-blocks of accumulators + 8 widened weights.
#[cfg(target_arch = "x86_64")]
pub(super) mod avx512 {
    use std::arch::x86_64::*;

    use super::super::chunked::{drive, Block, ACC_LD};
    use super::super::pack::PackedBf16;
    use super::super::{epilogue_avx512, RawEpi};

    pub(in super::super) const NB: usize = 4;
    const R: usize = 5;

    /// A panel; `xp` is `x` as f32, `[m, kp]`.
    ///
    /// # Safety
    /// The CPU supports AVX-512F; otherwise as [`drive`] with 4-byte elements.
    #[allow(clippy::too_many_arguments)]
    pub(in super::super) unsafe fn panel(
        xp: *const f32,
        kp: usize,
        m: usize,
        w: &PackedBf16,
        jb0: usize,
        jb1: usize,
        y: *mut f32,
        ldy: usize,
        epi: &RawEpi,
    ) {
        drive(micro, epilogue_avx512, NB, R, 4, xp as *const u8, kp, m, w, jb0, jb1, y, ldy, epi)
    }

    /// # Safety
    /// As [`super::super::chunked::Micro`], on a CPU with AVX-512F.
    #[target_feature(enable = "avx512f")]
    unsafe fn micro(b: &Block) {
        match b.nx {
            1 => block::<1>(b),
            2 => block::<2>(b),
            3 => block::<3>(b),
            4 => block::<4>(b),
            _ => block::<5>(b),
        }
    }

    /// # Safety
    /// As [`micro`], with `b.nx == NX`.
    #[target_feature(enable = "avx512f")]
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
        let x = b.x as *const f32;
        let ldx = b.ldx / 4;
        let hi = _mm512_set1_epi32(0xffff_0000u32 as i32);
        for p in 0..b.pairs {
            let raw: [__m512i; NB] =
                core::array::from_fn(|c| _mm512_loadu_si512(wp[c].add(p * 32) as *const _));
            let even: [__m512; NB] =
                core::array::from_fn(|c| _mm512_castsi512_ps(_mm512_slli_epi32::<16>(raw[c])));
            let odd: [__m512; NB] =
                core::array::from_fn(|c| _mm512_castsi512_ps(_mm512_and_si512(raw[c], hi)));
            for (r, a) in acc.iter_mut().enumerate() {
                let xe = _mm512_set1_ps(*x.add(r * ldx + 2 * p));
                let xo = _mm512_set1_ps(*x.add(r * ldx + 2 * p + 1));
                for c in 0..NB {
                    a[c] = _mm512_fmadd_ps(xo, odd[c], _mm512_fmadd_ps(xe, even[c], a[c]));
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            for (c, v) in a.iter().enumerate() {
                _mm512_storeu_ps(b.acc.add(r * ACC_LD + c * 16), *v);
            }
        }
    }
}

/// AVX2 + FMA: one n-block as two 8-column halves; 4 rows × 2 halves of accumulators + 4 widened
/// weights (13 of the 16 ymm registers).
#[cfg(target_arch = "x86_64")]
pub(super) mod avx2 {
    use std::arch::x86_64::*;

    use super::super::chunked::{drive, Block, ACC_LD};
    use super::super::pack::PackedBf16;
    use super::super::{epilogue_avx2, RawEpi};

    pub(in super::super) const NB: usize = 1;
    const R: usize = 4;

    /// A panel; `xp` is `x` as f32, `[m, kp]`.
    ///
    /// # Safety
    /// The CPU supports AVX2 and FMA; otherwise as [`drive`] with 4-byte elements.
    #[allow(clippy::too_many_arguments)]
    pub(in super::super) unsafe fn panel(
        xp: *const f32,
        kp: usize,
        m: usize,
        w: &PackedBf16,
        jb0: usize,
        jb1: usize,
        y: *mut f32,
        ldy: usize,
        epi: &RawEpi,
    ) {
        drive(micro, epilogue_avx2, NB, R, 4, xp as *const u8, kp, m, w, jb0, jb1, y, ldy, epi)
    }

    /// # Safety
    /// As [`super::super::chunked::Micro`], on a CPU with AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn micro(b: &Block) {
        match b.nx {
            1 => block::<1>(b),
            2 => block::<2>(b),
            3 => block::<3>(b),
            _ => block::<4>(b),
        }
    }

    /// # Safety
    /// As [`micro`], with `b.nx == NX`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn block<const NX: usize>(b: &Block) {
        let mut acc = [[_mm256_setzero_ps(); 2]; NX];
        if !b.first {
            for (r, a) in acc.iter_mut().enumerate() {
                for (h, v) in a.iter_mut().enumerate() {
                    *v = _mm256_loadu_ps(b.acc.add(r * ACC_LD + h * 8));
                }
            }
        }
        let x = b.x as *const f32;
        let ldx = b.ldx / 4;
        let hi = _mm256_set1_epi32(0xffff_0000u32 as i32);
        for p in 0..b.pairs {
            let raw: [__m256i; 2] =
                core::array::from_fn(|h| _mm256_loadu_si256(b.w.add(p * 32 + h * 16) as *const _));
            let even: [__m256; 2] =
                core::array::from_fn(|h| _mm256_castsi256_ps(_mm256_slli_epi32::<16>(raw[h])));
            let odd: [__m256; 2] =
                core::array::from_fn(|h| _mm256_castsi256_ps(_mm256_and_si256(raw[h], hi)));
            for (r, a) in acc.iter_mut().enumerate() {
                let xe = _mm256_set1_ps(*x.add(r * ldx + 2 * p));
                let xo = _mm256_set1_ps(*x.add(r * ldx + 2 * p + 1));
                for h in 0..2 {
                    a[h] = _mm256_fmadd_ps(xo, odd[h], _mm256_fmadd_ps(xe, even[h], a[h]));
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            for (h, v) in a.iter().enumerate() {
                _mm256_storeu_ps(b.acc.add(r * ACC_LD + h * 8), *v);
            }
        }
    }
}

/// Plain Rust, any CPU: one n-block × 4 rows of 16-wide f32 arrays, left to the autovectoriser.
pub(super) mod portable {
    use super::super::chunked::{drive, Block, ACC_LD};
    use super::super::pack::{bf16_to_f32, PackedBf16, BLOCK_N};
    use super::super::{epilogue_portable, RawEpi};

    pub(in super::super) const NB: usize = 1;
    const R: usize = 4;

    /// A panel; `xp` is `x` as f32, `[m, kp]`.
    ///
    /// # Safety
    /// As [`drive`] with 4-byte elements.
    #[allow(clippy::too_many_arguments)]
    pub(in super::super) unsafe fn panel(
        xp: *const f32,
        kp: usize,
        m: usize,
        w: &PackedBf16,
        jb0: usize,
        jb1: usize,
        y: *mut f32,
        ldy: usize,
        epi: &RawEpi,
    ) {
        drive(micro, epilogue_portable, NB, R, 4, xp as *const u8, kp, m, w, jb0, jb1, y, ldy, epi)
    }

    /// # Safety
    /// As [`super::super::chunked::Micro`].
    unsafe fn micro(b: &Block) {
        match b.nx {
            1 => block::<1>(b),
            2 => block::<2>(b),
            3 => block::<3>(b),
            _ => block::<4>(b),
        }
    }

    /// # Safety
    /// As [`micro`], with `b.nx == NX`.
    #[inline]
    unsafe fn block<const NX: usize>(b: &Block) {
        let mut acc = [[0f32; BLOCK_N]; NX];
        if !b.first {
            for (r, a) in acc.iter_mut().enumerate() {
                a.copy_from_slice(core::slice::from_raw_parts(b.acc.add(r * ACC_LD), BLOCK_N));
            }
        }
        let x = b.x as *const f32;
        let ldx = b.ldx / 4;
        let w = core::slice::from_raw_parts(b.w, b.pairs * 32);
        for (p, pair_row) in w.chunks_exact(32).enumerate() {
            let even: [f32; BLOCK_N] = core::array::from_fn(|c| bf16_to_f32(pair_row[2 * c]));
            let odd: [f32; BLOCK_N] = core::array::from_fn(|c| bf16_to_f32(pair_row[2 * c + 1]));
            for (r, a) in acc.iter_mut().enumerate() {
                let (xe, xo) = (*x.add(r * ldx + 2 * p), *x.add(r * ldx + 2 * p + 1));
                for c in 0..BLOCK_N {
                    a[c] = a[c] + xe * even[c] + xo * odd[c];
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            core::slice::from_raw_parts_mut(b.acc.add(r * ACC_LD), BLOCK_N).copy_from_slice(a);
        }
    }
}
