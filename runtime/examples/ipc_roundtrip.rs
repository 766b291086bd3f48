//! Cost of one shared-memory hop, stated against the machine's own floor.
//!
//! Two processes play ping-pong, paced at 1 kHz like the real loops (so every wake-up
//! is from idle, not from a hot spin):
//! 1. bare iceoryx2 events: notifier → listener and back, no payload. Its round trip
//!    / 2 is the floor of any event-driven hop.
//! 2. the typed path of `incline_runtime::ipc`: `Publisher::publish` (loan, write,
//!    send, notify) → `Subscriber::wait` + `latest` → publish back. The one-way hop is
//!    receive − publish from the message timestamps (one CLOCK_MONOTONIC, one host).
//! 3. the timer baseline (`rt::timer_baseline`) at the normal scheduler and at FIFO.
//!
//! Run: `cargo run --release -p incline-runtime --example ipc_roundtrip -- [N] [--fifo P] [--mlock]`
//! (`--mlock`: both processes also mlockall; on the 2-vCPU test VM that made every
//! cross-process wake-up about 4× slower, see `RtConfig::realtime`).

use std::process::{Command, Stdio};
use std::time::Duration;

use iceoryx2::prelude::*;
use incline_runtime::ipc::{iox_config, remove_id_segment_if_unused, unique_prefix, Context};
use incline_runtime::msg::{Header, MotorCommand};
use incline_runtime::rt::{monotonic_ns, timer_baseline, PeriodicLoop, RtConfig};
use incline_runtime::stats::{Latency, LatencySummary};

const WARMUP: u64 = 200;
const PACE: Duration = Duration::from_millis(1);
const CHILD_WAIT: Duration = Duration::from_secs(5);
/// Set by `--mlock` (and inherited by the children): also mlockall.
const MLOCK_VAR: &str = "INCLINE_RTT_MLOCK";

fn rt_config(fifo: Option<u8>) -> RtConfig {
    match fifo {
        Some(p) => RtConfig {
            lock_memory: std::env::var_os(MLOCK_VAR).is_some(),
            ..RtConfig::realtime(p, None)
        },
        None => RtConfig::default(),
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--child") {
        let fifo = args.get(5).and_then(|s| s.parse().ok());
        let _rt = rt_config(fifo).apply();
        let n: u64 = args[4].parse()?;
        return match args[2].as_str() {
            "bare" => child_bare(&args[3], n),
            _ => child_typed(&args[3], n),
        };
    }
    let n: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(3000);
    if args.iter().any(|a| a == "--mlock") {
        // SAFETY: set before any thread or child exists.
        unsafe { std::env::set_var(MLOCK_VAR, "1") };
    }
    let fifo: Option<u8> = args
        .iter()
        .position(|a| a == "--fifo")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok());
    let rt = rt_config(fifo).apply();
    println!(
        "iterations {n} (+{WARMUP} warm-up), paced at {PACE:?}; FIFO {:?}, dma latency held {}",
        rt.fifo_priority, rt.dma_latency_held
    );

    let bare = run_bare(n, fifo)?;
    let (hop, typed_rtt) = run_typed(n, fifo)?;
    let print = |name: &str, s: &LatencySummary| {
        println!(
            "{name:<34} p50 {:>7.2} µs  p99 {:>7.2} µs  max {:>8.2} µs  (n={})",
            s.p50, s.p99, s.max, s.count
        )
    };
    print("bare event round trip", &bare);
    print("typed round trip", &typed_rtt);
    print("typed hop (receive − publish)", &hop);
    println!(
        "typed hop / (bare RTT / 2): p50 {:.2}×  p99 {:.2}×",
        hop.p50 / (bare.p50 / 2.0),
        hop.p99 / (bare.p99 / 2.0)
    );
    drop(rt);

    let period = Duration::from_millis(2);
    let normal = timer_baseline(period, Duration::from_secs(3), &RtConfig::default());
    print("timer baseline 500 Hz, normal", &normal);
    let fifo_cfg = RtConfig::realtime(fifo.unwrap_or(80), None);
    let rt_base = timer_baseline(period, Duration::from_secs(3), &fifo_cfg);
    print("timer baseline 500 Hz, FIFO+dma+spin", &rt_base);
    let locked = RtConfig {
        lock_memory: true,
        ..fifo_cfg
    };
    let rt_locked = timer_baseline(period, Duration::from_secs(3), &locked);
    print("  same + mlockall (process-wide)", &rt_locked);
    Ok(())
}

fn spawn_child(
    mode: &str,
    prefix: &str,
    n: u64,
    fifo: Option<u8>,
) -> std::io::Result<std::process::Child> {
    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.args(["--child", mode, prefix, &(n + WARMUP).to_string()]);
    if let Some(p) = fifo {
        cmd.arg(p.to_string());
    }
    cmd.stdin(Stdio::null()).spawn()
}

type Events = (
    iceoryx2::port::notifier::Notifier<ipc::Service>,
    iceoryx2::port::listener::Listener<ipc::Service>,
);

