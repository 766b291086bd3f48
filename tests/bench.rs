//! `incline bench` as CI runs it: a short benchmark of the real-time stack whose
//! report has the timer baseline and every loop's timing with its baseline ratios.
//! Asserts only gross things (exit code, presence, rates far from nominal), never a
//! percentile. Runs under a watchdog.

mod common;
use common::watchdog;
use std::path::PathBuf;
use std::process::Command;

fn report_path() -> PathBuf {
    std::env::temp_dir().join(format!("incline-bench-test-{}.json", std::process::id()))
}

fn num(v: &serde_json::Value, what: &str) -> f64 {
    v.as_f64()
        .unwrap_or_else(|| panic!("{what} is not a number: {v}"))
}

#[test]
fn short_bench_reports_baseline_and_every_loop_with_ratios() {
    let _watchdog = watchdog("incline bench --duration 3", 180);
    let report = report_path();
    let out = Command::new(env!("CARGO_BIN_EXE_incline"))
        .args(["bench", "--duration", "3", "--report"])
        .arg(&report)
        .output()
        .expect("start incline bench");
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    eprintln!("{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "incline bench failed: {}", out.status);
    assert!(
        stdout.contains("baseline"),
        "the table has the baseline row"
    );
    let text = std::fs::read_to_string(&report).expect("report written");
    let _ = std::fs::remove_file(&report);
    let r: serde_json::Value = serde_json::from_str(&text).expect("report is JSON");

    assert_eq!(r["load"], false);
    assert_eq!(r["ok"], true);
    let b = &r["baseline"];
    for k in ["p50", "p99", "p999", "max"] {
        assert!(b[k].is_number(), "baseline.{k}");
    }
    assert!(b["count"].as_u64().unwrap_or(0) > 0, "baseline has samples");

    let mut loops = vec!["controller", "sim", "estimator"];
    if r["motor_path"] == "mavlink" {
        loops.push("bridge");
    }
    for name in loops {
        let t = &r["timing"][name];
        assert!(t.is_object(), "timing.{name} present");
        let rate = num(&t["rate_hz"], "rate_hz");
        let nominal = num(&t["nominal_rate_hz"], "nominal_rate_hz");
        // Gross: within a factor of the nominal rate, not a percentile.
        assert!(
            rate > 0.8 * nominal && rate < 1.2 * nominal,
            "{name}: {rate} Hz against {nominal} Hz"
        );
        for k in ["p50", "p99", "p999", "max"] {
            assert!(
                t["wakeup_lateness_us"][k].is_number(),
                "{name} lateness {k}"
            );
            assert!(t["compute_us"][k].is_number(), "{name} compute {k}");
        }
        assert!(t["deadline_misses"].is_u64(), "{name} deadline_misses");
        for k in ["ratio_p50", "ratio_p99"] {
            let x = &t[k];
            match x.as_f64() {
                Some(v) => assert!(v.is_finite() && v >= 0.0, "{name}.{k} = {v}"),
                None => {
                    assert!(x.is_null(), "{name}.{k} is a number or null");
                    assert!(
                        t["ratio_note"].as_str().is_some_and(|n| n.contains(k)),
                        "{name}.{k} null without a reason"
                    );
                }
            }
        }
    }
    assert!(num(&r["timing"]["controller"]["rate_hz"], "rate") > 400.0);
    let e2e = &r["latency_us"]["end_to_end"];
    assert!(e2e["count"].as_u64().unwrap_or(0) > 0, "end-to-end samples");
    assert!(num(&e2e["p99"], "end_to_end.p99") >= num(&e2e["p50"], "end_to_end.p50"));
    // The per-process counters, as in `incline up`'s report.
    assert!(r["counters"]["controller"]["estimates_missed"].is_u64());
    // Both controller triggers, each its own run, the estimate one first (the fields
    // above are its), the timer design beside it with the ratios against it.
    assert_eq!(r["controller_trigger"], "estimate");
    let runs = r["triggers"].as_array().expect("triggers");
    let names: Vec<&str> = runs
        .iter()
        .map(|t| t["controller_trigger"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["estimate", "timer"]);
    for t in runs {
        let name = &t["controller_trigger"];
        if r["motor_path"] == "mavlink" {
            for k in ["imu_to_motor_frame", "imu_to_standin"] {
                assert!(t[k]["count"].as_u64() > Some(0), "{name}: {k} samples");
                assert!(num(&t[k]["p99"], k) >= num(&t[k]["p50"], k), "{name}: {k}");
            }
        }
        assert!(t["estimates_missed"].is_u64(), "{name}: estimates_missed");
        assert!(t["mission_estimates"].as_u64() > Some(0), "{name}");
        assert!(t["controller"]["rate_hz"].as_f64() > Some(400.0), "{name}");
    }
    assert!(
        runs[1]["imu_to_motor_frame_ratio_p50"].is_null(),
        "the timer itself"
    );
    if r["motor_path"] == "mavlink" {
        assert!(runs[0]["imu_to_motor_frame_ratio_p50"].as_f64() > Some(0.0));
    }
}
