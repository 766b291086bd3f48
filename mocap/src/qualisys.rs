//! Qualisys Track Manager RT protocol (TCP, little-endian port 22223), both sides,
//! as a pure codec.
//!
//! - Every packet: `u32 size (header included), u32 type`, then the body; strings
//!   (commands, responses, errors, XML) are NUL-terminated.
//! - Types: error 0, command 1, XML 2, data 3, no-more-data 4, event 6.
//! - Client flow: server says "QTM RT Interface connected"; client sends
//!   "Version 1.25" → "Version set to 1.25"; "GetParameters 6D" → XML with body
//!   names; "StreamFrames AllFrames 6DRes" → data packets until "StreamFrames Stop".
//! - Data: `i64 timestamp (µs), u32 frame number, u32 component count`, then
//!   components `u32 size, u32 type, ...`. 6D (type 5) / 6D residual (type 11):
//!   `u32 body count, u16 2D drop rate, u16 out-of-sync rate`, then per body
//!   `f32 x, y, z (mm)`, `f32 × 9 rotation matrix (column-major)`, `[f32 residual]`.
//!   An untracked body has NaN position and rotation.
//! - Other components are skipped by their size; anything inconsistent is a
//!   [`DecodeError`], never a panic.
//! - The rotation-matrix element order is the QTM RT documentation's (column
//!   major); the independent client checked here (qtm-rt) passes the nine numbers
//!   through uninterpreted, so the order is not cross-checked by it.

use crate::wire::{Reader, Short, Writer};

pub const PACKET_ERROR: u32 = 0;
pub const PACKET_COMMAND: u32 = 1;
pub const PACKET_XML: u32 = 2;
pub const PACKET_DATA: u32 = 3;
pub const PACKET_NO_MORE_DATA: u32 = 4;
pub const PACKET_EVENT: u32 = 6;

pub const COMPONENT_6D: u32 = 5;
pub const COMPONENT_6D_RES: u32 = 11;

pub const WELCOME: &str = "QTM RT Interface connected";
/// The largest packet either side accepts (QTM's own limit is far above what 6DOF
/// frames need; this bounds the stream buffer).
pub const MAX_PACKET: usize = 1 << 20;
const HEADER: usize = 8;

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("packet shorter than its content (read past byte {0})")]
    Short(usize),
    #[error("packet size {0} is impossible")]
    BadSize(usize),
    #[error("packet type {0} is not the expected one")]
    WrongType(u32),
    #[error("component {kind}: size {size} impossible at byte {at}")]
    BadComponent { kind: u32, size: usize, at: usize },
    #[error("6D component: {count} bodies do not fit its {size} bytes")]
    BadBodyCount { count: u32, size: usize },
    #[error("text is not UTF-8")]
    Utf8,
}

impl From<Short> for DecodeError {
    fn from(s: Short) -> Self {
        DecodeError::Short(s.0)
    }
}

fn packet(kind: u32, body: impl FnOnce(&mut Writer<'_>), out: &mut Vec<u8>) {
    out.clear();
    let mut w = Writer::new(out);
    w.u32(0);
    w.u32(kind);
    body(&mut w);
    let n = w.len() as u32;
    w.patch_u32(0, n);
}

/// A string packet (command, command response, error or XML).
pub fn encode_text(kind: u32, text: &str, out: &mut Vec<u8>) {
    packet(kind, |w| w.cstr(text), out);
}

/// An event packet (one byte, e.g. 1 = connected, 3 = capture started).
pub fn encode_event(event: u8, out: &mut Vec<u8>) {
    packet(PACKET_EVENT, |w| w.u8(event), out);
}

/// A whole packet found in a stream buffer: (type, body, bytes consumed).
pub type Split<'a> = (u32, &'a [u8], usize);

/// The next whole packet at the start of a TCP stream buffer: `(type, body,
/// consumed)`; `Ok(None)` while incomplete; an impossible size is an error (the
/// stream cannot be resynchronized: close it).
pub fn split_packet(buf: &[u8]) -> Result<Option<Split<'_>>, DecodeError> {
    if buf.len() < HEADER {
        return Ok(None);
    }
    let mut r = Reader::new(buf);
    let size = r.u32()? as usize;
    let kind = r.u32()?;
    if !(HEADER..=MAX_PACKET).contains(&size) {
        return Err(DecodeError::BadSize(size));
    }
    if buf.len() < size {
        return Ok(None);
    }
    Ok(Some((kind, &buf[HEADER..size], size)))
}

/// The text of a string packet body (up to its NUL).
pub fn text(body: &[u8]) -> Result<&str, DecodeError> {
    let end = body.iter().position(|&b| b == 0).unwrap_or(body.len());
    std::str::from_utf8(&body[..end]).map_err(|_| DecodeError::Utf8)
}

