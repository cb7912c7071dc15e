//! Actuator messages over a serial line (RS-485, a UART, a USB serial adapter, a pty).
//!
//! Frame: `COBS(message[20] ++ CRC-16/MODBUS(message) little-endian) ++ 00`. COBS of 22 bytes is
//! always 23 bytes, so every frame is exactly [`SERIAL_FRAME_LEN`] = 24 bytes on the wire.
//!
//! Why COBS rather than a sync pattern: with a sync byte pair, the data itself can hold the
//! pattern, so a receiver that lost sync can lock onto a false start and must rescan its window
//! after every CRC failure. With COBS the only `0x00` on the line is the delimiter: after any
//! corruption, dropped or inserted bytes, the decoder is back in sync at the next delimiter,
//! losing at most the frame the damage was in, for the same 4 bytes of overhead. The CRC
//! (CRC-16/MODBUS: poly `0x8005` reflected, init `0xFFFF`, the CRC of RS-485 field buses) then
//! rejects the damaged frame: Hamming distance 4 over these 160 bits.
//!
//! Panic contract: nothing here panics, on any input.

use core::fmt;

use crc::{CRC_16_MODBUS, Crc};

use super::MESSAGE_LEN;
use crate::cobs::{self, CobsAccumulator, CobsError};

/// The CRC of serial actuator frames.
pub const SERIAL_CRC: Crc<u16> = Crc::<u16>::new(&CRC_16_MODBUS);

/// Length of a serial frame on the wire, delimiter included.
pub const SERIAL_FRAME_LEN: usize = cobs::max_encoded_len(MESSAGE_LEN + 2) + 1;

const _: () = assert!(SERIAL_FRAME_LEN == 24);

/// Frames one 20-byte actuator message.
pub fn encode_serial(message: &[u8; MESSAGE_LEN]) -> [u8; SERIAL_FRAME_LEN] {
    let mut body = [0u8; MESSAGE_LEN + 2];
    let (msg, crc) = body.split_at_mut(MESSAGE_LEN);
    msg.copy_from_slice(message);
    crc.copy_from_slice(&SERIAL_CRC.checksum(message).to_le_bytes());
    let mut frame = [0u8; SERIAL_FRAME_LEN];
    // The buffer is sized for the worst case of 22 bytes, so encoding cannot fail; the last
    // byte stays the 0x00 delimiter.
    let _ = cobs::encode(&body, &mut frame);
    frame
}

/// Why a serial frame was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum SerialError {
    /// More than 23 bytes before a delimiter: discarded.
    Overflow,
    /// Invalid COBS (a truncated or corrupted frame).
    Cobs(CobsError),
    /// A frame that decodes to another length than 22 bytes.
    Length {
        /// Decoded length.
        len: usize,
    },
    /// The CRC does not match.
    Crc {
        /// CRC carried by the frame.
        received: u16,
        /// CRC computed over the message.
        computed: u16,
    },
}

impl fmt::Display for SerialError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SerialError::Overflow => f.write_str("serial actuator frame too long, discarded"),
            SerialError::Cobs(e) => write!(f, "serial actuator frame: {e}"),
            SerialError::Length { len } => {
                write!(f, "serial actuator frame decodes to {len} bytes, expected 22")
            }
            SerialError::Crc { received, computed } => write!(
                f,
                "serial actuator frame CRC mismatch (received {received:#06x}, computed {computed:#06x})"
            ),
        }
    }
}

impl core::error::Error for SerialError {}

/// Checks a COBS-decoded serial frame (22 bytes) and returns the message.
pub fn decode_body(body: &[u8]) -> Result<[u8; MESSAGE_LEN], SerialError> {
    if body.len() != MESSAGE_LEN + 2 {
        return Err(SerialError::Length { len: body.len() });
    }
    let (msg, crc) = body.split_at_checked(MESSAGE_LEN).ok_or(SerialError::Length { len: 0 })?;
    let received = crc
        .try_into()
        .map(u16::from_le_bytes)
        .map_err(|_| SerialError::Length { len: body.len() })?;
    let computed = SERIAL_CRC.checksum(msg);
    if received != computed {
        return Err(SerialError::Crc { received, computed });
    }
    msg.try_into().map_err(|_| SerialError::Length { len: body.len() })
}

/// Rebuilds actuator messages from a serial byte stream; resynchronises at every delimiter.
#[derive(Debug, Clone, Default)]
pub struct SerialDecoder {
    acc: CobsAccumulator<{ SERIAL_FRAME_LEN - 1 }>,
}

impl SerialDecoder {
    /// An empty decoder.
    pub const fn new() -> Self {
        Self { acc: CobsAccumulator::new() }
    }

    /// Forgets any partial frame.
    pub fn reset(&mut self) {
        self.acc.reset();
    }

    /// Takes one byte; returns a message (its 20 bytes, not yet parsed) or an error when a frame
    /// ends.
    pub fn push(&mut self, byte: u8) -> Option<Result<[u8; MESSAGE_LEN], SerialError>> {
        Some(match self.acc.push(byte)? {
            Ok(body) => decode_body(body),
            Err(CobsError::Overflow) => Err(SerialError::Overflow),
            Err(e) => Err(SerialError::Cobs(e)),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec::Vec;

    #[test]
    fn crc_is_modbus() {
        // PROTOCOLS.md: `09 03 07 D0 00 03` carries CRC bytes `04 0E` (low byte first).
        let crc = SERIAL_CRC.checksum(&[0x09, 0x03, 0x07, 0xD0, 0x00, 0x03]);
        assert_eq!(crc.to_le_bytes(), [0x04, 0x0E]);
    }

    #[test]
    fn resyncs_after_garbage_and_truncation() {
        let msg: [u8; 20] = core::array::from_fn(|i| i as u8);
        let frame = encode_serial(&msg);
        let mut stream = Vec::new();
        // Garbage without a delimiter merges with the next frame and costs that frame only.
        stream.extend_from_slice(&[0x55, 0xAA, 0x13]);
        stream.extend_from_slice(&frame);
        stream.extend_from_slice(&frame);
        stream.extend_from_slice(&frame[..10]); // truncated frame: a lost tail
        stream.push(0);
        stream.extend_from_slice(&[0x42; 40]); // over-long run
        stream.push(0);
        let mut corrupt = frame;
        corrupt[5] ^= 0x10;
        stream.extend_from_slice(&corrupt);
        stream.extend_from_slice(&frame);
        let mut dec = SerialDecoder::new();
        let results: Vec<_> = stream.iter().filter_map(|&b| dec.push(b)).collect();
        assert!(results[0].is_err()); // the garbage
        assert_eq!(results[1], Ok(msg));
        assert!(results[2].is_err()); // truncated
        assert_eq!(results[3], Err(SerialError::Overflow));
        assert!(results[4].is_err()); // corrupted
        assert_eq!(results[5], Ok(msg));
        assert_eq!(results.len(), 6);
    }
}
