//! The configuration file (TOML) with `--set key=value` overrides (docs/design.md §6):
//! - every section is a typed parameter struct with `deny_unknown_fields`;
//! - after deserializing, each section's `validate()` checks ranges;
//! - every error names its dotted key (one `ParamError`); the binaries exit 2.

use incline_controller::{ControllerParams, LandingParams};
use incline_estimator::EstimatorParams;
use incline_runtime::model::{ParamError, SlopeParams, TetherParams, VehicleParams};
use incline_sim::sensors::SensorParams;
use incline_sim::PhysicsParams;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Where the controller's state comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StateSource {
    /// The plant's true state (no estimator in the loop).
    Truth,
    /// The state estimator fed by the simulated mocap and IMU.
    Estimator,
}

/// `[sim]`: the simulated plant and its sensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimSection {
    /// Seed of every random draw of a run (sensor noise, biases, dropouts).
    pub seed: u64,
    /// Controller period, s (500 Hz: 0.002).
    pub control_period_s: f64,
    /// Simulated seconds the vehicle is watched after the motors are cut, s.
    pub observe_after_motors_off_s: f64,
    /// Simulated seconds of tethered hover after a takeoff, s.
    pub hover_after_takeoff_s: f64,
    /// What the controller acts on.
    pub state_source: StateSource,
    /// Sensors and estimator run this long on the vehicle held still before the
    /// controller starts (the estimator converges, biases settle), s (0..=30).
    pub estimator_warmup_s: f64,
    /// Full scenario: the hook catches the anchor cable within this distance, m.
    pub hook_capture_radius_m: f64,
    /// Where the autopilot stand-in listens (mavlink address syntax).
    pub autopilot_url: String,
    /// The PX4 ≥ 1.15 stand-in behind uXRCE-DDS (`bridge.autopilot = "px4-dds"`);
    /// `domain_id`, `px4_release`, `namespace`, `loopback_only` and `thrust` must
    /// equal `bridge.dds`'s; `dds_clock_offset_ns` is set by the process
    /// (CLOCK_REALTIME − CLOCK_MONOTONIC: `UXRCE_DDS_SYNCT = 1`, Agent on this host).
    pub autopilot_dds: incline_bridge::dds::standin::DdsStandInParams,
    /// A pilot's RC mode switch to POSCTL on the MAVLink stand-in at this mission
    /// time, s (unset: none). For the takeover tests: PX4 leaves OFFBOARD and the
    /// bridge must let go.
    pub pilot_takeover_at_s: Option<f64>,
    pub physics: PhysicsParams,
    pub sensors: SensorParams,
    /// The flight battery of the autopilot stand-ins (MAVLink, DDS, emulator): the
    /// speed at a throttle scales with its loaded voltage (`enabled = false`: an
    /// ideal supply). `rotor_torque_coeff` is taken from `vehicle`; `map_voltage_v`
    /// should equal `bridge.battery_compensation.map_voltage_v`.
    pub battery: incline_sim::battery::BatteryParams,
}

impl Default for SimSection {
    fn default() -> Self {
        Self {
            seed: 1,
            control_period_s: 0.002,
            observe_after_motors_off_s: 3.0,
            hover_after_takeoff_s: 2.0,
            state_source: StateSource::Estimator,
            estimator_warmup_s: 1.0,
            hook_capture_radius_m: 0.03,
            autopilot_url: "udpin:127.0.0.1:14580".into(),
            autopilot_dds: Default::default(),
            pilot_takeover_at_s: None,
            physics: PhysicsParams::default(),
            sensors: SensorParams::default(),
            battery: Default::default(),
        }
    }
}

impl SimSection {
    /// `battery` with the vehicle's rotor torque coefficient.
    pub fn battery_for(&self, vehicle: &VehicleParams) -> incline_sim::battery::BatteryParams {
        self.battery.clone().for_vehicle(vehicle)
    }
}

