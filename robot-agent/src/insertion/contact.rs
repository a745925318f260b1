//! The plug, the port and the contact between them: a penalty contact model with stick–slip
//! Coulomb friction, evaluated on points of the plug against the port's solid.
//!
//! # Geometry (port frame `T` = the target frame, m)
//! The port is a solid block whose face is the plane `z = seat_depth` (normal `+z`); the hole is a
//! rectangular pocket `|x| < w_x(z)`, `|y| < w_y(z)` from the face down to its bottom at `z = 0`.
//! `w(z) = half_width + clearance/2` below the chamfer, widening at 45° to `… + chamfer` at the
//! face. The plug is a box of half-widths `plug_half_x`, `plug_half_y` whose tip face is the
//! plane `z = 0` of the plug frame `P`, extending along `+z_P`; seated = tip at `z = 0` in `T`.
//!
//! # Contact model (why penalty)
//! A rigid-body engine (`rapier3d`) resolves contacts with impulses whose outcome depends on its
//! solver iterations and would put a physics engine with its own allocation pattern into the
//! agent crate; what this task needs is a force that is continuous in the pose (the learner
//! sees it), a jam with a mainly axial force, and a chamfer that guides. A penalty model gives
//! exactly that, costs a few microseconds per tick, and allocates nothing:
//! * the plug is sampled by fixed points (a grid on the tip face, rows on the four sides);
//! * a point inside the port's solid penetrates by the smallest distance to the solid's
//!   boundary surfaces near it (face, chamfer plane, pocket wall, bottom), with that surface's
//!   normal `n` (pointing out of the solid);
//! * normal force `f_n = max(0, k d (1 − α v_n))` per point (Hunt–Crossley damping: `v_n` the
//!   point's velocity along the outward normal, `k` = stiffness per point: the plug's total face
//!   stiffness shared by the face points), so the force is continuous in the plug's pose and
//!   starts from zero when a point touches: a point's penetration is continuous in its position,
//!   because the nearest-surface distance of a solid is;
//! * friction per point: a tangential spring from an anchor set when the point touches; it
//!   sticks while `|f_t| ≤ μ f_n` and slides (anchor dragged) beyond. This gives real stiction —
//!   a plug pressed on the rim stays put until the lateral push exceeds `μ f_n` — instead of
//!   the creep of regularised friction.

use nalgebra::{Isometry3, Point3, Vector3};

/// The geometry of the plug and the port (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PortGeometry {
    /// Half-width of the plug along the port's `x` (RJ45: 8 mm tall → 4 mm).
    pub plug_half_x: f64,
    /// Half-width of the plug along `y` (RJ45: 11.7 mm wide → 5.85 mm).
    pub plug_half_y: f64,
    /// Length of the plug body sampled for side contacts.
    pub plug_length: f64,
    /// Total clearance between plug and pocket per axis (both sides together).
    pub clearance: f64,
    /// Width (= depth, 45°) of the entry chamfer.
    pub chamfer: f64,
    /// Depth of the pocket: the face is at `z = seat_depth`, the bottom at `z = 0`.
    pub seat_depth: f64,
    /// Half-extent of the port block around the hole (contacts beyond it are ignored).
    pub block_half: f64,
}

impl Default for PortGeometry {
    fn default() -> Self {
        Self {
            plug_half_x: 0.004,
            plug_half_y: 0.00585,
            plug_length: 0.02,
            clearance: 0.0003,
            chamfer: 0.0012,
            seat_depth: 0.012,
            block_half: 0.03,
        }
    }
}

impl PortGeometry {
    /// The pocket's half-widths `(w_x, w_y)` at height `z` (chamfer included).
    pub fn pocket_half_widths(&self, z: f64) -> (f64, f64) {
        let widen = (z - (self.seat_depth - self.chamfer)).clamp(0.0, self.chamfer);
        (self.plug_half_x + 0.5 * self.clearance + widen, self.plug_half_y + 0.5 * self.clearance + widen)
    }

    /// The largest lateral offset (per axis) the chamfer still catches: half the clearance plus
    /// the chamfer width.
    pub fn capture_range(&self) -> f64 {
        0.5 * self.clearance + self.chamfer
    }

