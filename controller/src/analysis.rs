//! Landing and takeoff conditions (paper Sec. III–IV, docs/design.md §3): the inclined-hovering
//! configuration d̃ (eq. 12), the anchor placement (eq. 13), the flat output y* at
//! touchdown, the tension and thrust of the inclined hover, the Cond.5 touchdown
//! thrust bound (eq. 15, 16) and whether the free-flight method could land there (eq. 7).

use incline_runtime::model::{
    link_angles, theta_a, SlopeFrames, SlopeParams, TetherParams, VehicleParams, GRAVITY_MPS2,
};
use nalgebra::Vector3;

/// Why no inclined-hovering landing exists for a configuration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AnalysisError {
    /// `k = (h_R − h_A)/l` must satisfy |k| < 1 (eq. 12).
    #[error("|h_R - h_A| / l = {0:.4} must be below 1: the landers plane cannot be reached on the tether")]
    LinkTooShort(f64),
}

/// Everything docs/design.md §3 derives for a vehicle, slope, tether and landing point.
#[derive(Debug, Clone, PartialEq)]
pub struct LandingAnalysis {
    pub frames: SlopeFrames,
    /// d̃: link direction at inclined hover, world frame (eq. 12).
    pub link_dir_world: Vector3<f64>,
    /// φ*, δ*, ϑ_A*, rad.
    pub phi_rad: f64,
    pub delta_rad: f64,
    pub theta_a_rad: f64,
    /// p̃_A: where the anchor must be for the chosen landing point (eq. 13), m.
    pub anchor_world_m: Vector3<f64>,
    /// p*_L, m.
    pub landing_point_world_m: Vector3<f64>,
    /// CoM at touchdown, p*_L + h_R z_S, m.
    pub touchdown_pos_world_m: Vector3<f64>,
    /// Tether tension at inclined hover, N (zero on a horizontal surface).
    pub tension_n: f64,
    /// Thrust at inclined hover, N.
    pub thrust_n: f64,
    /// Cond.5 holds with a taut tether: (x_S·z_W)(x_S·d̃) < 0.
    pub tension_holds_after_touchdown: bool,
    /// Largest thrust allowed right after touchdown (eq. 15, or eq. 7 without tension), N.
    pub max_touchdown_thrust_n: f64,
    /// |y_S·d̃| f_L: friction the tether needs after touchdown (eq. 16), N; zero at d̃.
    pub friction_needed_n: f64,
    /// Free flight: Cond.5 needs x_S·z_W within the friction cone (tan t <= μ).
    pub free_flight_feasible: bool,
}

