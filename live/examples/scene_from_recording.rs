//! Adds the 3D scene to a finished `incline sim --record` file: reads its `/truth`,
//! `/reference`, `/tether` and `/phase` channels and writes the scene channels
//! ([`incline_live::SceneTopic::ALL`]) into a new MCAP, through the same
//! [`SceneBuilder`] and [`McapScene`] the live server and the recorder use.
//!
//! usage: cargo run -p incline-live --release --example scene_from_recording -- IN.mcap OUT.mcap
//!
//! The geometry is the default configuration's with the recording's slope tilt and
//! tether length (metadata `incline.params`); the computed anchor must match the
//! recorded one, or it stops.

use incline_controller::analysis::analyze;
use incline_live::{McapScene, SceneBuilder, SceneConfig, SceneGeometry, VehiclePose};
use incline_runtime::model::{SlopeParams, TetherParams, VehicleParams};
use incline_runtime::msg::{ControllerStatus, GroundTruth, Header};
use nalgebra::Vector3;
use serde_json::Value;
use std::collections::BTreeMap;

fn nums<const N: usize>(v: &Value) -> [f64; N] {
    let mut out = [0.0; N];
    for (i, x) in v.as_array().expect("array").iter().enumerate().take(N) {
        out[i] = x.as_f64().unwrap_or(f64::NAN);
    }
    out
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let [_, input, output] = args.as_slice() else {
        return Err("usage: scene_from_recording IN.mcap OUT.mcap".into());
    };
    let bytes = std::fs::read(input)?;
    let summary = mcap::Summary::read(&bytes)?.ok_or("no summary")?;
    let mut params: BTreeMap<String, String> = BTreeMap::new();
    for idx in &summary.metadata_indexes {
        let m = mcap::read::metadata(&bytes, idx)?;
        if m.name == "incline.params" {
            params = m.metadata;
        }
    }
    let get = |k: &str| -> Result<f64, String> {
        params
            .get(k)
            .ok_or(format!("metadata incline.params has no {k}"))?
            .parse::<f64>()
            .map_err(|e| format!("{k}: {e}"))
    };
    let vehicle = VehicleParams::default();
    let slope = SlopeParams {
        tilt_deg: get("slope_tilt_deg")?,
        ..Default::default()
    };
    let tether = TetherParams {
        length_m: get("tether_length_m")?,
        ..Default::default()
    };
    let a = analyze(&vehicle, &slope, &tether, Vector3::zeros())?;
    let recorded_anchor: Vec<f64> = serde_json::from_str(&params["anchor_world_m"])?;
    let err = (a.anchor_world_m - Vector3::from_column_slice(&recorded_anchor)).norm();
    if err > 1e-9 {
        return Err(
            format!("the default geometry puts the anchor {err} m from the recorded one").into(),
        );
    }
    let g = SceneGeometry::new(&a, &vehicle, &tether);
    let mut builder = SceneBuilder::new(g, SceneConfig::default());

    let file = std::io::BufWriter::new(std::fs::File::create(output)?);
    let mut w = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .create(file)?;
    let mut scene = McapScene::register(&mut w)?;
    let mut msgs = Vec::new();
    let mut phase = 0u8;
    let mut tethered = false;
    let mut n_in = 0usize;
    for m in mcap::MessageStream::new(&bytes)? {
        let m = m?;
        let topic = m.channel.topic.as_str();
        if !matches!(topic, "/truth" | "/reference" | "/tether" | "/phase") {
            continue;
        }
        n_in += 1;
        let v: Value = serde_json::from_slice(&m.data)?;
        let t = m.log_time;
        let header = Header {
            sample_time_ns: t,
            publish_time_ns: t,
            seq: v["header"]["seq"].as_u64().unwrap_or(0),
        };
        msgs.clear();
        match topic {
            "/phase" => {
                phase = v["index"].as_u64().unwrap_or(0) as u8;
                builder.phase(t, phase, &mut msgs);
            }
            "/tether" => tethered = !v["nominal_n"].is_null(),
            "/truth" => {
                let truth = GroundTruth {
                    header,
                    pos_world_m: nums(&v["pos_world_m"]),
                    quat_world_from_body: nums(&v["quat_world_from_body_wxyz"]),
                    tension_n: v["tension_n"].as_f64().unwrap_or(f64::NAN),
                    ..Default::default()
                };
                builder.vehicle(&VehiclePose::from(&truth), &mut msgs);
            }
            _ => {
                let s = ControllerStatus {
                    header,
                    q_rad: [
                        v["phi_rad"].as_f64().unwrap_or(f64::NAN),
                        v["delta_rad"].as_f64().unwrap_or(f64::NAN),
                    ],
                    theta_a_rad: v["theta_a_rad"].as_f64().unwrap_or(f64::NAN),
                    phase,
                    tethered: u8::from(tethered),
                    ..Default::default()
                };
                builder.status(&s, &mut msgs);
            }
        }
        scene.write(&mut w, t, &msgs)?;
    }
    w.finish()?;
    eprintln!("{n_in} messages in, scene written to {output}");
    Ok(())
}
