//! GR00T-N1.5, N1.6 and N1.7 on the CPU against their upstream PyTorch heads (golden fixtures from
//! `tools/make_gr00t_variant_fixtures.py`: LeRobot 0.4.4's N1.5 head, Isaac-GR00T's N1.6 head,
//! LeRobot 0.6.1's N1.7 head), through the f32, bf16 and LeRobot-layout checkpoints; the edge
//! cases; and the errors of wrong weights, configs and masks.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use acg::checkpoint::Checkpoint;
use acg::{GuidanceKind, Noise, Observation, Policy};
use common::{rel_l2, variant_cases, variant_fixtures};

/// f32 weights (bf16 ones upcast, as the references are), f32 compute: only summation order differs.
const TOL: f64 = 1e-4;

const VARIANTS: [(&str, &str); 3] = [("n1_5", "GR00T-N1.5"), ("n1_6", "GR00T-N1.6"), ("n1_7", "GR00T-N1.7")];

fn meta(v: &str) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(variant_fixtures(v).join("meta.json")).unwrap()).unwrap()
}

#[test]
fn every_variant_case_matches_pytorch() {
    for (v, name) in VARIANTS {
        let all = variant_cases(v, "cases");
        assert!(all.len() >= 12, "{v}: fixture cases missing");
        let mut policies: HashMap<String, Policy> = HashMap::new();
        let mut worst: HashMap<String, f64> = HashMap::new();
        for case in &all {
            let p = policies.entry(case.model.clone()).or_insert_with(|| {
                Policy::load(&variant_fixtures(v).join(&case.model))
                    .unwrap_or_else(|e| panic!("{v}/{}: {e}", case.model))
            });
            assert_eq!(p.info().variant, name);
            let got = p.sample(&case.obs, &Noise::Given(case.noise.clone()), &case.options()).unwrap();
            let err = rel_l2(&got.data, &case.expected);
            println!("{v} {:<24} {:<8} {:<14} rel L2 {err:.2e}", case.name, case.model, case.guidance.kind);
            assert!(err <= TOL, "{v} {}: relative L2 {err:.3e} > {TOL:e}", case.name);
            let w = worst.entry(case.model.clone()).or_default();
            *w = w.max(err);
        }
        println!("{v}: worst rel L2 per checkpoint {worst:?}");
        for m in ["f32", "bf16"] {
            assert!(worst.contains_key(m), "{v}: no case on the {m} checkpoint");
        }
        if v != "n1_6" {
            assert!(worst.contains_key("lerobot"), "{v}: no case on the LeRobot layout");
        }
    }
}

/// The reference schedule (every pass recomputes vlln, VL self-attention, K/V) gives the shared
/// prefix's actions.
#[test]
fn sequential_schedule_gives_the_same_actions() {
    for (v, _) in VARIANTS {
        let mut p = Policy::load(&variant_fixtures(v).join("f32")).unwrap();
        let acg: Vec<_> = variant_cases(v, "cases")
            .into_iter()
            .filter(|c| c.model == "f32" && c.guidance.kind == GuidanceKind::Acg && c.guidance.scale != 1.0)
            .collect();
        assert!(acg.len() >= 3, "{v}: ACG cases missing");
        for case in acg {
            let mut opts = case.options();
            let fast = p.sample(&case.obs, &Noise::Given(case.noise.clone()), &opts).unwrap();
            opts.guidance.kind = GuidanceKind::AcgSequential;
            let seq = p.sample(&case.obs, &Noise::Given(case.noise.clone()), &opts).unwrap();
            let err = rel_l2(&fast.data, &seq.data);
            assert!(err <= 1e-5, "{v} {}: acg vs acg-sequential rel L2 {err:.3e}", case.name);
            assert!(rel_l2(&seq.data, &case.expected) <= TOL, "{v} {}: sequential vs torch", case.name);
        }
    }
}

