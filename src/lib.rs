//! incline: takeoff and landing on slopes by inclined hovering on a passive tether
//! (Tognon, Testa, Rossi, Franchi, IROS 2016).
//!
//! This crate is the top of the stack: the configuration file, the in-process
//! closed loop behind `incline sim`, and the run report. The physics and control
//! live in the `incline-sim` and `incline-controller` libraries.

pub mod autopilot_link;
pub mod bench;
pub mod closed_loop;
pub mod config;
pub mod montecarlo;
pub mod plot;
pub mod proc;
pub mod record;
pub mod report;
pub mod up;
