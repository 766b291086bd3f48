//! `incline bench` (docs/design.md §6): the timing benchmark of the real-time stack.
//!
//! It sits on top of the launcher ([`crate::launch`]): it runs the whole stack (sim,
//! estimator, controller, bridge) in the landing scenario held in its tethered hover
//! (`controller.hover_before_s` raised past the duration) for a fixed mission time,
//! with the launcher's timer baseline (same priority, pinning and dma-latency setting
//! as the controller) measured in the same run. When `cyclictest` (Debian rt-tests)
//! is on PATH it also runs it right after the stack, for the same duration, priority,
//! CPU and a 2000 µs interval, under the same load. `--load` keeps two busy threads
//! at normal priority (nice 0, SCHED_OTHER, one pinned per core) spinning on
//! arithmetic for the whole benchmark.
//!
//! Output: a table per loop (rate, wake-up lateness and compute p50/p99/p99.9/max,
//! deadline misses, ratios to the baseline) and per hop, the end-to-end sensor-to-motor
//! latency, a JSON report ([`BenchReport`]) and the launcher's HdrHistogram interval
//! logs. Exit code: non-zero only on gross failure (a loop below 80% of its nominal
//! rate or without samples, a process died, the run failed), never on percentiles.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;

mod cyclictest;
mod table;

use cyclictest::run_cyclictest;
pub use cyclictest::{parse_cyclictest, CyclictestResult};
pub use table::table;

use anyhow::Context as _;
use incline_runtime::rt;
use incline_runtime::stats::{LatencySummary, LoopSummary};
use serde::Serialize;

use crate::config::Config;
use crate::launch::{self as up, Baseline, Failure, Latencies, UpOptions, UpReport};
use crate::nodes::summary::RtSummary;
use crate::nodes::ControllerTrigger;
use incline_controller::Scenario;

/// Default mission time of a benchmark, s.
pub const DEFAULT_DURATION_S: f64 = 20.0;
/// A loop below this fraction of its nominal rate is a gross failure: it stopped
/// keeping time. A loaded machine alone takes a few per cent (a CI run's sim kept
/// 963.7 of its 1000 Hz with 1431 late ticks); the tests' gross bound is 0.8 too.
pub const MIN_RATE_FRACTION: f64 = 0.8;
/// The hover lasts this much longer than the benchmark.
const HOVER_MARGIN_S: f64 = 30.0;
/// `controller.hover_before_s` upper bound (its validation range).
const HOVER_MAX_S: f64 = 86_400.0;
/// The timer probe's length when `INCLINE_UP_BASELINE_S` is not set, s.
const BASELINE_S: f64 = 5.0;
/// Below this a baseline percentile is too small to divide by, µs.
const MIN_BASELINE_US: f64 = 1.0;
/// cyclictest's interval, µs.
const CYCLICTEST_INTERVAL_US: u32 = 2000;
/// cyclictest's histogram range, µs (longer latencies count as overflows).
const CYCLICTEST_HIST_US: u32 = 20_000;

/// What `incline bench` was asked to do.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// Mission time of the stack, s.
    pub duration_s: f64,
    /// Two busy threads at normal priority for the whole benchmark.
    pub load: bool,
    pub report: Option<PathBuf>,
    pub hlog_dir: Option<PathBuf>,
    /// The controller's trigger (`None`: the default, each estimate).
    pub controller_trigger: Option<crate::nodes::ControllerTrigger>,
}

impl Default for BenchOptions {
    fn default() -> Self {
        Self {
            duration_s: DEFAULT_DURATION_S,
            load: false,
            report: None,
            hlog_dir: None,
            controller_trigger: None,
        }
    }
}

/// One loop of the benchmark: its timing, nominal rate and ratios to the baseline.
#[derive(Clone, Debug, Serialize)]
pub struct BenchLoop {
    #[serde(flatten)]
    pub summary: LoopSummary,
    pub period_us: f64,
    pub nominal_rate_hz: f64,
    /// rate_hz / nominal_rate_hz.
    pub rate_fraction: f64,
    /// Wake-up lateness p50 / the baseline's p50 (null when undefined, see `ratio_note`).
    pub ratio_p50: Option<f64>,
    pub ratio_p99: Option<f64>,
    /// Why a ratio is null.
    pub ratio_note: Option<String>,
    /// Wake-up lateness p50 and p99 / cyclictest's (when it ran and is ≥ 1 µs).
    pub cyclictest_ratio_p50: Option<f64>,
    pub cyclictest_ratio_p99: Option<f64>,
    pub rt: RtSummary,
}

