//! An independent DDS implementation talks to ours: Eclipse Cyclone DDS's Python
//! binding (bridge/tests/dds/peer.py, px4_msgs declared there from PX4's .msg files)
//! stands where the uXRCE-DDS Agent exposes PX4, on a random private domain over
//! loopback. It must receive our ActuatorMotors, OffboardControlMode and
//! VehicleCommand with PX4's exact topic names, type names and values; we must
//! receive its vehicle_status_v1 and sensor_combined. Also measures the
//! write → peer read → peer write → read round trip (reported, not asserted).
//!
//! Needs the `dds` feature and `python3` with cyclonedds (scripts/python_deps.py):
//! `cargo test -p incline-bridge --release --features dds --test dds_interop`.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use incline_bridge::dds::link::{DdsBridge, DdsBridgeParams, DdsOut};
use incline_bridge::dds::msgs::*;
use incline_bridge::dds::participant::{BridgeIo, Participant};
use serde_json::{json, Value};

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/dds")
}

/// Cyclone DDS on loopback only, unicast discovery (lo has no multicast here).
const CYCLONE_LOOPBACK: &str = "<CycloneDDS><Domain id=\"any\"><General><Interfaces>\
<NetworkInterface address=\"127.0.0.1\"/></Interfaces><AllowMulticast>false</AllowMulticast>\
</General><Discovery><ParticipantIndex>auto</ParticipantIndex><MaxAutoParticipantIndex>30\
</MaxAutoParticipantIndex><Peers><Peer address=\"127.0.0.1\"/></Peers></Discovery></Domain>\
</CycloneDDS>";

fn random_domain() -> u16 {
    let n = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    // 1..=200: private, and keeps RTPS ports (7400 + 250·domain + ...) below 65535.
    1 + ((n ^ std::process::id().wrapping_mul(2_654_435_761)) % 200) as u16
}

fn motors() -> ActuatorMotors {
    let mut control = [f32::NAN; 12];
    control[..4].copy_from_slice(&[0.5, 0.25, 0.75, 1.0]);
    ActuatorMotors {
        timestamp: 1_700_000_000_002,
        timestamp_sample: 1_700_000_000_001,
        reversible_flags: 0,
        control,
    }
}

fn command() -> VehicleCommand {
    VehicleCommand {
        timestamp: 1_700_000_000_004,
        param1: 1.0,
        param2: 6.0,
        command: VehicleCommand::DO_SET_MODE,
        target_system: 1,
        target_component: 1,
        source_system: 1,
        source_component: 191,
        confirmation: 0,
        from_external: true,
        ..VehicleCommand::default()
    }
}

