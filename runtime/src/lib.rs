//! What every incline process shares: the physical model and its parameters
//! ([`model`]) and the fixed-size shared-memory messages ([`msg`]). With the default `ipc` feature it also
//! carries the plumbing of the real-time processes: typed iceoryx2 topics, periodic
//! real-time loops and their timing statistics.
//!
//! Data flow: sim → (mocap, IMU) → estimator → (state estimate) → controller →
//! (motor command) → bridge → MAVLink → autopilot (the sim's stand-in).

pub mod model;
pub mod msg;
pub mod params;

pub use params::ParamError;

#[cfg(feature = "ipc")]
pub mod clock;
#[cfg(feature = "ipc")]
pub mod counters;
#[cfg(feature = "ipc")]
pub mod ipc;
#[cfg(feature = "ipc")]
pub mod offload;
#[cfg(feature = "ipc")]
pub mod private_dir;
#[cfg(feature = "ipc")]
pub mod rt;
#[cfg(feature = "ipc")]
pub mod sched;
#[cfg(feature = "ipc")]
pub mod stats;
