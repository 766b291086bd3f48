//! Tether kinematics and the flatness map (paper Sec. II and V-A, docs/design.md §4).
//!
//! `p_R = p_A + l R_A d_A(q)` with q = [φ, δ]; `ṗ_R = R_A J_q q̇`;
//! `p̈_R = R_A (J_q q̈ + J̇_q q̇)`; nominal tension from the flat output (eq. 18).

use incline_runtime::model::{link_angles, link_dir_anchor, GRAVITY_MPS2};
use nalgebra::{Matrix3, Matrix3x2, Vector2, Vector3};

/// `J_q = l [∂d_A/∂φ, ∂d_A/∂δ]` (anchor frame).
pub fn jacobian(q: &Vector2<f64>, length_m: f64) -> Matrix3x2<f64> {
    LinkTrig::new(q).jacobian(length_m)
}

/// J̇_q q̇ (F_A), the velocity-product term of the link acceleration.
pub fn jacobian_dot_times_rate(
    q: &Vector2<f64>,
    q_dot: &Vector2<f64>,
    length_m: f64,
) -> Vector3<f64> {
    LinkTrig::new(q).jacobian_dot_times_rate(q_dot, length_m)
}

/// `x.sin_cos()` for the controller's angles (|x| <= 64 rad; libm beyond): x less the
/// nearest multiple k π/2 (π/2 in two parts, the first exact in 33 bits, so the
/// reduction error is below 1e-25 rad), then the Taylor series of sin through r¹⁷ and
/// of cos through r¹⁸ on |r| <= π/4 (first dropped terms < 1e-19), rotated by the
/// quadrant k mod 4. Within an ulp or two of libm's, at about half its cost.
pub fn sin_cos(x: f64) -> (f64, f64) {
    if x.is_nan() || x.abs() > 64.0 {
        return x.sin_cos();
    }
    const PIO2_HI: f64 = 1.5707963267341256;
    const PIO2_LO: f64 = 6.077100506506192e-11;
    // Adding and removing 1.5 · 2^52 rounds to the nearest integer.
    const SHIFT: f64 = 6755399441055744.0;
    let k = (x * std::f64::consts::FRAC_2_PI + SHIFT) - SHIFT;
    let r = (x - k * PIO2_HI) - k * PIO2_LO;
    let r2 = r * r;
    // The series' tails in Estrin's form (pairs of terms, then pairs of pairs): the
    // same terms, a dependency chain of 4 products instead of 8.
    let r4 = r2 * r2;
    let r8 = r4 * r4;
    let sin_tail = ((-1.0 / 6.0 + r2 * (1.0 / 120.0))
        + r4 * (-1.0 / 5040.0 + r2 * (1.0 / 362_880.0)))
        + r8 * ((-1.0 / 39_916_800.0 + r2 * (1.0 / 6_227_020_800.0))
            + r4 * (-1.0 / 1_307_674_368_000.0 + r2 * (1.0 / 355_687_428_096_000.0)));
    let sin = r + r * r2 * sin_tail;
    let cos_tail = ((1.0 / 24.0 + r2 * (-1.0 / 720.0))
        + r4 * (1.0 / 40_320.0 + r2 * (-1.0 / 3_628_800.0)))
        + r8 * ((1.0 / 479_001_600.0 + r2 * (-1.0 / 87_178_291_200.0))
            + r4 * (1.0 / 20_922_789_888_000.0 + r2 * (-1.0 / 6_402_373_705_728_000.0)));
    let cos = 1.0 - 0.5 * r2 + r4 * cos_tail;
    match (k as i64) & 3 {
        0 => (sin, cos),
        1 => (cos, -sin),
        2 => (-sin, -cos),
        _ => (-cos, sin),
    }
}

/// sin and cos of φ and δ, computed once for every term that needs them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkTrig {
    pub sp: f64,
    pub cp: f64,
    pub sd: f64,
    pub cd: f64,
}

impl LinkTrig {
    pub fn new(q: &Vector2<f64>) -> Self {
        let (sp, cp) = sin_cos(q.x);
        let (sd, cd) = sin_cos(q.y);
        Self { sp, cp, sd, cd }
    }

