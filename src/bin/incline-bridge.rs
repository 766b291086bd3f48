//! `incline-bridge`: the MAVLink motor bridge process (docs/design.md §5). Motor commands from
//! shared memory go to the autopilot at `bridge.autopilot_url` as MAVLink 2; its IMU
//! and link status come back to shared memory. See `incline::nodes::bridge`.
//!
//! Exit codes: 0 after SIGINT/SIGTERM, 2 on a configuration error (the message names
//! the key), 1 on any other failure.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context as _;
use clap::Parser;
use incline::config::Config;
use incline::nodes::bridge::{run_bridge, BridgeOptions};
use incline::nodes::bridge_dds::run_dds_bridge;
use incline_bridge::budget::LinkBudget;
use incline_bridge::link::AutopilotProtocol;
use incline_bridge::transport::Address;
use incline_runtime::msg::topics;
use incline_runtime::rt::{self, RtConfig};

#[derive(Parser)]
#[command(
    name = "incline-bridge",
    about = "Motor bridge: shm motor commands → autopilot (MAVLink, or uXRCE-DDS with bridge.autopilot = \"px4-dds\"), IMU and link status → shm"
)]
struct Args {
    /// Service prefix of the run (shared by every process of it).
    #[arg(long)]
    prefix: String,
    /// TOML configuration file.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override a key: --set bridge.autopilot_url='"udpout:127.0.0.1:14580"' (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Written once the socket and the shared-memory ports exist.
    #[arg(long)]
    ready_file: Option<PathBuf>,
    /// Timing and counters (JSON) written here at exit.
    #[arg(long)]
    timing_out: Option<PathBuf>,
    /// Topic for the IMU decoded from the autopilot.
    #[arg(long, default_value = topics::IMU.name())]
    imu_topic: String,
    /// LinkStatus period, ms (it is also published on every change).
    #[arg(long, default_value_t = 100)]
    status_period_ms: u64,
    /// SCHED_FIFO priority (1..=99); the normal scheduler without it.
    #[arg(long)]
    rt_priority: Option<u8>,
    /// CPU to pin the bridge to.
    #[arg(long)]
    cpu: Option<usize>,
    /// The launcher's pid: exit at once if it is already gone, and get SIGTERM when
    /// it dies (as the other processes of `incline up`).
    #[arg(long)]
    parent_pid: Option<u32>,
    /// Restarted by the launcher mid-flight: hands-off; stream again only if the
    /// autopilot's first heartbeat says armed in OFFBOARD (`Bridge::resuming`).
    #[arg(long)]
    resume: bool,
}

fn main() -> ExitCode {
    let args = Args::parse();
    if args.parent_pid.is_some() {
        incline::nodes::die_with_parent(args.parent_pid);
    }
    let cfg = match Config::load(args.config.as_deref(), &args.sets) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("incline-bridge: config error: {e}");
            return ExitCode::from(2);
        }
    };
    match run(&args, &cfg) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("incline-bridge: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(args: &Args, cfg: &Config) -> anyhow::Result<()> {
    rt::termination_flag();
    let rt_cfg = match args.rt_priority {
        Some(p) => RtConfig::realtime(p, args.cpu),
        None => RtConfig {
            cpu: args.cpu,
            ..RtConfig::default()
        },
    };
    let _rt = rt_cfg.apply();
    let opts = BridgeOptions {
        imu_topic: args.imu_topic.clone(),
        status_period: Duration::from_millis(args.status_period_ms.max(1)),
        ready_file: args.ready_file.clone(),
        log_events: true,
        resume: args.resume,
        counters_file: args
            .timing_out
            .as_deref()
            .map(incline_runtime::counters::page_path_for),
    };
    if cfg.bridge.autopilot == AutopilotProtocol::Px4Dds {
        if args.resume {
            anyhow::bail!(
                "--resume: the DDS bridge cannot resume mid-flight (not hands-off); not restarted"
            );
        }
        return run_dds(args, cfg, &opts);
    }
    warn_serial_budget(cfg);
    let report = run_bridge(&args.prefix, &cfg.bridge, &opts, &rt::termination_requested)
        .context("bridge")?;
    eprintln!(
        "incline-bridge: exit: {} setpoints sent, {} frames dropped, shm→UDP p50 {:.1} µs p99 {:.1} µs, TIMESYNC RTT p50 {:.1} µs",
        report.stats.setpoints_sent,
        report.decode.malformed,
        report.motor_command_to_udp_send_us.receive_minus_publish.p50,
        report.motor_command_to_udp_send_us.receive_minus_publish.p99,
        report.timesync_rtt_us.p50,
    );
    if let Some(path) = &args.timing_out {
        let json = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// On a serial link: the byte budget of the configured rates (mocap poses at
/// `sim.sensors.mocap_rate_hz`, the mocap rate of the run), and a warning for each
/// direction that does not fit (`incline_bridge::budget`).
fn warn_serial_budget(cfg: &Config) {
    if let Ok(Address::Serial { baud, .. }) = Address::parse(&cfg.bridge.autopilot_url) {
        let b = LinkBudget::new(&cfg.bridge, baud, cfg.sim.sensors.mocap_rate_hz);
        eprintln!("incline-bridge: {}", b.summary());
        for p in b.problems() {
            eprintln!("incline-bridge: warning: {p}");
        }
    }
}

/// `bridge.autopilot = "px4-dds"`: the uXRCE-DDS bridge (PX4 ≥ 1.15).
fn run_dds(args: &Args, cfg: &Config, opts: &BridgeOptions) -> anyhow::Result<()> {
    let report = run_dds_bridge(&args.prefix, &cfg.bridge, opts, &rt::termination_requested)
        .context("DDS bridge")?;
    let hop = &report.motor_command_to_dds_write_us.receive_minus_publish;
    eprintln!(
        "incline-bridge: exit: {} ActuatorMotors sent, {} withheld, {} malformed, shm→DDS write p50 {:.1} µs p99 {:.1} µs, sequence {}",
        report.stats.motors_sent,
        report.stats.motors_withheld,
        report.stats.malformed,
        hop.p50,
        hop.p99,
        report.final_sequence,
    );
    if let Some(path) = &args.timing_out {
        let json = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
