//! incline's MAVLink motor bridge and the sim's PX4-style autopilot stand-in.
//!
//! Data flow (docs/design.md §5): controller → (MotorCommand, shm) → **bridge** → MAVLink 2 →
//! autopilot (a real PX4 ≤ 1.13, or the sim's **stand-in**) → HIGHRES_IMU,
//! HEARTBEAT → bridge → (ImuSample, LinkStatus, shm).
//!
//! - [`codec`]: MAVLink 2 framing, signing and checked decoding, no transport, no clock.
//! - [`map`]: rotor speed (rad/s) ↔ normalized [0, 1] actuator value.
//! - [`link`]: the bridge's pure protocol state machine (OFFBOARD/arm sequence,
//!   watchdog, heartbeat, TIMESYNC, mocap forwarding).
//! - [`standin`]: the stand-in's pure state machine (PX4 modes, arming, offboard-loss
//!   failsafe, HIGHRES_IMU, TIMESYNC responder).
//! - [`budget`]: what the configured rates put on a serial link, against its baud.
//! - [`transport`]: the only IO: UDP and serial by mavlink-style address strings.
//!
//! Everything but [`transport`] takes time (ns, any monotonic clock) as an argument.

pub mod budget;
pub mod codec;
pub mod dds;
pub mod link;
pub mod map;
pub mod standin;
pub mod transport;

/// The workspace's one parameter error (`key` is its dotted config path).
pub use incline_runtime::params::ParamError;

/// Converts a duration in seconds to ns (negative and non-finite give 0).
pub(crate) fn s_to_ns(s: f64) -> u64 {
    if s.is_finite() && s > 0.0 {
        (s * 1e9).round() as u64
    } else {
        0
    }
}

/// Checks that `value` is finite and within `[lo, hi]`.
pub(crate) fn check_range(key: String, value: f64, lo: f64, hi: f64) -> Result<(), ParamError> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(())
    } else {
        Err(ParamError::new(
            key,
            format!("must be within [{lo}, {hi}], got {value}"),
        ))
    }
}

/// Periodic schedule without drift: true when a send is due at `t_ns`; `last` holds
/// the nominal time of the previous send (re-anchored to `t_ns` after a gap longer
/// than one period).
pub(crate) fn due(last: &mut Option<u64>, t_ns: u64, period_ns: u64) -> bool {
    match *last {
        None => {
            *last = Some(t_ns);
            true
        }
        Some(l) if t_ns >= l.saturating_add(period_ns) => {
            let next = l + period_ns;
            *last = Some(if t_ns >= next.saturating_add(period_ns) {
                t_ns
            } else {
                next
            });
            true
        }
        Some(_) => false,
    }
}
