//! The DDS bridge against the PX4 ≥ 1.15 stand-in on a simulated clock, through their
//! CDR bytes (no sockets): the OFFBOARD/arm sequence, the offboard-loss failsafe when
//! the stand-in stops hearing OffboardControlMode, never re-engaging without an
//! operator reset, the timestamp clock, and the IMU path.

use incline_bridge::dds::link::{DdsBridge, DdsBridgeParams, DdsIn, DdsOut};
use incline_bridge::dds::msgs::{OffboardControlMode, VehicleCommand, VehicleStatus};
use incline_bridge::dds::standin::{DdsStandIn, DdsStandInParams, StandInIn, StandInOut};
use incline_bridge::dds::thrust::ThrustModel;
use incline_bridge::link::{KillMethod, Sequence, SequenceFailure};
use incline_bridge::map::{ThrottleCurve, ThrottleMap};
use incline_runtime::msg::{Header, ImuSample, MotorCommand};
use incline_sim::battery::BatteryParams;

const DT_NS: u64 = 2_000_000;
/// The Agent host's clock (Unix µs-ish) minus the sim clock.
const AGENT_OFFSET_NS: i64 = 1_700_000_000_000_000_000;

fn thrust() -> ThrustModel {
    ThrustModel {
        thr_mdl_fac: 0.6,
        esc: ThrottleMap {
            curve: ThrottleCurve::Linear,
            ..ThrottleMap::default()
        },
    }
}

/// Which messages cross the link.
#[derive(Clone, Copy)]
struct LinkFilter {
    drop_offboard_mode: bool,
    /// vehicle_status from the stand-in does not reach the bridge.
    drop_status: bool,
}

struct Rig {
    b: DdsBridge,
    s: DdsStandIn,
    t: u64,
    buf: Vec<u8>,
    filter: LinkFilter,
    /// Per tick: (t, what the bridge published).
    sent: Vec<(u64, DdsOut)>,
    first_offboard_ns: Option<u64>,
}

impl Rig {
    fn new(bridge_offset_ns: i64) -> Self {
        Self::with_clocks(Some(bridge_offset_ns), AGENT_OFFSET_NS)
    }

    /// `bridge_offset_ns`: what the process tells the bridge (`None`: estimate);
    /// `wire_offset_ns`: the DDS clock minus PX4's (0 = `UXRCE_DDS_SYNCT = 0`).
    fn with_clocks(bridge_offset_ns: Option<i64>, wire_offset_ns: i64) -> Self {
        Self::with_params(
            DdsBridgeParams {
                thrust: thrust(),
                ..DdsBridgeParams::default()
            },
            bridge_offset_ns,
            wire_offset_ns,
        )
    }

    fn with_params(p: DdsBridgeParams, bridge_offset_ns: Option<i64>, wire_offset_ns: i64) -> Self {
        let mut b = DdsBridge::new(p);
        if let Some(o) = bridge_offset_ns {
            b.set_clock_offset_ns(o);
        }
        // An ideal supply: these tests check the thrust model's round trip (the
        // battery's sag and its compensation: `battery_sag_is_compensated...`).
        let s = DdsStandIn::new(DdsStandInParams {
            thrust: thrust(),
            dds_clock_offset_ns: wire_offset_ns,
            battery: BatteryParams {
                enabled: false,
                ..BatteryParams::default()
            },
            ..DdsStandInParams::default()
        });
        Self {
            b,
            s,
            t: 1_000_000_000,
            buf: Vec::new(),
            filter: LinkFilter {
                drop_offboard_mode: false,
                drop_status: false,
            },
            sent: Vec::new(),
            first_offboard_ns: None,
        }
    }

