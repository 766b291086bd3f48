//! The 15-state error-state Kalman filter: nominal state, IMU integration, covariance
//! propagation over a chunk of IMU steps, mocap correction, and the IMU buffer of the
//! delayed horizon.
//!
//! - Error state `δx = [δp, δv, δθ, δb_g, δb_a]`, attitude error on the right (body
//!   frame): `R_true = R̂ Exp(δθ)`.
//! - IMU model: `ω_m = ω + b_g + n_g`, `a_m = Rᵀ(p̈ + g z_W) + b_a + n_a`.
//! - [`Transition`]: the error transition Φ of several IMU steps, kept as its eight
//!   non-trivial 3×3 blocks (as rows over the θ, b_g, b_a columns) and T; `Φ P Φᵀ`
//!   is then block-sparse: the 9 changed rows of `Φ P` and the upper triangle of the
//!   9×9 block (≈ 1.5 k multiply-adds instead of 2 × 15³).
//! - [`correct_pose`]: the update in square-root form, `W = L⁻¹ H P` with `S = L Lᵀ`
//!   (S read off P, 6×6 Cholesky by hand), `δx = Wᵀ L⁻¹ r`, `P ← P − Wᵀ W` on the
//!   block upper triangle, mirrored (exactly symmetric).
//! - Small rotations (`Exp` of an IMU step, `Log` of the innovation) by their series,
//!   with the trigonometric functions beyond.

use incline_runtime::model::GRAVITY_MPS2;
use nalgebra::{Matrix3, Quaternion, SMatrix, SVector, UnitQuaternion, Vector3};

pub(crate) type Mat15 = SMatrix<f64, 15, 15>;
#[cfg(test)]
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

/// Column `c` of a 15×15 column-major matrix (its row `c` when symmetric).
#[inline(always)]
fn col(m: &[f64; 225], c: usize) -> &[f64; 15] {
    m[15 * c..15 * c + 15].try_into().expect("15 entries")
}

/// `Log(q)` as a rotation vector (either sign of `q`): for small angles
/// `2 atan(|v|/|w|) v/|v|` by its series (truncation below 1e-17 relative while the
/// angle is under 0.02 rad), else nalgebra's.
#[inline(always)]
fn log_quat(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let (w, v) = (q.w, q.imag());
    let (w, v) = if w < 0.0 { (-w, -v) } else { (w, v) };
    let x2 = v.norm_squared() / (w * w);
    if x2 < 1e-4 {
        // 2 atan(x)/x · 1/|w| with x = |v|/|w|: 1 − x²/3 + x⁴/5 − x⁶/7.
        let f = 2.0 / w * (1.0 - x2 * (1.0 / 3.0 - x2 * (1.0 / 5.0 - x2 * (1.0 / 7.0))));
        v * f
    } else {
        q.scaled_axis()
    }
}

/// The rotation of `Exp(v)` with `|v|` small, as a quaternion: the half angle's sine
/// and cosine by their Taylor series (truncation below 1e-15 while `|v| < 0.1`), else
/// the trigonometric functions.
#[inline(always)]
fn exp_quat(v: &Vector3<f64>) -> UnitQuaternion<f64> {
    // h = |v| / 2, h² without the square root.
    let h2 = 0.25 * v.norm_squared();
    if h2 < 2.5e-3 {
        // cos h and sin(h)/h to the h⁶ terms; the first omitted term is h⁸/8!.
        let w = 1.0 - h2 * (0.5 - h2 * (1.0 / 24.0 - h2 * (1.0 / 720.0)));
        let s = 0.5 * (1.0 - h2 * (1.0 / 6.0 - h2 * (1.0 / 120.0 - h2 * (1.0 / 5040.0))));
        UnitQuaternion::new_unchecked(Quaternion::new(w, s * v.x, s * v.y, s * v.z))
    } else {
        UnitQuaternion::from_scaled_axis(*v)
    }
}

/// What one integration step needs for the error transition.
#[derive(Clone, Copy, Debug)]
struct StepTerms {
    /// Attitude at mid-interval.
    r_mid: Matrix3<f64>,
    /// Bias-corrected specific force, body.
    f_body: Vector3<f64>,
    /// Half the rotation of the step, `Exp(ω dt/2)`.
    half: UnitQuaternion<f64>,
}

