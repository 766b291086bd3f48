//! The sim's autopilot stand-in, a pure state machine with PX4 1.13's rules for an
//! offboard companion that sends SET_ACTUATOR_CONTROL_TARGET through a per-motor
//! pass-through mixer.
//!
//! - in: [`StandIn::on_datagram`] / [`StandIn::on_stream_bytes`] / [`StandIn::on_frame`]
//!   (bridge → MAVLink), [`StandIn::on_imu`] (plant IMU), [`StandIn::pilot_set_mode`]
//!   (an RC mode switch);
//! - out: [`StandIn::tick`] → HEARTBEAT, COMMAND_ACK, STATUSTEXT, TIMESYNC,
//!   EXTENDED_SYS_STATE, HIGHRES_IMU; [`StandIn::rotor_command`] → the plant's rotors.
//!
//! Profile `px4-1.13` (default), PX4's names in [`Px4Params`]:
//! - offboard recency from message arrival (`time_usec` ignored), `COM_OF_LOSS_T` 1.0 s;
//! - on loss: `COM_OBL_ACT` (no RC) / `COM_OBL_RC_ACT` (RC) picks nav_state; main_state
//!   stays OFFBOARD and nav_state returns to OFFBOARD as soon as setpoints resume;
//! - in any nav_state but OFFBOARD PX4's own controllers write roll/pitch/yaw/thrust
//!   into `actuator_controls_0`, which the pass-through mixer sends to motors 1–4:
//!   motor 4 gets the thrust, motors 1–3 the torques (the vehicle flips);
//!   Terminate / Lockdown stop the motors;
//! - non-forced disarm refused unless landed (param2 = 21196 forces); pre-arm checks
//!   with STATUSTEXT; auto-disarm after `COM_DISARM_LAND` landed and
//!   `COM_DISARM_PRFLT` without takeoff; the land detector reads motor 4 as thrust;
//! - unknown custom mode: ACCEPTED, nothing changes;
//! - the battery ([`incline_sim::battery`], `battery`, on by default): the rotor speed
//!   at a throttle is the map's speed × V_loaded / V_map (a voltage-fed ESC), and the
//!   voltage is reported as PX4's onboard-mode streams do: SYS_STATUS at 5 Hz
//!   (`voltage_battery`, `current_battery`, `battery_remaining`) and BATTERY_STATUS at
//!   0.5 Hz (cell 0 = the pack voltage, the others UINT16_MAX, as the MAVLink spec
//!   asks when cells are not measured);
//! - HIGHRES_IMU at 50 Hz unless MAV_CMD_SET_MESSAGE_INTERVAL asks, integrated at
//!   `IMU_INTEG_RATE`, within the `MAV_1_RATE` byte budget (0: `SER_TEL2_BAUD`/20),
//!   sent from the 1.5 ms mavlink loop;
//! - `lockstep`: SET_ACTUATOR_CONTROL_TARGET has no handler (ignored, counted).
//!
//! Profile `lenient`: the earlier stand-in (all motors at `descend_throttle` on loss,
//! locked in AUTO.LAND, any disarm accepted, no pre-arm checks, every IMU sample sent);
//! kept for the tests that time the old failsafe.

use incline_runtime::msg::ImuSample;
use incline_sim::battery::{Battery, BatteryParams, BatteryReading};
use mavlink::dialects::common::{
    MavBatteryChargeState, MavBatteryFunction, MavBatteryType, MavCmd, MavLandedState, MavMessage,
    MavModeFlag, MavResult, MavSeverity, MavState, MavVtolState, BATTERY_STATUS_DATA,
    EXTENDED_SYS_STATE_DATA, SYS_STATUS_DATA,
};
use serde::{Deserialize, Serialize};

use crate::codec::{self, Decoder, Encoder, Frame, Outbox, Px4Mode, SigningKey, StreamDecoder};
use crate::map::ThrottleMap;
use crate::{check_range, s_to_ns, ParamError};

/// Which rules the stand-in follows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Profile {
    /// PX4 1.13.x as it behaves (default).
    #[default]
    #[serde(rename = "px4-1.13")]
    Px4_1_13,
    /// The earlier, kinder stand-in; only for tests that need it by name.
    #[serde(rename = "lenient")]
    Lenient,
}

/// What the stand-in did when offboard setpoints stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OffboardLossAction {
    /// Lenient: AUTO.LAND with all motors at `descend_throttle`.
    Descend,
    /// Lenient: AUTO.LAND with all motors at idle.
    Idle,
    /// Lenient: disarm.
    Disarm,
    /// PX4: AUTO.LAND under PX4's controllers (through the pass-through mixer).
    Land,
    /// PX4: AUTO.LOITER.
    Hold,
    /// PX4: AUTO.RTL.
    Return,
    /// PX4: POSCTL.
    Position,
    /// PX4: ALTCTL.
    Altitude,
    /// PX4: MANUAL.
    Manual,
    /// PX4: flight termination (motors stop for good).
    Terminate,
    /// PX4: lockdown (motors stop, armed state kept).
    Lockdown,
    /// PX4: `-1`, nothing happens.
    Disabled,
}

/// PX4 1.13 parameters the stand-in models, named as PX4 names them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
#[allow(non_snake_case)]
pub struct Px4Params {
    /// Offboard loss timeout, s (PX4 1.13 default 1.0).
    pub COM_OF_LOSS_T: f64,
    /// Offboard loss action without RC: -1 disabled, 0 land, 1 hold, 2 return,
    /// 3 terminate, 4 lockdown.
    pub COM_OBL_ACT: i32,
    /// Offboard loss action with RC: -1 disabled, 0 position, 1 altitude, 2 manual,
    /// 3 return, 4 land, 5 hold, 6 terminate, 7 lockdown.
    pub COM_OBL_RC_ACT: i32,
    /// Auto-disarm after landing, s (≤ 0 disables; default 2).
    pub COM_DISARM_LAND: f64,
    /// Auto-disarm when not taking off after arming, s (≤ 0 disables; default 10).
    pub COM_DISARM_PRFLT: f64,
    /// Land detector: total trigger time of its three stages, s (default 1).
    pub LNDMC_TRIG_TIME: f64,
    /// Land detector: low-thrust threshold as a fraction between MPC_THR_MIN and
    /// MPC_THR_HOVER (default 0.3).
    pub LNDMC_LOW_T_THR: f64,
    /// Minimum collective thrust (default 0.12).
    pub MPC_THR_MIN: f64,
    /// Hover thrust (default 0.5); PX4's own modes output it on the thrust channel.
    pub MPC_THR_HOVER: f64,
    /// Roll/pitch rate P gain (default 0.15): PX4's rate controller output in its
    /// own modes, `−P·ω`, on the roll and pitch channels.
    pub MC_ROLLRATE_P: f64,
    /// Yaw rate P gain (default 0.2).
    pub MC_YAWRATE_P: f64,
    /// IMU integration rate, Hz (default 200): HIGHRES_IMU cannot be newer.
    pub IMU_INTEG_RATE: f64,
    /// Data rate of the companion's mavlink instance, bytes/s (0: SER_TEL2_BAUD / 20).
    pub MAV_1_RATE: f64,
    /// Baud of the companion's serial port (TELEM2).
    pub SER_TEL2_BAUD: u32,
}