/// What the checkpoints say about themselves: variant, sizes, the alternation of the cross blocks
/// and the default ACG blocks, against the fixture script's `meta.json`.
#[test]
fn configs_match_the_fixture_meta() {
    for (v, name) in VARIANTS {
        let m = meta(v);
        let t = &m["tiny"];
        for model in ["f32", "bf16", "lerobot"] {
            let dir = variant_fixtures(v).join(model);
            if !dir.exists() {
                continue;
            }
            let ck = Checkpoint::open(&dir).unwrap();
            let c = ck.gr00t_config().unwrap();
            let spec = ck.spec();
            assert_eq!(spec.info.variant, name);
            assert_eq!(c.d(), t["input_embedding_dim"].as_u64().unwrap() as usize);
            assert_eq!(c.vl_width(), t["backbone_embedding_dim"].as_u64().unwrap() as usize);
            assert_eq!(c.dit.num_layers, t["num_layers"].as_u64().unwrap() as usize);
            assert_eq!(c.num_future_tokens, t["future_tokens"].as_u64().unwrap() as usize);
            assert_eq!(
                c.vl_self_attention.as_ref().map_or(0, |s| s.num_layers),
                t["vl_self_attention_layers"].as_u64().unwrap() as usize
            );
            assert_eq!(c.seq_len(), t["dit_sequence_length"].as_u64().unwrap() as usize);
            assert_eq!(spec.info.default_steps, t["num_inference_timesteps"].as_u64().unwrap() as usize);
            let want: Vec<usize> = m["default_acg_blocks"]
                .as_array()
                .unwrap()
                .iter()
                .map(|b| b.as_u64().unwrap() as usize)
                .collect();
            assert_eq!(spec.info.default_acg_blocks, want, "{v} {model}");
            for (i, kind) in m["block_kinds"].as_object().unwrap() {
                let i: usize = i.parse().unwrap();
                let ours = match c.block_kind(i) {
                    acg::models::gr00t::BlockKind::SelfAttention => "self",
                    acg::models::gr00t::BlockKind::CrossAll => "all",
                    acg::models::gr00t::BlockKind::CrossNonImage => "non_image",
                    acg::models::gr00t::BlockKind::CrossImage => "image",
                };
                assert_eq!(ours, kind.as_str().unwrap(), "{v} block {i}");
            }
            assert_eq!(ck.num_embodiments, t["num_embodiments"].as_u64().unwrap() as usize);
            assert_eq!(
                ck.num_parameters(),
                m["action_head_parameters"].as_u64().unwrap() as usize,
                "{v} {model}"
            );
        }
    }
}

/// Upstream N1.5 passes no mask anywhere, so padding is attended to. A mask that marks padding is
/// refused (edge case `mask_ignored`, whose upstream result is plain vanilla's: the mask would be
/// silently dropped), as for N1; an all-ones mask changes nothing and is accepted; an image mask is
/// refused.
#[test]
fn n1_5_refuses_masks_it_cannot_apply() {
    let edge = variant_cases("n1_5", "edge");
    let case = edge.iter().find(|c| c.name == "mask_ignored").expect("edge case");
    assert!(case.obs.vl_attention_mask.as_ref().unwrap().contains(&false), "the edge case pads");
    let mut p = Policy::load(&variant_fixtures("n1_5").join(&case.model)).unwrap();
    let noise = Noise::Given(case.noise.clone());
    let e = p.sample(&case.obs, &noise, &case.options()).unwrap_err().to_string();
    assert!(e.contains("vl_attention_mask marks token") && e.contains("GR00T-N1.5"), "{e}");
    let mut ones = case.obs.clone();
    ones.vl_attention_mask = Some(vec![true; ones.batch * ones.vl_tokens]);
    let got = p.sample(&ones, &noise, &case.options()).unwrap();
    assert!(rel_l2(&got.data, &case.expected) <= TOL);
    let mut plain = case.obs.clone();
    plain.vl_attention_mask = None;
    assert_eq!(p.sample(&plain, &noise, &case.options()).unwrap().data, got.data);
    let mut img = plain.clone();
    img.image_mask = Some(vec![false; img.batch * img.vl_tokens]);
    let e = p.sample(&img, &noise, &case.options()).unwrap_err().to_string();
    assert!(e.contains("image_mask is read by the GR00T-N1.6/N1.7"), "{e}");
}

/// An item without image tokens would leave the image cross-attention blocks without a key (torch
/// 2.10 gives zeros, older torch NaN): refused, naming the item and the blocks.
#[test]
fn a_mask_leaving_no_key_is_refused() {
    for (v, name) in [("n1_6", "GR00T-N1.6"), ("n1_7", "GR00T-N1.7")] {
        let blocks = meta(v)["block_kinds"]
            .as_object()
            .unwrap()
            .iter()
            .filter(|(_, k)| *k == "image")
            .map(|(i, _)| i.parse::<usize>().unwrap())
            .collect::<std::collections::BTreeSet<_>>();
        let blocks = format!("{:?}", blocks.into_iter().collect::<Vec<_>>());
        let mut p = Policy::load(&variant_fixtures(v).join("f32")).unwrap();
        for case in variant_cases(v, "edge") {
            let e = p
                .sample(&case.obs, &Noise::Given(case.noise.clone()), &case.options())
                .unwrap_err()
                .to_string();
            for part in ["item 1", "no image token", name, &blocks] {
                assert!(e.contains(part), "{v} {}: `{e}` lacks `{part}`", case.name);
            }
        }
        // The same for CFG's unconditional tokens, and for padding everything.
        let case = variant_cases(v, "cases").into_iter().find(|c| c.name == "cfg_s2").unwrap();
        let mut obs = case.obs.clone();
        let su = obs.vl_uncond.as_ref().unwrap().1;
        obs.vl_attention_mask_uncond.as_mut().unwrap()[..su].fill(false);
        let e = p.sample(&obs, &Noise::Given(case.noise.clone()), &case.options()).unwrap_err().to_string();
        assert!(e.contains("item 0 of vl_embeds_uncond"), "{e}");
    }
}

