//! A Python client speaking the Foxglove WebSocket protocol (live/tests/ws_client.py)
//! subscribes to every channel of a live server fed at 500/120/10 Hz and checks it
//! gets each at its rate with the content that was fed.

use incline_controller::analysis::analyze;
use incline_live::scene::{SceneBuilder, SceneConfig, SceneGeometry, SceneTopic};
use incline_live::{LiveConfig, LiveServer, VehiclePose};
use incline_runtime::model::{SlopeParams, TetherParams, VehicleParams};
use incline_runtime::msg::{ControllerStatus, GroundTruth, Header, LinkStatus, MocapPose};
use nalgebra::Vector3;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

fn python() -> Command {
    let deps = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/python_deps.py");
    let st = Command::new("python3")
        .arg(deps)
        .status()
        .expect("python3 runs");
    assert!(st.success(), "scripts/python_deps.py failed");
    Command::new("python3")
}

fn header(t_ns: u64, seq: u64) -> Header {
    Header {
        sample_time_ns: t_ns,
        publish_time_ns: t_ns,
        seq,
    }
}

// The encoders take the place of the recorder's `to_json::<T>` (same signature).
fn truth_json(m: &GroundTruth, out: &mut Vec<u8>) {
    serde_json::to_writer(
        out,
        &json!({"seq": m.header.seq, "t": m.header.sample_time_ns,
                "pos_world_m": m.pos_world_m, "tension_n": m.tension_n}),
    )
    .unwrap();
}

fn mocap_json(m: &MocapPose, out: &mut Vec<u8>) {
    serde_json::to_writer(
        out,
        &json!({"seq": m.header.seq, "t": m.header.sample_time_ns,
                "pos_world_m": m.pos_world_m, "quat_world_from_body_wxyz": m.quat_world_from_body}),
    )
    .unwrap();
}

fn link_json(m: &LinkStatus) -> Vec<u8> {
    serde_json::to_vec(&json!({"seq": m.header.seq, "t": m.header.sample_time_ns,
                               "frames_received": m.frames_received}))
    .unwrap()
}

fn schema(title: &str) -> Vec<u8> {
    serde_json::to_vec(&json!({"type": "object", "title": title})).unwrap()
}

fn geometry() -> SceneGeometry {
    let v = VehicleParams::default();
    let s = SlopeParams::default();
    let t = TetherParams::default();
    let a = analyze(&v, &s, &t, Vector3::new(0.0, 0.0, 0.0)).unwrap();
    SceneGeometry::new(&a, &v, &t)
}

/// What the feeder sent, in order.
#[derive(Default)]
struct Fed {
    truth: Vec<GroundTruth>,
    mocap: Vec<MocapPose>,
    link: Vec<LinkStatus>,
    /// The scene inputs in the order the drain thread saw them.
    scene: Vec<SceneFeed>,
}

#[derive(Clone, Copy)]
enum SceneFeed {
    Vehicle(VehiclePose),
    Status(ControllerStatus),
}

fn truth_at(k: u64, t_ns: u64) -> GroundTruth {
    let s = k as f64 * 0.002;
    let yaw = 0.3 * s;
    GroundTruth {
        header: header(t_ns, k),
        pos_world_m: [0.8 + 0.1 * s.sin(), 0.05 * s.cos(), 0.6 + 0.01 * s],
        quat_world_from_body: [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()],
        tension_n: 2.0 + (3.0 * s).sin(),
        ..Default::default()
    }
}

fn status_at(k: u64, t_ns: u64) -> ControllerStatus {
    let s = k as f64 * 0.002;
    ControllerStatus {
        header: header(t_ns, k),
        q_rad: [0.5 + 0.1 * s.sin(), 0.02 * s],
        tethered: 1,
        // A phase change every second.
        phase: 6 + ((k / 500) % 2) as u8,
        ..Default::default()
    }
}

