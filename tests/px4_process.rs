//! PX4's rules through the real processes (issue 14, issue 18): `incline up` with
//! the sim's PX4 1.13 stand-in, the bridge process and the operator's stdin. Every
//! run is on its own free ports (`--instance`), has a watchdog, and asserts on the
//! counters of the report (the stand-in's in the sim's summary, the bridge's), never
//! on wall-clock timing. One run at a time: the loops are pinned to the two CPUs.

mod common;

use std::sync::Mutex;

use common::{
    assert_clean, assert_touchdown_within_issue_2_bounds, bridge_events as events, counter,
    operator_log, phase_names, read_json, report_path, watchdog, Launcher,
};
use incline_bridge::codec::Px4Mode;
use serde_json::Value;

/// One run at a time.
static RUNS: Mutex<()> = Mutex::new(());

/// Runs `incline up` on instance `name` with `args`, typing each (after-line, text)
/// pair once a line containing `after-line` appeared (`None`: at once); returns (exit
/// code, report, launcher).
fn run_typing(
    name: &str,
    args: &[&str],
    typing: &[(Option<&str>, &str)],
) -> (i32, Value, Launcher) {
    let report = report_path(name);
    let mut all = vec![
        "--instance",
        name,
        "--scenario",
        "landing",
        "--report",
        report.to_str().unwrap(),
    ];
    all.extend_from_slice(args);
    let mut up = Launcher::start_with_stdin(&all);
    for (after, text) in typing {
        if let Some(after) = after {
            assert!(up.wait_for(after), "never saw {after:?}");
        }
        up.type_line(text);
    }
    let code = up.finish();
    let (prefix, pids) = up.run_info();
    assert_clean(&prefix, &pids);
    (code, read_json(&report), up)
}

#[test]
fn operator_kill_mid_landing_forces_the_disarm_and_the_run_ends_killed() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _dog = watchdog("operator kill", 150);
    let (code, r, up) = run_typing(
        "opkill",
        &["--duration", "4"],
        &[(Some("phase land"), "arm please"), (None, "kill")],
    );
    // Not a success, not an interruption: exit 1 (docs/design.md §6).
    assert_eq!(code, 1, "exit code");
    assert_eq!(r["ended"], "killed");
    assert_eq!(r["success"], false);
    // The unknown line was reported and ignored, the kill published.
    assert_eq!(
        operator_log(&r),
        vec![
            ("arm please".to_string(), "ignored".to_string()),
            ("kill".to_string(), "published".to_string())
        ]
    );
    assert!(up.seen.iter().any(|l| l.contains("unknown command")));
    // The bridge took it once and sent the forced disarm (the default kill method)
    // until PX4 acknowledged it; the stand-in is disarmed.
    assert_eq!(counter(&r, "bridge", "kills"), 1);
    assert_eq!(counter(&r, "bridge", "io_operator_commands"), 1);
    assert!(counter(&r, "bridge", "kill_commands_sent") >= 1);
    assert_eq!(
        r["bridge_sequence"],
        "failed: Killed { method: ForcedDisarm, acknowledged: true }"
    );
    assert_eq!(counter(&r, "sim", "standin_armed_at_end"), 0);
    assert_eq!(counter(&r, "sim", "standin_terminated"), 0);
    assert!(events(&r)
        .iter()
        .any(|e| e == "failed Killed { method: ForcedDisarm, acknowledged: true }"));
}

#[test]
fn pilot_takeover_mid_landing_stops_the_bridge_and_a_reset_does_not_hand_the_motors_back() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _dog = watchdog("pilot takeover", 150);
    let (code, r, up) = run_typing(
        "takeover",
        &["--duration", "5", "--set", "sim.pilot_takeover_at_s=2.0"],
        &[(Some("bridge failed AutopilotLeftOffboard"), "reset")],
    );
    assert_eq!(code, 1, "exit code");
    assert_eq!(r["ended"], "taken_over");
    assert_eq!(r["success"], false);
    assert!(up
        .seen
        .iter()
        .any(|l| l.contains("the autopilot took the motors")));
    assert_eq!(counter(&r, "sim", "standin_pilot_mode_switches"), 1);
    assert_eq!(counter(&r, "bridge", "takeovers"), 1);
    assert_eq!(
        events(&r).first().map(String::as_str),
        Some("failed AutopilotLeftOffboard")
    );
    // The bridge stopped within one period of learning it: after the stand-in's
    // heartbeat reported POSCTL, at most the setpoint of the period in which it
    // arrived plus one already in flight reached the stand-in.
    let after = counter(&r, "sim", "standin_setpoints_after_pilot_reported");
    println!("setpoints the stand-in received after it reported POSCTL: {after}");
    assert!(
        after <= 2,
        "{after} setpoints after the takeover was reported"
    );
    // Never an arm or OFFBOARD request after the switch, also not after the reset.
    assert_eq!(counter(&r, "sim", "standin_arm_requests_after_pilot"), 0);
    assert_eq!(
        counter(&r, "sim", "standin_offboard_requests_after_pilot"),
        0
    );
    // The stand-in stayed in the pilot's mode.
    assert_eq!(
        counter(&r, "sim", "standin_mode_at_end"),
        u64::from(Px4Mode::Posctl.custom_mode())
    );
    // The reset was accepted and logged; the bridge is hands-off and never engaged
    // again (the autopilot was not armed in OFFBOARD again).
    assert_eq!(
        operator_log(&r),
        vec![("reset".to_string(), "published".to_string())]
    );
    assert_eq!(counter(&r, "bridge", "operator_resets"), 1);
    assert_eq!(r["bridge_hands_off"], true);
    assert_eq!(counter(&r, "bridge", "hands_off_engagements"), 0);
    assert_eq!(r["bridge_sequence"], "idle");
}

