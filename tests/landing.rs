//! Closed-loop landing and takeoff on the simulated clock (`incline sim`), against the
//! bounds of the core issue: touchdown position error < 1 cm, attitude error < 1°,
//! speed < 5 cm/s, angular rate < 5 °/s; tension > 0.5 N in tethered flight; after the
//! motors are cut the vehicle moves < 1 mm in 3 s and stays in contact.

use incline::closed_loop::run;
use incline::config::Config;
use incline::report::Report;
use incline_controller::Scenario;

fn config(sets: &[&str]) -> Config {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::load(None, &sets).expect("valid config")
}

fn land(sets: &[&str]) -> Report {
    run(&config(sets), Scenario::Landing, |_| {}).unwrap()
}

fn assert_landed_within_bounds(r: &Report, what: &str, min_tension_n: f64) {
    assert!(r.success && r.landed, "{what}: not landed: {r:#?}");
    let t = r.touchdown.as_ref().expect("touchdown");
    assert!(
        t.position_error_m < 0.01,
        "{what}: position error {} m",
        t.position_error_m
    );
    assert!(
        t.attitude_error_deg < 1.0,
        "{what}: attitude error {}°",
        t.attitude_error_deg
    );
    assert!(
        t.speed_mps < 0.05,
        "{what}: touchdown speed {} m/s",
        t.speed_mps
    );
    assert!(
        t.angular_rate_dps < 5.0,
        "{what}: angular rate {} °/s",
        t.angular_rate_dps
    );
    let a = r.after_motors_off.as_ref().expect("motors were cut");
    assert!(
        a.thrust_at_cut_n <= t.max_touchdown_thrust_n,
        "{what}: cut at {} N above the Cond.5 bound {} N",
        a.thrust_at_cut_n,
        t.max_touchdown_thrust_n
    );
    assert!(
        a.observed_s >= 2.99,
        "{what}: watched only {} s",
        a.observed_s
    );
    assert!(
        a.slide_m < 1e-3,
        "{what}: moved {} m after motors off",
        a.slide_m
    );
    assert!(!a.lifted, "{what}: lifted off after motors off");
    assert!(
        r.min_tension_n > min_tension_n,
        "{what}: tension fell to {} N",
        r.min_tension_n
    );
    assert!(r.abort_reason.is_none());
    assert_eq!(
        r.controller_rejected_nonfinite, 0,
        "{what}: the controller produced non-finite commands"
    );
}

#[test]
fn lands_on_the_papers_30_degree_slope() {
    let r = land(&[]);
    assert_landed_within_bounds(&r, "defaults", 0.5);
    let names: Vec<_> = r.phases.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(names, ["hover", "land", "settle", "motors_off"]);
}

#[test]
fn lands_without_friction_because_the_tether_holds_it() {
    // Issue 2's bound on the true state: with μ = 0 only d = d̃ holds the vehicle
    // (eq. 16), so what it does after the cut shows how exactly it touched down.
    let r = land(&["slope.friction=0.0", "sim.state_source=\"truth\""]);
    assert_landed_within_bounds(&r, "μ = 0, true state", 0.5);
}

#[test]
fn lands_without_friction_with_the_estimator_in_the_loop() {
    // Issue 16: with the estimate in the loop the creep meets the surface with a few
    // mm/s of lateral velocity, and a frictionless slope lets the vehicle swing about
    // d̃ on its feet; the settle's swing damping fits that swing and takes it out
    // before the cut, so every run meets issue 2's bounds (moved < 1 mm in 3 s).
    let mut worst_undamped: f64 = 0.0;
    for (tilt, azimuth) in [(30.0, 0.0), (50.0, 120.0)] {
        for seed in 1..=7 {
            let what = format!("μ = 0, {tilt}°/{azimuth}°, seed {seed}");
            let slope = [
                "slope.friction=0.0".to_string(),
                format!("slope.tilt_deg={tilt}"),
                format!("slope.azimuth_deg={azimuth}"),
                format!("sim.seed={seed}"),
            ];
            let sets: Vec<&str> = slope.iter().map(String::as_str).collect();
            let r = land(&sets);
            assert_landed_within_bounds(&r, &what, 0.5);
            let off: Vec<&str> = sets
                .iter()
                .copied()
                .chain(["controller.swing_damping=false"])
                .collect();
            let r = land(&off);
            let a = r.after_motors_off.as_ref().expect("motors were cut");
            assert!(!a.lifted, "{what}, undamped: lifted");
            worst_undamped = worst_undamped.max(a.slide_m);
        }
    }
    // Without the damping the same runs swing by millimetres.
    assert!(
        worst_undamped > 2e-3,
        "undamped runs moved at most {worst_undamped} m"
    );
}

