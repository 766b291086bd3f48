//! The px4_msgs types that incline exchanges over uXRCE-DDS, field for field as
//! PX4's `msg/*.msg` (v1.15 and v1.16: same layouts for these types), with their
//! CDR encoders and decoders (pure functions, no transport).
//!
//! Field names are PX4's, so a field can be looked up in its `.msg`; times are PX4
//! `hrt` µs (or the Agent's clock when `UXRCE_DDS_SYNCT = 1`, see [`super::link`]).
//! Frames are PX4's: NED world, FRD body.

use super::cdr::{CdrError, Reader, Writer};

/// A px4_msgs message: its DDS type name and CDR body codec.
pub trait Px4Msg: Sized {
    /// `px4_msgs::msg::dds_::<Name>_`, as the uXRCE-DDS Agent registers it.
    const TYPE_NAME: &'static str;
    /// Size of the CDR body, bytes (every type here has a fixed size).
    const BODY_LEN: usize;
    fn encode(&self, w: &mut Writer<'_>);
    fn decode(r: &mut Reader<'_>) -> Result<Self, CdrError>;

    /// Appends the body to `buf`.
    fn encode_body(&self, buf: &mut Vec<u8>) {
        self.encode(&mut Writer::new(buf));
    }
    /// Decodes a body (bytes after it are ignored: a newer PX4 may append fields).
    fn decode_body(body: &[u8]) -> Result<Self, CdrError> {
        Self::decode(&mut Reader::new(body))
    }
    /// Header + body: the whole serialized payload, as pycdr2 writes it.
    fn to_payload(&self) -> Vec<u8> {
        let mut v = super::cdr::CDR_LE_HEADER.to_vec();
        self.encode_body(&mut v);
        v
    }
}

/// `ActuatorMotors` (`rt/fmu/in/actuator_motors`): normalized thrust per motor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActuatorMotors {
    pub timestamp: u64,
    pub timestamp_sample: u64,
    /// Bit i set: motor i is reversible (incline: 0).
    pub reversible_flags: u16,
    /// [0, 1] for a non-reversible motor (PX4 applies THR_MDL_FAC); NaN = stopped.
    pub control: [f32; 12],
}

impl ActuatorMotors {
    pub const NUM_CONTROLS: usize = 12;
}

impl Px4Msg for ActuatorMotors {
    const TYPE_NAME: &'static str = "px4_msgs::msg::dds_::ActuatorMotors_";
    const BODY_LEN: usize = 68;
    fn encode(&self, w: &mut Writer<'_>) {
        w.u64(self.timestamp);
        w.u64(self.timestamp_sample);
        w.u16(self.reversible_flags);
        for c in self.control {
            w.f32(c);
        }
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        let timestamp = r.u64("timestamp")?;
        let timestamp_sample = r.u64("timestamp_sample")?;
        let reversible_flags = r.u16("reversible_flags")?;
        let mut control = [0.0f32; 12];
        for c in &mut control {
            *c = r.f32("control")?;
        }
        Ok(Self {
            timestamp,
            timestamp_sample,
            reversible_flags,
            control,
        })
    }
}

/// `OffboardControlMode` (`rt/fmu/in/offboard_control_mode`): which setpoint kind
/// the companion streams; its recency keeps OFFBOARD alive (COM_OF_LOSS_T).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct OffboardControlMode {
    pub timestamp: u64,
    pub position: bool,
    pub velocity: bool,
    pub acceleration: bool,
    pub attitude: bool,
    pub body_rate: bool,
    pub thrust_and_torque: bool,
    pub direct_actuator: bool,
}

impl OffboardControlMode {
    /// Direct actuator control only (incline's mode), stamped `timestamp`.
    pub fn direct_actuator(timestamp: u64) -> Self {
        Self {
            timestamp,
            direct_actuator: true,
            ..Self::default()
        }
    }
    /// True when at least one setpoint kind is set (PX4 ignores the message otherwise).
    pub fn any(&self) -> bool {
        self.position
            || self.velocity
            || self.acceleration
            || self.attitude
            || self.body_rate
            || self.thrust_and_torque
            || self.direct_actuator
    }
}

