//! OptiTrack NatNet (Motive's streaming protocol), both sides, as a pure codec.
//!
//! - Every packet: `u16 message id, u16 payload bytes`, then the payload (little endian).
//! - Client → server on the command port (1510): [`NAT_CONNECT`], [`NAT_KEEPALIVE`],
//!   [`NAT_REQUEST_MODELDEF`], [`NAT_REQUEST_FRAMEOFDATA`], [`NAT_REQUEST`] (a command
//!   string), [`NAT_DISCONNECT`]: [`encode_request`] / [`decode_request`].
//! - Server → client: [`NAT_SERVERINFO`] ([`ServerInfo`]), [`NAT_MODELDEF`]
//!   ([`ModelDef`]), [`NAT_FRAMEOFDATA`] ([`FrameOfData`]) on the data port (1511,
//!   multicast) or to the client's command socket (unicast), [`NAT_RESPONSE`].
//! - Bitstream layouts ([`Version`]): 3.0/3.1 and 4.0 (count-prefixed sections), 4.1+
//!   (each section also byte-size-prefixed; asset section; precision timestamp).
//!   Motive 2.x ships 3.x, Motive 3.0 ships 4.0, Motive 3.1+ ships 4.1.
//! - The decoder reads rigid bodies and timing, and walks (bounds-checked, counted,
//!   not kept) marker sets, legacy markers, skeletons, assets, labeled markers, force
//!   plates and devices; any inconsistency is a [`DecodeError`], never a panic.
//! - The encoder writes rigid bodies and timing; [`Extras`] adds the other sections
//!   (the decoder's golden fixtures and skip tests use it).
//!
//! Units: Motive streams metres and unit quaternions `[x, y, z, w]` in its own world
//! frame (Y up by default); conversion to incline's frame is [`crate::frame`].

use crate::wire::{Reader, Short, Writer};

pub const NAT_CONNECT: u16 = 0;
pub const NAT_SERVERINFO: u16 = 1;
pub const NAT_REQUEST: u16 = 2;
pub const NAT_RESPONSE: u16 = 3;
pub const NAT_REQUEST_MODELDEF: u16 = 4;
pub const NAT_MODELDEF: u16 = 5;
pub const NAT_REQUEST_FRAMEOFDATA: u16 = 6;
pub const NAT_FRAMEOFDATA: u16 = 7;
pub const NAT_MESSAGESTRING: u16 = 8;
pub const NAT_DISCONNECT: u16 = 9;
pub const NAT_KEEPALIVE: u16 = 10;
pub const NAT_UNRECOGNIZED_REQUEST: u16 = 100;

pub const DEFAULT_COMMAND_PORT: u16 = 1510;
pub const DEFAULT_DATA_PORT: u16 = 1511;
pub const DEFAULT_MULTICAST_GROUP: [u8; 4] = [239, 255, 42, 99];
/// The largest NatNet packet (the SDK's MAX_PACKETSIZE).
pub const MAX_PACKET: usize = 65503;

/// Wire size of one rigid body in a frame (id, pos, quat, mean error, params).
const RIGID_BODY_BYTES: usize = 38;
/// Wire size of one labeled marker (id, pos, size, params, residual).
const LABELED_MARKER_BYTES: usize = 26;
/// Bytes after the last section: timecode 8, timestamp 8, 3 × u64 stamps 24, params 2.
const SUFFIX_BYTES_3: usize = 42;

/// A NatNet bitstream version `major.minor.build.revision`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Version {
    pub major: u8,
    pub minor: u8,
    pub build: u8,
    pub revision: u8,
}

impl Version {
    pub const V3_0: Self = Self::new(3, 0);
    pub const V3_1: Self = Self::new(3, 1);
    pub const V4_0: Self = Self::new(4, 0);
    pub const V4_1: Self = Self::new(4, 1);
    pub const fn new(major: u8, minor: u8) -> Self {
        Self {
            major,
            minor,
            build: 0,
            revision: 0,
        }
    }
    pub const fn bytes(self) -> [u8; 4] {
        [self.major, self.minor, self.build, self.revision]
    }
    pub const fn from_bytes(b: [u8; 4]) -> Self {
        Self {
            major: b[0],
            minor: b[1],
            build: b[2],
            revision: b[3],
        }
    }
    fn at_least(self, major: u8, minor: u8) -> bool {
        (self.major, self.minor) >= (major, minor)
    }
    /// Whether the frame layout of this version is known (3.x, 4.x).
    pub fn check(self) -> Result<(), DecodeError> {
        if self.major == 3 || self.major == 4 {
            Ok(())
        } else {
            Err(DecodeError::UnsupportedVersion(self))
        }
    }
    /// 4.1+: every frame section carries its byte size after its count.
    fn sized(self) -> bool {
        self.at_least(4, 1)
    }
}

