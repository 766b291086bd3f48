//! `incline sim`: the whole stack in one process on a simulated clock.
//!
//! Each control period: the controller steps on the state (truth or estimate) of
//! that instant, then the plant advances `control_period / dt` physics steps under
//! the resulting rotor command while the sensors sample it. Nothing here reads the
//! clock except the wall-time figures of the report, so a seed fixes the run.

use crate::config::{Config, StateSource};
use crate::proc::judge::{ErrorSums, Judge};
use crate::report::{Analysis, EstimatorReport, Report};
use incline_controller::allocation::Allocator;
use incline_controller::analysis::LandingAnalysis;
use incline_controller::mission::tethered_hover;
use incline_controller::{ControlOutput, Controller, Phase, Scenario, VehicleState};
use incline_estimator::{Estimator, TetherModel as EstimatorTether};
use incline_runtime::msg::{ImuSample, MocapPose, StateEstimate};
use incline_sim::sensors::{SensorTruth, Sensors};
use incline_sim::{Plant, PlantParams, PlantState};
use nalgebra::{UnitQuaternion, Vector3};
use std::time::Instant;

/// Why a simulated run could not start.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("landing analysis: {0}")]
    Analysis(#[from] incline_controller::analysis::AnalysisError),
    #[error("controller: {0}")]
    Controller(#[from] incline_controller::mission::ControllerError),
}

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

/// FNV-1a over f64 bit patterns.
#[derive(Debug, Clone, Copy)]
struct Digest(u64);

impl Digest {
    fn new() -> Self {
        Digest(0xcbf2_9ce4_8422_2325)
    }
    fn add(&mut self, v: f64) {
        for b in v.to_bits().to_le_bytes() {
            self.0 ^= b as u64;
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
}

pub fn estimate_state(e: &StateEstimate, t_s: f64) -> VehicleState {
    let [w, x, y, z] = e.quat_world_from_body;
    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    VehicleState {
        t_s,
        pos_world_m: Vector3::from(e.pos_world_m),
        vel_world_mps: Vector3::from(e.vel_world_mps),
        world_from_body: *q.to_rotation_matrix().matrix(),
        rate_body_radps: Vector3::from(e.rate_body_radps),
    }
}

pub fn truth_state(plant: &Plant, t_s: f64) -> VehicleState {
    let s = &plant.state;
    VehicleState {
        t_s,
        pos_world_m: s.pos_world_m,
        vel_world_mps: s.vel_world_mps,
        world_from_body: *s.world_from_body.to_rotation_matrix().matrix(),
        rate_body_radps: s.rate_body_radps,
    }
}

/// The plant's initial state for a scenario.
pub fn initial_state(
    cfg: &Config,
    ctl: &Controller,
    truth: &LandingAnalysis,
    scenario: Scenario,
) -> PlantState {
    let v = &cfg.vehicle;
    match scenario {
        Scenario::Landing => {
            let yaw = ctl.hover_output()[3];
            let (_, pos, r, thrust) = tethered_hover(
                ctl.model(),
                cfg.landing.hover_elevation_deg.to_radians(),
                cfg.landing.hover_tension_n,
                yaw,
            );
            // Put the plant's cable at the stretch that carries the hover tension.
            let d = (pos - truth.anchor_world_m).normalize();
            let stretch = cfg.landing.hover_tension_n / cfg.sim.physics.tether_stiffness_npm;
            // The cable attaches at the (possibly offset) attachment point.
            let attach = r * Vector3::from(cfg.model_error.cable_offset_body_m);
            let pos = truth.anchor_world_m + (cfg.tether.length_m + stretch) * d - attach;
            let speeds = Allocator::new(v)
                .allocate(thrust, &Vector3::zeros())
                .rotor_speed_radps;
            let q = UnitQuaternion::from_matrix(&r);
            PlantState::at_rest(pos, q, speeds)
        }
        Scenario::Takeoff => {
            let q = UnitQuaternion::from_matrix(&ctl.landed_attitude());
            PlantState::at_rest(
                truth.touchdown_pos_world_m + 1e-5 * truth.frames.z_s(),
                q,
                [0.0; 4],
            )
        }
        Scenario::Full => {
            // Free flight, level, 1 m downhill of the anchor and 1.3 m above it.
            let x_a: Vector3<f64> = truth.frames.world_from_anchor.column(0).into();
            let pos = truth.anchor_world_m + 1.0 * x_a + (cfg.tether.length_m + 0.3) * Vector3::z();
            let r = incline_controller::tethered::attitude_from_z_and_yaw(
                &-Vector3::z(),
                ctl.hover_output()[3],
            );
            let speeds = Allocator::new(v)
                .allocate(
                    v.mass_kg * incline_runtime::model::GRAVITY_MPS2,
                    &Vector3::zeros(),
                )
                .rotor_speed_radps;
            PlantState::at_rest(pos, UnitQuaternion::from_matrix(&r), speeds)
        }
    }
}

/// The longest a scenario may take on the mission clock, s (it normally ends
/// earlier, at its end condition).
pub fn max_mission_time_s(cfg: &Config, scenario: Scenario) -> f64 {
    let landing_budget = cfg.controller.hover_before_s
        + cfg.landing.duration_s
        + cfg.controller.settle_timeout_s
        + cfg.sim.observe_after_motors_off_s
        + cfg.controller.abort_duration_s
        + 2.0;
    match scenario {
        Scenario::Landing => landing_budget,
        Scenario::Takeoff => {
            cfg.controller.motors_off_before_takeoff_s
                + cfg.controller.spin_up_s
                + cfg.landing.takeoff_duration_s
                + cfg.sim.hover_after_takeoff_s
                + cfg.controller.abort_duration_s
                + 2.0
        }
        // Approach, hook and stretch take about 15 s; then a landing and a takeoff.
        Scenario::Full => {
            25.0 + cfg.controller.tether_transition_s
                + landing_budget
                + cfg.controller.full_motors_off_s
                + cfg.controller.spin_up_s
                + cfg.landing.takeoff_duration_s
                + cfg.sim.hover_after_takeoff_s
        }
    }
}

/// Whether `phase` flies on the taut tether (for the tension and estimator figures).
pub(crate) fn tethered_flight(phase: Phase) -> bool {
    matches!(
        phase,
        Phase::Hover | Phase::Land | Phase::Settle | Phase::Takeoff | Phase::TetheredHover
    )
}

/// Runs one scenario to its end and reports; `observe` sees every control step.
pub fn run(
    cfg: &Config,
    scenario: Scenario,
    mut observe: impl FnMut(&StepRecord),
) -> Result<Report, SimError> {
    let wall = Instant::now();
    let point = Vector3::from(cfg.landing.point_m);
    let truth = cfg.analysis()?;
    // What the controller believes: the configured model with the model errors.
    let me = &cfg.model_error;
    let mut believed_vehicle = cfg.vehicle.clone();
    believed_vehicle.mass_kg *= me.mass_scale;
    believed_vehicle.inertia_kgm2 = believed_vehicle.inertia_kgm2.map(|j| j * me.inertia_scale);
    let mut believed_slope = cfg.slope.clone();
    believed_slope.tilt_deg = (believed_slope.tilt_deg + me.tilt_offset_deg).max(0.0);
    let mut ctl = Controller::new(
        &believed_vehicle,
        &believed_slope,
        &cfg.tether,
        &cfg.landing,
        &cfg.controller,
        scenario,
    )?;
    ctl.set_anchor_belief(truth.anchor_world_m + Vector3::from(me.anchor_offset_m));
    let mut true_vehicle = cfg.vehicle.clone();
    if me.cable_offset_body_m != [0.0; 3] {
        true_vehicle.tether_attach_body_m = me.cable_offset_body_m;
    }
    let params = PlantParams {
        vehicle: true_vehicle,
        slope: cfg.slope.clone(),
        tether: cfg.tether.clone(),
        physics: cfg.sim.physics.clone(),
        anchor_world_m: truth.anchor_world_m,
        plane_point_world_m: point,
        tethered: true,
    };
    let mut plant = Plant::new(params, initial_state(cfg, &ctl, &truth, scenario));
    if scenario == Scenario::Full {
        plant.arm_hook(cfg.sim.hook_capture_radius_m);
    }
    let mut sensors = Sensors::new(&cfg.sim.sensors, cfg.sim.seed);
    let use_estimator = cfg.sim.state_source == StateSource::Estimator;
    let mut estimator = Estimator::new(
        &cfg.estimator,
        EstimatorTether {
            anchor_world_m: ctl.model().anchor_world_m,
            world_from_anchor: ctl.model().world_from_anchor,
            length_m: ctl.model().length_m,
            mass_kg: believed_vehicle.mass_kg,
            thrust_coeff: cfg.vehicle.thrust_coeff,
        },
    );
    let mut errors = ErrorSums::default();

    let dt = cfg.sim.physics.dt_s;
    let substeps = (cfg.sim.control_period_s / dt).round() as usize;
    let period = substeps as f64 * dt;
    let max_time = max_mission_time_s(cfg, scenario);
    let mut judge = Judge::new(cfg, &truth, &ctl, scenario);

    let mut report = Report {
        scenario: match scenario {
            Scenario::Landing => "landing",
            Scenario::Takeoff => "takeoff",
            Scenario::Full => "full",
        },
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
        estimator.on_motor_speeds(&plant.state.rotor_speed_radps);
        let s = plant.state;
        let held = SensorTruth {
            pos_world_m: s.pos_world_m,
            world_from_body: s.world_from_body,
            rate_body_radps: Vector3::zeros(),
            accel_world_mps2: Vector3::zeros(),
        };
        while step < warmup_steps {
            step += 1;
            let m = sensors.update((step as f64 * dt * 1e9).round() as u64, &held);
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

    while t < t_start + max_time && judge.end_at().is_none_or(|e| t < e) {
        let truth_now = truth_state(&plant, t);
        let est = estimator.estimate();
        let state = if use_estimator {
            estimate_state(&est, t)
        } else {
            truth_now
        };
        let out = ctl.step(&state);
        if use_estimator {
            estimator.on_motor_speeds(&out.rotor_speed_radps);
            if tethered_flight(out.phase) && plant.forces().contacts == 0 {
                errors.add(&est, &truth_now, plant.forces().tension_n);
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
            judge.on_step(ts, out.phase, &plant);
            let f = *plant.forces();
            let s = plant.state;
            let truth_in = SensorTruth {
                pos_world_m: s.pos_world_m,
                world_from_body: s.world_from_body,
                rate_body_radps: s.rate_body_radps,
                accel_world_mps2: f.accel_world_mps2,
            };
            let m = sensors.update((ts * 1e9).round() as u64, &truth_in);
            period_mocap = m.mocap.or(period_mocap);
            period_imu = m.imu.or(period_imu);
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
        for v in s
            .pos_world_m
            .iter()
            .chain(s.vel_world_mps.iter())
            .chain(s.rate_body_radps.iter())
        {
            digest.add(*v);
        }
        for v in s
            .world_from_body
            .coords
            .iter()
            .chain(s.rotor_speed_radps.iter())
        {
            digest.add(*v);
        }
    }
    // Outcome.
    let outcome = judge.outcome(&plant);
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