/// Integrates the nominal state over `dt_s` with `u` held (mid-interval attitude for
/// the specific force: second order in the rotation).
fn integrate(x: &Nominal, u: &ImuInput, dt_s: f64) -> (Nominal, StepTerms) {
    let omega = u.gyro_body_radps - x.gyro_bias_radps;
    let f_body = u.accel_body_mps2 - x.accel_bias_mps2;
    let half = exp_quat(&(omega * (0.5 * dt_s)));
    let q_mid = x.world_from_body * half;
    let r_mid = q_mid.to_rotation_matrix().into_inner();
    let acc_world = r_mid * f_body - Vector3::z() * GRAVITY_MPS2;
    let next = Nominal {
        pos_world_m: x.pos_world_m + x.vel_world_mps * dt_s + acc_world * (0.5 * dt_s * dt_s),
        vel_world_mps: x.vel_world_mps + acc_world * dt_s,
        world_from_body: q_mid * half,
        gyro_bias_radps: x.gyro_bias_radps,
        accel_bias_mps2: x.accel_bias_mps2,
    };
    (
        next,
        StepTerms {
            r_mid,
            f_body,
            half,
        },
    )
}

/// The nominal state integrated over `dt_s` (the output predictor's step).
pub(crate) fn integrate_nominal(x: &Nominal, u: &ImuInput, dt_s: f64) -> Nominal {
    if dt_s <= 0.0 {
        return *x;
    }
    integrate(x, u, dt_s).0
}

/// A 3×3 block, row-major.
type M3 = [[f64; 3]; 3];

/// A 3×3 matrix's entries, row-major.
#[inline(always)]
fn rows3(m: &Matrix3<f64>) -> M3 {
    let mut out = [[0.0; 3]; 3];
    for (r, o) in out.iter_mut().enumerate() {
        for (c, oc) in o.iter_mut().enumerate() {
            *oc = m[(r, c)];
        }
    }
    out
}

/// `y += a x` over N entries.
#[inline(always)]
fn axpy<const N: usize>(y: &mut [f64; N], a: f64, x: &[f64; N]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += a * xi;
    }
}

/// `a · b` over 3 entries.
#[inline(always)]
fn dot3(a: &[f64], b: &[f64]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// `Σ aᵢ bᵢ` over the 6 or 9 entries of `a`, three at a time.
#[inline(always)]
fn dot<const N: usize>(a: &[f64; N], b: &[f64]) -> f64 {
    let mut s = dot3(&a[..3], &b[..3]) + dot3(&a[3..6], &b[3..6]);
    if N == 9 {
        s += dot3(&a[6..9], &b[6..9]);
    }
    s
}

/// Error transition Φ over a chunk of IMU steps (first order per step, exact
/// rotation block). Its block rows are
/// `p: [I, T I, Φ_pθ, Φ_pg, Φ_pa]`, `v: [0, I, Φ_vθ, Φ_vg, Φ_va]`,
/// `θ: [0, 0, Φ_θθ, Φ_θg, 0]`, and identity for both biases. The non-trivial blocks
/// are kept as contiguous rows over the columns θ, b_g, b_a (the error state's
/// indices 6..15), so that a step updates them row by row.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Transition {
    /// T: integrated time of the chunk, s.
    pub dt_s: f64,
    /// Rows of `[Φ_pθ, Φ_pg, Φ_pa]`.
    p: [[f64; 9]; 3],
    /// Rows of `[Φ_vθ, Φ_vg, Φ_va]`.
    v: [[f64; 9]; 3],
    /// Rows of `[Φ_θθ, Φ_θg]`.
    th: [[f64; 6]; 3],
}

impl Transition {
    pub fn identity() -> Self {
        let mut th = [[0.0; 6]; 3];
        for (i, row) in th.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        Self {
            dt_s: 0.0,
            p: [[0.0; 9]; 3],
            v: [[0.0; 9]; 3],
            th,
        }
    }