/// One rigid body of a 6D component (QTM world frame, mm).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Body6d {
    pub pos_mm: [f32; 3],
    /// Rotation matrix world_from_body, column-major.
    pub rot_colmajor: [f32; 9],
    /// Mean residual, mm (6D residual component; NaN when not sent).
    pub residual_mm: f32,
}

impl Body6d {
    /// A body from a pose in QTM's frame (m, `[w, x, y, z]`); `None` = untracked (NaN).
    pub fn from_pose(pose: Option<([f64; 3], [f64; 4])>, residual_mm: f32) -> Self {
        let Some((p, [w, x, y, z])) = pose else {
            return Self {
                pos_mm: [f32::NAN; 3],
                rot_colmajor: [f32::NAN; 9],
                residual_mm: f32::NAN,
            };
        };
        let q = nalgebra::UnitQuaternion::new_normalize(nalgebra::Quaternion::new(w, x, y, z));
        let m = q.to_rotation_matrix().into_inner();
        let mut rot = [0f32; 9];
        for j in 0..3 {
            for i in 0..3 {
                rot[3 * j + i] = m[(i, j)] as f32;
            }
        }
        Self {
            pos_mm: p.map(|v| (v * 1e3) as f32),
            rot_colmajor: rot,
            residual_mm,
        }
    }

    /// QTM marks an untracked body with NaN.
    pub fn tracked(&self) -> bool {
        self.pos_mm
            .iter()
            .chain(&self.rot_colmajor)
            .all(|x| x.is_finite())
    }

    /// Position in m and world_from_body as a quaternion `[w, x, y, z]` (NaN when
    /// untracked).
    pub fn pose_m_wxyz(&self) -> ([f64; 3], [f64; 4]) {
        let r = self.rot_colmajor.map(f64::from);
        // Column-major: element (row i, col j) = r[3 j + i].
        let m = nalgebra::Matrix3::new(r[0], r[3], r[6], r[1], r[4], r[7], r[2], r[5], r[8]);
        if !self.tracked() {
            return ([f64::NAN; 3], [f64::NAN; 4]);
        }
        // Closed form (Shepperd), then normalized: no iteration, any angle incl. 180°.
        let r = nalgebra::Rotation3::from_matrix_unchecked(m);
        let c = nalgebra::UnitQuaternion::from_rotation_matrix(&r).into_inner();
        let n = c.norm();
        let c = if n > 0.0 { c / n } else { c };
        (
            self.pos_mm.map(|x| f64::from(x) * 1e-3),
            [c.w, c.i, c.j, c.k],
        )
    }
}

/// A decoded data packet's 6DOF content (reused between packets).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame6d {
    pub timestamp_us: i64,
    pub frame_number: u32,
    pub bodies: Vec<Body6d>,
    pub drop_rate: u16,
    pub out_of_sync_rate: u16,
    /// Components other than 6D / 6D residual, skipped.
    pub skipped_components: u32,
}

/// A data packet with one 6D (or, with `residual`, 6D residual) component.
pub fn encode_data_6d(
    timestamp_us: i64,
    frame_number: u32,
    bodies: &[Body6d],
    residual: bool,
    out: &mut Vec<u8>,
) {
    packet(
        PACKET_DATA,
        |w| {
            w.bytes(&timestamp_us.to_le_bytes());
            w.u32(frame_number);
            w.u32(1);
            let at = w.len();
            w.u32(0);
            w.u32(if residual {
                COMPONENT_6D_RES
            } else {
                COMPONENT_6D
            });
            w.u32(bodies.len() as u32);
            w.u16(0);
            w.u16(0);
            for b in bodies {
                w.f32s(&b.pos_mm);
                w.f32s(&b.rot_colmajor);
                if residual {
                    w.f32(b.residual_mm);
                }
            }
            let n = (w.len() - at) as u32;
            w.patch_u32(at, n);
        },
        out,
    );
}