    /// One 2 ms step; `cmd`: the controller's command this step, if any.
    fn step(&mut self, cmd: Option<[f64; 4]>) {
        let t = self.t;
        if let Some(w) = cmd {
            let c = MotorCommand {
                header: Header {
                    sample_time_ns: t - 500_000,
                    publish_time_ns: t,
                    seq: t / DT_NS,
                },
                rotor_speed_radps: w,
                armed: 1,
                ..MotorCommand::default()
            };
            self.b.on_motor_command(t, &c);
        }
        let outs: Vec<DdsOut> = self.b.tick(t).to_vec();
        for o in outs {
            self.sent.push((t, o));
            let which = match o {
                DdsOut::ActuatorMotors(_) => StandInIn::ActuatorMotors,
                DdsOut::OffboardControlMode(_) if self.filter.drop_offboard_mode => continue,
                DdsOut::OffboardControlMode(_) => StandInIn::OffboardControlMode,
                DdsOut::VehicleCommand(_) => StandInIn::VehicleCommand,
            };
            self.buf.clear();
            o.encode_body(&mut self.buf);
            self.s.on_bytes(t, which, &self.buf);
        }
        let souts: Vec<StandInOut> = self.s.tick(t).to_vec();
        for o in souts {
            let which = match o {
                StandInOut::VehicleStatus(_) if self.filter.drop_status => continue,
                StandInOut::VehicleStatus(_) => DdsIn::VehicleStatus,
                StandInOut::SensorCombined(_) => DdsIn::SensorCombined,
                StandInOut::VehicleCommandAck(_) => DdsIn::VehicleCommandAck,
                StandInOut::TimesyncStatus(_) => DdsIn::TimesyncStatus,
                StandInOut::BatteryStatus(..) => DdsIn::BatteryStatus,
            };
            self.buf.clear();
            o.encode_body(&mut self.buf);
            self.b.on_bytes(t, which, &self.buf);
        }
        if self.first_offboard_ns.is_none()
            && self.s.nav_state() == VehicleStatus::NAVIGATION_STATE_OFFBOARD
        {
            self.first_offboard_ns = Some(t);
        }
        self.t += DT_NS;
    }

    fn run(&mut self, seconds: f64, cmd: Option<[f64; 4]>) {
        let n = (seconds * 1e9 / DT_NS as f64).round() as u64;
        for _ in 0..n {
            self.step(cmd);
        }
    }

    fn count_since(&self, t0: u64, pred: impl Fn(&DdsOut) -> bool) -> usize {
        self.sent
            .iter()
            .filter(|(t, o)| *t >= t0 && pred(o))
            .count()
    }
}

const W: [f64; 4] = [520.0, 540.0, 560.0, 580.0];

fn is_motors(o: &DdsOut) -> bool {
    matches!(o, DdsOut::ActuatorMotors(_))
}
fn is_ocm(o: &DdsOut) -> bool {
    matches!(o, DdsOut::OffboardControlMode(_))
}

