//! `prior plot`: the method's figures as PNG.
//!
//! - expert data as arrows coloured by heading (Figures 6.2 / 6.3),
//! - actions sampled from the prior on a grid of states (6.4 / 6.6),
//! - the prior's density over the action square at chosen states (6.5 / 6.7),
//! - the safety map: the one-step unsafe probability of the prior and of uniform actions over
//!   the free region (`common::safety`).
//!
//! Every map draws the domain as background: the cross's corridors (free region light, walls
//! dark), the pothole box with its potholes.

use anyhow::{Context, Result};
use common::domain::{Domain, Point};
use common::plot::{
    canvas, draw_domain, draw_err as err, draw_rim, fill_box, tick_text, Chart, WALL,
};
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

type Area<'b> = DrawingArea<BitMapBackend<'b>, Shift>;

/// Heading colour: hue = angle of the action (east red, north green-yellow, ...).
pub fn heading_colour(a: [f64; 2]) -> HSLColor {
    let angle = a[1].atan2(a[0]);
    let hue = (angle / std::f64::consts::TAU).rem_euclid(1.0);
    HSLColor(hue, 0.85, 0.42)
}

/// Axes over the domain's box on `area`, without a mesh, with a caption of the given size if
/// one is given (the density and safety maps).
fn domain_axes<'a, 'b>(
    area: &'a Area<'b>,
    domain: &Domain,
    caption: Option<(&str, u32)>,
    margin: u32,
) -> Result<Chart<'a, 'b>> {
    let mut builder = ChartBuilder::on(area);
    if let Some((text, size)) = caption {
        builder.caption(text, ("sans-serif", size));
    }
    let mut chart = builder
        .margin(margin)
        .x_label_area_size(30)
        .y_label_area_size(36)
        .build_cartesian_2d(domain.lo..domain.hi, domain.lo..domain.hi)
        .map_err(err)?;
    plain_axes(&mut chart, None, 12)?;
    Ok(chart)
}

/// Tick labels on `chart` without a mesh, of font `size`, the axes named `names` (x, y) if
/// given.
fn plain_axes(chart: &mut Chart, names: Option<(&str, &str)>, size: u32) -> Result<()> {
    let ticks = |v: &f64| tick_text(*v);
    let mut mesh = chart.configure_mesh();
    mesh.disable_mesh()
        .label_style(("sans-serif", size))
        .x_label_formatter(&ticks)
        .y_label_formatter(&ticks);
    if let Some((x, y)) = names {
        mesh.x_desc(x).y_desc(y);
    }
    mesh.draw().map_err(err)
}

/// Writes the figure drawn on `root` to `out`.
fn save(root: &Area, out: &Path) -> Result<()> {
    root.present()
        .map_err(err)
        .with_context(|| format!("writing {}", out.display()))
}

/// An arrow from `s` along `a` scaled by `len`, with a small head.
fn arrow(s: Point, a: [f64; 2], len: f64, colour: &HSLColor) -> Vec<PathElement<(f64, f64)>> {
    let tip = (s[0] + a[0] * len, s[1] + a[1] * len);
    let norm = a[0].hypot(a[1]);
    let mut out = vec![PathElement::new(
        vec![(s[0], s[1]), tip],
        colour.stroke_width(1),
    )];
    if norm > 1e-9 {
        let head = 0.35 * len * norm.min(1.0);
        let back = a[1].atan2(a[0]) + std::f64::consts::PI;
        for side in [-0.45, 0.45] {
            let t = back + side;
            out.push(PathElement::new(
                vec![tip, (tip.0 + head * t.cos(), tip.1 + head * t.sin())],
                colour.stroke_width(1),
            ));
        }
    }
    out
}

