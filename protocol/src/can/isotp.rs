//! ISO-TP-style segmentation (ISO 15765-2, normal addressing) of messages over classic CAN
//! frames, and reassembly without allocation.
//!
//! Protocol control information (PCI) in the first data byte:
//!
//! | frame | byte 0 | byte 1 | data |
//! | --- | --- | --- | --- |
//! | single (SF) | `0x0L`, L = 1..=7 | data | L bytes |
//! | first (FF) | `0x1H` | `LL` | length `0xHLL` (8..=4095), first 6 bytes |
//! | consecutive (CF) | `0x2S`, S = 1, 2, ..., 15, 0, 1, ... | data | up to 7 bytes |
//! | flow control (FC) | `0x3F` | | not used here |
//!
//! Difference from ISO 15765-2: no flow control frame. Every message on our bus is one 20-byte
//! actuator message (three frames), and every receiver has room for a whole message per sender,
//! so the sender sends FF, CF 1, CF 2 back to back (block size 0, separation time 0 in ISO terms).
//! That saves the FC round trip per message, which would halve the bus's message rate.
//!
//! Reassembly keeps one slot per sender (CAN id). A new FF or SF restarts that sender's slot;
//! a CF out of sequence, a CF without an FF, or a gap longer than the time-out drops the partial
//! message. Time comes from the caller (`now_us`, any monotonic microsecond clock): reassembly
//! never waits, and [`Reassembler::poll`] expires partial messages whose sender fell silent.
//!
//! Panic contract: nothing here panics, on any input.

use core::fmt;

/// Longest message a single frame carries.
pub const MAX_SINGLE_LEN: usize = 7;
/// Data bytes in a first frame.
pub const FIRST_DATA: usize = 6;
/// Data bytes in a full consecutive frame.
pub const CONSECUTIVE_DATA: usize = 7;
/// Longest message ISO-TP's 12-bit length can announce.
pub const MAX_MESSAGE_LEN: usize = 4095;

/// Why a frame could not be segmented or reassembled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum IsoTpError {
    /// A message or frame with no data bytes.
    Empty,
    /// A PCI type other than SF, FF, CF (a flow control frame is reported as such).
    BadPci(u8),
    /// A flow control frame: this mapping does not use them.
    FlowControl,
    /// A length field that contradicts the frame (SF length 0 or beyond the frame, FF shorter
    /// than 8 or not a full frame, a short CF that is not the last).
    BadLength,
    /// The announced message is longer than the receiver's buffer (or than 4095 bytes).
    TooLong {
        /// Announced length.
        len: usize,
    },
    /// A consecutive frame with no first frame before it.
    UnexpectedConsecutive,
    /// A consecutive frame with the wrong sequence number: the partial message was dropped.
    Sequence {
        /// The sequence number expected.
        expected: u8,
        /// The one received.
        received: u8,
    },
    /// The gap since the previous frame of this message exceeded the time-out: dropped.
    Timeout,
    /// Every slot is busy with another sender's partial message.
    NoFreeSlot,
}

impl fmt::Display for IsoTpError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            IsoTpError::Empty => f.write_str("ISO-TP: no data bytes"),
            IsoTpError::BadPci(p) => write!(f, "ISO-TP: unknown PCI type {p:#x}"),
            IsoTpError::FlowControl => f.write_str("ISO-TP: flow control frames are not used"),
            IsoTpError::BadLength => f.write_str("ISO-TP: length field contradicts the frame"),
            IsoTpError::TooLong { len } => write!(f, "ISO-TP: message of {len} bytes is too long"),
            IsoTpError::UnexpectedConsecutive => {
                f.write_str("ISO-TP: consecutive frame without a first frame")
            }
            IsoTpError::Sequence { expected, received } => write!(
                f,
                "ISO-TP: sequence number {received}, expected {expected}: message dropped"
            ),
            IsoTpError::Timeout => {
                f.write_str("ISO-TP: consecutive frame too late: message dropped")
            }
            IsoTpError::NoFreeSlot => f.write_str("ISO-TP: no free reassembly slot"),
        }
    }
}

impl core::error::Error for IsoTpError {}

/// The data of one CAN frame (0..=8 bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameData {
    data: [u8; 8],
    len: u8,
}

impl FrameData {
    /// The data bytes.
    pub fn as_slice(&self) -> &[u8] {
        self.data.get(..usize::from(self.len)).unwrap_or(&self.data)
    }
}

/// Number of frames a message of `len` bytes takes.
pub const fn frame_count(len: usize) -> usize {
    if len <= MAX_SINGLE_LEN { 1 } else { 1 + (len - FIRST_DATA).div_ceil(CONSECUTIVE_DATA) }
}