#[test]
fn sequence_reaches_active_and_the_plant_gets_the_commanded_speeds() {
    let mut r = Rig::new(AGENT_OFFSET_NS);
    r.run(3.0, Some(W));
    assert!(
        matches!(r.b.sequence(), Sequence::Active { .. }),
        "{:?}",
        r.b.sequence()
    );
    assert!(r.s.armed());
    assert_eq!(r.s.nav_state(), VehicleStatus::NAVIGATION_STATE_OFFBOARD);
    let got = r.s.rotor_command().unwrap();
    for (g, w) in got.iter().zip(W) {
        assert!((g - w).abs() < 0.05, "{got:?} vs {W:?}");
    }
    // No ActuatorMotors before PX4 showed OFFBOARD; OFFBOARD only after streaming.
    let first_motors = r.sent.iter().find(|(_, o)| is_motors(o)).unwrap().0;
    let first_ocm = r.sent.iter().find(|(_, o)| is_ocm(o)).unwrap().0;
    let offboard_at = r.first_offboard_ns.unwrap();
    assert!(
        first_motors > offboard_at,
        "{first_motors} <= {offboard_at}"
    );
    assert!(offboard_at - first_ocm >= 1_000_000_000);
    // Every command carries from_external and the PX4 OFFBOARD request values.
    let cmds: Vec<VehicleCommand> = r
        .sent
        .iter()
        .filter_map(|(_, o)| match o {
            DdsOut::VehicleCommand(c) => Some(*c),
            _ => None,
        })
        .collect();
    assert_eq!(cmds.len(), 2, "{cmds:?}");
    assert_eq!(
        (cmds[0].command, cmds[0].param1, cmds[0].param2),
        (176, 1.0, 6.0)
    );
    assert_eq!((cmds[1].command, cmds[1].param1), (400, 1.0));
    assert!(cmds.iter().all(|c| c.from_external));
    // OffboardControlMode at 10 Hz, ActuatorMotors at the command rate, over the last second.
    let t0 = r.t - 1_000_000_000;
    let ocm = r.count_since(t0, is_ocm);
    assert!((9..=11).contains(&ocm), "{ocm}");
    assert_eq!(r.count_since(t0, is_motors), 500);
    // Timestamps are on the Agent's clock: within a tick of now.
    let (t_last, last) = *r.sent.iter().rev().find(|(_, o)| is_motors(o)).unwrap();
    if let DdsOut::ActuatorMotors(m) = last {
        let want_us = ((t_last as i64 + AGENT_OFFSET_NS) / 1000) as u64;
        assert_eq!(m.timestamp, want_us);
        assert!(
            m.control[4..].iter().all(|c| c.is_nan()),
            "unused motors stopped"
        );
    }
}

#[test]
fn offboard_loss_fails_safe_after_com_of_loss_t_and_the_bridge_never_reengages() {
    let mut r = Rig::new(AGENT_OFFSET_NS);
    r.run(3.0, Some(W));
    assert!(matches!(r.b.sequence(), Sequence::Active { .. }));
    // The stand-in stops hearing OffboardControlMode; ActuatorMotors still arrive.
    r.filter.drop_offboard_mode = true;
    let cut = r.t;
    let last_heard = r
        .sent
        .iter()
        .rev()
        .find(|(_, o)| is_ocm(o))
        .map(|(t, _)| *t)
        .unwrap();
    r.run(2.0, Some(W));
    let fs = r.s.last_failsafe().expect("failsafe engaged");
    let loss_t_ns = (DdsStandInParams::default().offboard_loss_timeout_s * 1e9) as u64;
    let after = fs.engaged_ns - last_heard;
    assert!(
        after > loss_t_ns && after <= loss_t_ns + DT_NS,
        "engaged {after} ns after the last OffboardControlMode (COM_OF_LOSS_T {loss_t_ns})"
    );
    assert!(fs.engaged_ns > cut);
    assert_eq!(r.s.nav_state(), VehicleStatus::NAVIGATION_STATE_AUTO_LAND);
    assert_eq!(
        r.b.sequence(),
        Sequence::Failed(SequenceFailure::AutopilotLeftOffboard)
    );
    // Once Failed: no ActuatorMotors, no OffboardControlMode, no VehicleCommand for 3 s
    // of fresh commands asking for armed motors.
    let t_fail = r.t;
    r.filter.drop_offboard_mode = false;
    r.run(3.0, Some(W));
    assert_eq!(r.count_since(t_fail, |_| true), 0);
    assert_eq!(r.s.nav_state(), VehicleStatus::NAVIGATION_STATE_AUTO_LAND);
    // The operator's reset does not hand the motors back: hands-off, PX4 is not
    // armed in OFFBOARD, so nothing is published (no OffboardControlMode that would
    // return PX4 to OFFBOARD, no mode request, no arm) for 3 s of fresh commands.
    assert!(r.b.operator_reset());
    assert!(r.b.hands_off());
    let t_reset = r.t;
    r.run(3.0, Some(W));
    assert_eq!(r.count_since(t_reset, |_| true), 0);
    assert_eq!(r.b.sequence(), Sequence::Idle);
    assert_eq!(r.s.nav_state(), VehicleStatus::NAVIGATION_STATE_AUTO_LAND);
    assert_eq!(r.b.stats().takeovers, 1);
    assert_eq!(r.b.stats().operator_resets, 1);
    assert_eq!(r.b.stats().hands_off_engagements, 0);
    // A second reset has nothing to reset.
    assert!(!r.b.operator_reset());
    assert_eq!(r.b.stats().operator_resets_ignored, 1);
}

