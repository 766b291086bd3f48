//! `incline up` as a user runs it: the landing through real processes over shared
//! memory, a clean stop on Ctrl-C, a killed process reported and cleaned up, and the
//! controller's loop body free of allocations. Each test has its own run prefix and
//! a watchdog; none asserts a duration or a percentile (only gross rate failures).
//! The process tests run one at a time: the loops are pinned to the two CPUs.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
mod common;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::Duration;

use common::{assert_clean, read_json, report_path, signal, watchdog, Launcher};
use incline::config::Config;
use incline::nodes::controller::ControllerNode;
use incline_controller::Scenario;
use incline_runtime::ipc::{leftover_files, unique_prefix, Context};
use incline_runtime::msg::{Header, StateEstimate};
use incline_runtime::rt::{monotonic_ns, Tick};

/// One run at a time.
static RUNS: Mutex<()> = Mutex::new(());
/// One allocation-counting test at a time: run side by side in this process, each
/// counted a few dozen more 48-byte allocations (the size of iceoryx2's per-publish
/// `Rc`) than it published, alone never; the cause is not known yet.
static COUNTING_TESTS: Mutex<()> = Mutex::new(());

#[test]
fn landing_through_the_processes_touches_down_within_twice_the_in_process_bounds() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("landing", 120);
    let report = report_path("up-test-landing");
    let mut up = Launcher::start(&[
        "--scenario",
        "landing",
        "--report",
        report.to_str().unwrap(),
    ]);
    assert!(up.wait_for("incline up: run "), "no run line");
    let code = up.finish();
    let (prefix, pids) = up.run_info();
    assert_eq!(code, 0, "incline up failed");
    assert_clean(&prefix, &pids);

    let r = read_json(&report);
    let _ = std::fs::remove_file(&report);
    assert_eq!(r["scenario"], "landing");
    assert_eq!(r["landed"], true);
    assert_eq!(r["after_motors_off"]["lifted"], false);
    let td = &r["touchdown"];
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or_else(|| panic!("key {k}"));
    assert!(f(td, "position_error_m") < 0.02, "{td}");
    assert!(f(td, "attitude_error_deg") < 2.0, "{td}");
    assert!(f(td, "speed_mps") < 0.10, "{td}");
    assert!(f(td, "angular_rate_dps") < 10.0, "{td}");
    for k in [
        "min_tension_n",
        "max_rotor_speed_radps",
        "sim_time_s",
        "wall_time_s",
    ] {
        assert!(r[k].is_number(), "{k}");
    }
    for k in [
        "position_rms_m",
        "velocity_rms_mps",
        "attitude_rms_deg",
        "tension_rms_n",
    ] {
        assert!(r["estimator"][k].is_number(), "estimator.{k}");
    }
    for name in ["controller", "sim", "estimator"] {
        let t = &r["timing"][name];
        for k in ["p50", "p99", "p999", "max"] {
            assert!(
                t["wakeup_lateness_us"][k].is_number(),
                "{name} lateness {k}"
            );
        }
        assert!(t["compute_us"]["p50"].is_number());
        assert!(t["deadline_misses"].is_u64());
        assert!(t["rate_hz"].is_number());
    }
    // Gross failures only: the loops ran at their rates.
    assert!(f(&r["timing"]["controller"], "rate_hz") > 400.0);
    assert!(f(&r["timing"]["sim"], "rate_hz") > 800.0);
    let mocap = r["counters"]["estimator"]["mocap_received"]
        .as_u64()
        .unwrap() as f64;
    assert!(mocap / f(&r, "sim_time_s") > 100.0, "mocap rate");
    for hop in ["imu", "mocap", "estimate", "motor_command"] {
        assert!(
            r["latency_us"][hop]["receive_minus_publish"]["count"].as_u64() > Some(0),
            "{hop}"
        );
    }
    assert!(r["latency_us"]["end_to_end"]["p50"].as_f64() > Some(0.0));
    // The default motor path: controller → bridge → MAVLink → the sim's stand-in.
    assert_eq!(r["motor_path"], "mavlink");
    assert!(r["autopilot_armed_after_s"].is_number());
    assert!(
        r["latency_us"]["motor_command_to_udp"]["receive_minus_publish"]["count"].as_u64()
            > Some(0)
    );
    assert!(r["latency_us"]["timesync_rtt"]["count"].as_u64() > Some(0));
    assert!(r["timing"]["bridge"]["rate_hz"].is_number());
    assert!(r["counters"]["bridge"]["setpoints_sent"].as_u64() > Some(0));
    assert!(r["counters"]["sim"]["standin_setpoints_received"].as_u64() > Some(0));
    assert_eq!(r["counters"]["sim"]["failsafe_ticks"], 0);
    // The default trigger: each estimate wakes the controller, which steps on each
    // (a loss would be a sequence gap: counted, not asserted, it depends on the load).
    assert_eq!(r["controller_trigger"], "estimate");
    let c = &r["counters"]["controller"];
    let n = |k: &str| {
        c[k].as_u64()
            .unwrap_or_else(|| panic!("counters.controller.{k}"))
    };
    assert!(n("estimates_stepped") > 1000, "{c}");
    assert_eq!(n("estimates_stepped"), n("mission_estimates"), "{c}");
    assert_eq!(n("estimates_skipped"), 0, "{c}");
    assert_eq!(n("estimates_missed"), n("estimates_lost"), "{c}");
    assert!(r["baseline"]["p50"].is_number());
    assert!(r["baseline"]["count"].as_u64() > Some(0));
    // The probe does not spin, so it has a lateness to divide by.
    assert_eq!(r["baseline"]["rt"]["spin_us"], 0);
    assert!(r["timing"]["controller"]["ratio_p50"].as_f64() > Some(0.0));
    assert_eq!(r["failures"].as_array().map(Vec::len), Some(0));
}

