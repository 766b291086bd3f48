//! `incline-controller`: the 500 Hz law as its own real-time process (docs/design.md §5).
//! The controller comes from [`World`]. Two triggers (`--controller-trigger`):
//! - `estimate` (default, [`ControllerNode::on_estimates_until`]): it sleeps on the
//!   estimate topic's event and steps the law on every estimate in arrival order (the
//!   command of the newest is published; an older one of the same wake-up counts as
//!   superseded); the deadline is one control period after the last step plus half a
//!   period of arrival jitter ([`DEADLINE_SLACK`]): no estimate by then, and the timer's
//!   stale handling runs at the deadline, then every period until estimates return;
//! - `timer` ([`ControllerNode::tick`]): a `PeriodicLoop` at `sim.control_period_s`,
//!   phased `--phase-us` after the IMU instants so a fresh estimate is waiting, stepping
//!   on the newest estimate (two between ticks: the older is never stepped on);
//! - a step: mission time = the estimate's sample time − mission start → step the law →
//!   reject a non-finite output → publish the command stamped with the estimate's
//!   sample time, then the status;
//! - stale estimate (older than [`ESTIMATE_TIMEOUT`]): the last command is held for
//!   [`HOLD_ON_STALE`], then, on the shm path, the rotors are commanded stopped; on
//!   the MAVLink path the controller goes silent instead (no command at all), so the
//!   bridge's watchdog applies its configured failsafe and the autopilot's offboard
//!   loss (PX4 `COM_OF_LOSS_T`) follows if the outage lasts: a stop command there is
//!   `armed = 0`, a non-forced disarm PX4 refuses in the air while the bridge sends
//!   zero throttle (an emulate + fly landing starved of IMU for 224 ms fell from
//!   the tether that way: touchdown 428 mm, 129°); all counted;
//! - `estimates_missed` (summary counter): estimates of the mission (sample time from
//!   the first step's IMU instant on) the law never stepped on: sequence gaps plus,
//!   with the timer, estimates superseded between two ticks;
//! - MAVLink path: from `ready` to the mission's first tick it publishes the
//!   scenario's initial command ([`ControllerNode::hold_tick`]) so the bridge can arm;
//!   in the mission the bridge's `link_status` (armed in OFFBOARD, link up) is handed
//!   to the law before each step, so a spin-up begins only on an armed autopilot
//!   (`Controller::set_autopilot_armed`, docs/design.md §4);
//! - nothing in the loop allocates, logs or blocks.

use std::time::Duration;

use incline_controller::{Controller, Phase, Scenario};
use incline_runtime::ipc::{Context, Publisher, Subscriber};
use incline_runtime::msg::{
    ControllerStatus, Header, LinkStatus, MotorCommand, OperatorCommand, OperatorKind,
    StateEstimate,
};
use incline_runtime::rt::{monotonic_ns, PeriodicLoop, Tick};
use incline_runtime::stats::{HopLatency, LoopStats};

use super::lifecycle::{
    announce, mission_start_ns, ControllerTrigger, LauncherCommands, Lifecycle, MotorPath,
    NodeArgs, NodeError,
};
use super::summary::{NodeSummary, RtSummary};
use crate::config::Config;
use crate::world::{estimate_state, tethered_flight, World};
use incline_runtime::msg::topics;

/// An estimate older than this (by its publish time) is stale.
pub const ESTIMATE_TIMEOUT: Duration = Duration::from_millis(20);
/// How long the last command is held on a stale estimate before the rotors stop.
pub const HOLD_ON_STALE: Duration = Duration::from_millis(100);
/// `--controller-trigger estimate`: the deadline is the control period after the last
/// step plus this fraction of a period (the estimator's arrival jitter), so a slightly
/// late estimate is stepped on instead of a stale-handling tick just before it.
pub const DEADLINE_SLACK: f64 = 0.5;

/// What one control period produced: the command to publish (none before the
/// first estimate) and, after it, the reference behind it.
#[derive(Clone, Copy, Debug, Default)]
pub struct ControlStep {
    pub command: Option<MotorCommand>,
    pub status: Option<ControllerStatus>,
}

/// Counters of [`ControllerLogic`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ControllerCounters {
    pub stale_ticks: u64,
    /// Times the estimates went stale (a run of stale ticks counts once).
    pub stale_episodes: u64,
    pub stopped_on_stale_ticks: u64,
    /// MAVLink path: stale ticks past the hold that published nothing.
    pub silent_on_stale_ticks: u64,
    pub reused_estimates: u64,
    pub rejected_nonfinite: u64,
    pub hold_ticks: u64,
    /// Estimates of the mission (see [`ControllerLogic::note_estimate`]) that arrived.
    pub mission_estimates: u64,
    /// ... that the law stepped on when they were new.
    pub estimates_stepped: u64,
    /// ... lost to sequence gaps (overwritten or published while nobody listened).
    pub estimates_lost: u64,
    /// ... superseded by a newer one before a timer tick (never stepped on).
    pub estimates_skipped: u64,
    /// Estimate trigger: stepped, but a newer estimate of the same wake-up was stepped
    /// right after, so only the newer command was published.
    pub commands_superseded: u64,
    /// Estimate trigger: deadlines that passed without an estimate (stale handling ran).
    pub deadlines_expired: u64,
}

