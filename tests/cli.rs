//! The CLI contract: other tools drive `acg`, so flags, files, exit codes and stderr are tested.

mod common;

use std::path::Path;
use std::process::{Command, Output};

use common::{cases, fixtures, model_dir, rel_l2};

fn acg(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_acg")).args(args).output().expect("run acg")
}

fn read_actions(p: &Path) -> (Vec<f32>, Vec<usize>) {
    let bytes = std::fs::read(p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let v = st.tensor("actions").unwrap();
    assert_eq!(v.dtype(), safetensors::Dtype::F32);
    (
        v.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
        v.shape().to_vec(),
    )
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Exits non-zero with exactly one line on stderr that contains every `part`.
fn assert_one_line_error(out: &Output, parts: &[&str]) {
    assert!(!out.status.success(), "expected failure, got success");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "stderr is not one line: {err:?}");
    for p in parts {
        assert!(err.contains(p), "stderr `{err}` does not mention `{p}`");
    }
}

#[test]
fn sample_matches_pytorch_through_files() {
    let tmp = tempfile::tempdir().unwrap();
    let all = cases();
    for (case, extra) in [
        ("acg_b1", vec![]),
        ("vanilla_b2", vec!["--guidance", "vanilla"]),
        ("incoherent_b1", vec!["--guidance", "incoherent"]),
    ] {
        let c = all.iter().find(|c| c.name == case).unwrap();
        let obs = if c.obs.batch == 1 { "b1" } else { "b2" };
        let out = tmp.path().join(format!("{case}.safetensors"));
        let (obs_p, noise_p) = (
            fixtures().join(format!("obs_{obs}.safetensors")),
            fixtures().join(format!("noise_{obs}.safetensors")),
        );
        // The standalone files hold the case's inputs.
        assert_eq!(acg::Observation::from_file(&obs_p).unwrap(), c.obs);
        let m = model_dir("f32");
        let mut args = vec![
            "sample",
            "--model",
            s(&m),
            "--input",
            s(&obs_p),
            "--noise",
            s(&noise_p),
            "--out",
            s(&out),
            "--device",
            "cpu",
        ];
        args.extend(extra);
        let o = acg(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(stdout.contains("ATV") && stdout.contains("JerkRMS"), "{stdout}");
        let (got, shape) = read_actions(&out);
        assert_eq!(shape, vec![c.obs.batch, 16, 8]);
        assert!(rel_l2(&got, &c.expected) <= 1e-4, "{case}");
    }
}

#[test]
fn seeded_noise_is_reproducible() {
    let tmp = tempfile::tempdir().unwrap();
    let obs = fixtures().join("obs_b1.safetensors");
    let run = |seed: &str, name: &str| {
        let out = tmp.path().join(name);
        let o = acg(&[
            "sample",
            "--model",
            s(&model_dir("f32")),
            "--input",
            s(&obs),
            "--out",
            s(&out),
            "--seed",
            seed,
            "--steps",
            "4",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        read_actions(&out).0
    };
    let (a, b, c) = (run("5", "a"), run("5", "b"), run("6", "c"));
    assert_eq!(a, b);
    assert!(rel_l2(&a, &c) > 1e-2);
}

#[test]
fn errors_are_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let obs = fixtures().join("obs_b1.safetensors");
    let out = tmp.path().join("out.safetensors");
    let m = model_dir("f32");
    let base = |extra: &[&str]| {
        let mut a = vec!["sample", "--model", s(&m), "--input", s(&obs), "--out", s(&out)];
        a.extend_from_slice(extra);
        acg(&a)
    };
    assert_one_line_error(&base(&["--blocks", "7,8"]), &["block 8", "self-attention"]);
    assert_one_line_error(&base(&["--blocks", "99"]), &["block 99", "out of range"]);
    assert_one_line_error(&base(&["--guidance", "cfgz"]), &["unknown guidance `cfgz`"]);
    assert_one_line_error(&base(&["--scale", "nan"]), &["finite"]);
    assert_one_line_error(&base(&["--steps", "0"]), &["steps"]);
    assert_one_line_error(&base(&["--device", "tpu"]), &["unknown device `tpu`"]);
    assert_one_line_error(&base(&["--bogus"]), &["--bogus"]);
    assert_one_line_error(
        &base(&["--noise", s(&fixtures().join("noise_b2.safetensors"))]),
        &["noise", "[2, 16, 8]", "expected [1, 16, 8]"],
    );
    assert_one_line_error(
        &acg(&["sample", "--model", "/nonexistent", "--input", s(&obs), "--out", s(&out)]),
        &["/nonexistent"],
    );
    assert_one_line_error(&acg(&["info", "--model", s(&fixtures())]), &["tiny/config.json", "No such file"]);
    // The input is never overwritten.
    let copy = tmp.path().join("obs.safetensors");
    std::fs::copy(&obs, &copy).unwrap();
    let before = std::fs::read(&copy).unwrap();
    assert_one_line_error(
        &acg(&["sample", "--model", s(&m), "--input", s(&copy), "--out", s(&copy)]),
        &["would overwrite the input"],
    );
    assert_eq!(std::fs::read(&copy).unwrap(), before);
    assert!(!out.exists(), "a failed run wrote its output");
}

#[test]
fn info_describes_the_checkpoint() {
    let o = acg(&["info", "--model", s(&model_dir("bf16"))]);
    assert!(o.status.success());
    let t = String::from_utf8_lossy(&o.stdout);
    for p in [
        "BF16",
        "embodiments E = 4",
        "16 blocks",
        "model-00002-of-00002.safetensors",
        "[1, 3, 5, 7, 9, 11, 13, 15]",
    ] {
        assert!(t.contains(p), "info lacks `{p}`:\n{t}");
    }
}

#[test]
fn bench_json_lines() {
    let o = acg(&[
        "bench",
        "--synthetic",
        "tiny",
        "--steps",
        "2",
        "--vl-tokens",
        "5",
        "--reps",
        "2",
        "--json",
        "--guidance",
        "vanilla,acg,acg-sequential",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines: Vec<serde_json::Value> =
        String::from_utf8_lossy(&o.stdout).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 3);
    for (l, g) in lines.iter().zip(["vanilla", "acg", "acg-sequential"]) {
        assert_eq!(l["guidance"], g);
        assert_eq!(l["steps"], 2);
        assert_eq!(l["batch"], 1);
        assert_eq!(l["vl_tokens"], 5);
        assert!(l["device"].as_str().unwrap().starts_with("cpu"));
        assert_eq!(l["precision"], "f32");
        assert!(
            l["p50_ms"].as_f64().unwrap() > 0.0
                && l["p95_ms"].as_f64().unwrap() >= l["p50_ms"].as_f64().unwrap()
        );
    }
}

#[test]
fn precision_flags() {
    let tmp = tempfile::tempdir().unwrap();
    let c = cases().into_iter().find(|c| c.name == "acg_b1").unwrap();
    let out = tmp.path().join("bf16.safetensors");
    let (obs, noise) = (fixtures().join("obs_b1.safetensors"), fixtures().join("noise_b1.safetensors"));
    let m = model_dir("f32");
    let run = |device: &str, precision: &str| {
        acg(&[
            "sample",
            "--model",
            s(&m),
            "--input",
            s(&obs),
            "--noise",
            s(&noise),
            "--out",
            s(&out),
            "--device",
            device,
            "--precision",
            precision,
        ])
    };
    // bf16 on the CPU: close to PyTorch f32, but not its f32 result.
    let o = run("cpu", "bf16");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let err = rel_l2(&read_actions(&out).0, &c.expected);
    assert!(err <= 5e-3 && err > 1e-6, "bf16 rel L2 {err:e}");
    // Each backend's 16-bit format named for the other backend is an error, not a silent f32 run.
    assert_one_line_error(&run("gpu", "bf16"), &["--precision bf16", "CPU", "f16"]);
    assert_one_line_error(&run("cpu", "f16"), &["--precision f16", "GPU", "bf16"]);
    assert_one_line_error(&run("cpu", "int8"), &["int8", "f32", "bf16"]);
    // The bench reports the precision.
    let o = acg(&[
        "bench",
        "--synthetic",
        "tiny",
        "--steps",
        "2",
        "--vl-tokens",
        "5",
        "--reps",
        "1",
        "--json",
        "--guidance",
        "vanilla",
        "--precision",
        "bf16",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let l: serde_json::Value = serde_json::from_str(String::from_utf8_lossy(&o.stdout).trim()).unwrap();
    assert_eq!(l["precision"], "bf16");
    assert!(l["device"].as_str().unwrap().contains("bf16"), "{l}");
}

#[test]
fn demo_runs_without_arguments() {
    let o = acg(&["demo"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = String::from_utf8_lossy(&o.stdout);
    for p in ["vanilla", "acg", "incoherent", "JerkRMS", "ATV", "ms/chunk"] {
        assert!(t.contains(p), "demo output lacks `{p}`:\n{t}");
    }
}
