//! Control allocation for the quad-× layout (docs/design.md §4): `[f_R, τ] = A [f_1..f_4]`,
//! `w_i = sqrt(f_i / k_f)` clamped to [w_min, w_max]. On saturation thrust and
//! roll/pitch are kept and yaw is given up first, then roll/pitch, then thrust.

use incline_runtime::model::VehicleParams;
use nalgebra::{Matrix4, Vector3, Vector4};

/// The allocation of one wrench.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Allocation {
    pub rotor_thrust_n: [f64; 4],
    pub rotor_speed_radps: [f64; 4],
    /// Fraction of the yaw torque kept (1: all of it).
    pub yaw_kept: f64,
    /// Fraction of the roll/pitch torque kept.
    pub roll_pitch_kept: f64,
}

/// Precomputed allocation for one vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct Allocator {
    /// A: rotor thrusts → [f_R, τ_x, τ_y, τ_z].
    pub wrench_from_thrusts: Matrix4<f64>,
    thrusts_from_wrench: Matrix4<f64>,
    thrust_coeff: f64,
    min_thrust_n: f64,
    max_thrust_n: f64,
    min_speed_radps: f64,
    max_speed_radps: f64,
}

impl Allocator {
    pub fn new(vehicle: &VehicleParams) -> Self {
        let r = vehicle.rotor_positions_body_m();
        let mut a = Matrix4::zeros();
        for i in 0..4 {
            // Thrust −f z_R at r_i: torque r × (−f e_z) = f [−r_y, r_x, 0].
            a[(0, i)] = 1.0;
            a[(1, i)] = -r[i].y;
            a[(2, i)] = r[i].x;
            a[(3, i)] = VehicleParams::ROTOR_SPIN[i] * vehicle.drag_ratio_m;
        }
        let inv = a
            .try_inverse()
            .expect("quad-x allocation is invertible for arm > 0, drag ratio > 0");
        Self {
            wrench_from_thrusts: a,
            thrusts_from_wrench: inv,
            thrust_coeff: vehicle.thrust_coeff,
            min_thrust_n: vehicle.idle_rotor_thrust_n(),
            max_thrust_n: vehicle.max_rotor_thrust_n,
            min_speed_radps: vehicle.idle_speed_radps,
            max_speed_radps: vehicle.max_speed_radps(),
        }
    }

    /// Largest α in [0, 1] with `base + α delta` inside the rotor thrust limits.
    fn largest_fraction(&self, base: &Vector4<f64>, delta: &Vector4<f64>) -> f64 {
        let mut alpha: f64 = 1.0;
        for i in 0..4 {
            let d = delta[i];
            if d > 0.0 {
                alpha = alpha.min((self.max_thrust_n - base[i]) / d);
            } else if d < 0.0 {
                alpha = alpha.min((self.min_thrust_n - base[i]) / d);
            }
        }
        alpha.clamp(0.0, 1.0)
    }

    /// Rotor speeds for collective thrust `thrust_n` and body torque `torque_body_nm`.
    pub fn allocate(&self, thrust_n: f64, torque_body_nm: &Vector3<f64>) -> Allocation {
        let n = 4.0;
        let thrust = thrust_n.clamp(n * self.min_thrust_n, n * self.max_thrust_n);
        let inv = &self.thrusts_from_wrench;
        // The wrench's zero entries drop out: columns of the inverse, scaled.
        let collective: Vector4<f64> = inv.column(0) * thrust;
        let roll_pitch: Vector4<f64> =
            inv.column(1) * torque_body_nm.x + inv.column(2) * torque_body_nm.y;
        let yaw: Vector4<f64> = inv.column(3) * torque_body_nm.z;
        let rp_kept = self.largest_fraction(&collective, &roll_pitch);
        let with_rp = collective + rp_kept * roll_pitch;
        let yaw_kept = self.largest_fraction(&with_rp, &yaw);
        let f = with_rp + yaw_kept * yaw;
        let mut rotor_thrust_n = [0.0; 4];
        let mut rotor_speed_radps = [0.0; 4];
        for i in 0..4 {
            let fi = f[i].clamp(self.min_thrust_n, self.max_thrust_n);
            rotor_thrust_n[i] = fi;
            rotor_speed_radps[i] = (fi / self.thrust_coeff)
                .sqrt()
                .clamp(self.min_speed_radps, self.max_speed_radps);
        }
        Allocation {
            rotor_thrust_n,
            rotor_speed_radps,
            yaw_kept,
            roll_pitch_kept: rp_kept,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn allocation_matrix_matches_the_golden_quad_x() {
        // Golden matrix for arm 0.23 m (c = 0.23/√2), k_m/k_f = 0.0154 m, PX4 order
        // front-right, rear-left, front-left, rear-right; FRD body axes.
        let c = 0.23 / 2f64.sqrt();
        let km = 0.0154;
        #[rustfmt::skip]
        let golden = Matrix4::new(
            1.0, 1.0, 1.0, 1.0,
            -c, c, c, -c,
            c, -c, c, -c,
            km, km, -km, -km,
        );
        let a = Allocator::new(&VehicleParams::default());
        assert!(
            (a.wrench_from_thrusts - golden).norm() < 1e-15,
            "{}",
            a.wrench_from_thrusts
        );
    }

    #[test]
    fn unsaturated_wrench_is_reproduced_exactly() {
        let v = VehicleParams::default();
        let a = Allocator::new(&v);
        let tau = Vector3::new(0.05, -0.08, 0.01);
        let out = a.allocate(10.0, &tau);
        let w = a.wrench_from_thrusts * Vector4::from(out.rotor_thrust_n);
        assert!((w - Vector4::new(10.0, tau.x, tau.y, tau.z)).norm() < 1e-12);
        for (f, s) in out.rotor_thrust_n.iter().zip(out.rotor_speed_radps) {
            assert!((v.thrust_coeff * s * s - f).abs() < 1e-12);
        }
        assert_eq!(out.yaw_kept, 1.0);
    }

    #[test]
    fn saturation_gives_up_yaw_before_roll_pitch_and_thrust() {
        let v = VehicleParams::default();
        let a = Allocator::new(&v);
        // Near full thrust a big yaw demand cannot be met: yaw is cut, thrust and
        // roll/pitch survive.
        let tau = Vector3::new(0.1, 0.0, 0.2);
        let out = a.allocate(21.0, &tau);
        let w = a.wrench_from_thrusts * Vector4::from(out.rotor_thrust_n);
        assert!(out.yaw_kept < 1.0);
        assert!((w[0] - 21.0).abs() < 1e-9);
        assert!((w[1] - 0.1).abs() < 1e-9);
        assert!(out
            .rotor_speed_radps
            .iter()
            .all(|&s| s <= v.max_speed_radps() + 1e-9));
    }

    #[test]
    fn speeds_stay_within_limits_for_absurd_demands() {
        let v = VehicleParams::default();
        let a = Allocator::new(&v);
        for (t, tau) in [
            (1e6, Vector3::new(1e3, -1e3, 1e3)),
            (-5.0, Vector3::zeros()),
            (0.0, Vector3::new(-9.0, 9.0, 0.0)),
        ] {
            let out = a.allocate(t, &tau);
            for s in out.rotor_speed_radps {
                assert!(s >= v.idle_speed_radps - 1e-9 && s <= v.max_speed_radps() + 1e-9);
            }
        }
    }
}
