//! `incline emulate` and `incline fly --mission landing` as two separate commands
//! over a serial link (issue 13): each opens the slave of its own pseudo-terminal pair
//! by path as a real port (`serial:/dev/pts/N:921600`), and a relay in this test
//! carries the bytes between the two masters at the byte rate of 921600 baud 8N1
//! (92 160 bytes/s each way), with a 4 KiB buffer per direction like a UART's driver:
//! when it is full the relay stops reading, the writer's port fills and its writes
//! are refused in part (the bridge's transport queues the rest, never half a frame).
//! The relay also copies every byte each side wrote onto a pty of its own, from which
//! pymavlink (an independent MAVLink implementation) decodes the stream: every frame
//! the bridge (and the stand-in) reports having sent, none cut, none with a bad CRC.
//!
//! Link budget (incline_bridge::budget): companion → autopilot 500 Hz
//! SET_ACTUATOR_CONTROL_TARGET (57 bytes) + 120 Hz ATT_POS_MOCAP + HEARTBEAT +
//! TIMESYNC ≈ 35 kB/s of the 92 kB/s; autopilot → companion HIGHRES_IMU at 500 Hz
//! (≈ 38.5 kB/s) fits PX4's default share of half the line (46 kB/s; at most about
//! 590 Hz), 1000 Hz would not: the test asks for 500 Hz.

mod common;

use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::os::fd::{AsRawFd, FromRawFd};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::{assert_touchdown_within_issue_2_bounds, read_json, report_path, watchdog};
use serde_json::Value;

/// 921600 baud, 8N1: 10 bits a byte.
const LINE_BYTES_PER_S: f64 = 92_160.0;
/// Bytes a direction of the relay holds before it stops reading (a UART driver's
/// transmit buffer).
const UART_BUFFER: usize = 4096;
/// The HIGHRES_IMU rate the test asks for (fits PX4's half of the line).
const IMU_RATE_HZ: f64 = 500.0;

/// A raw, non-blocking pseudo-terminal pair: (master, slave kept open, slave path).
fn pty() -> (std::fs::File, std::fs::File, String) {
    let (mut m, mut s) = (0, 0);
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: openpty fills the two descriptors and the NUL-terminated name (128
    // bytes is above its documented maximum); null termios/winsize mean defaults.
    let rc = unsafe {
        libc::openpty(
            &mut m,
            &mut s,
            name.as_mut_ptr(),
            std::ptr::null(),
            std::ptr::null(),
        )
    };
    assert_eq!(rc, 0, "openpty: {}", std::io::Error::last_os_error());
    for fd in [m, s] {
        // SAFETY: fd is open; tio is fully written by tcgetattr before use. Raw from
        // the start: no echo of what the relay writes before a process opens it.
        unsafe {
            let mut tio: libc::termios = std::mem::zeroed();
            assert_eq!(libc::tcgetattr(fd, &mut tio), 0);
            libc::cfmakeraw(&mut tio);
            libc::cfsetispeed(&mut tio, libc::B921600);
            libc::cfsetospeed(&mut tio, libc::B921600);
            assert_eq!(libc::tcsetattr(fd, libc::TCSANOW, &tio), 0);
            let fl = libc::fcntl(fd, libc::F_GETFL);
            libc::fcntl(fd, libc::F_SETFL, fl | libc::O_NONBLOCK);
            // Not inherited by the processes the test starts: the tap's reader must
            // see the end of the stream when the relay closes the master.
            libc::fcntl(fd, libc::F_SETFD, libc::FD_CLOEXEC);
        }
    }
    // SAFETY: `name` is NUL-terminated by openpty.
    let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }
        .to_string_lossy()
        .into_owned();
    // SAFETY: the descriptors are open and owned by nobody else from here on.
    unsafe {
        (
            std::fs::File::from_raw_fd(m),
            std::fs::File::from_raw_fd(s),
            path,
        )
    }
}

