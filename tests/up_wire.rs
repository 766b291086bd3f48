//! `incline up --plant wire` (issue 13): the launcher starts `incline emulate` as its
//! child and flies the fly launch path against it over the wire protocols (HIGHRES_IMU
//! from the PX4 stand-in over UDP, NatNet poses); `--plant shm` (the default) is the
//! sim over shared memory. The touchdown is the emulator's, judged from the true
//! plant, within issue 2's bounds. Every run takes free ports (`--instance`).

mod common;

use common::{
    assert_clean, assert_touchdown_within_issue_2_bounds, cpu_alone, read_json, report_path,
    signal, watchdog, Launcher,
};
use serde_json::Value;

/// The run prefix and pids from the fly path's run line (`incline fly: run PREFIX:
/// emulator pid N, mocap pid N, ...`).
fn wire_run_info(up: &Launcher) -> (String, Vec<(String, u32)>) {
    let line = up
        .seen
        .iter()
        .find_map(|l| l.strip_prefix("incline fly: run "))
        .expect("run line");
    let (prefix, procs) = line.split_once(": ").unwrap();
    let pids = procs
        .split(", ")
        .map(|p| {
            let w: Vec<&str> = p.split_whitespace().collect();
            (w[0].to_string(), w[2].parse().unwrap())
        })
        .collect();
    (prefix.to_string(), pids)
}

/// The controller's pid (`incline fly: controller pid N`).
fn controller_pid(up: &Launcher) -> (String, u32) {
    let pid = up
        .seen
        .iter()
        .find_map(|l| l.strip_prefix("incline fly: controller pid "))
        .expect("controller pid line")
        .trim()
        .parse()
        .unwrap();
    ("controller".into(), pid)
}

fn p50_p99(r: &Value) -> (f64, f64, u64) {
    let l = &r["latency_us"]["imu_to_motor_frame"];
    (
        l["p50"].as_f64().expect("imu_to_motor_frame.p50"),
        l["p99"].as_f64().expect("imu_to_motor_frame.p99"),
        l["count"].as_u64().expect("imu_to_motor_frame.count"),
    )
}

#[test]
fn a_wire_landing_touches_down_within_issue_2_bounds_beside_the_shm_floor() {
    let _alone = cpu_alone();
    let _watchdog = watchdog("up --plant wire / shm landing", 150);

    let wire_report = report_path("up-wire-landing");
    let mut up = Launcher::start(&[
        "--plant",
        "wire",
        "--scenario",
        "landing",
        "--report",
        wire_report.to_str().unwrap(),
    ]);
    assert!(up.wait_for("incline fly: run "), "no run line");
    let code = up.finish();
    assert_eq!(code, 0, "incline up --plant wire failed");
    let (prefix, mut pids) = wire_run_info(&up);
    assert_eq!(pids[0].0, "emulator", "{pids:?}");
    pids.push(controller_pid(&up));
    assert_clean(&prefix, &pids);
    let w = read_json(&wire_report);
    assert_eq!(w["plant"], "wire");
    assert_eq!(w["success"], true, "{}", w["wire"]);
    assert_eq!(w["landed"], true);
    assert_touchdown_within_issue_2_bounds(&w["touchdown"]);
    assert_eq!(w["wire"]["fly_success"], true);
    assert_eq!(w["wire"]["plant_verdict"], true);
    assert_eq!(w["wire"]["emulator_report"], true);
    // The phases are the emulator's (inferred from the rotors and the contact), the
    // controller's are kept beside them.
    let names = |v: &Value| -> Vec<String> {
        v.as_array()
            .expect("phases")
            .iter()
            .map(|p| p["name"].as_str().unwrap().to_string())
            .collect()
    };
    assert!(names(&w["phases"]).contains(&"motors_off".to_string()));
    assert!(names(&w["wire"]["controller_phases"]).contains(&"settle".to_string()));
    // Over the wire: the stand-in's HIGHRES_IMU at the bridge's 500 Hz, NatNet at 120 Hz,
    // and no sim in the run.
    assert_eq!(w["counters"]["emulator"]["standin_imu_interval_us"], 2000);
    assert!(w["wire"]["natnet"]["frames_sent"].as_u64() > Some(500));
    assert!(w["counters"].get("sim").is_none());
    // The stand-in's pack sags under the rotors and reports it (SYS_STATUS 5 Hz); the
    // bridge scales every armed setpoint for the last voltage, none without one.
    let bridge = &w["counters"]["bridge"];
    assert!(bridge["voltage_reports"].as_u64() > Some(50), "{bridge}");
    assert_eq!(bridge["voltage_rejected"], 0, "{bridge}");
    assert!(
        bridge["compensated_setpoints"].as_u64() > Some(5000),
        "{bridge}"
    );
    assert_eq!(bridge["uncompensated_stale_voltage"], 0, "{bridge}");
    let (wp50, wp99, wn) = p50_p99(&w);
    assert!(wn > 1000, "imu_to_motor_frame: {wn} samples");

    let shm_report = report_path("up-shm-landing");
    let mut up = Launcher::start(&[
        "--plant",
        "shm",
        "--scenario",
        "landing",
        "--report",
        shm_report.to_str().unwrap(),
    ]);
    assert!(up.wait_for("incline up: run "), "no run line");
    assert_eq!(up.finish(), 0, "incline up (shm) failed");
    let s = read_json(&shm_report);
    assert_eq!(s["plant"], "shm");
    assert_eq!(s["landed"], true);
    assert!(s["wire"].is_null());
    let (sp50, sp99, sn) = p50_p99(&s);
    assert!(sn > 1000, "imu_to_motor_frame: {sn} samples");

    println!("IMU sample → motor frame sent (µs)     p50      p99  samples");
    println!("  --plant wire                  {wp50:>9.1} {wp99:>8.1} {wn:>8}");
    println!("  --plant shm                   {sp50:>9.1} {sp99:>8.1} {sn:>8}");
    let td = &w["touchdown"];
    println!(
        "wire touchdown: {:.2} mm, {:.3} deg, {:.1} mm/s",
        td["position_error_m"].as_f64().unwrap() * 1e3,
        td["attitude_error_deg"].as_f64().unwrap(),
        td["speed_mps"].as_f64().unwrap() * 1e3
    );
}

