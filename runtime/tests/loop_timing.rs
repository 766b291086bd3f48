//! The periodic loop's deadline bookkeeping, the loop and hop statistics, the
//! interval-log hand-off and the offload queue. Timing-dependent checks only assert
//! what holds on any machine (ordering, counting), never a duration bound.

mod common;

use std::fmt::Write;
use std::time::Duration;

use incline_runtime::msg::Header;
use incline_runtime::offload::{offload, Level, LogLine, Recv, LOG_LINE_BYTES};
use incline_runtime::rt::{monotonic_ns, timer_baseline, PeriodicLoop, RtConfig, Tick};
use incline_runtime::stats::{interval_channel, HopLatency, LoopStats};

const PERIOD: Duration = Duration::from_millis(2);
const PERIOD_NS: u64 = 2_000_000;

#[test]
fn ticks_land_on_a_fixed_grid_of_deadlines() {
    let _watchdog = common::watchdog("grid", 60);
    let mut l = PeriodicLoop::new(PERIOD);
    let mut prev = l.wait_next();
    for k in 1..20u64 {
        let t = l.wait_next();
        assert_eq!(
            t.deadline_ns,
            prev.deadline_ns + (t.missed + 1) * PERIOD_NS,
            "absolute grid, no drift"
        );
        assert!(
            t.woke_ns >= t.deadline_ns,
            "never wakes before its deadline"
        );
        assert!(
            t.lateness_ns < PERIOD_NS,
            "lateness is below one period, skips are counted instead"
        );
        assert_eq!(t.index, k);
        prev = t;
    }
}

#[test]
fn an_overrun_of_several_periods_skips_deadlines_instead_of_bursting() {
    let _watchdog = common::watchdog("overrun", 60);
    let mut l = PeriodicLoop::with_config(
        PERIOD,
        &RtConfig {
            spin_us: 30,
            ..RtConfig::default()
        },
    );
    let before = l.wait_next();
    std::thread::sleep(Duration::from_micros(3 * PERIOD_NS / 1000 + 500)); // 3.25 periods of "work"
    let after = l.wait_next();
    assert!(
        after.missed >= 2,
        "at least two deadlines passed during the overrun: {after:?}"
    );
    assert_eq!(
        after.deadline_ns,
        before.deadline_ns + (after.missed + 1) * PERIOD_NS
    );
    assert!(after.lateness_ns < PERIOD_NS);
    // The next tick is on schedule again: one period later, nothing skipped unless
    // the machine itself stalled.
    let next = l.wait_next();
    assert_eq!(
        next.deadline_ns,
        after.deadline_ns + (next.missed + 1) * PERIOD_NS
    );
    assert_eq!(l.missed(), after.missed + next.missed);
}

fn tick(index: u64, deadline_ns: u64, lateness_ns: u64, missed: u64) -> Tick {
    Tick {
        deadline_ns,
        woke_ns: deadline_ns + lateness_ns,
        lateness_ns,
        missed,
        index,
    }
}

