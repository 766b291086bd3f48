//! Robustness of the ESKF: mocap dropouts, outliers, non-finite and out-of-order input.

mod common;
use common::*;
use incline_estimator::EstimatorParams;
use incline_sim::sensors::SensorParams;

#[test]
fn half_second_dropout_coasts_flags_degraded_and_recovers() {
    let sp = SensorParams {
        mocap_dropouts_s: vec![[10.0, 0.5]],
        ..SensorParams::default()
    };
    let (errs, outs) = run(&sp, 41, 14.0, &[EstimatorParams::default()], |_, _| {});
    let (errs, outs) = (&errs[0], &outs[0]);
    let at = |t: f64| {
        outs.iter()
            .position(|o| o.header.sample_time_ns as f64 * 1e-9 >= t)
            .unwrap()
    };
    // Not degraded before the dropout, nor within its timeout; degraded after it.
    assert!(outs[at(3.0)..at(10.0)].iter().all(|o| o.degraded == 0));
    assert_eq!(outs[at(10.05)].degraded, 0);
    assert!(outs[at(10.12)..at(10.5)].iter().all(|o| o.degraded == 1));
    // The position covariance grows while coasting.
    assert!(outs[at(10.49)].covariance_diag[0] > 10.0 * outs[at(9.9)].covariance_diag[0]);
    // Coasting stays bounded (a few mm after 0.5 s on the IMU alone).
    let during = rms(errs[at(10.0)..at(10.5)].iter());
    eprintln!(
        "during dropout: max pos err {:.2} mm, vel rms {:.2} mm/s",
        during.max_pos_m * 1e3,
        during.vel_mps * 1e3
    );
    assert!(
        during.max_pos_m < 0.02,
        "coasting error {} m",
        during.max_pos_m
    );
    // Recovery: the flag clears once frames are back, accuracy returns.
    assert!(outs[at(10.52)..].iter().all(|o| o.degraded == 0));
    let after = rms(errs[at(11.0)..].iter());
    eprintln!("after dropout: pos rms {:.3} mm", after.pos_m * 1e3);
    assert!(after.pos_m < 2e-3 && after.vel_mps < 2e-2);
}

#[test]
fn outliers_are_gated_and_counted_without_hurting_accuracy() {
    let sp = SensorParams {
        mocap_outlier_probability: 0.03,
        ..SensorParams::default()
    };
    let gated = EstimatorParams::default();
    let (est, errs) = run_counters(&sp, 51, 20.0, &gated, |_, _| {});
    let c = est.counters();
    let r = rms(errs.iter().filter(|e| e.time_s > 3.0));
    eprintln!("counters {c:?}, pos rms {:.3} mm", r.pos_m * 1e3);
    // About 3 % of 2400 frames are outliers; every one is far outside the gate.
    assert!(
        c.gated_outliers >= 40 && c.gated_outliers <= 110,
        "gated {}",
        c.gated_outliers
    );
    assert_eq!(c.resets, 0);
    assert!(r.pos_m < 2e-3 && r.vel_mps < 2e-2 && r.att_deg < 0.5);
    // The same data without a gate is clearly worse.
    let ungated = EstimatorParams {
        gate_chi2: 1e12,
        ..EstimatorParams::default()
    };
    let (_, errs) = run_counters(&sp, 51, 20.0, &ungated, |_, _| {});
    let u = rms(errs.iter().filter(|e| e.time_s > 3.0));
    assert!(
        u.pos_m > 3.0 * r.pos_m,
        "ungated {} vs gated {}",
        u.pos_m,
        r.pos_m
    );
}

