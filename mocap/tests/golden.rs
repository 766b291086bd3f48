//! Golden NatNet packets (tests/golden/*.hex, every frame section present) checked
//! three ways: our encoder reproduces them byte for byte, our decoder reads them,
//! and two independent decoders read them (the `natnet` crate in strict mode, PyPI
//! `natnet`). And the other direction: our decoder reads the frames the `natnet`
//! crate encodes.
//!
//! Regenerate after a deliberate format change with `INCLINE_BLESS=1 cargo test -p
//! incline-mocap --release --test golden` and review the diff.

mod common;

use std::path::PathBuf;
use std::time::Duration;

use common::*;
use incline_mocap::natnet::{self, FrameOfData, ServerInfo, Version};

const K: u64 = 42;
const VERSIONS: [(Version, &str); 3] = [
    (Version::V3_1, "3.1"),
    (Version::V4_0, "4.0"),
    (Version::V4_1, "4.1"),
];

fn golden_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(name)
}

fn frame_packet(v: Version) -> Vec<u8> {
    let mut out = Vec::new();
    natnet::encode_frame(v, K as i32, &bodies(K), &timing(K), &extras(), &mut out);
    out
}

/// The golden bytes for `name`, checked against what we encode now (or written,
/// when blessing).
fn golden(name: &str, now: &[u8]) -> Vec<u8> {
    let path = golden_path(name);
    if std::env::var_os("INCLINE_BLESS").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, hex(now)).unwrap();
    }
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (INCLINE_BLESS=1 writes it)", path.display()));
    let g = unhex(&text);
    assert_eq!(
        g, now,
        "{name}: our encoder no longer produces the golden bytes"
    );
    g
}

fn crate_version(v: Version) -> ::natnet::Version {
    ::natnet::Version::new(v.major, v.minor, 0, 0)
}

#[test]
fn golden_frames_are_what_we_encode_and_decode_back() {
    for (v, s) in VERSIONS {
        let g = golden(&format!("natnet_frame_v{s}.hex"), &frame_packet(v));
        let mut f = FrameOfData::default();
        natnet::decode_frame_into(&g, v, &mut f).unwrap();
        assert_eq!(f.frame_number, K as i32);
        assert_eq!(f.rigid_bodies, bodies(K));
        let mut t = timing(K);
        if v < Version::V4_1 {
            t.precision_s = 0;
            t.precision_frac = 0;
        }
        assert_eq!(f.timing, t);
        let e = extras();
        assert_eq!(f.skipped.marker_sets as usize, e.marker_sets.len());
        assert_eq!(f.skipped.legacy_markers as usize, e.legacy_markers.len());
        assert_eq!(f.skipped.skeletons as usize, e.skeletons.len());
        assert_eq!(
            f.skipped.assets as usize,
            if v >= Version::V4_1 {
                e.assets.len()
            } else {
                0
            }
        );
        assert_eq!(f.skipped.labeled_markers as usize, e.labeled_markers.len());
        assert_eq!(f.skipped.force_plates as usize, e.force_plates.len());
        assert_eq!(f.skipped.devices as usize, e.devices.len());
    }
    let mut info = Vec::new();
    natnet::encode_server_info(&server_info(), &mut info);
    golden("natnet_serverinfo.hex", &info);
    for (v, s) in VERSIONS {
        let mut m = Vec::new();
        natnet::encode_model_def(v, &defs(), &mut m);
        let g = golden(&format!("natnet_modeldef_v{s}.hex"), &m);
        assert_eq!(
            natnet::decode_model_def(&g, v).unwrap().rigid_bodies,
            defs()
        );
    }
}

fn server_info() -> ServerInfo {
    ServerInfo {
        app_name: "incline emulate".into(),
        app_version: [3, 1, 0, 0],
        natnet_version: Version::V4_1,
        clock_hz: 1_000_000_000,
        data_port: 1511,
        multicast: true,
        multicast_group: natnet::DEFAULT_MULTICAST_GROUP,
    }
}

