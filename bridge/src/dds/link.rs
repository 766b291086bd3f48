//! The DDS bridge's state machine, pure: motor commands (rad/s) and received PX4
//! samples go in with their time, px4_msgs to publish come out.
//!
//! Data flow: controller → `on_motor_command` → [`DdsBridge::tick`] → [`DdsOut`]
//! (OffboardControlMode 10 Hz, ActuatorMotors at command rate, VehicleCommand) →
//! DDS writers; DDS readers → `on_*` / [`DdsBridge::on_bytes`] → [`ImuSample`] and
//! [`DdsBridge::view`].
//!
//! Sequence (as the MAVLink bridge, [`crate::link`]): `Idle` → (fresh commands asking
//! for armed motors) `Streaming` OffboardControlMode{direct_actuator} for
//! `offboard_stream_s` → `RequestingOffboard` (VehicleCommand 176, param1 = 1,
//! param2 = 6, retried) → `Arming` (VehicleCommand 400, param1 = 1) → `Active`.
//! A stale gap in `Streaming` shorter than 80 % of `autopilot_com_of_loss_t_s` keeps
//! the stream's start (only fresh commands advance it: a loaded machine's few-ms
//! controller gaps must not restart the stream); a longer one, or commands not asking
//! for armed motors, give `Idle`.
//! ActuatorMotors are published only while the last vehicle_status shows
//! nav_state = OFFBOARD (14) and the sequence is `Arming` or `Active`. Once `Active`,
//! the autopilot leaving OFFBOARD or disarming on its own gives `Failed`: nothing
//! more is published (no ActuatorMotors, no OffboardControlMode) and nothing is
//! re-requested until [`DdsBridge::operator_reset`] (an operator's act). As on the
//! MAVLink bridge, a reset after the motors were taken (a takeover, a kill) leaves
//! the bridge *hands-off*: it never requests a mode and never arms; it publishes
//! again (OffboardControlMode and ActuatorMotors) only while a vehicle_status
//! received after the reset says armed in OFFBOARD and fresh commands ask for armed
//! motors, i.e. only when someone else put PX4 there (PX4 keeps main_state OFFBOARD
//! through its failsafe and would hand the motors back with the next
//! OffboardControlMode). This holds with `auto_arm = false` too: hands-off, nothing
//! is streamed from `Idle`.
//! [`DdsBridge::kill`]: VehicleCommand forced disarm (400, param2 = 21196) or flight
//! termination (185, param1 = 1), resent every `command_retry_s` until acknowledged
//! or vehicle_status shows disarmed; nothing else is published from then on (with
//! or without `auto_arm`). A reset before that is ignored: the kill goes on.
//!
//! Watchdog: a command older than `command_timeout_s` is stale; with the default
//! `stop_sending` both ActuatorMotors and OffboardControlMode stop, so PX4's own
//! offboard-loss failsafe (COM_OF_LOSS_T) engages.
//!
//! Clock: every timestamp sent is on the DDS side's clock. With `UXRCE_DDS_SYNCT = 1`
//! (PX4's default) the client shifts timestamps by its timesync with the Agent, so the
//! DDS side's clock is the Agent host's: the process passes its offset from our clock
//! with [`DdsBridge::set_clock_offset_ns`] (e.g. CLOCK_REALTIME − CLOCK_MONOTONIC on
//! the Agent's host). Without it (`UXRCE_DDS_SYNCT = 0`: PX4 boot time on the wire)
//! the offset is estimated from received sample timestamps: the largest
//! (remote − receive time) seen, i.e. the sample with the least latency.

use incline_runtime::msg::{Header, ImuSample, MotorCommand};
use serde::{Deserialize, Serialize};

use super::msgs::{
    ActuatorMotors, FailsafeFlagsHead, OffboardControlMode, Px4Msg, SensorCombined, TimesyncStatus,
    VehicleCommand, VehicleCommandAck, VehicleLandDetected, VehicleStatus,
};
use super::thrust::ThrustModel;
use super::topics::{validate_namespace, Px4Release, Topics};
use crate::link::{stream_ends, CommandFailsafe, KillMethod, Sequence, SequenceFailure};
use crate::{check_range, s_to_ns, ParamError};

