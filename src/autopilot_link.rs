//! The MAVLink hop as processes run it (SPEC §5), around the pure state machines of
//! `incline-bridge`:
//!
//! - [`run_bridge`]: the body of the `incline-bridge` process. controller →
//!   `MotorCommand` (shm, [`topics::MOTOR_COMMAND`]) → [`Bridge`] →
//!   SET_ACTUATOR_CONTROL_TARGET (+ HEARTBEAT, OFFBOARD/arm, TIMESYNC, ATT_POS_MOCAP
//!   from [`topics::MOCAP`]) → UDP/serial → autopilot; autopilot → HIGHRES_IMU,
//!   HEARTBEAT → `ImuSample` ([`topics::IMU`]) and `LinkStatus`
//!   ([`topics::LINK_STATUS`]) on shm. Event-driven: it sleeps in one poll(2) on the
//!   motor-command and mocap event sockets and the UDP socket, with a short timeout so
//!   the watchdog, heartbeats, TIMESYNC and command retries still run when nothing
//!   arrives.
//! - [`StandInLink`]: the sim's side, the PX4-style [`StandIn`] behind a real socket
//!   (`sim.autopilot_url`), driven by the sim once per physics tick
//!   ([`StandInLink::poll`], [`StandInLink::on_imu`], [`StandInLink::rotor_command`]).
//!
//! Times are CLOCK_MONOTONIC ns ([`monotonic_ns`]); signing time stamps add the
//! Unix-minus-monotonic offset taken once at start.

use std::net::{SocketAddr, UdpSocket};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use incline_bridge::codec::{DecodeStats, SigningKey};
use incline_bridge::link::{Bridge, BridgeParams, Inbound, Sequence};
use incline_bridge::standin::{StandIn, StandInParams, StandInState};
use incline_bridge::transport::{self, Address, Transport, TransportError};
use incline_runtime::ipc::{self, Context, IpcError, Wakeable};
use incline_runtime::msg::{ImuSample, LinkStatus, MocapPose, MotorCommand};
use incline_runtime::rt::monotonic_ns;
use incline_runtime::stats::{
    HopLatency, HopSummary, Latency, LatencySummary, LoopStats, LoopSummary,
};
use serde::Serialize;

/// Shared-memory topics of the bridge process.
pub mod topics {
    /// `MotorCommand` from the controller (read).
    pub const MOTOR_COMMAND: &str = "motor_command";
    /// `MocapPose` from the sim's motion capture (read, forwarded as ATT_POS_MOCAP).
    pub const MOCAP: &str = "mocap";
    /// `ImuSample` decoded from the autopilot's HIGHRES_IMU (written; the default of
    /// `--imu-topic`).
    pub const IMU: &str = "imu";
    /// `LinkStatus` (written, 10 Hz and on change).
    pub const LINK_STATUS: &str = "link_status";
}

/// Errors of the bridge process and the stand-in link set-up.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    #[error(transparent)]
    Ipc(#[from] IpcError),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("{what}: {source}")]
    Io {
        what: String,
        source: std::io::Error,
    },
}

/// Unix time minus CLOCK_MONOTONIC now, ns: what `with_signing` needs so signing time
/// stamps are Unix time (receivers that saw an earlier run refuse older ones).
pub fn unix_minus_monotonic_ns() -> u64 {
    let unix = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
        .unwrap_or(0);
    unix.saturating_sub(monotonic_ns())
}

/// A UDP socket's descriptor for [`ipc::wait_any`] (a clone of the transport's socket:
/// same open file, so readiness is the transport's).
#[derive(Debug)]
struct SocketWake(UdpSocket);

impl Wakeable for SocketWake {
    fn event_fd(&self) -> i32 {
        self.0.as_raw_fd()
    }
    /// Reports whether a datagram waits (the caller drains the transport itself).
    fn on_wake(&mut self) -> Result<usize, IpcError> {
        let mut b = [0u8; 1];
        Ok(usize::from(self.0.peek_from(&mut b).is_ok()))
    }
}

/// Opens `url` like [`Transport::open`], keeping a clone of a UDP socket to sleep on.
fn open_link(url: &str) -> Result<(Transport, Option<SocketWake>), TransportError> {
    let (socket, peer) = match Address::parse(url)? {
        Address::UdpOut(peer) => {
            let local = if peer.is_ipv4() {
                "0.0.0.0:0"
            } else {
                "[::]:0"
            };
            (UdpSocket::bind(local)?, Some(peer))
        }
        Address::UdpIn(addr) => (UdpSocket::bind(addr)?, None),
        Address::Serial { .. } => return Ok((Transport::open(url)?, None)),
    };
    let wake = socket.try_clone()?;
    // Shared with the transport (one open file): receives never block.
    wake.set_nonblocking(true)?;
    Ok((Transport::from_udp(socket, peer), Some(SocketWake(wake))))
}