impl Px4Msg for OffboardControlMode {
    const TYPE_NAME: &'static str = "px4_msgs::msg::dds_::OffboardControlMode_";
    const BODY_LEN: usize = 15;
    fn encode(&self, w: &mut Writer<'_>) {
        w.u64(self.timestamp);
        for b in [
            self.position,
            self.velocity,
            self.acceleration,
            self.attitude,
            self.body_rate,
            self.thrust_and_torque,
            self.direct_actuator,
        ] {
            w.bool(b);
        }
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            timestamp: r.u64("timestamp")?,
            position: r.bool("position")?,
            velocity: r.bool("velocity")?,
            acceleration: r.bool("acceleration")?,
            attitude: r.bool("attitude")?,
            body_rate: r.bool("body_rate")?,
            thrust_and_torque: r.bool("thrust_and_torque")?,
            direct_actuator: r.bool("direct_actuator")?,
        })
    }
}

/// `VehicleCommand` (`rt/fmu/in/vehicle_command`), the MAVLink COMMAND_LONG fields.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VehicleCommand {
    pub timestamp: u64,
    pub param1: f32,
    pub param2: f32,
    pub param3: f32,
    pub param4: f32,
    pub param5: f64,
    pub param6: f64,
    pub param7: f32,
    pub command: u32,
    pub target_system: u8,
    pub target_component: u8,
    pub source_system: u8,
    /// uint16 since PX4 1.15 (mode executors).
    pub source_component: u16,
    pub confirmation: u8,
    pub from_external: bool,
}

impl VehicleCommand {
    /// VEHICLE_CMD_DO_SET_MODE.
    pub const DO_SET_MODE: u32 = 176;
    /// VEHICLE_CMD_COMPONENT_ARM_DISARM.
    pub const COMPONENT_ARM_DISARM: u32 = 400;
    /// VEHICLE_CMD_DO_FLIGHTTERMINATION (param1 = 1: terminate, for good).
    pub const DO_FLIGHTTERMINATION: u32 = 185;
    /// PX4_CUSTOM_MAIN_MODE_OFFBOARD (param2 of DO_SET_MODE, param1 = 1 custom).
    pub const MAIN_MODE_OFFBOARD: f32 = 6.0;
}

impl Px4Msg for VehicleCommand {
    const TYPE_NAME: &'static str = "px4_msgs::msg::dds_::VehicleCommand_";
    const BODY_LEN: usize = 56;
    fn encode(&self, w: &mut Writer<'_>) {
        w.u64(self.timestamp);
        w.f32(self.param1);
        w.f32(self.param2);
        w.f32(self.param3);
        w.f32(self.param4);
        w.f64(self.param5);
        w.f64(self.param6);
        w.f32(self.param7);
        w.u32(self.command);
        w.u8(self.target_system);
        w.u8(self.target_component);
        w.u8(self.source_system);
        w.u16(self.source_component);
        w.u8(self.confirmation);
        w.bool(self.from_external);
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            timestamp: r.u64("timestamp")?,
            param1: r.f32("param1")?,
            param2: r.f32("param2")?,
            param3: r.f32("param3")?,
            param4: r.f32("param4")?,
            param5: r.f64("param5")?,
            param6: r.f64("param6")?,
            param7: r.f32("param7")?,
            command: r.u32("command")?,
            target_system: r.u8("target_system")?,
            target_component: r.u8("target_component")?,
            source_system: r.u8("source_system")?,
            source_component: r.u16("source_component")?,
            confirmation: r.u8("confirmation")?,
            from_external: r.bool("from_external")?,
        })
    }
}

/// `VehicleCommandAck` (`rt/fmu/out/vehicle_command_ack`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct VehicleCommandAck {
    pub timestamp: u64,
    pub command: u32,
    /// VEHICLE_CMD_RESULT_* (= MAV_RESULT): 0 accepted, 1 temporarily rejected, 2
    /// denied, 3 unsupported, 4 failed, 5 in progress, 6 cancelled.
    pub result: u8,
    pub result_param1: u8,
    pub result_param2: i32,
    pub target_system: u8,
    pub target_component: u16,
    pub from_external: bool,
}

