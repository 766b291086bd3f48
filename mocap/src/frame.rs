//! From the mocap's world and rigid-body frames to incline's (docs/design.md §1).
//!
//! - incline's world: z up (gravity −z), x/y horizontal; body: z_R opposite to the
//!   thrust, `world_from_body = diag(1, −1, −1)` when level at yaw 0.
//! - Mocap world → ours: the up axis ([`UpAxis::Y`] is Motive's default:
//!   `x_W = x_M, y_W = −z_M, z_W = y_M`; [`UpAxis::Z`] is the identity), then an
//!   optional fixed yaw/roll/pitch and offset (where the mocap origin sits in ours).
//! - Rigid body → body: by default the rigid body was defined while the vehicle sat
//!   level facing world +x with the rigid body's axes equal to the mocap world's
//!   (Motive's "create from selected markers" on a level vehicle); otherwise an
//!   explicit `rigid_body_from_body` rotation.
//! - Pure: [`FrameMap::apply`] takes a mocap pose and gives ours;
//!   [`FrameMap::to_mocap`] is its inverse (the emulator's side).

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// Which mocap axis points up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum UpAxis {
    /// Motive's default: Y up.
    #[default]
    Y,
    /// Z up (Motive's "Z up" streaming option, Qualisys' default).
    Z,
}

impl UpAxis {
    /// world_from_mocap for the axis alone.
    pub fn world_from_mocap(self) -> Matrix3<f64> {
        match self {
            UpAxis::Y => Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0),
            UpAxis::Z => Matrix3::identity(),
        }
    }
}

/// A pose as the mocap reports it (its world, its rigid body).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MocapFramePose {
    pub pos_m: [f64; 3],
    /// mocap_world_from_rigid_body, `[w, x, y, z]`.
    pub quat_wxyz: [f64; 4],
}

/// The fixed transform from mocap frames to incline's, built once from config.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMap {
    /// world_from_mocap (up axis then the fixed extra rotation).
    pub world_from_mocap: UnitQuaternion<f64>,
    /// Where the mocap origin sits in our world, m.
    pub mocap_origin_world_m: Vector3<f64>,
    pub rigid_body_from_body: UnitQuaternion<f64>,
}

/// Roll, pitch, yaw (deg, applied z-y-x: `Rz(yaw) Ry(pitch) Rx(roll)`) to a rotation.
pub fn rotation_from_rpy_deg(rpy_deg: [f64; 3]) -> UnitQuaternion<f64> {
    let [r, p, y] = rpy_deg.map(f64::to_radians);
    UnitQuaternion::from_euler_angles(r, p, y)
}

/// The body frame of a level vehicle at yaw 0 (design §1): `diag(1, −1, −1)`.
pub fn world_from_level_body() -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::new(
        1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0,
    )))
}

impl FrameMap {
    /// `extra_rpy_deg` rotates the up-converted mocap world into ours;
    /// `rigid_body_from_body_rpy_deg` None means "rigid body defined aligned with the
    /// mocap world on the level vehicle facing +x_W".
    pub fn new(
        up: UpAxis,
        extra_rpy_deg: [f64; 3],
        mocap_origin_world_m: [f64; 3],
        rigid_body_from_body_rpy_deg: Option<[f64; 3]>,
    ) -> Self {
        let up_q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
            up.world_from_mocap(),
        ));
        let world_from_mocap = rotation_from_rpy_deg(extra_rpy_deg) * up_q;
        let rigid_body_from_body = match rigid_body_from_body_rpy_deg {
            Some(rpy) => rotation_from_rpy_deg(rpy),
            // world_from_rb at definition = world_from_mocap (rb axes = mocap axes).
            None => world_from_mocap.inverse() * world_from_level_body(),
        };
        Self {
            world_from_mocap,
            mocap_origin_world_m: Vector3::from(mocap_origin_world_m),
            rigid_body_from_body,
        }
    }

    /// Our position (m) and world_from_body `[w, x, y, z]` for a mocap pose. A
    /// non-unit quaternion is normalized; a zero or non-finite one gives non-finite
    /// output (the gate rejects it).
    pub fn apply(&self, p: &MocapFramePose) -> ([f64; 3], [f64; 4]) {
        let pos = self.world_from_mocap * Vector3::from(p.pos_m) + self.mocap_origin_world_m;
        let [w, x, y, z] = p.quat_wxyz;
        let q = Quaternion::new(w, x, y, z);
        let n = q.norm();
        let q_m = if n.is_finite() && n > 1e-9 {
            UnitQuaternion::new_unchecked(q / n)
        } else {
            UnitQuaternion::new_unchecked(Quaternion::new(f64::NAN, f64::NAN, f64::NAN, f64::NAN))
        };
        let q_w = self.world_from_mocap * q_m * self.rigid_body_from_body;
        // One hemisphere (w >= 0), so equal rotations compare equal.
        let c = q_w.into_inner();
        let s = if c.w < 0.0 { -1.0 } else { 1.0 };
        ([pos.x, pos.y, pos.z], [s * c.w, s * c.i, s * c.j, s * c.k])
    }
}

