//! `incline up` (docs/design.md §6): the launcher of the real-time processes.
//! - [`PrivateRun`]: sweeps dead earlier runs of this user, makes the run's private
//!   directory (`private_dir::RunDir`, its iceoryx2 root inside, handed to every
//!   child as `INCLINE_IPC_ROOT`), removed at the end;
//! - [`check_addresses`]: every listening address of the config is free, or an error
//!   naming the key and the address (exit 2); [`move_to_free_ports`] for `--instance`;
//! - writes the run's effective config, spawns the nodes (each in its own process
//!   group) with the run's service prefix: `sim`, `estimator`, `controller`, and on
//!   the MAVLink path `bridge`;
//! - waits for `ready`, measures the timer baseline meanwhile, waits (landing) for
//!   the stand-in armed in OFFBOARD, then sends one `start` instant to all;
//! - supervises ([`supervisor`]) until the sim's `done`, Ctrl-C/SIGTERM,
//!   `--duration` or a death; restarts the estimator/controller per [`restart_policy`];
//! - stops everything, removes dead processes' shared memory, reads each summary and
//!   prints and writes the report ([`report`]);
//! - `--record` and `--live` read the run through one passive shared-memory tap
//!   ([`crate::recording::tap`]); the live server starts first (a bad address fails
//!   before any process is spawned);
//! - `--plant wire` ([`wire`]): no sim; an `incline emulate` child and fly's launch
//!   path ([`fly::run_with`]) over the wire protocols, one merged report;
//! - `--autopilot px4-dds`: the bridge speaks uXRCE-DDS to the sim's DDS stand-in,
//!   on a private domain derived from the run (loopback only), so runs don't mix;
//! - environment knobs: `INCLINE_UP_MOTOR_PATH`, `INCLINE_UP_RESTART`,
//!   `INCLINE_UP_RT=off`, `INCLINE_UP_BASELINE_S`, `INCLINE_BIN_DIR`.

pub mod fly;
pub mod operator;
pub mod report;
pub mod supervisor;
pub mod wire;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use incline_runtime::ipc::{self, cleanup_stale_in, leftover_files_in};
use incline_runtime::private_dir::RunDir;
use incline_runtime::rt::{self, monotonic_ns, timer_baseline_applied, RtApplied, RtConfig};
use incline_runtime::stats::LatencySummary;

use crate::config::Config;
use crate::nodes::summary::NodeSummary;
use crate::nodes::{mission_start_ns, ControllerTrigger, MotorPath};
use crate::report::Analysis;
use incline_bridge::link::AutopilotProtocol;
use incline_controller::Scenario;

use report::{build_report, print_report, BridgeTiming, RunFacts};
pub use report::{Baseline, EstimatorFigures, Failure, Interrupt, Latencies, LoopTiming, UpReport};
use supervisor::{End, Supervisor};
pub use wire::Plant;

/// Every run's directory (and so its service prefix) starts with this.
pub const RUN_TAG: &str = "up";
/// The processes, in start order: (name, binary).
pub const PROCESSES: [(&str, &str); 3] = [
    ("sim", "incline-sim"),
    ("estimator", "incline-estimator"),
    ("controller", "incline-controller"),
];
/// The MAVLink bridge (fourth process on the MAVLink path): (name, binary).
pub const BRIDGE: (&str, &str) = ("bridge", "incline-bridge");
/// The chain IMU → estimator → controller → bridge shares one CPU with the sim, each
/// hop above the one before (sim 70 < estimator 75 < controller 80 < bridge 85): every
/// publish preempts its publisher on the same CPU instead of waking another vCPU.
/// Measured by `incline bench --duration 5` at load average 11 (two other CPUs'
/// worth of compiles): IMU → motor frame p50 188 → 88 µs against controller and bridge
/// on CPU 1 with the bridge at 60 (estimate → controller 48 → 16 µs, command → UDP
/// 65 → 40 µs).
const BRIDGE_PRIORITY: u8 = 85;
const BRIDGE_CPU: usize = 0;
/// The stand-in not armed in OFFBOARD this long after everything was ready: failure.
const ARM_TIMEOUT: Duration = Duration::from_secs(15);
/// A process that has not printed `ready` by then is a failure.
const READY_TIMEOUT: Duration = Duration::from_secs(30);
/// Grace period between `stop` and SIGKILL.
const STOP_GRACE: Duration = Duration::from_secs(5);
/// Supervision poll period (also the bound on death detection).
const POLL: Duration = Duration::from_millis(5);
/// A restarted process that has not printed `ready` by then ends the run.
const RESTART_READY_TIMEOUT: Duration = Duration::from_secs(10);
/// The controller's real-time setting (its process defaults), used for the baseline.
const CONTROLLER_PRIORITY: u8 = 80;
const CONTROLLER_CPU: usize = 0;
const SPIN_US: u32 = 50;

