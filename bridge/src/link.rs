//! The bridge's protocol state machine, pure: motor commands (rad/s) and received
//! autopilot frames go in with their time, MAVLink frames to the autopilot and IMU /
//! link status for shared memory come out.
//!
//! Data flow: controller → `on_motor_command` → [`Bridge::tick`] → SET_ACTUATOR_CONTROL_TARGET
//! (+ HEARTBEAT 1 Hz, the OFFBOARD/arm COMMAND_LONGs, TIMESYNC, ATT_POS_MOCAP) →
//! transport → autopilot; autopilot → transport → [`Bridge::on_datagram`] →
//! [`Inbound`] (ImuSample, attitude) and [`Bridge::status`] (LinkStatus).
//!
//! OFFBOARD/arm sequence (PX4 1.13 accepts actuator setpoints only in OFFBOARD):
//! - `Idle` → (fresh commands asking for armed motors) `Streaming` setpoints for
//!   `offboard_stream_s` → `RequestingOffboard` (DO_SET_MODE, retried) → `Arming`
//!   (COMPONENT_ARM_DISARM, retried) → `Active`; a stale gap in `Streaming` shorter
//!   than 80 % of `autopilot_com_of_loss_t_s` keeps the stream's start (only fresh
//!   commands advance it), a longer one or commands not asking for armed motors give
//!   `Idle`;
//! - `armed = 0` while armed: `Disarming` → `Idle`. Throttle-0 setpoints keep
//!   flowing (PX4 stays in OFFBOARD; its land detector sees motor 4 at zero) and the
//!   non-forced disarm is retried every `command_retry_s`, since PX4 1.13 refuses it
//!   ("Disarming denied! Not landed") until its land detector agrees. When it still
//!   refuses after `disarm_timeout_s` and the controller's own contact test holds
//!   (the commands are the `motors_off` phase, [`MOTORS_OFF_PHASE`], entered only
//!   after a confirmed contact and rest on the surface), the bridge forces it
//!   (param2 = 21196, `forced_disarms_on_contact`); without that test it never
//!   forces and never stops the zero setpoints (stopping them would start PX4's
//!   offboard-loss failsafe, which flips a vehicle on the pass-through mixer): it
//!   keeps asking (`disarms_overdue_without_contact`). Only an unanswered forced
//!   disarm gives `Failed(DisarmNotAccepted)` (docs/design.md §5);
//! - the motors are never taken back: once the autopilot was seen armed in OFFBOARD,
//!   leaving OFFBOARD or disarming on its own gives `Failed` at once, and in `Failed`
//!   no setpoint is sent, OFFBOARD is never requested and nothing is armed until the
//!   operator calls [`Bridge::operator_reset`] (`auto_reengage` is off by default and
//!   only for the sim's restart test);
//! - [`Bridge::kill`]: flight termination or forced disarm, resent until acknowledged;
//!   setpoints stop at once; a reset before the acknowledgement is ignored;
//! - hands-off (after an operator reset that followed a takeover or a kill, and in a
//!   bridge restarted mid-flight, [`Bridge::resuming`]): the bridge never requests a
//!   mode and never arms; it streams setpoints only while the autopilot's heartbeat,
//!   one received after the reset, says armed in OFFBOARD and fresh commands ask for
//!   armed motors (the motors are
//!   the companion's again only when someone else put the autopilot there). A
//!   resuming bridge asks for a heartbeat at once (MAV_CMD_REQUEST_MESSAGE) and, when
//!   the first one says not armed in OFFBOARD, stops for good
//!   (`Failed(NotResumable)`).
//!
//! Peer check: only frames with the autopilot's system AND component id change state;
//! others are counted and dropped. STATUSTEXT is queued for the process
//! ([`Bridge::pop_status_text`]). Link loss: `heartbeat_missed_limit` missed
//! heartbeats of `autopilot_heartbeat_period_s` (a lossy serial link loses one now
//! and then). HIGHRES_IMU is requested at `imu_rate_hz` with SET_MESSAGE_INTERVAL,
//! resent until acknowledged (again after each link loss).
//!
//! Watchdog: a motor command older than `command_timeout_s` is stale; stale commands
//! are never forwarded and the configured [`CommandFailsafe`] applies.

use incline_runtime::msg::{Header, ImuSample, LinkStatus, MocapPose, MotorCommand};
use mavlink::dialects::common::{MavCmd, MavMessage, MavModeFlag, MavResult};
use serde::{Deserialize, Serialize};

use std::collections::VecDeque;

use crate::codec::{self, Decoder, Encoder, Frame, Outbox, Px4Mode, SigningKey, StreamDecoder};
use crate::map::{CompensationStats, Compensator, ThrottleMap, VoltageCompensation};
use crate::{check_range, s_to_ns, ParamError};

/// `MotorCommand::phase` of the controller's `motors_off` (controller/src/mission,
/// `Phase::MotorsOff`): in a landing it is entered only once the controller's contact
/// test held (contact confirmed, then at rest on the surface for `settle_s`). The
/// bridge forces a disarm that PX4's land detector keeps refusing only then.
pub const MOTORS_OFF_PHASE: u8 = 4;

/// `heartbeat_poll_hz`'s default: a takeover is seen within 20 ms (10 controller
/// periods) for about 2.3 kB/s each way on the link (`budget`: it fits 921600 baud
/// beside 500 Hz setpoints and 500 Hz HIGHRES_IMU; docs/design.md §5).
pub const DEFAULT_HEARTBEAT_POLL_HZ: f64 = 50.0;

/// What the bridge does while motor commands are stale.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CommandFailsafe {
    /// Send no actuator setpoints, so the autopilot's own offboard-loss failsafe
    /// engages after its timeout (PX4 `COM_OF_LOSS_T`). Default.
    StopSending,
    /// Keep sending throttle 0 (idle speed) at the controller rate.
    SendIdle,
}

/// Which autopilot protocol the bridge process speaks (config `bridge.autopilot`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum AutopilotProtocol {
    /// MAVLink 2 SET_ACTUATOR_CONTROL_TARGET (PX4 ≤ 1.13): this struct's keys. Default.
    #[default]
    #[serde(rename = "px4-mavlink")]
    Px4Mavlink,
    /// uXRCE-DDS ActuatorMotors (PX4 ≥ 1.15): the keys of `bridge.dds`.
    #[serde(rename = "px4-dds")]
    Px4Dds,
}

impl AutopilotProtocol {
    pub fn name(self) -> &'static str {
        match self {
            AutopilotProtocol::Px4Mavlink => "px4-mavlink",
            AutopilotProtocol::Px4Dds => "px4-dds",
        }
    }
}

