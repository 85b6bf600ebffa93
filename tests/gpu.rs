//! The GPU backend against the CPU reference: each kernel on odd shapes through the `Backend`
//! trait, then whole chunks (golden fixtures and random heads). Without an adapter every test
//! prints a notice and passes, unless `ACG_REQUIRE_GPU=1` makes a missing GPU a failure.

mod common;

use acg::backend::{
    Activation, AttnSpec, Backend, BiasRows, Epilogue, Modulation, Norm, NormKind, NormScale, OwnKv,
    RowGroup, TableRow, Tensor, WeightLayout,
};
use acg::cpu::CpuBackend;
use acg::gpu::{GpuBackend, GpuOptions, Precision};
use acg::synthetic::{random_observation, random_weights};
use acg::{Guidance, GuidanceKind, HeadConfig, Noise, Policy, SampleOptions};
use std::collections::HashMap;

use common::{baseline_cases, cases, model_dir, prior_cases, rel_l2, variant_cases, variant_fixtures};

/// f32 on both sides, only summation order differs.
const TOL: f64 = 1e-4;
/// GR00T-N1.5/N1.6/N1.7 goldens on lavapipe (issue 8's bound; measured far below it).
const TOL_VARIANTS: f64 = 1e-3;
/// f16 weights against f32 ones.
const TOL_F16: f64 = 1e-2;

fn gpu_with(precision: Precision) -> Option<GpuBackend> {
    match GpuBackend::new(&GpuOptions { precision, ..Default::default() }) {
        Ok(g) => Some(g),
        Err(e) => {
            if std::env::var("ACG_REQUIRE_GPU").as_deref() == Ok("1") {
                panic!("ACG_REQUIRE_GPU=1 but the GPU backend failed to start: {e}");
            }
            eprintln!("\n**** SKIPPED: no GPU adapter ({e}) ****\n");
            None
        }
    }
}

fn gpu() -> Option<GpuBackend> {
    gpu_with(Precision::F32)
}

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

/// Runs the same trait calls on the CPU and on `gpu` and compares what they read back.
fn same_on_both(
    what: &str,
    gpu: &mut GpuBackend,
    tol: f64,
    f: impl Fn(&mut dyn Backend) -> acg::Result<Vec<f32>>,
) {
    let want = f(&mut CpuBackend::new()).expect("cpu");
    let got = f(gpu).unwrap_or_else(|e| panic!("{what}: gpu failed: {e}"));
    assert!(got.iter().all(|v| v.is_finite()), "{what}: non-finite output");
    let err = if want.iter().all(|&v| v == 0.0) {
        got.iter().map(|v| v.abs() as f64).fold(0.0, f64::max)
    } else {
        rel_l2(&got, &want)
    };
    println!("{what:<60} rel L2 {err:.2e}");
    assert!(err <= tol, "{what}: relative L2 {err:.3e} > {tol:e}");
}

fn filled(be: &mut dyn Backend, rows: usize, cols: usize, seed: u64) -> acg::Result<Tensor> {
    let t = be.tensor(rows, cols)?;
    be.write(t, &vals(seed, rows * cols))?;
    Ok(t)
}

const ACTS: [Activation; 4] = [Activation::None, Activation::GeluTanh, Activation::Silu, Activation::Relu];

#[test]
fn linear_matches_cpu_on_odd_shapes() {
    let Some(mut g) = gpu() else { return };
    // (K, N, count, layout, groups as (x_row, out_row, rows, index))
    type Case = (usize, usize, usize, WeightLayout, Vec<(usize, usize, usize, usize)>);
    let many: Vec<_> = (0..20).map(|i| (i, 19 - i, 1, i % 2)).collect();
    let cases: Vec<Case> = vec![
        (13, 37, 1, WeightLayout::OutIn, vec![(0, 0, 1, 0)]),
        (64, 8, 1, WeightLayout::OutIn, vec![(0, 0, 17, 0)]),
        (12, 5, 3, WeightLayout::InOut, vec![(0, 0, 3, 2), (3, 3, 4, 0), (7, 7, 2, 2)]),
        (36, 20, 2, WeightLayout::InOut, many),
        (7, 33, 1, WeightLayout::OutIn, vec![(2, 5, 70, 0)]),
        (128, 40, 1, WeightLayout::OutIn, vec![(0, 0, 34, 0)]),
        (256, 9, 2, WeightLayout::OutIn, vec![(0, 40, 40, 1), (40, 0, 33, 0)]),
    ];
    for (ci, (k, n, count, layout, groups)) in cases.into_iter().enumerate() {
        let groups: Vec<RowGroup> = groups
            .into_iter()
            .map(|(x_row, out_row, rows, index)| RowGroup { x_row, out_row, rows, index })
            .collect();
        let m = groups.iter().map(|g| g.x_row.max(g.out_row) + g.rows).max().unwrap();
        for act in ACTS {
            for accumulate in [false, true] {
                let epi = Epilogue { act, accumulate };
                let what = format!("linear #{ci} {k}→{n} ×{count} {layout:?} {act:?} acc={accumulate}");
                same_on_both(&what, &mut g, TOL, |be| {
                    let w = be.upload_linear(
                        vals(ci as u64 + 1, count * k * n),
                        vals(ci as u64 + 2, count * n),
                        layout,
                        count,
                        k,
                        n,
                    )?;
                    let x = filled(be, m, k, 3)?;
                    let out = filled(be, m, n, 4)?;
                    be.linear(x, &w, &groups, epi, out);
                    be.read(out, m)
                });
            }
        }
    }
}

#[test]
fn layer_norm_matches_cpu() {
    let Some(mut g) = gpu() else { return };
    for (rows, cols) in [(1, 1), (3, 37), (5, 300), (2, 1536)] {
        for modulated in [false, true] {
            for in_place in [false, true] {
                let what = format!("layer_norm {rows}×{cols} mod={modulated} in_place={in_place}");
                same_on_both(&what, &mut g, TOL, |be| {
                    let x = be.tensor(rows + 1, cols)?;
                    // A large common offset: a one-pass variance would lose it all.
                    let data: Vec<f32> = vals(7, (rows + 1) * cols).iter().map(|v| 100.0 + v).collect();
                    be.write(x, &data)?;
                    let table = filled(be, 3, 3 * cols, 8)?;
                    let m = modulated.then_some(Modulation {
                        table,
                        row: 2,
                        scale_col: cols,
                        shift_col: 2 * cols,
                    });
                    let out = if in_place { x } else { filled(be, rows + 1, cols, 9)? };
                    be.layer_norm(x, rows, 1e-5, m, out);
                    be.read(out, rows + 1)
                });
            }
        }
    }
}

