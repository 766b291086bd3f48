//! The referee of a run: from the true plant at every physics step and the phase of
//! the motor command the plant runs on, it keeps the report's figures (touchdown
//! errors, slide after the cut, smallest tension, phases) and the scenario's end
//! condition. One referee for `incline sim` and the sim node of `incline up`;
//! allocation-free per step. [`ErrorSums`]: estimate-minus-truth figures.

use incline_controller::analysis::LandingAnalysis;
use incline_controller::mission::tethered_hover;
use incline_controller::tethered::TetherModel;
use incline_controller::{Phase, Scenario, VehicleState};
use incline_runtime::msg::StateEstimate;
use incline_sim::Plant;
use nalgebra::{Matrix3, Vector3};

use crate::config::Config;
use crate::nodes::summary::{
    AfterMotorsOffRecord, EstimatorErrors, Outcome, PhaseSpan, TakeoffRecord, TouchdownRecord,
};
use crate::world::World;

/// Phases kept; a mission has fewer than ten.
const MAX_PHASES: usize = 32;

pub struct Referee {
    scenario: Scenario,
    point: Vector3<f64>,
    z_s: Vector3<f64>,
    h_r: f64,
    /// The true vehicle's feet, body frame, m.
    feet_body_m: [Vector3<f64>; 4],
    analysis: LandingAnalysis,
    observe_after_s: f64,
    hover_after_s: f64,
    abort_after_s: f64,
    max_time_s: f64,
    hover_pos: Vector3<f64>,
    hover_theta_a_rad: f64,
    world_from_anchor: Matrix3<f64>,
    phases: Vec<(Phase, f64, f64)>,
    touchdown: Option<TouchdownRecord>,
    motors_off: Option<(f64, Vector3<f64>)>,
    after: AfterMotorsOffRecord,
    liftoff: Option<f64>,
    /// Takeoff: the CoM and z_R when the spin-up began (on the surface), and the
    /// largest displacement and rotation from them until liftoff.
    spin_up_start: Option<(Vector3<f64>, Vector3<f64>)>,
    slide_before_liftoff_m: f64,
    tilt_before_liftoff_deg: f64,
    min_tension_n: f64,
    max_rotor_speed_radps: f64,
    end_at: Option<f64>,
    t_s: f64,
    last_contacts: u8,
}

impl Referee {
    /// Judges against `world`'s true analysis (the slope normal, touchdown point and
    /// thrust bound). The takeoff's target is the configured tethered hover
    /// (`landing.hover_elevation_deg`, the planned yaw) about the true anchor with the
    /// true mass: where the vehicle was asked to hover. (It was the believed model's
    /// hover, which hid an anchor error in the takeoff and counted a full maneuver
    /// whose geometry survey had found the true anchor as 2 cm off.) The Monte
    /// Carlo's "within own geometry error" column widens the bound by the run's
    /// anchor and cable errors.
    pub fn new(cfg: &Config, world: &World) -> Referee {
        let analysis = world.true_analysis.clone();
        let ctl = &world.controller;
        let scenario = world.scenario;
        let truth = TetherModel::from_analysis(cfg.vehicle.mass_kg, cfg.tether.length_m, &analysis);
        let (hover_ref, hover_pos, _, _) = tethered_hover(
            &truth,
            cfg.landing.hover_elevation_deg.to_radians(),
            cfg.landing.hover_tension_n,
            ctl.hover_output()[3],
        );
        let max_time_s = world.max_mission_time_s;
        Referee {
            scenario,
            point: Vector3::from(cfg.landing.point_m),
            z_s: analysis.frames.z_s(),
            h_r: cfg.vehicle.lander_height_m,
            feet_body_m: world.plant.params().vehicle.lander_positions_body_m(),
            observe_after_s: cfg.sim.observe_after_motors_off_s,
            hover_after_s: cfg.sim.hover_after_takeoff_s,
            abort_after_s: cfg.controller.abort_duration_s + 1.0,
            max_time_s,
            hover_pos,
            hover_theta_a_rad: hover_ref[2],
            world_from_anchor: truth.world_from_anchor,
            analysis,
            phases: Vec::with_capacity(MAX_PHASES),
            touchdown: None,
            motors_off: None,
            after: AfterMotorsOffRecord {
                min_contacts: 4,
                ..Default::default()
            },
            liftoff: None,
            spin_up_start: None,
            slide_before_liftoff_m: 0.0,
            tilt_before_liftoff_deg: 0.0,
            min_tension_n: f64::INFINITY,
            max_rotor_speed_radps: 0.0,
            end_at: None,
            t_s: 0.0,
            last_contacts: 0,
        }
    }

    /// While the vehicle flies on the tether, not touching the slope (the span of
    /// the tension and estimator figures, as in `closed_loop::run`).
    pub fn flying_tethered(&self) -> bool {
        self.last_contacts == 0
            && self
                .phases
                .last()
                .is_some_and(|p| crate::world::tethered_flight(p.0))
    }

