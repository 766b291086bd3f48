//! The bridge against the stand-in, exchanging frames in memory on a simulated clock
//! (no sockets): OFFBOARD/arm sequence, setpoints reaching the rotors, the bridge's
//! stale-command watchdog and the stand-in's offboard-loss failsafe, with times.

mod harness;

use harness::{close, Harness, HOVER, LATENCY_NS, MS, STEP_NS};
use incline_bridge::codec::Px4Mode;
use incline_bridge::codec::{self, Decoder, SigningKey};
use incline_bridge::link::{
    Bridge, BridgeParams, CommandFailsafe, Inbound, Sequence, SequenceFailure,
};
use incline_bridge::standin::{OffboardLossAction, Px4Params, StandIn, StandInParams};
use incline_runtime::msg::{Header, ImuSample, MotorCommand};
use mavlink::dialects::common::{MavCmd, MavMessage, MavResult};

fn ideal_supply() -> incline_sim::battery::BatteryParams {
    incline_sim::battery::BatteryParams {
        enabled: false,
        ..Default::default()
    }
}

#[test]
fn bridge_arms_the_stand_in_in_offboard_and_speeds_reach_the_rotors() {
    // IMU_INTEG_RATE raised to 1 kHz, as the README asks for a 500 Hz HIGHRES_IMU.
    // An ideal supply: this checks the map's round trip (tests/battery.rs the sag).
    let sp = StandInParams {
        px4: Px4Params {
            IMU_INTEG_RATE: 1000.0,
            ..Px4Params::default()
        },
        battery: ideal_supply(),
        ..StandInParams::default()
    };
    let mut h = Harness::new(BridgeParams::default(), sp);
    h.run(500 * MS, HOVER, true, true);
    // Streaming for offboard_stream_s = 1 s first: not yet armed.
    assert!(matches!(h.bridge.sequence(), Sequence::Streaming { .. }));
    assert!(!h.standin.state().armed);
    assert_eq!(h.standin.rotor_command(), None);
    h.run(1200 * MS, HOVER, true, true);
    assert!(
        matches!(h.bridge.sequence(), Sequence::Active { .. }),
        "{:?}",
        h.bridge.sequence()
    );
    let s = h.standin.state();
    assert!(s.armed);
    assert_eq!(s.mode, Px4Mode::Offboard);
    let w = h.standin.rotor_command().expect("armed");
    assert!(close(w, HOVER, 1e-3 * 604.0), "{w:?}");
    // The stand-in got DO_SET_MODE before the arm command, and only after 1 s.
    let first = |id: u32| {
        h.seen_by_standin
            .iter()
            .find(|(_, m)| *m == id)
            .map(|(t, _)| *t)
    };
    assert!(first(76).is_some(), "a COMMAND_LONG");
    let set_mode_t = h
        .msgs_to_standin
        .iter()
        .find(|(_, m)| matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_MODE))
        .map(|(t, _)| *t)
        .expect("a DO_SET_MODE");
    assert!(set_mode_t >= 1000 * MS, "DO_SET_MODE at {set_mode_t}");
    // IMU came back as ImuSample with the plant's values and sample times.
    let imu: Vec<&ImuSample> = h
        .inbound
        .iter()
        .filter_map(|x| {
            if let Inbound::Imu(i) = x {
                Some(i)
            } else {
                None
            }
        })
        .collect();
    assert!(
        imu.len() > 500,
        "{} {:?} {}",
        imu.len(),
        h.standin.stats(),
        h.standin.imu_interval_ns()
    );
    let last = imu.last().unwrap();
    assert!((last.accel_body_mps2[2] + 9.81).abs() < 1e-5);
    assert!((last.gyro_body_radps[1] + 0.02).abs() < 1e-7);
    assert!(last.header.sample_time_ns <= last.header.publish_time_ns);
    // TIMESYNC measured the in-memory round trip (2 × latency).
    assert_eq!(h.bridge.timesync_rtt_ns(), Some(2 * LATENCY_NS));
    // The bridge's view of the autopilot follows its 1 Hz heartbeat.
    h.run(2100 * MS, HOVER, true, true);
    let st = h.bridge.status(h.t);
    assert_eq!((st.armed, st.offboard, st.link_lost), (1, 1, 0));
    assert_eq!(st.custom_mode, 6 << 16);
    assert_eq!(st.frames_dropped, 0);
}

