//! bf16 rounding and the packed ("VNNI tile") weight layout shared by every kernel.
//!
//! # Layout
//!
//! A weight `W` of `n` outputs × `k` inputs (`nn.Linear`'s `[out, in]`) is cut into *n-blocks* of 16
//! output columns and *k-blocks* of 32 inputs, zero padded to whole blocks. One block pair is a
//! 1 KiB *tile* of 16 rows × 32 bf16: row `r` holds, for each of the 16 columns `c`, the *pair*
//! `W[16·jb + c][32·t + 2r]`, `W[16·jb + c][32·t + 2r + 1]` (element `r·32 + 2c + h`). That is
//! the B operand of AMX's `TDPBF16PS` as it is loaded (16 rows of 64 bytes), and one 64-byte row is
//! the weight operand of AVX512-BF16's `VDPBF16PS` for 16 columns and one pair of `k`, so both
//! instruction sets read the same bytes; the widening kernels split a pair with a shift and a mask.
//!
//! Tiles are stored n-block-major: n-block `jb`'s `kb` tiles are contiguous
//! (`(jb·kb + t)·512` u16), so each output column range streams one contiguous stretch of memory
//! and a pair `p` of n-block `jb` lives at `jb·kb·512 + 32·p`.

use rayon::prelude::*;

use crate::error::{Error, Result};

/// Output columns per n-block (one AMX C tile's width, one zmm of f32).
pub const BLOCK_N: usize = 16;
/// Inputs per k-block (one AMX tile row of bf16).
pub const BLOCK_K: usize = 32;
/// u16 elements per tile.
pub(super) const TILE_ELEMS: usize = BLOCK_N * BLOCK_K;

/// f32 → bf16 bits, round to nearest even, as `VCVTNEPS2BF16` does (measured on Sapphire Rapids):
/// f32 subnormals become a signed zero, NaN stays NaN (quietened), overflow rounds to ±inf.
#[inline(always)]
pub fn f32_to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if b & 0x7f80_0000 == 0 {
        // Zero or subnormal: the hardware paths flush it, so every path does.
        return ((b >> 16) & 0x8000) as u16;
    }
    if x.is_nan() {
        return ((b >> 16) as u16) | 0x0040;
    }
    // Adding 0x7fff plus the lowest kept bit carries into the kept half exactly when the dropped
    // half is above one half, or equal to it with an odd kept half: round to nearest even.
    (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// bf16 bits → f32 (exact).
#[inline(always)]
pub fn bf16_to_f32(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// `x` rounded to the nearest bf16 (ties to even), as an f32: what every kernel multiplies.
#[inline(always)]
pub fn round_bf16(x: f32) -> f32 {
    bf16_to_f32(f32_to_bf16(x))
}

/// bf16 subnormals (exponent bits zero, nonzero mantissa) become a signed zero: `TDPBF16PS` and
/// `VDPBF16PS` treat them so, and flushing at pack time gives the widening kernels the same operands.
#[inline(always)]
fn flush_bf16(h: u16) -> u16 {
    if h & 0x7f80 == 0 {
        h & 0x8000
    } else {
        h
    }
}

/// A weight matrix packed once (at load) into the tile layout of the module documentation.
///
/// Holds `16·⌈n/16⌉ × 32·⌈k/32⌉` bf16, i.e. `2·n·k` bytes plus padding, 64-byte aligned
/// (optionally on huge pages, see `TileBuf`).
pub struct PackedBf16 {
    n: usize,
    k: usize,
    /// k-blocks per n-block: ⌈k/32⌉.
    kb: usize,
    buf: TileBuf,
}

impl std::fmt::Debug for PackedBf16 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "PackedBf16 {{ n: {}, k: {} }}", self.n, self.k)
    }
}

impl PackedBf16 {
    /// Packs `w`, `[n, k]` row-major f32 (`nn.Linear`'s `[out, in]`), rounding to nearest even.
    pub fn from_f32(w: &[f32], n: usize, k: usize) -> Result<Self> {
        check_len("f32", w.len(), n, k)?;
        Ok(Self::build(n, k, |j, p| f32_to_bf16(w[j * k + p])))
    }

    /// Packs `w`, `[n, k]` row-major bf16 bit patterns (as stored in a safetensors file), unchanged
    /// except that subnormals become signed zeros (see [`PackedBf16`]'s kernels).
    pub fn from_bf16_bits(w: &[u16], n: usize, k: usize) -> Result<Self> {
        check_len("bf16", w.len(), n, k)?;
        Ok(Self::build(n, k, |j, p| flush_bf16(w[j * k + p])))
    }

