//! `incline`: analyze a landing, simulate it, or run the real-time stack (docs/design.md §6).

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use incline::closed_loop;
use incline::config::{Config, ConfigError};
use incline::live::{Channels, LiveSink};
use incline::recording::{scene_geometry, Recorder, SimRecorder};
use incline::report::{Analysis, Report};
use incline_controller::Scenario;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "incline",
    version,
    about = "Tethered landing and takeoff on slopes by inclined hovering"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Clone)]
struct ConfigArgs {
    /// TOML configuration file.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override a key: --set slope.tilt_deg=45 (TOML value; repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

/// Where a run's results go and when it stops (`up`, `fly`, `emulate`).
#[derive(Args, Clone)]
struct OutputArgs {
    /// Write the JSON report here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Stop after this many seconds of mission time (emulate: from the plant's
    /// release, armed in OFFBOARD).
    #[arg(long)]
    duration: Option<f64>,
}

/// What the launchers of the real-time processes (`up`, `fly`) share.
#[derive(Args, Clone)]
struct RunArgs {
    #[command(flatten)]
    out: OutputArgs,
    /// Write HdrHistogram interval logs (one per process) into this directory.
    #[arg(long)]
    hlog_dir: Option<PathBuf>,
    /// Record every shared-memory topic of the run into this MCAP file.
    #[arg(long)]
    record: Option<PathBuf>,
    /// Processes restarted when they die: estimator, controller, bridge (comma-separated)
    /// or none [default: $INCLINE_UP_RESTART or estimator,controller]; a restarted bridge
    /// resumes only if the autopilot is still armed in OFFBOARD.
    #[arg(long, value_parser = incline::launch::parse_restart_list)]
    restart: Option<incline::launch::RestartList>,
    /// What runs the controller's steps: each fresh estimate (with the control
    /// period as its deadline) or a 500 Hz timer.
    #[arg(long, value_enum, default_value = "estimate")]
    controller_trigger: incline::nodes::ControllerTrigger,
}

#[derive(Subcommand)]
enum Command {
    /// Landing conditions (docs/design.md §3) for the configured vehicle, slope and tether.
    Analyze {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// The whole stack in one process on a simulated clock (deterministic).
    Sim {
        #[command(flatten)]
        cfg: ConfigArgs,
        #[arg(long, value_parser = incline::scenario::parser(), default_value = "landing")]
        scenario: Scenario,
        /// Write the JSON report here.
        #[arg(long)]
        report: Option<PathBuf>,
        /// Record every topic into this MCAP file (opens in Foxglove; `incline plot` draws it).
        #[arg(long, value_name = "FILE.mcap")]
        record: Option<PathBuf>,
        #[command(flatten)]
        live: incline::live::LiveArgs,
    },
    /// Draw the paper's Fig. 3 panels (and a timing panel) from an MCAP recording.
    Plot {
        /// The recording (`incline sim --record`).
        input: PathBuf,
        /// The PNG to write.
        #[arg(short, long, value_name = "FILE.png")]
        output: PathBuf,
        /// Start of the plotted window, s on the recording's clock (sim: the report's time).
        #[arg(long, value_name = "T0")]
        from_s: Option<f64>,
        /// End of the plotted window, s on the recording's clock.
        #[arg(long, value_name = "T1")]
        to_s: Option<f64>,
    },
    /// Landings with model errors drawn per run: success table and touchdown errors.
    Montecarlo {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Runs per error level.
        #[arg(short = 'n', long, default_value_t = 100)]
        runs: usize,
        /// Error levels (1 = mass ±20%, inertia ±30%, tilt ±3°, anchor ±2 cm, 1 cm cable offset).
        #[arg(long, value_delimiter = ',', default_value = "1")]
        levels: Vec<f64>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Worker threads (default: all cores).
        #[arg(long)]
        jobs: Option<usize>,
        #[arg(long, value_parser = incline::scenario::parser(), default_value = "landing")]
        scenario: Scenario,
        /// Success bounds as a multiple of the nominal landing bounds.
        #[arg(long, default_value_t = 2.0)]
        bounds_factor: f64,
        /// Write the JSON report (every run) here.
        #[arg(long)]
        report: Option<PathBuf>,
        /// Draw only this model error (the others zero; the same draws as without it).
        #[arg(long, value_parser = incline::tools::montecarlo::ERROR_KINDS)]
        only: Option<String>,
    },
    /// The real-time stack on one machine: `emulate` + `fly` over the wire protocols
    /// (default), or `--plant shm`: the sim hands the estimator IMU and mocap over
    /// shared memory (the latency floor).
    Up {
        #[command(flatten)]
        cfg: ConfigArgs,
        #[arg(long, value_parser = incline::scenario::parser(), default_value = "landing")]
        scenario: Scenario,
        #[command(flatten)]
        run: RunArgs,
        /// The plant: shm (incline-sim hands the estimator IMU and mocap over shared
        /// memory, the latency floor) or wire (an `incline emulate` child, the stack
        /// as `incline fly` runs it: HIGHRES_IMU from the autopilot stand-in, NatNet
        /// poses, no shared memory with the plant; the default).
        #[arg(long, value_enum, default_value = "wire")]
        plant: incline::launch::Plant,
        /// Motor commands to the plant over MAVLink (bridge + autopilot stand-in) or
        /// straight over shared memory [default: $INCLINE_UP_MOTOR_PATH or mavlink].
        #[arg(long, value_enum)]
        motor_path: Option<incline::nodes::MotorPath>,
        /// Run beside other `incline up`s: the autopilot stand-in's UDP port
        /// (sim.autopilot_url, bridge.autopilot_url) moves to a free port.
        #[arg(long, value_name = "NAME")]
        instance: Option<String>,
        #[command(flatten)]
        live: incline::live::LiveArgs,
        /// The bridge's protocol on the MAVLink motor path: px4-mavlink (PX4 ≤ 1.13)
        /// or px4-dds (uXRCE-DDS, PX4 ≥ 1.15) [default: the config's bridge.autopilot].
        #[arg(long, value_parser = incline::launch::parse_autopilot)]
        autopilot: Option<incline_bridge::link::AutopilotProtocol>,
    },
    /// The plant as hardware: the PX4 1.13 stand-in on emulate.autopilot_url and a
    /// NatNet server on emulate.mocap_url; no shared memory with the stack.
    Emulate {
        #[command(flatten)]
        cfg: ConfigArgs,
        #[arg(long, value_parser = incline::scenario::parser(), default_value = "landing")]
        scenario: Scenario,
        /// The report is the referee's outcome from the true plant.
        #[command(flatten)]
        out: OutputArgs,
        /// Stop once the scenario's end condition is reached.
        #[arg(long)]
        exit_when_done: bool,
        /// Log every NatNet frame sent (JSON lines).
        #[arg(long, value_name = "FILE.jsonl")]
        frames_log: Option<PathBuf>,
        /// Create this file once both servers are bound (for a launcher).
        #[arg(long, hide = true)]
        ready_file: Option<PathBuf>,
        /// The launcher's pid: stop when it dies.
        #[arg(long, hide = true)]
        parent_pid: Option<u32>,
    },
    /// The stack beside a vehicle: mocap client, estimator, controller and bridge
    /// processes, no sim (the autopilot's IMU, the mocap's poses).
    Fly {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// The scripted mission; without it an interactive session reads `land`,
        /// `takeoff`, `abort`, `quit` (and `reset`, `kill`) on stdin and prints the
        /// status once a second.
        #[arg(long, value_parser = incline::scenario::parser())]
        mission: Option<Scenario>,
        #[command(flatten)]
        run: RunArgs,
        /// Refuse to arm (exit 1, naming the check) when the pre-arm checks have not
        /// all passed this many seconds after every process was ready.
        #[arg(long, default_value_t = incline::launch::fly::PREARM_TIMEOUT_S)]
        prearm_timeout: f64,
        #[command(flatten)]
        live: incline::live::LiveArgs,
    },
    /// Timing benchmark: the real-time stack in a tethered hover, against the timer baseline.
    Bench {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Mission time of the stack, s.
        #[arg(long, default_value_t = incline::tools::bench::DEFAULT_DURATION_S)]
        duration: f64,
        /// CPU load on every core (busy threads at normal priority) for the whole run.
        #[arg(long)]
        load: bool,
        /// Write the JSON report here.
        #[arg(long)]
        report: Option<PathBuf>,
        /// Write HdrHistogram interval logs (one per process) into this directory.
        #[arg(long)]
        hlog_dir: Option<PathBuf>,
        /// What runs the controller's steps [default: each estimate].
        #[arg(long, value_enum)]
        controller_trigger: Option<incline::nodes::ControllerTrigger>,
    },
}

fn load(args: &ConfigArgs) -> Result<Config, ConfigError> {
    Config::load(args.config.as_deref(), &args.sets)
}

/// The offline commands (`analyze`, `sim` without `--live`, `plot`, `montecarlo`) end quietly when
/// their output pipe closes (`| head`), as Unix tools do, instead of panicking in
/// `println!`. The launchers keep ignoring SIGPIPE as Rust sets it: a closed
/// stdout must never kill `up` or `fly` before they have stopped their processes.
fn end_quietly_on_closed_pipe() {
    // SAFETY: restores the default disposition of one signal before any thread
    // exists; no handler runs Rust code.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let offline = match &cli.command {
        Command::Analyze { .. } | Command::Plot { .. } | Command::Montecarlo { .. } => true,
        // The live view serves sockets: left as Rust sets it.
        Command::Sim { live, .. } => live.live.is_none(),
        _ => false,
    };
    if offline {
        end_quietly_on_closed_pipe();
    }
    let result = match cli.command {
        Command::Analyze { cfg, json } => load(&cfg).map(|c| cmd_analyze(&c, json)),
        Command::Sim {
            cfg,
            scenario,
            report,
            record,
            live,
        } => load(&cfg).map(|c| cmd_sim(&c, scenario, report, record, live.live)),
        Command::Plot {
            input,
            output,
            from_s,
            to_s,
        } => Ok(cmd_plot(&input, &output, from_s, to_s)),
        Command::Montecarlo {
            cfg,
            runs,
            levels,
            seed,
            jobs,
            scenario,
            bounds_factor,
            report,
            only,
        } => load(&cfg).map(|c| {
            let bounds = incline::tools::montecarlo::ErrorBounds::default();
            let opts = incline::tools::montecarlo::McOptions {
                runs_per_level: runs,
                levels,
                seed,
                jobs: jobs
                    .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
                scenario,
                bounds: match only.as_deref() {
                    Some(kind) => bounds.only(kind).unwrap_or(bounds),
                    None => bounds,
                },
                success: incline::tools::montecarlo::SuccessBounds::nominal_times(bounds_factor),
            };
            cmd_montecarlo(&c, &opts, report)
        }),
        Command::Up {
            cfg,
            scenario,
            run,
            motor_path,
            instance,
            live,
            autopilot,
            plant,
        } => load(&cfg).map(|mut c| {
            if let Some(name) = &instance {
                let moved = match plant {
                    incline::launch::Plant::Shm => incline::launch::move_to_free_ports(&mut c),
                    incline::launch::Plant::Wire => {
                        incline::launch::wire::move_to_free_ports(&mut c)
                    }
                };
                match moved {
                    Ok(changes) => {
                        println!("incline up: instance {name}: {}", changes.join(", "))
                    }
                    Err(e) => {
                        eprintln!("incline up: instance {name}: {e:#}");
                        return Ok(ExitCode::from(2));
                    }
                }
            }
            let opts = incline::launch::UpOptions {
                scenario,
                report: run.out.report,
                duration_s: run.out.duration,
                hlog_dir: run.hlog_dir,
                record: run.record,
                motor_path,
                restart: run.restart,
                live: live.live,
                autopilot,
                controller_trigger: Some(run.controller_trigger),
                plant,
            };
            incline::launch::main(&c, &opts)
        }),
        Command::Emulate {
            cfg,
            scenario,
            out,
            exit_when_done,
            frames_log,
            ready_file,
            parent_pid,
        } => load(&cfg).map(|c| {
            let opts = incline::nodes::emulate::EmulateOptions {
                scenario,
                report: out.report,
                duration_s: out.duration,
                exit_when_done,
                frames_log,
                ready_file,
                parent_pid,
            };
            incline::nodes::emulate::main(&c, &opts)
        }),
        Command::Fly {
            cfg,
            mission,
            run,
            prearm_timeout,
            live,
        } => load(&cfg).map(|c| {
            let opts = incline::launch::fly::FlyOptions {
                mission,
                report: run.out.report,
                duration_s: run.out.duration,
                hlog_dir: run.hlog_dir,
                record: run.record,
                restart: run.restart,
                prearm_timeout_s: prearm_timeout,
                controller_trigger: Some(run.controller_trigger),
                live: live.live,
            };
            incline::launch::fly::main(&c, &opts)
        }),
        Command::Bench {
            cfg,
            duration,
            load: with_load,
            report,
            hlog_dir,
            controller_trigger,
        } => load(&cfg).map(|c| {
            let opts = incline::tools::bench::BenchOptions {
                duration_s: duration,
                load: with_load,
                report,
                hlog_dir,
                controller_trigger,
            };
            incline::tools::bench::main(&c, &opts)
        }),
    };
    match result {
        Err(e) => {
            eprintln!("incline: config error: {e}");
            ExitCode::from(2)
        }
        Ok(Err(e)) => {
            eprintln!("incline: {e:#}");
            ExitCode::from(1)
        }
        Ok(Ok(code)) => code,
    }
}

fn cmd_analyze(cfg: &Config, json: bool) -> anyhow::Result<ExitCode> {
    let a = cfg.analysis()?;
    let r = Analysis::from(&a);
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(ExitCode::SUCCESS);
    }
    let v3 = |v: [f64; 3]| format!("[{:.4}, {:.4}, {:.4}]", v[0], v[1], v[2]);
    println!("inclined-hovering landing (Tognon et al. 2016, Sec. III-IV)");
    println!(
        "  slope {:.1}° (azimuth {:.1}°, μ = {}), tether l = {} m, h_R = {} m, h_A = {} m, m = {} kg",
        cfg.slope.tilt_deg,
        cfg.slope.azimuth_deg,
        cfg.slope.friction,
        cfg.tether.length_m,
        cfg.vehicle.lander_height_m,
        cfg.tether.anchor_height_m,
        cfg.vehicle.mass_kg
    );
    println!(
        "  φ*  = {:8.3}°   δ* = {:.3}°   ϑ_A* = {:.3}°",
        r.phi_deg, r.delta_deg, r.theta_a_deg
    );
    println!("  landing point p*_L = {} m", v3(r.landing_point_m));
    println!("  anchor        p_A  = {} m", v3(r.anchor_m));
    println!(
        "  inclined hover: tension {:.3} N, thrust {:.3} N",
        r.tension_n, r.thrust_n
    );
    println!(
        "  Cond.5: touchdown thrust must stay below {:.3} N ({})",
        r.max_touchdown_thrust_n,
        if r.tether_holds_after_touchdown {
            "tether holds the vehicle"
        } else {
            "no tension: friction must"
        }
    );
    println!(
        "  free flight: {}",
        if r.free_flight_feasible {
            "could land here (tan t <= μ)".to_string()
        } else {
            format!(
                "cannot land here: tan {:.1}° = {:.3} > μ = {}",
                cfg.slope.tilt_deg,
                cfg.slope.tilt_deg.to_radians().tan(),
                cfg.slope.friction
            )
        }
    );
    println!("  tethered: can land here");
    Ok(ExitCode::SUCCESS)
}

