//! The `incline-bridge` process body ([`run_bridge`]), around the IO-free state
//! machine `incline_bridge::link::Bridge`:
//! - controller → `MotorCommand` (`topics::MOTOR_COMMAND`) → SET_ACTUATOR_CONTROL_TARGET
//!   (+ HEARTBEAT, OFFBOARD/arm, TIMESYNC, ATT_POS_MOCAP from `topics::MOCAP`) → UDP or
//!   serial → autopilot;
//! - autopilot → HIGHRES_IMU, HEARTBEAT → `ImuSample` (`--imu-topic`) and `LinkStatus`
//!   (`topics::LINK_STATUS`);
//! - event-driven: one poll(2) on the command and mocap event sockets and the UDP
//!   socket, with a short timeout so watchdog, heartbeats, TIMESYNC and retries run;
//! - the operator's commands (`topics::OPERATOR`, from `incline up`'s stdin): `reset`
//!   → `Bridge::operator_reset` (hands-off after a takeover or a kill: the motors
//!   only when the autopilot is armed in OFFBOARD again), `kill` → `Bridge::kill`
//!   with `bridge.kill_method`; `abort` is the controller's; each is logged once;
//! - times are CLOCK_MONOTONIC ns; signing time stamps add the Unix offset taken once.

use std::path::PathBuf;
use std::time::Duration;

use incline_bridge::codec::{DecodeStats, SigningKey};
use incline_bridge::link::{Bridge, BridgeParams, BridgeStats, Inbound, Sequence};
use incline_bridge::map::CompensationStats;
use incline_bridge::transport::{self, Received};
use incline_runtime::ipc::{self, Context, Publisher, Subscriber};
use incline_runtime::msg::{
    AutopilotText, Header, ImuSample, LinkStatus, MocapPose, MotorCommand, OperatorCommand,
    OperatorKind,
};
use incline_runtime::rt::monotonic_ns;
use incline_runtime::stats::{
    HopLatency, HopSummary, Latency, LatencySummary, LoopStats, LoopSummary,
};
use serde::Serialize;

use super::mavlink_io::{open_socket, write_atomically, RECV_BUF};
pub use super::mavlink_io::{unix_minus_monotonic_ns, SocketError};
use incline_runtime::msg::topics;

/// Longest sleep while motor commands are fresh (the watchdog resolution), and while
/// they are stale or absent (heartbeat, TIMESYNC and retry resolution).
const ACTIVE_WAIT: Duration = Duration::from_millis(1);
const IDLE_WAIT: Duration = Duration::from_millis(5);
/// Mocap older than this is not forwarded.
const MOCAP_STALE: Duration = Duration::from_millis(50);
/// Watchdog events kept for the timing report.
const MAX_WATCHDOG_EVENTS: usize = 256;
/// STATUSTEXTs listed in the report (the first ones; every one is counted and
/// published on `topics::AUTOPILOT_STATUSTEXT`).
pub const MAX_REPORTED_TEXTS: usize = 64;

/// How the bridge process runs besides its [`BridgeParams`].
#[derive(Clone, Debug)]
pub struct BridgeOptions {
    /// Topic the decoded IMU goes to (default [`topics::IMU`]).
    pub imu_topic: String,
    /// LinkStatus is published at least this often (and on every change).
    pub status_period: Duration,
    /// Written (atomically) once the sockets and ports exist: `{"pid", "local_addr"}`.
    pub ready_file: Option<PathBuf>,
    /// Print sequence, watchdog and link events on stderr.
    pub log_events: bool,
    /// Restarted mid-flight: [`Bridge::resuming`] (hands-off; setpoints only if the
    /// autopilot's first heartbeat says armed in OFFBOARD).
    pub resume: bool,
    /// The counters copied here every 100 ms (a page that survives a kill -9, read
    /// by the launcher: `nodes::lifecycle::CounterPublisher`).
    pub counters_file: Option<PathBuf>,
}

impl Default for BridgeOptions {
    fn default() -> Self {
        Self {
            imu_topic: topics::IMU.name().into(),
            status_period: Duration::from_millis(100),
            ready_file: None,
            log_events: true,
            resume: false,
            counters_file: None,
        }
    }
}

