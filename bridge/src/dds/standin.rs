//! A PX4 ≥ 1.15 stand-in behind uXRCE-DDS, as a pure state machine: what PX4 does
//! with a companion that commands motors by ActuatorMotors in OFFBOARD.
//!
//! Data flow: DDS readers → [`DdsStandIn::on_bytes`] (ActuatorMotors,
//! OffboardControlMode, VehicleCommand); plant IMU → [`DdsStandIn::on_imu`];
//! [`DdsStandIn::tick`] → [`StandInOut`] (vehicle_status, sensor_combined,
//! vehicle_command_ack, timesync_status) → DDS writers;
//! [`DdsStandIn::rotor_command`] → the plant's rotor speeds.
//!
//! Rules modelled on PX4 (commander, FunctionMotors):
//! - Offboard signal: the last OffboardControlMode with any flag set, whose
//!   `timestamp` (converted to PX4 time, see `dds_clock_offset_ns`) is at most
//!   `offboard_loss_timeout_s` (COM_OF_LOSS_T) old. Recency is the message's
//!   timestamp, not its arrival: a wrongly stamped stream is refused (too old) or
//!   never times out (in the future).
//! - DO_SET_MODE(param1 = 1, param2 = 6 OFFBOARD) is TEMPORARILY_REJECTED without an
//!   offboard signal; ARM (400, param1 = 1) in OFFBOARD likewise; DISARM always
//!   accepted. Commands for another system/component are ignored and counted.
//! - ActuatorMotors drive the motors only while armed, in OFFBOARD, with a
//!   direct_actuator signal and no failsafe: c → PX4's THR_MDL_FAC inversion → ESC
//!   output → rotor speed; NaN or c < 0 stops the motor; ±inf is refused.
//! - Offboard loss while armed in OFFBOARD: failsafe after COM_OF_LOSS_T, as the
//!   MAVLink stand-in's `offboard_loss_action` (AUTO.LAND with descend or idle
//!   throttle, or disarm); vehicle_status.failsafe is set.
//! - The battery (`battery`, on by default; [`incline_sim::battery`]): the rotor
//!   speed is the thrust model's speed × V_loaded / V_map (a voltage-fed ESC), and
//!   `battery_status` is published every `battery_period_s` in the release's layout.
//! - DO_FLIGHTTERMINATION (185) with param1 > 0.5: accepted; the motors stop until
//!   the stand-in is rebuilt (ActuatorMotors ignored, ARM denied), arming_state and
//!   nav_state stay as they were, as the MAVLink stand-in's termination.

use incline_runtime::msg::ImuSample;
use incline_sim::battery::{Battery, BatteryParams, BatteryReading};
use serde::{Deserialize, Serialize};

use super::msgs::{
    ActuatorMotors, BatteryStatus, OffboardControlMode, Px4Msg, SensorCombined, TimesyncStatus,
    VehicleCommand, VehicleCommandAck, VehicleStatus,
};
use super::thrust::ThrustModel;
use super::topics::{validate_namespace, Px4Release, Topics};
use crate::{check_range, s_to_ns, ParamError};

/// What the stand-in does when the offboard signal is lost while armed in OFFBOARD.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OffboardLossAction {
    /// AUTO.LAND with all motors at `descend_throttle` (the stand-in has no attitude
    /// controller; PX4 would land under its own control). Default.
    Descend,
    /// AUTO.LAND with all motors at idle.
    Idle,
    /// Disarm: motors stop.
    Disarm,
}

/// DDS stand-in parameters (config table `sim.autopilot_dds`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdsStandInParams {
    /// DDS domain id (0..=232).
    pub domain_id: u16,
    pub px4_release: Px4Release,
    pub namespace: String,
    pub loopback_only: bool,
    /// MAV_SYS_ID (1..=255).
    pub system_id: u8,
    /// Component id (1..=255).
    pub component_id: u8,
    /// COM_OF_LOSS_T, s (0.01..=60; PX4's default 1).
    pub offboard_loss_timeout_s: f64,
    pub offboard_loss_action: OffboardLossAction,
    /// Throttle (ESC output) of all motors for `descend`, [0, 1].
    pub descend_throttle: f64,
    /// vehicle_status period, s (0.01..=5; PX4 rate-limits it to 5 Hz on DDS).
    pub status_period_s: f64,
    /// timesync_status period, s (0.01..=5).
    pub timesync_period_s: f64,
    /// DDS wire clock minus the stand-in's (PX4 boot) clock, ns: what the client's
    /// timesync with the Agent adds (`UXRCE_DDS_SYNCT = 1`); 0 = `SYNCT = 0`.
    pub dds_clock_offset_ns: i64,
    /// nav_state after start (2 = POSCTL).
    pub initial_nav_state: u8,
    /// ActuatorMotors.control → rotor speed (keep equal to the bridge's).
    pub thrust: ThrustModel,
    /// The flight battery (`enabled = false`: an ideal supply, no sag). Not a key of
    /// this table: the sim sets it from `sim.battery`.
    #[serde(skip)]
    pub battery: BatteryParams,
    /// battery_status period, s (0.01..=5; assumption: PX4's analog battery
    /// publishes at 10 Hz or more and uXRCE-DDS forwards it).
    pub battery_period_s: f64,
}

