//! Sensor models of the simulated plant (docs/design.md §2): motion capture and IMU.
//!
//! Data flow: the plant calls [`Sensors::update`] at every physics step with the true
//! state ([`SensorTruth`]); what becomes available at that instant comes back as a
//! [`SensorOutput`] — a [`MocapPose`] (120 Hz, noisy, released `latency` after its
//! capture, optional dropouts and outliers) and an [`ImuSample`] (sampled at 1 kHz,
//! averaged to 500 Hz, white noise plus bias random walk). Those messages go to the
//! estimator (over shared memory / MAVLink in `incline up`, directly in `incline sim`).
//!
//! Pure library: no clock, no IO, no allocation per step; deterministic for a seed
//! (Xoshiro256++, one stream for the mocap and one for the IMU, 2^128 draws apart,
//! so changing the mocap settings does not change the IMU noise).

use incline_runtime::model::GRAVITY_MPS2;
use incline_runtime::msg::{Header, ImuSample, MocapPose};
use nalgebra::{UnitQuaternion, Vector3};
use rand::distr::Distribution;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

/// Frames that can be in flight (captured, not yet released) at once.
pub const MOCAP_QUEUE_CAPACITY: usize = 32;

/// Parameters of the motion capture and the IMU (defaults: docs/design.md §2 table).
///
/// Noise densities are continuous-time; the discrete standard deviation at a rate f
/// is `density · sqrt(f)`.
///
/// Field names are the config keys; unknown keys are errors, missing ones default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorParams {
    /// Motion-capture frame rate, Hz (1..=1000).
    pub mocap_rate_hz: f64,
    /// Standard deviation of the mocap position noise, per world axis, m (0..=0.1).
    pub mocap_pos_noise_m: f64,
    /// Standard deviation of the mocap attitude noise, per body axis, degrees (0..=10).
    pub mocap_att_noise_deg: f64,
    /// Capture-to-release latency of the mocap, s (>= 0, fewer than 32 frames in flight).
    pub mocap_latency_s: f64,
    /// Windows without mocap frames, each `[start_s, duration_s]`, s (both >= 0).
    pub mocap_dropouts_s: Vec<[f64; 2]>,
    /// Probability that a mocap frame is an outlier (0..=1).
    pub mocap_outlier_probability: f64,
    /// Position error of an outlier frame (random direction), m (>= 0).
    pub mocap_outlier_pos_m: f64,
    /// Attitude error of an outlier frame (random axis), degrees (>= 0).
    pub mocap_outlier_att_deg: f64,
    /// IMU internal sampling rate, Hz (> 0, an integer multiple of the output rate).
    pub imu_sample_rate_hz: f64,
    /// IMU output rate (each output averages the samples of its period), Hz (> 0).
    pub imu_output_rate_hz: f64,
    /// Gyro white-noise density, rad/s/√Hz (>= 0).
    pub gyro_noise_density_radps_rthz: f64,
    /// Accelerometer white-noise density, m/s²/√Hz (>= 0).
    pub accel_noise_density_mps2_rthz: f64,
    /// Gyro bias random-walk density, rad/s²/√Hz (>= 0).
    pub gyro_bias_walk_radps2_rthz: f64,
    /// Accelerometer bias random-walk density, m/s³/√Hz (>= 0).
    pub accel_bias_walk_mps3_rthz: f64,
    /// Gyro bias at t = 0, body frame, rad/s (each |.| <= 1).
    pub gyro_bias_init_radps: [f64; 3],
    /// Accelerometer bias at t = 0, body frame, m/s² (each |.| <= 5).
    pub accel_bias_init_mps2: [f64; 3],
}

impl Default for SensorParams {
    fn default() -> Self {
        Self {
            mocap_rate_hz: 120.0,
            mocap_pos_noise_m: 0.5e-3,
            mocap_att_noise_deg: 0.1,
            mocap_latency_s: 0.005,
            mocap_dropouts_s: Vec::new(),
            mocap_outlier_probability: 0.0,
            mocap_outlier_pos_m: 0.05,
            mocap_outlier_att_deg: 5.0,
            imu_sample_rate_hz: 1000.0,
            imu_output_rate_hz: 500.0,
            gyro_noise_density_radps_rthz: 3.4e-4,
            accel_noise_density_mps2_rthz: 4e-3,
            gyro_bias_walk_radps2_rthz: 3.9e-5,
            accel_bias_walk_mps3_rthz: 6e-3,
            gyro_bias_init_radps: [0.003, -0.002, 0.001],
            accel_bias_init_mps2: [0.04, -0.03, 0.05],
        }
    }
}

