//! `incline-estimator`: the state estimator as its own process (docs/design.md §5).
//! - event-driven: sleeps in `wait_any` on the IMU, mocap and motor-command topics
//!   (50 ms timeout, so a stop or a dead sim is noticed), never polls;
//! - each wake-up: new motor speeds → `on_motor_speeds`, new mocap → `on_mocap`
//!   (delayed frames re-propagated), new IMU → `on_imu`, then one estimate per IMU
//!   sample stamped with its sample time;
//! - the estimator's believed model comes from [`World`] (as `incline sim`);
//! - timing: lateness against the IMU's publish time, compute from wake-up to publish.

use std::time::Duration;

use incline_estimator::Estimator;
use incline_runtime::ipc::{Context, Publisher, Subscriber, Wakeable};
use incline_runtime::msg::{ImuSample, MocapPose, MotorCommand, StateEstimate};
use incline_runtime::rt::{monotonic_ns, EventLoop};
use incline_runtime::stats::{HopLatency, LoopStats};

use super::lifecycle::{announce, Lifecycle, NodeArgs, NodeError};
use super::summary::{NodeSummary, RtSummary};
use crate::world::World;
use incline_runtime::msg::topics;

/// Longest sleep between checks of the stop flag.
pub const WAKE_TIMEOUT: Duration = Duration::from_millis(50);
/// Mocap samples further apart than this (by sample time) count as a dropout
/// (`mocap_gaps`; the nominal interval is 8.3 ms at 120 Hz).
pub const MOCAP_GAP_NS: u64 = 50_000_000;

/// The estimator process without its ports: messages in, one estimate per IMU
/// sample out (stamped with its sample time), never a non-finite one.
#[derive(Debug)]
pub struct EstimatorLogic {
    estimator: Estimator,
    nonfinite: u64,
    /// IMU samples before the first mocap frame (no estimate).
    uninitialized: u64,
    /// Sample time of the newest mocap frame, ns.
    last_mocap_ns: Option<u64>,
    /// Gaps longer than [`MOCAP_GAP_NS`] between mocap frames (dropouts seen).
    mocap_gaps: u64,
    /// ... of which IMU samples kept arriving (a dropout of the mocap itself, not a
    /// stall of this process or of the sim, which stops both streams).
    mocap_dropouts: u64,
    /// Gaps longer than [`MOCAP_GAP_NS`] between IMU samples taken (this process, or
    /// the sim, stalled: e.g. a SIGSTOP).
    imu_gaps: u64,
    /// Sample time of the newest IMU sample taken, ns.
    last_imu_ns: Option<u64>,
}

impl EstimatorLogic {
    pub fn new(estimator: Estimator) -> EstimatorLogic {
        EstimatorLogic {
            estimator,
            nonfinite: 0,
            uninitialized: 0,
            last_mocap_ns: None,
            mocap_gaps: 0,
            mocap_dropouts: 0,
            imu_gaps: 0,
            last_imu_ns: None,
        }
    }

    /// The commanded rotor speeds (zero while disarmed) drive the thrust model.
    pub fn on_motor_command(&mut self, c: &MotorCommand) {
        let speeds = if c.armed != 0 {
            c.rotor_speed_radps
        } else {
            [0.0; 4]
        };
        self.estimator.on_motor_speeds(&speeds);
    }

    pub fn on_mocap(&mut self, m: &MocapPose) {
        let t = m.header.sample_time_ns;
        if let Some(prev) = self.last_mocap_ns.replace(t) {
            if t.saturating_sub(prev) > MOCAP_GAP_NS {
                self.mocap_gaps += 1;
                // IMU samples taken well inside the gap: the mocap stopped, not us.
                let imu_flowed = self
                    .last_imu_ns
                    .is_some_and(|i| i.saturating_sub(prev) > MOCAP_GAP_NS / 2);
                self.mocap_dropouts += u64::from(imu_flowed);
            }
        }
        self.estimator.on_mocap(m);
    }

    /// Mocap dropouts seen (gaps longer than [`MOCAP_GAP_NS`]).
    pub fn mocap_gaps(&self) -> u64 {
        self.mocap_gaps
    }