/// What `incline up` was asked to do.
#[derive(Clone, Debug)]
pub struct UpOptions {
    pub scenario: Scenario,
    pub report: Option<PathBuf>,
    /// Stop after this many seconds of mission time even if the scenario goes on.
    pub duration_s: Option<f64>,
    /// Write one HdrHistogram interval log per process here.
    pub hlog_dir: Option<PathBuf>,
    /// Record every shared-memory topic into this MCAP file ([`crate::recording::tap`]).
    pub record: Option<PathBuf>,
    /// The motor-command path (`None`: [`motor_path`], from the environment).
    pub motor_path: Option<MotorPath>,
    /// The processes restarted when they die (`None`: [`restart_policy`]).
    pub restart: Option<RestartList>,
    /// `--live`: serve the run to Foxglove over WebSocket on this address
    /// ([`crate::live`]).
    pub live: Option<String>,
    /// The bridge's protocol (`None`: the config's `bridge.autopilot`).
    pub autopilot: Option<AutopilotProtocol>,
    /// What runs the controller's steps (`None`: [`ControllerTrigger::default`], each
    /// estimate).
    pub controller_trigger: Option<ControllerTrigger>,
    /// `shm` (incline-sim over shared memory) or `wire` ([`wire`]: `emulate` + `fly`).
    pub plant: Plant,
}

/// `--autopilot`: `px4-mavlink` or `px4-dds`.
pub fn parse_autopilot(v: &str) -> Result<AutopilotProtocol, String> {
    match v {
        "px4-mavlink" => Ok(AutopilotProtocol::Px4Mavlink),
        "px4-dds" => Ok(AutopilotProtocol::Px4Dds),
        other => Err(format!("{other:?}: expected px4-mavlink or px4-dds")),
    }
}

/// A DDS domain (1..=232) of its own for the run with service prefix `prefix`.
pub fn run_domain_id(prefix: &str) -> u16 {
    use std::hash::{Hash, Hasher};
    let mut h = std::collections::hash_map::DefaultHasher::new();
    prefix.hash(&mut h);
    std::process::id().hash(&mut h);
    1 + (h.finish() % 232) as u16
}

/// The run's DDS link: `autopilot` if given, and on `px4-dds` both ends on the run's
/// own domain, loopback only. Errors name the key.
fn dds_run_config(
    cfg: &mut Config,
    autopilot: Option<AutopilotProtocol>,
    prefix: &str,
) -> Result<(), crate::config::ConfigError> {
    if let Some(a) = autopilot {
        cfg.bridge.autopilot = a;
    }
    if cfg.bridge.autopilot == AutopilotProtocol::Px4Dds {
        let domain = run_domain_id(prefix);
        cfg.bridge.dds.domain_id = domain;
        cfg.bridge.dds.loopback_only = true;
        cfg.sim.autopilot_dds.domain_id = domain;
        cfg.sim.autopilot_dds.loopback_only = true;
    }
    cfg.validate()
}

/// The processes restarted when they die during the run, without `--restart`:
/// `INCLINE_UP_RESTART` (same syntax as [`parse_restart`]), default the estimator and
/// the controller. The sim is never restarted (its death ends the run); the bridge
/// only when named (it resumes hands-off, see `incline_bridge::link::Bridge::resuming`).
pub fn restart_policy() -> Vec<&'static str> {
    let v = std::env::var("INCLINE_UP_RESTART").unwrap_or_else(|_| "estimator,controller".into());
    parse_restart(&v).unwrap_or_else(|e| {
        eprintln!("incline up: INCLINE_UP_RESTART: {e}; restarting none");
        Vec::new()
    })
}

/// The processes a restart policy names.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RestartList(pub Vec<&'static str>);

/// `--restart`: a comma-separated list of `estimator`, `controller`, `bridge`, or
/// `none`.
pub fn parse_restart_list(v: &str) -> Result<RestartList, String> {
    parse_restart(v).map(RestartList)
}

fn parse_restart(v: &str) -> Result<Vec<&'static str>, String> {
    let mut out = Vec::new();
    for w in v
        .split(',')
        .map(str::trim)
        .filter(|w| !w.is_empty() && *w != "none")
    {
        match w {
            "estimator" => out.push("estimator"),
            "controller" => out.push("controller"),
            "bridge" => out.push("bridge"),
            other => {
                return Err(format!(
                    "{other:?} cannot be restarted (only estimator, controller, bridge, or none)"
                ))
            }
        }
    }
    Ok(out)
}

/// The motor-command path (`INCLINE_UP_MOTOR_PATH`, default MAVLink).
pub fn motor_path() -> MotorPath {
    match std::env::var("INCLINE_UP_MOTOR_PATH").as_deref() {
        Ok("shm") => MotorPath::Shm,
        _ => MotorPath::Mavlink,
    }
}

fn rt_off() -> bool {
    std::env::var("INCLINE_UP_RT").is_ok_and(|v| v == "off" || v == "0")
}

