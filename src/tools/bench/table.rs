//! The benchmark's table (what CI prints).

use super::*;

/// The benchmark's table (what CI prints).
pub fn table(r: &BenchReport) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let ratio = |x: Option<f64>| x.map_or("  n/a".to_string(), |v| format!("{v:.2}"));
    let _ = writeln!(
        s,
        "incline bench: {:.1} s mission time ({}), {:.1} s wall, motor path {}, load {}",
        r.sim_time_s,
        r.ended,
        r.wall_time_s,
        r.motor_path,
        if r.load {
            format!("on ({} threads)", r.load_threads)
        } else {
            "off".into()
        }
    );
    let _ = writeln!(
        s,
        "timing (µs)          nominal     rate | wake-up late p50    p99  p99.9    max | compute p50    p99  p99.9    max | misses | ×base p50    p99 | ×cyclictest p50    p99"
    );
    for (name, t) in &r.timing {
        let l = t.summary.wakeup_lateness_us;
        let c = t.summary.compute_us;
        let _ = writeln!(
            s,
            "  {:<18} {:>7.1} {:>8.1} | {:>16.1} {:>6.1} {:>6.1} {:>6.1} | {:>11.1} {:>6.1} {:>6.1} {:>6.1} | {:>6} | {:>9} {:>6} | {:>15} {:>6}",
            name,
            t.nominal_rate_hz,
            t.summary.rate_hz,
            l.p50,
            l.p99,
            l.p999,
            l.max,
            c.p50,
            c.p99,
            c.p999,
            c.max,
            t.summary.deadline_misses,
            ratio(t.ratio_p50),
            ratio(t.ratio_p99),
            ratio(t.cyclictest_ratio_p50),
            ratio(t.cyclictest_ratio_p99)
        );
    }
    let mut notes: Vec<&str> = r
        .timing
        .values()
        .filter_map(|t| t.ratio_note.as_deref())
        .collect();
    notes.dedup();
    for n in notes {
        let _ = writeln!(s, "    (n/a: {n})");
    }
    let _ = writeln!(
        s,
        "    (×base: lateness / the timer probe's, which sleeps to each deadline without spinning; \
         timed loops that spin their last µs before the deadline beat it (< 1), event-woken loops \
         add the publisher's wake-up)"
    );
    let b = &r.baseline;
    let _ = writeln!(
        s,
        "  {:<18} {:>7.1} {:>8} | {:>16.1} {:>6.1} {:>6.1} {:>6.1} |   timer probe {:.1} s, {} samples, FIFO {:?}, CPU {:?}, dma {}",
        "baseline",
        1e6 / b.period_us.max(1e-9),
        "",
        b.wakeup_lateness_us.p50,
        b.wakeup_lateness_us.p99,
        b.wakeup_lateness_us.p999,
        b.wakeup_lateness_us.max,
        b.duration_s,
        b.wakeup_lateness_us.count,
        b.rt.fifo_priority,
        b.rt.cpu,
        b.rt.dma_latency_held
    );
    match (&r.cyclictest, &r.cyclictest_note) {
        (Some(c), _) => {
            let _ = writeln!(
                s,
                "  {:<18} {:>7.1} {:>8} | {:>16.1} {:>6.1} {:>6.1} {:>6.1} |   {} samples, {}",
                "cyclictest",
                1e6 / CYCLICTEST_INTERVAL_US as f64,
                "",
                c.p50,
                c.p99,
                c.p999,
                c.max,
                c.count,
                c.when
            );
        }
        (None, Some(n)) => {
            let _ = writeln!(s, "  cyclictest: {n}");
        }
        (None, None) => {}
    }
    let _ = writeln!(
        s,
        "latency (µs)                      hop p50    p99  p99.9    max | sample→here p50    p99"
    );
    let l = &r.latency_us;
    for (name, h) in [
        ("imu → estimator", &l.imu),
        ("mocap → estimator", &l.mocap),
        ("estimate → controller", &l.estimate),
        ("motor command → sim", &l.motor_command),
        ("motor command → UDP (bridge)", &l.motor_command_to_udp),
    ] {
        let t = h.receive_minus_publish;
        let _ = writeln!(
            s,
            "  {:<30} {:>7.1} {:>6.1} {:>6.1} {:>6.1} | {:>15.1} {:>6.1}",
            name,
            t.p50,
            t.p99,
            t.p999,
            t.max,
            h.receive_minus_sample.p50,
            h.receive_minus_sample.p99
        );
    }
    let e = &l.end_to_end;
    let _ = writeln!(
        s,
        "  end to end (IMU sample → motor command at the plant): p50 {:.1}  p99 {:.1}  p99.9 {:.1}  max {:.1}  ({} samples)",
        e.p50, e.p99, e.p999, e.max, e.count
    );
    if r.motor_path == "mavlink" {
        let t = &l.timesync_rtt;
        let _ = writeln!(
            s,
            "  TIMESYNC round trip (bridge ↔ stand-in): p50 {:.1}  p99 {:.1}  max {:.1}  ({} samples)",
            t.p50, t.p99, t.max, t.count
        );
    }
    let _ = writeln!(
        s,
        "controller trigger (µs)  IMU→motor frame p50    p99  p99.9 | ×timer p50    p99 | IMU→stand-in p50    p99 | ×timer p50    p99 | controller late p50    p99 ×base p50    p99 | estimates missed"
    );
    for t in &r.triggers {
        let (f, st) = (&t.imu_to_motor_frame, &t.imu_to_standin);
        let (late, rp50, rp99) = t
            .controller
            .as_ref()
            .map_or((Default::default(), None, None), |c| {
                (c.summary.wakeup_lateness_us, c.ratio_p50, c.ratio_p99)
            });
        let late: LatencySummary = late;
        let _ = writeln!(
            s,
            "  {:<22} {:>15.1} {:>6.1} {:>6.1} | {:>10} {:>6} | {:>16.1} {:>6.1} | {:>10} {:>6} | {:>19.1} {:>6.1} {:>9} {:>6} | {:>5} of {}",
            t.controller_trigger,
            f.p50,
            f.p99,
            f.p999,
            ratio(t.imu_to_motor_frame_ratio_p50),
            ratio(t.imu_to_motor_frame_ratio_p99),
            st.p50,
            st.p99,
            ratio(t.imu_to_standin_ratio_p50),
            ratio(t.imu_to_standin_ratio_p99),
            late.p50,
            late.p99,
            ratio(rp50),
            ratio(rp99),
            t.estimates_missed.map_or("?".into(), |n| n.to_string()),
            t.mission_estimates.map_or("?".into(), |n| n.to_string()),
        );
    }
    if r.gross_failures.is_empty() {
        let _ = writeln!(
            s,
            "incline bench: OK (every loop ≥ {:.0}% of its rate, no process died; percentiles are reported, not judged)",
            MIN_RATE_FRACTION * 100.0
        );
    } else {
        for g in &r.gross_failures {
            let _ = writeln!(s, "incline bench: GROSS FAILURE: {g}");
        }
    }
    s
}