/// `[model_error]`: what the controller (and the estimator) believe differs from
/// the plant by this much. Zero by default; `incline montecarlo` draws them per run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelError {
    /// Believed mass = true mass × this (0.2..=5).
    pub mass_scale: f64,
    /// Believed inertia = true inertia × this (0.2..=5).
    pub inertia_scale: f64,
    /// Believed slope tilt = true tilt + this, degrees (-20..=20).
    pub tilt_offset_deg: f64,
    /// Believed anchor = true anchor + this, world frame, m (each within ±0.5).
    pub anchor_offset_m: [f64; 3],
    /// Unmodelled attachment point of the cable on the body (the plant's truth; the
    /// controller assumes the centre of mass), m (each within ±0.1).
    pub cable_offset_body_m: [f64; 3],
}

impl Default for ModelError {
    fn default() -> Self {
        Self {
            mass_scale: 1.0,
            inertia_scale: 1.0,
            tilt_offset_deg: 0.0,
            anchor_offset_m: [0.0; 3],
            cable_offset_body_m: [0.0; 3],
        }
    }
}

impl ModelError {
    pub fn validate(&self) -> Result<(), ParamError> {
        use incline_runtime::model::check_range;
        check_range("mass_scale", self.mass_scale, 0.2, 5.0)?;
        check_range("inertia_scale", self.inertia_scale, 0.2, 5.0)?;
        check_range("tilt_offset_deg", self.tilt_offset_deg, -20.0, 20.0)?;
        for i in 0..3 {
            check_range(
                &format!("anchor_offset_m[{i}]"),
                self.anchor_offset_m[i],
                -0.5,
                0.5,
            )?;
            check_range(
                &format!("cable_offset_body_m[{i}]"),
                self.cable_offset_body_m[i],
                -0.1,
                0.1,
            )?;
        }
        Ok(())
    }
}

/// The whole configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub vehicle: VehicleParams,
    pub slope: SlopeParams,
    pub tether: TetherParams,
    pub landing: LandingParams,
    pub controller: ControllerParams,
    pub estimator: EstimatorParams,
    pub model_error: ModelError,
    pub sim: SimSection,
    pub bridge: incline_bridge::link::BridgeParams,
    /// The motion-capture client of `incline fly` (`mocap.source`, frames, gate).
    pub mocap: incline_mocap::MocapConfig,
    /// `incline emulate`: the plant as hardware behind wire protocols.
    pub emulate: EmulateSection,
}

/// `[emulate]`: where `incline emulate` serves the vehicle's autopilot and the mocap
/// system (docs/design.md §5). The defaults meet `incline fly`'s on localhost.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EmulateSection {
    /// Where the PX4 1.13 stand-in listens (mavlink address syntax: `udpin:HOST:PORT`,
    /// or `serial:/dev/ttyX:BAUD`: a serial port, or the slave of a pseudo-terminal
    /// pair such as `serial:/dev/pts/N:921600`, the other end being fly's port).
    pub autopilot_url: String,
    /// The mocap server: `natnet://HOST:PORT` (PORT: the NatNet command port).
    pub mocap_url: String,
    /// The NatNet server's stream (version, data port, multicast); `command_port` is
    /// `mocap_url`'s port, frames follow `sim.sensors` (so `rate_hz` must equal
    /// `sim.sensors.mocap_rate_hz`).
    pub natnet: incline_mocap::ServerConfig,
    /// Windows without any mocap frame, each `[start_s, duration_s]` after the plant
    /// is released (the vehicle armed in OFFBOARD), s.
    pub mocap_dropouts_s: Vec<[f64; 2]>,
}

impl Default for EmulateSection {
    fn default() -> Self {
        Self {
            autopilot_url: "udpin:127.0.0.1:14580".into(),
            mocap_url: "natnet://127.0.0.1:1510".into(),
            natnet: incline_mocap::ServerConfig::default(),
            mocap_dropouts_s: Vec::new(),
        }
    }
}

impl EmulateSection {
    /// `mocap_url` as a NatNet source (host, command port); the error names the key.
    pub fn mocap_source(&self) -> Result<incline_mocap::Source, ParamError> {
        let s = incline_mocap::Source::parse(&self.mocap_url)
            .map_err(|r| ParamError::new("emulate.mocap_url", r))?;
        if s.protocol != incline_mocap::Protocol::NatNet {
            return Err(ParamError::new(
                "emulate.mocap_url",
                "the emulator serves natnet:// only",
            ));
        }
        Ok(s)
    }

