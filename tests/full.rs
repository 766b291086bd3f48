//! The whole maneuver of the paper's experiment (Sec. VI a–e) and the takeoff, and
//! the model-error campaign, on the simulated clock.

use incline::closed_loop::run;
use incline::config::Config;
use incline::report::Report;
use incline::tools::montecarlo::{campaign, verdict, McOptions, SuccessBounds, Verdict};
use incline_controller::Scenario;

/// `scenario` on the defaults with `sets` (`key=value` overrides).
fn run_with(scenario: Scenario, sets: &[impl AsRef<str>]) -> Report {
    let sets: Vec<String> = sets.iter().map(|s| s.as_ref().to_string()).collect();
    run(
        &Config::load(None, &sets).expect("config"),
        scenario,
        |_| {},
    )
    .unwrap()
}

fn full(sets: &[String]) -> Report {
    run_with(Scenario::Full, sets)
}

fn takeoff(sets: &[impl AsRef<str>]) -> Report {
    run_with(Scenario::Takeoff, sets)
}

#[test]
fn full_maneuver_runs_every_phase_in_order_on_the_defaults() {
    let r = full(&[]);
    assert!(r.success, "{r:#?}");
    let names: Vec<_> = r.phases.iter().map(|p| p.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "approach",
            "hook",
            "stretch",
            "hover",
            "land",
            "settle",
            "motors_off",
            "spin_up",
            "takeoff",
            "tethered_hover"
        ]
    );
    assert!(r.phases.iter().all(|p| p.ok && p.end_s >= p.start_s));
    let t = r.touchdown.as_ref().unwrap();
    assert!(t.position_error_m < 0.01 && t.attitude_error_deg < 1.0 && t.speed_mps < 0.05);
    let a = r.after_motors_off.as_ref().unwrap();
    assert!(a.slide_m < 1e-3 && !a.lifted);
    let k = r.takeoff.as_ref().unwrap();
    assert!(k.hovering && k.final_position_error_m < 0.01);
    assert_eq!(r.controller_rejected_nonfinite, 0);
}

#[test]
fn full_maneuver_succeeds_on_tilts_0_to_60_at_three_azimuths() {
    for tilt in [0.0, 30.0, 60.0] {
        for az in [0.0, 120.0, 240.0] {
            let r = full(&[
                format!("slope.tilt_deg={tilt}"),
                format!("slope.azimuth_deg={az}"),
            ]);
            assert!(
                r.success,
                "tilt {tilt} azimuth {az}: {:?} {:?}",
                r.abort_reason, r.touchdown
            );
            let t = r.touchdown.as_ref().unwrap();
            assert!(
                t.position_error_m < 0.01 && t.attitude_error_deg < 1.0,
                "tilt {tilt} az {az}: {t:?}"
            );
            assert_eq!(r.controller_rejected_nonfinite, 0, "tilt {tilt} az {az}");
        }
    }
}

#[test]
fn a_missed_hook_aborts_to_a_free_flight_hover() {
    // The believed anchor is 25 cm too high: the hook passes far above the cable.
    let r = full(&["model_error.anchor_offset_m=[0.0,0.0,0.25]".into()]);
    assert!(!r.success);
    assert_eq!(
        r.abort_reason.as_deref(),
        Some("hook missed: the link never became taut")
    );
    let last = r.phases.last().unwrap();
    assert_eq!(last.name, "free_hover");
    assert!(!last.ok);
    assert!(r.touchdown.is_none());
}

/// A believed mass 17 % high keeps the free-flight loop 8-12 cm high until its
/// integral has taken the error up; with the anchor believed 1.3 cm high too, a hook
/// pass begun on the clock swept the hook over the bar (Monte Carlo level 1, seed 6:
/// "hook missed"). The pass now waits until the pre-hook point is held.
#[test]
fn the_hook_pass_waits_for_the_free_flight_loop_to_take_up_a_mass_error() {
    let r = full(&[
        "model_error.mass_scale=1.1693799073717963".into(),
        "model_error.inertia_scale=0.9447592525474305".into(),
        "model_error.tilt_offset_deg=-2.774830354929861".into(),
        "model_error.anchor_offset_m=[0.017016697654510846,0.011197309294024472,0.012974617893168477]".into(),
        "model_error.cable_offset_body_m=[0.002118925660274466,0.006299004756453881,-0.007472127750808453]".into(),
        "sim.seed=6".into(),
    ]);
    assert_eq!(r.abort_reason, None, "{:?}", r.phases);
    assert!(r.landed, "{:?}", r.touchdown);
    let tk = r.takeoff.as_ref().expect("takeoff");
    assert!(tk.liftoff_time_s.is_some() && tk.hovering, "{tk:?}");
    assert!(r.min_tension_n > 0.0);
}