/// An invalid [`SensorParams`] field: `key` is the field name (the runtime's one
/// parameter-error type).
pub use incline_runtime::model::ParamError as SensorParamsError;

fn check(ok: bool, key: &'static str, reason: &str) -> Result<(), SensorParamsError> {
    if ok {
        Ok(())
    } else {
        Err(SensorParamsError::new(key, reason))
    }
}

fn in_range(v: f64, lo: f64, hi: f64, key: &'static str) -> Result<(), SensorParamsError> {
    check(
        v.is_finite() && v >= lo && v <= hi,
        key,
        &format!("{v} is outside {lo}..={hi}"),
    )
}

impl SensorParams {
    /// Checks every field; the error names the first offending one.
    pub fn validate(&self) -> Result<(), SensorParamsError> {
        in_range(self.mocap_rate_hz, 1.0, 1000.0, "mocap_rate_hz")?;
        in_range(self.mocap_pos_noise_m, 0.0, 0.1, "mocap_pos_noise_m")?;
        in_range(self.mocap_att_noise_deg, 0.0, 10.0, "mocap_att_noise_deg")?;
        in_range(self.mocap_latency_s, 0.0, 1.0, "mocap_latency_s")?;
        check(
            self.mocap_latency_s * self.mocap_rate_hz < (MOCAP_QUEUE_CAPACITY - 1) as f64,
            "mocap_latency_s",
            &format!(
                "more than {} frames would be in flight",
                MOCAP_QUEUE_CAPACITY - 1
            ),
        )?;
        for w in &self.mocap_dropouts_s {
            check(
                w.iter().all(|x| x.is_finite() && *x >= 0.0),
                "mocap_dropouts_s",
                "each window is [start_s, duration_s], both finite and >= 0",
            )?;
        }
        in_range(
            self.mocap_outlier_probability,
            0.0,
            1.0,
            "mocap_outlier_probability",
        )?;
        in_range(self.mocap_outlier_pos_m, 0.0, 100.0, "mocap_outlier_pos_m")?;
        in_range(
            self.mocap_outlier_att_deg,
            0.0,
            180.0,
            "mocap_outlier_att_deg",
        )?;
        in_range(
            self.imu_sample_rate_hz,
            1.0,
            100_000.0,
            "imu_sample_rate_hz",
        )?;
        in_range(
            self.imu_output_rate_hz,
            1.0,
            self.imu_sample_rate_hz,
            "imu_output_rate_hz",
        )?;
        let ratio = self.imu_sample_rate_hz / self.imu_output_rate_hz;
        check(
            (ratio - ratio.round()).abs() < 1e-9,
            "imu_output_rate_hz",
            "the sample rate must be an integer multiple of the output rate",
        )?;
        in_range(
            self.gyro_noise_density_radps_rthz,
            0.0,
            1.0,
            "gyro_noise_density_radps_rthz",
        )?;
        in_range(
            self.accel_noise_density_mps2_rthz,
            0.0,
            10.0,
            "accel_noise_density_mps2_rthz",
        )?;
        in_range(
            self.gyro_bias_walk_radps2_rthz,
            0.0,
            1.0,
            "gyro_bias_walk_radps2_rthz",
        )?;
        in_range(
            self.accel_bias_walk_mps3_rthz,
            0.0,
            10.0,
            "accel_bias_walk_mps3_rthz",
        )?;
        for b in self.gyro_bias_init_radps {
            in_range(b, -1.0, 1.0, "gyro_bias_init_radps")?;
        }
        for b in self.accel_bias_init_mps2 {
            in_range(b, -5.0, 5.0, "accel_bias_init_mps2")?;
        }
        Ok(())
    }
}

/// The true state the sensors observe at one instant.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorTruth {
    /// Position of the centre of mass, world, m.
    pub pos_world_m: Vector3<f64>,
    /// Attitude, body to world.
    pub world_from_body: UnitQuaternion<f64>,
    /// Angular velocity, body frame, rad/s.
    pub rate_body_radps: Vector3<f64>,
    /// True acceleration p̈ of the centre of mass, world, m/s² (gravity not included).
    pub accel_world_mps2: Vector3<f64>,
}

