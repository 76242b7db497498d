//! Shared plotting helpers (plotters, PNG): the bundled font, a mean-with-band line chart, the
//! domain drawn as every map's background, and `render_rgb` (a Gymnasium environment's picture).

use crate::domain::{Domain, Kind, Point, Pothole};
use anyhow::{anyhow, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use std::path::Path;

/// Register the bundled font once (plotters' ab_glyph backend has no system fonts).
pub fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let bytes: &'static [u8] = include_bytes!("../assets/DejaVuSans.ttf");
        if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_err() {
            tracing::warn!("the bundled font did not load: figures will have no text");
        }
    });
}

/// Refuses a figure path plotters could not write as a PNG (a folder, another extension) with
/// one line saying what to give, and creates its missing parent folders.
pub fn png_target(path: &Path) -> Result<()> {
    if path.is_dir() {
        anyhow::bail!(
            "{} is a folder: give a file name ending in .png",
            path.display()
        );
    }
    let png = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if !png {
        anyhow::bail!(
            "{}: figures are written as PNG; give a file name ending in .png",
            path.display()
        );
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow!("creating folder {} for the figure: {e}", dir.display()))?;
    }
    Ok(())
}

pub fn draw_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow!("drawing failed: {e:?}")
}

/// A white canvas of `size` pixels drawn into the PNG `path`, the bundled font registered.
pub fn canvas(
    path: &Path,
    size: (u32, u32),
) -> Result<DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>> {
    register_font();
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    Ok(root)
}

/// The series' legend at `position`, labels of `font_size`, on a translucent white box.
pub fn draw_legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
    font_size: u32,
) -> Result<()> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", font_size))
        .draw()
        .map_err(draw_err)?;
    Ok(())
}

/// The Okabe-Ito colour-blind-safe palette (without its yellow, too light on white): blue,
/// vermillion, bluish green, orange, reddish purple, sky blue, black.
pub const OKABE_ITO: [RGBColor; 7] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(230, 159, 0),
    RGBColor(204, 121, 167),
    RGBColor(86, 180, 233),
    RGBColor(0, 0, 0),
];

/// How the i-th line of a chart is drawn besides its colour, so that lines stay apart in
/// grey print and for readers who cannot tell the colours apart.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LineStyle {
    Solid,
    /// Dash and gap lengths in pixels.
    Dashed(u32, u32),
    /// A solid line with a marker every `spacing` pixels.
    Marked(Marker),
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Marker {
    Circle,
    Triangle,
    Cross,
}

/// The line styles in the order lines get them.
pub const LINE_STYLES: [LineStyle; 7] = [
    LineStyle::Solid,
    LineStyle::Dashed(12, 6),
    LineStyle::Dashed(3, 5),
    LineStyle::Dashed(22, 6),
    LineStyle::Marked(Marker::Circle),
    LineStyle::Marked(Marker::Triangle),
    LineStyle::Marked(Marker::Cross),
];

/// One line of a band chart: per-x mean and a band `[lo, hi]` around it.
pub struct BandSeries {
    pub label: String,
    pub colour: RGBColor,
    pub mean: Vec<f64>,
    pub lo: Vec<f64>,
    pub hi: Vec<f64>,
}

/// What a band chart does to its series before drawing them.
#[derive(Clone, Debug, Default)]
pub struct BandOptions {
    /// Clip the bands (and the y axis) at this value from below, e.g. 0 for counts.
    pub floor: Option<f64>,
    /// The trailing moving-average window in points (0 or 1: none); stated in the title.
    pub smooth: usize,
}

/// The trailing moving average of `v` over `w` points (the first points over what there is).
pub fn moving_average(v: &[f64], w: usize) -> Vec<f64> {
    if w <= 1 {
        return v.to_vec();
    }
    (0..v.len())
        .map(|i| {
            let from = (i + 1).saturating_sub(w);
            v[from..=i].iter().sum::<f64>() / (i + 1 - from) as f64
        })
        .collect()
}

