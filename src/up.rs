//! `incline up` (SPEC §6): the launcher and supervisor of the real-time processes.
//!
//! It removes the remains of earlier runs (`cleanup_stale_runs`), writes the run's
//! effective configuration to a file every process loads, spawns `incline-sim`,
//! `incline-estimator` and `incline-controller` with a unique service prefix (each
//! in its own process group, so a terminal's Ctrl-C reaches only the launcher) and,
//! on the MAVLink motor path (the default), `incline-bridge` (controller →
//! `motor_command` → bridge → MAVLink over UDP loopback → the sim's autopilot
//! stand-in), waits until each prints `ready` (the bridge: writes its ready file),
//! measures the timer baseline with the controller's real-time setting while they
//! wait, waits (landing) until the sim reports its stand-in armed in OFFBOARD (the
//! controller streams its hover command meanwhile), then starts the run (one
//! CLOCK_MONOTONIC start instant for all, see [`crate::proc`]). It supervises until
//! the sim reports the scenario's end, Ctrl-C/SIGTERM, `--duration`, or the death
//! of any process (named in the message and in `failures`; death is detected by
//! polling every 5 ms). The restart policy ([`restart_policy`], default: estimator
//! and controller) instead brings a process that dies during the run back: its
//! iceoryx2 remains removed, the same arguments plus `--resume`, wait for `ready`,
//! the run's `start` (so a restarted controller resumes the mission clock and
//! re-plans from the current state), counted in `restarts`; on the MAVLink path the
//! bridge runs with `bridge.auto_reengage` so it takes the autopilot back into
//! OFFBOARD if its offboard-loss failsafe engaged meanwhile. Then it stops everything
//! (stdin `stop`; SIGTERM for the bridge; SIGKILL after a grace period), removes what dead processes left
//! in shared memory (`cleanup_stale`), reads each process's summary and prints the
//! outcome and the timing table, and writes the JSON report.
//!
//! Flags: `--motor-path shm` keeps the old path (the sim reads `motor_command`
//! directly, no bridge; default `mavlink`, or `INCLINE_UP_MOTOR_PATH`); `--restart`
//! the restart policy (default `estimator,controller`, or `INCLINE_UP_RESTART`).
//! Knobs that have no flag or config key yet (environment): `INCLINE_UP_RT=off` runs
//! every loop on the normal scheduler, unpinned, without the dma-latency hold;
//! `INCLINE_UP_BASELINE_S` (default 2) is the length of the timer probe;
//! `INCLINE_BIN_DIR` is where the process binaries are (default: next to `incline`).

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, ExitCode, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use incline_runtime::ipc::{cleanup_stale, cleanup_stale_runs, leftover_files, unique_prefix};
use incline_runtime::rt::{self, monotonic_ns, timer_baseline, RtConfig};
use incline_runtime::stats::{HopSummary, LatencySummary, LoopSummary};
use serde::Serialize;

use crate::config::Config;
use crate::proc::summary::{
    AfterMotorsOffRecord, Outcome, PhaseSpan, ProcSummary, RtSummary, TakeoffRecord,
    TouchdownRecord,
};
use crate::proc::{mission_start_ns, MotorPath, ScenarioArg};
use crate::report::Analysis;

/// Every run's service prefix starts with this.
pub const RUN_TAG: &str = "incline-up";
/// The processes, in start order: (name, binary).
pub const PROCESSES: [(&str, &str); 3] = [
    ("sim", "incline-sim"),
    ("estimator", "incline-estimator"),
    ("controller", "incline-controller"),
];
/// The MAVLink bridge (fourth process on the MAVLink path): (name, binary).
pub const BRIDGE: (&str, &str) = ("bridge", "incline-bridge");
/// The topic the bridge publishes the autopilot's IMU on (the estimator keeps the
/// sim's `imu`).
const BRIDGE_IMU_TOPIC: &str = "imu_autopilot";
const BRIDGE_PRIORITY: u8 = 60;
const BRIDGE_CPU: usize = 1;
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
const CONTROLLER_CPU: usize = 1;
const SPIN_US: u32 = 50;

/// What `incline up` was asked to do.
#[derive(Clone, Debug)]
pub struct UpOptions {
    pub scenario: ScenarioArg,
    pub report: Option<PathBuf>,
    /// Stop after this many seconds of mission time even if the scenario goes on.
    pub duration_s: Option<f64>,
    /// Write one HdrHistogram interval log per process here.
    pub hlog_dir: Option<PathBuf>,
    /// Record every shared-memory topic into this MCAP file ([`crate::proc::recorder`]).
    pub record: Option<PathBuf>,
    /// The motor-command path (`None`: [`motor_path`], from the environment).
    pub motor_path: Option<MotorPath>,
    /// The processes restarted when they die (`None`: [`restart_policy`]).
    pub restart: Option<RestartList>,
}

/// One process's death or misbehaviour (SPEC §6 `failures`).
#[derive(Clone, Debug, Serialize)]
pub struct Failure {
    pub process: String,
    /// Mission time at detection, s (negative: before the mission started).
    pub at_s: f64,
    pub what: String,
    /// Upper bound: time since the supervisor last saw the process alive, ms.
    pub detected_after_ms: f64,
    /// Restarted by the restart policy and ready again (its start sent) this long
    /// after the death was detected, ms; `None`: not restarted.
    pub recovered_after_ms: Option<f64>,
}

