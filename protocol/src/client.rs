//! A sans-IO host client: request/reply matching, retries, timeouts and the
//! whole parameter write-back as an explicit state machine.
//!
//! Shaped like quinn-proto's `Connection`: the driver (a tokio task, a test,
//! a simulator) moves bytes and time in and out, and the client never does
//! I/O or reads a clock:
//!
//! * [`Client::send`] / [`Client::write_back`] start work and return a
//!   [`RequestId`];
//! * [`Client::handle_bytes`] takes received bytes with the time they came;
//! * [`Client::poll_transmit`] yields bytes to write, [`Client::poll_event`]
//!   what happened, [`Client::poll_timeout`] when to call
//!   [`Client::handle_timeout`].
//!
//! A session starts at the sequence number the caller passes to
//! [`Client::new`], drawn at random per session (`docs/protocol.md` 3), so a
//! reply replayed from an earlier session names no request of this one. Every
//! command gets the same tries ([`ClientConfig::attempts`], the handshake's).
//! What the link delivers besides the answers (replies naming other requests
//! or another session, unmatched replies, rejected frames, unanswered tries)
//! is counted ([`LinkFaults`]) and given with each failure, so that the host
//! can name the cause it saw (`docs/protocol.md` 3.2).
//!
//! One command is outstanding at a time, as the protocol expects. ACK and NAK
//! echo the command's type and sequence and are matched exactly (against
//! every sequence number the command was sent with, since a late reply to
//! an earlier attempt of an idempotent command is as good as the last one).
//! A 1.2 module names the request in every reply (header flag `REPLY`, the
//! header's sequence is the request's, `docs/protocol.md` 3.1): such a reply
//! is matched by that sequence too, and a reply from it that names no request
//! of the command in flight is discarded. A 1.0 or 1.1 module's DEVICE_INFO,
//! PARAM_VALUE (by id and bank) and COMMIT_DONE carry no sequence and are
//! matched by kind; since a link that buffers and replays (a radio, a
//! USB-serial bridge) can then pass an old answer for a new one, the
//! write-back treats every answer from such a module that contradicts what it
//! already knows as doubt and reads again, up to a bound, before it claims
//! anything (below).
//!
//! # Write-back: truth after doubt
//!
//! [`Client::write_back`] reads the committed image (the baseline), then
//! discards, stages every parameter, reads each staged value back, commits
//! with the image CRC-32C and reads the committed bank back. Its final
//! [`Event::WriteBack`] says exactly what is known ([`WriteOutcome`]):
//!
//! * after a clean run, the committed bank as read back;
//! * after any unanswered, refused or ambiguous step (a lost COMMIT_DONE,
//!   BUSY during a slow flash write, a lost read-back) it first sends
//!   PARAM_DISCARD until it is acknowledged (an ACK means no write is in
//!   progress and no commit sent earlier can still change the committed
//!   image, `docs/protocol.md` 5.5), then reads the committed bank, and
//!   concludes from what it read: the new image, the baseline, or neither;
//! * if the module stops answering, [`WriteOutcome::Unknown`]. It never
//!   reports the previous calibration without having read it.
//!
//! A reading of the committed bank is believed only when nothing contradicts
//! it (`docs/protocol.md` 5.5.1): every reading that is neither image is read
//! again and reported only when a second reading agrees; a reading of the
//! previous image after COMMIT_DONE OK named the new CRC likewise. From a 1.0
//! or 1.1 module (replies matched by kind) a reading is believed only after a
//! command answered by sequence (PARAM_DISCARD's ACK) proves every earlier
//! reply has arrived, and none of those late replies disagreed with a value
//! the reading took; the previous image then needs two agreeing readings. A
//! contradiction is never resolved into a verification: once such a module's
//! readings after the commit disagree (with each other, with a late answer, or
//! with COMMIT_DONE OK), only an uncontradicted reading of the new image ends
//! the write as verified; otherwise, after [`MAX_READ_PASSES`] readings, the
//! outcome is [`UnknownReason::Contradicted`] with the readings listed
//! (`docs/protocol.md` 5.5.1 rule 3(d)).

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use crate::code::ErrorCode;
use crate::decoder::{DecodeError, DecodeStats, Decoder, DEFAULT_IDLE_TIMEOUT};
use crate::frame::{encode, Frame};
use crate::message::{Message, ParamBank, ParamCommit, ParamGet, ParamSet};
use crate::params::{crc32c, ParamId, ParamImage, PARAM_COUNT, PARAM_IMAGE_LEN};
use crate::params_v2::{ParamImageV2, PARAM_COUNT_V2, PARAM_IMAGE_LEN_V2};
use crate::version::Version;

/// Timing and retry policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClientConfig {
    /// How long to wait for a reply before resending.
    pub reply_timeout: Duration,
    /// Transmissions per command before it counts as unanswered: every
    /// command outside a write-back (the handshake, STATUS_REQUEST,
    /// STREAM_CONTROL, a single PARAM_GET, ...), `docs/protocol.md` 3.
    pub attempts: u32,
    /// Transmissions per command of a write-back. More patient than
    /// `attempts`: every command of it is idempotent, a write-back is some
    /// 110 exchanges long, and giving up half-way on a noisy link (or on the
    /// way to the truth after a doubt) wastes the work or leaves the user
    /// with "unknown". At a frame loss of 15 % each way, 10 attempts keep a
    /// whole write-back going through with a probability above 99 %. The
    /// doubt path (discard, read the committed bank) gets twice as many.
    pub write_back_attempts: u32,
    /// After NAK `BUSY`, wait this long and resend (not counted as an attempt).
    pub busy_retry: Duration,
    /// Give up on a command that keeps answering `BUSY` for this long.
    pub busy_limit: Duration,
    /// The receive decoder's idle gap (`docs/protocol.md` 2.2).
    pub idle_timeout: Duration,
}

impl Default for ClientConfig {
    /// 500 ms × 10 for every command, as for each step of a write-back (at
    /// 10⁻² byte errors both ways 3 tries lost a request in a few runs in a
    /// hundred, issue 31); BUSY is retried every 200 ms for up to 10 s, which
    /// covers any flash write a module may take.
    fn default() -> Self {
        Self {
            reply_timeout: Duration::from_millis(500),
            attempts: 10,
            write_back_attempts: 10,
            busy_retry: Duration::from_millis(200),
            busy_limit: Duration::from_secs(10),
            idle_timeout: DEFAULT_IDLE_TIMEOUT,
        }
    }
}

