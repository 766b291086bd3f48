//! Shared-memory topics between real processes: ordering, latest-value semantics,
//! staleness, isolation of runs, and cleanup after clean exits and after SIGKILL.
//! Each test has its own service prefix and a watchdog; none asserts a duration.

mod common;

use std::time::Duration;

use common::{test_prefix, watchdog, ChildGuard, PREFIX_VAR, ROLE_VAR};
use incline_runtime::ipc::{
    cleanup_stale, cleanup_stale_runs, leftover_files, list_nodes, prefixes_on_disk, unique_prefix,
    wait_any, Context, Wakeable,
};
use incline_runtime::msg::{Header, MotorCommand};

const ENTRY: &str = "child_process_entry_point";
/// Paced messages in the ordering test.
const PACED: u64 = 200;
/// Messages in the burst of the latest-value test.
const BURST: u64 = 20;
const WAIT: Duration = Duration::from_secs(5);

fn cmd(value: f64, sample_time_ns: u64) -> MotorCommand {
    MotorCommand {
        header: Header {
            sample_time_ns,
            ..Default::default()
        },
        rotor_speed_radps: [value, 0.0, 0.0, 0.0],
        armed: 1,
        ..Default::default()
    }
}

/// Waits (event-driven) until `sub` has a new value; panics after repeated timeouts.
fn next_new(sub: &mut incline_runtime::ipc::Subscriber<MotorCommand>) -> MotorCommand {
    for _ in 0..10 {
        if let Some(f) = sub.take_new().expect("receive") {
            return f.msg;
        }
        sub.wait(WAIT).expect("wait");
    }
    panic!("no message on {}", sub.service());
}

/// Not a test of its own: the child side of the tests below. The test binary re-runs
/// itself with only this entry selected and the role in the environment; without
/// the role it does nothing.
#[test]
fn child_process_entry_point() {
    let Ok(role) = std::env::var(ROLE_VAR) else {
        return;
    };
    let prefix = std::env::var(PREFIX_VAR).expect("prefix for the child");
    let _watchdog = watchdog("child", 60);
    match role.as_str() {
        "pingpong" => child_pingpong(&prefix),
        "hold" => child_hold(&prefix),
        other => panic!("unknown role {other}"),
    }
}

fn child_pingpong(prefix: &str) {
    let ctx = Context::with_name(prefix, "child-pingpong").expect("child context");
    let mut data = ctx
        .publisher::<MotorCommand>("data")
        .expect("data publisher");
    let mut burst = ctx
        .publisher::<MotorCommand>("burst")
        .expect("burst publisher");
    let mut done = ctx
        .publisher::<MotorCommand>("done")
        .expect("done publisher");
    let mut ack = ctx
        .subscriber::<MotorCommand>("ack", Duration::from_secs(10))
        .expect("ack subscriber");
    for i in 1..=PACED {
        data.publish(cmd(i as f64, i)).expect("publish data");
        // Paced by the parent's acknowledgement, so nothing may be lost.
        loop {
            let a = next_new(&mut ack);
            if a.rotor_speed_radps[0] == i as f64 {
                break;
            }
        }
    }
    // First burst sample alone, acknowledged, so the parent has a sequence to count
    // gaps from; then the rest in one go, faster than anybody reads.
    burst.publish(cmd(1.0, 1)).expect("publish burst");
    loop {
        if next_new(&mut ack).rotor_speed_radps[0] == -1.0 {
            break;
        }
    }
    for i in 2..=BURST {
        burst.publish(cmd(i as f64, i)).expect("publish burst");
    }
    done.publish(cmd(0.0, 0)).expect("publish done");
    // Stay until the parent has read everything (our samples die with our ports).
    loop {
        if next_new(&mut ack).rotor_speed_radps[0] == -2.0 {
            break;
        }
    }
}

fn child_hold(prefix: &str) {
    let ctx = Context::with_name(prefix, "child-hold").expect("child context");
    let mut p = ctx.publisher::<MotorCommand>("held").expect("publisher");
    let _s = ctx
        .subscriber::<MotorCommand>("held", Duration::from_secs(1))
        .expect("subscriber");
    p.publish(cmd(1.0, 1)).expect("publish");
    println!("READY");
    // Wait to be killed.
    std::thread::sleep(Duration::from_secs(50));
}

