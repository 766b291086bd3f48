//! Non-finite or absurd states never reach a motor: whatever the controller is fed,
//! its rotor speeds are finite and within the rotor limits (issue 8).

use incline_controller::{Controller, ControllerParams, LandingParams, Scenario, VehicleState};
use incline_runtime::model::{SlopeParams, TetherParams, VehicleParams};
use nalgebra::{Matrix3, Rotation3, Vector3};
use proptest::prelude::*;

fn controller(scenario: Scenario) -> Controller {
    Controller::new(
        &VehicleParams::default(),
        &SlopeParams::default(),
        &TetherParams::default(),
        &LandingParams::default(),
        &ControllerParams::default(),
        scenario,
    )
    .unwrap()
}

/// Any f64, weighted toward the troublesome ones.
fn wild() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -10.0..10.0f64,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(1e300),
        1 => Just(-1e300),
        1 => Just(0.0),
        1 => any::<f64>(),
    ]
}

fn state(t_s: f64, v: &[f64]) -> VehicleState {
    VehicleState {
        t_s,
        pos_world_m: Vector3::new(v[0], v[1], v[2]),
        vel_world_mps: Vector3::new(v[3], v[4], v[5]),
        world_from_body: Matrix3::from_iterator(v[6..15].iter().cloned()),
        rate_body_radps: Vector3::new(v[15], v[16], v[17]),
    }
}

fn assert_safe(out: &incline_controller::ControlOutput) {
    let w_max = VehicleParams::default().max_speed_radps();
    for w in out.rotor_speed_radps {
        assert!(
            w.is_finite() && (0.0..=w_max + 1e-9).contains(&w),
            "rotor speed {w}"
        );
    }
    if !out.armed {
        assert_eq!(out.rotor_speed_radps, [0.0; 4]);
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, rng_seed: proptest::test_runner::RngSeed::Fixed(8), ..ProptestConfig::default() })]

    #[test]
    fn garbage_states_never_give_non_finite_or_out_of_range_speeds(
        values in proptest::collection::vec(wild(), 18),
        t in wild(),
    ) {
        for scenario in [Scenario::Landing, Scenario::Full, Scenario::Takeoff] {
            let mut c = controller(scenario);
            assert_safe(&c.step(&state(t, &values)));
        }
    }

    #[test]
    fn a_garbage_state_in_the_middle_of_a_flight_is_rejected_and_counted(
        values in proptest::collection::vec(wild(), 18),
    ) {
        let mut c = controller(Scenario::Landing);
        let hover = c.hover_output();
        let (_, pos, r, _) = incline_controller::mission::tethered_hover(c.model(), hover[0], 4.0, hover[3]);
        let good = VehicleState { t_s: 0.0, pos_world_m: pos, vel_world_mps: Vector3::zeros(), world_from_body: r, rate_body_radps: Vector3::zeros() };
        for k in 0..50 {
            assert_safe(&c.step(&VehicleState { t_s: k as f64 * 0.002, ..good }));
        }
        let bad = state(0.1, &values);
        let finite = values.iter().all(|v| v.is_finite());
        let before = c.rejected_nonfinite();
        let out = c.step(&bad);
        assert_safe(&out);
        if !finite {
            prop_assert_eq!(c.rejected_nonfinite(), before + 1);
        }
    }
}

#[test]
fn absurd_but_finite_states_stay_within_rotor_limits() {
    // Upside down, spinning, far away, very fast: saturated, never out of range.
    let mut c = controller(Scenario::Landing);
    let r = *Rotation3::from_euler_angles(3.1, 0.0, 0.0).matrix();
    for k in 0..200 {
        let s = VehicleState {
            t_s: k as f64 * 0.002,
            pos_world_m: Vector3::new(40.0, -30.0, 100.0),
            vel_world_mps: Vector3::new(50.0, 0.0, -80.0),
            world_from_body: r,
            rate_body_radps: Vector3::new(30.0, -30.0, 60.0),
        };
        assert_safe(&c.step(&s));
    }
}
