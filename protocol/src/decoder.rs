//! Sans-IO frame decoder with byte-level resynchronisation.
//!
//! The decoder owns a fixed buffer of `2 * MAX_FRAME_LEN` bytes and never
//! grows it, whatever a length field says. Bytes in the buffer always begin
//! at a *candidate* sync; everything before the first candidate is dropped
//! (and counted) as soon as it is seen.
//!
//! When a candidate turns out to be false — oversize length, CRC mismatch,
//! or reserved bits set — only its first byte is dropped and the
//! search restarts from the next byte. A real frame that begins anywhere
//! inside the false one (garbage that happened to contain the sync bytes, or
//! a frame whose tail was lost) is therefore still found, because its bytes
//! are still in the buffer.
//!
//! A false candidate whose length field is plausible waits for its
//! announced bytes. While the line keeps carrying bytes that costs at most
//! one maximum frame; on a quiet line (streams stopped, one reply expected)
//! it would hold the reply forever. So the decoder also knows *time*, passed
//! in by the caller and never read from a clock: a sender transmits a
//! frame's bytes back to back, so an incomplete candidate followed by an
//! idle gap of [`DEFAULT_IDLE_TIMEOUT`] is false (or lost its tail), and the
//! buffered bytes are searched again from the byte after its sync
//! ([`Decoder::handle_timeout`], `docs/protocol.md` 2.2).

use crate::frame::{check_crc, payload_of, Frame, RawHeader, MAX_FRAME_LEN, MAX_PAYLOAD_LEN, SYNC};
use crate::message::{Message, PayloadError};
use crate::version::Version;

use std::time::{Duration, Instant};

/// Idle gap after which an incomplete candidate is declared false
/// (`docs/protocol.md` 2.2, `T_idle`). Senders keep a frame's bytes within
/// 2 byte times of each other (174 µs at 115200 baud); the rest of the
/// 50 ms covers what a host's transport adds on top (USB-serial latency
/// timers of up to 16 ms, HID polling, scheduling) with a margin, and it is
/// still short against the 500 ms a host waits for a reply.
pub const DEFAULT_IDLE_TIMEOUT: Duration = Duration::from_millis(50);

/// Buffer capacity. Twice the largest frame so several small frames can be
/// accepted per `push` and compaction (a memmove) is rare.
const BUF_CAP: usize = 2 * MAX_FRAME_LEN;

/// Why a candidate frame was rejected. These are reported as stream items;
/// none of them stops the decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// The CRC in the frame does not match the header and payload.
    #[error("bad frame CRC: received {received:#06x}, computed {computed:#06x}")]
    BadCrc { received: u16, computed: u16 },
    /// The length field exceeds [`MAX_PAYLOAD_LEN`]; rejected before buffering.
    #[error("payload length {len} exceeds the maximum of {max}", max = MAX_PAYLOAD_LEN)]
    PayloadTooLong { len: usize },
    /// The version byte names a major no peer of ours can speak (0, or more
    /// than one beyond ours; spec 6): a false sync, rejected from the header.
    #[error("version byte {version} cannot start a frame: false sync")]
    BadVersion { version: Version },
    /// A well-formed frame (valid CRC) of another major version: the
    /// envelope (sync, version, type, sequence, length, CRC) is the same in
    /// every major (spec 6), so the sender is a genuine peer that speaks
    /// another protocol, not noise. A device answers NAK
    /// `UNSUPPORTED_VERSION` echoing `msg_type` and `seq`; a host reports an
    /// incompatible device. The whole frame is consumed.
    #[error(
        "protocol {version} frame (type {msg_type:#04x}, seq {seq}): unsupported major version"
    )]
    UnsupportedVersion {
        version: Version,
        msg_type: u8,
        seq: u16,
    },
    /// A CRC-valid frame of a minor version this crate knows, with bits set
    /// that the spec reserves (`field`: header flags, SAMPLE status, HEADING
    /// flags or STREAM_CONTROL streams). A genuine sender never sets them,
    /// so this is a corruption the CRC missed (or a false sync that matched
    /// it): rejected like a false sync, one byte at a time.
    #[error("message type {msg_type:#04x}, seq {seq}: reserved bits {bits:#06x} set in {field}")]
    ReservedBits {
        msg_type: u8,
        seq: u16,
        field: &'static str,
        bits: u16,
    },
    /// An incomplete candidate was followed by an idle gap (2.2): it was a
    /// false sync or a frame whose tail was lost. Its first byte is dropped
    /// and the `buffered` bytes behind it are searched again.
    #[error("incomplete frame of {buffered} buffered bytes abandoned after an idle gap")]
    IdleTimeout { buffered: usize },
    /// A CRC-valid frame of a known type whose payload is too short for it.
    #[error("message type {msg_type:#04x}: payload of {len} bytes, need at least {expected}")]
    PayloadTooShort {
        msg_type: u8,
        /// The frame's sequence number, for the NAK `MALFORMED_PAYLOAD`.
        seq: u16,
        len: usize,
        expected: usize,
    },
}

