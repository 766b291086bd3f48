//! The flight battery behind a voltage-fed ESC: open-circuit voltage vs state of
//! charge, internal resistance, capacity, and the rotor speed that results.
//!
//! Model (a Thevenin cell without the RC branch):
//! - `V = E(SoC) − R·I`, `E` the pack's open-circuit voltage (cells × the per-cell
//!   curve [`LIPO_OCV_PER_CELL`]), `R` the pack's DC internal resistance (cells,
//!   tabs, leads, connector);
//! - `I = P_mech / (η·V) + I_avionics`, `P_mech = Σ k_m·ω_i³` the rotors' shaft power
//!   (drag torque `k_m ω²` times ω), `η` the motor×ESC efficiency;
//! - `dSoC/dt = −I / capacity` (coulomb counting).
//!
//! ESC: a voltage-fed ESC (PWM/DShot to a BLHeli-type ESC without speed governor,
//! which is what a PX4 quad flies) sets a duty cycle d from the throttle; the motor
//! settles where its back-EMF `ω/Kv` balances `d·V` less the winding drop, so at a
//! given throttle the speed is proportional to the supply voltage. The bridge's
//! throttle map (`incline_bridge::map::ThrottleMap`) is taken as identified at
//! `map_voltage_v`; at voltage V the speed is `map.speed(t) · V / map_voltage_v`
//! ([`Battery::loaded`] solves V and the speeds together: more speed draws more
//! current and sags V). The change of the winding drop with V is neglected (it
//! is a few % of a few %).
//!
//! Figures (assumptions, stated):
//! - the per-cell OCV curve is the resting-voltage chart LiPo vendors and the hobby
//!   literature publish (4.20 V full, 3.85 V at half, 3.27 V empty);
//! - 4S 1500 mAh, the pack of a 1 kg, 10-inch-class quad;
//! - R = 60 mΩ: 4 cells × 12 mΩ (DC IR of a 1500 mAh 75C cell, a few cycles old)
//!   plus 12 mΩ of leads, XT60 and ESC input;
//! - η = 0.70 (motor ≈ 0.8 × ESC ≈ 0.9 near hover), avionics 0.5 A;
//! - `map_voltage_v` = 16.2 V: PX4's `BAT_V_CHARGED` 4.05 V × 4, the voltage PX4's
//!   own thrust scaling (MC_BAT_SCALE_EN) takes the thrust curve to hold at;
//! - starting state of charge 0.7 (a landing a few minutes into the flight).
//!
//! At hover of the default vehicle (≈ 60 W shaft) this gives ≈ 6 A and ≈ 0.35 V of sag
//! on top of the 0.2 V/cell the pack has already lost: the speed at a given throttle
//! is ≈ 3.5 % below the map's, the thrust ≈ 7 %.

use incline_runtime::ParamError;
use serde::{Deserialize, Serialize};

/// Resting voltage of one LiPo cell at state of charge 0, 0.1, …, 1.0, V.
pub const LIPO_OCV_PER_CELL: [f64; 11] = [
    3.27, 3.61, 3.70, 3.75, 3.80, 3.85, 3.92, 3.99, 4.06, 4.13, 4.20,
];

/// Battery parameters (config table `sim.battery`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BatteryParams {
    /// Model the battery (false: the supply stays at `map_voltage_v`, no sag).
    pub enabled: bool,
    /// Cells in series (1..=14).
    pub cells: u32,
    /// Capacity, mAh (> 0).
    pub capacity_mah: f64,
    /// Pack DC internal resistance, Ω (>= 0).
    pub internal_resistance_ohm: f64,
    /// State of charge at the start, [0, 1].
    pub initial_soc: f64,
    /// Motor × ESC efficiency, (0, 1].
    pub drive_efficiency: f64,
    /// Current of everything else (autopilot, companion, receiver), A (>= 0).
    pub avionics_current_a: f64,
    /// Supply voltage at which the throttle map gives its speeds, V (> 0).
    pub map_voltage_v: f64,
    /// Rotor drag torque coefficient k_m: τ = k_m ω², N·m/(rad/s)² (>= 0); the
    /// vehicle's `drag_ratio_m × thrust_coeff` (the sim sets it from `vehicle`).
    pub rotor_torque_coeff: f64,
}