/// One engagement of the bridge's stale-command watchdog.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct WatchdogEvent {
    /// When the bridge saw the commands stale, ns (CLOCK_MONOTONIC).
    pub stale_at_ns: u64,
    /// Receive time of the last command before, ns.
    pub last_command_ns: u64,
    /// stale_at − last command, ms (the command timeout plus the wake-up resolution).
    pub after_last_command_ms: f64,
}

/// The codec's [`DecodeStats`] and their total of malformed frames.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct DecodeReport {
    #[serde(flatten)]
    pub stats: DecodeStats,
    pub malformed: u64,
}

/// One STATUSTEXT in the report.
#[derive(Clone, Debug, Serialize)]
pub struct ReportedText {
    /// Receive time since the bridge started, s.
    pub at_s: f64,
    pub severity: &'static str,
    pub text: String,
}

/// What the autopilot said (STATUSTEXT): the `autopilot_statustext` entry of the
/// report.
#[derive(Clone, Debug, Default, Serialize)]
pub struct StatusTextReport {
    /// Every STATUSTEXT from the autopilot's ids (the state machine's count).
    pub received: u64,
    /// Per MAV_SEVERITY name (`critical`, `info`, ...).
    pub by_severity: std::collections::BTreeMap<&'static str, u64>,
    /// The first [`MAX_REPORTED_TEXTS`], in order.
    pub texts: Vec<ReportedText>,
    /// Received but not in `texts` (beyond the bound, or dropped from the state
    /// machine's queue before the process took them).
    pub not_listed: u64,
    /// Published on `topics::AUTOPILOT_STATUSTEXT`.
    pub published: u64,
}

impl StatusTextReport {
    fn add(&mut self, at_s: f64, severity: u8, text: String) {
        let name = AutopilotText::severity_name(severity);
        *self.by_severity.entry(name).or_default() += 1;
        if self.texts.len() < MAX_REPORTED_TEXTS {
            self.texts.push(ReportedText {
                at_s,
                severity: name,
                text,
            });
        }
    }
}

/// Counters of the process around the state machine.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct BridgeIoCounters {
    pub datagrams_received: u64,
    pub frames_sent: u64,
    /// Sends dropped because the peer is not known yet (`udpin`).
    pub sends_dropped: u64,
    pub send_errors: u64,
    pub recv_errors: u64,
    pub imu_published: u64,
    pub attitude_received: u64,
    pub status_published: u64,
    pub publish_errors: u64,
    /// Operator commands taken from `topics::OPERATOR` (published after the bridge
    /// started), and those for another process (`abort`) or unknown.
    pub operator_commands: u64,
    pub operator_commands_not_ours: u64,
    /// Serial links: writes the port took only in part (the rest was queued, never
    /// half a frame lost), whole frames dropped because the queue was full, the
    /// largest queue, and bytes still queued when the bridge exited.
    pub serial_partial_writes: u64,
    pub serial_frames_dropped_queue_full: u64,
    pub serial_max_queued_bytes: u64,
    pub serial_bytes_unsent_at_exit: u64,
}

/// What the bridge process writes to `--timing-out` at exit.
#[derive(Clone, Debug, Serialize)]
pub struct BridgeReport {
    pub process: &'static str,
    pub autopilot_url: String,
    pub signing: bool,
    pub wall_time_s: f64,
    /// Per motor command forwarded: publish − sample, UDP send − publish (the
    /// shared-memory hop, the wake-up and the encoding), UDP send − sample.
    pub motor_command_to_udp_send_us: HopSummary,
    /// IMU sample → the SET_ACTUATOR_CONTROL_TARGET frame of a command computed from
    /// it sent on the socket (UDP send − sample, commands with `hold == 0` only), µs.
    pub imu_to_motor_frame_us: LatencySummary,
    /// TIMESYNC round trips, µs.
    pub timesync_rtt_us: LatencySummary,
    /// Autopilot clock minus ours, ns (last estimate).
    pub timesync_offset_ns: Option<i64>,
    /// The event loop woken by motor commands: lateness = wake − publish.
    pub event_loop: LoopSummary,
    /// The state machine's counters (flattened: `setpoints_sent`, ...).
    #[serde(flatten)]
    pub stats: BridgeStats,
    /// The battery compensation's counters (flattened: `voltage_reports`,
    /// `compensated_setpoints`, ...) and the last voltage the autopilot reported, V.
    #[serde(flatten)]
    pub battery: CompensationStats,
    pub battery_voltage_v: Option<f64>,
    /// Commands the subscriber never saw (overwritten before the bridge woke).
    pub commands_missed: u64,
    pub io: BridgeIoCounters,
    pub decode: DecodeReport,
    pub watchdog_events: Vec<WatchdogEvent>,
    pub final_sequence: String,
    /// The `udpin` peer the bridge locked to (None: not `udpin`, or never heard).
    pub autopilot_peer: Option<String>,
    /// Hands-off at exit (see `incline_bridge::link`).
    pub hands_off: bool,
    pub link_lost: bool,
    /// Every STATUSTEXT the autopilot sent (counts per severity, the first texts).
    pub statustext: StatusTextReport,
}

