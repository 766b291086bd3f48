//! `incline emulate` (docs/design.md §5, issue 13): the plant as hardware, in its
//! own process, sharing no memory with the stack. Everything it says goes over
//! the wire protocols a real vehicle speaks:
//! - the PX4 1.13 stand-in ([`StandInSocket`], `incline-bridge`'s state machine) on
//!   `emulate.autopilot_url`: HEARTBEAT, HIGHRES_IMU at the rate
//!   MAV_CMD_SET_MESSAGE_INTERVAL asked (PX4's 50 Hz otherwise), OFFBOARD and arming
//!   by PX4's rules; its rotor speeds drive the plant;
//! - a NatNet server (`incline_mocap::net::NatNetServer`) on `emulate.mocap_url`:
//!   one frame per mocap sample of today's sensor model (120 Hz, noise, latency),
//!   in the mocap's frames (`[mocap]`'s up axis and offsets, inverted), stamped
//!   with camera mid-exposure = capture instant and transmit = send instant;
//! - the plant ([`EmulatorLogic`], built by `World::new`) is held still until the
//!   stand-in is armed in OFFBOARD, then flies; the referee judges it from the true
//!   state (the report, `--report`) on a phase inferred from the rotors and the
//!   plant's contact ([`inferred_phase`]); the flight judged ends at the
//!   companion's last setpoint when the stand-in's offboard-loss failsafe engages.
//!
//! Runs until SIGINT/SIGTERM, `--duration` s after the release, or (with
//! `--exit-when-done`) the referee's end condition or the companion's stop.

pub mod logic;

use std::collections::BTreeMap;
use std::io::Write as _;
use std::net::ToSocketAddrs;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use incline_bridge::codec::Px4Mode;
use incline_bridge::standin::StandInParams;
use incline_controller::Scenario;
use incline_mocap::natnet::{FrameTiming, RigidBody, RigidBodyDef};
use incline_mocap::net::NatNetServer;
use incline_runtime::msg::MocapPose;
use incline_runtime::rt::{self, monotonic_ns, PeriodicLoop, RtConfig};
use serde::Serialize;

use crate::config::Config;
use crate::nodes::sim::StandInSocket;
use crate::nodes::summary::Outcome;
pub use logic::{inferred_phase, EmulatorLogic, EmulatorOutput};

/// The emulator's tick (physics is caught up to each tick's deadline).
pub const TICK: Duration = Duration::from_millis(1);
/// Mean marker residual reported with every rigid body, m.
const MEAN_ERROR_M: f32 = 0.0003;

/// What `incline emulate` was asked to do.
#[derive(Clone, Debug)]
pub struct EmulateOptions {
    pub scenario: Scenario,
    pub report: Option<PathBuf>,
    /// Stop this long after the release, s.
    pub duration_s: Option<f64>,
    /// Stop once the referee's end condition is reached.
    pub exit_when_done: bool,
    /// Every NatNet frame sent, one JSON object a line (for the independent decoders).
    pub frames_log: Option<PathBuf>,
    /// Created once both servers are bound (a launcher's ready signal: `incline up
    /// --plant wire`).
    pub ready_file: Option<PathBuf>,
    /// The launcher that started it: SIGTERM when it dies (an orphan never serves on).
    pub parent_pid: Option<u32>,
}

/// NatNet server counters.
#[derive(Clone, Debug, Default, Serialize)]
pub struct NatNetCounters {
    pub frames_sent: u64,
    pub frames_dropped_by_window: u64,
    pub requests: u64,
    pub connects: u64,
    pub malformed_requests: u64,
    pub send_errors: u64,
    pub clients_at_end: usize,
}

/// The emulator's report (`--report`): the referee's outcome from the true plant and
/// what went over each wire.
#[derive(Clone, Debug, Serialize)]
pub struct EmulateReport {
    pub scenario: &'static str,
    /// Start → the stand-in armed in OFFBOARD (the plant released), s.
    pub released_after_s: Option<f64>,
    /// How it ended: done, duration, interrupted.
    pub ended: &'static str,
    /// Mission time of the companion's last setpoint, when it stopped commanding
    /// (the offboard-loss failsafe engaged): the end of the flight judged, s.
    pub companion_stopped_at_s: Option<f64>,
    pub outcome: Outcome,
    pub autopilot_url: String,
    pub mocap_url: String,
    pub natnet: NatNetCounters,
    /// The stand-in's counters (`standin_*`, as in the sim's summary).
    pub counters: BTreeMap<String, u64>,
    pub physics_steps: u64,
    pub wall_time_s: f64,
}

