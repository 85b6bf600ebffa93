//! The CLI contract: other tools drive `acg`, so flags, files, exit codes and stderr are tested.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use common::{cases, copy_fixture, fixtures, model_dir, rel_l2};

/// Runs `acg` in `dir` (default: here), failing the test if it runs past `secs`: a read that
/// blocks must fail a test, not hang the suite.
fn acg_in(dir: Option<&Path>, args: &[&str], secs: u64) -> Output {
    let logs = tempfile::tempdir().unwrap();
    let (o, e) = (logs.path().join("stdout"), logs.path().join("stderr"));
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_acg"));
    cmd.args(args).stdout(std::fs::File::create(&o).unwrap()).stderr(std::fs::File::create(&e).unwrap());
    if let Some(d) = dir {
        cmd.current_dir(d);
    }
    let mut child = cmd.spawn().expect("run acg");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(secs) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("acg {args:?} hung: killed after {secs} s");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    Output { status, stdout: std::fs::read(&o).unwrap(), stderr: std::fs::read(&e).unwrap() }
}

fn acg(args: &[&str]) -> Output {
    acg_in(None, args, 600)
}

/// For commands that must fail fast.
fn acg_quick(args: &[&str]) -> Output {
    acg_in(None, args, 120)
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

/// Exits with status 1 or 2 (an error, not a panic or a signal) and exactly one line on stderr
/// that contains every `part`.
fn assert_one_line_error(out: &Output, parts: &[&str]) {
    assert!(!out.status.success(), "expected failure, got success");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(matches!(out.status.code(), Some(1 | 2)), "not a clean error exit ({}): {err}", out.status);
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
    assert_one_line_error(&run("gpu", "bf16"), &["precision bf16", "CPU", "f16"]);
    assert_one_line_error(&run("cpu", "f16"), &["precision f16", "GPU", "bf16"]);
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
    // The shipped model's recommended ACG settings (config.json `acg`) are the demo's.
    for p in ["vanilla", "acg", "incoherent", "JerkRMS", "ATV", "ms/chunk", "ACG s = 3, blocks [9]"] {
        assert!(t.contains(p), "demo output lacks `{p}`:\n{t}");
    }
}

// ---- issue 7: a hostile user's inputs (each test names the defect it covers) ----

fn sample_args<'a>(model: &'a Path, input: &'a Path, out: &'a Path) -> Vec<&'a str> {
    vec!["sample", "--model", s(model), "--input", s(input), "--out", s(out)]
}

