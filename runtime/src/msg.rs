//! Every shared-memory message of incline, in one place (docs/design.md §5).
//!
//! Each message is `#[repr(C)]`, `Copy`, fixed size and starts with a [`Header`]:
//! the CLOCK_MONOTONIC time of the sensor sample it derives from, its own publish
//! time, and a sequence number, so every hop and the whole chain can be timed.
//! iceoryx2 matches types by name, size and alignment only, so each type pins a
//! versioned name in [`TYPE_NAME`](WireType::TYPE_NAME): bump the version whenever a
//! field changes, even if the size does not.

/// Implemented by every message type; the name is what iceoryx2 compares.
pub trait WireType: Copy + Default + Send + 'static {
    const TYPE_NAME: &'static str;
}

/// Timing and ordering header carried first by every message.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Header {
    /// CLOCK_MONOTONIC (or simulated) time of the originating sensor sample, ns.
    pub sample_time_ns: u64,
    /// Time this message was published, ns (same clock).
    pub publish_time_ns: u64,
    /// Per-publisher sequence number, starting at 1.
    pub seq: u64,
}

/// Motion-capture pose of the vehicle's body frame (120 Hz).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MocapPose {
    pub header: Header,
    pub pos_world_m: [f64; 3],
    /// Unit quaternion world_from_body, [w, x, y, z].
    pub quat_world_from_body: [f64; 4],
}

/// One IMU sample: body rates and specific force (accelerometer), body frame.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ImuSample {
    pub header: Header,
    pub gyro_body_radps: [f64; 3],
    /// Specific force (acceleration minus gravity), m/s².
    pub accel_body_mps2: [f64; 3],
}

/// The estimator's output at IMU rate.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StateEstimate {
    pub header: Header,
    pub pos_world_m: [f64; 3],
    pub vel_world_mps: [f64; 3],
    /// world_from_body, [w, x, y, z].
    pub quat_world_from_body: [f64; 4],
    pub rate_body_radps: [f64; 3],
    pub gyro_bias_radps: [f64; 3],
    pub accel_bias_mps2: [f64; 3],
    /// Diagonal of the error-state covariance: δp, δv, δθ, δb_g, δb_a.
    pub covariance_diag: [f64; 15],
    /// Link elevation φ, azimuth δ and their rates (rad, rad/s).
    pub link_angles_rad: [f64; 2],
    pub link_rates_radps: [f64; 2],
    /// Estimated tether tension f̂_L, N.
    pub tension_n: f64,
    /// 1 when the link is taut (with hysteresis).
    pub taut: u8,
    /// 1 when the mocap has been missing beyond its timeout.
    pub degraded: u8,
    pub _pad: [u8; 2],
    /// Age of the newest mocap correction applied (estimate time − its capture
    /// time), µs; `u32::MAX` before any (or beyond 71 min). The controller's
    /// mocap-loss abort reads it (`controller.mocap_loss_abort_s`).
    pub mocap_age_us: u32,
}

impl StateEstimate {
    /// [`StateEstimate::mocap_age_us`] in seconds; `None` before any correction.
    pub fn mocap_age_s(&self) -> Option<f64> {
        (self.mocap_age_us != u32::MAX).then(|| f64::from(self.mocap_age_us) * 1e-6)
    }
}

/// Commanded propeller speeds from the controller (500 Hz).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MotorCommand {
    pub header: Header,
    /// Propeller speeds, rad/s, PX4 quad-× order; all finite, within limits.
    pub rotor_speed_radps: [f64; 4],
    /// 1 while the motors should spin; 0 commands them stopped.
    pub armed: u8,
    /// Mission phase index (see the controller's mission), for recording.
    pub phase: u8,
    /// 1: the controller's pre-mission hold (the scenario's initial command, no sensor
    /// sample behind it: `sample_time_ns` is when it was made); 0: computed from the
    /// estimate of the IMU sample at `sample_time_ns`. Latencies from the IMU sample
    /// (`latency_us.imu_to_motor_frame`, ...) count only the latter.
    pub hold: u8,
    pub _pad: [u8; 5],
}