impl VehicleCommandAck {
    pub const RESULT_ACCEPTED: u8 = 0;
    pub const RESULT_TEMPORARILY_REJECTED: u8 = 1;
    pub const RESULT_DENIED: u8 = 2;
    pub const RESULT_UNSUPPORTED: u8 = 3;
    pub const RESULT_IN_PROGRESS: u8 = 5;
}

impl Px4Msg for VehicleCommandAck {
    const TYPE_NAME: &'static str = "px4_msgs::msg::dds_::VehicleCommandAck_";
    const BODY_LEN: usize = 25;
    fn encode(&self, w: &mut Writer<'_>) {
        w.u64(self.timestamp);
        w.u32(self.command);
        w.u8(self.result);
        w.u8(self.result_param1);
        w.i32(self.result_param2);
        w.u8(self.target_system);
        w.u16(self.target_component);
        w.bool(self.from_external);
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            timestamp: r.u64("timestamp")?,
            command: r.u32("command")?,
            result: r.u8("result")?,
            result_param1: r.u8("result_param1")?,
            result_param2: r.i32("result_param2")?,
            target_system: r.u8("target_system")?,
            target_component: r.u16("target_component")?,
            from_external: r.bool("from_external")?,
        })
    }
}

/// `VehicleStatus` (`rt/fmu/out/vehicle_status`, `..._v1` on PX4 1.16), every field
/// of the v1 layout (PX4 1.15's unversioned layout is the same).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct VehicleStatus {
    pub timestamp: u64,
    pub armed_time: u64,
    pub takeoff_time: u64,
    /// ARMING_STATE_DISARMED (1, STANDBY on 1.15) or ARMING_STATE_ARMED (2).
    pub arming_state: u8,
    pub latest_arming_reason: u8,
    pub latest_disarming_reason: u8,
    pub nav_state_timestamp: u64,
    pub nav_state_user_intention: u8,
    /// NAVIGATION_STATE_*; OFFBOARD = 14.
    pub nav_state: u8,
    pub executor_in_charge: u8,
    pub valid_nav_states_mask: u32,
    pub can_set_nav_states_mask: u32,
    pub failure_detector_status: u16,
    pub hil_state: u8,
    pub vehicle_type: u8,
    pub failsafe: bool,
    pub failsafe_and_user_took_over: bool,
    pub failsafe_defer_state: u8,
    pub gcs_connection_lost: bool,
    pub gcs_connection_lost_counter: u8,
    pub high_latency_data_link_lost: bool,
    pub is_vtol: bool,
    pub is_vtol_tailsitter: bool,
    pub in_transition_mode: bool,
    pub in_transition_to_fw: bool,
    pub system_type: u8,
    pub system_id: u8,
    pub component_id: u8,
    pub safety_button_available: bool,
    pub safety_off: bool,
    pub power_input_valid: bool,
    pub usb_connected: bool,
    pub open_drone_id_system_present: bool,
    pub open_drone_id_system_healthy: bool,
    pub parachute_system_present: bool,
    pub parachute_system_healthy: bool,
    pub rc_calibration_in_progress: bool,
    pub calibration_enabled: bool,
    pub pre_flight_checks_pass: bool,
}

impl VehicleStatus {
    pub const ARMING_STATE_DISARMED: u8 = 1;
    pub const ARMING_STATE_ARMED: u8 = 2;
    pub const NAVIGATION_STATE_POSCTL: u8 = 2;
    pub const NAVIGATION_STATE_DESCEND: u8 = 12;
    pub const NAVIGATION_STATE_OFFBOARD: u8 = 14;
    pub const NAVIGATION_STATE_AUTO_LAND: u8 = 18;
    pub const VEHICLE_TYPE_ROTARY_WING: u8 = 1;

    pub fn armed(&self) -> bool {
        self.arming_state == Self::ARMING_STATE_ARMED
    }
    pub fn offboard(&self) -> bool {
        self.nav_state == Self::NAVIGATION_STATE_OFFBOARD
    }
}

