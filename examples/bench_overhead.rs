//! Per-call latency of `Policy::sample` on a checkpoint, for the Python-overhead comparison in
//! BENCHMARKS.md (`tools/bench_python_overhead.py` runs this and the Python path side by side).
//!
//! `cargo run --release --example bench_overhead -- MODEL_DIR OBS.safetensors NOISE.safetensors CALLS`
//! prints one JSON line per setting: `{"setting", "calls", "p10_us", "p50_us", "p90_us"}`, each call
//! timed alone after a warm-up, inputs built once (as a control loop reusing its buffers would).

use std::path::Path;
use std::time::Instant;

use acg::observation::read_noise;
use acg::{Guidance, Noise, Observation, Policy, SampleOptions};

fn main() -> acg::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() != 5 {
        eprintln!("usage: bench_overhead MODEL_DIR OBS.safetensors NOISE.safetensors CALLS");
        std::process::exit(2);
    }
    let mut policy = Policy::load(Path::new(&args[1]))?;
    let obs = Observation::from_file(Path::new(&args[2]))?;
    let (noise, _) = read_noise(Path::new(&args[3]))?;
    let calls: usize = args[4].parse().expect("CALLS is a number");
    let info = policy.info().clone();
    // A 16-step ACG chunk is ~40× longer than a 1-step vanilla one: a fifth of the calls.
    for (setting, steps, guidance, calls) in [
        ("vanilla, 1 step", 1, Guidance::vanilla(), calls),
        ("acg, 16 steps", 16, Guidance::acg(3.0, info.default_acg_blocks.clone()), (calls / 5).max(10)),
    ] {
        let opts = SampleOptions { steps: Some(steps), guidance, ..Default::default() };
        let mut times = Vec::with_capacity(calls);
        for i in 0..calls + calls / 10 {
            let t0 = Instant::now();
            let a = policy.sample(&obs, &Noise::Given(noise.clone()), &opts)?;
            let dt = t0.elapsed();
            std::hint::black_box(&a);
            if i >= calls / 10 {
                times.push(dt.as_nanos() as f64 / 1e3);
            }
        }
        times.sort_by(f64::total_cmp);
        let q = |p: f64| times[((times.len() - 1) as f64 * p).round() as usize];
        println!(
            "{{\"setting\": \"{setting}\", \"calls\": {calls}, \"p10_us\": {:.2}, \"p50_us\": {:.2}, \"p90_us\": {:.2}}}",
            q(0.1),
            q(0.5),
            q(0.9)
        );
    }
    Ok(())
}
