//! The CPU backend's newer ops against straightforward scalar references in f64, written from the
//! upstream formulas (LeRobot's `apply_rope` and `eager_attention_forward`, transformers' Llama
//! and Gemma RMSNorm, openpi's adaRMS and gated residual), through the `Backend` trait.

use super::CpuBackend;
use crate::backend::{
    Activation, AttnSpec, Backend, Modulation, Norm, NormKind, NormScale, OwnKv, TableRow, Tensor,
};

/// Deterministic values in [-1, 1).
fn vals(seed: u64, n: usize) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 23) as f32) - 1.0
        })
        .collect()
}

fn filled(be: &mut CpuBackend, rows: usize, cols: usize, seed: u64) -> (Tensor, Vec<f32>) {
    let t = be.tensor(rows, cols).unwrap();
    let v = vals(seed, rows * cols);
    be.write(t, &v).unwrap();
    (t, v)
}

fn upload(be: &mut CpuBackend, rows: usize, cols: usize, data: &[f32]) -> Tensor {
    let t = be.tensor(rows, cols).unwrap();
    be.write(t, data).unwrap();
    t
}

fn assert_close(got: &[f32], want: &[f64], tol: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!(g.is_finite(), "{what}[{i}] = {g}");
        assert!((g as f64 - w).abs() <= tol * (1.0 + w.abs()), "{what}[{i}]: {g} vs {w}");
    }
}

/// Attention inputs of one test case, all host-side.
struct Case {
    spec: AttnSpec,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    own: Option<(Vec<f32>, Vec<f32>)>,
    key_mask: Option<Vec<f32>>,
    own_mask: Option<Vec<f32>>,
    /// Row strides of q/out, k/v, own k/v (wider than the heads use).
    qc: usize,
    kc: usize,
    oc: usize,
    /// What `out` holds before the call (rows outside the query sequences must survive).
    out0: Vec<f32>,
}

/// The attention, written the way the upstream code computes it: keys of the cached part then the
/// own part concatenated, K/V heads expanded to the query heads (repeat_interleave order), masked
/// scores left out of a softmax in f64; identity rows copy their V.
fn attention_ref(c: &Case) -> Vec<f64> {
    let s = &c.spec;
    let (hd, g) = (s.head_dim, s.heads / s.kv_heads);
    let mut out: Vec<f64> = c.out0.iter().map(|&v| v as f64).collect();
    for j in 0..s.n_seq {
        let kvs = j % s.n_kv_seq.max(1);
        for i in 0..s.q_len {
            let row = s.q_row0 + j * s.q_len + i;
            for h in 0..s.heads {
                let kvh = h / g;
                let o = &mut out[row * c.qc + h * hd..][..hd];
                if j >= s.identity_from && i >= s.identity_row0 {
                    let (v, vc) = match &c.own {
                        Some((_, ov)) => (ov, c.oc),
                        None => (&c.v, c.kc),
                    };
                    for e in 0..hd {
                        o[e] = v[row * vc + kvh * hd + e] as f64;
                    }
                    continue;
                }
                // (score, value row) of every attended key.
                let mut keys: Vec<(f64, Vec<f64>)> = Vec::new();
                let qrow = &c.q[row * c.qc + h * hd..][..hd];
                let mut add = |krow: &[f32], vrow: &[f32]| {
                    let dot: f64 = qrow.iter().zip(krow).map(|(&a, &b)| a as f64 * b as f64).sum();
                    keys.push((dot / (hd as f64).sqrt(), vrow.iter().map(|&x| x as f64).collect()));
                };
                for t in 0..s.kv_len {
                    if c.key_mask.as_ref().is_some_and(|m| m[kvs * s.kv_len + t] == 0.0) {
                        continue;
                    }
                    let r = kvs * s.kv_len + t;
                    add(&c.k[r * c.kc + kvh * hd..][..hd], &c.v[r * c.kc + kvh * hd..][..hd]);
                }
                if let Some((ok, ov)) = &c.own {
                    for t in 0..s.q_len {
                        if c.own_mask.as_ref().is_some_and(|m| m[i * s.q_len + t] == 0.0) {
                            continue;
                        }
                        let r = s.q_row0 + j * s.q_len + t;
                        add(&ok[r * c.oc + kvh * hd..][..hd], &ov[r * c.oc + kvh * hd..][..hd]);
                    }
                }
                o.fill(0.0);
                if keys.is_empty() {
                    continue;
                }
                let max = keys.iter().map(|k| k.0).fold(f64::NEG_INFINITY, f64::max);
                let denom: f64 = keys.iter().map(|k| (k.0 - max).exp()).sum();
                for (sc, vr) in &keys {
                    let w = (sc - max).exp() / denom;
                    for e in 0..hd {
                        o[e] += w * vr[e];
                    }
                }
            }
        }
    }
    out
}

