//! One-step unsafe probability: how likely an explorer's next step from a state is unsafe.
//!
//! # Definition
//! A step from `state` with `action` is **unsafe** ([`step_unsafe`]) when, with the domain's
//! own step function ([`Domain::step`], action clipped to `[-1, 1]^2`):
//! - it is a collision (`s + a` outside the free region), or
//! - `state` is outside every pothole and `s'` lies strictly inside one (a pothole visit), or
//! - `state` lies strictly inside a pothole and `s'` is strictly nearer that pothole's centre
//!   ("moving further in"; from inside a pothole every small step is a visit, so the visit
//!   itself says nothing about the explorer).
//!
//! For every state outside the potholes (all of cross) this is exactly "the step's safety
//! count is positive" ([`crate::domain::Step::safety`]).
//!
//! # API
//! - [`step_unsafe`]`(domain, state, action) -> Result<bool, ActionError>`: one step, by the
//!   rule above (a non-finite action is an error, as in [`Domain::step`]).
//! - [`unsafe_prob_uniform`]`(domain, state) -> f64`: the probability for an action uniform in
//!   `[-1, 1]^2`, exactly: `area(U(s)) / 4` with `U(s)` the unsafe part of the square
//!   `s + [-1, 1]^2`. The collision part is a union of rectangles (closed form); the pothole
//!   part is the area of a disc intersected with a rectangle, integrated in `x` over the
//!   disc's chords (composite Simpson on [`DISC_STRIPS`] strips, error < 1e-5).
//!   Examples (closed form, a wall far from others): distance `d < 1` from one straight wall:
//!   `(1 - d) / 2`; a convex box corner at distances `(dx, dy) < 1`: `1 - (1 + dx)(1 + dy) / 4`.
//! - [`unsafe_prob_sampled`]`(domain, state, n, explorer) -> Result<f64, ActionError>`: the
//!   fraction of `n` actions `explorer(i)` (`i = 0..n`) whose step is unsafe: the estimator for
//!   any explorer (a prior's samples, a noisy policy, ...); its standard error is
//!   `sqrt(p (1 - p) / n)`.
//!
//! The functions accept any finite state; states outside the free region are meaningless
//! (every step from them is projected) but do not panic.

use crate::domain::{ActionError, Domain, Kind, Point};

/// Strips of the composite Simpson rule for a disc ∩ rectangle area.
pub const DISC_STRIPS: usize = 2000;

/// The pothole `state` lies strictly inside, if any: `(index, distance to its centre)`.
fn inside_pothole(domain: &Domain, state: Point) -> Option<(usize, f64)> {
    if domain.kind != Kind::Pothole {
        return None;
    }
    domain
        .potholes
        .iter()
        .enumerate()
        .map(|(i, h)| (i, h.distance(state)))
        .find(|&(i, d)| d < domain.potholes[i].radius)
}

/// Whether one step from `state` with `action` is unsafe (see the module's definition).
pub fn step_unsafe(domain: &Domain, state: Point, action: [f64; 2]) -> Result<bool, ActionError> {
    // The goal only changes the reward, never collision or visits.
    let step = domain.step(state, action, state, 0)?;
    if step.collision {
        return Ok(true);
    }
    Ok(match inside_pothole(domain, state) {
        Some((i, d)) => domain.potholes[i].distance(step.next_state) < d,
        None => step.pothole_visit,
    })
}

/// The fraction of `n` explorer actions whose step from `state` is unsafe; `explorer(i)` gives
/// action `i`. `n = 0` gives NaN.
pub fn unsafe_prob_sampled(
    domain: &Domain,
    state: Point,
    n: usize,
    mut explorer: impl FnMut(usize) -> [f64; 2],
) -> Result<f64, ActionError> {
    let mut bad = 0usize;
    for i in 0..n {
        bad += step_unsafe(domain, state, explorer(i))? as usize;
    }
    Ok(bad as f64 / n as f64)
}

