//! The mocap client's receive path allocates nothing per frame: `PoseReceiver::next`
//! (socket → codec into the reused frame → frame map → gate → `MocapPose`) is counted
//! by a global allocator that counts only on the measuring thread, against our
//! NatNet server (unicast) and Qualisys RT server on loopback in other threads.

mod common;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use common::*;
use incline_mocap::config::{MocapConfig, ServerConfig};
use incline_mocap::net::{PoseEvent, PoseReceiver};
use incline_mocap::UpAxis;

struct Counting;
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

fn note() {
    if COUNTING.with(|c| c.get()) {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    }
}

// SAFETY: forwards to the system allocator unchanged.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Takes `warmup` frames, then counts the allocations of the next `n` (accepted ones
/// must be most of them: the server's body 1 is always tracked).
fn count_allocations(rx: &mut PoseReceiver, warmup: usize, n: usize) -> (u64, usize) {
    let mut accepted = 0;
    let mut frames = 0;
    let mut allocs = 0;
    while frames < warmup + n {
        let measure = frames >= warmup;
        let a0 = ALLOCATIONS.load(Ordering::Relaxed);
        COUNTING.with(|c| c.set(measure));
        let e = rx.next(Duration::from_secs(3));
        COUNTING.with(|c| c.set(false));
        let e = e.unwrap().expect("a frame within 3 s");
        if measure {
            allocs += ALLOCATIONS.load(Ordering::Relaxed) - a0;
            accepted += usize::from(matches!(e, PoseEvent::Accepted(_)));
        }
        frames += 1;
    }
    (allocs, accepted)
}

#[test]
fn natnet_and_qualisys_receive_paths_do_not_allocate() {
    // NatNet, unicast (the keep-alive requests on the command socket included).
    let (port, stop, h) = natnet_server(ServerConfig {
        command_port: 0,
        data_port: 0,
        ..ServerConfig::default()
    });
    let cfg = MocapConfig {
        source: format!("natnet://127.0.0.1:{port}"),
        rigid_body_id: 1,
        up_axis: UpAxis::Y,
        ..MocapConfig::default()
    };
    let mut rx = PoseReceiver::connect(&cfg).unwrap();
    let (allocs, accepted) = count_allocations(&mut rx, 20, 240);
    stop.store(true, Ordering::Relaxed);
    h.join().unwrap();
    println!("natnet: 240 frames, {accepted} accepted, {allocs} allocations");
    assert!(accepted >= 230, "{accepted} of 240 accepted");
    assert_eq!(allocs, 0, "NatNet receive path allocated");

    // Qualisys RT.
    let (addr, stop, h) = serve_qtm();
    let cfg = MocapConfig {
        source: format!("qtm://127.0.0.1:{}", addr.port()),
        rigid_body_id: 1,
        up_axis: UpAxis::Z,
        ..MocapConfig::default()
    };
    let mut rx = PoseReceiver::connect(&cfg).unwrap();
    let (allocs, accepted) = count_allocations(&mut rx, 20, 240);
    stop.store(true, Ordering::Relaxed);
    let _ = h.join().unwrap();
    println!("qualisys: 240 frames, {accepted} accepted, {allocs} allocations");
    assert!(accepted >= 230, "{accepted} of 240 accepted");
    assert_eq!(allocs, 0, "Qualisys receive path allocated");
}