impl ControllerCounters {
    /// Estimates of the mission the law never stepped on.
    pub fn estimates_missed(&self) -> u64 {
        self.estimates_lost + self.estimates_skipped
    }
}

/// The controller process without its ports: estimates and times in, commands out.
#[derive(Debug)]
pub struct ControllerLogic {
    ctl: Controller,
    mission_start_ns: u64,
    last_cmd: MotorCommand,
    /// Published before the mission starts on the MAVLink path.
    hold_cmd: MotorCommand,
    stale_since_ns: Option<u64>,
    /// MAVLink path: past [`HOLD_ON_STALE`] publish nothing (see the module docs).
    silent_on_stale: bool,
    counters: ControllerCounters,
    /// Estimates sampled before this are the warm-up's: not counted, not stepped by the
    /// estimate trigger.
    gate_ns: u64,
    last_seq: u64,
}

impl ControllerLogic {
    /// The believed controller of `world` (`resume`: a restarted controller, see
    /// `Controller::resuming`); its hold command is the plant's initial state.
    pub fn new(world: World, resume: bool, mission_start_ns: u64) -> ControllerLogic {
        let scenario = world.scenario;
        let s0 = *world.initial_state();
        let ctl = if resume {
            world.controller.resuming()
        } else {
            world.controller
        };
        let flying = scenario.starts_flying();
        let hold_cmd = MotorCommand {
            rotor_speed_radps: if flying {
                s0.rotor_speed_radps
            } else {
                [0.0; 4]
            },
            // A takeoff waits on the ground armed at idle (the controller's first
            // phase, see `Controller::step`): the bridge arms before the mission.
            armed: u8::from(flying || scenario == Scenario::Takeoff),
            phase: scenario.initial_phase() as u8,
            hold: 1,
            ..Default::default()
        };
        ControllerLogic {
            ctl,
            mission_start_ns,
            last_cmd: MotorCommand::default(),
            hold_cmd,
            stale_since_ns: None,
            silent_on_stale: false,
            counters: ControllerCounters::default(),
            gate_ns: 0,
            last_seq: 0,
        }
    }

    /// MAVLink path (`true`): an estimate outage past [`HOLD_ON_STALE`] stops the
    /// commands instead of commanding the rotors stopped; the bridge's watchdog and
    /// the autopilot's offboard-loss failsafe take it from there, and the commands
    /// resume with the estimates (the bridge forwards them while it is engaged).
    pub fn set_silent_on_stale(&mut self, silent: bool) {
        self.silent_on_stale = silent;
    }

    /// Estimates sampled from `gate_ns` on belong to the mission (the IMU instant of
    /// the first control step).
    pub fn set_gate_ns(&mut self, gate_ns: u64) {
        self.gate_ns = gate_ns;
    }

    /// Books one received estimate (call for each, in arrival order): true when it
    /// belongs to the mission; counts the sequence gaps since the previous one.
    pub fn note_estimate(&mut self, e: &StateEstimate) -> bool {
        if e.header.sample_time_ns < self.gate_ns {
            return false;
        }
        let seq = e.header.seq;
        // A restarted estimator begins its sequence again: no gap.
        if self.last_seq != 0 && seq > self.last_seq + 1 {
            self.counters.estimates_lost += seq - self.last_seq - 1;
        }
        self.last_seq = seq;
        self.counters.mission_estimates += 1;
        true
    }

    /// A timer tick found `new_in_mission` mission estimates since the previous one
    /// and stepped on the newest (`stepped`): the others are skipped.
    pub fn note_timer_tick(&mut self, new_in_mission: u64, stepped: bool) {
        let stepped = u64::from(stepped && new_in_mission > 0);
        self.counters.estimates_stepped += stepped;
        self.counters.estimates_skipped += new_in_mission - stepped;
    }

    /// The estimate trigger: one control step on the new mission estimate `e`,
    /// woken at `woke_ns`.
    pub fn on_estimate(&mut self, woke_ns: u64, e: &StateEstimate) -> ControlStep {
        self.counters.estimates_stepped += 1;
        self.on_tick(woke_ns, Some(e), true)
    }

