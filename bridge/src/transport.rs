//! The bridge's only IO: datagram/byte transport for already encoded frames, opened
//! from an address in the mavlink crate's syntax. The codec never sees a socket.
//!
//! - `udpout:host:port` — send to host:port from an ephemeral local port (the
//!   autopilot answers to it). Default of the bridge.
//! - `udpin:host:port` — bind host:port; replies go to whoever sent the last datagram.
//!   As in the mavlink crate, sends are dropped (reported) until a first datagram
//!   has arrived. Default of the stand-in.
//! - `serial:/dev/ttyX:baud` — raw 8N1 serial port; bytes are a stream (use
//!   [`Decoder::stream_frames`](crate::codec::Decoder::stream_frames)).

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
    },
    Serial(std::fs::File),
}

/// An open link.
#[derive(Debug)]
pub struct Transport {
    kind: Kind,
    sends_dropped: u64,
}

impl Transport {
    /// Opens `address` (see the module doc).
    pub fn open(address: &str) -> Result<Self, TransportError> {
        let kind = match Address::parse(address)? {
            Address::UdpIn(addr) => Kind::Udp {
                socket: UdpSocket::bind(addr)?,
                peer: None,
                learn_peer: true,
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
                Kind::Udp {
                    socket,
                    peer: Some(addr),
                    learn_peer: false,
                }
            }
            Address::Serial { path, baud } => Kind::Serial(serial::open(&path, baud)?),
        };
        Ok(Self {
            kind,
            sends_dropped: 0,
        })
    }

    /// Wraps a bound UDP socket; `peer` is where to send (None: learn from the first
    /// datagram received).
    pub fn from_udp(socket: UdpSocket, peer: Option<SocketAddr>) -> Self {
        let learn_peer = peer.is_none();
        Self {
            kind: Kind::Udp {
                socket,
                peer,
                learn_peer,
            },
            sends_dropped: 0,
        }
    }

    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.kind {
            Kind::Udp { socket, .. } => socket.local_addr().ok(),
            Kind::Serial(_) => None,
        }
    }

    /// True for byte-stream transports (serial), false for datagrams.
    pub fn is_stream(&self) -> bool {
        matches!(self.kind, Kind::Serial(_))
    }

    /// Sends dropped because no peer was known yet (`udpin` before its first datagram).
    pub fn sends_dropped(&self) -> u64 {
        self.sends_dropped
    }

    /// Sends one datagram (or writes the bytes to the stream). Ok(false): dropped
    /// because the peer is not known yet.
    pub fn send(&mut self, bytes: &[u8]) -> io::Result<bool> {
        match &mut self.kind {
            Kind::Udp { socket, peer, .. } => match peer {
                Some(p) => {
                    socket.send_to(bytes, *p)?;
                    Ok(true)
                }
                None => {
                    self.sends_dropped += 1;
                    Ok(false)
                }
            },
            Kind::Serial(f) => {
                f.write_all(bytes)?;
                Ok(true)
            }
        }
    }

    /// Receives one datagram (or what the stream has) into `buf`, waiting at most
    /// `timeout` (None: don't wait). Ok(None) when nothing arrived.
    pub fn recv(&mut self, buf: &mut [u8], timeout: Option<Duration>) -> io::Result<Option<usize>> {
        match &mut self.kind {
            Kind::Udp {
                socket,
                peer,
                learn_peer,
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
                        if *learn_peer {
                            *peer = Some(from);
                        }
                        Ok(Some(n))
                    }
                    Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {
                        Ok(None)
                    }
                    Err(e) => Err(e),
                }
            }
            Kind::Serial(f) => {
                if !serial::wait_readable(f, timeout.unwrap_or(Duration::ZERO))? {
                    return Ok(None);
                }
                match f.read(buf) {
                    Ok(0) => Ok(None),
                    Ok(n) => Ok(Some(n)),
                    Err(e) if e.kind() == ErrorKind::WouldBlock => Ok(None),
                    Err(e) => Err(e),
                }
            }
        }
    }
}

/// Raw serial port setup with termios (Linux/Unix).
mod serial {
    use std::fs::{File, OpenOptions};
    use std::io;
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

    /// Waits until `f` is readable or `timeout` passed; true when readable.
    pub fn wait_readable(f: &File, timeout: Duration) -> io::Result<bool> {
        let mut pfd = libc::pollfd {
            fd: f.as_raw_fd(),
            events: libc::POLLIN,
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
        Ok(r > 0 && pfd.revents & libc::POLLIN != 0)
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
}
