//! `acg act`: the whole policy through the command line, against LeRobot 0.4.4's whole pipeline
//! (the end-to-end goldens of `tools/make_e2e_fixtures.py`: the case's PNGs, task, state and
//! noise → its actions in robot units), in the PNG form (B = 1) and the OBS-file form (batches),
//! and the hostile inputs of issue 18: each one clean line on stderr, and nothing written.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use common::e2e::{e2e_cases, E2eCase};
use common::rel_l2;
use safetensors::tensor::TensorView;
use safetensors::Dtype;

const TOL: f64 = 1e-4;

/// Runs `acg`, failing the test if it runs past 300 s (a blocked read must fail, not hang).
fn acg(args: &[&str]) -> Output {
    let logs = tempfile::tempdir().unwrap();
    let (o, e) = (logs.path().join("stdout"), logs.path().join("stderr"));
    let mut child = Command::new(env!("CARGO_BIN_EXE_acg"))
        .args(args)
        .stdout(std::fs::File::create(&o).unwrap())
        .stderr(std::fs::File::create(&e).unwrap())
        .spawn()
        .expect("run acg");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(300) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("acg {args:?} hung");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    Output { status, stdout: std::fs::read(&o).unwrap(), stderr: std::fs::read(&e).unwrap() }
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn ok(o: &Output) -> String {
    assert!(o.status.success(), "acg failed: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Fails with status 1 or 2 and exactly one stderr line containing every part.
fn one_line_error(o: &Output, parts: &[&str]) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(matches!(o.status.code(), Some(1 | 2)), "not a clean error exit ({}): {err}", o.status);
    assert_eq!(err.trim_end().lines().count(), 1, "stderr is not one line: {err:?}");
    for p in parts {
        assert!(err.contains(p), "stderr `{err}` does not mention `{p}`");
    }
    println!("{}", err.trim_end());
}

fn read_actions(p: &Path) -> (Vec<f32>, Vec<usize>) {
    let bytes = std::fs::read(p).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let v = st.tensor("actions").unwrap();
    assert_eq!(v.dtype(), Dtype::F32);
    (
        v.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
        v.shape().to_vec(),
    )
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// A tensor to write: name, dtype, shape, bytes.
type St = (String, Dtype, Vec<usize>, Vec<u8>);
/// Safetensors metadata.
type Meta = Option<HashMap<String, String>>;

/// Writes tensors with optional metadata.
fn write_st(p: &Path, ts: &[St], meta: Option<HashMap<String, String>>) {
    let views: Vec<(String, TensorView)> =
        ts.iter().map(|(n, d, sh, b)| (n.clone(), TensorView::new(*d, sh.clone(), b).unwrap())).collect();
    std::fs::write(p, safetensors::serialize(views, meta).unwrap()).unwrap();
}

fn noise_file(dir: &Path, c: &E2eCase) -> PathBuf {
    let p = dir.join(format!("{}_{}_noise.safetensors", c.family, c.name));
    write_st(p.as_path(), &[("noise".into(), Dtype::F32, c.noise_shape.clone(), f32_bytes(&c.noise))], None);
    p
}

fn csv(v: &[f32]) -> String {
    v.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(",")
}

/// `acg act`'s PNG form for a B = 1 case.
fn png_args(c: &E2eCase, noise: &Path, out: &Path) -> Vec<String> {
    assert_eq!(c.batch, 1);
    let mut a: Vec<String> = vec!["act".into(), "--model".into(), s(&c.folder).into()];
    for cam in &c.cameras {
        a.extend(["--image".into(), format!("{cam}={}", s(&c.png(cam, 0)))]);
    }
    a.extend(["--task".into(), c.tasks[0].clone(), format!("--state={}", csv(&c.state))]);
    a.extend([
        "--noise".into(),
        s(noise).into(),
        "--out".into(),
        s(out).into(),
        "--device".into(),
        "cpu".into(),
    ]);
    a
}

fn acg_flags(c: &E2eCase) -> Vec<String> {
    let blocks = c.acg_blocks.iter().map(|b| b.to_string()).collect::<Vec<_>>().join(",");
    vec![
        "--guidance".into(),
        "acg".into(),
        "--scale".into(),
        c.acg_scale.to_string(),
        "--blocks".into(),
        blocks,
    ]
}

fn run(args: &[String]) -> Output {
    acg(&args.iter().map(String::as_str).collect::<Vec<_>>())
}

/// The OBS file of a case: its PNGs decoded to u8 [B, H, W, 3], the state, the tasks as metadata.
fn obs_file(dir: &Path, c: &E2eCase) -> PathBuf {
    let mut ts = Vec::new();
    for (cam, &(h, w)) in c.cameras.iter().zip(&c.raw_sizes) {
        let mut px = Vec::new();
        for b in 0..c.batch {
            let img = acg::pipeline::Image::from_png(&c.png(cam, b)).unwrap();
            let acg::pipeline::Pixels::U8Hwc(d) = &img.pixels else { panic!("8-bit") };
            px.extend_from_slice(d);
        }
        ts.push((format!("images.{cam}"), Dtype::U8, vec![c.batch, h, w, 3], px));
    }
    ts.push(("state".into(), Dtype::F32, vec![c.batch, c.state_dim], f32_bytes(&c.state)));
    let meta = HashMap::from([("task".to_string(), serde_json::to_string(&c.tasks).unwrap())]);
    let p = dir.join(format!("{}_{}_obs.safetensors", c.family, c.name));
    write_st(&p, &ts, Some(meta));
    p
}

/// Every family: the B = 1 cases through PNGs, the B = 2 cases through OBS files, vanilla and ACG;
/// the over-long task refused by default and cut with --truncate-task; --json's fields.
#[test]
fn act_matches_lerobot_through_files() {
    let tmp = tempfile::tempdir().unwrap();
    let mut worst = 0f64;
    for family in ["smolvla", "pi0", "pi05"] {
        for c in e2e_cases(family) {
            let noise = noise_file(tmp.path(), &c);
            let out = tmp.path().join(format!("{family}_{}_out.safetensors", c.name));
            let base: Vec<String> = if c.batch == 1 {
                png_args(&c, &noise, &out)
            } else {
                let obs = obs_file(tmp.path(), &c);
                let mut a: Vec<String> = vec!["act".into(), "--model".into(), s(&c.folder).into()];
                a.extend(["--obs".into(), s(&obs).into(), "--noise".into(), s(&noise).into()]);
                a.extend(["--out".into(), s(&out).into(), "--device".into(), "cpu".into()]);
                a
            };
            if c.truncate_task {
                let mut a = base.clone();
                a.extend(["--guidance".into(), "vanilla".into()]);
                one_line_error(&run(&a), &["max_length", "--truncate-task"]);
                assert!(!out.exists(), "written despite the error");
            }
            let mut base = base;
            if c.truncate_task {
                base.push("--truncate-task".into());
            }
            for (guidance, want) in [
                (vec!["--guidance".to_string(), "vanilla".into()], &c.actions),
                (acg_flags(&c), &c.actions_acg),
            ] {
                let mut a = base.clone();
                a.extend(guidance);
                a.push("--json".into());
                let stdout = ok(&run(&a));
                let j: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
                for k in ["prefix_ms", "loop_ms", "total_ms"] {
                    assert!(j[k].as_f64().unwrap() > 0.0, "{k}: {j}");
                }
                assert_eq!(j["steps"], c.steps);
                let (got, shape) = read_actions(&out);
                assert_eq!(shape, [c.batch, c.noise_shape[1], c.action_dim], "{family}/{}", c.name);
                let e = rel_l2(&got, want);
                println!("{family}/{} {}: {e:.2e}", c.name, j["guidance"]);
                assert!(e <= TOL, "{family}/{}: {e:.3e} > {TOL:e}", c.name);
                worst = worst.max(e);
            }
        }
    }
    println!("worst relative L2 through acg act: {worst:.2e}");
}

/// The CRC-32 of PNG chunks, for crafting a PNG with a zero side.
fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

fn png_with_size(w: u32, h: u32) -> Vec<u8> {
    let mut v = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend(w.to_be_bytes());
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    v.extend(13u32.to_be_bytes());
    v.extend(&ihdr);
    v.extend(crc32(&ihdr).to_be_bytes());
    v.extend(0u32.to_be_bytes());
    v.extend(b"IEND");
    v.extend(crc32(b"IEND").to_be_bytes());
    v
}

/// A copy of a saved-policy folder, for tests that break it.
fn copy_folder(from: &Path) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), tmp.path().join(e.file_name())).unwrap();
    }
    tmp
}