    /// One control period woken at `woke_ns` with the newest fresh estimate (`None`:
    /// stale or none; `is_new`: not seen at an earlier tick). Never allocates.
    pub fn on_tick(
        &mut self,
        woke_ns: u64,
        estimate: Option<&StateEstimate>,
        is_new: bool,
    ) -> ControlStep {
        let mut status = None;
        let cmd = match estimate {
            Some(e) => {
                self.stale_since_ns = None;
                if !is_new {
                    self.counters.reused_estimates += 1;
                }
                let sample = e.header.sample_time_ns;
                let t_s = (sample as i64 - self.mission_start_ns as i64) as f64 * 1e-9;
                self.ctl.set_mocap_age(e.mocap_age_s());
                let out = self.ctl.step(&estimate_state(e, t_s));
                let r = &out.reference;
                status = Some(ControllerStatus {
                    header: Header {
                        sample_time_ns: sample,
                        ..Default::default()
                    },
                    q_rad: r.q.into(),
                    q_dot_radps: r.q_dot.into(),
                    q_ddot_radps2: r.q_ddot.into(),
                    theta_a_rad: r.theta_a_rad,
                    yaw_rad: r.yaw_rad,
                    thrust_n: out.thrust_n,
                    nominal_tension_n: out.nominal_tension_n,
                    phase: out.phase as u8,
                    tethered: u8::from(tethered_flight(out.phase)),
                    _pad: [0; 6],
                });
                if out.rotor_speed_radps.iter().all(|w| w.is_finite()) {
                    MotorCommand {
                        header: Header {
                            sample_time_ns: sample,
                            ..Default::default()
                        },
                        rotor_speed_radps: out.rotor_speed_radps,
                        armed: u8::from(out.armed),
                        phase: out.phase as u8,
                        hold: 0,
                        _pad: [0; 5],
                    }
                } else {
                    self.counters.rejected_nonfinite += 1;
                    self.last_cmd
                }
            }
            None => {
                self.counters.stale_ticks += 1;
                self.counters.stale_episodes += u64::from(self.stale_since_ns.is_none());
                let since = *self.stale_since_ns.get_or_insert(woke_ns);
                let expired = woke_ns.saturating_sub(since) > HOLD_ON_STALE.as_nanos() as u64;
                if expired && self.silent_on_stale {
                    self.counters.silent_on_stale_ticks += 1;
                    return ControlStep::default();
                }
                if expired {
                    self.counters.stopped_on_stale_ticks += 1;
                    MotorCommand {
                        rotor_speed_radps: [0.0; 4],
                        armed: 0,
                        ..self.last_cmd
                    }
                } else {
                    self.last_cmd
                }
            }
        };
        // Before the first estimate there is nothing to hold: publish nothing.
        let command = (cmd.header.sample_time_ns != 0).then(|| {
            self.last_cmd = cmd;
            cmd
        });
        ControlStep { command, status }
    }

    /// Before the mission (MAVLink path): the scenario's initial command stamped
    /// `woke_ns`; the law is not stepped.
    pub fn hold_command(&mut self, woke_ns: u64) -> MotorCommand {
        self.counters.hold_ticks += 1;
        MotorCommand {
            header: Header {
                sample_time_ns: woke_ns,
                ..Default::default()
            },
            ..self.hold_cmd
        }
    }

    pub fn set_mission_start_ns(&mut self, t_ns: u64) {
        self.mission_start_ns = t_ns;
    }

    pub fn mission_start_ns(&self) -> u64 {
        self.mission_start_ns
    }

    pub fn controller(&self) -> &Controller {
        &self.ctl
    }

    /// The autopilot armed in OFFBOARD as the bridge reports it (`None`: not known,
    /// e.g. the shared-memory plant; see `Controller::set_autopilot_armed`).
    pub fn set_autopilot_armed(&mut self, armed: Option<bool>) {
        self.ctl.set_autopilot_armed(armed);
    }

    /// The operator's abort (see `Controller::request_abort`).
    pub fn request_abort(&mut self) {
        self.ctl.request_abort();
    }

    pub fn counters(&self) -> ControllerCounters {
        self.counters
    }

    /// `phase_ns` after the IMU instant `anchor_ns`, on the control period's grid, not
    /// before the mission start.
    pub fn grid_deadline(&self, anchor_ns: u64, period_ns: u64, phase_ns: u64) -> u64 {
        let mut first = anchor_ns + phase_ns;
        if first < self.mission_start_ns {
            let behind = self.mission_start_ns - first;
            first += behind.div_ceil(period_ns) * period_ns;
        }
        first
    }
}

/// The controller process: [`ControllerLogic`] between the `estimate` subscriber and
/// the `motor_command` and `controller_status` publishers.
pub struct ControllerNode {
    logic: ControllerLogic,
    est_sub: Subscriber<StateEstimate>,
    cmd_pub: Publisher<MotorCommand>,
    /// The reference and nominal tension behind each command (for recording).
    status_pub: Publisher<ControllerStatus>,
    period_us: f64,
    pub stats: LoopStats,
    est_hop: HopLatency,
    publish_errors: u64,
    /// The operator's commands (`abort` is ours); those older than the node ignored.
    op_sub: Subscriber<OperatorCommand>,
    created_ns: u64,
    operator_aborts: u64,
    trigger: ControllerTrigger,
    /// End of the previous loop pass, ns, and the passes that came more than
    /// [`LOOP_STALL`] after it (the process was not running: e.g. a SIGSTOP).
    last_pass_ns: u64,
    loop_stalls: u64,
    /// MAVLink path: the bridge's link status (see [`Self::watch_autopilot`]).
    link_sub: Option<Subscriber<LinkStatus>>,
}