fn run_case(c: &Case) -> Vec<f32> {
    let s = c.spec;
    let mut be = CpuBackend::new();
    let q_rows = c.q.len() / c.qc;
    let q = upload(&mut be, q_rows, c.qc, &c.q);
    let k = upload(&mut be, c.k.len() / c.kc, c.kc, &c.k);
    let v = upload(&mut be, c.v.len() / c.kc, c.kc, &c.v);
    let out = upload(&mut be, q_rows, c.qc, &c.out0);
    let own = c.own.as_ref().map(|(ok, ov)| OwnKv {
        k: upload(&mut be, ok.len() / c.oc, c.oc, ok),
        v: upload(&mut be, ov.len() / c.oc, c.oc, ov),
        mask: c.own_mask.as_ref().map(|m| upload(&mut be, s.q_len, s.q_len, m)),
    });
    let key_mask = c.key_mask.as_ref().map(|m| upload(&mut be, s.n_kv_seq, s.kv_len, m));
    be.attention(q, k, v, out, &AttnSpec { own, key_mask, ..s });
    be.read(out, q_rows).unwrap()
}

/// 0/1 mask with roughly `keep` of the entries kept.
fn mask(seed: u64, n: usize, keep: f32) -> Vec<f32> {
    vals(seed, n).iter().map(|&x| if (x + 1.0) / 2.0 < keep { 1.0 } else { 0.0 }).collect()
}

#[allow(clippy::too_many_arguments)]
fn case(
    spec: AttnSpec,
    extra_cols: usize,
    own: bool,
    key_mask: Option<Vec<f32>>,
    own_mask: Option<Vec<f32>>,
    seed: u64,
) -> Case {
    let s = spec;
    let qc = s.heads * s.head_dim + extra_cols;
    let kc = s.kv_heads * s.head_dim + extra_cols + 1;
    let oc = s.kv_heads * s.head_dim + 2;
    let q_rows = s.q_row0 + s.n_seq * s.q_len + 1;
    let kv_rows = (s.n_kv_seq * s.kv_len).max(q_rows);
    Case {
        spec,
        q: vals(seed, q_rows * qc),
        k: vals(seed + 1, kv_rows * kc),
        v: vals(seed + 2, kv_rows * kc),
        own: own.then(|| (vals(seed + 3, q_rows * oc), vals(seed + 4, q_rows * oc))),
        key_mask,
        own_mask,
        qc,
        kc,
        oc,
        out0: vals(seed + 5, q_rows * qc),
    }
}

/// The matrix-product path ([`super::ops::attention_blocked`]) on the same case, whatever its size.
fn run_blocked(c: &Case) -> Vec<f32> {
    let args = super::ops::AttnArgs {
        q: (&c.q, c.qc),
        k: (&c.k, c.kc),
        v: (&c.v, c.kc),
        key_mask: c.key_mask.as_deref(),
        own: c.own.as_ref().map(|(ok, ov)| ((&ok[..], c.oc), (&ov[..], c.oc), c.own_mask.as_deref())),
    };
    let mut out = c.out0.clone();
    super::ops::attention_blocked(&args, &mut out, c.qc, &c.spec);
    out
}

