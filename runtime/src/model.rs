//! The physical model shared by the plant, the controller and the analysis: vehicle,
//! slope and tether parameters (docs/design.md §2) and the frames built from them (docs/design.md §1).
//!
//! Conventions: world z up, gravity `-g z_W`; body z points opposite to the thrust.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// Gravitational acceleration, m/s².
pub const GRAVITY_MPS2: f64 = 9.81;

/// Quadrotor parameters (× configuration, PX4 motor order).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleParams {
    /// Mass, kg (0.05..=50).
    pub mass_kg: f64,
    /// Principal moments of inertia about the body axes, kg m² (each > 0).
    pub inertia_kgm2: [f64; 3],
    /// Distance from the centre of mass to each rotor, m (> 0).
    pub arm_length_m: f64,
    /// Thrust coefficient k_f: f_i = k_f w_i², N/(rad/s)² (> 0).
    pub thrust_coeff: f64,
    /// Drag-to-thrust ratio k_m/k_f, m (>= 0): rotor drag torque = ratio × f_i.
    pub drag_ratio_m: f64,
    /// Maximum thrust of one rotor, N (> 0); sets w_max = sqrt(f_max/k_f).
    pub max_rotor_thrust_n: f64,
    /// Idle rotor speed while armed, rad/s (>= 0, below w_max).
    pub idle_speed_radps: f64,
    /// First-order rotor speed time constant τ_m, s (>= 0).
    pub motor_time_constant_s: f64,
    /// h_R: distance from the centre of mass to the landers plane, m (> 0).
    pub lander_height_m: f64,
    /// Half side a of the square of landers at body [±a, ±a, h_R], m (> 0).
    pub lander_half_span_m: f64,
    /// Where the tether attaches, body frame, m (zero: at the centre of mass).
    pub tether_attach_body_m: [f64; 3],
}

impl Default for VehicleParams {
    fn default() -> Self {
        Self {
            mass_kg: 1.0,
            inertia_kgm2: [0.015, 0.015, 0.025],
            arm_length_m: 0.23,
            thrust_coeff: 1.6465e-5,
            drag_ratio_m: 0.0154,
            max_rotor_thrust_n: 6.0,
            idle_speed_radps: 100.0,
            motor_time_constant_s: 0.02,
            lander_height_m: 0.20,
            lander_half_span_m: 0.18,
            tether_attach_body_m: [0.0; 3],
        }
    }
}

impl VehicleParams {
    /// Maximum rotor speed, rad/s.
    pub fn max_speed_radps(&self) -> f64 {
        (self.max_rotor_thrust_n / self.thrust_coeff).sqrt()
    }
    /// Thrust of one rotor at idle speed, N.
    pub fn idle_rotor_thrust_n(&self) -> f64 {
        self.thrust_coeff * self.idle_speed_radps * self.idle_speed_radps
    }
    pub fn inertia(&self) -> Matrix3<f64> {
        Matrix3::from_diagonal(&Vector3::from(self.inertia_kgm2))
    }
    /// Body positions of the four rotors, PX4 quad-× order: front-right, rear-left,
    /// front-left, rear-right (body x forward, y right, z down).
    pub fn rotor_positions_body_m(&self) -> [Vector3<f64>; 4] {
        let c = self.arm_length_m / std::f64::consts::SQRT_2;
        [
            Vector3::new(c, c, 0.0),
            Vector3::new(-c, -c, 0.0),
            Vector3::new(c, -c, 0.0),
            Vector3::new(-c, c, 0.0),
        ]
    }
    /// Sign of each rotor's drag torque about z_R (+1: counter-clockwise seen from
    /// above, whose reaction on the body is positive about the downward z_R).
    pub const ROTOR_SPIN: [f64; 4] = [1.0, 1.0, -1.0, -1.0];
    /// Body positions of the landers' feet.
    pub fn lander_positions_body_m(&self) -> [Vector3<f64>; 4] {
        let a = self.lander_half_span_m;
        let h = self.lander_height_m;
        [
            Vector3::new(a, a, h),
            Vector3::new(-a, a, h),
            Vector3::new(-a, -a, h),
            Vector3::new(a, -a, h),
        ]
    }
}

/// The landing surface near the landing point.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlopeParams {
    /// Tilt of the plane from horizontal, degrees (0..=75).
    pub tilt_deg: f64,
    /// Azimuth of the downhill direction about z_W, degrees (-360..=360).
    pub azimuth_deg: f64,
    /// Coulomb friction coefficient μ between landers and surface (>= 0).
    pub friction: f64,
    /// f̲_N: adhesive minimum normal force (Velcro), N (<= 0).
    pub adhesion_n: f64,
}