#[test]
fn full_maneuver_through_the_processes_flies_the_phases_of_the_in_process_run() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("full", 150);
    let report = report_path("up-test-full");
    let mut up = Launcher::start(&["--scenario", "full", "--report", report.to_str().unwrap()]);
    assert!(up.wait_for("incline up: run "), "no run line");
    let code = up.finish();
    let (prefix, pids) = up.run_info();
    assert_eq!(code, 0, "incline up --scenario full failed");
    assert_clean(&prefix, &pids);

    let r = read_json(&report);
    let _ = std::fs::remove_file(&report);
    assert_eq!(r["scenario"], "full");
    assert_eq!(r["success"], true, "{r}");
    // The same phases, in the same order, as the in-process maneuver on the same config.
    let sim = incline::closed_loop::run(&Config::default(), Scenario::Full, |_| {}).unwrap();
    let names = |v: &serde_json::Value| -> Vec<String> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|p| p["name"].as_str().unwrap().to_string())
            .collect()
    };
    let sim_names: Vec<String> = sim.phases.iter().map(|p| p.name.to_string()).collect();
    assert_eq!(names(&r["phases"]), sim_names);
    for p in r["phases"].as_array().unwrap() {
        assert_eq!(p["ok"], true, "{p}");
    }
    for want in [
        "approach",
        "hook",
        "stretch",
        "land",
        "motors_off",
        "takeoff",
        "tethered_hover",
    ] {
        assert!(sim_names.iter().any(|n| n == want), "sim has no {want}");
    }
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or_else(|| panic!("key {k}"));
    let td = &r["touchdown"];
    assert!(f(td, "position_error_m") < 0.02, "{td}");
    assert!(f(td, "attitude_error_deg") < 2.0, "{td}");
    assert!(f(td, "speed_mps") < 0.10, "{td}");
    assert_eq!(r["landed"], true);
    assert_eq!(r["after_motors_off"]["lifted"], false);
    assert!(f(&r["after_motors_off"], "slide_m") < 2e-3);
    // Cond.5: the motors are cut within the touchdown thrust bound.
    let cut_n = f(&r["after_motors_off"], "thrust_at_cut_n");
    assert!(
        cut_n <= f(td, "max_touchdown_thrust_n"),
        "cut at {cut_n} N, {td}"
    );
    let tk = &r["takeoff"];
    assert_eq!(tk["hovering"], true, "{tk}");
    assert!(tk["liftoff_time_s"].is_number(), "{tk}");
    assert!(f(tk, "final_position_error_m") < 0.02, "{tk}");
    // Gross timing only.
    assert!(f(&r["timing"]["controller"], "rate_hz") > 400.0);
    assert_eq!(r["failures"].as_array().map(Vec::len), Some(0));
}

