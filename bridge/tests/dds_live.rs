//! The DDS bridge and the DDS stand-in through their real participants (rustdds on
//! loopback, a random private domain): what `incline up --autopilot px4-dds` will
//! run, minus the processes. The sequence must reach `Active` and the stand-in must
//! apply the commanded speeds; the IMU must come back.
//!
//! `cargo test -p incline-bridge --release --features dds --test dds_live`.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use incline_bridge::dds::link::{DdsBridge, DdsBridgeParams};
use incline_bridge::dds::participant::{BridgeIo, StandInIo};
use incline_bridge::dds::standin::{DdsStandIn, DdsStandInParams};
use incline_bridge::link::Sequence;
use incline_runtime::msg::{Header, ImuSample, MotorCommand};

const OFFSET_NS: i64 = 1_700_000_000_000_000_000;

#[test]
fn bridge_and_stand_in_reach_active_over_rustdds_on_loopback() {
    let n = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    let domain = 1 + ((n ^ std::process::id()) % 200) as u16;
    let bp = DdsBridgeParams {
        domain_id: domain,
        offboard_stream_s: 0.5,
        // Real sockets on a shared machine: allow for scheduling hiccups.
        command_timeout_s: 0.05,
        ..DdsBridgeParams::default()
    };
    // An ideal supply: 570 rad/s is beyond what full throttle gives on the sagging
    // default pack (tests/dds_sequence.rs checks the compensation).
    let sp = DdsStandInParams {
        domain_id: domain,
        dds_clock_offset_ns: OFFSET_NS,
        battery: incline_sim::battery::BatteryParams {
            enabled: false,
            ..Default::default()
        },
        ..DdsStandInParams::default()
    };
    let mut bio = BridgeIo::new(&bp).unwrap();
    let mut sio = StandInIo::new(&sp).unwrap();
    let mut bridge = DdsBridge::new(bp);
    bridge.set_clock_offset_ns(OFFSET_NS);
    let mut standin = DdsStandIn::new(sp);
    let w = [510.0, 530.0, 550.0, 570.0];
    let start = Instant::now();
    let mut imu_back = 0u64;
    let mut active_at = None;
    let mut seq = 0;
    while start.elapsed() < Duration::from_secs(20) {
        let t = start.elapsed().as_nanos() as u64 + 1_000_000_000;
        seq += 1;
        let cmd = MotorCommand {
            header: Header {
                sample_time_ns: t,
                publish_time_ns: t,
                seq,
            },
            rotor_speed_radps: w,
            armed: 1,
            ..MotorCommand::default()
        };
        bridge.on_motor_command(t, &cmd);
        bio.poll(t, &mut bridge, |_| imu_back += 1);
        bio.publish(bridge.tick(t));
        sio.poll(t, &mut standin);
        standin.on_imu(
            t,
            &ImuSample {
                header: Header {
                    sample_time_ns: t,
                    publish_time_ns: t,
                    seq,
                },
                gyro_body_radps: [0.0, 0.0, 0.1],
                accel_body_mps2: [0.0, 0.0, -9.81],
            },
        );
        sio.publish(standin.tick(t));
        if matches!(bridge.sequence(), Sequence::Active { .. }) && active_at.is_none() {
            active_at = Some(start.elapsed());
        }
        if active_at.is_some_and(|a| start.elapsed() > a + Duration::from_millis(500)) {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    assert!(active_at.is_some(), "never Active: {:?}", bridge.sequence());
    assert!(standin.armed());
    let got = standin.rotor_command().unwrap();
    for (g, w) in got.iter().zip(w) {
        assert!((g - w).abs() < 0.05, "{got:?}");
    }
    assert!(imu_back > 100, "{imu_back} IMU samples back");
    assert_eq!(bridge.stats().malformed, 0);
    assert_eq!(standin.stats().malformed, 0);
    eprintln!(
        "Active after {:?}; {} IMU samples back; {} ActuatorMotors sent",
        active_at.unwrap(),
        imu_back,
        bridge.stats().motors_sent
    );
}