/// The processes restarted when they die during the run, without `--restart`:
/// `INCLINE_UP_RESTART` (same syntax as [`parse_restart`]), default both restartable
/// ones. The sim and the bridge are never restarted (their death ends the run).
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

/// `--restart`: a comma-separated list of `estimator`, `controller`, or `none`.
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
            other => {
                return Err(format!(
                    "{other:?} cannot be restarted (only estimator, controller, or none)"
                ))
            }
        }
    }
    Ok(out)
}

/// One loop's line of `timing`, with its ratio to the timer baseline.
#[derive(Clone, Debug, Serialize)]
pub struct LoopTiming {
    #[serde(flatten)]
    pub summary: LoopSummary,
    pub period_us: f64,
    pub ratio_p50: f64,
    pub ratio_p99: f64,
    pub rt: RtSummary,
}

/// The timer probe of this run (SPEC §6: measured in the same run, same setting).
#[derive(Clone, Debug, Serialize)]
pub struct Baseline {
    #[serde(flatten)]
    pub wakeup_lateness_us: LatencySummary,
    pub period_us: f64,
    pub duration_s: f64,
    pub rt: RtSummary,
}

/// Latency per hop (at its consumer) and end to end.
#[derive(Clone, Debug, Serialize, Default)]
pub struct Latencies {
    pub imu: HopSummary,
    pub mocap: HopSummary,
    pub estimate: HopSummary,
    pub motor_command: HopSummary,
    /// Bridge: motor command published → SET_ACTUATOR_CONTROL_TARGET sent on UDP
    /// (MAVLink path only; zero counts otherwise).
    pub motor_command_to_udp: HopSummary,
    /// Bridge ↔ autopilot TIMESYNC round trip.
    pub timesync_rtt: LatencySummary,
    /// Sensor (IMU) sample → motor command taken by the plant (on the MAVLink path:
    /// → the stand-in's setpoint applied by the plant).
    pub end_to_end: LatencySummary,
}

#[derive(Clone, Debug, Serialize, Default)]
pub struct EstimatorFigures {
    pub source: &'static str,
    pub position_rms_m: f64,
    pub velocity_rms_mps: f64,
    pub attitude_rms_deg: f64,
    pub tension_rms_n: f64,
}

/// The `incline up` report: the keys of `incline sim`'s report plus timing.
#[derive(Clone, Debug, Serialize)]
pub struct UpReport {
    pub scenario: &'static str,
    /// `mavlink` (controller → bridge → MAVLink → stand-in) or `shm`.
    pub motor_path: &'static str,
    /// Ready → stand-in armed in OFFBOARD, as the sim reported it, s.
    pub autopilot_armed_after_s: Option<f64>,
    pub success: bool,
    pub landed: bool,
    pub touchdown: Option<TouchdownRecord>,
    pub after_motors_off: Option<AfterMotorsOffRecord>,
    pub takeoff: Option<TakeoffRecord>,
    pub min_tension_n: f64,
    pub max_rotor_speed_radps: f64,
    pub phases: Vec<PhaseSpan>,
    pub estimator: EstimatorFigures,
    pub analysis: Analysis,
    pub abort_reason: Option<String>,
    pub sim_time_s: f64,
    pub wall_time_s: f64,
    /// How the run ended: finished, interrupted, failed, duration, timeout.
    pub ended: &'static str,
    pub prefix: String,
    pub timing: BTreeMap<String, LoopTiming>,
    pub baseline: Baseline,
    pub latency_us: Latencies,
    pub counters: BTreeMap<String, BTreeMap<String, u64>>,
    pub failures: Vec<Failure>,
    pub restarts: BTreeMap<String, u64>,
    /// iceoryx2 files of the run still present after the cleanup (should be empty).
    pub leftover_files: Vec<String>,
    /// `--record`: the file, per-topic samples written and missed.
    pub recording: Option<crate::proc::recorder::RecordStats>,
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

struct Proc {
    name: &'static str,
    /// How it was started (a restart reuses them, plus `--resume`).
    bin: PathBuf,
    args: Vec<String>,
    child: Child,
    stdin: Option<ChildStdin>,
    summary_path: PathBuf,
    /// The bridge: ready once this file exists; stopped with SIGTERM.
    ready_file: Option<PathBuf>,
    ready: bool,
    status: Option<ExitStatus>,
    seen_alive: Instant,
    stop_sent: bool,
}

enum Line {
    Text(usize, String),
    Eof,
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum End {
    Finished,
    Interrupted,
    Failed,
    Duration,
    Timeout,
}

impl End {
    fn name(self) -> &'static str {
        match self {
            End::Finished => "finished",
            End::Interrupted => "interrupted",
            End::Failed => "failed",
            End::Duration => "duration",
            End::Timeout => "timeout",
        }
    }
}

struct Supervisor {
    procs: Vec<Proc>,
    lines: mpsc::Receiver<Line>,
    failures: Vec<Failure>,
    mission_start_ns: Option<u64>,
    done: bool,
    /// The sim's `armed <s>`.
    armed_after_s: Option<f64>,
    /// Output lines of (re)started processes.
    tx: mpsc::Sender<Line>,
    prefix: String,
    /// The restart policy, restarts so far, and dead processes waiting for theirs.
    restartable: Vec<&'static str>,
    restarts: BTreeMap<String, u64>,
    pending_restart: Vec<usize>,
    /// The run's `start` instant once sent.
    start_ns: Option<u64>,
}

fn describe(status: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exited with code {c}"),
        (None, Some(9)) => "was killed (SIGKILL)".into(),
        (None, Some(s)) => format!("was killed by signal {s}"),
        _ => "ended".into(),
    }
}

