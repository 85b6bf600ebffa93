//! Elementwise, normalisation and attention kernels of the CPU backend.

use rayon::prelude::*;

use crate::backend::{Activation, AttnSpec, NormKind};

/// Below this many values, splitting work across threads costs more than it saves.
const PAR_MIN: usize = 1 << 15;

/// `[count, in, out]` → `[count, out, in]`.
pub fn transpose_each(w: &[f32], count: usize, rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0.0; w.len()];
    for c in 0..count {
        let src = &w[c * rows * cols..(c + 1) * rows * cols];
        let dst = &mut out[c * rows * cols..(c + 1) * rows * cols];
        for r in 0..rows {
            for k in 0..cols {
                dst[k * rows + r] = src[r * cols + k];
            }
        }
    }
    out
}

/// tanh as a branch-free rational function (Eigen's `ptanh_float` coefficients), within a few ulp of
/// libm's tanhf but vectorisable (plain `*`/`+`: `mul_add` is a libm call without the FMA target feature): GELU-tanh over the feed-forward width is the CPU path's largest
/// elementwise cost, and libm's scalar tanhf alone took a third of a small model's instructions.
#[inline(always)]
pub fn fast_tanh(x: f32) -> f32 {
    // Beyond this the rational form is saturated: tanh rounds to ±1 in f32.
    const CLAMP: f32 = 7.905_311;
    let x = x.clamp(-CLAMP, CLAMP);
    let x2 = x * x;
    let p = x2 * -2.760_768_5e-16 + 2.000_188e-13;
    let p = x2 * p + -8.604_672e-11;
    let p = x2 * p + 5.122_297e-8;
    let p = x2 * p + 1.485_722_4e-5;
    let p = x2 * p + 6.372_619_3e-4;
    let p = x2 * p + 4.893_524_6e-3;
    let q = x2 * 1.198_258_4e-6 + 1.185_347e-4;
    let q = x2 * q + 2.268_434_6e-3;
    let q = x2 * q + 4.893_525e-3;
    x * p / q
}

#[inline(always)]
pub fn activate(x: f32, act: Activation) -> f32 {
    match act {
        Activation::None => x,
        Activation::Relu => x.max(0.0),
        Activation::Silu => x / (1.0 + (-x).exp()),
        Activation::GeluTanh => {
            const SQRT_2_OVER_PI: f32 = 0.797_884_6;
            0.5 * x * (1.0 + fast_tanh(SQRT_2_OVER_PI * (x + 0.044715 * x * x * x)))
        }
    }
}

/// `y[r] = act(y[r] + bias)` for every row of width `bias.len()`.
pub fn bias_act(y: &mut [f32], bias: &[f32], act: Activation) {
    let n = bias.len();
    // One loop per activation so that each one vectorises.
    fn rows(y: &mut [f32], bias: &[f32], f: impl Fn(f32) -> f32 + Sync) {
        let row = |r: &mut [f32]| r.iter_mut().zip(bias).for_each(|(v, b)| *v = f(*v + b));
        if y.len() >= PAR_MIN {
            y.par_chunks_mut(bias.len()).for_each(row);
        } else {
            y.chunks_mut(bias.len()).for_each(row);
        }
    }
    debug_assert!(n > 0 && y.len().is_multiple_of(n));
    match act {
        Activation::None => rows(y, bias, |v| v),
        Activation::Relu => rows(y, bias, |v| v.max(0.0)),
        Activation::Silu => rows(y, bias, |v| activate(v, Activation::Silu)),
        Activation::GeluTanh => rows(y, bias, |v| activate(v, Activation::GeluTanh)),
    }
}

/// The vectors a [`crate::backend::Norm`] reads, resolved to slices of the row's width.
pub struct NormArgs<'a> {
    pub kind: NormKind,
    pub eps: f32,
    /// The weight, and whether it is applied as `1 + w`.
    pub scale: Option<(&'a [f32], bool)>,
    pub bias: Option<&'a [f32]>,
    /// (scale, shift) of the modulation.
    pub modulation: Option<(&'a [f32], &'a [f32])>,
}