/// The controller's real-time setting as the launcher passes it (for the baseline).
pub fn controller_rt_config() -> RtConfig {
    if rt_off() {
        RtConfig {
            spin_us: SPIN_US,
            ..RtConfig::default()
        }
    } else {
        RtConfig {
            spin_us: SPIN_US,
            ..RtConfig::realtime(CONTROLLER_PRIORITY, Some(CONTROLLER_CPU))
        }
    }
}

fn bin_dir() -> anyhow::Result<PathBuf> {
    if let Some(d) = std::env::var_os("INCLINE_BIN_DIR") {
        return Ok(PathBuf::from(d));
    }
    let exe = std::env::current_exe().context("locating the incline binary")?;
    Ok(exe
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from(".")))
}

/// Runs `incline up`, prints the outcome and the timing table, writes the report.
pub fn main(cfg: &Config, opts: &UpOptions) -> anyhow::Result<ExitCode> {
    if opts.plant == Plant::Wire {
        return wire::main(cfg, opts);
    }
    if let Err(e) = check_addresses(cfg) {
        eprintln!("incline up: {e}");
        return Ok(ExitCode::from(2));
    }
    let report = run(cfg, opts)?;
    print_report(&report, "incline up");
    if let Some(p) = &opts.report {
        std::fs::write(p, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("writing report {}", p.display()))?;
    }
    Ok(match report.ended {
        "interrupted" => ExitCode::from(130),
        _ if report.success => ExitCode::SUCCESS,
        _ => ExitCode::from(1),
    })
}

/// Runs the processes and builds the report (see the module doc).
pub fn run(cfg: &Config, opts: &UpOptions) -> anyhow::Result<UpReport> {
    let wall = Instant::now();
    rt::termination_flag();
    let private = PrivateRun::create(RUN_TAG)?;
    let prefix = private.prefix.clone();
    let run_dir = private.dir.path().to_path_buf();
    // The live view first: its channels are advertised before the mission starts.
    let (live_server, live_sink) = start_live(opts.live.as_deref(), cfg, "incline up")?;
    let config_path = run_dir.join("config.toml");
    let path = opts.motor_path.unwrap_or_else(motor_path);
    let trigger = opts.controller_trigger.unwrap_or_default();
    let restartable = opts.restart.clone().map_or_else(restart_policy, |r| r.0);
    // A restarted controller needs the bridge to take the autopilot back into
    // OFFBOARD if its offboard-loss failsafe engaged during the outage.
    let mut run_cfg = cfg.clone();
    if path == MotorPath::Mavlink && restartable.contains(&"controller") {
        run_cfg.bridge.auto_reengage = true;
    }
    dds_run_config(&mut run_cfg, opts.autopilot, &prefix)?;
    let autopilot = run_cfg.bridge.autopilot;
    if path == MotorPath::Mavlink && autopilot == AutopilotProtocol::Px4Dds {
        println!(
            "incline up: bridge over uXRCE-DDS (PX4 ≥ 1.15 stand-in), domain {}, loopback",
            run_cfg.bridge.dds.domain_id
        );
    }
    write_run_config(&config_path, &run_cfg, opts.hlog_dir.as_deref())?;
    let bins = bin_dir()?;
    let operator = operator::Operator::new(&prefix, operator::spawn_stdin_reader())?;
    let mut sup = Supervisor::new("incline up", &prefix, restartable, Some(operator));
    for (name, bin) in PROCESSES {
        let summary_path = run_dir.join(format!("{name}.json"));
        let args = NodeArgs {
            config: &config_path,
            prefix: &prefix,
            scenario: opts.scenario,
            motor_path: path,
            trigger,
            hlog_dir: opts.hlog_dir.as_deref(),
        }
        .args(name, &summary_path);
        sup.spawn_node(name, &bins.join(bin), &args, summary_path)?;
    }
    if path == MotorPath::Mavlink {
        sup.spawn_bridge_node(
            &bins,
            &config_path,
            &run_dir,
            incline_runtime::msg::topics::IMU_AUTOPILOT.name(),
        )?;
    }
    sup.print_pids(&prefix);

    let mut end = wait_ready(&mut sup);
    let (base, base_end) = measure_baseline(&mut sup, cfg, end.is_none());
    end = end.or(base_end);

    // What the bridge runs with, from the kernel (it is a separate binary).
    let bridge_rt = sup.bridge_rt();

    // The mission must not start before the autopilot accepts the commands.
    if end.is_none() && path == MotorPath::Mavlink && opts.scenario.starts_flying() {
        let arm_by = Instant::now() + ARM_TIMEOUT;
        end = supervise_until(&mut sup, |s| {
            s.armed_after_s.is_some() || Instant::now() > arm_by
        });
        if end.is_none() && sup.armed_after_s.is_none() {
            sup.failures.push(Failure {
                process: BRIDGE.0.into(),
                at_s: 0.0,
                what: format!(
                    "the autopilot stand-in was not armed in OFFBOARD within {} s",
                    ARM_TIMEOUT.as_secs()
                ),
                detected_after_ms: ARM_TIMEOUT.as_secs_f64() * 1e3,
                recovered_after_ms: None,
            });
            end = Some(End::Failed);
        }
    }

    // Run (the recorder and the live view subscribe first, so they see the whole
    // mission).
    let recorder = if end.is_none() && (opts.record.is_some() || live_sink.is_some()) {
        Some(spawn_recorder(
            &prefix,
            opts.record.as_deref(),
            live_sink,
            cfg,
            false,
        )?)
    } else {
        drop(live_sink);
        None
    };
    if end.is_none() {
        start_mission(
            &mut sup,
            cfg,
            recorder.as_ref(),
            monotonic_ns() + 50_000_000,
        );
        println!(
            "incline up: {} started (estimator warm-up {:.1} s)",
            opts.scenario.name(),
            cfg.sim.estimator_warmup_s
        );
        // The sim ends the scenario; this is only a backstop.
        let backstop_s = 30.0 + crate::world::max_mission_time_s(cfg, opts.scenario);
        end = supervise_mission(&mut sup, |s| {
            if s.done {
                Some(End::Finished)
            } else if opts.duration_s.is_some_and(|d| s.mission_time_s() >= d) {
                Some(End::Duration)
            } else if s.mission_time_s() > backstop_s {
                Some(End::Timeout)
            } else {
                None
            }
        });
    }
    let end = end.unwrap_or(End::Failed);
    let facts = RunFacts {
        end,
        prefix,
        motor_path: path,
        controller_trigger: trigger,
        autopilot: (path == MotorPath::Mavlink).then_some(autopilot),
        armed_after_s: sup.armed_after_s,
        control_period_s: cfg.sim.control_period_s,
        restarts: BTreeMap::new(),
        bridge_rt,
        bridge_events: Vec::new(),
    };
    finish_run(
        sup,
        private,
        recorder,
        opts,
        facts,
        base,
        cfg,
        wall,
        // Everything the tap took has reached the live server's queues.
        move || live_server.map(|(server, addr)| crate::live::stop(server, &addr)),
    )
}

