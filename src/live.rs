//! `--live [ADDR]`: the Foxglove WebSocket live view of a run (crate `incline-live`).
//! - [`start`]: the server on `ADDR` (default [`DEFAULT_ADDR`]), the line that says
//!   where it listens;
//! - [`LiveSink`]: a [`Sink`] that sends every recorded channel (same JSON and JSON
//!   Schema as the MCAP file) and the 3D scene to the server's bounded queues (a
//!   push never blocks; a full queue drops its oldest message and counts it);
//! - log times in Unix time (Foxglove shows a date), the messages' own headers
//!   unchanged;
//! - [`LiveReport`]: per-channel counts for the run report.

use std::any::Any;
use std::sync::Arc;

use incline_live::{LiveConfig, LiveError, LiveServer, SceneConfig, SceneTap, Tap, VehiclePose};
use incline_runtime::msg::{
    ControllerStatus, GroundTruth, ImuSample, LinkStatus, MocapPose, MotorCommand, StateEstimate,
};
use serde::Serialize;

use crate::config::Config;
use crate::recording::schema::{
    to_json, ControlSample, FlatState, PhaseChange, Recordable, ReferenceSample, StepTiming,
    TetherSample,
};
use crate::recording::{scene_geometry, RecordError, Sink};

pub use incline_live::{parse_addr, DEFAULT_ADDR};

/// clap's parser of `--live`'s address: the address itself, or a clear error.
pub fn addr_parser(v: &str) -> Result<String, String> {
    parse_addr(v)
        .map(|_| v.to_string())
        .map_err(|e| e.to_string())
}

/// `--live [ADDR]` of `incline up`, `sim` (and `fly`): `#[command(flatten)]` it.
#[derive(clap::Args, Clone, Debug, Default, PartialEq, Eq)]
pub struct LiveArgs {
    /// Serve the run live to Foxglove (WebSocket) on ADDR [default: 127.0.0.1:8765];
    /// `incline sim` then runs at real-time pace.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, require_equals = false,
          default_missing_value = DEFAULT_ADDR, value_parser = addr_parser)]
    pub live: Option<String>,
}

/// Starts the live server on `addr` and prints where it listens (`prog`: the
/// command, e.g. `incline up`).
pub fn start(prog: &str, addr: &str) -> Result<Arc<LiveServer>, LiveError> {
    let live = LiveServer::start(&LiveConfig {
        addr: addr.to_string(),
        ..LiveConfig::default()
    })?;
    let (host, _) = parse_addr(addr)?;
    let host = if host.contains(':') {
        format!("[{host}]")
    } else {
        host
    };
    println!(
        "{prog}: live view on ws://{host}:{} (Foxglove: Open connection, Foxglove WebSocket; layout docs/foxglove/incline-layout.json)",
        live.port()
    );
    Ok(Arc::new(live))
}

/// Which channels a run has.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channels {
    /// `incline sim`: the in-process loop (with `/timing`).
    Sim,
    /// `incline up` (and `fly`): the shared-memory topics and what the tap derives.
    Up,
}

/// Unix time minus CLOCK_MONOTONIC, ns: what turns an `incline up` sample time into
/// Unix time.
pub fn monotonic_to_unix_ns() -> i64 {
    unix_now_ns() - incline_runtime::rt::monotonic_ns() as i64
}

fn unix_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i64)
}

/// The live view as a [`Sink`]: one typed queue per recorded channel, the scene's
/// queue, and the clock offset to Unix time.
pub struct LiveSink {
    live: Arc<LiveServer>,
    taps: Vec<(&'static str, Box<dyn Any + Send>)>,
    scene: SceneTap,
    /// Added to the run's clock; `None`: set at the first message so that it shows
    /// as now (the simulated clock starts at 0).
    offset_ns: Option<i64>,
}

impl std::fmt::Debug for LiveSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveSink")
            .field(
                "channels",
                &self.taps.iter().map(|t| t.0).collect::<Vec<_>>(),
            )
            .field("offset_ns", &self.offset_ns)
            .finish_non_exhaustive()
    }
}

impl LiveSink {
    /// Advertises the channels of `kind` and the scene of `cfg`'s run on `live`.
    pub fn new(
        live: Arc<LiveServer>,
        cfg: &Config,
        kind: Channels,
        offset_ns: Option<i64>,
    ) -> Result<Self, RecordError> {
        let scene = live
            .scene(scene_geometry(cfg)?, SceneConfig::default())
            .map_err(RecordError::Live)?;
        let mut s = LiveSink {
            live,
            taps: Vec::new(),
            scene,
            offset_ns,
        };
        s.add::<MocapPose>(MocapPose::TOPIC)?;
        s.add::<ImuSample>(ImuSample::TOPIC)?;
        s.add::<StateEstimate>(StateEstimate::TOPIC)?;
        s.add::<MotorCommand>(MotorCommand::TOPIC)?;
        s.add::<GroundTruth>(GroundTruth::TOPIC)?;
        s.add::<FlatState>(FlatState::TOPIC)?;
        s.add::<TetherSample>(TetherSample::TOPIC)?;
        s.add::<ControlSample>(ControlSample::TOPIC)?;
        s.add::<ReferenceSample>(ReferenceSample::TOPIC)?;
        s.add::<PhaseChange>(PhaseChange::TOPIC)?;
        match kind {
            Channels::Sim => s.add::<StepTiming>(StepTiming::TOPIC)?,
            Channels::Up => {
                s.add::<ImuSample>(crate::recording::tap::AUTOPILOT_IMU_CHANNEL)?;
                s.add::<LinkStatus>(LinkStatus::TOPIC)?;
                s.add::<ControllerStatus>(ControllerStatus::TOPIC)?;
            }
        }
        Ok(s)
    }

