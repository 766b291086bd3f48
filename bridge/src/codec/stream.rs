//! Byte-stream (serial) decoding: frames cut anywhere across reads decode once.
//!
//! - keeps the unfinished tail of each read for the next one;
//! - garbage is skipped and counted by the [`Decoder`] (resynchronising on 0xFD);
//! - the kept tail is bounded ([`StreamDecoder::CAPACITY`]): a stuck candidate can
//!   never hold more than one largest frame.

use super::{DecodeStats, Decoder, Frame, MAX_FRAME_LEN};

/// A [`Decoder`] plus the bytes of an unfinished frame, for one stream link.
#[derive(Clone, Debug, Default)]
pub struct StreamDecoder {
    dec: Decoder,
    buf: Vec<u8>,
}

impl StreamDecoder {
    /// Bytes kept between reads at most (two largest frames).
    pub const CAPACITY: usize = 2 * MAX_FRAME_LEN;

    pub fn new(dec: Decoder) -> Self {
        Self {
            dec,
            buf: Vec::with_capacity(Self::CAPACITY + 4096),
        }
    }
    pub fn stats(&self) -> &DecodeStats {
        self.dec.stats()
    }
    pub fn decoder_mut(&mut self) -> &mut Decoder {
        &mut self.dec
    }
    /// Bytes waiting for the rest of their frame.
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    /// Appends `bytes` (one read, any length) and hands every completed frame to `f`;
    /// returns the number of frames.
    pub fn push(&mut self, bytes: &[u8], mut f: impl FnMut(Frame)) -> usize {
        let mut n = 0;
        let mut rest = bytes;
        while !rest.is_empty() {
            // Feed in slices so the buffer stays bounded whatever the read size.
            let take = rest.len().min(4096);
            self.buf.extend_from_slice(&rest[..take]);
            rest = &rest[take..];
            let consumed = {
                let mut it = self.dec.stream_frames(&self.buf);
                for frame in it.by_ref() {
                    n += 1;
                    f(frame);
                }
                it.consumed()
            };
            self.buf.drain(..consumed);
            if self.buf.len() > Self::CAPACITY {
                // Cannot happen with a valid length byte; drop the oldest bytes.
                let extra = self.buf.len() - Self::CAPACITY;
                self.buf.drain(..extra);
            }
        }
        n
    }
}

#[cfg(test)]
mod tests {
    use super::super::{heartbeat_onboard, Encoder};
    use super::*;

    #[test]
    fn frames_cut_at_every_point_decode_exactly_once() {
        let mut e = Encoder::new(1, 1);
        let mut bytes = Vec::new();
        let mut buf = [0u8; MAX_FRAME_LEN];
        for _ in 0..3 {
            let n = e.encode(&heartbeat_onboard(), 0, &mut buf).unwrap();
            bytes.extend_from_slice(&buf[..n]);
        }
        for cut in 0..=bytes.len() {
            let mut s = StreamDecoder::default();
            let a = s.push(&bytes[..cut], |_| {});
            let b = s.push(&bytes[cut..], |_| {});
            assert_eq!(a + b, 3, "cut at {cut}");
            assert_eq!(s.stats().malformed(), 0);
            assert_eq!(s.pending(), 0);
        }
    }

    #[test]
    fn garbage_between_frames_is_counted_and_skipped() {
        let mut e = Encoder::new(1, 1);
        let mut buf = [0u8; MAX_FRAME_LEN];
        let n = e.encode(&heartbeat_onboard(), 0, &mut buf).unwrap();
        let mut bytes = vec![0x11, 0x22, 0xfd, 0x05, 0x00];
        bytes.extend_from_slice(&buf[..n]);
        bytes.extend_from_slice(&[0x33; 7]);
        bytes.extend_from_slice(&buf[..n]);
        let mut s = StreamDecoder::default();
        let mut got = 0;
        for b in &bytes {
            got += s.push(std::slice::from_ref(b), |_| {});
        }
        assert_eq!(got, 2);
        assert!(s.stats().bad_magic >= 1);
    }
}