#[test]
fn operator_kill_sends_the_forced_disarm_until_px4_disarms_and_a_reset_stays_hands_off() {
    let mut r = Rig::new(AGENT_OFFSET_NS);
    r.run(3.0, Some(W));
    assert!(matches!(r.b.sequence(), Sequence::Active { .. }));
    let t_kill = r.t;
    r.b.kill(t_kill, KillMethod::ForcedDisarm);
    // A reset before PX4 carried the kill out is ignored: the kill goes on.
    assert!(!r.b.operator_reset());
    assert_eq!(r.b.stats().operator_resets_ignored, 1);
    r.run(1.0, Some(W));
    assert!(!r.s.armed(), "PX4 still armed after the kill");
    assert_eq!(
        r.b.sequence(),
        Sequence::Failed(SequenceFailure::Killed {
            method: KillMethod::ForcedDisarm,
            acknowledged: true
        })
    );
    // Only the kill crossed the link after it: VehicleCommand 400, param1 0,
    // param2 21196 (forced), sent once (acknowledged at once), no ActuatorMotors and
    // no OffboardControlMode.
    let after: Vec<DdsOut> = r
        .sent
        .iter()
        .filter(|(t, _)| *t >= t_kill)
        .map(|(_, o)| *o)
        .collect();
    assert_eq!(after.len(), 1, "{after:?}");
    let DdsOut::VehicleCommand(c) = after[0] else {
        panic!("{after:?}")
    };
    assert_eq!((c.command, c.param1, c.param2), (400, 0.0, 21196.0));
    assert_eq!(r.b.stats().kills, 1);
    assert_eq!(r.b.stats().kill_commands_sent, 1);
    // The reset after a kill is hands-off: PX4 is disarmed, so nothing is
    // published and nothing armed for 2 s of fresh commands asking for the motors.
    assert!(r.b.operator_reset());
    assert!(r.b.hands_off());
    let t_reset = r.t;
    r.run(2.0, Some(W));
    assert_eq!(r.count_since(t_reset, |_| true), 0);
    assert!(!r.s.armed());
}

#[test]
fn operator_kill_by_flight_termination_stops_the_motors_for_good() {
    let mut r = Rig::new(AGENT_OFFSET_NS);
    r.run(3.0, Some(W));
    assert!(matches!(r.b.sequence(), Sequence::Active { .. }));
    assert!(r.s.rotor_command().is_some());
    let t_kill = r.t;
    r.b.kill(t_kill, KillMethod::FlightTermination);
    r.run(1.0, Some(W));
    // VehicleCommand 185, param1 = 1, once (acknowledged at once), nothing else.
    let after: Vec<DdsOut> = r
        .sent
        .iter()
        .filter(|(t, _)| *t >= t_kill)
        .map(|(_, o)| *o)
        .collect();
    assert_eq!(after.len(), 1, "{after:?}");
    let DdsOut::VehicleCommand(c) = after[0] else {
        panic!("{after:?}")
    };
    assert_eq!((c.command, c.param1), (185, 1.0));
    assert_eq!(
        r.b.sequence(),
        Sequence::Failed(SequenceFailure::Killed {
            method: KillMethod::FlightTermination,
            acknowledged: true
        })
    );
    assert!(r.s.terminated());
    assert_eq!(r.s.rotor_command(), None);
    assert_eq!(r.b.stats().kill_commands_sent, 1);
    // Still armed (termination does not disarm), but without OffboardControlMode
    // PX4's offboard-loss failsafe left OFFBOARD: the hands-off reset publishes
    // nothing, and the motors stay stopped.
    assert!(r.s.armed());
    assert_eq!(r.s.nav_state(), VehicleStatus::NAVIGATION_STATE_AUTO_LAND);
    assert!(r.b.operator_reset());
    let t_reset = r.t;
    r.run(2.0, Some(W));
    assert_eq!(r.count_since(t_reset, |_| true), 0);
    assert_eq!(r.b.stats().hands_off_engagements, 0);
    assert_eq!(r.s.rotor_command(), None);
}

