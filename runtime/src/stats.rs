//! Timing instrumentation of the incline loops and hops (docs/design.md §6 `timing` and
//! `latency_us`): preallocated HdrHistograms that the real-time loops record into
//! without allocating, serde summaries for the reports, and HdrHistogram interval
//! logs written by a normal thread.
//!
//! A loop records its [`Tick`]s and compute times into [`LoopStats`]; a consumer
//! records every message it takes into a [`HopLatency`] (publish − sample, receive −
//! publish, receive − sample) from the timestamps the message carries. Every
//! `interval` the loop hands its interval histograms to an [`IntervalExchange`] (a
//! swap with a spare, no allocation); the [`IntervalLogSink`] writes them to an
//! `.hlog` file off the real-time thread.

use std::io::Write;
use std::path::Path;
use std::time::Duration;

use crossbeam::channel::{self, Receiver, RecvTimeoutError, Sender, TrySendError};
use hdrhistogram::serialization::interval_log::{IntervalLogWriterBuilder, Tag};
use hdrhistogram::serialization::V2DeflateSerializer;
use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

use crate::clock::Tick;
use crate::msg::Header;

/// Lowest and highest value the histograms track, ns, and their precision.
pub const HIST_LOWEST_NS: u64 = 1;
pub const HIST_HIGHEST_NS: u64 = 10_000_000_000;
pub const HIST_SIGFIG: u8 = 3;

/// A histogram of nanoseconds, 1 ns ..= 10 s at 3 significant figures, fully
/// allocated up front so recording never allocates.
pub fn new_histogram() -> Histogram<u64> {
    // The bounds are constants that hdrhistogram accepts.
    Histogram::new_with_bounds(HIST_LOWEST_NS, HIST_HIGHEST_NS, HIST_SIGFIG)
        .expect("constant histogram bounds are valid")
}

/// Percentiles of one latency, µs (docs/design.md §6: `p50`, `p99`, `p999`, `max`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LatencySummary {
    pub p50: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    pub mean: f64,
    /// Number of values behind the percentiles.
    pub count: u64,
}

impl LatencySummary {
    pub fn of(h: &Histogram<u64>) -> Self {
        if h.is_empty() {
            return Self::default();
        }
        let us = |ns: u64| ns as f64 / 1000.0;
        Self {
            p50: us(h.value_at_quantile(0.50)),
            p99: us(h.value_at_quantile(0.99)),
            p999: us(h.value_at_quantile(0.999)),
            max: us(h.max()),
            mean: h.mean() / 1000.0,
            count: h.len(),
        }
    }
}

/// One loop's line of the timing table (docs/design.md §6 `timing`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LoopSummary {
    /// Served ticks per second of wall time between the first and the last tick.
    pub rate_hz: f64,
    /// Wake-up time − deadline.
    pub wakeup_lateness_us: LatencySummary,
    /// |tick-to-tick interval − period|.
    pub period_error_us: LatencySummary,
    /// Wake-up to end of the loop body.
    pub compute_us: LatencySummary,
    /// `skipped + overruns`.
    pub deadline_misses: u64,
    /// Deadlines skipped because the loop woke more than a period late.
    pub skipped: u64,
    /// Ticks whose body finished after the next deadline.
    pub overruns: u64,
    pub ticks: u64,
}

/// Timing of one periodic (or event-driven) loop. Every `record_*` is allocation-free.
pub struct LoopStats {
    period_ns: u64,
    lateness: Histogram<u64>,
    period_error: Histogram<u64>,
    compute: Histogram<u64>,
    interval_lateness: Histogram<u64>,
    interval_compute: Histogram<u64>,
    interval_start_ns: u64,
    ticks: u64,
    skipped: u64,
    overruns: u64,
    first_woke_ns: u64,
    last_woke_ns: u64,
}

impl std::fmt::Debug for LoopStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoopStats")
            .field("period_ns", &self.period_ns)
            .field("ticks", &self.ticks)
            .finish()
    }
}

impl LoopStats {
    /// Stats of a loop with the given nominal period (for event-driven loops, the
    /// expected publisher period).
    pub fn new(period: Duration) -> Self {
        Self {
            period_ns: u64::try_from(period.as_nanos()).unwrap_or(u64::MAX),
            lateness: new_histogram(),
            period_error: new_histogram(),
            compute: new_histogram(),
            interval_lateness: new_histogram(),
            interval_compute: new_histogram(),
            interval_start_ns: 0,
            ticks: 0,
            skipped: 0,
            overruns: 0,
            first_woke_ns: 0,
            last_woke_ns: 0,
        }
    }

    /// Records a tick's lateness, its interval to the previous tick and the deadlines
    /// it skipped.
    pub fn record_tick(&mut self, tick: &Tick) {
        if self.ticks == 0 {
            self.first_woke_ns = tick.woke_ns;
            self.interval_start_ns = tick.woke_ns;
        } else {
            let interval = tick.woke_ns.saturating_sub(self.last_woke_ns);
            self.period_error
                .saturating_record(interval.abs_diff(self.period_ns));
        }
        self.lateness.saturating_record(tick.lateness_ns);
        self.interval_lateness.saturating_record(tick.lateness_ns);
        self.skipped += tick.missed;
        self.last_woke_ns = tick.woke_ns;
        self.ticks += 1;
    }