/// Names one piece of work started with [`Client::send`] or
/// [`Client::write_back`]; its final event carries the same id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RequestId(pub u64);

/// Why a single command did not succeed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RequestError {
    /// The module refused it.
    #[error("the module refused it: {code:?}")]
    Nak { code: ErrorCode },
    /// No reply after every attempt; `heard` is what arrived meanwhile (the
    /// cause the host saw: nothing at all, damaged frames, or replies that
    /// named other requests or another session).
    #[error("no reply after {attempts} attempts ({heard})")]
    NoReply { attempts: u32, heard: LinkFaults },
    /// The peer answered in another major version: it is incompatible
    /// (typically NAK `UNSUPPORTED_VERSION` from a newer module).
    #[error("the module speaks protocol {version}, an incompatible major version")]
    ForeignVersion { version: Version },
}

/// What the link delivered while the client waited, as counts: the cause of
/// a lost exchange as the host saw it (`docs/protocol.md` 3.2). Over a whole
/// session from [`Client::link_faults`]; over one exchange in
/// [`RequestError::NoReply`]; over a write-back in [`Event::WriteBack`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkFaults {
    /// CRC-valid frames received (streams and replies alike).
    pub frames: u32,
    /// Receive errors: bad CRC, false syncs, reserved bits, idle flushes.
    pub rejected: u32,
    /// Transmissions that got no answer in time.
    pub unanswered: u32,
    /// Replies naming a request this session sent, but not the one in flight
    /// (late, duplicated), or whose header and payload named different
    /// requests.
    pub other_request: u32,
    /// Replies naming a sequence number this session never sent: replayed
    /// from an earlier session (a buffering link) or another host's.
    pub other_session: u32,
    /// Replies without a name (1.0, 1.1) that answered nothing in flight.
    pub unmatched: u32,
}

impl LinkFaults {
    /// Replies that named no request in flight: a link fault when a 1.2
    /// module is behind it (it names every reply).
    pub fn misdirected(&self) -> u32 {
        self.other_request.saturating_add(self.other_session)
    }

    /// Whether anything but clean frames arrived.
    pub fn any(&self) -> bool {
        self.rejected > 0 || self.unanswered > 0 || self.misdirected() > 0 || self.unmatched > 0
    }

    fn since(&self, start: &LinkFaults) -> LinkFaults {
        LinkFaults {
            frames: self.frames.wrapping_sub(start.frames),
            rejected: self.rejected.wrapping_sub(start.rejected),
            unanswered: self.unanswered.wrapping_sub(start.unanswered),
            other_request: self.other_request.wrapping_sub(start.other_request),
            other_session: self.other_session.wrapping_sub(start.other_session),
            unmatched: self.unmatched.wrapping_sub(start.unmatched),
        }
    }
}

impl std::fmt::Display for LinkFaults {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} frames received, {} rejected, {} attempts unanswered, {} replies to other requests, \
             {} replies of another session, {} unmatched replies",
            self.frames,
            self.rejected,
            self.unanswered,
            self.other_request,
            self.other_session,
            self.unmatched
        )
    }
}

/// The final word of a write-back on the module's committed image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WriteOutcome {
    /// The committed bank, read back, is the new image.
    NewInForce { crc: u32, calibration_id: u32 },
    /// The committed bank, read back, is the image read before the write.
    PreviousInForce {
        crc: u32,
        calibration_id: u32,
        /// What went wrong with the write.
        why: WriteFailure,
    },
    /// What the module holds is not known.
    Unknown { reason: UnknownReason },
}

/// The step of a write-back that failed, when the previous image stayed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WriteFailure {
    /// A command before the commit was refused or unanswered.
    Staging { id: u16, error: RequestError },
    /// A staged value read back differs from what was written.
    ReadBackMismatch { id: u16, want: u32, got: u32 },
    /// The commit was refused, failed in storage, or went unanswered.
    Commit { error: RequestError },
    /// COMMIT_DONE reported a status other than OK.
    CommitStatus { status: ErrorCode },
    /// The discard before staging failed.
    Discard { error: RequestError },
    /// COMMIT_DONE reported status OK but another image's CRC.
    CommitOtherCrc { stored_crc: u32 },
    /// COMMIT_DONE OK reported the new image (`reported_crc`), but the
    /// committed bank, read twice from a module that names its replies,
    /// holds the previous one: the module did not keep the write.
    NotKept { reported_crc: u32 },
    /// No COMMIT_DONE confirmed the new image (none came, or the exchange
    /// after it failed before one did).
    Unconfirmed,
}

/// Why [`WriteOutcome::Unknown`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UnknownReason {
    /// A step needed to read the committed image failed: `error` says how
    /// (no reply, with what arrived meanwhile; or a refusal).
    NoAnswer { step: Step, error: RequestError },
    /// Every reading of the baseline before the write (`passes` of them) was
    /// contradicted by a late answer: nothing was written.
    Unsettled { passes: u32 },
    /// The readings after the commit (listed) contradicted each other, a late
    /// answer, or the module's COMMIT_DONE (`commit_reported`: the CRC its
    /// COMMIT_DONE OK named), and none read the new image uncontradicted
    /// (`docs/protocol.md` 5.5.1). The module answered, but its answers
    /// disagree: what it holds is not known.
    Contradicted {
        commit_reported: Option<u32>,
        readings: Readings,
    },
    /// The committed bank holds an image that is neither the new one nor the
    /// one read before the write (another host wrote it, or the baseline
    /// could not be read).
    Neither { crc: u32, calibration_id: u32 },
}

/// One reading of the committed bank after the commit, for reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reading {
    /// CRC-32C of the image read.
    pub crc: u32,
    /// Its `calibration_id`.
    pub calibration_id: u32,
    /// Why it could not be believed on its own, if it could not.
    pub doubt: Option<ReadingDoubt>,
}

/// Why a [`Reading`] was not believed on its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReadingDoubt {
    /// A late answer for one of its slots disagreed with the value taken.
    LateAnswer,
    /// The PARAM_DISCARD that proves every reply has arrived (1.0, 1.1) went
    /// unanswered.
    Unsettled,
}

