//! Our own client stack end to end over loopback: server → socket → codec → frame
//! map → gate → `MocapPose`, for NatNet unicast, NatNet multicast and Qualisys RT.

mod common;

use std::net::Ipv4Addr;
use std::sync::atomic::Ordering;
use std::time::Duration;

use common::*;
use incline_mocap::config::{MocapConfig, ServerConfig};
use incline_mocap::net::{PoseEvent, PoseReceiver, QtmServer};
use incline_mocap::{Gate, Rejection, UpAxis};

fn collect(rx: &mut PoseReceiver, n: usize) -> Vec<(i64, PoseEvent)> {
    let mut out = Vec::new();
    while out.len() < n {
        let e = rx
            .next(Duration::from_secs(3))
            .unwrap()
            .expect("a frame within 3 s");
        out.push((rx.last_frame_number.unwrap(), e));
    }
    out
}

fn natnet_end_to_end(multicast: bool) {
    let data_port = 21_000 + (std::process::id() % 20_000) as u16;
    let (port, stop, h) = natnet_server(ServerConfig {
        command_port: 0,
        data_port,
        multicast_group: multicast.then(|| Ipv4Addr::new(239, 255, 42, 98)),
        ..ServerConfig::default()
    });
    let cfg = MocapConfig {
        source: format!("natnet://127.0.0.1:{port}"),
        rigid_body_id: 1,
        up_axis: UpAxis::Y,
        ..MocapConfig::default()
    };
    cfg.validate().unwrap();
    let mut rx = PoseReceiver::connect(&cfg).unwrap();
    let events = collect(&mut rx, 40);
    let mut last_seq = 0;
    for (k, e) in &events {
        let PoseEvent::Accepted(p) = e else {
            panic!("frame {k}: {e:?}");
        };
        let b = bodies(*k as u64)[0];
        let [x, y, z] = b.pos_m.map(f64::from);
        // Motive Y-up → ours: (x, −z, y).
        let want = [x, -z, y];
        for i in 0..3 {
            assert!(
                (p.pos_world_m[i] - want[i]).abs() < 1e-12,
                "frame {k}: {:?} vs {want:?}",
                p.pos_world_m
            );
        }
        assert!(p.header.seq > last_seq);
        last_seq = p.header.seq;
        // Sample time = receive time − the 5 ms the server reported.
        assert!(p.header.sample_time_ns + 5_000_000 <= p.header.publish_time_ns + 1_000_000);
        // Thrust axis (−z_R) up within the body's small turn about the vertical.
        let [_, qx, qy, _] = p.quat_world_from_body;
        let zz = 1.0 - 2.0 * (qx * qx + qy * qy);
        assert!((zz + 1.0).abs() < 1e-6, "body z points down: {zz}");
    }
    assert_eq!(rx.gate.counts().accepted, 40);
    // The anchor (id 7) loses tracking every fifth frame: rejected, counted.
    // Another body: a new gate (the old one would rightly call the switch a jump).
    rx.rigid_body_id = 7;
    rx.gate = Gate::new(cfg.gate);
    let events = collect(&mut rx, 30);
    for (k, e) in &events {
        if k % 5 == 0 {
            assert_eq!(
                *e,
                PoseEvent::Rejected(Rejection::TrackingInvalid),
                "frame {k}"
            );
        } else {
            assert!(matches!(e, PoseEvent::Accepted(_)), "frame {k}: {e:?}");
        }
    }
    assert!(rx.gate.counts().tracking_invalid >= 5);
    assert_eq!(rx.malformed(), 0);
    stop.store(true, Ordering::Relaxed);
    let server = h.join().unwrap();
    eprintln!(
        "natnet {}: server sent {} frames, {} unicast clients",
        if multicast { "multicast" } else { "unicast" },
        server.stats.frames_sent,
        server.clients()
    );
}

#[test]
fn natnet_unicast_poses_arrive_converted_and_gated() {
    natnet_end_to_end(false);
}

#[test]
fn natnet_multicast_poses_arrive_converted_and_gated() {
    natnet_end_to_end(true);
}

#[test]
fn qualisys_poses_arrive_converted_and_gated() {
    let (addr, stop, h) = serve_qtm();
    let cfg = MocapConfig {
        source: format!("qtm://127.0.0.1:{}", addr.port()),
        rigid_body_id: 1,
        up_axis: UpAxis::Z,
        rigid_body_from_body_rpy_deg: Some([180.0, 0.0, 0.0]),
        ..MocapConfig::default()
    };
    cfg.validate().unwrap();
    let mut rx = PoseReceiver::connect(&cfg).unwrap();
    if let incline_mocap::net::MocapClient::Qtm(c) = &rx.client {
        assert_eq!(c.names, vec!["incline", "anchor"]);
    }
    for (k, e) in collect(&mut rx, 30) {
        let PoseEvent::Accepted(p) = e else {
            panic!("frame {k}: {e:?}");
        };
        let b = qtm_bodies(k as u32)[0];
        for i in 0..3 {
            assert!((p.pos_world_m[i] - b.pos_mm[i] as f64 * 1e-3).abs() < 1e-9);
        }
        // Body 1 turns 0.01 rad per frame about z: yaw of the body x axis.
        let [w, x, y, z] = p.quat_world_from_body;
        let fwd_x = 1.0 - 2.0 * (y * y + z * z);
        let fwd_y = 2.0 * (x * y + w * z);
        let yaw = fwd_y.atan2(fwd_x);
        assert!((yaw - 0.01 * k as f64).abs() < 1e-5, "frame {k}: yaw {yaw}");
    }
    rx.rigid_body_id = 2;
    rx.gate = Gate::new(cfg.gate);
    for (k, e) in collect(&mut rx, 20) {
        if k % 2 == 1 {
            assert_eq!(
                e,
                PoseEvent::Rejected(Rejection::TrackingInvalid),
                "frame {k}"
            );
        } else {
            assert!(matches!(e, PoseEvent::Accepted(_)), "frame {k}: {e:?}");
        }
    }
    stop.store(true, Ordering::Relaxed);
    let _server: QtmServer = h.join().unwrap();
}