/// Bridge parameters (config table `bridge`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BridgeParams {
    /// The protocol: `"px4-mavlink"` (default; the keys below) or `"px4-dds"`
    /// (`bridge.dds`).
    pub autopilot: AutopilotProtocol,
    /// Where to send MAVLink, mavlink address syntax (`udpout:host:port`,
    /// `udpin:host:port`, `serial:/dev/ttyX:baud`).
    pub autopilot_url: String,
    /// File with the 32-byte MAVLink 2 signing key (raw or 64 hex digits). When set,
    /// every frame sent is signed and unsigned or wrongly signed frames are dropped.
    pub signing_key_file: Option<String>,
    /// Signing link id of this link (0..=255).
    pub signing_link_id: u8,
    /// Our system id (1..=255); MAVLink convention: the companion shares the vehicle's.
    pub system_id: u8,
    /// Our component id (1..=255); default 191 = MAV_COMP_ID_ONBOARD_COMPUTER.
    pub component_id: u8,
    /// The autopilot's system id (1..=255); frames from any other system are ignored
    /// and counted.
    pub autopilot_system_id: u8,
    /// The autopilot's component id (1..=255); default 1 = MAV_COMP_ID_AUTOPILOT1.
    pub autopilot_component_id: u8,
    /// Controller period, s (0.0001..=1); the failsafe idle stream uses it.
    pub controller_period_s: f64,
    /// Age after which a motor command is stale, s (> 0, default 3 controller periods).
    pub command_timeout_s: f64,
    /// What to do while commands are stale.
    pub command_failsafe: CommandFailsafe,
    /// HEARTBEAT period, s (0.05..=5).
    pub heartbeat_period_s: f64,
    /// Explicit autopilot heartbeat timeout for link loss, s (0.1..=60); unset:
    /// `(heartbeat_missed_limit + 0.5) × autopilot_heartbeat_period_s`.
    pub heartbeat_timeout_s: Option<f64>,
    /// The autopilot's heartbeat period, s (PX4: 1).
    pub autopilot_heartbeat_period_s: f64,
    /// Heartbeats that may be missed before the link counts as lost (1..=100).
    pub heartbeat_missed_limit: u32,
    /// HIGHRES_IMU rate asked with SET_MESSAGE_INTERVAL, Hz (0: don't ask; ≤ 1000).
    pub imu_rate_hz: f64,
    /// While engaged (armed in OFFBOARD), ask for a HEARTBEAT this often with
    /// MAV_CMD_REQUEST_MESSAGE, Hz (0: never; ≤ 500; default [`DEFAULT_HEARTBEAT_POLL_HZ`]).
    /// PX4 1.13 streams HEARTBEAT at a constant 1 Hz and refuses SET_MESSAGE_INTERVAL
    /// for it, but answers a request at once: a takeover is seen within one poll
    /// instead of up to a second.
    pub heartbeat_poll_hz: f64,
    /// The autopilot's COM_OF_LOSS_T, s: commands stale for 80 % of it end the
    /// engagement (`Failed`), since PX4 may already be in its failsafe.
    pub autopilot_com_of_loss_t_s: f64,
    /// A non-forced disarm is retried this long (PX4 refuses it until landed), s.
    pub disarm_timeout_s: f64,
    /// TIMESYNC request period, s (0.01..=60).
    pub timesync_period_s: f64,
    /// Run the OFFBOARD/arm sequence (false: only stream setpoints; a human arms).
    pub auto_arm: bool,
    /// Setpoints streamed before DO_SET_MODE(OFFBOARD) is sent, s (0..=10).
    pub offboard_stream_s: f64,
    /// Wait for a COMMAND_ACK before resending a command, s (0.01..=10).
    pub command_retry_s: f64,
    /// Sends of one command before the sequence fails (1..=100).
    pub command_attempts: u32,
    /// Leave `Failed(CommandsStaleBeyondOffboardLoss)` by itself when fresh commands
    /// ask for armed motors again (never after a takeover, a kill or in hands-off).
    /// Default false (never); only the sim's controller-restart test sets it. Never on
    /// a vehicle.
    pub auto_reengage: bool,
    /// How the operator's `kill` stops the motors: `forced_disarm` (default;
    /// PX4 1.13 ships flight termination disabled by CBRK_FLIGHTTERM) or
    /// `flight_termination`.
    pub kill_method: KillMethod,
    /// Forward mocap poses as ATT_POS_MOCAP.
    pub forward_mocap: bool,
    /// Rotor speed → throttle.
    pub map: ThrottleMap,
    /// Throttle scaled for the battery voltage the autopilot reports (SYS_STATUS,
    /// BATTERY_STATUS); see [`crate::map`].
    pub battery_compensation: VoltageCompensation,
    /// The uXRCE-DDS bridge (`autopilot = "px4-dds"`).
    pub dds: crate::dds::link::DdsBridgeParams,
}

impl Default for BridgeParams {
    fn default() -> Self {
        Self {
            autopilot: AutopilotProtocol::Px4Mavlink,
            autopilot_url: "udpout:127.0.0.1:14580".into(),
            signing_key_file: None,
            signing_link_id: 0,
            system_id: 1,
            component_id: 191,
            autopilot_system_id: 1,
            autopilot_component_id: 1,
            controller_period_s: 0.002,
            command_timeout_s: 0.006,
            command_failsafe: CommandFailsafe::StopSending,
            heartbeat_period_s: 1.0,
            heartbeat_timeout_s: None,
            autopilot_heartbeat_period_s: 1.0,
            heartbeat_missed_limit: 3,
            imu_rate_hz: 500.0,
            heartbeat_poll_hz: DEFAULT_HEARTBEAT_POLL_HZ,
            disarm_timeout_s: 5.0,
            autopilot_com_of_loss_t_s: 1.0,
            timesync_period_s: 1.0,
            auto_arm: true,
            offboard_stream_s: 1.0,
            command_retry_s: 0.2,
            command_attempts: 5,
            auto_reengage: false,
            kill_method: KillMethod::ForcedDisarm,
            forward_mocap: true,
            map: ThrottleMap::default(),
            battery_compensation: VoltageCompensation::default(),
            dds: crate::dds::link::DdsBridgeParams::default(),
        }
    }
}

impl BridgeParams {
    /// Checks every range; errors name the key under `bridge.`.
    pub fn validate(&self) -> Result<(), ParamError> {
        let k = |s: &str| format!("bridge.{s}");
        if self.autopilot_url.split_once(':').is_none() {
            return Err(ParamError::new(
                k("autopilot_url"),
                "expected <protocol>:<address>",
            ));
        }
        for (name, id) in [
            ("system_id", self.system_id),
            ("component_id", self.component_id),
            ("autopilot_system_id", self.autopilot_system_id),
            ("autopilot_component_id", self.autopilot_component_id),
        ] {
            if id == 0 {
                return Err(ParamError::new(k(name), "must be within 1..=255"));
            }
        }
        check_range(
            k("controller_period_s"),
            self.controller_period_s,
            1e-4,
            1.0,
        )?;
        check_range(k("command_timeout_s"), self.command_timeout_s, 1e-5, 10.0)?;
        check_range(k("heartbeat_period_s"), self.heartbeat_period_s, 0.05, 5.0)?;
        if let Some(t) = self.heartbeat_timeout_s {
            check_range(k("heartbeat_timeout_s"), t, 0.1, 60.0)?;
        }
        check_range(
            k("autopilot_heartbeat_period_s"),
            self.autopilot_heartbeat_period_s,
            0.01,
            10.0,
        )?;
        if !(1..=100).contains(&self.heartbeat_missed_limit) {
            return Err(ParamError::new(
                k("heartbeat_missed_limit"),
                "must be within 1..=100",
            ));
        }
        check_range(k("imu_rate_hz"), self.imu_rate_hz, 0.0, 1000.0)?;
        check_range(k("heartbeat_poll_hz"), self.heartbeat_poll_hz, 0.0, 500.0)?;
        check_range(k("disarm_timeout_s"), self.disarm_timeout_s, 0.1, 60.0)?;
        check_range(
            k("autopilot_com_of_loss_t_s"),
            self.autopilot_com_of_loss_t_s,
            0.01,
            60.0,
        )?;
        check_range(k("timesync_period_s"), self.timesync_period_s, 0.01, 60.0)?;
        check_range(k("offboard_stream_s"), self.offboard_stream_s, 0.0, 10.0)?;
        check_range(k("command_retry_s"), self.command_retry_s, 0.01, 10.0)?;
        if !(1..=100).contains(&self.command_attempts) {
            return Err(ParamError::new(
                k("command_attempts"),
                "must be within 1..=100",
            ));
        }
        self.map.validate("bridge.map")?;
        self.battery_compensation
            .validate("bridge.battery_compensation")?;
        self.dds.validate("bridge.dds")
    }

    /// Link-loss timeout in force, s.
    pub fn heartbeat_timeout(&self) -> f64 {
        self.heartbeat_timeout_s.unwrap_or(
            (f64::from(self.heartbeat_missed_limit) + 0.5) * self.autopilot_heartbeat_period_s,
        )
    }

    /// Why this configuration cannot talk to PX4 1.13, if it cannot: PX4 1.13 has no
    /// MAVLink signing, so a bridge that requires signed frames drops every frame of
    /// it (deaf). `target_px4_1_13` is the caller's statement of the target.
    pub fn px4_1_13_problem(&self, target_px4_1_13: bool) -> Option<String> {
        (target_px4_1_13 && self.signing_key_file.is_some()).then(|| {
            "bridge.signing_key_file: PX4 1.13 does not sign MAVLink; with a key the bridge \
             drops every unsigned frame from it and never sees a heartbeat"
                .to_string()
        })
    }
}

/// Why the OFFBOARD/arm sequence gave up.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SequenceFailure {
    /// DO_SET_MODE(OFFBOARD) not accepted within the attempts; last result code if any
    /// (MAV_RESULT).
    OffboardNotAccepted { last_result: Option<u8> },
    /// Arming not accepted within the attempts.
    ArmNotAccepted { last_result: Option<u8> },
    /// Disarming not accepted within the attempts.
    DisarmNotAccepted { last_result: Option<u8> },
    /// The autopilot, seen armed in OFFBOARD, left OFFBOARD by itself (its failsafe,
    /// or a pilot's mode switch).
    AutopilotLeftOffboard,
    /// The autopilot, seen armed in OFFBOARD, disarmed by itself (auto-disarm, RC
    /// kill, a GCS).
    AutopilotDisarmed,
    /// Motor commands were stale for most of the autopilot's offboard-loss timeout:
    /// its failsafe may have engaged, and PX4 would hand the motors back with the
    /// next setpoint, so the bridge does not resume.
    CommandsStaleBeyondOffboardLoss,
    /// A resuming bridge ([`Bridge::resuming`]) found the autopilot not armed in
    /// OFFBOARD in its first heartbeat: it does not take the motors.
    NotResumable { armed: bool, offboard: bool },
    /// [`Bridge::kill`] was called; `acknowledged` once the autopilot accepted it or
    /// reported itself disarmed.
    Killed {
        method: KillMethod,
        acknowledged: bool,
    },
}

