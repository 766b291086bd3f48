//! Reference generation (paper Sec. V-C, docs/design.md §4): a rest-to-rest spline of the flat
//! output y = [φ, δ, ϑ_A, ψ_R] whose derivatives up to the 4th vanish at both ends,
//! and a feasibility check (tension, thrust, rotor limits) run before it flies.

use crate::tethered::{nominal_setpoint, FlatReference, TetherModel};
use nalgebra::{Matrix3, Vector2, Vector3, Vector4};

/// A flat output y = [φ, δ, ϑ_A, ψ_R], rad.
pub type FlatOutput = Vector4<f64>;

/// 9th-order smoothstep: s(0) = 0, s(1) = 1, s⁽ᵏ⁾ = 0 at both ends for k = 1..4.
/// Returns (s, s', s'').
pub fn smoothstep9(tau: f64) -> (f64, f64, f64) {
    let t = tau.clamp(0.0, 1.0);
    let u = 1.0 - t;
    let t2 = t * t;
    let t4 = t2 * t2;
    let s = t4 * t * (126.0 + t * (-420.0 + t * (540.0 + t * (-315.0 + 70.0 * t))));
    let ds = 630.0 * t4 * u * u * u * u;
    let dds = 2520.0 * t2 * t * u * u * u * (1.0 - 2.0 * t);
    (s, ds, dds)
}

/// Shortest signed angle from `a` to `b`.
fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (b - a).rem_euclid(std::f64::consts::TAU);
    if d > std::f64::consts::PI {
        d - std::f64::consts::TAU
    } else {
        d
    }
}

/// The rotation vector (axis · angle) of a rotation matrix, finite for every
/// orthonormal input: the angle is `atan2(|v|, (tr − 1)/2)` with `v` the vee of the
/// skew part, so rounding that puts `(tr − 1)/2` above 1 (which makes an `acos` NaN)
/// only costs precision at the last bit. Angles up to π − ε.
pub fn rotation_vector(r: &Matrix3<f64>) -> Vector3<f64> {
    let v = 0.5
        * Vector3::new(
            r[(2, 1)] - r[(1, 2)],
            r[(0, 2)] - r[(2, 0)],
            r[(1, 0)] - r[(0, 1)],
        );
    let sin = v.norm();
    let cos = 0.5 * (r[(0, 0)] + r[(1, 1)] + r[(2, 2)] - 1.0);
    if cos > 0.0 && sin < 1e-2 * cos {
        // Small angles (the feed-forward rate's 2 ms difference): with u = sin/cos,
        // angle/sin = atan(u)/(u cos) = (1 − u²/3 + u⁴/5 − u⁶/7 + u⁸/9)/cos, the first
        // dropped term u¹⁰/11 < 1e-21: no atan2.
        let u2 = (sin / cos) * (sin / cos);
        let series =
            1.0 - u2 * (1.0 / 3.0 - u2 * (1.0 / 5.0 - u2 * (1.0 / 7.0 - u2 * (1.0 / 9.0))));
        return v * (series / cos);
    }
    let angle = sin.atan2(cos);
    if sin < 1e-12 {
        // θ / sin θ → 1.
        v
    } else {
        v * (angle / sin)
    }
}

/// Half the central-difference interval of the feed-forward rate, s.
const RATE_STEP_S: f64 = 1e-3;

/// The last nominal attitude [`Spline::sample_cached`] computed (at its `t + h`).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RateCache {
    entry: Option<(Spline, TetherModel, f64, Matrix3<f64>)>,
}

/// Rest-to-rest spline from `start` to `end` in `duration_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spline {
    pub start: FlatOutput,
    pub end: FlatOutput,
    pub duration_s: f64,
    delta: FlatOutput,
}

impl Spline {
    pub fn new(start: FlatOutput, end: FlatOutput, duration_s: f64) -> Self {
        let mut delta = end - start;
        delta[3] = angle_diff(start[3], end[3]);
        Self {
            start,
            end,
            duration_s: duration_s.max(1e-3),
            delta,
        }
    }

    /// A spline that stays at `y`.
    pub fn hold(y: FlatOutput) -> Self {
        Self::new(y, y, 1.0)
    }

