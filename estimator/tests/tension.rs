//! Tether outputs on a static tethered hover built by hand: the paper's inclined
//! hovering on a 30° slope (docs/design.md §3), with the thrust and tension of the force balance.

use incline_estimator::{Estimator, EstimatorParams, TetherModel};
use incline_runtime::model::{SlopeFrames, GRAVITY_MPS2};
use incline_runtime::msg::{Header, ImuSample, MocapPose};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

struct Hover {
    tether: TetherModel,
    pos_world_m: Vector3<f64>,
    world_from_body: UnitQuaternion<f64>,
    tension_n: f64,
    thrust_n: f64,
    phi_rad: f64,
}

/// Inclined hover of docs/design.md §3 (eq. 12): d̃ = sqrt(1 − k²) x_S + k z_S, z_R = −z_S.
fn inclined_hover(distance_scale: f64) -> Hover {
    let frames = SlopeFrames::new(30f64.to_radians(), 0.0);
    let (x_s, y_s, z_s) = (frames.x_s(), frames.y_s(), frames.z_s());
    let (l, h_r, h_a, m): (f64, f64, f64, f64) = (1.0, 0.20, 0.0487, 1.0);
    let k = (h_r - h_a) / l;
    let d = x_s * (1.0 - k * k).sqrt() + z_s * k;
    let anchor = Vector3::new(0.3, -0.2, 0.1);
    let z_w = Vector3::z();
    let tension = -m * GRAVITY_MPS2 * x_s.dot(&z_w) / x_s.dot(&d);
    let thrust = m * GRAVITY_MPS2 * z_s.dot(&z_w) + tension * z_s.dot(&d);
    // Force balance at rest: −m g z_W − f_R z_R − f_L d = 0 with z_R = −z_S.
    let z_r = -z_s;
    assert!((-(z_w * m * GRAVITY_MPS2) - z_r * thrust - d * tension).norm() < 1e-12);
    let y_r = -y_s;
    let x_r = y_r.cross(&z_r);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x_r, y_r, z_r]));
    let d_a = frames.world_from_anchor.transpose() * d;
    Hover {
        tether: TetherModel {
            anchor_world_m: anchor,
            world_from_anchor: frames.world_from_anchor,
            length_m: l,
            mass_kg: m,
            thrust_coeff: 1.6465e-5,
        },
        pos_world_m: anchor + d * l * distance_scale,
        world_from_body: UnitQuaternion::from_rotation_matrix(&r),
        tension_n: tension,
        thrust_n: thrust,
        phi_rad: d_a.z.atan2(d_a.x),
    }
}

/// Feeds `seconds` of exact (noise-free) mocap and IMU data of the static hover.
fn hover_estimator(h: &Hover, params: &EstimatorParams, seconds: f64) -> Estimator {
    let mut est = Estimator::new(params, h.tether);
    let w = (h.thrust_n / (4.0 * h.tether.thrust_coeff)).sqrt();
    est.on_motor_speeds(&[w; 4]);
    let f_body = h.world_from_body.inverse() * (Vector3::z() * GRAVITY_MPS2);
    let q = h.world_from_body.quaternion();
    for k in 0..=(seconds * 1000.0) as u64 {
        let t_ns = k * 1_000_000;
        if k % 8 == 0 {
            est.on_mocap(&MocapPose {
                header: Header {
                    sample_time_ns: t_ns,
                    publish_time_ns: t_ns,
                    seq: k + 1,
                },
                pos_world_m: h.pos_world_m.into(),
                quat_world_from_body: [q.w, q.i, q.j, q.k],
            });
        }
        if k % 2 == 1 {
            est.on_imu(&ImuSample {
                header: Header {
                    sample_time_ns: t_ns,
                    publish_time_ns: t_ns,
                    seq: k,
                },
                gyro_body_radps: [0.0; 3],
                accel_body_mps2: f_body.into(),
            });
        }
    }
    est
}

#[test]
fn static_inclined_hover_gives_the_nominal_tension_and_link_angles() {
    let h = inclined_hover(1.0);
    // docs/design.md §3 check values for the paper's experiment.
    assert!((h.tension_n - 4.96).abs() < 0.01 && (h.thrust_n - 9.25).abs() < 0.01);
    let est = hover_estimator(&h, &EstimatorParams::default(), 1.0);
    let s = est.estimate();
    assert!(
        (s.tension_n - h.tension_n).abs() < 0.01,
        "tension {} vs {}",
        s.tension_n,
        h.tension_n
    );
    assert!((s.link_angles_rad[0] - h.phi_rad).abs() < 1e-4);
    assert!((s.link_angles_rad[0].to_degrees() + 21.3).abs() < 0.1);
    assert!(s.link_angles_rad[1].abs() < 1e-4);
    assert!(s.link_rates_radps.iter().all(|r| r.abs() < 1e-3));
    assert_eq!(s.taut, 1);
    assert_eq!(s.degraded, 0);
}

