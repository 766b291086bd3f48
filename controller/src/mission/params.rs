//! The mission's configuration:
//! - [`LandingParams`]: where to land and from which tethered hover;
//! - [`ControllerParams`]: gains, timings, limits;
//! - their `validate` (errors name the key).

use crate::attitude::AttitudeGains;
use crate::freeflight::PositionGains;
use crate::tethered::OuterGains;
use incline_runtime::model::{check_positive, check_range, ParamError, GRAVITY_MPS2};
use serde::{Deserialize, Serialize};

/// The landing task: where, and from which tethered hover.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LandingParams {
    /// p*_L, the desired landing point on the slope, world frame, m.
    pub point_m: [f64; 3],
    /// Elevation φ0 of the tethered hover the landing starts from (and the takeoff
    /// ends in), degrees (-80..=80).
    pub hover_elevation_deg: f64,
    /// Tether tension in that hover, N (> 0).
    pub hover_tension_n: f64,
    /// Yaw of the vehicle relative to the downhill direction, degrees (the paper
    /// turns the frame 45° from the link).
    pub yaw_offset_deg: f64,
    /// Duration of the landing spline, s (> 0).
    pub duration_s: f64,
    /// Duration of the takeoff spline, s (> 0).
    pub takeoff_duration_s: f64,
    /// The spline aims this far into the slope so that contact is certain, m (>= 0).
    pub press_m: f64,
}

impl Default for LandingParams {
    fn default() -> Self {
        Self {
            point_m: [0.0; 3],
            hover_elevation_deg: 35.0,
            hover_tension_n: 4.0,
            yaw_offset_deg: 45.0,
            duration_s: 8.0,
            takeoff_duration_s: 8.0,
            press_m: 0.001,
        }
    }
}

/// How the tethered flight holds ϑ_A (`controller.tether_feedback`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TetherFeedback {
    /// The paper's eq. 19: ϑ_A only through the nominal tension f_L,n(y_d) of the
    /// believed model (open loop in ϑ_A).
    Paper,
    /// An outer correction of the tension command: the reference ϑ_A is shifted by
    /// `theta_ki` ∫(ϑ_A,d − ϑ_A) dt, so f_L,n(y_d) becomes the tension the true
    /// vehicle needs for the desired attitude (mass, anchor or cable errors).
    ThetaIntegral,
}