impl std::fmt::Display for Version {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}.{}.{}.{}",
            self.major, self.minor, self.build, self.revision
        )
    }
}

/// Why a packet was dropped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("packet shorter than its content (read past byte {0})")]
    Short(usize),
    #[error("header declares {declared} payload bytes, packet has {actual}")]
    Truncated { declared: usize, actual: usize },
    #[error("message id {0} is not the expected one")]
    WrongMessage(u16),
    #[error("section {section}: count {count} impossible at byte {at}")]
    BadCount {
        section: &'static str,
        count: i64,
        at: usize,
    },
    #[error("section {section}: declared {declared} bytes, content used {used}")]
    SectionSize {
        section: &'static str,
        declared: usize,
        used: usize,
    },
    #[error("NatNet version {0} has no known frame layout")]
    UnsupportedVersion(Version),
    #[error("string field is not UTF-8")]
    Utf8,
}

impl From<Short> for DecodeError {
    fn from(s: Short) -> Self {
        DecodeError::Short(s.0)
    }
}

/// Splits a packet into (message id, payload); the payload is what the header
/// declares (datagram padding beyond it is ignored, a shortfall is an error).
pub fn split_header(packet: &[u8]) -> Result<(u16, &[u8]), DecodeError> {
    let mut r = Reader::new(packet);
    let id = r.u16()?;
    let declared = r.u16()? as usize;
    let actual = r.remaining();
    if declared > actual {
        return Err(DecodeError::Truncated { declared, actual });
    }
    Ok((id, &packet[4..4 + declared]))
}

fn begin(w: &mut Writer<'_>, id: u16) -> usize {
    w.u16(id);
    let at = w.len();
    w.u16(0);
    at
}

fn finish(w: &mut Writer<'_>, size_at: usize) {
    let n = w.len() - size_at - 2;
    w.patch_u16(size_at, n.min(u16::MAX as usize) as u16);
}

// ---------------------------------------------------------------------------
// Requests (client → server)

/// A client request as the server sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Request<'a> {
    /// NAT_CONNECT; payload (e.g. "Ping", or a client version) is not interpreted.
    Connect,
    KeepAlive,
    ModelDef,
    FrameOfData,
    /// NAT_REQUEST with its command string (e.g. "TimelinePlay").
    Command(&'a str),
    Disconnect,
    Other(u16),
}

/// Writes a client request packet (`command` is used by [`NAT_REQUEST`] and
/// [`NAT_CONNECT`]; others send an empty payload).
pub fn encode_request(id: u16, command: &str, out: &mut Vec<u8>) {
    out.clear();
    let mut w = Writer::new(out);
    let at = begin(&mut w, id);
    if id == NAT_REQUEST || id == NAT_CONNECT {
        w.cstr(command);
    }
    finish(&mut w, at);
}

pub fn decode_request(packet: &[u8]) -> Result<Request<'_>, DecodeError> {
    let (id, payload) = split_header(packet)?;
    Ok(match id {
        NAT_CONNECT => Request::Connect,
        NAT_KEEPALIVE => Request::KeepAlive,
        NAT_REQUEST_MODELDEF => Request::ModelDef,
        NAT_REQUEST_FRAMEOFDATA => Request::FrameOfData,
        NAT_DISCONNECT => Request::Disconnect,
        NAT_REQUEST => {
            let end = payload
                .iter()
                .position(|&b| b == 0)
                .unwrap_or(payload.len());
            Request::Command(std::str::from_utf8(&payload[..end]).map_err(|_| DecodeError::Utf8)?)
        }
        other => Request::Other(other),
    })
}

/// A NAT_RESPONSE carrying a string (e.g. "OK" to a command).
pub fn encode_response(text: &str, out: &mut Vec<u8>) {
    out.clear();
    let mut w = Writer::new(out);
    let at = begin(&mut w, NAT_RESPONSE);
    w.cstr(text);
    finish(&mut w, at);
}

// ---------------------------------------------------------------------------
// SERVERINFO