/// What became available at one physics step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SensorOutput {
    /// A mocap frame released at this step (its `sample_time_ns` is the capture instant).
    pub mocap: Option<MocapPose>,
    /// An IMU output completed at this step.
    pub imu: Option<ImuSample>,
}

/// Fixed-capacity FIFO of captured frames waiting for their release time.
#[derive(Clone, Debug)]
struct MocapQueue {
    frames: [MocapPose; MOCAP_QUEUE_CAPACITY],
    release_ns: [u64; MOCAP_QUEUE_CAPACITY],
    head: usize,
    len: usize,
}

impl MocapQueue {
    fn new() -> Self {
        Self {
            frames: [MocapPose::default(); MOCAP_QUEUE_CAPACITY],
            release_ns: [0; MOCAP_QUEUE_CAPACITY],
            head: 0,
            len: 0,
        }
    }
    fn push(&mut self, release_ns: u64, frame: MocapPose) {
        if self.len == MOCAP_QUEUE_CAPACITY {
            // Cannot happen with validated parameters; drop the oldest frame.
            self.head = (self.head + 1) % MOCAP_QUEUE_CAPACITY;
            self.len -= 1;
        }
        let i = (self.head + self.len) % MOCAP_QUEUE_CAPACITY;
        self.frames[i] = frame;
        self.release_ns[i] = release_ns;
        self.len += 1;
    }
    /// Whether the oldest frame in flight is due for release at `t_ns`.
    #[inline]
    fn is_due(&self, t_ns: u64) -> bool {
        self.len > 0 && self.release_ns[self.head] <= t_ns
    }
    fn pop_due(&mut self, t_ns: u64) -> Option<MocapPose> {
        if self.is_due(t_ns) {
            let f = self.frames[self.head];
            self.head = (self.head + 1) % MOCAP_QUEUE_CAPACITY;
            self.len -= 1;
            Some(f)
        } else {
            None
        }
    }
}

/// The motion capture and the IMU of one simulated vehicle.
#[derive(Clone, Debug)]
pub struct Sensors {
    params: SensorParams,
    mocap_rng: Xoshiro256PlusPlus,
    imu_rng: Xoshiro256PlusPlus,
    mocap_period_ns: f64,
    mocap_latency_ns: u64,
    next_mocap_index: u64,
    /// Nominal instant of capture `next_mocap_index`, `round(index · period)`, ns.
    next_mocap_due_ns: u64,
    mocap_queue: MocapQueue,
    mocap_seq: u64,
    outliers_injected: u64,
    imu_period_ns: f64,
    imu_samples_per_output: u32,
    next_imu_index: u64,
    /// Nominal instant of internal sample `next_imu_index`, ns.
    next_imu_due_ns: u64,
    last_imu_sample_ns: Option<u64>,
    gyro_sigma_radps: f64,
    accel_sigma_mps2: f64,
    gyro_bias_body_radps: Vector3<f64>,
    accel_bias_body_mps2: Vector3<f64>,
    gyro_sum: Vector3<f64>,
    accel_sum: Vector3<f64>,
    imu_count: u32,
    imu_seq: u64,
}

/// The first instant index after `index` whose nominal time `round(k · period)`
/// (ns) lies after `t_ns`, and that time: the due-time arithmetic runs only when an
/// instant has come, not at every physics step.
fn next_due_after(index: u64, period_ns: f64, t_ns: u64) -> (u64, u64) {
    let mut k = index + 1;
    loop {
        let due = (k as f64 * period_ns).round() as u64;
        if due > t_ns {
            return (k, due);
        }
        k += 1;
    }
}

/// `N` standard normal draws (rand_distr's ziggurat) in one loop: a draw inlined once
/// instead of a call per draw.
fn normals<const N: usize>(rng: &mut Xoshiro256PlusPlus) -> [f64; N] {
    let mut out = [0.0; N];
    for x in &mut out {
        *x = StandardNormal.sample(rng);
    }
    out
}

fn normal3(rng: &mut Xoshiro256PlusPlus) -> Vector3<f64> {
    Vector3::from(normals::<3>(rng))
}

