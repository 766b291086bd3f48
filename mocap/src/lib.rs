//! incline's motion-capture side: codecs for the systems a lab has, the frame
//! conversion into incline's frames, and the gate that keeps bad poses out.
//!
//! Data flow: mocap server (Motive, QTM, or `incline emulate`) → UDP/TCP → **client
//! wrapper** ([`net`]) → codec ([`natnet`], [`qualisys`]) → [`frame::FrameMap`] →
//! [`gate::Gate`] → `MocapPose` (runtime's wire type) → estimator.
//!
//! - [`natnet`]: OptiTrack NatNet 3.x/4.x, client and server side, no IO.
//! - [`qualisys`]: Qualisys Track Manager RT protocol (TCP, 6DOF), both sides, no IO.
//! - [`frame`]: mocap world (Y or Z up) and rigid-body frame → ours; pure.
//! - [`gate`]: stale / jumping / tracking-invalid poses flagged and counted; pure.
//! - [`config`]: the `[mocap]` section (`source = "natnet://HOST:PORT"`) and the
//!   emulator's server settings, with `validate()` naming the key.
//! - [`net`]: the only IO: thin socket wrappers (client: connect, receive, decode;
//!   server: answer requests, send frames).

pub mod config;
pub mod frame;
pub mod gate;
pub mod natnet;
pub mod net;
pub mod qualisys;
mod wire;

pub use config::{MocapConfig, Protocol, ServerConfig, Source};
pub use frame::{FrameMap, MocapFramePose, UpAxis};
pub use gate::{Candidate, Gate, GateCounts, GateParams, Rejection};
