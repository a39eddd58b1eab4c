//! curves.png: returns against env steps (training episodes and evaluations) and the learner's
//! losses against updates, drawn with plotters.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use crate::metrics::RunStats;

/// Fonts searched for labels, in order; without any the curves are drawn unlabelled.
const FONTS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Registers a system font for plotters once; `false` when none was found.
fn fonts_available() -> bool {
    static FOUND: OnceLock<bool> = OnceLock::new();
    *FOUND.get_or_init(|| {
        for path in FONTS {
            if let Ok(bytes) = std::fs::read(path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        tracing::warn!(
            "no DejaVuSans font found (Debian package fonts-dejavu-core); curves.png has no labels"
        );
        false
    })
}

fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if !lo.is_finite() {
        (0.0, 1.0)
    } else if hi - lo < 1e-9 {
        (lo - 1.0, hi + 1.0)
    } else {
        let pad = 0.05 * (hi - lo);
        (lo - pad, hi + pad)
    }
}

use plotters::coord::types::RangedCoordf64;

type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Caption and the two axes (description, range) of one panel.
struct Axes {
    caption: String,
    x: (&'static str, std::ops::Range<f64>),
    y: (&'static str, std::ops::Range<f64>),
}

/// An axis label short enough not to run into its neighbours: 25000 → "25k", 0.5 → "0.5".
fn compact(v: f64) -> String {
    if v.abs() >= 1e6 {
        format!("{}M", v / 1e6)
    } else if v.abs() >= 1e4 {
        format!("{}k", v / 1e3)
    } else if v.fract() == 0.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.1}")
    }
}

/// A panel with its mesh drawn; without a font, without any text.
fn panel<'a, 'b>(
    area: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    labels: bool,
    axes: Axes,
) -> anyhow::Result<Chart<'a, 'b>> {
    let mut builder = ChartBuilder::on(area);
    builder
        .margin(12)
        .x_label_area_size(if labels { 36 } else { 0 })
        .y_label_area_size(if labels { 60 } else { 0 });
    if labels {
        builder.caption(axes.caption, ("sans-serif", 20));
    }
    let mut chart = builder.build_cartesian_2d(axes.x.1, axes.y.1)?;
    let mut mesh = chart.configure_mesh();
    if labels {
        mesh.x_desc(axes.x.0)
            .y_desc(axes.y.0)
            .x_labels(6)
            .x_label_formatter(&|x| compact(*x))
            .y_label_formatter(&|y| compact(*y));
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw()?;
    Ok(chart)
}

/// An evaluation curve: `points` joined by a line with a dot at each, in the legend as `label`.
fn evaluations<'b>(
    chart: &mut Chart<'_, 'b>,
    points: &[(u64, f64)],
    label: &str,
    color: RGBColor,
) -> anyhow::Result<()> {
    let style = color.stroke_width(2);
    chart
        .draw_series(LineSeries::new(
            points.iter().map(|&(x, y)| (x as f64, y)),
            style,
        ))?
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], style));
    chart.draw_series(
        points
            .iter()
            .map(|&(x, y)| Circle::new((x as f64, y), 3, color.filled())),
    )?;
    Ok(())
}

/// The series' legend at `position`.
fn legend<'a, 'b: 'a>(
    chart: &mut Chart<'a, 'b>,
    position: SeriesLabelPosition,
) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(position)
        .draw()?;
    Ok(())
}

/// The legend of train value `i` of the losses panel: its metrics.csv name, spaced.
fn loss_label(stats: &RunStats, i: usize) -> String {
    stats
        .train_columns
        .get(i)
        .map_or_else(|| format!("train value {}", i + 1), |c| c.replace('_', " "))
}

/// Draws `stats` into `path` (written to a temporary file and renamed, so readers never see a
/// half-written picture).
pub fn draw(
    path: &Path,
    title: &str,
    stats: &RunStats,
    total_env_steps: u64,
) -> anyhow::Result<()> {
    let labels = fonts_available();
    let tmp = path.with_extension("tmp.png");
    {
        let root = BitMapBackend::new(&tmp, (1200, 480)).into_drawing_area();
        root.fill(&WHITE)?;
        let (left, right) = root.split_horizontally(720);

        let returns = stats.episodes.iter().chain(&stats.evals).map(|p| p.1);
        let (lo, hi) = bounds(returns);
        let axes = Axes {
            caption: format!("{title}: return"),
            x: ("env steps", 0.0..total_env_steps.max(1) as f64),
            y: ("return", lo..hi),
        };
        let mut chart = panel(&left, labels, axes)?;
        let episode_color = RGBColor(150, 170, 210);
        chart
            .draw_series(LineSeries::new(
                stats.episodes.iter().map(|&(x, y)| (x as f64, y)),
                episode_color,
            ))?
            .label("training episodes")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], episode_color));
        evaluations(&mut chart, &stats.evals, "evaluation (deterministic)", RED)?;
        if labels {
            legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        }

        let max_updates = stats.losses.last().map_or(1, |l| l.0).max(1) as f64;
        let (qlo, qhi) = bounds(stats.losses.iter().flat_map(|l| [l.1, l.2]));
        let axes = Axes {
            caption: "learner losses".into(),
            x: ("updates", 0.0..max_updates),
            y: ("loss", qlo..qhi),
        };
        let mut chart = panel(&right, labels, axes)?;
        chart
            .draw_series(LineSeries::new(
                stats.losses.iter().map(|l| (l.0 as f64, l.1)),
                BLUE,
            ))?
            .label(loss_label(stats, 0))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLUE));
        chart
            .draw_series(LineSeries::new(
                stats.losses.iter().map(|l| (l.0 as f64, l.2)),
                GREEN,
            ))?
            .label(loss_label(stats, 1))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], GREEN));
        if labels {
            legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        }
        root.present()?;
    }
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// One curve of a comparison plot: evaluation returns against env steps, and for a curve that
/// summarises several runs, the band `(env steps, low, high)` drawn shaded behind it (empty for
/// one run).
pub struct Curve {
    /// The legend's text.
    pub label: String,
    /// `(env steps, return)`, joined by a line.
    pub points: Vec<(u64, f64)>,
    /// `(env steps, low, high)`, shaded in the curve's colour.
    pub band: Vec<(u64, f64, f64)>,
}