/// Gains, timings and limits of the controller.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerParams {
    pub outer: OuterGains,
    /// ϑ_A feedback of the tethered flight ("paper" or "theta_integral").
    pub tether_feedback: TetherFeedback,
    /// Integral gain of the ϑ_A correction, 1/s (>= 0).
    pub theta_ki: f64,
    /// Largest ϑ_A correction, degrees (anti-windup).
    pub theta_correction_max_deg: f64,
    pub attitude: AttitudeGains,
    /// Hover before the landing spline starts, s.
    pub hover_before_s: f64,
    /// Time all landers must be within `touchdown_gap_m` before the motors are cut, s.
    pub settle_s: f64,
    /// Lander-to-plane gap that counts as contact, m.
    pub touchdown_gap_m: f64,
    /// No contact this long after the spline ended: abort, s.
    pub settle_timeout_s: f64,
    /// Motors stay off this long before a takeoff spins up, s.
    pub motors_off_before_takeoff_s: f64,
    /// Thrust ramp from idle to the inclined-hover thrust before takeoff, s.
    pub spin_up_s: f64,
    /// The spin-up measures the vehicle at rest on the slope and lifts off when it
    /// sees the liftoff (docs/design.md §4): the resting attitude held, the thrust
    /// ramped past the predicted liftoff thrust until the vehicle rises 1 mm along
    /// its measured normal, the mass estimated from that thrust. `false`: the
    /// paper's spin-up (to the touchdown thrust in `spin_up_s` at the believed
    /// touchdown attitude, then the takeoff spline).
    pub liftoff_detect: bool,
    /// f_L,min: smallest nominal tension a spline may need, N.
    pub min_tension_n: f64,
    /// While settling, thrust is capped at this fraction of the Cond.5 touchdown
    /// bound (eq. 15), so contact is an equilibrium and the vehicle cannot bounce (0.5..=1).
    pub settle_thrust_fraction: f64,
    /// The contact test holds this long before the contact counts, s.
    pub contact_confirm_s: f64,
    /// Compliant settle (docs/design.md §4): once in contact, the thrust is ramped
    /// from the thrust measured at contact down to this fraction of it (0..=1), with
    /// the attitude loop only damping, so the load on the feet turns the vehicle
    /// onto all of them whatever the model believed.
    pub settle_end_thrust_fraction: f64,
    /// Duration of that ramp, s.
    pub settle_ramp_s: f64,
    /// The cut waits (after the ramp) for the speed to stay below this, m/s ...
    pub settle_max_speed_mps: f64,
    /// ... and the angular rate below this, degrees/s, for `settle_s`.
    pub settle_max_rate_dps: f64,
    /// In contact this long without coming to rest: abort (fly back to the hover), s.
    pub settle_rest_timeout_s: f64,
    /// The creep re-targets δ by this fraction of the lateral anchor error the
    /// landing's δ integral implies (docs/design.md §4, μ = 0; 0: off), (0..=1).
    pub lateral_retarget_gain: f64,
    /// Swing damping on the feet (docs/design.md §4, μ = 0): the settle fits the
    /// free lateral swing and, where it exceeds `swing_tolerance_m`, tips the vehicle
    /// at the swing's centre crossing to take it out before the cut. `false`: off.
    pub swing_damping: bool,
    /// Length of each fit of the swing, s (0.2..=10).
    pub swing_observe_s: f64,
    /// Swing amplitude left to the cut, m (1e-5..=0.01).
    pub swing_tolerance_m: f64,
    /// Tilt of the tipping pulse about the downhill axis, degrees (0.1..=10).
    pub swing_tilt_deg: f64,
    /// Pulses at most; then the cut comes as without damping (0..=20).
    pub swing_max_pulses: u32,
    /// Rotor range kept free for attitude control in the feasibility check (0..0.5).
    pub torque_margin: f64,
    /// Tracking error of φ or δ that aborts the landing, degrees.
    pub abort_error_deg: f64,
    /// Duration of the spline that flies an abort back to the hover, s.
    pub abort_duration_s: f64,
    /// The newest mocap correction older than this in flight aborts the mission
    /// (reason "mocap lost"), s (0.05..=10). Shorter losses are ridden through on
    /// the IMU. Ignored from the touchdown on, as the operator's abort.
    pub mocap_loss_abort_s: f64,
    /// Free-flight position loop (approach, hook, stretch, free hover).
    pub position: PositionGains,
    /// Mean speed of the approach, m/s.
    pub approach_speed_mps: f64,
    /// Mean speed while passing the hook through the anchor cable, m/s.
    pub hook_speed_mps: f64,
    /// The hook pass starts this far downhill of the anchor (along x_A), m.
    pub hook_lead_m: f64,
    /// The pass ends this much lower than l above the believed anchor: the hook
    /// is swept below the bar even when the anchor is that much higher than
    /// believed, and the hooked cable stays slack until the stretch, m.
    pub hook_drop_m: f64,
    /// The hook pass waits until the approach holds the pre-hook point within this, m,
    pub hook_ready_error_m: f64,
    /// ... for this long, s
    pub hook_ready_hold_s: f64,
    /// ... or this long after the approach path ended (then the pass begins anyway), s.
    pub hook_ready_timeout_s: f64,
    /// The stretch reference lies this far outside the sphere of radius l, m.
    pub stretch_margin_m: f64,
    /// Mean speed of the stretch's first leg, to `stretch_inside_m` inside the
    /// sphere in the hover's direction (the cable slack), m/s.
    pub stretch_speed_mps: f64,
    /// Where the first leg of the stretch ends, inside the sphere, m.
    pub stretch_inside_m: f64,
    /// Mean speed of the last leg, radially out through the sphere: the cable is
    /// caught at this speed (a faster stretch snaps it: a 5e4 N/m cable caught at
    /// 0.6 m/s peaks at about 50 N), m/s.
    pub stretch_final_speed_mps: f64,
    /// Taut when |p − p_A| >= l − this, with the position held back by the cable, m.
    /// The believed anchor p_A is off by its placement error: keep this above it
    /// (being held back is what tells a taut cable from a free vehicle).
    pub taut_margin_m: f64,
    /// Taut this long hands over to the tethered controller, s.
    pub taut_hold_s: f64,
    /// From the flat output at the hand-over to the tethered hover, s.
    pub tether_transition_s: f64,
    /// Tethered phases abort when |p − p_A| < l − this (tether slack), m. The
    /// believed anchor p_A is off by its placement error: keep this above it.
    pub slack_abort_m: f64,
    /// Taut re-anchor: when the tethered flight begins on a taut link (the landing
    /// scenario's start, the stretch's end in the full maneuver) the vehicle is at
    /// the cable's length from the true anchor, so the believed anchor moves along
    /// the link until |p − p_A| = l, by at most this much (0: off), m (0..=0.5). The
    /// slack detector and the radial hold then measure from where the cable is.
    pub taut_reanchor_max_m: f64,
    /// In the full scenario, motors stay off this long before the takeoff, s.
    pub full_motors_off_s: f64,
    /// After the landing spline the reference creeps on into the slope at this
    /// speed until the surface stops the vehicle, m/s.
    pub creep_speed_mps: f64,
    /// ... by at most this much beyond the believed surface, m (then: abort, no
    /// touchdown).
    pub creep_max_m: f64,
    /// The landing spline ends this far short of the believed touchdown (along the
    /// tether's arc) and the creep covers the rest: a surface met early by a model
    /// error is met at the creep speed, not at the spline's, m.
    pub land_standoff_m: f64,
    /// Contact: the vehicle lags the creeping reference by more than this, m.
    pub contact_error_m: f64,
    /// How far the believed slope tilt may be off, degrees (0..=30): sizes the creep
    /// budget (see [`ControllerParams::creep_budget_m`]).
    pub tilt_uncertainty_deg: f64,
    /// How far the believed anchor may be off, m (0..=0.5): sizes the creep budget.
    pub anchor_uncertainty_m: f64,
    /// Geometry survey (docs/design.md §4): at the end of the hover before the
    /// landing, the vehicle flies φ and δ this far from the hover and back, and the
    /// anchor and the slope tilt are fitted from the taut flight; 0 turns it off, degrees (0..=10).
    pub survey_amplitude_deg: f64,
    /// Duration of each of the survey's five legs, s.
    pub survey_leg_s: f64,
    /// Whether the tethered hover after a takeoff flies the survey too (then the
    /// re-planned spline to the hover about the fitted anchor, `survey_leg_s` long).
    pub takeoff_survey: TakeoffSurvey,
}

