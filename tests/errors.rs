//! Every bad input gets a clear error naming the problem, never a panic.

mod common;

use std::path::{Path, PathBuf};

use acg::checkpoint::Checkpoint;
use acg::{Guidance, Noise, Observation, Policy, SampleOptions};
use common::{copy_fixture, model_dir, read_tensors, write_tensors, Tensors};
use safetensors::Dtype;

fn with_tensors(edit: impl FnOnce(&mut Tensors)) -> tempfile::TempDir {
    let tmp = copy_fixture("f32");
    let p = tmp.path().join("model.safetensors");
    let mut t = read_tensors(&p);
    edit(&mut t);
    write_tensors(&p, &t);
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
}

const Q: &str = "action_head.model.transformer_blocks.3.attn1.to_q.weight";

#[test]
fn missing_tensor() {
    let d = with_tensors(|t| {
        t.remove(Q);
    });
    assert_has(&open_err(d.path()), &["missing action-head tensor", Q, "[64, 64]"]);
}

#[test]
fn extra_tensor() {
    let d = with_tensors(|t| {
        t.insert("action_head.vlln.weight".into(), (Dtype::F32, vec![2], vec![0; 8]));
    });
    assert_has(&open_err(d.path()), &["action_head.vlln.weight", "unexpected action-head tensor"]);
}

#[test]
fn wrong_shape() {
    let d = with_tensors(|t| {
        let e = t.get_mut(Q).unwrap();
        e.1 = vec![64, 32];
        e.2.truncate(64 * 32 * 4);
    });
    assert_has(&open_err(d.path()), &[Q, "expected shape [64, 64]", "found [64, 32]", "model.safetensors"]);
}

#[test]
fn unsupported_dtype() {
    let d = with_tensors(|t| {
        let e = t.get_mut(Q).unwrap();
        e.0 = Dtype::F64;
        e.2 = vec![0; 64 * 64 * 8];
    });
    assert_has(&open_err(d.path()), &[Q, "unsupported dtype F64"]);
}