fn print_report(r: &Report) {
    println!(
        "incline sim: {} {} (seed {}), {:.2} s simulated in {:.3} s wall ({:.0}x real time)",
        r.scenario,
        if r.success { "SUCCEEDED" } else { "FAILED" },
        r.seed,
        r.sim_time_s,
        r.wall_time_s,
        r.realtime_factor
    );
    incline::report::print_outcome(
        &r.phases,
        r.touchdown.as_ref(),
        r.after_motors_off.as_ref(),
        r.takeoff.as_ref(),
    );
    println!(
        "  min tension (tethered flight) {:.3} N, max rotor speed {:.1} rad/s, state from {}",
        r.min_tension_n, r.max_rotor_speed_radps, r.estimator.source
    );
    if let Some(g) = &r.geometry {
        println!(
            "  geometry survey ({} points): anchor off by {:.2} mm (believed {:.2} mm), tilt {:.2}° (believed {:.2}°, true {:.2}°)",
            g.points,
            g.anchor_error_m * 1e3,
            g.prior_anchor_error_m * 1e3,
            g.tilt_deg,
            g.prior_tilt_deg,
            g.true_tilt_deg
        );
    }
    if let Some(s) = &r.swing {
        let mm = |a: Option<f64>| a.map_or("-".to_string(), |a| format!("{:.2} mm", a * 1e3));
        println!(
            "  swing on the feet: {} (first fit), {} pulse(s), {} left at the cut",
            mm(s.first_amplitude_m),
            s.pulses,
            mm(s.last_amplitude_m)
        );
    }
    if let Some(a) = &r.abort_reason {
        println!("  aborted: {a}");
    }
}