impl SequenceFailure {
    /// True when the motors were taken from the bridge (a takeover, stale commands
    /// beyond the offboard-loss timeout, a refused resume) or killed: after an operator
    /// reset the bridge is hands-off.
    pub fn motors_were_taken(&self) -> bool {
        matches!(
            self,
            SequenceFailure::AutopilotLeftOffboard
                | SequenceFailure::AutopilotDisarmed
                | SequenceFailure::CommandsStaleBeyondOffboardLoss
                | SequenceFailure::NotResumable { .. }
                | SequenceFailure::Killed { .. }
        )
    }
}

/// How [`Bridge::kill`] stops the motors.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum KillMethod {
    /// MAV_CMD_COMPONENT_ARM_DISARM param1 = 0, param2 = 21196 (PX4 disarms in flight).
    ForcedDisarm,
    /// MAV_CMD_DO_FLIGHTTERMINATION param1 = 1 (outputs to failsafe values, for good).
    FlightTermination,
}

/// One STATUSTEXT from the autopilot.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct StatusText {
    /// Receive time, ns.
    pub rx_ns: u64,
    /// MAV_SEVERITY (0 emergency .. 7 debug).
    pub severity: u8,
    pub text: String,
}

/// STATUSTEXTs kept for the process at most (older ones are dropped and counted).
pub const STATUS_TEXT_QUEUE: usize = 32;

/// Stage of the OFFBOARD/arm sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sequence {
    Idle,
    Streaming {
        since_ns: u64,
    },
    RequestingOffboard {
        attempts: u32,
        last_tx_ns: u64,
        last_result: Option<u8>,
    },
    Arming {
        attempts: u32,
        last_tx_ns: u64,
        last_result: Option<u8>,
    },
    Active {
        since_ns: u64,
    },
    Disarming {
        attempts: u32,
        last_tx_ns: u64,
        last_result: Option<u8>,
    },
    Failed(SequenceFailure),
}

impl Sequence {
    /// The failure an operator's reset may clear: any `Failed` but a kill the
    /// autopilot has not acknowledged yet (a reset never undoes a kill that has not
    /// been carried out). `None` for every other stage. Both bridges (MAVLink and
    /// DDS) reset through this.
    pub fn resettable_failure(self) -> Option<SequenceFailure> {
        match self {
            Sequence::Failed(SequenceFailure::Killed {
                acknowledged: false,
                ..
            }) => None,
            Sequence::Failed(why) => Some(why),
            _ => None,
        }
    }
}

/// Commands stale this long (80 % of the autopilot's COM_OF_LOSS_T, s) end an
/// engagement and the stream before OFFBOARD: the autopilot may already count its
/// offboard signal lost.
pub fn offboard_loss_limit_ns(com_of_loss_t_s: f64) -> u64 {
    s_to_ns(0.8 * com_of_loss_t_s)
}

/// Whether the stream before OFFBOARD (`Sequence::Streaming`) ends and the sequence
/// goes back to `Idle`, on both bridges: commands no longer asking for armed motors,
/// or commands stale for [`offboard_loss_limit_ns`] (`gap_ns` since the last one).
/// A shorter stale gap (a loaded machine: a few ms) only pauses the stream: nothing
/// advances until commands are fresh again, and the stream keeps its start.
pub fn stream_ends(wants_armed: bool, fresh: bool, gap_ns: u64, com_of_loss_t_s: f64) -> bool {
    !wants_armed || (!fresh && gap_ns >= offboard_loss_limit_ns(com_of_loss_t_s))
}

/// The autopilot as its heartbeat last described it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct AutopilotView {
    /// Receive time of its last heartbeat, ns.
    pub last_heartbeat_ns: Option<u64>,
    pub custom_mode: u32,
    pub armed: bool,
    pub offboard: bool,
    /// MAV_STATE value.
    pub system_status: u8,
}

/// Attitude reported by the autopilot (ATTITUDE_QUATERNION), in incline's frames.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AttitudeSample {
    pub header: Header,
    /// world_from_body, [w, x, y, z] (converted from PX4's NED/FRD).
    pub quat_world_from_body: [f64; 4],
    /// Body rates, FRD body frame, rad/s.
    pub rate_body_radps: [f64; 3],
}

/// What a received frame gives the bridge's process to publish.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Inbound {
    Imu(ImuSample),
    Attitude(AttitudeSample),
}

/// Counters of the bridge.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct BridgeStats {
    pub commands_received: u64,
    /// SET_ACTUATOR_CONTROL_TARGET frames carrying a controller command.
    pub setpoints_sent: u64,
    /// Idle setpoints sent by the `send_idle` failsafe.
    pub failsafe_setpoints_sent: u64,
    /// Times commands went stale.
    pub stale_events: u64,
    /// Times the autopilot heartbeat timed out.
    pub link_lost_events: u64,
    /// Frames with the autopilot's system and component id from the peer: the only
    /// ones that change state.
    pub autopilot_frames: u64,
    /// Frames from a system other than the autopilot's (ignored).
    pub wrong_system_frames: u64,
    /// Frames with the autopilot's system id but another component id (ignored).
    pub wrong_component_frames: u64,
    /// Datagrams from another UDP source than the locked peer
    /// ([`Bridge::on_foreign_datagram`]): never decoded into state, only counted by
    /// what they held: a frame claiming the autopilot's system and component id
    /// (spoofed), only frames of other ids, or no valid frame at all (malformed).
    pub foreign_source_datagrams: u64,
    pub foreign_source_spoofed: u64,
    pub foreign_source_other_ids: u64,
    pub foreign_source_malformed: u64,
    /// HEARTBEATs with the autopilot's ids among the foreign-source datagrams.
    pub foreign_source_autopilot_heartbeats: u64,
    /// COMMAND_ACKs addressed to another system or component (ignored).
    pub acks_not_for_us: u64,
    pub status_texts_received: u64,
    /// STATUSTEXTs dropped because the queue was full.
    pub status_texts_dropped: u64,
    /// SET_MESSAGE_INTERVAL commands sent.
    pub interval_requests_sent: u64,
    /// Kill commands sent.
    pub kill_commands_sent: u64,
    /// Times the autopilot took the motors (left OFFBOARD or disarmed by itself).
    pub takeovers: u64,
    /// Operator resets applied (left `Failed`), and those ignored (not in `Failed`,
    /// or a kill not yet acknowledged).
    pub operator_resets: u64,
    pub operator_resets_ignored: u64,
    /// [`Bridge::kill`] calls.
    pub kills: u64,
    /// Hands-off: times the bridge found the autopilot armed in OFFBOARD and streamed
    /// again (without asking for a mode or arming).
    pub hands_off_engagements: u64,
    /// MAV_CMD_REQUEST_MESSAGE(HEARTBEAT) sent by a resuming bridge.
    pub heartbeat_requests_sent: u64,
    /// MAV_CMD_REQUEST_MESSAGE(HEARTBEAT) sent while engaged (`heartbeat_poll_hz`).
    pub heartbeat_polls_sent: u64,
    /// Disarms PX4 still refused after `disarm_timeout_s` while the controller's
    /// contact test held: forced (param2 = 21196).
    pub forced_disarms_on_contact: u64,
    /// Disarms PX4 still refused after `disarm_timeout_s` without the controller's
    /// contact test: not forced, zero setpoints and non-forced retries go on.
    pub disarms_overdue_without_contact: u64,
    /// DO_SET_MODE(OFFBOARD) and COMPONENT_ARM_DISARM(arm) commands sent.
    pub offboard_requests_sent: u64,
    pub arm_requests_sent: u64,
    pub commands_sent: u64,
    pub acks_received: u64,
    pub imu_received: u64,
    pub mocap_sent: u64,
    pub timesync_responses: u64,
}

/// The bridge's state machine.
#[derive(Debug)]
pub struct Bridge {
    p: BridgeParams,
    enc: Encoder,
    dec: Decoder,
    out: Outbox,
    unix_offset_ns: u64,
    stats: BridgeStats,

    latest_cmd: Option<MotorCommand>,
    cmd_rx_ns: u64,
    cmd_pending: bool,
    stale: bool,
    stale_since_ns: Option<u64>,
    last_idle_tx_ns: Option<u64>,

    last_heartbeat_tx_ns: Option<u64>,
    ap: AutopilotView,
    link_lost: bool,