fn unit3(rng: &mut Xoshiro256PlusPlus) -> Vector3<f64> {
    loop {
        let v = normal3(rng);
        let n = v.norm();
        if n > 1e-6 {
            return v / n;
        }
    }
}

impl Sensors {
    /// Sensors with the given parameters and noise seed.
    ///
    /// # Panics
    /// If `params.validate()` fails (validate configuration before building the plant).
    pub fn new(params: &SensorParams, seed: u64) -> Self {
        if let Err(e) = params.validate() {
            panic!("{e}");
        }
        // Two streams of one seed: the IMU's starts 2^128 draws after the mocap's
        // (`jump`), so they never overlap.
        let mocap_rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        let mut imu_rng = mocap_rng.clone();
        imu_rng.jump();
        let ratio = (params.imu_sample_rate_hz / params.imu_output_rate_hz).round() as u32;
        Self {
            params: params.clone(),
            mocap_rng,
            imu_rng,
            mocap_period_ns: 1e9 / params.mocap_rate_hz,
            mocap_latency_ns: (params.mocap_latency_s * 1e9).round() as u64,
            next_mocap_index: 0,
            next_mocap_due_ns: 0,
            mocap_queue: MocapQueue::new(),
            mocap_seq: 0,
            outliers_injected: 0,
            imu_period_ns: 1e9 / params.imu_sample_rate_hz,
            imu_samples_per_output: ratio,
            next_imu_index: 0,
            next_imu_due_ns: 0,
            last_imu_sample_ns: None,
            gyro_sigma_radps: params.gyro_noise_density_radps_rthz
                * params.imu_sample_rate_hz.sqrt(),
            accel_sigma_mps2: params.accel_noise_density_mps2_rthz
                * params.imu_sample_rate_hz.sqrt(),
            gyro_bias_body_radps: Vector3::from(params.gyro_bias_init_radps),
            accel_bias_body_mps2: Vector3::from(params.accel_bias_init_mps2),
            gyro_sum: Vector3::zeros(),
            accel_sum: Vector3::zeros(),
            imu_count: 0,
            imu_seq: 0,
        }
    }

    /// The parameters these sensors were built with.
    pub fn params(&self) -> &SensorParams {
        &self.params
    }

    /// True gyro bias now, body frame, rad/s (for reports and tests).
    pub fn gyro_bias_body_radps(&self) -> Vector3<f64> {
        self.gyro_bias_body_radps
    }

    /// True accelerometer bias now, body frame, m/s² (for reports and tests).
    pub fn accel_bias_body_mps2(&self) -> Vector3<f64> {
        self.accel_bias_body_mps2
    }

    /// Number of mocap frames made outliers so far.
    pub fn outliers_injected(&self) -> u64 {
        self.outliers_injected
    }

    fn in_dropout(&self, t_s: f64) -> bool {
        self.params
            .mocap_dropouts_s
            .iter()
            .any(|w| t_s >= w[0] && t_s < w[0] + w[1])
    }

    /// Called by the plant at every physics step (dt ~0.2 ms, t_ns non-decreasing)
    /// with the truth at `t_ns`; returns what becomes available at `t_ns`.
    ///
    /// Captures happen at the first step at or after each nominal instant
    /// (k / rate); a capture's `sample_time_ns` is that step's `t_ns`.
    #[inline]
    pub fn update(&mut self, t_ns: u64, truth: &SensorTruth) -> SensorOutput {
        // Most physics steps fall between the sensors' instants: three comparisons
        // inline, the rest out of line.
        if t_ns < self.next_mocap_due_ns
            && t_ns < self.next_imu_due_ns
            && !self.mocap_queue.is_due(t_ns)
        {
            return SensorOutput::default();
        }
        self.update_due(t_ns, truth)
    }

    #[inline(never)]
    fn update_due(&mut self, t_ns: u64, truth: &SensorTruth) -> SensorOutput {
        if t_ns >= self.next_mocap_due_ns {
            self.capture_mocap(t_ns, truth);
            // Skip instants already passed (the plant stepped slower than the camera).
            (self.next_mocap_index, self.next_mocap_due_ns) =
                next_due_after(self.next_mocap_index, self.mocap_period_ns, t_ns);
        }
        let mut out = SensorOutput {
            mocap: None,
            imu: None,
        };
        if let Some(mut frame) = self.mocap_queue.pop_due(t_ns) {
            self.mocap_seq += 1;
            frame.header.publish_time_ns = t_ns;
            frame.header.seq = self.mocap_seq;
            out.mocap = Some(frame);
        }
        if t_ns >= self.next_imu_due_ns {
            out.imu = self.sample_imu(t_ns, truth);
            (self.next_imu_index, self.next_imu_due_ns) =
                next_due_after(self.next_imu_index, self.imu_period_ns, t_ns);
        }
        out
    }

