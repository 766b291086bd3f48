//! Shared by the integration tests: the deterministic pose stream, the Python
//! runner with a watchdog, and the golden fixtures.
#![allow(dead_code)]

use std::io::Read;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use std::net::{Ipv4Addr, SocketAddr};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread;

use incline_mocap::natnet::{Extras, FrameTiming, LabeledMarker, RigidBody, RigidBodyDef};
use incline_mocap::net::QtmServer;
use incline_mocap::qualisys::Body6d;
use serde_json::Value;

pub fn python() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

pub fn script(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join(name)
}

/// Fails (never skips) when the independent implementation is missing.
pub fn require_module(module: &str, pip: &str) {
    let ok = Command::new(python())
        .args(["-c", &format!("import {module}")])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "Python module {module} is not available to `{}`: `python3 scripts/python_deps.py` \
         installs it ({pip}); these tests check our wire format against it and must not be skipped",
        python()
    );
}

/// Runs a checker with a watchdog; returns (exit code, JSON report, stderr).
pub fn run_python(args: &[&str], watchdog: Duration) -> (i32, Value, String) {
    let mut child = Command::new(python())
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run python3");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if t0.elapsed() > watchdog {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut out = String::new();
    let mut err = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    let Some(status) = status else {
        panic!("{args:?} did not finish within {watchdog:?}; stderr: {err}");
    };
    let v: Value = serde_json::from_str(out.trim())
        .unwrap_or_else(|e| panic!("{args:?} gave no JSON report ({e}): {out}\nstderr: {err}"));
    (status.code().unwrap_or(-1), v, err)
}

/// The rigid bodies of frame `k`: body 1 moves and turns about the mocap's y (up);
/// body 7 is still and loses tracking every fifth frame.
pub fn bodies(k: u64) -> Vec<RigidBody> {
    let kf = k as f32;
    let half = 0.005 * kf;
    vec![
        RigidBody {
            id: 1,
            pos_m: [0.5 + 1e-3 * kf, 1.25 - 5e-4 * kf, -0.75 + 2.5e-4 * kf],
            quat_xyzw: [0.0, half.sin(), 0.0, half.cos()],
            mean_error_m: 1e-6 * kf,
            params: 1,
        },
        RigidBody {
            id: 7,
            pos_m: [2.0, 0.05, 3.0],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
            mean_error_m: 3e-4,
            params: if k % 5 == 0 { 0 } else { 1 },
        },
    ]
}

/// Frame `k`'s timing: 120 Hz, 5 ms exposure-to-transmit, 1 GHz ticks.
pub fn timing(k: u64) -> FrameTiming {
    let t = 1_000_000_000 + k * 8_333_333;
    FrameTiming {
        timecode: k as u32,
        timecode_sub: 3,
        timestamp_s: k as f64 / 120.0,
        camera_mid_exposure_ticks: t,
        camera_data_received_ticks: t + 2_000_000,
        transmit_ticks: t + 5_000_000,
        precision_s: 1_700_000_000 + k as u32 / 120,
        precision_frac: 12345,
        params: 0,
    }
}

pub fn defs() -> Vec<RigidBodyDef> {
    vec![
        RigidBodyDef {
            name: "incline".into(),
            id: 1,
            parent_id: -1,
            offset_m: [0.0; 3],
            markers_m: vec![
                [0.1, 0.0, 0.0],
                [-0.1, 0.0, 0.02],
                [0.0, 0.0, 0.12],
                [0.0, 0.03, -0.1],
            ],
        },
        RigidBodyDef {
            name: "anchor".into(),
            id: 7,
            parent_id: -1,
            offset_m: [0.0; 3],
            markers_m: vec![],
        },
    ]
}

