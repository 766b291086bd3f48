//! Garbage sensor samples interleaved with a real stream never make the estimate
//! non-finite: rejected and counted, and the filter keeps tracking (issue 8).

use incline_estimator::{Estimator, EstimatorParams, TetherModel};
use incline_runtime::model::SlopeFrames;
use incline_runtime::msg::{Header, ImuSample, MocapPose};
use nalgebra::{Matrix3, Vector3};
use proptest::prelude::*;

fn wild() -> impl Strategy<Value = f64> {
    prop_oneof![
        3 => -50.0..50.0f64,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(1e308),
        1 => any::<f64>(),
    ]
}

fn estimator() -> Estimator {
    let f = SlopeFrames::new(30f64.to_radians(), 0.0);
    Estimator::new(
        &EstimatorParams::default(),
        TetherModel {
            anchor_world_m: Vector3::new(-0.83, 0.0, 0.54),
            world_from_anchor: f.world_from_anchor,
            length_m: 1.0,
            mass_kg: 1.0,
            thrust_coeff: 1.6465e-5,
        },
    )
}

fn finite(e: &incline_runtime::msg::StateEstimate) -> bool {
    e.pos_world_m
        .iter()
        .chain(&e.vel_world_mps)
        .chain(&e.quat_world_from_body)
        .chain(&e.rate_body_radps)
        .all(|v| v.is_finite())
        && e.tension_n.is_finite()
        && e.covariance_diag.iter().all(|v| v.is_finite())
}

/// A vehicle at rest, level: the real stream.
fn imu(t_ns: u64) -> ImuSample {
    ImuSample {
        header: Header {
            sample_time_ns: t_ns,
            ..Default::default()
        },
        gyro_body_radps: [0.0; 3],
        // Specific force of a vehicle at rest with z_R down: −g along body z... R = diag(1,-1,-1).
        accel_body_mps2: (Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)).transpose()
            * Vector3::new(0.0, 0.0, 9.81))
        .into(),
    }
}

fn mocap(t_ns: u64) -> MocapPose {
    MocapPose {
        header: Header {
            sample_time_ns: t_ns,
            publish_time_ns: t_ns,
            ..Default::default()
        },
        pos_world_m: [0.1, 0.0, 1.0],
        // diag(1,-1,-1) = rotation by π about x: q = [0, 1, 0, 0].
        quat_world_from_body: [0.0, 1.0, 0.0, 0.0],
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, rng_seed: proptest::test_runner::RngSeed::Fixed(5), ..ProptestConfig::default() })]

    #[test]
    fn garbage_samples_are_rejected_and_the_estimate_stays_finite(
        bad_imu in proptest::collection::vec(wild(), 6),
        bad_pose in proptest::collection::vec(wild(), 7),
        bad_speeds in proptest::collection::vec(wild(), 4),
        at in 50u64..400,
    ) {
        let mut e = estimator();
        for k in 0..500u64 {
            let t = k * 2_000_000;
            e.on_imu(&imu(t));
            if k % 4 == 0 {
                e.on_mocap(&mocap(t));
            }
            if k == at {
                let mut i = imu(t + 1_000_000);
                i.gyro_body_radps = [bad_imu[0], bad_imu[1], bad_imu[2]];
                i.accel_body_mps2 = [bad_imu[3], bad_imu[4], bad_imu[5]];
                e.on_imu(&i);
                let mut m = mocap(t + 1_000_000);
                m.pos_world_m = [bad_pose[0], bad_pose[1], bad_pose[2]];
                m.quat_world_from_body = [bad_pose[3], bad_pose[4], bad_pose[5], bad_pose[6]];
                e.on_mocap(&m);
                e.on_motor_speeds(&[bad_speeds[0], bad_speeds[1], bad_speeds[2], bad_speeds[3]]);
            }
            let est = e.estimate();
            prop_assert!(finite(&est), "non-finite estimate at step {}", k);
        }
        // Still tracking the true pose at the end.
        let est = e.estimate();
        let p = Vector3::from(est.pos_world_m);
        prop_assert!((p - Vector3::new(0.1, 0.0, 1.0)).norm() < 0.01, "drifted to {:?}", p);
    }
}