#[test]
fn tension_follows_the_thrust_through_the_low_pass() {
    let h = inclined_hover(1.0);
    // The rotor lag is off here so that only the tension low-pass shapes the step.
    let params = EstimatorParams {
        motor_time_constant_s: 0.0,
        ..EstimatorParams::default()
    };
    let mut est = hover_estimator(&h, &params, 0.5);
    // Cut the thrust command by 1 N: the force balance now needs less tension.
    let w = ((h.thrust_n - 1.0) / (4.0 * h.tether.thrust_coeff)).sqrt();
    est.on_motor_speeds(&[w; 4]);
    let f_body: [f64; 3] = (h.world_from_body.inverse() * (Vector3::z() * GRAVITY_MPS2)).into();
    let t0 = est.estimate().header.sample_time_ns;
    let mut values = Vec::new();
    for k in 1..=100u64 {
        est.on_imu(&ImuSample {
            header: Header {
                sample_time_ns: t0 + k * 2_000_000,
                publish_time_ns: 0,
                seq: 0,
            },
            gyro_body_radps: [0.0; 3],
            accel_body_mps2: f_body,
        });
        values.push(est.estimate().tension_n);
    }
    // f̂_L = −d·(m a + f_R z_R): a thrust change Δf_R = −1 N changes it by +d·z_R.
    let z_r = h.world_from_body * Vector3::z();
    let d = (h.pos_world_m - h.tether.anchor_world_m).normalize();
    let want = h.tension_n + d.dot(&z_r) * 1.0;
    // After one time constant (20 ms = 10 samples) about 63 % of the step; settled after 0.2 s.
    let step = values[9] - h.tension_n;
    assert!(
        (step / (want - h.tension_n) - 0.63).abs() < 0.06,
        "after 20 ms: {}",
        values[9]
    );
    assert!(
        (values[99] - want).abs() < 1e-3,
        "settled {} vs {want}",
        values[99]
    );
}

#[test]
fn link_inside_the_sphere_is_slack() {
    let h = inclined_hover(0.97);
    let s = hover_estimator(&h, &EstimatorParams::default(), 0.3).estimate();
    assert_eq!(s.taut, 0);
}

#[test]
fn tension_estimate_with_sensor_noise_and_biases_stays_within_a_tenth_of_a_newton() {
    use incline_sim::sensors::{SensorParams, SensorTruth, Sensors};
    let h = inclined_hover(1.0);
    let mut sensors = Sensors::new(&SensorParams::default(), 91);
    let mut est = Estimator::new(&EstimatorParams::default(), h.tether);
    let w = (h.thrust_n / (4.0 * h.tether.thrust_coeff)).sqrt();
    est.on_motor_speeds(&[w; 4]);
    let truth = SensorTruth {
        pos_world_m: h.pos_world_m,
        world_from_body: h.world_from_body,
        rate_body_radps: Vector3::zeros(),
        accel_world_mps2: Vector3::zeros(),
    };
    let (mut sq, mut n) = (0.0, 0.0);
    for k in 0..=(20.0e9 as u64 / 200_000) {
        let t_ns = k * 200_000;
        let out = sensors.update(t_ns, &truth);
        if let Some(m) = out.mocap {
            est.on_mocap(&m);
        }
        if let Some(i) = out.imu {
            est.on_imu(&i);
            let s = est.estimate();
            if t_ns > 5_000_000_000 {
                sq += (s.tension_n - h.tension_n).powi(2);
                n += 1.0;
                assert_eq!(s.taut, 1);
            }
        }
    }
    let rms = (sq / n).sqrt();
    eprintln!("static tension RMS {rms:.4} N");
    assert!(rms < 0.1, "tension RMS {rms} N");
}

#[test]
fn tension_is_flagged_invalid_on_the_ground_with_the_motors_off_and_while_slack() {
    let h = inclined_hover(1.0);
    let mut est = hover_estimator(&h, &EstimatorParams::default(), 0.5);
    assert!(est.tension_valid(), "hovering on the taut link");
    assert!(
        est.unexplained_force_n() < 0.05,
        "{}",
        est.unexplained_force_n()
    );
    // Motors off, vehicle at rest on the slope: the accelerometer still reads g up,
    // so the ground carries what the thrust did; the tension estimate is meaningless.
    est.on_motor_speeds(&[0.0; 4]);
    let f_body: [f64; 3] = (h.world_from_body.inverse() * (Vector3::z() * GRAVITY_MPS2)).into();
    let t0 = est.estimate().header.sample_time_ns;
    let mut first_invalid_ms = None;
    for k in 1..=100u64 {
        est.on_imu(&ImuSample {
            header: Header {
                sample_time_ns: t0 + k * 2_000_000,
                publish_time_ns: 0,
                seq: 0,
            },
            gyro_body_radps: [0.0; 3],
            accel_body_mps2: f_body,
        });
        if !est.tension_valid() && first_invalid_ms.is_none() {
            first_invalid_ms = Some(k * 2);
        }
    }
    let ms = first_invalid_ms.expect("flagged invalid");
    assert!(ms <= 40, "flagged after {ms} ms");
    assert!(!est.tension_valid());
    assert!(
        est.unexplained_force_n() > 5.0,
        "{}",
        est.unexplained_force_n()
    );
    // Slack link: no tension to estimate.
    let slack = hover_estimator(&inclined_hover(0.97), &EstimatorParams::default(), 0.3);
    assert!(!slack.tension_valid());
}