#[test]
fn ctrl_c_stops_every_process_and_leaves_no_shared_memory() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("sigint", 90);
    let report = report_path("up-test-sigint");
    let mut up = Launcher::start(&["--report", report.to_str().unwrap()]);
    assert!(up.wait_for("landing started"), "never started");
    let (prefix, pids) = up.run_info();
    std::thread::sleep(Duration::from_millis(1500));
    signal(up.pid(), "-INT");
    let code = up.finish();
    assert_eq!(code, 130, "interrupted runs exit with 130");
    assert!(up.seen.iter().any(|l| l.contains("interrupted")));
    assert_clean(&prefix, &pids);
    let r = read_json(&report);
    let _ = std::fs::remove_file(&report);
    assert_eq!(r["ended"], "interrupted");
    assert_eq!(r["failures"].as_array().map(Vec::len), Some(0));
}

#[test]
fn a_killed_process_is_named_and_the_next_run_starts_cleanly() {
    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("kill9", 120);
    let report = report_path("up-test-kill9");
    let mut up = Launcher::start(&["--report", report.to_str().unwrap()]);
    assert!(up.wait_for("landing started"), "never started");
    let (prefix, pids) = up.run_info();
    std::thread::sleep(Duration::from_millis(1500));
    // The sim: the restart policy brings a dead controller back (tests/faults.rs).
    let (_, victim) = pids.iter().find(|(n, _)| n == "sim").unwrap();
    signal(*victim, "-KILL");
    let code = up.finish();
    assert_ne!(code, 0);
    assert!(
        up.seen
            .iter()
            .any(|l| l.contains("failure: sim was killed")),
        "the launcher names the dead process"
    );
    assert_clean(&prefix, &pids);
    let r = read_json(&report);
    let _ = std::fs::remove_file(&report);
    assert_eq!(r["ended"], "failed");
    assert_eq!(r["failures"][0]["process"], "sim");

    // The next run starts and runs (cut short by --duration) without failures.
    let mut next = Launcher::start(&["--duration", "0.5", "--report", report.to_str().unwrap()]);
    assert!(next.wait_for("landing started"), "next run never started");
    let _ = next.finish();
    let (prefix, pids) = next.run_info();
    assert_clean(&prefix, &pids);
    let r = read_json(&report);
    let _ = std::fs::remove_file(&report);
    assert_eq!(r["ended"], "duration");
    assert_eq!(r["failures"].as_array().map(Vec::len), Some(0));
}

// ---- allocation counting (only the measuring thread, only while measuring) ----

struct Counting;
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static DEALLOCATIONS: AtomicU64 = AtomicU64::new(0);
thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

fn note(counter: &AtomicU64) {
    if COUNTING.with(|c| c.get()) {
        counter.fetch_add(1, Ordering::Relaxed);
    }
}

// SAFETY: forwards to the system allocator unchanged.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(&ALLOCATIONS);
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(&ALLOCATIONS);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(&ALLOCATIONS);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        note(&DEALLOCATIONS);
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Runs `f` with the counting allocator on if `measure`: the allocations and frees
/// made inside it (both 0 when not measuring).
fn counted(measure: bool, f: impl FnOnce()) -> (u64, u64) {
    let (a0, d0) = (
        ALLOCATIONS.load(Ordering::Relaxed),
        DEALLOCATIONS.load(Ordering::Relaxed),
    );
    COUNTING.with(|c| c.set(measure));
    f();
    COUNTING.with(|c| c.set(false));
    (
        ALLOCATIONS.load(Ordering::Relaxed) - a0,
        DEALLOCATIONS.load(Ordering::Relaxed) - d0,
    )
}

/// Model errors that move the touchdown by about 3 cm in `incline sim`, with the
/// geometry survey, the creep's lateral re-target and the taut re-anchor off (they
/// would fit or steer the anchor error away: this test compares up with sim under
/// errors that matter, not the corrections).
const MODEL_ERRORS: [&str; 6] = [
    "model_error.anchor_offset_m=[0.0,0.03,0.0]",
    "model_error.mass_scale=1.1",
    "model_error.cable_offset_body_m=[0.0,0.0,0.02]",
    "controller.survey_amplitude_deg=0",
    "controller.lateral_retarget_gain=0",
    "controller.taut_reanchor_max_m=0",
];