#[test]
fn operator_abort_mid_landing_flies_the_mission_abort_and_the_bridge_keeps_streaming() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _dog = watchdog("operator abort", 150);
    let (code, r, _up) = run_typing(
        "opabort",
        &["--duration", "4"],
        &[(Some("phase land"), "abort")],
    );
    assert_eq!(code, 1, "exit code");
    assert_eq!(r["abort_reason"], "operator abort");
    assert_eq!(counter(&r, "controller", "operator_aborts"), 1);
    let phases = phase_names(&r);
    assert!(phases.iter().any(|p| p == "abort"), "{phases:?}");
    // The abort is the controller's: the bridge counted it as not its own and still
    // streams (the abort is flown on the motors), the stand-in is still armed.
    assert_eq!(counter(&r, "bridge", "io_operator_commands_not_ours"), 1);
    assert_eq!(counter(&r, "bridge", "kills"), 0);
    assert_eq!(r["bridge_sequence"], "active (armed, OFFBOARD)");
    assert_eq!(counter(&r, "sim", "standin_armed_at_end"), 1);
}

#[test]
fn killed_bridge_is_restarted_and_resumes_hands_off_and_the_landing_completes() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _dog = watchdog("restart bridge", 150);
    let report = report_path("restart-bridge");
    let mut up = Launcher::start(&[
        "--instance",
        "restartbridge",
        "--scenario",
        "landing",
        "--restart",
        "estimator,controller,bridge",
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(up.wait_for("phase land"), "the landing never began");
    let (prefix, pids) = up.run_info();
    std::thread::sleep(std::time::Duration::from_millis(500));
    let (_, pid) = pids.iter().find(|(n, _)| n == "bridge").unwrap();
    common::signal(*pid, "-KILL");
    let code = up.finish();
    let mut all = pids.clone();
    all.extend(up.restarted_pids());
    assert_clean(&prefix, &all);
    let r = read_json(&report);
    assert_eq!(code, 0, "exit code");
    assert_eq!(r["success"], true);
    assert_eq!(r["restarts"]["bridge"], 1);
    let f = r["failures"].as_array().unwrap();
    assert_eq!(f.len(), 1, "{f:?}");
    assert_eq!(f[0]["process"], "bridge");
    assert!(f[0]["recovered_after_ms"].is_number());
    // The landing completed within issue 2's bounds.
    assert_touchdown_within_issue_2_bounds(&r["touchdown"]);
    // The stand-in's longest setpoint gap (the outage): printed against the 100 ms
    // goal; the assertion is only that PX4 never entered its offboard-loss failsafe.
    let gap_ms = counter(&r, "sim", "standin_max_setpoint_gap_us") as f64 * 1e-3;
    println!(
        "bridge restart: stand-in setpoint gap {gap_ms:.1} ms (goal <= 100 ms; COM_OF_LOSS_T 1000 ms), restart ready {} ms after detection",
        f[0]["recovered_after_ms"]
    );
    assert_eq!(counter(&r, "sim", "standin_failsafes"), 0);
    assert!(gap_ms < 1000.0, "{gap_ms} ms");
    // The new bridge (its counters are the report's) asked for a heartbeat, resumed
    // hands-off, and never requested a mode nor armed.
    assert!(counter(&r, "bridge", "heartbeat_requests_sent") >= 1);
    assert!(counter(&r, "sim", "standin_heartbeat_requests") >= 1);
    assert_eq!(counter(&r, "bridge", "hands_off_engagements"), 1);
    assert_eq!(counter(&r, "bridge", "offboard_requests_sent"), 0);
    assert_eq!(counter(&r, "bridge", "arm_requests_sent"), 0);
    assert_eq!(r["bridge_hands_off"], true);
    assert!(events(&r).iter().any(|e| e == "engaged hands-off"));
}
