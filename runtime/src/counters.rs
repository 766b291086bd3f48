//! A crash-surviving counter page (issue 18): a small file in the run's private
//! directory, mapped shared into the process that owns it. The loop copies its
//! counters into the mapping every [`PUBLISH_PERIOD`] with plain atomic stores (no
//! system call, no allocation); the kernel keeps the written pages after the process
//! dies, even by SIGKILL, so the launcher reads the last values of a killed
//! incarnation with an ordinary `read` and sums the incarnations.
//!
//! Layout (little-endian, 8-byte aligned): `MAGIC` (8 bytes), slot count (u64),
//! publish count (u64), then per slot a NUL-padded name of [`NAME_LEN`] bytes and the
//! value (u64). Names are fixed at creation; values change in place.
//!
//! [`store_serialized`](CounterPage::store_serialized) takes any `Serialize` struct of
//! counters: every `u64` field (nested structs' fields named `outer_inner`, flattened
//! ones by their own name) is a slot, in serialisation order; options, sequences and
//! other types are skipped, so the slots never move.

use std::fs::File;
use std::io::{Read, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use serde::ser::{self, Serialize};

/// How often a loop copies its counters into its page (the values a SIGKILL can lose).
pub const PUBLISH_PERIOD: Duration = Duration::from_millis(100);
const MAGIC: &[u8; 8] = b"INCLCTR1";
/// Bytes of a slot's name (the longest counter name must fit; longer ones are cut).
pub const NAME_LEN: usize = 56;
const HEADER: usize = 24;
const SLOT: usize = NAME_LEN + 8;

/// The page of a process whose exit summary goes to `summary` (`estimator.json` →
/// `estimator.counters`, `bridge-timing.json` → `bridge-timing.counters`).
pub fn page_path_for(summary: &Path) -> PathBuf {
    summary.with_extension("counters")
}

/// A counter page mapped into this process (see the module doc).
#[derive(Debug)]
pub struct CounterPage {
    base: *mut u8,
    len: usize,
    slots: usize,
}

// SAFETY: the mapping is only written through atomics; the pointer stays valid until
// `Drop` unmaps it.
unsafe impl Send for CounterPage {}

impl CounterPage {
    /// Creates the page at `path` with `names` (written to a new file beside it, then
    /// renamed over `path`, so a reader never sees half a header) and maps it.
    /// Allocates: call it before the loop.
    pub fn create<S: AsRef<str>>(path: &Path, names: &[S]) -> std::io::Result<CounterPage> {
        let slots = names.len();
        let len = HEADER + slots * SLOT;
        let mut bytes = vec![0u8; len];
        bytes[..8].copy_from_slice(MAGIC);
        bytes[8..16].copy_from_slice(&(slots as u64).to_le_bytes());
        for (i, n) in names.iter().enumerate() {
            let n = n.as_ref().as_bytes();
            let k = n.len().min(NAME_LEN);
            let off = HEADER + i * SLOT;
            bytes[off..off + k].copy_from_slice(&n[..k]);
        }
        let tmp = path.with_extension("counters.tmp");
        let _ = std::fs::remove_file(&tmp);
        let mut f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW)
            .open(&tmp)?;
        f.write_all(&bytes)?;
        let page = CounterPage::map(&f, len, slots)?;
        std::fs::rename(&tmp, path)?;
        Ok(page)
    }

    fn map(f: &File, len: usize, slots: usize) -> std::io::Result<CounterPage> {
        use std::os::fd::AsRawFd;
        // SAFETY: a new shared read-write mapping of `len` bytes of a file that long;
        // checked for MAP_FAILED.
        let base = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                len.max(1),
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                f.as_raw_fd(),
                0,
            )
        };
        if base == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        Ok(CounterPage {
            base: base.cast(),
            len,
            slots,
        })
    }

    fn cell(&self, off: usize) -> &AtomicU64 {
        // SAFETY: `off` is 8-aligned (HEADER and SLOT are multiples of 8, the mapping
        // is page-aligned) and inside the mapping; only atomics touch these bytes.
        unsafe { &*(self.base.add(off) as *const AtomicU64) }
    }

    pub fn slots(&self) -> usize {
        self.slots
    }

    /// Sets slot `i` (ignored past the last slot). Never allocates.
    pub fn store(&self, i: usize, value: u64) {
        if i < self.slots {
            self.cell(HEADER + i * SLOT + NAME_LEN)
                .store(value, Ordering::Relaxed);
        }
    }

    /// Counts one publish (readers see the page is alive).
    fn bump(&self) {
        self.cell(16).fetch_add(1, Ordering::Release);
    }

    /// Stores `values` in slot order and counts a publish. Never allocates.
    pub fn store_all(&self, values: impl IntoIterator<Item = u64>) {
        for (i, v) in values.into_iter().enumerate() {
            self.store(i, v);
        }
        self.bump();
    }

    /// Stores every `u64` field of `counters` in slot order (the page made with
    /// [`names_of`] of the same type). Never allocates.
    pub fn store_serialized<T: Serialize + ?Sized>(&self, counters: &T) {
        let mut s = Walker {
            page: Some(self),
            names: None,
            index: 0,
        };
        let _ = counters.serialize(&mut s);
        self.bump();
    }
}