/// DDS bridge parameters (config table `bridge.dds`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdsBridgeParams {
    /// DDS domain id (0..=232; the Agent's `ROS_DOMAIN_ID`, PX4 `UXRCE_DDS_DOM_ID`).
    pub domain_id: u16,
    /// PX4 release (`"1.15"` or `"1.16"`), for the topic names.
    pub px4_release: Px4Release,
    /// PX4 `UXRCE_DDS_NS` (empty: none).
    pub namespace: String,
    /// DDS traffic on loopback only (Agent on this host).
    pub loopback_only: bool,
    /// PX4's MAV_SYS_ID (target_system of commands), 1..=255.
    pub target_system: u8,
    /// Target component of commands, 1..=255 (1: autopilot).
    pub target_component: u8,
    /// Our system id (source_system), 1..=255.
    pub source_system: u8,
    /// Our component id (source_component), 1..=65535 (191: onboard computer).
    pub source_component: u16,
    /// Controller period, s (0.0001..=1); the `send_idle` failsafe uses it.
    pub controller_period_s: f64,
    /// Age after which a motor command is stale, s.
    pub command_timeout_s: f64,
    /// What to do while commands are stale.
    pub command_failsafe: CommandFailsafe,
    /// OffboardControlMode period, s (0.01..=0.5; PX4 needs ≥ 2 Hz).
    pub offboard_mode_period_s: f64,
    /// vehicle_status silence that counts as link loss, s (0.1..=60).
    pub status_timeout_s: f64,
    /// Run the OFFBOARD/arm sequence (false: only stream; a human switches and arms).
    pub auto_arm: bool,
    /// OffboardControlMode streamed before requesting OFFBOARD, s (0..=10).
    pub offboard_stream_s: f64,
    /// The autopilot's COM_OF_LOSS_T, s: a stale gap of 80 % of it while streaming
    /// before OFFBOARD restarts the stream (PX4 may count its offboard signal lost).
    pub autopilot_com_of_loss_t_s: f64,
    /// Wait for an ack or state change before resending a command, s (0.01..=10).
    pub command_retry_s: f64,
    /// Sends of one command before the sequence fails (1..=100).
    pub command_attempts: u32,
    /// Rotor speed → ActuatorMotors.control.
    pub thrust: ThrustModel,
    /// The wanted speed scaled for the battery voltage of `battery_status`
    /// ([`crate::map`]).
    pub battery_compensation: crate::map::VoltageCompensation,
}

impl Default for DdsBridgeParams {
    fn default() -> Self {
        Self {
            domain_id: 0,
            px4_release: Px4Release::V1_16,
            namespace: String::new(),
            loopback_only: true,
            target_system: 1,
            target_component: 1,
            source_system: 1,
            source_component: 191,
            controller_period_s: 0.002,
            command_timeout_s: 0.006,
            command_failsafe: CommandFailsafe::StopSending,
            offboard_mode_period_s: 0.1,
            status_timeout_s: 1.5,
            auto_arm: true,
            offboard_stream_s: 1.0,
            autopilot_com_of_loss_t_s: 1.0,
            command_retry_s: 0.2,
            command_attempts: 5,
            thrust: ThrustModel::default(),
            battery_compensation: crate::map::VoltageCompensation::default(),
        }
    }
}

impl DdsBridgeParams {
    /// Checks every range; errors name the key under `prefix` (e.g. `bridge.dds`).
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let k = |s: &str| format!("{prefix}.{s}");
        if self.domain_id > 232 {
            return Err(ParamError::new(k("domain_id"), "must be within 0..=232"));
        }
        validate_namespace(&k("namespace"), &self.namespace)?;
        for (name, id) in [
            ("target_system", self.target_system),
            ("target_component", self.target_component),
            ("source_system", self.source_system),
        ] {
            if id == 0 {
                return Err(ParamError::new(k(name), "must be within 1..=255"));
            }
        }
        if self.source_component == 0 {
            return Err(ParamError::new(
                k("source_component"),
                "must be within 1..=65535",
            ));
        }
        check_range(
            k("controller_period_s"),
            self.controller_period_s,
            1e-4,
            1.0,
        )?;
        check_range(k("command_timeout_s"), self.command_timeout_s, 1e-5, 10.0)?;
        check_range(
            k("offboard_mode_period_s"),
            self.offboard_mode_period_s,
            0.01,
            0.5,
        )?;
        check_range(k("status_timeout_s"), self.status_timeout_s, 0.1, 60.0)?;
        check_range(k("offboard_stream_s"), self.offboard_stream_s, 0.0, 10.0)?;
        check_range(
            k("autopilot_com_of_loss_t_s"),
            self.autopilot_com_of_loss_t_s,
            0.01,
            60.0,
        )?;
        check_range(k("command_retry_s"), self.command_retry_s, 0.01, 10.0)?;
        if !(1..=100).contains(&self.command_attempts) {
            return Err(ParamError::new(
                k("command_attempts"),
                "must be within 1..=100",
            ));
        }
        self.battery_compensation
            .validate(&k("battery_compensation"))?;
        self.thrust.validate(&k("thrust"))
    }

    /// The DDS topic names these parameters select.
    pub fn topics(&self) -> Topics {
        Topics::new(self.px4_release, &self.namespace)
    }
}