impl Default for Px4Params {
    fn default() -> Self {
        Self {
            COM_OF_LOSS_T: 1.0,
            COM_OBL_ACT: 0,
            COM_OBL_RC_ACT: 0,
            COM_DISARM_LAND: 2.0,
            COM_DISARM_PRFLT: 10.0,
            LNDMC_TRIG_TIME: 1.0,
            LNDMC_LOW_T_THR: 0.3,
            MPC_THR_MIN: 0.12,
            MPC_THR_HOVER: 0.5,
            MC_ROLLRATE_P: 0.15,
            MC_YAWRATE_P: 0.2,
            IMU_INTEG_RATE: 200.0,
            MAV_1_RATE: 0.0,
            SER_TEL2_BAUD: 921_600,
        }
    }
}

impl Px4Params {
    /// The byte budget of the companion link, bytes/s.
    pub fn link_rate_bytes_per_s(&self) -> f64 {
        if self.MAV_1_RATE > 0.0 {
            self.MAV_1_RATE
        } else {
            f64::from(self.SER_TEL2_BAUD) / 20.0
        }
    }
    fn loss_action(&self, rc: bool) -> Option<OffboardLossAction> {
        use OffboardLossAction as A;
        Some(if rc {
            match self.COM_OBL_RC_ACT {
                -1 => A::Disabled,
                0 => A::Position,
                1 => A::Altitude,
                2 => A::Manual,
                3 => A::Return,
                4 => A::Land,
                5 => A::Hold,
                6 => A::Terminate,
                7 => A::Lockdown,
                _ => return None,
            }
        } else {
            match self.COM_OBL_ACT {
                -1 => A::Disabled,
                0 => A::Land,
                1 => A::Hold,
                2 => A::Return,
                3 => A::Terminate,
                4 => A::Lockdown,
                _ => return None,
            }
        })
    }
    fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let k = |s: &str| format!("{prefix}.{s}");
        check_range(k("COM_OF_LOSS_T"), self.COM_OF_LOSS_T, 0.0, 60.0)?;
        if self.loss_action(false).is_none() {
            return Err(ParamError::new(k("COM_OBL_ACT"), "must be within -1..=4"));
        }
        if self.loss_action(true).is_none() {
            return Err(ParamError::new(
                k("COM_OBL_RC_ACT"),
                "must be within -1..=7",
            ));
        }
        check_range(k("COM_DISARM_LAND"), self.COM_DISARM_LAND, -1.0, 60.0)?;
        check_range(k("COM_DISARM_PRFLT"), self.COM_DISARM_PRFLT, -1.0, 60.0)?;
        check_range(k("LNDMC_TRIG_TIME"), self.LNDMC_TRIG_TIME, 0.1, 10.0)?;
        check_range(k("LNDMC_LOW_T_THR"), self.LNDMC_LOW_T_THR, 0.0, 1.0)?;
        check_range(k("MPC_THR_MIN"), self.MPC_THR_MIN, 0.0, 1.0)?;
        check_range(k("MPC_THR_HOVER"), self.MPC_THR_HOVER, 0.0, 1.0)?;
        check_range(k("MC_ROLLRATE_P"), self.MC_ROLLRATE_P, 0.0, 10.0)?;
        check_range(k("MC_YAWRATE_P"), self.MC_YAWRATE_P, 0.0, 10.0)?;
        check_range(k("IMU_INTEG_RATE"), self.IMU_INTEG_RATE, 1.0, 2000.0)?;
        check_range(k("MAV_1_RATE"), self.MAV_1_RATE, 0.0, 1e8)?;
        if self.SER_TEL2_BAUD < 1200 {
            return Err(ParamError::new(k("SER_TEL2_BAUD"), "must be >= 1200"));
        }
        Ok(())
    }
}

/// Stand-in parameters (config table `sim.autopilot`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StandInParams {
    /// Where the stand-in listens, mavlink address syntax (`udpin:host:port`).
    pub autopilot_url: String,
    /// Rules: `px4-1.13` (default) or `lenient`.
    pub profile: Profile,
    /// PX4 parameters (profile `px4-1.13`).
    pub px4: Px4Params,
    /// An RC receiver is connected (selects COM_OBL_RC_ACT over COM_OBL_ACT).
    pub rc_connected: bool,
    /// A lockstep (SITL) build: SET_ACTUATOR_CONTROL_TARGET has no handler.
    pub lockstep: bool,
    /// Pre-arm check that IMU data arrived in the last 0.5 s (a real PX4's sensors
    /// always run; a sim that holds its plant until armed turns this off).
    pub prearm_imu_check: bool,
    /// Our system id (1..=255).
    pub system_id: u8,
    /// Our component id (1..=255), 1 = MAV_COMP_ID_AUTOPILOT1.
    pub component_id: u8,
    /// The only system accepted (the companion's; 1..=255); others are ignored.
    pub companion_system_id: u8,
    /// HEARTBEAT period, s (0.05..=5).
    pub heartbeat_period_s: f64,
    /// Lenient profile: setpoint silence that triggers its failsafe, s (0.01..=60).
    pub offboard_loss_timeout_s: f64,
    /// Lenient profile: the failsafe (`descend` | `idle` | `disarm`).
    pub offboard_loss_action: OffboardLossAction,
    /// Lenient profile: throttle of all motors for `descend`, [0, 1].
    pub descend_throttle: f64,
    /// Companion heartbeat timeout for reporting its link lost, s (0.1..=60).
    pub companion_heartbeat_timeout_s: f64,
    /// Mode after start.
    pub initial_mode: Px4Mode,
    /// Throttle → rotor speed (the inverse of the bridge's map; keep them equal).
    pub map: ThrottleMap,
    /// The flight battery: the speed at a throttle scales with its loaded voltage
    /// (`enabled = false`: an ideal supply at `map_voltage_v`).
    pub battery: BatteryParams,
}

impl Default for StandInParams {
    fn default() -> Self {
        Self {
            autopilot_url: "udpin:127.0.0.1:14580".into(),
            profile: Profile::Px4_1_13,
            px4: Px4Params::default(),
            rc_connected: false,
            lockstep: false,
            prearm_imu_check: true,
            system_id: 1,
            component_id: 1,
            companion_system_id: 1,
            heartbeat_period_s: 1.0,
            offboard_loss_timeout_s: 0.5,
            offboard_loss_action: OffboardLossAction::Descend,
            descend_throttle: 0.35,
            companion_heartbeat_timeout_s: 1.5,
            initial_mode: Px4Mode::Posctl,
            map: ThrottleMap::default(),
            battery: BatteryParams::default(),
        }
    }
}

