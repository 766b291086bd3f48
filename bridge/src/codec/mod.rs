//! MAVLink 2 framing for the bridge and the stand-in, with no transport and no clock.
//!
//! Data flow: the bridge's state machine ([`crate::link`]) and the sim's autopilot
//! stand-in ([`crate::standin`]) build [`MavMessage`]s with the helpers here, an
//! [`Encoder`] turns them into bytes in a caller-provided buffer (per-link sequence
//! counter, optional MAVLink 2 signing), and a [`Decoder`] finds and checks frames in
//! received bytes, counting everything it rejects in [`DecodeStats`].
//!
//! The message layouts, CRC extras and the SHA-256 signature come from the `mavlink`
//! crate (`mavlink::dialects::common`); framing, signing time stamps and the
//! rejection bookkeeping are done here so that they take time as an argument and
//! never allocate. Only MAVLink 2 is sent or accepted; MAVLink 1 bytes are garbage
//! to the decoder.

use mavlink::dialects::common::MavMessage;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};

pub use mavlink::dialects::common;

pub mod frames;
mod messages;
mod px4;
mod stream;

pub use messages::*;
pub use px4::Px4Mode;
pub use stream::StreamDecoder;

/// Largest MAVLink 2 frame (header, 255-byte payload, CRC, signature), bytes.
pub const MAX_FRAME_LEN: usize = mavlink::consts::MAX_FRAME_SIZE;

const STX_V2: u8 = mavlink::MAV_STX_V2;
const HEADER_LEN: usize = 10; // STX + 9 header bytes
const CRC_LEN: usize = 2;
const SIGNATURE_LEN: usize = 13;
const IFLAG_SIGNED: u8 = 0x01;
/// 48-bit signing time stamps wrap here.
const TIMESTAMP_MASK: u64 = (1 << 48) - 1;
/// Offset of the MAVLink signing epoch (2015-01-01 00:00:00 UTC) from the Unix epoch, s.
const SIGNING_EPOCH_UNIX_S: u64 = 1_420_070_400;
/// A new signed stream may start at most one minute (in 10 µs units) behind the newest
/// time stamp seen (the rule of the MAVLink reference implementations).
const NEW_STREAM_WINDOW: u64 = 60 * 100_000;

/// The MAVLink signing time stamp (10 µs units since 2015-01-01 UTC) of a Unix time in
/// ns. Times before 2015 give 0.
pub fn signing_timestamp(unix_time_ns: u64) -> u64 {
    (unix_time_ns / 10_000).saturating_sub(SIGNING_EPOCH_UNIX_S * 100_000) & TIMESTAMP_MASK
}

/// A 32-byte MAVLink 2 signing key. `Debug` does not print it.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; 32]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("SigningKey(..)")
    }
}

/// Why a signing key file's contents were refused.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum KeyError {
    #[error("signing key must be 32 raw bytes or 64 hexadecimal digits, got {0} bytes")]
    BadLength(usize),
    #[error("signing key has a non-hexadecimal character")]
    NotHex,
}

impl SigningKey {
    pub fn new(bytes: [u8; 32]) -> Self {
        Self(bytes)
    }
    pub fn as_bytes(&self) -> &[u8; 32] {
        &self.0
    }
    /// Parses a key file: exactly 32 raw bytes, or 64 hexadecimal digits (surrounding
    /// white space ignored).
    pub fn parse(contents: &[u8]) -> Result<Self, KeyError> {
        let text = contents.trim_ascii();
        if text.len() == 64 && text.iter().all(u8::is_ascii_hexdigit) {
            let mut key = [0u8; 32];
            for (i, pair) in text.chunks_exact(2).enumerate() {
                let hex = std::str::from_utf8(pair).map_err(|_| KeyError::NotHex)?;
                key[i] = u8::from_str_radix(hex, 16).map_err(|_| KeyError::NotHex)?;
            }
            return Ok(Self(key));
        }
        if contents.len() == 32 {
            let mut key = [0u8; 32];
            key.copy_from_slice(contents);
            return Ok(Self(key));
        }
        if text.len() == 64 {
            return Err(KeyError::NotHex);
        }
        Err(KeyError::BadLength(contents.len()))
    }
}