    /// Φ ← Φ_k Φ with one step's `Φ_k`: `Φ_pv = I dt`, `Φ_vθ = −R_mid [f]× dt`,
    /// `Φ_va = −R_mid dt`, `Φ_θθ = Exp(ω dt)ᵀ`, `Φ_θg = −I dt`.
    #[inline(never)]
    fn step(&mut self, t: &StepTerms, dt_s: f64) {
        // The p row takes the old v row.
        for (p, v) in self.p.iter_mut().zip(&self.v) {
            axpy(p, dt_s, v);
        }
        self.dt_s += dt_s;
        // The v row takes the old θ and b_a rows: −R [f]× dt (row by row) times the
        // θ row, and −R dt.
        let r = rows3(&t.r_mid);
        let f = &t.f_body;
        for (v, ri) in self.v.iter_mut().zip(&r) {
            let vt = [
                -dt_s * (ri[1] * f.z - ri[2] * f.y),
                -dt_s * (ri[2] * f.x - ri[0] * f.z),
                -dt_s * (ri[0] * f.y - ri[1] * f.x),
            ];
            let mut acc = [0.0; 6];
            for (a, th) in vt.iter().zip(&self.th) {
                axpy(&mut acc, *a, th);
            }
            for (vj, aj) in v.iter_mut().zip(&acc) {
                *vj += aj;
            }
            for k in 0..3 {
                v[6 + k] -= dt_s * ri[k];
            }
        }
        // The θ row takes the old θ and b_g rows: Exp(ω dt)ᵀ times the θ row.
        let dq = t.half * t.half;
        let rd_t = rows3(&dq.to_rotation_matrix().into_inner().transpose());
        let old = self.th;
        for (i, (th, d)) in self.th.iter_mut().zip(&rd_t).enumerate() {
            let mut acc = [0.0; 6];
            for (a, o) in d.iter().zip(&old) {
                axpy(&mut acc, *a, o);
            }
            acc[3 + i] -= dt_s;
            *th = acc;
        }
    }

    /// Φ as a dense matrix (the reference for the block-sparse product).
    #[cfg(test)]
    fn dense(&self) -> Mat15 {
        let mut phi = Mat15::identity();
        for i in 0..3 {
            phi[(IP + i, IV + i)] = self.dt_s;
            for j in 0..9 {
                phi[(IP + i, ITH + j)] = self.p[i][j];
                phi[(IV + i, ITH + j)] = self.v[i][j];
            }
            for j in 0..6 {
                phi[(ITH + i, ITH + j)] = self.th[i][j];
            }
        }
        phi
    }

