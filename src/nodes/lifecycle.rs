//! What every node process shares:
//! - [`Lifecycle`]: what every node main does before and after its loop;
//! - [`NodeArgs`]: the command line of `incline-sim`, `-estimator`, `-controller`;
//! - [`die_with_parent`]: SIGTERM when the launcher dies, exit if it is gone;
//! - [`LauncherCommands`]: the launcher's `start`/`stop` on stdin, as two atomics;
//! - [`announce`]: one protocol line on stdout (`ready`, `phase`, `done`, `armed`);
//! - [`start_hlog`]/[`finish_hlog`]: the loop's interval log;
//! - [`exit_code`]: config errors exit 2, others 1;
//! - [`CounterPublisher`]: the loop's counters copied every 100 ms into a page that
//!   survives a kill -9 (`incline_runtime::counters`), beside `--summary`;
//! - the run's clock: [`warmup_steps`], [`step_ns`], [`mission_start_ns`].

use std::io::{BufRead, Write};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use incline_runtime::counters::{self, CounterPage};
use incline_runtime::ipc::Context;
use incline_runtime::rt::{self, RtConfig, RtReport};

use super::summary::{NodeSummary, RtSummary};
use crate::config::{Config, ConfigError};
use incline_controller::Scenario;
use incline_runtime::stats::{interval_channel, IntervalExchange};

/// Where the plant's rotor speeds come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum MotorPath {
    /// The controller's `motor_command` topic, read by the sim directly.
    Shm,
    /// The sim's autopilot stand-in, fed by `incline-bridge` over MAVLink; the
    /// controller streams its hover command from `ready` on so the bridge can switch
    /// the stand-in to OFFBOARD and arm it before the mission starts.
    Mavlink,
}

impl MotorPath {
    pub fn name(self) -> &'static str {
        match self {
            MotorPath::Shm => "shm",
            MotorPath::Mavlink => "mavlink",
        }
    }
}

/// What runs a control step of the controller process (docs/design.md §5).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum ControllerTrigger {
    /// Each fresh estimate wakes the controller (an iceoryx2 event, no polling), which
    /// steps the law on every estimate in arrival order; the control period is the
    /// deadline: no estimate by then and the stale handling of the timer runs.
    #[default]
    Estimate,
    /// A 500 Hz `PeriodicLoop` phased `--phase-us` after the IMU instants, stepping
    /// on the newest estimate (an estimate that arrives between two ticks behind
    /// another is never stepped on: counted in `estimates_missed`).
    Timer,
}

impl ControllerTrigger {
    pub fn name(self) -> &'static str {
        match self {
            ControllerTrigger::Estimate => "estimate",
            ControllerTrigger::Timer => "timer",
        }
    }
}

/// Command line shared by the three process binaries.
#[derive(Clone, Debug, clap::Parser)]
pub struct NodeArgs {
    /// TOML configuration file (the launcher writes the run's effective config).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a key: --set slope.tilt_deg=45 (TOML value; repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Service prefix of the run (see `incline_runtime::ipc::unique_prefix`).
    #[arg(long)]
    pub prefix: String,
    #[arg(long, value_parser = crate::scenario::parser(), default_value = "landing")]
    pub scenario: Scenario,
    /// Write the timing summary (JSON) here at exit.
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// Write an HdrHistogram interval log of the loop here.
    #[arg(long)]
    pub hlog: Option<PathBuf>,
    /// SCHED_FIFO priority (0: normal scheduler); default per process.
    #[arg(long)]
    pub priority: Option<u8>,
    /// CPU to pin the loop thread to (-1: no pinning); default per process.
    #[arg(long, allow_hyphen_values = true)]
    pub cpu: Option<i64>,
    /// Do not hold /dev/cpu_dma_latency at 0.
    #[arg(long)]
    pub no_dma: bool,
    /// Spin this long before each periodic deadline, µs.
    #[arg(long, default_value_t = 50)]
    pub spin_us: u32,
    /// The launcher's pid: exit at once if it is already gone.
    #[arg(long)]
    pub parent_pid: Option<u32>,
    /// Sim only: real-time tick of the physics, µs (a multiple of sim.physics.dt_s).
    #[arg(long, default_value_t = 1000)]
    pub tick_us: u64,
    /// Controller only: its deadlines lag the IMU instants by this much, µs, so a
    /// fresh estimate is waiting at each tick.
    #[arg(long, default_value_t = 300)]
    pub phase_us: u64,
    /// Sim and controller: the motor-command path (see [`MotorPath`]).
    #[arg(long, value_enum, default_value = "mavlink")]
    pub motor_path: MotorPath,
    /// Controller only: what runs a control step (see [`ControllerTrigger`]).
    #[arg(long, value_enum, default_value = "estimate")]
    pub controller_trigger: ControllerTrigger,
    /// Restarted by the launcher during the run (its predecessor died): the
    /// controller re-plans from the current state (`Controller::resuming`) and starts
    /// its loop at once, without the pre-mission hold.
    #[arg(long)]
    pub resume: bool,
}