/// Several evaluation curves in one panel, one colour each, into `path` (the comparison plots
/// of docs/).
pub fn curves(path: &Path, title: &str, curves: &[Curve]) -> anyhow::Result<()> {
    const COLORS: [RGBColor; 6] = [
        RGBColor(214, 39, 40),
        RGBColor(31, 119, 180),
        RGBColor(44, 160, 44),
        RGBColor(255, 127, 14),
        RGBColor(148, 103, 189),
        RGBColor(140, 86, 75),
    ];
    let labels = fonts_available();
    let tmp = path.with_extension("tmp.png");
    {
        let root = BitMapBackend::new(&tmp, (900, 520)).into_drawing_area();
        root.fill(&WHITE)?;
        let steps = || curves.iter().flat_map(|c| c.points.iter().map(|p| p.0));
        let values = curves.iter().flat_map(|c| {
            let band = c.band.iter().flat_map(|b| [b.1, b.2]);
            c.points.iter().map(|p| p.1).chain(band)
        });
        let max_x = steps().max().unwrap_or(1).max(1) as f64;
        let (lo, hi) = bounds(values);
        let axes = Axes {
            caption: title.to_owned(),
            x: ("env steps", 0.0..max_x * 1.02),
            y: ("evaluation return", lo..hi),
        };
        let mut chart = panel(&root, labels, axes)?;
        for (i, curve) in curves.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            if !curve.band.is_empty() {
                let upper = curve.band.iter().map(|b| (b.0 as f64, b.2));
                let lower = curve.band.iter().rev().map(|b| (b.0 as f64, b.1));
                chart.draw_series(std::iter::once(Polygon::new(
                    upper.chain(lower).collect::<Vec<_>>(),
                    color.mix(0.18).filled(),
                )))?;
            }
            evaluations(&mut chart, &curve.points, &curve.label, color)?;
        }
        if labels {
            legend(&mut chart, SeriesLabelPosition::LowerRight)?;
        }
        root.present()?;
    }
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// A horizontal bar chart of means with 95 % whiskers, one bar per `(label, (mean, half-width))`,
/// into `path` (the study's plots).
pub fn bars(path: &Path, title: &str, rows: &[(String, (f64, f64))]) -> anyhow::Result<()> {
    let labels = fonts_available();
    let tmp = path.with_extension("tmp.png");
    {
        let height = 80 + 44 * rows.len() as u32;
        let root = BitMapBackend::new(&tmp, (1000, height)).into_drawing_area();
        root.fill(&WHITE)?;
        let top = rows
            .iter()
            .map(|(_, (m, h))| m + if h.is_finite() { *h } else { 0.0 })
            .fold(1.0, f64::max);
        let mut builder = ChartBuilder::on(&root);
        builder
            .margin(12)
            .x_label_area_size(if labels { 36 } else { 0 })
            .y_label_area_size(if labels { 280 } else { 0 });
        if labels {
            builder.caption(title, ("sans-serif", 20));
        }
        let n = rows.len() as f64;
        let mut chart = builder.build_cartesian_2d(0.0..top * 1.05, 0.0..n)?;
        let names: Vec<&str> = rows.iter().map(|(l, _)| l.as_str()).collect();
        let name_of = |y: &f64| {
            let i = (n - y - 0.5).round();
            if (y.fract() - 0.5).abs() < 1e-6 && i >= 0.0 && (i as usize) < names.len() {
                names[i as usize].to_owned()
            } else {
                String::new()
            }
        };
        let mut mesh = chart.configure_mesh();
        mesh.disable_y_mesh().y_labels(2 * rows.len() + 1);
        if labels {
            mesh.x_label_formatter(&|x| compact(*x))
                .y_label_formatter(&name_of);
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw()?;
        for (i, (_, (mean, half))) in rows.iter().enumerate() {
            let y = n - i as f64 - 1.0;
            chart.draw_series(std::iter::once(Rectangle::new(
                [(0.0, y + 0.2), (*mean, y + 0.8)],
                RGBColor(110, 140, 200).filled(),
            )))?;
            if half.is_finite() {
                let (lo, hi) = ((mean - half).max(0.0), mean + half);
                chart.draw_series(std::iter::once(PathElement::new(
                    vec![(lo, y + 0.5), (hi, y + 0.5)],
                    BLACK.stroke_width(2),
                )))?;
                for x in [lo, hi] {
                    chart.draw_series(std::iter::once(PathElement::new(
                        vec![(x, y + 0.35), (x, y + 0.65)],
                        BLACK.stroke_width(2),
                    )))?;
                }
            }
        }
        root.present()?;
    }
    std::fs::rename(&tmp, path)?;
    Ok(())
}