impl Px4Msg for VehicleStatus {
    const TYPE_NAME: &'static str = "px4_msgs::msg::dds_::VehicleStatus_";
    const BODY_LEN: usize = 80;
    fn encode(&self, w: &mut Writer<'_>) {
        w.u64(self.timestamp);
        w.u64(self.armed_time);
        w.u64(self.takeoff_time);
        w.u8(self.arming_state);
        w.u8(self.latest_arming_reason);
        w.u8(self.latest_disarming_reason);
        w.u64(self.nav_state_timestamp);
        w.u8(self.nav_state_user_intention);
        w.u8(self.nav_state);
        w.u8(self.executor_in_charge);
        w.u32(self.valid_nav_states_mask);
        w.u32(self.can_set_nav_states_mask);
        w.u16(self.failure_detector_status);
        w.u8(self.hil_state);
        w.u8(self.vehicle_type);
        w.bool(self.failsafe);
        w.bool(self.failsafe_and_user_took_over);
        w.u8(self.failsafe_defer_state);
        w.bool(self.gcs_connection_lost);
        w.u8(self.gcs_connection_lost_counter);
        for b in [
            self.high_latency_data_link_lost,
            self.is_vtol,
            self.is_vtol_tailsitter,
            self.in_transition_mode,
            self.in_transition_to_fw,
        ] {
            w.bool(b);
        }
        w.u8(self.system_type);
        w.u8(self.system_id);
        w.u8(self.component_id);
        for b in [
            self.safety_button_available,
            self.safety_off,
            self.power_input_valid,
            self.usb_connected,
            self.open_drone_id_system_present,
            self.open_drone_id_system_healthy,
            self.parachute_system_present,
            self.parachute_system_healthy,
            self.rc_calibration_in_progress,
            self.calibration_enabled,
            self.pre_flight_checks_pass,
        ] {
            w.bool(b);
        }
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            timestamp: r.u64("timestamp")?,
            armed_time: r.u64("armed_time")?,
            takeoff_time: r.u64("takeoff_time")?,
            arming_state: r.u8("arming_state")?,
            latest_arming_reason: r.u8("latest_arming_reason")?,
            latest_disarming_reason: r.u8("latest_disarming_reason")?,
            nav_state_timestamp: r.u64("nav_state_timestamp")?,
            nav_state_user_intention: r.u8("nav_state_user_intention")?,
            nav_state: r.u8("nav_state")?,
            executor_in_charge: r.u8("executor_in_charge")?,
            valid_nav_states_mask: r.u32("valid_nav_states_mask")?,
            can_set_nav_states_mask: r.u32("can_set_nav_states_mask")?,
            failure_detector_status: r.u16("failure_detector_status")?,
            hil_state: r.u8("hil_state")?,
            vehicle_type: r.u8("vehicle_type")?,
            failsafe: r.bool("failsafe")?,
            failsafe_and_user_took_over: r.bool("failsafe_and_user_took_over")?,
            failsafe_defer_state: r.u8("failsafe_defer_state")?,
            gcs_connection_lost: r.bool("gcs_connection_lost")?,
            gcs_connection_lost_counter: r.u8("gcs_connection_lost_counter")?,
            high_latency_data_link_lost: r.bool("high_latency_data_link_lost")?,
            is_vtol: r.bool("is_vtol")?,
            is_vtol_tailsitter: r.bool("is_vtol_tailsitter")?,
            in_transition_mode: r.bool("in_transition_mode")?,
            in_transition_to_fw: r.bool("in_transition_to_fw")?,
            system_type: r.u8("system_type")?,
            system_id: r.u8("system_id")?,
            component_id: r.u8("component_id")?,
            safety_button_available: r.bool("safety_button_available")?,
            safety_off: r.bool("safety_off")?,
            power_input_valid: r.bool("power_input_valid")?,
            usb_connected: r.bool("usb_connected")?,
            open_drone_id_system_present: r.bool("open_drone_id_system_present")?,
            open_drone_id_system_healthy: r.bool("open_drone_id_system_healthy")?,
            parachute_system_present: r.bool("parachute_system_present")?,
            parachute_system_healthy: r.bool("parachute_system_healthy")?,
            rc_calibration_in_progress: r.bool("rc_calibration_in_progress")?,
            calibration_enabled: r.bool("calibration_enabled")?,
            pre_flight_checks_pass: r.bool("pre_flight_checks_pass")?,
        })
    }
}