#[test]
fn the_natnet_crate_decodes_our_golden_packets_strictly() {
    let e = extras();
    for (v, _) in VERSIONS {
        let pkt = frame_packet(v);
        let msg = ::natnet::Decoder::new(crate_version(v))
            .unwrap()
            .parse(&pkt)
            .unwrap();
        let ::natnet::Message::FrameOfData(fr) = msg.message() else {
            panic!("{v}: not a frame: {:?}", msg.message());
        };
        assert_eq!(fr.frame_number, K as i32);
        let want = bodies(K);
        assert_eq!(fr.rigid_bodies.len(), want.len());
        for (g, w) in fr.rigid_bodies.iter().zip(&want) {
            assert_eq!(
                (
                    g.id,
                    g.position,
                    g.orientation,
                    g.mean_marker_error,
                    g.params
                ),
                (w.id, w.pos_m, w.quat_xyzw, w.mean_error_m, w.params)
            );
        }
        let t = timing(K);
        assert_eq!(fr.timing.timestamp, t.timestamp_s);
        assert_eq!(fr.timing.timecode, t.timecode);
        assert_eq!(fr.timing.timecode_subframe, t.timecode_sub);
        assert_eq!(fr.timing.camera_mid_exposure, t.camera_mid_exposure_ticks);
        assert_eq!(fr.timing.camera_data_received, t.camera_data_received_ticks);
        assert_eq!(fr.timing.transmit, t.transmit_ticks);
        if v >= Version::V4_1 {
            assert_eq!(fr.timing.precision_timestamp_secs, t.precision_s);
            assert_eq!(
                fr.timing.precision_timestamp_fractional_secs,
                t.precision_frac
            );
            assert_eq!(fr.decode_assets().unwrap().len(), e.assets.len());
        }
        assert_eq!(fr.params, t.params);
        let ms: Vec<_> = fr
            .marker_sets
            .iter()
            .map(|m| (m.name.clone(), m.markers.clone()))
            .collect();
        assert_eq!(ms, e.marker_sets);
        assert_eq!(fr.other_markers, e.legacy_markers);
        let lm: Vec<_> = fr
            .labeled_markers
            .iter()
            .map(|m| (m.id, m.position, m.size, m.params, m.residual))
            .collect();
        let lw: Vec<_> = e
            .labeled_markers
            .iter()
            .map(|m| (m.id, m.pos_m, m.size_m, m.params, m.residual_m))
            .collect();
        assert_eq!(lm, lw);
        let sk = fr.decode_skeletons().unwrap();
        assert_eq!(sk.len(), 1);
        assert_eq!(sk[0].id, e.skeletons[0].0);
        assert_eq!(sk[0].rigid_bodies.len(), e.skeletons[0].1.len());
        let fp: Vec<_> = fr
            .decode_force_plates()
            .unwrap()
            .into_iter()
            .map(|p| (p.id, p.channels))
            .collect();
        assert_eq!(fp, e.force_plates);
        let dv: Vec<_> = fr
            .decode_devices()
            .unwrap()
            .into_iter()
            .map(|p| (p.id, p.channels))
            .collect();
        assert_eq!(dv, e.devices);

        let mut m = Vec::new();
        natnet::encode_model_def(v, &defs(), &mut m);
        let msg = ::natnet::Decoder::new(crate_version(v))
            .unwrap()
            .parse(&m)
            .unwrap();
        let ::natnet::Message::ModelDef(md) = msg.message() else {
            panic!("{v}: not a model def");
        };
        let names: Vec<_> = md
            .datasets
            .iter()
            .filter_map(|d| match d {
                ::natnet::DataSet::RigidBody(r) => {
                    Some((r.name.clone(), r.id, r.parent_id, r.offset))
                }
                _ => None,
            })
            .collect();
        let want: Vec<_> = defs()
            .into_iter()
            .map(|d| (d.name, d.id, d.parent_id, d.offset_m))
            .collect();
        assert_eq!(names, want, "{v}");
    }
    let mut info = Vec::new();
    natnet::encode_server_info(&server_info(), &mut info);
    let s = ::natnet::ServerInfo::parse(&info).unwrap();
    assert_eq!(s.application_name, "incline emulate");
    assert_eq!(s.protocol_version, ::natnet::Version::V4_1);
    assert_eq!(s.high_res_clock_frequency, 1_000_000_000);
    assert_eq!(
        (
            s.connection.data_port,
            s.connection.multicast,
            s.connection.multicast_group
        ),
        (1511, true, [239, 255, 42, 99])
    );
}

#[test]
fn pypi_natnet_decodes_our_golden_frames_with_every_section() {
    require_module("natnet", "natnet==0.3.0");
    let e = extras();
    for (v, s) in VERSIONS {
        let path = golden_path(&format!("natnet_frame_v{s}.hex"));
        let (code, r, err) = run_python(
            &[
                script("natnet_check.py").to_str().unwrap(),
                "decode",
                s,
                path.to_str().unwrap(),
            ],
            Duration::from_secs(30),
        );
        assert_eq!(code, 0, "{r}\n{err}");
        let pkt = frame_packet(v);
        assert_eq!(r["msg_id"], 7);
        assert_eq!(r["size"].as_u64().unwrap() as usize, pkt.len() - 4);
        // PyPI natnet reads no end-of-data tag and no 4.1 precision timestamp.
        let unread = 4 + if v >= Version::V4_1 { 8 } else { 0 };
        assert_eq!(
            r["consumed"].as_u64().unwrap() as usize,
            pkt.len() - unread,
            "{s}"
        );
        assert_eq!(r["frame"], K);
        for (g, w) in r["bodies"].as_array().unwrap().iter().zip(&bodies(K)) {
            assert_eq!(g["id"], w.id);
            for i in 0..3 {
                assert_eq!(f(&g["pos"][i]), w.pos_m[i] as f64);
            }
            for i in 0..4 {
                assert_eq!(f(&g["rot"][i]), w.quat_xyzw[i] as f64);
            }
        }
        let ms = r["marker_sets"].as_array().unwrap();
        assert_eq!(ms.len(), e.marker_sets.len());
        for (g, (name, markers)) in ms.iter().zip(&e.marker_sets) {
            assert_eq!(g[0], name.as_str());
            assert_eq!(g[1].as_array().unwrap().len(), markers.len());
        }
        assert_eq!(r["legacy_markers"], e.legacy_markers.len());
        let sk = r["skeletons"].as_array().unwrap();
        assert_eq!(sk[0][0], e.skeletons[0].0);
        for (g, w) in sk[0][1].as_array().unwrap().iter().zip(&e.skeletons[0].1) {
            assert_eq!(g["id"], w.id);
            assert_eq!(f(&g["pos"][0]), w.pos_m[0] as f64);
        }
        if v >= Version::V4_1 {
            assert_eq!(r["assets"][0][0], e.assets[0].0);
            assert_eq!(r["assets"][0][2], e.assets[0].2.len());
        }
        let lm = r["labeled_markers"].as_array().unwrap();
        assert_eq!(lm.len(), e.labeled_markers.len());
        for (g, w) in lm.iter().zip(&e.labeled_markers) {
            assert_eq!(g[0], w.id);
            assert_eq!(f(&g[2]), w.size_m as f64);
            assert_eq!(g[3], w.params);
            assert_eq!(f(&g[4]), w.residual_m as f64);
        }
        let fp = r["force_plates"].as_array().unwrap();
        assert_eq!(fp[0][0], e.force_plates[0].0);
        assert_eq!(
            fp[0][1].as_array().unwrap().len(),
            e.force_plates[0].1.len()
        );
        assert_eq!(r["devices"].as_array().unwrap().len(), e.devices.len());
        let t = timing(K);
        assert_eq!(f(&r["timestamp"]), t.timestamp_s);
        assert_eq!(r["transmit"], t.transmit_ticks);
    }
}

