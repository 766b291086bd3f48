//! `incline fly` (docs/design.md §6, issue 13): the stack beside a vehicle, no sim.
//! - processes: `mocap` (the motion-capture client, `incline-mocap`), `estimator`
//!   and `bridge` first; the bridge publishes the autopilot's HIGHRES_IMU on `imu`
//!   (the estimator's input) and the link status; the mocap client publishes the
//!   poses on `mocap`;
//! - pre-arm checks ([`prearm`]) read those topics in the launcher: the controller
//!   (whose commands are what the bridge arms on) is spawned only once every check
//!   passes, so nothing arms before; the launcher says which check it waits for, and
//!   one still failing after `--prearm-timeout` (default [`PREARM_TIMEOUT_S`]) is
//!   named and ends the run (exit 1);
//! - then as `incline up`: the controller holds the scenario's initial command, the
//!   bridge switches the autopilot to OFFBOARD and arms it, the launcher sends one
//!   `start` (the mission begins [`START_LEAD`] later), supervises with the same
//!   restart policy, and writes the same report keys; the mission's end comes from
//!   the controller's phases on `controller_status` ([`MissionWatch`]), not from a
//!   referee (fly has no truth: the touchdown figures are the emulator's or the
//!   lab's);
//! - `--record` taps the same topics as `up`'s recorder.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use incline_controller::{Phase, Scenario};
use incline_runtime::ipc::{Context, Subscriber};
use incline_runtime::msg::{topics, ControllerStatus, LinkStatus, MocapPose, StateEstimate};
use incline_runtime::rt::{self, monotonic_ns};

use super::report::{print_report, RunFacts};
use super::supervisor::{End, Supervisor};
use super::*;
use crate::config::Config;
use crate::nodes::summary::PhaseSpan;

pub mod prearm;

pub use prearm::{PrearmCheck, PrearmInputs, PrearmVerdict};

/// Every fly run's directory (and so its service prefix) starts with this.
pub const FLY_TAG: &str = "fly";
/// What fly's lines start with.
const LABEL: &str = "incline fly";
/// The processes started before the pre-arm checks: (name, binary).
pub const FIRST: [(&str, &str); 2] = [
    ("mocap", "incline-mocap"),
    ("estimator", "incline-estimator"),
];
/// Spawned once the pre-arm checks pass.
pub const CONTROLLER: (&str, &str) = ("controller", "incline-controller");
/// The checks must all pass within this long after everything was ready (default of
/// `--prearm-timeout`).
pub const PREARM_TIMEOUT_S: f64 = 20.0;
/// The mission starts this long after the autopilot was seen armed in OFFBOARD.
pub const START_LEAD: Duration = Duration::from_millis(50);

/// What `incline fly` was asked to do.
#[derive(Clone, Debug)]
pub struct FlyOptions {
    pub mission: Scenario,
    pub report: Option<PathBuf>,
    pub duration_s: Option<f64>,
    pub hlog_dir: Option<PathBuf>,
    pub record: Option<PathBuf>,
    pub restart: Option<RestartList>,
    /// Refuse to arm when the pre-arm checks have not all passed within this long, s.
    pub prearm_timeout_s: f64,
    /// What runs the controller's steps (`None`: [`ControllerTrigger::default`]).
    pub controller_trigger: Option<ControllerTrigger>,
    /// `--live`: serve the flight to Foxglove over WebSocket on this address.
    pub live: Option<String>,
}

/// The mission's progress from the controller's phases (mission time = launcher's
/// clock − mission start): when it ends and whether it reached its goal. The same
/// end conditions as the referee (`crate::referee::Referee::on_step`).
#[derive(Clone, Debug)]
pub struct MissionWatch {
    scenario: Scenario,
    observe_after_s: f64,
    hover_after_s: f64,
    abort_after_s: f64,
    phases: Vec<(Phase, f64, f64)>,
    end_at: Option<f64>,
}

impl MissionWatch {
    pub fn new(cfg: &Config, scenario: Scenario) -> MissionWatch {
        MissionWatch {
            scenario,
            observe_after_s: cfg.sim.observe_after_motors_off_s,
            hover_after_s: cfg.sim.hover_after_takeoff_s,
            abort_after_s: cfg.controller.abort_duration_s + 1.0,
            phases: Vec::new(),
            end_at: None,
        }
    }

    /// The controller's phase at mission time `t_s`; the new phase when it changed.
    pub fn on_phase(&mut self, t_s: f64, phase: Phase) -> Option<Phase> {
        if self.phases.last().map(|p| p.0) == Some(phase) {
            if let Some(last) = self.phases.last_mut() {
                last.2 = t_s;
            }
            return None;
        }
        if let Some(last) = self.phases.last_mut() {
            last.2 = t_s;
        }
        self.phases.push((phase, t_s, t_s));
        match phase {
            Phase::MotorsOff if self.scenario == Scenario::Landing => {
                self.end_at = Some(t_s + self.observe_after_s)
            }
            Phase::TetheredHover => self.end_at = Some(t_s + self.hover_after_s),
            Phase::Abort | Phase::FreeHover => self.end_at = Some(t_s + self.abort_after_s),
            _ => {}
        }
        Some(phase)
    }

