//! `incline sim --record` and `incline plot` as a user runs them: the MCAP file opens
//! in an independent reader (Python's `mcap`) with every topic at its rate, recording
//! leaves the simulation unchanged, and the plot is a real picture.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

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

#[test]
fn python_mcap_reader_finds_every_topic_with_a_schema_at_its_rate() {
    let (mcap, _) = recorded_landing();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/mcap_check.py");
    let out = Command::new("python3")
        .arg(script)
        .arg(mcap)
        .output()
        .expect("python3 must be installed to run tests/mcap_check.py");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_ne!(
        out.status.code(),
        Some(2),
        "the Python package `mcap` is missing: run `python3 scripts/python_deps.py`\n{stderr}"
    );
    assert!(
        out.status.success(),
        "mcap_check failed:\n{stdout}\n{stderr}"
    );
    println!("{stdout}");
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
    let decoder = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(&png_path).unwrap(),
    ));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.width, info.height), incline::plot::DEFAULT_SIZE);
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