/// The server's answer to NAT_CONNECT (Motive's sServerDescription, packed).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerInfo {
    /// Application name, at most 255 bytes on the wire (e.g. "Motive").
    pub app_name: String,
    pub app_version: [u8; 4],
    /// The bitstream version every later frame is encoded with.
    pub natnet_version: Version,
    /// Ticks per second of the frame's camera / transmit timestamps.
    pub clock_hz: u64,
    pub data_port: u16,
    pub multicast: bool,
    pub multicast_group: [u8; 4],
}

const NAME_FIELD: usize = 256;

pub fn encode_server_info(info: &ServerInfo, out: &mut Vec<u8>) {
    out.clear();
    let mut w = Writer::new(out);
    let at = begin(&mut w, NAT_SERVERINFO);
    let mut name = [0u8; NAME_FIELD];
    let n = info.app_name.len().min(NAME_FIELD - 1);
    name[..n].copy_from_slice(&info.app_name.as_bytes()[..n]);
    w.bytes(&name);
    w.bytes(&info.app_version);
    w.bytes(&info.natnet_version.bytes());
    w.u64(info.clock_hz);
    w.u16(info.data_port);
    w.u8(info.multicast as u8);
    w.bytes(&info.multicast_group);
    finish(&mut w, at);
}

pub fn decode_server_info(packet: &[u8]) -> Result<ServerInfo, DecodeError> {
    let (id, payload) = split_header(packet)?;
    if id != NAT_SERVERINFO {
        return Err(DecodeError::WrongMessage(id));
    }
    let mut r = Reader::new(payload);
    let name = r.bytes(NAME_FIELD)?;
    let end = name.iter().position(|&b| b == 0).unwrap_or(NAME_FIELD);
    let app_name = String::from_utf8_lossy(&name[..end]).into_owned();
    let app_version = r
        .bytes(4)?
        .try_into()
        .map_err(|_| DecodeError::Short(r.pos()))?;
    let v: [u8; 4] = r
        .bytes(4)?
        .try_into()
        .map_err(|_| DecodeError::Short(r.pos()))?;
    let natnet_version = Version::from_bytes(v);
    // Servers older than 3.0 stop here; their defaults are the SDK's.
    let (clock_hz, data_port, multicast, multicast_group) = if r.remaining() >= 15 {
        let hz = r.u64()?;
        let port = r.u16()?;
        let mc = r.u8()? != 0;
        let g: [u8; 4] = r
            .bytes(4)?
            .try_into()
            .map_err(|_| DecodeError::Short(r.pos()))?;
        (hz, port, mc, g)
    } else {
        (0, DEFAULT_DATA_PORT, true, DEFAULT_MULTICAST_GROUP)
    };
    Ok(ServerInfo {
        app_name,
        app_version,
        natnet_version,
        clock_hz,
        data_port,
        multicast,
        multicast_group,
    })
}

// ---------------------------------------------------------------------------
// MODELDEF

/// A rigid body's description (Motive's sRigidBodyDescription).
#[derive(Debug, Clone, PartialEq)]
pub struct RigidBodyDef {
    pub name: String,
    pub id: i32,
    /// -1 for none.
    pub parent_id: i32,
    /// Pivot offset from the parent, m.
    pub offset_m: [f32; 3],
    /// Marker positions in the body frame, m (NatNet 3.0+).
    pub markers_m: Vec<[f32; 3]>,
}

/// The descriptions a client learns from NAT_MODELDEF (rigid bodies only are kept;
/// marker sets and skeletons are walked; other kinds end the walk in pre-4.1
/// layouts, which have no per-description size, and set `incomplete`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ModelDef {
    pub rigid_bodies: Vec<RigidBodyDef>,
    pub incomplete: bool,
}

const DESC_MARKER_SET: i32 = 0;
const DESC_RIGID_BODY: i32 = 1;
const DESC_SKELETON: i32 = 2;

fn write_rigid_body_def(w: &mut Writer<'_>, v: Version, d: &RigidBodyDef) {
    w.cstr(&d.name);
    w.i32(d.id);
    w.i32(d.parent_id);
    w.f32s(&d.offset_m);
    if v.at_least(4, 2) {
        w.f32s(&[0.0, 0.0, 0.0, 1.0]);
    }
    w.i32(d.markers_m.len() as i32);
    for m in &d.markers_m {
        w.f32s(m);
    }
    // Active labels: 0 for passive markers.
    for _ in &d.markers_m {
        w.i32(0);
    }
    if v.at_least(4, 0) {
        for (i, _) in d.markers_m.iter().enumerate() {
            w.cstr(&format!("Marker{}", i + 1));
        }
    }
}

