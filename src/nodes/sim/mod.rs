//! `incline-sim`: the plant in real time (docs/design.md §5).
//! - physics in steps of `sim.physics.dt_s` (4 kHz), caught up at each 1 ms tick of a
//!   `PeriodicLoop`; `t_mono = start + t_sim`, so sensor messages carry the
//!   monotonic instant they represent;
//! - the first `sim.estimator_warmup_s` hold the vehicle still, then the mission;
//! - each tick: step to the deadline under the command taken at the previous tick
//!   (publishing mocap 120 Hz and IMU 500 Hz), publish the ground truth, take the
//!   next command, compare a new estimate with the truth at its sample time;
//! - `--motor-path mavlink` (default): rotor speeds from the autopilot stand-in
//!   ([`StandInSocket`]) fed by the bridge; `motor_command` gives only the phase;
//! - `--motor-path shm`: the newest fresh `motor_command`; none for
//!   [`COMMAND_TIMEOUT`]: rotors stopped (failsafe ticks counted).

use std::time::Duration;

use incline_controller::{Phase, Scenario, VehicleState};
use incline_runtime::ipc::{Context, Publisher, Subscriber};
use incline_runtime::msg::{
    GroundTruth, Header, ImuSample, MocapPose, MotorCommand, StateEstimate,
};
use incline_runtime::offload::{offload, OffloadReceiver, OffloadSender, Recv};
use incline_runtime::rt::{monotonic_ns, PeriodicLoop, Tick};
use incline_runtime::stats::{HopLatency, Latency, LoopStats};
use incline_sim::sensors::{SensorTruth, Sensors};
use incline_sim::Plant;
use nalgebra::Vector3;

use super::autopilot_socket::StandInSocket;
use super::lifecycle::{
    announce, die_with_parent, finish_hlog, start_hlog, warmup_steps, LauncherCommands, MotorPath,
    NodeArgs, NodeError,
};
use super::summary::{NodeSummary, RtSummary};
use crate::config::Config;
use crate::referee::{ErrorSums, Referee};
use crate::world::{true_state, World};
use incline_runtime::msg::topics;

/// No fresh motor command for this long: stop the rotors.
pub const COMMAND_TIMEOUT: Duration = Duration::from_millis(50);
/// Truths kept for matching estimates to their sample time (IMU samples).
const TRUTH_RING: usize = 32;

/// What the loop tells the printer thread.
#[derive(Clone, Copy, Debug)]
enum SimEvent {
    Phase(Phase, f64),
    Done(f64),
}

#[derive(Clone, Copy, Debug)]
struct Active {
    rotor_speed_radps: [f64; 4],
    armed: bool,
    phase: Phase,
}

/// The sim's state and ports; [`SimNode::tick`] is the loop body.
pub struct SimNode {
    dt_s: f64,
    warmup: u64,
    origin_ns: u64,
    k: u64,
    plant: Plant,
    sensors: Sensors,
    referee: Referee,
    held: SensorTruth,
    active: Active,
    had_command: bool,
    in_failsafe: bool,
    mocap_pub: Publisher<MocapPose>,
    imu_pub: Publisher<ImuSample>,
    truth_pub: Publisher<GroundTruth>,
    cmd_sub: Subscriber<MotorCommand>,
    est_sub: Subscriber<StateEstimate>,
    /// The autopilot stand-in on the MAVLink path.
    autopilot: Option<StandInSocket>,
    tick_woke_ns: u64,
    pub stats: LoopStats,
    cmd_hop: HopLatency,
    end_to_end: Latency,
    truths: [(u64, VehicleState, f64); TRUTH_RING],
    truth_next: usize,
    errors: ErrorSums,
    failsafe_ticks: u64,
    failsafe_events: u64,
    publish_errors: u64,
    events: OffloadSender<SimEvent>,
    done: bool,
}

impl SimNode {
    /// Steps the physics to `tick`'s deadline, publishes, takes the next command.
    /// Returns true once the scenario has reached its end (the plant then stops).
    pub fn tick(&mut self, tick: &Tick) -> bool {
        self.stats.record_tick(tick);
        self.tick_woke_ns = tick.woke_ns;
        if self.done {
            if let Some(ap) = self.autopilot.as_mut() {
                ap.poll(tick.woke_ns);
            }
            return true;
        }
        let elapsed_ns = tick.deadline_ns.saturating_sub(self.origin_ns);
        let target = (elapsed_ns as f64 / (self.dt_s * 1e9) + 1e-6).floor() as u64;
        while self.k < target && !self.done {
            self.k += 1;
            self.step_once();
        }
        self.publish_truth();
        self.take_command(tick);
        self.compare_estimate();
        self.stats.record_compute(tick, monotonic_ns());
        self.done
    }

