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
//!
//! [`VoltageCompensation`]: with a voltage-fed ESC the speed at a throttle scales
//! with the supply voltage (`incline_sim::battery`), so the map is right only at the
//! voltage it was identified at. The bridge scales the wanted speed by
//! `map_voltage_v / V` (V: the autopilot's last reported battery voltage) before the
//! map, so the speed achieved at V is the one asked for. PX4 does this itself only
//! for its own controllers (MC_BAT_SCALE_EN); actuator setpoints from a companion
//! pass through uncompensated, so the bridge must. No voltage, or one older than
//! `max_age_s`: no compensation (counted); a non-finite or out-of-range report is
//! dropped (counted); the scale is clamped.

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

/// Battery-voltage compensation of the throttle (config table
/// `bridge.battery_compensation`, and `bridge.dds.battery_compensation`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VoltageCompensation {
    /// Compensate (false: the map's throttle whatever the voltage).
    pub enabled: bool,
    /// Voltage at which the map's speeds hold, V (the ESC's calibration; the sim's
    /// `sim.battery.map_voltage_v`).
    pub map_voltage_v: f64,
    /// Reports outside [min, max] are dropped as implausible, V (defaults: a 4S
    /// pack, 2.5–4.5 V per cell).
    pub min_voltage_v: f64,
    pub max_voltage_v: f64,
    /// A report older than this gives no compensation, s (PX4 sends SYS_STATUS at
    /// 5 Hz on an onboard link: 1 s is five missed).
    pub max_age_s: f64,
    /// Clamp of the speed scale `map_voltage_v / V`.
    pub min_scale: f64,
    pub max_scale: f64,
}

impl Default for VoltageCompensation {
    fn default() -> Self {
        Self {
            enabled: true,
            map_voltage_v: 16.2,
            min_voltage_v: 10.0,
            max_voltage_v: 18.0,
            max_age_s: 1.0,
            min_scale: 0.9,
            max_scale: 1.25,
        }
    }
}

impl VoltageCompensation {
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let k = |s: &str| format!("{prefix}.{s}");
        crate::check_range(k("map_voltage_v"), self.map_voltage_v, 0.1, 100.0)?;
        crate::check_range(k("min_voltage_v"), self.min_voltage_v, 0.0, 100.0)?;
        crate::check_range(
            k("max_voltage_v"),
            self.max_voltage_v,
            self.min_voltage_v,
            100.0,
        )?;
        crate::check_range(k("max_age_s"), self.max_age_s, 0.01, 60.0)?;
        crate::check_range(k("min_scale"), self.min_scale, 0.5, 1.0)?;
        crate::check_range(k("max_scale"), self.max_scale, 1.0, 2.0)
    }
}

/// Counters of the compensation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct CompensationStats {
    /// Voltage reports taken.
    pub voltage_reports: u64,
    /// Reports dropped: non-finite, unknown (UINT16_MAX) or outside the range.
    pub voltage_rejected: u64,
    /// Setpoints sent compensated, and those of them whose scale was clamped.
    pub compensated_setpoints: u64,
    pub clamped_setpoints: u64,
    /// Setpoints sent without compensation while enabled: no voltage yet, or stale.
    pub uncompensated_no_voltage: u64,
    pub uncompensated_stale_voltage: u64,
}

/// The compensation's state: the last accepted voltage report.
#[derive(Clone, Debug)]
pub struct Compensator {
    p: VoltageCompensation,
    last: Option<(u64, f64)>,
    stats: CompensationStats,
}

impl Compensator {
    pub fn new(p: VoltageCompensation) -> Self {
        Self {
            p,
            last: None,
            stats: CompensationStats::default(),
        }
    }
    pub fn stats(&self) -> CompensationStats {
        self.stats
    }
    /// The last accepted report: (receive time ns, V).
    pub fn last_voltage(&self) -> Option<(u64, f64)> {
        self.last
    }

    /// A battery voltage reported at `t_ns`, V (dropped and counted unless finite
    /// and within the range).
    pub fn on_voltage(&mut self, t_ns: u64, volts: f64) {
        if volts.is_finite() && volts >= self.p.min_voltage_v && volts <= self.p.max_voltage_v {
            self.stats.voltage_reports += 1;
            self.last = Some((t_ns, volts));
        } else {
            self.stats.voltage_rejected += 1;
        }
    }