impl FrameMap {
    /// The inverse of [`Self::apply`]: what the mocap would report for our pose
    /// (the emulator serves the plant's pose this way).
    pub fn to_mocap(
        &self,
        pos_world_m: [f64; 3],
        quat_world_from_body: [f64; 4],
    ) -> MocapFramePose {
        let p = self.world_from_mocap.inverse()
            * (Vector3::from(pos_world_m) - self.mocap_origin_world_m);
        let [w, x, y, z] = quat_world_from_body;
        let q_w = UnitQuaternion::new_normalize(Quaternion::new(w, x, y, z));
        let q_m = self.world_from_mocap.inverse() * q_w * self.rigid_body_from_body.inverse();
        let c = q_m.into_inner();
        let s = if c.w < 0.0 { -1.0 } else { 1.0 };
        MocapFramePose {
            pos_m: [p.x, p.y, p.z],
            quat_wxyz: [s * c.w, s * c.i, s * c.j, s * c.k],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
    }

    fn rot(q: [f64; 4]) -> Matrix3<f64> {
        UnitQuaternion::new_normalize(Quaternion::new(q[0], q[1], q[2], q[3]))
            .to_rotation_matrix()
            .into_inner()
    }

    #[test]
    fn y_up_maps_mocap_up_to_our_up_and_keeps_handedness() {
        let m = FrameMap::new(UpAxis::Y, [0.0; 3], [0.0; 3], None);
        let up = MocapFramePose {
            pos_m: [0.0, 1.0, 0.0],
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
        };
        let (p, _) = m.apply(&up);
        assert!(close(&p, &[0.0, 0.0, 1.0], 1e-12));
        let (p, _) = m.apply(&MocapFramePose {
            pos_m: [2.0, 0.0, 3.0],
            ..up
        });
        // x stays, mocap +z (towards the viewer in Motive) is our −y.
        assert!(close(&p, &[2.0, -3.0, 0.0], 1e-12));
        assert!(
            (m.world_from_mocap
                .to_rotation_matrix()
                .matrix()
                .determinant()
                - 1.0)
                .abs()
                < 1e-12
        );
    }

    #[test]
    fn z_up_is_identity_on_positions() {
        let m = FrameMap::new(UpAxis::Z, [0.0; 3], [0.0; 3], None);
        let (p, q) = m.apply(&MocapFramePose {
            pos_m: [1.0, 2.0, 3.0],
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
        });
        assert!(close(&p, &[1.0, 2.0, 3.0], 1e-12));
        // Identity rigid body on a level vehicle = our level body diag(1,-1,-1).
        assert!(
            (rot(q) - Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0)).norm() < 1e-12
        );
    }

    #[test]
    fn level_vehicle_reads_as_level_in_both_up_axes() {
        for up in [UpAxis::Y, UpAxis::Z] {
            let m = FrameMap::new(up, [0.0; 3], [0.0; 3], None);
            let (_, q) = m.apply(&MocapFramePose {
                pos_m: [0.0; 3],
                quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            });
            assert!(close(&q, &[0.0, 1.0, 0.0, 0.0], 1e-12), "{up:?} {q:?}");
        }
    }

