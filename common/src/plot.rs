//! Shared plotting helpers (plotters, PNG): the bundled font, a mean-with-band line chart, the
//! domain drawn as every map's background, and `render_rgb` (a Gymnasium environment's picture).

use crate::domain::{Domain, Kind, Point, Pothole};
use anyhow::{anyhow, Result};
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

/// One line of a band chart: per-x mean and a band `[lo, hi]` around it.
pub struct BandSeries {
    pub label: String,
    pub colour: RGBColor,
    pub mean: Vec<f64>,
    pub lo: Vec<f64>,
    pub hi: Vec<f64>,
}

/// Lines over x = 1..=len with shaded bands, a legend, and axis labels.
pub fn band_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[BandSeries],
) -> Result<()> {
    register_font();
    png_target(path)?;
    let len = series
        .iter()
        .map(|s| s.mean.len())
        .max()
        .unwrap_or(0)
        .max(1);
    let finite = |v: &f64| v.is_finite();
    let ys: Vec<f64> = series
        .iter()
        .flat_map(|s| s.lo.iter().chain(&s.hi).chain(&s.mean).copied())
        .filter(finite)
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
    let root = BitMapBackend::new(path, (960, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(80)
        .build_cartesian_2d(1f64..len as f64, (y0 - pad)..(y1 + pad))
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(draw_err)?;
    for s in series {
        let band: Vec<(f64, f64)> = (0..s.lo.len())
            .map(|i| ((i + 1) as f64, s.hi[i]))
            .chain((0..s.lo.len()).rev().map(|i| ((i + 1) as f64, s.lo[i])))
            .filter(|p| p.1.is_finite())
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(
                band,
                s.colour.mix(0.18).filled(),
            )))
            .map_err(draw_err)?;
        let colour = s.colour;
        chart
            .draw_series(LineSeries::new(
                s.mean
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| v.is_finite())
                    .map(|(i, &v)| ((i + 1) as f64, v)),
                colour.stroke_width(2),
            ))
            .map_err(draw_err)?
            .label(s.label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(3))
            });
    }
    draw_legend(&mut chart, SeriesLabelPosition::MiddleRight, 16)?;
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
}
