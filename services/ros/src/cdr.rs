//! XCDR1 little-endian, the payload encoding of every rmw_zenoh sample.
//!
//! rmw_zenoh serializes with eProsima Fast-CDR as
//! `eprosima::fastcdr::Cdr(buf, DEFAULT_ENDIAN, DDS_CDR)` (`src/detail/cdr.cpp` of
//! `ros2-gbp/rmw_zenoh-release`, tag `release/jazzy/rmw_zenoh_cpp/0.2.10-1`) and writes the
//! encapsulation first (`serialize_encapsulation()` in `src/detail/type_support.cpp`). On the
//! little-endian hosts ROS runs on that gives:
//!
//! * a 4-byte encapsulation header `00 01 00 00`: the representation identifier `0x0001`
//!   (CDR_LE, big-endian on the wire) and two option bytes (OMG DDS-RTPS 2.5, clause 10,
//!   "Serialized Payload Representation");
//! * the message body in plain (version 1) CDR, OMG CORBA 3.3 Part 2 §9.3 "CDR Transfer
//!   Syntax", little-endian: every primitive aligned to its own size, capped at 8 (DDS-XTypes
//!   1.3, encoding version 1: MAXALIGN 8; so `f64` and `i64` align to 8, `u32` to 4), the
//!   alignment counted from the first byte after the header, the padding zero when
//!   written here and of any value when read (a reader must not rely on it);
//! * a sequence as a `u32` element count followed by the elements;
//! * a string as a `u32` length that counts the terminating NUL, the bytes, then the NUL.
//!
//! [`Writer`] appends to a caller's `Vec<u8>`: it clears the vector, so a vector reused from
//! sample to sample stops allocating once it has grown to the largest message. [`Reader`] is
//! its bounded inverse for input from the network: every read checks the remaining length and
//! every count a caller-given maximum, and a bad payload is a [`CdrError`], never a panic. The
//! input slice may sit at any address; alignment is by offset from the header.

use thiserror::Error;

/// The encapsulation header rmw_zenoh writes: CDR_LE, options zero.
pub const ENCAPSULATION_CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Bytes of the encapsulation header.
pub const HEADER_LEN: usize = 4;

/// Trailing bytes a payload may carry after its last field: XCDR pads a payload to a multiple
/// of 4 and records the count in the option bytes (DDS-RTPS 2.5 clause 10), so up to 3.
pub const MAX_TRAILING: usize = 3;

/// What is wrong with a payload being read or a message being written.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum CdrError {
    #[error("CDR payload of {len} bytes is shorter than its 4-byte encapsulation header")]
    NoHeader { len: usize },
    #[error(
        "CDR encapsulation {found:02x?} is not little-endian CDR (accepted: 00 01 with any options)"
    )]
    Header { found: [u8; 4] },
    #[error("CDR payload truncated: {what} needs {need} bytes at body offset {at}, {have} left")]
    Truncated {
        what: &'static str,
        at: usize,
        need: usize,
        have: usize,
    },
    #[error("CDR {what} count {count} exceeds the accepted maximum {max}")]
    Count {
        what: &'static str,
        count: u64,
        max: usize,
    },
    #[error("CDR string at body offset {at} has length 0 (a CDR string counts its NUL, so ≥ 1)")]
    EmptyString { at: usize },
    #[error("CDR string at body offset {at} does not end in NUL or holds another NUL")]
    StringNul { at: usize },
    #[error("CDR string at body offset {at} is not UTF-8")]
    Utf8 { at: usize },
    #[error("CDR payload has {extra} bytes after its last field (at most 3 of padding accepted)")]
    Trailing { extra: usize },
    #[error("string {0:?} holds a NUL byte, which a CDR string cannot carry")]
    NulInString(String),
    #[error("{what} of {len} exceeds a CDR u32 count")]
    TooLong { what: &'static str, len: usize },
    #[error("{0}")]
    Invalid(&'static str),
}

/// An XCDR1 little-endian writer into a caller's buffer (module docs: the format).
pub struct Writer<'a> {
    buf: &'a mut Vec<u8>,
}

impl<'a> Writer<'a> {
    /// Clears `buf`, reserves `capacity` bytes (a no-op once the vector holds that much) and
    /// writes the encapsulation header.
    pub fn new(buf: &'a mut Vec<u8>, capacity: usize) -> Self {
        buf.clear();
        buf.reserve(capacity);
        buf.extend_from_slice(&ENCAPSULATION_CDR_LE);
        Writer { buf }
    }

    /// Bytes written so far, header included.
    pub fn len(&self) -> usize {
        self.buf.len()
    }

    /// Only the header written.
    pub fn is_empty(&self) -> bool {
        self.buf.len() == HEADER_LEN
    }

