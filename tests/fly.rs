//! `incline emulate` and `incline fly` as two separate commands (issue 13): the
//! emulator is the vehicle (PX4 1.13 stand-in over UDP, NatNet server), fly is the
//! stack beside it (mocap client, estimator, controller, bridge). They share no
//! memory; every run takes free ports. The touchdown is judged by the emulator's
//! referee from the true plant, within issue 2's bounds (1 cm, 1°, 5 cm/s).

mod common;

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use common::{
    assert_touchdown_within_issue_2_bounds, counter, phase_names, read_json, report_path, watchdog,
};
use serde_json::Value;

/// One flight at a time (the loops are pinned to the two CPUs): a test that arms
/// holds [`flight`]. The runs that never arm (a refused pre-arm, the NatNet wire
/// check on an emulator held on the ground) hold [`no_flight`]: they may overlap
/// each other, never a flight.
static RUNS: RwLock<()> = RwLock::new(());

fn flight() -> std::sync::RwLockWriteGuard<'static, ()> {
    RUNS.write().unwrap_or_else(|e| e.into_inner())
}

fn no_flight() -> std::sync::RwLockReadGuard<'static, ()> {
    RUNS.read().unwrap_or_else(|e| e.into_inner())
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A command whose stdout lines are echoed and kept.
struct Proc {
    child: Child,
    stdin: Option<std::process::ChildStdin>,
    lines: Arc<Mutex<Vec<String>>>,
    reader: Option<std::thread::JoinHandle<()>>,
}

impl Proc {
    fn start(tag: &'static str, args: &[String]) -> Proc {
        Self::spawn(tag, args, Stdio::inherit())
    }

    /// As [`Proc::start`], with a pipe to its stdin ([`Proc::type_line`]).
    fn start_with_stdin(tag: &'static str, args: &[String]) -> Proc {
        Self::spawn(tag, args, Stdio::piped())
    }

    /// Types `line` on its stdin as an operator would.
    fn type_line(&mut self, line: &str) {
        use std::io::Write;
        println!("[typed] {line}");
        let s = self.stdin.as_mut().expect("started with start_with_stdin");
        writeln!(s, "{line}")
            .and_then(|_| s.flush())
            .expect("write stdin");
    }