#[test]
fn messages_cross_processes_in_order_and_a_burst_leaves_only_the_newest() {
    let _watchdog = watchdog("pingpong", 120);
    let prefix = test_prefix("pingpong");
    {
        let ctx = Context::new(&prefix).expect("context");
        // Subscribers exist before the child publishes.
        let mut data = ctx
            .subscriber::<MotorCommand>("data", Duration::from_secs(10))
            .unwrap();
        let mut burst = ctx
            .subscriber::<MotorCommand>("burst", Duration::from_secs(10))
            .unwrap();
        let mut done = ctx
            .subscriber::<MotorCommand>("done", Duration::from_secs(10))
            .unwrap();
        let mut ack = ctx.publisher::<MotorCommand>("ack").unwrap();
        let mut child = ChildGuard::spawn(ENTRY, "pingpong", &prefix);

        let mut seqs = Vec::new();
        for _ in 0..PACED {
            let m = next_new(&mut data);
            assert_eq!(
                m.rotor_speed_radps[0], m.header.seq as f64,
                "payload travels with its header"
            );
            assert_eq!(
                m.header.sample_time_ns, m.header.seq,
                "sample time is the publisher's"
            );
            assert!(m.header.publish_time_ns > 0, "publish time is stamped");
            seqs.push(m.header.seq);
            ack.publish(cmd(m.header.seq as f64, 0)).unwrap();
        }
        let expected: Vec<u64> = (1..=PACED).collect();
        assert_eq!(seqs, expected, "every paced message arrives once, in order");
        assert_eq!(data.missed(), 0);
        assert_eq!(data.received(), PACED);

        let first = next_new(&mut burst);
        assert_eq!(first.header.seq, 1);
        ack.publish(cmd(-1.0, 0)).unwrap();
        next_new(&mut done);
        let newest = burst.latest().unwrap().expect("burst value is fresh");
        assert_eq!(newest.msg.header.seq, BURST, "latest is the newest sample");
        assert_eq!(newest.msg.rotor_speed_radps[0], BURST as f64);
        assert!(
            burst.missed() > 0,
            "a burst beyond the buffer drops the oldest samples"
        );
        assert_eq!(
            burst.received() + burst.missed(),
            BURST,
            "every sample is received or counted missed"
        );
        assert!(
            burst.latest().unwrap().is_some_and(|f| !f.is_new),
            "latest keeps the value but marks it seen"
        );

        ack.publish(cmd(-2.0, 0)).unwrap();
        let status = child.child.wait().expect("child exit");
        assert!(status.success(), "child failed: {status}");
    }
    assert_eq!(
        leftover_files(&prefix).unwrap(),
        Vec::<std::path::PathBuf>::new()
    );
}

#[test]
fn value_goes_stale_after_the_timeout_and_fresh_again_on_publish() {
    let _watchdog = watchdog("stale", 60);
    let prefix = test_prefix("stale");
    let ctx = Context::new(&prefix).unwrap();
    let mut publ = ctx.publisher::<MotorCommand>("m").unwrap();
    let mut sub = ctx
        .subscriber::<MotorCommand>("m", Duration::from_millis(30))
        .unwrap();
    assert!(sub.latest().unwrap().is_none(), "nothing received yet");
    assert!(sub.is_stale(incline_runtime::rt::monotonic_ns()));

    publ.publish(cmd(1.0, 0)).unwrap();
    assert_eq!(sub.wait(WAIT).unwrap(), 1);
    let f = sub.latest().unwrap().expect("fresh right after publishing");
    assert!(f.is_new);
    std::thread::sleep(Duration::from_millis(80));
    assert!(sub.latest().unwrap().is_none(), "older than the timeout");
    assert!(sub.is_stale(incline_runtime::rt::monotonic_ns()));

    publ.publish(cmd(2.0, 0)).unwrap();
    sub.wait(WAIT).unwrap();
    let f = sub.latest().unwrap().expect("fresh again");
    assert_eq!(f.msg.rotor_speed_radps[0], 2.0);
}

#[test]
fn a_passive_subscriber_takes_every_buffered_sample_in_order_and_is_never_woken() {
    let _watchdog = watchdog("passive", 60);
    let prefix = test_prefix("passive");
    let ctx = Context::new(&prefix).unwrap();
    let mut publ = ctx.publisher::<MotorCommand>("m").unwrap();
    let mut tap = ctx
        .passive_subscriber::<MotorCommand>("m", Duration::MAX)
        .unwrap();
    let mut woken = ctx.subscriber::<MotorCommand>("m", Duration::MAX).unwrap();
    for v in 1..=3 {
        publ.publish(cmd(f64::from(v), 0)).unwrap();
    }
    let mut seen = Vec::new();
    assert_eq!(
        tap.drain_each(|m| seen.push(m.rotor_speed_radps[0]))
            .unwrap(),
        3
    );
    assert_eq!(seen, [1.0, 2.0, 3.0]);
    assert_eq!(tap.missed(), 0);
    // poll(2) ignores its descriptor: a wait over both wakes for the listening one only.
    assert_eq!(tap.event_fd(), -1);
    let mut topics: [&mut dyn Wakeable; 2] = [&mut tap, &mut woken];
    assert_eq!(wait_any(&mut topics, WAIT).unwrap(), 0b10);
    // Its own wait falls back to polling and still sees a new sample.
    publ.publish(cmd(4.0, 0)).unwrap();
    assert_eq!(tap.wait(WAIT).unwrap(), 1);
    assert_eq!(tap.latest().unwrap().unwrap().msg.rotor_speed_radps[0], 4.0);
}

