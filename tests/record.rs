//! `incline sim --record`, `incline up --record` and `incline plot` as a user runs
//! them: the MCAP file opens in an independent reader (Python's `mcap`) with every
//! topic at its rate, recording leaves the simulation unchanged, the shared-memory
//! recorder accounts for every sample the processes published, and the plot is a
//! real picture.

mod common;
use common::{cpu_alone, cpu_shared, watchdog};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::Duration;

use incline::config::Config;
use incline::recording::tap::{self as recorder, RecorderOptions};
use incline_runtime::ipc::{leftover_files, unique_prefix, Context};
use incline_runtime::msg::topics as topic;
use incline_runtime::msg::{GroundTruth, Header, MocapPose, MotorCommand};
use incline_runtime::rt::monotonic_ns;

fn incline(args: &[&str]) -> (i32, String, String) {
    let _cpu = cpu_shared();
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

fn dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("incline-record-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// One recorded default landing (with its report), shared by the tests.
fn recorded_landing() -> &'static (PathBuf, PathBuf) {
    static RUN: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    RUN.get_or_init(|| {
        let mcap = dir().join("landing.mcap");
        let report = dir().join("landing-recorded.json");
        let (code, out, err) = incline(&["sim", "--record", s(&mcap), "--report", s(&report)]);
        assert_eq!(code, 0, "incline sim --record failed:\n{out}\n{err}");
        (mcap, report)
    })
}

fn report(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// Runs tests/mcap_check.py; `None` when the Python package `mcap` is missing.
fn mcap_check(profile: &str, mcap: &Path) -> Option<String> {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/mcap_check.py");
    let out = Command::new("python3")
        .arg(script)
        .args(["--profile", profile])
        .arg(mcap)
        .output()
        .expect("python3 must be installed to run tests/mcap_check.py");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr);
    if out.status.code() == Some(2) {
        eprintln!("{stderr}");
        return None;
    }
    assert!(
        out.status.success(),
        "mcap_check failed:\n{stdout}\n{stderr}"
    );
    println!("{stdout}");
    Some(stdout)
}

#[test]
fn python_mcap_reader_finds_every_topic_with_a_schema_at_its_rate() {
    let (mcap, _) = recorded_landing();
    assert!(
        mcap_check("sim", mcap).is_some(),
        "the Python package `mcap` is missing: run `python3 scripts/python_deps.py`"
    );
}

#[test]
fn recording_does_not_change_the_simulation() {
    let (_, recorded) = recorded_landing();
    let plain = dir().join("landing-plain.json");
    let (code, out, err) = incline(&["sim", "--report", s(&plain)]);
    assert_eq!(code, 0, "{out}\n{err}");
    let (a, b) = (report(&plain), report(recorded));
    assert!(a["trajectory_digest"].is_string());
    assert_eq!(a["trajectory_digest"], b["trajectory_digest"]);
    assert_eq!(a["touchdown"], b["touchdown"]);
    assert_eq!(a["estimator"], b["estimator"]);
}

#[test]
fn plot_draws_a_png_of_the_default_size_that_is_not_blank() {
    let (mcap, _) = recorded_landing();
    let png_path = dir().join("fig.png");
    let (code, out, err) = incline(&["plot", s(mcap), "-o", s(&png_path)]);
    assert_eq!(code, 0, "{out}\n{err}");
    assert!(out.contains("t_L") && out.contains("t_G"), "{out}");
    assert_is_a_drawn_png(&png_path);
}

/// A PNG of the default size with curves in several colours, axes and text.
fn assert_is_a_drawn_png(png_path: &Path) {
    let decoder = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(png_path).unwrap(),
    ));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(
        (info.width, info.height),
        incline::tools::plot::DEFAULT_SIZE
    );
    let px = info.color_type.samples();
    let pixels = &buf[..info.buffer_size()];
    let mut colours = std::collections::HashSet::new();
    let mut non_white = 0usize;
    for p in pixels.chunks(px) {
        colours.insert(p.to_vec());
        if p.iter().take(3).any(|c| *c < 200) {
            non_white += 1;
        }
    }
    // Curves in several colours, axes and text: far more than a blank page.
    assert!(colours.len() > 20, "{} colours", colours.len());
    let total = (info.width * info.height) as usize;
    assert!(
        non_white > total / 100,
        "{non_white} of {total} pixels drawn"
    );
}

#[test]
fn plot_window_limits_and_missing_font_fail_with_a_clear_message() {
    let (mcap, _) = recorded_landing();
    let png_path = dir().join("never.png");
    let (code, _, err) = incline(&["plot", s(mcap), "-o", s(&png_path), "--from-s", "1e6"]);
    assert_eq!(code, 1);
    assert!(err.contains("empty time window"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_incline"))
        .args(["plot", s(mcap), "-o", s(&png_path)])
        .env("INCLINE_FONT", "/nonexistent/font.ttf")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1));
    assert!(err.contains("fonts-dejavu-core"), "{err}");
    assert!(!png_path.exists());
}

