//! pymavlink, an implementation nobody here wrote, checks our bytes
//! (tests/pymavlink/decode.py): the golden frames one by one, and the bridge's live
//! UDP stream on loopback (rates, ids, sequence gaps, CRCs, signing).
//!
//! Needs `python3` with pymavlink (`python3 -m pip install pymavlink`); these tests
//! fail, saying so, when it is missing.

mod common;

use std::io::{BufRead, BufReader};
use std::net::UdpSocket;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use common::{expect_json, signed_cases, to_hex, unsigned_cases};
use incline_bridge::codec::SigningKey;
use incline_bridge::link::{Bridge, BridgeParams};
use incline_bridge::transport::Transport;
use incline_runtime::msg::{Header, MotorCommand};
use serde_json::Value;

fn script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/pymavlink/decode.py")
}

fn python() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

fn require_pymavlink() {
    let ok = Command::new(python())
        .args(["-c", "import pymavlink"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "pymavlink is not available to `{}`: install it with `python3 -m pip install pymavlink` \
         (.ci/run does); these tests check our wire format against it and must not be skipped",
        python()
    );
}

fn temp_file(name: &str, contents: &str) -> PathBuf {
    let path = std::env::temp_dir().join(format!("incline-bridge-{}-{name}", std::process::id()));
    std::fs::write(&path, contents).unwrap();
    path
}

/// Runs decode.py and returns (exit code, report).
fn run_frames(name: &str, expect: &Value, extra: &[&str]) -> (i32, Value) {
    require_pymavlink();
    let path = temp_file(name, &expect.to_string());
    let out = Command::new(python())
        .arg(script())
        .args(["frames", "--expect"])
        .arg(&path)
        .args(extra)
        .output()
        .expect("run python3");
    let _ = std::fs::remove_file(&path);
    let report: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "decode.py gave no report ({e}); stderr: {}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    (out.status.code().unwrap_or(-1), report)
}

#[test]
fn pymavlink_accepts_every_golden_frame_with_its_ids_sequence_and_fields() {
    let cases = unsigned_cases();
    let (code, report) = run_frames("plain.json", &expect_json(&cases), &[]);
    assert_eq!(code, 0, "{report}");
    assert_eq!(report["accepted"], cases.len());
}

#[test]
fn pymavlink_with_the_key_accepts_every_signed_frame() {
    let cases = signed_cases();
    let key = to_hex(&common::KEY);
    let (code, report) = run_frames("signed.json", &expect_json(&cases), &["--key", &key]);
    assert_eq!(code, 0, "{report}");
    assert_eq!(report["accepted"], cases.len());
    assert_eq!(report["badsig_count"], 0);
}

#[test]
fn pymavlink_with_a_wrong_key_rejects_every_signed_frame() {
    let cases = signed_cases();
    let wrong = to_hex(&[0x43; 32]);
    let (code, report) = run_frames(
        "wrongkey.json",
        &expect_json(&cases),
        &["--key", &wrong, "--reject"],
    );
    assert_eq!(code, 0, "{report}");
    assert_eq!(report["badsig_count"], cases.len());
}

#[test]
fn pymavlink_with_a_key_rejects_unsigned_frames() {
    let cases = unsigned_cases();
    let key = to_hex(&common::KEY);
    let (code, report) = run_frames(
        "unsigned.json",
        &expect_json(&cases),
        &["--key", &key, "--reject"],
    );
    assert_eq!(code, 0, "{report}");
}

struct Listener {
    child: Child,
    port: u16,
}

fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn listen(key: Option<&str>) -> Listener {
    require_pymavlink();
    let port = free_port();
    let mut cmd = Command::new(python());
    cmd.arg(script()).args([
        "udp",
        "--port",
        &port.to_string(),
        "--duration",
        "20",
        "--idle",
        "0.8",
    ]);
    if let Some(k) = key {
        cmd.args(["--key", k]);
    }
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run python3");
    let mut err = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    err.read_line(&mut line).unwrap();
    assert_eq!(line.trim(), "READY", "decode.py did not start: {line}");
    Listener { child, port }
}

fn report(l: Listener) -> Value {
    let out = l.child.wait_with_output().unwrap();
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("no report from decode.py: {e}"))
}

