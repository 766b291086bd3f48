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
use incline_runtime::msg::{
    topics, ControllerStatus, LinkStatus, MocapPose, OperatorKind, StateEstimate,
};
use incline_runtime::rt::{self, monotonic_ns, RtApplied};

use super::operator::SessionCommand;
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
/// Ctrl-C during the mission waits at most this long for the abort's defined state:
/// the abort spline back to the hover plus [`MissionWatch`]'s 1 s hold after it, and
/// 4 s of margin (a touchdown in progress settles and stops the motors within it).
pub fn interrupt_bound_s(cfg: &Config) -> f64 {
    cfg.controller.abort_duration_s + 5.0
}

/// The mission starts this long after the autopilot was seen armed in OFFBOARD.
pub const START_LEAD: Duration = Duration::from_millis(50);

/// What `incline fly` was asked to do.
#[derive(Clone, Debug)]
pub struct FlyOptions {
    /// The scripted mission; `None`: the interactive session.
    pub mission: Option<Scenario>,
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
    /// The `MotorsOff` before a takeoff's spin-up lasts this long, s.
    wait_before_spin_up_s: f64,
    phases: Vec<(Phase, f64, f64)>,
    end_at: Option<f64>,
    /// Since when the controller commands the motors cut (`MotorsOff`, zero
    /// thrust), mission time; `None` while it commands thrust.
    cut_since_s: Option<f64>,
    /// The autopilot armed in OFFBOARD with its link up, as the bridge last reported.
    engaged: bool,
    /// Mission times of the spin-ups begun while the autopilot was not armed in
    /// OFFBOARD (their ramp ran on stopped rotors).
    unarmed_spin_ups: Vec<f64>,
}

impl MissionWatch {
    pub fn new(cfg: &Config, scenario: Scenario) -> MissionWatch {
        MissionWatch {
            scenario,
            observe_after_s: cfg.sim.observe_after_motors_off_s,
            hover_after_s: cfg.sim.hover_after_takeoff_s,
            abort_after_s: cfg.controller.abort_duration_s + 1.0,
            wait_before_spin_up_s: match scenario {
                Scenario::Full => cfg.controller.full_motors_off_s,
                _ => cfg.controller.motors_off_before_takeoff_s,
            },
            phases: Vec::new(),
            end_at: None,
            cut_since_s: None,
            engaged: false,
            unarmed_spin_ups: Vec::new(),
        }
    }

    /// The bridge's newest link status: the autopilot armed in OFFBOARD, link up.
    /// Call before the controller statuses it precedes.
    pub fn on_link(&mut self, engaged: bool) {
        self.engaged = engaged;
    }

    /// Why the mission cannot count as flown although its phases may say so: a
    /// spin-up began before the autopilot reported itself armed in OFFBOARD (the
    /// controller holds the spin-up until then, docs/design.md §4; this is fly's own
    /// check of it). `None`: every spin-up began armed.
    pub fn arming_failure(&self) -> Option<String> {
        self.unarmed_spin_ups.first().map(|t| {
            format!(
                "the spin-up at t = {t:.2} s began before the autopilot reported armed in OFFBOARD"
            )
        })
    }

    /// The controller's status at mission time `t_s`: its phase ([`MissionWatch::on_phase`])
    /// and commanded thrust. A ground abort (`MotorsOff` right after `SpinUp`, in a
    /// takeoff or the full maneuver) ends the mission 1 s after the motors are cut.
    pub fn on_status(&mut self, t_s: f64, phase: Phase, thrust_n: f64) -> Option<Phase> {
        let changed = self.on_phase(t_s, phase);
        if phase == Phase::MotorsOff && thrust_n == 0.0 {
            let cut = *self.cut_since_s.get_or_insert(t_s);
            let n = self.phases.len();
            let after_spin_up = n >= 2 && self.phases[n - 2].0 == Phase::SpinUp;
            if self.scenario != Scenario::Landing && after_spin_up && self.end_at.is_none() {
                self.end_at = Some(cut + 1.0);
            }
        } else {
            self.cut_since_s = None;
        }
        changed
    }

