//! The 15-state error-state Kalman filter: nominal state, IMU propagation, mocap
//! correction, and the fixed-size history used for latency compensation.
//!
//! Error state `δx = [δp, δv, δθ, δb_g, δb_a]` with the attitude error on the right
//! (body frame): `R_true = R̂ Exp(δθ)`. The IMU measures `ω_m = ω + b_g + n_g` and the
//! specific force `a_m = Rᵀ(p̈ + g z_W) + b_a + n_a`.

use incline_runtime::model::GRAVITY_MPS2;
use nalgebra::{Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};

pub(crate) type Mat15 = SMatrix<f64, 15, 15>;
type Mat6 = SMatrix<f64, 6, 6>;
type Mat15x6 = SMatrix<f64, 15, 6>;
type Vec6 = SVector<f64, 6>;

/// Error-state indices.
pub(crate) const IP: usize = 0;
pub(crate) const IV: usize = 3;
pub(crate) const ITH: usize = 6;
pub(crate) const IBG: usize = 9;
pub(crate) const IBA: usize = 12;

/// IMU samples of history kept for delayed measurements (128 ms at 500 Hz).
pub const HISTORY_CAPACITY: usize = 64;

/// The nominal (full) state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Nominal {
    pub pos_world_m: Vector3<f64>,
    pub vel_world_mps: Vector3<f64>,
    pub world_from_body: UnitQuaternion<f64>,
    pub gyro_bias_radps: Vector3<f64>,
    pub accel_bias_mps2: Vector3<f64>,
}

impl Nominal {
    pub fn at_pose(pos_world_m: Vector3<f64>, world_from_body: UnitQuaternion<f64>) -> Self {
        Self {
            pos_world_m,
            vel_world_mps: Vector3::zeros(),
            world_from_body,
            gyro_bias_radps: Vector3::zeros(),
            accel_bias_mps2: Vector3::zeros(),
        }
    }
}

/// One IMU measurement in filter form.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct ImuInput {
    pub gyro_body_radps: Vector3<f64>,
    pub accel_body_mps2: Vector3<f64>,
}

/// Continuous-time noise densities, squared (PSDs).
#[derive(Clone, Copy, Debug)]
pub(crate) struct ProcessNoise {
    pub gyro_psd: f64,
    pub accel_psd: f64,
    pub gyro_walk_psd: f64,
    pub accel_walk_psd: f64,
}

/// Filter state at one instant: nominal state and error covariance.
#[derive(Clone, Copy, Debug)]
pub(crate) struct FilterState {
    pub x: Nominal,
    pub cov: Mat15,
}

/// Propagates `s` over `dt_s` with the IMU sample `u` (held over the interval).
pub(crate) fn propagate(s: &FilterState, u: &ImuInput, dt_s: f64, q: &ProcessNoise) -> FilterState {
    if dt_s <= 0.0 {
        return *s;
    }
    let x = &s.x;
    let omega = u.gyro_body_radps - x.gyro_bias_radps;
    let f_body = u.accel_body_mps2 - x.accel_bias_mps2;
    let dq = UnitQuaternion::from_scaled_axis(omega * dt_s);
    // Mid-interval attitude for the specific force (second order in the rotation).
    let q_mid = x.world_from_body * UnitQuaternion::from_scaled_axis(omega * (0.5 * dt_s));
    let r_mid = q_mid.to_rotation_matrix().into_inner();
    let acc_world = r_mid * f_body - Vector3::z() * GRAVITY_MPS2;
    let next = Nominal {
        pos_world_m: x.pos_world_m + x.vel_world_mps * dt_s + acc_world * (0.5 * dt_s * dt_s),
        vel_world_mps: x.vel_world_mps + acc_world * dt_s,
        world_from_body: x.world_from_body * dq,
        gyro_bias_radps: x.gyro_bias_radps,
        accel_bias_mps2: x.accel_bias_mps2,
    };

    // Error-state transition Φ (first order, exact rotation block).
    let mut phi = Mat15::identity();
    let i3 = Matrix3::identity();
    phi.fixed_view_mut::<3, 3>(IP, IV).copy_from(&(i3 * dt_s));
    phi.fixed_view_mut::<3, 3>(IV, ITH)
        .copy_from(&(-r_mid * f_body.cross_matrix() * dt_s));
    phi.fixed_view_mut::<3, 3>(IV, IBA)
        .copy_from(&(-r_mid * dt_s));
    phi.fixed_view_mut::<3, 3>(ITH, ITH)
        .copy_from(&dq.to_rotation_matrix().into_inner().transpose());
    phi.fixed_view_mut::<3, 3>(ITH, IBG)
        .copy_from(&(-i3 * dt_s));
    let mut cov = phi * s.cov * phi.transpose();
    for k in 0..3 {
        cov[(IV + k, IV + k)] += q.accel_psd * dt_s;
        cov[(ITH + k, ITH + k)] += q.gyro_psd * dt_s;
        cov[(IBG + k, IBG + k)] += q.gyro_walk_psd * dt_s;
        cov[(IBA + k, IBA + k)] += q.accel_walk_psd * dt_s;
    }
    FilterState { x: next, cov }
}