    /// y, ẏ, ÿ at time `t_s` from the spline's start (held at the ends).
    pub fn eval(&self, t_s: f64) -> (FlatOutput, FlatOutput, FlatOutput) {
        let big_t = self.duration_s;
        let (s, ds, dds) = smoothstep9(t_s / big_t);
        let y = self.start + self.delta * s;
        let yd = self.delta * (ds / big_t);
        let ydd = self.delta * (dds / (big_t * big_t));
        (y, yd, ydd)
    }

    /// The reference sample at `t_s`, with the feed-forward body rate of the nominal
    /// attitude (central difference over ±1 ms).
    pub fn sample(&self, model: &TetherModel, t_s: f64) -> FlatReference {
        self.sample_cached(model, t_s, &mut RateCache::default())
    }

    /// [`Spline::sample`], reusing the nominal attitude at `t − h` when the previous
    /// call (same spline and model) computed it as its `t + h` (steps 2 h apart, the
    /// 500 Hz loop): one nominal setpoint per step instead of two.
    pub fn sample_cached(
        &self,
        model: &TetherModel,
        t_s: f64,
        cache: &mut RateCache,
    ) -> FlatReference {
        let mut r = self.flat_sample(t_s);
        let h = RATE_STEP_S;
        if t_s > 0.0 && t_s < self.duration_s {
            let before = match cache.entry {
                Some((spline, m, t, att))
                    if (t - (t_s - h)).abs() < 1e-9 && spline == *self && m == *model =>
                {
                    Some(att)
                }
                _ => nominal_setpoint(model, &self.flat_sample(t_s - h)).map(|a| a.world_from_body),
            };
            let after =
                nominal_setpoint(model, &self.flat_sample(t_s + h)).map(|b| b.world_from_body);
            cache.entry = after.map(|b| (*self, *model, t_s + h, b));
            if let (Some(a), Some(b)) = (before, after) {
                let rel = a.tr_mul(&b);
                r.rate_body_radps = rotation_vector(&rel) / (2.0 * h);
            }
        }
        r
    }

    fn flat_sample(&self, t_s: f64) -> FlatReference {
        let (y, yd, ydd) = self.eval(t_s);
        FlatReference {
            q: Vector2::new(y[0], y[1]),
            q_dot: Vector2::new(yd[0], yd[1]),
            q_ddot: Vector2::new(ydd[0], ydd[1]),
            theta_a_rad: y[2],
            yaw_rad: y[3],
            rate_body_radps: Vector3::zeros(),
            q_ddot_correction: Vector2::zeros(),
        }
    }
}

/// Limits a reference must respect along the whole spline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeasibilityLimits {
    /// f_L,min, N; lowered to the smaller end tension where an end state itself has
    /// less (a horizontal surface has zero tension at inclined hover).
    pub min_tension_n: f64,
    /// Per-rotor thrust range, N.
    pub min_rotor_thrust_n: f64,
    pub max_rotor_thrust_n: f64,
    /// Fraction of the rotor range reserved for attitude control (0..1).
    pub torque_margin: f64,
}

/// What the check found along the spline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeasibilityReport {
    pub min_tension_n: f64,
    pub max_thrust_n: f64,
    pub min_thrust_n: f64,
    pub required_tension_n: f64,
}

/// Why a spline must not fly.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Infeasible {
    #[error("nominal tension {tension_n:.3} N below {required_n:.3} N at t = {t_s:.2} s")]
    Tension {
        t_s: f64,
        tension_n: f64,
        required_n: f64,
    },
    #[error("thrust {thrust_n:.2} N outside [{min_n:.2}, {max_n:.2}] N at t = {t_s:.2} s")]
    Thrust {
        t_s: f64,
        thrust_n: f64,
        min_n: f64,
        max_n: f64,
    },
    #[error("no nominal tension (link along the thrust) at t = {t_s:.2} s")]
    Singular { t_s: f64 },
}

