//! PX4 1.13's rules, each reproduced by the stand-in (profile `px4-1.13`) and, where
//! the bridge must react, by the bridge against it. Each test is named after the PX4
//! behaviour it reproduces. In memory, simulated clock.

mod harness;

use harness::{Harness, HOVER, MS, STEP_NS};
use incline_bridge::codec::{self, Decoder, Encoder, Px4Mode, MAX_FRAME_LEN};
use incline_bridge::link::{
    Bridge, BridgeParams, KillMethod, Sequence, SequenceFailure, MOTORS_OFF_PHASE,
};
use incline_bridge::standin::{AutoDisarm, OffboardLossAction, Px4Params, StandIn, StandInParams};
use incline_runtime::msg::{Header, ImuSample};
use mavlink::dialects::common::{MavCmd, MavMessage, MavResult, MavState};

/// The companion's side, talking to a stand-in directly.
struct Companion {
    enc: Encoder,
    buf: [u8; MAX_FRAME_LEN],
    spy: Decoder,
}

impl Companion {
    fn new() -> Self {
        Self {
            enc: Encoder::new(1, 191),
            buf: [0; MAX_FRAME_LEN],
            spy: Decoder::new(),
        }
    }
    fn send(&mut self, s: &mut StandIn, t: u64, msg: &MavMessage) {
        let n = self.enc.encode(msg, 0, &mut self.buf).unwrap();
        s.on_datagram(t, &self.buf[..n]);
    }
    /// Sends, ticks and returns the ACK result of `command`.
    fn command(&mut self, s: &mut StandIn, t: u64, msg: &MavMessage) -> Option<MavResult> {
        self.send(s, t, msg);
        let out = s.tick(t).as_bytes().to_vec();
        self.spy.frames(&out).find_map(|f| match f.msg {
            MavMessage::COMMAND_ACK(a) => Some(a.result),
            _ => None,
        })
    }
    fn texts(&mut self, s: &mut StandIn, t: u64) -> Vec<String> {
        let out = s.tick(t).as_bytes().to_vec();
        self.spy
            .frames(&out)
            .filter_map(|f| match f.msg {
                MavMessage::STATUSTEXT(st) => Some(st.text.to_str().unwrap_or("").to_string()),
                _ => None,
            })
            .collect()
    }
}

fn imu(t: u64) -> ImuSample {
    ImuSample {
        header: Header {
            sample_time_ns: t,
            publish_time_ns: t,
            seq: t / MS,
        },
        gyro_body_radps: [0.0; 3],
        accel_body_mps2: [0.0, 0.0, -9.81],
    }
}