    fn spawn(tag: &'static str, args: &[String], stdin: Stdio) -> Proc {
        let mut child = Command::new(env!("CARGO_BIN_EXE_incline"))
            .args(args)
            // fly's timer baseline (2 s by default) in 0.5 s, as tests/live.rs runs
            // it: the pre-arm checks still wait for the estimator to converge, and
            // nothing here asserts the baseline.
            .env("INCLINE_UP_BASELINE_S", "0.5")
            .env_remove("INCLINE_UP_RESTART")
            .stdin(stdin)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("start incline {}: {e}", args[0]));
        let out = BufReader::new(child.stdout.take().unwrap());
        let lines = Arc::new(Mutex::new(Vec::new()));
        let keep = lines.clone();
        let reader = std::thread::spawn(move || {
            for l in out.lines().map_while(Result::ok) {
                println!("[{tag}] {l}");
                keep.lock().unwrap().push(l);
            }
        });
        Proc {
            stdin: child.stdin.take(),
            child,
            lines,
            reader: Some(reader),
        }
    }

    /// Waits for the exit (killed after `secs`); the exit code.
    fn wait(&mut self, secs: u64) -> i32 {
        let by = Instant::now() + Duration::from_secs(secs);
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                if let Some(r) = self.reader.take() {
                    let _ = r.join();
                }
                return st.code().unwrap_or(-1);
            }
            if Instant::now() > by {
                let _ = self.child.kill();
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Waits until a line containing `needle` was printed (panics after `secs`).
    fn wait_for(&self, needle: &str, secs: u64) {
        let by = Instant::now() + Duration::from_secs(secs);
        while !self.saw(needle) {
            assert!(
                Instant::now() < by,
                "no line with {needle:?} within {secs} s"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn saw(&self, needle: &str) -> bool {
        self.lines
            .lock()
            .unwrap()
            .iter()
            .any(|l| l.contains(needle))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The emulator's and fly's arguments on fresh ports.
fn pair(scenario: &str, emu_report: &Path, fly_report: &Path) -> (Vec<String>, Vec<String>) {
    let ap = free_udp_port();
    let mocap = free_udp_port();
    let emu = vec![
        "emulate".to_string(),
        "--scenario".into(),
        scenario.into(),
        "--exit-when-done".into(),
        "--report".into(),
        emu_report.display().to_string(),
        "--set".into(),
        format!("emulate.autopilot_url=udpin:127.0.0.1:{ap}"),
        "--set".into(),
        format!("emulate.mocap_url=natnet://127.0.0.1:{mocap}"),
    ];
    let fly = vec![
        "fly".to_string(),
        "--mission".into(),
        scenario.into(),
        "--report".into(),
        fly_report.display().to_string(),
        "--set".into(),
        format!("bridge.autopilot_url=udpout:127.0.0.1:{ap}"),
        "--set".into(),
        format!("mocap.source=natnet://127.0.0.1:{mocap}"),
    ];
    (emu, fly)
}

#[test]
fn emulate_and_fly_as_two_commands_land_within_issue_2_bounds_over_udp() {
    let _one = flight();
    let _watchdog = watchdog("emulate+fly landing", 240);
    let (emu_report, fly_report) = (report_path("emu-landing"), report_path("fly-landing"));
    let (emu_args, fly_args) = pair("landing", &emu_report, &fly_report);
    let mut emu = Proc::start("emulate", &emu_args);
    let mut fly = Proc::start("fly", &fly_args);
    let fly_code = fly.wait(180);
    let emu_code = emu.wait(30);
    assert_eq!(fly_code, 0, "incline fly failed");
    assert_eq!(emu_code, 0, "incline emulate did not reach its end");
    assert!(fly.saw("pre-arm checks passed"));
    assert!(emu.saw("the plant is released"));

    let e: Value = read_json(&emu_report);
    let o = &e["outcome"];
    assert_eq!(o["landed"], true, "{o}");
    assert_touchdown_within_issue_2_bounds(&o["touchdown"]);
    // Over the wire: the autopilot's IMU at the rate the bridge asked, the NatNet
    // stream at the sensor model's 120 Hz.
    assert_eq!(e["counters"]["standin_imu_interval_us"], 2000, "{e}");
    assert!(e["natnet"]["frames_sent"].as_u64().unwrap() > 500, "{e}");

    let r: Value = read_json(&fly_report);
    assert_eq!(r["success"], true, "{r}");
    assert_eq!(r["ended"], "finished");
    assert!(r["failures"].as_array().unwrap().is_empty(), "{r}");
    let phases = phase_names(&r);
    assert!(phases.iter().any(|p| p == "motors_off"), "{phases:?}");
    // The estimator ran on the bridge's IMU and the mocap client's poses.
    assert!(counter(&r, "estimator", "imu_received") > 1000);
    assert!(counter(&r, "estimator", "mocap_applied") > 200);
    assert!(counter(&r, "mocap", "published") > 200);
    for key in ["estimator", "controller", "mocap", "bridge"] {
        assert!(r["timing"].get(key).is_some(), "timing.{key} missing");
    }
    let _ = std::fs::remove_file(&emu_report);
    let _ = std::fs::remove_file(&fly_report);
}

/// The emulator's phases (inferred from the rotors and the plant's contact), from
/// the first with the rotors turning (a takeoff's released plant may show its
/// initial `motors_off` for the steps before the idle reaches it).
fn emu_phases(e: &Value) -> Vec<String> {
    let mut p = phase_names(&e["outcome"]);
    if e["scenario"] == "takeoff" && p.first().is_some_and(|p| p == "motors_off") {
        p.remove(0);
    }
    p
}

/// `incline emulate` and `incline fly --mission takeoff` over UDP: the bridge arms
/// the autopilot on the controller's idle hold on the ground, the spin-up lifts the
/// vehicle off and the takeoff flies it to the tethered hover. The emulator judges
/// the true plant at the companion's last setpoint (its offboard-loss failsafe
/// ends the flight judged).
#[test]
fn emulate_and_fly_take_off_to_the_tethered_hover_over_udp() {
    let _one = flight();
    let _watchdog = watchdog("emulate+fly takeoff", 180);
    let (emu_report, fly_report) = (report_path("emu-takeoff"), report_path("fly-takeoff"));
    let (emu_args, fly_args) = pair("takeoff", &emu_report, &fly_report);
    let mut emu = Proc::start("emulate", &emu_args);
    let mut fly = Proc::start("fly", &fly_args);
    assert_eq!(fly.wait(120), 0, "incline fly --mission takeoff failed");
    assert_eq!(emu.wait(30), 0, "incline emulate did not reach its end");
    assert!(fly.saw("autopilot armed in OFFBOARD"));
    assert!(emu.saw("the companion stopped commanding"));

    let r: Value = read_json(&fly_report);
    assert_eq!(r["success"], true, "{r}");
    assert_eq!(
        phase_names(&r),
        ["motors_off", "spin_up", "takeoff", "tethered_hover"]
    );
    let e: Value = read_json(&emu_report);
    assert_eq!(e["ended"], "done", "{e}");
    assert_eq!(emu_phases(&e), ["spin_up", "takeoff"], "{e}");
    let tk = &e["outcome"]["takeoff"];
    println!("takeoff over UDP, the true plant at the last setpoint: {tk}");
    let liftoff = common::number(tk, "liftoff_time_s");
    assert!(liftoff > 0.0, "{tk}");
    assert!(common::number(tk, "final_position_error_m") < 0.02, "{tk}");
    assert!(common::number(tk, "final_speed_mps") < 0.05, "{tk}");
    assert!(common::number(&e["outcome"], "min_tension_n") > 0.0, "{e}");
}

/// `incline emulate` and `incline fly --mission full` over UDP: the whole maneuver
/// (approach, hook, stretch, hover, landing, motors off, spin-up, takeoff, tethered
/// hover). The touchdown within issue 2's bounds and the takeoff back to the hover,
/// judged by the emulator on the true plant.
#[test]
fn emulate_and_fly_fly_the_full_maneuver_over_udp() {
    let _one = flight();
    let _watchdog = watchdog("emulate+fly full", 240);
    let (emu_report, fly_report) = (report_path("emu-full"), report_path("fly-full"));
    let (emu_args, fly_args) = pair("full", &emu_report, &fly_report);
    let mut emu = Proc::start("emulate", &emu_args);
    let mut fly = Proc::start("fly", &fly_args);
    assert_eq!(fly.wait(200), 0, "incline fly --mission full failed");
    assert_eq!(emu.wait(30), 0, "incline emulate did not reach its end");
    let r: Value = read_json(&fly_report);
    assert_eq!(r["success"], true, "{r}");
    let phases = phase_names(&r);
    for want in ["land", "motors_off", "spin_up", "takeoff", "tethered_hover"] {
        assert!(phases.iter().any(|p| p == want), "{phases:?}");
    }
    let e: Value = read_json(&emu_report);
    let o = &e["outcome"];
    println!(
        "full over UDP: touchdown {} takeoff {}",
        o["touchdown"], o["takeoff"]
    );
    assert_eq!(
        emu_phases(&e),
        ["land", "motors_off", "spin_up", "takeoff"],
        "{e}"
    );
    assert_eq!(o["landed"], true, "{o}");
    assert_touchdown_within_issue_2_bounds(&o["touchdown"]);
    let tk = &o["takeoff"];
    let liftoff = common::number(tk, "liftoff_time_s");
    assert!(liftoff > common::number(&o["touchdown"], "time_s"), "{tk}");
    // Re-armed before the spin-up (issue 13): fly's success above includes the
    // autopilot reported armed in OFFBOARD when the spin-up began, and the spin-up ran
    // its whole length. On the emulator's simulated clock the rotors of the takeoff
    // turned on the ground for the whole ramp and more before the liftoff (armed at
    // idle in the wait, then the ramp; the vehicle lifts only on the takeoff spline).
    // Before, the bridge re-armed only on the ramp's commands: 0.64 s and, in another
    // run under load, 0.09 s from the rotors back to the liftoff (after: 2.57 s).
    let cfg = incline::config::Config::default();
    let span = |phases: &Value, name: &str| {
        let p = phases
            .as_array()
            .unwrap()
            .iter()
            .rfind(|p| p["name"] == name)
            .unwrap_or_else(|| panic!("no {name} in {phases}"))
            .clone();
        common::number(&p, "end_s") - common::number(&p, "start_s")
    };
    let ramp_s = span(&r["phases"], "spin_up");
    assert!(
        ramp_s >= cfg.controller.spin_up_s - 0.05,
        "spin-up {ramp_s} s"
    );
    let turned_s = span(&o["phases"], "spin_up");
    println!("full over UDP: spin-up {ramp_s:.2} s; rotors on the ground before the liftoff {turned_s:.2} s");
    assert!(
        turned_s > cfg.controller.spin_up_s,
        "rotors turned {turned_s} s before the liftoff"
    );
    assert!(common::number(tk, "final_position_error_m") < 0.02, "{tk}");
    assert!(common::number(tk, "final_speed_mps") < 0.05, "{tk}");
}

/// Ctrl-C during the spin-up of a takeoff (on the ground, before liftoff): the
/// controller ramps the thrust back down and cuts the motors; fly waits until
/// they stay cut, stops and writes the report (exit 130). The emulator's true
/// plant never left the slope and its rotors stopped.
#[test]
fn ctrl_c_in_the_spin_up_cuts_the_motors_on_the_ground_and_never_takes_off() {
    let _one = flight();
    let _watchdog = watchdog("ctrl-c spin-up", 180);
    let (emu_report, fly_report) = (report_path("emu-spin"), report_path("fly-spin"));
    let (emu_args, fly_args) = pair("takeoff", &emu_report, &fly_report);
    let mut emu = Proc::start("emulate", &emu_args);
    let mut fly = Proc::start("fly", &fly_args);
    fly.wait_for("phase spin_up", 120);
    std::thread::sleep(Duration::from_millis(400));
    common::signal(fly.child.id(), "-INT");
    assert_eq!(fly.wait(30), 130, "an interrupted run exits 130");
    // The emulator: nothing commands it any more; stop it.
    std::thread::sleep(Duration::from_millis(500));
    common::signal(emu.child.id(), "-TERM");
    assert_eq!(emu.wait(20), 130);
    assert!(fly.saw("ctrl-c: on the ground before liftoff"));
    assert!(fly.saw("safe state reached"));
    let cfg = incline::config::Config::default();
    let r: Value = read_json(&fly_report);
    assert_eq!(r["ended"], "interrupted");
    assert_eq!(r["success"], false);
    assert_eq!(r["abort_reason"], "operator abort");
    let i = &r["interrupt"];
    assert_eq!(i["phase"], "spin_up", "{i}");
    assert_eq!(i["final_phase"], "motors_off", "{i}");
    assert_eq!(i["safe_state_reached"], true, "{i}");
    let waited = common::number(i, "reached_at_s") - common::number(i, "at_s");
    println!("ctrl-c in the spin-up: safe state {waited:.2} s after the interrupt");
    // The ramp down (at most the spin-up's length) and 1 s held cut.
    assert!(
        waited >= 1.0 && waited <= cfg.controller.spin_up_s + 1.5,
        "{i}"
    );
    assert_eq!(
        phase_names(&r),
        ["motors_off", "spin_up", "motors_off"],
        "no takeoff"
    );
    assert_eq!(counter(&r, "controller", "operator_aborts"), 1);
    // The true plant, on the emulator's simulated clock: rotors turned, then stopped,
    // the vehicle never left the slope.
    let e: Value = read_json(&emu_report);
    let o = &e["outcome"];
    println!("ctrl-c in the spin-up, the emulator: {}", o["phases"]);
    assert_eq!(emu_phases(&e), ["spin_up", "motors_off"], "{e}");
    assert!(o["takeoff"]["liftoff_time_s"].is_null(), "{o}");
    let spun = o["phases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["name"] == "spin_up")
        .unwrap();
    let spun_s = common::number(spun, "end_s") - common::number(spun, "start_s");
    // Armed at idle, up the ramp until the interrupt, back down it: within the wait,
    // twice the spin-up and the interrupt's delivery.
    let most = cfg.controller.motors_off_before_takeoff_s + 2.0 * cfg.controller.spin_up_s + 1.0;
    assert!(spun_s > 0.0 && spun_s < most, "{spun}");
}

fn num(v: &Value) -> f64 {
    match v {
        Value::String(s) => s.parse().unwrap_or_else(|_| panic!("not a number: {v}")),
        _ => v.as_f64().unwrap_or_else(|| panic!("not a number: {v}")),
    }
}

fn python_has(module: &str) {
    let ok = Command::new("python3")
        .args(["-c", &format!("import {module}")])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "Python module {module} is missing: `python3 scripts/python_deps.py` installs it; \
         this test checks the emulator's wire format against it and must not be skipped"
    );
}

/// PyPI `natnet` (an implementation nobody here wrote) connects to the emulator's
/// NatNet server and decodes the poses, ids, frame numbers and capture stamps the
/// emulator logged for the frames it sent, to the bit; our frame map turns them
/// back into the world poses of the sensor model.
#[test]
fn pypi_natnet_decodes_the_emulators_stream_as_the_emulator_logged_it() {
    python_has("natnet");
    let _one = no_flight();
    let _watchdog = watchdog("emulate natnet check", 120);
    let ap = free_udp_port();
    let mocap = free_udp_port();
    let log = std::env::temp_dir().join(format!("emulate-frames-{}.jsonl", std::process::id()));
    let mut emu = Proc::start(
        "emulate",
        &[
            "emulate".to_string(),
            "--frames-log".into(),
            log.display().to_string(),
            "--set".into(),
            format!("emulate.autopilot_url=udpin:127.0.0.1:{ap}"),
            "--set".into(),
            format!("emulate.mocap_url=natnet://127.0.0.1:{mocap}"),
        ],
    );
    let by = Instant::now() + Duration::from_secs(30);
    while !emu.saw("held until armed") {
        assert!(Instant::now() < by, "the emulator did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("mocap/tests/natnet_check.py");
    let n = 60;
    let out = Command::new("python3")
        .args([
            script.to_str().unwrap(),
            "pynatnet",
            "127.0.0.1",
            &mocap.to_string(),
            &n.to_string(),
        ])
        .output()
        .expect("run python3");
    common::signal(emu.child.id(), "-TERM");
    assert_eq!(
        emu.wait(20),
        130,
        "SIGTERM ends the emulator as interrupted"
    );
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(r["app"], "incline emulate");
    let defs = r["model_defs"].as_array().expect("model definitions");
    assert_eq!(defs[0]["name"], "incline");
    assert_eq!(defs[0]["id"], 1);

    let logged: std::collections::BTreeMap<u64, Value> = std::fs::read_to_string(&log)
        .unwrap()
        .lines()
        .map(|l| {
            let v: Value = serde_json::from_str(l).unwrap();
            (v["frame"].as_u64().unwrap(), v)
        })
        .collect();
    let _ = std::fs::remove_file(&log);
    let map = incline::config::Config::default().mocap.frame_map();
    let frames = r["frames"].as_array().unwrap();
    assert_eq!(frames.len(), n);
    for fr in frames {
        let k = fr["frame"].as_u64().unwrap();
        let want = logged
            .get(&k)
            .unwrap_or_else(|| panic!("frame {k} decoded but not logged"));
        let b = &fr["bodies"][0];
        assert_eq!(b["id"], 1);
        assert_eq!(b["valid"], true);
        let pos: Vec<f64> = (0..3).map(|i| num(&b["pos"][i])).collect();
        let rot: Vec<f64> = (0..4).map(|i| num(&b["rot"][i])).collect();
        for i in 0..3 {
            assert_eq!(pos[i] as f32, num(&want["pos"][i]) as f32, "frame {k}");
        }
        for i in 0..4 {
            assert_eq!(
                rot[i] as f32,
                num(&want["quat_xyzw"][i]) as f32,
                "frame {k}"
            );
        }
        assert_eq!(
            fr["mid_exposure"].as_u64(),
            want["sample_time_ns"].as_u64(),
            "frame {k}: mid-exposure is the capture instant"
        );
        // Back in our world: the sensor model's pose, to f32 precision.
        let (p, q) = map.apply(&incline_mocap::MocapFramePose {
            pos_m: [pos[0], pos[1], pos[2]],
            quat_wxyz: [rot[3], rot[0], rot[1], rot[2]],
        });
        for i in 0..3 {
            let w = num(&want["pos_world_m"][i]);
            assert!((p[i] - w).abs() < 1e-6, "frame {k}: {p:?}");
        }
        let qw: Vec<f64> = (0..4)
            .map(|i| num(&want["quat_world_from_body"][i]))
            .collect();
        let dot: f64 = (0..4).map(|i| q[i] * qw[i]).sum();
        assert!(dot.abs() > 1.0 - 1e-9, "frame {k}: {q:?} vs {qw:?}");
    }
}

/// `incline fly --mission landing` beside an emulator, with extra `--set`s for each
/// (later ones override the pair's ports): fly must refuse to arm, naming the check
/// (`expect` starts the reason), exit 1, and the emulator must never have been
/// armed (no setpoint reached its stand-in, the plant was never released).
fn refuses_to_arm(tag: &'static str, emu_sets: &[String], fly_sets: &[String], expect: &str) {
    let _one = no_flight();
    let _watchdog = watchdog(tag, 120);
    // Refusals may run side by side: each its own reports.
    let name: String = tag
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    let (emu_report, fly_report) = (
        report_path(&format!("emu-{name}")),
        report_path(&format!("fly-{name}")),
    );
    let (mut emu_args, mut fly_args) = pair("landing", &emu_report, &fly_report);
    for s in emu_sets {
        emu_args.extend(["--set".to_string(), s.clone()]);
    }
    for s in fly_sets {
        fly_args.extend(["--set".to_string(), s.clone()]);
    }
    fly_args.extend(["--prearm-timeout".to_string(), "4".into()]);
    let mut emu = Proc::start("emulate", &emu_args);
    let mut fly = Proc::start("fly", &fly_args);
    let code = fly.wait(90);
    common::signal(emu.child.id(), "-TERM");
    assert_eq!(emu.wait(20), 130);
    assert_eq!(code, 1, "a refusal exits 1");
    let refusal = format!("refusing to arm after 4.0 s: {expect}");
    assert!(fly.saw(&refusal), "no line with {refusal:?}");
    let r: Value = read_json(&fly_report);
    assert_eq!(r["success"], false);
    let what = r["failures"][0]["what"].as_str().unwrap();
    assert!(
        what.starts_with(&format!("pre-arm check failed: {expect}")),
        "{what}"
    );
    assert!(
        r["phases"].as_array().unwrap().is_empty(),
        "no mission: {r}"
    );
    let e: Value = read_json(&emu_report);
    assert_eq!(e["released_after_s"], Value::Null, "{e}");
    // Not one motor setpoint reached the autopilot (its only command was the
    // bridge's SET_MESSAGE_INTERVAL).
    assert_eq!(e["counters"]["standin_setpoints_received"], 0, "{e}");
    assert_eq!(e["outcome"]["touchdown"], Value::Null);
}

#[test]
fn fly_refuses_to_arm_without_mocap() {
    // fly listens to a mocap server that does not exist; the autopilot is there.
    refuses_to_arm(
        "refuse: no mocap",
        &[],
        &[format!(
            "mocap.source=natnet://127.0.0.1:{}",
            free_udp_port()
        )],
        "mocap fresh: no mocap: no pose of rigid body 1 received from natnet://127.0.0.1:",
    );
}

#[test]
fn fly_refuses_to_arm_on_a_stale_mocap() {
    // The mocap delivers every pose 200 ms after its capture (the gate allows 100).
    refuses_to_arm(
        "refuse: stale mocap",
        &["sim.sensors.mocap_latency_s=0.2".into()],
        &[],
        "mocap fresh: mocap stale: the newest pose is",
    );
}

#[test]
fn fly_refuses_to_arm_without_an_autopilot_heartbeat() {
    // The bridge sends to a port nobody serves; the mocap is there.
    let nobody = free_udp_port();
    refuses_to_arm(
        "refuse: no heartbeat",
        &[],
        &[format!("bridge.autopilot_url=udpout:127.0.0.1:{nobody}")],
        &format!("autopilot heartbeat: no autopilot heartbeat on udpout:127.0.0.1:{nobody}"),
    );
}

/// The mocap stream stops for 0.2 s in the middle of the descent (3 s after the
/// release): the estimator rides through on the autopilot's IMU and the landing
/// stays within issue 2's bounds.
#[test]
fn a_mocap_loss_of_0_2_s_mid_landing_is_ridden_through() {
    let _one = flight();
    let _watchdog = watchdog("mocap loss 0.2 s", 240);
    let (emu_report, fly_report) = (report_path("emu-loss"), report_path("fly-loss"));
    let (mut emu_args, fly_args) = pair("landing", &emu_report, &fly_report);
    emu_args.extend([
        "--set".into(),
        "emulate.mocap_dropouts_s=[[3.0, 0.2]]".into(),
    ]);
    let mut emu = Proc::start("emulate", &emu_args);
    let mut fly = Proc::start("fly", &fly_args);
    assert_eq!(fly.wait(180), 0, "incline fly failed");
    assert_eq!(emu.wait(30), 0);
    let e: Value = read_json(&emu_report);
    let withheld = e["natnet"]["frames_dropped_by_window"].as_u64().unwrap();
    assert!((23..=25).contains(&withheld), "0.2 s at 120 Hz: {withheld}");
    assert_eq!(e["outcome"]["landed"], true, "{e}");
    assert_touchdown_within_issue_2_bounds(&e["outcome"]["touchdown"]);
    let r: Value = read_json(&fly_report);
    assert_eq!(r["success"], true, "{r}");
    // The gap was seen: the mocap client's gate went stale once and came back.
    let m = &r["counters"]["mocap"];
    assert!(m["gate_stale_events"].as_u64().unwrap() >= 1, "{m}");
    assert!(fly.saw("[mocap] mocap stale"));
}

/// The mocap stream stops for 2 s in the middle of the descent: beyond
/// `controller.mocap_loss_abort_s` the controller flies the mission's abort back to
/// the tethered hover (never a silent stop, never a blind touchdown); fly reports
/// the abort and its reason and exits 1, and the true plant never touched down.
#[test]
fn a_mocap_loss_of_2_s_mid_landing_ends_in_the_abort_state() {
    let _one = flight();
    let _watchdog = watchdog("mocap loss 2 s", 240);
    let (emu_report, fly_report) = (report_path("emu-loss2"), report_path("fly-loss2"));
    let (mut emu_args, fly_args) = pair("landing", &emu_report, &fly_report);
    emu_args.extend([
        "--set".into(),
        "emulate.mocap_dropouts_s=[[3.0, 2.0]]".into(),
    ]);
    let mut emu = Proc::start("emulate", &emu_args);
    let mut fly = Proc::start("fly", &fly_args);
    assert_eq!(fly.wait(180), 1, "an aborted mission exits 1");
    common::signal(emu.child.id(), "-TERM");
    assert_eq!(emu.wait(20), 130);
    let r: Value = read_json(&fly_report);
    assert_eq!(r["success"], false);
    assert_eq!(
        r["ended"], "finished",
        "the abort was flown to its end: {r}"
    );
    assert_eq!(r["abort_reason"], "mocap lost");
    let phases = phase_names(&r);
    assert_eq!(
        phases.last().map(String::as_str),
        Some("abort"),
        "{phases:?}"
    );
    assert!(!phases.iter().any(|p| p == "settle" || p == "motors_off"));
    // The abort was held past its spline back to the hover.
    let spans = r["phases"].as_array().unwrap();
    let abort = spans.last().unwrap();
    let dur = incline::config::Config::default()
        .controller
        .abort_duration_s;
    let at = common::number(abort, "start_s");
    println!(
        "mocap lost at 3.0 s after the release; abort at mission time {at:.3} s, held {:.2} s",
        common::number(abort, "end_s") - at
    );
    assert!(common::number(abort, "end_s") - at >= dur, "{abort}");
    let m = &r["counters"]["mocap"];
    assert!(m["gate_stale_events"].as_u64().unwrap() >= 1, "{m}");
    // The true plant: no touchdown, the tether taut all along.
    let e: Value = read_json(&emu_report);
    let withheld = e["natnet"]["frames_dropped_by_window"].as_u64().unwrap();
    assert!((239..=241).contains(&withheld), "2 s at 120 Hz: {withheld}");
    assert_eq!(e["outcome"]["landed"], false, "{e}");
    assert_eq!(e["outcome"]["touchdown"], Value::Null);
    assert!(common::number(&e["outcome"], "min_tension_n") > 0.0, "{e}");
}

/// Ctrl-C (SIGINT) to `incline fly` in the middle of the landing: fly publishes
/// the mission's abort, waits until the controller has flown it back to the
/// tethered hover (bounded), then stops and writes the report: exit 130,
/// `interrupt.safe_state_reached`, the abort in the phases, the `ctrl-c` in the
/// operator log.
#[test]
fn ctrl_c_mid_landing_flies_the_abort_to_the_tethered_hover_then_writes_the_report() {
    let _one = flight();
    let _watchdog = watchdog("ctrl-c", 240);
    let (emu_report, fly_report) = (report_path("emu-int"), report_path("fly-int"));
    let (mut emu_args, mut fly_args) = pair("landing", &emu_report, &fly_report);
    // Without the geometry survey the landing begins after the 1 s hover instead of
    // the survey's 5 s: this test asserts the interrupt's abort, not the survey.
    for args in [&mut emu_args, &mut fly_args] {
        args.extend(["--set".into(), "controller.survey_amplitude_deg=0".into()]);
    }
    let mut emu = Proc::start("emulate", &emu_args);
    let mut fly = Proc::start("fly", &fly_args);
    fly.wait_for("phase land", 150);
    std::thread::sleep(Duration::from_millis(500));
    common::signal(fly.child.id(), "-INT");
    assert_eq!(fly.wait(60), 130, "an interrupted run exits 130");
    common::signal(emu.child.id(), "-TERM");
    assert_eq!(emu.wait(20), 130);
    assert!(fly.saw("ctrl-c: flying the mission's abort"));
    assert!(fly.saw("safe state reached"));
    let r: Value = read_json(&fly_report);
    assert_eq!(r["ended"], "interrupted");
    assert_eq!(r["success"], false);
    assert_eq!(r["abort_reason"], "operator abort");
    let i = &r["interrupt"];
    assert_eq!(i["by"], "ctrl-c", "{i}");
    assert_eq!(i["phase"], "land", "{i}");
    assert_eq!(i["safe_state_reached"], true, "{i}");
    assert_eq!(i["final_phase"], "abort", "{i}");
    assert_eq!(i["cut_short"], false);
    let waited = common::number(i, "reached_at_s") - common::number(i, "at_s");
    let dur = incline::config::Config::default()
        .controller
        .abort_duration_s;
    println!("ctrl-c: safe state reached {waited:.2} s after the interrupt");
    assert!(
        waited >= dur && waited <= common::number(i, "bound_s"),
        "{i}"
    );
    assert_eq!(
        common::operator_log(&r),
        vec![("ctrl-c".to_string(), "published".to_string())]
    );
    assert_eq!(counter(&r, "controller", "operator_aborts"), 1);
    assert!(r["failures"].as_array().unwrap().is_empty(), "{r}");
    let e: Value = read_json(&emu_report);
    assert_eq!(e["outcome"]["landed"], false, "{e}");
    assert!(common::number(&e["outcome"], "min_tension_n") > 0.0, "{e}");
}

/// `incline fly` without `--mission`: the interactive session, driven by lines piped
/// into its stdin. It prints the status (phase, link, mocap age, tension) once a
/// second; an unknown line is ignored; `takeoff` while the vehicle hangs on the
/// tether is refused by the pre-arm checks (named) and the session goes on; `land`
/// passes them and lands within issue 2's bounds (the emulator's referee); `quit`
/// on the ground with the motors off stops at once: exit 0, the report's operator
/// log has every line.
#[test]
fn the_interactive_session_refuses_a_takeoff_lands_on_land_and_stops_on_quit() {
    let _one = flight();
    let _watchdog = watchdog("session", 300);
    let (emu_report, fly_report) = (report_path("emu-session"), report_path("fly-session"));
    let (emu_args, mut fly_args) = pair("landing", &emu_report, &fly_report);
    // No mission: drop "--mission landing".
    fly_args.drain(1..3);
    fly_args.extend(["--prearm-timeout".to_string(), "4".into()]);
    let mut emu = Proc::start("emulate", &emu_args);
    let mut fly = Proc::start_with_stdin("fly", &fly_args);
    fly.wait_for("interactive session", 90);
    fly.wait_for("status: phase idle (nothing armed); link up, disarmed", 60);
    fly.type_line("hover please");
    fly.wait_for("unknown command \"hover please\" ignored", 10);
    fly.type_line("takeoff");
    fly.wait_for(
        "refusing to arm after 4.0 s: tether consistent: the vehicle is",
        60,
    );
    fly.wait_for("takeoff refused; the session goes on", 10);
    fly.type_line("land");
    fly.wait_for("pre-arm checks passed", 60);
    fly.wait_for("phase motors_off", 150);
    fly.wait_for("the landing mission is done (phase motors_off)", 30);
    fly.type_line("quit");
    assert_eq!(fly.wait(60), 0, "a session that landed and quit exits 0");
    assert_eq!(emu.wait(30), 0, "the emulator saw its landing end");
    assert!(fly.saw("quit on the ground with the motors off; stopping"));
    // The status line while flying: armed in OFFBOARD, the mocap age and tension.
    let flying = fly
        .lines
        .lock()
        .unwrap()
        .iter()
        .filter(|l| l.contains("status: phase land; link up, armed, OFFBOARD"))
        .cloned()
        .collect::<Vec<_>>();
    assert!(!flying.is_empty(), "no status line during the landing");
    assert!(
        flying[0].contains(" ms; tension ") && flying[0].ends_with(" N"),
        "{}",
        flying[0]
    );

    let r: Value = read_json(&fly_report);
    assert_eq!(r["success"], true, "{r}");
    assert_eq!(r["ended"], "finished");
    assert_eq!(r["scenario"], "landing");
    assert_eq!(r["abort_reason"], Value::Null);
    assert!(r["failures"].as_array().unwrap().is_empty(), "{r}");
    let phases = phase_names(&r);
    assert!(phases.iter().any(|p| p == "motors_off"), "{phases:?}");
    assert_eq!(
        common::operator_log(&r),
        vec![
            ("hover please".to_string(), "ignored".to_string()),
            ("takeoff".to_string(), "session".to_string()),
            ("land".to_string(), "session".to_string()),
            ("quit".to_string(), "session".to_string()),
        ]
    );
    let i = &r["interrupt"];
    assert_eq!(i["by"], "quit", "{i}");
    assert_eq!(i["phase"], "motors_off", "{i}");
    assert_eq!(i["safe_state_reached"], true, "{i}");
    let e: Value = read_json(&emu_report);
    assert_eq!(e["outcome"]["landed"], true, "{e}");
    assert_touchdown_within_issue_2_bounds(&e["outcome"]["touchdown"]);
}
