//! `incline up` wherever it is started (issue 18): an ordinary user after root and
//! root after it, two landings at the same time, a taken port named by its key, and
//! the remains of a launcher killed with -9 swept at the next start. Real processes;
//! no timing asserted. The user tests need root (to `su` to `incline-test`): skipped,
//! saying so, otherwise.

mod common;

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;

use common::{alive, assert_clean, read_json, report_path, signal, watchdog, Launcher};
use incline_runtime::ipc::leftover_files;
use incline_runtime::private_dir;

const USER: &str = "incline-test";

/// One test at a time (the loops are pinned to the two CPUs).
static RUNS: Mutex<()> = Mutex::new(());

/// The landings here assert where and by whom `incline up` runs (users, two at
/// once, what is left behind) and that they land, not the geometry survey: without
/// it each landing begins after the 1 s hover instead of the survey's 5 s.
const NO_SURVEY: &str = "controller.survey_amplitude_deg=0";

fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("Uid:"))
                .and_then(|l| l.split_whitespace().nth(1).map(|u| u == "0"))
        })
        .unwrap_or(false)
}

fn ensure_user() {
    let known = Command::new("id")
        .arg(USER)
        .stdout(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !known {
        let st = Command::new("useradd")
            .args(["-m", USER])
            .status()
            .expect("useradd");
        assert!(st.success(), "useradd {USER} failed");
    }
}

/// The binaries in a directory every user can read (the target dir may not be).
fn public_bin_dir() -> PathBuf {
    let src = Path::new(env!("CARGO_BIN_EXE_incline")).parent().unwrap();
    let dir = std::env::temp_dir().join(format!("incline-bins-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o755)).unwrap();
    for b in [
        "incline",
        "incline-sim",
        "incline-estimator",
        "incline-controller",
        "incline-bridge",
    ] {
        let to = dir.join(b);
        std::fs::copy(src.join(b), &to).unwrap_or_else(|e| panic!("copy {b}: {e}"));
        std::fs::set_permissions(&to, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    dir
}

/// `incline up --scenario landing` as root: lands, exits 0, leaves nothing.
fn root_landing(tag: &str) {
    let report = report_path(tag);
    let mut up = Launcher::start(&[
        "--instance",
        tag,
        "--scenario",
        "landing",
        "--set",
        NO_SURVEY,
        "--report",
        report.to_str().unwrap(),
    ]);
    let code = up.finish();
    let (prefix, pids) = up.run_info();
    assert_eq!(code, 0, "root: incline up failed");
    assert_clean(&prefix, &pids);
    let r = read_json(&report);
    assert_eq!(r["landed"], true, "root landing: {}", r["touchdown"]);
}

#[test]
fn an_ordinary_user_lands_after_root_and_root_after_the_user() {
    if !is_root() {
        eprintln!("SKIPPED: needs root to create {USER} and su to it");
        return;
    }
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("other user up", 300);
    ensure_user();
    root_landing("ra-root-before");

    let bins = public_bin_dir();
    let report = std::env::temp_dir().join(format!("incline-ra-user-{}.json", std::process::id()));
    let _ = std::fs::remove_file(&report);
    let cmd = format!(
        "cd /tmp && INCLINE_UP_BASELINE_S=0.5 INCLINE_BIN_DIR={b} {b}/incline up --plant shm --instance user --scenario landing --set {NO_SURVEY} --report {r}",
        b = bins.display(),
        r = report.display()
    );
    let out = Command::new("su")
        .args([USER, "-s", "/bin/sh", "-c", &cmd])
        .env_remove(incline_runtime::ipc::ROOT_ENV)
        .env_remove("INCLINE_UP_RESTART")
        .output()
        .expect("su");
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!(
        "as {USER}:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(out.status.code(), Some(0), "as {USER}: incline up failed");
    let r = read_json(&report);
    assert_eq!(r["landed"], true, "as {USER}: {}", r["touchdown"]);
    // The user's processes could not get FIFO: the report says what they ran with.
    for name in ["sim", "estimator", "controller"] {
        let rt = &r["timing"][name]["rt"];
        assert_eq!(rt["policy"], "SCHED_OTHER", "{name}: {rt}");
        assert_eq!(rt["fifo_priority"], serde_json::Value::Null, "{name}: {rt}");
    }
    assert_eq!(r["baseline"]["rt"]["policy"], "SCHED_OTHER");
    assert_eq!(r["baseline"]["rt"]["dma_latency_held"], false);
    // Nothing of the user's run is left in its own directory or in /dev/shm.
    let prefix = stdout
        .lines()
        .find_map(|l| l.strip_prefix("incline up: run "))
        .and_then(|l| l.split_once(':'))
        .map(|(p, _)| p.to_string())
        .expect("run line");
    let uid = String::from_utf8_lossy(
        &Command::new("id")
            .args(["-u", USER])
            .output()
            .unwrap()
            .stdout,
    )
    .trim()
    .to_string();
    assert!(
        !Path::new(&format!("/tmp/incline-{uid}/runs/{prefix}")).exists(),
        "the user's run directory is left"
    );
    assert!(
        leftover_files(&prefix).unwrap().is_empty(),
        "user's shm left"
    );
    let _ = std::fs::remove_dir_all(&bins);

    root_landing("ra-root-after");
}

#[test]
fn two_landings_at_the_same_time_both_land() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("two at once", 300);
    let ra = report_path("ra-two-a");
    let rb = report_path("ra-two-b");
    let mut a = Launcher::start(&[
        "--instance",
        "a",
        "--scenario",
        "landing",
        "--set",
        NO_SURVEY,
        "--report",
        ra.to_str().unwrap(),
    ]);
    let mut b = Launcher::start(&[
        "--instance",
        "b",
        "--scenario",
        "landing",
        "--set",
        NO_SURVEY,
        "--report",
        rb.to_str().unwrap(),
    ]);
    let tb = std::thread::spawn(move || {
        let code = b.finish();
        (code, b.run_info(), b.seen.clone())
    });
    let code_a = a.finish();
    let (pa, pids_a) = a.run_info();
    let (code_b, (pb, pids_b), seen_b) = tb.join().unwrap();
    assert_eq!(code_a, 0, "instance a failed");
    assert_eq!(code_b, 0, "instance b failed");
    assert_ne!(pa, pb, "two runs share a prefix");
    let port = |seen: &[String]| {
        seen.iter()
            .find(|l| l.contains("instance"))
            .cloned()
            .expect("instance line")
    };
    assert_ne!(port(&a.seen), port(&seen_b), "same ports");
    assert_clean(&pa, &pids_a);
    assert_clean(&pb, &pids_b);
    for r in [read_json(&ra), read_json(&rb)] {
        assert_eq!(r["landed"], true, "{}", r["touchdown"]);
    }
}

#[test]
fn a_taken_port_is_named_by_its_key_and_exits_2() {
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let port = sock.local_addr().unwrap().port();
    let out = Command::new(env!("CARGO_BIN_EXE_incline"))
        .args([
            "up",
            "--plant",
            "shm",
            "--set",
            &format!("sim.autopilot_url=\"udpin:127.0.0.1:{port}\""),
            "--set",
            &format!("bridge.autopilot_url=\"udpout:127.0.0.1:{port}\""),
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&format!(
            "sim.autopilot_url: udpin:127.0.0.1:{port} is already in use"
        )),
        "{err}"
    );
}

#[test]
fn a_launcher_killed_with_minus_9_is_swept_at_the_next_start() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("kill -9 sweep", 180);
    // Free ports: other runs on the machine may hold the default one.
    let mut up = Launcher::start(&["--instance", "killed", "--scenario", "landing"]);
    assert!(up.wait_for("started"), "never started");
    let (prefix, pids) = up.run_info();
    let run_dir = private_dir::runs_dir().unwrap().join(&prefix);
    assert!(run_dir.is_dir(), "no run directory {}", run_dir.display());
    // The launcher and every process at once: nobody cleans up.
    signal(up.pid(), "-KILL");
    for (_, pid) in &pids {
        if alive(*pid) {
            signal(*pid, "-KILL");
        }
    }
    let _ = up.finish();
    assert!(
        run_dir.is_dir(),
        "the killed run's directory should still be there"
    );
    let report = report_path("ra-after-kill");
    let mut next = Launcher::start(&[
        "--instance",
        "next",
        "--scenario",
        "landing",
        "--duration",
        "0.5",
        "--report",
        report.to_str().unwrap(),
    ]);
    let code = next.finish();
    let (p2, pids2) = next.run_info();
    let _ = std::fs::remove_file(&report);
    // A 0.5 s run does not land (exit 1); it only has to start and stop cleanly.
    assert!(code == 0 || code == 1, "the next run failed: exit {code}");
    assert!(
        !run_dir.exists(),
        "the killed run's directory {} was not swept",
        run_dir.display()
    );
    let left = leftover_files(&prefix).unwrap();
    assert!(
        left.is_empty(),
        "the killed run's shared memory is left: {left:?}"
    );
    assert_clean(&p2, &pids2);
}
