//! The 15-state error-state Kalman filter: nominal state, IMU integration, covariance
//! propagation over a chunk of IMU steps, mocap correction, and the IMU buffer of the
//! delayed horizon.
//!
//! - Error state `δx = [δp, δv, δθ, δb_g, δb_a]`, attitude error on the right (body
//!   frame): `R_true = R̂ Exp(δθ)`.
//! - IMU model: `ω_m = ω + b_g + n_g`, `a_m = Rᵀ(p̈ + g z_W) + b_a + n_a`.
//! - [`Transition`]: the error transition Φ of several IMU steps, kept as its nine
//!   non-trivial 3×3 blocks; `Φ P Φᵀ` is then block-sparse (≈ 2 k multiply-adds
//!   instead of 2 × 15³).
//! - [`correct_pose`]: the update in square-root form, `W = L⁻¹ H P` with `S = L Lᵀ`,
//!   `δx = Wᵀ L⁻¹ r`, `P ← P − Wᵀ W` (symmetric by construction).

use incline_runtime::model::GRAVITY_MPS2;
use nalgebra::{Matrix3, SMatrix, SVector, UnitQuaternion, Vector3};

pub(crate) type Mat15 = SMatrix<f64, 15, 15>;
type Mat6 = SMatrix<f64, 6, 6>;
type Vec6 = SVector<f64, 6>;

/// Error-state indices.
pub(crate) const IP: usize = 0;
pub(crate) const IV: usize = 3;
pub(crate) const ITH: usize = 6;
pub(crate) const IBG: usize = 9;
pub(crate) const IBA: usize = 12;

/// IMU samples buffered behind the newest one for delayed measurements (128 ms at
/// 500 Hz): mocap frames captured before the oldest are dropped as too old.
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

/// A 15×15 matrix as 15 contiguous rows.
type Rows15 = [[f64; 15]; 15];

/// `y += a x` over 15 entries.
#[inline(always)]
fn axpy15(y: &mut [f64; 15], a: f64, x: &[f64; 15]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += a * xi;
    }
}

/// The rows of a symmetric matrix (its columns, which are contiguous).
fn rows_of_symmetric(m: &Mat15) -> Rows15 {
    let mut rows = [[0.0; 15]; 15];
    for (c, row) in rows.iter_mut().enumerate() {
        row.copy_from_slice(m.column(c).as_slice());
    }
    rows
}

fn transpose(m: &Rows15) -> Rows15 {
    let mut t = [[0.0; 15]; 15];
    for (r, row) in m.iter().enumerate() {
        for (c, v) in row.iter().enumerate() {
            t[c][r] = *v;
        }
    }
    t
}

/// What one integration step needs for the error transition.
struct StepTerms {
    /// Attitude at mid-interval.
    r_mid: Matrix3<f64>,
    /// Bias-corrected specific force, body.
    f_body: Vector3<f64>,
    /// Rotation of the step, `Exp(ω dt)`.
    dq: UnitQuaternion<f64>,
}

/// Integrates the nominal state over `dt_s` with `u` held (mid-interval attitude for
/// the specific force: second order in the rotation).
fn integrate(x: &Nominal, u: &ImuInput, dt_s: f64) -> (Nominal, StepTerms) {
    let omega = u.gyro_body_radps - x.gyro_bias_radps;
    let f_body = u.accel_body_mps2 - x.accel_bias_mps2;
    let half = UnitQuaternion::from_scaled_axis(omega * (0.5 * dt_s));
    let dq = half * half;
    let r_mid = (x.world_from_body * half).to_rotation_matrix().into_inner();
    let acc_world = r_mid * f_body - Vector3::z() * GRAVITY_MPS2;
    let next = Nominal {
        pos_world_m: x.pos_world_m + x.vel_world_mps * dt_s + acc_world * (0.5 * dt_s * dt_s),
        vel_world_mps: x.vel_world_mps + acc_world * dt_s,
        world_from_body: x.world_from_body * dq,
        gyro_bias_radps: x.gyro_bias_radps,
        accel_bias_mps2: x.accel_bias_mps2,
    };
    (next, StepTerms { r_mid, f_body, dq })
}