/// A loop pass this long after the previous one means the process was stalled (a
/// pass ends at least every control period and a half).
pub const LOOP_STALL: Duration = Duration::from_millis(50);

impl ControllerNode {
    /// The controller of `cfg` for `scenario` (from [`World`], as `incline sim`), with
    /// its ports on `ctx`. Call on the loop's thread.
    pub fn new(
        ctx: &Context,
        cfg: &Config,
        scenario: Scenario,
        mission_start_ns: u64,
    ) -> Result<ControllerNode, NodeError> {
        Self::with_resume(ctx, cfg, scenario, mission_start_ns, false)
    }

    /// [`Self::new`]; `resume`: a restarted controller (see `Controller::resuming`).
    pub fn with_resume(
        ctx: &Context,
        cfg: &Config,
        scenario: Scenario,
        mission_start_ns: u64,
        resume: bool,
    ) -> Result<ControllerNode, NodeError> {
        let world = World::new(cfg, scenario).map_err(anyhow::Error::from)?;
        let period = Duration::from_secs_f64(cfg.sim.control_period_s);
        Ok(ControllerNode {
            logic: ControllerLogic::new(world, resume, mission_start_ns),
            est_sub: ctx.subscriber_for(topics::ESTIMATE, ESTIMATE_TIMEOUT)?,
            cmd_pub: ctx.publisher_for(topics::MOTOR_COMMAND)?,
            status_pub: ctx.publisher_for(topics::CONTROLLER_STATUS)?,
            period_us: cfg.sim.control_period_s * 1e6,
            stats: LoopStats::new(period),
            est_hop: HopLatency::new(),
            publish_errors: 0,
            op_sub: ctx.subscriber_for(topics::OPERATOR, Duration::MAX)?,
            created_ns: monotonic_ns(),
            operator_aborts: 0,
            last_pass_ns: 0,
            loop_stalls: 0,
            trigger: ControllerTrigger::Timer,
            link_sub: None,
        })
    }

    /// MAVLink path: before each step the law learns whether the autopilot is armed
    /// in OFFBOARD with its link up (the bridge's newest `link_status`; none yet:
    /// not armed).
    pub fn watch_autopilot(&mut self, ctx: &Context) -> Result<(), NodeError> {
        self.link_sub = Some(ctx.subscriber_for(topics::LINK_STATUS, Duration::MAX)?);
        Ok(())
    }

    /// An estimate older than this (by its publish time) is stale (default
    /// [`ESTIMATE_TIMEOUT`]; tests that step by hand stretch it).
    pub fn set_estimate_timeout(&mut self, timeout: Duration) {
        self.est_sub.set_stale_after(timeout);
    }

    /// What runs the control steps (for the summary; the loop is the caller's).
    pub fn set_trigger(&mut self, trigger: ControllerTrigger) {
        self.trigger = trigger;
    }

    /// Estimates sampled before `gate_ns` belong to the warm-up (see
    /// [`ControllerLogic::set_gate_ns`]).
    pub fn set_gate_ns(&mut self, gate_ns: u64) {
        self.logic.set_gate_ns(gate_ns);
    }

    fn publish_step(&mut self, step: ControlStep) {
        if let Some(cmd) = step.command {
            self.publish_errors += u64::from(self.cmd_pub.publish(cmd).is_err());
        }
        // After the command, so recording never delays it.
        if let Some(st) = step.status {
            self.publish_errors += u64::from(self.status_pub.publish(st).is_err());
        }
    }

    /// The operator's `abort` (`topics::OPERATOR`, published after this node was
    /// made): the mission's abort at the next step. Never blocks or allocates.
    fn poll_operator(&mut self) {
        if let Some(sub) = self.link_sub.as_mut() {
            let armed = matches!(sub.latest(), Ok(Some(f))
                if f.msg.armed != 0 && f.msg.offboard != 0 && f.msg.link_lost == 0);
            self.logic.set_autopilot_armed(Some(armed));
        }
        let mut abort = false;
        let created = self.created_ns;
        let _ = self.op_sub.drain_each(|c| {
            abort |= c.kind() == Some(OperatorKind::Abort) && c.header.publish_time_ns >= created;
        });
        if abort {
            self.operator_aborts += 1;
            self.logic.request_abort();
        }
    }