/// Why a frame could not be written.
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    #[error("output buffer holds {have} bytes, the frame needs {need}")]
    BufferTooSmall { need: usize, have: usize },
}

#[derive(Clone, Debug)]
struct Signer {
    key: SigningKey,
    link_id: u8,
    last_timestamp: u64,
}

/// MAVLink 2 frame writer of one link: fixed system and component id, a sequence
/// counter that increments (mod 256) with every frame written, optional signing.
#[derive(Clone, Debug)]
pub struct Encoder {
    system_id: u8,
    component_id: u8,
    sequence: u8,
    signer: Option<Signer>,
}

impl Encoder {
    pub fn new(system_id: u8, component_id: u8) -> Self {
        Self {
            system_id,
            component_id,
            sequence: 0,
            signer: None,
        }
    }

    /// Signs every frame with `key` on link `link_id`.
    pub fn with_signing(mut self, key: SigningKey, link_id: u8) -> Self {
        self.signer = Some(Signer {
            key,
            link_id,
            last_timestamp: 0,
        });
        self
    }

    pub fn system_id(&self) -> u8 {
        self.system_id
    }
    pub fn component_id(&self) -> u8 {
        self.component_id
    }
    /// Sequence number the next frame will carry.
    pub fn next_sequence(&self) -> u8 {
        self.sequence
    }
    pub fn is_signing(&self) -> bool {
        self.signer.is_some()
    }

    /// Writes `msg` as one MAVLink 2 frame into the start of `out` and returns its
    /// length. `timestamp_10us` is the signing time stamp ([`signing_timestamp`]); it is
    /// ignored when not signing, and raised to one past the previous frame's when it
    /// does not increase. On error nothing is consumed (sequence, time stamp).
    pub fn encode(
        &mut self,
        msg: &MavMessage,
        timestamp_10us: u64,
        out: &mut [u8],
    ) -> Result<usize, EncodeError> {
        let mut raw = MAVLinkV2MessageRaw::new();
        let header = MavHeader {
            system_id: u32::from(self.system_id),
            component_id: self.component_id,
            sequence: self.sequence,
        };
        let mut new_timestamp = None;
        match &self.signer {
            None => raw.serialize_message(header, msg),
            Some(signer) => {
                raw.serialize_message_for_signing(header, msg);
                let ts = timestamp_10us.max(signer.last_timestamp + 1) & TIMESTAMP_MASK;
                *raw.signature_link_id_mut() = signer.link_id;
                raw.signature_timestamp_bytes_mut()
                    .copy_from_slice(&ts.to_le_bytes()[..6]);
                let mut signature = [0u8; 6];
                raw.calculate_signature(signer.key.as_bytes(), &mut signature);
                raw.signature_value_mut().copy_from_slice(&signature);
                new_timestamp = Some(ts);
            }
        }
        let bytes = raw.raw_bytes();
        if out.len() < bytes.len() {
            return Err(EncodeError::BufferTooSmall {
                need: bytes.len(),
                have: out.len(),
            });
        }
        out[..bytes.len()].copy_from_slice(bytes);
        self.sequence = self.sequence.wrapping_add(1);
        if let (Some(signer), Some(ts)) = (&mut self.signer, new_timestamp) {
            signer.last_timestamp = ts;
        }
        Ok(bytes.len())
    }
}

/// Frames kept in one [`Outbox`].
pub const OUTBOX_FRAMES: usize = 12;

/// Fixed-capacity list of encoded frames that a state machine hands to its transport
/// (no allocation). Frames can be sent one datagram each ([`frames`](Self::frames)) or
/// concatenated in one datagram ([`as_bytes`](Self::as_bytes)).
#[derive(Clone)]
pub struct Outbox {
    buf: [u8; OUTBOX_FRAMES * MAX_FRAME_LEN],
    ends: [usize; OUTBOX_FRAMES],
    len: usize,
    /// Set when the contents were handed out; the next push starts a new batch.
    handed_out: bool,
    dropped: u64,
}