/// A stand-in armed in OFFBOARD at `t = 100 ms` with setpoints `sp` every 2 ms; returns
/// it, the companion and the time.
fn armed_offboard(params: StandInParams, sp: [f32; 4]) -> (StandIn, Companion, u64) {
    let mut s = StandIn::new(params);
    let mut c = Companion::new();
    let mut t = 0;
    while t <= 100 * MS {
        s.on_imu(t, &imu(t));
        c.send(
            &mut s,
            t,
            &codec::actuator_control_target(t / 1000, 1, 1, sp),
        );
        s.tick(t);
        t += 2 * MS;
    }
    let mode = codec::set_mode_command(1, 1, Px4Mode::Offboard, 0);
    assert_eq!(
        c.command(&mut s, t, &mode),
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
    let arm = codec::arm_command(1, 1, true, 0);
    assert_eq!(
        c.command(&mut s, t, &arm),
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
    (s, c, t)
}

/// Runs the stand-in from `t` to `until` with setpoints `sp` (None: silence).
fn run(s: &mut StandIn, c: &mut Companion, t: &mut u64, until: u64, sp: Option<[f32; 4]>) {
    while *t < until {
        *t += 2 * MS;
        s.on_imu(*t, &imu(*t));
        if let Some(sp) = sp {
            c.send(s, *t, &codec::actuator_control_target(0, 1, 1, sp));
        }
        s.tick(*t);
    }
}

const HOVERING: [f32; 4] = [0.41; 4];

#[test]
fn offboard_loss_after_com_of_loss_t_enters_failsafe() {
    let (mut s, mut c, mut t) = armed_offboard(StandInParams::default(), HOVERING);
    run(&mut s, &mut c, &mut t, 1000 * MS, Some(HOVERING));
    let last = s.state().last_setpoint_ns.unwrap();
    run(&mut s, &mut c, &mut t, last + 990 * MS, None);
    assert!(
        s.state().failsafe.is_none(),
        "not before COM_OF_LOSS_T = 1.0 s"
    );
    run(&mut s, &mut c, &mut t, last + 1010 * MS, None);
    let st = s.state();
    let fs = st.failsafe.expect("failsafe after 1.0 s");
    assert!(fs.engaged_ns - fs.last_setpoint_ns > 1000 * MS);
    assert!(fs.engaged_ns - fs.last_setpoint_ns <= 1002 * MS);
    // COM_OBL_ACT = 0 (no RC): Land; main_state stays OFFBOARD.
    assert_eq!(fs.action, OffboardLossAction::Land);
    assert_eq!(st.mode, Px4Mode::AutoLand);
    assert_eq!(st.main_state, Px4Mode::Offboard);
}

#[test]
fn offboard_recency_is_from_arrival_and_ignores_time_usec() {
    let (mut s, mut c, mut t) = armed_offboard(StandInParams::default(), HOVERING);
    // Setpoints stamped far in the past (time_usec = 1) keep OFFBOARD alive.
    for _ in 0..1500 {
        t += 2 * MS;
        s.on_imu(t, &imu(t));
        c.send(
            &mut s,
            t,
            &codec::actuator_control_target(1, 1, 1, HOVERING),
        );
        s.tick(t);
    }
    assert!(s.state().failsafe.is_none());
    assert_eq!(s.state().mode, Px4Mode::Offboard);
    assert_eq!(s.state().setpoint_time_usec, 1);
}

#[test]
fn land_failsafe_through_pass_through_mixer_is_not_a_hover() {
    let (mut s, mut c, mut t) = armed_offboard(StandInParams::default(), HOVERING);
    run(&mut s, &mut c, &mut t, 500 * MS, Some(HOVERING));
    let sane = s.motor_outputs().unwrap();
    assert!(sane.iter().all(|x| (x - 0.41).abs() < 1e-6));
    run(&mut s, &mut c, &mut t, 1700 * MS, None);
    assert!(s.state().failsafe.is_some());
    // PX4's own controllers write [roll, pitch, yaw, thrust] into the four motor
    // channels: motor 4 carries the thrust, motors 1-3 the (small) torques.
    let o = s.motor_outputs().expect("still armed");
    let hover = Px4Params::default().MPC_THR_HOVER;
    assert!((o[3] - hover).abs() < 1e-9, "{o:?}");
    for (i, x) in o.iter().take(3).enumerate() {
        assert!(*x < 0.05, "motor {} at {x}", i + 1);
    }
    let spread =
        o.iter().cloned().fold(f64::MIN, f64::max) - o.iter().cloned().fold(f64::MAX, f64::min);
    assert!(spread > 0.4, "a sane hover has equal motors; got {o:?}");
}

#[test]
fn com_obl_act_lockdown_and_terminate_stop_the_motors() {
    for (act, lockdown) in [(4, true), (3, false)] {
        let p = StandInParams {
            px4: Px4Params {
                COM_OBL_ACT: act,
                ..Px4Params::default()
            },
            ..StandInParams::default()
        };
        let (mut s, mut c, mut t) = armed_offboard(p, HOVERING);
        run(&mut s, &mut c, &mut t, 1500 * MS, None);
        let st = s.state();
        assert_eq!(st.lockdown, lockdown);
        assert_eq!(st.terminated, !lockdown);
        assert_eq!(s.rotor_command(), None);
        // Setpoints resuming do not bring the motors back.
        run(&mut s, &mut c, &mut t, 2000 * MS, Some(HOVERING));
        assert_eq!(s.rotor_command(), None);
    }
}

#[test]
fn com_obl_rc_act_applies_when_rc_is_connected() {
    let p = StandInParams {
        rc_connected: true,
        px4: Px4Params {
            COM_OBL_RC_ACT: 5,
            ..Px4Params::default()
        },
        ..StandInParams::default()
    };
    let (mut s, mut c, mut t) = armed_offboard(p, HOVERING);
    run(&mut s, &mut c, &mut t, 1500 * MS, None);
    assert_eq!(s.state().failsafe.unwrap().action, OffboardLossAction::Hold);
    assert_eq!(s.state().mode, Px4Mode::AutoLoiter);
}

#[test]
fn nav_state_returns_to_offboard_as_soon_as_setpoints_resume() {
    let (mut s, mut c, mut t) = armed_offboard(StandInParams::default(), HOVERING);
    run(&mut s, &mut c, &mut t, 1500 * MS, None);
    assert_eq!(s.state().mode, Px4Mode::AutoLand);
    run(&mut s, &mut c, &mut t, 1504 * MS, Some(HOVERING));
    // PX4 hands the motors back to whoever streams setpoints.
    assert_eq!(s.state().mode, Px4Mode::Offboard);
    assert!(s.state().failsafe.is_none());
}

#[test]
fn non_forced_disarm_refused_unless_landed() {
    let (mut s, mut c, mut t) = armed_offboard(StandInParams::default(), HOVERING);
    run(&mut s, &mut c, &mut t, 500 * MS, Some(HOVERING));
    assert!(!s.state().landed);
    let disarm = codec::arm_command(1, 1, false, 0);
    assert_eq!(
        c.command(&mut s, t, &disarm),
        Some(MavResult::MAV_RESULT_DENIED)
    );
    assert!(s.state().armed);
    // Low thrust on motor 4 for LNDMC_TRIG_TIME: landed; disarm accepted.
    run(&mut s, &mut c, &mut t, 1000 * MS, Some([0.0; 4]));
    assert_eq!(
        c.command(&mut s, t, &disarm),
        Some(MavResult::MAV_RESULT_DENIED)
    );
    run(&mut s, &mut c, &mut t, 1600 * MS, Some([0.0; 4]));
    assert!(s.state().landed);
    assert_eq!(
        c.command(&mut s, t, &disarm),
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
    assert!(!s.state().armed);
}

#[test]
fn forced_disarm_with_param2_21196_disarms_in_flight() {
    let (mut s, mut c, mut t) = armed_offboard(StandInParams::default(), HOVERING);
    run(&mut s, &mut c, &mut t, 500 * MS, Some(HOVERING));
    let forced = codec::forced_disarm_command(1, 1, 0);
    assert_eq!(
        c.command(&mut s, t, &forced),
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
    assert!(!s.state().armed);
    assert_eq!(s.rotor_command(), None);
}

#[test]
fn prearm_check_without_imu_rejects_arming_with_statustext() {
    let mut s = StandIn::new(StandInParams::default());
    let mut c = Companion::new();
    let arm = codec::arm_command(1, 1, true, 0);
    c.send(&mut s, MS, &arm);
    let texts = c.texts(&mut s, MS);
    assert!(!s.state().armed);
    assert!(
        texts.iter().any(|x| x.starts_with("Preflight Fail")),
        "{texts:?}"
    );
    // With the IMU alive it arms.
    s.on_imu(2 * MS, &imu(2 * MS));
    assert_eq!(
        c.command(&mut s, 3 * MS, &arm),
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
}

#[test]
fn auto_disarm_after_com_disarm_prflt_without_takeoff() {
    // Armed at idle: no takeoff, disarmed after COM_DISARM_PRFLT = 10 s.
    let (mut s, mut c, mut t) = armed_offboard(StandInParams::default(), [0.0; 4]);
    let armed_at = t;
    run(&mut s, &mut c, &mut t, armed_at + 9900 * MS, Some([0.0; 4]));
    assert!(s.state().armed);
    run(
        &mut s,
        &mut c,
        &mut t,
        armed_at + 10_100 * MS,
        Some([0.0; 4]),
    );
    assert!(!s.state().armed);
    assert_eq!(s.state().last_auto_disarm, Some(AutoDisarm::Preflight));
}

#[test]
fn auto_disarm_after_com_disarm_land_once_landed() {
    let (mut s, mut c, mut t) = armed_offboard(StandInParams::default(), HOVERING);
    run(&mut s, &mut c, &mut t, 2000 * MS, Some(HOVERING));
    let low_from = t;
    // Landed after LNDMC_TRIG_TIME (1 s), disarmed COM_DISARM_LAND (2 s) later.
    run(&mut s, &mut c, &mut t, low_from + 2900 * MS, Some([0.0; 4]));
    assert!(s.state().armed && s.state().landed);
    run(&mut s, &mut c, &mut t, low_from + 3100 * MS, Some([0.0; 4]));
    assert!(!s.state().armed);
    assert_eq!(s.state().last_auto_disarm, Some(AutoDisarm::Landed));
}

#[test]
fn land_detector_reads_motor_4_as_thrust_through_the_pass_through_mixer() {
    // Motors 1-3 at full, motor 4 at zero: PX4 believes the thrust is zero: landed.
    let (mut s, mut c, mut t) = armed_offboard(StandInParams::default(), HOVERING);
    run(&mut s, &mut c, &mut t, 500 * MS, Some(HOVERING));
    assert!(!s.state().landed);
    run(
        &mut s,
        &mut c,
        &mut t,
        1600 * MS,
        Some([1.0, 1.0, 1.0, 0.0]),
    );
    assert!(s.state().landed);
    // And the converse: motor 4 high, the rest at zero: flying.
    run(
        &mut s,
        &mut c,
        &mut t,
        1610 * MS,
        Some([0.0, 0.0, 0.0, 0.9]),
    );
    assert!(!s.state().landed);
}

#[test]
fn unknown_custom_mode_is_acknowledged_accepted_and_changes_nothing() {
    let mut s = StandIn::new(StandInParams::default());
    let mut c = Companion::new();
    let mut msg = codec::set_mode_command(1, 1, Px4Mode::Posctl, 0);
    if let MavMessage::COMMAND_LONG(cmd) = &mut msg {
        cmd.param2 = 42.0;
    }
    assert_eq!(
        c.command(&mut s, MS, &msg),
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
    assert_eq!(s.state().mode, Px4Mode::Posctl);
}

fn imu_sends(s: &mut StandIn, from: u64, to: u64) -> Vec<u64> {
    let mut d = Decoder::new();
    let mut times = Vec::new();
    let mut t = from;
    while t < to {
        if t % (2 * MS) == 0 {
            s.on_imu(t, &imu(t));
        }
        for f in d.frames(s.tick(t).as_bytes()) {
            if matches!(f.msg, MavMessage::HIGHRES_IMU(_)) {
                times.push(t);
            }
        }
        t += STEP_NS;
    }
    times
}

#[test]
fn highres_imu_is_50_hz_unless_set_message_interval_asks() {
    let mut s = StandIn::new(StandInParams::default());
    let n = imu_sends(&mut s, 0, 1000 * MS).len();
    assert!((49..=51).contains(&n), "{n} HIGHRES_IMU in 1 s by default");
    let mut c = Companion::new();
    let req = codec::set_message_interval_command(1, 1, codec::HIGHRES_IMU_ID, 2000.0, 0);
    assert_eq!(
        c.command(&mut s, 1000 * MS, &req),
        Some(MavResult::MAV_RESULT_ACCEPTED)
    );
    // 500 Hz asked, but IMU_INTEG_RATE = 200 Hz: never newer than 200 Hz.
    let n = imu_sends(&mut s, 1000 * MS, 2000 * MS).len();
    assert!(
        (195..=205).contains(&n),
        "{n} with 500 Hz asked at IMU_INTEG_RATE 200"
    );
    let mut fast = StandIn::new(StandInParams {
        px4: Px4Params {
            IMU_INTEG_RATE: 1000.0,
            ..Px4Params::default()
        },
        ..StandInParams::default()
    });
    c.command(&mut fast, 0, &req);
    let times = imu_sends(&mut fast, 0, 1000 * MS);
    assert!((490..=501).contains(&times.len()), "{}", times.len());
    // Sent from the 1.5 ms mavlink loop: never two within one loop period.
    assert!(times.windows(2).all(|w| w[1] - w[0] >= 1_500_000));
}

#[test]
fn highres_imu_rate_is_capped_by_the_mav_rate_budget_of_baud_over_20() {
    // 115200 baud: 5760 B/s for everything; a HIGHRES_IMU frame is 75 bytes.
    let p = StandInParams {
        px4: Px4Params {
            IMU_INTEG_RATE: 1000.0,
            SER_TEL2_BAUD: 115_200,
            ..Px4Params::default()
        },
        ..StandInParams::default()
    };
    let mut s = StandIn::new(p);
    let mut c = Companion::new();
    let req = codec::set_message_interval_command(1, 1, codec::HIGHRES_IMU_ID, 2000.0, 0);
    c.command(&mut s, 0, &req);
    let n = imu_sends(&mut s, 0, 2000 * MS).len() as f64 / 2.0;
    let mut buf = [0u8; MAX_FRAME_LEN];
    let len = Encoder::new(1, 1)
        .encode(
            &codec::highres_imu(1, [0.1, 0.2, -9.8], [0.01, 0.02, 0.03]),
            0,
            &mut buf,
        )
        .unwrap();
    let cap = 115_200.0 / 20.0 / len as f64;
    assert!(
        n <= 1.02 * cap + 1.0 && n > 0.8 * cap,
        "{n} Hz against a cap of {cap:.1} Hz ({len} B)"
    );
}

#[test]
fn lockstep_build_has_no_set_actuator_control_target_handler() {
    let mut s = StandIn::new(StandInParams {
        lockstep: true,
        ..StandInParams::default()
    });
    let mut c = Companion::new();
    for i in 0..100 {
        c.send(
            &mut s,
            i * 2 * MS,
            &codec::actuator_control_target(0, 1, 1, HOVERING),
        );
    }
    assert_eq!(s.stats().setpoints_unhandled, 100);
    assert_eq!(s.state().last_setpoint_ns, None);
    let mode = codec::set_mode_command(1, 1, Px4Mode::Offboard, 0);
    assert_eq!(
        c.command(&mut s, 200 * MS, &mode),
        Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED)
    );
}

// --- The bridge against these rules -------------------------------------------------

/// A harness armed in OFFBOARD, running the controller at HOVER.
fn active() -> Harness {
    let mut h = Harness::new(BridgeParams::default(), StandInParams::default());
    h.run(1500 * MS, HOVER, true, true);
    assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
    h
}

fn setpoint_times(h: &Harness) -> Vec<u64> {
    h.seen_by_standin
        .iter()
        .filter(|(_, id)| *id == 139)
        .map(|(t, _)| *t)
        .collect()
}

fn commands_after(h: &Harness, t0: u64) -> Vec<MavCmd> {
    h.msgs_to_standin
        .iter()
        .filter(|(t, _)| *t > t0)
        .filter_map(|(_, m)| match m {
            MavMessage::COMMAND_LONG(c) => Some(c.command),
            _ => None,
        })
        .collect()
}

/// When the bridge first received a heartbeat showing `pred`.
fn first_heartbeat(h: &Harness, after: u64, pred: impl Fn(u32, bool) -> bool) -> Option<u64> {
    h.seen_by_bridge.iter().find_map(|(t, m)| match m {
        MavMessage::HEARTBEAT(hb) if *t > after => {
            let armed = hb
                .base_mode
                .contains(mavlink::dialects::common::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
            pred(hb.custom_mode, armed).then_some(*t)
        }
        _ => None,
    })
}

#[test]
fn pilot_takeover_stops_setpoints_within_one_period_and_never_rearms() {
    let mut h = active();
    h.run(2300 * MS, HOVER, true, true);
    // The pilot flips the mode switch mid-landing.
    let switch_t = h.t;
    h.standin.pilot_set_mode(switch_t, Px4Mode::Posctl);
    // The controller keeps asking for armed motors for 10 s.
    h.run(switch_t + 10_000 * MS, HOVER, true, true);
    let seen = first_heartbeat(&h, switch_t, |m, _| m == Px4Mode::Posctl.custom_mode())
        .expect("a heartbeat showing POSCTL");
    let last_sp = *setpoint_times(&h).last().unwrap();
    // Setpoints stop within one controller period (2 ms) of the bridge learning it
    // (plus the in-memory latency of the one already on its way).
    assert!(
        last_sp <= seen + 2 * MS + harness::LATENCY_NS,
        "last setpoint {last_sp}, seen {seen}"
    );
    assert_eq!(
        h.bridge.sequence(),
        Sequence::Failed(SequenceFailure::AutopilotLeftOffboard)
    );
    assert_eq!(h.bridge.stats().takeovers, 1);
    // Never re-requests OFFBOARD nor re-arms.
    let cmds = commands_after(&h, seen);
    assert!(
        !cmds.iter().any(|c| matches!(
            c,
            MavCmd::MAV_CMD_DO_SET_MODE | MavCmd::MAV_CMD_COMPONENT_ARM_DISARM
        )),
        "{cmds:?}"
    );
    // The stand-in was not handed back.
    assert_eq!(h.standin.state().mode, Px4Mode::Posctl);
    // Only the operator's reset re-engages.
    h.bridge.operator_reset();
    assert_eq!(h.bridge.sequence(), Sequence::Idle);
}

#[test]
fn offboard_failsafe_is_not_handed_back_by_the_bridge() {
    let mut h = active();
    // A 1.2 s controller outage: PX4's failsafe engages (COM_OF_LOSS_T 1.0 s).
    let t0 = h.t;
    h.run(t0 + 1200 * MS, HOVER, true, false);
    h.run(t0 + 8000 * MS, HOVER, true, true);
    assert!(h.standin.state().last_failsafe.is_some());
    // The bridge gave up once commands were stale for 80 % of COM_OF_LOSS_T, before
    // PX4's failsafe could engage unseen, and sent nothing when they came back.
    assert_eq!(
        h.bridge.sequence(),
        Sequence::Failed(SequenceFailure::CommandsStaleBeyondOffboardLoss)
    );
    assert!(setpoint_times(&h)
        .iter()
        .all(|t| *t <= t0 + harness::LATENCY_NS));
    // main_state is still OFFBOARD: one setpoint would hand the motors back. None came.
    assert_eq!(h.standin.state().main_state, Px4Mode::Offboard);
    assert_ne!(h.standin.state().mode, Px4Mode::Offboard);
}

#[test]
fn autopilot_auto_disarm_is_reported_and_never_rearmed() {
    let mut h = active();
    // Idle commands (still "armed"): PX4 lands the vehicle in its detector and
    // disarms it after COM_DISARM_LAND; the bridge must not arm again.
    let idle = [h.bridge.params().map.min_speed_radps; 4];
    let t0 = h.t;
    h.run(t0 + 6000 * MS, idle, true, true);
    assert!(!h.standin.state().armed);
    assert_eq!(
        h.bridge.sequence(),
        Sequence::Failed(SequenceFailure::AutopilotDisarmed)
    );
    let seen = first_heartbeat(&h, t0, |_, armed| !armed).unwrap();
    assert!(!commands_after(&h, seen).contains(&MavCmd::MAV_CMD_COMPONENT_ARM_DISARM));
}

#[test]
fn landing_disarm_waits_for_px4_land_detector() {
    let mut h = active();
    // Touchdown: the controller cuts the motors (armed = 0).
    let t0 = h.t;
    h.run(t0 + 4000 * MS, HOVER, false, true);
    assert!(!h.standin.state().armed);
    assert_eq!(h.bridge.sequence(), Sequence::Idle);
    // PX4 refused the first disarms (not landed), then accepted one.
    let texts: Vec<String> = std::iter::from_fn(|| h.bridge.pop_status_text())
        .map(|s| s.text)
        .collect();
    assert!(
        texts.iter().any(|t| t.contains("Disarming denied")),
        "{texts:?}"
    );
    // And a takeoff after it arms again (not a takeover).
    h.run(t0 + 6000 * MS, HOVER, true, true);
    assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
}

/// Armed in OFFBOARD with a land detector that needs `trig_s` of low thrust
/// (maybe-landed after two thirds of it): longer than the bridge's
/// `disarm_timeout_s` (5 s) when `trig_s` is 9 s, so PX4 keeps refusing the disarm
/// past it (the land detector disagrees with the controller's cut).
fn active_with_slow_land_detector(trig_s: f64) -> Harness {
    let mut sp = StandInParams::default();
    sp.px4.LNDMC_TRIG_TIME = trig_s;
    let mut h = Harness::new(BridgeParams::default(), sp);
    h.run(1500 * MS, HOVER, true, true);
    assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
    h
}

/// (time, forced) of every disarm the stand-in received after `t0`.
fn disarms_after(h: &Harness, t0: u64) -> Vec<(u64, bool)> {
    h.msgs_to_standin
        .iter()
        .filter(|(t, _)| *t > t0)
        .filter_map(|(t, m)| match m {
            MavMessage::COMMAND_LONG(c)
                if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM && c.param1 == 0.0 =>
            {
                Some((*t, c.param2 == codec::FORCE_DISARM_MAGIC))
            }
            _ => None,
        })
        .collect()
}

#[test]
fn disarming_denied_not_landed_past_the_timeout_is_forced_on_the_controllers_contact_test() {
    let mut h = active_with_slow_land_detector(9.0);
    // Touchdown: the controller confirmed contact and rest and cut the motors.
    h.phase = MOTORS_OFF_PHASE;
    let t0 = h.t;
    h.run(t0 + 8000 * MS, HOVER, false, true);
    assert!(!h.standin.state().armed, "PX4 still armed");
    assert_eq!(h.bridge.sequence(), Sequence::Idle);
    assert_eq!(h.bridge.stats().forced_disarms_on_contact, 1);
    assert_eq!(h.bridge.stats().disarms_overdue_without_contact, 0);
    // Non-forced first, refused while PX4 is not landed; forced once past the
    // timeout (the land detector's maybe-landed would need 6 s).
    let d = disarms_after(&h, t0);
    let first_forced = d.iter().position(|(_, f)| *f).expect("a forced disarm");
    assert!(first_forced >= 2, "{d:?}");
    assert!(d[..first_forced].iter().all(|(_, f)| !f));
    let forced_at = d[first_forced].0 - t0;
    assert!(
        (5000 * MS..6000 * MS).contains(&forced_at),
        "forced {} ms after the cut",
        forced_at / MS
    );
    assert_eq!(d.len(), first_forced + 1, "{d:?}");
    // Zero setpoints until the disarm: PX4 never lost offboard, never ran its
    // failsafe through the pass-through mixer.
    let sp = setpoint_times(&h);
    assert!(sp.iter().any(|t| *t > t0 + forced_at - 10 * MS));
    assert_eq!(h.standin.stats().failsafes, 0);
    let texts: Vec<String> = std::iter::from_fn(|| h.bridge.pop_status_text())
        .map(|s| s.text)
        .collect();
    assert!(
        texts.iter().any(|t| t == "Disarming denied! Not landed"),
        "{texts:?}"
    );
}

#[test]
fn disarming_denied_not_landed_without_the_contact_test_is_never_forced_and_zero_setpoints_go_on() {
    // The controller stopped the motors outside its motors_off phase (e.g. its own
    // estimate went stale in flight): no contact test, so no forced disarm.
    let mut h = active_with_slow_land_detector(9.0);
    let t0 = h.t;
    h.run(t0 + 5500 * MS, HOVER, false, true);
    // Past disarm_timeout_s: still armed, still Disarming, still streaming zeros
    // (the old rule failed here and stopped them: PX4's offboard loss 1 s later).
    assert!(h.standin.state().armed);
    assert!(matches!(h.bridge.sequence(), Sequence::Disarming { .. }));
    assert_eq!(h.bridge.stats().disarms_overdue_without_contact, 1);
    h.run(t0 + 8000 * MS, HOVER, false, true);
    // PX4's land detector agreed at last (maybe-landed after 6 s of zero thrust):
    // the non-forced disarm was accepted.
    assert!(!h.standin.state().armed, "PX4 still armed");
    assert_eq!(h.bridge.sequence(), Sequence::Idle);
    let d = disarms_after(&h, t0);
    assert!(d.len() >= 10, "{d:?}");
    assert!(d.iter().all(|(_, f)| !f), "{d:?}");
    assert_eq!(h.bridge.stats().forced_disarms_on_contact, 0);
    assert_eq!(h.standin.stats().failsafes, 0);
    let sp = setpoint_times(&h);
    assert!(sp.iter().any(|t| *t > t0 + 6000 * MS));
}

#[test]
fn kill_by_flight_termination_stops_the_motors_and_setpoints() {
    let mut h = active();
    let t0 = h.t;
    h.bridge.kill(t0, KillMethod::FlightTermination);
    h.run(t0 + 1000 * MS, HOVER, true, true);
    assert!(h.standin.state().terminated);
    assert_eq!(h.standin.rotor_command(), None);
    assert_eq!(
        h.bridge.sequence(),
        Sequence::Failed(SequenceFailure::Killed {
            method: KillMethod::FlightTermination,
            acknowledged: true
        })
    );
    assert!(setpoint_times(&h)
        .iter()
        .all(|t| *t <= t0 + harness::LATENCY_NS));
    assert_eq!(h.bridge.stats().kill_commands_sent, 1);
}

#[test]
fn kill_by_forced_disarm_disarms_in_flight() {
    let mut h = active();
    let t0 = h.t;
    h.bridge.kill(t0, KillMethod::ForcedDisarm);
    h.run(t0 + 1000 * MS, HOVER, true, true);
    assert!(!h.standin.state().armed);
    assert!(matches!(
        h.bridge.sequence(),
        Sequence::Failed(SequenceFailure::Killed {
            acknowledged: true,
            ..
        })
    ));
    // Even auto_reengage would not leave a kill; the operator must.
    h.run(t0 + 3000 * MS, HOVER, true, true);
    assert!(!h.standin.state().armed);
}

#[test]
fn a_reset_before_the_kill_is_acknowledged_is_ignored_and_the_kill_goes_on() {
    let mut h = active();
    let t0 = h.t;
    h.bridge.kill(t0, KillMethod::ForcedDisarm);
    h.step();
    // The first forced disarm is lost on the link; the operator resets at once.
    h.to_standin.clear();
    assert!(h.standin.state().armed);
    assert!(!h.bridge.operator_reset());
    assert_eq!(h.bridge.stats().operator_resets_ignored, 1);
    assert!(!h.bridge.hands_off());
    // The kill goes on (resent), PX4 disarms; no setpoint after the kill.
    h.run(t0 + 2000 * MS, HOVER, true, true);
    assert!(!h.standin.state().armed);
    assert_eq!(
        h.bridge.sequence(),
        Sequence::Failed(SequenceFailure::Killed {
            method: KillMethod::ForcedDisarm,
            acknowledged: true
        })
    );
    assert!(h.bridge.stats().kill_commands_sent >= 2);
    assert!(setpoint_times(&h)
        .iter()
        .all(|t| *t <= t0 + harness::LATENCY_NS));
    assert_eq!(h.bridge.stats().hands_off_engagements, 0);
}

#[test]
fn a_reset_right_after_the_kill_ack_does_not_engage_on_the_last_armed_heartbeat() {
    let mut h = active();
    let t0 = h.t;
    h.bridge.kill(t0, KillMethod::ForcedDisarm);
    while !matches!(
        h.bridge.sequence(),
        Sequence::Failed(SequenceFailure::Killed {
            acknowledged: true,
            ..
        })
    ) {
        assert!(h.t < t0 + 500 * MS, "kill never acknowledged");
        h.step();
    }
    // Acknowledged; the last heartbeat the bridge has still says armed in OFFBOARD.
    assert!(!h.standin.state().armed);
    assert!(h.bridge.autopilot().armed && h.bridge.autopilot().offboard);
    let reset_t = h.t;
    assert!(h.bridge.operator_reset());
    assert!(h.bridge.hands_off());
    h.run(reset_t + 3000 * MS, HOVER, true, true);
    // Hands-off waits for a heartbeat received after the reset: it says disarmed,
    // so nothing is sent, nothing engaged, no takeover.
    assert!(setpoint_times(&h)
        .iter()
        .all(|t| *t <= t0 + harness::LATENCY_NS));
    assert_eq!(h.bridge.stats().hands_off_engagements, 0);
    assert_eq!(h.bridge.sequence(), Sequence::Idle);
    assert!(!h.standin.state().armed);
}

#[test]
fn set_message_interval_for_highres_imu_is_sent_and_resent_until_acknowledged() {
    // The lenient stand-in does not know the command: the bridge keeps asking.
    let mut h = Harness::new(BridgeParams::default(), StandInParams::lenient());
    h.run(1000 * MS, HOVER, false, true);
    let asks = h.bridge.stats().interval_requests_sent;
    assert!(asks >= 4, "{asks} requests in 1 s");
    assert!(!h.bridge.imu_interval_acknowledged());
    // PX4 acknowledges at once: one request.
    let mut h = Harness::new(BridgeParams::default(), StandInParams::default());
    h.run(1000 * MS, HOVER, false, true);
    assert_eq!(h.bridge.stats().interval_requests_sent, 1);
    assert!(h.bridge.imu_interval_acknowledged());
    assert_eq!(h.standin.imu_interval_ns(), 2_000_000);
}

#[test]
fn heartbeat_timeout_tolerates_missed_heartbeats_on_a_lossy_link() {
    let mut h = active();
    // Lose two heartbeats in three: never more than 2 missed in a row.
    let mut k = 0u32;
    h.drop_to_bridge = Some(Box::new(move |_, bytes| {
        let hb = Decoder::new()
            .frames(bytes)
            .any(|f| matches!(f.msg, MavMessage::HEARTBEAT(_)));
        if hb {
            k += 1;
            k % 3 != 0
        } else {
            false
        }
    }));
    let t0 = h.t;
    h.run(t0 + 12_000 * MS, HOVER, true, true);
    assert!(!h.bridge.link_lost());
    assert_eq!(h.bridge.stats().link_lost_events, 0);
    // All heartbeats lost: link lost after 3 missed (3.5 s).
    h.drop_to_bridge = Some(Box::new(|_, bytes| {
        Decoder::new()
            .frames(bytes)
            .any(|f| matches!(f.msg, MavMessage::HEARTBEAT(_)))
    }));
    let t1 = h.t;
    h.run(t1 + 3000 * MS, HOVER, true, true);
    assert!(!h.bridge.link_lost());
    h.run(t1 + 5000 * MS, HOVER, true, true);
    assert!(h.bridge.link_lost());
}

#[test]
fn command_ack_for_another_component_is_ignored() {
    let mut b = Bridge::new(BridgeParams::default());
    let mut ap = Encoder::new(1, 1);
    let mut buf = [0u8; MAX_FRAME_LEN];
    let ack = codec::command_ack(
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        MavResult::MAV_RESULT_ACCEPTED,
        1,
        190,
    );
    let n = ap.encode(&ack, 0, &mut buf).unwrap();
    b.on_datagram(0, &buf[..n], |_| {});
    assert_eq!(b.stats().acks_not_for_us, 1);
    assert!(!b.imu_interval_acknowledged());
    let ack = codec::command_ack(
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        MavResult::MAV_RESULT_ACCEPTED,
        1,
        191,
    );
    let n = ap.encode(&ack, 0, &mut buf).unwrap();
    b.on_datagram(0, &buf[..n], |_| {});
    assert!(b.imu_interval_acknowledged());
}

#[test]
fn statustext_is_decoded_and_queued_boundedly() {
    let mut b = Bridge::new(BridgeParams::default());
    let mut ap = Encoder::new(1, 1);
    let mut buf = [0u8; MAX_FRAME_LEN];
    for i in 0..40 {
        let m = codec::statustext(
            mavlink::dialects::common::MavSeverity::MAV_SEVERITY_WARNING,
            &format!("text {i}"),
        );
        let n = ap.encode(&m, 0, &mut buf).unwrap();
        b.on_datagram(i, &buf[..n], |_| {});
    }
    assert_eq!(b.stats().status_texts_received, 40);
    assert_eq!(b.stats().status_texts_dropped, 8);
    let first = b.pop_status_text().unwrap();
    assert_eq!((first.text.as_str(), first.severity), ("text 8", 4));
    assert_eq!(b.status_texts().count(), 31);
}

#[test]
fn signing_key_is_refused_for_px4_1_13() {
    let p = BridgeParams {
        signing_key_file: Some("/tmp/key".into()),
        ..BridgeParams::default()
    };
    assert!(p
        .px4_1_13_problem(true)
        .unwrap()
        .contains("bridge.signing_key_file"));
    assert!(p.px4_1_13_problem(false).is_none());
    assert!(BridgeParams::default().px4_1_13_problem(true).is_none());
}

#[test]
fn heartbeat_px4_reports_nav_state_not_main_state() {
    let (mut s, mut c, mut t) = armed_offboard(StandInParams::default(), HOVERING);
    run(&mut s, &mut c, &mut t, 1500 * MS, None);
    let mut d = Decoder::new();
    let mut modes = Vec::new();
    for _ in 0..1000 {
        t += MS;
        for f in d.frames(s.tick(t).as_bytes()) {
            if let MavMessage::HEARTBEAT(hb) = f.msg {
                modes.push((hb.custom_mode, hb.system_status));
            }
        }
    }
    assert_eq!(
        modes,
        vec![(
            Px4Mode::AutoLand.custom_mode(),
            MavState::MAV_STATE_CRITICAL
        )]
    );
}

// --- Hands-off: after an operator reset that followed a takeover, and restarted ----

fn mode_or_arm_requests_after(h: &Harness, t0: u64) -> Vec<MavCmd> {
    commands_after(h, t0)
        .into_iter()
        .filter(|c| {
            matches!(
                c,
                MavCmd::MAV_CMD_DO_SET_MODE | MavCmd::MAV_CMD_COMPONENT_ARM_DISARM
            )
        })
        .collect()
}

#[test]
fn operator_reset_after_a_pilot_takeover_never_arms_requests_a_mode_or_streams() {
    let mut h = active();
    let switch_t = h.t;
    h.standin.pilot_set_mode(switch_t, Px4Mode::Posctl);
    h.run(switch_t + 2000 * MS, HOVER, true, true);
    assert_eq!(
        h.bridge.sequence(),
        Sequence::Failed(SequenceFailure::AutopilotLeftOffboard)
    );
    let reset_t = h.t;
    assert!(h.bridge.operator_reset());
    assert!(h.bridge.hands_off());
    assert_eq!(h.bridge.stats().operator_resets, 1);
    // The controller keeps asking for armed motors: PX4 is in POSCTL, so nothing.
    h.run(reset_t + 5000 * MS, HOVER, true, true);
    assert_eq!(h.bridge.sequence(), Sequence::Idle);
    assert!(setpoint_times(&h).iter().all(|t| *t <= reset_t));
    assert_eq!(mode_or_arm_requests_after(&h, switch_t), vec![]);
    assert_eq!(h.standin.state().mode, Px4Mode::Posctl);
    assert!(h.standin.state().armed);
    assert_eq!(h.bridge.stats().hands_off_engagements, 0);
    // A second reset has nothing to reset.
    assert!(!h.bridge.operator_reset());
    assert_eq!(h.bridge.stats().operator_resets_ignored, 1);
}

#[test]
fn operator_reset_before_any_engagement_runs_the_sequence_again() {
    // Arming refused (no IMU: PX4's pre-arm check) is no takeover: the reset is not
    // hands-off and the sequence may run again.
    let mut h = Harness::new(
        BridgeParams {
            command_attempts: 2,
            ..BridgeParams::default()
        },
        StandInParams::default(),
    );
    let mut t = 0;
    while t < 3000 * MS {
        h.command(HOVER, true);
        for _ in 0..(2 * MS / STEP_NS) {
            h.step();
        }
        t = h.t;
    }
    assert!(matches!(
        h.bridge.sequence(),
        Sequence::Failed(SequenceFailure::ArmNotAccepted { .. })
    ));
    assert!(h.bridge.operator_reset());
    assert!(!h.bridge.hands_off());
    h.run(h.t + 3000 * MS, HOVER, true, true);
    assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
}

#[test]
fn restarted_bridge_resumes_without_a_command_when_px4_is_still_armed_in_offboard() {
    let mut h = active();
    h.run(h.t + 500 * MS, HOVER, true, true);
    // The bridge process dies; 50 ms later its successor starts, hands-off.
    let last_old = *setpoint_times(&h).last().unwrap();
    let died = h.t;
    h.to_standin.clear();
    // The old bridge's heartbeat polls (`heartbeat_poll_hz`) are requests too.
    let requests_before = h.standin.stats().heartbeat_requests;
    h.bridge = Bridge::new(BridgeParams::default()).resuming();
    assert!(h.bridge.hands_off());
    h.run(died + 50 * MS, HOVER, true, false);
    let restart_t = h.t;
    h.run(restart_t + 2000 * MS, HOVER, true, true);
    // It asked for a heartbeat (PX4 sends HEARTBEAT at 1 Hz), got one at once, and
    // streamed again: no mode request, no arming.
    assert!(h.bridge.stats().heartbeat_requests_sent >= 1);
    assert_eq!(
        h.standin.stats().heartbeat_requests - requests_before,
        h.bridge.stats().heartbeat_requests_sent + h.bridge.stats().heartbeat_polls_sent
    );
    assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
    assert_eq!(h.bridge.stats().hands_off_engagements, 1);
    assert_eq!(mode_or_arm_requests_after(&h, died), vec![]);
    let first_new = setpoint_times(&h)
        .into_iter()
        .find(|t| *t > restart_t)
        .expect("setpoints again");
    let gap_ms = (first_new - last_old) as f64 * 1e-6;
    println!("setpoint gap across the restart: {gap_ms:.1} ms (simulated clock)");
    // Well inside COM_OF_LOSS_T: PX4 never entered its failsafe.
    assert!(gap_ms < 100.0, "{gap_ms} ms");
    assert_eq!(h.standin.stats().failsafes, 0);
    assert_eq!(h.standin.state().mode, Px4Mode::Offboard);
}

#[test]
fn restarted_bridge_stops_when_the_first_heartbeat_is_not_armed_in_offboard() {
    // PX4 disarmed in POSCTL (e.g. the pilot landed meanwhile).
    let mut h = Harness::new(BridgeParams::default(), StandInParams::default());
    h.bridge = Bridge::new(BridgeParams::default()).resuming();
    h.run(2000 * MS, HOVER, true, true);
    assert_eq!(
        h.bridge.sequence(),
        Sequence::Failed(SequenceFailure::NotResumable {
            armed: false,
            offboard: false
        })
    );
    assert!(setpoint_times(&h).is_empty());
    assert_eq!(mode_or_arm_requests_after(&h, 0), vec![]);
    assert!(!h.standin.state().armed);
}

#[test]
fn set_message_interval_for_heartbeat_is_refused_but_a_requested_heartbeat_is_sent_at_once() {
    let (mut s, mut c, t) = armed_offboard(StandInParams::default(), HOVERING);
    // MavlinkReceiver::set_message_interval: HEARTBEAT (id 0) is an error → FAILED.
    let ask = codec::set_message_interval_command(1, 1, codec::HEARTBEAT_ID, 20_000.0, 0);
    assert_eq!(
        c.command(&mut s, t, &ask),
        Some(MavResult::MAV_RESULT_FAILED)
    );
    assert_eq!(s.stats().heartbeat_interval_refused, 1);
    // MAV_CMD_REQUEST_MESSAGE(HEARTBEAT): accepted, and the heartbeat leaves with the
    // next mavlink loop (1.5 ms), not the 1 Hz schedule.
    let t_req = t + 100 * MS;
    s.tick(t_req);
    let req = codec::request_message_command(1, 1, codec::HEARTBEAT_ID, 0);
    c.send(&mut s, t_req, &req);
    let mut t = t_req;
    let mut heartbeat_at = None;
    while heartbeat_at.is_none() && t < t_req + 500 * MS {
        let out = s.tick(t).as_bytes().to_vec();
        if c.spy
            .frames(&out)
            .any(|f| matches!(f.msg, MavMessage::HEARTBEAT(_)))
        {
            heartbeat_at = Some(t);
        }
        t += MS / 2;
    }
    let sent_at = heartbeat_at.expect("a heartbeat after the request");
    assert!(
        sent_at <= t_req + incline_bridge::standin::MAVLINK_LOOP_NS,
        "requested at {t_req}, sent at {sent_at}"
    );
}

#[test]
fn pilot_takeover_is_seen_within_one_heartbeat_poll_instead_of_the_1_hz_heartbeat() {
    for (poll_hz, bound_ms) in [(50.0, 20 + 2 + 2), (0.0, 1000 + 2 + 2)] {
        let params = BridgeParams {
            heartbeat_poll_hz: poll_hz,
            ..BridgeParams::default()
        };
        let mut h = Harness::new(params, StandInParams::default());
        h.run(1500 * MS, HOVER, true, true);
        assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
        // Switch at a time that is not on the 1 Hz heartbeat's schedule.
        h.run(2300 * MS + 7 * MS, HOVER, true, true);
        let switch_t = h.t;
        h.standin.pilot_set_mode(switch_t, Px4Mode::Posctl);
        h.run(switch_t + 2000 * MS, HOVER, true, true);
        let seen = first_heartbeat(&h, switch_t, |m, _| m == Px4Mode::Posctl.custom_mode())
            .expect("a heartbeat showing POSCTL");
        let last_sp = setpoint_times(&h)
            .into_iter()
            .rfind(|t| *t >= switch_t)
            .unwrap_or(switch_t);
        // Poll period + the 1.5 ms mavlink loop + both link latencies; then the
        // setpoints stop within one controller period (plus the one on its way).
        let seen_after = seen - switch_t;
        assert!(
            seen_after <= bound_ms * MS,
            "poll {poll_hz} Hz: seen {} ms after the switch",
            seen_after / MS
        );
        assert!(last_sp <= seen + 2 * MS + harness::LATENCY_NS);
        println!(
            "heartbeat poll {poll_hz} Hz: takeover seen {:.1} ms after the switch, last setpoint {:.1} ms after it (simulated clock)",
            seen_after as f64 / MS as f64,
            last_sp.saturating_sub(switch_t) as f64 / MS as f64
        );
        assert_eq!(h.bridge.stats().takeovers, 1);
        if poll_hz > 0.0 {
            assert!(h.bridge.stats().heartbeat_polls_sent > 0);
        } else {
            assert_eq!(h.bridge.stats().heartbeat_polls_sent, 0);
        }
    }
}