    /// `--controller-trigger estimate`: sleeps on the estimate topic's event until
    /// estimates arrive or `deadline_ns` passes. Steps the law on every new mission
    /// estimate in arrival order and publishes the newest step; at the deadline
    /// without one, runs the stale handling of [`Self::tick`] (the newest estimate if
    /// still fresh, reused; else hold, then stop). Returns the next deadline: the
    /// period after the last step plus [`DEADLINE_SLACK`], or one period after a
    /// stale-handling tick. Never allocates (except inside iceoryx2's publish), never
    /// polls.
    pub fn on_estimates_until(&mut self, deadline_ns: u64, period_ns: u64) -> u64 {
        self.poll_operator();
        let mut woke_ns = 0u64;
        let mut pending: Option<ControlStep> = None;
        let (logic, hop, stats) = (&mut self.logic, &mut self.est_hop, &mut self.stats);
        let _ = self.est_sub.wait_until_each(deadline_ns, |e| {
            if !logic.note_estimate(e) {
                return;
            }
            if woke_ns == 0 {
                woke_ns = monotonic_ns();
            }
            hop.record(&e.header, woke_ns);
            // One event per estimate stepped on: the loop's rate is the control rate
            // even when two estimates share a wake-up.
            stats.record_event(e.header.publish_time_ns, woke_ns);
            if pending.replace(logic.on_estimate(woke_ns, e)).is_some() {
                logic.counters.commands_superseded += 1;
            }
        });
        if let Some(step) = pending {
            self.publish_step(step);
            self.stats
                .record_compute_ns(monotonic_ns().saturating_sub(woke_ns));
            return woke_ns + period_ns + (period_ns as f64 * DEADLINE_SLACK) as u64;
        }
        let now = monotonic_ns();
        if now < deadline_ns {
            // Woken by warm-up estimates (or a signal): keep the deadline.
            return deadline_ns;
        }
        // The deadline passed without an estimate: the timer's stale handling.
        self.logic.counters.deadlines_expired += 1;
        let tick = Tick {
            deadline_ns,
            woke_ns: now,
            lateness_ns: now - deadline_ns,
            missed: 0,
            index: self.stats.ticks(),
        };
        self.stats.record_tick(&tick);
        let fresh = self.est_sub.peek_fresh(now).map(|f| f.msg);
        let step = self.logic.on_tick(now, fresh.as_ref(), false);
        self.publish_step(step);
        self.stats.record_compute(&tick, monotonic_ns());
        now + period_ns
    }

    /// The end of a loop pass at `now_ns`: counts a stall when it came more than
    /// [`LOOP_STALL`] after the previous one. Never allocates.
    pub fn note_pass(&mut self, now_ns: u64) {
        let gap = now_ns.saturating_sub(self.last_pass_ns);
        self.loop_stalls += u64::from(self.last_pass_ns != 0 && gap > LOOP_STALL.as_nanos() as u64);
        self.last_pass_ns = now_ns;
    }

    /// One control period. Never allocates (except inside iceoryx2's publish, see
    /// `incline_runtime::ipc`), never blocks.
    pub fn tick(&mut self, tick: &Tick) {
        self.stats.record_tick(tick);
        self.poll_operator();
        let mut new_in_mission = 0u64;
        let logic = &mut self.logic;
        let latest = match self
            .est_sub
            .latest_each(|e| new_in_mission += u64::from(logic.note_estimate(e)))
        {
            Ok(Some(f)) => {
                if f.is_new {
                    self.est_hop.record(&f.msg.header, tick.woke_ns);
                }
                Some((f.msg, f.is_new))
            }
            _ => None,
        };
        let stepped_new = latest.as_ref().is_some_and(|(_, is_new)| *is_new);
        self.logic.note_timer_tick(new_in_mission, stepped_new);
        let step = match &latest {
            Some((e, is_new)) => self.logic.on_tick(tick.woke_ns, Some(e), *is_new),
            None => self.logic.on_tick(tick.woke_ns, None, false),
        };
        self.publish_step(step);
        self.stats.record_compute(tick, monotonic_ns());
    }

    /// Before the mission (MAVLink path): publishes the scenario's initial command
    /// stamped with this tick's wake-up time; the law is not stepped.
    pub fn hold_tick(&mut self, tick: &Tick) {
        let cmd = self.logic.hold_command(tick.woke_ns);
        self.publish_errors += u64::from(self.cmd_pub.publish(cmd).is_err());
    }

    /// [`Self::first_deadline`] without waiting: `Some` once an estimate has arrived
    /// (or, without one, from the mission start + 1 s on, the mission start).
    pub fn poll_first_deadline(
        &mut self,
        period_ns: u64,
        phase_ns: u64,
        now_ns: u64,
    ) -> Option<u64> {
        if let Ok(Some(f)) = self.est_sub.latest() {
            return Some(self.logic.grid_deadline(
                f.msg.header.sample_time_ns,
                period_ns,
                phase_ns,
            ));
        }
        (now_ns >= self.logic.mission_start_ns() + 1_000_000_000).then(|| {
            self.logic
                .grid_deadline(self.logic.mission_start_ns(), period_ns, phase_ns)
        })
    }

    /// The first deadline: `phase_ns` after an IMU instant (the sample time of an
    /// estimate that arrives during the warm-up), on the control period's grid, not
    /// before the mission start. Waits (event-driven) for that estimate; without one
    /// by the mission start + 1 s, the grid starts at the mission start.
    pub fn first_deadline(
        &mut self,
        period_ns: u64,
        phase_ns: u64,
        control: &LauncherCommands,
    ) -> u64 {
        let give_up = self.logic.mission_start_ns() + 1_000_000_000;
        let mut anchor = self.logic.mission_start_ns();
        while !control.stop_requested() && monotonic_ns() < give_up {
            let _ = self.est_sub.wait(Duration::from_millis(10));
            if let Ok(Some(f)) = self.est_sub.latest() {
                anchor = f.msg.header.sample_time_ns;
                break;
            }
        }
        self.logic.grid_deadline(anchor, period_ns, phase_ns)
    }