/// The hostile inputs: each one line naming the camera, tensor or file, nothing written.
#[test]
fn hostile_inputs_are_one_line_and_write_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let c = e2e_cases("smolvla").into_iter().find(|c| c.name == "b1").unwrap();
    let noise = noise_file(tmp.path(), &c);
    let b2 = e2e_cases("smolvla").into_iter().find(|c| c.name == "b2").unwrap();
    let b2_noise = noise_file(tmp.path(), &b2);
    let out = tmp.path().join("out.safetensors");
    let good = png_args(&c, &noise, &out);
    let pngs = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/e2e_pipeline/png");
    let zero = tmp.path().join("zero.png");
    std::fs::write(&zero, png_with_size(0, 16)).unwrap();
    // Replaces the value after `flag` (or the first --image's when flag is "--image").
    let with = |flag: &str, value: &str| -> Vec<String> {
        let mut a = good.clone();
        let i = a.iter().position(|x| x == flag).unwrap_or_else(|| panic!("{flag}"));
        a[i + 1] = value.to_string();
        a
    };
    let state_is = |v: &str| -> Vec<String> {
        good.iter()
            .map(|x| if x.starts_with("--state=") { format!("--state={v}") } else { x.clone() })
            .collect()
    };
    let top = |p: &Path| format!("top={}", s(p));
    let cases: Vec<(Vec<String>, Vec<&str>)> = vec![
        (
            with("--image", &top(&pngs.join("not_png.png"))),
            vec!["camera `top`", "not_png.png", "not a readable PNG"],
        ),
        (
            with("--image", &top(&pngs.join("gray.png"))),
            vec!["camera `top`", "gray.png", "grayscale, not RGB"],
        ),
        (with("--image", &top(&pngs.join("rgba.png"))), vec!["camera `top`", "alpha channel"]),
        (with("--image", &top(&zero)), vec!["camera `top`", "zero.png"]),
        (with("--image", &top(&tmp.path().join("absent.png"))), vec!["absent.png"]),
        (with("--image", &format!("left={}", s(&c.png("top", 0)))), vec!["camera `left`", "top, wrist"]),
        (with("--image", s(&c.png("top", 0))), vec!["--image", "NAME=FILE.png"]),
        (with("--image", &format!("={}", s(&c.png("top", 0)))), vec!["--image", "NAME=FILE.png"]),
        (
            with("--task", &"stack the blue block on the green one ".repeat(4)),
            vec!["max_length", "--truncate-task"],
        ),
        (state_is("0.1,nan,0.3,0.4"), vec!["state: value 1 of item 0 is NaN"]),
        (state_is("0.1,0.2,0.3"), vec!["state: 3 values", "`observation.state` has 4"]),
        (state_is("0.1,x,0.3,0.4"), vec!["--state: value 1 `x` is not a number"]),
        (with("--noise", s(&b2_noise)), vec!["noise", "expected [B, T, max_action_dim] = [1, "]),
        (with("--out", s(&c.png("top", 0))), vec!["--out", "would overwrite the input"]),
        (with("--out", s(&c.folder.join("tokenizer.json"))), vec!["--out", "would overwrite the input"]),
        (with("--model", s(&tmp.path().join("nope"))), vec!["nope", "does not exist"]),
    ];
    for (args, parts) in cases {
        one_line_error(&run(&args), &parts);
        assert!(!out.exists(), "an output was written despite {args:?}");
    }
    // Negative numbers in --state (with a space: the value starts with '-').
    let mut a: Vec<String> = good.iter().filter(|x| !x.starts_with("--state=")).cloned().collect();
    a.extend(["--state".into(), "-0.5,-1e-3,0.25,-2".into()]);
    ok(&run(&a));
    assert!(out.exists());
    std::fs::remove_file(&out).unwrap();

    // A folder without tokenizer.json: named, with the way out; --tokenizer FILE is that way.
    let t = copy_folder(&c.folder);
    std::fs::remove_file(t.path().join("tokenizer.json")).unwrap();
    let e = run(&with("--model", s(t.path())));
    one_line_error(&e, &["tokenizer.json: absent", "--tokenizer"]);
    assert!(!out.exists());
    let mut a = with("--model", s(t.path()));
    a.extend([
        "--tokenizer".into(),
        s(&c.folder.join("tokenizer.json")).into(),
        "--guidance".into(),
        "vanilla".into(),
    ]);
    ok(&run(&a));
    let (got, _) = read_actions(&out);
    assert!(rel_l2(&got, &c.actions) <= TOL, "--tokenizer gives LeRobot's actions");
    std::fs::remove_file(&out).unwrap();
    // --tokenizer naming a file that is not there.
    let mut a = good.clone();
    a.extend(["--tokenizer".into(), s(&tmp.path().join("tok.json")).into()]);
    one_line_error(&run(&a), &["tok.json"]);

    // Stats missing from the processor files.
    let t = copy_folder(&c.folder);
    let stats = t.path().join("policy_postprocessor_step_0_unnormalizer_processor.safetensors");
    let mut ts = common::read_tensors(&stats);
    ts.remove("action.std").unwrap();
    common::write_tensors(&stats, &ts);
    one_line_error(&run(&with("--model", s(t.path()))), &["policy_postprocessor_step_0", "no `action.std`"]);
    assert!(!out.exists());
}