    seq: Sequence,
    /// Seen armed in OFFBOARD since the last reset (so a departure is a takeover).
    engaged: bool,
    /// Never request a mode or arm; stream only while the autopilot is armed in
    /// OFFBOARD (see the module doc).
    hands_off: bool,
    /// A resuming bridge before its first heartbeat: the decision is still open.
    resume_pending: bool,
    /// A heartbeat arrived since the last operator reset (or since the start):
    /// hands-off engages only on one (an older one may predate a kill's disarm).
    heartbeat_since_reset: bool,
    heartbeat_request_last_tx_ns: Option<u64>,
    heartbeat_request_attempts: u32,
    heartbeat_poll_last_tx_ns: Option<u64>,
    disarm_started_ns: Option<u64>,
    /// The current `Disarming` sends the forced disarm (param2 = 21196).
    disarm_forced: bool,
    /// The current `Disarming` passed `disarm_timeout_s` (counted once).
    disarm_overdue: bool,
    kill_last_tx_ns: Option<u64>,
    kill_attempts: u32,
    interval_acked: bool,
    interval_last_tx_ns: Option<u64>,
    interval_attempts: u32,
    texts: VecDeque<StatusText>,
    stream: Option<StreamDecoder>,
    /// Classifies foreign-source datagrams; its state is never the link's.
    foreign_dec: Decoder,

    last_timesync_tx_ns: Option<u64>,
    outstanding_ts1: Option<i64>,
    timesync_rtt_ns: Option<u64>,
    /// Autopilot clock minus ours, ns, from the lowest-RTT of the recent samples.
    timesync_offset_ns: Option<i64>,
    recent_sync: [(u64, i64); 8],
    recent_sync_len: usize,
    recent_sync_next: usize,

    pending_mocap: Option<MocapPose>,
    imu_seq: u64,
    attitude_seq: u64,
    status_seq: u64,
    comp: Compensator,
}

impl Bridge {
    /// A bridge without signing. Check `params` with [`BridgeParams::validate`] first.
    pub fn new(params: BridgeParams) -> Self {
        let enc = Encoder::new(params.system_id, params.component_id);
        Self {
            enc,
            dec: Decoder::new(),
            out: Outbox::default(),
            unix_offset_ns: 0,
            stats: BridgeStats::default(),
            latest_cmd: None,
            cmd_rx_ns: 0,
            cmd_pending: false,
            stale: false,
            stale_since_ns: None,
            last_idle_tx_ns: None,
            last_heartbeat_tx_ns: None,
            ap: AutopilotView::default(),
            link_lost: true,
            seq: Sequence::Idle,
            engaged: false,
            hands_off: false,
            resume_pending: false,
            heartbeat_since_reset: false,
            heartbeat_request_last_tx_ns: None,
            heartbeat_request_attempts: 0,
            heartbeat_poll_last_tx_ns: None,
            disarm_started_ns: None,
            disarm_forced: false,
            disarm_overdue: false,
            kill_last_tx_ns: None,
            kill_attempts: 0,
            interval_acked: false,
            interval_last_tx_ns: None,
            interval_attempts: 0,
            texts: VecDeque::with_capacity(STATUS_TEXT_QUEUE),
            stream: None,
            foreign_dec: Decoder::new(),
            last_timesync_tx_ns: None,
            outstanding_ts1: None,
            timesync_rtt_ns: None,
            timesync_offset_ns: None,
            recent_sync: [(0, 0); 8],
            recent_sync_len: 0,
            recent_sync_next: 0,
            pending_mocap: None,
            imu_seq: 0,
            attitude_seq: 0,
            status_seq: 0,
            comp: Compensator::new(params.battery_compensation.clone()),
            p: params,
        }
    }

    /// Signs everything sent and requires signed frames. `unix_offset_ns` is added to
    /// the `t_ns` of every call to get Unix time for the signing time stamps (0 makes
    /// them start near zero: fine for tests, but a receiver that saw an earlier run
    /// would refuse them as replays).
    pub fn with_signing(mut self, key: SigningKey, unix_offset_ns: u64) -> Self {
        self.enc = self.enc.with_signing(key.clone(), self.p.signing_link_id);
        self.dec = Decoder::new().with_signing(key);
        self.unix_offset_ns = unix_offset_ns;
        self
    }

    /// A bridge started while the vehicle may be flying (restarted by the supervisor,
    /// docs/design.md §5): hands-off from the start; it asks for a heartbeat at once and
    /// sends no setpoint before one says armed in OFFBOARD; if the first says otherwise
    /// it stops (`Failed(NotResumable)`).
    pub fn resuming(mut self) -> Self {
        self.hands_off = true;
        self.resume_pending = true;
        self
    }

    pub fn params(&self) -> &BridgeParams {
        &self.p
    }
    /// True when the bridge never requests a mode or arms (see the module doc).
    pub fn hands_off(&self) -> bool {
        self.hands_off
    }
    pub fn sequence(&self) -> Sequence {
        self.seq
    }
    pub fn autopilot(&self) -> AutopilotView {
        self.ap
    }
    pub fn stats(&self) -> BridgeStats {
        self.stats
    }
    /// The battery-voltage compensation's counters.
    pub fn compensation_stats(&self) -> CompensationStats {
        self.comp.stats()
    }
    /// The last battery voltage accepted: (receive time ns, V).
    pub fn battery_voltage(&self) -> Option<(u64, f64)> {
        self.comp.last_voltage()
    }
    pub fn decode_stats(&self) -> &codec::DecodeStats {
        match &self.stream {
            Some(s) => s.stats(),
            None => self.dec.stats(),
        }
    }
    /// True once SET_MESSAGE_INTERVAL for HIGHRES_IMU was acknowledged as accepted.
    pub fn imu_interval_acknowledged(&self) -> bool {
        self.interval_acked
    }
    /// The oldest STATUSTEXT not yet taken (the process shows and records each).
    pub fn pop_status_text(&mut self) -> Option<StatusText> {
        self.texts.pop_front()
    }
    /// STATUSTEXTs waiting, oldest first.
    pub fn status_texts(&self) -> impl Iterator<Item = &StatusText> {
        self.texts.iter()
    }
    /// True when setpoints may be sent now (never in `Failed`; hands-off: only in
    /// `Active`).
    pub fn streaming_allowed(&self) -> bool {
        match self.seq {
            Sequence::Failed(_) => false,
            Sequence::Active { .. } | Sequence::Disarming { .. } => true,
            _ => !self.hands_off,
        }
    }
    /// True while motor commands are stale (watchdog engaged).
    pub fn commands_stale(&self) -> bool {
        self.stale
    }
    /// When the current stale period started, ns.
    pub fn stale_since_ns(&self) -> Option<u64> {
        self.stale_since_ns
    }
    pub fn link_lost(&self) -> bool {
        self.link_lost
    }
    pub fn timesync_rtt_ns(&self) -> Option<u64> {
        self.timesync_rtt_ns
    }
    /// Autopilot clock minus ours, ns.
    pub fn timesync_offset_ns(&self) -> Option<i64> {
        self.timesync_offset_ns
    }
    /// The operator's reset: leaves `Failed` (back to `Idle`, forgetting that the
    /// autopilot was engaged). The only way out of `Failed`. After a failure in which
    /// the motors were taken ([`SequenceFailure::motors_were_taken`]) the bridge is
    /// hands-off from then on: it takes the motors back only when the autopilot is
    /// armed in OFFBOARD again (by a heartbeat received after the reset), and never
    /// arms or requests a mode itself. Returns false (and changes nothing) when the
    /// bridge was not in `Failed`, or while a kill is not yet acknowledged (it goes
    /// on: a reset never undoes a kill the autopilot has not carried out).
    pub fn operator_reset(&mut self) -> bool {
        let Some(why) = self.seq.resettable_failure() else {
            self.stats.operator_resets_ignored += 1;
            return false;
        };
        self.stats.operator_resets += 1;
        self.hands_off |= why.motors_were_taken();
        self.heartbeat_since_reset = false;
        self.resume_pending = false;
        self.seq = Sequence::Idle;
        self.engaged = false;
        self.kill_attempts = 0;
        self.kill_last_tx_ns = None;
        true
    }
    /// Same as [`operator_reset`](Self::operator_reset).
    pub fn reset_sequence(&mut self) {
        let _ = self.operator_reset();
    }

    /// The abort's kill path: stop sending setpoints now and send `method` (resent
    /// every `command_retry_s` until acknowledged or the heartbeat shows disarmed).
    pub fn kill(&mut self, t_ns: u64, method: KillMethod) {
        self.seq = Sequence::Failed(SequenceFailure::Killed {
            method,
            acknowledged: false,
        });
        self.stats.kills += 1;
        self.kill_attempts = 0;
        self.kill_last_tx_ns = None;
        self.cmd_pending = false;
        self.resume_pending = false;
        let _ = t_ns;
    }

    fn ts10us(&self, t_ns: u64) -> u64 {
        codec::signing_timestamp(t_ns.saturating_add(self.unix_offset_ns))
    }

    fn push(&mut self, t_ns: u64, msg: &MavMessage) -> bool {
        let ts = self.ts10us(t_ns);
        self.out.push(&mut self.enc, msg, ts)
    }

    /// A new motor command from the controller, received at `t_ns`.
    pub fn on_motor_command(&mut self, t_ns: u64, cmd: &MotorCommand) {
        self.stats.commands_received += 1;
        self.latest_cmd = Some(*cmd);
        self.cmd_rx_ns = t_ns;
        self.cmd_pending = true;
        if self.stale {
            self.stale = false;
            self.stale_since_ns = None;
        }
    }