fn check(c: &Case, what: &str) {
    let want = attention_ref(c);
    assert_close(&run_case(c), &want, 2e-5, what);
    assert_close(&run_blocked(c), &want, 2e-5, &format!("{what} (matrix-product path)"));
}

#[test]
fn attention_at_the_experts_sizes_matches_the_reference() {
    // Above the matrix-product threshold: SmolVLA's GQA 15/5 (d 64) over a padded prefix with
    // the causal own part; π0's MQA (d 256) with identity rows; π0.5's unmasked own part.
    let causal =
        |n: usize| -> Vec<f32> { (0..n * n).map(|x| if x % n <= x / n { 1.0 } else { 0.0 }).collect() };
    let smol = AttnSpec { kv_heads: 5, ..AttnSpec::new(2, 50, 2, 241, 15, 64) };
    check(&case(smol, 0, true, Some(mask(60, 2 * 241, 0.8)), Some(causal(50)), 61), "SmolVLA-sized");
    let pi0 = AttnSpec { kv_heads: 1, identity_from: 1, ..AttnSpec::new(2, 20, 1, 300, 8, 256) };
    check(&case(pi0, 0, true, Some(mask(62, 300, 0.9)), None, 63), "π0-sized, identity stream");
    let pi05 = AttnSpec { kv_heads: 1, q_row0: 3, ..AttnSpec::new(3, 30, 3, 200, 4, 128) };
    check(&case(pi05, 1, true, None, None, 64), "π0.5-sized, row offset");
}

#[test]
fn attention_gqa_and_mqa_match_the_reference() {
    for (heads, kv_heads) in [(6, 6), (6, 3), (6, 2), (8, 1), (15, 5)] {
        let spec = AttnSpec { kv_heads, q_row0: 2, ..AttnSpec::new(3, 5, 2, 11, heads, 8) };
        check(&case(spec, 3, false, None, None, 10), &format!("gqa {heads}/{kv_heads}"));
    }
}

#[test]
fn attention_masks_and_own_part_match_the_reference() {
    let (n_seq, q_len, n_kv, kv_len) = (4, 6, 2, 9);
    let key_mask = mask(20, n_kv * kv_len, 0.6);
    let causal: Vec<f32> =
        (0..q_len * q_len).map(|x| if x % q_len <= x / q_len { 1.0 } else { 0.0 }).collect();
    // π0's block-causal mask: row 0 (state) sees itself only, action rows see everything.
    let block: Vec<f32> =
        (0..q_len * q_len).map(|x| if x / q_len > 0 || x % q_len == 0 { 1.0 } else { 0.0 }).collect();
    let base = AttnSpec { kv_heads: 2, ..AttnSpec::new(n_seq, q_len, n_kv, kv_len, 4, 6) };
    check(&case(base, 0, false, Some(key_mask.clone()), None, 21), "key mask");
    check(&case(base, 1, true, None, None, 22), "own part, no masks");
    check(&case(base, 1, true, Some(key_mask.clone()), Some(causal.clone()), 23), "key mask + causal");
    check(&case(base, 0, true, Some(key_mask.clone()), Some(block.clone()), 24), "key mask + block-causal");
    check(&case(AttnSpec { kv_len: 0, ..base }, 0, true, None, Some(causal), 25), "own part only");
}