impl Default for DdsStandInParams {
    fn default() -> Self {
        Self {
            domain_id: 0,
            px4_release: Px4Release::V1_16,
            namespace: String::new(),
            loopback_only: true,
            system_id: 1,
            component_id: 1,
            offboard_loss_timeout_s: 1.0,
            offboard_loss_action: OffboardLossAction::Descend,
            descend_throttle: 0.35,
            status_period_s: 0.2,
            timesync_period_s: 0.1,
            dds_clock_offset_ns: 0,
            initial_nav_state: VehicleStatus::NAVIGATION_STATE_POSCTL,
            thrust: ThrustModel::default(),
            battery: BatteryParams::default(),
            battery_period_s: 0.1,
        }
    }
}

impl DdsStandInParams {
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let k = |s: &str| format!("{prefix}.{s}");
        if self.domain_id > 232 {
            return Err(ParamError::new(k("domain_id"), "must be within 0..=232"));
        }
        validate_namespace(&k("namespace"), &self.namespace)?;
        if self.system_id == 0 {
            return Err(ParamError::new(k("system_id"), "must be within 1..=255"));
        }
        if self.component_id == 0 {
            return Err(ParamError::new(k("component_id"), "must be within 1..=255"));
        }
        check_range(
            k("offboard_loss_timeout_s"),
            self.offboard_loss_timeout_s,
            0.01,
            60.0,
        )?;
        check_range(k("descend_throttle"), self.descend_throttle, 0.0, 1.0)?;
        check_range(k("status_period_s"), self.status_period_s, 0.01, 5.0)?;
        check_range(k("timesync_period_s"), self.timesync_period_s, 0.01, 5.0)?;
        if self.initial_nav_state >= 31 {
            return Err(ParamError::new(k("initial_nav_state"), "must be < 31"));
        }
        check_range(k("battery_period_s"), self.battery_period_s, 0.01, 5.0)?;
        self.battery.validate(&k("battery"))?;
        self.thrust.validate(&k("thrust"))
    }

    pub fn topics(&self) -> Topics {
        Topics::new(self.px4_release, &self.namespace)
    }
}

/// Which subscribed topic a body came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StandInIn {
    ActuatorMotors,
    OffboardControlMode,
    VehicleCommand,
}

/// A message for the stand-in's DDS writers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum StandInOut {
    VehicleStatus(VehicleStatus),
    SensorCombined(SensorCombined),
    VehicleCommandAck(VehicleCommandAck),
    TimesyncStatus(TimesyncStatus),
    /// In the layout of this release.
    BatteryStatus(BatteryStatus, Px4Release),
}

impl StandInOut {
    pub fn encode_body(&self, buf: &mut Vec<u8>) {
        match self {
            StandInOut::VehicleStatus(m) => m.encode_body(buf),
            StandInOut::SensorCombined(m) => m.encode_body(buf),
            StandInOut::VehicleCommandAck(m) => m.encode_body(buf),
            StandInOut::TimesyncStatus(m) => m.encode_body(buf),
            StandInOut::BatteryStatus(m, release) => m.encode_body(*release, buf),
        }
    }
}

/// An offboard-loss failsafe that engaged.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DdsFailsafeEvent {
    /// When it engaged, ns (stand-in clock).
    pub engaged_ns: u64,
    /// PX4 time of the last OffboardControlMode, µs.
    pub last_signal_px4_us: u64,
    pub action: OffboardLossAction,
}