/// LayerNorm (two-pass mean/variance, biased variance as torch) or RMSNorm of rows of `cols`, the
/// statistics in f64, then the weight, the bias and the modulation `y·(1 + scale) + shift`, each
/// in its own pass so that every loop vectorises.
pub fn norm(x: &[f32], cols: usize, a: &NormArgs, y: &mut [f32]) {
    let row = |(xr, yr): (&[f32], &mut [f32])| {
        match a.kind {
            NormKind::Layer => {
                let mean = xr.iter().map(|&v| v as f64).sum::<f64>() / cols as f64;
                let var = xr.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / cols as f64;
                let inv = 1.0 / (var + a.eps as f64).sqrt();
                let (mean, inv) = (mean as f32, inv as f32);
                yr.iter_mut().zip(xr).for_each(|(y, &x)| *y = (x - mean) * inv);
            }
            NormKind::Rms => {
                let ms = xr.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / cols as f64;
                let inv = (1.0 / (ms + a.eps as f64).sqrt()) as f32;
                yr.iter_mut().zip(xr).for_each(|(y, &x)| *y = x * inv);
            }
        }
        match a.scale {
            Some((w, false)) => yr.iter_mut().zip(w).for_each(|(y, w)| *y *= w),
            Some((w, true)) => yr.iter_mut().zip(w).for_each(|(y, w)| *y *= 1.0 + w),
            None => {}
        }
        if let Some(b) = a.bias {
            yr.iter_mut().zip(b).for_each(|(y, b)| *y += b);
        }
        if let Some((scale, shift)) = a.modulation {
            yr.iter_mut().zip(scale).zip(shift).for_each(|((y, s), t)| *y = *y * (1.0 + s) + t);
        }
    };
    if x.len() >= PAR_MIN {
        x.par_chunks(cols).zip(y.par_chunks_mut(cols)).for_each(row);
    } else {
        x.chunks(cols).zip(y.chunks_mut(cols)).for_each(row);
    }
}

