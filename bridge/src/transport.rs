//! The bridge's only IO: datagram/byte transport for already encoded frames, opened
//! from an address in the mavlink crate's syntax. The codec never sees a socket.
//!
//! - `udpout:host:port` — send to host:port from an ephemeral local port (the
//!   autopilot answers to it). Default of the bridge. The socket is connected: the OS
//!   drops datagrams from any other source.
//! - `udpin:host:port` — bind host:port; replies go to whoever sent the last datagram.
//!   As in the mavlink crate, sends are dropped (reported) until a first datagram
//!   has arrived. Default of the stand-in (PX4 follows the latest sender too, which a
//!   restarted bridge needs). The bridge locks it instead
//!   ([`Transport::lock_on_first_peer`], [`Transport::lock_peer`]): from then on only
//!   the locked source is the peer, every other source's datagram is foreign
//!   ([`Received::Foreign`], counted, never the peer's) and replies go to the lock.
//! - `serial:/dev/ttyX:baud` — raw 8N1 serial port; bytes are a stream (feed reads to
//!   `Bridge::on_stream_bytes` / a [`StreamDecoder`](crate::codec::StreamDecoder)).
//!   Writes never leave half a frame: what the port does not take is queued (bounded,
//!   whole frames dropped and counted when full) and written when it is writable
//!   ([`Transport::flush`], [`Transport::wants_write`]).

use std::collections::VecDeque;
use std::io::{self, ErrorKind, Read, Write};
use std::net::{SocketAddr, ToSocketAddrs, UdpSocket};
use std::path::Path;
use std::time::Duration;

use crate::codec::{KeyError, SigningKey};

/// Transport errors.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("bad address {0:?}: expected udpin:host:port, udpout:host:port or serial:/dev/X:baud")]
    BadAddress(String),
    #[error("{0}")]
    Io(#[from] io::Error),
    #[error("signing key file {path}: {source}")]
    KeyFile { path: String, source: io::Error },
    #[error("signing key file {path}: {source}")]
    Key { path: String, source: KeyError },
}

/// A parsed address.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Address {
    UdpIn(SocketAddr),
    UdpOut(SocketAddr),
    Serial { path: String, baud: u32 },
}

impl Address {
    pub fn parse(s: &str) -> Result<Self, TransportError> {
        let bad = || TransportError::BadAddress(s.to_string());
        let (proto, rest) = s.split_once(':').ok_or_else(bad)?;
        let sock = || {
            rest.to_socket_addrs()
                .ok()
                .and_then(|mut a| a.next())
                .ok_or_else(bad)
        };
        match proto {
            "udpin" => Ok(Self::UdpIn(sock()?)),
            "udpout" => Ok(Self::UdpOut(sock()?)),
            "serial" => {
                let (path, baud) = rest.rsplit_once(':').ok_or_else(bad)?;
                let baud = baud.parse().map_err(|_| bad())?;
                if path.is_empty() {
                    return Err(bad());
                }
                Ok(Self::Serial {
                    path: path.to_string(),
                    baud,
                })
            }
            _ => Err(bad()),
        }
    }
}

/// Reads a signing key file (see [`SigningKey::parse`]).
pub fn load_signing_key(path: &str) -> Result<SigningKey, TransportError> {
    let bytes = std::fs::read(Path::new(path)).map_err(|source| TransportError::KeyFile {
        path: path.to_string(),
        source,
    })?;
    SigningKey::parse(&bytes).map_err(|source| TransportError::Key {
        path: path.to_string(),
        source,
    })
}

#[derive(Debug)]
enum Kind {
    Udp {
        socket: UdpSocket,
        peer: Option<SocketAddr>,
        learn_peer: bool,
        connected: bool,
    },
    Serial {
        file: std::fs::File,
        /// Bytes accepted but not yet written (the tail of a partly written frame
        /// first).
        pending: VecDeque<u8>,
    },
}

/// Bytes a serial transport queues at most (~0.1 s at 921600 baud).
pub const SERIAL_QUEUE_BYTES: usize = 8192;

