//! Open-loop probe of a model's chunks on the press task: at the start of an episode and holding on
//! the instructed button, per guidance, the mean distance of the chunk's mean command from the button
//! (bias), the commands' spread around their mean, and the chunk's JerkRMS (dt = 1).
//!
//! ```text
//! cargo run --release --example probe -- assets/demo-model
//! ```

use acg::checkpoint::Checkpoint;
use acg::device::AnyPolicy;
use acg::sim::{encode_observation, Env, TaskSpec};
use acg::{Guidance, Noise, SampleOptions};
fn main() {
    let m = std::env::args().nth(1).unwrap_or_else(|| "assets/demo-model".into());
    let w = Checkpoint::open(m.as_ref()).unwrap().load().unwrap();
    let mut p = AnyPolicy::Cpu(acg::Policy::new(acg::cpu::CpuBackend::new(), w).unwrap());
    let mut gs = vec![Guidance::vanilla()];
    for (s, b) in [(2.0, vec![9]), (3.0, vec![9]), (2.0, vec![7, 9, 11]), (2.0, vec![13, 15]), (2.0, vec![3])]
    {
        gs.push(Guidance::acg(s, b.clone()));
        gs.push(Guidance::incoherent(b));
    }
    for phase in ["hold", "start"] {
        println!("phase {phase}");
        for g in &gs {
            let (mut bias, mut jit, mut jerk, mut n) = (0.0, 0.0, 0.0, 0.0);
            for s in 0..20u64 {
                let mut env = Env::new(TaskSpec::press(), 2_000_000 + s);
                if phase == "hold" {
                    env.pos = env.buttons[env.target];
                }
                let g0 = env.buttons[env.target];
                let obs = encode_observation(&env, 64);
                for k in 0..3 {
                    let a = p.sample(&obs, &Noise::Seed(s * 10 + k), &opts(g)).unwrap();
                    let c: Vec<[f64; 2]> =
                        a.item(0).chunks(a.dim).map(|r| [r[0] as f64, r[1] as f64]).collect();
                    let mx = c.iter().map(|r| r[0]).sum::<f64>() / 16.0;
                    let my = c.iter().map(|r| r[1]).sum::<f64>() / 16.0;
                    if phase == "hold" {
                        bias += ((mx - g0[0]).powi(2) + (my - g0[1]).powi(2)).sqrt();
                        jit += (c.iter().map(|r| (r[0] - mx).powi(2) + (r[1] - my).powi(2)).sum::<f64>()
                            / 16.0)
                            .sqrt();
                    }
                    let flat: Vec<f32> = c.iter().flat_map(|r| [r[0] as f32, r[1] as f32]).collect();
                    jerk += acg::metrics::jerk_rms(&flat, 2, 1.0).unwrap();
                    n += 1.0;
                }
            }
            println!(
                "  {:<28} bias {:.4} spread {:.4} chunk JerkRMS (dt = 1) {:.4}",
                acg::eval::label(g),
                bias / n,
                jit / n,
                jerk / n
            );
        }
    }
}

fn opts(g: &Guidance) -> SampleOptions {
    SampleOptions { steps: None, guidance: g.clone(), ..Default::default() }
}