    fn validate(&self, sensors_rate_hz: f64) -> Result<(), ParamError> {
        if self.autopilot_url.split_once(':').is_none() {
            return Err(ParamError::new(
                "emulate.autopilot_url",
                "expected <protocol>:<address>",
            ));
        }
        self.mocap_source()?;
        self.natnet
            .validate()
            .map_err(|e| e.within("emulate.natnet"))?;
        if (self.natnet.rate_hz - sensors_rate_hz).abs() > 1e-9 {
            return Err(ParamError::new(
                "emulate.natnet.rate_hz",
                format!(
                    "{} must equal sim.sensors.mocap_rate_hz ({sensors_rate_hz}): frames are the sensor model's",
                    self.natnet.rate_hz
                ),
            ));
        }
        for (i, w) in self.mocap_dropouts_s.iter().enumerate() {
            if !(w[0].is_finite() && w[1].is_finite() && w[0] >= 0.0 && w[1] >= 0.0) {
                return Err(ParamError::new(
                    format!("emulate.mocap_dropouts_s[{i}]"),
                    "start and duration must be finite and >= 0",
                ));
            }
        }
        Ok(())
    }
}

/// A configuration problem; always names the key (or the file).
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {reason}")]
    File { path: String, reason: String },
    #[error("config file {path} is not valid TOML: {reason}")]
    Syntax { path: String, reason: String },
    #[error("--set {arg}: expected key=value")]
    SetSyntax { arg: String },
    #[error(transparent)]
    Key(#[from] ParamError),
}

/// Parses the value of `--set k=v`: a TOML value, or else a bare string.
fn parse_value(raw: &str) -> toml::Value {
    let doc = format!("v = {raw}");
    match doc.parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(raw.into())),
        Err(_) => toml::Value::String(raw.into()),
    }
}

/// Inserts `value` at the dotted `key` of `table`, creating sections as needed.
fn insert_dotted(
    table: &mut toml::Table,
    key: &str,
    value: toml::Value,
) -> Result<(), ConfigError> {
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(ConfigError::Key(ParamError::new(key, "empty key segment")));
    }
    let mut cur = table;
    for (i, part) in parts[..parts.len() - 1].iter().enumerate() {
        let entry = cur
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = match entry {
            toml::Value::Table(t) => t,
            _ => {
                return Err(ConfigError::Key(ParamError::new(
                    parts[..=i].join("."),
                    "is a value, not a section",
                )))
            }
        };
    }
    cur.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

impl Config {
    /// The landing analysis (docs/design.md §3) of the configured vehicle, slope, tether and
    /// landing point: the true geometry a run is flown in and judged against.
    pub fn analysis(
        &self,
    ) -> Result<
        incline_controller::analysis::LandingAnalysis,
        incline_controller::analysis::AnalysisError,
    > {
        incline_controller::analysis::analyze(
            &self.vehicle,
            &self.slope,
            &self.tether,
            nalgebra::Vector3::from(self.landing.point_m),
        )
    }

    /// The mission controller of the configured model, without model errors (runs
    /// build theirs with `world::World`).
    pub fn controller(
        &self,
        scenario: incline_controller::Scenario,
    ) -> Result<incline_controller::Controller, incline_controller::mission::ControllerError> {
        incline_controller::Controller::new(
            &self.vehicle,
            &self.slope,
            &self.tether,
            &self.landing,
            &self.controller,
            scenario,
        )
    }