/// When the hover after a takeoff flies the geometry survey (`controller.takeoff_survey`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TakeoffSurvey {
    /// Never: the hover stays about the anchor believed at the takeoff.
    Off,
    /// Only when no survey has been flown earlier in the mission (the takeoff
    /// scenario; not the full maneuver, whose landing surveyed).
    Unsurveyed,
    /// After every takeoff, also the full maneuver's.
    Always,
}

/// The survey's legs as (Δφ, Δδ) in units of its amplitude; the last returns to the hover.
pub const SURVEY_LEGS: [(f64, f64); 5] =
    [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0), (0.0, 0.0)];

impl ControllerParams {
    /// The longest the swing damping can add to a settle, s (0 when off): each
    /// pulse waits at most half a swing period (below 2 s) after its fit.
    pub fn swing_budget_s(&self) -> f64 {
        if self.swing_damping {
            f64::from(self.swing_max_pulses + 1) * (self.swing_observe_s + 2.5)
        } else {
            0.0
        }
    }

    /// Duration of the geometry survey, s (0 when it is off).
    pub fn survey_s(&self) -> f64 {
        if self.survey_amplitude_deg > 0.0 {
            SURVEY_LEGS.len() as f64 * self.survey_leg_s
        } else {
            0.0
        }
    }

    /// How long the hover before the landing lasts: `hover_before_s`, or the
    /// survey if that is longer (the survey flies the end of the hover), s.
    pub fn hover_s(&self) -> f64 {
        self.hover_before_s.max(self.survey_s())
    }

    /// How much longer than its spline a takeoff of `scenario` flies: the survey
    /// and the re-planned spline to the hover about the fitted anchor, s (0 when
    /// no survey follows it).
    pub fn takeoff_survey_s(&self, scenario: super::Scenario) -> f64 {
        let on = match self.takeoff_survey {
            TakeoffSurvey::Off => false,
            TakeoffSurvey::Unsurveyed => scenario == super::Scenario::Takeoff,
            TakeoffSurvey::Always => true,
        };
        if on && self.survey_s() > 0.0 {
            self.survey_s() + self.survey_leg_s
        } else {
            0.0
        }
    }