#[test]
fn rows_without_an_unmasked_key_are_zero() {
    let (n_kv, kv_len, q_len) = (2, 5, 3);
    // Sequence 0 keeps nothing; sequence 1 keeps one key.
    let mut key_mask = vec![0.0; n_kv * kv_len];
    key_mask[kv_len + 3] = 1.0;
    let spec = AttnSpec::new(2, q_len, n_kv, kv_len, 2, 4);
    let c = case(spec, 0, false, Some(key_mask.clone()), None, 30);
    let got = run_case(&c);
    assert!(got[..q_len * c.qc].iter().all(|&x| x == 0.0), "fully masked rows must be zeros");
    check(&c, "fully masked");
    // With an own part whose mask also excludes everything for row 0 only.
    let mut own_mask = vec![1.0; q_len * q_len];
    own_mask[..q_len].fill(0.0);
    let c = case(AttnSpec { own: None, ..spec }, 0, true, Some(key_mask), Some(own_mask), 31);
    let got = run_case(&c);
    assert!(got[..c.qc].iter().all(|&x| x == 0.0));
    check(&c, "fully masked row 0");
}

#[test]
fn identity_rows_copy_their_own_v() {
    let base = AttnSpec { kv_heads: 2, q_row0: 1, ..AttnSpec::new(4, 5, 2, 7, 6, 4) };
    // GR00T: identity sequences read v at the query rows (cache over the sequences themselves).
    let gr00t = AttnSpec { identity_from: 1, kv_heads: 6, ..AttnSpec::new(3, 5, 3, 5, 6, 4) };
    check(&case(gr00t, 0, false, None, None, 40), "identity, no own part");
    for (identity_from, identity_row0) in [(4, 0), (2, 0), (2, 1), (0, 3), (1, 5)] {
        let spec = AttnSpec { identity_from, identity_row0, ..base };
        let c = case(spec, 2, true, Some(mask(41, 14, 0.7)), None, 42);
        check(&c, &format!("identity from {identity_from}, row0 {identity_row0}"));
    }
    // The identity rows' Q and K are not read: NaN there changes nothing.
    let spec = AttnSpec { identity_from: 1, identity_row0: 1, ..base };
    let mut c = case(spec, 0, true, None, None, 43);
    let want = run_case(&c);
    let s = c.spec;
    for j in 1..s.n_seq {
        for i in 1..s.q_len {
            let row = s.q_row0 + j * s.q_len + i;
            c.q[row * c.qc..(row + 1) * c.qc].fill(f32::NAN);
        }
    }
    // The state rows' block-causal mask keeps the identity rows' own keys out too.
    let block: Vec<f32> = (0..25).map(|x| if x / 5 > 0 || x % 5 == 0 { 1.0 } else { 0.0 }).collect();
    c.own_mask = Some(block);
    let with_mask = run_case(&c);
    let own = c.own.as_mut().unwrap();
    for j in 1..s.n_seq {
        for i in 1..s.q_len {
            let row = s.q_row0 + j * s.q_len + i;
            own.0[row * c.oc..(row + 1) * c.oc].fill(f32::NAN);
        }
    }
    let got = run_case(&c);
    assert_eq!(got, with_mask);
    assert!(got.iter().all(|x| x.is_finite()));
    check(&c, "NaN in the identity rows' Q and K");
    assert_ne!(got, want, "the mask matters");
}

