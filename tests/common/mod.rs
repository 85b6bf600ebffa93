//! Shared helpers of the integration tests: the golden cases made by `tools/make_fixtures.py`.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use acg::{Guidance, GuidanceKind, Observation, SampleOptions};
use safetensors::SafeTensors;

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny")
}

pub fn model_dir(kind: &str) -> PathBuf {
    fixtures().join(kind)
}

/// A copy of a fixture checkpoint folder in a temp dir, for tests that edit or break it.
pub fn copy_fixture(kind: &str) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(model_dir(kind)).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), tmp.path().join(e.file_name())).unwrap();
    }
    tmp
}

pub struct Case {
    pub name: String,
    pub model: String,
    pub guidance: Guidance,
    pub steps: usize,
    pub obs: Observation,
    pub noise: Vec<f32>,
    pub expected: Vec<f32>,
    /// WNG's block-input noise, when the case fixes it.
    pub wng_noise: Option<Vec<f32>>,
    /// Self-GAD's prior, when the case has one.
    pub prior: Option<acg::Prior>,
}

fn f32s(st: &SafeTensors, name: &str) -> (Vec<f32>, Vec<usize>) {
    let v = st.tensor(name).unwrap_or_else(|_| panic!("fixture tensor {name}"));
    assert_eq!(v.dtype(), safetensors::Dtype::F32, "{name}");
    let d = v.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    (d, v.shape().to_vec())
}

/// The core golden cases (vanilla, acg, incoherent; every dtype).
pub fn cases() -> Vec<Case> {
    load_cases("cases")
}

/// The baselines' golden cases (cfg, wng, ensemble, smoothing).
pub fn baseline_cases() -> Vec<Case> {
    load_cases("baselines")
}

/// Self-GAD's golden cases (a prior with vanilla and ACG, other h and β).
pub fn prior_cases() -> Vec<Case> {
    load_cases("prior")
}

fn load_cases(stem: &str) -> Vec<Case> {
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join(format!("{stem}.json"))).unwrap())
            .unwrap();
    let bytes = std::fs::read(fixtures().join(format!("{stem}.safetensors"))).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    meta.as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let name = c["name"].as_str().unwrap().to_string();
            let kind: GuidanceKind = c["guidance"].as_str().unwrap().parse().unwrap();
            let blocks: Vec<usize> =
                c["blocks"].as_array().unwrap().iter().map(|b| b.as_u64().unwrap() as usize).collect();
            let guidance =
                Guidance { scale: c["scale"].as_f64().unwrap() as f32, blocks, ..Guidance::new(kind) };
            let (vl, vs) = f32s(&st, &format!("{name}.vl_embeds"));
            let (state, ss) = f32s(&st, &format!("{name}.state"));
            let ids_view = st.tensor(&format!("{name}.embodiment_id")).unwrap();
            let ids: Vec<i64> =
                ids_view.data().chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect();
            let mut obs = Observation::new(vl, [vs[0], vs[1], vs[2]], state, ss[1], ids).unwrap();
            if st.names().contains(&format!("{name}.vl_embeds_uncond").as_str()) {
                let (u, us) = f32s(&st, &format!("{name}.vl_embeds_uncond"));
                obs = obs.with_uncond(u, us[1]).unwrap();
            }
            let wng_noise = st
                .names()
                .contains(&format!("{name}.wng_noise").as_str())
                .then(|| f32s(&st, &format!("{name}.wng_noise")).0);
            let mut guidance = guidance;
            if let Some(x) = c.get("sigma").and_then(|x| x.as_f64()) {
                guidance.sigma = x as f32;
            }
            if let Some(x) = c.get("n").and_then(|x| x.as_u64()) {
                guidance.n = x as usize;
            }
            let prior = c.get("prior_offset").map(|h| acg::Prior {
                actions: f32s(&st, &format!("{name}.prior")).0,
                offset: h.as_u64().unwrap() as usize,
                beta: c["prior_beta"].as_f64().unwrap() as f32,
            });
            Case {
                model: c["model"].as_str().unwrap().to_string(),
                guidance,
                steps: c["steps"].as_u64().unwrap() as usize,
                obs,
                noise: f32s(&st, &format!("{name}.noise")).0,
                expected: f32s(&st, &format!("{name}.actions")).0,
                wng_noise,
                prior,
                name,
            }
        })
        .collect()
}

impl Case {
    pub fn options(&self) -> SampleOptions {
        SampleOptions {
            steps: Some(self.steps),
            guidance: self.guidance.clone(),
            wng_noise: self.wng_noise.clone(),
            prior: self.prior.clone(),
        }
    }
}

/// ‖a − b‖ / ‖b‖.
pub fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    let num: f64 = a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum();
    let den: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
    (num / den).sqrt()
}

/// A safetensors file's header (JSON text) and data section, for tests that craft broken files.
pub fn read_raw(p: &Path) -> (String, Vec<u8>) {
    let b = std::fs::read(p).unwrap();
    let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
    (String::from_utf8(b[8..8 + n].to_vec()).unwrap(), b[8 + n..].to_vec())
}

/// Writes a safetensors file from a header (JSON text, written as given) and a data section.
pub fn write_raw(p: &Path, header: &str, data: &[u8]) {
    let mut b = (header.len() as u64).to_le_bytes().to_vec();
    b.extend_from_slice(header.as_bytes());
    b.extend_from_slice(data);
    std::fs::write(p, b).unwrap();
}

/// The same header with the entry of `name` listed a second time, first (serde_json would keep
/// one of the two, so the text is edited).
pub fn with_duplicate_entry(header: &str, name: &str) -> String {
    let v: serde_json::Value = serde_json::from_str(header).unwrap();
    format!("{{\"{name}\":{},{}", v[name], &header[1..])
}