    /// Packs the transpose of `w`, `[k, n]` row-major f32 (GR00T's category-specific `[in, out]`
    /// weights, y = x·W): output column `j` reads `w[p·n + j]`.
    pub fn from_f32_kn(w: &[f32], k: usize, n: usize) -> Result<Self> {
        check_len("f32", w.len(), n, k)?;
        Ok(Self::build(n, k, |j, p| f32_to_bf16(w[p * n + j])))
    }

    /// [`from_f32_kn`](Self::from_f32_kn) for bf16 bit patterns.
    pub fn from_bf16_bits_kn(w: &[u16], k: usize, n: usize) -> Result<Self> {
        check_len("bf16", w.len(), n, k)?;
        Ok(Self::build(n, k, |j, p| flush_bf16(w[p * n + j])))
    }

    /// Output columns.
    pub fn n(&self) -> usize {
        self.n
    }
    /// Inputs (the length of an `x` row).
    pub fn k(&self) -> usize {
        self.k
    }
    /// Bytes of weights a product streams: `2·n·k` (padding excluded).
    pub fn weight_bytes(&self) -> usize {
        2 * self.n * self.k
    }
    /// Bytes held, padding included.
    pub fn packed_bytes(&self) -> usize {
        2 * self.buf.len
    }

    /// The bf16 bits of `W[j][p]` (`j < n`, `p < k`).
    pub fn get(&self, j: usize, p: usize) -> u16 {
        assert!(j < self.n && p < self.k, "PackedBf16::get({j}, {p}) outside {}×{}", self.n, self.k);
        self.tiles()[offset(self.kb, j, p)]
    }

    /// The packed weights as f32, `[n, k]` row-major (what the kernels multiply).
    pub fn to_f32(&self) -> Vec<f32> {
        let t = self.tiles();
        (0..self.n * self.k).map(|i| bf16_to_f32(t[offset(self.kb, i / self.k, i % self.k)])).collect()
    }

    /// k-blocks per n-block.
    pub(super) fn kb(&self) -> usize {
        self.kb
    }
    /// n-blocks.
    pub(super) fn nblocks(&self) -> usize {
        self.n.div_ceil(BLOCK_N)
    }
    /// The tiles, n-block-major.
    pub(super) fn tiles(&self) -> &[u16] {
        // SAFETY: `buf` owns `len` initialised (zeroed, then packed) u16 for its whole life.
        unsafe { core::slice::from_raw_parts(self.buf.ptr, self.buf.len) }
    }

    fn build(n: usize, k: usize, get: impl Fn(usize, usize) -> u16 + Sync) -> Self {
        let kb = k.div_ceil(BLOCK_K);
        let nblocks = n.div_ceil(BLOCK_N);
        let mut buf = TileBuf::zeroed(nblocks * kb * TILE_ELEMS);
        let per_block = kb * TILE_ELEMS;
        if per_block > 0 {
            // SAFETY: `buf` owns `len` zeroed u16 and nothing else refers to them yet.
            let data = unsafe { core::slice::from_raw_parts_mut(buf.ptr, buf.len) };
            // One n-block per task: ≥ 1 KiB of output each, and its 16 source rows are read
            // sequentially (row-major) or in 16-wide strips (transposed).
            data.par_chunks_mut(per_block).enumerate().for_each(|(jb, blk)| {
                for c in 0..BLOCK_N.min(n - jb * BLOCK_N) {
                    let j = jb * BLOCK_N + c;
                    for p in 0..k {
                        blk[(p / BLOCK_K) * TILE_ELEMS + (p % BLOCK_K / 2) * 32 + 2 * c + (p & 1)] =
                            get(j, p);
                    }
                }
            });
        }
        buf.advise_done();
        PackedBf16 { n, k, kb, buf }
    }
}

/// Index of `W[j][p]` in the tiles.
#[inline(always)]
fn offset(kb: usize, j: usize, p: usize) -> usize {
    let (jb, c) = (j / BLOCK_N, j % BLOCK_N);
    (jb * kb + p / BLOCK_K) * TILE_ELEMS + (p % BLOCK_K / 2) * 32 + 2 * c + (p & 1)
}

fn check_len(what: &str, len: usize, n: usize, k: usize) -> Result<()> {
    match n.checked_mul(k) {
        Some(nk) if nk == len => Ok(()),
        _ => Err(Error::Internal(format!(
            "packing a {n}×{k} bf16 weight from {len} {what} values (want {})",
            n.saturating_mul(k)
        ))),
    }
}