    /// A mocap pose to forward as ATT_POS_MOCAP at the next tick.
    pub fn on_mocap(&mut self, _t_ns: u64, pose: &MocapPose) {
        if self.p.forward_mocap {
            self.pending_mocap = Some(*pose);
        }
    }

    /// Bytes read from a stream link (serial): frames cut anywhere are kept until
    /// complete; `f` gets what they give.
    pub fn on_stream_bytes(&mut self, t_ns: u64, bytes: &[u8], mut f: impl FnMut(Inbound)) {
        let mut s = self
            .stream
            .take()
            .unwrap_or_else(|| StreamDecoder::new(self.dec.clone()));
        let mut frames: Vec<Frame> = Vec::new();
        s.push(bytes, |fr| frames.push(fr));
        self.stream = Some(s);
        for fr in &frames {
            if let Some(x) = self.on_frame(t_ns, fr) {
                f(x);
            }
        }
    }

    /// Decodes one received datagram and handles its frames; `f` gets what they give.
    pub fn on_datagram(&mut self, t_ns: u64, bytes: &[u8], mut f: impl FnMut(Inbound)) {
        let mut dec = std::mem::take(&mut self.dec);
        for frame in dec.frames(bytes) {
            if let Some(x) = self.on_frame(t_ns, &frame) {
                f(x);
            }
        }
        self.dec = dec;
    }

    /// A datagram from another UDP source than the locked peer (the transport's
    /// [`Received::Foreign`](crate::transport::Received::Foreign)): counted by what it
    /// holds, nothing else. Whatever ids its frames claim, it changes no state: only
    /// the peer speaks for the autopilot.
    pub fn on_foreign_datagram(&mut self, bytes: &[u8]) {
        self.stats.foreign_source_datagrams += 1;
        let (sys, comp) = (self.p.autopilot_system_id, self.p.autopilot_component_id);
        let (mut valid, mut spoofed, mut heartbeats) = (0u64, false, 0u64);
        for frame in self.foreign_dec.frames(bytes) {
            valid += 1;
            if frame.system_id == sys && frame.component_id == comp {
                spoofed = true;
                heartbeats += u64::from(matches!(frame.msg, MavMessage::HEARTBEAT(_)));
            }
        }
        self.stats.foreign_source_autopilot_heartbeats += heartbeats;
        if spoofed {
            self.stats.foreign_source_spoofed += 1;
        } else if valid > 0 {
            self.stats.foreign_source_other_ids += 1;
        } else {
            self.stats.foreign_source_malformed += 1;
        }
    }

    /// Handles one decoded frame received at `t_ns`. Its system AND component id
    /// are checked before anything else: another id changes nothing.
    pub fn on_frame(&mut self, t_ns: u64, frame: &Frame) -> Option<Inbound> {
        if frame.system_id != self.p.autopilot_system_id {
            self.stats.wrong_system_frames += 1;
            return None;
        }
        if frame.component_id != self.p.autopilot_component_id {
            self.stats.wrong_component_frames += 1;
            return None;
        }
        self.stats.autopilot_frames += 1;
        match &frame.msg {
            MavMessage::HEARTBEAT(hb) => {
                self.ap.last_heartbeat_ns = Some(t_ns);
                self.heartbeat_since_reset = true;
                self.ap.custom_mode = hb.custom_mode;
                self.ap.armed = hb
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                self.ap.offboard = hb
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
                    && Px4Mode::from_custom_mode(hb.custom_mode) == Some(Px4Mode::Offboard);
                self.ap.system_status = hb.system_status as u8;
                self.link_lost = false;
                self.on_heartbeat_state(t_ns);
                None
            }
            MavMessage::COMMAND_ACK(ack) => {
                let sys_ok = ack.target_system == 0 || ack.target_system == self.p.system_id;
                let comp_ok =
                    ack.target_component == 0 || ack.target_component == self.p.component_id;
                if !(sys_ok && comp_ok) {
                    self.stats.acks_not_for_us += 1;
                    return None;
                }
                self.stats.acks_received += 1;
                self.on_ack(ack.command, ack.result);
                None
            }
            MavMessage::STATUSTEXT(st) => {
                self.stats.status_texts_received += 1;
                if self.texts.len() == STATUS_TEXT_QUEUE {
                    self.texts.pop_front();
                    self.stats.status_texts_dropped += 1;
                }
                let raw: &[u8] = &st.text[..];
                let end = raw.iter().position(|&b| b == 0).unwrap_or(raw.len());
                self.texts.push_back(StatusText {
                    rx_ns: t_ns,
                    severity: st.severity as u8,
                    text: String::from_utf8_lossy(&raw[..end]).into_owned(),
                });
                None
            }
            MavMessage::HIGHRES_IMU(imu) => {
                self.stats.imu_received += 1;
                self.imu_seq += 1;
                let sample_time_ns = self.local_time_ns(t_ns, imu.time_usec);
                Some(Inbound::Imu(ImuSample {
                    header: Header {
                        sample_time_ns,
                        publish_time_ns: t_ns,
                        seq: self.imu_seq,
                    },
                    gyro_body_radps: [imu.xgyro, imu.ygyro, imu.zgyro].map(f64::from),
                    accel_body_mps2: [imu.xacc, imu.yacc, imu.zacc].map(f64::from),
                }))
            }
            MavMessage::ATTITUDE_QUATERNION(att) => {
                self.attitude_seq += 1;
                let sample_time_ns = self.local_time_ns(t_ns, u64::from(att.time_boot_ms) * 1000);
                let q_ned = [att.q1, att.q2, att.q3, att.q4].map(f64::from);
                Some(Inbound::Attitude(AttitudeSample {
                    header: Header {
                        sample_time_ns,
                        publish_time_ns: t_ns,
                        seq: self.attitude_seq,
                    },
                    quat_world_from_body: codec::frames::quat_world_from_ned(q_ned),
                    rate_body_radps: [att.rollspeed, att.pitchspeed, att.yawspeed].map(f64::from),
                }))
            }
            MavMessage::SYS_STATUS(st) => {
                self.comp
                    .on_voltage(t_ns, crate::map::sys_status_volts(st.voltage_battery));
                None
            }
            MavMessage::BATTERY_STATUS(bs) => {
                self.comp
                    .on_voltage(t_ns, crate::map::battery_status_volts(&bs.voltages));
                None
            }
            MavMessage::TIMESYNC(ts) => {
                if ts.tc1 == 0 {
                    // A request from the autopilot: answer with our time.
                    let reply =
                        codec::timesync(t_ns as i64, ts.ts1, frame.system_id, frame.component_id);
                    self.push(t_ns, &reply);
                } else if Some(ts.ts1) == self.outstanding_ts1 {
                    self.outstanding_ts1 = None;
                    self.stats.timesync_responses += 1;
                    let now = t_ns as i64;
                    let rtt = now.saturating_sub(ts.ts1).max(0) as u64;
                    let offset = ts.tc1 - (ts.ts1 + now) / 2;
                    self.record_sync(rtt, offset);
                }
                None
            }
            _ => None,
        }
    }

    fn record_sync(&mut self, rtt: u64, offset: i64) {
        self.timesync_rtt_ns = Some(rtt);
        self.recent_sync[self.recent_sync_next] = (rtt, offset);
        self.recent_sync_next = (self.recent_sync_next + 1) % self.recent_sync.len();
        self.recent_sync_len = (self.recent_sync_len + 1).min(self.recent_sync.len());
        let best = self.recent_sync[..self.recent_sync_len]
            .iter()
            .min_by_key(|(r, _)| *r);
        self.timesync_offset_ns = best.map(|(_, o)| *o);
    }

    /// Our time of an autopilot time stamp (µs on its clock): converted with the
    /// TIMESYNC offset when known, never later than the receive time; the receive time
    /// when no offset is known yet.
    fn local_time_ns(&self, rx_ns: u64, remote_usec: u64) -> u64 {
        match self.timesync_offset_ns {
            Some(off) => {
                let local = (remote_usec as i64)
                    .saturating_mul(1000)
                    .saturating_sub(off);
                (local.max(0) as u64).min(rx_ns)
            }
            None => rx_ns,
        }
    }