/// The readings a write-back made after its commit, in order (at most
/// [`MAX_READ_PASSES`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Readings {
    list: [Option<Reading>; MAX_READ_PASSES as usize],
}

impl Readings {
    /// The readings, oldest first.
    pub fn iter(&self) -> impl Iterator<Item = &Reading> {
        self.list.iter().flatten()
    }

    /// How many.
    pub fn len(&self) -> usize {
        self.iter().count()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn last(&self) -> Option<&Reading> {
        self.iter().last()
    }

    fn push(&mut self, reading: Reading) {
        if let Some(slot) = self.list.iter_mut().find(|r| r.is_none()) {
            *slot = Some(reading);
        }
    }
}

/// The first [`MAX_READ_PASSES`] readings of an iterator (more are dropped).
impl FromIterator<Reading> for Readings {
    fn from_iter<I: IntoIterator<Item = Reading>>(iter: I) -> Self {
        let mut readings = Readings::default();
        for r in iter.into_iter().take(MAX_READ_PASSES as usize) {
            readings.push(r);
        }
        readings
    }
}

/// A step of the write-back, for reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Reading the committed bank before writing.
    Baseline { id: u16 },
    /// PARAM_DISCARD after a doubt (the module never confirmed it was idle).
    Discard,
    /// Reading the committed bank to conclude.
    ReadCommitted { id: u16 },
}

/// What the client reports.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// The reply to a [`Client::send`].
    Reply { id: RequestId, message: Message },
    /// A [`Client::send`] that did not succeed.
    Failed { id: RequestId, error: RequestError },
    /// The end of a [`Client::write_back`], with what the link delivered
    /// during it (replies naming no request of this session among them).
    WriteBack {
        id: RequestId,
        outcome: WriteOutcome,
        link: LinkFaults,
    },
    /// The committed bank of a schema-1 device, read by
    /// [`Client::read_committed`] (a failure comes as [`Event::Failed`]);
    /// `crc` is the 104-byte image's.
    Committed {
        id: RequestId,
        image: ParamImage,
        crc: u32,
        calibration_id: u32,
    },
    /// A frame that answers nothing outstanding: SAMPLE, HEADING, STATUS,
    /// or a late reply.
    Frame(Frame),
    /// The committed bank of a schema-2 device, read by [`Client::read_committed_v2`]: all 39 slots and the
    /// CRC of the 156-byte image (what its COMMIT_DONE reports).
    CommittedV2 {
        id: RequestId,
        image: ParamImageV2,
        crc: u32,
        calibration_id: u32,
    },
    /// A CRC-valid frame of another major: the peer speaks an incompatible
    /// protocol (`docs/protocol.md` 6).
    ForeignVersion { version: Version },
}

/// One command in flight.
#[derive(Debug, Clone)]
struct Exchange {
    message: Message,
    /// Every sequence number it was sent with.
    seqs: Vec<u16>,
    sent: u32,
    max_attempts: u32,
    deadline: Instant,
    busy_since: Option<Instant>,
    /// Waiting out a BUSY: the deadline is the resend, not a lost reply.
    busy_wait: bool,
    /// The link's counts when the exchange started.
    faults_at_start: LinkFaults,
}

enum Outcome {
    /// The reply, and whether it named the request (a 1.2 reply).
    Reply(Message, bool),
    Failed(RequestError),
}

/// Readings of the committed bank a write-back makes, before and after the
/// commit each, before it gives up on a link whose answers keep
/// contradicting each other.
pub const MAX_READ_PASSES: u32 = 4;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Baseline(u16),
    Discard,
    Stage(u16),
    VerifyStaged(u16),
    Commit,
    ReadBack(u16),
    /// After a reading matched by kind (1.0, 1.1): PARAM_DISCARD, whose ACK
    /// (matched by sequence) proves every earlier reply has arrived, so a late
    /// genuine reply can contradict the reading before it is believed.
    Settle,
    DoubtDiscard,
    DoubtRead(u16),
}

#[derive(Debug, Clone)]
struct WriteBack {
    /// The new image's slots in id order: 26 (schema 1) or 39 (schema 2).
    slots: Vec<u32>,
    new_crc: u32,
    baseline: Option<Vec<u32>>,
    read: Vec<u32>,
    phase: Phase,
    failure: Option<WriteFailure>,
    /// The committed-bank values this reading took, by id: a later answer
    /// for the same id that differs contradicts the reading (1.0, 1.1).
    seen: Vec<Option<u32>>,
    /// A late answer contradicted this reading.
    contradicted: bool,
    /// Every reply of this reading named its request (1.2).
    pass_named: bool,
    /// COMMIT_DONE OK named the new image's CRC.
    commit_confirmed: bool,
    /// The CRC of the last uncontradicted reading after the commit.
    last_pass: Option<u32>,
    /// The readings after the commit.
    readings: Readings,
    /// From a module that cannot name its replies (1.0, 1.1), the readings
    /// after the commit disagreed with each other, with a late answer or
    /// with COMMIT_DONE OK: only an uncontradicted reading of the new image
    /// can end it now, else "unknown" (`docs/protocol.md` 5.5.1 rule 3(d)).
    disputed: bool,
    /// The client's link counts when the write-back started.
    faults_at_start: Option<LinkFaults>,
    /// Readings of the baseline, and readings after the commit, so far.
    baseline_passes: u32,
    passes: u32,
}

#[derive(Debug, Clone)]
enum Job {
    Single(Message),
    WriteBack(Box<WriteBack>),
    /// Reading the committed bank: the slots read so far, the next id.
    ReadCommitted(Box<[u32; PARAM_COUNT]>, u16),
    /// Reading a schema-2 device's committed bank (39 slots).
    ReadCommittedV2(Vec<u32>, u16),
}

/// The sans-IO host client. See the module documentation.
#[derive(Debug)]
pub struct Client {
    config: ClientConfig,
    /// The protocol version the module's DEVICE_INFO reported.
    peer_version: Option<Version>,
    /// The module names the request in its replies (1.2): learnt from its
    /// DEVICE_INFO or from any reply that does.
    peer_names_requests: bool,
    decoder: Decoder,
    /// The sequence number of the last frame sent.
    seq: u16,
    /// The sequence number of this session's first frame (`docs/protocol.md` 3).
    first_seq: u16,
    /// Frames sent in this session (saturating: past 65536 every sequence
    /// number is this session's).
    sent: u32,
    faults: LinkFaults,
    next_id: u64,
    queue: VecDeque<(RequestId, Job)>,
    active: Option<(RequestId, Job, Exchange)>,
    transmits: VecDeque<Vec<u8>>,
    events: VecDeque<Event>,
}

