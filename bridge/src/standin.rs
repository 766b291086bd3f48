//! The sim's PX4-style autopilot stand-in, as a pure state machine: what PX4 ≤ 1.13
//! does with an offboard companion that sends SET_ACTUATOR_CONTROL_TARGET.
//!
//! Data flow: bridge → MAVLink → [`StandIn::on_datagram`] / [`StandIn::on_frame`];
//! plant IMU → [`StandIn::on_imu`] → HIGHRES_IMU; [`StandIn::tick`] → HEARTBEAT,
//! COMMAND_ACK, TIMESYNC, HIGHRES_IMU → MAVLink → bridge; [`StandIn::rotor_command`]
//! → the plant's rotor speeds.
//!
//! Behaviour, as PX4: HEARTBEAT with PX4 custom mode and base-mode flags; DO_SET_MODE
//! and COMPONENT_ARM_DISARM via COMMAND_LONG answered by COMMAND_ACK; OFFBOARD is
//! refused (TEMPORARILY_REJECTED) unless setpoints arrived within
//! `offboard_loss_timeout_s`; actuator setpoints drive the motors only while armed in
//! OFFBOARD (through the inverse throttle map); when they stop for
//! `offboard_loss_timeout_s` (PX4 `COM_OF_LOSS_T`, 0.5 s) while armed in OFFBOARD, the
//! offboard-loss failsafe engages; TIMESYNC requests are answered; frames from other
//! systems are ignored and counted.

use incline_runtime::msg::ImuSample;
use mavlink::dialects::common::{MavCmd, MavMessage, MavModeFlag, MavResult, MavState};
use serde::{Deserialize, Serialize};

use crate::codec::{self, Decoder, Encoder, Frame, Outbox, Px4Mode, SigningKey};
use crate::map::ThrottleMap;
use crate::{check_range, s_to_ns, ParamError};

/// What the stand-in does when offboard setpoints stop while armed in OFFBOARD.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OffboardLossAction {
    /// Switch to AUTO.LAND and hold all motors at `descend_throttle` (the stand-in has
    /// no attitude controller; PX4 would land under its own control). Default.
    Descend,
    /// Switch to AUTO.LAND with all motors at idle speed.
    Idle,
    /// Disarm: motors stop.
    Disarm,
}

/// Stand-in parameters (config table `sim.autopilot`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StandInParams {
    /// Where the stand-in listens, mavlink address syntax (`udpin:host:port`).
    pub autopilot_url: String,
    /// Our system id (1..=255).
    pub system_id: u8,
    /// Our component id (1..=255), 1 = MAV_COMP_ID_AUTOPILOT1.
    pub component_id: u8,
    /// The only system accepted (the companion's; 1..=255); others are ignored.
    pub companion_system_id: u8,
    /// HEARTBEAT period, s (0.05..=5).
    pub heartbeat_period_s: f64,
    /// Setpoint silence that triggers the offboard-loss failsafe, and the freshness
    /// needed to enter OFFBOARD or arm in it, s (0.01..=60; PX4 COM_OF_LOSS_T).
    pub offboard_loss_timeout_s: f64,
    /// The failsafe.
    pub offboard_loss_action: OffboardLossAction,
    /// Throttle of all motors for `descend`, [0, 1] (default 0.35: below hover for the
    /// default 1 kg vehicle with the quadratic map, whose hover throttle is ≈ 0.41).
    pub descend_throttle: f64,
    /// Companion heartbeat timeout for reporting its link lost, s (0.1..=60).
    pub companion_heartbeat_timeout_s: f64,
    /// Mode after start.
    pub initial_mode: Px4Mode,
    /// Throttle → rotor speed (the inverse of the bridge's map; keep them equal).
    pub map: ThrottleMap,
}

impl Default for StandInParams {
    fn default() -> Self {
        Self {
            autopilot_url: "udpin:127.0.0.1:14580".into(),
            system_id: 1,
            component_id: 1,
            companion_system_id: 1,
            heartbeat_period_s: 1.0,
            offboard_loss_timeout_s: 0.5,
            offboard_loss_action: OffboardLossAction::Descend,
            descend_throttle: 0.35,
            companion_heartbeat_timeout_s: 1.5,
            initial_mode: Px4Mode::Posctl,
            map: ThrottleMap::default(),
        }
    }
}

