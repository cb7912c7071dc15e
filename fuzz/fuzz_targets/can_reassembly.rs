//! CAN reassembly: the input is a sequence of frames, each `[id_lo, id_hi_and_flags, dt, len,
//! data...]` (11-bit id; bit 3 of byte 1: extended, bit 4: remote; `dt` µs x 16 since the last
//! frame; `len` mod 9 data bytes), fed to the actuator receiver and to a raw ISO-TP reassembler.
//! Whatever completes must parse cleanly or fail cleanly; slots stay bounded.
#![no_main]

use embedded_can::{ExtendedId, Frame, Id, StandardId};
use libfuzzer_sys::fuzz_target;
use transgrasp_protocol::can::isotp::{self, Reassembler};
use transgrasp_protocol::can::{ActuatorReceiver, CanEvent, CanFrame, DEFAULT_REASSEMBLY_TIMEOUT_US};
use transgrasp_protocol::jaco::ActuatorRepr;

fuzz_target!(|data: &[u8]| {
    let mut rx = ActuatorReceiver::<4>::new(DEFAULT_REASSEMBLY_TIMEOUT_US);
    let mut raw = Reassembler::<3, 64>::new(DEFAULT_REASSEMBLY_TIMEOUT_US);
    let mut now = 0u64;
    let mut rest = data;
    while let [lo, hi, dt, len, tail @ ..] = rest {
        let n = usize::from(*len % 9).min(tail.len());
        let (payload, next) = tail.split_at(n);
        rest = next;
        now += u64::from(*dt) * 16;
        let raw_id = u32::from(*lo) | (u32::from(*hi & 0x07) << 8);
        let id: Id = if hi & 0x08 != 0 {
            ExtendedId::new(raw_id | (u32::from(*lo) << 18)).expect("29 bits").into()
        } else {
            StandardId::new(raw_id as u16).expect("11 bits").into()
        };
        let frame = if hi & 0x10 != 0 {
            CanFrame::new_remote(id, n).expect("dlc <= 8")
        } else {
            CanFrame::new(id, payload).expect("<= 8 bytes")
        };
        if let Ok(Some(CanEvent::Message { channel, bytes })) = rx.push(&frame, now) {
            if let Ok(repr) = ActuatorRepr::parse_bytes(&bytes) {
                let _ = channel.carries(&repr);
            }
        }
        if let Ok(Some(done)) = raw.push(raw_id, payload, now) {
            let message = done.as_slice();
            assert!(!message.is_empty() && message.len() <= 64);
            // A reassembled message segments back into frames that reassemble to it.
            let mut again = Reassembler::<1, 64>::new(DEFAULT_REASSEMBLY_TIMEOUT_US);
            let mut out = None;
            for f in isotp::segment(message).expect("1..=64 bytes") {
                out = again.push(0, f.as_slice(), 0).expect("own segments reassemble");
            }
            assert_eq!(out.expect("complete").as_slice(), message);
        }
        if hi & 0x20 != 0 {
            rx.poll(now);
            raw.poll(now);
        }
        assert!(rx.in_progress() <= 4 && raw.in_progress() <= 3);
    }
});