/// The one place that spells out `AttnSpec`'s fields.
#[allow(clippy::too_many_arguments)]
fn attn_spec(
    n_seq: usize,
    q_len: usize,
    n_kv_seq: usize,
    kv_len: usize,
    heads: usize,
    head_dim: usize,
    identity_from: usize,
) -> AttnSpec {
    AttnSpec { identity_from, ..AttnSpec::new(n_seq, q_len, n_kv_seq, kv_len, heads, head_dim) }
}

#[test]
fn attention_matches_cpu() {
    let Some(mut g) = gpu() else { return };
    // (n_seq, q_len, n_kv_seq, kv_len, heads, head_dim, identity_from)
    let specs = [
        (1, 1, 1, 1, 1, 5, 1),
        (2, 17, 2, 17, 4, 16, 2),
        (4, 17, 2, 7, 3, 12, 4),
        (2, 5, 1, 300, 2, 48, 2),
        (3, 9, 3, 9, 2, 8, 1),
        (2, 4, 2, 4, 2, 8, 0),
        (6, 17, 3, 100, 4, 48, 6),
    ];
    for (n_seq, q_len, n_kv_seq, kv_len, heads, head_dim, identity_from) in specs {
        let spec = attn_spec(n_seq, q_len, n_kv_seq, kv_len, heads, head_dim, identity_from);
        let d = heads * head_dim;
        same_on_both(&format!("attention {spec:?}"), &mut g, TOL, |be| {
            let q = filled(be, n_seq * q_len, d, 11)?;
            let kv_rows = (n_kv_seq * kv_len).max(n_seq * q_len);
            let k = filled(be, kv_rows, d, 12)?;
            let v = filled(be, kv_rows, d, 13)?;
            let out = be.tensor(n_seq * q_len, d)?;
            be.attention(q, k, v, out, &spec);
            be.read(out, n_seq * q_len)
        });
    }
}

#[test]
fn elementwise_ops_match_cpu() {
    let Some(mut g) = gpu() else { return };
    for (rows, cols) in [(1, 3), (7, 13), (40, 64)] {
        same_on_both(&format!("copy_rows {rows}×{cols}"), &mut g, 0.0, |be| {
            let a = filled(be, 2 * rows + 1, cols, 21)?;
            let b = filled(be, rows + 2, cols, 22)?;
            be.copy_rows(a, 1, b, 2, rows);
            be.copy_rows(a, 0, a, rows + 1, rows);
            let mut r = be.read(a, 2 * rows + 1)?;
            r.extend(be.read(b, rows + 2)?);
            Ok(r)
        });
        for act in ACTS {
            same_on_both(&format!("add_bias_act {rows}×{cols} {act:?}"), &mut g, 1e-6, |be| {
                let x = filled(be, rows + 23, cols, 23)?;
                let table = filled(be, 5, cols, 24)?;
                let mut groups = vec![
                    BiasRows { x_row: 0, rows, table_row: 4 },
                    BiasRows { x_row: rows, rows: 3, table_row: 1 },
                ];
                // More groups than one dispatch takes.
                groups.extend((0..20).map(|i| BiasRows { x_row: rows + 3 + i, rows: 1, table_row: i % 5 }));
                be.add_bias_act(x, table, &groups, act);
                be.read(x, rows + 23)
            });
            for in_place in [false, true] {
                same_on_both(
                    &format!("activation {rows}×{cols} {act:?} in_place={in_place}"),
                    &mut g,
                    1e-6,
                    |be| {
                        let x = be.tensor(rows, cols)?;
                        // Large magnitudes: tanh/exp must neither overflow nor turn into NaN.
                        let data: Vec<f32> = vals(25, rows * cols).iter().map(|v| v * 120.0).collect();
                        be.write(x, &data)?;
                        let out = if in_place { x } else { be.tensor(rows, cols)? };
                        be.activation(x, rows, act, out);
                        be.read(out, rows)
                    },
                );
            }
        }
        for weights in [vec![1.0], vec![3.0, -2.0], vec![0.5, 0.25, -1.0, 2.0, 0.125]] {
            let s = weights.len();
            same_on_both(&format!("guided_euler {rows}×{cols} {weights:?}"), &mut g, 1e-6, |be| {
                let a = filled(be, rows, cols, 26)?;
                let v = filled(be, s * rows, cols, 27)?;
                be.guided_euler(a, v, &weights, 0.0625);
                be.read(a, rows)
            });
        }
    }
}

/// Every case of a fixture set on the GPU, against the CPU and against the PyTorch values.
fn golden_on_gpu(all: Vec<common::Case>) {
    golden_on_gpu_in(all, &model_dir, TOL);
}

/// Every case on the GPU against the CPU and PyTorch; `dir` maps a case's model to its folder.
fn golden_on_gpu_in(all: Vec<common::Case>, dir: &dyn Fn(&str) -> std::path::PathBuf, tol: f64) -> f64 {
    let Some(g) = gpu() else { return 0.0 };
    let mut g = Some(g);
    let mut gpu_policies: HashMap<String, Policy<GpuBackend>> = HashMap::new();
    let mut cpu_policies: HashMap<String, Policy> = HashMap::new();
    let mut worst = 0f64;
    for case in all {
        let dir = dir(&case.model);
        let gp = gpu_policies.entry(case.model.clone()).or_insert_with(|| {
            let be = g.take().unwrap_or_else(|| gpu().expect("gpu"));
            Policy::new(be, acg::checkpoint::load_checkpoint(&dir).unwrap()).unwrap()
        });
        let noise = Noise::Given(case.noise.clone());
        let got = gp.sample(&case.obs, &noise, &case.options()).unwrap();
        let cp = cpu_policies.entry(case.model.clone()).or_insert_with(|| Policy::load(&dir).unwrap());
        let cpu = cp.sample(&case.obs, &noise, &case.options()).unwrap();
        let (e_cpu, e_torch) = (rel_l2(&got.data, &cpu.data), rel_l2(&got.data, &case.expected));
        println!("{:<40} {:<15} vs cpu {e_cpu:.2e}  vs torch {e_torch:.2e}", case.name, case.guidance.kind);
        assert!(e_cpu <= tol, "{}: vs cpu {e_cpu:.3e}", case.name);
        assert!(e_torch <= tol, "{}: vs torch {e_torch:.3e}", case.name);
        worst = worst.max(e_cpu).max(e_torch);
    }
    worst
}