/// Decodes a whole data packet (header included) into `out`.
pub fn decode_data_into(pkt: &[u8], out: &mut Frame6d) -> Result<(), DecodeError> {
    let Some((kind, body, used)) = split_packet(pkt)? else {
        return Err(DecodeError::Short(pkt.len()));
    };
    if used != pkt.len() {
        return Err(DecodeError::BadSize(used));
    }
    if kind != PACKET_DATA {
        return Err(DecodeError::WrongType(kind));
    }
    out.bodies.clear();
    out.skipped_components = 0;
    let mut r = Reader::new(body);
    out.timestamp_us =
        i64::from_le_bytes(r.bytes(8)?.try_into().map_err(|_| DecodeError::Short(0))?);
    out.frame_number = r.u32()?;
    let n = r.u32()?;
    for _ in 0..n {
        let at = r.pos();
        let size = r.u32()? as usize;
        let kind = r.u32()?;
        if size < 8 || size - 8 > r.remaining() {
            return Err(DecodeError::BadComponent { kind, size, at });
        }
        let comp = r.bytes(size - 8)?;
        match kind {
            COMPONENT_6D | COMPONENT_6D_RES => {
                let per = if kind == COMPONENT_6D_RES { 52 } else { 48 };
                let mut c = Reader::new(comp);
                let count = c.u32()?;
                out.drop_rate = c.u16()?;
                out.out_of_sync_rate = c.u16()?;
                if (count as usize).saturating_mul(per) != c.remaining() {
                    return Err(DecodeError::BadBodyCount { count, size });
                }
                for _ in 0..count {
                    let pos_mm = c.f32x3()?;
                    let mut rot = [0f32; 9];
                    for x in &mut rot {
                        *x = c.f32()?;
                    }
                    let residual_mm = if kind == COMPONENT_6D_RES {
                        c.f32()?
                    } else {
                        f32::NAN
                    };
                    out.bodies.push(Body6d {
                        pos_mm,
                        rot_colmajor: rot,
                        residual_mm,
                    });
                }
            }
            _ => out.skipped_components += 1,
        }
    }
    Ok(())
}

/// A client command as the server sees it (case-insensitive keywords).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    Version(String),
    QtmVersion,
    ByteOrder,
    GetState,
    GetParameters(Vec<String>),
    /// Components (lower case) and, for "UDP:port" / "UDP:addr:port", the port.
    StreamFrames {
        components: Vec<String>,
        udp_port: Option<u16>,
    },
    StreamFramesStop,
    GetCurrentFrame(Vec<String>),
    Other(String),
}

pub fn parse_command(line: &str) -> Command {
    let words: Vec<&str> = line.split_whitespace().collect();
    let lower: Vec<String> = words.iter().map(|w| w.to_ascii_lowercase()).collect();
    match lower.first().map(String::as_str) {
        Some("version") => Command::Version(words.get(1).unwrap_or(&"").to_string()),
        Some("qtmversion") => Command::QtmVersion,
        Some("byteorder") => Command::ByteOrder,
        Some("getstate") => Command::GetState,
        Some("getparameters") => Command::GetParameters(lower[1..].to_vec()),
        Some("getcurrentframe") => Command::GetCurrentFrame(lower[1..].to_vec()),
        Some("streamframes") => {
            if lower.get(1).map(String::as_str) == Some("stop") {
                return Command::StreamFramesStop;
            }
            let mut udp_port = None;
            let mut components = Vec::new();
            for w in lower.iter().skip(1) {
                if let Some(rest) = w.strip_prefix("udp:") {
                    udp_port = rest.rsplit(':').next().and_then(|p| p.parse().ok());
                } else if w == "allframes" || w.starts_with("frequency") {
                } else {
                    components.push(w.clone());
                }
            }
            Command::StreamFrames {
                components,
                udp_port,
            }
        }
        _ => Command::Other(line.to_string()),
    }
}

/// The `GetParameters 6D` answer: the bodies' names, in index order.
pub fn encode_6d_parameters(version: &str, names: &[&str], out: &mut Vec<u8>) {
    let mut xml = format!(
        "<QTM_Parameters_Ver_{version}><The_6D><Bodies>{}</Bodies>",
        names.len()
    );
    for n in names {
        let esc = n
            .replace('&', "&amp;")
            .replace('<', "&lt;")
            .replace('>', "&gt;");
        xml.push_str(&format!(
            "<Body><Name>{esc}</Name><Color R=\"0\" G=\"0\" B=\"255\"/><Points></Points></Body>"
        ));
    }
    xml.push_str("</The_6D></QTM_Parameters_Ver_");
    xml.push_str(version);
    xml.push('>');
    encode_text(PACKET_XML, &xml, out);
}

