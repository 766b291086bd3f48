//! The control core of incline, after Tognon, Testa, Rossi, Franchi, "Takeoff and
//! Landing on Slopes via Inclined Hovering with a Tethered Aerial Robot", IROS 2016.
//!
//! Pure functions of (state, reference, parameters, dt): no clock, no IO, no
//! allocation.
//!
//! | module | paper | what |
//! |---|---|---|
//! | [`analysis`] | Sec. III–IV, eq. 7, 12–16 | inclined-hover landing configuration and Cond.5 |
//! | [`kinematics`] | Sec. II, eq. 18 | tether kinematics J_q, J̇_q q̇, nominal tension |
//! | [`tethered`] | Sec. V-B, eq. 19 | outer loop on the flat output |
//! | [`attitude`] | Sec. V-B | SO(3) inner loop |
//! | [`freeflight`] | Sec. VI (a–c) | near-hovering position loop for approach, hook, stretch |
//! | [`geometry`] | — | online anchor (sphere fit of taut flight) and slope-tilt estimates |
//! | [`allocation`] | — | quad-× allocation with saturation |
//! | [`reference`] | Sec. V-C | rest-to-rest spline and feasibility check |
//! | [`mission`] | Sec. VI (a–e) | phases: approach, hook, stretch, hover, land, settle, motors off, takeoff |

pub mod allocation;
pub mod analysis;
pub mod attitude;
pub mod freeflight;
pub mod geometry;
pub mod kinematics;
pub mod mission;
pub mod reference;
pub mod tethered;

pub use mission::{
    ControlOutput, Controller, ControllerParams, LandingParams, Phase, Scenario, UnknownScenario,
    VehicleState,
};
