//! An estimate outage in flight on the MAVLink path (`incline up`, default motor path):
//! the estimator frozen (SIGSTOP) for 300 ms half a second into the landing.
//!
//! The controller holds its last command for HOLD_ON_STALE (100 ms) and then goes
//! silent, so the bridge's watchdog stops forwarding and the stand-in keeps the last
//! setpoint (PX4's offboard loss would follow only after COM_OF_LOSS_T, 1 s). Before,
//! it published `armed = 0` with zero rotor speeds: the bridge turned that into a
//! non-forced disarm, which PX4 (and the stand-in) refuses in the air ("Disarming
//! denied! Not landed"), while it sent zero throttle, so the vehicle fell off the
//! tether (an emulate + fly landing over the serial link starved of IMU for 224 ms
//! on a loaded machine: touchdown 428 mm, 129°, bridge `DisarmNotAccepted`).

mod common;

use std::time::Duration;

use common::{assert_clean, fault_during_landing, read_json, watchdog, Fault};
use serde_json::Value;

fn num(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("key {k} in {v}"))
}

fn counter(r: &Value, process: &str, k: &str) -> u64 {
    r["counters"][process][k]
        .as_u64()
        .unwrap_or_else(|| panic!("counter {process}.{k} in {}", r["counters"][process]))
}

#[test]
fn an_estimator_frozen_for_300_ms_mid_landing_is_ridden_through_on_the_mavlink_path() {
    let _watchdog = watchdog("sigstop estimator", 150);
    let (_up, code, prefix, pids, report) = fault_during_landing(
        "stale-estimate-sigstop",
        "estimator",
        Fault::Stop(Duration::from_millis(300)),
    );
    assert_clean(&prefix, &pids);
    let r = read_json(&report);
    println!(
        "controller {}\nbridge sequence {}, events {}",
        r["counters"]["controller"], r["bridge_sequence"], r["bridge_events"]
    );
    assert_eq!(code, 0, "exit code");
    // The outage outlasted the hold: the controller went silent, it never
    // commanded the rotors stopped, and the bridge saw its commands go stale.
    assert!(counter(&r, "controller", "silent_on_stale_ticks") >= 1);
    assert_eq!(counter(&r, "controller", "stopped_on_stale_ticks"), 0);
    assert!(counter(&r, "bridge", "stale_events") >= 1);
    // No refused disarm, no takeover: the landing went on and ended on the ground.
    assert!(
        !r["bridge_sequence"]
            .as_str()
            .unwrap_or("")
            .to_lowercase()
            .contains("failed"),
        "{}",
        r["bridge_sequence"]
    );
    assert_eq!(r["failures"].as_array().map(Vec::len), Some(0));
    assert_eq!(r["success"], true, "{}", r["abort_reason"]);
    assert_eq!(r["landed"], true);
    let td = &r["touchdown"];
    // Twice the fault-free landing's bounds (as tests/faults.rs).
    assert!(num(td, "position_error_m") < 0.04, "{td}");
    assert!(num(td, "attitude_error_deg") < 4.0, "{td}");
    assert!(num(td, "speed_mps") < 0.20, "{td}");
    assert!(num(td, "angular_rate_dps") < 20.0, "{td}");
}