/// One direction of the line: bytes read from `from`, written to `to` no faster
/// than the line rate.
struct Direction {
    queue: VecDeque<u8>,
    credit: f64,
    moved: u64,
    max_queue: usize,
    /// Times the relay stopped reading because the buffer was full.
    stalls: u64,
}

impl Direction {
    fn new() -> Self {
        Self {
            queue: VecDeque::with_capacity(UART_BUFFER),
            credit: 0.0,
            moved: 0,
            max_queue: 0,
            stalls: 0,
        }
    }

    /// Reads what fits the buffer; returns the bytes read.
    fn fill(&mut self, from: &mut std::fs::File, tap: Option<&mut Vec<u8>>) -> usize {
        let room = UART_BUFFER - self.queue.len();
        if room == 0 {
            self.stalls += 1;
            return 0;
        }
        let mut buf = [0u8; UART_BUFFER];
        match from.read(&mut buf[..room]) {
            Ok(n) => {
                self.queue.extend(&buf[..n]);
                self.max_queue = self.max_queue.max(self.queue.len());
                if let Some(t) = tap {
                    t.extend_from_slice(&buf[..n]);
                }
                n
            }
            Err(_) => 0,
        }
    }

    /// Writes what the line rate allows after `dt_s`.
    fn drain(&mut self, to: &mut std::fs::File, dt_s: f64) {
        // At most 1 ms of line time saved up: bytes leave at the line rate.
        self.credit = (self.credit + dt_s * LINE_BYTES_PER_S).min(LINE_BYTES_PER_S * 1e-3);
        let n = (self.credit as usize).min(self.queue.len());
        if n == 0 {
            return;
        }
        let chunk: Vec<u8> = self.queue.iter().take(n).copied().collect();
        if let Ok(k) = to.write(&chunk) {
            self.queue.drain(..k);
            self.credit -= k as f64;
            self.moved += k as u64;
        }
    }
}

#[derive(Default)]
struct RelayStats {
    to_autopilot_bytes: u64,
    from_autopilot_bytes: u64,
    to_autopilot_max_queue: usize,
    from_autopilot_max_queue: usize,
    to_autopilot_stalls: u64,
    tapped_bytes: u64,
    emu_tapped_bytes: u64,
    elapsed_s: f64,
}

/// A copy of one direction's bytes onto a pty master, for pymavlink.
struct Tap {
    master: std::fs::File,
    bytes: Vec<u8>,
    sent: usize,
}

impl Tap {
    fn new(master: std::fs::File) -> Self {
        Self {
            master,
            bytes: Vec::new(),
            sent: 0,
        }
    }
    fn write(&mut self) {
        if self.sent < self.bytes.len() {
            if let Ok(k) = self.master.write(&self.bytes[self.sent..]) {
                self.sent += k;
            }
        }
    }
}