/// Body names from a `GetParameters 6D` XML answer (a tolerant scan of
/// `<Body><Name>…</Name>`, in order).
pub fn body_names(xml: &str) -> Vec<String> {
    let mut names = Vec::new();
    let mut rest = xml;
    while let Some(i) = rest.find("<Body>") {
        rest = &rest[i + 6..];
        let end = rest.find("</Body>").unwrap_or(rest.len());
        let body = &rest[..end];
        if let (Some(a), Some(b)) = (body.find("<Name>"), body.find("</Name>")) {
            if a + 6 <= b {
                names.push(
                    body[a + 6..b]
                        .replace("&lt;", "<")
                        .replace("&gt;", ">")
                        .replace("&amp;", "&"),
                );
            }
        }
        rest = &rest[end..];
    }
    names
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body(k: f32) -> Body6d {
        Body6d {
            pos_mm: [100.0 * k, -250.0, 1500.0],
            rot_colmajor: [0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            residual_mm: 0.5,
        }
    }

    #[test]
    fn data_packets_round_trip_with_and_without_residual() {
        for res in [false, true] {
            let mut buf = Vec::new();
            encode_data_6d(123_456_789, 42, &[body(1.0), body(2.0)], res, &mut buf);
            let mut f = Frame6d::default();
            decode_data_into(&buf, &mut f).unwrap();
            assert_eq!((f.timestamp_us, f.frame_number), (123_456_789, 42));
            assert_eq!(f.bodies.len(), 2);
            assert_eq!(f.bodies[1].pos_mm, body(2.0).pos_mm);
            assert_eq!(f.bodies[1].rot_colmajor, body(2.0).rot_colmajor);
            assert_eq!(f.bodies[1].residual_mm.is_nan(), !res);
            for n in 0..buf.len() {
                assert!(decode_data_into(&buf[..n], &mut f).is_err());
            }
        }
    }

    #[test]
    fn column_major_rotation_gives_the_right_quaternion() {
        // Columns (0,1,0), (-1,0,0), (0,0,1): body x → world y: +90° about z.
        let (p, q) = body(1.0).pose_m_wxyz();
        assert!((p[0] - 0.1).abs() < 1e-9 && (p[2] - 1.5).abs() < 1e-6);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let s = if q[0] < 0.0 { -1.0 } else { 1.0 };
        let q = q.map(|x| s * x);
        assert!(
            (q[0] - h).abs() < 1e-6 && (q[3] - h).abs() < 1e-6 && q[1].abs() < 1e-6,
            "{q:?}"
        );
    }

    #[test]
    fn from_pose_and_pose_m_wxyz_round_trip() {
        let q = nalgebra::UnitQuaternion::from_euler_angles(0.2, -0.4, 1.1).into_inner();
        let b = Body6d::from_pose(Some(([0.5, -1.25, 2.0], [q.w, q.i, q.j, q.k])), 0.3);
        assert_eq!(b.pos_mm, [500.0, -1250.0, 2000.0]);
        let (p, r) = b.pose_m_wxyz();
        assert!((p[1] + 1.25).abs() < 1e-9);
        let s = if r[0] * q.w < 0.0 { -1.0 } else { 1.0 };
        for (a, c) in r.iter().zip([q.w, q.i, q.j, q.k]) {
            assert!((s * a - c).abs() < 1e-6, "{r:?}");
        }
        assert!(!Body6d::from_pose(None, 0.0).tracked());
    }

    #[test]
    fn a_half_turn_about_x_converts_exactly() {
        let b = Body6d {
            pos_mm: [0.0; 3],
            rot_colmajor: [1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0],
            residual_mm: 0.0,
        };
        let (_, q) = b.pose_m_wxyz();
        assert!(
            q[0].abs() < 1e-9 && (q[1].abs() - 1.0).abs() < 1e-9,
            "{q:?}"
        );
    }

    #[test]
    fn untracked_bodies_are_nan() {
        let b = Body6d {
            pos_mm: [f32::NAN; 3],
            rot_colmajor: [f32::NAN; 9],
            residual_mm: f32::NAN,
        };
        assert!(!b.tracked());
        assert!(body(1.0).tracked());
    }

    #[test]
    fn stream_splitting_and_commands() {
        let mut a = Vec::new();
        encode_text(PACKET_COMMAND, WELCOME, &mut a);
        let mut b = Vec::new();
        encode_event(1, &mut b);
        let mut s = a.clone();
        s.extend_from_slice(&b);
        let (k, body, used) = split_packet(&s).unwrap().unwrap();
        assert_eq!((k, text(body).unwrap()), (PACKET_COMMAND, WELCOME));
        let (k, _, used2) = split_packet(&s[used..]).unwrap().unwrap();
        assert_eq!((k, used + used2), (PACKET_EVENT, s.len()));
        assert_eq!(split_packet(&s[..5]).unwrap(), None);
        assert!(split_packet(&[3, 0, 0, 0, 1, 0, 0, 0]).is_err());
        assert_eq!(
            parse_command("Version 1.25"),
            Command::Version("1.25".into())
        );
        assert_eq!(
            parse_command("streamframes allframes UDP:127.0.0.1:6734 6DEuler 3DNoLabels"),
            Command::StreamFrames {
                components: vec!["6deuler".into(), "3dnolabels".into()],
                udp_port: Some(6734)
            }
        );
        assert_eq!(
            parse_command("StreamFrames Stop"),
            Command::StreamFramesStop
        );
        let mut x = Vec::new();
        encode_6d_parameters("1.25", &["incline", "a<b"], &mut x);
        let (_, body, _) = split_packet(&x).unwrap().unwrap();
        assert_eq!(body_names(text(body).unwrap()), vec!["incline", "a<b"]);
    }
}
