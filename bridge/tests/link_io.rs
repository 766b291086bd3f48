//! The bridge's IO rules with real descriptors: spoofed and garbage frames from other
//! sources change nothing (in memory: every id but the autopilot's; on loopback UDP:
//! the connected socket drops even perfect autopilot HEARTBEATs from another port),
//! and serial over a pseudo-terminal pair at 921600 baud with a byte-rate limit:
//! frames cut at arbitrary points decode exactly once, partial writes never leave half
//! a frame, and pymavlink reads every frame the bridge writes.

mod harness;

use std::io::Write as _;
use std::net::UdpSocket;
use std::os::fd::FromRawFd;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use harness::{Harness, HOVER, MS};
use incline_bridge::codec::{self, Encoder, Px4Mode, StreamDecoder, MAX_FRAME_LEN};
use incline_bridge::link::{BridgeParams, Sequence};
use incline_bridge::standin::StandInParams;
use incline_bridge::transport::Transport;
use mavlink::dialects::common::{MavCmd, MavResult, MavState};
use rand::{Rng, RngCore, SeedableRng};

/// One spoofed or garbage datagram.
fn spoof(rng: &mut rand_chacha::ChaCha8Rng, buf: &mut Vec<u8>) {
    buf.clear();
    let mut frame = [0u8; MAX_FRAME_LEN];
    let mut put = |enc: &mut Encoder, msg: &mavlink::dialects::common::MavMessage| {
        let n = enc.encode(msg, 0, &mut frame).unwrap();
        buf.extend_from_slice(&frame[..n]);
    };
    let compid = rng.random_range(2..=255u8);
    match rng.random_range(0..6) {
        // The autopilot's sysid, another compid: "disarmed, POSCTL".
        0 | 1 => put(
            &mut Encoder::new(1, compid),
            &codec::heartbeat_px4(Px4Mode::Posctl, false, MavState::MAV_STATE_STANDBY),
        ),
        // Another system claiming to be an autopilot.
        2 => put(
            &mut Encoder::new(rng.random_range(2..=255u8), 1),
            &codec::heartbeat_px4(Px4Mode::AutoLand, false, MavState::MAV_STATE_CRITICAL),
        ),
        // ACKs "rejecting" our commands, from another component.
        3 => put(
            &mut Encoder::new(1, compid),
            &codec::command_ack(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                MavResult::MAV_RESULT_DENIED,
                1,
                191,
            ),
        ),
        // Autopilot-id frames with a flipped bit (CRC fails).
        4 => {
            put(
                &mut Encoder::new(1, 1),
                &codec::heartbeat_px4(Px4Mode::Posctl, false, MavState::MAV_STATE_STANDBY),
            );
            let i = rng.random_range(1..buf.len());
            buf[i] ^= 1 << rng.random_range(0..8);
        }
        _ => {
            let n = rng.random_range(1..300);
            buf.resize(n, 0);
            rng.fill_bytes(buf);
        }
    }
}

#[test]
fn spoofed_heartbeat_from_wrong_compid_changes_nothing() {
    let mut h = Harness::new(BridgeParams::default(), StandInParams::default());
    h.run(1500 * MS, HOVER, true, true);
    assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5900f);
    let mut buf = Vec::with_capacity(512);
    let mut injected = 0u64;
    let before = h.bridge.stats();
    let malformed_before = h.bridge.decode_stats().malformed();
    // 10 s of tethered flight with 10 spoofed datagrams per 0.5 ms step: 200 000.
    let t_end = h.t + 10_000 * MS;
    while h.t < t_end {
        for _ in 0..10 {
            spoof(&mut rng, &mut buf);
            h.bridge.on_datagram(h.t, &buf, |_| {});
            injected += 1;
        }
        h.run(h.t + harness::STEP_NS, HOVER, true, true);
        assert!(
            matches!(h.bridge.sequence(), Sequence::Active { .. }),
            "at {}: {:?}",
            h.t,
            h.bridge.sequence()
        );
    }
    let s = h.bridge.stats();
    let dropped = (s.wrong_component_frames - before.wrong_component_frames)
        + (s.wrong_system_frames - before.wrong_system_frames)
        + (h.bridge.decode_stats().malformed() - malformed_before);
    assert!(injected >= 100_000);
    assert!(
        dropped >= injected * 6 / 10,
        "{dropped} of {injected} counted"
    );
    assert_eq!(s.takeovers, 0);
    assert!(!h.bridge.link_lost());
    let st = h.standin.state();
    assert!(st.armed && st.mode == Px4Mode::Offboard && st.failsafe.is_none());
    // The landing completes: motors cut, PX4's land detector, disarmed.
    let t0 = h.t;
    h.run(t0 + 4000 * MS, HOVER, false, true);
    assert_eq!(h.bridge.sequence(), Sequence::Idle);
    assert!(!h.standin.state().armed);
    eprintln!(
        "{injected} spoofed/garbage datagrams: {} wrong component, {} wrong system, {} malformed; no state change",
        s.wrong_component_frames, s.wrong_system_frames, h.bridge.decode_stats().malformed()
    );
}