/// A map of the domain with arrows (state, action): the data and the prior's samples.
fn arrow_map(
    domain: &Domain,
    pairs: &[(Point, [f64; 2])],
    title: &str,
    out: &Path,
    len: f64,
) -> Result<()> {
    let root = canvas(out, (980, 860))?;
    let (left, right) = root.split_horizontally(860);
    {
        let mut chart = ChartBuilder::on(&left)
            .caption(title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(44)
            .y_label_area_size(64)
            .build_cartesian_2d(domain.lo..domain.hi, domain.lo..domain.hi)
            .map_err(err)?;
        plain_axes(&mut chart, Some(("x", "y")), 14)?;
        draw_domain(&mut chart, domain)?;
        for (s, a) in pairs {
            chart
                .draw_series(arrow(*s, *a, len, &heading_colour(*a)))
                .map_err(err)?;
        }
    }
    heading_legend(&right)?;
    save(&root, out)
}

/// Eight arrows showing the colour of each heading.
fn heading_legend(area: &DrawingArea<BitMapBackend, plotters::coord::Shift>) -> Result<()> {
    let (top, _) = area.split_vertically(150);
    let mut chart = ChartBuilder::on(&top)
        .margin(8)
        .caption("heading", ("sans-serif", 16))
        .build_cartesian_2d(-1.6..1.6, -1.6..1.6)
        .map_err(err)?;
    for k in 0..16 {
        let t = k as f64 / 16.0 * std::f64::consts::TAU;
        let a = [t.cos(), t.sin()];
        chart
            .draw_series(arrow([0.0, 0.0], a, 1.3, &heading_colour(a)))
            .map_err(err)?;
    }
    Ok(())
}

/// Figures 6.2 / 6.3: the expert data as arrows coloured by heading; at most `max_arrows`
/// pairs, a seeded uniform subsample when there are more.
pub fn plot_data(
    domain: &Domain,
    states: &[Point],
    actions: &[[f64; 2]],
    max_arrows: usize,
    seed: u64,
    out: &Path,
) -> Result<()> {
    let mut idx: Vec<usize> = (0..states.len()).collect();
    if idx.len() > max_arrows {
        use rand::seq::SliceRandom;
        let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(seed);
        idx.shuffle(&mut rng);
        idx.truncate(max_arrows);
        idx.sort_unstable();
    }
    let pairs: Vec<(Point, [f64; 2])> = idx.iter().map(|&i| (states[i], actions[i])).collect();
    let title = format!(
        "expert data, {} domain: {} of {} pairs",
        domain.name(),
        pairs.len(),
        states.len()
    );
    arrow_map(domain, &pairs, &title, out, (domain.hi - domain.lo) / 45.0)
}

/// Figures 6.4 / 6.6: actions sampled from the prior at states on a grid over the free region.
pub fn plot_samples(
    domain: &Domain,
    pairs: &[(Point, [f64; 2])],
    title: &str,
    out: &Path,
) -> Result<()> {
    arrow_map(domain, pairs, title, out, (domain.hi - domain.lo) / 45.0)
}

/// The centres of a `per_axis × per_axis` grid of cells over the domain's box, row by row
/// (index `j * per_axis + i` for column `i`, row `j`).
pub fn grid_cells(domain: &Domain, per_axis: usize) -> impl Iterator<Item = Point> + '_ {
    let step = (domain.hi - domain.lo) / per_axis as f64;
    let centre = move |k: usize| domain.lo + (k as f64 + 0.5) * step;
    (0..per_axis * per_axis).map(move |k| [centre(k % per_axis), centre(k / per_axis)])
}

/// Grid states over the free region (cell centres, `per_axis` per axis), obstacles excluded.
pub fn grid_states(domain: &Domain, per_axis: usize) -> Vec<Point> {
    grid_cells(domain, per_axis)
        .filter(|&p| domain.is_free(p) && !domain.in_pothole(p))
        .collect()
}

/// What a density panel shows at one state.
pub struct DensityPanel {
    pub state: Point,
    /// Samples of the prior at the state (already clipped to the action box).
    pub samples: Vec<[f64; 2]>,
    /// The mixture's components: (weight, mean).
    pub components: Vec<(f64, [f64; 2])>,
}