impl std::fmt::Debug for Outbox {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Outbox")
            .field("frames", &self.len)
            .field("dropped", &self.dropped)
            .finish()
    }
}

impl Default for Outbox {
    fn default() -> Self {
        Self {
            buf: [0; OUTBOX_FRAMES * MAX_FRAME_LEN],
            ends: [0; OUTBOX_FRAMES],
            len: 0,
            handed_out: false,
            dropped: 0,
        }
    }
}

impl Outbox {
    /// Encodes `msg` at the end; returns false (and counts a drop) when full.
    pub fn push(&mut self, enc: &mut Encoder, msg: &MavMessage, timestamp_10us: u64) -> bool {
        if self.handed_out {
            self.clear();
        }
        if self.len == OUTBOX_FRAMES {
            self.dropped += 1;
            return false;
        }
        let start = self.bytes_len();
        match enc.encode(msg, timestamp_10us, &mut self.buf[start..]) {
            Ok(n) => {
                self.ends[self.len] = start + n;
                self.len += 1;
                true
            }
            Err(_) => {
                self.dropped += 1;
                false
            }
        }
    }
    /// Drops the contents if they were handed out (call at the start of a tick).
    pub fn begin_batch(&mut self) {
        if self.handed_out {
            self.clear();
        }
    }
    pub fn clear(&mut self) {
        self.len = 0;
        self.handed_out = false;
    }
    /// Marks the contents as handed to the transport: the next push starts afresh.
    pub fn hand_out(&mut self) -> &Self {
        self.handed_out = true;
        self
    }
    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
    /// Frames that did not fit since creation.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
    fn bytes_len(&self) -> usize {
        if self.len == 0 {
            0
        } else {
            self.ends[self.len - 1]
        }
    }
    /// All frames back to back.
    pub fn as_bytes(&self) -> &[u8] {
        &self.buf[..self.bytes_len()]
    }
    /// Each frame's bytes, in order.
    pub fn frames(&self) -> impl Iterator<Item = &[u8]> + '_ {
        (0..self.len).map(move |i| {
            let start = if i == 0 { 0 } else { self.ends[i - 1] };
            &self.buf[start..self.ends[i]]
        })
    }
}

/// Signature state of an accepted frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Signature {
    /// No signature block.
    Unsigned,
    /// Signed, and the signature matched the decoder's key.
    Verified { link_id: u8, timestamp_10us: u64 },
    /// Signed, but the decoder has no key to check it with.
    Unchecked { link_id: u8, timestamp_10us: u64 },
}

/// One accepted frame: its header and parsed message.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub system_id: u8,
    pub component_id: u8,
    pub sequence: u8,
    pub signature: Signature,
    pub msg: MavMessage,
}

/// What the decoder accepted and rejected. A malformed candidate frame is counted
/// once; bytes inside an already rejected candidate are not counted again, but a valid
/// frame found inside one is still accepted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct DecodeStats {
    /// Frames accepted.
    pub frames_ok: u64,
    /// Runs of bytes that do not start with the MAVLink 2 marker 0xFD (includes MAVLink 1).
    pub bad_magic: u64,
    /// Candidates whose declared length runs past the end of the data.
    pub truncated: u64,
    /// Candidates with incompatibility flags other than "signed" (unsupported).
    pub bad_flags: u64,
    /// Candidates whose message id is not in the common dialect (CRC not checkable).
    pub unknown_msg_id: u64,
    /// Candidates whose CRC does not match.
    pub bad_crc: u64,
    /// Valid CRC, but the payload does not parse (e.g. an out-of-range enum).
    pub bad_payload: u64,
    /// Unsigned frames refused because signing is required.
    pub unsigned_rejected: u64,
    /// Signed frames whose signature does not match the key.
    pub bad_signature: u64,
    /// Signed frames with a time stamp not newer than their stream's last one (replay).
    pub stale_timestamp: u64,
    /// Bytes not part of any accepted frame.
    pub bytes_skipped: u64,
}