#[test]
fn wait_times_out_without_a_publisher_and_wait_any_names_the_topic() {
    let _watchdog = watchdog("wait_any", 60);
    let prefix = test_prefix("waitany");
    let ctx = Context::new(&prefix).unwrap();
    let mut a = ctx
        .subscriber::<MotorCommand>("a", Duration::from_secs(1))
        .unwrap();
    let mut b = ctx
        .subscriber::<MotorCommand>("b", Duration::from_secs(1))
        .unwrap();
    assert_eq!(a.wait(Duration::from_millis(20)).unwrap(), 0);
    let mut pb = ctx.publisher::<MotorCommand>("b").unwrap();
    pb.publish(cmd(3.0, 0)).unwrap();
    let mut topics: [&mut dyn Wakeable; 2] = [&mut a, &mut b];
    let woken = wait_any(&mut topics, WAIT).unwrap();
    assert_eq!(woken, 0b10, "only topic b received");
    assert_eq!(b.latest().unwrap().unwrap().msg.rotor_speed_radps[0], 3.0);
}

#[test]
fn contexts_with_different_prefixes_do_not_see_each_other() {
    let _watchdog = watchdog("isolation", 60);
    let (pa, pb) = (test_prefix("iso-a"), test_prefix("iso-b"));
    let a = Context::new(&pa).unwrap();
    let b = Context::new(&pb).unwrap();
    let mut publ = a.publisher::<MotorCommand>("same").unwrap();
    let mut other = b
        .subscriber::<MotorCommand>("same", Duration::from_secs(1))
        .unwrap();
    let mut own = a
        .subscriber::<MotorCommand>("same", Duration::from_secs(1))
        .unwrap();
    publ.publish(cmd(1.0, 0)).unwrap();
    assert_eq!(own.wait(WAIT).unwrap(), 1, "same prefix receives");
    assert_eq!(
        other.wait(Duration::from_millis(50)).unwrap(),
        0,
        "other prefix does not"
    );
    assert!(other.latest().unwrap().is_none());
    let me = std::process::id();
    assert_eq!(list_nodes(&pa).unwrap().0, vec![me]);
    assert_eq!(list_nodes(&pb).unwrap().0, vec![me]);
}

#[test]
fn dropping_the_context_and_ports_leaves_no_iceoryx2_files() {
    let _watchdog = watchdog("files", 60);
    let prefix = test_prefix("files");
    {
        let ctx = Context::new(&prefix).unwrap();
        let mut publ = ctx.publisher::<MotorCommand>("x").unwrap();
        let mut sub = ctx
            .subscriber::<MotorCommand>("x", Duration::from_secs(1))
            .unwrap();
        publ.publish(cmd(1.0, 0)).unwrap();
        sub.wait(WAIT).unwrap();
        let files = leftover_files(&prefix).unwrap();
        assert!(
            files.iter().any(|f| f.starts_with("/dev/shm")),
            "shared memory in use: {files:?}"
        );
        assert!(
            files
                .iter()
                .any(|f| f.starts_with(incline_runtime::ipc::default_root().unwrap())),
            "node files in use: {files:?}"
        );
    }
    assert_eq!(
        leftover_files(&prefix).unwrap(),
        Vec::<std::path::PathBuf>::new()
    );
}