/// GR00T-N1.5/N1.6/N1.7: every golden case (f32, bf16 and LeRobot checkpoints; masks, CFG with its
/// own masks, WNG with future tokens) on the GPU, against the CPU and the upstream PyTorch heads.
#[test]
fn every_variant_case_matches_cpu_and_pytorch() {
    for v in ["n1_5", "n1_6", "n1_7"] {
        let worst =
            golden_on_gpu_in(variant_cases(v, "cases"), &|m| variant_fixtures(v).join(m), TOL_VARIANTS);
        println!("{v}: worst rel L2 on the GPU {worst:.2e}");
    }
}

/// Heads of every variant's structure at odd widths (C ≠ D, VL self-attention with other heads,
/// future tokens, another alternation period, stacked state history), with padding masks and CFG's
/// own masks: GPU against CPU.
#[test]
fn random_variant_heads_match_cpu() {
    use acg::models::gr00t::{Variant, VlSelfAttentionConfig};
    use GuidanceKind::*;
    let base = odd_config();
    let n1_5 = HeadConfig {
        variant: Variant::N1_5,
        num_future_tokens: 3,
        use_vlln: true,
        vl_self_attention: Some(VlSelfAttentionConfig {
            num_layers: 2,
            num_attention_heads: 5,
            attention_head_dim: 6,
        }),
        ..base.clone()
    };
    let n1_6 = HeadConfig {
        variant: Variant::N1_6,
        use_vlln: true,
        attend_text_every_n_blocks: Some(3),
        mask_token: true,
        dit: acg::models::gr00t::DitConfig { num_layers: 14, ..base.dit.clone() },
        ..base.clone()
    };
    let n1_7 = HeadConfig {
        variant: Variant::N1_7,
        state_history_length: 2,
        vl_self_attention: Some(VlSelfAttentionConfig {
            num_layers: 1,
            num_attention_heads: 2,
            attention_head_dim: 15,
        }),
        ..n1_6.clone()
    };
    let n1_7 = HeadConfig { mask_token: false, attend_text_every_n_blocks: Some(2), ..n1_7 };
    let Some(_) = gpu() else { return };
    for cfg in [n1_5, n1_6, n1_7] {
        cfg.validate().unwrap();
        let e = 2;
        let mut gp = Policy::new(gpu().unwrap(), random_weights(&cfg, e, 5)).unwrap();
        let mut cp = Policy::new(CpuBackend::new(), random_weights(&cfg, e, 5)).unwrap();
        let blocks = cfg.default_acg_blocks();
        let runs: [(GuidanceKind, f32, usize, usize); 5] = [
            (Vanilla, 1.0, 1, 9),
            (Acg, 3.0, 3, 13),
            (Incoherent, 1.0, 2, 13),
            (Cfg, 2.0, 2, 11),
            (Wng, 2.0, 2, 9),
        ];
        for (i, (kind, scale, batch, s)) in runs.into_iter().enumerate() {
            let mut obs = random_observation(&cfg, e, batch, s, 30 + i as u64);
            if cfg.uses_masks() {
                // Pad the first item's last two tokens (text tokens of the synthetic layout).
                let m = obs.vl_attention_mask.as_mut().unwrap();
                m[s - 2..s].fill(false);
            }
            if kind == Cfg {
                let su = 5;
                let u = random_observation(&cfg, e, batch, su, 99);
                let (ua, ui) = (u.vl_attention_mask.clone(), u.image_mask.clone());
                obs = obs.with_uncond(u.vl_embeds, su).unwrap();
                if let (Some(a), Some(im)) = (ua, ui) {
                    obs = obs.with_mask("vl_attention_mask_uncond", a).unwrap();
                    obs = obs.with_mask("image_mask_uncond", im).unwrap();
                }
            }
            let opts = SampleOptions {
                steps: Some(3),
                guidance: Guidance { kind, sigma: 0.5, ..Guidance::acg(scale, blocks.clone()) },
                ..Default::default()
            };
            let noise = Noise::Seed(3 + i as u64);
            let got = gp.sample(&obs, &noise, &opts).unwrap();
            let want = cp.sample(&obs, &noise, &opts).unwrap();
            let err = rel_l2(&got.data, &want.data);
            println!("{} {kind:<12} B={batch} S={s}: rel L2 {err:.2e}", cfg.variant_name());
            assert!(err <= TOL, "{} {kind}: rel L2 {err:.3e}", cfg.variant_name());
        }
    }
}

/// The VLA experts' cases on lavapipe: ≤ 1e-3 asked (issue 12), the worst printed.
const TOL_VLA: f64 = 1e-3;

#[test]
fn every_smolvla_case_matches_cpu_and_lerobot() {
    golden_on_gpu_in(common::vla_cases("smolvla"), &|m| common::vla_dir("smolvla").join(m), TOL_VLA);
}

#[test]
fn every_pi0_case_matches_cpu_and_lerobot() {
    golden_on_gpu_in(common::vla_cases("pi0"), &|m| common::vla_dir("pi0").join(m), TOL_VLA);
}

#[test]
fn every_pi05_case_matches_cpu_and_lerobot() {
    golden_on_gpu_in(common::vla_cases("pi05"), &|m| common::vla_dir("pi05").join(m), TOL_VLA);
}

/// The VLM prefix (SigLIP, connector, text layers, each family's assembly) on the GPU against
/// LeRobot's prefix cache and actions (≤ 1e-3 on lavapipe, the bound; measured far below).
fn vlm_on_gpu(family: &str) {
    vlm_on_gpu_with(family, Precision::F32, TOL_VLA, TOL_VLA, &|_| true);
}

