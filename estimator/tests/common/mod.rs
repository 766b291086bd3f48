//! Shared test fixture: an analytic 3-D trajectory passed through the simulated
//! sensors of incline-sim, fed to one or more estimators, with the errors of each
//! estimate against the exact truth at its sample time.
#![allow(dead_code)]

use incline_estimator::{Estimator, EstimatorParams, TetherModel};
use incline_runtime::model::SlopeFrames;
use incline_runtime::msg::{ImuSample, MocapPose, StateEstimate};
use incline_sim::sensors::{SensorOutput, SensorParams, SensorTruth, Sensors};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

/// Physics step of the plant the sensors are attached to, ns (5 kHz).
pub const STEP_NS: u64 = 200_000;

/// Position: a sum of sinusoids per axis, (amplitude m, angular frequency rad/s, phase).
const POS_TERMS: [[(f64, f64, f64); 2]; 3] = [
    [(0.4, 0.9, 0.0), (0.1, 2.3, 0.5)],
    [(0.3, 0.7, 1.0), (0.08, 3.1, 0.0)],
    [(0.2, 1.1, 0.3), (0.05, 2.7, 0.0)],
];
const POS_OFFSET_M: [f64; 3] = [0.0, 0.0, 1.0];
/// Roll, pitch, yaw (ZYX, on top of the level-hover attitude diag(1,-1,-1)).
const ATT_TERMS: [(f64, f64, f64); 3] = [(0.15, 1.3, 0.0), (0.12, 0.9, 0.4), (0.5, 0.3, 0.2)];

fn sinusoid(terms: &[(f64, f64, f64)], t: f64) -> (f64, f64, f64) {
    terms
        .iter()
        .fold((0.0, 0.0, 0.0), |(x, v, a), &(amp, w, ph)| {
            let (s, c) = (w * t + ph).sin_cos();
            (x + amp * s, v + amp * w * c, a - amp * w * w * s)
        })
}

/// Exact state of the synthetic trajectory at time t (s).
#[derive(Clone, Copy, Debug)]
pub struct Truth {
    pub pos_world_m: Vector3<f64>,
    pub vel_world_mps: Vector3<f64>,
    pub accel_world_mps2: Vector3<f64>,
    pub world_from_body: UnitQuaternion<f64>,
    pub rate_body_radps: Vector3<f64>,
}

pub fn truth_at(t: f64) -> Truth {
    let mut p = Vector3::zeros();
    let mut v = Vector3::zeros();
    let mut a = Vector3::zeros();
    for k in 0..3 {
        let (x, xd, xdd) = sinusoid(&POS_TERMS[k], t);
        p[k] = POS_OFFSET_M[k] + x;
        v[k] = xd;
        a[k] = xdd;
    }
    let (roll, droll, _) = sinusoid(&ATT_TERMS[0..1], t);
    let (pitch, dpitch, _) = sinusoid(&ATT_TERMS[1..2], t);
    let (yaw, dyaw, _) = sinusoid(&ATT_TERMS[2..3], t);
    let level = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
    let q = level * UnitQuaternion::from_euler_angles(roll, pitch, yaw);
    // Body rates of R = Rz(yaw) Ry(pitch) Rx(roll).
    let (sr, cr) = roll.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let rate = Vector3::new(
        droll - dyaw * sp,
        dpitch * cr + dyaw * cp * sr,
        -dpitch * sr + dyaw * cp * cr,
    );
    Truth {
        pos_world_m: p,
        vel_world_mps: v,
        accel_world_mps2: a,
        world_from_body: q,
        rate_body_radps: rate,
    }
}

pub fn sensor_truth(t: &Truth) -> SensorTruth {
    SensorTruth {
        pos_world_m: t.pos_world_m,
        world_from_body: t.world_from_body,
        rate_body_radps: t.rate_body_radps,
        accel_world_mps2: t.accel_world_mps2,
    }
}

/// A tether model far from the trajectory (the link outputs are not under test here).
pub fn tether() -> TetherModel {
    TetherModel {
        anchor_world_m: Vector3::new(-2.0, 0.0, 0.0),
        world_from_anchor: SlopeFrames::new(30f64.to_radians(), 0.0).world_from_anchor,
        length_m: 10.0,
        mass_kg: 1.0,
        thrust_coeff: 1.6465e-5,
    }
}