/// Draws `points` of `colour` in the i-th [`LINE_STYLES`].
fn draw_styled<DB: DrawingBackend>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
    points: Vec<(f64, f64)>,
    colour: RGBColor,
    style: LineStyle,
) -> Result<()> {
    let stroke = colour.stroke_width(2);
    match style {
        LineStyle::Solid => {
            chart
                .draw_series(LineSeries::new(points, stroke))
                .map_err(draw_err)?;
        }
        LineStyle::Dashed(dash, gap) => {
            chart
                .draw_series(DashedLineSeries::new(points, dash, gap, stroke))
                .map_err(draw_err)?;
        }
        LineStyle::Marked(m) => {
            chart
                .draw_series(LineSeries::new(points.clone(), stroke))
                .map_err(draw_err)?;
            let every = (points.len() / 12).max(1);
            let marks = points.into_iter().step_by(every);
            match m {
                Marker::Circle => chart
                    .draw_series(marks.map(|p| Circle::new(p, 5, colour.filled())))
                    .map(|_| ()),
                Marker::Triangle => chart
                    .draw_series(marks.map(|p| TriangleMarker::new(p, 6, colour.filled())))
                    .map(|_| ()),
                Marker::Cross => chart
                    .draw_series(marks.map(|p| Cross::new(p, 5, colour.stroke_width(2))))
                    .map(|_| ()),
            }
            .map_err(draw_err)?;
        }
    }
    Ok(())
}

/// A legend of `(label, colour, style)` entries drawn into its own `area`, beside the data.
fn side_legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    entries: &[(String, RGBColor, LineStyle)],
    top: i32,
) -> Result<()> {
    let font = ("sans-serif", 16).into_font();
    for (i, (label, colour, style)) in entries.iter().enumerate() {
        let y = top + 28 * i as i32;
        let stroke = colour.stroke_width(3);
        match style {
            LineStyle::Solid | LineStyle::Marked(_) => {
                area.draw(&PathElement::new(vec![(6, y), (46, y)], stroke))
                    .map_err(draw_err)?;
            }
            LineStyle::Dashed(dash, gap) => {
                area.draw(&DashedPathElement::new(
                    vec![(6, y), (46, y)],
                    *dash,
                    *gap,
                    stroke,
                ))
                .map_err(draw_err)?;
            }
        }
        match style {
            LineStyle::Marked(Marker::Circle) => {
                area.draw(&Circle::new((26, y), 5, colour.filled()))
            }
            LineStyle::Marked(Marker::Triangle) => {
                area.draw(&TriangleMarker::new((26, y), 6, colour.filled()))
            }
            LineStyle::Marked(Marker::Cross) => {
                area.draw(&Cross::new((26, y), 5, colour.stroke_width(2)))
            }
            _ => Ok(()),
        }
        .map_err(draw_err)?;
        area.draw(&Text::new(label.clone(), (54, y - 9), font.clone()))
            .map_err(draw_err)?;
    }
    Ok(())
}

/// Lines over x = 1..=len with shaded bands, a legend, and axis labels.
pub fn band_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[BandSeries],
) -> Result<()> {
    band_chart_with(
        path,
        title,
        x_label,
        y_label,
        series,
        &BandOptions::default(),
    )
}

/// [`band_chart`] with [`BandOptions`]: the i-th series in the i-th [`LINE_STYLES`], integer
/// x ticks, the legend right of the data.
pub fn band_chart_with(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[BandSeries],
    opts: &BandOptions,
) -> Result<()> {
    png_target(path)?;
    let floor = |v: Vec<f64>| -> Vec<f64> {
        match opts.floor {
            Some(f) => v.into_iter().map(|x| x.max(f)).collect(),
            None => v,
        }
    };
    let drawn: Vec<(Vec<f64>, Vec<f64>, Vec<f64>)> = series
        .iter()
        .map(|s| {
            (
                moving_average(&s.mean, opts.smooth),
                floor(moving_average(&s.lo, opts.smooth)),
                floor(moving_average(&s.hi, opts.smooth)),
            )
        })
        .collect();
    let len = series.iter().map(|s| s.mean.len()).fold(2, usize::max);
    let (y_lo, y_hi) = y_range(&drawn, opts.floor);
    let title = if opts.smooth > 1 {
        format!("{title}, moving average over {} {x_label}s", opts.smooth)
    } else {
        title.to_string()
    };
    let root = canvas(path, (1180, 600))?;
    let (plot_area, legend_area) = root.split_horizontally(900);
    let mut chart = ChartBuilder::on(&plot_area)
        .caption(&title, ("sans-serif", 20))
        .margin(12)
        .margin_right(36)
        .x_label_area_size(48)
        .y_label_area_size(86)
        .build_cartesian_2d(1f64..len as f64, y_lo..y_hi)
        .map_err(draw_err)?;
    let step = tick_step(len);
    let ticks = (len as f64 / step).floor() as usize + 1;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 16))
        .light_line_style(RGBColor(238, 238, 238))
        .x_labels(ticks)
        .x_label_formatter(&|x| {
            if (x.round() - x).abs() < 1e-6 {
                format!("{}", x.round() as i64)
            } else {
                String::new()
            }
        })
        .y_label_formatter(&|y| tick_text(*y))
        .draw()
        .map_err(draw_err)?;
    let mut legend = Vec::new();
    for (i, (s, (mean, lo, hi))) in series.iter().zip(&drawn).enumerate() {
        let style = LINE_STYLES[i % LINE_STYLES.len()];
        let band: Vec<(f64, f64)> = (0..lo.len())
            .map(|i| ((i + 1) as f64, hi[i]))
            .chain((0..lo.len()).rev().map(|i| ((i + 1) as f64, lo[i])))
            .filter(|p| p.1.is_finite())
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(
                band,
                s.colour.mix(0.15).filled(),
            )))
            .map_err(draw_err)?;
        let points: Vec<(f64, f64)> = mean
            .iter()
            .enumerate()
            .filter(|(_, v)| v.is_finite())
            .map(|(i, &v)| ((i + 1) as f64, v))
            .collect();
        draw_styled(&mut chart, points, s.colour, style)?;
        legend.push((s.label.clone(), s.colour, style));
    }
    side_legend(&legend_area, &legend, 60)?;
    root.present().map_err(draw_err)?;
    Ok(())
}