/// Longest sleep while motor commands are fresh (the watchdog resolution), and while
/// they are stale or absent (heartbeat, TIMESYNC and retry resolution).
const ACTIVE_WAIT: Duration = Duration::from_millis(1);
const IDLE_WAIT: Duration = Duration::from_millis(5);
/// Mocap older than this is not forwarded.
const MOCAP_STALE: Duration = Duration::from_millis(50);
/// Largest datagram read.
const RECV_BUF: usize = 65_536;
/// Watchdog events kept for the timing report.
const MAX_WATCHDOG_EVENTS: usize = 256;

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
}

impl Default for BridgeOptions {
    fn default() -> Self {
        Self {
            imu_topic: topics::IMU.into(),
            status_period: Duration::from_millis(100),
            ready_file: None,
            log_events: true,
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

/// [`DecodeStats`] for the report.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct DecodeCounts {
    pub frames_ok: u64,
    pub malformed: u64,
    pub bad_magic: u64,
    pub truncated: u64,
    pub bad_flags: u64,
    pub unknown_msg_id: u64,
    pub bad_crc: u64,
    pub bad_payload: u64,
    pub unsigned_rejected: u64,
    pub bad_signature: u64,
    pub stale_timestamp: u64,
    pub bytes_skipped: u64,
}

impl From<&DecodeStats> for DecodeCounts {
    fn from(d: &DecodeStats) -> Self {
        Self {
            frames_ok: d.frames_ok,
            malformed: d.malformed(),
            bad_magic: d.bad_magic,
            truncated: d.truncated,
            bad_flags: d.bad_flags,
            unknown_msg_id: d.unknown_msg_id,
            bad_crc: d.bad_crc,
            bad_payload: d.bad_payload,
            unsigned_rejected: d.unsigned_rejected,
            bad_signature: d.bad_signature,
            stale_timestamp: d.stale_timestamp,
            bytes_skipped: d.bytes_skipped,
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
    /// TIMESYNC round trips, µs.
    pub timesync_rtt_us: LatencySummary,
    /// Autopilot clock minus ours, ns (last estimate).
    pub timesync_offset_ns: Option<i64>,
    /// The event loop woken by motor commands: lateness = wake − publish.
    pub event_loop: LoopSummary,
    pub commands_received: u64,
    /// Commands the subscriber never saw (overwritten before the bridge woke).
    pub commands_missed: u64,
    pub setpoints_sent: u64,
    pub failsafe_setpoints_sent: u64,
    pub stale_events: u64,
    pub link_lost_events: u64,
    pub wrong_system_frames: u64,
    pub commands_sent: u64,
    pub acks_received: u64,
    pub imu_received: u64,
    pub mocap_sent: u64,
    pub timesync_responses: u64,
    pub io: BridgeIoCounters,
    pub decode: DecodeCounts,
    pub watchdog_events: Vec<WatchdogEvent>,
    pub final_sequence: String,
    pub link_lost: bool,
}

fn write_atomically(path: &Path, contents: &str) -> Result<(), LinkError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, contents)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|source| LinkError::Io {
            what: format!("writing {}", path.display()),
            source,
        })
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

/// Runs the bridge process until `stop()` is true (checked once per wake-up, at least
/// every few ms): see the module doc. Check `params` with [`BridgeParams::validate`]
/// first. Errors are set-up failures and shared-memory failures; socket errors are
/// counted and the loop goes on.
pub fn run_bridge(
    prefix: &str,
    params: &BridgeParams,
    opts: &BridgeOptions,
    stop: &dyn Fn() -> bool,
) -> Result<BridgeReport, LinkError> {
    let start_ns = monotonic_ns();
    let key: Option<SigningKey> = params
        .signing_key_file
        .as_deref()
        .map(transport::load_signing_key)
        .transpose()?;
    let signing = key.is_some();
    let (mut link, mut wake) = open_link(&params.autopilot_url)?;
    let ctx = Context::with_name(prefix, "bridge")?;
    let command_timeout = Duration::from_secs_f64(params.command_timeout_s);
    let mut commands = ctx.subscriber::<MotorCommand>(topics::MOTOR_COMMAND, command_timeout)?;
    let mut mocap = ctx.subscriber::<MocapPose>(topics::MOCAP, MOCAP_STALE)?;
    let mut imu_out = ctx.publisher::<ImuSample>(&opts.imu_topic)?;
    let mut status_out = ctx.publisher::<LinkStatus>(topics::LINK_STATUS)?;

    let mut bridge = Bridge::new(params.clone());
    if let Some(k) = key {
        bridge = bridge.with_signing(k, unix_minus_monotonic_ns());
    }

    let mut buf = vec![0u8; RECV_BUF];
    let mut hop = HopLatency::new();
    let mut rtt = Latency::default();
    let mut event_loop = LoopStats::new(Duration::from_secs_f64(params.controller_period_s));
    let mut io = BridgeIoCounters::default();
    let mut watchdog_events = Vec::with_capacity(MAX_WATCHDOG_EVENTS);
    let mut last_command_ns: Option<u64> = None;
    let mut was_stale = false;
    let mut was_link_lost = bridge.link_lost();
    let mut last_sequence = bridge.sequence();
    let mut last_timesync_responses = 0;
    let mut last_status_ns = 0u64;
    let mut last_status_key = None;
    let status_period_ns = u64::try_from(opts.status_period.as_nanos()).unwrap_or(u64::MAX);

    if let Some(path) = &opts.ready_file {
        let local = link.local_addr().map(|a| a.to_string()).unwrap_or_default();
        let ready = serde_json::json!({ "pid": std::process::id(), "local_addr": local });
        write_atomically(path, &ready.to_string())?;
    }

    while !stop() {
        // 1. Sleep until a command, a mocap pose or a datagram arrives, or the timeout.
        let fresh = last_command_ns.is_some() && !bridge.commands_stale();
        let timeout = if fresh { ACTIVE_WAIT } else { IDLE_WAIT };
        match &mut wake {
            Some(w) => ipc::wait_any(&mut [&mut commands, &mut mocap, w], timeout)?,
            None => ipc::wait_any(&mut [&mut commands, &mut mocap], ACTIVE_WAIT)?,
        };
        let woke_ns = monotonic_ns();

        // 2. Latest inputs.
        let command = commands.take_new()?.map(|f| f.msg);
        if let Some(cmd) = &command {
            bridge.on_motor_command(woke_ns, cmd);
            event_loop.record_event(cmd.header.publish_time_ns, woke_ns);
            last_command_ns = Some(woke_ns);
        }
        if let Some(f) = mocap.take_new()? {
            bridge.on_mocap(woke_ns, &f.msg);
        }

        // 3. Step and send (the actuator setpoint is the first frame of the batch).
        let setpoints_before = bridge.stats().setpoints_sent;
        let tick_ns = monotonic_ns();
        for frame in bridge.tick(tick_ns).frames() {
            match link.send(frame) {
                Ok(true) => io.frames_sent += 1,
                Ok(false) => io.sends_dropped += 1,
                Err(_) => io.send_errors += 1,
            }
        }
        let sent_ns = monotonic_ns();
        if let Some(cmd) = &command {
            if bridge.stats().setpoints_sent > setpoints_before {
                hop.record(&cmd.header, sent_ns);
            }
        }

        // 4. What the autopilot sent (serial: a byte stream, frames cut anywhere).
        loop {
            match link.recv(&mut buf, None) {
                Ok(Some(n)) => {
                    io.datagrams_received += 1;
                    let rx_ns = monotonic_ns();
                    let handle = |inbound| match inbound {
                        Inbound::Imu(imu) => match imu_out.publish(imu) {
                            Ok(_) => io.imu_published += 1,
                            Err(_) => io.publish_errors += 1,
                        },
                        Inbound::Attitude(_) => io.attitude_received += 1,
                    };
                    if link.is_stream() {
                        bridge.on_stream_bytes(rx_ns, &buf[..n], handle);
                    } else {
                        bridge.on_datagram(rx_ns, &buf[..n], handle);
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
                    text.severity, text.text
                );
            }
        }
        let now_ns = monotonic_ns();

        // 5. Link status, watchdog and sequence bookkeeping.
        let key = status_key(&bridge);
        if last_status_key != Some(key) || now_ns.saturating_sub(last_status_ns) >= status_period_ns
        {
            match status_out.publish(bridge.status(now_ns)) {
                Ok(_) => io.status_published += 1,
                Err(_) => io.publish_errors += 1,
            }
            last_status_key = Some(key);
            last_status_ns = now_ns;
        }
        let stats = bridge.stats();
        if stats.timesync_responses > last_timesync_responses {
            last_timesync_responses = stats.timesync_responses;
            if let Some(r) = bridge.timesync_rtt_ns() {
                rtt.record_ns(r);
            }
        }
        let stale = bridge.commands_stale();
        if stale && !was_stale {
            let stale_at_ns = bridge.stale_since_ns().unwrap_or(now_ns);
            let last = last_command_ns.unwrap_or(stale_at_ns);
            let ev = WatchdogEvent {
                stale_at_ns,
                last_command_ns: last,
                after_last_command_ms: stale_at_ns.saturating_sub(last) as f64 * 1e-6,
            };
            if watchdog_events.len() < MAX_WATCHDOG_EVENTS {
                watchdog_events.push(ev);
            }
            if opts.log_events {
                eprintln!(
                    "incline-bridge: motor commands stale {:.1} ms after the last one: not forwarding ({:?})",
                    ev.after_last_command_ms, params.command_failsafe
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
                    "lost (no heartbeat)"
                } else {
                    "up"
                }
            );
        }
        was_link_lost = link_lost;
        let seq = bridge.sequence();
        if std::mem::discriminant(&seq) != std::mem::discriminant(&last_sequence) {
            if opts.log_events {
                eprintln!("incline-bridge: sequence {}", describe(&seq));
            }
            last_sequence = seq;
        }
        if command.is_some() {
            event_loop.record_compute_ns(now_ns.saturating_sub(woke_ns));
        }
    }

    let stats = bridge.stats();
    Ok(BridgeReport {
        process: "bridge",
        autopilot_url: params.autopilot_url.clone(),
        signing,
        wall_time_s: monotonic_ns().saturating_sub(start_ns) as f64 * 1e-9,
        motor_command_to_udp_send_us: hop.summary(),
        timesync_rtt_us: rtt.summary(),
        timesync_offset_ns: bridge.timesync_offset_ns(),
        event_loop: event_loop.summary(),
        commands_received: stats.commands_received,
        commands_missed: commands.missed(),
        setpoints_sent: stats.setpoints_sent,
        failsafe_setpoints_sent: stats.failsafe_setpoints_sent,
        stale_events: stats.stale_events,
        link_lost_events: stats.link_lost_events,
        wrong_system_frames: stats.wrong_system_frames,
        commands_sent: stats.commands_sent,
        acks_received: stats.acks_received,
        imu_received: stats.imu_received,
        mocap_sent: stats.mocap_sent,
        timesync_responses: stats.timesync_responses,
        io,
        decode: DecodeCounts::from(bridge.decode_stats()),
        watchdog_events,
        final_sequence: describe(&bridge.sequence()),
        link_lost: bridge.link_lost(),
    })
}

fn describe(seq: &Sequence) -> String {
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

/// Counters of a [`StandInLink`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct StandInLinkCounters {
    pub datagrams_received: u64,
    pub frames_sent: u64,
    /// Sends dropped because no companion was heard yet (`udpin`).
    pub sends_dropped: u64,
    pub send_errors: u64,
    pub recv_errors: u64,
}

/// The sim's autopilot: the PX4-style [`StandIn`] listening on a socket. The sim calls
/// [`poll`](Self::poll) once per physics tick, [`on_imu`](Self::on_imu) per IMU
/// sample, and applies [`rotor_command`](Self::rotor_command). Never blocks (except
/// [`wait_readable`](Self::wait_readable), which a loop with nothing else to wait on
/// may use), never fails after [`open`](Self::open): socket errors are counted.
#[derive(Debug)]
pub struct StandInLink {
    transport: Transport,
    wake: Option<SocketWake>,
    standin: StandIn,
    buf: Vec<u8>,
    last_setpoint_usec: u64,
    setpoint_age: Latency,
    counters: StandInLinkCounters,
}

impl StandInLink {
    /// Opens `params.autopilot_url` (normally `udpin:…`: replies go to the companion
    /// once it has sent something).
    pub fn open(params: StandInParams) -> Result<Self, LinkError> {
        let (transport, wake) = open_link(&params.autopilot_url)?;
        Ok(Self {
            transport,
            wake,
            standin: StandIn::new(params),
            buf: vec![0u8; RECV_BUF],
            last_setpoint_usec: 0,
            setpoint_age: Latency::default(),
            counters: StandInLinkCounters::default(),
        })
    }

    /// The stand-in of a run's configuration: listens on `sim.autopilot_url`, uses the
    /// bridge's throttle map (the two must be equal) and, when
    /// `bridge.signing_key_file` is set, the same key (signing link 0).
    pub fn from_config(cfg: &crate::config::Config) -> Result<Self, LinkError> {
        let params = StandInParams {
            autopilot_url: cfg.sim.autopilot_url.clone(),
            map: cfg.bridge.map.clone(),
            companion_system_id: cfg.bridge.system_id,
            system_id: cfg.bridge.autopilot_system_id,
            component_id: cfg.bridge.autopilot_component_id,
            // The sim's plant (and its IMU) starts with the run, after arming.
            prearm_imu_check: false,
            // As bridge/README.md sets it on the vehicle, for a 500 Hz HIGHRES_IMU.
            px4: incline_bridge::standin::Px4Params {
                IMU_INTEG_RATE: 1000.0,
                ..Default::default()
            },
            ..StandInParams::default()
        };
        let link = Self::open(params)?;
        Ok(match cfg.bridge.signing_key_file.as_deref() {
            Some(path) => {
                let key = transport::load_signing_key(path)?;
                link.with_signing(key, 0, unix_minus_monotonic_ns())
            }
            None => link,
        })
    }

    /// Signs everything sent and requires signed frames (see `StandIn::with_signing`).
    pub fn with_signing(mut self, key: SigningKey, link_id: u8, unix_offset_ns: u64) -> Self {
        self.standin = self.standin.with_signing(key, link_id, unix_offset_ns);
        self
    }

    /// The bound local address (UDP).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        self.transport.local_addr()
    }

    /// Handles every datagram waiting (received at `now_ns`), advances the stand-in to
    /// `now_ns` and sends what it has. Returns the datagrams handled.
    pub fn poll(&mut self, now_ns: u64) -> usize {
        let mut n = 0;
        loop {
            match self.transport.recv(&mut self.buf, None) {
                Ok(Some(len)) => {
                    n += 1;
                    self.counters.datagrams_received += 1;
                    if self.transport.is_stream() {
                        self.standin.on_stream_bytes(now_ns, &self.buf[..len]);
                    } else {
                        self.standin.on_datagram(now_ns, &self.buf[..len]);
                    }
                }
                Ok(None) => break,
                Err(_) => {
                    self.counters.recv_errors += 1;
                    break;
                }
            }
        }
        let usec = self.standin.state().setpoint_time_usec;
        if usec != self.last_setpoint_usec {
            self.last_setpoint_usec = usec;
            self.setpoint_age
                .record_span(usec.saturating_mul(1000), now_ns);
        }
        self.flush(now_ns);
        n
    }

    fn flush(&mut self, now_ns: u64) {
        for frame in self.standin.tick(now_ns).frames() {
            match self.transport.send(frame) {
                Ok(true) => self.counters.frames_sent += 1,
                Ok(false) => self.counters.sends_dropped += 1,
                Err(_) => self.counters.send_errors += 1,
            }
        }
    }

    /// Sends an IMU sample of the plant as HIGHRES_IMU now (time_usec = its sample
    /// time), with whatever else is due at `now_ns`.
    pub fn on_imu(&mut self, now_ns: u64, imu: &ImuSample) {
        self.standin.on_imu(now_ns, imu);
        self.flush(now_ns);
    }

    /// Rotor speeds the plant applies, rad/s; `None` while disarmed.
    pub fn rotor_command(&self) -> Option<[f64; 4]> {
        self.standin.rotor_command()
    }

    pub fn state(&self) -> StandInState {
        self.standin.state()
    }

    pub fn standin(&self) -> &StandIn {
        &self.standin
    }

    pub fn counters(&self) -> StandInLinkCounters {
        self.counters
    }

    /// Age of each new setpoint when [`poll`](Self::poll) applied it: poll time − the
    /// setpoint's time_usec (the motor command's sensor sample time), µs. Meaningful
    /// when `now_ns` is CLOCK_MONOTONIC; includes the wait until the next poll.
    pub fn setpoint_age(&self) -> LatencySummary {
        self.setpoint_age.summary()
    }

    /// Sleeps until a datagram waits or `timeout` passes (ms resolution); true when
    /// one waits. Serial links return false at once.
    pub fn wait_readable(&mut self, timeout: Duration) -> bool {
        match &mut self.wake {
            Some(w) => ipc::wait_any(&mut [w], timeout).is_ok_and(|bits| bits != 0),
            None => false,
        }
    }
}
