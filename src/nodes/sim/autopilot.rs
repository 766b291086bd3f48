//! The sim's autopilot stand-in, whichever protocol the bridge speaks
//! (`bridge.autopilot`): MAVLink ([`StandInSocket`]) or uXRCE-DDS
//! ([`DdsStandInSocket`]). One set of calls for the sim node.

use std::time::Duration;

use incline_bridge::link::AutopilotProtocol;
use incline_runtime::msg::ImuSample;
use incline_runtime::stats::LatencySummary;

use super::autopilot_dds::DdsStandInSocket;
use super::autopilot_socket::StandInSocket;
use crate::nodes::summary::NodeSummary;

/// The stand-in the sim serves (boxed: made once, both are large).
#[derive(Debug)]
pub enum Autopilot {
    Mavlink(Box<StandInSocket>),
    Dds(Box<DdsStandInSocket>),
}

impl Autopilot {
    /// The stand-in of `bridge.autopilot`.
    pub fn from_config(cfg: &crate::config::Config) -> anyhow::Result<Self> {
        Ok(match cfg.bridge.autopilot {
            AutopilotProtocol::Px4Mavlink => {
                Autopilot::Mavlink(Box::new(StandInSocket::from_config(cfg)?))
            }
            AutopilotProtocol::Px4Dds => {
                Autopilot::Dds(Box::new(DdsStandInSocket::from_config(cfg)?))
            }
        })
    }

    pub fn poll(&mut self, now_ns: u64) {
        match self {
            Autopilot::Mavlink(s) => {
                s.poll(now_ns);
            }
            Autopilot::Dds(s) => {
                s.poll(now_ns);
            }
        }
    }

    pub fn on_imu(&mut self, now_ns: u64, imu: &ImuSample) {
        match self {
            Autopilot::Mavlink(s) => s.on_imu(now_ns, imu),
            Autopilot::Dds(s) => s.on_imu(now_ns, imu),
        }
    }

    /// Rotor speeds the plant applies, rad/s; `None` while disarmed.
    pub fn rotor_command(&self) -> Option<[f64; 4]> {
        match self {
            Autopilot::Mavlink(s) => s.rotor_command(),
            Autopilot::Dds(s) => s.rotor_command(),
        }
    }

    /// A pilot's RC mode switch (MAVLink stand-in only; false on DDS: not modelled).
    pub fn pilot_set_mode(&mut self, now_ns: u64, mode: incline_bridge::codec::Px4Mode) -> bool {
        match self {
            Autopilot::Mavlink(s) => {
                s.pilot_set_mode(now_ns, mode);
                true
            }
            Autopilot::Dds(_) => false,
        }
    }

    /// True while the stand-in's offboard-loss failsafe is engaged.
    pub fn failsafe(&self) -> bool {
        match self {
            Autopilot::Mavlink(s) => s.state().failsafe.is_some(),
            Autopilot::Dds(s) => s.failsafe(),
        }
    }

    /// Armed in OFFBOARD without failsafe.
    pub fn engaged(&self) -> bool {
        match self {
            Autopilot::Mavlink(s) => {
                let st = s.state();
                st.armed
                    && st.mode == incline_bridge::codec::Px4Mode::Offboard
                    && st.failsafe.is_none()
            }
            Autopilot::Dds(s) => s.engaged(),
        }
    }

    /// Sleeps until a datagram waits or `timeout` (DDS: just sleeps; rustdds
    /// receives on its own threads), then serves the stand-in at `now_ns()`.
    pub fn serve(&mut self, timeout: Duration, now_ns: impl Fn() -> u64) {
        match self {
            Autopilot::Mavlink(s) => {
                s.wait_readable(timeout);
            }
            Autopilot::Dds(_) => std::thread::sleep(timeout),
        }
        self.poll(now_ns());
    }

    /// Sleeps until a datagram waits or `timeout` (µs resolution): `Some(true)` when
    /// one waits (a UDP datagram or serial bytes), `None` when this stand-in has no
    /// descriptor to sleep on (DDS): the caller then polls at its ticks.
    pub fn wait_datagram(&mut self, timeout: Duration) -> Option<bool> {
        match self {
            Autopilot::Mavlink(s) => s.wait_readable_precise(timeout),
            Autopilot::Dds(_) => None,
        }
    }

