//! Consistent Overhead Byte Stuffing (COBS) and a frame accumulator, shared by the host link and
//! the serial framing of actuator messages.
//!
//! COBS rewrites a frame so that it contains no `0x00`; a `0x00` then ends every frame on the
//! wire. A receiver that loses sync (garbage, a dropped byte) is back in sync at the next `0x00`,
//! whatever the data held. The encoding adds exactly one byte for frames shorter than 254 bytes,
//! and at most `1 + n / 254` bytes for `n` bytes ([`max_encoded_len`]).
//!
//! Encoding writes `code` bytes: each code `c` (1..=255) is followed by `c - 1` data bytes and
//! stands for a `0x00` after them, except when `c == 0xFF` or the group ends the frame.
//! Decoding here is strict: a code byte of `0x00` or a group that runs past the end of the frame
//! is an error, never a panic.
//!
//! Panic contract: nothing in this module panics, on any input.

use core::fmt;

/// The most bytes COBS can turn `len` bytes into (without the `0x00` delimiter).
pub const fn max_encoded_len(len: usize) -> usize {
    len + 1 + len / 254
}

/// Why a COBS frame could not be decoded or encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum CobsError {
    /// A `0x00` inside the encoded frame (it can only be the delimiter).
    ZeroByte,
    /// A code byte announced more data than the frame holds (a truncated frame).
    Truncated,
    /// More bytes arrived before a delimiter than the accumulator holds; they were discarded.
    Overflow,
    /// The output buffer is too small for the encoded frame.
    BufferTooSmall,
}

impl fmt::Display for CobsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            CobsError::ZeroByte => "COBS frame contains a zero byte",
            CobsError::Truncated => "COBS frame is truncated (a code byte runs past its end)",
            CobsError::Overflow => {
                "frame longer than the receive buffer: discarded up to the next delimiter"
            }
            CobsError::BufferTooSmall => "output buffer too small for the COBS-encoded frame",
        })
    }
}

impl core::error::Error for CobsError {}

/// COBS-encodes `src` into `dst` (no delimiter) and returns the encoded length.
///
/// Fails with [`CobsError::BufferTooSmall`] unless `dst` holds `max_encoded_len(src.len())`
/// bytes (a shorter buffer may suffice for some inputs, but that is not relied on).
pub fn encode(src: &[u8], dst: &mut [u8]) -> Result<usize, CobsError> {
    if dst.len() < max_encoded_len(src.len()) {
        return Err(CobsError::BufferTooSmall);
    }
    let mut code_at = 0usize;
    let mut write = 1usize;
    let mut code: u8 = 1;
    for &byte in src {
        if byte == 0 {
            set(dst, code_at, code)?;
            code_at = write;
            write += 1;
            code = 1;
        } else {
            set(dst, write, byte)?;
            write += 1;
            code += 1;
            if code == 0xFF {
                set(dst, code_at, code)?;
                code_at = write;
                write += 1;
                code = 1;
            }
        }
    }
    set(dst, code_at, code)?;
    Ok(write)
}

fn set(dst: &mut [u8], at: usize, value: u8) -> Result<(), CobsError> {
    *dst.get_mut(at).ok_or(CobsError::BufferTooSmall)? = value;
    Ok(())
}

/// Decodes a COBS frame (without its delimiter) in place and returns the decoded length; the
/// decoded bytes are `buf[..len]`.
pub fn decode_in_place(buf: &mut [u8]) -> Result<usize, CobsError> {
    let len = buf.len();
    let mut read = 0usize;
    let mut write = 0usize;
    while read < len {
        let code = *buf.get(read).ok_or(CobsError::Truncated)?;
        if code == 0 {
            return Err(CobsError::ZeroByte);
        }
        read += 1;
        let run = usize::from(code - 1);
        let end = read + run;
        if end > len {
            return Err(CobsError::Truncated);
        }
        let group = buf.get(read..end).ok_or(CobsError::Truncated)?;
        if group.contains(&0) {
            return Err(CobsError::ZeroByte);
        }
        // `write <= read` always holds, so the copy moves data towards the front.
        buf.copy_within(read..end, write);
        write += run;
        read = end;
        if code != 0xFF && read < len {
            *buf.get_mut(write).ok_or(CobsError::Truncated)? = 0;
            write += 1;
        }
    }
    Ok(write)
}

/// Rebuilds COBS frames from a byte stream into a fixed buffer of `N` bytes, without allocation.
///
/// Feed it every received byte with [`push`](Self::push). A `0x00` ends a frame: the frame is
/// decoded in place and its bytes are returned. Empty frames (two delimiters in a row, or a
/// delimiter sent to flush the line) are skipped. A frame longer than `N` encoded bytes is
/// discarded up to its delimiter and reported once as [`CobsError::Overflow`]. Garbage before a
/// frame is part of that frame and fails to decode (or fails the CRC of the layer above); the
/// next frame is received intact.
#[derive(Debug, Clone)]
pub struct CobsAccumulator<const N: usize> {
    buf: [u8; N],
    len: usize,
    overflowed: bool,
}