impl StandInParams {
    /// Checks every range; errors name the key under `prefix` (e.g. `sim.autopilot`).
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let k = |s: &str| format!("{prefix}.{s}");
        if self.autopilot_url.split_once(':').is_none() {
            return Err(ParamError::new(
                k("autopilot_url"),
                "expected <protocol>:<address>",
            ));
        }
        for (name, id) in [
            ("system_id", self.system_id),
            ("component_id", self.component_id),
            ("companion_system_id", self.companion_system_id),
        ] {
            if id == 0 {
                return Err(ParamError::new(k(name), "must be within 1..=255"));
            }
        }
        check_range(k("heartbeat_period_s"), self.heartbeat_period_s, 0.05, 5.0)?;
        check_range(
            k("offboard_loss_timeout_s"),
            self.offboard_loss_timeout_s,
            0.01,
            60.0,
        )?;
        check_range(k("descend_throttle"), self.descend_throttle, 0.0, 1.0)?;
        check_range(
            k("companion_heartbeat_timeout_s"),
            self.companion_heartbeat_timeout_s,
            0.1,
            60.0,
        )?;
        self.map.validate(&k("map"))
    }
}

/// An offboard-loss failsafe that engaged.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FailsafeEvent {
    /// When it engaged (the tick that saw the timeout), ns.
    pub engaged_ns: u64,
    /// Receive time of the last setpoint before it, ns.
    pub last_setpoint_ns: u64,
    pub action: OffboardLossAction,
}

/// The stand-in's externally visible state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StandInState {
    pub armed: bool,
    pub mode: Px4Mode,
    /// The failsafe in force (cleared when OFFBOARD is entered again).
    pub failsafe: Option<FailsafeEvent>,
    /// The most recent failsafe, kept after it is cleared.
    pub last_failsafe: Option<FailsafeEvent>,
    /// Receive time of the last valid actuator setpoint, ns.
    pub last_setpoint_ns: Option<u64>,
    /// Sample time (µs, the setpoint's time_usec) of the setpoint in force.
    pub setpoint_time_usec: u64,
    pub companion_link_lost: bool,
}

/// Counters of the stand-in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StandInStats {
    pub setpoints_received: u64,
    /// Setpoints received while not armed in OFFBOARD (not applied).
    pub setpoints_ignored: u64,
    /// Setpoints with a non-finite value (refused).
    pub setpoints_invalid: u64,
    pub commands_received: u64,
    pub commands_rejected: u64,
    pub wrong_system_frames: u64,
    pub imu_sent: u64,
    pub timesync_replies: u64,
    pub mocap_received: u64,
    pub failsafes: u64,
}

/// The stand-in's state machine.
#[derive(Debug)]
pub struct StandIn {
    p: StandInParams,
    enc: Encoder,
    dec: Decoder,
    out: Outbox,
    unix_offset_ns: u64,
    stats: StandInStats,
    armed: bool,
    mode: Px4Mode,
    failsafe: Option<FailsafeEvent>,
    last_failsafe: Option<FailsafeEvent>,
    last_setpoint_ns: Option<u64>,
    setpoint_time_usec: u64,
    speeds_radps: Option<[f64; 4]>,
    last_heartbeat_tx_ns: Option<u64>,
    companion_heartbeat_ns: Option<u64>,
    companion_lost: bool,
    last_mocap: Option<(u64, [f32; 3], [f32; 4])>,
}

impl StandIn {
    pub fn new(params: StandInParams) -> Self {
        Self {
            enc: Encoder::new(params.system_id, params.component_id),
            dec: Decoder::new(),
            out: Outbox::default(),
            unix_offset_ns: 0,
            stats: StandInStats::default(),
            armed: false,
            mode: params.initial_mode,
            failsafe: None,
            last_failsafe: None,
            last_setpoint_ns: None,
            setpoint_time_usec: 0,
            speeds_radps: None,
            last_heartbeat_tx_ns: None,
            companion_heartbeat_ns: None,
            companion_lost: false,
            last_mocap: None,
            p: params,
        }
    }

    /// Signs everything sent and requires signed frames; see `Bridge::with_signing`.
    pub fn with_signing(mut self, key: SigningKey, link_id: u8, unix_offset_ns: u64) -> Self {
        self.enc = self.enc.with_signing(key.clone(), link_id);
        self.dec = Decoder::new().with_signing(key);
        self.unix_offset_ns = unix_offset_ns;
        self
    }

