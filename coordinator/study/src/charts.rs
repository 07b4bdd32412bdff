//! Charts as pictures: SVG and PNG line charts (plotters, with an embedded font so no system
//! fontconfig is needed).

use std::panic::{self, AssertUnwindSafe};
use std::path::Path;
use std::sync::OnceLock;

use plotters::backend::{BitMapBackend, DrawingBackend, SVGBackend};
use plotters::chart::{ChartBuilder, SeriesLabelPosition};
use plotters::coord::combinators::{BindKeyPoints, IntoLogRange, LogCoord, WithKeyPoints};
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::drawing::{DrawingArea, DrawingAreaErrorKind, IntoDrawingArea};
use plotters::element::{Circle, DashedPathElement, EmptyElement, PathElement, Text};
use plotters::series::{DashedLineSeries, LineSeries};
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{Color, FontStyle, IntoFont, RGBColor, ShapeStyle, TextStyle, BLACK, WHITE};

/// One line of a chart.
#[derive(Clone, Debug)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    /// Drawn dashed (e.g. a theoretical curve).
    pub dashed: bool,
}

/// A line chart.
#[derive(Clone, Debug)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub log_x: bool,
    pub log_y: bool,
    pub series: Vec<Series>,
    /// Vertical marker lines with a label (e.g. "reuse stops paying").
    pub markers: Vec<(f64, String)>,
}

/// Writes `path.svg` and `path.png` (`path` without extension).
pub fn write_chart(chart: &Chart, path: &Path) -> Result<(), String> {
    ensure_font()?;
    let plan = Plan::new(chart);

    let svg_path = path.with_extension("svg");
    guarded(&svg_path, || {
        let root = SVGBackend::new(&svg_path, SIZE).into_drawing_area();
        render(&root, chart, &plan)?;
        root.present().map_err(|e| e.to_string())
    })?;

    let png_path = path.with_extension("png");
    guarded(&png_path, || {
        let root = BitMapBackend::new(&png_path, SIZE).into_drawing_area();
        render(&root, chart, &plan)?;
        root.present().map_err(|e| e.to_string())
    })?;

    Ok(())
}

/// Picture size in pixels (both formats).
const SIZE: (u32, u32) = (960, 640);
/// The one font family registered (and used for all text).
const FONT: &str = "sans-serif";
/// Fixed series palette (matplotlib's "tab10"); repeats after ten series.
const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];
const MARKER_COLOR: RGBColor = RGBColor(90, 90, 90);

/// Registers the embedded font under [`FONT`] once per process.
fn ensure_font() -> Result<(), String> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font(FONT, FontStyle::Normal, include_bytes!("../assets/DejaVuSans.ttf"))
                .map_err(|_| "charts: the embedded font (DejaVuSans.ttf) could not be loaded".to_string())
        })
        .clone()
}

/// Runs one picture's drawing, turning errors and panics inside plotters into a message naming `file`.
fn guarded(file: &Path, draw: impl FnOnce() -> Result<(), String>) -> Result<(), String> {
    match panic::catch_unwind(AssertUnwindSafe(draw)) {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => Err(format!("cannot write chart {}: {e}", file.display())),
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_string());
            Err(format!("cannot write chart {}: plotting failed: {what}", file.display()))
        }
    }
}

/// One axis' range.
#[derive(Clone, Copy, Debug)]
struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
}

impl Axis {
    /// Whether `v` can be placed on this axis.
    fn accepts(log: bool, v: f64) -> bool {
        v.is_finite() && (!log || v > 0.0)
    }

