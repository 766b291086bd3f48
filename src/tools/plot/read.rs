//! Reading a recording back: the series, phase changes and events the plot draws
//! from an MCAP file's bytes.

use serde_json::Value;
use std::collections::BTreeMap;

use super::PlotError;

/// Time series read back from a recording; times in s from the recording's time
/// origin (metadata `time_origin_ns`, else its first message).
#[derive(Debug, Default, Clone)]
pub struct Recording {
    /// Series by name (e.g. "phi_deg", "ref.phi_deg", "f1_n").
    pub series: BTreeMap<String, Vec<(f64, f64)>>,
    /// Phase changes (time, name, index).
    pub phases: Vec<(f64, String, u64)>,
    /// First touchdown with the motors armed (contacts 0 → >0), s.
    pub touchdown_s: Option<f64>,
    /// First motor cut (armed → disarmed), s.
    pub motors_off_s: Option<f64>,
    /// Liftoff: the last contacts >0 → 0, when the recording ends in the air, s.
    pub liftoff_s: Option<f64>,
    /// First spin-up (disarmed → armed), s.
    pub motors_on_s: Option<f64>,
    /// Metadata `incline.params`.
    pub params: BTreeMap<String, String>,
    /// Messages per topic.
    pub counts: BTreeMap<String, usize>,
    /// Times of the first and last message, s.
    pub start_s: f64,
    pub end_s: f64,
}

impl Recording {
    pub(super) fn get(&self, name: &str) -> &[(f64, f64)] {
        self.series.get(name).map(Vec::as_slice).unwrap_or(&[])
    }
}

fn num(v: &Value, key: &str) -> Option<f64> {
    v.get(key).and_then(Value::as_f64)
}

fn nums(v: &Value, key: &str) -> Vec<f64> {
    v.get(key)
        .and_then(Value::as_array)
        .map(|a| a.iter().filter_map(Value::as_f64).collect())
        .unwrap_or_default()
}

