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
use incline_runtime::stats::{HopLatency, IntervalExchange, LoopStats};

use super::lifecycle::{
    announce, die_with_parent, finish_hlog, start_hlog, LauncherCommands, NodeArgs, NodeError,
};
use super::summary::{NodeSummary, RtSummary};
use crate::world::World;
use incline_runtime::msg::topics;

/// Longest sleep between checks of the stop flag.
pub const WAKE_TIMEOUT: Duration = Duration::from_millis(50);

pub struct EstimatorNode {
    estimator: Estimator,
    imu_sub: Subscriber<ImuSample>,
    mocap_sub: Subscriber<MocapPose>,
    cmd_sub: Subscriber<MotorCommand>,
    est_pub: Publisher<StateEstimate>,
    pub stats: LoopStats,
    imu_hop: HopLatency,
    mocap_hop: HopLatency,
    events: EventLoop,
    publish_errors: u64,
    nonfinite: u64,
    /// IMU samples before the first mocap frame (no estimate published).
    uninitialized: u64,
}

impl EstimatorNode {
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
            let speeds = if c.msg.armed != 0 {
                c.msg.rotor_speed_radps
            } else {
                [0.0; 4]
            };
            self.estimator.on_motor_speeds(&speeds);
        }
        if let Ok(Some(m)) = self.mocap_sub.take_new() {
            self.mocap_hop.record(&m.msg.header, woke);
            self.estimator.on_mocap(&m.msg);
        }
        if let Ok(Some(imu)) = self.imu_sub.take_new() {
            self.imu_hop.record(&imu.msg.header, woke);
            self.stats
                .record_event(imu.msg.header.publish_time_ns, woke);
            self.estimator.on_imu(&imu.msg);
            let mut e = self.estimator.estimate();
            e.header.sample_time_ns = imu.msg.header.sample_time_ns;
            let finite = e.pos_world_m.iter().all(|v| v.is_finite())
                && e.vel_world_mps.iter().all(|v| v.is_finite())
                && e.quat_world_from_body.iter().all(|v| v.is_finite())
                && e.rate_body_radps.iter().all(|v| v.is_finite());
            if !self.estimator.initialized() {
                // No mocap frame yet (e.g. just restarted mid-flight): nothing to
                // publish that the controller could act on.
                self.uninitialized += 1;
            } else if finite {
                self.publish_errors += u64::from(self.est_pub.publish(e).is_err());
            } else {
                self.nonfinite += 1;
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
        let c = self.estimator.counters();
        for (k, v) in [
            ("imu_received", self.imu_sub.received()),
            ("imu_missed", self.imu_sub.missed()),
            ("mocap_received", self.mocap_sub.received()),
            ("mocap_missed", self.mocap_sub.missed()),
            ("estimates_published", self.est_pub.seq()),
            ("publish_errors", self.publish_errors),
            ("nonfinite_estimates", self.nonfinite),
            ("uninitialized_imu_samples", self.uninitialized),
            ("wake_timeouts", self.events.timeouts()),
            ("imu_samples_accepted", c.imu_samples),
            ("mocap_applied", c.mocap_applied),
            ("rejected_nonfinite", c.rejected_nonfinite),
            ("rejected_out_of_order", c.rejected_out_of_order),
            ("gated_outliers", c.gated_outliers),
            ("mocap_too_old", c.too_old),
            ("resets", c.resets),
        ] {
            s.counters.insert(k.into(), v);
        }
        s
    }
}

/// The `incline-estimator` main.
pub fn main(args: NodeArgs) -> Result<(), NodeError> {
    die_with_parent(args.parent_pid);
    let cfg = args.load_config()?;
    let control = LauncherCommands::spawn();
    let scenario = args.scenario;
    // The believed model; the rotors spin at the plant's initial speeds until the
    // first command.
    let estimator = World::new(&cfg, scenario)
        .map_err(anyhow::Error::from)?
        .estimator(&cfg);
    let (mut hlog, hlog_writer): (Option<IntervalExchange>, _) = start_hlog(args.hlog.as_ref())?;

    let rt = args.rt_config(75, Some(0)).apply();
    let rt_summary = RtSummary::from(&rt);
    let ctx = Context::with_name(&args.prefix, "estimator")?;
    let mut node = EstimatorNode {
        estimator,
        imu_sub: ctx.subscriber_for(topics::IMU, Duration::from_millis(100))?,
        mocap_sub: ctx.subscriber_for(topics::MOCAP, Duration::from_millis(200))?,
        cmd_sub: ctx.subscriber_for(topics::MOTOR_COMMAND, Duration::from_millis(100))?,
        est_pub: ctx.publisher_for(topics::ESTIMATE)?,
        stats: LoopStats::new(Duration::from_millis(2)),
        imu_hop: HopLatency::new(),
        mocap_hop: HopLatency::new(),
        events: EventLoop::new(WAKE_TIMEOUT),
        publish_errors: 0,
        nonfinite: 0,
        uninitialized: 0,
    };
    announce("ready");
    let mut last_flush = monotonic_ns();
    while !control.stop_requested() {
        node.wake();
        if let Some(x) = hlog.as_mut() {
            let now = monotonic_ns();
            if now - last_flush >= 1_000_000_000 {
                node.stats
                    .flush_interval(x, now, "estimator.lateness", "estimator.compute");
                last_flush = now;
            }
        }
    }
    let summary = node.summary(&rt_summary);
    drop(node);
    drop(ctx);
    finish_hlog(hlog, hlog_writer);
    if let Some(p) = &args.summary {
        summary.write(p).map_err(anyhow::Error::from)?;
    }
    drop(rt);
    Ok(())
}