/// The controller's flat reference and nominal tension behind each command (500 Hz),
/// for recording and plots (nobody controls on it).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ControllerStatus {
    /// `sample_time_ns`: the estimate's sample time, as the command's.
    pub header: Header,
    /// φ_d, δ_d, rad, and their first and second derivatives.
    pub q_rad: [f64; 2],
    pub q_dot_radps: [f64; 2],
    pub q_ddot_radps2: [f64; 2],
    /// ϑ_A,d and the yaw reference, rad.
    pub theta_a_rad: f64,
    pub yaw_rad: f64,
    /// Commanded collective thrust and the nominal tension f_L,n of the outer loop, N.
    pub thrust_n: f64,
    pub nominal_tension_n: f64,
    /// Mission phase index (as `MotorCommand::phase`).
    pub phase: u8,
    /// 1 while the reference is the tethered controller's (it flies on the tether).
    pub tethered: u8,
    pub _pad: [u8; 6],
}

/// What the plant really did (sim only): for reports, recording and tests.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GroundTruth {
    pub header: Header,
    pub pos_world_m: [f64; 3],
    pub vel_world_mps: [f64; 3],
    pub quat_world_from_body: [f64; 4],
    pub rate_body_radps: [f64; 3],
    pub rotor_speed_radps: [f64; 4],
    pub tension_n: f64,
    /// Sum of the landers' normal forces, N.
    pub normal_force_n: f64,
    /// Number of landers in contact.
    pub contacts: u8,
    pub _pad: [u8; 7],
}

/// The bridge's view of the autopilot link.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LinkStatus {
    pub header: Header,
    /// Time of the last autopilot heartbeat, ns (0: never).
    pub last_heartbeat_ns: u64,
    /// PX4 custom mode from the heartbeat.
    pub custom_mode: u32,
    pub armed: u8,
    pub offboard: u8,
    /// 1 when the heartbeat has timed out.
    pub link_lost: u8,
    pub _pad: u8,
    /// Last TIMESYNC round trip, ns.
    pub timesync_rtt_ns: u64,
    /// Frames dropped as malformed (bad CRC, truncated, bad signature).
    pub frames_dropped: u64,
    pub frames_received: u64,
}

/// One STATUSTEXT from the autopilot, as the bridge received it (bridge → recorder;
/// the bridge's report lists them too). `header.sample_time_ns` and
/// `publish_time_ns` are the receive time (the autopilot's text has no time of its
/// own that incline could trust). Every text is published: readers drain the topic.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AutopilotText {
    pub header: Header,
    /// MAV_SEVERITY: 0 emergency, 1 alert, 2 critical, 3 error, 4 warning, 5 notice,
    /// 6 info, 7 debug.
    pub severity: u8,
    /// Bytes of `text` in use (≤ [`AutopilotText::MAX_LEN`]).
    pub len: u8,
    /// UTF-8 (as sent; the reader replaces invalid sequences), not NUL-terminated.
    pub text: [u8; AutopilotText::MAX_LEN],
    pub _pad: [u8; 4],
}

impl AutopilotText {
    /// STATUSTEXT's text field: 50 bytes (longer texts are chunked by the sender).
    pub const MAX_LEN: usize = 50;

    /// `text` cut to [`Self::MAX_LEN`] bytes (at a character boundary).
    pub fn new(header: Header, severity: u8, text: &str) -> Self {
        let mut end = text.len().min(Self::MAX_LEN);
        while !text.is_char_boundary(end) {
            end -= 1;
        }
        let mut out = Self {
            header,
            severity,
            len: end as u8,
            ..Self::default()
        };
        out.text[..end].copy_from_slice(&text.as_bytes()[..end]);
        out
    }

    /// The text (invalid UTF-8 replaced).
    pub fn text(&self) -> String {
        let n = usize::from(self.len).min(Self::MAX_LEN);
        String::from_utf8_lossy(&self.text[..n]).into_owned()
    }