#[test]
fn non_finite_weight() {
    let d = with_tensors(|t| {
        t.get_mut(Q).unwrap().2[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    assert_has(&open_err(d.path()), &[Q, "non-finite", "flat index 1"]);
}

#[test]
fn embodiment_counts_disagree() {
    let d = with_tensors(|t| {
        let e = t.get_mut("action_head.action_decoder.layer2.b").unwrap();
        e.1 = vec![3, 8];
        e.2.truncate(3 * 8 * 4);
    });
    assert_has(&open_err(d.path()), &["action_decoder.layer2.b", "expected shape [4, 8]", "found [3, 8]"]);
}

#[test]
fn config_and_tensors_disagree() {
    let d = copy_fixture("f32");
    let p = d.path().join("config.json");
    let text = std::fs::read_to_string(&p).unwrap().replace("\"action_dim\": 8", "\"action_dim\": 7");
    std::fs::write(&p, text).unwrap();
    assert_has(&open_err(d.path()), &["expected shape", "config.json and tensors disagree"]);
}

#[test]
fn bad_config_values() {
    let d = copy_fixture("f32");
    let p = d.path().join("config.json");
    let orig = std::fs::read_to_string(&p).unwrap();
    std::fs::write(&p, orig.replace("\"num_attention_heads\": 4", "\"num_attention_heads\": 5")).unwrap();
    assert_has(&open_err(d.path()), &["config.json", "num_attention_heads × attention_head_dim"]);
    std::fs::write(&p, orig.replace("\"hidden_size\": 32,", "")).unwrap();
    assert_has(&open_err(d.path()), &["config.json", "missing key `action_head_cfg.hidden_size`"]);
    std::fs::write(&p, orig.replace("\"norm_type\": \"ada_norm\"", "\"norm_type\": \"layer_norm\"")).unwrap();
    assert_has(&open_err(d.path()), &["norm_type", "ada_norm"]);
    std::fs::write(
        &p,
        orig.replace("\"max_num_embodiments\": 4,", "\"max_num_embodiments\": 4, \"use_vlln\": true,"),
    )
    .unwrap();
    assert_has(&open_err(d.path()), &["use_vlln", "N1.5"]);
}

#[test]
fn unreadable_json() {
    let d = copy_fixture("f32");
    std::fs::write(d.path().join("config.json"), "{\"action_head_cfg\": {").unwrap();
    assert_has(&open_err(d.path()), &["config.json", "unreadable JSON"]);
}

#[test]
fn missing_files() {
    let d = copy_fixture("f32");
    std::fs::remove_file(d.path().join("model.safetensors")).unwrap();
    assert_has(&open_err(d.path()), &["neither model.safetensors nor model.safetensors.index.json"]);
    std::fs::remove_file(d.path().join("config.json")).unwrap();
    assert_has(&open_err(d.path()), &["config.json"]);
    assert_has(&open_err(Path::new("/nonexistent/ckpt")), &["/nonexistent/ckpt", "not a checkpoint folder"]);
}

#[test]
fn truncated_file() {
    let d = copy_fixture("f32");
    let p = d.path().join("model.safetensors");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 100]).unwrap();
    assert_has(&open_err(d.path()), &["model.safetensors", "truncated"]);
    std::fs::write(&p, &bytes[..5]).unwrap();
    assert_has(&open_err(d.path()), &["model.safetensors", "truncated"]);
}

#[test]
fn absurd_header_length() {
    let d = copy_fixture("f32");
    let p = d.path().join("model.safetensors");
    let mut bytes = std::fs::read(&p).unwrap();
    bytes[..8].copy_from_slice(&(u64::MAX / 2).to_le_bytes());
    std::fs::write(&p, &bytes).unwrap();
    assert_has(&open_err(d.path()), &["model.safetensors", "header length"]);
}

#[test]
fn shard_named_in_index_but_absent() {
    let d = copy_fixture("bf16");
    std::fs::remove_file(d.path().join("model-00002-of-00002.safetensors")).unwrap();
    assert_has(
        &open_err(d.path()),
        &["model.safetensors.index.json", "model-00002-of-00002.safetensors", "absent"],
    );
}

#[test]
fn index_unreadable() {
    let d = copy_fixture("bf16");
    std::fs::write(d.path().join("model.safetensors.index.json"), "[1, 2").unwrap();
    assert_has(&open_err(d.path()), &["model.safetensors.index.json", "unreadable JSON"]);
}

/// Truncated and randomly corrupted copies of a fixture checkpoint: errors, never a panic.
#[test]
fn corrupted_checkpoints_never_panic() {
    let src = std::fs::read(model_dir("bf16").join("model-00001-of-00002.safetensors")).unwrap();
    let d = copy_fixture("bf16");
    let p = d.path().join("model-00001-of-00002.safetensors");
    let header_len = u64::from_le_bytes(src[..8].try_into().unwrap()) as usize;
    let mut rng = 0x1234_5678_9abc_def0u64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let (mut errors, mut loaded) = (0, 0);
    for i in 0..120 {
        let mut bytes = src.clone();
        if i < 40 {
            // Truncation anywhere: always an error.
            let len = (next() as usize) % bytes.len();
            bytes.truncate(len);
        } else {
            // Flip bytes, mostly in the header (where structure lives), some in the data.
            for _ in 0..1 + next() % 4 {
                let span = if next() % 4 == 0 { bytes.len() } else { 8 + header_len };
                let at = (next() as usize) % span;
                bytes[at] ^= 1 << (next() % 8);
            }
        }
        std::fs::write(&p, &bytes).unwrap();
        match Checkpoint::open(d.path()).and_then(|c| c.load()) {
            Ok(_) => {
                assert!(i >= 40, "truncated file #{i} ({} bytes) loaded", bytes.len());
                loaded += 1;
            }
            Err(e) => {
                assert!(!e.to_string().is_empty());
                errors += 1;
            }
        }
    }
    assert!(errors >= 40, "only {errors} corruptions were rejected ({loaded} loaded)");
}

// ---- observations, noise and guidance ----

fn obs_b1() -> Observation<'static> {
    Observation::from_file(&common::fixtures().join("obs_b1.safetensors")).unwrap()
}