impl Default for BatteryParams {
    fn default() -> Self {
        let v = incline_runtime::model::VehicleParams::default();
        Self {
            enabled: true,
            cells: 4,
            capacity_mah: 1500.0,
            internal_resistance_ohm: 0.060,
            initial_soc: 0.7,
            drive_efficiency: 0.70,
            avionics_current_a: 0.5,
            map_voltage_v: 16.2,
            rotor_torque_coeff: v.drag_ratio_m * v.thrust_coeff,
        }
    }
}

impl BatteryParams {
    /// The parameters for a vehicle (its rotor torque coefficient).
    pub fn for_vehicle(self, vehicle: &incline_runtime::model::VehicleParams) -> Self {
        Self {
            rotor_torque_coeff: vehicle.drag_ratio_m * vehicle.thrust_coeff,
            ..self
        }
    }

    /// Checks the ranges; `prefix` is the dotted path of this table.
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let bad = |k: &str, reason: &str| Err(ParamError::new(format!("{prefix}.{k}"), reason));
        let pos = |x: f64| x.is_finite() && x > 0.0;
        let nonneg = |x: f64| x.is_finite() && x >= 0.0;
        if !(1..=14).contains(&self.cells) {
            return bad("cells", "must be within 1..=14");
        }
        if !pos(self.capacity_mah) {
            return bad("capacity_mah", "must be finite and > 0");
        }
        if !nonneg(self.internal_resistance_ohm) || self.internal_resistance_ohm > 10.0 {
            return bad("internal_resistance_ohm", "must be within [0, 10]");
        }
        if !(0.0..=1.0).contains(&self.initial_soc) {
            return bad("initial_soc", "must be within [0, 1]");
        }
        if !(pos(self.drive_efficiency) && self.drive_efficiency <= 1.0) {
            return bad("drive_efficiency", "must be within (0, 1]");
        }
        if !nonneg(self.avionics_current_a) {
            return bad("avionics_current_a", "must be finite and >= 0");
        }
        if !pos(self.map_voltage_v) {
            return bad("map_voltage_v", "must be finite and > 0");
        }
        if !nonneg(self.rotor_torque_coeff) {
            return bad("rotor_torque_coeff", "must be finite and >= 0");
        }
        Ok(())
    }
}

/// The battery's terminal state under a load.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BatteryReading {
    /// Terminal voltage under the load, V.
    pub voltage_v: f64,
    /// Current drawn, A.
    pub current_a: f64,
    /// Open-circuit voltage at the present state of charge, V.
    pub open_circuit_v: f64,
    /// State of charge, [0, 1].
    pub soc: f64,
    /// Rotor speed / the map's speed: `voltage_v / map_voltage_v` (1 when disabled).
    pub speed_scale: f64,
}

/// The battery: its state of charge and charge drawn.
#[derive(Clone, Debug, PartialEq)]
pub struct Battery {
    p: BatteryParams,
    soc: f64,
    consumed_mah: f64,
    /// The last [`Battery::advance_to`] instant, ns.
    last_ns: Option<u64>,
    /// Lowest and highest loaded voltage while the motors ran, mV (0: never ran).
    running_mv: (u64, u64),
}

impl Battery {
    pub fn new(p: BatteryParams) -> Self {
        Self {
            soc: p.initial_soc.clamp(0.0, 1.0),
            consumed_mah: 0.0,
            last_ns: None,
            running_mv: (0, 0),
            p,
        }
    }

    pub fn params(&self) -> &BatteryParams {
        &self.p
    }
    pub fn soc(&self) -> f64 {
        self.soc
    }
    /// Charge drawn since the start, mAh.
    pub fn consumed_mah(&self) -> f64 {
        self.consumed_mah
    }

    /// Open-circuit voltage of the pack at the present state of charge, V
    /// (the per-cell curve interpolated linearly).
    pub fn open_circuit_voltage(&self) -> f64 {
        ocv_per_cell(self.soc) * f64::from(self.p.cells)
    }