    /// The range covering `values` (all accepted) plus a 5% margin (multiplicative for log axes).
    fn from_values(log: bool, values: impl Iterator<Item = f64>) -> Option<Axis> {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in values {
            lo = lo.min(v);
            hi = hi.max(v);
        }
        if lo > hi {
            // No values at all (they are all finite here).
            return None;
        }
        let axis = if log {
            let (llo, lhi) = (lo.log10(), hi.log10());
            let margin = if lhi > llo { 0.05 * (lhi - llo) } else { 0.5 };
            let (llo, lhi) = (llo - margin, lhi + margin);
            Axis { lo: 10f64.powf(llo), hi: 10f64.powf(lhi), log }
        } else {
            let span = hi - lo;
            let margin = if span > 0.0 {
                0.05 * span
            } else if lo != 0.0 {
                0.05 * lo.abs()
            } else {
                1.0
            };
            Axis { lo: lo - margin, hi: hi + margin, log }
        };
        (axis.lo.is_finite() && axis.hi.is_finite() && axis.lo < axis.hi).then_some(axis)
    }

    /// Position of `v` along the axis in 0..=1.
    fn normalized(&self, v: f64) -> f64 {
        if self.log {
            (v.ln() - self.lo.ln()) / (self.hi.ln() - self.lo.ln())
        } else {
            (v - self.lo) / (self.hi - self.lo)
        }
    }

    /// The plotters log coordinate with our own ticks: plotters' own log ticks start at a power of
    /// ten and go upwards, so a range within one decade gets at most one tick.
    fn log_spec(&self) -> WithKeyPoints<LogCoord<f64>> {
        let ticks = log_ticks(self.lo, self.hi);
        (self.lo..self.hi).log_scale().with_key_points(ticks.bold).with_light_points(ticks.light)
    }

    /// Tick label text for this axis.
    fn tick_formatter(&self) -> Box<dyn Fn(&f64) -> String> {
        if self.log {
            let decimals = log_ticks(self.lo, self.hi).decimals;
            Box::new(move |v: &f64| match decimals {
                Some(d) if (1e-3..1e5).contains(&v.abs()) => format!("{v:.d$}"),
                _ => log_tick(v),
            })
        } else {
            // plotters' formatting, except that a tick at "zero" from rounding shows as 0, not -0.0.
            let tiny = (self.hi - self.lo) * 1e-9;
            Box::new(move |v: &f64| {
                let v = if v.abs() < tiny { 0.0 } else { *v };
                <RangedCoordf64 as ValueFormatter<f64>>::format(&v)
            })
        }
    }
}

/// What gets drawn: the valid data, axis ranges and where the legend goes.
struct Plan {
    /// Per series (same order as `Chart::series`), its drawable points.
    points: Vec<Vec<(f64, f64)>>,
    /// `None` when there is nothing to plot.
    axes: Option<(Axis, Axis)>,
    /// Markers that fit the x axis.
    markers: Vec<(f64, String)>,
    legend: SeriesLabelPosition,
}

impl Plan {
    fn new(chart: &Chart) -> Plan {
        let points: Vec<Vec<(f64, f64)>> = chart
            .series
            .iter()
            .map(|s| {
                s.points
                    .iter()
                    .copied()
                    .filter(|&(x, y)| Axis::accepts(chart.log_x, x) && Axis::accepts(chart.log_y, y))
                    .collect()
            })
            .collect();
        let markers: Vec<(f64, String)> =
            chart.markers.iter().filter(|(x, _)| Axis::accepts(chart.log_x, *x)).cloned().collect();
        let all = || points.iter().flatten();
        let axes = if all().next().is_none() {
            None
        } else {
            let xs = all().map(|p| p.0).chain(markers.iter().map(|m| m.0));
            Axis::from_values(chart.log_x, xs).zip(Axis::from_values(chart.log_y, all().map(|p| p.1)))
        };
        let legend = match axes {
            Some((x, y)) => legend_corner(&points, &markers, x, y),
            None => SeriesLabelPosition::UpperRight,
        };
        Plan { points, axes, markers, legend }
    }
}

