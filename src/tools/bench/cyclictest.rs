//! cyclictest (Debian rt-tests) beside the benchmark: run with the baseline's
//! setting, its `-q -h N` output parsed into percentiles.

use std::process::{Command, Stdio};

use serde::Serialize;

use super::{CYCLICTEST_HIST_US, CYCLICTEST_INTERVAL_US};
use crate::launch::Baseline;

/// cyclictest's figures (µs, 1 µs resolution).
#[derive(Clone, Debug, Serialize, Default)]
pub struct CyclictestResult {
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    pub mean: f64,
    pub count: u64,
    pub overflows: u64,
    pub command: String,
    /// When it ran relative to the stack.
    pub when: &'static str,
}

/// Parses cyclictest's `-q -h N` output (one thread): the histogram and the summary
/// lines.
pub fn parse_cyclictest(text: &str) -> Option<CyclictestResult> {
    let mut hist: Vec<(u64, u64)> = Vec::new();
    let mut max = None;
    let mut overflows = 0;
    for line in text.lines() {
        let line = line.trim();
        if let Some(rest) = line.strip_prefix('#') {
            let Some((key, value)) = rest.split_once(':') else {
                continue;
            };
            let value: Option<u64> = value.split_whitespace().next().and_then(|v| v.parse().ok());
            match key.trim() {
                "Max Latencies" => max = value,
                "Histogram Overflows" => overflows = value.unwrap_or(0),
                _ => {}
            }
            continue;
        }
        let mut w = line.split_whitespace();
        if let (Some(us), Some(n)) = (w.next(), w.next()) {
            if let (Ok(us), Ok(n)) = (us.parse::<u64>(), n.parse::<u64>()) {
                hist.push((us, n));
            }
        }
    }
    let count: u64 = hist.iter().map(|(_, n)| n).sum::<u64>() + overflows;
    if count == 0 {
        return None;
    }
    let at = |q: f64| {
        let rank = (q * count as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for &(us, n) in &hist {
            seen += n;
            if seen >= rank {
                return us as f64;
            }
        }
        max.map_or(f64::INFINITY, |m| m as f64)
    };
    let sum: u64 = hist.iter().map(|(us, n)| us * n).sum();
    Some(CyclictestResult {
        p50: at(0.50),
        p99: at(0.99),
        p999: at(0.999),
        max: max.map_or_else(
            || {
                hist.iter()
                    .rev()
                    .find(|(_, n)| *n > 0)
                    .map_or(0.0, |h| h.0 as f64)
            },
            |m| m as f64,
        ),
        mean: sum as f64 / (count - overflows).max(1) as f64,
        count,
        overflows,
        command: String::new(),
        when: "",
    })
}

fn on_path(name: &str) -> bool {
    std::env::var_os("PATH")
        .is_some_and(|p| std::env::split_paths(&p).any(|d| d.join(name).is_file()))
}

/// Runs cyclictest with the baseline's setting for `duration_s`; `Err` says why not.
pub(super) fn run_cyclictest(base: &Baseline, duration_s: f64) -> Result<CyclictestResult, String> {
    if !on_path("cyclictest") {
        return Err("cyclictest not installed (Debian rt-tests)".into());
    }
    let mut args = vec![
        "-q".to_string(),
        "-t".into(),
        "1".into(),
        "-i".into(),
        CYCLICTEST_INTERVAL_US.to_string(),
        "-D".into(),
        format!("{}s", duration_s.ceil().max(1.0) as u64),
        "-h".into(),
        CYCLICTEST_HIST_US.to_string(),
    ];
    if let Some(p) = base.rt.fifo_priority {
        args.extend(["-p".into(), p.to_string()]);
    }
    if let Some(c) = base.rt.cpu {
        args.extend(["-a".into(), c.to_string()]);
    }
    if base.rt.memory_locked {
        args.push("-m".into());
    }
    if !base.rt.dma_latency_held {
        args.push("--laptop".into());
    }
    let command = format!("cyclictest {}", args.join(" "));
    println!("incline bench: {command} ...");
    let out = Command::new("cyclictest")
        .args(&args)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("starting cyclictest: {e}"))?;
    if !out.status.success() {
        return Err(format!(
            "cyclictest failed ({}): {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let mut r = parse_cyclictest(&String::from_utf8_lossy(&out.stdout))
        .ok_or_else(|| "cyclictest printed no histogram".to_string())?;
    r.command = command;
    r.when = "right after the stack, same load";
    Ok(r)
}
