//! The Foxglove layout in docs/foxglove/ shows only channels a run has.

use incline_live::SceneTopic;
use serde_json::Value;
use std::collections::BTreeSet;

/// The recorder's channels (src/record.rs, src/proc/recorder.rs) and their fields the
/// layout plots.
const RECORDED: &[(&str, &[&str])] = &[
    ("/truth/flat", &["phi_rad", "delta_rad", "theta_a_rad"]),
    ("/reference", &["phi_rad", "delta_rad", "theta_a_rad"]),
    ("/estimate", &["link_angles_rad[0]", "link_angles_rad[1]"]),
    ("/tether", &["true_n", "nominal_n", "estimated_n"]),
    (
        "/control",
        &[
            "rotor_force_n[0]",
            "rotor_force_n[1]",
            "rotor_force_n[2]",
            "rotor_force_n[3]",
        ],
    ),
    ("/timing", &["step_wall_us", "period_us"]),
    ("/studio_script/command_latency", &["latency_us"]),
];

fn leaves(v: &Value, out: &mut BTreeSet<String>) {
    match v {
        Value::String(s) => {
            out.insert(s.clone());
        }
        Value::Object(o) => {
            assert!(o.contains_key("direction"), "split without a direction");
            leaves(&o["first"], out);
            leaves(&o["second"], out);
        }
        _ => panic!("bad layout node {v}"),
    }
}

#[test]
fn layout_panels_show_recorded_and_scene_channels() {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../docs/foxglove/incline-layout.json"
    );
    let doc: Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    let configs = doc["configById"].as_object().unwrap();
    let mut panels = BTreeSet::new();
    leaves(&doc["layout"], &mut panels);
    let ids: BTreeSet<String> = configs.keys().cloned().collect();
    assert_eq!(panels, ids, "every panel laid out has a config and back");

    let mut plotted = 0;
    for (id, c) in configs {
        if id.starts_with("Plot!") {
            for p in c["paths"].as_array().unwrap() {
                let path = p["value"].as_str().unwrap();
                let (topic, field) = path.split_once('.').unwrap();
                let fields = RECORDED
                    .iter()
                    .find(|(t, _)| *t == topic)
                    .unwrap_or_else(|| panic!("{id}: {topic} is not recorded"))
                    .1;
                assert!(fields.contains(&field), "{id}: {path}");
                plotted += 1;
            }
        }
        if id.starts_with("3D!") {
            let scene: Vec<&str> = SceneTopic::ALL.iter().map(|t| t.name()).collect();
            for t in c["topics"].as_object().unwrap().keys() {
                assert!(scene.contains(&t.as_str()), "{id}: {t}");
            }
        }
    }
    assert!(plotted >= 17);
    assert_eq!(
        configs["RosOut!phase"]["topicToRender"],
        SceneTopic::PhaseLog.name()
    );
    // The timing panel's script reads a recorded topic's header.
    let script = doc["userNodes"]["latency"]["sourceCode"].as_str().unwrap();
    assert!(script.contains("\"/motor_command\"") && script.contains("publish_time_ns"));
}
