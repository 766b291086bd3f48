//! Battery sag on the throttle path (issue 16), on real frames in memory: the
//! stand-in's voltage-fed ESCs turn the same throttle into less speed under load and
//! report the voltage (SYS_STATUS, BATTERY_STATUS); the bridge's compensation makes
//! the delivered speed the commanded one, and without it it is not.

mod harness;

use harness::{Harness, HOVER, MS};
use incline_bridge::codec::{Decoder, Encoder, MAX_FRAME_LEN};
use incline_bridge::link::{Bridge, BridgeParams};
use incline_bridge::map::VoltageCompensation;
use incline_bridge::standin::StandInParams;
use incline_runtime::msg::{Header, MotorCommand};
use incline_sim::battery::BatteryParams;
use mavlink::dialects::common::{MavMessage, BATTERY_STATUS_DATA, SYS_STATUS_DATA};

fn bridge_params(compensate: bool) -> BridgeParams {
    BridgeParams {
        battery_compensation: VoltageCompensation {
            enabled: compensate,
            ..VoltageCompensation::default()
        },
        ..BridgeParams::default()
    }
}

fn worst_error(got: [f64; 4], want: [f64; 4]) -> f64 {
    got.iter()
        .zip(want)
        .map(|(g, w)| ((g - w) / w).abs())
        .fold(0.0, f64::max)
}

#[test]
fn the_same_throttle_gives_a_lower_speed_under_load() {
    let mut h = Harness::new(bridge_params(false), StandInParams::default());
    let light = [300.0; 4];
    h.run(3000 * MS, light, true, true);
    let out_light = h.standin.motor_outputs().expect("armed");
    let w_light = h.standin.rotor_command().unwrap();
    let v_light = h.standin.battery().voltage_v;
    // Rotor 1 keeps its throttle; the other three are asked for far more.
    let heavy = [300.0, 560.0, 560.0, 560.0];
    h.run(4000 * MS, heavy, true, true);
    let out_heavy = h.standin.motor_outputs().unwrap();
    let w_heavy = h.standin.rotor_command().unwrap();
    let b = h.standin.battery();
    assert_eq!(out_light[0], out_heavy[0], "the same throttle on rotor 1");
    let map_speed = h.standin.params().map.speed(out_light[0]);
    // Even lightly loaded the pack (SoC 0.7) is below the map's 16.2 V ...
    assert!(w_light[0] < 0.99 * map_speed, "{w_light:?} vs {map_speed}");
    // ... and the other rotors' load sags it further: the same throttle, less speed.
    assert!(b.voltage_v < v_light - 0.2, "{} vs {v_light}", b.voltage_v);
    assert!(
        w_heavy[0] < w_light[0] * (1.0 - 0.01),
        "{} vs {}",
        w_heavy[0],
        w_light[0]
    );
    // The speed scale is the voltage ratio, and the current is Ohm's law's.
    let r = h.standin.params().battery.internal_resistance_ohm;
    assert!((w_heavy[0] / map_speed - b.voltage_v / 16.2).abs() < 1e-12);
    assert!((b.open_circuit_v - b.voltage_v - r * b.current_a).abs() < 1e-9);
    eprintln!(
        "rotor 1 at throttle {:.4}: map {map_speed:.1} rad/s, light load {:.1} rad/s at {v_light:.3} V, \
         heavy {:.1} rad/s at {:.3} V ({:.1} A)",
        out_light[0], w_light[0], w_heavy[0], b.voltage_v, b.current_a
    );
}

#[test]
fn with_compensation_the_delivered_speed_is_the_command_and_without_it_is_not() {
    for soc in [0.7, 0.2] {
        let sp = StandInParams {
            battery: BatteryParams {
                initial_soc: soc,
                ..BatteryParams::default()
            },
            ..StandInParams::default()
        };
        let mut on = Harness::new(bridge_params(true), sp.clone());
        let mut off = Harness::new(bridge_params(false), sp);
        for h in [&mut on, &mut off] {
            h.run(4000 * MS, HOVER, true, true);
        }
        let err_on = worst_error(on.standin.rotor_command().unwrap(), HOVER);
        let err_off = worst_error(off.standin.rotor_command().unwrap(), HOVER);
        let v = on.standin.battery().voltage_v;
        eprintln!(
            "SoC {soc}: {v:.3} V loaded, speed error {:.3} % compensated, {:.3} % not",
            err_on * 100.0,
            err_off * 100.0
        );
        assert!(err_on < 0.01, "compensated: {err_on}");
        assert!(err_off > 0.02, "uncompensated: {err_off}");
        let c = on.bridge.compensation_stats();
        assert!(c.voltage_reports >= 15, "{c:?}");
        assert_eq!(c.voltage_rejected, 0);
        assert!(c.compensated_setpoints > 1500, "{c:?}");
        // The bridge heard the stand-in's voltage.
        let (_, heard) = on.bridge.battery_voltage().expect("a voltage");
        assert!((heard - v).abs() < 0.05, "{heard} vs {v}");
        let st = on.standin.stats();
        assert!((19..=21).contains(&st.sys_status_sent), "{st:?}");
        assert!((1..=2).contains(&st.battery_status_sent), "{st:?}");
    }
}