impl Client {
    /// A client for one session whose first frame goes with sequence number
    /// `first_seq`. Draw it at random for every session, from a source no
    /// earlier session can predict (the host uses the OS RNG): then no reply
    /// of an earlier session names a request of this one, except by a chance
    /// of about (frames of both sessions) / 65536 (`docs/protocol.md` 3).
    pub fn new(config: ClientConfig, first_seq: u16) -> Self {
        Self {
            config,
            peer_version: None,
            peer_names_requests: false,
            decoder: Decoder::with_idle_timeout(config.idle_timeout),
            seq: first_seq.wrapping_sub(1),
            first_seq,
            sent: 0,
            faults: LinkFaults::default(),
            next_id: 0,
            queue: VecDeque::new(),
            active: None,
            transmits: VecDeque::new(),
            events: VecDeque::new(),
        }
    }

    /// Counters of the receive side.
    pub fn decoder_stats(&self) -> &DecodeStats {
        self.decoder.stats()
    }

    /// The protocol version the module reported in its last DEVICE_INFO.
    pub fn peer_version(&self) -> Option<Version> {
        self.peer_version
    }

    /// Whether the module names the request in its replies (protocol 1.2):
    /// then a reply that names no request in flight is discarded, and
    /// readings need no confirmation.
    pub fn peer_names_requests(&self) -> bool {
        self.peer_names_requests
    }

    /// The sequence number of this session's first frame.
    pub fn first_seq(&self) -> u16 {
        self.first_seq
    }

    /// What the link delivered over the whole session so far.
    pub fn link_faults(&self) -> LinkFaults {
        self.faults
    }

    /// Whether this session sent a frame with sequence number `seq`.
    fn sent_in_session(&self, seq: u16) -> bool {
        u32::from(seq.wrapping_sub(self.first_seq)) < self.sent
    }

    /// Whether nothing is queued or in flight.
    pub fn is_idle(&self) -> bool {
        self.active.is_none() && self.queue.is_empty()
    }

    fn new_id(&mut self) -> RequestId {
        self.next_id += 1;
        RequestId(self.next_id)
    }

    /// Queues one command; its reply (or failure) comes as
    /// [`Event::Reply`] / [`Event::Failed`].
    pub fn send(&mut self, request: Message, now: Instant) -> RequestId {
        let id = self.new_id();
        self.queue.push_back((id, Job::Single(request)));
        self.pump(now);
        id
    }

    /// Queues a complete, verified write of `image`; it ends with
    /// [`Event::WriteBack`].
    pub fn write_back(&mut self, image: ParamImage, now: Instant) -> RequestId {
        let slots = (0..PARAM_COUNT as u16)
            .map(|i| image.get_bits(ParamId(i)).unwrap_or(0))
            .collect();
        self.queue_write_back(slots, image.crc32c(), now)
    }

    /// [`write_back`](Self::write_back) of a schema-v2 image to a schema-2 device (`docs/protocol.md` 5.6):
    /// the same procedure over all 39 slots, with the CRC of the 156-byte image.
    pub fn write_back_v2(&mut self, image: &ParamImageV2, now: Instant) -> RequestId {
        let slots = (0..PARAM_COUNT_V2 as u16)
            .map(|i| image.get_bits(ParamId(i)).unwrap_or(0))
            .collect();
        self.queue_write_back(slots, image.crc32c(), now)
    }

    fn queue_write_back(&mut self, slots: Vec<u32>, new_crc: u32, now: Instant) -> RequestId {
        let id = self.new_id();
        let wb = WriteBack {
            read: vec![0; slots.len()],
            seen: vec![None; slots.len()],
            slots,
            new_crc,
            baseline: None,
            phase: Phase::Baseline(0),
            failure: None,
            contradicted: false,
            pass_named: true,
            commit_confirmed: false,
            last_pass: None,
            readings: Readings::default(),
            disputed: false,
            faults_at_start: None,
            baseline_passes: 0,
            passes: 0,
        };
        self.queue.push_back((id, Job::WriteBack(Box::new(wb))));
        self.pump(now);
        id
    }

    /// Reads the 26 slots of a **schema-1** device's committed bank: what the
    /// module holds, with the CRC of its 104-byte image (what its COMMIT_DONE
    /// reports). Ends with [`Event::Committed`]. A host reads all
    /// `param_count` slots (`docs/protocol.md` 5.5): for a schema-2 device use
    /// [`read_committed_v2`](Self::read_committed_v2), since ids 0–25 alone
    /// have neither the image's CRC nor the temperature slots in force.
    pub fn read_committed(&mut self, now: Instant) -> RequestId {
        let id = self.new_id();
        self.queue
            .push_back((id, Job::ReadCommitted(Box::new([0; PARAM_COUNT]), 0)));
        self.pump(now);
        id
    }

    /// Reads the 39 slots of a schema-2 device's committed bank, with the CRC of the 156-byte image
    /// (`docs/protocol.md` 5.6). Ends with [`Event::CommittedV2`].
    pub fn read_committed_v2(&mut self, now: Instant) -> RequestId {
        let id = self.new_id();
        self.queue
            .push_back((id, Job::ReadCommittedV2(vec![0; PARAM_COUNT_V2], 0)));
        self.pump(now);
        id
    }

    /// Bytes to write to the transport, in order.
    #[must_use = "a transmit not sent is a request lost"]
    pub fn poll_transmit(&mut self) -> Option<Vec<u8>> {
        self.transmits.pop_front()
    }