/// What LinkStatus reports that, when it changes, is published at once.
fn status_key(b: &Bridge) -> (bool, bool, bool, u32, u64) {
    let ap = b.autopilot();
    (
        ap.armed,
        ap.offboard,
        b.link_lost(),
        ap.custom_mode,
        b.decode_stats().malformed(),
    )
}

/// What the bridge's counter page holds: the names of its timing file's counters
/// (`launch::report::BridgeTiming`: top level, `io_*`, `decode_*`).
#[derive(Serialize)]
struct CounterView<'a> {
    #[serde(flatten)]
    stats: &'a BridgeStats,
    #[serde(flatten)]
    battery: &'a CompensationStats,
    commands_missed: u64,
    io: &'a BridgeIoCounters,
    decode: DecodeReport,
}

/// Runs the bridge process until `stop()` is true (checked once per wake-up, at least
/// every few ms): see the module doc. Check `params` with [`BridgeParams::validate`]
/// first. Errors are set-up failures and shared-memory failures; socket errors are
/// counted and the loop goes on.
pub fn run_bridge(
    prefix: &str,
    params: &BridgeParams,
    opts: &BridgeOptions,
    stop: &dyn Fn() -> bool,
) -> Result<BridgeReport, SocketError> {
    let mut node = BridgeNode::new(prefix, params, opts)?;
    while !stop() {
        node.wait()?;
        node.step()?;
    }
    Ok(node.finish())
}

/// The bridge process's state between wake-ups: its socket, its shared-memory ports,
/// the state machine and the report's figures. [`run_bridge`] is
/// `new`, then `wait` + `step` until stopped, then `finish`; tests drive the same
/// body one wake-up at a time.
pub struct BridgeNode {
    params: BridgeParams,
    opts: BridgeOptions,
    start_ns: u64,
    signing: bool,
    link: incline_bridge::transport::Transport,
    wake: Option<super::mavlink_io::SocketWake>,
    commands: Subscriber<MotorCommand>,
    mocap: Subscriber<MocapPose>,
    imu_out: Publisher<ImuSample>,
    status_out: Publisher<LinkStatus>,
    text_out: Publisher<AutopilotText>,
    operator: Subscriber<OperatorCommand>,
    operator_cmds: Vec<OperatorCommand>,
    texts: StatusTextReport,
    bridge: Bridge,
    buf: Vec<u8>,
    hop: HopLatency,
    imu_to_frame: Latency,
    rtt: Latency,
    event_loop: LoopStats,
    io: BridgeIoCounters,
    watchdog_events: Vec<WatchdogEvent>,
    last_command_ns: Option<u64>,
    was_stale: bool,
    was_link_lost: bool,
    last_sequence: Sequence,
    last_timesync_responses: u64,
    last_status_ns: u64,
    last_status_key: Option<(bool, bool, bool, u32, u64)>,
    status_period_ns: u64,
    counter_page: super::lifecycle::CounterPublisher,
    // Last: the ports above are dropped before their node.
    _ctx: Context,
}

