//! The only IO of the crate: thin socket wrappers around the codecs.
//!
//! - [`NatNetClient`]: NAT_CONNECT → SERVERINFO, NAT_REQUEST_MODELDEF → MODELDEF, then
//!   frames from the multicast group (joined on the configured interface) or, for a
//!   unicast server, on the command socket (kept alive every `keepalive`).
//! - [`NatNetServer`]: answers connect / model-def / keep-alive / frame requests on the
//!   command port and sends frames to the multicast group or to every live unicast
//!   client; [`NatNetServer::run`] paces frames at a rate until told to stop.
//! - [`PoseReceiver`]: a client plus the frame map and the gate: the mocap client
//!   process's loop body (`next` → accepted `MocapPose` stamped with the receive
//!   time minus the reported latency, or the reason it was rejected).
//! - Malformed packets are dropped and counted ([`ClientStats`], [`ServerStats`]).
//! - Times are CLOCK_MONOTONIC ns ([`monotonic_ns`]), the clock of every header.

use std::io;
use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4, UdpSocket};
use std::os::fd::AsRawFd;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use incline_runtime::msg::MocapPose;

use crate::config::{MocapConfig, ServerConfig};
use crate::frame::{FrameMap, MocapFramePose};
use crate::gate::{Candidate, Gate, Rejection};
use crate::natnet::{
    self, FrameOfData, FrameTiming, ModelDef, RigidBody, RigidBodyDef, ServerInfo, Version,
};

/// CLOCK_MONOTONIC now, ns.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the valid pointer it is given.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Waits until one of `fds` (at most two) is readable or `timeout` passes; the
/// readable index. No allocation.
fn poll_readable(fds: &[i32], timeout: Duration) -> io::Result<Option<usize>> {
    let mut p = [libc::pollfd {
        fd: -1,
        events: libc::POLLIN,
        revents: 0,
    }; 2];
    let n_fds = fds.len().min(2);
    for (slot, &fd) in p.iter_mut().zip(fds) {
        slot.fd = fd;
    }
    let ms = timeout.as_millis().min(i32::MAX as u128) as i32;
    // SAFETY: `p` is a valid array of at least `n_fds` pollfd structs for the call.
    let n = unsafe { libc::poll(p.as_mut_ptr(), n_fds as libc::nfds_t, ms) };
    if n < 0 {
        let e = io::Error::last_os_error();
        return if e.kind() == io::ErrorKind::Interrupted {
            Ok(None)
        } else {
            Err(e)
        };
    }
    Ok(p[..n_fds]
        .iter()
        .position(|x| x.revents & libc::POLLIN != 0))
}

/// What a client received and dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ClientStats {
    pub packets: u64,
    pub frames: u64,
    /// Dropped: header, layout, count or size inconsistent.
    pub malformed: u64,
    /// Well-formed but not for us (other message ids, late SERVERINFO, ...).
    pub ignored: u64,
}

/// A NatNet client: the connection handshake, then frames.
#[derive(Debug)]
pub struct NatNetClient {
    cmd: UdpSocket,
    data: Option<UdpSocket>,
    server: SocketAddr,
    pub info: ServerInfo,
    pub model: ModelDef,
    frame: FrameOfData,
    buf: Vec<u8>,
    out: Vec<u8>,
    keepalive: Duration,
    last_keepalive: Instant,
    pub stats: ClientStats,
}

fn timed_out(what: &str) -> io::Error {
    io::Error::new(
        io::ErrorKind::TimedOut,
        format!("NatNet server did not answer {what}"),
    )
}