impl Default for SlopeParams {
    fn default() -> Self {
        Self {
            tilt_deg: 30.0,
            azimuth_deg: 0.0,
            friction: 0.5,
            adhesion_n: 0.0,
        }
    }
}

/// The passive tether.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TetherParams {
    /// Cable length l, m (> 0).
    pub length_m: f64,
    /// h_A: height of the anchor above the slope plane, m (|h_R − h_A| < l).
    pub anchor_height_m: f64,
}

impl Default for TetherParams {
    fn default() -> Self {
        Self {
            length_m: 1.0,
            anchor_height_m: 0.0487,
        }
    }
}

/// Slope frame F_S and anchor frame F_A (docs/design.md §1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SlopeFrames {
    /// [x_S y_S z_S]: slope to world. x_S points downhill, z_S = n_S.
    pub world_from_slope: Matrix3<f64>,
    /// [x_A y_A z_A]: anchor to world. z_A = z_W, y_A = y_S.
    pub world_from_anchor: Matrix3<f64>,
}

impl SlopeFrames {
    /// Frames of a plane with the given tilt and downhill azimuth (radians).
    pub fn new(tilt_rad: f64, azimuth_rad: f64) -> Self {
        let (st, ct) = tilt_rad.sin_cos();
        let (sa, ca) = azimuth_rad.sin_cos();
        let z_s = Vector3::new(st * ca, st * sa, ct);
        let z_w = Vector3::z();
        let cross = z_w.cross(&z_s);
        // Horizontal plane: F_S = F_W rotated by the azimuth, so "downhill" is still
        // defined (the limit of tilt → 0 from the given azimuth).
        let y_s = if cross.norm() > 1e-12 {
            cross.normalize()
        } else {
            Vector3::new(-sa, ca, 0.0)
        };
        let x_s = y_s.cross(&z_s);
        let world_from_slope = Matrix3::from_columns(&[x_s, y_s, z_s]);
        let y_a = y_s;
        let x_a = y_a.cross(&z_w).normalize();
        let world_from_anchor = Matrix3::from_columns(&[x_a, y_a, z_w]);
        Self {
            world_from_slope,
            world_from_anchor,
        }
    }
    pub fn from_params(slope: &SlopeParams) -> Self {
        Self::new(slope.tilt_deg.to_radians(), slope.azimuth_deg.to_radians())
    }
    pub fn x_s(&self) -> Vector3<f64> {
        self.world_from_slope.column(0).into()
    }
    pub fn y_s(&self) -> Vector3<f64> {
        self.world_from_slope.column(1).into()
    }
    pub fn z_s(&self) -> Vector3<f64> {
        self.world_from_slope.column(2).into()
    }
}

/// Link direction in F_A from elevation φ and azimuth δ:
/// `d_A = [cos δ cos φ, −sin δ, cos δ sin φ]`.
pub fn link_dir_anchor(phi: f64, delta: f64) -> Vector3<f64> {
    let (sp, cp) = phi.sin_cos();
    let (sd, cd) = delta.sin_cos();
    Vector3::new(cd * cp, -sd, cd * sp)
}

