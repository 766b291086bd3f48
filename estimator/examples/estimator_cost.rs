//! Cost of one IMU prediction and one mocap update of the ESKF.
//!
//! `cargo run --release -p incline-estimator --example estimator_cost -- [N] [predict|update|both]`
//!
//! Deterministic (fixed synthetic input, no RNG seeded from the clock), so it can be
//! run under `valgrind --tool=callgrind`: the inclusive cost of `predict_once` and
//! `update_once` divided by N is the instruction count per operation. The ns/op it
//! prints come from the wall clock and are only indicative.

use incline_estimator::{Estimator, EstimatorParams, TetherModel};
use incline_runtime::model::{SlopeFrames, GRAVITY_MPS2};
use incline_runtime::msg::{Header, ImuSample, MocapPose};
use nalgebra::{UnitQuaternion, Vector3};
use std::hint::black_box;
use std::time::{Duration, Instant};

const IMU_PERIOD_NS: u64 = 2_000_000;
const LATENCY_NS: u64 = 5_000_000;

/// Small deterministic pseudo-noise (64-bit LCG), uniform in [−1, 1].
struct Jitter(u64);
impl Jitter {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
}

struct Input {
    attitude: UnitQuaternion<f64>,
    jitter: Jitter,
}

impl Input {
    fn imu(&mut self, t_ns: u64) -> ImuSample {
        let f = self.attitude.inverse() * Vector3::new(0.0, 0.0, GRAVITY_MPS2);
        let j = 0.05 * self.jitter.next();
        ImuSample {
            header: Header {
                sample_time_ns: t_ns,
                publish_time_ns: t_ns,
                seq: 0,
            },
            gyro_body_radps: [1e-3 * j, -2e-3 * j, 5e-4],
            accel_body_mps2: [f.x + j, f.y - j, f.z + 0.5 * j],
        }
    }
    fn mocap(&mut self, t_ns: u64) -> MocapPose {
        let q = self.attitude.quaternion();
        let n = 5e-4 * self.jitter.next();
        MocapPose {
            header: Header {
                sample_time_ns: t_ns,
                publish_time_ns: t_ns + LATENCY_NS,
                seq: 0,
            },
            pos_world_m: [0.5 + n, -0.2 - n, 1.0 + 0.5 * n],
            quat_world_from_body: [q.w, q.i, q.j, q.k],
        }
    }
}

fn estimator() -> (Estimator, Input) {
    let tether = TetherModel {
        anchor_world_m: Vector3::zeros(),
        world_from_anchor: SlopeFrames::new(30f64.to_radians(), 0.0).world_from_anchor,
        length_m: 1.0,
        mass_kg: 1.0,
        thrust_coeff: 1.6465e-5,
    };
    let mut est = Estimator::new(&EstimatorParams::default(), tether);
    let mut input = Input {
        attitude: UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.05, 0.3),
        jitter: Jitter(42),
    };
    est.on_motor_speeds(&[385.0; 4]);
    let first = input.mocap(0);
    est.on_mocap(&first);
    (est, input)
}

#[inline(never)]
fn predict_once(est: &mut Estimator, imu: &ImuSample) {
    est.on_imu(black_box(imu));
}

#[inline(never)]
fn update_once(est: &mut Estimator, mocap: &MocapPose) {
    est.on_mocap(black_box(mocap));
}

/// N predictions on their own (the filter coasts).
fn bench_predict(n: u64) -> Duration {
    let (mut est, mut input) = estimator();
    let mut total = Duration::ZERO;
    for k in 1..=n {
        let imu = input.imu(k * IMU_PERIOD_NS);
        let t0 = Instant::now();
        predict_once(&mut est, &imu);
        total += t0.elapsed();
    }
    black_box(est.estimate());
    total
}

/// N mocap updates, each captured 5 ms before the newest IMU sample (so it is applied
/// in the history and the newer steps are re-propagated), with 4 IMU samples between.
fn bench_update(n: u64) -> (Duration, u64) {
    let (mut est, mut input) = estimator();
    let mut total = Duration::ZERO;
    let mut t_ns = 0;
    for _ in 0..n {
        for _ in 0..4 {
            t_ns += IMU_PERIOD_NS;
            let imu = input.imu(t_ns);
            predict_once(&mut est, &imu);
        }
        let mocap = input.mocap(t_ns - LATENCY_NS + 333_333);
        let t0 = Instant::now();
        update_once(&mut est, &mocap);
        total += t0.elapsed();
    }
    black_box(est.estimate());
    (total, est.counters().mocap_applied)
}

fn main() {
    let mut args = std::env::args().skip(1);
    let n: u64 = match args.next().map(|a| a.parse()) {
        None => 100_000,
        Some(Ok(n)) if n > 0 => n,
        Some(_) => {
            eprintln!("usage: estimator_cost [N > 0] [predict|update|both]");
            std::process::exit(2);
        }
    };
    let what = args.next().unwrap_or_else(|| "both".to_string());
    if !matches!(what.as_str(), "predict" | "update" | "both") {
        eprintln!("usage: estimator_cost [N > 0] [predict|update|both]");
        std::process::exit(2);
    }
    if what != "update" {
        let d = bench_predict(n);
        println!(
            "predict (on_imu): {n} ops, {:.0} ns/op",
            d.as_nanos() as f64 / n as f64
        );
    }
    if what != "predict" {
        let (d, applied) = bench_update(n);
        println!(
            "update (on_mocap, 5 ms late, incl. re-propagation): {n} ops, {:.0} ns/op, {applied} applied",
            d.as_nanos() as f64 / n as f64
        );
    }
}