    /// The defined state of an abort on the ground before a takeoff (docs/design.md
    /// §5): the motors cut, and held cut 1 s past both the abort (`since_s`) and the
    /// moment the controller would have begun the spin-up had it ignored the abort.
    pub fn ground_safe(&self, t_s: f64, since_s: f64) -> bool {
        let (Some(cut), Some(&(Phase::MotorsOff, start, _))) =
            (self.cut_since_s, self.phases.last())
        else {
            return false;
        };
        if self.scenario == Scenario::Landing {
            return false;
        }
        let n = self.phases.len();
        let after_spin_up = n >= 2 && self.phases[n - 2].0 == Phase::SpinUp;
        let due = if after_spin_up {
            cut
        } else {
            start + self.wait_before_spin_up_s
        };
        t_s >= due.max(cut).max(since_s) + 1.0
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
        if phase == Phase::SpinUp && !self.engaged {
            self.unarmed_spin_ups.push(t_s);
        }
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
    let (mut report, _) = run_with(cfg, opts, FLY_TAG, None)?;
    report.plant = "external";
    Ok(report)
}

/// [`run`] in a run directory tagged `tag`; with `plant` (`up --plant wire`) its
/// emulator is started first, in the run, and must be ready (both servers bound)
/// before the stack's processes start; it is supervised like them (its death ends
/// the run), stopped with them, and its report is read before the run directory
/// goes.
pub(super) fn run_with(
    cfg: &Config,
    opts: &FlyOptions,
    tag: &str,
    plant: Option<&super::wire::WirePlant>,
) -> anyhow::Result<(UpReport, Option<super::wire::EmulatorReport>)> {
    let wall = Instant::now();
    let termination = rt::termination_flag();
    let trigger = opts.controller_trigger.unwrap_or_default();
    let private = PrivateRun::create(tag)?;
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
    // The operator's `abort`, `kill`, `reset` on stdin (see `launch::operator`), and
    // in the session its `land`, `takeoff`, `quit`.
    let mut operator = operator::Operator::new(
        &prefix,
        if opts.mission.is_some() {
            operator::spawn_stdin_reader()
        } else {
            operator::spawn_session_stdin_reader()
        },
    )?;
    operator.session_words = opts.mission.is_none();
    let mut sup = Supervisor::new(LABEL, &prefix, restartable, Some(operator));
    // The estimator's and the mocap client's scenario: the session's vehicle starts
    // on the tether like a landing.
    let first_scenario = opts.mission.unwrap_or(Scenario::Landing);
    let node_args = NodeArgs {
        config: &config_path,
        prefix: &prefix,
        scenario: first_scenario,
        motor_path: MotorPath::Mavlink,
        trigger,
        hlog_dir: opts.hlog_dir.as_deref(),
    };
    let mut end = None;
    let emulator_report = plant.map(|_| super::wire::WirePlant::report_path(&run_dir));
    if let Some(p) = plant {
        p.spawn(&mut sup, &run_dir, &config_path)?;
        end = wait_ready(&mut sup);
    }
    if end.is_none() {
        for (name, bin) in FIRST {
            let summary_path = run_dir.join(format!("{name}.json"));
            let args = node_args.args(name, &summary_path);
            sup.spawn_node(name, &bins.join(bin), &args, summary_path)?;
        }
        // The autopilot's IMU is the estimator's.
        sup.spawn_bridge_node(&bins, &config_path, &run_dir, topics::IMU.name())?;
    }
    sup.print_pids(&prefix);
    println!(
        "{LABEL}: {}; mocap {} (rigid body {}), autopilot {}",
        opts.mission
            .map_or("interactive session".to_string(), |m| format!(
                "mission {}",
                m.name()
            )),
        cfg.mocap.source,
        cfg.mocap.rigid_body_id,
        cfg.bridge.autopilot_url
    );

    if end.is_none() {
        end = wait_ready(&mut sup);
    }
    let taps = Taps::open(&prefix)?;
    // Timer baseline while the estimator converges.
    let (base, base_end) = measure_baseline(&mut sup, cfg, end.is_none());
    end = end.or(base_end);

    let mut fr = FlyRun {
        cfg,
        opts,
        sup,
        taps,
        bins,
        run_dir,
        config_path: config_path.clone(),
        trigger,
        termination,
        scenario: opts.mission,
        watch: None,
        interrupt: None,
        recorder: None,
        bridge_rt: None,
        goal_at_stop: None,
        next_status: Instant::now(),
        live_sink,
    };
    if end.is_none() {
        end = match opts.mission {
            Some(m) => match fr.prearm(m, true) {
                Prearmed::Passed => fr.fly(m, false),
                Prearmed::Refused => Some(End::Failed),
                Prearmed::Ended(e) => Some(e),
            },
            None => fr.session(),
        };
    }
    let end = end.unwrap_or(End::Failed);
    let FlyRun {
        mut sup,
        taps,
        scenario,
        watch,
        mut interrupt,
        recorder,
        bridge_rt,
        goal_at_stop,
        live_sink,
        ..
    } = fr;
    drop(live_sink);
    let mission_time_s = sup.mission_time_s();
    let watch = watch.unwrap_or_else(|| MissionWatch::new(cfg, first_scenario));
    if let Some(i) = interrupt.as_mut() {
        i.final_phase = watch.current().map(Phase::name);
    }
    drop(taps);
    let facts = RunFacts {
        end,
        prefix,
        motor_path: MotorPath::Mavlink,
        controller_trigger: trigger,
        autopilot: Some(AutopilotProtocol::Px4Mavlink),
        armed_after_s: sup.armed_after_s.take(),
        control_period_s: cfg.sim.control_period_s,
        restarts: BTreeMap::new(),
        bridge_rt,
        bridge_events: Vec::new(),
    };
    let up_opts = UpOptions {
        scenario: scenario.unwrap_or(first_scenario),
        report: opts.report.clone(),
        duration_s: opts.duration_s,
        hlog_dir: opts.hlog_dir.clone(),
        record: opts.record.clone(),
        motor_path: Some(MotorPath::Mavlink),
        restart: None,
        live: opts.live.clone(),
        autopilot: Some(AutopilotProtocol::Px4Mavlink),
        controller_trigger: Some(trigger),
        plant: if plant.is_some() {
            super::Plant::Wire
        } else {
            super::Plant::Shm
        },
    };
    // The emulator stopped with the others; its report before the directory goes.
    let mut emulator = None;
    let emulator_slot = &mut emulator;
    let mut report = finish_run(
        sup,
        private,
        recorder,
        &up_opts,
        facts,
        base,
        cfg,
        wall,
        move || {
            *emulator_slot = emulator_report
                .as_deref()
                .and_then(super::wire::EmulatorReport::read);
            live_server.map(|(server, addr)| crate::live::stop(server, &addr))
        },
    )?;
    // No referee here: success is the mission's own (goal phase reached, no abort,
    // no unrecovered failure); the truth figures stay empty. A session's `quit`
    // after the goal flies the abort to stop safely: the goal counts as of then.
    if let Some(what) = scenario.and(watch.arming_failure()) {
        println!("{LABEL}: {what}");
        report.failures.push(Failure {
            process: BRIDGE.0.into(),
            at_s: mission_time_s.max(0.0),
            what,
            detected_after_ms: 0.0,
            recovered_after_ms: None,
        });
    }
    let unrecovered = report
        .failures
        .iter()
        .any(|f| f.recovered_after_ms.is_none());
    let goal = match goal_at_stop {
        Some(g) => g,
        None => report.abort_reason.is_none() && watch.reached_goal(),
    };
    report.success = end == End::Finished
        && !matches!(report.ended, "taken_over" | "killed")
        && !unrecovered
        && (scenario.is_none() || goal);
    if scenario.is_none() {
        report.scenario = "none";
    }
    report.landed = watch.landed();
    report.phases = watch.phase_spans();
    report.sim_time_s = mission_time_s.max(0.0);
    report.interrupt = interrupt;
    Ok((report, emulator))
}

/// How the pre-arm checks came out.
enum Prearmed {
    Passed,
    /// A check still failed at the timeout (printed, and in `--mission` a failure).
    Refused,
    /// The run ended meanwhile (a death, Ctrl-C).
    Ended(End),
}

/// `incline fly` once its first processes are ready: the pre-arm checks, the
/// mission, the session.
struct FlyRun<'a> {
    cfg: &'a Config,
    opts: &'a FlyOptions,
    sup: Supervisor,
    taps: Taps,
    bins: PathBuf,
    run_dir: PathBuf,
    config_path: PathBuf,
    trigger: ControllerTrigger,
    termination: &'static std::sync::atomic::AtomicBool,
    /// The mission flown (the session's once `land`/`takeoff` passed its checks).
    scenario: Option<Scenario>,
    watch: Option<MissionWatch>,
    interrupt: Option<Interrupt>,
    recorder: Option<crate::recording::tap::RecorderHandle>,
    bridge_rt: Option<RtApplied>,
    /// The mission's goal was reached when the session's `quit` began the stop.
    goal_at_stop: Option<bool>,
    next_status: Instant,
    /// `--live`: the sink the recorder's tap feeds, handed to it at the mission start.
    live_sink: Option<crate::live::LiveSink>,
}

