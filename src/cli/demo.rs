//! `acg demo`: vanilla vs ACG vs incoherent in closed loop on the built-in demo model.

use std::path::{Path, PathBuf};

use acg::checkpoint::Checkpoint;
use acg::device::DeviceChoice;
use acg::eval::{check_plot_path, EvalOptions, Method};
use acg::guidance::DEFAULT_SCALE;
use acg::sim::TaskSpec;
use acg::{Guidance, Result};

use super::args::DeviceArgs;
use super::{load, model_inputs, print_note, DEFAULT_MODEL};

/// The closed-loop demo: a few episodes of the press task, vanilla vs ACG vs incoherent, with the
/// checkpoint's recommended ACG settings.
pub(super) fn demo(model: Option<&Path>, dev: &DeviceArgs) -> Result<()> {
    let dev = dev.parse(DeviceChoice::Auto)?;
    let dir = model.map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from(DEFAULT_MODEL));
    let ck = Checkpoint::open(&dir)?;
    let spec = ck.spec();
    let info = spec.info.clone();
    let (scale, blocks) = (info.recommended_scale.unwrap_or(DEFAULT_SCALE), info.default_acg_blocks.clone());
    let opts = EvalOptions {
        task: TaskSpec::press(),
        episodes: 10,
        seeds: 3,
        steps: None,
        first_seed: 0,
        execute: None,
    };
    let gs =
        [Guidance::vanilla(), Guidance::acg(scale, blocks.clone()), Guidance::incoherent(blocks.clone())]
            .map(Method::from);
    acg::eval::check(&spec, &opts, &gs)?;
    let plot = PathBuf::from("acg-demo.svg");
    check_plot_path("the demo's figure", &plot, &model_inputs(&ck))?;
    let (mut policy, note) = load(&mut || ck.load(), &dev)?;
    print_note(note);
    println!("acg demo: {} on {}", dir.display(), policy.device_name());
    println!(
        "  {}: {} blocks, D = {}, T = {}, A = {}, {} steps; ACG s = {scale}, blocks {blocks:?}",
        info.variant, info.num_blocks, info.block_width, info.horizon, info.action_dim, info.default_steps
    );
    let results = acg::eval::evaluate(&mut policy, &opts, &gs, &mut |l| eprintln!("  {l}"))?;
    println!();
    print!("{}", acg::eval::format_table(&results, &opts));
    acg::eval::write_plot(&plot, &results, opts.task.press_radius, 0)?;
    let shown = std::env::current_dir().map(|d| d.join(&plot)).unwrap_or(plot);
    println!("figure: {}", shown.display());
    // Through cargo, as the demo itself was started (the binary is not on PATH after `cargo run`).
    println!("full evaluation: cargo run --release -- eval --episodes 50 --seeds 3 --plot eval.svg");
    Ok(())
}