/// The nominal state integrated over `dt_s` (the output predictor's step).
pub(crate) fn integrate_nominal(x: &Nominal, u: &ImuInput, dt_s: f64) -> Nominal {
    if dt_s <= 0.0 {
        return *x;
    }
    integrate(x, u, dt_s).0
}

/// Error transition Φ over a chunk of IMU steps (first order per step, exact
/// rotation block). Its block rows are
/// `p: [I, T I, Φ_pθ, Φ_pg, Φ_pa]`, `v: [0, I, Φ_vθ, Φ_vg, Φ_va]`,
/// `θ: [0, 0, Φ_θθ, Φ_θg, 0]`, and identity for both biases.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Transition {
    /// T: integrated time of the chunk, s.
    pub dt_s: f64,
    p_th: Matrix3<f64>,
    p_bg: Matrix3<f64>,
    p_ba: Matrix3<f64>,
    v_th: Matrix3<f64>,
    v_bg: Matrix3<f64>,
    v_ba: Matrix3<f64>,
    th_th: Matrix3<f64>,
    th_bg: Matrix3<f64>,
}

impl Transition {
    pub fn identity() -> Self {
        let z = Matrix3::zeros();
        Self {
            dt_s: 0.0,
            p_th: z,
            p_bg: z,
            p_ba: z,
            v_th: z,
            v_bg: z,
            v_ba: z,
            th_th: Matrix3::identity(),
            th_bg: z,
        }
    }

    /// Φ ← Φ_k Φ with one step's `Φ_k`: `Φ_pv = I dt`, `Φ_vθ = −R_mid [f]× dt`,
    /// `Φ_va = −R_mid dt`, `Φ_θθ = Exp(ω dt)ᵀ`, `Φ_θg = −I dt`.
    fn step(&mut self, t: &StepTerms, dt_s: f64) {
        // The p row takes the old v row.
        self.p_th += self.v_th * dt_s;
        self.p_bg += self.v_bg * dt_s;
        self.p_ba += self.v_ba * dt_s;
        self.dt_s += dt_s;
        // The v row takes the old θ and b_a rows.
        let v_theta = -(t.r_mid * t.f_body.cross_matrix()) * dt_s;
        self.v_th += v_theta * self.th_th;
        self.v_bg += v_theta * self.th_bg;
        self.v_ba -= t.r_mid * dt_s;
        // The θ row takes the old θ and b_g rows.
        let rd_t = t.dq.to_rotation_matrix().into_inner().transpose();
        self.th_th = rd_t * self.th_th;
        self.th_bg = rd_t * self.th_bg;
        for k in 0..3 {
            self.th_bg[(k, k)] -= dt_s;
        }
    }

    /// Rows of Φ X from the rows of X, touching only the non-trivial blocks (each
    /// output row is a combination of ≤ 10 input rows of 15).
    fn left_mul_rows(&self, x: &Rows15) -> Rows15 {
        let mut out = *x;
        for i in 0..3 {
            let (mut p, mut v, mut th) = (x[IP + i], x[IV + i], [0.0; 15]);
            axpy15(&mut p, self.dt_s, &x[IV + i]);
            for k in 0..3 {
                let (r_th, r_bg, r_ba) = (&x[ITH + k], &x[IBG + k], &x[IBA + k]);
                axpy15(&mut p, self.p_th[(i, k)], r_th);
                axpy15(&mut p, self.p_bg[(i, k)], r_bg);
                axpy15(&mut p, self.p_ba[(i, k)], r_ba);
                axpy15(&mut v, self.v_th[(i, k)], r_th);
                axpy15(&mut v, self.v_bg[(i, k)], r_bg);
                axpy15(&mut v, self.v_ba[(i, k)], r_ba);
                axpy15(&mut th, self.th_th[(i, k)], r_th);
                axpy15(&mut th, self.th_bg[(i, k)], r_bg);
            }
            out[IP + i] = p;
            out[IV + i] = v;
            out[ITH + i] = th;
        }
        out
    }