impl Supervisor {
    fn mission_time_s(&self) -> f64 {
        match self.mission_start_ns {
            Some(t) => (monotonic_ns() as i64 - t as i64) as f64 * 1e-9,
            None => 0.0,
        }
    }

    /// Handles output lines and exits for up to `wait`; returns false when a process
    /// died (not after a stop).
    fn poll(&mut self, wait: Duration) -> bool {
        match self.lines.recv_timeout(wait) {
            Ok(Line::Text(i, text)) => self.on_line(i, &text),
            Ok(Line::Eof) | Err(_) => {}
        }
        while let Ok(l) = self.lines.try_recv() {
            if let Line::Text(i, text) = l {
                self.on_line(i, &text);
            }
        }
        for p in &mut self.procs {
            if !p.ready && p.ready_file.as_ref().is_some_and(|f| f.exists()) {
                p.ready = true;
            }
        }
        let mut healthy = true;
        let now = Instant::now();
        for i in 0..self.procs.len() {
            let p = &mut self.procs[i];
            if p.status.is_some() {
                continue;
            }
            match p.child.try_wait() {
                Ok(None) => p.seen_alive = now,
                Ok(Some(st)) => {
                    p.status = Some(st);
                    if !p.stop_sent {
                        healthy = false;
                        let what = format!("{} {}", p.name, describe(&st));
                        let after = now.duration_since(p.seen_alive).as_secs_f64() * 1e3;
                        let name = p.name;
                        eprintln!("incline up: process {what}");
                        let at_s = self.mission_time_s();
                        self.failures.push(Failure {
                            process: name.into(),
                            at_s,
                            what,
                            detected_after_ms: after,
                            recovered_after_ms: None,
                        });
                        if self.start_ns.is_some() && self.restartable.contains(&name) {
                            healthy = true;
                            self.pending_restart.push(i);
                        }
                    }
                }
                Err(_) => {}
            }
        }
        healthy
    }

    /// Restarts the dead processes the policy covers (see [`restart_policy`]): removes
    /// their iceoryx2 remains, starts them with the same arguments plus `--resume`,
    /// waits for `ready`, sends them the run's `start`. False when that fails or
    /// another process died meanwhile.
    fn restart_pending(&mut self) -> bool {
        while let Some(i) = self.pending_restart.pop() {
            let detected = Instant::now();
            let _ = cleanup_stale(&self.prefix);
            let old = &self.procs[i];
            let (name, bin, summary_path) = (old.name, old.bin.clone(), old.summary_path.clone());
            let mut args = old.args.clone();
            if !args.iter().any(|a| a == "--resume") {
                args.push("--resume".into());
            }
            let p = match spawn(i, name, &bin, &args, summary_path, self.tx.clone()) {
                Ok(p) => p,
                Err(e) => {
                    eprintln!("incline up: restarting {name}: {e:#}");
                    return false;
                }
            };
            println!("incline up: restarting {name} (pid {})", p.child.id());
            self.procs[i] = p;
            let ready_by = detected + RESTART_READY_TIMEOUT;
            while !self.procs[i].ready {
                if !self.poll(POLL) {
                    return false;
                }
                if self.procs[i].status.is_some() || Instant::now() > ready_by {
                    eprintln!("incline up: restarted {name} did not become ready");
                    return false;
                }
            }
            if let (Some(start), Some(s)) = (self.start_ns, self.procs[i].stdin.as_mut()) {
                let _ = writeln!(s, "start {start}").and_then(|_| s.flush());
            }
            let ms = detected.elapsed().as_secs_f64() * 1e3;
            *self.restarts.entry(name.to_string()).or_insert(0) += 1;
            if let Some(f) = self.failures.iter_mut().rev().find(|f| f.process == name) {
                f.recovered_after_ms = Some(ms);
            }
            println!(
                "incline up: {name} restarted and started {ms:.0} ms after its death was detected (t = {:.2} s)",
                self.mission_time_s()
            );
        }
        true
    }

