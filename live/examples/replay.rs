//! Serves a finished `incline sim --record` file live, at its own pace: every recorded
//! JSON channel (with its recorded JSON Schema) and the 3D scene built from `/truth`,
//! `/reference`, `/tether` and `/phase`, through the same [`LiveServer`] a run uses.
//! For trying the layout in Foxglove without running the stack, and for checking the
//! server with a recording's real channel set.
//!
//! usage: cargo run -p incline-live --release --example replay -- IN.mcap [ADDR] [SECONDS]

use incline_controller::analysis::analyze;
use incline_live::{BytesTap, LiveConfig, LiveServer, SceneConfig, SceneGeometry, VehiclePose};
use incline_runtime::model::{SlopeParams, TetherParams, VehicleParams};
use incline_runtime::msg::{ControllerStatus, GroundTruth, Header};
use nalgebra::Vector3;
use serde_json::Value;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

fn nums<const N: usize>(v: &Value) -> [f64; N] {
    let mut out = [0.0; N];
    if let Some(a) = v.as_array() {
        for (i, x) in a.iter().enumerate().take(N) {
            out[i] = x.as_f64().unwrap_or(f64::NAN);
        }
    }
    out
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let input = args
        .get(1)
        .ok_or("usage: replay IN.mcap [ADDR] [SECONDS]")?;
    let addr = args
        .get(2)
        .cloned()
        .unwrap_or(incline_live::DEFAULT_ADDR.to_string());
    let limit_s: f64 = args.get(3).map_or(Ok(f64::INFINITY), |s| s.parse())?;
    let bytes = std::fs::read(input)?;
    let summary = mcap::Summary::read(&bytes)?.ok_or("no summary")?;
    let mut params: BTreeMap<String, String> = BTreeMap::new();
    for idx in &summary.metadata_indexes {
        let m = mcap::read::metadata(&bytes, idx)?;
        if m.name == "incline.params" {
            params = m.metadata;
        }
    }
    let num = |k: &str| -> Result<f64, String> {
        params
            .get(k)
            .ok_or(format!("no {k} in incline.params"))?
            .parse()
            .map_err(|e| format!("{k}: {e}"))
    };
    let vehicle = VehicleParams::default();
    let slope = SlopeParams {
        tilt_deg: num("slope_tilt_deg")?,
        ..Default::default()
    };
    let tether = TetherParams {
        length_m: num("tether_length_m")?,
        ..Default::default()
    };
    let a = analyze(&vehicle, &slope, &tether, Vector3::zeros())?;

    let live = LiveServer::start(&LiveConfig {
        addr: addr.clone(),
        ..Default::default()
    })?;
    eprintln!("serving {input} on ws://{addr} (port {})", live.port());
    let mut taps: BTreeMap<u16, BytesTap> = BTreeMap::new();
    for (id, ch) in &summary.channels {
        let Some(schema) = &ch.schema else { continue };
        if ch.message_encoding != "json" {
            continue;
        }
        taps.insert(
            *id,
            live.bytes_channel(
                &ch.topic,
                &schema.name,
                &schema.encoding,
                &schema.data,
                "json",
                2048,
            )?,
        );
    }
    let scene = live.scene(
        SceneGeometry::new(&a, &vehicle, &tether),
        SceneConfig::default(),
    )?;

    let start = Instant::now();
    let mut t0 = None;
    let (mut phase, mut tethered) = (0u8, false);
    for m in mcap::MessageStream::new(&bytes)? {
        let m = m?;
        let t = m.log_time;
        let first = *t0.get_or_insert(t);
        let due = Duration::from_nanos(t - first);
        if due.as_secs_f64() > limit_s {
            break;
        }
        if let Some(wait) = due.checked_sub(start.elapsed()) {
            std::thread::sleep(wait);
        }
        if let Some(tap) = taps.get(&m.channel.id) {
            tap.send(t, &m.data);
        }
        let v: Value = match m.channel.topic.as_str() {
            "/truth" | "/reference" | "/tether" | "/phase" => serde_json::from_slice(&m.data)?,
            _ => continue,
        };
        let header = Header {
            sample_time_ns: t,
            publish_time_ns: t,
            seq: v["header"]["seq"].as_u64().unwrap_or(0),
        };
        match m.channel.topic.as_str() {
            "/phase" => {
                phase = v["index"].as_u64().unwrap_or(0) as u8;
                scene.phase(t, phase);
            }
            "/tether" => tethered = !v["nominal_n"].is_null(),
            "/truth" => {
                let g = GroundTruth {
                    header,
                    pos_world_m: nums(&v["pos_world_m"]),
                    quat_world_from_body: nums(&v["quat_world_from_body_wxyz"]),
                    tension_n: v["tension_n"].as_f64().unwrap_or(f64::NAN),
                    ..Default::default()
                };
                scene.vehicle(t, &VehiclePose::from(&g));
            }
            _ => {
                let s = ControllerStatus {
                    header,
                    q_rad: [
                        v["phi_rad"].as_f64().unwrap_or(f64::NAN),
                        v["delta_rad"].as_f64().unwrap_or(f64::NAN),
                    ],
                    phase,
                    tethered: u8::from(tethered),
                    ..Default::default()
                };
                scene.status(t, &s);
            }
        }
    }
    for s in live.stop() {
        eprintln!(
            "{:24} logged {:7} unsubscribed {:7} dropped {}",
            s.topic, s.logged, s.unsubscribed, s.dropped
        );
    }
    Ok(())
}