pub fn encode_model_def(v: Version, bodies: &[RigidBodyDef], out: &mut Vec<u8>) {
    out.clear();
    let mut w = Writer::new(out);
    let at = begin(&mut w, NAT_MODELDEF);
    w.i32(bodies.len() as i32);
    for d in bodies {
        w.i32(DESC_RIGID_BODY);
        if v.sized() {
            let size_at = w.len();
            w.u32(0);
            write_rigid_body_def(&mut w, v, d);
            let n = w.len() - size_at - 4;
            w.patch_u32(size_at, n as u32);
        } else {
            write_rigid_body_def(&mut w, v, d);
        }
    }
    finish(&mut w, at);
}

fn count(
    r: &Reader<'_>,
    raw: i32,
    min_entry: usize,
    section: &'static str,
) -> Result<usize, DecodeError> {
    let n = usize::try_from(raw).map_err(|_| DecodeError::BadCount {
        section,
        count: raw as i64,
        at: r.pos(),
    })?;
    if n.saturating_mul(min_entry.max(1)) > r.remaining() {
        return Err(DecodeError::BadCount {
            section,
            count: raw as i64,
            at: r.pos(),
        });
    }
    Ok(n)
}

fn read_rigid_body_def(r: &mut Reader<'_>, v: Version) -> Result<RigidBodyDef, DecodeError> {
    let name = String::from_utf8_lossy(r.cstr()?).into_owned();
    let id = r.i32()?;
    let parent_id = r.i32()?;
    let offset_m = r.f32x3()?;
    if v.at_least(4, 2) {
        r.skip(16)?;
    }
    let raw = r.i32()?;
    let n = count(r, raw, 16, "modeldef markers")?;
    let mut markers_m = Vec::with_capacity(n);
    for _ in 0..n {
        markers_m.push(r.f32x3()?);
    }
    r.skip(4 * n)?;
    if v.at_least(4, 0) {
        for _ in 0..n {
            r.cstr()?;
        }
    }
    Ok(RigidBodyDef {
        name,
        id,
        parent_id,
        offset_m,
        markers_m,
    })
}

pub fn decode_model_def(packet: &[u8], v: Version) -> Result<ModelDef, DecodeError> {
    v.check()?;
    let (id, payload) = split_header(packet)?;
    if id != NAT_MODELDEF {
        return Err(DecodeError::WrongMessage(id));
    }
    let mut r = Reader::new(payload);
    let raw = r.i32()?;
    let n = count(&r, raw, 4, "modeldef")?;
    let mut def = ModelDef::default();
    for _ in 0..n {
        let kind = r.i32()?;
        if v.sized() {
            let raw = r.i32()?;
            let size = count(&r, raw, 1, "modeldef entry size")?;
            let body = r.bytes(size)?;
            if kind == DESC_RIGID_BODY {
                def.rigid_bodies
                    .push(read_rigid_body_def(&mut Reader::new(body), v)?);
            }
            continue;
        }
        match kind {
            DESC_MARKER_SET => {
                r.cstr()?;
                let raw = r.i32()?;
                let m = count(&r, raw, 1, "modeldef marker names")?;
                for _ in 0..m {
                    r.cstr()?;
                }
            }
            DESC_RIGID_BODY => def.rigid_bodies.push(read_rigid_body_def(&mut r, v)?),
            DESC_SKELETON => {
                r.cstr()?;
                r.i32()?;
                let raw = r.i32()?;
                let m = count(&r, raw, 21, "modeldef skeleton bones")?;
                for _ in 0..m {
                    r.cstr()?;
                    r.skip(4 + 4 + 12)?;
                }
            }
            _ => {
                def.incomplete = true;
                break;
            }
        }
    }
    Ok(def)
}

// ---------------------------------------------------------------------------
// FRAMEOFDATA

/// One rigid body of a frame, in the mocap's world frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RigidBody {
    pub id: i32,
    pub pos_m: [f32; 3],
    /// Unit quaternion `[x, y, z, w]` (NatNet's order), mocap_world_from_rigid_body.
    pub quat_xyzw: [f32; 4],
    /// Mean marker residual, m.
    pub mean_error_m: f32,
    /// Bit 0: tracked in this frame.
    pub params: u16,
}

impl RigidBody {
    /// A tracked (or not) body from a pose in the mocap's frames (f64, `[w, x, y, z]`).
    pub fn from_pose(
        id: i32,
        pos_m: [f64; 3],
        quat_wxyz: [f64; 4],
        mean_error_m: f32,
        tracked: bool,
    ) -> Self {
        let [w, x, y, z] = quat_wxyz;
        Self {
            id,
            pos_m: pos_m.map(|v| v as f32),
            quat_xyzw: [x as f32, y as f32, z as f32, w as f32],
            mean_error_m,
            params: tracked as u16,
        }
    }