    fn on_line(&mut self, i: usize, text: &str) {
        let name = self.procs[i].name;
        let mut words = text.split_whitespace();
        match words.next() {
            Some("ready") => self.procs[i].ready = true,
            Some("phase") => {
                let phase = words.next().unwrap_or("?");
                let t = words.next().unwrap_or("?");
                println!("incline up: t = {t} s  phase {phase}");
            }
            Some("done") if name == "sim" => self.done = true,
            Some("armed") if name == "sim" => {
                let t = words
                    .next()
                    .and_then(|w| w.parse::<f64>().ok())
                    .unwrap_or(0.0);
                println!("incline up: autopilot stand-in armed in OFFBOARD {t:.2} s after ready");
                self.armed_after_s = Some(t);
            }
            _ => println!("[{name}] {text}"),
        }
    }

    fn send(&mut self, line: &str) {
        for p in &mut self.procs {
            if let Some(s) = p.stdin.as_mut() {
                let _ = writeln!(s, "{line}").and_then(|_| s.flush());
            }
        }
    }

    /// Asks every process to stop, waits, kills what is left.
    fn stop_all(&mut self) {
        for p in &mut self.procs {
            p.stop_sent = true;
            if let Some(mut s) = p.stdin.take() {
                let _ = writeln!(s, "stop").and_then(|_| s.flush());
            } else if p.ready_file.is_some() && p.status.is_none() {
                terminate(&p.child);
            }
        }
        let deadline = Instant::now() + STOP_GRACE;
        while Instant::now() < deadline && self.procs.iter().any(|p| p.status.is_none()) {
            self.poll(POLL);
        }
        for p in &mut self.procs {
            if p.status.is_none() {
                let _ = p.child.kill();
                p.status = p.child.wait().ok();
                self.failures.push(Failure {
                    process: p.name.into(),
                    at_s: 0.0,
                    what: format!(
                        "{} did not stop within {} s; killed",
                        p.name,
                        STOP_GRACE.as_secs()
                    ),
                    detected_after_ms: STOP_GRACE.as_secs_f64() * 1e3,
                    recovered_after_ms: None,
                });
            }
        }
    }
}

impl Drop for Supervisor {
    /// Whatever happened (an error, a panic), no child outlives the launcher.
    fn drop(&mut self) {
        for p in &mut self.procs {
            if p.status.is_none() {
                let _ = p.child.kill();
                let _ = p.child.wait();
            }
        }
    }
}

extern "C" {
    // From the C library every Rust program on Linux links (kill(2)).
    fn kill(pid: i32, sig: i32) -> i32;
}

/// SIGTERM to a child that is not reaped yet (so the pid is still ours).
fn terminate(child: &Child) {
    // SAFETY: kill(2) has no memory preconditions; the pid is an unreaped child.
    unsafe {
        kill(child.id() as i32, 15);
    }
}

/// Spawns the bridge (no stdin/stdout protocol: ready file, SIGTERM, exit status).
fn spawn_bridge(
    bin: &Path,
    args: &[String],
    ready_file: PathBuf,
    timing_path: PathBuf,
) -> anyhow::Result<Proc> {
    use std::os::unix::process::CommandExt;
    let child = Command::new(bin)
        .args(args)
        .process_group(0)
        .stdin(Stdio::null())
        .stdout(Stdio::inherit())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting bridge ({})", bin.display()))?;
    Ok(Proc {
        name: BRIDGE.0,
        bin: bin.to_path_buf(),
        args: args.to_vec(),
        child,
        stdin: None,
        summary_path: timing_path,
        ready_file: Some(ready_file),
        ready: false,
        status: None,
        seen_alive: Instant::now(),
        stop_sent: false,
    })
}

fn spawn(
    idx: usize,
    name: &'static str,
    bin: &Path,
    args: &[String],
    summary_path: PathBuf,
    tx: mpsc::Sender<Line>,
) -> anyhow::Result<Proc> {
    use std::os::unix::process::CommandExt;
    let mut child = Command::new(bin)
        .args(args)
        .process_group(0)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting {name} ({})", bin.display()))?;
    let stdout = child.stdout.take().context("child stdout")?;
    std::thread::Builder::new()
        .name(format!("{name}-out"))
        .spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(Line::Text(idx, line)).is_err() {
                    return;
                }
            }
            let _ = tx.send(Line::Eof);
        })?;
    Ok(Proc {
        name,
        bin: bin.to_path_buf(),
        args: args.to_vec(),
        stdin: child.stdin.take(),
        child,
        summary_path,
        ready_file: None,
        ready: false,
        status: None,
        seen_alive: Instant::now(),
        stop_sent: false,
    })
}