    fn on_heartbeat_state(&mut self, t_ns: u64) {
        let engaged_now = self.ap.armed && self.ap.offboard;
        if std::mem::replace(&mut self.resume_pending, false)
            && !engaged_now
            && !matches!(self.seq, Sequence::Failed(_))
        {
            self.seq = Sequence::Failed(SequenceFailure::NotResumable {
                armed: self.ap.armed,
                offboard: self.ap.offboard,
            });
            return;
        }
        if let Sequence::Failed(SequenceFailure::Killed {
            method,
            acknowledged: false,
        }) = self.seq
        {
            if !self.ap.armed {
                self.seq = Sequence::Failed(SequenceFailure::Killed {
                    method,
                    acknowledged: true,
                });
            }
            return;
        }
        let grace = match self.seq {
            Sequence::Active { since_ns } => t_ns.saturating_sub(since_ns) <= STATE_GRACE_NS,
            _ => false,
        };
        if self.engaged && !engaged_now && !grace && !matches!(self.seq, Sequence::Failed(_)) {
            let ours = matches!(self.seq, Sequence::Disarming { .. }) && !self.ap.armed;
            if !ours {
                self.stats.takeovers += 1;
                self.engaged = false;
                self.cmd_pending = false;
                self.seq = Sequence::Failed(if self.ap.armed {
                    SequenceFailure::AutopilotLeftOffboard
                } else {
                    SequenceFailure::AutopilotDisarmed
                });
                return;
            }
        }
        if engaged_now {
            self.engaged = true;
        } else if !self.ap.armed {
            self.engaged = false;
        }
        match self.seq {
            Sequence::RequestingOffboard { .. } if self.ap.offboard => {
                self.enter_arming_or_active(t_ns);
            }
            Sequence::Arming { .. } if self.ap.armed && self.ap.offboard => {
                self.seq = Sequence::Active { since_ns: t_ns };
            }
            Sequence::Active { since_ns }
                if (!self.ap.armed || !self.ap.offboard)
                    && t_ns.saturating_sub(since_ns) > STATE_GRACE_NS =>
            {
                self.stats.takeovers += 1;
                self.engaged = false;
                self.seq = Sequence::Failed(if self.ap.armed {
                    SequenceFailure::AutopilotLeftOffboard
                } else {
                    SequenceFailure::AutopilotDisarmed
                });
            }
            Sequence::Disarming { .. } if !self.ap.armed => {
                self.seq = Sequence::Idle;
                self.engaged = false;
            }
            _ => {}
        }
    }

    fn enter_arming_or_active(&mut self, t_ns: u64) {
        self.seq = if self.ap.armed {
            Sequence::Active { since_ns: t_ns }
        } else {
            Sequence::Arming {
                attempts: 0,
                last_tx_ns: 0,
                last_result: None,
            }
        };
    }

    fn on_ack(&mut self, command: MavCmd, result: MavResult) {
        let accepted = result == MavResult::MAV_RESULT_ACCEPTED;
        if command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL {
            self.interval_acked |= accepted;
            return;
        }
        if let Sequence::Failed(SequenceFailure::Killed { method, .. }) = self.seq {
            let ours = matches!(
                (method, command),
                (
                    KillMethod::ForcedDisarm,
                    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM
                ) | (
                    KillMethod::FlightTermination,
                    MavCmd::MAV_CMD_DO_FLIGHTTERMINATION
                )
            );
            if ours && accepted {
                self.seq = Sequence::Failed(SequenceFailure::Killed {
                    method,
                    acknowledged: true,
                });
            }
            return;
        }
        let in_progress = result == MavResult::MAV_RESULT_IN_PROGRESS;
        let code = Some(result as u8);
        match (&mut self.seq, command) {
            (
                Sequence::RequestingOffboard {
                    last_result,
                    last_tx_ns,
                    ..
                },
                MavCmd::MAV_CMD_DO_SET_MODE,
            ) => {
                if accepted {
                    let t = *last_tx_ns;
                    self.enter_arming_or_active(t);
                } else if !in_progress {
                    *last_result = code;
                }
            }
            (
                Sequence::Arming {
                    last_result,
                    last_tx_ns,
                    ..
                },
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            ) => {
                if accepted {
                    self.seq = Sequence::Active {
                        since_ns: *last_tx_ns,
                    };
                } else if !in_progress {
                    *last_result = code;
                }
            }
            (Sequence::Disarming { last_result, .. }, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM) => {
                if accepted {
                    self.seq = Sequence::Idle;
                    self.engaged = false;
                } else if !in_progress {
                    *last_result = code;
                }
            }
            _ => {}
        }
    }

    /// A new `Disarming` (non-forced first).
    fn begin_disarm(&mut self, t_ns: u64) {
        self.disarm_started_ns = Some(t_ns);
        self.disarm_forced = false;
        self.disarm_overdue = false;
    }

    /// The controller's own contact test: fresh commands of its `motors_off` phase
    /// with the motors stopped ([`MOTORS_OFF_PHASE`]).
    fn contact_holds(&self, fresh: bool) -> bool {
        fresh
            && self
                .latest_cmd
                .is_some_and(|c| c.armed == 0 && c.phase == MOTORS_OFF_PHASE)
    }

    fn commands_fresh(&self, t_ns: u64) -> bool {
        self.latest_cmd.is_some()
            && t_ns.saturating_sub(self.cmd_rx_ns) <= s_to_ns(self.p.command_timeout_s)
    }

    fn wants_armed(&self) -> bool {
        self.latest_cmd.is_some_and(|c| c.armed != 0)
    }

    /// Advances time to `t_ns` and returns the frames to send now (valid until the
    /// next call that sends).
    pub fn tick(&mut self, t_ns: u64) -> &Outbox {
        self.out.begin_batch();
        // Link loss.
        let hb_timeout = s_to_ns(self.p.heartbeat_timeout());
        if let Some(last) = self.ap.last_heartbeat_ns {
            if !self.link_lost && t_ns.saturating_sub(last) > hb_timeout {
                self.link_lost = true;
                self.stats.link_lost_events += 1;
                // A rebooted autopilot forgets the interval: ask again when it is back.
                self.interval_acked = false;
                self.interval_attempts = 0;
            }
        }

        // Watchdog.
        let fresh = self.commands_fresh(t_ns);
        if self.latest_cmd.is_some() && !fresh && !self.stale {
            self.stale = true;
            self.stale_since_ns = Some(t_ns);
            self.stats.stale_events += 1;
            self.cmd_pending = false;
        }

        // Actuator setpoint first: it is the latency-critical frame. Never in `Failed`.
        let allowed = self.streaming_allowed();
        if let (true, true, true, Some(cmd)) = (allowed, fresh, self.cmd_pending, self.latest_cmd) {
            self.cmd_pending = false;
            let throttles = if cmd.armed != 0 {
                self.comp
                    .throttles(&self.p.map, &cmd.rotor_speed_radps, t_ns)
            } else {
                [0.0; 4]
            };
            let msg = codec::actuator_control_target(
                cmd.header.sample_time_ns / 1000,
                self.p.autopilot_system_id,
                self.p.autopilot_component_id,
                throttles,
            );
            if self.push(t_ns, &msg) {
                self.stats.setpoints_sent += 1;
            }
        } else if allowed && self.stale && self.p.command_failsafe == CommandFailsafe::SendIdle {
            let period = s_to_ns(self.p.controller_period_s);
            if self
                .last_idle_tx_ns
                .is_none_or(|l| t_ns.saturating_sub(l) >= period)
            {
                self.last_idle_tx_ns = Some(t_ns);
                let msg = codec::actuator_control_target(
                    t_ns / 1000,
                    self.p.autopilot_system_id,
                    self.p.autopilot_component_id,
                    [0.0; 4],
                );
                if self.push(t_ns, &msg) {
                    self.stats.failsafe_setpoints_sent += 1;
                }
            }
        }

        // With `send_idle` setpoints keep flowing and PX4 stays in OFFBOARD.
        let stopping = self.p.command_failsafe == CommandFailsafe::StopSending;
        if let (true, true, Some(since)) = (stopping, self.engaged, self.stale_since_ns) {
            let limit = offboard_loss_limit_ns(self.p.autopilot_com_of_loss_t_s);
            let stale_for = t_ns.saturating_sub(self.cmd_rx_ns);
            if since <= t_ns && stale_for >= limit && !matches!(self.seq, Sequence::Failed(_)) {
                self.engaged = false;
                self.stats.takeovers += 1;
                self.seq = Sequence::Failed(SequenceFailure::CommandsStaleBeyondOffboardLoss);
            }
        }
        self.step_heartbeat_request(t_ns);
        self.step_heartbeat_poll(t_ns);
        self.step_sequence(t_ns, fresh);
        self.step_kill(t_ns);
        self.step_interval(t_ns);

        // Heartbeat.
        let hb_period = s_to_ns(self.p.heartbeat_period_s);
        if crate::due(&mut self.last_heartbeat_tx_ns, t_ns, hb_period) {
            self.push(t_ns, &codec::heartbeat_onboard());
        }

        // TIMESYNC request.
        let ts_period = s_to_ns(self.p.timesync_period_s);
        if crate::due(&mut self.last_timesync_tx_ns, t_ns, ts_period) {
            self.outstanding_ts1 = Some(t_ns as i64);
            let msg = codec::timesync(
                0,
                t_ns as i64,
                self.p.autopilot_system_id,
                self.p.autopilot_component_id,
            );
            self.push(t_ns, &msg);
        }

        // Mocap.
        if let Some(pose) = self.pending_mocap.take() {
            let p = codec::frames::ned_from_world(pose.pos_world_m).map(|x| x as f32);
            let q = codec::frames::quat_ned_from_world(pose.quat_world_from_body).map(|x| x as f32);
            if self.push(
                t_ns,
                &codec::att_pos_mocap(pose.header.sample_time_ns / 1000, p, q),
            ) {
                self.stats.mocap_sent += 1;
            }
        }

        self.out.hand_out()
    }