/// Counters of the serial write path.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct WriteStats {
    /// Writes the port took only in part (the rest was queued).
    pub partial_writes: u64,
    /// Whole frames dropped because the queue was full.
    pub frames_dropped_queue_full: u64,
    /// Largest queue seen, bytes.
    pub max_queued_bytes: u64,
}

/// One datagram (or stream read) taken by [`Transport::recv_any`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Received {
    /// From the peer (or any source while none is locked), `len` bytes.
    Peer(usize),
    /// From another source than the locked peer: never the peer's.
    Foreign { len: usize, from: SocketAddr },
}

/// The UDP peer lock of a `udpin` transport (docs/design.md §5).
#[derive(Clone, Copy, Debug, Default)]
struct PeerLock {
    /// Waiting for [`Transport::lock_peer`]: sends are dropped, nobody is followed.
    pending: bool,
    locked: Option<SocketAddr>,
    last_source: Option<SocketAddr>,
    foreign_datagrams: u64,
}

/// An open link.
#[derive(Debug)]
pub struct Transport {
    kind: Kind,
    sends_dropped: u64,
    write_stats: WriteStats,
    lock: PeerLock,
}

impl Transport {
    /// Opens `address` (see the module doc).
    pub fn open(address: &str) -> Result<Self, TransportError> {
        let kind = match Address::parse(address)? {
            Address::UdpIn(addr) => Kind::Udp {
                socket: UdpSocket::bind(addr)?,
                peer: None,
                learn_peer: true,
                connected: false,
            },
            Address::UdpOut(addr) => {
                let local: SocketAddr = if addr.is_ipv4() {
                    "0.0.0.0:0"
                } else {
                    "[::]:0"
                }
                .parse()
                .map_err(|_| TransportError::BadAddress(address.to_string()))?;
                let socket = UdpSocket::bind(local)?;
                socket.connect(addr)?;
                Kind::Udp {
                    socket,
                    peer: Some(addr),
                    learn_peer: false,
                    connected: true,
                }
            }
            Address::Serial { path, baud } => Kind::Serial {
                file: serial::open(&path, baud)?,
                pending: VecDeque::with_capacity(SERIAL_QUEUE_BYTES),
            },
        };
        Ok(Self {
            kind,
            sends_dropped: 0,
            write_stats: WriteStats::default(),
            lock: PeerLock::default(),
        })
    }

    /// Wraps a bound UDP socket; `peer` is where to send (None: learn from the first
    /// datagram received). With a peer the socket is connected to it, so the OS
    /// drops datagrams from other sources (also for clones of the socket); when
    /// connecting fails it stays unconnected ([`is_connected`](Self::is_connected)).
    pub fn from_udp(socket: UdpSocket, peer: Option<SocketAddr>) -> Self {
        let learn_peer = peer.is_none();
        let connected = peer.is_some_and(|p| socket.connect(p).is_ok());
        Self {
            kind: Kind::Udp {
                socket,
                peer,
                learn_peer,
                connected,
            },
            sends_dropped: 0,
            write_stats: WriteStats::default(),
            lock: PeerLock::default(),
        }
    }

    /// Wraps an open byte stream (a serial port or a pseudo-terminal, non-blocking).
    pub fn from_stream(file: std::fs::File) -> Self {
        Self {
            kind: Kind::Serial {
                file,
                pending: VecDeque::with_capacity(SERIAL_QUEUE_BYTES),
            },
            sends_dropped: 0,
            write_stats: WriteStats::default(),
            lock: PeerLock::default(),
        }
    }

    /// `udpin` (an unconnected UDP socket without a peer): stop following senders;
    /// sends are dropped until [`lock_peer`](Self::lock_peer) names the peer. No
    /// effect on other transports (a connected socket has its peer already).
    pub fn lock_on_first_peer(mut self) -> Self {
        if let Kind::Udp {
            peer: None,
            learn_peer,
            connected: false,
            ..
        } = &mut self.kind
        {
            *learn_peer = false;
            self.lock.pending = true;
        }
        self
    }