/// The bridge alone: frames in, the SET_ACTUATOR_CONTROL_TARGET it sends decoded.
struct Alone {
    bridge: Bridge,
    enc: Encoder,
    dec: Decoder,
    seq: u64,
}

impl Alone {
    fn new(p: BridgeParams) -> Self {
        Self {
            bridge: Bridge::new(p),
            enc: Encoder::new(1, 1),
            dec: Decoder::new(),
            seq: 0,
        }
    }
    fn feed(&mut self, t: u64, msg: &MavMessage) {
        let mut buf = [0u8; MAX_FRAME_LEN];
        let n = self.enc.encode(msg, 0, &mut buf).unwrap();
        self.bridge.on_datagram(t, &buf[..n], |_| {});
    }
    /// Sends `w` at `t` and returns the throttles on the wire.
    fn throttles(&mut self, t: u64, w: [f64; 4]) -> [f32; 4] {
        self.seq += 1;
        let cmd = MotorCommand {
            header: Header {
                sample_time_ns: t,
                publish_time_ns: t,
                seq: self.seq,
            },
            rotor_speed_radps: w,
            armed: 1,
            ..MotorCommand::default()
        };
        self.bridge.on_motor_command(t, &cmd);
        let bytes = self.bridge.tick(t).as_bytes().to_vec();
        self.dec
            .frames(&bytes)
            .find_map(|f| match f.msg {
                MavMessage::SET_ACTUATOR_CONTROL_TARGET(sp) => Some([
                    sp.controls[0],
                    sp.controls[1],
                    sp.controls[2],
                    sp.controls[3],
                ]),
                _ => None,
            })
            .expect("a setpoint")
    }
}

fn sys_status(mv: u16) -> MavMessage {
    MavMessage::SYS_STATUS(SYS_STATUS_DATA {
        voltage_battery: mv,
        ..SYS_STATUS_DATA::DEFAULT
    })
}

#[test]
fn stale_missing_and_implausible_voltages_give_no_compensation_and_are_counted() {
    let p = BridgeParams::default();
    let map = p.map.clone();
    let mut a = Alone::new(p);
    let w = [420.0, 400.0, 380.0, 360.0];
    let t0 = 10 * MS;
    // No voltage yet: the map's throttle.
    assert_eq!(a.throttles(t0, w), map.throttles(&w));
    assert_eq!(a.bridge.compensation_stats().uncompensated_no_voltage, 1);
    // Unknown (UINT16_MAX), 0 V and an 8-cell reading are dropped.
    a.feed(t0, &sys_status(u16::MAX));
    a.feed(t0, &sys_status(0));
    let mut cells = [u16::MAX; 10];
    cells[0] = 33_600;
    a.feed(
        t0,
        &MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
            voltages: cells,
            ..BATTERY_STATUS_DATA::DEFAULT
        }),
    );
    assert_eq!(a.bridge.compensation_stats().voltage_rejected, 3);
    assert_eq!(a.throttles(t0 + MS, w), map.throttles(&w));
    assert_eq!(a.bridge.compensation_stats().uncompensated_no_voltage, 2);
    // 15.0 V from SYS_STATUS: each speed asked × 16.2 / 15.
    let t1 = t0 + 2 * MS;
    a.feed(t1, &sys_status(15_000));
    let want = map.throttles(&w.map(|x| x * 16.2 / 15.0));
    assert_eq!(a.throttles(t1 + MS, w), want);
    // BATTERY_STATUS with four cells measured: their sum.
    let mut cells = [u16::MAX; 10];
    cells[..4].copy_from_slice(&[3_600, 3_600, 3_600, 3_600]);
    a.feed(
        t1 + 2 * MS,
        &MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
            voltages: cells,
            ..BATTERY_STATUS_DATA::DEFAULT
        }),
    );
    let (_, v) = a.bridge.battery_voltage().unwrap();
    assert!((v - 14.4).abs() < 1e-9);
    assert_eq!(
        a.throttles(t1 + 3 * MS, w),
        map.throttles(&w.map(|x| x * 16.2 / 14.4))
    );
    // Stale after max_age_s = 1 s: back to the map, counted.
    let late = t1 + 2 * MS + 1_000 * MS + MS;
    assert_eq!(a.throttles(late, w), map.throttles(&w));
    let c = a.bridge.compensation_stats();
    assert_eq!(c.uncompensated_stale_voltage, 1);
    assert_eq!(c.compensated_setpoints, 2);
    assert_eq!(c.voltage_reports, 2);
    // A low but plausible 11 V asks 1.47×: clamped at max_scale 1.25.
    a.feed(late, &sys_status(11_000));
    assert_eq!(
        a.throttles(late + MS, w),
        map.throttles(&w.map(|x| x * 1.25))
    );
    assert_eq!(a.bridge.compensation_stats().clamped_setpoints, 1);
    // Switched off: the map's throttle whatever the voltage.
    let mut off = Alone::new(bridge_params(false));
    off.feed(t0, &sys_status(14_000));
    assert_eq!(off.throttles(t0 + MS, w), map.throttles(&w));
}