#[test]
fn our_decoder_reads_the_frames_the_natnet_crate_encodes() {
    use ::natnet::{PlannedBody, PlannedSections, SyntheticServer};
    for (v, _) in VERSIONS {
        let server = SyntheticServer::new(crate_version(v), 1_000_000);
        let planned = [
            PlannedBody::tracked(3, [1.0, 2.0, 3.0], [0.0, 0.0, 0.38268343, 0.9238795]),
            PlannedBody::tracked(4, [-1.0, 0.5, 0.25], [0.0, 0.0, 0.0, 1.0]),
        ];
        let bone = ::natnet::RigidBody {
            id: 9,
            position: [0.1, 0.2, 0.3],
            orientation: [0.0, 0.0, 0.0, 1.0],
            mean_marker_error: 0.0,
            params: 1,
        };
        let lm = ::natnet::LabeledMarker {
            id: 5,
            position: [1.0, 1.0, 1.0],
            size: 0.01,
            params: 0,
            residual: 0.0,
        };
        let sections = PlannedSections {
            skeletons: vec![::natnet::Skeleton {
                id: 1,
                rigid_bodies: vec![bone, bone],
            }],
            assets: if v >= Version::V4_1 {
                vec![::natnet::Asset {
                    id: 2,
                    rigid_bodies: vec![bone],
                    markers: vec![lm],
                }]
            } else {
                vec![]
            },
            force_plates: vec![::natnet::ForcePlate {
                id: 1,
                channels: vec![vec![1.0, 2.0], vec![]],
            }],
            devices: vec![::natnet::Device {
                id: 3,
                channels: vec![vec![0.5]],
            }],
        };
        let mut fr = server
            .frame_with_sections(77, 12.5, &planned, &sections)
            .unwrap();
        fr.marker_sets = vec![::natnet::MarkerSet {
            name: "set".into(),
            markers: vec![[0.0, 1.0, 2.0]; 3],
        }];
        fr.other_markers = vec![[5.0, 5.0, 5.0]];
        fr.labeled_markers = vec![lm; 6];
        fr.timing.transmit += 5_000;
        let pkt = fr.to_datagram(crate_version(v)).unwrap();
        let mut ours = FrameOfData::default();
        natnet::decode_frame_into(&pkt, v, &mut ours).unwrap();
        assert_eq!(ours.frame_number, 77);
        let got: Vec<_> = ours
            .rigid_bodies
            .iter()
            .map(|b| (b.id, b.pos_m, b.quat_xyzw, b.tracking_valid()))
            .collect();
        let want: Vec<_> = planned
            .iter()
            .map(|b| (b.id, b.position, b.orientation, b.tracking_valid))
            .collect();
        assert_eq!(got, want, "{v}");
        assert_eq!(ours.timing.timestamp_s, 12.5);
        assert_eq!(ours.timing.camera_mid_exposure_ticks, 12_500_000);
        assert_eq!(ours.timing.transmit_ticks, 12_505_000);
        assert!((ours.timing.latency_s(1_000_000) - 0.005).abs() < 1e-12);
        let s = ours.skipped;
        assert_eq!(
            (
                s.marker_sets,
                s.legacy_markers,
                s.skeletons,
                s.labeled_markers,
                s.force_plates,
                s.devices
            ),
            (1, 1, 1, 6, 1, 1),
            "{v}"
        );
        assert_eq!(s.assets, if v >= Version::V4_1 { 1 } else { 0 });
    }
}