    /// How far the reference may creep beyond the believed surface: `creep_max_m`,
    /// or more when the configured uncertainty needs it. A tilt error Δϑ moves the
    /// surface along the tether's arc by about l·Δϑ, an anchor error by up to
    /// 2.5× its size (the link meets the slope at a shallow angle), m.
    pub fn creep_budget_m(&self, length_m: f64) -> f64 {
        self.creep_max_m.max(
            length_m * self.tilt_uncertainty_deg.to_radians() + 2.5 * self.anchor_uncertainty_m,
        )
    }
}

impl Default for ControllerParams {
    fn default() -> Self {
        Self {
            outer: OuterGains::default(),
            tether_feedback: TetherFeedback::ThetaIntegral,
            theta_ki: 3.0,
            theta_correction_max_deg: 15.0,
            attitude: AttitudeGains::default(),
            hover_before_s: 1.0,
            settle_s: 0.3,
            touchdown_gap_m: 0.003,
            settle_timeout_s: 3.0,
            motors_off_before_takeoff_s: 0.5,
            spin_up_s: 1.5,
            liftoff_detect: true,
            min_tension_n: 0.5,
            settle_thrust_fraction: 0.995,
            contact_confirm_s: 0.1,
            settle_end_thrust_fraction: 0.7,
            settle_ramp_s: 0.5,
            settle_max_speed_mps: 0.005,
            settle_max_rate_dps: 2.0,
            settle_rest_timeout_s: 3.0,
            lateral_retarget_gain: 1.0,
            swing_damping: true,
            swing_observe_s: 1.8,
            swing_tolerance_m: 2.5e-4,
            swing_tilt_deg: 4.0,
            swing_max_pulses: 4,
            torque_margin: 0.1,
            abort_error_deg: 10.0,
            abort_duration_s: 6.0,
            mocap_loss_abort_s: 0.5,
            position: PositionGains::default(),
            approach_speed_mps: 0.5,
            hook_speed_mps: 0.2,
            hook_lead_m: 0.3,
            hook_drop_m: 0.03,
            hook_ready_error_m: 0.01,
            hook_ready_hold_s: 0.3,
            hook_ready_timeout_s: 10.0,
            stretch_margin_m: 0.15,
            stretch_speed_mps: 0.3,
            stretch_inside_m: 0.02,
            stretch_final_speed_mps: 0.03,
            taut_margin_m: 0.04,
            taut_hold_s: 0.05,
            tether_transition_s: 3.0,
            slack_abort_m: 0.05,
            taut_reanchor_max_m: 0.1,
            full_motors_off_s: 3.5,
            creep_speed_mps: 0.02,
            creep_max_m: 0.06,
            land_standoff_m: 0.04,
            contact_error_m: 0.004,
            tilt_uncertainty_deg: 3.0,
            anchor_uncertainty_m: 0.02,
            survey_amplitude_deg: 3.0,
            survey_leg_s: 1.0,
            takeoff_survey: TakeoffSurvey::Unsurveyed,
        }
    }
}

impl LandingParams {
    pub fn validate(&self) -> Result<(), ParamError> {
        for (i, v) in self.point_m.iter().enumerate() {
            check_range(&format!("point_m[{i}]"), *v, -1e4, 1e4)?;
        }
        check_range("hover_elevation_deg", self.hover_elevation_deg, -80.0, 80.0)?;
        check_range("hover_tension_n", self.hover_tension_n, 0.01, 1e3)?;
        check_range("yaw_offset_deg", self.yaw_offset_deg, -360.0, 360.0)?;
        check_range("duration_s", self.duration_s, 0.5, 600.0)?;
        check_range("takeoff_duration_s", self.takeoff_duration_s, 0.5, 600.0)?;
        check_range("press_m", self.press_m, 0.0, 0.05)
    }
}