    /// The next event.
    #[must_use = "an event not taken is a reply or a stream frame lost"]
    pub fn poll_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    /// When [`handle_timeout`](Self::handle_timeout) is due: a reply
    /// deadline, a BUSY retry, or the decoder's idle flush.
    #[must_use = "a deadline not slept to is a timeout never handled"]
    pub fn poll_timeout(&self) -> Option<Instant> {
        let exchange = self.active.as_ref().map(|(_, _, x)| x.deadline);
        match (exchange, self.decoder.poll_timeout()) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// Bytes received at `now`.
    pub fn handle_bytes(&mut self, bytes: &[u8], now: Instant) {
        let items: Vec<_> = self.decoder.handle_bytes(bytes, now).collect();
        for item in items {
            self.handle_item(item, now);
        }
    }

    /// It is `now`: flush the decoder after an idle gap, resend or give up
    /// on an unanswered command.
    pub fn handle_timeout(&mut self, now: Instant) {
        self.decoder.handle_timeout(now);
        while let Some(item) = self.decoder.next_frame() {
            self.handle_item(item, now);
        }
        let due = self
            .active
            .as_ref()
            .is_some_and(|(_, _, x)| now >= x.deadline);
        if !due {
            return;
        }
        let Some((id, job, mut x)) = self.active.take() else {
            return;
        };
        if !x.busy_wait {
            self.faults.unanswered = self.faults.unanswered.saturating_add(1);
        }
        if x.sent < x.max_attempts {
            self.transmit(&mut x, now);
            self.active = Some((id, job, x));
        } else {
            let attempts = x.sent;
            let heard = self.faults.since(&x.faults_at_start);
            self.finish_exchange(
                id,
                job,
                Outcome::Failed(RequestError::NoReply { attempts, heard }),
                now,
            );
        }
    }

    fn handle_item(&mut self, item: Result<Frame, DecodeError>, now: Instant) {
        match item {
            Ok(frame) => self.handle_frame(frame, now),
            Err(DecodeError::UnsupportedVersion { version, .. }) => {
                self.events.push_back(Event::ForeignVersion { version });
                // A single command gets its answer now rather than a timeout;
                // a write-back's steps go on (they are about the image).
                if matches!(self.active, Some((_, Job::Single(_), _))) {
                    if let Some((id, job, _)) = self.active.take() {
                        let error = RequestError::ForeignVersion { version };
                        self.finish_exchange(id, job, Outcome::Failed(error), now);
                    }
                }
            }
            Err(_) => self.faults.rejected = self.faults.rejected.saturating_add(1),
        }
    }

    /// Counts a reply that answered nothing in flight: by the request it
    /// names (one of this session's, or a sequence number it never sent), or
    /// as unmatched when it names none.
    fn count_stray(&mut self, frame: &Frame) {
        let ours = self.sent_in_session(frame.header.seq);
        let f = &mut self.faults;
        if frame.header.is_reply() {
            if ours {
                f.other_request = f.other_request.saturating_add(1);
            } else {
                f.other_session = f.other_session.saturating_add(1);
            }
        } else if is_reply_kind(&frame.message) {
            f.unmatched = f.unmatched.saturating_add(1);
        }
    }

    fn handle_frame(&mut self, frame: Frame, now: Instant) {
        self.faults.frames = self.faults.frames.saturating_add(1);
        // The flag is defined only in 1.2 frames, and the CRC vouches for it:
        // the module is known to name its replies from now until a
        // DEVICE_INFO says otherwise (`docs/protocol.md` 3.1).
        if frame.header.is_reply() {
            self.peer_names_requests = true;
        }
        let Some((id, mut job, mut x)) = self.active.take() else {
            self.count_stray(&frame);
            self.events.push_back(Event::Frame(frame));
            return;
        };
        match classify(&x, &frame, self.peer_names_requests) {
            Match::No => {
                self.count_stray(&frame);
                if let (Job::WriteBack(wb), Message::ParamValue(v)) = (&mut job, &frame.message) {
                    if !frame.header.is_reply() {
                        wb.observe_unmatched(v.id.0, v.bank, v.value_bits);
                    }
                }
                self.active = Some((id, job, x));
                self.events.push_back(Event::Frame(frame));
            }
            Match::Busy => {
                let since = *x.busy_since.get_or_insert(now);
                if now.saturating_duration_since(since) >= self.config.busy_limit {
                    let code = ErrorCode::Busy;
                    self.finish_exchange(id, job, Outcome::Failed(RequestError::Nak { code }), now);
                } else {
                    // Resend after the retry delay; BUSY is an answer, so the
                    // attempts start afresh.
                    x.sent = 0;
                    x.busy_wait = true;
                    x.deadline = now + self.config.busy_retry;
                    self.active = Some((id, job, x));
                }
            }
            Match::Nak(code) => {
                self.finish_exchange(id, job, Outcome::Failed(RequestError::Nak { code }), now);
            }
            Match::Reply => {
                if let Message::DeviceInfo(info) = &frame.message {
                    self.peer_version = Some(info.protocol_version);
                    self.peer_names_requests = info.protocol_version.names_requests();
                }
                let named = frame.header.is_reply();
                self.finish_exchange(id, job, Outcome::Reply(frame.message, named), now);
            }
        }
    }

    /// Starts the next queued job if nothing is in flight.
    fn pump(&mut self, now: Instant) {
        while self.active.is_none() {
            let Some((id, job)) = self.queue.pop_front() else {
                return;
            };
            let mut job = job;
            let (message, attempts) = match &mut job {
                // Every command gets the same tries (the handshake's, issue
                // 31): each is idempotent, and on a noisy link a lost stream
                // start is as fatal as a lost handshake.
                Job::Single(m) => (m.clone(), self.config.attempts),
                Job::WriteBack(wb) => {
                    wb.faults_at_start.get_or_insert(self.faults);
                    (wb.command(), wb.attempts(&self.config))
                }
                Job::ReadCommitted(_, next) | Job::ReadCommittedV2(_, next) => {
                    (read_committed(*next), self.config.attempts)
                }
            };
            self.start_exchange(id, job, message, attempts, now);
        }
    }

    fn start_exchange(
        &mut self,
        id: RequestId,
        job: Job,
        message: Message,
        max_attempts: u32,
        now: Instant,
    ) {
        let mut x = Exchange {
            message,
            seqs: Vec::new(),
            sent: 0,
            max_attempts,
            deadline: now,
            busy_since: None,
            busy_wait: false,
            faults_at_start: self.faults,
        };
        self.transmit(&mut x, now);
        self.active = Some((id, job, x));
    }

    fn transmit(&mut self, x: &mut Exchange, now: Instant) {
        // The first frame goes with `first_seq` (`seq` starts one below it).
        self.seq = self.seq.wrapping_add(1);
        self.sent = self.sent.saturating_add(1);
        x.busy_wait = false;
        // Every message this client sends has a fixed, small payload.
        if let Ok(bytes) = encode(&x.message, self.seq) {
            self.transmits.push_back(bytes);
        }
        x.seqs.push(self.seq);
        x.sent += 1;
        x.deadline = now + self.config.reply_timeout;
    }

    fn finish_exchange(&mut self, id: RequestId, job: Job, outcome: Outcome, now: Instant) {
        match job {
            Job::Single(_) => {
                self.events.push_back(match outcome {
                    Outcome::Reply(message, _) => Event::Reply { id, message },
                    Outcome::Failed(error) => Event::Failed { id, error },
                });
            }
            Job::ReadCommitted(mut slots, next) => match outcome {
                Outcome::Failed(error) => self.events.push_back(Event::Failed { id, error }),
                Outcome::Reply(message, _) => {
                    if let (Message::ParamValue(v), Some(slot)) =
                        (&message, slots.get_mut(usize::from(next)))
                    {
                        *slot = v.value_bits;
                    }
                    if next < LAST_ID {
                        let job = Job::ReadCommitted(slots, next + 1);
                        let attempts = self.config.attempts;
                        self.start_exchange(id, job, read_committed(next + 1), attempts, now);
                        return;
                    }
                    self.events.push_back(Event::Committed {
                        id,
                        image: image_of(&slots),
                        crc: image_crc(&slots[..]),
                        calibration_id: calibration_id(&slots[..]),
                    });
                }
            },
            Job::ReadCommittedV2(mut slots, next) => match outcome {
                Outcome::Failed(error) => self.events.push_back(Event::Failed { id, error }),
                Outcome::Reply(message, _) => {
                    if let (Message::ParamValue(v), Some(slot)) =
                        (&message, slots.get_mut(usize::from(next)))
                    {
                        *slot = v.value_bits;
                    }
                    if usize::from(next) + 1 < slots.len() {
                        let job = Job::ReadCommittedV2(slots, next + 1);
                        let attempts = self.config.attempts;
                        self.start_exchange(id, job, read_committed(next + 1), attempts, now);
                        return;
                    }
                    let bytes: Vec<u8> = slots.iter().flat_map(|s| s.to_le_bytes()).collect();
                    let image = <&[u8; PARAM_IMAGE_LEN_V2]>::try_from(bytes.as_slice())
                        .map(ParamImageV2::from_bytes)
                        .unwrap_or_else(|_| ParamImageV2::from_v1(image_of(&[0; PARAM_COUNT])));
                    self.events.push_back(Event::CommittedV2 {
                        id,
                        image,
                        crc: image_crc(&slots),
                        calibration_id: calibration_id(&slots),
                    });
                }
            },
            Job::WriteBack(mut wb) => match wb.advance(outcome) {
                Some(outcome) => {
                    let start = wb.faults_at_start.unwrap_or_default();
                    let link = self.faults.since(&start);
                    self.events
                        .push_back(Event::WriteBack { id, outcome, link });
                }
                None => {
                    let (message, attempts) = (wb.command(), wb.attempts(&self.config));
                    self.start_exchange(id, Job::WriteBack(wb), message, attempts, now);
                    return;
                }
            },
        }
        self.pump(now);
    }
}

enum Match {
    No,
    Reply,
    Nak(ErrorCode),
    Busy,
}

/// Whether `frame` answers the command in flight. `names_requests`: the
/// module is known to name the request in its replies (1.2).
fn classify(x: &Exchange, frame: &Frame, names_requests: bool) -> Match {
    let reply = &frame.message;
    let named = frame.header.is_reply();
    if named && !x.seqs.contains(&frame.header.seq) {
        // A reply to another request (late, duplicated or replayed).
        return Match::No;
    }
    // A named ACK or NAK names its request twice: both must agree, or it is
    // not a genuine answer to either (`docs/protocol.md` 3.1).
    if named {
        let echoed = match reply {
            Message::Ack(a) => Some(a.seq),
            Message::Nak(n) => Some(n.seq),
            _ => None,
        };
        if echoed.is_some_and(|seq| seq != frame.header.seq) {
            return Match::No;
        }
    }
    // From a module that names its requests, an unnamed reply is not one (a
    // corruption the CRC missed at most). DEVICE_INFO is exempt: the
    // handshake must find whatever module is there now. ACK and NAK carry
    // the request inside.
    let carries_its_own = matches!(
        reply,
        Message::Ack(_) | Message::Nak(_) | Message::DeviceInfo(_)
    );
    if !named && names_requests && !carries_its_own {
        return Match::No;
    }
    let msg_type = x.message.msg_type();
    match reply {
        Message::Nak(n) if n.msg_type == msg_type && x.seqs.contains(&n.seq) => {
            if n.code == ErrorCode::Busy {
                Match::Busy
            } else {
                Match::Nak(n.code)
            }
        }
        Message::Ack(a) if a.msg_type == msg_type && x.seqs.contains(&a.seq) => {
            if expects_ack(&x.message) {
                Match::Reply
            } else {
                Match::No
            }
        }
        Message::DeviceInfo(_) if matches!(x.message, Message::DeviceInfoRequest) => Match::Reply,
        Message::ParamValue(v) => match &x.message {
            Message::ParamGet(g) if g.id == v.id && g.bank == v.bank => Match::Reply,
            _ => Match::No,
        },
        Message::CommitDone(_) if matches!(x.message, Message::ParamCommit(_)) => Match::Reply,
        // Only a STATUS that names the request answers it: the periodic ones
        // are stream events.
        Message::Status(_) if named && matches!(x.message, Message::StatusRequest) => Match::Reply,
        _ => Match::No,
    }
}

/// Whether `message` is of a kind that answers a command (not a stream frame
/// or the periodic STATUS).
fn is_reply_kind(message: &Message) -> bool {
    matches!(
        message,
        Message::Ack(_)
            | Message::Nak(_)
            | Message::DeviceInfo(_)
            | Message::ParamValue(_)
            | Message::CommitDone(_)
    )
}

fn expects_ack(command: &Message) -> bool {
    !matches!(
        command,
        Message::DeviceInfoRequest
            | Message::ParamGet(_)
            | Message::ParamCommit(_)
            | Message::StatusRequest
    )
}

fn read_committed(id: u16) -> Message {
    Message::ParamGet(ParamGet {
        id: ParamId(id),
        bank: ParamBank::Committed,
    })
}

fn image_bytes(slots: &[u32; PARAM_COUNT]) -> [u8; PARAM_IMAGE_LEN] {
    let mut bytes = [0u8; PARAM_IMAGE_LEN];
    for (chunk, slot) in bytes.chunks_exact_mut(4).zip(slots) {
        chunk.copy_from_slice(&slot.to_le_bytes());
    }
    bytes
}

fn image_crc(slots: &[u32]) -> u32 {
    let bytes: Vec<u8> = slots.iter().flat_map(|s| s.to_le_bytes()).collect();
    crc32c(&bytes)
}

fn image_of(slots: &[u32; PARAM_COUNT]) -> ParamImage {
    ParamImage::from_bytes(&image_bytes(slots))
}

fn calibration_id(slots: &[u32]) -> u32 {
    slots
        .get(usize::from(ParamId::CALIBRATION_ID.0))
        .copied()
        .unwrap_or(0)
}

const LAST_ID: u16 = PARAM_COUNT as u16 - 1;

impl WriteBack {
    fn bits(&self, id: u16) -> u32 {
        self.slots.get(usize::from(id)).copied().unwrap_or(0)
    }

