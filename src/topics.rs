//! Every shared-memory topic of a run, once (the service is `"{prefix}/{topic}"`).
//! The message type of each is in the comment; the types live in
//! `incline_runtime::msg`.

/// `MocapPose`, 120 Hz: sim → estimator, bridge (forwarded as ATT_POS_MOCAP).
pub const MOCAP: &str = "mocap";
/// `ImuSample`, 500 Hz: sim → estimator.
pub const IMU: &str = "imu";
/// `ImuSample` decoded from the autopilot's HIGHRES_IMU: bridge → recorder.
pub const AUTOPILOT_IMU: &str = "imu_autopilot";
/// `StateEstimate`, 500 Hz: estimator → controller, sim (error figures).
pub const ESTIMATE: &str = "estimate";
/// `MotorCommand`, 500 Hz: controller → bridge (or the sim on the shm path), estimator.
pub const MOTOR_COMMAND: &str = "motor_command";
/// `ControllerStatus`, 500 Hz: controller → recorder (reference, nominal tension).
pub const CONTROLLER_STATUS: &str = "controller_status";
/// `GroundTruth`, 1 kHz: sim → recorder.
pub const GROUND_TRUTH: &str = "ground_truth";
/// `LinkStatus` of the MAVLink link, 10 Hz and on change: bridge → recorder.
pub const LINK_STATUS: &str = "link_status";
