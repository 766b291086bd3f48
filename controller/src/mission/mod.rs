//! The tethered mission: hover, land along the spline, settle, cut the motors
//! (Cond.5), and the reverse: spin up, take off along the reverse spline, hover.
//!
//! [`Controller::step`] is the whole 500 Hz law: state estimate and time in, rotor
//! speeds out. It owns the phase machine, plans and checks each spline from the
//! current flat output (paper Sec. V-C), runs the outer loop (eq. 19), the SO(3)
//! inner loop and the allocation, and rejects non-finite input and output.
//!
//! Modules:
//! - [`params`]: configuration and its validation;
//! - [`phase`]: scenarios and phases;
//! - [`io`]: a step's input and output;
//! - this file: the phase machine ([`Controller`]).

mod io;
mod params;
mod phase;
mod swing;

pub use io::{ControlOutput, VehicleState};
pub use params::{ControllerParams, LandingParams, TakeoffSurvey, TetherFeedback, SURVEY_LEGS};
pub use phase::{Phase, Scenario, UnknownScenario};

use crate::allocation::Allocator;
use crate::analysis::{analyze, AnalysisError, LandingAnalysis};
use crate::attitude::attitude_control;
use crate::freeflight::{position_control, PositionSpline};
use crate::geometry::{tilt_from_anchor, AnchorFit};
use crate::kinematics::{link_dir_world, link_state};
use crate::reference::{
    check_feasibility, FeasibilityLimits, FeasibilityReport, FlatOutput, Infeasible, RateCache,
    Spline,
};
use crate::tethered::{
    attitude_from_z_and_yaw, nominal_setpoint, outer_loop, FlatReference, TetherModel,
};
use incline_runtime::model::{theta_a, SlopeParams, TetherParams, VehicleParams, GRAVITY_MPS2};
use nalgebra::{Matrix3, Vector2, Vector3, Vector4};
pub use swing::SwingSummary;
use swing::{SwingCommand, SwingDamper, SwingSettings};

/// Why the controller cannot be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControllerError {
    #[error(transparent)]
    Analysis(#[from] AnalysisError),
    #[error("the tethered hover at φ0 = {0:.1}° has no positive tension solution")]
    BadHover(f64),
}

/// A tethered hover at elevation `phi` (δ = 0) with tension `tension_n`:
/// (flat output, CoM position, attitude, thrust).
pub fn tethered_hover(
    model: &TetherModel,
    phi_rad: f64,
    tension_n: f64,
    yaw_rad: f64,
) -> (FlatOutput, Vector3<f64>, Matrix3<f64>, f64) {
    let q = Vector2::new(phi_rad, 0.0);
    let d = link_dir_world(&q, &model.world_from_anchor);
    let thrust_vec = model.mass_kg * GRAVITY_MPS2 * Vector3::z() + tension_n * d;
    let z_r = -thrust_vec.normalize();
    let r = attitude_from_z_and_yaw(&z_r, yaw_rad);
    let y = Vector4::new(
        phi_rad,
        0.0,
        theta_a(&model.world_from_anchor, &z_r),
        yaw_rad,
    );
    (
        y,
        model.anchor_world_m + model.length_m * d,
        r,
        thrust_vec.norm(),
    )
}

/// What the geometry survey found (docs/design.md §4).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeometryEstimate {
    /// Fitted anchor (centre of the taut flight's sphere), world frame, m.
    pub anchor_world_m: Vector3<f64>,
    /// The anchor believed before the survey, m.
    pub prior_anchor_world_m: Vector3<f64>,
    /// Slope tilt implied by the fitted anchor and the landing point, and the one
    /// believed before, degrees.
    pub tilt_deg: f64,
    pub prior_tilt_deg: f64,
    /// Positions the fit used.
    pub points: usize,
}

/// Only positions slower than this enter the fit: the estimate's error grows with
/// the motion (measured: 1–2 mm of anchor error from the whole survey, m/s).
const FIT_MAX_SPEED_MPS: f64 = 0.03;
/// Noise of one estimated position for the fit's prior weight, m.
const FIT_NOISE_M: f64 = 1e-3;

/// The pressed touchdown target of a landing `analysis` on `model`: (flat output,
/// attitude on the slope, nominal thrust at touchdown).
fn landing_target(
    vehicle: &VehicleParams,
    tether: &TetherParams,
    landing: &LandingParams,
    analysis: &LandingAnalysis,
    model: &TetherModel,
    yaw: f64,
) -> (FlatOutput, Matrix3<f64>, f64) {
    // Touchdown target pressed `press_m` into the slope: z_S·d = (h_R − h_A − press)/l.
    let frames = analysis.frames;
    let k = (vehicle.lander_height_m - tether.anchor_height_m - landing.press_m) / tether.length_m;
    let d = (1.0 - k * k).max(0.0).sqrt() * frames.x_s() + k * frames.z_s();
    let (phi, delta) =
        incline_runtime::model::link_angles(&(frames.world_from_anchor.transpose() * d));
    let y_land = Vector4::new(phi, delta, analysis.theta_a_rad, yaw);
    let land_attitude = attitude_from_z_and_yaw(&-frames.z_s(), yaw);
    let land_thrust_n = crate::tethered::nominal_setpoint(
        model,
        &FlatReference {
            q: Vector2::new(phi, delta),
            theta_a_rad: analysis.theta_a_rad,
            yaw_rad: yaw,
            ..Default::default()
        },
    )
    .map(|s| s.thrust_n)
    .unwrap_or(analysis.thrust_n);
    (y_land, land_attitude, land_thrust_n)
}

/// The creep's lateral re-target is blended in over this long, s.
const RETARGET_S: f64 = 1.0;
/// Time constant of the low-passed hover thrust, s.
const THRUST_LP_S: f64 = 0.2;
/// A spin-up due while the autopilot reports itself not armed in OFFBOARD waits for
/// it this long, then ends in the ground abort (docs/design.md §4), s.
pub const ARM_WAIT_S: f64 = 10.0;

/// Time constant of the low-passed resting pose on the ground before a takeoff, s.
const REST_LP_S: f64 = 0.1;
/// The spin-up ramps the thrust from idle to this fraction of the liftoff thrust
/// the model predicts at the measured resting pose in `spin_up_s` (below the
/// liftoff of a vehicle believed up to 60 % too heavy) ...
const SPIN_UP_FRACTION: f64 = 0.6;
/// ... then on at this fraction of it per second (fast: the less time the vehicle
/// stands on a vanishing normal force, the less any tangential imbalance slides it)
/// until it is seen to lift off the surface along its measured normal ...
const LIFTOFF_RAMP_PER_S: f64 = 2.5;
/// ... by this much, m (the estimate's noise at rest is about ±0.4 mm) ...
pub const LIFTOFF_DETECT_M: f64 = 1.0e-3;
/// ... rising at least this fast, m/s (a liftoff under the ramp rises at 3·rise/τ,
/// 20–50 mm/s at 1 mm; the estimate's slow wander on the ground, up to about 1 mm
/// at 5 mm/s, is not a liftoff) ...
pub const LIFTOFF_MIN_SPEED_MPS: f64 = 0.015;
/// ... or the thrust reaches this fraction of the predicted one: the takeoff
/// spline starts as before.
const LIFTOFF_MAX_FRACTION: f64 = 1.8;
/// The takeoff's liftoff mass estimate replaces the prior in the hover's ϑ_A only when
/// it differs from it by more than this fraction (its own error is a few per cent).
pub const LIFTOFF_MASS_TRUST: f64 = 0.08;
/// The longest a spin-up may take beyond `spin_up_s`, s.
pub const SPIN_UP_EXTENSION_S: f64 = (LIFTOFF_MAX_FRACTION - SPIN_UP_FRACTION) / LIFTOFF_RAMP_PER_S;

/// What the controller measured at rest on the slope before a spin-up.
#[derive(Debug, Clone, Copy, PartialEq)]
struct RestPose {
    /// Low-passed position, m, and body z axis (−z_S of the real slope).
    pos_world_m: Vector3<f64>,
    z_body: Vector3<f64>,
}

/// The spin-up planned from the resting pose (see [`Controller::plan_spin_up`]).
#[derive(Debug, Clone, Copy, PartialEq)]
struct SpinUpPlan {
    pos_world_m: Vector3<f64>,
    /// The resting attitude, held until liftoff (thrust along the real normal).
    attitude: Matrix3<f64>,
    /// Outward normal of the surface the vehicle rests on (−z_R at rest).
    normal: Vector3<f64>,
    /// The thrust at which the model (believed mass) lifts off at this pose, N.
    liftoff_model_n: f64,
}

type LinkMemo = (
    Vector3<f64>,
    Vector3<f64>,
    Vector3<f64>,
    crate::kinematics::LinkState,
);