fn sample_err(p: &mut Policy, obs: &Observation, noise: &Noise, g: Guidance) -> String {
    let opts = SampleOptions { steps: Some(2), guidance: g, ..Default::default() };
    p.sample(obs, noise, &opts).expect_err("should be rejected").to_string()
}

#[test]
fn observation_errors() {
    let mut p = Policy::load(&model_dir("f32")).unwrap();
    let ok = obs_b1();
    let v = Guidance::vanilla();
    // Wrong VL width.
    let o = Observation::new(vec![0.0; 7 * 32], [1, 7, 32], ok.state.clone(), ok.state_dim, vec![1]).unwrap();
    assert_has(&sample_err(&mut p, &o, &Noise::Seed(0), v.clone()), &["vl_embeds width is 32", "expects 64"]);
    // State wider than the model's.
    let o = Observation::new(ok.vl_embeds.clone(), [1, 7, 64], vec![0.0; 13], 13, vec![1]).unwrap();
    assert_has(
        &sample_err(&mut p, &o, &Noise::Seed(0), v.clone()),
        &["state has 13 dims", "max_state_dim 12"],
    );
    // Embodiment out of range.
    for id in [4, -1] {
        let o = Observation { embodiment_id: vec![id], ..ok.clone() };
        assert_has(
            &sample_err(&mut p, &o, &Noise::Seed(0), v.clone()),
            &[&format!("embodiment_id[0] = {id}"), "4 embodiments"],
        );
    }
    // NaN / Inf anywhere.
    let mut o = ok.clone();
    o.vl_embeds.to_mut()[5] = f32::NAN;
    assert_has(&sample_err(&mut p, &o, &Noise::Seed(0), v.clone()), &["vl_embeds", "non-finite", "index 5"]);
    let mut o = ok.clone();
    o.state.to_mut()[2] = f32::INFINITY;
    assert_has(&sample_err(&mut p, &o, &Noise::Seed(0), v.clone()), &["state", "non-finite", "index 2"]);
    let mut noise = vec![0.0; 16 * 8];
    noise[9] = f32::NEG_INFINITY;
    assert_has(
        &sample_err(&mut p, &ok, &Noise::Given(noise), v.clone()),
        &["noise", "non-finite", "index 9"],
    );
    assert_has(
        &sample_err(&mut p, &ok, &Noise::Given(vec![0.0; 10]), v.clone()),
        &["noise holds 10 values", "[1, 16, 8]"],
    );
    // Inconsistent pieces are caught when the observation is built.
    let e = Observation::new(vec![0.0; 10], [1, 7, 64], vec![], 0, vec![1]).unwrap_err().to_string();
    assert_has(&e, &["vl_embeds holds 10 values"]);
    let e = Observation::new(vec![], [0, 7, 64], vec![], 0, vec![]).unwrap_err().to_string();
    assert_has(&e, &["zero dimension"]);
}

#[test]
fn guidance_errors() {
    let mut p = Policy::load(&model_dir("f32")).unwrap();
    let o = obs_b1();
    let n = Noise::Seed(0);
    assert_has(
        &sample_err(&mut p, &o, &n, Guidance::acg(3.0, vec![7, 8])),
        &["block 8", "cross-attention", "self-attention"],
    );
    assert_has(
        &sample_err(&mut p, &o, &n, Guidance::acg(3.0, vec![17])),
        &["block 17", "out of range", "16 blocks"],
    );
    assert_has(&sample_err(&mut p, &o, &n, Guidance::acg(3.0, vec![])), &["at least one perturbed block"]);
    assert_has(&sample_err(&mut p, &o, &n, Guidance::incoherent(vec![])), &["at least one perturbed block"]);
    assert_has(
        &sample_err(&mut p, &o, &n, Guidance::acg(f32::NAN, vec![7])),
        &["scale must be finite", "NaN"],
    );
    assert_has(
        &sample_err(&mut p, &o, &n, Guidance::acg(f32::INFINITY, vec![7])),
        &["scale must be finite", "inf"],
    );
    assert_has(&sample_err(&mut p, &o, &n, Guidance::acg(3.0, vec![7, 7])), &["block 7 is listed twice"]);
    let opts = SampleOptions { steps: Some(0), guidance: Guidance::vanilla(), ..Default::default() };
    assert_has(&p.sample(&o, &n, &opts).unwrap_err().to_string(), &["steps must be at least 1"]);
    assert_has(&acg::guidance::parse_blocks("7,x").unwrap_err().to_string(), &["`x`"]);
    assert_has(&acg::guidance::parse_blocks("").unwrap_err().to_string(), &["empty"]);
    assert_has(&"cfgx".parse::<acg::GuidanceKind>().unwrap_err().to_string(), &["unknown guidance `cfgx`"]);
}

