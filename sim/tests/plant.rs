//! Behaviour of the plant: equilibria from the analysis hold, energy never grows, a
//! vehicle resting on the slope stays put.

use incline_controller::analysis::analyze;
use incline_runtime::model::{SlopeParams, TetherParams, VehicleParams};
use incline_sim::{PhysicsParams, Plant, PlantParams, PlantState, RotorSegment};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

fn hover_plant(
    vehicle: VehicleParams,
    slope: SlopeParams,
    tether: TetherParams,
    point: Vector3<f64>,
) -> (Plant, f64) {
    let a = analyze(&vehicle, &slope, &tether, point).unwrap();
    let physics = PhysicsParams::default();
    // Stretch the cable so that the spring carries exactly the reported tension; the
    // anchor moves back by the stretch so the feet stay where the analysis put them.
    let stretch = a.tension_n / physics.tether_stiffness_npm;
    let pos = a.touchdown_pos_world_m + 1e-6 * a.frames.z_s();
    let anchor = pos - (tether.length_m + stretch) * a.link_dir_world;
    let z_r = -a.frames.z_s();
    let x = (Vector3::x() - z_r * z_r.x)
        .try_normalize(1e-9)
        .unwrap_or_else(Vector3::y);
    let y = z_r.cross(&x);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z_r]));
    let w = (a.thrust_n / 4.0 / vehicle.thrust_coeff).sqrt();
    let state = PlantState::at_rest(pos, UnitQuaternion::from_rotation_matrix(&r), [w; 4]);
    let params = PlantParams {
        vehicle,
        slope,
        tether,
        physics,
        anchor_world_m: anchor,
        plane_point_world_m: point,
        tethered: true,
    };
    (Plant::new(params, state), a.tension_n)
}

#[test]
fn reported_inclined_hover_is_an_equilibrium_of_the_plant() {
    let cases = [
        (0.0, 0.0, 1.0, 0.20, 0.0487, 1.0),
        (15.0, 0.0, 1.0, 0.20, 0.0487, 1.0),
        (30.0, 0.0, 1.0, 0.20, 0.0487, 1.0),
        (30.0, 135.0, 1.5, 0.25, 0.0, 1.7),
        (45.0, -60.0, 0.8, 0.15, 0.1, 0.7),
        (60.0, 250.0, 1.2, 0.20, 0.3, 2.5),
        (60.0, 10.0, 1.0, 0.10, 0.05, 1.0),
    ];
    for (tilt, az, l, h_r, h_a, m) in cases {
        let vehicle = VehicleParams {
            mass_kg: m,
            lander_height_m: h_r,
            max_rotor_thrust_n: 12.0,
            ..Default::default()
        };
        let slope = SlopeParams {
            tilt_deg: tilt,
            azimuth_deg: az,
            ..Default::default()
        };
        let tether = TetherParams {
            length_m: l,
            anchor_height_m: h_a,
        };
        let (plant, tension) = hover_plant(vehicle, slope, tether, Vector3::new(0.3, -0.2, 0.1));
        let (f, _) = plant.evaluate(&plant.state);
        assert!(
            f.accel_world_mps2.norm() < 1e-6,
            "tilt {tilt} az {az}: p̈ = {:?}",
            f.accel_world_mps2
        );
        assert!(f.ang_accel_body_radps2.norm() < 1e-6);
        assert!((f.tension_n - tension).abs() < 1e-9);
        assert_eq!(f.contacts, 0, "inclined hover is just above the slope");
    }
}

#[test]
fn energy_never_grows_while_swinging_on_the_tether_and_hitting_the_slope() {
    // Motors off, released from a stretched, moving state: the vehicle swings, the
    // cable goes slack and taut, the feet hit the slope. With damped springs the
    // mechanical energy may only fall.
    let (mut plant, _) = hover_plant(
        VehicleParams::default(),
        SlopeParams::default(),
        TetherParams::default(),
        Vector3::zeros(),
    );
    plant.state.pos_world_m += Vector3::new(0.0, 0.05, 0.2);
    plant.state.vel_world_mps = Vector3::new(0.3, 1.0, 0.5);
    plant.state.rate_body_radps = Vector3::new(1.0, -2.0, 0.5);
    plant.state.rotor_speed_radps = [0.0; 4];
    // Symplectic Euler conserves a nearby energy, so the measured energy may wobble
    // by O(dt) around a falling trend, but never climb above where it started.
    let e0 = plant.energy_j();
    let mut touched = false;
    for _ in 0..(5.0 / plant.params().physics.dt_s) as usize {
        plant.step(&[0.0; 4], false);
        let e = plant.energy_j();
        assert!(
            e <= e0 + 1e-3 * e0.abs().max(1.0),
            "energy grew from {e0} to {e}"
        );
        touched |= plant.forces().contacts > 0;
    }
    assert!(touched, "the swing reached the slope");
    assert!(plant.energy_j() < e0 - 0.5, "damping dissipated the impact");
}