/// A dot product in 8 independent lanes, so that it vectorises (a single running sum is a chain
/// the compiler may not reorder).
#[inline(always)]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0f32; 8];
    let (ac, bc) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ac.remainder().iter().zip(bc.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in ac.zip(bc) {
        for l in 0..8 {
            acc[l] += x[l] * y[l];
        }
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

/// A tensor's values and row stride (its `cols`).
pub type Strided<'a> = (&'a [f32], usize);

/// The buffers an attention reads.
pub struct AttnArgs<'a> {
    pub q: Strided<'a>,
    pub k: Strided<'a>,
    pub v: Strided<'a>,
    pub key_mask: Option<&'a [f32]>,
    /// Own K, own V, own mask.
    pub own: Option<(Strided<'a>, Strided<'a>, Option<&'a [f32]>)>,
}

/// Attention as described by [`AttnSpec`] into `out` (row stride `os`).
///
/// A task is a block of rows of one sequence; it walks the K/V heads in its outer loop, so one
/// head's K and V rows stay in cache across the block's rows and the group's query heads (each K
/// and V row is read once per row for the whole group under MQA/GQA). Sequences, and blocks of a
/// sequence when there are fewer sequences than threads, run in parallel when the work is large.
pub fn attention(a: &AttnArgs, out: &mut [f32], os: usize, s: &AttnSpec) {
    let n_keys = s.kv_len + if a.own.is_some() { s.q_len } else { 0 };
    // Per (sequence, K/V head): the group's query rows × the keys × head_dim multiply-adds, twice.
    if s.q_len * s.group() * n_keys * s.head_dim >= BLOCKED_ATTN_MIN {
        return attention_blocked(a, out, os, s);
    }
    let (hd, g, q_len, kv_len) = (s.head_dim, s.group(), s.q_len, s.kv_len);
    let scale = 1.0 / (hd as f32).sqrt();
    let n_keys = kv_len + if a.own.is_some() { q_len } else { 0 };
    let rows = s.n_seq * q_len;
    if rows == 0 || hd == 0 {
        return;
    }
    let work = rows * s.heads * n_keys.max(1) * hd;
    let par = work >= PAR_MIN * 8;
    let blocks = if par { rayon::current_num_threads().div_ceil(s.n_seq).clamp(1, q_len) } else { 1 };
    let block = q_len.div_ceil(blocks);
    // Rows i0.. of sequence j; `out` holds exactly those rows.
    let task = |j: usize, i0: usize, out: &mut [f32]| {
        let kv0 = (j % s.n_kv_seq.max(1)) * kv_len;
        let seq0 = s.q_row0 + j * q_len;
        let mut scores = vec![0f32; g * n_keys];
        let mut live = vec![false; n_keys];
        for kv in 0..s.kv_heads {
            let (c0, c1) = (kv * g * hd, (kv + 1) * g * hd);
            for (ii, o) in out.chunks_mut(os).enumerate() {
                let (i, row) = (i0 + ii, seq0 + i0 + ii);
                let o = &mut o[c0..c1];
                if s.is_identity(j, i) {
                    let (v, vs) = a.own.map_or(a.v, |(_, ov, _)| ov);
                    let src = &v[row * vs + kv * hd..][..hd];
                    o.chunks_mut(hd).for_each(|oh| oh.copy_from_slice(src));
                    continue;
                }
                let q = &a.q.0[row * a.q.1 + c0..][..g * hd];
                let mut any = false;
                for t in 0..kv_len {
                    live[t] = a.key_mask.is_none_or(|m| m[kv0 + t] != 0.0);
                    if live[t] {
                        any = true;
                        let kr = &a.k.0[(kv0 + t) * a.k.1 + kv * hd..][..hd];
                        for (u, qh) in q.chunks(hd).enumerate() {
                            scores[u * n_keys + t] = dot(qh, kr) * scale;
                        }
                    }
                }
                if let Some((ok, _, mask)) = a.own {
                    for t in 0..q_len {
                        let on = mask.is_none_or(|m| m[i * q_len + t] != 0.0);
                        live[kv_len + t] = on;
                        if on {
                            any = true;
                            let kr = &ok.0[(seq0 + t) * ok.1 + kv * hd..][..hd];
                            for (u, qh) in q.chunks(hd).enumerate() {
                                scores[u * n_keys + kv_len + t] = dot(qh, kr) * scale;
                            }
                        }
                    }
                }
                o.fill(0.0);
                if !any {
                    // No unmasked key: zeros, not a 0/0.
                    continue;
                }
                for sc in scores.chunks_mut(n_keys) {
                    let max =
                        sc.iter().zip(&live).filter(|p| *p.1).fold(f32::NEG_INFINITY, |m, p| m.max(*p.0));
                    let mut denom = 0f32;
                    for (v, &on) in sc.iter_mut().zip(&live) {
                        *v = if on { fast_exp(*v - max) } else { 0.0 };
                        denom += *v;
                    }
                    let inv = 1.0 / denom;
                    sc.iter_mut().for_each(|v| *v *= inv);
                }
                for t in (0..n_keys).filter(|&t| live[t]) {
                    let vr = match a.own {
                        Some((_, ov, _)) if t >= kv_len => {
                            &ov.0[(seq0 + t - kv_len) * ov.1 + kv * hd..][..hd]
                        }
                        _ => &a.v.0[(kv0 + t) * a.v.1 + kv * hd..][..hd],
                    };
                    for (u, oh) in o.chunks_mut(hd).enumerate() {
                        let w = scores[u * n_keys + t];
                        oh.iter_mut().zip(vr).for_each(|(o, v)| *o += w * v);
                    }
                }
            }
        }
    };
    let per_seq = |(j, so): (usize, &mut [f32])| {
        if blocks > 1 {
            so.par_chunks_mut(block * os).enumerate().for_each(|(b, o)| task(j, b * block, o));
        } else {
            task(j, 0, so);
        }
    };
    let out = &mut out[s.q_row0 * os..(s.q_row0 + rows) * os];
    if par {
        out.par_chunks_mut(q_len * os).enumerate().for_each(per_seq);
    } else {
        out.chunks_mut(q_len * os).enumerate().for_each(per_seq);
    }
}

/// From this many multiply-adds per (sequence, K/V head) on, [`attention`] runs as two matrix
/// products per head through the skinny GEMM kernels (scores = Q·Kᵀ, out = P·V) instead of one dot
/// product per (row, key). The VLA experts' attention (50 action rows × up to 8 query heads per
/// K/V head over ~300–1000 keys of 64–256 dims) is then as fast per multiply-add as their linear
/// layers. GR00T-N1's (17 rows, 32 heads of 48, over 100 VL tokens or the 17 own tokens: 82 K and
/// 14 K per head) went there too when `ACG_PROFILE=1` showed the direct loop at 1.0–1.5 ms per
/// cross-attention call, 7–13 % of an N1-2B chunk (≈ 5 GMAC/s); the direct loop is left for the
/// smallest heads, where one task per sequence beats the per-head tasks' fork and join.
const BLOCKED_ATTN_MIN: usize = 1 << 13;

/// [`attention`] as matrix products: per sequence, the cached keys the key mask admits and the own
/// keys of every K/V head are gathered into contiguous `K [n, hd]` and `V [n, hd]` (once per
/// call, shared by all of the head's query rows); then tasks of (K/V head, block of query rows) run
/// in parallel, each on one core: the block's query heads (the normal rows; identity rows copy
/// their V) into `Q [m, hd]`, `S = Q·Kᵀ·scale`, the own mask and a row-wise softmax over the
/// admitted keys ([`softmax_rows`]), `O = P·V`. Masked cached keys are never read; masked own keys
/// get weight 0.
///
/// Why tasks of heads × row blocks rather than one sequence per task with parallel products:
/// measured with `ACG_PROFILE=1` on SmolVLA (50 rows, 15 query / 5 K/V heads of 64, 241–291 keys;
/// one sequence in a vanilla chunk), that schedule kept the two cores 62 % busy and spent most of
/// its 2.3–2.7 ms per call outside the products, in the single-threaded softmax (libm `expf`).
pub(crate) fn attention_blocked(a: &AttnArgs, out: &mut [f32], os: usize, s: &AttnSpec) {
    use super::gemm::{matmul_xw_serial, matmul_xwt_serial};
    let (hd, g, q_len, kv_len) = (s.head_dim, s.group(), s.q_len, s.kv_len);
    let scale = 1.0 / (hd as f32).sqrt();
    let own_len = if a.own.is_some() { q_len } else { 0 };
    let rows = s.n_seq * q_len;
    let out = &mut out[s.q_row0 * os..(s.q_row0 + rows) * os];
    let own_mask = a.own.and_then(|(_, _, mask)| mask);
    let threads = rayon::current_num_threads().max(1);
    for (j, so) in out.chunks_mut(q_len * os).enumerate() {
        let kv0 = (j % s.n_kv_seq.max(1)) * kv_len;
        let seq0 = s.q_row0 + j * q_len;
        // Identity rows: their own V (of each K/V head) for every query head of the group.
        for i in (0..q_len).filter(|&i| s.is_identity(j, i)) {
            let (v, vs) = a.own.map_or(a.v, |(_, ov, _)| ov);
            for kvh in 0..s.kv_heads {
                let src = &v[(seq0 + i) * vs + kvh * hd..][..hd];
                for u in 0..g {
                    so[i * os + (kvh * g + u) * hd..][..hd].copy_from_slice(src);
                }
            }
        }
        let live: Vec<usize> =
            (0..kv_len).filter(|&t| a.key_mask.is_none_or(|m| m[kv0 + t] != 0.0)).collect();
        let normal: Vec<usize> = (0..q_len).filter(|&i| !s.is_identity(j, i)).collect();
        let nk = live.len() + own_len;
        if normal.is_empty() {
            continue;
        }
        if nk == 0 {
            // No key at all: zeros, as for rows whose keys are all masked.
            for &i in &normal {
                so[i * os..][..s.kv_heads * g * hd].fill(0.0);
            }
            continue;
        }
        with_scratch(2 * s.kv_heads * nk * hd, |kv| {
            let (k_all, v_all) = kv.split_at_mut(s.kv_heads * nk * hd);
            let gather = |(kvh, (kb, vb)): (usize, (&mut [f32], &mut [f32]))| {
                let c0 = kvh * hd;
                for (r, &t) in live.iter().enumerate() {
                    kb[r * hd..][..hd].copy_from_slice(&a.k.0[(kv0 + t) * a.k.1 + c0..][..hd]);
                    vb[r * hd..][..hd].copy_from_slice(&a.v.0[(kv0 + t) * a.v.1 + c0..][..hd]);
                }
                if let Some((ok, ov, _)) = a.own {
                    for t in 0..q_len {
                        let r = live.len() + t;
                        kb[r * hd..][..hd].copy_from_slice(&ok.0[(seq0 + t) * ok.1 + c0..][..hd]);
                        vb[r * hd..][..hd].copy_from_slice(&ov.0[(seq0 + t) * ov.1 + c0..][..hd]);
                    }
                }
            };
            k_all.par_chunks_mut(nk * hd).zip(v_all.par_chunks_mut(nk * hd)).enumerate().for_each(gather);
            let (k_all, v_all) = (&*k_all, &*v_all);
            // Row blocks: about 4 tasks per thread in all, at least 4 rows (× g query heads) each.
            let parts = (4 * threads).div_ceil(s.kv_heads).clamp(1, normal.len().div_ceil(4));
            let per = normal.len().div_ceil(parts);
            let parts = normal.len().div_ceil(per);
            let dst = SyncPtr(so.as_mut_ptr());
            (0..s.kv_heads * parts).into_par_iter().with_max_len(1).for_each(|task| {
                let (kvh, part) = (task / parts, task % parts);
                let rows_here = &normal[part * per..((part + 1) * per).min(normal.len())];
                let m = rows_here.len() * g;
                let kb = &k_all[kvh * nk * hd..][..nk * hd];
                let vb = &v_all[kvh * nk * hd..][..nk * hd];
                with_task_scratch(2 * m * hd + m * nk, |buf| {
                    let (qb, rest) = buf.split_at_mut(m * hd);
                    let (sc, ob) = rest.split_at_mut(m * nk);
                    for (ii, &i) in rows_here.iter().enumerate() {
                        let src = &a.q.0[(seq0 + i) * a.q.1 + kvh * g * hd..][..g * hd];
                        qb[ii * g * hd..][..g * hd].copy_from_slice(src);
                    }
                    matmul_xwt_serial(qb, m, hd, kb, nk, sc, nk, false);
                    for (r, row) in sc.chunks_mut(nk).enumerate() {
                        let i = rows_here[r / g];
                        let own = own_mask.map(|mk| &mk[i * q_len..][..own_len]);
                        softmax_row(row, scale, live.len(), own);
                    }
                    matmul_xw_serial(sc, m, nk, nk, vb, hd, hd, ob, hd);
                    for (ii, &i) in rows_here.iter().enumerate() {
                        // SAFETY: `dst` is `so`, which outlives the tasks; this task writes row i's
                        // columns of K/V head kvh, which no other task writes (tasks are disjoint in
                        // (kvh, row)), and nothing reads `so` until the tasks have joined.
                        let o = unsafe {
                            core::slice::from_raw_parts_mut(dst.get().add(i * os + kvh * g * hd), g * hd)
                        };
                        o.copy_from_slice(&ob[ii * g * hd..][..g * hd]);
                    }
                });
            });
        });
    }
}

/// `*mut f32` shared by tasks that write disjoint parts of one buffer.
#[derive(Clone, Copy)]
struct SyncPtr(*mut f32);
// SAFETY: only used for disjoint writes, joined before the buffer is read (see the users).
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}
impl SyncPtr {
    /// A method so that closures capture the whole `Sync` wrapper, not the raw field.
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// One row of scores `row` (the first `n_cached` are admitted cached keys, the rest own keys,
/// admitted where `own_mask` is nonzero or absent) into softmax weights: `v·scale`, minus the
/// admitted maximum, [`fast_exp`], normalised; keys not admitted get exactly 0, and a row without
/// any admitted key becomes zeros (not 0/0). The cached part (most of the keys) runs in
/// branch-free 8-lane loops that vectorise; only the own part looks at the mask.
#[inline]
fn softmax_row(row: &mut [f32], scale: f32, n_cached: usize, own_mask: Option<&[f32]>) {
    let (cached, own) = row.split_at_mut(n_cached.min(row.len()));
    let admitted = |t: usize| own_mask.is_none_or(|mk| mk[t] != 0.0);
    let mut mx = [f32::NEG_INFINITY; 8];
    let mut chunks = cached.chunks_exact_mut(8);
    for c in &mut chunks {
        for (m, v) in mx.iter_mut().zip(c.iter_mut()) {
            *v *= scale;
            *m = m.max(*v);
        }
    }
    let mut max = mx.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    for v in chunks.into_remainder() {
        *v *= scale;
        max = max.max(*v);
    }
    for (t, v) in own.iter_mut().enumerate() {
        *v *= scale;
        if admitted(t) {
            max = max.max(*v);
        }
    }
    if max == f32::NEG_INFINITY {
        // No admitted key: zeros, not a 0/0.
        row.fill(0.0);
        return;
    }
    let mut sum = [0f32; 8];
    let mut chunks = cached.chunks_exact_mut(8);
    for c in &mut chunks {
        for (s, v) in sum.iter_mut().zip(c.iter_mut()) {
            *v = fast_exp(*v - max);
            *s += *v;
        }
    }
    let mut denom = sum.iter().sum::<f32>();
    for v in chunks.into_remainder() {
        *v = fast_exp(*v - max);
        denom += *v;
    }
    for (t, v) in own.iter_mut().enumerate() {
        *v = if admitted(t) { fast_exp(*v - max) } else { 0.0 };
        denom += *v;
    }
    let inv = 1.0 / denom;
    row.iter_mut().for_each(|v| *v *= inv);
}

/// `e^x` for the softmax, branch-free so that it vectorises (libm's `expf` is a call per value,
/// and the experts' attention takes ~10⁵ of them per layer): `2^n · e^r` with `n = round(x·log₂e)`,
/// `r = x − n·ln 2` in two parts (Cody–Waite), `e^r` by Cephes' `expf` polynomial; within 2 ulp of
/// `exp` for `x ∈ [−87, 88]` (tested), clamped there: below, the result is ~1e-38 instead of a
/// subnormal or 0, which no softmax sum (≥ 1) can tell apart.
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // ln 2 = LN2_HI + LN2_LO, LN2_HI with few mantissa bits so that n·LN2_HI is exact.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5·2^23: adding it rounds to an integer (ties to even) in the low mantissa bits.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_2e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let er = p * (r * r) + r + 1.0;
    er * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

thread_local! {
    /// [`attention_blocked`]'s gather and score buffers, kept between calls: a per-call allocation
    /// of a few MB costs fresh zeroed pages (page faults) every layer.
    static ATTN_SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

thread_local! {
    /// The per-task buffers of [`attention_blocked`] (query block, scores, output block): a
    /// second cell, because the thread that holds [`ATTN_SCRATCH`] for the gathered K/V also runs
    /// tasks.
    static ATTN_TASK_SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// [`with_scratch`] on [`ATTN_TASK_SCRATCH`].
fn with_task_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    ATTN_TASK_SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, 0.0);
            }
            f(&mut buf[..len])
        }
        Err(_) => f(&mut vec![0f32; len]),
    })
}