pub fn quat(q: &[f64; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
}

/// Errors of one estimate against the truth at its sample time.
#[derive(Clone, Copy, Debug)]
pub struct Errors {
    pub time_s: f64,
    pub pos_m: f64,
    pub vel_mps: f64,
    pub att_deg: f64,
}

pub fn errors(e: &StateEstimate) -> Errors {
    let t = e.header.sample_time_ns as f64 * 1e-9;
    let tr = truth_at(t);
    Errors {
        time_s: t,
        pos_m: (Vector3::from(e.pos_world_m) - tr.pos_world_m).norm(),
        vel_mps: (Vector3::from(e.vel_world_mps) - tr.vel_world_mps).norm(),
        att_deg: (tr.world_from_body.inverse() * quat(&e.quat_world_from_body))
            .angle()
            .to_degrees(),
    }
}

/// RMS of position, velocity and attitude errors over a set of samples.
#[derive(Clone, Copy, Debug)]
pub struct Rms {
    pub pos_m: f64,
    pub vel_mps: f64,
    pub att_deg: f64,
    pub max_pos_m: f64,
}

pub fn rms<'a>(errs: impl Iterator<Item = &'a Errors>) -> Rms {
    let (mut n, mut p, mut v, mut a, mut mp) = (0.0, 0.0, 0.0, 0.0, 0.0f64);
    for e in errs {
        n += 1.0;
        p += e.pos_m * e.pos_m;
        v += e.vel_mps * e.vel_mps;
        a += e.att_deg * e.att_deg;
        mp = mp.max(e.pos_m);
    }
    Rms {
        pos_m: (p / n).sqrt(),
        vel_mps: (v / n).sqrt(),
        att_deg: (a / n).sqrt(),
        max_pos_m: mp,
    }
}

/// Runs the trajectory through the sensors for `duration_s`. At each step, `tap` may
/// alter (or drop) what the sensors produced; every estimator gets the result, and
/// after every IMU sample each estimator's errors (and estimate) are recorded.
pub fn run(
    sensor_params: &SensorParams,
    seed: u64,
    duration_s: f64,
    params: &[EstimatorParams],
    mut tap: impl FnMut(u64, &mut SensorOutput),
) -> (Vec<Vec<Errors>>, Vec<Vec<StateEstimate>>) {
    let mut sensors = Sensors::new(sensor_params, seed);
    let mut est: Vec<Estimator> = params.iter().map(|p| Estimator::new(p, tether())).collect();
    let mut errs = vec![Vec::new(); est.len()];
    let mut outs = vec![Vec::new(); est.len()];
    let steps = (duration_s * 1e9 / STEP_NS as f64) as u64;
    for k in 0..=steps {
        let t_ns = k * STEP_NS;
        let tr = truth_at(t_ns as f64 * 1e-9);
        let mut out = sensors.update(t_ns, &sensor_truth(&tr));
        tap(t_ns, &mut out);
        for (i, e) in est.iter_mut().enumerate() {
            feed(e, out.mocap.as_ref(), out.imu.as_ref());
            if out.imu.is_some() && e.initialized() {
                let s = e.estimate();
                errs[i].push(errors(&s));
                outs[i].push(s);
            }
        }
    }
    (errs, outs)
}

pub fn feed(e: &mut Estimator, mocap: Option<&MocapPose>, imu: Option<&ImuSample>) {
    if let Some(m) = mocap {
        e.on_mocap(m);
    }
    if let Some(i) = imu {
        e.on_imu(i);
    }
}

/// Estimators after `run` are not returned; this re-runs and returns them (for counters).
pub fn run_counters(
    sensor_params: &SensorParams,
    seed: u64,
    duration_s: f64,
    params: &EstimatorParams,
    mut tap: impl FnMut(u64, &mut SensorOutput),
) -> (Estimator, Vec<Errors>) {
    let mut sensors = Sensors::new(sensor_params, seed);
    let mut e = Estimator::new(params, tether());
    let mut errs = Vec::new();
    let steps = (duration_s * 1e9 / STEP_NS as f64) as u64;
    for k in 0..=steps {
        let t_ns = k * STEP_NS;
        let tr = truth_at(t_ns as f64 * 1e-9);
        let mut out = sensors.update(t_ns, &sensor_truth(&tr));
        tap(t_ns, &mut out);
        feed(&mut e, out.mocap.as_ref(), out.imu.as_ref());
        if out.imu.is_some() && e.initialized() {
            errs.push(errors(&e.estimate()));
        }
    }
    (e, errs)
}