/// Figures 6.5 / 6.7: one panel per state showing the prior's probability over the action
/// square `[-1, 1]^2` as a 50 x 50 histogram of many samples (the mass per cell, square-root
/// scaled to the panel's maximum: the modes of the experts' data are far narrower than a
/// grid cell, so evaluating the density at cell centres would miss them), with each
/// component's mean marked (circle area ~ weight). A map of the states is drawn beside them.
pub fn plot_density(
    domain: &Domain,
    panels: &[DensityPanel],
    title: &str,
    out: &Path,
) -> Result<()> {
    let cols = panels.len().clamp(1, 3);
    let rows = panels.len().div_ceil(cols).max(1);
    let panel = 340u32;
    let map_w = 420u32;
    let (w, h) = (map_w + panel * cols as u32, 50 + panel * rows as u32);
    let root = canvas(out, (w, h.max(470)))?;
    let root = root.titled(title, ("sans-serif", 20)).map_err(err)?;
    let (map, right) = root.split_horizontally(map_w);
    let (map, _) = map.split_vertically(map_w);
    {
        let mut chart = domain_axes(&map, domain, None, 12)?;
        draw_domain(&mut chart, domain)?;
        for (k, p) in panels.iter().enumerate() {
            let s = p.state;
            chart
                .draw_series(std::iter::once(Circle::new((s[0], s[1]), 5, BLUE.filled())))
                .map_err(err)?;
            let off = (domain.hi - domain.lo) / 70.0;
            chart
                .draw_series(std::iter::once(Text::new(
                    format!("{}", k + 1),
                    (s[0] + off, s[1] + off),
                    ("sans-serif", 15),
                )))
                .map_err(err)?;
        }
    }
    let cells = right.split_evenly((rows, cols));
    let n = 50usize;
    let cell = 2.0 / n as f64;
    for (k, (p, area)) in panels.iter().zip(cells.iter()).enumerate() {
        let mut counts = vec![0u32; n * n];
        for a in &p.samples {
            let i = (((a[0] + 1.0) / cell) as usize).min(n - 1);
            let j = (((a[1] + 1.0) / cell) as usize).min(n - 1);
            counts[j * n + i] += 1;
        }
        let max = counts.iter().copied().max().unwrap_or(0).max(1) as f64;
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!("{}: s = ({:.1}, {:.1})", k + 1, p.state[0], p.state[1]),
                ("sans-serif", 15),
            )
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(48)
            .build_cartesian_2d(-1.0..1.0, -1.0..1.0)
            .map_err(err)?;
        plain_axes(&mut chart, Some(("ax", "ay")), 11)?;
        let rects = (0..n * n).filter(|&idx| counts[idx] > 0).map(|idx| {
            let (i, j) = (idx % n, idx / n);
            let v = (counts[idx] as f64 / max).sqrt();
            let (x0, y0) = (-1.0 + i as f64 * cell, -1.0 + j as f64 * cell);
            Rectangle::new([(x0, y0), (x0 + cell, y0 + cell)], heat(v).filled())
        });
        chart.draw_series(rects).map_err(err)?;
        for (wgt, mu) in &p.components {
            let r = (3.0 + 14.0 * wgt.sqrt()).round() as i32;
            let c = (mu[0].clamp(-1.0, 1.0), mu[1].clamp(-1.0, 1.0));
            chart
                .draw_series(std::iter::once(Circle::new(c, r, BLUE.stroke_width(2))))
                .map_err(err)?;
        }
    }
    save(&root, out)
}

/// The safety map: two heatmaps side by side, the prior's and uniform actions' one-step unsafe
/// probability per grid cell (`cells[i] = (centre, prior, uniform)`, cell side `cell`), white
/// (0) to dark red (1); outside the free region grey, pothole rims outlined.
pub fn plot_safety_map(
    domain: &Domain,
    cells: &[(Point, f64, f64)],
    cell: f64,
    title: &str,
    out: &Path,
) -> Result<()> {
    let (pw, ph) = (640u32, 640u32);
    let root = canvas(out, (2 * pw + 120, ph + 50))?;
    let root = root.titled(title, ("sans-serif", 20)).map_err(err)?;
    let (maps, legend) = root.split_horizontally(2 * pw);
    let (left, right) = maps.split_horizontally(pw);
    for (which, area) in [(0usize, &left), (1, &right)] {
        let name = if which == 0 {
            "prior"
        } else {
            "uniform actions (exact)"
        };
        let mut chart = domain_axes(area, domain, Some((name, 18)), 10)?;
        fill_box(&mut chart, domain, WALL)?;
        let h = cell / 2.0;
        chart
            .draw_series(cells.iter().map(|(p, pr, un)| {
                let v = if which == 0 { *pr } else { *un };
                Rectangle::new(
                    [(p[0] - h, p[1] - h), (p[0] + h, p[1] + h)],
                    heat(v).filled(),
                )
            }))
            .map_err(err)?;
        for hole in &domain.potholes {
            draw_rim(&mut chart, hole, BLUE.stroke_width(1))?;
        }
    }
    // Colour bar.
    let mut bar = ChartBuilder::on(&legend)
        .margin_top(60)
        .margin_bottom(60)
        .margin_left(6)
        .margin_right(30)
        .caption("P(unsafe)", ("sans-serif", 14))
        .y_label_area_size(36)
        .build_cartesian_2d(0.0..1.0, 0.0..1.0)
        .map_err(err)?;
    bar.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(err)?;
    bar.draw_series((0..100).map(|k| {
        let v = k as f64 / 100.0;
        Rectangle::new([(0.0, v), (1.0, v + 0.01)], heat(v).filled())
    }))
    .map_err(err)?;
    save(&root, out)
}

/// White (0) through orange to dark red (1).
fn heat(v: f64) -> RGBColor {
    let v = v.clamp(0.0, 1.0);
    let lerp = |a: f64, b: f64, t: f64| (a + (b - a) * t).round() as u8;
    if v < 0.5 {
        let t = v / 0.5;
        RGBColor(255, lerp(255.0, 170.0, t), lerp(255.0, 60.0, t))
    } else {
        let t = (v - 0.5) / 0.5;
        RGBColor(
            lerp(255.0, 140.0, t),
            lerp(170.0, 0.0, t),
            lerp(60.0, 0.0, t),
        )
    }
}
