//! Plain CDR (XCDR1, little endian), the encoding of PX4's uXRCE-DDS topics.
//!
//! - Each primitive is aligned to its size (8 at most), counted from the start of
//!   the body (the byte after the 4-byte encapsulation header); padding bytes are 0.
//! - `bool` is one byte, 0 or 1 (anything else is a decode error).
//! - Fixed arrays are their elements back to back; a struct is its fields in order,
//!   with no padding after the last one.
//! - A serialized payload is [`CDR_LE_HEADER`] followed by the body; RTPS writers
//!   add the header themselves, so the codec works on bodies.

/// Encapsulation header of a plain-CDR little-endian payload (CDR_LE, options 0).
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Why a body could not be decoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    /// The body ends before field `field` (needs `need` bytes, has `have`).
    #[error("truncated at {field}: need {need} bytes, have {have}")]
    Truncated {
        field: &'static str,
        need: usize,
        have: usize,
    },
    /// A `bool` byte other than 0 or 1.
    #[error("{field}: bool byte {value} is neither 0 nor 1")]
    BadBool { field: &'static str, value: u8 },
    /// Not a plain-CDR little-endian payload header.
    #[error("encapsulation header {0:02x?} is not CDR_LE")]
    BadHeader([u8; 4]),
}

/// Appends CDR to a buffer (the caller clears and reuses it: no allocation once it
/// has grown to the largest message).
#[derive(Debug)]
pub struct Writer<'a> {
    buf: &'a mut Vec<u8>,
    origin: usize,
}

impl<'a> Writer<'a> {
    /// A body starting at the current end of `buf`.
    pub fn new(buf: &'a mut Vec<u8>) -> Self {
        let origin = buf.len();
        Self { buf, origin }
    }
    fn align(&mut self, n: usize) {
        while (self.buf.len() - self.origin) % n != 0 {
            self.buf.push(0);
        }
    }
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub fn bool(&mut self, v: bool) {
        self.buf.push(u8::from(v));
    }
    pub fn u16(&mut self, v: u16) {
        self.align(2);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u64(&mut self, v: u64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn i64(&mut self, v: i64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    /// Body length so far, bytes.
    pub fn len(&self) -> usize {
        self.buf.len() - self.origin
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Reads CDR from a body.
#[derive(Debug)]
pub struct Reader<'a> {
    b: &'a [u8],
    pos: usize,
}

macro_rules! read_prim {
    ($name:ident, $t:ty, $n:expr) => {
        pub fn $name(&mut self, field: &'static str) -> Result<$t, CdrError> {
            let s = self.take($n, $n, field)?;
            let mut a = [0u8; $n];
            a.copy_from_slice(s);
            Ok(<$t>::from_le_bytes(a))
        }
    };
}

impl<'a> Reader<'a> {
    pub fn new(body: &'a [u8]) -> Self {
        Self { b: body, pos: 0 }
    }
    /// A reader of a full payload: checks and skips the CDR_LE header.
    pub fn with_header(payload: &'a [u8]) -> Result<Self, CdrError> {
        if payload.len() < 4 {
            return Err(CdrError::Truncated {
                field: "encapsulation header",
                need: 4,
                have: payload.len(),
            });
        }
        let h = [payload[0], payload[1], payload[2], payload[3]];
        // Options (bytes 2..4) may carry padding counts; only the kind matters.
        if h[0] != 0x00 || h[1] != 0x01 {
            return Err(CdrError::BadHeader(h));
        }
        Ok(Self::new(&payload[4..]))
    }
    fn take(&mut self, n: usize, align: usize, field: &'static str) -> Result<&'a [u8], CdrError> {
        let start = self.pos.div_ceil(align) * align;
        let end = start + n;
        if end > self.b.len() {
            return Err(CdrError::Truncated {
                field,
                need: end,
                have: self.b.len(),
            });
        }
        self.pos = end;
        Ok(&self.b[start..end])
    }
    pub fn u8(&mut self, field: &'static str) -> Result<u8, CdrError> {
        Ok(self.take(1, 1, field)?[0])
    }
    pub fn bool(&mut self, field: &'static str) -> Result<bool, CdrError> {
        match self.u8(field)? {
            0 => Ok(false),
            1 => Ok(true),
            value => Err(CdrError::BadBool { field, value }),
        }
    }
    read_prim!(u16, u16, 2);
    read_prim!(u32, u32, 4);
    read_prim!(i32, i32, 4);
    read_prim!(u64, u64, 8);
    read_prim!(i64, i64, 8);
    read_prim!(f32, f32, 4);
    read_prim!(f64, f64, 8);
    /// Bytes consumed so far.
    pub fn position(&self) -> usize {
        self.pos
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitives_are_aligned_to_their_size_from_the_body_start() {
        let mut buf = vec![0xAA]; // something before the body: not counted
        let mut w = Writer::new(&mut buf);
        w.u8(1);
        w.u16(0x0302);
        w.u8(4);
        w.u64(0x0c0b_0a09_0807_0605);
        assert_eq!(w.len(), 16);
        assert_eq!(
            &buf[1..],
            &[1, 0, 2, 3, 4, 0, 0, 0, 5, 6, 7, 8, 9, 10, 11, 12]
        );
        let mut r = Reader::new(&buf[1..]);
        assert_eq!(r.u8("a").unwrap(), 1);
        assert_eq!(r.u16("b").unwrap(), 0x0302);
        assert_eq!(r.u8("c").unwrap(), 4);
        assert_eq!(r.u64("d").unwrap(), 0x0c0b_0a09_0807_0605);
    }

    #[test]
    fn truncation_and_bad_bools_are_errors_naming_the_field() {
        let mut r = Reader::new(&[0, 0, 0]);
        assert!(matches!(
            r.u32("x"),
            Err(CdrError::Truncated { field: "x", .. })
        ));
        let mut r = Reader::new(&[2]);
        assert_eq!(
            r.bool("flag"),
            Err(CdrError::BadBool {
                field: "flag",
                value: 2
            })
        );
        assert!(Reader::with_header(&[0, 0, 0, 0]).is_err());
        assert!(Reader::with_header(&CDR_LE_HEADER).is_ok());
    }
}