/// The live server for `--live ADDR` (`up`, `fly`) and the sink the passive tap feeds
/// it through; `(None, None)` without `--live`. A bad or taken address fails here,
/// before any process starts.
#[allow(clippy::type_complexity)]
pub(crate) fn start_live(
    addr: Option<&str>,
    cfg: &Config,
    prog: &str,
) -> anyhow::Result<(
    Option<(std::sync::Arc<incline_live::LiveServer>, String)>,
    Option<crate::live::LiveSink>,
)> {
    let Some(addr) = addr else {
        return Ok((None, None));
    };
    let server = crate::live::start(prog, addr)?;
    let sink = crate::live::LiveSink::new(
        server.clone(),
        cfg,
        crate::live::Channels::Up,
        Some(crate::live::monotonic_to_unix_ns()),
    )?;
    Ok((Some((server, addr.to_string())), Some(sink)))
}

/// Writes the run's effective config and creates the `--hlog-dir`.
fn write_run_config(path: &Path, cfg: &Config, hlog_dir: Option<&Path>) -> anyhow::Result<()> {
    std::fs::write(
        path,
        toml::to_string(cfg).context("serializing the configuration")?,
    )?;
    if let Some(d) = hlog_dir {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    Ok(())
}

/// What every node process (all but the bridge) of a launcher's run is started with.
struct NodeArgs<'a> {
    config: &'a Path,
    prefix: &'a str,
    scenario: Scenario,
    motor_path: MotorPath,
    trigger: ControllerTrigger,
    hlog_dir: Option<&'a Path>,
}

impl NodeArgs<'_> {
    /// The command line of process `name`, its summary written to `summary`.
    fn args(&self, name: &str, summary: &Path) -> Vec<String> {
        let mut args = vec![
            "--config".to_string(),
            self.config.display().to_string(),
            "--prefix".into(),
            self.prefix.into(),
            "--scenario".into(),
            self.scenario.name().into(),
            "--summary".into(),
            summary.display().to_string(),
            "--parent-pid".into(),
            std::process::id().to_string(),
            "--spin-us".into(),
            SPIN_US.to_string(),
            "--motor-path".into(),
            self.motor_path.name().into(),
            "--controller-trigger".into(),
            self.trigger.name().into(),
        ];
        if rt_off() {
            args.extend(["--priority", "0", "--cpu", "-1", "--no-dma"].map(String::from));
        }
        if let Some(d) = self.hlog_dir {
            args.push("--hlog".into());
            args.push(d.join(format!("{name}.hlog")).display().to_string());
        }
        args
    }
}

/// Polls the supervisor until `done()`, a death or Ctrl-C; `None` when `done()`.
fn supervise_until(
    sup: &mut Supervisor,
    mut done: impl FnMut(&mut Supervisor) -> bool,
) -> Option<End> {
    loop {
        if !sup.poll(POLL) {
            return Some(End::Failed);
        }
        if rt::termination_requested() {
            return Some(End::Interrupted);
        }
        if done(sup) {
            return None;
        }
    }
}