    /// Locks the UDP peer to `addr`: replies go to it and datagrams from any other
    /// source are [`Received::Foreign`] from now on.
    pub fn lock_peer(&mut self, addr: SocketAddr) {
        if let Kind::Udp {
            peer, learn_peer, ..
        } = &mut self.kind
        {
            *peer = Some(addr);
            *learn_peer = false;
            self.lock.pending = false;
            self.lock.locked = Some(addr);
        }
    }

    /// True while [`lock_on_first_peer`](Self::lock_on_first_peer) waits for its lock.
    pub fn peer_lock_pending(&self) -> bool {
        self.lock.pending
    }

    /// The locked UDP peer.
    pub fn locked_peer(&self) -> Option<SocketAddr> {
        self.lock.locked
    }

    /// Source of the last datagram received (UDP).
    pub fn last_source(&self) -> Option<SocketAddr> {
        self.lock.last_source
    }

    /// Datagrams from other sources than the locked peer (dropped by
    /// [`recv`](Self::recv), handed out as foreign by [`recv_any`](Self::recv_any)).
    pub fn foreign_datagrams(&self) -> u64 {
        self.lock.foreign_datagrams
    }

    /// True when the UDP socket is connected to its peer (others' datagrams are
    /// dropped by the OS).
    pub fn is_connected(&self) -> bool {
        matches!(
            self.kind,
            Kind::Udp {
                connected: true,
                ..
            }
        )
    }

    /// Counters of the serial write path.
    pub fn write_stats(&self) -> WriteStats {
        self.write_stats
    }

    /// True while queued bytes wait for the port (poll for POLLOUT, then
    /// [`flush`](Self::flush)).
    pub fn wants_write(&self) -> bool {
        matches!(&self.kind, Kind::Serial { pending, .. } if !pending.is_empty())
    }

    /// Bytes queued for the port.
    pub fn queued_bytes(&self) -> usize {
        match &self.kind {
            Kind::Serial { pending, .. } => pending.len(),
            Kind::Udp { .. } => 0,
        }
    }

    /// Writes queued bytes as far as the port takes them (never blocks).
    pub fn flush(&mut self) -> io::Result<()> {
        if let Kind::Serial { file, pending } = &mut self.kind {
            serial::write_queued(file, pending)?;
        }
        Ok(())
    }

