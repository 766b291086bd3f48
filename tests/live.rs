//! `--live` as a user runs it: a Foxglove WebSocket client (tests/live_client.py,
//! Python `websockets` following the protocol spec) connects during `incline up
//! --live` and `incline sim --live`, subscribes to every advertised channel and
//! receives each at its rate; the controller's timing with and without `--live` side
//! by side (printed; only a gross failure fails); the 3D scene channels of an
//! `incline up --record` file validate against Foxglove's schemas
//! (foxglove-schemas-protobuf, live/tests/mcap_check.py).

mod common;
use common::watchdog;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;

use serde_json::Value;

/// The tests of this binary run one at a time (real-time runs share two cores).
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("incline-live-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).expect("written")).expect("JSON")
}

fn python() -> Command {
    let deps = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/python_deps.py");
    let st = Command::new("python3")
        .arg(deps)
        .status()
        .expect("python3 runs");
    assert!(st.success(), "scripts/python_deps.py failed");
    Command::new("python3")
}

/// `incline ARGS` with stdout read line by line.
struct Run {
    child: Child,
    out: BufReader<std::process::ChildStdout>,
    seen: String,
}

impl Run {
    fn start(args: &[&str]) -> Run {
        // `incline up` on free ports (`--instance`): other runs may hold the defaults.
        let instance = format!("live{}", std::process::id());
        // `up` on the shared-memory plant (its truth channels); fly's test is the wire.
        let own: &[&str] = if args.first() == Some(&"up") {
            &["--instance", &instance, "--plant", "shm"]
        } else {
            &[]
        };
        let mut child = Command::new(env!("CARGO_BIN_EXE_incline"))
            .args(args)
            .args(own)
            .env("INCLINE_UP_BASELINE_S", "0.5")
            .env_remove("INCLINE_UP_RESTART")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start incline");
        let out = BufReader::new(child.stdout.take().unwrap());
        Run {
            child,
            out,
            seen: String::new(),
        }
    }

    /// Reads until a line containing `needle`; that line.
    fn wait_for(&mut self, needle: &str) -> Option<String> {
        let mut line = String::new();
        loop {
            line.clear();
            match self.out.read_line(&mut line) {
                Ok(0) | Err(_) => return None,
                Ok(_) => {
                    print!("{line}");
                    self.seen.push_str(&line);
                    if line.contains(needle) {
                        return Some(line.trim_end().to_string());
                    }
                }
            }
        }
    }

    /// The `ws://HOST:PORT` the live line names.
    fn live_url(&mut self) -> String {
        let line = self
            .wait_for("live view on ws://")
            .unwrap_or_else(|| panic!("no live view line in:\n{}", self.seen));
        let url = line
            .split_whitespace()
            .find(|w| w.starts_with("ws://"))
            .unwrap()
            .to_string();
        assert!(!url.ends_with(":0"), "the chosen port is printed: {line}");
        url
    }