    fn sample_ns(&self, k: u64) -> u64 {
        self.origin_ns + (k as f64 * self.dt_s * 1e9).round() as u64
    }

    fn step_once(&mut self) {
        let t_sim_ns = (self.k as f64 * self.dt_s * 1e9).round() as u64;
        let out = if self.k <= self.warmup {
            self.sensors.update(t_sim_ns, &self.held)
        } else {
            let a = self.active;
            self.plant.step(&a.rotor_speed_radps, a.armed);
            let t_s = (self.k - self.warmup) as f64 * self.dt_s;
            if let Some(p) = self.referee.on_step(t_s, a.phase, &self.plant) {
                self.events.send(SimEvent::Phase(p, t_s));
            }
            if self.referee.done() {
                self.done = true;
                self.events.send(SimEvent::Done(t_s));
            }
            let s = self.plant.state;
            let f = *self.plant.forces();
            let truth = SensorTruth {
                pos_world_m: s.pos_world_m,
                world_from_body: s.world_from_body,
                rate_body_radps: s.rate_body_radps,
                accel_world_mps2: f.accel_world_mps2,
            };
            self.sensors.update(t_sim_ns, &truth)
        };
        if let Some(mut m) = out.mocap {
            m.header.sample_time_ns += self.origin_ns;
            self.publish_errors += u64::from(self.mocap_pub.publish(m).is_err());
        }
        if let Some(mut imu) = out.imu {
            imu.header.sample_time_ns += self.origin_ns;
            if self.k > self.warmup {
                let sample = imu.header.sample_time_ns;
                let t_s = (self.k - self.warmup) as f64 * self.dt_s;
                self.truths[self.truth_next] = (
                    sample,
                    true_state(&self.plant, t_s),
                    self.plant.forces().tension_n,
                );
                self.truth_next = (self.truth_next + 1) % TRUTH_RING;
            }
            if let Some(ap) = self.autopilot.as_mut() {
                ap.on_imu(self.tick_woke_ns, &imu);
            }
            self.publish_errors += u64::from(self.imu_pub.publish(imu).is_err());
        }
    }

    fn publish_truth(&mut self) {
        let s = self.plant.state;
        let f = *self.plant.forces();
        let q = s.world_from_body.quaternion();
        let msg = GroundTruth {
            header: Header {
                sample_time_ns: self.sample_ns(self.k),
                ..Default::default()
            },
            pos_world_m: s.pos_world_m.into(),
            vel_world_mps: s.vel_world_mps.into(),
            quat_world_from_body: [q.w, q.i, q.j, q.k],
            rate_body_radps: s.rate_body_radps.into(),
            rotor_speed_radps: s.rotor_speed_radps,
            tension_n: f.tension_n,
            normal_force_n: f.normal_force_n,
            contacts: f.contacts,
            _pad: [0; 7],
        };
        self.publish_errors += u64::from(self.truth_pub.publish(msg).is_err());
    }

    fn take_command(&mut self, tick: &Tick) {
        if self.autopilot.is_some() {
            self.take_autopilot_command(tick);
            return;
        }
        if self.k <= self.warmup {
            return;
        }
        match self.cmd_sub.latest() {
            Ok(Some(f)) => {
                if f.is_new {
                    self.cmd_hop.record(&f.msg.header, tick.woke_ns);
                    self.end_to_end
                        .record_span(f.msg.header.sample_time_ns, tick.woke_ns);
                }
                self.active = Active {
                    rotor_speed_radps: f.msg.rotor_speed_radps,
                    armed: f.msg.armed != 0,
                    phase: Phase::from_index(f.msg.phase).unwrap_or(self.active.phase),
                };
                self.had_command = true;
                self.in_failsafe = false;
            }
            _ => {
                let waited_ns = tick.deadline_ns.saturating_sub(self.sample_ns(self.warmup));
                if self.had_command || waited_ns > COMMAND_TIMEOUT.as_nanos() as u64 {
                    if !self.in_failsafe {
                        self.failsafe_events += 1;
                        self.in_failsafe = true;
                    }
                    self.failsafe_ticks += 1;
                    self.active.rotor_speed_radps = [0.0; 4];
                    self.active.armed = false;
                }
            }
        }
    }

