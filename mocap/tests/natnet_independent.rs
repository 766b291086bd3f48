//! Implementations nobody here wrote check our NatNet server over loopback
//! (tests/natnet_check.py): PyPI `natnet` (unicast, NatNet 3.1 and 4.1) and PyPI
//! `motioncapture` = libmotioncapture (multicast only, NatNet 3.1). Each must decode
//! exactly the poses, ids, frame numbers and timing fields we encoded.
//!
//! Needs `python3 scripts/python_deps.py` (natnet, motioncapture); fails, saying so,
//! when they are missing.

mod common;

use std::net::Ipv4Addr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread;
use std::time::{Duration, Instant};

use common::*;
use incline_mocap::config::ServerConfig;
use incline_mocap::net::NatNetServer;
use serde_json::Value;

/// Serves frames 0, 1, 2, ... at 120 Hz from a thread until the returned flag is set.
fn serve(cfg: ServerConfig) -> (u16, Arc<AtomicBool>, thread::JoinHandle<NatNetServer>) {
    let mut server = NatNetServer::bind(&cfg, Ipv4Addr::LOCALHOST, defs()).unwrap();
    let port = server.command_addr().unwrap().port();
    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = stop.clone();
    let h = thread::spawn(move || {
        let period = Duration::from_secs_f64(1.0 / 120.0);
        let start = Instant::now();
        let mut k = 0u64;
        while !stop2.load(Ordering::Relaxed) {
            server.poll_requests().unwrap();
            if Instant::now() >= start + period.mul_f64(k as f64) {
                server.send_frame(k as i32, &bodies(k), &timing(k)).unwrap();
                k += 1;
            }
            thread::sleep(Duration::from_millis(1));
        }
        server
    });
    (port, stop, h)
}

fn check_body(got: &Value, want: &incline_mocap::natnet::RigidBody) {
    assert_eq!(got["id"], want.id);
    for i in 0..3 {
        assert_eq!(f(&got["pos"][i]), want.pos_m[i] as f64, "pos {got}");
    }
    for i in 0..4 {
        assert_eq!(f(&got["rot"][i]), want.quat_xyzw[i] as f64, "rot {got}");
    }
    assert_eq!(got["valid"], want.tracking_valid(), "{got}");
    assert_eq!(f(&got["err"]), want.mean_error_m as f64);
}

fn pynatnet_decodes_our_stream(version: &str) {
    require_module("natnet", "natnet==0.3.0");
    let cfg = ServerConfig {
        command_port: 0,
        natnet_version: version.into(),
        ..ServerConfig::default()
    };
    let (port, stop, h) = serve(cfg);
    let n = 60;
    let (code, r, err) = run_python(
        &[
            script("natnet_check.py").to_str().unwrap(),
            "pynatnet",
            "127.0.0.1",
            &port.to_string(),
            &n.to_string(),
        ],
        Duration::from_secs(40),
    );
    stop.store(true, Ordering::Relaxed);
    let server = h.join().unwrap();
    assert_eq!(code, 0, "{r}\n{err}");
    let want_v: Vec<u8> = version.split('.').map(|x| x.parse().unwrap()).collect();
    assert_eq!(r["natnet_version"][0], want_v[0] as u64);
    assert_eq!(r["natnet_version"][1], want_v[1] as u64);
    assert_eq!(r["app"], "incline emulate");
    // Model definitions: names, ids, marker positions.
    let defs_got = r["model_defs"].as_array().expect("model defs decoded");
    assert_eq!(defs_got.len(), defs().len());
    for (g, w) in defs_got.iter().zip(defs()) {
        assert_eq!(g["name"], w.name.as_str());
        assert_eq!(g["id"], w.id);
        assert_eq!(g["parent"].as_u64().unwrap() as u32 as i32, w.parent_id);
        assert_eq!(g["markers"].as_array().unwrap().len(), w.markers_m.len());
        for (gm, wm) in g["markers"].as_array().unwrap().iter().zip(&w.markers_m) {
            for i in 0..3 {
                assert_eq!(f(&gm[i]), wm[i] as f64);
            }
        }
    }
    let frames = r["frames"].as_array().unwrap();
    assert_eq!(frames.len(), n);
    let mut last = None;
    for fr in frames {
        let k = fr["frame"].as_u64().unwrap();
        if let Some(l) = last {
            assert!(k > l, "frame numbers increase: {l} then {k}");
        }
        last = Some(k);
        let want = bodies(k);
        let got = fr["bodies"].as_array().unwrap();
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            check_body(g, w);
        }
        let t = timing(k);
        assert_eq!(fr["timecode"], t.timecode);
        assert_eq!(fr["timecode_sub"], t.timecode_sub);
        assert_eq!(f(&fr["timestamp"]), t.timestamp_s);
        assert_eq!(fr["mid_exposure"], t.camera_mid_exposure_ticks);
        assert_eq!(fr["data_received"], t.camera_data_received_ticks);
        assert_eq!(fr["transmit"], t.transmit_ticks);
    }
    assert_eq!(server.stats.malformed, 0);
    eprintln!(
        "pynatnet {version}: {n} frames decoded exactly; server saw {} requests, sent {} frames",
        server.stats.requests, server.stats.frames_sent
    );
}

