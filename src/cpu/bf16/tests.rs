//! Every kernel this machine can run, against an f64 reference of its operands: the bf16 weights
//! and `x`, rounded to bf16 by the kernels that [round inputs](Kernel::rounds_inputs).

use rayon::prelude::*;

use super::*;

/// Deterministic values in [-1, 1) without an RNG crate (as `gemm`'s tests).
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

/// The kernels to test; prints a notice for each one this machine cannot run.
fn kernels() -> Vec<Kernel> {
    Kernel::ALL
        .into_iter()
        .filter(|k| {
            let ok = k.available();
            if !ok {
                eprintln!("bf16 kernel `{}` skipped: not supported by this CPU/OS", k.name());
            }
            ok
        })
        .collect()
}

/// `x` as `kernel` multiplies it.
fn input(kernel: Kernel, v: f32) -> f32 {
    if kernel.rounds_inputs() {
        round_bf16(v)
    } else {
        v
    }
}

/// f64 products of the operands as `kernel` sees them, and the sum of |terms| (the scale of the
/// rounding error of an f32 accumulation, since the result itself may cancel to near zero).
fn reference(kernel: Kernel, x: &[f32], m: usize, w: &PackedBf16) -> (Vec<f64>, Vec<f64>) {
    let (n, k) = (w.n(), w.k());
    let wf = w.to_f32();
    let xr: Vec<f64> = x.iter().map(|&v| input(kernel, v) as f64).collect();
    let mut want = vec![0f64; m * n];
    let mut scale = vec![0f64; m * n];
    want.par_chunks_mut(n).zip(scale.par_chunks_mut(n)).enumerate().for_each(|(i, (wr, sr))| {
        for j in 0..n {
            let (mut s, mut a) = (0f64, 0f64);
            for p in 0..k {
                let t = xr[i * k + p] * wf[j * k + p] as f64;
                s += t;
                a += t.abs();
            }
            wr[j] = s;
            sr[j] = a;
        }
    });
    (want, scale)
}

#[allow(clippy::too_many_arguments)]
fn check_against(
    kernel: Kernel,
    x: &[f32],
    m: usize,
    w: &PackedBf16,
    want: &[f64],
    scale: &[f64],
    ldy: usize,
    epi: &Epilogue,
) {
    let n = w.n();
    let y0 = fill(m * ldy, (m * 7 + n + ldy) as u64);
    let mut y = y0.clone();
    matmul_with(kernel, x, m, w, &mut y, ldy, epi);
    for i in 0..m {
        for j in 0..ldy {
            let got = y[i * ldy + j] as f64;
            if j >= n {
                assert_eq!(
                    got,
                    y0[i * ldy + j] as f64,
                    "{kernel:?} m{m} k{} n{n}: padding ({i},{j}) written",
                    w.k()
                );
                continue;
            }
            let b = epi.bias.map_or(0.0, |b| b[j] as f64);
            let pre = want[i * n + j] + b;
            let mut expect = super::super::ops::activate(pre as f32, epi.act) as f64;
            let old = y0[i * ldy + j] as f64;
            if epi.accumulate {
                expect += old;
            }
            // f32 accumulation error, plus one rounding of the bias add / activation / residual.
            let tol = 1e-5 * (scale[i * n + j] + b.abs() + 1e-30) + 4e-7 * (expect.abs() + old.abs());
            assert!(
                (got - expect).abs() <= tol,
                "{kernel:?} m={m} k={} n={n} ldy={ldy} {epi:?}: y[{i},{j}] = {got}, want {expect} (tol {tol:e})",
                w.k()
            );
        }
    }
}

