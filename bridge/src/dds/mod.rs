//! PX4 ≥ 1.15 over uXRCE-DDS: direct motor commands (ActuatorMotors in OFFBOARD)
//! through a Micro XRCE-DDS Agent, for PX4 releases without SET_ACTUATOR_CONTROL_TARGET.
//!
//! Data flow: controller → (MotorCommand, shm) → [`link::DdsBridge`] →
//! ActuatorMotors / OffboardControlMode / VehicleCommand → DDS (`rt/fmu/in/...`) →
//! Agent → PX4 (or the sim's [`standin::DdsStandIn`]); vehicle_status,
//! sensor_combined, vehicle_command_ack, ... (`rt/fmu/out/...`) → bridge →
//! (ImuSample, shm).
//!
//! - [`cdr`]: plain CDR (XCDR1 LE) reader/writer.
//! - [`msgs`]: the px4_msgs types, field for field, with their codecs.
//! - [`topics`]: DDS topic names per PX4 release (`_v1` suffixes of 1.16).
//! - [`thrust`]: rotor speed ↔ ActuatorMotors.control, matched to THR_MDL_FAC.
//! - [`link`]: the bridge's pure state machine (sequence, watchdog, clock).
//! - [`standin`]: PX4 ≥ 1.15's rules as a pure state machine.
//! - `participant` (feature `dds`): the only IO, a rustdds participant with
//!   best-effort, volatile, keep-last readers and writers carrying raw CDR bodies.

pub mod cdr;
pub mod link;
pub mod msgs;
#[cfg(feature = "dds")]
pub mod participant;
pub mod standin;
pub mod thrust;
pub mod topics;