/// The cases `pick` selects, one GPU policy per checkpoint folder (its cases share it).
fn vlm_on_gpu_with(family: &str, precision: Precision, tol: f64, tol_acg: f64, pick: &dyn Fn(&str) -> bool) {
    let Some(g) = gpu_with(precision) else { return };
    let gpu = || gpu_with(precision);
    let mut g = Some(g);
    let mut policies: HashMap<std::path::PathBuf, Policy<GpuBackend>> = HashMap::new();
    // LeRobot's bf16 run of a pretrained VLM is tests/vlm.rs' (a bf16-rounding bound).
    for case in common::vlm_cases(family).into_iter().filter(|c| pick(&c.name) && !c.reference_bf16) {
        let p = policies.entry(case.folder.clone()).or_insert_with(|| {
            let ck = acg::checkpoint::Checkpoint::open(&case.folder).unwrap();
            let vlm = acg::vlm::VlmCheckpoint::open(&case.folder, &ck.model, None).unwrap().load().unwrap();
            let be = g.take().unwrap_or_else(|| gpu().expect("gpu"));
            let mut p = Policy::new(be, ck.load().unwrap()).unwrap();
            p.attach_vlm(vlm).unwrap();
            p
        });
        let obs = p.prefix_observation(&case.inputs()).unwrap();
        let prefix = obs.prefix.as_ref().unwrap();
        assert_eq!(prefix.mask, case.mask, "{family}/{}: prefix mask", case.name);
        let (kr, km) = common::kv_errors(&prefix.keys, &case.keys, case.shape, &case.mask);
        let (vr, vm) = common::kv_errors(&prefix.values, &case.values, case.shape, &case.mask);
        let noise = Noise::Given(case.noise.clone());
        let steps = Some(case.steps);
        let van = p
            .sample(
                &obs,
                &noise,
                &SampleOptions { steps, guidance: Guidance::vanilla(), ..Default::default() },
            )
            .unwrap();
        let acg = Guidance::acg(case.acg_scale, case.acg_blocks.clone());
        let acg =
            p.sample(&obs, &noise, &SampleOptions { steps, guidance: acg, ..Default::default() }).unwrap();
        let (ev, ea) = (rel_l2(&van.data, &case.actions), rel_l2(&acg.data, &case.actions_acg));
        println!(
            "{family}/{}: K/V rel L2 {:.2e} (max abs {:.2e}), vanilla {ev:.2e}, ACG {ea:.2e}",
            case.name,
            kr.max(vr),
            km.max(vm)
        );
        assert!(kr.max(vr) <= tol, "{family}/{}: K/V rel L2 {:.3e}", case.name, kr.max(vr));
        assert!(ev <= tol && ea <= tol_acg, "{family}/{}: actions {ev:.3e} / {ea:.3e}", case.name);
    }
}

/// f16 weights on the GPU (f32 accumulation, activations and cache): the whole prefix + expert
/// against LeRobot's f32, within the f16 bound of the heads (ACG, which amplifies differences, 2×).
#[test]
fn vlm_prefix_with_f16_weights_stays_close_to_lerobot() {
    for family in ["smolvla", "pi0", "pi05"] {
        vlm_on_gpu_with(family, Precision::F16, TOL_F16, 2.0 * TOL_F16, &|name| name == "b2");
    }
}

#[test]
fn smolvla_vlm_prefix_matches_lerobot() {
    vlm_on_gpu("smolvla");
}

#[test]
fn pi0_vlm_prefix_matches_lerobot() {
    vlm_on_gpu("pi0");
}

#[test]
fn pi05_vlm_prefix_matches_lerobot() {
    vlm_on_gpu("pi05");
}

#[test]
fn every_golden_case_matches_cpu_and_pytorch() {
    golden_on_gpu(cases());
}

#[test]
fn every_baseline_case_matches_cpu_and_pytorch() {
    golden_on_gpu(baseline_cases());
}

#[test]
fn every_prior_case_matches_cpu_and_pytorch() {
    golden_on_gpu(prior_cases());
}

/// A head whose widths are not multiples of 4 (the matmul's scalar path) and whose heads are odd.
fn odd_config() -> HeadConfig {
    let mut c = HeadConfig::tiny();
    c.action_dim = 7;
    c.max_state_dim = 9;
    c.hidden_size = 22;
    c.dit.output_dim = 22;
    c.input_embedding_dim = 36;
    c.dit.num_attention_heads = 3;
    c.dit.attention_head_dim = 12;
    c.dit.cross_attention_dim = 30;
    c.dit.num_layers = 6;
    c.action_horizon = 10;
    c
}

/// (guidance, scale, blocks, batch, steps, VL tokens)
type Run = (GuidanceKind, f32, Vec<usize>, usize, usize, usize);

fn compare_random(cfg: &HeadConfig, precision: Precision, tol: f64, runs: &[Run]) {
    let Some(be) = gpu_with(precision) else {
        return;
    };
    let e = 3;
    let mut gp = Policy::new(be, random_weights(cfg, e, 42)).unwrap();
    let mut cp = Policy::new(CpuBackend::new(), random_weights(cfg, e, 42)).unwrap();
    for (i, (kind, scale, blocks, batch, steps, vl)) in runs.iter().enumerate() {
        let obs = random_observation(cfg, e, *batch, *vl, 100 + i as u64);
        let opts = SampleOptions {
            steps: Some(*steps),
            // Struct update keeps this independent of the guidance's other parameters.
            guidance: Guidance { kind: *kind, ..Guidance::acg(*scale, blocks.clone()) },
            ..Default::default()
        };
        let noise = Noise::Seed(7 + i as u64);
        let got = gp.sample(&obs, &noise, &opts).unwrap();
        let want = cp.sample(&obs, &noise, &opts).unwrap();
        let err = rel_l2(&got.data, &want.data);
        println!(
            "{kind:<14} s={scale} {blocks:?} B={batch} N={steps} S={vl} ({precision}): rel L2 {err:.2e}"
        );
        assert!(err <= tol, "run {i} {kind}: rel L2 {err:.3e} > {tol:e}");
    }
}

fn tiny_runs() -> Vec<Run> {
    use GuidanceKind::*;
    vec![
        (Vanilla, 1.0, vec![], 1, 4, 1),
        (Acg, 3.0, vec![7, 9, 11], 1, 4, 7),
        (Acg, 1.5, vec![1, 5, 13], 3, 4, 7),
        (Acg, 5.0, vec![15], 1, 16, 100),
        (Incoherent, 1.0, vec![3, 7], 3, 4, 1),
        (AcgSequential, 3.0, vec![7, 9, 11], 3, 4, 7),
        (Vanilla, 1.0, vec![], 3, 16, 7),
        // The same shapes again: reuses every cached buffer.
        (Acg, 3.0, vec![7, 9, 11], 1, 4, 7),
    ]
}