/// The y axis of a band chart: the finite values of every drawn line and band, 5% padding,
/// not below `floor`.
fn y_range(drawn: &[(Vec<f64>, Vec<f64>, Vec<f64>)], floor: Option<f64>) -> (f64, f64) {
    let ys: Vec<f64> = drawn
        .iter()
        .flat_map(|(m, lo, hi)| lo.iter().chain(hi).chain(m).copied())
        .filter(|v| v.is_finite())
        .collect();
    let (mut y0, mut y1) = ys
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    if !y0.is_finite() {
        (y0, y1) = (0.0, 1.0);
    }
    if y1 - y0 < 1e-9 {
        y1 = y0 + 1.0;
    }
    let pad = 0.05 * (y1 - y0);
    let y_lo = match floor {
        Some(f) => (y0 - pad).max(f),
        None => y0 - pad,
    };
    (y_lo, y1 + pad)
}

/// Whole-number x ticks over 1..=len: at most 10, on a step of 1, 2 or 5 times a power of ten.
fn tick_step(len: usize) -> f64 {
    let raw = (len as f64 / 10.0).max(1.0);
    let p = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * p)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * p)
}

/// One bar of a [`bar_chart`] panel: a mean and its interval.
pub struct Bar {
    pub label: String,
    pub colour: RGBColor,
    pub mean: f64,
    pub lo: f64,
    pub hi: f64,
}

/// One panel of a [`bar_chart`]: a metric's bars.
pub struct BarPanel {
    pub title: String,
    pub y_label: String,
    pub bars: Vec<Bar>,
}

/// A tick's text: whole numbers without decimals, others with what their size needs.
pub fn tick_text(v: f64) -> String {
    if (v.round() - v).abs() < 1e-9 {
        format!("{}", v.round() as i64)
    } else if v.abs() >= 1.0 {
        format!("{v:.1}")
    } else {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').to_string()
    }
}