/// Zeroed, 64-byte-aligned u16 storage. With `ACG_BF16_HUGEPAGES=1` (Linux, buffers ≥ 4 MiB) it
/// is instead an anonymous mapping trimmed to 2 MiB alignment with `MADV_HUGEPAGE` set before
/// the first write, so that transparent huge pages back it even in THP's `madvise` mode. Off by
/// default: measured on the 2-core VM (THP `defrag = madvise`, so the first touch compacts memory
/// synchronously), huge pages made loading the N1-2B head ~30 s slower and gave no chunk-time
/// difference distinguishable from the machine's noise (one isolated kernel: ~15 % faster).
struct TileBuf {
    ptr: *mut u16,
    len: usize,
    kind: BufKind,
}

enum BufKind {
    Empty,
    Heap(std::alloc::Layout),
    #[cfg(target_os = "linux")]
    Mapped {
        base: *mut libc::c_void,
        bytes: usize,
    },
}

// SAFETY: `TileBuf` uniquely owns its allocation; after `build` it is only read, so sharing
// `&TileBuf` across threads is sound, as for a `Vec<u16>`.
unsafe impl Send for TileBuf {}
unsafe impl Sync for TileBuf {}

const HUGE: usize = 2 << 20;

impl TileBuf {
    fn zeroed(len: usize) -> Self {
        let bytes = len.checked_mul(2).expect("bf16 weight size overflows usize");
        if bytes == 0 {
            return TileBuf {
                ptr: core::ptr::NonNull::<u16>::dangling().as_ptr(),
                len: 0,
                kind: BufKind::Empty,
            };
        }
        #[cfg(target_os = "linux")]
        if bytes >= 2 * HUGE && std::env::var_os("ACG_BF16_HUGEPAGES").is_some_and(|v| v == "1") {
            if let Some(b) = Self::mapped(len, bytes) {
                return b;
            }
        }
        let layout = std::alloc::Layout::from_size_align(bytes, 64).expect("bf16 weight layout");
        // SAFETY: the layout has a nonzero size.
        let ptr = unsafe { std::alloc::alloc_zeroed(layout) } as *mut u16;
        if ptr.is_null() {
            std::alloc::handle_alloc_error(layout);
        }
        TileBuf { ptr, len, kind: BufKind::Heap(layout) }
    }

    #[cfg(target_os = "linux")]
    fn mapped(len: usize, bytes: usize) -> Option<Self> {
        let map_bytes = bytes.checked_add(HUGE)?;
        // SAFETY: an anonymous private mapping of fresh, zeroed pages; no existing memory is touched.
        let base = unsafe {
            libc::mmap(
                core::ptr::null_mut(),
                map_bytes,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            )
        };
        if base == libc::MAP_FAILED {
            return None;
        }
        let aligned = (base as usize).next_multiple_of(HUGE);
        // SAFETY: `[aligned, aligned + bytes)` lies inside the mapping (it has HUGE bytes of slack).
        // madvise is advisory: a refusal (THP disabled) leaves ordinary pages, which is fine.
        unsafe { libc::madvise(aligned as *mut libc::c_void, bytes, libc::MADV_HUGEPAGE) };
        Some(TileBuf { ptr: aligned as *mut u16, len, kind: BufKind::Mapped { base, bytes: map_bytes } })
    }

    /// Called once packing is done (a hook for read-only protection or NUMA placement; nothing
    /// to do today).
    fn advise_done(&mut self) {}
}