impl BridgeNode {
    /// Opens the autopilot link and the shared-memory ports, builds the state machine
    /// and writes the ready file.
    pub fn new(
        prefix: &str,
        params: &BridgeParams,
        opts: &BridgeOptions,
    ) -> Result<Self, SocketError> {
        let start_ns = monotonic_ns();
        let key: Option<SigningKey> = params
            .signing_key_file
            .as_deref()
            .map(transport::load_signing_key)
            .transpose()?;
        let signing = key.is_some();
        // `udpin`: the peer is locked to the first source that speaks with the
        // autopilot's ids; every other source is foreign (counted, no state change).
        let (link, wake) = open_socket(&params.autopilot_url)?;
        let link = link.lock_on_first_peer();
        let ctx = Context::with_name(prefix, "bridge")?;
        let command_timeout = Duration::from_secs_f64(params.command_timeout_s);
        let commands =
            ctx.subscriber_for::<MotorCommand>(topics::MOTOR_COMMAND, command_timeout)?;
        let mocap = ctx.subscriber_for::<MocapPose>(topics::MOCAP, MOCAP_STALE)?;
        let imu_out = ctx.publisher::<ImuSample>(&opts.imu_topic)?;
        let status_out = ctx.publisher_for::<LinkStatus>(topics::LINK_STATUS)?;
        let text_out = ctx.publisher_for::<AutopilotText>(topics::AUTOPILOT_STATUSTEXT)?;
        // Never stale: every command counts, whatever its age (older than the bridge's
        // start: not replayed).
        let operator = ctx.subscriber_for::<OperatorCommand>(topics::OPERATOR, Duration::MAX)?;

        let mut bridge = Bridge::new(params.clone());
        if opts.resume {
            bridge = bridge.resuming();
            if opts.log_events {
                eprintln!("incline-bridge: resuming: hands-off until the autopilot's heartbeat says armed in OFFBOARD");
            }
        }
        if let Some(k) = key {
            bridge = bridge.with_signing(k, unix_minus_monotonic_ns());
        }
        if let Some(path) = &opts.ready_file {
            let local = link.local_addr().map(|a| a.to_string()).unwrap_or_default();
            let ready = serde_json::json!({ "pid": std::process::id(), "local_addr": local });
            write_atomically(path, &ready.to_string())?;
        }
        Ok(Self {
            start_ns,
            signing,
            link,
            wake,
            commands,
            mocap,
            imu_out,
            status_out,
            text_out,
            operator,
            operator_cmds: Vec::with_capacity(8),
            texts: StatusTextReport::default(),
            was_link_lost: bridge.link_lost(),
            last_sequence: bridge.sequence(),
            bridge,
            buf: vec![0u8; RECV_BUF],
            hop: HopLatency::new(),
            imu_to_frame: Latency::default(),
            rtt: Latency::default(),
            event_loop: LoopStats::new(Duration::from_secs_f64(params.controller_period_s)),
            io: BridgeIoCounters::default(),
            watchdog_events: Vec::with_capacity(MAX_WATCHDOG_EVENTS),
            last_command_ns: None,
            was_stale: false,
            last_timesync_responses: 0,
            last_status_ns: 0,
            last_status_key: None,
            status_period_ns: u64::try_from(opts.status_period.as_nanos()).unwrap_or(u64::MAX),
            counter_page: super::lifecycle::CounterPublisher::new(opts.counters_file.clone()),
            params: params.clone(),
            opts: opts.clone(),
            _ctx: ctx,
        })
    }

    /// The state machine's counters.
    pub fn stats(&self) -> BridgeStats {
        self.bridge.stats()
    }

    /// The process's own counters.
    pub fn io(&self) -> &BridgeIoCounters {
        &self.io
    }

    /// The state machine's sequence now.
    pub fn sequence(&self) -> Sequence {
        self.bridge.sequence()
    }

    /// The local address of the autopilot socket (UDP).
    pub fn local_addr(&self) -> Option<std::net::SocketAddr> {
        self.link.local_addr()
    }

    /// Sleeps until a command, a mocap pose or a datagram arrives, or the timeout
    /// (short while commands are fresh or serial bytes are queued).
    pub fn wait(&mut self) -> Result<(), SocketError> {
        let fresh = self.last_command_ns.is_some() && !self.bridge.commands_stale();
        let timeout = if fresh || self.link.wants_write() {
            ACTIVE_WAIT
        } else {
            IDLE_WAIT
        };
        match &mut self.wake {
            Some(w) => ipc::wait_any(&mut [&mut self.commands, &mut self.mocap, w], timeout)?,
            None => ipc::wait_any(&mut [&mut self.commands, &mut self.mocap], ACTIVE_WAIT)?,
        };
        Ok(())
    }

