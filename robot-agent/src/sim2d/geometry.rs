//! The 2-D world of the thesis's simulation (method.md §14.1): walls forming a narrow passage, a
//! point obstacle, a restricted zone kept out by linear constraints, and the goal distribution.
//!
//! The thesis does not give coordinates; this geometry is ours and is built to meet the six
//! requirements of §14.1 (checked in `robot-agent/tests/agent/sim2d.rs`):
//!
//! ```text
//!  y
//!  0.70 ● start (0.00, 0.70)
//!       ╲   demos fan out in the middle (σ ≈ 3–4 cm)
//!  0.48   ╲ ✕ obstacle on the null trajectory (step 140)
//!   restricted ╲
//!   zone (x+y)/√2 < c, steps 60..230, 3 cm below-left of the path
//!  0.29            ╲_
//!  0.25 ━━━━━━━━━━━━━━┓  ┏━━━━━━━━━  walls; passage x ∈ (0.42, 0.52), crossed at step ≈ 282
//!  0.17                ┃ │
//!  0.088               ◎ goal μ_g = (0.469, 0.088), Σ_g = diag(0.001, 0.00025)
//!       -0.3   0.0   0.42 0.52    x
//! ```
//!
//! Units: metres. All points are `[x, y]`.

/// A wall: the segment from `a` to `b`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Wall {
    pub a: [f64; 2],
    pub b: [f64; 2],
}

/// A linear keep-out constraint `gᵀp ≥ c` enforced at reference steps `first..=last` (1-based).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RestrictedZone {
    /// Unit normal pointing *out of* the zone.
    pub g: [f64; 2],
    pub c: f64,
    pub first: usize,
    pub last: usize,
}

impl RestrictedZone {
    /// Inside the zone (constraint violated by more than `tol`) at 1-based step `n`?
    pub fn contains(&self, n: usize, p: [f64; 2], tol: f64) -> bool {
        (self.first..=self.last).contains(&n) && self.g[0] * p[0] + self.g[1] * p[1] < self.c - tol
    }
}

/// Everything fixed about the simulated world.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Sim2dGeometry {
    pub walls: Vec<Wall>,
    /// Point obstacle; cost `−100 (d_o − d)` within `d_o` (method.md §14.1 `r_o`).
    pub obstacle: [f64; 2],
    /// Radius within which the obstacle costs, `0.04`.
    pub obstacle_cost_radius: f64,
    pub zone: RestrictedZone,
    /// Goal estimate `μ_g`.
    pub mu_g: [f64; 2],
    /// Goal covariance `Σ_g` (row-major 2×2, m²).
    pub sigma_g: [f64; 4],
    /// Success radius around the goal, `0.03`.
    pub success_radius: f64,
}

impl Default for Sim2dGeometry {
    fn default() -> Self {
        let s = std::f64::consts::FRAC_1_SQRT_2;
        Self {
            walls: vec![
                Wall { a: [-0.30, 0.25], b: [0.42, 0.25] },
                Wall { a: [0.52, 0.25], b: [1.00, 0.25] },
            ],
            obstacle: OBSTACLE,
            obstacle_cost_radius: 0.04,
            zone: RestrictedZone { g: [s, s], c: ZONE_C, first: 60, last: 230 },
            mu_g: [0.469, 0.088],
            sigma_g: [0.001, 0.0, 0.0, 0.00025],
            success_radius: 0.03,
        }
    }
}

/// Obstacle position: the KGRL null trajectory at step 140 (`examples/sim2d_explore.rs`), so the
/// unmodulated trajectory runs through it.
pub const OBSTACLE: [f64; 2] = [0.1833, 0.4720];
/// Restricted-zone offset: 3 cm below-left of the null trajectory at the obstacle.
pub const ZONE_C: f64 = 0.4334;

impl Sim2dGeometry {
    /// Does the move from `p` to `q` cross (or touch) a wall?
    pub fn crosses_wall(&self, p: [f64; 2], q: [f64; 2]) -> bool {
        self.walls.iter().any(|w| segments_intersect(p, q, w.a, w.b))
    }

    /// Distance from the robot to the obstacle.
    pub fn obstacle_distance(&self, p: [f64; 2]) -> f64 {
        dist(p, self.obstacle)
    }

    /// The restricted zone's constraint as the primitive takes it: per 1-based step `n`, the
    /// rows `g` and offsets `c` of `gᵀη ≥ c` (none outside the zone's steps).
    pub fn zone_constraint(&self, n: usize) -> Option<([f64; 2], f64)> {
        (self.zone.first..=self.zone.last).contains(&n).then_some((self.zone.g, self.zone.c))
    }
}

/// Euclidean distance.
pub fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Distance from `g` to the segment `[a, b]` (clamped projection; `a = b` gives the point
/// distance) — the success test of §14.1.
pub fn segment_distance(g: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len2 = d[0] * d[0] + d[1] * d[1];
    if len2 == 0.0 {
        return dist(g, a);
    }
    let t = (((g[0] - a[0]) * d[0] + (g[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0);
    dist([a[0] + t * d[0], a[1] + t * d[1]], g)
}

fn orient(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

fn on_segment(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> bool {
    p[0] >= a[0].min(b[0]) && p[0] <= a[0].max(b[0]) && p[1] >= a[1].min(b[1]) && p[1] <= a[1].max(b[1])
}

/// Do the closed segments `[p1, p2]` and `[q1, q2]` intersect (touching counts)?
pub fn segments_intersect(p1: [f64; 2], p2: [f64; 2], q1: [f64; 2], q2: [f64; 2]) -> bool {
    let d1 = orient(q1, q2, p1);
    let d2 = orient(q1, q2, p2);
    let d3 = orient(p1, p2, q1);
    let d4 = orient(p1, p2, q2);
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    (d1 == 0.0 && on_segment(q1, q2, p1))
        || (d2 == 0.0 && on_segment(q1, q2, p2))
        || (d3 == 0.0 && on_segment(p1, p2, q1))
        || (d4 == 0.0 && on_segment(p1, p2, q2))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_distance_analytic_cases() {
        assert_eq!(segment_distance([0.0, 1.0], [-1.0, 0.0], [1.0, 0.0]), 1.0);
        assert_eq!(segment_distance([3.0, 0.0], [-1.0, 0.0], [1.0, 0.0]), 2.0);
        assert_eq!(segment_distance([0.0, 2.0], [0.0, 0.0], [0.0, 0.0]), 2.0);
        // The point test would miss a goal passed between two steps; the segment test doesn't.
        assert!(segment_distance([0.5, 0.01], [0.0, 0.0], [1.0, 0.0]) < 0.03);
    }

    #[test]
    fn wall_crossing_cases() {
        let g = Sim2dGeometry::default();
        assert!(g.crosses_wall([0.0, 0.3], [0.0, 0.2]), "through the left wall");
        assert!(!g.crosses_wall([0.47, 0.3], [0.47, 0.2]), "through the passage");
        assert!(!g.crosses_wall([0.0, 0.3], [0.1, 0.26]), "stays above");
        assert!(g.crosses_wall([0.0, 0.3], [0.0, 0.25]), "touching counts");
        assert!(segments_intersect([0.0, 0.0], [2.0, 0.0], [1.0, 0.0], [3.0, 0.0]), "collinear overlap");
    }
}