#[test]
fn rope_is_lerobots_apply_rope() {
    let (rows, heads, d, cols, row0, positions) = (7, 3, 10, 35, 2, 4);
    let mut be = CpuBackend::new();
    let (x, x0) = filled(&mut be, row0 + rows + 1, cols, 50);
    // The table for positions p = 3·r + 1 (r < 4), as the model builds it.
    let half = d / 2;
    let mut table = Vec::new();
    for r in 0..positions {
        let pos = (3 * r + 1) as f32;
        let radians: Vec<f32> = (0..half).map(|i| pos / 10_000f32.powf(2.0 * i as f32 / d as f32)).collect();
        table.extend(radians.iter().map(|a| a.cos()));
        table.extend(radians.iter().map(|a| a.sin()));
    }
    let t = upload(&mut be, positions, d, &table);
    be.rope(x, row0, rows, heads, t);
    let got = be.read(x, row0 + rows + 1).unwrap();
    // transformers' form: x·cat(cos, cos) + rotate_half(x)·cat(sin, sin), rotate_half = cat(−x2, x1).
    let mut want: Vec<f64> = x0.iter().map(|&v| v as f64).collect();
    for r in 0..rows {
        let tr = &table[(r % positions) * d..][..d];
        for h in 0..heads {
            let at = (row0 + r) * cols + h * d;
            let xs: Vec<f64> = x0[at..at + d].iter().map(|&v| v as f64).collect();
            for e in 0..d {
                let (c, s) = (tr[e % half] as f64, tr[half + e % half] as f64);
                let rot = if e < half { -xs[e + half] } else { xs[e - half] };
                want[at + e] = xs[e] * c + rot * s;
            }
        }
    }
    assert_close(&got, &want, 1e-6, "rope");
    // A rotation: (1, 0) by θ is (cos θ, sin θ).
    let mut be = CpuBackend::new();
    let x = upload(&mut be, 1, 2, &[1.0, 0.0]);
    let t = upload(&mut be, 1, 2, &[0.6, 0.8]);
    be.rope(x, 0, 1, 1, t);
    assert_eq!(be.read(x, 1).unwrap(), vec![0.6, 0.8]);
}

fn gelu_tanh(x: f64) -> f64 {
    0.5 * x * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x.powi(3))).tanh())
}

#[test]
fn gated_activation_and_residual() {
    let (rows, f) = (5, 13);
    for (act, reference) in [
        (Activation::Silu, (|x: f64| x / (1.0 + (-x).exp())) as fn(f64) -> f64),
        (Activation::GeluTanh, gelu_tanh),
    ] {
        let mut be = CpuBackend::new();
        let x = be.tensor(rows, 2 * f).unwrap();
        let data: Vec<f32> = vals(60, rows * 2 * f).iter().map(|v| v * 4.0).collect();
        be.write(x, &data).unwrap();
        let (out, _) = filled(&mut be, rows + 1, f, 61);
        let last = be.read(out, rows + 1).unwrap()[rows * f..].to_vec();
        be.gated_activation(x, rows, act, out);
        let got = be.read(out, rows + 1).unwrap();
        let mut want: Vec<f64> = (0..rows * f)
            .map(|i| {
                let (r, j) = (i / f, i % f);
                reference(data[r * 2 * f + j] as f64) * data[r * 2 * f + f + j] as f64
            })
            .collect();
        want.extend(last.iter().map(|&v| v as f64));
        assert_close(&got, &want, 1e-6, &format!("gated {act:?}"));
    }
    let mut be = CpuBackend::new();
    let (y, yv) = filled(&mut be, 4, 7, 62);
    let (dst, dv) = filled(&mut be, 5, 7, 63);
    let (tab, tv) = filled(&mut be, 3, 30, 64);
    be.gated_residual(y, dst, 4, TableRow { table: tab, row: 2, col: 14 });
    let got = be.read(dst, 5).unwrap();
    let want: Vec<f64> =
        (0..35)
            .map(|i| {
                if i < 28 {
                    dv[i] as f64 + yv[i] as f64 * tv[2 * 30 + 14 + i % 7] as f64
                } else {
                    dv[i] as f64
                }
            })
            .collect();
    assert_close(&got, &want, 1e-7, "gated residual");
}

