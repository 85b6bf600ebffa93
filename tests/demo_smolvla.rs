//! The second demo model, a SmolVLA-shaped expert trained on the press task
//! (`assets/demo-smolvla`, `tools/train_demo_smolvla.py`), and the toy VLM prefix it observes the
//! task through (`src/sim/encode.rs`).

use std::path::{Path, PathBuf};
use std::process::Command;

use acg::models::expert::{rope_row, RopeStyle};
use acg::sim::encode::{
    encode_prefix_observation, prefix_features, prefix_kv, prefix_projections, PREFIX_FEATURES,
};
use acg::sim::{Encoding, Env, PrefixEncoding, TaskSpec, STATE_DIM};

fn model() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/demo-smolvla")
}

const TOY: PrefixEncoding =
    PrefixEncoding { layers: 3, kv_heads: 2, head_dim: 8, rope: RopeStyle::SmolVla, state: false };

#[test]
fn toy_prefix_is_the_documented_projection_with_rope() {
    let env = Env::new(TaskSpec::press(), 11);
    let o = encode_prefix_observation(&env, &TOY);
    let p = o.prefix.as_ref().expect("a prefix observation");
    let tokens = env.buttons.len() + 1;
    assert_eq!(p.shape(), [3, 1, tokens, 2, 8]);
    assert!(p.mask.iter().all(|&m| m), "every token valid");
    assert!(o.vl_embeds.is_empty() && o.state.is_empty(), "nothing of GR00T's, no state for SmolVLA");
    // Features: the buttons, then the state token.
    let f = prefix_features(&env, true);
    assert_eq!(f.len(), tokens * PREFIX_FEATURES);
    let st = &f[(tokens - 1) * PREFIX_FEATURES..];
    assert_eq!(st[4..6], [env.pos[0] as f32, env.pos[1] as f32]);
    assert_eq!(st[8], 1.0);
    for b in 0..env.buttons.len() {
        assert_eq!(f[b * PREFIX_FEATURES + 2], if b == env.target { 1.0 } else { 0.0 }, "chosen flag {b}");
    }
    // K, V by hand: W · f, the keys then rotated at the token's position.
    let (wk, wv) = prefix_projections(3, 16);
    let (w, d) = (16, 8);
    for l in 0..3 {
        for t in 0..tokens {
            let x = &f[t * PREFIX_FEATURES..][..PREFIX_FEATURES];
            let rope = rope_row(RopeStyle::SmolVla, t, d);
            let base = (l * tokens + t) * w;
            for r in 0..w {
                let dot = |m: &[f32]| {
                    (0..PREFIX_FEATURES).map(|i| m[(l * w + r) * PREFIX_FEATURES + i] * x[i]).sum::<f32>()
                };
                assert!((p.values[base + r] - dot(&wv)).abs() < 1e-5, "value l {l} t {t} r {r}");
                let (head, i) = (r / d, r % d);
                let h = d / 2;
                let raw = |j: usize| dot_row(&wk, l, head * d + j, x, w);
                let want = if i < h {
                    raw(i) * rope[i] - raw(i + h) * rope[h + i]
                } else {
                    raw(i) * rope[i - h] + raw(i - h) * rope[i]
                };
                assert!((p.keys[base + r] - want).abs() < 1e-5, "key l {l} t {t} r {r}");
            }
        }
    }
    // Position 0 is not rotated.
    assert_eq!(
        p.keys[..w],
        (0..w).map(|r| dot_row(&wk, 0, r, &f[..PREFIX_FEATURES], w)).collect::<Vec<_>>()[..]
    );
    // CFG's unconditional prefix differs only in the instructed button's token.
    let u = o.prefix_uncond.as_ref().expect("unconditional prefix");
    assert_eq!(u.shape(), p.shape());
    for l in 0..3 {
        for t in 0..tokens {
            let r = (l * tokens + t) * w..(l * tokens + t + 1) * w;
            assert_eq!(p.keys[r.clone()] == u.keys[r], t != env.target, "layer {l} token {t}");
        }
    }
    // Deterministic, and the Encoding dispatch gives the same; π0's expert also gets `state`.
    assert_eq!(Encoding::Prefix(TOY).encode(&env), o);
    let pi0 = encode_prefix_observation(&env, &PrefixEncoding { state: true, ..TOY });
    assert_eq!((pi0.state_dim, pi0.state[0]), (STATE_DIM, env.pos[0] as f32));
    let (k2, _) = prefix_kv(&f, &TOY, &(wk, wv));
    assert_eq!(k2, p.keys);
}

fn dot_row(m: &[f32], l: usize, r: usize, x: &[f32], w: usize) -> f32 {
    (0..PREFIX_FEATURES).map(|i| m[(l * w + r) * PREFIX_FEATURES + i] * x[i]).sum()
}

fn acg(args: &[&str]) -> (bool, String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_acg")).args(args).output().expect("run acg");
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn info_reads_the_demo_checkpoint() {
    let (ok, out, err) = acg(&["info", "--model", model().to_str().unwrap()]);
    assert!(ok, "acg info failed: {err}");
    assert!(out.contains("SmolVLA"), "{out}");
}

/// A short closed-loop evaluation of the SmolVLA demo: every method's row is there with finite
/// numbers, and the task's encoding is the prefix one (no GR00T-only refusal).
#[test]
fn eval_runs_on_the_smolvla_demo() {
    let m = model();
    let (ok, out, err) = acg(&[
        "eval",
        "--model",
        m.to_str().unwrap(),
        "--guidance",
        "vanilla,acg,incoherent,cfg",
        "--episodes",
        "2",
        "--seeds",
        "1",
        "--device",
        "cpu",
    ]);
    assert!(ok, "acg eval failed: {err}");
    for row in ["vanilla", "acg s=3 [4]", "incoherent [4]", "cfg s=3"] {
        let line =
            out.lines().find(|l| l.starts_with(row)).unwrap_or_else(|| panic!("no `{row}` row:\n{out}"));
        let nums: Vec<f64> = line[row.len()..]
            .split_whitespace()
            .filter(|w| *w != "±" && !w.contains('/'))
            .map(|w| w.parse().unwrap_or_else(|_| panic!("`{w}` in `{line}`")))
            .collect();
        assert_eq!(nums.len(), 5, "success, std, ATV, JerkRMS, ms/chunk: `{line}`");
        assert!(nums.iter().all(|x| x.is_finite()), "{line}");
        assert!((0.0..=100.0).contains(&nums[0]), "{line}");
    }
}

/// A scale sweep on it prints each scale as given (f32 values in their shortest form: `1.1`).
#[test]
fn eval_sweep_runs_on_the_smolvla_demo() {
    let m = model();
    let (ok, out, err) = acg(&[
        "eval",
        "--model",
        m.to_str().unwrap(),
        "--guidance",
        "acg",
        "--sweep",
        "scale=1.1,1.5",
        "--episodes",
        "1",
        "--seeds",
        "1",
        "--device",
        "cpu",
    ]);
    assert!(ok, "acg eval --sweep failed: {err}");
    for row in ["1.1 ", "1.5 ", "ref "] {
        assert!(out.lines().any(|l| l.starts_with(row)), "no `{row}` row:\n{out}");
    }
    assert!(!out.contains("1.100000"), "{out}");
}