    /// A JSON channel of `T` on `topic` (encoded on the server's drain thread).
    fn add<T: Recordable + Copy + Send + 'static>(
        &mut self,
        topic: &'static str,
    ) -> Result<(), RecordError> {
        let tap: Tap<T> = self
            .live
            .json_channel(topic, T::SCHEMA_NAME, &T::json_schema(), to_json::<T>)
            .map_err(RecordError::Live)?;
        self.taps.push((topic, Box::new(tap)));
        Ok(())
    }

    /// The log time of a sample at `t_ns` of the run's clock, Unix ns.
    fn unix(&mut self, t_ns: u64) -> u64 {
        let off = *self
            .offset_ns
            .get_or_insert_with(|| unix_now_ns() - t_ns as i64);
        (t_ns as i64).saturating_add(off).max(0) as u64
    }
}

impl Sink for LiveSink {
    fn put<T: Recordable + Copy + Send + 'static>(
        &mut self,
        topic: &'static str,
        log_time_ns: u64,
        msg: &T,
    ) -> Result<(), RecordError> {
        let t = self.unix(log_time_ns);
        let found = self
            .taps
            .iter()
            .find(|(name, _)| *name == topic)
            .and_then(|(_, tap)| tap.downcast_ref::<Tap<T>>());
        match found {
            Some(tap) => {
                tap.send(t, msg);
            }
            // A channel first seen now is advertised now.
            None => {
                self.add::<T>(topic)?;
                return self.put(topic, log_time_ns, msg);
            }
        }
        Ok(())
    }

    fn vehicle(&mut self, log_time_ns: u64, v: &VehiclePose) -> Result<(), RecordError> {
        let t = self.unix(log_time_ns);
        let mut v = *v;
        v.sample_time_ns = self.unix(v.sample_time_ns);
        self.scene.vehicle(t, &v);
        Ok(())
    }

    fn status(&mut self, log_time_ns: u64, s: &ControllerStatus) -> Result<(), RecordError> {
        let t = self.unix(log_time_ns);
        let mut s = *s;
        s.header.sample_time_ns = self.unix(s.header.sample_time_ns);
        self.scene.status(t, &s);
        Ok(())
    }

    fn close(self) -> Result<(), RecordError> {
        Ok(())
    }
}

/// One live channel's counts (the `live` entry of a run report).
#[derive(Clone, Debug, Default, Serialize, PartialEq, Eq)]
pub struct LiveChannel {
    /// Messages handed to the WebSocket server (for every subscribed client).
    pub logged: u64,
    /// Taken off the queue while no client subscribed.
    pub unsubscribed: u64,
    /// Dropped from a full queue (the run never waited).
    pub dropped: u64,
}

/// What the live view did during a run.
#[derive(Clone, Debug, Default, Serialize)]
pub struct LiveReport {
    /// `ws://HOST:PORT`.
    pub url: String,
    pub channels: std::collections::BTreeMap<String, LiveChannel>,
    /// Sums over the channels (the scene's input queue excluded).
    pub logged: u64,
    pub dropped: u64,
}

impl LiveReport {
    /// `"ws://…: N messages to clients, M dropped"`.
    pub fn summary_line(&self) -> String {
        format!(
            "{}: {} messages to clients, {} dropped",
            self.url, self.logged, self.dropped
        )
    }
}

/// Stops the server once every [`LiveSink`] of it is gone; its counts.
pub fn stop(live: Arc<LiveServer>, addr: &str) -> LiveReport {
    let port = live.port();
    let stats = match Arc::try_unwrap(live) {
        Ok(l) => l.stop(),
        // A sink still alive (a thread that did not finish): counts so far; the
        // server stops when the last one goes.
        Err(shared) => shared.stats(),
    };
    let host = parse_addr(addr).map_or_else(|_| "?".to_string(), |(h, _)| h);
    let host = if host.contains(':') {
        format!("[{host}]")
    } else {
        host
    };
    let mut r = LiveReport {
        url: format!("ws://{host}:{port}"),
        ..LiveReport::default()
    };
    for s in stats {
        let c = LiveChannel {
            logged: s.logged,
            unsubscribed: s.unsubscribed,
            dropped: s.dropped,
        };
        if s.topic != "scene input" {
            r.logged += c.logged;
        }
        r.dropped += c.dropped;
        r.channels.insert(s.topic, c);
    }
    r
}
