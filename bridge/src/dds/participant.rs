//! The DDS side's only IO: a rustdds participant whose readers and writers carry raw
//! CDR bodies (the codec is [`super::msgs`]), plus the wiring of the bridge's and the
//! stand-in's topics.
//!
//! - QoS of every reader and writer: best effort, volatile, keep last (as the
//!   uXRCE-DDS Agent creates PX4's).
//! - `loopback_only`: discovery and data announced on 127.0.0.1 only.
//! - Readers are polled (`poll`); nothing here blocks.

use std::net::{IpAddr, Ipv4Addr};

use incline_runtime::msg::ImuSample;
use rustdds::no_key::{
    DataReader, DataWriter, Decode, DefaultDecoder, DeserializerAdapter, SerializerAdapter,
};
use rustdds::policy::{Durability, History, Reliability};
use rustdds::{
    DomainParticipant, DomainParticipantBuilder, Publisher, QosPolicies, QosPolicyBuilder,
    RepresentationIdentifier, Subscriber, TopicKind,
};

use super::cdr::CdrError;
use super::link::{DdsBridge, DdsBridgeParams, DdsIn, DdsOut};
use super::msgs::{
    ActuatorMotors, BatteryStatus, FailsafeFlagsHead, OffboardControlMode, Px4Msg, SensorCombined,
    TimesyncStatus, VehicleCommand, VehicleCommandAck, VehicleLandDetected, VehicleStatus,
};
use super::standin::{DdsStandIn, DdsStandInParams, StandInIn, StandInOut};
use super::topics::Topics;

/// A DDS setup error (participant, topic, reader or writer creation).
#[derive(Debug, thiserror::Error)]
#[error("DDS {what}: {detail}")]
pub struct DdsError {
    pub what: String,
    pub detail: String,
}

fn err(what: impl Into<String>, e: impl std::fmt::Debug) -> DdsError {
    DdsError {
        what: what.into(),
        detail: format!("{e:?}"),
    }
}

/// A CDR body as it travels (without the encapsulation header).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Body(pub Vec<u8>);

/// rustdds adapter that passes CDR_LE bodies through untouched.
#[derive(Debug)]
pub struct RawCdr;

impl SerializerAdapter<Body> for RawCdr {
    type Error = std::convert::Infallible;
    fn output_encoding() -> RepresentationIdentifier {
        RepresentationIdentifier::CDR_LE
    }
    fn to_bytes(value: &Body) -> Result<rustdds::bytes::Bytes, Self::Error> {
        Ok(rustdds::bytes::Bytes::copy_from_slice(&value.0))
    }
}

impl DeserializerAdapter<Body> for RawCdr {
    type Error = CdrError;
    type Decoded = Body;
    fn supported_encodings() -> &'static [RepresentationIdentifier] {
        &[RepresentationIdentifier::CDR_LE]
    }
    fn transform_decoded(decoded: Body) -> Body {
        decoded
    }
}

/// Decoder of [`RawCdr`]: copies the body.
#[derive(Clone, Copy, Debug)]
pub struct RawDecoder;

impl<'de> Decode<'de, Body> for RawDecoder {
    type Error = CdrError;
    fn decode_bytes(
        self,
        input_bytes: &'de [u8],
        _encoding: RepresentationIdentifier,
    ) -> Result<Body, CdrError> {
        Ok(Body(input_bytes.to_vec()))
    }
}

impl DefaultDecoder<Body> for RawCdr {
    type Decoder = RawDecoder;
    const DECODER: RawDecoder = RawDecoder;
}

/// QoS of PX4's uXRCE-DDS topics: best effort, volatile, keep last `depth`.
pub fn px4_qos(depth: i32) -> QosPolicies {
    QosPolicyBuilder::new()
        .reliability(Reliability::BestEffort)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth })
        .build()
}

/// A writer of one topic.
pub struct RawWriter {
    w: DataWriter<Body, RawCdr>,
    buf: Vec<u8>,
}

impl std::fmt::Debug for RawWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RawWriter")
    }
}

impl RawWriter {
    /// Publishes one body; a failed write is returned (best effort: nothing retried).
    pub fn write_body(&self, body: &[u8]) -> Result<(), DdsError> {
        self.w
            .write(Body(body.to_vec()), None)
            .map_err(|e| err("write", e))
    }
    /// Encodes and publishes one message.
    pub fn write_with(&mut self, f: impl FnOnce(&mut Vec<u8>)) -> Result<(), DdsError> {
        self.buf.clear();
        f(&mut self.buf);
        let b = std::mem::take(&mut self.buf);
        self.w.write(Body(b), None).map_err(|e| err("write", e))
    }
}

