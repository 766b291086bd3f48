//! The MCAP writer: one channel per topic, JSON messages with a JSON Schema per
//! channel (Foxglove, the `mcap` CLI and Python's `mcap` open it). `log_time` is when
//! the recorder got the message, `publish_time` the header's publish time. It knows
//! nothing of the simulation: the sim recorder and the shm tap both feed it.
//! With [`Recorder::with_scene`] it also writes the 3D scene channels (`/tf`,
//! `/scene/*`, `/phase/log`) in Foxglove's well-known protobuf schemas.

use crate::config::Config;
use nalgebra::Vector3;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use super::schema::{to_json, Recordable};
use super::sink::Sink;
use incline_live::{
    McapScene, SceneBuilder, SceneConfig, SceneGeometry, SceneMessage, VehiclePose,
};
use incline_runtime::msg::ControllerStatus;

/// Why a recording could not be written.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("mcap: {0}")]
    Mcap(#[from] mcap::McapError),
    #[error("{path}: {source}")]
    Create {
        path: String,
        source: std::io::Error,
    },
    #[error("landing analysis: {0}")]
    Analysis(#[from] incline_controller::analysis::AnalysisError),
    #[error(transparent)]
    Live(#[from] incline_live::LiveError),
}

/// An MCAP file being written: one channel per topic, added on its first message.
pub struct Recorder<W: Write + Seek> {
    writer: mcap::Writer<W>,
    /// (topic, channel id, next sequence number); a handful of topics: linear search.
    channels: Vec<(&'static str, u16, u32)>,
    buf: Vec<u8>,
    scene: Option<Scene>,
    /// Messages written, scene messages included.
    messages: u64,
}

/// The scene channels of a recording and the builder that feeds them.
struct Scene {
    channels: McapScene,
    builder: SceneBuilder,
    out: Vec<SceneMessage>,
}

impl<W: Write + Seek> std::fmt::Debug for Recorder<W> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recorder")
            .field("channels", &self.channels)
            .finish_non_exhaustive()
    }
}

impl Recorder<BufWriter<File>> {
    /// Creates (truncates) the file at `path`.
    pub fn create(path: &Path) -> Result<Self, RecordError> {
        let file = File::create(path).map_err(|source| RecordError::Create {
            path: path.display().to_string(),
            source,
        })?;
        Self::new(BufWriter::new(file))
    }
}

impl<W: Write + Seek> Recorder<W> {
    /// Starts an MCAP stream on `w` (zstd-compressed chunks, profile "").
    pub fn new(w: W) -> Result<Self, RecordError> {
        let opts = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .compression_threads(0)
            .library(concat!("incline ", env!("CARGO_PKG_VERSION")));
        Ok(Recorder {
            writer: opts.create(w)?,
            channels: Vec::with_capacity(16),
            buf: Vec::with_capacity(2048),
            scene: None,
            messages: 0,
        })
    }

    /// Adds the 3D scene channels of a run with this geometry; the scene is then
    /// built from [`Sink::vehicle`] and [`Sink::status`].
    pub fn with_scene(mut self, geometry: SceneGeometry) -> Result<Self, RecordError> {
        self.scene = Some(Scene {
            channels: McapScene::register(&mut self.writer)?,
            builder: SceneBuilder::new(geometry, SceneConfig::default()),
            out: Vec::with_capacity(16),
        });
        Ok(self)
    }

    /// Messages written so far (scene messages included).
    pub fn messages(&self) -> u64 {
        self.messages
    }

    fn write_scene(&mut self, log_time_ns: u64) -> Result<(), RecordError> {
        if let Some(s) = &mut self.scene {
            s.channels.write(&mut self.writer, log_time_ns, &s.out)?;
            self.messages += s.out.len() as u64;
            s.out.clear();
        }
        Ok(())
    }

    /// Writes `msg` on its default topic, received at `log_time_ns`.
    pub fn write<T: Recordable>(&mut self, log_time_ns: u64, msg: &T) -> Result<(), RecordError> {
        self.write_on(T::TOPIC, log_time_ns, msg)
    }

    /// Writes `msg` on `topic`; a topic keeps the type of its first message.
    pub fn write_on<T: Recordable>(
        &mut self,
        topic: &'static str,
        log_time_ns: u64,
        msg: &T,
    ) -> Result<(), RecordError> {
        let idx = match self.channels.iter().position(|c| c.0 == topic) {
            Some(i) => i,
            None => {
                let schema =
                    self.writer
                        .add_schema(T::SCHEMA_NAME, "jsonschema", &T::json_schema())?;
                let id = self
                    .writer
                    .add_channel(schema, topic, "json", &BTreeMap::new())?;
                self.channels.push((topic, id, 0));
                self.channels.len() - 1
            }
        };
        let (_, channel_id, seq) = &mut self.channels[idx];
        *seq += 1;
        let header = mcap::records::MessageHeader {
            channel_id: *channel_id,
            sequence: *seq,
            log_time: log_time_ns,
            publish_time: msg.header().publish_time_ns,
        };
        to_json(msg, &mut self.buf);
        self.writer.write_to_known_channel(&header, &self.buf)?;
        self.messages += 1;
        Ok(())
    }

    /// A metadata record (e.g. the vehicle parameters the plots need).
    pub fn metadata(&mut self, name: &str, entries: &[(&str, String)]) -> Result<(), RecordError> {
        let metadata = entries
            .iter()
            .map(|(k, v)| (k.to_string(), v.clone()))
            .collect();
        self.writer.write_metadata(&mcap::records::Metadata {
            name: name.to_string(),
            metadata,
        })?;
        Ok(())
    }

    /// Writes the summary and footer; returns the sink.
    pub fn finish(mut self) -> Result<W, RecordError> {
        self.writer.finish()?;
        Ok(self.writer.into_inner())
    }
}

impl<W: Write + Seek> Sink for Recorder<W> {
    fn put<T: Recordable + Copy + Send + 'static>(
        &mut self,
        topic: &'static str,
        log_time_ns: u64,
        msg: &T,
    ) -> Result<(), RecordError> {
        self.write_on(topic, log_time_ns, msg)
    }
    fn vehicle(&mut self, log_time_ns: u64, v: &VehiclePose) -> Result<(), RecordError> {
        if let Some(s) = &mut self.scene {
            s.builder.vehicle(v, &mut s.out);
        }
        self.write_scene(log_time_ns)
    }
    fn status(&mut self, log_time_ns: u64, st: &ControllerStatus) -> Result<(), RecordError> {
        if let Some(s) = &mut self.scene {
            s.builder.status(st, &mut s.out);
        }
        self.write_scene(log_time_ns)
    }
    fn metadata(&mut self, name: &str, entries: &[(&str, String)]) -> Result<(), RecordError> {
        Recorder::metadata(self, name, entries)
    }
    fn close(self) -> Result<(), RecordError> {
        let mut w = self.finish()?;
        w.flush().map_err(mcap::McapError::Io)?;
        Ok(())
    }
}