/// The selected rows of a 6-dof pose measurement: δp and δθ.
const MEAS_IDX: [usize; 6] = [IP, IP + 1, IP + 2, ITH, ITH + 1, ITH + 2];

/// Result of a mocap correction attempt.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Correction {
    Applied { chi2: f64 },
    Gated { chi2: f64 },
    Singular,
}

/// Corrects `s` with a pose measurement; `meas_var` = (σ_p², σ_θ²). The state is
/// left unchanged unless the result is `Applied`.
pub(crate) fn correct_pose(
    s: &mut FilterState,
    pos_world_m: &Vector3<f64>,
    world_from_body: &UnitQuaternion<f64>,
    meas_var: (f64, f64),
    gate_chi2: f64,
) -> Correction {
    let dp = pos_world_m - s.x.pos_world_m;
    let dth = (s.x.world_from_body.inverse() * world_from_body).scaled_axis();
    let r = Vec6::new(dp.x, dp.y, dp.z, dth.x, dth.y, dth.z);

    // P Hᵀ is the 6 selected columns of P; H P Hᵀ the selected block.
    let mut pht = Mat15x6::zeros();
    for (j, &c) in MEAS_IDX.iter().enumerate() {
        pht.set_column(j, &s.cov.column(c));
    }
    let mut innov_cov = Mat6::zeros();
    for (i, &row) in MEAS_IDX.iter().enumerate() {
        for j in 0..6 {
            innov_cov[(i, j)] = pht[(row, j)];
        }
    }
    for k in 0..3 {
        innov_cov[(k, k)] += meas_var.0;
        innov_cov[(3 + k, 3 + k)] += meas_var.1;
    }
    let Some(chol) = innov_cov.cholesky() else {
        return Correction::Singular;
    };
    let s_inv_r = chol.solve(&r);
    let chi2 = r.dot(&s_inv_r);
    if !(chi2.is_finite() && chi2 <= gate_chi2) {
        return Correction::Gated { chi2 };
    }
    let gain = pht * chol.inverse();
    let dx = gain * r;

    // Joseph form: P = (I − K H) P (I − K H)ᵀ + K R Kᵀ.
    let mut i_kh = Mat15::identity();
    for (j, &c) in MEAS_IDX.iter().enumerate() {
        for row in 0..15 {
            i_kh[(row, c)] -= gain[(row, j)];
        }
    }
    let mut k_r_kt = Mat15::zeros();
    for j in 0..6 {
        let var = if j < 3 { meas_var.0 } else { meas_var.1 };
        let col = gain.column(j);
        k_r_kt += col * col.transpose() * var;
    }
    let cov = i_kh * s.cov * i_kh.transpose() + k_r_kt;
    s.cov = (cov + cov.transpose()) * 0.5;

    let x = &mut s.x;
    x.pos_world_m += dx.fixed_rows::<3>(IP);
    x.vel_world_mps += dx.fixed_rows::<3>(IV);
    x.world_from_body *= UnitQuaternion::from_scaled_axis(dx.fixed_rows::<3>(ITH).into_owned());
    x.gyro_bias_radps += dx.fixed_rows::<3>(IBG);
    x.accel_bias_mps2 += dx.fixed_rows::<3>(IBA);
    Correction::Applied { chi2 }
}