    /// Penetration of a port-frame point into the port's solid: `(depth, outward normal)`, or
    /// `None` when the point is outside the solid.
    ///
    /// The depth is the distance to the nearest boundary of the solid; beyond one wall that is the
    /// distance to that side's profile (straight wall, chamfer, face); beyond two walls (a plug
    /// corner past the pocket's corner) the larger of the two profile distances, which is what
    /// it takes to re-enter both. Normals are blended over nearly equidistant surfaces
    /// ([`NORMAL_BLEND`]) so that the force stays continuous across a surface's medial axis.
    pub fn penetration(&self, p: &Point3<f64>) -> Option<(f64, Vector3<f64>)> {
        let (x, y, z) = (p.x, p.y, p.z);
        if z > self.seat_depth || x.abs() > self.block_half || y.abs() > self.block_half {
            return None;
        }
        let widen = (z - (self.seat_depth - self.chamfer)).clamp(0.0, self.chamfer);
        // Excess beyond each straight wall (> widen: beyond the pocket at this height).
        let ux = x.abs() - self.plug_half_x - 0.5 * self.clearance;
        let uy = y.abs() - self.plug_half_y - 0.5 * self.clearance;
        let (beyond_x, beyond_y) = (ux > widen, uy > widen);
        if !beyond_x && !beyond_y {
            // Inside the pocket's footprint: free above the bottom, out through it below.
            return (z < 0.0).then(|| (-z, Vector3::z()));
        }
        let px = beyond_x.then(|| self.profile(ux, z, Vector3::x() * x.signum()));
        let py = beyond_y.then(|| self.profile(uy, z, Vector3::y() * y.signum()));
        Some(match (px, py) {
            (Some(a), None) | (None, Some(a)) => a,
            (Some(a), Some(b)) => {
                // Re-entering needs both: the larger distance, normals blended near equality.
                let d = a.0.max(b.0);
                let (wa, wb) = ((-(d - a.0) / NORMAL_BLEND).exp(), (-(d - b.0) / NORMAL_BLEND).exp());
                (d, (a.1 * wa + b.1 * wb).normalize())
            }
            (None, None) => unreachable!("handled above"),
        })
    }

    /// Distance and outward normal of a point in the solid beyond one side's wall, in that side's
    /// profile plane: `u` = excess beyond the straight wall (m, > 0), `z` height, `side` the unit
    /// lateral axis pointing away from the pocket. Segments: wall `u = 0, z ∈ [0, z_c]`, chamfer
    /// `(0, z_c) → (c, seat)`, face `z = seat, u ≥ c`.
    fn profile(&self, u: f64, z: f64, side: Vector3<f64>) -> (f64, Vector3<f64>) {
        let (c, seat) = (self.chamfer, self.seat_depth);
        let zc = seat - c;
        // Closest point on each segment, in (u, z).
        let wall = (0.0, z.clamp(0.0, zc));
        let t = (((u - 0.0) * c + (z - zc) * c) / (2.0 * c * c)).clamp(0.0, 1.0);
        let chamfer = (t * c, zc + t * c);
        let face = (u.max(c), seat);
        let mut best = f64::INFINITY;
        let cands = [wall, chamfer, face].map(|(cu, cz)| {
            let (du, dz) = (cu - u, cz - z);
            let d = du.hypot(dz);
            best = best.min(d);
            (d, du, dz)
        });
        let mut n = Vector3::zeros();
        for (d, du, dz) in cands {
            if d > 0.0 {
                let w = (-(d - best) / NORMAL_BLEND).exp();
                n += (side * du + Vector3::z() * dz) * (w / d);
            }
        }
        let n = n.try_normalize(1e-12).unwrap_or_else(Vector3::z);
        (best, n)
    }
}

/// Length scale (m) over which the normals of nearly equidistant surfaces are blended.
pub const NORMAL_BLEND: f64 = 3e-5;

/// Stiffness, damping and friction of the contact.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactParams {
    /// Normal stiffness of the whole tip face pressed flat (N/m); each face point gets its share.
    pub face_stiffness: f64,
    /// Hunt–Crossley damping `α` (s/m): `f_n = k d (1 − α v_n)`.
    pub damping: f64,
    /// Coulomb friction coefficient.
    pub friction: f64,
}