#[test]
fn observation_file_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let p: PathBuf = tmp.path().join("obs.safetensors");
    let mut t = read_tensors(&common::fixtures().join("obs_b1.safetensors"));
    t.remove("state");
    write_tensors(&p, &t);
    assert_has(
        &Observation::from_file(&p).unwrap_err().to_string(),
        &["obs.safetensors", "`state`", "missing"],
    );
    let mut t = read_tensors(&common::fixtures().join("obs_b1.safetensors"));
    t.get_mut("embodiment_id").unwrap().0 = Dtype::F64;
    write_tensors(&p, &t);
    assert_has(&Observation::from_file(&p).unwrap_err().to_string(), &["embodiment_id", "unsupported dtype"]);
    std::fs::write(&p, b"garbage").unwrap();
    assert_has(&Observation::from_file(&p).unwrap_err().to_string(), &["obs.safetensors", "safetensors"]);
}

// ---- issue 7: a hostile user's inputs (each test names the defect it covers) ----

/// Runs `f` on another thread and fails the test if it has not returned within `secs`: a read that
/// blocks (on a FIFO) must not hang the suite. A hung thread dies with the test process.
fn within<T: Send + 'static>(secs: u64, f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(f());
    });
    rx.recv_timeout(std::time::Duration::from_secs(secs))
        .expect("no result in time: it hung (or panicked, see above)")
}

fn open_err_within(dir: &Path) -> String {
    let d = dir.to_path_buf();
    within(20, move || open_err(&d))
}

fn edit_header(dir: &Path, file: &str, edit: impl FnOnce(&str) -> String) {
    let p = dir.join(file);
    let (h, d) = common::read_raw(&p);
    common::write_raw(&p, &edit(&h), &d);
}

fn set_entry(header: &str, name: &str, key: &str, value: serde_json::Value) -> String {
    let mut v: serde_json::Value = serde_json::from_str(header).unwrap();
    v[name][key] = value;
    v.to_string()
}

/// Defect 7: a name listed twice in a header is an error naming it (the safetensors crate keeps one).
#[test]
fn duplicate_tensor_names_are_errors() {
    let d = copy_fixture("f32");
    edit_header(d.path(), "model.safetensors", |h| common::with_duplicate_entry(h, Q));
    assert_has(&open_err(d.path()), &["model.safetensors", Q, "listed twice"]);

    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("obs.safetensors");
    let (h, data) = common::read_raw(&common::fixtures().join("obs_b1.safetensors"));
    common::write_raw(&p, &common::with_duplicate_entry(&h, "state"), &data);
    assert_has(
        &Observation::from_file(&p).unwrap_err().to_string(),
        &["obs.safetensors", "`state`", "listed twice"],
    );
}

/// Defect 7: a shape or dtype that disagrees with a tensor's data offsets names the tensor.
#[test]
fn size_and_dtype_mismatches_inside_a_file_name_the_tensor() {
    let d = copy_fixture("f32");
    edit_header(d.path(), "model.safetensors", |h| set_entry(h, Q, "dtype", "F16".into()));
    assert_has(&open_err(d.path()), &["model.safetensors", Q, "F16", "needs 8192 bytes", "span 16384"]);
    let d = copy_fixture("f32");
    edit_header(d.path(), "model.safetensors", |h| set_entry(h, Q, "shape", serde_json::json!([64, 32])));
    assert_has(&open_err(d.path()), &[Q, "[64, 32]", "needs 8192 bytes"]);
    let d = copy_fixture("f32");
    edit_header(d.path(), "model.safetensors", |h| {
        let v: serde_json::Value = serde_json::from_str(h).unwrap();
        let o = &v[Q]["data_offsets"];
        let (a, b) = (o[0].as_u64().unwrap() + 4, o[1].as_u64().unwrap() + 4);
        set_entry(h, Q, "data_offsets", serde_json::json!([a, b]))
    });
    assert_has(&open_err(d.path()), &[Q, "leave a gap after"]);

    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("obs.safetensors");
    let (h, data) = common::read_raw(&common::fixtures().join("obs_b1.safetensors"));
    common::write_raw(&p, &set_entry(&h, "vl_embeds", "dtype", "BF16".into()), &data);
    assert_has(
        &Observation::from_file(&p).unwrap_err().to_string(),
        &["obs.safetensors", "`vl_embeds`", "BF16", "needs"],
    );
    common::write_raw(&p, &set_entry(&h, "state", "dtype", "F9".into()), &data);
    assert_has(&Observation::from_file(&p).unwrap_err().to_string(), &["`state`", "F9"]);
}