    /// Writes the queue out, waiting for the port at most `timeout` in all (at exit,
    /// so that the last frame is not left half on the wire). True when it is empty.
    pub fn drain(&mut self, timeout: Duration) -> io::Result<bool> {
        let by = std::time::Instant::now() + timeout;
        while self.wants_write() {
            let left = by.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return Ok(false);
            }
            self.wait_writable(left.min(Duration::from_millis(10)))?;
            self.flush()?;
        }
        Ok(true)
    }

    /// A second descriptor of a stream link's port (same open file), to sleep on with
    /// poll(2) for POLLIN; None for UDP.
    pub fn try_clone_stream(&self) -> Option<io::Result<std::fs::File>> {
        match &self.kind {
            Kind::Serial { file, .. } => Some(file.try_clone()),
            Kind::Udp { .. } => None,
        }
    }

    /// Waits until the port can take bytes or `timeout` passed; true when writable.
    pub fn wait_writable(&self, timeout: Duration) -> io::Result<bool> {
        match &self.kind {
            Kind::Serial { file, .. } => serial::wait(file, libc::POLLOUT, timeout),
            Kind::Udp { .. } => Ok(true),
        }
    }

    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.kind {
            Kind::Udp { socket, .. } => socket.local_addr().ok(),
            Kind::Serial { .. } => None,
        }
    }

    /// True for byte-stream transports (serial), false for datagrams.
    pub fn is_stream(&self) -> bool {
        matches!(self.kind, Kind::Serial { .. })
    }

    /// Sends dropped because no peer was known yet (`udpin` before its first datagram).
    pub fn sends_dropped(&self) -> u64 {
        self.sends_dropped
    }

    /// Sends one datagram, or one whole frame to the stream. Ok(false): dropped
    /// (no peer known yet, or the serial queue is full: counted in
    /// [`write_stats`](Self::write_stats)); a stream frame is written whole or not at
    /// all, the part the port does not take now is queued.
    pub fn send(&mut self, bytes: &[u8]) -> io::Result<bool> {
        match &mut self.kind {
            Kind::Udp {
                socket,
                peer,
                connected,
                ..
            } => match peer {
                Some(_) if *connected => match socket.send(bytes) {
                    Ok(_) => Ok(true),
                    // An ICMP "port unreachable" from an earlier datagram.
                    Err(e) if e.kind() == ErrorKind::ConnectionRefused => Ok(false),
                    Err(e) => Err(e),
                },
                Some(p) => {
                    socket.send_to(bytes, *p)?;
                    Ok(true)
                }
                None => {
                    self.sends_dropped += 1;
                    Ok(false)
                }
            },
            Kind::Serial { file, pending } => {
                // Older bytes first: what the port takes of the queue now.
                if !pending.is_empty() {
                    serial::write_queued(file, pending)?;
                }
                if pending.is_empty() {
                    let mut written = 0;
                    while written < bytes.len() {
                        match file.write(&bytes[written..]) {
                            Ok(0) => break,
                            Ok(n) => written += n,
                            Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                            Err(e) if e.kind() == ErrorKind::Interrupted => {}
                            Err(e) if written == 0 => return Err(e),
                            Err(_) => break,
                        }
                    }
                    if written < bytes.len() {
                        self.write_stats.partial_writes += 1;
                        pending.extend(&bytes[written..]);
                    }
                } else if pending.len() + bytes.len() <= SERIAL_QUEUE_BYTES {
                    pending.extend(bytes);
                } else {
                    self.write_stats.frames_dropped_queue_full += 1;
                    return Ok(false);
                }
                self.write_stats.max_queued_bytes =
                    self.write_stats.max_queued_bytes.max(pending.len() as u64);
                Ok(true)
            }
        }
    }

    /// Receives one datagram of the peer (or what the stream has) into `buf`, waiting
    /// at most `timeout` (None: don't wait). Ok(None) when nothing arrived. Foreign
    /// datagrams (another source than the locked peer) are skipped, counted in
    /// [`foreign_datagrams`](Self::foreign_datagrams); after one the wait is over.
    pub fn recv(&mut self, buf: &mut [u8], timeout: Option<Duration>) -> io::Result<Option<usize>> {
        let mut wait = timeout;
        loop {
            match self.recv_any(buf, wait)? {
                Some(Received::Peer(n)) => return Ok(Some(n)),
                Some(Received::Foreign { .. }) => wait = None,
                None => return Ok(None),
            }
        }
    }

    /// As [`recv`](Self::recv), but a foreign datagram is handed out too (as
    /// [`Received::Foreign`], counted), so the caller can count what it was.
    pub fn recv_any(
        &mut self,
        buf: &mut [u8],
        timeout: Option<Duration>,
    ) -> io::Result<Option<Received>> {
        match &mut self.kind {
            Kind::Udp {
                socket,
                peer,
                learn_peer,
                ..
            } => {
                match timeout.filter(|d| !d.is_zero()) {
                    Some(d) => {
                        socket.set_nonblocking(false)?;
                        socket.set_read_timeout(Some(d))?;
                    }
                    None => socket.set_nonblocking(true)?,
                }
                match socket.recv_from(buf) {
                    Ok((n, from)) => {
                        self.lock.last_source = Some(from);
                        if self.lock.locked.is_some_and(|p| p != from) {
                            self.lock.foreign_datagrams += 1;
                            return Ok(Some(Received::Foreign { len: n, from }));
                        }
                        if *learn_peer {
                            *peer = Some(from);
                        }
                        Ok(Some(Received::Peer(n)))
                    }
                    Err(e)
                        if matches!(
                            e.kind(),
                            ErrorKind::WouldBlock
                                | ErrorKind::TimedOut
                                | ErrorKind::ConnectionRefused
                        ) =>
                    {
                        Ok(None)
                    }
                    Err(e) => Err(e),
                }
            }
            Kind::Serial { file, .. } => {
                if !serial::wait(file, libc::POLLIN, timeout.unwrap_or(Duration::ZERO))? {
                    return Ok(None);
                }
                match file.read(buf) {
                    Ok(0) => Ok(None),
                    Ok(n) => Ok(Some(Received::Peer(n))),
                    Err(e) if e.kind() == ErrorKind::WouldBlock => Ok(None),
                    Err(e) => Err(e),
                }
            }
        }
    }
}