/// Panels of horizontal bars with interval whiskers, two panels a row, the bars' labels left
/// of each panel (first bar on top).
pub fn bar_chart(path: &Path, title: &str, panels: &[BarPanel]) -> Result<()> {
    png_target(path)?;
    let rows = panels.len().div_ceil(2).max(1);
    let n_max = panels.iter().map(|p| p.bars.len()).fold(1, usize::max);
    let panel_h = 110 + 44 * n_max as u32;
    let root = canvas(path, (1260, 50 + panel_h * rows as u32))?;
    let root = root.titled(title, ("sans-serif", 22)).map_err(draw_err)?;
    let areas = root.split_evenly((rows, 2));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let n = panel.bars.len().max(1) as i32;
        let xs: Vec<f64> = panel
            .bars
            .iter()
            .flat_map(|b| [b.lo, b.hi, b.mean])
            .chain([0.0])
            .filter(|v| v.is_finite())
            .collect();
        let x0 = xs.iter().copied().fold(f64::INFINITY, f64::min);
        let mut x1 = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if x1 - x0 < 1e-12 {
            x1 = x0 + 1.0;
        }
        let pad = 0.06 * (x1 - x0);
        let lo = if x0 < 0.0 { x0 - pad } else { 0.0 };
        let hi = if x1 > 0.0 { x1 + pad } else { 0.0 };
        let labels: Vec<String> = panel.bars.iter().map(|b| b.label.clone()).collect();
        // bar i sits in segment n - 1 - i, so that the first bar is on top
        let seg = |i: usize| n - 1 - i as i32;
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 18))
            .margin(10)
            .margin_right(30)
            .x_label_area_size(56)
            .y_label_area_size(150)
            .build_cartesian_2d(lo..hi, (0..n - 1).into_segmented())
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .disable_y_mesh()
            .light_line_style(WHITE)
            .x_desc(panel.y_label.as_str())
            .label_style(("sans-serif", 15))
            .x_labels(6)
            .x_label_formatter(&|v| tick_text(*v))
            .y_labels(n as usize)
            .y_label_formatter(&|v| match v {
                SegmentValue::CenterOf(k) => labels
                    .get((n - 1 - *k) as usize)
                    .cloned()
                    .unwrap_or_default(),
                _ => String::new(),
            })
            .draw()
            .map_err(draw_err)?;
        for (i, b) in panel.bars.iter().enumerate() {
            let k = seg(i);
            let mut rect = Rectangle::new(
                [
                    (0.0, SegmentValue::Exact(k)),
                    (b.mean, SegmentValue::Exact(k + 1)),
                ],
                b.colour.mix(0.8).filled(),
            );
            rect.set_margin(7, 7, 0, 0);
            chart.draw_series(std::iter::once(rect)).map_err(draw_err)?;
            if b.lo.is_finite() && b.hi.is_finite() {
                let c = SegmentValue::CenterOf(k);
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(b.lo, c.clone()), (b.hi, c)],
                        BLACK.stroke_width(2),
                    )))
                    .map_err(draw_err)?;
            }
        }
    }
    root.present().map_err(draw_err)?;
    Ok(())
}

/// A chart over a domain's box (raw coordinates) on a bitmap.
pub type Chart<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// The free region's, the walls', a pothole's and its rim's colours on every map.
pub const FREE: RGBColor = RGBColor(250, 250, 250);
pub const WALL: RGBColor = RGBColor(150, 150, 150);
pub const HOLE: RGBColor = RGBColor(240, 170, 160);
pub const HOLE_EDGE: RGBColor = RGBColor(180, 60, 50);

pub fn circle(x: f64, y: f64, r: f64) -> Vec<(f64, f64)> {
    (0..=96)
        .map(|k| {
            let t = k as f64 / 96.0 * std::f64::consts::TAU;
            (x + r * t.cos(), y + r * t.sin())
        })
        .collect()
}

/// The whole box of the domain in one colour.
pub fn fill_box(chart: &mut Chart, domain: &Domain, colour: RGBColor) -> Result<()> {
    let (lo, hi) = (domain.lo, domain.hi);
    let rect = Rectangle::new([(lo, lo), (hi, hi)], colour.filled());
    chart.draw_series(std::iter::once(rect)).map_err(draw_err)?;
    Ok(())
}

/// A pothole's rim.
pub fn draw_rim(chart: &mut Chart, hole: &Pothole, style: ShapeStyle) -> Result<()> {
    let rim = PathElement::new(circle(hole.x, hole.y, hole.radius), style);
    chart.draw_series(std::iter::once(rim)).map_err(draw_err)?;
    Ok(())
}

/// The domain's free region and obstacles.
pub fn draw_domain(chart: &mut Chart, domain: &Domain) -> Result<()> {
    let (lo, hi) = (domain.lo, domain.hi);
    match domain.kind {
        Kind::Cross => {
            fill_box(chart, domain, WALL)?;
            let (a, b) = (domain.corridor_lo, domain.corridor_hi);
            chart
                .draw_series([
                    Rectangle::new([(lo, a), (hi, b)], FREE.filled()),
                    Rectangle::new([(a, lo), (b, hi)], FREE.filled()),
                ])
                .map_err(draw_err)?;
        }
        Kind::Pothole => {
            fill_box(chart, domain, FREE)?;
            for h in &domain.potholes {
                chart
                    .draw_series(std::iter::once(Polygon::new(
                        circle(h.x, h.y, h.radius),
                        HOLE.filled(),
                    )))
                    .map_err(draw_err)?;
                draw_rim(chart, h, HOLE_EDGE.stroke_width(2))?;
            }
        }
    }
    Ok(())
}