    pub fn done(&self, t_s: f64) -> bool {
        self.end_at.is_some_and(|e| t_s >= e)
    }

    /// The mission reached its goal phase without an abort.
    pub fn reached_goal(&self) -> bool {
        let seen = |p: Phase| self.phases.iter().any(|x| x.0 == p);
        let aborted = seen(Phase::Abort) || seen(Phase::FreeHover);
        !aborted
            && match self.scenario {
                Scenario::Landing => seen(Phase::MotorsOff),
                Scenario::Takeoff => seen(Phase::TetheredHover),
                Scenario::Full => seen(Phase::MotorsOff) && seen(Phase::TetheredHover),
            }
    }

    pub fn landed(&self) -> bool {
        self.scenario != Scenario::Takeoff && self.phases.iter().any(|x| x.0 == Phase::MotorsOff)
    }

    pub fn phase_spans(&self) -> Vec<PhaseSpan> {
        self.phases
            .iter()
            .map(|&(p, start_s, end_s)| PhaseSpan {
                name: p.name().into(),
                start_s,
                end_s,
                ok: !matches!(p, Phase::Abort | Phase::FreeHover),
                reason: None,
            })
            .collect()
    }

    pub fn current(&self) -> Option<Phase> {
        self.phases.last().map(|p| p.0)
    }
}

/// The launcher's passive view of the run's topics (pre-arm checks, mission watch).
struct Taps {
    mocap: Subscriber<MocapPose>,
    estimate: Subscriber<StateEstimate>,
    link: Subscriber<LinkStatus>,
    status: Subscriber<ControllerStatus>,
    _ctx: Context,
}

impl Taps {
    fn open(prefix: &str) -> anyhow::Result<Taps> {
        let ctx = Context::with_name(prefix, "fly")?;
        Ok(Taps {
            mocap: ctx.passive_subscriber_for(topics::MOCAP, Duration::MAX)?,
            estimate: ctx.passive_subscriber_for(topics::ESTIMATE, Duration::MAX)?,
            link: ctx.passive_subscriber_for(topics::LINK_STATUS, Duration::MAX)?,
            status: ctx.passive_subscriber_for(topics::CONTROLLER_STATUS, Duration::MAX)?,
            _ctx: ctx,
        })
    }

    fn inputs(&mut self, now_ns: u64) -> PrearmInputs {
        let m = self.mocap.latest().ok().flatten().map(|f| f.msg);
        let e = self.estimate.latest().ok().flatten().map(|f| f.msg);
        let l = self.link.latest().ok().flatten().map(|f| f.msg);
        PrearmInputs {
            now_ns,
            mocap: m,
            mocap_received: self.mocap.received(),
            estimate: e,
            link: l,
        }
    }
}