/// The stand-in of `cfg` listening on `emulate.autopilot_url` (the sim's settings:
/// the bridge's throttle map and ids, 500 Hz HIGHRES_IMU possible); unlike the
/// sim's, PX4's pre-arm IMU check is on (the emulator's IMU runs from the start).
pub fn standin_params(cfg: &Config) -> StandInParams {
    StandInParams {
        autopilot_url: cfg.emulate.autopilot_url.clone(),
        map: cfg.bridge.map.clone(),
        battery: cfg.sim.battery_for(&cfg.vehicle),
        companion_system_id: cfg.bridge.system_id,
        system_id: cfg.bridge.autopilot_system_id,
        component_id: cfg.bridge.autopilot_component_id,
        prearm_imu_check: true,
        px4: incline_bridge::standin::Px4Params {
            IMU_INTEG_RATE: 1000.0,
            ..Default::default()
        },
        ..StandInParams::default()
    }
}

/// The NatNet server of `cfg`: `emulate.natnet` with `emulate.mocap_url`'s host and
/// port, describing one rigid body `mocap.rigid_body_id` named "incline".
pub fn natnet_server(cfg: &Config) -> anyhow::Result<NatNetServer> {
    let src = cfg.emulate.mocap_source()?;
    let ip = (src.host.as_str(), src.port)
        .to_socket_addrs()
        .ok()
        .and_then(|mut a| {
            a.find_map(|a| match a.ip() {
                std::net::IpAddr::V4(v4) => Some(v4),
                _ => None,
            })
        })
        .with_context(|| {
            format!(
                "emulate.mocap_url: {} has no IPv4 address",
                cfg.emulate.mocap_url
            )
        })?;
    let server_cfg = incline_mocap::ServerConfig {
        command_port: src.port,
        ..cfg.emulate.natnet.clone()
    };
    let defs = vec![RigidBodyDef {
        name: "incline".into(),
        id: cfg.mocap.rigid_body_id,
        parent_id: -1,
        offset_m: [0.0; 3],
        markers_m: Vec::new(),
    }];
    NatNetServer::bind(&server_cfg, ip, defs)
        .with_context(|| format!("emulate.mocap_url: binding {}", cfg.emulate.mocap_url))
}

fn bind_error_is_in_use(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::AddrInUse)
    })
}

/// The rigid body of a mocap sample in the mocap's frames.
fn to_rigid_body(cfg: &Config, map: &incline_mocap::FrameMap, m: &MocapPose) -> RigidBody {
    let p = map.to_mocap(m.pos_world_m, m.quat_world_from_body);
    RigidBody::from_pose(
        cfg.mocap.rigid_body_id,
        p.pos_m,
        p.quat_wxyz,
        MEAN_ERROR_M,
        true,
    )
}