#[test]
fn pypi_natnet_decodes_our_unicast_stream_exactly_natnet_3_1() {
    pynatnet_decodes_our_stream("3.1");
}

#[test]
fn pypi_natnet_decodes_our_unicast_stream_exactly_natnet_4_1() {
    pynatnet_decodes_our_stream("4.1");
}

#[test]
fn libmotioncapture_decodes_our_multicast_stream_exactly() {
    require_module("motioncapture", "motioncapture==1.1");
    // A data port of our own, so parallel runs do not cross.
    let data_port = 20_000 + (std::process::id() % 20_000) as u16;
    let cfg = ServerConfig {
        command_port: 0,
        data_port,
        multicast_group: Some(Ipv4Addr::new(239, 255, 42, 99)),
        natnet_version: "3.1".into(),
        ..ServerConfig::default()
    };
    let (port, stop, h) = serve(cfg);
    let n = 40;
    let (code, r, err) = run_python(
        &[
            script("natnet_check.py").to_str().unwrap(),
            "libmotioncapture",
            "127.0.0.1",
            &port.to_string(),
            &n.to_string(),
        ],
        Duration::from_secs(40),
    );
    stop.store(true, Ordering::Relaxed);
    let server = h.join().unwrap();
    assert_eq!(code, 0, "{r}\n{err}");
    let frames = r["frames"].as_array().unwrap();
    assert_eq!(frames.len(), n);
    let names = ["incline", "anchor"];
    let mut matched = 0;
    let mut anchor_seen = 0;
    for fr in frames {
        let inc = &fr["incline"];
        // libmotioncapture gives no frame number: find the frame whose body 1 this is
        // (positions are distinct per frame and must match to the bit).
        let x = f(&inc["pos"][0]);
        let k = (0..100_000u64)
            .find(|&k| bodies(k)[0].pos_m[0] as f64 == x)
            .unwrap_or_else(|| panic!("no frame has x = {x}"));
        let want = bodies(k);
        for i in 0..3 {
            assert_eq!(f(&inc["pos"][i]), want[0].pos_m[i] as f64, "{fr}");
        }
        let q = want[0].quat_xyzw;
        let wxyz = [q[3], q[0], q[1], q[2]];
        for i in 0..4 {
            assert_eq!(f(&inc["rot_wxyz"][i]), wxyz[i] as f64, "{fr}");
        }
        // Body 7 appears exactly when its tracking flag is set.
        assert_eq!(
            fr.get(names[1]).is_some(),
            want[1].tracking_valid(),
            "frame {k}: {fr}"
        );
        if let Some(a) = fr.get(names[1]) {
            anchor_seen += 1;
            for i in 0..3 {
                assert_eq!(f(&a["pos"][i]), want[1].pos_m[i] as f64);
            }
        }
        matched += 1;
    }
    assert_eq!(matched, n);
    assert!(anchor_seen > 0);
    eprintln!(
        "libmotioncapture: {n} multicast frames decoded exactly ({anchor_seen} with the anchor), server sent {}",
        server.stats.frames_sent
    );
}
