//! The byte budget of a serial link to the autopilot (issue 13; docs/design.md §5):
//! what the configured rates put on each direction of the wire, against what it
//! carries.
//!
//! - 8N1 framing: 10 bits a byte, so a line carries `baud / 10` bytes/s each way
//!   (921600 baud: 92 160 bytes/s);
//! - companion → autopilot: SET_ACTUATOR_CONTROL_TARGET at the controller rate,
//!   ATT_POS_MOCAP at the mocap rate (`forward_mocap`), HEARTBEAT, TIMESYNC;
//! - autopilot → companion: HIGHRES_IMU at `imu_rate_hz`, HEARTBEAT with
//!   EXTENDED_SYS_STATE, TIMESYNC answers; PX4 (MAV_x_RATE = 0, its default) sends
//!   at most `baud / 20` bytes/s, half the line, and skips stream messages beyond;
//! - frame sizes are those the codec encodes for typical values (MAVLink 2 drops
//!   trailing zero bytes of a payload), plus the 13-byte signature when signing.
//!
//! The budget counts only these streams: a real PX4 sends more on a link in
//! "Onboard" mode unless MAV_x_MODE/streams are set as bridge/README.md says.

use mavlink::dialects::common::{
    MavLandedState, MavMessage, MavState, MavVtolState, EXTENDED_SYS_STATE_DATA,
};

use crate::codec::{self, Encoder, Px4Mode, MAX_FRAME_LEN};
use crate::link::BridgeParams;

/// MAVLink 2 signature length, bytes.
const SIGNATURE_LEN: usize = 13;

/// One stream of frames on one direction of the link.
#[derive(Clone, Debug, PartialEq)]
pub struct Stream {
    pub name: &'static str,
    pub rate_hz: f64,
    /// Bytes of one frame on the wire.
    pub frame_bytes: usize,
}

impl Stream {
    pub fn bytes_per_s(&self) -> f64 {
        self.rate_hz * self.frame_bytes as f64
    }
}

/// Both directions of a serial link at the configured rates.
#[derive(Clone, Debug, PartialEq)]
pub struct LinkBudget {
    pub baud: u32,
    pub to_autopilot: Vec<Stream>,
    pub from_autopilot: Vec<Stream>,
}

fn frame_len(msg: &MavMessage, signed: bool) -> usize {
    let mut buf = [0u8; MAX_FRAME_LEN];
    let n = Encoder::new(1, 1)
        .encode(msg, 0, &mut buf)
        .expect("a frame fits MAX_FRAME_LEN");
    n + if signed { SIGNATURE_LEN } else { 0 }
}

