//! Fixed frames shared by the golden-file and pymavlink tests: every message the
//! bridge and the stand-in send, from fixed inputs, on two links (bridge 1/191,
//! autopilot 1/1), plus a signed set.

#![allow(dead_code)]

use incline_bridge::codec::{self, Encoder, Px4Mode, SigningKey, MAX_FRAME_LEN};
use mavlink::dialects::common::{MavCmd, MavMessage, MavResult, MavState};
use serde_json::{json, Value};

/// Key of the signed cases.
pub const KEY: [u8; 32] = [0x42; 32];
/// Signing link id and first time stamp (10 µs units) of the signed cases.
pub const LINK_ID: u8 = 1;
pub const TIMESTAMP_10US: u64 = 300_000_000_000;

pub struct Case {
    pub name: &'static str,
    pub bytes: Vec<u8>,
    pub msg: MavMessage,
    pub msg_name: &'static str,
    pub sysid: u8,
    pub compid: u8,
    pub seq: u8,
    pub signed: bool,
    /// Field values as pymavlink names them.
    pub fields: Value,
}

fn encode(enc: &mut Encoder, msg: &MavMessage, ts: u64) -> (Vec<u8>, u8) {
    let seq = enc.next_sequence();
    let mut buf = [0u8; MAX_FRAME_LEN];
    let n = enc.encode(msg, ts, &mut buf).expect("fits");
    (buf[..n].to_vec(), seq)
}

fn f(x: f32) -> Value {
    json!(f64::from(x))
}

/// The stand-in's battery at hover (fixed figures).
fn battery() -> incline_sim::battery::BatteryReading {
    incline_sim::battery::BatteryReading {
        voltage_v: 15.6226,
        current_a: 5.6101,
        open_circuit_v: 15.959,
        soc: 0.6997,
        speed_scale: 15.6226 / 16.2,
    }
}

/// (name, message, pymavlink type name, fields, sent by the bridge?)
fn messages() -> Vec<(&'static str, MavMessage, &'static str, Value, bool)> {
    let controls = [0.1f32, 0.25, 0.5, 1.0];
    let mut all8 = controls.map(f).to_vec();
    all8.extend(std::iter::repeat_n(json!(0.0), 4));
    vec![
        (
            "heartbeat_bridge",
            codec::heartbeat_onboard(),
            "HEARTBEAT",
            json!({"type": 18, "autopilot": 8, "base_mode": 0, "custom_mode": 0, "system_status": 4, "mavlink_version": 3}),
            true,
        ),
        (
            "set_actuator_control_target",
            codec::actuator_control_target(1_234_567_890, 1, 1, controls),
            "SET_ACTUATOR_CONTROL_TARGET",
            json!({"time_usec": 1_234_567_890u64, "group_mlx": 0, "target_system": 1, "target_component": 1, "controls": all8}),
            true,
        ),
        (
            "command_set_mode_offboard",
            codec::set_mode_command(1, 1, Px4Mode::Offboard, 0),
            "COMMAND_LONG",
            json!({"target_system": 1, "target_component": 1, "command": 176, "confirmation": 0,
                   "param1": 1.0, "param2": 6.0, "param3": 0.0}),
            true,
        ),
        (
            "command_arm",
            codec::arm_command(1, 1, true, 2),
            "COMMAND_LONG",
            json!({"target_system": 1, "target_component": 1, "command": 400, "confirmation": 2, "param1": 1.0}),
            true,
        ),
        (
            "att_pos_mocap",
            codec::att_pos_mocap(
                42_000,
                [0.5, -1.25, -0.75],
                [0.9238795, 0.0, 0.0, 0.3826834],
            ),
            "ATT_POS_MOCAP",
            json!({"time_usec": 42_000, "x": 0.5, "y": -1.25, "z": -0.75,
                   "q": [f(0.9238795), 0.0, 0.0, f(0.3826834)]}),
            true,
        ),
        (
            "timesync_request",
            codec::timesync(0, 987_654_321_000, 1, 1),
            "TIMESYNC",
            json!({"tc1": 0, "ts1": 987_654_321_000i64, "target_system": 1, "target_component": 1}),
            true,
        ),
        (
            "heartbeat_px4_offboard_armed",
            codec::heartbeat_px4(Px4Mode::Offboard, true, MavState::MAV_STATE_ACTIVE),
            "HEARTBEAT",
            json!({"type": 2, "autopilot": 12, "base_mode": 1 | 128 | 4 | 8 | 16, "custom_mode": 6 << 16,
                   "system_status": 4, "mavlink_version": 3}),
            false,
        ),
        (
            "command_ack_accepted",
            codec::command_ack(
                MavCmd::MAV_CMD_DO_SET_MODE,
                MavResult::MAV_RESULT_ACCEPTED,
                1,
                191,
            ),
            "COMMAND_ACK",
            json!({"command": 176, "result": 0, "target_system": 1, "target_component": 191}),
            false,
        ),
        (
            "timesync_response",
            codec::timesync(555_000_000_000, 987_654_321_000, 1, 191),
            "TIMESYNC",
            json!({"tc1": 555_000_000_000i64, "ts1": 987_654_321_000i64, "target_system": 1, "target_component": 191}),
            false,
        ),
        (
            "highres_imu",
            codec::highres_imu(2_000_000, [0.125, -0.5, -9.81], [0.01, -0.02, 0.03]),
            "HIGHRES_IMU",
            json!({"time_usec": 2_000_000, "xacc": 0.125, "yacc": -0.5, "zacc": f(-9.81),
                   "xgyro": f(0.01), "ygyro": f(-0.02), "zgyro": f(0.03), "fields_updated": 63, "id": 0}),
            false,
        ),
        (
            "sys_status_battery",
            incline_bridge::standin::sys_status(&battery()),
            "SYS_STATUS",
            json!({"voltage_battery": 15_623, "current_battery": 561, "battery_remaining": 70}),
            false,
        ),
        (
            "battery_status",
            incline_bridge::standin::battery_status(&battery(), 12.4),
            "BATTERY_STATUS",
            json!({"voltages": [15_623, 65_535, 65_535, 65_535, 65_535, 65_535, 65_535, 65_535, 65_535, 65_535],
                   "current_battery": 561, "current_consumed": 12, "energy_consumed": -1,
                   "temperature": 32_767, "battery_remaining": 70, "type": 1, "battery_function": 1}),
            false,
        ),
    ]
}