#[test]
fn gated_count_matches_the_injected_outliers() {
    let sp = SensorParams {
        mocap_outlier_probability: 0.05,
        ..SensorParams::default()
    };
    let mut sensors = incline_sim::sensors::Sensors::new(&sp, 52);
    let mut est = incline_estimator::Estimator::new(&EstimatorParams::default(), tether());
    for k in 0..=(10.0e9 as u64 / STEP_NS) {
        let t_ns = k * STEP_NS;
        let out = sensors.update(t_ns, &sensor_truth(&truth_at(t_ns as f64 * 1e-9)));
        feed(&mut est, out.mocap.as_ref(), out.imu.as_ref());
    }
    let gated = est.counters().gated_outliers as i64;
    let injected = sensors.outliers_injected() as i64;
    // Allow a handful of true frames in the 0.1 % tail of the gate.
    assert!(
        gated >= injected - 1 && gated <= injected + 5,
        "gated {gated}, injected {injected}"
    );
}

#[test]
fn non_finite_input_is_rejected_counted_and_never_propagated() {
    let (mut bad_imu, mut bad_mocap, mut n_imu, mut n_mocap) = (0u64, 0u64, 0u64, 0u64);
    let (est, errs) = run_counters(
        &SensorParams::default(),
        61,
        10.0,
        &EstimatorParams::default(),
        |_, out| {
            if let Some(imu) = out.imu.as_mut() {
                n_imu += 1;
                if n_imu % 50 == 0 {
                    imu.gyro_body_radps[1] = f64::NAN;
                    bad_imu += 1;
                } else if n_imu % 77 == 0 {
                    imu.accel_body_mps2[2] = f64::INFINITY;
                    bad_imu += 1;
                }
            }
            if let Some(m) = out.mocap.as_mut() {
                n_mocap += 1;
                if n_mocap % 20 == 0 {
                    m.pos_world_m[0] = f64::NAN;
                    bad_mocap += 1;
                } else if n_mocap % 31 == 0 {
                    m.quat_world_from_body = [0.0; 4];
                    bad_mocap += 1;
                }
            }
        },
    );
    let c = est.counters();
    assert_eq!(c.rejected_nonfinite, bad_imu + bad_mocap);
    let s = est.estimate();
    assert!(s
        .pos_world_m
        .iter()
        .chain(&s.vel_world_mps)
        .chain(&s.covariance_diag)
        .all(|x| x.is_finite()));
    let r = rms(errs.iter().filter(|e| e.time_s > 3.0));
    assert!(r.pos_m < 2e-3 && r.vel_mps < 2e-2, "{r:?}");
}

#[test]
fn out_of_order_input_is_dropped() {
    let mut est = incline_estimator::Estimator::new(&EstimatorParams::default(), tether());
    let mut sensors = incline_sim::sensors::Sensors::new(&SensorParams::default(), 71);
    let (mut last_imu, mut last_mocap) = (None, None);
    for k in 0..=(2.0e9 as u64 / STEP_NS) {
        let t_ns = k * STEP_NS;
        let out = sensors.update(t_ns, &sensor_truth(&truth_at(t_ns as f64 * 1e-9)));
        feed(&mut est, out.mocap.as_ref(), out.imu.as_ref());
        last_imu = out.imu.or(last_imu);
        last_mocap = out.mocap.or(last_mocap);
    }
    let before = est.counters();
    let estimate = est.estimate();
    est.on_imu(&last_imu.unwrap());
    est.on_mocap(&last_mocap.unwrap());
    assert_eq!(
        est.counters().rejected_out_of_order,
        before.rejected_out_of_order + 2
    );
    assert_eq!(est.estimate(), estimate);
}

#[test]
fn persistent_disagreement_reinitializes_from_the_mocap() {
    // At 6 s the mocap origin jumps by 0.3 m (e.g. the system was re-calibrated).
    let jump = 0.3;
    let (est, errs) = run_counters(
        &SensorParams::default(),
        81,
        9.0,
        &EstimatorParams::default(),
        |_, out| {
            if let Some(m) = out.mocap.as_mut() {
                if m.header.sample_time_ns >= 6_000_000_000 {
                    m.pos_world_m[0] += jump;
                }
            }
        },
    );
    assert_eq!(est.counters().resets, 1);
    // The estimate follows the (shifted) mocap again.
    let last = errs.last().unwrap();
    let shifted = (last.pos_m - jump).abs();
    assert!(
        shifted < 5e-3,
        "estimate is {} m from the truth",
        last.pos_m
    );
}