fn with<'a>(mut base: Vec<&'a str>, extra: &[&'a str]) -> Vec<&'a str> {
    base.extend_from_slice(extra);
    base
}

fn snapshot(files: &[&Path]) -> Vec<Vec<u8>> {
    files.iter().map(|p| std::fs::read(p).unwrap()).collect()
}

fn mkfifo(p: &Path) {
    assert!(Command::new("mkfifo").arg(p).status().unwrap().success(), "mkfifo {}", p.display());
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Defect 1: an output never replaces a file the command reads — the model's config, index and
/// shards, the input, the noise — however it is named (hard link, symlink); the files stay intact.
#[cfg(unix)]
#[test]
fn outputs_never_overwrite_an_input() {
    let tmp = tempfile::tempdir().unwrap();
    let m = copy_fixture("f32");
    let sharded = copy_fixture("bf16");
    let obs = tmp.path().join("obs.safetensors");
    let noise = tmp.path().join("noise.safetensors");
    std::fs::copy(fixtures().join("obs_b1.safetensors"), &obs).unwrap();
    std::fs::copy(fixtures().join("noise_b1.safetensors"), &noise).unwrap();
    let hard = tmp.path().join("hard.safetensors");
    let soft = tmp.path().join("soft.safetensors");
    std::fs::hard_link(&obs, &hard).unwrap();
    std::os::unix::fs::symlink(&obs, &soft).unwrap();
    let cfg_link = tmp.path().join("cfg.svg");
    std::fs::hard_link(m.path().join("config.json"), &cfg_link).unwrap();
    let weights_link = tmp.path().join("weights.png");
    std::fs::hard_link(m.path().join("model.safetensors"), &weights_link).unwrap();
    let (mp, sp) = (m.path(), sharded.path());
    let watched: Vec<PathBuf> =
        [mp.join("config.json"), mp.join("model.safetensors"), obs.clone(), noise.clone()]
            .into_iter()
            .chain(std::fs::read_dir(sp).unwrap().map(|e| e.unwrap().path()))
            .collect();
    let before = snapshot(&watched.iter().map(PathBuf::as_path).collect::<Vec<_>>());
    let targets: Vec<(&Path, PathBuf)> = vec![
        (mp, mp.join("model.safetensors")),
        (mp, mp.join("config.json")),
        (mp, obs.clone()),
        (mp, hard.clone()),
        (mp, soft.clone()),
        (mp, noise.clone()),
        (mp, cfg_link.clone()),
        (sp, sp.join("model.safetensors.index.json")),
        (sp, sp.join("model-00001-of-00002.safetensors")),
        (sp, sp.join("model-00002-of-00002.safetensors")),
    ];
    for (model, out) in &targets {
        let args = with(sample_args(model, &obs, out), &["--noise", s(&noise), "--device", "cpu"]);
        assert_one_line_error(&acg_quick(&args), &["would overwrite the input"]);
    }
    for plot in [&cfg_link, &weights_link] {
        let o = acg_quick(&["eval", "--model", s(mp), "--episodes", "1", "--seeds", "1", "--plot", s(plot)]);
        assert_one_line_error(&o, &["--plot", "would overwrite the input", "a file of the model"]);
    }
    assert!(
        before == snapshot(&watched.iter().map(PathBuf::as_path).collect::<Vec<_>>()),
        "an input changed"
    );
}

/// Defect 2: outputs are written to a temporary file and renamed into place, so an existing output
/// is replaced whole (a hard link to the old file keeps the old bytes, which an in-place write
/// would have changed) and no temporary file is left behind.
#[test]
fn outputs_are_replaced_atomically() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let out = t.join("actions.safetensors");
    let (svg, png) = (t.join("fig.svg"), t.join("fig.png"));
    for (p, link) in [(&out, "old-actions"), (&svg, "old-svg"), (&png, "old-png")] {
        std::fs::write(p, b"old").unwrap();
        std::fs::hard_link(p, t.join(link)).unwrap();
    }
    let obs = fixtures().join("obs_b1.safetensors");
    let o = acg(&with(sample_args(&model_dir("f32"), &obs, &out), &["--steps", "2", "--device", "cpu"]));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(read_actions(&out).1, vec![1, 16, 8]);
    for fig in [&svg, &png] {
        let o = acg(&[
            "eval",
            "--model",
            s(&model_dir("f32")),
            "--episodes",
            "1",
            "--seeds",
            "1",
            "--guidance",
            "vanilla",
            "--device",
            "cpu",
            "--plot",
            s(fig),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    assert!(std::fs::read_to_string(&svg).unwrap().contains("<svg"));
    assert_eq!(&std::fs::read(&png).unwrap()[..4], b"\x89PNG");
    for link in ["old-actions", "old-svg", "old-png"] {
        assert_eq!(std::fs::read(t.join(link)).unwrap(), b"old", "{link} was written in place");
    }
    let mut names: Vec<String> = std::fs::read_dir(t)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["actions.safetensors", "fig.png", "fig.svg", "old-actions", "old-png", "old-svg"]);
}

/// Defect 3: extreme values that clap accepts are refused with one line — never a panic, an abort
/// or an attempt to allocate terabytes.
#[test]
fn extreme_values_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out.safetensors");
    let (m, obs) = (model_dir("f32"), fixtures().join("obs_b1.safetensors"));
    let max = "18446744073709551615";
    for (extra, parts) in [
        (vec!["--steps", "1000000000000"], vec!["steps must be at most 10000"]),
        (vec!["--steps", max], vec!["steps must be at most 10000"]),
        (vec!["--steps", "10001"], vec!["steps must be at most 10000"]),
        (vec!["--guidance", "smooth-action", "--sigma", "1e30"], vec!["filter radius", "action horizon"]),
        (vec!["--guidance", "smooth-feature", "--sigma", "1e9"], vec!["filter radius", "token count"]),
        (vec!["--guidance", "smooth-action", "--sigma", "inf"], vec!["sigma must be a finite non-negative"]),
        (vec!["--guidance", "wng", "--sigma", "NaN"], vec!["sigma must be a finite non-negative"]),
        (vec!["--scale", "inf"], vec!["scale must be finite"]),
        (vec!["--scale", "1e39"], vec!["scale must be finite"]),
        (vec!["--guidance", "ensemble", "--n", max], vec!["ensemble n must be in 1..=64"]),
        (vec!["--guidance", "ensemble", "--n", "0"], vec!["ensemble n must be in 1..=64"]),
        (vec!["--blocks", max], vec!["out of range"]),
        (vec!["--blocks", "99999999999999999999999"], vec!["not a non-negative integer"]),
        (vec!["--dt", "1e-400"], vec!["--dt must be a positive number"]),
        (vec!["--dt", "inf"], vec!["--dt must be a positive number"]),
    ] {
        assert_one_line_error(&acg_quick(&with(sample_args(&m, &obs, &out), &extra)), &parts);
    }
    assert!(!out.exists());
    let bench = |extra: &[&str]| acg_quick(&with(vec!["bench", "--synthetic", "tiny"], extra));
    for (flag, values) in [
        ("--steps", vec!["0", "10001", "1000000000000", max]),
        ("--reps", vec!["0", "10001", max]),
        ("--batch", vec!["0", "4097", max]),
        ("--vl-tokens", vec!["0", "16385", max]),
    ] {
        for v in values {
            assert_one_line_error(&bench(&[flag, v]), &[flag, "must be in 1..="]);
        }
    }
    // The largest sizes allowed, with CFG's second copy of the VL tokens: ~800 GB, refused up front.
    let o = acg_quick(&[
        "bench",
        "--synthetic",
        "n1-2b",
        "--batch",
        "4096",
        "--vl-tokens",
        "16384",
        "--guidance",
        "cfg",
    ]);
    assert_one_line_error(&o, &["need about", "of memory, more than the"]);
    for (extra, parts) in [
        (vec!["--episodes", "1099511627776"], vec!["--episodes must be in 1..=100000"]),
        (vec!["--episodes", "0"], vec!["--episodes must be in 1..=100000"]),
        (vec!["--seeds", "0"], vec!["--seeds must be in 1..=1000"]),
        (vec!["--seeds", max], vec!["--seeds must be in 1..=1000"]),
        (vec!["--first-seed", max], vec!["--first-seed must be at most 1000000"]),
        (vec!["--steps", max], vec!["steps must be at most 10000"]),
        (vec!["--guidance", "ensemble", "--n", "65"], vec!["ensemble n must be in 1..=64"]),
    ] {
        let o = acg_quick(&with(vec!["eval"], &extra));
        assert_one_line_error(&o, &parts);
        assert!(o.stdout.is_empty(), "eval printed before its error: {}", stdout(&o));
    }
}

/// Defect 3: an input file larger than the memory available is refused before it is read (a
/// B = 1 000 000 observation used to abort under a memory limit).
#[cfg(target_os = "linux")]
#[test]
fn an_input_larger_than_memory_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let big = tmp.path().join("big.safetensors");
    let n: u64 = 1_000_000 * 16 * 64 * 4;
    common::write_raw(
        &big,
        &format!(r#"{{"vl_embeds":{{"dtype":"F32","shape":[1000000,16,64],"data_offsets":[0,{n}]}}}}"#),
        &[],
    );
    // Sparse: 4 GB of zeros that take no disk.
    let f = std::fs::OpenOptions::new().write(true).open(&big).unwrap();
    f.set_len(f.metadata().unwrap().len() + n).unwrap();
    let out = tmp.path().join("out.safetensors");
    let o = Command::new("sh")
        .args(["-c", "ulimit -v 3000000 && exec \"$0\" \"$@\"", env!("CARGO_BIN_EXE_acg")])
        .args(sample_args(&model_dir("f32"), &big, &out))
        .args(["--device", "cpu"])
        .output()
        .unwrap();
    assert_one_line_error(&o, &["big.safetensors", "3.8 GiB", "of memory, more than the", "available"]);
    assert!(!out.exists());
}

/// Defects 4 and 6: non-finite actions are an error naming the step and the guidance, nothing is
/// written, and the `--device auto` note (the default device) does not precede the error line.
#[test]
fn non_finite_actions_are_not_written() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out.safetensors");
    let o = acg_quick(&with(
        sample_args(&model_dir("f32"), &fixtures().join("obs_b1.safetensors"), &out),
        &["--scale", "3e38"],
    ));
    assert_one_line_error(&o, &["non-finite", "at step", "`acg`", "s = 3000"]);
    assert!(!out.exists(), "non-finite actions were written");
}

/// Defect 5: a FIFO, a device, a folder or a symlink loop named as an input is refused at once,
/// saying what it is (a FIFO as --input or as config.json used to block forever).
#[cfg(unix)]
#[test]
fn special_files_are_refused_without_hanging() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let (fifo, lp) = (t.join("fifo"), t.join("loop"));
    mkfifo(&fifo);
    std::os::unix::fs::symlink(&lp, &lp).unwrap();
    let out = t.join("out.safetensors");
    let (m, obs) = (model_dir("f32"), fixtures().join("obs_b1.safetensors"));
    let zero = Path::new("/dev/zero");
    for (input, what) in [
        (&fifo, "is a FIFO"),
        (&zero.to_path_buf(), "is a character device"),
        (&t.to_path_buf(), "is a directory"),
        (&lp, "symlink loop"),
    ] {
        assert_one_line_error(&acg_in(None, &sample_args(&m, input, &out), 60), &[s(input), what]);
        let o = acg_in(None, &with(sample_args(&m, &obs, &out), &["--noise", s(input)]), 60);
        assert_one_line_error(&o, &[s(input), what]);
    }
    let ck = copy_fixture("f32");
    std::fs::remove_file(ck.path().join("config.json")).unwrap();
    mkfifo(&ck.path().join("config.json"));
    assert_one_line_error(
        &acg_in(None, &["info", "--model", s(ck.path())], 60),
        &["config.json", "is a FIFO"],
    );
    let o = acg_in(None, &sample_args(ck.path(), &obs, &out), 60);
    assert_one_line_error(&o, &["config.json", "is a FIFO"]);
    let ck = copy_fixture("f32");
    std::fs::remove_file(ck.path().join("model.safetensors")).unwrap();
    std::fs::create_dir(ck.path().join("model.safetensors")).unwrap();
    assert_one_line_error(
        &acg_in(None, &["info", "--model", s(ck.path())], 60),
        &["model.safetensors", "is a directory"],
    );
    assert!(!out.exists());
}