/// A message for a DDS writer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DdsOut {
    ActuatorMotors(ActuatorMotors),
    OffboardControlMode(OffboardControlMode),
    VehicleCommand(VehicleCommand),
}

impl DdsOut {
    /// Appends the CDR body to `buf`.
    pub fn encode_body(&self, buf: &mut Vec<u8>) {
        match self {
            DdsOut::ActuatorMotors(m) => m.encode_body(buf),
            DdsOut::OffboardControlMode(m) => m.encode_body(buf),
            DdsOut::VehicleCommand(m) => m.encode_body(buf),
        }
    }
}

/// Which subscribed topic a received body came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DdsIn {
    VehicleStatus,
    SensorCombined,
    VehicleCommandAck,
    FailsafeFlags,
    VehicleLandDetected,
    TimesyncStatus,
    BatteryStatus,
}

/// The autopilot as its DDS topics last described it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Px4View {
    /// Receive time of the last vehicle_status, ns.
    pub last_status_ns: Option<u64>,
    pub status: Option<VehicleStatus>,
    pub land: Option<VehicleLandDetected>,
    pub timesync: Option<TimesyncStatus>,
    pub last_ack: Option<VehicleCommandAck>,
    /// Receive time of the last failsafe_flags sample, ns.
    pub last_failsafe_flags_ns: Option<u64>,
}

impl Px4View {
    pub fn armed(&self) -> bool {
        self.status.is_some_and(|s| s.armed())
    }
    pub fn offboard(&self) -> bool {
        self.status.is_some_and(|s| s.offboard())
    }
}

/// Counters of the DDS bridge.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct DdsBridgeStats {
    pub commands_received: u64,
    /// ActuatorMotors carrying a controller command.
    pub motors_sent: u64,
    /// Idle ActuatorMotors of the `send_idle` failsafe.
    pub failsafe_motors_sent: u64,
    pub offboard_mode_sent: u64,
    pub vehicle_commands_sent: u64,
    /// Motor commands not forwarded because PX4 was not in OFFBOARD.
    pub motors_withheld: u64,
    pub stale_events: u64,
    pub link_lost_events: u64,
    pub acks_received: u64,
    pub imu_received: u64,
    /// Received bodies that did not decode (dropped).
    pub malformed: u64,
    /// Times PX4 took the motors (left OFFBOARD or disarmed by itself while Active).
    pub takeovers: u64,
    /// Operator resets applied (left `Failed`), and those ignored (not in `Failed`,
    /// or a kill not yet acknowledged).
    pub operator_resets: u64,
    pub operator_resets_ignored: u64,
    /// [`DdsBridge::kill`] calls, and the kill VehicleCommands sent.
    pub kills: u64,
    pub kill_commands_sent: u64,
    /// Hands-off: times vehicle_status said armed in OFFBOARD and the bridge
    /// published again (without requesting a mode or arming).
    pub hands_off_engagements: u64,
}

/// The DDS bridge's state machine.
#[derive(Debug)]
pub struct DdsBridge {
    p: DdsBridgeParams,
    out: Vec<DdsOut>,
    stats: DdsBridgeStats,
    latest_cmd: Option<MotorCommand>,
    cmd_rx_ns: u64,
    cmd_pending: bool,
    stale: bool,
    last_idle_tx_ns: Option<u64>,
    last_ocm_tx_ns: Option<u64>,
    view: Px4View,
    link_lost: bool,
    seq: Sequence,
    /// DDS clock minus ours, ns (set, or estimated).
    clock_offset_ns: Option<i64>,
    clock_offset_set: bool,
    imu_seq: u64,
    /// After a reset that followed a takeover or a kill: never request, never arm.
    hands_off: bool,
    /// A vehicle_status arrived since the last operator reset (hands-off engages
    /// only on one: an older one may predate the kill's disarm).
    status_since_reset: bool,
    kill_attempts: u32,
    kill_last_tx_ns: Option<u64>,
    comp: crate::map::Compensator,
}

impl DdsBridge {
    /// A bridge; check `params` with [`DdsBridgeParams::validate`] first.
    pub fn new(params: DdsBridgeParams) -> Self {
        Self {
            out: Vec::with_capacity(8),
            stats: DdsBridgeStats::default(),
            latest_cmd: None,
            cmd_rx_ns: 0,
            cmd_pending: false,
            stale: false,
            last_idle_tx_ns: None,
            last_ocm_tx_ns: None,
            view: Px4View::default(),
            link_lost: true,
            seq: Sequence::Idle,
            clock_offset_ns: None,
            clock_offset_set: false,
            imu_seq: 0,
            hands_off: false,
            status_since_reset: false,
            kill_attempts: 0,
            kill_last_tx_ns: None,
            comp: crate::map::Compensator::new(params.battery_compensation.clone()),
            p: params,
        }
    }

