//! Shared helpers of the integration tests: the golden cases made by `tools/make_fixtures.py`.
#![allow(dead_code)]

pub mod e2e;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use acg::{Guidance, GuidanceKind, Observation, SampleOptions};
use safetensors::{Dtype, SafeTensors};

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

/// A safetensors file's tensors by name: (dtype, shape, bytes), for tests that edit a checkpoint.
pub type Tensors = BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)>;

pub fn read_tensors(path: &Path) -> Tensors {
    let bytes = std::fs::read(path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    st.tensors().into_iter().map(|(n, v)| (n, (v.dtype(), v.shape().to_vec(), v.data().to_vec()))).collect()
}

pub fn write_tensors(path: &Path, t: &Tensors) {
    let views: Vec<(String, safetensors::tensor::TensorView)> = t
        .iter()
        .map(|(n, (d, s, b))| (n.clone(), safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    std::fs::write(path, safetensors::serialize(views, None).unwrap()).unwrap();
}

pub struct Case {
    pub name: String,
    pub model: String,
    pub guidance: Guidance,
    pub steps: usize,
    pub obs: Observation<'static>,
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

/// The folder of a GR00T variant's fixtures (`n1_5`, `n1_6`, `n1_7`).
pub fn variant_fixtures(v: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("tests/fixtures/gr00t_{v}"))
}

/// A GR00T variant's golden cases (`cases`) or edge cases (`edge`); their `model` is a folder of
/// [`variant_fixtures`].
pub fn variant_cases(v: &str, stem: &str) -> Vec<Case> {
    load_cases_in(&variant_fixtures(v), stem)
}

/// A `[B, S]` mask stored as bool, u8, i32 or i64 (nonzero = true).
fn mask(st: &SafeTensors, name: &str) -> Vec<bool> {
    let v = st.tensor(name).unwrap_or_else(|_| panic!("fixture tensor {name}"));
    let b = v.data();
    match v.dtype() {
        safetensors::Dtype::BOOL | safetensors::Dtype::U8 => b.iter().map(|&x| x != 0).collect(),
        safetensors::Dtype::I32 => {
            b.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap()) != 0).collect()
        }
        safetensors::Dtype::I64 => {
            b.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap()) != 0).collect()
        }
        other => panic!("{name}: mask dtype {other:?}"),
    }
}

fn load_cases(stem: &str) -> Vec<Case> {
    load_cases_in(&fixtures(), stem)
}

fn load_cases_in(dir: &Path, stem: &str) -> Vec<Case> {
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(format!("{stem}.json"))).unwrap()).unwrap();
    let bytes = std::fs::read(dir.join(format!("{stem}.safetensors"))).unwrap();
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
            // Masks (the GR00T-N1.5/N1.6/N1.7 cases), in whatever integer dtype the case stores.
            for m in ["vl_attention_mask", "image_mask", "vl_attention_mask_uncond", "image_mask_uncond"] {
                let key = format!("{name}.{m}");
                if st.names().contains(&key.as_str()) {
                    obs = obs.with_mask(m, mask(&st, &key)).unwrap();
                }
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

/// The prefix-KV experts' fixtures (`tools/make_vla_fixtures.py`): `tests/fixtures/<family>/`.
pub fn vla_dir(family: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(family)
}

fn u8s(st: &SafeTensors, name: &str) -> Vec<bool> {
    let v = st.tensor(name).unwrap_or_else(|_| panic!("fixture tensor {name}"));
    assert_eq!(v.dtype(), safetensors::Dtype::U8, "{name}");
    v.data().iter().map(|&b| b != 0).collect()
}

/// Every golden case of a VLA family (SmolVLA, π0, π0.5), f32 and bf16 checkpoints.
pub fn vla_cases(family: &str) -> Vec<Case> {
    let dir = vla_dir(family);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json")).unwrap()).unwrap();
    let bytes = std::fs::read(dir.join("cases.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let has = |n: &str| st.names().contains(&n);
    meta.as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let name = c["name"].as_str().unwrap().to_string();
            let kind: GuidanceKind = c["guidance"].as_str().unwrap().parse().unwrap();
            let blocks: Vec<usize> =
                c["blocks"].as_array().unwrap().iter().map(|b| b.as_u64().unwrap() as usize).collect();
            let mut guidance =
                Guidance { scale: c["scale"].as_f64().unwrap() as f32, blocks, ..Guidance::new(kind) };
            guidance.n = c["n"].as_u64().unwrap_or(1) as usize;
            let set = |suffix: &str| {
                let (k, ks) = f32s(&st, &format!("{name}.prefix_keys{suffix}"));
                let (v, _) = f32s(&st, &format!("{name}.prefix_values{suffix}"));
                let m = u8s(&st, &format!("{name}.prefix_mask{suffix}"));
                (k, v, [ks[0], ks[1], ks[2], ks[3], ks[4]], m)
            };
            let (k, v, shape, m) = set("");
            let mut obs = Observation::from_prefix(k, v, shape, m).unwrap();
            if has(&format!("{name}.state")) {
                let (s, ss) = f32s(&st, &format!("{name}.state"));
                obs = obs.with_state(s, ss[1]).unwrap();
            }
            if has(&format!("{name}.prefix_keys_uncond")) {
                let (k, v, shape, m) = set("_uncond");
                obs = obs.with_prefix_uncond(k, v, shape, m).unwrap();
            }
            Case {
                model: c["model"].as_str().unwrap().to_string(),
                guidance,
                steps: c["steps"].as_u64().unwrap() as usize,
                obs,
                noise: f32s(&st, &format!("{name}.noise")).0,
                expected: f32s(&st, &format!("{name}.actions")).0,
                wng_noise: None,
                prior: None,
                name,
            }
        })
        .collect()
}

/// The VLM-prefix fixtures (`tools/make_vlm_fixtures.py`): `tests/fixtures/vlm_<family>/`.
pub fn vlm_dir(family: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(format!("vlm_{family}"))
}

/// One VLM-prefix golden case: LeRobot's model inputs, its prefix cache and actions.
pub struct VlmCase {
    pub name: String,
    /// The checkpoint folder (`f32`, `bf16`, `special`).
    pub folder: PathBuf,
    pub batch: usize,
    pub cameras: usize,
    pub side: usize,
    pub lang_len: usize,
    pub images: Vec<f32>,
    pub image_masks: Vec<bool>,
    pub tokens: Vec<i64>,
    pub token_mask: Vec<bool>,
    pub state: Option<Vec<f32>>,
    /// `[L, B, P, G, d]`.
    pub shape: [usize; 5],
    pub keys: Vec<f32>,
    pub values: Vec<f32>,
    pub mask: Vec<bool>,
    pub noise: Vec<f32>,
    pub actions: Vec<f32>,
    pub actions_acg: Vec<f32>,
    pub steps: usize,
    pub acg_scale: f32,
    pub acg_blocks: Vec<usize>,
    /// LeRobot ran this case's VLM in bf16 (a pretrained VLM, `load_vlm_weights: true`): the
    /// references carry bf16 rounding.
    pub reference_bf16: bool,
}

impl VlmCase {
    pub fn inputs(&self) -> acg::vlm::PrefixInputs<'_> {
        acg::vlm::PrefixInputs {
            batch: self.batch,
            cameras: self.cameras,
            height: self.side,
            width: self.side,
            images: &self.images,
            image_masks: &self.image_masks,
            lang_len: self.lang_len,
            tokens: &self.tokens,
            token_mask: &self.token_mask,
            state: self.state.as_deref(),
        }
    }
}