/// Runs `f` on `len` scratch floats (contents unspecified: every use writes before it reads).
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    ATTN_SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, 0.0);
            }
            f(&mut buf[..len])
        }
        // Re-entered on this thread (a rayon worker running another attention task while its
        // products wait): a private buffer.
        Err(_) => f(&mut vec![0f32; len]),
    })
}

/// Rotate-half RoPE in place on rows `row0..row0 + rows` (stride `cols`) for `heads` heads of
/// `table_cols` dims, row `row0 + r` reading table row `r % table_rows` (`[cos…, sin…]`).
pub fn rope(
    x: &mut [f32],
    cols: usize,
    row0: usize,
    rows: usize,
    heads: usize,
    table: &[f32],
    table_cols: usize,
) {
    let d = table_cols;
    let half = d / 2;
    let table_rows = table.len() / d;
    let row = |(r, xr): (usize, &mut [f32])| {
        let t = &table[(r % table_rows) * d..][..d];
        let (cos, sin) = t.split_at(half);
        for h in 0..heads {
            let (x1, x2) = xr[h * d..(h + 1) * d].split_at_mut(half);
            for i in 0..half {
                let (a, b) = (x1[i], x2[i]);
                x1[i] = a * cos[i] - b * sin[i];
                x2[i] = b * cos[i] + a * sin[i];
            }
        }
    };
    let x = &mut x[row0 * cols..(row0 + rows) * cols];
    if x.len() >= PAR_MIN {
        x.par_chunks_mut(cols).enumerate().for_each(row);
    } else {
        x.chunks_mut(cols).enumerate().for_each(row);
    }
}