#[test]
fn plot_rejects_a_file_that_is_not_a_recording() {
    let bogus = dir().join("bogus.mcap");
    std::fs::write(&bogus, b"not an mcap file").unwrap();
    let (code, _, err) = incline(&["plot", s(&bogus), "-o", s(&dir().join("b.png"))]);
    assert_eq!(code, 1);
    assert!(err.contains("mcap"), "{err}");
}

/// The messages per channel of an MCAP file (read with the Rust `mcap` crate).
fn channel_counts(path: &Path) -> std::collections::BTreeMap<String, u64> {
    let bytes = std::fs::read(path).unwrap();
    let mut counts = std::collections::BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        *counts.entry(m.unwrap().channel.topic.clone()).or_insert(0) += 1;
    }
    counts
}

fn u(v: &serde_json::Value) -> u64 {
    v.as_u64().unwrap_or_else(|| panic!("not a count: {v}"))
}

#[test]
fn shm_recorder_accounts_for_every_sample_and_derives_the_plot_channels() {
    let _watchdog = watchdog("shm recorder", 60);
    let prefix = unique_prefix("record-test");
    let cfg = Config::default();
    let path = dir().join("shm.mcap");
    let ctx = Context::new(&prefix).unwrap();
    let mut truth = ctx
        .publisher_for::<GroundTruth>(topic::GROUND_TRUTH)
        .unwrap();
    let mut mocap = ctx.publisher_for::<MocapPose>(topic::MOCAP).unwrap();
    let mut cmd = ctx
        .publisher_for::<MotorCommand>(topic::MOTOR_COMMAND)
        .unwrap();
    let at = |t_ns: u64| Header {
        sample_time_ns: t_ns,
        ..Default::default()
    };
    // Published before the recorder subscribed: at most the newest (history) reaches it.
    let t0 = monotonic_ns();
    for k in 0..3 {
        truth
            .publish(GroundTruth {
                header: at(t0 + k),
                ..Default::default()
            })
            .unwrap();
    }
    let opts = RecorderOptions {
        priority: None,
        ..Default::default()
    };
    let rec = recorder::spawn(&prefix, &path, &cfg, &opts).unwrap();
    let origin_ns = monotonic_ns() + 20_000_000;
    rec.set_mission_start_ns(origin_ns);
    // Phases 1 (before and after the origin), 2, 3; truth at 1 kHz, mocap every 8th.
    let phase_at = |k: u64| match k {
        0..=59 => 1,
        60..=139 => 2,
        _ => 3,
    };
    let n = 200u64;
    for k in 0..n {
        let t = monotonic_ns();
        truth
            .publish(GroundTruth {
                header: at(t),
                tension_n: 4.0,
                quat_world_from_body: [1.0, 0.0, 0.0, 0.0],
                ..Default::default()
            })
            .unwrap();
        if k % 2 == 0 {
            cmd.publish(MotorCommand {
                header: at(t),
                rotor_speed_radps: [400.0; 4],
                armed: 1,
                phase: phase_at(k),
                ..Default::default()
            })
            .unwrap();
        }
        if k % 8 == 0 {
            mocap
                .publish(MocapPose {
                    header: at(t),
                    quat_world_from_body: [1.0, 0.0, 0.0, 0.0],
                    ..Default::default()
                })
                .unwrap();
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let stats = rec.finish().unwrap();
    println!("{stats:#?}");
    for (channel, published) in [
        ("/truth", n + 3),
        ("/motor_command", n / 2),
        ("/mocap", n / 8),
    ] {
        let t = &stats.topics[channel];
        assert_eq!(t.last_seq, published, "{channel}: {t:?}");
        assert_eq!(
            t.before_start + t.written + t.missed,
            published,
            "{channel}: {t:?}"
        );
        assert_eq!(t.restarts, 0);
    }
    assert!(stats.topics["/truth"].before_start <= 3);
    // Nothing published on the other topics.
    assert_eq!(stats.topics["/imu"].written, 0);
    assert_eq!(stats.topics["/link_status"].last_seq, 0);
    assert_eq!(stats.time_origin_ns, origin_ns);

    let counts = channel_counts(&path);
    let written = |c: &str| stats.topics[c].written;
    assert_eq!(counts["/truth"], written("/truth"));
    assert_eq!(counts["/truth/flat"], written("/truth"));
    assert_eq!(counts["/tether"], written("/truth"));
    assert_eq!(counts["/motor_command"], written("/motor_command"));
    assert_eq!(counts["/control"], written("/motor_command"));
    assert_eq!(counts["/mocap"], written("/mocap"));
    assert_eq!(stats.messages, counts.values().sum::<u64>());
    // A phase change each, plus the phase in effect at the mission start.
    assert_eq!(counts["/phase"], 4, "{counts:?}");
    assert!(!counts.contains_key("/reference"));

    let bytes = std::fs::read(&path).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let meta = summary
        .metadata_indexes
        .iter()
        .map(|i| mcap::read::metadata(&bytes, i).unwrap())
        .find(|m| m.name == incline::recording::METADATA_NAME)
        .expect("incline.params metadata");
    assert_eq!(meta.metadata["time_origin_ns"], origin_ns.to_string());
    assert!(meta.metadata.contains_key("anchor_world_m"));
    let sum_controls = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(Result::unwrap)
        .find(|m| m.channel.topic == "/control")
        .map(|m| serde_json::from_slice::<serde_json::Value>(&m.data).unwrap())
        .unwrap();
    // Four rotors at 400 rad/s: f_R = 4 k_f w², no torque.
    let f_r = 4.0 * cfg.vehicle.thrust_coeff * 400.0 * 400.0;
    assert!((sum_controls["thrust_n"].as_f64().unwrap() - f_r).abs() < 1e-9);
    assert!(sum_controls["torque_body_nm"][2].as_f64().unwrap().abs() < 1e-12);

    drop((truth, mocap, cmd));
    drop(ctx);
    assert!(leftover_files(&prefix).unwrap().is_empty());
}

#[test]
fn up_recording_holds_every_topic_at_its_rate_and_every_published_sample() {
    let _watchdog = watchdog("incline up --record", 150);
    let cpu = cpu_alone();
    let mcap_path = dir().join("up.mcap");
    let report_path = dir().join("up.json");
    let out = Command::new(env!("CARGO_BIN_EXE_incline"))
        .args(["up", "--plant", "shm", "--scenario", "landing"])
        .args(["--instance", &format!("record{}", std::process::id())])
        .args(["--record", s(&mcap_path), "--report", s(&report_path)])
        .env("INCLINE_UP_BASELINE_S", "0.5")
        .output()
        .expect("run incline up");
    drop(cpu);
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    assert_eq!(
        out.status.code(),
        Some(0),
        "incline up --record failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("recording "), "no recording line");
    let r = report(&report_path);
    assert_eq!(r["leftover_files"].as_array().map(Vec::len), Some(0));
    let rec = &r["recording"];
    let topics = &rec["topics"];
    let counters = &r["counters"];
    // What the processes say they published is what the recorder accounts for.
    for (channel, published) in [
        ("/mocap", &counters["sim"]["mocap_published"]),
        ("/imu", &counters["sim"]["imu_published"]),
        ("/estimate", &counters["estimator"]["estimates_published"]),
        (
            "/motor_command",
            &counters["controller"]["commands_published"],
        ),
    ] {
        let t = &topics[channel];
        assert_eq!(u(&t["last_seq"]), u(published), "{channel}: {t}");
        assert_eq!(
            u(&t["before_start"]) + u(&t["written"]) + u(&t["missed"]),
            u(published),
            "{channel}: {t}"
        );
    }
    for (channel, t) in topics.as_object().unwrap() {
        let (written, missed) = (u(&t["written"]), u(&t["missed"]));
        assert_eq!(u(&t["restarts"]), 0, "{channel}");
        assert_eq!(
            u(&t["queue_dropped"]),
            0,
            "{channel}: the writer fell behind"
        );
        // Loss is counted; a gross loss is a failure.
        assert!(missed * 100 <= written, "{channel}: {t}");
    }
    assert_eq!(u(&topics["/mocap"]["missed"]), 0, "{}", topics["/mocap"]);
    assert_eq!(
        u(&topics["/link_status"]["missed"]),
        0,
        "{}",
        topics["/link_status"]
    );
    let counts = channel_counts(&mcap_path);
    for channel in ["/mocap", "/imu", "/estimate", "/motor_command", "/truth"] {
        assert_eq!(counts[channel], u(&topics[channel]["written"]), "{channel}");
    }
    assert_eq!(u(&rec["messages"]), counts.values().sum::<u64>());

    if mcap_check("up", &mcap_path).is_none() {
        eprintln!("skipping the Python reader check: run `python3 scripts/python_deps.py`");
    }

    // The plot's time axis is the report's mission time.
    let png_path = dir().join("up.png");
    let (code, out, err) = incline(&["plot", s(&mcap_path), "-o", s(&png_path)]);
    assert_eq!(code, 0, "{out}\n{err}");
    assert_is_a_drawn_png(&png_path);
    let t_l: f64 = out
        .split("t_L ")
        .nth(1)
        .and_then(|w| w.split(' ').next())
        .and_then(|w| w.parse().ok())
        .unwrap_or_else(|| panic!("no touchdown in {out}"));
    let td = r["touchdown"]["time_s"].as_f64().unwrap();
    assert!((t_l - td).abs() < 0.01, "plot t_L {t_l} s, report {td} s");
}