    /// Records the body's compute time (`done_ns − tick.woke_ns`) and whether it ran
    /// past the next deadline.
    pub fn record_compute(&mut self, tick: &Tick, done_ns: u64) {
        let compute = done_ns.saturating_sub(tick.woke_ns);
        self.compute.saturating_record(compute);
        self.interval_compute.saturating_record(compute);
        if done_ns > tick.deadline_ns.saturating_add(self.period_ns) {
            self.overruns += 1;
        }
    }

    /// Records a wake-up of an event-driven loop: `woke_ns` and the time of the event
    /// that caused it (e.g. the message's publish time) give the lateness; no deadline
    /// accounting.
    pub fn record_event(&mut self, event_ns: u64, woke_ns: u64) {
        let tick = Tick {
            deadline_ns: event_ns,
            woke_ns,
            lateness_ns: woke_ns.saturating_sub(event_ns),
            missed: 0,
            index: self.ticks,
        };
        self.record_tick(&tick);
    }

    /// Records a compute time alone (event-driven loops).
    pub fn record_compute_ns(&mut self, compute_ns: u64) {
        self.compute.saturating_record(compute_ns);
        self.interval_compute.saturating_record(compute_ns);
    }

    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    pub fn summary(&self) -> LoopSummary {
        let elapsed_ns = self.last_woke_ns.saturating_sub(self.first_woke_ns);
        let rate_hz = if self.ticks > 1 && elapsed_ns > 0 {
            (self.ticks - 1) as f64 / (elapsed_ns as f64 * 1e-9)
        } else {
            0.0
        };
        LoopSummary {
            rate_hz,
            wakeup_lateness_us: LatencySummary::of(&self.lateness),
            period_error_us: LatencySummary::of(&self.period_error),
            compute_us: LatencySummary::of(&self.compute),
            deadline_misses: self.skipped + self.overruns,
            skipped: self.skipped,
            overruns: self.overruns,
            ticks: self.ticks,
        }
    }

    /// The whole-run lateness histogram (e.g. to merge or to write a final log).
    pub fn lateness_histogram(&self) -> &Histogram<u64> {
        &self.lateness
    }

    pub fn compute_histogram(&self) -> &Histogram<u64> {
        &self.compute
    }

    /// Hands the interval histograms since the last call (lateness as
    /// `"{tag}.lateness"`-style `lateness_tag`, compute as `compute_tag`) to the log
    /// writer. Allocation-free: swaps them with spares; when no spare is free the
    /// interval keeps accumulating and the exchange counts a drop.
    pub fn flush_interval(
        &mut self,
        exchange: &mut IntervalExchange,
        now_ns: u64,
        lateness_tag: &'static str,
        compute_tag: &'static str,
    ) {
        let start = self.interval_start_ns;
        let lateness_sent =
            exchange.hand_off(lateness_tag, start, now_ns, &mut self.interval_lateness);
        exchange.hand_off(compute_tag, start, now_ns, &mut self.interval_compute);
        if lateness_sent {
            self.interval_start_ns = now_ns;
        }
    }
}

/// One latency distribution from timestamp pairs.
pub struct Latency {
    hist: Histogram<u64>,
}

impl std::fmt::Debug for Latency {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Latency")
            .field("count", &self.hist.len())
            .finish()
    }
}

impl Default for Latency {
    fn default() -> Self {
        Self {
            hist: new_histogram(),
        }
    }
}

impl Latency {
    /// Records `to_ns − from_ns` (0 when the clock order is reversed).
    pub fn record_span(&mut self, from_ns: u64, to_ns: u64) {
        self.hist.saturating_record(to_ns.saturating_sub(from_ns));
    }

    pub fn record_ns(&mut self, ns: u64) {
        self.hist.saturating_record(ns);
    }

    pub fn summary(&self) -> LatencySummary {
        LatencySummary::of(&self.hist)
    }

    pub fn histogram(&self) -> &Histogram<u64> {
        &self.hist
    }
}

/// Per-hop latencies of one topic as seen by one consumer (docs/design.md §6 `latency_us`).
#[derive(Debug, Default)]
pub struct HopLatency {
    /// publish − sample: processing time upstream of the hop.
    pub publish: Latency,
    /// receive − publish: the shared-memory hop itself (including the wake-up).
    pub transport: Latency,
    /// receive − sample: sensor sample to this consumer.
    pub since_sample: Latency,
}

/// Summary of a [`HopLatency`], µs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct HopSummary {
    pub publish_minus_sample: LatencySummary,
    pub receive_minus_publish: LatencySummary,
    pub receive_minus_sample: LatencySummary,
}

impl HopLatency {
    pub fn new() -> Self {
        Self::default()
    }