    /// The plant has just taken the step that ends at mission time `t_s`, under a
    /// command of `phase`. Returns the new phase when it changed.
    pub fn on_step(&mut self, t_s: f64, phase: Phase, plant: &Plant) -> Option<Phase> {
        self.t_s = t_s;
        let changed = self.phases.last().map(|p| p.0) != Some(phase);
        if changed {
            if let Some(last) = self.phases.last_mut() {
                last.2 = t_s;
            }
            if self.phases.len() < MAX_PHASES {
                self.phases.push((phase, t_s, t_s));
            }
            match phase {
                Phase::MotorsOff
                    if self.scenario != Scenario::Takeoff && self.motors_off.is_none() =>
                {
                    let p = plant.state.pos_world_m;
                    self.motors_off = Some((t_s, p));
                    self.after.thrust_at_cut_n = plant.forces().thrust_n;
                    self.after.cond5_margin_n =
                        self.analysis.max_touchdown_thrust_n - plant.forces().thrust_n;
                    self.after.normal_force_at_cut_n = plant.forces().normal_force_n;
                    self.after.speed_at_cut_mps = plant.state.vel_world_mps.norm();
                    self.after.lateral_offset_at_cut_m = self
                        .analysis
                        .frames
                        .y_s()
                        .dot(&(p - self.analysis.touchdown_pos_world_m));
                    if self.scenario == Scenario::Landing {
                        self.end_at = Some(t_s + self.observe_after_s);
                    }
                }
                Phase::SpinUp if self.spin_up_start.is_none() => {
                    let s = &plant.state;
                    self.spin_up_start = Some((s.pos_world_m, s.world_from_body * Vector3::z()));
                }
                Phase::TetheredHover => self.end_at = Some(t_s + self.hover_after_s),
                Phase::Abort | Phase::FreeHover => self.end_at = Some(t_s + self.abort_after_s),
                _ => {}
            }
        } else if let Some(last) = self.phases.last_mut() {
            last.2 = t_s;
        }

        let f = plant.forces();
        let s = &plant.state;
        self.last_contacts = f.contacts;
        let fastest = s.rotor_speed_radps.iter().cloned().fold(0.0, f64::max);
        self.max_rotor_speed_radps = self.max_rotor_speed_radps.max(fastest);
        if self.flying_tethered() {
            self.min_tension_n = self.min_tension_n.min(f.tension_n);
        }
        // z_R only on the steps that read it (the touchdown, the takeoff's spin-up).
        let z_r = || s.world_from_body * Vector3::z();
        if self.scenario != Scenario::Takeoff
            && self.touchdown.is_none()
            && f.contacts > 0
            && matches!(phase, Phase::Land | Phase::Settle)
        {
            let z_r = z_r();
            let p_rl = s.pos_world_m + self.h_r * z_r;
            self.touchdown = Some(TouchdownRecord {
                time_s: t_s,
                position_error_m: (p_rl - self.point).norm(),
                position_world_m: p_rl.into(),
                attitude_error_deg: z_r.dot(&-self.z_s).clamp(-1.0, 1.0).acos().to_degrees(),
                speed_mps: s.vel_world_mps.norm(),
                angular_rate_dps: s.rate_body_radps.norm().to_degrees(),
                max_touchdown_thrust_n: self.analysis.max_touchdown_thrust_n,
            });
        }
        if let (None, Some((p0, z0))) = (self.liftoff, self.spin_up_start) {
            // From the spin-up to the liftoff the vehicle stands on the slope: it
            // must neither slide nor tip (rock onto two feet) while the thrust rises.
            self.slide_before_liftoff_m =
                self.slide_before_liftoff_m.max((s.pos_world_m - p0).norm());
            self.tilt_before_liftoff_deg = self
                .tilt_before_liftoff_deg
                .max(z_r().dot(&z0).clamp(-1.0, 1.0).acos().to_degrees());
        }
        if self.scenario != Scenario::Landing
            && self.liftoff.is_none()
            && f.contacts == 0
            && phase == Phase::Takeoff
        {
            self.liftoff = Some(t_s);
        }
        if let Some((t_off, p_off)) = self.motors_off {
            if t_s > t_off && t_s <= t_off + self.observe_after_s {
                self.after.slide_m = self.after.slide_m.max((s.pos_world_m - p_off).norm());
                // Lifted: no foot within 0.2 mm of the surface. The lowest foot's
                // height: the body origin's plus the lowest of the feet's offsets
                // along the plane normal in the body frame (one rotation).
                let n_body = s.world_from_body.inverse_transform_vector(&self.z_s);
                let lowest = self
                    .feet_body_m
                    .iter()
                    .map(|fb| n_body.dot(fb))
                    .fold(f64::INFINITY, f64::min);
                let gap = self.z_s.dot(&(s.pos_world_m - self.point)) + lowest;
                self.after.max_gap_m = self.after.max_gap_m.max(gap);
                self.after.lifted |= gap > 2e-4;
                self.after.min_contacts = self.after.min_contacts.min(f.contacts);
                self.after.final_contacts = f.contacts;
                self.after.observed_s = t_s - t_off;
            }
        }
        changed.then_some(phase)
    }