fn status_fields() -> Value {
    let mut f = json!({
        "timestamp": 1_700_000_123_456u64, "armed_time": 1_700_000_000_000u64, "takeoff_time": 0,
        "arming_state": 2, "latest_arming_reason": 4, "latest_disarming_reason": 0,
        "nav_state_timestamp": 1_700_000_100_000u64, "nav_state_user_intention": 14,
        "nav_state": 14, "executor_in_charge": 0, "valid_nav_states_mask": 123_456,
        "can_set_nav_states_mask": 654_321, "failure_detector_status": 0, "hil_state": 0,
        "vehicle_type": 1, "failsafe": false, "failsafe_and_user_took_over": false,
        "failsafe_defer_state": 0, "gcs_connection_lost": false,
        "gcs_connection_lost_counter": 0, "system_type": 2, "system_id": 1, "component_id": 1,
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
        f[b] = json!(false);
    }
    f["power_input_valid"] = json!(true);
    f["pre_flight_checks_pass"] = json!(true);
    f
}

fn sensor_fields() -> Value {
    json!({"timestamp": 1_700_000_300_000u64, "gyro_rad": [0.125, -0.25, 0.5],
           "gyro_integral_dt": 2000, "accelerometer_timestamp_relative": 0,
           "accelerometer_m_s2": [0.5, -1.5, -9.75], "accelerometer_integral_dt": 2000,
           "accelerometer_clipping": 0, "gyro_clipping": 0, "accel_calibration_count": 0,
           "gyro_calibration_count": 0})
}

fn require_cyclonedds(py: &str) {
    let ok = Command::new(py)
        .args(["-c", "import cyclonedds.domain, pycdr2"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "cyclonedds is not available to `{py}`: run `python3 scripts/python_deps.py` \
         (pip install cyclonedds pycdr2); this test must not be skipped"
    );
}

#[test]
fn cyclone_dds_peer_and_our_participant_exchange_px4_topics_on_loopback() {
    let py = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    require_cyclonedds(&py);
    let domain = random_domain();
    let params = DdsBridgeParams {
        domain_id: domain,
        loopback_only: true,
        ..DdsBridgeParams::default()
    };
    let spec = json!({"domain": domain, "duration_s": 25.0,
                      "status_topic": params.topics().vehicle_status,
                      "vehicle_status": status_fields(), "sensor_combined": sensor_fields()});
    let spec_path =
        std::env::temp_dir().join(format!("incline-dds-peer-{}.json", std::process::id()));
    std::fs::write(&spec_path, spec.to_string()).unwrap();
    let mut child = Command::new(&py)
        .arg(dir().join("peer.py"))
        .arg(&spec_path)
        .env("CYCLONEDDS_URI", CYCLONE_LOOPBACK)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start peer.py");
    let (tx, rx) = mpsc::channel::<Value>();
    let stdout = child.stdout.take().unwrap();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Ok(v) = serde_json::from_str::<Value>(&line) {
                if tx.send(v).is_err() {
                    break;
                }
            }
        }
    });

    let mut io = BridgeIo::new(&params).expect("our participant");
    let echo = Participant::new(domain, true).unwrap();
    let mut ping = echo
        .writer("rt/incline_test/ping", ActuatorMotors::TYPE_NAME)
        .unwrap();
    let mut pong = echo
        .reader("rt/incline_test/pong", ActuatorMotors::TYPE_NAME, 64)
        .unwrap();
    let mut bridge = DdsBridge::new(params.clone());
    let outs = [
        DdsOut::ActuatorMotors(motors()),
        DdsOut::OffboardControlMode(OffboardControlMode::direct_actuator(1_700_000_000_003)),
        DdsOut::VehicleCommand(command()),
    ];
    let start = Instant::now();
    let mut samples: Vec<Value> = Vec::new();
    let mut discovered: Vec<(String, String)> = Vec::new();
    let mut imu = None;
    let mut rtts_us: Vec<f64> = Vec::new();
    let mut ping_sent: Option<(u64, Instant)> = None;
    let mut ping_seq = 0u64;
    let mut done = None;
    while start.elapsed() < Duration::from_secs(40) && done.is_none() {
        io.publish(&outs);
        let t_ns = start.elapsed().as_nanos() as u64;
        io.poll(t_ns, &mut bridge, |s| imu = Some(s));
        // Ping-pong, one outstanding at a time.
        pong.poll(|body| {
            if let (Ok(m), Some((seq, t0))) = (ActuatorMotors::decode_body(body), ping_sent) {
                if m.timestamp == seq {
                    rtts_us.push(t0.elapsed().as_secs_f64() * 1e6);
                    ping_sent = None;
                }
            }
        });
        let have_all = samples.len() >= 3 && bridge.view().status.is_some() && imu.is_some();
        if have_all && rtts_us.len() < 300 {
            let stuck = ping_sent.is_some_and(|(_, t0)| t0.elapsed() > Duration::from_millis(200));
            if ping_sent.is_none() || stuck {
                ping_seq += 1;
                let m = ActuatorMotors {
                    timestamp: ping_seq,
                    ..motors()
                };
                ping.write_with(|b| m.encode_body(b)).unwrap();
                ping_sent = Some((ping_seq, Instant::now()));
            }
        }
        while let Ok(v) = rx.try_recv() {
            match v["event"].as_str() {
                Some("sample") if !samples.iter().any(|s| s["topic"] == v["topic"]) => {
                    samples.push(v);
                }
                Some("discovered") => discovered.push((
                    v["topic"].as_str().unwrap_or("").into(),
                    v["type"].as_str().unwrap_or("").into(),
                )),
                Some("done") => done = Some(v),
                _ => {}
            }
        }
        if have_all && rtts_us.len() >= 300 {
            break;
        }
        // Poll fast while timing the ping-pong (the peer polls every 0.5 ms).
        std::thread::sleep(Duration::from_micros(if have_all { 50 } else { 2000 }));
    }
    let _ = child.kill();
    let _ = child.wait();
    let _ = std::fs::remove_file(&spec_path);

    // The peer saw our three writers with PX4's topic and type names ...
    for (topic, ty) in [
        (
            "rt/fmu/in/actuator_motors",
            "px4_msgs::msg::dds_::ActuatorMotors_",
        ),
        (
            "rt/fmu/in/offboard_control_mode",
            "px4_msgs::msg::dds_::OffboardControlMode_",
        ),
        (
            "rt/fmu/in/vehicle_command",
            "px4_msgs::msg::dds_::VehicleCommand_",
        ),
    ] {
        assert!(
            discovered.iter().any(|(t, y)| t == topic && y == ty),
            "peer did not discover {topic} as {ty}: {discovered:?}"
        );
        let s = samples
            .iter()
            .find(|s| s["topic"] == topic)
            .unwrap_or_else(|| panic!("no {topic} sample reached the peer: {samples:?}"));
        assert_eq!(s["type"], ty);
    }
    // ... and their values.
    let f = |t: &str| &samples.iter().find(|s| s["topic"] == t).unwrap()["fields"];
    let am = f("rt/fmu/in/actuator_motors");
    assert_eq!(am["timestamp"], 1_700_000_000_002u64);
    assert_eq!(am["timestamp_sample"], 1_700_000_000_001u64);
    assert_eq!(
        am["control"],
        json!([0.5, 0.25, 0.75, 1.0, null, null, null, null, null, null, null, null])
    );
    let ocm = f("rt/fmu/in/offboard_control_mode");
    assert_eq!(ocm["timestamp"], 1_700_000_000_003u64);
    assert_eq!(ocm["direct_actuator"], true);
    for k in [
        "position",
        "velocity",
        "acceleration",
        "attitude",
        "body_rate",
        "thrust_and_torque",
    ] {
        assert_eq!(ocm[k], false, "{k}");
    }
    let vc = f("rt/fmu/in/vehicle_command");
    assert_eq!(vc["command"], 176);
    assert_eq!(vc["param1"], 1.0);
    assert_eq!(vc["param2"], 6.0);
    assert_eq!(vc["source_component"], 191);
    assert_eq!(vc["from_external"], true);
    assert_eq!(vc["timestamp"], 1_700_000_000_004u64);

    // We received the peer's vehicle_status_v1 and sensor_combined with its values.
    let st = bridge.view().status.expect("vehicle_status from the peer");
    assert_eq!(st.nav_state, 14);
    assert_eq!(st.arming_state, 2);
    assert_eq!(st.valid_nav_states_mask, 123_456);
    assert_eq!(st.can_set_nav_states_mask, 654_321);
    assert!(st.pre_flight_checks_pass && st.power_input_valid && !st.failsafe);
    let imu = imu.expect("sensor_combined from the peer");
    assert_eq!(imu.gyro_body_radps, [0.125, -0.25, 0.5]);
    assert_eq!(imu.accel_body_mps2, [0.5, -1.5, -9.75]);
    assert_eq!(bridge.stats().malformed, 0);

    if !rtts_us.is_empty() {
        rtts_us.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let q = |p: f64| rtts_us[((rtts_us.len() - 1) as f64 * p) as usize];
        eprintln!(
            "DDS loopback round trip (rustdds write -> Cyclone read -> Cyclone write -> rustdds read), \
             {} samples: median {:.0} us, p90 {:.0} us, max {:.0} us",
            rtts_us.len(),
            q(0.5),
            q(0.9),
            q(1.0)
        );
    }
}