#[test]
fn every_kernel_matches_reference_on_odd_shapes() {
    let ks = kernels();
    // 17, 34, 49, 98: the DiT's rows (AMX: full tiles + 1 or 2 vector rows); 20: 4 vector rows;
    // 23, 5, 1: partial tiles.
    for &m in &[1usize, 5, 17, 20, 23, 34, 49, 98] {
        for &k in &[1usize, 7, 33, 100, 257, 1536] {
            for &n in &[1usize, 15, 17, 100, 257] {
                let x = fill(m * k, (m * 31 + k) as u64);
                let wf = fill(n * k, (n * 17 + k + 5) as u64);
                let w = PackedBf16::from_f32(&wf, n, k).unwrap();
                for &kernel in &ks {
                    let (want, scale) = reference(kernel, &x, m, &w);
                    for epi in [Epilogue::STORE, Epilogue::ACCUMULATE] {
                        check_against(kernel, &x, m, &w, &want, &scale, n, &epi);
                        check_against(kernel, &x, m, &w, &want, &scale, n + 3, &epi);
                    }
                }
            }
        }
    }
}

#[test]
fn fused_epilogues_match_reference() {
    let ks = kernels();
    for &(m, k, n) in &[(17usize, 96usize, 40usize), (34, 65, 33), (5, 200, 64), (98, 48, 17)] {
        let x = fill(m * k, 3);
        let w = PackedBf16::from_f32(&fill(n * k, 4), n, k).unwrap();
        let bias = fill(n, 5);
        for &kernel in &ks {
            let (want, scale) = reference(kernel, &x, m, &w);
            for act in [Activation::None, Activation::GeluTanh, Activation::Silu, Activation::Relu] {
                for accumulate in [false, true] {
                    for bias in [None, Some(&bias[..])] {
                        let epi = Epilogue { bias, act, accumulate };
                        check_against(kernel, &x, m, &w, &want, &scale, n + 1, &epi);
                    }
                }
            }
        }
    }
}

/// x values halfway between two bf16 (and just off halfway), times a one-hot weight: every kernel
/// that rounds inputs must return exactly the round-to-nearest-even value of x, the others x.
#[test]
fn x_is_rounded_to_nearest_even() {
    let ks = kernels();
    let cases: [(u32, u32); 8] = [
        (0x3f80_8000, 0x3f80), // tie, even below: down
        (0x3f81_8000, 0x3f82), // tie, odd below: up
        (0x3f80_8001, 0x3f81), // above the tie: up
        (0x3f80_7fff, 0x3f80), // below the tie: down
        (0xbf81_8000, 0xbf82), // negative tie: away to even
        (0x4049_0fdb, 0x4049), // π
        (0x0040_0000, 0x0000), // f32 subnormal: flushed
        (0x3f7f_ffff, 0x3f80), // carries into the next binade
    ];
    let (m, k) = (3, cases.len());
    let x: Vec<f32> = (0..m * k).map(|i| f32::from_bits(cases[i % k].0)).collect();
    // W = identity (k×k): y[i][j] = bf16(x[i][j]) · 1, exactly.
    let eye: Vec<f32> = (0..k * k).map(|i| if i / k == i % k { 1.0 } else { 0.0 }).collect();
    let w = PackedBf16::from_f32(&eye, k, k).unwrap();
    for &kernel in &ks {
        let mut y = vec![0f32; m * k];
        matmul_with(kernel, &x, m, &w, &mut y, k, &Epilogue::STORE);
        for (i, &v) in y.iter().enumerate() {
            let want = match kernel.rounds_inputs() {
                true => bf16_to_f32(cases[i % k].1 as u16),
                false => x[i],
            };
            assert_eq!(
                v.to_bits(),
                want.to_bits(),
                "{kernel:?}: x = {:#010x} gave {v}, want {want}",
                cases[i % k].0
            );
        }
    }
}

/// The same for weights packed from f32 (x one-hot).
#[test]
fn weights_are_rounded_to_nearest_even() {
    let ks = kernels();
    let vals = [f32::from_bits(0x3f80_8000), f32::from_bits(0x3f81_8000), -1.007_812_5, 0.1, 3.0e-39];
    let n = vals.len();
    let k = 37; // odd k: the one-hot input is in the last, padded k-block
    let mut wf = vec![0f32; n * k];
    for (j, &v) in vals.iter().enumerate() {
        wf[j * k + k - 1] = v;
    }
    let w = PackedBf16::from_f32(&wf, n, k).unwrap();
    let mut x = vec![0f32; k];
    x[k - 1] = 1.0;
    for &kernel in &ks {
        let mut y = vec![0f32; n];
        matmul_with(kernel, &x, 1, &w, &mut y, n, &Epilogue::STORE);
        for (j, &v) in vals.iter().enumerate() {
            assert_eq!(y[j].to_bits(), round_bf16(v).to_bits(), "{kernel:?}: w = {v:e}");
        }
    }
}

