//! Feeds arbitrary bytes to the decoder in arbitrary chunk sizes.
//!
//! Checks the decoder's promises beyond "no panic": memory stays bounded,
//! every byte is accounted for, every yielded frame re-encodes to a frame
//! that decodes to itself, and the chunking does not change the result.
//!
//! The byte balance uses the decoder's own `bytes_in_frames` counter, not
//! the re-encoded length of the yielded frames: a frame of a newer minor
//! version may carry trailing payload bytes that this crate ignores, so
//! re-encoding it gives a *shorter* frame (the first fuzz finding,
//! `tests/corpus/protocol/fuzz-longer-payload-accounting.hex`).
#![no_main]

use compassd_protocol::{Decoder, Frame, FRAME_OVERHEAD, MAX_FRAME_LEN};
use libfuzzer_sys::fuzz_target;

struct Run {
    frames: Vec<Frame>,
    skipped: u64,
    in_frames: u64,
    buffered: usize,
}

fn run(data: &[u8], chunk: usize) -> Run {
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
    let stats = decoder.stats();
    Run {
        frames,
        skipped: stats.bytes_skipped(),
        in_frames: stats.bytes_in_frames(),
        buffered: decoder.buffered_len(),
    }
}

fuzz_target!(|input: &[u8]| {
    let Some((&chunk_byte, data)) = input.split_first() else {
        return;
    };
    let chunked = run(data, usize::from(chunk_byte));
    let whole = run(data, data.len());
    assert_eq!(chunked.frames, whole.frames, "chunking changed the result");
    assert_eq!(chunked.skipped, whole.skipped, "chunking changed bytes_skipped");

    let mut reencoded = 0usize;
    for frame in &chunked.frames {
        let bytes = frame.to_bytes().expect("a decoded frame re-encodes");
        assert!(bytes.len() >= FRAME_OVERHEAD);
        reencoded += bytes.len();
        let mut decoder = Decoder::new();
        let again: Vec<_> = decoder.feed(&bytes).collect();
        assert_eq!(again, vec![Ok(frame.clone())]);
    }
    assert!(
        reencoded as u64 <= chunked.in_frames,
        "re-encoding grew the frames"
    );
    assert_eq!(
        chunked.skipped as usize + chunked.buffered + chunked.in_frames as usize,
        data.len(),
        "byte balance: skipped + buffered + in frames"
    );
});