impl Drop for TileBuf {
    fn drop(&mut self) {
        match self.kind {
            BufKind::Empty => {}
            // SAFETY: allocated by `alloc_zeroed` with this layout, freed once.
            BufKind::Heap(layout) => unsafe { std::alloc::dealloc(self.ptr as *mut u8, layout) },
            // SAFETY: the whole mapping made in `mapped`, unmapped once.
            #[cfg(target_os = "linux")]
            BufKind::Mapped { base, bytes } => unsafe {
                libc::munmap(base, bytes);
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rounding_is_nearest_even() {
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even mantissa (1.0).
        assert_eq!(f32_to_bf16(f32::from_bits(0x3f80_8000)), 0x3f80);
        // 1 + 3·2^-8 is halfway between 1 + 2^-7 (odd) and 1 + 2^-6: goes up.
        assert_eq!(f32_to_bf16(f32::from_bits(0x3f81_8000)), 0x3f82);
        // Just above / below the halfway point.
        assert_eq!(f32_to_bf16(f32::from_bits(0x3f80_8001)), 0x3f81);
        assert_eq!(f32_to_bf16(f32::from_bits(0x3f80_7fff)), 0x3f80);
        assert_eq!(f32_to_bf16(-1.0), 0xbf80);
        assert_eq!(f32_to_bf16(f32::MAX), 0x7f80, "overflow rounds to inf");
        assert_eq!(f32_to_bf16(f32::INFINITY), 0x7f80);
        assert_eq!(f32_to_bf16(f32::NEG_INFINITY), 0xff80);
        assert!(bf16_to_f32(f32_to_bf16(f32::NAN)).is_nan());
        assert!(bf16_to_f32(f32_to_bf16(f32::from_bits(0x7f80_0001))).is_nan(), "signalling NaN stays NaN");
        assert_eq!(f32_to_bf16(f32::from_bits(0x0040_0000)), 0x0000, "subnormal flushed");
        assert_eq!(f32_to_bf16(f32::from_bits(0x807f_ffff)), 0x8000, "negative subnormal → -0");
        assert_eq!(f32_to_bf16(f32::MIN_POSITIVE), 0x0080);
        assert_eq!(flush_bf16(0x0001), 0);
        assert_eq!(flush_bf16(0x8040), 0x8000);
        assert_eq!(flush_bf16(0x3f80), 0x3f80);
    }

    #[test]
    fn layout_round_trips() {
        for &(n, k) in &[(1, 1), (5, 7), (16, 32), (17, 33), (40, 100), (3, 64)] {
            let w: Vec<f32> = (0..n * k).map(|i| (i as f32) * 0.25 - 3.0).collect();
            let p = PackedBf16::from_f32(&w, n, k).unwrap();
            let back = p.to_f32();
            for (i, (&a, &b)) in w.iter().zip(&back).enumerate() {
                assert_eq!(round_bf16(a), b, "n{n} k{k} element {i}");
            }
            // The transposed constructor packs the same matrix from its [k, n] storage.
            let wt: Vec<f32> = (0..k * n).map(|i| w[(i % n) * k + i / n]).collect();
            let q = PackedBf16::from_f32_kn(&wt, k, n).unwrap();
            assert_eq!(p.tiles(), q.tiles(), "n{n} k{k}: [k, n] packing differs");
            let bits: Vec<u16> = w.iter().map(|&v| f32_to_bf16(v)).collect();
            assert_eq!(PackedBf16::from_bf16_bits(&bits, n, k).unwrap().tiles(), p.tiles());
            let bits_t: Vec<u16> = wt.iter().map(|&v| f32_to_bf16(v)).collect();
            assert_eq!(PackedBf16::from_bf16_bits_kn(&bits_t, k, n).unwrap().tiles(), p.tiles());
            // Padding is zero.
            let nonzero = p.tiles().iter().filter(|&&h| h != 0).count();
            assert!(nonzero <= n * k);
            assert_eq!(p.get(n - 1, k - 1), f32_to_bf16(w[n * k - 1]));
        }
    }

    #[test]
    fn wrong_length_is_an_error() {
        let e = PackedBf16::from_f32(&[0.0; 5], 2, 3).unwrap_err().to_string();
        assert!(e.contains("2×3") && e.contains("5"), "{e}");
        assert!(PackedBf16::from_bf16_bits(&[0; 6], 3, 3).is_err());
        assert!(PackedBf16::from_f32_kn(&[0.0; 6], usize::MAX, 2).is_err());
        let empty = PackedBf16::from_f32(&[], 0, 7).unwrap();
        assert_eq!((empty.n(), empty.k(), empty.packed_bytes()), (0, 7, 0));
    }

    #[test]
    fn large_buffers_both_paths() {
        // 4 MiB of tiles, from the heap and (Linux) from a huge-page mapping.
        let (n, k) = (1024, 2048);
        let w = vec![1.5f32; n * k];
        let p = PackedBf16::from_f32(&w, n, k).unwrap();
        assert_eq!(p.tiles().as_ptr() as usize % 64, 0);
        assert!(p.tiles().iter().all(|&h| h == 0x3fc0));
        #[cfg(target_os = "linux")]
        {
            let b = TileBuf::mapped(n * k, 2 * n * k).expect("anonymous mapping");
            assert_eq!(b.ptr as usize % HUGE, 0);
            // SAFETY: the mapping holds n·k zeroed u16.
            assert!(unsafe { core::slice::from_raw_parts(b.ptr, n * k) }.iter().all(|&h| h == 0));
        }
    }
}