    pub fn params(&self) -> &DdsBridgeParams {
        &self.p
    }
    pub fn sequence(&self) -> Sequence {
        self.seq
    }
    pub fn view(&self) -> Px4View {
        self.view
    }
    pub fn stats(&self) -> DdsBridgeStats {
        self.stats
    }
    /// The battery-voltage compensation's counters.
    pub fn compensation_stats(&self) -> crate::map::CompensationStats {
        self.comp.stats()
    }
    /// The last battery voltage accepted: (receive time ns, V).
    pub fn battery_voltage(&self) -> Option<(u64, f64)> {
        self.comp.last_voltage()
    }
    pub fn commands_stale(&self) -> bool {
        self.stale
    }
    pub fn link_lost(&self) -> bool {
        self.link_lost
    }
    /// DDS clock minus ours, ns (`None` until set or estimated).
    pub fn clock_offset_ns(&self) -> Option<i64> {
        self.clock_offset_ns
    }

    /// Fixes the DDS clock: `offset_ns` = DDS-side time − our time, ns (with
    /// `UXRCE_DDS_SYNCT = 1`, the Agent host's clock minus ours).
    pub fn set_clock_offset_ns(&mut self, offset_ns: i64) {
        self.clock_offset_ns = Some(offset_ns);
        self.clock_offset_set = true;
    }

    /// True after a reset that followed a takeover or a kill (module doc).
    pub fn hands_off(&self) -> bool {
        self.hands_off
    }

    /// The operator's reset: leaves `Failed` (back to `Idle`), the only way out.
    /// After a failure in which the motors were taken
    /// ([`SequenceFailure::motors_were_taken`]) the bridge is hands-off from then on.
    /// Returns false (and changes nothing) when the bridge was not in `Failed`, or
    /// while a kill is not yet acknowledged (its VehicleCommand goes on: a reset
    /// never undoes a kill PX4 has not carried out).
    pub fn operator_reset(&mut self) -> bool {
        let Some(why) = self.seq.resettable_failure() else {
            self.stats.operator_resets_ignored += 1;
            return false;
        };
        self.stats.operator_resets += 1;
        self.hands_off |= why.motors_were_taken();
        self.status_since_reset = false;
        self.seq = Sequence::Idle;
        self.kill_attempts = 0;
        self.kill_last_tx_ns = None;
        true
    }

    /// Same as [`operator_reset`](Self::operator_reset).
    pub fn reset_sequence(&mut self) {
        let _ = self.operator_reset();
    }

    /// The operator's kill: nothing more is published but `method`'s
    /// VehicleCommand, resent every `command_retry_s` until acknowledged or
    /// vehicle_status shows disarmed.
    pub fn kill(&mut self, _t_ns: u64, method: KillMethod) {
        self.seq = Sequence::Failed(SequenceFailure::Killed {
            method,
            acknowledged: false,
        });
        self.stats.kills += 1;
        self.kill_attempts = 0;
        self.kill_last_tx_ns = None;
        self.cmd_pending = false;
    }

    /// Our time `t_ns` on the DDS clock, µs (0 while unknown).
    pub fn dds_time_us(&self, t_ns: u64) -> u64 {
        match self.clock_offset_ns {
            Some(off) => ((t_ns as i64).saturating_add(off).max(0) as u64) / 1000,
            None => 0,
        }
    }

    /// Our time of a DDS timestamp (µs), never later than its receive time.
    fn local_time_ns(&self, rx_ns: u64, remote_us: u64) -> u64 {
        match self.clock_offset_ns {
            Some(off) => {
                let local = (remote_us as i64).saturating_mul(1000).saturating_sub(off);
                (local.max(0) as u64).min(rx_ns)
            }
            None => rx_ns,
        }
    }

    fn observe_clock(&mut self, rx_ns: u64, remote_us: u64) {
        if self.clock_offset_set || remote_us == 0 {
            return;
        }
        let est = (remote_us as i64).saturating_mul(1000) - rx_ns as i64;
        self.clock_offset_ns = Some(self.clock_offset_ns.map_or(est, |o| o.max(est)));
    }

    /// A new motor command from the controller, received at `t_ns`.
    pub fn on_motor_command(&mut self, t_ns: u64, cmd: &MotorCommand) {
        self.stats.commands_received += 1;
        self.latest_cmd = Some(*cmd);
        self.cmd_rx_ns = t_ns;
        self.cmd_pending = true;
        self.stale = false;
    }