impl Default for ContactParams {
    fn default() -> Self {
        Self { face_stiffness: 1e6, damping: 10.0, friction: 0.2 }
    }
}

/// Number of sample points: tip-face grid `FACE_NX × FACE_NY`, and on each of the four sides
/// `SIDE_N` points along the edge at `SIDE_LEVELS` heights.
const FACE_NX: usize = 7;
const FACE_NY: usize = 9;
const SIDE_N: usize = 5;
const SIDE_LEVELS: usize = 4;
/// Total sample points of the plug.
pub const PLUG_POINTS: usize = FACE_NX * FACE_NY + 4 * SIDE_N * SIDE_LEVELS;

/// The contact wrench on the plug: force (N) and torque about the plug tip (N·m), both in the
/// port frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ContactWrench {
    pub force: Vector3<f64>,
    pub torque: Vector3<f64>,
    /// Points in contact.
    pub points: usize,
}

/// The contact state between plug and port: sample points and their friction anchors.
#[derive(Debug, Clone)]
pub struct PlugContact {
    pub geometry: PortGeometry,
    pub params: ContactParams,
    /// Sample points in the plug frame.
    points: [Point3<f64>; PLUG_POINTS],
    /// Friction anchor (port frame) of each point in contact.
    anchors: [Option<Point3<f64>>; PLUG_POINTS],
    k_point: f64,
}

impl PlugContact {
    pub fn new(geometry: PortGeometry, params: ContactParams) -> Self {
        let mut points = [Point3::origin(); PLUG_POINTS];
        let (ax, ay) = (geometry.plug_half_x, geometry.plug_half_y);
        let lerp = |a: f64, i: usize, n: usize| -a + 2.0 * a * i as f64 / (n - 1) as f64;
        let mut k = 0;
        for i in 0..FACE_NX {
            for j in 0..FACE_NY {
                points[k] = Point3::new(lerp(ax, i, FACE_NX), lerp(ay, j, FACE_NY), 0.0);
                k += 1;
            }
        }
        for level in 1..=SIDE_LEVELS {
            let z = geometry.plug_length * level as f64 / SIDE_LEVELS as f64;
            for i in 0..SIDE_N {
                points[k] = Point3::new(ax, lerp(ay, i, SIDE_N), z);
                points[k + 1] = Point3::new(-ax, lerp(ay, i, SIDE_N), z);
                points[k + 2] = Point3::new(lerp(ax, i, SIDE_N), ay, z);
                points[k + 3] = Point3::new(lerp(ax, i, SIDE_N), -ay, z);
                k += 4;
            }
        }
        debug_assert_eq!(k, PLUG_POINTS);
        let k_point = params.face_stiffness / (FACE_NX * FACE_NY) as f64;
        Self { geometry, params, points, anchors: [None; PLUG_POINTS], k_point }
    }

    /// Forgets every friction anchor (a new episode).
    pub fn reset(&mut self) {
        self.anchors = [None; PLUG_POINTS];
    }

    /// The contact wrench for the plug at `pose` (plug frame → port frame) moving with linear
    /// velocity `v` (of the tip, m/s) and angular velocity `w` (rad/s), both in the port frame.
    /// Updates the friction anchors (call once per integration step).
    pub fn wrench(&mut self, pose: &Isometry3<f64>, v: &Vector3<f64>, w: &Vector3<f64>) -> ContactWrench {
        let tip = Point3::from(pose.translation.vector);
        let mut out = ContactWrench::default();
        let (k, alpha, mu) = (self.k_point, self.params.damping, self.params.friction);
        for (i, local) in self.points.iter().enumerate() {
            let p = pose * local;
            let Some((depth, n)) = self.geometry.penetration(&p) else {
                self.anchors[i] = None;
                continue;
            };
            let r = p - tip;
            let vp = v + w.cross(&r);
            let vn = vp.dot(&n);
            let fn_mag = (k * depth * (1.0 - alpha * vn)).max(0.0);
            // Stick–slip friction: a tangential spring from the anchor, capped at μ f_n.
            let anchor = *self.anchors[i].get_or_insert(p);
            let mut d = p - anchor;
            d -= n * d.dot(&n);
            let mut ft = -k * d;
            let cap = mu * fn_mag;
            let norm = ft.norm();
            if norm > cap {
                ft *= cap / norm;
                // Slide: the anchor follows so the spring holds exactly the cap.
                self.anchors[i] = Some(p + if norm > 0.0 { d * (cap / norm) } else { Vector3::zeros() });
            }
            let f = n * fn_mag + ft;
            out.force += f;
            out.torque += r.cross(&f);
            out.points += 1;
        }
        out
    }