fn bare_ports(
    node: &Node<ipc::Service>,
    prefix: &str,
    send: &str,
    recv: &str,
) -> Result<Events, Box<dyn std::error::Error>> {
    let open = |topic: &str| {
        let name = ServiceName::new(&format!("{prefix}/{topic}"))?;
        Ok::<_, Box<dyn std::error::Error>>(node.service_builder(&name).event().open_or_create()?)
    };
    let notifier = open(send)?.notifier_builder().create()?;
    let listener = open(recv)?.listener_builder().create()?;
    Ok((notifier, listener))
}

fn run_bare(n: u64, fifo: Option<u8>) -> Result<LatencySummary, Box<dyn std::error::Error>> {
    let prefix = unique_prefix("rtt-bare");
    let node = NodeBuilder::new()
        .config(&iox_config(&prefix)?)
        .create::<ipc::Service>()?;
    let (ping, pong) = bare_ports(&node, &prefix, "ping", "pong")?;
    let mut child = spawn_child("bare", &prefix, n, fifo)?;
    // Wait until the child's listener exists (its notifier will answer the first ping).
    std::thread::sleep(Duration::from_millis(300));
    let mut rtt = Latency::default();
    let mut pacer = PeriodicLoop::new(PACE);
    for i in 0..n + WARMUP {
        pacer.wait_next();
        let t0 = monotonic_ns();
        ping.notify()?;
        let got = pong.timed_wait(|_| {}, CHILD_WAIT)?;
        let t1 = monotonic_ns();
        if got == 0 {
            return Err("bare child stopped answering".into());
        }
        if i >= WARMUP {
            rtt.record_span(t0, t1);
        }
    }
    child.wait()?;
    // A bare node leaves iceoryx2's per-prefix id segment behind; `Context` removes
    // it on drop, here it is done by hand.
    drop((ping, pong, node));
    remove_id_segment_if_unused(&prefix)?;
    Ok(rtt.summary())
}

fn child_bare(prefix: &str, n: u64) -> Result<(), Box<dyn std::error::Error>> {
    let node = NodeBuilder::new()
        .config(&iox_config(prefix)?)
        .create::<ipc::Service>()?;
    let (pong, ping) = bare_ports(&node, prefix, "pong", "ping")?;
    let mut answered = 0;
    while answered < n {
        if ping.timed_wait(|_| {}, CHILD_WAIT)? == 0 {
            break;
        }
        pong.notify()?;
        answered += 1;
    }
    Ok(())
}

fn run_typed(
    n: u64,
    fifo: Option<u8>,
) -> Result<(LatencySummary, LatencySummary), Box<dyn std::error::Error>> {
    let prefix = unique_prefix("rtt-typed");
    let ctx = Context::with_name(&prefix, "rtt-parent")?;
    let mut ping = ctx.publisher::<MotorCommand>("ping")?;
    let mut pong = ctx.subscriber::<MotorCommand>("pong", Duration::from_secs(1))?;
    let mut child = spawn_child("typed", &prefix, n, fifo)?;
    std::thread::sleep(Duration::from_millis(300));
    let (mut hop, mut rtt) = (Latency::default(), Latency::default());
    let mut pacer = PeriodicLoop::new(PACE);
    for i in 0..n + WARMUP {
        let tick = pacer.wait_next();
        let sent_ns = monotonic_ns();
        let msg = MotorCommand {
            header: Header {
                sample_time_ns: tick.woke_ns,
                ..Default::default()
            },
            ..Default::default()
        };
        ping.publish_at(msg, sent_ns)?;
        loop {
            if pong.wait(CHILD_WAIT)? == 0 {
                return Err("typed child stopped answering".into());
            }
            let Some(f) = pong.latest()? else { continue };
            // The child echoes our publish time as its sample time.
            if f.msg.header.sample_time_ns != sent_ns {
                continue;
            }
            let rx = monotonic_ns();
            if i >= WARMUP {
                // Child side: its receive time travels in the payload.
                let ping_publish = f.msg.header.sample_time_ns;
                let child_rx = f.msg.rotor_speed_radps[0] as u64;
                hop.record_span(ping_publish, child_rx);
                hop.record_span(f.msg.header.publish_time_ns, rx);
                rtt.record_span(ping_publish, rx);
            }
            break;
        }
    }
    child.wait()?;
    Ok((hop.summary(), rtt.summary()))
}

fn child_typed(prefix: &str, n: u64) -> Result<(), Box<dyn std::error::Error>> {
    let ctx = Context::with_name(prefix, "rtt-child")?;
    let mut ping = ctx.subscriber::<MotorCommand>("ping", Duration::from_secs(1))?;
    let mut pong = ctx.publisher::<MotorCommand>("pong")?;
    let mut answered = 0;
    while answered < n {
        if ping.wait(CHILD_WAIT)? == 0 {
            break;
        }
        let rx = monotonic_ns();
        let Some(f) = ping.take_new()? else { continue };
        let mut reply = MotorCommand::default();
        // Echo: sample time = the ping's publish time, payload = our receive time.
        reply.header.sample_time_ns = f.msg.header.publish_time_ns;
        reply.rotor_speed_radps[0] = rx as f64;
        pong.publish(reply)?;
        answered += 1;
    }
    Ok(())
}