impl NodeArgs {
    pub fn load_config(&self) -> Result<Config, ConfigError> {
        Config::load(self.config.as_deref(), &self.sets)
    }

    /// The loop's real-time setting: FIFO at `priority` (or the process default),
    /// pinned to `cpu`, dma latency held, `spin_us` spin; memory not locked (see
    /// `RtConfig::realtime`).
    pub fn rt_config(&self, default_priority: u8, default_cpu: Option<usize>) -> RtConfig {
        let priority = self.priority.unwrap_or(default_priority);
        let cpu = match self.cpu {
            Some(c) if c < 0 => None,
            Some(c) => Some(c as usize),
            None => default_cpu,
        };
        RtConfig {
            priority: (priority > 0).then_some(priority),
            cpu,
            lock_memory: false,
            dma_latency_zero: !self.no_dma,
            spin_us: self.spin_us,
        }
    }
}

extern "C" {
    // From the C library every Rust program on Linux links (prctl(2), getppid(2)).
    fn prctl(option: i32, ...) -> i32;
    fn getppid() -> i32;
}
const PR_SET_PDEATHSIG: i32 = 1;
const SIGTERM: i32 = 15;

/// Asks the kernel to send SIGTERM to this process when its parent dies, and exits
/// right away when the parent (`parent_pid`) is already gone. Must run on the main
/// thread (the parent's death is tracked per thread that forked us, and the launcher
/// spawns from its main thread).
pub fn die_with_parent(parent_pid: Option<u32>) {
    // SAFETY: PR_SET_PDEATHSIG takes one integer argument (the signal); getppid has
    // no preconditions.
    unsafe {
        prctl(PR_SET_PDEATHSIG, SIGTERM as std::ffi::c_ulong);
        if let Some(p) = parent_pid {
            if getppid() != p as i32 {
                eprintln!("incline: launcher {p} is gone; exiting");
                std::process::exit(1);
            }
        }
    }
}

/// Prints one protocol line on stdout and flushes it (never from a real-time loop).
pub fn announce(line: &str) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}");
    let _ = out.flush();
}

/// The launcher's commands as a child sees them: a normal thread reads stdin and
/// sets two atomics that the loops check without locking or allocating.
#[derive(Clone, Debug)]
pub struct LauncherCommands {
    start_ns: Arc<AtomicU64>,
    stop: Arc<AtomicBool>,
}

impl LauncherCommands {
    /// Installs the SIGINT/SIGTERM flag and starts the stdin reader. Call before the
    /// loop thread goes real-time (the reader inherits the normal scheduler).
    pub fn spawn() -> LauncherCommands {
        rt::termination_flag();
        let c = LauncherCommands {
            start_ns: Arc::new(AtomicU64::new(0)),
            stop: Arc::new(AtomicBool::new(false)),
        };
        let reader = c.clone();
        let _ = std::thread::Builder::new()
            .name("launcher-commands".into())
            .spawn(move || {
                let stdin = std::io::stdin();
                for line in stdin.lock().lines() {
                    let Ok(line) = line else { break };
                    let mut words = line.split_whitespace();
                    match words.next() {
                        Some("start") => {
                            let at = words
                                .next()
                                .and_then(|w| w.parse::<u64>().ok())
                                .unwrap_or_else(|| rt::monotonic_ns() + 100_000_000);
                            reader.start_ns.store(at.max(1), Ordering::SeqCst);
                        }
                        Some("stop") => break,
                        _ => {}
                    }
                }
                // Stop, or the launcher is gone.
                reader.stop.store(true, Ordering::SeqCst);
            });
        c
    }