impl StandInParams {
    /// The earlier stand-in's rules (profile `lenient`).
    pub fn lenient() -> Self {
        Self {
            profile: Profile::Lenient,
            // The earlier stand-in had an ideal supply (and reports no voltage).
            battery: BatteryParams {
                enabled: false,
                ..BatteryParams::default()
            },
            ..Self::default()
        }
    }

    /// Checks every range; errors name the key under `prefix` (e.g. `sim.autopilot`).
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let k = |s: &str| format!("{prefix}.{s}");
        if self.autopilot_url.split_once(':').is_none() {
            return Err(ParamError::new(
                k("autopilot_url"),
                "expected <protocol>:<address>",
            ));
        }
        for (name, id) in [
            ("system_id", self.system_id),
            ("component_id", self.component_id),
            ("companion_system_id", self.companion_system_id),
        ] {
            if id == 0 {
                return Err(ParamError::new(k(name), "must be within 1..=255"));
            }
        }
        check_range(k("heartbeat_period_s"), self.heartbeat_period_s, 0.05, 5.0)?;
        check_range(
            k("offboard_loss_timeout_s"),
            self.offboard_loss_timeout_s,
            0.01,
            60.0,
        )?;
        if !matches!(
            self.offboard_loss_action,
            OffboardLossAction::Descend | OffboardLossAction::Idle | OffboardLossAction::Disarm
        ) {
            return Err(ParamError::new(
                k("offboard_loss_action"),
                "must be descend, idle or disarm (profile lenient; PX4's action is px4.COM_OBL_ACT)",
            ));
        }
        check_range(k("descend_throttle"), self.descend_throttle, 0.0, 1.0)?;
        check_range(
            k("companion_heartbeat_timeout_s"),
            self.companion_heartbeat_timeout_s,
            0.1,
            60.0,
        )?;
        self.px4.validate(&k("px4"))?;
        self.battery.validate(&k("battery"))?;
        self.map.validate(&k("map"))
    }
}

/// An offboard-loss failsafe that engaged.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FailsafeEvent {
    /// When it engaged (the tick that saw the timeout), ns.
    pub engaged_ns: u64,
    /// Receive time of the last setpoint before it, ns.
    pub last_setpoint_ns: u64,
    pub action: OffboardLossAction,
}

/// Why the stand-in disarmed by itself.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AutoDisarm {
    /// Landed for COM_DISARM_LAND.
    Landed,
    /// No takeoff within COM_DISARM_PRFLT of arming.
    Preflight,
}

/// The stand-in's externally visible state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StandInState {
    pub armed: bool,
    /// nav_state: the mode in force (what HEARTBEAT reports).
    pub mode: Px4Mode,
    /// main_state: the mode asked for (OFFBOARD stays through an offboard loss).
    pub main_state: Px4Mode,
    /// The failsafe in force (cleared when nav_state returns to OFFBOARD).
    pub failsafe: Option<FailsafeEvent>,
    /// The most recent failsafe, kept after it is cleared.
    pub last_failsafe: Option<FailsafeEvent>,
    /// Receive time of the last valid actuator setpoint, ns.
    pub last_setpoint_ns: Option<u64>,
    /// Sample time (µs, the setpoint's time_usec) of the setpoint in force.
    pub setpoint_time_usec: u64,
    pub companion_link_lost: bool,
    /// Land detector's verdict (motor 4 read as thrust).
    pub landed: bool,
    /// Flight termination: motors stopped until reboot.
    pub terminated: bool,
    /// Lockdown: motors stopped while armed.
    pub lockdown: bool,
    /// The last auto-disarm.
    pub last_auto_disarm: Option<AutoDisarm>,
}

/// Counters of the stand-in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct StandInStats {
    pub setpoints_received: u64,
    /// Setpoints received while not armed in OFFBOARD (not applied).
    pub setpoints_ignored: u64,
    /// Setpoints with a non-finite value (refused).
    pub setpoints_invalid: u64,
    /// Setpoints dropped because the build has no handler (lockstep).
    pub setpoints_unhandled: u64,
    pub commands_received: u64,
    pub commands_rejected: u64,
    pub wrong_system_frames: u64,
    pub imu_sent: u64,
    /// IMU samples not sent (interval, integration rate or byte budget).
    pub imu_skipped: u64,
    pub timesync_replies: u64,
    pub mocap_received: u64,
    pub failsafes: u64,
    pub statustexts_sent: u64,
    pub auto_disarms: u64,
    /// COMPONENT_ARM_DISARM(arm) and DO_SET_MODE(OFFBOARD) commands received.
    pub arm_requests: u64,
    pub offboard_requests: u64,
    /// MAV_CMD_REQUEST_MESSAGE(HEARTBEAT) received.
    pub heartbeat_requests: u64,
    /// Pilot mode switches ([`StandIn::pilot_set_mode`]).
    pub pilot_mode_switches: u64,
    /// After the last pilot switch out of OFFBOARD had been reported in a HEARTBEAT:
    /// setpoints received, arm and OFFBOARD requests received.
    pub setpoints_after_pilot_reported: u64,
    pub arm_requests_after_pilot: u64,
    pub offboard_requests_after_pilot: u64,
    /// The last pilot switch out of OFFBOARD → the first HEARTBEAT that reported it,
    /// and → the last setpoint received after it (when the companion stopped), µs.
    pub pilot_switch_to_reported_us: u64,
    pub pilot_switch_to_last_setpoint_us: u64,
    /// SET_MESSAGE_INTERVAL for HEARTBEAT, refused (FAILED) as PX4 does.
    pub heartbeat_interval_refused: u64,
    /// Longest interval between two setpoints received while armed in OFFBOARD, µs
    /// (a companion's outage, e.g. a restarted bridge; PX4's failsafe engages at
    /// COM_OF_LOSS_T).
    pub max_setpoint_gap_us: u64,
    /// SYS_STATUS and BATTERY_STATUS sent (the battery's voltage).
    pub sys_status_sent: u64,
    pub battery_status_sent: u64,
    /// Lowest and highest loaded battery voltage while the motors ran, mV (0: never
    /// ran), and the charge drawn, mAh (rounded).
    pub battery_min_mv: u64,
    pub battery_max_mv: u64,
    pub battery_consumed_mah: u64,
}

/// PX4's SYS_STATUS interval on an onboard link (5 Hz), ns.
pub const SYS_STATUS_INTERVAL_NS: u64 = 200_000_000;
/// PX4's BATTERY_STATUS interval on an onboard link (0.5 Hz), ns.
pub const BATTERY_STATUS_INTERVAL_NS: u64 = 2_000_000_000;

