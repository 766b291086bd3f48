//! `incline-sim`: the plant in real time (docs/design.md §5).
//! - physics in steps of `sim.physics.dt_s` (2 kHz), caught up at each 1 ms tick of a
//!   `PeriodicLoop`; `t_mono = start + t_sim`, so sensor messages carry the
//!   monotonic instant they represent;
//! - the first `sim.estimator_warmup_s` hold the vehicle still, then the mission;
//! - each tick: step to the deadline under the command taken at the previous tick
//!   (publishing mocap 120 Hz and IMU 500 Hz), publish the ground truth, take the
//!   next command, compare a new estimate with the truth at its sample time;
//! - `--motor-path mavlink` (default): rotor speeds from the autopilot stand-in
//!   ([`Autopilot`]: [`StandInSocket`] over MAVLink, or [`DdsStandInSocket`] over
//!   uXRCE-DDS with `bridge.autopilot = "px4-dds"`) fed by the bridge;
//!   `motor_command` gives only the phase;
//! - `--motor-path shm`: the newest fresh `motor_command`; none for
//!   [`COMMAND_TIMEOUT`]: rotors stopped (failsafe ticks counted).

use std::time::Duration;

use incline_runtime::ipc::{Publisher, Subscriber};
use incline_runtime::msg::{GroundTruth, ImuSample, MocapPose, MotorCommand, StateEstimate};
use incline_runtime::offload::{offload, OffloadReceiver, OffloadSender, Recv};
use incline_runtime::rt::{monotonic_ns, PeriodicLoop, Tick};
use incline_runtime::stats::{HopLatency, Latency, LoopStats};

use super::lifecycle::{announce, Lifecycle, MotorPath, NodeArgs, NodeError};
use super::summary::{NodeSummary, RtSummary};
use incline_runtime::msg::topics;

pub mod autopilot;
pub mod autopilot_dds;
pub mod autopilot_socket;
pub mod logic;

pub use autopilot::Autopilot;
pub use autopilot_dds::DdsStandInSocket;
pub use autopilot_socket::StandInSocket;
pub use logic::{SimLogic, SimOutput};

/// No fresh motor command for this long: stop the rotors.
pub const COMMAND_TIMEOUT: Duration = Duration::from_millis(50);

/// The sim process: [`SimLogic`] between its publishers (`mocap`, `imu`,
/// `ground_truth`), its subscribers (`motor_command`, `estimate`) and, on the
/// MAVLink path, the autopilot stand-in's socket; [`SimNode::tick`] is the loop body.
pub struct SimNode {
    logic: SimLogic,
    mocap_pub: Publisher<MocapPose>,
    imu_pub: Publisher<ImuSample>,
    truth_pub: Publisher<GroundTruth>,
    cmd_sub: Subscriber<MotorCommand>,
    est_sub: Subscriber<StateEstimate>,
    /// The autopilot stand-in on the MAVLink path (MAVLink or DDS).
    autopilot: Option<Autopilot>,
    pub stats: LoopStats,
    cmd_hop: HopLatency,
    end_to_end: Latency,
    /// IMU sample → the stand-in's receive of a mission setpoint (MAVLink path).
    imu_to_standin: Latency,
    last_setpoint_sample_ns: u64,
    publish_errors: u64,
    events: OffloadSender<SimOutput>,
    /// `sim.pilot_takeover_at_s` as CLOCK_MONOTONIC ns, until done.
    pilot_takeover_at_ns: Option<u64>,
}

impl SimNode {
    /// The node around `logic` with its ports on `ctx` (call on the loop's thread),
    /// ticking every `tick_ns`; phase and end events go to `events`.
    pub fn new(
        ctx: &incline_runtime::ipc::Context,
        logic: SimLogic,
        autopilot: Option<Autopilot>,
        tick_ns: u64,
        events: OffloadSender<SimOutput>,
    ) -> Result<SimNode, NodeError> {
        Ok(SimNode {
            logic,
            mocap_pub: ctx.publisher_for(topics::MOCAP)?,
            imu_pub: ctx.publisher_for(topics::IMU)?,
            truth_pub: ctx.publisher_for(topics::GROUND_TRUTH)?,
            cmd_sub: ctx.subscriber_for(topics::MOTOR_COMMAND, COMMAND_TIMEOUT)?,
            est_sub: ctx.subscriber_for(topics::ESTIMATE, Duration::from_millis(100))?,
            autopilot,
            stats: LoopStats::new(Duration::from_nanos(tick_ns)),
            cmd_hop: HopLatency::new(),
            end_to_end: Latency::default(),
            imu_to_standin: Latency::default(),
            last_setpoint_sample_ns: 0,
            publish_errors: 0,
            events,
            pilot_takeover_at_ns: None,
        })
    }