#[test]
fn integral_action_lands_a_vehicle_whose_mass_is_believed_20_percent_off() {
    for scale in [0.8, 1.2] {
        let r = run(
            &Config::load(None, &[format!("model_error.mass_scale={scale}")]).unwrap(),
            Scenario::Landing,
            |_| {},
        )
        .unwrap();
        assert!(r.landed, "mass × {scale}: {:?}", r.abort_reason);
        let t = r.touchdown.as_ref().unwrap();
        assert!(
            t.position_error_m < 0.02 && t.attitude_error_deg < 3.0,
            "mass × {scale}: {t:?}"
        );
    }
}

#[test]
fn monte_carlo_is_seeded_and_the_error_free_level_always_succeeds() {
    let opts = |jobs| McOptions {
        runs_per_level: 6,
        levels: vec![0.0, 1.0],
        seed: 11,
        jobs,
        scenario: Scenario::Landing,
        bounds: Default::default(),
        success: SuccessBounds::nominal_times(2.0),
    };
    let cfg = Config::default();
    let a = campaign(&cfg, &opts(2), &|| {});
    let b = campaign(&cfg, &opts(1), &|| {});
    assert_eq!(a.levels[0].successes, 6, "{:?}", a.levels[0]);
    let verdicts = |r: &incline::tools::montecarlo::McReport| {
        r.runs
            .iter()
            .map(|x| (x.verdict, x.position_error_m))
            .collect::<Vec<_>>()
    };
    assert_eq!(verdicts(&a), verdicts(&b), "thread count changes nothing");
    // Level 1 draws real errors: the touchdown errors spread.
    let l1 = &a.levels[1];
    assert_eq!(l1.runs, 6);
    assert!(l1.position_error_m.max > a.levels[0].position_error_m.max);
    assert!(a
        .runs
        .iter()
        .filter(|r| r.level == 0.0)
        .all(|r| r.verdict == Verdict::Ok));
}

#[test]
fn a_takeoff_that_drags_or_tips_on_the_slope_is_judged_unsafe() {
    let b = SuccessBounds::nominal_times(2.0);
    let good = takeoff(&[] as &[&str]);
    assert_eq!(verdict(&good, &b), Verdict::Ok, "{:?}", good.takeoff);
    // The paper's spin-up (no liftoff detection), believed 50 % heavier: the
    // spin-up's thrust drags the vehicle up the slope before its feet leave. The
    // run still ends hovering (its `success`), but the takeoff is not safe.
    let dragged = takeoff(&[
        "model_error.mass_scale=1.5",
        "controller.liftoff_detect=false",
    ]);
    let k = dragged.takeoff.as_ref().unwrap();
    assert!(k.hovering && k.slide_before_liftoff_m > 0.05, "{k:?}");
    assert_eq!(verdict(&dragged, &b.safe_only()), Verdict::Slid, "{k:?}");
    // A slope believed 15° less steep than it is: the paper's spin-up
    // holds the believed touchdown attitude and tips the vehicle over its feet
    // (measured: 12°, sliding 52 mm) before it can lift off. (Since the takeoff
    // starts at rest on the true slope; it started at the believed attitude before.)
    let tipped = takeoff(&[
        "model_error.tilt_offset_deg=-15",
        "controller.liftoff_detect=false",
    ]);
    let k = tipped.takeoff.as_ref().unwrap();
    assert!(k.tilt_before_liftoff_deg > 5.0, "{k:?}");
    let v = verdict(&tipped, &b.safe_only());
    assert!(matches!(v, Verdict::Slid | Verdict::Tipped), "{v:?} {k:?}");
}

#[test]
fn hooking_and_stretching_catch_the_cable_gently() {
    // The cable is stiff (5e4 N/m): caught at the stretch's cruise speed it snapped
    // to ~55 N. The stretch now ends radially at a creep: stay under 3x the hover
    // tension while the link becomes taut.
    let cfg = Config::default();
    let mut peak_n: f64 = 0.0;
    let r = run(&cfg, Scenario::Full, |s| {
        if matches!(s.output.phase.name(), "hook" | "stretch" | "hover") {
            peak_n = peak_n.max(s.plant.forces().tension_n);
        }
    })
    .unwrap();
    assert!(r.success, "{:?}", r.abort_reason);
    assert!(
        peak_n > 0.5 * cfg.landing.hover_tension_n,
        "the link became taut: {peak_n} N"
    );
    assert!(
        peak_n < 3.0 * cfg.landing.hover_tension_n,
        "peak tension {peak_n} N"
    );
}

#[test]
fn full_maneuver_hooks_and_lands_with_a_wrong_mass_and_anchor_belief() {
    // A 10 % heavier belief lifted the PD position loop by 11 cm: the hook passed over
    // the bar and the free vehicle was taken for a taut one (it touched down 0.4 m
    // off); a 2 cm higher anchor put the pass above the bar. The position loop's
    // integral and the hook pass below the believed bar take both.
    for (mass, anchor_z) in [(1.1, 0.02_f64), (1.1, -0.02), (0.9, 0.02)] {
        let r = full(&[
            format!("model_error.mass_scale={mass}"),
            format!("model_error.anchor_offset_m=[0.0,0.0,{anchor_z}]"),
        ]);
        assert!(
            r.success,
            "mass × {mass}, anchor {anchor_z}: {:?}",
            r.abort_reason
        );
        let t = r.touchdown.as_ref().unwrap();
        assert!(t.position_error_m < 0.02 + anchor_z.abs(), "{t:?}");
    }
}

