//! The supervisor of `incline up`: the spawned processes, their output lines,
//! deaths and restarts, and the stop sequence.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use incline_runtime::ipc::cleanup_stale;
use incline_runtime::rt::monotonic_ns;

use super::*;

pub(super) struct Proc {
    pub(super) name: &'static str,
    /// How it was started (a restart reuses them, plus `--resume`).
    pub(super) bin: PathBuf,
    pub(super) args: Vec<String>,
    pub(super) child: Child,
    pub(super) stdin: Option<ChildStdin>,
    pub(super) summary_path: PathBuf,
    /// The bridge (and `up --plant wire`'s emulator): ready once this file exists;
    /// stopped with SIGTERM.
    pub(super) ready_file: Option<PathBuf>,
    pub(super) ready: bool,
    pub(super) status: Option<ExitStatus>,
    pub(super) seen_alive: Instant,
    pub(super) stop_sent: bool,
}

pub(super) enum Line {
    Text(usize, String),
    Eof,
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(super) enum End {
    Finished,
    Interrupted,
    Failed,
    Duration,
    Timeout,
}

impl End {
    pub(super) fn name(self) -> &'static str {
        match self {
            End::Finished => "finished",
            End::Interrupted => "interrupted",
            End::Failed => "failed",
            End::Duration => "duration",
            End::Timeout => "timeout",
        }
    }
}

pub(super) struct Supervisor {
    /// What its lines start with: `incline up`, `incline fly`.
    pub(super) label: &'static str,
    pub(super) procs: Vec<Proc>,
    pub(super) lines: mpsc::Receiver<Line>,
    pub(super) failures: Vec<Failure>,
    pub(super) mission_start_ns: Option<u64>,
    pub(super) done: bool,
    /// The sim's `armed <s>`.
    pub(super) armed_after_s: Option<f64>,
    /// Output lines of (re)started processes.
    pub(super) tx: mpsc::Sender<Line>,
    pub(super) prefix: String,
    /// The restart policy, restarts so far, and dead processes waiting for theirs.
    pub(super) restartable: Vec<&'static str>,
    pub(super) restarts: BTreeMap<String, u64>,
    pub(super) pending_restart: Vec<usize>,
    /// The run's `start` instant once sent.
    pub(super) start_ns: Option<u64>,
    /// The operator's commands from stdin (see [`super::operator`]).
    pub(super) operator: Option<super::operator::Operator>,
    /// The bridge's `failed <why>` lines: (mission time s, why).
    pub(super) bridge_events: Vec<BridgeEvent>,
    /// Per process, the counters of each incarnation that died without its exit
    /// summary, read from its crash-surviving page at the death (issue 18).
    pub(super) dead_counters: BTreeMap<String, Vec<BTreeMap<String, u64>>>,
}

/// The last counters a process copied to its page (beside its summary file); empty
/// when it never wrote one.
pub(super) fn last_counters(summary_path: &Path) -> BTreeMap<String, u64> {
    incline_runtime::counters::read_page(&incline_runtime::counters::page_path_for(summary_path))
        .map(|p| p.counters.into_iter().collect())
        .unwrap_or_default()
}

/// A line the bridge printed about its OFFBOARD/arm sequence (`failed <why>`,
/// `engaged hands-off`), with the mission time the launcher read it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct BridgeEvent {
    pub at_s: f64,
    pub event: String,
}

impl BridgeEvent {
    /// The autopilot (pilot, failsafe, auto-disarm) took the motors.
    pub fn is_takeover(&self) -> bool {
        ["failed AutopilotLeftOffboard", "failed AutopilotDisarmed"]
            .iter()
            .any(|w| self.event.starts_with(w))
    }
    pub fn is_kill(&self) -> bool {
        self.event.starts_with("failed Killed")
    }
    pub fn is_not_resumable(&self) -> bool {
        self.event.starts_with("failed NotResumable")
    }
}