#[test]
fn up_and_sim_with_the_same_model_errors_touch_down_at_the_same_place() {
    let sets: Vec<String> = MODEL_ERRORS.iter().map(|s| s.to_string()).collect();
    let touchdown = |r: &incline::report::Report| {
        nalgebra::Vector3::from(r.touchdown.as_ref().expect("touchdown").position_world_m)
    };
    let nominal = incline::closed_loop::run(&Config::default(), Scenario::Landing, |_| {}).unwrap();
    let cfg = Config::load(None, &sets).unwrap();
    let sim = incline::closed_loop::run(&cfg, Scenario::Landing, |_| {}).unwrap();
    assert!(sim.landed, "sim with model errors did not land");
    // The errors matter: ignoring them would land about 3 cm away.
    let moved_m = (touchdown(&sim) - touchdown(&nominal)).norm();
    assert!(
        moved_m > 0.02,
        "model errors moved the sim touchdown by {moved_m} m only"
    );

    let _one = RUNS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("model_errors", 120);
    let report = report_path("up-test-model-errors");
    let mut args = vec![
        "--scenario",
        "landing",
        "--report",
        report.to_str().unwrap(),
    ];
    for s in &MODEL_ERRORS {
        args.extend(["--set", s]);
    }
    let mut up = Launcher::start(&args);
    assert!(up.wait_for("incline up: run "), "no run line");
    let code = up.finish();
    let (prefix, pids) = up.run_info();
    assert_eq!(code, 0, "incline up failed");
    assert_clean(&prefix, &pids);
    let r = read_json(&report);
    assert_eq!(r["landed"], true, "{r}");
    let p = &r["touchdown"]["position_world_m"];
    let up_td = nalgebra::Vector3::from_fn(|i, _| p[i].as_f64().expect("position_world_m"));
    let apart_m = (up_td - touchdown(&sim)).norm();
    assert!(
        apart_m < 0.01,
        "up touched down {apart_m} m from sim (sim {:?}, up {:?}, nominal {:?})",
        touchdown(&sim),
        up_td,
        touchdown(&nominal)
    );
}

/// The controller's tick through a whole hover → land transition (the landing spline
/// is planned inside the loop) allocates nothing but iceoryx2's one `Rc` per publish
/// (see `incline-runtime/tests/no_alloc.rs`), and frees all of it. The tick reads
/// the bridge's link status, as on the MAVLink path.
#[test]
fn the_controller_loop_body_does_not_allocate() {
    let _one = COUNTING_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("no_alloc", 60);
    let prefix = unique_prefix("up-test-noalloc");
    let cfg = Config::default();
    let ctx = Context::new(&prefix).unwrap();
    let mut est_pub = ctx
        .publisher_for::<StateEstimate>(incline_runtime::msg::topics::ESTIMATE)
        .unwrap();
    let start = monotonic_ns();
    let mut node = ControllerNode::new(&ctx, &cfg, Scenario::Landing, start).unwrap();
    // The MAVLink path's read of the bridge's link status is inside the tick.
    node.watch_autopilot(&ctx).unwrap();
    let mut link_pub = ctx
        .publisher_for::<incline_runtime::msg::LinkStatus>(
            incline_runtime::msg::topics::LINK_STATUS,
        )
        .unwrap();
    // The estimate: the vehicle at the planned tethered hover, at rest.
    let s = *incline::world::World::new(&cfg, Scenario::Landing)
        .unwrap()
        .initial_state();
    let q = s.world_from_body.quaternion();
    let period_ns = (cfg.sim.control_period_s * 1e9) as u64;
    let (mut allocs, mut frees, mut publishes, mut statuses) = (0u64, 0u64, 0u64, 0u64);
    // The hover (with the geometry survey's legs and its fit at their end), then the
    // landing spline planned inside the loop, and 0.5 s of the landing.
    let ticks = ((cfg.controller.hover_s() + 0.5) / cfg.sim.control_period_s).ceil() as u64;
    for i in 0..ticks {
        let sample = start + i * period_ns;
        let est = StateEstimate {
            header: Header {
                sample_time_ns: sample,
                ..Default::default()
            },
            pos_world_m: s.pos_world_m.into(),
            quat_world_from_body: [q.w, q.i, q.j, q.k],
            ..Default::default()
        };
        est_pub.publish(est).unwrap();
        link_pub
            .publish(incline_runtime::msg::LinkStatus {
                armed: 1,
                offboard: 1,
                ..Default::default()
            })
            .unwrap();
        let now = monotonic_ns();
        let tick = Tick {
            deadline_ns: now,
            woke_ns: now,
            lateness_ns: 0,
            missed: 0,
            index: i,
        };
        let measure = i >= 50;
        let counters = node.summary(&Default::default()).counters;
        let (before, status_before) =
            (counters["commands_published"], counters["status_published"]);
        let (a, d) = counted(measure, || {
            node.tick(&tick);
        });
        if measure {
            allocs += a;
            frees += d;
            let counters = node.summary(&Default::default()).counters;
            publishes += counters["commands_published"] - before;
            statuses += counters["status_published"] - status_before;
        }
    }
    assert_eq!(
        node.phase(),
        incline_controller::Phase::Land,
        "the landing began"
    );
    assert_eq!(publishes, ticks - 50, "one command per tick");
    assert_eq!(statuses, ticks - 50, "one controller status per tick");
    assert!(
        allocs <= publishes + statuses,
        "{allocs} allocations in {publishes} ticks: more than iceoryx2's one per publish"
    );
    assert_eq!(
        frees, allocs,
        "everything allocated in the tick is freed in it"
    );
    drop(node);
    drop(est_pub);
    drop(link_pub);
    drop(ctx);
    assert!(leftover_files(&prefix).unwrap().is_empty());
}

