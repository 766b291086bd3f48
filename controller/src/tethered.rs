//! Outer (translational) loop of the hierarchical controller (paper Sec. V-B, eq. 19).
//!
//! `q̈* = q̈_d + k_D (q̇_d − q̇) + k_P (q_d − q)`,
//! `f* = −m g z_W − f_L,n(y_d) d − m R_A (J_q q̈* + J̇_q q̇)` (this is f_R z_R),
//! `f_R = |f*|`, `z_R* = f*/|f*|`, and with the yaw ψ_d the full attitude R*.
//!
//! One addition to the paper: a radial PD `a_r d` on the link length. While the link
//! is taut its error is the cable's stretch (sub-millimetre) and the term vanishes;
//! when the link goes slack (zero nominal tension on a horizontal surface, or a
//! disturbance) it keeps the vehicle on the sphere instead of letting it drift.

use crate::kinematics::{nominal_tension_trig, LinkState, LinkTrig};
use incline_runtime::model::GRAVITY_MPS2;
use nalgebra::{Matrix3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Gains of the outer loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OuterGains {
    /// k_P on [φ, δ], 1/s² (> 0).
    pub kp: [f64; 2],
    /// k_D on [φ̇, δ̇], 1/s (> 0).
    pub kd: [f64; 2],
    /// Radial stiffness on the link length, 1/s² (>= 0).
    pub radial_kp: f64,
    /// Radial damping, 1/s (>= 0).
    pub radial_kd: f64,
    /// k_I on [φ, δ], 1/s³ (>= 0): removes the steady error a wrong mass or an
    /// unmodelled force leaves (an addition to the paper's PD).
    pub ki: [f64; 2],
    /// Largest integral correction of q̈*, rad/s² (anti-windup). The integral
    /// carries the weight a wrong mass leaves over, `(m/m̂ − 1)·g` along the link's
    /// tangent, `/l` in q̈, so 8 rad/s² on the 1 m tether holds a vehicle of at
    /// least 1.8× its believed mass (3, the earlier default, saturated when the
    /// belief was 0.60–0.63× the true mass and the landing aborted on its tracking
    /// error: 20 of 500 landings at Monte Carlo level 2, mass ±40 %).
    pub integral_limit: f64,
}

impl Default for OuterGains {
    fn default() -> Self {
        Self {
            kp: [16.0, 16.0],
            kd: [8.0, 8.0],
            radial_kp: 16.0,
            radial_kd: 8.0,
            ki: [8.0, 8.0],
            integral_limit: 8.0,
        }
    }
}

/// What the controller believes about the tethered system.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TetherModel {
    pub mass_kg: f64,
    pub length_m: f64,
    pub anchor_world_m: Vector3<f64>,
    pub world_from_anchor: Matrix3<f64>,
}

impl TetherModel {
    /// A vehicle of `mass_kg` on a tether of `length_m` from the anchor and anchor
    /// frame of a landing analysis (eq. 13).
    pub fn from_analysis(
        mass_kg: f64,
        length_m: f64,
        analysis: &crate::analysis::LandingAnalysis,
    ) -> Self {
        Self {
            mass_kg,
            length_m,
            anchor_world_m: analysis.anchor_world_m,
            world_from_anchor: analysis.frames.world_from_anchor,
        }
    }
}

/// One sample of the desired flat output y_d = [φ, δ, ϑ_A, ψ_R] and its derivatives.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FlatReference {
    pub q: Vector2<f64>,
    pub q_dot: Vector2<f64>,
    pub q_ddot: Vector2<f64>,
    pub theta_a_rad: f64,
    pub yaw_rad: f64,
    /// Feed-forward body rate of the nominal attitude, rad/s.
    pub rate_body_radps: Vector3<f64>,
    /// Added to q̈* by the caller: the integral action k_I ∫(q_d − q), rad/s².
    pub q_ddot_correction: Vector2<f64>,
}

/// Output of the outer loop: what the inner loop tracks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeSetpoint {
    /// Collective thrust f_R, N.
    pub thrust_n: f64,
    /// R*: desired world_from_body.
    pub world_from_body: Matrix3<f64>,
    /// Feed-forward body rate, rad/s.
    pub rate_body_radps: Vector3<f64>,
    /// f_L,n(y_d): nominal tension of the reference, N.
    pub nominal_tension_n: f64,
}