/// An RGB picture (`height` rows of `width` pixels, 3 bytes each, top row first) of the
/// domain's layout, the goal (its radius, green), the path the agent went (blue) and the agent
/// at the path's last point (red): what a Gymnasium environment's `render()` returns.
pub fn render_rgb(
    domain: &Domain,
    goal: Point,
    path: &[Point],
    width: u32,
    height: u32,
) -> Result<Vec<u8>> {
    anyhow::ensure!(
        (8..=4096).contains(&width) && (8..=4096).contains(&height),
        "a picture of {width} x {height} pixels: give 8 to 4096 pixels along each side"
    );
    let mut buf = vec![0u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WALL).map_err(draw_err)?;
        let mut chart = ChartBuilder::on(&root)
            .build_cartesian_2d(domain.lo..domain.hi, domain.lo..domain.hi)
            .map_err(draw_err)?;
        draw_domain(&mut chart, domain)?;
        let goal_disc = Polygon::new(
            circle(goal[0], goal[1], domain.goal_radius),
            RGBColor(60, 170, 80).filled(),
        );
        chart
            .draw_series(std::iter::once(goal_disc))
            .map_err(draw_err)?;
        let line = PathElement::new(
            path.iter().map(|p| (p[0], p[1])).collect::<Vec<_>>(),
            RGBColor(40, 80, 200).stroke_width(2),
        );
        chart.draw_series(std::iter::once(line)).map_err(draw_err)?;
        if let Some(p) = path.last() {
            let size = (width.min(height) / 60).max(3) as i32;
            let agent = Circle::new((p[0], p[1]), size, RGBColor(220, 40, 40).filled());
            chart
                .draw_series(std::iter::once(agent))
                .map_err(draw_err)?;
        }
        root.present().map_err(draw_err)?;
    }
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_figure_path_must_be_a_png_file_and_its_folders_are_made() {
        let dir = tempfile::tempdir().unwrap();
        let e = png_target(dir.path()).unwrap_err().to_string();
        assert!(e.contains("is a folder") && e.contains(".png"), "{e}");
        let e = png_target(&dir.path().join("p.txt"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("p.txt") && e.contains(".png"), "{e}");
        let nested = dir.path().join("a/b/fig.PNG");
        png_target(&nested).unwrap();
        assert!(dir.path().join("a/b").is_dir());
    }

    #[test]
    fn render_draws_the_layout_the_goal_the_path_and_the_agent() {
        let d = Domain::cross();
        let (w, h) = (112u32, 112u32);
        // The picture's pixel (column, row) at raw point p (row 0 at the top: y = hi).
        let px = |img: &[u8], p: Point| {
            let c = ((p[0] - d.lo) / (d.hi - d.lo) * w as f64) as usize;
            let r = ((d.hi - p[1]) / (d.hi - d.lo) * h as f64) as usize;
            let i = (r.min(h as usize - 1) * w as usize + c.min(w as usize - 1)) * 3;
            [img[i], img[i + 1], img[i + 2]]
        };
        let path = [[2.0, 28.0], [10.0, 28.0], [20.0, 28.0]];
        let img = render_rgb(&d, d.task.goal, &path, w, h).unwrap();
        assert_eq!(img.len(), (w * h * 3) as usize);
        let rgb = |c: RGBColor| [c.0, c.1, c.2];
        assert_eq!(px(&img, [5.0, 5.0]), rgb(WALL));
        assert_eq!(px(&img, [40.0, 28.0]), rgb(FREE));
        assert_eq!(px(&img, d.task.goal), [60, 170, 80]);
        assert_eq!(px(&img, [20.0, 28.0]), [220, 40, 40]);
        assert_eq!(px(&img, [6.0, 28.0]), [40, 80, 200]);
        let p = Domain::pothole();
        let img = render_rgb(&p, p.task.goal, &[], w, h).unwrap();
        assert_eq!(px(&img, [12.0, 12.0]), rgb(HOLE));
        assert_eq!(px(&img, [5.0, 45.0]), rgb(FREE));
        let e = render_rgb(&p, p.task.goal, &[], 0, 10)
            .unwrap_err()
            .to_string();
        assert!(e.contains("0 x 10"), "{e}");
    }

    #[test]
    fn ticks_are_whole_numbers_where_they_can_be() {
        assert_eq!(tick_text(20.0), "20");
        assert_eq!(tick_text(-7000.0), "-7000");
        assert_eq!(tick_text(0.25), "0.25");
        assert_eq!(tick_text(2.5), "2.5");
    }

    #[test]
    fn the_moving_average_is_trailing_and_starts_over_what_there_is() {
        assert_eq!(
            moving_average(&[1.0, 3.0, 5.0, 7.0], 2),
            vec![1.0, 2.0, 4.0, 6.0]
        );
        assert_eq!(moving_average(&[1.0, 3.0], 1), vec![1.0, 3.0]);
        assert_eq!(moving_average(&[2.0, 4.0, 9.0], 5), vec![2.0, 3.0, 5.0]);
    }
}