#[test]
fn sigkilled_process_leaves_a_dead_node_that_the_next_context_removes() {
    let _watchdog = watchdog("sigkill", 120);
    let prefix = test_prefix("sigkill");
    let mut child = ChildGuard::spawn(ENTRY, "hold", &prefix);
    assert!(child.wait_for_line("READY"), "child did not start");
    let pid = child.pid();
    assert_eq!(
        list_nodes(&prefix).unwrap().0,
        vec![pid],
        "child's node alive"
    );
    child.child.kill().unwrap();
    child.child.wait().unwrap();

    let (alive, dead) = list_nodes(&prefix).unwrap();
    assert!(alive.is_empty());
    assert_eq!(dead, vec![pid], "killed child's node is dead, not gone");
    assert!(
        !leftover_files(&prefix).unwrap().is_empty(),
        "SIGKILL leaves files behind"
    );

    {
        let ctx = Context::new(&prefix).unwrap();
        assert_eq!(
            ctx.startup_cleanup().removed,
            1,
            "dead node removed at start"
        );
        assert_eq!(
            list_nodes(&prefix).unwrap(),
            (vec![std::process::id()], vec![])
        );
        // The topic the dead process created can be used again.
        let mut p = ctx.publisher::<MotorCommand>("held").unwrap();
        let mut s = ctx
            .subscriber::<MotorCommand>("held", Duration::from_secs(1))
            .unwrap();
        p.publish(cmd(5.0, 0)).unwrap();
        s.wait(WAIT).unwrap();
        assert_eq!(s.latest().unwrap().unwrap().msg.rotor_speed_radps[0], 5.0);
    }
    assert_eq!(
        leftover_files(&prefix).unwrap(),
        Vec::<std::path::PathBuf>::new()
    );
}

#[test]
fn cleanup_stale_alone_removes_a_killed_process_leftovers() {
    let _watchdog = watchdog("cleanup", 120);
    let prefix = test_prefix("cleanup");
    let mut child = ChildGuard::spawn(ENTRY, "hold", &prefix);
    assert!(child.wait_for_line("READY"), "child did not start");
    child.child.kill().unwrap();
    child.child.wait().unwrap();
    let report = cleanup_stale(&prefix).unwrap();
    assert_eq!((report.alive, report.removed, report.failed), (0, 1, 0));
    assert_eq!(
        leftover_files(&prefix).unwrap(),
        Vec::<std::path::PathBuf>::new()
    );
}

