//! The `incline up` report: its types, how it is built from the processes'
//! summaries and the bridge's timing file, and how it is printed.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use incline_runtime::stats::{HopSummary, LatencySummary, LoopSummary};
use serde::Serialize;

use crate::nodes::summary::{
    AfterMotorsOffRecord, NodeSummary, Outcome, PhaseSpan, RtSummary, TakeoffRecord,
    TouchdownRecord,
};
use crate::nodes::{ControllerTrigger, MotorPath};
use crate::report::Analysis;
use incline_bridge::link::AutopilotProtocol;
use incline_controller::Scenario;

use super::supervisor::End;
use super::*;

/// One process's death or misbehaviour (docs/design.md §6 `failures`).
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

/// The timer probe of this run (docs/design.md §6: measured in the same run, same setting).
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
    /// Bridge: motor command published → ActuatorMotors DDS write returned
    /// (`--autopilot px4-dds` only; zero counts otherwise).
    pub motor_command_to_dds_write: HopSummary,
    /// Stand-in: ActuatorMotors DDS write (its timestamp) → read by the sim's DDS
    /// stand-in (publish = write; includes the wait for the sim's next 1 ms tick).
    pub dds_write_to_standin_read: HopSummary,
    /// Bridge ↔ autopilot TIMESYNC round trip.
    pub timesync_rtt: LatencySummary,
    /// IMU sample → the motor frame (SET_ACTUATOR_CONTROL_TARGET) computed from it
    /// leaving the bridge's socket (MAVLink path; the pre-mission hold excluded).
    pub imu_to_motor_frame: LatencySummary,
    /// IMU sample → the sim's autopilot stand-in received that frame (MAVLink path;
    /// mission setpoints only; includes the wait for the sim to look).
    pub imu_to_standin: LatencySummary,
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
    /// `shm` (incline-sim over shared memory), `wire` (`up --plant wire`: an
    /// emulator child over the wire protocols) or `external` (`incline fly`: the
    /// vehicle, or an emulator started on its own).
    pub plant: &'static str,
    /// `mavlink` (controller → bridge → autopilot stand-in) or `shm`.
    pub motor_path: &'static str,
    /// `estimate` (each estimate wakes the controller) or `timer` (500 Hz).
    pub controller_trigger: &'static str,
    /// The bridge's protocol on the `mavlink` path: `px4-mavlink` or `px4-dds`.
    pub autopilot: Option<&'static str>,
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
    /// How the run ended: finished, interrupted, failed, duration, timeout;
    /// `taken_over` (the autopilot took the motors from the bridge: a pilot's mode
    /// switch, its failsafe) or `killed` (the operator's `kill`), whatever stopped
    /// the run after that.
    pub ended: &'static str,
    pub prefix: String,
    pub timing: BTreeMap<String, LoopTiming>,
    pub baseline: Baseline,
    pub latency_us: Latencies,
    /// The last incarnation's counters per process (its exit summary).
    pub counters: BTreeMap<String, BTreeMap<String, u64>>,
    /// Per process, the counters of every incarnation that died without its exit
    /// summary (kill -9, crash), in order of death: the last values it copied to its
    /// crash-surviving page (every 100 ms, `incline_runtime::counters`).
    pub counters_dead_incarnations: BTreeMap<String, Vec<BTreeMap<String, u64>>>,
    /// `counters` plus every dead incarnation's: the run's totals per process. Every
    /// counter is summed (a flag or a maximum too: read those per incarnation).
    pub counters_all_incarnations: BTreeMap<String, BTreeMap<String, u64>>,
    pub failures: Vec<Failure>,
    pub restarts: BTreeMap<String, u64>,
    /// iceoryx2 files of the run still present after the cleanup (should be empty).
    pub leftover_files: Vec<String>,
    /// `--record`: the file, per-topic samples written and missed.
    pub recording: Option<crate::recording::tap::RecordStats>,
    /// `--live`: messages handed to the WebSocket clients and dropped, per channel.
    pub live: Option<crate::live::LiveReport>,
    /// The bridge's OFFBOARD/arm sequence at its exit (MAVLink or DDS path), e.g.
    /// `failed: AutopilotLeftOffboard`, and whether it was hands-off then (it never
    /// arms nor requests a mode: after an operator reset that followed a takeover or
    /// a kill, or restarted mid-flight).
    pub bridge_sequence: Option<String>,
    pub bridge_hands_off: bool,
    /// The UDP source the bridge locked to (`bridge.autopilot_url = udpin:…`: the
    /// first with the autopilot's ids; every other source is counted as foreign).
    pub bridge_peer: Option<String>,
    /// Every STATUSTEXT the autopilot sent, as the bridge received it (MAVLink path):
    /// `received`, `by_severity` (`critical`, `info`, ...), the first 64 `texts`
    /// (`at_s` since the bridge started, `severity`, `text`), `not_listed`. The MCAP
    /// channel `/autopilot/statustext` holds every one.
    pub autopilot_statustext: Option<serde_json::Value>,
    /// The bridge's sequence events as the launcher read them (`failed
    /// AutopilotLeftOffboard`, `failed Killed { .. }`, `engaged hands-off`, ...).
    pub bridge_events: Vec<super::supervisor::BridgeEvent>,
    /// The operator's inputs on stdin, in order (see `launch::operator`).
    pub operator: Vec<super::operator::OperatorEntry>,
    /// `incline fly`: what Ctrl-C (SIGINT/SIGTERM) or the session's `quit` during the
    /// mission did (`null` without one).
    pub interrupt: Option<Interrupt>,
    /// `up --plant wire`: the two verdicts behind `success` and what the emulator
    /// said besides its truth figures (`null` on the other plants).
    pub wire: Option<super::wire::WireFacts>,
}