/// `out[r, j] = act(x[r, j]) · x[r, F + j]` for rows of `x` (2F wide) and `out` (F wide).
pub fn gated_activation(x: &[f32], out: &mut [f32], f: usize, act: Activation) {
    // One loop per activation so that each one vectorises.
    fn rows(x: &[f32], out: &mut [f32], f: usize, a: impl Fn(f32) -> f32 + Sync) {
        let row = |(xr, or): (&[f32], &mut [f32])| {
            let (gate, up) = xr.split_at(f);
            or.iter_mut().zip(gate).zip(up).for_each(|((o, &g), &u)| *o = a(g) * u);
        };
        if out.len() >= PAR_MIN {
            x.par_chunks(2 * f).zip(out.par_chunks_mut(f)).for_each(row);
        } else {
            x.chunks(2 * f).zip(out.chunks_mut(f)).for_each(row);
        }
    }
    match act {
        Activation::None => rows(x, out, f, |v| v),
        Activation::Relu => rows(x, out, f, |v| v.max(0.0)),
        Activation::Silu => rows(x, out, f, |v| activate(v, Activation::Silu)),
        Activation::GeluTanh => rows(x, out, f, |v| activate(v, Activation::GeluTanh)),
    }
}

/// `out[g+i] = Σ_j m[i, j] · x[g+j]` for each start row g (n × n mixing matrix `m`, rows of `cols`).
pub fn mix_rows(x: &[f32], m: &[f32], n: usize, cols: usize, starts: &[usize], out: &mut [f32]) {
    for &g in starts {
        for i in 0..n {
            let o = &mut out[(g + i) * cols..(g + i + 1) * cols];
            o.fill(0.0);
            for j in 0..n {
                let w = m[i * n + j];
                if w != 0.0 {
                    for (a, b) in o.iter_mut().zip(&x[(g + j) * cols..(g + j + 1) * cols]) {
                        *a += w * b;
                    }
                }
            }
        }
    }
}