/// Supervises the running mission (deaths, restarts, Ctrl-C) until `end` says how
/// it ends.
fn supervise_mission(
    sup: &mut Supervisor,
    mut end: impl FnMut(&mut Supervisor) -> Option<End>,
) -> Option<End> {
    loop {
        if !sup.poll(POLL) || !sup.restart_pending() {
            return Some(End::Failed);
        }
        if let Some(e) = end(sup) {
            return Some(e);
        }
        if rt::termination_requested() {
            return Some(End::Interrupted);
        }
    }
}

/// Waits until every process said `ready` (a death, Ctrl-C, or [`READY_TIMEOUT`]
/// ends the run, each process not ready named as a failure).
fn wait_ready(sup: &mut Supervisor) -> Option<End> {
    let ready_by = Instant::now() + READY_TIMEOUT;
    let end = supervise_until(sup, |s| {
        s.procs.iter().all(|p| p.ready) || Instant::now() > ready_by
    });
    if end.is_some() || sup.procs.iter().all(|p| p.ready) {
        return end;
    }
    for i in 0..sup.procs.len() {
        let name = sup.procs[i].name;
        if !sup.procs[i].ready {
            sup.failures.push(Failure {
                process: name.into(),
                at_s: 0.0,
                what: format!("{name} not ready within {} s", READY_TIMEOUT.as_secs()),
                detected_after_ms: READY_TIMEOUT.as_secs_f64() * 1e3,
                recovered_after_ms: None,
            });
        }
    }
    Some(End::Failed)
}