    fn step_kill(&mut self, t_ns: u64) {
        let Sequence::Failed(SequenceFailure::Killed {
            method,
            acknowledged: false,
        }) = self.seq
        else {
            return;
        };
        let retry = s_to_ns(self.p.command_retry_s);
        if self
            .kill_last_tx_ns
            .is_some_and(|l| t_ns.saturating_sub(l) < retry)
        {
            return;
        }
        let (sys, comp) = (self.p.autopilot_system_id, self.p.autopilot_component_id);
        let confirmation = self.kill_attempts.min(255) as u8;
        let msg = match method {
            KillMethod::ForcedDisarm => codec::forced_disarm_command(sys, comp, confirmation),
            KillMethod::FlightTermination => {
                codec::flight_termination_command(sys, comp, confirmation)
            }
        };
        if self.push(t_ns, &msg) {
            self.stats.kill_commands_sent += 1;
        }
        self.kill_attempts = self.kill_attempts.saturating_add(1);
        self.kill_last_tx_ns = Some(t_ns);
    }

    fn step_interval(&mut self, t_ns: u64) {
        if self.p.imu_rate_hz <= 0.0
            || self.interval_acked
            || self.link_lost
            || self.ap.last_heartbeat_ns.is_none()
        {
            return;
        }
        let retry = s_to_ns(self.p.command_retry_s);
        if self
            .interval_last_tx_ns
            .is_some_and(|l| t_ns.saturating_sub(l) < retry)
        {
            return;
        }
        let interval_us = (1e6 / self.p.imu_rate_hz) as f32;
        let msg = codec::set_message_interval_command(
            self.p.autopilot_system_id,
            self.p.autopilot_component_id,
            codec::HIGHRES_IMU_ID,
            interval_us,
            self.interval_attempts.min(255) as u8,
        );
        if self.push(t_ns, &msg) {
            self.stats.interval_requests_sent += 1;
        }
        self.interval_attempts = self.interval_attempts.saturating_add(1);
        self.interval_last_tx_ns = Some(t_ns);
    }

    fn send_command(&mut self, t_ns: u64, attempts: u32) {
        let (sys, comp) = (self.p.autopilot_system_id, self.p.autopilot_component_id);
        let confirmation = attempts.min(255) as u8;
        let msg = match self.seq {
            Sequence::RequestingOffboard { .. } => {
                self.stats.offboard_requests_sent += 1;
                codec::set_mode_command(sys, comp, Px4Mode::Offboard, confirmation)
            }
            Sequence::Arming { .. } => {
                self.stats.arm_requests_sent += 1;
                codec::arm_command(sys, comp, true, confirmation)
            }
            Sequence::Disarming { .. } if self.disarm_forced => {
                codec::forced_disarm_command(sys, comp, confirmation)
            }
            Sequence::Disarming { .. } => codec::arm_command(sys, comp, false, confirmation),
            _ => return,
        };
        if self.push(t_ns, &msg) {
            self.stats.commands_sent += 1;
        }
    }

    fn step_sequence(&mut self, t_ns: u64, fresh: bool) {
        if self.hands_off && self.step_hands_off(t_ns, fresh) {
            return;
        }
        if !self.p.auto_arm {
            return;
        }
        let wants_armed = self.wants_armed();
        let retry = s_to_ns(self.p.command_retry_s);
        let max_attempts = self.p.command_attempts;
        match self.seq {
            Sequence::Idle => {
                if fresh && wants_armed {
                    self.seq = Sequence::Streaming { since_ns: t_ns };
                }
            }
            Sequence::Streaming { since_ns } => {
                let gap_ns = t_ns.saturating_sub(self.cmd_rx_ns);
                if stream_ends(wants_armed, fresh, gap_ns, self.p.autopilot_com_of_loss_t_s) {
                    self.seq = Sequence::Idle;
                } else if fresh
                    && t_ns.saturating_sub(since_ns) >= s_to_ns(self.p.offboard_stream_s)
                    && self.ap.last_heartbeat_ns.is_some()
                    && !self.link_lost
                {
                    if self.ap.offboard {
                        self.enter_arming_or_active(t_ns);
                    } else {
                        self.seq = Sequence::RequestingOffboard {
                            attempts: 0,
                            last_tx_ns: 0,
                            last_result: None,
                        };
                    }
                }
            }
            Sequence::RequestingOffboard {
                attempts,
                last_tx_ns,
                last_result,
            }
            | Sequence::Arming {
                attempts,
                last_tx_ns,
                last_result,
            } => {
                if !fresh || !wants_armed {
                    // The controller stopped or no longer wants the motors: abort.
                    self.begin_disarm(t_ns);
                    self.seq = if self.ap.armed {
                        Sequence::Disarming {
                            attempts: 0,
                            last_tx_ns: 0,
                            last_result: None,
                        }
                    } else {
                        Sequence::Idle
                    };
                } else if attempts == 0 || t_ns.saturating_sub(last_tx_ns) >= retry {
                    if attempts >= max_attempts {
                        self.seq = Sequence::Failed(match self.seq {
                            Sequence::Arming { .. } => {
                                SequenceFailure::ArmNotAccepted { last_result }
                            }
                            _ => SequenceFailure::OffboardNotAccepted { last_result },
                        });
                        return;
                    }
                    self.set_attempt(attempts + 1, t_ns);
                    self.send_command(t_ns, attempts);
                }
            }
            Sequence::Active { .. } => {
                if fresh && !wants_armed {
                    self.begin_disarm(t_ns);
                    self.seq = Sequence::Disarming {
                        attempts: 0,
                        last_tx_ns: 0,
                        last_result: None,
                    };
                    self.step_sequence(t_ns, fresh);
                }
            }
            Sequence::Disarming {
                attempts,
                last_tx_ns,
                last_result,
            } => {
                let started = *self.disarm_started_ns.get_or_insert(t_ns);
                let timed_out = t_ns.saturating_sub(started) >= s_to_ns(self.p.disarm_timeout_s);
                if fresh && wants_armed && !self.ap.armed {
                    self.seq = Sequence::Idle;
                } else if attempts == 0 || t_ns.saturating_sub(last_tx_ns) >= retry {
                    // PX4 refuses a non-forced disarm until its land detector agrees:
                    // the zero setpoints go on and the disarm is asked again; past
                    // disarm_timeout_s (and command_attempts asks) it is forced only
                    // on the controller's contact test (module doc).
                    if attempts >= max_attempts && timed_out {
                        if self.disarm_forced {
                            // Even the forced disarm went unanswered: the link.
                            self.seq = Sequence::Failed(SequenceFailure::DisarmNotAccepted {
                                last_result,
                            });
                            return;
                        }
                        if self.contact_holds(fresh) {
                            self.disarm_forced = true;
                            self.stats.forced_disarms_on_contact += 1;
                            self.set_attempt(1, t_ns);
                            self.send_command(t_ns, 0);
                            return;
                        }
                        if !self.disarm_overdue {
                            self.disarm_overdue = true;
                            self.stats.disarms_overdue_without_contact += 1;
                        }
                    }
                    self.set_attempt(attempts + 1, t_ns);
                    self.send_command(t_ns, attempts);
                }
            }
            Sequence::Failed(why) => {
                // Only the controller's own outage; never after a takeover or a kill.
                let stale = why == SequenceFailure::CommandsStaleBeyondOffboardLoss;
                if self.p.auto_reengage && stale && fresh && wants_armed {
                    self.seq = Sequence::Streaming { since_ns: t_ns };
                }
            }
        }
    }

    /// The hands-off rule for `Idle` and `Failed` (true: handled; other stages, which
    /// hands-off enters only through `Active`, go the normal way): streaming again
    /// needs fresh commands asking for armed motors and a heartbeat, newer than the
    /// link-loss timeout and received after the last reset, saying armed in OFFBOARD.
    /// Nothing is ever requested.
    fn step_hands_off(&mut self, t_ns: u64, fresh: bool) -> bool {
        match self.seq {
            Sequence::Idle => {
                let ap = self.ap;
                if fresh
                    && self.wants_armed()
                    && !self.resume_pending
                    && !self.link_lost
                    && self.heartbeat_since_reset
                    && ap.last_heartbeat_ns.is_some()
                    && ap.armed
                    && ap.offboard
                {
                    // No grace: the heartbeat already says engaged.
                    self.seq = Sequence::Active {
                        since_ns: t_ns.saturating_sub(STATE_GRACE_NS + 1),
                    };
                    self.engaged = true;
                    self.stats.hands_off_engagements += 1;
                }
                true
            }
            Sequence::Failed(_)
            | Sequence::Streaming { .. }
            | Sequence::RequestingOffboard { .. }
            | Sequence::Arming { .. } => {
                if !matches!(self.seq, Sequence::Failed(_)) {
                    self.seq = Sequence::Idle;
                }
                true
            }
            Sequence::Active { .. } | Sequence::Disarming { .. } => false,
        }
    }