    /// One wake-up's work: the newest inputs, the state machine's step and its frames
    /// sent, what the autopilot sent taken, and the status, watchdog and sequence
    /// bookkeeping.
    pub fn step(&mut self) -> Result<(), SocketError> {
        let woke_ns = monotonic_ns();
        let opts = &self.opts;
        let bridge = &mut self.bridge;
        let io = &mut self.io;
        let link = &mut self.link;

        // 1. Latest inputs.
        let command = self.commands.take_new()?.map(|f| f.msg);
        if let Some(cmd) = &command {
            bridge.on_motor_command(woke_ns, cmd);
            self.event_loop
                .record_event(cmd.header.publish_time_ns, woke_ns);
            self.last_command_ns = Some(woke_ns);
        }
        if let Some(f) = self.mocap.take_new()? {
            bridge.on_mocap(woke_ns, &f.msg);
        }
        let (start_ns, operator_cmds) = (self.start_ns, &mut self.operator_cmds);
        self.operator.drain_each(|c| {
            if c.header.publish_time_ns >= start_ns && operator_cmds.len() < 8 {
                operator_cmds.push(*c);
            }
        })?;
        for cmd in operator_cmds.drain(..) {
            apply_operator(bridge, woke_ns, &cmd, io, opts.log_events);
        }

        // 2. Step and send (the actuator setpoint is the first frame of the batch).
        // The latencies end at the setpoint frame's own send (the first of the
        // batch), not after the heartbeat, TIMESYNC and mocap frames behind it.
        let setpoints_before = bridge.stats().setpoints_sent;
        let tick_ns = monotonic_ns();
        let mut setpoint_sent_ns = None;
        for (i, frame) in bridge.tick(tick_ns).frames().enumerate() {
            match link.send(frame) {
                Ok(true) => io.frames_sent += 1,
                Ok(false) => io.sends_dropped += 1,
                Err(_) => io.send_errors += 1,
            }
            if i == 0 {
                setpoint_sent_ns = Some(monotonic_ns());
            }
        }
        if let (Some(cmd), Some(sent_ns)) = (&command, setpoint_sent_ns) {
            if bridge.stats().setpoints_sent > setpoints_before {
                self.hop.record(&cmd.header, sent_ns);
                if cmd.hold == 0 {
                    self.imu_to_frame
                        .record_span(cmd.header.sample_time_ns, sent_ns);
                }
            }
        }

        // 3. What the autopilot sent (serial: a byte stream, frames cut anywhere).
        let buf = &mut self.buf;
        let imu_out = &mut self.imu_out;
        loop {
            match link.recv_any(buf, None) {
                Ok(Some(Received::Foreign { len, .. })) => {
                    bridge.on_foreign_datagram(&buf[..len]);
                }
                Ok(Some(Received::Peer(n))) => {
                    io.datagrams_received += 1;
                    let accepted_before = bridge.stats().autopilot_frames;
                    let rx_ns = monotonic_ns();
                    let (imu_published, publish_errors, attitude_received) = (
                        &mut io.imu_published,
                        &mut io.publish_errors,
                        &mut io.attitude_received,
                    );
                    let handle = |inbound| match inbound {
                        Inbound::Imu(imu) => match imu_out.publish(imu) {
                            Ok(_) => *imu_published += 1,
                            Err(_) => *publish_errors += 1,
                        },
                        Inbound::Attitude(_) => *attitude_received += 1,
                    };
                    if link.is_stream() {
                        bridge.on_stream_bytes(rx_ns, &buf[..n], handle);
                    } else {
                        bridge.on_datagram(rx_ns, &buf[..n], handle);
                    }
                    if link.peer_lock_pending() && bridge.stats().autopilot_frames > accepted_before
                    {
                        if let Some(src) = link.last_source() {
                            link.lock_peer(src);
                            if opts.log_events {
                                eprintln!("incline-bridge: autopilot peer locked to {src} (first source with the autopilot's system and component id); other sources are dropped and counted");
                            }
                        }
                    }
                }
                Ok(None) => break,
                Err(_) => {
                    io.recv_errors += 1;
                    break;
                }
            }
        }
        let _ = link.flush();
        while let Some(text) = bridge.pop_status_text() {
            if opts.log_events {
                eprintln!(
                    "incline-bridge: autopilot says [{}] {}",
                    AutopilotText::severity_name(text.severity),
                    text.text
                );
            }
            let header = Header {
                sample_time_ns: text.rx_ns,
                ..Header::default()
            };
            match self
                .text_out
                .publish(AutopilotText::new(header, text.severity, &text.text))
            {
                Ok(_) => self.texts.published += 1,
                Err(_) => io.publish_errors += 1,
            }
            let at_s = text.rx_ns.saturating_sub(start_ns) as f64 * 1e-9;
            self.texts.add(at_s, text.severity, text.text);
        }
        let now_ns = monotonic_ns();

        // 4. Link status, watchdog and sequence bookkeeping.
        let key = status_key(bridge);
        if self.last_status_key != Some(key)
            || now_ns.saturating_sub(self.last_status_ns) >= self.status_period_ns
        {
            match self.status_out.publish(bridge.status(now_ns)) {
                Ok(_) => io.status_published += 1,
                Err(_) => io.publish_errors += 1,
            }
            self.last_status_key = Some(key);
            self.last_status_ns = now_ns;
        }
        let stats = bridge.stats();
        if stats.timesync_responses > self.last_timesync_responses {
            self.last_timesync_responses = stats.timesync_responses;
            if let Some(r) = bridge.timesync_rtt_ns() {
                self.rtt.record_ns(r);
            }
        }
        let stale = bridge.commands_stale();
        if stale && !self.was_stale {
            let stale_at_ns = bridge.stale_since_ns().unwrap_or(now_ns);
            let last = self.last_command_ns.unwrap_or(stale_at_ns);
            let ev = WatchdogEvent {
                stale_at_ns,
                last_command_ns: last,
                after_last_command_ms: stale_at_ns.saturating_sub(last) as f64 * 1e-6,
            };
            if self.watchdog_events.len() < MAX_WATCHDOG_EVENTS {
                self.watchdog_events.push(ev);
            }
            if opts.log_events {
                eprintln!(
                    "incline-bridge: motor commands stale {:.1} ms after the last one: not forwarding ({:?})",
                    ev.after_last_command_ms, self.params.command_failsafe
                );
            }
        } else if !stale && self.was_stale && opts.log_events {
            eprintln!("incline-bridge: motor commands fresh again");
        }
        self.was_stale = stale;
        let link_lost = bridge.link_lost();
        if link_lost != self.was_link_lost && opts.log_events {
            eprintln!(
                "incline-bridge: autopilot link {}",
                if link_lost {
                    "lost (no heartbeat)"
                } else {
                    "up"
                }
            );
        }
        self.was_link_lost = link_lost;
        let seq = bridge.sequence();
        let changed = match (seq, self.last_sequence) {
            // Every failure, and a kill's acknowledgement, is an event of its own.
            (Sequence::Failed(a), Sequence::Failed(b)) => a != b,
            _ => std::mem::discriminant(&seq) != std::mem::discriminant(&self.last_sequence),
        };
        if changed {
            if opts.log_events {
                eprintln!("incline-bridge: sequence {}", sequence_name(&seq));
            }
            // For the launcher (its supervisor reads the bridge's stdout).
            match seq {
                Sequence::Failed(why) => {
                    crate::nodes::announce(&format!("sequence failed {why:?}"))
                }
                Sequence::Active { .. } if bridge.hands_off() => {
                    crate::nodes::announce("sequence engaged hands-off")
                }
                _ => {}
            }
            self.last_sequence = seq;
        }
        if command.is_some() {
            self.event_loop
                .record_compute_ns(now_ns.saturating_sub(woke_ns));
        }
        if self.counter_page.due(now_ns) {
            let view = CounterView {
                stats: &bridge.stats(),
                battery: &bridge.compensation_stats(),
                commands_missed: self.commands.missed(),
                io,
                decode: DecodeReport {
                    stats: *bridge.decode_stats(),
                    malformed: bridge.decode_stats().malformed(),
                },
            };
            self.counter_page.publish_serialized(now_ns, &view);
        }
        Ok(())
    }

