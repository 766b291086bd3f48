//! The hot paths allocate nothing: `Estimator::on_imu`, `on_mocap`,
//! `on_motor_speeds`, `estimate` and `Sensors::update` are run under a counting
//! global allocator that counts the allocations of the test's own thread (libtest's
//! main thread may allocate while it waits, which made a global count flaky under load).

mod common;
use common::*;
use incline_estimator::{Estimator, EstimatorParams};
use incline_sim::sensors::{SensorParams, Sensors};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;
thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

fn allocations() -> u64 {
    ALLOCATIONS.with(|c| c.get())
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // `try_with`: the thread-local may already be gone while a thread exits.
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn sensor_steps_and_estimator_updates_do_not_allocate() {
    let sp = SensorParams {
        mocap_dropouts_s: vec![[1.0, 0.3]],
        mocap_outlier_probability: 0.05,
        ..SensorParams::default()
    };
    let mut sensors = Sensors::new(&sp, 3);
    let mut est = Estimator::new(&EstimatorParams::default(), tether());
    let before = allocations();
    let mut checksum = 0.0;
    for k in 0..=(3.0e9 as u64 / STEP_NS) {
        let t_ns = k * STEP_NS;
        let out = sensors.update(t_ns, &sensor_truth(&truth_at(t_ns as f64 * 1e-9)));
        est.on_motor_speeds(&[400.0; 4]);
        feed(&mut est, out.mocap.as_ref(), out.imu.as_ref());
        checksum += est.estimate().pos_world_m[0];
    }
    let after = allocations();
    assert!(checksum.is_finite());
    assert!(est.counters().gated_outliers > 0, "the gating path ran");
    assert_eq!(after - before, 0, "allocations in the hot path");
}
