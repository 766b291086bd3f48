//! Link quantities from the estimated state:
//! - [`link_state`]: elevation φ and azimuth δ of the link (docs/design.md §1) and
//!   their rates;
//! - [`TautDetector`]: taut/slack with hysteresis;
//! - [`tension_from_forces`]: the tension from the force balance of docs/design.md §2.

use crate::params::TetherModel;
use incline_runtime::model::fast_atan2;
use nalgebra::{Matrix3, Vector3};

/// Link angles and rates at one instant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinkState {
    /// [φ, δ]: elevation and azimuth of the link in F_A, rad.
    pub angles_rad: [f64; 2],
    /// [φ̇, δ̇], rad/s.
    pub rates_radps: [f64; 2],
    /// |p_R − p_A|, m.
    pub distance_m: f64,
    /// Unit link direction d = (p_R − p_A)/|p_R − p_A|, world.
    pub dir_world: Vector3<f64>,
}

/// φ, δ and their rates from the vehicle position and velocity; `None` at the anchor.
///
/// The rates project the velocity on the columns of `J_q = r [∂d_A/∂φ, ∂d_A/∂δ]`,
/// which are orthogonal with norms `r cos δ` and `r` (r = |p_R − p_A|, equal to the
/// cable length l when taut; using r keeps the rates the true derivatives of φ, δ
/// also while slack).
pub fn link_state(
    tether: &TetherModel,
    pos_world_m: &Vector3<f64>,
    vel_world_mps: &Vector3<f64>,
) -> Option<LinkState> {
    let rel = pos_world_m - tether.anchor_world_m;
    let r = rel.norm();
    if r.is_nan() || r <= 1e-9 {
        return None;
    }
    let dir_world = rel / r;
    let r_a: &Matrix3<f64> = &tether.world_from_anchor;
    let d_a = r_a.transpose() * dir_world;
    let v_a = r_a.transpose() * vel_world_mps;
    // d_A = [cos δ cos φ, −sin δ, cos δ sin φ]: the sines and cosines without trig,
    // and the angles of `link_angles` with `hypot` as a plain square root (d_A is a
    // unit vector: nothing to overflow).
    let cd = (d_a.x * d_a.x + d_a.z * d_a.z).sqrt();
    let (phi, delta) = (fast_atan2(d_a.z, d_a.x), fast_atan2(-d_a.y, cd));
    let sd = -d_a.y;
    let (sp, cp) = if cd > 1e-9 {
        (d_a.z / cd, d_a.x / cd)
    } else {
        phi.sin_cos()
    };
    // Unit columns of J_q (without the factors r cos δ and r).
    let e_phi = Vector3::new(-sp, 0.0, cp);
    let e_delta = Vector3::new(-sd * cp, -cd, -sd * sp);
    let phi_rate = e_phi.dot(&v_a) / (r * cd.abs().max(1e-6));
    let delta_rate = e_delta.dot(&v_a) / r;
    Some(LinkState {
        angles_rad: [phi, delta],
        rates_radps: [phi_rate, delta_rate],
        distance_m: r,
        dir_world,
    })
}

/// Instantaneous tension from the translational dynamics,
/// `f̂_L = −d·(m R (a_m − b_a) + f_R z_R)`, clamped at 0.
///
/// `specific_force_body_mps2` is the bias-corrected accelerometer reading; `thrust_n`
/// is `f_R = k_f Σ w_i²`.
pub fn tension_from_forces(
    tether: &TetherModel,
    dir_world: &Vector3<f64>,
    world_from_body: &Matrix3<f64>,
    specific_force_body_mps2: &Vector3<f64>,
    thrust_n: f64,
) -> f64 {
    let z_r = world_from_body.column(2).into_owned();
    let force = world_from_body * specific_force_body_mps2 * tether.mass_kg + z_r * thrust_n;
    (-dir_world.dot(&force)).max(0.0)
}

/// Taut/slack detector with hysteresis on the anchor distance.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TautDetector {
    taut: bool,
}

