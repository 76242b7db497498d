//! Shared plotting helpers (plotters, PNG): the bundled font and a mean-with-band line chart.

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
}