/// The estimator's wake-up (an IMU sample, and a mocap frame every fourth) allocates
/// nothing but iceoryx2's one `Rc` per published estimate, and frees all of it.
#[test]
fn the_estimator_loop_body_does_not_allocate() {
    use incline::nodes::estimator::EstimatorNode;
    use incline_runtime::msg::{topics, ImuSample, MocapPose};
    let _one = COUNTING_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("no_alloc estimator", 60);
    let prefix = unique_prefix("up-test-noalloc-est");
    let cfg = Config::default();
    let ctx = Context::new(&prefix).unwrap();
    let mut imu_pub = ctx.publisher_for::<ImuSample>(topics::IMU).unwrap();
    let mut mocap_pub = ctx.publisher_for::<MocapPose>(topics::MOCAP).unwrap();
    let world = incline::world::World::new(&cfg, Scenario::Landing).unwrap();
    let s = *world.initial_state();
    let mut node = EstimatorNode::new(&ctx, world.estimator(&cfg)).unwrap();
    // At rest at the planned tethered hover: the specific force is gravity's opposite.
    let f_body = s.world_from_body.inverse()
        * nalgebra::Vector3::new(0.0, 0.0, incline_runtime::model::GRAVITY_MPS2);
    let q = s.world_from_body.quaternion();
    let published = |node: &EstimatorNode| {
        node.counter_list()
            .iter()
            .find(|(k, _)| *k == "estimates_published")
            .map(|(_, v)| *v)
            .unwrap()
    };
    let start = monotonic_ns();
    let (mut allocs, mut frees, mut estimates, mut wakes) = (0u64, 0u64, 0u64, 0u64);
    for i in 0..2000u64 {
        let sample = start + i * 2_000_000;
        if i % 4 == 0 {
            mocap_pub
                .publish(MocapPose {
                    header: Header {
                        sample_time_ns: sample.saturating_sub(5_000_000),
                        ..Default::default()
                    },
                    pos_world_m: s.pos_world_m.into(),
                    quat_world_from_body: [q.w, q.i, q.j, q.k],
                })
                .unwrap();
        }
        imu_pub
            .publish(ImuSample {
                header: Header {
                    sample_time_ns: sample,
                    ..Default::default()
                },
                gyro_body_radps: [0.0; 3],
                accel_body_mps2: f_body.into(),
            })
            .unwrap();
        let measure = i >= 100;
        let before = published(&node);
        let (a, d) = counted(measure, || {
            node.wake();
        });
        if measure {
            allocs += a;
            frees += d;
            estimates += published(&node) - before;
            wakes += 1;
        }
    }
    println!("estimator: {wakes} wake-ups, {estimates} estimates, {allocs} allocations");
    assert_eq!(estimates, wakes, "one estimate per IMU sample");
    assert!(
        allocs <= estimates,
        "{allocs} allocations for {estimates} estimates: more than iceoryx2's one per publish"
    );
    assert_eq!(
        frees, allocs,
        "everything allocated in the wake-up is freed in it"
    );
    drop(node);
    drop(imu_pub);
    drop(mocap_pub);
    drop(ctx);
    assert!(leftover_files(&prefix).unwrap().is_empty());
}