    /// The scenario has reached its end condition (as `closed_loop::run`).
    pub fn done(&self) -> bool {
        self.t_s >= self.max_time_s || self.end_at.is_some_and(|e| self.t_s >= e)
    }

    pub fn max_time_s(&self) -> f64 {
        self.max_time_s
    }

    /// When the run ends on its own (observation after the cut, hover after the
    /// takeoff, or an abort's hold), once that is known.
    pub fn end_at(&self) -> Option<f64> {
        self.end_at
    }

    /// The outcome so far (`finished`: the end condition was reached).
    pub fn outcome(&self, plant: &Plant) -> Outcome {
        let phases = self
            .phases
            .iter()
            .map(|&(p, start_s, end_s)| PhaseSpan {
                name: p.name().into(),
                start_s,
                end_s,
                ok: !matches!(p, Phase::Abort | Phase::FreeHover),
                reason: None,
            })
            .collect();
        let mut out = Outcome {
            finished: self.done(),
            touchdown: self.touchdown.clone(),
            min_tension_n: if self.min_tension_n.is_finite() {
                self.min_tension_n
            } else {
                0.0
            },
            max_rotor_speed_radps: self.max_rotor_speed_radps,
            phases,
            sim_time_s: self.t_s,
            ..Default::default()
        };
        if self.scenario != Scenario::Takeoff {
            out.landed = self.touchdown.is_some()
                && self.motors_off.is_some()
                && !self.after.lifted
                && self.after.final_contacts >= 3;
            out.after_motors_off = self.motors_off.map(|_| self.after.clone());
        }
        if self.scenario != Scenario::Landing {
            let s = &plant.state;
            let z_r = s.world_from_body * Vector3::z();
            let theta = incline_runtime::model::theta_a(&self.world_from_anchor, &z_r);
            out.takeoff = Some(TakeoffRecord {
                liftoff_time_s: self.liftoff,
                final_position_error_m: (s.pos_world_m - self.hover_pos).norm(),
                final_speed_mps: s.vel_world_mps.norm(),
                final_angular_rate_dps: s.rate_body_radps.norm().to_degrees(),
                final_theta_a_error_deg: (theta - self.hover_theta_a_rad).to_degrees().abs(),
                hovering: self.phases.last().map(|p| p.0) == Some(Phase::TetheredHover),
                slide_before_liftoff_m: self.slide_before_liftoff_m,
                tilt_before_liftoff_deg: self.tilt_before_liftoff_deg,
            });
        }
        out
    }
}

/// Running sums of squared estimation errors (estimate vs. truth at its sample time).
#[derive(Debug, Default, Clone, Copy)]
pub struct ErrorSums {
    n: u64,
    pos: f64,
    vel: f64,
    att: f64,
    tension_n: u64,
    tension: f64,
}

impl ErrorSums {
    pub fn add(&mut self, e: &StateEstimate, truth: &VehicleState, true_tension_n: f64) {
        self.add_state(
            e,
            &crate::world::estimate_state(e, truth.t_s),
            truth,
            true_tension_n,
        );
    }

    /// [`ErrorSums::add`] with `est` = `estimate_state(e, truth.t_s)` already at hand
    /// (the closed loop's controller input).
    pub fn add_state(
        &mut self,
        e: &StateEstimate,
        est: &VehicleState,
        truth: &VehicleState,
        true_tension_n: f64,
    ) {
        self.n += 1;
        self.pos += (est.pos_world_m - truth.pos_world_m).norm_squared();
        self.vel += (est.vel_world_mps - truth.vel_world_mps).norm_squared();
        let rel = nalgebra::Rotation3::from_matrix_unchecked(
            est.world_from_body.transpose() * truth.world_from_body,
        );
        self.att += rel.angle().to_degrees().powi(2);
        if true_tension_n > 0.0 {
            self.tension_n += 1;
            self.tension += (e.tension_n - true_tension_n).powi(2);
        }
    }

    fn rms(sum: f64, n: u64) -> f64 {
        if n == 0 {
            0.0
        } else {
            (sum / n as f64).sqrt()
        }
    }

    pub fn summary(&self) -> EstimatorErrors {
        EstimatorErrors {
            position_rms_m: Self::rms(self.pos, self.n),
            velocity_rms_mps: Self::rms(self.vel, self.n),
            attitude_rms_deg: Self::rms(self.att, self.n),
            tension_rms_n: Self::rms(self.tension, self.tension_n),
            samples: self.n,
        }
    }
}
