//! Near-hovering geometric position controller for free flight (paper Sec. VI,
//! phases a–c: approach, hook, stretch), and rest-to-rest position references.
//!
//! `f* = −m g z_W − m (p̈_d + k_D (ṗ_d − ṗ) + k_P (p_d − p) + a_I)` (this is f_R z_R),
//! where `a_I = k_I ∫(p_d − p)`, kept by the caller, takes out what a mass error
//! would leave (a 10 % lighter belief sags a PD loop by 0.1 g / k_P = 11 cm),
//! with the tilt of f* limited; the attitude R* follows from z_R* and the yaw as in
//! the tethered outer loop, and the same SO(3) inner loop tracks it.

use crate::reference::smoothstep9;
use crate::tethered::{attitude_from_z_and_yaw, AttitudeSetpoint};
use incline_runtime::model::GRAVITY_MPS2;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Gains of the position loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PositionGains {
    /// k_P per world axis, 1/s² (> 0).
    pub kp: [f64; 3],
    /// k_D per world axis, 1/s (> 0).
    pub kd: [f64; 3],
    /// Largest tilt of the thrust from vertical, degrees (1..=60).
    pub max_tilt_deg: f64,
    /// k_I per world axis, 1/s³ (0: none; stable below k_P k_D).
    pub ki: [f64; 3],
    /// The integral term is clamped to this, m/s² per axis.
    pub max_integral_mps2: f64,
}

impl Default for PositionGains {
    fn default() -> Self {
        Self {
            kp: [6.0, 6.0, 9.0],
            kd: [4.5, 4.5, 6.0],
            max_tilt_deg: 30.0,
            ki: [3.0, 3.0, 6.0],
            max_integral_mps2: 3.0,
        }
    }
}

/// One sample of a position reference.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PositionReference {
    pub pos_world_m: Vector3<f64>,
    pub vel_world_mps: Vector3<f64>,
    pub acc_world_mps2: Vector3<f64>,
    pub yaw_rad: f64,
}

/// Rest-to-rest straight line between two points (9th-order smoothstep).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PositionSpline {
    pub start: Vector3<f64>,
    pub end: Vector3<f64>,
    pub duration_s: f64,
    pub yaw_rad: f64,
}

impl PositionSpline {
    /// A line flown at about `speed_mps` on average (at least `min_s`).
    pub fn at_speed(
        start: Vector3<f64>,
        end: Vector3<f64>,
        speed_mps: f64,
        min_s: f64,
        yaw_rad: f64,
    ) -> Self {
        let duration_s = ((end - start).norm() / speed_mps.max(1e-3)).max(min_s);
        Self {
            start,
            end,
            duration_s,
            yaw_rad,
        }
    }
    pub fn sample(&self, t_s: f64) -> PositionReference {
        let (s, ds, dds) = smoothstep9(t_s / self.duration_s);
        let delta = self.end - self.start;
        PositionReference {
            pos_world_m: self.start + delta * s,
            vel_world_mps: delta * (ds / self.duration_s),
            acc_world_mps2: delta * (dds / (self.duration_s * self.duration_s)),
            yaw_rad: self.yaw_rad,
        }
    }
}

/// The position loop: thrust and attitude for a free-flying vehicle.
pub fn position_control(
    mass_kg: f64,
    gains: &PositionGains,
    pos_world_m: &Vector3<f64>,
    vel_world_mps: &Vector3<f64>,
    reference: &PositionReference,
    integral_mps2: &Vector3<f64>,
) -> AttitudeSetpoint {
    let e = reference.pos_world_m - pos_world_m;
    let e_dot = reference.vel_world_mps - vel_world_mps;
    let kp = Vector3::from(gains.kp);
    let kd = Vector3::from(gains.kd);
    let mut acc =
        reference.acc_world_mps2 + kp.component_mul(&e) + kd.component_mul(&e_dot) + integral_mps2;
    // Never ask for less than a fifth of gravity upward, nor for more tilt than allowed.
    acc.z = acc.z.max(-0.8 * GRAVITY_MPS2);
    let vertical = acc.z + GRAVITY_MPS2;
    let horizontal = acc.xy().norm();
    let max_h = vertical * gains.max_tilt_deg.to_radians().tan();
    if horizontal > max_h {
        let scale = max_h / horizontal;
        acc.x *= scale;
        acc.y *= scale;
    }
    let f_star = -mass_kg * (GRAVITY_MPS2 * Vector3::z() + acc);
    let thrust = f_star.norm();
    AttitudeSetpoint {
        thrust_n: thrust,
        world_from_body: attitude_from_z_and_yaw(&(f_star / thrust), reference.yaw_rad),
        rate_body_radps: Vector3::zeros(),
        nominal_tension_n: 0.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hovering_on_the_reference_thrusts_m_g_straight_up() {
        let r = PositionReference {
            pos_world_m: Vector3::new(1.0, 2.0, 3.0),
            yaw_rad: 0.4,
            ..Default::default()
        };
        let sp = position_control(
            1.2,
            &PositionGains::default(),
            &r.pos_world_m,
            &Vector3::zeros(),
            &r,
            &Vector3::zeros(),
        );
        assert!((sp.thrust_n - 1.2 * GRAVITY_MPS2).abs() < 1e-12);
        assert!((sp.world_from_body.column(2) + Vector3::z()).norm() < 1e-12);
    }

    #[test]
    fn tilt_is_limited_for_large_errors() {
        let g = PositionGains::default();
        let r = PositionReference {
            pos_world_m: Vector3::new(50.0, 0.0, 0.0),
            ..Default::default()
        };
        let sp = position_control(
            1.0,
            &g,
            &Vector3::zeros(),
            &Vector3::zeros(),
            &r,
            &Vector3::zeros(),
        );
        let z = sp.world_from_body.column(2);
        let tilt = (-z.z).acos().to_degrees();
        assert!((tilt - g.max_tilt_deg).abs() < 1e-9, "tilt {tilt}");
        // Thrust points toward the target: −z_R has +x.
        assert!(-z.x > 0.0);
    }

    #[test]
    fn position_spline_is_rest_to_rest() {
        let s =
            PositionSpline::at_speed(Vector3::zeros(), Vector3::new(3.0, 4.0, 0.0), 1.0, 1.0, 0.0);
        assert!((s.duration_s - 5.0).abs() < 1e-12);
        assert_eq!(s.sample(0.0).vel_world_mps, Vector3::zeros());
        assert!((s.sample(5.0).pos_world_m - s.end).norm() < 1e-12);
        assert!(s.sample(5.0).vel_world_mps.norm() < 1e-12);
    }
}