    /// Propagates; the estimate to publish, `None` before the first mocap frame
    /// (e.g. just restarted mid-flight) or when it is not finite (counted).
    pub fn on_imu(&mut self, imu: &ImuSample) -> Option<StateEstimate> {
        let t = imu.header.sample_time_ns;
        if let Some(prev) = self.last_imu_ns.replace(t) {
            self.imu_gaps += u64::from(t.saturating_sub(prev) > MOCAP_GAP_NS);
        }
        self.estimator.on_imu(imu);
        let mut e = self.estimator.estimate();
        e.header.sample_time_ns = imu.header.sample_time_ns;
        let finite = e.pos_world_m.iter().all(|v| v.is_finite())
            && e.vel_world_mps.iter().all(|v| v.is_finite())
            && e.quat_world_from_body.iter().all(|v| v.is_finite())
            && e.rate_body_radps.iter().all(|v| v.is_finite());
        if !self.estimator.initialized() {
            self.uninitialized += 1;
            None
        } else if finite {
            Some(e)
        } else {
            self.nonfinite += 1;
            None
        }
    }

    pub fn estimator(&self) -> &Estimator {
        &self.estimator
    }
}

/// The estimator process: [`EstimatorLogic`] woken by the `imu`, `mocap` and
/// `motor_command` subscribers, publishing `estimate`.
pub struct EstimatorNode {
    logic: EstimatorLogic,
    imu_sub: Subscriber<ImuSample>,
    mocap_sub: Subscriber<MocapPose>,
    cmd_sub: Subscriber<MotorCommand>,
    est_pub: Publisher<StateEstimate>,
    pub stats: LoopStats,
    imu_hop: HopLatency,
    mocap_hop: HopLatency,
    events: EventLoop,
    publish_errors: u64,
}

impl EstimatorNode {
    /// The node around `estimator` with its ports on `ctx` (call on the loop's thread).
    pub fn new(ctx: &Context, estimator: Estimator) -> Result<EstimatorNode, NodeError> {
        Ok(EstimatorNode {
            logic: EstimatorLogic::new(estimator),
            imu_sub: ctx.subscriber_for(topics::IMU, Duration::from_millis(100))?,
            mocap_sub: ctx.subscriber_for(topics::MOCAP, Duration::from_millis(200))?,
            cmd_sub: ctx.subscriber_for(topics::MOTOR_COMMAND, Duration::from_millis(100))?,
            est_pub: ctx.publisher_for(topics::ESTIMATE)?,
            stats: LoopStats::new(Duration::from_millis(2)),
            imu_hop: HopLatency::new(),
            mocap_hop: HopLatency::new(),
            events: EventLoop::new(WAKE_TIMEOUT),
            publish_errors: 0,
        })
    }

    /// Sleeps until inputs arrive (or the timeout), handles them, publishes.
    pub fn wake(&mut self) {
        let mut topics: [&mut dyn Wakeable; 3] =
            [&mut self.imu_sub, &mut self.mocap_sub, &mut self.cmd_sub];
        let Ok(wake) = self.events.wait_any(&mut topics) else {
            return;
        };
        if wake.timed_out() {
            return;
        }
        let woke = wake.woke_ns;
        if let Ok(Some(c)) = self.cmd_sub.take_new() {
            self.logic.on_motor_command(&c.msg);
        }
        if let Ok(Some(m)) = self.mocap_sub.take_new() {
            self.mocap_hop.record(&m.msg.header, woke);
            self.logic.on_mocap(&m.msg);
        }
        if let Ok(Some(imu)) = self.imu_sub.take_new() {
            self.imu_hop.record(&imu.msg.header, woke);
            self.stats
                .record_event(imu.msg.header.publish_time_ns, woke);
            if let Some(e) = self.logic.on_imu(&imu.msg) {
                self.publish_errors += u64::from(self.est_pub.publish(e).is_err());
            }
            self.stats
                .record_compute_ns(monotonic_ns().saturating_sub(woke));
        }
    }

    pub fn summary(&self, rt: &RtSummary) -> NodeSummary {
        let mut s = NodeSummary {
            process: "estimator".into(),
            rt: rt.clone(),
            period_us: 2000.0,
            timing: self.stats.summary(),
            ..Default::default()
        };
        s.hops
            .insert(topics::IMU.name().into(), self.imu_hop.summary());
        s.hops
            .insert(topics::MOCAP.name().into(), self.mocap_hop.summary());
        for (k, v) in self.counter_list() {
            s.counters.insert(k.into(), v);
        }
        s
    }

