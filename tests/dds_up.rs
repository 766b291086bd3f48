//! `incline up --autopilot px4-dds` as a user runs it (issue 15): the controller's
//! motor commands go through the bridge over uXRCE-DDS (rustdds, loopback, the run's
//! own domain) to the sim's PX4 ≥ 1.15 stand-in, which alone drives the rotors.
//! - the landing touches down within issue 2's bounds;
//! - offboard loss: the controller frozen (SIGSTOP) longer than COM_OF_LOSS_T, the
//!   stand-in's failsafe engages once, and the bridge never re-engages when the
//!   commands come back (ActuatorMotors withheld, sequence `Failed`), and the run
//!   ends `taken_over`;
//! - the operator's `kill` on stdin: the forced disarm until PX4 disarmed, the run
//!   ends `killed`, and the `reset` after it is hands-off (never arms again).
//!
//! The runs take one at a time (the loops are pinned to the two CPUs); no duration
//! or percentile is asserted (only gross rate failures).

mod common;

use std::sync::Mutex;
use std::time::Duration;

use common::{assert_clean, read_json, report_path, signal, watchdog, Launcher};

static RUNS: Mutex<()> = Mutex::new(());

fn f(v: &serde_json::Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("key {k} in {v}"))
}

fn u(v: &serde_json::Value, k: &str) -> u64 {
    v[k].as_u64().unwrap_or_else(|| panic!("key {k} in {v}"))
}