/// Counters of the DDS stand-in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct DdsStandInStats {
    pub offboard_modes_received: u64,
    pub motors_received: u64,
    /// ActuatorMotors while not armed in OFFBOARD with a signal (not applied).
    pub motors_ignored: u64,
    /// ActuatorMotors with ±inf (refused).
    pub motors_invalid: u64,
    pub commands_received: u64,
    pub commands_rejected: u64,
    /// Commands for another system or component (ignored).
    pub commands_not_for_us: u64,
    /// Commands with `from_external = false` (PX4 would take them as internal).
    pub commands_not_external: u64,
    pub imu_sent: u64,
    pub failsafes: u64,
    pub malformed: u64,
    pub battery_status_sent: u64,
    /// Lowest and highest loaded battery voltage while the motors ran, mV (0: never).
    pub battery_min_mv: u64,
    pub battery_max_mv: u64,
}

/// The DDS stand-in's state machine.
#[derive(Debug)]
pub struct DdsStandIn {
    p: DdsStandInParams,
    out: Vec<StandInOut>,
    pending: Vec<StandInOut>,
    stats: DdsStandInStats,
    armed: bool,
    armed_since_us: u64,
    nav_state: u8,
    nav_state_since_us: u64,
    failsafe: Option<DdsFailsafeEvent>,
    last_failsafe: Option<DdsFailsafeEvent>,
    last_ocm: Option<OffboardControlMode>,
    last_motors: Option<(u64, ActuatorMotors)>,
    speeds_radps: Option<[f64; 4]>,
    last_status_tx_ns: Option<u64>,
    last_timesync_tx_ns: Option<u64>,
    status_dirty: bool,
    terminated: bool,
    battery: Battery,
    last_battery_tx_ns: Option<u64>,
}

impl DdsStandIn {
    pub fn new(params: DdsStandInParams) -> Self {
        Self {
            nav_state: params.initial_nav_state,
            out: Vec::with_capacity(16),
            pending: Vec::with_capacity(16),
            stats: DdsStandInStats::default(),
            armed: false,
            armed_since_us: 0,
            nav_state_since_us: 0,
            failsafe: None,
            last_failsafe: None,
            last_ocm: None,
            last_motors: None,
            speeds_radps: None,
            last_status_tx_ns: None,
            last_timesync_tx_ns: None,
            status_dirty: true,
            terminated: false,
            battery: Battery::new(params.battery.clone()),
            last_battery_tx_ns: None,
            p: params,
        }
    }

    pub fn params(&self) -> &DdsStandInParams {
        &self.p
    }
    pub fn stats(&self) -> DdsStandInStats {
        self.stats
    }
    pub fn armed(&self) -> bool {
        self.armed
    }
    /// Flight termination received (motors stopped for good).
    pub fn terminated(&self) -> bool {
        self.terminated
    }
    pub fn nav_state(&self) -> u8 {
        self.nav_state
    }
    pub fn failsafe(&self) -> Option<DdsFailsafeEvent> {
        self.failsafe
    }
    pub fn last_failsafe(&self) -> Option<DdsFailsafeEvent> {
        self.last_failsafe
    }
    /// The last ActuatorMotors received (applied or not) and its receive time, ns.
    pub fn last_actuator_motors(&self) -> Option<(u64, ActuatorMotors)> {
        self.last_motors
    }
    /// A DDS wire timestamp (µs) on the stand-in's clock, ns.
    pub fn local_ns_of_wire_us(&self, wire_us: u64) -> u64 {
        (self.px4_of_wire_us(wire_us).max(0) as u64).saturating_mul(1000)
    }

    fn px4_us(t_ns: u64) -> u64 {
        t_ns / 1000
    }
    fn wire_us(&self, px4_us: u64) -> u64 {
        (px4_us as i64)
            .saturating_add(self.p.dds_clock_offset_ns / 1000)
            .max(0) as u64
    }
    fn px4_of_wire_us(&self, wire_us: u64) -> i64 {
        (wire_us as i64).saturating_sub(self.p.dds_clock_offset_ns / 1000)
    }

    /// True when an offboard signal is in force at `t_ns` (see the module docs).
    pub fn offboard_signal(&self, t_ns: u64) -> bool {
        self.last_ocm.is_some_and(|m| {
            let age_us = Self::px4_us(t_ns) as i64 - self.px4_of_wire_us(m.timestamp);
            m.any() && age_us <= (self.p.offboard_loss_timeout_s * 1e6) as i64
        })
    }

    /// The battery under the present motor outputs.
    pub fn battery(&self) -> BatteryReading {
        self.battery.loaded(self.map_speeds().as_ref())
    }