impl NatNetClient {
    /// Connects to the server's command port; `multicast_interface` is where the
    /// group is joined if the server streams multicast.
    pub fn connect(
        server: SocketAddr,
        multicast_interface: Ipv4Addr,
        timeout: Duration,
        keepalive: Duration,
    ) -> io::Result<Self> {
        let cmd = UdpSocket::bind((Ipv4Addr::UNSPECIFIED, 0))?;
        let mut out = Vec::with_capacity(64);
        let mut buf = vec![0u8; natnet::MAX_PACKET + 1];
        let deadline = Instant::now() + timeout;
        let mut stats = ClientStats::default();
        // NAT_CONNECT, re-sent every 200 ms until SERVERINFO.
        let info = loop {
            natnet::encode_request(natnet::NAT_CONNECT, "Ping", &mut out);
            cmd.send_to(&out, server)?;
            let resend = (Instant::now() + Duration::from_millis(200)).min(deadline);
            let mut got = None;
            while got.is_none() {
                let now = Instant::now();
                if now >= resend {
                    break;
                }
                cmd.set_read_timeout(Some(resend - now))?;
                match cmd.recv_from(&mut buf) {
                    Ok((n, _)) => {
                        stats.packets += 1;
                        match natnet::decode_server_info(&buf[..n]) {
                            Ok(i) => got = Some(i),
                            Err(natnet::DecodeError::WrongMessage(_)) => stats.ignored += 1,
                            Err(_) => stats.malformed += 1,
                        }
                    }
                    Err(e)
                        if matches!(
                            e.kind(),
                            io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                        ) => {}
                    Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {}
                    Err(e) => return Err(e),
                }
            }
            if let Some(i) = got {
                break i;
            }
            if Instant::now() >= deadline {
                return Err(timed_out("NAT_CONNECT"));
            }
        };
        info.natnet_version
            .check()
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, e.to_string()))?;
        let data = if info.multicast {
            let group = Ipv4Addr::from(info.multicast_group);
            let s = bind_reuse(SocketAddrV4::new(Ipv4Addr::UNSPECIFIED, info.data_port))?;
            s.join_multicast_v4(&group, &multicast_interface)?;
            Some(s)
        } else {
            None
        };
        let mut c = Self {
            cmd,
            data,
            server,
            info,
            model: ModelDef::default(),
            frame: FrameOfData::default(),
            buf,
            out,
            keepalive,
            last_keepalive: Instant::now(),
            stats,
        };
        c.request_model_def(deadline)?;
        Ok(c)
    }

    fn request_model_def(&mut self, deadline: Instant) -> io::Result<()> {
        loop {
            natnet::encode_request(natnet::NAT_REQUEST_MODELDEF, "", &mut self.out);
            self.cmd.send_to(&self.out, self.server)?;
            let resend = (Instant::now() + Duration::from_millis(200)).min(deadline);
            loop {
                let now = Instant::now();
                if now >= resend {
                    break;
                }
                self.cmd.set_read_timeout(Some(resend - now))?;
                match self.cmd.recv_from(&mut self.buf) {
                    Ok((n, _)) => {
                        self.stats.packets += 1;
                        match natnet::decode_model_def(&self.buf[..n], self.info.natnet_version) {
                            Ok(m) => {
                                self.model = m;
                                return Ok(());
                            }
                            Err(natnet::DecodeError::WrongMessage(_)) => self.stats.ignored += 1,
                            Err(_) => self.stats.malformed += 1,
                        }
                    }
                    Err(e)
                        if matches!(
                            e.kind(),
                            io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                        ) => {}
                    Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => {}
                    Err(e) => return Err(e),
                }
            }
            if Instant::now() >= deadline {
                return Err(timed_out("NAT_REQUEST_MODELDEF"));
            }
        }
    }

    /// The rigid-body name the server gave for `id` (from its model definitions).
    pub fn rigid_body_name(&self, id: i32) -> Option<&str> {
        self.model
            .rigid_bodies
            .iter()
            .find(|d| d.id == id)
            .map(|d| d.name.as_str())
    }

    fn maybe_keepalive(&mut self) -> io::Result<()> {
        if self.data.is_none() && self.last_keepalive.elapsed() >= self.keepalive {
            natnet::encode_request(natnet::NAT_KEEPALIVE, "", &mut self.out);
            self.cmd.send_to(&self.out, self.server)?;
            self.last_keepalive = Instant::now();
        }
        Ok(())
    }

    /// Waits up to `timeout` for the next well-formed frame; `None` on timeout.
    /// Malformed and foreign packets are counted and skipped. The frame comes with
    /// its receive time (CLOCK_MONOTONIC ns).
    pub fn recv_frame(&mut self, timeout: Duration) -> io::Result<Option<(&FrameOfData, u64)>> {
        let deadline = Instant::now() + timeout;
        loop {
            self.maybe_keepalive()?;
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            let wait = (deadline - now).min(self.keepalive);
            let fds = [
                self.cmd.as_raw_fd(),
                self.data.as_ref().map_or(-1, |d| d.as_raw_fd()),
            ];
            let n_fds = if self.data.is_some() { 2 } else { 1 };
            let Some(i) = poll_readable(&fds[..n_fds], wait)? else {
                continue;
            };
            let sock = if i == 0 {
                &self.cmd
            } else {
                self.data.as_ref().unwrap_or(&self.cmd)
            };
            sock.set_nonblocking(true)?;
            let r = sock.recv_from(&mut self.buf);
            sock.set_nonblocking(false)?;
            let n = match r {
                Ok((n, _)) => n,
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::ConnectionRefused
                    ) =>
                {
                    continue
                }
                Err(e) => return Err(e),
            };
            let t = monotonic_ns();
            self.stats.packets += 1;
            match natnet::classify(&self.buf[..n]) {
                Ok(natnet::ServerMessage::FrameOfData) => {
                    match natnet::decode_frame_into(
                        &self.buf[..n],
                        self.info.natnet_version,
                        &mut self.frame,
                    ) {
                        Ok(()) => {
                            self.stats.frames += 1;
                            return Ok(Some((&self.frame, t)));
                        }
                        Err(_) => self.stats.malformed += 1,
                    }
                }
                Ok(_) => self.stats.ignored += 1,
                Err(_) => self.stats.malformed += 1,
            }
        }
    }

    /// Tells a unicast server we are leaving (best effort).
    pub fn disconnect(&mut self) {
        natnet::encode_request(natnet::NAT_DISCONNECT, "", &mut self.out);
        let _ = self.cmd.send_to(&self.out, self.server);
    }
}