pub(super) fn exit_description(status: &ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exited with code {c}"),
        (None, Some(9)) => "was killed (SIGKILL)".into(),
        (None, Some(s)) => format!("was killed by signal {s}"),
        _ => "ended".into(),
    }
}

impl Supervisor {
    /// A supervisor with no process yet, printing as `label`; `operator` is the
    /// reader of the operator's commands, if the launcher takes them.
    pub(super) fn new(
        label: &'static str,
        prefix: &str,
        restartable: Vec<&'static str>,
        mut operator: Option<super::operator::Operator>,
    ) -> Supervisor {
        let (tx, lines) = mpsc::channel();
        if let Some(op) = operator.as_mut() {
            op.label = label;
        }
        Supervisor {
            label,
            procs: Vec::new(),
            lines,
            failures: Vec::new(),
            mission_start_ns: None,
            done: false,
            armed_after_s: None,
            tx,
            prefix: prefix.to_string(),
            restartable,
            restarts: BTreeMap::new(),
            pending_restart: Vec::new(),
            start_ns: None,
            operator,
            bridge_events: Vec::new(),
            dead_counters: BTreeMap::new(),
        }
    }

    /// Spawns a node process (the launcher protocol on its stdin/stdout).
    pub(super) fn spawn_node(
        &mut self,
        name: &'static str,
        bin: &Path,
        args: &[String],
        summary_path: PathBuf,
    ) -> anyhow::Result<u32> {
        let p = spawn(
            self.procs.len(),
            name,
            bin,
            args,
            summary_path,
            self.tx.clone(),
        )?;
        let pid = p.child.id();
        self.procs.push(p);
        Ok(pid)
    }