/// [`crate::backend::Backend::pixel_shuffle`]: every output row is the f × f block of input tokens
/// under it, each copied whole (C contiguous values).
pub fn pixel_shuffle(x: &[f32], c: usize, images: usize, side: usize, f: usize, out: &mut [f32]) {
    let s = side / f;
    for i in 0..images {
        for (yo, xo) in (0..s).flat_map(|y| (0..s).map(move |x| (y, x))) {
            let o = &mut out[(i * s * s + yo * s + xo) * f * f * c..][..f * f * c];
            for (a, b) in (0..f).flat_map(|a| (0..f).map(move |b| (a, b))) {
                let src = (i * side * side + (yo * f + a) * side + xo * f + b) * c;
                o[(a * f + b) * c..][..c].copy_from_slice(&x[src..src + c]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{fast_exp, fast_tanh};

    #[test]
    fn fast_exp_is_exp() {
        // Relative error against f64's exp over the whole range the softmax feeds it (x ≤ 0) and
        // the positive side up to the clamp.
        let mut worst = 0f64;
        for i in -870_000..=880_000 {
            let x = i as f32 * 1e-4;
            let want = (x as f64).exp();
            let err = ((fast_exp(x) as f64 - want) / want).abs();
            worst = worst.max(err);
        }
        // 2 ulp of f32 (2 · 2^-24 relative, 1.2e-7).
        assert!(worst < 2.4e-7, "max rel error {worst:e}");
        assert_eq!(fast_exp(0.0), 1.0);
        // Far below the clamp: tiny, finite, non-negative (a softmax weight of ~0).
        for x in [-100.0f32, -1e4, f32::NEG_INFINITY] {
            let v = fast_exp(x);
            assert!((0.0..1e-37).contains(&v), "fast_exp({x}) = {v}");
        }
    }

    #[test]
    fn fast_tanh_is_tanh() {
        let mut worst = 0f64;
        for i in -200_000..=200_000 {
            let x = i as f32 * 1e-4;
            let err = (fast_tanh(x) as f64 - (x as f64).tanh()).abs();
            worst = worst.max(err);
        }
        for x in [-1e30f32, -50.0, 20.0, 1e30] {
            assert_eq!(fast_tanh(x).abs(), 1.0f32.min(fast_tanh(x).abs()));
            assert!((fast_tanh(x).abs() - 1.0).abs() < 1e-6);
        }
        // A few ulp of 1.0 (1.2e-7): the same accuracy class as libm's tanhf.
        assert!(worst < 5e-7, "max abs error {worst:e}");
        assert_eq!(fast_tanh(0.0), 0.0);
    }
}