    #[test]
    fn yaw_about_mocap_up_is_yaw_about_our_up() {
        // A 90° turn about Motive's y (its up) must be a 90° turn about our z: body x
        // (forward) goes from world +x to world +y... or −y, by the right-hand rule
        // about +z_W: +x → +y.
        let m = FrameMap::new(UpAxis::Y, [0.0; 3], [0.0; 3], None);
        let h = (FRAC_PI_2 / 2.0).cos();
        let s = (FRAC_PI_2 / 2.0).sin();
        let (_, q) = m.apply(&MocapFramePose {
            pos_m: [0.0; 3],
            quat_wxyz: [h, 0.0, s, 0.0],
        });
        let r = rot(q);
        let fwd = r * Vector3::x();
        assert!((fwd - Vector3::y()).norm() < 1e-12, "{fwd:?}");
        // Thrust axis (−z_R) still up.
        assert!((r * -Vector3::z() - Vector3::z()).norm() < 1e-12);
    }

    #[test]
    fn fixed_offset_and_extra_yaw_apply_after_the_up_axis() {
        let m = FrameMap::new(UpAxis::Z, [0.0, 0.0, 90.0], [10.0, 0.0, 0.5], None);
        let (p, q) = m.apply(&MocapFramePose {
            pos_m: [1.0, 0.0, 0.0],
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
        });
        assert!(close(&p, &[10.0, 1.0, 0.5], 1e-12), "{p:?}");
        // Default body mapping: the rigid body was defined aligned with the mocap
        // world, so the vehicle still reads as level at yaw 0 in ours.
        assert!(close(&q, &[0.0, 1.0, 0.0, 0.0], 1e-12), "{q:?}");
    }

    #[test]
    fn explicit_rigid_body_from_body_is_used() {
        // Rigid body frame already FRD-like: rb_from_body = identity, z-up mocap.
        let m = FrameMap::new(UpAxis::Z, [0.0; 3], [0.0; 3], Some([0.0; 3]));
        let (_, q) = m.apply(&MocapFramePose {
            pos_m: [0.0; 3],
            quat_wxyz: [0.0, 1.0, 0.0, 0.0],
        });
        // mocap_from_rb = Rx(180°) = diag(1,-1,-1): our level body.
        assert!(close(&q, &[0.0, 1.0, 0.0, 0.0], 1e-12), "{q:?}");
    }

    #[test]
    fn to_mocap_inverts_apply_for_every_config() {
        let q = UnitQuaternion::from_euler_angles(0.3, -0.5, 2.0).into_inner();
        let ours = ([1.0, -2.0, 0.75], [q.w, q.i, q.j, q.k]);
        for up in [UpAxis::Y, UpAxis::Z] {
            for body in [None, Some([10.0, -20.0, 30.0])] {
                let m = FrameMap::new(up, [1.0, 2.0, 45.0], [3.0, -1.0, 0.2], body);
                let back = m.apply(&m.to_mocap(ours.0, ours.1));
                assert!(close(&back.0, &ours.0, 1e-12), "{up:?} {back:?}");
                let s = if ours.1[0] * back.1[0] < 0.0 {
                    -1.0
                } else {
                    1.0
                };
                assert!(
                    close(&back.1.map(|x| s * x), &ours.1, 1e-12),
                    "{up:?} {back:?}"
                );
            }
        }
        // Y up: our altitude is Motive's y.
        let m = FrameMap::new(UpAxis::Y, [0.0; 3], [0.0; 3], None);
        let p = m.to_mocap([0.0, 0.0, 2.0], [0.0, 1.0, 0.0, 0.0]);
        assert!(close(&p.pos_m, &[0.0, 2.0, 0.0], 1e-12));
        assert!(close(&p.quat_wxyz, &[1.0, 0.0, 0.0, 0.0], 1e-12), "{p:?}");
    }

    #[test]
    fn bad_quaternions_give_non_finite_output() {
        let m = FrameMap::new(UpAxis::Y, [0.0; 3], [0.0; 3], None);
        let (_, q) = m.apply(&MocapFramePose {
            pos_m: [0.0; 3],
            quat_wxyz: [0.0; 4],
        });
        assert!(q.iter().any(|x| !x.is_finite()));
        let (_, q) = m.apply(&MocapFramePose {
            pos_m: [0.0; 3],
            quat_wxyz: [2.0, 0.0, 0.0, 0.0],
        });
        assert!(close(&q, &[0.0, 1.0, 0.0, 0.0], 1e-12));
    }
}