    /// MAV_SEVERITY's name in lower case (`"critical"`, ...; `"unknown"` beyond 7).
    pub fn severity_name(severity: u8) -> &'static str {
        match severity {
            0 => "emergency",
            1 => "alert",
            2 => "critical",
            3 => "error",
            4 => "warning",
            5 => "notice",
            6 => "info",
            7 => "debug",
            _ => "unknown",
        }
    }
}

// Manual: `Default` is not derived for arrays longer than 32.
impl Default for AutopilotText {
    fn default() -> Self {
        Self {
            header: Header::default(),
            severity: 0,
            len: 0,
            text: [0; Self::MAX_LEN],
            _pad: [0; 4],
        }
    }
}

/// What an operator asked for (`incline up`'s stdin, see `src/launch/operator.rs`).
/// Stored as a `u8` in [`OperatorCommand::kind`]: an unknown value is ignored by
/// every reader, so shared memory never holds an invalid enum.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum OperatorKind {
    /// The bridge leaves `Failed` (after a takeover or a kill); it takes the motors
    /// back only when the autopilot is armed in OFFBOARD again (docs/design.md §5).
    ResetBridge = 1,
    /// The mission's abort: the controller flies back to the tethered hover.
    Abort = 2,
    /// The bridge's forced kill path (`bridge.kill_method`).
    Kill = 3,
}

impl OperatorKind {
    pub const ALL: [OperatorKind; 3] = [
        OperatorKind::ResetBridge,
        OperatorKind::Abort,
        OperatorKind::Kill,
    ];
    pub fn from_u8(v: u8) -> Option<OperatorKind> {
        Self::ALL.into_iter().find(|k| *k as u8 == v)
    }
    /// The word an operator types.
    pub fn word(self) -> &'static str {
        match self {
            OperatorKind::ResetBridge => "reset",
            OperatorKind::Abort => "abort",
            OperatorKind::Kill => "kill",
        }
    }
}

/// One operator command (launcher → bridge, controller). `header.seq` numbers the
/// commands of the launcher; readers take every one (not only the newest) and ignore
/// commands published before they started (a restarted process does not replay the
/// last one).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct OperatorCommand {
    pub header: Header,
    /// [`OperatorKind`] as `u8` (0: none).
    pub kind: u8,
    pub _pad: [u8; 7],
}

impl OperatorCommand {
    pub fn new(kind: OperatorKind) -> Self {
        Self {
            kind: kind as u8,
            ..Self::default()
        }
    }
    pub fn kind(&self) -> Option<OperatorKind> {
        OperatorKind::from_u8(self.kind)
    }
}

/// A topic's name with the message type it carries, like the `# TOPICS` line of a PX4
/// `.msg` file: the one home of every topic name (see [`topics`]). The name is checked
/// when the constant is built (non-empty ASCII letters, digits, `_`, `-`, `.`), so a bad
/// name is a compile error.
pub struct Topic<T> {
    name: &'static str,
    _msg: core::marker::PhantomData<fn() -> T>,
}

impl<T> Topic<T> {
    /// Panics (at compile time for a `const`) on an invalid name.
    pub const fn new(name: &'static str) -> Self {
        assert!(
            topic_name_ok(name),
            "topic names are non-empty [A-Za-z0-9_.-]"
        );
        Self {
            name,
            _msg: core::marker::PhantomData,
        }
    }

    /// The name under the run's prefix (`"{prefix}/{name}"` in shared memory).
    pub const fn name(&self) -> &'static str {
        self.name
    }
}

const fn topic_name_ok(name: &str) -> bool {
    let b = name.as_bytes();
    if b.is_empty() {
        return false;
    }
    let mut i = 0;
    while i < b.len() {
        let c = b[i];
        if !(c.is_ascii_alphanumeric() || c == b'_' || c == b'-' || c == b'.') {
            return false;
        }
        i += 1;
    }
    true
}