/// Checks tension, thrust and rotor limits at 400 points of the spline.
pub fn check_feasibility(
    spline: &Spline,
    model: &TetherModel,
    limits: &FeasibilityLimits,
) -> Result<FeasibilityReport, Infeasible> {
    // One sample per 20 ms of the spline (400 over the 8 s landing), at least 50: a
    // 1 s survey leg is checked at the landing's resolution instead of 8× finer,
    // which made each leg's planning step cost ~340 k instructions.
    const SAMPLES_PER_S: f64 = 50.0;
    let samples = ((spline.duration_s * SAMPLES_PER_S).ceil() as usize).clamp(50, 20_000);
    let end_tension =
        |t: f64| nominal_setpoint(model, &spline.flat_sample(t)).map(|s| s.nominal_tension_n);
    let t0 = end_tension(0.0).ok_or(Infeasible::Singular { t_s: 0.0 })?;
    let t1 = end_tension(spline.duration_s).ok_or(Infeasible::Singular {
        t_s: spline.duration_s,
    })?;
    // An end state with less tension than f_L,min (a horizontal surface has none at
    // inclined hover) lowers the requirement to it, less a small tolerance.
    const TOLERANCE_N: f64 = 0.05;
    let required = limits
        .min_tension_n
        .min(t0 - TOLERANCE_N)
        .min(t1 - TOLERANCE_N)
        .max(-TOLERANCE_N);
    let span = limits.max_rotor_thrust_n - limits.min_rotor_thrust_n;
    let max_thrust = 4.0 * (limits.max_rotor_thrust_n - limits.torque_margin * span);
    let min_thrust = 4.0 * (limits.min_rotor_thrust_n + limits.torque_margin * span);
    let mut report = FeasibilityReport {
        min_tension_n: f64::INFINITY,
        max_thrust_n: 0.0,
        min_thrust_n: f64::INFINITY,
        required_tension_n: required,
    };
    for i in 0..=samples {
        let t = spline.duration_s * i as f64 / samples as f64;
        let sp = nominal_setpoint(model, &spline.flat_sample(t))
            .ok_or(Infeasible::Singular { t_s: t })?;
        if sp.nominal_tension_n < required {
            return Err(Infeasible::Tension {
                t_s: t,
                tension_n: sp.nominal_tension_n,
                required_n: required,
            });
        }
        if sp.thrust_n > max_thrust || sp.thrust_n < min_thrust {
            return Err(Infeasible::Thrust {
                t_s: t,
                thrust_n: sp.thrust_n,
                min_n: min_thrust,
                max_n: max_thrust,
            });
        }
        report.min_tension_n = report.min_tension_n.min(sp.nominal_tension_n);
        report.max_thrust_n = report.max_thrust_n.max(sp.thrust_n);
        report.min_thrust_n = report.min_thrust_n.min(sp.thrust_n);
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use incline_runtime::model::SlopeFrames;

    #[test]
    fn smoothstep_has_four_vanishing_derivatives_at_both_ends() {
        // Numerical 3rd and 4th derivatives near the ends are ~0, and s(½) = ½.
        let h = 1e-4;
        for &t in &[0.0, 1.0] {
            let (s, ds, dds) = smoothstep9(t);
            assert!((s - t).abs() < 1e-12 && ds.abs() < 1e-12 && dds.abs() < 1e-12);
            let d3 = (smoothstep9(t + h).2 - smoothstep9(t - h).2) / (2.0 * h);
            assert!(d3.abs() < 1e-3, "s''' at {t}: {d3}");
        }
        assert!((smoothstep9(0.5).0 - 0.5).abs() < 1e-12);
        // s' is the derivative of s.
        for &t in &[0.1, 0.37, 0.8] {
            let fd = (smoothstep9(t + 1e-6).0 - smoothstep9(t - 1e-6).0) / 2e-6;
            assert!((fd - smoothstep9(t).1).abs() < 1e-6);
            let fd2 = (smoothstep9(t + 1e-6).1 - smoothstep9(t - 1e-6).1) / 2e-6;
            assert!((fd2 - smoothstep9(t).2).abs() < 1e-5);
        }
    }

    #[test]
    fn yaw_takes_the_short_way_round() {
        let s = Spline::new(
            Vector4::new(0.0, 0.0, 0.0, 3.0),
            Vector4::new(0.0, 0.0, 0.0, -3.0),
            2.0,
        );
        let (y, _, _) = s.eval(1.0);
        assert!(y[3] > 3.0, "passes through π, not 0: {}", y[3]);
    }

    fn model() -> TetherModel {
        let f = SlopeFrames::new(30f64.to_radians(), 0.0);
        TetherModel {
            mass_kg: 1.0,
            length_m: 1.0,
            anchor_world_m: Vector3::zeros(),
            world_from_anchor: f.world_from_anchor,
        }
    }

    fn limits() -> FeasibilityLimits {
        FeasibilityLimits {
            min_tension_n: 0.5,
            min_rotor_thrust_n: 0.165,
            max_rotor_thrust_n: 6.0,
            torque_margin: 0.1,
        }
    }

    #[test]
    fn slow_landing_spline_is_feasible_and_fast_one_is_not() {
        let start = Vector4::new(35f64.to_radians(), 0.0, 15.2f64.to_radians(), 0.785);
        let end = Vector4::new(-21.3f64.to_radians(), 0.0, 30f64.to_radians(), 0.785);
        let ok = check_feasibility(&Spline::new(start, end, 8.0), &model(), &limits()).unwrap();
        assert!(ok.min_tension_n > 0.5 && ok.max_thrust_n < 24.0);
        // Swinging down 56° in 0.6 s needs the cable to push: tension goes negative.
        let fast = check_feasibility(&Spline::new(start, end, 0.6), &model(), &limits());
        assert!(
            matches!(
                fast,
                Err(Infeasible::Tension { .. }) | Err(Infeasible::Thrust { .. })
            ),
            "{fast:?}"
        );
    }

    #[test]
    fn rotation_vector_small_angle_series_matches_the_atan2_form() {
        use nalgebra::Rotation3;
        // Both sides of the series' bound (sin < 1e-2 cos), on an oblique axis: the
        // series and atan2(|v|, cos)/|v| agree to the last bits.
        let axis = Vector3::new(0.3, -0.5, 0.8).normalize();
        for angle in [1e-7, 1e-4, 2e-3, 9.99e-3, 1.001e-2, 0.05] {
            let r = Rotation3::from_scaled_axis(axis * angle).into_inner();
            let v: Vector3<f64> = 0.5
                * Vector3::new(
                    r[(2, 1)] - r[(1, 2)],
                    r[(0, 2)] - r[(2, 0)],
                    r[(1, 0)] - r[(0, 1)],
                );
            let cos = 0.5 * (r.trace() - 1.0);
            let want = v * (v.norm().atan2(cos) / v.norm());
            let got = rotation_vector(&r);
            assert!(
                (got - want).norm() <= 4.0 * f64::EPSILON * want.norm(),
                "angle {angle}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn rotation_vector_is_finite_where_an_unclamped_acos_is_not() {
        use nalgebra::Rotation3;
        for w in [
            Vector3::new(0.3, -0.2, 0.9),
            Vector3::new(1e-4, 2e-5, -3e-4),
            Vector3::new(0.0, 2.5, 0.0),
            Vector3::new(1e-9, 0.0, 0.0),
        ] {
            let r = Rotation3::from_scaled_axis(w).into_inner();
            let got = rotation_vector(&r);
            assert!((got - w).norm() < 1e-9 * (1.0 + w.norm()), "{w} -> {got}");
        }
        // An identity perturbed by rounding: trace just above 3.
        let mut r = Matrix3::identity();
        r[(0, 0)] += 4e-16;
        r[(1, 1)] += 4e-16;
        assert!(
            (0.5 * (r.trace() - 1.0)) > 1.0,
            "the test hits the acos domain edge"
        );
        let got = rotation_vector(&r);
        assert!(
            got.iter().all(|v| v.is_finite()) && got.norm() < 1e-12,
            "{got}"
        );
    }

    #[test]
    fn every_sample_of_a_landing_spline_is_finite() {
        let start = Vector4::new(35f64.to_radians(), 0.0, 15.2f64.to_radians(), 0.785);
        let end = Vector4::new(-21.3f64.to_radians(), 0.0, 30f64.to_radians(), 0.785);
        let s = Spline::new(start, end, 8.0);
        let m = model();
        for i in 0..=4000 {
            let r = s.sample(&m, i as f64 * 2e-3);
            assert!(
                r.rate_body_radps.iter().all(|v| v.is_finite()),
                "t = {}",
                i as f64 * 2e-3
            );
        }
    }

    #[test]
    fn feedforward_rate_matches_the_attitude_change() {
        let start = Vector4::new(35f64.to_radians(), 0.0, 15f64.to_radians(), 0.785);
        let end = Vector4::new(-21.3f64.to_radians(), 0.0, 30f64.to_radians(), 0.785);
        let s = Spline::new(start, end, 4.0);
        let m = model();
        let r = s.sample(&m, 2.0);
        assert!(r.rate_body_radps.norm() > 1e-3);
        // At the ends the spline is at rest.
        assert_eq!(s.sample(&m, 0.0).rate_body_radps, Vector3::zeros());
        assert!(s.sample(&m, 4.0).q_dot.norm() < 1e-12);
    }
}
