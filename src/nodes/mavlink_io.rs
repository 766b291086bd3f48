//! MAVLink sockets of the processes, shared by the bridge node and the sim's
//! autopilot socket:
//! - [`open_socket`]: a transport plus a clone of its UDP socket to sleep on;
//! - [`SocketError`]: set-up failures;
//! - [`unix_minus_monotonic_ns`]: the offset signing time stamps need.

use std::net::UdpSocket;
use std::os::fd::AsRawFd;
use std::path::Path;
use std::time::{SystemTime, UNIX_EPOCH};

use incline_bridge::transport::{Address, Transport, TransportError};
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

/// A UDP socket's descriptor for `ipc::wait_any` (a clone of the transport's socket:
/// same open file, so readiness is the transport's).
#[derive(Debug)]
pub(crate) struct SocketWake(UdpSocket);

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
        Address::Serial { .. } => return Ok((Transport::open(url)?, None)),
    };
    let wake = socket.try_clone()?;
    // Shared with the transport (one open file): receives never block.
    wake.set_nonblocking(true)?;
    Ok((Transport::from_udp(socket, peer), Some(SocketWake(wake))))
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