impl Drop for CounterPage {
    fn drop(&mut self) {
        // SAFETY: unmaps the mapping made in `map`, once.
        unsafe {
            libc::munmap(self.base.cast(), self.len.max(1));
        }
    }
}

/// The slot names of a counters struct for [`CounterPage::store_serialized`] (see
/// the module doc). Allocates.
pub fn names_of<T: Serialize + ?Sized>(counters: &T) -> Vec<String> {
    let mut names = Vec::new();
    let mut s = Walker {
        page: None,
        names: Some(Naming {
            out: &mut names,
            path: Vec::new(),
            key: None,
        }),
        index: 0,
    };
    let _ = counters.serialize(&mut s);
    names
}

/// A page's counters by name, and how many times it was published.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct PageContents {
    pub counters: Vec<(String, u64)>,
    pub publishes: u64,
}

/// Reads a page (of a live or dead process) with ordinary file IO.
pub fn read_page(path: &Path) -> std::io::Result<PageContents> {
    let mut bytes = Vec::new();
    File::open(path)?.read_to_end(&mut bytes)?;
    let bad = || std::io::Error::new(std::io::ErrorKind::InvalidData, "not a counter page");
    if bytes.len() < HEADER || &bytes[..8] != MAGIC {
        return Err(bad());
    }
    let u64_at = |o: usize| u64::from_le_bytes(bytes[o..o + 8].try_into().unwrap());
    let slots = u64_at(8) as usize;
    if bytes.len() < HEADER + slots * SLOT {
        return Err(bad());
    }
    let counters = (0..slots)
        .map(|i| {
            let off = HEADER + i * SLOT;
            let name = &bytes[off..off + NAME_LEN];
            let end = name.iter().position(|b| *b == 0).unwrap_or(NAME_LEN);
            (
                String::from_utf8_lossy(&name[..end]).into_owned(),
                u64_at(off + NAME_LEN),
            )
        })
        .collect();
    Ok(PageContents {
        counters,
        publishes: u64_at(16),
    })
}

/// The serializer behind [`names_of`] and [`CounterPage::store_serialized`]: walks
/// structs and maps, one slot per `u64` leaf. Storing never allocates; naming does.
struct Walker<'a> {
    page: Option<&'a CounterPage>,
    names: Option<Naming<'a>>,
    index: usize,
}

/// The naming pass: the enclosing structs' field names and the current key.
struct Naming<'a> {
    out: &'a mut Vec<String>,
    path: Vec<String>,
    key: Option<String>,
}

#[derive(Debug)]
struct Skip;
impl std::fmt::Display for Skip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("skipped")
    }
}
impl std::error::Error for Skip {}
impl ser::Error for Skip {
    fn custom<T: std::fmt::Display>(_: T) -> Self {
        Skip
    }
}

impl Walker<'_> {
    fn leaf(&mut self, v: u64) {
        if let Some(p) = self.page {
            p.store(self.index, v);
        }
        if let Some(n) = self.names.as_mut() {
            let mut name = String::new();
            for p in n.path.iter().filter(|p| !p.is_empty()) {
                name.push_str(p);
                name.push('_');
            }
            name.push_str(n.key.as_deref().unwrap_or(""));
            n.out.push(name);
        }
        self.index += 1;
    }

    /// Entering a struct or map: the current key becomes a prefix (the top level and
    /// flattened structs have none).
    fn open(&mut self) {
        if let Some(n) = self.names.as_mut() {
            if let Some(k) = n.key.take() {
                n.path.push(k);
            } else {
                n.path.push(String::new());
            }
        }
    }

    fn close(&mut self) {
        if let Some(n) = self.names.as_mut() {
            n.path.pop();
        }
    }

    /// Serialises one field's value under `key` (`None`: storing, not naming).
    fn field<T: Serialize + ?Sized>(&mut self, key: Option<&str>, v: &T) {
        if let (Some(n), Some(k)) = (self.names.as_mut(), key) {
            n.key = Some(k.to_string());
        }
        let _ = v.serialize(&mut *self);
        if let Some(n) = self.names.as_mut() {
            n.key = None;
        }
    }
}