/// The 500 Hz tethered controller with its mission.
#[derive(Debug, Clone)]
pub struct Controller {
    params: ControllerParams,
    analysis: LandingAnalysis,
    model: TetherModel,
    /// The believed vehicle, slope, tether and landing (the survey re-analyses them).
    believed: (VehicleParams, SlopeParams, TetherParams, LandingParams),
    /// The geometry survey: the leg being flown, whether it is over, its positions
    /// and what it found.
    survey_leg: Option<usize>,
    survey_done: bool,
    /// The survey after the takeoff has begun (its legs, then the spline to the
    /// hover about the fitted anchor, are flown in the takeoff phase).
    takeoff_surveyed: bool,
    fit: AnchorFit,
    geometry_estimate: Option<GeometryEstimate>,
    inertia: Matrix3<f64>,
    allocator: Allocator,
    feet_body_m: [Vector3<f64>; 4],
    idle_thrust_n: f64,
    max_rotor_thrust_n: f64,
    scenario: Scenario,
    landing_duration_s: f64,
    takeoff_duration_s: f64,
    /// y at the tethered hover, the pressed touchdown target, and their attitudes.
    y_hover: FlatOutput,
    y_land: FlatOutput,
    land_attitude: Matrix3<f64>,
    land_thrust_n: f64,
    phase: Phase,
    phase_start_s: f64,
    spline: Spline,
    spline_start_s: f64,
    contact_since_s: Option<f64>,
    /// Compliant settle: when contact was confirmed and the thrust measured then (N),
    /// and since when the vehicle is at rest on the surface.
    contact_at: Option<(f64, f64)>,
    rest_since_s: Option<f64>,
    /// Swing damping on the feet (μ = 0; [`swing`]) and the resting attitude its
    /// pulses tip from.
    swing: Option<SwingDamper>,
    swing_rest_attitude: Matrix3<f64>,
    /// Lateral re-target of the creep (see [`Controller::lateral_retarget_rad`]): δ shift, rad.
    delta_shift_rad: f64,
    /// Low-passed commanded thrust of the tethered flight (the measured hover
    /// thrust, not the believed model's), N.
    thrust_lp_n: Option<f64>,
    /// Free-flight reference and when it started.
    path: PositionSpline,
    path_start_s: f64,
    taut_since_s: Option<f64>,
    /// Since when the approach has held the pre-hook point (see [`Self::hook_ready`]).
    hook_ready_since_s: Option<f64>,
    /// The stretch flies its last, radial leg.
    stretch_final_leg: bool,
    slack_since_s: Option<f64>,
    /// ∫(q_d − q) dt of the tethered phases, and the time of the last step.
    q_integral: Vector2<f64>,
    /// ∫(ϑ_A,d − ϑ_A) dt of the tethered phases (`TetherFeedback::ThetaIntegral`), rad s.
    theta_integral: f64,
    /// ∫(p_d − p) dt of the free-flight position loop, m s.
    pos_integral: Vector3<f64>,
    last_t_s: Option<f64>,
    /// Sign of φ's change along the landing spline (the way into the slope).
    approach_sign: f64,
    started: bool,
    /// Restarted mid-mission: the first step plans from the measured flat output to
    /// the touchdown target and enters `Land` (see [`Controller::resuming`]).
    resume: bool,
    last_output: Option<ControlOutput>,
    /// The feed-forward rate's last nominal attitude (see [`Spline::sample_cached`]).
    rate_cache: RateCache,
    /// The last [`Controller::link`]: (position, velocity, anchor) and its link.
    link_memo: std::cell::Cell<Option<LinkMemo>>,
    rejected_nonfinite: u64,
    /// How far the taut re-anchor moved the believed anchor, m.
    taut_reanchor_m: f64,
    abort_reason: Option<&'static str>,
    /// The operator asked for the abort ([`Controller::request_abort`]).
    abort_requested: bool,
    /// An abort on the ground before liftoff ([`Controller::ground_abort`]): the
    /// spin-up's thrust ramped back to idle from (mission time, thrust, ramp
    /// duration), then the motors cut.
    spin_down: Option<(f64, f64, f64)>,
    /// Age of the newest mocap correction behind the next step's state, s
    /// ([`Controller::set_mocap_age`]; `None`: not known, no mocap-loss rule).
    mocap_age_s: Option<f64>,
    /// The autopilot reports itself armed in OFFBOARD ([`Controller::set_autopilot_armed`];
    /// `None`: not known, e.g. the sim's shared-memory plant: no arm gate).
    autopilot_armed: Option<bool>,
    /// The full maneuver's wait: the autopilot was seen disarmed after the landing's
    /// cut, so the rest of the wait is armed at idle.
    cut_confirmed: bool,
    /// Since when a due spin-up waits for the autopilot to report armed, mission time.
    arm_wait_since_s: Option<f64>,
    last_plan: Option<FeasibilityReport>,
    last_infeasible: Option<Infeasible>,
    /// On the ground before a takeoff: the low-passed resting pose.
    rest: Option<RestPose>,
    spin_up_plan: Option<SpinUpPlan>,
    /// The takeoff's mass estimate from the liftoff thrust, kg (believed, estimated).
    liftoff_mass: Option<(f64, f64)>,
    /// The configured tension of the tethered hover (`landing.hover_tension_n`), N.
    hover_tension_n: f64,
}

impl Controller {
    /// Builds the controller for a vehicle model, slope and tether (what the
    /// controller believes; the plant may differ) and plans the first phase.
    pub fn new(
        vehicle: &VehicleParams,
        slope: &SlopeParams,
        tether: &TetherParams,
        landing: &LandingParams,
        params: &ControllerParams,
        scenario: Scenario,
    ) -> Result<Self, ControllerError> {
        let analysis = analyze(vehicle, slope, tether, Vector3::from(landing.point_m))?;
        let model = TetherModel::from_analysis(vehicle.mass_kg, tether.length_m, &analysis);
        let yaw = slope.azimuth_deg.to_radians() + landing.yaw_offset_deg.to_radians();
        let (y_hover, _, _, _) = tethered_hover(
            &model,
            landing.hover_elevation_deg.to_radians(),
            landing.hover_tension_n,
            yaw,
        );
        if landing.hover_tension_n.is_nan() || landing.hover_tension_n <= 0.0 {
            return Err(ControllerError::BadHover(landing.hover_elevation_deg));
        }
        let (y_land, land_attitude, land_thrust_n) =
            landing_target(vehicle, tether, landing, &analysis, &model, yaw);
        let phase = scenario.initial_phase();
        let spline = match scenario {
            Scenario::Landing | Scenario::Full => Spline::hold(y_hover),
            Scenario::Takeoff => Spline::hold(y_land),
        };
        Ok(Self {
            params: params.clone(),
            analysis,
            model,
            believed: (
                vehicle.clone(),
                slope.clone(),
                tether.clone(),
                landing.clone(),
            ),
            survey_leg: None,
            survey_done: params.survey_s() <= 0.0 || scenario == Scenario::Takeoff,
            takeoff_surveyed: false,
            fit: AnchorFit::default(),
            geometry_estimate: None,
            inertia: vehicle.inertia(),
            allocator: Allocator::new(vehicle),
            feet_body_m: vehicle.lander_positions_body_m(),
            idle_thrust_n: 4.0 * vehicle.idle_rotor_thrust_n(),
            max_rotor_thrust_n: vehicle.max_rotor_thrust_n,
            scenario,
            landing_duration_s: landing.duration_s,
            takeoff_duration_s: landing.takeoff_duration_s,
            y_hover,
            y_land,
            land_attitude,
            land_thrust_n,
            phase,
            phase_start_s: 0.0,
            spline,
            spline_start_s: 0.0,
            contact_since_s: None,
            contact_at: None,
            rest_since_s: None,
            swing: None,
            swing_rest_attitude: Matrix3::identity(),
            delta_shift_rad: 0.0,
            thrust_lp_n: None,
            path: PositionSpline {
                start: Vector3::zeros(),
                end: Vector3::zeros(),
                duration_s: 1.0,
                yaw_rad: yaw,
            },
            path_start_s: 0.0,
            taut_since_s: None,
            hook_ready_since_s: None,
            stretch_final_leg: false,
            slack_since_s: None,
            q_integral: Vector2::zeros(),
            theta_integral: 0.0,
            pos_integral: Vector3::zeros(),
            last_t_s: None,
            approach_sign: -1.0,
            started: false,
            resume: false,
            last_output: None,
            rate_cache: RateCache::default(),
            link_memo: std::cell::Cell::new(None),
            rejected_nonfinite: 0,
            taut_reanchor_m: 0.0,
            abort_reason: None,
            abort_requested: false,
            spin_down: None,
            mocap_age_s: None,
            autopilot_armed: None,
            cut_confirmed: false,
            arm_wait_since_s: None,
            last_plan: None,
            last_infeasible: None,
            rest: None,
            spin_up_plan: None,
            liftoff_mass: None,
            hover_tension_n: landing.hover_tension_n,
        })
    }

    pub fn analysis(&self) -> &LandingAnalysis {
        &self.analysis
    }
    pub fn model(&self) -> &TetherModel {
        &self.model
    }
    pub fn phase(&self) -> Phase {
        self.phase
    }
    pub fn hover_output(&self) -> FlatOutput {
        self.y_hover
    }
    pub fn landing_output(&self) -> FlatOutput {
        self.y_land
    }
    /// Replaces the believed anchor position (a measured anchor with its error);
    /// the landing point and touchdown position move with it.
    pub fn set_anchor_belief(&mut self, anchor_world_m: Vector3<f64>) {
        let shift = anchor_world_m - self.model.anchor_world_m;
        self.model.anchor_world_m = anchor_world_m;
        self.analysis.anchor_world_m += shift;
        self.analysis.landing_point_world_m += shift;
        self.analysis.touchdown_pos_world_m += shift;
    }
    /// What the geometry survey found, once it has flown.
    pub fn geometry_estimate(&self) -> Option<&GeometryEstimate> {
        self.geometry_estimate.as_ref()
    }

    /// Replaces the believed slope tilt and anchor (the survey's estimates): the
    /// landing analysis, touchdown target, attitude and thrust follow. The anchor
    /// frame F_A does not depend on the tilt (z_A = z_W, y_A = y_S), so the flat
    /// outputs keep their meaning; the landing point moves with the anchor as in
    /// [`Controller::set_anchor_belief`].
    pub fn set_geometry_belief(
        &mut self,
        tilt_deg: f64,
        anchor_world_m: Vector3<f64>,
    ) -> Result<(), ControllerError> {
        let (vehicle, slope, tether, landing) = &self.believed;
        let slope = SlopeParams {
            tilt_deg,
            ..slope.clone()
        };
        let analysis = analyze(vehicle, &slope, tether, Vector3::from(landing.point_m))?;
        let model = TetherModel::from_analysis(self.model.mass_kg, self.model.length_m, &analysis);
        let yaw = self.y_land[3];
        let (y_land, land_attitude, land_thrust_n) =
            landing_target(vehicle, tether, landing, &analysis, &model, yaw);
        self.believed.1 = slope;
        self.analysis = analysis;
        self.model = model;
        self.y_land = y_land;
        self.land_attitude = land_attitude;
        self.land_thrust_n = land_thrust_n;
        self.link_memo.set(None);
        self.set_anchor_belief(anchor_world_m);
        Ok(())
    }

    /// Flies the next leg of the geometry survey, or, after the last, fits the
    /// anchor and the tilt and adopts them. Returns whether a leg is being flown
    /// (false: the survey is over, or a leg was infeasible and nothing was fitted).
    fn survey_next_leg(&mut self, s: &VehicleState) -> bool {
        let k = self.survey_leg.map_or(0, |k| k + 1);
        if k < SURVEY_LEGS.len() {
            let a = self.params.survey_amplitude_deg.to_radians();
            let (dphi, ddelta) = SURVEY_LEGS[k];
            let mut y = self.y_hover;
            y[0] += dphi * a;
            y[1] += ddelta * a;
            if self.plan(s, y, self.params.survey_leg_s).is_ok() {
                self.survey_leg = Some(k);
                return true;
            }
            // An infeasible leg: go on with the belief.
        } else {
            self.adopt_survey();
        }
        self.survey_leg = None;
        self.survey_done = true;
        false
    }

    /// The landing's survey: its next leg, or after it the landing.
    fn next_survey_leg(&mut self, s: &VehicleState) {
        if !self.survey_next_leg(s) {
            self.plan_landing(s);
        }
    }

    /// The survey of the hover after a takeoff (docs/design.md §4): its next leg,
    /// or after it the spline to the hover about the fitted anchor (`survey_leg_s`;
    /// the takeoff phase ends with it, so the tethered hover is the surveyed one).
    fn next_takeoff_survey_leg(&mut self, s: &VehicleState) {
        if self.survey_next_leg(s) {
            return;
        }
        let (y, d) = (self.y_hover, self.params.survey_leg_s);
        match self.plan(s, y, d) {
            Ok(()) => {}
            Err(_) => self.abort(s, "spline to the surveyed hover infeasible"),
        }
    }

