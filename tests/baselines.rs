//! The paper's baselines: identities that must hold exactly, and (when the fixtures exist) golden
//! values from PyTorch + scipy (`tools/make_baseline_fixtures.py`).

mod common;

use acg::{Guidance, GuidanceKind, Noise, Policy, SampleOptions};
use std::collections::HashMap;

use common::{baseline_cases, model_dir, rel_l2};

#[test]
fn every_baseline_case_matches_pytorch_and_scipy() {
    let mut policies: HashMap<String, Policy> = HashMap::new();
    let all = baseline_cases();
    let kinds: std::collections::BTreeSet<&str> = all.iter().map(|c| c.guidance.kind.name()).collect();
    assert_eq!(kinds.len(), 5, "fixtures cover {kinds:?}");
    for case in &all {
        let p = policies
            .entry(case.model.clone())
            .or_insert_with(|| Policy::load(&model_dir(&case.model)).unwrap());
        let got = p.sample(&case.obs, &Noise::Given(case.noise.clone()), &case.options()).unwrap();
        let err = rel_l2(&got.data, &case.expected);
        println!("{:<40} {:<15} rel L2 {err:.2e}", case.name, case.guidance.kind);
        assert!(err <= 1e-4, "{}: relative L2 {err:.3e}", case.name);
    }
}

fn policy() -> Policy {
    Policy::load(&model_dir("f32")).unwrap()
}

fn opts(g: Guidance) -> SampleOptions {
    SampleOptions { steps: Some(6), guidance: g, ..Default::default() }
}

fn obs() -> acg::Observation<'static> {
    acg::Observation::from_file(&common::fixtures().join("obs_b2.safetensors")).unwrap()
}

#[test]
fn degenerate_parameters_reduce_to_vanilla() {
    let mut p = policy();
    let o = obs();
    let n = Noise::Seed(4);
    let vanilla = p.sample(&o, &n, &opts(Guidance::vanilla())).unwrap();
    let cases = [
        Guidance { sigma: 0.0, ..Guidance::new(GuidanceKind::Wng) },
        Guidance { sigma: 0.0, ..Guidance::new(GuidanceKind::SmoothAction) },
        Guidance { sigma: 0.0, ..Guidance::new(GuidanceKind::SmoothFeature) },
        Guidance { n: 1, ..Guidance::new(GuidanceKind::Ensemble) },
    ];
    for g in cases {
        let got = p.sample(&o, &n, &opts(g.clone())).unwrap();
        assert!(rel_l2(&got.data, &vanilla.data) < 1e-6, "{:?}", g.kind);
    }
    // CFG whose unconditional tokens are the conditional ones.
    let o2 = o.clone().with_uncond(o.vl_embeds.clone(), o.vl_tokens).unwrap();
    let got = p.sample(&o2, &n, &opts(Guidance::new(GuidanceKind::Cfg))).unwrap();
    let err = rel_l2(&got.data, &vanilla.data);
    assert!(err < 1e-6, "cfg with uncond = cond: {err:e}");
}

#[test]
fn baselines_change_the_actions() {
    let mut p = policy();
    let o = obs();
    let o_u = o.clone().with_uncond(vec![0.5; 2 * 3 * 64], 3).unwrap();
    let n = Noise::Seed(4);
    let vanilla = p.sample(&o, &n, &opts(Guidance::vanilla())).unwrap();
    for kind in
        [GuidanceKind::Wng, GuidanceKind::SmoothAction, GuidanceKind::SmoothFeature, GuidanceKind::Cfg]
    {
        let got = p.sample(&o_u, &n, &opts(Guidance::new(kind))).unwrap();
        assert!(rel_l2(&got.data, &vanilla.data) > 1e-3, "{kind} changed nothing");
        assert!(got.data.iter().all(|x| x.is_finite()));
    }
}

#[test]
fn ensemble_is_the_mean_of_its_draws() {
    let mut p = policy();
    let o = obs();
    let draws: Vec<Vec<f32>> = (0..3).map(|d| acg::sampler::gaussian_noise(100 + d, 2 * 16 * 8)).collect();
    let mut mean = vec![0f32; 2 * 16 * 8];
    for d in &draws {
        let a = p.sample(&o, &Noise::Given(d.clone()), &opts(Guidance::vanilla())).unwrap();
        mean.iter_mut().zip(&a.data).for_each(|(m, x)| *m += x / 3.0);
    }
    let g = Guidance { n: 3, ..Guidance::new(GuidanceKind::Ensemble) };
    let got = p.sample(&o, &Noise::Given(draws.concat()), &opts(g.clone())).unwrap();
    assert!(rel_l2(&got.data, &mean) < 1e-6);
    let e = p.sample(&o, &Noise::Given(draws[0].clone()), &opts(g)).unwrap_err().to_string();
    assert!(e.contains("[n·B, T, A] = [6, 16, 8]"), "{e}");
}

#[test]
fn wng_noise_is_seeded() {
    let mut p = policy();
    let o = obs();
    let g = opts(Guidance::new(GuidanceKind::Wng));
    let a = p.sample(&o, &Noise::Seed(1), &g).unwrap();
    let b = p.sample(&o, &Noise::Seed(1), &g).unwrap();
    assert_eq!(a, b);
}

#[test]
fn cfg_without_unconditional_tokens_is_an_error() {
    let mut p = policy();
    let e = p.sample(&obs(), &Noise::Seed(0), &opts(Guidance::new(GuidanceKind::Cfg))).unwrap_err();
    assert!(e.to_string().contains("vl_embeds_uncond"), "{e}");
}

#[test]
fn gaussian_filter_matrix_rows_sum_to_one_and_reflect() {
    use acg::filter::gaussian_filter_matrix;
    for (n, sigma) in [(16, 1.0), (5, 2.5), (17, 0.7), (1, 3.0)] {
        let m = gaussian_filter_matrix(n, sigma);
        for i in 0..n {
            let s: f32 = m[i * n..(i + 1) * n].iter().sum();
            assert!((s - 1.0).abs() < 1e-5, "row {i} of n={n} σ={sigma} sums to {s}");
        }
    }
    // σ = 1, radius 4: the first output reads x[0] with weights w0 + w1' (reflection of index −1 → 0) …
    let m = gaussian_filter_matrix(16, 1.0);
    let w: Vec<f64> = (-4i32..=4).map(|x| (-0.5 * (x * x) as f64).exp()).collect();
    let tot: f64 = w.iter().sum();
    let expect0 = (w[4] + w[3]) / tot; // x[0] gets its own weight and that of index −1
    assert!((m[0] as f64 - expect0).abs() < 1e-6);
}

/// The filter matrix against scipy's `gaussian_filter1d` applied to unit vectors (fixture).
#[test]
fn gaussian_filter_matrix_matches_scipy() {
    let bytes = std::fs::read(common::fixtures().join("gaussian_filter.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let f = |name: &str| -> (Vec<f32>, Vec<usize>) {
        let v = st.tensor(name).unwrap();
        (
            v.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
            v.shape().to_vec(),
        )
    };
    let mut checked = 0;
    for name in st.names().into_iter().filter(|n| n.ends_with(".matrix")) {
        let stem = name.trim_end_matches(".matrix");
        let (m, shape) = f(name);
        let sigma = f(&format!("{stem}.sigma")).0[0];
        let ours = acg::filter::gaussian_filter_matrix(shape[0], sigma);
        for (a, b) in ours.iter().zip(&m) {
            assert!((a - b).abs() < 1e-6, "{stem}: {a} vs scipy {b}");
        }
        checked += 1;
    }
    assert!(checked >= 3);
}