impl TautDetector {
    /// Taut when `distance > l − on_margin`, slack when `distance < l − off_margin`,
    /// unchanged in between. Returns the new state.
    pub fn update(
        &mut self,
        distance_m: f64,
        length_m: f64,
        on_margin_m: f64,
        off_margin_m: f64,
    ) -> bool {
        if distance_m > length_m - on_margin_m {
            self.taut = true;
        } else if distance_m < length_m - off_margin_m {
            self.taut = false;
        }
        self.taut
    }
    pub fn is_taut(&self) -> bool {
        self.taut
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use incline_runtime::model::{link_dir_anchor, SlopeFrames};

    fn tether() -> TetherModel {
        TetherModel {
            anchor_world_m: Vector3::new(0.2, -0.1, 0.3),
            world_from_anchor: SlopeFrames::new(0.5, 0.7).world_from_anchor,
            length_m: 1.0,
            mass_kg: 1.0,
            thrust_coeff: 1.6465e-5,
        }
    }

    #[test]
    fn angles_are_those_of_the_runtime_model() {
        let t = tether();
        for k in 0..50 {
            let a = k as f64;
            let pos = t.anchor_world_m
                + Vector3::new((0.7 * a).sin(), (1.3 * a).cos(), 0.2 + 0.1 * a.sin()) * 0.9;
            let l = link_state(&t, &pos, &Vector3::zeros()).expect("off the anchor");
            let d_a = t.world_from_anchor.transpose() * l.dir_world;
            let (phi, delta) = incline_runtime::model::link_angles(&d_a);
            assert!((l.angles_rad[0] - phi).abs() < 1e-15, "phi at {k}");
            assert!((l.angles_rad[1] - delta).abs() < 1e-15, "delta at {k}");
        }
    }

    #[test]
    fn link_angles_and_rates_match_finite_differences() {
        let t = tether();
        let (phi, delta, phi_rate, delta_rate) = (-0.4, 0.3, 0.7, -0.5);
        let pos = |time: f64| {
            t.anchor_world_m
                + t.world_from_anchor
                    * link_dir_anchor(phi + phi_rate * time, delta + delta_rate * time)
                    * t.length_m
        };
        let h = 1e-6;
        let vel = (pos(h) - pos(-h)) / (2.0 * h);
        let s = link_state(&t, &pos(0.0), &vel).unwrap();
        assert!((s.angles_rad[0] - phi).abs() < 1e-12 && (s.angles_rad[1] - delta).abs() < 1e-12);
        assert!(
            (s.rates_radps[0] - phi_rate).abs() < 1e-6,
            "{:?}",
            s.rates_radps
        );
        assert!(
            (s.rates_radps[1] - delta_rate).abs() < 1e-6,
            "{:?}",
            s.rates_radps
        );
        assert!((s.distance_m - 1.0).abs() < 1e-12);
    }

    #[test]
    fn taut_flag_has_hysteresis() {
        let mut d = TautDetector::default();
        assert!(!d.update(0.99, 1.0, 0.005, 0.015));
        assert!(d.update(0.996, 1.0, 0.005, 0.015));
        assert!(
            d.update(0.99, 1.0, 0.005, 0.015),
            "stays taut inside the band"
        );
        assert!(!d.update(0.984, 1.0, 0.005, 0.015));
        assert!(
            !d.update(0.99, 1.0, 0.005, 0.015),
            "stays slack inside the band"
        );
    }

    #[test]
    fn tension_is_zero_in_free_hover_and_never_negative() {
        let t = tether();
        let r = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
        // Free hover: thrust m g balances gravity; the accelerometer reads g up.
        let f_body = r.transpose() * Vector3::new(0.0, 0.0, 9.81);
        let d = Vector3::new(1.0, 0.0, 0.0);
        assert!(tension_from_forces(&t, &d, &r, &f_body, 9.81).abs() < 1e-12);
        // Pushing towards the anchor would need a negative tension: clamped.
        let d_up = Vector3::new(0.0, 0.0, -1.0);
        assert_eq!(tension_from_forces(&t, &d_up, &r, &f_body, 20.0), 0.0);
    }
}
