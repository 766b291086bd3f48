//! The `incline-bridge` process body on PX4 ≥ 1.15 ([`run_dds_bridge`],
//! `bridge.autopilot = "px4-dds"`), around the IO-free state machine
//! `incline_bridge::dds::link::DdsBridge`:
//! - controller → `MotorCommand` (`topics::MOTOR_COMMAND`) → ActuatorMotors (+
//!   OffboardControlMode 10 Hz, VehicleCommand OFFBOARD/arm) → DDS (`rt/fmu/in/...`)
//!   → Agent → PX4 (or the sim's DDS stand-in);
//! - `rt/fmu/out/sensor_combined` → `ImuSample` (`--imu-topic`); vehicle_status,
//!   acks, timesync → `LinkStatus` (`topics::LINK_STATUS`);
//! - woken by motor commands (1 ms timeout): ActuatorMotors first, then the DDS
//!   readers are drained;
//! - times are CLOCK_MONOTONIC ns; the DDS clock is CLOCK_REALTIME
//!   (`UXRCE_DDS_SYNCT = 1` with the Agent on this host), the offset taken once.
//!
//! - the operator's commands (`topics::OPERATOR`), as the MAVLink bridge takes them:
//!   `reset` → `DdsBridge::operator_reset` (hands-off after a takeover or a kill),
//!   `kill` → `DdsBridge::kill` with `bridge.kill_method`; `abort` is the controller's.
//!
//! Safety is the state machine's: ActuatorMotors only while PX4 reports OFFBOARD;
//! PX4 leaving OFFBOARD or disarming on its own ends the engagement for good
//! (`Failed`: nothing more is published, announced to the launcher); stale commands
//! stop everything so PX4's own offboard-loss failsafe engages; after a reset the
//! bridge never requests a mode nor arms again if the motors had been taken.

use std::time::Duration;

use incline_bridge::dds::link::{DdsBridge, DdsBridgeStats};
use incline_bridge::dds::participant::{BridgeIo, DdsError};
use incline_bridge::link::{BridgeParams, Sequence};
use incline_runtime::ipc::{self, Context};
use incline_runtime::msg::{
    Header, ImuSample, LinkStatus, MotorCommand, OperatorCommand, OperatorKind,
};
use incline_runtime::rt::monotonic_ns;
use incline_runtime::stats::{HopLatency, HopSummary, LoopStats, LoopSummary};
use serde::Serialize;

use super::bridge::{BridgeOptions, WatchdogEvent};
use super::mavlink_io::{unix_minus_monotonic_ns, write_atomically, SocketError};
use incline_runtime::msg::topics;

/// Longest sleep: the watchdog, OffboardControlMode and retry resolution, and the
/// longest a received DDS sample waits before it is read.
const WAIT: Duration = Duration::from_millis(1);
const MAX_WATCHDOG_EVENTS: usize = 256;