#[test]
fn watchdog_stops_forwarding_and_the_lenient_stand_in_failsafe_engages_after_its_timeout() {
    let mut h = Harness::new(BridgeParams::default(), StandInParams::lenient());
    h.run(1500 * MS, HOVER, true, true);
    assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
    let last_cmd_t = h.t - STEP_NS - (h.t - STEP_NS) % (2 * MS);
    // The controller dies.
    h.run(2500 * MS, HOVER, true, false);
    let stale_t = h.bridge.stale_since_ns().expect("watchdog engaged");
    let timeout = 6 * MS;
    assert!(
        stale_t > last_cmd_t + timeout && stale_t <= last_cmd_t + timeout + STEP_NS,
        "stale at {stale_t}"
    );
    // No setpoint reached the stand-in after the watchdog (allow the one in flight).
    let late = h
        .seen_by_standin
        .iter()
        .filter(|(t, id)| *id == 139 && *t > stale_t + LATENCY_NS)
        .count();
    assert_eq!(late, 0);
    // The stand-in's failsafe engaged 0.5 s after the last setpoint it received.
    let fs = h.standin.state().last_failsafe.expect("failsafe engaged");
    let loss = fs.engaged_ns - fs.last_setpoint_ns;
    assert!(
        loss > 500 * MS && loss <= 500 * MS + STEP_NS,
        "after {loss} ns"
    );
    assert!(fs.last_setpoint_ns <= last_cmd_t + LATENCY_NS);
    assert_eq!(fs.action, OffboardLossAction::Descend);
    assert_eq!(h.standin.state().mode, Px4Mode::AutoLand);
    let w = h.standin.rotor_command().expect("descending, still armed");
    let descend = h.standin.params().map.speed(0.35);
    assert!(close(w, [descend; 4], 1e-9));
    // Its next heartbeat shows it out of offboard: the bridge reports the failure.
    assert_eq!(
        h.bridge.sequence(),
        Sequence::Failed(SequenceFailure::AutopilotLeftOffboard)
    );
}

#[test]
fn short_controller_stall_is_bridged_without_failsafe() {
    let mut h = Harness::new(BridgeParams::default(), StandInParams::default());
    h.run(1500 * MS, HOVER, true, true);
    h.run(1600 * MS, HOVER, true, false); // 100 ms stall
    assert!(h.bridge.commands_stale());
    h.run(2000 * MS, HOVER, true, true);
    assert!(!h.bridge.commands_stale());
    assert_eq!(h.bridge.stats().stale_events, 1);
    assert!(h.standin.state().last_failsafe.is_none());
    assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
}

#[test]
fn a_command_gap_while_streaming_keeps_the_stream_and_only_a_long_one_restarts_it() {
    let set_modes = |h: &Harness| -> Vec<u64> {
        h.msgs_to_standin
            .iter()
            .filter(|(_, m)| matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_MODE))
            .map(|(t, _)| *t)
            .collect()
    };
    // A 10 ms gap every 100 ms (stale after 6 ms each time), as a loaded machine
    // delays the controller: the stream begun with the first command goes on.
    let mut h = Harness::new(BridgeParams::default(), StandInParams::default());
    while h.t < 1000 * MS {
        let t0 = h.t;
        h.run(t0 + 90 * MS, HOVER, true, true);
        assert_eq!(h.bridge.sequence(), Sequence::Streaming { since_ns: 0 });
        h.run(t0 + 100 * MS, HOVER, true, false);
        assert!(h.bridge.commands_stale());
        assert_eq!(h.bridge.sequence(), Sequence::Streaming { since_ns: 0 });
    }
    assert_eq!(h.t, 1000 * MS);
    assert_eq!(h.bridge.stats().stale_events, 10);
    // Due at 1000 ms but stale from 994.5 ms (the last command at 988 ms): nothing was
    // requested; the first fresh command (at 1000 ms) asks for OFFBOARD.
    assert!(set_modes(&h).is_empty(), "{:?}", set_modes(&h));
    h.run(1300 * MS, HOVER, true, true);
    let first = set_modes(&h)[0];
    // (Sent on the tick after the one that left the stream, received a latency later.)
    assert!(
        first <= 1000 * MS + STEP_NS + LATENCY_NS,
        "DO_SET_MODE at {first}"
    );
    assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
    assert!(h.standin.state().armed);

    // A gap as long as 80 % of COM_OF_LOSS_T (1 s) ends the stream: idle, then a new
    // stream of its own full length.
    let mut h = Harness::new(BridgeParams::default(), StandInParams::default());
    h.run(500 * MS, HOVER, true, true);
    let last_cmd_t = 498 * MS;
    h.run(last_cmd_t + 798 * MS, HOVER, true, false);
    assert_eq!(h.bridge.sequence(), Sequence::Streaming { since_ns: 0 });
    h.run(1400 * MS, HOVER, true, false);
    assert_eq!(h.bridge.sequence(), Sequence::Idle);
    h.run(1402 * MS, HOVER, true, true);
    assert_eq!(
        h.bridge.sequence(),
        Sequence::Streaming {
            since_ns: 1400 * MS
        }
    );
    h.run(2600 * MS, HOVER, true, true);
    let first = set_modes(&h)[0];
    assert!(
        (2400 * MS..=2400 * MS + STEP_NS + LATENCY_NS).contains(&first),
        "DO_SET_MODE at {first}"
    );
    assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
}

