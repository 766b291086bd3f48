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

/// For the runs cut short in the landing by the operator: without the geometry
/// survey the landing begins after the 1 s hover instead of the survey's 5 s, so
/// `--duration 6` leaves the same 5 s after the operator's line as `--duration 10`
/// did with the survey. These tests assert the operator's commands, not the survey.
const NO_SURVEY: &str = "controller.survey_amplitude_deg=0";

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
        &["--duration", "6", "--set", NO_SURVEY],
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
fn pilot_takeover_is_seen_within_one_heartbeat_poll_through_the_processes() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _dog = watchdog("pilot takeover, polled heartbeat", 150);
    let (code, r, _up) = run_typing(
        "takeoverpoll",
        &[
            "--duration",
            "5",
            "--set",
            "sim.pilot_takeover_at_s=2.0",
            "--set",
            "bridge.heartbeat_poll_hz=50",
        ],
        &[],
    );
    assert_eq!(code, 1, "exit code");
    assert_eq!(r["ended"], "taken_over");
    assert_eq!(counter(&r, "bridge", "takeovers"), 1);
    assert!(counter(&r, "bridge", "heartbeat_polls_sent") > 0);
    // Stopped within one period of the first heartbeat that showed the switch.
    let after = counter(&r, "sim", "standin_setpoints_after_pilot_reported");
    assert!(
        after <= 2,
        "{after} setpoints after the takeover was reported"
    );
    assert_eq!(counter(&r, "sim", "standin_arm_requests_after_pilot"), 0);
    assert_eq!(
        counter(&r, "sim", "standin_offboard_requests_after_pilot"),
        0
    );
    println!(
        "heartbeat poll 50 Hz through the processes: switch -> first heartbeat showing it {} us, switch -> last setpoint received {} us, {after} setpoints after that heartbeat",
        counter(&r, "sim", "standin_pilot_switch_to_reported_us"),
        counter(&r, "sim", "standin_pilot_switch_to_last_setpoint_us")
    );
}