    /// The terminal state when the ESCs are asked for `map_speeds_radps` (the map's
    /// speeds at `map_voltage_v`; `None`: motors stopped): the voltage V and the
    /// speeds `map_speeds × V / map_voltage_v` solved together.
    pub fn loaded(&self, map_speeds_radps: Option<&[f64; 4]>) -> BatteryReading {
        let e = self.open_circuit_voltage();
        if !self.p.enabled {
            return BatteryReading {
                voltage_v: self.p.map_voltage_v,
                current_a: 0.0,
                open_circuit_v: e,
                soc: self.soc,
                speed_scale: 1.0,
            };
        }
        let vn = self.p.map_voltage_v;
        let r = self.p.internal_resistance_ohm;
        // Shaft power at the map's speeds; at V it is p0 (V/vn)³.
        let p0: f64 = map_speeds_radps.map_or(0.0, |w| {
            w.iter()
                .map(|&x| {
                    let x = if x.is_finite() { x.max(0.0) } else { 0.0 };
                    self.p.rotor_torque_coeff * x * x * x
                })
                .sum()
        });
        // V = E − R (I0 + c V²), c = p0 / (η vn³): R c V² + V − (E − R I0) = 0.
        let c = p0 / (self.p.drive_efficiency * vn * vn * vn);
        let e0 = (e - r * self.p.avionics_current_a).max(0.0);
        let disc = 1.0 + 4.0 * r * c * e0;
        let v = 2.0 * e0 / (1.0 + disc.sqrt());
        let current = self.p.avionics_current_a + c * v * v;
        BatteryReading {
            voltage_v: v,
            current_a: current,
            open_circuit_v: e,
            soc: self.soc,
            speed_scale: v / vn,
        }
    }

    /// Lowest and highest loaded voltage seen by [`Battery::advance_to`] while the
    /// motors ran, mV (0, 0: they never ran).
    pub fn running_voltage_mv(&self) -> (u64, u64) {
        self.running_mv
    }

    /// Moves the battery's clock to `t_ns`: the load in force since the previous call
    /// (`map_speeds_radps`, as for [`Battery::loaded`]) drew its current for the time
    /// between them, and its loaded voltage is counted in the running range while the
    /// motors turn. The first call only starts the clock.
    pub fn advance_to(&mut self, t_ns: u64, map_speeds_radps: Option<&[f64; 4]>) {
        if let Some(last) = self.last_ns {
            let b = self.loaded(map_speeds_radps);
            self.discharge(b.current_a, t_ns.saturating_sub(last) as f64 * 1e-9);
            if map_speeds_radps.is_some() {
                let mv = (b.voltage_v * 1000.0).round() as u64;
                let (lo, hi) = self.running_mv;
                self.running_mv = (if lo == 0 { mv } else { lo.min(mv) }, hi.max(mv));
            }
        }
        self.last_ns = Some(t_ns);
    }

    /// Draws `current_a` for `dt_s` (coulomb counting; the charge stops at empty).
    pub fn discharge(&mut self, current_a: f64, dt_s: f64) {
        if !(self.p.enabled && current_a.is_finite() && dt_s.is_finite()) || dt_s <= 0.0 {
            return;
        }
        let mah = current_a.max(0.0) * dt_s / 3.6;
        self.consumed_mah += mah;
        self.soc = (self.soc - mah / self.p.capacity_mah).clamp(0.0, 1.0);
    }
}