/// The sim's tick on the shared-memory plant (physics, IMU at 500 Hz, mocap at 120 Hz,
/// ground truth at 1 kHz) allocates nothing but iceoryx2's one `Rc` per published
/// sample, and frees all of it.
#[test]
fn the_sim_loop_body_does_not_allocate() {
    use incline::nodes::sim::{SimLogic, SimNode, SimOutput};
    use incline_runtime::msg::{topics, GroundTruth, ImuSample, MocapPose};
    let _one = COUNTING_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("no_alloc sim", 60);
    let prefix = unique_prefix("up-test-noalloc-sim");
    let cfg = Config::default();
    let ctx = Context::new(&prefix).unwrap();
    let tick_ns = 1_000_000u64;
    let mut logic = SimLogic::new(&cfg, Scenario::Landing).unwrap();
    logic.publish_truth_every(tick_ns);
    let (events, _events_rx) = incline_runtime::offload::offload::<SimOutput>(64);
    let mut node = SimNode::new(&ctx, logic, None, tick_ns, events).unwrap();
    let mut imu = ctx
        .subscriber_for::<ImuSample>(topics::IMU, Duration::MAX)
        .unwrap();
    let mut mocap = ctx
        .subscriber_for::<MocapPose>(topics::MOCAP, Duration::MAX)
        .unwrap();
    let mut truth = ctx
        .subscriber_for::<GroundTruth>(topics::GROUND_TRUTH, Duration::MAX)
        .unwrap();
    let start = monotonic_ns();
    node.set_origin_ns(start);
    let (mut allocs, mut frees, mut samples) = (0u64, 0u64, 0u64);
    for i in 1..=2000u64 {
        let deadline = start + i * tick_ns;
        let tick = Tick {
            deadline_ns: deadline,
            woke_ns: deadline,
            lateness_ns: 0,
            missed: 0,
            index: i,
        };
        let measure = i > 100;
        let (a, d) = counted(measure, || {
            node.tick(&tick);
        });
        let mut n = 0u64;
        imu.drain_each(|_| n += 1).unwrap();
        mocap.drain_each(|_| n += 1).unwrap();
        truth.drain_each(|_| n += 1).unwrap();
        if measure {
            allocs += a;
            frees += d;
            samples += n;
        }
    }
    println!("sim: 1900 ticks, {samples} samples published, {allocs} allocations");
    // 1.9 s of 500 Hz IMU, 120 Hz mocap and 1 kHz truth.
    assert!(samples >= 3000, "{samples} samples");
    assert!(
        allocs <= samples,
        "{allocs} allocations for {samples} samples: more than iceoryx2's one per publish"
    );
    assert_eq!(
        frees, allocs,
        "everything allocated in the tick is freed in it"
    );
    drop(node);
    drop((imu, mocap, truth));
    drop(ctx);
    assert!(leftover_files(&prefix).unwrap().is_empty());
}

/// One estimate at the planned tethered hover, at rest, sampled at `sample_ns`.
fn hover_estimate(cfg: &Config, sample_ns: u64) -> StateEstimate {
    let s = *incline::world::World::new(cfg, Scenario::Landing)
        .unwrap()
        .initial_state();
    let q = s.world_from_body.quaternion();
    StateEstimate {
        header: Header {
            sample_time_ns: sample_ns,
            ..Default::default()
        },
        pos_world_m: s.pos_world_m.into(),
        quat_world_from_body: [q.w, q.i, q.j, q.k],
        ..Default::default()
    }
}