    pub fn phase(&self) -> Phase {
        self.logic.controller().phase()
    }

    pub fn set_mission_start_ns(&mut self, t_ns: u64) {
        self.logic.set_mission_start_ns(t_ns);
    }

    pub fn summary(&self, rt: &RtSummary) -> NodeSummary {
        let mut s = NodeSummary {
            process: "controller".into(),
            rt: rt.clone(),
            period_us: self.period_us,
            timing: self.stats.summary(),
            abort_reason: self.logic.controller().abort_reason().map(str::to_string),
            ..Default::default()
        };
        s.hops
            .insert(topics::ESTIMATE.name().into(), self.est_hop.summary());
        for (k, v) in self.counter_list() {
            s.counters.insert(k.into(), v);
        }
        s
    }

    /// The summary's counters, without allocating (also published every 100 ms to the
    /// crash-surviving page, `Lifecycle::counters`).
    pub fn counter_list(&self) -> [(&'static str, u64); 25] {
        let c = self.logic.counters();
        let swing = self.logic.controller().swing_summary();
        let micrometres = |m: Option<f64>| m.map_or(0, |m| (m * 1e6).round() as u64);
        [
            ("stale_ticks", c.stale_ticks),
            ("stale_episodes", c.stale_episodes),
            ("stopped_on_stale_ticks", c.stopped_on_stale_ticks),
            ("silent_on_stale_ticks", c.silent_on_stale_ticks),
            ("reused_estimates", c.reused_estimates),
            ("rejected_nonfinite", c.rejected_nonfinite),
            (
                "controller_rejected_nonfinite",
                self.logic.controller().rejected_nonfinite(),
            ),
            ("publish_errors", self.publish_errors),
            ("estimates_received", self.est_sub.received()),
            ("mission_estimates", c.mission_estimates),
            ("estimates_stepped", c.estimates_stepped),
            ("estimates_missed", c.estimates_missed()),
            ("estimates_lost", c.estimates_lost),
            ("estimates_skipped", c.estimates_skipped),
            ("commands_superseded", c.commands_superseded),
            ("deadlines_expired", c.deadlines_expired),
            (
                "trigger_estimate",
                u64::from(self.trigger == ControllerTrigger::Estimate),
            ),
            ("commands_published", self.cmd_pub.seq()),
            ("status_published", self.status_pub.seq()),
            ("hold_commands_published", c.hold_ticks),
            ("operator_aborts", self.operator_aborts),
            ("loop_stalls", self.loop_stalls),
            // The settle's swing damping (docs/design.md §4): pulses given so far, and
            // the swing amplitude its first and last fits found, µm (0: no fit yet).
            ("swing_pulses", swing.map_or(0, |w| u64::from(w.pulses))),
            (
                "swing_first_amplitude_um",
                micrometres(swing.and_then(|w| w.first_amplitude_m)),
            ),
            (
                "swing_last_amplitude_um",
                micrometres(swing.and_then(|w| w.last_amplitude_m)),
            ),
        ]
    }
}

/// The `incline-controller` main.
pub fn main(args: NodeArgs) -> Result<(), NodeError> {
    let mut life = Lifecycle::begin(&args)?;
    // On the sim's and estimator's CPU, above them (see launch::BRIDGE_CPU).
    let rt = life.go_realtime(&args, "controller", 80, Some(0))?;
    let cfg: Config = life.cfg.clone();
    let control = &life.commands;
    let mut node = ControllerNode::with_resume(&rt.ctx, &cfg, args.scenario, 0, args.resume)?;
    node.logic
        .set_silent_on_stale(args.motor_path == MotorPath::Mavlink);
    if args.motor_path == MotorPath::Mavlink {
        node.watch_autopilot(&rt.ctx)?;
    }
    life.counters.publish(monotonic_ns(), &node.counter_list());
    announce("ready");
    let period = Duration::from_secs_f64(cfg.sim.control_period_s);
    let period_ns = period.as_nanos() as u64;
    let phase_ns = args.phase_us * 1000;
    // A restarted controller joins the running mission at once (no hold).
    let first = match args.motor_path {
        _ if args.resume => control.wait_start().map(|start_ns| {
            node.set_mission_start_ns(mission_start_ns(&cfg, start_ns));
            node.first_deadline(period_ns, phase_ns, control)
        }),
        MotorPath::Shm => control.wait_start().map(|start_ns| {
            node.set_mission_start_ns(mission_start_ns(&cfg, start_ns));
            node.first_deadline(period_ns, phase_ns, control)
        }),
        MotorPath::Mavlink => hold_until_mission(&mut node, &cfg, control, &rt.rt_cfg, phase_ns),
    };
    node.set_trigger(args.controller_trigger);
    if let Some(first) = first {
        // The IMU instant behind the first step: earlier estimates are the warm-up's.
        node.set_gate_ns(first.saturating_sub(phase_ns));
        match args.controller_trigger {
            ControllerTrigger::Timer => {
                let mut pacer = PeriodicLoop::with_config(period, &rt.rt_cfg);
                pacer.start_at(first);
                let flush_every = (1.0 / cfg.sim.control_period_s).round().max(1.0) as u64;
                while !life.commands.stop_requested() {
                    let tick = pacer.wait_next();
                    node.tick(&tick);
                    node.note_pass(tick.woke_ns);
                    if life.counters.due(tick.woke_ns) {
                        life.counters.publish(tick.woke_ns, &node.counter_list());
                    }
                    if let Some(x) = life.hlog() {
                        if tick.index % flush_every == 0 {
                            node.stats.flush_interval(
                                x,
                                monotonic_ns(),
                                "controller.lateness",
                                "controller.compute",
                            );
                        }
                    }
                }
            }
            ControllerTrigger::Estimate => {
                let mut deadline = first + period_ns / 2;
                let mut last_flush = monotonic_ns();
                while !life.commands.stop_requested() {
                    deadline = node.on_estimates_until(deadline, period_ns);
                    let now = monotonic_ns();
                    node.note_pass(now);
                    if life.counters.due(now) {
                        life.counters.publish(now, &node.counter_list());
                    }
                    if let Some(x) = life.hlog() {
                        if now - last_flush >= 1_000_000_000 {
                            node.stats.flush_interval(
                                x,
                                now,
                                "controller.lateness",
                                "controller.compute",
                            );
                            last_flush = now;
                        }
                    }
                }
            }
        }
    }
    let summary = node.summary(&rt.summary);
    drop(node);
    life.finish(rt, summary)
}

/// The MAVLink path before the mission: [`ControllerNode::hold_tick`] every control
/// period from now until the period before the mission's first deadline, which it
/// returns (`None` on stop).
fn hold_until_mission(
    node: &mut ControllerNode,
    cfg: &Config,
    control: &LauncherCommands,
    rt_cfg: &incline_runtime::rt::RtConfig,
    phase_ns: u64,
) -> Option<u64> {
    let period = Duration::from_secs_f64(cfg.sim.control_period_s);
    let period_ns = period.as_nanos() as u64;
    let mut pacer = PeriodicLoop::with_config(period, rt_cfg);
    let mut first: Option<u64> = None;
    while !control.stop_requested() {
        let tick = pacer.wait_next();
        if first.is_some_and(|f| tick.deadline_ns + period_ns > f) {
            return first;
        }
        node.hold_tick(&tick);
        if first.is_none() {
            if let Some(start_ns) = control.start_ns() {
                node.set_mission_start_ns(mission_start_ns(cfg, start_ns));
                first = node.poll_first_deadline(period_ns, phase_ns, tick.woke_ns);
            }
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn logic() -> (ControllerLogic, StateEstimate) {
        let cfg = Config::default();
        let world = World::new(&cfg, Scenario::Landing).unwrap();
        let s0 = *world.initial_state();
        let q = s0.world_from_body.quaternion();
        let est = StateEstimate {
            pos_world_m: s0.pos_world_m.into(),
            quat_world_from_body: [q.w, q.i, q.j, q.k],
            ..Default::default()
        };
        (ControllerLogic::new(world, false, 1_000 * MS), est)
    }

    fn at(mut e: StateEstimate, sample_ns: u64) -> StateEstimate {
        e.header.sample_time_ns = sample_ns;
        e
    }

    #[test]
    fn commands_carry_the_estimates_sample_time_and_follow_the_status() {
        let (mut l, est) = logic();
        assert!(
            l.on_tick(999 * MS, None, false).command.is_none(),
            "nothing to hold yet"
        );
        let step = l.on_tick(1_001 * MS, Some(&at(est, 1_000 * MS + 700_000)), true);
        let cmd = step.command.expect("a command");
        assert_eq!(cmd.header.sample_time_ns, 1_000 * MS + 700_000);
        assert_eq!(cmd.hold, 0, "computed from the estimate");
        assert_eq!(cmd.armed, 1);
        assert_eq!(cmd.phase, Phase::Hover as u8);
        assert!(cmd
            .rotor_speed_radps
            .iter()
            .all(|w| w.is_finite() && *w > 0.0));
        let st = step.status.expect("a status");
        assert_eq!(st.header.sample_time_ns, cmd.header.sample_time_ns);
        assert_eq!(st.tethered, 1);
        l.on_tick(1_003 * MS, Some(&at(est, 1_000 * MS + 700_000)), false);
        assert_eq!(l.counters().reused_estimates, 1);
    }

    #[test]
    fn a_stale_estimate_holds_the_last_command_then_stops_the_rotors() {
        let (mut l, est) = logic();
        let last = l
            .on_tick(1_001 * MS, Some(&at(est, 1_001 * MS)), true)
            .command
            .unwrap();
        let held = l.on_tick(1_010 * MS, None, false).command.unwrap();
        assert_eq!(held, last);
        assert!(l.on_tick(1_110 * MS, None, false).command.unwrap().armed == 1);
        let stopped = l.on_tick(1_111 * MS, None, false).command.unwrap();
        assert_eq!(stopped.armed, 0);
        assert_eq!(stopped.rotor_speed_radps, [0.0; 4]);
        assert_eq!(stopped.header, last.header);
        let c = l.counters();
        assert_eq!((c.stale_ticks, c.stopped_on_stale_ticks), (3, 1));
    }

    #[test]
    fn on_the_mavlink_path_a_stale_estimate_holds_the_last_command_then_goes_silent() {
        let (mut l, est) = logic();
        l.set_silent_on_stale(true);
        let last = l
            .on_tick(1_001 * MS, Some(&at(est, 1_001 * MS)), true)
            .command
            .unwrap();
        assert_eq!(l.on_tick(1_010 * MS, None, false).command, Some(last));
        assert_eq!(l.on_tick(1_110 * MS, None, false).command, Some(last));
        // Past the hold: no command (never armed = 0 with zero rotor speeds in the
        // air, which the bridge would turn into a refused disarm at zero throttle).
        let step = l.on_tick(1_111 * MS, None, false);
        assert!(step.command.is_none() && step.status.is_none());
        assert!(l.on_tick(1_300 * MS, None, false).command.is_none());
        let c = l.counters();
        assert_eq!(
            (
                c.stale_ticks,
                c.stopped_on_stale_ticks,
                c.silent_on_stale_ticks
            ),
            (4, 0, 2)
        );
        // The estimates return: the law's commands resume at once.
        let back = l
            .on_tick(1_302 * MS, Some(&at(est, 1_302 * MS)), true)
            .command
            .unwrap();
        assert_eq!(back.armed, 1);
        assert_eq!(back.header.sample_time_ns, 1_302 * MS);
    }

    #[test]
    fn a_non_finite_estimate_never_reaches_a_motor() {
        let (mut l, est) = logic();
        l.on_tick(1_001 * MS, Some(&at(est, 1_001 * MS)), true);
        let mut bad = at(est, 1_003 * MS);
        bad.pos_world_m[0] = f64::NAN;
        bad.vel_world_mps = [f64::INFINITY; 3];
        let cmd = l.on_tick(1_003 * MS, Some(&bad), true).command.unwrap();
        assert!(
            cmd.rotor_speed_radps.iter().all(|w| w.is_finite()),
            "{cmd:?}"
        );
    }

    #[test]
    fn mission_estimates_count_from_the_gate_with_their_gaps_and_the_timers_skips() {
        let (mut l, est) = logic();
        l.set_gate_ns(1_000 * MS);
        let numbered = |seq: u64, t: u64| {
            let mut e = at(est, t);
            e.header.seq = seq;
            e
        };
        assert!(!l.note_estimate(&numbered(1, 998 * MS)), "the warm-up's");
        assert!(l.note_estimate(&numbered(2, 1_000 * MS)));
        // 3 and 4 never arrived.
        assert!(l.note_estimate(&numbered(5, 1_006 * MS)));
        // A timer tick found both and stepped on the newest.
        l.note_timer_tick(2, true);
        let c = l.counters();
        assert_eq!(c.mission_estimates, 2);
        assert_eq!((c.estimates_lost, c.estimates_skipped), (2, 1));
        assert_eq!(c.estimates_stepped, 1);
        assert_eq!(c.estimates_missed(), 3);
        // The estimate trigger steps on each.
        assert!(l.note_estimate(&numbered(6, 1_008 * MS)));
        let step = l.on_estimate(1_008 * MS + 50_000, &numbered(6, 1_008 * MS));
        assert_eq!(step.command.unwrap().header.sample_time_ns, 1_008 * MS);
        let c = l.counters();
        assert_eq!((c.estimates_stepped, c.estimates_missed()), (2, 3));
        assert_eq!(c.reused_estimates, 0);
        // A restarted estimator starts its sequence again: no gap.
        assert!(l.note_estimate(&numbered(1, 1_010 * MS)));
        assert_eq!(l.counters().estimates_lost, 2);
    }

    #[test]
    fn the_hold_command_is_the_plants_initial_state_stamped_now() {
        let (mut l, _) = logic();
        let cmd = l.hold_command(5 * MS);
        assert_eq!(cmd.header.sample_time_ns, 5 * MS);
        assert_eq!(cmd.hold, 1, "no sensor sample behind it");
        assert_eq!(cmd.armed, 1);
        assert_eq!(cmd.phase, Phase::Hover as u8);
        assert_eq!(l.counters().hold_ticks, 1);
        assert_eq!(
            l.grid_deadline(990 * MS + 700_000, 2 * MS, 300_000),
            1_001 * MS
        );
    }
}