#[test]
fn connected_udp_drops_perfect_autopilot_heartbeats_from_another_source() {
    let ap = UdpSocket::bind("127.0.0.1:0").unwrap();
    let ap_addr = ap.local_addr().unwrap();
    let mut bridge = Transport::open(&format!("udpout:{ap_addr}")).unwrap();
    assert!(bridge.is_connected());
    let bridge_addr = bridge.local_addr().unwrap();
    let mut frame = [0u8; MAX_FRAME_LEN];
    // A perfect autopilot heartbeat (sysid 1, compid 1) from a stranger's port.
    let n = Encoder::new(1, 1)
        .encode(
            &codec::heartbeat_px4(Px4Mode::Posctl, false, MavState::MAV_STATE_STANDBY),
            0,
            &mut frame,
        )
        .unwrap();
    let stranger = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut garbage = Vec::new();
    let mut buf = vec![0u8; 2048];
    let mut received = 0u64;
    for i in 0..100_000u32 {
        if i % 2 == 0 {
            stranger.send_to(&frame[..n], bridge_addr).unwrap();
        } else {
            spoof(&mut rng, &mut garbage);
            stranger.send_to(&garbage, bridge_addr).unwrap();
        }
        if i % 1000 == 0 {
            // The autopilot's own datagram gets through.
            ap.send_to(b"from the peer", bridge_addr).unwrap();
            while let Some(k) = bridge
                .recv(&mut buf, Some(Duration::from_millis(50)))
                .unwrap()
            {
                assert_eq!(&buf[..k], b"from the peer");
                received += 1;
                if bridge.recv(&mut buf, None).unwrap().is_none() {
                    break;
                }
            }
        }
    }
    assert_eq!(received, 100, "only the peer's datagrams arrive");
    assert!(bridge.send(b"to the peer").unwrap());
    let (k, from) = ap.recv_from(&mut buf).unwrap();
    assert_eq!((&buf[..k], from), (&b"to the peer"[..], bridge_addr));
}