/// Defect 7: control characters in a name from a file are escaped, keeping messages one line.
#[test]
fn control_characters_in_names_are_escaped() {
    let d = copy_fixture("f32");
    let evil = "action_head.evil\u{0}\nname\u{1b}[31m";
    edit_header(d.path(), "model.safetensors", |h| {
        let mut v: serde_json::Value = serde_json::from_str(h).unwrap();
        let end =
            v.as_object().unwrap().values().filter_map(|e| e["data_offsets"][1].as_u64()).max().unwrap();
        v[evil] = serde_json::json!({"dtype": "F32", "shape": [0], "data_offsets": [end, end]});
        v.to_string()
    });
    let e = open_err(d.path());
    assert_has(&e, &["action_head.evil\\0\\nname\\u{1b}[31m", "unexpected action-head tensor"]);
    assert!(!e.chars().any(char::is_control), "raw control characters in `{e:?}`");
}

/// Defects 5 and 7: config.json, model.safetensors, the index and a shard that are not regular
/// files are reported as what they are, without blocking (a FIFO used to hang the open).
#[cfg(unix)]
#[test]
fn special_files_in_a_checkpoint_are_named() {
    use std::os::unix::fs::symlink;
    fn fifo(p: &Path) {
        std::fs::remove_file(p).unwrap();
        assert!(std::process::Command::new("mkfifo").arg(p).status().unwrap().success());
    }
    fn folder(p: &Path) {
        std::fs::remove_file(p).unwrap();
        std::fs::create_dir(p).unwrap();
    }
    fn self_loop(p: &Path) {
        std::fs::remove_file(p).unwrap();
        symlink(p.file_name().unwrap(), p).unwrap();
    }
    fn device(p: &Path) {
        std::fs::remove_file(p).unwrap();
        symlink("/dev/zero", p).unwrap();
    }
    fn dangling(p: &Path) {
        std::fs::remove_file(p).unwrap();
        symlink("gone.safetensors", p).unwrap();
    }
    type Break = fn(&Path);
    let cases: [(&str, &str, Break, &str); 9] = [
        ("f32", "config.json", fifo, "is a FIFO"),
        ("f32", "model.safetensors", fifo, "is a FIFO"),
        ("bf16", "model.safetensors.index.json", fifo, "is a FIFO"),
        ("bf16", "model-00002-of-00002.safetensors", fifo, "is a FIFO"),
        ("f32", "config.json", folder, "is a directory"),
        ("f32", "model.safetensors", folder, "is a directory"),
        ("f32", "model.safetensors", self_loop, "symlink loop"),
        ("f32", "model.safetensors", device, "is a character device"),
        ("f32", "model.safetensors", dangling, "dangling symlink"),
    ];
    for (kind, file, break_it, what) in cases {
        let d = copy_fixture(kind);
        break_it(&d.path().join(file));
        let e = open_err_within(d.path());
        assert_has(&e, &[file, what]);
        assert!(!e.contains("neither"), "{e}");
    }
    // The folder itself.
    let tmp = tempfile::tempdir().unwrap();
    let lp = tmp.path().join("loop");
    symlink(&lp, &lp).unwrap();
    assert_has(&open_err_within(&lp), &["symlink loop"]);
    let f = tmp.path().join("file");
    std::fs::write(&f, b"x").unwrap();
    assert_has(&open_err(&f), &["is a file", "not a checkpoint folder"]);
}