    fn last_id(&self) -> u16 {
        u16::try_from(self.slots.len().saturating_sub(1)).unwrap_or(u16::MAX)
    }

    /// Attempts for the current phase's command: twice as many on the doubt
    /// path, the last chance to learn the truth before saying "unknown".
    fn attempts(&self, config: &ClientConfig) -> u32 {
        match self.phase {
            Phase::DoubtDiscard | Phase::DoubtRead(_) | Phase::Settle => {
                config.write_back_attempts.saturating_mul(2)
            }
            _ => config.write_back_attempts,
        }
    }

    /// The command of the current phase.
    fn command(&self) -> Message {
        let get = |id: u16, bank| {
            Message::ParamGet(ParamGet {
                id: ParamId(id),
                bank,
            })
        };
        match self.phase {
            Phase::Baseline(id) | Phase::ReadBack(id) | Phase::DoubtRead(id) => {
                get(id, ParamBank::Committed)
            }
            Phase::Discard | Phase::DoubtDiscard | Phase::Settle => Message::ParamDiscard,
            Phase::Stage(id) => Message::ParamSet(ParamSet {
                id: ParamId(id),
                value_bits: self.bits(id),
            }),
            Phase::VerifyStaged(id) => get(id, ParamBank::Staged),
            Phase::Commit => Message::ParamCommit(ParamCommit {
                image_crc: self.new_crc,
            }),
        }
    }