#[test]
fn loop_summary_reports_rate_lateness_compute_and_misses() {
    let mut s = LoopStats::new(PERIOD);
    let t0 = 1_000_000_000;
    // 1001 ticks on the grid, lateness 10 µs except every 100th at 100 µs.
    for k in 0..=1000u64 {
        let late = if k.is_multiple_of(100) {
            100_000
        } else {
            10_000
        };
        let t = tick(k, t0 + k * PERIOD_NS, late, 0);
        s.record_tick(&t);
        s.record_compute(&t, t.woke_ns + 50_000);
    }
    // One overrun: the body ends after the next deadline.
    let t = tick(1001, t0 + 1001 * PERIOD_NS, 10_000, 3);
    s.record_tick(&t);
    s.record_compute(&t, t.deadline_ns + PERIOD_NS + 1);
    let sum = s.summary();
    assert_eq!(sum.ticks, 1002);
    assert_eq!(sum.skipped, 3);
    assert_eq!(sum.overruns, 1);
    assert_eq!(sum.deadline_misses, 4);
    assert!(
        (sum.wakeup_lateness_us.p50 - 10.0).abs() < 0.02,
        "{:?}",
        sum.wakeup_lateness_us
    );
    assert!((sum.wakeup_lateness_us.max - 100.0).abs() < 0.1);
    assert!((sum.compute_us.p50 - 50.0).abs() < 0.1);
    // 1001 intervals over 1001 periods plus the 3 skipped ones at the end.
    let expected_rate = 1001.0 / ((1001.0 * PERIOD_NS as f64 + 0.0) * 1e-9);
    assert!(
        (sum.rate_hz - expected_rate).abs() / expected_rate < 1e-3,
        "{} vs {}",
        sum.rate_hz,
        expected_rate
    );
    let json = serde_json::to_value(sum).unwrap();
    for key in [
        "rate_hz",
        "wakeup_lateness_us",
        "compute_us",
        "deadline_misses",
    ] {
        assert!(json.get(key).is_some(), "docs/design.md §6 key {key}");
    }
    for key in ["p50", "p99", "p999", "max"] {
        assert!(
            json["wakeup_lateness_us"].get(key).is_some(),
            "docs/design.md §6 key {key}"
        );
    }
}

#[test]
fn hop_latency_splits_upstream_processing_from_the_transport() {
    let mut hop = HopLatency::new();
    for k in 0..100u64 {
        let sample = 10_000_000 + k * 1_000_000;
        let header = Header {
            sample_time_ns: sample,
            publish_time_ns: sample + 200_000,
            seq: k + 1,
        };
        hop.record(&header, sample + 230_000);
    }
    // A message with no sensor behind it only counts for the transport.
    hop.record(
        &Header {
            sample_time_ns: 0,
            publish_time_ns: 5_000,
            seq: 1,
        },
        35_000,
    );
    let h = hop.summary();
    assert!((h.publish_minus_sample.p50 - 200.0).abs() < 0.5);
    assert!((h.receive_minus_publish.p50 - 30.0).abs() < 0.1);
    assert!((h.receive_minus_sample.p50 - 230.0).abs() < 0.5);
    assert_eq!(h.receive_minus_publish.count, 101);
    assert_eq!(h.receive_minus_sample.count, 100);
}

#[test]
fn interval_histograms_reach_the_log_file_and_come_back_as_spares() {
    let _watchdog = common::watchdog("hlog", 60);
    let base = monotonic_ns();
    let (mut ex, sink) = interval_channel(4, base);
    let path = std::env::temp_dir().join(format!(
        "incline-itest-{}-{}.hlog",
        std::process::id(),
        base
    ));
    let writer = sink.spawn_writer(&path).unwrap();
    let mut s = LoopStats::new(PERIOD);
    for interval in 0..5u64 {
        for k in 0..100u64 {
            let n = interval * 100 + k;
            let t = tick(n, base + n * PERIOD_NS, 5_000 + interval * 1000, 0);
            s.record_tick(&t);
            s.record_compute(&t, t.woke_ns + 20_000);
        }
        s.flush_interval(
            &mut ex,
            base + (interval + 1) * 100 * PERIOD_NS,
            "ctl.lateness",
            "ctl.compute",
        );
        // Lets the writer hand the spares back (4 spares, 2 per flush); if it is
        // slower, the flush is counted as dropped, which the checks allow for.
        std::thread::sleep(Duration::from_millis(300));
    }
    let dropped = ex.dropped();
    drop(ex);
    let written = writer.join().unwrap().unwrap();
    assert_eq!(
        written + dropped,
        10,
        "each flush hands off two histograms or counts them dropped"
    );
    assert!(written >= 4);
    let text = std::fs::read(&path).unwrap();
    let mut tags = 0;
    for entry in hdrhistogram::serialization::interval_log::IntervalLogIterator::new(&text) {
        if let Ok(hdrhistogram::serialization::interval_log::LogEntry::Interval(h)) = entry {
            assert!(h.tag().is_some());
            tags += 1;
        }
    }
    assert_eq!(tags as u64, written);
    let _ = std::fs::remove_file(&path);
    // The whole-run histograms are untouched by the hand-off.
    assert_eq!(s.summary().ticks, 500);
}

