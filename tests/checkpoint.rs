//! Checkpoint loading: dtypes, shards, laziness, E from the tensors.

mod common;

use acg::checkpoint::{expected_tensors, Checkpoint};
use common::{copy_fixture, model_dir};

#[test]
fn all_dtypes_load_to_the_same_model_within_rounding() {
    let f32w = Checkpoint::open(&model_dir("f32")).unwrap().load().unwrap();
    for (kind, tol) in [("bf16", 1.0 / 128.0), ("f16", 1.0 / 1024.0)] {
        let ck = Checkpoint::open(&model_dir(kind)).unwrap();
        assert_eq!(ck.dtypes().into_iter().collect::<Vec<_>>(), vec![kind.to_uppercase()]);
        let w = ck.load().unwrap();
        assert_eq!(w.tensors.len(), f32w.tensors.len());
        for (name, t) in &w.tensors {
            let r = &f32w.tensors[name];
            assert_eq!(t.shape, r.shape, "{name}");
            // Loaded in the stored dtype: a 16-bit checkpoint never needs an f32 copy on the host.
            assert_eq!(t.data.dtype_name(), kind.to_uppercase(), "{name}");
            for (a, b) in t.to_f32().iter().zip(&r.to_f32()) {
                assert!((a - b).abs() <= tol * b.abs().max(1e-3), "{kind} {name}: {a} vs {b}");
            }
        }
    }
}

#[test]
fn only_action_head_tensors_are_loaded() {
    let ck = Checkpoint::open(&model_dir("f32")).unwrap();
    let cfg = ck.gr00t_config().unwrap().clone();
    let w = ck.load().unwrap();
    let expected = expected_tensors(&cfg, 4);
    assert_eq!(w.tensors.len(), expected.len());
    assert!(w.tensors.keys().all(|k| !k.starts_with("backbone")));
    assert_eq!(ck.num_parameters(), expected.iter().map(|(_, s)| s.iter().product::<usize>()).sum::<usize>());
}

#[test]
fn backbone_shards_are_never_opened() {
    // An index may name backbone shards that a deployment strips; they must not be needed.
    let tmp = copy_fixture("bf16");
    let idx = tmp.path().join("model.safetensors.index.json");
    let mut j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&idx).unwrap()).unwrap();
    j["weight_map"]["backbone.vision.huge.weight"] = "model-backbone-99.safetensors".into();
    std::fs::write(&idx, j.to_string()).unwrap();
    let w = Checkpoint::open(tmp.path()).unwrap().load().unwrap();
    assert_eq!(w.num_embodiments, 4);
}

#[test]
fn embodiment_count_comes_from_the_tensors() {
    let tmp = copy_fixture("f32");
    let p = tmp.path().join("config.json");
    let text = std::fs::read_to_string(&p)
        .unwrap()
        .replace("\"max_num_embodiments\": 4", "\"max_num_embodiments\": 32");
    std::fs::write(&p, text).unwrap();
    let ck = Checkpoint::open(tmp.path()).unwrap();
    assert_eq!(ck.gr00t_config().unwrap().max_num_embodiments, 32);
    assert_eq!(ck.num_embodiments, 4);
}
