//! [`Estimator`]: the message-level front end of the filter. It validates inputs,
//! keeps the latency-compensation history, runs the ESKF or the differentiation
//! comparison mode, and derives the tether outputs.

use crate::eskf::{
    correct_pose, integrate_nominal, Correction, Delayed, FilterState, ImuInput, ImuRing, ImuStep,
    Mat15, Nominal, ProcessNoise, IBA, IBG, IP, ITH, IV,
};
use crate::params::{EstimatorMode, EstimatorParams, ParamsError, TetherModel};
use crate::tether::{link_state, LinkState, TautDetector};
use incline_runtime::msg::{Header, ImuSample, MocapPose, StateEstimate};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

/// Input and correction statistics since construction.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EstimatorCounters {
    /// IMU samples accepted.
    pub imu_samples: u64,
    /// Mocap frames applied as corrections (or, in differentiation mode, used).
    pub mocap_applied: u64,
    /// Inputs with a NaN/infinite field, or a quaternion far from unit norm; dropped.
    pub rejected_nonfinite: u64,
    /// Finite inputs outside the sensor's range (gyro, accelerometer, mocap volume,
    /// rotor speed); dropped.
    pub rejected_out_of_range: u64,
    /// Inputs whose sample time is not after the previous one of the same kind
    /// (includes IMU samples older than the initializing mocap frame); dropped.
    pub rejected_out_of_order: u64,
    /// Mocap frames rejected by the chi-square innovation gate.
    pub gated_outliers: u64,
    /// Mocap frames older than the whole history (latency above ~128 ms); dropped.
    pub too_old: u64,
    /// Re-initializations from the mocap after `max_consecutive_gated` gated frames.
    pub resets: u64,
    /// IMU gaps longer than `max_imu_dt_s`, integrated as `max_imu_dt_s`.
    pub imu_gaps_clamped: u64,
}

/// A validated mocap pose.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Pose {
    time_ns: u64,
    pos_world_m: Vector3<f64>,
    world_from_body: UnitQuaternion<f64>,
}

/// State of the differentiation comparison mode.
#[derive(Clone, Copy, Debug)]
struct DiffState {
    x: Nominal,
    last_pose: Option<Pose>,
    have_velocity: bool,
    vel_var: f64,
}

/// The state estimator (see the crate documentation for the data flow).
#[derive(Clone, Debug)]
pub struct Estimator {
    params: EstimatorParams,
    tether: TetherModel,
    noise: ProcessNoise,
    meas_var: (f64, f64),
    init_cov: Mat15,
    /// The filter on the delayed horizon (nominal state and covariance).
    delayed: Delayed,
    /// IMU samples after the delayed horizon, up to the newest.
    ring: ImuRing,
    /// Output predictor: the nominal state at `output_time_ns` (the newest IMU sample).
    output: Nominal,
    output_time_ns: u64,
    initialized: bool,
    pending: Option<Pose>,
    diff: DiffState,
    last_imu: Option<(u64, ImuInput)>,
    last_mocap_ns: Option<u64>,
    last_correction_ns: Option<u64>,
    consecutive_gated: u32,
    speed_cmd_radps: [f64; 4],
    speed_radps: [f64; 4],
    have_speeds: bool,
    tension_n: f64,
    /// Low-passed force the tension does not explain (perpendicular to the link), N.
    residual_n: f64,
    /// Link state of the output predictor's state (refreshed when it changes).
    link: Option<LinkState>,
    taut: TautDetector,
    counters: EstimatorCounters,
}

/// IMU steps the delayed horizon moves up by when the buffer is full (no mocap for
/// [`crate::HISTORY_CAPACITY`] samples).
const ADVANCE_ON_FULL: usize = 16;

