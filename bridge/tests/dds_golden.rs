//! Golden CDR payloads of every px4_msgs type the DDS path uses
//! (bridge/tests/dds/golden/*.hex, header + body), checked three ways: our encoder
//! gives them, our decoder reads them back, and pycdr2 (bridge/tests/dds/golden.py,
//! with the types declared there from PX4's .msg files) encodes the same field values
//! to exactly these bytes. Regenerate with `INCLINE_BLESS=1`.
//!
//! Needs `python3` with pycdr2 (scripts/python_deps.py installs it).

use std::path::PathBuf;
use std::process::Command;

use incline_bridge::dds::msgs::*;
use serde_json::{json, Value};

/// Decodes a payload and says whether it re-encodes to the same bytes.
type Check = Box<dyn Fn(&[u8]) -> bool>;

struct Case {
    name: &'static str,
    ty: &'static str,
    payload: Vec<u8>,
    fields: Value,
    check: Check,
}

fn case<M: Px4Msg + PartialEq + std::fmt::Debug + Copy + 'static>(
    name: &'static str,
    ty: &'static str,
    m: M,
    fields: Value,
) -> Case {
    Case {
        name,
        ty,
        payload: m.to_payload(),
        fields,
        check: Box::new(move |p: &[u8]| {
            let decoded = M::decode_body(&p[4..]).expect("decodes");
            // NaN != NaN: compare through the encoder.
            decoded.to_payload() == m.to_payload()
        }),
    }
}

fn cases() -> Vec<Case> {
    let mut control = [f32::NAN; 12];
    control[..4].copy_from_slice(&[0.5, 0.25, 0.75, 1.0]);
    let vs = VehicleStatus {
        timestamp: 1_700_000_123_456,
        armed_time: 1_700_000_000_000,
        arming_state: 2,
        latest_arming_reason: 4,
        nav_state_timestamp: 1_700_000_100_000,
        nav_state_user_intention: 14,
        nav_state: 14,
        valid_nav_states_mask: 0x7ff_ffff,
        can_set_nav_states_mask: 0x1234_5678,
        failure_detector_status: 0x0102,
        vehicle_type: 1,
        failsafe: false,
        gcs_connection_lost: true,
        gcs_connection_lost_counter: 3,
        system_type: 2,
        system_id: 1,
        component_id: 1,
        power_input_valid: true,
        pre_flight_checks_pass: true,
        ..VehicleStatus::default()
    };
    let mut vs_fields = json!({
        "timestamp": 1_700_000_123_456u64, "armed_time": 1_700_000_000_000u64, "takeoff_time": 0,
        "arming_state": 2, "latest_arming_reason": 4, "latest_disarming_reason": 0,
        "nav_state_timestamp": 1_700_000_100_000u64, "nav_state_user_intention": 14,
        "nav_state": 14, "executor_in_charge": 0, "valid_nav_states_mask": 0x7ff_ffff,
        "can_set_nav_states_mask": 0x1234_5678, "failure_detector_status": 0x0102,
        "hil_state": 0, "vehicle_type": 1, "failsafe": false,
        "failsafe_and_user_took_over": false, "failsafe_defer_state": 0,
        "gcs_connection_lost": true, "gcs_connection_lost_counter": 3,
        "system_type": 2, "system_id": 1, "component_id": 1,
    });
    for b in [
        "high_latency_data_link_lost",
        "is_vtol",
        "is_vtol_tailsitter",
        "in_transition_mode",
        "in_transition_to_fw",
        "safety_button_available",
        "safety_off",
        "usb_connected",
        "open_drone_id_system_present",
        "open_drone_id_system_healthy",
        "parachute_system_present",
        "parachute_system_healthy",
        "rc_calibration_in_progress",
        "calibration_enabled",
    ] {
        vs_fields[b] = json!(false);
    }
    vs_fields["power_input_valid"] = json!(true);
    vs_fields["pre_flight_checks_pass"] = json!(true);

    let cmd = |command: u32, p1: f32, p2: f32, conf: u8| VehicleCommand {
        timestamp: 1_700_000_200_000,
        param1: p1,
        param2: p2,
        command,
        target_system: 1,
        target_component: 1,
        source_system: 1,
        source_component: 191,
        confirmation: conf,
        from_external: true,
        ..VehicleCommand::default()
    };
    let cmd_fields = |command: u32, p1: f32, p2: f32, conf: u8| {
        json!({"timestamp": 1_700_000_200_000u64, "param1": p1, "param2": p2, "param3": 0.0,
               "param4": 0.0, "param5": 0.0, "param6": 0.0, "param7": 0.0, "command": command,
               "target_system": 1, "target_component": 1, "source_system": 1,
               "source_component": 191, "confirmation": conf, "from_external": true})
    };
    vec![
        case(
            "actuator_motors",
            "ActuatorMotors",
            ActuatorMotors {
                timestamp: 1_700_000_000_002,
                timestamp_sample: 1_700_000_000_001,
                reversible_flags: 0,
                control,
            },
            json!({"timestamp": 1_700_000_000_002u64, "timestamp_sample": 1_700_000_000_001u64,
                   "reversible_flags": 0,
                   "control": [0.5, 0.25, 0.75, 1.0, null, null, null, null, null, null, null, null]}),
        ),
        case(
            "offboard_control_mode",
            "OffboardControlMode",
            OffboardControlMode::direct_actuator(1_700_000_000_003),
            json!({"timestamp": 1_700_000_000_003u64, "position": false, "velocity": false,
                   "acceleration": false, "attitude": false, "body_rate": false,
                   "thrust_and_torque": false, "direct_actuator": true}),
        ),
        case(
            "vehicle_command_set_mode_offboard",
            "VehicleCommand",
            cmd(176, 1.0, 6.0, 0),
            cmd_fields(176, 1.0, 6.0, 0),
        ),
        case(
            "vehicle_command_arm",
            "VehicleCommand",
            cmd(400, 1.0, 0.0, 2),
            cmd_fields(400, 1.0, 0.0, 2),
        ),
        case(
            "vehicle_command_ack",
            "VehicleCommandAck",
            VehicleCommandAck {
                timestamp: 1_700_000_200_500,
                command: 176,
                result: 1,
                result_param1: 7,
                result_param2: -2,
                target_system: 1,
                target_component: 191,
                from_external: false,
            },
            json!({"timestamp": 1_700_000_200_500u64, "command": 176, "result": 1,
                   "result_param1": 7, "result_param2": -2, "target_system": 1,
                   "target_component": 191, "from_external": false}),
        ),
        case("vehicle_status", "VehicleStatus", vs, vs_fields),
        case(
            "sensor_combined",
            "SensorCombined",
            SensorCombined {
                timestamp: 1_700_000_300_000,
                gyro_rad: [0.125, -0.25, 0.5],
                gyro_integral_dt: 2000,
                accelerometer_timestamp_relative: -100,
                accelerometer_m_s2: [0.5, -1.5, -9.75],
                accelerometer_integral_dt: 2000,
                accelerometer_clipping: 4,
                gyro_clipping: 0,
                accel_calibration_count: 1,
                gyro_calibration_count: 2,
            },
            json!({"timestamp": 1_700_000_300_000u64, "gyro_rad": [0.125, -0.25, 0.5],
                   "gyro_integral_dt": 2000, "accelerometer_timestamp_relative": -100,
                   "accelerometer_m_s2": [0.5, -1.5, -9.75], "accelerometer_integral_dt": 2000,
                   "accelerometer_clipping": 4, "gyro_clipping": 0,
                   "accel_calibration_count": 1, "gyro_calibration_count": 2}),
        ),
        case(
            "timesync_status",
            "TimesyncStatus",
            TimesyncStatus {
                timestamp: 10_000_000,
                source_protocol: 1,
                remote_timestamp: 1_700_000_400_000,
                observed_offset: 1_699_990_400_000,
                estimated_offset: 1_699_990_400_001,
                round_trip_time: 850,
            },
            json!({"timestamp": 10_000_000u64, "source_protocol": 1,
                   "remote_timestamp": 1_700_000_400_000u64,
                   "observed_offset": 1_699_990_400_000i64,
                   "estimated_offset": 1_699_990_400_001i64, "round_trip_time": 850}),
        ),
        case(
            "vehicle_land_detected",
            "VehicleLandDetected",
            VehicleLandDetected {
                timestamp: 1_700_000_500_000,
                ground_contact: true,
                maybe_landed: true,
                landed: true,
                at_rest: true,
                ..VehicleLandDetected::default()
            },
            json!({"timestamp": 1_700_000_500_000u64, "freefall": false, "ground_contact": true,
                   "maybe_landed": true, "landed": true, "in_ground_effect": false,
                   "in_descend": false, "has_low_throttle": false, "vertical_movement": false,
                   "horizontal_movement": false, "rotational_movement": false,
                   "close_to_ground_or_skipped_check": false, "at_rest": true}),
        ),
    ]
}

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/dds")
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

