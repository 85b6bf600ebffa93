//! The evaluation figure (SVG or PNG, with `plotters`): one episode's end-effector trajectory per method
//! side by side, coloured by time, over the buttons; below, bar charts of success and JerkRMS.

use std::path::Path;

use plotters::coord::ranged1d::SegmentValue;
use plotters::prelude::*;

use super::MethodResult;
use crate::error::{Error, Result};
use crate::sim::Outcome;

/// Time colour: dark blue (start) → teal → yellow (end), a viridis-like ramp.
fn time_colour(f: f64) -> RGBColor {
    const STOPS: [(f64, [f64; 3]); 5] = [
        (0.0, [68.0, 1.0, 84.0]),
        (0.25, [59.0, 82.0, 139.0]),
        (0.5, [33.0, 145.0, 140.0]),
        (0.75, [94.0, 201.0, 98.0]),
        (1.0, [253.0, 231.0, 37.0]),
    ];
    let f = f.clamp(0.0, 1.0);
    let i = STOPS.iter().position(|s| s.0 >= f).unwrap_or(4).max(1);
    let (a, b) = (STOPS[i - 1], STOPS[i]);
    let w = (f - a.0) / (b.0 - a.0);
    let c = |k: usize| (a.1[k] + w * (b.1[k] - a.1[k])).round() as u8;
    RGBColor(c(0), c(1), c(2))
}

fn circle(c: [f64; 2], r: f64) -> Vec<(f64, f64)> {
    (0..=40)
        .map(|i| {
            let th = i as f64 / 40.0 * std::f64::consts::TAU;
            (c[0] + r * th.cos(), c[1] + r * th.sin())
        })
        .collect()
}

fn short(o: Outcome) -> String {
    match o {
        Outcome::Success => "success".into(),
        Outcome::WrongButton(b) => format!("pressed wrong button {b}"),
        Outcome::Timeout => "time-out".into(),
    }
}

/// The figure's font: DejaVu Sans, see assets/fonts/DejaVu-LICENSE.
static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// The figure's format from a file name: `svg` or `png` (checked before an evaluation runs).
fn format_of(path: &Path) -> Result<&'static str> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    match ext.as_str() {
        "svg" => Ok("svg"),
        "png" => Ok("png"),
        _ => Err(Error::InvalidArgument(format!(
            "--plot {}: unknown figure format `{}` (name the file *.svg or *.png)",
            crate::error::shown(path),
            crate::error::escape(&ext)
        ))),
    }
}

/// Checks, before an evaluation runs, that `path` names a figure format and can be written
/// without replacing any of `inputs` (see [`crate::io::check_output`]).
pub fn check_plot_path(flag: &str, path: &Path, inputs: &[(String, std::path::PathBuf)]) -> Result<()> {
    format_of(path)?;
    crate::io::check_output(flag, path, inputs).map(|_| ())
}

