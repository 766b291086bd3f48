//! Cost of the estimator per IMU sample and per mocap frame.
//!
//! `cargo run --release -p incline-estimator --example estimator_cost -- [N] [predict|update|stream|both] [--no-timing]`
//!
//! - `predict`: N IMU samples, no mocap (the filter coasts).
//! - `update`: N mocap frames, each captured 5 ms before the newest IMU sample, with 4
//!   IMU samples between.
//! - `stream` (what a landing does): N IMU samples at 500 Hz with `estimate()` and the
//!   rotor speeds after each, and the 120 Hz mocap released 5 ms after capture.
//! - Deterministic input (fixed LCG), so `valgrind --tool=callgrind
//!   --toggle-collect='estimator_cost::imu_once'` (or `mocap_once`, `estimate_once`)
//!   divided by the counts in the JSON line is the instruction count per call.
//! - `--no-timing`: no clock reads; the last line is JSON with the call counts.

use incline_estimator::{Estimator, EstimatorParams, TetherModel};
use incline_runtime::model::{SlopeFrames, GRAVITY_MPS2};
use incline_runtime::msg::{Header, ImuSample, MocapPose, StateEstimate};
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
fn imu_once(est: &mut Estimator, imu: &ImuSample) {
    est.on_imu(black_box(imu));
}

#[inline(never)]
fn mocap_once(est: &mut Estimator, mocap: &MocapPose) {
    est.on_mocap(black_box(mocap));
}

#[inline(never)]
fn estimate_once(est: &Estimator) -> StateEstimate {
    black_box(est).estimate()
}

#[inline(never)]
fn motors_once(est: &mut Estimator, speeds: &[f64; 4]) {
    est.on_motor_speeds(black_box(speeds));
}

/// A clock that reads nothing under `--no-timing`.
#[derive(Clone, Copy)]
struct Clock(bool);
impl Clock {
    fn now(self) -> Option<Instant> {
        self.0.then(Instant::now)
    }
    fn since(self, t0: Option<Instant>) -> Duration {
        t0.map_or(Duration::ZERO, |t| t.elapsed())
    }
}

/// N predictions on their own (the filter coasts).
fn bench_predict(n: u64, clock: Clock) -> Duration {
    let (mut est, mut input) = estimator();
    let mut total = Duration::ZERO;
    for k in 1..=n {
        let imu = input.imu(k * IMU_PERIOD_NS);
        let t0 = clock.now();
        imu_once(&mut est, &imu);
        total += clock.since(t0);
    }
    black_box(est.estimate());
    total
}

/// N mocap updates, each captured 5 ms before the newest IMU sample (so it is applied
/// in the history and the newer steps are re-propagated), with 4 IMU samples between.
fn bench_update(n: u64, clock: Clock) -> (Duration, u64) {
    let (mut est, mut input) = estimator();
    let mut total = Duration::ZERO;
    let mut t_ns = 0;
    for _ in 0..n {
        for _ in 0..4 {
            t_ns += IMU_PERIOD_NS;
            let imu = input.imu(t_ns);
            imu_once(&mut est, &imu);
        }
        let mocap = input.mocap(t_ns - LATENCY_NS + 333_333);
        let t0 = clock.now();
        mocap_once(&mut est, &mocap);
        total += clock.since(t0);
    }
    black_box(est.estimate());
    (total, est.counters().mocap_applied)
}

/// Wall time and call counts of the realistic stream.
struct Stream {
    imu: (u64, Duration),
    mocap: (u64, Duration),
    estimate: (u64, Duration),
}

/// N IMU samples at 500 Hz, each followed by `estimate()` and the rotor speeds; mocap
/// captured at 120 Hz and delivered 5 ms later, before the IMU sample of that instant.
fn bench_stream(n: u64, clock: Clock) -> Stream {
    let (mut est, mut input) = estimator();
    let mut s = Stream {
        imu: (0, Duration::ZERO),
        mocap: (0, Duration::ZERO),
        estimate: (0, Duration::ZERO),
    };
    let mocap_period_ns = 1e9 / 120.0;
    let mut next_capture = 1u64;
    let mut checksum = 0.0;
    for k in 1..=n {
        let t_ns = k * IMU_PERIOD_NS;
        loop {
            let capture_ns = (next_capture as f64 * mocap_period_ns) as u64;
            if capture_ns + LATENCY_NS > t_ns {
                break;
            }
            let m = input.mocap(capture_ns);
            let t0 = clock.now();
            mocap_once(&mut est, &m);
            s.mocap.1 += clock.since(t0);
            s.mocap.0 += 1;
            next_capture += 1;
        }
        let imu = input.imu(t_ns);
        let t0 = clock.now();
        imu_once(&mut est, &imu);
        s.imu.1 += clock.since(t0);
        let t0 = clock.now();
        let e = estimate_once(&est);
        s.estimate.1 += clock.since(t0);
        motors_once(&mut est, &[385.0; 4]);
        checksum += e.pos_world_m[0];
        s.imu.0 += 1;
        s.estimate.0 += 1;
    }
    assert!(checksum.is_finite());
    assert_eq!(
        est.counters().mocap_applied,
        s.mocap.0 + 1,
        "every frame applied"
    );
    s
}

fn per_op_ns(d: Duration, n: u64) -> f64 {
    d.as_nanos() as f64 / n.max(1) as f64
}

fn main() {
    let usage = "usage: estimator_cost [N > 0] [predict|update|stream|both] [--no-timing]";
    let args: Vec<String> = std::env::args().skip(1).collect();
    let timing = !args.iter().any(|a| a == "--no-timing");
    let mut rest = args.iter().filter(|a| *a != "--no-timing");
    let clock = Clock(timing);
    let n: u64 = match rest.next().map(|a| a.parse()) {
        None => 100_000,
        Some(Ok(n)) if n > 0 => n,
        Some(_) => {
            eprintln!("{usage}");
            std::process::exit(2);
        }
    };
    let what = rest.next().map_or("both", |s| s.as_str());
    if !matches!(what, "predict" | "update" | "stream" | "both") {
        eprintln!("{usage}");
        std::process::exit(2);
    }
    if matches!(what, "predict" | "both") {
        let d = bench_predict(n, clock);
        println!(
            "predict (on_imu, coasting): {n} ops, {:.0} ns/op",
            per_op_ns(d, n)
        );
    }
    if matches!(what, "update" | "both") {
        let (d, applied) = bench_update(n, clock);
        println!(
            "update (on_mocap, 5 ms late): {n} ops, {:.0} ns/op, {applied} applied",
            per_op_ns(d, n)
        );
    }
    if what == "stream" {
        let s = bench_stream(n, clock);
        if timing {
            println!(
                "stream: on_imu {:.0} ns, on_mocap {:.0} ns, estimate {:.0} ns per call",
                per_op_ns(s.imu.1, s.imu.0),
                per_op_ns(s.mocap.1, s.mocap.0),
                per_op_ns(s.estimate.1, s.estimate.0)
            );
        }
        println!(
            "{{\"imu_samples\": {}, \"mocap_frames\": {}, \"estimates\": {}}}",
            s.imu.0, s.mocap.0, s.estimate.0
        );
    }
}