/// One history node: the filter state at `time_ns`, reached from the previous node by
/// integrating `imu` over `dt_s`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Node {
    pub time_ns: u64,
    pub state: FilterState,
    pub imu: ImuInput,
    pub dt_s: f64,
}

/// Fixed-capacity ring of history nodes, oldest first; allocated once.
#[derive(Clone, Debug)]
pub(crate) struct History {
    nodes: Box<[Node]>,
    head: usize,
    len: usize,
}

impl History {
    pub fn new(fill: Node) -> Self {
        Self {
            nodes: vec![fill; HISTORY_CAPACITY].into_boxed_slice(),
            head: 0,
            len: 0,
        }
    }
    pub fn clear(&mut self) {
        self.head = 0;
        self.len = 0;
    }
    pub fn len(&self) -> usize {
        self.len
    }
    fn slot(&self, i: usize) -> usize {
        (self.head + i) % HISTORY_CAPACITY
    }
    /// The i-th node, 0 = oldest.
    pub fn get(&self, i: usize) -> &Node {
        &self.nodes[self.slot(i)]
    }
    pub fn get_mut(&mut self, i: usize) -> &mut Node {
        let s = self.slot(i);
        &mut self.nodes[s]
    }
    pub fn newest(&self) -> Option<&Node> {
        (self.len > 0).then(|| self.get(self.len - 1))
    }
    pub fn push(&mut self, node: Node) {
        if self.len == HISTORY_CAPACITY {
            self.head = (self.head + 1) % HISTORY_CAPACITY;
            self.len -= 1;
        }
        let s = self.slot(self.len);
        self.nodes[s] = node;
        self.len += 1;
    }
    /// Index of the newest node with `time_ns <= t_ns`.
    pub fn newest_at_or_before(&self, t_ns: u64) -> Option<usize> {
        (0..self.len).rev().find(|&i| self.get(i).time_ns <= t_ns)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn noise() -> ProcessNoise {
        ProcessNoise {
            gyro_psd: 1e-7,
            accel_psd: 1e-5,
            gyro_walk_psd: 1e-9,
            accel_walk_psd: 1e-5,
        }
    }

    #[test]
    fn hovering_imu_keeps_a_level_state_at_rest() {
        let q = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let mut s = FilterState {
            x: Nominal::at_pose(Vector3::new(1.0, 2.0, 3.0), q),
            cov: Mat15::identity() * 1e-6,
        };
        let u = ImuInput {
            gyro_body_radps: Vector3::zeros(),
            accel_body_mps2: q.inverse() * Vector3::new(0.0, 0.0, GRAVITY_MPS2),
        };
        for _ in 0..500 {
            s = propagate(&s, &u, 0.002, &noise());
        }
        assert!((s.x.pos_world_m - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-9);
        assert!(s.x.vel_world_mps.norm() < 1e-9);
        // Uncertainty grows without corrections.
        assert!(s.cov[(IP, IP)] > 1e-6 && s.cov[(IV, IV)] > 1e-6);
    }

    #[test]
    fn propagation_jacobian_matches_finite_differences() {
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 0.5);
        let base = FilterState {
            x: Nominal {
                pos_world_m: Vector3::new(0.1, 0.2, 0.3),
                vel_world_mps: Vector3::new(0.5, -0.4, 0.2),
                world_from_body: q,
                gyro_bias_radps: Vector3::new(0.01, -0.02, 0.03),
                accel_bias_mps2: Vector3::new(0.1, 0.05, -0.1),
            },
            cov: Mat15::zeros(),
        };
        let u = ImuInput {
            gyro_body_radps: Vector3::new(1.0, -0.5, 0.3),
            accel_body_mps2: Vector3::new(0.5, 1.0, -9.0),
        };
        let dt = 0.002;
        let zero = ProcessNoise {
            gyro_psd: 0.0,
            accel_psd: 0.0,
            gyro_walk_psd: 0.0,
            accel_walk_psd: 0.0,
        };
        let nominal_next = propagate(&base, &u, dt, &zero).x;
        let perturb = |x: &Nominal, d: &SVector<f64, 15>| Nominal {
            pos_world_m: x.pos_world_m + d.fixed_rows::<3>(IP),
            vel_world_mps: x.vel_world_mps + d.fixed_rows::<3>(IV),
            world_from_body: x.world_from_body
                * UnitQuaternion::from_scaled_axis(d.fixed_rows::<3>(ITH).into_owned()),
            gyro_bias_radps: x.gyro_bias_radps + d.fixed_rows::<3>(IBG),
            accel_bias_mps2: x.accel_bias_mps2 + d.fixed_rows::<3>(IBA),
        };
        let diff = |a: &Nominal, b: &Nominal| {
            let mut d = SVector::<f64, 15>::zeros();
            d.fixed_rows_mut::<3>(IP)
                .copy_from(&(a.pos_world_m - b.pos_world_m));
            d.fixed_rows_mut::<3>(IV)
                .copy_from(&(a.vel_world_mps - b.vel_world_mps));
            d.fixed_rows_mut::<3>(ITH)
                .copy_from(&(b.world_from_body.inverse() * a.world_from_body).scaled_axis());
            d.fixed_rows_mut::<3>(IBG)
                .copy_from(&(a.gyro_bias_radps - b.gyro_bias_radps));
            d.fixed_rows_mut::<3>(IBA)
                .copy_from(&(a.accel_bias_mps2 - b.accel_bias_mps2));
            d
        };
        // Φ from the covariance of a unit perturbation: propagate P = e_j e_jᵀ.
        for j in 0..15 {
            let mut s = base;
            s.cov[(j, j)] = 1.0;
            let phi_col_sq = propagate(&s, &u, dt, &zero).cov;
            let eps = 1e-6;
            let mut d = SVector::<f64, 15>::zeros();
            d[j] = eps;
            let fd = diff(
                &propagate(
                    &FilterState {
                        x: perturb(&base.x, &d),
                        cov: Mat15::zeros(),
                    },
                    &u,
                    dt,
                    &zero,
                )
                .x,
                &nominal_next,
            ) / eps;
            // Φ e_j e_jᵀ Φᵀ = φ_j φ_jᵀ: compare φ_j φ_jᵀ with the finite difference.
            let outer = fd * fd.transpose();
            assert!(
                (phi_col_sq - outer).norm() < 1e-4 * (1.0 + outer.norm()),
                "column {j}"
            );
        }
    }

    #[test]
    fn pose_correction_pulls_towards_the_measurement_and_shrinks_covariance() {
        let q = UnitQuaternion::identity();
        let mut s = FilterState {
            x: Nominal::at_pose(Vector3::zeros(), q),
            cov: Mat15::identity() * 1e-2,
        };
        let meas_q = UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.05));
        let meas_p = Vector3::new(0.01, 0.0, 0.0);
        let before = s.cov;
        let r = correct_pose(&mut s, &meas_p, &meas_q, (1e-6, 1e-6), 1e9);
        assert!(matches!(r, Correction::Applied { .. }));
        assert!((s.x.pos_world_m - meas_p).norm() < 1e-5);
        assert!((s.x.world_from_body.inverse() * meas_q).angle() < 1e-5);
        assert!(s.cov[(IP, IP)] < before[(IP, IP)] && s.cov[(ITH, ITH)] < before[(ITH, ITH)]);
        // A far measurement is gated and changes nothing.
        let snapshot = s.x;
        let r = correct_pose(
            &mut s,
            &Vector3::new(1.0, 0.0, 0.0),
            &meas_q,
            (1e-6, 1e-6),
            22.5,
        );
        assert!(matches!(r, Correction::Gated { .. }));
        assert_eq!(s.x, snapshot);
    }

    #[test]
    fn quaternion_sign_does_not_change_the_attitude_innovation() {
        let q = UnitQuaternion::from_euler_angles(0.1, 0.2, 0.3);
        let mut a = FilterState {
            x: Nominal::at_pose(Vector3::zeros(), q),
            cov: Mat15::identity() * 1e-4,
        };
        let mut b = a;
        let meas = q * UnitQuaternion::from_scaled_axis(Vector3::new(0.001, 0.0, 0.0));
        let flipped = UnitQuaternion::new_unchecked(-meas.into_inner());
        correct_pose(&mut a, &Vector3::zeros(), &meas, (1e-6, 1e-6), 1e9);
        correct_pose(&mut b, &Vector3::zeros(), &flipped, (1e-6, 1e-6), 1e9);
        assert!((a.x.world_from_body.inverse() * b.x.world_from_body).angle() < 1e-12);
    }
}