/// Timer baseline with the controller's priority, pinning and dma-latency setting,
/// while the processes wait (only when `measure`). Cyclictest-style: it sleeps to
/// each absolute deadline and does not spin, so it measures the kernel timer the
/// loops are up against (the controller spins its last SPIN_US and so can beat it:
/// a ratio below 1). Returns the baseline and how the run ended meanwhile, if it did.
fn measure_baseline(sup: &mut Supervisor, cfg: &Config, measure: bool) -> (Baseline, Option<End>) {
    let base_cfg = RtConfig {
        spin_us: 0,
        ..controller_rt_config()
    };
    let base_period = Duration::from_secs_f64(cfg.sim.control_period_s);
    let base_s: f64 = std::env::var("INCLINE_UP_BASELINE_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2.0);
    let mut baseline = LatencySummary::default();
    let mut baseline_applied = RtApplied::default();
    let mut end = None;
    if measure {
        println!(
            "{}: all ready; timer baseline ({base_s} s at {:.0} Hz) ...",
            sup.label,
            1.0 / cfg.sim.control_period_s
        );
        let probe = std::thread::spawn(move || {
            timer_baseline_applied(base_period, Duration::from_secs_f64(base_s), &base_cfg)
        });
        end = supervise_until(sup, |_| probe.is_finished());
        (baseline, baseline_applied) = probe.join().unwrap_or_default();
    }
    let base = Baseline {
        wakeup_lateness_us: baseline,
        period_us: cfg.sim.control_period_s * 1e6,
        duration_s: base_s,
        rt: baseline_applied,
    };
    (base, end)
}

/// The passive tap behind `--record` (and `--live`).
/// `scene_from_estimate`: a run with no ground truth (`fly`) draws the scene's vehicle
/// from the estimate.
fn spawn_recorder(
    prefix: &str,
    record: Option<&Path>,
    live: Option<crate::live::LiveSink>,
    cfg: &Config,
    scene_from_estimate: bool,
) -> anyhow::Result<crate::recording::tap::RecorderHandle> {
    Ok(crate::recording::tap::spawn_to(
        prefix,
        record,
        live,
        cfg,
        &crate::recording::tap::RecorderOptions {
            priority: (!rt_off()).then_some(crate::recording::tap::DEFAULT_PRIORITY),
            autopilot_imu_topic: incline_runtime::msg::topics::IMU_AUTOPILOT.name().into(),
            scene_from_estimate,
        },
    )?)
}

/// Sends every process the run's one `start` instant `start_ns`; the mission begins
/// after the estimator warm-up ([`mission_start_ns`]).
fn start_mission(
    sup: &mut Supervisor,
    cfg: &Config,
    recorder: Option<&crate::recording::tap::RecorderHandle>,
    start_ns: u64,
) {
    let mission_start = mission_start_ns(cfg, start_ns);
    sup.mission_start_ns = Some(mission_start);
    if let Some(r) = recorder {
        r.set_mission_start_ns(mission_start);
    }
    sup.send(&format!("start {start_ns}"));
    sup.start_ns = Some(start_ns);
}

/// The end of every launcher's run (`up`, `fly`): stops the processes, finishes
/// the recording, then `after_recording` (the live view), removes what dead
/// processes left in shared memory, reads every summary and the bridge's timing,
/// removes the run's directory and builds the report. `facts` gets the
/// supervisor's restarts and bridge events here.
#[allow(clippy::too_many_arguments)]
fn finish_run(
    mut sup: Supervisor,
    private: PrivateRun,
    recorder: Option<crate::recording::tap::RecorderHandle>,
    opts: &UpOptions,
    mut facts: RunFacts,
    base: Baseline,
    cfg: &Config,
    wall: Instant,
    after_recording: impl FnOnce() -> Option<crate::live::LiveReport>,
) -> anyhow::Result<UpReport> {
    match facts.end {
        End::Interrupted => println!("{}: interrupted; stopping", sup.label),
        End::Failed => println!("{}: stopping every process", sup.label),
        _ => {}
    }
    sup.stop_all();
    // The operator's publisher goes before the leftover check.
    let operator_log = sup.operator.take().map(|o| o.log).unwrap_or_default();
    // After the processes' last samples, before their services are cleaned up.
    let recording = recorder
        .map(|r| r.finish())
        .transpose()
        .context("writing the recording")?
        .filter(|_| opts.record.is_some());
    let live = after_recording();
    // Whatever dead processes left behind in shared memory.
    let _ = cleanup_stale_in(&private.iox_root, &private.prefix);
    let leftovers: Vec<String> = leftover_files_in(&private.iox_root, &private.prefix)
        .unwrap_or_default()
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    let summaries: BTreeMap<&'static str, NodeSummary> = sup
        .procs
        .iter()
        .filter(|p| p.ready_file.is_none())
        .filter_map(|p| NodeSummary::read(&p.summary_path).ok().map(|s| (p.name, s)))
        .collect();
    let bridge = sup
        .procs
        .iter()
        .find(|p| p.name == BRIDGE.0)
        .and_then(|p| BridgeTiming::read(&p.summary_path));
    if let Err(e) = private.remove() {
        eprintln!("{}: {e}", sup.label);
    }
    let analysis = Analysis::from(&cfg.analysis()?);
    let failures = std::mem::take(&mut sup.failures);
    facts.restarts = std::mem::take(&mut sup.restarts);
    facts.bridge_events = std::mem::take(&mut sup.bridge_events);
    let mut report = build_report(
        opts, facts, summaries, bridge, base, analysis, failures, leftovers, wall,
    );
    report.add_dead_incarnations(std::mem::take(&mut sup.dead_counters));
    report.recording = recording;
    report.live = live;
    report.operator = operator_log;
    Ok(report)
}

/// A run's private state: its directory under the user's runs directory
/// (`private_dir::RunDir`, 0700, never a shared fixed path), the iceoryx2 root inside
/// it and the service prefix (the directory's name). Shared by every launcher
/// (`up`, `bench`, `fly`).
#[derive(Debug)]
pub struct PrivateRun {
    pub dir: RunDir,
    pub iox_root: PathBuf,
    pub prefix: String,
}

impl PrivateRun {
    /// Sweeps the dead runs of `tag` (a launcher killed with -9 leaves its directory
    /// and shared memory; they go at the next start), creates the run's directory
    /// and points this process and its future children at its iceoryx2 root
    /// (`INCLINE_IPC_ROOT`). Call before the run's threads exist.
    pub fn create(tag: &str) -> anyhow::Result<PrivateRun> {
        match ipc::sweep_dead_runs(tag) {
            Ok(swept) if !swept.is_empty() => eprintln!(
                "incline: removed {} dead run(s) of earlier launchers: {}",
                swept.len(),
                swept
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            Ok(_) => {}
            Err(e) => eprintln!("incline: sweeping earlier runs: {e}"),
        }
        let dir = RunDir::create(tag).context("creating the run directory")?;
        let iox_root = dir.iox_root().context("creating the run's iceoryx2 root")?;
        let prefix = dir
            .path()
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| tag.to_string());
        // iceoryx2's event sockets: root + prefix must stay within the unix socket limit.
        let prefix = if iox_root.as_os_str().len() + prefix.len() < ipc::MAX_ROOT_AND_FILE_PREFIX {
            prefix
        } else {
            format!("r{}", std::process::id())
        };
        ipc::iox_file_prefix(&prefix)?;
        // The children inherit it; the launcher's own iceoryx2 users (the recorder)
        // find the root the same way.
        std::env::set_var(ipc::ROOT_ENV, &iox_root);
        Ok(PrivateRun {
            dir,
            iox_root,
            prefix,
        })
    }

    /// Removes the run's directory; an error names what is left.
    pub fn remove(self) -> anyhow::Result<()> {
        let path = self.dir.path().to_path_buf();
        drop(self.dir);
        if path.exists() {
            anyhow::bail!("the run directory {} was not removed", path.display());
        }
        Ok(())
    }
}

/// A listening address of the config that something else holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AddressInUse {
    pub key: &'static str,
    pub url: String,
    pub reason: String,
}