#[test]
fn operator_abort_mid_landing_flies_the_mission_abort_and_the_bridge_keeps_streaming() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _dog = watchdog("operator abort", 150);
    let (code, r, _up) = run_typing(
        "opabort",
        &["--duration", "6", "--set", NO_SURVEY],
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

/// `python3 tests/pymavlink/flood.py HOST PORT COUNT RATE` (pymavlink builds the
/// frames), started and ready to send on a line on its stdin.
struct Flood {
    child: std::process::Child,
    out: std::io::BufReader<std::process::ChildStdout>,
    source: String,
}

impl Flood {
    fn start(port: u16, count: u64, rate_hz: u64) -> Flood {
        use std::io::BufRead;
        use std::process::{Command, Stdio};
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/pymavlink/flood.py");
        let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
        let mut child = Command::new(&python)
            .args([script, "127.0.0.1", &port.to_string(), &count.to_string()])
            .arg(rate_hz.to_string())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("run python3 (pymavlink: python3 scripts/python_deps.py installs it)");
        let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        out.read_line(&mut line).unwrap();
        let ready: Value = serde_json::from_str(&line).unwrap_or_else(|e| {
            panic!("flood.py did not start ({e}): {line:?}; is pymavlink installed? python3 scripts/python_deps.py")
        });
        let source = ready["source"].as_str().unwrap().to_string();
        Flood { child, out, source }
    }

    /// Sends the flood; its summary once it is sent.
    fn send(mut self) -> Value {
        use std::io::{BufRead, Write};
        let stdin = self.child.stdin.as_mut().unwrap();
        writeln!(stdin, "go").and_then(|_| stdin.flush()).unwrap();
        let mut line = String::new();
        self.out.read_line(&mut line).unwrap();
        assert!(self.child.wait().unwrap().success(), "flood.py failed");
        serde_json::from_str(&line).unwrap_or_else(|e| panic!("flood summary {line:?}: {e}"))
    }
}

#[test]
fn udpin_bridge_locked_to_px4_ignores_a_spoofed_and_garbage_flood_from_another_source_during_the_landing(
) {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _dog = watchdog("spoof flood", 150);
    let report = report_path("spoof-flood");
    // The reversed set-up: the bridge listens (udpin), the stand-in sends to it (as
    // PX4 does to its MAV_x_REMOTE_PORT); --instance moves both to a free port.
    let mut up = Launcher::start(&[
        "--instance",
        "spoofflood",
        "--scenario",
        "landing",
        "--set",
        "bridge.autopilot_url=udpin:127.0.0.1:14591",
        "--set",
        "sim.autopilot_url=udpout:127.0.0.1:14591",
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(up.wait_for("incline up: instance spoofflood:"));
    let moved = up.seen.last().unwrap().clone();
    let bridge_url = moved
        .split(", ")
        .find_map(|c| c.split_once("bridge.autopilot_url: udpin:127.0.0.1:14591 -> "))
        .map(|(_, new)| new.to_string())
        .unwrap_or_else(|| panic!("--instance did not move the bridge's udpin port: {moved}"));
    let port: u16 = bridge_url.rsplit_once(':').unwrap().1.parse().unwrap();
    assert_ne!(port, 14591);
    assert!(
        moved.contains(&format!(
            "sim.autopilot_url: udpout:127.0.0.1:14591 -> udpout:127.0.0.1:{port}"
        )),
        "{moved}"
    );
    let flood = Flood::start(port, 110_000, 25_000);
    let flood_source = flood.source.clone();
    assert!(up.wait_for("phase land"), "the landing never began");
    let sent = flood.send();
    println!("flood: {sent}");
    let code = up.finish();
    let (prefix, pids) = up.run_info();
    assert_clean(&prefix, &pids);
    let r = read_json(&report);

    // The landing completed within issue 2's bounds.
    assert_eq!(code, 0, "exit code");
    assert_eq!(r["success"], true);
    assert_touchdown_within_issue_2_bounds(&r["touchdown"]);

    // The flood: >= 100 000 datagrams, a third of them HEARTBEATs with the
    // autopilot's ids saying disarmed or not OFFBOARD.
    let total = sent["total"].as_u64().unwrap();
    let kind = |k: &str| sent["sent"][k].as_u64().unwrap();
    assert!(total >= 100_000, "{sent}");
    assert!(
        sent["autopilot_heartbeats"].as_u64().unwrap() >= 30_000,
        "{sent}"
    );
    assert_eq!(sent["send_errors"], 0, "{sent}");

    // Counted by kind: every datagram that reached the bridge's socket (the kernel
    // dropped the rest when its buffer was full, /proc/net/udp).
    let b = |k: &str| counter(&r, "bridge", k);
    let foreign = b("foreign_source_datagrams");
    let drops = sent["kernel_drops"].as_u64();
    println!(
        "bridge counted {foreign} foreign-source datagrams of {total} sent (kernel drops {drops:?}): spoofed {}, other ids {}, malformed {}, spoofed heartbeats {}",
        b("foreign_source_spoofed"),
        b("foreign_source_other_ids"),
        b("foreign_source_malformed"),
        b("foreign_source_autopilot_heartbeats")
    );
    assert!(foreign <= total);
    if let Some(d) = drops {
        assert!(
            foreign + d >= total,
            "{foreign} counted + {d} dropped < {total} sent"
        );
    }
    assert_eq!(
        b("foreign_source_spoofed") + b("foreign_source_other_ids") + b("foreign_source_malformed"),
        foreign
    );
    assert!(b("foreign_source_spoofed") <= kind("spoofed"));
    assert!(b("foreign_source_other_ids") <= kind("other_ids"));
    assert!(b("foreign_source_malformed") <= kind("malformed"));
    if drops == Some(0) {
        assert_eq!(b("foreign_source_spoofed"), kind("spoofed"));
        assert_eq!(b("foreign_source_other_ids"), kind("other_ids"));
        assert_eq!(b("foreign_source_malformed"), kind("malformed"));
        assert_eq!(
            b("foreign_source_autopilot_heartbeats"),
            sent["autopilot_heartbeats"].as_u64().unwrap()
        );
    }

    // No state change: the peer stayed the stand-in, nothing foreign reached the
    // decoder of the link (no wrong ids, no malformed, no IMU or datagram beyond what
    // the stand-in sent), the bridge never saw a takeover and never failed.
    assert_eq!(b("takeovers"), 0);
    assert_eq!(b("link_lost_events"), 0);
    assert!(events(&r).is_empty(), "{:?}", events(&r));
    assert_eq!(b("wrong_system_frames"), 0);
    assert_eq!(b("wrong_component_frames"), 0);
    assert_eq!(b("decode_malformed"), 0);
    let s = |k: &str| counter(&r, "sim", k);
    assert!(b("io_datagrams_received") <= s("standin_frames_sent"));
    assert!(b("imu_received") <= s("standin_imu_sent"));
    assert_eq!(b("offboard_requests_sent"), s("standin_offboard_requests"));
    assert_eq!(b("arm_requests_sent"), s("standin_arm_requests"));
    assert_eq!(s("standin_failsafes"), 0);
    let peer = r["bridge_peer"].as_str().expect("bridge_peer");
    assert!(peer.starts_with("127.0.0.1:"), "{peer}");
    assert_ne!(peer, flood_source);
}

#[test]
fn px4_disarm_denied_until_landed_reaches_the_report_and_the_recording_as_statustext() {
    // PX4 1.13 refuses the bridge's first (non-forced) disarms at the cut with
    // "Disarming denied! Not landed" until its land detector's maybe-landed holds:
    // each STATUSTEXT is published by the bridge on shared memory, recorded on
    // /autopilot/statustext and listed in the report.
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _dog = watchdog("statustext", 150);
    let mcap_path = report_path("statustext").with_extension("mcap");
    let (code, r, up) = run_typing(
        "statustext",
        &["--record", mcap_path.to_str().unwrap()],
        &[],
    );
    assert_eq!(code, 0, "exit code");
    assert_eq!(r["success"], true);
    let st = &r["autopilot_statustext"];
    let texts: Vec<(String, String)> = st["texts"]
        .as_array()
        .expect("autopilot_statustext.texts")
        .iter()
        .map(|t| {
            (
                t["severity"].as_str().unwrap().to_string(),
                t["text"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    println!("autopilot STATUSTEXT: {st}");
    let denied = (
        "critical".to_string(),
        "Disarming denied! Not landed".to_string(),
    );
    assert!(texts.contains(&denied), "{texts:?}");
    // The land detector's own view: thrust above its threshold after arming.
    assert!(
        texts.contains(&("info".to_string(), "Takeoff detected".to_string())),
        "{texts:?}"
    );
    // The texts the stand-in sent (some may go before the bridge is heard, or after
    // it stopped) were received, counted per severity and published; none was cut
    // from the list (a landing sends a handful).
    let received = st["received"].as_u64().unwrap();
    assert!(received <= counter(&r, "sim", "standin_statustexts_sent"));
    assert_eq!(received, texts.len() as u64);
    assert_eq!(st["not_listed"], 0);
    assert_eq!(st["published"].as_u64().unwrap(), received);
    let by_severity: u64 = st["by_severity"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(by_severity, received);
    assert!(up.seen.iter().any(|l| l.contains("autopilot STATUSTEXT:")));
    // The recording holds each one, in order, with the report's texts.
    let bytes = std::fs::read(&mcap_path).unwrap();
    let recorded: Vec<(String, String)> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic == "/autopilot/statustext")
        .map(|m| {
            assert_eq!(
                m.channel.schema.as_ref().unwrap().name,
                "incline::AutopilotText/v1"
            );
            let v: Value = serde_json::from_slice(&m.data).unwrap();
            (
                v["severity_name"].as_str().unwrap().to_string(),
                v["text"].as_str().unwrap().to_string(),
            )
        })
        .collect();
    assert_eq!(recorded, texts);
    let topic = &r["recording"]["topics"]["/autopilot/statustext"];
    assert_eq!(topic["written"].as_u64().unwrap(), received);
    assert_eq!(topic["missed"], 0);
    let _ = std::fs::remove_file(&mcap_path);
}