pub fn vlm_cases(family: &str) -> Vec<VlmCase> {
    let dir = vlm_dir(family);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("cases.json")).unwrap()).unwrap();
    let bytes = std::fs::read(dir.join("cases.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let f32s = |n: &str| -> (Vec<f32>, Vec<usize>) {
        let v = st.tensor(n).unwrap_or_else(|_| panic!("fixture tensor {n}"));
        assert_eq!(v.dtype(), Dtype::F32, "{n}");
        (
            v.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
            v.shape().to_vec(),
        )
    };
    let u8s = |n: &str| -> Vec<bool> {
        let v = st.tensor(n).unwrap_or_else(|_| panic!("fixture tensor {n}"));
        assert_eq!(v.dtype(), Dtype::U8, "{n}");
        v.data().iter().map(|&b| b != 0).collect()
    };
    meta.as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let name = c["name"].as_str().unwrap().to_string();
            let t = |k: &str| format!("{name}.{k}");
            let (images, ishape) = f32s(&t("images"));
            let (keys, kshape) = f32s(&t("prefix_keys"));
            let tok = st.tensor(&t("tokens")).unwrap();
            assert_eq!(tok.dtype(), Dtype::I64);
            let tokens: Vec<i64> =
                tok.data().chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect();
            let lang_len = tok.shape()[1];
            let state = st.names().contains(&t("state").as_str()).then(|| f32s(&t("state")).0);
            VlmCase {
                folder: dir.join(c["folder"].as_str().unwrap()),
                batch: ishape[0],
                cameras: ishape[1],
                side: ishape[3],
                lang_len,
                images,
                image_masks: u8s(&t("image_masks")),
                tokens,
                token_mask: u8s(&t("token_mask")),
                state,
                shape: kshape.try_into().unwrap(),
                keys,
                values: f32s(&t("prefix_values")).0,
                mask: u8s(&t("prefix_mask")),
                noise: f32s(&t("noise")).0,
                actions: f32s(&t("actions")).0,
                actions_acg: f32s(&t("actions_acg")).0,
                steps: c["steps"].as_u64().unwrap() as usize,
                acg_scale: c["acg"]["scale"].as_f64().unwrap() as f32,
                reference_bf16: c["reference_dtype"].as_str() == Some("bfloat16"),
                acg_blocks: c["acg"]["blocks"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|b| b.as_u64().unwrap() as usize)
                    .collect(),
                name,
            }
        })
        .collect()
}

/// (relative L2, max abs) of `got` against `want` over the valid tokens of a `[L, B, P, G, d]`
/// cache with its `[B, P]` mask (padded tokens' K/V are never read).
pub fn kv_errors(got: &[f32], want: &[f32], shape: [usize; 5], mask: &[bool]) -> (f64, f64) {
    let [l, b, p, g, d] = shape;
    let (mut num, mut den, mut worst) = (0f64, 0f64, 0f64);
    for li in 0..l {
        for bi in 0..b {
            for pi in (0..p).filter(|&pi| mask[bi * p + pi]) {
                let o = ((li * b + bi) * p + pi) * g * d;
                for (x, y) in got[o..o + g * d].iter().zip(&want[o..o + g * d]) {
                    let e = (*x as f64 - *y as f64).abs();
                    num += e * e;
                    den += (*y as f64).powi(2);
                    worst = worst.max(e);
                }
            }
        }
    }
    ((num / den).sqrt(), worst)
}
