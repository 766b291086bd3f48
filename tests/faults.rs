//! Faults during the tethered landing through the real processes (issue 8): kill -9
//! of each process, and a 100 ms SIGSTOP of the controller. The restart policy brings
//! a dead estimator or controller back and the landing completes; the death of the
//! sim or the bridge ends the run with the dead process named. Every test has its own
//! run prefix and a watchdog, checks that nothing is left behind, and asserts only
//! gross timing (detection and recovery bounds far above the measured ones). The
//! process tests run one at a time: the loops are pinned to the two CPUs.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::Duration;

use incline_runtime::ipc::{leftover_files, unique_prefix};
use serde_json::Value;

/// One run at a time.
static RUNS: Mutex<()> = Mutex::new(());

fn watchdog(name: &'static str, secs: u64) {
    std::thread::spawn(move || {
        std::thread::sleep(Duration::from_secs(secs));
        eprintln!("watchdog: {name} still running after {secs} s, aborting");
        std::process::abort();
    });
}

fn report_path(tag: &str) -> PathBuf {
    std::env::temp_dir().join(format!("{}.json", unique_prefix(&format!("faults-{tag}"))))
}

/// A launcher whose stdout is read line by line; killed when dropped.
struct Launcher {
    child: Child,
    out: BufReader<std::process::ChildStdout>,
    seen: Vec<String>,
}

impl Launcher {
    fn start(report: &Path) -> Launcher {
        let mut child = Command::new(env!("CARGO_BIN_EXE_incline"))
            .args(["up", "--scenario", "landing", "--report"])
            .arg(report)
            .env_remove("INCLINE_UP_RESTART")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start incline up");
        let out = BufReader::new(child.stdout.take().unwrap());
        Launcher {
            child,
            out,
            seen: Vec::new(),
        }
    }

    /// Reads until a line containing `needle`; false at the end of the output.
    fn wait_for(&mut self, needle: &str) -> bool {
        let mut line = String::new();
        loop {
            line.clear();
            match self.out.read_line(&mut line) {
                Ok(0) | Err(_) => return false,
                Ok(_) => {
                    print!("{line}");
                    self.seen.push(line.trim_end().to_string());
                    if line.contains(needle) {
                        return true;
                    }
                }
            }
        }
    }

    /// The run prefix and the process ids from the launcher's first line.
    fn run_info(&self) -> (String, Vec<(String, u32)>) {
        let line = self
            .seen
            .iter()
            .find(|l| l.starts_with("incline up: run "))
            .expect("run line");
        let rest = line.trim_start_matches("incline up: run ");
        let (prefix, procs) = rest.split_once(": ").unwrap();
        let pids = procs
            .split(", ")
            .map(|p| {
                let w: Vec<&str> = p.split_whitespace().collect();
                (w[0].to_string(), w[2].parse().unwrap())
            })
            .collect();
        (prefix.to_string(), pids)
    }

    /// Pids of restarted processes ("incline up: restarting NAME (pid N)").
    fn restarted_pids(&self) -> Vec<(String, u32)> {
        self.seen
            .iter()
            .filter_map(|l| l.strip_prefix("incline up: restarting "))
            .filter_map(|r| {
                let (name, rest) = r.split_once(" (pid ")?;
                Some((name.to_string(), rest.trim_end_matches(')').parse().ok()?))
            })
            .collect()
    }

    fn finish(&mut self) -> i32 {
        while self.wait_for("\u{0}") {}
        self.child.wait().unwrap().code().unwrap_or(-1)
    }
}

impl Drop for Launcher {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn signal(pid: u32, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig} {pid}");
}

/// True while `pid` exists and is not a zombie.
fn alive(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(s) => !s
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with('Z')),
        Err(_) => false,
    }
}

fn assert_clean(prefix: &str, pids: &[(String, u32)]) {
    for (name, pid) in pids {
        assert!(!alive(*pid), "{name} (pid {pid}) outlived the launcher");
    }
    let left = leftover_files(prefix).unwrap();
    assert!(left.is_empty(), "leftover iceoryx2 files: {left:?}");
}

fn read_json(p: &Path) -> Value {
    let r =
        serde_json::from_str(&std::fs::read_to_string(p).expect("report written")).expect("JSON");
    let _ = std::fs::remove_file(p);
    r
}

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

/// kill -9 of `victim` half a second into the landing phase; returns the report.
fn kill_during_landing(victim: &str, expect_exit: i32) -> (Value, Launcher) {
    let report = report_path(victim);
    let mut up = Launcher::start(&report);
    assert!(up.wait_for("phase land"), "the landing never began");
    let (prefix, pids) = up.run_info();
    std::thread::sleep(Duration::from_millis(500));
    let (_, pid) = pids.iter().find(|(n, _)| n == victim).unwrap();
    signal(*pid, "-KILL");
    let code = up.finish();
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
    watchdog("kill controller", 150);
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
}

#[test]
fn killed_estimator_is_restarted_and_the_landing_completes() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    watchdog("kill estimator", 150);
    let (r, _up) = kill_during_landing("estimator", 0);
    let (det, rec) = assert_one_failure(&r, "estimator", true);
    println!("estimator: detected within {det:.1} ms, restarted after {rec:?} ms");
    assert_eq!(r["success"], true);
    assert_landed_within_twice_the_bounds(&r);
    // The controller noticed the missing estimates: stale ticks (it held the last
    // command) when the outage outlasted the 20 ms stale timeout, or, when the restart
    // beat that timeout, ticks that found no new estimate and re-used the last one.
    let stale = counter(&r, "controller", "stale_ticks");
    let reused = counter(&r, "controller", "reused_estimates");
    assert!(
        stale >= 1 || reused >= 5,
        "stale ticks {stale}, reused estimates {reused}"
    );
}

#[test]
fn killed_sim_ends_the_run_and_is_named() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    watchdog("kill sim", 120);
    let (r, up) = kill_during_landing("sim", 1);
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
    watchdog("kill bridge", 120);
    let (r, up) = kill_during_landing("bridge", 1);
    assert_one_failure(&r, "bridge", false);
    assert_eq!(r["ended"], "failed");
    assert!(up
        .seen
        .iter()
        .any(|l| l.contains("failure: bridge was killed")));
}

#[test]
fn controller_stopped_for_100_ms_is_detected_and_the_landing_completes() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    watchdog("sigstop controller", 150);
    let report = report_path("sigstop");
    let mut up = Launcher::start(&report);
    assert!(up.wait_for("phase land"), "the landing never began");
    let (prefix, pids) = up.run_info();
    std::thread::sleep(Duration::from_millis(500));
    let (_, pid) = pids.iter().find(|(n, _)| n == "controller").unwrap();
    signal(*pid, "-STOP");
    std::thread::sleep(Duration::from_millis(100));
    signal(*pid, "-CONT");
    let code = up.finish();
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