#[test]
fn vehicle_resting_on_the_slope_held_by_the_tether_does_not_slide_even_without_friction() {
    for mu in [0.0, 0.5] {
        let slope = SlopeParams {
            friction: mu,
            ..Default::default()
        };
        let (mut plant, _) = hover_plant(
            VehicleParams::default(),
            slope,
            TetherParams::default(),
            Vector3::zeros(),
        );
        plant.state.rotor_speed_radps = [0.0; 4];
        // Let it settle onto the feet, then watch 3 s.
        for _ in 0..4000 {
            plant.step(&[0.0; 4], false);
        }
        let p0 = plant.state.pos_world_m;
        let mut worst: f64 = 0.0;
        for _ in 0..12000 {
            plant.step(&[0.0; 4], false);
            worst = worst.max((plant.state.pos_world_m - p0).norm());
            assert_eq!(plant.forces().contacts, 4);
        }
        assert!(worst < 1e-4, "μ = {mu}: moved {worst} m");
    }
}

#[test]
fn without_the_tether_a_frictionless_slope_lets_the_vehicle_slide() {
    // The free-flight method's failure (Sec. IV-A): nothing holds it.
    let slope = SlopeParams {
        friction: 0.0,
        ..Default::default()
    };
    let (mut plant, _) = hover_plant(
        VehicleParams::default(),
        slope,
        TetherParams::default(),
        Vector3::zeros(),
    );
    plant.set_tethered(false);
    plant.state.rotor_speed_radps = [0.0; 4];
    let p0 = plant.state.pos_world_m;
    for _ in 0..8000 {
        plant.step(&[0.0; 4], false);
    }
    assert!((plant.state.pos_world_m - p0).norm() > 0.5);
}

#[test]
fn friction_above_the_slope_tangent_holds_an_untethered_vehicle() {
    let slope = SlopeParams {
        friction: 0.7,
        ..Default::default()
    };
    let (mut plant, _) = hover_plant(
        VehicleParams::default(),
        slope,
        TetherParams::default(),
        Vector3::zeros(),
    );
    plant.set_tethered(false);
    plant.state.rotor_speed_radps = [0.0; 4];
    for _ in 0..4000 {
        plant.step(&[0.0; 4], false);
    }
    let p0 = plant.state.pos_world_m;
    for _ in 0..8000 {
        plant.step(&[0.0; 4], false);
    }
    assert!((plant.state.pos_world_m - p0).norm() < 1e-4);
}

#[test]
fn rotors_follow_a_first_order_lag_within_limits() {
    let v = VehicleParams::default();
    let (mut plant, _) = hover_plant(
        v.clone(),
        SlopeParams::default(),
        TetherParams::default(),
        Vector3::zeros(),
    );
    plant.state.rotor_speed_radps = [200.0; 4];
    let dt = plant.params().physics.dt_s;
    let steps = (v.motor_time_constant_s / dt).round() as usize;
    for _ in 0..steps {
        plant.step(&[400.0; 4], true);
    }
    // After one time constant: 63.2% of the step.
    let w = plant.state.rotor_speed_radps[0];
    assert!(
        (w - (200.0 + 200.0 * (1.0 - (-1f64).exp()))).abs() < 0.5,
        "{w}"
    );
    for _ in 0..2000 {
        plant.step(&[1e4, f64::NAN, -5.0, 300.0], true);
    }
    let s = plant.state.rotor_speed_radps;
    assert!((s[0] - v.max_speed_radps()).abs() < 1e-6);
    assert!(
        (s[1] - v.idle_speed_radps).abs() < 1e-6,
        "non-finite command goes to idle"
    );
    assert!((s[2] - v.idle_speed_radps).abs() < 1e-6);
}

#[test]
fn a_command_switched_inside_a_step_lags_exactly_from_its_instant() {
    let v = VehicleParams::default();
    let make = || {
        let (mut p, _) = hover_plant(
            v.clone(),
            SlopeParams::default(),
            TetherParams::default(),
            Vector3::zeros(),
        );
        p.state.rotor_speed_radps = [300.0; 4];
        p
    };
    let dt = make().params().physics.dt_s;
    let tau = v.motor_time_constant_s;
    let (w0, c1, c2, f) = (300.0, 250.0, 420.0, 0.3);
    // ω(t) of the first-order lag under c1 for f·dt, then c2 for (1 − f)·dt.
    let w_half = c1 + (w0 - c1) * (-f * dt / tau).exp();
    let want = c2 + (w_half - c2) * (-(1.0 - f) * dt / tau).exp();
    let mut split = make();
    let seg = |c: f64, fraction: f64| RotorSegment {
        rotor_cmd_radps: [c; 4],
        armed: true,
        fraction,
    };
    split.step_segments(&[seg(c1, f), seg(c2, 1.0 - f)]);
    let got = split.state.rotor_speed_radps[0];
    assert!((got - want).abs() < 1e-9, "{got} vs {want}");
    // Not what either whole-step command gives: the switch instant matters.
    for c in [c1, c2] {
        let mut whole = make();
        whole.step(&[c; 4], true);
        assert!((whole.state.rotor_speed_radps[0] - want).abs() > 0.1);
    }
    // One whole segment is bitwise the plain step; the body sees the same start.
    let (mut a, mut b) = (make(), make());
    a.step(&[c2; 4], true);
    b.step_segments(&[seg(c2, 1.0)]);
    assert_eq!(a.state, b.state);
    // Three pieces compose (a switch back and forth) and disarming stops the target.
    let mut three = make();
    three.step_segments(&[
        seg(c1, 0.25),
        RotorSegment {
            armed: false,
            ..seg(c2, 0.5)
        },
        seg(c2, 0.25),
    ]);
    let q = |w: f64, c: f64, frac: f64| c + (w - c) * (-frac * dt / tau).exp();
    let want3 = q(q(q(w0, c1, 0.25), 0.0, 0.5), c2, 0.25);
    assert!((three.state.rotor_speed_radps[3] - want3).abs() < 1e-9);
}