impl std::fmt::Display for AddressInUse {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: {} is already in use (another incline up? --instance NAME picks free ports): {}",
            self.key, self.url, self.reason
        )
    }
}

impl std::error::Error for AddressInUse {}

/// Every address of the config, by key.
pub fn addresses(cfg: &Config) -> Vec<(&'static str, String)> {
    vec![
        ("sim.autopilot_url", cfg.sim.autopilot_url.clone()),
        ("bridge.autopilot_url", cfg.bridge.autopilot_url.clone()),
    ]
}

/// `udpin:` / `tcpin:` addresses: the ones a process of the run binds.
fn listen_address(url: &str) -> Option<(&str, &str)> {
    let (scheme, addr) = url.split_once(':')?;
    matches!(scheme, "udpin" | "tcpin").then_some((scheme, addr))
}

/// Every listening address of the config is free (binds it for a moment).
pub fn check_addresses(cfg: &Config) -> Result<(), AddressInUse> {
    check_listen_addresses(addresses(cfg))
}

/// Every `udpin:`/`tcpin:` address of `list` (key, URL) is free.
fn check_listen_addresses(list: Vec<(&'static str, String)>) -> Result<(), AddressInUse> {
    for (key, url) in list {
        let Some((scheme, addr)) = listen_address(&url) else {
            continue;
        };
        let r = if scheme == "udpin" {
            std::net::UdpSocket::bind(addr).map(drop)
        } else {
            std::net::TcpListener::bind(addr).map(drop)
        };
        if let Err(e) = r {
            if e.kind() == std::io::ErrorKind::AddrInUse {
                return Err(AddressInUse {
                    key,
                    url,
                    reason: e.to_string(),
                });
            }
        }
    }
    Ok(())
}

/// `--instance`: moves the listening UDP port of the MAVLink link to a free one:
/// the stand-in's (`sim.autopilot_url = udpin:…`, the default) or, in the reversed
/// set-up, the bridge's (`bridge.autopilot_url = udpin:…`, the sim sending to it with
/// `udpout:`); the other side's `udpout:` to the same address follows. Returns the
/// changes as `key: old -> new`.
pub fn move_to_free_ports(c: &mut Config) -> anyhow::Result<Vec<String>> {
    let mut changes = Vec::new();
    let (listen_key, listen_url, send_key, send_url) = if c.sim.autopilot_url.starts_with("udpin:")
    {
        (
            "sim.autopilot_url",
            &mut c.sim.autopilot_url,
            "bridge.autopilot_url",
            &mut c.bridge.autopilot_url,
        )
    } else if c.bridge.autopilot_url.starts_with("udpin:") {
        (
            "bridge.autopilot_url",
            &mut c.bridge.autopilot_url,
            "sim.autopilot_url",
            &mut c.sim.autopilot_url,
        )
    } else {
        return Ok(changes);
    };
    let listen = listen_url["udpin:".len()..].to_owned();
    let host = listen
        .rsplit_once(':')
        .map_or("127.0.0.1", |(h, _)| h)
        .to_owned();
    let port = free_udp_port(&host, listen_key)?;
    let new_listen = format!("udpin:{host}:{port}");
    changes.push(format!("{listen_key}: {listen_url} -> {new_listen}"));
    if send_url.strip_prefix("udpout:") == Some(listen.as_str()) {
        let new_send = format!("udpout:{host}:{port}");
        changes.push(format!("{send_key}: {send_url} -> {new_send}"));
        *send_url = new_send;
    }
    *listen_url = new_listen;
    Ok(changes)
}

/// A UDP port free on `host` now (the error names the config key `key`).
fn free_udp_port(host: &str, key: &str) -> anyhow::Result<u16> {
    Ok(std::net::UdpSocket::bind((host, 0))
        .and_then(|s| s.local_addr())
        .with_context(|| format!("{key}: no free UDP port on {host}"))?
        .port())
}

/// The real-time setting of another process's most urgent thread, from
/// /proc/<pid>/task/*/stat (policy, priority, nice), `sched_getaffinity` and `VmLck`.
/// Its dma-latency request is not visible from outside (`dma_latency_us: None`).
pub fn applied_of_process(pid: u32) -> RtApplied {
    let mut best: Option<(i32, i32, i32, u32)> = None; // (rt priority, policy, nice, tid)
    if let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) {
        for t in tasks.flatten() {
            let Ok(tid) = t.file_name().to_string_lossy().parse::<u32>() else {
                continue;
            };
            let Ok(stat) = std::fs::read_to_string(t.path().join("stat")) else {
                continue;
            };
            // Fields after the command name "(...)": index 0 is field 3 (state).
            let Some((_, rest)) = stat.rsplit_once(") ") else {
                continue;
            };
            let f: Vec<&str> = rest.split_whitespace().collect();
            let num = |i: usize| f.get(i).and_then(|x| x.parse::<i32>().ok()).unwrap_or(0);
            let (nice, rt_prio, policy) = (num(16), num(37), num(38));
            if best.is_none_or(|b| rt_prio > b.0) {
                best = Some((rt_prio, policy, nice, tid));
            }
        }
    }
    let Some((priority, policy, nice, tid)) = best else {
        return RtApplied {
            policy: "unknown (process gone)".into(),
            ..RtApplied::default()
        };
    };
    let cpus = std::fs::read_to_string(format!("/proc/{pid}/task/{tid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
                .map(|l| parse_cpu_list(l.trim()))
        })
        .unwrap_or_default();
    let locked_kb = std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmLck:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        })
        .unwrap_or(0);
    // Linux policy numbers (sched.h).
    const SCHED_FIFO: i32 = 1;
    const SCHED_RR: i32 = 2;
    let realtime = policy == SCHED_FIFO || policy == SCHED_RR;
    RtApplied {
        fifo_priority: realtime.then(|| u8::try_from(priority).ok()).flatten(),
        cpu: (cpus.len() == 1).then(|| cpus[0]),
        dma_latency_held: false,
        memory_locked: locked_kb > 0,
        spin_us: 0,
        warnings: Vec::new(),
        policy: match policy {
            0 => "SCHED_OTHER",
            SCHED_FIFO => "SCHED_FIFO",
            SCHED_RR => "SCHED_RR",
            3 => "SCHED_BATCH",
            5 => "SCHED_IDLE",
            _ => "other",
        }
        .into(),
        priority: if realtime { priority } else { 0 },
        nice,
        cpus,
        locked_kb,
        dma_latency_us: None,
    }
}