/// The plot corner least covered by data (lines sampled between points); the upper corners also
/// count marker labels.
fn legend_corner(points: &[Vec<(f64, f64)>], markers: &[(f64, String)], x: Axis, y: Axis) -> SeriesLabelPosition {
    use SeriesLabelPosition::*;
    // (position, x in left part?, y in upper part?)
    let corners =
        [(UpperRight, false, true), (UpperLeft, true, true), (LowerRight, false, false), (LowerLeft, true, false)];
    let mut counts = [0usize; 4];
    let mut count = |u: f64, v: f64, upper_weight: usize| {
        for (i, &(_, left, upper)) in corners.iter().enumerate() {
            let in_x = if left { u <= 0.4 } else { u >= 0.6 };
            let in_y = if upper { v >= 0.6 } else { v <= 0.4 };
            if in_x && in_y {
                counts[i] += if upper { upper_weight } else { 1 };
            }
        }
    };
    for series in points {
        let normalized: Vec<(f64, f64)> = series.iter().map(|&(px, py)| (x.normalized(px), y.normalized(py))).collect();
        for (i, &(u, v)) in normalized.iter().enumerate() {
            count(u, v, 1);
            if let Some(&(nu, nv)) = normalized.get(i + 1) {
                for k in 1..8 {
                    let t = f64::from(k) / 8.0;
                    count(u + t * (nu - u), v + t * (nv - v), 1);
                }
            }
        }
    }
    for (mx, _) in markers {
        count(x.normalized(*mx), 1.0, 8);
    }
    let best = (0..corners.len()).min_by_key(|&i| counts[i]).unwrap_or(0);
    match corners[best].0 {
        UpperRight => UpperRight,
        UpperLeft => UpperLeft,
        LowerRight => LowerRight,
        _ => LowerLeft,
    }
}

fn font(size: f64) -> TextStyle<'static> {
    (FONT, size).into_font().color(&BLACK)
}

/// Draws the whole picture on `root`.
fn render<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, chart: &Chart, plan: &Plan) -> Result<(), String> {
    let result = (|| {
        root.fill(&WHITE)?;
        let Some((x, y)) = plan.axes else {
            return draw_empty(root, chart);
        };
        let (x_fmt, y_fmt) = (x.tick_formatter(), y.tick_formatter());
        let (x_fmt, y_fmt) = (x_fmt.as_ref(), y_fmt.as_ref());
        match (x.log, y.log) {
            (false, false) => draw_plot(root, chart, plan, x.lo..x.hi, y.lo..y.hi, x_fmt, y_fmt),
            (true, false) => draw_plot(root, chart, plan, x.log_spec(), y.lo..y.hi, x_fmt, y_fmt),
            (false, true) => draw_plot(root, chart, plan, x.lo..x.hi, y.log_spec(), x_fmt, y_fmt),
            (true, true) => draw_plot(root, chart, plan, x.log_spec(), y.log_spec(), x_fmt, y_fmt),
        }
    })();
    result.map_err(|e| e.to_string())
}

/// A chart without any drawable point: title plus a note.
fn draw_empty<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    chart: &Chart,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let (w, h) = root.dim_in_pixel();
    let centered = |size| font(size).pos(Pos::new(HPos::Center, VPos::Center));
    root.draw(&Text::new(chart.title.clone(), (w as i32 / 2, 30), centered(26.0)))?;
    let note = if chart.series.iter().all(|s| s.points.is_empty()) {
        "no data to plot".to_string()
    } else {
        let why =
            if chart.log_x || chart.log_y { " (non-finite, or not positive on a log axis)" } else { " (non-finite)" };
        format!("no plottable points{why}")
    };
    root.draw(&Text::new(note, (w as i32 / 2, h as i32 / 2), centered(20.0)))?;
    Ok(())
}

/// Tick positions for a log axis.
struct Ticks {
    bold: Vec<f64>,
    light: Vec<f64>,
    /// Decimals for the labels when the ticks are evenly spaced (a range within about one decade).
    decimals: Option<usize>,
}