/// `SensorCombined` (`rt/fmu/out/sensor_combined`): gyro and accelerometer, FRD body.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SensorCombined {
    /// Gyro sample time, µs.
    pub timestamp: u64,
    pub gyro_rad: [f32; 3],
    pub gyro_integral_dt: u32,
    /// Accelerometer time = `timestamp` + this, µs (i32::MAX: invalid).
    pub accelerometer_timestamp_relative: i32,
    /// Specific force, m/s².
    pub accelerometer_m_s2: [f32; 3],
    pub accelerometer_integral_dt: u32,
    pub accelerometer_clipping: u8,
    pub gyro_clipping: u8,
    pub accel_calibration_count: u8,
    pub gyro_calibration_count: u8,
}

impl SensorCombined {
    pub const RELATIVE_TIMESTAMP_INVALID: i32 = i32::MAX;
}

impl Px4Msg for SensorCombined {
    const TYPE_NAME: &'static str = "px4_msgs::msg::dds_::SensorCombined_";
    const BODY_LEN: usize = 48;
    fn encode(&self, w: &mut Writer<'_>) {
        w.u64(self.timestamp);
        for g in self.gyro_rad {
            w.f32(g);
        }
        w.u32(self.gyro_integral_dt);
        w.i32(self.accelerometer_timestamp_relative);
        for a in self.accelerometer_m_s2 {
            w.f32(a);
        }
        w.u32(self.accelerometer_integral_dt);
        w.u8(self.accelerometer_clipping);
        w.u8(self.gyro_clipping);
        w.u8(self.accel_calibration_count);
        w.u8(self.gyro_calibration_count);
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        let timestamp = r.u64("timestamp")?;
        let mut gyro_rad = [0.0; 3];
        for g in &mut gyro_rad {
            *g = r.f32("gyro_rad")?;
        }
        let gyro_integral_dt = r.u32("gyro_integral_dt")?;
        let accelerometer_timestamp_relative = r.i32("accelerometer_timestamp_relative")?;
        let mut accelerometer_m_s2 = [0.0; 3];
        for a in &mut accelerometer_m_s2 {
            *a = r.f32("accelerometer_m_s2")?;
        }
        Ok(Self {
            timestamp,
            gyro_rad,
            gyro_integral_dt,
            accelerometer_timestamp_relative,
            accelerometer_m_s2,
            accelerometer_integral_dt: r.u32("accelerometer_integral_dt")?,
            accelerometer_clipping: r.u8("accelerometer_clipping")?,
            gyro_clipping: r.u8("gyro_clipping")?,
            accel_calibration_count: r.u8("accel_calibration_count")?,
            gyro_calibration_count: r.u8("gyro_calibration_count")?,
        })
    }
}

/// `TimesyncStatus` (`rt/fmu/out/timesync_status`): the client's view of its
/// timesync with the Agent.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct TimesyncStatus {
    pub timestamp: u64,
    /// 0 MAVLink, 1 DDS.
    pub source_protocol: u8,
    pub remote_timestamp: u64,
    pub observed_offset: i64,
    pub estimated_offset: i64,
    /// µs.
    pub round_trip_time: u32,
}

impl Px4Msg for TimesyncStatus {
    const TYPE_NAME: &'static str = "px4_msgs::msg::dds_::TimesyncStatus_";
    const BODY_LEN: usize = 44;
    fn encode(&self, w: &mut Writer<'_>) {
        w.u64(self.timestamp);
        w.u8(self.source_protocol);
        w.u64(self.remote_timestamp);
        w.i64(self.observed_offset);
        w.i64(self.estimated_offset);
        w.u32(self.round_trip_time);
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            timestamp: r.u64("timestamp")?,
            source_protocol: r.u8("source_protocol")?,
            remote_timestamp: r.u64("remote_timestamp")?,
            observed_offset: r.i64("observed_offset")?,
            estimated_offset: r.i64("estimated_offset")?,
            round_trip_time: r.u32("round_trip_time")?,
        })
    }
}

