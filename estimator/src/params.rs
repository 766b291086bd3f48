//! Typed, validated parameters of the estimator ([`EstimatorParams`]) and the tether
//! model it needs for the link outputs ([`TetherModel`]).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// Which estimator runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EstimatorMode {
    /// 15-state error-state Kalman filter fusing mocap and IMU (the default).
    #[default]
    Eskf,
    /// The paper's own estimator, for comparison: position and attitude straight from
    /// the mocap, velocity by filtered numerical differentiation of the mocap
    /// position, angular rate from the gyro.
    Differentiation,
}

/// Parameters of the estimator. Field names are the config keys (`estimator.<field>`);
/// unknown keys are errors, missing ones take the defaults (matched to docs/design.md §2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorParams {
    /// Which estimator runs (`eskf` or `differentiation`).
    pub mode: EstimatorMode,
    /// Gyro white-noise density assumed by the filter, rad/s/√Hz (> 0).
    pub gyro_noise_density_radps_rthz: f64,
    /// Accelerometer white-noise density, m/s²/√Hz (> 0).
    pub accel_noise_density_mps2_rthz: f64,
    /// Gyro bias random-walk density, rad/s²/√Hz (> 0).
    pub gyro_bias_walk_radps2_rthz: f64,
    /// Accelerometer bias random-walk density, m/s³/√Hz (> 0).
    pub accel_bias_walk_mps3_rthz: f64,
    /// Mocap position noise (1σ per axis), m (> 0).
    pub mocap_pos_noise_m: f64,
    /// Mocap attitude noise (1σ per axis), degrees (> 0).
    pub mocap_att_noise_deg: f64,
    /// Initial position uncertainty (1σ), m (> 0).
    pub init_pos_sigma_m: f64,
    /// Initial velocity uncertainty (1σ), m/s (> 0).
    pub init_vel_sigma_mps: f64,
    /// Initial attitude uncertainty (1σ), degrees (> 0).
    pub init_att_sigma_deg: f64,
    /// Initial gyro bias uncertainty (1σ), rad/s (> 0).
    pub init_gyro_bias_sigma_radps: f64,
    /// Initial accelerometer bias uncertainty (1σ), m/s² (> 0).
    pub init_accel_bias_sigma_mps2: f64,
    /// Chi-square gate on the 6-dof mocap innovation (> 0; 22.5 ≈ 99.9 %). Larger
    /// values gate less.
    pub gate_chi2: f64,
    /// Consecutive gated mocap frames after which the filter re-initializes from the
    /// mocap (>= 1): the filter, not the camera, is then presumed wrong.
    pub max_consecutive_gated: u32,
    /// Apply each mocap frame at its capture time and re-propagate (true), or at the
    /// newest IMU time as if it had no latency (false; for comparison only).
    pub latency_compensation: bool,
    /// Mocap absence after which the estimate is flagged `degraded`, s (> 0).
    pub mocap_timeout_s: f64,
    /// Longest IMU gap integrated in one step, s (> 0); longer gaps are clamped and counted.
    pub max_imu_dt_s: f64,
    /// Gyro range: samples beyond it are rejected as implausible, rad/s (> 0).
    pub max_gyro_radps: f64,
    /// Accelerometer range: samples beyond it are rejected, m/s² (> 0).
    pub max_accel_mps2: f64,
    /// Mocap volume: positions farther from the origin are rejected, m (> 0).
    pub max_position_m: f64,
    /// Rotor speeds above this are rejected, rad/s (> 0).
    pub max_rotor_speed_radps: f64,
    /// The link turns taut when the anchor distance exceeds `l − taut_on_margin_m`, m (>= 0).
    pub taut_on_margin_m: f64,
    /// The link turns slack when the distance falls below `l − taut_off_margin_m`, m
    /// (>= taut_on_margin_m).
    pub taut_off_margin_m: f64,
    /// Time constant of the first-order low-pass on the tension estimate, s (>= 0).
    pub tension_time_constant_s: f64,
    /// Time constant of the low-pass on the differentiated velocity
    /// (`differentiation` mode), s (>= 0).
    pub diff_velocity_time_constant_s: f64,
    /// Rotor speed time constant τ_m applied to the commanded speeds before the thrust
    /// `f_R = k_f Σ w_i²` enters the tension estimate, s (>= 0; 0: use the command).
    pub motor_time_constant_s: f64,
    /// The tension estimate is flagged invalid while the force that thrust, gravity
    /// and the tension do not explain (across the link, low-passed) exceeds this:
    /// contact with the ground, N (> 0).
    pub tension_max_unexplained_force_n: f64,
}

impl Default for EstimatorParams {
    fn default() -> Self {
        Self {
            mode: EstimatorMode::Eskf,
            gyro_noise_density_radps_rthz: 3.4e-4,
            accel_noise_density_mps2_rthz: 4e-3,
            gyro_bias_walk_radps2_rthz: 3.9e-5,
            accel_bias_walk_mps3_rthz: 6e-3,
            mocap_pos_noise_m: 0.5e-3,
            mocap_att_noise_deg: 0.1,
            init_pos_sigma_m: 0.01,
            init_vel_sigma_mps: 1.0,
            init_att_sigma_deg: 2.0,
            init_gyro_bias_sigma_radps: 0.02,
            init_accel_bias_sigma_mps2: 0.3,
            gate_chi2: 22.5,
            max_consecutive_gated: 12,
            latency_compensation: true,
            mocap_timeout_s: 0.1,
            max_imu_dt_s: 0.05,
            max_gyro_radps: 35.0,
            max_accel_mps2: 160.0,
            max_position_m: 1.0e3,
            max_rotor_speed_radps: 5.0e3,
            taut_on_margin_m: 0.005,
            taut_off_margin_m: 0.015,
            tension_time_constant_s: 0.02,
            diff_velocity_time_constant_s: 0.025,
            motor_time_constant_s: 0.02,
            tension_max_unexplained_force_n: 3.0,
        }
    }
}

