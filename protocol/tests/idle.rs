//! The idle flush (`docs/protocol.md` 2.2): a false header that announces a
//! long payload must not swallow a reply on a quiet line. Time is simulated:
//! the decoder is told `now`, never reads a clock.
#![allow(clippy::unwrap_used)]

mod common;

use std::time::{Duration, Instant};

use common::{frame, Payload, T_ACK, T_PARAM_COMMIT};
use compassd_protocol::{DecodeError, Decoder, Frame, Message, DEFAULT_IDLE_TIMEOUT};

/// A header with a plausible 400-byte length and nothing behind it: a
/// dropped length byte or a fake sync in noise.
fn false_header() -> Vec<u8> {
    vec![
        0xC0,
        0x4D,
        0x10,
        T_PARAM_COMMIT,
        0x00,
        0x07,
        0x00,
        0x90,
        0x01,
    ]
}

fn ack(seq: u16) -> Vec<u8> {
    frame(T_ACK, 300 + seq, &Payload::default().u8(0x33).u16(seq).0)
}

/// Byte time at 115200 baud, 8N1.
const BYTE: Duration = Duration::from_nanos(86_806);

struct Link {
    decoder: Decoder,
    frames: Vec<(Frame, Instant)>,
    idle_errors: usize,
}

impl Link {
    fn new() -> Self {
        Self {
            decoder: Decoder::new(),
            frames: Vec::new(),
            idle_errors: 0,
        }
    }

    fn take(&mut self, items: Vec<Result<Frame, DecodeError>>, now: Instant) {
        for item in items {
            match item {
                Ok(f) => self.frames.push((f, now)),
                Err(DecodeError::IdleTimeout { .. }) => self.idle_errors += 1,
                Err(_) => {}
            }
        }
    }

    /// Delivers `bytes` in `chunk`-sized reads, one byte time apart per byte.
    fn send(&mut self, bytes: &[u8], chunk: usize, mut now: Instant) -> Instant {
        for piece in bytes.chunks(chunk) {
            now += BYTE * piece.len() as u32;
            let items: Vec<_> = self.decoder.handle_bytes(piece, now).collect();
            self.take(items, now);
        }
        now
    }

    /// The driver's timer: sleep until `poll_timeout`, if it is before `until`.
    fn idle_until(&mut self, until: Instant) {
        while let Some(deadline) = self.decoder.poll_timeout() {
            if deadline > until {
                break;
            }
            self.decoder.handle_timeout(deadline);
            let items: Vec<_> = std::iter::from_fn(|| self.decoder.next_frame()).collect();
            self.take(items, deadline);
        }
    }
}

fn acks(link: &Link) -> Vec<u16> {
    link.frames
        .iter()
        .filter_map(|(f, _)| match f.message {
            Message::Ack(a) => Some(a.seq),
            _ => None,
        })
        .collect()
}

#[test]
fn reply_behind_a_false_header_arrives_after_the_idle_timeout_for_every_chunk_size() {
    let t0 = Instant::now();
    let reply = ack(7);
    for chunk in 1..=reply.len() + 9 {
        let mut link = Link::new();
        let t = link.send(&false_header(), chunk, t0);
        // The module answers 2 ms later: the reply is swallowed by the false candidate.
        let t_reply_end = link.send(&reply, chunk, t + Duration::from_millis(2));
        assert!(
            acks(&link).is_empty(),
            "chunk {chunk}: the false header held nothing back?"
        );
        assert!(link.decoder.buffered_len() > 0);
        let deadline = link.decoder.poll_timeout().expect("a timeout is armed");
        assert_eq!(
            deadline,
            t_reply_end + DEFAULT_IDLE_TIMEOUT,
            "chunk {chunk}"
        );
        // Nothing happens before the deadline ...
        link.decoder
            .handle_timeout(deadline - Duration::from_micros(1));
        assert_eq!(link.decoder.next_frame(), None);
        // ... and the reply comes out at it.
        link.idle_until(t_reply_end + Duration::from_secs(1));
        assert_eq!(acks(&link), vec![7], "chunk {chunk}");
        assert_eq!(link.frames[0].1, deadline, "chunk {chunk}");
        assert_eq!(link.decoder.buffered_len(), 0, "chunk {chunk}");
        assert_eq!(link.decoder.poll_timeout(), None);
        let st = link.decoder.stats();
        assert!(st.idle_flushes() >= 1, "chunk {chunk}");
        assert_eq!(st.idle_flushes() as usize, link.idle_errors);
        assert_eq!(
            st.bytes_skipped() + st.bytes_in_frames(),
            (false_header().len() + reply.len()) as u64,
            "chunk {chunk}: byte balance"
        );
    }
}

#[test]
fn bytes_after_the_gap_flush_the_stale_candidate_before_they_are_decoded() {
    let t0 = Instant::now();
    for chunk in 1..=20 {
        let mut link = Link::new();
        let t = link.send(&false_header(), chunk, t0);
        // The driver's timer never fired (or it has none): the reply itself comes after the gap.
        let end = link.send(
            &ack(9),
            chunk,
            t + DEFAULT_IDLE_TIMEOUT + Duration::from_millis(1),
        );
        assert_eq!(acks(&link), vec![9], "chunk {chunk}");
        assert!(link.frames[0].1 <= end);
        assert_eq!(link.decoder.stats().idle_flushes(), 1, "chunk {chunk}");
    }
}

#[test]
fn a_genuine_frame_with_gaps_shorter_than_the_timeout_is_not_flushed() {
    let t0 = Instant::now();
    let reply = ack(3);
    for chunk in 1..reply.len() {
        let mut link = Link::new();
        let mut now = t0;
        for piece in reply.chunks(chunk) {
            // A USB-serial latency timer of 16 ms between reads.
            now += Duration::from_millis(16);
            let items: Vec<_> = link.decoder.handle_bytes(piece, now).collect();
            link.take(items, now);
            link.idle_until(now + Duration::from_millis(16) - Duration::from_nanos(1));
        }
        assert_eq!(acks(&link), vec![3], "chunk {chunk}");
        assert_eq!(link.decoder.stats().idle_flushes(), 0);
    }
}

#[test]
fn an_idle_gap_inside_a_frame_loses_only_that_frame() {
    // A frame whose tail arrives after the gap is abandoned; the next one is not.
    let t0 = Instant::now();
    let first = ack(1);
    let second = ack(2);
    let mut link = Link::new();
    let t = link.send(&first[..6], 64, t0);
    let t = link.send(&first[6..], 64, t + DEFAULT_IDLE_TIMEOUT);
    link.send(&second, 64, t);
    assert_eq!(acks(&link), vec![2]);
    assert_eq!(link.decoder.stats().idle_flushes(), 1);
}

#[test]
fn untimed_use_never_arms_a_timeout() {
    let mut decoder = Decoder::new();
    let items: Vec<_> = decoder.feed(&false_header()).collect();
    assert!(items.is_empty());
    assert_eq!(decoder.poll_timeout(), None);
    decoder.handle_timeout(Instant::now() + Duration::from_secs(3600));
    assert_eq!(decoder.next_frame(), None);
    assert_eq!(decoder.buffered_len(), false_header().len());
}

#[test]
fn the_idle_timeout_is_configurable() {
    let t0 = Instant::now();
    let mut decoder = Decoder::with_idle_timeout(Duration::from_millis(200));
    assert_eq!(decoder.idle_timeout(), Duration::from_millis(200));
    let _ = decoder.handle_bytes(&false_header(), t0).count();
    assert_eq!(
        decoder.poll_timeout(),
        Some(t0 + Duration::from_millis(200))
    );
}