    /// `P ← Φ P Φᵀ + Q(T)`, with the white noises integrated over the chunk
    /// (velocity noise also into the position block: `q T³/3`, `q T²/2`).
    ///
    /// Φ differs from I only in its p, v and θ rows, so `A = Φ P` differs from P only
    /// in those 9 rows (each a combination of ≤ 10 rows of P), and `A Φᵀ` from A only
    /// in those 9 columns: the bias blocks stay, the cross blocks are A's, and of the
    /// 9×9 block only the upper triangle is computed (`A_r · Φ_c`), then mirrored.
    #[inline(never)]
    pub fn propagate_cov(&self, cov: &mut Mat15, q: &ProcessNoise) {
        let p: &mut [f64; 225] = cov
            .as_mut_slice()
            .try_into()
            .expect("a 15×15 matrix has 225 entries");
        // A = Φ P, rows 0..9 (P symmetric: its contiguous columns are its rows).
        let mut a = [[0.0; 15]; 9];
        for i in 0..3 {
            let mut pr = *col(p, IP + i);
            axpy(&mut pr, self.dt_s, col(p, IV + i));
            let pi = &self.p[i];
            for k in 0..3 {
                axpy(&mut pr, pi[k], col(p, ITH + k));
                axpy(&mut pr, pi[3 + k], col(p, IBG + k));
                axpy(&mut pr, pi[6 + k], col(p, IBA + k));
            }
            a[IP + i] = pr;
        }
        for i in 0..3 {
            let mut vr = *col(p, IV + i);
            let vi = &self.v[i];
            for k in 0..3 {
                axpy(&mut vr, vi[k], col(p, ITH + k));
                axpy(&mut vr, vi[3 + k], col(p, IBG + k));
                axpy(&mut vr, vi[6 + k], col(p, IBA + k));
            }
            a[IV + i] = vr;
        }
        for i in 0..3 {
            let mut tr = [0.0; 15];
            let ti = &self.th[i];
            for k in 0..3 {
                axpy(&mut tr, ti[k], col(p, ITH + k));
                axpy(&mut tr, ti[3 + k], col(p, IBG + k));
            }
            a[ITH + i] = tr;
        }
        // Cross blocks (rows 0..9, bias columns): A's; mirrored.
        for (r, ar) in a.iter().enumerate() {
            for c in IBG..15 {
                p[15 * c + r] = ar[c];
                p[15 * r + c] = ar[c];
            }
        }
        // The 9×9 block: (A Φᵀ)[r][c] = A_r · Φ_c (Φ_c sparse), upper triangle,
        // mirrored.
        let mut put = |r: usize, c: usize, v: f64| {
            p[15 * c + r] = v;
            p[15 * r + c] = v;
        };
        for i in 0..3 {
            let c = IP + i;
            for (r, ar) in a.iter().enumerate().take(c + 1) {
                let v = ar[IP + i] + self.dt_s * ar[IV + i] + dot(&self.p[i], &ar[ITH..]);
                put(r, c, v);
            }
        }
        for i in 0..3 {
            let c = IV + i;
            for (r, ar) in a.iter().enumerate().take(c + 1) {
                put(r, c, ar[IV + i] + dot(&self.v[i], &ar[ITH..]));
            }
        }
        for i in 0..3 {
            let c = ITH + i;
            for (r, ar) in a.iter().enumerate().take(c + 1) {
                put(r, c, dot(&self.th[i], &ar[ITH..]));
            }
        }
        let t = self.dt_s;
        let at = |p: &mut [f64; 225], r: usize, c: usize, v: f64| p[15 * c + r] += v;
        for k in 0..3 {
            at(p, IP + k, IP + k, q.accel_psd * t * t * t / 3.0);
            let pv = q.accel_psd * t * t * 0.5;
            at(p, IP + k, IV + k, pv);
            at(p, IV + k, IP + k, pv);
            at(p, IV + k, IV + k, q.accel_psd * t);
            at(p, ITH + k, ITH + k, q.gyro_psd * t);
            at(p, IBG + k, IBG + k, q.gyro_walk_psd * t);
            at(p, IBA + k, IBA + k, q.accel_walk_psd * t);
        }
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

/// `col[..N] −= Σᵢ wᵢ[c] wᵢ[..N]` (a rank-6 downdate of the first N rows of a column).
#[inline(always)]
fn sub_outer<const N: usize>(col: &mut [f64], w: &[[f64; 15]; 6], c: usize) {
    let col: &mut [f64; N] = (&mut col[..N]).try_into().expect("N ≤ 15 entries");
    for row in w {
        let a = row[c];
        let x: &[f64; N] = row[..N].try_into().expect("N ≤ 15 entries");
        for (y, v) in col.iter_mut().zip(x) {
            *y -= a * v;
        }
    }
}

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
    let dth = log_quat(&(s.x.world_from_body.inverse() * world_from_body));
    let r = Vec6::new(dp.x, dp.y, dp.z, dth.x, dth.y, dth.z);

    // H P: the δp and δθ rows of P (= its columns); S = H P Hᵀ + R.
    let mut hp = [[0.0; 15]; 6];
    for (row, &c) in hp.iter_mut().zip(&MEAS_IDX) {
        row.copy_from_slice(s.cov.column(c).as_slice());
    }
    // S = L Lᵀ (lower triangle of S read from H P; not positive definite: singular).
    let mut l = [[0.0; 6]; 6];
    for j in 0..6 {
        let var = if j < 3 { meas_var.0 } else { meas_var.1 };
        let lj = l[j];
        let d = hp[j][MEAS_IDX[j]] + var - lj[..j].iter().map(|v| v * v).sum::<f64>();
        // Not positive (or NaN): singular.
        if d.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            return Correction::Singular;
        }
        let ljj = d.sqrt();
        l[j][j] = ljj;
        let inv = 1.0 / ljj;
        for i in j + 1..6 {
            let li = &l[i];
            let dot: f64 = li[..j].iter().zip(&lj[..j]).map(|(a, b)| a * b).sum();
            l[i][j] = (hp[i][MEAS_IDX[j]] - dot) * inv;
        }
    }
    // Forward substitution: W = L⁻¹ H P (rows), y = L⁻¹ r.
    let mut w = hp;
    let mut y = [0.0; 6];
    for i in 0..6 {
        let mut yi = r[i];
        for k in 0..i {
            let (done, rest) = w.split_at_mut(i);
            axpy(&mut rest[0], -l[i][k], &done[k]);
            yi -= l[i][k] * y[k];
        }
        let inv = 1.0 / l[i][i];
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
        axpy(&mut dx_arr, *yi, row);
    }
    let dx = SVector::<f64, 15>::from(dx_arr);
    let p: &mut [f64; 225] = s
        .cov
        .as_mut_slice()
        .try_into()
        .expect("a 15×15 matrix has 225 entries");
    // Block upper triangle: column c of block b = c/3 down to the end of that block
    // (rows 0..3(b+1), fixed lengths); the rest mirrored. Entries (r, c) and (c, r)
    // computed both subtract the same products in the same order: exactly symmetric.
    for c in 0..15 {
        let col = &mut p[15 * c..15 * c + 15];
        match c / 3 {
            0 => sub_outer::<3>(col, &w, c),
            1 => sub_outer::<6>(col, &w, c),
            2 => sub_outer::<9>(col, &w, c),
            3 => sub_outer::<12>(col, &w, c),
            _ => sub_outer::<15>(col, &w, c),
        }
    }
    for c in 0..12 {
        for r in 3 * (c / 3 + 1)..15 {
            p[15 * c + r] = p[15 * r + c];
        }
    }

