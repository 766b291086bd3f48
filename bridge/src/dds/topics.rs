//! DDS topic names of PX4's uXRCE-DDS bridge, per PX4 release.
//!
//! PX4 names a uORB topic `<t>` on DDS `rt/fmu/{in,out}/<t>` (`rt/<ns>/fmu/...` with
//! `UXRCE_DDS_NS`); since 1.16 a message whose `MESSAGE_VERSION` is > 0 gets the
//! suffix `_v<version>` (of the types here only `VehicleStatus`, version 1 in 1.16).

use serde::{Deserialize, Serialize};

use crate::ParamError;

/// PX4 release line, for the topic names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Px4Release {
    /// 1.15: no version suffixes.
    #[serde(rename = "1.15")]
    V1_15,
    /// 1.16: `vehicle_status_v1`.
    #[serde(rename = "1.16")]
    V1_16,
}

/// Every topic name incline uses (full DDS names, `rt/...`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Topics {
    pub actuator_motors: String,
    pub offboard_control_mode: String,
    pub vehicle_command: String,
    pub vehicle_status: String,
    pub sensor_combined: String,
    pub vehicle_command_ack: String,
    pub failsafe_flags: String,
    pub vehicle_land_detected: String,
    pub timesync_status: String,
    /// `battery_status` (MESSAGE_VERSION 0 in 1.16: no suffix).
    pub battery_status: String,
}

impl Topics {
    /// The names of `release`, under `namespace` (PX4 `UXRCE_DDS_NS`; empty: none).
    pub fn new(release: Px4Release, namespace: &str) -> Self {
        let root = if namespace.is_empty() {
            "rt/fmu".to_string()
        } else {
            format!("rt/{namespace}/fmu")
        };
        let status_version = match release {
            Px4Release::V1_15 => 0,
            Px4Release::V1_16 => 1,
        };
        let versioned = |name: &str, v: u32| {
            if v == 0 {
                name.to_string()
            } else {
                format!("{name}_v{v}")
            }
        };
        let inp = |n: &str| format!("{root}/in/{n}");
        let out = |n: &str| format!("{root}/out/{n}");
        Self {
            actuator_motors: inp("actuator_motors"),
            offboard_control_mode: inp("offboard_control_mode"),
            vehicle_command: inp("vehicle_command"),
            vehicle_status: out(&versioned("vehicle_status", status_version)),
            sensor_combined: out("sensor_combined"),
            vehicle_command_ack: out("vehicle_command_ack"),
            failsafe_flags: out("failsafe_flags"),
            vehicle_land_detected: out("vehicle_land_detected"),
            timesync_status: out("timesync_status"),
            battery_status: out("battery_status"),
        }
    }
}

/// Checks a `UXRCE_DDS_NS`-style namespace (letters, digits, `_`; may be empty).
pub fn validate_namespace(key: &str, ns: &str) -> Result<(), ParamError> {
    if ns.bytes().all(|c| c.is_ascii_alphanumeric() || c == b'_') {
        Ok(())
    } else {
        Err(ParamError::new(key, "only letters, digits and '_'"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_per_release_and_namespace() {
        let t = Topics::new(Px4Release::V1_15, "");
        assert_eq!(t.actuator_motors, "rt/fmu/in/actuator_motors");
        assert_eq!(t.vehicle_status, "rt/fmu/out/vehicle_status");
        let t = Topics::new(Px4Release::V1_16, "px4_1");
        assert_eq!(t.vehicle_status, "rt/px4_1/fmu/out/vehicle_status_v1");
        assert_eq!(t.vehicle_command, "rt/px4_1/fmu/in/vehicle_command");
        assert_eq!(t.sensor_combined, "rt/px4_1/fmu/out/sensor_combined");
    }
}
