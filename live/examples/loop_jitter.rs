//! Does a live viewer disturb a 500 Hz loop? Runs a sleep-paced 500 Hz loop (normal
//! scheduler) that, with `on`, pushes what a sim step would (nine JSON channels, the
//! scene's pose and status) into a live server that a Python protocol client
//! (live/tests/ws_client.py) subscribes to in full; reports the loop's wake-up
//! lateness and its cost of the pushes per step.
//!
//! usage: cargo run -p incline-live --release --example loop_jitter -- off|on [SECONDS] [fifo]
//! (`fifo`: the loop runs SCHED_FIFO 50, as the real-time processes do; needs root)

use incline_controller::analysis::analyze;
use incline_live::{LiveConfig, LiveServer, SceneConfig, SceneGeometry, Tap, VehiclePose};
use incline_runtime::model::{SlopeParams, TetherParams, VehicleParams};
use incline_runtime::msg::{ControllerStatus, GroundTruth, Header};
use nalgebra::Vector3;
use std::io::Write;
use std::time::{Duration, Instant};

fn encode(m: &GroundTruth, out: &mut Vec<u8>) {
    let _ = write!(
        out,
        "{{\"seq\":{},\"pos_world_m\":[{},{},{}],\"tension_n\":{}}}",
        m.header.seq, m.pos_world_m[0], m.pos_world_m[1], m.pos_world_m[2], m.tension_n
    );
}

fn pct(v: &mut [u64], p: f64) -> u64 {
    v.sort_unstable();
    v[((v.len() - 1) as f64 * p) as usize]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let on = match args.get(1).map(String::as_str) {
        Some("on") => true,
        Some("off") => false,
        _ => return Err("usage: loop_jitter off|on [SECONDS]".into()),
    };
    let seconds: f64 = args.get(2).map_or(Ok(10.0), |s| s.parse())?;
    let fifo = args.get(3).map(String::as_str) == Some("fifo");
    let v = VehicleParams::default();
    let t = TetherParams::default();
    let a = analyze(&v, &SlopeParams::default(), &t, Vector3::zeros())?;
    let mut client = None;
    let mut taps: Vec<Tap<GroundTruth>> = Vec::new();
    let mut scene = None;
    let live = if on {
        let live = LiveServer::start(&LiveConfig {
            addr: "127.0.0.1:0".into(),
            ..Default::default()
        })?;
        for k in 0..9 {
            taps.push(live.json_channel(&format!("/topic{k}"), "t", b"{}", encode)?);
        }
        scene = Some(live.scene(SceneGeometry::new(&a, &v, &t), SceneConfig::default())?);
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/ws_client.py");
        client = Some(
            std::process::Command::new("python3")
                .args([script, &format!("ws://127.0.0.1:{}", live.port())])
                .arg(format!("{}", seconds + 5.0))
                .arg("/dev/null")
                .spawn()?,
        );
        while live.client_count() == 0 {
            std::thread::sleep(Duration::from_millis(10));
        }
        std::thread::sleep(Duration::from_millis(500));
        Some(live)
    } else {
        None
    };
    if fifo {
        let p = libc::sched_param { sched_priority: 50 };
        // SAFETY: plain syscall on the calling thread with a valid parameter.
        if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &p) } != 0 {
            return Err("SCHED_FIFO refused (needs root or CAP_SYS_NICE)".into());
        }
    }
    let period = Duration::from_micros(2000);
    let start = Instant::now();
    let (mut late_ns, mut cost_ns) = (Vec::new(), Vec::new());
    let mut k = 0u64;
    while start.elapsed().as_secs_f64() < seconds {
        k += 1;
        let deadline = start + period * k as u32;
        if let Some(d) = deadline.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
        late_ns.push(Instant::now().duration_since(deadline).as_nanos() as u64);
        let t_ns = k * 2_000_000;
        let m = GroundTruth {
            header: Header {
                sample_time_ns: t_ns,
                publish_time_ns: t_ns,
                seq: k,
            },
            pos_world_m: [0.5, 0.0, 0.5],
            quat_world_from_body: [1.0, 0.0, 0.0, 0.0],
            tension_n: 3.0,
            ..Default::default()
        };
        let c0 = Instant::now();
        for tap in &taps {
            tap.send(t_ns, &m);
        }
        if let Some(s) = &scene {
            s.vehicle(t_ns, &VehiclePose::from(&m));
            s.status(
                t_ns,
                &ControllerStatus {
                    header: m.header,
                    q_rad: [0.5, 0.0],
                    tethered: 1,
                    phase: 7,
                    ..Default::default()
                },
            );
        }
        cost_ns.push(c0.elapsed().as_nanos() as u64);
    }
    let steps = late_ns.len();
    println!(
        "live {}{}: {steps} steps; wake-up lateness p50 {} µs, p99 {} µs, p99.9 {} µs, max {} µs; pushes per step p50 {} ns, p99 {} ns",
        if on { "on " } else { "off" },
        if fifo { " (SCHED_FIFO)" } else { "" },
        pct(&mut late_ns, 0.5) / 1000,
        pct(&mut late_ns, 0.99) / 1000,
        pct(&mut late_ns, 0.999) / 1000,
        late_ns.last().unwrap() / 1000,
        pct(&mut cost_ns, 0.5),
        pct(&mut cost_ns, 0.99),
    );
    if let Some(live) = live {
        let stats = live.stop();
        let logged: u64 = stats.iter().map(|s| s.logged).sum();
        let dropped: u64 = stats.iter().map(|s| s.dropped).sum();
        println!("  live server: {logged} messages logged to the client, {dropped} dropped");
    }
    if let Some(mut c) = client {
        let _ = c.wait();
    }
    Ok(())
}