    /// Rotor speeds for the plant, rad/s; `None` while disarmed: the thrust model's
    /// speeds scaled by the battery's loaded voltage / the map's voltage.
    pub fn rotor_command(&self) -> Option<[f64; 4]> {
        let w = self.map_speeds()?;
        let scale = self.battery.loaded(Some(&w)).speed_scale;
        Some(w.map(|x| x * scale))
    }

    /// The thrust model's speeds (at the map's voltage), rad/s.
    fn map_speeds(&self) -> Option<[f64; 4]> {
        if !self.armed || self.terminated {
            return None;
        }
        let idle = self.p.thrust.esc.speed(0.0);
        if let Some(fs) = self.failsafe {
            return Some(match fs.action {
                OffboardLossAction::Descend => {
                    [self.p.thrust.esc.speed(self.p.descend_throttle); 4]
                }
                OffboardLossAction::Idle | OffboardLossAction::Disarm => [idle; 4],
            });
        }
        match (
            self.nav_state == VehicleStatus::NAVIGATION_STATE_OFFBOARD,
            self.speeds_radps,
        ) {
            (true, Some(w)) => Some(w),
            _ => Some([idle; 4]),
        }
    }

    /// Decodes a received body; malformed ones are dropped and counted.
    pub fn on_bytes(&mut self, t_ns: u64, which: StandInIn, body: &[u8]) {
        let ok = match which {
            StandInIn::ActuatorMotors => ActuatorMotors::decode_body(body)
                .map(|m| self.on_actuator_motors(t_ns, &m))
                .is_ok(),
            StandInIn::OffboardControlMode => OffboardControlMode::decode_body(body)
                .map(|m| self.on_offboard_control_mode(t_ns, &m))
                .is_ok(),
            StandInIn::VehicleCommand => VehicleCommand::decode_body(body)
                .map(|m| self.on_vehicle_command(t_ns, &m))
                .is_ok(),
        };
        if !ok {
            self.stats.malformed += 1;
        }
    }

    pub fn on_offboard_control_mode(&mut self, _t_ns: u64, m: &OffboardControlMode) {
        self.stats.offboard_modes_received += 1;
        self.last_ocm = Some(*m);
    }

    pub fn on_actuator_motors(&mut self, t_ns: u64, m: &ActuatorMotors) {
        self.stats.motors_received += 1;
        self.last_motors = Some((t_ns, *m));
        if m.control[..4].iter().any(|c| c.is_infinite()) {
            self.stats.motors_invalid += 1;
            return;
        }
        let direct = self.last_ocm.is_some_and(|o| o.direct_actuator);
        if self.armed
            && !self.terminated
            && self.nav_state == VehicleStatus::NAVIGATION_STATE_OFFBOARD
            && self.failsafe.is_none()
            && direct
            && self.offboard_signal(t_ns)
        {
            let mut w = [0.0; 4];
            for (w, c) in w.iter_mut().zip(&m.control) {
                *w = self.p.thrust.speed(*c).unwrap_or(0.0);
            }
            self.speeds_radps = Some(w);
        } else {
            self.stats.motors_ignored += 1;
        }
    }

    pub fn on_vehicle_command(&mut self, t_ns: u64, c: &VehicleCommand) {
        let for_us = (c.target_system == 0 || c.target_system == self.p.system_id)
            && (c.target_component == 0 || c.target_component == self.p.component_id);
        if !for_us {
            self.stats.commands_not_for_us += 1;
            return;
        }
        self.stats.commands_received += 1;
        if !c.from_external {
            self.stats.commands_not_external += 1;
        }
        let result = self.handle_command(t_ns, c);
        if result != VehicleCommandAck::RESULT_ACCEPTED {
            self.stats.commands_rejected += 1;
        }
        let ack = VehicleCommandAck {
            timestamp: self.wire_us(Self::px4_us(t_ns)),
            command: c.command,
            result,
            result_param1: 0,
            result_param2: 0,
            target_system: c.source_system,
            target_component: c.source_component,
            from_external: false,
        };
        self.pending.push(StandInOut::VehicleCommandAck(ack));
    }

    fn set_nav_state(&mut self, t_ns: u64, nav: u8) {
        if nav != self.nav_state {
            self.nav_state = nav;
            self.nav_state_since_us = Self::px4_us(t_ns);
            self.speeds_radps = None;
            self.status_dirty = true;
        }
    }