    /// Decodes a received CDR body of topic `which`; malformed ones are dropped and
    /// counted. Returns the IMU sample of a sensor_combined.
    pub fn on_bytes(&mut self, t_ns: u64, which: DdsIn, body: &[u8]) -> Option<ImuSample> {
        let bad = |s: &mut Self| {
            s.stats.malformed += 1;
            None
        };
        match which {
            DdsIn::VehicleStatus => match VehicleStatus::decode_body(body) {
                Ok(m) => {
                    self.on_vehicle_status(t_ns, &m);
                    None
                }
                Err(_) => bad(self),
            },
            DdsIn::SensorCombined => match SensorCombined::decode_body(body) {
                Ok(m) => self.on_sensor_combined(t_ns, &m),
                Err(_) => bad(self),
            },
            DdsIn::VehicleCommandAck => match VehicleCommandAck::decode_body(body) {
                Ok(m) => {
                    self.on_command_ack(t_ns, &m);
                    None
                }
                Err(_) => bad(self),
            },
            DdsIn::FailsafeFlags => match FailsafeFlagsHead::decode_body(body) {
                Ok(_) => {
                    self.view.last_failsafe_flags_ns = Some(t_ns);
                    None
                }
                Err(_) => bad(self),
            },
            DdsIn::VehicleLandDetected => match VehicleLandDetected::decode_body(body) {
                Ok(m) => {
                    self.view.land = Some(m);
                    None
                }
                Err(_) => bad(self),
            },
            DdsIn::TimesyncStatus => match TimesyncStatus::decode_body(body) {
                Ok(m) => {
                    self.view.timesync = Some(m);
                    None
                }
                Err(_) => bad(self),
            },
            DdsIn::BatteryStatus => match super::msgs::BatteryStatusHead::decode_body(body) {
                Ok(m) => {
                    // A disconnected battery's voltage is no supply voltage.
                    let v = if m.connected {
                        f64::from(m.voltage_v)
                    } else {
                        f64::NAN
                    };
                    self.comp.on_voltage(t_ns, v);
                    None
                }
                Err(_) => bad(self),
            },
        }
    }

    /// A vehicle_status received at `t_ns`.
    pub fn on_vehicle_status(&mut self, t_ns: u64, s: &VehicleStatus) {
        self.observe_clock(t_ns, s.timestamp);
        self.view.last_status_ns = Some(t_ns);
        self.status_since_reset = true;
        self.view.status = Some(*s);
        self.link_lost = false;
        let (armed, offboard) = (s.armed(), s.offboard());
        match self.seq {
            Sequence::RequestingOffboard { .. } if offboard => self.enter_arming_or_active(t_ns),
            Sequence::Arming { .. } if armed && offboard => {
                self.seq = Sequence::Active { since_ns: t_ns }
            }
            Sequence::Active { since_ns }
                if (!armed || !offboard) && t_ns.saturating_sub(since_ns) > STATE_GRACE_NS =>
            {
                self.stats.takeovers += 1;
                self.seq = Sequence::Failed(SequenceFailure::AutopilotLeftOffboard);
            }
            Sequence::Failed(SequenceFailure::Killed {
                method,
                acknowledged: false,
            }) if !armed => {
                self.seq = Sequence::Failed(SequenceFailure::Killed {
                    method,
                    acknowledged: true,
                });
            }
            Sequence::Disarming { .. } if !armed => self.seq = Sequence::Idle,
            _ => {}
        }
    }

    /// A sensor_combined received at `t_ns`: the IMU sample in incline's body frame
    /// (FRD, as incline's: body z opposite to thrust) on our clock.
    pub fn on_sensor_combined(&mut self, t_ns: u64, m: &SensorCombined) -> Option<ImuSample> {
        self.observe_clock(t_ns, m.timestamp);
        let finite = m
            .gyro_rad
            .iter()
            .chain(&m.accelerometer_m_s2)
            .all(|x| x.is_finite());
        if !finite
            || m.accelerometer_timestamp_relative == SensorCombined::RELATIVE_TIMESTAMP_INVALID
        {
            self.stats.malformed += 1;
            return None;
        }
        self.stats.imu_received += 1;
        self.imu_seq += 1;
        Some(ImuSample {
            header: Header {
                sample_time_ns: self.local_time_ns(t_ns, m.timestamp),
                publish_time_ns: t_ns,
                seq: self.imu_seq,
            },
            gyro_body_radps: m.gyro_rad.map(f64::from),
            accel_body_mps2: m.accelerometer_m_s2.map(f64::from),
        })
    }