    /// Sets the run's start (CLOCK_MONOTONIC ns): the plant's time origin.
    pub fn set_origin_ns(&mut self, start_ns: u64) {
        self.logic.set_origin_ns(start_ns);
    }

    /// Steps the physics to `tick`'s deadline, publishes, takes the next command.
    /// Returns true once the scenario has reached its end (the plant then stops).
    pub fn tick(&mut self, tick: &Tick) -> bool {
        self.stats.record_tick(tick);
        if self.logic.done() {
            if let Some(ap) = self.autopilot.as_mut() {
                ap.poll(tick.woke_ns);
            }
            return true;
        }
        self.advance(tick.deadline_ns, tick.woke_ns);
        self.take_command(tick.deadline_ns, tick.woke_ns, true);
        if let (Some(at), Some(ap)) = (self.pilot_takeover_at_ns, self.autopilot.as_mut()) {
            if tick.deadline_ns >= at {
                self.pilot_takeover_at_ns = None;
                let modelled =
                    ap.pilot_set_mode(monotonic_ns(), incline_bridge::codec::Px4Mode::Posctl);
                eprintln!(
                    "incline-sim: the pilot switches the autopilot to POSCTL{}",
                    if modelled {
                        ""
                    } else {
                        " (not modelled on DDS: ignored)"
                    }
                );
            }
        }
        if let Ok(Some(e)) = self.est_sub.take_new() {
            self.logic.on_estimate(&e.msg);
        }
        self.stats.record_compute(tick, monotonic_ns());
        self.logic.done()
    }

    /// Steps the physics to `to_ns` under the commands in force, publishing every
    /// sensor sample on shared memory first, then (IMU) to the stand-in's socket.
    fn advance(&mut self, to_ns: u64, woke_ns: u64) {
        let (mocap_pub, imu_pub, truth_pub, errors) = (
            &mut self.mocap_pub,
            &mut self.imu_pub,
            &mut self.truth_pub,
            &mut self.publish_errors,
        );
        let (autopilot, events) = (&mut self.autopilot, &self.events);
        self.logic.advance_to(to_ns, &mut |o| match o {
            SimOutput::Mocap(m) => *errors += u64::from(mocap_pub.publish(m).is_err()),
            SimOutput::Truth(t) => *errors += u64::from(truth_pub.publish(t).is_err()),
            SimOutput::Imu(imu) => {
                // The estimator's sample first: the stand-in's HIGHRES_IMU is a
                // syscall the shared-memory path need not wait for.
                *errors += u64::from(imu_pub.publish(imu).is_err());
                if let Some(ap) = autopilot.as_mut() {
                    ap.on_imu(woke_ns, &imu);
                }
            }
            ev => {
                events.send(ev);
            }
        });
    }

    /// Between ticks: sleeps on the command path (the stand-in's socket, or the
    /// `motor_command` event on the shm path) until `until_ns`, and applies every
    /// command at its arrival instant: the plant is stepped to that instant and the
    /// command switched inside the physics step (docs/design.md §5). No busy polling;
    /// DDS (rustdds receives on its own threads) keeps the per-tick poll.
    pub fn serve_commands_until(&mut self, until_ns: u64) {
        loop {
            if self.logic.done() {
                return;
            }
            let now = monotonic_ns();
            if now >= until_ns {
                return;
            }
            let timeout = Duration::from_nanos(until_ns - now);
            let woke = match self.autopilot.as_mut() {
                Some(ap) => match ap.wait_datagram(timeout) {
                    Some(w) => w,
                    None => return,
                },
                None => incline_runtime::ipc::wait_any_precise(&mut [&mut self.cmd_sub], timeout)
                    .is_ok_and(|bits| bits != 0),
            };
            if woke {
                let at = monotonic_ns();
                self.advance(at, at);
                self.take_command(at, at, false);
            }
        }
    }