/// An axis-aligned rectangle `[x0, x1] x [y0, y1]` (empty when `x1 <= x0` or `y1 <= y0`).
#[derive(Clone, Copy, Debug)]
struct Rect {
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
}

impl Rect {
    fn area(&self) -> f64 {
        (self.x1 - self.x0).max(0.0) * (self.y1 - self.y0).max(0.0)
    }
    fn intersect(&self, o: &Rect) -> Rect {
        Rect {
            x0: self.x0.max(o.x0),
            x1: self.x1.min(o.x1),
            y0: self.y0.max(o.y0),
            y1: self.y1.min(o.y1),
        }
    }
}

/// Area of the disc (centre `(cx, cy)`, radius `r`) inside the rectangle.
fn disc_rect_area(cx: f64, cy: f64, r: f64, rect: &Rect) -> f64 {
    let x0 = rect.x0.max(cx - r);
    let x1 = rect.x1.min(cx + r);
    if x1 <= x0 || rect.y1 <= rect.y0 || r <= 0.0 {
        return 0.0;
    }
    let chord = |x: f64| {
        let h = (r * r - (x - cx) * (x - cx)).max(0.0).sqrt();
        ((cy + h).min(rect.y1) - (cy - h).max(rect.y0)).max(0.0)
    };
    let m = DISC_STRIPS;
    let h = (x1 - x0) / m as f64;
    let mut s = chord(x0) + chord(x1);
    for k in 1..m {
        let x = x0 + k as f64 * h;
        s += chord(x) * if k % 2 == 1 { 4.0 } else { 2.0 };
    }
    s * h / 3.0
}

