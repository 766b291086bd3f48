//! The bridge and the stand-in exchanging frames in memory on a simulated clock (no
//! sockets), shared by the sequence and PX4-rule tests.

#![allow(dead_code)]

use std::collections::VecDeque;

use incline_bridge::codec::Decoder;
use incline_bridge::link::{Bridge, BridgeParams, Inbound};
use incline_bridge::standin::{StandIn, StandInParams};
use incline_runtime::msg::{Header, ImuSample, MotorCommand};
use mavlink::dialects::common::MavMessage;

pub const MS: u64 = 1_000_000;
pub const STEP_NS: u64 = MS / 2;
/// One-way link latency of the in-memory link.
pub const LATENCY_NS: u64 = MS / 2;
pub const HOVER: [f64; 4] = [386.0, 386.0, 390.0, 390.0];

pub fn close(a: [f64; 4], b: [f64; 4], tol: f64) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

/// Decides per datagram (receive time, bytes) whether the link loses it.
pub type DropFilter = Box<dyn FnMut(u64, &[u8]) -> bool>;

pub struct Harness {
    pub t: u64,
    pub bridge: Bridge,
    pub standin: StandIn,
    pub to_standin: VecDeque<(u64, Vec<u8>)>,
    pub to_bridge: VecDeque<(u64, Vec<u8>)>,
    /// Every frame the stand-in received: (receive time, message id).
    pub seen_by_standin: Vec<(u64, u32)>,
    pub inbound: Vec<Inbound>,
    pub spy: Decoder,
    pub cmd_seq: u64,
    /// Every frame the bridge received: (receive time, message).
    pub seen_by_bridge: Vec<(u64, MavMessage)>,
    /// Every frame the stand-in received: (receive time, message).
    pub msgs_to_standin: Vec<(u64, MavMessage)>,
    spy_b: Decoder,
    /// Drops the stand-in's datagrams for which this returns true.
    pub drop_to_bridge: Option<DropFilter>,
    /// `MotorCommand::phase` of the controller's commands (0 unless a test sets it).
    pub phase: u8,
}

impl Harness {
    pub fn new(bp: BridgeParams, sp: StandInParams) -> Self {
        Self::with(Bridge::new(bp), StandIn::new(sp))
    }
    pub fn with(bridge: Bridge, standin: StandIn) -> Self {
        Self {
            t: 0,
            bridge,
            standin,
            to_standin: VecDeque::new(),
            to_bridge: VecDeque::new(),
            seen_by_standin: Vec::new(),
            inbound: Vec::new(),
            spy: Decoder::new(),
            cmd_seq: 0,
            seen_by_bridge: Vec::new(),
            msgs_to_standin: Vec::new(),
            spy_b: Decoder::new(),
            drop_to_bridge: None,
            phase: 0,
        }
    }

    pub fn command(&mut self, speeds: [f64; 4], armed: bool) {
        self.cmd_seq += 1;
        let cmd = MotorCommand {
            header: Header {
                sample_time_ns: self.t,
                publish_time_ns: self.t,
                seq: self.cmd_seq,
            },
            rotor_speed_radps: speeds,
            armed: u8::from(armed),
            phase: self.phase,
            ..MotorCommand::default()
        };
        self.bridge.on_motor_command(self.t, &cmd);
    }

    /// One step of the simulated clock: deliver due datagrams, tick both sides.
    pub fn step(&mut self) {
        let t = self.t;
        while self.to_standin.front().is_some_and(|(due, _)| *due <= t) {
            let (_, bytes) = self.to_standin.pop_front().unwrap();
            for f in self.spy.frames(&bytes) {
                self.seen_by_standin
                    .push((t, mavlink::Message::message_id(&f.msg)));
                self.msgs_to_standin.push((t, f.msg));
            }
            self.standin.on_datagram(t, &bytes);
        }
        while self.to_bridge.front().is_some_and(|(due, _)| *due <= t) {
            let (_, bytes) = self.to_bridge.pop_front().unwrap();
            if let Some(drop) = self.drop_to_bridge.as_mut() {
                if drop(t, &bytes) {
                    continue;
                }
            }
            for f in self.spy_b.frames(&bytes) {
                self.seen_by_bridge.push((t, f.msg));
            }
            let inbound = &mut self.inbound;
            self.bridge.on_datagram(t, &bytes, |x| inbound.push(x));
        }
        let out = self.bridge.tick(t);
        if !out.is_empty() {
            self.to_standin
                .push_back((t + LATENCY_NS, out.as_bytes().to_vec()));
        }
        let out = self.standin.tick(t);
        if !out.is_empty() {
            self.to_bridge
                .push_back((t + LATENCY_NS, out.as_bytes().to_vec()));
        }
        self.t += STEP_NS;
    }

    /// Runs until `t_end`, with the controller sending `speeds` every 2 ms while
    /// `controller_alive`, and the plant's IMU at 500 Hz.
    pub fn run(&mut self, t_end: u64, speeds: [f64; 4], armed: bool, controller_alive: bool) {
        while self.t < t_end {
            if self.t % (2 * MS) == 0 {
                if controller_alive {
                    self.command(speeds, armed);
                }
                let imu = ImuSample {
                    header: Header {
                        sample_time_ns: self.t,
                        publish_time_ns: self.t,
                        seq: self.t / (2 * MS),
                    },
                    gyro_body_radps: [0.01, -0.02, 0.03],
                    accel_body_mps2: [0.1, 0.2, -9.81],
                };
                self.standin.on_imu(self.t, &imu);
            }
            self.step();
        }
    }
}