/// `yaw.sin_cos()`, remembered for the last yaw of this thread: a 500 Hz step asks
/// for the same yaw twice (the reference's nominal attitude and the setpoint), and a
/// landing holds one yaw throughout.
fn yaw_sin_cos(yaw_rad: f64) -> (f64, f64) {
    use std::cell::Cell;
    thread_local! {
        static LAST: Cell<(u64, f64, f64)> = const { Cell::new((0, 0.0, 1.0)) };
    }
    LAST.with(|last| {
        let (bits, s, c) = last.get();
        if bits == yaw_rad.to_bits() {
            (s, c)
        } else {
            let (s, c) = crate::kinematics::sin_cos(yaw_rad);
            last.set((yaw_rad.to_bits(), s, c));
            (s, c)
        }
    })
}

/// R* from a desired body z axis (z_R, opposite to thrust) and a yaw.
pub fn attitude_from_z_and_yaw(z_r: &Vector3<f64>, yaw_rad: f64) -> Matrix3<f64> {
    let (sy, cy) = yaw_sin_cos(yaw_rad);
    let x_c = Vector3::new(cy, sy, 0.0);
    let mut y = z_r.cross(&x_c);
    if y.norm() < 1e-9 {
        // z_R horizontal along the yaw heading: pick any y normal to z_R.
        y = z_r.cross(&Vector3::z());
    }
    let y = y.normalize();
    let x = y.cross(z_r);
    Matrix3::from_columns(&[x, y, *z_r])
}

/// Eq. 19. Returns None when the reference has no nominal tension (T singular) or
/// the demanded force vanishes.
pub fn outer_loop(
    model: &TetherModel,
    gains: &OuterGains,
    link: &LinkState,
    reference: &FlatReference,
) -> Option<AttitudeSetpoint> {
    let ref_trig = LinkTrig::new(&reference.q);
    outer_loop_trig(model, gains, link, &link.trig, reference, &ref_trig)
}

/// [`outer_loop`] with the trigonometry of the link's and the reference's q given.
fn outer_loop_trig(
    model: &TetherModel,
    gains: &OuterGains,
    link: &LinkState,
    link_trig: &LinkTrig,
    reference: &FlatReference,
    ref_trig: &LinkTrig,
) -> Option<AttitudeSetpoint> {
    let (f_ln, _) = nominal_tension_trig(
        ref_trig,
        &reference.q_dot,
        &reference.q_ddot,
        reference.theta_a_rad,
        model.mass_kg,
        model.length_m,
    )?;
    let e = reference.q - link.q;
    let e_dot = reference.q_dot - link.q_dot;
    let q_ddot_star = reference.q_ddot
        + Vector2::new(gains.kd[0] * e_dot.x, gains.kd[1] * e_dot.y)
        + Vector2::new(gains.kp[0] * e.x, gains.kp[1] * e.y)
        + reference.q_ddot_correction;
    let l = model.length_m;
    let acc_anchor =
        link_trig.jacobian(l) * q_ddot_star + link_trig.jacobian_dot_times_rate(&link.q_dot, l);
    let a_radial = gains.radial_kp * (l - link.radius_m) - gains.radial_kd * link.radius_rate_mps;
    let m = model.mass_kg;
    let d = link.dir_world;
    let f_star = -m * GRAVITY_MPS2 * Vector3::z()
        - f_ln * d
        - m * (model.world_from_anchor * acc_anchor + a_radial * d);
    let thrust = f_star.norm();
    if thrust.is_nan() || thrust <= 1e-6 {
        return None;
    }
    let z_r = f_star / thrust;
    Some(AttitudeSetpoint {
        thrust_n: thrust,
        world_from_body: attitude_from_z_and_yaw(&z_r, reference.yaw_rad),
        rate_body_radps: reference.rate_body_radps,
        nominal_tension_n: f_ln,
    })
}