// Manual impls: no bounds on `T` (the type is only a marker).
impl<T> Clone for Topic<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Topic<T> {}
impl<T> PartialEq for Topic<T> {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name
    }
}
impl<T> Eq for Topic<T> {}
impl<T> core::fmt::Debug for Topic<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "Topic<{}>({:?})", core::any::type_name::<T>(), self.name)
    }
}
impl<T> core::fmt::Display for Topic<T> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name)
    }
}
impl<T> AsRef<str> for Topic<T> {
    fn as_ref(&self) -> &str {
        self.name
    }
}

/// Every topic of an incline run (publisher → subscribers, rate).
pub mod topics {
    use super::*;

    /// Sim's motion capture → estimator, bridge (ATT_POS_MOCAP), recorder; 120 Hz.
    pub const MOCAP: Topic<MocapPose> = Topic::new("mocap");
    /// IMU samples the estimator runs on (sim's IMU, or the bridge's with
    /// `--imu-topic imu`); 1 kHz.
    pub const IMU: Topic<ImuSample> = Topic::new("imu");
    /// IMU decoded by the bridge from the autopilot's HIGHRES_IMU when the sim's IMU
    /// drives the estimator (recorded, compared).
    pub const IMU_AUTOPILOT: Topic<ImuSample> = Topic::new("imu_autopilot");
    /// Estimator → controller, recorder; at IMU rate.
    pub const ESTIMATE: Topic<StateEstimate> = Topic::new("estimate");
    /// Controller → bridge (and sim without a bridge); 500 Hz.
    pub const MOTOR_COMMAND: Topic<MotorCommand> = Topic::new("motor_command");
    /// Controller → recorder: the reference behind each command; 500 Hz.
    pub const CONTROLLER_STATUS: Topic<ControllerStatus> = Topic::new("controller_status");
    /// Sim → recorder, launcher: what the plant did; at physics rate.
    pub const GROUND_TRUTH: Topic<GroundTruth> = Topic::new("ground_truth");
    /// Bridge → recorder, launcher: the autopilot link; 10 Hz and on change.
    pub const LINK_STATUS: Topic<LinkStatus> = Topic::new("link_status");
    /// Launcher (operator's stdin) → bridge, controller: `reset`, `abort`, `kill`.
    pub const OPERATOR: Topic<OperatorCommand> = Topic::new("operator");
    /// Bridge → recorder: every STATUSTEXT the autopilot sent; rare (a few per run).
    pub const AUTOPILOT_STATUSTEXT: Topic<AutopilotText> = Topic::new("autopilot_statustext");

    /// Every name above, for tools that list or tap all topics.
    pub const NAMES: [&str; 10] = [
        MOCAP.name(),
        IMU.name(),
        IMU_AUTOPILOT.name(),
        ESTIMATE.name(),
        MOTOR_COMMAND.name(),
        CONTROLLER_STATUS.name(),
        GROUND_TRUTH.name(),
        LINK_STATUS.name(),
        OPERATOR.name(),
        AUTOPILOT_STATUSTEXT.name(),
    ];
}

macro_rules! wire {
    ($t:ty, $name:literal) => {
        impl WireType for $t {
            const TYPE_NAME: &'static str = $name;
        }
    };
}
wire!(MocapPose, "incline::MocapPose/v1");
wire!(ImuSample, "incline::ImuSample/v1");
wire!(StateEstimate, "incline::StateEstimate/v2");
wire!(MotorCommand, "incline::MotorCommand/v2");
wire!(GroundTruth, "incline::GroundTruth/v1");
wire!(LinkStatus, "incline::LinkStatus/v1");
wire!(ControllerStatus, "incline::ControllerStatus/v1");
wire!(OperatorCommand, "incline::OperatorCommand/v1");
wire!(AutopilotText, "incline::AutopilotText/v1");