/// Ctrl-C during `incline fly`'s mission: the mission's abort is flown to its
/// defined state before the processes stop (docs/design.md §6).
#[derive(Clone, Debug, Serialize)]
pub struct Interrupt {
    /// `ctrl-c` (SIGINT/SIGTERM) or the session's `quit`.
    pub by: &'static str,
    /// Mission time of the signal, s.
    pub at_s: f64,
    /// The controller's phase then.
    pub phase: Option<&'static str>,
    /// The phase the run ended in (`abort`, `free_hover`, or `motors_off` when the
    /// signal came after the touchdown).
    pub final_phase: Option<&'static str>,
    /// The defined state was reached (the abort flown to its hover, or the landing
    /// to motors off plus its observation) before the bound.
    pub safe_state_reached: bool,
    /// Mission time it was reached, s.
    pub reached_at_s: Option<f64>,
    /// The bound on the wait, s after the signal; a second signal stops at once.
    pub bound_s: f64,
    /// A second signal cut the wait short.
    pub cut_short: bool,
}

/// What the report takes from the bridge's timing file (`BridgeReport`).
#[derive(Clone, Debug, Default, serde::Deserialize)]
#[serde(default)]
pub(super) struct BridgeTiming {
    motor_command_to_udp_send_us: HopSummary,
    motor_command_to_dds_write_us: HopSummary,
    imu_to_motor_frame_us: LatencySummary,
    timesync_rtt_us: LatencySummary,
    event_loop: LoopSummary,
    /// Its OFFBOARD/arm sequence at exit (`active (armed, OFFBOARD)`, `failed: ...`).
    final_sequence: Option<String>,
    hands_off: bool,
    autopilot_peer: Option<String>,
    statustext: Option<serde_json::Value>,
    /// Its top-level counters (every unsigned integer field).
    #[serde(skip)]
    counters: BTreeMap<String, u64>,
}