/// Ticks for a log axis over `lo..hi` (0 < lo < hi): powers of ten (plus 2 and 5 times those
/// when there are few decades) with the other multiples as light lines; within about a decade,
/// evenly spaced 1-2-5 steps.
fn log_ticks(lo: f64, hi: f64) -> Ticks {
    let inside = |v: f64| v >= lo * (1.0 - 1e-9) && v <= hi * (1.0 + 1e-9);
    let first = (lo.log10() - 1e-9).ceil() as i32;
    let last = (hi.log10() + 1e-9).floor() as i32;
    let (mut bold, mut light) = (Vec::new(), Vec::new());
    if last > first {
        let decades = last - first;
        let stride = (decades + 9) / 10;
        for k in first - 1..=last {
            let p = 10f64.powi(k);
            if k >= first && (k - first) % stride == 0 {
                bold.push(p);
            } else if inside(p) {
                light.push(p);
            }
            if stride == 1 {
                for m in 2..=9 {
                    let v = f64::from(m) * p;
                    if inside(v) {
                        if decades <= 2 && (m == 2 || m == 5) {
                            bold.push(v)
                        } else {
                            light.push(v)
                        }
                    }
                }
            }
        }
        return Ticks { bold, light, decimals: None };
    }
    let step = nice_step((hi - lo) / 6.0);
    let multiples = |step: f64| {
        let start = (lo / step).ceil();
        (0..200).map(move |i| (start + f64::from(i)) * step).take_while(|&v| v <= hi * (1.0 + 1e-12))
    };
    bold.extend(multiples(step));
    light.extend(multiples(step / 5.0));
    Ticks { bold, light, decimals: Some((-step.log10().floor()).max(0.0) as usize) }
}

/// The 1, 2 or 5 times a power of ten nearest above `raw` (> 0).
fn nice_step(raw: f64) -> f64 {
    let p = 10f64.powf(raw.log10().floor());
    let m = raw / p;
    let n = if m <= 1.0 {
        1.0
    } else if m <= 2.0 {
        2.0
    } else if m <= 5.0 {
        5.0
    } else {
        10.0
    };
    n * p
}

