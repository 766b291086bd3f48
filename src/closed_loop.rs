//! `incline sim`: the whole stack in one process on a simulated clock.
//! - built by [`World::new`] (true plant, believed controller and estimator);
//! - each control period the controller steps on the state of that instant (truth or
//!   estimate), then the plant takes `control_period / dt` physics steps under the
//!   command while the sensors sample it;
//! - no clock reads except the report's wall-time figures: a seed fixes the run.

use crate::config::{Config, StateSource};
use crate::referee::{ErrorSums, Referee};
use crate::report::{Analysis, EstimatorReport, Report};
use crate::world::{estimate_state, tethered_flight, true_state, World, WorldError};
use incline_controller::{ControlOutput, Scenario, VehicleState};
use incline_runtime::msg::{ImuSample, MocapPose, StateEstimate};
use incline_sim::sensors::{SensorTruth, Sensors};
use incline_sim::Plant;
use nalgebra::Vector3;
use std::time::Instant;

/// Why a simulated run could not start (the world could not be built).
pub type SimError = WorldError;

/// One control step as seen by an observer (recording, plots).
#[derive(Debug, Clone, Copy)]
pub struct StepRecord<'a> {
    pub t_s: f64,
    pub plant: &'a Plant,
    pub state: &'a VehicleState,
    pub output: &'a ControlOutput,
    /// The estimator's output of this instant (None when the controller runs on truth).
    pub estimate: Option<&'a StateEstimate>,
    /// The newest mocap frame and IMU sample released during the previous control
    /// period (mocap 120 Hz and IMU 500 Hz: at most one of each per 500 Hz period).
    pub mocap: Option<&'a MocapPose>,
    pub imu: Option<&'a ImuSample>,
}

/// FNV-1a over the f64 bit patterns, one 64-bit word per step of the hash (a run's
/// digest is compared with another run's, never with a constant).
#[derive(Debug, Clone, Copy)]
struct Digest(u64);

impl Digest {
    fn new() -> Self {
        Digest(0xcbf2_9ce4_8422_2325)
    }
    fn add(&mut self, v: f64) {
        self.0 ^= v.to_bits();
        self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
    }
}

/// `(t_s · 1e9).round() as u64` for the simulated clock's instants (t_s >= 0, below
/// 2^52 ns): truncation plus the exact fractional part decides the half-away-from-zero
/// rounding, without the software `round` the baseline x86-64 target calls.
#[inline]
fn round_ns(t_s: f64) -> u64 {
    let x = t_s * 1e9;
    if !(0.0..4.5e15).contains(&x) {
        return x.round() as u64;
    }
    let whole = x as u64;
    if x - whole as f64 >= 0.5 {
        whole + 1
    } else {
        whole
    }
}

/// The instant of physics step `k`, ns: `round_ns(k · dt)`, as the integer product
/// `k · dt_ns` when dt is a whole number of nanoseconds (the default 250 000; the
/// product's floating-point error stays far below half a nanosecond for the steps
/// allowed, tested) — no float-to-integer conversion per step.
#[derive(Debug, Clone, Copy)]
struct StepClock {
    dt_s: f64,
    dt_ns: Option<u64>,
}

impl StepClock {
    /// Steps below this (5e4 s at 0.5 ms) take the integer product.
    const INTEGER_STEPS: u64 = 100_000_000;

    fn new(dt_s: f64) -> Self {
        let whole = round_ns(dt_s);
        let dt_ns = ((dt_s * 1e9 - whole as f64).abs() < 1e-6 && whole > 0).then_some(whole);
        Self { dt_s, dt_ns }
    }

    #[inline]
    fn ns(&self, step: u64) -> u64 {
        match self.dt_ns {
            Some(dt_ns) if step < Self::INTEGER_STEPS => step * dt_ns,
            _ => round_ns(step as f64 * self.dt_s),
        }
    }
}

