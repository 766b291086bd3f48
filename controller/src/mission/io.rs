//! What one controller step consumes and produces:
//! - [`VehicleState`]: the state estimate (or truth) in;
//! - [`ControlOutput`]: rotor speeds, phase, thrust, torque and reference out.

use super::Phase;
use crate::tethered::FlatReference;
use nalgebra::{Matrix3, Vector3};

/// The state the controller acts on (an estimate, or the truth in tests).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    /// Time of the sensor data this state derives from, s.
    pub t_s: f64,
    pub pos_world_m: Vector3<f64>,
    pub vel_world_mps: Vector3<f64>,
    pub world_from_body: Matrix3<f64>,
    pub rate_body_radps: Vector3<f64>,
}

impl VehicleState {
    pub(super) fn is_finite(&self) -> bool {
        self.t_s.is_finite()
            && self.pos_world_m.iter().all(|v| v.is_finite())
            && self.vel_world_mps.iter().all(|v| v.is_finite())
            && self.world_from_body.iter().all(|v| v.is_finite())
            && self.rate_body_radps.iter().all(|v| v.is_finite())
    }
}

/// One step's output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControlOutput {
    pub rotor_speed_radps: [f64; 4],
    pub armed: bool,
    pub phase: Phase,
    pub thrust_n: f64,
    pub torque_body_nm: Vector3<f64>,
    pub nominal_tension_n: f64,
    pub reference: FlatReference,
}
