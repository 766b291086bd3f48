//! What each process hands the launcher at exit: one JSON file with its loop timing,
//! the latency of every topic it consumes, its counters and (sim) the outcome of the
//! run as the plant saw it. Written once, off the loop, after the loop has ended.

use std::collections::BTreeMap;
use std::path::Path;

use incline_runtime::stats::{HopSummary, LatencySummary, LoopSummary};
use serde::{Deserialize, Serialize};

/// The phases, touchdown, after-cut and takeoff figures are the in-process report's
/// own types.
pub use crate::report::{
    AfterMotorsOff as AfterMotorsOffRecord, PhaseRecord as PhaseSpan, Takeoff as TakeoffRecord,
    Touchdown as TouchdownRecord,
};

/// The real-time setting a loop actually ran with, read back from the kernel
/// (policy, priority, nice, CPUs, locked memory, dma latency; not the request).
pub use incline_runtime::rt::RtApplied as RtSummary;

/// The run's outcome, judged by the sim from the true plant state at every physics
/// step (mission time: 0 at the end of the estimator warm-up).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Outcome {
    pub finished: bool,
    pub landed: bool,
    pub touchdown: Option<TouchdownRecord>,
    pub after_motors_off: Option<AfterMotorsOffRecord>,
    pub takeoff: Option<TakeoffRecord>,
    pub min_tension_n: f64,
    pub max_rotor_speed_radps: f64,
    pub phases: Vec<PhaseSpan>,
    pub sim_time_s: f64,
}

/// Estimate minus truth at the estimate's sample time (docs/design.md §6 `estimator`).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct EstimatorErrors {
    pub position_rms_m: f64,
    pub velocity_rms_mps: f64,
    pub attitude_rms_deg: f64,
    pub tension_rms_n: f64,
    pub samples: u64,
}

/// One process's exit summary.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct NodeSummary {
    pub process: String,
    pub rt: RtSummary,
    /// Period of the loop, µs (event loops: the expected input period).
    pub period_us: f64,
    pub timing: LoopSummary,
    /// Per consumed topic: publish − sample, receive − publish, receive − sample.
    pub hops: BTreeMap<String, HopSummary>,
    /// Sim only: sensor sample → motor command taken by the plant.
    pub end_to_end_us: Option<LatencySummary>,
    /// Sim only (MAVLink stand-in): IMU sample → the stand-in's receive of the setpoint
    /// computed from it, mission setpoints only.
    #[serde(default)]
    pub imu_to_standin_us: Option<LatencySummary>,
    pub counters: BTreeMap<String, u64>,
    pub outcome: Option<Outcome>,
    pub estimator_errors: Option<EstimatorErrors>,
    /// Controller only: why it aborted, if it did.
    pub abort_reason: Option<String>,
}

impl NodeSummary {
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(std::io::Error::other)?;
        // Write then rename, so the launcher never reads half a file.
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, text + "\n")?;
        std::fs::rename(&tmp, path)
    }

    pub fn read(path: &Path) -> std::io::Result<NodeSummary> {
        let text = std::fs::read_to_string(path)?;
        serde_json::from_str(&text).map_err(std::io::Error::other)
    }
}