    pub fn tracking_valid(&self) -> bool {
        self.params & 0x01 != 0
    }
}

/// A frame's timing fields (the suffix).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FrameTiming {
    pub timecode: u32,
    pub timecode_sub: u32,
    /// Seconds since the server started (the SDK's fTimestamp).
    pub timestamp_s: f64,
    /// Camera mid-exposure, data-received and transmit times, in
    /// [`ServerInfo::clock_hz`] ticks (NatNet 3.0+).
    pub camera_mid_exposure_ticks: u64,
    pub camera_data_received_ticks: u64,
    pub transmit_ticks: u64,
    /// Precision timestamp, 4.1+ (PTP seconds and fraction).
    pub precision_s: u32,
    pub precision_frac: u32,
    /// Bit 0: recording; bit 1: tracked model list changed.
    pub params: u16,
}

impl FrameTiming {
    /// Mid-exposure to transmit, s (0 when the clock rate is unknown or the stamps
    /// are not ordered).
    pub fn latency_s(&self, clock_hz: u64) -> f64 {
        if clock_hz == 0 || self.transmit_ticks < self.camera_mid_exposure_ticks {
            return 0.0;
        }
        (self.transmit_ticks - self.camera_mid_exposure_ticks) as f64 / clock_hz as f64
    }
}

/// What the decoder walked but did not keep (counts of entries).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Skipped {
    pub marker_sets: u32,
    pub legacy_markers: u32,
    pub skeletons: u32,
    pub assets: u32,
    pub labeled_markers: u32,
    pub force_plates: u32,
    pub devices: u32,
}

/// One decoded NAT_FRAMEOFDATA. Reused by [`decode_frame_into`] (the rigid-body
/// vector keeps its capacity).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FrameOfData {
    pub frame_number: i32,
    pub rigid_bodies: Vec<RigidBody>,
    pub timing: FrameTiming,
    pub skipped: Skipped,
}

/// A labeled marker (encoder extras).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LabeledMarker {
    pub id: i32,
    pub pos_m: [f32; 3],
    pub size_m: f32,
    pub params: u16,
    pub residual_m: f32,
}

/// Sections a frame may carry besides rigid bodies (encoder side; the emulator
/// sends none, the decoder's fixtures send all).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Extras {
    pub marker_sets: Vec<(String, Vec<[f32; 3]>)>,
    pub legacy_markers: Vec<[f32; 3]>,
    pub skeletons: Vec<(i32, Vec<RigidBody>)>,
    /// 4.1+ only (ignored for older layouts).
    pub assets: Vec<(i32, Vec<RigidBody>, Vec<LabeledMarker>)>,
    pub labeled_markers: Vec<LabeledMarker>,
    /// (id, channels of samples).
    pub force_plates: Vec<(i32, Vec<Vec<f32>>)>,
    pub devices: Vec<(i32, Vec<Vec<f32>>)>,
}

fn write_rigid_body(w: &mut Writer<'_>, b: &RigidBody) {
    w.i32(b.id);
    w.f32s(&b.pos_m);
    w.f32s(&b.quat_xyzw);
    w.f32(b.mean_error_m);
    w.u16(b.params);
}

fn write_labeled(w: &mut Writer<'_>, m: &LabeledMarker) {
    w.i32(m.id);
    w.f32s(&m.pos_m);
    w.f32(m.size_m);
    w.u16(m.params);
    w.f32(m.residual_m);
}

fn write_channels(w: &mut Writer<'_>, id: i32, channels: &[Vec<f32>]) {
    w.i32(id);
    w.i32(channels.len() as i32);
    for c in channels {
        w.i32(c.len() as i32);
        w.f32s(c);
    }
}