    /// Loads an optional file and applies `--set` overrides in order, then validates.
    pub fn load(path: Option<&Path>, sets: &[String]) -> Result<Config, ConfigError> {
        let mut table = match path {
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| ConfigError::File {
                    path: p.display().to_string(),
                    reason: e.to_string(),
                })?;
                text.parse::<toml::Table>()
                    .map_err(|e| ConfigError::Syntax {
                        path: p.display().to_string(),
                        reason: e.to_string(),
                    })?
            }
            None => toml::Table::new(),
        };
        for arg in sets {
            let (k, v) = arg
                .split_once('=')
                .ok_or_else(|| ConfigError::SetSyntax { arg: arg.clone() })?;
            insert_dotted(&mut table, k.trim(), parse_value(v.trim()))?;
        }
        Self::from_table(table)
    }

    /// Deserializes and validates a TOML table.
    pub fn from_table(table: toml::Table) -> Result<Config, ConfigError> {
        let value = toml::Value::Table(table);
        let cfg: Config = serde_path_to_error::deserialize(value).map_err(|e| {
            // The path includes the unknown field itself.
            let key = e.path().to_string();
            let inner = e.into_inner().to_string();
            ConfigError::Key(ParamError::new(key, inner.lines().next().unwrap_or("")))
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// `sim.autopilot_dds` in range and, with `bridge.autopilot = "px4-dds"`, on the
    /// same DDS link as `bridge.dds`.
    fn validate_dds(&self) -> Result<(), ParamError> {
        let (s, b) = (&self.sim.autopilot_dds, &self.bridge.dds);
        s.validate("sim.autopilot_dds")
            .map_err(|e| ParamError::new(e.key, e.reason))?;
        if self.bridge.autopilot != incline_bridge::link::AutopilotProtocol::Px4Dds {
            return Ok(());
        }
        let same = |key: &str, bridge_key: &str, equal: bool| {
            if equal {
                Ok(())
            } else {
                Err(ParamError::new(
                    format!("sim.autopilot_dds.{key}"),
                    format!("must equal bridge.dds.{bridge_key} (both ends of the DDS link)"),
                ))
            }
        };
        same("domain_id", "domain_id", s.domain_id == b.domain_id)?;
        same("px4_release", "px4_release", s.px4_release == b.px4_release)?;
        same("namespace", "namespace", s.namespace == b.namespace)?;
        same(
            "loopback_only",
            "loopback_only",
            s.loopback_only == b.loopback_only,
        )?;
        same("thrust", "thrust", s.thrust == b.thrust)?;
        same("system_id", "target_system", s.system_id == b.target_system)
    }

    /// Range checks of every section; the error names the dotted key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.vehicle.validate().map_err(|e| e.within("vehicle"))?;
        self.slope.validate().map_err(|e| e.within("slope"))?;
        self.tether.validate().map_err(|e| e.within("tether"))?;
        self.landing.validate().map_err(|e| e.within("landing"))?;
        self.controller
            .validate()
            .map_err(|e| e.within("controller"))?;
        self.sim
            .physics
            .validate()
            .map_err(|e| e.within("sim.physics"))?;
        self.sim
            .sensors
            .validate()
            .map_err(|e| e.within("sim.sensors"))?;
        self.sim.battery.validate("sim.battery")?;
        self.estimator
            .validate()
            .map_err(|e| e.within("estimator"))?;
        self.model_error
            .validate()
            .map_err(|e| e.within("model_error"))?;
        use incline_runtime::model::check_range;
        check_range("estimator_warmup_s", self.sim.estimator_warmup_s, 0.0, 30.0)
            .map_err(|e| e.within("sim"))?;
        check_range(
            "hook_capture_radius_m",
            self.sim.hook_capture_radius_m,
            0.001,
            0.5,
        )
        .map_err(|e| e.within("sim"))?;
        if let Some(t) = self.sim.pilot_takeover_at_s {
            check_range("pilot_takeover_at_s", t, 0.0, 3600.0).map_err(|e| e.within("sim"))?;
        }
        // BridgeParams names its keys under `bridge.` itself (its own error type
        // until the bridge crate takes the runtime's ParamError).
        self.bridge
            .validate()
            .map_err(|e| ParamError::new(e.key, e.reason))?;
        self.validate_dds()?;
        self.mocap.validate().map_err(|e| e.within("mocap"))?;
        self.emulate.validate(self.sim.sensors.mocap_rate_hz)?;
        incline_runtime::model::check_range(
            "control_period_s",
            self.sim.control_period_s,
            1e-4,
            0.1,
        )
        .map_err(|e| e.within("sim"))?;
        let steps = self.sim.control_period_s / self.sim.physics.dt_s;
        if (steps - steps.round()).abs() > 1e-6 {
            return Err(
                ParamError::new("sim.physics.dt_s", "must divide sim.control_period_s").into(),
            );
        }
        let k = (self.vehicle.lander_height_m - self.tether.anchor_height_m) / self.tether.length_m;
        if k.abs() >= 1.0 {
            return Err(ParamError::new(
                "tether.anchor_height_m",
                format!("|h_R - h_A| / l = {k:.3} must be below 1"),
            )
            .into());
        }
        Ok(())
    }
}