    /// Drains a serial port's queue and builds the report.
    pub fn finish(mut self) -> BridgeReport {
        let link = &mut self.link;
        let io = &mut self.io;
        // A serial port gets what is queued (whole frames) before the port closes.
        if link.is_stream() {
            let _ = link.drain(Duration::from_millis(200));
            let w = link.write_stats();
            io.serial_partial_writes = w.partial_writes;
            io.serial_frames_dropped_queue_full = w.frames_dropped_queue_full;
            io.serial_max_queued_bytes = w.max_queued_bytes;
            io.serial_bytes_unsent_at_exit = link.queued_bytes() as u64;
        }
        let bridge = &self.bridge;
        let stats = bridge.stats();
        let texts = std::mem::take(&mut self.texts);
        BridgeReport {
            process: "bridge",
            autopilot_url: self.params.autopilot_url.clone(),
            signing: self.signing,
            wall_time_s: monotonic_ns().saturating_sub(self.start_ns) as f64 * 1e-9,
            motor_command_to_udp_send_us: self.hop.summary(),
            imu_to_motor_frame_us: self.imu_to_frame.summary(),
            timesync_rtt_us: self.rtt.summary(),
            timesync_offset_ns: bridge.timesync_offset_ns(),
            event_loop: self.event_loop.summary(),
            stats,
            battery: bridge.compensation_stats(),
            battery_voltage_v: bridge.battery_voltage().map(|(_, v)| v),
            commands_missed: self.commands.missed(),
            io: self.io,
            decode: DecodeReport {
                stats: *bridge.decode_stats(),
                malformed: bridge.decode_stats().malformed(),
            },
            watchdog_events: std::mem::take(&mut self.watchdog_events),
            final_sequence: sequence_name(&bridge.sequence()),
            autopilot_peer: self.link.locked_peer().map(|a| a.to_string()),
            hands_off: bridge.hands_off(),
            link_lost: bridge.link_lost(),
            statustext: StatusTextReport {
                received: stats.status_texts_received,
                not_listed: stats
                    .status_texts_received
                    .saturating_sub(texts.texts.len() as u64),
                ..texts
            },
        }
    }
}

