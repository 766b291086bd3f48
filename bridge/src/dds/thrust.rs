//! Rotor speed ↔ `ActuatorMotors.control`, matched to PX4's FunctionMotors.
//!
//! PX4 (≥ 1.14, `FunctionMotors::updateValues`) takes `control` c ∈ [0, 1] as relative
//! thrust and, with `f = THR_MDL_FAC` ∈ (0, 1], solves `c = f·u² + (1 − f)·u` for the
//! output u ∈ [0, 1] (`u = c` when f = 0); u is then mapped to [−1, 1] and on to the
//! ESC range (PWM_MIN..PWM_MAX, DShot 0..max), u = 0 being the armed idle output.
//! c < 0 or NaN gives NaN: the motor's disarmed value (stopped).
//!
//! So for a wanted speed w the bridge takes the ESC output u = `esc.throttle(w)`
//! (the [`ThrottleMap`] describes the ESC: u → w) and sends c = f·u² + (1 − f)·u;
//! PX4 inverts exactly that and outputs u. With the default f = 0 and the default
//! quadratic map, c is linear in thrust, as on the MAVLink path. Set `thr_mdl_fac`
//! to the vehicle's `THR_MDL_FAC` and `esc` to its speed curve.

use serde::{Deserialize, Serialize};

use crate::map::ThrottleMap;
use crate::{check_range, ParamError};

/// The speed-to-control model (config table `thrust` of the DDS bridge/stand-in).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ThrustModel {
    /// PX4 `THR_MDL_FAC`, [0, 1] (PX4's default 0).
    pub thr_mdl_fac: f64,
    /// ESC output u ∈ [0, 1] ↔ rotor speed.
    pub esc: ThrottleMap,
}

impl Default for ThrustModel {
    fn default() -> Self {
        Self {
            thr_mdl_fac: 0.0,
            esc: ThrottleMap::default(),
        }
    }
}

impl ThrustModel {
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        check_range(format!("{prefix}.thr_mdl_fac"), self.thr_mdl_fac, 0.0, 1.0)?;
        self.esc.validate(&format!("{prefix}.esc"))
    }

    /// `control` for a rotor speed, rad/s (non-finite: the ESC map's failsafe).
    pub fn control(&self, speed_radps: f64) -> f32 {
        let u = self.esc.throttle(speed_radps);
        let f = self.thr_mdl_fac;
        let c = f * u * u + (1.0 - f) * u;
        c.clamp(0.0, 1.0) as f32
    }

    /// PX4's FunctionMotors for one non-reversible motor: the ESC output u ∈ [0, 1],
    /// or `None` (NaN, stopped) for NaN or c < 0.
    pub fn px4_output(&self, control: f32) -> Option<f64> {
        let c = f64::from(control);
        if !c.is_finite() {
            return None;
        }
        let f = self.thr_mdl_fac;
        let eps = f64::from(f32::EPSILON);
        let u = if f > eps && c > eps {
            let b = 1.0 - f;
            -b / (2.0 * f) + (b * b / (4.0 * f * f) + c / f).sqrt()
        } else {
            c
        };
        if u < -eps {
            None
        } else {
            Some(u.clamp(0.0, 1.0))
        }
    }

    /// Rotor speed PX4 and the ESC produce for a `control`, rad/s (`None`: stopped).
    pub fn speed(&self, control: f32) -> Option<f64> {
        self.px4_output(control).map(|u| self.esc.speed(u))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::map::ThrottleCurve;

    #[test]
    fn px4_inverts_the_control_for_every_thrust_factor() {
        for f in [0.0, 0.3, 0.7, 1.0] {
            for curve in [ThrottleCurve::Linear, ThrottleCurve::Quadratic] {
                let m = ThrustModel {
                    thr_mdl_fac: f,
                    esc: ThrottleMap {
                        curve,
                        ..ThrottleMap::default()
                    },
                };
                let (lo, hi) = (m.esc.min_speed_radps, m.esc.max_speed_radps);
                let mut w = lo;
                while w <= hi {
                    let back = m.speed(m.control(w)).unwrap();
                    assert!((back - w).abs() < 1e-3 * hi, "f {f} {w} -> {back}");
                    w += 11.0;
                }
            }
        }
    }

    #[test]
    fn thrust_factor_one_with_a_speed_linear_esc_is_quadratic_in_speed() {
        let m = ThrustModel {
            thr_mdl_fac: 1.0,
            esc: ThrottleMap {
                curve: ThrottleCurve::Linear,
                min_speed_radps: 0.0,
                ..ThrottleMap::default()
            },
        };
        let w = 0.5 * m.esc.max_speed_radps;
        assert!((f64::from(m.control(w)) - 0.25).abs() < 1e-6);
    }

    #[test]
    fn nan_and_negative_controls_stop_the_motor() {
        let m = ThrustModel::default();
        assert_eq!(m.speed(f32::NAN), None);
        assert_eq!(m.speed(-0.5), None);
        assert_eq!(m.speed(0.0), Some(m.esc.min_speed_radps));
        assert!(m.control(f64::NAN).is_finite());
    }
}