/// Defect 6: everything is checked before any output — no device note, banner or progress line
/// precedes an error — including that the outputs' folders take files.
#[cfg(unix)]
#[test]
fn errors_come_before_any_output() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    std::fs::create_dir(t.join("dir.svg")).unwrap();
    let ro = t.join("read-only.svg");
    std::fs::write(&ro, b"x").unwrap();
    let mut perm = std::fs::metadata(&ro).unwrap().permissions();
    perm.set_readonly(true);
    std::fs::set_permissions(&ro, perm).unwrap();
    let nowhere = t.join("no/such/folder/x.svg");
    // /sys takes no new files, not even from root (CI runs as root, where a chmod 555 folder would not do).
    let sys = Path::new("/sys/acg-test.svg");
    let eval = |extra: &[&str]| acg_quick(&with(vec!["eval", "--episodes", "1", "--seeds", "1"], extra));
    for (extra, parts) in [
        (vec!["--plot", s(&nowhere)], vec!["--plot", "does not exist"]),
        (vec!["--plot", s(&t.join("fig.txt"))], vec!["unknown figure format `txt`"]),
        (vec!["--plot", s(&t.join("dir.svg"))], vec!["is a directory"]),
        (vec!["--plot", s(&ro)], vec!["read-only"]),
        (vec!["--plot", s(sys)], vec!["cannot create files in the folder /sys"]),
        (vec!["--blocks", "8"], vec!["block 8", "cross-attention"]),
        (vec!["--guidance", "vanilla,bogus"], vec!["unknown guidance `bogus`"]),
        (vec!["--task", "nope"], vec!["nope"]),
        (vec!["--device", "tpu"], vec!["unknown device `tpu`"]),
        (vec!["--precision", "f8"], vec!["f8"]),
    ] {
        let o = eval(&extra);
        assert_one_line_error(&o, &parts);
        assert!(o.stdout.is_empty(), "{}", stdout(&o));
    }
    let (m, obs) = (model_dir("f32"), fixtures().join("obs_b1.safetensors"));
    for out in [nowhere.with_extension("st"), sys.with_extension("st"), ro.clone(), t.join("dir.svg")] {
        let o = acg_quick(&sample_args(&m, &obs, &out));
        assert_one_line_error(&o, &["--out"]);
        assert!(o.stdout.is_empty());
    }
    // The demo writes its figure to the working folder: one that takes no files fails up front.
    let o = acg_in(Some(Path::new("/sys")), &["demo"], 120);
    assert_one_line_error(&o, &["acg-demo.svg", "cannot create files"]);
    assert!(o.stdout.is_empty(), "{}", stdout(&o));
}

/// Defect 7: negative numbers reach validation instead of being taken for flags.
#[test]
fn negative_numbers_reach_validation() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out.safetensors");
    let base = || sample_args_owned(&out);
    let o = acg(&with(
        base().iter().map(String::as_str).collect(),
        &["--scale", "-1", "--steps", "2", "--device", "cpu"],
    ));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout(&o).contains("s = -1"), "{}", stdout(&o));
    for (extra, parts) in [
        (
            vec!["--guidance", "smooth-action", "--sigma", "-1"],
            vec!["sigma must be a finite non-negative number, found -1"],
        ),
        (vec!["--guidance", "wng", "--sigma=-0.5"], vec!["found -0.5"]),
        (vec!["--dt", "-1"], vec!["--dt must be a positive number of seconds, found -1"]),
        (vec!["--blocks", "-1"], vec!["`-1` is not a non-negative integer"]),
        (vec!["--steps", "-1"], vec!["--steps", "-1"]),
        (vec!["--n", "-3"], vec!["--n", "-3"]),
    ] {
        assert_one_line_error(&acg_quick(&with(base().iter().map(String::as_str).collect(), &extra)), &parts);
    }
    let o = acg_quick(&["eval", "--first-seed", "-1"]);
    assert_one_line_error(&o, &["--first-seed", "-1"]);
}