macro_rules! skip {
    ($($f:ident($t:ty)),*) => {$(
        fn $f(self, _: $t) -> Result<(), Skip> { Ok(()) }
    )*};
}

macro_rules! refuse_compound {
    () => {
        fn serialize_seq(self, _: Option<usize>) -> Result<Self::SerializeSeq, Skip> {
            Err(Skip)
        }
        fn serialize_tuple(self, _: usize) -> Result<Self::SerializeTuple, Skip> {
            Err(Skip)
        }
        fn serialize_tuple_struct(
            self,
            _: &'static str,
            _: usize,
        ) -> Result<Self::SerializeTupleStruct, Skip> {
            Err(Skip)
        }
        fn serialize_tuple_variant(
            self,
            _: &'static str,
            _: u32,
            _: &'static str,
            _: usize,
        ) -> Result<Self::SerializeTupleVariant, Skip> {
            Err(Skip)
        }
        fn serialize_struct_variant(
            self,
            _: &'static str,
            _: u32,
            _: &'static str,
            _: usize,
        ) -> Result<Self::SerializeStructVariant, Skip> {
            Err(Skip)
        }
        fn serialize_none(self) -> Result<(), Skip> {
            Ok(())
        }
        fn serialize_some<T: Serialize + ?Sized>(self, _: &T) -> Result<(), Skip> {
            // Skipped: a slot that comes and goes would move the ones after it.
            Ok(())
        }
        fn serialize_unit(self) -> Result<(), Skip> {
            Ok(())
        }
        fn serialize_unit_variant(
            self,
            _: &'static str,
            _: u32,
            _: &'static str,
        ) -> Result<(), Skip> {
            Ok(())
        }
        fn serialize_newtype_variant<T: Serialize + ?Sized>(
            self,
            _: &'static str,
            _: u32,
            _: &'static str,
            _: &T,
        ) -> Result<(), Skip> {
            Ok(())
        }
    };
}

impl<'a, 'b> ser::Serializer for &'a mut Walker<'b> {
    type Ok = ();
    type Error = Skip;
    type SerializeSeq = ser::Impossible<(), Skip>;
    type SerializeTuple = ser::Impossible<(), Skip>;
    type SerializeTupleStruct = ser::Impossible<(), Skip>;
    type SerializeTupleVariant = ser::Impossible<(), Skip>;
    type SerializeMap = Self;
    type SerializeStruct = Self;
    type SerializeStructVariant = ser::Impossible<(), Skip>;