impl FlyRun<'_> {
    /// The pre-arm checks of `scenario`, waiting up to `--prearm-timeout` and saying
    /// which check it waits for; a refusal names the check (`fatal`: and is the run's
    /// failure).
    fn prearm(&mut self, scenario: Scenario, fatal: bool) -> Prearmed {
        let checks = match prearm::Prearm::new(self.cfg, scenario) {
            Ok(c) => c,
            Err(e) => {
                println!("{LABEL}: refusing to arm: {e}");
                return Prearmed::Refused;
            }
        };
        println!("{LABEL}: pre-arm checks ({}) ...", scenario.name());
        let timeout = Duration::from_secs_f64(self.opts.prearm_timeout_s.max(0.0));
        let check_by = Instant::now() + timeout;
        let taps = &mut self.taps;
        let mut verdict = checks.check(&taps.inputs(monotonic_ns()));
        let mut waiting_on: Option<PrearmCheck> = None;
        let end = supervise_until(&mut self.sup, |_| {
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
        if let Some(e) = end {
            return Prearmed::Ended(e);
        }
        match verdict.failed() {
            None => {
                println!("{LABEL}: pre-arm checks passed: {}", verdict.summary());
                Prearmed::Passed
            }
            Some(f) => {
                println!(
                    "{LABEL}: refusing to arm after {:.1} s: {f}",
                    timeout.as_secs_f64()
                );
                if fatal {
                    self.sup.failures.push(Failure {
                        process: "fly".into(),
                        at_s: 0.0,
                        what: format!("pre-arm check failed: {f}"),
                        detected_after_ms: timeout.as_secs_f64() * 1e3,
                        recovered_after_ms: None,
                    });
                }
                Prearmed::Refused
            }
        }
    }

    /// One line of the session's status: phase, link, mocap age, tension.
    fn status_line(&mut self) -> String {
        let now = monotonic_ns();
        let i = self.taps.inputs(now);
        let phase = self
            .watch
            .as_ref()
            .and_then(MissionWatch::current)
            .map_or("idle (nothing armed)", Phase::name);
        let link = match i.link {
            None => "no status".to_string(),
            Some(l) if l.last_heartbeat_ns == 0 => "no heartbeat".into(),
            Some(l) => format!(
                "{}{}{}, heartbeat {:.1} s ago",
                if l.link_lost != 0 { "LOST" } else { "up" },
                if l.armed != 0 {
                    ", armed"
                } else {
                    ", disarmed"
                },
                if l.offboard != 0 { ", OFFBOARD" } else { "" },
                now.saturating_sub(l.last_heartbeat_ns) as f64 * 1e-9
            ),
        };
        let mocap = match i.mocap {
            None => "none".to_string(),
            Some(m) => format!(
                "{:.0} ms",
                now.saturating_sub(m.header.sample_time_ns) as f64 * 1e-6
            ),
        };
        let tension = i
            .estimate
            .map_or("?".to_string(), |e| format!("{:.2} N", e.tension_n));
        format!("{LABEL}: status: phase {phase}; link {link}; mocap age {mocap}; tension {tension}")
    }

    /// The status line once a second.
    fn status_tick(&mut self) {
        if Instant::now() >= self.next_status {
            self.next_status = Instant::now() + Duration::from_secs(1);
            println!("{}", self.status_line());
        }
    }

    /// The session's commands typed since the last call.
    fn session_commands(&mut self) -> Vec<SessionCommand> {
        self.sup
            .operator
            .as_mut()
            .map(|o| o.take_session())
            .unwrap_or_default()
    }

    /// The interactive session (no `--mission`): the status once a second; `land` or
    /// `takeoff` runs that mission once its pre-arm checks pass (a refusal names the
    /// check and the session goes on); `quit`, or Ctrl-C, ends it (see [`FlyRun::fly`]
    /// once a mission runs).
    fn session(&mut self) -> Option<End> {
        println!(
            "{LABEL}: interactive session: type land, takeoff, abort, quit (also reset, kill); nothing arms before a mission's pre-arm checks pass"
        );
        loop {
            if !self.sup.poll(POLL) {
                return Some(End::Failed);
            }
            if rt::termination_requested() {
                // Nothing is armed: stop at once.
                return Some(End::Interrupted);
            }
            self.status_tick();
            for c in self.session_commands() {
                let scenario = match c {
                    SessionCommand::Quit => {
                        println!("{LABEL}: quit: nothing armed; stopping");
                        return Some(End::Finished);
                    }
                    SessionCommand::Land => Scenario::Landing,
                    SessionCommand::Takeoff => Scenario::Takeoff,
                };
                match self.prearm(scenario, false) {
                    Prearmed::Passed => return self.fly(scenario, true),
                    Prearmed::Refused => {
                        println!("{LABEL}: {} refused; the session goes on", c.word())
                    }
                    Prearmed::Ended(e) => return Some(e),
                }
            }
        }
    }

    /// The mission `scenario`: the controller (whose hold commands the bridge arms
    /// on), armed in OFFBOARD, `start`, supervised until the watch's end (`--mission`)
    /// or the session's `quit`. Ctrl-C (and `quit` in flight) publishes the
    /// mission's abort and waits, bounded, for its defined state.
    fn fly(&mut self, scenario: Scenario, session: bool) -> Option<End> {
        let cfg = self.cfg;
        self.scenario = Some(scenario);
        let summary_path = self.run_dir.join(format!("{}.json", CONTROLLER.0));
        let args = NodeArgs {
            config: &self.config_path,
            prefix: &self.sup.prefix.clone(),
            scenario,
            motor_path: MotorPath::Mavlink,
            trigger: self.trigger,
            hlog_dir: self.opts.hlog_dir.as_deref(),
        }
        .args(CONTROLLER.0, &summary_path);
        let pid = match self.sup.spawn_node(
            CONTROLLER.0,
            &self.bins.join(CONTROLLER.1),
            &args,
            summary_path,
        ) {
            Ok(pid) => pid,
            Err(e) => {
                println!("{LABEL}: starting the controller: {e:#}");
                return Some(End::Failed);
            }
        };
        println!("{LABEL}: controller pid {pid}");
        if let Some(e) = wait_ready(&mut self.sup) {
            return Some(e);
        }
        self.bridge_rt = self.sup.bridge_rt();

        // Armed in OFFBOARD (the bridge's sequence on the controller's hold commands;
        // a takeoff's hold is armed at idle on the ground, as PX4 arms).
        let armed_from = Instant::now();
        let arm_by = armed_from + ARM_TIMEOUT;
        let mut armed = false;
        let link = &mut self.taps.link;
        if let Some(e) = supervise_until(&mut self.sup, |_| {
            armed = link
                .latest()
                .ok()
                .flatten()
                .is_some_and(|l| l.msg.armed != 0 && l.msg.offboard != 0);
            armed || Instant::now() > arm_by
        }) {
            return Some(e);
        }
        if !armed {
            self.sup.failures.push(Failure {
                process: BRIDGE.0.into(),
                at_s: 0.0,
                what: format!(
                    "the autopilot was not armed in OFFBOARD within {} s",
                    ARM_TIMEOUT.as_secs()
                ),
                detected_after_ms: ARM_TIMEOUT.as_secs_f64() * 1e3,
                recovered_after_ms: None,
            });
            return Some(End::Failed);
        }
        let t = armed_from.elapsed().as_secs_f64();
        println!("{LABEL}: autopilot armed in OFFBOARD {t:.2} s after the controller was ready");
        self.sup.armed_after_s = Some(t);

        // Run.
        if self.opts.record.is_some() || self.live_sink.is_some() {
            match spawn_recorder(
                &self.sup.prefix.clone(),
                self.opts.record.as_deref(),
                self.live_sink.take(),
                cfg,
                true,
            ) {
                Ok(r) => self.recorder = Some(r),
                Err(e) => {
                    println!("{LABEL}: starting the recorder: {e:#}");
                    return Some(End::Failed);
                }
            }
        }
        self.watch = Some(MissionWatch::new(cfg, scenario));
        // The mission clock starts START_LEAD from now (the warm-up is behind us:
        // the estimator converged on the held vehicle).
        let mission_start = monotonic_ns() + START_LEAD.as_nanos() as u64;
        let start_ns = mission_start.saturating_sub(mission_start_ns(cfg, 0));
        start_mission(&mut self.sup, cfg, self.recorder.as_ref(), start_ns);
        let mission_start = self.sup.mission_start_ns.unwrap_or(mission_start);
        println!("{LABEL}: {} started", scenario.name());
        let backstop_s = 30.0 + crate::world::max_mission_time_s(cfg, scenario);
        let bound_s = interrupt_bound_s(cfg);
        let mut goal_said = false;
        loop {
            if !self.sup.poll(POLL) || !self.sup.restart_pending() {
                return Some(End::Failed);
            }
            let t = self.sup.mission_time_s();
            let watch = self.watch.as_mut().expect("set above");
            if let Ok(Some(l)) = self.taps.link.latest() {
                let l = l.msg;
                watch.on_link(l.armed != 0 && l.offboard != 0 && l.link_lost == 0);
            }
            if let Ok(Some(f)) = self.taps.status.take_new() {
                if let Some(p) = Phase::from_index(f.msg.phase) {
                    let ts =
                        (f.msg.header.sample_time_ns as i64 - mission_start as i64) as f64 * 1e-9;
                    if watch.on_status(ts, p, f.msg.thrust_n).is_some() {
                        println!("{LABEL}: t = {ts:.3} s  phase {}", p.name());
                    }
                }
            }
            let done = watch.done(t);
            let phase = watch.current();
            // A stop asked for: Ctrl-C (a second one stops now), or the session's quit.
            let mut stop_by: Option<&'static str> = None;
            if rt::termination_requested() {
                if let Some(i) = self.interrupt.as_mut() {
                    println!("{LABEL}: second interrupt; stopping now");
                    i.cut_short = true;
                    return Some(End::Interrupted);
                }
                self.termination
                    .store(false, std::sync::atomic::Ordering::SeqCst);
                stop_by = Some("ctrl-c");
            }
            if session {
                self.status_tick();
                for c in self.session_commands() {
                    match c {
                        SessionCommand::Quit if self.interrupt.is_none() => stop_by = Some("quit"),
                        SessionCommand::Quit => {}
                        other => println!(
                            "{LABEL}: {} ignored: the {} mission runs (one per session; quit ends it)",
                            other.word(),
                            scenario.name()
                        ),
                    }
                }
                if done && !goal_said {
                    goal_said = true;
                    println!(
                        "{LABEL}: the {} mission is done (phase {}); quit ends the session",
                        scenario.name(),
                        phase.map_or("?", Phase::name)
                    );
                }
            }
            if let Some(by) = stop_by {
                let ended = if by == "quit" {
                    End::Finished
                } else {
                    End::Interrupted
                };
                if by == "quit" {
                    let w = self.watch.as_ref().expect("set above");
                    self.goal_at_stop = Some(w.reached_goal());
                }
                self.interrupt = Some(Interrupt {
                    by,
                    at_s: t,
                    phase: phase.map(Phase::name),
                    final_phase: None,
                    safe_state_reached: false,
                    reached_at_s: None,
                    bound_s,
                    cut_short: false,
                });
                if phase == Some(Phase::MotorsOff) && scenario == Scenario::Landing {
                    // Landed with the motors off: that is the safe state. (Before a
                    // takeoff the controller is told: it must not spin up.)
                    println!("{LABEL}: {by} on the ground with the motors off; stopping");
                    if let Some(i) = self.interrupt.as_mut() {
                        i.safe_state_reached = true;
                        i.reached_at_s = Some(t);
                    }
                    return Some(ended);
                }
                if let Some(op) = self.sup.operator.as_mut() {
                    op.publish(OperatorKind::Abort, t, by);
                }
                if matches!(phase, Some(Phase::SpinUp | Phase::MotorsOff)) {
                    println!(
                        "{LABEL}: {by}: on the ground before liftoff: no takeoff; the spin-up ramps down and the motors are cut, stopping within {bound_s:.1} s; interrupt again to stop at once"
                    );
                } else {
                    println!(
                        "{LABEL}: {by}: flying the mission's abort (back to the tethered hover; after the touchdown the landing ends with the motors off), stopping within {bound_s:.1} s; interrupt again to stop at once"
                    );
                }
            }
            if let Some(i) = self.interrupt.as_mut() {
                let ended = if i.by == "quit" {
                    End::Finished
                } else {
                    End::Interrupted
                };
                let w = self.watch.as_ref().expect("set above");
                // The defined state: the abort held past its spline, or the landing's
                // motors off plus its observation.
                // Or, on the ground before liftoff, the motors cut and kept cut.
                let safe = (w.done(t)
                    && matches!(
                        w.current(),
                        Some(Phase::Abort | Phase::FreeHover | Phase::MotorsOff)
                    ))
                    || w.ground_safe(t, i.at_s);
                if safe {
                    i.safe_state_reached = true;
                    i.reached_at_s = Some(t);
                    println!(
                        "{LABEL}: safe state reached at t = {t:.2} s ({}, {:.2} s after the {}); stopping",
                        w.current().map_or("?", Phase::name),
                        t - i.at_s,
                        i.by
                    );
                    return Some(ended);
                }
                if t > i.at_s + bound_s {
                    println!(
                        "{LABEL}: the abort did not reach its defined state within {bound_s:.1} s; stopping"
                    );
                    let by = i.by;
                    self.sup.failures.push(Failure {
                        process: "fly".into(),
                        at_s: t,
                        what: format!(
                            "{by}: the abort did not reach its defined state within {bound_s:.1} s"
                        ),
                        detected_after_ms: bound_s * 1e3,
                        recovered_after_ms: None,
                    });
                    return Some(ended);
                }
                continue;
            }
            if done && !session {
                return Some(End::Finished);
            }
            if self.opts.duration_s.is_some_and(|d| t >= d) {
                return Some(End::Duration);
            }
            if t > backstop_s && !session {
                return Some(End::Timeout);
            }
        }
    }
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
        t.on_link(true);
        t.on_phase(0.0, Phase::SpinUp);
        t.on_phase(1.0, Phase::Takeoff);
        assert!(!t.reached_goal());
        t.on_phase(3.0, Phase::TetheredHover);
        assert!(t.reached_goal() && !t.landed());
    }

    #[test]
    fn a_ground_abort_is_safe_once_the_motors_stay_cut_past_the_spin_up_it_stopped() {
        let cfg = Config::default();
        let wait = cfg.controller.motors_off_before_takeoff_s;
        // In the spin-up: the ramp down (thrust), the cut, 1 s held.
        let mut w = MissionWatch::new(&cfg, Scenario::Takeoff);
        w.on_status(0.0, Phase::MotorsOff, 0.3);
        w.on_status(wait, Phase::SpinUp, 0.3);
        w.on_status(1.0, Phase::SpinUp, 5.0);
        w.on_status(1.002, Phase::MotorsOff, 4.9);
        assert!(
            !w.ground_safe(1.5, 1.0) && !w.done(1.5),
            "still ramping down"
        );
        w.on_status(1.5, Phase::MotorsOff, 0.0);
        assert!(!w.ground_safe(2.49, 1.0) && w.ground_safe(2.5, 1.0));
        assert!(!w.done(2.49) && w.done(2.5) && !w.reached_goal());
        // Before the spin-up: safe only past the moment it would have begun.
        let mut b = MissionWatch::new(&cfg, Scenario::Takeoff);
        b.on_status(0.0, Phase::MotorsOff, 0.3);
        b.on_status(0.1, Phase::MotorsOff, 0.0);
        assert!(!b.ground_safe(1.0, 0.05));
        assert!(b.ground_safe(wait + 1.0, 0.05));
        // A controller that ignored it spins up: not safe.
        b.on_link(true);
        b.on_status(wait + 1.0, Phase::SpinUp, 0.5);
        assert!(!b.ground_safe(wait + 3.0, 0.05));
        // A landing's motors off is its own end, not this rule.
        let mut l = MissionWatch::new(&cfg, Scenario::Landing);
        l.on_status(0.0, Phase::MotorsOff, 0.0);
        assert!(!l.ground_safe(10.0, 0.0));
    }

    #[test]
    fn a_mission_counts_only_if_the_autopilot_was_armed_before_each_spin_up() {
        let cfg = Config::default();
        let fly = |armed_at_spin_up: bool| {
            let mut w = MissionWatch::new(&cfg, Scenario::Full);
            w.on_link(true);
            w.on_status(0.0, Phase::Hover, 9.0);
            w.on_status(5.0, Phase::Land, 9.0);
            w.on_status(9.0, Phase::Settle, 5.0);
            w.on_status(10.0, Phase::MotorsOff, 0.0);
            // The landing's cut: the autopilot disarms; the wait re-arms at idle.
            w.on_link(false);
            w.on_status(11.5, Phase::MotorsOff, 0.0);
            w.on_status(12.0, Phase::MotorsOff, 0.3);
            w.on_link(armed_at_spin_up);
            w.on_status(13.5, Phase::SpinUp, 0.3);
            w.on_link(true);
            w.on_status(15.0, Phase::Takeoff, 9.0);
            w.on_status(18.0, Phase::TetheredHover, 9.0);
            w
        };
        let ok = fly(true);
        assert!(ok.reached_goal() && ok.arming_failure().is_none());
        // Armed only after the spin-up had begun: the phases reach the goal, the
        // check does not let it count.
        let late = fly(false);
        assert!(late.reached_goal());
        let why = late.arming_failure().expect("a spin-up began unarmed");
        assert!(
            why.contains("t = 13.50 s") && why.contains("armed in OFFBOARD"),
            "{why}"
        );
        // Never armed at all: the takeoff's spin-up fails the check too.
        let mut t = MissionWatch::new(&cfg, Scenario::Takeoff);
        t.on_status(0.0, Phase::MotorsOff, 0.3);
        t.on_status(0.5, Phase::SpinUp, 0.3);
        assert!(t.arming_failure().is_some());
    }
}