impl BridgeTiming {
    pub(super) fn read(path: &Path) -> Option<BridgeTiming> {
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

impl UpReport {
    /// Adds the dead incarnations' counters (see [`Self::counters_dead_incarnations`])
    /// and the totals over all incarnations.
    pub fn add_dead_incarnations(&mut self, dead: BTreeMap<String, Vec<BTreeMap<String, u64>>>) {
        let mut all = self.counters.clone();
        for (process, incarnations) in &dead {
            let total = all.entry(process.clone()).or_default();
            for c in incarnations {
                for (k, v) in c {
                    *total.entry(k.clone()).or_insert(0) += v;
                }
            }
        }
        self.counters_all_incarnations = all;
        self.counters_dead_incarnations = dead;
    }
}

/// Facts of the run the report needs besides the summaries.
pub(super) struct RunFacts {
    pub(super) end: End,
    pub(super) prefix: String,
    pub(super) motor_path: MotorPath,
    pub(super) controller_trigger: ControllerTrigger,
    pub(super) autopilot: Option<AutopilotProtocol>,
    pub(super) armed_after_s: Option<f64>,
    pub(super) control_period_s: f64,
    pub(super) restarts: BTreeMap<String, u64>,
    /// The bridge's setting read from the kernel while it ran.
    pub(super) bridge_rt: Option<RtSummary>,
    pub(super) bridge_events: Vec<super::supervisor::BridgeEvent>,
}

#[allow(clippy::too_many_arguments)]
pub(super) fn build_report(
    opts: &UpOptions,
    run: RunFacts,
    summaries: BTreeMap<&'static str, NodeSummary>,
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
        controller_trigger,
        autopilot,
        armed_after_s,
        control_period_s,
        restarts,
        bridge_rt,
        bridge_events,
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
        timing.insert(
            BRIDGE.0.into(),
            LoopTiming {
                summary: b.event_loop,
                period_us: control_period_s * 1e6,
                ratio_p50: ratio(l.p50, baseline.wakeup_lateness_us.p50),
                ratio_p99: ratio(l.p99, baseline.wakeup_lateness_us.p99),
                rt: bridge_rt.clone().unwrap_or_default(),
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
        imu: hop("estimator", incline_runtime::msg::topics::IMU.name()),
        mocap: hop("estimator", incline_runtime::msg::topics::MOCAP.name()),
        estimate: hop("controller", incline_runtime::msg::topics::ESTIMATE.name()),
        motor_command: hop("sim", incline_runtime::msg::topics::MOTOR_COMMAND.name()),
        motor_command_to_udp: bridge
            .as_ref()
            .map(|b| b.motor_command_to_udp_send_us)
            .unwrap_or_default(),
        motor_command_to_dds_write: bridge
            .as_ref()
            .map(|b| b.motor_command_to_dds_write_us)
            .unwrap_or_default(),
        dds_write_to_standin_read: hop("sim", crate::nodes::sim::autopilot::ACTUATOR_MOTORS_HOP),
        timesync_rtt: bridge
            .as_ref()
            .map(|b| b.timesync_rtt_us)
            .unwrap_or_default(),
        imu_to_motor_frame: bridge
            .as_ref()
            .map(|b| b.imu_to_motor_frame_us)
            .unwrap_or_default(),
        imu_to_standin: summaries
            .get("sim")
            .and_then(|s| s.imu_to_standin_us)
            .unwrap_or_default(),
        end_to_end: summaries
            .get("sim")
            .and_then(|s| s.end_to_end_us)
            .unwrap_or_default(),
    };
    let bridge_sequence = bridge.as_ref().and_then(|b| b.final_sequence.clone());
    let bridge_hands_off = bridge.as_ref().is_some_and(|b| b.hands_off);
    let bridge_peer = bridge.as_ref().and_then(|b| b.autopilot_peer.clone());
    let autopilot_statustext = bridge.as_ref().and_then(|b| b.statustext.clone());
    let landed = outcome.landed;
    // A failure the restart policy recovered from does not fail the run.
    // The motors taken from the bridge (a pilot, PX4's failsafe) or killed by the
    // operator: the mission did not run to its end under incline's control.
    let taken_over = bridge_events.iter().any(|e| e.is_takeover());
    let killed = bridge_events.iter().any(|e| e.is_kill());
    let not_resumable = bridge_events.iter().any(|e| e.is_not_resumable());
    let ended = match end {
        End::Interrupted => end.name(),
        _ if killed => "killed",
        _ if taken_over => "taken_over",
        _ if not_resumable => "failed",
        _ => end.name(),
    };
    let success = end == End::Finished
        && !(taken_over || killed || not_resumable)
        && failures.iter().all(|f| f.recovered_after_ms.is_some())
        && abort_reason.is_none()
        && plant_reached_goal(opts.scenario, &outcome, true);
    UpReport {
        scenario: opts.scenario.name(),
        plant: "shm",
        motor_path: motor_path.name(),
        controller_trigger: controller_trigger.name(),
        autopilot: autopilot.map(AutopilotProtocol::name),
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
        ended,
        prefix,
        timing,
        baseline,
        latency_us,
        counters: summaries
            .iter()
            .map(|(n, s)| (n.to_string(), s.counters.clone()))
            .chain(bridge.map(|b| (BRIDGE.0.to_string(), b.counters)))
            .collect(),
        counters_dead_incarnations: BTreeMap::new(),
        counters_all_incarnations: BTreeMap::new(),
        failures,
        restarts: PROCESSES
            .iter()
            .chain((motor_path == MotorPath::Mavlink).then_some(&BRIDGE))
            .map(|(n, _)| (n.to_string(), restarts.get(*n).copied().unwrap_or(0)))
            .collect(),
        leftover_files: leftovers,
        recording: None,
        live: None,
        bridge_sequence,
        bridge_events,
        bridge_hands_off,
        bridge_peer,
        autopilot_statustext,
        operator: Vec::new(),
        interrupt: None,
        wire: None,
    }
}

/// The plant's part of a run's success, from the truth: landed (but a takeoff), and
/// lifted off (but a landing) into the tethered hover when `hover_phase` (the sim's
/// referee follows the controller's phase; the emulator's cannot see it on the wire,
/// where fly's watch of the controller's phases has it instead).
pub(super) fn plant_reached_goal(scenario: Scenario, outcome: &Outcome, hover_phase: bool) -> bool {
    (scenario == Scenario::Takeoff || outcome.landed)
        && (scenario == Scenario::Landing
            || outcome
                .takeoff
                .as_ref()
                .is_some_and(|t| (t.hovering || !hover_phase) && t.liftoff_time_s.is_some()))
}

/// The outcome and the timing table; the first line starts with `label`
/// (`incline up`, `incline fly`).
pub fn print_report(r: &UpReport, label: &str) {
    println!(
        "{label}: {} {} ({}, plant {}, motor path {}{}, controller on {}), {:.2} s mission time, {:.1} s wall",
        r.scenario,
        if r.success { "SUCCEEDED" } else { "FAILED" },
        r.ended,
        r.plant,
        r.motor_path,
        r.autopilot.map(|a| format!(" {a}")).unwrap_or_default(),
        r.controller_trigger,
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
    if let Some(i) = &r.interrupt {
        println!(
            "  {} at {:.2} s in {}: {}",
            i.by,
            i.at_s,
            i.phase.unwrap_or("?"),
            match (i.safe_state_reached, i.reached_at_s) {
                (true, Some(t)) => format!(
                    "safe state {} reached at {t:.2} s ({:.2} s later)",
                    i.final_phase.unwrap_or("?"),
                    t - i.at_s
                ),
                _ if i.phase == Some("motors_off") => "on the ground, motors off".into(),
                _ if i.cut_short => "a second interrupt stopped the wait".into(),
                _ => format!("safe state NOT reached within {:.1} s", i.bound_s),
            }
        );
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
    println!("real-time setting in effect (read back from the kernel, not the request)");
    for (name, t) in &r.timing {
        println!("  {:<18} {}", name, applied_line(&t.rt));
    }
    println!("  {:<18} {}", "baseline", applied_line(&b.rt));
    println!("latency (µs)                          hop p50    p99   sample→here p50    p99");
    let l = &r.latency_us;
    let dds = r.autopilot == Some("px4-dds");
    let mut rows = vec![
        ("imu → estimator", &l.imu),
        ("mocap → estimator", &l.mocap),
        ("estimate → controller", &l.estimate),
        ("motor command → sim", &l.motor_command),
    ];
    if dds {
        rows.push((
            "motor command → DDS write (bridge)",
            &l.motor_command_to_dds_write,
        ));
        rows.push(("DDS write → stand-in read", &l.dds_write_to_standin_read));
    } else {
        rows.push(("motor command → UDP (bridge)", &l.motor_command_to_udp));
    }
    for (name, h) in rows {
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
    if r.motor_path == "mavlink" && !dds {
        for (name, x) in [
            ("IMU sample → motor frame sent", &l.imu_to_motor_frame),
            ("IMU sample → stand-in received", &l.imu_to_standin),
        ] {
            println!(
                "  {name:<34} p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}  ({} samples)",
                x.p50, x.p99, x.p999, x.max, x.count
            );
        }
        println!(
            "  TIMESYNC round trip (bridge)       p50 {:.1}  p99 {:.1}  max {:.1}  ({} samples)",
            l.timesync_rtt.p50, l.timesync_rtt.p99, l.timesync_rtt.max, l.timesync_rtt.count
        );
    }
    if let Some(st) = &r.autopilot_statustext {
        let n = st.get("received").and_then(|x| x.as_u64()).unwrap_or(0);
        if n > 0 {
            let by = st
                .get("by_severity")
                .and_then(|x| x.as_object())
                .map(|o| {
                    o.iter()
                        .map(|(k, v)| format!("{k} {v}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                })
                .unwrap_or_default();
            println!("  autopilot STATUSTEXT: {n} ({by})");
        }
    }
    if let Some(rec) = &r.recording {
        println!("  recording {}", rec.summary_line());
    }
    if let Some(live) = &r.live {
        println!("  live view {}", live.summary_line());
    }
    if !r.leftover_files.is_empty() {
        println!("  WARNING: leftover iceoryx2 files: {:?}", r.leftover_files);
    }
}

/// One line of what a process ran with: policy and priority, nice, CPUs, locked
/// memory, dma latency (all as the kernel reported them).
pub fn applied_line(a: &RtSummary) -> String {
    let cpus = if a.cpus.is_empty() {
        "?".to_string()
    } else if a.cpus.len() == 1 {
        a.cpus[0].to_string()
    } else {
        format!("{} CPUs", a.cpus.len())
    };
    let dma = match a.dma_latency_us {
        Some(us) => format!("{us} µs{}", if a.dma_latency_held { " (held)" } else { "" }),
        None => "not held".into(),
    };
    let policy = if a.policy.is_empty() {
        "unknown"
    } else {
        a.policy.as_str()
    };
    format!(
        "{policy} prio {}, nice {}, CPU {cpus}, locked {} kB, dma latency {dma}{}",
        a.priority,
        a.nice,
        a.locked_kb,
        if a.warnings.is_empty() {
            String::new()
        } else {
            format!(" ({} refused)", a.warnings.len())
        }
    )
}