    fn capture_mocap(&mut self, t_ns: u64, truth: &SensorTruth) {
        // Draw the noise first and always, so the stream does not depend on dropouts.
        let pos_noise = normal3(&mut self.mocap_rng) * self.params.mocap_pos_noise_m;
        let att_noise = normal3(&mut self.mocap_rng) * self.params.mocap_att_noise_deg.to_radians();
        let outlier = self.mocap_rng.random::<f64>() < self.params.mocap_outlier_probability;
        let outlier_dir = unit3(&mut self.mocap_rng);
        let outlier_axis = unit3(&mut self.mocap_rng);
        if self.in_dropout(t_ns as f64 * 1e-9) {
            return;
        }
        let mut pos = truth.pos_world_m + pos_noise;
        let mut att = truth.world_from_body * UnitQuaternion::from_scaled_axis(att_noise);
        if outlier {
            self.outliers_injected += 1;
            pos += outlier_dir * self.params.mocap_outlier_pos_m;
            att *= UnitQuaternion::from_scaled_axis(
                outlier_axis * self.params.mocap_outlier_att_deg.to_radians(),
            );
        }
        let q = att.quaternion();
        let frame = MocapPose {
            header: Header {
                sample_time_ns: t_ns,
                publish_time_ns: 0,
                seq: 0,
            },
            pos_world_m: [pos.x, pos.y, pos.z],
            quat_world_from_body: [q.w, q.i, q.j, q.k],
        };
        self.mocap_queue.push(t_ns + self.mocap_latency_ns, frame);
    }