    fn handle_command(&mut self, t_ns: u64, c: &VehicleCommand) -> u8 {
        match c.command {
            VehicleCommand::DO_SET_MODE => {
                if (c.param1 as u8) & 1 == 0 {
                    return VehicleCommandAck::RESULT_UNSUPPORTED;
                }
                let nav = match c.param2 as u8 {
                    6 => VehicleStatus::NAVIGATION_STATE_OFFBOARD,
                    3 => VehicleStatus::NAVIGATION_STATE_POSCTL,
                    2 => 1, // ALTCTL
                    _ => return VehicleCommandAck::RESULT_UNSUPPORTED,
                };
                if nav == VehicleStatus::NAVIGATION_STATE_OFFBOARD {
                    if !self.offboard_signal(t_ns) {
                        return VehicleCommandAck::RESULT_TEMPORARILY_REJECTED;
                    }
                    if self.failsafe.take().is_some() {
                        self.status_dirty = true;
                    }
                }
                self.set_nav_state(t_ns, nav);
                VehicleCommandAck::RESULT_ACCEPTED
            }
            VehicleCommand::COMPONENT_ARM_DISARM => {
                if c.param1 == 1.0 {
                    if self.terminated {
                        return VehicleCommandAck::RESULT_DENIED;
                    }
                    if self.nav_state == VehicleStatus::NAVIGATION_STATE_OFFBOARD
                        && !self.offboard_signal(t_ns)
                    {
                        return VehicleCommandAck::RESULT_TEMPORARILY_REJECTED;
                    }
                    if !self.armed {
                        self.armed = true;
                        self.armed_since_us = Self::px4_us(t_ns);
                        self.status_dirty = true;
                    }
                    VehicleCommandAck::RESULT_ACCEPTED
                } else if c.param1 == 0.0 {
                    self.disarm();
                    VehicleCommandAck::RESULT_ACCEPTED
                } else {
                    VehicleCommandAck::RESULT_DENIED
                }
            }
            VehicleCommand::DO_FLIGHTTERMINATION => {
                if c.param1 > 0.5 && !self.terminated {
                    self.terminated = true;
                    self.speeds_radps = None;
                }
                VehicleCommandAck::RESULT_ACCEPTED
            }
            _ => VehicleCommandAck::RESULT_UNSUPPORTED,
        }
    }

    fn disarm(&mut self) {
        if self.armed {
            self.armed = false;
            self.status_dirty = true;
        }
        self.speeds_radps = None;
        self.failsafe = None;
    }

    /// A plant IMU sample (FRD body, as incline's): published as sensor_combined.
    pub fn on_imu(&mut self, _t_ns: u64, imu: &ImuSample) {
        let ts = self.wire_us(imu.header.sample_time_ns / 1000);
        self.pending
            .push(StandInOut::SensorCombined(SensorCombined {
                timestamp: ts,
                gyro_rad: imu.gyro_body_radps.map(|x| x as f32),
                gyro_integral_dt: 2000,
                accelerometer_timestamp_relative: 0,
                accelerometer_m_s2: imu.accel_body_mps2.map(|x| x as f32),
                accelerometer_integral_dt: 2000,
                ..SensorCombined::default()
            }));
        self.stats.imu_sent += 1;
    }

    /// The vehicle_status the stand-in would publish at `t_ns`.
    pub fn vehicle_status(&self, t_ns: u64) -> VehicleStatus {
        VehicleStatus {
            timestamp: self.wire_us(Self::px4_us(t_ns)),
            armed_time: if self.armed {
                self.wire_us(self.armed_since_us)
            } else {
                0
            },
            arming_state: if self.armed {
                VehicleStatus::ARMING_STATE_ARMED
            } else {
                VehicleStatus::ARMING_STATE_DISARMED
            },
            nav_state_timestamp: self.wire_us(self.nav_state_since_us),
            nav_state_user_intention: if self.failsafe.is_some() {
                VehicleStatus::NAVIGATION_STATE_OFFBOARD
            } else {
                self.nav_state
            },
            nav_state: self.nav_state,
            vehicle_type: VehicleStatus::VEHICLE_TYPE_ROTARY_WING,
            failsafe: self.failsafe.is_some(),
            system_type: 2, // MAV_TYPE_QUADROTOR
            system_id: self.p.system_id,
            component_id: self.p.component_id,
            power_input_valid: true,
            pre_flight_checks_pass: true,
            ..VehicleStatus::default()
        }
    }