/// The scene's fixed geometry of a run of `cfg` (its landing analysis).
pub fn scene_geometry(cfg: &Config) -> Result<SceneGeometry, RecordError> {
    let a = cfg.analysis()?;
    Ok(SceneGeometry::new(&a, &cfg.vehicle, &cfg.tether))
}

/// Metadata record holding the vehicle and tether parameters of a recording.
pub const METADATA_NAME: &str = "incline.params";

/// The parameters of a run that the plot reads, as [`METADATA_NAME`] entries (the
/// recorder adds `time_origin_ns`).
pub fn run_metadata(
    cfg: &Config,
    a: &incline_controller::analysis::LandingAnalysis,
) -> Vec<(&'static str, String)> {
    let v3 = |v: Vector3<f64>| format!("[{}, {}, {}]", v.x, v.y, v.z);
    vec![
        ("thrust_coeff", cfg.vehicle.thrust_coeff.to_string()),
        ("mass_kg", cfg.vehicle.mass_kg.to_string()),
        ("tether_length_m", cfg.tether.length_m.to_string()),
        ("slope_tilt_deg", cfg.slope.tilt_deg.to_string()),
        ("anchor_world_m", v3(a.anchor_world_m)),
        ("phi_star_deg", a.phi_rad.to_degrees().to_string()),
        ("theta_a_star_deg", a.theta_a_rad.to_degrees().to_string()),
        ("control_period_s", cfg.sim.control_period_s.to_string()),
        ("seed", cfg.sim.seed.to_string()),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::schema::PhaseChange;
    use incline_runtime::msg::{Header, MocapPose};

    fn json(v: &[u8]) -> serde_json::Value {
        serde_json::from_slice(v).expect("valid JSON")
    }

    #[test]
    fn scene_channels_are_foxglove_protobuf_and_counted() {
        let cfg = Config::default();
        let mut rec = Recorder::new(std::io::Cursor::new(Vec::new()))
            .unwrap()
            .with_scene(scene_geometry(&cfg).unwrap())
            .unwrap();
        for k in 0..100u64 {
            let t = k * 2_000_000;
            let v = VehiclePose {
                sample_time_ns: t,
                pos_world_m: [0.5, 0.0, 0.8],
                quat_world_from_body: [1.0, 0.0, 0.0, 0.0],
                tension_n: Some(3.0),
            };
            Sink::vehicle(&mut rec, t, &v).unwrap();
            let s = ControllerStatus {
                header: incline_runtime::msg::Header {
                    sample_time_ns: t,
                    ..Default::default()
                },
                q_rad: [0.5, 0.0],
                phase: 2,
                tethered: 1,
                ..Default::default()
            };
            Sink::status(&mut rec, t, &s).unwrap();
        }
        let written = rec.messages();
        let bytes = rec.finish().unwrap().into_inner();
        let mut counts = BTreeMap::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            assert_eq!(m.channel.message_encoding, "protobuf");
            let schema = m.channel.schema.as_ref().unwrap();
            assert!(schema.name.starts_with("foxglove."), "{}", schema.name);
            *counts.entry(m.channel.topic.clone()).or_insert(0u64) += 1;
        }
        // 0.2 s at 500 Hz: the moving parts at 50 Hz, the fixed ones once, one phase.
        assert_eq!(counts["/tf"], 10);
        assert_eq!(counts["/scene/tether"], 10);
        assert_eq!(counts["/scene/reference"], 10);
        assert_eq!(counts["/scene/slope"], 1);
        assert_eq!(counts["/phase/log"], 1);
        assert_eq!(written, counts.values().sum::<u64>());
    }

    #[test]
    fn recorder_writes_a_readable_mcap_with_one_channel_per_topic() {
        let mut rec = Recorder::new(std::io::Cursor::new(Vec::new())).unwrap();
        for k in 1..=3u64 {
            let m = MocapPose {
                header: Header {
                    sample_time_ns: k * 1000,
                    publish_time_ns: k * 1000 + 5,
                    seq: k,
                },
                ..Default::default()
            };
            rec.write(k * 1000 + 7, &m).unwrap();
        }
        rec.write(9, &PhaseChange::default()).unwrap();
        let bytes = rec.finish().unwrap().into_inner();
        let msgs: Vec<_> = mcap::MessageStream::new(&bytes)
            .unwrap()
            .map(|m| m.unwrap())
            .collect();
        assert_eq!(msgs.len(), 4);
        let mocap: Vec<_> = msgs
            .iter()
            .filter(|m| m.channel.topic == "/mocap")
            .collect();
        assert_eq!(mocap.len(), 3);
        assert_eq!(mocap[1].log_time, 2007);
        assert_eq!(mocap[1].publish_time, 2005);
        let schema = mocap[0].channel.schema.as_ref().unwrap();
        assert_eq!(schema.name, "incline::MocapPose/v1");
        assert_eq!(schema.encoding, "jsonschema");
        assert_eq!(mocap[0].channel.message_encoding, "json");
        assert_eq!(json(&mocap[2].data)["header"]["seq"], 3);
    }
}
