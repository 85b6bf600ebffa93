//! Demonstrations of the press task by the noisy scripted expert, for `tools/train_demo.py`.
//!
//! ```text
//! cargo run --release --example make_demos -- --out demos.safetensors [--episodes 600] [--seed 1]
//!     [--noise-scale 1] [--clean] [--task press] [--prefix L,G,d]
//! ```
//!
//! Writes, for every control step of every successful demonstration (failed ones are dropped, as
//! teleoperators do): `vl_embeds` [N,S,D], `vl_embeds_uncond` [N,S,D], `state` [N,4],
//! `actions` [N,T,A] (the next T executed position commands, zero-padded to A; past the end of the
//! plan the last command repeats) and `embodiment_id` [N] (i64, all 0).
//!
//! With `--prefix L,G,d` (for `tools/train_demo_smolvla.py`), also the toy VLM prefix of
//! `src/sim/encode.rs` for an expert of L layers, G KV heads of head_dim d (SmolVLA's RoPE):
//! `prefix_features` and `prefix_features_uncond` [N,P,F], the projections `prefix_proj_k` and
//! `prefix_proj_v` [L,G·d,F], and for the first 4 samples the prefix that closed-loop evaluation
//! builds (`encode_prefix_observation`), `prefix_check_keys`, `prefix_check_values`,
//! `prefix_check_keys_uncond` [L,4,P,G,d], so the training script can check that it computes the
//! same prefix.

use std::collections::HashMap;
use std::path::PathBuf;

use acg::models::expert::RopeStyle;
use acg::sim::encode::{prefix_features, prefix_projections, PREFIX_FEATURES};
use acg::sim::{
    encode_observation, encode_prefix_observation, expert_plan, Env, ExpertNoise, Outcome, PrefixEncoding,
    TaskSpec,
};
use clap::Parser;
use safetensors::{tensor::TensorView, Dtype};

#[derive(Parser)]
struct Args {
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 600)]
    episodes: usize,
    /// First scene seed (eval uses seeds from 1_000_000 on, so keep this small).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    #[arg(long, default_value = "press")]
    task: String,
    /// VL width D of the model to train.
    #[arg(long, default_value_t = 64)]
    width: usize,
    #[arg(long, default_value_t = 16)]
    horizon: usize,
    #[arg(long, default_value_t = 8)]
    action_dim: usize,
    /// Steps recorded after the press (the hold).
    #[arg(long, default_value_t = 4)]
    tail: usize,
    /// Multiplies the jitter, jerk and overshoot sizes of the teleoperation noise.
    #[arg(long, default_value_t = 1.0)]
    noise_scale: f64,
    /// Clean expert (no teleoperation noise), for comparison.
    #[arg(long)]
    clean: bool,
    /// Also write the toy VLM prefix for an expert of L layers, G KV heads of head_dim d: "L,G,d".
    #[arg(long)]
    prefix: Option<String>,
}

const CHECK_SAMPLES: usize = 4;