/// A pseudo-terminal pair, both ends raw and non-blocking, at `baud`:
/// (master, slave, slave path).
fn pty(baud: libc::speed_t) -> (std::fs::File, std::fs::File, String) {
    let (mut m, mut s) = (0, 0);
    let mut name = [0 as libc::c_char; 128];
    // SAFETY: openpty fills the two descriptors and the NUL-terminated name (128 bytes
    // is above its documented maximum); null termios/winsize mean defaults.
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
        // SAFETY: fd is open; tio is fully written by tcgetattr before use.
        unsafe {
            let mut tio: libc::termios = std::mem::zeroed();
            assert_eq!(libc::tcgetattr(fd, &mut tio), 0);
            libc::cfmakeraw(&mut tio);
            libc::cfsetispeed(&mut tio, baud);
            libc::cfsetospeed(&mut tio, baud);
            assert_eq!(libc::tcsetattr(fd, libc::TCSANOW, &tio), 0);
            let fl = libc::fcntl(fd, libc::F_GETFL);
            libc::fcntl(fd, libc::F_SETFL, fl | libc::O_NONBLOCK);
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

/// 921600 baud 8N1 carries 92 160 bytes/s.
const BYTES_PER_S_921600: f64 = 92_160.0;

/// What one run over the pty gave.
struct PtyRun {
    frames: usize,
    stats: codec::DecodeStats,
    reads: usize,
}

/// 3000 frames of the autopilot's traffic (IMU, heartbeats, ACKs, STATUSTEXT) written
/// to a pty master at the byte rate of 921600 baud in chunks cut at arbitrary points,
/// read by the bridge's serial transport from the slave (opened by its path like a
/// real port) and stream-decoded. With `dirty`, line noise between some frames and
/// frames with a flipped bit. Reads until every byte written arrived (not just the
/// last frame: trailing noise is counted too).
fn over_pty_at_921600(dirty: bool, seed: u64) -> (PtyRun, usize, usize, usize) {
    let (mut master, _slave_keep, path) = pty(libc::B921600);
    let mut rx = Transport::open(&format!("serial:{path}:921600")).unwrap();
    assert!(rx.is_stream());
    let mut enc = Encoder::new(1, 1);
    let mut bytes = Vec::new();
    let mut f = [0u8; MAX_FRAME_LEN];
    let n_frames = 3000;
    let (mut noise, mut corrupted, mut corrupted_bytes) = (0, 0, 0);
    for i in 0..n_frames {
        let msg = match i % 10 {
            0 => codec::heartbeat_px4(Px4Mode::Offboard, true, MavState::MAV_STATE_ACTIVE),
            1 => codec::statustext(
                mavlink::dialects::common::MavSeverity::MAV_SEVERITY_INFO,
                "a longer text that fills most of the payload",
            ),
            2 => codec::command_ack(
                MavCmd::MAV_CMD_DO_SET_MODE,
                MavResult::MAV_RESULT_ACCEPTED,
                1,
                191,
            ),
            _ => codec::highres_imu(i as u64, [0.1, 0.2, -9.8], [0.01, 0.02, 0.03]),
        };
        let n = enc.encode(&msg, 0, &mut f).unwrap();
        bytes.extend_from_slice(&f[..n]);
        if !dirty {
            continue;
        }
        // Line noise between some frames (no 0xFD in it), to be skipped and counted.
        if i % 50 == 49 {
            bytes.extend_from_slice(&[0x00, 0x55, 0xaa, 0x13, 0x37]);
            noise += 5;
        }
        // A frame with one payload bit flipped (its CRC fails), dropped and counted.
        // Only frames whose sole 0xFD is the marker, so that no other candidate
        // starts inside it whatever the read boundaries.
        if i % 100 == 7 {
            let mut bad = f[..n].to_vec();
            bad[12] ^= 0x10;
            if bad[1..].iter().all(|&b| b != 0xfd) {
                bytes.extend_from_slice(&bad);
                corrupted += 1;
                corrupted_bytes += bad.len();
            }
        }
    }
    if dirty {
        assert!(corrupted >= 20, "{corrupted} corrupted frames");
    }
    let total = bytes.len();
    let writer = std::thread::spawn(move || {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let start = Instant::now();
        let mut sent = 0usize;
        while sent < total {
            // Byte-rate limit of the line, cuts at arbitrary points.
            let allowed = (start.elapsed().as_secs_f64() * BYTES_PER_S_921600) as usize;
            if allowed <= sent {
                std::thread::sleep(Duration::from_micros(500));
                continue;
            }
            let chunk = rng
                .random_range(1..=97)
                .min(total - sent)
                .min(allowed - sent);
            match master.write(&bytes[sent..sent + chunk]) {
                Ok(k) => sent += k,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    std::thread::sleep(Duration::from_micros(200))
                }
                Err(e) => panic!("{e}"),
            }
        }
        master
    });
    let mut dec = StreamDecoder::default();
    let (mut got, mut reads, mut received) = (0usize, 0usize, 0usize);
    let mut buf = [0u8; 4096];
    let deadline = Instant::now() + Duration::from_secs(60);
    while received < total && Instant::now() < deadline {
        if let Some(k) = rx.recv(&mut buf, Some(Duration::from_millis(20))).unwrap() {
            reads += 1;
            received += k;
            got += dec.push(&buf[..k], |_| {});
        }
    }
    let _master = writer.join().unwrap();
    assert_eq!(received, total, "every byte written arrived");
    let stats = *dec.stats();
    eprintln!(
        "{got} of {n_frames} frames ({total} bytes, {noise} noise bytes, {corrupted} corrupted frames) \
         over {reads} reads at 921600 baud: {stats:?}"
    );
    (
        PtyRun {
            frames: got,
            stats,
            reads,
        },
        noise,
        corrupted,
        corrupted_bytes,
    )
}

#[test]
fn serial_frames_cut_at_arbitrary_points_over_a_pty_at_921600_decode_exactly_once() {
    let (run, noise, corrupted, corrupted_bytes) = over_pty_at_921600(true, 921_600);
    let st = run.stats;
    assert_eq!(run.frames, 3000);
    assert_eq!(st.frames_ok, 3000);
    assert_eq!(st.truncated, 0);
    // Every noise byte and every byte of a corrupted frame skipped.
    assert_eq!(st.bytes_skipped as usize, noise + corrupted_bytes);
    // Each corrupted frame counted once as a bad CRC; each noise run once, or twice
    // when a read boundary cuts it.
    assert_eq!(st.bad_crc as usize, corrupted);
    let runs = st.bad_magic as usize;
    assert!((noise / 5..=2 * (noise / 5)).contains(&runs), "{runs} runs");
    assert_eq!(st.malformed(), st.bad_crc + st.bad_magic, "{st:?}");
    assert!(
        run.reads > 100,
        "the reads really cut frames ({})",
        run.reads
    );
}

#[test]
fn clean_serial_input_over_a_pty_at_921600_drops_nothing() {
    let (run, ..) = over_pty_at_921600(false, 9_216);
    assert_eq!(run.frames, 3000);
    assert_eq!(run.stats.frames_ok, 3000);
    assert_eq!(run.stats.malformed(), 0, "{:?}", run.stats);
    assert_eq!(run.stats.bytes_skipped, 0);
    assert!(
        run.reads > 100,
        "the reads really cut frames ({})",
        run.reads
    );
}

fn python() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

#[test]
fn pymavlink_reads_every_frame_the_bridge_writes_to_a_pty_none_truncated() {
    let ok = Command::new(python())
        .args(["-c", "import pymavlink"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "pymavlink missing: python3 scripts/python_deps.py installs it"
    );
    let (master, _slave_keep, path) = pty(libc::B921600);
    // The bridge writes to the master: its write path (partial writes, queue).
    let mut tx = Transport::from_stream(master);
    let n_frames = 4000usize;
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/serial/read_pty.py");
    let mut child = Command::new(python())
        .arg(script)
        .args([
            &path,
            &n_frames.to_string(),
            &BYTES_PER_S_921600.to_string(),
            "60",
        ])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    std::io::BufRead::read_line(&mut out, &mut line).unwrap();
    assert_eq!(line.trim(), "ready");
    // The bridge's own frames: setpoints, heartbeat, TIMESYNC, commands, mocap.
    let mut enc = Encoder::new(1, 191);
    let mut f = [0u8; MAX_FRAME_LEN];
    let mut sent = 0usize;
    let deadline = Instant::now() + Duration::from_secs(60);
    while sent < n_frames && Instant::now() < deadline {
        let msg = match sent % 20 {
            0 => codec::heartbeat_onboard(),
            1 => codec::timesync(0, sent as i64, 1, 1),
            2 => codec::set_message_interval_command(1, 1, codec::HIGHRES_IMU_ID, 2000.0, 0),
            3 => codec::att_pos_mocap(sent as u64, [1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0]),
            _ => codec::actuator_control_target(sent as u64, 1, 1, [0.4, 0.41, 0.42, 0.43]),
        };
        // Bursts far above the line rate: the port refuses part, the rest queues.
        let n = enc.encode(&msg, 0, &mut f).unwrap();
        // Queue full: wait for the port, write some, and offer the same frame again.
        while !tx.send(&f[..n]).unwrap() {
            tx.wait_writable(Duration::from_millis(20)).unwrap();
            tx.flush().unwrap();
        }
        sent += 1;
    }
    while tx.wants_write() && Instant::now() < deadline {
        tx.wait_writable(Duration::from_millis(20)).unwrap();
        tx.flush().unwrap();
    }
    let mut report = String::new();
    std::io::BufRead::read_line(&mut out, &mut report).unwrap();
    child.wait().unwrap();
    let v: serde_json::Value = serde_json::from_str(&report).expect("a JSON report");
    let w = tx.write_stats();
    eprintln!("pymavlink over the pty: {v}; bridge write path {w:?}");
    assert_eq!(v["frames"].as_u64(), Some(n_frames as u64), "{v}");
    assert_eq!(v["bad"].as_u64(), Some(0));
    assert_eq!(v["crc_errors"].as_u64(), Some(0));
    assert_eq!(v["seq_gaps"].as_u64(), Some(0));
    assert!(
        w.partial_writes > 0,
        "the pty refused part of a frame at least once: {w:?}"
    );
}
