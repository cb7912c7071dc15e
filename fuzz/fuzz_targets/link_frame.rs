//! Host-link frames: arbitrary bytes through the stream decoder (accumulator + COBS + CRC +
//! postcard) and through `decode_frame`. Whatever decodes must re-encode and decode to itself.
#![no_main]

use libfuzzer_sys::fuzz_target;
use transgrasp_protocol::link::{LinkDecoder, Message, decode_frame, encode_frame};
use transgrasp_protocol::MAX_FRAME_LEN;

fn check(message: &Message) {
    let mut frame = [0u8; MAX_FRAME_LEN];
    let n = encode_frame(message, &mut frame).expect("a decoded message always re-encodes");
    let mut copy = frame;
    let again = decode_frame(&mut copy[..n]).expect("a re-encoded message always decodes");
    let mut frame2 = [0u8; MAX_FRAME_LEN];
    let n2 = encode_frame(&again, &mut frame2).expect("re-encodes");
    // Compared as bytes: NaN payloads make `==` on messages useless.
    assert_eq!(frame[..n], frame2[..n2], "encode(decode(encode(m))) == encode(m)");
    let _ = message.validate();
}

fuzz_target!(|data: &[u8]| {
    let mut decoder = LinkDecoder::new();
    // Split the input at its first byte's value so chunk boundaries vary too.
    let split = data.first().map_or(0, |&b| usize::from(b)).min(data.len());
    let (a, b) = data.split_at(split);
    for result in decoder.feed(a) {
        if let Ok(m) = result {
            check(&m);
        }
    }
    for result in decoder.feed(b) {
        if let Ok(m) = result {
            check(&m);
        }
    }
    let mut copy = data.to_vec();
    if let Ok(m) = decode_frame(&mut copy) {
        check(&m);
    }
});
