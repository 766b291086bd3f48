//! `incline up --plant wire` (issue 13): `incline emulate` + `incline fly` on one
//! machine, over the wire protocols only.
//! - the emulator is a child of the run (this executable, `emulate`, the run's
//!   effective config: every `--set` and `--instance` port included), its ready file
//!   and report in the run directory; it is spawned first and must be ready (both
//!   servers bound) before the stack's processes start;
//! - then the fly launch path ([`super::fly::run_with`]) with mission = `--scenario`:
//!   mocap client, estimator, bridge, pre-arm checks, controller; the emulator is
//!   supervised beside them (its death ends the run) and stopped with them (SIGTERM);
//!   Ctrl-C flies the mission's abort to its defined state first, as `fly` does;
//! - the report is fly's with the emulator's truth where `--plant shm` has the sim's:
//!   `landed`, `touchdown`, `after_motors_off`, `takeoff`, tension and rotor extremes,
//!   `phases` (as the emulator infers them), `sim_time_s`; `success` = fly's success
//!   (goal phase, no abort, no unrecovered failure) and the emulator's verdict
//!   ([`super::report::plant_reached_goal`] on its outcome: landed, lifted off; the
//!   tethered hover is invisible on the wire and is fly's part); both are kept in
//!   `wire`, with the controller's phases.
//!
//! `--plant wire` is `up`'s default; `--plant shm` is the latency floor: the sim hands
//! the estimator its IMU and mocap samples over shared memory.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use incline_bridge::link::AutopilotProtocol;
use incline_controller::Scenario;
use serde::{Deserialize, Serialize};

use super::fly::{FlyOptions, PREARM_TIMEOUT_S};
use super::report::{plant_reached_goal, print_report, Failure, UpReport};
use super::supervisor::Supervisor;
use super::{check_listen_addresses, free_udp_port, motor_path, AddressInUse, UpOptions, RUN_TAG};
use crate::config::Config;
use crate::nodes::summary::{Outcome, PhaseSpan};
use crate::nodes::MotorPath;

/// What `incline up` runs the stack against.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum Plant {
    /// incline-sim, IMU and mocap over shared memory.
    Shm,
    /// An `incline emulate` child: HIGHRES_IMU from the PX4 stand-in, NatNet poses
    /// (`up`'s default).
    #[default]
    Wire,
}

impl Plant {
    pub fn name(self) -> &'static str {
        match self {
            Plant::Shm => "shm",
            Plant::Wire => "wire",
        }
    }
}

/// The emulator's name among the run's processes.
pub const EMULATOR: &str = "emulator";

/// The options of `up` that have no meaning with `--plant wire`, or `None`.
pub fn conflict(cfg: &Config, opts: &UpOptions) -> Option<String> {
    if opts.motor_path.unwrap_or_else(motor_path) == MotorPath::Shm {
        return Some(
            "--motor-path shm (or INCLINE_UP_MOTOR_PATH=shm): the emulator takes the motors only from its autopilot stand-in (MAVLink)"
                .into(),
        );
    }
    if opts.autopilot.unwrap_or(cfg.bridge.autopilot) == AutopilotProtocol::Px4Dds {
        return Some(
            "--autopilot px4-dds (or bridge.autopilot): the emulator is a PX4 1.13 stand-in (MAVLink only)"
                .into(),
        );
    }
    None
}

/// `--instance` with `--plant wire`: the emulator's listening ports (the stand-in's
/// `emulate.autopilot_url = udpin:…` and the NatNet command port of
/// `emulate.mocap_url`) move to free ones; the stack's `bridge.autopilot_url`
/// (`udpout:` to the same address) and `mocap.source` (the same URL) follow.
/// Returns the changes as `key: old -> new`.
pub fn move_to_free_ports(c: &mut Config) -> anyhow::Result<Vec<String>> {
    let mut changes = Vec::new();
    if let Some(listen) = c
        .emulate
        .autopilot_url
        .strip_prefix("udpin:")
        .map(str::to_owned)
    {
        let host = listen.rsplit_once(':').map_or("127.0.0.1", |(h, _)| h);
        let port = free_udp_port(host, "emulate.autopilot_url")?;
        let url = format!("udpin:{host}:{port}");
        if c.bridge.autopilot_url.strip_prefix("udpout:") == Some(listen.as_str()) {
            let to = format!("udpout:{host}:{port}");
            changes.push(format!(
                "bridge.autopilot_url: {} -> {to}",
                c.bridge.autopilot_url
            ));
            c.bridge.autopilot_url = to;
        }
        changes.insert(
            0,
            format!(
                "emulate.autopilot_url: {} -> {url}",
                c.emulate.autopilot_url
            ),
        );
        c.emulate.autopilot_url = url;
    }
    let src = c.emulate.mocap_source()?;
    let port = free_udp_port(&src.host, "emulate.mocap_url")?;
    let url = format!("natnet://{}:{port}", src.host);
    if c.mocap.source == c.emulate.mocap_url {
        changes.push(format!("mocap.source: {} -> {url}", c.mocap.source));
        c.mocap.source = url.clone();
    }
    changes.push(format!(
        "emulate.mocap_url: {} -> {url}",
        c.emulate.mocap_url
    ));
    c.emulate.mocap_url = url;
    Ok(changes)
}

