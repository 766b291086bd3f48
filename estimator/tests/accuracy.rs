//! Accuracy of the ESKF on a smooth 3-D trajectory with the docs/design.md §2 sensors, against
//! the paper's numerical-differentiation estimator on the same data.

mod common;
use common::*;
use incline_estimator::{EstimatorMode, EstimatorParams};
use incline_sim::sensors::SensorParams;

const WARMUP_S: f64 = 3.0;

#[test]
fn trajectory_rates_are_the_derivative_of_its_attitude() {
    for t in [0.3, 1.7, 4.2] {
        let h = 1e-6;
        let (a, b) = (truth_at(t - h), truth_at(t + h));
        let fd = (a.world_from_body.inverse() * b.world_from_body).scaled_axis() / (2.0 * h);
        assert!((fd - truth_at(t).rate_body_radps).norm() < 1e-6);
        let fd_v = (b.pos_world_m - a.pos_world_m) / (2.0 * h);
        assert!((fd_v - truth_at(t).vel_world_mps).norm() < 1e-6);
        let fd_a = (b.vel_world_mps - a.vel_world_mps) / (2.0 * h);
        assert!((fd_a - truth_at(t).accel_world_mps2).norm() < 1e-6);
    }
}

#[test]
fn eskf_meets_the_accuracy_bounds_and_beats_differentiation_threefold() {
    let eskf = EstimatorParams::default();
    let diff = EstimatorParams {
        mode: EstimatorMode::Differentiation,
        ..EstimatorParams::default()
    };
    let mut table = Vec::new();
    for seed in [11, 12, 13] {
        let (errs, _) = run(
            &SensorParams::default(),
            seed,
            20.0,
            &[eskf.clone(), diff.clone()],
            |_, _| {},
        );
        let e = rms(errs[0].iter().filter(|e| e.time_s > WARMUP_S));
        let d = rms(errs[1].iter().filter(|e| e.time_s > WARMUP_S));
        eprintln!(
            "seed {seed}: ESKF pos {:.3} mm vel {:.2} mm/s att {:.3} deg | DIFF pos {:.3} mm vel {:.2} mm/s att {:.3} deg",
            e.pos_m * 1e3, e.vel_mps * 1e3, e.att_deg, d.pos_m * 1e3, d.vel_mps * 1e3, d.att_deg
        );
        table.push((e, d));
    }
    for (e, d) in &table {
        assert!(e.pos_m < 2e-3, "position RMS {} m", e.pos_m);
        assert!(e.vel_mps < 2e-2, "velocity RMS {} m/s", e.vel_mps);
        assert!(e.att_deg < 0.5, "attitude RMS {} deg", e.att_deg);
        assert!(
            e.vel_mps * 3.0 < d.vel_mps,
            "ESKF {} vs differentiation {}",
            e.vel_mps,
            d.vel_mps
        );
    }
}

#[test]
fn biases_are_estimated() {
    let sp = SensorParams::default();
    let (e, _) = run_counters(&sp, 21, 30.0, &EstimatorParams::default(), |_, _| {});
    // The truth at the end of the run, from an identical sensor instance.
    let mut s = incline_sim::sensors::Sensors::new(&sp, 21);
    let steps = (30.0 * 1e9 / STEP_NS as f64) as u64;
    for k in 0..=steps {
        s.update(
            k * STEP_NS,
            &sensor_truth(&truth_at((k * STEP_NS) as f64 * 1e-9)),
        );
    }
    let est = e.estimate();
    let bg = nalgebra::Vector3::from(est.gyro_bias_radps) - s.gyro_bias_body_radps();
    let ba = nalgebra::Vector3::from(est.accel_bias_mps2) - s.accel_bias_body_mps2();
    eprintln!("bias errors: gyro {bg:?} accel {ba:?}");
    assert!(
        bg.norm() < 0.2 * s.gyro_bias_body_radps().norm(),
        "gyro bias error {bg}"
    );
    assert!(
        ba.norm() < 0.3 * s.accel_bias_body_mps2().norm(),
        "accel bias error {ba}"
    );
}

#[test]
fn latency_compensation_beats_applying_frames_as_if_current() {
    for latency_s in [0.005, 0.02] {
        let sp = SensorParams {
            mocap_latency_s: latency_s,
            ..SensorParams::default()
        };
        let on = EstimatorParams::default();
        let off = EstimatorParams {
            latency_compensation: false,
            ..EstimatorParams::default()
        };
        let (errs, _) = run(&sp, 31, 15.0, &[on, off], |_, _| {});
        let a = rms(errs[0].iter().filter(|e| e.time_s > WARMUP_S));
        let b = rms(errs[1].iter().filter(|e| e.time_s > WARMUP_S));
        eprintln!(
            "latency {latency_s} s: compensated pos {:.3} mm vel {:.2} mm/s | uncompensated pos {:.3} mm vel {:.2} mm/s",
            a.pos_m * 1e3, a.vel_mps * 1e3, b.pos_m * 1e3, b.vel_mps * 1e3
        );
        assert!(a.pos_m < 2e-3, "compensated position RMS {}", a.pos_m);
        assert!(
            a.pos_m * 1.5 < b.pos_m,
            "compensated {} vs uncompensated {}",
            a.pos_m,
            b.pos_m
        );
    }
}

#[test]
fn eskf_beats_the_best_tuned_differentiation_filter_threefold_in_velocity() {
    let eskf = EstimatorParams::default();
    let mut params = vec![eskf];
    let tcs = [0.0, 0.005, 0.01, 0.015, 0.025, 0.04, 0.06];
    for tc in tcs {
        params.push(EstimatorParams {
            mode: EstimatorMode::Differentiation,
            diff_velocity_time_constant_s: tc,
            ..EstimatorParams::default()
        });
    }
    let (errs, _) = run(&SensorParams::default(), 14, 15.0, &params, |_, _| {});
    let e = rms(errs[0].iter().filter(|e| e.time_s > WARMUP_S));
    let best = errs[1..]
        .iter()
        .zip(tcs)
        .map(|(er, tc)| (rms(er.iter().filter(|e| e.time_s > WARMUP_S)).vel_mps, tc))
        .inspect(|(v, tc)| eprintln!("differentiation tc {tc} s: vel RMS {:.2} mm/s", v * 1e3))
        .fold((f64::INFINITY, 0.0), |a, b| if b.0 < a.0 { b } else { a });
    eprintln!(
        "ESKF vel RMS {:.2} mm/s, best differentiation {:.2} mm/s (tc {} s)",
        e.vel_mps * 1e3,
        best.0 * 1e3,
        best.1
    );
    assert!(e.vel_mps * 3.0 < best.0);
}