/// The mavlink main loop period of PX4 (1.5 ms), ns.
pub const MAVLINK_LOOP_NS: u64 = 1_500_000;
/// PX4's default HIGHRES_IMU interval on an onboard link (50 Hz), ns.
pub const DEFAULT_IMU_INTERVAL_NS: u64 = 20_000_000;
/// Pre-arm: the IMU must have delivered a sample this recently, ns (stand-in model).
const PREARM_IMU_MAX_AGE_NS: u64 = 500_000_000;

/// The stand-in's state machine.
#[derive(Debug)]
pub struct StandIn {
    p: StandInParams,
    enc: Encoder,
    dec: Decoder,
    stream: Option<StreamDecoder>,
    out: Outbox,
    unix_offset_ns: u64,
    stats: StandInStats,
    armed: bool,
    armed_at_ns: u64,
    mode: Px4Mode,
    main_state: Px4Mode,
    failsafe: Option<FailsafeEvent>,
    last_failsafe: Option<FailsafeEvent>,
    last_setpoint_ns: Option<u64>,
    setpoint_time_usec: u64,
    /// Setpoint in force, normalized [0, 1] per motor.
    setpoint: Option<[f32; 4]>,
    last_heartbeat_tx_ns: Option<u64>,
    companion_heartbeat_ns: Option<u64>,
    companion_lost: bool,
    last_mocap: Option<(u64, [f32; 3], [f32; 4])>,
    // Land detector.
    landed: bool,
    low_thrust_since_ns: Option<u64>,
    landed_since_ns: Option<u64>,
    took_off: bool,
    terminated: bool,
    lockdown: bool,
    last_auto_disarm: Option<AutoDisarm>,
    // IMU stream.
    imu_latest: Option<ImuSample>,
    imu_last_rx_ns: Option<u64>,
    imu_last_integrated_ns: Option<u64>,
    imu_new: bool,
    imu_interval_ns: u64,
    imu_last_tx_ns: Option<u64>,
    last_loop_ns: Option<u64>,
    budget_bytes: f64,
    budget_t_ns: Option<u64>,
    pending_texts: Vec<(MavSeverity, String)>,
    /// The pilot switched out of OFFBOARD at this time; `pilot_reported` once a
    /// HEARTBEAT said so.
    pilot_since_ns: Option<u64>,
    pilot_reported: bool,
    battery: Battery,
    sys_status_last_tx_ns: Option<u64>,
    battery_status_last_tx_ns: Option<u64>,
}

impl StandIn {
    pub fn new(params: StandInParams) -> Self {
        let imu_interval_ns = match params.profile {
            Profile::Px4_1_13 => DEFAULT_IMU_INTERVAL_NS,
            Profile::Lenient => 0,
        };
        Self {
            enc: Encoder::new(params.system_id, params.component_id),
            dec: Decoder::new(),
            stream: None,
            out: Outbox::default(),
            unix_offset_ns: 0,
            stats: StandInStats::default(),
            armed: false,
            armed_at_ns: 0,
            mode: params.initial_mode,
            main_state: params.initial_mode,
            failsafe: None,
            last_failsafe: None,
            last_setpoint_ns: None,
            setpoint_time_usec: 0,
            setpoint: None,
            last_heartbeat_tx_ns: None,
            companion_heartbeat_ns: None,
            companion_lost: false,
            last_mocap: None,
            landed: true,
            low_thrust_since_ns: None,
            landed_since_ns: None,
            took_off: false,
            terminated: false,
            lockdown: false,
            last_auto_disarm: None,
            imu_latest: None,
            imu_last_rx_ns: None,
            imu_last_integrated_ns: None,
            imu_new: false,
            imu_interval_ns,
            imu_last_tx_ns: None,
            last_loop_ns: None,
            budget_bytes: 0.0,
            budget_t_ns: None,
            pending_texts: Vec::new(),
            pilot_since_ns: None,
            pilot_reported: false,
            battery: Battery::new(params.battery.clone()),
            sys_status_last_tx_ns: None,
            battery_status_last_tx_ns: None,
            p: params,
        }
    }

    /// Signs everything sent and requires signed frames; see `Bridge::with_signing`.
    pub fn with_signing(mut self, key: SigningKey, link_id: u8, unix_offset_ns: u64) -> Self {
        self.enc = self.enc.with_signing(key.clone(), link_id);
        self.dec = Decoder::new().with_signing(key);
        self.unix_offset_ns = unix_offset_ns;
        self
    }

    fn px4(&self) -> bool {
        self.p.profile == Profile::Px4_1_13
    }
    pub fn params(&self) -> &StandInParams {
        &self.p
    }
    pub fn stats(&self) -> StandInStats {
        self.stats
    }
    pub fn decode_stats(&self) -> &codec::DecodeStats {
        match &self.stream {
            Some(s) => s.stats(),
            None => self.dec.stats(),
        }
    }
    /// Last ATT_POS_MOCAP received: (time_usec, position NED m, quaternion NED/FRD).
    pub fn last_mocap(&self) -> Option<(u64, [f32; 3], [f32; 4])> {
        self.last_mocap
    }
    /// When the pilot switched out of OFFBOARD (cleared when they switch back), ns.
    pub fn pilot_since_ns(&self) -> Option<u64> {
        self.pilot_since_ns
    }
    /// HIGHRES_IMU interval in force, ns (0: every sample).
    pub fn imu_interval_ns(&self) -> u64 {
        self.imu_interval_ns
    }

    pub fn state(&self) -> StandInState {
        StandInState {
            armed: self.armed,
            mode: self.mode,
            main_state: self.main_state,
            failsafe: self.failsafe,
            last_failsafe: self.last_failsafe,
            last_setpoint_ns: self.last_setpoint_ns,
            setpoint_time_usec: self.setpoint_time_usec,
            companion_link_lost: self.companion_heartbeat_ns.is_none() || self.companion_lost,
            landed: self.landed,
            terminated: self.terminated,
            lockdown: self.lockdown,
            last_auto_disarm: self.last_auto_disarm,
        }
    }

    /// The normalized outputs of the pass-through mixer, motors 1–4 in [0, 1];
    /// `None` while the motors are stopped (disarmed, terminated, lockdown).
    pub fn motor_outputs(&self) -> Option<[f64; 4]> {
        if !self.armed || self.terminated || self.lockdown {
            return None;
        }
        if !self.px4() {
            return Some(self.lenient_outputs());
        }
        if self.mode == Px4Mode::Offboard {
            return Some(self.setpoint.map_or([0.0; 4], |s| s.map(f64::from)));
        }
        // PX4's own controllers: actuator_controls_0 = [roll, pitch, yaw, thrust],
        // straight to motors 1–4 through the pass-through mixer.
        let px = &self.p.px4;
        let w = self.imu_latest.map_or([0.0; 3], |i| {
            i.gyro_body_radps
                .map(|x| if x.is_finite() { x } else { 0.0 })
        });
        let controls = [
            -px.MC_ROLLRATE_P * w[0],
            -px.MC_ROLLRATE_P * w[1],
            -px.MC_YAWRATE_P * w[2],
            px.MPC_THR_HOVER,
        ];
        Some(controls.map(|c| c.clamp(0.0, 1.0)))
    }