    fn serialize_u64(self, v: u64) -> Result<(), Skip> {
        self.leaf(v);
        Ok(())
    }
    skip!(
        serialize_bool(bool),
        serialize_i8(i8),
        serialize_i16(i16),
        serialize_i32(i32),
        serialize_i64(i64),
        serialize_u8(u8),
        serialize_u16(u16),
        serialize_u32(u32),
        serialize_f32(f32),
        serialize_f64(f64),
        serialize_char(char),
        serialize_str(&str),
        serialize_bytes(&[u8]),
        serialize_unit_struct(&'static str)
    );
    refuse_compound!();
    fn serialize_newtype_struct<T: Serialize + ?Sized>(
        self,
        _: &'static str,
        v: &T,
    ) -> Result<(), Skip> {
        v.serialize(self)
    }
    fn serialize_map(self, _: Option<usize>) -> Result<Self, Skip> {
        self.open();
        Ok(self)
    }
    fn serialize_struct(self, _: &'static str, _: usize) -> Result<Self, Skip> {
        self.open();
        Ok(self)
    }
}

impl<'a, 'b> ser::SerializeStruct for &'a mut Walker<'b> {
    type Ok = ();
    type Error = Skip;
    fn serialize_field<T: Serialize + ?Sized>(
        &mut self,
        key: &'static str,
        v: &T,
    ) -> Result<(), Skip> {
        self.field(Some(key), v);
        Ok(())
    }
    fn end(self) -> Result<(), Skip> {
        self.close();
        Ok(())
    }
}

/// Maps: a struct with a `#[serde(flatten)]` field is serialised as one (its fields,
/// and the flattened struct's, as entries keyed by their names).
impl<'a, 'b> ser::SerializeMap for &'a mut Walker<'b> {
    type Ok = ();
    type Error = Skip;
    fn serialize_key<T: Serialize + ?Sized>(&mut self, k: &T) -> Result<(), Skip> {
        if let Some(n) = self.names.as_mut() {
            let mut key = KeyName(None);
            let _ = k.serialize(&mut key);
            n.key = key.0;
        }
        Ok(())
    }
    fn serialize_value<T: Serialize + ?Sized>(&mut self, v: &T) -> Result<(), Skip> {
        let _ = v.serialize(&mut **self);
        if let Some(n) = self.names.as_mut() {
            n.key = None;
        }
        Ok(())
    }
    fn end(self) -> Result<(), Skip> {
        self.close();
        Ok(())
    }
}

/// A map key as a name (naming pass only).
struct KeyName(Option<String>);

impl ser::Serializer for &mut KeyName {
    type Ok = ();
    type Error = Skip;
    type SerializeSeq = ser::Impossible<(), Skip>;
    type SerializeTuple = ser::Impossible<(), Skip>;
    type SerializeTupleStruct = ser::Impossible<(), Skip>;
    type SerializeTupleVariant = ser::Impossible<(), Skip>;
    type SerializeMap = ser::Impossible<(), Skip>;
    type SerializeStruct = ser::Impossible<(), Skip>;
    type SerializeStructVariant = ser::Impossible<(), Skip>;
    fn serialize_str(self, v: &str) -> Result<(), Skip> {
        self.0 = Some(v.to_string());
        Ok(())
    }
    skip!(
        serialize_bool(bool),
        serialize_i8(i8),
        serialize_i16(i16),
        serialize_i32(i32),
        serialize_i64(i64),
        serialize_u8(u8),
        serialize_u16(u16),
        serialize_u32(u32),
        serialize_u64(u64),
        serialize_f32(f32),
        serialize_f64(f64),
        serialize_char(char),
        serialize_bytes(&[u8]),
        serialize_unit_struct(&'static str)
    );
    refuse_compound!();
    fn serialize_newtype_struct<T: Serialize + ?Sized>(
        self,
        _: &'static str,
        _: &T,
    ) -> Result<(), Skip> {
        Ok(())
    }
    fn serialize_map(self, _: Option<usize>) -> Result<Self::SerializeMap, Skip> {
        Err(Skip)
    }
    fn serialize_struct(self, _: &'static str, _: usize) -> Result<Self::SerializeStruct, Skip> {
        Err(Skip)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Serialize, Default)]
    struct Inner {
        a: u64,
        b: u64,
        x: f64,
    }
    #[derive(serde::Serialize, Default)]
    struct Flat {
        f1: u64,
        f2: u64,
    }
    #[derive(serde::Serialize, Default)]
    struct Outer {
        #[serde(flatten)]
        flat: Flat,
        top: u64,
        maybe: Option<u64>,
        list: Vec<u64>,
        io: Inner,
        name: String,
    }

    fn dir() -> PathBuf {
        let d = std::env::temp_dir().join(format!("incline-counters-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn u64_fields_are_slots_named_by_their_path_and_options_never_move_them() {
        let names = names_of(&Outer::default());
        assert_eq!(names, ["f1", "f2", "top", "io_a", "io_b"]);
        let full = Outer {
            maybe: Some(7),
            list: vec![1, 2],
            ..Default::default()
        };
        assert_eq!(names_of(&full), names);
    }

    #[test]
    fn a_page_reads_back_what_was_stored_after_its_owner_unmapped_it() {
        let path = dir().join("t.counters");
        let v = Outer {
            flat: Flat { f1: 1, f2: 2 },
            top: 3,
            io: Inner { a: 4, b: 5, x: 0.5 },
            ..Default::default()
        };
        let page = CounterPage::create(&path, &names_of(&v)).unwrap();
        page.store_serialized(&v);
        page.store_serialized(&v);
        drop(page);
        let r = read_page(&path).unwrap();
        assert_eq!(r.publishes, 2);
        let got: Vec<(&str, u64)> = r.counters.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        assert_eq!(
            got,
            [("f1", 1), ("f2", 2), ("top", 3), ("io_a", 4), ("io_b", 5)]
        );
        // A new incarnation replaces the page (a fresh file, its own names).
        let page = CounterPage::create(&path, &["only"]).unwrap();
        page.store_all([9]);
        assert_eq!(
            read_page(&path).unwrap().counters,
            [("only".to_string(), 9)]
        );
        let _ = std::fs::remove_dir_all(dir());
    }
}
