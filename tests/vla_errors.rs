//! The SmolVLA / π0 / π0.5 inputs and checkpoints: every bad one gets one clear error naming the
//! file, tensor, shape or value, never a panic.

mod common;

use std::path::{Path, PathBuf};

use acg::checkpoint::Checkpoint;
use acg::{Guidance, GuidanceKind, Noise, Observation, Policy, SampleOptions};
use common::{read_tensors, vla_cases, vla_dir, write_tensors, Tensors};
use safetensors::Dtype;

/// A copy of a VLA fixture checkpoint (`family/model`) in a temp dir.
fn copy(family: &str, model: &str) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(vla_dir(family).join(model)).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), tmp.path().join(e.file_name())).unwrap();
    }
    tmp
}

fn with_tensors(family: &str, edit: impl FnOnce(&mut Tensors)) -> tempfile::TempDir {
    let tmp = copy(family, "f32");
    let p = tmp.path().join("model.safetensors");
    let mut t = read_tensors(&p);
    edit(&mut t);
    write_tensors(&p, &t);
    tmp
}

fn with_config(family: &str, file: &str, edit: impl FnOnce(&mut serde_json::Value)) -> tempfile::TempDir {
    let tmp = copy(family, "f32");
    let p = tmp.path().join(file);
    let mut j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    edit(&mut j);
    std::fs::write(&p, serde_json::to_string_pretty(&j).unwrap()).unwrap();
    tmp
}

fn open_err(dir: &Path) -> String {
    match Checkpoint::open(dir).and_then(|c| c.load()) {
        Ok(_) => panic!("{} loaded but should not", dir.display()),
        Err(e) => e.to_string(),
    }
}

fn assert_has(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "error `{msg}` does not mention `{p}`");
    }
    assert!(!msg.contains('\n'), "error `{msg}` is not one line");
}

const SMOL_Q: &str = "model.vlm_with_expert.lm_expert.layers.2.self_attn.q_proj.weight";
const PI0_K: &str = "model.paligemma_with_expert.gemma_expert.model.layers.1.self_attn.k_proj.weight";