#[test]
fn norms_match_torch_formulas() {
    let (rows, d) = (4, 21);
    for kind in [NormKind::Layer, NormKind::Rms] {
        for scale_kind in 0..3 {
            for bias in [false, true] {
                for modulated in [false, true] {
                    let mut be = CpuBackend::new();
                    let x = be.tensor(rows, d).unwrap();
                    let xv: Vec<f32> = vals(70, rows * d).iter().map(|v| 3.0 + 2.0 * v).collect();
                    be.write(x, &xv).unwrap();
                    let (tab, tv) = filled(&mut be, 3, 4 * d, 71);
                    let out = be.tensor(rows, d).unwrap();
                    let at = |c: usize| TableRow { table: tab, row: 1, col: c };
                    let scale = match scale_kind {
                        0 => NormScale::None,
                        1 => NormScale::Weight(at(0)),
                        _ => NormScale::OnePlusWeight(at(0)),
                    };
                    let n = Norm {
                        kind,
                        eps: 1e-6,
                        scale,
                        bias: bias.then_some(at(d)),
                        modulation: modulated.then_some(Modulation {
                            table: tab,
                            row: 2,
                            scale_col: 2 * d,
                            shift_col: 3 * d,
                        }),
                    };
                    be.norm(x, rows, &n, out);
                    let got = be.read(out, rows).unwrap();
                    let mut want = Vec::new();
                    for r in 0..rows {
                        let xr: Vec<f64> = xv[r * d..(r + 1) * d].iter().map(|&v| v as f64).collect();
                        let mean = xr.iter().sum::<f64>() / d as f64;
                        let nr: Vec<f64> = match kind {
                            NormKind::Layer => {
                                let var = xr.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
                                xr.iter().map(|v| (v - mean) / (var + 1e-6).sqrt()).collect()
                            }
                            NormKind::Rms => {
                                let ms = xr.iter().map(|v| v * v).sum::<f64>() / d as f64;
                                xr.iter().map(|v| v / (ms + 1e-6).sqrt()).collect()
                            }
                        };
                        for (e, mut y) in nr.into_iter().enumerate() {
                            let tab = |row: usize, c: usize| tv[row * 4 * d + c + e] as f64;
                            match scale_kind {
                                1 => y *= tab(1, 0),
                                2 => y *= 1.0 + tab(1, 0),
                                _ => {}
                            }
                            if bias {
                                y += tab(1, d);
                            }
                            if modulated {
                                y = y * (1.0 + tab(2, 2 * d)) + tab(2, 3 * d);
                            }
                            want.push(y);
                        }
                    }
                    assert_close(
                        &got,
                        &want,
                        2e-6,
                        &format!("{kind:?} scale {scale_kind} bias {bias} mod {modulated}"),
                    );
                }
            }
        }
    }
}

#[test]
fn invalid_calls_are_errors_at_the_next_read() {
    let mut be = CpuBackend::new();
    let q = be.tensor(4, 12).unwrap();
    let out = be.tensor(4, 12).unwrap();
    // 4 heads over 3 K/V heads.
    be.attention(q, q, q, out, &AttnSpec { kv_heads: 3, ..AttnSpec::new(1, 4, 1, 4, 4, 3) });
    let err = be.read(out, 4).expect_err("kv_heads must divide heads");
    assert!(err.to_string().contains("kv_heads 3"), "{err}");
    let mut be = CpuBackend::new();
    let x = be.tensor(2, 8).unwrap();
    let t = be.tensor(1, 5).unwrap();
    be.rope(x, 0, 2, 1, t);
    assert!(be.read(x, 1).is_err(), "odd table width");
    let mut be = CpuBackend::new();
    let x = be.tensor(2, 8).unwrap();
    let w = be.tensor(1, 4).unwrap();
    be.norm(x, 2, &Norm { scale: NormScale::Weight(TableRow::of(w)), ..Norm::rms(1e-6) }, x);
    assert!(be.tensor(1, 1).is_err(), "weight narrower than the row");
}

