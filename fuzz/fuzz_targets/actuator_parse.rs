//! JACO actuator messages: arbitrary bytes through the zero-copy view and the checked parser,
//! and through the serial stream decoder. Whatever parses must emit and parse to itself.
#![no_main]

use libfuzzer_sys::fuzz_target;
use transgrasp_protocol::jaco::serial::{SerialDecoder, encode_serial};
use transgrasp_protocol::jaco::{ActuatorMessage, ActuatorRepr};

fn check(bytes: &[u8]) {
    if let Ok(view) = ActuatorMessage::new_checked(bytes) {
        let _ = (view.command(), view.source(), view.destination(), view.payload());
        for i in 0..5 {
            let _ = (view.word_u32(i), view.word_f32(i));
        }
        if let Ok(repr) = ActuatorRepr::parse(&view) {
            let emitted = repr.to_bytes();
            assert_eq!(ActuatorRepr::parse_bytes(&emitted), Ok(repr));
            assert_eq!(emitted.len(), repr.buffer_len());
            let mut rx = SerialDecoder::new();
            let back = encode_serial(&emitted).iter().find_map(|&b| rx.push(b));
            assert_eq!(back, Some(Ok(emitted)));
        }
    }
}

fuzz_target!(|data: &[u8]| {
    check(data);
    let mut decoder = SerialDecoder::new();
    for &byte in data {
        if let Some(Ok(message)) = decoder.push(byte) {
            check(&message);
        }
    }
});
