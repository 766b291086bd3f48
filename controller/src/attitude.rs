//! Inner (attitude) loop on SO(3) (paper Sec. V-B, docs/design.md §4).
//!
//! `e_R = ½ vee(R*ᵀ R − Rᵀ R*)`, `e_ω = ω − Rᵀ R* ω_d`,
//! `ω̇* = −k_R e_R − k_ω e_ω − [ω]× Rᵀ R* ω_d`, `τ = ω × J ω + J ω̇*`.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// Gains of the inner loop; it must be clearly faster than the outer loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AttitudeGains {
    /// k_R per body axis, 1/s² (> 0).
    pub kr: [f64; 3],
    /// k_ω per body axis, 1/s (> 0).
    pub kw: [f64; 3],
}

impl Default for AttitudeGains {
    fn default() -> Self {
        // 20 rad/s on roll/pitch (5× the outer loop), ζ ≈ 1.4. A believed inertia Ĵ
        // scales both gains by Ĵ/J, the bandwidth by √(Ĵ/J) and ζ by √(Ĵ/J): at
        // Ĵ = 0.4 J the earlier 15 rad/s, ζ = 1 (k_R 225, k_ω 30) rang at ζ 0.63 into
        // level-2 Monte Carlo touchdowns at 0.1–0.7 m/s; here ζ stays ≈ 0.87. k_ω/k_R,
        // the attitude offset a rate-bias error leaves, stays as before (0.14 s).
        Self {
            kr: [400.0, 400.0, 64.0],
            kw: [55.0, 55.0, 16.0],
        }
    }
}

/// vee of a skew-symmetric matrix.
pub fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(m[(2, 1)], m[(0, 2)], m[(1, 0)])
}

/// The attitude error e_R.
pub fn attitude_error(world_from_body: &Matrix3<f64>, desired: &Matrix3<f64>) -> Vector3<f64> {
    skew_half_vee(&desired.tr_mul(world_from_body))
}

/// ½ vee(E − Eᵀ): with E = R*ᵀ R, Rᵀ R* is Eᵀ, so one product gives the error.
fn skew_half_vee(e: &Matrix3<f64>) -> Vector3<f64> {
    0.5 * Vector3::new(
        e[(2, 1)] - e[(1, 2)],
        e[(0, 2)] - e[(2, 0)],
        e[(1, 0)] - e[(0, 1)],
    )
}

/// Body torque τ that tracks `desired` (world_from_body) with feed-forward rate `rate_desired`.
pub fn attitude_control(
    world_from_body: &Matrix3<f64>,
    rate_body_radps: &Vector3<f64>,
    desired: &Matrix3<f64>,
    rate_desired_radps: &Vector3<f64>,
    inertia: &Matrix3<f64>,
    gains: &AttitudeGains,
) -> Vector3<f64> {
    // E = R*ᵀ R; Rᵀ R* = Eᵀ carries the feed-forward rate into the body frame.
    let e = desired.tr_mul(world_from_body);
    let e_r = skew_half_vee(&e);
    let rate_ff = e.tr_mul(rate_desired_radps);
    let e_w = rate_body_radps - rate_ff;
    let kr = Vector3::from(gains.kr);
    let kw = Vector3::from(gains.kw);
    let acc = -kr.component_mul(&e_r) - kw.component_mul(&e_w) - rate_body_radps.cross(&rate_ff);
    rate_body_radps.cross(&(inertia * rate_body_radps)) + inertia * acc
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    fn integrate(
        r0: Matrix3<f64>,
        w0: Vector3<f64>,
        desired: Matrix3<f64>,
        seconds: f64,
    ) -> (Matrix3<f64>, Vector3<f64>) {
        let j = Matrix3::from_diagonal(&Vector3::new(0.015, 0.015, 0.025));
        let j_inv = j.try_inverse().unwrap();
        let g = AttitudeGains::default();
        let dt = 1e-4;
        let mut r = Rotation3::from_matrix(&r0);
        let mut w = w0;
        for _ in 0..(seconds / dt) as usize {
            let tau = attitude_control(r.matrix(), &w, &desired, &Vector3::zeros(), &j, &g);
            let w_dot = j_inv * ((j * w).cross(&w) + tau);
            w += w_dot * dt;
            r *= Rotation3::from_scaled_axis(w * dt);
        }
        (*r.matrix(), w)
    }

    #[test]
    fn zero_error_gives_zero_torque() {
        let r = Rotation3::from_euler_angles(0.1, -0.2, 0.3).into_inner();
        let j = Matrix3::from_diagonal(&Vector3::new(0.015, 0.015, 0.025));
        let tau = attitude_control(
            &r,
            &Vector3::zeros(),
            &r,
            &Vector3::zeros(),
            &j,
            &AttitudeGains::default(),
        );
        assert!(tau.norm() < 1e-15);
    }

    #[test]
    fn converges_from_a_grid_of_orientation_pairs() {
        // Pairs of orientations over a grid of axes and angles (with sign flips), up to
        // 150° apart: the geometric controller's almost-global domain.
        let axes = [
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.0, -1.0, 0.0),
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(1.0, 1.0, 0.0),
            Vector3::new(-1.0, 0.5, 0.7),
            Vector3::new(0.3, -0.9, -0.4),
        ];
        let bases = [
            Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)),
            Rotation3::from_euler_angles(0.5, -0.4, 2.0).into_inner(),
        ];
        for base in bases {
            for axis in axes {
                for angle in [-150f64, -60.0, -5.0, 5.0, 60.0, 150.0] {
                    let off =
                        Rotation3::from_axis_angle(&Unit::new_normalize(axis), angle.to_radians());
                    let r0 = base * off.matrix();
                    let (r, w) = integrate(r0, Vector3::new(0.5, -0.3, 0.2), base, 3.0);
                    let err = Rotation3::from_matrix(&(base.transpose() * r)).angle();
                    assert!(err < 1e-3, "axis {axis:?} angle {angle}: error {err} rad");
                    assert!(w.norm() < 1e-2);
                }
            }
        }
    }
}