#[test]
fn missing_wrong_and_unexpected_tensors_are_named() {
    let d = with_tensors("smolvla", |t| {
        t.remove(SMOL_Q);
    });
    assert_has(&open_err(d.path()), &["missing SmolVLA tensor", SMOL_Q, "[64, 24]"]);

    let d = with_tensors("pi0", |t| {
        let e = t.get_mut(PI0_K).unwrap();
        e.1 = vec![16, 16];
        e.2.truncate(16 * 16 * 4);
    });
    assert_has(
        &open_err(d.path()),
        &[PI0_K, "expected shape [16, 32]", "found [16, 16]", "model.safetensors"],
    );

    let extra = "model.paligemma_with_expert.gemma_expert.model.layers.0.self_attn.q_proj.bias";
    let d = with_tensors("pi05", |t| {
        t.insert(extra.into(), (Dtype::F32, vec![64], vec![0; 256]));
    });
    assert_has(&open_err(d.path()), &[extra, "unexpected π0.5 tensor"]);

    // π0.5 has no state_proj: a π0 checkpoint labelled pi05 is refused, not half-read.
    let d = with_tensors("pi05", |t| {
        t.insert("model.state_proj.weight".into(), (Dtype::F32, vec![32, 5], vec![0; 32 * 5 * 4]));
    });
    assert_has(&open_err(d.path()), &["model.state_proj.weight", "unexpected π0.5 tensor"]);

    let d = with_tensors("smolvla", |t| {
        let e = t.get_mut(SMOL_Q).unwrap();
        e.0 = Dtype::I32;
    });
    assert_has(&open_err(d.path()), &[SMOL_Q, "unsupported dtype I32"]);

    let d = with_tensors("pi0", |t| {
        let e = t.get_mut(PI0_K).unwrap();
        e.2[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    assert_has(&open_err(d.path()), &[PI0_K, "non-finite"]);

    // openpi's names for the π0 time MLP are accepted; both names at once are not.
    let d = with_tensors("pi0", |t| {
        for s in ["weight", "bias"] {
            let v = t.remove(&format!("model.action_time_mlp_in.{s}")).unwrap();
            t.insert(format!("model.time_mlp_in.{s}"), v);
        }
    });
    Checkpoint::open(d.path()).unwrap().load().unwrap();
    let d = with_tensors("pi0", |t| {
        let v = t["model.action_time_mlp_in.bias"].clone();
        t.insert("model.time_mlp_in.bias".into(), v);
    });
    assert_has(&open_err(d.path()), &["model.time_mlp_in.bias", "model.action_time_mlp_in.bias", "keep one"]);
}

#[test]
fn bad_configs_are_named() {
    type Edit = Box<dyn FnOnce(&mut serde_json::Value)>;
    let cases: Vec<(&str, &str, Edit, Vec<&str>)> = vec![
        (
            "smolvla",
            "config.json",
            Box::new(|j| j["num_expert_layers"] = 2.into()),
            vec!["num_expert_layers", "not supported"],
        ),
        ("smolvla", "config.json", Box::new(|j| j["use_cache"] = false.into()), vec!["use_cache"]),
        (
            "smolvla",
            "config.json",
            Box::new(|j| j["chunk_size"] = (-3).into()),
            vec!["chunk_size", "non-negative integer"],
        ),
        (
            "smolvla",
            "config.json",
            Box::new(|j| j["rtc_config"] = serde_json::json!({"enabled": true})),
            vec!["rtc_config.enabled"],
        ),
        (
            "smolvla",
            "vlm_config.json",
            Box::new(|j| j["text_config"]["num_key_value_heads"] = 3.into()),
            vec!["not a multiple of 3 key/value heads"],
        ),
        (
            "smolvla",
            "vlm_config.json",
            Box::new(|j| j["text_config"]["attention_bias"] = true.into()),
            vec!["vlm_config.json", "attention_bias"],
        ),
        (
            "pi0",
            "config.json",
            Box::new(|j| j["action_expert_variant"] = "gemma_9000".into()),
            vec!["action_expert_variant", "gemma_9000", "gemma_variants.json"],
        ),
        ("pi0", "config.json", Box::new(|j| j["dtype"] = "float8".into()), vec!["`dtype`", "float8"]),
        (
            "pi0",
            "gemma_variants.json",
            Box::new(|j| j["variants"]["acg_tiny_expert"]["depth"] = 3.into()),
            vec!["same depth"],
        ),
        (
            "pi05",
            "gemma_variants.json",
            Box::new(|j| {
                j["variants"]["acg_tiny_vlm"].as_object_mut().unwrap().remove("head_dim").map(|_| ()).unwrap()
            }),
            vec!["gemma_variants.json", "variants.acg_tiny_vlm.head_dim"],
        ),
        // The tensors then disagree with the config.
        (
            "pi0",
            "config.json",
            Box::new(|j| j["max_action_dim"] = 9.into()),
            vec!["model.action_in_proj.weight", "expected shape [32, 9]"],
        ),
    ];
    for (family, file, edit, parts) in cases {
        let d = with_config(family, file, edit);
        assert_has(&open_err(d.path()), &parts);
    }
    // Without vlm_config.json the VLM's name must be one the engine knows.
    let d = copy("smolvla", "f32");
    std::fs::remove_file(d.path().join("vlm_config.json")).unwrap();
    assert_has(&open_err(d.path()), &["vlm_config.json", "acg-fixtures/tiny-smolvlm", "built-in table"]);
}

fn sample_err(family: &str, obs: &Observation, opts: &SampleOptions) -> String {
    let mut p = Policy::load(&vla_dir(family).join("f32")).unwrap();
    match p.sample(obs, &Noise::Seed(0), opts) {
        Ok(_) => panic!("{family}: sampled but should not"),
        Err(e) => e.to_string(),
    }
}

fn case_obs(family: &str, name: &str) -> Observation<'static> {
    vla_cases(family).into_iter().find(|c| c.name == name).unwrap().obs
}

#[test]
fn observation_errors_name_the_tensor_and_shape() {
    let vanilla = SampleOptions { guidance: Guidance::vanilla(), ..Default::default() };
    let obs = case_obs("smolvla", "vanilla_b2");
    // The wrong family's observation, both ways.
    let gr00t = Observation::new(vec![0.0; 2 * 3 * 4], [2, 3, 4], vec![0.0; 2], 1, vec![0, 0]).unwrap();
    assert_has(
        &sample_err("smolvla", &gr00t, &vanilla),
        &["vl_embeds is a GR00T input", "prefix_keys", "[L = 4, B, P, G = 2, d = 16]"],
    );
    let mut p = Policy::load(&common::model_dir("f32")).unwrap();
    let e = p.sample(&obs, &Noise::Seed(0), &vanilla).unwrap_err().to_string();
    assert_has(&e, &["prefix_keys", "GR00T-N1", "vl_embeds"]);
    // A prefix of another geometry (π0's into SmolVLA).
    let pi0 = case_obs("pi0", "vanilla_b2");
    let e = sample_err(
        "smolvla",
        &Observation { state: Vec::new().into(), state_dim: 0, ..pi0.clone() },
        &vanilla,
    );
    assert_has(&e, &["prefix_keys has shape [4, 2, 14, 1, 16]", "expects [L = 4, B, P, G = 2, d = 16]"]);
    // An item with no valid token.
    let mut o = obs.clone();
    let pre = o.prefix.as_mut().unwrap();
    let t = pre.tokens;
    pre.mask[t..2 * t].iter_mut().for_each(|m| *m = false);
    assert_has(&sample_err("smolvla", &o, &vanilla), &["prefix_mask: item 1 has no valid prefix token"]);
    // State: required by π0, refused by SmolVLA and π0.5, bounded by max_state_dim.
    let with_state = obs.clone().with_state(vec![0.5; 8], 4).unwrap();
    assert_has(
        &sample_err("smolvla", &with_state, &vanilla),
        &["`state` is given", "SmolVLA's state is a prefix token"],
    );
    let pi05 = case_obs("pi05", "vanilla_b2").with_state(vec![0.5; 8], 4).unwrap();
    assert_has(&sample_err("pi05", &pi05, &vanilla), &["`state` is given", "π0.5"]);
    let no_state = Observation { state: Vec::new().into(), state_dim: 0, ..pi0.clone() };
    assert_has(&sample_err("pi0", &no_state, &vanilla), &["π0 needs `state`", "state_dim ≤ 5"]);
    let wide = no_state.clone().with_state(vec![0.0; 12], 6).unwrap();
    assert_has(&sample_err("pi0", &wide, &vanilla), &["state has 6 dims", "max_state_dim 5"]);
    // A non-finite value in a valid token.
    let mut o = obs.clone();
    o.prefix.as_mut().unwrap().values[0] = f32::INFINITY;
    assert_has(
        &sample_err("smolvla", &o, &vanilla),
        &["prefix_values has a non-finite value inf at flat index 0"],
    );
    // CFG without the unconditional prefix.
    let cfg = SampleOptions {
        guidance: Guidance { kind: GuidanceKind::Cfg, ..Guidance::acg(3.0, vec![]) },
        ..Default::default()
    };
    assert_has(&sample_err("pi05", &case_obs("pi05", "vanilla_b2"), &cfg), &["`cfg`", "prefix_keys_uncond"]);
    // ACG on a cross-attention layer.
    let acg = SampleOptions { guidance: Guidance::acg(3.0, vec![1]), ..Default::default() };
    assert_has(
        &sample_err("smolvla", &obs, &acg),
        &["perturbed block 1 is a cross-attention block", "[0, 2]"],
    );
    // Shapes that do not agree, at construction.
    let e =
        Observation::from_prefix(vec![0.0; 10], vec![0.0; 10], [1, 1, 5, 1, 2], vec![true; 4]).unwrap_err();
    assert_has(&e.to_string(), &["prefix_mask holds 4 values, expected [B, P] = [1, 5]"]);
    let e =
        Observation::from_prefix(vec![0.0; 10], vec![0.0; 9], [1, 1, 5, 1, 2], vec![true; 5]).unwrap_err();
    assert_has(&e.to_string(), &["prefix_values holds 9 values", "[1, 1, 5, 1, 2]"]);
    let e = obs
        .clone()
        .with_prefix_uncond(
            vec![0.0; 4 * 2 * 3 * 16],
            vec![0.0; 4 * 2 * 3 * 16],
            [4, 2, 3, 1, 16],
            vec![true; 6],
        )
        .unwrap_err();
    assert_has(&e.to_string(), &["prefix_keys_uncond shape [4, 2, 3, 1, 16]", "G = 2"]);
}

fn write(path: &Path, ts: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)>) {
    let views: Vec<(String, safetensors::tensor::TensorView)> = ts
        .iter()
        .map(|(n, d, s, b)| (n.to_string(), safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    std::fs::write(path, safetensors::serialize(views, None).unwrap()).unwrap();
}

fn f32b(n: usize) -> Vec<u8> {
    (0..n).flat_map(|i| (i as f32 * 0.01).to_le_bytes()).collect()
}

#[test]
fn observation_file_errors_name_the_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let p: PathBuf = dir.path().join("obs.safetensors");
    let kv = |s: Vec<usize>| (Dtype::F32, s.clone(), f32b(s.iter().product()));
    let err = |ts: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)>| {
        write(&p, ts);
        Observation::from_file(&p).unwrap_err().to_string()
    };
    let (k, v) = (kv(vec![2, 1, 3, 1, 4]), kv(vec![2, 1, 3, 1, 4]));
    let mask = (Dtype::U8, vec![1, 3], vec![1, 1, 0]);
    let t = |n: &'static str, x: &(Dtype, Vec<usize>, Vec<u8>)| (n, x.0, x.1.clone(), x.2.clone());
    // Accepted: bool, u8, i64 masks (nonzero = valid).
    for m in [
        (Dtype::BOOL, vec![1, 3], vec![1, 0, 1]),
        (Dtype::I64, vec![1, 3], [1i64, 0, 7].iter().flat_map(|x| x.to_le_bytes()).collect()),
    ] {
        write(&p, vec![t("prefix_keys", &k), t("prefix_values", &v), t("prefix_mask", &m)]);
        let o = Observation::from_file(&p).unwrap();
        assert_eq!(o.prefix.unwrap().mask, vec![true, false, true]);
    }
    assert_has(&err(vec![t("prefix_keys", &k), t("prefix_mask", &mask)]), &["prefix_values", "missing"]);
    assert_has(&err(vec![t("prefix_keys", &k), t("prefix_values", &v)]), &["prefix_mask", "missing"]);
    let v4 = kv(vec![2, 1, 3, 4]);
    assert_has(
        &err(vec![t("prefix_keys", &k), t("prefix_values", &v4), t("prefix_mask", &mask)]),
        &["prefix_values", "expected 5 dimensions"],
    );
    let v2 = kv(vec![2, 1, 3, 2, 4]);
    assert_has(
        &err(vec![t("prefix_keys", &k), t("prefix_values", &v2), t("prefix_mask", &mask)]),
        &["prefix_values", "differs from prefix_keys's [2, 1, 3, 1, 4]"],
    );
    let m2 = (Dtype::U8, vec![1, 4], vec![1, 1, 0, 1]);
    assert_has(
        &err(vec![t("prefix_keys", &k), t("prefix_values", &v), t("prefix_mask", &m2)]),
        &["prefix_mask", "expected shape [1, 3]"],
    );
    let mf = (Dtype::F32, vec![1, 3], f32b(3));
    assert_has(
        &err(vec![t("prefix_keys", &k), t("prefix_values", &v), t("prefix_mask", &mf)]),
        &["prefix_mask", "unsupported dtype F32"],
    );
    let vl = kv(vec![1, 2, 4]);
    assert_has(
        &err(vec![
            t("prefix_keys", &k),
            t("prefix_values", &v),
            t("prefix_mask", &mask),
            t("vl_embeds", &vl),
        ]),
        &["vl_embeds", "one model family"],
    );
    let ku = kv(vec![2, 1, 2, 1, 4]);
    assert_has(
        &err(vec![
            t("prefix_keys", &k),
            t("prefix_values", &v),
            t("prefix_mask", &mask),
            t("prefix_keys_uncond", &ku),
        ]),
        &["prefix_values_uncond", "missing", "all three"],
    );
    let st = kv(vec![2, 3]);
    assert_has(
        &err(vec![t("prefix_keys", &k), t("prefix_values", &v), t("prefix_mask", &mask), t("state", &st)]),
        &["state", "batch 2 differs from prefix_keys' batch 1"],
    );
}

/// Issue 17: a bad size in gemma_variants.json is reported against gemma_variants.json, not
/// config.json (it failed so before).
#[test]
fn a_bad_gemma_variant_names_its_file() {
    let d = with_config("pi0", "gemma_variants.json", |j| {
        j["variants"]["acg_tiny_expert"]["num_kv_heads"] = 3.into();
        j["variants"]["acg_tiny_vlm"]["num_kv_heads"] = 3.into();
    });
    let msg = open_err(d.path());
    assert_has(&msg, &["gemma_variants.json", "acg_tiny_", "not a multiple of 3 key/value heads"]);
    assert!(!msg.contains("config.json"), "{msg}");
}
