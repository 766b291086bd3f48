//! `incline-mocap`: the motion-capture client as its own process (docs/design.md §5,
//! issue 13), the pose source of `incline fly`:
//! - connects to `mocap.source` (`natnet://HOST:PORT` or `qtm://HOST:PORT`) with
//!   `incline_mocap::net::PoseReceiver` (client, frame map, gate), retrying until
//!   the server answers; `ready` is printed once the shared-memory port exists, so
//!   the launcher's pre-arm checks can say "no mocap" instead of timing out;
//! - each frame of `mocap.rigid_body_id`: the gate's verdict; accepted poses are
//!   published on `mocap` stamped with the capture instant (receive time minus the
//!   latency the server reports); rejected, missing and malformed ones are counted;
//! - prints `mocap connected ...` and `mocap stale` / `mocap fresh` lines for the
//!   launcher (never from the receive path's hot loop more than once per change).

use std::time::Duration;

use incline_mocap::net::{PoseEvent, PoseReceiver};
use incline_mocap::Rejection;
use incline_runtime::ipc::Publisher;
use incline_runtime::msg::{topics, MocapPose};
use incline_runtime::rt::monotonic_ns;
use incline_runtime::stats::{HopLatency, LoopStats};

use super::lifecycle::{announce, Lifecycle, NodeArgs, NodeError};
use super::summary::NodeSummary;

/// Longest wait for a frame before the stop flag and staleness are checked.
const RECV_TIMEOUT: Duration = Duration::from_millis(20);
/// Pause between connection attempts.
const RETRY: Duration = Duration::from_millis(200);

/// Counters of the client process besides the gate's.
#[derive(Clone, Copy, Debug, Default)]
pub struct MocapCounters {
    pub published: u64,
    pub publish_errors: u64,
    pub missing_body: u64,
    pub connect_attempts: u64,
    pub rejected_tracking: u64,
    pub rejected_nonfinite: u64,
    pub rejected_out_of_order: u64,
    pub rejected_jump: u64,
}

impl MocapCounters {
    fn on_rejection(&mut self, r: Rejection) {
        match r {
            Rejection::TrackingInvalid => self.rejected_tracking += 1,
            Rejection::NonFinite => self.rejected_nonfinite += 1,
            Rejection::OutOfOrder => self.rejected_out_of_order += 1,
            Rejection::Jump => self.rejected_jump += 1,
        }
    }
}

/// Connects, retrying every [`RETRY`] until connected or `stop()`; prints each new
/// reason once.
fn connect(
    cfg: &incline_mocap::MocapConfig,
    counters: &mut MocapCounters,
    stop: &dyn Fn() -> bool,
) -> Option<PoseReceiver> {
    let mut last_error = String::new();
    while !stop() {
        counters.connect_attempts += 1;
        match PoseReceiver::connect(cfg) {
            Ok(r) => return Some(r),
            Err(e) => {
                let why = e.to_string();
                if why != last_error {
                    eprintln!(
                        "incline-mocap: mocap.source {}: {why}; retrying",
                        cfg.source
                    );
                    last_error = why;
                }
                std::thread::sleep(RETRY);
            }
        }
    }
    None
}

/// The `incline-mocap` main.
pub fn main(args: NodeArgs) -> Result<(), NodeError> {
    let life = Lifecycle::begin(&args)?;
    let cfg = life.cfg.mocap.clone();
    let rt = life.go_realtime(&args, "mocap", 72, Some(0))?;
    let mut publisher: Publisher<MocapPose> = rt.ctx.publisher_for(topics::MOCAP)?;
    let mut counters = MocapCounters::default();
    let mut hop = HopLatency::new();
    let period = Duration::from_secs_f64(1.0 / life.cfg.sim.sensors.mocap_rate_hz);
    let mut stats = LoopStats::new(period);
    announce("ready");
    let stop = || life.commands.stop_requested();
    let mut receiver = connect(&cfg, &mut counters, &stop);
    if let Some(r) = &receiver {
        let name = match &r.client {
            incline_mocap::net::MocapClient::NatNet(c) => format!(
                "NatNet {} server {:?}, rigid body {} {:?}",
                c.info.natnet_version,
                c.info.app_name,
                cfg.rigid_body_id,
                c.rigid_body_name(cfg.rigid_body_id)
                    .unwrap_or("(not described)")
            ),
            incline_mocap::net::MocapClient::Qtm(_) => {
                format!("QTM server, 6DOF body {}", cfg.rigid_body_id)
            }
        };
        announce(&format!("mocap connected {} ({name})", cfg.source));
    }
    let mut stale = true;
    while let Some(r) = receiver.as_mut() {
        if stop() {
            break;
        }
        match r.next(RECV_TIMEOUT) {
            Ok(Some(PoseEvent::Accepted(mut pose))) => {
                let now = monotonic_ns();
                pose.header.publish_time_ns = now;
                match publisher.publish(pose) {
                    Ok(_) => counters.published += 1,
                    Err(_) => counters.publish_errors += 1,
                }
                hop.record(&pose.header, now);
                stats.record_event(pose.header.sample_time_ns, now);
                stats.record_compute_ns(monotonic_ns().saturating_sub(now));
            }
            Ok(Some(PoseEvent::Rejected(why))) => counters.on_rejection(why),
            Ok(Some(PoseEvent::Missing)) => counters.missing_body += 1,
            Ok(None) => {}
            Err(e) => {
                eprintln!("incline-mocap: receiving: {e}");
                std::thread::sleep(RETRY);
            }
        }
        let now_stale = r.gate.stale(monotonic_ns());
        if now_stale != stale {
            stale = now_stale;
            announce(if stale { "mocap stale" } else { "mocap fresh" });
        }
    }
    let mut s = NodeSummary {
        process: "mocap".into(),
        rt: rt.summary.clone(),
        period_us: period.as_secs_f64() * 1e6,
        timing: stats.summary(),
        ..Default::default()
    };
    s.hops.insert(topics::MOCAP.name().into(), hop.summary());
    let gate = receiver
        .as_ref()
        .map(|r| r.gate.counts())
        .unwrap_or_default();
    let malformed = receiver.as_ref().map_or(0, |r| r.malformed());
    if let Some(r) = receiver.as_mut() {
        if let incline_mocap::net::MocapClient::NatNet(c) = &mut r.client {
            c.disconnect();
        }
    }
    for (k, v) in [
        ("published", counters.published),
        ("publish_errors", counters.publish_errors),
        ("missing_body", counters.missing_body),
        ("connect_attempts", counters.connect_attempts),
        ("malformed", malformed),
        ("gate_accepted", gate.accepted),
        ("gate_tracking_invalid", gate.tracking_invalid),
        ("gate_non_finite", gate.non_finite),
        ("gate_out_of_order", gate.out_of_order),
        ("gate_jumps", gate.jumps),
        ("gate_reacquired", gate.reacquired),
        ("gate_stale_events", gate.stale_events),
    ] {
        s.counters.insert(k.into(), v);
    }
    drop(publisher);
    life.finish(rt, s)
}