#[test]
fn random_tiny_heads_match_cpu() {
    compare_random(&HeadConfig::tiny(), Precision::F32, TOL, &tiny_runs());
}

#[test]
fn random_odd_heads_match_cpu() {
    use GuidanceKind::*;
    let runs: Vec<Run> = vec![
        (Vanilla, 1.0, vec![], 1, 4, 1),
        (Acg, 3.0, vec![1, 3], 3, 4, 7),
        (AcgSequential, 2.0, vec![5], 3, 4, 100),
        (Incoherent, 1.0, vec![1], 1, 4, 7),
    ];
    compare_random(&odd_config(), Precision::F32, TOL, &runs);
}

#[test]
fn f16_weights_stay_close_to_cpu() {
    if gpu().is_none() {
        return;
    }
    match GpuBackend::new(&GpuOptions { precision: Precision::F16, ..Default::default() }) {
        Err(acg::Error::Unsupported(e)) => {
            eprintln!("\n**** SKIPPED: f16 weights unsupported here ({e}) ****\n");
        }
        Err(e) => panic!("f16 backend: {e}"),
        Ok(_) => {
            let mut runs = tiny_runs();
            runs.truncate(4);
            compare_random(&HeadConfig::tiny(), Precision::F16, TOL_F16, &runs);
            compare_random(&odd_config(), Precision::F16, TOL_F16, &runs[..1]);
        }
    }
}

#[test]
fn steady_state_chunks_allocate_nothing() {
    let Some(be) = gpu() else { return };
    let cfg = HeadConfig::tiny();
    let mut p = Policy::new(be, random_weights(&cfg, 2, 1)).unwrap();
    let obs = random_observation(&cfg, 2, 2, 5, 3);
    let opts =
        SampleOptions { steps: Some(4), guidance: Guidance::acg(3.0, vec![7, 9]), ..Default::default() };
    let first = p.sample(&obs, &Noise::Seed(1), &opts).unwrap();
    let counts = p.backend().resource_counts();
    let again = p.sample(&obs, &Noise::Seed(1), &opts).unwrap();
    assert_eq!(p.backend().resource_counts(), counts, "a repeated chunk created resources");
    assert_eq!(first, again, "same inputs, same actions");
}

#[test]
fn unknown_adapter_name_is_a_clear_error() {
    let Some(g) = gpu() else { return };
    println!("adapter: {}", g.adapter_summary());
    let err =
        GpuBackend::new(&GpuOptions { adapter: Some("no-such-adapter-xyz".into()), ..Default::default() })
            .err()
            .expect("no adapter has that name");
    assert!(matches!(err, acg::Error::Gpu(_)), "{err}");
    assert!(err.to_string().contains("no-such-adapter-xyz"), "{err}");
}

#[test]
fn add_rows_mix_rows_and_offset_attention_match_cpu() {
    let Some(mut g) = gpu() else { return };
    for (rows, cols) in [(1, 3), (9, 37)] {
        same_on_both(&format!("add_rows {rows}×{cols}"), &mut g, 0.0, |be| {
            let src = filled(be, rows + 2, cols, 31)?;
            let dst = filled(be, rows + 1, cols, 32)?;
            be.add_rows(src, 2, dst, 1, rows);
            be.read(dst, rows + 1)
        });
    }
    let strided: Vec<usize> = (0..70).map(|i| i * 5).collect();
    for (n, cols, starts) in [(1, 4, vec![0, 3]), (16, 13, vec![0, 16, 40]), (5, 8, strided)] {
        let total = starts.iter().max().unwrap() + n;
        same_on_both(&format!("mix_rows n={n} cols={cols} starts={}", starts.len()), &mut g, 1e-6, |be| {
            let x = filled(be, total, cols, 33)?;
            let m = filled(be, n, n, 34)?;
            let out = filled(be, total, cols, 35)?;
            be.mix_rows(x, m, &starts, out);
            be.read(out, total)
        });
    }
    // Query rows from an offset (CFG's second K/V set), with full and identity sequences.
    let (heads, head_dim, q_len, n_seq, kv_len, r0) = (2, 12, 5, 3, 9, 4);
    let d = heads * head_dim;
    for identity_from in [n_seq, 1, 0] {
        let spec =
            AttnSpec { q_row0: r0, ..attn_spec(n_seq, q_len, n_seq, kv_len, heads, head_dim, identity_from) };
        let rows = r0 + n_seq * q_len.max(kv_len);
        same_on_both(&format!("attention q_row0={r0} identity_from={identity_from}"), &mut g, TOL, |be| {
            let q = filled(be, rows, d, 41)?;
            let k = filled(be, rows, d, 42)?;
            let v = filled(be, rows, d, 43)?;
            let o = filled(be, rows, d, 44)?;
            be.attention(q, k, v, o, &spec);
            be.read(o, rows)
        });
    }
}