/// The `incline bench` report (docs/design.md §6).
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub duration_s: f64,
    pub load: bool,
    pub load_threads: usize,
    /// No gross failure.
    pub ok: bool,
    pub gross_failures: Vec<String>,
    pub baseline: Baseline,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cyclictest: Option<CyclictestResult>,
    /// Why there is no `cyclictest` (not installed, failed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cyclictest_note: Option<String>,
    pub timing: BTreeMap<String, BenchLoop>,
    pub latency_us: Latencies,
    /// Every process's counters, as in `incline up`'s report
    /// (`counters.controller.estimates_missed`, ...).
    pub counters: BTreeMap<String, BTreeMap<String, u64>>,
    pub motor_path: &'static str,
    /// The trigger of the run the fields above describe (the first of `triggers`).
    pub controller_trigger: &'static str,
    /// Every trigger benchmarked, each its own run of the stack (same duration),
    /// in the order run: `estimate` then `timer` unless `--controller-trigger` chose one.
    pub triggers: Vec<TriggerRun>,
    pub ended: &'static str,
    pub sim_time_s: f64,
    pub wall_time_s: f64,
    pub failures: Vec<Failure>,
    pub prefix: String,
    pub hlog_dir: Option<String>,
}

/// One controller trigger's run of the benchmark, side by side with the others
/// (`triggers` in the report): the chain's latencies, the controller's timing and
/// counters, and the ratios of its latencies to the timer design's of the same
/// benchmark (`null` for the timer itself or when it did not run).
#[derive(Clone, Debug, Serialize)]
pub struct TriggerRun {
    pub controller_trigger: &'static str,
    pub ended: &'static str,
    pub sim_time_s: f64,
    /// IMU sample → the motor frame leaving the bridge's socket.
    pub imu_to_motor_frame: LatencySummary,
    /// IMU sample → the sim's stand-in received it.
    pub imu_to_standin: LatencySummary,
    /// IMU sample → the plant applied it.
    pub end_to_end: LatencySummary,
    pub controller: Option<BenchLoop>,
    /// This run's timer probe (the loops' ratios are against it).
    pub baseline: LatencySummary,
    pub estimates_missed: Option<u64>,
    pub mission_estimates: Option<u64>,
    /// `imu_to_motor_frame` p50 and p99 / the timer trigger's.
    pub imu_to_motor_frame_ratio_p50: Option<f64>,
    pub imu_to_motor_frame_ratio_p99: Option<f64>,
    /// `imu_to_standin` p50 and p99 / the timer trigger's.
    pub imu_to_standin_ratio_p50: Option<f64>,
    pub imu_to_standin_ratio_p99: Option<f64>,
}

impl TriggerRun {
    fn of(r: &UpReport, timing: &BTreeMap<String, BenchLoop>) -> TriggerRun {
        let counter = |k: &str| r.counters.get("controller").and_then(|c| c.get(k)).copied();
        TriggerRun {
            controller_trigger: r.controller_trigger,
            ended: r.ended,
            sim_time_s: r.sim_time_s,
            imu_to_motor_frame: r.latency_us.imu_to_motor_frame,
            imu_to_standin: r.latency_us.imu_to_standin,
            end_to_end: r.latency_us.end_to_end,
            controller: timing.get("controller").cloned(),
            baseline: r.baseline.wakeup_lateness_us,
            estimates_missed: counter("estimates_missed"),
            mission_estimates: counter("mission_estimates"),
            imu_to_motor_frame_ratio_p50: None,
            imu_to_motor_frame_ratio_p99: None,
            imu_to_standin_ratio_p50: None,
            imu_to_standin_ratio_p99: None,
        }
    }

    /// Fills the ratios against `timer` (the timer trigger's run).
    fn against(&mut self, timer: &TriggerRun) {
        let div = |x: f64, b: f64, n: u64| (n > 0 && b >= MIN_BASELINE_US).then(|| x / b);
        let (f, t) = (&self.imu_to_motor_frame, &timer.imu_to_motor_frame);
        self.imu_to_motor_frame_ratio_p50 = div(f.p50, t.p50, f.count.min(t.count));
        self.imu_to_motor_frame_ratio_p99 = div(f.p99, t.p99, f.count.min(t.count));
        let (f, t) = (&self.imu_to_standin, &timer.imu_to_standin);
        self.imu_to_standin_ratio_p50 = div(f.p50, t.p50, f.count.min(t.count));
        self.imu_to_standin_ratio_p99 = div(f.p99, t.p99, f.count.min(t.count));
    }
}