    /// Enters the doubt path: remember why, then discard and read.
    fn doubt(&mut self, failure: Option<WriteFailure>) -> Option<WriteOutcome> {
        if self.failure.is_none() {
            self.failure = failure;
        }
        self.phase = Phase::DoubtDiscard;
        None
    }

    /// Starts a reading of the committed bank.
    fn start_pass(&mut self) {
        self.seen.iter_mut().for_each(|s| *s = None);
        self.contradicted = false;
        self.pass_named = true;
    }

    fn store_read(&mut self, id: u16, message: &Message, named: bool) {
        if let (Message::ParamValue(v), Some(slot)) = (message, self.read.get_mut(usize::from(id)))
        {
            *slot = v.value_bits;
            if let Some(seen) = self.seen.get_mut(usize::from(id)) {
                *seen = Some(v.value_bits);
            }
        }
        self.pass_named &= named;
    }

    /// A committed-bank value that answered nothing in flight (from a module
    /// that does not name its requests): if this reading took another value
    /// for the same id, one of the two is old, and the reading is in doubt.
    fn observe_unmatched(&mut self, id: u16, bank: ParamBank, value_bits: u32) {
        if bank != ParamBank::Committed {
            return;
        }
        if let Some(Some(took)) = self.seen.get(usize::from(id)) {
            if *took != value_bits {
                self.contradicted = true;
            }
        }
    }

    /// Ends a reading after the commit (`settled`: every reply to it is known
    /// to have arrived, or it was named): concludes when it is believable,
    /// else reads again (up to [`MAX_READ_PASSES`]).
    fn decide(&mut self, settled: bool) -> Option<WriteOutcome> {
        self.passes += 1;
        let crc = image_crc(&self.read);
        let calibration_id = calibration_id(&self.read);
        let doubt = if self.contradicted {
            Some(ReadingDoubt::LateAnswer)
        } else if !settled {
            Some(ReadingDoubt::Unsettled)
        } else {
            None
        };
        let before = self.readings.last().map(|r| r.crc);
        self.readings.push(Reading {
            crc,
            calibration_id,
            doubt,
        });
        let believable = doubt.is_none();
        if believable && crc == self.new_crc {
            // Within this session only the module's committed bank held the new
            // image's values, and late answers of it were waited for (settle).
            return Some(WriteOutcome::NewInForce {
                crc,
                calibration_id,
            });
        }
        let is_baseline = self.baseline.as_deref().map(image_crc) == Some(crc);
        if !self.pass_named
            && (!believable
                || (self.commit_confirmed && is_baseline)
                || before.is_some_and(|b| b != crc))
        {
            // Replies matched by kind that disagree: a link that passes old
            // answers for new ones. No further reading of the same kind can
            // outvote the disagreement (rule 3(d)).
            self.disputed = true;
        }
        if believable && !self.disputed {
            let agreed = self.last_pass == Some(crc);
            // The previous image on one reading only when every reply named its
            // request and nothing said otherwise; else two readings must agree.
            if is_baseline && (agreed || (self.pass_named && !self.commit_confirmed)) {
                let why = if self.commit_confirmed {
                    WriteFailure::NotKept {
                        reported_crc: self.new_crc,
                    }
                } else {
                    self.failure.unwrap_or(WriteFailure::Unconfirmed)
                };
                return Some(WriteOutcome::PreviousInForce {
                    crc,
                    calibration_id,
                    why,
                });
            }
            if !is_baseline && agreed {
                return Some(WriteOutcome::Unknown {
                    reason: UnknownReason::Neither {
                        crc,
                        calibration_id,
                    },
                });
            }
        }
        self.last_pass = believable.then_some(crc);
        if self.passes >= MAX_READ_PASSES {
            return Some(WriteOutcome::Unknown {
                reason: UnknownReason::Contradicted {
                    commit_reported: self.commit_confirmed.then_some(self.new_crc),
                    readings: self.readings,
                },
            });
        }
        self.phase = Phase::DoubtDiscard;
        None
    }