/// Tick labels for log axes (plotters' default there is `{:?}`, e.g. `1000000.0`).
fn log_tick(v: &f64) -> String {
    let a = v.abs();
    if a == 0.0 || !a.is_finite() {
        return format!("{v}");
    }
    if !(1e-3..1e5).contains(&a) {
        let s = format!("{v:.2e}");
        return match s.split_once('e') {
            Some((mantissa, exp)) => {
                let mantissa = mantissa.trim_end_matches('0').trim_end_matches('.');
                format!("{mantissa}e{exp}")
            }
            None => s,
        };
    }
    let decimals = (3 - a.log10().floor() as i32).clamp(0, 6) as usize;
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

fn draw_plot<DB, X, Y>(
    root: &DrawingArea<DB, Shift>,
    chart: &Chart,
    plan: &Plan,
    x_spec: X,
    y_spec: Y,
    x_fmt: &dyn Fn(&f64) -> String,
    y_fmt: &dyn Fn(&f64) -> String,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>>
where
    DB: DrawingBackend,
    X: AsRangedCoord<Value = f64>,
    Y: AsRangedCoord<Value = f64>,
    X::CoordDescType: ValueFormatter<f64>,
    Y::CoordDescType: ValueFormatter<f64>,
{
    let Some((_, y_axis)) = plan.axes else {
        return Ok(());
    };
    let mut ctx = ChartBuilder::on(root)
        .caption(&chart.title, font(26.0))
        .margin(16)
        .x_label_area_size(56)
        .y_label_area_size(84)
        .build_cartesian_2d(x_spec, y_spec)?;

    {
        let mut mesh = ctx.configure_mesh();
        mesh.x_desc(chart.x_label.as_str())
            .y_desc(chart.y_label.as_str())
            .label_style(font(15.0))
            .axis_desc_style(font(18.0))
            .bold_line_style(BLACK.mix(0.15))
            .light_line_style(BLACK.mix(0.05));
        mesh.x_label_formatter(x_fmt).y_label_formatter(y_fmt).max_light_lines(4);
        mesh.draw()?;
    }

    // Markers first, so data is drawn over them.
    let top_px = 6;
    for (i, (mx, label)) in plan.markers.iter().enumerate() {
        let style = ShapeStyle { color: MARKER_COLOR.to_rgba(), filled: false, stroke_width: 1 };
        ctx.draw_series(std::iter::once(PathElement::new(vec![(*mx, y_axis.lo), (*mx, y_axis.hi)], style)))?;
        if !label.is_empty() {
            let row = (i % 3) as i32;
            let text = Text::new(label.clone(), (5, top_px + 18 * row), font(14.0).color(&MARKER_COLOR));
            ctx.draw_series(std::iter::once(EmptyElement::at((*mx, y_axis.hi)) + text))?;
        }
    }

    let mut any_label = false;
    for (i, (series, points)) in chart.series.iter().zip(&plan.points).enumerate() {
        if points.is_empty() {
            continue;
        }
        let color = PALETTE[i % PALETTE.len()];
        let line = ShapeStyle { color: color.to_rgba(), filled: false, stroke_width: 2 };
        let anno = if series.dashed {
            ctx.draw_series(DashedLineSeries::new(points.iter().copied(), 8, 5, line))?
        } else {
            ctx.draw_series(LineSeries::new(points.iter().copied(), line))?
        };
        if !series.label.is_empty() {
            any_label = true;
            anno.label(series.label.as_str());
            if series.dashed {
                anno.legend(move |(x, y)| {
                    EmptyElement::at((x, y))
                        + DashedPathElement::new(vec![(0, 0), (22, 0)], 6, 4, line)
                        + Circle::new((11, 0), 3, color.filled())
                });
            } else {
                anno.legend(move |(x, y)| {
                    EmptyElement::at((x, y))
                        + PathElement::new(vec![(0, 0), (22, 0)], line)
                        + Circle::new((11, 0), 3, color.filled())
                });
            }
        }
        ctx.draw_series(points.iter().map(|&p| Circle::new(p, 3, color.filled())))?;
    }

    if any_label {
        ctx.configure_series_labels()
            .position(plan.legend.clone())
            .background_style(WHITE.filled())
            .border_style(BLACK.mix(0.6))
            .label_font(font(15.0))
            .legend_area_size(30)
            .draw()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_svg_and_png_with_log_axes_dashed_series_and_marker() {
        let dir = std::env::temp_dir().join(format!("relight-charts-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let base = dir.join("cost");
        let measured: Vec<(f64, f64)> = (0..8)
            .map(|i| 4f64.powi(i))
            .map(|n| (n, 0.5 * n.powf(0.9) + 3.0))
            .chain([(0.0, 1.0), (f64::NAN, 2.0)])
            .collect();
        let theory: Vec<(f64, f64)> = (0..8).map(|i| 4f64.powi(i)).map(|n| (n, 0.5 * n)).collect();
        let chart = Chart {
            title: "Cost per sample & reuse".into(),
            x_label: "samples".into(),
            y_label: "seconds".into(),
            log_x: true,
            log_y: true,
            series: vec![
                Series { label: "measured".into(), points: measured, dashed: false },
                Series { label: "linear (theory)".into(), points: theory, dashed: true },
            ],
            markers: vec![(256.0, "reuse stops paying".into())],
        };
        write_chart(&chart, &base).unwrap();

        let svg = std::fs::read_to_string(base.with_extension("svg")).unwrap();
        assert!(svg.contains("Cost per sample &amp; reuse"), "title missing from SVG");
        let png = std::fs::read(base.with_extension("png")).unwrap();
        assert!(png.starts_with(b"\x89PNG\r\n\x1a\n"), "not a PNG");
        std::fs::remove_dir_all(&dir).ok();
    }
}