    /// The trigonometry of the angles [`link_angles`] gives for the direction `d`
    /// (F_A), read off its components instead of through atan2 and sin/cos:
    /// `d = [cos δ cos φ, −sin δ, cos δ sin φ]`.
    ///
    /// [`link_angles`]: incline_runtime::model::link_angles
    pub fn from_dir_anchor(d: &Vector3<f64>) -> Self {
        // Components of a direction: no overflow, plain roots (hypot scales).
        let h2 = d.x * d.x + d.z * d.z;
        let h = h2.sqrt();
        let n = (h2 + d.y * d.y).sqrt();
        let (cp, sp) = if h > 0.0 {
            (d.x / h, d.z / h)
        } else {
            (1.0, 0.0)
        };
        let (cd, sd) = if n > 0.0 {
            (h / n, -d.y / n)
        } else {
            (1.0, 0.0)
        };
        Self { sp, cp, sd, cd }
    }

    /// The link direction in F_A (as `link_dir_anchor`).
    pub fn dir_anchor(&self) -> Vector3<f64> {
        Vector3::new(self.cd * self.cp, -self.sd, self.cd * self.sp)
    }

    /// J_q (as [`jacobian`]).
    pub fn jacobian(&self, length_m: f64) -> Matrix3x2<f64> {
        let Self { sp, cp, sd, cd } = *self;
        length_m * Matrix3x2::new(-cd * sp, -sd * cp, 0.0, -cd, cd * cp, -sd * sp)
    }

    /// J̇_q q̇ (as [`jacobian_dot_times_rate`]).
    pub fn jacobian_dot_times_rate(&self, q_dot: &Vector2<f64>, length_m: f64) -> Vector3<f64> {
        let Self { sp, cp, sd, cd } = *self;
        let (pd, dd) = (q_dot.x, q_dot.y);
        let sq = pd * pd + dd * dd;
        length_m
            * Vector3::new(
                -cd * cp * sq + 2.0 * sd * sp * pd * dd,
                sd * dd * dd,
                -cd * sp * sq - 2.0 * sd * cp * pd * dd,
            )
    }
}

/// The link seen from the anchor: generalized coordinates and their rates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkState {
    /// q = [φ, δ], rad.
    pub q: Vector2<f64>,
    /// q̇, rad/s (from the tangential velocity).
    pub q_dot: Vector2<f64>,
    /// Unit link direction d, world frame.
    pub dir_world: Vector3<f64>,
    /// |p_R − p_A|, m, and its rate, m/s.
    pub radius_m: f64,
    pub radius_rate_mps: f64,
    /// sin and cos of q.
    pub trig: LinkTrig,
}

/// Link state of a vehicle at `pos`, `vel` (world) tethered at `anchor`.
pub fn link_state(
    pos_world_m: &Vector3<f64>,
    vel_world_mps: &Vector3<f64>,
    anchor_world_m: &Vector3<f64>,
    world_from_anchor: &Matrix3<f64>,
    length_m: f64,
) -> LinkState {
    let r = pos_world_m - anchor_world_m;
    let radius = r.norm().max(1e-9);
    let dir = r / radius;
    let d_a = world_from_anchor.tr_mul(&dir);
    let (phi, delta) = link_angles(&d_a);
    let q = Vector2::new(phi, delta);
    let v_a = world_from_anchor.tr_mul(vel_world_mps);
    let trig = LinkTrig::from_dir_anchor(&d_a);
    // The columns of J_q are orthogonal with norms l cos δ and l.
    let j = trig.jacobian(length_m);
    let c0 = j.column(0);
    let c1 = j.column(1);
    let n0 = c0.norm_squared().max(1e-12);
    let q_dot = Vector2::new(c0.dot(&v_a) / n0, c1.dot(&v_a) / c1.norm_squared());
    LinkState {
        q,
        q_dot,
        dir_world: dir,
        radius_m: radius,
        radius_rate_mps: dir.dot(vel_world_mps),
        trig,
    }
}

/// Link direction in the world frame for generalized coordinates q.
pub fn link_dir_world(q: &Vector2<f64>, world_from_anchor: &Matrix3<f64>) -> Vector3<f64> {
    world_from_anchor * link_dir_anchor(q.x, q.y)
}

/// Nominal tension from the flat output (eq. 18): with `a = −m P_xz (p̈_R + g z_W)`,
/// `T = [P_xz d, z̄]`, z̄ = −[sin ϑ_A, cos ϑ_A], solve `T [f_L, λ]^T = a`.
/// Returns (f_L, λ) where λ = f_R |P_xz z_R|; None when d·z_R = 0 (T singular).
pub fn nominal_tension(
    q: &Vector2<f64>,
    q_dot: &Vector2<f64>,
    q_ddot: &Vector2<f64>,
    theta_a_rad: f64,
    mass_kg: f64,
    length_m: f64,
) -> Option<(f64, f64)> {
    // Everything in F_A, where P_xz picks components x and z.
    nominal_tension_trig(
        &LinkTrig::new(q),
        q_dot,
        q_ddot,
        theta_a_rad,
        mass_kg,
        length_m,
    )
}