#[test]
fn disarm_action_stops_the_rotors() {
    let sp = StandInParams {
        offboard_loss_action: OffboardLossAction::Disarm,
        ..StandInParams::lenient()
    };
    let mut h = Harness::new(BridgeParams::default(), sp);
    h.run(1500 * MS, HOVER, true, true);
    h.run(2200 * MS, HOVER, true, false);
    assert!(!h.standin.state().armed);
    assert_eq!(h.standin.rotor_command(), None);
}

#[test]
fn motor_command_disarmed_disarms_the_lenient_autopilot() {
    let mut h = Harness::new(BridgeParams::default(), StandInParams::lenient());
    h.run(1500 * MS, HOVER, true, true);
    h.run(1700 * MS, HOVER, false, true);
    assert_eq!(h.bridge.sequence(), Sequence::Idle);
    assert!(!h.standin.state().armed);
    assert_eq!(h.standin.rotor_command(), None);
    // And arming again works (takeoff after landing).
    h.run(3000 * MS, HOVER, true, true);
    assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
    assert!(h.standin.state().armed);
}

#[test]
fn send_idle_failsafe_streams_idle_setpoints() {
    let bp = BridgeParams {
        command_failsafe: CommandFailsafe::SendIdle,
        ..BridgeParams::default()
    };
    // An ideal supply: idle is the map's idle speed (with a battery it sags too).
    let sp = StandInParams {
        battery: ideal_supply(),
        ..StandInParams::default()
    };
    let mut h = Harness::new(bp, sp);
    h.run(1500 * MS, HOVER, true, true);
    h.run(2500 * MS, HOVER, true, false);
    // Idle setpoints keep the stand-in in offboard, at idle speed.
    assert!(h.standin.state().last_failsafe.is_none());
    assert!(h.bridge.stats().failsafe_setpoints_sent > 400);
    let idle = h.standin.params().map.speed(0.0);
    assert!(close(h.standin.rotor_command().unwrap(), [idle; 4], 1e-3));
}

#[test]
fn stand_in_refuses_offboard_without_a_setpoint_stream() {
    let mut s = StandIn::new(StandInParams::default());
    let mut enc = codec::Encoder::new(1, 191);
    let mut buf = [0u8; codec::MAX_FRAME_LEN];
    let n = enc
        .encode(
            &codec::set_mode_command(1, 1, Px4Mode::Offboard, 0),
            0,
            &mut buf,
        )
        .unwrap();
    s.on_datagram(0, &buf[..n]);
    let out = s.tick(0);
    let mut d = Decoder::new();
    let acks: Vec<MavResult> = d
        .frames(out.as_bytes())
        .filter_map(|f| {
            if let MavMessage::COMMAND_ACK(a) = f.msg {
                Some(a.result)
            } else {
                None
            }
        })
        .collect();
    assert_eq!(acks, vec![MavResult::MAV_RESULT_TEMPORARILY_REJECTED]);
    assert_eq!(s.state().mode, Px4Mode::Posctl);
}

#[test]
fn setpoints_are_ignored_unless_armed_in_offboard_lenient() {
    let mut s = StandIn::new(StandInParams::lenient());
    let mut enc = codec::Encoder::new(1, 191);
    let mut buf = [0u8; codec::MAX_FRAME_LEN];
    let n = enc
        .encode(
            &codec::actuator_control_target(0, 1, 1, [0.5; 4]),
            0,
            &mut buf,
        )
        .unwrap();
    s.on_datagram(0, &buf[..n]);
    assert_eq!(s.stats().setpoints_ignored, 1);
    assert_eq!(s.rotor_command(), None);
    // Armed but in POSCTL: idle, not the setpoint.
    let n = enc
        .encode(&codec::arm_command(1, 1, true, 0), 0, &mut buf)
        .unwrap();
    s.on_datagram(MS, &buf[..n]);
    let n = enc
        .encode(
            &codec::actuator_control_target(0, 1, 1, [0.5; 4]),
            0,
            &mut buf,
        )
        .unwrap();
    s.on_datagram(2 * MS, &buf[..n]);
    let idle = s.params().map.speed(0.0);
    assert_eq!(s.rotor_command(), Some([idle; 4]));
}

#[test]
fn stand_in_ignores_frames_from_other_systems() {
    let mut s = StandIn::new(StandInParams::default());
    let mut enc = codec::Encoder::new(7, 191);
    let mut buf = [0u8; codec::MAX_FRAME_LEN];
    let n = enc
        .encode(&codec::arm_command(1, 1, true, 0), 0, &mut buf)
        .unwrap();
    s.on_datagram(0, &buf[..n]);
    assert!(!s.state().armed);
    assert_eq!(s.stats().wrong_system_frames, 1);
}