/// Writes `count`, then (4.1+) a size placeholder, then the entries; patches the size.
fn section<T>(
    w: &mut Writer<'_>,
    v: Version,
    items: &[T],
    mut each: impl FnMut(&mut Writer<'_>, &T),
) {
    w.i32(items.len() as i32);
    let size_at = w.len();
    if v.sized() {
        w.u32(0);
    }
    for it in items {
        each(w, it);
    }
    if v.sized() {
        let n = w.len() - size_at - 4;
        w.patch_u32(size_at, n as u32);
    }
}

/// Encodes one frame for `v` (3.x or 4.x); `extras` adds the non-rigid-body sections.
pub fn encode_frame(
    v: Version,
    frame_number: i32,
    bodies: &[RigidBody],
    timing: &FrameTiming,
    extras: &Extras,
    out: &mut Vec<u8>,
) {
    out.clear();
    let mut w = Writer::new(out);
    let at = begin(&mut w, NAT_FRAMEOFDATA);
    w.i32(frame_number);
    section(&mut w, v, &extras.marker_sets, |w, (name, markers)| {
        w.cstr(name);
        w.i32(markers.len() as i32);
        for m in markers {
            w.f32s(m);
        }
    });
    section(&mut w, v, &extras.legacy_markers, |w, m| w.f32s(m));
    section(&mut w, v, bodies, write_rigid_body);
    section(&mut w, v, &extras.skeletons, |w, (id, bones)| {
        w.i32(*id);
        w.i32(bones.len() as i32);
        for b in bones {
            write_rigid_body(w, b);
        }
    });
    if v.sized() {
        section(&mut w, v, &extras.assets, |w, (id, bodies, markers)| {
            w.i32(*id);
            w.i32(bodies.len() as i32);
            for b in bodies {
                write_rigid_body(w, b);
            }
            w.i32(markers.len() as i32);
            for m in markers {
                write_labeled(w, m);
            }
        });
    }
    section(&mut w, v, &extras.labeled_markers, write_labeled);
    section(&mut w, v, &extras.force_plates, |w, (id, ch)| {
        write_channels(w, *id, ch)
    });
    section(&mut w, v, &extras.devices, |w, (id, ch)| {
        write_channels(w, *id, ch)
    });
    w.u32(timing.timecode);
    w.u32(timing.timecode_sub);
    w.f64(timing.timestamp_s);
    w.u64(timing.camera_mid_exposure_ticks);
    w.u64(timing.camera_data_received_ticks);
    w.u64(timing.transmit_ticks);
    if v.sized() {
        w.u32(timing.precision_s);
        w.u32(timing.precision_frac);
    }
    w.u16(timing.params);
    // End-of-data tag.
    w.i32(0);
    finish(&mut w, at);
}

fn read_rigid_body(r: &mut Reader<'_>) -> Result<RigidBody, DecodeError> {
    Ok(RigidBody {
        id: r.i32()?,
        pos_m: r.f32x3()?,
        quat_xyzw: r.f32x4()?,
        mean_error_m: r.f32()?,
        params: r.u16()?,
    })
}

fn skip_channels(r: &mut Reader<'_>, what: &'static str) -> Result<(), DecodeError> {
    r.i32()?;
    let raw = r.i32()?;
    let nch = count(r, raw, 4, what)?;
    for _ in 0..nch {
        let raw = r.i32()?;
        let nf = count(r, raw, 4, what)?;
        r.skip(4 * nf)?;
    }
    Ok(())
}

/// Reads a section header (count and, in 4.1+, byte size), runs `body` over the
/// entries and checks the size. Returns the count.
fn read_section(
    r: &mut Reader<'_>,
    v: Version,
    name: &'static str,
    min_entry: usize,
    mut body: impl FnMut(&mut Reader<'_>) -> Result<(), DecodeError>,
) -> Result<u32, DecodeError> {
    let raw = r.i32()?;
    let declared = if v.sized() {
        let raw_size = r.i32()?;
        Some(count(r, raw_size, 1, name)?)
    } else {
        None
    };
    let n = count(r, raw, min_entry, name)?;
    let start = r.pos();
    for _ in 0..n {
        body(r)?;
    }
    if let Some(declared) = declared {
        let used = r.pos() - start;
        if used != declared {
            return Err(DecodeError::SectionSize {
                section: name,
                declared,
                used,
            });
        }
    }
    Ok(n as u32)
}

/// Decodes a NAT_FRAMEOFDATA packet (header included) encoded with `v` into `out`.
/// On error `out` holds partial data and must not be used.
pub fn decode_frame_into(
    packet: &[u8],
    v: Version,
    out: &mut FrameOfData,
) -> Result<(), DecodeError> {
    v.check()?;
    let (id, payload) = split_header(packet)?;
    if id != NAT_FRAMEOFDATA {
        return Err(DecodeError::WrongMessage(id));
    }
    out.rigid_bodies.clear();
    out.skipped = Skipped::default();
    let mut r = Reader::new(payload);
    out.frame_number = r.i32()?;
    let s = &mut out.skipped;
    s.marker_sets = read_section(&mut r, v, "marker sets", 5, |r| {
        r.cstr()?;
        let raw = r.i32()?;
        let n = count(r, raw, 12, "marker set markers")?;
        r.skip(12 * n)?;
        Ok(())
    })?;
    s.legacy_markers = read_section(&mut r, v, "legacy markers", 12, |r| Ok(r.skip(12)?))?;
    let bodies = &mut out.rigid_bodies;
    read_section(&mut r, v, "rigid bodies", RIGID_BODY_BYTES, |r| {
        bodies.push(read_rigid_body(r)?);
        Ok(())
    })?;
    s.skeletons = read_section(&mut r, v, "skeletons", 8, |r| {
        r.i32()?;
        let raw = r.i32()?;
        let n = count(r, raw, RIGID_BODY_BYTES, "skeleton bones")?;
        r.skip(RIGID_BODY_BYTES * n)?;
        Ok(())
    })?;
    if v.sized() {
        s.assets = read_section(&mut r, v, "assets", 12, |r| {
            r.i32()?;
            let raw = r.i32()?;
            let n = count(r, raw, RIGID_BODY_BYTES, "asset bodies")?;
            r.skip(RIGID_BODY_BYTES * n)?;
            let raw = r.i32()?;
            let n = count(r, raw, LABELED_MARKER_BYTES, "asset markers")?;
            r.skip(LABELED_MARKER_BYTES * n)?;
            Ok(())
        })?;
    }
    s.labeled_markers = read_section(&mut r, v, "labeled markers", LABELED_MARKER_BYTES, |r| {
        Ok(r.skip(LABELED_MARKER_BYTES)?)
    })?;
    s.force_plates = read_section(&mut r, v, "force plates", 8, |r| {
        skip_channels(r, "force plate")
    })?;
    s.devices = read_section(&mut r, v, "devices", 8, |r| skip_channels(r, "device"))?;
    let suffix = SUFFIX_BYTES_3 + if v.sized() { 8 } else { 0 };
    if r.remaining() < suffix {
        return Err(DecodeError::Short(r.pos()));
    }
    let t = &mut out.timing;
    t.timecode = r.u32()?;
    t.timecode_sub = r.u32()?;
    t.timestamp_s = r.f64()?;
    t.camera_mid_exposure_ticks = r.u64()?;
    t.camera_data_received_ticks = r.u64()?;
    t.transmit_ticks = r.u64()?;
    if v.sized() {
        t.precision_s = r.u32()?;
        t.precision_frac = r.u32()?;
    } else {
        t.precision_s = 0;
        t.precision_frac = 0;
    }
    t.params = r.u16()?;
    // The 4-byte end-of-data tag may be absent in some servers' packets; not required.
    Ok(())
}

/// What a client receives, by message id (frames decode separately, into a reused
/// buffer, with [`decode_frame_into`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ServerMessage {
    ServerInfo,
    ModelDef,
    FrameOfData,
    Response,
    MessageString,
    Unrecognized,
    Other(u16),
}

/// Classifies a server packet by its (checked) header.
pub fn classify(packet: &[u8]) -> Result<ServerMessage, DecodeError> {
    let (id, _) = split_header(packet)?;
    Ok(match id {
        NAT_SERVERINFO => ServerMessage::ServerInfo,
        NAT_MODELDEF => ServerMessage::ModelDef,
        NAT_FRAMEOFDATA => ServerMessage::FrameOfData,
        NAT_RESPONSE => ServerMessage::Response,
        NAT_MESSAGESTRING => ServerMessage::MessageString,
        NAT_UNRECOGNIZED_REQUEST => ServerMessage::Unrecognized,
        other => ServerMessage::Other(other),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body(id: i32) -> RigidBody {
        RigidBody {
            id,
            pos_m: [0.1 * id as f32, -0.25, 1.5],
            quat_xyzw: [0.0, 0.38268343, 0.0, 0.9238795],
            mean_error_m: 2.5e-4,
            params: 1,
        }
    }

    fn extras() -> Extras {
        let m = LabeledMarker {
            id: 0x0001_0002,
            pos_m: [1.0, 2.0, 3.0],
            size_m: 0.014,
            params: 0x08,
            residual_m: 1e-4,
        };
        Extras {
            marker_sets: vec![
                ("drone".into(), vec![[1.0, 2.0, 3.0]; 4]),
                ("all".into(), vec![]),
            ],
            legacy_markers: vec![[0.5, 0.5, 0.5]; 2],
            skeletons: vec![(3, vec![body(10), body(11)])],
            assets: vec![(4, vec![body(20)], vec![m])],
            labeled_markers: vec![m; 5],
            force_plates: vec![(1, vec![vec![1.0, 2.0], vec![3.0]])],
            devices: vec![(2, vec![vec![], vec![4.0; 3]])],
        }
    }

    #[test]
    fn frames_round_trip_in_every_layout_with_all_sections() {
        let timing = FrameTiming {
            timecode: 7,
            timecode_sub: 8,
            timestamp_s: 12.345,
            camera_mid_exposure_ticks: 1_000,
            camera_data_received_ticks: 2_000,
            transmit_ticks: 51_000,
            precision_s: 5,
            precision_frac: 6,
            params: 2,
        };
        for v in [
            Version::V3_0,
            Version::V3_1,
            Version::V4_0,
            Version::V4_1,
            Version::new(4, 2),
        ] {
            let mut buf = Vec::new();
            encode_frame(v, 42, &[body(1), body(2)], &timing, &extras(), &mut buf);
            let mut f = FrameOfData::default();
            decode_frame_into(&buf, v, &mut f).unwrap();
            assert_eq!(f.frame_number, 42);
            assert_eq!(f.rigid_bodies, vec![body(1), body(2)]);
            let mut want = timing;
            if !v.sized() {
                want.precision_s = 0;
                want.precision_frac = 0;
            }
            assert_eq!(f.timing, want, "{v}");
            assert_eq!(f.skipped.marker_sets, 2);
            assert_eq!(f.skipped.labeled_markers, 5);
            assert_eq!(f.skipped.skeletons, 1);
            assert_eq!(f.skipped.assets, if v.sized() { 1 } else { 0 });
            assert_eq!(f.skipped.force_plates, 1);
            assert_eq!(f.skipped.devices, 1);
            assert!((timing.latency_s(1_000_000) - 0.05).abs() < 1e-12);
        }
    }

    #[test]
    fn a_frame_decoded_with_the_wrong_layout_is_an_error_not_garbage() {
        let mut buf = Vec::new();
        encode_frame(
            Version::V4_1,
            1,
            &[body(1)],
            &FrameTiming::default(),
            &extras(),
            &mut buf,
        );
        let mut f = FrameOfData::default();
        assert!(decode_frame_into(&buf, Version::V3_1, &mut f).is_err());
        assert!(decode_frame_into(&buf, Version::new(2, 9), &mut f).is_err());
    }

    #[test]
    fn server_info_and_model_def_round_trip() {
        let info = ServerInfo {
            app_name: "incline emulate".into(),
            app_version: [3, 1, 0, 0],
            natnet_version: Version::V4_1,
            clock_hz: 1_000_000_000,
            data_port: 1511,
            multicast: false,
            multicast_group: DEFAULT_MULTICAST_GROUP,
        };
        let mut buf = Vec::new();
        encode_server_info(&info, &mut buf);
        assert_eq!(buf.len(), 4 + 279);
        assert_eq!(decode_server_info(&buf).unwrap(), info);
        let defs = vec![
            RigidBodyDef {
                name: "incline".into(),
                id: 1,
                parent_id: -1,
                offset_m: [0.0; 3],
                markers_m: vec![[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]],
            },
            RigidBodyDef {
                name: "anchor".into(),
                id: 7,
                parent_id: -1,
                offset_m: [0.0; 3],
                markers_m: vec![],
            },
        ];
        for v in [
            Version::V3_1,
            Version::V4_0,
            Version::V4_1,
            Version::new(4, 2),
        ] {
            encode_model_def(v, &defs, &mut buf);
            let got = decode_model_def(&buf, v).unwrap();
            assert_eq!(got.rigid_bodies, defs, "{v}");
            assert!(!got.incomplete);
        }
    }

    #[test]
    fn requests_round_trip() {
        let mut buf = Vec::new();
        encode_request(NAT_CONNECT, "Ping", &mut buf);
        assert_eq!(decode_request(&buf).unwrap(), Request::Connect);
        encode_request(NAT_REQUEST, "TimelinePlay", &mut buf);
        assert_eq!(
            decode_request(&buf).unwrap(),
            Request::Command("TimelinePlay")
        );
        encode_request(NAT_KEEPALIVE, "", &mut buf);
        assert_eq!(buf, [10, 0, 0, 0]);
        assert_eq!(decode_request(&buf).unwrap(), Request::KeepAlive);
        assert_eq!(decode_request(&[4, 0, 0, 0]).unwrap(), Request::ModelDef);
        assert!(decode_request(&[4, 0, 9, 0]).is_err());
    }
}