/// `--controller-trigger estimate`: estimates that arrive two at a time (the controller
/// was off the CPU) are each stepped on in order and only the newer command is
/// published, so no estimate is missed; the timer steps on the newer one only. With no
/// estimate by the deadline the stale handling runs (the last command held). The
/// estimate-woken body allocates nothing but iceoryx2's one `Rc` per publish.
#[test]
fn the_estimate_trigger_steps_on_every_estimate_and_the_timer_on_the_newest() {
    let _one = COUNTING_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("trigger", 60);
    let prefix = unique_prefix("up-test-trigger");
    let cfg = Config::default();
    let ctx = Context::new(&prefix).unwrap();
    let mut est_pub = ctx
        .publisher_for::<StateEstimate>(incline_runtime::msg::topics::ESTIMATE)
        .unwrap();
    let start = monotonic_ns();
    let mut on_estimate = ControllerNode::new(&ctx, &cfg, Scenario::Landing, start).unwrap();
    on_estimate.set_trigger(incline::nodes::ControllerTrigger::Estimate);
    let mut on_timer = ControllerNode::new(&ctx, &cfg, Scenario::Landing, start).unwrap();
    // Stepped by hand: a descheduled test thread must not make an estimate stale.
    on_estimate.set_estimate_timeout(Duration::from_secs(60));
    on_timer.set_estimate_timeout(Duration::from_secs(60));
    let period_ns = (cfg.sim.control_period_s * 1e9) as u64;
    let (mut allocs, mut frees, mut measured_publishes) = (0u64, 0u64, 0u64);
    let pairs = 200u64;
    let hover = hover_estimate(&cfg, 0);
    for i in 0..pairs {
        for k in 0..2 {
            let mut e = hover;
            e.header.sample_time_ns = start + (2 * i + k) * period_ns;
            est_pub.publish(e).unwrap();
        }
        let before = on_estimate.summary(&Default::default()).counters;
        let measure = i >= 20;
        // Both estimates are already waiting: this returns without sleeping.
        let (a, d) = counted(measure, || {
            on_estimate.on_estimates_until(monotonic_ns() + 1_000_000_000, period_ns);
        });
        if measure {
            allocs += a;
            frees += d;
            let after = on_estimate.summary(&Default::default()).counters;
            measured_publishes += after["commands_published"] - before["commands_published"]
                + after["status_published"]
                - before["status_published"];
        }
        let now = monotonic_ns();
        on_timer.tick(&Tick {
            deadline_ns: now,
            woke_ns: now,
            lateness_ns: 0,
            missed: 0,
            index: i,
        });
    }
    let c = on_estimate.summary(&Default::default()).counters;
    assert_eq!(c["trigger_estimate"], 1);
    assert_eq!(c["mission_estimates"], 2 * pairs);
    assert_eq!(
        c["estimates_stepped"],
        2 * pairs,
        "every estimate stepped on"
    );
    assert_eq!(c["estimates_missed"], 0);
    assert_eq!(c["commands_superseded"], pairs);
    assert_eq!(
        c["commands_published"], pairs,
        "the newer command of each pair"
    );
    assert_eq!(c["reused_estimates"], 0);
    let t = on_timer.summary(&Default::default()).counters;
    assert_eq!(t["trigger_estimate"], 0);
    assert_eq!(t["estimates_stepped"], pairs);
    assert_eq!(t["estimates_skipped"], pairs, "the older of each pair");
    assert_eq!(t["estimates_missed"], pairs);
    assert_eq!(t["commands_published"], pairs);
    assert_eq!(measured_publishes, 2 * (pairs - 20));
    assert!(
        allocs <= measured_publishes,
        "{allocs} allocations for {measured_publishes} publishes: more than iceoryx2's one each"
    );
    assert_eq!(frees, allocs, "everything allocated is freed in the body");

    // No estimate by the deadline: the stale handling holds the last command.
    let published = c["commands_published"];
    let deadline = monotonic_ns() + 2 * period_ns;
    let next = on_estimate.on_estimates_until(deadline, period_ns);
    let next = if next == deadline {
        // Woken early (a signal): the deadline still stands.
        on_estimate.on_estimates_until(deadline, period_ns)
    } else {
        next
    };
    assert!(next > deadline, "the next deadline follows the expired one");
    let c = on_estimate.summary(&Default::default()).counters;
    assert_eq!(c["deadlines_expired"], 1);
    assert_eq!(c["commands_published"], published + 1, "the held command");
    assert_eq!(c["estimates_stepped"], 2 * pairs);
    drop(on_estimate);
    drop(on_timer);
    drop(est_pub);
    drop(ctx);
    assert!(leftover_files(&prefix).unwrap().is_empty());
}

