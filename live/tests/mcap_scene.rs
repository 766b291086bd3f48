//! The scene channels written into an MCAP (as the recorder will) validate against
//! Foxglove's schemas: live/tests/mcap_check.py decodes every message with
//! foxglove-schemas-protobuf, and the decoded fields are what was fed.

use incline_controller::analysis::analyze;
use incline_live::scene::{
    reference_point_world_m, McapScene, SceneBuilder, SceneConfig, SceneGeometry, SceneTopic,
};
use incline_live::VehiclePose;
use incline_runtime::model::{SlopeParams, TetherParams, VehicleParams};
use incline_runtime::msg::{ControllerStatus, Header};
use nalgebra::Vector3;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

fn f(v: &Value) -> f64 {
    // proto3 JSON omits zero values.
    v.as_f64().unwrap_or(0.0)
}

fn point(v: &Value) -> Vector3<f64> {
    Vector3::new(f(&v["x"]), f(&v["y"]), f(&v["z"]))
}

#[test]
fn mcap_scene_channels_decode_with_foxglove_schemas() {
    let vehicle = VehicleParams::default();
    let tether = TetherParams::default();
    let slope = SlopeParams {
        tilt_deg: 30.0,
        azimuth_deg: 20.0,
        ..Default::default()
    };
    let a = analyze(&vehicle, &slope, &tether, Vector3::new(0.5, -0.2, 0.1)).unwrap();
    let g = SceneGeometry::new(&a, &vehicle, &tether);
    let cfg = SceneConfig::default();
    let mut builder = SceneBuilder::new(g.clone(), cfg);

    let path = std::env::temp_dir().join(format!("incline-live-scene-{}.mcap", std::process::id()));
    let file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .create(file)
        .unwrap();
    let mut scene = McapScene::register(&mut w).unwrap();
    // A recorder JSON channel beside the scene, as in a recording.
    let js = w
        .add_schema("incline::Phase/v1", "jsonschema", br#"{"type":"object"}"#)
        .unwrap();
    let jc = w
        .add_channel(js, "/phase", "json", &BTreeMap::new())
        .unwrap();

    let mut fed_pos: BTreeMap<u64, [f64; 3]> = BTreeMap::new();
    let mut written: BTreeMap<&str, usize> = BTreeMap::new();
    let mut msgs = Vec::new();
    let steps = 1000u64; // 2 s at 500 Hz
    for k in 1..=steps {
        let t = k * 2_000_000;
        let s = k as f64 * 0.002;
        let v = VehiclePose {
            sample_time_ns: t,
            pos_world_m: [0.3 + 0.1 * s, -0.2, 0.9 - 0.05 * s],
            quat_world_from_body: [0.9, 0.1, -0.2, 0.3],
            tension_n: Some(3.0 * s),
        };
        fed_pos.insert(t, v.pos_world_m);
        let st = ControllerStatus {
            header: Header {
                sample_time_ns: t,
                publish_time_ns: t,
                seq: k,
            },
            q_rad: [0.6 + 0.2 * s, -0.1 * s],
            tethered: u8::from(k <= 750),
            phase: if k <= 500 { 6 } else { 7 },
            ..Default::default()
        };
        msgs.clear();
        builder.vehicle(&v, &mut msgs);
        builder.status(&st, &mut msgs);
        for m in &msgs {
            *written.entry(m.topic().name()).or_default() += 1;
        }
        scene.write(&mut w, t, &msgs).unwrap();
        if k == 1 || k == 501 {
            let header = mcap::records::MessageHeader {
                channel_id: jc,
                sequence: k as u32,
                log_time: t,
                publish_time: t,
            };
            w.write_to_known_channel(&header, br#"{"name":"x"}"#)
                .unwrap();
        }
    }
    w.finish().unwrap();
    drop(w);

    let out = path.with_extension("json");
    let deps = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/python_deps.py");
    assert!(Command::new("python3")
        .arg(deps)
        .status()
        .unwrap()
        .success());
    let st = Command::new("python3")
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/mcap_check.py"))
        .arg(&path)
        .arg(&out)
        .status()
        .unwrap();
    assert!(st.success(), "mcap_check.py failed");
    let summary: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let _ = std::fs::remove_file(&path);
    let _ = std::fs::remove_file(&out);
    assert_eq!(summary["errors"], serde_json::json!([]));
    assert_eq!(summary["other"]["/phase"], 2);

    let topics = summary["topics"].as_object().unwrap();
    for t in SceneTopic::ALL {
        let n = topics[t.name()]["messages"].as_array().unwrap().len();
        assert_eq!(n, written[t.name()], "{}", t.name());
        assert_eq!(topics[t.name()]["schema_name"], t.schema().name);
    }
    // 2 s at the scene's 50 Hz; static entities at 1 Hz; one log per phase.
    assert_eq!(written["/tf"], 100);
    assert_eq!(written["/scene/slope"], 2);
    assert_eq!(written["/phase/log"], 2);

    let msgs = |topic: &str| topics[topic]["messages"].as_array().unwrap().clone();
    for m in msgs("/tf") {
        let v = &m["value"];
        let t = m["log_time"].as_u64().unwrap();
        assert_eq!(m["publish_time"].as_u64().unwrap(), t);
        assert_eq!(v["parent_frame_id"], "world");
        assert_eq!(v["child_frame_id"], "body");
        let p = point(&v["translation"]);
        let want = fed_pos[&t];
        assert!((p - Vector3::from(want)).norm() < 1e-12);
        let q = &v["rotation"];
        let n = (f(&q["x"]).powi(2) + f(&q["y"]).powi(2) + f(&q["z"]).powi(2) + f(&q["w"]).powi(2))
            .sqrt();
        assert!((n - 1.0).abs() < 1e-12);
    }
    for m in msgs("/scene/tether") {
        let e = &m["value"]["entities"][0];
        assert_eq!(e["id"], "tether");
        let pts = e["lines"][0]["points"].as_array().unwrap();
        assert!((point(&pts[0]) - g.anchor_world_m).norm() < 1e-12);
        let c = &e["lines"][0]["color"];
        for k in ["r", "g", "b", "a"] {
            assert!((0.0..=1.0).contains(&f(&c[k])));
        }
    }
    // The slope cube's top face holds the landing point; it is thin along z_S.
    let slope_e = &msgs("/scene/slope")[0]["value"]["entities"][0];
    let cube = &slope_e["cubes"][0];
    assert!((f(&cube["size"]["z"]) - 0.01).abs() < 1e-12);
    let centre = point(&cube["pose"]["position"]);
    let z_s: Vector3<f64> = g.world_from_slope.column(2).into();
    assert!(((g.landing_point_world_m - centre).dot(&z_s) - 0.005).abs() < 1e-9);
    let vehicle_e = &msgs("/scene/vehicle")[0]["value"]["entities"][0];
    assert_eq!(vehicle_e["frame_id"], "body");
    assert_eq!(vehicle_e["frame_locked"], true);
    // Reference points lie on the tether sphere; the trail empties when untethered.
    let refs = msgs("/scene/reference");
    let mut saw_trail = false;
    for m in &refs {
        let e = &m["value"]["entities"][0];
        if let Some(lines) = e["lines"].as_array() {
            for p in lines[0]["points"].as_array().unwrap() {
                let r = (point(p) - g.anchor_world_m).norm();
                assert!((r - g.tether_length_m).abs() < 1e-9);
            }
            saw_trail = true;
        }
    }
    assert!(saw_trail);
    let last = &refs.last().unwrap()["value"]["entities"][0];
    assert!(last.get("lines").is_none() && last.get("spheres").is_none());
    let st = ControllerStatus {
        q_rad: [0.6, 0.0],
        ..Default::default()
    };
    assert!(
        ((reference_point_world_m(&g, &st) - g.anchor_world_m).norm() - g.tether_length_m).abs()
            < 1e-12
    );
    let logs = msgs("/phase/log");
    assert_eq!(logs[0]["value"]["message"], "phase takeoff (6)");
    assert_eq!(logs[1]["value"]["message"], "phase tethered_hover (7)");
    assert_eq!(logs[1]["value"]["level"], "INFO");
}
