//! Converts between incline's world frame (z up, body z down: R = diag(1,−1,−1) at
//! yaw 0) and PX4's NED/FRD: NED = world rotated by π about x_W, so a level vehicle at
//! yaw 0 has the identity attitude in NED. The map is its own inverse.

/// Position: (x, −y, −z).
pub fn ned_from_world(p: [f64; 3]) -> [f64; 3] {
    [p[0], -p[1], -p[2]]
}
/// Quaternion [w, x, y, z]: q_ned = (π about x) ⊗ q_world, scalar part made >= 0.
pub fn quat_ned_from_world(q: [f64; 4]) -> [f64; 4] {
    let r = [-q[1], q[0], -q[3], q[2]];
    if r[0] < 0.0 {
        [-r[0], -r[1], -r[2], -r[3]]
    } else {
        r
    }
}
pub fn world_from_ned(p: [f64; 3]) -> [f64; 3] {
    ned_from_world(p)
}
pub fn quat_world_from_ned(q: [f64; 4]) -> [f64; 4] {
    quat_ned_from_world(q)
}
