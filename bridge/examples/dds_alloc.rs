//! How many heap allocations the DDS bridge's loop body makes on its own thread:
//! `DdsBridge::on_motor_command` + `BridgeIo::publish(tick)` (ActuatorMotors,
//! OffboardControlMode, VehicleCommand through rustdds) + `BridgeIo::poll` (the stand-in's
//! vehicle_status, sensor_combined, battery_status, acks), against the DDS stand-in's real
//! participant on loopback, once the sequence is Active. Printed, not asserted: rustdds
//! 0.15 serializes every written sample into a fresh `Vec` and hands every read sample
//! out by value, so the count is rustdds's (see docs/design.md §5).
//!
//! `cargo run --release -p incline-bridge --features dds --example dds_alloc`

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use incline_bridge::dds::link::{DdsBridge, DdsBridgeParams};
use incline_bridge::dds::participant::{BridgeIo, StandInIo};
use incline_bridge::dds::standin::{DdsStandIn, DdsStandInParams};
use incline_bridge::link::Sequence;
use incline_runtime::msg::{Header, ImuSample, MotorCommand};

struct Counting;
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

// SAFETY: forwards to the system allocator unchanged.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(|c| c.get()) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

const OFFSET_NS: i64 = 1_700_000_000_000_000_000;

fn main() {
    let n = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    let domain = 1 + ((n ^ std::process::id()) % 200) as u16;
    let bp = DdsBridgeParams {
        domain_id: domain,
        offboard_stream_s: 0.5,
        command_timeout_s: 0.05,
        ..DdsBridgeParams::default()
    };
    let sp = DdsStandInParams {
        domain_id: domain,
        dds_clock_offset_ns: OFFSET_NS,
        ..DdsStandInParams::default()
    };
    let mut bio = BridgeIo::new(&bp).unwrap();
    let mut sio = StandInIo::new(&sp).unwrap();
    let mut bridge = DdsBridge::new(bp);
    bridge.set_clock_offset_ns(OFFSET_NS);
    let mut standin = DdsStandIn::new(sp);
    let start = Instant::now();
    let (mut wakes, mut allocs, mut write_allocs, mut samples, mut imu) =
        (0u64, 0u64, 0u64, 0u64, 0u64);
    let motors_at_start = std::cell::Cell::new(None);
    let mut seq = 0;
    while start.elapsed() < Duration::from_secs(30) && wakes < 1000 {
        let t = start.elapsed().as_nanos() as u64 + 1_000_000_000;
        seq += 1;
        let header = Header {
            sample_time_ns: t,
            publish_time_ns: t,
            seq,
        };
        let cmd = MotorCommand {
            header,
            rotor_speed_radps: [400.0; 4],
            armed: 1,
            ..MotorCommand::default()
        };
        let active = matches!(bridge.sequence(), Sequence::Active { .. });
        if active && motors_at_start.get().is_none() {
            motors_at_start.set(Some(bridge.stats().motors_sent));
        }
        let a0 = ALLOCATIONS.load(Ordering::Relaxed);
        COUNTING.with(|c| c.set(active));
        bridge.on_motor_command(t, &cmd);
        bio.publish(bridge.tick(t));
        let a1 = ALLOCATIONS.load(Ordering::Relaxed);
        let got = bio.poll(t, &mut bridge, |_| imu += 1) as u64;
        COUNTING.with(|c| c.set(false));
        if active {
            allocs += ALLOCATIONS.load(Ordering::Relaxed) - a0;
            write_allocs += a1 - a0;
            samples += got;
            wakes += 1;
        }
        sio.poll(t, &mut standin);
        standin.on_imu(
            t,
            &ImuSample {
                header,
                gyro_body_radps: [0.0; 3],
                accel_body_mps2: [0.0, 0.0, -9.81],
            },
        );
        sio.publish(standin.tick(t));
        std::thread::sleep(Duration::from_millis(2));
    }
    let written = bridge.stats().motors_sent - motors_at_start.get().unwrap_or(0);
    println!(
        "DDS bridge loop (rustdds): {wakes} wake-ups Active, {written} ActuatorMotors written, \
         {samples} samples read ({imu} IMU), {allocs} allocations on the loop's thread = \
         {:.1} per wake-up ({:.1} per ActuatorMotors write with the state machine's step, \
         {:.1} per sample read)",
        allocs as f64 / wakes.max(1) as f64,
        write_allocs as f64 / written.max(1) as f64,
        (allocs - write_allocs) as f64 / samples.max(1) as f64
    );
}
