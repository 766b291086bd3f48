//! Faults during the tethered landing through the real processes (issue 8): kill -9
//! of each process, and a 100 ms SIGSTOP of the controller. The restart policy brings
//! a dead estimator or controller back and the landing completes; the death of the
//! sim or the bridge ends the run with the dead process named. Every test has its own
//! run prefix and a watchdog, checks that nothing is left behind, and asserts only
//! gross timing (detection and recovery bounds far above the measured ones). The
//! process tests run one at a time: the loops are pinned to the two CPUs.

mod common;

use std::sync::Mutex;
use std::time::Duration;

use common::{
    assert_clean, fault_during_landing, fault_during_landing_with, read_json, watchdog, Fault,
    Launcher,
};
use serde_json::Value;

/// One run at a time.
static RUNS: Mutex<()> = Mutex::new(());

fn num(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("key {k} in {v}"))
}

fn counter(r: &Value, process: &str, k: &str) -> u64 {
    r["counters"][process][k]
        .as_u64()
        .unwrap_or_else(|| panic!("counter {process}.{k}"))
}

/// Touchdown within twice the bounds of the fault-free landing test (tests/up.rs).
fn assert_landed_within_twice_the_bounds(r: &Value) {
    assert_eq!(r["landed"], true, "landed");
    assert_eq!(r["after_motors_off"]["lifted"], false);
    let td = &r["touchdown"];
    assert!(num(td, "position_error_m") < 0.04, "{td}");
    assert!(num(td, "attitude_error_deg") < 4.0, "{td}");
    assert!(num(td, "speed_mps") < 0.20, "{td}");
    assert!(num(td, "angular_rate_dps") < 20.0, "{td}");
}

/// The killed incarnation's counters outlived it (issue 18): the report holds one dead
/// incarnation of `victim` whose `key` counted at least `at_least` before the kill
/// (from its crash-surviving page), and the run's total is that plus the last
/// incarnation's (none when it was not restarted). Returns the dead one's count.
fn assert_dead_incarnation_counted(r: &Value, victim: &str, key: &str, at_least: u64) -> u64 {
    let dead = r["counters_dead_incarnations"][victim]
        .as_array()
        .unwrap_or_else(|| {
            panic!(
                "no dead incarnation of {victim}: {}",
                r["counters_dead_incarnations"]
            )
        });
    assert_eq!(dead.len(), 1, "{dead:?}");
    let before = dead[0][key]
        .as_u64()
        .unwrap_or_else(|| panic!("{victim}.{key} in {}", dead[0]));
    assert!(
        before >= at_least,
        "{victim}.{key}: {before} before the kill"
    );
    let last = r["counters"][victim][key].as_u64().unwrap_or(0);
    assert_eq!(
        r["counters_all_incarnations"][victim][key].as_u64(),
        Some(before + last),
        "the total is the dead incarnation's {before} plus the last one's {last}"
    );
    before
}

/// kill -9 of `victim` half a second into the landing phase; returns the report.
fn kill_during_landing(victim: &str, expect_exit: i32) -> (Value, Launcher) {
    kill_during_landing_with(victim, expect_exit, &[])
}

/// As [`kill_during_landing`], with `extra` arguments to `incline up`.
fn kill_during_landing_with(victim: &str, expect_exit: i32, extra: &[&str]) -> (Value, Launcher) {
    let (up, code, prefix, pids, report) =
        fault_during_landing_with(&format!("faults-{victim}"), victim, Fault::Kill, extra);
    let mut all = pids.clone();
    all.extend(up.restarted_pids());
    assert_clean(&prefix, &all);
    assert_eq!(code, expect_exit, "exit code");
    (read_json(&report), up)
}

/// The report's one failure names `victim`, was detected fast, and (restartable) was
/// recovered by one restart.
fn assert_one_failure(r: &Value, victim: &str, restarted: bool) -> (f64, Option<f64>) {
    let f = r["failures"].as_array().expect("failures");
    assert_eq!(f.len(), 1, "{f:?}");
    assert_eq!(f[0]["process"], victim);
    assert!(
        f[0]["what"].as_str().unwrap().contains("SIGKILL"),
        "{}",
        f[0]
    );
    let detected = num(&f[0], "detected_after_ms");
    // Polled every 5 ms: far below this even on a loaded machine.
    assert!(detected < 100.0, "detected after {detected} ms");
    assert!(num(&f[0], "at_s") > 0.0, "during the mission");
    assert_eq!(r["restarts"][victim], u64::from(restarted));
    let recovered = f[0]["recovered_after_ms"].as_f64();
    assert_eq!(recovered.is_some(), restarted);
    if let Some(ms) = recovered {
        assert!(ms < 5000.0, "restarted after {ms} ms");
    }
    (detected, recovered)
}