    /// The id after `id` in this write-back, `None` after the last.
    fn next_id(&self, id: u16) -> Option<u16> {
        (id < self.last_id()).then_some(id + 1)
    }

    /// Applies the result of the current phase's command; `Some` when the
    /// write-back is over.
    fn advance(&mut self, outcome: Outcome) -> Option<WriteOutcome> {
        match (self.phase, outcome) {
            (Phase::Baseline(id), Outcome::Reply(m, named)) => {
                self.baseline_read(id, &m, named);
                None
            }
            // Nothing was changed yet, but nothing was read either.
            (Phase::Baseline(id), Outcome::Failed(error)) => Some(WriteOutcome::Unknown {
                reason: UnknownReason::NoAnswer {
                    step: Step::Baseline { id },
                    error,
                },
            }),
            (Phase::Discard, Outcome::Reply(..)) => self.discarded(),
            (Phase::Discard, Outcome::Failed(error)) => {
                if self.contradicted {
                    self.baseline = None;
                }
                self.doubt(Some(WriteFailure::Discard { error }))
            }
            (Phase::Stage(id), Outcome::Reply(..)) => {
                self.phase = self
                    .next_id(id)
                    .map_or(Phase::VerifyStaged(0), Phase::Stage);
                None
            }
            (Phase::Stage(id), Outcome::Failed(error)) => {
                self.doubt(Some(WriteFailure::Staging { id, error }))
            }
            (Phase::VerifyStaged(id), Outcome::Reply(m, _)) => self.staged_read(id, &m),
            (Phase::VerifyStaged(id), Outcome::Failed(error)) => {
                self.doubt(Some(WriteFailure::Staging { id, error }))
            }
            (Phase::Commit, Outcome::Reply(Message::CommitDone(done), _)) => {
                self.commit_done(done.status, done.stored_crc)
            }
            (Phase::Commit, Outcome::Reply(..)) => self.doubt(Some(WriteFailure::Unconfirmed)),
            (Phase::Commit, Outcome::Failed(error)) => {
                self.doubt(Some(WriteFailure::Commit { error }))
            }
            (Phase::ReadBack(id) | Phase::DoubtRead(id), Outcome::Reply(m, named)) => {
                self.committed_read(id, &m, named)
            }
            (Phase::Settle, Outcome::Reply(..)) => self.decide(true),
            // Without the settle the reading cannot be believed: read again.
            (Phase::Settle, Outcome::Failed(_)) => self.decide(false),
            // A lost read-back after COMMIT_DONE is a doubt like any other.
            (Phase::ReadBack(_), Outcome::Failed(_)) => self.doubt(Some(WriteFailure::Unconfirmed)),
            (Phase::DoubtDiscard, Outcome::Reply(..)) => {
                self.phase = Phase::DoubtRead(0);
                self.start_pass();
                None
            }
            (Phase::DoubtDiscard, Outcome::Failed(error)) => Some(WriteOutcome::Unknown {
                reason: UnknownReason::NoAnswer {
                    step: Step::Discard,
                    error,
                },
            }),
            (Phase::DoubtRead(id), Outcome::Failed(error)) => Some(WriteOutcome::Unknown {
                reason: UnknownReason::NoAnswer {
                    step: Step::ReadCommitted { id },
                    error,
                },
            }),
        }
    }

    /// A baseline reading of `id`: the next id, or after the last the
    /// baseline is taken and the staging area discarded.
    fn baseline_read(&mut self, id: u16, m: &Message, named: bool) {
        self.store_read(id, m, named);
        match self.next_id(id) {
            Some(n) => self.phase = Phase::Baseline(n),
            None => {
                self.baseline_passes += 1;
                self.baseline = Some(self.read.clone());
                // The discard's ACK is also the baseline's settle.
                self.phase = Phase::Discard;
            }
        }
    }

    /// The discard before staging was acknowledged: stage, unless a late
    /// answer disagreed with the baseline (then read it again).
    fn discarded(&mut self) -> Option<WriteOutcome> {
        if self.contradicted {
            if self.baseline_passes >= MAX_READ_PASSES {
                return Some(WriteOutcome::Unknown {
                    reason: UnknownReason::Unsettled {
                        passes: self.baseline_passes,
                    },
                });
            }
            self.baseline = None;
            self.phase = Phase::Baseline(0);
            self.start_pass();
            return None;
        }
        self.phase = Phase::Stage(0);
        None
    }

    /// A staged value read back: the next id, the commit after the last, a
    /// doubt when it is not what was staged.
    fn staged_read(&mut self, id: u16, m: &Message) -> Option<WriteOutcome> {
        let got = match m {
            Message::ParamValue(v) => v.value_bits,
            _ => !self.bits(id),
        };
        let want = self.bits(id);
        if got != want {
            return self.doubt(Some(WriteFailure::ReadBackMismatch { id, want, got }));
        }
        self.phase = self.next_id(id).map_or(Phase::Commit, Phase::VerifyStaged);
        None
    }

    /// COMMIT_DONE: read back what was confirmed, or find out what the
    /// module holds when it says something else.
    fn commit_done(&mut self, status: ErrorCode, stored_crc: u32) -> Option<WriteOutcome> {
        if status == ErrorCode::Ok && stored_crc == self.new_crc {
            self.commit_confirmed = true;
            self.phase = Phase::ReadBack(0);
            self.start_pass();
            None
        } else if status == ErrorCode::Ok {
            // The module says it holds something else: read what.
            self.doubt(Some(WriteFailure::CommitOtherCrc { stored_crc }))
        } else {
            self.doubt(Some(WriteFailure::CommitStatus { status }))
        }
    }

    /// A committed value read (after COMMIT_DONE or on the doubt path): the
    /// next id; after the last, the decision, or the settle first when a
    /// reply of the pass did not name its request.
    fn committed_read(&mut self, id: u16, m: &Message, named: bool) -> Option<WriteOutcome> {
        self.store_read(id, m, named);
        match self.next_id(id) {
            Some(n) => {
                self.phase = match self.phase {
                    Phase::ReadBack(_) => Phase::ReadBack(n),
                    _ => Phase::DoubtRead(n),
                };
                None
            }
            None if self.pass_named => self.decide(true),
            None => {
                self.phase = Phase::Settle;
                None
            }
        }
    }
}