    /// `P ← Φ P Φᵀ + Q(T)`, with the white noises integrated over the chunk
    /// (velocity noise also into the position block: `q T³/3`, `q T²/2`).
    pub fn propagate_cov(&self, cov: &mut Mat15, q: &ProcessNoise) {
        // P is symmetric: its columns (contiguous) are its rows.
        let phi_p = self.left_mul_rows(&rows_of_symmetric(cov));
        // Φ (Φ P)ᵀ = Φ P Φᵀ; symmetrized on the way back.
        let out = self.left_mul_rows(&transpose(&phi_p));
        let mut next = Mat15::zeros();
        for r in 0..15 {
            for c in 0..15 {
                next[(r, c)] = 0.5 * (out[r][c] + out[c][r]);
            }
        }
        let t = self.dt_s;
        for k in 0..3 {
            next[(IP + k, IP + k)] += q.accel_psd * t * t * t / 3.0;
            let pv = q.accel_psd * t * t * 0.5;
            next[(IP + k, IV + k)] += pv;
            next[(IV + k, IP + k)] += pv;
            next[(IV + k, IV + k)] += q.accel_psd * t;
            next[(ITH + k, ITH + k)] += q.gyro_psd * t;
            next[(IBG + k, IBG + k)] += q.gyro_walk_psd * t;
            next[(IBA + k, IBA + k)] += q.accel_walk_psd * t;
        }
        *cov = next;
    }
}

/// Propagates `s` over `dt_s` with the IMU sample `u` (held over the interval): one
/// step of [`Transition`].
#[cfg(test)]
pub(crate) fn propagate(s: &FilterState, u: &ImuInput, dt_s: f64, q: &ProcessNoise) -> FilterState {
    if dt_s <= 0.0 {
        return *s;
    }
    let (x, terms) = integrate(&s.x, u, dt_s);
    let mut tr = Transition::identity();
    tr.step(&terms, dt_s);
    let mut cov = s.cov;
    tr.propagate_cov(&mut cov, q);
    FilterState { x, cov }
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

    // H P: the δp and δθ rows of P (= its columns); S = H P Hᵀ + R.
    let mut hp = [[0.0; 15]; 6];
    for (row, &c) in hp.iter_mut().zip(&MEAS_IDX) {
        row.copy_from_slice(s.cov.column(c).as_slice());
    }
    let mut innov_cov = Mat6::zeros();
    for (i, row) in hp.iter().enumerate() {
        for (j, &c) in MEAS_IDX.iter().enumerate() {
            innov_cov[(i, j)] = row[c];
        }
    }
    for k in 0..3 {
        innov_cov[(k, k)] += meas_var.0;
        innov_cov[(3 + k, 3 + k)] += meas_var.1;
    }
    let Some(chol) = innov_cov.cholesky() else {
        return Correction::Singular;
    };
    let l = chol.l();
    // Forward substitution: W = L⁻¹ H P (rows), y = L⁻¹ r.
    let mut w = hp;
    let mut y = [0.0; 6];
    for i in 0..6 {
        let mut yi = r[i];
        for k in 0..i {
            let (done, rest) = w.split_at_mut(i);
            axpy15(&mut rest[0], -l[(i, k)], &done[k]);
            yi -= l[(i, k)] * y[k];
        }
        let inv = 1.0 / l[(i, i)];
        w[i].iter_mut().for_each(|v| *v *= inv);
        y[i] = yi * inv;
    }
    let chi2: f64 = y.iter().map(|v| v * v).sum();
    if !(chi2.is_finite() && chi2 <= gate_chi2) {
        return Correction::Gated { chi2 };
    }
    // δx = Wᵀ y; P ← P − Wᵀ W (column by column; exactly symmetric).
    let mut dx_arr = [0.0; 15];
    for (row, yi) in w.iter().zip(&y) {
        axpy15(&mut dx_arr, *yi, row);
    }
    let dx = SVector::<f64, 15>::from(dx_arr);
    for c in 0..15 {
        let mut col = [0.0; 15];
        for row in &w {
            axpy15(&mut col, row[c], row);
        }
        for (p, d) in s.cov.column_mut(c).iter_mut().zip(&col) {
            *p -= d;
        }
    }

    let x = &mut s.x;
    x.pos_world_m += dx.fixed_rows::<3>(IP);
    x.vel_world_mps += dx.fixed_rows::<3>(IV);
    x.world_from_body *= UnitQuaternion::from_scaled_axis(dx.fixed_rows::<3>(ITH).into_owned());
    x.gyro_bias_radps += dx.fixed_rows::<3>(IBG);
    x.accel_bias_mps2 += dx.fixed_rows::<3>(IBA);
    Correction::Applied { chi2 }
}