    /// Sensor sample time of the setpoint in force, ns (MAVLink: its `time_usec`;
    /// `None` on DDS, whose hop is timed by its own reader).
    pub fn setpoint_sample_ns(&self) -> Option<u64> {
        match self {
            Autopilot::Mavlink(s) => Some(s.state().setpoint_time_usec.saturating_mul(1000)),
            Autopilot::Dds(_) => None,
        }
    }

    /// Age of each new setpoint when the plant took it: poll time − its sensor
    /// sample time, µs.
    pub fn setpoint_age(&self) -> LatencySummary {
        match self {
            Autopilot::Mavlink(s) => s.setpoint_age(),
            Autopilot::Dds(s) => s.actuator_motors_hop().receive_minus_sample,
        }
    }

    /// The stand-in's counters (and, on DDS, the ActuatorMotors hop) into `s`.
    pub fn add_to_summary(&self, s: &mut NodeSummary) {
        match self {
            Autopilot::Mavlink(l) => {
                let st = l.standin().stats();
                let c = l.counters();
                for (k, v) in [
                    ("standin_setpoints_received", st.setpoints_received),
                    ("standin_setpoints_ignored", st.setpoints_ignored),
                    ("standin_setpoints_invalid", st.setpoints_invalid),
                    ("standin_commands_received", st.commands_received),
                    ("standin_commands_rejected", st.commands_rejected),
                    ("standin_imu_sent", st.imu_sent),
                    ("standin_timesync_replies", st.timesync_replies),
                    ("standin_mocap_received", st.mocap_received),
                    ("standin_failsafes", st.failsafes),
                    ("standin_arm_requests", st.arm_requests),
                    ("standin_offboard_requests", st.offboard_requests),
                    ("standin_heartbeat_requests", st.heartbeat_requests),
                    ("standin_statustexts_sent", st.statustexts_sent),
                    ("standin_pilot_mode_switches", st.pilot_mode_switches),
                    (
                        "standin_setpoints_after_pilot_reported",
                        st.setpoints_after_pilot_reported,
                    ),
                    (
                        "standin_arm_requests_after_pilot",
                        st.arm_requests_after_pilot,
                    ),
                    (
                        "standin_offboard_requests_after_pilot",
                        st.offboard_requests_after_pilot,
                    ),
                    ("standin_armed_at_end", u64::from(l.state().armed)),
                    (
                        "standin_mode_at_end",
                        u64::from(l.state().mode.custom_mode()),
                    ),
                    ("standin_terminated", u64::from(l.state().terminated)),
                    ("standin_max_setpoint_gap_us", st.max_setpoint_gap_us),
                    ("standin_sys_status_sent", st.sys_status_sent),
                    ("standin_battery_status_sent", st.battery_status_sent),
                    ("standin_battery_min_mv", st.battery_min_mv),
                    ("standin_battery_max_mv", st.battery_max_mv),
                    ("standin_battery_consumed_mah", st.battery_consumed_mah),
                    (
                        "standin_pilot_switch_to_reported_us",
                        st.pilot_switch_to_reported_us,
                    ),
                    (
                        "standin_pilot_switch_to_last_setpoint_us",
                        st.pilot_switch_to_last_setpoint_us,
                    ),
                    ("standin_datagrams_received", c.datagrams_received),
                    ("standin_frames_sent", c.frames_sent),
                    ("standin_sends_dropped", c.sends_dropped),
                    ("standin_send_errors", c.send_errors),
                    ("standin_malformed", l.standin().decode_stats().malformed()),
                ] {
                    s.counters.insert(k.into(), v);
                }
            }
            Autopilot::Dds(d) => {
                for (k, v) in d.counters() {
                    s.counters.insert(k.into(), v);
                }
                s.hops
                    .insert(ACTUATOR_MOTORS_HOP.into(), d.actuator_motors_hop());
            }
        }
    }
}

/// The sim summary's hop of ActuatorMotors: DDS write → the stand-in's read.
pub const ACTUATOR_MOTORS_HOP: &str = "dds.actuator_motors";