    pub fn params(&self) -> &StandInParams {
        &self.p
    }
    pub fn stats(&self) -> StandInStats {
        self.stats
    }
    pub fn decode_stats(&self) -> &codec::DecodeStats {
        self.dec.stats()
    }
    /// Last ATT_POS_MOCAP received: (time_usec, position NED m, quaternion NED/FRD).
    pub fn last_mocap(&self) -> Option<(u64, [f32; 3], [f32; 4])> {
        self.last_mocap
    }

    pub fn state(&self) -> StandInState {
        StandInState {
            armed: self.armed,
            mode: self.mode,
            failsafe: self.failsafe,
            last_failsafe: self.last_failsafe,
            last_setpoint_ns: self.last_setpoint_ns,
            setpoint_time_usec: self.setpoint_time_usec,
            companion_link_lost: self.companion_heartbeat_ns.is_none() || self.companion_lost,
        }
    }

    /// Rotor speeds the plant should apply, rad/s; `None` while disarmed (stopped).
    pub fn rotor_command(&self) -> Option<[f64; 4]> {
        if !self.armed {
            return None;
        }
        if let Some(fs) = self.failsafe {
            return Some(match fs.action {
                OffboardLossAction::Descend => [self.p.map.speed(self.p.descend_throttle); 4],
                OffboardLossAction::Idle | OffboardLossAction::Disarm => [self.p.map.speed(0.0); 4],
            });
        }
        match (self.mode, self.speeds_radps) {
            (Px4Mode::Offboard, Some(w)) => Some(w),
            _ => Some([self.p.map.speed(0.0); 4]),
        }
    }

    fn ts10us(&self, t_ns: u64) -> u64 {
        codec::signing_timestamp(t_ns.saturating_add(self.unix_offset_ns))
    }

    fn push(&mut self, t_ns: u64, msg: &MavMessage) -> bool {
        let ts = self.ts10us(t_ns);
        self.out.push(&mut self.enc, msg, ts)
    }

    fn setpoints_fresh(&self, t_ns: u64) -> bool {
        self.last_setpoint_ns
            .is_some_and(|l| t_ns.saturating_sub(l) <= s_to_ns(self.p.offboard_loss_timeout_s))
    }

    /// An IMU sample of the plant: sent as HIGHRES_IMU (time_usec = its sample time).
    pub fn on_imu(&mut self, t_ns: u64, imu: &ImuSample) {
        let msg = codec::highres_imu(
            imu.header.sample_time_ns / 1000,
            imu.accel_body_mps2.map(|x| x as f32),
            imu.gyro_body_radps.map(|x| x as f32),
        );
        if self.push(t_ns, &msg) {
            self.stats.imu_sent += 1;
        }
    }

    /// Decodes one received datagram and handles its frames.
    pub fn on_datagram(&mut self, t_ns: u64, bytes: &[u8]) {
        let mut dec = std::mem::take(&mut self.dec);
        for frame in dec.frames(bytes) {
            self.on_frame(t_ns, &frame);
        }
        self.dec = dec;
    }

    /// Handles one decoded frame received at `t_ns`.
    pub fn on_frame(&mut self, t_ns: u64, frame: &Frame) {
        if frame.system_id != self.p.companion_system_id {
            self.stats.wrong_system_frames += 1;
            return;
        }
        let for_us = |sys: u8, comp: u8| {
            (sys == 0 || sys == self.p.system_id) && (comp == 0 || comp == self.p.component_id)
        };
        match &frame.msg {
            MavMessage::HEARTBEAT(_) => {
                self.companion_heartbeat_ns = Some(t_ns);
                self.companion_lost = false;
            }
            MavMessage::SET_ACTUATOR_CONTROL_TARGET(sp) => {
                if !for_us(sp.target_system, sp.target_component) || sp.group_mlx != 0 {
                    return;
                }
                self.stats.setpoints_received += 1;
                let motors = [
                    sp.controls[0],
                    sp.controls[1],
                    sp.controls[2],
                    sp.controls[3],
                ];
                if motors.iter().any(|c| !c.is_finite()) {
                    self.stats.setpoints_invalid += 1;
                    return;
                }
                self.last_setpoint_ns = Some(t_ns);
                if self.armed && self.mode == Px4Mode::Offboard && self.failsafe.is_none() {
                    self.speeds_radps = Some(motors.map(|c| self.p.map.speed(f64::from(c))));
                    self.setpoint_time_usec = sp.time_usec;
                } else {
                    self.stats.setpoints_ignored += 1;
                }
            }
            MavMessage::COMMAND_LONG(cmd) => {
                if !for_us(cmd.target_system, cmd.target_component) {
                    return;
                }
                self.stats.commands_received += 1;
                let result =
                    self.handle_command(t_ns, cmd.command, cmd.param1, cmd.param2, cmd.param3);
                if result != MavResult::MAV_RESULT_ACCEPTED {
                    self.stats.commands_rejected += 1;
                }
                let ack =
                    codec::command_ack(cmd.command, result, frame.system_id, frame.component_id);
                self.push(t_ns, &ack);
            }
            MavMessage::TIMESYNC(ts) if ts.tc1 == 0 => {
                let reply =
                    codec::timesync(t_ns as i64, ts.ts1, frame.system_id, frame.component_id);
                if self.push(t_ns, &reply) {
                    self.stats.timesync_replies += 1;
                }
            }
            MavMessage::ATT_POS_MOCAP(m) => {
                self.stats.mocap_received += 1;
                self.last_mocap = Some((m.time_usec, [m.x, m.y, m.z], m.q));
            }
            _ => {}
        }
    }