    /// Zero padding up to a multiple of `n` from the first byte after the header.
    fn align(&mut self, n: usize) {
        let pad = padding(self.buf.len() - HEADER_LEN, n);
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A sequence's element count.
    pub fn count(&mut self, what: &'static str, len: usize) -> Result<(), CdrError> {
        let n = u32::try_from(len).map_err(|_| CdrError::TooLong { what, len })?;
        self.u32(n);
        Ok(())
    }

    /// A string: u32 length including the NUL, the bytes, the NUL.
    pub fn string(&mut self, s: &str) -> Result<(), CdrError> {
        if s.as_bytes().contains(&0) {
            return Err(CdrError::NulInString(s.to_string()));
        }
        self.count("string", s.len() + 1)?;
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
        Ok(())
    }

    /// A `float64[]`: its count, then its elements; the padding to 8 comes before the first
    /// element, so an empty sequence has none after its count.
    pub fn f64_seq(&mut self, v: &[f64]) -> Result<(), CdrError> {
        self.count("float64[]", v.len())?;
        for &x in v {
            self.f64(x);
        }
        Ok(())
    }

    /// A `string[]`.
    pub fn string_seq(&mut self, v: &[&str]) -> Result<(), CdrError> {
        self.count("string[]", v.len())?;
        for s in v {
            self.string(s)?;
        }
        Ok(())
    }

    /// Reserves a `u32` count to be filled in by [`Writer::patch_count`] once the elements are
    /// written (a sequence from an iterator of unknown length).
    pub fn count_placeholder(&mut self) -> usize {
        self.align(4);
        let at = self.buf.len();
        self.buf.extend_from_slice(&[0; 4]);
        at
    }

    pub fn patch_count(
        &mut self,
        at: usize,
        what: &'static str,
        len: usize,
    ) -> Result<(), CdrError> {
        let n = u32::try_from(len).map_err(|_| CdrError::TooLong { what, len })?;
        self.buf[at..at + 4].copy_from_slice(&n.to_le_bytes());
        Ok(())
    }
}

/// Bytes of padding that bring `offset` to a multiple of `n` (`n` a power of two ≤ 8).
fn padding(offset: usize, n: usize) -> usize {
    (n - offset % n) % n
}

/// A bounded XCDR1 little-endian reader (module docs: the format and the checks).
pub struct Reader<'a> {
    body: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// Checks the encapsulation header (CDR_LE; the option bytes carry padding and are not
    /// checked) and positions at the body.
    pub fn new(bytes: &'a [u8]) -> Result<Self, CdrError> {
        let Some((head, body)) = bytes.split_first_chunk::<HEADER_LEN>() else {
            return Err(CdrError::NoHeader { len: bytes.len() });
        };
        if head[..2] != ENCAPSULATION_CDR_LE[..2] {
            return Err(CdrError::Header { found: *head });
        }
        Ok(Reader { body, pos: 0 })
    }

    /// Body bytes not yet read.
    pub fn remaining(&self) -> usize {
        self.body.len() - self.pos
    }