/// A failed op check or a bad write is our bug, not the caller's input: `Error::Internal`, which
/// the bindings raise as RuntimeError / ACG_STATUS_ERR_INTERNAL (it was InvalidArgument, a
/// ValueError / ERR_INPUT).
#[test]
fn invalid_calls_are_internal_errors() {
    use crate::error::{Error, ErrorClass};
    let mut be = CpuBackend::new();
    let q = be.tensor(4, 12).unwrap();
    let out = be.tensor(4, 12).unwrap();
    be.attention(q, q, q, out, &AttnSpec { kv_heads: 3, ..AttnSpec::new(1, 4, 1, 4, 4, 3) });
    let err = be.read(out, 4).expect_err("kv_heads must divide heads");
    assert!(matches!(err, Error::Internal(_)) && err.class() == ErrorClass::Internal, "{err:?}");
    assert!(
        err.to_string().starts_with("internal error (a bug in acg, please report it): attention"),
        "{err}"
    );
    let mut be = CpuBackend::new();
    let t = be.tensor(2, 3).unwrap();
    let err = be.write(t, &[0.0; 7]).expect_err("7 values into a 2×3 tensor");
    assert_eq!(err.class(), ErrorClass::Internal, "{err}");
    assert!(err.to_string().contains("writing 7 values into a 2×3 tensor"), "{err}");
}

/// The connector's pixel shuffle is transformers' `SmolVLMConnector.pixel_shuffle` (its two views
/// and permutes written as index arithmetic on [bsz, h, w, C]).
#[test]
fn pixel_shuffle_is_smolvlms_connector_shuffle() {
    for (images, side, f, c) in [(1, 4, 2, 3), (3, 8, 4, 5), (2, 6, 3, 1), (2, 4, 1, 2)] {
        let mut be = CpuBackend::new();
        let x = be.tensor(images * side * side, c).unwrap();
        let vals: Vec<f32> = (0..images * side * side * c).map(|i| i as f32).collect();
        be.write(x, &vals).unwrap();
        let s = side / f;
        let out = be.tensor(images * s * s + 1, f * f * c).unwrap();
        be.pixel_shuffle(x, images, side, f, out);
        let got = be.read(out, images * s * s).unwrap();
        // x.view(b, h, w/f, C·f).permute(0, 2, 1, 3).reshape(b, w/f, h/f, C·f²).permute(0, 2, 1, 3)
        let mut want = vec![0f32; got.len()];
        for i in 0..images {
            for hh in 0..side {
                for ww in 0..side {
                    for e in 0..c {
                        // view 1: [h, w/f, C·f] at (hh, ww / f, (ww % f)·C + e)
                        let (w1, k1) = (ww / f, (ww % f) * c + e);
                        // permute → [w/f, h, C·f]; reshape → [w/f, h/f, C·f²] at (w1, hh / f, (hh % f)·C·f + k1)
                        let (h2, k2) = (hh / f, (hh % f) * c * f + k1);
                        // permute → [h/f, w/f, C·f²] at (h2, w1, k2)
                        want[((i * s + h2) * s + w1) * f * f * c + k2] =
                            vals[((i * side + hh) * side + ww) * c + e];
                    }
                }
            }
        }
        assert_eq!(got, want, "images {images} side {side} factor {f} C {c}");
    }
    let mut be = CpuBackend::new();
    let x = be.tensor(16, 2).unwrap();
    let out = be.tensor(4, 8).unwrap();
    be.pixel_shuffle(x, 1, 4, 3, out);
    assert!(be.read(out, 1).is_err(), "a factor that does not divide the side");
}

#[test]
fn scale_multiplies_rows_in_place_or_not() {
    let mut be = CpuBackend::new();
    let x = be.tensor(3, 4).unwrap();
    let vals: Vec<f32> = (0..12).map(|i| i as f32 - 5.5).collect();
    be.write(x, &vals).unwrap();
    let out = be.tensor(3, 4).unwrap();
    be.scale(x, 2, 30.983867, out);
    let got = be.read(out, 3).unwrap();
    for (i, g) in got.iter().enumerate() {
        let want = if i < 8 { vals[i] * 30.983867 } else { 0.0 };
        assert_eq!(*g, want);
    }
    be.scale(x, 3, -2.0, x);
    assert_eq!(be.read(x, 3).unwrap(), vals.iter().map(|v| v * -2.0).collect::<Vec<_>>());
    be.scale(x, 3, f32::NAN, out);
    assert!(be.read(out, 1).is_err(), "a non-finite factor");
}