impl DecodeStats {
    /// Every rejected candidate, whatever the reason.
    pub fn malformed(&self) -> u64 {
        self.bad_magic
            + self.truncated
            + self.bad_flags
            + self.unknown_msg_id
            + self.bad_crc
            + self.bad_payload
            + self.unsigned_rejected
            + self.bad_signature
            + self.stale_timestamp
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Reject {
    Truncated,
    BadFlags,
    UnknownMsgId,
    BadCrc,
    BadPayload,
    Unsigned,
    BadSignature,
    Stale,
}

/// Signed streams remembered for replay protection (link id, system, component).
const STREAMS: usize = 16;

#[derive(Clone, Copy, Debug, Default)]
struct Stream {
    link_id: u8,
    system_id: u8,
    component_id: u8,
    timestamp: u64,
    used: bool,
}

/// Finds, checks and parses MAVLink 2 frames in received bytes.
///
/// Without a key, signed frames are accepted unchecked (as MAVLink receivers without
/// a key do). With a key, a signature must match, its time stamp must be newer than
/// the last accepted one of the same stream, and unsigned frames are refused.
#[derive(Clone, Debug)]
pub struct Decoder {
    key: Option<SigningKey>,
    allow_unsigned: bool,
    streams: [Stream; STREAMS],
    newest_timestamp: u64,
    stats: DecodeStats,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    pub fn new() -> Self {
        Self {
            key: None,
            allow_unsigned: true,
            streams: [Stream::default(); STREAMS],
            newest_timestamp: 0,
            stats: DecodeStats::default(),
        }
    }

    /// Requires frames signed with `key` (unsigned ones are counted and dropped).
    pub fn with_signing(mut self, key: SigningKey) -> Self {
        self.key = Some(key);
        self.allow_unsigned = false;
        self
    }

    pub fn stats(&self) -> &DecodeStats {
        &self.stats
    }

    /// The frames of one datagram (or any complete chunk): a candidate that runs past
    /// the end is counted as truncated.
    pub fn frames<'d, 'b>(&'d mut self, bytes: &'b [u8]) -> Frames<'d, 'b> {
        Frames {
            dec: self,
            buf: bytes,
            pos: 0,
            suppress_until: 0,
            stream: false,
            last_len: 0,
        }
    }

    /// The frames at the start of a byte stream (serial): a candidate that runs past
    /// the end stops the iteration uncounted; [`Frames::consumed`] tells how many bytes
    /// may be discarded, the rest must be kept for the next read.
    pub fn stream_frames<'d, 'b>(&'d mut self, bytes: &'b [u8]) -> Frames<'d, 'b> {
        Frames {
            dec: self,
            buf: bytes,
            pos: 0,
            suppress_until: 0,
            stream: true,
            last_len: 0,
        }
    }

    /// All frames of a datagram into `f`; returns how many were accepted.
    pub fn decode_each(&mut self, bytes: &[u8], mut f: impl FnMut(Frame)) -> usize {
        let mut n = 0;
        for frame in self.frames(bytes) {
            n += 1;
            f(frame);
        }
        n
    }

    fn count(&mut self, reject: Reject) {
        let s = &mut self.stats;
        match reject {
            Reject::Truncated => s.truncated += 1,
            Reject::BadFlags => s.bad_flags += 1,
            Reject::UnknownMsgId => s.unknown_msg_id += 1,
            Reject::BadCrc => s.bad_crc += 1,
            Reject::BadPayload => s.bad_payload += 1,
            Reject::Unsigned => s.unsigned_rejected += 1,
            Reject::BadSignature => s.bad_signature += 1,
            Reject::Stale => s.stale_timestamp += 1,
        }
    }

    /// Checks the candidate at the start of `bytes` (which starts with 0xFD). On
    /// rejection also returns the end of the candidate as declared by its header.
    fn try_frame(&mut self, bytes: &[u8]) -> Result<(Frame, usize), (Reject, usize)> {
        if bytes.len() < HEADER_LEN {
            return Err((Reject::Truncated, bytes.len()));
        }
        let payload_len = usize::from(bytes[1]);
        let iflags = bytes[2];
        if iflags & !IFLAG_SIGNED != 0 {
            return Err((Reject::BadFlags, 1));
        }
        let signed = iflags & IFLAG_SIGNED != 0;
        let total = HEADER_LEN + payload_len + CRC_LEN + if signed { SIGNATURE_LEN } else { 0 };
        if bytes.len() < total {
            return Err((Reject::Truncated, bytes.len()));
        }
        let frame = &bytes[..total];
        let msg_id = u32::from_le_bytes([frame[7], frame[8], frame[9], 0]);
        if MavMessage::default_message_from_id(msg_id).is_none() {
            return Err((Reject::UnknownMsgId, total));
        }
        let crc_end = HEADER_LEN + payload_len;
        let crc = u16::from_le_bytes([frame[crc_end], frame[crc_end + 1]]);
        if crc != mavlink::calculate_crc(&frame[1..crc_end], MavMessage::extra_crc(msg_id)) {
            return Err((Reject::BadCrc, total));
        }
        let (system_id, component_id) = (frame[5], frame[6]);
        let signature = if signed {
            let sig = &frame[crc_end + CRC_LEN..];
            let link_id = sig[0];
            let mut ts = [0u8; 8];
            ts[..6].copy_from_slice(&sig[1..7]);
            let timestamp_10us = u64::from_le_bytes(ts);
            match &self.key {
                None => Signature::Unchecked {
                    link_id,
                    timestamp_10us,
                },
                Some(key) => {
                    let mut raw = MAVLinkV2MessageRaw::new();
                    raw.as_mut_slice()[..total].copy_from_slice(frame);
                    let mut expected = [0u8; 6];
                    raw.calculate_signature(key.as_bytes(), &mut expected);
                    if expected != sig[7..13] {
                        return Err((Reject::BadSignature, total));
                    }
                    if !self.accept_timestamp(link_id, system_id, component_id, timestamp_10us) {
                        return Err((Reject::Stale, total));
                    }
                    Signature::Verified {
                        link_id,
                        timestamp_10us,
                    }
                }
            }
        } else {
            if !self.allow_unsigned {
                return Err((Reject::Unsigned, total));
            }
            Signature::Unsigned
        };
        let msg = MavMessage::parse(MavlinkVersion::V2, msg_id, &frame[HEADER_LEN..crc_end])
            .map_err(|_| (Reject::BadPayload, total))?;
        Ok((
            Frame {
                system_id,
                component_id,
                sequence: frame[4],
                signature,
                msg,
            },
            total,
        ))
    }

    /// Replay check of a verified signature; records the time stamp when accepted.
    fn accept_timestamp(&mut self, link_id: u8, system_id: u8, component_id: u8, ts: u64) -> bool {
        let found = self.streams.iter().position(|s| {
            s.used
                && s.link_id == link_id
                && s.system_id == system_id
                && s.component_id == component_id
        });
        let slot = match found {
            Some(i) => {
                if ts <= self.streams[i].timestamp {
                    return false;
                }
                i
            }
            None => {
                if ts + NEW_STREAM_WINDOW < self.newest_timestamp {
                    return false;
                }
                // Free slot, else the stream with the oldest time stamp.
                self.streams
                    .iter()
                    .position(|s| !s.used)
                    .unwrap_or_else(|| {
                        let mut oldest = 0;
                        for (i, s) in self.streams.iter().enumerate() {
                            if s.timestamp < self.streams[oldest].timestamp {
                                oldest = i;
                            }
                        }
                        oldest
                    })
            }
        };
        self.streams[slot] = Stream {
            link_id,
            system_id,
            component_id,
            timestamp: ts,
            used: true,
        };
        self.newest_timestamp = self.newest_timestamp.max(ts);
        true
    }
}

/// Iterator over the frames of a chunk of bytes; see [`Decoder::frames`].
pub struct Frames<'d, 'b> {
    dec: &'d mut Decoder,
    buf: &'b [u8],
    pos: usize,
    /// Rejections starting before this index lie inside an already counted candidate.
    suppress_until: usize,
    stream: bool,
    last_len: usize,
}

impl Frames<'_, '_> {
    /// Length of the frame last returned, bytes.
    pub fn last_frame_len(&self) -> usize {
        self.last_len
    }

    /// Bytes fully processed so far (all of them once the iterator returned `None`,
    /// except an incomplete frame at the end of a stream).
    pub fn consumed(&self) -> usize {
        self.pos
    }
}

impl Iterator for Frames<'_, '_> {
    type Item = Frame;

    fn next(&mut self) -> Option<Frame> {
        loop {
            let pos = self.pos;
            if pos >= self.buf.len() {
                return None;
            }
            let start = match self.buf[pos..].iter().position(|&b| b == STX_V2) {
                Some(off) => pos + off,
                None => self.buf.len(),
            };
            if start > pos {
                if pos >= self.suppress_until {
                    self.dec.stats.bad_magic += 1;
                }
                self.dec.stats.bytes_skipped += (start - pos) as u64;
                self.pos = start;
                if start == self.buf.len() {
                    return None;
                }
            }
            match self.dec.try_frame(&self.buf[start..]) {
                Ok((frame, len)) => {
                    self.pos = start + len;
                    self.last_len = len;
                    self.dec.stats.frames_ok += 1;
                    return Some(frame);
                }
                Err((Reject::Truncated, _)) if self.stream => {
                    // Wait for the rest of this frame.
                    return None;
                }
                Err((reject, claimed_len)) => {
                    if start >= self.suppress_until {
                        self.dec.count(reject);
                    }
                    self.suppress_until = self.suppress_until.max(start + claimed_len);
                    self.dec.stats.bytes_skipped += 1;
                    self.pos = start + 1;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn enc() -> Encoder {
        Encoder::new(1, 191)
    }

    #[test]
    fn sequence_increments_per_frame_and_wraps() {
        let mut e = enc();
        let mut buf = [0u8; MAX_FRAME_LEN];
        for i in 0..300u32 {
            assert_eq!(u32::from(e.next_sequence()), i % 256);
            let n = e.encode(&heartbeat_onboard(), 0, &mut buf).unwrap();
            assert_eq!(buf[4], (i % 256) as u8);
            assert!(n > 12);
        }
    }

    #[test]
    fn too_small_buffer_is_an_error_and_consumes_no_sequence() {
        let mut e = enc();
        let mut buf = [0u8; 8];
        assert!(matches!(
            e.encode(&heartbeat_onboard(), 0, &mut buf),
            Err(EncodeError::BufferTooSmall { .. })
        ));
        assert_eq!(e.next_sequence(), 0);
    }

    #[test]
    fn round_trip_keeps_header_and_fields() {
        let mut e = enc();
        let mut buf = [0u8; MAX_FRAME_LEN];
        let msg = actuator_control_target(123_456, 1, 1, [0.1, 0.2, 0.3, 0.4]);
        let n = e.encode(&msg, 0, &mut buf).unwrap();
        let mut d = Decoder::new();
        let frames: Vec<Frame> = d.frames(&buf[..n]).collect();
        assert_eq!(frames.len(), 1);
        assert_eq!(
            (
                frames[0].system_id,
                frames[0].component_id,
                frames[0].sequence
            ),
            (1, 191, 0)
        );
        assert_eq!(frames[0].msg, msg);
        assert_eq!(frames[0].signature, Signature::Unsigned);
    }

    #[test]
    fn signed_frames_verify_and_replays_are_refused() {
        let key = SigningKey::new([7; 32]);
        let mut e = enc().with_signing(key.clone(), 3);
        let mut buf = [0u8; MAX_FRAME_LEN];
        let n = e.encode(&heartbeat_onboard(), 1000, &mut buf).unwrap();
        let mut d = Decoder::new().with_signing(key);
        assert_eq!(d.frames(&buf[..n]).count(), 1);
        // The same bytes again: same time stamp on the same stream.
        assert_eq!(d.frames(&buf[..n]).count(), 0);
        assert_eq!(d.stats().stale_timestamp, 1);
        let mut wrong = Decoder::new().with_signing(SigningKey::new([8; 32]));
        assert_eq!(wrong.frames(&buf[..n]).count(), 0);
        assert_eq!(wrong.stats().bad_signature, 1);
    }

    #[test]
    fn unsigned_frames_are_refused_when_signing_is_required() {
        let mut e = enc();
        let mut buf = [0u8; MAX_FRAME_LEN];
        let n = e.encode(&heartbeat_onboard(), 0, &mut buf).unwrap();
        let mut d = Decoder::new().with_signing(SigningKey::new([1; 32]));
        assert_eq!(d.frames(&buf[..n]).count(), 0);
        assert_eq!(d.stats().unsigned_rejected, 1);
    }

    #[test]
    fn signing_timestamps_increase_even_when_time_does_not() {
        let mut e = enc().with_signing(SigningKey::new([2; 32]), 0);
        let mut a = [0u8; MAX_FRAME_LEN];
        let mut b = [0u8; MAX_FRAME_LEN];
        let na = e.encode(&heartbeat_onboard(), 500, &mut a).unwrap();
        let nb = e.encode(&heartbeat_onboard(), 500, &mut b).unwrap();
        let ts = |f: &[u8]| {
            let mut t = [0u8; 8];
            t[..6].copy_from_slice(&f[f.len() - 12..f.len() - 6]);
            u64::from_le_bytes(t)
        };
        assert_eq!(ts(&a[..na]), 500);
        assert_eq!(ts(&b[..nb]), 501);
    }

    #[test]
    fn signing_timestamp_counts_10us_from_2015() {
        assert_eq!(signing_timestamp(SIGNING_EPOCH_UNIX_S * 1_000_000_000), 0);
        assert_eq!(
            signing_timestamp(SIGNING_EPOCH_UNIX_S * 1_000_000_000 + 1_000_000_000),
            100_000
        );
        assert_eq!(signing_timestamp(0), 0);
    }

    #[test]
    fn key_file_parses_hex_or_raw() {
        let hex = "00".repeat(31) + "ff\n";
        let k = SigningKey::parse(hex.as_bytes()).unwrap();
        assert_eq!(k.as_bytes()[31], 0xff);
        assert_eq!(
            SigningKey::parse(&[5u8; 32]).unwrap().as_bytes(),
            &[5u8; 32]
        );
        assert_eq!(SigningKey::parse(b"abc"), Err(KeyError::BadLength(3)));
        assert_eq!(
            SigningKey::parse("zz".repeat(32).as_bytes()),
            Err(KeyError::NotHex)
        );
    }

    #[test]
    fn px4_custom_mode_encoding_matches_px4() {
        assert_eq!(Px4Mode::Offboard.custom_mode(), 6 << 16);
        assert_eq!(Px4Mode::AutoLand.custom_mode(), (4 << 16) | (6 << 24));
        for m in [
            Px4Mode::Manual,
            Px4Mode::Altctl,
            Px4Mode::Posctl,
            Px4Mode::Acro,
            Px4Mode::Offboard,
            Px4Mode::Stabilized,
            Px4Mode::AutoLoiter,
            Px4Mode::AutoLand,
            Px4Mode::AutoRtl,
        ] {
            assert_eq!(Px4Mode::from_custom_mode(m.custom_mode()), Some(m));
        }
    }

    #[test]
    fn level_yaw_zero_is_identity_in_ned() {
        // R = diag(1,-1,-1): π about x_W.
        let q = frames::quat_ned_from_world([0.0, 1.0, 0.0, 0.0]);
        assert_eq!(q, [1.0, 0.0, 0.0, 0.0]);
        assert_eq!(frames::ned_from_world([1.0, 2.0, 3.0]), [1.0, -2.0, -3.0]);
    }

    #[test]
    fn stream_mode_keeps_an_incomplete_tail() {
        let mut e = enc();
        let mut buf = [0u8; 2 * MAX_FRAME_LEN];
        let n1 = e.encode(&heartbeat_onboard(), 0, &mut buf).unwrap();
        let n2 = e.encode(&heartbeat_onboard(), 0, &mut buf[n1..]).unwrap();
        let mut d = Decoder::new();
        let mut it = d.stream_frames(&buf[..n1 + n2 - 3]);
        assert!(it.next().is_some());
        assert!(it.next().is_none());
        assert_eq!(it.consumed(), n1);
        assert_eq!(d.stats().truncated, 0);
    }
}