/// Writes the figure (atomically: a temporary file renamed into place); `episode` picks which
/// episode of seed 0 to draw (the same scene for every method). `.svg` or `.png`, by the file name.
pub fn write_plot(path: &Path, results: &[MethodResult], press_radius: f64, episode: usize) -> Result<()> {
    let format = format_of(path)?;
    let ran: Vec<&MethodResult> = results.iter().collect();
    if ran.is_empty() {
        return Err(Error::InvalidArgument("--plot: no method ran, nothing to plot".into()));
    }
    let err = |e: String| Error::InvalidArgument(format!("--plot {}: {e}", crate::error::shown(path)));
    let panel = 320u32;
    let w = (panel * ran.len() as u32).max(960);
    let h = 30 + panel + 40 + 300;
    // Text is laid out with this font in both formats (and rasterised with it in PNGs).
    static REGISTER: std::sync::Once = std::sync::Once::new();
    REGISTER.call_once(|| {
        // The font is compiled in and known good; a failure would only lose the text.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
    if format == "svg" {
        let mut svg = String::new();
        draw(
            SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area(),
            &ran,
            press_radius,
            episode,
            panel,
        )
        .map_err(err)?;
        crate::io::write_atomic(path, svg.as_bytes())
    } else {
        // The temporary file keeps the .png extension, which the bitmap backend's encoder reads.
        crate::io::write_atomic_with(path, |tmp| {
            draw(BitMapBackend::new(tmp, (w, h)).into_drawing_area(), &ran, press_radius, episode, panel)
                .map_err(err)
        })
    }
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    ran: &[&MethodResult],
    press_radius: f64,
    episode: usize,
    panel: u32,
) -> std::result::Result<(), String> {
    let err = |e: String| e;
    let n = ran.len();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let (band, rest) = root.split_vertically(30);
    band.draw_text(
        "Same episode per method: end-effector path, colour = time (dark blue → yellow); \
         red disc = instructed button (press radius)",
        &("sans-serif", 15).into_text_style(&band),
        (10, 8),
    )
    .map_err(|e| err(e.to_string()))?;
    let (top, bottom) = rest.split_vertically(panel + 40);
    let panels = top.split_evenly((1, n));
    for (r, area) in ran.iter().zip(panels.iter()) {
        let ep = r.episodes.first().and_then(|s| s.get(episode).or(s.first()));
        let Some(ep) = ep else { continue };
        let title = format!("{} — {} ({} steps)", r.label(), short(ep.outcome), ep.steps);
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 14))
            .margin(8)
            .x_label_area_size(22)
            .y_label_area_size(32)
            .build_cartesian_2d(-1.0f64..1.0, -1.0f64..1.0)
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .x_labels(5)
            .y_labels(5)
            .light_line_style(WHITE)
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for (b, c) in ep.buttons.iter().enumerate() {
            let colour = if b == ep.target { RGBColor(214, 39, 40) } else { RGBColor(150, 150, 150) };
            chart
                .draw_series(std::iter::once(Polygon::new(
                    circle(*c, press_radius),
                    colour.mix(0.35).filled(),
                )))
                .map_err(|e| err(e.to_string()))?;
            chart
                .draw_series(std::iter::once(PathElement::new(
                    circle(*c, press_radius),
                    colour.stroke_width(1),
                )))
                .map_err(|e| err(e.to_string()))?;
        }
        let m = ep.trajectory.len().max(2) - 1;
        chart
            .draw_series(ep.trajectory.windows(2).enumerate().map(|(i, s)| {
                PathElement::new(
                    vec![(s[0][0], s[0][1]), (s[1][0], s[1][1])],
                    time_colour(i as f64 / m as f64).stroke_width(2),
                )
            }))
            .map_err(|e| err(e.to_string()))?;
    }

    // Bars: success (mean ± std over seeds) and JerkRMS.
    let halves = bottom.split_evenly((1, 2));
    let names: Vec<String> = ran.iter().map(|r| r.label()).collect();
    let bar_colour = |i: usize| Palette99::pick(i).to_rgba();
    let label = |v: &SegmentValue<usize>| match v {
        SegmentValue::CenterOf(i) | SegmentValue::Exact(i) => names.get(*i).cloned().unwrap_or_default(),
        SegmentValue::Last => String::new(),
    };
    {
        let mut chart = ChartBuilder::on(&halves[0])
            .caption("success % (mean ± std over seeds)", ("sans-serif", 15))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(40)
            .build_cartesian_2d((0..n).into_segmented(), 0.0f64..105.0)
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_label_formatter(&label)
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for (i, r) in ran.iter().enumerate() {
            let (m, sd) = r.success();
            let mut bar = Rectangle::new(
                [(SegmentValue::Exact(i), 0.0), (SegmentValue::Exact(i + 1), m)],
                bar_colour(i).filled(),
            );
            bar.set_margin(0, 0, 12, 12);
            chart.draw_series(std::iter::once(bar)).map_err(|e| err(e.to_string()))?;
            chart
                .draw_series(std::iter::once(PathElement::new(
                    vec![
                        (SegmentValue::CenterOf(i), (m - sd).max(0.0)),
                        (SegmentValue::CenterOf(i), (m + sd).min(105.0)),
                    ],
                    BLACK.stroke_width(2),
                )))
                .map_err(|e| err(e.to_string()))?;
        }
    }
    {
        let top = ran.iter().map(|r| r.jerk_rms()).filter(|x| x.is_finite()).fold(1.0f64, f64::max) * 1.1;
        let mut chart = ChartBuilder::on(&halves[1])
            .caption("JerkRMS, approach phase (units/s³)", ("sans-serif", 15))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d((0..n).into_segmented(), 0.0f64..top)
            .map_err(|e| err(e.to_string()))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_label_formatter(&label)
            .draw()
            .map_err(|e| err(e.to_string()))?;
        for (i, r) in ran.iter().enumerate() {
            let j = r.jerk_rms();
            let j = if j.is_finite() { j } else { 0.0 };
            let mut bar = Rectangle::new(
                [(SegmentValue::Exact(i), 0.0), (SegmentValue::Exact(i + 1), j)],
                bar_colour(i).filled(),
            );
            bar.set_margin(0, 0, 12, 12);
            chart.draw_series(std::iter::once(bar)).map_err(|e| err(e.to_string()))?;
        }
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}