#[test]
fn sweeping_by_tag_removes_a_killed_run_and_spares_a_live_one() {
    let _watchdog = watchdog("sweep", 120);
    // A tag of its own, so parallel tests' prefixes are not swept.
    let tag = format!("itestsweep{}x", std::process::id());
    let (dead_run, live_run) = (
        unique_prefix(&format!("{tag}-dead")),
        unique_prefix(&format!("{tag}-live")),
    );
    let live = Context::new(&live_run).unwrap();
    let _live_pub = live.publisher::<MotorCommand>("m").unwrap();
    let mut child = ChildGuard::spawn(ENTRY, "hold", &dead_run);
    assert!(child.wait_for_line("READY"), "child did not start");
    child.child.kill().unwrap();
    child.child.wait().unwrap();
    assert_eq!(prefixes_on_disk(&tag), {
        let mut v = vec![dead_run.clone(), live_run.clone()];
        v.sort();
        v
    });
    // Right after the kill, iceoryx2 may still classify the dead node as undefined
    // (counted as failed) on a loaded machine; the sweep is meant to be repeated, so
    // repeat it until the dead node is removed. The live run is never touched.
    let mut removed = 0;
    for _ in 0..50 {
        let report = cleanup_stale_runs(&tag).unwrap();
        assert_eq!(report.alive, 1, "the live run is alive");
        removed += report.removed;
        if removed > 0 {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert_eq!(removed, 1, "the killed run's node was removed exactly once");
    assert_eq!(
        leftover_files(&dead_run).unwrap(),
        Vec::<std::path::PathBuf>::new()
    );
    assert!(
        !leftover_files(&live_run).unwrap().is_empty(),
        "the live run keeps its files"
    );
    assert_eq!(list_nodes(&live_run).unwrap().0, vec![std::process::id()]);
}

#[test]
fn subscriber_follows_a_publisher_that_was_killed_and_restarted() {
    let _watchdog = watchdog("restart", 120);
    let prefix = test_prefix("restart");
    let ctx = Context::new(&prefix).unwrap();
    let mut sub = ctx
        .subscriber::<MotorCommand>("held", Duration::from_secs(10))
        .unwrap();
    for round in 1..=2u64 {
        let mut child = ChildGuard::spawn(ENTRY, "hold", &prefix);
        assert!(child.wait_for_line("READY"), "child did not start");
        let m = next_new(&mut sub);
        assert_eq!(m.header.seq, 1, "a new process starts its sequence again");
        child.child.kill().unwrap();
        child.child.wait().unwrap();
        assert_eq!(sub.restarts(), round - 1);
    }
    assert_eq!(sub.received(), 2);
    assert_eq!(sub.missed(), 0);
    // The parent is the only one left once the dead child is swept.
    assert_eq!(cleanup_stale(&prefix).unwrap().removed, 1);
    assert_eq!(
        list_nodes(&prefix).unwrap(),
        (vec![std::process::id()], vec![])
    );
}

#[test]
fn a_typed_topic_reaches_the_same_service_as_its_name() {
    use incline_runtime::msg::topics;
    let _watchdog = watchdog("typed", 60);
    // A root of its own: creating nodes in the shared test root sweeps other tests'
    // freshly killed children early (iceoryx2 cleans dead nodes on node creation).
    let root = std::env::temp_dir().join(format!("incline-typed-{}", std::process::id()));
    let prefix = "typed";
    let ctx = Context::with_root(&root, prefix, "typed").unwrap();
    let mut publ = ctx.publisher_for(topics::MOTOR_COMMAND).unwrap();
    // A string-named subscriber on the same name sees the typed publisher's samples.
    let mut by_name = ctx
        .subscriber::<MotorCommand>(topics::MOTOR_COMMAND.name(), Duration::MAX)
        .unwrap();
    let mut typed = ctx
        .subscriber_for(topics::MOTOR_COMMAND, Duration::MAX)
        .unwrap();
    let mut other = ctx
        .passive_subscriber_for(topics::CONTROLLER_STATUS, Duration::MAX)
        .unwrap();
    assert_eq!(publ.service(), format!("{prefix}/motor_command"));
    publ.publish(cmd(5.0, 0)).unwrap();
    assert_eq!(typed.wait(WAIT).unwrap(), 1);
    assert_eq!(by_name.wait(WAIT).unwrap(), 1);
    assert_eq!(
        typed.latest().unwrap().unwrap().msg.rotor_speed_radps[0],
        5.0
    );
    assert_eq!(other.drain().unwrap(), 0, "another topic stays empty");
    drop((publ, by_name, typed, other, ctx));
    std::fs::remove_dir_all(&root).unwrap();
}

#[test]
fn a_root_too_long_for_the_event_sockets_is_refused_naming_the_limit() {
    let base = std::env::temp_dir().join(format!("incline-long-{}", std::process::id()));
    let deep = base.join("x".repeat(20));
    std::fs::create_dir_all(&base).unwrap();
    let err = Context::with_root(&deep, &test_prefix("long"), "n").unwrap_err();
    assert!(err.to_string().contains("108-byte"), "{err}");
    // A short prefix under the same root fits.
    let ctx = Context::with_root(&deep, "r", "n").unwrap();
    let mut p = ctx.publisher::<MotorCommand>("m").unwrap();
    let mut s = ctx.subscriber::<MotorCommand>("m", Duration::MAX).unwrap();
    p.publish(cmd(1.0, 0)).unwrap();
    assert_eq!(s.wait(WAIT).unwrap(), 1);
    drop((p, s, ctx));
    std::fs::remove_dir_all(&base).unwrap();
}

#[test]
fn wait_until_returns_on_a_sample_or_at_the_deadline() {
    use incline_runtime::clock::monotonic_ns;
    let _watchdog = watchdog("wait_until", 60);
    // A root of its own, as the typed-topic test.
    let root = std::env::temp_dir().join(format!("incline-until-{}", std::process::id()));
    let ctx = Context::with_root(&root, "until", "until").unwrap();
    let mut publ = ctx.publisher::<MotorCommand>("m").unwrap();
    let mut sub = ctx.subscriber::<MotorCommand>("m", Duration::MAX).unwrap();
    // Nothing published: returns 0 no earlier than the deadline.
    let deadline = monotonic_ns() + 20_000_000;
    assert_eq!(sub.wait_until(deadline).unwrap(), 0);
    assert!(monotonic_ns() >= deadline);
    // A sample already waiting: returned at once, long before a far deadline.
    publ.publish(cmd(1.0, 0)).unwrap();
    let far = monotonic_ns() + 60_000_000_000;
    assert_eq!(sub.wait_until(far).unwrap(), 1);
    assert!(monotonic_ns() < far);
    // A deadline in the past only drains.
    publ.publish(cmd(2.0, 0)).unwrap();
    assert_eq!(sub.wait_until(0).unwrap(), 1);
    assert_eq!(sub.wait_until(0).unwrap(), 0);
    assert_eq!(sub.latest().unwrap().unwrap().msg.rotor_speed_radps[0], 2.0);
    drop((publ, sub, ctx));
    std::fs::remove_dir_all(&root).unwrap();
}