/// Relays emulator (`a`) ↔ fly (`b`) at the line rate until `stop`, copying what
/// fly's bridge sent onto `tap` (closed at the end: the reader sees the end of the
/// stream).
fn relay(
    mut a: std::fs::File,
    mut b: std::fs::File,
    taps: [std::fs::File; 2],
    slaves: [std::fs::File; 2],
    gone: [Arc<AtomicBool>; 2],
    stop: Arc<AtomicBool>,
) -> RelayStats {
    let (mut to_ap, mut from_ap) = (Direction::new(), Direction::new());
    let mut taps = taps.map(Tap::new);
    let mut slaves = slaves;
    let start = Instant::now();
    let mut last = start;
    let mut last_byte = start;
    // After `stop`: until both lines are quiet (every byte written was carried).
    while !stop.load(Ordering::Relaxed)
        || !to_ap.queue.is_empty()
        || !from_ap.queue.is_empty()
        || last_byte.elapsed() < Duration::from_millis(300)
    {
        let mut fds = [
            libc::pollfd {
                fd: a.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            },
            libc::pollfd {
                fd: b.as_raw_fd(),
                events: libc::POLLIN,
                revents: 0,
            },
        ];
        // SAFETY: two valid pollfds for the duration of the call.
        unsafe { libc::poll(fds.as_mut_ptr(), 2, 1) };
        let n = to_ap.fill(&mut b, Some(&mut taps[0].bytes))
            + from_ap.fill(&mut a, Some(&mut taps[1].bytes));
        if n > 0 {
            last_byte = Instant::now();
        }
        // A side that exited still has its port read (as a powered autopilot or
        // companion does): the other side's frames never back up behind it.
        for (slave, gone) in slaves.iter_mut().zip(&gone) {
            if gone.load(Ordering::Relaxed) {
                let mut sink = [0u8; 4096];
                while matches!(slave.read(&mut sink), Ok(n) if n > 0) {}
            }
        }
        let now = Instant::now();
        let dt = now.duration_since(last).as_secs_f64();
        last = now;
        to_ap.drain(&mut a, dt);
        from_ap.drain(&mut b, dt);
        for t in &mut taps {
            t.write();
        }
    }
    // The rest of the taps (everything each side wrote), then close them.
    let by = Instant::now() + Duration::from_secs(10);
    while taps.iter().any(|t| t.sent < t.bytes.len()) && Instant::now() < by {
        for t in &mut taps {
            t.write();
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    // Let the readers take the last bytes before the masters go away.
    std::thread::sleep(Duration::from_millis(500));
    let [bridge_tap, emu_tap] = taps;
    RelayStats {
        to_autopilot_bytes: to_ap.moved,
        from_autopilot_bytes: from_ap.moved,
        to_autopilot_max_queue: to_ap.max_queue,
        from_autopilot_max_queue: from_ap.max_queue,
        to_autopilot_stalls: to_ap.stalls,
        tapped_bytes: bridge_tap.bytes.len() as u64,
        emu_tapped_bytes: emu_tap.bytes.len() as u64,
        elapsed_s: start.elapsed().as_secs_f64(),
    }
}

/// A command whose stdout lines are echoed and kept.
struct Proc {
    child: Child,
    lines: Arc<Mutex<Vec<String>>>,
    reader: Option<std::thread::JoinHandle<()>>,
}

impl Proc {
    fn start(tag: &'static str, args: &[String]) -> Proc {
        let mut child = Command::new(env!("CARGO_BIN_EXE_incline"))
            .args(args)
            // fly's timer baseline (2 s by default) in 0.5 s, as tests/live.rs runs
            // it: the pre-arm checks still wait for the estimator to converge, and
            // nothing here asserts the baseline.
            .env("INCLINE_UP_BASELINE_S", "0.5")
            .env_remove("INCLINE_UP_RESTART")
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

    /// The exit code once it exited.
    fn exited(&mut self) -> Option<i32> {
        self.child
            .try_wait()
            .unwrap()
            .map(|st| st.code().unwrap_or(-1))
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

fn u(v: &Value, k: &str) -> u64 {
    v[k].as_u64()
        .unwrap_or_else(|| panic!("{k} missing in {v}"))
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// pymavlink reading a tap (tests/serial_tap.py) until the relay closes it.
struct TapReader {
    child: Child,
    out: BufReader<std::process::ChildStdout>,
}

impl TapReader {
    fn start(path: &str) -> TapReader {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/serial_tap.py");
        let mut child = Command::new("python3")
            .arg(&script)
            .args([path, "240"])
            .stdout(Stdio::piped())
            .spawn()
            .expect("python3");
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        out.read_line(&mut line).unwrap();
        assert_eq!(line.trim(), "ready");
        TapReader { child, out }
    }

    /// Its JSON report line.
    fn report(&mut self) -> String {
        let mut line = String::new();
        self.out.read_line(&mut line).unwrap();
        let _ = self.child.wait();
        line
    }
}

impl Drop for TapReader {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn emulate_and_fly_land_within_issue_2_bounds_over_a_921600_baud_pty_and_pymavlink_reads_every_bridge_frame(
) {
    let ok = Command::new("python3")
        .args(["-c", "import pymavlink"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "pymavlink missing: `python3 scripts/python_deps.py` installs it; this test must not be skipped"
    );
    let _watchdog = watchdog("emulate+fly landing over a pty", 300);
    let (emu_master, emu_slave, emu_path) = pty();
    let (fly_master, fly_slave, fly_path) = pty();
    let (tap_master, _tap_slave, tap_path) = pty();
    let (emu_tap_master, _emu_tap_slave, emu_tap_path) = pty();

    // pymavlink on the taps first, so that they see the first bytes.
    let mut bridge_tap = TapReader::start(&tap_path);
    let mut emu_tap = TapReader::start(&emu_tap_path);

    let stop = Arc::new(AtomicBool::new(false));
    let (emu_gone, fly_gone) = (
        Arc::new(AtomicBool::new(false)),
        Arc::new(AtomicBool::new(false)),
    );
    let (relay_stop, gone) = (stop.clone(), [emu_gone.clone(), fly_gone.clone()]);
    let slaves = [
        emu_slave.try_clone().unwrap(),
        fly_slave.try_clone().unwrap(),
    ];
    let relay = std::thread::spawn(move || {
        relay(
            emu_master,
            fly_master,
            [tap_master, emu_tap_master],
            slaves,
            gone,
            relay_stop,
        )
    });

    let (emu_report, fly_report) = (
        report_path("emu-landing-serial"),
        report_path("fly-landing-serial"),
    );
    let mocap = free_udp_port();
    let emu_args = vec![
        "emulate".to_string(),
        "--scenario".into(),
        "landing".into(),
        "--exit-when-done".into(),
        "--report".into(),
        emu_report.display().to_string(),
        "--set".into(),
        format!("emulate.autopilot_url=serial:{emu_path}:921600"),
        "--set".into(),
        format!("emulate.mocap_url=natnet://127.0.0.1:{mocap}"),
    ];
    let fly_args = vec![
        "fly".to_string(),
        "--mission".into(),
        "landing".into(),
        "--report".into(),
        fly_report.display().to_string(),
        "--set".into(),
        format!("bridge.autopilot_url=serial:{fly_path}:921600"),
        "--set".into(),
        format!("bridge.imu_rate_hz={IMU_RATE_HZ}"),
        "--set".into(),
        format!("mocap.source=natnet://127.0.0.1:{mocap}"),
    ];
    let mut emu = Proc::start("emulate", &emu_args);
    let mut fly = Proc::start("fly", &fly_args);
    let (mut emu_code, mut fly_code) = (None, None);
    let by = Instant::now() + Duration::from_secs(200);
    while (emu_code.is_none() || fly_code.is_none()) && Instant::now() < by {
        if emu_code.is_none() {
            emu_code = emu.exited();
            emu_gone.store(emu_code.is_some(), Ordering::Relaxed);
        }
        if fly_code.is_none() {
            fly_code = fly.exited();
            fly_gone.store(fly_code.is_some(), Ordering::Relaxed);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let (emu_code, fly_code) = (emu.wait(1), fly.wait(1));
    stop.store(true, Ordering::Relaxed);
    let rs = relay.join().unwrap();
    let tap_line = bridge_tap.report();
    let emu_tap_line = emu_tap.report();
    eprintln!(
        "relay: {} bytes to the autopilot, {} from it in {:.1} s; largest buffer {} / {} bytes, {} stalls",
        rs.to_autopilot_bytes,
        rs.from_autopilot_bytes,
        rs.elapsed_s,
        rs.to_autopilot_max_queue,
        rs.from_autopilot_max_queue,
        rs.to_autopilot_stalls
    );
    eprintln!(
        "relay: companion → autopilot {:.0} bytes/s, autopilot → companion {:.0} bytes/s (line {LINE_BYTES_PER_S})",
        rs.to_autopilot_bytes as f64 / rs.elapsed_s,
        rs.from_autopilot_bytes as f64 / rs.elapsed_s
    );
    eprintln!("pymavlink on the bridge's stream: {}", tap_line.trim());
    eprintln!(
        "pymavlink on the autopilot's stream: {}",
        emu_tap_line.trim()
    );
    assert_eq!(fly_code, 0, "incline fly failed");
    assert_eq!(emu_code, 0, "incline emulate did not reach its end");
    assert!(fly.saw("pre-arm checks passed"));
    assert!(emu.saw("the plant is released"));

    // The touchdown, judged by the emulator's referee on the true plant.
    let e: Value = read_json(&emu_report);
    let o = &e["outcome"];
    assert_eq!(o["landed"], true, "{o}");
    let td = &o["touchdown"];
    eprintln!("touchdown over the pty: {td}");
    assert_touchdown_within_issue_2_bounds(td);
    let c = &e["counters"];
    assert_eq!(c["standin_imu_interval_us"], 2000, "{e}");
    // The stand-in read the bridge's stream whole: nothing malformed.
    assert_eq!(u(c, "standin_malformed"), 0, "{c}");
    // pymavlink decodes every frame the stand-in sent, none cut or bad.
    assert_eq!(u(c, "standin_sends_dropped"), 0, "{c}");
    assert_eq!(u(c, "standin_bytes_unsent_at_exit"), 0, "{c}");
    let t: Value = serde_json::from_str(emu_tap_line.trim()).expect("the tap's JSON report");
    assert_eq!(u(&t, "bytes"), rs.emu_tapped_bytes, "{t}");
    assert_eq!(u(&t, "frames"), u(c, "standin_frames_sent"), "{t} vs {c}");
    for k in ["bad", "crc_errors", "seq_gaps", "bytes_left_unparsed"] {
        assert_eq!(u(&t, k), 0, "{k}: {t}");
    }
    assert_eq!(
        t["names"]["HIGHRES_IMU"].as_u64(),
        Some(u(c, "standin_imu_sent")),
        "{t}"
    );

    let r: Value = read_json(&fly_report);
    assert_eq!(r["success"], true, "{r}");
    let b = &r["counters"]["bridge"];
    eprintln!("bridge counters: {b}");
    // The bridge decoded the autopilot's stream whole: no frame cut or bad.
    assert_eq!(u(b, "decode_malformed"), 0, "{b}");
    assert!(u(b, "decode_frames_ok") > 1000, "{b}");
    assert!(r["counters"]["estimator"]["imu_received"].as_u64().unwrap() > 1000);
    // Everything the bridge accepted went out: nothing dropped, nothing left queued.
    assert_eq!(u(b, "io_sends_dropped"), 0, "{b}");
    assert_eq!(u(b, "io_serial_frames_dropped_queue_full"), 0, "{b}");
    assert_eq!(u(b, "io_serial_bytes_unsent_at_exit"), 0, "{b}");

    // pymavlink decodes every frame the bridge reports having sent, none cut or bad.
    let t: Value = serde_json::from_str(tap_line.trim()).expect("the tap's JSON report");
    assert_eq!(u(&t, "bytes"), rs.tapped_bytes, "{t}");
    assert_eq!(u(&t, "frames"), u(b, "io_frames_sent"), "{t} vs {b}");
    for k in ["bad", "crc_errors", "seq_gaps", "bytes_left_unparsed"] {
        assert_eq!(u(&t, k), 0, "{k}: {t}");
    }
    assert_eq!(
        t["names"]["SET_ACTUATOR_CONTROL_TARGET"].as_u64(),
        Some(u(b, "setpoints_sent")),
        "{t}"
    );
    // The line rate held: neither direction above 921600 baud's bytes/s.
    assert!(rs.to_autopilot_bytes as f64 / rs.elapsed_s <= LINE_BYTES_PER_S);
}