/// A reader of one topic.
pub struct RawReader {
    r: DataReader<Body, RawCdr>,
}

impl std::fmt::Debug for RawReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RawReader")
    }
}

impl RawReader {
    /// Takes every received sample's body into `f`; returns how many (samples that
    /// fail to deserialize are dropped by rustdds).
    pub fn poll(&mut self, mut f: impl FnMut(&[u8])) -> usize {
        let mut n = 0;
        while let Ok(Some(s)) = self.r.take_next_sample() {
            f(&s.value().0);
            n += 1;
        }
        n
    }
}

/// One DDS participant with a publisher and a subscriber.
pub struct Participant {
    dp: DomainParticipant,
    publisher: Publisher,
    subscriber: Subscriber,
}

impl std::fmt::Debug for Participant {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Participant")
            .field("domain_id", &self.dp.domain_id())
            .finish()
    }
}

impl Participant {
    /// Joins `domain_id`; with `loopback_only`, only 127.0.0.1 is used.
    pub fn new(domain_id: u16, loopback_only: bool) -> Result<Self, DdsError> {
        let mut b = DomainParticipantBuilder::new(domain_id);
        if loopback_only {
            b = b.with_only_networks([IpAddr::V4(Ipv4Addr::LOCALHOST)]);
        }
        let dp = b.build().map_err(|e| err("participant", e))?;
        let qos = px4_qos(1);
        let publisher = dp.create_publisher(&qos).map_err(|e| err("publisher", e))?;
        let subscriber = dp
            .create_subscriber(&qos)
            .map_err(|e| err("subscriber", e))?;
        Ok(Self {
            dp,
            publisher,
            subscriber,
        })
    }

    fn topic(&self, name: &str, type_name: &str) -> Result<rustdds::Topic, DdsError> {
        self.dp
            .create_topic(
                name.to_string(),
                type_name.to_string(),
                &px4_qos(1),
                TopicKind::NoKey,
            )
            .map_err(|e| err(format!("topic {name}"), e))
    }

    /// A best-effort volatile keep-last-1 writer of `name` with DDS type `type_name`.
    pub fn writer(&self, name: &str, type_name: &str) -> Result<RawWriter, DdsError> {
        let t = self.topic(name, type_name)?;
        let w = self
            .publisher
            .create_datawriter_no_key::<Body, RawCdr>(&t, Some(px4_qos(1)))
            .map_err(|e| err(format!("writer {name}"), e))?;
        Ok(RawWriter {
            w,
            buf: Vec::with_capacity(128),
        })
    }

    /// A best-effort volatile keep-last-`depth` reader.
    pub fn reader(&self, name: &str, type_name: &str, depth: i32) -> Result<RawReader, DdsError> {
        let t = self.topic(name, type_name)?;
        let r = self
            .subscriber
            .create_datareader_no_key::<Body, RawCdr>(&t, Some(px4_qos(depth)))
            .map_err(|e| err(format!("reader {name}"), e))?;
        Ok(RawReader { r })
    }
}

/// The bridge's DDS endpoints (the companion side of the Agent).
#[derive(Debug)]
pub struct BridgeIo {
    _p: Participant,
    pub topics: Topics,
    actuator_motors: RawWriter,
    offboard_control_mode: RawWriter,
    vehicle_command: RawWriter,
    readers: Vec<(DdsIn, RawReader)>,
    /// Writes that failed.
    pub write_errors: u64,
}

impl BridgeIo {
    pub fn new(p: &DdsBridgeParams) -> Result<Self, DdsError> {
        let part = Participant::new(p.domain_id, p.loopback_only)?;
        let t = p.topics();
        let readers = vec![
            (
                DdsIn::VehicleStatus,
                part.reader(&t.vehicle_status, VehicleStatus::TYPE_NAME, 8)?,
            ),
            (
                DdsIn::SensorCombined,
                part.reader(&t.sensor_combined, SensorCombined::TYPE_NAME, 32)?,
            ),
            (
                DdsIn::VehicleCommandAck,
                part.reader(&t.vehicle_command_ack, VehicleCommandAck::TYPE_NAME, 8)?,
            ),
            (
                DdsIn::FailsafeFlags,
                part.reader(&t.failsafe_flags, FailsafeFlagsHead::TYPE_NAME, 4)?,
            ),
            (
                DdsIn::VehicleLandDetected,
                part.reader(&t.vehicle_land_detected, VehicleLandDetected::TYPE_NAME, 4)?,
            ),
            (
                DdsIn::TimesyncStatus,
                part.reader(&t.timesync_status, TimesyncStatus::TYPE_NAME, 4)?,
            ),
            (
                DdsIn::BatteryStatus,
                part.reader(&t.battery_status, BatteryStatus::TYPE_NAME, 4)?,
            ),
        ];
        Ok(Self {
            actuator_motors: part.writer(&t.actuator_motors, ActuatorMotors::TYPE_NAME)?,
            offboard_control_mode: part
                .writer(&t.offboard_control_mode, OffboardControlMode::TYPE_NAME)?,
            vehicle_command: part.writer(&t.vehicle_command, VehicleCommand::TYPE_NAME)?,
            readers,
            topics: t,
            _p: part,
            write_errors: 0,
        })
    }