    /// `need` bytes after aligning to `align`, or why not.
    fn take(
        &mut self,
        what: &'static str,
        align: usize,
        need: usize,
    ) -> Result<&'a [u8], CdrError> {
        let start = self.pos + padding(self.pos, align);
        let have = self.body.len().saturating_sub(start);
        if need > have {
            return Err(CdrError::Truncated {
                what,
                at: start,
                need,
                have,
            });
        }
        self.pos = start + need;
        Ok(&self.body[start..start + need])
    }

    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], CdrError> {
        let b = self.take(what, N, N)?;
        let mut a = [0; N];
        a.copy_from_slice(b);
        Ok(a)
    }

    pub fn u8(&mut self, what: &'static str) -> Result<u8, CdrError> {
        Ok(self.take(what, 1, 1)?[0])
    }

    pub fn u32(&mut self, what: &'static str) -> Result<u32, CdrError> {
        self.array(what).map(u32::from_le_bytes)
    }

    pub fn i32(&mut self, what: &'static str) -> Result<i32, CdrError> {
        self.array(what).map(i32::from_le_bytes)
    }

    pub fn f64(&mut self, what: &'static str) -> Result<f64, CdrError> {
        self.array(what).map(f64::from_le_bytes)
    }

    /// A sequence count of elements of `elem` bytes each, refused above `max` and where the
    /// elements cannot fit in what is left (so no caller allocates for a count the payload
    /// cannot hold).
    pub fn count(
        &mut self,
        what: &'static str,
        max: usize,
        elem: usize,
    ) -> Result<usize, CdrError> {
        let n = self.u32(what)?;
        let count = n as usize;
        if count > max {
            return Err(CdrError::Count {
                what,
                count: n.into(),
                max,
            });
        }
        let need = count.saturating_mul(elem);
        if need > self.remaining() {
            return Err(CdrError::Truncated {
                what,
                at: self.pos,
                need,
                have: self.remaining(),
            });
        }
        Ok(count)
    }

    /// A string of at most `max` bytes (NUL excluded): UTF-8, NUL-terminated, no inner NUL.
    pub fn string(&mut self, what: &'static str, max: usize) -> Result<&'a str, CdrError> {
        let at = self.pos + padding(self.pos, 4);
        let len = self.count(what, max.saturating_add(1), 1)?;
        if len == 0 {
            return Err(CdrError::EmptyString { at });
        }
        let b = self.take(what, 1, len)?;
        let (text, nul) = b.split_at(len - 1);
        if nul != [0] || text.contains(&0) {
            return Err(CdrError::StringNul { at });
        }
        std::str::from_utf8(text).map_err(|_| CdrError::Utf8 { at })
    }

    /// A `float64[]` of at most `max` elements, appended to `out`.
    pub fn f64_seq(
        &mut self,
        what: &'static str,
        max: usize,
        out: &mut Vec<f64>,
    ) -> Result<(), CdrError> {
        let n = self.count(what, max, 8)?;
        out.reserve(n);
        for _ in 0..n {
            out.push(self.f64(what)?);
        }
        Ok(())
    }

    /// The end of the message: at most [`MAX_TRAILING`] bytes of padding may follow.
    pub fn finish(self) -> Result<(), CdrError> {
        match self.remaining() {
            extra if extra > MAX_TRAILING => Err(CdrError::Trailing { extra }),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_counts_from_after_the_header() {
        let mut buf = Vec::new();
        let mut w = Writer::new(&mut buf, 0);
        w.u8(7);
        w.f64(1.0);
        // body offset 1 → 8: seven padding bytes, not three (which counting from the buffer's
        // start would give)
        assert_eq!(buf.len(), 4 + 8 + 8);
        assert_eq!(&buf[..5], &[0, 1, 0, 0, 7]);
        assert_eq!(&buf[12..], &1.0f64.to_le_bytes());
    }

    #[test]
    fn a_string_counts_its_nul_and_refuses_an_inner_one() {
        let mut buf = Vec::new();
        let mut w = Writer::new(&mut buf, 0);
        w.string("rod").unwrap();
        assert_eq!(&buf[4..], &[4, 0, 0, 0, b'r', b'o', b'd', 0]);
        let mut w = Writer::new(&mut buf, 0);
        assert!(matches!(w.string("a\0b"), Err(CdrError::NulInString(_))));
        let mut w = Writer::new(&mut buf, 0);
        w.string("").unwrap();
        assert_eq!(&buf[4..], &[1, 0, 0, 0, 0]);
    }

    #[test]
    fn the_reader_checks_the_header() {
        assert_eq!(
            Reader::new(&[0, 1, 0]).err(),
            Some(CdrError::NoHeader { len: 3 })
        );
        // big-endian CDR (00 00) and XCDR2 (00 07) are refused; option bytes are not checked
        for head in [[0, 0, 0, 0], [0, 7, 0, 0], [1, 1, 0, 0]] {
            assert_eq!(
                Reader::new(&head).err(),
                Some(CdrError::Header { found: head })
            );
        }
        assert!(Reader::new(&[0, 1, 0, 3]).is_ok());
    }

    #[test]
    fn the_reader_refuses_truncation_counts_and_bad_strings() {
        let mut r = Reader::new(&[0, 1, 0, 0, 1, 0]).unwrap();
        assert!(matches!(
            r.u32("n"),
            Err(CdrError::Truncated {
                need: 4,
                have: 2,
                ..
            })
        ));
        // a count whose elements cannot fit is refused before anything is allocated
        let mut r = Reader::new(&[0, 1, 0, 0, 0xff, 0xff, 0xff, 0x0f]).unwrap();
        assert!(matches!(
            r.count("data", usize::MAX, 8),
            Err(CdrError::Truncated { .. })
        ));
        let mut r = Reader::new(&[0, 1, 0, 0, 5, 0, 0, 0]).unwrap();
        assert!(matches!(
            r.count("dims", 4, 1),
            Err(CdrError::Count {
                count: 5,
                max: 4,
                ..
            })
        ));
        let mut r = Reader::new(&[0, 1, 0, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(r.string("s", 8), Err(CdrError::EmptyString { at: 0 }));
        let mut r = Reader::new(&[0, 1, 0, 0, 2, 0, 0, 0, b'x', b'y']).unwrap();
        assert_eq!(r.string("s", 8), Err(CdrError::StringNul { at: 0 }));
        let mut r = Reader::new(&[0, 1, 0, 0, 2, 0, 0, 0, 0xff, 0]).unwrap();
        assert_eq!(r.string("s", 8), Err(CdrError::Utf8 { at: 0 }));
        let mut r = Reader::new(&[0, 1, 0, 0, 4, 0, 0, 0, b'a', b'b', b'c', 0]).unwrap();
        assert!(matches!(r.string("s", 2), Err(CdrError::Count { .. })));
        let r = Reader::new(&[0, 1, 0, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(r.finish(), Err(CdrError::Trailing { extra: 4 }));
    }

    #[test]
    fn the_reader_reads_at_any_address() {
        // the same payload at an odd address: alignment is by offset, not by pointer
        let mut buf = Vec::new();
        let mut w = Writer::new(&mut buf, 0);
        w.u32(3);
        w.f64(-2.5);
        let mut shifted = vec![0xaa];
        shifted.extend_from_slice(&buf);
        let mut r = Reader::new(&shifted[1..]).unwrap();
        assert_eq!(r.u32("n").unwrap(), 3);
        assert_eq!(r.f64("x").unwrap(), -2.5);
        r.finish().unwrap();
    }
}