impl ControllerParams {
    pub fn validate(&self) -> Result<(), ParamError> {
        for i in 0..2 {
            check_positive(&format!("outer.kp[{i}]"), self.outer.kp[i])?;
            check_positive(&format!("outer.kd[{i}]"), self.outer.kd[i])?;
        }
        check_range("outer.radial_kp", self.outer.radial_kp, 0.0, 1e4)?;
        check_range("outer.radial_kd", self.outer.radial_kd, 0.0, 1e3)?;
        for i in 0..3 {
            check_positive(&format!("attitude.kr[{i}]"), self.attitude.kr[i])?;
            check_positive(&format!("attitude.kw[{i}]"), self.attitude.kw[i])?;
        }
        if self.attitude.kr[0] <= 4.0 * self.outer.kp[0]
            || self.attitude.kr[1] <= 4.0 * self.outer.kp[1]
        {
            return Err(ParamError::new(
                "attitude.kr",
                "the inner loop must be clearly faster than the outer loop (k_R > 4 k_P)",
            ));
        }
        check_range("theta_ki", self.theta_ki, 0.0, 50.0)?;
        check_range(
            "theta_correction_max_deg",
            self.theta_correction_max_deg,
            0.0,
            45.0,
        )?;
        check_range("hover_before_s", self.hover_before_s, 0.0, 86_400.0)?;
        check_range("settle_s", self.settle_s, 0.0, 10.0)?;
        check_range("touchdown_gap_m", self.touchdown_gap_m, 1e-4, 0.1)?;
        check_range("settle_timeout_s", self.settle_timeout_s, 0.1, 60.0)?;
        check_range(
            "motors_off_before_takeoff_s",
            self.motors_off_before_takeoff_s,
            0.0,
            600.0,
        )?;
        check_range("spin_up_s", self.spin_up_s, 0.05, 30.0)?;
        check_range("min_tension_n", self.min_tension_n, 0.0, 1e3)?;
        check_range(
            "settle_thrust_fraction",
            self.settle_thrust_fraction,
            0.5,
            1.0,
        )?;
        check_range(
            "settle_end_thrust_fraction",
            self.settle_end_thrust_fraction,
            0.0,
            1.0,
        )?;
        check_range("settle_ramp_s", self.settle_ramp_s, 0.0, 10.0)?;
        check_range("contact_confirm_s", self.contact_confirm_s, 0.0, 10.0)?;
        check_range("settle_max_speed_mps", self.settle_max_speed_mps, 1e-4, 1.0)?;
        check_range("settle_max_rate_dps", self.settle_max_rate_dps, 0.01, 90.0)?;
        check_range(
            "settle_rest_timeout_s",
            self.settle_rest_timeout_s,
            0.1,
            60.0,
        )?;
        check_range(
            "lateral_retarget_gain",
            self.lateral_retarget_gain,
            0.0,
            1.0,
        )?;
        check_range("swing_observe_s", self.swing_observe_s, 0.2, 10.0)?;
        check_range("swing_tolerance_m", self.swing_tolerance_m, 1e-5, 0.01)?;
        check_range("swing_tilt_deg", self.swing_tilt_deg, 0.1, 10.0)?;
        check_range(
            "swing_max_pulses",
            f64::from(self.swing_max_pulses),
            0.0,
            20.0,
        )?;
        check_range("torque_margin", self.torque_margin, 0.0, 0.5)?;
        check_range("abort_error_deg", self.abort_error_deg, 0.1, 90.0)?;
        check_range("abort_duration_s", self.abort_duration_s, 0.5, 600.0)?;
        check_range("mocap_loss_abort_s", self.mocap_loss_abort_s, 0.05, 10.0)?;
        for i in 0..3 {
            check_positive(&format!("position.kp[{i}]"), self.position.kp[i])?;
            check_positive(&format!("position.kd[{i}]"), self.position.kd[i])?;
            // Routh: s³ + k_D s² + k_P s + k_I is stable for k_I < k_P k_D.
            let ki_max = self.position.kp[i] * self.position.kd[i];
            check_range(
                &format!("position.ki[{i}]"),
                self.position.ki[i],
                0.0,
                0.9 * ki_max,
            )?;
        }
        check_range(
            "position.max_integral_mps2",
            self.position.max_integral_mps2,
            0.0,
            GRAVITY_MPS2,
        )?;
        check_range(
            "position.max_tilt_deg",
            self.position.max_tilt_deg,
            1.0,
            60.0,
        )?;
        check_range("approach_speed_mps", self.approach_speed_mps, 0.01, 5.0)?;
        check_range("hook_speed_mps", self.hook_speed_mps, 0.01, 2.0)?;
        check_range("hook_lead_m", self.hook_lead_m, 0.05, 2.0)?;
        check_range("stretch_margin_m", self.stretch_margin_m, 0.02, 1.0)?;
        check_range("stretch_speed_mps", self.stretch_speed_mps, 0.01, 2.0)?;
        check_range("hook_drop_m", self.hook_drop_m, 0.0, 0.2)?;
        check_range("hook_ready_error_m", self.hook_ready_error_m, 1e-4, 0.5)?;
        check_range("hook_ready_hold_s", self.hook_ready_hold_s, 0.0, 10.0)?;
        check_range(
            "hook_ready_timeout_s",
            self.hook_ready_timeout_s,
            0.0,
            120.0,
        )?;
        check_range("stretch_inside_m", self.stretch_inside_m, 0.0, 0.5)?;
        check_range(
            "stretch_final_speed_mps",
            self.stretch_final_speed_mps,
            0.005,
            2.0,
        )?;
        check_range("taut_margin_m", self.taut_margin_m, 1e-4, 0.1)?;
        check_range("taut_hold_s", self.taut_hold_s, 0.0, 2.0)?;
        check_range("tether_transition_s", self.tether_transition_s, 0.5, 60.0)?;
        check_range("slack_abort_m", self.slack_abort_m, 0.005, 1.0)?;
        check_range("taut_reanchor_max_m", self.taut_reanchor_max_m, 0.0, 0.5)?;
        check_range("full_motors_off_s", self.full_motors_off_s, 0.0, 600.0)?;
        check_range("creep_speed_mps", self.creep_speed_mps, 1e-4, 0.2)?;
        check_range("creep_max_m", self.creep_max_m, 1e-3, 0.5)?;
        check_range("land_standoff_m", self.land_standoff_m, 0.0, 0.2)?;
        check_range("tilt_uncertainty_deg", self.tilt_uncertainty_deg, 0.0, 30.0)?;
        check_range("anchor_uncertainty_m", self.anchor_uncertainty_m, 0.0, 0.5)?;
        check_range("survey_amplitude_deg", self.survey_amplitude_deg, 0.0, 10.0)?;
        check_range("survey_leg_s", self.survey_leg_s, 0.3, 30.0)?;
        check_range("contact_error_m", self.contact_error_m, 1e-4, 0.1)?;
        check_range("outer.integral_limit", self.outer.integral_limit, 0.0, 20.0)?;
        for i in 0..2 {
            check_range(&format!("outer.ki[{i}]"), self.outer.ki[i], 0.0, 1e3)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_creep_budget_covers_the_configured_uncertainty() {
        let p = ControllerParams::default();
        // 3° on a 1 m tether is 5.2 cm of arc, and the 2 cm anchor error up to 5 cm:
        // more than the fixed 6 cm.
        let b = p.creep_budget_m(1.0);
        assert!((b - (3f64.to_radians() + 0.05)).abs() < 1e-12, "{b}");
        assert!(b > p.creep_max_m);
        // No uncertainty: the fixed budget.
        let exact = ControllerParams {
            tilt_uncertainty_deg: 0.0,
            anchor_uncertainty_m: 0.0,
            ..Default::default()
        };
        assert_eq!(exact.creep_budget_m(1.0), exact.creep_max_m);
        let bad = ControllerParams {
            tilt_uncertainty_deg: f64::NAN,
            ..Default::default()
        };
        assert_eq!(bad.validate().unwrap_err().key, "tilt_uncertainty_deg");
    }

    #[test]
    fn the_takeoff_survey_lengthens_only_the_takeoffs_it_flies_after() {
        use super::super::Scenario;
        let p = ControllerParams::default();
        // Five 1 s legs and the 1 s spline to the surveyed hover, in the takeoff only.
        assert_eq!(p.takeoff_survey_s(Scenario::Takeoff), 6.0);
        assert_eq!(p.takeoff_survey_s(Scenario::Full), 0.0);
        let always = ControllerParams {
            takeoff_survey: TakeoffSurvey::Always,
            ..Default::default()
        };
        assert_eq!(always.takeoff_survey_s(Scenario::Full), 6.0);
        let no_survey = ControllerParams {
            takeoff_survey: TakeoffSurvey::Always,
            survey_amplitude_deg: 0.0,
            ..Default::default()
        };
        assert_eq!(no_survey.takeoff_survey_s(Scenario::Takeoff), 0.0);
        let off = ControllerParams {
            takeoff_survey: TakeoffSurvey::Off,
            ..Default::default()
        };
        assert_eq!(off.takeoff_survey_s(Scenario::Takeoff), 0.0);
    }
}