    /// A vehicle_command_ack received at `t_ns`.
    pub fn on_command_ack(&mut self, _t_ns: u64, ack: &VehicleCommandAck) {
        if ack.target_system != 0 && ack.target_system != self.p.source_system {
            return;
        }
        self.stats.acks_received += 1;
        self.view.last_ack = Some(*ack);
        let accepted = ack.result == VehicleCommandAck::RESULT_ACCEPTED;
        let pending = ack.result == VehicleCommandAck::RESULT_IN_PROGRESS;
        let code = Some(ack.result);
        if let Sequence::Failed(SequenceFailure::Killed {
            method,
            acknowledged: false,
        }) = self.seq
        {
            if accepted && ack.command == kill_command_id(method) {
                self.seq = Sequence::Failed(SequenceFailure::Killed {
                    method,
                    acknowledged: true,
                });
            }
            return;
        }
        match (&mut self.seq, ack.command) {
            (
                Sequence::RequestingOffboard {
                    last_result,
                    last_tx_ns,
                    ..
                },
                VehicleCommand::DO_SET_MODE,
            ) => {
                if accepted {
                    let t = *last_tx_ns;
                    self.enter_arming_or_active(t);
                } else if !pending {
                    *last_result = code;
                }
            }
            (
                Sequence::Arming {
                    last_result,
                    last_tx_ns,
                    ..
                },
                VehicleCommand::COMPONENT_ARM_DISARM,
            ) => {
                if accepted {
                    self.seq = Sequence::Active {
                        since_ns: *last_tx_ns,
                    };
                } else if !pending {
                    *last_result = code;
                }
            }
            (Sequence::Disarming { last_result, .. }, VehicleCommand::COMPONENT_ARM_DISARM) => {
                if accepted {
                    self.seq = Sequence::Idle;
                } else if !pending {
                    *last_result = code;
                }
            }
            _ => {}
        }
    }

    fn enter_arming_or_active(&mut self, t_ns: u64) {
        self.seq = if self.view.armed() {
            Sequence::Active { since_ns: t_ns }
        } else {
            Sequence::Arming {
                attempts: 0,
                last_tx_ns: 0,
                last_result: None,
            }
        };
    }

    fn commands_fresh(&self, t_ns: u64) -> bool {
        self.latest_cmd.is_some()
            && t_ns.saturating_sub(self.cmd_rx_ns) <= s_to_ns(self.p.command_timeout_s)
    }

    fn wants_armed(&self) -> bool {
        self.latest_cmd.is_some_and(|c| c.armed != 0)
    }

    /// True while the sequence streams OffboardControlMode.
    /// Never in `Failed`; in `Idle` only without `auto_arm` (someone else arms) and
    /// not hands-off.
    fn streams_offboard_mode(&self) -> bool {
        match self.seq {
            Sequence::Failed(_) => false,
            Sequence::Idle => !self.p.auto_arm && !self.hands_off && self.latest_cmd.is_some(),
            _ => true,
        }
    }

    /// True while ActuatorMotors may be published: never in `Failed`; with
    /// `auto_arm` (or hands-off) only in `Arming` or `Active`; always while PX4
    /// reports OFFBOARD and the link is up.
    fn motors_allowed(&self) -> bool {
        let seq_ok = match self.seq {
            Sequence::Failed(_) => false,
            Sequence::Arming { .. } | Sequence::Active { .. } => true,
            _ => !self.p.auto_arm && !self.hands_off,
        };
        seq_ok && self.view.offboard() && !self.link_lost
    }

    fn motors_msg(
        &self,
        t_ns: u64,
        sample_time_ns: u64,
        speeds: Option<&[f64; 4]>,
    ) -> ActuatorMotors {
        let mut control = [f32::NAN; 12];
        if let Some(w) = speeds {
            for (c, w) in control.iter_mut().zip(w) {
                *c = self.p.thrust.control(*w);
            }
        }
        let off = self.clock_offset_ns.unwrap_or(0);
        let sample_us = ((sample_time_ns as i64).saturating_add(off).max(0) as u64) / 1000;
        ActuatorMotors {
            timestamp: self.dds_time_us(t_ns),
            timestamp_sample: sample_us,
            reversible_flags: 0,
            control,
        }
    }