/// A level vehicle hovering with its hanging hook at `hook_rel` from the anchor bar.
fn hanging_hook_plant(hook_rel: Vector3<f64>) -> Plant {
    let vehicle = VehicleParams::default();
    let tether = TetherParams::default();
    let anchor = Vector3::new(0.0, 0.0, 1.0);
    // Attachment at the CoM by default: the hook hangs l below the vehicle.
    let pos = anchor + hook_rel + tether.length_m * Vector3::z();
    let w = (vehicle.mass_kg * 9.81 / 4.0 / vehicle.thrust_coeff).sqrt();
    // Level: body z (opposite to the thrust) points down.
    let level = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(
        Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)),
    ));
    let params = PlantParams {
        vehicle,
        slope: SlopeParams::default(),
        tether,
        physics: PhysicsParams::default(),
        anchor_world_m: anchor,
        // The slope far below: no contact.
        plane_point_world_m: Vector3::new(0.0, 0.0, -5.0),
        tethered: true,
    };
    let mut plant = Plant::new(params, PlantState::at_rest(pos, level, [w; 4]));
    plant.arm_hook(0.03);
    plant
}

#[test]
fn the_hanging_cable_catches_the_bar_only_when_swept_across_it_from_above() {
    let cases = [
        // (hook relative to the bar, caught)
        (Vector3::new(0.0, 0.0, -0.02), true),
        (Vector3::new(0.02, 0.3, -0.5), true),
        (Vector3::new(0.0, 0.0, 0.02), false),
        (Vector3::new(0.10, 0.0, -0.02), false),
        (Vector3::new(0.0, 0.0, -1.2), false),
    ];
    for (rel, caught) in cases {
        let mut plant = hanging_hook_plant(rel);
        assert!(!plant.hooked());
        let w = plant.state.rotor_speed_radps;
        for _ in 0..4 {
            plant.step(&w, true);
        }
        assert_eq!(plant.hooked(), caught, "hook at {rel:?}");
        // A caught cable is slack: the vehicle is less than l above the bar.
        assert!(plant.forces().tension_n.abs() < 1e-9, "hook at {rel:?}");
    }
}

#[test]
fn ground_effect_follows_cheeseman_bennett_and_is_off_by_default() {
    use incline_sim::plant::ground_effect_gain;
    // 10-inch rotor 0.2 m above the ground: +2.6 %; negligible far away; held finite
    // at and below the model's pole.
    let g = ground_effect_gain(0.127, 0.2);
    assert!((g - 1.0259).abs() < 1e-4, "{g}");
    assert!(ground_effect_gain(0.127, 5.0) - 1.0 < 1e-4);
    assert!((ground_effect_gain(0.127, 0.0) - 4.0 / 3.0).abs() < 1e-12);
    assert!(ground_effect_gain(0.127, 0.1) > g);

    // In the plant: the same rotor speeds give more thrust near the slope, by the
    // gain at each hub's height (level vehicle on a level plane: all hubs at h_R).
    let vehicle = VehicleParams::default();
    let slope = SlopeParams {
        tilt_deg: 0.0,
        ..Default::default()
    };
    let (mut plant, _) = hover_plant(
        vehicle.clone(),
        slope.clone(),
        TetherParams::default(),
        Vector3::zeros(),
    );
    let off = plant.evaluate(&plant.state).0.thrust_n;
    assert!(!PhysicsParams::default().ground_effect);
    let mut params = plant.params().clone();
    params.physics.ground_effect = true;
    plant = Plant::new(params, plant.state);
    let on = plant.evaluate(&plant.state).0.thrust_n;
    let h = plant.state.pos_world_m.z;
    let expected = ground_effect_gain(0.127, h);
    assert!(
        (on / off - expected).abs() < 1e-9,
        "{on} / {off} vs {expected} at {h} m"
    );
    assert!(on > off * 1.02);
}