    /// The summary's counters, without allocating (also published every 100 ms to the
    /// crash-surviving page, `Lifecycle::counters`).
    pub fn counter_list(&self) -> [(&'static str, u64); 19] {
        let c = self.logic.estimator().counters();
        [
            ("imu_received", self.imu_sub.received()),
            ("imu_missed", self.imu_sub.missed()),
            ("mocap_received", self.mocap_sub.received()),
            ("mocap_missed", self.mocap_sub.missed()),
            ("estimates_published", self.est_pub.seq()),
            ("publish_errors", self.publish_errors),
            ("nonfinite_estimates", self.logic.nonfinite),
            ("uninitialized_imu_samples", self.logic.uninitialized),
            ("mocap_gaps", self.logic.mocap_gaps),
            ("mocap_dropouts", self.logic.mocap_dropouts),
            ("imu_gaps", self.logic.imu_gaps),
            ("wake_timeouts", self.events.timeouts()),
            ("imu_samples_accepted", c.imu_samples),
            ("mocap_applied", c.mocap_applied),
            ("rejected_nonfinite", c.rejected_nonfinite),
            ("rejected_out_of_order", c.rejected_out_of_order),
            ("gated_outliers", c.gated_outliers),
            ("mocap_too_old", c.too_old),
            ("resets", c.resets),
        ]
    }
}

/// The `incline-estimator` main.
pub fn main(args: NodeArgs) -> Result<(), NodeError> {
    let mut life = Lifecycle::begin(&args)?;
    let cfg = &life.cfg;
    // The believed model; the rotors spin at the plant's initial speeds until the
    // first command.
    let estimator = World::new(cfg, args.scenario)
        .map_err(anyhow::Error::from)?
        .estimator(cfg);
    let rt = life.go_realtime(&args, "estimator", 75, Some(0))?;
    let mut node = EstimatorNode::new(&rt.ctx, estimator)?;
    announce("ready");
    let mut last_flush = monotonic_ns();
    life.counters.publish(last_flush, &node.counter_list());
    while !life.commands.stop_requested() {
        node.wake();
        let now = monotonic_ns();
        if life.counters.due(now) {
            life.counters.publish(now, &node.counter_list());
        }
        if let Some(x) = life.hlog() {
            let now = monotonic_ns();
            if now - last_flush >= 1_000_000_000 {
                node.stats
                    .flush_interval(x, now, "estimator.lateness", "estimator.compute");
                last_flush = now;
            }
        }
    }
    let summary = node.summary(&rt.summary);
    drop(node);
    life.finish(rt, summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use incline_controller::Scenario;
    use incline_runtime::msg::Header;

    #[test]
    fn one_finite_estimate_per_imu_sample_once_mocap_arrived() {
        let cfg = Config::default();
        let world = World::new(&cfg, Scenario::Landing).unwrap();
        let s0 = *world.initial_state();
        let mut l = EstimatorLogic::new(world.estimator(&cfg));
        let imu_at = |t_ns: u64| ImuSample {
            header: Header {
                sample_time_ns: t_ns,
                ..Default::default()
            },
            accel_body_mps2: (s0.world_from_body.inverse()
                * nalgebra::Vector3::new(0.0, 0.0, incline_runtime::model::GRAVITY_MPS2))
            .into(),
            ..Default::default()
        };
        assert!(l.on_imu(&imu_at(2_000_000)).is_none(), "no mocap yet");
        let q = s0.world_from_body.quaternion();
        l.on_mocap(&MocapPose {
            header: Header {
                sample_time_ns: 2_000_000,
                ..Default::default()
            },
            pos_world_m: s0.pos_world_m.into(),
            quat_world_from_body: [q.w, q.i, q.j, q.k],
        });
        let e = l.on_imu(&imu_at(4_000_000)).expect("an estimate");
        assert_eq!(e.header.sample_time_ns, 4_000_000);
        let dp = nalgebra::Vector3::from(e.pos_world_m) - s0.pos_world_m;
        assert!(dp.norm() < 0.01, "{dp}");
        assert_eq!(l.uninitialized, 1);
        assert_eq!(l.nonfinite, 0);
    }
}