/// The attitude and thrust the reference needs with zero tracking error.
pub fn nominal_setpoint(
    model: &TetherModel,
    reference: &FlatReference,
) -> Option<AttitudeSetpoint> {
    let l = model.length_m;
    let trig = LinkTrig::new(&reference.q);
    let dir = model.world_from_anchor * trig.dir_anchor();
    let link = LinkState {
        q: reference.q,
        q_dot: reference.q_dot,
        dir_world: dir,
        radius_m: l,
        radius_rate_mps: 0.0,
        trig,
    };
    outer_loop_trig(
        model,
        &OuterGains::default(),
        &link,
        &trig,
        reference,
        &trig,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::link_dir_world;
    use incline_runtime::model::{theta_a, SlopeFrames};

    #[test]
    fn at_rest_on_reference_thrust_balances_gravity_and_nominal_tension() {
        let frames = SlopeFrames::new(30f64.to_radians(), 0.0);
        let model = TetherModel {
            mass_kg: 1.0,
            length_m: 1.0,
            anchor_world_m: Vector3::zeros(),
            world_from_anchor: frames.world_from_anchor,
        };
        let reference = FlatReference {
            q: Vector2::new(-21.3f64.to_radians(), 0.0),
            theta_a_rad: 30f64.to_radians(),
            yaw_rad: 0.7,
            ..Default::default()
        };
        let sp = nominal_setpoint(&model, &reference).unwrap();
        // The achieved ϑ_A equals the reference's: the radial force sets the tilt.
        let z_r = sp.world_from_body.column(2).into_owned();
        assert!((theta_a(&frames.world_from_anchor, &z_r) - reference.theta_a_rad).abs() < 1e-9);
        // Force balance: −f_R z_R − m g z − f_L d = 0.
        let d = link_dir_world(&reference.q, &frames.world_from_anchor);
        let residual: Vector3<f64> =
            -sp.thrust_n * z_r - 9.81 * Vector3::<f64>::z() - sp.nominal_tension_n * d;
        assert!(residual.norm() < 1e-9);
        // R* is a rotation with the requested yaw of its x axis.
        let r = sp.world_from_body;
        assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn the_remembered_yaw_trig_is_always_the_asked_yaw_s() {
        let z = Vector3::new(0.2, -0.1, -1.0).normalize();
        for yaw in [0.0, 0.7, 0.7, -0.0, 2.5, 0.7, -3.0, -3.0, 0.0] {
            let r = attitude_from_z_and_yaw(&z, yaw);
            let x_c = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
            let y = z.cross(&x_c).normalize();
            let want = Matrix3::from_columns(&[y.cross(&z), y, z]);
            assert!((r - want).norm() < 1e-15, "yaw {yaw}");
        }
    }

    #[test]
    fn level_hover_attitude_is_the_spec_convention() {
        let r = attitude_from_z_and_yaw(&-Vector3::z(), 0.0);
        assert!((r - Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0))).norm() < 1e-12);
    }

    #[test]
    fn tracking_error_pushes_toward_the_reference() {
        let frames = SlopeFrames::new(0.0, 0.0);
        let model = TetherModel {
            mass_kg: 1.0,
            length_m: 1.0,
            anchor_world_m: Vector3::zeros(),
            world_from_anchor: frames.world_from_anchor,
        };
        let reference = FlatReference {
            q: Vector2::new(0.6, 0.0),
            theta_a_rad: 0.3,
            ..Default::default()
        };
        let behind = Vector2::new(0.5, 0.0);
        let dir = link_dir_world(&behind, &frames.world_from_anchor);
        let link = LinkState {
            q: behind,
            q_dot: Vector2::zeros(),
            dir_world: dir,
            radius_m: 1.0,
            radius_rate_mps: 0.0,
            trig: LinkTrig::new(&behind),
        };
        let sp = outer_loop(&model, &OuterGains::default(), &link, &reference).unwrap();
        let nominal = nominal_setpoint(&model, &reference).unwrap();
        // Thrust vector (−f_R z_R) gains a component along +∂p/∂φ.
        let thrust_vec = -sp.thrust_n * sp.world_from_body.column(2);
        let thrust_nom = -nominal.thrust_n * nominal.world_from_body.column(2);
        let tangent =
            frames.world_from_anchor * crate::kinematics::jacobian(&behind, 1.0).column(0);
        assert!((thrust_vec - thrust_nom).dot(&tangent) > 0.0);
    }
}