#[test]
fn lands_on_tilts_from_0_to_60_degrees() {
    for tilt in [15.0, 45.0, 60.0] {
        let r = land(&[&format!("slope.tilt_deg={tilt}")]);
        assert_landed_within_bounds(&r, &format!("tilt {tilt}°, estimator"), 0.5);
        let r = land(&[
            &format!("slope.tilt_deg={tilt}"),
            "slope.friction=0",
            "sim.state_source=\"truth\"",
        ]);
        assert_landed_within_bounds(&r, &format!("tilt {tilt}°, μ = 0, true state"), 0.5);
    }
    // A horizontal surface has zero tension at inclined hover (paper, footnote 1), so
    // the tension bound holds on tilted slopes only, and friction holds the vehicle.
    let r = land(&["slope.tilt_deg=0"]);
    assert_landed_within_bounds(&r, "tilt 0°", -1e-9);
    assert!(!r.analysis.tether_holds_after_touchdown && r.analysis.free_flight_feasible);
}

#[test]
fn lands_at_other_azimuths_landing_points_and_cable_lengths() {
    let cases: [&[&str]; 3] = [
        &["slope.azimuth_deg=135", "landing.point_m=[0.3,-0.2,0.1]"],
        &[
            "tether.length_m=1.5",
            "tether.anchor_height_m=0.1",
            "vehicle.mass_kg=1.3",
        ],
        &[
            "slope.tilt_deg=45",
            "slope.azimuth_deg=-70",
            "vehicle.lander_height_m=0.15",
        ],
    ];
    for sets in cases {
        assert_landed_within_bounds(&land(sets), &format!("{sets:?}"), 0.5);
    }
}

#[test]
fn takes_off_from_the_slope_into_a_tethered_hover() {
    let r = run(&config(&[]), Scenario::Takeoff, |_| {}).unwrap();
    assert!(r.success, "{r:#?}");
    let t = r.takeoff.as_ref().unwrap();
    assert!(t.liftoff_time_s.is_some());
    assert!(t.hovering);
    assert!(
        t.final_position_error_m < 0.01,
        "hover error {}",
        t.final_position_error_m
    );
    assert!(t.final_speed_mps < 0.01);
    assert!(t.final_theta_a_error_deg < 1.0);
    assert!(r.min_tension_n > 0.5, "tension {}", r.min_tension_n);
    assert_eq!(r.controller_rejected_nonfinite, 0);
    let names: Vec<_> = r.phases.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(
        names,
        ["motors_off", "spin_up", "takeoff", "tethered_hover"]
    );
}

#[test]
fn the_same_seed_gives_the_same_run() {
    let strip = |r: &Report| {
        let mut v = serde_json::to_value(r).unwrap();
        let o = v.as_object_mut().unwrap();
        // The only fields read from the wall clock.
        o.remove("wall_time_s");
        o.remove("realtime_factor");
        serde_json::to_string_pretty(&v).unwrap()
    };
    let a = land(&["sim.seed=7"]);
    let b = land(&["sim.seed=7"]);
    assert_eq!(strip(&a), strip(&b));
    assert_eq!(a.trajectory_digest, b.trajectory_digest);
}

#[test]
fn an_infeasible_landing_spline_aborts_to_a_hover_instead_of_flying() {
    // 0.6 s to swing down 56°: the cable would have to push.
    let r = land(&["landing.duration_s=0.6"]);
    assert!(!r.success && !r.landed);
    let reason = r.abort_reason.as_deref().unwrap_or("");
    assert!(
        reason.starts_with("landing spline infeasible: nominal tension"),
        "{reason}"
    );
    assert!(r.phases.iter().any(|p| p.name == "abort" && !p.ok));
    assert!(r.touchdown.is_none());
}

#[test]
fn estimator_in_the_loop_is_accurate_and_beats_numerical_differentiation() {
    let eskf = land(&[]);
    let e = &eskf.estimator;
    assert_eq!(e.source, "estimator");
    assert!(e.position_rms_m < 2e-3, "{e:?}");
    assert!(e.velocity_rms_mps < 0.02, "{e:?}");
    assert!(e.attitude_rms_deg < 0.5, "{e:?}");
    assert!(e.tension_rms_n < 0.3, "{e:?}");
    let diff = land(&["estimator.mode=\"differentiation\""]);
    assert!(
        diff.estimator.velocity_rms_mps > 3.0 * e.velocity_rms_mps,
        "ESKF {} m/s vs differentiation {} m/s",
        e.velocity_rms_mps,
        diff.estimator.velocity_rms_mps
    );
}

#[test]
fn a_half_second_mocap_dropout_mid_landing_does_not_diverge() {
    // Dropouts while swinging down the spline and on the final approach.
    for start in [4.0, 5.0, 7.5] {
        let r = land(&[&format!("sim.sensors.mocap_dropouts_s=[[{start},0.5]]")]);
        if r.landed {
            assert_landed_within_bounds(&r, &format!("dropout at {start} s"), 0.5);
        } else {
            // The alternative the issue allows: an abort to a safe tethered hover.
            assert!(
                r.abort_reason.is_some(),
                "dropout at {start} s: neither landed nor aborted"
            );
            assert!(r.min_tension_n > 0.0);
        }
    }
}