/// Defect 5: observation and noise files that are not regular files are refused without blocking.
#[cfg(unix)]
#[test]
fn special_input_files_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let fifo = tmp.path().join("fifo");
    assert!(std::process::Command::new("mkfifo").arg(&fifo).status().unwrap().success());
    let (f1, f2) = (fifo.clone(), fifo.clone());
    assert_has(
        &within(20, move || Observation::from_file(&f1).unwrap_err().to_string()),
        &["fifo", "is a FIFO"],
    );
    assert_has(
        &within(20, move || acg::observation::read_noise(&f2).unwrap_err().to_string()),
        &["is a FIFO"],
    );
    assert_has(
        &within(20, || Observation::from_file(Path::new("/dev/zero")).unwrap_err().to_string()),
        &["/dev/zero", "is a character device"],
    );
    assert_has(&Observation::from_file(tmp.path()).unwrap_err().to_string(), &["is a directory"]);
}

/// Defect 7: `num_timestep_buckets` is bounded like every other size of the config.
#[test]
fn num_timestep_buckets_is_bounded() {
    let d = copy_fixture("f32");
    let p = d.path().join("config.json");
    let orig = std::fs::read_to_string(&p).unwrap();
    assert!(orig.contains("\"num_timestep_buckets\": 1000"));
    for (v, msg) in [("10000000000000000000", "beyond any supported model"), ("0", "must be positive")] {
        std::fs::write(
            &p,
            orig.replace("\"num_timestep_buckets\": 1000", &format!("\"num_timestep_buckets\": {v}")),
        )
        .unwrap();
        assert_has(&open_err(d.path()), &["config.json", "num_timestep_buckets", msg]);
    }
}

/// The checkpoint's recommended ACG settings: malformed, or not fitting the model, is an error at
/// open; valid ones become the model's defaults.
#[test]
fn recommendation_is_checked_at_open() {
    let d = copy_fixture("f32");
    let p = d.path().join("config.json");
    let orig: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let with = |acg: serde_json::Value| {
        let mut j = orig.clone();
        j["acg"] = acg;
        std::fs::write(&p, j.to_string()).unwrap();
    };
    use serde_json::json;
    for (acg, parts) in [
        (json!({"scale": "x", "blocks": [9]}), vec!["config.json", "acg.scale", "\"x\""]),
        (json!({"blocks": [9]}), vec!["acg.scale"]),
        (json!({"scale": 3.0, "blocks": []}), vec!["acg.blocks", "non-empty"]),
        (json!({"scale": 3.0, "blocks": [-1]}), vec!["acg.blocks"]),
        (json!({"scale": 3.0, "blocks": "9"}), vec!["acg.blocks"]),
        (json!(5), vec!["acg.scale"]),
        (json!({"scale": 3.0, "blocks": [8]}), vec!["`acg` recommendation", "block 8", "cross-attention"]),
        (json!({"scale": 3.0, "blocks": [99]}), vec!["`acg` recommendation", "block 99", "out of range"]),
    ] {
        with(acg);
        assert_has(&open_err(d.path()), &parts);
    }
    with(json!({"scale": 2.5, "blocks": [5]}));
    let info = Checkpoint::open(d.path()).unwrap().spec().info;
    assert_eq!((info.recommended_scale, info.default_acg_blocks), (Some(2.5), vec![5]));
}