/// Set-up failures of the DDS bridge process.
#[derive(Debug, thiserror::Error)]
pub enum DdsNodeError {
    #[error(transparent)]
    Dds(#[from] DdsError),
    #[error(transparent)]
    Ipc(#[from] incline_runtime::ipc::IpcError),
    #[error(transparent)]
    Socket(#[from] SocketError),
}

/// Counters of the process around the state machine.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct DdsIoCounters {
    pub samples_received: u64,
    pub imu_published: u64,
    pub status_published: u64,
    pub publish_errors: u64,
    /// DDS writes that failed.
    pub write_errors: u64,
    /// Operator commands taken from `topics::OPERATOR` (published after the bridge
    /// started), and those for another process (`abort`) or unknown.
    pub operator_commands: u64,
    pub operator_commands_not_ours: u64,
}

/// What the DDS bridge process writes to `--timing-out` at exit (the keys the
/// launcher reads are shared with the MAVLink bridge's `BridgeReport`).
#[derive(Clone, Debug, Serialize)]
pub struct DdsBridgeReport {
    pub process: &'static str,
    pub autopilot: &'static str,
    pub domain_id: u16,
    pub actuator_motors_topic: String,
    pub wall_time_s: f64,
    /// Per motor command forwarded: publish − sample, DDS write returned − publish
    /// (the shared-memory hop, the wake-up, the encoding and the rustdds write).
    pub motor_command_to_dds_write_us: HopSummary,
    /// The event loop woken by motor commands: lateness = wake − publish.
    pub event_loop: LoopSummary,
    /// DDS clock minus CLOCK_MONOTONIC, ns.
    pub clock_offset_ns: Option<i64>,
    #[serde(flatten)]
    pub stats: DdsBridgeStats,
    /// The battery compensation's counters (flattened, as the MAVLink bridge's) and
    /// the last voltage PX4's battery_status reported, V.
    #[serde(flatten)]
    pub battery: incline_bridge::map::CompensationStats,
    pub battery_voltage_v: Option<f64>,
    pub commands_missed: u64,
    pub io: DdsIoCounters,
    pub watchdog_events: Vec<WatchdogEvent>,
    pub final_sequence: String,
    /// 1 when the bridge ended in `Failed` (PX4 left OFFBOARD or disarmed on its
    /// own, or the operator's kill; nothing but a kill's VehicleCommand was
    /// published after), else 0.
    pub sequence_failed: u64,
    /// Hands-off at exit (after a reset that followed a takeover or a kill).
    pub hands_off: bool,
    pub link_lost: bool,
}

/// What LinkStatus reports that, when it changes, is published at once.
fn status_key(b: &DdsBridge) -> (bool, bool, bool, u8, u64) {
    let v = b.view();
    (
        v.armed(),
        v.offboard(),
        b.link_lost(),
        v.status.map_or(0, |s| s.nav_state),
        b.stats().malformed,
    )
}

/// LinkStatus of the DDS link: `last_heartbeat_ns` = the last vehicle_status,
/// `custom_mode` = its `nav_state`, `timesync_rtt_ns` from timesync_status,
/// `frames_*` = DDS samples.
fn link_status(b: &DdsBridge, t_ns: u64, seq: u64, received: u64) -> LinkStatus {
    let v = b.view();
    LinkStatus {
        header: Header {
            sample_time_ns: v.last_status_ns.unwrap_or(0),
            publish_time_ns: t_ns,
            seq,
        },
        last_heartbeat_ns: v.last_status_ns.unwrap_or(0),
        custom_mode: v.status.map_or(0, |s| u32::from(s.nav_state)),
        armed: u8::from(v.armed()),
        offboard: u8::from(v.offboard()),
        link_lost: u8::from(b.link_lost()),
        _pad: 0,
        timesync_rtt_ns: v
            .timesync
            .map_or(0, |s| u64::from(s.round_trip_time) * 1000),
        frames_dropped: b.stats().malformed,
        frames_received: received,
    }
}

/// Runs the DDS bridge process until `stop()` is true (checked at least every
/// millisecond): see the module doc. `params.dds` must be validated (the config
/// does). Errors are set-up and shared-memory failures; failed DDS writes are
/// counted and the loop goes on.
pub fn run_dds_bridge(
    prefix: &str,
    params: &BridgeParams,
    opts: &BridgeOptions,
    stop: &dyn Fn() -> bool,
) -> Result<DdsBridgeReport, DdsNodeError> {
    let start_ns = monotonic_ns();
    let p = params.dds.clone();
    let mut io = BridgeIo::new(&p)?;
    let ctx = Context::with_name(prefix, "bridge")?;
    let command_timeout = Duration::from_secs_f64(p.command_timeout_s);
    let mut commands =
        ctx.subscriber_for::<MotorCommand>(topics::MOTOR_COMMAND, command_timeout)?;
    let mut imu_out = ctx.publisher::<ImuSample>(&opts.imu_topic)?;
    let mut status_out = ctx.publisher_for::<LinkStatus>(topics::LINK_STATUS)?;
    // Never stale: every command counts, whatever its age (older than the bridge's
    // start: not replayed).
    let mut operator = ctx.subscriber_for::<OperatorCommand>(topics::OPERATOR, Duration::MAX)?;
    let mut operator_cmds: Vec<OperatorCommand> = Vec::with_capacity(8);

    let mut bridge = DdsBridge::new(p.clone());
    bridge.set_clock_offset_ns(i64::try_from(unix_minus_monotonic_ns()).unwrap_or(i64::MAX));

    let mut hop = HopLatency::new();
    let mut event_loop = LoopStats::new(Duration::from_secs_f64(p.controller_period_s));
    let mut counters = DdsIoCounters::default();
    let mut watchdog_events = Vec::with_capacity(MAX_WATCHDOG_EVENTS);
    let mut last_command_ns: Option<u64> = None;
    let mut was_stale = false;
    let mut was_link_lost = bridge.link_lost();
    let mut last_sequence = bridge.sequence();
    let mut last_status_ns = 0u64;
    let mut last_status_key = None;
    let mut status_seq = 0u64;
    let status_period_ns = u64::try_from(opts.status_period.as_nanos()).unwrap_or(u64::MAX);

    if let Some(path) = &opts.ready_file {
        let ready = serde_json::json!({
            "pid": std::process::id(),
            "local_addr": format!("dds domain {}", p.domain_id),
        });
        write_atomically(path, &ready.to_string())?;
    }
    if opts.log_events {
        eprintln!(
            "incline-bridge: uXRCE-DDS (PX4 {:?}) on domain {}{}: {}",
            p.px4_release,
            p.domain_id,
            if p.loopback_only { ", loopback" } else { "" },
            io.topics.actuator_motors
        );
    }

    while !stop() {
        // 1. Sleep until a command arrives or the timeout.
        ipc::wait_any(&mut [&mut commands], WAIT)?;
        let woke_ns = monotonic_ns();

        // 2. The newest command, then ActuatorMotors first.
        let command = commands.take_new()?.map(|f| f.msg);
        if let Some(cmd) = &command {
            bridge.on_motor_command(woke_ns, cmd);
            event_loop.record_event(cmd.header.publish_time_ns, woke_ns);
            last_command_ns = Some(woke_ns);
        }
        operator.drain_each(|c| {
            if c.header.publish_time_ns >= start_ns && operator_cmds.len() < 8 {
                operator_cmds.push(*c);
            }
        })?;
        for cmd in operator_cmds.drain(..) {
            counters.operator_commands += 1;
            let before = sequence_name(&bridge.sequence());
            match cmd.kind() {
                Some(OperatorKind::ResetBridge) => {
                    let applied = bridge.operator_reset();
                    if opts.log_events {
                        let why_ignored = if matches!(bridge.sequence(), Sequence::Failed(_)) {
                            ": the kill is not acknowledged yet, it goes on"
                        } else {
                            ": nothing to reset"
                        };
                        let detail = match (applied, bridge.hands_off()) {
                            (false, _) => why_ignored,
                            (true, true) => "; hands-off: publishing only while PX4 is armed in OFFBOARD, never arming or requesting a mode",
                            (true, false) => "",
                        };
                        eprintln!(
                            "incline-bridge: operator reset {} ({before}){detail}",
                            if applied { "accepted" } else { "ignored" },
                        );
                    }
                }
                Some(OperatorKind::Kill) => {
                    bridge.kill(woke_ns, params.kill_method);
                    if opts.log_events {
                        eprintln!(
                            "incline-bridge: operator kill: {:?}, ActuatorMotors stopped ({before})",
                            params.kill_method
                        );
                    }
                }
                Some(OperatorKind::Abort) | None => counters.operator_commands_not_ours += 1,
            }
        }
        let motors_before = bridge.stats().motors_sent;
        let tick_ns = monotonic_ns();
        io.publish(bridge.tick(tick_ns));
        let sent_ns = monotonic_ns();
        if let Some(cmd) = &command {
            if bridge.stats().motors_sent > motors_before {
                hop.record(&cmd.header, sent_ns);
            }
        }

        // 3. What PX4 published (vehicle_status, sensor_combined, acks, ...).
        let rx_ns = monotonic_ns();
        counters.samples_received += io.poll(rx_ns, &mut bridge, |imu| match imu_out.publish(imu) {
            Ok(_) => counters.imu_published += 1,
            Err(_) => counters.publish_errors += 1,
        }) as u64;
        let now_ns = monotonic_ns();

        // 4. Link status, watchdog and sequence bookkeeping.
        let key = status_key(&bridge);
        if last_status_key != Some(key) || now_ns.saturating_sub(last_status_ns) >= status_period_ns
        {
            status_seq += 1;
            let st = link_status(&bridge, now_ns, status_seq, counters.samples_received);
            match status_out.publish(st) {
                Ok(_) => counters.status_published += 1,
                Err(_) => counters.publish_errors += 1,
            }
            last_status_key = Some(key);
            last_status_ns = now_ns;
        }
        let stale = bridge.commands_stale();
        if stale && !was_stale {
            let stale_since_ns = now_ns;
            let last = last_command_ns.unwrap_or(stale_since_ns);
            let ev = WatchdogEvent {
                stale_at_ns: stale_since_ns,
                last_command_ns: last,
                after_last_command_ms: stale_since_ns.saturating_sub(last) as f64 * 1e-6,
            };
            if watchdog_events.len() < MAX_WATCHDOG_EVENTS {
                watchdog_events.push(ev);
            }
            if opts.log_events {
                eprintln!(
                    "incline-bridge: motor commands stale {:.1} ms after the last one: not forwarding ({:?})",
                    ev.after_last_command_ms, p.command_failsafe
                );
            }
        } else if !stale && was_stale && opts.log_events {
            eprintln!("incline-bridge: motor commands fresh again");
        }
        was_stale = stale;
        let link_lost = bridge.link_lost();
        if link_lost != was_link_lost && opts.log_events {
            eprintln!(
                "incline-bridge: autopilot link {}",
                if link_lost {
                    "lost (no vehicle_status)"
                } else {
                    "up"
                }
            );
        }
        was_link_lost = link_lost;
        let seq = bridge.sequence();
        let changed = match (seq, last_sequence) {
            // Every failure, and a kill's acknowledgement, is an event of its own.
            (Sequence::Failed(a), Sequence::Failed(b)) => a != b,
            _ => std::mem::discriminant(&seq) != std::mem::discriminant(&last_sequence),
        };
        if changed {
            if opts.log_events {
                eprintln!("incline-bridge: sequence {}", sequence_name(&seq));
            }
            // For the launcher (its supervisor reads the bridge's stdout), as the
            // MAVLink bridge announces them.
            match seq {
                Sequence::Failed(why) => {
                    crate::nodes::announce(&format!("sequence failed {why:?}"))
                }
                Sequence::Active { .. } if bridge.hands_off() => {
                    crate::nodes::announce("sequence engaged hands-off")
                }
                _ => {}
            }
            last_sequence = seq;
        }
        if command.is_some() {
            event_loop.record_compute_ns(now_ns.saturating_sub(woke_ns));
        }
    }

    counters.write_errors = io.write_errors;
    Ok(DdsBridgeReport {
        process: "bridge",
        autopilot: "px4-dds",
        domain_id: p.domain_id,
        actuator_motors_topic: io.topics.actuator_motors.clone(),
        wall_time_s: monotonic_ns().saturating_sub(start_ns) as f64 * 1e-9,
        motor_command_to_dds_write_us: hop.summary(),
        event_loop: event_loop.summary(),
        clock_offset_ns: bridge.clock_offset_ns(),
        stats: bridge.stats(),
        battery: bridge.compensation_stats(),
        battery_voltage_v: bridge.battery_voltage().map(|(_, v)| v),
        commands_missed: commands.missed(),
        io: counters,
        watchdog_events,
        final_sequence: sequence_name(&bridge.sequence()),
        sequence_failed: u64::from(matches!(bridge.sequence(), Sequence::Failed(_))),
        hands_off: bridge.hands_off(),
        link_lost: bridge.link_lost(),
    })
}

/// The sequence as the logs and the report name it (as the MAVLink bridge's).
pub fn sequence_name(seq: &Sequence) -> String {
    match seq {
        Sequence::Idle => "idle".into(),
        Sequence::Streaming { .. } => "streaming OffboardControlMode before OFFBOARD".into(),
        Sequence::RequestingOffboard { .. } => "requesting OFFBOARD".into(),
        Sequence::Arming { .. } => "arming".into(),
        Sequence::Active { .. } => "active (armed, OFFBOARD)".into(),
        Sequence::Disarming { .. } => "disarming".into(),
        Sequence::Failed(why) => format!("failed: {why:?}"),
    }
}