#[test]
fn takes_off_on_the_true_state_too() {
    let r = run(
        &config(&["sim.state_source=\"truth\""]),
        Scenario::Takeoff,
        |_| {},
    )
    .unwrap();
    assert!(r.success, "{r:#?}");
    assert!(r.takeoff.as_ref().unwrap().final_position_error_m < 0.005);
    assert_eq!(r.controller_rejected_nonfinite, 0);
}

#[test]
fn lands_within_bounds_with_ground_effect_on() {
    // Cheeseman–Bennett ground effect in the plant (+2.6 % thrust at the touchdown
    // height of the default vehicle), unknown to the controller.
    for tilt in [0.0, 30.0, 60.0] {
        let r = land(&[
            &format!("slope.tilt_deg={tilt}"),
            "sim.physics.ground_effect=true",
        ]);
        let min_tension = if tilt == 0.0 { -1e-9 } else { 0.5 };
        assert_landed_within_bounds(&r, &format!("tilt {tilt}°, ground effect"), min_tension);
    }
}

#[test]
fn the_theta_feedback_removes_the_attitude_error_of_a_wrong_mass_belief() {
    // issue 16: with the paper's open-loop ϑ_A a 20 % mass error tilts the touchdown
    // by ~1.9°; the outer ϑ_A correction of the tension command brings it under 1°.
    for mass_scale in [0.8, 1.2] {
        let m = format!("model_error.mass_scale={mass_scale}");
        let paper = land(&[&m, "controller.tether_feedback=\"paper\""]);
        let closed = land(&[&m, "controller.tether_feedback=\"theta_integral\""]);
        let att = |r: &Report| r.touchdown.as_ref().expect("touchdown").attitude_error_deg;
        assert!(paper.landed && closed.landed, "{mass_scale}");
        assert!(att(&paper) > 1.5, "{mass_scale}: paper {}°", att(&paper));
        assert_landed_within_bounds(&closed, &format!("mass ×{mass_scale}, ϑ_A feedback"), 0.5);
        assert!(att(&closed) < 0.6, "{mass_scale}: closed {}°", att(&closed));
    }
}

#[test]
fn a_vehicle_much_heavier_than_believed_lands_because_the_integral_can_carry_its_weight() {
    // Believed 0.6× the true mass (Monte Carlo level 2's tail): the outer loop's
    // integral must carry 0.67 g of weight along the tether's tangent. At the old
    // 3 rad/s² clamp it saturated and the landing spline aborted on its tracking error.
    let heavy = "model_error.mass_scale=0.6";
    let r = land(&[heavy]);
    assert_landed_within_bounds(&r, "believed mass ×0.6", 0.5);
    let clamped = land(&[heavy, "controller.outer.integral_limit=3.0"]);
    assert!(!clamped.landed, "{clamped:#?}");
    assert_eq!(
        clamped.abort_reason.as_deref(),
        Some("tracking error too large")
    );
}

#[test]
fn a_taut_start_re_anchors_the_link_so_a_radial_anchor_error_is_not_a_slack_tether() {
    // The believed anchor 6 cm downhill of the true one: the vehicle, hovering on the
    // taut cable, is 6 cm short of the believed sphere at the start. Without the
    // re-anchor the slack detector (5 cm) and the radial hold act on that and the
    // landing aborts; with it the link is measured from where the cable is.
    let off = "model_error.anchor_offset_m=[0.06,0.0,0.0]";
    let r = land(&[off]);
    assert_landed_within_bounds(&r, "anchor 6 cm off along x", 0.5);
    let without = land(&[off, "controller.taut_reanchor_max_m=0"]);
    assert!(!without.landed, "{without:#?}");
    assert_eq!(without.abort_reason.as_deref(), Some("tether went slack"));
}

#[test]
fn a_vehicle_with_much_more_inertia_than_believed_lands_because_the_attitude_loop_stays_damped() {
    // Believed inertia 0.4× the true one scales the attitude gains by 0.4: bandwidth
    // and damping ratio by √0.4. The earlier gains (15 rad/s, ζ = 1) then ring (3.3°
    // and 25 mm at touchdown); the default (20 rad/s, ζ ≈ 1.4) stays near critical.
    let light = "model_error.inertia_scale=0.4";
    let r = land(&[light]);
    assert_landed_within_bounds(&r, "believed inertia ×0.4", 0.5);
    let ringing = land(&[
        light,
        "controller.attitude.kr=[225.0,225.0,64.0]",
        "controller.attitude.kw=[30.0,30.0,16.0]",
    ]);
    let t = ringing.touchdown.as_ref().expect("touchdown");
    assert!(
        t.attitude_error_deg > 1.0 || t.position_error_m > 0.01,
        "{t:?}"
    );
}