fn bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a = Args::parse();
    let spec = TaskSpec::by_name(&a.task)?;
    let noise = if a.clean { ExpertNoise::none() } else { ExpertNoise::teleop().scaled(a.noise_scale) };
    let (t, ad) = (a.horizon, a.action_dim);
    let prefix = match &a.prefix {
        None => None,
        Some(p) => {
            let v: Vec<usize> = p.split(',').map(|x| x.trim().parse()).collect::<Result<_, _>>()?;
            let [layers, kv_heads, head_dim] = v[..] else { return Err("--prefix takes L,G,d".into()) };
            Some(PrefixEncoding { layers, kv_heads, head_dim, rope: RopeStyle::SmolVla, state: false })
        }
    };
    let (mut pf, mut pfu) = (Vec::new(), Vec::new());
    let (mut ck, mut cv, mut cku) = (Vec::new(), Vec::new(), Vec::new());
    let (mut vl, mut un, mut st, mut act) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut n, mut kept, mut s_tok) = (0usize, 0usize, 0usize);
    let mut fails = HashMap::new();
    let (mut jerk_sum, mut atv_sum) = (0.0, 0.0);
    for ep in 0..a.episodes {
        let seed = a.seed + ep as u64;
        let mut env = Env::new(spec.clone(), seed);
        let plan = expert_plan(&env, &noise, seed, spec.max_steps + t);
        let mut obs = Vec::new();
        let mut feats = Vec::new();
        while !env.done() {
            obs.push(encode_observation(&env, a.width));
            feats.push(env.clone());
            env.step(plan[env.t]);
        }
        if env.outcome != Some(Outcome::Success) {
            *fails.entry(format!("{:?}", env.outcome.unwrap())).or_insert(0) += 1;
            continue;
        }
        // The hold after the press, so the policy learns to stay.
        for _ in 0..a.tail {
            let mut e2 = env.clone();
            e2.outcome = None;
            obs.push(encode_observation(&e2, a.width));
            feats.push(e2);
        }
        kept += 1;
        let end = env.approach_end();
        let ee: Vec<f32> = env.trajectory[..=end].iter().flat_map(|p| [p[0] as f32, p[1] as f32]).collect();
        let cmds: Vec<f32> = env.commands.iter().flat_map(|p| [p[0] as f32, p[1] as f32]).collect();
        jerk_sum += acg::metrics::jerk_rms(&ee, 2, spec.dt)?;
        atv_sum += acg::metrics::atv(&cmds, 2, spec.dt)?;
        for (k, o) in obs.iter().enumerate() {
            s_tok = o.vl_tokens;
            vl.extend_from_slice(&o.vl_embeds);
            un.extend_from_slice(&o.vl_uncond.as_ref().unwrap().0);
            st.extend_from_slice(&o.state);
            for j in 0..t {
                let c = plan[(k + j).min(plan.len() - 1)];
                let mut row = vec![0f32; ad];
                row[0] = c[0] as f32;
                row[1] = c[1] as f32;
                act.extend_from_slice(&row);
            }
            if let Some(p) = &prefix {
                let e = &feats[k];
                pf.extend(prefix_features(e, true));
                pfu.extend(prefix_features(e, false));
                if n < CHECK_SAMPLES {
                    let o = encode_prefix_observation(e, p);
                    let (c, u) = (o.prefix.unwrap(), o.prefix_uncond.unwrap());
                    ck.push(c.keys);
                    cv.push(c.values);
                    cku.push(u.keys);
                }
            }
            n += 1;
        }
    }
    let ids: Vec<u8> = (0..n).flat_map(|_| 0i64.to_le_bytes()).collect();
    let (bvl, bun, bst, bact) = (bytes(&vl), bytes(&un), bytes(&st), bytes(&act));
    let d = a.width;
    let mut views = vec![
        ("vl_embeds", TensorView::new(Dtype::F32, vec![n, s_tok, d], &bvl)?),
        ("vl_embeds_uncond", TensorView::new(Dtype::F32, vec![n, s_tok, d], &bun)?),
        ("state", TensorView::new(Dtype::F32, vec![n, 4], &bst)?),
        ("actions", TensorView::new(Dtype::F32, vec![n, t, ad], &bact)?),
        ("embodiment_id", TensorView::new(Dtype::I64, vec![n], &ids)?),
    ];
    // [C][L, 1, P, G, d] → [L, C, P, G, d].
    let interleave = |per: &[Vec<f32>], layers: usize| -> Vec<u8> {
        let chunk = per.first().map_or(0, |v| v.len() / layers);
        bytes(
            &(0..layers)
                .flat_map(|l| per.iter().flat_map(move |v| v[l * chunk..][..chunk].to_vec()))
                .collect::<Vec<_>>(),
        )
    };
    let prefix_bytes = prefix.map(|p| {
        let (k, v) = prefix_projections(p.layers, p.kv_width());
        (
            p,
            bytes(&pf),
            bytes(&pfu),
            bytes(&k),
            bytes(&v),
            interleave(&ck, p.layers),
            interleave(&cv, p.layers),
            interleave(&cku, p.layers),
        )
    });
    if let Some((p, bf, bfu, bk, bv, bck, bcv, bcku)) = &prefix_bytes {
        let tokens = s_tok + 1;
        let (w, f, c) = (p.kv_width(), PREFIX_FEATURES, ck.len());
        let check = vec![p.layers, c, tokens, p.kv_heads, p.head_dim];
        views.extend([
            ("prefix_features", TensorView::new(Dtype::F32, vec![n, tokens, f], bf)?),
            ("prefix_features_uncond", TensorView::new(Dtype::F32, vec![n, tokens, f], bfu)?),
            ("prefix_proj_k", TensorView::new(Dtype::F32, vec![p.layers, w, f], bk)?),
            ("prefix_proj_v", TensorView::new(Dtype::F32, vec![p.layers, w, f], bv)?),
            ("prefix_check_keys", TensorView::new(Dtype::F32, check.clone(), bck)?),
            ("prefix_check_values", TensorView::new(Dtype::F32, check.clone(), bcv)?),
            ("prefix_check_keys_uncond", TensorView::new(Dtype::F32, check, bcku)?),
        ]);
    }
    let meta = HashMap::from([
        ("task".to_string(), spec.name.to_string()),
        ("dt".to_string(), spec.dt.to_string()),
        ("episodes_kept".to_string(), kept.to_string()),
    ]);
    std::fs::write(&a.out, safetensors::serialize(views, Some(meta))?)?;
    eprintln!(
        "make_demos: {kept}/{} expert episodes succeeded (failures: {fails:?}); {n} samples → {}",
        a.episodes,
        a.out.display()
    );
    eprintln!(
        "  expert (kept episodes): ATV {:.3} units/s, JerkRMS (end-effector, approach) {:.1} units/s³",
        atv_sum / kept.max(1) as f64,
        jerk_sum / kept.max(1) as f64
    );
    Ok(())
}