    /// Advances time to `t_ns` and returns what to publish now (valid until the
    /// next call).
    pub fn tick(&mut self, t_ns: u64) -> &[DdsOut] {
        self.out.clear();
        if let Some(last) = self.view.last_status_ns {
            if !self.link_lost && t_ns.saturating_sub(last) > s_to_ns(self.p.status_timeout_s) {
                self.link_lost = true;
                self.stats.link_lost_events += 1;
            }
        }
        let fresh = self.commands_fresh(t_ns);
        if self.latest_cmd.is_some() && !fresh && !self.stale {
            self.stale = true;
            self.stats.stale_events += 1;
            self.cmd_pending = false;
        }
        let clock_known = self.clock_offset_ns.is_some();

        // ActuatorMotors first: the latency-critical message.
        if let (true, true, Some(cmd)) = (fresh, self.cmd_pending, self.latest_cmd) {
            self.cmd_pending = false;
            if self.motors_allowed() && clock_known {
                let scaled = (cmd.armed != 0).then(|| {
                    let s = self.comp.scale(t_ns);
                    cmd.rotor_speed_radps.map(|w| w * s)
                });
                let m = self.motors_msg(t_ns, cmd.header.sample_time_ns, scaled.as_ref());
                self.out.push(DdsOut::ActuatorMotors(m));
                self.stats.motors_sent += 1;
            } else {
                self.stats.motors_withheld += 1;
            }
        } else if self.stale
            && self.p.command_failsafe == CommandFailsafe::SendIdle
            && self.motors_allowed()
            && clock_known
        {
            let period = s_to_ns(self.p.controller_period_s);
            if self
                .last_idle_tx_ns
                .is_none_or(|l| t_ns.saturating_sub(l) >= period)
            {
                self.last_idle_tx_ns = Some(t_ns);
                let idle = [self.p.thrust.esc.min_speed_radps; 4];
                let m = self.motors_msg(t_ns, t_ns, Some(&idle));
                self.out.push(DdsOut::ActuatorMotors(m));
                self.stats.failsafe_motors_sent += 1;
            }
        }

        self.step_sequence(t_ns, fresh);
        self.step_kill(t_ns);

        // OffboardControlMode keeps OFFBOARD alive: only while commands are fresh
        // (or the idle failsafe is chosen) and the sequence has not failed.
        let keep_alive =
            fresh || (self.stale && self.p.command_failsafe == CommandFailsafe::SendIdle);
        if self.streams_offboard_mode() && keep_alive && clock_known {
            let period = s_to_ns(self.p.offboard_mode_period_s);
            if crate::due(&mut self.last_ocm_tx_ns, t_ns, period) {
                let m = OffboardControlMode::direct_actuator(self.dds_time_us(t_ns));
                self.out.push(DdsOut::OffboardControlMode(m));
                self.stats.offboard_mode_sent += 1;
            }
        } else {
            self.last_ocm_tx_ns = None;
        }
        &self.out
    }

    fn command(
        &self,
        t_ns: u64,
        command: u32,
        p1: f32,
        p2: f32,
        confirmation: u8,
    ) -> VehicleCommand {
        VehicleCommand {
            timestamp: self.dds_time_us(t_ns),
            param1: p1,
            param2: p2,
            command,
            target_system: self.p.target_system,
            target_component: self.p.target_component,
            source_system: self.p.source_system,
            source_component: self.p.source_component,
            confirmation,
            from_external: true,
            ..VehicleCommand::default()
        }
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
        self.kill_last_tx_ns = Some(t_ns);
        let conf = self.kill_attempts.min(255) as u8;
        self.kill_attempts += 1;
        let msg = match method {
            KillMethod::ForcedDisarm => self.command(
                t_ns,
                VehicleCommand::COMPONENT_ARM_DISARM,
                0.0,
                crate::codec::FORCE_DISARM_MAGIC,
                conf,
            ),
            KillMethod::FlightTermination => {
                self.command(t_ns, VehicleCommand::DO_FLIGHTTERMINATION, 1.0, 0.0, conf)
            }
        };
        self.out.push(DdsOut::VehicleCommand(msg));
        self.stats.vehicle_commands_sent += 1;
        self.stats.kill_commands_sent += 1;
    }

    fn send_command(&mut self, t_ns: u64, attempts: u32) {
        let conf = attempts.min(255) as u8;
        let msg = match self.seq {
            Sequence::RequestingOffboard { .. } => self.command(
                t_ns,
                VehicleCommand::DO_SET_MODE,
                1.0,
                VehicleCommand::MAIN_MODE_OFFBOARD,
                conf,
            ),
            Sequence::Arming { .. } => {
                self.command(t_ns, VehicleCommand::COMPONENT_ARM_DISARM, 1.0, 0.0, conf)
            }
            Sequence::Disarming { .. } => {
                self.command(t_ns, VehicleCommand::COMPONENT_ARM_DISARM, 0.0, 0.0, conf)
            }
            _ => return,
        };
        self.out.push(DdsOut::VehicleCommand(msg));
        self.stats.vehicle_commands_sent += 1;
    }

    fn set_attempt(&mut self, n: u32, t_ns: u64) {
        if let Sequence::RequestingOffboard {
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
        } = &mut self.seq
        {
            *attempts = n;
            *last_tx_ns = t_ns;
        }
    }