fn bind_reuse(addr: SocketAddrV4) -> io::Result<UdpSocket> {
    // SO_REUSEADDR before bind, so several clients on one machine share the data
    // port (as Motive's own clients do).
    // SAFETY: plain socket(2)/setsockopt(2)/bind(2) on a descriptor we own; the
    // descriptor is handed to UdpSocket (which closes it) or closed on error.
    unsafe {
        let fd = libc::socket(libc::AF_INET, libc::SOCK_DGRAM | libc::SOCK_CLOEXEC, 0);
        if fd < 0 {
            return Err(io::Error::last_os_error());
        }
        let one: libc::c_int = 1;
        libc::setsockopt(
            fd,
            libc::SOL_SOCKET,
            libc::SO_REUSEADDR,
            &one as *const _ as *const libc::c_void,
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        );
        let sa = libc::sockaddr_in {
            sin_family: libc::AF_INET as libc::sa_family_t,
            sin_port: addr.port().to_be(),
            sin_addr: libc::in_addr {
                s_addr: u32::from(*addr.ip()).to_be(),
            },
            sin_zero: [0; 8],
        };
        if libc::bind(
            fd,
            &sa as *const _ as *const libc::sockaddr,
            std::mem::size_of::<libc::sockaddr_in>() as libc::socklen_t,
        ) < 0
        {
            let e = io::Error::last_os_error();
            libc::close(fd);
            return Err(e);
        }
        use std::os::fd::FromRawFd;
        Ok(UdpSocket::from_raw_fd(fd))
    }
}

/// What the mocap client process gets per received frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PoseEvent {
    Accepted(MocapPose),
    Rejected(Rejection),
    /// The frame did not carry the configured rigid body.
    Missing,
}

/// The client of whichever protocol `mocap.source` names.
#[derive(Debug)]
pub enum MocapClient {
    NatNet(NatNetClient),
    Qtm(QtmClient),
}

/// Client + frame map + gate for one rigid body: what the mocap client process
/// calls in its loop.
#[derive(Debug)]
pub struct PoseReceiver {
    pub client: MocapClient,
    pub map: FrameMap,
    pub gate: Gate,
    pub rigid_body_id: i32,
    pub last_frame_number: Option<i64>,
    /// Frames without the configured rigid body.
    pub missing: u64,
}

impl PoseReceiver {
    /// Connects as `config` says (`config.validate()` first).
    pub fn connect(config: &MocapConfig) -> io::Result<Self> {
        let source = config
            .source()
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e.to_string()))?;
        let timeout = Duration::from_secs_f64(config.connect_timeout_s);
        let client = match source.protocol {
            crate::config::Protocol::NatNet => MocapClient::NatNet(NatNetClient::connect(
                source.resolve()?,
                config.multicast_interface,
                timeout,
                Duration::from_secs_f64(config.keepalive_s),
            )?),
            crate::config::Protocol::Qualisys => {
                MocapClient::Qtm(QtmClient::connect(source.resolve()?, timeout)?)
            }
        };
        Ok(Self {
            client,
            map: config.frame_map(),
            gate: Gate::new(config.gate),
            rigid_body_id: config.rigid_body_id,
            last_frame_number: None,
            missing: 0,
        })
    }

    /// Malformed packets dropped by the client so far.
    pub fn malformed(&self) -> u64 {
        match &self.client {
            MocapClient::NatNet(c) => c.stats.malformed,
            MocapClient::Qtm(c) => c.stats.malformed,
        }
    }

    /// The next frame's verdict for our rigid body; `None` if no frame came within
    /// `timeout`. The sample time is the receive time minus the latency the server
    /// reports (NatNet: mid-exposure to transmit; QTM reports none).
    pub fn next(&mut self, timeout: Duration) -> io::Result<Option<PoseEvent>> {
        let id = self.rigid_body_id;
        // (frame number, receive ns, latency ns, body: (pos m, quat wxyz, valid)).
        let (frame_number, recv_ns, latency_ns, body) = match &mut self.client {
            MocapClient::NatNet(c) => {
                let clock_hz = c.info.clock_hz;
                let Some((frame, recv_ns)) = c.recv_frame(timeout)? else {
                    return Ok(None);
                };
                let latency_ns = (frame.timing.latency_s(clock_hz) * 1e9) as u64;
                let body = frame.rigid_bodies.iter().find(|b| b.id == id).map(|b| {
                    let q = b.quat_xyzw.map(f64::from);
                    (
                        b.pos_m.map(f64::from),
                        [q[3], q[0], q[1], q[2]],
                        b.tracking_valid(),
                    )
                });
                (frame.frame_number as i64, recv_ns, latency_ns, body)
            }
            MocapClient::Qtm(c) => {
                let Some((frame, recv_ns)) = c.recv_frame(timeout)? else {
                    return Ok(None);
                };
                let body = usize::try_from(id - 1)
                    .ok()
                    .and_then(|i| frame.bodies.get(i))
                    .map(|b| {
                        let (p, q) = b.pose_m_wxyz();
                        (p, q, b.tracked())
                    });
                (frame.frame_number as i64, recv_ns, 0, body)
            }
        };
        self.last_frame_number = Some(frame_number);
        let Some((pos_m, quat_wxyz, valid)) = body else {
            self.missing += 1;
            return Ok(Some(PoseEvent::Missing));
        };
        let (pos, quat) = self.map.apply(&MocapFramePose { pos_m, quat_wxyz });
        let c = Candidate {
            sample_time_ns: recv_ns.saturating_sub(latency_ns),
            pos_world_m: pos,
            quat_world_from_body: quat,
            tracking_valid: valid,
        };
        Ok(Some(match self.gate.check(&c, monotonic_ns()) {
            Ok(p) => PoseEvent::Accepted(p),
            Err(r) => PoseEvent::Rejected(r),
        }))
    }
}