/// Defect 3: batch, ensemble and memory bounds of the library (the CLI reaches them too).
#[test]
fn batch_and_memory_limits() {
    let mut p = Policy::load(&model_dir("f32")).unwrap();
    let obs =
        |b: usize| Observation::new(vec![0.5; b * 64], [b, 1, 64], vec![0.0; b * 4], 4, vec![0; b]).unwrap();
    let n = Noise::Seed(0);
    assert_has(&sample_err(&mut p, &obs(4097), &n, Guidance::vanilla()), &["4097 rows", "limit of 4096"]);
    let ens = Guidance { n: 64, ..Guidance::new(acg::GuidanceKind::Ensemble) };
    assert_has(&sample_err(&mut p, &obs(65), &n, ens), &["65 observations × 64 draws = 4160 rows"]);
    let ens = Guidance { n: 65, ..Guidance::new(acg::GuidanceKind::Ensemble) };
    assert_has(&sample_err(&mut p, &obs(1), &n, ens), &["ensemble n must be in 1..=64", "65"]);
    let opts = SampleOptions {
        steps: Some(acg::sampler::MAX_STEPS),
        guidance: Guidance::new(acg::GuidanceKind::Wng),
        ..Default::default()
    };
    // [10 000 steps, 3 blocks, 4096 rows, 17 tokens, 64] of WNG noise: ~1 TiB, refused before allocating.
    assert_has(
        &p.sample(&obs(4096), &n, &opts).unwrap_err().to_string(),
        &["needs about", "GiB of working memory"],
    );
    let opts = SampleOptions { steps: Some(10_001), guidance: Guidance::vanilla(), ..Default::default() };
    assert_has(&p.sample(&obs(1), &n, &opts).unwrap_err().to_string(), &["steps must be at most 10000"]);
    // Sizes whose product overflows are refused, not wrapped.
    let e = obs(1).with_uncond(vec![], 1 << 58).unwrap_err().to_string();
    assert_has(&e, &["vl_embeds_uncond holds 0 values"]);
    let e = Observation::new(vec![], [1 << 32, 1 << 32, 1], vec![], 0, vec![]).unwrap_err().to_string();
    assert_has(&e, &["more than can be addressed"]);
}

/// Defect 8: `--device auto` reads the host weights once (it used to clone them while trying the
/// GPU); a fallback to the CPU after a failed GPU upload may read them a second time, never hold two.
#[test]
fn auto_device_reads_the_weights_once() {
    use acg::device::{AnyPolicy, DeviceChoice};
    let ck = Checkpoint::open(&model_dir("f32")).unwrap();
    for choice in [DeviceChoice::Cpu, DeviceChoice::Auto] {
        let mut reads = 0;
        let (policy, _note) = AnyPolicy::new(
            &mut || {
                reads += 1;
                ck.load()
            },
            choice,
            &Default::default(),
        )
        .unwrap();
        assert_eq!(reads, 1, "{choice:?} read the weights {reads} times");
        assert_eq!(policy.info().horizon, 16);
    }
}

// ---- issue 17: defects of the hostile-input run (each failed before its fix) ----

/// A LeRobot `type` the engine does not run is named, with the known ones, instead of "no
/// `model_type` and no `action_head_cfg`".
#[test]
fn an_unknown_policy_type_is_named() {
    let d = tempfile::tempdir().unwrap();
    std::fs::write(d.path().join("config.json"), r#"{"type": "smolvla2", "chunk_size": 50}"#).unwrap();
    let msg = open_err(d.path());
    assert_has(&msg, &["config.json", "`type` = \"smolvla2\"", "smolvla, pi0, pi05, groot"]);
    assert!(!msg.contains("model_type"), "{msg}");
}

/// An unknown key inside config.json's `acg` object (a typo) is an error, not silently ignored.
#[test]
fn an_unknown_key_of_the_recommendation_is_an_error() {
    let d = copy_fixture("f32");
    let p = d.path().join("config.json");
    let mut j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    j["acg"] = serde_json::json!({"scale": 3.0, "blocks": [5], "sclae": 2.0});
    std::fs::write(&p, j.to_string()).unwrap();
    assert_has(&open_err(d.path()), &["config.json", "unknown key `acg.sclae`", "scale and blocks"]);
}

/// A prefix observation (SmolVLA, π0, π0.5) without `prefix_keys` names `prefix_keys`, not GR00T's
/// `vl_embeds`.
#[test]
fn a_prefix_observation_without_keys_names_them() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("obs.safetensors");
    acg::observation::write_f32(&p, "prefix_values", &[1, 1, 2, 1, 2], &[0.0; 4]).unwrap();
    let msg = Observation::from_file(&p).unwrap_err().to_string();
    assert_has(&msg, &["obs.safetensors", "`prefix_keys`", "missing", "prefix_values"]);
    assert!(!msg.contains("vl_embeds"), "{msg}");
}
