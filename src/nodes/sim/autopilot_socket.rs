//! The sim's autopilot: the PX4-style stand-in of `incline-bridge` behind a real
//! socket (`sim.autopilot_url`), driven by the sim node once per physics tick.

use std::net::SocketAddr;
use std::time::Duration;

use incline_bridge::codec::SigningKey;
use incline_bridge::standin::{StandIn, StandInParams, StandInState};
use incline_bridge::transport::{self, Transport};
use incline_runtime::ipc;
use incline_runtime::msg::ImuSample;
use incline_runtime::stats::{Latency, LatencySummary};
use serde::Serialize;

use crate::nodes::mavlink_io::{
    open_socket, unix_minus_monotonic_ns, SocketError, SocketWake, RECV_BUF,
};

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct StandInSocketCounters {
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
pub struct StandInSocket {
    transport: Transport,
    wake: Option<SocketWake>,
    standin: StandIn,
    buf: Vec<u8>,
    last_setpoint_usec: u64,
    setpoint_age: Latency,
    counters: StandInSocketCounters,
}

impl StandInSocket {
    /// Opens `params.autopilot_url` (normally `udpin:…`: replies go to the companion
    /// once it has sent something).
    pub fn open(params: StandInParams) -> Result<Self, SocketError> {
        let (transport, wake) = open_socket(&params.autopilot_url)?;
        Ok(Self {
            transport,
            wake,
            standin: StandIn::new(params),
            buf: vec![0u8; RECV_BUF],
            last_setpoint_usec: 0,
            setpoint_age: Latency::default(),
            counters: StandInSocketCounters::default(),
        })
    }

    /// The stand-in of a run's configuration: listens on `sim.autopilot_url`, uses the
    /// bridge's throttle map (the two must be equal) and, when
    /// `bridge.signing_key_file` is set, the same key (signing link 0).
    pub fn from_config(cfg: &crate::config::Config) -> Result<Self, SocketError> {
        let params = StandInParams {
            autopilot_url: cfg.sim.autopilot_url.clone(),
            map: cfg.bridge.map.clone(),
            battery: cfg.sim.battery_for(&cfg.vehicle),
            companion_system_id: cfg.bridge.system_id,
            system_id: cfg.bridge.autopilot_system_id,
            component_id: cfg.bridge.autopilot_component_id,
            // The sim's plant (and its IMU) starts with the run, after arming; the
            // sim node also feeds it the vehicle at rest before the start.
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
        // A serial port: what it did not take of earlier frames.
        if self.transport.wants_write() && self.transport.flush().is_err() {
            self.counters.send_errors += 1;
        }
    }

    /// Serial links: writes what is queued, waiting at most `timeout` (at exit, so the
    /// last frame leaves whole); the bytes still queued after.
    pub fn drain(&mut self, timeout: Duration) -> usize {
        let _ = self.transport.drain(timeout);
        self.transport.queued_bytes()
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

    /// A pilot's RC mode switch ([`StandIn::pilot_set_mode`]); sent at once.
    pub fn pilot_set_mode(&mut self, now_ns: u64, mode: incline_bridge::codec::Px4Mode) {
        self.standin.pilot_set_mode(now_ns, mode);
        self.flush(now_ns);
    }

    pub fn state(&self) -> StandInState {
        self.standin.state()
    }

    pub fn standin(&self) -> &StandIn {
        &self.standin
    }

    pub fn counters(&self) -> StandInSocketCounters {
        self.counters
    }

    /// Age of each new setpoint when [`poll`](Self::poll) applied it: poll time − the
    /// setpoint's time_usec (the motor command's sensor sample time), µs. Meaningful
    /// when `now_ns` is CLOCK_MONOTONIC; includes the wait until the next poll.
    pub fn setpoint_age(&self) -> LatencySummary {
        self.setpoint_age.summary()
    }

    /// [`Self::wait_readable`] with µs resolution (ppoll); `None` when the link has no
    /// descriptor to sleep on (UDP and serial links both have one).
    pub fn wait_readable_precise(&mut self, timeout: Duration) -> Option<bool> {
        let w = self.wake.as_mut()?;
        Some(ipc::wait_any_precise(&mut [w], timeout).is_ok_and(|bits| bits != 0))
    }

    /// Sleeps until a datagram waits or `timeout` passes (ms resolution); true when
    /// one waits (serial links: bytes wait).
    pub fn wait_readable(&mut self, timeout: Duration) -> bool {
        match &mut self.wake {
            Some(w) => ipc::wait_any(&mut [w], timeout).is_ok_and(|bits| bits != 0),
            None => false,
        }
    }
}