#[test]
fn ctrl_c_flies_the_abort_then_ends_the_emulator_and_the_stack() {
    let _alone = cpu_alone();
    let _watchdog = watchdog("up --plant wire ctrl-c", 90);
    let report = report_path("up-wire-int");
    let mut up = Launcher::start(&[
        "--plant",
        "wire",
        "--scenario",
        "landing",
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(up.wait_for("incline fly: landing started"), "no start");
    std::thread::sleep(std::time::Duration::from_secs(1));
    signal(up.pid(), "-INT");
    let code = up.finish();
    assert_eq!(code, 130, "interrupted run's exit code");
    let (prefix, mut pids) = wire_run_info(&up);
    pids.push(controller_pid(&up));
    assert_clean(&prefix, &pids);
    let r = read_json(&report);
    assert_eq!(r["plant"], "wire");
    assert_eq!(r["ended"], "interrupted");
    assert_eq!(r["success"], false);
    assert_eq!(
        r["interrupt"]["safe_state_reached"], true,
        "{}",
        r["interrupt"]
    );
    assert_eq!(r["interrupt"]["final_phase"], "abort");
    // The emulator ran until the stack stopped it, and said so.
    assert_eq!(r["wire"]["emulator_ended"], "interrupted");
    assert!(
        r["failures"].as_array().unwrap().is_empty(),
        "{}",
        r["failures"]
    );
}

#[test]
fn options_without_meaning_on_the_wire_exit_2_naming_the_option() {
    // With `--plant wire` and without `--plant` (wire is up's default): refused the
    // same way, pointing at `--plant shm`.
    for plant in [&["--plant", "wire"][..], &[][..]] {
        for (args, needle) in [
            (&["--motor-path", "shm"][..], "--motor-path shm"),
            (&["--autopilot", "px4-dds"][..], "--autopilot px4-dds"),
        ] {
            let out = std::process::Command::new(env!("CARGO_BIN_EXE_incline"))
                .arg("up")
                .args(plant)
                .args(args)
                .output()
                .unwrap();
            assert_eq!(out.status.code(), Some(2), "{plant:?} {args:?}");
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(
                err.contains(needle) && err.contains("--plant shm"),
                "{plant:?} {args:?}: {err}"
            );
            assert!(out.stdout.is_empty(), "nothing started: {plant:?} {args:?}");
        }
    }
}

#[test]
fn a_wire_takeoff_lifts_off_by_the_truth_into_the_controllers_tethered_hover() {
    let _alone = cpu_alone();
    let _watchdog = watchdog("up --plant wire takeoff", 90);
    let report = report_path("up-wire-takeoff");
    let mut up = Launcher::start(&[
        "--plant",
        "wire",
        "--scenario",
        "takeoff",
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(up.wait_for("incline fly: run "), "no run line");
    assert_eq!(
        up.finish(),
        0,
        "incline up --plant wire --scenario takeoff failed"
    );
    let r = read_json(&report);
    assert_eq!(r["plant"], "wire");
    assert_eq!(r["success"], true, "{}", r["wire"]);
    assert_eq!(r["wire"]["plant_verdict"], true);
    let tk = &r["takeoff"];
    assert!(common::number(tk, "liftoff_time_s") > 0.0, "{tk}");
    // The emulator cannot see the hover phase; the controller's phases have it.
    assert_eq!(tk["hovering"], false, "{tk}");
    let ctl: Vec<&str> = r["wire"]["controller_phases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["name"].as_str().unwrap())
        .collect();
    assert!(ctl.contains(&"tethered_hover"), "{ctl:?}");
    println!("wire takeoff, the true plant at the last setpoint: {tk}");
}