#[test]
fn killed_controller_is_restarted_replans_and_the_landing_completes() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("kill controller", 150);
    let (r, up) = kill_during_landing("controller", 0);
    let (det, rec) = assert_one_failure(&r, "controller", true);
    println!("controller: detected within {det:.1} ms, restarted after {rec:?} ms");
    assert!(up.seen.iter().any(|l| l.contains("controller restarted")));
    assert_eq!(r["success"], true);
    assert_landed_within_twice_the_bounds(&r);
    // The bridge's watchdog saw the commands go stale and stopped forwarding.
    assert!(counter(&r, "bridge", "stale_events") >= 1);
    // The restarted controller ran the rest of the mission (its own counters).
    assert!(counter(&r, "controller", "commands_published") > 1000);
    assert_eq!(counter(&r, "controller", "hold_commands_published"), 0);
    // The killed one stepped through the hover (≥ 5 s at 500 Hz) before it died.
    let dead = assert_dead_incarnation_counted(&r, "controller", "estimates_stepped", 2000);
    println!("the killed controller had stepped on {dead} estimates");
}

#[test]
fn killed_estimator_is_restarted_and_the_landing_completes() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("kill estimator", 150);
    let (r, _up) = kill_during_landing("estimator", 0);
    let (det, rec) = assert_one_failure(&r, "estimator", true);
    println!("estimator: detected within {det:.1} ms, restarted after {rec:?} ms");
    // The killed one took the warm-up's and the hover's IMU (≥ 6 s at 500 Hz).
    let dead = assert_dead_incarnation_counted(&r, "estimator", "imu_received", 2500);
    println!("the killed estimator had taken {dead} IMU samples");
    assert_eq!(r["success"], true);
    assert_landed_within_twice_the_bounds(&r);
    // What the controller saw of the outage, printed, not asserted: a nominal run on
    // this machine already counts a few reused estimates and stale ticks (measured: 2
    // and 3 under load), and a restart in 15 ms gave 3 reused, 0 stale, so these
    // counts do not tell a restart from jitter. The restart itself is asserted above
    // (one failure, detected, recovered, the dead incarnation's counters).
    println!(
        "controller during the outage: stale ticks {}, reused estimates {}, deadlines expired {}",
        counter(&r, "controller", "stale_ticks"),
        counter(&r, "controller", "reused_estimates"),
        counter(&r, "controller", "deadlines_expired")
    );
}

#[test]
fn killed_sim_ends_the_run_and_is_named() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("kill sim", 120);
    // Without the geometry survey the landing (and the kill) begins after the 1 s
    // hover instead of the survey's 5 s: nothing here counts the hover.
    let (r, up) =
        kill_during_landing_with("sim", 1, &["--set", "controller.survey_amplitude_deg=0"]);
    assert_one_failure(&r, "sim", false);
    assert_eq!(r["ended"], "failed");
    assert_eq!(r["success"], false);
    assert!(up
        .seen
        .iter()
        .any(|l| l.contains("failure: sim was killed")));
}

#[test]
fn killed_bridge_ends_the_run_and_is_named() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("kill bridge", 120);
    let (r, up) = kill_during_landing("bridge", 1);
    assert_one_failure(&r, "bridge", false);
    assert_eq!(r["ended"], "failed");
    // It wrote no timing file; its page kept what it forwarded (the hover at 500 Hz).
    assert!(r["counters"].get("bridge").is_none(), "{}", r["counters"]);
    let dead = assert_dead_incarnation_counted(&r, "bridge", "setpoints_sent", 2000);
    println!("the killed bridge had sent {dead} setpoints");
    assert!(up
        .seen
        .iter()
        .any(|l| l.contains("failure: bridge was killed")));
}

#[test]
fn controller_stopped_for_100_ms_is_detected_and_the_landing_completes() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("sigstop controller", 150);
    let (_up, code, prefix, pids, report) = fault_during_landing(
        "faults-sigstop",
        "controller",
        Fault::Stop(Duration::from_millis(100)),
    );
    assert_clean(&prefix, &pids);
    let r = read_json(&report);
    assert_eq!(code, 0, "exit code");
    // Detected: the bridge's watchdog stopped forwarding the stale commands.
    assert!(
        counter(&r, "bridge", "stale_events") >= 1,
        "{}",
        r["counters"]["bridge"]
    );
    // Not a death: nothing to restart.
    assert_eq!(r["failures"].as_array().map(Vec::len), Some(0));
    assert_eq!(r["restarts"]["controller"], 0);
    assert_landed_within_twice_the_bounds(&r);
    println!(
        "sigstop: bridge stale events {}, stand-in failsafes {}",
        counter(&r, "bridge", "stale_events"),
        counter(&r, "sim", "standin_failsafes")
    );
}