/// An observation for `v`'s heads from a golden case.
fn case_obs(v: &str, name: &str) -> (Observation<'static>, Vec<f32>) {
    let c = variant_cases(v, "cases").into_iter().find(|c| c.name == name).unwrap();
    (c.obs, c.noise)
}

#[test]
fn missing_masks_are_errors_naming_the_variant() {
    for (v, name) in [("n1_6", "GR00T-N1.6"), ("n1_7", "GR00T-N1.7")] {
        let mut p = Policy::load(&variant_fixtures(v).join("f32")).unwrap();
        let (obs, noise) = case_obs(v, "vanilla");
        let opts = acg::SampleOptions::default();
        for (drop, missing) in [("vl_attention_mask", "`vl_attention_mask`"), ("image_mask", "`image_mask`")]
        {
            let mut o = obs.clone();
            match drop {
                "vl_attention_mask" => o.vl_attention_mask = None,
                _ => o.image_mask = None,
            }
            let e = p.sample(&o, &Noise::Given(noise.clone()), &opts).unwrap_err().to_string();
            assert!(e.contains(name) && e.contains(missing), "{e}");
        }
        let (obs, noise) = case_obs(v, "cfg_s2");
        let mut o = obs.clone();
        o.image_mask_uncond = None;
        let e = p.sample(&o, &Noise::Given(noise.clone()), &opts).unwrap_err().to_string();
        assert!(e.contains("`image_mask_uncond`") && e.contains(name), "{e}");
        // A mask whose size does not fit the tokens (the fields are public).
        let mut o = obs.clone();
        o.image_mask.as_mut().unwrap().pop();
        let e = p.sample(&o, &Noise::Given(noise.clone()), &opts).unwrap_err().to_string();
        assert!(e.contains("image_mask holds 27 values"), "{e}");
    }
}

/// Observation files: masks of the wrong shape or dtype are errors naming the tensor; bool, u8 and
/// i64 masks are read alike (the `masked_vanilla_*` goldens check their results).
#[test]
fn bad_mask_files_are_errors() {
    let (obs, _) = case_obs("n1_6", "cfg_s2");
    let tmp = tempfile::tempdir().unwrap();
    let good = tmp.path().join("obs.safetensors");
    obs.save(&good).unwrap();
    assert_eq!(Observation::from_file(&good).unwrap(), obs, "masks round-trip through the file");
    let (header, data) = common::read_raw(&good);
    let h: serde_json::Value = serde_json::from_str(&header).unwrap();
    let edit = |name: &str, f: &dyn Fn(&mut serde_json::Value)| -> String {
        let mut h = h.clone();
        f(&mut h[name]);
        let p = tmp.path().join(format!("bad_{name}.safetensors"));
        common::write_raw(&p, &h.to_string(), &data);
        match Observation::from_file(&p) {
            Ok(_) => panic!("{name}: accepted"),
            Err(e) => e.to_string(),
        }
    };
    // [2, 14] u8 read as [2, 7] of 2 bytes: wrong shape.
    let e = edit("image_mask", &|t| {
        t["shape"] = serde_json::json!([2, 14 / 2]);
        t["dtype"] = "F16".into();
    });
    assert!(e.contains("image_mask") && e.contains("expected shape [2, 14]"), "{e}");
    let e = edit("vl_attention_mask", &|t| t["shape"] = serde_json::json!([1, 28]));
    assert!(e.contains("vl_attention_mask") && e.contains("[2, 14]") && e.contains("found [1, 28]"), "{e}");
    let e = edit("image_mask_uncond", &|t| t["shape"] = serde_json::json!([3, 4]));
    assert!(
        e.contains("image_mask_uncond") && e.contains("expected shape [2, 6]") && e.contains("[3, 4]"),
        "{e}"
    );
    let e = edit("image_mask", &|t| {
        t["shape"] = serde_json::json!([2, 14]);
        t["dtype"] = "F8_E4M3".into();
    });
    assert!(e.contains("image_mask") && e.contains("unsupported dtype"), "{e}");
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

fn open_err(dir: &Path) -> String {
    match Checkpoint::open(dir) {
        Ok(_) => panic!("{} opened but should not", dir.display()),
        Err(e) => e.to_string(),
    }
}

fn assert_has(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(msg.contains(p), "error `{msg}` does not mention `{p}`");
    }
}

