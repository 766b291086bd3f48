//! Configuration: TOML keys, defaults, unknown keys and range errors naming the key.

use incline_estimator::{Estimator, EstimatorMode, EstimatorParams, TetherModel};
use nalgebra::{Matrix3, Vector3};

#[test]
fn partial_toml_takes_defaults_and_parses_the_mode() {
    let p: EstimatorParams =
        toml::from_str("mode = \"differentiation\"\nmocap_timeout_s = 0.2\n").unwrap();
    assert_eq!(p.mode, EstimatorMode::Differentiation);
    assert_eq!(p.mocap_timeout_s, 0.2);
    assert_eq!(p.gate_chi2, EstimatorParams::default().gate_chi2);
    assert!(p.validate().is_ok());
    let back: EstimatorParams = toml::from_str(&toml::to_string(&p).unwrap()).unwrap();
    assert_eq!(back, p);
}

#[test]
fn unknown_keys_are_rejected() {
    let err = toml::from_str::<EstimatorParams>("gate_chi_2 = 3.0").unwrap_err();
    assert!(err.to_string().contains("gate_chi_2"), "{err}");
}

#[test]
fn invalid_values_name_their_key() {
    let cases: [(EstimatorParams, &str); 4] = [
        (
            EstimatorParams {
                gate_chi2: 0.0,
                ..Default::default()
            },
            "gate_chi2",
        ),
        (
            EstimatorParams {
                mocap_pos_noise_m: f64::NAN,
                ..Default::default()
            },
            "mocap_pos_noise_m",
        ),
        (
            EstimatorParams {
                taut_on_margin_m: 0.02,
                taut_off_margin_m: 0.01,
                ..Default::default()
            },
            "taut_off_margin_m",
        ),
        (
            EstimatorParams {
                max_consecutive_gated: 0,
                ..Default::default()
            },
            "max_consecutive_gated",
        ),
    ];
    for (p, key) in cases {
        assert_eq!(p.validate().unwrap_err().key, key);
    }
    let tether = TetherModel {
        anchor_world_m: Vector3::zeros(),
        world_from_anchor: Matrix3::identity() * 2.0,
        length_m: 1.0,
        mass_kg: 1.0,
        thrust_coeff: 1e-5,
    };
    let err = Estimator::try_new(&EstimatorParams::default(), tether).unwrap_err();
    assert_eq!(err.key, "world_from_anchor");
}