/// Runs the bridge in real time for `duration`: a 500 Hz controller feeding it, every
/// tick's frames sent to each port as one datagram per frame.
fn stream_bridge(ports: &[u16], key: Option<SigningKey>, duration: Duration) -> u64 {
    let mut bridge = Bridge::new(BridgeParams::default());
    let start = Instant::now();
    if let Some(k) = key {
        let unix_now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap()
            .as_nanos() as u64;
        bridge = bridge.with_signing(k, unix_now);
    }
    let mut links: Vec<Transport> = ports
        .iter()
        .map(|p| Transport::open(&format!("udpout:127.0.0.1:{p}")).unwrap())
        .collect();
    let period = Duration::from_millis(2);
    let mut frames = 0;
    let mut k = 0u32;
    loop {
        let deadline = start + period * k;
        if deadline > start + duration {
            break;
        }
        if let Some(wait) = deadline.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let t_ns = start.elapsed().as_nanos() as u64;
        let cmd = MotorCommand {
            header: Header {
                sample_time_ns: t_ns,
                publish_time_ns: t_ns,
                seq: u64::from(k) + 1,
            },
            rotor_speed_radps: [400.0, 410.0, 420.0, 430.0],
            armed: 1,
            ..MotorCommand::default()
        };
        bridge.on_motor_command(t_ns, &cmd);
        for f in bridge.tick(t_ns).frames() {
            frames += 1;
            for l in &mut links {
                l.send(f).unwrap();
            }
        }
        k += 1;
    }
    frames
}

#[test]
fn pymavlink_hears_the_bridge_at_500_hz_with_heartbeat_and_no_gaps() {
    let l = listen(None);
    let sent = stream_bridge(&[l.port], None, Duration::from_millis(3500));
    let r = report(l);
    let sp = &r["types"]["SET_ACTUATOR_CONTROL_TARGET"];
    let rate = sp["rate_hz"].as_f64().unwrap();
    assert!((rate - 500.0).abs() <= 5.0, "setpoint rate {rate} Hz: {r}");
    assert_eq!(sp["ids"], serde_json::json!(["1/191"]));
    let hb = &r["types"]["HEARTBEAT"];
    assert_eq!(hb["count"], 4, "heartbeats at 0, 1, 2, 3 s in 3.5 s: {r}");
    assert!((hb["rate_hz"].as_f64().unwrap() - 1.0).abs() < 0.01, "{r}");
    assert_eq!(hb["ids"], serde_json::json!(["1/191"]));
    assert_eq!(r["sequence_gaps"], 0, "{r}");
    assert_eq!(r["bad_crc"], 0);
    assert_eq!(r["bad_other"], 0);
    let received: u64 = r["types"]
        .as_object()
        .unwrap()
        .values()
        .map(|t| t["count"].as_u64().unwrap())
        .sum();
    assert_eq!(received, sent, "loopback must not lose frames: {r}");
}

#[test]
fn pymavlink_accepts_the_signed_stream_with_the_key_and_rejects_it_without() {
    let key = SigningKey::new([0x5a; 32]);
    let good = listen(Some(&to_hex(key.as_bytes())));
    let wrong = listen(Some(&to_hex(&[0xa5; 32])));
    let sent = stream_bridge(
        &[good.port, wrong.port],
        Some(key),
        Duration::from_millis(1500),
    );
    let g = report(good);
    let w = report(wrong);
    assert_eq!(g["goodsig_count"].as_u64(), Some(sent), "{g}");
    assert_eq!(g["badsig_count"], 0, "{g}");
    assert_eq!(g["sequence_gaps"], 0, "{g}");
    let signed: u64 = g["types"]
        .as_object()
        .unwrap()
        .values()
        .map(|t| t["signed"].as_u64().unwrap())
        .sum();
    assert_eq!(signed, sent);
    assert_eq!(
        w["types"].as_object().unwrap().len(),
        0,
        "wrong key accepted something: {w}"
    );
    assert_eq!(w["badsig_count"].as_u64(), Some(sent), "{w}");
}