/// Splits `message` into frames ([`Segments`] yields their data).
pub fn segment(message: &[u8]) -> Result<Segments<'_>, IsoTpError> {
    if message.is_empty() {
        return Err(IsoTpError::Empty);
    }
    if message.len() > MAX_MESSAGE_LEN {
        return Err(IsoTpError::TooLong { len: message.len() });
    }
    Ok(Segments { message, offset: 0, seq: 0 })
}

/// Iterator over the frames of one message, in sending order.
#[derive(Debug, Clone)]
pub struct Segments<'a> {
    message: &'a [u8],
    offset: usize,
    seq: u8,
}

impl Iterator for Segments<'_> {
    type Item = FrameData;

    fn next(&mut self) -> Option<FrameData> {
        let total = self.message.len();
        if self.offset >= total {
            return None;
        }
        let mut data = [0u8; 8];
        let (header, chunk_len) = if self.offset == 0 && total <= MAX_SINGLE_LEN {
            data[0] = total as u8;
            (1, total)
        } else if self.offset == 0 {
            data[0] = 0x10 | ((total >> 8) as u8 & 0x0F);
            data[1] = total as u8;
            (2, FIRST_DATA)
        } else {
            data[0] = 0x20 | (self.seq & 0x0F);
            (1, CONSECUTIVE_DATA.min(total - self.offset))
        };
        let chunk = self.message.get(self.offset..self.offset + chunk_len)?;
        data.get_mut(header..header + chunk_len)?.copy_from_slice(chunk);
        self.offset += chunk_len;
        self.seq = (self.seq + 1) & 0x0F;
        Some(FrameData { data, len: (header + chunk_len) as u8 })
    }
}

/// A reassembled message of at most `N` bytes, from the sender `key`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Complete<const N: usize> {
    /// The sender's key (see [`Reassembler::push`]).
    pub key: u32,
    len: usize,
    data: [u8; N],
}

impl<const N: usize> Complete<N> {
    /// The message bytes.
    pub fn as_slice(&self) -> &[u8] {
        self.data.get(..self.len).unwrap_or(&self.data)
    }
}

#[derive(Debug, Clone, Copy)]
struct Slot<const N: usize> {
    key: Option<u32>,
    len: usize,
    received: usize,
    next_seq: u8,
    deadline_us: u64,
    data: [u8; N],
}

impl<const N: usize> Slot<N> {
    const EMPTY: Self =
        Slot { key: None, len: 0, received: 0, next_seq: 0, deadline_us: 0, data: [0; N] };
}

/// Reassembles messages of at most `N` bytes from up to `SLOTS` interleaved senders.
#[derive(Debug, Clone)]
pub struct Reassembler<const SLOTS: usize, const N: usize> {
    slots: [Slot<N>; SLOTS],
    timeout_us: u64,
}

impl<const SLOTS: usize, const N: usize> Reassembler<SLOTS, N> {
    /// A reassembler that drops a partial message when more than `timeout_us` pass between two
    /// of its frames (ISO 15765-2's N_Cr; 1 ms suits a bus where frames follow back to back).
    pub const fn new(timeout_us: u64) -> Self {
        Self { slots: [Slot::EMPTY; SLOTS], timeout_us }
    }

    /// Partial messages in progress.
    pub fn in_progress(&self) -> usize {
        self.slots.iter().filter(|s| s.key.is_some()).count()
    }

    /// Drops every partial message.
    pub fn reset(&mut self) {
        self.slots = [Slot::EMPTY; SLOTS];
    }

    /// Drops partial messages whose time-out passed at `now_us`; returns how many.
    pub fn poll(&mut self, now_us: u64) -> usize {
        let mut expired = 0;
        for slot in self.slots.iter_mut() {
            if slot.key.is_some() && now_us > slot.deadline_us {
                *slot = Slot::EMPTY;
                expired += 1;
            }
        }
        expired
    }