/// Reads the series the plot needs from an MCAP file's bytes.
pub fn read_recording(bytes: &[u8]) -> Result<Recording, PlotError> {
    let mut raw: Vec<(u64, String, Value)> = Vec::new();
    for m in mcap::MessageStream::new(bytes)? {
        let m = m?;
        // The 3D scene channels (protobuf) are not plotted.
        if m.channel.message_encoding != "json" {
            continue;
        }
        let topic = m.channel.topic.clone();
        let v: Value = serde_json::from_slice(&m.data).map_err(|source| PlotError::Json {
            topic: topic.clone(),
            source,
        })?;
        raw.push((m.log_time, topic, v));
    }
    raw.sort_by_key(|r| r.0);
    let mut rec = Recording::default();
    if let Ok(Some(summary)) = mcap::Summary::read(bytes) {
        for idx in &summary.metadata_indexes {
            if let Ok(md) = mcap::read::metadata(bytes, idx) {
                if md.name == crate::recording::METADATA_NAME {
                    rec.params = md.metadata;
                }
            }
        }
    }
    // The recorder names its clock's origin (sim: 0, so times match the report; up:
    // the mission start, the warm-up before it is not drawn); otherwise time starts
    // at the first message.
    let origin = rec
        .params
        .get("time_origin_ns")
        .and_then(|s| s.parse::<u64>().ok());
    if let Some(t) = origin {
        raw.retain(|r| r.0 >= t);
    }
    let first = raw.first().map_or(0, |r| r.0);
    let t0 = origin.unwrap_or(first).min(first);
    rec.start_s = (first - t0) as f64 * 1e-9;
    let deg = f64::to_degrees;
    let push = |rec: &mut Recording, name: &str, t: f64, v: Option<f64>| {
        if let Some(v) = v {
            rec.series.entry(name.to_string()).or_default().push((t, v));
        }
    };
    let mut last_contacts: Option<u64> = None;
    let mut last_armed: Option<bool> = None;
    let mut last_left_ground: Option<f64> = None;
    for (ns, topic, v) in &raw {
        let t = (ns - t0) as f64 * 1e-9;
        rec.end_s = t;
        *rec.counts.entry(topic.clone()).or_default() += 1;
        match topic.as_str() {
            "/truth/flat" => {
                for (k, name) in [
                    ("phi_rad", "phi_deg"),
                    ("phi_rate_radps", "phi_rate_dps"),
                    ("delta_rad", "delta_deg"),
                    ("delta_rate_radps", "delta_rate_dps"),
                    ("theta_a_rad", "theta_a_deg"),
                ] {
                    push(&mut rec, name, t, num(v, k).map(deg));
                }
            }
            "/reference" => {
                for (k, name) in [
                    ("phi_rad", "ref.phi_deg"),
                    ("phi_rate_radps", "ref.phi_rate_dps"),
                    ("delta_rad", "ref.delta_deg"),
                    ("delta_rate_radps", "ref.delta_rate_dps"),
                    ("theta_a_rad", "ref.theta_a_deg"),
                ] {
                    push(&mut rec, name, t, num(v, k).map(deg));
                }
            }
            "/truth" => {
                let w = nums(v, "rate_body_radps");
                for (i, name) in ["omega_x_dps", "omega_y_dps", "omega_z_dps"]
                    .iter()
                    .enumerate()
                {
                    push(&mut rec, name, t, w.get(i).copied().map(deg));
                }
                let c = v.get("contacts").and_then(Value::as_u64).unwrap_or(0);
                match last_contacts {
                    // A touchdown under power (not the settling of a vehicle that
                    // starts on the surface with its motors off).
                    Some(0) if c > 0 && last_armed == Some(true) && rec.touchdown_s.is_none() => {
                        rec.touchdown_s = Some(t)
                    }
                    Some(p) if p > 0 && c == 0 => last_left_ground = Some(t),
                    _ => {}
                }
                last_contacts = Some(c);
            }
            "/control" => {
                let f = nums(v, "rotor_force_n");
                for (i, name) in ["f1_n", "f2_n", "f3_n", "f4_n"].iter().enumerate() {
                    push(&mut rec, name, t, f.get(i).copied());
                }
                let armed = v.get("armed").and_then(Value::as_bool).unwrap_or(false);
                match last_armed {
                    Some(true) if !armed && rec.motors_off_s.is_none() => {
                        rec.motors_off_s = Some(t)
                    }
                    Some(false) if armed && rec.motors_on_s.is_none() => rec.motors_on_s = Some(t),
                    _ => {}
                }
                last_armed = Some(armed);
            }
            "/tether" => {
                push(&mut rec, "tension_true_n", t, num(v, "true_n"));
                push(&mut rec, "tension_nominal_n", t, num(v, "nominal_n"));
                push(&mut rec, "tension_estimated_n", t, num(v, "estimated_n"));
            }
            // A real-time run's commands carry the IMU sample they answer and their
            // publish instant: the estimator + controller latency.
            "/motor_command" => {
                let h = v.get("header");
                let int = |k: &str| h.and_then(|h| h.get(k)).and_then(Value::as_u64);
                if let (Some(sample), Some(publish)) =
                    (int("sample_time_ns"), int("publish_time_ns"))
                {
                    if sample > 0 && publish >= sample {
                        push(
                            &mut rec,
                            "cmd_latency_us",
                            t,
                            Some((publish - sample) as f64 * 1e-3),
                        );
                    }
                }
            }
            "/timing" => {
                push(&mut rec, "step_wall_us", t, num(v, "step_wall_us"));
                push(&mut rec, "period_us", t, num(v, "period_us"));
            }
            "/phase" => {
                let name = v.get("name").and_then(Value::as_str).unwrap_or("?");
                let index = v.get("index").and_then(Value::as_u64).unwrap_or(0);
                rec.phases.push((t, name.to_string(), index));
            }
            _ => {}
        }
    }
    // A liftoff is the last time the feet left the surface, if the run ends in the
    // air (a touchdown bounce is not one).
    if last_contacts == Some(0) {
        rec.liftoff_s = last_left_ground;
    }
    Ok(rec)
}
