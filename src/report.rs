//! The run report (docs/design.md §6): what happened, in the keys tools rely on.

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct Touchdown {
    pub time_s: f64,
    /// |p_RL − p*_L| at first contact, m.
    pub position_error_m: f64,
    /// p_RL, the lander's reference point, at first contact, world frame, m.
    #[serde(default)]
    pub position_world_m: [f64; 3],
    /// Angle between z_R and −z_S at first contact, degrees.
    pub attitude_error_deg: f64,
    pub speed_mps: f64,
    pub angular_rate_dps: f64,
    /// The Cond.5 bound of the true model (eq. 15), N; the thrust must be below it
    /// when the motors are cut (`after_motors_off.cond5_margin_n`).
    pub max_touchdown_thrust_n: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct AfterMotorsOff {
    /// Largest displacement of the CoM while watched, m.
    pub slide_m: f64,
    /// Whether the vehicle left the surface (no foot within 0.2 mm of it) while watched.
    pub lifted: bool,
    /// Largest distance of the nearest foot from the surface while watched, m.
    pub max_gap_m: f64,
    pub observed_s: f64,
    /// Fewest feet in contact while watched (a foot at zero load may chatter).
    pub min_contacts: u8,
    /// Feet in contact at the end of the watch.
    pub final_contacts: u8,
    /// Offset of the CoM across the slope (y_S) from the inclined-hover touchdown
    /// position when the motors were cut, m: with μ = 0 nothing but d = d̃ holds it
    /// (eq. 16), so the vehicle swings about that point on the slope.
    pub lateral_offset_at_cut_m: f64,
    /// Speed of the CoM when the motors were cut, m/s.
    pub speed_at_cut_mps: f64,
    /// Thrust when the motors were cut, N (Cond.5: below `touchdown.max_touchdown_thrust_n`).
    pub thrust_at_cut_n: f64,
    /// Cond.5 margin at the cut: the true bound minus the thrust then, N (> 0 holds).
    #[serde(default)]
    pub cond5_margin_n: f64,
    /// Total normal force of the surface on the feet when the motors were cut, N.
    #[serde(default)]
    pub normal_force_at_cut_n: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct Takeoff {
    pub liftoff_time_s: Option<f64>,
    /// Distance from the planned tethered hover at the end, m.
    pub final_position_error_m: f64,
    pub final_speed_mps: f64,
    pub final_angular_rate_dps: f64,
    /// Error of ϑ_A from the planned hover at the end, degrees.
    pub final_theta_a_error_deg: f64,
    pub hovering: bool,
    /// Largest displacement of the CoM from the spin-up's start until liftoff, m
    /// (a vehicle sliding on the slope while the thrust rises).
    #[serde(default)]
    pub slide_before_liftoff_m: f64,
    /// Largest rotation of z_R from the spin-up's start until liftoff, degrees (a
    /// vehicle tipping onto its downhill feet).
    #[serde(default)]
    pub tilt_before_liftoff_deg: f64,
}

/// Prints a run's phases, touchdown, motor cut and takeoff (`incline sim` and
/// `incline up` alike).
pub fn print_outcome(
    phases: &[PhaseRecord],
    touchdown: Option<&Touchdown>,
    after: Option<&AfterMotorsOff>,
    takeoff: Option<&Takeoff>,
) {
    for p in phases {
        let why = p.reason.as_deref().map(|s| format!("  ({s})"));
        println!(
            "  {:<15} {:7.3} – {:7.3} s{}",
            p.name,
            p.start_s,
            p.end_s,
            why.unwrap_or_default()
        );
    }
    if let Some(t) = touchdown {
        println!(
            "  touchdown at {:.3} s: position error {:.2} mm, attitude error {:.3}°, speed {:.2} mm/s, rate {:.3} °/s",
            t.time_s,
            t.position_error_m * 1e3,
            t.attitude_error_deg,
            t.speed_mps * 1e3,
            t.angular_rate_dps
        );
    }
    if let Some(a) = after {
        println!(
            "  motors cut at {:.3} N: Cond.5 margin {:.3} N, normal force {:.3} N; then moved {:.3} mm in {:.1} s, {}",
            a.thrust_at_cut_n,
            a.cond5_margin_n,
            a.normal_force_at_cut_n,
            a.slide_m * 1e3,
            a.observed_s,
            if a.lifted {
                "LIFTED OFF"
            } else {
                "stayed in contact"
            }
        );
    }
    if let Some(t) = takeoff {
        println!(
            "  takeoff: liftoff at {}, final hover error {:.2} mm, speed {:.2} mm/s, ϑ_A error {:.3}°, hovering {}",
            t.liftoff_time_s
                .map(|x| format!("{x:.3} s"))
                .unwrap_or("never".into()),
            t.final_position_error_m * 1e3,
            t.final_speed_mps * 1e3,
            t.final_theta_a_error_deg,
            t.hovering
        );
    }
}

/// Names `reason` on the phases that failed (an abort, a free-flight hold).
pub fn name_failed_phases(phases: &mut [PhaseRecord], reason: Option<&str>) {
    for p in phases.iter_mut().filter(|p| !p.ok) {
        p.reason = Some(reason.unwrap_or("abort").to_string());
    }
}

/// One mission phase of a run (docs/design.md §6 `phases`).
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct PhaseRecord {
    pub name: String,
    pub start_s: f64,
    pub end_s: f64,
    pub ok: bool,
    pub reason: Option<String>,
}

#[derive(Debug, Clone, Serialize, Default)]
pub struct EstimatorReport {
    pub source: &'static str,
    pub position_rms_m: f64,
    pub velocity_rms_mps: f64,
    pub attitude_rms_deg: f64,
    pub tension_rms_n: f64,
}

#[derive(Debug, Clone, Serialize, Default)]
pub struct Analysis {
    pub phi_deg: f64,
    pub delta_deg: f64,
    pub theta_a_deg: f64,
    pub tension_n: f64,
    pub thrust_n: f64,
    pub max_touchdown_thrust_n: f64,
    pub anchor_m: [f64; 3],
    pub landing_point_m: [f64; 3],
    pub free_flight_feasible: bool,
    pub tether_holds_after_touchdown: bool,
}

impl Analysis {
    pub fn from(a: &incline_controller::analysis::LandingAnalysis) -> Self {
        Self {
            phi_deg: a.phi_rad.to_degrees(),
            delta_deg: a.delta_rad.to_degrees(),
            theta_a_deg: a.theta_a_rad.to_degrees(),
            tension_n: a.tension_n,
            thrust_n: a.thrust_n,
            max_touchdown_thrust_n: a.max_touchdown_thrust_n,
            anchor_m: a.anchor_world_m.into(),
            landing_point_m: a.landing_point_world_m.into(),
            free_flight_feasible: a.free_flight_feasible,
            tether_holds_after_touchdown: a.tension_holds_after_touchdown,
        }
    }
}

/// What the settle's swing damping found and did: the free swing on the feet that
/// its first fit found, the pulses it gave, and what its last fit left to the cut.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct Swing {
    pub pulses: u32,
    /// Amplitude of the first and of the last fit, m (null: no fit finished).
    pub first_amplitude_m: Option<f64>,
    pub last_amplitude_m: Option<f64>,
}

/// What the controller's geometry survey estimated (docs/design.md §4), against the truth.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
pub struct Geometry {
    /// |fitted anchor − true anchor| and |believed anchor − true anchor| before, m.
    pub anchor_error_m: f64,
    pub prior_anchor_error_m: f64,
    /// Fitted, believed-before and true slope tilt, degrees.
    pub tilt_deg: f64,
    pub prior_tilt_deg: f64,
    pub true_tilt_deg: f64,
    /// Positions the fit used.
    pub points: usize,
}

#[derive(Debug, Clone, Serialize, Default)]
pub struct Report {
    pub scenario: &'static str,
    pub seed: u64,
    /// The maneuver met its goal (landed and stayed; or took off and hovers).
    pub success: bool,
    pub landed: bool,
    pub touchdown: Option<Touchdown>,
    pub after_motors_off: Option<AfterMotorsOff>,
    pub takeoff: Option<Takeoff>,
    /// Smallest tether tension during the tethered flight, N.
    pub min_tension_n: f64,
    pub max_rotor_speed_radps: f64,
    pub phases: Vec<PhaseRecord>,
    pub estimator: EstimatorReport,
    pub analysis: Analysis,
    pub controller_rejected_nonfinite: u64,
    /// The geometry survey's estimates (None when it did not fly).
    pub geometry: Option<Geometry>,
    /// The settle's swing damping (docs/design.md §4; None when it did not run).
    #[serde(default)]
    pub swing: Option<Swing>,
    pub abort_reason: Option<String>,
    /// FNV-1a digest of the plant state at every control step (determinism check).
    pub trajectory_digest: String,
    pub sim_time_s: f64,
    pub wall_time_s: f64,
    /// Simulated seconds per wall-clock second.
    pub realtime_factor: f64,
}
