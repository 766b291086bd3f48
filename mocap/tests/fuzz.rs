//! Malformed input never panics and is always counted: random bytes, truncations
//! and corrupted counts through every decoder, and garbage datagrams at our client.

mod common;

use std::net::Ipv4Addr;
use std::time::Duration;

use common::*;
use incline_mocap::config::ServerConfig;
use incline_mocap::natnet::{self, FrameOfData, Version};
use incline_mocap::net::{NatNetClient, NatNetServer};
use incline_mocap::qualisys;
use proptest::prelude::*;

const VERSIONS: [Version; 4] = [Version::V3_0, Version::V3_1, Version::V4_0, Version::V4_1];

fn golden_frame(v: Version) -> Vec<u8> {
    let mut out = Vec::new();
    natnet::encode_frame(v, 5, &bodies(5), &timing(5), &extras(), &mut out);
    out
}

/// Every decoder on `bytes`; returns how many rejected it.
fn decode_all(bytes: &[u8]) -> usize {
    let mut rejected = 0;
    let mut f = FrameOfData::default();
    for v in VERSIONS {
        rejected += natnet::decode_frame_into(bytes, v, &mut f).is_err() as usize;
        rejected += natnet::decode_model_def(bytes, v).is_err() as usize;
    }
    rejected += natnet::decode_server_info(bytes).is_err() as usize;
    rejected += natnet::decode_request(bytes).is_err() as usize;
    let mut q = qualisys::Frame6d::default();
    rejected += qualisys::decode_data_into(bytes, &mut q).is_err() as usize;
    rejected
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        decode_all(&bytes);
    }

    #[test]
    fn random_bytes_behind_a_frame_header_are_rejected_or_consistent(
        body in proptest::collection::vec(any::<u8>(), 0..400),
    ) {
        let mut pkt = vec![7u8, 0];
        pkt.extend_from_slice(&(body.len() as u16).to_le_bytes());
        pkt.extend_from_slice(&body);
        let mut f = FrameOfData::default();
        for v in VERSIONS {
            if natnet::decode_frame_into(&pkt, v, &mut f).is_ok() {
                // Whatever was accepted fits in the packet.
                prop_assert!(f.rigid_bodies.len() * 38 <= body.len());
            }
        }
    }

    #[test]
    fn corrupting_any_byte_of_a_valid_frame_never_panics(
        vi in 0usize..4, at in any::<prop::sample::Index>(), val in any::<u8>(),
    ) {
        let mut pkt = golden_frame(VERSIONS[vi]);
        let i = at.index(pkt.len());
        pkt[i] = val;
        decode_all(&pkt);
    }
}

#[test]
fn every_truncation_of_a_valid_frame_is_rejected() {
    for v in VERSIONS {
        let pkt = golden_frame(v);
        let mut f = FrameOfData::default();
        assert!(natnet::decode_frame_into(&pkt, v, &mut f).is_ok());
        for n in 0..pkt.len() {
            assert!(
                natnet::decode_frame_into(&pkt[..n], v, &mut f).is_err(),
                "{v}: {n} bytes accepted"
            );
            // A truncated payload behind a header patched to match: still rejected
            // once the cut reaches into the suffix or a section.
            if n >= 4 && n + 4 < pkt.len() {
                let mut p = pkt[..n].to_vec();
                p[2..4].copy_from_slice(&((n - 4) as u16).to_le_bytes());
                assert!(
                    natnet::decode_frame_into(&p, v, &mut f).is_err(),
                    "{v}: re-headed {n} bytes accepted"
                );
            }
        }
    }
}

#[test]
fn huge_or_negative_counts_are_rejected_without_allocating() {
    for v in VERSIONS {
        let pkt = golden_frame(v);
        // The marker-set count sits right after the frame number.
        for bad in [-1i32, i32::MAX, 1_000_000] {
            let mut p = pkt.clone();
            p[8..12].copy_from_slice(&bad.to_le_bytes());
            let mut f = FrameOfData::default();
            assert!(
                natnet::decode_frame_into(&p, v, &mut f).is_err(),
                "{v}: count {bad}"
            );
        }
    }
}

#[test]
fn our_client_counts_garbage_datagrams_and_still_gets_the_next_frame() {
    let cfg = ServerConfig {
        command_port: 0,
        ..ServerConfig::default()
    };
    let mut server = NatNetServer::bind(&cfg, Ipv4Addr::LOCALHOST, defs()).unwrap();
    let addr = server.command_addr().unwrap();
    let h = std::thread::spawn(move || {
        let mut c = NatNetClient::connect(
            addr,
            Ipv4Addr::UNSPECIFIED,
            Duration::from_secs(5),
            Duration::from_secs(1),
        )
        .unwrap();
        let mut got = Vec::new();
        while got.len() < 3 {
            if let Some((f, _)) = c.recv_frame(Duration::from_secs(5)).unwrap() {
                got.push(f.frame_number);
            } else {
                break;
            }
        }
        (got, c.stats)
    });
    // Wait for the client to connect (it sends NAT_CONNECT, then a model request).
    let t0 = std::time::Instant::now();
    while server.clients() == 0 || server.stats.requests < 2 {
        server.poll_requests().unwrap();
        std::thread::sleep(Duration::from_millis(2));
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "client never connected"
        );
    }
    std::thread::sleep(Duration::from_millis(50));
    server.poll_requests().unwrap();
    // A frame whose marker-set count is negative, and a header longer than its packet.
    let mut bad_count = golden_frame(Version::V4_1);
    bad_count[8..12].copy_from_slice(&(-5i32).to_le_bytes());
    // Frame 0 (good), two malformed packets by way of a corrupted encoding, frame 1, 2.
    server.send_frame(0, &bodies(0), &timing(0)).unwrap();
    server.send_raw_to_clients(&bad_count).unwrap();
    server.send_raw_to_clients(&[7, 0, 200, 0, 1, 2]).unwrap();
    server.send_frame(1, &bodies(1), &timing(1)).unwrap();
    server.send_frame(2, &bodies(2), &timing(2)).unwrap();
    let (got, stats) = h.join().unwrap();
    assert_eq!(got, vec![0, 1, 2]);
    assert_eq!(stats.malformed, 2, "{stats:?}");
    assert_eq!(stats.frames, 3);
}
