//! The `incline-bridge` process on real loopback sockets: motor commands published
//! over shared memory at 500 Hz reach the sim's stand-in ([`StandInSocket`]) as MAVLink,
//! which arms, enters OFFBOARD and follows them; when they stop, the bridge stops
//! forwarding and the stand-in's offboard-loss failsafe engages. pymavlink (nobody
//! here wrote it, tests/pymavlink/decode.py) checks the process's UDP output, signed
//! and unsigned; garbage sent to the process is dropped and counted.
//!
//! Each test has its own service prefix and UDP ports and a watchdog that kills the
//! bridge and aborts if the test hangs; the timing tests run one at a time. Times are
//! printed (`--nocapture`), asserts on them are gross only.

use std::io::{BufRead, BufReader};
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use incline::nodes::sim::StandInSocket;
use incline_bridge::codec::Px4Mode;
use incline_bridge::map::ThrottleMap;
use incline_bridge::standin::{OffboardLossAction, StandIn, StandInParams};
use incline_runtime::ipc::{self, Context};
use incline_runtime::msg::topics;
use incline_runtime::msg::{Header, ImuSample, LinkStatus, MotorCommand};
use incline_runtime::rt::{monotonic_ns, PeriodicLoop, RtConfig};
use incline_runtime::stats::Latency;
use serde_json::Value;

const MS: u64 = 1_000_000;

static SERIAL: Mutex<()> = Mutex::new(());

/// One timing test at a time on this 2-core machine.
fn serial() -> MutexGuard<'static, ()> {
    let guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // What killed earlier runs of these tests left behind (live runs are spared).
    let _ = ipc::cleanup_stale_runs("incline-bp");
    guard
}

/// Kills the registered processes and aborts the test binary when a test runs
/// longer than `limit` (a hang, not a slow machine: the limits are generous).
struct Watchdog {
    done: Arc<AtomicBool>,
    pids: Arc<Mutex<Vec<u32>>>,
}

impl Watchdog {
    fn new(test: &'static str, limit: Duration) -> Self {
        let done = Arc::new(AtomicBool::new(false));
        let pids = Arc::new(Mutex::new(Vec::<u32>::new()));
        let (d, p) = (done.clone(), pids.clone());
        std::thread::spawn(move || {
            let start = Instant::now();
            while !d.load(Ordering::SeqCst) {
                if start.elapsed() > limit {
                    eprintln!(
                        "watchdog: {test} still running after {limit:?}: killing and aborting"
                    );
                    for pid in p.lock().unwrap_or_else(|e| e.into_inner()).iter() {
                        signal(*pid, "KILL");
                    }
                    std::process::abort();
                }
                std::thread::sleep(Duration::from_millis(50));
            }
        });
        Self { done, pids }
    }

    fn watch(&self, pid: u32) {
        self.pids
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(pid);
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.done.store(true, Ordering::SeqCst);
    }
}

fn signal(pid: u32, sig: &str) {
    let _ = Command::new("kill")
        .arg(format!("-{sig}"))
        .arg(pid.to_string())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status();
}

fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(ipc::unique_prefix(&format!("incline-bp-{tag}")));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Waits for `cond`, polling every ms, failing with `what` after `limit`.
fn wait_for(what: &str, limit: Duration, mut cond: impl FnMut() -> bool) {
    let start = Instant::now();
    while !cond() {
        assert!(start.elapsed() < limit, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// The bridge process of one test.
struct BridgeProc {
    child: Child,
    dir: PathBuf,
    ready: Value,
}

impl BridgeProc {
    fn spawn(prefix: &str, dir: &Path, sets: &[String], wd: &Watchdog) -> Self {
        Self::spawn_with(prefix, dir, sets, &[], wd)
    }

    fn spawn_with(prefix: &str, dir: &Path, sets: &[String], args: &[&str], wd: &Watchdog) -> Self {
        let log = std::fs::File::create(dir.join("bridge.log")).unwrap();
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_incline-bridge"));
        cmd.args(["--prefix", prefix])
            .arg("--ready-file")
            .arg(dir.join("ready.json"))
            .arg("--timing-out")
            .arg(dir.join("timing.json"));
        for s in sets {
            cmd.args(["--set", s]);
        }
        cmd.args(args);
        let child = cmd
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("start incline-bridge");
        wd.watch(child.id());
        let mut p = Self {
            child,
            dir: dir.to_path_buf(),
            ready: Value::Null,
        };
        let ready_path = dir.join("ready.json");
        let start = Instant::now();
        loop {
            if let Some(v) = std::fs::read_to_string(&ready_path)
                .ok()
                .and_then(|s| serde_json::from_str::<Value>(&s).ok())
            {
                p.ready = v;
                break;
            }
            if let Some(status) = p.child.try_wait().unwrap() {
                panic!("incline-bridge exited before ready ({status}): {}", p.log());
            }
            assert!(
                start.elapsed() < Duration::from_secs(20),
                "incline-bridge not ready: {}",
                p.log()
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        p
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.dir.join("bridge.log")).unwrap_or_default()
    }

    /// The UDP port the process sends from (and receives on).
    fn local_port(&self) -> u16 {
        let addr = self.ready["local_addr"].as_str().unwrap();
        addr.rsplit(':').next().unwrap().parse().unwrap()
    }

    fn alive(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// SIGTERM, wait for the exit; returns the timing report.
    fn stop(mut self) -> Value {
        signal(self.child.id(), "TERM");
        let start = Instant::now();
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "incline-bridge ignores SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(5));
        };
        assert!(status.success(), "incline-bridge: {status}: {}", self.log());
        let text = std::fs::read_to_string(self.dir.join("timing.json"))
            .unwrap_or_else(|e| panic!("no timing report ({e}): {}", self.log()));
        serde_json::from_str(&text).unwrap()
    }
}

impl Drop for BridgeProc {
    /// After a failed assert: SIGTERM (a clean exit removes its iceoryx2 files), then
    /// SIGKILL if it does not go within 2 s.
    fn drop(&mut self) {
        if self.child.try_wait().ok().flatten().is_none() {
            signal(self.child.id(), "TERM");
            let start = Instant::now();
            while self.child.try_wait().ok().flatten().is_none() {
                if start.elapsed() > Duration::from_secs(2) {
                    let _ = self.child.kill();
                    let _ = self.child.wait();
                    break;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }
}

/// Rotor speeds commanded for a sample time (µs, what the wire carries): a slow
/// sweep between 30 % and 70 % of the map's speed range, different per rotor.
fn speeds_at(t_us: u64) -> [f64; 4] {
    let map = ThrottleMap::default();
    let (lo, hi) = (map.min_speed_radps, map.max_speed_radps);
    let t = t_us as f64 * 1e-6;
    std::array::from_fn(|i| {
        let x = 0.5 + 0.2 * (2.0 * std::f64::consts::PI * 0.7 * t + i as f64).sin();
        lo + (hi - lo) * x
    })
}

/// What the publisher thread did.
#[derive(Debug, Default, Clone, Copy)]
struct PublishLog {
    published: u64,
    skipped_deadlines: u64,
    last_publish_ns: u64,
}

/// The controller stand-in: MotorCommand at 500 Hz on shm until stopped.
struct Commands {
    stop: Arc<AtomicBool>,
    handle: JoinHandle<PublishLog>,
}

impl Commands {
    /// On the normal scheduler.
    fn start(prefix: &str) -> Self {
        Self::start_with(prefix, RtConfig::default())
    }

    /// As a controller runs: SCHED_FIFO 70 with the last 50 µs before each deadline
    /// spun (falls back to the normal scheduler where FIFO is refused).
    fn start_realtime(prefix: &str) -> Self {
        Self::start_with(prefix, RtConfig::realtime(70, None))
    }

    fn start_with(prefix: &str, rt: RtConfig) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let (s, prefix) = (stop.clone(), prefix.to_owned());
        let handle = std::thread::spawn(move || {
            let _rt = rt.apply();
            let ctx = Context::new(&prefix).unwrap();
            let mut publisher = ctx
                .publisher_for::<MotorCommand>(topics::MOTOR_COMMAND)
                .unwrap();
            let mut l = PeriodicLoop::with_config(Duration::from_millis(2), &rt);
            let mut log = PublishLog::default();
            while !s.load(Ordering::SeqCst) {
                let tick = l.wait_next();
                log.skipped_deadlines += tick.missed;
                let t = monotonic_ns();
                let cmd = MotorCommand {
                    header: Header {
                        sample_time_ns: t,
                        ..Header::default()
                    },
                    rotor_speed_radps: speeds_at(t / 1000),
                    armed: 1,
                    ..MotorCommand::default()
                };
                publisher.publish(cmd).unwrap();
                log.last_publish_ns = monotonic_ns();
                log.published += 1;
            }
            log
        });
        Self { stop, handle }
    }

    /// Asks the publisher to stop after its current tick (does not wait).
    fn request_stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
    }

    fn stop(self) -> PublishLog {
        self.request_stop();
        self.handle.join().unwrap()
    }
}

fn imu_at(t_ns: u64, k: u64) -> ImuSample {
    ImuSample {
        header: Header {
            sample_time_ns: t_ns,
            ..Header::default()
        },
        gyro_body_radps: [0.5, -0.25, (k % 1000) as f64 * 1e-3],
        accel_body_mps2: [0.0, 0.0, -9.81],
    }
}

#[test]
fn stand_in_arms_and_follows_the_bridge_process_then_fails_safe_when_commands_stop() {
    let _serial = serial();
    let wd = Watchdog::new("stand_in_follows", Duration::from_secs(90));
    let prefix = ipc::unique_prefix("incline-bp-standin");
    let dir = temp_dir("standin");
    // The lenient stand-in: this test times its all-motors descend failsafe.
    let params = StandInParams {
        autopilot_url: "udpin:127.0.0.1:0".into(),
        ..StandInParams::lenient()
    };
    let loss_timeout_ns = (params.offboard_loss_timeout_s * 1e9) as u64;
    let descend = params.map.speed(params.descend_throttle);
    let mut link = StandInSocket::open(params).unwrap();
    let port = link.local_addr().unwrap().port();
    // Publisher and bridge on SCHED_FIFO as `incline up` runs them; the stand-in
    // (this thread) on the normal scheduler.
    let bridge = BridgeProc::spawn_with(
        &prefix,
        &dir,
        &[format!("bridge.autopilot_url=\"udpout:127.0.0.1:{port}\"")],
        &["--rt-priority", "60"],
        &wd,
    );
    let ctx = Context::new(&prefix).unwrap();
    let mut imu_in = ctx
        .subscriber_for::<ImuSample>(topics::IMU, Duration::from_millis(100))
        .unwrap();
    let mut status_in = ctx
        .subscriber_for::<LinkStatus>(topics::LINK_STATUS, Duration::from_millis(500))
        .unwrap();

    let t0 = monotonic_ns();
    let commands = Commands::start_realtime(&prefix);
    let mut imu_k = 0u64;
    let mut next_imu_ns = t0;
    // Runs the sim side until `until(link)`, for at most `limit`; the closure also
    // sees every new setpoint (receive time, its sample time in µs).
    let mut run = |link: &mut StandInSocket,
                   limit: Duration,
                   on_setpoint: &mut dyn FnMut(&StandInSocket, u64, u64),
                   until: &mut dyn FnMut(&StandInSocket) -> bool| {
        let start = Instant::now();
        let mut last_usec = link.state().setpoint_time_usec;
        while start.elapsed() < limit {
            link.wait_readable(Duration::from_millis(1));
            let now = monotonic_ns();
            link.poll(now);
            if now >= next_imu_ns {
                imu_k += 1;
                link.on_imu(now, &imu_at(now, imu_k));
                next_imu_ns += 2 * MS;
            }
            let usec = link.state().setpoint_time_usec;
            if usec != last_usec {
                last_usec = usec;
                on_setpoint(link, now, usec);
            }
            if until(link) {
                return true;
            }
        }
        false
    };

    // 1. The bridge streams, then OFFBOARD, then arms.
    let engaged = run(
        &mut link,
        Duration::from_secs(15),
        &mut |_, _, _| {},
        &mut |l| {
            let s = l.state();
            s.armed && s.mode == Px4Mode::Offboard && l.rotor_command().is_some()
        },
    );
    let armed_after_s = (monotonic_ns() - t0) as f64 * 1e-9;
    assert!(
        engaged,
        "stand-in never armed in OFFBOARD: {:?}",
        link.state()
    );

    // 2. For 1.5 s the rotors follow the published speeds.
    let mut latency = Latency::default();
    let (mut checked, mut worst_rel) = (0u64, 0.0f64);
    run(
        &mut link,
        Duration::from_millis(1500),
        &mut |l, now, usec| {
            latency.record_span(usec * 1000, now);
            let got = l.rotor_command().unwrap();
            let want = speeds_at(usec);
            for (g, w) in got.iter().zip(want) {
                worst_rel = worst_rel.max((g - w).abs() / w);
            }
            checked += 1;
        },
        &mut |_| false,
    );
    assert!(checked > 500, "only {checked} setpoints in 1.5 s");
    assert!(
        worst_rel <= 1e-6,
        "rotor speeds off by {worst_rel:e} relative"
    );
    let s = link.state();
    assert!(s.armed && s.mode == Px4Mode::Offboard && s.failsafe.is_none());

    // The IMU came back through the bridge to shm, and the link status says armed.
    let imu = imu_in
        .latest()
        .unwrap()
        .expect("no IMU from the bridge on shm");
    assert_eq!(imu.msg.gyro_body_radps[..2], [0.5, -0.25]);
    assert!(
        imu_in.last_seq() > 500,
        "IMU samples on shm: {}",
        imu_in.last_seq()
    );
    assert!((imu.msg.accel_body_mps2[2] + 9.81).abs() < 1e-5);
    let imu_published = imu_in.last_seq();
    let status = status_in.latest().unwrap().expect("no link status").msg;
    assert_eq!((status.armed, status.offboard, status.link_lost), (1, 1, 0));
    assert!(
        status.timesync_rtt_ns > 0,
        "no TIMESYNC round trip: {status:?}"
    );
    assert_eq!(status.frames_dropped, 0);

    // 3. The controller stops: forwarding stops, the failsafe engages.
    // Keep serving the socket while the publisher winds down, so receive times stay
    // exact; its last publish time is known once it has stopped.
    commands.request_stop();
    let failsafe = run(
        &mut link,
        Duration::from_secs(5),
        &mut |_, _, _| {},
        &mut |l| l.state().failsafe.is_some(),
    );
    assert!(failsafe, "no failsafe: {:?}", link.state());
    let log = commands.stop();
    let stopped_ns = log.last_publish_ns;
    let s = link.state();
    let fs = s.failsafe.unwrap();
    let last_sp = s.last_setpoint_ns.unwrap();
    assert_eq!(fs.action, OffboardLossAction::Descend);
    assert_eq!(link.rotor_command(), Some([descend; 4]));
    // Nothing more arrives (the bridge's watchdog holds).
    run(
        &mut link,
        Duration::from_millis(300),
        &mut |_, _, _| {},
        &mut |_| false,
    );
    assert_eq!(link.state().last_setpoint_ns, Some(last_sp));
    let forwarding_stopped_ms = last_sp.saturating_sub(stopped_ns) as f64 / 1e6;
    let failsafe_after_ms = fs.engaged_ns.saturating_sub(stopped_ns) as f64 / 1e6;
    assert!(
        last_sp < stopped_ns + 100 * MS,
        "setpoints went on after the stop"
    );
    assert!(fs.engaged_ns >= last_sp + loss_timeout_ns);

    let timing = bridge.stop();
    let wd_events = timing["watchdog_events"].as_array().unwrap();
    assert!(
        !wd_events.is_empty(),
        "bridge watchdog never engaged: {timing}"
    );
    let stale_ms = wd_events.last().unwrap()["after_last_command_ms"]
        .as_f64()
        .unwrap();
    assert!(
        (6.0..200.0).contains(&stale_ms),
        "stale after {stale_ms} ms"
    );
    drop((imu_in, status_in, ctx));

    let l = latency.summary();
    let hop = &timing["motor_command_to_udp_send_us"]["receive_minus_publish"];
    let rtt = &timing["timesync_rtt_us"];
    let wake = &timing["event_loop"]["wakeup_lateness_us"];
    let compute = &timing["event_loop"]["compute_us"];
    println!(
        "  bridge: publish → wake-up p50 {} µs, p99 {} µs; wake-up → end of loop body p50 {} µs, p99 {} µs",
        wake["p50"], wake["p99"], compute["p50"], compute["p99"]
    );
    println!(
        "bridge process → stand-in: armed in OFFBOARD after {armed_after_s:.2} s; {checked} setpoints \
         checked, worst relative speed error {worst_rel:.1e}; publisher {} commands, {} skipped \
         deadlines; IMU samples published on shm by the bridge {imu_published}",
        log.published, log.skipped_deadlines
    );
    println!(
        "MAVLink hop, MotorCommand sample → stand-in receive: p50 {:.1} µs, p99 {:.1} µs, max {:.1} µs (n = {})",
        l.p50, l.p99, l.max, l.count
    );
    println!(
        "  of which shm publish → UDP send in the bridge: p50 {} µs, p99 {} µs; TIMESYNC RTT p50 {} µs, max {} µs (n = {})",
        hop["p50"], hop["p99"], rtt["p50"], rtt["max"], rtt["count"]
    );
    println!(
        "commands stopped: last setpoint at the stand-in {forwarding_stopped_ms:.2} ms after the last \
         publish; bridge watchdog stale after {stale_ms:.1} ms; stand-in failsafe (descend) engaged \
         {failsafe_after_ms:.1} ms after the last publish"
    );
    assert!(ipc::leftover_files(&prefix).unwrap().is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

fn script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/pymavlink/decode.py")
}

fn python() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

/// decode.py listening on a free port.
struct PyListener {
    child: Child,
    port: u16,
}

impl PyListener {
    fn start(args: &[&str], wd: &Watchdog) -> Self {
        let ok = Command::new(python())
            .args(["-c", "import pymavlink"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        assert!(
            ok,
            "pymavlink is not available to `{}` (python3 -m pip install pymavlink; \
             scripts/python_deps.py installs it): this test must not be skipped",
            python()
        );
        let port = UdpSocket::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let mut child = Command::new(python())
            .arg(script())
            .args([
                "udp",
                "--port",
                &port.to_string(),
                "--duration",
                "30",
                "--idle",
                "0.8",
            ])
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("run python3");
        wd.watch(child.id());
        let mut err = BufReader::new(child.stderr.take().unwrap());
        let mut line = String::new();
        err.read_line(&mut line).unwrap();
        assert_eq!(line.trim(), "READY", "decode.py did not start: {line}");
        Self { child, port }
    }

    fn report(self) -> Value {
        let out = self.child.wait_with_output().unwrap();
        serde_json::from_slice(&out.stdout)
            .unwrap_or_else(|e| panic!("no report from decode.py: {e}"))
    }
}

/// Runs the bridge process towards `port` with 500 Hz commands for `duration`;
/// returns its timing report and the publisher's log.
fn bridge_to(
    port: u16,
    extra: &[String],
    duration: Duration,
    wd: &Watchdog,
    tag: &str,
) -> (Value, PublishLog) {
    let prefix = ipc::unique_prefix(&format!("incline-bp-{tag}"));
    let dir = temp_dir(tag);
    let mut sets = vec![format!("bridge.autopilot_url=\"udpout:127.0.0.1:{port}\"")];
    sets.extend_from_slice(extra);
    // Both sides as `incline up` runs them (FIFO), so the rate is theirs, not the
    // load of whatever else this machine runs.
    let mut bridge = BridgeProc::spawn_with(&prefix, &dir, &sets, &["--rt-priority", "60"], wd);
    let commands = Commands::start_realtime(&prefix);
    std::thread::sleep(duration);
    let log = commands.stop();
    assert!(bridge.alive());
    let timing = bridge.stop();
    let _ = std::fs::remove_dir_all(&dir);
    (timing, log)
}

fn frames_in(report: &Value) -> u64 {
    report["types"]
        .as_object()
        .unwrap()
        .values()
        .map(|t| t["count"].as_u64().unwrap())
        .sum()
}

#[test]
fn pymavlink_hears_the_bridge_process_at_500_hz_with_heartbeat_and_no_gaps() {
    let _serial = serial();
    let wd = Watchdog::new("pymavlink_500hz", Duration::from_secs(90));
    let listener = PyListener::start(&[], &wd);
    let (timing, log) = bridge_to(listener.port, &[], Duration::from_millis(3500), &wd, "py");
    let r = listener.report();
    let sp = &r["types"]["SET_ACTUATOR_CONTROL_TARGET"];
    let rate = sp["rate_hz"].as_f64().unwrap();
    println!(
        "pymavlink: SET_ACTUATOR_CONTROL_TARGET {} at {rate:.2} Hz from {} published commands \
         ({} skipped deadlines); HEARTBEAT {} at {} Hz; TIMESYNC {}",
        sp["count"],
        log.published,
        log.skipped_deadlines,
        r["types"]["HEARTBEAT"]["count"],
        r["types"]["HEARTBEAT"]["rate_hz"],
        r["types"]["TIMESYNC"]["count"]
    );
    assert!((rate - 500.0).abs() <= 5.0, "setpoint rate {rate} Hz: {r}");
    assert_eq!(sp["ids"], serde_json::json!(["1/191"]));
    assert_eq!(sp["count"], timing["setpoints_sent"]);
    let forwarded = sp["count"].as_u64().unwrap();
    assert!(
        forwarded * 100 >= log.published * 99,
        "{forwarded} of {} commands forwarded",
        log.published
    );
    let hb = &r["types"]["HEARTBEAT"];
    assert!(hb["count"].as_u64().unwrap() >= 3, "{r}");
    assert!((hb["rate_hz"].as_f64().unwrap() - 1.0).abs() < 0.02, "{r}");
    assert_eq!(hb["ids"], serde_json::json!(["1/191"]));
    assert_eq!(r["sequence_gaps"], 0, "{r}");
    assert_eq!(r["bad_crc"], 0);
    assert_eq!(r["bad_other"], 0);
    assert_eq!(
        frames_in(&r),
        timing["io"]["frames_sent"].as_u64().unwrap(),
        "lost on loopback: {r}"
    );
}

#[test]
fn pymavlink_accepts_the_signed_process_stream_with_the_key_and_rejects_it_with_a_wrong_one() {
    let _serial = serial();
    let wd = Watchdog::new("pymavlink_signed", Duration::from_secs(90));
    let dir = temp_dir("key");
    let key_hex = "5a".repeat(32);
    let key_file = dir.join("signing.key");
    std::fs::write(&key_file, format!("{key_hex}\n")).unwrap();
    let wrong = "a5".repeat(32);
    let listener = PyListener::start(&["--key", &key_hex, "--also-key", &wrong], &wd);
    let (timing, _) = bridge_to(
        listener.port,
        &[format!(
            "bridge.signing_key_file=\"{}\"",
            key_file.display()
        )],
        Duration::from_millis(1500),
        &wd,
        "pysigned",
    );
    let r = listener.report();
    let sent = timing["io"]["frames_sent"].as_u64().unwrap();
    assert_eq!(timing["signing"], true);
    assert!(sent > 500, "{timing}");
    assert_eq!(r["goodsig_count"].as_u64(), Some(sent), "{r}");
    assert_eq!(r["badsig_count"], 0, "{r}");
    assert_eq!(r["sequence_gaps"], 0, "{r}");
    let signed: u64 = r["types"]
        .as_object()
        .unwrap()
        .values()
        .map(|t| t["signed"].as_u64().unwrap())
        .sum();
    assert_eq!(signed, sent);
    assert_eq!(
        r["also_key"]["accepted"], 0,
        "wrong key accepted frames: {r}"
    );
    assert_eq!(r["also_key"]["badsig_count"].as_u64(), Some(sent), "{r}");
    println!(
        "signed: {sent} frames, all accepted with the key, all {} refused with a wrong one",
        r["also_key"]["badsig_count"]
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Deterministic bytes (xorshift64*).
struct Noise(u64);

impl Noise {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

#[test]
fn garbage_truncated_and_wrong_crc_datagrams_are_dropped_and_counted_and_the_process_lives() {
    let _serial = serial();
    let wd = Watchdog::new("garbage", Duration::from_secs(60));
    let prefix = ipc::unique_prefix("incline-bp-garbage");
    let dir = temp_dir("garbage");
    let autopilot = UdpSocket::bind("127.0.0.1:0").unwrap();
    let ap_port = autopilot.local_addr().unwrap().port();
    let mut bridge = BridgeProc::spawn(
        &prefix,
        &dir,
        &[format!(
            "bridge.autopilot_url=\"udpout:127.0.0.1:{ap_port}\""
        )],
        &wd,
    );
    let to = format!("127.0.0.1:{}", bridge.local_port());
    let ctx = Context::new(&prefix).unwrap();
    let mut imu_in = ctx
        .subscriber_for::<ImuSample>(topics::IMU, Duration::from_secs(10))
        .unwrap();
    let mut status_in = ctx
        .subscriber_for::<LinkStatus>(topics::LINK_STATUS, Duration::from_secs(10))
        .unwrap();

    // Valid frames from a stand-in (system 1) and from a stranger (system 42); the
    // lenient stand-in sends a HIGHRES_IMU for every sample.
    let mut ap = StandIn::new(StandInParams::lenient());
    let mut stranger = StandIn::new(StandInParams {
        system_id: 42,
        ..StandInParams::lenient()
    });
    let valid = |s: &mut StandIn, t_ns: u64| -> Vec<Vec<u8>> {
        s.on_imu(t_ns, &imu_at(t_ns, 1));
        s.tick(t_ns).frames().map(|f| f.to_vec()).collect()
    };
    let first = valid(&mut ap, 0); // heartbeat + HIGHRES_IMU
    assert_eq!(first.len(), 2);
    let mut noise = Noise(0x1ac3_55e1_0f00_d001);
    let mut sent_valid_imu = 0u64;
    let mut n_garbage = 0u64;
    let mut n_truncated = 0u64;
    let mut n_bad_crc = 0u64;
    let mut n_valid_frames = 0u64;
    let mut n_stranger_frames = 0u64;
    let send = |b: &[u8]| {
        autopilot.send_to(b, &to).unwrap();
    };
    for f in &first {
        send(f);
        n_valid_frames += 1;
    }
    sent_valid_imu += 1;
    for round in 1..=40u64 {
        let t = round * 10 * MS;
        // Random bytes of random length.
        for _ in 0..5 {
            let n = 1 + (noise.next() % 280) as usize;
            let mut g = noise.bytes(n);
            if round % 2 == 0 {
                g[0] = 0xFD; // looks like MAVLink 2
            }
            send(&g);
            n_garbage += 1;
        }
        let frames = valid(&mut ap, t);
        let imu = frames.last().unwrap();
        // Truncated copies.
        let cut = 1 + (noise.next() as usize % (imu.len() - 1));
        send(&imu[..cut]);
        n_truncated += 1;
        // Wrong CRC (last byte) and a flipped payload byte.
        let mut bad = imu.clone();
        *bad.last_mut().unwrap() ^= 0x5A;
        send(&bad);
        let mut bad = imu.clone();
        bad[12] ^= 0x01;
        send(&bad);
        n_bad_crc += 2;
        // A valid frame from a system that is not the autopilot: ignored.
        for f in valid(&mut stranger, t) {
            send(&f);
            n_stranger_frames += 1;
        }
        // And the real one.
        for f in &frames {
            send(f);
            n_valid_frames += 1;
        }
        sent_valid_imu += 1;
        std::thread::sleep(Duration::from_millis(2));
    }
    let must_drop = n_garbage + n_truncated + n_bad_crc;
    let mut last = LinkStatus::default();
    wait_for(
        "frames_dropped to count everything",
        Duration::from_secs(10),
        || {
            if let Ok(Some(s)) = status_in.latest() {
                last = s.msg;
            }
            last.frames_dropped >= must_drop
                && last.frames_received >= n_valid_frames + n_stranger_frames
        },
    );
    assert!(bridge.alive(), "the bridge died: {}", bridge.log());
    assert_eq!(
        last.link_lost, 0,
        "the autopilot's heartbeats were not seen: {last:?}"
    );
    wait_for(
        "the valid IMU samples on shm",
        Duration::from_secs(5),
        || {
            imu_in.drain().unwrap();
            imu_in.last_seq() >= sent_valid_imu
        },
    );
    std::thread::sleep(Duration::from_millis(50));
    imu_in.drain().unwrap();
    assert_eq!(
        imu_in.last_seq(),
        sent_valid_imu,
        "IMU from garbage or the stranger"
    );
    let timing = bridge.stop();
    let d = &timing["decode"];
    println!(
        "garbage test: sent {n_garbage} random, {n_truncated} truncated, {n_bad_crc} wrong-CRC \
         datagrams and {sent_valid_imu} valid IMU frames; dropped {} (bad_magic {}, truncated {}, \
         bad_crc {}, unknown_msg_id {}, bad_payload {}), frames ok {}, other systems {}",
        d["malformed"],
        d["bad_magic"],
        d["truncated"],
        d["bad_crc"],
        d["unknown_msg_id"],
        d["bad_payload"],
        d["frames_ok"],
        timing["wrong_system_frames"]
    );
    assert!(d["truncated"].as_u64().unwrap() >= n_truncated, "{d}");
    assert!(d["bad_crc"].as_u64().unwrap() >= n_bad_crc, "{d}");
    assert_eq!(
        timing["wrong_system_frames"].as_u64(),
        Some(n_stranger_frames)
    );
    drop((imu_in, status_in, ctx));
    assert!(ipc::leftover_files(&prefix).unwrap().is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_bridge_config_exits_2_naming_the_key() {
    let out = Command::new(env!("CARGO_BIN_EXE_incline-bridge"))
        .args([
            "--prefix",
            "incline-bp-badcfg",
            "--set",
            "bridge.command_timeout_s=-1",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("bridge.command_timeout_s"));
    let out = Command::new(env!("CARGO_BIN_EXE_incline-bridge"))
        .args([
            "--prefix",
            "incline-bp-badcfg",
            "--set",
            "bridge.no_such_key=1",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("bridge.no_such_key"));
}

/// Serves `link` for up to `limit` or until `until` holds; true when it did.
fn serve(
    link: &mut StandInSocket,
    limit: Duration,
    until: impl Fn(&StandInSocket) -> bool,
) -> bool {
    let start = Instant::now();
    let mut next_imu_ns = monotonic_ns();
    while start.elapsed() < limit {
        link.wait_readable(Duration::from_millis(1));
        let now = monotonic_ns();
        link.poll(now);
        if now >= next_imu_ns {
            link.on_imu(now, &imu_at(now, 0));
            next_imu_ns += 2 * MS;
        }
        if until(link) {
            return true;
        }
    }
    false
}

#[test]
fn signed_bridge_process_drives_a_signed_stand_in_and_refuses_an_unsigned_one() {
    let _serial = serial();
    let wd = Watchdog::new("signed_standin", Duration::from_secs(90));
    let dir = temp_dir("signed-standin");
    let key_file = dir.join("signing.key");
    std::fs::write(&key_file, "c3".repeat(32)).unwrap();
    let key_set = format!("bridge.signing_key_file=\"{}\"", key_file.display());
    let armed_offboard = |l: &StandInSocket| l.state().armed && l.state().mode == Px4Mode::Offboard;

    // The stand-in of the run's config signs with the same key: it arms.
    let cfg = incline::config::Config::load(
        None,
        &[
            "sim.autopilot_url=\"udpin:127.0.0.1:0\"".to_string(),
            key_set.clone(),
        ],
    )
    .unwrap();
    let mut link = StandInSocket::from_config(&cfg).unwrap();
    let port = link.local_addr().unwrap().port();
    let prefix = ipc::unique_prefix("incline-bp-signed");
    let bridge = BridgeProc::spawn(
        &prefix,
        &dir,
        &[
            format!("bridge.autopilot_url=\"udpout:127.0.0.1:{port}\""),
            key_set.clone(),
        ],
        &wd,
    );
    let commands = Commands::start(&prefix);
    assert!(
        serve(&mut link, Duration::from_secs(15), armed_offboard),
        "signed stand-in did not arm: {:?}",
        link.state()
    );
    assert_eq!(link.standin().decode_stats().malformed(), 0);
    commands.stop();
    let timing = bridge.stop();
    assert_eq!(timing["decode"]["malformed"], 0, "{timing}");
    assert_eq!(timing["link_lost"], false);

    // A stand-in without the key: its unsigned frames are refused, the link stays lost
    // and nothing is armed.
    let mut unsigned = StandInSocket::open(StandInParams {
        autopilot_url: "udpin:127.0.0.1:0".into(),
        ..StandInParams::default()
    })
    .unwrap();
    let port = unsigned.local_addr().unwrap().port();
    let prefix = ipc::unique_prefix("incline-bp-unsigned");
    let _ = std::fs::remove_file(dir.join("ready.json"));
    let bridge = BridgeProc::spawn(
        &prefix,
        &dir,
        &[
            format!("bridge.autopilot_url=\"udpout:127.0.0.1:{port}\""),
            key_set,
        ],
        &wd,
    );
    let commands = Commands::start(&prefix);
    assert!(!serve(
        &mut unsigned,
        Duration::from_millis(2500),
        armed_offboard
    ));
    commands.stop();
    let timing = bridge.stop();
    let rejected = timing["decode"]["unsigned_rejected"].as_u64().unwrap();
    assert!(rejected > 100, "{timing}");
    assert_eq!(timing["decode"]["frames_ok"], 0, "{timing}");
    assert_eq!(timing["link_lost"], true);
    assert_eq!(timing["imu_received"], 0);
    println!("signing on: signed stand-in armed; unsigned stand-in: {rejected} frames refused, link lost");
    let _ = std::fs::remove_dir_all(&dir);
}