    /// The survey's fit: the anchor, then the tilt it implies (within three times
    /// the configured tilt uncertainty of the belief, at least 1°).
    fn adopt_survey(&mut self) {
        let p = &self.params;
        let prior = self.model.anchor_world_m;
        let Some(anchor) = self.fit.fit(
            self.model.length_m,
            &prior,
            p.anchor_uncertainty_m.max(1e-3),
            FIT_NOISE_M,
        ) else {
            return;
        };
        // Never believe a fit further off than the configured uncertainty allows.
        if (anchor - prior).norm() > 3.0 * p.anchor_uncertainty_m.max(0.01) {
            return;
        }
        let (vehicle, slope, tether, landing) = &self.believed;
        let range = (3.0 * p.tilt_uncertainty_deg).max(1.0);
        let prior_tilt = slope.tilt_deg;
        let tilt = tilt_from_anchor(
            vehicle,
            slope,
            tether,
            &Vector3::from(landing.point_m),
            &anchor,
            range,
        )
        .unwrap_or(prior_tilt);
        if self.set_geometry_belief(tilt, anchor).is_ok() {
            self.geometry_estimate = Some(GeometryEstimate {
                anchor_world_m: anchor,
                prior_anchor_world_m: prior,
                tilt_deg: tilt,
                prior_tilt_deg: prior_tilt,
                points: self.fit.len(),
            });
        }
    }