// ---------------------------------------------------------------------------
// Server

/// What a server answered and dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ServerStats {
    pub requests: u64,
    pub malformed: u64,
    pub connects: u64,
    pub frames_sent: u64,
    pub send_errors: u64,
}

/// A NatNet server (the emulator's Motive).
#[derive(Debug)]
pub struct NatNetServer {
    cmd: UdpSocket,
    data: UdpSocket,
    version: Version,
    info: ServerInfo,
    defs: Vec<RigidBodyDef>,
    multicast: Option<SocketAddrV4>,
    clients: Vec<(SocketAddr, Instant)>,
    client_timeout: Duration,
    last_frame: Vec<u8>,
    buf: Vec<u8>,
    out: Vec<u8>,
    pub stats: ServerStats,
}

/// Clock rate of the frame timestamps the server writes (ns ticks).
pub const SERVER_CLOCK_HZ: u64 = 1_000_000_000;

impl NatNetServer {
    /// Binds the command port on `bind_ip` (port 0 picks a free one; see
    /// [`Self::command_addr`]); `defs` are the rigid bodies it describes.
    pub fn bind(
        cfg: &ServerConfig,
        bind_ip: Ipv4Addr,
        defs: Vec<RigidBodyDef>,
    ) -> io::Result<Self> {
        let version = cfg
            .version()
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e.to_string()))?;
        let cmd = UdpSocket::bind((bind_ip, cfg.command_port))?;
        cmd.set_nonblocking(true)?;
        let data = UdpSocket::bind((Ipv4Addr::UNSPECIFIED, 0))?;
        let multicast = cfg
            .multicast_group
            .map(|g| SocketAddrV4::new(g, cfg.data_port));
        if multicast.is_some() {
            data.set_multicast_loop_v4(true)?;
            data.set_multicast_ttl_v4(1)?;
            if !cfg.multicast_interface.is_unspecified() {
                set_multicast_if(&data, cfg.multicast_interface)?;
            }
        }
        let info = ServerInfo {
            app_name: "incline emulate".into(),
            app_version: [3, 1, 0, 0],
            natnet_version: version,
            clock_hz: SERVER_CLOCK_HZ,
            data_port: cfg.data_port,
            multicast: multicast.is_some(),
            multicast_group: cfg
                .multicast_group
                .map_or(natnet::DEFAULT_MULTICAST_GROUP, |g| g.octets()),
        };
        Ok(Self {
            cmd,
            data,
            version,
            info,
            defs,
            multicast,
            clients: Vec::new(),
            client_timeout: Duration::from_secs_f64(cfg.client_timeout_s),
            last_frame: Vec::new(),
            buf: vec![0u8; natnet::MAX_PACKET + 1],
            out: Vec::with_capacity(1024),
            stats: ServerStats::default(),
        })
    }

    pub fn command_addr(&self) -> io::Result<SocketAddr> {
        self.cmd.local_addr()
    }

    pub fn version(&self) -> Version {
        self.version
    }

    /// Unicast clients currently served.
    pub fn clients(&self) -> usize {
        self.clients.len()
    }

    fn touch(&mut self, from: SocketAddr, now: Instant) {
        match self.clients.iter_mut().find(|(a, _)| *a == from) {
            Some(c) => c.1 = now,
            None => self.clients.push((from, now)),
        }
    }

    /// Answers every pending request (non-blocking); returns how many were read.
    pub fn poll_requests(&mut self) -> io::Result<usize> {
        let now = Instant::now();
        let mut n_read = 0;
        loop {
            let (n, from) = match self.cmd.recv_from(&mut self.buf) {
                Ok(x) => x,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == io::ErrorKind::ConnectionRefused => continue,
                Err(e) => return Err(e),
            };
            n_read += 1;
            self.stats.requests += 1;
            let req = match natnet::decode_request(&self.buf[..n]) {
                Ok(r) => r,
                Err(_) => {
                    self.stats.malformed += 1;
                    continue;
                }
            };
            let reply = match req {
                natnet::Request::Connect => {
                    self.stats.connects += 1;
                    self.touch(from, now);
                    natnet::encode_server_info(&self.info, &mut self.out);
                    true
                }
                natnet::Request::KeepAlive => {
                    self.touch(from, now);
                    false
                }
                natnet::Request::ModelDef => {
                    self.touch(from, now);
                    natnet::encode_model_def(self.version, &self.defs, &mut self.out);
                    true
                }
                natnet::Request::FrameOfData => {
                    self.touch(from, now);
                    self.out.clear();
                    self.out.extend_from_slice(&self.last_frame);
                    !self.out.is_empty()
                }
                natnet::Request::Command(_) => {
                    self.touch(from, now);
                    natnet::encode_response("OK", &mut self.out);
                    true
                }
                natnet::Request::Disconnect => {
                    self.clients.retain(|(a, _)| *a != from);
                    false
                }
                natnet::Request::Other(_) => {
                    self.out.clear();
                    self.out
                        .extend_from_slice(&[natnet::NAT_UNRECOGNIZED_REQUEST as u8, 0, 0, 0]);
                    true
                }
            };
            if reply && self.cmd.send_to(&self.out, from).is_err() {
                self.stats.send_errors += 1;
            }
        }
        let timeout = self.client_timeout;
        self.clients
            .retain(|(_, t)| now.duration_since(*t) <= timeout);
        Ok(n_read)
    }

    /// Encodes and sends one frame (multicast group, or every live unicast client).
    pub fn send_frame(
        &mut self,
        frame_number: i32,
        bodies: &[RigidBody],
        timing: &FrameTiming,
    ) -> io::Result<()> {
        natnet::encode_frame(
            self.version,
            frame_number,
            bodies,
            timing,
            &natnet::Extras::default(),
            &mut self.last_frame,
        );
        if let Some(g) = self.multicast {
            match self.data.send_to(&self.last_frame, g) {
                Ok(_) => self.stats.frames_sent += 1,
                Err(_) => self.stats.send_errors += 1,
            }
        } else {
            for (a, _) in &self.clients {
                // Unicast frames go from the command socket to the address the
                // client connected from (what Motive's clients listen on).
                match self.cmd.send_to(&self.last_frame, a) {
                    Ok(_) => self.stats.frames_sent += 1,
                    Err(_) => self.stats.send_errors += 1,
                }
            }
        }
        Ok(())
    }

    /// Sends raw bytes where frames go (fault injection for client tests).
    pub fn send_raw_to_clients(&mut self, bytes: &[u8]) -> io::Result<()> {
        if let Some(g) = self.multicast {
            self.data.send_to(bytes, g)?;
        } else {
            for (a, _) in &self.clients {
                self.cmd.send_to(bytes, a)?;
            }
        }
        Ok(())
    }

    /// Serves until `stop`: answers requests and, every 1/`rate_hz` s (absolute
    /// deadlines), sends the bodies `next(frame_index)` gives, stamped with
    /// monotonic ticks (latency fields: exposure = send time − `latency`).
    pub fn run(
        &mut self,
        rate_hz: f64,
        latency: Duration,
        stop: &AtomicBool,
        mut next: impl FnMut(u64) -> Vec<RigidBody>,
    ) -> io::Result<()> {
        let period = Duration::from_secs_f64(1.0 / rate_hz);
        let start = Instant::now();
        let t0 = monotonic_ns();
        let mut k: u64 = 0;
        while !stop.load(Ordering::Relaxed) {
            self.poll_requests()?;
            let due = start + period.mul_f64(k as f64);
            let now = Instant::now();
            if now < due {
                std::thread::sleep((due - now).min(Duration::from_millis(2)));
                continue;
            }
            let bodies = next(k);
            let t = monotonic_ns();
            let timing = FrameTiming {
                timestamp_s: (t - t0) as f64 * 1e-9,
                camera_mid_exposure_ticks: t.saturating_sub(latency.as_nanos() as u64),
                camera_data_received_ticks: t.saturating_sub(latency.as_nanos() as u64 / 2),
                transmit_ticks: t,
                ..FrameTiming::default()
            };
            self.send_frame(k as i32, &bodies, &timing)?;
            k += 1;
        }
        Ok(())
    }
}

