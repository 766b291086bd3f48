//! Builders of every message the bridge and the stand-in send (common dialect).

use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavResult, MavSeverity, MavState, MavType,
    ATT_POS_MOCAP_DATA, COMMAND_ACK_DATA, COMMAND_LONG_DATA, HEARTBEAT_DATA, HIGHRES_IMU_DATA,
    SET_ACTUATOR_CONTROL_TARGET_DATA, STATUSTEXT_DATA, TIMESYNC_DATA,
};

use super::Px4Mode;

/// HEARTBEAT of the companion computer (MAV_TYPE_ONBOARD_CONTROLLER, no autopilot).
pub fn heartbeat_onboard() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// HEARTBEAT of a PX4 quadrotor in `mode`.
pub fn heartbeat_px4(mode: Px4Mode, armed: bool, system_status: MavState) -> MavMessage {
    let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mode.base_flags();
    if armed {
        base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: mode.custom_mode(),
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode,
        system_status,
        mavlink_version: 3,
    })
}

/// SET_ACTUATOR_CONTROL_TARGET, group 0: `controls[0..4]` = per-motor normalized
/// [0, 1] values (PX4 quad-× order), the other four 0. `time_usec`: µs.
pub fn actuator_control_target(
    time_usec: u64,
    target_system: u8,
    target_component: u8,
    motors: [f32; 4],
) -> MavMessage {
    let mut controls = [0.0f32; 8];
    controls[..4].copy_from_slice(&motors);
    MavMessage::SET_ACTUATOR_CONTROL_TARGET(SET_ACTUATOR_CONTROL_TARGET_DATA {
        time_usec,
        controls,
        group_mlx: 0,
        target_system,
        target_component,
    })
}

/// COMMAND_LONG MAV_CMD_DO_SET_MODE to a PX4 mode: param1 = custom-mode-enabled
/// base mode, param2 = PX4 main mode (OFFBOARD: 6), param3 = sub mode.
pub fn set_mode_command(
    target_system: u8,
    target_component: u8,
    mode: Px4Mode,
    confirmation: u8,
) -> MavMessage {
    let (main, sub) = mode.main_sub();
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: f32::from(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits()),
        param2: f32::from(main),
        param3: f32::from(sub),
        command: MavCmd::MAV_CMD_DO_SET_MODE,
        target_system,
        target_component,
        confirmation,
        ..COMMAND_LONG_DATA::DEFAULT
    })
}

/// COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (param1 = 1 arm, 0 disarm).
pub fn arm_command(
    target_system: u8,
    target_component: u8,
    arm: bool,
    confirmation: u8,
) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: if arm { 1.0 } else { 0.0 },
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        target_system,
        target_component,
        confirmation,
        ..COMMAND_LONG_DATA::DEFAULT
    })
}

/// COMMAND_ACK of `command` to the system/component that sent it.
pub fn command_ack(
    command: MavCmd,
    result: MavResult,
    target_system: u8,
    target_component: u8,
) -> MavMessage {
    MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command,
        result,
        progress: 0,
        result_param2: 0,
        target_system,
        target_component,
    })
}

/// ATT_POS_MOCAP in PX4's frames: `pos_ned_m` local NED, `quat_ned_from_frd`
/// [w, x, y, z]; covariance unknown (NaN in the first element, as MAVLink specifies).
pub fn att_pos_mocap(
    time_usec: u64,
    pos_ned_m: [f32; 3],
    quat_ned_from_frd: [f32; 4],
) -> MavMessage {
    let mut covariance = [0.0f32; 21];
    covariance[0] = f32::NAN;
    MavMessage::ATT_POS_MOCAP(ATT_POS_MOCAP_DATA {
        time_usec,
        q: quat_ned_from_frd,
        x: pos_ned_m[0],
        y: pos_ned_m[1],
        z: pos_ned_m[2],
        covariance,
    })
}

/// TIMESYNC: a request has `tc1 = 0` and `ts1` = the requester's time, ns; a
/// response has `tc1` = the responder's time and `ts1` mirrored.
pub fn timesync(tc1: i64, ts1: i64, target_system: u8, target_component: u8) -> MavMessage {
    MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1,
        ts1,
        target_system,
        target_component,
    })
}