    fn handle_command(
        &mut self,
        t_ns: u64,
        command: MavCmd,
        p1: f32,
        p2: f32,
        p3: f32,
    ) -> MavResult {
        match command {
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let base = p1 as u8;
                if base & MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() == 0 {
                    return MavResult::MAV_RESULT_UNSUPPORTED;
                }
                let Some(mode) = Px4Mode::from_main_sub(p2 as u8, p3 as u8) else {
                    return MavResult::MAV_RESULT_DENIED;
                };
                if mode == Px4Mode::Offboard {
                    if !self.setpoints_fresh(t_ns) {
                        return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
                    }
                    self.failsafe = None;
                }
                if mode != self.mode {
                    // A new mode starts without a setpoint in force.
                    self.speeds_radps = None;
                }
                self.mode = mode;
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if p1 == 1.0 {
                    if self.mode == Px4Mode::Offboard && !self.setpoints_fresh(t_ns) {
                        return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
                    }
                    self.armed = true;
                    MavResult::MAV_RESULT_ACCEPTED
                } else if p1 == 0.0 {
                    self.armed = false;
                    self.speeds_radps = None;
                    MavResult::MAV_RESULT_ACCEPTED
                } else {
                    MavResult::MAV_RESULT_DENIED
                }
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        }
    }

    /// Advances time to `t_ns` and returns the frames to send now.
    pub fn tick(&mut self, t_ns: u64) -> &Outbox {
        self.out.begin_batch();
        // Offboard-loss failsafe.
        if self.armed
            && self.mode == Px4Mode::Offboard
            && self.failsafe.is_none()
            && !self.setpoints_fresh(t_ns)
        {
            let action = self.p.offboard_loss_action;
            let ev = FailsafeEvent {
                engaged_ns: t_ns,
                last_setpoint_ns: self.last_setpoint_ns.unwrap_or(0),
                action,
            };
            self.failsafe = Some(ev);
            self.last_failsafe = Some(ev);
            self.stats.failsafes += 1;
            self.mode = Px4Mode::AutoLand;
            self.speeds_radps = None;
            if action == OffboardLossAction::Disarm {
                self.armed = false;
                self.failsafe = None;
            }
        }
        if let Some(l) = self.companion_heartbeat_ns {
            if t_ns.saturating_sub(l) > s_to_ns(self.p.companion_heartbeat_timeout_s) {
                self.companion_lost = true;
            }
        }
        let period = s_to_ns(self.p.heartbeat_period_s);
        if crate::due(&mut self.last_heartbeat_tx_ns, t_ns, period) {
            let status = if self.failsafe.is_some() {
                MavState::MAV_STATE_CRITICAL
            } else if self.armed {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            };
            let hb = codec::heartbeat_px4(self.mode, self.armed, status);
            self.push(t_ns, &hb);
        }
        self.out.hand_out()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_unknown_keys_are_refused() {
        let p: StandInParams = toml::from_str("").unwrap();
        p.validate("sim.autopilot").unwrap();
        assert!(toml::from_str::<StandInParams>("bogus = true").is_err());
        let bad = StandInParams {
            descend_throttle: 2.0,
            ..p
        };
        assert_eq!(
            bad.validate("sim.autopilot").unwrap_err().key,
            "sim.autopilot.descend_throttle"
        );
    }

    #[test]
    fn disarmed_stand_in_commands_no_rotors() {
        let s = StandIn::new(StandInParams::default());
        assert_eq!(s.rotor_command(), None);
        assert!(!s.state().armed);
    }
}