/// An invalid parameter: `key` is the field name (config key under `estimator.`);
/// the workspace's one `{key, reason}` type.
pub use incline_runtime::ParamError as ParamsError;

fn positive(v: f64, key: &'static str) -> Result<(), ParamsError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ParamsError::new(key, format!("{v} must be finite and > 0")))
    }
}

fn non_negative(v: f64, key: &'static str) -> Result<(), ParamsError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(ParamsError::new(
            key,
            format!("{v} must be finite and >= 0"),
        ))
    }
}

impl EstimatorParams {
    /// Checks every field; the error names the first offending one.
    pub fn validate(&self) -> Result<(), ParamsError> {
        positive(
            self.gyro_noise_density_radps_rthz,
            "gyro_noise_density_radps_rthz",
        )?;
        positive(
            self.accel_noise_density_mps2_rthz,
            "accel_noise_density_mps2_rthz",
        )?;
        positive(
            self.gyro_bias_walk_radps2_rthz,
            "gyro_bias_walk_radps2_rthz",
        )?;
        positive(self.accel_bias_walk_mps3_rthz, "accel_bias_walk_mps3_rthz")?;
        positive(self.mocap_pos_noise_m, "mocap_pos_noise_m")?;
        positive(self.mocap_att_noise_deg, "mocap_att_noise_deg")?;
        positive(self.init_pos_sigma_m, "init_pos_sigma_m")?;
        positive(self.init_vel_sigma_mps, "init_vel_sigma_mps")?;
        positive(self.init_att_sigma_deg, "init_att_sigma_deg")?;
        positive(
            self.init_gyro_bias_sigma_radps,
            "init_gyro_bias_sigma_radps",
        )?;
        positive(
            self.init_accel_bias_sigma_mps2,
            "init_accel_bias_sigma_mps2",
        )?;
        positive(self.gate_chi2, "gate_chi2")?;
        if self.max_consecutive_gated == 0 {
            return Err(ParamsError::new("max_consecutive_gated", "must be >= 1"));
        }
        positive(self.mocap_timeout_s, "mocap_timeout_s")?;
        positive(self.max_imu_dt_s, "max_imu_dt_s")?;
        positive(self.max_gyro_radps, "max_gyro_radps")?;
        positive(self.max_accel_mps2, "max_accel_mps2")?;
        positive(self.max_position_m, "max_position_m")?;
        positive(self.max_rotor_speed_radps, "max_rotor_speed_radps")?;
        non_negative(self.taut_on_margin_m, "taut_on_margin_m")?;
        non_negative(self.taut_off_margin_m, "taut_off_margin_m")?;
        if self.taut_off_margin_m < self.taut_on_margin_m {
            return Err(ParamsError::new(
                "taut_off_margin_m",
                format!(
                    "{} must be >= taut_on_margin_m ({}) for hysteresis",
                    self.taut_off_margin_m, self.taut_on_margin_m
                ),
            ));
        }
        non_negative(self.tension_time_constant_s, "tension_time_constant_s")?;
        non_negative(
            self.diff_velocity_time_constant_s,
            "diff_velocity_time_constant_s",
        )?;
        non_negative(self.motor_time_constant_s, "motor_time_constant_s")?;
        positive(
            self.tension_max_unexplained_force_n,
            "tension_max_unexplained_force_n",
        )?;
        Ok(())
    }
}

/// What the estimator knows about the tether and the vehicle for the link outputs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TetherModel {
    /// Anchor position p_A, world, m.
    pub anchor_world_m: Vector3<f64>,
    /// R_A = [x_A y_A z_A], anchor to world
    /// (`incline_runtime::model::SlopeFrames::world_from_anchor`).
    pub world_from_anchor: Matrix3<f64>,
    /// Cable length l, m (> 0).
    pub length_m: f64,
    /// Vehicle mass m, kg (> 0).
    pub mass_kg: f64,
    /// Rotor thrust coefficient k_f: f_i = k_f w_i², N/(rad/s)² (> 0).
    pub thrust_coeff: f64,
}

impl TetherModel {
    /// Checks the model; the error names the offending field.
    pub fn validate(&self) -> Result<(), ParamsError> {
        if !self.anchor_world_m.iter().all(|x| x.is_finite()) {
            return Err(ParamsError::new("anchor_world_m", "must be finite"));
        }
        let r = &self.world_from_anchor;
        if !r.iter().all(|x| x.is_finite())
            || (r.transpose() * r - Matrix3::identity()).norm() > 1e-6
        {
            return Err(ParamsError::new(
                "world_from_anchor",
                "must be a rotation matrix",
            ));
        }
        positive(self.length_m, "length_m")?;
        positive(self.mass_kg, "mass_kg")?;
        positive(self.thrust_coeff, "thrust_coeff")?;
        Ok(())
    }
}