/// [`nominal_tension`] with the link's trigonometry already computed.
pub fn nominal_tension_trig(
    trig: &LinkTrig,
    q_dot: &Vector2<f64>,
    q_ddot: &Vector2<f64>,
    theta_a_rad: f64,
    mass_kg: f64,
    length_m: f64,
) -> Option<(f64, f64)> {
    let d_a = trig.dir_anchor();
    let acc_a = trig.jacobian(length_m) * q_ddot + trig.jacobian_dot_times_rate(q_dot, length_m);
    let a = -mass_kg * Vector2::new(acc_a.x, acc_a.z + GRAVITY_MPS2);
    let (s, c) = sin_cos(theta_a_rad);
    // T = [[d_x, −s], [d_z, −c]]; Cramer's rule on the 2×2 system.
    let det = d_a.x * -c - -s * d_a.z;
    if det.abs() < 1e-9 {
        return None;
    }
    let f_l = (-c * a.x + s * a.y) / det;
    let lambda = (d_a.x * a.y - d_a.z * a.x) / det;
    Some((f_l, lambda))
}

#[cfg(test)]
mod tests {
    use super::*;
    use incline_runtime::model::SlopeFrames;

    fn pos_a(q: &Vector2<f64>) -> Vector3<f64> {
        link_dir_anchor(q.x, q.y)
    }

    #[test]
    fn sin_cos_is_libms_to_the_last_bits() {
        let mut worst: f64 = 0.0;
        let n = 200_000;
        for i in 0..=n {
            let x = -70.0 + 140.0 * i as f64 / n as f64;
            let (s, c) = sin_cos(x);
            let (ws, wc) = x.sin_cos();
            worst = worst.max((s - ws).abs()).max((c - wc).abs());
        }
        assert!(worst <= 2.5e-16, "largest difference {worst:e}");
        // Tiny angles keep their relative precision; quadrant edges and specials.
        for x in [1e-300, -3e-12, 1e-5] {
            assert!((sin_cos(x).0 / x.sin() - 1.0).abs() < 1e-15);
        }
        for x in [
            std::f64::consts::FRAC_PI_2,
            std::f64::consts::PI,
            -std::f64::consts::FRAC_PI_4,
        ] {
            let ((s, c), (ws, wc)) = (sin_cos(x), x.sin_cos());
            assert!((s - ws).abs() < 2.5e-16 && (c - wc).abs() < 2.5e-16, "{x}");
        }
        assert!(sin_cos(f64::NAN).0.is_nan() && sin_cos(f64::INFINITY).1.is_nan());
        assert_eq!(sin_cos(1e6), 1e6f64.sin_cos());
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let l = 1.3;
        for &(phi, delta) in &[(0.3, 0.1), (-0.37, -0.4), (1.2, 0.7), (0.0, 0.0)] {
            let q = Vector2::new(phi, delta);
            let j = jacobian(&q, l);
            let h = 1e-6;
            for k in 0..2 {
                let mut qp = q;
                let mut qm = q;
                qp[k] += h;
                qm[k] -= h;
                let fd = l * (pos_a(&qp) - pos_a(&qm)) / (2.0 * h);
                assert!((fd - j.column(k)).norm() < 1e-8, "column {k} at {q:?}");
            }
        }
    }

    #[test]
    fn trig_read_off_the_direction_is_the_trig_of_its_angles() {
        for &(phi, delta) in &[
            (0.3, 0.1),
            (-2.9, -0.4),
            (1.2, 1.5),
            (0.0, 0.0),
            (3.1, -1.2),
        ] {
            let d = link_dir_anchor(phi, delta);
            let (p, q) = incline_runtime::model::link_angles(&d);
            let want = LinkTrig::new(&Vector2::new(p, q));
            // Scaled: the direction need not be exactly unit.
            let got = LinkTrig::from_dir_anchor(&(d * 0.97));
            for (a, b) in [
                (got.sp, want.sp),
                (got.cp, want.cp),
                (got.sd, want.sd),
                (got.cd, want.cd),
            ] {
                assert!(
                    (a - b).abs() < 1e-14,
                    "{got:?} vs {want:?} at ({phi}, {delta})"
                );
            }
        }
        // Straight up or down the anchor's y axis: φ = atan2(0, 0) = 0.
        let up = LinkTrig::from_dir_anchor(&Vector3::new(0.0, -1.0, 0.0));
        assert_eq!((up.sp, up.cp, up.sd, up.cd), (0.0, 1.0, 1.0, 0.0));
    }