    /// Takes the data of one frame from sender `key` (e.g. the CAN id) received at `now_us`.
    /// Returns the message a frame completes; an error drops (at most) that sender's partial
    /// message and leaves the others untouched.
    pub fn push(
        &mut self,
        key: u32,
        data: &[u8],
        now_us: u64,
    ) -> Result<Option<Complete<N>>, IsoTpError> {
        let (&pci, rest) = data.split_first().ok_or(IsoTpError::Empty)?;
        match pci >> 4 {
            0 => {
                self.drop_key(key);
                let len = usize::from(pci & 0x0F);
                if len == 0 || len > MAX_SINGLE_LEN || len > rest.len() {
                    return Err(IsoTpError::BadLength);
                }
                if len > N {
                    return Err(IsoTpError::TooLong { len });
                }
                let mut out = [0u8; N];
                out.get_mut(..len)
                    .ok_or(IsoTpError::TooLong { len })?
                    .copy_from_slice(rest.get(..len).ok_or(IsoTpError::BadLength)?);
                Ok(Some(Complete { key, len, data: out }))
            }
            1 => {
                self.drop_key(key);
                let (&low, first) = rest.split_first().ok_or(IsoTpError::BadLength)?;
                let len = usize::from(pci & 0x0F) << 8 | usize::from(low);
                if len <= MAX_SINGLE_LEN || first.len() != FIRST_DATA {
                    return Err(IsoTpError::BadLength);
                }
                if len > N {
                    return Err(IsoTpError::TooLong { len });
                }
                let timeout = self.timeout_us;
                let slot = self.free_slot(now_us).ok_or(IsoTpError::NoFreeSlot)?;
                *slot = Slot {
                    key: Some(key),
                    len,
                    received: FIRST_DATA,
                    next_seq: 1,
                    deadline_us: now_us.saturating_add(timeout),
                    data: [0; N],
                };
                slot.data
                    .get_mut(..FIRST_DATA)
                    .ok_or(IsoTpError::TooLong { len })?
                    .copy_from_slice(first);
                Ok(None)
            }
            2 => {
                let timeout = self.timeout_us;
                let slot = self
                    .slots
                    .iter_mut()
                    .find(|s| s.key == Some(key))
                    .ok_or(IsoTpError::UnexpectedConsecutive)?;
                match Self::consecutive(slot, pci & 0x0F, rest, now_us, timeout) {
                    Ok(true) => {
                        let done = Complete { key, len: slot.len, data: slot.data };
                        *slot = Slot::EMPTY;
                        Ok(Some(done))
                    }
                    Ok(false) => Ok(None),
                    Err(e) => {
                        *slot = Slot::EMPTY;
                        Err(e)
                    }
                }
            }
            3 => Err(IsoTpError::FlowControl),
            other => Err(IsoTpError::BadPci(other)),
        }
    }

    fn drop_key(&mut self, key: u32) {
        for slot in self.slots.iter_mut().filter(|s| s.key == Some(key)) {
            *slot = Slot::EMPTY;
        }
    }

    fn free_slot(&mut self, now_us: u64) -> Option<&mut Slot<N>> {
        self.slots.iter_mut().find(|s| s.key.is_none() || now_us > s.deadline_us)
    }