/// `y.atan2(x)` without libm on finite arguments that are not both zero (libm
/// otherwise): the ratio t = min/max of |x|, |y| in [0, 1] is reduced to
/// u = (t − c)/(1 + t c) with c = k/8 about the nearest eighth (|u| < 0.069), so
/// atan t = atan c + atan u with atan c from a two-part table and atan u from its
/// Taylor series through u¹³ (first dropped term u¹⁵/15 < 4e-18 |u|); then the octant.
/// Within a few ulps of libm's at about a third of its cost (tested).
pub fn fast_atan2(y: f64, x: f64) -> f64 {
    // atan(k/8), k = 0..=8, rounded to nearest (libm's values).
    const ATAN_EIGHTHS: [f64; 9] = [
        0.0,
        0.12435499454676144,
        0.24497866312686414,
        0.35877067027057225,
        0.4636476090008061,
        0.5585993153435624,
        0.6435011087932844,
        0.7188299996216245,
        std::f64::consts::FRAC_PI_4,
    ];
    // atan(k/8) − ATAN_EIGHTHS[k], to double precision (from a 60-digit series).
    const ATAN_EIGHTHS_LO: [f64; 9] = [
        0.0,
        -3.1253241424539383e-18,
        1.0698755618734451e-17,
        -2.4623815582638635e-17,
        2.2698777452961687e-17,
        -5.4556305485916264e-18,
        1.5834785051444286e-17,
        -2.1478388444456983e-17,
        3.061616997868383e-17,
    ];
    const PIO2_LO: f64 = 6.123233995736766e-17;
    const PI_LO: f64 = 1.2246467991473532e-16;
    let (ax, ay) = (x.abs(), y.abs());
    if !(ax.is_finite() && ay.is_finite()) || (ax == 0.0 && ay == 0.0) {
        return y.atan2(x);
    }
    let swap = ay > ax;
    let t = if swap { ax / ay } else { ay / ax };
    // The nearest eighth, the boundaries moved up by 0.05/8 so that atan t lies in
    // atan c's binade or above it (no cancellation between table and series):
    // round(8t − 0.05) by adding and removing 1.5 · 2^52; k is in the sum's low bits
    // (no saturating float-to-integer conversion).
    const SHIFT: f64 = 6755399441055744.0;
    let shifted = (8.0 * t - 0.05) + SHIFT;
    let k = ((shifted.to_bits() & 0xf) as usize).min(8);
    let c = (shifted - SHIFT) * 0.125;
    let u = (t - c) / (1.0 + t * c);
    let u2 = u * u;
    // The tail in Estrin's form (pairs of terms, then by u⁴ and u⁸): the same terms,
    // a dependency chain of 3 products instead of 6.
    let u4 = u2 * u2;
    let tail = (-1.0 / 3.0 + u2 * (1.0 / 5.0))
        + u4 * ((-1.0 / 7.0 + u2 * (1.0 / 9.0)) + u4 * (-1.0 / 11.0 + u2 * (1.0 / 13.0)));
    let series = u + u * u2 * tail;
    // atan t = hi + lo: the table's rounding error never cancels against the series.
    let (hi, lo) = (ATAN_EIGHTHS[k], ATAN_EIGHTHS_LO[k] + series);
    // The octant: t's angle r, π/2 − r, π/2 + r or π − r, the small parts added last.
    let angle = match (swap, x < 0.0) {
        (false, false) => hi + lo,
        (true, false) => (std::f64::consts::FRAC_PI_2 - hi) + (PIO2_LO - lo),
        (true, true) => (std::f64::consts::FRAC_PI_2 + hi) + (PIO2_LO + lo),
        (false, true) => (std::f64::consts::PI - hi) + (PI_LO - lo),
    };
    angle.copysign(y)
}

/// (φ, δ) of a unit link direction expressed in F_A.
pub fn link_angles(d_anchor: &Vector3<f64>) -> (f64, f64) {
    let phi = fast_atan2(d_anchor.z, d_anchor.x);
    // A direction's components are at most ~1: the plain root cannot overflow, and
    // costs one instruction where hypot's scaling costs ~30.
    let h = (d_anchor.x * d_anchor.x + d_anchor.z * d_anchor.z).sqrt();
    let y = -d_anchor.y;
    let delta = if y.abs() < 1e-2 * h {
        // δ near zero (the link near the anchor's xz plane, as on every landing):
        // atan(u) = u (1 − u²/3 + u⁴/5 − u⁶/7 + u⁸/9), first dropped term u¹¹/11
        // (relative < 1e-21), instead of atan2.
        let u = y / h;
        let u2 = u * u;
        u * (1.0 - u2 * (1.0 / 3.0 - u2 * (1.0 / 5.0 - u2 * (1.0 / 7.0 - u2 * (1.0 / 9.0)))))
    } else {
        fast_atan2(y, h)
    };
    (phi, delta)
}

/// ϑ_A of a body z axis (world frame): `−[sin ϑ, cos ϑ] = P_xz z_R / |P_xz z_R|`.
pub fn theta_a(world_from_anchor: &Matrix3<f64>, z_r_world: &Vector3<f64>) -> f64 {
    let x = world_from_anchor.column(0).dot(z_r_world);
    let z = world_from_anchor.column(2).dot(z_r_world);
    fast_atan2(-x, -z)
}

pub use crate::params::{check_positive, check_range, ParamError};

impl VehicleParams {
    pub fn validate(&self) -> Result<(), ParamError> {
        check_range("mass_kg", self.mass_kg, 0.05, 50.0)?;
        for (i, j) in self.inertia_kgm2.iter().enumerate() {
            check_positive(&format!("inertia_kgm2[{i}]"), *j)?;
        }
        check_range("arm_length_m", self.arm_length_m, 0.02, 2.0)?;
        check_positive("thrust_coeff", self.thrust_coeff)?;
        check_range("drag_ratio_m", self.drag_ratio_m, 1e-4, 1.0)?;
        check_positive("max_rotor_thrust_n", self.max_rotor_thrust_n)?;
        check_range(
            "idle_speed_radps",
            self.idle_speed_radps,
            0.0,
            self.max_speed_radps() * 0.5,
        )?;
        check_range(
            "motor_time_constant_s",
            self.motor_time_constant_s,
            0.0,
            0.5,
        )?;
        check_range("lander_height_m", self.lander_height_m, 0.01, 2.0)?;
        check_range("lander_half_span_m", self.lander_half_span_m, 0.01, 2.0)?;
        for (i, v) in self.tether_attach_body_m.iter().enumerate() {
            check_range(&format!("tether_attach_body_m[{i}]"), *v, -0.5, 0.5)?;
        }
        if 4.0 * self.max_rotor_thrust_n <= self.mass_kg * GRAVITY_MPS2 {
            return Err(ParamError::new(
                "max_rotor_thrust_n",
                "four rotors cannot lift the vehicle",
            ));
        }
        Ok(())
    }
}

