//! One run's world, built once from a config and a scenario:
//! - the true plant (true vehicle with the cable offset, true slope and anchor);
//! - the believed controller and estimator models (`model_error.*` applied);
//! - the plant's initial state and the scenario's time budget.
//!
//! `incline sim`, every process of `incline up`, `montecarlo` and the recorders
//! build from [`World::new`] and nothing else.

use incline_controller::allocation::Allocator;
use incline_controller::analysis::LandingAnalysis;
use incline_controller::mission::tethered_hover;
use incline_controller::{Controller, Phase, Scenario, VehicleState};
use incline_estimator::{Estimator, TetherModel as EstimatorTether};
use incline_runtime::model::VehicleParams;
use incline_runtime::msg::StateEstimate;
use incline_sim::{Plant, PlantParams, PlantState};
use nalgebra::{UnitQuaternion, Vector3};

use crate::config::Config;

/// Why a run could not be built.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    #[error("landing analysis: {0}")]
    Analysis(#[from] incline_controller::analysis::AnalysisError),
    #[error("controller: {0}")]
    Controller(#[from] incline_controller::mission::ControllerError),
}

/// The true plant and what the controller and estimator believe about it.
#[derive(Debug)]
pub struct World {
    pub scenario: Scenario,
    /// Landing analysis of the true vehicle, slope and tether: the geometry the
    /// plant is in and the run is judged against.
    pub true_analysis: LandingAnalysis,
    /// The plant at its initial state (the hook armed in the full scenario).
    pub plant: Plant,
    /// The mission controller on the believed model (mass, inertia, tilt, anchor).
    pub controller: Controller,
    /// The believed vehicle (mass and inertia scaled by the model error).
    pub believed_vehicle: VehicleParams,
    /// The longest the scenario may take on the mission clock, s.
    pub max_mission_time_s: f64,
}

impl World {
    pub fn new(cfg: &Config, scenario: Scenario) -> Result<World, WorldError> {
        let true_analysis = cfg.analysis()?;
        let me = &cfg.model_error;
        let mut believed_vehicle = cfg.vehicle.clone();
        believed_vehicle.mass_kg *= me.mass_scale;
        believed_vehicle.inertia_kgm2 = believed_vehicle.inertia_kgm2.map(|j| j * me.inertia_scale);
        let mut believed_slope = cfg.slope.clone();
        believed_slope.tilt_deg = (believed_slope.tilt_deg + me.tilt_offset_deg).max(0.0);
        let mut controller = Controller::new(
            &believed_vehicle,
            &believed_slope,
            &cfg.tether,
            &cfg.landing,
            &cfg.controller,
            scenario,
        )?;
        controller
            .set_anchor_belief(true_analysis.anchor_world_m + Vector3::from(me.anchor_offset_m));
        let mut true_vehicle = cfg.vehicle.clone();
        if me.cable_offset_body_m != [0.0; 3] {
            true_vehicle.tether_attach_body_m = me.cable_offset_body_m;
        }
        let params = PlantParams {
            vehicle: true_vehicle,
            slope: cfg.slope.clone(),
            tether: cfg.tether.clone(),
            physics: cfg.sim.physics.clone(),
            anchor_world_m: true_analysis.anchor_world_m,
            plane_point_world_m: Vector3::from(cfg.landing.point_m),
            tethered: true,
        };
        let state = initial_state(cfg, &controller, &true_analysis, scenario);
        let mut plant = Plant::new(params, state);
        if scenario == Scenario::Full {
            plant.arm_hook(cfg.sim.hook_capture_radius_m);
        }
        Ok(World {
            scenario,
            true_analysis,
            plant,
            controller,
            believed_vehicle,
            max_mission_time_s: max_mission_time_s(cfg, scenario),
        })
    }

    /// The estimator on the believed tether model and mass, its rotors at the
    /// plant's initial speeds.
    pub fn estimator(&self, cfg: &Config) -> Estimator {
        let m = self.controller.model();
        let mut e = Estimator::new(
            &cfg.estimator,
            EstimatorTether {
                anchor_world_m: m.anchor_world_m,
                world_from_anchor: m.world_from_anchor,
                length_m: m.length_m,
                mass_kg: self.believed_vehicle.mass_kg,
                thrust_coeff: cfg.vehicle.thrust_coeff,
            },
        );
        e.on_motor_speeds(&self.plant.state.rotor_speed_radps);
        e
    }

    /// The plant's initial state.
    pub fn initial_state(&self) -> &PlantState {
        &self.plant.state
    }
}

/// The plant's initial state for a scenario: `ctl` is the believed controller (its
/// planned hover), `truth` the true analysis (the cable is put on the true anchor,
/// stretched to carry the hover tension at the true attachment point).
fn initial_state(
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
            // As a landing leaves it: at rest on the true slope (z_R = −z_S, the
            // planned yaw), the cable taut at the (possibly offset) attachment point,
            // moved along the slope from the true touchdown position to get there.
            let z_s = truth.frames.z_s();
            let r = incline_controller::tethered::attitude_from_z_and_yaw(
                &-z_s,
                ctl.landing_output()[3],
            );
            let attach = r * Vector3::from(cfg.model_error.cable_offset_body_m);
            let p = truth.touchdown_pos_world_m;
            let d = p + attach - truth.anchor_world_m;
            let along = d - d.dot(&z_s) * z_s;
            let mut pos = p;
            if along.norm() > 1e-9 {
                let t = along.normalize();
                let b = d.dot(&t);
                let disc = b * b - d.norm_squared() + cfg.tether.length_m.powi(2);
                if disc >= 0.0 {
                    pos += (-b + disc.sqrt()) * t;
                }
            }
            PlantState::at_rest(pos + 1e-5 * z_s, UnitQuaternion::from_matrix(&r), [0.0; 4])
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
    let landing_budget = cfg.controller.hover_s()
        + cfg.landing.duration_s
        + cfg.controller.settle_timeout_s
        + cfg.controller.swing_budget_s()
        + cfg.sim.observe_after_motors_off_s
        + cfg.controller.abort_duration_s
        + 2.0;
    match scenario {
        Scenario::Landing => landing_budget,
        Scenario::Takeoff => {
            cfg.controller.motors_off_before_takeoff_s
                + cfg.controller.spin_up_s
                + incline_controller::mission::SPIN_UP_EXTENSION_S
                + cfg.landing.takeoff_duration_s
                + cfg.controller.takeoff_survey_s(scenario)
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
                + incline_controller::mission::SPIN_UP_EXTENSION_S
                + cfg.landing.takeoff_duration_s
                + cfg.controller.takeoff_survey_s(scenario)
                + cfg.sim.hover_after_takeoff_s
        }
    }
}

/// Whether `phase` flies on the taut tether (the span of the tension and estimator
/// figures).
pub fn tethered_flight(phase: Phase) -> bool {
    matches!(
        phase,
        Phase::Hover | Phase::Land | Phase::Settle | Phase::Takeoff | Phase::TetheredHover
    )
}

/// The controller's input from a state estimate at mission time `t_s`.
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

/// The controller's input from the plant's true state at mission time `t_s`.
pub fn true_state(plant: &Plant, t_s: f64) -> VehicleState {
    let s = &plant.state;
    VehicleState {
        t_s,
        pos_world_m: s.pos_world_m,
        vel_world_mps: s.vel_world_mps,
        world_from_body: *s.world_from_body.to_rotation_matrix().matrix(),
        rate_body_radps: s.rate_body_radps,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(sets: &[&str]) -> Config {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        Config::load(None, &sets).unwrap()
    }

    #[test]
    fn cable_offset_starts_the_cable_at_its_hover_stretch() {
        let c = cfg(&["model_error.cable_offset_body_m=[0.02,-0.01,0.03]"]);
        let w = World::new(&c, Scenario::Landing).unwrap();
        let s = w.plant.state;
        let attach = s.pos_world_m
            + s.world_from_body * Vector3::from(w.plant.params().vehicle.tether_attach_body_m);
        let cable_m = (attach - w.true_analysis.anchor_world_m).norm();
        let stretch_m = c.landing.hover_tension_n / c.sim.physics.tether_stiffness_npm;
        assert!(
            (cable_m - (c.tether.length_m + stretch_m)).abs() < 1e-9,
            "cable {cable_m} m, tether {} m + stretch {stretch_m} m",
            c.tether.length_m
        );
        let (forces, _) = w.plant.evaluate(&s);
        assert!(
            (forces.tension_n - c.landing.hover_tension_n).abs() < 1e-6,
            "tension {} N",
            forces.tension_n
        );
    }

    #[test]
    fn model_errors_reach_the_believed_models_not_the_plant() {
        let c = cfg(&[
            "model_error.mass_scale=1.2",
            "model_error.anchor_offset_m=[0.0,0.0,0.1]",
        ]);
        let w = World::new(&c, Scenario::Landing).unwrap();
        assert_eq!(w.plant.params().vehicle.mass_kg, c.vehicle.mass_kg);
        assert!((w.believed_vehicle.mass_kg - 1.2 * c.vehicle.mass_kg).abs() < 1e-12);
        let believed = w.controller.model().anchor_world_m;
        assert!(
            (believed - w.true_analysis.anchor_world_m - Vector3::new(0.0, 0.0, 0.1)).norm()
                < 1e-12
        );
        assert_eq!(
            w.plant.params().anchor_world_m,
            w.true_analysis.anchor_world_m
        );
    }
}
