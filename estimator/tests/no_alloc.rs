//! The hot paths allocate nothing: `Estimator::on_imu`, `on_mocap`,
//! `on_motor_speeds`, `estimate` and `Sensors::update` are run under a counting
//! global allocator. (One test in this binary, so no other thread allocates.)

mod common;
use common::*;
use incline_estimator::{Estimator, EstimatorParams};
use incline_sim::sensors::{SensorParams, Sensors};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

struct Counting;
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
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
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    let mut checksum = 0.0;
    for k in 0..=(3.0e9 as u64 / STEP_NS) {
        let t_ns = k * STEP_NS;
        let out = sensors.update(t_ns, &sensor_truth(&truth_at(t_ns as f64 * 1e-9)));
        est.on_motor_speeds(&[400.0; 4]);
        feed(&mut est, out.mocap.as_ref(), out.imu.as_ref());
        checksum += est.estimate().pos_world_m[0];
    }
    let after = ALLOCATIONS.load(Ordering::Relaxed);
    assert!(checksum.is_finite());
    assert!(est.counters().gated_outliers > 0, "the gating path ran");
    assert_eq!(after - before, 0, "allocations in the hot path");
}