#[test]
fn conversion_of_x_is_bit_identical_to_scalar() {
    // The AVX512-BF16 conversion (used when available) against `f32_to_bf16` on special values and
    // a sweep of bit patterns, with a length that leaves a scalar tail.
    let mut src: Vec<f32> =
        [0.0f32, -0.0, 1.0, f32::MAX, f32::MIN, f32::INFINITY, f32::NEG_INFINITY, f32::NAN]
            .into_iter()
            .chain(
                [0x0000_0001u32, 0x807f_ffff, 0x0080_0000, 0x3f80_8000, 0x3f81_8000, 0x7f80_0001]
                    .map(f32::from_bits),
            )
            .collect();
    src.extend((0..100_003u32).map(|i| f32::from_bits(i.wrapping_mul(0x9E37_79B9))));
    let mut fast = vec![0u16; src.len()];
    convert_row_bf16(&src, &mut fast);
    for (i, (&s, &f)) in src.iter().zip(&fast).enumerate() {
        assert_eq!(f, f32_to_bf16(s), "element {i}: {:#010x}", s.to_bits());
    }
}

#[test]
fn engine_shapes_through_the_public_entry_points() {
    // DiT-sized products: the multi-panel parallel split, both m of a guidance pair, N1.5's 98 rows.
    let kernel = Kernel::selected();
    for &(m, k, n) in &[(17usize, 1536usize, 1536usize), (34, 1536, 6144), (34, 6144, 1536), (98, 1536, 3072)]
    {
        let x = fill(m * k, 1);
        let wf = fill(n * k, 2);
        let w = PackedBf16::from_f32(&wf, n, k).unwrap();
        let bias = fill(n, 9);
        let mut y = fill(m * n, 3);
        let y0 = y.clone();
        matmul(&x, m, &w, &mut y, n, true);
        let mut z = vec![0f32; m * n];
        matmul_fused(
            &x,
            m,
            &w,
            &mut z,
            n,
            &Epilogue { bias: Some(&bias), act: Activation::GeluTanh, accumulate: false },
        );
        let wr = w.to_f32();
        for (i, j) in [(0, 0), (m - 1, n - 1), (m / 2, n / 3), (m - 1, 0), (0, n - 1), (m / 3, n / 2 + 7)] {
            let terms: Vec<f64> =
                (0..k).map(|p| input(kernel, x[i * k + p]) as f64 * wr[j * k + p] as f64).collect();
            let (acc, scale) = (terms.iter().sum::<f64>(), terms.iter().map(|t| t.abs()).sum::<f64>());
            let want = acc + y0[i * n + j] as f64;
            assert!((y[i * n + j] as f64 - want).abs() <= 1e-5 * scale + 1e-6, "m{m} k{k} n{n} ({i},{j})");
            let want_z =
                super::super::ops::activate((acc + bias[j] as f64) as f32, Activation::GeluTanh) as f64;
            assert!(
                (z[i * n + j] as f64 - want_z).abs() <= 1e-5 * scale + 1e-6,
                "fused m{m} k{k} n{n} ({i},{j})"
            );
        }
    }
}

#[test]
fn bf16_result_is_close_to_the_f32_product() {
    // What bf16 costs: against the unrounded f32 product, the relative L2 error of a
    // 1536-deep product is a few 1e-3 (rounding of both operands, 2^-9 each, averaging out).
    let (m, k, n) = (17, 1536, 300);
    let x = fill(m * k, 21);
    let wf = fill(n * k, 22);
    let w = PackedBf16::from_f32(&wf, n, k).unwrap();
    let mut y = vec![0f32; m * n];
    matmul_with(Kernel::best(), &x, m, &w, &mut y, n, &Epilogue::STORE);
    let mut exact = vec![0f32; m * n];
    super::super::gemm::matmul_xwt(&x, m, k, &wf, n, &mut exact, n, false);
    let num: f64 = y.iter().zip(&exact).map(|(&a, &b)| (a as f64 - b as f64).powi(2)).sum();
    let den: f64 = exact.iter().map(|&b| (b as f64).powi(2)).sum();
    let rel = (num / den).sqrt();
    assert!(rel > 1e-4 && rel < 1e-2, "relative L2 vs f32 = {rel:e}");
}