#[test]
fn a_reset_right_after_the_kill_ack_does_not_engage_on_the_last_armed_status() {
    let mut r = Rig::new(AGENT_OFFSET_NS);
    r.run(3.0, Some(W));
    assert!(matches!(r.b.sequence(), Sequence::Active { .. }));
    // PX4's ack arrives, its vehicle_status saying disarmed not yet: the bridge's
    // last status still says armed in OFFBOARD.
    r.filter.drop_status = true;
    let t_kill = r.t;
    r.b.kill(t_kill, KillMethod::ForcedDisarm);
    r.run(0.1, Some(W));
    assert!(!r.s.armed());
    assert!(r.b.view().armed() && r.b.view().offboard());
    assert_eq!(
        r.b.sequence(),
        Sequence::Failed(SequenceFailure::Killed {
            method: KillMethod::ForcedDisarm,
            acknowledged: true
        })
    );
    // The reset now: hands-off engagement waits for a vehicle_status received after
    // it, which says disarmed: nothing is published, nothing engaged, no takeover.
    assert!(r.b.operator_reset());
    let t_reset = r.t;
    r.run(0.2, Some(W));
    assert_eq!(r.count_since(t_reset, |_| true), 0);
    r.filter.drop_status = false;
    r.run(2.0, Some(W));
    assert_eq!(r.count_since(t_reset, |_| true), 0);
    assert_eq!(r.b.stats().hands_off_engagements, 0);
    assert_eq!(r.b.stats().takeovers, 0);
    assert_eq!(r.b.sequence(), Sequence::Idle);
}

/// A ground station's command to the stand-in (not the bridge's).
fn gcs(command: u32, param1: f32, param2: f32) -> VehicleCommand {
    VehicleCommand {
        command,
        param1,
        param2,
        target_system: 1,
        target_component: 1,
        source_system: 255,
        source_component: 190,
        from_external: true,
        ..VehicleCommand::default()
    }
}