/// "0-2,5" → [0, 1, 2, 5] (the kernel's CPU list syntax).
fn parse_cpu_list(s: &str) -> Vec<usize> {
    let mut out = Vec::new();
    for part in s.split(',').filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                    out.extend(a..=b);
                }
            }
            None => out.extend(part.parse::<usize>().ok()),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_lists_parse_like_the_kernel_writes_them() {
        assert_eq!(parse_cpu_list("0-2,5"), vec![0, 1, 2, 5]);
        assert_eq!(parse_cpu_list("1"), vec![1]);
        assert!(parse_cpu_list("").is_empty());
    }

    #[test]
    fn this_process_reads_back_as_it_runs() {
        let a = applied_of_process(std::process::id());
        assert!(!a.cpus.is_empty(), "{a:?}");
        assert!(
            !a.policy.is_empty() && !a.policy.starts_with("unknown"),
            "{a:?}"
        );
    }

    #[test]
    fn a_taken_listening_address_is_named_by_its_key() {
        let held = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let port = held.local_addr().unwrap().port();
        let mut cfg = Config::default();
        cfg.sim.autopilot_url = format!("udpin:127.0.0.1:{port}");
        cfg.bridge.autopilot_url = format!("udpout:127.0.0.1:{port}");
        let e = check_addresses(&cfg).unwrap_err();
        assert_eq!(e.key, "sim.autopilot_url");
        assert!(e.to_string().starts_with(&format!(
            "sim.autopilot_url: udpin:127.0.0.1:{port} is already in use"
        )));
        let changes = move_to_free_ports(&mut cfg).unwrap();
        assert_eq!(changes.len(), 2, "{changes:?}");
        assert_ne!(cfg.sim.autopilot_url, format!("udpin:127.0.0.1:{port}"));
        assert_eq!(
            cfg.sim.autopilot_url.strip_prefix("udpin:"),
            cfg.bridge.autopilot_url.strip_prefix("udpout:")
        );
        drop(held);
        check_addresses(&cfg).unwrap();
    }

    #[test]
    fn instance_moves_the_bridges_listening_port_in_the_reversed_set_up() {
        let mut cfg = Config::default();
        cfg.bridge.autopilot_url = "udpin:127.0.0.1:14590".into();
        cfg.sim.autopilot_url = "udpout:127.0.0.1:14590".into();
        let changes = move_to_free_ports(&mut cfg).unwrap();
        assert_eq!(changes.len(), 2, "{changes:?}");
        assert!(changes[0]
            .starts_with("bridge.autopilot_url: udpin:127.0.0.1:14590 -> udpin:127.0.0.1:"));
        assert!(changes[1]
            .starts_with("sim.autopilot_url: udpout:127.0.0.1:14590 -> udpout:127.0.0.1:"));
        assert_ne!(cfg.bridge.autopilot_url, "udpin:127.0.0.1:14590");
        assert_eq!(
            cfg.bridge.autopilot_url.strip_prefix("udpin:"),
            cfg.sim.autopilot_url.strip_prefix("udpout:")
        );
        // A sim sending elsewhere is left alone.
        cfg.sim.autopilot_url = "udpout:127.0.0.1:9".into();
        let changes = move_to_free_ports(&mut cfg).unwrap();
        assert_eq!(changes.len(), 1, "{changes:?}");
        assert_eq!(cfg.sim.autopilot_url, "udpout:127.0.0.1:9");
    }
}