fn sample_args_owned(out: &Path) -> Vec<String> {
    let (m, obs) = (model_dir("f32"), fixtures().join("obs_b1.safetensors"));
    sample_args(&m, &obs, out).into_iter().map(String::from).collect()
}

/// Defect 7: control characters in names (from a file or the command line) are escaped: the
/// error stays one line and prints no raw control character.
#[test]
fn control_characters_stay_escaped() {
    let ck = copy_fixture("f32");
    let p = ck.path().join("model.safetensors");
    let (h, d) = common::read_raw(&p);
    let mut v: serde_json::Value = serde_json::from_str(&h).unwrap();
    let n = d.len();
    v["action_head.bad\u{0}\nname\u{1b}[2J"] =
        serde_json::json!({"dtype": "F32", "shape": [0], "data_offsets": [n, n]});
    common::write_raw(&p, &v.to_string(), &d);
    let from_file = acg_quick(&["info", "--model", s(ck.path())]);
    assert_one_line_error(&from_file, &["action_head.bad\\0\\nname\\u{1b}[2J"]);
    let from_args = acg_quick(&["eval", "--guidance", "x\ny\u{1b}"]);
    assert_one_line_error(&from_args, &["unknown guidance `x y\\u{1b}`"]);
    for o in [&from_file, &from_args] {
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!err.trim_end().chars().any(char::is_control), "{err:?}");
    }
}

/// `--help` of every command that takes a guidance lists every kind, one line each.
#[test]
fn help_lists_every_guidance_kind() {
    for cmd in ["sample", "bench", "eval"] {
        let o = acg_quick(&[cmd, "--help"]);
        assert!(o.status.success());
        let t = stdout(&o);
        for k in acg::GuidanceKind::ALL {
            let line = t.lines().find(|l| l.trim_start().starts_with(&format!("{} ", k.name())));
            let line = line.unwrap_or_else(|| panic!("`acg {cmd} --help` does not list `{k}`:\n{t}"));
            assert!(line.contains(k.summary()), "{line}");
        }
        for flag in ["--guidance", "--scale", "--blocks", "--sigma", "--n", "--device", "--precision"] {
            assert!(t.contains(flag), "`acg {cmd} --help` lacks {flag}");
        }
    }
}