    /// Spawns the bridge process of the run (`bins`/incline-bridge) with the run's
    /// config, its ready and timing files in `run_dir`, publishing the autopilot's
    /// IMU on `imu_topic`.
    pub(super) fn spawn_bridge_node(
        &mut self,
        bins: &Path,
        config_path: &Path,
        run_dir: &Path,
        imu_topic: &str,
    ) -> anyhow::Result<()> {
        let mut args = vec![
            "--config".to_string(),
            config_path.display().to_string(),
            "--prefix".into(),
            self.prefix.clone(),
            "--ready-file".into(),
            run_dir.join("bridge.ready").display().to_string(),
            "--timing-out".into(),
            run_dir.join("bridge-timing.json").display().to_string(),
            "--imu-topic".into(),
            imu_topic.into(),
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
        self.spawn_ready_file_node(
            BRIDGE.0,
            &bins.join(BRIDGE.1),
            &args,
            run_dir.join("bridge.ready"),
            run_dir.join("bridge-timing.json"),
        )?;
        Ok(())
    }

    /// Spawns a process without the launcher protocol (the bridge, `up --plant
    /// wire`'s emulator): ready once `ready_file` exists, stopped with SIGTERM; its
    /// output file is `out_path`. Its pid.
    pub(super) fn spawn_ready_file_node(
        &mut self,
        name: &'static str,
        bin: &Path,
        args: &[String],
        ready_file: PathBuf,
        out_path: PathBuf,
    ) -> anyhow::Result<u32> {
        let p = spawn_ready_file(
            self.procs.len(),
            name,
            bin,
            args,
            ready_file,
            out_path,
            self.tx.clone(),
        )?;
        let pid = p.child.id();
        self.procs.push(p);
        Ok(pid)
    }

    /// `LABEL: run PREFIX: name pid N, ...` (tests read the pids from it).
    pub(super) fn print_pids(&self, prefix: &str) {
        println!(
            "{}: run {prefix}: {}",
            self.label,
            self.procs
                .iter()
                .map(|p| format!("{} pid {}", p.name, p.child.id()))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }

    /// The running bridge's real-time setting, from the kernel.
    pub(super) fn bridge_rt(&self) -> Option<RtApplied> {
        self.procs
            .iter()
            .find(|p| p.name == BRIDGE.0 && p.status.is_none())
            .map(|p| applied_of_process(p.child.id()))
    }

    pub(super) fn mission_time_s(&self) -> f64 {
        match self.mission_start_ns {
            Some(t) => (monotonic_ns() as i64 - t as i64) as f64 * 1e-9,
            None => 0.0,
        }
    }

    /// Handles output lines and exits for up to `wait`; returns false when a process
    /// died (not after a stop).
    pub(super) fn poll(&mut self, wait: Duration) -> bool {
        let at_s = self.mission_time_s();
        if let Some(op) = self.operator.as_mut() {
            op.poll(at_s);
        }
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
                        let what = format!("{} {}", p.name, exit_description(&st));
                        let after = now.duration_since(p.seen_alive).as_secs_f64() * 1e3;
                        let name = p.name;
                        eprintln!("{}: process {what}", self.label);
                        // Before a restart replaces its page.
                        let last = last_counters(&p.summary_path);
                        self.dead_counters
                            .entry(name.to_string())
                            .or_default()
                            .push(last);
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
    pub(super) fn restart_pending(&mut self) -> bool {
        while let Some(i) = self.pending_restart.pop() {
            let detected = Instant::now();
            // The restart is on the vehicle's clock (the controller holds its last
            // command for HOLD_ON_STALE, PX4 waits COM_OF_LOSS_T): run it, and the new
            // process's start-up until it sets its own priority, above the machine's
            // ordinary work. The child inherits the spawning thread's policy.
            let _boost = (!rt_off()).then(|| FifoBoost::raise(RESTART_PRIORITY));
            let _ = cleanup_stale(&self.prefix);
            let old = &self.procs[i];
            let (name, bin, summary_path) = (old.name, old.bin.clone(), old.summary_path.clone());
            let mut args = old.args.clone();
            if !args.iter().any(|a| a == "--resume") {
                args.push("--resume".into());
            }
            let spawned = match old.ready_file.clone() {
                // The bridge: ready once its (new) ready file exists.
                Some(ready) => {
                    let _ = std::fs::remove_file(&ready);
                    spawn_ready_file(i, name, &bin, &args, ready, summary_path, self.tx.clone())
                }
                None => spawn(i, name, &bin, &args, summary_path, self.tx.clone()),
            };
            let p = match spawned {
                Ok(p) => p,
                Err(e) => {
                    eprintln!("{}: restarting {name}: {e:#}", self.label);
                    return false;
                }
            };
            println!("{}: restarting {name} (pid {})", self.label, p.child.id());
            self.procs[i] = p;
            let ready_by = detected + RESTART_READY_TIMEOUT;
            while !self.procs[i].ready {
                if !self.poll(POLL) {
                    return false;
                }
                if self.procs[i].status.is_some() || Instant::now() > ready_by {
                    eprintln!("{}: restarted {name} did not become ready", self.label);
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
                "{}: {name} restarted and started {ms:.0} ms after its death was detected (t = {:.2} s)",
                self.label,
                self.mission_time_s()
            );
        }
        true
    }

    pub(super) fn on_line(&mut self, i: usize, text: &str) {
        let name = self.procs[i].name;
        let mut words = text.split_whitespace();
        if name == BRIDGE.0 {
            if let Some(rest) = text.strip_prefix("sequence ") {
                let ev = BridgeEvent {
                    at_s: self.mission_time_s(),
                    event: rest.to_string(),
                };
                println!("{}: t = {:.2} s  bridge {}", self.label, ev.at_s, ev.event);
                if ev.is_takeover() {
                    println!("{}: the autopilot took the motors; the bridge stopped streaming and will not take them back (operator: reset, then only if the autopilot is armed in OFFBOARD again)", self.label);
                }
                self.bridge_events.push(ev);
                return;
            }
        }
        match words.next() {
            Some("ready") => self.procs[i].ready = true,
            Some("phase") => {
                let phase = words.next().unwrap_or("?");
                let t = words.next().unwrap_or("?");
                println!("{}: t = {t} s  phase {phase}", self.label);
            }
            Some("done") if name == "sim" => self.done = true,
            Some("armed") if name == "sim" => {
                let t = words
                    .next()
                    .and_then(|w| w.parse::<f64>().ok())
                    .unwrap_or(0.0);
                println!(
                    "{}: autopilot stand-in armed in OFFBOARD {t:.2} s after ready",
                    self.label
                );
                self.armed_after_s = Some(t);
            }
            _ => println!("[{name}] {text}"),
        }
    }

    pub(super) fn send(&mut self, line: &str) {
        for p in &mut self.procs {
            if let Some(s) = p.stdin.as_mut() {
                let _ = writeln!(s, "{line}").and_then(|_| s.flush());
            }
        }
    }

    /// Asks every process to stop, waits, kills what is left.
    pub(super) fn stop_all(&mut self) {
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
                // No exit summary: its page holds its counters.
                self.dead_counters
                    .entry(p.name.to_string())
                    .or_default()
                    .push(last_counters(&p.summary_path));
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
pub(super) fn terminate(child: &Child) {
    // SAFETY: kill(2) has no memory preconditions; the pid is an unreaped child.
    unsafe {
        kill(child.id() as i32, 15);
    }
}

/// Spawns the bridge or the emulator (no stdin/stdout protocol: ready file, SIGTERM,
/// exit status).
pub(super) fn spawn_ready_file(
    idx: usize,
    name: &'static str,
    bin: &Path,
    args: &[String],
    ready_file: PathBuf,
    timing_path: PathBuf,
    tx: mpsc::Sender<Line>,
) -> anyhow::Result<Proc> {
    use std::os::unix::process::CommandExt;
    let mut child = Command::new(bin)
        .args(args)
        .process_group(0)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("starting {name} ({})", bin.display()))?;
    let stdout = child.stdout.take().context("child stdout")?;
    forward_lines(idx, name, stdout, tx)?;
    Ok(Proc {
        name,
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

pub(super) fn spawn(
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
    forward_lines(idx, name, stdout, tx)?;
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

/// SCHED_FIFO priority of a restart (the supervisor thread and the process it starts,
/// until that process applies its own setting): below every loop (bridge 60,
/// controller 80), above the normal scheduler. A cold start under a load average of
/// 12 took up to ~150 ms on the normal scheduler, past the controller's hold.
const RESTART_PRIORITY: i32 = 50;

/// Raises the calling thread to SCHED_FIFO for its lifetime, then restores its policy.
/// Refused without the privilege (ordinary users): then nothing changes.
struct FifoBoost {
    saved: Option<(libc::c_int, libc::sched_param)>,
}

impl FifoBoost {
    fn raise(priority: i32) -> FifoBoost {
        // SAFETY: sched_getscheduler/getparam/setscheduler on the calling thread (pid 0)
        // with a valid, initialised sched_param.
        unsafe {
            let policy = libc::sched_getscheduler(0);
            let mut old = libc::sched_param { sched_priority: 0 };
            if policy < 0 || libc::sched_getparam(0, &mut old) != 0 {
                return FifoBoost { saved: None };
            }
            let p = libc::sched_param {
                sched_priority: priority,
            };
            if libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) != 0 {
                return FifoBoost { saved: None };
            }
            FifoBoost {
                saved: Some((policy, old)),
            }
        }
    }
}

impl Drop for FifoBoost {
    fn drop(&mut self) {
        if let Some((policy, old)) = self.saved {
            // SAFETY: restores the policy read in `raise` on the same thread.
            unsafe { libc::sched_setscheduler(0, policy, &old) };
        }
    }
}

/// A thread sending each line of a child's stdout to the supervisor.
fn forward_lines(
    idx: usize,
    name: &str,
    stdout: std::process::ChildStdout,
    tx: mpsc::Sender<Line>,
) -> std::io::Result<()> {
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
    Ok(())
}