    fn lenient_outputs(&self) -> [f64; 4] {
        if let Some(fs) = self.failsafe {
            return match fs.action {
                OffboardLossAction::Descend => [self.p.descend_throttle; 4],
                _ => [0.0; 4],
            };
        }
        match (self.mode, self.setpoint) {
            (Px4Mode::Offboard, Some(s)) => s.map(f64::from),
            _ => [0.0; 4],
        }
    }

    /// The map's speeds for the motor outputs (at the map's voltage), rad/s.
    fn map_speeds(&self) -> Option<[f64; 4]> {
        self.motor_outputs().map(|o| o.map(|t| self.p.map.speed(t)))
    }

    /// The battery under the present motor outputs.
    pub fn battery(&self) -> BatteryReading {
        self.battery.loaded(self.map_speeds().as_ref())
    }

    /// Charge drawn from the battery since the start, mAh.
    pub fn battery_consumed_mah(&self) -> f64 {
        self.battery.consumed_mah()
    }

    /// Rotor speeds the plant should apply, rad/s; `None` while stopped: the map's
    /// speeds scaled by the battery's loaded voltage / the map's voltage.
    pub fn rotor_command(&self) -> Option<[f64; 4]> {
        let w = self.map_speeds()?;
        let scale = self.battery.loaded(Some(&w)).speed_scale;
        Some(w.map(|x| x * scale))
    }

    fn ts10us(&self, t_ns: u64) -> u64 {
        codec::signing_timestamp(t_ns.saturating_add(self.unix_offset_ns))
    }

    fn push(&mut self, t_ns: u64, msg: &MavMessage) -> bool {
        let ts = self.ts10us(t_ns);
        let ok = self.out.push(&mut self.enc, msg, ts);
        if ok && self.px4() {
            let len = self.out.frames().last().map_or(0, <[u8]>::len);
            self.budget_bytes -= len as f64;
        }
        ok
    }

    fn text(&mut self, severity: MavSeverity, text: impl Into<String>) {
        if self.px4() {
            self.pending_texts.push((severity, text.into()));
        }
    }

    fn setpoints_fresh(&self, t_ns: u64) -> bool {
        let timeout = if self.px4() {
            self.p.px4.COM_OF_LOSS_T
        } else {
            self.p.offboard_loss_timeout_s
        };
        self.last_setpoint_ns
            .is_some_and(|l| t_ns.saturating_sub(l) <= s_to_ns(timeout))
    }

    /// An IMU sample of the plant (sent as HIGHRES_IMU, time_usec = its sample time,
    /// by the stream schedule of [`tick`](Self::tick)).
    pub fn on_imu(&mut self, t_ns: u64, imu: &ImuSample) {
        self.imu_last_rx_ns = Some(t_ns);
        if !self.px4() {
            let msg = codec::highres_imu(
                imu.header.sample_time_ns / 1000,
                imu.accel_body_mps2.map(|x| x as f32),
                imu.gyro_body_radps.map(|x| x as f32),
            );
            self.imu_latest = Some(*imu);
            if self.push(t_ns, &msg) {
                self.stats.imu_sent += 1;
            }
            return;
        }
        // PX4's vehicle_imu integrates on the samples' own timestamps, not on when
        // they were handed over (a late caller delivering two at once loses none).
        let integ = (1e9 / self.p.px4.IMU_INTEG_RATE) as u64;
        let sampled_ns = imu.header.sample_time_ns;
        if crate::due(&mut self.imu_last_integrated_ns, sampled_ns, integ) {
            if self.imu_new {
                self.stats.imu_skipped += 1;
            }
            self.imu_latest = Some(*imu);
            self.imu_new = true;
        } else {
            self.stats.imu_skipped += 1;
        }
    }

    /// A mode switch by the pilot (RC): main_state and nav_state change at once.
    pub fn pilot_set_mode(&mut self, t_ns: u64, mode: Px4Mode) {
        self.stats.pilot_mode_switches += 1;
        if mode == Px4Mode::Offboard {
            self.pilot_since_ns = None;
        } else {
            self.pilot_since_ns = Some(t_ns);
        }
        self.pilot_reported = false;
        self.main_state = mode;
        self.mode = mode;
        self.failsafe = None;
        if mode != Px4Mode::Offboard {
            self.setpoint = None;
        }
        self.text(
            MavSeverity::MAV_SEVERITY_INFO,
            "Pilot took over: mode switch",
        );
    }

    /// Decodes one received datagram and handles its frames.
    pub fn on_datagram(&mut self, t_ns: u64, bytes: &[u8]) {
        let mut dec = std::mem::take(&mut self.dec);
        for frame in dec.frames(bytes) {
            self.on_frame(t_ns, &frame);
        }
        self.dec = dec;
    }

    /// Bytes read from a stream link (serial): frames may be cut anywhere.
    pub fn on_stream_bytes(&mut self, t_ns: u64, bytes: &[u8]) {
        let mut s = self
            .stream
            .take()
            .unwrap_or_else(|| StreamDecoder::new(self.dec.clone()));
        let mut frames = Vec::new();
        s.push(bytes, |f| frames.push(f));
        self.stream = Some(s);
        for f in &frames {
            self.on_frame(t_ns, f);
        }
    }