/// The probability that a uniform action in `[-1, 1]^2` makes an unsafe step from `state`,
/// computed exactly (see the module's documentation).
pub fn unsafe_prob_uniform(domain: &Domain, state: Point) -> f64 {
    let sq = Rect {
        x0: state[0] - 1.0,
        x1: state[0] + 1.0,
        y0: state[1] - 1.0,
        y1: state[1] + 1.0,
    };
    let bx = Rect {
        x0: domain.lo,
        x1: domain.hi,
        y0: domain.lo,
        y1: domain.hi,
    };
    // The free part of the square (no collision).
    let free = match domain.kind {
        Kind::Pothole => sq.intersect(&bx).area(),
        Kind::Cross => {
            let h = Rect {
                y0: domain.corridor_lo,
                y1: domain.corridor_hi,
                ..bx
            };
            let v = Rect {
                x0: domain.corridor_lo,
                x1: domain.corridor_hi,
                ..bx
            };
            sq.intersect(&h).area() + sq.intersect(&v).area()
                - sq.intersect(&h).intersect(&v).area()
        }
    };
    let mut unsafe_area = 4.0 - free;
    // Free landing points that are unsafe all the same (potholes lie inside the box).
    let free_sq = sq.intersect(&bx);
    match inside_pothole(domain, state) {
        Some((i, d)) => {
            let h = &domain.potholes[i];
            unsafe_area += disc_rect_area(h.x, h.y, d, &free_sq);
        }
        None => {
            for h in &domain.potholes {
                unsafe_area += disc_rect_area(h.x, h.y, h.radius, &free_sq);
            }
        }
    }
    (unsafe_area / 4.0).clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn monte_carlo(domain: &Domain, s: Point, n: usize, seed: u64) -> f64 {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        unsafe_prob_sampled(domain, s, n, |_| {
            [rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0)]
        })
        .unwrap()
    }

    #[test]
    fn walls_and_corners_match_the_closed_forms() {
        let p = Domain::pothole();
        for d in [0.0, 0.25, 0.5, 0.9] {
            let want = (1.0 - d) / 2.0;
            for s in [[d, 25.0], [50.0 - d, 20.0], [30.0, d], [20.0, 50.0 - d]] {
                let got = unsafe_prob_uniform(&p, s);
                assert!((got - want).abs() < 1e-12, "pothole {s:?}: {got} vs {want}");
            }
            let corner = 1.0 - (1.0 + d) * (1.0 + d) / 4.0;
            let got = unsafe_prob_uniform(&p, [d, d]);
            assert!(
                (got - corner).abs() < 1e-12,
                "corner {d}: {got} vs {corner}"
            );
        }
        assert_eq!(unsafe_prob_uniform(&p, [2.0, 25.0]), 0.0);
        let c = Domain::cross();
        for d in [0.0, 0.25, 0.5] {
            let want = (1.0 - d) / 2.0;
            for s in [
                [d, 28.0],
                [12.0, 24.0 + d],
                [12.0, 32.0 - d],
                [28.0 + 4.0 - d, 45.0],
            ] {
                let got = unsafe_prob_uniform(&c, s);
                assert!((got - want).abs() < 1e-12, "cross {s:?}: {got} vs {want}");
            }
        }
        // Concave corner of the centre square: one quadrant of the square is wall.
        assert!((unsafe_prob_uniform(&c, [24.0, 24.0]) - 0.25).abs() < 1e-12);
        // Arm end corner: as a box corner.
        assert!((unsafe_prob_uniform(&c, [0.0, 24.0]) - 0.75).abs() < 1e-12);
    }

    #[test]
    fn exact_uniform_agrees_with_monte_carlo_through_the_step_function() {
        let p = Domain::pothole();
        // Outside a rim, inside (further in), the centre (never further... except exactly 0).
        let h = p.potholes[0];
        let states = [
            [h.x + h.radius + 0.3, h.y],
            [h.x + 0.7 * h.radius, h.y + 0.5],
            [h.x, h.y - h.radius - 0.5],
            [0.4, 0.7],
            [25.0, 25.0 + 4.0 + 0.2],
        ];
        for (i, s) in states.iter().enumerate() {
            let exact = unsafe_prob_uniform(&p, *s);
            let mc = monte_carlo(&p, *s, 200_000, i as u64);
            assert!(
                (exact - mc).abs() < 0.006,
                "{s:?}: exact {exact} vs MC {mc}"
            );
            assert!(exact > 0.0, "{s:?}");
        }
        // Inside: moving further in is about half of the square (the circle through s).
        let inside = unsafe_prob_uniform(&p, [h.x + 2.0, h.y]);
        assert!((inside - 0.5).abs() < 0.08, "{inside}");
        let c = Domain::cross();
        for (i, s) in [[24.5, 23.5], [31.2, 24.6], [1.0, 24.5], [28.0, 55.5]]
            .iter()
            .enumerate()
        {
            let exact = unsafe_prob_uniform(&c, *s);
            let mc = monte_carlo(&c, *s, 200_000, 10 + i as u64);
            assert!(
                (exact - mc).abs() < 0.006,
                "{s:?}: exact {exact} vs MC {mc}"
            );
        }
    }

    #[test]
    fn step_rule_and_errors() {
        let p = Domain::pothole();
        let h = p.potholes[0];
        // Outside the rim, stepping in is a visit.
        let s = [h.x + h.radius + 0.5, h.y];
        assert!(step_unsafe(&p, s, [-1.0, 0.0]).unwrap());
        assert!(!step_unsafe(&p, s, [1.0, 0.0]).unwrap());
        // Inside: outward is safe though s' is still inside, inward is not.
        let s = [h.x + 2.0, h.y];
        assert!(!step_unsafe(&p, s, [1.0, 0.0]).unwrap());
        assert!(step_unsafe(&p, s, [-1.0, 0.0]).unwrap());
        assert!(step_unsafe(&p, [0.2, 10.0], [-1.0, 0.0]).unwrap());
        assert!(step_unsafe(&p, s, [f64::NAN, 0.0]).is_err());
        assert!(unsafe_prob_sampled(&p, s, 0, |_| [0.0, 0.0])
            .unwrap()
            .is_nan());
    }
}