/// Every non-rigid-body section, so the decoder's skipping is exercised.
pub fn extras() -> Extras {
    let m = |id: i32| LabeledMarker {
        id,
        pos_m: [0.25 * id as f32, -1.5, 0.125],
        size_m: 0.014,
        params: 0x0a,
        residual_m: 2.5e-4,
    };
    let bone = |id: i32| RigidBody {
        id,
        pos_m: [id as f32, 0.5, -0.5],
        quat_xyzw: [0.0, 0.0, 0.0, 1.0],
        mean_error_m: 1e-4,
        params: 1,
    };
    Extras {
        marker_sets: vec![
            (
                "incline".into(),
                vec![[0.1, 1.0, 0.0], [-0.1, 1.0, 0.0], [0.0, 1.1, 0.1]],
            ),
            ("all".into(), vec![[0.1, 1.0, 0.0]]),
        ],
        legacy_markers: vec![[3.0, 0.1, 3.0], [3.5, 0.1, 3.0]],
        skeletons: vec![(2, vec![bone(21), bone(22), bone(23)])],
        assets: vec![(5, vec![bone(51)], vec![m(0x0005_0001), m(0x0005_0002)])],
        labeled_markers: vec![m(0x0001_0001), m(0x0001_0002), m(0x0001_0003), m(77)],
        force_plates: vec![(1, vec![vec![10.0, 10.5], vec![-1.0, -1.25], vec![0.0, 0.0]])],
        devices: vec![(2, vec![vec![0.5; 4]]), (3, vec![])],
    }
}

/// A float the checker printed as text (exact), or a JSON number.
pub fn f(v: &Value) -> f64 {
    match v {
        Value::String(s) => s.parse().unwrap_or_else(|_| panic!("not a number: {v}")),
        _ => v.as_f64().unwrap_or_else(|| panic!("not a number: {v}")),
    }
}

pub fn hex(bytes: &[u8]) -> String {
    let mut s = String::new();
    for (i, b) in bytes.iter().enumerate() {
        s.push_str(&format!("{b:02x}"));
        s.push(if i % 32 == 31 { '\n' } else { ' ' });
    }
    s.push('\n');
    s
}

pub fn unhex(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|h| u8::from_str_radix(h, 16).unwrap())
        .collect()
}

/// Frame k: body 1 moves (mm) and turns about z; body 2 untracked on odd frames.
pub fn qtm_bodies(k: u32) -> Vec<Body6d> {
    let a = 0.01 * k as f32;
    let (c, s) = (a.cos(), a.sin());
    vec![
        Body6d {
            pos_mm: [500.0 + k as f32, -250.5, 1200.25 + 0.5 * k as f32],
            rot_colmajor: [c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0],
            residual_mm: 0.25 + 0.001 * k as f32,
        },
        if k % 2 == 1 {
            Body6d {
                pos_mm: [f32::NAN; 3],
                rot_colmajor: [f32::NAN; 9],
                residual_mm: f32::NAN,
            }
        } else {
            Body6d {
                pos_mm: [0.0, 1000.0, 0.0],
                rot_colmajor: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                residual_mm: 0.5,
            }
        },
    ]
}

pub fn serve_qtm() -> (SocketAddr, Arc<AtomicBool>, thread::JoinHandle<QtmServer>) {
    let mut server = QtmServer::bind(
        SocketAddr::from((Ipv4Addr::LOCALHOST, 0)),
        vec!["incline".into(), "anchor".into()],
    )
    .unwrap();
    let addr = server.local_addr().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = stop.clone();
    let h = thread::spawn(move || {
        let period = Duration::from_secs_f64(1.0 / 120.0);
        let start = Instant::now();
        let mut k = 0u32;
        while !stop2.load(Ordering::Relaxed) {
            server.poll_requests().unwrap();
            if Instant::now() >= start + period.mul_f64(k as f64) {
                server.send_frame(1_000_000 + 8333 * k as i64, k, &qtm_bodies(k));
                k += 1;
            }
            thread::sleep(Duration::from_millis(1));
        }
        server
    });
    (addr, stop, h)
}

/// Our NatNet server on loopback serving [`bodies`] at 120 Hz (5 ms reported latency)
/// in a thread until the flag is set; its command port.
pub fn natnet_server(
    cfg: incline_mocap::config::ServerConfig,
) -> (
    u16,
    Arc<AtomicBool>,
    thread::JoinHandle<incline_mocap::net::NatNetServer>,
) {
    let mut server =
        incline_mocap::net::NatNetServer::bind(&cfg, Ipv4Addr::LOCALHOST, defs()).unwrap();
    let port = server.command_addr().unwrap().port();
    let stop = Arc::new(AtomicBool::new(false));
    let s2 = stop.clone();
    let h = thread::spawn(move || {
        server
            .run(120.0, Duration::from_millis(5), &s2, bodies)
            .unwrap();
        server
    });
    (port, stop, h)
}