#[test]
fn landing_over_dds_touches_down_within_issue_2_bounds() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("dds landing", 150);
    let report = report_path("up-test-dds-landing");
    let mut up = Launcher::start(&[
        "--scenario",
        "landing",
        "--autopilot",
        "px4-dds",
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(up.wait_for("incline up: run "), "no run line");
    let code = up.finish();
    let (prefix, pids) = up.run_info();
    assert!(
        up.seen.iter().any(|l| l.contains("uXRCE-DDS")),
        "the launcher says the bridge speaks DDS"
    );
    assert_eq!(code, 0, "incline up --autopilot px4-dds failed");
    assert_clean(&prefix, &pids);

    let r = read_json(&report);
    let _ = std::fs::remove_file(&report);
    assert_eq!(r["motor_path"], "mavlink");
    assert_eq!(r["autopilot"], "px4-dds");
    assert_eq!(r["success"], true, "{r}");
    assert_eq!(r["landed"], true);
    assert_eq!(r["after_motors_off"]["lifted"], false);
    // Issue 2's bounds: 1 cm, 1°, 5 cm/s.
    let td = &r["touchdown"];
    assert!(f(td, "position_error_m") < 0.01, "{td}");
    assert!(f(td, "attitude_error_deg") < 1.0, "{td}");
    assert!(f(td, "speed_mps") < 0.05, "{td}");
    assert!(r["autopilot_armed_after_s"].is_number());

    // Only the DDS stand-in drove the rotors: the bridge sent ActuatorMotors, the
    // stand-in received and applied them, no failsafe.
    let bridge = &r["counters"]["bridge"];
    let sim = &r["counters"]["sim"];
    assert!(u(bridge, "motors_sent") > 1000, "{bridge}");
    assert!(u(bridge, "offboard_mode_sent") > 10, "{bridge}");
    assert!(u(bridge, "imu_received") > 1000, "{bridge}");
    assert_eq!(u(bridge, "malformed"), 0);
    assert_eq!(u(bridge, "sequence_failed"), 0);
    assert!(u(sim, "standin_motors_received") > 1000, "{sim}");
    assert_eq!(u(sim, "standin_motors_invalid"), 0);
    assert_eq!(u(sim, "standin_failsafes"), 0);
    assert_eq!(u(sim, "failsafe_ticks"), 0);
    assert!(
        sim.get("standin_setpoints_received").is_none(),
        "no MAVLink"
    );
    // The DDS hops are measured (values are reported, not asserted).
    let l = &r["latency_us"];
    for hop in ["motor_command_to_dds_write", "dds_write_to_standin_read"] {
        assert!(
            l[hop]["receive_minus_publish"]["count"].as_u64() > Some(1000),
            "{hop}: {}",
            l[hop]
        );
    }
    assert_eq!(
        l["motor_command_to_udp"]["receive_minus_publish"]["count"],
        0
    );
    assert!(f(&r["timing"]["controller"], "rate_hz") > 400.0);
    assert!(r["timing"]["bridge"]["rate_hz"].is_number());
    assert_eq!(r["failures"].as_array().map(Vec::len), Some(0));
}

#[test]
fn offboard_loss_over_dds_fails_safe_and_the_bridge_does_not_re_engage() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("dds offboard loss", 150);
    let report = report_path("up-test-dds-loss");
    let mut up = Launcher::start(&[
        "--scenario",
        "landing",
        "--autopilot",
        "px4-dds",
        "--restart",
        "none",
        "--duration",
        "4",
        "--set",
        "sim.autopilot_dds.offboard_loss_timeout_s=0.5",
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(up.wait_for("landing started"), "never started");
    let (prefix, pids) = up.run_info();
    let (_, controller) = *pids.iter().find(|(n, _)| n == "controller").unwrap();
    // Into the mission, then the controller freezes: no motor commands, so the
    // bridge stops ActuatorMotors and OffboardControlMode and the stand-in stops
    // hearing the offboard signal.
    std::thread::sleep(Duration::from_millis(1500));
    signal(controller, "-STOP");
    std::thread::sleep(Duration::from_millis(1500));
    // Fresh commands again: the bridge must not take the motors back.
    signal(controller, "-CONT");
    let _ = up.finish();
    assert_clean(&prefix, &pids);
    let r = read_json(&report);
    let _ = std::fs::remove_file(&report);
    assert_eq!(r["autopilot"], "px4-dds");
    let bridge = &r["counters"]["bridge"];
    let sim = &r["counters"]["sim"];
    // The failsafe engaged once (after COM_OF_LOSS_T, by the stamps of the last
    // OffboardControlMode) and stayed.
    assert_eq!(u(sim, "standin_failsafes"), 1, "{sim}");
    assert_eq!(u(sim, "failsafe_events"), 1, "{sim}");
    assert!(u(sim, "failsafe_ticks") > 0, "{sim}");
    // The bridge saw PX4 leave OFFBOARD: engagement over, commands after it withheld,
    // OFFBOARD and arming never requested again.
    assert_eq!(u(bridge, "sequence_failed"), 1, "{bridge}");
    assert_eq!(u(bridge, "takeovers"), 1, "{bridge}");
    assert_eq!(r["ended"], "taken_over");
    assert_eq!(r["success"], false);
    assert_eq!(
        r["bridge_events"][0]["event"], "failed AutopilotLeftOffboard",
        "{}",
        r["bridge_events"]
    );
    assert!(u(bridge, "stale_events") >= 1, "{bridge}");
    assert!(u(bridge, "motors_withheld") > 100, "{bridge}");
    assert!(u(sim, "standin_motors_received") <= u(bridge, "motors_sent"));
    assert_eq!(
        u(sim, "standin_commands_received"),
        u(bridge, "vehicle_commands_sent"),
        "every VehicleCommand belongs to the first engagement: {bridge} {sim}"
    );
    assert!(u(bridge, "vehicle_commands_sent") <= 4, "{bridge}");
}

#[test]
fn operator_kill_over_dds_forces_the_disarm_and_a_reset_does_not_take_the_motors_back() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("dds operator kill", 150);
    let report = report_path("up-test-dds-kill");
    let mut up = Launcher::start_with_stdin(&[
        "--scenario",
        "landing",
        "--autopilot",
        "px4-dds",
        "--restart",
        "none",
        // Without the geometry survey the landing begins after the 1 s hover
        // instead of the survey's 5 s: 6 s leave the kill and the reset the same
        // 5 s that 10 s left with the survey (this test asserts them, not the survey).
        "--duration",
        "6",
        "--set",
        "controller.survey_amplitude_deg=0",
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(up.wait_for("phase land"), "the landing never began");
    up.type_line("kill");
    // The reset once PX4 carried the kill out (one before is ignored: the kill
    // goes on, bridge/tests/dds_sequence.rs).
    assert!(
        up.wait_for("bridge failed Killed { method: ForcedDisarm, acknowledged: true }"),
        "the bridge never reported the kill acknowledged"
    );
    up.type_line("reset");
    let code = up.finish();
    let (prefix, pids) = up.run_info();
    assert_clean(&prefix, &pids);
    let r = read_json(&report);
    let _ = std::fs::remove_file(&report);
    assert_eq!(r["autopilot"], "px4-dds");
    assert_eq!(code, 1, "exit code");
    assert_eq!(r["ended"], "killed");
    assert_eq!(r["success"], false);
    // The launcher read both kill events off the bridge: the kill, then PX4's
    // acknowledgement (or vehicle_status disarmed).
    let events: Vec<&str> = r["bridge_events"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|e| e["event"].as_str())
        .collect();
    assert_eq!(
        events,
        [
            "failed Killed { method: ForcedDisarm, acknowledged: false }",
            "failed Killed { method: ForcedDisarm, acknowledged: true }"
        ]
    );
    let bridge = &r["counters"]["bridge"];
    let sim = &r["counters"]["sim"];
    // The kill: VehicleCommand forced disarm until PX4 disarmed; the stand-in is
    // disarmed at the end.
    assert_eq!(u(bridge, "kills"), 1, "{bridge}");
    assert_eq!(u(bridge, "io_operator_commands"), 2, "{bridge}");
    assert_eq!(u(sim, "standin_terminated"), 0, "{sim}");
    assert!(u(bridge, "kill_commands_sent") >= 1, "{bridge}");
    assert_eq!(u(sim, "standin_armed_at_end"), 0, "{sim}");
    // The reset after it is hands-off: the controller still asks for armed motors,
    // but the bridge never armed again (the stand-in is disarmed at the end, which
    // the old reset, re-running the OFFBOARD/arm sequence, would not leave) and never
    // engaged again.
    assert_eq!(u(bridge, "operator_resets"), 1, "{bridge}");
    assert_eq!(u(bridge, "hands_off_engagements"), 0, "{bridge}");
    assert_eq!(r["bridge_hands_off"], true);
    assert!(u(sim, "standin_commands_received") <= u(bridge, "vehicle_commands_sent"));
    assert_eq!(r["bridge_sequence"], "idle");
}

#[test]
fn dds_config_errors_name_the_key() {
    use incline::config::Config;
    let set = |s: &[&str]| {
        let v: Vec<String> = s.iter().map(|x| x.to_string()).collect();
        Config::load(None, &v)
    };
    let ok = set(&["bridge.autopilot=\"px4-dds\""]).unwrap();
    assert_eq!(
        ok.bridge.autopilot,
        incline_bridge::link::AutopilotProtocol::Px4Dds
    );
    let key = |s: &[&str]| match set(s) {
        Err(incline::config::ConfigError::Key(e)) => e.key,
        other => panic!("{other:?}"),
    };
    assert_eq!(key(&["bridge.autopilot=\"px4-zenoh\""]), "bridge.autopilot");
    assert_eq!(key(&["bridge.dds.domain_id=233"]), "bridge.dds.domain_id");
    assert_eq!(
        key(&["sim.autopilot_dds.offboard_loss_timeout_s=0"]),
        "sim.autopilot_dds.offboard_loss_timeout_s"
    );
    // Both ends of the link must agree (only checked on the DDS path).
    set(&["sim.autopilot_dds.domain_id=7"]).unwrap();
    assert_eq!(
        key(&[
            "bridge.autopilot=\"px4-dds\"",
            "sim.autopilot_dds.domain_id=7"
        ]),
        "sim.autopilot_dds.domain_id"
    );
    assert_eq!(
        key(&[
            "bridge.autopilot=\"px4-dds\"",
            "bridge.dds.px4_release=\"1.15\""
        ]),
        "sim.autopilot_dds.px4_release"
    );
    assert_eq!(
        key(&[
            "bridge.autopilot=\"px4-dds\"",
            "bridge.dds.thrust.thr_mdl_fac=0.3"
        ]),
        "sim.autopilot_dds.thrust"
    );
    // The run's effective config (written by `incline up` for the children) reads back.
    let text = toml::to_string(&ok).unwrap();
    let back = Config::from_table(text.parse::<toml::Table>().unwrap()).unwrap();
    assert_eq!(back, ok);
}