    fn finish(&mut self) -> i32 {
        while self.wait_for("\u{0}").is_some() {}
        self.child.wait().unwrap().code().unwrap_or(-1)
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts tests/live_client.py on `url` for at most `seconds`.
fn client(url: &str, seconds: f64, out: &Path) -> Child {
    python()
        .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/live_client.py"))
        .args([url, &seconds.to_string(), s(out)])
        .spawn()
        .expect("start the client")
}

fn finish_client(mut c: Child, out: &Path) -> Value {
    let st = c.wait().unwrap();
    assert!(st.success(), "live_client.py failed");
    let v = read_json(out);
    assert_eq!(v["subprotocol"], "foxglove.sdk.v1");
    assert_eq!(
        v["errors"].as_array().map(Vec::len),
        Some(0),
        "{}",
        v["errors"]
    );
    v
}

/// Messages per second on the publisher's clock: (count - 1) / log-time span.
fn rate_hz(ch: &Value) -> f64 {
    let n = ch["count"].as_f64().unwrap_or(0.0);
    let span_s = (ch["last_log_ns"].as_f64().unwrap_or(0.0)
        - ch["first_log_ns"].as_f64().unwrap_or(0.0))
        * 1e-9;
    if n < 2.0 || span_s <= 0.0 {
        0.0
    } else {
        (n - 1.0) / span_s
    }
}

/// Checks every expected channel arrived at its rate (loose bounds: the client is
/// Python on a shared machine); prints the table.
fn assert_rates(client: &Value, expected: &[(&str, Option<f64>)]) {
    let chans = client["channels"].as_object().expect("channels");
    println!(
        "{:<22} {:>7} {:>9} {:>9}",
        "channel", "count", "rate Hz", "nominal"
    );
    for (topic, ch) in chans {
        let nominal = expected.iter().find(|e| e.0 == topic).and_then(|e| e.1);
        println!(
            "{topic:<22} {:>7} {:>9.1} {:>9}",
            ch["count"],
            rate_hz(ch),
            nominal.map_or("-".to_string(), |r| format!("{r}"))
        );
    }
    for (topic, nominal) in expected {
        let ch = chans
            .get(*topic)
            .unwrap_or_else(|| panic!("{topic} not advertised"));
        assert!(
            ch["count"].as_u64().unwrap_or(0) >= 1,
            "{topic}: nothing received"
        );
        if let Some(r) = nominal {
            let got = rate_hz(ch);
            assert!(
                got > 0.5 * r && got < 1.2 * r,
                "{topic}: {got:.1} Hz, nominal {r} Hz"
            );
        }
    }
}

const SCENE: [(&str, &str); 8] = [
    ("/tf", "foxglove.FrameTransform"),
    ("/scene/vehicle_pose", "foxglove.PoseInFrame"),
    ("/scene/tether", "foxglove.SceneUpdate"),
    ("/scene/slope", "foxglove.SceneUpdate"),
    ("/scene/landing", "foxglove.SceneUpdate"),
    ("/scene/vehicle", "foxglove.SceneUpdate"),
    ("/scene/reference", "foxglove.SceneUpdate"),
    ("/phase/log", "foxglove.Log"),
];

/// Every live channel of `incline up` and its rate (None: on change or too slow to
/// time).
fn up_channels() -> Vec<(&'static str, Option<f64>)> {
    vec![
        ("/truth", Some(1000.0)),
        ("/truth/flat", Some(1000.0)),
        ("/tether", Some(1000.0)),
        ("/estimate", Some(500.0)),
        ("/motor_command", Some(500.0)),
        ("/control", Some(500.0)),
        ("/imu", Some(500.0)),
        ("/autopilot/imu", Some(500.0)),
        ("/controller_status", Some(500.0)),
        ("/reference", Some(500.0)),
        ("/mocap", Some(120.0)),
        ("/link_status", Some(10.0)),
        ("/phase", None),
        ("/tf", Some(50.0)),
        ("/scene/vehicle_pose", Some(50.0)),
        ("/scene/tether", Some(50.0)),
        ("/scene/reference", Some(50.0)),
        ("/scene/slope", Some(1.0)),
        ("/scene/landing", Some(1.0)),
        ("/scene/vehicle", Some(1.0)),
        ("/phase/log", None),
    ]
}

fn f(v: &Value, path: &[&str]) -> f64 {
    let mut x = v;
    for k in path {
        x = &x[*k];
    }
    x.as_f64().unwrap_or(f64::NAN)
}

#[test]
fn up_live_serves_every_channel_at_its_rate_and_the_controller_keeps_its_timing() {
    let _one = serial();
    let _watchdog = watchdog("incline up --live", 300);
    let d = dir();
    // Without --live (the same recorder tap, so only the live view differs).
    let (plain_mcap, plain_report) = (d.join("plain.mcap"), d.join("plain.json"));
    let mut plain = Run::start(&[
        "up",
        "--scenario",
        "landing",
        "--record",
        s(&plain_mcap),
        "--report",
        s(&plain_report),
    ]);
    assert_eq!(plain.finish(), 0, "incline up --record failed");
    let plain = read_json(&plain_report);
    assert!(plain["live"].is_null());

    // With --live on a port the server picks, a client connected from its start.
    let (live_mcap, live_report) = (d.join("live.mcap"), d.join("live.json"));
    let client_out = d.join("client.json");
    let mut run = Run::start(&[
        "up",
        "--scenario",
        "landing",
        "--record",
        s(&live_mcap),
        "--report",
        s(&live_report),
        "--live",
        "127.0.0.1:0",
    ]);
    let url = run.live_url();
    let c = client(&url, 120.0, &client_out);
    assert_eq!(run.finish(), 0, "incline up --live failed");
    let got = finish_client(c, &client_out);
    assert_eq!(
        got["closed_by_server"], true,
        "the run's end closes the connection"
    );
    let live = read_json(&live_report);
    assert_rates(&got, &up_channels());
    for (topic, schema) in SCENE {
        let ch = &got["channels"][topic];
        assert_eq!(ch["encoding"], "protobuf", "{topic}");
        assert_eq!(ch["schema_name"], schema, "{topic}");
    }
    // Unix log times (Foxglove shows the date), after 2020.
    let t = got["channels"]["/truth"]["last_log_ns"].as_f64().unwrap();
    assert!(t > 1.58e18, "log time {t} is not Unix time");
    // The tether runs from the anchor to the vehicle, coloured and labelled.
    let tether = &got["channels"]["/scene/tether"]["last"]["entities"][0];
    assert_eq!(
        tether["lines"][0]["points"].as_array().map(Vec::len),
        Some(2)
    );
    assert!(tether["texts"][0]["text"].as_str().unwrap().ends_with(" N"));
    let tf = &got["channels"]["/tf"]["last"];
    assert_eq!(tf["child_frame_id"], "body");
    // The last pose is the vehicle on the slope after the motor cut: /tf is /truth.
    let truth_pos = &got["channels"]["/truth"]["last"]["pos_world_m"];
    let tf_x = tf["translation"]["x"].as_f64().unwrap_or(0.0);
    assert!(
        (tf_x - truth_pos[0].as_f64().unwrap()).abs() < 0.01,
        "{tf} vs {truth_pos}"
    );
    // Everything the server handed to the SDK; nothing dropped from its queues.
    let l = &live["live"];
    println!("live report: {l}");
    assert!(l["logged"].as_u64() > Some(50_000), "{l}");
    assert!(
        l["dropped"].as_u64().unwrap() * 100 <= l["logged"].as_u64().unwrap(),
        "{l}"
    );

    // The controller's timing, side by side (reported, not asserted tightly).
    println!("controller timing (µs)   rate Hz  late p50    p99  compute p50    p99  misses");
    for (name, r) in [("without --live", &plain), ("with --live", &live)] {
        let c = &r["timing"]["controller"];
        println!(
            "  {name:<20} {:>8.2} {:>9.1} {:>6.1} {:>12.1} {:>6.1} {:>7}",
            f(c, &["rate_hz"]),
            f(c, &["wakeup_lateness_us", "p50"]),
            f(c, &["wakeup_lateness_us", "p99"]),
            f(c, &["compute_us", "p50"]),
            f(c, &["compute_us", "p99"]),
            c["deadline_misses"]
        );
    }
    for r in [&plain, &live] {
        assert_eq!(r["success"], true);
        // The autopilot's IMU: whatever rate the stand-in's stream kept (a
        // wall-clock outcome, tests/mcap_check.py), the recorder accounts for every
        // sample the bridge received and published, and lost at most 1 %.
        let t = &r["recording"]["topics"]["/autopilot/imu"];
        let received = &r["counters"]["bridge"]["imu_received"];
        assert_eq!(&t["last_seq"], received, "/autopilot/imu: {t}");
        assert_eq!(&r["counters"]["bridge"]["io_imu_published"], received);
        let (written, missed) = (t["written"].as_u64(), t["missed"].as_u64());
        assert_eq!(
            t["before_start"]
                .as_u64()
                .zip(written)
                .zip(missed)
                .map(|((b, w), m)| b + w + m),
            received.as_u64(),
            "/autopilot/imu: {t}"
        );
        assert!(
            missed.unwrap() * 100 <= written.unwrap(),
            "/autopilot/imu: {t}"
        );
        // Gross failure only: the 500 Hz loop kept running.
        assert!(f(&r["timing"]["controller"], &["rate_hz"]) > 400.0);
    }

    // The scene channels of the file without --live against Foxglove's schemas.
    let check_out = d.join("mcap_check.json");
    let st = python()
        .arg(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/live/tests/mcap_check.py"
        ))
        .args([s(&plain_mcap), s(&check_out)])
        .status()
        .unwrap();
    assert!(st.success(), "live/tests/mcap_check.py failed");
    let check = read_json(&check_out);
    assert_eq!(
        check["errors"].as_array().map(Vec::len),
        Some(0),
        "{}",
        check["errors"]
    );
    let mission_s = f(&plain, &["sim_time_s"]);
    for (topic, schema) in SCENE {
        let t = &check["topics"][topic];
        assert_eq!(t["schema_name"], schema, "{topic}");
        assert_eq!(t["message_encoding"], "protobuf", "{topic}");
        let n = t["messages"].as_array().map_or(0, Vec::len) as f64;
        let least = match topic {
            "/tf" | "/scene/vehicle_pose" | "/scene/tether" => 0.9 * 50.0 * mission_s,
            "/phase/log" => 4.0,
            "/scene/reference" => 50.0,
            _ => mission_s - 1.0,
        };
        assert!(n >= least, "{topic}: {n} messages in {mission_s} s");
    }
    // The phase log names the landing's phases in order.
    let phases: Vec<String> = check["topics"]["/phase/log"]["messages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["value"]["message"].as_str().unwrap().to_string())
        .collect();
    println!("phase log: {phases:?}");
    let land = phases.iter().position(|p| p.starts_with("phase land "));
    let off = phases
        .iter()
        .position(|p| p.starts_with("phase motors_off "));
    assert!(land.is_some() && off > land, "{phases:?}");
    // The JSON channels of both files still pass the recorder's own check.
    for mcap in [&plain_mcap, &live_mcap] {
        let out = python()
            .arg(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/mcap_check.py"))
            .args(["--profile", "up", s(mcap)])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn sim_live_runs_at_real_time_pace_and_serves_every_channel() {
    let _one = serial();
    let _watchdog = watchdog("incline sim --live", 120);
    let d = dir();
    let (report, client_out) = (d.join("sim.json"), d.join("sim-client.json"));
    let mut run = Run::start(&[
        "sim",
        "--scenario",
        "landing",
        "--report",
        s(&report),
        "--live",
        "127.0.0.1:0",
    ]);
    let url = run.live_url();
    let c = client(&url, 60.0, &client_out);
    assert_eq!(run.finish(), 0, "incline sim --live failed");
    let got = finish_client(c, &client_out);
    let r = read_json(&report);
    let (sim_s, wall_s) = (f(&r, &["sim_time_s"]), f(&r, &["wall_time_s"]));
    println!("sim --live: {sim_s:.2} s simulated in {wall_s:.2} s wall");
    // Paced: never faster than real time (a plain sim runs tens of times faster);
    // the estimator's warm-up before the mission (default 1 s) runs unpaced.
    let warmup_s = incline::config::Config::default().sim.estimator_warmup_s;
    assert!(
        wall_s >= sim_s - warmup_s - 0.05,
        "{wall_s} s wall for {sim_s} s"
    );
    let mut expected = vec![
        ("/truth", Some(500.0)),
        ("/truth/flat", Some(500.0)),
        ("/tether", Some(500.0)),
        ("/estimate", Some(500.0)),
        ("/motor_command", Some(500.0)),
        ("/control", Some(500.0)),
        ("/imu", Some(500.0)),
        ("/timing", Some(500.0)),
        ("/reference", Some(500.0)),
        ("/mocap", Some(120.0)),
        ("/tf", Some(50.0)),
        ("/scene/tether", Some(50.0)),
    ];
    expected.extend(SCENE.iter().map(|(t, _)| (*t, None)));
    assert_rates(&got, &expected);
    // The messages arrive as the run goes: the receive span is the wall time.
    let tf = &got["channels"]["/tf"];
    let recv_span = f(tf, &["last_recv_s"]) - f(tf, &["first_recv_s"]);
    assert!(recv_span > 0.5 * sim_s, "received over {recv_span} s");
}

/// `incline fly --live` beside `incline emulate` (two commands, free ports): the
/// flight's channels at their rates, and the 3D scene drawn from the estimate (a
/// vehicle has no ground truth): the last `/tf` is the last `/estimate`.
#[test]
fn fly_live_serves_the_flight_and_draws_the_scene_from_the_estimate() {
    let _one = serial();
    let _watchdog = watchdog("incline fly --live", 300);
    let d = dir();
    let port = || {
        std::net::UdpSocket::bind("127.0.0.1:0")
            .and_then(|u| u.local_addr())
            .unwrap()
            .port()
    };
    let (ap, mocap) = (port(), port());
    let (emu_report, fly_report, client_out) = (
        d.join("emu.json"),
        d.join("fly.json"),
        d.join("fly-client.json"),
    );
    // The emulator's output goes straight to the test's (nothing reads it here).
    let mut emu = Command::new(env!("CARGO_BIN_EXE_incline"))
        .args([
            "emulate",
            "--scenario",
            "landing",
            "--exit-when-done",
            "--report",
            s(&emu_report),
            "--set",
            &format!("emulate.autopilot_url=udpin:127.0.0.1:{ap}"),
            "--set",
            &format!("emulate.mocap_url=natnet://127.0.0.1:{mocap}"),
        ])
        .spawn()
        .expect("start incline emulate");
    let mut fly = Run::start(&[
        "fly",
        "--mission",
        "landing",
        "--report",
        s(&fly_report),
        "--set",
        &format!("bridge.autopilot_url=udpout:127.0.0.1:{ap}"),
        "--set",
        &format!("mocap.source=natnet://127.0.0.1:{mocap}"),
        "--live",
        "127.0.0.1:0",
    ]);
    let url = fly.live_url();
    let c = client(&url, 180.0, &client_out);
    assert_eq!(fly.finish(), 0, "incline fly --live failed");
    let emu_code = emu.wait().unwrap().code();
    assert_eq!(emu_code, Some(0), "incline emulate did not reach its end");
    let got = finish_client(c, &client_out);
    assert_eq!(got["closed_by_server"], true);
    let r = read_json(&fly_report);
    assert_eq!(r["success"], true, "{r}");
    assert_rates(
        &got,
        &[
            ("/estimate", Some(500.0)),
            ("/motor_command", Some(500.0)),
            ("/control", Some(500.0)),
            ("/imu", Some(500.0)),
            ("/controller_status", Some(500.0)),
            ("/mocap", Some(120.0)),
            ("/tf", Some(50.0)),
            ("/scene/vehicle_pose", Some(50.0)),
            ("/scene/tether", Some(50.0)),
            ("/scene/slope", Some(1.0)),
            ("/scene/vehicle", Some(1.0)),
            ("/phase/log", None),
        ],
    );
    // No truth on a vehicle: nothing on its channels, the scene follows the estimate.
    let chans = &got["channels"];
    assert_eq!(chans["/truth"]["count"].as_u64().unwrap_or(0), 0);
    let est = &chans["/estimate"]["last"]["pos_world_m"];
    let tf = &chans["/tf"]["last"]["translation"];
    for (i, k) in ["x", "y", "z"].iter().enumerate() {
        let (a, b) = (tf[k].as_f64().unwrap_or(f64::NAN), est[i].as_f64().unwrap());
        assert!((a - b).abs() < 0.01, "/tf {tf} vs /estimate {est}");
    }
    let tether = &chans["/scene/tether"]["last"]["entities"][0];
    assert!(tether["texts"][0]["text"].as_str().unwrap().ends_with(" N"));
    let l = &r["live"];
    println!("fly live report: {l}");
    assert!(l["logged"].as_u64() > Some(10_000), "{l}");
}

#[test]
fn bad_live_addresses_fail_with_a_clear_error_before_anything_runs() {
    let _one = serial();
    let out = Command::new(env!("CARGO_BIN_EXE_incline"))
        .args(["up", "--live", "localhost"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--live: bad address \"localhost\": no port"),
        "{err}"
    );
    // A port in use: the server cannot start and the sim does not run.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let out = Command::new(env!("CARGO_BIN_EXE_incline"))
        .args(["sim", "--live", &addr])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("cannot start the Foxglove WebSocket server"),
        "{err}"
    );
    assert!(!String::from_utf8_lossy(&out.stdout).contains("SUCCEEDED"));
}