/// HIGHRES_IMU with gyro (rad/s) and specific force (m/s²) in the FRD body frame;
/// only those six fields are marked updated, the rest are 0.
pub fn highres_imu(
    time_usec: u64,
    accel_frd_mps2: [f32; 3],
    gyro_frd_radps: [f32; 3],
) -> MavMessage {
    use mavlink::dialects::common::HighresImuUpdatedFlags as F;
    MavMessage::HIGHRES_IMU(HIGHRES_IMU_DATA {
        time_usec,
        xacc: accel_frd_mps2[0],
        yacc: accel_frd_mps2[1],
        zacc: accel_frd_mps2[2],
        xgyro: gyro_frd_radps[0],
        ygyro: gyro_frd_radps[1],
        zgyro: gyro_frd_radps[2],
        fields_updated: F::HIGHRES_IMU_UPDATED_XACC
            | F::HIGHRES_IMU_UPDATED_YACC
            | F::HIGHRES_IMU_UPDATED_ZACC
            | F::HIGHRES_IMU_UPDATED_XGYRO
            | F::HIGHRES_IMU_UPDATED_YGYRO
            | F::HIGHRES_IMU_UPDATED_ZGYRO,
        id: 0,
        ..HIGHRES_IMU_DATA::DEFAULT
    })
}

/// `MAV_CMD_COMPONENT_ARM_DISARM` param2 that forces a disarm (PX4 skips its
/// landed check).
pub const FORCE_DISARM_MAGIC: f32 = 21196.0;

/// COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM param1 = 0, param2 = 21196: disarm even
/// in flight (the abort's kill path).
pub fn forced_disarm_command(
    target_system: u8,
    target_component: u8,
    confirmation: u8,
) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: 0.0,
        param2: FORCE_DISARM_MAGIC,
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        target_system,
        target_component,
        confirmation,
        ..COMMAND_LONG_DATA::DEFAULT
    })
}

/// COMMAND_LONG MAV_CMD_DO_FLIGHTTERMINATION param1 = 1: outputs to their failsafe
/// values, for good.
pub fn flight_termination_command(
    target_system: u8,
    target_component: u8,
    confirmation: u8,
) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: 1.0,
        command: MavCmd::MAV_CMD_DO_FLIGHTTERMINATION,
        target_system,
        target_component,
        confirmation,
        ..COMMAND_LONG_DATA::DEFAULT
    })
}

/// COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL: param1 = message id, param2 = interval
/// µs (−1 stops it, 0 = the autopilot's default).
pub fn set_message_interval_command(
    target_system: u8,
    target_component: u8,
    message_id: u32,
    interval_us: f32,
    confirmation: u8,
) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: message_id as f32,
        param2: interval_us,
        command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        target_system,
        target_component,
        confirmation,
        ..COMMAND_LONG_DATA::DEFAULT
    })
}

/// HEARTBEAT's message id (for MAV_CMD_REQUEST_MESSAGE).
pub const HEARTBEAT_ID: u32 = 0;

/// COMMAND_LONG MAV_CMD_REQUEST_MESSAGE: param1 = message id; the autopilot sends
/// that message once, now (PX4: any message it has a stream for, HEARTBEAT included).
pub fn request_message_command(
    target_system: u8,
    target_component: u8,
    message_id: u32,
    confirmation: u8,
) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: message_id as f32,
        command: MavCmd::MAV_CMD_REQUEST_MESSAGE,
        target_system,
        target_component,
        confirmation,
        ..COMMAND_LONG_DATA::DEFAULT
    })
}

/// STATUSTEXT (one chunk: texts longer than 50 bytes are cut).
pub fn statustext(severity: MavSeverity, text: &str) -> MavMessage {
    let mut end = text.len().min(50);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: text[..end].into(),
        id: 0,
        chunk_seq: 0,
    })
}

/// Message id of HIGHRES_IMU.
pub const HIGHRES_IMU_ID: u32 = 105;