fn finite3(v: &[f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

fn within(v: &[f64], limit: f64) -> bool {
    v.iter().all(|x| x.abs() <= limit)
}

impl Estimator {
    /// A new, uninitialized estimator.
    ///
    /// # Panics
    /// If the parameters or the tether model are invalid; use [`Estimator::try_new`]
    /// to get the error instead.
    pub fn new(params: &EstimatorParams, tether: TetherModel) -> Self {
        match Self::try_new(params, tether) {
            Ok(e) => e,
            Err(e) => panic!("{e}"),
        }
    }

    /// A new estimator, or the first invalid parameter.
    pub fn try_new(params: &EstimatorParams, tether: TetherModel) -> Result<Self, ParamsError> {
        params.validate()?;
        tether.validate()?;
        let p = params;
        let noise = ProcessNoise {
            gyro_psd: p.gyro_noise_density_radps_rthz.powi(2),
            accel_psd: p.accel_noise_density_mps2_rthz.powi(2),
            gyro_walk_psd: p.gyro_bias_walk_radps2_rthz.powi(2),
            accel_walk_psd: p.accel_bias_walk_mps3_rthz.powi(2),
        };
        let mut init_cov = Mat15::zeros();
        for k in 0..3 {
            init_cov[(IP + k, IP + k)] = p.init_pos_sigma_m.powi(2);
            init_cov[(IV + k, IV + k)] = p.init_vel_sigma_mps.powi(2);
            init_cov[(ITH + k, ITH + k)] = p.init_att_sigma_deg.to_radians().powi(2);
            init_cov[(IBG + k, IBG + k)] = p.init_gyro_bias_sigma_radps.powi(2);
            init_cov[(IBA + k, IBA + k)] = p.init_accel_bias_sigma_mps2.powi(2);
        }
        let rest = Nominal::at_pose(Vector3::zeros(), UnitQuaternion::identity());
        Ok(Self {
            params: params.clone(),
            tether,
            noise,
            meas_var: (
                p.mocap_pos_noise_m.powi(2),
                p.mocap_att_noise_deg.to_radians().powi(2),
            ),
            init_cov,
            delayed: Delayed {
                state: FilterState {
                    x: rest,
                    cov: init_cov,
                },
                time_ns: 0,
            },
            ring: ImuRing::new(),
            output: rest,
            output_time_ns: 0,
            initialized: false,
            pending: None,
            diff: DiffState {
                x: rest,
                last_pose: None,
                have_velocity: false,
                vel_var: 0.0,
            },
            last_imu: None,
            last_mocap_ns: None,
            last_correction_ns: None,
            consecutive_gated: 0,
            speed_cmd_radps: [0.0; 4],
            speed_radps: [0.0; 4],
            have_speeds: false,
            tension_n: 0.0,
            residual_n: 0.0,
            link: link_state(&tether, &rest.pos_world_m, &rest.vel_world_mps),
            taut: TautDetector::default(),
            counters: EstimatorCounters::default(),
        })
    }

    /// The parameters in use.
    pub fn params(&self) -> &EstimatorParams {
        &self.params
    }

    /// True once the first valid mocap frame has initialized the state.
    pub fn initialized(&self) -> bool {
        self.initialized
    }

    /// Input and correction statistics.
    pub fn counters(&self) -> EstimatorCounters {
        self.counters
    }

    /// Latest commanded rotor speeds (rad/s, any order). They pass through the rotor
    /// lag `motor_time_constant_s` and give the thrust `f_R = k_f Σ w_i²` used by the
    /// tension estimate. Non-finite input is rejected and counted.
    pub fn on_motor_speeds(&mut self, speeds_radps: &[f64; 4]) {
        if !speeds_radps.iter().all(|w| w.is_finite()) {
            self.counters.rejected_nonfinite += 1;
            return;
        }
        if !within(speeds_radps, self.params.max_rotor_speed_radps) {
            self.counters.rejected_out_of_range += 1;
            return;
        }
        self.speed_cmd_radps = *speeds_radps;
        if !self.have_speeds {
            self.speed_radps = *speeds_radps;
            self.have_speeds = true;
        }
    }

    /// Thrust f_R of the modelled rotor speeds, N.
    fn thrust_n(&self) -> f64 {
        self.tether.thrust_coeff * self.speed_radps.iter().map(|w| w * w).sum::<f64>()
    }

    /// One IMU sample: propagates the state to its sample time (ESKF) and updates the
    /// tether outputs. Samples must come in time order.
    pub fn on_imu(&mut self, imu: &ImuSample) {
        if !(finite3(&imu.gyro_body_radps) && finite3(&imu.accel_body_mps2)) {
            self.counters.rejected_nonfinite += 1;
            return;
        }
        if !(within(&imu.gyro_body_radps, self.params.max_gyro_radps)
            && within(&imu.accel_body_mps2, self.params.max_accel_mps2))
        {
            self.counters.rejected_out_of_range += 1;
            return;
        }
        let t = imu.header.sample_time_ns;
        let prev_t = self.last_imu.map(|(pt, _)| pt);
        let newest_state_t = match self.params.mode {
            EstimatorMode::Eskf if self.initialized => Some(self.output_time_ns),
            _ => None,
        };
        if prev_t.is_some_and(|pt| t <= pt) || newest_state_t.is_some_and(|nt| t <= nt) {
            self.counters.rejected_out_of_order += 1;
            return;
        }
        let u = ImuInput {
            gyro_body_radps: Vector3::from(imu.gyro_body_radps),
            accel_body_mps2: Vector3::from(imu.accel_body_mps2),
        };
        self.last_imu = Some((t, u));
        self.counters.imu_samples += 1;
        if !self.initialized {
            return;
        }
        let dt_s = match self.params.mode {
            EstimatorMode::Eskf => {
                let span_ns = self.clamped_span_ns(t - self.output_time_ns);
                if self.ring.is_full() {
                    // Long without mocap: move the horizon up by a chunk.
                    let target = self.ring.get(ADVANCE_ON_FULL - 1).time_ns;
                    self.delayed.advance(&mut self.ring, target, &self.noise);
                }
                self.ring.push(ImuStep {
                    start_ns: t - span_ns,
                    time_ns: t,
                    imu: u,
                });
                let dt_s = span_ns as f64 * 1e-9;
                self.output = integrate_nominal(&self.output, &u, dt_s);
                self.output_time_ns = t;
                if let Some(p) = self.pending {
                    if p.time_ns <= t {
                        self.pending = None;
                        self.apply_delayed(&p);
                    }
                }
                dt_s
            }
            EstimatorMode::Differentiation => {
                prev_t.map_or(0.0, |pt| self.clamped_dt((t - pt) as f64 * 1e-9))
            }
        };
        self.update_tether_outputs(dt_s);
    }

    /// One mocap frame (`header.sample_time_ns` = capture instant). The first valid
    /// frame initializes the state; later ones correct it at their capture time.
    pub fn on_mocap(&mut self, mocap: &MocapPose) {
        let q = &mocap.quat_world_from_body;
        if !(finite3(&mocap.pos_world_m) && q.iter().all(|x| x.is_finite())) {
            self.counters.rejected_nonfinite += 1;
            return;
        }
        if !within(&mocap.pos_world_m, self.params.max_position_m) {
            self.counters.rejected_out_of_range += 1;
            return;
        }
        let quat = Quaternion::new(q[0], q[1], q[2], q[3]);
        let norm = quat.norm();
        if !(0.5..=1.5).contains(&norm) {
            self.counters.rejected_nonfinite += 1;
            return;
        }
        let t = mocap.header.sample_time_ns;
        if self.last_mocap_ns.is_some_and(|last| t <= last) {
            self.counters.rejected_out_of_order += 1;
            return;
        }
        self.last_mocap_ns = Some(t);
        let pose = Pose {
            time_ns: t,
            pos_world_m: Vector3::from(mocap.pos_world_m),
            world_from_body: UnitQuaternion::from_quaternion(quat),
        };
        match self.params.mode {
            EstimatorMode::Eskf => {
                if !self.initialized {
                    self.reinitialize(&pose, Vector3::zeros(), Vector3::zeros());
                    self.initialized = true;
                    self.counters.mocap_applied += 1;
                } else if self.params.latency_compensation {
                    self.apply_delayed(&pose);
                } else {
                    self.apply_at_newest(&pose);
                }
            }
            EstimatorMode::Differentiation => self.differentiate(&pose),
        }
    }

    /// An IMU interval, clamped to `max_imu_dt_s` (counted), ns.
    fn clamped_span_ns(&mut self, span_ns: u64) -> u64 {
        if span_ns as f64 * 1e-9 > self.params.max_imu_dt_s {
            self.counters.imu_gaps_clamped += 1;
            (self.params.max_imu_dt_s * 1e9).round() as u64
        } else {
            span_ns
        }
    }

    fn clamped_dt(&mut self, dt_s: f64) -> f64 {
        if dt_s > self.params.max_imu_dt_s {
            self.counters.imu_gaps_clamped += 1;
            self.params.max_imu_dt_s
        } else {
            dt_s
        }
    }

    /// Restarts the filter at a mocap pose (velocity zero, given biases).
    fn reinitialize(&mut self, pose: &Pose, gyro_bias: Vector3<f64>, accel_bias: Vector3<f64>) {
        let mut x = Nominal::at_pose(pose.pos_world_m, pose.world_from_body);
        x.gyro_bias_radps = gyro_bias;
        x.accel_bias_mps2 = accel_bias;
        self.delayed = Delayed {
            state: FilterState {
                x,
                cov: self.init_cov,
            },
            time_ns: pose.time_ns,
        };
        self.ring.clear();
        self.output = x;
        self.output_time_ns = pose.time_ns;
        self.refresh_link();
        self.pending = None;
        self.consecutive_gated = 0;
        self.last_correction_ns = Some(pose.time_ns);
    }

    /// Applies a frame at its capture time: the delayed horizon moves up to it, the
    /// frame corrects the filter there, and the output predictor re-integrates the
    /// buffered IMU samples from it to the newest one (nominal state only).
    fn apply_delayed(&mut self, pose: &Pose) {
        if pose.time_ns < self.delayed.time_ns {
            self.counters.too_old += 1;
            return;
        }
        if pose.time_ns > self.output_time_ns {
            // Captured after the newest IMU sample: wait for the next one.
            self.pending = Some(*pose);
            return;
        }
        self.delayed
            .advance(&mut self.ring, pose.time_ns, &self.noise);
        if self.correct(pose) {
            self.output = self.delayed.predict_to_newest(&mut self.ring);
            self.refresh_link();
        }
    }

    /// Applies a frame to the newest state as if it had no latency (comparison only).
    fn apply_at_newest(&mut self, pose: &Pose) {
        self.delayed
            .advance(&mut self.ring, self.output_time_ns, &self.noise);
        if self.correct(pose) {
            self.output = self.delayed.state.x;
            self.refresh_link();
        }
    }

    /// Gated correction of the delayed state (in place: `correct_pose` leaves it
    /// unchanged unless applied) with bookkeeping; true when it was corrected.
    fn correct(&mut self, pose: &Pose) -> bool {
        match correct_pose(
            &mut self.delayed.state,
            &pose.pos_world_m,
            &pose.world_from_body,
            self.meas_var,
            self.params.gate_chi2,
        ) {
            Correction::Applied { .. } => {
                self.consecutive_gated = 0;
                self.counters.mocap_applied += 1;
                self.last_correction_ns = Some(
                    self.last_correction_ns
                        .map_or(pose.time_ns, |t| t.max(pose.time_ns)),
                );
                true
            }
            Correction::Gated { .. } | Correction::Singular => {
                self.counters.gated_outliers += 1;
                self.consecutive_gated += 1;
                if self.consecutive_gated >= self.params.max_consecutive_gated {
                    // The camera has disagreed for too long: trust it, keep the biases.
                    let x = self.output;
                    self.reinitialize(pose, x.gyro_bias_radps, x.accel_bias_mps2);
                    self.counters.resets += 1;
                }
                false
            }
        }
    }

    fn differentiate(&mut self, pose: &Pose) {
        let d = &mut self.diff;
        if let Some(prev) = d.last_pose {
            let dt = (pose.time_ns - prev.time_ns) as f64 * 1e-9;
            let v_raw = (pose.pos_world_m - prev.pos_world_m) / dt;
            if d.have_velocity {
                let alpha = dt / (self.params.diff_velocity_time_constant_s + dt);
                d.x.vel_world_mps += (v_raw - d.x.vel_world_mps) * alpha;
                d.vel_var = 2.0 * self.meas_var.0 / (dt * dt) * alpha / (2.0 - alpha);
            } else {
                d.x.vel_world_mps = v_raw;
                d.have_velocity = true;
                d.vel_var = 2.0 * self.meas_var.0 / (dt * dt);
            }
        }
        d.x.pos_world_m = pose.pos_world_m;
        d.x.world_from_body = pose.world_from_body;
        d.last_pose = Some(*pose);
        self.initialized = true;
        self.refresh_link();
        self.last_correction_ns = Some(pose.time_ns);
        self.counters.mocap_applied += 1;
    }

    /// The current nominal state.
    fn nominal(&self) -> Nominal {
        match self.params.mode {
            EstimatorMode::Eskf => self.output,
            EstimatorMode::Differentiation => self.diff.x,
        }
    }

    fn update_tether_outputs(&mut self, dt_s: f64) {
        let tm = self.params.motor_time_constant_s;
        let beta = if tm > 0.0 { dt_s / (tm + dt_s) } else { 1.0 };
        for (w, c) in self.speed_radps.iter_mut().zip(self.speed_cmd_radps) {
            *w += (c - *w) * beta;
        }
        self.refresh_link();
        let x = self.nominal();
        let Some(link) = self.link else {
            return;
        };
        self.taut.update(
            link.distance_m,
            self.tether.length_m,
            self.params.taut_on_margin_m,
            self.params.taut_off_margin_m,
        );
        let Some((_, u)) = self.last_imu else { return };
        let r = x.world_from_body.to_rotation_matrix().into_inner();
        let f_body = u.accel_body_mps2 - x.accel_bias_mps2;
        // m R (a_m − b_a) + f_R z_R = −f_L d + (contact and unmodelled forces).
        let force = r * f_body * self.tether.mass_kg + r.column(2) * self.thrust_n();
        let along = link.dir_world.dot(&force);
        let raw = (-along).max(0.0);
        let residual = (force - link.dir_world * along).norm();
        let tc = self.params.tension_time_constant_s;
        let alpha = if tc > 0.0 { dt_s / (tc + dt_s) } else { 1.0 };
        self.tension_n += (raw - self.tension_n) * alpha;
        self.residual_n += (residual - self.residual_n) * alpha;
    }

    fn refresh_link(&mut self) {
        let x = self.nominal();
        self.link = link_state(&self.tether, &x.pos_world_m, &x.vel_world_mps);
    }

    /// The low-passed force that the tension along the link does not explain
    /// (`|(I − d dᵀ)(m R (a_m − b_a) + f_R z_R)|`), N: near zero in flight, the contact
    /// force's component across the link when the vehicle touches the ground.
    pub fn unexplained_force_n(&self) -> f64 {
        self.residual_n
    }

    /// True when the tension estimate means something: the link is taut and no
    /// force other than thrust, gravity and tension acts (unexplained force below
    /// `tension_max_unexplained_force_n`). False in contact (the contact force is not
    /// modelled) and while slack.
    pub fn tension_valid(&self) -> bool {
        self.initialized
            && self.taut.is_taut()
            && self.residual_n < self.params.tension_max_unexplained_force_n
    }

    /// Time of the newest state: the newest IMU sample (or the initializing mocap
    /// frame before any IMU sample), ns.
    pub fn time_ns(&self) -> Option<u64> {
        match (self.last_imu, self.params.mode) {
            (Some((t, _)), _) => Some(t),
            (None, EstimatorMode::Eskf) => self.initialized.then_some(self.output_time_ns),
            (None, EstimatorMode::Differentiation) => self.last_mocap_ns,
        }
    }

    /// Age of the newest mocap correction applied at [`Estimator::time_ns`], µs
    /// (`u32::MAX` before any, saturating).
    pub fn mocap_age_us(&self) -> u32 {
        match (self.time_ns(), self.last_correction_ns) {
            (Some(now), Some(last)) => {
                u32::try_from(now.saturating_sub(last) / 1000).unwrap_or(u32::MAX)
            }
            _ => u32::MAX,
        }
    }

    /// True when no mocap correction has been applied for more than
    /// `mocap_timeout_s` (or before initialization).
    pub fn degraded(&self) -> bool {
        match (self.time_ns(), self.last_correction_ns) {
            (Some(now), Some(last)) if self.initialized => {
                now.saturating_sub(last) as f64 * 1e-9 > self.params.mocap_timeout_s
            }
            _ => true,
        }
    }

    /// The estimate at [`Estimator::time_ns`]. `header.seq` and `publish_time_ns` are
    /// left 0 for the publisher to fill.
    pub fn estimate(&self) -> StateEstimate {
        let x = self.nominal();
        let mut covariance_diag = [0.0; 15];
        match self.params.mode {
            EstimatorMode::Eskf => {
                if self.initialized {
                    for (k, c) in covariance_diag.iter_mut().enumerate() {
                        *c = self.delayed.state.cov[(k, k)];
                    }
                }
            }
            EstimatorMode::Differentiation => {
                for k in 0..3 {
                    covariance_diag[IP + k] = self.meas_var.0;
                    covariance_diag[IV + k] = self.diff.vel_var;
                    covariance_diag[ITH + k] = self.meas_var.1;
                }
            }
        }
        let rate = self.last_imu.map_or(Vector3::zeros(), |(_, u)| {
            u.gyro_body_radps - x.gyro_bias_radps
        });
        let link = self.link;
        let q = x.world_from_body.quaternion();
        StateEstimate {
            header: Header {
                sample_time_ns: self.time_ns().unwrap_or(0),
                publish_time_ns: 0,
                seq: 0,
            },
            pos_world_m: x.pos_world_m.into(),
            vel_world_mps: x.vel_world_mps.into(),
            quat_world_from_body: [q.w, q.i, q.j, q.k],
            rate_body_radps: rate.into(),
            gyro_bias_radps: x.gyro_bias_radps.into(),
            accel_bias_mps2: x.accel_bias_mps2.into(),
            covariance_diag,
            link_angles_rad: link.map_or([0.0; 2], |l| l.angles_rad),
            link_rates_radps: link.map_or([0.0; 2], |l| l.rates_radps),
            tension_n: self.tension_n,
            taut: self.taut.is_taut() as u8,
            degraded: self.degraded() as u8,
            _pad: [0; 2],
            mocap_age_us: self.mocap_age_us(),
        }
    }
}