#[test]
fn a_takeoff_lifts_off_without_sliding_whatever_the_mass_slope_and_cable_belief() {
    // Each error alone, at the montecarlo's level-1 extremes and beyond: the spin-up
    // that holds the resting attitude and lifts off when it sees the liftoff slides
    // less than 2 mm on all. The paper's spin-up (time-based, at the believed
    // touchdown attitude and thrust) slides at least 0.5 mm more on the mass and tilt
    // errors, so those matter. Not on the 1 cm cable offset since the attitude loop's
    // k_R 400, k_ω 55: 0.6-1.3 mm over seeds 1-8 either way (2.0-2.7 mm for the
    // paper's at k_R 225, k_ω 30); both are held to the bounds there.
    let b = SuccessBounds::nominal_times(2.0).safe_only();
    for error in [
        "model_error.mass_scale=0.8",
        "model_error.mass_scale=1.2",
        "model_error.tilt_offset_deg=-5",
        "model_error.cable_offset_body_m=[0.0, 0.0, 0.01]",
    ] {
        let paper = takeoff(&[error, "controller.liftoff_detect=false"]);
        let kp = paper.takeoff.as_ref().unwrap();
        let r = takeoff(&[error]);
        let k = r.takeoff.as_ref().unwrap();
        assert!(
            k.slide_before_liftoff_m < 2e-3 && k.tilt_before_liftoff_deg < 2.0,
            "{error}: {k:?}"
        );
        if error.starts_with("model_error.cable_offset_body_m") {
            assert!(
                kp.slide_before_liftoff_m < 2e-3 && kp.tilt_before_liftoff_deg < 2.0,
                "{error}: paper's spin-up {kp:?}"
            );
        } else {
            assert!(
                kp.slide_before_liftoff_m > k.slide_before_liftoff_m + 0.5e-3,
                "{error}: paper's spin-up {kp:?} vs {k:?}"
            );
        }
        assert_eq!(verdict(&r, &b), Verdict::Ok, "{error}: {k:?}");
        assert_eq!(r.controller_rejected_nonfinite, 0, "{error}");
    }
}

/// The takeoff is judged against the configured hover about the true anchor. A
/// takeoff whose anchor belief is 2 cm off surveys the geometry once it hovers and
/// re-plans to the hover about the fitted anchor: it ends within 5 mm of the asked
/// hover (without the survey, about 2 cm from it). A full maneuver whose geometry
/// survey before the landing found the true anchor hovers on it too.
#[test]
fn the_takeoff_hover_is_judged_where_it_was_asked_for() {
    let off = "model_error.anchor_offset_m=[0.0,0.02,0.0]".to_string();
    let surveyed = takeoff(std::slice::from_ref(&off));
    let tk = surveyed.takeoff.as_ref().unwrap();
    assert!(tk.hovering, "{tk:?}");
    assert!(
        tk.final_position_error_m < 0.005,
        "surveyed takeoff hover {} m from the asked one",
        tk.final_position_error_m
    );
    assert!(tk.final_speed_mps < 0.005, "not settled: {tk:?}");
    let g = surveyed.geometry.as_ref().expect("the takeoff's survey");
    assert!(
        g.anchor_error_m < 0.005 && g.prior_anchor_error_m > 0.019,
        "{g:?}"
    );
    let unsurveyed = takeoff(&[off.clone(), "controller.takeoff_survey=\"off\"".into()]);
    assert!(unsurveyed.geometry.is_none());
    let e = unsurveyed.takeoff.as_ref().unwrap().final_position_error_m;
    assert!(
        (0.015..0.025).contains(&e),
        "unsurveyed takeoff hover {e} m from the asked one"
    );
    let full = full(&[off]);
    let e = full.takeoff.as_ref().unwrap().final_position_error_m;
    assert!(e < 0.005, "full maneuver hover {e} m from the asked one");
}

/// The liftoff's mass estimate moves the hover's ϑ_A to the one the configured tension
/// needs with the estimated mass, so the ϑ_A feedback holds the true vehicle's
/// attitude and not the believed mass's (1.9° and 2.7° off at ×1.2 and ×0.8 before).
#[test]
fn after_a_takeoff_the_hover_attitude_follows_the_liftoff_mass_estimate() {
    for scale in [0.8, 1.2] {
        let r = takeoff(&[format!("model_error.mass_scale={scale}")]);
        let tk = r.takeoff.as_ref().unwrap();
        assert!(tk.hovering, "mass x{scale}: {tk:?}");
        assert!(
            tk.final_theta_a_error_deg < 1.0,
            "mass x{scale}: ϑ_A {}° off",
            tk.final_theta_a_error_deg
        );
    }
}
