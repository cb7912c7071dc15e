//! Framing of host-link messages: `COBS(postcard(message) ++ CRC-32C(postcard(message))) ++ 00`.
//!
//! Layers, inside out (the postcard "flavor" stack `CrcModifier<Cobs<Slice>>`):
//! 1. payload: the postcard encoding of a [`Message`] (at most `Message::MAX_ENCODED_LEN` bytes);
//! 2. CRC: CRC-32C (Castagnoli, `CRC_32_ISCSI`: poly `0x1EDC6F41`, reflected, init and xorout
//!    `0xFFFFFFFF`) of the payload, appended little-endian;
//! 3. COBS over payload and CRC, then one `0x00` delimiter.
//!
//! [`LinkDecoder`] rebuilds frames from a byte stream without allocation: it survives garbage
//! (a bad frame is reported and the next one decodes), truncated frames (they fail COBS or the
//! CRC) and over-long input (discarded up to the next delimiter, reported once).
//!
//! Panic contract: nothing here panics, on any input or buffer size.

use core::fmt;

use crc::{CRC_32_ISCSI, Crc};
use postcard::ser_flavors::crc::CrcModifier;
use postcard::ser_flavors::{Cobs, Slice};

use super::{MaxEncodedLen, Message};
use crate::cobs::{self, CobsAccumulator, CobsError};

/// The CRC of every link frame: CRC-32C.
pub const LINK_CRC: Crc<u32> = Crc::<u32>::new(&CRC_32_ISCSI);

/// Bytes of the CRC at the end of a decoded frame.
pub const CRC_LEN: usize = 4;

/// The longest frame on the wire, delimiter included: every peer can receive this much.
///
/// The largest message (16 refined grasps) needs [`WORST_CASE_FRAME_LEN`] = 1,237 bytes; the
/// limit is rounded up to 1,280 so that a later minor field fits without changing buffers.
pub const MAX_FRAME_LEN: usize = 1280;

/// The exact worst case: `COBS(Message::MAX_ENCODED_LEN + CRC_LEN) + 1`.
pub const WORST_CASE_FRAME_LEN: usize =
    cobs::max_encoded_len(Message::MAX_ENCODED_LEN + CRC_LEN) + 1;

const _: () = assert!(WORST_CASE_FRAME_LEN <= MAX_FRAME_LEN);
const _: () = assert!(MAX_FRAME_LEN <= u16::MAX as usize);

/// Why a message could not be framed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum EncodeError {
    /// The output buffer is too small (a buffer of [`MAX_FRAME_LEN`] bytes always suffices).
    BufferTooSmall,
}

impl fmt::Display for EncodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EncodeError::BufferTooSmall => {
                write!(f, "link frame buffer too small (use MAX_FRAME_LEN = {MAX_FRAME_LEN} bytes)")
            }
        }
    }
}

impl core::error::Error for EncodeError {}

/// Why a received frame was rejected.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum DecodeError {
    /// The frame was longer than [`MAX_FRAME_LEN`]; it was discarded up to its delimiter.
    Overflow,
    /// The COBS encoding is invalid (a truncated or corrupted frame).
    Cobs(CobsError),
    /// The decoded frame is shorter than its CRC.
    TooShort,
    /// The CRC does not match: the frame was corrupted.
    Crc {
        /// CRC carried by the frame.
        received: u32,
        /// CRC computed over the payload.
        computed: u32,
    },
    /// The payload is not a valid postcard [`Message`] (unknown tag, bad varint, a vector over
    /// its capacity, ...).
    Malformed(postcard::Error),
    /// The payload decoded but left bytes unread.
    TrailingBytes {
        /// Bytes left over.
        extra: usize,
    },
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DecodeError::Overflow => {
                write!(f, "link frame longer than {MAX_FRAME_LEN} bytes, discarded")
            }
            DecodeError::Cobs(e) => write!(f, "link frame: {e}"),
            DecodeError::TooShort => f.write_str("link frame shorter than its CRC"),
            DecodeError::Crc { received, computed } => write!(
                f,
                "link frame CRC mismatch (received {received:#010x}, computed {computed:#010x})"
            ),
            DecodeError::Malformed(e) => write!(f, "link frame payload is not a message: {e}"),
            DecodeError::TrailingBytes { extra } => {
                write!(f, "link frame payload has {extra} trailing bytes")
            }
        }
    }
}

impl core::error::Error for DecodeError {}