    /// Records a message received at `receive_ns`. A zero `sample_time_ns` (no sensor
    /// behind the message) only records the transport.
    pub fn record(&mut self, header: &Header, receive_ns: u64) {
        self.transport
            .record_span(header.publish_time_ns, receive_ns);
        if header.sample_time_ns != 0 {
            self.publish
                .record_span(header.sample_time_ns, header.publish_time_ns);
            self.since_sample
                .record_span(header.sample_time_ns, receive_ns);
        }
    }

    pub fn summary(&self) -> HopSummary {
        HopSummary {
            publish_minus_sample: self.publish.summary(),
            receive_minus_publish: self.transport.summary(),
            receive_minus_sample: self.since_sample.summary(),
        }
    }
}

/// A filled interval histogram on its way to the log writer.
pub struct IntervalHistogram {
    pub tag: &'static str,
    pub start_ns: u64,
    pub end_ns: u64,
    pub hist: Histogram<u64>,
}

/// Real-time side of the interval-log hand-off.
pub struct IntervalExchange {
    full: Sender<IntervalHistogram>,
    free: Receiver<Histogram<u64>>,
    dropped: u64,
}

impl std::fmt::Debug for IntervalExchange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IntervalExchange")
            .field("dropped", &self.dropped)
            .finish()
    }
}

/// Writer side: receives filled histograms, writes them, returns them reset.
pub struct IntervalLogSink {
    full: Receiver<IntervalHistogram>,
    free: Sender<Histogram<u64>>,
    base_ns: u64,
}

impl std::fmt::Debug for IntervalLogSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("IntervalLogSink")
            .field("base_ns", &self.base_ns)
            .finish()
    }
}

/// A hand-off with `spares` preallocated histograms (two per loop plus a margin is
/// plenty: the writer returns them within one interval). `base_ns` is the run's time
/// origin for the log's interval timestamps.
pub fn interval_channel(spares: usize, base_ns: u64) -> (IntervalExchange, IntervalLogSink) {
    let (full_tx, full_rx) = channel::bounded(spares.max(1));
    let (free_tx, free_rx) = channel::bounded(spares.max(1));
    for _ in 0..spares {
        let _ = free_tx.try_send(new_histogram());
    }
    (
        IntervalExchange {
            full: full_tx,
            free: free_rx,
            dropped: 0,
        },
        IntervalLogSink {
            full: full_rx,
            free: free_tx,
            base_ns,
        },
    )
}

impl IntervalExchange {
    /// Swaps `hist` with a spare and sends the filled one; false (and `hist` keeps
    /// accumulating) when no spare is free.
    pub fn hand_off(
        &mut self,
        tag: &'static str,
        start_ns: u64,
        end_ns: u64,
        hist: &mut Histogram<u64>,
    ) -> bool {
        let Ok(mut spare) = self.free.try_recv() else {
            self.dropped += 1;
            return false;
        };
        std::mem::swap(hist, &mut spare);
        match self.full.try_send(IntervalHistogram {
            tag,
            start_ns,
            end_ns,
            hist: spare,
        }) {
            Ok(()) => true,
            Err(TrySendError::Full(back) | TrySendError::Disconnected(back)) => {
                // Put the data back so it is not lost; the spare we took goes unused.
                let mut back = back.hist;
                std::mem::swap(hist, &mut back);
                self.dropped += 1;
                false
            }
        }
    }

    /// Hand-offs that found no spare or no room.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

impl IntervalLogSink {
    /// Writes an HdrHistogram interval log (V2 + deflate, the format of
    /// HistogramLogProcessor and HdrHistogram's plotters) to `path` on a new thread
    /// until every [`IntervalExchange`] is dropped. Returns the number of intervals
    /// written.
    pub fn spawn_writer(
        self,
        path: &Path,
    ) -> std::io::Result<std::thread::JoinHandle<std::io::Result<u64>>> {
        let file = std::fs::File::create(path)?;
        std::thread::Builder::new()
            .name("hlog-writer".into())
            .spawn(move || {
                // Off the real-time path even when spawned by a FIFO thread.
                let _ = crate::sched::demote_current_thread();
                self.run(file)
            })
    }

    fn run(self, file: std::fs::File) -> std::io::Result<u64> {
        let mut out = std::io::BufWriter::new(file);
        let mut serializer = V2DeflateSerializer::new();
        let mut writer = IntervalLogWriterBuilder::new()
            .add_comment("incline loop timing, values in ns")
            .with_start_time(std::time::SystemTime::now())
            .begin_log_with(&mut out, &mut serializer)?;
        let mut written = 0;
        loop {
            match self.full.recv_timeout(Duration::from_millis(200)) {
                Ok(mut item) => {
                    let start = Duration::from_nanos(item.start_ns.saturating_sub(self.base_ns));
                    let dur = Duration::from_nanos(item.end_ns.saturating_sub(item.start_ns));
                    writer
                        .write_histogram(&item.hist, start, dur, Tag::new(item.tag))
                        .map_err(|e| std::io::Error::other(format!("{e:?}")))?;
                    written += 1;
                    item.hist.reset();
                    let _ = self.free.try_send(item.hist);
                }
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
        drop(writer);
        out.flush()?;
        Ok(written)
    }
}