/// iceoryx2 compares the name returned here (with size and alignment), so it is the
/// pinned [`WireType::TYPE_NAME`], never Rust's own type name.
#[cfg(feature = "ipc")]
macro_rules! zero_copy_send {
    ($($t:ty),*) => {$(
        // SAFETY: every message is #[repr(C)], Copy, fixed size and made only of
        // integers, floats and arrays of them (padding is explicit): no pointers, no
        // heap; the layout is pinned by the test below.
        unsafe impl iceoryx2::prelude::ZeroCopySend for $t {
            unsafe fn type_name() -> &'static str {
                <$t as WireType>::TYPE_NAME
            }
        }
    )*};
}
#[cfg(feature = "ipc")]
zero_copy_send!(
    MocapPose,
    ImuSample,
    StateEstimate,
    MotorCommand,
    GroundTruth,
    LinkStatus,
    ControllerStatus,
    OperatorCommand,
    AutopilotText
);

#[cfg(test)]
mod tests {
    use super::*;
    use std::mem::{align_of, size_of};

    /// The layout is part of the wire contract: a change here must bump the
    /// version in the type name.
    #[test]
    fn message_layouts_are_pinned() {
        assert_eq!(size_of::<Header>(), 24);
        assert_eq!(size_of::<MocapPose>(), 24 + 7 * 8);
        assert_eq!(size_of::<ImuSample>(), 24 + 6 * 8);
        assert_eq!(size_of::<StateEstimate>(), 24 + 39 * 8 + 8);
        assert_eq!(size_of::<MotorCommand>(), 24 + 4 * 8 + 8);
        assert_eq!(size_of::<GroundTruth>(), 24 + 19 * 8 + 8);
        assert_eq!(size_of::<LinkStatus>(), 24 + 8 + 8 + 3 * 8);
        assert_eq!(size_of::<ControllerStatus>(), 24 + 10 * 8 + 8);
        assert_eq!(size_of::<OperatorCommand>(), 24 + 8);
        assert_eq!(size_of::<AutopilotText>(), 24 + 56);
        assert_eq!(align_of::<StateEstimate>(), 8);
    }

    #[test]
    fn topic_names_are_unique_and_match_the_constants() {
        for (i, a) in topics::NAMES.iter().enumerate() {
            assert!(topic_name_ok(a), "{a}");
            for b in &topics::NAMES[i + 1..] {
                assert_ne!(a, b);
            }
        }
        assert_eq!(topics::IMU.name(), "imu");
        assert_eq!(topics::IMU_AUTOPILOT.to_string(), "imu_autopilot");
        assert_ne!(topics::IMU, topics::IMU_AUTOPILOT);
    }

    #[test]
    fn operator_kinds_round_trip_and_unknown_values_are_none() {
        for k in OperatorKind::ALL {
            assert_eq!(OperatorCommand::new(k).kind(), Some(k));
        }
        assert_eq!(OperatorKind::from_u8(0), None);
        assert_eq!(OperatorKind::from_u8(200), None);
    }

    #[test]
    fn autopilot_text_is_cut_at_a_character_boundary_and_round_trips() {
        let t = AutopilotText::new(Header::default(), 2, "Disarming denied! Not landed");
        assert_eq!(t.text(), "Disarming denied! Not landed");
        assert_eq!(AutopilotText::severity_name(t.severity), "critical");
        // 49 ASCII bytes then a 2-byte character: cut before it, never inside.
        let long = format!("{}é and more", "a".repeat(49));
        let t = AutopilotText::new(Header::default(), 6, &long);
        assert_eq!(t.len, 49);
        assert_eq!(t.text(), "a".repeat(49));
        assert_eq!(AutopilotText::severity_name(9), "unknown");
    }

    #[test]
    fn bad_topic_names_are_refused() {
        for bad in ["", "a b", "a/b", "ü"] {
            assert!(!topic_name_ok(bad), "{bad:?}");
            assert!(std::panic::catch_unwind(|| Topic::<ImuSample>::new(bad)).is_err());
        }
    }

    #[test]
    fn every_message_starts_with_its_header() {
        let m = MotorCommand {
            header: Header {
                seq: 7,
                ..Default::default()
            },
            ..Default::default()
        };
        let p = &m as *const MotorCommand as *const Header;
        // SAFETY: MotorCommand is repr(C) with Header as its first field.
        assert_eq!(unsafe { (*p).seq }, 7);
    }
}