/// `VehicleLandDetected` (`rt/fmu/out/vehicle_land_detected`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct VehicleLandDetected {
    pub timestamp: u64,
    pub freefall: bool,
    pub ground_contact: bool,
    pub maybe_landed: bool,
    pub landed: bool,
    pub in_ground_effect: bool,
    pub in_descend: bool,
    pub has_low_throttle: bool,
    pub vertical_movement: bool,
    pub horizontal_movement: bool,
    pub rotational_movement: bool,
    pub close_to_ground_or_skipped_check: bool,
    pub at_rest: bool,
}

impl Px4Msg for VehicleLandDetected {
    const TYPE_NAME: &'static str = "px4_msgs::msg::dds_::VehicleLandDetected_";
    const BODY_LEN: usize = 20;
    fn encode(&self, w: &mut Writer<'_>) {
        w.u64(self.timestamp);
        for b in [
            self.freefall,
            self.ground_contact,
            self.maybe_landed,
            self.landed,
            self.in_ground_effect,
            self.in_descend,
            self.has_low_throttle,
            self.vertical_movement,
            self.horizontal_movement,
            self.rotational_movement,
            self.close_to_ground_or_skipped_check,
            self.at_rest,
        ] {
            w.bool(b);
        }
    }
    fn decode(r: &mut Reader<'_>) -> Result<Self, CdrError> {
        Ok(Self {
            timestamp: r.u64("timestamp")?,
            freefall: r.bool("freefall")?,
            ground_contact: r.bool("ground_contact")?,
            maybe_landed: r.bool("maybe_landed")?,
            landed: r.bool("landed")?,
            in_ground_effect: r.bool("in_ground_effect")?,
            in_descend: r.bool("in_descend")?,
            has_low_throttle: r.bool("has_low_throttle")?,
            vertical_movement: r.bool("vertical_movement")?,
            horizontal_movement: r.bool("horizontal_movement")?,
            rotational_movement: r.bool("rotational_movement")?,
            close_to_ground_or_skipped_check: r.bool("close_to_ground_or_skipped_check")?,
            at_rest: r.bool("at_rest")?,
        })
    }
}

/// `BatteryStatus` (`rt/fmu/out/battery_status`, unversioned in 1.15 and 1.16): the
/// fields the stand-in fills; every other field is written as PX4 writes an unknown
/// one (0, or NaN where the `.msg` says so). The layout differs between releases
/// (1.16 dropped `voltage_filtered_v`, `current_filtered_a`, `custom_faults`, `mode`,
/// … and appended the OCV estimator's fields), so [`encode_body`](Self::encode_body)
/// takes the release; the common head (`timestamp`, `connected`, `voltage_v`) is
/// what [`BatteryStatusHead`] decodes.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BatteryStatus {
    pub timestamp: u64,
    pub connected: bool,
    /// Pack voltage, V.
    pub voltage_v: f32,
    /// Current, A (−1 unknown).
    pub current_a: f32,
    pub discharged_mah: f32,
    /// State of charge, 1 → 0 (−1 unknown).
    pub remaining: f32,
    pub cell_count: u8,
    /// Capacity, mAh.
    pub capacity: u16,
    /// 1-indexed.
    pub id: u8,
}

impl BatteryStatus {
    pub const TYPE_NAME: &'static str = "px4_msgs::msg::dds_::BatteryStatus_";
    /// Body length of each release's layout, bytes.
    pub const BODY_LEN_1_15: usize = 176;
    pub const BODY_LEN_1_16: usize = 180;