/// The addresses the wire run binds: the emulator's stand-in and NatNet command
/// port, and the bridge's when it listens.
fn check_addresses(cfg: &Config) -> Result<(), AddressInUse> {
    let mut list = vec![
        ("emulate.autopilot_url", cfg.emulate.autopilot_url.clone()),
        ("bridge.autopilot_url", cfg.bridge.autopilot_url.clone()),
    ];
    if let Ok(src) = cfg.emulate.mocap_source() {
        list.push((
            "emulate.mocap_url",
            format!("udpin:{}:{}", src.host, src.port),
        ));
    }
    check_listen_addresses(list)
}

/// The emulator of a wire run.
pub(super) struct WirePlant {
    pub(super) scenario: Scenario,
}

impl WirePlant {
    /// Where the emulator writes its report in the run directory.
    pub(super) fn report_path(run_dir: &Path) -> PathBuf {
        run_dir.join(format!("{EMULATOR}.json"))
    }

    /// Spawns `incline emulate` (this executable) with the run's config, its ready
    /// file and report in `run_dir`, dying with the launcher.
    pub(super) fn spawn(
        &self,
        sup: &mut Supervisor,
        run_dir: &Path,
        config_path: &Path,
    ) -> anyhow::Result<()> {
        let exe = std::env::current_exe().context("locating the incline binary")?;
        let ready = run_dir.join(format!("{EMULATOR}.ready"));
        let report = Self::report_path(run_dir);
        let args: Vec<String> = vec![
            "emulate".into(),
            "--config".into(),
            config_path.display().to_string(),
            "--scenario".into(),
            self.scenario.name().into(),
            "--report".into(),
            report.display().to_string(),
            "--ready-file".into(),
            ready.display().to_string(),
            "--parent-pid".into(),
            std::process::id().to_string(),
        ];
        let pid = sup.spawn_ready_file_node(EMULATOR, &exe, &args, ready, report)?;
        println!(
            "incline up: plant wire: emulator pid {pid} ({} vehicle), waiting for its servers",
            self.scenario.name()
        );
        Ok(())
    }
}

/// What the up report takes from the emulator's (`EmulateReport`).
#[derive(Clone, Debug, Deserialize)]
pub struct EmulatorReport {
    pub ended: String,
    pub released_after_s: Option<f64>,
    pub companion_stopped_at_s: Option<f64>,
    pub outcome: Outcome,
    #[serde(default)]
    pub natnet: serde_json::Value,
    #[serde(default)]
    pub counters: BTreeMap<String, u64>,
}

impl EmulatorReport {
    pub(super) fn read(path: &Path) -> Option<EmulatorReport> {
        serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
    }
}

/// `up --plant wire`'s report section `wire`.
#[derive(Clone, Debug, Serialize)]
pub struct WireFacts {
    /// Fly's own success: the goal phase reached without an abort, no unrecovered
    /// failure (from the controller's phases; fly has no truth).
    pub fly_success: bool,
    /// The emulator's verdict from the true plant (landed; lifted off: the tethered
    /// hover after it is the controller's phase, in `fly_success`); `false` without
    /// its report.
    pub plant_verdict: bool,
    /// The emulator's report was read.
    pub emulator_report: bool,
    /// How the emulator ended (`interrupted`: stopped by the launcher, as always).
    pub emulator_ended: Option<String>,
    /// The emulator's start → its stand-in armed in OFFBOARD (the plant released), s.
    pub released_after_s: Option<f64>,
    /// Mission time of the companion's last setpoint when the stand-in's
    /// offboard-loss failsafe engaged (the end of the flight judged), s.
    pub companion_stopped_at_s: Option<f64>,
    /// The controller's phases as fly watched them (`phases` are the emulator's).
    pub controller_phases: Vec<PhaseSpan>,
    /// The NatNet server's counters.
    pub natnet: serde_json::Value,
}