    /// Advances time to `t_ns`; returns what to publish now (acks and IMU samples
    /// queued since the last call included).
    pub fn tick(&mut self, t_ns: u64) -> &[StandInOut] {
        self.out.clear();
        self.out.append(&mut self.pending);
        let speeds = self.map_speeds();
        self.battery.advance_to(t_ns, speeds.as_ref());
        (self.stats.battery_min_mv, self.stats.battery_max_mv) = self.battery.running_voltage_mv();
        if crate::due(
            &mut self.last_battery_tx_ns,
            t_ns,
            s_to_ns(self.p.battery_period_s),
        ) {
            let b = self.battery();
            let bp = self.battery.params();
            self.out.push(StandInOut::BatteryStatus(
                BatteryStatus {
                    timestamp: self.wire_us(Self::px4_us(t_ns)),
                    connected: true,
                    voltage_v: b.voltage_v as f32,
                    current_a: b.current_a as f32,
                    discharged_mah: self.battery.consumed_mah() as f32,
                    remaining: b.soc as f32,
                    cell_count: bp.cells.min(255) as u8,
                    capacity: bp.capacity_mah.round().clamp(0.0, 65535.0) as u16,
                    id: 1,
                },
                self.p.px4_release,
            ));
            self.stats.battery_status_sent += 1;
        }
        if self.armed
            && self.nav_state == VehicleStatus::NAVIGATION_STATE_OFFBOARD
            && self.failsafe.is_none()
            && !self.offboard_signal(t_ns)
        {
            let action = self.p.offboard_loss_action;
            let last = self
                .last_ocm
                .map_or(0, |m| self.px4_of_wire_us(m.timestamp).max(0) as u64);
            let ev = DdsFailsafeEvent {
                engaged_ns: t_ns,
                last_signal_px4_us: last,
                action,
            };
            self.stats.failsafes += 1;
            self.last_failsafe = Some(ev);
            self.set_nav_state(t_ns, VehicleStatus::NAVIGATION_STATE_AUTO_LAND);
            if action == OffboardLossAction::Disarm {
                self.disarm();
            } else {
                self.failsafe = Some(ev);
            }
            self.status_dirty = true;
        }
        let period = s_to_ns(self.p.status_period_s);
        let due = crate::due(&mut self.last_status_tx_ns, t_ns, period);
        if due || self.status_dirty {
            self.status_dirty = false;
            let s = self.vehicle_status(t_ns);
            self.out.push(StandInOut::VehicleStatus(s));
        }
        if crate::due(
            &mut self.last_timesync_tx_ns,
            t_ns,
            s_to_ns(self.p.timesync_period_s),
        ) {
            let px4 = Self::px4_us(t_ns);
            let off_us = self.p.dds_clock_offset_ns / 1000;
            self.out.push(StandInOut::TimesyncStatus(TimesyncStatus {
                timestamp: px4,
                source_protocol: 1,
                remote_timestamp: self.wire_us(px4),
                observed_offset: off_us,
                estimated_offset: off_us,
                round_trip_time: 0,
            }));
        }
        &self.out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bad_keys_are_named() {
        let p: DdsStandInParams = toml::from_str("").unwrap();
        p.validate("sim.autopilot_dds").unwrap();
        let bad = DdsStandInParams {
            offboard_loss_timeout_s: 0.0,
            ..p
        };
        assert_eq!(
            bad.validate("sim.autopilot_dds").unwrap_err().key,
            "sim.autopilot_dds.offboard_loss_timeout_s"
        );
    }

    #[test]
    fn offboard_is_refused_without_a_recent_signal_by_its_timestamp() {
        let mut s = DdsStandIn::new(DdsStandInParams::default());
        let set_offboard = VehicleCommand {
            command: VehicleCommand::DO_SET_MODE,
            param1: 1.0,
            param2: 6.0,
            target_system: 1,
            target_component: 1,
            from_external: true,
            ..VehicleCommand::default()
        };
        let t = 5_000_000_000;
        // Stamped 2 s ago (wrong clock): refused although it just arrived.
        s.on_offboard_control_mode(t, &OffboardControlMode::direct_actuator(3_000_000));
        s.on_vehicle_command(t, &set_offboard);
        assert_ne!(s.nav_state(), VehicleStatus::NAVIGATION_STATE_OFFBOARD);
        s.on_offboard_control_mode(t, &OffboardControlMode::direct_actuator(4_990_000));
        s.on_vehicle_command(t, &set_offboard);
        assert_eq!(s.nav_state(), VehicleStatus::NAVIGATION_STATE_OFFBOARD);
        let acks: Vec<u8> = s
            .tick(t)
            .iter()
            .filter_map(|o| match o {
                StandInOut::VehicleCommandAck(a) => Some(a.result),
                _ => None,
            })
            .collect();
        assert_eq!(acks, vec![1, 0]);
    }
}