#[test]
fn without_auto_arm_a_kill_stops_both_streams_and_a_reset_stays_hands_off_until_someone_else_engages(
) {
    // auto_arm = false: someone else switches PX4 to OFFBOARD and arms; the bridge
    // streams OffboardControlMode from Idle and ActuatorMotors while OFFBOARD.
    let mut r = Rig::with_params(
        DdsBridgeParams {
            thrust: thrust(),
            auto_arm: false,
            ..DdsBridgeParams::default()
        },
        Some(AGENT_OFFSET_NS),
        AGENT_OFFSET_NS,
    );
    r.run(1.0, Some(W));
    let mode = gcs(
        VehicleCommand::DO_SET_MODE,
        1.0,
        VehicleCommand::MAIN_MODE_OFFBOARD,
    );
    r.s.on_vehicle_command(r.t, &mode);
    r.s.on_vehicle_command(r.t, &gcs(VehicleCommand::COMPONENT_ARM_DISARM, 1.0, 0.0));
    r.run(1.0, Some(W));
    assert!(r.s.armed());
    assert_eq!(r.s.nav_state(), VehicleStatus::NAVIGATION_STATE_OFFBOARD);
    let t_engaged = r.t - 500_000_000;
    assert!(r.count_since(t_engaged, is_motors) > 200);
    assert_eq!(r.b.sequence(), Sequence::Idle);

    // The kill: only the forced disarm after it, no ActuatorMotors, no
    // OffboardControlMode (the old rule went on streaming both without auto_arm).
    let t_kill = r.t;
    r.b.kill(t_kill, KillMethod::ForcedDisarm);
    r.run(1.0, Some(W));
    assert!(!r.s.armed(), "PX4 still armed after the kill");
    let after: Vec<DdsOut> = r
        .sent
        .iter()
        .filter(|(t, _)| *t >= t_kill)
        .map(|(_, o)| *o)
        .collect();
    assert_eq!(after.len(), 1, "{after:?}");
    let DdsOut::VehicleCommand(c) = after[0] else {
        panic!("{after:?}")
    };
    assert_eq!((c.command, c.param1, c.param2), (400, 0.0, 21196.0));
    assert_eq!(
        r.b.sequence(),
        Sequence::Failed(SequenceFailure::Killed {
            method: KillMethod::ForcedDisarm,
            acknowledged: true
        })
    );

    // The reset is hands-off: no OffboardControlMode from Idle (which would let a
    // stray OFFBOARD switch hand the motors back), nothing at all for 2 s.
    assert!(r.b.operator_reset());
    assert!(r.b.hands_off());
    let t_reset = r.t;
    r.run(2.0, Some(W));
    assert_eq!(r.count_since(t_reset, |_| true), 0);

    // Someone else streams OffboardControlMode, switches to OFFBOARD and arms: the
    // bridge engages (without a request of its own) and sends ActuatorMotors again.
    let t_other = r.t;
    let wire = |t: u64| t / 1000 + (AGENT_OFFSET_NS / 1000) as u64;
    for i in 0..500 {
        let ocm = OffboardControlMode::direct_actuator(wire(r.t));
        r.s.on_offboard_control_mode(r.t, &ocm);
        if i == 10 {
            r.s.on_vehicle_command(r.t, &mode);
            r.s.on_vehicle_command(r.t, &gcs(VehicleCommand::COMPONENT_ARM_DISARM, 1.0, 0.0));
        }
        r.step(Some(W));
    }
    assert!(r.s.armed());
    assert!(
        matches!(r.b.sequence(), Sequence::Active { .. }),
        "{:?}",
        r.b.sequence()
    );
    assert_eq!(r.b.stats().hands_off_engagements, 1);
    assert!(r.count_since(t_other, is_motors) > 400);
    assert_eq!(
        r.count_since(t_other, |o| matches!(o, DdsOut::VehicleCommand(_))),
        0
    );
}

#[test]
fn stale_commands_stop_both_streams_so_px4_fails_safe() {
    let mut r = Rig::new(AGENT_OFFSET_NS);
    r.run(3.0, Some(W));
    let t_stop = r.t;
    r.run(2.0, None);
    assert!(r.b.commands_stale());
    // Nothing after the watchdog (3 controller periods).
    assert_eq!(r.count_since(t_stop + 4 * DT_NS, |_| true), 0);
    assert!(r.s.last_failsafe().is_some());
    assert_eq!(
        r.b.sequence(),
        Sequence::Failed(SequenceFailure::AutopilotLeftOffboard)
    );
    r.run(2.0, Some(W));
    assert_eq!(r.count_since(t_stop + 4 * DT_NS, is_motors), 0);
}

#[test]
fn a_wrong_clock_gets_offboard_refused_and_no_motor_setpoint_is_ever_sent() {
    // The bridge believes the Agent clock 2 s behind: its OffboardControlMode looks
    // 2 s old to PX4 (COM_OF_LOSS_T 1 s).
    let mut r = Rig::new(AGENT_OFFSET_NS - 2_000_000_000);
    r.run(5.0, Some(W));
    assert_eq!(
        r.b.sequence(),
        Sequence::Failed(SequenceFailure::OffboardNotAccepted {
            last_result: Some(1)
        })
    );
    assert_eq!(r.count_since(0, is_motors), 0);
    assert!(!r.s.armed());
}