    /// Publishes what [`DdsBridge::tick`] returned.
    pub fn publish(&mut self, outs: &[DdsOut]) {
        for o in outs {
            let w = match o {
                DdsOut::ActuatorMotors(_) => &mut self.actuator_motors,
                DdsOut::OffboardControlMode(_) => &mut self.offboard_control_mode,
                DdsOut::VehicleCommand(_) => &mut self.vehicle_command,
            };
            if w.write_with(|b| o.encode_body(b)).is_err() {
                self.write_errors += 1;
            }
        }
    }

    /// Hands every received sample to `bridge` (receive time `t_ns`); IMU samples go
    /// to `imu`. Returns the number of samples.
    pub fn poll(
        &mut self,
        t_ns: u64,
        bridge: &mut DdsBridge,
        mut imu: impl FnMut(ImuSample),
    ) -> usize {
        let mut n = 0;
        for (which, r) in &mut self.readers {
            n += r.poll(|body| {
                if let Some(s) = bridge.on_bytes(t_ns, *which, body) {
                    imu(s);
                }
            });
        }
        n
    }
}

/// The stand-in's DDS endpoints (what PX4 + Agent expose).
#[derive(Debug)]
pub struct StandInIo {
    _p: Participant,
    pub topics: Topics,
    vehicle_status: RawWriter,
    sensor_combined: RawWriter,
    vehicle_command_ack: RawWriter,
    timesync_status: RawWriter,
    battery_status: RawWriter,
    readers: Vec<(StandInIn, RawReader)>,
    pub write_errors: u64,
}

impl StandInIo {
    pub fn new(p: &DdsStandInParams) -> Result<Self, DdsError> {
        let part = Participant::new(p.domain_id, p.loopback_only)?;
        let t = p.topics();
        let readers = vec![
            (
                StandInIn::ActuatorMotors,
                part.reader(&t.actuator_motors, ActuatorMotors::TYPE_NAME, 8)?,
            ),
            (
                StandInIn::OffboardControlMode,
                part.reader(&t.offboard_control_mode, OffboardControlMode::TYPE_NAME, 8)?,
            ),
            (
                StandInIn::VehicleCommand,
                part.reader(&t.vehicle_command, VehicleCommand::TYPE_NAME, 8)?,
            ),
        ];
        Ok(Self {
            vehicle_status: part.writer(&t.vehicle_status, VehicleStatus::TYPE_NAME)?,
            sensor_combined: part.writer(&t.sensor_combined, SensorCombined::TYPE_NAME)?,
            vehicle_command_ack: part
                .writer(&t.vehicle_command_ack, VehicleCommandAck::TYPE_NAME)?,
            timesync_status: part.writer(&t.timesync_status, TimesyncStatus::TYPE_NAME)?,
            battery_status: part.writer(&t.battery_status, BatteryStatus::TYPE_NAME)?,
            readers,
            topics: t,
            _p: part,
            write_errors: 0,
        })
    }

    /// Publishes what [`DdsStandIn::tick`] returned.
    pub fn publish(&mut self, outs: &[StandInOut]) {
        for o in outs {
            let w = match o {
                StandInOut::VehicleStatus(_) => &mut self.vehicle_status,
                StandInOut::SensorCombined(_) => &mut self.sensor_combined,
                StandInOut::VehicleCommandAck(_) => &mut self.vehicle_command_ack,
                StandInOut::TimesyncStatus(_) => &mut self.timesync_status,
                StandInOut::BatteryStatus(..) => &mut self.battery_status,
            };
            if w.write_with(|b| o.encode_body(b)).is_err() {
                self.write_errors += 1;
            }
        }
    }

    /// Hands every received sample to `standin`.
    pub fn poll(&mut self, t_ns: u64, standin: &mut DdsStandIn) -> usize {
        let mut n = 0;
        for (which, r) in &mut self.readers {
            n += r.poll(|body| standin.on_bytes(t_ns, *which, body));
        }
        n
    }
}