    /// Appends the body in `release`'s layout.
    pub fn encode_body(&self, release: super::topics::Px4Release, buf: &mut Vec<u8>) {
        use super::topics::Px4Release;
        let v115 = release == Px4Release::V1_15;
        let w = &mut Writer::new(buf);
        w.u64(self.timestamp);
        w.bool(self.connected);
        w.f32(self.voltage_v);
        if v115 {
            w.f32(self.voltage_v); // voltage_filtered_v
        }
        w.f32(self.current_a);
        if v115 {
            w.f32(self.current_a); // current_filtered_a
        }
        w.f32(self.current_a); // current_average_a
        w.f32(self.discharged_mah);
        w.f32(self.remaining);
        w.f32(1.0); // scale
        w.f32(f32::NAN); // time_remaining_s
        w.f32(f32::NAN); // temperature
        w.u8(self.cell_count);
        w.u8(0); // source: power module
        w.u8(0); // priority
        w.u16(self.capacity);
        for _ in 0..6 {
            // cycle_count, average_time_to_empty, serial_number, manufacture_date,
            // state_of_health, max_error
            w.u16(0);
        }
        w.u8(self.id);
        w.u16(0); // interface_error
        for _ in 0..14 {
            w.f32(0.0); // voltage_cell_v: not measured
        }
        w.f32(0.0); // max_cell_voltage_delta
        w.bool(false); // is_powering_off
        w.bool(false); // is_required
        w.u16(0); // faults
        if v115 {
            w.u32(0); // custom_faults
            w.u8(0); // warning
            w.u8(0); // mode
            for _ in 0..5 {
                // average_power, available_energy, full_charge_capacity_wh,
                // remaining_capacity_wh, design_capacity
                w.f32(0.0);
            }
            w.u16(0); // average_time_to_full
            w.u16(0); // over_discharge_count
            w.f32(0.0); // nominal_voltage
        } else {
            w.u8(0); // warning
            w.f32(0.0); // full_charge_capacity_wh
            w.f32(0.0); // remaining_capacity_wh
            w.u16(0); // over_discharge_count
            for _ in 0..8 {
                // nominal_voltage, internal_resistance_estimate, ocv_estimate,
                // ocv_estimate_filtered, volt_based_soc_estimate, voltage_prediction,
                // prediction_error, estimation_covariance_norm
                w.f32(0.0);
            }
        }
    }
}

/// The head every release's `BatteryStatus` starts with.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BatteryStatusHead {
    pub timestamp: u64,
    pub connected: bool,
    pub voltage_v: f32,
}

impl BatteryStatusHead {
    pub fn decode_body(body: &[u8]) -> Result<Self, CdrError> {
        let mut r = Reader::new(body);
        Ok(Self {
            timestamp: r.u64("timestamp")?,
            connected: r.bool("connected")?,
            voltage_v: r.f32("voltage_v")?,
        })
    }
}

/// `FailsafeFlags` (`rt/fmu/out/failsafe_flags`): its layout changes between PX4
/// releases, so only the leading `timestamp` is decoded (the bridge counts samples;
/// `vehicle_status.failsafe` carries the decision).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FailsafeFlagsHead {
    pub timestamp: u64,
}