/// Runs `incline fly`, prints the outcome and the timing table, writes the report.
pub fn main(cfg: &Config, opts: &FlyOptions) -> anyhow::Result<ExitCode> {
    // Only the bridge's address belongs to fly (sim.autopilot_url is the sim's, and
    // the emulator may hold it).
    let mut own = cfg.clone();
    own.sim.autopilot_url = "udpout:127.0.0.1:1".into();
    if let Err(e) = check_addresses(&own) {
        eprintln!("{LABEL}: {e}");
        return Ok(ExitCode::from(2));
    }
    let report = run(cfg, opts)?;
    print_report(&report, LABEL);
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
pub fn run(cfg: &Config, opts: &FlyOptions) -> anyhow::Result<UpReport> {
    let wall = Instant::now();
    rt::termination_flag();
    let scenario = opts.mission;
    let trigger = opts.controller_trigger.unwrap_or_default();
    let private = PrivateRun::create(FLY_TAG)?;
    let prefix = private.prefix.clone();
    let run_dir = private.dir.path().to_path_buf();
    let (live_server, live_sink) = start_live(opts.live.as_deref(), cfg, "incline fly")?;
    let config_path = run_dir.join("config.toml");
    let restartable = opts.restart.clone().map_or_else(restart_policy, |r| r.0);
    // Never bridge.auto_reengage on a vehicle (it would take the motors back).
    let mut run_cfg = cfg.clone();
    run_cfg.bridge.autopilot = AutopilotProtocol::Px4Mavlink;
    run_cfg.bridge.auto_reengage = false;
    run_cfg.validate()?;
    write_run_config(&config_path, &run_cfg, opts.hlog_dir.as_deref())?;
    let bins = bin_dir()?;
    // The interactive session's reader (issue 13) comes with `fly`'s own words.
    let mut sup = Supervisor::new(LABEL, &prefix, restartable, None);
    let node_args = NodeArgs {
        config: &config_path,
        prefix: &prefix,
        scenario,
        motor_path: MotorPath::Mavlink,
        trigger,
        hlog_dir: opts.hlog_dir.as_deref(),
    };
    for (name, bin) in FIRST {
        let summary_path = run_dir.join(format!("{name}.json"));
        let args = node_args.args(name, &summary_path);
        sup.spawn_node(name, &bins.join(bin), &args, summary_path)?;
    }
    // The autopilot's IMU is the estimator's.
    sup.spawn_bridge_node(&bins, &config_path, &run_dir, topics::IMU.name())?;
    sup.print_pids(&prefix);
    println!(
        "{LABEL}: mission {}; mocap {} (rigid body {}), autopilot {}",
        scenario.name(),
        cfg.mocap.source,
        cfg.mocap.rigid_body_id,
        cfg.bridge.autopilot_url
    );

    let mut end = wait_ready(&mut sup);
    let mut taps = Taps::open(&prefix)?;
    // Timer baseline while the estimator converges.
    let (base, base_end) = measure_baseline(&mut sup, cfg, end.is_none());
    end = end.or(base_end);

    // Pre-arm checks: nothing can arm before the controller exists.
    let checks = prearm::Prearm::new(cfg, scenario)?;
    if end.is_none() {
        println!("{LABEL}: pre-arm checks ...");
        let timeout = Duration::from_secs_f64(opts.prearm_timeout_s.max(0.0));
        let check_by = Instant::now() + timeout;
        let mut verdict = checks.check(&taps.inputs(monotonic_ns()));
        let mut waiting_on: Option<PrearmCheck> = None;
        end = supervise_until(&mut sup, |_| {
            verdict = checks.check(&taps.inputs(monotonic_ns()));
            // Say what it waits for whenever that changes.
            let first = verdict.0.iter().find(|(_, r)| r.is_err());
            if let Some((c, Err(why))) = first {
                if waiting_on != Some(*c) {
                    waiting_on = Some(*c);
                    println!("{LABEL}: waiting for pre-arm check {}: {why}", c.name());
                }
            }
            verdict.passed() || Instant::now() > check_by
        });
        if end.is_none() {
            match verdict.failed() {
                None => println!("{LABEL}: pre-arm checks passed: {}", verdict.summary()),
                Some(f) => {
                    println!(
                        "{LABEL}: refusing to arm after {:.1} s: {f}",
                        timeout.as_secs_f64()
                    );
                    sup.failures.push(Failure {
                        process: "fly".into(),
                        at_s: 0.0,
                        what: format!("pre-arm check failed: {f}"),
                        detected_after_ms: timeout.as_secs_f64() * 1e3,
                        recovered_after_ms: None,
                    });
                    end = Some(End::Failed);
                }
            }
        }
    }

    // The controller: its hold commands let the bridge arm.
    if end.is_none() {
        let summary_path = run_dir.join(format!("{}.json", CONTROLLER.0));
        let args = node_args.args(CONTROLLER.0, &summary_path);
        let pid = sup.spawn_node(CONTROLLER.0, &bins.join(CONTROLLER.1), &args, summary_path)?;
        println!("{LABEL}: controller pid {pid}");
        end = wait_ready(&mut sup);
    }
    let bridge_rt = sup.bridge_rt();

    // Armed in OFFBOARD (the bridge's sequence on the controller's hold commands).
    let armed_from = Instant::now();
    if end.is_none() {
        let arm_by = armed_from + ARM_TIMEOUT;
        let mut armed = false;
        end = supervise_until(&mut sup, |_| {
            armed = taps
                .link
                .latest()
                .ok()
                .flatten()
                .is_some_and(|l| l.msg.armed != 0 && l.msg.offboard != 0);
            armed || Instant::now() > arm_by
        });
        if end.is_none() && armed {
            let t = armed_from.elapsed().as_secs_f64();
            println!(
                "{LABEL}: autopilot armed in OFFBOARD {t:.2} s after the controller was ready"
            );
            sup.armed_after_s = Some(t);
        } else if end.is_none() {
            sup.failures.push(Failure {
                process: BRIDGE.0.into(),
                at_s: 0.0,
                what: format!(
                    "the autopilot was not armed in OFFBOARD within {} s",
                    ARM_TIMEOUT.as_secs()
                ),
                detected_after_ms: ARM_TIMEOUT.as_secs_f64() * 1e3,
                recovered_after_ms: None,
            });
            end = Some(End::Failed);
        }
    }

    // Run.
    let recorder = if end.is_none() && (opts.record.is_some() || live_sink.is_some()) {
        Some(spawn_recorder(
            &prefix,
            opts.record.as_deref(),
            live_sink,
            cfg,
            true,
        )?)
    } else {
        drop(live_sink);
        None
    };
    let mut watch = MissionWatch::new(cfg, scenario);
    if end.is_none() {
        // The mission clock starts START_LEAD from now (the warm-up is behind us:
        // the estimator converged on the held vehicle).
        let mission_start = monotonic_ns() + START_LEAD.as_nanos() as u64;
        let start_ns = mission_start.saturating_sub(mission_start_ns(cfg, 0));
        start_mission(&mut sup, cfg, recorder.as_ref(), start_ns);
        let mission_start = sup.mission_start_ns.unwrap_or(mission_start);
        println!("{LABEL}: {} started", scenario.name());
        let backstop_s = 30.0 + crate::world::max_mission_time_s(cfg, scenario);
        end = supervise_mission(&mut sup, |s| {
            let t = s.mission_time_s();
            if let Ok(Some(f)) = taps.status.take_new() {
                if let Some(p) = Phase::from_index(f.msg.phase) {
                    let ts =
                        (f.msg.header.sample_time_ns as i64 - mission_start as i64) as f64 * 1e-9;
                    if watch.on_phase(ts, p).is_some() {
                        println!("{LABEL}: t = {ts:.3} s  phase {}", p.name());
                    }
                }
            }
            if watch.done(t) {
                Some(End::Finished)
            } else if opts.duration_s.is_some_and(|d| t >= d) {
                Some(End::Duration)
            } else if t > backstop_s {
                Some(End::Timeout)
            } else {
                None
            }
        });
    }
    let end = end.unwrap_or(End::Failed);
    let mission_time_s = sup.mission_time_s();
    drop(taps);
    let facts = RunFacts {
        end,
        prefix,
        motor_path: MotorPath::Mavlink,
        controller_trigger: trigger,
        autopilot: Some(AutopilotProtocol::Px4Mavlink),
        armed_after_s: sup.armed_after_s,
        control_period_s: cfg.sim.control_period_s,
        restarts: BTreeMap::new(),
        bridge_rt,
        bridge_events: Vec::new(),
    };
    let up_opts = UpOptions {
        scenario,
        report: opts.report.clone(),
        duration_s: opts.duration_s,
        hlog_dir: opts.hlog_dir.clone(),
        record: opts.record.clone(),
        motor_path: Some(MotorPath::Mavlink),
        restart: None,
        live: opts.live.clone(),
        autopilot: Some(AutopilotProtocol::Px4Mavlink),
        controller_trigger: Some(trigger),
    };
    let mut report = finish_run(
        sup,
        private,
        recorder,
        &up_opts,
        facts,
        base,
        cfg,
        wall,
        move || live_server.map(|(server, addr)| crate::live::stop(server, &addr)),
    )?;
    // No referee here: success is the mission's own (goal phase reached, no abort,
    // no unrecovered failure); the truth figures stay empty.
    report.success = end == End::Finished
        && !matches!(report.ended, "taken_over" | "killed")
        && report
            .failures
            .iter()
            .all(|f| f.recovered_after_ms.is_some())
        && report.abort_reason.is_none()
        && watch.reached_goal();
    report.landed = watch.landed();
    report.phases = watch.phase_spans();
    report.sim_time_s = mission_time_s.max(0.0);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_watch_ends_a_landing_after_the_observation_and_an_abort_fails() {
        let cfg = Config::default();
        let mut w = MissionWatch::new(&cfg, Scenario::Landing);
        assert_eq!(w.on_phase(0.0, Phase::Hover), Some(Phase::Hover));
        assert_eq!(w.on_phase(0.1, Phase::Hover), None);
        w.on_phase(2.0, Phase::Land);
        w.on_phase(4.0, Phase::Settle);
        assert!(!w.done(100.0), "no end before the cut");
        w.on_phase(5.0, Phase::MotorsOff);
        let end = 5.0 + cfg.sim.observe_after_motors_off_s;
        assert!(!w.done(end - 0.01) && w.done(end));
        assert!(w.reached_goal() && w.landed());
        assert_eq!(w.phase_spans().len(), 4);
        let mut a = MissionWatch::new(&cfg, Scenario::Landing);
        a.on_phase(0.0, Phase::Hover);
        a.on_phase(1.0, Phase::Abort);
        assert!(a.done(1.0 + cfg.controller.abort_duration_s + 1.0));
        assert!(!a.reached_goal());
        let mut t = MissionWatch::new(&cfg, Scenario::Takeoff);
        t.on_phase(0.0, Phase::SpinUp);
        t.on_phase(1.0, Phase::Takeoff);
        assert!(!t.reached_goal());
        t.on_phase(3.0, Phase::TetheredHover);
        assert!(t.reached_goal() && !t.landed());
    }
}
