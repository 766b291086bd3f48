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

/// Waits until one of `fds` is readable or `timeout` passes; the readable index.
fn poll_readable(fds: &[i32], timeout: Duration) -> io::Result<Option<usize>> {
    let mut p: Vec<libc::pollfd> = fds
        .iter()
        .map(|&fd| libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        })
        .collect();
    let ms = timeout.as_millis().min(i32::MAX as u128) as i32;
    // SAFETY: `p` is a valid array of `p.len()` pollfd structs for the whole call.
    let n = unsafe { libc::poll(p.as_mut_ptr(), p.len() as libc::nfds_t, ms) };
    if n < 0 {
        let e = io::Error::last_os_error();
        return if e.kind() == io::ErrorKind::Interrupted {
            Ok(None)
        } else {
            Err(e)
        };
    }
    Ok(p.iter().position(|x| x.revents & libc::POLLIN != 0))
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
            let mut fds = vec![self.cmd.as_raw_fd()];
            if let Some(d) = &self.data {
                fds.push(d.as_raw_fd());
            }
            let Some(i) = poll_readable(&fds, wait)? else {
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

/// Client + frame map + gate for one rigid body.
#[derive(Debug)]
pub struct PoseReceiver {
    pub client: NatNetClient,
    pub map: FrameMap,
    pub gate: Gate,
    pub rigid_body_id: i32,
    pub last_frame_number: Option<i32>,
}

impl PoseReceiver {
    /// Connects as `config` says (NatNet sources only; `config.validate()` first).
    pub fn connect(config: &MocapConfig) -> io::Result<Self> {
        let source = config
            .source()
            .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e.to_string()))?;
        if source.protocol != crate::config::Protocol::NatNet {
            return Err(io::Error::new(
                io::ErrorKind::Unsupported,
                "PoseReceiver speaks NatNet; use qualisys::QtmClient for qtm://",
            ));
        }
        let client = NatNetClient::connect(
            source.resolve()?,
            config.multicast_interface,
            Duration::from_secs_f64(config.connect_timeout_s),
            Duration::from_secs_f64(config.keepalive_s),
        )?;
        Ok(Self {
            client,
            map: config.frame_map(),
            gate: Gate::new(config.gate),
            rigid_body_id: config.rigid_body_id,
            last_frame_number: None,
        })
    }

    /// The next frame's verdict for our rigid body; `None` if no frame came within
    /// `timeout`.
    pub fn next(&mut self, timeout: Duration) -> io::Result<Option<PoseEvent>> {
        let clock_hz = self.client.info.clock_hz;
        let id = self.rigid_body_id;
        let Some((frame, recv_ns)) = self.client.recv_frame(timeout)? else {
            return Ok(None);
        };
        self.last_frame_number = Some(frame.frame_number);
        let latency_ns = (frame.timing.latency_s(clock_hz) * 1e9) as u64;
        let Some(b) = frame.rigid_bodies.iter().find(|b| b.id == id).copied() else {
            return Ok(Some(PoseEvent::Missing));
        };
        let (pos, quat) = self.map.apply(&MocapFramePose {
            pos_m: b.pos_m.map(f64::from),
            quat_wxyz: [
                b.quat_xyzw[3],
                b.quat_xyzw[0],
                b.quat_xyzw[1],
                b.quat_xyzw[2],
            ]
            .map(f64::from),
        });
        let c = Candidate {
            sample_time_ns: recv_ns.saturating_sub(latency_ns),
            pos_world_m: pos,
            quat_world_from_body: quat,
            tracking_valid: b.tracking_valid(),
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