#[test]
fn a_disarm_by_someone_else_stops_the_motors_for_good() {
    let mut r = Rig::new(AGENT_OFFSET_NS);
    r.run(3.0, Some(W));
    let pilot = VehicleCommand {
        command: VehicleCommand::COMPONENT_ARM_DISARM,
        param1: 0.0,
        target_system: 1,
        target_component: 1,
        source_system: 255,
        source_component: 190,
        from_external: true,
        ..VehicleCommand::default()
    };
    r.s.on_vehicle_command(r.t, &pilot);
    r.run(0.5, Some(W));
    let t_fail = r.t;
    assert_eq!(
        r.b.sequence(),
        Sequence::Failed(SequenceFailure::AutopilotLeftOffboard)
    );
    r.run(3.0, Some(W));
    assert_eq!(r.count_since(t_fail, |_| true), 0);
    assert!(!r.s.armed());
}

#[test]
fn sensor_combined_becomes_an_imu_sample_on_our_clock() {
    let mut r = Rig::new(AGENT_OFFSET_NS);
    r.run(0.2, None);
    let imu = ImuSample {
        header: Header {
            sample_time_ns: r.t - 1_000_000,
            publish_time_ns: r.t,
            seq: 1,
        },
        gyro_body_radps: [0.125, -0.25, 0.5],
        accel_body_mps2: [0.5, -1.5, -9.75],
    };
    r.s.on_imu(r.t, &imu);
    let mut got = None;
    let t = r.t;
    for o in r.s.tick(t).to_vec() {
        if let StandInOut::SensorCombined(m) = o {
            let mut body = Vec::new();
            StandInOut::SensorCombined(m).encode_body(&mut body);
            got = r.b.on_bytes(t, DdsIn::SensorCombined, &body);
        }
    }
    let got = got.expect("an IMU sample");
    assert_eq!(got.gyro_body_radps, imu.gyro_body_radps);
    assert_eq!(got.accel_body_mps2, imu.accel_body_mps2);
    assert_eq!(got.header.sample_time_ns, imu.header.sample_time_ns);
    assert_eq!(got.header.publish_time_ns, t);
}

#[test]
fn without_agent_timesync_the_clock_is_estimated_from_px4_timestamps() {
    // UXRCE_DDS_SYNCT = 0: PX4 boot time on the wire, nothing told to the bridge.
    let mut r = Rig::with_clocks(None, 0);
    r.run(3.0, Some(W));
    assert!(
        matches!(r.b.sequence(), Sequence::Active { .. }),
        "{:?}",
        r.b.sequence()
    );
    let off = r.b.clock_offset_ns().unwrap();
    assert!((-1_000..=0).contains(&off), "estimated offset {off} ns");
    assert!(r
        .s
        .rotor_command()
        .is_some_and(|g| (g[0] - W[0]).abs() < 0.05));
}