/// [`LIPO_OCV_PER_CELL`] at a state of charge (clamped to [0, 1]), V.
pub fn ocv_per_cell(soc: f64) -> f64 {
    let s = if soc.is_finite() {
        soc.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = s * 10.0;
    let i = (x.floor() as usize).min(9);
    let f = x - i as f64;
    LIPO_OCV_PER_CELL[i] + f * (LIPO_OCV_PER_CELL[i + 1] - LIPO_OCV_PER_CELL[i])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hover_speeds() -> [f64; 4] {
        let v = incline_runtime::model::VehicleParams::default();
        // Each rotor carries a quarter of the weight.
        [(v.mass_kg * 9.81 / 4.0 / v.thrust_coeff).sqrt(); 4]
    }

    #[test]
    fn the_clock_draws_the_load_in_force_and_keeps_the_running_voltage_range() {
        let p = BatteryParams::default().for_vehicle(&Default::default());
        let mut b = Battery::new(p);
        let w = hover_speeds();
        // The first call only starts the clock; stopped motors leave the range empty.
        b.advance_to(1_000_000_000, Some(&w));
        assert_eq!((b.consumed_mah(), b.running_voltage_mv()), (0.0, (0, 0)));
        b.advance_to(2_000_000_000, None);
        assert_eq!(b.running_voltage_mv(), (0, 0));
        let idle_mah = b.consumed_mah();
        assert!(idle_mah > 0.0, "the avionics draw while stopped");
        // One second at hover: its current's charge, its loaded voltage in the range.
        let hover = b.loaded(Some(&w));
        b.advance_to(3_000_000_000, Some(&w));
        let drawn = b.consumed_mah() - idle_mah;
        assert!((drawn - hover.current_a / 3.6).abs() < 1e-9, "{drawn} mAh");
        let mv = (hover.voltage_v * 1000.0).round() as u64;
        assert_eq!(b.running_voltage_mv(), (mv, mv));
    }

    #[test]
    fn defaults_validate_and_unknown_keys_are_refused() {
        BatteryParams::default().validate("sim.battery").unwrap();
        let bad = BatteryParams {
            initial_soc: 1.5,
            ..BatteryParams::default()
        };
        assert_eq!(
            bad.validate("sim.battery").unwrap_err().key,
            "sim.battery.initial_soc"
        );
    }

    #[test]
    fn open_circuit_voltage_follows_the_lipo_curve() {
        let mut p = BatteryParams {
            initial_soc: 1.0,
            ..BatteryParams::default()
        };
        assert!((Battery::new(p.clone()).open_circuit_voltage() - 16.8).abs() < 1e-9);
        p.initial_soc = 0.5;
        assert!((Battery::new(p.clone()).open_circuit_voltage() - 15.4).abs() < 1e-9);
        p.initial_soc = 0.0;
        assert!((Battery::new(p.clone()).open_circuit_voltage() - 13.08).abs() < 1e-9);
        p.initial_soc = 0.55;
        let mid = (3.85 + 3.92) / 2.0 * 4.0;
        assert!((Battery::new(p).open_circuit_voltage() - mid).abs() < 1e-9);
    }

    #[test]
    fn sag_grows_with_current_and_the_solution_is_consistent() {
        let b = Battery::new(BatteryParams::default());
        let p = b.params().clone();
        let e = b.open_circuit_voltage();
        let idle = b.loaded(None);
        assert!((idle.current_a - p.avionics_current_a).abs() < 1e-12);
        assert!((e - idle.voltage_v - p.internal_resistance_ohm * idle.current_a).abs() < 1e-9);
        let mut last = idle;
        for k in [0.6, 0.8, 1.0, 1.2, 1.4] {
            let w = hover_speeds().map(|x| x * k);
            let r = b.loaded(Some(&w));
            // Ohm's law at the terminals.
            assert!((e - r.voltage_v - p.internal_resistance_ohm * r.current_a).abs() < 1e-9);
            // The current is the drive's power at the speeds achieved.
            let achieved = w.map(|x| x * r.speed_scale);
            let shaft: f64 = achieved
                .iter()
                .map(|x| p.rotor_torque_coeff * x.powi(3))
                .sum();
            let want = shaft / (p.drive_efficiency * r.voltage_v) + p.avionics_current_a;
            assert!(
                (r.current_a - want).abs() < 1e-9,
                "{} vs {want}",
                r.current_a
            );
            assert!(r.current_a > last.current_a && r.voltage_v < last.voltage_v);
            last = r;
        }
        // Hover of the default vehicle: a few amps, a few tenths of a volt.
        let h = b.loaded(Some(&hover_speeds()));
        assert!((3.0..10.0).contains(&h.current_a), "{}", h.current_a);
        let sag = e - h.voltage_v;
        assert!((0.15..0.6).contains(&sag), "{sag}");
        assert!(
            h.speed_scale < 0.98 && h.speed_scale > 0.9,
            "{}",
            h.speed_scale
        );
    }

    #[test]
    fn discharge_lowers_the_voltage_at_the_same_load() {
        let mut b = Battery::new(BatteryParams::default());
        let w = hover_speeds();
        let before = b.loaded(Some(&w));
        // Ten minutes of hover, in 1 s steps.
        for _ in 0..600 {
            let r = b.loaded(Some(&w));
            b.discharge(r.current_a, 1.0);
        }
        let after = b.loaded(Some(&w));
        assert!(b.consumed_mah() > 500.0 && b.consumed_mah() < 1500.0);
        assert!(after.soc < before.soc - 0.3);
        assert!(after.voltage_v < before.voltage_v - 0.3);
        assert!(after.speed_scale < before.speed_scale);
    }

    #[test]
    fn disabled_battery_is_an_ideal_supply() {
        let b = Battery::new(BatteryParams {
            enabled: false,
            ..BatteryParams::default()
        });
        let r = b.loaded(Some(&hover_speeds()));
        assert_eq!(r.speed_scale, 1.0);
        assert_eq!(r.voltage_v, b.params().map_voltage_v);
    }
}
