//! The steady-state body of a real-time loop does not allocate: wait/latest,
//! wait_any, hop and loop statistics, interval hand-off, offload and the periodic
//! wait never touch the heap (counted by a global allocator after a warm-up).
//!
//! `Publisher::publish` is counted on its own: iceoryx2 0.10 allocates one small
//! `Rc` per loaned sample (`ChunkMutSharedState::new` via
//! `SingleThreadedArcSyncPolicy`) and frees it when the sample is sent, on every
//! code path of its publisher (`loan`, `loan_uninit`, `send_copy`). Nothing in our
//! code allocates there; the test pins that to at most one allocation per publish,
//! always freed before `publish` returns, so the heap cannot grow. When an iceoryx2
//! upgrade removes it, tighten the bound to zero.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use incline_runtime::ipc::{wait_any, Context, Wakeable};
use incline_runtime::msg::{Header, ImuSample, MotorCommand};
use incline_runtime::offload::{offload, Level, LogLine};
use incline_runtime::rt::{monotonic_ns, PeriodicLoop, RtConfig};
use incline_runtime::stats::{interval_channel, HopLatency, LoopStats};

struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static DEALLOCATIONS: AtomicU64 = AtomicU64::new(0);
thread_local! {
    /// Only the measured thread, only inside the measured sections, is counted.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

/// Size of the last counted allocation, bytes (for the report of what allocates).
static LAST_SIZE: AtomicU64 = AtomicU64::new(0);

fn note_size(size: usize) {
    if COUNTING.with(|c| c.get()) {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        LAST_SIZE.store(size as u64, Ordering::Relaxed);
    }
}

fn note_free() {
    if COUNTING.with(|c| c.get()) {
        DEALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
}

/// Runs `f` with counting on; returns (allocations, deallocations) it made.
fn counted<R>(on: bool, f: impl FnOnce() -> R) -> (R, u64, u64) {
    if !on {
        return (f(), 0, 0);
    }
    let (a0, d0) = (
        ALLOCATIONS.load(Ordering::Relaxed),
        DEALLOCATIONS.load(Ordering::Relaxed),
    );
    COUNTING.with(|c| c.set(true));
    let r = f();
    COUNTING.with(|c| c.set(false));
    (
        r,
        ALLOCATIONS.load(Ordering::Relaxed) - a0,
        DEALLOCATIONS.load(Ordering::Relaxed) - d0,
    )
}

// SAFETY: forwards to the system allocator unchanged.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note_size(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note_size(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note_size(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note_free();
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn steady_state_loop_body_does_not_allocate() {
    let _watchdog = common::watchdog("no_alloc", 120);
    let prefix = common::test_prefix("noalloc");
    let ctx = Context::new(&prefix).unwrap();
    let mut cmd_pub = ctx.publisher::<MotorCommand>("cmd").unwrap();
    let mut cmd_sub = ctx
        .subscriber::<MotorCommand>("cmd", Duration::from_millis(100))
        .unwrap();
    let mut imu_pub = ctx.publisher::<ImuSample>("imu").unwrap();
    let mut imu_sub = ctx
        .subscriber::<ImuSample>("imu", Duration::from_millis(100))
        .unwrap();
    let period = Duration::from_millis(1);
    let mut pacer = PeriodicLoop::with_config(
        period,
        &RtConfig {
            spin_us: 20,
            ..RtConfig::default()
        },
    );
    let mut stats = LoopStats::new(period);
    let mut hop = HopLatency::new();
    let (mut exchange, _sink) = interval_channel(64, monotonic_ns());
    let (log_tx, log_rx) = offload::<LogLine>(4);

    // Allocations outside publish, and inside publish (with their frees).
    let (mut other, mut in_publish, mut freed_in_publish, mut publishes) = (0u64, 0u64, 0u64, 0u64);
    let mut body = |i: u64, on: bool| {
        let (tick, a, _) = counted(on, || {
            let tick = pacer.wait_next();
            stats.record_tick(&tick);
            tick
        });
        other += a;
        let imu = ImuSample {
            header: Header {
                sample_time_ns: tick.woke_ns,
                ..Default::default()
            },
            ..Default::default()
        };
        let (r, a, d) = counted(on, || imu_pub.publish(imu));
        r.unwrap();
        (in_publish, freed_in_publish, publishes) = (
            in_publish + a,
            freed_in_publish + d,
            publishes + u64::from(on),
        );
        let (cmd, a, _) = counted(on, || {
            imu_sub.wait(Duration::from_millis(5)).unwrap();
            let imu = imu_sub.latest().unwrap().expect("imu just published");
            hop.record(&imu.msg.header, monotonic_ns());
            let mut cmd = MotorCommand::default();
            cmd.header.sample_time_ns = imu.msg.header.sample_time_ns;
            cmd.rotor_speed_radps = [i as f64; 4];
            cmd
        });
        other += a;
        let (r, a, d) = counted(on, || cmd_pub.publish(cmd));
        r.unwrap();
        (in_publish, freed_in_publish, publishes) = (
            in_publish + a,
            freed_in_publish + d,
            publishes + u64::from(on),
        );
        let ((), a, _) = counted(on, || {
            let mut topics: [&mut dyn Wakeable; 2] = [&mut cmd_sub, &mut imu_sub];
            wait_any(&mut topics, Duration::ZERO).unwrap();
            if let Some(c) = cmd_sub.take_new().unwrap() {
                hop.record(&c.msg.header, monotonic_ns());
            }
            if i.is_multiple_of(50) {
                let mut line = LogLine::new(tick.woke_ns, Level::Info);
                let _ = write!(
                    line,
                    "tick {} late {} ns rate {:.3}",
                    tick.index, tick.lateness_ns, 1.5
                );
                // The queue is tiny and never drained here: most sends are counted drops.
                log_tx.send(line);
                stats.flush_interval(
                    &mut exchange,
                    monotonic_ns(),
                    "loop.lateness",
                    "loop.compute",
                );
            }
            stats.record_compute(&tick, monotonic_ns());
        });
        other += a;
    };

    for i in 0..200 {
        body(i, false);
    }
    for i in 200..1200 {
        body(i, true);
    }

    assert!(
        log_tx.dropped() > 0,
        "the full queue drops instead of blocking"
    );
    assert_eq!(log_rx.len(), 4);
    assert_eq!(stats.ticks(), 1200);
    assert!(hop.summary().receive_minus_publish.count >= 1200);
    assert_eq!(other, 0, "allocations in the loop body outside publish");
    assert_eq!(publishes, 2000);
    eprintln!(
        "publish: {in_publish} allocations in {publishes} publishes (last one {} bytes), \
         {freed_in_publish} freed; loop body outside publish: {other}",
        LAST_SIZE.load(Ordering::Relaxed)
    );
    assert!(
        in_publish <= publishes,
        "{in_publish} allocations in {publishes} publishes: more than iceoryx2's one per loan"
    );
    assert_eq!(
        freed_in_publish, in_publish,
        "every allocation made inside publish is freed before it returns"
    );
}