/// The OBS-file form's own errors: each names the file and tensor.
#[test]
fn bad_obs_files_are_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let c = e2e_cases("pi0").into_iter().find(|c| c.name == "b2").unwrap();
    let out = tmp.path().join("out.safetensors");
    let obs = tmp.path().join("obs.safetensors");
    let args = vec!["act", "--model", s(&c.folder), "--obs", s(&obs), "--out", s(&out), "--device", "cpu"];
    let px = |b: usize, h: usize, w: usize| vec![128u8; b * h * w * 3];
    let state = f32_bytes(&c.state);
    let tasks = HashMap::from([("task".to_string(), serde_json::to_string(&c.tasks).unwrap())]);
    let img = |name: &str, b: usize| (name.to_string(), Dtype::U8, vec![b, 20, 36, 3], px(b, 20, 36));
    let st = ("state".to_string(), Dtype::F32, vec![2, 4], state.clone());
    let cases: Vec<(Vec<St>, Meta, Vec<&str>)> = vec![
        (
            vec![img("images.top", 3), st.clone()],
            Some(tasks.clone()),
            vec!["obs.safetensors", "`state`", "batch 2", "images.top"],
        ),
        (
            vec![img("images.top", 2), st.clone(), img("image.wrist", 2)],
            Some(tasks.clone()),
            vec!["`image.wrist`", "not part of an OBS file"],
        ),
        (
            vec![("images.top".into(), Dtype::U8, vec![2, 20, 36, 4], px(2, 20, 48)), st.clone()],
            Some(tasks.clone()),
            vec!["`images.top`", "[B, H, W, 3]"],
        ),
        (
            vec![("images.top".into(), Dtype::F32, vec![2, 3, 2, 2], f32_bytes(&[2.0; 24])), st.clone()],
            Some(tasks.clone()),
            vec!["camera `top` (item 0)", "outside [0, 1]"],
        ),
        (vec![img("images.top", 2), st.clone()], None, vec!["no task"]),
        (
            vec![img("images.top", 2), st.clone()],
            Some(HashMap::from([("task".to_string(), "[\"a\"]".to_string())])),
            vec!["metadata `task` has 1 strings for a batch of 2"],
        ),
        (vec![img("images.left", 2), st.clone()], Some(tasks.clone()), vec!["camera `left`"]),
        (vec![img("images.top", 2)], Some(tasks.clone()), vec!["state: missing"]),
    ];
    for (ts, meta, parts) in cases {
        write_st(&obs, &ts, meta);
        one_line_error(&acg(&args), &parts);
        assert!(!out.exists());
    }
    // The tasks from --task for every item, and the OBS form's happy path in float CHW.
    let frames: Vec<f32> = (0..2 * 3 * 20 * 36).map(|i| (i % 251) as f32 / 251.0).collect();
    write_st(&obs, &[("images.top".into(), Dtype::F32, vec![2, 3, 20, 36], f32_bytes(&frames)), st], None);
    let mut a = args.clone();
    a.extend(["--task", "pick it up"]);
    ok(&acg(&a));
    let (_, shape) = read_actions(&out);
    assert_eq!(shape, [2, c.noise_shape[1], c.action_dim]);
}
