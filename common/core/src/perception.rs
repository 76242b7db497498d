//! Perception features: what an agent at a state would sense of any layout, independent of
//! where the layout is (docs/environments.md, "Perception features"; the portable priors of
//! docs/portable.md take them as their network input). 16 ranges along fixed directions to
//! the nearest wall or pothole rim, capped at [`RANGE`] and divided by it, then whether the
//! state is inside a pothole and how deep. Computed exactly (slabs for the free region's
//! rectangles, a quadratic for each rim), so a mirrored layout gives mirrored features.

use crate::domain::{Domain, Kind, Point};
use serde::{Deserialize, Serialize};

/// Rays, evenly spaced from `+x` counter-clockwise.
pub const RAYS: usize = 16;
/// The range at which a ray stops looking (raw units).
pub const RANGE: f64 = 8.0;
/// Features per state: the ranges, `inside`, `depth`.
pub const DIM: usize = RAYS + 2;

/// Which perception features a model takes (recorded in its file; a model of other
/// features than this build computes is refused).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Spec {
    pub rays: u32,
    pub range: f64,
}

impl Spec {
    /// What [`features`] computes.
    pub const BUILD: Spec = Spec {
        rays: RAYS as u32,
        range: RANGE,
    };

    pub fn dim(&self) -> usize {
        self.rays as usize + 2
    }
}

/// The unit direction of ray `k`; components below 1e-12 are exactly 0, so a ray along a wall
/// stays on it (the free region is closed) instead of leaving it by rounding.
pub fn direction(k: usize) -> Point {
    let a = 2.0 * std::f64::consts::PI * k as f64 / RAYS as f64;
    let snap = |v: f64| if v.abs() < 1e-12 { 0.0 } else { v };
    [snap(a.cos()), snap(a.sin())]
}

/// The rectangles whose union is the free region, as `[x0, x1, y0, y1]`.
fn free_rects(d: &Domain) -> Vec<[f64; 4]> {
    match d.kind {
        Kind::Pothole => vec![[d.lo, d.hi, d.lo, d.hi]],
        Kind::Cross => vec![
            [d.lo, d.hi, d.corridor_lo, d.corridor_hi],
            [d.corridor_lo, d.corridor_hi, d.lo, d.hi],
        ],
    }
}

/// The parameter interval `[t0, t1]` in which `s + t u` lies in the rectangle (None: never).
fn slab(r: &[f64; 4], s: Point, u: Point) -> Option<(f64, f64)> {
    let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
    for (axis, (a, b)) in [(r[0], r[1]), (r[2], r[3])].into_iter().enumerate() {
        if u[axis] == 0.0 {
            if s[axis] < a || s[axis] > b {
                return None;
            }
        } else {
            let (p, q) = ((a - s[axis]) / u[axis], (b - s[axis]) / u[axis]);
            t0 = t0.max(p.min(q));
            t1 = t1.min(p.max(q));
        }
    }
    (t0 <= t1).then_some((t0, t1))
}

/// How far `s + t u` (t >= 0) stays in the free region: the end of the union of the
/// rectangles' intervals that contains 0 (0 when `s` is not free).
fn wall_range(d: &Domain, s: Point, u: Point) -> f64 {
    let spans: Vec<(f64, f64)> = free_rects(d).iter().filter_map(|r| slab(r, s, u)).collect();
    let mut end = 0.0f64;
    if !spans.iter().any(|&(a, b)| a <= 0.0 && 0.0 <= b) {
        return 0.0;
    }
    // Extend through every interval that starts at or before the current end (convex pieces:
    // at most one pass per piece).
    for _ in 0..spans.len() {
        for &(a, b) in &spans {
            if a <= end && b > end {
                end = b;
            }
        }
    }
    end
}

/// The distance along `u` to the first rim crossing: entering a pothole from outside, or
/// leaving the one `s` is strictly inside (infinite: none).
fn rim_range(d: &Domain, s: Point, u: Point) -> f64 {
    let mut best = f64::INFINITY;
    for h in &d.potholes {
        let m = [s[0] - h.x, s[1] - h.y];
        let b = u[0] * m[0] + u[1] * m[1];
        let c = m[0] * m[0] + m[1] * m[1] - h.radius * h.radius;
        let disc = b * b - c;
        if disc < 0.0 {
            continue;
        }
        let root = disc.sqrt();
        let t = if c < 0.0 { -b + root } else { -b - root };
        if t >= 0.0 {
            best = best.min(t);
        }
    }
    best
}

