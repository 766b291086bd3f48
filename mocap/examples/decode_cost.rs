//! Time per NatNet frame decode and per gate step (a report number, not a test):
//! `cargo run -p incline-mocap --release --example decode_cost`.

use std::time::Instant;

use incline_mocap::natnet::{self, Extras, FrameOfData, FrameTiming, RigidBody, Version};
use incline_mocap::{Candidate, FrameMap, Gate, GateParams, MocapFramePose, UpAxis};

fn main() {
    let bodies: Vec<RigidBody> = (0..8)
        .map(|i| {
            RigidBody::from_pose(
                i,
                [0.1 * i as f64, 1.0, 0.5],
                [1.0, 0.0, 0.0, 0.0],
                1e-4,
                true,
            )
        })
        .collect();
    let extras = Extras {
        labeled_markers: vec![Default::default(); 32],
        ..Extras::default()
    };
    let n = 200_000u64;
    for v in [Version::V3_1, Version::V4_1] {
        let mut pkt = Vec::new();
        natnet::encode_frame(v, 1, &bodies, &FrameTiming::default(), &extras, &mut pkt);
        let mut f = FrameOfData::default();
        let t0 = Instant::now();
        for _ in 0..n {
            natnet::decode_frame_into(std::hint::black_box(&pkt), v, &mut f).unwrap();
        }
        let dt = t0.elapsed().as_nanos() as f64 / n as f64;
        println!(
            "NatNet {v}: {} bytes (8 bodies, 32 labeled markers) decoded in {dt:.0} ns",
            pkt.len()
        );
    }
    let map = FrameMap::new(UpAxis::Y, [0.0; 3], [0.0; 3], None);
    let mut gate = Gate::new(GateParams::default());
    let t0 = Instant::now();
    for k in 0..n {
        let (p, q) = map.apply(&MocapFramePose {
            pos_m: [1e-4 * k as f64, 1.0, 0.0],
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
        });
        let c = Candidate {
            sample_time_ns: k * 8_333_333,
            pos_world_m: p,
            quat_world_from_body: q,
            tracking_valid: true,
        };
        let _ = std::hint::black_box(gate.check(&c, k));
    }
    let dt = t0.elapsed().as_nanos() as f64 / n as f64;
    println!(
        "frame map + gate: {dt:.0} ns per pose ({} accepted)",
        gate.counts().accepted
    );
}
