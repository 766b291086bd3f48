//! The process bodies of `incline up`, and what they share. Each is IO-free logic
//! (`SimLogic`, `EstimatorLogic`, `ControllerLogic`; the bridge's is
//! `incline_bridge::link::Bridge`), unit-tested without shared memory, inside a
//! node that owns the ports:
//! - [`sim`]: `incline-sim`, the plant in real time, with the stand-in's socket;
//! - [`estimator`]: `incline-estimator`, the ESKF woken by its inputs;
//! - [`controller`]: `incline-controller`, the 500 Hz law;
//! - [`bridge`]: `incline-bridge`, motor commands to MAVLink and back;
//! - [`bridge_dds`]: `incline-bridge` with `bridge.autopilot = "px4-dds"`, to
//!   uXRCE-DDS (PX4 ≥ 1.15) and back;
//! - [`mocap`]: `incline-mocap`, the motion-capture client of `incline fly`;
//! - [`emulate`]: `incline emulate`, the plant as hardware (no shared memory);
//! - [`lifecycle`]: arguments, launcher commands, parent watch, exit codes;
//! - [`summary`]: the JSON each process leaves the launcher at exit.
//!
//! Protocol with the launcher, over the child's pipes:
//! - the child prints `ready` on stdout once its ports exist;
//! - the launcher writes `start <CLOCK_MONOTONIC ns>` on stdin: the sim's clock
//!   origin (warm-up begins there, the mission `sim.estimator_warmup_s` later);
//! - `stop`, end of stdin, SIGINT or SIGTERM: leave the loop, write the summary, exit;
//! - the sim prints `phase <name> <t_s>`, `done <t_s>`, and `armed <s>` (MAVLink path);
//! - each child asks for SIGTERM when the launcher dies (PR_SET_PDEATHSIG).

pub mod bridge;
pub mod bridge_dds;
pub mod controller;
pub mod emulate;
pub mod estimator;
pub mod lifecycle;
mod mavlink_io;
pub mod mocap;
pub mod sim;
pub mod summary;

pub use lifecycle::{
    announce, die_with_parent, exit_code, finish_hlog, mission_start_ns, start_hlog, step_ns,
    warmup_steps, ControllerTrigger, LauncherCommands, Lifecycle, MotorPath, NodeArgs, NodeError,
};