#[test]
fn python_client_receives_every_channel_at_its_rate_with_the_fed_content() {
    const FEED_S: f64 = 4.0;
    let live = LiveServer::start(&LiveConfig {
        addr: "127.0.0.1:0".to_string(),
        ..Default::default()
    })
    .expect("server starts");
    let truth = live
        .json_channel(
            "/truth",
            "incline::GroundTruth/v1",
            &schema("GroundTruth"),
            truth_json,
        )
        .unwrap();
    let mocap = live
        .json_channel(
            "/mocap",
            "incline::MocapPose/v1",
            &schema("MocapPose"),
            mocap_json,
        )
        .unwrap();
    let link = live
        .bytes_channel(
            "/link_status",
            "incline::LinkStatus/v1",
            "jsonschema",
            &schema("LinkStatus"),
            "json",
            256,
        )
        .unwrap();
    let scene_cfg = SceneConfig::default();
    let scene = live.scene(geometry(), scene_cfg).unwrap();
    assert!(live
        .json_channel("/truth", "x", &schema("x"), truth_json)
        .is_err());

    let out = std::env::temp_dir().join(format!("incline-live-ws-{}.json", std::process::id()));
    let url = format!("ws://127.0.0.1:{}", live.port());
    let mut client = python()
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/ws_client.py"))
        .arg(&url)
        .arg(format!("{}", FEED_S - 0.5))
        .arg(&out)
        .spawn()
        .expect("client starts");

    // Wait for the client, then give it time to subscribe.
    let t0 = Instant::now();
    while live.client_count() == 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "client never connected"
        );
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(300));

    // Feed in real time: truth, scene vehicle and status at 500 Hz, mocap at 120 Hz,
    // link status at 10 Hz; log time = ns since the feed started (+1 s).
    let mut fed = Fed::default();
    let start = Instant::now();
    let (mut n_mocap, mut n_link) = (0u64, 0u64);
    let mut k = 0u64;
    let mut send_cost_ns = Vec::new();
    loop {
        let next = start + Duration::from_micros(2000 * k);
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        }
        let el = start.elapsed().as_secs_f64();
        if el > FEED_S {
            break;
        }
        k += 1;
        let t_ns = 1_000_000_000 + k * 2_000_000;
        let m = truth_at(k, t_ns);
        let c0 = Instant::now();
        assert!(truth.send(t_ns, &m));
        send_cost_ns.push(c0.elapsed().as_nanos() as u64);
        fed.truth.push(m);
        let v = VehiclePose::from(&m);
        assert!(scene.vehicle(t_ns, &v));
        fed.scene.push(SceneFeed::Vehicle(v));
        let s = status_at(k, t_ns);
        assert!(scene.status(t_ns, &s));
        fed.scene.push(SceneFeed::Status(s));
        while (n_mocap as f64) < el * 120.0 {
            n_mocap += 1;
            let p = MocapPose {
                header: header(t_ns, n_mocap),
                pos_world_m: m.pos_world_m,
                quat_world_from_body: m.quat_world_from_body,
            };
            assert!(mocap.send(t_ns, &p));
            fed.mocap.push(p);
        }
        while (n_link as f64) < el * 10.0 {
            n_link += 1;
            let l = LinkStatus {
                header: header(t_ns, n_link),
                frames_received: n_link * 7,
                ..Default::default()
            };
            assert!(link.send(t_ns, &link_json(&l)));
            fed.link.push(l);
        }
    }
    let st = client.wait().expect("client ran");
    let stats = live.stop();
    assert!(st.success(), "ws_client.py failed");
    let summary: Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    let _ = std::fs::remove_file(&out);
    assert_eq!(summary["errors"], json!([]), "client errors");
    assert_eq!(summary["subprotocol"], "foxglove.sdk.v1");
    assert_eq!(summary["server_info"]["name"], "incline");
    for s in &stats {
        assert_eq!(s.dropped, 0, "{s:?}");
    }
    send_cost_ns.sort_unstable();
    eprintln!(
        "caller's cost per send (push into the queue, live drain running): median {} ns, p99 {} ns, max {} ns",
        send_cost_ns[send_cost_ns.len() / 2],
        send_cost_ns[send_cost_ns.len() * 99 / 100],
        send_cost_ns.last().unwrap()
    );

    let channels = summary["channels"].as_object().unwrap();
    let mut expected_topics: Vec<&str> = vec!["/truth", "/mocap", "/link_status"];
    expected_topics.extend(SceneTopic::ALL.iter().map(|t| t.name()));
    for t in &expected_topics {
        assert!(channels.contains_key(*t), "{t} not advertised");
    }
    assert_eq!(channels.len(), expected_topics.len());
    assert_eq!(channels["/tf"]["schema_name"], "foxglove.FrameTransform");
    assert_eq!(
        channels["/scene/tether"]["schema_name"],
        "foxglove.SceneUpdate"
    );
    assert_eq!(channels["/truth"]["schema_encoding"], "jsonschema");

    // JSON channels: rate over the client's window, and each message equals the fed one.
    let window = FEED_S - 0.5;
    let check_json = |topic: &str, rate_hz: f64, fed: &BTreeMap<u64, Vec<u8>>| {
        let rx = channels[topic]["received"].as_array().unwrap();
        let n = rx.len() as f64;
        assert!(
            n > 0.6 * rate_hz * window && n < 1.2 * rate_hz * window,
            "{topic}: {n} messages in {window} s at {rate_hz} Hz"
        );
        let mut last_seq = 0;
        for item in rx {
            let v = &item["value"];
            let seq = v["seq"].as_u64().unwrap();
            assert!(seq > last_seq, "{topic}: out of order");
            last_seq = seq;
            let want: Value = serde_json::from_slice(&fed[&seq]).unwrap();
            assert_eq!(v, &want, "{topic} seq {seq}");
            assert_eq!(
                item["log_time"].as_u64().unwrap(),
                want["t"].as_u64().unwrap()
            );
        }
        // Contiguous once subscribed: nothing lost on the way.
        let first = rx[0]["value"]["seq"].as_u64().unwrap();
        assert_eq!(last_seq - first + 1, rx.len() as u64, "{topic}: gaps");
        let recv: Vec<f64> = rx.iter().map(|i| i["recv_s"].as_f64().unwrap()).collect();
        let measured = (n - 1.0) / (recv[recv.len() - 1] - recv[0]);
        eprintln!("{topic}: {n} messages, {measured:.1} Hz at the client (fed {rate_hz} Hz)");
        assert!(
            (measured - rate_hz).abs() < 0.3 * rate_hz,
            "{topic}: {measured} Hz"
        );
    };
    let enc = |f: &dyn Fn(&mut Vec<u8>)| {
        let mut b = Vec::new();
        f(&mut b);
        b
    };
    let fed_truth: BTreeMap<u64, Vec<u8>> = fed
        .truth
        .iter()
        .map(|m| (m.header.seq, enc(&|b| truth_json(m, b))))
        .collect();
    let fed_mocap: BTreeMap<u64, Vec<u8>> = fed
        .mocap
        .iter()
        .map(|m| (m.header.seq, enc(&|b| mocap_json(m, b))))
        .collect();
    let fed_link: BTreeMap<u64, Vec<u8>> = fed
        .link
        .iter()
        .map(|m| (m.header.seq, link_json(m)))
        .collect();
    check_json("/truth", 500.0, &fed_truth);
    check_json("/mocap", 120.0, &fed_mocap);
    check_json("/link_status", 10.0, &fed_link);

    // Scene channels: a replica builder fed the same inputs produces, byte for byte,
    // every message the client got; decoded fields match the fed poses.
    let mut replica = SceneBuilder::new(geometry(), scene_cfg);
    let mut expected: BTreeMap<(&str, u64), Vec<Vec<u8>>> = BTreeMap::new();
    let mut out_msgs = Vec::new();
    for f in &fed.scene {
        out_msgs.clear();
        match f {
            SceneFeed::Vehicle(v) => replica.vehicle(v, &mut out_msgs),
            SceneFeed::Status(s) => replica.status(s, &mut out_msgs),
        }
        for m in &out_msgs {
            let mut b = Vec::new();
            m.encode(&mut b);
            let t = incline_live::scene::message_time_ns(m).unwrap();
            expected.entry((m.topic().name(), t)).or_default().push(b);
        }
    }
    let b64 = |s: &str| -> Vec<u8> { base64_decode(s) };
    let pos_by_t: BTreeMap<u64, [f64; 3]> = fed
        .truth
        .iter()
        .map(|m| (m.header.sample_time_ns, m.pos_world_m))
        .collect();
    let scene_rate = 1e9 / scene_cfg.period_ns as f64;
    for topic in SceneTopic::ALL {
        let rx = channels[topic.name()]["received"].as_array().unwrap();
        let n = rx.len() as f64;
        let rate = match topic {
            SceneTopic::Slope | SceneTopic::Landing | SceneTopic::Vehicle => 1.0,
            SceneTopic::PhaseLog => 1.0,
            _ => scene_rate,
        };
        assert!(
            n >= (0.6 * rate * window).floor() && n <= 1.2 * rate * window + 2.0,
            "{}: {n} messages in {window} s, expected about {rate} Hz",
            topic.name()
        );
        for item in rx {
            let raw = b64(item["raw_b64"].as_str().unwrap());
            let v = &item["value"];
            let t = item["log_time"].as_u64().unwrap();
            let candidates = expected
                .iter()
                .filter(|((tp, _), _)| *tp == topic.name())
                .flat_map(|(_, v)| v.iter());
            assert!(
                candidates.into_iter().any(|b| *b == raw),
                "{}: a message the builder never made",
                topic.name()
            );
            match topic {
                SceneTopic::Tf => {
                    let p = pos_by_t[&t];
                    assert_eq!(v["parent_frame_id"], "world");
                    assert_eq!(v["child_frame_id"], "body");
                    let tr = &v["translation"];
                    for (i, a) in ["x", "y", "z"].iter().enumerate() {
                        assert!((tr[a].as_f64().unwrap_or(0.0) - p[i]).abs() < 1e-12);
                    }
                }
                SceneTopic::Tether => {
                    let pts = v["entities"][0]["lines"][0]["points"].as_array().unwrap();
                    assert_eq!(pts.len(), 2);
                    let p = pos_by_t[&t];
                    assert!((pts[1]["x"].as_f64().unwrap() - p[0]).abs() < 1e-12);
                }
                SceneTopic::PhaseLog => {
                    let msg = v["message"].as_str().unwrap();
                    assert!(
                        msg.contains("takeoff") || msg.contains("tethered_hover"),
                        "{msg}"
                    );
                }
                _ => {}
            }
        }
    }
}

/// Standard base64 (the client's encoding of raw payloads).
fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| -> u32 {
        match c {
            b'A'..=b'Z' => (c - b'A') as u32,
            b'a'..=b'z' => (c - b'a' + 26) as u32,
            b'0'..=b'9' => (c - b'0' + 52) as u32,
            b'+' => 62,
            b'/' => 63,
            _ => panic!("bad base64"),
        }
    };
    let bytes: Vec<u8> = s.bytes().filter(|c| *c != b'=').collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let mut acc = 0u32;
        for (i, c) in chunk.iter().enumerate() {
            acc |= val(*c) << (18 - 6 * i);
        }
        out.push((acc >> 16) as u8);
        if chunk.len() > 2 {
            out.push((acc >> 8) as u8);
        }
        if chunk.len() > 3 {
            out.push(acc as u8);
        }
    }
    out
}