fn cmd_sim(
    cfg: &Config,
    scenario: Scenario,
    report_path: Option<PathBuf>,
    record_path: Option<PathBuf>,
    live_addr: Option<String>,
) -> anyhow::Result<ExitCode> {
    let live = live_addr
        .as_deref()
        .map(|a| incline::live::start("incline sim", a))
        .transpose()?;
    let r = if record_path.is_none() && live.is_none() {
        closed_loop::run(cfg, scenario, |_| {})?
    } else {
        let file = match &record_path {
            Some(p) => Some(Recorder::create(p)?.with_scene(scene_geometry(cfg)?)?),
            None => None,
        };
        let sink = match &live {
            Some(l) => Some(LiveSink::new(l.clone(), cfg, Channels::Sim, None)?),
            None => None,
        };
        let mut rec = SimRecorder::new((file, sink), cfg)?;
        if live.is_some() {
            rec = rec.real_time();
        }
        let r = closed_loop::run(cfg, scenario, |s| rec.observe(s))?;
        rec.finish().with_context(|| match &record_path {
            Some(p) => format!("writing recording {}", p.display()),
            None => "live view".to_string(),
        })?;
        r
    };
    if let (Some(l), Some(addr)) = (live, &live_addr) {
        println!(
            "incline sim: live view {}",
            incline::live::stop(l, addr).summary_line()
        );
    }
    print_report(&r);
    if let Some(p) = report_path {
        std::fs::write(&p, serde_json::to_string_pretty(&r)? + "\n")
            .with_context(|| format!("writing report {}", p.display()))?;
    }
    Ok(if r.success {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

fn cmd_plot(
    input: &std::path::Path,
    output: &std::path::Path,
    from_s: Option<f64>,
    to_s: Option<f64>,
) -> anyhow::Result<ExitCode> {
    let opts = incline::tools::plot::PlotOptions {
        from_s,
        to_s,
        ..Default::default()
    };
    let summary = incline::tools::plot::plot_file(input, output, &opts)
        .with_context(|| format!("plotting {}", input.display()))?;
    println!(
        "incline plot: {} -> {} ({summary})",
        input.display(),
        output.display()
    );
    Ok(ExitCode::SUCCESS)
}

fn cmd_montecarlo(
    cfg: &Config,
    opts: &incline::tools::montecarlo::McOptions,
    report_path: Option<PathBuf>,
) -> anyhow::Result<ExitCode> {
    let total = (opts.runs_per_level * opts.levels.len()) as u64;
    let bar = indicatif::ProgressBar::new(total);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} runs  {elapsed} (eta {eta})")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let r = incline::tools::montecarlo::campaign(cfg, opts, &|| bar.inc(1));
    bar.finish_and_clear();
    print!("{}", incline::tools::montecarlo::table(&r));
    println!(
        "{} runs in {:.1} s wall on {} threads",
        r.runs.len(),
        r.wall_time_s,
        opts.jobs
    );
    if let Some(p) = report_path {
        std::fs::write(&p, serde_json::to_string_pretty(&r)? + "\n")
            .with_context(|| format!("writing report {}", p.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}