impl<const N: usize> Default for CobsAccumulator<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> CobsAccumulator<N> {
    /// An empty accumulator.
    pub const fn new() -> Self {
        Self { buf: [0; N], len: 0, overflowed: false }
    }

    /// Forgets any partial frame (e.g. after a port was reopened).
    pub fn reset(&mut self) {
        self.len = 0;
        self.overflowed = false;
    }

    /// Encoded bytes of the partial frame received so far.
    pub fn pending(&self) -> usize {
        self.len
    }

    /// Takes one byte. Returns `None` while a frame is incomplete (and for empty frames),
    /// `Some(Ok(decoded))` when a frame ended and decoded, `Some(Err(_))` when it was bad.
    pub fn push(&mut self, byte: u8) -> Option<Result<&[u8], CobsError>> {
        if byte != 0 {
            match self.buf.get_mut(self.len) {
                Some(slot) => {
                    *slot = byte;
                    self.len += 1;
                }
                None => self.overflowed = true,
            }
            return None;
        }
        let len = core::mem::take(&mut self.len);
        if core::mem::take(&mut self.overflowed) {
            return Some(Err(CobsError::Overflow));
        }
        if len == 0 {
            return None;
        }
        let frame = self.buf.get_mut(..len)?;
        Some(match decode_in_place(frame) {
            Ok(decoded) => frame.get(..decoded).ok_or(CobsError::Truncated),
            Err(e) => Err(e),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec::Vec;

    fn roundtrip(data: &[u8]) {
        let mut enc = [0u8; 1100];
        let n = encode(data, &mut enc).unwrap();
        assert!(n <= max_encoded_len(data.len()));
        assert!(!enc[..n].contains(&0));
        let mut buf = enc[..n].to_vec();
        let m = decode_in_place(&mut buf).unwrap();
        assert_eq!(&buf[..m], data);
    }

    #[test]
    fn known_vectors() {
        // The examples of the COBS paper (Cheshire and Baker) as listed on Wikipedia.
        let cases: &[(&[u8], &[u8])] = &[
            (&[0x00], &[0x01, 0x01]),
            (&[0x00, 0x00], &[0x01, 0x01, 0x01]),
            (&[0x00, 0x11, 0x00], &[0x01, 0x02, 0x11, 0x01]),
            (&[0x11, 0x22, 0x00, 0x33], &[0x03, 0x11, 0x22, 0x02, 0x33]),
            (&[0x11, 0x22, 0x33, 0x44], &[0x05, 0x11, 0x22, 0x33, 0x44]),
            (&[0x11, 0x00, 0x00, 0x00], &[0x02, 0x11, 0x01, 0x01, 0x01]),
        ];
        for (raw, encoded) in cases {
            let mut out = [0u8; 16];
            let n = encode(raw, &mut out).unwrap();
            assert_eq!(&out[..n], *encoded);
        }
    }

    #[test]
    fn long_runs_round_trip() {
        let nonzero: Vec<u8> = (0..1000).map(|i| (i % 255 + 1) as u8).collect();
        for len in [0, 1, 253, 254, 255, 508, 509, 1000] {
            roundtrip(&nonzero[..len]);
        }
        roundtrip(&[0u8; 300]);
        // 254 non-zero bytes encode as one full group: FF + 254 bytes.
        let mut out = [0u8; 300];
        let n = encode(&nonzero[..254], &mut out).unwrap();
        assert_eq!(out[0], 0xFF);
        assert_eq!(n, 255 + 1);
    }

    #[test]
    fn rejects_bad_frames() {
        assert_eq!(decode_in_place(&mut [0x05, 0x11]), Err(CobsError::Truncated));
        assert_eq!(decode_in_place(&mut [0x03, 0x00, 0x11]), Err(CobsError::ZeroByte));
        assert_eq!(decode_in_place(&mut [0x00]), Err(CobsError::ZeroByte));
        assert_eq!(encode(&[1, 2, 3], &mut [0u8; 3]), Err(CobsError::BufferTooSmall));
    }

    #[test]
    fn accumulator_skips_empty_frames_and_reports_overflow_once() {
        let mut acc = CobsAccumulator::<8>::new();
        assert!(acc.push(0).is_none());
        for b in [0x03, 0x11, 0x22] {
            assert!(acc.push(b).is_none());
        }
        assert_eq!(acc.push(0), Some(Ok(&[0x11, 0x22][..])));
        for _ in 0..20 {
            assert!(acc.push(0x07).is_none());
        }
        assert_eq!(acc.push(0), Some(Err(CobsError::Overflow)));
        for b in [0x02, 0x33] {
            assert!(acc.push(b).is_none());
        }
        assert_eq!(acc.push(0), Some(Ok(&[0x33][..])));
    }
}
