//! The simulated plant of incline (docs/design.md §2): what replaces the hardware in tests.
//!
//! [`plant`] integrates the tethered rigid body with rotors and slope contact;
//! [`sensors`] turns its truth into motion capture and IMU samples with noise,
//! bias and latency. Both are pure: time advances only through their `step`/`update`
//! calls, so a run is deterministic for a seed.

pub mod battery;
pub mod plant;
pub mod sensors;

pub use plant::{PhysicsParams, Plant, PlantForces, PlantParams, PlantState, RotorSegment};
