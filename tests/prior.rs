//! Self-GAD's prior term: identities that must hold exactly and the errors of bad priors (the
//! golden values from the PyTorch reference are in tests/golden.rs when the fixtures exist).

mod common;

use acg::{Guidance, Noise, Policy, Prior, SampleOptions};
use common::{model_dir, rel_l2};

fn obs() -> acg::Observation<'static> {
    acg::Observation::from_file(&common::fixtures().join("obs_b2.safetensors")).unwrap()
}

fn opts(g: Guidance, prior: Option<Prior>) -> SampleOptions {
    SampleOptions { steps: Some(6), guidance: g, prior, ..Default::default() }
}

#[test]
fn a_prior_with_zero_strength_changes_nothing() {
    let mut p = Policy::load(&model_dir("f32")).unwrap();
    let o = obs();
    let (t, a) = (p.info().horizon, p.info().action_dim);
    let prev: Vec<f32> = (0..2 * t * a).map(|i| (i as f32 * 0.37).sin()).collect();
    for g in [Guidance::vanilla(), Guidance::acg(3.0, vec![7, 9, 11])] {
        let plain = p.sample(&o, &Noise::Seed(3), &opts(g.clone(), None)).unwrap();
        let zero = Prior { beta: 0.0, ..Prior::new(prev.clone(), t) };
        let got = p.sample(&o, &Noise::Seed(3), &opts(g.clone(), Some(zero))).unwrap();
        assert_eq!(got, plain, "{:?}: β = 0 must be exactly the plain chunk", g.kind);
        let pulled =
            p.sample(&o, &Noise::Seed(3), &opts(g.clone(), Some(Prior::new(prev.clone(), t)))).unwrap();
        assert!(rel_l2(&pulled.data, &plain.data) > 1e-3, "{:?}: the default pull must matter", g.kind);
    }
}

#[test]
fn the_pull_moves_the_overlap_toward_the_prior_only() {
    // One Euler step from x0: x1 = x0 + dt·v(x0) − β·g(x0), and v(x0) does not see the prior, so
    // the pulled step differs from the plain one by exactly −β·g(x0): the overlap rows j < T − h move
    // toward prior[j + h] with weight 2·0.5^j/(T − h), later rows not at all.
    let mut p = Policy::load(&model_dir("f32")).unwrap();
    let o = obs();
    let (t, a) = (p.info().horizon, p.info().action_dim);
    let noise: Vec<f32> = acg::sampler::gaussian_noise(5, 2 * t * a);
    let prev: Vec<f32> = vec![10.0; 2 * t * a];
    let h = 4;
    let one = |prior: Option<Prior>, p: &mut Policy| {
        p.sample(
            &o,
            &Noise::Given(noise.clone()),
            &SampleOptions { steps: Some(1), guidance: Guidance::vanilla(), prior, ..Default::default() },
        )
        .unwrap()
    };
    let plain = one(None, &mut p);
    let beta = 0.5f32;
    let pulled = one(Some(Prior { actions: prev.clone(), offset: h, beta }), &mut p);
    for b in 0..2 {
        for j in 0..t {
            for k in 0..a {
                let i = (b * t + j) * a + k;
                let want = if j < t - h {
                    let c = 2.0 * 0.5f32.powi(j as i32) / (t - h) as f32;
                    plain.data[i] - beta * c * (noise[i] - prev[i])
                } else {
                    plain.data[i]
                };
                assert!(
                    (pulled.data[i] - want).abs() <= 1e-5 * want.abs().max(1.0),
                    "b {b} row {j} dim {k}: {} vs {want}",
                    pulled.data[i]
                );
            }
        }
    }
}

#[test]
fn bad_priors_are_clear_errors() {
    let mut p = Policy::load(&model_dir("f32")).unwrap();
    let o = obs();
    let (t, a) = (p.info().horizon, p.info().action_dim);
    let good = vec![0.0f32; 2 * t * a];
    let err = |prior: Prior, p: &mut Policy| {
        p.sample(&o, &Noise::Seed(0), &opts(Guidance::vanilla(), Some(prior))).unwrap_err().to_string()
    };
    let e = err(Prior::new(vec![0.0; t * a], t), &mut p);
    assert!(e.contains("prior holds") && e.contains(&format!("[2, {t}, {a}]")), "{e}");
    let mut nan = good.clone();
    nan[7] = f32::NAN;
    let e = err(Prior::new(nan, t), &mut p);
    assert!(e.contains("non-finite") && e.contains("index 7"), "{e}");
    let e = err(Prior { offset: t, ..Prior::new(good.clone(), t) }, &mut p);
    assert!(e.contains("0 ≤ h < T") && e.contains(&format!("h = {t}")), "{e}");
    for beta in [-1.0, f32::NAN, f32::INFINITY] {
        let e = err(Prior { beta, ..Prior::new(good.clone(), t) }, &mut p);
        assert!(e.contains("beta must be a finite non-negative"), "{e}");
    }
}