/// Analyze the landing of `vehicle` at `landing_point` on `slope` with `tether`.
pub fn analyze(
    vehicle: &VehicleParams,
    slope: &SlopeParams,
    tether: &TetherParams,
    landing_point_world_m: Vector3<f64>,
) -> Result<LandingAnalysis, AnalysisError> {
    let frames = SlopeFrames::from_params(slope);
    let (x_s, y_s, z_s) = (frames.x_s(), frames.y_s(), frames.z_s());
    let z_w = Vector3::z();
    let l = tether.length_m;
    let h_r = vehicle.lander_height_m;
    let k = (h_r - tether.anchor_height_m) / l;
    if k.abs() >= 1.0 {
        return Err(AnalysisError::LinkTooShort(k));
    }
    // eq. 12: the unique d with z_S·d = k whose slope-plane part points downhill.
    let d = (1.0 - k * k).sqrt() * x_s + k * z_s;
    // eq. 13: anchor for the chosen landing point.
    let touchdown_pos = landing_point_world_m + h_r * z_s;
    let anchor = touchdown_pos - l * d;
    let d_anchor = frames.world_from_anchor.transpose() * d;
    let (phi, delta) = link_angles(&d_anchor);
    let theta = theta_a(&frames.world_from_anchor, &(-z_s));

    let mg = vehicle.mass_kg * GRAVITY_MPS2;
    let xs_zw = x_s.dot(&z_w);
    let xs_d = x_s.dot(&d);
    let zs_zw = z_s.dot(&z_w);
    let zs_d = z_s.dot(&d);
    // Inclined hover: project eq. 4 with p̈ = 0 and z_R = −z_S on x_S and z_S.
    let tension = (-mg * xs_zw / xs_d).max(0.0);
    let thrust = mg * zs_zw + tension * zs_d;
    let tension_holds = xs_zw * xs_d < 0.0;
    let adhesion = slope.adhesion_n;
    let max_touchdown_thrust = if tension_holds {
        mg * zs_zw - mg * xs_zw * zs_d / xs_d - adhesion
    } else {
        mg * zs_zw - adhesion
    };
    let friction_needed = (tension * y_s.dot(&d)).abs();
    let free_flight_feasible = xs_zw.abs() <= slope.friction * zs_zw + 1e-12;
    Ok(LandingAnalysis {
        frames,
        link_dir_world: d,
        phi_rad: phi,
        delta_rad: delta,
        theta_a_rad: theta,
        anchor_world_m: anchor,
        landing_point_world_m,
        touchdown_pos_world_m: touchdown_pos,
        tension_n: tension,
        thrust_n: thrust,
        tension_holds_after_touchdown: tension_holds,
        max_touchdown_thrust_n: max_touchdown_thrust,
        friction_needed_n: friction_needed,
        free_flight_feasible,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn defaults() -> LandingAnalysis {
        analyze(
            &VehicleParams::default(),
            &SlopeParams::default(),
            &TetherParams::default(),
            Vector3::zeros(),
        )
        .unwrap()
    }

    #[test]
    fn paper_experiment_values_are_reproduced() {
        let a = defaults();
        assert!(
            (a.phi_rad.to_degrees() - -21.3).abs() < 0.05,
            "phi {}",
            a.phi_rad.to_degrees()
        );
        assert!(a.delta_rad.to_degrees().abs() < 1e-9);
        assert!((a.theta_a_rad.to_degrees() - 30.0).abs() < 1e-9);
        assert!(
            (a.tension_n - 4.96).abs() < 0.005,
            "tension {}",
            a.tension_n
        );
        assert!((a.thrust_n - 9.25).abs() < 0.005, "thrust {}", a.thrust_n);
        assert!(a.tension_holds_after_touchdown);
        assert!(a.friction_needed_n < 1e-12);
    }

    #[test]
    fn touchdown_bound_equals_inclined_hover_thrust_without_adhesion() {
        // At d̃ the normal force vanishes exactly at the hover thrust.
        let a = defaults();
        assert!((a.max_touchdown_thrust_n - a.thrust_n).abs() < 1e-9);
    }

    #[test]
    fn free_flight_needs_friction_above_slope_tangent() {
        let v = VehicleParams::default();
        let t = TetherParams::default();
        let low = SlopeParams {
            friction: 0.3,
            ..SlopeParams::default()
        };
        let a = analyze(&v, &low, &t, Vector3::zeros()).unwrap();
        assert!(!a.free_flight_feasible, "tan 30° = 0.577 > μ = 0.3");
        assert!(a.tension_holds_after_touchdown, "the tether can");
        let high = SlopeParams {
            friction: 0.6,
            ..SlopeParams::default()
        };
        assert!(
            analyze(&v, &high, &t, Vector3::zeros())
                .unwrap()
                .free_flight_feasible
        );
    }

    #[test]
    fn anchor_is_one_cable_length_from_the_touchdown_centre_of_mass() {
        let p = Vector3::new(0.3, -0.2, 0.1);
        let slope = SlopeParams {
            tilt_deg: 45.0,
            azimuth_deg: 70.0,
            ..SlopeParams::default()
        };
        let a = analyze(
            &VehicleParams::default(),
            &slope,
            &TetherParams::default(),
            p,
        )
        .unwrap();
        let dist = (a.touchdown_pos_world_m - a.anchor_world_m).norm();
        assert!((dist - 1.0).abs() < 1e-12);
        // h_A is the anchor's height above the plane.
        let h_a = a.frames.z_s().dot(&(a.anchor_world_m - p));
        assert!((h_a - 0.0487).abs() < 1e-12);
    }

    #[test]
    fn too_short_a_link_is_an_error() {
        let t = TetherParams {
            length_m: 0.1,
            anchor_height_m: 0.0,
        };
        let r = analyze(
            &VehicleParams::default(),
            &SlopeParams::default(),
            &t,
            Vector3::zeros(),
        );
        assert!(matches!(r, Err(AnalysisError::LinkTooShort(_))));
    }
}
