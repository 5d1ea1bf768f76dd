//! The committed protocol regression corpus (`tests/corpus/protocol/*.hex`),
//! read by the protocol crate itself so that `cargo test -p
//! compassd-protocol` checks it without the integration suite.
//!
//! Each `NAME.hex` (hex bytes; whitespace and `#` comments ignored) has a
//! sibling `NAME.hex.expect` whose first line is `frames=N errors=M`. A
//! second line `bug: WHY` marks a known bug: a mismatch is then printed, not
//! failed (the integration suite's `protocol_corpus` reads the same files
//! with the same convention).
//!
//! Beyond the counts, every file must keep the decoder's byte balance
//! (`bytes_skipped + bytes_in_frames + buffered_len == bytes fed`) and yield
//! the same frames for every chunk size from 1 to 64: the fuzz finding
//! `fuzz-longer-payload-accounting.hex` is a case of the former.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use compassd_protocol::{Decoder, Frame};

fn corpus_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/corpus/protocol")
}

fn parse_hex(text: &str) -> Vec<u8> {
    let digits: Vec<u8> = text
        .lines()
        .map(|l| l.split('#').next().unwrap_or(""))
        .flat_map(|l| l.bytes().filter(|b| !b.is_ascii_whitespace()))
        .collect();
    assert!(digits.len() % 2 == 0, "odd number of hex digits");
    digits
        .chunks(2)
        .map(|p| u8::from_str_radix(std::str::from_utf8(p).unwrap(), 16).unwrap())
        .collect()
}

struct Outcome {
    frames: Vec<Frame>,
    errors: usize,
}

fn decode(bytes: &[u8], chunk: usize) -> Outcome {
    let mut decoder = Decoder::new();
    let mut frames = Vec::new();
    let mut errors = 0;
    for piece in bytes.chunks(chunk.max(1)) {
        for item in decoder.feed(piece) {
            match item {
                Ok(f) => frames.push(f),
                Err(_) => errors += 1,
            }
        }
    }
    let st = decoder.stats();
    assert_eq!(
        st.bytes_skipped() + st.bytes_in_frames() + decoder.buffered_len() as u64,
        bytes.len() as u64,
        "byte balance at chunk size {chunk}"
    );
    assert_eq!(
        st.errors() as usize,
        errors,
        "errors() counts every Err item"
    );
    Outcome { frames, errors }
}

#[test]
fn protocol_corpus_counts_balance_and_chunking() {
    let mut files: Vec<PathBuf> = std::fs::read_dir(corpus_dir())
        .expect("tests/corpus/protocol exists")
        .map(|e| e.expect("directory entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "hex"))
        .collect();
    files.sort();
    assert!(files.len() >= 10, "corpus went missing: {files:?}");
    let mut failures = Vec::new();
    for path in &files {
        let bytes = parse_hex(&std::fs::read_to_string(path).unwrap());
        let note = std::fs::read_to_string(format!("{}.expect", path.display()))
            .unwrap_or_else(|e| panic!("{}: {e}: every corpus file needs one", path.display()));
        let mut lines = note.lines();
        let expect = lines.next().unwrap_or("").trim().to_owned();
        let bug = lines.any(|l| l.trim().starts_with("bug:"));

        let whole = decode(&bytes, bytes.len());
        for chunk in 1..=64 {
            let again = decode(&bytes, chunk);
            assert_eq!(
                again.frames,
                whole.frames,
                "{}: chunk {chunk}",
                path.display()
            );
            assert_eq!(
                again.errors,
                whole.errors,
                "{}: chunk {chunk}",
                path.display()
            );
        }
        let outcome = format!("frames={} errors={}", whole.frames.len(), whole.errors);
        match (outcome == expect, bug) {
            (true, false) | (false, true) => {}
            (false, false) => failures.push(format!(
                "{}: expected `{expect}`, got `{outcome}`",
                path.display()
            )),
            (true, true) => failures.push(format!("{}: fixed, remove `bug:`", path.display())),
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn fuzz_finding_longer_payload_is_delivered_and_fully_counted() {
    let text = std::fs::read_to_string(corpus_dir().join("fuzz-longer-payload-accounting.hex"))
        .expect("the regression input is committed");
    let bytes = parse_hex(&text);
    let mut decoder = Decoder::new();
    let frames: Vec<Frame> = decoder
        .feed(&bytes)
        .map(|i| i.expect("no errors"))
        .collect();
    assert_eq!(frames.len(), 2);
    // The re-encoded ACK drops the 248 bytes it does not know ...
    let reencoded: usize = frames.iter().map(|f| f.to_bytes().unwrap().len()).sum();
    assert_eq!(reencoded, 14 + 15);
    // ... but the decoder counts what was on the wire.
    assert_eq!(decoder.stats().bytes_in_frames(), bytes.len() as u64);
    assert_eq!(decoder.stats().bytes_skipped(), 0);
}