/// Runs one scenario to its end and reports; `observe` sees every control step.
pub fn run(
    cfg: &Config,
    scenario: Scenario,
    mut observe: impl FnMut(&StepRecord),
) -> Result<Report, SimError> {
    let wall = Instant::now();
    let world = World::new(cfg, scenario)?;
    let mut sensors = Sensors::new(&cfg.sim.sensors, cfg.sim.seed);
    let use_estimator = cfg.sim.state_source == StateSource::Estimator;
    let mut estimator = world.estimator(cfg);
    let mut referee = Referee::new(cfg, &world);
    let max_time = world.max_mission_time_s;
    let truth = world.true_analysis;
    let mut ctl = world.controller;
    let mut plant = world.plant;
    let mut errors = ErrorSums::default();

    let dt = cfg.sim.physics.dt_s;
    let substeps = (cfg.sim.control_period_s / dt).round() as usize;
    let period = substeps as f64 * dt;
    let clock = StepClock::new(dt);

    let mut report = Report {
        scenario: scenario.name(),
        seed: cfg.sim.seed,
        analysis: Analysis::from(&truth),
        estimator: EstimatorReport {
            source: "truth",
            ..Default::default()
        },
        ..Default::default()
    };
    let mut digest = Digest::new();
    let mut step = 0u64;
    let mut t = 0.0;

    // Warm-up: the sensors watch the vehicle held still while the estimator converges.
    if use_estimator {
        let warmup_steps = (cfg.sim.estimator_warmup_s / dt).round() as u64;
        let s = plant.state;
        let held = SensorTruth {
            pos_world_m: s.pos_world_m,
            world_from_body: s.world_from_body,
            rate_body_radps: Vector3::zeros(),
            accel_world_mps2: Vector3::zeros(),
        };
        while step < warmup_steps {
            step += 1;
            let m = sensors.update(clock.ns(step), &held);
            if let Some(imu) = m.imu {
                estimator.on_imu(&imu);
            }
            if let Some(mocap) = m.mocap {
                estimator.on_mocap(&mocap);
            }
        }
        t = step as f64 * dt;
    }
    let t_start = t;
    let mut period_mocap: Option<MocapPose> = None;
    let mut period_imu: Option<ImuSample> = None;

    while t < t_start + max_time && referee.end_at().is_none_or(|e| t < e) {
        let truth_now = true_state(&plant, t);
        let est = estimator.estimate();
        let state = if use_estimator {
            estimate_state(&est, t)
        } else {
            truth_now
        };
        // The mocap-loss rule reads the estimate's mocap age (none on the truth).
        ctl.set_mocap_age(use_estimator.then(|| est.mocap_age_s()).flatten());
        let out = ctl.step(&state);
        if use_estimator {
            estimator.on_motor_speeds(&out.rotor_speed_radps);
            if tethered_flight(out.phase) && plant.forces().contacts == 0 {
                // `state` is the estimate's state at `t` (the controller's input).
                errors.add_state(&est, &state, &truth_now, plant.forces().tension_n);
            }
        }
        let (mocap, imu) = (period_mocap.take(), period_imu.take());
        observe(&StepRecord {
            t_s: t,
            plant: &plant,
            state: &state,
            output: &out,
            estimate: use_estimator.then_some(&est),
            mocap: mocap.as_ref(),
            imu: imu.as_ref(),
        });

        for _ in 0..substeps {
            plant.step(&out.rotor_speed_radps, out.armed);
            step += 1;
            let ts = step as f64 * dt;
            referee.on_step(ts, out.phase, &plant);
            let s = &plant.state;
            let truth_in = SensorTruth {
                pos_world_m: s.pos_world_m,
                world_from_body: s.world_from_body,
                rate_body_radps: s.rate_body_radps,
                accel_world_mps2: plant.forces().accel_world_mps2,
            };
            let m = sensors.update(clock.ns(step), &truth_in);
            if m.mocap.is_some() {
                period_mocap = m.mocap;
            }
            if m.imu.is_some() {
                period_imu = m.imu;
            }
            if use_estimator {
                if let Some(imu) = m.imu {
                    estimator.on_imu(&imu);
                }
                if let Some(mocap) = m.mocap {
                    estimator.on_mocap(&mocap);
                }
            }
        }
        t += period;
        let s = &plant.state;
        let q = &s.world_from_body.coords;
        for v in [&s.pos_world_m, &s.vel_world_mps, &s.rate_body_radps] {
            digest.add(v.x);
            digest.add(v.y);
            digest.add(v.z);
        }
        for v in [q.x, q.y, q.z, q.w] {
            digest.add(v);
        }
        for v in s.rotor_speed_radps {
            digest.add(v);
        }
    }
    // Outcome.
    let outcome = referee.outcome(&plant);
    report.landed = outcome.landed;
    report.after_motors_off = outcome.after_motors_off;
    report.min_tension_n = outcome.min_tension_n;
    report.max_rotor_speed_radps = outcome.max_rotor_speed_radps;
    let landing_ok = scenario == Scenario::Takeoff || report.landed;
    let takeoff_ok = scenario == Scenario::Landing
        || outcome
            .takeoff
            .as_ref()
            .is_some_and(|tk| tk.hovering && tk.liftoff_time_s.is_some());
    report.takeoff = outcome.takeoff;
    report.success = landing_ok && takeoff_ok && ctl.abort_reason().is_none();
    if use_estimator {
        let e = errors.summary();
        report.estimator = EstimatorReport {
            source: "estimator",
            position_rms_m: e.position_rms_m,
            velocity_rms_mps: e.velocity_rms_mps,
            attitude_rms_deg: e.attitude_rms_deg,
            tension_rms_n: e.tension_rms_n,
        };
    }
    report.touchdown = outcome.touchdown;
    report.phases = outcome.phases;
    crate::report::name_failed_phases(&mut report.phases, ctl.abort_reason());
    report.controller_rejected_nonfinite = ctl.rejected_nonfinite();
    report.swing = ctl.swing_summary().map(|s| crate::report::Swing {
        pulses: s.pulses,
        first_amplitude_m: s.first_amplitude_m,
        last_amplitude_m: s.last_amplitude_m,
    });
    report.geometry = ctl.geometry_estimate().map(|g| crate::report::Geometry {
        anchor_error_m: (g.anchor_world_m - truth.anchor_world_m).norm(),
        prior_anchor_error_m: (g.prior_anchor_world_m - truth.anchor_world_m).norm(),
        tilt_deg: g.tilt_deg,
        prior_tilt_deg: g.prior_tilt_deg,
        true_tilt_deg: cfg.slope.tilt_deg,
        points: g.points,
    });
    report.abort_reason = ctl.abort_reason().map(|r| match ctl.last_infeasible() {
        Some(why) if r.contains("infeasible") => format!("{r}: {why}"),
        _ => r.to_string(),
    });
    report.trajectory_digest = format!("{:016x}", digest.0);
    report.sim_time_s = t;
    report.wall_time_s = wall.elapsed().as_secs_f64();
    report.realtime_factor = t / report.wall_time_s.max(1e-9);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::{round_ns, StepClock};

    #[test]
    fn the_step_clock_is_round_ns_of_the_step_instant() {
        // Whole-nanosecond steps take the integer product, the others round_ns; both
        // give round((k · dt) · 1e9), here up to 4e6 steps and at the integer range's
        // end.
        for dt in [2.5e-4, 1e-4, 2e-4, 5e-4, 1e-3, 1e-5, 3.3e-4, 1.0 / 3.0e3] {
            let clock = StepClock::new(dt);
            assert_eq!(clock.dt_ns.is_some(), dt != 1.0 / 3.0e3, "dt {dt}");
            let ends = StepClock::INTEGER_STEPS - 1_000..StepClock::INTEGER_STEPS + 1_000;
            for k in (0..4_000_000u64).chain(ends) {
                assert_eq!(clock.ns(k), round_ns(k as f64 * dt), "dt {dt} step {k}");
            }
        }
    }

    #[test]
    fn round_ns_is_rounding_half_away_from_zero() {
        let dt = 2.5e-4;
        for step in (0..200_000u64).chain([1 << 40, 3_000_000_000]) {
            let t = step as f64 * dt;
            assert_eq!(round_ns(t), (t * 1e9).round() as u64, "step {step}");
        }
        for x in [
            0.0,
            0.4999999999999999,
            0.5,
            1.5,
            2.5,
            1e9 + 0.5,
            4.5e6 - 0.5,
        ] {
            assert_eq!(round_ns(x * 1e-9), (x * 1e-9 * 1e9).round() as u64, "{x}");
        }
        assert_eq!(round_ns(-1.0), 0);
        assert_eq!(round_ns(1e7), (1e7f64 * 1e9).round() as u64);
    }
}