    /// Takes the newest command at `now_ns` (the plant is stepped to it; `woke_ns`:
    /// when the loop woke); `at_tick`: the tick's call, which also keeps the
    /// failsafe counts.
    fn take_command(&mut self, now_ns: u64, woke_ns: u64, at_tick: bool) {
        // The shm path takes no command during the warm-up (the plant is held).
        if self.autopilot.is_none() && self.logic.in_warmup() {
            return;
        }
        let latest = match self.cmd_sub.latest() {
            Ok(Some(f)) => {
                if f.is_new {
                    self.cmd_hop.record(&f.msg.header, woke_ns);
                    if self.autopilot.is_none() {
                        self.end_to_end
                            .record_span(f.msg.header.sample_time_ns, woke_ns);
                    }
                }
                Some(f.msg)
            }
            _ => None,
        };
        match self.autopilot.as_mut() {
            Some(ap) => {
                let polled_ns = monotonic_ns();
                ap.poll(polled_ns);
                // Setpoints sampled from the mission start on: the controller's
                // pre-mission hold has no sensor sample behind it.
                if let Some(sample) = ap.setpoint_sample_ns() {
                    if sample != self.last_setpoint_sample_ns
                        && sample >= self.logic.mission_start_ns()
                    {
                        self.imu_to_standin.record_span(sample, polled_ns);
                    }
                    self.last_setpoint_sample_ns = sample;
                }
                if at_tick {
                    let failsafe = ap.failsafe();
                    self.logic
                        .on_autopilot(ap.rotor_command(), failsafe, latest.as_ref(), now_ns);
                } else {
                    self.logic.on_autopilot_setpoint(ap.rotor_command(), now_ns);
                }
            }
            None if at_tick => self.logic.on_shm_command(latest.as_ref(), now_ns),
            // On arrival only a new command counts; staleness is the tick's.
            None => {
                if let Some(c) = latest {
                    self.logic.on_shm_command(Some(&c), now_ns);
                }
            }
        }
    }

    /// True while the stand-in is armed in OFFBOARD (always false on the shm path).
    pub fn autopilot_engaged(&self) -> bool {
        self.autopilot.as_ref().is_some_and(Autopilot::engaged)
    }

    /// Before the start: sleeps until a datagram arrives or `timeout`, then serves
    /// the stand-in (without one, just sleeps).
    /// Its IMU reads the vehicle at rest meanwhile (an autopilot's IMU runs from
    /// power-on; PX4 refuses to arm without it).
    pub fn serve_autopilot(&mut self, timeout: Duration) {
        match self.autopilot.as_mut() {
            Some(ap) => {
                ap.serve(timeout, monotonic_ns);
                let now = monotonic_ns();
                ap.on_imu(now, &self.logic.at_rest_imu(now));
            }
            None => std::thread::sleep(timeout),
        }
    }

    pub fn summary(&self, rt: &RtSummary, tick_us: u64) -> NodeSummary {
        // On the MAVLink path the plant takes the stand-in's setpoint: its age at the
        // poll that applied it is the sensor sample → plant latency.
        let end_to_end = match &self.autopilot {
            Some(l) => l.setpoint_age(),
            None => self.end_to_end.summary(),
        };
        let mut s = NodeSummary {
            process: "sim".into(),
            rt: rt.clone(),
            period_us: tick_us as f64,
            timing: self.stats.summary(),
            end_to_end_us: Some(end_to_end),
            imu_to_standin_us: self
                .autopilot
                .as_ref()
                .and_then(Autopilot::setpoint_sample_ns)
                .map(|_| self.imu_to_standin.summary()),
            outcome: Some(self.logic.outcome()),
            estimator_errors: Some(self.logic.estimator_errors()),
            ..Default::default()
        };
        s.hops
            .insert(topics::MOTOR_COMMAND.name().into(), self.cmd_hop.summary());
        for (k, v) in [
            ("failsafe_ticks", self.logic.failsafe().ticks),
            ("failsafe_events", self.logic.failsafe().events),
            ("publish_errors", self.publish_errors),
            ("commands_received", self.cmd_sub.received()),
            ("commands_missed", self.cmd_sub.missed()),
            ("controller_restarts", self.cmd_sub.restarts()),
            ("physics_steps", self.logic.physics_steps()),
            ("mocap_published", self.mocap_pub.seq()),
            ("imu_published", self.imu_pub.seq()),
        ] {
            s.counters.insert(k.into(), v);
        }
        if let Some(l) = &self.autopilot {
            l.add_to_summary(&mut s);
        }
        s
    }
}

