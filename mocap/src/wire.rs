//! Little-endian byte reader and writer shared by the codecs.
//!
//! - [`Reader`]: bounds-checked reads; every read past the end is a [`Short`] error,
//!   never a panic.
//! - [`Writer`]: appends to a caller-owned `Vec<u8>` (reused between packets).

/// A read ran past the end of the packet (at byte offset `.0`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Short(pub usize);

/// Bounds-checked little-endian cursor over one packet.
#[derive(Debug, Clone)]
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    pub fn new(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0 }
    }
    pub fn pos(&self) -> usize {
        self.pos
    }
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }
    pub fn bytes(&mut self, n: usize) -> Result<&'a [u8], Short> {
        if n > self.remaining() {
            return Err(Short(self.pos));
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    pub fn skip(&mut self, n: usize) -> Result<(), Short> {
        self.bytes(n).map(|_| ())
    }
    fn arr<const N: usize>(&mut self) -> Result<[u8; N], Short> {
        let s = self.bytes(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    pub fn u8(&mut self) -> Result<u8, Short> {
        Ok(self.arr::<1>()?[0])
    }
    pub fn u16(&mut self) -> Result<u16, Short> {
        self.arr().map(u16::from_le_bytes)
    }
    pub fn u32(&mut self) -> Result<u32, Short> {
        self.arr().map(u32::from_le_bytes)
    }
    pub fn i32(&mut self) -> Result<i32, Short> {
        self.arr().map(i32::from_le_bytes)
    }
    pub fn u64(&mut self) -> Result<u64, Short> {
        self.arr().map(u64::from_le_bytes)
    }
    pub fn f32(&mut self) -> Result<f32, Short> {
        self.arr().map(f32::from_le_bytes)
    }
    pub fn f64(&mut self) -> Result<f64, Short> {
        self.arr().map(f64::from_le_bytes)
    }
    pub fn f32x3(&mut self) -> Result<[f32; 3], Short> {
        Ok([self.f32()?, self.f32()?, self.f32()?])
    }
    pub fn f32x4(&mut self) -> Result<[f32; 4], Short> {
        Ok([self.f32()?, self.f32()?, self.f32()?, self.f32()?])
    }
    /// A NUL-terminated string (the NUL is consumed, not returned).
    pub fn cstr(&mut self) -> Result<&'a [u8], Short> {
        let rest = &self.buf[self.pos..];
        let n = rest
            .iter()
            .position(|&b| b == 0)
            .ok_or(Short(self.buf.len()))?;
        let s = &rest[..n];
        self.pos += n + 1;
        Ok(s)
    }
}

/// Little-endian appender into a reusable buffer.
#[derive(Debug)]
pub struct Writer<'a> {
    pub buf: &'a mut Vec<u8>,
}

impl<'a> Writer<'a> {
    pub fn new(buf: &'a mut Vec<u8>) -> Self {
        Self { buf }
    }
    pub fn len(&self) -> usize {
        self.buf.len()
    }
    pub fn bytes(&mut self, b: &[u8]) {
        self.buf.extend_from_slice(b);
    }
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub fn u16(&mut self, v: u16) {
        self.bytes(&v.to_le_bytes());
    }
    pub fn u32(&mut self, v: u32) {
        self.bytes(&v.to_le_bytes());
    }
    pub fn i32(&mut self, v: i32) {
        self.bytes(&v.to_le_bytes());
    }
    pub fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.bytes(&v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.bytes(&v.to_le_bytes());
    }
    pub fn f32s(&mut self, v: &[f32]) {
        for &x in v {
            self.f32(x);
        }
    }
    /// `s` then a NUL (an interior NUL in `s` is the caller's error; the codecs
    /// strip them).
    pub fn cstr(&mut self, s: &str) {
        for b in s.bytes().filter(|&b| b != 0) {
            self.buf.push(b);
        }
        self.buf.push(0);
    }
    /// Overwrites 4 bytes at `at` (for sizes known only after the body).
    pub fn patch_u32(&mut self, at: usize, v: u32) {
        self.buf[at..at + 4].copy_from_slice(&v.to_le_bytes());
    }
    pub fn patch_u16(&mut self, at: usize, v: u16) {
        self.buf[at..at + 2].copy_from_slice(&v.to_le_bytes());
    }
}