#[test]
fn battery_sag_is_compensated_from_battery_status_and_not_without_it() {
    let hover = [386.0, 386.0, 390.0, 390.0];
    let mut errs = Vec::new();
    for compensate in [true, false] {
        let mut p = DdsBridgeParams {
            thrust: thrust(),
            ..DdsBridgeParams::default()
        };
        p.battery_compensation.enabled = compensate;
        let mut r = Rig::with_params(p, Some(AGENT_OFFSET_NS), AGENT_OFFSET_NS);
        r.s = DdsStandIn::new(DdsStandInParams {
            thrust: thrust(),
            dds_clock_offset_ns: AGENT_OFFSET_NS,
            ..DdsStandInParams::default()
        });
        assert!(r.s.params().battery.enabled, "on by default");
        r.run(4.0, Some(hover));
        assert!(matches!(r.b.sequence(), Sequence::Active { .. }));
        let got = r.s.rotor_command().unwrap();
        let err = got
            .iter()
            .zip(hover)
            .map(|(g, w)| ((g - w) / w).abs())
            .fold(0.0, f64::max);
        let c = r.b.compensation_stats();
        // battery_status at 10 Hz for 4 s, every one taken.
        assert!(r.s.stats().battery_status_sent >= 40);
        assert_eq!(c.voltage_reports, r.s.stats().battery_status_sent);
        assert_eq!(c.voltage_rejected, 0);
        let (_, heard) = r.b.battery_voltage().unwrap();
        assert!((heard - r.s.battery().voltage_v).abs() < 0.05);
        if compensate {
            assert!(c.compensated_setpoints > 500, "{c:?}");
        } else {
            assert_eq!(c.compensated_setpoints, 0);
        }
        errs.push(err);
    }
    eprintln!(
        "DDS hover speed error: {:.3} % compensated, {:.3} % not",
        errs[0] * 100.0,
        errs[1] * 100.0
    );
    assert!(errs[0] < 0.01, "{errs:?}");
    assert!(errs[1] > 0.02, "{errs:?}");
}

/// The first DO_SET_MODE(OFFBOARD) the bridge sent at or after `t0`, if any.
fn first_offboard_request_since(r: &Rig, t0: u64) -> Option<u64> {
    r.sent.iter().find_map(|(t, o)| match o {
        DdsOut::VehicleCommand(c) if *t >= t0 && c.command == 176 => Some(*t),
        _ => None,
    })
}

#[test]
fn a_command_gap_while_streaming_keeps_the_stream_and_only_a_long_one_restarts_it() {
    // A loaded machine: the controller misses 5 periods (10 ms) every 100 ms while the
    // bridge streams OffboardControlMode before asking for OFFBOARD. Each gap is stale
    // (command_timeout_s = 6 ms) but far shorter than COM_OF_LOSS_T: the stream keeps
    // its start and OFFBOARD is requested once the stream is offboard_stream_s old.
    let mut r = Rig::new(AGENT_OFFSET_NS);
    let t0 = r.t;
    let mut saw_gap_in_streaming = false;
    while r.t < t0 + 1_200_000_000 {
        for _ in 0..45 {
            r.step(Some(W));
        }
        for _ in 0..5 {
            r.step(None);
            if r.b.commands_stale() && matches!(r.b.sequence(), Sequence::Streaming { .. }) {
                saw_gap_in_streaming = true;
            }
        }
    }
    assert!(saw_gap_in_streaming, "the gaps must fall in the stream");
    let asked = first_offboard_request_since(&r, t0).expect("OFFBOARD requested");
    assert!(
        (t0 + 1_000_000_000..t0 + 1_050_000_000).contains(&asked),
        "OFFBOARD asked {} ms after the stream began",
        (asked - t0) / 1_000_000
    );

    // A gap as long as 90 % of COM_OF_LOSS_T before OFFBOARD: the stream starts over.
    let mut r = Rig::new(AGENT_OFFSET_NS);
    let t0 = r.t;
    r.run(0.4, Some(W));
    assert!(matches!(r.b.sequence(), Sequence::Streaming { .. }));
    r.run(0.9, None);
    assert_eq!(r.b.sequence(), Sequence::Idle);
    assert_eq!(first_offboard_request_since(&r, t0), None);
    let resumed = r.t;
    r.run(1.2, Some(W));
    let asked = first_offboard_request_since(&r, t0).expect("OFFBOARD requested");
    assert!(
        asked >= resumed + 1_000_000_000,
        "a new stream of offboard_stream_s before OFFBOARD: asked {} ms after resuming",
        (asked - resumed) / 1_000_000
    );
}