/// Runs `incline up`, prints the outcome and the timing table, writes the report.
pub fn main(cfg: &Config, opts: &UpOptions) -> anyhow::Result<ExitCode> {
    let report = run(cfg, opts)?;
    print_report(&report);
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
    let swept = cleanup_stale_runs(RUN_TAG)?;
    if swept.removed > 0 {
        eprintln!(
            "incline up: removed the remains of {} dead process(es) of earlier runs",
            swept.removed
        );
    }
    let prefix = unique_prefix(RUN_TAG);
    let run_dir = std::env::temp_dir().join(RUN_TAG).join(&prefix);
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let config_path = run_dir.join("config.toml");
    let path = opts.motor_path.unwrap_or_else(motor_path);
    let restartable = opts.restart.clone().map_or_else(restart_policy, |r| r.0);
    // A restarted controller needs the bridge to take the autopilot back into
    // OFFBOARD if its offboard-loss failsafe engaged during the outage.
    let mut run_cfg = cfg.clone();
    if path == MotorPath::Mavlink && restartable.contains(&"controller") {
        run_cfg.bridge.auto_reengage = true;
    }
    std::fs::write(
        &config_path,
        toml::to_string(&run_cfg).context("serializing the configuration")?,
    )?;
    if let Some(d) = &opts.hlog_dir {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let bins = bin_dir()?;
    let (tx, lines) = mpsc::channel();
    let mut sup = Supervisor {
        procs: Vec::new(),
        lines,
        failures: Vec::new(),
        mission_start_ns: None,
        done: false,
        armed_after_s: None,
        tx: tx.clone(),
        prefix: prefix.clone(),
        restartable,
        restarts: BTreeMap::new(),
        pending_restart: Vec::new(),
        start_ns: None,
    };
    for (i, (name, bin)) in PROCESSES.iter().enumerate() {
        let summary_path = run_dir.join(format!("{name}.json"));
        let mut args = vec![
            "--config".to_string(),
            config_path.display().to_string(),
            "--prefix".into(),
            prefix.clone(),
            "--scenario".into(),
            opts.scenario.name().into(),
            "--summary".into(),
            summary_path.display().to_string(),
            "--parent-pid".into(),
            std::process::id().to_string(),
            "--spin-us".into(),
            SPIN_US.to_string(),
            "--motor-path".into(),
            path.name().into(),
        ];
        if rt_off() {
            args.extend(["--priority", "0", "--cpu", "-1", "--no-dma"].map(String::from));
        }
        if let Some(d) = &opts.hlog_dir {
            args.push("--hlog".into());
            args.push(d.join(format!("{name}.hlog")).display().to_string());
        }
        let p = spawn(i, name, &bins.join(bin), &args, summary_path, tx.clone())?;
        sup.procs.push(p);
    }
    drop(tx);
    if path == MotorPath::Mavlink {
        let mut args = vec![
            "--config".to_string(),
            config_path.display().to_string(),
            "--prefix".into(),
            prefix.clone(),
            "--ready-file".into(),
            run_dir.join("bridge.ready").display().to_string(),
            "--timing-out".into(),
            run_dir.join("bridge-timing.json").display().to_string(),
            "--imu-topic".into(),
            BRIDGE_IMU_TOPIC.into(),
            "--parent-pid".into(),
            std::process::id().to_string(),
        ];
        if !rt_off() {
            args.extend([
                "--rt-priority".into(),
                BRIDGE_PRIORITY.to_string(),
                "--cpu".into(),
                BRIDGE_CPU.to_string(),
            ]);
        }
        let p = spawn_bridge(
            &bins.join(BRIDGE.1),
            &args,
            run_dir.join("bridge.ready"),
            run_dir.join("bridge-timing.json"),
        )?;
        sup.procs.push(p);
    }
    println!(
        "incline up: run {prefix}: {}",
        sup.procs
            .iter()
            .map(|p| format!("{} pid {}", p.name, p.child.id()))
            .collect::<Vec<_>>()
            .join(", ")
    );

    let mut end = None;
    // Ready.
    let ready_by = Instant::now() + READY_TIMEOUT;
    while end.is_none() && !sup.procs.iter().all(|p| p.ready) {
        if !sup.poll(POLL) {
            end = Some(End::Failed);
        } else if rt::termination_requested() {
            end = Some(End::Interrupted);
        } else if Instant::now() > ready_by {
            for p in sup.procs.iter().filter(|p| !p.ready) {
                sup.failures.push(Failure {
                    process: p.name.into(),
                    at_s: 0.0,
                    what: format!("{} not ready within {} s", p.name, READY_TIMEOUT.as_secs()),
                    detected_after_ms: READY_TIMEOUT.as_secs_f64() * 1e3,
                    recovered_after_ms: None,
                });
            }
            end = Some(End::Failed);
        }
    }

    // Timer baseline with the controller's priority, pinning and dma-latency setting,
    // while the processes wait. Cyclictest-style: it sleeps to each absolute deadline
    // and does not spin, so it measures the kernel timer the loops are up against
    // (the controller spins its last SPIN_US and so can beat it: a ratio below 1).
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
    if end.is_none() {
        println!(
            "incline up: all ready; timer baseline ({base_s} s at {:.0} Hz) ...",
            1.0 / cfg.sim.control_period_s
        );
        let probe = std::thread::spawn(move || {
            timer_baseline(base_period, Duration::from_secs_f64(base_s), &base_cfg)
        });
        while end.is_none() && !probe.is_finished() {
            if !sup.poll(POLL) {
                end = Some(End::Failed);
            } else if rt::termination_requested() {
                end = Some(End::Interrupted);
            }
        }
        baseline = probe.join().unwrap_or_default();
    }

    // The mission must not start before the autopilot accepts the commands.
    if end.is_none() && path == MotorPath::Mavlink && opts.scenario.scenario().starts_flying() {
        let arm_by = Instant::now() + ARM_TIMEOUT;
        while end.is_none() && sup.armed_after_s.is_none() {
            if !sup.poll(POLL) {
                end = Some(End::Failed);
            } else if rt::termination_requested() {
                end = Some(End::Interrupted);
            } else if Instant::now() > arm_by {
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
    }

    // Run (the recorder subscribes first, so it sees the whole mission).
    let recorder = match &opts.record {
        Some(p) if end.is_none() => Some(crate::proc::recorder::spawn(
            &prefix,
            p,
            cfg,
            &crate::proc::recorder::RecorderOptions {
                priority: (!rt_off()).then_some(crate::proc::recorder::DEFAULT_PRIORITY),
                autopilot_imu_topic: BRIDGE_IMU_TOPIC.into(),
            },
        )?),
        _ => None,
    };
    if end.is_none() {
        let start_ns = monotonic_ns() + 50_000_000;
        sup.mission_start_ns = Some(mission_start_ns(cfg, start_ns));
        if let Some(r) = &recorder {
            r.set_mission_start_ns(mission_start_ns(cfg, start_ns));
        }
        sup.send(&format!("start {start_ns}"));
        sup.start_ns = Some(start_ns);
        println!(
            "incline up: {} started (estimator warm-up {:.1} s)",
            opts.scenario.name(),
            cfg.sim.estimator_warmup_s
        );
        // The sim ends the scenario; this is only a backstop.
        let backstop_s =
            30.0 + crate::closed_loop::max_mission_time_s(cfg, opts.scenario.scenario());
        while end.is_none() {
            if !sup.poll(POLL) || !sup.restart_pending() {
                end = Some(End::Failed);
            } else if sup.done {
                end = Some(End::Finished);
            } else if rt::termination_requested() {
                end = Some(End::Interrupted);
            } else if opts.duration_s.is_some_and(|d| sup.mission_time_s() >= d) {
                end = Some(End::Duration);
            } else if sup.mission_time_s() > backstop_s {
                end = Some(End::Timeout);
            }
        }
    }
    let end = end.unwrap_or(End::Failed);
    match end {
        End::Interrupted => println!("incline up: interrupted; stopping"),
        End::Failed => println!("incline up: a process failed; stopping the others"),
        _ => {}
    }
    sup.stop_all();
    // After the processes' last samples, before their services are cleaned up.
    let recording = recorder
        .map(|r| r.finish())
        .transpose()
        .context("writing the recording")?;
    // Whatever dead processes left behind in shared memory.
    let _ = cleanup_stale(&prefix);
    let leftovers: Vec<String> = leftover_files(&prefix)
        .unwrap_or_default()
        .iter()
        .map(|p| p.display().to_string())
        .collect();
    let summaries: BTreeMap<&'static str, ProcSummary> = sup
        .procs
        .iter()
        .filter(|p| p.ready_file.is_none())
        .filter_map(|p| ProcSummary::read(&p.summary_path).ok().map(|s| (p.name, s)))
        .collect();
    let bridge = sup
        .procs
        .iter()
        .find(|p| p.ready_file.is_some())
        .and_then(|p| BridgeTiming::read(&p.summary_path));
    let _ = std::fs::remove_dir_all(&run_dir);

    let analysis = Analysis::from(&cfg.analysis()?);
    let base = Baseline {
        wakeup_lateness_us: baseline,
        period_us: cfg.sim.control_period_s * 1e6,
        duration_s: base_s,
        rt: RtSummary {
            fifo_priority: base_cfg.priority,
            cpu: base_cfg.cpu,
            dma_latency_held: base_cfg.dma_latency_zero,
            memory_locked: base_cfg.lock_memory,
            spin_us: base_cfg.spin_us,
            warnings: Vec::new(),
        },
    };
    let failures = std::mem::take(&mut sup.failures);
    let run = RunFacts {
        end,
        prefix,
        motor_path: path,
        armed_after_s: sup.armed_after_s,
        control_period_s: cfg.sim.control_period_s,
        restarts: std::mem::take(&mut sup.restarts),
    };
    let mut report = build_report(
        opts, run, summaries, bridge, base, analysis, failures, leftovers, wall,
    );
    report.recording = recording;
    Ok(report)
}

/// What the report takes from the bridge's timing file (`BridgeReport`).
#[derive(Clone, Debug, Default, serde::Deserialize)]
#[serde(default)]
struct BridgeTiming {
    motor_command_to_udp_send_us: HopSummary,
    timesync_rtt_us: LatencySummary,
    event_loop: LoopSummary,
    /// Its top-level counters (every unsigned integer field).
    #[serde(skip)]
    counters: BTreeMap<String, u64>,
}

impl BridgeTiming {
    fn read(path: &Path) -> Option<BridgeTiming> {
        let text = std::fs::read_to_string(path).ok()?;
        let v: serde_json::Value = serde_json::from_str(&text).ok()?;
        let mut t: BridgeTiming = serde_json::from_value(v.clone()).ok()?;
        if let Some(obj) = v.as_object() {
            for (k, x) in obj {
                if let Some(n) = x.as_u64() {
                    t.counters.insert(k.clone(), n);
                }
            }
            for group in ["io", "decode"] {
                for (k, x) in obj
                    .get(group)
                    .and_then(|g| g.as_object())
                    .into_iter()
                    .flatten()
                {
                    if let Some(n) = x.as_u64() {
                        t.counters.insert(format!("{group}_{k}"), n);
                    }
                }
            }
        }
        Some(t)
    }
}

/// Facts of the run the report needs besides the summaries.
struct RunFacts {
    end: End,
    prefix: String,
    motor_path: MotorPath,
    armed_after_s: Option<f64>,
    control_period_s: f64,
    restarts: BTreeMap<String, u64>,
}

#[allow(clippy::too_many_arguments)]
fn build_report(
    opts: &UpOptions,
    run: RunFacts,
    summaries: BTreeMap<&'static str, ProcSummary>,
    bridge: Option<BridgeTiming>,
    baseline: Baseline,
    analysis: Analysis,
    failures: Vec<Failure>,
    leftovers: Vec<String>,
    wall: Instant,
) -> UpReport {
    let outcome: Outcome = summaries
        .get("sim")
        .and_then(|s| s.outcome.clone())
        .unwrap_or_default();
    let errors = summaries
        .get("sim")
        .and_then(|s| s.estimator_errors.clone())
        .unwrap_or_default();
    let abort_reason = summaries
        .get("controller")
        .and_then(|s| s.abort_reason.clone());
    let RunFacts {
        end,
        prefix,
        motor_path,
        armed_after_s,
        control_period_s,
        restarts,
    } = run;
    let ratio = |x: f64, b: f64| if b > 0.0 { x / b } else { 0.0 };
    let mut timing: BTreeMap<String, LoopTiming> = summaries
        .iter()
        .map(|(name, s)| {
            let l = s.timing.wakeup_lateness_us;
            (
                name.to_string(),
                LoopTiming {
                    summary: s.timing,
                    period_us: s.period_us,
                    ratio_p50: ratio(l.p50, baseline.wakeup_lateness_us.p50),
                    ratio_p99: ratio(l.p99, baseline.wakeup_lateness_us.p99),
                    rt: s.rt.clone(),
                },
            )
        })
        .collect();
    if let Some(b) = &bridge {
        let l = b.event_loop.wakeup_lateness_us;
        let (fifo_priority, cpu) = if rt_off() {
            (None, None)
        } else {
            (Some(BRIDGE_PRIORITY), Some(BRIDGE_CPU))
        };
        timing.insert(
            BRIDGE.0.into(),
            LoopTiming {
                summary: b.event_loop,
                period_us: control_period_s * 1e6,
                ratio_p50: ratio(l.p50, baseline.wakeup_lateness_us.p50),
                ratio_p99: ratio(l.p99, baseline.wakeup_lateness_us.p99),
                rt: RtSummary {
                    fifo_priority,
                    cpu,
                    dma_latency_held: fifo_priority.is_some(),
                    memory_locked: false,
                    spin_us: 0,
                    warnings: Vec::new(),
                },
            },
        );
    }
    let hop = |proc_name: &str, topic: &str| {
        summaries
            .get(proc_name)
            .and_then(|s| s.hops.get(topic).copied())
            .unwrap_or_default()
    };
    let latency_us = Latencies {
        imu: hop("estimator", crate::proc::topic::IMU),
        mocap: hop("estimator", crate::proc::topic::MOCAP),
        estimate: hop("controller", crate::proc::topic::ESTIMATE),
        motor_command: hop("sim", crate::proc::topic::MOTOR_COMMAND),
        motor_command_to_udp: bridge
            .as_ref()
            .map(|b| b.motor_command_to_udp_send_us)
            .unwrap_or_default(),
        timesync_rtt: bridge
            .as_ref()
            .map(|b| b.timesync_rtt_us)
            .unwrap_or_default(),
        end_to_end: summaries
            .get("sim")
            .and_then(|s| s.end_to_end_us)
            .unwrap_or_default(),
    };
    let landed = outcome.landed;
    // A failure the restart policy recovered from does not fail the run.
    let success = end == End::Finished
        && failures.iter().all(|f| f.recovered_after_ms.is_some())
        && abort_reason.is_none()
        && (opts.scenario == ScenarioArg::Takeoff || landed)
        && (opts.scenario == ScenarioArg::Landing
            || outcome
                .takeoff
                .as_ref()
                .is_some_and(|t| t.hovering && t.liftoff_time_s.is_some()));
    UpReport {
        scenario: opts.scenario.name(),
        motor_path: motor_path.name(),
        autopilot_armed_after_s: armed_after_s,
        success,
        landed,
        touchdown: outcome.touchdown,
        after_motors_off: outcome.after_motors_off,
        takeoff: outcome.takeoff,
        min_tension_n: outcome.min_tension_n,
        max_rotor_speed_radps: outcome.max_rotor_speed_radps,
        phases: {
            let mut p = outcome.phases;
            crate::report::name_failed_phases(&mut p, abort_reason.as_deref());
            p
        },
        estimator: EstimatorFigures {
            source: "estimator",
            position_rms_m: errors.position_rms_m,
            velocity_rms_mps: errors.velocity_rms_mps,
            attitude_rms_deg: errors.attitude_rms_deg,
            tension_rms_n: errors.tension_rms_n,
        },
        analysis,
        abort_reason,
        sim_time_s: outcome.sim_time_s,
        wall_time_s: wall.elapsed().as_secs_f64(),
        ended: end.name(),
        prefix,
        timing,
        baseline,
        latency_us,
        counters: summaries
            .iter()
            .map(|(n, s)| (n.to_string(), s.counters.clone()))
            .chain(bridge.map(|b| (BRIDGE.0.to_string(), b.counters)))
            .collect(),
        failures,
        restarts: PROCESSES
            .iter()
            .chain((motor_path == MotorPath::Mavlink).then_some(&BRIDGE))
            .map(|(n, _)| (n.to_string(), restarts.get(*n).copied().unwrap_or(0)))
            .collect(),
        leftover_files: leftovers,
        recording: None,
    }
}

/// The outcome and the timing table.
pub fn print_report(r: &UpReport) {
    println!(
        "incline up: {} {} ({}, motor path {}), {:.2} s mission time, {:.1} s wall",
        r.scenario,
        if r.success { "SUCCEEDED" } else { "FAILED" },
        r.ended,
        r.motor_path,
        r.sim_time_s,
        r.wall_time_s
    );
    for f in &r.failures {
        println!(
            "  failure: {} (at {:.2} s, detected within {:.0} ms{})",
            f.what,
            f.at_s,
            f.detected_after_ms,
            f.recovered_after_ms
                .map(|ms| format!(", restarted in {ms:.0} ms"))
                .unwrap_or_default()
        );
    }
    crate::report::print_outcome(
        &r.phases,
        r.touchdown.as_ref(),
        r.after_motors_off.as_ref(),
        r.takeoff.as_ref(),
    );
    println!(
        "  min tension {:.3} N, max rotor speed {:.1} rad/s; estimator rms: position {:.2} mm, velocity {:.2} mm/s, attitude {:.3}°",
        r.min_tension_n,
        r.max_rotor_speed_radps,
        r.estimator.position_rms_m * 1e3,
        r.estimator.velocity_rms_mps * 1e3,
        r.estimator.attitude_rms_deg
    );
    if let Some(a) = &r.abort_reason {
        println!("  aborted: {a}");
    }
    let b = &r.baseline;
    println!(
        "timing (µs)            rate Hz   late p50     p99   p99.9     max  compute p50    p99  misses  ×base p50   p99"
    );
    for (name, t) in &r.timing {
        let s = &t.summary;
        let l = s.wakeup_lateness_us;
        println!(
            "  {:<18} {:>9.2} {:>10.1} {:>7.1} {:>7.1} {:>7.1} {:>12.1} {:>6.1} {:>7} {:>10.2} {:>5.2}",
            format!("{name} ({:.0} µs)", t.period_us),
            s.rate_hz,
            l.p50,
            l.p99,
            l.p999,
            l.max,
            s.compute_us.p50,
            s.compute_us.p99,
            s.deadline_misses,
            t.ratio_p50,
            t.ratio_p99
        );
    }
    println!(
        "  {:<18} {:>9} {:>10.1} {:>7.1} {:>7.1} {:>7.1}   (timer probe, FIFO {:?}, CPU {:?}, dma {}, spin {} µs)",
        "baseline",
        "",
        b.wakeup_lateness_us.p50,
        b.wakeup_lateness_us.p99,
        b.wakeup_lateness_us.p999,
        b.wakeup_lateness_us.max,
        b.rt.fifo_priority,
        b.rt.cpu,
        b.rt.dma_latency_held,
        b.rt.spin_us
    );
    println!("latency (µs)                          hop p50    p99   sample→here p50    p99");
    let l = &r.latency_us;
    for (name, h) in [
        ("imu → estimator", &l.imu),
        ("mocap → estimator", &l.mocap),
        ("estimate → controller", &l.estimate),
        ("motor command → sim", &l.motor_command),
        ("motor command → UDP (bridge)", &l.motor_command_to_udp),
    ] {
        println!(
            "  {:<34} {:>7.1} {:>6.1} {:>17.1} {:>6.1}",
            name,
            h.receive_minus_publish.p50,
            h.receive_minus_publish.p99,
            h.receive_minus_sample.p50,
            h.receive_minus_sample.p99
        );
    }
    println!(
        "  end to end (IMU sample → plant)    p50 {:.1}  p99 {:.1}  max {:.1}",
        l.end_to_end.p50, l.end_to_end.p99, l.end_to_end.max
    );
    if r.motor_path == "mavlink" {
        println!(
            "  TIMESYNC round trip (bridge)       p50 {:.1}  p99 {:.1}  max {:.1}  ({} samples)",
            l.timesync_rtt.p50, l.timesync_rtt.p99, l.timesync_rtt.max, l.timesync_rtt.count
        );
    }
    if let Some(rec) = &r.recording {
        println!("  recording {}", rec.summary_line());
    }
    if !r.leftover_files.is_empty() {
        println!("  WARNING: leftover iceoryx2 files: {:?}", r.leftover_files);
    }
}