    /// A resuming bridge asks for a heartbeat (MAV_CMD_REQUEST_MESSAGE) until one
    /// arrives, every `command_retry_s`.
    fn step_heartbeat_request(&mut self, t_ns: u64) {
        if !self.resume_pending {
            return;
        }
        let retry = s_to_ns(self.p.command_retry_s);
        if self
            .heartbeat_request_last_tx_ns
            .is_some_and(|l| t_ns.saturating_sub(l) < retry)
        {
            return;
        }
        let msg = codec::request_message_command(
            self.p.autopilot_system_id,
            self.p.autopilot_component_id,
            codec::HEARTBEAT_ID,
            self.heartbeat_request_attempts.min(255) as u8,
        );
        if self.push(t_ns, &msg) {
            self.stats.heartbeat_requests_sent += 1;
        }
        self.heartbeat_request_attempts = self.heartbeat_request_attempts.saturating_add(1);
        self.heartbeat_request_last_tx_ns = Some(t_ns);
    }

    /// While engaged, a HEARTBEAT asked every 1 / `heartbeat_poll_hz` s
    /// (MAV_CMD_REQUEST_MESSAGE; PX4 1.13 refuses SET_MESSAGE_INTERVAL for HEARTBEAT,
    /// `MavlinkReceiver::set_message_interval`, but sends a requested message at once).
    fn step_heartbeat_poll(&mut self, t_ns: u64) {
        let engaged = matches!(
            self.seq,
            Sequence::Active { .. } | Sequence::Disarming { .. }
        );
        if !engaged || self.p.heartbeat_poll_hz <= 0.0 {
            self.heartbeat_poll_last_tx_ns = None;
            return;
        }
        let period = s_to_ns(1.0 / self.p.heartbeat_poll_hz);
        if !crate::due(&mut self.heartbeat_poll_last_tx_ns, t_ns, period) {
            return;
        }
        let msg = codec::request_message_command(
            self.p.autopilot_system_id,
            self.p.autopilot_component_id,
            codec::HEARTBEAT_ID,
            0,
        );
        if self.push(t_ns, &msg) {
            self.stats.heartbeat_polls_sent += 1;
        }
    }

    fn set_attempt(&mut self, n: u32, t_ns: u64) {
        match &mut self.seq {
            Sequence::RequestingOffboard {
                attempts,
                last_tx_ns,
                ..
            }
            | Sequence::Arming {
                attempts,
                last_tx_ns,
                ..
            }
            | Sequence::Disarming {
                attempts,
                last_tx_ns,
                ..
            } => {
                *attempts = n;
                *last_tx_ns = t_ns;
            }
            _ => {}
        }
    }

    /// Link status for shared memory at `t_ns`.
    pub fn status(&mut self, t_ns: u64) -> LinkStatus {
        self.status_seq += 1;
        let d = self.dec.stats();
        LinkStatus {
            header: Header {
                sample_time_ns: self.ap.last_heartbeat_ns.unwrap_or(0),
                publish_time_ns: t_ns,
                seq: self.status_seq,
            },
            last_heartbeat_ns: self.ap.last_heartbeat_ns.unwrap_or(0),
            custom_mode: self.ap.custom_mode,
            armed: u8::from(self.ap.armed),
            offboard: u8::from(self.ap.offboard),
            link_lost: u8::from(self.link_lost),
            _pad: 0,
            timesync_rtt_ns: self.timesync_rtt_ns.unwrap_or(0),
            frames_dropped: d.malformed(),
            frames_received: d.frames_ok,
        }
    }
}

/// Heartbeats contradicting `Active` within this time after entering it are ignored
/// (they may have been sent before the autopilot acknowledged), ns.
const STATE_GRACE_NS: u64 = 200_000_000;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_parse_from_empty_toml() {
        let p: BridgeParams = toml::from_str("").unwrap();
        assert_eq!(p, BridgeParams::default());
        p.validate().unwrap();
        assert_eq!(p.autopilot_url, "udpout:127.0.0.1:14580");
        assert!((p.command_timeout_s - 3.0 * p.controller_period_s).abs() < 1e-12);
    }

    #[test]
    fn unknown_keys_are_refused() {
        assert!(toml::from_str::<BridgeParams>("no_such_key = 1").is_err());
    }

    #[test]
    fn validate_names_the_bad_key() {
        let p = BridgeParams {
            heartbeat_timeout_s: Some(-1.0),
            ..BridgeParams::default()
        };
        assert_eq!(p.validate().unwrap_err().key, "bridge.heartbeat_timeout_s");
        let p = BridgeParams {
            component_id: 0,
            ..BridgeParams::default()
        };
        assert_eq!(p.validate().unwrap_err().key, "bridge.component_id");
    }

    #[test]
    fn first_tick_sends_heartbeat_and_timesync_only() {
        let mut b = Bridge::new(BridgeParams::default());
        let out = b.tick(0);
        let mut d = Decoder::new();
        let ids: Vec<u32> = d
            .frames(out.as_bytes())
            .map(|f| mavlink::Message::message_id(&f.msg))
            .collect();
        assert_eq!(ids, vec![0, 111]);
    }

    #[test]
    fn link_is_lost_until_a_heartbeat_and_after_its_timeout() {
        let mut b = Bridge::new(BridgeParams {
            heartbeat_timeout_s: Some(1.5),
            ..BridgeParams::default()
        });
        assert!(b.link_lost());
        let hb = Frame {
            system_id: 1,
            component_id: 1,
            sequence: 0,
            signature: codec::Signature::Unsigned,
            msg: codec::heartbeat_px4(
                Px4Mode::Posctl,
                false,
                mavlink::dialects::common::MavState::MAV_STATE_STANDBY,
            ),
        };
        b.on_frame(1_000, &hb);
        b.tick(1_000);
        assert!(!b.link_lost());
        b.tick(1_000 + 1_400_000_000);
        assert!(!b.link_lost());
        b.tick(1_000 + 1_600_000_000);
        assert!(b.link_lost());
        assert_eq!(b.stats().link_lost_events, 1);
    }

    #[test]
    fn frames_from_other_systems_are_ignored_and_counted() {
        let mut b = Bridge::new(BridgeParams::default());
        let hb = Frame {
            system_id: 42,
            component_id: 1,
            sequence: 0,
            signature: codec::Signature::Unsigned,
            msg: codec::heartbeat_px4(
                Px4Mode::Offboard,
                true,
                mavlink::dialects::common::MavState::MAV_STATE_ACTIVE,
            ),
        };
        b.on_frame(0, &hb);
        assert_eq!(b.stats().wrong_system_frames, 1);
        assert!(b.autopilot().last_heartbeat_ns.is_none());
    }

    #[test]
    fn foreign_source_datagrams_change_nothing_and_are_counted_by_what_they_hold() {
        let mut b = Bridge::new(BridgeParams::default());
        let hb = |armed| {
            codec::heartbeat_px4(
                Px4Mode::Posctl,
                armed,
                mavlink::dialects::common::MavState::MAV_STATE_ACTIVE,
            )
        };
        let mut spoof = Encoder::new(1, 1);
        let mut other = Encoder::new(2, 1);
        let (mut a, mut o) = (Outbox::default(), Outbox::default());
        a.push(&mut spoof, &hb(false), 0);
        o.push(&mut other, &hb(true), 0);
        let spoofed = a.as_bytes().to_vec();
        let others = o.as_bytes().to_vec();
        let mut bad = spoofed.clone();
        *bad.last_mut().unwrap() ^= 0xff;
        let before = (b.autopilot(), b.sequence(), *b.decode_stats());
        for d in [&spoofed, &others, &bad, &b"\x00garbage".to_vec()] {
            b.on_foreign_datagram(d);
        }
        assert_eq!((b.autopilot(), b.sequence(), *b.decode_stats()), before);
        let s = b.stats();
        assert_eq!(s.foreign_source_datagrams, 4);
        assert_eq!(s.foreign_source_spoofed, 1);
        assert_eq!(s.foreign_source_autopilot_heartbeats, 1);
        assert_eq!(s.foreign_source_other_ids, 1);
        assert_eq!(s.foreign_source_malformed, 2);
        assert_eq!(s.autopilot_frames, 0);
        // The same spoofed heartbeat from the peer is the autopilot's.
        b.on_datagram(5, &spoofed, |_| {});
        assert_eq!(b.stats().autopilot_frames, 1);
        assert_eq!(b.autopilot().last_heartbeat_ns, Some(5));
    }
}