/// One operator command: `reset` and `kill` are the bridge's, the rest another's.
fn apply_operator(
    bridge: &mut Bridge,
    t_ns: u64,
    cmd: &OperatorCommand,
    io: &mut BridgeIoCounters,
    log: bool,
) {
    io.operator_commands += 1;
    let before = sequence_name(&bridge.sequence());
    match cmd.kind() {
        Some(OperatorKind::ResetBridge) => {
            let applied = bridge.operator_reset();
            if log {
                if applied {
                    eprintln!(
                        "incline-bridge: operator reset accepted ({before} → {}){}",
                        sequence_name(&bridge.sequence()),
                        if bridge.hands_off() {
                            "; hands-off: setpoints only while the autopilot is armed in OFFBOARD, never arming or requesting a mode"
                        } else {
                            ""
                        }
                    );
                } else if matches!(bridge.sequence(), Sequence::Failed(_)) {
                    eprintln!(
                        "incline-bridge: operator reset ignored ({before}: the kill is not acknowledged yet, it goes on)"
                    );
                } else {
                    eprintln!(
                        "incline-bridge: operator reset ignored ({before}: nothing to reset)"
                    );
                }
            }
        }
        Some(OperatorKind::Kill) => {
            let method = bridge.params().kill_method;
            bridge.kill(t_ns, method);
            if log {
                eprintln!(
                    "incline-bridge: operator kill: {method:?}, setpoints stopped ({before})"
                );
            }
        }
        Some(OperatorKind::Abort) | None => io.operator_commands_not_ours += 1,
    }
}

fn sequence_name(seq: &Sequence) -> String {
    match seq {
        Sequence::Idle => "idle".into(),
        Sequence::Streaming { .. } => "streaming setpoints before OFFBOARD".into(),
        Sequence::RequestingOffboard { .. } => "requesting OFFBOARD".into(),
        Sequence::Arming { .. } => "arming".into(),
        Sequence::Active { .. } => "active (armed, OFFBOARD)".into(),
        Sequence::Disarming { .. } => "disarming".into(),
        Sequence::Failed(why) => format!("failed: {why:?}"),
    }
}

#[cfg(test)]
mod tests {
    /// The bridge forces a refused disarm only on the controller's contact test,
    /// read as the `motors_off` phase index of its commands.
    #[test]
    fn the_bridges_contact_phase_is_the_controllers_motors_off() {
        assert_eq!(
            incline_bridge::link::MOTORS_OFF_PHASE,
            incline_controller::Phase::MotorsOff as u8
        );
        assert_eq!(
            incline_controller::Phase::from_index(incline_bridge::link::MOTORS_OFF_PHASE),
            Some(incline_controller::Phase::MotorsOff)
        );
    }
}