/// One buffered IMU sample: it covers `(start_ns, time_ns]` (the start is the
/// previous sample's time, or later when a gap was clamped).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct ImuStep {
    pub start_ns: u64,
    pub time_ns: u64,
    pub imu: ImuInput,
}

/// Fixed-capacity ring of IMU steps, oldest first (inline, no allocation).
#[derive(Clone, Debug)]
pub(crate) struct ImuRing {
    steps: [ImuStep; HISTORY_CAPACITY],
    head: usize,
    len: usize,
}

impl ImuRing {
    pub fn new() -> Self {
        Self {
            steps: [ImuStep::default(); HISTORY_CAPACITY],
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
    pub fn is_full(&self) -> bool {
        self.len == HISTORY_CAPACITY
    }
    /// The i-th step, 0 = oldest.
    pub fn get(&self, i: usize) -> &ImuStep {
        &self.steps[(self.head + i) % HISTORY_CAPACITY]
    }
    /// Appends a step; the oldest is overwritten when full (callers advance first).
    pub fn push(&mut self, step: ImuStep) {
        if self.is_full() {
            self.pop_front();
        }
        self.steps[(self.head + self.len) % HISTORY_CAPACITY] = step;
        self.len += 1;
    }
    pub fn pop_front(&mut self) {
        if self.len > 0 {
            self.head = (self.head + 1) % HISTORY_CAPACITY;
            self.len -= 1;
        }
    }
}

/// The filter on the delayed horizon: its state at `time_ns`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Delayed {
    pub state: FilterState,
    pub time_ns: u64,
}

impl Delayed {
    /// Integrates the nominal state through the buffered steps from `time_ns` to
    /// `target_ns` (no later than the newest step), propagates the covariance once
    /// over the chunk, and drops the steps wholly behind the new horizon.
    pub fn advance(&mut self, ring: &mut ImuRing, target_ns: u64, q: &ProcessNoise) {
        if target_ns <= self.time_ns {
            return;
        }
        let mut tr = Transition::identity();
        let mut x = self.state.x;
        for i in 0..ring.len() {
            let st = ring.get(i);
            let lo = st.start_ns.max(self.time_ns);
            let hi = st.time_ns.min(target_ns);
            if hi > lo {
                let dt_s = (hi - lo) as f64 * 1e-9;
                let (next, terms) = integrate(&x, &st.imu, dt_s);
                tr.step(&terms, dt_s);
                x = next;
            }
            if st.time_ns >= target_ns {
                break;
            }
        }
        self.state.x = x;
        if tr.dt_s > 0.0 {
            tr.propagate_cov(&mut self.state.cov, q);
        }
        self.time_ns = target_ns;
        while ring.len() > 0 && ring.get(0).time_ns <= self.time_ns {
            ring.pop_front();
        }
    }