    let x = &mut s.x;
    x.pos_world_m += dx.fixed_rows::<3>(IP);
    x.vel_world_mps += dx.fixed_rows::<3>(IV);
    x.world_from_body *= exp_quat(&dx.fixed_rows::<3>(ITH).into_owned());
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

/// A ring entry's integration by the output predictor right after a correction: the
/// nominal state after its step (from the previous entry's, the first from the
/// delayed state) and its step terms.
#[derive(Clone, Copy, Debug)]
struct Chained {
    after: Nominal,
    terms: StepTerms,
}

/// Fixed-capacity ring of IMU steps, oldest first (inline, no allocation).
///
/// The first `chained` entries carry the integration [`Delayed::predict_to_newest`]
/// did from the delayed state; the horizon's next advance reuses it for whole steps
/// (the same arithmetic on the same inputs) instead of repeating it.
#[derive(Clone, Debug)]
pub(crate) struct ImuRing {
    steps: [ImuStep; HISTORY_CAPACITY],
    chain: [Option<Chained>; HISTORY_CAPACITY],
    head: usize,
    len: usize,
    chained: usize,
}

impl ImuRing {
    pub fn new() -> Self {
        Self {
            steps: [ImuStep::default(); HISTORY_CAPACITY],
            chain: [None; HISTORY_CAPACITY],
            head: 0,
            len: 0,
            chained: 0,
        }
    }
    pub fn clear(&mut self) {
        self.head = 0;
        self.len = 0;
        self.chained = 0;
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_full(&self) -> bool {
        self.len == HISTORY_CAPACITY
    }
    fn slot(&self, i: usize) -> usize {
        (self.head + i) % HISTORY_CAPACITY
    }
    /// The i-th step, 0 = oldest.
    pub fn get(&self, i: usize) -> &ImuStep {
        &self.steps[self.slot(i)]
    }
    /// The i-th step's integration from the delayed state, if kept.
    fn chained(&self, i: usize) -> Option<&Chained> {
        if i < self.chained {
            self.chain[self.slot(i)].as_ref()
        } else {
            None
        }
    }
    /// Appends a step; the oldest is overwritten when full (callers advance first;
    /// the kept integrations then no longer start at the delayed state).
    pub fn push(&mut self, step: ImuStep) {
        if self.is_full() {
            self.pop_front();
            self.chained = 0;
        }
        let slot = self.slot(self.len);
        self.steps[slot] = step;
        self.chain[slot] = None;
        self.len += 1;
    }
    pub fn pop_front(&mut self) {
        if self.len > 0 {
            self.head = (self.head + 1) % HISTORY_CAPACITY;
            self.len -= 1;
            self.chained = self.chained.saturating_sub(1);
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
    /// over the chunk, and drops the steps wholly behind the new horizon. Whole steps
    /// reuse the ring's kept integrations; a horizon left inside a step drops them.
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
                let (next, terms) = match ring.chained(i) {
                    Some(c) if hi == st.time_ns => (c.after, c.terms),
                    _ => integrate(&x, &st.imu, dt_s),
                };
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
        if ring.len() > 0 && ring.get(0).start_ns < self.time_ns {
            // The first step straddles the new horizon: its rest starts elsewhere.
            ring.chained = 0;
        }
    }

    /// The output predictor's state at the newest buffered step: the delayed nominal
    /// state integrated forward through the buffer (nominal only, no covariance); the
    /// ring keeps the integrations.
    pub fn predict_to_newest(&self, ring: &mut ImuRing) -> Nominal {
        let mut x = self.state.x;
        ring.chained = ring.len();
        for i in 0..ring.len() {
            let st = *ring.get(i);
            let lo = st.start_ns.max(self.time_ns);
            let slot = ring.slot(i);
            if st.time_ns > lo {
                let (after, terms) = integrate(&x, &st.imu, (st.time_ns - lo) as f64 * 1e-9);
                x = after;
                ring.chain[slot] = Some(Chained { after, terms });
            } else {
                ring.chain[slot] = None;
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
        let out = d.predict_to_newest(&mut ring);
        assert!((out.pos_world_m - ahead.pos_world_m).norm() < 1e-15);
        assert!((out.world_from_body.inverse() * ahead.world_from_body).angle() < 1e-15);
        // Advancing over the kept integrations equals integrating afresh, bit for bit.
        assert_eq!(ring.chained, 2);
        assert!(ring.chained(0).is_some() && ring.chained(1).is_some());
        let (mut fresh, mut fresh_ring) = (d, ring.clone());
        fresh_ring.chained = 0;
        d.advance(&mut ring, 10_000_000, &noise());
        fresh.advance(&mut fresh_ring, 10_000_000, &noise());
        assert_eq!(d.state.x, fresh.state.x);
        assert_eq!(d.state.x, out);
        assert_eq!(d.state.cov, fresh.state.cov);
        assert_eq!(ring.len(), 0);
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

    #[test]
    fn block_sparse_covariance_propagation_matches_the_dense_product() {
        let q = noise();
        let base = moving_state();
        let mut tr = Transition::identity();
        let mut x = base.x;
        for k in 1..=5u64 {
            let (next, terms) = integrate(&x, &imu_k(k), 2e-3);
            tr.step(&terms, 2e-3);
            x = next;
        }
        let phi = tr.dense();
        let mut reference = phi * base.cov * phi.transpose();
        let t = tr.dt_s;
        for k in 0..3 {
            reference[(IP + k, IP + k)] += q.accel_psd * t * t * t / 3.0;
            reference[(IP + k, IV + k)] += q.accel_psd * t * t * 0.5;
            reference[(IV + k, IP + k)] += q.accel_psd * t * t * 0.5;
            reference[(IV + k, IV + k)] += q.accel_psd * t;
            reference[(ITH + k, ITH + k)] += q.gyro_psd * t;
            reference[(IBG + k, IBG + k)] += q.gyro_walk_psd * t;
            reference[(IBA + k, IBA + k)] += q.accel_walk_psd * t;
        }
        let mut cov = base.cov;
        tr.propagate_cov(&mut cov, &q);
        let rel = (cov - reference).norm() / reference.norm();
        assert!(rel < 1e-14, "relative difference {rel}");
        assert_eq!(cov, cov.transpose(), "exactly symmetric");
    }

    #[test]
    fn series_rotation_matches_the_trigonometric_one() {
        for (k, angle) in [0.0, 1e-8, 1e-4, 2e-3, 0.05, 0.0999, 0.1001, 0.5, 3.0]
            .into_iter()
            .enumerate()
        {
            let axis = Vector3::new(0.3, -0.5 + 0.1 * k as f64, 0.8).normalize();
            let v = axis * angle;
            let a = exp_quat(&v);
            let b = UnitQuaternion::from_scaled_axis(v);
            let d = (a.into_inner() - b.into_inner()).norm();
            // Round-off at IMU-step angles; the series' truncation (h⁸/8!) near the
            // switch to the trigonometric functions at 0.1 rad.
            let bound = if angle <= 2e-3 { 2e-16 } else { 1e-15 };
            assert!(d < bound, "angle {angle}: quaternion difference {d}");
        }
    }

    #[test]
    fn series_log_recovers_the_rotation_vector_for_either_sign() {
        for angle in [0.0, 1e-9, 1e-5, 1e-3, 0.0199, 0.0201, 0.3, 2.5] {
            let axis = Vector3::new(-0.2, 0.9, 0.4).normalize();
            let q = UnitQuaternion::from_scaled_axis(axis * angle);
            let flipped = UnitQuaternion::new_unchecked(-q.into_inner());
            for qq in [q, flipped] {
                let d = (log_quat(&qq) - axis * angle).norm();
                // Series below 0.02 rad, nalgebra above; both to round-off.
                assert!(d < 1e-15 * (1.0 + angle), "angle {angle}: difference {d}");
            }
        }
    }
}