    /// Adds one consecutive frame to `slot`; `Ok(true)` when the message is complete.
    fn consecutive(
        slot: &mut Slot<N>,
        seq: u8,
        data: &[u8],
        now_us: u64,
        timeout_us: u64,
    ) -> Result<bool, IsoTpError> {
        if now_us > slot.deadline_us {
            return Err(IsoTpError::Timeout);
        }
        if seq != slot.next_seq {
            return Err(IsoTpError::Sequence { expected: slot.next_seq, received: seq });
        }
        let take = slot.len.saturating_sub(slot.received).min(CONSECUTIVE_DATA);
        let chunk = data.get(..take).ok_or(IsoTpError::BadLength)?;
        slot.data
            .get_mut(slot.received..slot.received + take)
            .ok_or(IsoTpError::TooLong { len: slot.len })?
            .copy_from_slice(chunk);
        slot.received += take;
        slot.next_seq = (slot.next_seq + 1) & 0x0F;
        slot.deadline_us = now_us.saturating_add(timeout_us);
        Ok(slot.received >= slot.len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec::Vec;

    const TIMEOUT_US: u64 = 1_000;

    fn frames(message: &[u8]) -> Vec<FrameData> {
        segment(message).unwrap().collect()
    }

    #[test]
    fn twenty_bytes_take_three_full_frames() {
        let msg: Vec<u8> = (1..=20).collect();
        let f = frames(&msg);
        assert_eq!(f.len(), 3);
        assert_eq!(frame_count(20), 3);
        assert_eq!(f[0].as_slice(), &[0x10, 0x14, 1, 2, 3, 4, 5, 6]);
        assert_eq!(f[1].as_slice(), &[0x21, 7, 8, 9, 10, 11, 12, 13]);
        assert_eq!(f[2].as_slice(), &[0x22, 14, 15, 16, 17, 18, 19, 20]);
        let mut r = Reassembler::<2, 20>::new(TIMEOUT_US);
        assert_eq!(r.push(7, f[0].as_slice(), 0), Ok(None));
        assert_eq!(r.push(7, f[1].as_slice(), 10), Ok(None));
        let done = r.push(7, f[2].as_slice(), 20).unwrap().unwrap();
        assert_eq!(done.as_slice(), &msg[..]);
        assert_eq!(r.in_progress(), 0);
    }

    #[test]
    fn sequence_numbers_wrap_after_fifteen() {
        let msg: Vec<u8> = (0..200).map(|i| i as u8).collect();
        let f = frames(&msg);
        assert_eq!(f.len(), frame_count(200));
        assert_eq!(f[15].as_slice()[0], 0x2F);
        assert_eq!(f[16].as_slice()[0], 0x20);
        let mut r = Reassembler::<1, 256>::new(TIMEOUT_US);
        let mut out = None;
        for fd in &f {
            out = r.push(1, fd.as_slice(), 0).unwrap();
        }
        assert_eq!(out.unwrap().as_slice(), &msg[..]);
    }

    #[test]
    fn single_frames_pass_through() {
        let f = frames(&[9, 8, 7]);
        assert_eq!(f[0].as_slice(), &[0x03, 9, 8, 7]);
        let mut r = Reassembler::<1, 20>::new(TIMEOUT_US);
        assert_eq!(r.push(0, f[0].as_slice(), 0).unwrap().unwrap().as_slice(), &[9, 8, 7]);
    }

    #[test]
    fn errors_drop_only_their_sender() {
        let msg: Vec<u8> = (1..=20).collect();
        let f = frames(&msg);
        let mut r = Reassembler::<2, 20>::new(TIMEOUT_US);
        r.push(1, f[0].as_slice(), 0).unwrap();
        r.push(2, f[0].as_slice(), 0).unwrap();
        // Sender 1 skips CF 1: dropped.
        assert_eq!(
            r.push(1, f[2].as_slice(), 1),
            Err(IsoTpError::Sequence { expected: 1, received: 2 })
        );
        assert_eq!(r.push(1, f[1].as_slice(), 2), Err(IsoTpError::UnexpectedConsecutive));
        // Sender 2 is unaffected.
        r.push(2, f[1].as_slice(), 3).unwrap();
        assert!(r.push(2, f[2].as_slice(), 4).unwrap().is_some());
    }

    #[test]
    fn late_frames_time_out() {
        let msg: Vec<u8> = (1..=20).collect();
        let f = frames(&msg);
        let mut r = Reassembler::<1, 20>::new(TIMEOUT_US);
        r.push(1, f[0].as_slice(), 0).unwrap();
        assert_eq!(r.push(1, f[1].as_slice(), TIMEOUT_US + 1), Err(IsoTpError::Timeout));
        r.push(1, f[0].as_slice(), 5_000).unwrap();
        assert_eq!(r.poll(5_000 + TIMEOUT_US), 0);
        assert_eq!(r.poll(5_001 + TIMEOUT_US), 1);
        assert_eq!(r.in_progress(), 0);
    }

    #[test]
    fn slots_are_bounded() {
        let msg: Vec<u8> = (1..=20).collect();
        let f = frames(&msg);
        let mut r = Reassembler::<1, 20>::new(TIMEOUT_US);
        r.push(1, f[0].as_slice(), 0).unwrap();
        assert_eq!(r.push(2, f[0].as_slice(), 0), Err(IsoTpError::NoFreeSlot));
        // Once sender 1's message expired its slot is free again.
        assert_eq!(r.push(2, f[0].as_slice(), TIMEOUT_US + 1), Ok(None));
    }

    #[test]
    fn malformed_frames_are_rejected() {
        let mut r = Reassembler::<1, 20>::new(TIMEOUT_US);
        assert_eq!(r.push(0, &[], 0), Err(IsoTpError::Empty));
        assert_eq!(r.push(0, &[0x00], 0), Err(IsoTpError::BadLength));
        assert_eq!(r.push(0, &[0x05, 1, 2], 0), Err(IsoTpError::BadLength));
        assert_eq!(r.push(0, &[0x10, 0x05, 1, 2, 3, 4, 5, 6], 0), Err(IsoTpError::BadLength));
        assert_eq!(r.push(0, &[0x10, 0x20, 1, 2, 3], 0), Err(IsoTpError::BadLength));
        assert_eq!(
            r.push(0, &[0x10, 0x40, 1, 2, 3, 4, 5, 6], 0),
            Err(IsoTpError::TooLong { len: 64 })
        );
        assert_eq!(r.push(0, &[0x30, 0, 0], 0), Err(IsoTpError::FlowControl));
        assert_eq!(r.push(0, &[0x45], 0), Err(IsoTpError::BadPci(4)));
        assert_eq!(segment(&[]).err(), Some(IsoTpError::Empty));
        assert_eq!(segment(&[0; 4096]).err(), Some(IsoTpError::TooLong { len: 4096 }));
    }
}