#[test]
fn full_offload_queue_drops_and_counts_instead_of_blocking() {
    let (tx, rx) = offload::<u32>(2);
    assert!(tx.send(1));
    assert!(tx.send(2));
    assert!(!tx.send(3));
    assert_eq!(tx.dropped(), 1);
    assert_eq!(rx.dropped(), 1);
    assert_eq!(rx.try_recv(), Ok(1));
    assert_eq!(rx.recv_timeout(Duration::from_millis(10)), Ok(2));
    assert_eq!(
        rx.recv_timeout(Duration::from_millis(10)),
        Err(Recv::Timeout)
    );
    drop(tx);
    assert_eq!(
        rx.recv_timeout(Duration::from_millis(10)),
        Err(Recv::Closed)
    );
}

#[test]
fn log_line_truncates_on_a_character_boundary() {
    let mut line = LogLine::new(7, Level::Warn);
    write!(line, "φ={:.2} ", 0.5).unwrap();
    assert_eq!(line.as_str(), "φ=0.50 ");
    assert!(!line.truncated());
    for _ in 0..LOG_LINE_BYTES {
        write!(line, "δ").unwrap();
    }
    assert!(line.truncated());
    assert!(line.as_str().len() <= LOG_LINE_BYTES);
    assert!(line.as_str().ends_with('δ'), "no half character at the end");
}

#[test]
fn timer_baseline_measures_every_tick_with_the_default_setting() {
    let _watchdog = common::watchdog("baseline", 60);
    let s = timer_baseline(PERIOD, Duration::from_millis(200), &RtConfig::default());
    assert!(s.count >= 50, "{s:?}");
    assert!(s.p50 <= s.p99 && s.p99 <= s.max);
}

#[test]
fn rt_report_carries_what_the_kernel_applied_not_what_was_asked() {
    use incline_runtime::rt::RtConfig;
    std::thread::spawn(|| {
        // Nothing asked: the normal scheduler, reported as such.
        let plain = RtConfig::default().apply();
        let a = plain.applied();
        assert_eq!(a.policy, "SCHED_OTHER");
        assert_eq!(a.fifo_priority, None);
        assert!(!a.dma_latency_held);
        assert!(!a.cpus.is_empty());

        // FIFO 10 on CPU 0 with the dma hold: each item is reported as in effect
        // exactly when the kernel took it (root: all; an ordinary user: none of
        // FIFO and dma, with a warning each).
        let rt = RtConfig::realtime(10, Some(0)).apply();
        let a = rt.applied().clone();
        let fifo_refused = rt.warnings.iter().any(|w| w.contains("SCHED_FIFO"));
        if fifo_refused {
            assert_eq!(a.fifo_priority, None);
            assert_eq!(a.policy, "SCHED_OTHER");
        } else {
            assert_eq!(a.fifo_priority, Some(10));
            assert_eq!(a.policy, "SCHED_FIFO");
            assert_eq!(a.priority, 10);
        }
        assert_eq!(a.cpu == Some(0), rt.cpu == Some(0));
        let dma_refused = rt.warnings.iter().any(|w| w.contains("cpu_dma_latency"));
        assert_eq!(
            a.dma_latency_held,
            !dma_refused && a.dma_latency_us == Some(0)
        );
        assert_eq!(a.spin_us, 50);
        let json = serde_json::to_value(&rt).unwrap();
        assert_eq!(json["applied"]["policy"], a.policy.as_str());
        // Leave the test binary's other threads alone: this thread ends here.
    })
    .join()
    .unwrap();
}