/// Unsigned cases: bridge frames on link 1/191, autopilot frames on 1/1, each link's
/// sequence counting from 0.
pub fn unsigned_cases() -> Vec<Case> {
    build(None)
}

/// The same messages signed with [`KEY`] on link [`LINK_ID`].
pub fn signed_cases() -> Vec<Case> {
    build(Some(SigningKey::new(KEY)))
}

fn build(key: Option<SigningKey>) -> Vec<Case> {
    let mut bridge = Encoder::new(1, 191);
    let mut ap = Encoder::new(1, 1);
    if let Some(k) = &key {
        bridge = bridge.with_signing(k.clone(), LINK_ID);
        ap = ap.with_signing(k.clone(), LINK_ID);
    }
    let signed = key.is_some();
    messages()
        .into_iter()
        .enumerate()
        .map(|(i, (name, msg, msg_name, fields, from_bridge))| {
            let enc = if from_bridge { &mut bridge } else { &mut ap };
            let (bytes, seq) = encode(enc, &msg, TIMESTAMP_10US + 10 * i as u64);
            let name: &'static str = if signed {
                Box::leak(format!("signed_{name}").into_boxed_str())
            } else {
                name
            };
            Case {
                name,
                bytes,
                msg,
                msg_name,
                sysid: 1,
                compid: if from_bridge { 191 } else { 1 },
                seq,
                signed,
                fields,
            }
        })
        .collect()
}

pub fn to_hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

pub fn from_hex(s: &str) -> Vec<u8> {
    let s = s.trim();
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex"))
        .collect()
}

/// The JSON list decode.py's `frames` mode expects.
pub fn expect_json(cases: &[Case]) -> Value {
    Value::Array(
        cases
            .iter()
            .map(|c| {
                json!({"name": c.name, "hex": to_hex(&c.bytes), "msg": c.msg_name, "sysid": c.sysid,
                       "compid": c.compid, "seq": c.seq, "signed": c.signed, "fields": c.fields})
            })
            .collect(),
    )
}