#[test]
fn concurrent_and_nested_calls() {
    // Products issued from inside rayon tasks re-enter the per-thread x buffers.
    let (k, n) = (640, 700);
    let wf = fill(n * k, 11);
    let w = PackedBf16::from_f32(&wf, n, k).unwrap();
    let wr = w.to_f32();
    for kernel in kernels() {
        (0..12usize).into_par_iter().for_each(|t| {
            let m = 1 + t * 3;
            let x = fill(m * k, t as u64);
            let mut y = vec![0f32; m * n];
            matmul_with(kernel, &x, m, &w, &mut y, n, &Epilogue::STORE);
            for (i, j) in [(0, 0), (m - 1, n - 1), (m / 2, n / 2)] {
                let want: f64 =
                    (0..k).map(|p| input(kernel, x[i * k + p]) as f64 * wr[j * k + p] as f64).sum();
                assert!((y[i * n + j] as f64 - want).abs() < 1e-3, "{kernel:?} task {t}: ({i},{j})");
            }
        });
    }
}

#[test]
fn empty_shapes_and_k_zero() {
    for kernel in kernels() {
        let w = PackedBf16::from_f32(&[], 3, 0).unwrap();
        let mut y = vec![5f32; 6];
        matmul_with(kernel, &[], 2, &w, &mut y, 3, &Epilogue::ACCUMULATE);
        assert_eq!(y, vec![5f32; 6]);
        matmul_with(kernel, &[], 2, &w, &mut y, 3, &Epilogue::STORE);
        assert_eq!(y, vec![0f32; 6]);
        let b = [1.0f32, -2.0, 3.0];
        matmul_with(
            kernel,
            &[],
            2,
            &w,
            &mut y,
            3,
            &Epilogue { bias: Some(&b), act: Activation::Relu, accumulate: true },
        );
        assert_eq!(y, vec![1.0, 0.0, 3.0, 1.0, 0.0, 3.0]);
        let w4 = PackedBf16::from_f32(&[0.0; 12], 3, 4).unwrap();
        matmul_with(kernel, &[], 0, &w4, &mut [], 3, &Epilogue::STORE);
        let w0 = PackedBf16::from_f32(&[], 0, 4).unwrap();
        matmul_with(kernel, &[0.0; 8], 2, &w0, &mut [], 0, &Epilogue::STORE);
    }
}

#[test]
#[should_panic(expected = "slices too short")]
fn short_output_panics_instead_of_writing_out_of_bounds() {
    let w = PackedBf16::from_f32(&[0.0; 12], 3, 4).unwrap();
    matmul_with(Kernel::Portable, &[0.0; 8], 2, &w, &mut [0.0; 5], 3, &Epilogue::STORE);
}

#[test]
fn kernel_names_and_selection() {
    for k in Kernel::ALL {
        assert_eq!(Kernel::parse(k.name()).unwrap(), k);
    }
    let e = Kernel::parse("amx2").unwrap_err().to_string();
    assert!(e.contains("ACG_CPU_KERNEL=amx2") && e.contains("avx512bf16"), "{e}");
    assert!(Kernel::Portable.available());
    assert!(Kernel::best().available());
    // The override: every runnable kernel can be forced, and cleared again.
    for k in kernels() {
        set_kernel_override(Some(k)).unwrap();
        assert_eq!(Kernel::selected(), k);
    }
    set_kernel_override(None).unwrap();
    for k in Kernel::ALL.into_iter().filter(|k| !k.available()) {
        assert!(set_kernel_override(Some(k)).is_err());
    }
    println!(
        "bf16 kernels available here: {:?}; best {:?}",
        Kernel::ALL.iter().filter(|k| k.available()).collect::<Vec<_>>(),
        Kernel::best()
    );
}