/// Busy threads at normal priority; stopped (and joined) on drop.
pub struct CpuLoad {
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<u64>>,
}

impl CpuLoad {
    /// Starts one spinning thread per CPU in `cpus` (each pinned to its CPU), on the
    /// normal scheduler at the caller's nice value.
    pub fn start(cpus: &[usize]) -> CpuLoad {
        let stop = Arc::new(AtomicBool::new(false));
        let threads = cpus
            .iter()
            .filter_map(|&cpu| {
                let stop = stop.clone();
                std::thread::Builder::new()
                    .name(format!("load-{cpu}"))
                    .spawn(move || {
                        // Never FIFO, whatever the creator was.
                        let _ = rt::demote_current_thread();
                        let _ = rt::pin_to_cpu(cpu);
                        spin(&stop)
                    })
                    .ok()
            })
            .collect();
        CpuLoad { stop, threads }
    }

    pub fn threads(&self) -> usize {
        self.threads.len()
    }

    /// Stops the threads and waits for them.
    pub fn stop(mut self) {
        self.halt();
    }

    fn halt(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for CpuLoad {
    fn drop(&mut self) {
        self.halt();
    }
}

/// Integer and floating-point arithmetic until `stop`; returns a value so the work
/// is not optimised away.
fn spin(stop: &AtomicBool) -> u64 {
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    let mut y: f64 = 1.0;
    while !stop.load(Ordering::Relaxed) {
        for _ in 0..10_000 {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            y = (y * 1.000_000_1 + (x & 0xff) as f64 * 1e-9).sqrt() + 0.5;
        }
        std::hint::black_box(y);
    }
    x ^ y.to_bits()
}

/// The configuration the benchmark runs: the mission stays in its tethered hover.
pub fn bench_config(cfg: &Config, duration_s: f64) -> Config {
    let mut c = cfg.clone();
    let want = (duration_s + HOVER_MARGIN_S).min(HOVER_MAX_S);
    if c.controller.hover_before_s < want {
        c.controller.hover_before_s = want;
    }
    c
}

/// When the sim's stand-in and the bridge use one loopback UDP port that something
/// else holds (another `incline up` on this machine), moves both to a free port.
/// Returns the new port.
pub fn free_autopilot_port(c: &mut Config) -> Option<u16> {
    let listen = c.sim.autopilot_url.strip_prefix("udpin:")?;
    let send = c.bridge.autopilot_url.strip_prefix("udpout:")?;
    if listen != send || !listen.starts_with("127.0.0.1:") {
        return None;
    }
    if std::net::UdpSocket::bind(listen).is_ok() {
        return None;
    }
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .ok()?
        .local_addr()
        .ok()?
        .port();
    c.sim.autopilot_url = format!("udpin:127.0.0.1:{port}");
    c.bridge.autopilot_url = format!("udpout:127.0.0.1:{port}");
    Some(port)
}

/// `a / b`, or why not.
fn ratio(x: f64, b: &LatencySummary, b_x: f64, samples: u64) -> Result<f64, String> {
    if samples == 0 {
        Err("the loop has no samples".into())
    } else if b.count == 0 {
        Err("the timer baseline has no samples".into())
    } else if b_x < MIN_BASELINE_US {
        Err(format!(
            "baseline {b_x:.3} µs < {MIN_BASELINE_US} µs: too small to divide by"
        ))
    } else {
        Ok(x / b_x)
    }
}

/// The loops a run must have: the three processes, and the bridge on the MAVLink path.
pub fn expected_loops(motor_path: &str) -> Vec<&'static str> {
    let mut v: Vec<&'static str> = up::PROCESSES.iter().map(|(n, _)| *n).collect();
    if motor_path == "mavlink" {
        v.push(up::BRIDGE.0);
    }
    v
}

/// The benchmark's loops and its gross failures from the launcher's report.
pub fn assess(r: &UpReport) -> (BTreeMap<String, BenchLoop>, Vec<String>) {
    let b = &r.baseline.wakeup_lateness_us;
    let mut gross = Vec::new();
    let timing: BTreeMap<String, BenchLoop> = r
        .timing
        .iter()
        .map(|(name, t)| {
            let s = t.summary;
            let l = s.wakeup_lateness_us;
            let nominal = if t.period_us > 0.0 {
                1e6 / t.period_us
            } else {
                0.0
            };
            let p50 = ratio(l.p50, b, b.p50, s.ticks);
            let p99 = ratio(l.p99, b, b.p99, s.ticks);
            let notes: Vec<String> = [("ratio_p50", &p50), ("ratio_p99", &p99)]
                .iter()
                .filter_map(|(k, r)| r.as_ref().err().map(|e| format!("{k}: {e}")))
                .collect();
            let note = (!notes.is_empty()).then(|| notes.join("; "));
            let bl = BenchLoop {
                summary: s,
                period_us: t.period_us,
                nominal_rate_hz: nominal,
                rate_fraction: if nominal > 0.0 {
                    s.rate_hz / nominal
                } else {
                    0.0
                },
                ratio_p50: p50.ok(),
                ratio_p99: p99.ok(),
                ratio_note: note,
                cyclictest_ratio_p50: None,
                cyclictest_ratio_p99: None,
                rt: t.rt.clone(),
            };
            (name.clone(), bl)
        })
        .collect();
    for name in expected_loops(r.motor_path) {
        match timing.get(name) {
            None => gross.push(format!("{name}: no timing (no summary from the process)")),
            Some(t) if t.summary.ticks == 0 => gross.push(format!("{name}: no samples")),
            Some(t) if t.rate_fraction < MIN_RATE_FRACTION => gross.push(format!(
                "{name}: {:.1} Hz is {:.1}% of its nominal {:.1} Hz (< {:.0}%)",
                t.summary.rate_hz,
                t.rate_fraction * 100.0,
                t.nominal_rate_hz,
                MIN_RATE_FRACTION * 100.0
            )),
            Some(_) => {}
        }
    }
    if r.baseline.wakeup_lateness_us.count == 0 {
        gross.push("timer baseline: no samples".into());
    }
    for f in &r.failures {
        gross.push(format!("process failure: {}", f.what));
    }
    if matches!(r.ended, "failed" | "timeout") {
        gross.push(format!("the run ended: {}", r.ended));
    }
    (timing, gross)
}

/// Runs the benchmark, prints the table, writes the report; the exit code says
/// whether there was a gross failure.
pub fn main(cfg: &Config, opts: &BenchOptions) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(
        opts.duration_s > 0.0 && opts.duration_s.is_finite(),
        "--duration must be positive"
    );
    if opts.duration_s + HOVER_MARGIN_S > HOVER_MAX_S {
        eprintln!(
            "incline bench: the hover lasts at most {HOVER_MAX_S} s; a longer benchmark leaves it"
        );
    }
    if std::env::var_os("INCLINE_UP_BASELINE_S").is_none() {
        // Before any thread exists (the launcher reads it).
        std::env::set_var(
            "INCLINE_UP_BASELINE_S",
            BASELINE_S.min(opts.duration_s.max(1.0)).to_string(),
        );
    }
    let mut cfg = bench_config(cfg, opts.duration_s);
    if let Some(port) = free_autopilot_port(&mut cfg) {
        println!("incline bench: the autopilot port is in use; MAVLink on 127.0.0.1:{port}");
    }
    let load = opts.load.then(|| {
        let cpus: Vec<usize> =
            (0..std::thread::available_parallelism().map_or(2, |n| n.get())).collect();
        let l = CpuLoad::start(&cpus);
        println!(
            "incline bench: load on: {} busy threads at normal priority (nice 0)",
            l.threads()
        );
        l
    });
    let load_threads = load.as_ref().map_or(0, CpuLoad::threads);
    let triggers: Vec<ControllerTrigger> = match opts.controller_trigger {
        Some(t) => vec![t],
        None => vec![ControllerTrigger::Estimate, ControllerTrigger::Timer],
    };
    let up_opts = |trigger: ControllerTrigger| UpOptions {
        scenario: Scenario::Landing,
        report: None,
        duration_s: Some(opts.duration_s),
        // One trigger's interval logs (the first's).
        hlog_dir: (trigger == triggers[0])
            .then(|| opts.hlog_dir.clone())
            .flatten(),
        record: None,
        motor_path: None,
        restart: None,
        live: None,
        autopilot: None,
        controller_trigger: Some(trigger),
        plant: crate::launch::Plant::Shm,
    };
    println!(
        "incline bench: {:.0} s of tethered hover through the real-time stack{}, controller on {}",
        opts.duration_s,
        if opts.load { ", under load" } else { "" },
        triggers
            .iter()
            .map(|t| t.name())
            .collect::<Vec<_>>()
            .join(", then ")
    );
    let r = up::run(&cfg, &up_opts(triggers[0]))?;
    let mut runs = vec![TriggerRun::of(&r, &assess(&r).0)];
    let mut other_gross = Vec::new();
    for &t in &triggers[1..] {
        if r.ended == "interrupted" {
            break;
        }
        println!("incline bench: again, controller on {}", t.name());
        let other = up::run(&cfg, &up_opts(t))?;
        let (timing, gross) = assess(&other);
        other_gross.extend(
            gross
                .into_iter()
                .map(|g| format!("controller on {}: {g}", t.name())),
        );
        runs.push(TriggerRun::of(&other, &timing));
    }
    if let Some(timer) = runs
        .iter()
        .find(|x| x.controller_trigger == "timer")
        .cloned()
    {
        for x in runs.iter_mut().filter(|x| x.controller_trigger != "timer") {
            x.against(&timer);
        }
    }
    let (cyclictest, cyclictest_note) = if matches!(r.ended, "interrupted" | "failed") {
        (None, Some(format!("not run: the stack {}", r.ended)))
    } else {
        match run_cyclictest(&r.baseline, opts.duration_s) {
            Ok(c) => (Some(c), None),
            Err(e) => (None, Some(e)),
        }
    };
    if let Some(l) = load {
        l.stop();
    }
    let (mut timing, mut gross) = assess(&r);
    gross.extend(other_gross);
    if let Some(c) = &cyclictest {
        let div = |x: f64, b: f64| (b >= MIN_BASELINE_US).then(|| x / b);
        for t in timing.values_mut().filter(|t| t.summary.ticks > 0) {
            let l = t.summary.wakeup_lateness_us;
            t.cyclictest_ratio_p50 = div(l.p50, c.p50);
            t.cyclictest_ratio_p99 = div(l.p99, c.p99);
        }
    }
    let report = BenchReport {
        duration_s: opts.duration_s,
        load: opts.load,
        load_threads,
        ok: gross.is_empty(),
        gross_failures: gross,
        baseline: r.baseline.clone(),
        cyclictest,
        cyclictest_note,
        timing,
        latency_us: r.latency_us.clone(),
        counters: r.counters.clone(),
        motor_path: r.motor_path,
        controller_trigger: r.controller_trigger,
        triggers: runs,
        ended: r.ended,
        sim_time_s: r.sim_time_s,
        wall_time_s: r.wall_time_s,
        failures: r.failures.clone(),
        prefix: r.prefix.clone(),
        hlog_dir: opts.hlog_dir.as_ref().map(|d| d.display().to_string()),
    };
    print!("{}", table(&report));
    if let Some(p) = &opts.report {
        std::fs::write(p, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("writing report {}", p.display()))?;
    }
    Ok(if r.ended == "interrupted" {
        ExitCode::from(130)
    } else if report.ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cyclictest_histogram_gives_percentiles_and_max() {
        let mut text = String::new();
        // 90 samples at 10 µs, 9 at 20 µs, 1 at 300 µs.
        for us in 0..400u64 {
            let n = match us {
                10 => 90,
                20 => 9,
                300 => 1,
                _ => 0,
            };
            text.push_str(&format!("{us:06} {n:06}\n"));
        }
        text.push_str("# Total: 000000100\n# Min Latencies: 00010\n# Avg Latencies: 00013\n");
        text.push_str("# Max Latencies: 00300\n# Histogram Overflows: 00000\n# Thread 0:\n");
        let c = parse_cyclictest(&text).expect("parsed");
        assert_eq!(c.count, 100);
        assert_eq!(c.p50, 10.0);
        assert_eq!(c.p99, 20.0);
        assert_eq!(c.p999, 300.0);
        assert_eq!(c.max, 300.0);
    }

    #[test]
    fn cyclictest_without_histogram_is_none() {
        assert!(parse_cyclictest("# Total: 000000000\n").is_none());
    }

    #[test]
    fn bench_config_holds_the_hover_past_the_duration() {
        let cfg = Config::default();
        let c = bench_config(&cfg, 20.0);
        assert!(c.controller.hover_before_s >= 20.0 + HOVER_MARGIN_S);
        assert!(c.validate().is_ok());
        let long = bench_config(&cfg, 10_000.0);
        assert!(long.controller.hover_before_s <= HOVER_MAX_S);
    }

    #[test]
    fn load_threads_stop_when_asked() {
        let l = CpuLoad::start(&[0]);
        assert_eq!(l.threads(), 1);
        std::thread::sleep(std::time::Duration::from_millis(20));
        l.stop();
    }
}