/// The checkpoint's recommended ACG settings are the default of sample, bench and eval alike
/// (the demo's are checked in `demo_runs_without_arguments`); flags override them.
#[test]
fn recommended_settings_are_every_commands_default() {
    let ck = copy_fixture("f32");
    let p = ck.path().join("config.json");
    let mut j: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    j["acg"] = serde_json::json!({"scale": 2.5, "blocks": [5]});
    std::fs::write(&p, j.to_string()).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out.safetensors");
    let obs = fixtures().join("obs_b1.safetensors");
    let sample = |extra: &[&str]| {
        let o = acg(&with(
            sample_args(ck.path(), &obs, &out),
            &with(vec!["--steps", "2", "--device", "cpu"], extra),
        ));
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        stdout(&o)
    };
    assert!(sample(&[]).contains("acg, s = 2.5, blocks [5]"));
    assert!(sample(&["--scale", "4", "--blocks", "7"]).contains("acg, s = 4, blocks [7]"));
    let o = acg(&[
        "bench",
        "--model",
        s(ck.path()),
        "--steps",
        "1",
        "--reps",
        "1",
        "--vl-tokens",
        "3",
        "--json",
        "--guidance",
        "acg",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let line: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!((line["scale"].as_f64(), line["blocks"].clone()), (Some(2.5), serde_json::json!([5])));
    let o = acg(&[
        "eval",
        "--model",
        s(ck.path()),
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--guidance",
        "acg",
        "--device",
        "cpu",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout(&o).contains("acg s=2.5 [5]"), "{}", stdout(&o));
}

/// GR00T-N1.5/N1.6/N1.7 through the CLI: `info` names the variant and its pieces; `sample` reads an
/// OBS file with masks (and `_uncond` masks for cfg), on the Isaac-GR00T and LeRobot layouts, and
/// matches the upstream head; a missing mask is one clear line.
#[test]
fn variants_through_the_cli() {
    let info = |dir: &Path| {
        let o = acg(&["info", "--model", s(dir)]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).to_string()
    };
    let t = info(&common::variant_fixtures("n1_5").join("lerobot"));
    for p in [
        "GR00T-N1.5",
        "LeRobot saved policy",
        "_groot_model.action_head.",
        "4 future tokens",
        "2 blocks, 2 heads × 10",
    ] {
        assert!(t.contains(p), "info lacks `{p}`:\n{t}");
    }
    let t = info(&common::variant_fixtures("n1_7").join("f32"));
    for p in [
        "GR00T-N1.7",
        "non-image tokens: blocks [0, 4, 8]",
        "image tokens: blocks [2, 6, 10]",
        "need vl_attention_mask and image_mask",
        "blocks [5, 7] (the engine's defaults)",
    ] {
        assert!(t.contains(p), "info lacks `{p}`:\n{t}");
    }
    assert!(info(&common::variant_fixtures("n1_6").join("bf16")).contains("mask_token: present"));

    let tmp = tempfile::tempdir().unwrap();
    for (v, case, model, extra) in [
        ("n1_6", "masked_acg", "f32", vec![]),
        ("n1_7", "cfg_s2", "f32", vec!["--guidance", "cfg", "--scale", "2"]),
        ("n1_7", "lerobot_acg", "lerobot", vec![]),
        ("n1_5", "bf16_vanilla", "bf16", vec!["--guidance", "vanilla"]),
    ] {
        let c = common::variant_cases(v, "cases").into_iter().find(|c| c.name == case).unwrap();
        let obs = tmp.path().join(format!("{v}_{case}_obs.safetensors"));
        let noise = tmp.path().join(format!("{v}_{case}_noise.safetensors"));
        let out = tmp.path().join(format!("{v}_{case}_out.safetensors"));
        c.obs.save(&obs).unwrap();
        let b = c.obs.batch;
        let shape = {
            let info = acg::checkpoint::Checkpoint::open(&common::variant_fixtures(v).join(model))
                .unwrap()
                .spec()
                .info;
            vec![b, info.horizon, info.action_dim]
        };
        acg::observation::write_f32(&noise, "noise", &shape, &c.noise).unwrap();
        let dir = common::variant_fixtures(v).join(model);
        let mut args = vec![
            "sample",
            "--model",
            s(&dir),
            "--input",
            s(&obs),
            "--noise",
            s(&noise),
            "--out",
            s(&out),
            "--device",
            "cpu",
        ];
        args.extend(extra.iter().copied());
        let o = acg(&args);
        assert!(o.status.success(), "{v} {case}: {}", String::from_utf8_lossy(&o.stderr));
        let (got, got_shape) = read_actions(&out);
        assert_eq!(got_shape, shape);
        let err = rel_l2(&got, &c.expected);
        assert!(err <= 1e-4, "{v} {case}: rel L2 {err:.3e}");
    }
    // An N1.6 observation without image_mask.
    let c = common::variant_cases("n1_6", "cases").into_iter().find(|c| c.name == "vanilla").unwrap();
    let mut o = c.obs.clone();
    o.image_mask = None;
    let obs = tmp.path().join("nomask.safetensors");
    o.save(&obs).unwrap();
    let out = tmp.path().join("nomask_out.safetensors");
    let dir = common::variant_fixtures("n1_6").join("f32");
    assert_one_line_error(
        &acg_quick(&["sample", "--model", s(&dir), "--input", s(&obs), "--out", s(&out), "--device", "cpu"]),
        &["GR00T-N1.6", "`image_mask`"],
    );
    assert!(!out.exists());
}

// ---- issue 11: Self-GAD's prior in `sample`, receding horizon and sweeps in `eval` ----

/// A prior case's observation, noise and prior as the files `sample` reads.
fn prior_case_files(dir: &Path, c: &common::Case) -> (PathBuf, PathBuf, PathBuf) {
    let (obs, noise, prior) =
        (dir.join("obs.safetensors"), dir.join("noise.safetensors"), dir.join("prior.safetensors"));
    c.obs.save(&obs).unwrap();
    let shape = [c.obs.batch, 16, 8];
    acg::observation::write_f32(&noise, "noise", &shape, &c.noise).unwrap();
    acg::observation::write_f32(&prior, "prior", &shape, &c.prior.as_ref().unwrap().actions).unwrap();
    (obs, noise, prior)
}

/// `sample --prior` gives the PyTorch reference's Self-GAD actions (vanilla + prior, ACG + prior,
/// other h and β), with the defaults h = T/2 and β = 0.7 when the flags are left out.
#[test]
fn sample_with_a_prior_matches_pytorch() {
    let tmp = tempfile::tempdir().unwrap();
    let all = common::prior_cases();
    for name in ["vanilla_prior", "acg_prior", "vanilla_prior_h4_beta0p3", "acg_prior_h12_beta1p5"] {
        let c = all.iter().find(|c| c.name == name).unwrap();
        let (obs, noise, prior) = prior_case_files(tmp.path(), c);
        let out = tmp.path().join(format!("{name}.safetensors"));
        let p = c.prior.as_ref().unwrap();
        let (steps, h, beta, scale) =
            (c.steps.to_string(), p.offset.to_string(), p.beta.to_string(), c.guidance.scale.to_string());
        let blocks = c.guidance.blocks.iter().map(|b| b.to_string()).collect::<Vec<_>>().join(",");
        let m = model_dir(&c.model);
        let mut args = with(
            sample_args(&m, &obs, &out),
            &["--noise", s(&noise), "--prior", s(&prior), "--steps", &steps, "--device", "cpu"],
        );
        args.extend(["--guidance", c.guidance.kind.name()]);
        // A parameter the kind does not use is an error (Guidance::resolve).
        if c.guidance.kind.uses_scale() {
            args.extend(["--scale", &scale]);
        }
        if !blocks.is_empty() {
            args.extend(["--blocks", &blocks]);
        }
        // The defaults are the first case's settings: leave the flags out there.
        if name != "vanilla_prior" {
            args.extend(["--prior-offset", &h, "--prior-beta", &beta]);
        } else {
            assert_eq!((p.offset, p.beta), (8, 0.7));
        }
        let o = acg(&args);
        assert!(o.status.success(), "{name}: {}", String::from_utf8_lossy(&o.stderr));
        assert!(
            stdout(&o).contains(&format!("Self-GAD prior h = {}, β = {}", p.offset, p.beta)),
            "{}",
            stdout(&o)
        );
        let (got, shape) = read_actions(&out);
        assert_eq!(shape, vec![2, 16, 8]);
        let err = rel_l2(&got, &c.expected);
        assert!(err <= 1e-4, "{name}: relative L2 {err:.2e}");
    }
}

/// Every bad prior, and every prior flag that does not fit, is one line naming the problem, before
/// anything is written or printed.
#[cfg(unix)]
#[test]
fn bad_priors_are_one_line_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let c = common::prior_cases().into_iter().find(|c| c.name == "vanilla_prior").unwrap();
    let (obs, noise, prior) = prior_case_files(t, &c);
    let out = t.join("out.safetensors");
    let m = model_dir("f32");
    let run = |extra: &[&str]| {
        acg_quick(&with(
            sample_args(&m, &obs, &out),
            &with(vec!["--noise", s(&noise), "--device", "cpu"], extra),
        ))
    };
    let write = |name: &str, tensor: &str, shape: &[usize], data: &[f32]| {
        let p = t.join(name);
        acg::observation::write_f32(&p, tensor, shape, data).unwrap();
        p
    };
    let good = c.prior.as_ref().unwrap().actions.clone();
    let missing = write("missing.safetensors", "noise", &[2, 16, 8], &good);
    let b1 = write("b1.safetensors", "prior", &[1, 16, 8], &good[..128]);
    let rank2 = write("rank2.safetensors", "prior", &[32, 8], &good[..256]);
    let wide = write("wide.safetensors", "prior", &[2, 16, 4], &good[..128]);
    let mut bad = good.clone();
    bad[37] = f32::NAN;
    let nan = write("nan.safetensors", "prior", &[2, 16, 8], &bad);
    bad[37] = f32::NEG_INFINITY;
    let inf = write("inf.safetensors", "prior", &[2, 16, 8], &bad);
    let ints = t.join("ints.safetensors");
    common::write_raw(
        &ints,
        r#"{"prior":{"dtype":"I64","shape":[2,16,8],"data_offsets":[0,2048]}}"#,
        &[0u8; 2048],
    );
    let (fifo, dir, lp) = (t.join("fifo"), t.join("folder"), t.join("loop"));
    mkfifo(&fifo);
    std::fs::create_dir(&dir).unwrap();
    std::os::unix::fs::symlink(&lp, &lp).unwrap();
    let hard = t.join("hard.safetensors");
    std::fs::hard_link(&prior, &hard).unwrap();
    let before = snapshot(&[&prior]);
    let p = s(&prior);
    for (extra, parts) in [
        (vec!["--prior", s(&missing)], vec!["missing.safetensors", "tensor `prior`", "missing", "noise"]),
        (
            vec!["--prior", s(&b1)],
            vec!["b1.safetensors", "`prior`", "[1, 16, 8]", "expected [B, T, A] = [2, 16, 8]"],
        ),
        (
            vec!["--prior", s(&rank2)],
            vec!["rank2.safetensors", "`prior`", "expected 3 dimensions", "[32, 8]"],
        ),
        (
            vec!["--prior", s(&wide)],
            vec!["wide.safetensors", "[2, 16, 4]", "expected [B, T, A] = [2, 16, 8]"],
        ),
        (
            vec!["--prior", s(&nan)],
            vec!["nan.safetensors", "`prior`", "non-finite value NaN at flat index 37"],
        ),
        (vec!["--prior", s(&inf)], vec!["inf.safetensors", "non-finite value -inf at flat index 37"]),
        (vec!["--prior", s(&ints)], vec!["ints.safetensors", "`prior`", "unsupported dtype I64"]),
        (vec!["--prior", s(&fifo)], vec![s(&fifo), "is a FIFO"]),
        (vec!["--prior", s(&dir)], vec![s(&dir), "is a directory"]),
        (vec!["--prior", s(&lp)], vec![s(&lp), "symlink loop"]),
        (vec!["--prior", s(&t.join("none.safetensors"))], vec!["none.safetensors", "No such file"]),
        (vec!["--prior", p, "--prior-offset", "16"], vec!["--prior-offset", "below", "T = 16", "found 16"]),
        (
            vec!["--prior", p, "--prior-offset", max_usize()],
            vec!["--prior-offset", "found 18446744073709551615"],
        ),
        (vec!["--prior", p, "--prior-offset", "-1"], vec!["--prior-offset", "-1"]),
        (
            vec!["--prior", p, "--prior-beta", "-1"],
            vec!["--prior-beta must be a finite non-negative number, found -1"],
        ),
        (
            vec!["--prior", p, "--prior-beta", "NaN"],
            vec!["--prior-beta must be a finite non-negative number, found NaN"],
        ),
        (
            vec!["--prior", p, "--prior-beta", "inf"],
            vec!["--prior-beta must be a finite non-negative number, found inf"],
        ),
        (
            vec!["--prior", p, "--prior-beta", "1e39"],
            vec!["--prior-beta must be a finite non-negative number"],
        ),
        (vec!["--prior-offset", "4"], vec!["--prior-offset needs --prior"]),
        (vec!["--prior-beta", "0.5"], vec!["--prior-beta needs --prior"]),
    ] {
        let o = run(&extra);
        assert_one_line_error(&o, &parts);
        assert!(o.stdout.is_empty(), "{extra:?} printed: {}", stdout(&o));
    }
    // The prior is an input: --out may not replace it, however named.
    for target in [&prior, &hard] {
        let args =
            with(sample_args(&m, &obs, target), &["--noise", s(&noise), "--prior", p, "--device", "cpu"]);
        assert_one_line_error(&acg_quick(&args), &["would overwrite the input", "the prior"]);
    }
    assert!(snapshot(&[&prior]) == before, "the prior changed");
    assert!(!out.exists(), "a failed run wrote its output");
}

fn max_usize() -> &'static str {
    "18446744073709551615"
}

/// `eval --execute K` with the Self-GAD methods: the table says how chunks were executed and has a
/// row per method; the figure is written.
#[test]
fn eval_receding_horizon_smoke() {
    let tmp = tempfile::tempdir().unwrap();
    let fig = tmp.path().join("rh.svg");
    let o = acg(&[
        "eval",
        "--execute",
        "8",
        "--guidance",
        "vanilla,acg,selfgad,acg+selfgad",
        "--prior-beta",
        "0.5",
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--device",
        "cpu",
        "--plot",
        s(&fig),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let t = stdout(&o);
    for p in [
        "first 8 actions of each chunk executed",
        "vanilla",
        "acg s=3 [9]",
        "selfgad β=0.5",
        "acg s=3 [9] + selfgad β=0.5",
    ] {
        assert!(t.contains(p), "eval output lacks `{p}`:\n{t}");
    }
    assert!(std::fs::read_to_string(&fig).unwrap().contains("selfgad"));
    // K = T is the open-loop default; every K in 1..=T runs.
    for k in ["16", "1"] {
        let o = acg(&[
            "eval",
            "--execute",
            k,
            "--guidance",
            "vanilla",
            "--episodes",
            "1",
            "--seeds",
            "1",
            "--device",
            "cpu",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(stdout(&o).contains(&format!("first {k} actions")), "{}", stdout(&o));
    }
}

/// Each sweep kind runs its values on the same episodes, prints one row per value and the
/// reference, and draws the figure (SVG and PNG).
#[test]
fn eval_sweep_smoke() {
    let tmp = tempfile::tempdir().unwrap();
    for (sweep, fig, extra, rows) in [
        ("scale=1,2.5", "scale.svg", vec![], vec!["acg s=1 [9]", "acg s=2.5 [9]"]),
        ("layers=1,2", "layers.png", vec![], vec!["acg s=3 [9]", "acg s=3 [9, 11]"]),
        (
            "position=13,5",
            "position.svg",
            vec!["--blocks", "7,9"],
            vec!["acg s=3 [13, 15]", "acg s=3 [5, 7]"],
        ),
        (
            "scale=2",
            "selfgad.svg",
            vec!["--guidance", "acg+selfgad", "--execute", "8"],
            vec!["acg s=2 [9] + selfgad β=0.7"],
        ),
    ] {
        let fig = tmp.path().join(fig);
        let mut args = vec![
            "eval",
            "--sweep",
            sweep,
            "--episodes",
            "1",
            "--seeds",
            "2",
            "--device",
            "cpu",
            "--plot",
            s(&fig),
        ];
        args.extend(extra);
        let o = acg(&args);
        assert!(o.status.success(), "{sweep}: {}", String::from_utf8_lossy(&o.stderr));
        let t = stdout(&o);
        let key = sweep.split('=').next().unwrap();
        assert!(t.contains("sweep: ") && t.contains(key), "{t}");
        for r in rows {
            assert!(t.lines().any(|l| l.contains(r)), "{sweep}: no row `{r}`:\n{t}");
        }
        let reference = if sweep == "scale=2" { "selfgad β=0.7" } else { "vanilla" };
        assert!(t.lines().any(|l| l.starts_with("ref") && l.contains(reference)), "{t}");
        let bytes = std::fs::read(&fig).unwrap();
        if fig.extension().unwrap() == "png" {
            assert_eq!(&bytes[..4], b"\x89PNG");
        } else {
            let svg = String::from_utf8(bytes).unwrap();
            assert!(svg.starts_with("<svg") && svg.contains("JerkRMS") && svg.contains("success"), "{sweep}");
        }
    }
}

/// The new eval flags' errors: one line each, before any output (K, Self-GAD's needs, every sweep
/// spec the model cannot run).
#[test]
fn eval_flag_errors_are_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let txt = tmp.path().join("fig.txt");
    for (extra, parts) in [
        (vec!["--execute", "0"], vec!["--execute must be in 1..=16 (the model's horizon T), found 0"]),
        (vec!["--execute", "17"], vec!["--execute must be in 1..=16", "found 17"]),
        (vec!["--execute", "-2"], vec!["--execute", "-2"]),
        (vec!["--guidance", "selfgad"], vec!["`selfgad β=0.7` needs --execute K < T = 16"]),
        (vec!["--guidance", "acg+selfgad", "--execute", "16"], vec!["needs --execute K < T"]),
        (vec!["--prior-beta", "0.5"], vec!["--prior-beta applies to the selfgad methods"]),
        (
            vec!["--guidance", "selfgad", "--execute", "8", "--prior-beta", "-1"],
            vec!["--prior-beta must be a finite non-negative number, found -1"],
        ),
        (
            vec!["--guidance", "selfgad", "--execute", "8", "--prior-beta", "inf"],
            vec!["--prior-beta must be", "found inf"],
        ),
        (vec!["--guidance", "acg+selfgadx"], vec!["unknown guidance `acg+selfgadx`", "KIND+selfgad"]),
        (vec!["--guidance", "bogus+selfgad"], vec!["unknown guidance `bogus`"]),
        (vec!["--sweep", "scale"], vec!["--sweep `scale`", "KEY=V1,V2"]),
        (vec!["--sweep", "depth=1,2"], vec!["unknown key `depth`", "scale, layers, position"]),
        (vec!["--sweep", "scale="], vec!["--sweep scale: no values"]),
        (vec!["--sweep", "scale=1,,2"], vec!["--sweep scale: empty value"]),
        (vec!["--sweep", "scale=1,2,1.0"], vec!["--sweep scale: value 1 is listed twice"]),
        (vec!["--sweep", "scale=1,x"], vec!["--sweep scale: value `x` is not a number"]),
        (vec!["--sweep", "scale=1,inf"], vec!["--sweep scale: value `inf` is not finite"]),
        (vec!["--sweep", "scale=1e39"], vec!["is not finite"]),
        (vec!["--sweep", "layers=1,2.5"], vec!["--sweep layers: value `2.5` is not a non-negative integer"]),
        (vec!["--sweep", "layers=0,1"], vec!["--sweep layers: value 0"]),
        (vec!["--sweep", "layers=2,2"], vec!["value 2 is listed twice"]),
        (vec!["--sweep", "layers=1,5"], vec!["5 self-attention blocks from block 9", "at most 4"]),
        (
            vec!["--sweep", "layers=8", "--blocks", "3"],
            vec!["8 self-attention blocks from block 3", "at most 7"],
        ),
        (vec!["--sweep", "position=8"], vec!["block 8 is not a self-attention block", "odd indices 1..15"]),
        (vec!["--sweep", "position=16"], vec!["block 16 is out of range", "16 blocks"]),
        (vec!["--sweep", "position=-1"], vec!["`-1` is not a non-negative integer"]),
        (
            vec!["--sweep", "position=13", "--blocks", "7,9,11"],
            vec!["3 consecutive self-attention blocks from block 13"],
        ),
        (vec!["--sweep", "layers=1", "--blocks", "8"], vec!["block 8", "cross-attention"]),
        (vec!["--sweep", "scale=1,2", "--scale", "2"], vec!["--scale and --sweep scale"]),
        (
            vec!["--sweep", "scale=1,2", "--guidance", "vanilla,acg"],
            vec!["--sweep varies one method", "lists 2"],
        ),
        (
            vec!["--sweep", "position=1", "--guidance", "wng"],
            vec!["--sweep position does not apply to `wng s=3 [9]`"],
        ),
        (
            vec!["--sweep", "scale=2", "--guidance", "selfgad", "--execute", "8"],
            vec!["--sweep scale does not apply to `selfgad β=0.7`"],
        ),
        (vec!["--sweep", "scale=2", "--guidance", "acg+selfgad"], vec!["needs --execute K < T"]),
        (vec!["--sweep", "scale=2", "--plot", s(&txt)], vec!["unknown figure format `txt`"]),
    ] {
        let o = acg_quick(&with(vec!["eval", "--episodes", "1", "--seeds", "1"], &extra));
        assert_one_line_error(&o, &parts);
        assert!(o.stdout.is_empty(), "{extra:?}: {}", stdout(&o));
    }
    let many: Vec<String> = (1..=64).map(|v| v.to_string()).collect();
    let o = acg_quick(&["eval", "--sweep", &format!("scale={}", many.join(","))]);
    assert_one_line_error(&o, &["--sweep scale: 64 values, at most 63"]);
}

/// The help of `sample` and `eval` names the new flags and methods.
#[test]
fn help_lists_the_prior_and_sweep_options() {
    let t = stdout(&acg_quick(&["sample", "--help"]));
    for flag in ["--prior ", "--prior-offset", "--prior-beta"] {
        assert!(t.contains(flag), "`acg sample --help` lacks {flag}:\n{t}");
    }
    let t = stdout(&acg_quick(&["eval", "--help"]));
    for p in
        ["--execute", "--prior-beta", "--sweep", "selfgad", "KIND+selfgad", "scale=", "layers=", "position="]
    {
        assert!(t.contains(p), "`acg eval --help` lacks {p}:\n{t}");
    }
}

// ---- issue 17: defects of the hostile-input run (each failed before its fix) ----

/// `acg sample` without arguments names the missing ones (the one-line fold dropped them).
#[test]
fn missing_arguments_are_named() {
    let o = acg_quick(&["sample"]);
    assert_one_line_error(&o, &["required arguments were not provided", "--model", "--input", "--out"]);
}

/// `--seed -5` reaches the seed's own validation, like every other number flag.
#[test]
fn a_negative_seed_reaches_validation() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out.safetensors");
    let base = sample_args_owned(&out);
    let args = with(base.iter().map(String::as_str).collect(), &["--seed", "-5"]);
    let o = acg_quick(&args);
    assert_one_line_error(&o, &["--seed", "-5"]);
    assert!(!String::from_utf8_lossy(&o.stderr).contains("unexpected argument"), "{o:?}");
}

/// A `--guidance` list naming one method twice is refused (eval and bench).
#[test]
fn repeated_methods_are_refused() {
    assert_one_line_error(&acg_quick(&["eval", "--guidance", "vanilla,vanilla"]), &["twice", "vanilla"]);
    assert_one_line_error(
        &acg_quick(&["eval", "--guidance", "selfgad,vanilla+selfgad"]),
        &["twice", "`selfgad`", "`vanilla+selfgad`"],
    );
    assert_one_line_error(&acg_quick(&["bench", "--synthetic", "tiny", "--guidance", "acg,acg"]), &["twice"]);
}

/// `bench --json`: a parameter the guidance does not use is null (vanilla has no scale).
#[test]
fn bench_json_has_no_scale_for_vanilla() {
    let o = acg(&[
        "bench",
        "--synthetic",
        "tiny",
        "--steps",
        "1",
        "--vl-tokens",
        "5",
        "--reps",
        "1",
        "--json",
        "--guidance",
        "vanilla,acg",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines: Vec<serde_json::Value> =
        stdout(&o).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 2);
    assert!(lines[0]["scale"].is_null() && lines[0]["blocks"].is_null(), "{}", lines[0]);
    assert!(lines[1]["scale"].is_number() && lines[1]["blocks"].is_array(), "{}", lines[1]);
}

/// The help names every family, and cfg's line names the prefix families' unconditional trio.
#[test]
fn help_names_every_family_and_every_uncond_input() {
    let top = stdout(&acg_quick(&["--help"]));
    for f in ["GR00T", "SmolVLA", "π0", "π0.5"] {
        assert!(top.contains(f), "`acg --help` does not name {f}:\n{top}");
    }
    let t = stdout(&acg_quick(&["sample", "--help"]));
    let cfg = t.lines().find(|l| l.trim_start().starts_with("cfg ")).expect("a cfg line");
    assert!(cfg.contains("vl_embeds_uncond") && cfg.contains("prefix_{keys,values,mask}_uncond"), "{cfg}");
}

/// `--prior` takes the previous `sample --out` as it is (its tensor is `actions`).
#[test]
fn a_previous_output_is_a_prior() {
    let tmp = tempfile::tempdir().unwrap();
    let (first, second) = (tmp.path().join("first.safetensors"), tmp.path().join("second.safetensors"));
    let o = acg(&with(sample_args_owned(&first).iter().map(String::as_str).collect(), &["--steps", "2"]));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let base = sample_args_owned(&second);
    let args = with(base.iter().map(String::as_str).collect(), &["--steps", "2", "--prior", s(&first)]);
    let o = acg(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout(&o).contains("Self-GAD prior h = 8"), "{}", stdout(&o));
}

/// The demo's closing hint is a command that works after `cargo run` (no `acg` on PATH).
#[test]
fn the_demo_hint_runs_through_cargo() {
    let tmp = tempfile::tempdir().unwrap();
    let o = acg_in(Some(tmp.path()), &["demo", "--device", "cpu"], 600);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout(&o).contains("full evaluation: cargo run --release -- eval "), "{}", stdout(&o));
}

/// eval and demo on a GR00T-N1.6 head (which needs VL masks the task's encoder does not build) say
/// that the task cannot feed the head, rather than blame a `vl_attention_mask` the user never gave.
#[test]
fn eval_says_the_task_cannot_feed_a_masked_head() {
    let dir = common::variant_fixtures("n1_6").join("f32");
    for cmd in ["eval", "demo"] {
        let o = acg_quick(&[cmd, "--model", s(&dir), "--device", "cpu"]);
        assert_one_line_error(&o, &["press task cannot feed this", "builds no vl_attention_mask"]);
        assert!(!String::from_utf8_lossy(&o.stderr).contains("needs `vl_attention_mask`"), "{o:?}");
    }
}

/// cfg's unconditional inputs given with another guidance are refused, not silently ignored.
#[test]
fn uncond_inputs_need_cfg() {
    let tmp = tempfile::tempdir().unwrap();
    let obs = acg::Observation::from_file(&fixtures().join("obs_b1.safetensors")).unwrap();
    let u = obs.vl_embeds.to_vec();
    let obs = obs.clone().with_uncond(u, obs.vl_tokens).unwrap();
    let (input, out) = (tmp.path().join("obs_u.safetensors"), tmp.path().join("out.safetensors"));
    obs.save(&input).unwrap();
    let m = model_dir("f32");
    let base = sample_args(&m, &input, &out);
    let o = acg_quick(&with(base.clone(), &["--guidance", "acg", "--steps", "2"]));
    assert_one_line_error(
        &o,
        &["obs_u.safetensors", "vl_embeds_uncond", "`acg` does not read", "--guidance cfg"],
    );
    assert!(!out.exists());
    let o = acg(&with(base, &["--guidance", "cfg", "--steps", "2"]));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}