/// The bridge's wake-up against a PX4 1.13 stand-in on a real UDP socket (setpoints,
/// HEARTBEAT, TIMESYNC and mocap out; HEARTBEAT, HIGHRES_IMU and TIMESYNC in; the
/// LinkStatus and the counter page published) allocates nothing but iceoryx2's one
/// `Rc` per publish once the vehicle is armed in OFFBOARD, and frees all of it.
#[test]
fn the_bridge_loop_body_does_not_allocate() {
    use incline::nodes::bridge::{BridgeNode, BridgeOptions};
    use incline_bridge::link::{BridgeParams, Sequence};
    use incline_bridge::standin::{StandIn, StandInParams};
    use incline_runtime::msg::{topics, ImuSample, MocapPose, MotorCommand};
    let _one = COUNTING_TESTS.lock().unwrap_or_else(|e| e.into_inner());
    let _watchdog = watchdog("no_alloc bridge", 60);
    let prefix = unique_prefix("up-test-noalloc-bridge");
    let autopilot = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    autopilot.set_nonblocking(true).unwrap();
    let params = BridgeParams {
        autopilot_url: format!("udpout:{}", autopilot.local_addr().unwrap()),
        ..BridgeParams::default()
    };
    let counters = report_path("up-test-noalloc-bridge-counters");
    let opts = BridgeOptions {
        log_events: false,
        counters_file: Some(counters.clone()),
        ..BridgeOptions::default()
    };
    let mut node = BridgeNode::new(&prefix, &params, &opts).unwrap();
    let bridge_addr = std::net::SocketAddr::from((
        [127, 0, 0, 1],
        node.local_addr().expect("udp socket").port(),
    ));
    let ctx = Context::new(&prefix).unwrap();
    let mut commands = ctx
        .publisher_for::<MotorCommand>(topics::MOTOR_COMMAND)
        .unwrap();
    let mut mocap = ctx.publisher_for::<MocapPose>(topics::MOCAP).unwrap();
    let mut standin = StandIn::new(StandInParams::default());
    let hover = 0.6 * incline_runtime::model::VehicleParams::default().max_speed_radps();
    let mut buf = vec![0u8; 4096];
    let (mut allocs, mut frees, mut publishes, mut wakes, mut active_at) =
        (0u64, 0u64, 0u64, 0u64, None);
    for i in 0..3000u64 {
        let now = monotonic_ns();
        let header = Header {
            sample_time_ns: now,
            publish_time_ns: now,
            seq: i,
        };
        commands
            .publish(MotorCommand {
                header,
                rotor_speed_radps: [hover; 4],
                armed: 1,
                ..Default::default()
            })
            .unwrap();
        if i % 4 == 0 {
            mocap
                .publish(MocapPose {
                    header,
                    quat_world_from_body: [1.0, 0.0, 0.0, 0.0],
                    ..Default::default()
                })
                .unwrap();
        }
        let imu = ImuSample {
            header,
            accel_body_mps2: [0.0, 0.0, -incline_runtime::model::GRAVITY_MPS2],
            ..Default::default()
        };
        standin.on_imu(now, &imu);
        for frame in standin.tick(now).frames() {
            autopilot.send_to(frame, bridge_addr).unwrap();
        }
        let measure = active_at.is_some_and(|a| i >= a + 50);
        let before = node.io().imu_published + node.io().status_published;
        let (a, d) = counted(measure, || {
            node.wait().unwrap();
            node.step().unwrap();
        });
        if measure {
            allocs += a;
            frees += d;
            publishes += node.io().imu_published + node.io().status_published - before;
            wakes += 1;
            if wakes == 1500 {
                break;
            }
        }
        while let Ok(n) = autopilot.recv(&mut buf) {
            standin.on_datagram(monotonic_ns(), &buf[..n]);
        }
        if active_at.is_none() && matches!(node.sequence(), Sequence::Active { .. }) {
            active_at = Some(i);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let stats = node.stats();
    println!(
        "bridge: {wakes} wake-ups armed in OFFBOARD, {publishes} publishes, {allocs} allocations; {} setpoints, {} TIMESYNC replies",
        stats.setpoints_sent, stats.timesync_responses
    );
    assert_eq!(
        wakes,
        1500,
        "the bridge never reached armed in OFFBOARD: {:?}",
        node.sequence()
    );
    assert!(matches!(node.sequence(), Sequence::Active { .. }));
    assert!(
        node.io().imu_published > 500 && publishes > 500,
        "{:?}",
        node.io()
    );
    assert!(
        allocs <= publishes,
        "{allocs} allocations in {wakes} wake-ups with {publishes} publishes: more than iceoryx2's one per publish"
    );
    assert_eq!(
        frees, allocs,
        "everything allocated in the wake-up is freed in it"
    );
    let report = node.finish();
    assert_eq!(report.decode.malformed, 0);
    drop((commands, mocap));
    drop(ctx);
    let _ = std::fs::remove_file(&counters);
    assert!(leftover_files(&prefix).unwrap().is_empty());
}