impl LinkBudget {
    /// The budget of `params` on a line at `baud`, with mocap poses arriving at
    /// `mocap_rate_hz` (forwarded when `params.forward_mocap`).
    pub fn new(params: &BridgeParams, baud: u32, mocap_rate_hz: f64) -> Self {
        let signed = params.signing_key_file.is_some();
        let len = |m: &MavMessage| frame_len(m, signed);
        let hz = |period_s: f64| if period_s > 0.0 { 1.0 / period_s } else { 0.0 };
        let mut to_autopilot = vec![
            Stream {
                name: "SET_ACTUATOR_CONTROL_TARGET",
                rate_hz: hz(params.controller_period_s),
                frame_bytes: len(&codec::actuator_control_target(
                    u64::MAX / 3,
                    0,
                    1,
                    [0.41, 0.42, 0.43, 0.44],
                )),
            },
            Stream {
                name: "HEARTBEAT",
                rate_hz: hz(params.heartbeat_period_s),
                frame_bytes: len(&codec::heartbeat_onboard()),
            },
            Stream {
                name: "TIMESYNC",
                rate_hz: hz(params.timesync_period_s),
                frame_bytes: len(&codec::timesync(0, i64::MAX / 3, 1, 1)),
            },
        ];
        // The takeover poll (while engaged): MAV_CMD_REQUEST_MESSAGE(HEARTBEAT) up,
        // the HEARTBEAT and the COMMAND_ACK down.
        let poll_hz = params.heartbeat_poll_hz.max(0.0);
        if poll_hz > 0.0 {
            to_autopilot.push(Stream {
                name: "COMMAND_LONG REQUEST_MESSAGE(HEARTBEAT)",
                rate_hz: poll_hz,
                frame_bytes: len(&codec::request_message_command(
                    1,
                    1,
                    codec::HEARTBEAT_ID,
                    0,
                )),
            });
        }
        if params.forward_mocap {
            to_autopilot.push(Stream {
                name: "ATT_POS_MOCAP",
                rate_hz: mocap_rate_hz.max(0.0),
                frame_bytes: len(&codec::att_pos_mocap(
                    u64::MAX / 3,
                    [1.1, -2.2, -0.3],
                    [0.9, 0.1, -0.1, 0.2],
                )),
            });
        }
        // PX4 streams HIGHRES_IMU at 50 Hz on an onboard link unless asked.
        let imu_hz = if params.imu_rate_hz > 0.0 {
            params.imu_rate_hz
        } else {
            50.0
        };
        let from_autopilot = vec![
            Stream {
                name: "HIGHRES_IMU",
                rate_hz: imu_hz,
                frame_bytes: len(&codec::highres_imu(
                    u64::MAX / 3,
                    [0.11, -0.21, -9.81],
                    [0.011, -0.021, 0.031],
                )),
            },
            Stream {
                name: "HEARTBEAT + EXTENDED_SYS_STATE",
                rate_hz: hz(params.autopilot_heartbeat_period_s),
                frame_bytes: len(&codec::heartbeat_px4(
                    Px4Mode::Offboard,
                    true,
                    MavState::MAV_STATE_ACTIVE,
                )) + len(&MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                    vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
                    landed_state: MavLandedState::MAV_LANDED_STATE_IN_AIR,
                })),
            },
            Stream {
                name: "TIMESYNC",
                rate_hz: hz(params.timesync_period_s),
                frame_bytes: len(&codec::timesync(i64::MAX / 3, i64::MAX / 3, 1, 191)),
            },
        ];
        let mut from_autopilot = from_autopilot;
        if poll_hz > 0.0 {
            from_autopilot.push(Stream {
                name: "HEARTBEAT + COMMAND_ACK (polled)",
                rate_hz: poll_hz,
                frame_bytes: len(&codec::heartbeat_px4(
                    Px4Mode::Offboard,
                    true,
                    MavState::MAV_STATE_ACTIVE,
                )) + len(&codec::command_ack(
                    mavlink::dialects::common::MavCmd::MAV_CMD_REQUEST_MESSAGE,
                    mavlink::dialects::common::MavResult::MAV_RESULT_ACCEPTED,
                    191,
                    0,
                )),
            });
        }
        Self {
            baud,
            to_autopilot,
            from_autopilot,
        }
    }

    /// What the line carries each way, bytes/s (8N1: 10 bits a byte).
    pub fn line_bytes_per_s(&self) -> f64 {
        f64::from(self.baud) / 10.0
    }
    /// What PX4 sends at most with MAV_x_RATE = 0 (its default): half the line.
    pub fn px4_default_rate_bytes_per_s(&self) -> f64 {
        f64::from(self.baud) / 20.0
    }
    pub fn to_autopilot_bytes_per_s(&self) -> f64 {
        self.to_autopilot.iter().map(Stream::bytes_per_s).sum()
    }
    pub fn from_autopilot_bytes_per_s(&self) -> f64 {
        self.from_autopilot.iter().map(Stream::bytes_per_s).sum()
    }

    /// What does not fit, one sentence each (empty: both directions fit).
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        let (to, line) = (self.to_autopilot_bytes_per_s(), self.line_bytes_per_s());
        if to > line {
            out.push(format!(
                "companion → autopilot needs {to:.0} bytes/s, the line at {} baud carries {line:.0} (8N1): \
                 lower the controller rate (bridge.controller_period_s) or stop forwarding mocap",
                self.baud
            ));
        }
        let (from, px4) = (
            self.from_autopilot_bytes_per_s(),
            self.px4_default_rate_bytes_per_s(),
        );
        if from > px4 {
            out.push(format!(
                "autopilot → companion needs {from:.0} bytes/s, PX4 sends at most {px4:.0} at {} baud \
                 with MAV_x_RATE = 0 (half the line; {line:.0} if MAV_x_RATE is raised): \
                 lower bridge.imu_rate_hz",
                self.baud
            ));
        }
        out
    }

    /// One line: both directions against the line.
    pub fn summary(&self) -> String {
        let line = self.line_bytes_per_s();
        let pct = |x: f64| 100.0 * x / line;
        let imu = &self.from_autopilot[0];
        format!(
            "serial link budget at {} baud ({line:.0} bytes/s each way): companion → autopilot {:.0} bytes/s ({:.0} %), \
             autopilot → companion {:.0} bytes/s ({:.0} %; HIGHRES_IMU {:.0} Hz × {} bytes)",
            self.baud,
            self.to_autopilot_bytes_per_s(),
            pct(self.to_autopilot_bytes_per_s()),
            self.from_autopilot_bytes_per_s(),
            pct(self.from_autopilot_bytes_per_s()),
            imu.rate_hz,
            imu.frame_bytes,
        )
    }

    /// The highest HIGHRES_IMU rate PX4's default share (`baud / 20`) carries beside
    /// the other autopilot streams, Hz.
    pub fn max_imu_rate_hz(&self) -> f64 {
        let imu = &self.from_autopilot[0];
        let rest: f64 = self.from_autopilot[1..]
            .iter()
            .map(Stream::bytes_per_s)
            .sum();
        ((self.px4_default_rate_bytes_per_s() - rest) / imu.frame_bytes as f64).max(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_fit_921600_baud_and_a_2000_hz_controller_does_not() {
        let p = BridgeParams::default();
        let b = LinkBudget::new(&p, 921_600, 120.0);
        eprintln!("{}", b.summary());
        assert_eq!(b.line_bytes_per_s(), 92_160.0);
        // 500 Hz setpoints: 27.5 kB/s (55-byte frames, trailing zeros dropped).
        let sp = &b.to_autopilot[0];
        assert_eq!(sp.rate_hz, 500.0);
        assert!((50..=57).contains(&sp.frame_bytes), "{sp:?}");
        assert!(b.problems().is_empty(), "{:?}", b.problems());
        // 500 Hz HIGHRES_IMU fits PX4's half of the line, 1000 Hz does not.
        let max = b.max_imu_rate_hz();
        assert!((500.0..1000.0).contains(&max), "{max}");
        let fast_imu = BridgeParams {
            imu_rate_hz: 1000.0,
            ..p.clone()
        };
        let pr = LinkBudget::new(&fast_imu, 921_600, 120.0).problems();
        assert_eq!(pr.len(), 1);
        assert!(pr[0].contains("bridge.imu_rate_hz"), "{pr:?}");
        // 2 kHz setpoints with mocap do not fit 921600 baud; at 57600 nothing fits.
        let fast = BridgeParams {
            controller_period_s: 0.0005,
            ..p.clone()
        };
        let pr = LinkBudget::new(&fast, 921_600, 120.0).problems();
        assert!(pr[0].contains("controller_period_s"), "{pr:?}");
        assert_eq!(LinkBudget::new(&p, 57_600, 120.0).problems().len(), 2);
    }

    #[test]
    fn the_default_heartbeat_poll_fits_921600_baud_beside_500_hz_imu() {
        let p = BridgeParams::default();
        assert_eq!(p.heartbeat_poll_hz, crate::link::DEFAULT_HEARTBEAT_POLL_HZ);
        let off = BridgeParams {
            heartbeat_poll_hz: 0.0,
            ..p.clone()
        };
        let (on, off) = (
            LinkBudget::new(&p, 921_600, 120.0),
            LinkBudget::new(&off, 921_600, 120.0),
        );
        let up = on.to_autopilot_bytes_per_s() - off.to_autopilot_bytes_per_s();
        let down = on.from_autopilot_bytes_per_s() - off.from_autopilot_bytes_per_s();
        eprintln!(
            "heartbeat poll {} Hz: +{up:.0} B/s up, +{down:.0} B/s down; {}; max HIGHRES_IMU {:.0} Hz",
            p.heartbeat_poll_hz,
            on.summary(),
            on.max_imu_rate_hz()
        );
        // COMMAND_LONG (~45 B) up, HEARTBEAT + COMMAND_ACK (~40 B) down, 50 times a s.
        assert!((1500.0..3000.0).contains(&up), "{up}");
        assert!((1500.0..3000.0).contains(&down), "{down}");
        assert!(on.problems().is_empty(), "{:?}", on.problems());
        assert!(on.max_imu_rate_hz() >= 500.0, "{}", on.max_imu_rate_hz());
        assert!(on.from_autopilot_bytes_per_s() < on.px4_default_rate_bytes_per_s());
    }

    #[test]
    fn signing_adds_13_bytes_a_frame() {
        let p = BridgeParams::default();
        let signed = BridgeParams {
            signing_key_file: Some("k".into()),
            ..p.clone()
        };
        let (a, b) = (
            LinkBudget::new(&p, 921_600, 120.0),
            LinkBudget::new(&signed, 921_600, 120.0),
        );
        assert_eq!(
            b.to_autopilot[0].frame_bytes,
            a.to_autopilot[0].frame_bytes + 13
        );
    }
}