#[test]
fn sequence_fails_after_the_retry_limit_when_nothing_acknowledges() {
    // An autopilot that only sends heartbeats.
    let mut b = Bridge::new(BridgeParams::default());
    let mut ap = codec::Encoder::new(1, 1);
    let mut buf = [0u8; codec::MAX_FRAME_LEN];
    let mut spy = Decoder::new();
    let mut set_mode_times = Vec::new();
    let mut t = 0;
    while t < 4000 * MS {
        if t % (2 * MS) == 0 {
            let cmd = MotorCommand {
                rotor_speed_radps: HOVER,
                armed: 1,
                ..MotorCommand::default()
            };
            b.on_motor_command(t, &cmd);
        }
        if t % (1000 * MS) == 0 {
            let hb = codec::heartbeat_px4(
                Px4Mode::Posctl,
                false,
                mavlink::dialects::common::MavState::MAV_STATE_STANDBY,
            );
            let n = ap.encode(&hb, 0, &mut buf).unwrap();
            b.on_datagram(t, &buf[..n], |_| {});
        }
        let out = b.tick(t);
        for f in spy.frames(out.as_bytes()) {
            if let MavMessage::COMMAND_LONG(c) = &f.msg {
                if c.command == MavCmd::MAV_CMD_DO_SET_MODE {
                    set_mode_times.push((t, c.confirmation));
                }
            }
        }
        t += STEP_NS;
    }
    assert_eq!(
        b.sequence(),
        Sequence::Failed(SequenceFailure::OffboardNotAccepted { last_result: None })
    );
    assert_eq!(set_mode_times.len(), 5);
    let confirmations: Vec<u8> = set_mode_times.iter().map(|(_, c)| *c).collect();
    assert_eq!(confirmations, vec![0, 1, 2, 3, 4]);
    for w in set_mode_times.windows(2) {
        assert_eq!(w[1].0 - w[0].0, 200 * MS);
    }
    b.reset_sequence();
    assert_eq!(b.sequence(), Sequence::Idle);
}

#[test]
fn signed_link_arms_with_the_same_key_and_not_with_another() {
    let key = SigningKey::new([0x42; 32]);
    let bridge = Bridge::new(BridgeParams::default()).with_signing(key.clone(), 0);
    let standin = StandIn::new(StandInParams::default()).with_signing(key, 0, 0);
    let mut h = Harness::with(bridge, standin);
    h.run(1500 * MS, HOVER, true, true);
    assert!(matches!(h.bridge.sequence(), Sequence::Active { .. }));
    assert_eq!(h.bridge.decode_stats().malformed(), 0);

    let bridge = Bridge::new(BridgeParams::default()).with_signing(SigningKey::new([1; 32]), 0);
    // The lenient stand-in streams every IMU sample (signing is under test here).
    let standin =
        StandIn::new(StandInParams::lenient()).with_signing(SigningKey::new([2; 32]), 0, 0);
    let mut h = Harness::with(bridge, standin);
    h.run(1500 * MS, HOVER, true, true);
    assert!(!matches!(h.bridge.sequence(), Sequence::Active { .. }));
    assert!(!h.standin.state().armed);
    assert!(h.standin.decode_stats().bad_signature > 100);
    assert!(h.bridge.decode_stats().bad_signature > 100);

    // Signing on one side only: the signer refuses the unsigned frames.
    let bridge = Bridge::new(BridgeParams::default()).with_signing(SigningKey::new([1; 32]), 0);
    let mut h = Harness::with(bridge, StandIn::new(StandInParams::lenient()));
    h.run(1500 * MS, HOVER, true, true);
    assert!(h.bridge.decode_stats().unsigned_rejected > 100);
    assert!(h.bridge.link_lost());
}

#[test]
fn mocap_is_forwarded_in_ned() {
    let mut h = Harness::new(BridgeParams::default(), StandInParams::default());
    let pose = incline_runtime::msg::MocapPose {
        header: Header {
            sample_time_ns: 5_000_000,
            ..Header::default()
        },
        pos_world_m: [1.0, 2.0, 3.0],
        quat_world_from_body: [0.0, 1.0, 0.0, 0.0],
    };
    h.bridge.on_mocap(0, &pose);
    h.step();
    h.step();
    let (t_us, p, q) = h.standin.last_mocap().expect("forwarded");
    assert_eq!(t_us, 5_000);
    assert_eq!(p, [1.0, -2.0, -3.0]);
    assert_eq!(q, [1.0, 0.0, 0.0, 0.0]);
}