/// Running counters of what the decoder has seen; never reset implicitly.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecodeStats {
    frames_ok: u64,
    unknown_type: u64,
    bad_crc: u64,
    payload_too_long: u64,
    unsupported_version: u64,
    payload_too_short: u64,
    bytes_skipped: u64,
    bytes_in_frames: u64,
    idle_flushes: u64,
    reserved_bits: u64,
    bad_version: u64,
}

impl DecodeStats {
    /// Frames yielded as `Ok`, including `Message::Unknown` ones.
    pub fn frames_ok(&self) -> u64 {
        self.frames_ok
    }

    /// Of [`frames_ok`](Self::frames_ok), those with an unknown message type.
    pub fn unknown_type(&self) -> u64 {
        self.unknown_type
    }

    pub fn bad_crc(&self) -> u64 {
        self.bad_crc
    }

    pub fn payload_too_long(&self) -> u64 {
        self.payload_too_long
    }

    /// CRC-valid frames of another (recognised) major version
    /// ([`DecodeError::UnsupportedVersion`]): a genuine peer. Before
    /// protocol 1.1 this counted every candidate with a foreign version
    /// byte; noise now shows up as [`bad_version`](Self::bad_version) or
    /// [`bad_crc`](Self::bad_crc).
    pub fn unsupported_version(&self) -> u64 {
        self.unsupported_version
    }

    pub fn payload_too_short(&self) -> u64 {
        self.payload_too_short
    }

    /// Incomplete candidates abandoned after an idle gap
    /// ([`DecodeError::IdleTimeout`]).
    pub fn idle_flushes(&self) -> u64 {
        self.idle_flushes
    }

    /// Candidates rejected from the header for a version byte no peer can
    /// send ([`DecodeError::BadVersion`]): noise.
    pub fn bad_version(&self) -> u64 {
        self.bad_version
    }

    /// CRC-valid frames rejected for reserved bits
    /// ([`DecodeError::ReservedBits`]).
    pub fn reserved_bits(&self) -> u64 {
        self.reserved_bits
    }

    /// Sum of all rejected candidates (every `Err` item yielded).
    pub fn errors(&self) -> u64 {
        self.bad_crc
            + self.payload_too_long
            + self.unsupported_version
            + self.payload_too_short
            + self.idle_flushes
            + self.reserved_bits
            + self.bad_version
    }

    /// Bytes discarded without becoming part of a yielded frame: those
    /// skipped while hunting for sync, the first byte of each false
    /// candidate, and whole frames dropped for a too-short payload. Every
    /// byte fed is either in a yielded frame, counted here, or still
    /// buffered.
    pub fn bytes_skipped(&self) -> u64 {
        self.bytes_skipped
    }

    /// Bytes of the frames yielded as `Ok`, counted as they were on the wire
    /// (sync to CRC). A frame of a newer minor version may carry payload
    /// bytes this crate ignores, so this can exceed the sum of the yielded
    /// frames' re-encoded lengths: only this counter closes the balance
    /// `bytes_skipped + bytes_in_frames + buffered_len == bytes fed`.
    pub fn bytes_in_frames(&self) -> u64 {
        self.bytes_in_frames
    }
}