    /// The MAVLink path: the stand-in's rotor speeds; the phase from `motor_command`.
    fn take_autopilot_command(&mut self, tick: &Tick) {
        let Some(ap) = self.autopilot.as_mut() else {
            return;
        };
        ap.poll(monotonic_ns());
        if let Ok(Some(f)) = self.cmd_sub.latest() {
            if f.is_new {
                self.cmd_hop.record(&f.msg.header, tick.woke_ns);
            }
            if self.k > self.warmup {
                self.active.phase = Phase::from_index(f.msg.phase).unwrap_or(self.active.phase);
            }
        }
        if self.k <= self.warmup {
            return;
        }
        let in_failsafe = ap.state().failsafe.is_some();
        if in_failsafe {
            self.failsafe_ticks += 1;
            if !self.in_failsafe {
                self.failsafe_events += 1;
            }
        }
        self.in_failsafe = in_failsafe;
        match ap.rotor_command() {
            Some(w) => {
                self.active.rotor_speed_radps = w;
                self.active.armed = true;
                self.had_command = true;
            }
            None => {
                self.active.rotor_speed_radps = [0.0; 4];
                self.active.armed = false;
            }
        }
    }

    /// True while the stand-in is armed in OFFBOARD (always false on the shm path).
    pub fn autopilot_engaged(&self) -> bool {
        self.autopilot.as_ref().is_some_and(|l| {
            let st = l.state();
            st.armed && st.mode == incline_bridge::codec::Px4Mode::Offboard && st.failsafe.is_none()
        })
    }

    /// Before the start: sleeps until a datagram arrives or `timeout`, then serves
    /// the stand-in (without one, just sleeps).
    pub fn serve_autopilot(&mut self, timeout: Duration) {
        match self.autopilot.as_mut() {
            Some(ap) => {
                ap.wait_readable(timeout);
                ap.poll(monotonic_ns());
            }
            None => std::thread::sleep(timeout),
        }
    }

    fn compare_estimate(&mut self) {
        let Ok(Some(e)) = self.est_sub.take_new() else {
            return;
        };
        if self.k <= self.warmup || !self.referee.flying_tethered() {
            return;
        }
        let sample = e.msg.header.sample_time_ns;
        if let Some((_, truth, tension)) = self.truths.iter().find(|t| t.0 == sample) {
            self.errors.add(&e.msg, truth, *tension);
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
            outcome: Some(self.referee.outcome(&self.plant)),
            estimator_errors: Some(self.errors.summary()),
            ..Default::default()
        };
        s.hops
            .insert(topics::MOTOR_COMMAND.name().into(), self.cmd_hop.summary());
        for (k, v) in [
            ("failsafe_ticks", self.failsafe_ticks),
            ("failsafe_events", self.failsafe_events),
            ("publish_errors", self.publish_errors),
            ("commands_received", self.cmd_sub.received()),
            ("commands_missed", self.cmd_sub.missed()),
            ("controller_restarts", self.cmd_sub.restarts()),
            ("physics_steps", self.k),
            ("mocap_published", self.mocap_pub.seq()),
            ("imu_published", self.imu_pub.seq()),
        ] {
            s.counters.insert(k.into(), v);
        }
        if let Some(l) = &self.autopilot {
            let st = l.standin().stats();
            let c = l.counters();
            for (k, v) in [
                ("standin_setpoints_received", st.setpoints_received),
                ("standin_setpoints_ignored", st.setpoints_ignored),
                ("standin_setpoints_invalid", st.setpoints_invalid),
                ("standin_commands_received", st.commands_received),
                ("standin_commands_rejected", st.commands_rejected),
                ("standin_imu_sent", st.imu_sent),
                ("standin_timesync_replies", st.timesync_replies),
                ("standin_mocap_received", st.mocap_received),
                ("standin_failsafes", st.failsafes),
                ("standin_datagrams_received", c.datagrams_received),
                ("standin_frames_sent", c.frames_sent),
                ("standin_sends_dropped", c.sends_dropped),
                ("standin_send_errors", c.send_errors),
                ("standin_malformed", l.standin().decode_stats().malformed()),
            ] {
                s.counters.insert(k.into(), v);
            }
        }
        s
    }
}

fn spawn_printer(rx: OffloadReceiver<SimEvent>) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new()
        .name("sim-events".into())
        .spawn(move || loop {
            match rx.recv_timeout(Duration::from_millis(200)) {
                Ok(SimEvent::Phase(p, t)) => announce(&format!("phase {} {t:.3}", p.name())),
                Ok(SimEvent::Done(t)) => announce(&format!("done {t:.3}")),
                Err(Recv::Timeout) => {}
                Err(Recv::Closed) => break,
            }
        })
}

struct Built {
    plant: Plant,
    sensors: Sensors,
    referee: Referee,
    initial: Active,
}