fn spawn_printer(rx: OffloadReceiver<SimOutput>) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("sim-events".into())
        .spawn(move || loop {
            match rx.recv_timeout(Duration::from_millis(200)) {
                Ok(SimOutput::Phase(p, t)) => announce(&format!("phase {} {t:.3}", p.name())),
                Ok(SimOutput::Done(t)) => announce(&format!("done {t:.3}")),
                Ok(_) | Err(Recv::Timeout) => {}
                Err(Recv::Closed) => break,
            }
        })
}

/// The `incline-sim` main: setup, wait for the start, the loop, the summary.
pub fn main(args: NodeArgs) -> Result<(), NodeError> {
    let mut life = Lifecycle::begin(&args)?;
    let cfg = &life.cfg;
    let mut logic = SimLogic::new(cfg, args.scenario).map_err(anyhow::Error::from)?;
    let dt_ns = (cfg.sim.physics.dt_s * 1e9).round() as u64;
    let tick_ns = args.tick_us * 1000;
    if tick_ns == 0 || tick_ns % dt_ns != 0 {
        return Err(anyhow::anyhow!(
            "--tick-us {} must be a positive multiple of sim.physics.dt_s",
            args.tick_us
        )
        .into());
    }
    logic.publish_truth_every(tick_ns);
    let (events, events_rx) = offload::<SimOutput>(64);
    let printer = spawn_printer(events_rx).map_err(anyhow::Error::from)?;
    let rt = life.go_realtime(&args, "sim", 70, Some(0))?;
    // After go_realtime: the DDS participant's threads inherit the sim's setting.
    let autopilot = match args.motor_path {
        MotorPath::Mavlink => Some(Autopilot::from_config(cfg)?),
        MotorPath::Shm => None,
    };
    let mut node = SimNode::new(&rt.ctx, logic, autopilot, tick_ns, events)?;
    announce("ready");
    let ready_at = std::time::Instant::now();
    let mut armed_announced = false;
    let start = loop {
        if life.commands.stop_requested() {
            break None;
        }
        if let Some(t) = life.commands.start_ns() {
            break Some(t);
        }
        node.serve_autopilot(Duration::from_millis(5));
        if !armed_announced && node.autopilot_engaged() {
            armed_announced = true;
            announce(&format!("armed {:.3}", ready_at.elapsed().as_secs_f64()));
        }
    };
    if let Some(start_ns) = start {
        node.logic.set_origin_ns(start_ns);
        node.pilot_takeover_at_ns = life
            .cfg
            .sim
            .pilot_takeover_at_s
            .map(|t| super::mission_start_ns(&life.cfg, start_ns) + (t * 1e9).round() as u64);
        let mut pacer = PeriodicLoop::with_config(Duration::from_nanos(tick_ns), &rt.rt_cfg);
        pacer.start_at(start_ns + tick_ns);
        let flush_every = (1_000_000_000 / tick_ns).max(1);
        while !life.commands.stop_requested() {
            if let Some(wake_at) = pacer.wake_at_ns() {
                node.serve_commands_until(wake_at);
            }
            let tick = pacer.wait_next();
            let done = node.tick(&tick);
            if let Some(x) = life.hlog() {
                if tick.index % flush_every == 0 {
                    node.stats
                        .flush_interval(x, monotonic_ns(), "sim.lateness", "sim.compute");
                }
            }
            if done {
                break;
            }
        }
        // The scenario is over: the plant stands still until the launcher says stop.
        while !life.commands.stop_requested() {
            node.serve_autopilot(Duration::from_millis(10));
        }
    }
    let summary = node.summary(&rt.summary, args.tick_us);
    drop(node);
    let _ = printer.join();
    life.finish(rt, summary)
}