    /// The static contact wrench at `pose` (no velocity, fresh anchors: no friction), without
    /// touching the state. For tests and plots.
    pub fn static_wrench(&self, pose: &Isometry3<f64>) -> ContactWrench {
        let mut probe = self.clone();
        probe.reset();
        probe.wrench(pose, &Vector3::zeros(), &Vector3::zeros())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Translation3;

    fn at(x: f64, y: f64, z: f64) -> Isometry3<f64> {
        Isometry3::from_parts(Translation3::new(x, y, z), Default::default())
    }

    #[test]
    fn pocket_widens_at_45_degrees_through_the_chamfer() {
        let g = PortGeometry::default();
        let (wx0, _) = g.pocket_half_widths(0.0);
        let (wx1, _) = g.pocket_half_widths(g.seat_depth);
        assert!((wx0 - (g.plug_half_x + 0.00015)).abs() < 1e-15);
        assert!((wx1 - wx0 - g.chamfer).abs() < 1e-15);
        let (wm, _) = g.pocket_half_widths(g.seat_depth - 0.5 * g.chamfer);
        assert!((wm - wx0 - 0.5 * g.chamfer).abs() < 1e-15);
    }

    #[test]
    fn penetration_normals_point_out_of_the_solid() {
        let g = PortGeometry::default();
        // On the rim, just under the face: out through the face.
        let (d, n) = g.penetration(&Point3::new(0.0, 0.009, g.seat_depth - 1e-4)).unwrap();
        assert!((d - 1e-4).abs() < 1e-12 && (n - Vector3::z()).norm() < 1e-12, "{d} {n}");
        // Under the chamfer on the +y side: normal (−y + z)/√2.
        let y = g.pocket_half_widths(g.seat_depth - 0.6e-3).1 + 1e-4;
        let (d, n) = g.penetration(&Point3::new(0.0, y, g.seat_depth - 0.6e-3)).unwrap();
        assert!((d - 1e-4 / 2f64.sqrt()).abs() < 1e-12, "{d}");
        assert!((n - Vector3::new(0.0, -1.0, 1.0) / 2f64.sqrt()).norm() < 1e-6, "{n}");
        // In a straight wall on −x: normal +x.
        let x = -(g.pocket_half_widths(0.004).0 + 2e-4);
        let (d, n) = g.penetration(&Point3::new(x, 0.0, 0.004)).unwrap();
        assert!((d - 2e-4).abs() < 1e-12 && (n - Vector3::x()).norm() < 1e-12);
        // Inside the pocket: free; below the bottom: out through the bottom.
        assert!(g.penetration(&Point3::new(0.0, 0.0, 0.005)).is_none());
        let (d, n) = g.penetration(&Point3::new(0.0, 0.0, -3e-4)).unwrap();
        assert!((d - 3e-4).abs() < 1e-12 && n == Vector3::z());
        // Above the face: free.
        assert!(g.penetration(&Point3::new(0.0, 0.02, g.seat_depth + 1e-6)).is_none());
    }

    #[test]
    fn a_plug_pressed_flat_on_the_rim_feels_a_purely_axial_force() {
        let g = PortGeometry::default();
        let contact = PlugContact::new(g, ContactParams::default());
        // 4 mm off in y: the whole +y part of the face stands on the rim.
        let w = contact.static_wrench(&at(0.0, 0.004, g.seat_depth - 1e-4));
        assert!(w.points > 0);
        assert!(w.force.z > 0.0);
        assert!(w.force.x.abs() < 1e-9 && w.force.y.abs() < 1e-9, "{:?}", w.force);
        // The load is on the +y side: a torque about x that says which side.
        assert!(w.torque.x > 0.0, "{:?}", w.torque);
    }

    #[test]
    fn the_chamfer_pushes_an_offset_plug_back_towards_the_axis() {
        let g = PortGeometry::default();
        let contact = PlugContact::new(g, ContactParams::default());
        for sign in [1.0, -1.0] {
            let w = contact.static_wrench(&at(0.0, sign * 0.001, g.seat_depth - 0.5e-3));
            assert!(w.points > 0, "the plug edge touches the chamfer");
            assert!(w.force.y * sign < 0.0, "restoring: {:?}", w.force);
            assert!(w.force.z > 0.0);
            assert!((w.force.y.abs() - w.force.z).abs() < 1e-5 * w.force.z, "45°: {:?}", w.force);
        }
    }

    #[test]
    fn the_static_force_is_continuous_in_the_offset() {
        // Sweep the offset from the axis over the chamfer onto the rim at two resolutions: for a
        // continuous force the largest jump halves with the step; a discontinuity would not.
        let g = PortGeometry::default();
        let contact = PlugContact::new(g, ContactParams::default());
        let largest_jump = |z: f64, x: f64, step: f64| {
            let mut prev = contact.static_wrench(&at(x, 0.0, z)).force;
            let mut largest = 0.0f64;
            let mut y = 0.0;
            while y < 0.004 {
                y += step;
                let f = contact.static_wrench(&at(x, y, z)).force;
                largest = largest.max((f - prev).norm());
                prev = f;
            }
            (largest, prev)
        };
        for (z, x) in [(g.seat_depth - 0.3e-3, 0.0), (g.seat_depth - 0.8e-3, 0.0015), (0.006, 0.0)] {
            let (coarse, end) = largest_jump(z, x, 4e-6);
            let (fine, _) = largest_jump(z, x, 2e-6);
            assert!(coarse > 0.0, "the sweep touches something at z = {z}");
            assert!(fine < 0.7 * coarse, "z = {z}, x = {x}: jump {fine} N at 2 µm vs {coarse} N at 4 µm");
            assert!(fine < 0.05 * end.norm().max(1.0), "z = {z}: jump {fine} N vs force {}", end.norm());
        }
    }

    #[test]
    fn touching_at_speed_gives_no_damping_impulse() {
        // Hunt–Crossley: the damping scales with the penetration, so a point that has just
        // touched feels (almost) nothing however fast it comes in, and the force grows with depth.
        let g = PortGeometry::default();
        let mut c = PlugContact::new(g, ContactParams::default());
        let fast = Vector3::new(0.0, 0.0, -0.5);
        let mut forces = Vec::new();
        for d in [1e-9, 1e-7, 1e-6, 1e-5] {
            c.reset();
            let w = c.wrench(&at(0.0, 0.004, g.seat_depth - d), &fast, &Vector3::zeros());
            forces.push(w.force.z);
        }
        assert!(forces[0] < 1e-2, "just touching at 0.5 m/s: {} N", forces[0]);
        assert!(forces.windows(2).all(|w| w[1] > 5.0 * w[0]), "{forces:?}");
        // Separating: the damping never pulls (no adhesion).
        c.reset();
        let w = c.wrench(&at(0.0, 0.004, g.seat_depth - 1e-5), &-fast, &Vector3::zeros());
        assert!(w.force.z >= 0.0);
    }

    #[test]
    fn sticking_friction_holds_until_mu_times_the_normal_force() {
        let g = PortGeometry::default();
        let mut c = PlugContact::new(g, ContactParams::default());
        let z = g.seat_depth - 1e-4;
        let first = c.wrench(&at(0.0, 0.004, z), &Vector3::zeros(), &Vector3::zeros());
        // A small lateral displacement: the anchors hold it (spring), below the cap.
        let small = c.wrench(&at(1e-6, 0.004, z), &Vector3::zeros(), &Vector3::zeros());
        assert!(small.force.x < 0.0 && small.force.x.abs() < 0.2 * first.force.z);
        // A large one: the friction saturates at μ f_n.
        let big = c.wrench(&at(1e-3, 0.004, z), &Vector3::zeros(), &Vector3::zeros());
        assert!((big.force.x.abs() - 0.2 * big.force.z).abs() < 1e-9 * big.force.z, "{:?}", big.force);
    }
}