fn build(cfg: &Config, scenario: Scenario) -> anyhow::Result<Built> {
    let world = World::new(cfg, scenario)?;
    let initial = Active {
        rotor_speed_radps: world.plant.state.rotor_speed_radps,
        armed: scenario.starts_flying(),
        phase: scenario.initial_phase(),
    };
    Ok(Built {
        referee: Referee::new(cfg, &world),
        plant: world.plant,
        sensors: Sensors::new(&cfg.sim.sensors, cfg.sim.seed),
        initial,
    })
}

/// The `incline-sim` main: setup, wait for the start, the loop, the summary.
pub fn main(args: NodeArgs) -> Result<(), NodeError> {
    die_with_parent(args.parent_pid);
    let cfg = args.load_config()?;
    let control = LauncherCommands::spawn();
    let scenario = args.scenario;
    let built = build(&cfg, scenario)?;
    let dt_ns = (cfg.sim.physics.dt_s * 1e9).round() as u64;
    let tick_ns = args.tick_us * 1000;
    if tick_ns == 0 || tick_ns % dt_ns != 0 {
        return Err(anyhow::anyhow!(
            "--tick-us {} must be a positive multiple of sim.physics.dt_s",
            args.tick_us
        )
        .into());
    }
    let (events, events_rx) = offload::<SimEvent>(64);
    let printer = spawn_printer(events_rx).map_err(anyhow::Error::from)?;
    let (mut hlog, hlog_writer) = start_hlog(args.hlog.as_ref())?;

    let autopilot = match args.motor_path {
        MotorPath::Mavlink => Some(StandInSocket::from_config(&cfg).map_err(anyhow::Error::from)?),
        MotorPath::Shm => None,
    };
    let rt_cfg = args.rt_config(70, Some(0));
    let rt = rt_cfg.apply();
    let rt_summary = RtSummary::from(&rt);
    let ctx = Context::with_name(&args.prefix, "sim")?;
    let s0 = built.plant.state;
    let mut node = SimNode {
        dt_s: cfg.sim.physics.dt_s,
        warmup: warmup_steps(&cfg),
        origin_ns: 0,
        k: 0,
        held: SensorTruth {
            pos_world_m: s0.pos_world_m,
            world_from_body: s0.world_from_body,
            rate_body_radps: Vector3::zeros(),
            accel_world_mps2: Vector3::zeros(),
        },
        truths: [(0, true_state(&built.plant, 0.0), 0.0); TRUTH_RING],
        plant: built.plant,
        sensors: built.sensors,
        referee: built.referee,
        active: built.initial,
        had_command: false,
        in_failsafe: false,
        mocap_pub: ctx.publisher_for(topics::MOCAP)?,
        imu_pub: ctx.publisher_for(topics::IMU)?,
        truth_pub: ctx.publisher_for(topics::GROUND_TRUTH)?,
        cmd_sub: ctx.subscriber_for(topics::MOTOR_COMMAND, COMMAND_TIMEOUT)?,
        est_sub: ctx.subscriber_for(topics::ESTIMATE, Duration::from_millis(100))?,
        autopilot,
        tick_woke_ns: 0,
        stats: LoopStats::new(Duration::from_nanos(tick_ns)),
        cmd_hop: HopLatency::new(),
        end_to_end: Latency::default(),
        truth_next: 0,
        errors: ErrorSums::default(),
        failsafe_ticks: 0,
        failsafe_events: 0,
        publish_errors: 0,
        events,
        done: false,
    };
    announce("ready");
    let ready_at = std::time::Instant::now();
    let mut armed_announced = false;
    let start = loop {
        if control.stop_requested() {
            break None;
        }
        if let Some(t) = control.start_ns() {
            break Some(t);
        }
        node.serve_autopilot(Duration::from_millis(5));
        if !armed_announced && node.autopilot_engaged() {
            armed_announced = true;
            announce(&format!("armed {:.3}", ready_at.elapsed().as_secs_f64()));
        }
    };
    if let Some(start_ns) = start {
        node.origin_ns = start_ns;
        let mut pacer = PeriodicLoop::with_config(Duration::from_nanos(tick_ns), &rt_cfg);
        pacer.start_at(start_ns + tick_ns);
        let flush_every = (1_000_000_000 / tick_ns).max(1);
        while !control.stop_requested() {
            let tick = pacer.wait_next();
            let done = node.tick(&tick);
            if let Some(x) = hlog.as_mut() {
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
        while !control.stop_requested() {
            node.serve_autopilot(Duration::from_millis(10));
        }
    }
    let summary = node.summary(&rt_summary, args.tick_us);
    drop(node);
    drop(ctx);
    finish_hlog(hlog, hlog_writer);
    let _ = printer.join();
    if let Some(p) = &args.summary {
        summary.write(p).map_err(anyhow::Error::from)?;
    }
    drop(rt);
    Ok(())
}