impl SlopeParams {
    pub fn validate(&self) -> Result<(), ParamError> {
        check_range("tilt_deg", self.tilt_deg, 0.0, 75.0)?;
        check_range("azimuth_deg", self.azimuth_deg, -360.0, 360.0)?;
        check_range("friction", self.friction, 0.0, 5.0)?;
        check_range("adhesion_n", self.adhesion_n, -1e3, 0.0)
    }
}

impl TetherParams {
    pub fn validate(&self) -> Result<(), ParamError> {
        check_range("length_m", self.length_m, 0.1, 50.0)?;
        check_range(
            "anchor_height_m",
            self.anchor_height_m,
            -self.length_m,
            self.length_m,
        )
    }
}

#[cfg(test)]
mod link_angle_tests {
    use super::*;

    #[test]
    fn fast_atan2_is_libms_within_a_few_ulps() {
        let ulp = |v: f64| {
            let a = v.abs().max(f64::MIN_POSITIVE);
            f64::from_bits(a.to_bits() + 1) - a
        };
        let mut worst = 0.0f64;
        // Every octant and the reduction's boundaries: angles on a fine circle, at
        // radii from tiny to huge, and exact eighth ratios.
        let n = 400_000;
        for i in 0..n {
            let a =
                -std::f64::consts::PI + 2.0 * std::f64::consts::PI * (i as f64 + 0.37) / n as f64;
            for r in [1e-300, 0.7, 3.0, 1e200] {
                let (y, x) = (r * a.sin(), r * a.cos());
                let (got, want) = (fast_atan2(y, x), y.atan2(x));
                worst = worst.max((got - want).abs() / ulp(want));
            }
        }
        for k in 0..=64 {
            for (y, x) in [
                (k as f64, 64.0),
                (64.0, k as f64),
                (-(k as f64), -64.0),
                (k as f64 + 1e-9, 64.0),
            ] {
                let (got, want) = (fast_atan2(y, x), y.atan2(x));
                worst = worst.max((got - want).abs() / ulp(want));
            }
        }
        assert!(worst <= 2.0, "largest difference {worst} ulp");
        // Tiny ratios keep their relative precision; signed zeros, infinities, NaN.
        for (y, x) in [
            (1e-300, 1.0),
            (-3e-12, 2.0),
            (1.0, 1e-300),
            (5e-324, -1.0),
            (1.0, -0.0),
        ] {
            let (got, want) = (fast_atan2(y, x), y.atan2(x));
            assert!((got - want).abs() <= ulp(want), "{y}, {x}: {got} vs {want}");
        }
        for (y, x) in [
            (0.0, 0.0),
            (-0.0, -0.0),
            (0.0, -0.0),
            (-0.0, 1.0),
            (0.0, -1.0),
            (f64::INFINITY, 1.0),
            (1.0, f64::NEG_INFINITY),
            (f64::INFINITY, f64::INFINITY),
        ] {
            assert_eq!(fast_atan2(y, x).to_bits(), y.atan2(x).to_bits(), "{y}, {x}");
        }
        assert!(fast_atan2(f64::NAN, 1.0).is_nan() && fast_atan2(1.0, f64::NAN).is_nan());
    }

    #[test]
    fn link_angles_invert_the_direction_on_both_sides_of_the_small_delta_series() {
        for phi in [-2.9, -0.37, 0.0, 0.6, 1.4] {
            for delta in [0.0, 1e-8, -3e-4, 2e-3, -9.99e-3, 1.001e-2, 0.2, -1.2] {
                let d = link_dir_anchor(phi, delta);
                let (p, q) = link_angles(&d);
                let want = (-d.y).atan2((d.x * d.x + d.z * d.z).sqrt());
                assert!((p - phi).abs() < 1e-15, "φ {phi}: {p}");
                assert!(
                    (q - want).abs() <= 2.0 * f64::EPSILON * want.abs(),
                    "δ {delta}: {q} vs atan2 {want}"
                );
                assert!((q - delta).abs() < 1e-15, "δ {delta}: {q}");
            }
        }
    }
}