#[test]
fn our_encoder_gives_the_golden_payloads_and_reads_them_back() {
    let bless = std::env::var_os("INCLINE_BLESS").is_some();
    for c in cases() {
        let path = dir().join("golden").join(format!("{}.hex", c.name));
        if bless {
            std::fs::write(&path, hex(&c.payload) + "\n").unwrap();
        }
        let golden = std::fs::read_to_string(&path)
            .unwrap_or_else(|e| panic!("{}: {e} (bless with INCLINE_BLESS=1)", path.display()));
        assert_eq!(hex(&c.payload), golden.trim(), "{}", c.name);
        assert!((c.check)(&c.payload), "{} does not decode back", c.name);
        assert_eq!(&c.payload[..4], &[0, 1, 0, 0], "{}: CDR_LE header", c.name);
    }
}

#[test]
fn pycdr2_encodes_the_same_fields_to_the_golden_bytes() {
    let list: Vec<Value> = cases()
        .iter()
        .map(|c| {
            let golden =
                std::fs::read_to_string(dir().join("golden").join(format!("{}.hex", c.name)))
                    .expect("golden file");
            json!({"name": c.name, "type": c.ty, "fields": c.fields, "hex": golden.trim()})
        })
        .collect();
    let path = std::env::temp_dir().join(format!("incline-dds-golden-{}.json", std::process::id()));
    std::fs::write(&path, Value::Array(list.clone()).to_string()).unwrap();
    let py = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let out = Command::new(py)
        .arg(dir().join("golden.py"))
        .arg(&path)
        .output()
        .expect("run python3");
    let _ = std::fs::remove_file(&path);
    let report: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "golden.py gave no report ({e}); is pycdr2 installed (python3 scripts/python_deps.py)? stderr: {}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    assert!(out.status.success(), "{report}");
    assert_eq!(report["checked"], list.len(), "{report}");
}