/// Runs `incline emulate` (see the module doc); exit 2 when an address is taken.
pub fn main(cfg: &Config, opts: &EmulateOptions) -> anyhow::Result<ExitCode> {
    rt::termination_flag();
    if opts.parent_pid.is_some() {
        crate::nodes::lifecycle::die_with_parent(opts.parent_pid);
    }
    let wall = Instant::now();
    let mut logic = EmulatorLogic::new(cfg, opts.scenario)?;
    let mut standin = match StandInSocket::open(standin_params(cfg)) {
        Ok(s) => s,
        Err(e) => {
            eprintln!(
                "incline emulate: emulate.autopilot_url: {}: {e}",
                cfg.emulate.autopilot_url
            );
            return Ok(ExitCode::from(2));
        }
    };
    let mut natnet = match natnet_server(cfg) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("incline emulate: {e:#}");
            return Ok(ExitCode::from(if bind_error_is_in_use(&e) { 2 } else { 1 }));
        }
    };
    let map = cfg.mocap.frame_map();
    let mut frames_log = match &opts.frames_log {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    println!(
        "incline emulate: {} vehicle; autopilot (PX4 1.13 stand-in) on {}, NatNet {} on {} (rigid body {}); held until armed in OFFBOARD",
        opts.scenario.name(),
        cfg.emulate.autopilot_url,
        cfg.emulate.natnet.natnet_version,
        cfg.emulate.mocap_url,
        cfg.mocap.rigid_body_id,
    );
    let _ = std::io::stdout().flush();
    if let Some(p) = &opts.ready_file {
        std::fs::write(p, b"ready\n").with_context(|| format!("creating {}", p.display()))?;
    }

    let start_ns = monotonic_ns();
    logic.set_origin_ns(start_ns);
    // The autopilot's IMU runs from power-on.
    standin.on_imu(start_ns, &logic.at_rest_imu(start_ns));
    let mut pacer = PeriodicLoop::with_config(TICK, &RtConfig::default());
    pacer.start_at(start_ns + TICK.as_nanos() as u64);
    let mut frame_number: i32 = 0;
    let mut counters = NatNetCounters::default();
    let mut released_after_s = None;
    let mut done_at: Option<f64> = None;
    let mut last_setpoint_ns: Option<u64> = None;
    let ended = loop {
        if rt::termination_requested() {
            break "interrupted";
        }
        let tick = pacer.wait_next();
        let now = monotonic_ns();
        let mut events: Vec<EmulatorOutput> = Vec::new();
        logic.advance_to(tick.deadline_ns, &mut |o| match o {
            EmulatorOutput::Imu(imu) => standin.on_imu(now, &imu),
            other => events.push(other),
        });
        for ev in events {
            match ev {
                EmulatorOutput::Mocap(m) => {
                    let body = to_rigid_body(cfg, &map, &m);
                    let sent_ns = monotonic_ns();
                    let timing = FrameTiming {
                        timestamp_s: m.header.sample_time_ns.saturating_sub(start_ns) as f64 * 1e-9,
                        camera_mid_exposure_ticks: m.header.sample_time_ns,
                        camera_data_received_ticks: sent_ns,
                        transmit_ticks: sent_ns,
                        ..FrameTiming::default()
                    };
                    let _ = natnet.send_frame(frame_number, std::slice::from_ref(&body), &timing);
                    if let Some(w) = frames_log.as_mut() {
                        let line = serde_json::json!({
                            "frame": frame_number,
                            "id": body.id,
                            "pos": body.pos_m,
                            "quat_xyzw": body.quat_xyzw,
                            "sample_time_ns": m.header.sample_time_ns,
                            "pos_world_m": m.pos_world_m,
                            "quat_world_from_body": m.quat_world_from_body,
                        });
                        let _ = writeln!(w, "{line}");
                    }
                    frame_number = frame_number.wrapping_add(1);
                }
                EmulatorOutput::MocapDropped(_) => counters.frames_dropped_by_window += 1,
                EmulatorOutput::Phase(p, t) => {
                    println!(
                        "incline emulate: t = {t:.3} s  phase {} (inferred)",
                        p.name()
                    )
                }
                EmulatorOutput::Done(t) => {
                    println!("incline emulate: t = {t:.3} s  the referee's end condition");
                    done_at = Some(t);
                }
                EmulatorOutput::Imu(_) => {}
            }
        }
        if natnet.poll_requests().is_err() {
            counters.send_errors += 1;
        }
        standin.poll(monotonic_ns());
        let st = standin.state();
        if !logic.released() && st.armed && st.mode == Px4Mode::Offboard && st.failsafe.is_none() {
            logic.release();
            let after = (monotonic_ns() - start_ns) as f64 * 1e-9;
            released_after_s = Some(after);
            println!(
                "incline emulate: armed in OFFBOARD {after:.2} s after the start: the plant is released"
            );
        }
        logic.on_autopilot(standin.rotor_command());
        if st.last_setpoint_ns != last_setpoint_ns {
            last_setpoint_ns = st.last_setpoint_ns;
            logic.on_setpoint();
        }
        if logic.released() && !logic.done() && st.failsafe.is_some() {
            let since = monotonic_ns().saturating_sub(last_setpoint_ns.unwrap_or(0));
            let at = (logic.mission_time_s() - since as f64 * 1e-9).max(0.0);
            logic.companion_stopped(at);
            println!(
                "incline emulate: t = {:.3} s  the companion stopped commanding (offboard-loss failsafe); judged at its last setpoint, t = {at:.3} s",
                logic.mission_time_s()
            );
            done_at = Some(at);
        }
        if opts.exit_when_done && done_at.is_some() {
            break "done";
        }
        if opts
            .duration_s
            .is_some_and(|d| logic.released() && logic.mission_time_s() >= d)
        {
            break "duration";
        }
    };
    if let Some(w) = frames_log.as_mut() {
        let _ = w.flush();
    }
    // A serial port gets the frames still queued for it, whole.
    let unsent = standin.drain(Duration::from_millis(200)) as u64;
    let s = natnet.stats;
    counters.frames_sent = s.frames_sent;
    counters.requests = s.requests;
    counters.connects = s.connects;
    counters.malformed_requests = s.malformed;
    counters.send_errors += s.send_errors;
    counters.clients_at_end = natnet.clients();
    let st = standin.standin().stats();
    let c = standin.counters();
    let standin_counters: BTreeMap<String, u64> = [
        ("standin_setpoints_received", st.setpoints_received),
        ("standin_setpoints_ignored", st.setpoints_ignored),
        ("standin_setpoints_invalid", st.setpoints_invalid),
        ("standin_commands_received", st.commands_received),
        ("standin_commands_rejected", st.commands_rejected),
        ("standin_imu_sent", st.imu_sent),
        ("standin_imu_skipped", st.imu_skipped),
        ("standin_timesync_replies", st.timesync_replies),
        ("standin_mocap_received", st.mocap_received),
        ("standin_failsafes", st.failsafes),
        ("standin_sys_status_sent", st.sys_status_sent),
        ("standin_battery_status_sent", st.battery_status_sent),
        ("standin_battery_min_mv", st.battery_min_mv),
        ("standin_battery_max_mv", st.battery_max_mv),
        ("standin_battery_consumed_mah", st.battery_consumed_mah),
        ("standin_datagrams_received", c.datagrams_received),
        ("standin_frames_sent", c.frames_sent),
        ("standin_sends_dropped", c.sends_dropped),
        ("standin_bytes_unsent_at_exit", unsent),
        ("standin_send_errors", c.send_errors),
        (
            "standin_malformed",
            standin.standin().decode_stats().malformed(),
        ),
        (
            "standin_imu_interval_us",
            standin.standin().imu_interval_ns() / 1000,
        ),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let report = EmulateReport {
        scenario: opts.scenario.name(),
        released_after_s,
        ended,
        companion_stopped_at_s: logic.stopped_at_s(),
        outcome: logic.outcome(),
        autopilot_url: cfg.emulate.autopilot_url.clone(),
        mocap_url: cfg.emulate.mocap_url.clone(),
        natnet: counters,
        counters: standin_counters,
        physics_steps: logic.physics_steps(),
        wall_time_s: wall.elapsed().as_secs_f64(),
    };
    print_outcome(&report);
    if let Some(p) = &opts.report {
        std::fs::write(p, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("writing report {}", p.display()))?;
    }
    Ok(match ended {
        "interrupted" => ExitCode::from(130),
        _ => ExitCode::SUCCESS,
    })
}

fn print_outcome(r: &EmulateReport) {
    let o = &r.outcome;
    println!(
        "incline emulate: ended ({}); released after {}; {} NatNet frames sent ({} withheld by mocap dropout windows), {} HIGHRES_IMU sent",
        r.ended,
        r.released_after_s
            .map_or("never".to_string(), |s| format!("{s:.2} s")),
        r.natnet.frames_sent,
        r.natnet.frames_dropped_by_window,
        r.counters.get("standin_imu_sent").copied().unwrap_or(0),
    );
    match &o.touchdown {
        Some(t) => println!(
            "incline emulate: touchdown at t = {:.3} s: {:.2} mm from the point, {:.3} deg, {:.1} mm/s; landed {}",
            t.time_s,
            t.position_error_m * 1e3,
            t.attitude_error_deg,
            t.speed_mps * 1e3,
            o.landed
        ),
        None => println!("incline emulate: no touchdown"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::ConfigError;

    fn key_of(sets: &[&str]) -> String {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        match Config::load(None, &sets) {
            Err(ConfigError::Key(e)) => e.key,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn emulate_and_mocap_config_errors_name_the_key() {
        assert_eq!(
            key_of(&["emulate.mocap_url=qtm://127.0.0.1"]),
            "emulate.mocap_url"
        );
        assert_eq!(
            key_of(&["emulate.mocap_url=127.0.0.1:1510"]),
            "emulate.mocap_url"
        );
        assert_eq!(
            key_of(&["emulate.autopilot_url=nowhere"]),
            "emulate.autopilot_url"
        );
        assert_eq!(
            key_of(&["emulate.natnet.rate_hz=100.0"]),
            "emulate.natnet.rate_hz"
        );
        assert_eq!(
            key_of(&["emulate.natnet.natnet_version=\"2.0\""]),
            "emulate.natnet.natnet_version"
        );
        assert_eq!(
            key_of(&["emulate.mocap_dropouts_s=[[1.0, -0.5]]"]),
            "emulate.mocap_dropouts_s[0]"
        );
        assert_eq!(key_of(&["mocap.source=vrpn://x"]), "mocap.source");
        assert_eq!(
            key_of(&["mocap.gate.timeout_s=0.0"]),
            "mocap.gate.timeout_s"
        );
        // The defaults of emulate and fly meet on localhost.
        let c = Config::default();
        assert_eq!(
            c.emulate.autopilot_url.strip_prefix("udpin:"),
            c.bridge.autopilot_url.strip_prefix("udpout:")
        );
        assert_eq!(c.emulate.mocap_url, c.mocap.source);
    }

    #[test]
    fn the_example_vehicle_config_loads() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/vehicle.toml");
        let c = Config::load(Some(&path), &[]).unwrap();
        assert!(c.bridge.autopilot_url.starts_with("serial:"));
        assert!(c.mocap.source.starts_with("natnet://"));
        assert!(!c.bridge.auto_reengage);
    }
}