#[test]
fn oversized_tensors_are_errors_not_panics() {
    let Some(mut g) = gpu() else { return };
    let err = g.tensor(1 << 20, 1 << 12).expect_err("16 GiB tensor");
    assert!(matches!(err, acg::Error::Gpu(_)), "{err}");
    // The backend stays usable after a refused allocation.
    let t = g.tensor(2, 3).unwrap();
    g.write(t, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
    assert_eq!(g.read(t, 2).unwrap(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
}

#[test]
fn recorded_validation_errors_surface_at_read() {
    let Some(mut g) = gpu() else { return };
    let a = g.tensor(4, 8).unwrap();
    let b = g.tensor(2, 8).unwrap();
    // Rows past the end of `b`: wgpu rejects the copy when the chunk is encoded.
    g.copy_rows(a, 0, b, 1, 4);
    let err = g.read(b, 2).expect_err("out-of-bounds copy");
    assert!(matches!(err, acg::Error::Gpu(_)), "{err}");
    println!("surfaced: {err}");
    // Later calls keep failing instead of computing on a broken state.
    assert!(g.read(a, 1).is_err());
}

#[test]
fn a_lost_device_gives_errors_not_panics() {
    let Some(be) = gpu() else { return };
    let cfg = HeadConfig::tiny();
    let mut p = Policy::new(be, random_weights(&cfg, 2, 1)).unwrap();
    let obs = random_observation(&cfg, 2, 1, 3, 3);
    let opts = SampleOptions { steps: Some(2), ..Default::default() };
    p.sample(&obs, &Noise::Seed(1), &opts).unwrap();
    p.backend().simulate_device_loss();
    let err = p.sample(&obs, &Noise::Seed(1), &opts).expect_err("sampling on a lost device");
    assert!(matches!(err, acg::Error::Gpu(_)), "{err}");
    println!("surfaced: {err}");
}

#[test]
fn norms_match_cpu() {
    let Some(mut g) = gpu() else { return };
    for (rows, cols) in [(1, 1), (3, 37), (2, 300), (2, 2048)] {
        // (what, kind, scale: 0 none / 1 w / 2 1 + w, bias, modulated)
        let variants = [
            ("layer affine (vlln)", NormKind::Layer, 1, true, false),
            ("layer, modulated, weight and bias", NormKind::Layer, 2, true, true),
            ("rms weight (Llama)", NormKind::Rms, 1, false, false),
            ("rms 1+weight (Gemma)", NormKind::Rms, 2, false, false),
            ("rms modulated (adaRMS)", NormKind::Rms, 0, false, true),
            ("rms plain", NormKind::Rms, 0, false, false),
        ];
        for (what, kind, scale, bias, modulated) in variants {
            for in_place in [false, true] {
                let name = format!("norm {what} {rows}×{cols} in_place={in_place}");
                same_on_both(&name, &mut g, TOL, |be| {
                    let x = be.tensor(rows + 1, cols)?;
                    let data: Vec<f32> = vals(80, (rows + 1) * cols).iter().map(|v| 3.0 + 2.0 * v).collect();
                    be.write(x, &data)?;
                    let table = filled(be, 3, 4 * cols + 1, 81)?;
                    let at = |col| TableRow { table, row: 1, col };
                    let n = Norm {
                        kind,
                        eps: 1e-6,
                        scale: match scale {
                            0 => NormScale::None,
                            1 => NormScale::Weight(at(1)),
                            _ => NormScale::OnePlusWeight(at(1)),
                        },
                        bias: bias.then_some(at(cols + 1)),
                        modulation: modulated.then_some(Modulation {
                            table,
                            row: 2,
                            scale_col: 2 * cols + 1,
                            shift_col: 3 * cols + 1,
                        }),
                    };
                    let out = if in_place { x } else { filled(be, rows + 1, cols, 82)? };
                    be.norm(x, rows, &n, out);
                    be.read(out, rows + 1)
                });
            }
        }
    }
}

#[test]
fn rope_matches_cpu() {
    let Some(mut g) = gpu() else { return };
    // (rows, heads, head_dim, cols, row0, table rows)
    for (rows, heads, d, cols, row0, trows) in
        [(5, 3, 10, 35, 2, 4), (20, 15, 64, 960, 0, 10), (3, 1, 256, 256, 1, 1), (7, 8, 2, 17, 0, 7)]
    {
        same_on_both(
            &format!("rope {rows} rows × {heads} heads × {d} (cols {cols}, row0 {row0})"),
            &mut g,
            1e-6,
            |be| {
                let x = filled(be, row0 + rows + 1, cols, 83)?;
                let half = d / 2;
                let mut table = Vec::new();
                for r in 0..trows {
                    let a: Vec<f32> = (0..half)
                        .map(|i| (r * 7 + 1) as f32 / 10_000f32.powf(2.0 * i as f32 / d as f32))
                        .collect();
                    table.extend(a.iter().map(|a| a.cos()));
                    table.extend(a.iter().map(|a| a.sin()));
                }
                let t = be.tensor(trows, d)?;
                be.write(t, &table)?;
                be.rope(x, row0, rows, heads, t);
                be.read(x, row0 + rows + 1)
            },
        );
    }
}

#[test]
fn gated_ops_match_cpu() {
    let Some(mut g) = gpu() else { return };
    for (rows, f) in [(1, 1), (5, 13), (3, 1000)] {
        for act in ACTS {
            same_on_both(&format!("gated_activation {rows}×{f} {act:?}"), &mut g, 1e-6, |be| {
                let x = be.tensor(rows, 2 * f)?;
                // Large magnitudes: tanh/exp must neither overflow nor turn into NaN.
                let data: Vec<f32> = vals(84, rows * 2 * f).iter().map(|v| v * 60.0).collect();
                be.write(x, &data)?;
                let out = filled(be, rows + 1, f, 85)?;
                be.gated_activation(x, rows, act, out);
                be.read(out, rows + 1)
            });
        }
        same_on_both(&format!("gated_residual {rows}×{f}"), &mut g, 1e-6, |be| {
            let y = filled(be, rows, f, 86)?;
            let dst = filled(be, rows + 1, f, 87)?;
            let table = filled(be, 2, 3 * f + 2, 88)?;
            be.gated_residual(y, dst, rows, TableRow { table, row: 1, col: 2 * f + 1 });
            be.read(dst, rows + 1)
        });
    }
}

#[test]
fn scale_and_pixel_shuffle_match_cpu() {
    let Some(mut g) = gpu() else { return };
    for (rows, cols) in [(1, 1), (7, 13), (300, 96)] {
        for in_place in [false, true] {
            same_on_both(&format!("scale {rows}×{cols} in place {in_place}"), &mut g, 0.0, |be| {
                let x = filled(be, rows + 1, cols, 90)?;
                let out = if in_place { x } else { filled(be, rows + 1, cols, 91)? };
                be.scale(x, rows, 30.983867, out);
                be.read(out, rows + 1)
            });
        }
    }
    // SmolVLM2's shape (32 × 32 grids of 768 by 4) at fewer channels, and odd ones.
    for (images, side, f, c) in [(3, 32, 4, 12), (2, 6, 3, 5), (1, 4, 1, 7), (2, 8, 2, 1)] {
        same_on_both(&format!("pixel_shuffle {images}×{side}² by {f}, C {c}"), &mut g, 0.0, |be| {
            let x = filled(be, images * side * side, c, 92)?;
            let s = side / f;
            let out = filled(be, images * s * s + 1, f * f * c, 93)?;
            be.pixel_shuffle(x, images, side, f, out);
            be.read(out, images * s * s + 1)
        });
    }
}

/// A generalised attention case: the spec (masks and own part filled in by `run_attention`),
/// extra columns on every tensor's rows, whether there is an own part, and the masks' values.
struct AttnCase {
    spec: AttnSpec,
    extra: usize,
    own: bool,
    key_mask: Option<Vec<f32>>,
    own_mask: Option<Vec<f32>>,
}

fn run_attention(be: &mut dyn Backend, c: &AttnCase) -> acg::Result<Vec<f32>> {
    let s = c.spec;
    let (qc, kc) = (s.heads * s.head_dim + c.extra, s.kv_heads * s.head_dim + c.extra);
    let rows = s.q_row0 + s.n_seq * s.q_len + 1;
    let kv_rows = (s.n_kv_seq * s.kv_len).max(rows);
    let q = filled(be, rows, qc, 90)?;
    let k = filled(be, kv_rows, kc, 91)?;
    let v = filled(be, kv_rows, kc, 92)?;
    let out = filled(be, rows, qc, 93)?;
    let own = match c.own {
        true => Some(OwnKv {
            k: filled(be, rows, kc + 1, 94)?,
            v: filled(be, rows, kc + 1, 95)?,
            mask: match &c.own_mask {
                Some(m) => {
                    let t = be.tensor(s.q_len, s.q_len)?;
                    be.write(t, m)?;
                    Some(t)
                }
                None => None,
            },
        }),
        false => None,
    };
    let key_mask = match &c.key_mask {
        Some(m) => {
            let t = be.tensor(s.n_kv_seq, s.kv_len)?;
            be.write(t, m)?;
            Some(t)
        }
        None => None,
    };
    be.attention(q, k, v, out, &AttnSpec { own, key_mask, ..s });
    be.read(out, rows)
}

/// 0/1 values with about `keep` of them 1.
fn mask01(seed: u64, n: usize, keep: f32) -> Vec<f32> {
    vals(seed, n).iter().map(|&x| if (x + 1.0) / 2.0 < keep { 1.0 } else { 0.0 }).collect()
}

fn causal(n: usize) -> Vec<f32> {
    (0..n * n).map(|x| if x % n <= x / n { 1.0 } else { 0.0 }).collect()
}

/// π0's suffix mask: the state row (0) sees only itself, the action rows see every row.
fn block_causal(n: usize) -> Vec<f32> {
    (0..n * n).map(|x| if x / n > 0 || x % n == 0 { 1.0 } else { 0.0 }).collect()
}

#[test]
fn generalised_attention_matches_cpu() {
    let Some(mut g) = gpu() else { return };
    let spec = AttnSpec::new;
    // A padded prefix: the last quarter of each K/V sequence masked, and sequence 1 with a hole.
    let padded = |n_kv: usize, kv: usize| -> Vec<f32> {
        let mut m: Vec<f32> = (0..n_kv * kv).map(|x| if x % kv < kv * 3 / 4 { 1.0 } else { 0.0 }).collect();
        if n_kv > 1 {
            m[kv + 1] = 0.0;
        }
        m
    };
    let cases = vec![
        (
            "GQA 6/2, key mask",
            AttnCase {
                spec: AttnSpec { kv_heads: 2, q_row0: 3, ..spec(3, 5, 2, 11, 6, 12) },
                extra: 0,
                own: false,
                key_mask: Some(mask01(96, 22, 0.6)),
                own_mask: None,
            },
        ),
        (
            "SmolVLA-like: GQA 15/5, hd 64, prefix mask + causal own part",
            AttnCase {
                spec: AttnSpec { kv_heads: 5, ..spec(2, 10, 2, 37, 15, 64) },
                extra: 0,
                own: true,
                key_mask: Some(padded(2, 37)),
                own_mask: Some(causal(10)),
            },
        ),
        (
            "π0-like: MQA, hd 256, 300-key prefix, block-causal, identity from row 1",
            AttnCase {
                spec: AttnSpec {
                    kv_heads: 1,
                    identity_from: 1,
                    identity_row0: 1,
                    ..spec(2, 6, 1, 300, 8, 256)
                },
                extra: 0,
                own: true,
                key_mask: Some(padded(1, 300)),
                own_mask: Some(block_causal(6)),
            },
        ),
        (
            "π0.5-like: MQA, hd 256, own part unmasked, identity stream",
            AttnCase {
                spec: AttnSpec { kv_heads: 1, identity_from: 1, ..spec(2, 5, 1, 140, 4, 256) },
                extra: 0,
                own: true,
                key_mask: None,
                own_mask: None,
            },
        ),
        (
            "scalar path: hd 7, odd strides, GQA 4/2",
            AttnCase {
                spec: AttnSpec { kv_heads: 2, ..spec(3, 4, 3, 9, 4, 7) },
                extra: 3,
                own: true,
                key_mask: Some(mask01(97, 27, 0.5)),
                own_mask: Some(causal(4)),
            },
        ),
        (
            "scalar path: hd 130 (largest variant)",
            AttnCase {
                spec: AttnSpec { kv_heads: 1, ..spec(1, 3, 1, 20, 2, 130) },
                extra: 0,
                own: false,
                key_mask: None,
                own_mask: None,
            },
        ),
        (
            "hd 100 (middle variant), strides + 1",
            AttnCase {
                spec: spec(2, 4, 1, 50, 3, 100),
                extra: 1,
                own: false,
                key_mask: None,
                own_mask: None,
            },
        ),
        (
            "own part only (kv_len 0), causal",
            AttnCase {
                spec: AttnSpec { kv_heads: 1, ..spec(3, 7, 1, 0, 2, 16) },
                extra: 0,
                own: true,
                key_mask: None,
                own_mask: Some(causal(7)),
            },
        ),
        (
            "fully masked K/V sequence: zeros",
            AttnCase {
                spec: spec(2, 3, 2, 5, 2, 8),
                extra: 0,
                own: false,
                key_mask: Some([vec![0.0; 5], vec![0.0, 0.0, 1.0, 0.0, 0.0]].concat()),
                own_mask: None,
            },
        ),
        (
            "identity rows under GQA from q_row0 = 2 (kernel path)",
            AttnCase {
                spec: AttnSpec {
                    kv_heads: 2,
                    identity_from: 1,
                    identity_row0: 2,
                    q_row0: 2,
                    ..spec(3, 5, 3, 6, 4, 8)
                },
                extra: 1,
                own: true,
                key_mask: Some(mask01(98, 18, 0.7)),
                own_mask: Some(block_causal(5)),
            },
        ),
        (
            "long prefix: 1100 keys, 100 query rows",
            AttnCase {
                spec: spec(1, 100, 1, 1100, 2, 16),
                extra: 0,
                own: false,
                key_mask: Some(padded(1, 1100)),
                own_mask: None,
            },
        ),
    ];
    for (what, c) in &cases {
        same_on_both(&format!("attention {what}"), &mut g, TOL, |be| run_attention(be, c));
    }
}

#[test]
fn invalid_op_calls_are_errors_not_panics() {
    let Some(mut g) = gpu() else { return };
    let q = g.tensor(4, 12).unwrap();
    let out = g.tensor(4, 12).unwrap();
    g.attention(q, q, q, out, &AttnSpec { kv_heads: 3, ..AttnSpec::new(1, 4, 1, 4, 4, 3) });
    let err = g.read(out, 4).expect_err("kv_heads must divide heads");
    // A failed op check is our bug (as on the CPU), not the device's: `Error::Internal`.
    assert!(matches!(err, acg::Error::Internal(_)) && err.to_string().contains("kv_heads 3"), "{err}");
}

/// A SmolVLA / π0 / π0.5 config of odd test sizes, parsed from JSON as a checkpoint's would be
/// (the side file — vlm_config.json or gemma_variants.json — in a temp folder).
fn expert_config(family: &str, chunk: usize, dir: &std::path::Path) -> acg::models::ModelConfig {
    let root = match family {
        "smolvla" => {
            let vlm = serde_json::json!({"text_config": {"hidden_size": 64, "num_attention_heads": 8,
                "num_key_value_heads": 2, "head_dim": 32, "num_hidden_layers": 6, "rms_norm_eps": 1e-5}});
            std::fs::write(dir.join("vlm_config.json"), vlm.to_string()).unwrap();
            serde_json::json!({"type": "smolvla", "chunk_size": chunk, "max_action_dim": 5, "num_steps": 3,
                "num_vlm_layers": 5, "vlm_model_name": "test/odd"})
        }
        _ => {
            let v = serde_json::json!({"variants": {
                "t_vlm": {"width": 40, "depth": 4, "mlp_dim": 48, "num_heads": 4, "num_kv_heads": 1, "head_dim": 32},
                "t_exp": {"width": 36, "depth": 4, "mlp_dim": 50, "num_heads": 4, "num_kv_heads": 1, "head_dim": 32}}});
            std::fs::write(dir.join("gemma_variants.json"), v.to_string()).unwrap();
            serde_json::json!({"type": family, "chunk_size": chunk, "max_action_dim": 5, "max_state_dim": 7,
                "num_inference_steps": 3, "paligemma_variant": "t_vlm", "action_expert_variant": "t_exp"})
        }
    };
    acg::models::ModelConfig::from_json_in(&root, Some(dir)).unwrap()
}

/// Random experts of each family on the GPU against the CPU, every guidance kind (ACG and its
/// sequential schedule, incoherent, CFG over a shorter unconditional prefix, WNG, both
/// smoothings, ensemble, Self-GAD), padded prefixes of B = 2 and 3 items; the larger prefix takes
/// the CPU's matrix-product attention path.
#[test]
fn random_experts_match_cpu() {
    use acg::synthetic::{random_expert_weights, random_prefix_observation};
    use acg::Prior;
    use GuidanceKind::*;
    let Some(be) = gpu() else { return };
    let mut be = Some(be);
    for (family, chunk, prefix, batch) in [("smolvla", 30, 300, 2), ("pi0", 25, 300, 2), ("pi05", 9, 13, 3)] {
        let dir = tempfile::tempdir().unwrap();
        let cfg = expert_config(family, chunk, dir.path());
        let arch = cfg.expert_arch().unwrap().clone();
        let g = be.take().unwrap_or_else(|| gpu().expect("gpu"));
        let mut gp = Policy::new(g, random_expert_weights(&cfg, 5)).unwrap();
        let mut cp = Policy::new(CpuBackend::new(), random_expert_weights(&cfg, 5)).unwrap();
        let mut obs = random_prefix_observation(&arch, batch, prefix, 17);
        // Padding: item 0 loses its last tokens, item 1 a hole in the middle.
        let p = obs.prefix.as_mut().unwrap();
        for t in prefix - 4..prefix {
            p.mask[t] = false;
        }
        for t in 2..5 {
            p.mask[prefix + t] = false;
        }
        let u = random_prefix_observation(&arch, batch, prefix / 2 + 1, 18).prefix.unwrap();
        let shape = u.shape();
        let obs = obs.with_prefix_uncond(u.keys, u.values, shape, u.mask).unwrap();
        let info = gp.info().clone();
        let blocks = info.default_acg_blocks.clone();
        let prior = Prior::new(
            (0..batch * info.horizon * info.action_dim).map(|i| (i % 7) as f32 * 0.1).collect(),
            info.horizon,
        );
        let runs: Vec<(GuidanceKind, Vec<usize>, Option<Prior>)> = vec![
            (Vanilla, vec![], None),
            (Acg, blocks.clone(), None),
            (AcgSequential, blocks.clone(), None),
            (Incoherent, vec![arch.self_attention_layers()[0]], None),
            (Cfg, vec![], None),
            (Wng, vec![1, 3], None),
            (SmoothAction, vec![], None),
            (SmoothFeature, vec![0, 2], None),
            (Ensemble, vec![], None),
            (Acg, blocks.clone(), Some(prior)),
        ];
        for (i, (kind, blocks, prior)) in runs.into_iter().enumerate() {
            let guidance =
                Guidance { kind, blocks: blocks.clone(), sigma: 0.8, n: 2, ..Guidance::acg(2.5, vec![]) };
            let opts = SampleOptions { steps: Some(3), guidance, prior, ..Default::default() };
            let noise = Noise::Seed(40 + i as u64);
            let got = gp.sample(&obs, &noise, &opts).unwrap();
            let want = cp.sample(&obs, &noise, &opts).unwrap();
            let err = rel_l2(&got.data, &want.data);
            println!("{family:<8} {kind:<15} {blocks:?} prior={}: rel L2 {err:.2e}", opts.prior.is_some());
            assert!(err <= TOL, "{family} {kind}: rel L2 {err:.3e} > {TOL:e}");
        }
    }
}
