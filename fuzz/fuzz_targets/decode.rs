//! Feeds arbitrary bytes to the decoder in arbitrary chunk sizes.
//!
//! Checks the decoder's promises beyond "no panic": memory stays bounded,
//! every byte is accounted for, every yielded frame re-encodes to a frame
//! that decodes to itself, and the chunking does not change the result.
#![no_main]

use compassd_protocol::{Decoder, Frame, MAX_FRAME_LEN};
use libfuzzer_sys::fuzz_target;

fn run(data: &[u8], chunk: usize) -> (Vec<Frame>, u64, usize) {
    let mut decoder = Decoder::new();
    let mut frames = Vec::new();
    for piece in data.chunks(chunk.max(1)) {
        for item in decoder.feed(piece) {
            if let Ok(frame) = item {
                frames.push(frame);
            }
        }
        assert!(decoder.buffered_len() <= 2 * MAX_FRAME_LEN);
    }
    (frames, decoder.stats().bytes_skipped(), decoder.buffered_len())
}

fuzz_target!(|input: &[u8]| {
    let Some((&chunk_byte, data)) = input.split_first() else {
        return;
    };
    let (frames, skipped, buffered) = run(data, usize::from(chunk_byte));
    let (whole, _, _) = run(data, data.len());
    assert_eq!(frames, whole, "chunking changed the result");

    let mut in_frames = 0usize;
    for frame in &frames {
        let bytes = frame.to_bytes().expect("a decoded frame re-encodes");
        in_frames += bytes.len();
        let mut decoder = Decoder::new();
        let again: Vec<_> = decoder.feed(&bytes).collect();
        assert_eq!(again, vec![Ok(frame.clone())]);
    }
    assert_eq!(skipped as usize + buffered + in_frames, data.len());
});