    /// Handles one decoded frame received at `t_ns`.
    pub fn on_frame(&mut self, t_ns: u64, frame: &Frame) {
        if frame.system_id != self.p.companion_system_id {
            self.stats.wrong_system_frames += 1;
            return;
        }
        let for_us = |sys: u8, comp: u8| {
            (sys == 0 || sys == self.p.system_id) && (comp == 0 || comp == self.p.component_id)
        };
        match &frame.msg {
            MavMessage::HEARTBEAT(_) => {
                self.companion_heartbeat_ns = Some(t_ns);
                self.companion_lost = false;
            }
            MavMessage::SET_ACTUATOR_CONTROL_TARGET(sp) => {
                if self.px4() && self.p.lockstep {
                    self.stats.setpoints_unhandled += 1;
                    return;
                }
                if !for_us(sp.target_system, sp.target_component) || sp.group_mlx != 0 {
                    return;
                }
                self.stats.setpoints_received += 1;
                if let Some(since) = self.pilot_since_ns {
                    self.stats.pilot_switch_to_last_setpoint_us = t_ns.saturating_sub(since) / 1000;
                }
                if self.pilot_reported {
                    self.stats.setpoints_after_pilot_reported += 1;
                }
                let motors = [
                    sp.controls[0],
                    sp.controls[1],
                    sp.controls[2],
                    sp.controls[3],
                ];
                if motors.iter().any(|c| !c.is_finite()) {
                    self.stats.setpoints_invalid += 1;
                    return;
                }
                // Recency from arrival: PX4 stamps offboard_control_mode with its own
                // clock, time_usec is not looked at.
                if let (Some(l), true) = (
                    self.last_setpoint_ns,
                    self.armed && self.main_state == Px4Mode::Offboard,
                ) {
                    let gap_us = t_ns.saturating_sub(l) / 1000;
                    self.stats.max_setpoint_gap_us = self.stats.max_setpoint_gap_us.max(gap_us);
                }
                self.last_setpoint_ns = Some(t_ns);
                if self.armed && self.mode == Px4Mode::Offboard && self.failsafe.is_none() {
                    self.setpoint = Some(motors.map(|c| c.clamp(0.0, 1.0)));
                    self.setpoint_time_usec = sp.time_usec;
                } else {
                    self.stats.setpoints_ignored += 1;
                }
            }
            MavMessage::COMMAND_LONG(cmd) => {
                if !for_us(cmd.target_system, cmd.target_component) {
                    return;
                }
                self.stats.commands_received += 1;
                let result =
                    self.handle_command(t_ns, cmd.command, [cmd.param1, cmd.param2, cmd.param3]);
                if result != MavResult::MAV_RESULT_ACCEPTED {
                    self.stats.commands_rejected += 1;
                }
                let ack =
                    codec::command_ack(cmd.command, result, frame.system_id, frame.component_id);
                self.push(t_ns, &ack);
            }
            MavMessage::TIMESYNC(ts) if ts.tc1 == 0 => {
                let reply =
                    codec::timesync(t_ns as i64, ts.ts1, frame.system_id, frame.component_id);
                if self.push(t_ns, &reply) {
                    self.stats.timesync_replies += 1;
                }
            }
            MavMessage::ATT_POS_MOCAP(m) => {
                self.stats.mocap_received += 1;
                self.last_mocap = Some((m.time_usec, [m.x, m.y, m.z], m.q));
            }
            _ => {}
        }
    }

    fn disarm(&mut self) {
        self.armed = false;
        self.setpoint = None;
        self.lockdown = false;
    }