/// A checkpoint folder with `config`'s config.json and `weights`' tensors.
fn mixed(config: &str, weights: &str) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    std::fs::copy(variant_fixtures(config).join("f32/config.json"), tmp.path().join("config.json")).unwrap();
    std::fs::copy(
        variant_fixtures(weights).join("f32/model.safetensors"),
        tmp.path().join("model.safetensors"),
    )
    .unwrap();
    tmp
}

#[test]
fn wrong_variant_weights_are_named() {
    let cases = [
        (
            "n1_6",
            "n1_5",
            vec!["unexpected action-head tensor", "future_tokens.weight", "GR00T-N1.6", "GR00T-N1.5"],
        ),
        (
            "n1_5",
            "n1_6",
            vec!["missing action-head tensor", "future_tokens.weight", "GR00T-N1.5 head", "GR00T-N1.6"],
        ),
        ("n1_7", "n1_6", vec!["missing action-head tensor", "vl_self_attention", "GR00T-N1.7", "GR00T-N1.6"]),
        (
            "n1_6",
            "n1_7",
            vec!["unexpected action-head tensor", "vl_self_attention", "GR00T-N1.6", "GR00T-N1.7"],
        ),
    ];
    for (config, weights, parts) in cases {
        let d = mixed(config, weights);
        assert_has(&open_err(d.path()), &parts);
    }
    // GR00T-N1 weights under an N1.5 config, and N1.5 weights under an N1 config.
    let d = tempfile::tempdir().unwrap();
    std::fs::copy(variant_fixtures("n1_5").join("f32/config.json"), d.path().join("config.json")).unwrap();
    std::fs::copy(common::model_dir("f32").join("model.safetensors"), d.path().join("model.safetensors"))
        .unwrap();
    assert_has(
        &open_err(d.path()),
        &["missing action-head tensor", "GR00T-N1.5", "look like a GR00T-N1 head"],
    );
    let d = tempfile::tempdir().unwrap();
    std::fs::copy(common::model_dir("f32").join("config.json"), d.path().join("config.json")).unwrap();
    std::fs::copy(variant_fixtures("n1_5").join("f32/model.safetensors"), d.path().join("model.safetensors"))
        .unwrap();
    assert_has(&open_err(d.path()), &["unexpected action-head tensor", "GR00T-N1 head", "GR00T-N1.5"]);
}

/// Edits `v`'s f32 config.json in a copy of the folder.
fn with_config(v: &str, f: impl Fn(&mut serde_json::Value)) -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    copy_dir(&variant_fixtures(v).join("f32"), d.path());
    let p = d.path().join("config.json");
    let mut j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut j);
    std::fs::write(&p, j.to_string()).unwrap();
    d
}

#[test]
fn config_errors_name_the_key() {
    // An absent positional_embeddings is upstream's "sinusoidal".
    let d = with_config("n1_7", |j| {
        j["diffusion_model_cfg"].as_object_mut().unwrap().remove("positional_embeddings");
    });
    assert_has(
        &open_err(d.path()),
        &["config.json", "diffusion_model_cfg.positional_embeddings", "sinusoidal"],
    );
    let d = with_config("n1_5", |j| {
        j["action_head_cfg"]["vl_self_attention_cfg"]
            .as_object_mut()
            .unwrap()
            .remove("positional_embeddings");
    });
    assert_has(&open_err(d.path()), &["vl_self_attention_cfg.positional_embeddings", "sinusoidal"]);
    let d = with_config("n1_6", |j| j["diffusion_model_cfg"]["positional_embeddings"] = "sinusoidal".into());
    assert_has(&open_err(d.path()), &["positional_embeddings", "only null"]);
    // N1.5 without cross_attention_dim would build D-wide K/V upstream.
    let d = with_config("n1_5", |j| {
        j["action_head_cfg"]["diffusion_model_cfg"].as_object_mut().unwrap().remove("cross_attention_dim");
    });
    assert_has(&open_err(d.path()), &["cross_attention_dim"]);
    // The VL self-attention's width must be the backbone's.
    let d = with_config("n1_7", |j| j["vl_self_attention_cfg"]["attention_head_dim"] = 8.into());
    assert_has(&open_err(d.path()), &["vl_self_attention_cfg", "backbone_embedding_dim = 32"]);
    let d = with_config("n1_6", |j| j["model_type"] = "Gr00tN2".into());
    assert_has(&open_err(d.path()), &["model_type", "Gr00tN2", "Gr00tN1d6"]);
    // The mask token follows state_dropout_prob.
    let d = with_config("n1_6", |j| j["state_dropout_prob"] = 0.0.into());
    assert_has(&open_err(d.path()), &["unexpected action-head tensor", "mask_token", "state_dropout_prob"]);
    // A wrong backbone width: the tensors say which.
    let d = with_config("n1_6", |j| j["backbone_embedding_dim"] = 48.into());
    assert_has(
        &open_err(d.path()),
        &["transformer_blocks.0.attn1.to_k.weight", "expected shape [24, 48]", "found [24, 32]"],
    );
    // Layer count.
    let d = with_config("n1_7", |j| j["diffusion_model_cfg"]["num_layers"] = 14.into());
    assert_has(&open_err(d.path()), &["describes 14 DiT blocks", "the tensors hold 12"]);
}