/// Frames `message` into `out` and returns the frame length (delimiter included).
pub fn encode_frame(message: &Message, out: &mut [u8]) -> Result<usize, EncodeError> {
    let cobs = Cobs::try_new(Slice::new(out)).map_err(|_| EncodeError::BufferTooSmall)?;
    let flavor = CrcModifier::new(cobs, LINK_CRC.digest());
    let frame = postcard::serialize_with_flavor(message, flavor)
        .map_err(|_| EncodeError::BufferTooSmall)?;
    Ok(frame.len())
}

/// Decodes one complete frame (with or without its trailing `0x00`) in place.
pub fn decode_frame(frame: &mut [u8]) -> Result<Message, DecodeError> {
    let body = match frame.split_last_mut() {
        Some((0, body)) => body,
        _ => frame,
    };
    if body.len() >= MAX_FRAME_LEN {
        return Err(DecodeError::Overflow);
    }
    let len = cobs::decode_in_place(body).map_err(DecodeError::Cobs)?;
    decode_body(body.get(..len).ok_or(DecodeError::TooShort)?)
}

/// Checks the CRC of a COBS-decoded frame and decodes its payload.
pub fn decode_body(body: &[u8]) -> Result<Message, DecodeError> {
    let split = body.len().checked_sub(CRC_LEN).ok_or(DecodeError::TooShort)?;
    let (payload, crc) = body.split_at_checked(split).ok_or(DecodeError::TooShort)?;
    let received = crc.try_into().map(u32::from_le_bytes).map_err(|_| DecodeError::TooShort)?;
    let computed = LINK_CRC.checksum(payload);
    if received != computed {
        return Err(DecodeError::Crc { received, computed });
    }
    let (message, rest) =
        postcard::take_from_bytes::<Message>(payload).map_err(DecodeError::Malformed)?;
    if !rest.is_empty() {
        return Err(DecodeError::TrailingBytes { extra: rest.len() });
    }
    Ok(message)
}

/// Rebuilds link messages from a byte stream (a serial port, a pty), without allocation.
///
/// About 1.3 KB: the receive buffer holds one frame of [`MAX_FRAME_LEN`] bytes.
#[derive(Debug, Clone, Default)]
pub struct LinkDecoder {
    acc: CobsAccumulator<{ MAX_FRAME_LEN - 1 }>,
    frames_ok: u32,
    frames_bad: u32,
}

impl LinkDecoder {
    /// An empty decoder.
    pub const fn new() -> Self {
        Self { acc: CobsAccumulator::new(), frames_ok: 0, frames_bad: 0 }
    }

    /// Forgets any partial frame.
    pub fn reset(&mut self) {
        self.acc.reset();
    }

    /// Frames decoded so far (wrapping).
    pub fn frames_ok(&self) -> u32 {
        self.frames_ok
    }

    /// Frames rejected so far (wrapping).
    pub fn frames_bad(&self) -> u32 {
        self.frames_bad
    }

    /// Takes one byte; returns a message or an error when a frame ends.
    pub fn push(&mut self, byte: u8) -> Option<Result<Message, DecodeError>> {
        let result = match self.acc.push(byte)? {
            Ok(body) => decode_body(body),
            Err(CobsError::Overflow) => Err(DecodeError::Overflow),
            Err(e) => Err(DecodeError::Cobs(e)),
        };
        if result.is_ok() {
            self.frames_ok = self.frames_ok.wrapping_add(1);
        } else {
            self.frames_bad = self.frames_bad.wrapping_add(1);
        }
        Some(result)
    }

    /// Feeds a chunk of bytes: the iterator yields every message (or error) the chunk completes.
    /// Bytes the iterator is not driven over stay unread (drop it early and they are lost).
    pub fn feed<'d, 'a>(&'d mut self, bytes: &'a [u8]) -> Feed<'d, 'a> {
        Feed { decoder: self, bytes }
    }
}

/// Iterator returned by [`LinkDecoder::feed`].
#[derive(Debug)]
pub struct Feed<'d, 'a> {
    decoder: &'d mut LinkDecoder,
    bytes: &'a [u8],
}

impl Feed<'_, '_> {
    /// Bytes of the chunk not yet consumed.
    pub fn remaining(&self) -> usize {
        self.bytes.len()
    }
}

impl Iterator for Feed<'_, '_> {
    type Item = Result<Message, DecodeError>;

    fn next(&mut self) -> Option<Self::Item> {
        while let Some((&byte, rest)) = self.bytes.split_first() {
            self.bytes = rest;
            if let Some(result) = self.decoder.push(byte) {
                return Some(result);
            }
        }
        None
    }
}