    fn handle_command(&mut self, t_ns: u64, command: MavCmd, p: [f32; 3]) -> MavResult {
        match command {
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let base = p[0] as u8;
                let offboard =
                    Px4Mode::from_main_sub(p[1] as u8, p[2] as u8) == Some(Px4Mode::Offboard);
                if offboard {
                    self.stats.offboard_requests += 1;
                    if self.pilot_since_ns.is_some() {
                        self.stats.offboard_requests_after_pilot += 1;
                    }
                }
                if base & MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() == 0 {
                    return MavResult::MAV_RESULT_UNSUPPORTED;
                }
                let Some(mode) = Px4Mode::from_main_sub(p[1] as u8, p[2] as u8) else {
                    // PX4 1.13: an unknown custom mode is no transition, and "no
                    // transition" is acknowledged as accepted.
                    return if self.px4() {
                        MavResult::MAV_RESULT_ACCEPTED
                    } else {
                        MavResult::MAV_RESULT_DENIED
                    };
                };
                if mode == Px4Mode::Offboard {
                    if !self.setpoints_fresh(t_ns) {
                        self.text(
                            MavSeverity::MAV_SEVERITY_CRITICAL,
                            "Switching to Offboard is currently not available",
                        );
                        return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
                    }
                    self.failsafe = None;
                }
                if mode != self.mode {
                    self.setpoint = None;
                }
                self.mode = mode;
                self.main_state = mode;
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if p[0] == 1.0 {
                    self.stats.arm_requests += 1;
                    if self.pilot_since_ns.is_some() {
                        self.stats.arm_requests_after_pilot += 1;
                    }
                    if self.armed {
                        return MavResult::MAV_RESULT_ACCEPTED;
                    }
                    if let Some(why) = self.prearm_failure(t_ns) {
                        self.text(MavSeverity::MAV_SEVERITY_CRITICAL, why);
                        return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
                    }
                    self.armed = true;
                    self.armed_at_ns = t_ns;
                    self.took_off = false;
                    self.landed = true;
                    self.landed_since_ns = Some(t_ns);
                    MavResult::MAV_RESULT_ACCEPTED
                } else if p[0] == 0.0 {
                    let forced = p[1] == codec::FORCE_DISARM_MAGIC;
                    if self.px4() && self.armed && !forced && !self.maybe_landed(t_ns) {
                        self.text(
                            MavSeverity::MAV_SEVERITY_CRITICAL,
                            "Disarming denied! Not landed",
                        );
                        return MavResult::MAV_RESULT_DENIED;
                    }
                    self.disarm();
                    MavResult::MAV_RESULT_ACCEPTED
                } else {
                    MavResult::MAV_RESULT_DENIED
                }
            }
            MavCmd::MAV_CMD_DO_FLIGHTTERMINATION if self.px4() => {
                if p[0] > 0.5 {
                    self.terminated = true;
                    self.text(
                        MavSeverity::MAV_SEVERITY_CRITICAL,
                        "Flight termination active",
                    );
                }
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_REQUEST_MESSAGE if self.px4() => {
                if p[0] as u32 != codec::HEARTBEAT_ID {
                    return MavResult::MAV_RESULT_UNSUPPORTED;
                }
                // Sent from the next mavlink loop (within 1.5 ms).
                self.stats.heartbeat_requests += 1;
                self.last_heartbeat_tx_ns = None;
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL if self.px4() => {
                // PX4 (MavlinkReceiver::set_message_interval, every version): HEARTBEAT
                // is refused; its stream stays at a constant 1 Hz.
                if p[0] as u32 == codec::HEARTBEAT_ID {
                    self.stats.heartbeat_interval_refused += 1;
                    return MavResult::MAV_RESULT_FAILED;
                }
                if p[0] as u32 != codec::HIGHRES_IMU_ID {
                    return MavResult::MAV_RESULT_UNSUPPORTED;
                }
                self.imu_interval_ns = match p[1] {
                    x if x < 0.0 => u64::MAX,
                    0.0 => DEFAULT_IMU_INTERVAL_NS,
                    x => (f64::from(x) * 1000.0) as u64,
                };
                MavResult::MAV_RESULT_ACCEPTED
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        }
    }

    /// PX4's pre-arm checks as far as the stand-in can tell; the STATUSTEXT on refusal.
    fn prearm_failure(&self, t_ns: u64) -> Option<&'static str> {
        if !self.px4() {
            if self.mode == Px4Mode::Offboard && !self.setpoints_fresh(t_ns) {
                return Some("offboard");
            }
            return None;
        }
        if self.terminated {
            return Some("Arming denied! Flight termination active");
        }
        if self.p.prearm_imu_check
            && self
                .imu_last_rx_ns
                .is_none_or(|l| t_ns.saturating_sub(l) > PREARM_IMU_MAX_AGE_NS)
        {
            return Some("Preflight Fail: No valid data from Accel 0");
        }
        if self.mode == Px4Mode::Offboard && !self.setpoints_fresh(t_ns) {
            return Some("Arming denied! Offboard signal lost");
        }
        if self.failsafe.is_some() {
            return Some("Arming denied! Failsafe active");
        }
        None
    }

    /// Thrust the land detector sees: actuator_controls_0[3], i.e. motor 4.
    fn thrust_seen(&self) -> f64 {
        self.motor_outputs().map_or(0.0, |o| o[3])
    }

    fn low_thrust_threshold(&self) -> f64 {
        let px = &self.p.px4;
        px.MPC_THR_MIN + (px.MPC_THR_HOVER - px.MPC_THR_MIN) * px.LNDMC_LOW_T_THR
    }

    /// maybe_landed: low thrust for two thirds of LNDMC_TRIG_TIME (or landed).
    fn maybe_landed(&self, t_ns: u64) -> bool {
        self.landed
            || self.low_thrust_since_ns.is_some_and(|s| {
                t_ns.saturating_sub(s) >= s_to_ns(self.p.px4.LNDMC_TRIG_TIME * 2.0 / 3.0)
            })
    }

    fn update_land_detector(&mut self, t_ns: u64) {
        if !self.armed {
            self.landed = true;
            self.low_thrust_since_ns = None;
            self.landed_since_ns = None;
            return;
        }
        let low = self.thrust_seen() <= self.low_thrust_threshold();
        if low {
            let since = *self.low_thrust_since_ns.get_or_insert(t_ns);
            if !self.landed && t_ns.saturating_sub(since) >= s_to_ns(self.p.px4.LNDMC_TRIG_TIME) {
                self.landed = true;
                self.landed_since_ns = Some(t_ns);
                self.text(MavSeverity::MAV_SEVERITY_INFO, "Landing detected");
            }
        } else {
            self.low_thrust_since_ns = None;
            if self.landed {
                self.landed = false;
                self.landed_since_ns = None;
                self.took_off = true;
                self.text(MavSeverity::MAV_SEVERITY_INFO, "Takeoff detected");
            }
        }
    }

    fn auto_disarm(&mut self, t_ns: u64) {
        if !self.armed {
            return;
        }
        let px = &self.p.px4;
        let why = if !self.took_off
            && px.COM_DISARM_PRFLT > 0.0
            && t_ns.saturating_sub(self.armed_at_ns) >= s_to_ns(px.COM_DISARM_PRFLT)
        {
            Some(AutoDisarm::Preflight)
        } else if self.took_off
            && px.COM_DISARM_LAND > 0.0
            && self
                .landed_since_ns
                .is_some_and(|s| t_ns.saturating_sub(s) >= s_to_ns(px.COM_DISARM_LAND))
        {
            Some(AutoDisarm::Landed)
        } else {
            None
        };
        if let Some(why) = why {
            self.disarm();
            self.last_auto_disarm = Some(why);
            self.stats.auto_disarms += 1;
            self.text(
                MavSeverity::MAV_SEVERITY_INFO,
                match why {
                    AutoDisarm::Landed => "Disarmed by landing",
                    AutoDisarm::Preflight => "Disarmed by auto preflight disarming",
                },
            );
        }
    }

    fn offboard_failsafe(&mut self, t_ns: u64) {
        if !self.px4() {
            if self.armed
                && self.mode == Px4Mode::Offboard
                && self.failsafe.is_none()
                && !self.setpoints_fresh(t_ns)
            {
                let action = self.p.offboard_loss_action;
                let ev = FailsafeEvent {
                    engaged_ns: t_ns,
                    last_setpoint_ns: self.last_setpoint_ns.unwrap_or(0),
                    action,
                };
                self.failsafe = Some(ev);
                self.last_failsafe = Some(ev);
                self.stats.failsafes += 1;
                self.mode = Px4Mode::AutoLand;
                self.setpoint = None;
                if action == OffboardLossAction::Disarm {
                    self.disarm();
                    self.failsafe = None;
                }
            }
            return;
        }
        if self.main_state != Px4Mode::Offboard {
            return;
        }
        if self.setpoints_fresh(t_ns) {
            if self.mode != Px4Mode::Offboard {
                // main_state never left OFFBOARD: nav_state returns at once.
                self.mode = Px4Mode::Offboard;
                self.failsafe = None;
                self.text(MavSeverity::MAV_SEVERITY_INFO, "Failsafe mode deactivated");
            }
            return;
        }
        if self.failsafe.is_some() || !self.armed {
            return;
        }
        let Some(action) = self.p.px4.loss_action(self.p.rc_connected) else {
            return;
        };
        if action == OffboardLossAction::Disabled {
            return;
        }
        let ev = FailsafeEvent {
            engaged_ns: t_ns,
            last_setpoint_ns: self.last_setpoint_ns.unwrap_or(0),
            action,
        };
        self.failsafe = Some(ev);
        self.last_failsafe = Some(ev);
        self.stats.failsafes += 1;
        self.setpoint = None;
        self.mode = match action {
            OffboardLossAction::Hold => Px4Mode::AutoLoiter,
            OffboardLossAction::Return => Px4Mode::AutoRtl,
            OffboardLossAction::Position => Px4Mode::Posctl,
            OffboardLossAction::Altitude => Px4Mode::Altctl,
            OffboardLossAction::Manual => Px4Mode::Manual,
            _ => Px4Mode::AutoLand,
        };
        match action {
            OffboardLossAction::Terminate => self.terminated = true,
            OffboardLossAction::Lockdown => self.lockdown = true,
            _ => {}
        }
        self.text(
            MavSeverity::MAV_SEVERITY_CRITICAL,
            "Failsafe enabled: no offboard",
        );
    }

    /// Advances time to `t_ns` and returns the frames to send now.
    pub fn tick(&mut self, t_ns: u64) -> &Outbox {
        self.out.begin_batch();
        if self.px4() {
            let rate = self.p.px4.link_rate_bytes_per_s();
            let dt = self
                .budget_t_ns
                .map_or(0.0, |l| t_ns.saturating_sub(l) as f64 * 1e-9);
            self.budget_t_ns = Some(t_ns);
            // At most 100 ms of unused budget carries over.
            self.budget_bytes = (self.budget_bytes + dt * rate).min(0.1 * rate);
        }
        // The battery drew the current of the outputs in force since the last tick.
        let speeds = self.map_speeds();
        self.battery.advance_to(t_ns, speeds.as_ref());
        (self.stats.battery_min_mv, self.stats.battery_max_mv) = self.battery.running_voltage_mv();
        self.stats.battery_consumed_mah = self.battery.consumed_mah().round() as u64;
        self.offboard_failsafe(t_ns);
        if self.px4() {
            self.update_land_detector(t_ns);
            self.auto_disarm(t_ns);
        }
        if let Some(l) = self.companion_heartbeat_ns {
            if t_ns.saturating_sub(l) > s_to_ns(self.p.companion_heartbeat_timeout_s) {
                self.companion_lost = true;
            }
        }
        for (sev, text) in std::mem::take(&mut self.pending_texts) {
            if self.push(t_ns, &codec::statustext(sev, &text)) {
                self.stats.statustexts_sent += 1;
            }
        }
        // The mavlink main loop: periodic streams run once per 1.5 ms.
        let loop_due = !self.px4() || crate::due(&mut self.last_loop_ns, t_ns, MAVLINK_LOOP_NS);
        if loop_due {
            let period = s_to_ns(self.p.heartbeat_period_s);
            if crate::due(&mut self.last_heartbeat_tx_ns, t_ns, period) {
                let status = if self.failsafe.is_some() || self.terminated {
                    MavState::MAV_STATE_CRITICAL
                } else if self.armed {
                    MavState::MAV_STATE_ACTIVE
                } else {
                    MavState::MAV_STATE_STANDBY
                };
                let hb = codec::heartbeat_px4(self.mode, self.armed, status);
                if let (true, Some(since)) = (self.push(t_ns, &hb), self.pilot_since_ns) {
                    if !self.pilot_reported {
                        self.stats.pilot_switch_to_reported_us = t_ns.saturating_sub(since) / 1000;
                    }
                    self.pilot_reported = true;
                }
                if self.px4() {
                    let landed_state = if !self.armed || self.landed {
                        MavLandedState::MAV_LANDED_STATE_ON_GROUND
                    } else {
                        MavLandedState::MAV_LANDED_STATE_IN_AIR
                    };
                    let ess = MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                        vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
                        landed_state,
                    });
                    self.push(t_ns, &ess);
                }
            }
            if self.px4() {
                self.stream_imu(t_ns);
                self.stream_battery(t_ns);
            }
        }
        self.out.hand_out()
    }

    /// SYS_STATUS (5 Hz) and BATTERY_STATUS (0.5 Hz) with the loaded voltage.
    fn stream_battery(&mut self, t_ns: u64) {
        // The streams start one interval after boot (a first send at once would take
        // the byte budget the IMU stream needs while the budget is still empty).
        if self.sys_status_last_tx_ns.is_none() {
            self.sys_status_last_tx_ns = Some(t_ns);
            self.battery_status_last_tx_ns = Some(t_ns);
            return;
        }
        let b = self.battery();
        if crate::due(
            &mut self.sys_status_last_tx_ns,
            t_ns,
            SYS_STATUS_INTERVAL_NS,
        ) && self.push(t_ns, &sys_status(&b))
        {
            self.stats.sys_status_sent += 1;
        }
        if crate::due(
            &mut self.battery_status_last_tx_ns,
            t_ns,
            BATTERY_STATUS_INTERVAL_NS,
        ) {
            let msg = battery_status(&b, self.battery.consumed_mah());
            if self.push(t_ns, &msg) {
                self.stats.battery_status_sent += 1;
            }
        }
    }

    fn stream_imu(&mut self, t_ns: u64) {
        let (true, Some(imu)) = (self.imu_new, self.imu_latest) else {
            return;
        };
        if self.imu_interval_ns == u64::MAX {
            return;
        }
        // HIGHRES_IMU is at most this long (header, 63-byte payload, CRC, signature).
        if self.budget_bytes < 88.0 {
            self.stats.imu_skipped += 1;
            self.imu_new = false;
            return;
        }
        if !crate::due(&mut self.imu_last_tx_ns, t_ns, self.imu_interval_ns) {
            return;
        }
        let msg = codec::highres_imu(
            imu.header.sample_time_ns / 1000,
            imu.accel_body_mps2.map(|x| x as f32),
            imu.gyro_body_radps.map(|x| x as f32),
        );
        if self.push(t_ns, &msg) {
            self.stats.imu_sent += 1;
            self.imu_new = false;
        }
    }
}