/// A LeRobot policy folder (config.json `type: groot` + model.safetensors) with `base` as its
/// base_model_path.
fn lerobot_with_base(v: &str, base: &str) -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    let src = variant_fixtures(v).join("lerobot");
    std::fs::copy(src.join("model.safetensors"), d.path().join("model.safetensors")).unwrap();
    let mut j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(src.join("config.json")).unwrap()).unwrap();
    j["base_model_path"] = base.into();
    std::fs::write(d.path().join("config.json"), j.to_string()).unwrap();
    d
}

#[test]
fn lerobot_layout_resolves_its_base_config() {
    for v in ["n1_5", "n1_7"] {
        // Relative to the checkpoint folder (the fixture's `../f32`), or absolute.
        let ck = Checkpoint::open(&variant_fixtures(v).join("lerobot")).unwrap();
        let base = variant_fixtures(v).join("f32/config.json");
        assert!(ck.read_paths().iter().any(|p| p.canonicalize().ok() == base.canonicalize().ok()));
        let abs: PathBuf = variant_fixtures(v).join("f32");
        let d = lerobot_with_base(v, abs.to_str().unwrap());
        let ck2 = Checkpoint::open(d.path()).unwrap();
        assert_eq!(ck2.num_parameters(), ck.num_parameters());
        // A missing base config.
        let d = lerobot_with_base(v, "../nowhere");
        assert_has(&open_err(d.path()), &["config.json", "base_model_path", "../nowhere", "does not exist"]);
        // A base folder without config.json.
        let d = lerobot_with_base(v, "empty");
        std::fs::create_dir(d.path().join("empty")).unwrap();
        assert_has(&open_err(d.path()), &["base_model_path", "has no config.json"]);
        // A released id: its published (real-size) config, which these tiny tensors contradict.
        let id = if v == "n1_5" { "nvidia/GR00T-N1.5-3B" } else { "nvidia/GR00T-N1.7-3B" };
        let d = lerobot_with_base(v, id);
        assert_has(&open_err(d.path()), &[&format!("the released config of {id}"), "tensors disagree"]);
        let d = lerobot_with_base(v, "someone/unknown-model");
        assert_has(&open_err(d.path()), &["someone/unknown-model", "nvidia/GR00T-N1.5-3B"]);
    }
    // LeRobot holds N1.5 and N1.7 only; and an N1.7 policy over an N1.5 base is caught by the tensors.
    let d = lerobot_with_base("n1_7", variant_fixtures("n1_6").join("f32").to_str().unwrap());
    assert_has(&open_err(d.path()), &["LeRobot", "GR00T-N1.6"]);
    let d = lerobot_with_base("n1_7", variant_fixtures("n1_5").join("f32").to_str().unwrap());
    assert_has(&open_err(d.path()), &["future_tokens.weight", "GR00T-N1.7"]);
}

/// LeRobot 0.6's `num_inference_timesteps` overrides the base config's when set.
#[test]
fn lerobot_step_count_overrides_the_base() {
    let d = tempfile::tempdir().unwrap();
    copy_dir(&variant_fixtures("n1_7").join("lerobot"), d.path());
    let p = d.path().join("config.json");
    let mut j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    j["base_model_path"] = variant_fixtures("n1_7").join("f32").to_str().unwrap().into();
    j["num_inference_timesteps"] = 8.into();
    std::fs::write(&p, j.to_string()).unwrap();
    let ck = Checkpoint::open(d.path()).unwrap();
    assert_eq!(ck.spec().info.default_steps, 8);
}
