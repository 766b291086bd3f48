//! Speed-to-throttle map: the controller's propeller speeds (rad/s) become the
//! normalized [0, 1] actuator values of SET_ACTUATOR_CONTROL_TARGET, and the sim's
//! autopilot stand-in turns them back into speeds with the inverse.
//!
//! Two curves, both with throttle 0 = idle speed `w_min` (armed, spinning) and
//! throttle 1 = `w_max`:
//! - `linear`: `t = (w − w_min) / (w_max − w_min)`, i.e. linear in speed (an ESC with
//!   speed control, PX4 `THR_MDL_FAC = 0` on a speed-controlled ESC);
//! - `quadratic`: `t = (w² − w_min²) / (w_max² − w_min²)`, i.e. linear in thrust since
//!   `f = k_f w²` (with `w_min = 0` this is `(w / w_max)²`). This is the default: a
//!   pass-through mixer then maps throttle linearly to thrust.
//!
//! Speeds outside [w_min, w_max] are clamped; stopping the motors is done by
//! disarming, not by throttle. A non-finite input gives the configured failsafe.

use serde::{Deserialize, Serialize};

use crate::ParamError;

/// Shape of the speed-to-throttle curve.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ThrottleCurve {
    /// Throttle linear in rotor speed.
    Linear,
    /// Throttle linear in rotor thrust (quadratic in speed).
    Quadratic,
}

/// Parameters of the map (config table `map` inside the bridge and stand-in params).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ThrottleMap {
    /// Curve between the speed limits (`linear` or `quadratic`).
    pub curve: ThrottleCurve,
    /// Speed at throttle 0 (idle while armed), rad/s (>= 0, < `max_speed_radps`).
    pub min_speed_radps: f64,
    /// Speed at throttle 1, rad/s (> `min_speed_radps`).
    pub max_speed_radps: f64,
    /// Throttle output for a non-finite speed, [0, 1] (default 0: idle).
    pub failsafe_throttle: f64,
}

impl Default for ThrottleMap {
    fn default() -> Self {
        let v = incline_runtime::model::VehicleParams::default();
        Self {
            curve: ThrottleCurve::Quadratic,
            min_speed_radps: v.idle_speed_radps,
            max_speed_radps: v.max_speed_radps(),
            failsafe_throttle: 0.0,
        }
    }
}

impl ThrottleMap {
    /// The map for a vehicle's idle and maximum speeds.
    pub fn for_vehicle(
        vehicle: &incline_runtime::model::VehicleParams,
        curve: ThrottleCurve,
    ) -> Self {
        Self {
            curve,
            min_speed_radps: vehicle.idle_speed_radps,
            max_speed_radps: vehicle.max_speed_radps(),
            failsafe_throttle: 0.0,
        }
    }

    /// Checks the ranges; `prefix` is the dotted config path of this table.
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let key = |k: &str| format!("{prefix}.{k}");
        if !(self.min_speed_radps.is_finite() && self.min_speed_radps >= 0.0) {
            return Err(ParamError::new(
                key("min_speed_radps"),
                "must be finite and >= 0",
            ));
        }
        if !(self.max_speed_radps.is_finite() && self.max_speed_radps > self.min_speed_radps) {
            return Err(ParamError::new(
                key("max_speed_radps"),
                "must be finite and > min_speed_radps",
            ));
        }
        if !(0.0..=1.0).contains(&self.failsafe_throttle) {
            return Err(ParamError::new(
                key("failsafe_throttle"),
                "must be within [0, 1]",
            ));
        }
        Ok(())
    }

    /// Throttle in [0, 1] for a rotor speed in rad/s.
    pub fn throttle(&self, speed_radps: f64) -> f64 {
        if !speed_radps.is_finite() {
            return self.failsafe_throttle.clamp(0.0, 1.0);
        }
        let (lo, hi) = (self.min_speed_radps, self.max_speed_radps);
        let w = speed_radps.clamp(lo, hi);
        let t = match self.curve {
            ThrottleCurve::Linear => (w - lo) / (hi - lo),
            ThrottleCurve::Quadratic => (w * w - lo * lo) / (hi * hi - lo * lo),
        };
        if t.is_finite() {
            t.clamp(0.0, 1.0)
        } else {
            self.failsafe_throttle.clamp(0.0, 1.0)
        }
    }

    /// Rotor speed in rad/s for a throttle (clamped to [0, 1]; non-finite gives the
    /// speed of the failsafe throttle). Inverse of [`throttle`](Self::throttle) on
    /// [w_min, w_max].
    pub fn speed(&self, throttle: f64) -> f64 {
        let t = if throttle.is_finite() {
            throttle
        } else {
            self.failsafe_throttle
        };
        let t = t.clamp(0.0, 1.0);
        let (lo, hi) = (self.min_speed_radps, self.max_speed_radps);
        match self.curve {
            ThrottleCurve::Linear => lo + t * (hi - lo),
            ThrottleCurve::Quadratic => (lo * lo + t * (hi * hi - lo * lo)).sqrt(),
        }
    }

    /// [`throttle`](Self::throttle) of four rotors, as the f32 MAVLink carries.
    pub fn throttles(&self, speeds_radps: &[f64; 4]) -> [f32; 4] {
        speeds_radps.map(|w| self.throttle(w) as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn maps() -> [ThrottleMap; 2] {
        let lin = ThrottleMap {
            curve: ThrottleCurve::Linear,
            ..ThrottleMap::default()
        };
        [lin, ThrottleMap::default()]
    }

    #[test]
    fn limits_map_to_zero_and_one() {
        for m in maps() {
            assert_eq!(m.throttle(m.min_speed_radps), 0.0);
            assert!((m.throttle(m.max_speed_radps) - 1.0).abs() < 1e-12);
            assert_eq!(m.throttle(0.0), 0.0);
            assert_eq!(m.throttle(1e9), 1.0);
        }
    }

    #[test]
    fn inverse_recovers_speeds_in_range() {
        for m in maps() {
            let mut w = m.min_speed_radps;
            while w <= m.max_speed_radps {
                let back = m.speed(m.throttle(w));
                assert!((back - w).abs() < 1e-9 * m.max_speed_radps, "{w} -> {back}");
                w += 7.3;
            }
        }
    }

    #[test]
    fn quadratic_curve_is_linear_in_thrust() {
        let m = ThrottleMap {
            min_speed_radps: 0.0,
            ..ThrottleMap::default()
        };
        let w = 0.5 * m.max_speed_radps;
        assert!((m.throttle(w) - 0.25).abs() < 1e-12);
    }

    #[test]
    fn non_finite_inputs_give_the_failsafe() {
        for m in maps() {
            let m = ThrottleMap {
                failsafe_throttle: 0.3,
                ..m
            };
            for x in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                assert_eq!(m.throttle(x), 0.3);
                assert_eq!(m.speed(x), m.speed(0.3));
            }
        }
    }

    #[test]
    fn validate_names_the_key() {
        let m = ThrottleMap {
            max_speed_radps: 10.0,
            min_speed_radps: 20.0,
            ..ThrottleMap::default()
        };
        let e = m.validate("bridge.map").unwrap_err();
        assert_eq!(e.key, "bridge.map.max_speed_radps");
    }
}