    /// The speed scale for a setpoint sent at `t_ns` (1 when off, without a voltage
    /// or with a stale one); counts the setpoint.
    pub fn scale(&mut self, t_ns: u64) -> f64 {
        if !self.p.enabled {
            return 1.0;
        }
        let Some((rx, v)) = self.last else {
            self.stats.uncompensated_no_voltage += 1;
            return 1.0;
        };
        if t_ns.saturating_sub(rx) > crate::s_to_ns(self.p.max_age_s) {
            self.stats.uncompensated_stale_voltage += 1;
            return 1.0;
        }
        let raw = self.p.map_voltage_v / v;
        let s = raw.clamp(self.p.min_scale, self.p.max_scale);
        self.stats.compensated_setpoints += 1;
        if s != raw {
            self.stats.clamped_setpoints += 1;
        }
        s
    }

    /// The map's throttles for the speeds, compensated for the voltage at `t_ns`.
    pub fn throttles(&mut self, map: &ThrottleMap, speeds_radps: &[f64; 4], t_ns: u64) -> [f32; 4] {
        let s = self.scale(t_ns);
        map.throttles(&speeds_radps.map(|w| w * s))
    }
}

/// The pack voltage of a SYS_STATUS `voltage_battery` (mV; UINT16_MAX: unknown), V.
pub fn sys_status_volts(voltage_battery_mv: u16) -> f64 {
    if voltage_battery_mv == u16::MAX {
        f64::NAN
    } else {
        f64::from(voltage_battery_mv) * 1e-3
    }
}

/// The pack voltage of BATTERY_STATUS `voltages` (mV per cell, UINT16_MAX: not
/// reported; with cells unknown cell 0 holds the pack), V: the sum of the cells
/// reported (NaN when none is).
pub fn battery_status_volts(cells_mv: &[u16]) -> f64 {
    let mut sum = 0.0;
    let mut any = false;
    for &c in cells_mv {
        if c != u16::MAX {
            sum += f64::from(c) * 1e-3;
            any = true;
        }
    }
    if any {
        sum
    } else {
        f64::NAN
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
    fn compensation_scales_by_the_fresh_voltage_and_counts_the_rest() {
        let m = ThrottleMap::default();
        let mut c = Compensator::new(VoltageCompensation::default());
        let w = [400.0; 4];
        // No voltage yet: the map's throttle.
        assert_eq!(c.throttles(&m, &w, 0), m.throttles(&w));
        assert_eq!(c.stats().uncompensated_no_voltage, 1);
        // Implausible reports are dropped.
        for v in [f64::NAN, f64::INFINITY, 0.0, 65.535, 9.0] {
            c.on_voltage(1, v);
        }
        assert_eq!(c.stats().voltage_rejected, 5);
        assert_eq!(c.last_voltage(), None);
        // 15.0 V: ask the map for 16.2/15 of the speed.
        c.on_voltage(10, 15.0);
        let t = c.throttles(&m, &w, 20);
        assert_eq!(t, m.throttles(&w.map(|x| x * 16.2 / 15.0)));
        assert_eq!(c.stats().compensated_setpoints, 1);
        // Stale after max_age_s.
        let late = 10 + 1_000_000_001;
        assert_eq!(c.throttles(&m, &w, late), m.throttles(&w));
        assert_eq!(c.stats().uncompensated_stale_voltage, 1);
        // Clamped: 10.5 V would ask 1.54×.
        c.on_voltage(late, 10.5);
        assert!((c.scale(late) - 1.25).abs() < 1e-12);
        assert_eq!(c.stats().clamped_setpoints, 1);
        // Off: always 1.
        let mut off = Compensator::new(VoltageCompensation {
            enabled: false,
            ..VoltageCompensation::default()
        });
        off.on_voltage(0, 14.0);
        assert_eq!(off.scale(1), 1.0);
    }

    #[test]
    fn mavlink_voltage_fields_decode() {
        assert!(sys_status_volts(u16::MAX).is_nan());
        assert!((sys_status_volts(15_321) - 15.321).abs() < 1e-12);
        let mut cells = [u16::MAX; 10];
        assert!(battery_status_volts(&cells).is_nan());
        cells[0] = 15_321;
        assert!((battery_status_volts(&cells) - 15.321).abs() < 1e-12);
        cells[..4].copy_from_slice(&[3900, 3910, 3920, 3930]);
        assert!((battery_status_volts(&cells) - 15.66).abs() < 1e-12);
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