    #[test]
    fn jacobian_derivative_term_matches_finite_differences() {
        // p̈ along a trajectory q(t) = q0 + q̇ t + ½ q̈ t² versus J q̈ + J̇ q̇.
        let l = 0.8;
        let q0 = Vector2::new(0.4, -0.25);
        let qd = Vector2::new(0.7, -1.1);
        let qdd = Vector2::new(-0.3, 0.5);
        let q_at = |t: f64| q0 + qd * t + qdd * (0.5 * t * t);
        let h = 1e-4;
        let fd = l * (pos_a(&q_at(h)) - 2.0 * pos_a(&q_at(0.0)) + pos_a(&q_at(-h))) / (h * h);
        let an = jacobian(&q0, l) * qdd + jacobian_dot_times_rate(&q0, &qd, l);
        assert!((fd - an).norm() < 1e-5, "fd {fd:?} analytic {an:?}");
    }

    #[test]
    fn link_state_recovers_coordinates_and_rates() {
        let frames = SlopeFrames::new(0.5, 0.8);
        let ra = frames.world_from_anchor;
        let anchor = Vector3::new(0.2, -0.1, 0.4);
        let l = 1.1;
        let q = Vector2::new(0.35, -0.2);
        let qd = Vector2::new(-0.4, 0.3);
        let pos = anchor + l * link_dir_world(&q, &ra);
        let vel = ra * jacobian(&q, l) * qd;
        let s = link_state(&pos, &vel, &anchor, &ra, l);
        assert!((s.q - q).norm() < 1e-12);
        assert!((s.q_dot - qd).norm() < 1e-12);
        assert!((s.radius_m - l).abs() < 1e-12);
        assert!(s.radius_rate_mps.abs() < 1e-12);
    }

    #[test]
    fn nominal_tension_matches_a_direct_static_solve() {
        // Static tethered hover at q with tension f: thrust = m g z_W + f d, so
        // z_R = −thrust/|thrust|; eq. 18 with that ϑ_A and q̇ = q̈ = 0 must return f.
        let m = 1.3;
        for &(phi, f) in &[(0.6, 3.0), (-0.37, 4.96), (1.0, 0.7)] {
            let q = Vector2::new(phi, 0.0);
            let d = link_dir_anchor(phi, 0.0);
            let thrust = m * GRAVITY_MPS2 * Vector3::z() + f * d;
            let z_r = -thrust.normalize();
            let theta = (-z_r.x).atan2(-z_r.z);
            let (fl, lambda) =
                nominal_tension(&q, &Vector2::zeros(), &Vector2::zeros(), theta, m, 1.0).unwrap();
            assert!((fl - f).abs() < 1e-9, "f_L {fl} vs {f}");
            assert!((lambda - thrust.norm()).abs() < 1e-9);
        }
    }

    #[test]
    fn nominal_tension_matches_newton_in_motion() {
        // Moving state: build thrust from an arbitrary tension and acceleration, and
        // check eq. 18 returns that tension.
        let (m, l) = (0.9, 1.2);
        let q = Vector2::new(0.2, 0.0);
        let qd = Vector2::new(0.5, 0.0);
        let qdd = Vector2::new(-0.8, 0.0);
        let acc = jacobian(&q, l) * qdd + jacobian_dot_times_rate(&q, &qd, l);
        let d = link_dir_anchor(q.x, q.y);
        let f = 2.5;
        // m p̈ = −m g z − f_R z_R − f d  ⇒  −f_R z_R = m p̈ + m g z + f d.
        let thrust = m * (acc + GRAVITY_MPS2 * Vector3::z()) + f * d;
        let z_r = -thrust.normalize();
        let theta = (-z_r.x).atan2(-z_r.z);
        let (fl, _) = nominal_tension(&q, &qd, &qdd, theta, m, l).unwrap();
        assert!((fl - f).abs() < 1e-9);
    }

    #[test]
    fn singular_when_thrust_is_along_the_link() {
        // d·z_R = 0 ⇔ d parallel to z̄ in the xz plane... T's columns parallel.
        let q = Vector2::new(0.0, 0.0); // d = x_A
        let theta = -std::f64::consts::FRAC_PI_2; // z̄ = [1, 0]: parallel to P_xz d
        assert!(
            nominal_tension(&q, &Vector2::zeros(), &Vector2::zeros(), theta, 1.0, 1.0).is_none()
        );
    }
}