/// Fly's report with the emulator's truth (see the module doc).
fn merge(r: &mut UpReport, emulator: Option<EmulatorReport>, scenario: Scenario) {
    r.plant = Plant::Wire.name();
    let fly_success = r.success;
    let controller_phases = std::mem::take(&mut r.phases);
    let Some(e) = emulator else {
        r.failures.push(Failure {
            process: EMULATOR.into(),
            at_s: r.sim_time_s,
            what: "the emulator wrote no report (no truth for the run)".into(),
            detected_after_ms: 0.0,
            recovered_after_ms: None,
        });
        r.success = false;
        r.wire = Some(WireFacts {
            fly_success,
            plant_verdict: false,
            emulator_report: false,
            emulator_ended: None,
            released_after_s: None,
            companion_stopped_at_s: None,
            controller_phases,
            natnet: serde_json::Value::Null,
        });
        return;
    };
    let o = e.outcome;
    // The tethered hover is the controller's phase: fly's success holds it.
    let plant_verdict = plant_reached_goal(scenario, &o, false);
    r.landed = o.landed;
    r.touchdown = o.touchdown;
    r.after_motors_off = o.after_motors_off;
    r.takeoff = o.takeoff;
    r.min_tension_n = o.min_tension_n;
    r.max_rotor_speed_radps = o.max_rotor_speed_radps;
    r.phases = o.phases;
    r.sim_time_s = o.sim_time_s;
    r.counters.insert(EMULATOR.into(), e.counters);
    r.success = fly_success && plant_verdict;
    r.wire = Some(WireFacts {
        fly_success,
        plant_verdict,
        emulator_report: true,
        emulator_ended: Some(e.ended),
        released_after_s: e.released_after_s,
        companion_stopped_at_s: e.companion_stopped_at_s,
        controller_phases,
        natnet: e.natnet,
    });
}

