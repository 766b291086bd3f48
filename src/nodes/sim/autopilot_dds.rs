//! The sim's PX4 ≥ 1.15 autopilot: the DDS stand-in of `incline-bridge`
//! (`incline_bridge::dds::standin::DdsStandIn`) behind its rustdds participant
//! (`sim.autopilot_dds`), driven by the sim node once per physics tick.
//! - clock: the stand-in's (PX4 boot) clock is CLOCK_MONOTONIC; the DDS wire clock is
//!   CLOCK_REALTIME (`UXRCE_DDS_SYNCT = 1`, the Agent on this host), as the bridge's;
//! - per received ActuatorMotors: its DDS write (`timestamp`) → this read, and its
//!   sample (`timestamp_sample`) → this read.

use incline_bridge::dds::participant::{DdsError, StandInIo};
use incline_bridge::dds::standin::{DdsStandIn, DdsStandInParams};
use incline_runtime::msg::{Header, ImuSample};
use incline_runtime::stats::{HopLatency, HopSummary};

use crate::nodes::mavlink_io::unix_minus_monotonic_ns;

/// The sim's DDS autopilot. The sim calls [`poll`](Self::poll) once per physics tick,
/// [`on_imu`](Self::on_imu) per IMU sample, and applies
/// [`rotor_command`](Self::rotor_command). Never blocks, never fails after
/// [`open`](Self::open): failed writes are counted.
#[derive(Debug)]
pub struct DdsStandInSocket {
    io: StandInIo,
    standin: DdsStandIn,
    last_motors_rx_ns: u64,
    motors_hop: HopLatency,
    samples_received: u64,
}

impl DdsStandInSocket {
    /// Joins the DDS domain of `params` (the process sets `dds_clock_offset_ns`).
    pub fn open(mut params: DdsStandInParams) -> Result<Self, DdsError> {
        params.dds_clock_offset_ns = i64::try_from(unix_minus_monotonic_ns()).unwrap_or(i64::MAX);
        let io = StandInIo::new(&params)?;
        Ok(Self {
            io,
            standin: DdsStandIn::new(params),
            last_motors_rx_ns: 0,
            motors_hop: HopLatency::new(),
            samples_received: 0,
        })
    }

    /// The stand-in of a run's configuration (`sim.autopilot_dds`; the config checks
    /// it is on `bridge.dds`'s domain with the same release and thrust model).
    pub fn from_config(cfg: &crate::config::Config) -> Result<Self, DdsError> {
        Self::open(DdsStandInParams {
            battery: cfg.sim.battery_for(&cfg.vehicle),
            ..cfg.sim.autopilot_dds.clone()
        })
    }

    /// Takes every sample received (at `now_ns`), advances the stand-in to `now_ns`
    /// and publishes what it has. Returns the samples handled.
    pub fn poll(&mut self, now_ns: u64) -> usize {
        let n = self.io.poll(now_ns, &mut self.standin);
        self.samples_received += n as u64;
        if let Some((rx_ns, m)) = self.standin.last_actuator_motors() {
            if rx_ns != self.last_motors_rx_ns {
                self.last_motors_rx_ns = rx_ns;
                let header = Header {
                    sample_time_ns: self.standin.local_ns_of_wire_us(m.timestamp_sample),
                    publish_time_ns: self.standin.local_ns_of_wire_us(m.timestamp),
                    seq: 0,
                };
                self.motors_hop.record(&header, rx_ns);
            }
        }
        self.io.publish(self.standin.tick(now_ns));
        n
    }

    /// Publishes an IMU sample of the plant as sensor_combined now, with whatever
    /// else is due at `now_ns`.
    pub fn on_imu(&mut self, now_ns: u64, imu: &ImuSample) {
        self.standin.on_imu(now_ns, imu);
        self.io.publish(self.standin.tick(now_ns));
    }

    /// Rotor speeds the plant applies, rad/s; `None` while disarmed.
    pub fn rotor_command(&self) -> Option<[f64; 4]> {
        self.standin.rotor_command()
    }

    /// True while the offboard-loss failsafe is engaged.
    pub fn failsafe(&self) -> bool {
        self.standin.failsafe().is_some()
    }

    /// Armed in OFFBOARD without failsafe.
    pub fn engaged(&self) -> bool {
        use incline_bridge::dds::msgs::VehicleStatus;
        self.standin.armed()
            && self.standin.nav_state() == VehicleStatus::NAVIGATION_STATE_OFFBOARD
            && self.standin.failsafe().is_none()
    }

    pub fn standin(&self) -> &DdsStandIn {
        &self.standin
    }

    /// Per ActuatorMotors read: `receive_minus_publish` = DDS write (its `timestamp`,
    /// µs resolution) → read here; `receive_minus_sample` = the motor command's
    /// sensor sample → read here. Both include the wait for the next poll (≤ 1 tick).
    pub fn actuator_motors_hop(&self) -> HopSummary {
        self.motors_hop.summary()
    }

    /// Counters for the sim's summary.
    pub fn counters(&self) -> [(&'static str, u64); 17] {
        let st = self.standin.stats();
        [
            ("standin_dds_samples_received", self.samples_received),
            ("standin_motors_received", st.motors_received),
            ("standin_motors_ignored", st.motors_ignored),
            ("standin_motors_invalid", st.motors_invalid),
            (
                "standin_offboard_modes_received",
                st.offboard_modes_received,
            ),
            ("standin_commands_received", st.commands_received),
            ("standin_commands_rejected", st.commands_rejected),
            ("standin_commands_not_for_us", st.commands_not_for_us),
            ("standin_imu_sent", st.imu_sent),
            ("standin_failsafes", st.failsafes),
            ("standin_malformed", st.malformed),
            ("standin_write_errors", self.io.write_errors),
            ("standin_armed_at_end", u64::from(self.standin.armed())),
            ("standin_terminated", u64::from(self.standin.terminated())),
            ("standin_battery_status_sent", st.battery_status_sent),
            ("standin_battery_min_mv", st.battery_min_mv),
            ("standin_battery_max_mv", st.battery_max_mv),
        ]
    }
}
