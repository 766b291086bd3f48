//! MAVLink sockets of the processes, shared by the bridge node and the sim's
//! autopilot socket:
//! - [`open_socket`]: a transport plus a clone of its UDP socket to sleep on;
//! - [`SocketError`]: set-up failures;
//! - [`unix_minus_monotonic_ns`]: the offset signing time stamps need.

use std::net::UdpSocket;
use std::os::fd::AsRawFd;
use std::path::Path;
use std::time::{SystemTime, UNIX_EPOCH};

use incline_bridge::transport::{self, Address, Transport, TransportError};
use incline_runtime::ipc::{IpcError, Wakeable};
use incline_runtime::rt::monotonic_ns;

/// Largest datagram read.
pub const RECV_BUF: usize = 65_536;

/// Set-up errors of the bridge node and the sim's autopilot socket.
#[derive(Debug, thiserror::Error)]
pub enum SocketError {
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

/// A link's descriptor for `ipc::wait_any`: a clone of the transport's UDP socket,
/// or a second descriptor of its serial port (same open file, so readiness is the
/// transport's).
#[derive(Debug)]
pub(crate) enum SocketWake {
    Udp(UdpSocket),
    Stream(std::fs::File),
}

impl Wakeable for SocketWake {
    fn event_fd(&self) -> i32 {
        match self {
            SocketWake::Udp(s) => s.as_raw_fd(),
            SocketWake::Stream(f) => f.as_raw_fd(),
        }
    }
    /// Reports whether a datagram (or serial bytes) wait; the caller drains the
    /// transport itself.
    fn on_wake(&mut self) -> Result<usize, IpcError> {
        match self {
            SocketWake::Udp(s) => {
                let mut b = [0u8; 1];
                Ok(usize::from(s.peek_from(&mut b).is_ok()))
            }
            SocketWake::Stream(f) => Ok(usize::from(transport::stream_readable(f))),
        }
    }
}

/// Opens `url` like [`Transport::open`], keeping a second descriptor of the link to
/// sleep on (a UDP socket's clone, a serial port's duplicate).
pub(crate) fn open_socket(url: &str) -> Result<(Transport, Option<SocketWake>), TransportError> {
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
        Address::Serial { .. } => {
            let t = Transport::open(url)?;
            let wake = t.try_clone_stream().transpose()?.map(SocketWake::Stream);
            return Ok((t, wake));
        }
    };
    let wake = socket.try_clone()?;
    // Shared with the transport (one open file): receives never block.
    wake.set_nonblocking(true)?;
    Ok((
        Transport::from_udp(socket, peer),
        Some(SocketWake::Udp(wake)),
    ))
}

pub(crate) fn write_atomically(path: &Path, contents: &str) -> Result<(), SocketError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, contents)
        .and_then(|()| std::fs::rename(&tmp, path))
        .map_err(|source| SocketError::Io {
            what: format!("writing {}", path.display()),
            source,
        })
}