/// Incremental frame decoder. Feed bytes in any chunking with
/// [`push`](Self::push) + [`next_frame`](Self::next_frame), or with the
/// [`feed`](Self::feed) iterator that does both.
#[derive(Debug, Clone)]
pub struct Decoder {
    buf: Box<[u8]>,
    /// Unconsumed bytes are `buf[start..end]`; `buf[start]` is a candidate sync.
    start: usize,
    end: usize,
    stats: DecodeStats,
    idle_timeout: Duration,
    /// When bytes were last handed in through the timed API.
    last_rx: Option<Instant>,
    /// Set once an idle gap has passed: every incomplete candidate now
    /// buffered is stale and is abandoned by `next_frame`.
    flushing: bool,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Decoder {
    pub fn new() -> Self {
        Self::with_idle_timeout(DEFAULT_IDLE_TIMEOUT)
    }

    /// A decoder whose idle gap is `idle_timeout` instead of
    /// [`DEFAULT_IDLE_TIMEOUT`], for transports that batch bytes longer
    /// (never shorter than the sender's guaranteed inter-byte gap).
    pub fn with_idle_timeout(idle_timeout: Duration) -> Self {
        Self {
            buf: vec![0u8; BUF_CAP].into_boxed_slice(),
            start: 0,
            end: 0,
            stats: DecodeStats::default(),
            idle_timeout,
            last_rx: None,
            flushing: false,
        }
    }

    /// The idle gap this decoder applies.
    pub fn idle_timeout(&self) -> Duration {
        self.idle_timeout
    }

    /// Like [`feed`](Self::feed), for `input` received at `now`. If an
    /// idle gap has passed since the previous bytes, the incomplete
    /// candidates buffered before it are abandoned first (yielding
    /// [`DecodeError::IdleTimeout`] and whatever frames lay behind them),
    /// then `input` is decoded. Call it with the time the bytes were read;
    /// `now` must not go backwards.
    pub fn handle_bytes<'d, 'i>(&'d mut self, input: &'i [u8], now: Instant) -> Feed<'d, 'i> {
        self.handle_timeout(now);
        if !input.is_empty() {
            self.last_rx = Some(now);
        }
        self.feed(input)
    }

    /// When [`handle_timeout`](Self::handle_timeout) should be called:
    /// `idle_timeout` after the last bytes, while an incomplete candidate is
    /// buffered. `None` when nothing is waiting (or only the untimed API
    /// was used).
    #[must_use = "a deadline not slept to is an idle flush never done"]
    pub fn poll_timeout(&self) -> Option<Instant> {
        if self.flushing || self.buffered_len() == 0 {
            return None;
        }
        self.last_rx.map(|t| t + self.idle_timeout)
    }

    /// Tells the decoder that it is `now`. Once the idle gap has passed,
    /// every incomplete candidate is stale: the following
    /// [`next_frame`](Self::next_frame) calls drop each one's first byte,
    /// yield [`DecodeError::IdleTimeout`], and deliver any frame found
    /// behind it, until nothing is buffered.
    pub fn handle_timeout(&mut self, now: Instant) {
        if self.poll_timeout().is_some_and(|deadline| now >= deadline) {
            self.flushing = true;
        }
    }

    pub fn stats(&self) -> &DecodeStats {
        &self.stats
    }

    /// Bytes held that do not yet form a complete frame (at most
    /// `2 * MAX_FRAME_LEN`).
    pub fn buffered_len(&self) -> usize {
        self.end - self.start
    }

    /// Copies as much of `input` as fits into the internal buffer and
    /// returns how many bytes were taken. After [`next_frame`](Self::next_frame)
    /// has returned `None`, at least one byte is always accepted, so the
    /// usual loop is: push, drain `next_frame`, push the rest, ...
    pub fn push(&mut self, input: &[u8]) -> usize {
        if self.start > 0 && BUF_CAP - self.end < input.len() {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
        }
        let n = input.len().min(BUF_CAP - self.end);
        if let (Some(dst), Some(src)) = (self.buf.get_mut(self.end..self.end + n), input.get(..n)) {
            dst.copy_from_slice(src);
            self.end += n;
            n
        } else {
            0
        }
    }

    /// Iterator over every frame and error obtainable from the buffered
    /// bytes plus `input`. When it returns `None`, all of `input` has been
    /// consumed; if dropped early, [`Feed::remaining`] holds what was not.
    pub fn feed<'d, 'i>(&'d mut self, input: &'i [u8]) -> Feed<'d, 'i> {
        Feed {
            decoder: self,
            input,
        }
    }

    /// Decodes the next frame from buffered bytes. `None` means more input
    /// is needed; errors are items, and decoding continues after them.
    pub fn next_frame(&mut self) -> Option<Result<Frame, DecodeError>> {
        loop {
            let avail = self.buf.get(self.start..self.end).unwrap_or_default();
            match step(avail, &mut self.stats) {
                Step::NeedMore if self.flushing && !avail.is_empty() => {
                    let buffered = avail.len();
                    self.stats.idle_flushes += 1;
                    self.stats.bytes_skipped += 1;
                    self.consume(1);
                    return Some(Err(DecodeError::IdleTimeout { buffered }));
                }
                Step::NeedMore => {
                    self.flushing = false;
                    return None;
                }
                Step::Skip(n) => self.consume(n),
                Step::Yield { consumed, item } => {
                    self.consume(consumed);
                    return Some(item);
                }
            }
        }
    }

    fn consume(&mut self, n: usize) {
        self.start = (self.start + n).min(self.end);
        if self.start == self.end {
            self.start = 0;
            self.end = 0;
        }
    }
}

/// Outcome of examining the bytes at the front of the stream.
enum Step {
    /// The front is a (possibly partial) candidate that needs more bytes.
    NeedMore,
    /// Drop this many bytes of garbage before the next candidate sync.
    Skip(usize),
    /// Consume this many bytes and report the item.
    Yield {
        consumed: usize,
        item: Result<Frame, DecodeError>,
    },
}

/// The whole receive state machine, as a pure function of the bytes at the
/// front of the stream. Both the buffered path and the zero-copy path of
/// [`Feed`] use it, so they cannot disagree.
fn step(avail: &[u8], stats: &mut DecodeStats) -> Step {
    if avail.is_empty() {
        return Step::NeedMore;
    }
    // A lone first sync byte at the very end counts as a candidate: its
    // partner may arrive in the next chunk.
    let sync_at = avail
        .iter()
        .enumerate()
        .position(|(i, b)| *b == SYNC[0] && avail.get(i + 1).is_none_or(|next| *next == SYNC[1]))
        .unwrap_or(avail.len());
    if sync_at > 0 {
        stats.bytes_skipped += sync_at as u64;
        return Step::Skip(sync_at);
    }
    let Some(raw) = RawHeader::read(avail) else {
        return Step::NeedMore;
    };
    if let Some(rejected) = reject_raw_header(&raw, stats) {
        return rejected;
    }
    let total = raw.frame_len();
    let Some(frame) = avail.get(..total) else {
        return Step::NeedMore;
    };
    if let Err((received, computed)) = check_crc(frame) {
        stats.bad_crc += 1;
        return false_sync(stats, DecodeError::BadCrc { received, computed });
    }
    decode_genuine(&raw, frame, stats)
}

/// A false sync: drop just its first byte so the search resumes inside it.
fn false_sync(stats: &mut DecodeStats, error: DecodeError) -> Step {
    stats.bytes_skipped += 1;
    Step::Yield {
        consumed: 1,
        item: Err(error),
    }
}

/// A genuine but unusable frame (another major, or a payload too short): the
/// CRC proved where it ends, so all of its `total` bytes are consumed.
fn drop_frame(stats: &mut DecodeStats, total: usize, error: DecodeError) -> Step {
    stats.bytes_skipped += total as u64;
    Step::Yield {
        consumed: total,
        item: Err(error),
    }
}

/// What the header alone proves false before the frame is complete: a
/// version byte no release uses, or a length over the limit.
fn reject_raw_header(raw: &RawHeader, stats: &mut DecodeStats) -> Option<Step> {
    if !raw.version.is_recognised() {
        stats.bad_version += 1;
        let version = raw.version;
        return Some(false_sync(stats, DecodeError::BadVersion { version }));
    }
    if raw.payload_len > MAX_PAYLOAD_LEN {
        stats.payload_too_long += 1;
        let len = raw.payload_len;
        return Some(false_sync(stats, DecodeError::PayloadTooLong { len }));
    }
    None
}

/// Decodes `frame`, whose CRC holds: its version and header flags, then
/// its payload.
fn decode_genuine(raw: &RawHeader, frame: &[u8], stats: &mut DecodeStats) -> Step {
    let total = frame.len();
    let header = raw.header();
    let (msg_type, seq) = (header.msg_type, header.seq);
    if !header.version.is_supported() {
        stats.unsupported_version += 1;
        let version = header.version;
        return drop_frame(
            stats,
            total,
            DecodeError::UnsupportedVersion {
                version,
                msg_type,
                seq,
            },
        );
    }
    let known_minor = header.version.minor() <= Version::CURRENT.minor();
    let reserved_flags = header.flags & !header.version.defined_header_flags();
    if known_minor && reserved_flags != 0 {
        stats.reserved_bits += 1;
        let bits = u16::from(reserved_flags);
        let field = "header flags";
        return false_sync(
            stats,
            DecodeError::ReservedBits {
                msg_type,
                seq,
                field,
                bits,
            },
        );
    }
    match Message::from_payload(header.version, msg_type, payload_of(frame)) {
        Ok(message) => {
            stats.frames_ok += 1;
            stats.bytes_in_frames += total as u64;
            if matches!(message, Message::Unknown { .. }) {
                stats.unknown_type += 1;
            }
            Step::Yield {
                consumed: total,
                item: Ok(Frame { header, message }),
            }
        }
        Err(PayloadError::TooShort { len, expected }) => {
            stats.payload_too_short += 1;
            drop_frame(
                stats,
                total,
                DecodeError::PayloadTooShort {
                    msg_type,
                    seq,
                    len,
                    expected,
                },
            )
        }
        // A corruption the CRC missed may also have hit the length field, so
        // the frame's end is not proven: resume inside it, like a false sync.
        Err(PayloadError::ReservedBits { field, bits }) => {
            stats.reserved_bits += 1;
            false_sync(
                stats,
                DecodeError::ReservedBits {
                    msg_type,
                    seq,
                    field,
                    bits,
                },
            )
        }
    }
}

/// Iterator returned by [`Decoder::feed`].
#[derive(Debug)]
pub struct Feed<'d, 'i> {
    decoder: &'d mut Decoder,
    input: &'i [u8],
}

impl<'i> Feed<'_, 'i> {
    /// Input not yet moved into the decoder.
    pub fn remaining(&self) -> &'i [u8] {
        self.input
    }
}

impl Iterator for Feed<'_, '_> {
    type Item = Result<Frame, DecodeError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(item) = self.decoder.next_frame() {
                return Some(item);
            }
            if self.input.is_empty() {
                return None;
            }
            // Zero-copy path: with nothing buffered, whole frames are decoded
            // straight from the input and only a partial tail is copied.
            if self.decoder.buffered_len() == 0 {
                match step(self.input, &mut self.decoder.stats) {
                    Step::NeedMore => {}
                    Step::Skip(n) => {
                        self.input = self.input.get(n..).unwrap_or_default();
                        continue;
                    }
                    Step::Yield { consumed, item } => {
                        self.input = self.input.get(consumed..).unwrap_or_default();
                        return Some(item);
                    }
                }
            }
            let taken = self.decoder.push(self.input);
            self.input = self.input.get(taken..).unwrap_or_default();
        }
    }
}
