//! The `incline` command line as a user runs it (docs/design.md §6).

use std::process::Command;

fn incline(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_incline"))
        .args(args)
        .output()
        .expect("run incline");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn analyze_json(sets: &[&str]) -> serde_json::Value {
    let mut args = vec!["analyze", "--json"];
    for s in sets {
        args.push("--set");
        args.push(s);
    }
    let (code, out, err) = incline(&args);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&out).expect("analyze --json prints JSON")
}

#[test]
fn analyze_reproduces_the_papers_experiment() {
    let a = analyze_json(&[]);
    let f = |k: &str| a[k].as_f64().unwrap_or_else(|| panic!("key {k}"));
    assert!((f("phi_deg") - -21.3).abs() < 0.05);
    assert!(f("delta_deg").abs() < 1e-9);
    assert!((f("theta_a_deg") - 30.0).abs() < 1e-9);
    assert!((f("tension_n") - 4.96).abs() < 0.005);
    assert!((f("thrust_n") - 9.25).abs() < 0.005);
    assert!(f("max_touchdown_thrust_n") > 0.0);
    assert_eq!(a["anchor_m"].as_array().unwrap().len(), 3);
    assert_eq!(a["landing_point_m"].as_array().unwrap().len(), 3);
    assert!(a["free_flight_feasible"].is_boolean());
}

#[test]
fn analyze_says_free_flight_cannot_land_where_the_tether_can() {
    let a = analyze_json(&["slope.friction=0.3"]);
    assert_eq!(a["free_flight_feasible"], false);
    assert_eq!(a["tether_holds_after_touchdown"], true);
    let b = analyze_json(&["slope.friction=0.6"]);
    assert_eq!(b["free_flight_feasible"], true);
}

#[test]
fn analyze_places_the_anchor_for_the_requested_landing_point() {
    let a = analyze_json(&["landing.point_m=[0.3,-0.2,0.1]", "slope.tilt_deg=45"]);
    let p: Vec<f64> = a["landing_point_m"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(p, [0.3, -0.2, 0.1]);
    let text = incline(&["analyze", "--set", "slope.tilt_deg=45"]).1;
    assert!(text.contains("φ*") && text.contains("anchor"), "{text}");
}

#[test]
fn config_errors_name_the_key_and_exit_2() {
    let dir = std::env::temp_dir().join(format!("incline-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad_file = dir.join("bad.toml");
    std::fs::write(&bad_file, "[slope]\ntilt_deg = \"steep\"\n").unwrap();
    let unknown_file = dir.join("unknown.toml");
    std::fs::write(&unknown_file, "[tether]\nlenght_m = 1.0\n").unwrap();
    let syntax_file = dir.join("syntax.toml");
    std::fs::write(&syntax_file, "[slope\n").unwrap();
    let bad = bad_file.to_str().unwrap();
    let unknown = unknown_file.to_str().unwrap();
    let syntax = syntax_file.to_str().unwrap();
    let cases: &[(&[&str], &str)] = &[
        (&["--set", "slope.tilt_degx=3"], "slope.tilt_degx"),
        (&["--set", "slope.tilt_deg=\"steep\""], "slope.tilt_deg"),
        (&["--set", "slope.tilt_deg=89"], "slope.tilt_deg"),
        (&["--set", "slope.friction=-0.1"], "slope.friction"),
        (&["--set", "vehicle.mass_kg=0"], "vehicle.mass_kg"),
        (&["--set", "tether.length_m=nan"], "tether.length_m"),
        (&["--set", "landing.point_m=[1,2]"], "landing.point_m"),
        (&["--set", "nosuch.key=1"], "nosuch"),
        (
            &[
                "--set",
                "tether.anchor_height_m=0.9",
                "--set",
                "tether.length_m=0.5",
            ],
            "tether.anchor_height_m",
        ),
        (&["--set", "sim.physics.dt_s=0.0003"], "sim.physics.dt_s"),
        (
            &["--set", "controller.attitude.kr=[1.0,1.0,1.0]"],
            "controller.attitude.kr",
        ),
        (&["--set", "slope.tilt_deg"], "slope.tilt_deg"),
        (&["--config", bad], "slope.tilt_deg"),
        (&["--config", unknown], "tether.lenght_m"),
        (&["--config", syntax], "syntax.toml"),
        (
            &["--config", "/nonexistent/incline.toml"],
            "/nonexistent/incline.toml",
        ),
    ];
    for (args, key) in cases {
        for cmd in ["analyze", "sim"] {
            let mut full = vec![cmd];
            full.extend_from_slice(args);
            let (code, out, err) = incline(&full);
            assert_eq!(code, 2, "{full:?}: exit {code}, stderr {err}");
            assert!(
                err.contains(key),
                "{full:?}: message does not name {key}: {err}"
            );
            assert!(
                out.is_empty(),
                "{full:?}: printed results despite the error"
            );
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn sim_writes_the_report_contract() {
    let dir = std::env::temp_dir().join(format!("incline-report-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("landing.json");
    let (code, out, err) = incline(&[
        "sim",
        "--scenario",
        "landing",
        "--report",
        path.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{out}{err}");
    assert!(out.contains("SUCCEEDED"));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    for k in [
        "scenario",
        "landed",
        "touchdown",
        "after_motors_off",
        "min_tension_n",
        "max_rotor_speed_radps",
        "sim_time_s",
        "wall_time_s",
        "estimator",
        "phases",
    ] {
        assert!(r.get(k).is_some(), "report lacks {k}");
    }
    for k in [
        "time_s",
        "position_error_m",
        "attitude_error_deg",
        "speed_mps",
        "angular_rate_dps",
    ] {
        assert!(r["touchdown"][k].is_number(), "touchdown lacks {k}");
    }
    assert!(r["after_motors_off"]["slide_m"].is_number());
    assert!(r["after_motors_off"]["lifted"].is_boolean());
    assert_eq!(r["scenario"], "landing");
    assert_eq!(r["landed"], true);
    assert!(r["estimator"]["source"].is_string());
    let (code, _, err) = incline(&[
        "sim",
        "--scenario",
        "takeoff",
        "--report",
        dir.join("t.json").to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn up_refuses_a_restart_policy_or_motor_path_it_does_not_know_before_starting_anything() {
    let (code, _, err) = incline(&["up", "--restart", "estimator,sim"]);
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("--restart") && err.contains("\"sim\" cannot be restarted"),
        "{err}"
    );
    let (code, _, err) = incline(&["up", "--motor-path", "can"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--motor-path"), "{err}");
}