    fn sample_imu(&mut self, t_ns: u64, truth: &SensorTruth) -> Option<ImuSample> {
        // Bias random walk over the time since the previous internal sample.
        let dt_s = match self.last_imu_sample_ns {
            Some(prev) => (t_ns - prev) as f64 * 1e-9,
            None => 0.0,
        };
        self.last_imu_sample_ns = Some(t_ns);
        // The draws in stream order: gyro walk, accel walk, gyro noise, accel noise.
        let n = normals::<12>(&mut self.imu_rng);
        let v3 = |k: usize| Vector3::new(n[k], n[k + 1], n[k + 2]);
        let root_dt = dt_s.sqrt();
        self.gyro_bias_body_radps += v3(0) * (self.params.gyro_bias_walk_radps2_rthz * root_dt);
        self.accel_bias_body_mps2 += v3(3) * (self.params.accel_bias_walk_mps3_rthz * root_dt);

        let gyro =
            truth.rate_body_radps + self.gyro_bias_body_radps + v3(6) * self.gyro_sigma_radps;
        let specific_force_world = truth.accel_world_mps2 + Vector3::z() * GRAVITY_MPS2;
        let accel = truth
            .world_from_body
            .inverse_transform_vector(&specific_force_world)
            + self.accel_bias_body_mps2
            + v3(9) * self.accel_sigma_mps2;
        self.gyro_sum += gyro;
        self.accel_sum += accel;
        self.imu_count += 1;
        if self.imu_count < self.imu_samples_per_output {
            return None;
        }
        let n = self.imu_count as f64;
        let g = self.gyro_sum / n;
        let a = self.accel_sum / n;
        self.gyro_sum = Vector3::zeros();
        self.accel_sum = Vector3::zeros();
        self.imu_count = 0;
        self.imu_seq += 1;
        Some(ImuSample {
            header: Header {
                sample_time_ns: t_ns,
                publish_time_ns: t_ns,
                seq: self.imu_seq,
            },
            gyro_body_radps: [g.x, g.y, g.z],
            accel_body_mps2: [a.x, a.y, a.z],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const STEP_NS: u64 = 200_000; // 5 kHz physics

    fn hover_truth() -> SensorTruth {
        SensorTruth {
            pos_world_m: Vector3::new(0.1, -0.2, 1.0),
            world_from_body: UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.1, 0.3),
            rate_body_radps: Vector3::new(0.2, -0.1, 0.05),
            accel_world_mps2: Vector3::new(0.5, 0.0, -0.3),
        }
    }

    fn quiet_params() -> SensorParams {
        SensorParams {
            gyro_bias_init_radps: [0.0; 3],
            accel_bias_init_mps2: [0.0; 3],
            gyro_bias_walk_radps2_rthz: 0.0,
            accel_bias_walk_mps3_rthz: 0.0,
            ..SensorParams::default()
        }
    }

    /// Runs `seconds` of simulated time, collecting every output.
    fn run(params: &SensorParams, seed: u64, seconds: f64) -> (Vec<MocapPose>, Vec<ImuSample>) {
        let mut s = Sensors::new(params, seed);
        let truth = hover_truth();
        let (mut mocap, mut imu) = (Vec::new(), Vec::new());
        let steps = (seconds * 1e9 / STEP_NS as f64).round() as u64;
        for k in 0..steps {
            let out = s.update(k * STEP_NS, &truth);
            mocap.extend(out.mocap);
            imu.extend(out.imu);
        }
        (mocap, imu)
    }

    fn std_dev(xs: impl Iterator<Item = f64> + Clone) -> f64 {
        let n = xs.clone().count() as f64;
        let mean = xs.clone().sum::<f64>() / n;
        (xs.map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    }

    #[test]
    fn default_params_are_valid_and_bad_ones_name_their_field() {
        assert!(SensorParams::default().validate().is_ok());
        let bad = SensorParams {
            imu_output_rate_hz: 300.0,
            ..SensorParams::default()
        };
        assert_eq!(bad.validate().unwrap_err().key, "imu_output_rate_hz");
        let bad = SensorParams {
            mocap_pos_noise_m: f64::NAN,
            ..SensorParams::default()
        };
        assert_eq!(bad.validate().unwrap_err().key, "mocap_pos_noise_m");
        let bad = SensorParams {
            mocap_latency_s: 0.5,
            ..SensorParams::default()
        };
        assert_eq!(bad.validate().unwrap_err().key, "mocap_latency_s");
        let bad = SensorParams {
            mocap_dropouts_s: vec![[1.0, -1.0]],
            ..SensorParams::default()
        };
        assert_eq!(bad.validate().unwrap_err().key, "mocap_dropouts_s");
    }

    #[test]
    fn mocap_and_imu_come_at_their_rates_over_ten_seconds() {
        let (mocap, imu) = run(&SensorParams::default(), 1, 10.0);
        // The last frames captured before the end are still in flight.
        assert!(
            (1198..=1200).contains(&mocap.len()),
            "mocap frames: {}",
            mocap.len()
        );
        assert!(
            (4999..=5000).contains(&imu.len()),
            "imu samples: {}",
            imu.len()
        );
        assert!(mocap
            .windows(2)
            .all(|w| w[1].header.seq == w[0].header.seq + 1));
        assert!(imu
            .windows(2)
            .all(|w| w[1].header.sample_time_ns - w[0].header.sample_time_ns == 2_000_000));
    }

    #[test]
    fn mocap_is_released_one_latency_after_capture() {
        for latency_s in [0.0, 0.005, 0.02] {
            let p = SensorParams {
                mocap_latency_s: latency_s,
                ..SensorParams::default()
            };
            let (mocap, _) = run(&p, 2, 1.0);
            for m in &mocap {
                let delay = m.header.publish_time_ns - m.header.sample_time_ns;
                let want = (latency_s * 1e9) as u64;
                assert!(delay >= want && delay < want + STEP_NS, "delay {delay} ns");
            }
        }
    }

    #[test]
    fn noise_standard_deviations_match_the_densities() {
        let p = quiet_params();
        let (mocap, imu) = run(&p, 3, 20.0);
        let truth = hover_truth();
        for axis in 0..3 {
            let s = std_dev(mocap.iter().map(|m| m.pos_world_m[axis]));
            assert!((s / p.mocap_pos_noise_m - 1.0).abs() < 0.1, "pos std {s}");
            let s = std_dev(mocap.iter().map(|m| {
                let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                    m.quat_world_from_body[0],
                    m.quat_world_from_body[1],
                    m.quat_world_from_body[2],
                    m.quat_world_from_body[3],
                ));
                (truth.world_from_body.inverse() * q).scaled_axis()[axis]
            }));
            let want = p.mocap_att_noise_deg.to_radians();
            assert!((s / want - 1.0).abs() < 0.1, "att std {s} want {want}");
            // Averaging over the output period: σ = density · sqrt(output rate).
            let s = std_dev(imu.iter().map(|m| m.gyro_body_radps[axis]));
            let want = p.gyro_noise_density_radps_rthz * p.imu_output_rate_hz.sqrt();
            assert!((s / want - 1.0).abs() < 0.1, "gyro std {s} want {want}");
            let s = std_dev(imu.iter().map(|m| m.accel_body_mps2[axis]));
            let want = p.accel_noise_density_mps2_rthz * p.imu_output_rate_hz.sqrt();
            assert!((s / want - 1.0).abs() < 0.1, "accel std {s} want {want}");
        }
    }

    #[test]
    fn accelerometer_measures_specific_force_in_body_frame() {
        let p = SensorParams {
            accel_noise_density_mps2_rthz: 0.0,
            gyro_noise_density_radps_rthz: 0.0,
            ..quiet_params()
        };
        let (_, imu) = run(&p, 4, 0.01);
        let t = hover_truth();
        let want = t.world_from_body.inverse()
            * (t.accel_world_mps2 + Vector3::new(0.0, 0.0, GRAVITY_MPS2));
        let got = Vector3::from(imu[0].accel_body_mps2);
        assert!((got - want).norm() < 1e-12, "{got} vs {want}");
        let gyro = Vector3::from(imu[0].gyro_body_radps);
        assert!((gyro - t.rate_body_radps).norm() < 1e-12);
    }

    #[test]
    fn bias_random_walk_spreads_with_the_square_root_of_time() {
        let p = SensorParams {
            gyro_noise_density_radps_rthz: 0.0,
            accel_noise_density_mps2_rthz: 0.0,
            gyro_bias_init_radps: [0.0; 3],
            accel_bias_init_mps2: [0.0; 3],
            ..SensorParams::default()
        };
        let seconds = 4.0;
        let truth = hover_truth();
        let (mut gyro, mut accel) = (Vec::new(), Vec::new());
        for seed in 0..100 {
            let mut s = Sensors::new(&p, seed);
            // 1 ms steps: one internal IMU sample per step.
            for k in 0..=(seconds * 1000.0) as u64 {
                s.update(k * 1_000_000, &truth);
            }
            gyro.extend(s.gyro_bias_body_radps().iter().copied());
            accel.extend(s.accel_bias_body_mps2().iter().copied());
        }
        let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        let want_g = p.gyro_bias_walk_radps2_rthz * f64::sqrt(seconds);
        let want_a = p.accel_bias_walk_mps3_rthz * f64::sqrt(seconds);
        assert!(
            (rms(&gyro) / want_g - 1.0).abs() < 0.15,
            "gyro {} want {want_g}",
            rms(&gyro)
        );
        assert!(
            (rms(&accel) / want_a - 1.0).abs() < 0.15,
            "accel {} want {want_a}",
            rms(&accel)
        );
    }

    #[test]
    fn same_seed_gives_the_same_outputs_and_another_seed_does_not() {
        let p = SensorParams::default();
        assert_eq!(run(&p, 7, 0.5), run(&p, 7, 0.5));
        assert_ne!(run(&p, 7, 0.5).0, run(&p, 8, 0.5).0);
    }

    #[test]
    fn dropout_windows_suppress_frames_and_outliers_are_counted() {
        let p = SensorParams {
            mocap_dropouts_s: vec![[1.0, 0.5]],
            mocap_outlier_probability: 0.1,
            ..SensorParams::default()
        };
        let mut s = Sensors::new(&p, 5);
        let truth = hover_truth();
        let mut times = Vec::new();
        for k in 0..(3.0e9 as u64 / STEP_NS) {
            if let Some(m) = s.update(k * STEP_NS, &truth).mocap {
                times.push(m.header.sample_time_ns as f64 * 1e-9);
            }
        }
        assert!(times.iter().all(|t| !(1.0..1.5).contains(t)));
        assert!(times.iter().any(|t| *t > 1.5) && times.iter().any(|t| *t < 1.0));
        let n = s.outliers_injected();
        assert!(n > 10 && n < 60, "outliers {n} of {}", times.len());
    }
}