    /// Attitude of the vehicle landed on the slope (z_R = −z_S, the planned yaw).
    pub fn landed_attitude(&self) -> Matrix3<f64> {
        self.land_attitude
    }
    /// The thrust the controller aims at during touchdown, N (below the Cond.5 bound).
    pub fn touchdown_thrust_n(&self) -> f64 {
        self.land_thrust_n
    }
    /// What the last settle's swing damping did (`None`: it did not run).
    pub fn swing_summary(&self) -> Option<SwingSummary> {
        self.swing.map(|d| d.summary())
    }
    pub fn rejected_nonfinite(&self) -> u64 {
        self.rejected_nonfinite
    }
    pub fn abort_reason(&self) -> Option<&'static str> {
        self.abort_reason
    }
    /// Why the last rejected spline was infeasible.
    pub fn last_infeasible(&self) -> Option<Infeasible> {
        self.last_infeasible
    }
    /// Feasibility of the last planned spline.
    pub fn last_plan(&self) -> Option<FeasibilityReport> {
        self.last_plan
    }

    fn limits(&self, vehicle_min: f64, vehicle_max: f64) -> FeasibilityLimits {
        FeasibilityLimits {
            min_tension_n: self.params.min_tension_n,
            min_rotor_thrust_n: vehicle_min,
            max_rotor_thrust_n: vehicle_max,
            torque_margin: self.params.torque_margin,
        }
    }

    /// The operator's abort: at the next step the mission aborts as it does on its
    /// own (back to the tethered hover, or a free-flight hold with a slack tether),
    /// reason "operator abort". Ignored from the touchdown to the landing's motors
    /// off (`Settle`, a landing's `MotorsOff`) and while already aborted. On the
    /// ground before a takeoff (`SpinUp`, or the `MotorsOff` before it) it is the
    /// ground abort ([`Controller::ground_abort`]): the takeoff does not happen.
    pub fn request_abort(&mut self) {
        self.abort_requested = true;
    }

    /// The age of the newest mocap correction behind the state of the next
    /// [`Controller::step`] (`None`: unknown, e.g. flying on the true state). Older
    /// than `mocap_loss_abort_s` in flight, the mission aborts as on its own
    /// (reason "mocap lost"), in the same phases as [`Controller::request_abort`].
    pub fn set_mocap_age(&mut self, age_s: Option<f64>) {
        self.mocap_age_s = age_s;
    }

    /// Whether the autopilot reports itself armed in OFFBOARD before the next
    /// [`Controller::step`] (`None`: not known, no gate). Known, a spin-up begins only
    /// once it is armed (the whole ramp runs on turning rotors); not armed
    /// [`ARM_WAIT_S`] after the spin-up was due, the ground abort (reason "autopilot not
    /// armed"). In the full maneuver's wait the motors stay cut until the autopilot
    /// reports the landing's cut (disarmed), then the wait is armed at idle so the
    /// bridge re-arms before the spin-up: the mission's own planned step after its own
    /// cut (the bridge never re-arms after the autopilot or a pilot disarmed,
    /// docs/design.md §5).
    pub fn set_autopilot_armed(&mut self, armed: Option<bool>) {
        self.autopilot_armed = armed;
    }

    /// For a controller restarted during a landing (its process died and came back):
    /// the first step plans a spline from the measured flat output to the touchdown
    /// target (landing duration) and enters `Land`, instead of starting from the hover.
    /// Restarted before the hover's end (mission time < `hover_before_s`), it goes on
    /// hovering and lands when the controller that died would have.
    /// Only the landing scenario resumes; others ignore it.
    pub fn resuming(mut self) -> Self {
        self.resume = self.scenario == Scenario::Landing;
        // The survey of the controller that died is lost: land on the belief, on time.
        self.survey_done |= self.resume;
        self
    }

    fn enter(&mut self, phase: Phase, t_s: f64) {
        self.phase = phase;
        self.phase_start_s = t_s;
    }

    /// Flat output of the current state.
    fn measured_output(&self, s: &VehicleState) -> FlatOutput {
        let link = self.link(s);
        let z_r: Vector3<f64> = s.world_from_body.column(2).into();
        let x_b: Vector3<f64> = s.world_from_body.column(0).into();
        Vector4::new(
            link.q.x,
            link.q.y,
            theta_a(&self.model.world_from_anchor, &z_r),
            x_b.y.atan2(x_b.x),
        )
    }

    /// Plans a spline from the current flat output; on an infeasible plan, aborts.
    fn plan(
        &mut self,
        s: &VehicleState,
        target: FlatOutput,
        duration_s: f64,
    ) -> Result<(), Infeasible> {
        let mut start = self.measured_output(s);
        // Keep the planned yaw: it is free (Sec. V-C) and the measured one is noisy.
        let current = self.spline.eval(s.t_s - self.spline_start_s).0;
        start[3] = current[3];
        if self.params.tether_feedback == TetherFeedback::ThetaIntegral
            && self.theta_integral != 0.0
        {
            // The measured ϑ_A already carries the correction: start from the
            // uncorrected reference, or the correction would be added twice.
            start[2] = current[2];
        }
        let spline = Spline::new(start, target, duration_s);
        let (fmin, fmax) = (self.idle_thrust_n / 4.0, self.max_rotor_thrust_n);
        let report = check_feasibility(&spline, &self.model, &self.limits(fmin, fmax))
            .inspect_err(|e| {
                self.last_infeasible = Some(*e);
            })?;
        self.last_plan = Some(report);
        self.spline = spline;
        self.spline_start_s = s.t_s;
        Ok(())
    }

    /// On the ground before liftoff (docs/design.md §4): a spin-up's thrust ramps
    /// back to idle at the rate it came up (its elapsed part of `spin_up_s`), with
    /// the touchdown attitude, then the motors are cut (`MotorsOff`, not armed) and
    /// stay off: the vehicle never leaves the surface and no takeoff follows.
    fn ground_abort(&mut self, s: &VehicleState, reason: &'static str) {
        self.abort_reason = Some(reason);
        let thrust = self
            .last_output
            .filter(|o| o.armed && self.phase == Phase::SpinUp)
            .map_or(0.0, |o| o.thrust_n);
        let ramp_s = (s.t_s - self.phase_start_s).clamp(0.0, self.params.spin_up_s);
        self.spin_down =
            (thrust > self.idle_thrust_n && ramp_s > 0.0).then_some((s.t_s, thrust, ramp_s));
        self.enter(Phase::MotorsOff, s.t_s);
    }

    /// On the ground waiting for, or in, the spin-up of a takeoff.
    fn before_liftoff(&self) -> bool {
        self.phase == Phase::SpinUp
            || (self.phase == Phase::MotorsOff
                && self.scenario != Scenario::Landing
                && self.abort_reason.is_none())
    }

    fn abort(&mut self, s: &VehicleState, reason: &'static str) {
        self.abort_reason = Some(reason);
        let free_flight = matches!(
            self.phase,
            Phase::Approach | Phase::Hook | Phase::Stretch | Phase::FreeHover
        );
        if free_flight || self.link_radius_m(s) < self.model.length_m - self.params.slack_abort_m {
            // No taut tether to hover on: hold the position in free flight.
            self.enter(Phase::FreeHover, s.t_s);
            self.fly_to(s, s.pos_world_m, 1.0);
            return;
        }
        self.enter(Phase::Abort, s.t_s);
        let y = self.y_hover;
        if self.plan(s, y, self.params.abort_duration_s).is_err() {
            // Cannot plan a way back: hold where we are.
            self.spline = Spline::hold(self.measured_output(s));
            self.spline_start_s = s.t_s;
        }
    }

    /// The link seen from the believed anchor for state `s`.
    fn link(&self, s: &VehicleState) -> crate::kinematics::LinkState {
        // The phase machine and the step ask for the same state's link: computed
        // once per (position, velocity, anchor).
        if let Some((pos, vel, anchor, link)) = self.link_memo.get() {
            if pos == s.pos_world_m && vel == s.vel_world_mps && anchor == self.model.anchor_world_m
            {
                return link;
            }
        }
        let link = link_state(
            &s.pos_world_m,
            &s.vel_world_mps,
            &self.model.anchor_world_m,
            &self.model.world_from_anchor,
            self.model.length_m,
        );
        self.link_memo.set(Some((
            s.pos_world_m,
            s.vel_world_mps,
            self.model.anchor_world_m,
            link,
        )));
        link
    }

    fn link_radius_m(&self, s: &VehicleState) -> f64 {
        (s.pos_world_m - self.model.anchor_world_m).norm()
    }

    /// On a link known to be taut: moves the believed anchor along the link so the
    /// vehicle is the cable's length from it (at most `taut_reanchor_max_m`). The
    /// radial part of an anchor (or attachment) error is what the slack detector and
    /// the radial hold see; the tangential part the survey fits later.
    fn reanchor_on_taut_link(&mut self, s: &VehicleState) {
        let max = self.params.taut_reanchor_max_m;
        let d = s.pos_world_m - self.model.anchor_world_m;
        let r = d.norm();
        if max <= 0.0 || r < 1e-6 {
            return;
        }
        let shift = ((r - self.model.length_m).clamp(-max, max)) * d / r;
        self.taut_reanchor_m = shift.norm();
        self.set_anchor_belief(self.model.anchor_world_m + shift);
    }

    /// How far [`Self::reanchor_on_taut_link`] moved the believed anchor, m.
    pub fn taut_reanchor_m(&self) -> f64 {
        self.taut_reanchor_m
    }

    /// A free-flight line from the current position to `target`.
    fn fly_to(&mut self, s: &VehicleState, target: Vector3<f64>, speed_mps: f64) {
        self.path =
            PositionSpline::at_speed(s.pos_world_m, target, speed_mps, 1.0, self.y_hover[3]);
        self.path_start_s = s.t_s;
    }

    /// Vehicle positions that put the hanging hook (l below the vehicle) just
    /// downhill of the anchor cable and just past it.
    fn hook_waypoints(&self) -> (Vector3<f64>, Vector3<f64>) {
        let x_a: Vector3<f64> = self.model.world_from_anchor.column(0).into();
        let above = self.model.anchor_world_m + self.model.length_m * Vector3::z();
        (
            above + self.params.hook_lead_m * x_a,
            above - 0.03 * x_a - self.params.hook_drop_m * Vector3::z(),
        )
    }

    /// The hook pass begins once the free-flight loop has held the pre-hook point
    /// within `hook_ready_error_m` for `hook_ready_hold_s`: its integral has then
    /// taken up the mass and thrust errors, which otherwise keep the vehicle
    /// centimetres high and sweep the hanging hook over the bar (a believed mass
    /// 17 % high flew the pass 8-12 cm high). After `hook_ready_timeout_s` the pass
    /// begins anyway (a miss ends in the free hover).
    fn hook_ready(&mut self, s: &VehicleState, in_path: f64) -> bool {
        let p = &self.params;
        let held = (s.pos_world_m - self.path.end).norm() <= p.hook_ready_error_m;
        if !held {
            self.hook_ready_since_s = None;
        } else if self.hook_ready_since_s.is_none() {
            self.hook_ready_since_s = Some(s.t_s);
        }
        let ready = self
            .hook_ready_since_s
            .is_some_and(|since| s.t_s - since >= p.hook_ready_hold_s);
        ready || in_path >= self.path.duration_s + p.hook_ready_timeout_s
    }

    /// The end of the stretch's first leg: inside the sphere, in the hover's direction.
    fn stretch_inside(&self) -> Vector3<f64> {
        let d = link_dir_world(
            &Vector2::new(self.y_hover[0], self.y_hover[1]),
            &self.model.world_from_anchor,
        );
        self.model.anchor_world_m + (self.model.length_m - self.params.stretch_inside_m) * d
    }

    /// A point outside the sphere of radius l in the direction of the tethered hover.
    fn stretch_target(&self) -> Vector3<f64> {
        let d = link_dir_world(
            &Vector2::new(self.y_hover[0], self.y_hover[1]),
            &self.model.world_from_anchor,
        );
        self.model.anchor_world_m + (self.model.length_m + self.params.stretch_margin_m) * d
    }

    /// Plans the landing spline from the current reference to `land_standoff_m` short
    /// of the touchdown output and enters `Land` (or aborts).
    fn plan_landing(&mut self, s: &VehicleState) {
        let start_phi = self.measured_output(s)[0];
        self.approach_sign = if self.y_land[0] >= start_phi {
            1.0
        } else {
            -1.0
        };
        let mut y = self.y_land;
        let short_rad = self.params.land_standoff_m / self.model.length_m;
        // Never short of the start: a vehicle that is already that close creeps.
        y[0] -= self.approach_sign * short_rad.min((self.y_land[0] - start_phi).abs());
        match self.plan(s, y, self.spline_duration(Phase::Land)) {
            Ok(()) => self.enter(Phase::Land, s.t_s),
            Err(_) => self.abort(s, "landing spline infeasible"),
        }
    }

    /// Whether the settle thrust is held below the Cond.5 bound: once the surface
    /// holds the vehicle. Before, it still hovers on the tether and needs its full
    /// inclined-hover thrust: a cap from a believed mass that is too small would drop
    /// it onto a surface that is not where it is believed to be.
    fn settle_capped(&self, _t_s: f64) -> bool {
        self.contact_since_s.is_some() || self.contact_at.is_some()
    }

    /// The settle's thrust cap at `t_s`: below the Cond.5 bound of the believed
    /// model, and once contact is confirmed ramped from the thrust measured at
    /// contact down to `settle_end_thrust_fraction` of it (docs/design.md §4).
    fn settle_cap_n(&self, t_s: f64) -> f64 {
        let p = &self.params;
        let believed = p.settle_thrust_fraction * self.analysis.max_touchdown_thrust_n;
        match self.contact_at {
            Some((t0, measured)) => {
                let tau = if p.settle_ramp_s > 0.0 {
                    ((t_s - t0) / p.settle_ramp_s).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                // Smooth in and out: no step in the load on the feet.
                let w = tau * tau * (3.0 - 2.0 * tau);
                let start = measured.min(believed);
                start * (1.0 - w * (1.0 - p.settle_end_thrust_fraction))
            }
            None => self.thrust_lp_n.map_or(believed, |m| m.min(believed)),
        }
    }

    /// The δ shift that puts the touchdown where the tether's true direction holds
    /// the vehicle, rad. The δ integral at the end of the landing spline carries the
    /// lateral force the believed model misses; at rest on the taut tether that is
    /// mostly the tension's part f_L·Δ/l from a lateral anchor error Δ, and on a
    /// surface without friction the vehicle comes to rest below the true anchor.
    fn lateral_retarget_rad(&self) -> f64 {
        let p = &self.params;
        let g = &p.outer;
        let l = self.model.length_m;
        let tension_n = self.analysis.tension_n;
        // Without a tension worth the name (a flat or nearly flat slope) nothing holds
        // the vehicle laterally and the integral is other errors: no shift.
        let held = tension_n.is_finite() && tension_n >= p.min_tension_n.max(0.1);
        if p.lateral_retarget_gain == 0.0 || !held {
            return 0.0;
        }
        let correction_radps2 =
            (g.ki[1] * self.q_integral.y).clamp(-g.integral_limit, g.integral_limit);
        // The integral's q̈ cancels the missed force: l·q̈ = −f_L Δ / (l m), so the
        // rest point is Δ/l = −l q̈ m / f_L away in δ. At most the configured anchor
        // uncertainty: the other lateral errors (an attitude bias) feed the integral too.
        let shift =
            -p.lateral_retarget_gain * l * correction_radps2 * self.model.mass_kg / tension_n;
        let max = p.anchor_uncertainty_m / l;
        if shift.is_finite() {
            shift.clamp(-max, max)
        } else {
            0.0
        }
    }

    /// Seconds the reference has been creeping beyond the end of the landing spline.
    fn creep_time_s(&self, t_s: f64) -> f64 {
        (t_s - self.spline_start_s - self.spline.duration_s).max(0.0)
    }

    /// How far the reference creeps beyond the end of the landing spline, m.
    fn creep_limit_m(&self) -> f64 {
        self.params.land_standoff_m + self.params.creep_budget_m(self.model.length_m)
    }

    /// φ of the creeping touchdown reference at `t_s`.
    fn creep_reference_phi(&self, t_s: f64) -> f64 {
        let p = &self.params;
        let creep_m = (self.creep_time_s(t_s) * p.creep_speed_mps).min(self.creep_limit_m());
        self.spline.eval(t_s - self.spline_start_s).0[0]
            + self.approach_sign * creep_m / self.model.length_m
    }

    /// Whether this phase flies on the tether (and a slack tether is a fault).
    fn tethered_flight(&self) -> bool {
        matches!(
            self.phase,
            Phase::Hover | Phase::Land | Phase::Takeoff | Phase::TetheredHover | Phase::Abort
        )
    }

    /// Largest gap between a lander foot and the slope plane, m.
    fn lander_gap_m(&self, s: &VehicleState) -> f64 {
        let n = self.analysis.frames.z_s();
        let p_l = self.analysis.landing_point_world_m;
        let mut gap = f64::NEG_INFINITY;
        for foot in &self.feet_body_m {
            gap = gap.max(n.dot(&(s.pos_world_m + s.world_from_body * foot - p_l)));
        }
        gap
    }

    /// Advances the phase machine.
    fn update_phase(&mut self, s: &VehicleState) {
        let t = s.t_s;
        let in_phase = t - self.phase_start_s;
        let p = &self.params;
        if self.tethered_flight() && self.link_radius_m(s) < self.model.length_m - p.slack_abort_m {
            let since = *self.slack_since_s.get_or_insert(t);
            if t - since >= 0.1 {
                self.slack_since_s = None;
                self.abort(s, "tether went slack");
                return;
            }
        } else {
            self.slack_since_s = None;
        }
        let in_path = t - self.path_start_s;
        let hook_ready = self.phase == Phase::Approach
            && in_path >= self.path.duration_s + 0.5
            && self.hook_ready(s, in_path);
        let p = &self.params;
        let transition = if self.spline.start == self.spline.end {
            0.0
        } else {
            self.spline.duration_s
        };
        match self.phase {
            Phase::Approach if hook_ready => {
                let (_, pass) = self.hook_waypoints();
                let speed = p.hook_speed_mps;
                self.fly_to(s, pass, speed);
                self.enter(Phase::Hook, t);
            }
            Phase::Hook if in_path >= self.path.duration_s => {
                let (target, speed) = (self.stretch_inside(), p.stretch_speed_mps);
                self.fly_to(s, target, speed);
                self.stretch_final_leg = false;
                self.taut_since_s = None;
                self.enter(Phase::Stretch, t);
            }
            Phase::Stretch if !self.stretch_final_leg && in_path >= self.path.duration_s => {
                let (target, speed) = (self.stretch_target(), p.stretch_final_speed_mps);
                self.fly_to(s, target, speed);
                self.stretch_final_leg = true;
            }
            Phase::Stretch if self.stretch_final_leg => {
                // Taut: at the sphere, and held back from the stretch target by the
                // cable (a position error no free vehicle would keep).
                let r = self.link_radius_m(s);
                let held_back = (self.path.end - s.pos_world_m).norm() > 0.3 * p.stretch_margin_m;
                let taut = in_path >= self.path.duration_s
                    && r >= self.model.length_m - p.taut_margin_m
                    && held_back;
                if taut {
                    let since = *self.taut_since_s.get_or_insert(t);
                    if t - since >= p.taut_hold_s {
                        self.reanchor_on_taut_link(s);
                        let p = &self.params;
                        let (y, d) = (self.y_hover, p.tether_transition_s);
                        // The spline starts from the flat output at t0 (Sec. V-C).
                        self.spline = Spline::hold(self.measured_output(s));
                        self.spline_start_s = t;
                        match self.plan(s, y, d) {
                            Ok(()) => self.enter(Phase::Hover, t),
                            Err(_) => self.abort(s, "spline to the tethered hover infeasible"),
                        }
                    }
                } else {
                    self.taut_since_s = None;
                    if in_path > self.path.duration_s + 2.0 {
                        self.abort(s, "hook missed: the link never became taut");
                    }
                }
            }
            Phase::Hover
                if self.survey_leg.is_some()
                    && t - self.spline_start_s >= self.spline.duration_s =>
            {
                self.next_survey_leg(s)
            }
            // A survey leg is being flown.
            Phase::Hover if self.survey_leg.is_some() => {}
            Phase::Hover
                if !self.survey_done && in_phase >= p.hover_s() - p.survey_s() + transition =>
            {
                self.fit.clear();
                self.next_survey_leg(s);
            }
            Phase::Hover if in_phase >= p.hover_s() + transition => self.plan_landing(s),
            Phase::Land => {
                let err = self.measured_output(s) - self.spline.eval(t - self.spline_start_s).0;
                if err[0].abs().max(err[1].abs()) > p.abort_error_deg.to_radians() {
                    self.abort(s, "tracking error too large");
                } else if t - self.spline_start_s >= self.spline.duration_s
                    || (t - self.spline_start_s >= 0.75 * self.spline.duration_s
                        && self.lander_gap_m(s) < 0.5 * p.touchdown_gap_m)
                {
                    // Spline done, or touching down on its final stretch: settle on the
                    // rest of it with the thrust below the Cond.5 bound.
                    self.enter(Phase::Settle, t);
                    self.contact_since_s = None;
                    self.contact_at = None;
                    self.delta_shift_rad = self.lateral_retarget_rad();
                }
            }
            Phase::Settle if self.contact_at.is_some() => {
                // Compliant settle: the thrust ramps down while the attitude loop only
                // damps; the motors are cut once the vehicle has come to rest on the
                // surface (speed and angular rate below their thresholds for settle_s).
                let (t0, _) = self.contact_at.unwrap_or((t, 0.0));
                let at_rest = s.vel_world_mps.norm() < p.settle_max_speed_mps
                    && s.rate_body_radps.norm() < p.settle_max_rate_dps.to_radians();
                let swinging = self.swinging();
                // The rest may take its timeout after the swing damping, too.
                let damped_at = self.swing.and_then(|d| d.done_at_s());
                let rest_from = (t0 + p.settle_ramp_s).max(damped_at.unwrap_or(f64::NEG_INFINITY));
                if t - t0 >= p.settle_ramp_s && at_rest && !swinging {
                    let since = *self.rest_since_s.get_or_insert(t);
                    if t - since >= p.settle_s {
                        self.enter(Phase::MotorsOff, t);
                    }
                } else {
                    self.rest_since_s = None;
                    if !swinging && t - rest_from >= p.settle_rest_timeout_s {
                        self.abort(s, "no rest on the surface after touchdown");
                    }
                }
            }
            Phase::Settle => {
                // Contact: the surface holds the vehicle back from the creeping
                // reference (no model of where the surface is needed).
                let link = self.link(s);
                let l = self.model.length_m;
                let lag_m = (self.creep_reference_phi(t) - link.q.x) * self.approach_sign * l;
                let still = link.q_dot.x.abs() * l < 0.01;
                if lag_m > p.contact_error_m && still {
                    let since = *self.contact_since_s.get_or_insert(t);
                    if t - since >= p.contact_confirm_s {
                        // Confirmed: the thrust of the hover just before contact.
                        let measured = self.thrust_lp_n.unwrap_or(self.land_thrust_n);
                        self.contact_at = Some((t, measured));
                        self.rest_since_s = None;
                        self.swing = self.swing_damper(s, t, measured);
                    }
                } else {
                    self.contact_since_s = None;
                    // One second past the end of the creep.
                    if self.creep_time_s(t) * p.creep_speed_mps
                        >= self.creep_limit_m() + p.creep_speed_mps
                    {
                        self.abort(s, "no touchdown after the landing spline");
                    }
                }
            }
            Phase::MotorsOff
                if self.abort_reason.is_none()
                    && ((self.scenario == Scenario::Takeoff
                        && in_phase >= p.motors_off_before_takeoff_s)
                        || (self.scenario == Scenario::Full
                            && in_phase >= p.full_motors_off_s)) =>
            {
                if self.autopilot_armed == Some(false) {
                    // Not armed yet: the spin-up waits (the ramp would run on stopped rotors).
                    let since = *self.arm_wait_since_s.get_or_insert(t);
                    if t - since >= ARM_WAIT_S {
                        self.ground_abort(s, "autopilot not armed");
                    }
                } else {
                    if self.params.liftoff_detect {
                        self.plan_spin_up(s);
                    }
                    self.enter(Phase::SpinUp, t);
                }
            }
            Phase::SpinUp => {
                let plan = self.spin_up_plan;
                let lifted = plan.is_some_and(|u| {
                    (s.pos_world_m - u.pos_world_m).dot(&u.normal) > LIFTOFF_DETECT_M
                        && s.vel_world_mps.dot(&u.normal) > LIFTOFF_MIN_SPEED_MPS
                });
                let limit_s = if plan.is_some() {
                    p.spin_up_s + SPIN_UP_EXTENSION_S
                } else {
                    p.spin_up_s
                };
                if !lifted && in_phase < limit_s {
                    return;
                }
                if let (true, Some(u), Some(out)) = (lifted, plan, self.last_output) {
                    // Lifted off: under a thrust ramp ρ the rise since the liftoff τ
                    // ago is ρτ³/6m, so τ = (6m·rise/ρ)^⅓ (the believed mass: τ goes
                    // with its cube root; the rise rate, 3·rise/τ, is too noisy on
                    // the estimate to divide by); the thrust then is the liftoff
                    // thrust, and the mass it carries at this pose follows from the
                    // model's force balance (∝ mass).
                    let rise = (s.pos_world_m - u.pos_world_m).dot(&u.normal);
                    let rate = self.spin_up_rate_nps(in_phase);
                    let tau = if rate > 0.0 {
                        (6.0 * self.model.mass_kg * rise / rate).cbrt().min(0.3)
                    } else {
                        0.0
                    };
                    let liftoff_n = (out.thrust_n - rate * tau).max(0.0);
                    let believed = self.model.mass_kg;
                    let estimate = (believed * liftoff_n / u.liftoff_model_n)
                        .clamp(0.5 * believed, 2.0 * believed);
                    self.model.mass_kg = estimate;
                    self.liftoff_mass = Some((believed, estimate));
                    // The hover's ϑ_A for the configured tension follows the mass
                    // (eq. 13's force balance): with the prior's, the ϑ_A feedback
                    // held the believed mass's attitude (1.9° off at +20 %). Only an
                    // estimate clearly off the prior moves it: the liftoff estimate
                    // is good to a few per cent (nominal: 0.6° of ϑ_A).
                    if (estimate / believed - 1.0).abs() > LIFTOFF_MASS_TRUST {
                        self.y_hover = tethered_hover(
                            &self.model,
                            self.y_hover[0],
                            self.hover_tension_n,
                            self.y_hover[3],
                        )
                        .0;
                    }
                }
                self.spline = Spline::hold(self.y_land);
                self.spline_start_s = t;
                let (y, d) = (self.y_hover, self.spline_duration(Phase::Takeoff));
                match self.plan(s, y, d) {
                    Ok(()) => self.enter(Phase::Takeoff, t),
                    Err(_) => self.abort(s, "takeoff spline infeasible"),
                }
            }
            Phase::Takeoff if t - self.spline_start_s < self.spline.duration_s => {}
            // The end of a leg of the survey after the takeoff.
            Phase::Takeoff if self.survey_leg.is_some() => self.next_takeoff_survey_leg(s),
            Phase::Takeoff if !self.takeoff_surveyed && p.takeoff_survey_s(self.scenario) > 0.0 => {
                self.takeoff_surveyed = true;
                self.fit.clear();
                self.next_takeoff_survey_leg(s);
            }
            Phase::Takeoff => self.enter(Phase::TetheredHover, t),
            _ => {}
        }
    }

    /// Before a spin-up, from the pose measured at rest on the slope: the attitude
    /// to hold (the real surface's normal, not the believed slope's) and the thrust
    /// at which the model predicts the liftoff at this pose. (Moving the believed
    /// anchor along the link so that the resting position is a tether length from
    /// it was measured too: it does not change the slide before liftoff, and it
    /// moves the hover after it further from the planned one — takeoff success at
    /// level 1 77.6 % instead of 88.2 %; not done.)
    fn plan_spin_up(&mut self, s: &VehicleState) {
        let rest = self.rest.unwrap_or(RestPose {
            pos_world_m: s.pos_world_m,
            z_body: s.world_from_body.column(2).into(),
        });
        let z = rest.z_body.normalize();
        let x_b: Vector3<f64> = s.world_from_body.column(0).into();
        let attitude = attitude_from_z_and_yaw(&z, x_b.y.atan2(x_b.x));
        let at_rest = VehicleState {
            t_s: s.t_s,
            pos_world_m: rest.pos_world_m,
            vel_world_mps: Vector3::zeros(),
            world_from_body: attitude,
            rate_body_radps: Vector3::zeros(),
        };
        let y = self.measured_output(&at_rest);
        let reference = FlatReference {
            q: Vector2::new(y[0], y[1]),
            theta_a_rad: y[2],
            yaw_rad: y[3],
            ..Default::default()
        };
        let liftoff_model_n = nominal_setpoint(&self.model, &reference)
            .map(|sp| sp.thrust_n)
            .filter(|f| f.is_finite() && *f > self.idle_thrust_n)
            .unwrap_or(self.land_thrust_n);
        self.spin_up_plan = Some(SpinUpPlan {
            pos_world_m: rest.pos_world_m,
            attitude,
            normal: -z,
            liftoff_model_n,
        });
        self.liftoff_mass = None;
    }

    /// The takeoff's mass from the liftoff thrust: (believed, estimated), kg.
    pub fn liftoff_mass_kg(&self) -> Option<(f64, f64)> {
        self.liftoff_mass
    }

    /// The spin-up's thrust `in_phase_s` after it began, N.
    fn spin_up_thrust_n(&self, in_phase_s: f64) -> f64 {
        let up = self.params.spin_up_s;
        let Some(u) = self.spin_up_plan else {
            let frac = (in_phase_s / up).clamp(0.0, 1.0);
            return self.idle_thrust_n + frac * (self.land_thrust_n - self.idle_thrust_n);
        };
        let f = u.liftoff_model_n;
        if in_phase_s < up {
            let frac = (in_phase_s / up).max(0.0);
            self.idle_thrust_n + frac * (SPIN_UP_FRACTION * f - self.idle_thrust_n)
        } else {
            let frac = SPIN_UP_FRACTION + LIFTOFF_RAMP_PER_S * (in_phase_s - up);
            frac.min(LIFTOFF_MAX_FRACTION) * f
        }
    }

    /// The spin-up's thrust rate `in_phase_s` after it began, N/s.
    fn spin_up_rate_nps(&self, in_phase_s: f64) -> f64 {
        let up = self.params.spin_up_s;
        match self.spin_up_plan {
            None => (self.land_thrust_n - self.idle_thrust_n) / up,
            Some(u) if in_phase_s < up => {
                (SPIN_UP_FRACTION * u.liftoff_model_n - self.idle_thrust_n) / up
            }
            Some(u) => LIFTOFF_RAMP_PER_S * u.liftoff_model_n,
        }
    }

    fn spline_duration(&self, phase: Phase) -> f64 {
        match phase {
            Phase::Takeoff => self.takeoff_duration_s,
            _ => self.landing_duration_s,
        }
    }

    /// One control step: the whole law, in a fixed order.
    pub fn step(&mut self, s: &VehicleState) -> ControlOutput {
        if !s.is_finite() {
            self.rejected_nonfinite += 1;
            return self
                .last_output
                .unwrap_or_else(|| self.stopped(Vector3::zeros()));
        }
        if !self.started {
            self.started = true;
            // The landing starts from a tethered hover: the link is taut.
            if self.scenario == Scenario::Landing && self.tethered_flight() {
                self.reanchor_on_taut_link(s);
            }
            self.phase_start_s = s.t_s;
            self.spline_start_s = s.t_s;
            if self.phase == Phase::Approach {
                let (pre_hook, _) = self.hook_waypoints();
                self.fly_to(s, pre_hook, self.params.approach_speed_mps);
            }
            if self.resume && s.t_s < self.params.hover_s() {
                // Restarted during the hover before the landing: the hover goes on
                // to the end the mission set for it (its clock is the mission's),
                // holding the planned output, as the controller that died did.
                self.phase_start_s = 0.0;
                self.spline_start_s = 0.0;
            } else if self.resume {
                self.spline = Spline::hold(self.measured_output(s));
                self.plan_landing(s);
            }
        }
        let abortable = !matches!(
            self.phase,
            Phase::Settle | Phase::MotorsOff | Phase::SpinUp | Phase::Abort | Phase::FreeHover
        );
        let requested = std::mem::take(&mut self.abort_requested);
        let mocap_lost = self
            .mocap_age_s
            .is_some_and(|a| a > self.params.mocap_loss_abort_s);
        if requested && abortable {
            self.abort(s, "operator abort");
        } else if requested && self.before_liftoff() {
            self.ground_abort(s, "operator abort");
        } else if abortable && mocap_lost {
            self.abort(s, "mocap lost");
        } else if self.phase == Phase::SpinUp && mocap_lost {
            self.ground_abort(s, "mocap lost");
        }
        if matches!(self.phase, Phase::Hover | Phase::Takeoff) && self.survey_leg.is_some() {
            // Taut flight of the survey: the positions for the anchor's sphere fit.
            if s.vel_world_mps.norm() < FIT_MAX_SPEED_MPS {
                self.fit.push(s.pos_world_m);
            }
        }
        if self.phase == Phase::MotorsOff && self.before_liftoff() {
            // At rest on the slope before a takeoff: its pose, low-passed.
            let z: Vector3<f64> = s.world_from_body.column(2).into();
            let dt = self
                .last_t_s
                .map_or(0.0, |t0| (s.t_s - t0).clamp(0.0, 0.01));
            let a = (dt / REST_LP_S).min(1.0);
            let rest = self.rest.get_or_insert(RestPose {
                pos_world_m: s.pos_world_m,
                z_body: z,
            });
            rest.pos_world_m += a * (s.pos_world_m - rest.pos_world_m);
            rest.z_body += a * (z - rest.z_body);
        }
        let phase_before = self.phase;
        self.update_phase(s);
        if self.phase != phase_before && matches!(self.phase, Phase::Hover | Phase::Takeoff) {
            // A new tethered flight starts from a fresh integral.
            self.q_integral = Vector2::zeros();
            self.theta_integral = 0.0;
        }
        let dt = self
            .last_t_s
            .map_or(0.0, |t0| (s.t_s - t0).clamp(0.0, 0.01));
        self.last_t_s = Some(s.t_s);
        let mut reference = self.spline.sample_cached(
            &self.model,
            s.t_s - self.spline_start_s,
            &mut self.rate_cache,
        );
        if self.phase == Phase::Settle {
            let p = &self.params;
            reference.q.x = self.creep_reference_phi(s.t_s);
            // The lateral re-target, smoothly over the first part of the creep.
            let tau = (self.creep_time_s(s.t_s) / RETARGET_S).clamp(0.0, 1.0);
            let w = tau * tau * (3.0 - 2.0 * tau);
            reference.q.y += w * self.delta_shift_rad;
            if tau < 1.0 && tau > 0.0 {
                reference.q_dot.y += 6.0 * tau * (1.0 - tau) / RETARGET_S * self.delta_shift_rad;
            }
            if self.creep_time_s(s.t_s) * p.creep_speed_mps < self.creep_limit_m()
                && self.creep_time_s(s.t_s) > 0.0
            {
                reference.q_dot.x = self.approach_sign * p.creep_speed_mps / self.model.length_m;
            }
        }
        // The link of this state, computed at most once per step.
        let mut link_once = None;
        if matches!(
            self.phase,
            Phase::Hover | Phase::Land | Phase::Takeoff | Phase::TetheredHover | Phase::Abort
        ) {
            let link = *link_once.get_or_insert_with(|| self.link(s));
            self.q_integral += (reference.q - link.q) * dt;
            if self.params.tether_feedback == TetherFeedback::ThetaIntegral {
                let z_r: Vector3<f64> = s.world_from_body.column(2).into();
                let theta = theta_a(&self.model.world_from_anchor, &z_r);
                self.theta_integral += (reference.theta_a_rad - theta) * dt;
            }
        }
        if self.params.tether_feedback == TetherFeedback::ThetaIntegral
            && self.params.theta_ki > 0.0
        {
            // Outer correction of the tension command: the reference ϑ_A moves until
            // the measured ϑ_A meets the desired one; frozen (not reset) in contact.
            let lim = self.params.theta_correction_max_deg.to_radians();
            let ki = self.params.theta_ki;
            self.theta_integral = self.theta_integral.clamp(-lim / ki, lim / ki);
            if !matches!(self.phase, Phase::MotorsOff | Phase::SpinUp) {
                reference.theta_a_rad += ki * self.theta_integral;
            }
        }
        // Frozen (not reset) while in contact, so it cannot wind up against the slope.
        let g = &self.params.outer;
        let lim = g.integral_limit;
        reference.q_ddot_correction = Vector2::new(
            (g.ki[0] * self.q_integral.x).clamp(-lim, lim),
            (g.ki[1] * self.q_integral.y).clamp(-lim, lim),
        );
        // Anti-windup: keep the state where the clamp holds.
        for k in 0..2 {
            if g.ki[k] > 0.0 {
                self.q_integral[k] = self.q_integral[k].clamp(-lim / g.ki[k], lim / g.ki[k]);
            }
        }
        if self.phase == Phase::MotorsOff
            && self.scenario == Scenario::Full
            && self.autopilot_armed == Some(false)
        {
            self.cut_confirmed = true;
        }
        let out = match self.phase {
            Phase::MotorsOff => match self.spin_down {
                Some((t0, thrust0, ramp_s)) if s.t_s - t0 < ramp_s => {
                    let frac = ((s.t_s - t0) / ramp_s).clamp(0.0, 1.0);
                    let thrust = thrust0 + frac * (self.idle_thrust_n - thrust0);
                    let att = self.spin_up_plan.map_or(self.land_attitude, |u| u.attitude);
                    self.actuate(s, thrust, &att, &Vector3::zeros(), 0.0, reference)
                }
                // A takeoff's wait before its spin-up: armed at idle on the ground (as
                // PX4 arms), so the autopilot is armed in OFFBOARD before the ramp; the
                // full maneuver's, once the autopilot reported the landing's cut.
                None if self.abort_reason.is_none()
                    && (self.scenario == Scenario::Takeoff
                        || (self.scenario == Scenario::Full && self.cut_confirmed)) =>
                {
                    // Holding the attitude it rests at (only damping): no torque
                    // against the surface toward the believed slope's attitude.
                    let att = if self.params.liftoff_detect {
                        s.world_from_body
                    } else {
                        self.land_attitude
                    };
                    let idle = self.idle_thrust_n;
                    self.actuate(s, idle, &att, &Vector3::zeros(), 0.0, reference)
                }
                _ => self.stopped(Vector3::zeros()),
            },
            Phase::Approach | Phase::Hook | Phase::Stretch | Phase::FreeHover => {
                let r = self.path.sample(s.t_s - self.path_start_s);
                let g = &self.params.position;
                self.pos_integral += (r.pos_world_m - s.pos_world_m) * dt;
                let lim = g.max_integral_mps2;
                let mut integral = Vector3::zeros();
                for k in 0..3 {
                    if g.ki[k] > 0.0 {
                        // Anti-windup: keep the state where the clamp holds.
                        self.pos_integral[k] =
                            self.pos_integral[k].clamp(-lim / g.ki[k], lim / g.ki[k]);
                        integral[k] = g.ki[k] * self.pos_integral[k];
                    }
                }
                let sp = position_control(
                    self.model.mass_kg,
                    g,
                    &s.pos_world_m,
                    &s.vel_world_mps,
                    &r,
                    &integral,
                );
                self.actuate(
                    s,
                    sp.thrust_n,
                    &sp.world_from_body,
                    &sp.rate_body_radps,
                    0.0,
                    reference,
                )
            }
            Phase::SpinUp => {
                let thrust = self.spin_up_thrust_n(s.t_s - self.phase_start_s);
                let att = self.spin_up_plan.map_or(self.land_attitude, |u| u.attitude);
                self.actuate(s, thrust, &att, &Vector3::zeros(), 0.0, reference)
            }
            _ => {
                let link = *link_once.get_or_insert_with(|| self.link(s));
                match outer_loop(&self.model, &self.params.outer, &link, &reference) {
                    Some(sp) if self.phase == Phase::Settle && self.settle_capped(s.t_s) => {
                        // In contact: thrust below the Cond.5 bound, and the attitude
                        // loop only damps, so the lander settles onto all its feet on
                        // the real surface instead of being held at the believed one;
                        // the swing damper's pulses tip it from its resting attitude.
                        let cmd = if self.swinging() {
                            self.swing_step(s, dt)
                        } else {
                            SwingCommand::Rest
                        };
                        let rest = self.swing_rest_attitude;
                        let (thrust_n, attitude) = match cmd {
                            SwingCommand::Rest => {
                                (sp.thrust_n.min(self.settle_cap_n(s.t_s)), s.world_from_body)
                            }
                            SwingCommand::Tilt {
                                angle_rad,
                                thrust_n,
                            } => {
                                let axis =
                                    nalgebra::Unit::new_normalize(self.analysis.frames.x_s());
                                let tilt = nalgebra::Rotation3::from_axis_angle(&axis, angle_rad);
                                (thrust_n, tilt.matrix() * rest)
                            }
                            SwingCommand::Return { thrust_n } => (thrust_n, rest),
                        };
                        self.actuate(
                            s,
                            thrust_n,
                            &attitude,
                            &Vector3::zeros(),
                            sp.nominal_tension_n,
                            reference,
                        )
                    }
                    Some(sp) => self.actuate(
                        s,
                        sp.thrust_n,
                        &sp.world_from_body,
                        &sp.rate_body_radps,
                        sp.nominal_tension_n,
                        reference,
                    ),
                    None => self
                        .last_output
                        .unwrap_or_else(|| self.stopped(Vector3::zeros())),
                }
            }
        };
        let finite =
            out.rotor_speed_radps.iter().all(|w| w.is_finite()) && out.thrust_n.is_finite();
        if !finite {
            self.rejected_nonfinite += 1;
            return self
                .last_output
                .unwrap_or_else(|| self.stopped(Vector3::zeros()));
        }
        // The measured hover thrust: what the tethered flight actually needed (the
        // settle starts its ramp from it, not from the believed model).
        let flying = matches!(self.phase, Phase::Hover | Phase::Land | Phase::Abort)
            || (self.phase == Phase::Settle && !self.settle_capped(s.t_s));
        if flying {
            let a = (dt / THRUST_LP_S).min(1.0);
            let lp = self.thrust_lp_n.get_or_insert(out.thrust_n);
            *lp += a * (out.thrust_n - *lp);
        }
        self.last_output = Some(out);
        out
    }

    fn actuate(
        &self,
        s: &VehicleState,
        thrust_n: f64,
        attitude: &Matrix3<f64>,
        rate_ff: &Vector3<f64>,
        nominal_tension_n: f64,
        reference: FlatReference,
    ) -> ControlOutput {
        let tau = attitude_control(
            &s.world_from_body,
            &s.rate_body_radps,
            attitude,
            rate_ff,
            &self.inertia,
            &self.params.attitude,
        );
        let alloc = self.allocator.allocate(thrust_n, &tau);
        ControlOutput {
            rotor_speed_radps: alloc.rotor_speed_radps,
            armed: true,
            phase: self.phase,
            thrust_n,
            torque_body_nm: tau,
            nominal_tension_n,
            reference,
        }
    }

    /// The swing damper of a settle that began at `t_s` on the thrust `measured_n`
    /// of the flight before contact (`None`: off).
    fn swing_damper(&self, s: &VehicleState, t_s: f64, measured_n: f64) -> Option<SwingDamper> {
        let p = &self.params;
        if !p.swing_damping {
            return None;
        }
        // The pendulum on the surface: ω² = g sin(tilt) / L, L the in-plane distance
        // from the vehicle to the anchor.
        let n = self.analysis.frames.z_s();
        let in_plane = |v: Vector3<f64>| v - n * n.dot(&v);
        let g_plane = in_plane(Vector3::new(0.0, 0.0, -GRAVITY_MPS2)).norm();
        let l_plane = in_plane(self.model.anchor_world_m - s.pos_world_m).norm();
        if g_plane < 0.1 || l_plane < 0.1 {
            return None;
        }
        Some(SwingDamper::new(
            SwingSettings {
                omega_radps: (g_plane / l_plane).sqrt(),
                observe_s: p.swing_observe_s,
                tolerance_m: p.swing_tolerance_m,
                tilt_rad: p.swing_tilt_deg.to_radians(),
                max_pulses: p.swing_max_pulses,
                thrust_n: 0.9 * measured_n,
                mass_kg: self.model.mass_kg,
            },
            // The first fit begins once the ramp has turned the vehicle onto its feet.
            t_s + p.settle_ramp_s,
        ))
    }

    /// The settle's swing damper is still at work (the cut waits for it).
    fn swinging(&self) -> bool {
        self.swing.is_some_and(|d| !d.done())
    }

    /// One step of the swing damper: the lateral position along y_S and the tilt
    /// about x_S against the resting attitude (kept while the damper rests).
    fn swing_step(&mut self, s: &VehicleState, dt: f64) -> SwingCommand {
        let frames = &self.analysis.frames;
        let y = frames.y_s().dot(&s.pos_world_m);
        let z_rest = self.swing_rest_attitude.column(2).into_owned();
        let z_now = s.world_from_body.column(2).into_owned();
        let tilt = z_rest
            .cross(&z_now)
            .dot(&frames.x_s())
            .clamp(-1.0, 1.0)
            .asin();
        let Some(d) = self.swing.as_mut() else {
            return SwingCommand::Rest;
        };
        let cmd = d.step(s.t_s, y, tilt, dt);
        if cmd == SwingCommand::Rest {
            self.swing_rest_attitude = s.world_from_body;
        }
        cmd
    }

    fn stopped(&self, tau: Vector3<f64>) -> ControlOutput {
        ControlOutput {
            rotor_speed_radps: [0.0; 4],
            armed: false,
            phase: self.phase,
            thrust_n: 0.0,
            torque_body_nm: tau,
            nominal_tension_n: 0.0,
            reference: FlatReference::default(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn landing_controller() -> Controller {
        Controller::new(
            &VehicleParams::default(),
            &SlopeParams::default(),
            &TetherParams::default(),
            &LandingParams::default(),
            &ControllerParams::default(),
            Scenario::Landing,
        )
        .unwrap()
    }

    /// At rest at elevation `phi_rad` on the taut tether, at mission time `t_s`.
    fn state_at(ctl: &Controller, phi_rad: f64, t_s: f64) -> VehicleState {
        let yaw = ctl.hover_output()[3];
        let (_, pos, r, _) = tethered_hover(ctl.model(), phi_rad, 2.0, yaw);
        VehicleState {
            t_s,
            pos_world_m: pos,
            vel_world_mps: Vector3::zeros(),
            world_from_body: r,
            rate_body_radps: Vector3::zeros(),
        }
    }

    #[test]
    fn resumed_controller_lands_from_the_measured_output_at_once() {
        let fresh = landing_controller();
        let (phi_hover, phi_land) = (fresh.hover_output()[0], fresh.landing_output()[0]);
        let phi_mid = 0.5 * (phi_hover + phi_land);
        let mut ctl = landing_controller().resuming();
        let s = state_at(&ctl, phi_mid, 7.3);
        let out = ctl.step(&s);
        assert_eq!(ctl.phase(), Phase::Land);
        assert!(ctl.abort_reason().is_none());
        // The reference starts where the vehicle is, not at the hover.
        assert!((out.reference.q.x - phi_mid).abs() < 1e-6);
        // It ends the standoff short of the touchdown output; the creep does the rest.
        let short = ctl.params.land_standoff_m / ctl.model().length_m;
        let sign = (phi_land - phi_mid).signum();
        assert!((ctl.spline.end[0] - (phi_land - sign * short)).abs() < 1e-12);
        assert!(out
            .rotor_speed_radps
            .iter()
            .all(|w| w.is_finite() && *w > 0.0));
    }

    #[test]
    fn a_spin_up_begins_only_once_the_autopilot_is_armed_and_the_full_wait_rearms_after_the_cut() {
        let make = |scenario| {
            Controller::new(
                &VehicleParams::default(),
                &SlopeParams::default(),
                &TetherParams::default(),
                &LandingParams::default(),
                &ControllerParams::default(),
                scenario,
            )
            .unwrap()
        };
        let dt = 0.002;
        // A takeoff: the wait is armed at idle; the spin-up is due but the autopilot
        // is not armed yet, so it waits; armed, the whole ramp follows.
        let mut ctl = make(Scenario::Takeoff);
        let p = ctl.params.clone();
        let phi = ctl.landing_output()[0];
        let at = |ctl: &Controller, t: f64| state_at(ctl, phi, t);
        ctl.set_autopilot_armed(Some(false));
        let mut t = 0.0;
        while t < p.motors_off_before_takeoff_s + 2.0 {
            let o = ctl.step(&at(&ctl, t));
            assert_eq!(ctl.phase(), Phase::MotorsOff, "at {t}");
            assert!(
                o.armed && (o.thrust_n - ctl.idle_thrust_n).abs() < 1e-9,
                "{o:?}"
            );
            t += dt;
        }
        ctl.set_autopilot_armed(Some(true));
        ctl.step(&at(&ctl, t));
        assert_eq!(ctl.phase(), Phase::SpinUp);
        let began = t;
        while ctl.phase() == Phase::SpinUp {
            t += dt;
            ctl.step(&at(&ctl, t));
        }
        assert!(
            t - began >= p.spin_up_s - 1e-9,
            "the ramp ran {} s",
            t - began
        );
        assert_eq!(ctl.phase(), Phase::Takeoff);
        // Never armed: the ground abort ARM_WAIT_S after the spin-up was due; cut for good.
        let mut ctl = make(Scenario::Takeoff);
        ctl.set_autopilot_armed(Some(false));
        let mut t = 0.0;
        while t < p.motors_off_before_takeoff_s + ARM_WAIT_S + 2.0 {
            let o = ctl.step(&at(&ctl, t));
            assert_ne!(ctl.phase(), Phase::SpinUp, "at {t}");
            if t > p.motors_off_before_takeoff_s + ARM_WAIT_S + 3.0 * dt {
                assert!(!o.armed && o.thrust_n == 0.0, "at {t}: {o:?}");
            }
            t += dt;
        }
        assert_eq!(ctl.abort_reason(), Some("autopilot not armed"));
        ctl.set_autopilot_armed(Some(true));
        for _ in 0..500 {
            t += dt;
            assert!(!ctl.step(&at(&ctl, t)).armed);
        }
        // The full maneuver after its landing's cut: cut while the autopilot still
        // reports armed, armed at idle once it reported the cut, and the spin-up
        // waits for it to be armed again.
        let mut ctl = make(Scenario::Full);
        ctl.step(&at(&ctl, 0.0));
        ctl.enter(Phase::MotorsOff, 0.0);
        ctl.set_autopilot_armed(Some(true));
        let mut t = dt;
        while t < 1.0 {
            assert!(!ctl.step(&at(&ctl, t)).armed, "at {t}");
            t += dt;
        }
        ctl.set_autopilot_armed(Some(false));
        while t < p.full_motors_off_s + 1.0 {
            let o = ctl.step(&at(&ctl, t));
            assert_eq!(ctl.phase(), Phase::MotorsOff, "at {t}");
            assert!(
                o.armed && (o.thrust_n - ctl.idle_thrust_n).abs() < 1e-9,
                "{o:?}"
            );
            t += dt;
        }
        ctl.set_autopilot_armed(Some(true));
        ctl.step(&at(&ctl, t));
        assert_eq!(ctl.phase(), Phase::SpinUp);
        assert_eq!(ctl.abort_reason(), None);
    }

    #[test]
    fn an_abort_on_the_ground_ramps_the_spin_up_down_cuts_the_motors_and_never_takes_off() {
        let takeoff = || {
            Controller::new(
                &VehicleParams::default(),
                &SlopeParams::default(),
                &TetherParams::default(),
                &LandingParams::default(),
                &ControllerParams::default(),
                Scenario::Takeoff,
            )
            .unwrap()
        };
        let dt = 0.002;
        // Halfway up the spin-up.
        let mut ctl = takeoff();
        let p = ctl.params.clone();
        let phi = ctl.landing_output()[0];
        let at = |ctl: &Controller, t: f64| state_at(ctl, phi, t);
        let (mut t, mut out) = (0.0, ctl.step(&at(&ctl, 0.0)));
        let abort_s = p.motors_off_before_takeoff_s + 0.5 * p.spin_up_s;
        while t < abort_s {
            t += dt;
            out = ctl.step(&at(&ctl, t));
        }
        assert_eq!(ctl.phase(), Phase::SpinUp);
        assert!(out.armed && out.thrust_n > ctl.idle_thrust_n);
        let (abort_at, up_n) = (t, out.thrust_n);
        ctl.request_abort();
        let mut steps = Vec::new();
        while t < abort_at + 2.0 * p.spin_up_s + 1.0 {
            t += dt;
            let o = ctl.step(&at(&ctl, t));
            assert_eq!(ctl.phase(), Phase::MotorsOff, "at {t}");
            steps.push((t, o.thrust_n, o.armed, o.rotor_speed_radps));
        }
        assert_eq!(ctl.abort_reason(), Some("operator abort"));
        // Down at the rate it came up, never above the thrust of the abort.
        assert!(steps[0].1 <= up_n && steps[0].2, "{:?}", steps[0]);
        for w in steps.windows(2) {
            assert!(w[1].1 <= w[0].1 + 1e-9, "{:?} then {:?}", w[0], w[1]);
        }
        let cut = steps.iter().find(|x| !x.2).expect("the motors are cut").0;
        let ramp = cut - abort_at;
        // (Quantised by the steps: the spin-up's entry, the abort's step, the cut's.)
        assert!(
            (ramp - 0.5 * p.spin_up_s).abs() <= 4.0 * dt,
            "cut {ramp} s after the abort"
        );
        // Cut and off for good: no takeoff follows.
        for (t, thrust, armed, w) in steps.iter().filter(|x| x.0 >= cut) {
            assert!(
                !armed && *thrust == 0.0 && w.iter().all(|w| *w == 0.0),
                "at {t}"
            );
        }
        // An abort before the spin-up: the motors never turn.
        let mut ctl = takeoff();
        ctl.step(&at(&ctl, 0.0));
        ctl.request_abort();
        let mut t = 0.0;
        while t < p.motors_off_before_takeoff_s + 2.0 * p.spin_up_s {
            t += dt;
            let o = ctl.step(&at(&ctl, t));
            assert!(!o.armed && o.thrust_n == 0.0, "at {t}");
            assert_eq!(ctl.phase(), Phase::MotorsOff);
        }
        assert_eq!(ctl.abort_reason(), Some("operator abort"));
    }

    #[test]
    fn operator_abort_flies_back_to_the_tethered_hover_and_names_itself() {
        let mut ctl = landing_controller().resuming();
        let (phi_hover, phi_land) = (ctl.hover_output()[0], ctl.landing_output()[0]);
        // Restarted after the hover (and its survey) would have ended.
        let t = ctl.params.hover_s() + 2.0;
        let s = state_at(&ctl, 0.5 * (phi_hover + phi_land), t);
        ctl.step(&s);
        assert_eq!(ctl.phase(), Phase::Land);
        ctl.request_abort();
        ctl.step(&VehicleState {
            t_s: t + 0.002,
            ..s
        });
        assert_eq!(ctl.phase(), Phase::Abort);
        assert_eq!(ctl.abort_reason(), Some("operator abort"));
        // The spline ends at the hover.
        assert!((ctl.spline.end[0] - phi_hover).abs() < 1e-12);
    }

    #[test]
    fn a_mocap_older_than_the_limit_aborts_the_landing_and_a_shorter_gap_does_not() {
        let mut ctl = landing_controller().resuming();
        let limit = ctl.params.mocap_loss_abort_s;
        let (phi_hover, phi_land) = (ctl.hover_output()[0], ctl.landing_output()[0]);
        // Restarted after the hover (and its survey) would have ended.
        let t = ctl.params.hover_s() + 2.0;
        let s = state_at(&ctl, 0.5 * (phi_hover + phi_land), t);
        ctl.set_mocap_age(Some(0.008));
        ctl.step(&s);
        assert_eq!(ctl.phase(), Phase::Land);
        // A gap up to the limit is ridden through.
        ctl.set_mocap_age(Some(limit));
        ctl.step(&VehicleState {
            t_s: t + 0.002,
            ..s
        });
        assert_eq!(ctl.phase(), Phase::Land);
        assert!(ctl.abort_reason().is_none());
        // Beyond it: the mission's abort, back to the tethered hover.
        ctl.set_mocap_age(Some(limit + 0.002));
        ctl.step(&VehicleState {
            t_s: t + 0.004,
            ..s
        });
        assert_eq!(ctl.phase(), Phase::Abort);
        assert_eq!(ctl.abort_reason(), Some("mocap lost"));
        assert!((ctl.spline.end[0] - phi_hover).abs() < 1e-12);
        // Unknown age (the true state): no rule.
        let mut truth = landing_controller().resuming();
        truth.set_mocap_age(None);
        truth.step(&s);
        assert_eq!(truth.phase(), Phase::Land);
        // The key is range-checked by name.
        let bad = ControllerParams {
            mocap_loss_abort_s: 0.0,
            ..ControllerParams::default()
        };
        assert_eq!(bad.validate().unwrap_err().key, "mocap_loss_abort_s");
    }

    #[test]
    fn controller_restarted_during_the_hover_goes_on_hovering_and_lands_on_time() {
        let params = ControllerParams {
            hover_before_s: 30.0,
            ..ControllerParams::default()
        };
        let mut ctl = Controller::new(
            &VehicleParams::default(),
            &SlopeParams::default(),
            &TetherParams::default(),
            &LandingParams::default(),
            &params,
            Scenario::Landing,
        )
        .unwrap()
        .resuming();
        let phi_hover = ctl.hover_output()[0];
        let mut t = 12.0;
        ctl.step(&state_at(&ctl, phi_hover, t));
        assert_eq!(ctl.phase(), Phase::Hover);
        assert!(ctl.abort_reason().is_none());
        // The hover reference is the planned one, not a new plan from here.
        assert!((ctl.spline.end[0] - phi_hover).abs() < 1e-12);
        while t < 29.9 {
            t += 0.1;
            ctl.step(&state_at(&ctl, phi_hover, t));
            assert_eq!(ctl.phase(), Phase::Hover, "left the hover at {t} s");
        }
        while t < 30.5 && ctl.phase() == Phase::Hover {
            t += 0.002;
            ctl.step(&state_at(&ctl, phi_hover, t));
        }
        assert_eq!(ctl.phase(), Phase::Land, "the landing began at {t} s");
        assert!(t > 29.99 && t < 30.01, "the landing began at {t} s");
    }

    #[test]
    fn the_settle_ramps_from_the_measured_thrust_not_the_believed_bound() {
        // The controller believes 20 % too much mass: its Cond.5 bound is 20 % high.
        let heavy = VehicleParams {
            mass_kg: 1.2,
            ..VehicleParams::default()
        };
        let mut ctl = Controller::new(
            &heavy,
            &SlopeParams::default(),
            &TetherParams::default(),
            &LandingParams::default(),
            &ControllerParams::default(),
            Scenario::Landing,
        )
        .unwrap();
        let believed = ctl.params.settle_thrust_fraction * ctl.analysis().max_touchdown_thrust_n;
        assert!(believed > 10.5, "{believed}");
        // What the hover on the tether actually needed just before contact.
        let measured = 9.2;
        ctl.thrust_lp_n = Some(measured);
        assert!((ctl.settle_cap_n(10.0) - measured).abs() < 1e-12);
        ctl.contact_at = Some((10.0, measured));
        assert!((ctl.settle_cap_n(10.0) - measured).abs() < 1e-12);
        let p = ctl.params.clone();
        let end = ctl.settle_cap_n(10.0 + p.settle_ramp_s);
        assert!((end - p.settle_end_thrust_fraction * measured).abs() < 1e-12);
        // Monotone in between, and held after.
        let mid = ctl.settle_cap_n(10.0 + 0.5 * p.settle_ramp_s);
        assert!(end < mid && mid < measured);
        assert_eq!(ctl.settle_cap_n(10.0 + 5.0 * p.settle_ramp_s), end);
    }

    #[test]
    fn the_lateral_retarget_follows_the_delta_integral_within_the_anchor_uncertainty() {
        let mut ctl = landing_controller();
        let p = ctl.params.clone();
        // Off: no shift whatever the integral.
        ctl.q_integral = Vector2::new(0.0, 1e-3);
        ctl.params.lateral_retarget_gain = 0.0;
        assert_eq!(ctl.lateral_retarget_rad(), 0.0);
        ctl.params.lateral_retarget_gain = 1.0;
        // q̈ = k_I ∫ = 8e-3 rad/s²: Δ/l = −l q̈ m / f_L.
        let qdd = p.outer.ki[1] * 1e-3;
        let want = -ctl.model().length_m * qdd * ctl.model().mass_kg / ctl.analysis().tension_n;
        assert!((ctl.lateral_retarget_rad() - want).abs() < 1e-12);
        assert!(want < 0.0 && want.abs() < p.anchor_uncertainty_m);
        // A large integral is clamped to the configured anchor uncertainty.
        ctl.q_integral = Vector2::new(0.0, -0.3);
        let max = p.anchor_uncertainty_m / ctl.model().length_m;
        assert!((ctl.lateral_retarget_rad() - max).abs() < 1e-12);
        // No tension to speak of (a flat slope): no shift.
        ctl.analysis.tension_n = 0.4 * p.min_tension_n;
        assert_eq!(ctl.lateral_retarget_rad(), 0.0);
        ctl.params.lateral_retarget_gain = 3.0;
        assert_eq!(
            ctl.params.validate().unwrap_err().key,
            "lateral_retarget_gain"
        );
    }

    #[test]
    fn the_motors_are_cut_only_at_rest_after_the_ramp() {
        let mut ctl = landing_controller();
        let phi = ctl.landing_output()[0];
        let mut s = state_at(&ctl, phi, 10.0);
        ctl.step(&s);
        ctl.enter(Phase::Settle, 10.0);
        ctl.contact_at = Some((10.0, 9.0));
        let p = ctl.params.clone();
        // Rocking (angular rate above the threshold): no cut, however long.
        s.rate_body_radps = Vector3::new(0.0, 2.0 * p.settle_max_rate_dps.to_radians(), 0.0);
        let mut t = 10.0;
        while t < 10.0 + p.settle_ramp_s + 0.5 * p.settle_rest_timeout_s {
            t += 0.002;
            s.t_s = t;
            ctl.step(&s);
            assert_eq!(ctl.phase(), Phase::Settle, "t = {t}");
        }
        // At rest: cut settle_s later.
        s.rate_body_radps = Vector3::zeros();
        let rest = t;
        while ctl.phase() == Phase::Settle {
            t += 0.002;
            s.t_s = t;
            ctl.step(&s);
            assert!(t - rest < p.settle_s + 0.01, "no cut at rest");
        }
        assert_eq!(ctl.phase(), Phase::MotorsOff);
        assert!(t - rest >= p.settle_s - 1e-9);
    }

    #[test]
    fn fresh_controller_starts_from_the_hover() {
        let mut ctl = landing_controller();
        let phi_hover = ctl.hover_output()[0];
        let s = state_at(&ctl, phi_hover, 0.0);
        ctl.step(&s);
        assert_eq!(ctl.phase(), Phase::Hover);
    }
}