/// True when bytes wait on a stream descriptor (a serial port), without waiting.
pub fn stream_readable(f: &std::fs::File) -> bool {
    serial::wait(f, libc::POLLIN, Duration::ZERO).unwrap_or(false)
}

/// Raw serial port setup with termios (Linux/Unix).
mod serial {
    use std::collections::VecDeque;
    use std::fs::{File, OpenOptions};
    use std::io::{self, Write as _};
    use std::os::fd::AsRawFd;
    use std::os::unix::fs::OpenOptionsExt;
    use std::time::Duration;

    fn speed(baud: u32) -> Option<libc::speed_t> {
        Some(match baud {
            9600 => libc::B9600,
            19200 => libc::B19200,
            38400 => libc::B38400,
            57600 => libc::B57600,
            115200 => libc::B115200,
            230400 => libc::B230400,
            460800 => libc::B460800,
            500000 => libc::B500000,
            576000 => libc::B576000,
            921600 => libc::B921600,
            1000000 => libc::B1000000,
            1500000 => libc::B1500000,
            2000000 => libc::B2000000,
            3000000 => libc::B3000000,
            _ => return None,
        })
    }

    pub fn open(path: &str, baud: u32) -> io::Result<File> {
        let speed = speed(baud).ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::InvalidInput,
                format!("unsupported baud rate {baud}"),
            )
        })?;
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(libc::O_NOCTTY | libc::O_NONBLOCK)
            .open(path)?;
        let fd = file.as_raw_fd();
        // SAFETY: `fd` is an open descriptor owned by `file`; `tio` is a plain C struct
        // that tcgetattr fully initializes before it is read.
        unsafe {
            let mut tio: libc::termios = std::mem::zeroed();
            if libc::tcgetattr(fd, &mut tio) != 0 {
                return Err(io::Error::last_os_error());
            }
            libc::cfmakeraw(&mut tio);
            tio.c_cflag |= libc::CLOCAL | libc::CREAD;
            tio.c_cflag &= !(libc::CSTOPB | libc::CRTSCTS);
            tio.c_cc[libc::VMIN] = 0;
            tio.c_cc[libc::VTIME] = 0;
            if libc::cfsetispeed(&mut tio, speed) != 0 || libc::cfsetospeed(&mut tio, speed) != 0 {
                return Err(io::Error::last_os_error());
            }
            if libc::tcsetattr(fd, libc::TCSANOW, &tio) != 0 {
                return Err(io::Error::last_os_error());
            }
        }
        Ok(file)
    }

    /// Writes `pending` from its front as far as `f` takes it now.
    pub fn write_queued(f: &mut File, pending: &mut VecDeque<u8>) -> io::Result<()> {
        while !pending.is_empty() {
            let (a, _) = pending.as_slices();
            match f.write(a) {
                Ok(0) => break,
                Ok(n) => {
                    pending.drain(..n);
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }

    /// Waits until `f` is ready for `events` (POLLIN / POLLOUT) or `timeout` passed.
    pub fn wait(f: &File, events: libc::c_short, timeout: Duration) -> io::Result<bool> {
        let mut pfd = libc::pollfd {
            fd: f.as_raw_fd(),
            events,
            revents: 0,
        };
        let ms = timeout.as_millis().min(i32::MAX as u128) as libc::c_int;
        // SAFETY: one valid pollfd for the duration of the call.
        let r = unsafe { libc::poll(&mut pfd, 1, ms) };
        if r < 0 {
            let e = io::Error::last_os_error();
            return if e.kind() == io::ErrorKind::Interrupted {
                Ok(false)
            } else {
                Err(e)
            };
        }
        Ok(r > 0 && pfd.revents & events != 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse_in_mavlink_syntax() {
        assert_eq!(
            Address::parse("udpout:127.0.0.1:14580").unwrap(),
            Address::UdpOut("127.0.0.1:14580".parse().unwrap())
        );
        assert_eq!(
            Address::parse("udpin:0.0.0.0:14550").unwrap(),
            Address::UdpIn("0.0.0.0:14550".parse().unwrap())
        );
        assert_eq!(
            Address::parse("serial:/dev/ttyUSB0:921600").unwrap(),
            Address::Serial {
                path: "/dev/ttyUSB0".into(),
                baud: 921600
            }
        );
        assert!(Address::parse("tcp:1.2.3.4:5").is_err());
        assert!(Address::parse("udpout:nonsense").is_err());
        assert!(Address::parse("serial:/dev/ttyS0:fast").is_err());
    }

    #[test]
    fn udpin_drops_sends_until_it_hears_a_peer() {
        let mut server = Transport::open("udpin:127.0.0.1:0").unwrap();
        let addr = server.local_addr().unwrap();
        assert!(!server.send(b"x").unwrap());
        assert_eq!(server.sends_dropped(), 1);
        let mut client = Transport::open(&format!("udpout:{addr}")).unwrap();
        assert!(client.send(b"hello").unwrap());
        let mut buf = [0u8; 64];
        let n = server
            .recv(&mut buf, Some(Duration::from_secs(2)))
            .unwrap()
            .unwrap();
        assert_eq!(&buf[..n], b"hello");
        assert!(server.send(b"back").unwrap());
        let n = client
            .recv(&mut buf, Some(Duration::from_secs(2)))
            .unwrap()
            .unwrap();
        assert_eq!(&buf[..n], b"back");
        assert_eq!(client.recv(&mut buf, None).unwrap(), None);
    }

    #[test]
    fn a_locked_udpin_peer_ignores_every_other_source_and_replies_only_to_the_lock() {
        let mut server = Transport::open("udpin:127.0.0.1:0")
            .unwrap()
            .lock_on_first_peer();
        let addr = server.local_addr().unwrap();
        assert!(server.peer_lock_pending());
        let mut first = Transport::open(&format!("udpout:{addr}")).unwrap();
        let mut peer = Transport::open(&format!("udpout:{addr}")).unwrap();
        let mut buf = [0u8; 64];
        let wait = Some(Duration::from_secs(2));
        // Before the lock: anyone is heard, nobody is followed (sends dropped).
        first.send(b"noise").unwrap();
        assert_eq!(
            server.recv_any(&mut buf, wait).unwrap(),
            Some(Received::Peer(5))
        );
        assert!(!server.send(b"x").unwrap());
        peer.send(b"autopilot").unwrap();
        assert_eq!(server.recv(&mut buf, wait).unwrap(), Some(9));
        let src = server.last_source().unwrap();
        assert_eq!(src, peer.local_addr().unwrap());
        server.lock_peer(src);
        assert!(!server.peer_lock_pending());
        assert_eq!(server.locked_peer(), Some(src));
        // After it: the other source is foreign, also for the plain recv.
        first.send(b"spoof").unwrap();
        assert_eq!(
            server.recv_any(&mut buf, wait).unwrap(),
            Some(Received::Foreign {
                len: 5,
                from: first.local_addr().unwrap()
            })
        );
        first.send(b"spoof2").unwrap();
        peer.send(b"hb").unwrap();
        assert_eq!(server.recv(&mut buf, wait).unwrap(), Some(2));
        assert_eq!(&buf[..2], b"hb");
        assert_eq!(server.foreign_datagrams(), 2);
        // Replies go to the lock, never to the last (foreign) sender.
        first.send(b"spoof3").unwrap();
        assert_eq!(server.recv(&mut buf, wait).unwrap(), None);
        assert!(server.send(b"back").unwrap());
        assert_eq!(peer.recv(&mut buf, wait).unwrap(), Some(4));
        assert_eq!(first.recv(&mut buf, None).unwrap(), None);
    }

    /// A raw non-blocking pty pair: (master, slave).
    fn pty() -> (std::fs::File, std::fs::File) {
        use std::os::fd::FromRawFd;
        let (mut m, mut s) = (0, 0);
        // SAFETY: openpty fills the two descriptors; null name/termios/winsize are
        // allowed; tio is fully written by tcgetattr before use.
        unsafe {
            let null = std::ptr::null_mut();
            assert_eq!(
                libc::openpty(&mut m, &mut s, null, std::ptr::null(), std::ptr::null()),
                0
            );
            for fd in [m, s] {
                let mut tio: libc::termios = std::mem::zeroed();
                assert_eq!(libc::tcgetattr(fd, &mut tio), 0);
                libc::cfmakeraw(&mut tio);
                assert_eq!(libc::tcsetattr(fd, libc::TCSANOW, &tio), 0);
                let fl = libc::fcntl(fd, libc::F_GETFL);
                libc::fcntl(fd, libc::F_SETFL, fl | libc::O_NONBLOCK);
            }
            (std::fs::File::from_raw_fd(m), std::fs::File::from_raw_fd(s))
        }
    }

    #[test]
    fn a_full_serial_port_queues_whole_frames_and_writes_them_in_order_later() {
        let (master, mut slave) = pty();
        let mut tx = Transport::from_stream(master);
        // 61-byte "frames" numbered in their bytes, until the pty refuses part of one.
        let frame = |i: u32| -> Vec<u8> { (0..61).map(|k| (i * 7 + k) as u8).collect() };
        let mut sent = 0u32;
        while tx.write_stats().partial_writes == 0 {
            assert!(tx.send(&frame(sent)).unwrap());
            sent += 1;
            assert!(sent < 100_000, "the pty never filled");
        }
        assert!(tx.wants_write());
        // Queue whole frames until full; a frame that does not fit is refused whole.
        loop {
            if !tx.send(&frame(sent)).unwrap() {
                break;
            }
            sent += 1;
        }
        let w = tx.write_stats();
        assert_eq!(w.frames_dropped_queue_full, 1);
        assert!(tx.queued_bytes() <= SERIAL_QUEUE_BYTES);
        // Room on the port: the next send writes the queue first (no flush needed).
        let mut got = Vec::new();
        let mut buf = [0u8; 4096];
        let n = slave.read(&mut buf).unwrap();
        got.extend_from_slice(&buf[..n]);
        let queued = tx.queued_bytes();
        // The room the read made reaches the master side through the tty's flip
        // buffer, asynchronously: until then a send is refused whole (and counted).
        let mut accepted = false;
        for _ in 0..5000 {
            if tx.send(&frame(sent)).unwrap() {
                accepted = true;
                break;
            }
            let n = slave.read(&mut buf).unwrap();
            got.extend_from_slice(&buf[..n]);
            std::thread::sleep(Duration::from_millis(1));
        }
        assert!(accepted, "the port never took the queue");
        sent += 1;
        assert!(
            tx.queued_bytes() < queued,
            "the queue was not written by send"
        );
        // Read everything while the queue drains.
        let by = std::time::Instant::now() + Duration::from_secs(10);
        while std::time::Instant::now() < by {
            match slave.read(&mut buf) {
                Ok(n) if n > 0 => got.extend_from_slice(&buf[..n]),
                _ => {
                    if !tx.wants_write() && got.len() >= 61 * sent as usize {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(1));
                }
            }
            if tx.wants_write() {
                tx.flush().unwrap();
            }
        }
        let want: Vec<u8> = (0..sent).flat_map(frame).collect();
        assert_eq!(got.len(), want.len());
        assert!(got == want, "bytes out of order or lost");
        assert!(tx.drain(Duration::from_millis(10)).unwrap());
    }
}
