//! The evaluation figures (SVG or PNG, with `plotters`): one episode's end-effector trajectory per
//! method side by side, coloured by time, over the buttons, with bar charts of success and JerkRMS
//! below ([`write_plot`]); and a sweep's success and JerkRMS against the swept value
//! ([`write_sweep_plot`]).

use std::path::Path;

use plotters::coord::ranged1d::SegmentValue;
use plotters::prelude::*;

use super::{MethodResult, Sweep};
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

/// Text is laid out with [`FONT`] in both formats (and rasterised with it in PNGs).
fn register_font() {
    static REGISTER: std::sync::Once = std::sync::Once::new();
    REGISTER.call_once(|| {
        // The font is compiled in and known good; a failure would only lose the text.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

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
    register_font();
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

/// Writes a sweep's figure (atomically; `.svg` or `.png` by the file name): success % (mean ± std
/// over seeds) and JerkRMS (mean ± std over seeds of each seed's mean) against the swept value,
/// with the reference method as a dashed line. `results` are [`Sweep::methods`]' in order;
/// `subtitle` says what ran (episodes, seeds, task).
pub fn write_sweep_plot(path: &Path, sweep: &Sweep, results: &[MethodResult], subtitle: &str) -> Result<()> {
    let format = format_of(path)?;
    if results.len() != sweep.points.len() + 1 {
        return Err(Error::Internal(format!(
            "a sweep of {} values needs {} results, found {}",
            sweep.points.len(),
            sweep.points.len() + 1,
            results.len()
        )));
    }
    let err = |e: String| Error::InvalidArgument(format!("--plot {}: {e}", crate::error::shown(path)));
    let (w, h) = (1000u32, 450u32);
    register_font();
    if format == "svg" {
        let mut svg = String::new();
        draw_sweep(SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area(), sweep, results, subtitle)
            .map_err(err)?;
        crate::io::write_atomic(path, svg.as_bytes())
    } else {
        crate::io::write_atomic_with(path, |tmp| {
            draw_sweep(BitMapBackend::new(tmp, (w, h)).into_drawing_area(), sweep, results, subtitle)
                .map_err(err)
        })
    }
}

fn draw_sweep<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    sweep: &Sweep,
    results: &[MethodResult],
    subtitle: &str,
) -> std::result::Result<(), String> {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let (line, grey) = (RGBColor(31, 119, 180), RGBColor(120, 120, 120));
    root.fill(&WHITE).map_err(e)?;
    let (band, rest) = root.split_vertically(66);
    let text = |size: u32| ("sans-serif", size).into_text_style(&band);
    band.draw_text(&format!("Sweep: {}", sweep.describe()), &text(16), (10, 6)).map_err(e)?;
    band.draw_text(subtitle, &text(13), (10, 27)).map_err(e)?;
    // The legend, once for both panels, where it cannot hide a point.
    band.draw(&PathElement::new(vec![(12, 54), (40, 54)], line.stroke_width(2))).map_err(e)?;
    band.draw_text(
        &format!("{} at each value (error bars: ± std over seeds)", sweep.swept_label()),
        &text(13),
        (46, 47),
    )
    .map_err(e)?;
    band.draw(&PathElement::new(vec![(520, 54), (532, 54)], grey.stroke_width(2))).map_err(e)?;
    band.draw(&PathElement::new(vec![(536, 54), (548, 54)], grey.stroke_width(2))).map_err(e)?;
    band.draw_text(&format!("reference: {}", sweep.reference.label()), &text(13), (554, 47)).map_err(e)?;

    // The values sit at x = 0, 1, …, n − 1 (evenly, in the order given), labelled with the value.
    let n = sweep.points.len();
    let ticks: Vec<String> = (0..n).map(|i| sweep.value_text(i)).collect();
    let tick = |x: &f64| {
        let i = x.round();
        match (x - i).abs() < 1e-6 && i >= 0.0 {
            true => ticks.get(i as usize).cloned().unwrap_or_default(),
            false => String::new(),
        }
    };
    let (points, reference) = results.split_at(n);
    let reference = &reference[0];
    let finite = |x: f64| if x.is_finite() { x } else { 0.0 };
    let (x0, x1) = (-0.5, n as f64 - 0.5);
    for (k, area) in rest.split_evenly((1, 2)).iter().enumerate() {
        let stat = |r: &MethodResult| if k == 0 { r.success() } else { r.jerk_rms_over_seeds() };
        let (lo, hi, caption) = if k == 0 {
            (0.0, 105.0, "success % (mean ± std over seeds)")
        } else {
            let top = points
                .iter()
                .chain(std::iter::once(reference))
                .map(|r| {
                    let (m, s) = stat(r);
                    finite(m) + finite(s)
                })
                .fold(1.0f64, f64::max);
            (0.0, top * 1.1, "JerkRMS, approach phase (units/s³)")
        };
        let mut chart = ChartBuilder::on(area)
            .caption(caption, ("sans-serif", 14))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(x0..x1, lo..hi)
            .map_err(e)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .light_line_style(WHITE)
            .x_labels(n)
            .x_label_formatter(&tick)
            .x_desc(sweep.key.axis())
            .y_label_formatter(&|y: &f64| format!("{y:.0}"))
            .draw()
            .map_err(e)?;
        let (rm, _) = stat(reference);
        if rm.is_finite() {
            chart
                .draw_series(DashedLineSeries::new([(x0, rm), (x1, rm)], 12, 4, grey.stroke_width(2)))
                .map_err(e)?;
        }
        let at: Vec<(f64, f64)> =
            points.iter().enumerate().map(|(i, r)| (i as f64, finite(stat(r).0))).collect();
        chart.draw_series(LineSeries::new(at.clone(), line.stroke_width(2))).map_err(e)?;
        chart
            .draw_series(points.iter().enumerate().map(|(i, r)| {
                let (m, s) = stat(r);
                let (m, s) = (finite(m), finite(s));
                ErrorBar::new_vertical(
                    i as f64,
                    (m - s).max(lo),
                    m,
                    (m + s).min(hi),
                    line.stroke_width(2),
                    10,
                )
            }))
            .map_err(e)?;
        chart.draw_series(at.iter().map(|p| Circle::new(*p, 4, line.filled()))).map_err(e)?;
    }
    root.present().map_err(e)?;
    Ok(())
}