/// The features at raw state `s` of `domain`: [`RAYS`] ranges in `[0, 1]`, `inside`, `depth`.
pub fn features(domain: &Domain, s: Point) -> [f64; DIM] {
    let mut f = [0.0; DIM];
    for (k, v) in f.iter_mut().take(RAYS).enumerate() {
        let u = direction(k);
        let t = wall_range(domain, s, u).min(rim_range(domain, s, u));
        *v = t.min(RANGE) / RANGE;
    }
    let depth = domain
        .potholes
        .iter()
        .filter(|h| h.distance(s) < h.radius)
        .map(|h| (h.radius - h.distance(s)) / h.radius)
        .fold(None, |m: Option<f64>, v| Some(m.map_or(v, |m| m.max(v))));
    f[RAYS] = if depth.is_some() { 1.0 } else { 0.0 };
    f[RAYS + 1] = depth.unwrap_or(0.0);
    f
}

/// Appends [`features`] at `s` to a network input.
pub fn push_features(domain: &Domain, s: Point, xs: &mut Vec<f32>) {
    xs.extend(features(domain, s).iter().map(|&v| v as f32));
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn known_ranges_in_the_pothole_field() {
        let d = Domain::pothole();
        // Below the centre pothole (25, 25, r 4): its rim 3 up, the floor 18 down (beyond range).
        let f = features(&d, [25.0, 18.0]);
        assert!(close(f[4], 3.0 / RANGE), "up {}", f[4]);
        assert!(close(f[12], 1.0), "down {}", f[12]);
        assert_eq!((f[RAYS], f[RAYS + 1]), (0.0, 0.0));
        // At the centre: the rim 4 away in every direction, inside, depth 1.
        let f = features(&d, [25.0, 25.0]);
        assert!(f[..RAYS].iter().all(|&v| close(v, 0.5)), "{f:?}");
        assert_eq!((f[RAYS], f[RAYS + 1]), (1.0, 1.0));
        // Halfway to its rim: leaving it 2 to the right, 6 to the left.
        let f = features(&d, [27.0, 25.0]);
        assert!(
            close(f[0], 2.0 / RANGE) && close(f[8], 6.0 / RANGE),
            "{f:?}"
        );
        assert!(close(f[RAYS + 1], 0.5));
        // On the left wall: 0 toward it, the wall itself is free along it.
        let f = features(&d, [0.0, 25.0]);
        assert!(
            close(f[8], 0.0) && close(f[4], 1.0) && close(f[12], 1.0),
            "{f:?}"
        );
        // 1.5 from a corner's two walls, diagonal ray to the corner: 1.5 sqrt 2.
        let f = features(&d, [48.5, 48.5]);
        assert!(close(f[2], 1.5 * 2f64.sqrt() / RANGE), "{}", f[2]);
    }

    #[test]
    fn cross_corridors_and_their_junction() {
        let d = Domain::cross();
        // Left arm, mid-corridor: walls 4 above and below, the corridor open to the right.
        let f = features(&d, [10.0, 28.0]);
        assert!(close(f[4], 0.5) && close(f[12], 0.5), "{f:?}");
        assert!(close(f[0], 1.0) && close(f[8], 1.0), "{f:?}");
        // Just left of the centre square: up the ray leaves H at y = 32 only where V is not.
        let f = features(&d, [23.0, 28.0]);
        assert!(close(f[4], 0.5), "{}", f[4]);
        let f = features(&d, [25.0, 28.0]);
        assert!(
            close(f[4], 1.0),
            "in the square, up the vertical corridor: {}",
            f[4]
        );
        assert_eq!(f[RAYS], 0.0);
    }

    #[test]
    fn mirrored_layouts_give_mirrored_features() {
        // Mirror x -> 50 - x: ray k becomes ray (8 - k) mod 16.
        let d = Domain::from_toml(
            "base = \"pothole\"\npotholes = [[10.0, 30.0, 4.0], [24.0, 36.0, 6.0], [30.0, 16.0, 5.0]]",
        )
        .unwrap();
        let m = Domain::from_toml(
            "base = \"pothole\"\npotholes = [[40.0, 30.0, 4.0], [26.0, 36.0, 6.0], [20.0, 16.0, 5.0]]",
        )
        .unwrap();
        for s in [
            [7.0, 31.0],
            [21.5, 36.0],
            [33.0, 20.0],
            [2.0, 2.0],
            [12.25, 44.5],
        ] {
            let (a, b) = (features(&d, s), features(&m, [50.0 - s[0], s[1]]));
            for k in 0..RAYS {
                assert!(
                    (a[k] - b[(RAYS + 8 - k) % RAYS]).abs() < 1e-9,
                    "{s:?} ray {k}"
                );
            }
            assert_eq!(a[RAYS..], b[RAYS..]);
        }
    }

    #[test]
    fn features_ignore_where_the_layout_is() {
        // The same pothole shifted with the state: the same features.
        let a = Domain::from_toml("base = \"pothole\"\npotholes = [[20.0, 20.0, 3.0]]").unwrap();
        let b = Domain::from_toml("base = \"pothole\"\npotholes = [[30.0, 25.0, 3.0]]").unwrap();
        assert_eq!(features(&a, [18.0, 21.0]), features(&b, [28.0, 26.0]));
    }
}