/// Runs `incline up --plant wire`: prints the outcome and the timing table, writes
/// the report; exit 2 for an option wire has no meaning for or a taken address.
pub fn main(cfg: &Config, opts: &UpOptions) -> anyhow::Result<ExitCode> {
    if let Some(why) = conflict(cfg, opts) {
        eprintln!("incline up: --plant wire: {why}; use --plant shm for it");
        return Ok(ExitCode::from(2));
    }
    if let Err(e) = check_addresses(cfg) {
        eprintln!("incline up: {e}");
        return Ok(ExitCode::from(2));
    }
    let fly_opts = FlyOptions {
        mission: Some(opts.scenario),
        report: None,
        duration_s: opts.duration_s,
        hlog_dir: opts.hlog_dir.clone(),
        record: opts.record.clone(),
        restart: opts.restart.clone(),
        prearm_timeout_s: PREARM_TIMEOUT_S,
        controller_trigger: opts.controller_trigger,
        live: opts.live.clone(),
    };
    let plant = WirePlant {
        scenario: opts.scenario,
    };
    let (mut report, emulator) = super::fly::run_with(cfg, &fly_opts, RUN_TAG, Some(&plant))?;
    merge(&mut report, emulator, opts.scenario);
    print_report(&report, "incline up");
    if let Some(w) = &report.wire {
        println!(
            "  plant wire: fly {}, emulator's verdict {} (emulator {})",
            if w.fly_success { "succeeded" } else { "failed" },
            if w.plant_verdict {
                "reached the goal"
            } else {
                "goal NOT reached"
            },
            w.emulator_ended.as_deref().unwrap_or("wrote no report")
        );
    }
    if let Some(p) = &opts.report {
        std::fs::write(p, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("writing report {}", p.display()))?;
    }
    Ok(match report.ended {
        "interrupted" => ExitCode::from(130),
        _ if report.success => ExitCode::SUCCESS,
        _ => ExitCode::from(1),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instance_moves_the_emulators_ports_and_the_stack_follows() {
        let mut c = Config::default();
        let changes = move_to_free_ports(&mut c).unwrap();
        assert_eq!(changes.len(), 4, "{changes:?}");
        assert_ne!(
            c.emulate.autopilot_url,
            Config::default().emulate.autopilot_url
        );
        assert_eq!(
            c.emulate.autopilot_url.strip_prefix("udpin:"),
            c.bridge.autopilot_url.strip_prefix("udpout:")
        );
        assert_ne!(c.emulate.mocap_url, Config::default().emulate.mocap_url);
        assert_eq!(c.mocap.source, c.emulate.mocap_url);
        c.validate().unwrap();
        check_addresses(&c).unwrap();
    }

    #[test]
    fn options_without_meaning_on_the_wire_are_named() {
        let cfg = Config::default();
        let opts = UpOptions {
            scenario: Scenario::Landing,
            report: None,
            duration_s: None,
            hlog_dir: None,
            record: None,
            motor_path: Some(MotorPath::Mavlink),
            restart: None,
            live: None,
            autopilot: None,
            controller_trigger: None,
            plant: Plant::Wire,
        };
        assert_eq!(conflict(&cfg, &opts), None);
        let shm = UpOptions {
            motor_path: Some(MotorPath::Shm),
            ..opts.clone()
        };
        assert!(conflict(&cfg, &shm)
            .unwrap()
            .starts_with("--motor-path shm"));
        let dds = UpOptions {
            autopilot: Some(AutopilotProtocol::Px4Dds),
            ..opts
        };
        assert!(conflict(&cfg, &dds)
            .unwrap()
            .starts_with("--autopilot px4-dds"));
    }

    #[test]
    fn a_wire_report_takes_the_emulators_truth_and_both_verdicts() {
        // Fly succeeded, the emulator saw no landing: the run failed.
        let mut r = empty_report();
        r.success = true;
        let e = EmulatorReport {
            ended: "interrupted".into(),
            released_after_s: Some(1.0),
            companion_stopped_at_s: None,
            outcome: Outcome::default(),
            natnet: serde_json::Value::Null,
            counters: BTreeMap::new(),
        };
        merge(&mut r, Some(e.clone()), Scenario::Landing);
        assert_eq!(r.plant, "wire");
        assert!(!r.success);
        let w = r.wire.as_ref().unwrap();
        assert!(w.fly_success && !w.plant_verdict);
        // Landed by the truth, fly succeeded: success.
        let mut r = empty_report();
        r.success = true;
        let landed = EmulatorReport {
            outcome: Outcome {
                landed: true,
                ..Outcome::default()
            },
            ..e
        };
        merge(&mut r, Some(landed), Scenario::Landing);
        assert!(r.success && r.landed);
        // No emulator report: failed, and said.
        let mut r = empty_report();
        r.success = true;
        merge(&mut r, None, Scenario::Landing);
        assert!(!r.success);
        assert!(r.failures.iter().any(|f| f.process == EMULATOR));
    }

    /// A report with no process summary (what fly's path starts from).
    fn empty_report() -> UpReport {
        use super::super::report::{build_report, Baseline, RunFacts};
        let cfg = Config::default();
        let opts = UpOptions {
            scenario: Scenario::Landing,
            report: None,
            duration_s: None,
            hlog_dir: None,
            record: None,
            motor_path: Some(MotorPath::Mavlink),
            restart: None,
            live: None,
            autopilot: None,
            controller_trigger: None,
            plant: Plant::Wire,
        };
        let facts = RunFacts {
            end: super::super::supervisor::End::Finished,
            prefix: "t".into(),
            motor_path: MotorPath::Mavlink,
            controller_trigger: Default::default(),
            autopilot: None,
            armed_after_s: None,
            control_period_s: cfg.sim.control_period_s,
            restarts: BTreeMap::new(),
            bridge_rt: None,
            bridge_events: Vec::new(),
        };
        let base = Baseline {
            wakeup_lateness_us: Default::default(),
            period_us: 2000.0,
            duration_s: 0.0,
            rt: Default::default(),
        };
        build_report(
            &opts,
            facts,
            BTreeMap::new(),
            None,
            base,
            crate::report::Analysis::from(&cfg.analysis().unwrap()),
            Vec::new(),
            Vec::new(),
            std::time::Instant::now(),
        )
    }
}