    /// True once the launcher said stop (or vanished) or a termination signal arrived.
    pub fn stop_requested(&self) -> bool {
        self.stop.load(Ordering::Relaxed) || rt::termination_requested()
    }

    pub fn start_ns(&self) -> Option<u64> {
        match self.start_ns.load(Ordering::Relaxed) {
            0 => None,
            t => Some(t),
        }
    }

    /// Sleeps (10 ms steps) until the start time is known; `None` on stop.
    pub fn wait_start(&self) -> Option<u64> {
        loop {
            if self.stop_requested() {
                return None;
            }
            if let Some(t) = self.start_ns() {
                return Some(t);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// Sim steps of the estimator warm-up (as in `closed_loop`: the vehicle is held still).
pub fn warmup_steps(cfg: &Config) -> u64 {
    (cfg.sim.estimator_warmup_s / cfg.sim.physics.dt_s).round() as u64
}

/// Simulated time of physics step `k`, ns.
pub fn step_ns(cfg: &Config, k: u64) -> u64 {
    (k as f64 * cfg.sim.physics.dt_s * 1e9).round() as u64
}

/// The mission clock's origin for a run that starts at `start_ns`: the end of the
/// warm-up, CLOCK_MONOTONIC ns.
pub fn mission_start_ns(cfg: &Config, start_ns: u64) -> u64 {
    start_ns + step_ns(cfg, warmup_steps(cfg))
}

/// The exit code of a node main: config errors exit with 2, other errors with 1.
pub fn exit_code(result: Result<(), NodeError>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(NodeError::Config(e)) => {
            eprintln!("incline: config error: {e}");
            std::process::ExitCode::from(2)
        }
        Err(NodeError::Other(e)) => {
            eprintln!("incline: {e:#}");
            std::process::ExitCode::from(1)
        }
    }
}

/// Why a node main failed.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Other(#[from] anyhow::Error),
}

impl From<incline_runtime::ipc::IpcError> for NodeError {
    fn from(e: incline_runtime::ipc::IpcError) -> Self {
        NodeError::Other(e.into())
    }
}

type HlogWriter = Option<std::thread::JoinHandle<std::io::Result<u64>>>;

/// Starts the interval-log writer when a path is given (before the thread goes RT).
pub fn start_hlog(
    path: Option<&PathBuf>,
) -> Result<(Option<IntervalExchange>, HlogWriter), NodeError> {
    let Some(path) = path else {
        return Ok((None, None));
    };
    let (exchange, sink) = interval_channel(8, rt::monotonic_ns());
    let writer = sink.spawn_writer(path).map_err(anyhow::Error::from)?;
    Ok((Some(exchange), Some(writer)))
}

/// Closes the interval log and waits for its writer.
pub fn finish_hlog(exchange: Option<IntervalExchange>, writer: HlogWriter) {
    drop(exchange);
    if let Some(w) = writer {
        let _ = w.join();
    }
}

/// The loop's counters in a crash-surviving page (`incline_runtime::counters`): the
/// launcher reads a killed incarnation's last values from it and sums the
/// incarnations (docs/design.md §5, issue 18). The page is made at the first publish
/// (allocates once, before the loop); then [`Self::due`] and [`Self::publish`] never
/// allocate.
#[derive(Debug)]
pub struct CounterPublisher {
    path: Option<PathBuf>,
    page: Option<CounterPage>,
    last_ns: u64,
}

impl CounterPublisher {
    /// A publisher to `path` (`None`: no page, every call a no-op).
    pub fn new(path: Option<PathBuf>) -> CounterPublisher {
        CounterPublisher {
            path,
            page: None,
            last_ns: 0,
        }
    }

    /// The page of the process whose summary goes to `summary`.
    pub fn beside_summary(summary: Option<&std::path::Path>) -> CounterPublisher {
        CounterPublisher::new(summary.map(counters::page_path_for))
    }

    /// A publish is due (every `counters::PUBLISH_PERIOD`).
    pub fn due(&self, now_ns: u64) -> bool {
        self.path.is_some()
            && now_ns.saturating_sub(self.last_ns) >= counters::PUBLISH_PERIOD.as_nanos() as u64
    }

    /// Copies `list` (the same names, in the same order, at every call) to the page.
    pub fn publish(&mut self, now_ns: u64, list: &[(&'static str, u64)]) {
        if self.page.is_none() {
            let names: Vec<&str> = list.iter().map(|(k, _)| *k).collect();
            self.open(|p| CounterPage::create(p, &names));
        }
        if let Some(page) = &self.page {
            page.store_all(list.iter().map(|(_, v)| *v));
        }
        self.last_ns = now_ns;
    }

    /// Copies every `u64` field of `counters` (see `CounterPage::store_serialized`).
    pub fn publish_serialized<T: serde::Serialize + ?Sized>(&mut self, now_ns: u64, counters: &T) {
        if self.page.is_none() {
            let names = counters::names_of(counters);
            self.open(|p| CounterPage::create(p, &names));
        }
        if let Some(page) = &self.page {
            page.store_serialized(counters);
        }
        self.last_ns = now_ns;
    }

    fn open(&mut self, create: impl FnOnce(&std::path::Path) -> std::io::Result<CounterPage>) {
        let Some(path) = self.path.clone() else {
            return;
        };
        match create(&path) {
            Ok(p) => self.page = Some(p),
            Err(e) => {
                // Without it only a kill loses this incarnation's counters: go on.
                eprintln!("incline: counter page {}: {e}; not kept", path.display());
                self.path = None;
            }
        }
    }
}

/// A node process around its loop:
/// - [`Lifecycle::begin`] (normal scheduler): parent watch, config, launcher
///   commands, interval-log writer;
/// - [`Lifecycle::go_realtime`]: the RT setting on this thread and the node's
///   iceoryx2 context (ports are made after it, on this thread);
/// - [`Lifecycle::finish`]: after the node is dropped, closes the context and the
///   log and writes the summary.
pub struct Lifecycle {
    pub cfg: Config,
    pub commands: LauncherCommands,
    /// The loop's counters for the launcher, surviving a kill (see [`CounterPublisher`]).
    pub counters: CounterPublisher,
    hlog: Option<IntervalExchange>,
    hlog_writer: HlogWriter,
    summary_path: Option<PathBuf>,
}

/// The real-time part of a [`Lifecycle`].
pub struct Realtime {
    pub rt_cfg: RtConfig,
    /// Held until the end (the dma-latency hold lives in it).
    report: RtReport,
    pub summary: RtSummary,
    pub ctx: Context,
}

impl Lifecycle {
    pub fn begin(args: &NodeArgs) -> Result<Lifecycle, NodeError> {
        die_with_parent(args.parent_pid);
        let cfg = args.load_config()?;
        let commands = LauncherCommands::spawn();
        let (hlog, hlog_writer) = start_hlog(args.hlog.as_ref())?;
        Ok(Lifecycle {
            cfg,
            commands,
            counters: CounterPublisher::beside_summary(args.summary.as_deref()),
            hlog,
            hlog_writer,
            summary_path: args.summary.clone(),
        })
    }

    /// Applies `args`' RT setting (or the defaults) and opens the context `name`.
    pub fn go_realtime(
        &self,
        args: &NodeArgs,
        name: &str,
        default_priority: u8,
        default_cpu: Option<usize>,
    ) -> Result<Realtime, NodeError> {
        let rt_cfg = args.rt_config(default_priority, default_cpu);
        let report = rt_cfg.apply();
        let summary = report.applied().clone();
        let ctx = Context::with_name(&args.prefix, name)?;
        Ok(Realtime {
            rt_cfg,
            report,
            summary,
            ctx,
        })
    }

    /// The interval log, when `--hlog` asked for one.
    pub fn hlog(&mut self) -> Option<&mut IntervalExchange> {
        self.hlog.as_mut()
    }

    /// Call after dropping the node (its ports belong to `rt.ctx`).
    pub fn finish(self, rt: Realtime, summary: NodeSummary) -> Result<(), NodeError> {
        drop(rt.ctx);
        finish_hlog(self.hlog, self.hlog_writer);
        if let Some(p) = &self.summary_path {
            summary.write(p).map_err(anyhow::Error::from)?;
        }
        drop(rt.report);
        Ok(())
    }
}