    /// The output predictor's state at the newest buffered step: the delayed nominal
    /// state integrated forward through the buffer (nominal only, no covariance).
    pub fn predict_to_newest(&self, ring: &ImuRing) -> Nominal {
        let mut x = self.state.x;
        for i in 0..ring.len() {
            let st = ring.get(i);
            let lo = st.start_ns.max(self.time_ns);
            if st.time_ns > lo {
                x = integrate_nominal(&x, &st.imu, (st.time_ns - lo) as f64 * 1e-9);
            }
        }
        x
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

    fn moving_state() -> FilterState {
        let mut cov = Mat15::identity() * 1e-4;
        for r in 0..15 {
            for c in 0..15 {
                if r != c {
                    cov[(r, c)] = 1e-6 * ((r * 7 + c * 7) % 5) as f64;
                }
            }
        }
        FilterState {
            x: Nominal {
                pos_world_m: Vector3::new(0.1, 0.2, 0.3),
                vel_world_mps: Vector3::new(0.5, -0.4, 0.2),
                world_from_body: UnitQuaternion::from_euler_angles(0.3, -0.2, 0.5),
                gyro_bias_radps: Vector3::new(0.01, -0.02, 0.03),
                accel_bias_mps2: Vector3::new(0.1, 0.05, -0.1),
            },
            cov,
        }
    }

    fn imu_k(k: u64) -> ImuInput {
        let a = k as f64;
        ImuInput {
            gyro_body_radps: Vector3::new(1.0 + 0.1 * a, -0.5, 0.3 * a.cos()),
            accel_body_mps2: Vector3::new(0.5, 1.0 - 0.2 * a, -9.0),
        }
    }

    #[test]
    fn one_chunk_advance_equals_step_by_step_propagation_without_noise() {
        let zero = ProcessNoise {
            gyro_psd: 0.0,
            accel_psd: 0.0,
            gyro_walk_psd: 0.0,
            accel_walk_psd: 0.0,
        };
        let base = moving_state();
        let mut ring = ImuRing::new();
        let mut stepwise = base;
        for k in 1..=5u64 {
            ring.push(ImuStep {
                start_ns: (k - 1) * 2_000_000,
                time_ns: k * 2_000_000,
                imu: imu_k(k),
            });
        }
        // Stop inside the 4th sample's interval (a capture instant).
        let target = 7_300_000;
        for k in 1..=4u64 {
            let dt = if k == 4 { 1.3e-3 } else { 2e-3 };
            stepwise = propagate(&stepwise, &imu_k(k), dt, &zero);
        }
        let mut d = Delayed {
            state: base,
            time_ns: 0,
        };
        d.advance(&mut ring, target, &zero);
        assert_eq!(d.time_ns, target);
        assert_eq!(ring.len(), 2, "samples 4 (partly) and 5 remain");
        assert!((d.state.x.pos_world_m - stepwise.x.pos_world_m).norm() < 1e-15);
        let rel = (d.state.cov - stepwise.cov).norm() / stepwise.cov.norm();
        assert!(rel < 1e-12, "relative covariance difference {rel}");
        // The output predictor reaches the newest sample from the horizon.
        let mut ahead = stepwise.x;
        ahead = integrate_nominal(&ahead, &imu_k(4), 0.7e-3);
        ahead = integrate_nominal(&ahead, &imu_k(5), 2e-3);
        let out = d.predict_to_newest(&ring);
        assert!((out.pos_world_m - ahead.pos_world_m).norm() < 1e-15);
        assert!((out.world_from_body.inverse() * ahead.world_from_body).angle() < 1e-15);
    }

    #[test]
    fn square_root_update_matches_the_joseph_form() {
        let mut s = moving_state();
        let before = s;
        let meas_p = s.x.pos_world_m + Vector3::new(2e-3, -1e-3, 5e-4);
        let meas_q =
            s.x.world_from_body * UnitQuaternion::from_scaled_axis(Vector3::new(0.01, 0.0, -0.02));
        let var = (2.5e-7, 3e-6);
        assert!(matches!(
            correct_pose(&mut s, &meas_p, &meas_q, var, 1e9),
            Correction::Applied { .. }
        ));
        // Reference: K = P Hᵀ S⁻¹ and P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ, dense.
        let mut h = SMatrix::<f64, 6, 15>::zeros();
        for (i, &c) in MEAS_IDX.iter().enumerate() {
            h[(i, c)] = 1.0;
        }
        let mut r_mat = Mat6::zeros();
        for k in 0..3 {
            r_mat[(k, k)] = var.0;
            r_mat[(3 + k, 3 + k)] = var.1;
        }
        let p = before.cov;
        let s_mat = h * p * h.transpose() + r_mat;
        let k = p * h.transpose() * s_mat.try_inverse().unwrap();
        let i_kh = Mat15::identity() - k * h;
        let joseph = i_kh * p * i_kh.transpose() + k * r_mat * k.transpose();
        let rel = (s.cov - joseph).norm() / joseph.norm();
        assert!(rel < 1e-9, "relative covariance difference {rel}");
        let dp = meas_p - before.x.pos_world_m;
        let dth = (before.x.world_from_body.inverse() * meas_q).scaled_axis();
        let innov = Vec6::new(dp.x, dp.y, dp.z, dth.x, dth.y, dth.z);
        let dx = k * innov;
        assert!(
            (s.x.vel_world_mps - before.x.vel_world_mps - dx.fixed_rows::<3>(IV)).norm() < 1e-12
        );
        assert!(
            (s.x.accel_bias_mps2 - before.x.accel_bias_mps2 - dx.fixed_rows::<3>(IBA)).norm()
                < 1e-12
        );
    }
}