    fn step_sequence(&mut self, t_ns: u64, fresh: bool) {
        let wants_armed = self.wants_armed();
        // Hands-off goes first: with or without `auto_arm`.
        if self.hands_off {
            // Never a mode request nor an arm: from Idle straight to Active only when
            // PX4 already is armed in OFFBOARD (someone else put it there).
            match self.seq {
                Sequence::Idle => {
                    if fresh
                        && wants_armed
                        && !self.link_lost
                        && self.status_since_reset
                        && self.view.armed()
                        && self.view.offboard()
                        && self.clock_offset_ns.is_some()
                    {
                        // No grace: vehicle_status already says engaged.
                        self.seq = Sequence::Active {
                            since_ns: t_ns.saturating_sub(STATE_GRACE_NS + 1),
                        };
                        self.stats.hands_off_engagements += 1;
                    }
                    return;
                }
                Sequence::Streaming { .. }
                | Sequence::RequestingOffboard { .. }
                | Sequence::Arming { .. } => {
                    self.seq = Sequence::Idle;
                    return;
                }
                _ => {}
            }
        }
        if !self.p.auto_arm {
            return;
        }
        let retry = s_to_ns(self.p.command_retry_s);
        let max_attempts = self.p.command_attempts;
        match self.seq {
            Sequence::Idle => {
                if fresh && wants_armed && self.clock_offset_ns.is_some() {
                    self.seq = Sequence::Streaming { since_ns: t_ns };
                }
            }
            Sequence::Streaming { since_ns } => {
                let gap_ns = t_ns.saturating_sub(self.cmd_rx_ns);
                if stream_ends(wants_armed, fresh, gap_ns, self.p.autopilot_com_of_loss_t_s) {
                    self.seq = Sequence::Idle;
                } else if fresh
                    && t_ns.saturating_sub(since_ns) >= s_to_ns(self.p.offboard_stream_s)
                    && self.view.status.is_some()
                    && !self.link_lost
                {
                    if self.view.offboard() {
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
                    self.seq = if self.view.armed() {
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
                if attempts == 0 || t_ns.saturating_sub(last_tx_ns) >= retry {
                    if attempts >= max_attempts {
                        self.seq =
                            Sequence::Failed(SequenceFailure::DisarmNotAccepted { last_result });
                        return;
                    }
                    self.set_attempt(attempts + 1, t_ns);
                    self.send_command(t_ns, attempts);
                }
            }
            Sequence::Failed(_) => {}
        }
    }
}

/// The VehicleCommand id of a kill `method`.
fn kill_command_id(method: KillMethod) -> u32 {
    match method {
        KillMethod::ForcedDisarm => VehicleCommand::COMPONENT_ARM_DISARM,
        KillMethod::FlightTermination => VehicleCommand::DO_FLIGHTTERMINATION,
    }
}

/// vehicle_status samples contradicting `Active` within this time after entering it
/// are ignored (they may predate the acknowledgement), ns.
const STATE_GRACE_NS: u64 = 200_000_000;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_unknown_keys_are_refused() {
        let p: DdsBridgeParams = toml::from_str("").unwrap();
        assert_eq!(p, DdsBridgeParams::default());
        p.validate("bridge.dds").unwrap();
        assert!(toml::from_str::<DdsBridgeParams>("nope = 1").is_err());
        let p: DdsBridgeParams = toml::from_str("px4_release = \"1.15\"").unwrap();
        assert_eq!(p.topics().vehicle_status, "rt/fmu/out/vehicle_status");
        let bad = DdsBridgeParams {
            offboard_mode_period_s: 1.0,
            ..DdsBridgeParams::default()
        };
        assert_eq!(
            bad.validate("bridge.dds").unwrap_err().key,
            "bridge.dds.offboard_mode_period_s"
        );
        let bad = DdsBridgeParams {
            namespace: "a/b".into(),
            ..DdsBridgeParams::default()
        };
        assert_eq!(
            bad.validate("bridge.dds").unwrap_err().key,
            "bridge.dds.namespace"
        );
    }

    #[test]
    fn nothing_is_published_before_a_command_and_a_clock() {
        let mut b = DdsBridge::new(DdsBridgeParams::default());
        assert!(b.tick(0).is_empty());
        let cmd = MotorCommand {
            armed: 1,
            rotor_speed_radps: [500.0; 4],
            ..MotorCommand::default()
        };
        b.on_motor_command(1_000, &cmd);
        assert!(b.tick(1_000).is_empty(), "no clock offset yet");
        assert_eq!(b.sequence(), Sequence::Idle);
    }

    #[test]
    fn malformed_bodies_are_dropped_and_counted() {
        let mut b = DdsBridge::new(DdsBridgeParams::default());
        assert!(b.on_bytes(0, DdsIn::SensorCombined, &[1, 2, 3]).is_none());
        assert!(b.on_bytes(0, DdsIn::VehicleStatus, &[]).is_none());
        assert_eq!(b.stats().malformed, 2);
        assert!(b.view().status.is_none());
    }
}