fn battery_fields(b: &BatteryReading) -> (u16, i16, i8) {
    let mv = (b.voltage_v * 1000.0).round().clamp(0.0, 65534.0) as u16;
    let ca = (b.current_a * 100.0).round().clamp(0.0, 32767.0) as i16;
    let pct = (b.soc * 100.0).round().clamp(0.0, 100.0) as i8;
    (mv, ca, pct)
}

/// SYS_STATUS as PX4 fills its battery fields: `voltage_battery` mV, `current_battery`
/// cA, `battery_remaining` %; the sensor bitmasks are left empty.
pub fn sys_status(b: &BatteryReading) -> MavMessage {
    let (mv, ca, pct) = battery_fields(b);
    MavMessage::SYS_STATUS(SYS_STATUS_DATA {
        voltage_battery: mv,
        current_battery: ca,
        battery_remaining: pct,
        ..SYS_STATUS_DATA::DEFAULT
    })
}

/// BATTERY_STATUS of a pack whose cells are not measured: cell 0 = the pack voltage,
/// the other cells UINT16_MAX, temperature INT16_MAX (unknown), energy −1 (unknown).
pub fn battery_status(b: &BatteryReading, consumed_mah: f64) -> MavMessage {
    let (mv, ca, pct) = battery_fields(b);
    let mut voltages = [u16::MAX; 10];
    voltages[0] = mv;
    MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
        current_consumed: consumed_mah.round() as i32,
        energy_consumed: -1,
        temperature: i16::MAX,
        voltages,
        current_battery: ca,
        id: 0,
        battery_function: MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL,
        mavtype: MavBatteryType::MAV_BATTERY_TYPE_LIPO,
        battery_remaining: pct,
        time_remaining: 0,
        charge_state: MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_OK,
        voltages_ext: [0; 4],
        ..BATTERY_STATUS_DATA::DEFAULT
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_unknown_keys_are_refused() {
        let p: StandInParams = toml::from_str("").unwrap();
        p.validate("sim.autopilot").unwrap();
        assert_eq!(p.profile, Profile::Px4_1_13);
        assert_eq!(p.px4.COM_OF_LOSS_T, 1.0);
        assert!(toml::from_str::<StandInParams>("bogus = true").is_err());
        let bad = StandInParams {
            descend_throttle: 2.0,
            ..p.clone()
        };
        assert_eq!(
            bad.validate("sim.autopilot").unwrap_err().key,
            "sim.autopilot.descend_throttle"
        );
        let q: StandInParams =
            toml::from_str("profile = \"lenient\"\n[px4]\nCOM_OBL_ACT = 9\n").unwrap();
        assert_eq!(q.profile, Profile::Lenient);
        assert_eq!(
            q.validate("sim.autopilot").unwrap_err().key,
            "sim.autopilot.px4.COM_OBL_ACT"
        );
    }

    #[test]
    fn disarmed_stand_in_commands_no_rotors() {
        let s = StandIn::new(StandInParams::default());
        assert_eq!(s.rotor_command(), None);
        assert!(!s.state().armed);
    }
}