impl FailsafeFlagsHead {
    pub const TYPE_NAME: &'static str = "px4_msgs::msg::dds_::FailsafeFlags_";
    pub fn decode_body(body: &[u8]) -> Result<Self, CdrError> {
        Ok(Self {
            timestamp: Reader::new(body).u64("timestamp")?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body<M: Px4Msg>(m: &M) -> Vec<u8> {
        let mut v = Vec::new();
        m.encode_body(&mut v);
        v
    }

    #[test]
    fn battery_status_layouts_per_release_share_the_decoded_head() {
        use crate::dds::topics::Px4Release;
        let b = BatteryStatus {
            timestamp: 123_456,
            connected: true,
            voltage_v: 15.62,
            current_a: 5.61,
            discharged_mah: 12.0,
            remaining: 0.7,
            cell_count: 4,
            capacity: 1500,
            id: 1,
        };
        for (rel, len) in [
            (Px4Release::V1_15, BatteryStatus::BODY_LEN_1_15),
            (Px4Release::V1_16, BatteryStatus::BODY_LEN_1_16),
        ] {
            let mut v = Vec::new();
            b.encode_body(rel, &mut v);
            assert_eq!(v.len(), len, "{rel:?}");
            let h = BatteryStatusHead::decode_body(&v).unwrap();
            assert_eq!(
                (h.timestamp, h.connected, h.voltage_v),
                (123_456, true, 15.62)
            );
            // voltage_v at byte 12 (u64, bool, 3 bytes of padding).
            assert_eq!(v[12..16], 15.62f32.to_le_bytes());
            // capacity: 1.15 after 10 f32 + 3 u8 (byte 56), 1.16 after 8 f32 + 3 u8 (48).
            let at = if rel == Px4Release::V1_15 { 56 } else { 48 };
            assert_eq!(v[at..at + 2], 1500u16.to_le_bytes());
        }
        assert!(BatteryStatusHead::decode_body(&[0; 10]).is_err());
    }

    #[test]
    fn body_lengths_follow_the_cdr_layout() {
        let am = ActuatorMotors {
            timestamp: 1,
            timestamp_sample: 2,
            reversible_flags: 0,
            control: [f32::NAN; 12],
        };
        assert_eq!(body(&am).len(), ActuatorMotors::BODY_LEN);
        assert_eq!(
            body(&OffboardControlMode::default()).len(),
            OffboardControlMode::BODY_LEN
        );
        assert_eq!(
            body(&VehicleCommand::default()).len(),
            VehicleCommand::BODY_LEN
        );
        assert_eq!(
            body(&VehicleCommandAck::default()).len(),
            VehicleCommandAck::BODY_LEN
        );
        assert_eq!(
            body(&VehicleStatus::default()).len(),
            VehicleStatus::BODY_LEN
        );
        assert_eq!(
            body(&SensorCombined::default()).len(),
            SensorCombined::BODY_LEN
        );
        assert_eq!(
            body(&TimesyncStatus::default()).len(),
            TimesyncStatus::BODY_LEN
        );
        assert_eq!(
            body(&VehicleLandDetected::default()).len(),
            VehicleLandDetected::BODY_LEN
        );
    }

    #[test]
    fn actuator_motors_pads_two_bytes_before_the_controls() {
        let mut am = ActuatorMotors {
            timestamp: 0x0102,
            timestamp_sample: 0,
            reversible_flags: 0xBEEF,
            control: [0.0; 12],
        };
        am.control[0] = 1.0;
        let b = body(&am);
        assert_eq!(&b[16..20], &[0xEF, 0xBE, 0, 0]);
        assert_eq!(&b[20..24], &1.0f32.to_le_bytes());
    }

    #[test]
    fn every_type_round_trips_and_truncation_is_an_error() {
        let vs = VehicleStatus {
            timestamp: 123,
            arming_state: 2,
            nav_state: 14,
            valid_nav_states_mask: 0xdead_beef,
            failsafe: true,
            pre_flight_checks_pass: true,
            system_id: 1,
            ..VehicleStatus::default()
        };
        let b = body(&vs);
        assert_eq!(VehicleStatus::decode_body(&b).unwrap(), vs);
        assert!(VehicleStatus::decode_body(&b[..b.len() - 1]).is_err());
        let vc = VehicleCommand {
            timestamp: 9,
            param1: 1.0,
            param2: 6.0,
            param5: 1e-9,
            command: 176,
            target_system: 1,
            target_component: 1,
            source_system: 1,
            source_component: 191,
            from_external: true,
            ..VehicleCommand::default()
        };
        assert_eq!(VehicleCommand::decode_body(&body(&vc)).unwrap(), vc);
        let sc = SensorCombined {
            timestamp: 5,
            gyro_rad: [0.1, -0.2, 0.3],
            accelerometer_m_s2: [0.0, 0.5, -9.8],
            accelerometer_integral_dt: 4000,
            ..SensorCombined::default()
        };
        assert_eq!(SensorCombined::decode_body(&body(&sc)).unwrap(), sc);
        let ack = VehicleCommandAck {
            timestamp: 1,
            command: 400,
            result: 1,
            result_param2: -3,
            target_component: 191,
            from_external: true,
            ..VehicleCommandAck::default()
        };
        assert_eq!(VehicleCommandAck::decode_body(&body(&ack)).unwrap(), ack);
        let mut bad = body(&ack);
        *bad.last_mut().unwrap() = 7;
        assert!(VehicleCommandAck::decode_body(&bad).is_err());
    }
}