fn set_multicast_if(s: &UdpSocket, iface: Ipv4Addr) -> io::Result<()> {
    let addr = libc::in_addr {
        s_addr: u32::from(iface).to_be(),
    };
    // SAFETY: setsockopt(2) on a descriptor `s` owns, with a valid in_addr.
    let r = unsafe {
        libc::setsockopt(
            s.as_raw_fd(),
            libc::IPPROTO_IP,
            libc::IP_MULTICAST_IF,
            &addr as *const _ as *const libc::c_void,
            std::mem::size_of::<libc::in_addr>() as libc::socklen_t,
        )
    };
    if r < 0 {
        Err(io::Error::last_os_error())
    } else {
        Ok(())
    }
}

// ---------------------------------------------------------------------------
// Qualisys RT over TCP

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};

use crate::qualisys::{self, Body6d, Frame6d};

/// Writes all of `bytes` to a non-blocking stream, waiting out short stalls (up to
/// `patience`); a peer that cannot take them in time is an error.
fn write_all_patient(s: &mut TcpStream, mut bytes: &[u8], patience: Duration) -> io::Result<()> {
    let deadline = Instant::now() + patience;
    while !bytes.is_empty() {
        match s.write(bytes) {
            Ok(0) => return Err(io::ErrorKind::WriteZero.into()),
            Ok(n) => bytes = &bytes[n..],
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => {
                if Instant::now() >= deadline {
                    return Err(io::ErrorKind::TimedOut.into());
                }
                std::thread::sleep(Duration::from_micros(200));
            }
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

#[derive(Debug)]
struct QtmConn {
    stream: TcpStream,
    rx: Vec<u8>,
    /// Streaming 6D (false) or 6D residual (true), over TCP or to a UDP port.
    streaming: Option<(bool, Option<SocketAddr>)>,
    closed: bool,
}

/// A Qualisys RT server (the emulator's QTM): 6D and 6D-residual frames to every
/// client that asked for them (TCP, or UDP when the client gave a port).
#[derive(Debug)]
pub struct QtmServer {
    listener: TcpListener,
    udp: UdpSocket,
    conns: Vec<QtmConn>,
    names: Vec<String>,
    version: String,
    last: Vec<Body6d>,
    last_stamp: (i64, u32),
    out: Vec<u8>,
    pub stats: ServerStats,
}

impl QtmServer {
    /// Listens on `addr` (port 0 picks one); `names` are the 6DOF bodies, index 1..
    pub fn bind(addr: SocketAddr, names: Vec<String>) -> io::Result<Self> {
        let listener = TcpListener::bind(addr)?;
        listener.set_nonblocking(true)?;
        Ok(Self {
            listener,
            udp: UdpSocket::bind((Ipv4Addr::UNSPECIFIED, 0))?,
            conns: Vec::new(),
            names,
            version: "1.25".into(),
            last: Vec::new(),
            last_stamp: (0, 0),
            out: Vec::with_capacity(1024),
            stats: ServerStats::default(),
        })
    }

    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    pub fn clients(&self) -> usize {
        self.conns.len()
    }

    /// Accepts new clients and answers every complete command (non-blocking).
    pub fn poll_requests(&mut self) -> io::Result<()> {
        loop {
            match self.listener.accept() {
                Ok((stream, _)) => {
                    stream.set_nonblocking(true)?;
                    stream.set_nodelay(true)?;
                    let mut c = QtmConn {
                        stream,
                        rx: Vec::new(),
                        streaming: None,
                        closed: false,
                    };
                    self.stats.connects += 1;
                    qualisys::encode_text(
                        qualisys::PACKET_COMMAND,
                        qualisys::WELCOME,
                        &mut self.out,
                    );
                    if write_all_patient(&mut c.stream, &self.out, Duration::from_millis(100))
                        .is_err()
                    {
                        c.closed = true;
                    }
                    self.conns.push(c);
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(e) => return Err(e),
            }
        }
        let mut buf = [0u8; 4096];
        for i in 0..self.conns.len() {
            loop {
                match self.conns[i].stream.read(&mut buf) {
                    Ok(0) => {
                        self.conns[i].closed = true;
                        break;
                    }
                    Ok(n) => self.conns[i].rx.extend_from_slice(&buf[..n]),
                    Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                    Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                    Err(_) => {
                        self.conns[i].closed = true;
                        break;
                    }
                }
            }
            loop {
                let rx = std::mem::take(&mut self.conns[i].rx);
                let step = match qualisys::split_packet(&rx) {
                    Ok(Some((kind, body, used))) => {
                        self.stats.requests += 1;
                        if kind == qualisys::PACKET_COMMAND {
                            match qualisys::text(body) {
                                Ok(t) => {
                                    let t = t.to_string();
                                    self.answer(i, &t);
                                }
                                Err(_) => self.stats.malformed += 1,
                            }
                        } else {
                            self.stats.malformed += 1;
                        }
                        Some(used)
                    }
                    Ok(None) => None,
                    Err(_) => {
                        // Unsynchronizable stream: drop the client.
                        self.stats.malformed += 1;
                        self.conns[i].closed = true;
                        None
                    }
                };
                let mut rx = rx;
                match step {
                    Some(used) => {
                        rx.drain(..used);
                        self.conns[i].rx = rx;
                    }
                    None => {
                        self.conns[i].rx = rx;
                        break;
                    }
                }
            }
        }
        self.conns.retain(|c| !c.closed);
        Ok(())
    }

    fn reply(&mut self, i: usize) {
        let c = &mut self.conns[i];
        if write_all_patient(&mut c.stream, &self.out, Duration::from_millis(100)).is_err() {
            c.closed = true;
            self.stats.send_errors += 1;
        }
    }

    fn answer(&mut self, i: usize, line: &str) {
        use qualisys::Command;
        match qualisys::parse_command(line) {
            Command::Version(v) => {
                self.version = v.clone();
                qualisys::encode_text(
                    qualisys::PACKET_COMMAND,
                    &format!("Version set to {v}"),
                    &mut self.out,
                );
            }
            Command::QtmVersion => qualisys::encode_text(
                qualisys::PACKET_COMMAND,
                "QTM Version is 2024.2 (incline emulate)",
                &mut self.out,
            ),
            Command::ByteOrder => qualisys::encode_text(
                qualisys::PACKET_COMMAND,
                "Byte order is little endian",
                &mut self.out,
            ),
            // RT from file started: frames are flowing.
            Command::GetState => qualisys::encode_event(8, &mut self.out),
            Command::GetParameters(what) => {
                if what.iter().any(|w| w == "6d" || w == "all") {
                    let names: Vec<&str> = self.names.iter().map(String::as_str).collect();
                    qualisys::encode_6d_parameters(&self.version, &names, &mut self.out);
                } else {
                    qualisys::encode_text(
                        qualisys::PACKET_ERROR,
                        "Parameters not available",
                        &mut self.out,
                    );
                }
            }
            Command::StreamFrames {
                components,
                udp_port,
            } => {
                let res = components.iter().any(|c| c == "6dres");
                if !(res || components.iter().any(|c| c == "6d")) {
                    qualisys::encode_text(
                        qualisys::PACKET_ERROR,
                        "Only 6D and 6DRes are served",
                        &mut self.out,
                    );
                } else {
                    let udp = match (udp_port, self.conns[i].stream.peer_addr()) {
                        (Some(p), Ok(a)) => Some(SocketAddr::new(a.ip(), p)),
                        _ => None,
                    };
                    self.conns[i].streaming = Some((res, udp));
                    // No text answer: the first data packet is the acknowledgement.
                    return;
                }
            }
            Command::StreamFramesStop => {
                self.conns[i].streaming = None;
                return;
            }
            Command::GetCurrentFrame(components) => {
                let res = components.iter().any(|c| c == "6dres");
                let (t, k) = self.last_stamp;
                qualisys::encode_data_6d(t, k, &self.last, res, &mut self.out);
            }
            Command::Other(_) => {
                qualisys::encode_text(qualisys::PACKET_ERROR, "Parse error", &mut self.out)
            }
        }
        self.reply(i);
    }

    /// Sends one frame to every streaming client.
    pub fn send_frame(&mut self, timestamp_us: i64, frame_number: u32, bodies: &[Body6d]) {
        self.last.clear();
        self.last.extend_from_slice(bodies);
        self.last_stamp = (timestamp_us, frame_number);
        for i in 0..self.conns.len() {
            let Some((res, udp)) = self.conns[i].streaming else {
                continue;
            };
            qualisys::encode_data_6d(timestamp_us, frame_number, bodies, res, &mut self.out);
            match udp {
                Some(a) => match self.udp.send_to(&self.out, a) {
                    Ok(_) => self.stats.frames_sent += 1,
                    Err(_) => self.stats.send_errors += 1,
                },
                None => {
                    let c = &mut self.conns[i];
                    if write_all_patient(&mut c.stream, &self.out, Duration::from_millis(20))
                        .is_ok()
                    {
                        self.stats.frames_sent += 1;
                    } else {
                        c.closed = true;
                        self.stats.send_errors += 1;
                    }
                }
            }
        }
        self.conns.retain(|c| !c.closed);
    }
}

/// A Qualisys RT client: version handshake, body names, then 6D-residual frames
/// over TCP.
#[derive(Debug)]
pub struct QtmClient {
    stream: TcpStream,
    rx: Vec<u8>,
    frame: Frame6d,
    out: Vec<u8>,
    /// 6DOF body names, index 0 = body 1.
    pub names: Vec<String>,
    pub stats: ClientStats,
}

impl QtmClient {
    pub fn connect(addr: SocketAddr, timeout: Duration) -> io::Result<Self> {
        let stream = TcpStream::connect_timeout(&addr, timeout)?;
        stream.set_nodelay(true)?;
        let mut c = Self {
            stream,
            rx: Vec::new(),
            frame: Frame6d::default(),
            out: Vec::new(),
            names: Vec::new(),
            stats: ClientStats::default(),
        };
        let deadline = Instant::now() + timeout;
        let (_, welcome) = c.next_text(deadline)?;
        if !welcome.starts_with("QTM RT Interface connected") {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("unexpected greeting {welcome:?}"),
            ));
        }
        c.command("Version 1.25")?;
        let (kind, ans) = c.next_text(deadline)?;
        if kind != qualisys::PACKET_COMMAND || !ans.starts_with("Version set") {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("version refused: {ans:?}"),
            ));
        }
        c.command("GetParameters 6D")?;
        let (kind, xml) = c.next_text(deadline)?;
        if kind != qualisys::PACKET_XML {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("no 6D parameters: {xml:?}"),
            ));
        }
        c.names = qualisys::body_names(&xml);
        c.command("StreamFrames AllFrames 6DRes")?;
        Ok(c)
    }

    fn command(&mut self, text: &str) -> io::Result<()> {
        qualisys::encode_text(qualisys::PACKET_COMMAND, text, &mut self.out);
        self.stream.write_all(&self.out)
    }

    /// Reads until one whole packet is buffered at the front of `rx`; returns its
    /// type and total size (the caller drains it). No allocation once `rx` has grown.
    fn next_packet(&mut self, deadline: Instant) -> io::Result<Option<(u32, usize)>> {
        let mut buf = [0u8; 8192];
        loop {
            match qualisys::split_packet(&self.rx) {
                Ok(Some((kind, _, used))) => {
                    self.stats.packets += 1;
                    return Ok(Some((kind, used)));
                }
                Ok(None) => {}
                Err(e) => {
                    self.stats.malformed += 1;
                    return Err(io::Error::new(io::ErrorKind::InvalidData, e.to_string()));
                }
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            self.stream.set_read_timeout(Some(deadline - now))?;
            match self.stream.read(&mut buf) {
                Ok(0) => return Err(io::ErrorKind::UnexpectedEof.into()),
                Ok(n) => self.rx.extend_from_slice(&buf[..n]),
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                    ) =>
                {
                    return Ok(None)
                }
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
    }

    fn next_text(&mut self, deadline: Instant) -> io::Result<(u32, String)> {
        loop {
            let Some((kind, used)) = self.next_packet(deadline)? else {
                return Err(timed_out_qtm());
            };
            let t = match kind {
                qualisys::PACKET_COMMAND | qualisys::PACKET_XML | qualisys::PACKET_ERROR => Some(
                    qualisys::text(&self.rx[8..used])
                        .map(str::to_string)
                        .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, e.to_string())),
                ),
                _ => None,
            };
            self.rx.drain(..used);
            match t {
                Some(t) => return Ok((kind, t?)),
                None => self.stats.ignored += 1,
            }
        }
    }

    /// The next frame within `timeout` (with its receive time, CLOCK_MONOTONIC ns).
    pub fn recv_frame(&mut self, timeout: Duration) -> io::Result<Option<(&Frame6d, u64)>> {
        let deadline = Instant::now() + timeout;
        loop {
            let Some((kind, used)) = self.next_packet(deadline)? else {
                return Ok(None);
            };
            let t = monotonic_ns();
            let ok = kind == qualisys::PACKET_DATA
                && qualisys::decode_data_into(&self.rx[..used], &mut self.frame).is_ok();
            self.rx.drain(..used);
            if kind != qualisys::PACKET_DATA {
                self.stats.ignored += 1;
            } else if ok {
                self.stats.frames += 1;
                return Ok(Some((&self.frame, t)));
            } else {
                self.stats.malformed += 1;
            }
        }
    }
}

fn timed_out_qtm() -> io::Error {
    io::Error::new(io::ErrorKind::TimedOut, "QTM server did not answer in time")
}
