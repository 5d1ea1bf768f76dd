//! The sans-IO client against a module emulator written from
//! `docs/protocol.md` (3, 4, 5.5), over a simulated link and clock that lose,
//! delay and duplicate replies.
//!
//! The invariant of every run: what the client reports about the committed
//! image is what the emulator's flash holds once everything has settled, or
//! `Unknown`. Single faults are tried exhaustively at every reply; many
//! faults randomly (seeded).
//!
//! The link is FIFO, like a serial line: a delayed frame delays the frames
//! behind it, and a duplicate follows its original.
#![allow(clippy::unwrap_used)]

use std::collections::VecDeque;
use std::time::{Duration, Instant};

mod emulator;

use compassd_protocol::{
    encode, Client, ClientConfig, ErrorCode, Event, Message, Nak, ParamId, ParamImage,
    RequestError, Step, UnknownReason, Version, WriteFailure, WriteOutcome, MAX_READ_PASSES,
    PARAM_COUNT,
};
use emulator::{Module, Rng};

// ------------------------------------------------------------ link

#[derive(Debug, Clone, Copy, PartialEq)]
enum Fault {
    None,
    Lose,
    Delay(Duration),
    Duplicate,
}

/// Which fault hits reply number `k` (device → host) or command number `k`
/// (host → device).
trait Plan {
    fn reply(&mut self, k: usize) -> Fault;
    fn command(&mut self, _k: usize) -> Fault {
        Fault::None
    }
}

struct Single(usize, Fault);

impl Plan for Single {
    fn reply(&mut self, k: usize) -> Fault {
        if k == self.0 {
            self.1
        } else {
            Fault::None
        }
    }
}

struct Random {
    rng: Rng,
    p: f64,
}

impl Random {
    fn pick(&mut self) -> Fault {
        let u = self.rng.unit();
        if u < self.p {
            Fault::Lose
        } else if u < 1.5 * self.p {
            Fault::Duplicate
        } else if u < 1.6 * self.p {
            Fault::Delay(Duration::from_millis(self.rng.next() % 1500))
        } else {
            Fault::None
        }
    }
}

impl Plan for Random {
    fn reply(&mut self, _k: usize) -> Fault {
        self.pick()
    }
    fn command(&mut self, _k: usize) -> Fault {
        // Commands are lost only (a lost command and a lost reply differ).
        match self.pick() {
            Fault::Lose => Fault::Lose,
            _ => Fault::None,
        }
    }
}

const LATENCY: Duration = Duration::from_millis(2);

/// One direction of a FIFO link.
#[derive(Default)]
struct Pipe {
    queue: VecDeque<(Instant, Vec<u8>)>,
    free_at: Option<Instant>,
}

impl Pipe {
    fn send(&mut self, bytes: Vec<u8>, now: Instant, fault: Fault) {
        let mut at = (now + LATENCY).max(self.free_at.unwrap_or(now));
        match fault {
            Fault::Lose => return,
            Fault::Delay(d) => at += d,
            Fault::None | Fault::Duplicate => {}
        }
        if fault == Fault::Duplicate {
            self.queue.push_back((at, bytes.clone()));
        }
        self.queue.push_back((at, bytes));
        self.free_at = Some(at);
    }

    fn next_time(&self) -> Option<Instant> {
        self.queue.front().map(|(t, _)| *t)
    }

    fn due(&mut self, now: Instant) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        while self.queue.front().is_some_and(|(t, _)| *t <= now) {
            if let Some((_, b)) = self.queue.pop_front() {
                out.push(b);
            }
        }
        out
    }
}

struct Run {
    outcome: Option<WriteOutcome>,
    /// The flash once everything settled.
    flash_crc: u32,
    baseline_crc: u32,
    new_crc: u32,
    replies: usize,
}

fn new_image() -> ParamImage {
    let mut image = ParamImage::factory(1670.7, 100.0);
    for i in 0..3u16 {
        image
            .set(ParamId::mag_bias(i), 10.0 + f32::from(i))
            .unwrap();
        image
            .set(ParamId::accel_bias(i), -3.0 * f32::from(i))
            .unwrap();
    }
    image.set(ParamId::DECLINATION_DEG, 2.5).unwrap();
    image.set_calibration_id(0xC0FF_EE01);
    image
}

/// A buffering relay in the device → host direction (issue 22): it can send
/// every PARAM_VALUE it carried again after a COMMIT_DONE, and slip a late
/// copy of an earlier PARAM_VALUE for one id in front of the first reply for
/// that id after the commit.
#[derive(Default)]
struct Relay {
    replay_after_commit: bool,
    stale_before_read_back: Option<u16>,
    /// After COMMIT_DONE, every committed-bank PARAM_VALUE is dropped and the first one the relay carried for
    /// the same id (the baseline's) goes in its place: a replaying link that also loses the genuine answers.
    substitute_after_commit: bool,
    log: Vec<Vec<u8>>,
    committed: bool,
    injected: usize,
}

const PARAM_VALUE: u8 = 0x32;
const COMMIT_DONE: u8 = 0x34;

impl Relay {
    /// The frames to put on the link for one reply frame of the module.
    fn pass(&mut self, frame: Vec<u8>) -> Vec<Vec<u8>> {
        let kind = frame.get(3).copied();
        let mut out = Vec::new();
        if kind == Some(PARAM_VALUE) {
            // Payload offset 9: id (u16 LE); 11: bank (1 = committed).
            if self.committed && self.substitute_after_commit && frame.get(11) == Some(&1) {
                let old = self.log.iter().find(|f| f.get(9..12) == frame.get(9..12));
                if let Some(old) = old {
                    self.injected += 1;
                    return vec![old.clone()];
                }
            }
            let id = frame.get(9..11).map(|b| u16::from_le_bytes([b[0], b[1]]));
            if self.committed && id.is_some() && id == self.stale_before_read_back {
                self.stale_before_read_back = None;
                let old = self.log.iter().find(|f| f.get(9..11) == frame.get(9..11));
                if let Some(old) = old {
                    out.push(old.clone());
                    self.injected += 1;
                }
            }
            self.log.push(frame.clone());
        }
        out.push(frame);
        if kind == Some(COMMIT_DONE) {
            self.committed = true;
            if self.replay_after_commit {
                self.injected += self.log.len();
                out.append(&mut self.log.clone());
            }
        }
        out
    }
}

fn run(module: &mut Module, plan: &mut dyn Plan, config: ClientConfig) -> Run {
    run_relayed(module, plan, config, &mut Relay::default())
}

fn run_relayed(
    module: &mut Module,
    plan: &mut dyn Plan,
    config: ClientConfig,
    relay: &mut Relay,
) -> Run {
    let t0 = Instant::now();
    let mut now = t0;
    let baseline_crc = module.committed.crc32c();
    let image = new_image();
    let mut client = Client::new(config, FIRST_SEQ);
    let id = client.write_back(image, now);
    let (mut down, mut up) = (Pipe::default(), Pipe::default());
    let (mut commands, mut replies) = (0, 0);
    let mut outcome = None;
    for _ in 0..200_000 {
        while let Some(bytes) = client.poll_transmit() {
            down.send(bytes, now, plan.command(commands));
            commands += 1;
        }
        while let Some(event) = client.poll_event() {
            if let Event::WriteBack {
                id: done,
                outcome: o,
                ..
            } = event
            {
                assert_eq!(done, id);
                assert!(outcome.is_none(), "two outcomes");
                outcome = Some(o);
            }
        }
        let next = [
            client.poll_timeout(),
            module.next_deadline(),
            down.next_time(),
            up.next_time(),
        ]
        .into_iter()
        .flatten()
        .min();
        let Some(next) = next else { break };
        assert!(next >= now, "time went backwards");
        now = next;
        if now > t0 + Duration::from_secs(600) {
            break;
        }
        for bytes in down.due(now) {
            for reply in module.handle_bytes(&bytes, now) {
                for frame in relay.pass(reply) {
                    up.send(frame, now, plan.reply(replies));
                    replies += 1;
                }
            }
        }
        for reply in module.poll(now) {
            for frame in relay.pass(reply) {
                up.send(frame, now, plan.reply(replies));
                replies += 1;
            }
        }
        for bytes in up.due(now) {
            client.handle_bytes(&bytes, now);
        }
        client.handle_timeout(now);
    }
    assert!(client.is_idle(), "the client never finished");
    assert!(
        module.writing.is_none(),
        "a write still in progress at the end"
    );
    Run {
        outcome,
        flash_crc: module.committed.crc32c(),
        baseline_crc,
        new_crc: image.crc32c(),
        replies,
    }
}

/// The invariant: the report matches the flash, or says it does not know.
fn check(r: &Run, what: &str) {
    match r.outcome.unwrap_or_else(|| panic!("{what}: no outcome")) {
        WriteOutcome::NewInForce {
            crc,
            calibration_id,
        } => {
            assert_eq!(crc, r.new_crc, "{what}");
            assert_eq!(
                r.flash_crc, crc,
                "{what}: reported new, flash holds another"
            );
            assert_eq!(calibration_id, 0xC0FF_EE01);
        }
        WriteOutcome::PreviousInForce {
            crc,
            calibration_id,
            ..
        } => {
            assert_eq!(crc, r.baseline_crc, "{what}");
            assert_eq!(
                r.flash_crc, crc,
                "{what}: reported previous, flash holds another"
            );
            assert_eq!(calibration_id, 0x1111_1111);
        }
        WriteOutcome::Unknown { .. } => {}
    }
}

fn fast() -> Module {
    Module::new(Duration::from_millis(50))
}

/// The first sequence number of the tests' sessions: any value will do.
const FIRST_SEQ: u16 = 0xA5A5;

const V1_1: Version = Version::new(1, 1);
const V1_2: Version = Version::new(1, 2);

/// Issue 22, item 1: a relay replays every PARAM_VALUE after COMMIT_DONE OK
/// (the new CRC); the flash holds the new image. compassd exited 79 "the
/// previous calibration is in force (verified)".
#[test]
fn a_link_replaying_param_values_after_the_commit_never_misreports() {
    for protocol in [V1_1, V1_2] {
        for write_time in [0, 50, 700] {
            let mut module = Module::new(Duration::from_millis(write_time)).speaking(protocol);
            let mut relay = Relay {
                replay_after_commit: true,
                ..Relay::default()
            };
            let none = &mut Single(usize::MAX, Fault::None);
            let r = run_relayed(&mut module, none, ClientConfig::default(), &mut relay);
            let what = format!("protocol {protocol}, {write_time} ms flash, replayed");
            assert!(
                relay.injected >= 2 * PARAM_COUNT,
                "{what}: {}",
                relay.injected
            );
            check(&r, &what);
            assert_eq!(r.flash_crc, r.new_crc, "{what}");
            assert!(
                matches!(r.outcome, Some(WriteOutcome::NewInForce { .. })),
                "{what}: {:?}",
                r.outcome
            );
        }
    }
}

/// Issue 22, item 2: one late copy of a baseline PARAM_VALUE arrives during
/// the read-back; compassd exited 80 "neither the new one nor the previous
/// one" with the CRC of the new image with the stale value in it.
#[test]
fn a_late_baseline_copy_during_the_read_back_is_not_a_false_statement() {
    for protocol in [V1_1, V1_2] {
        // Every id the two images differ in, and one they share.
        for id in [0u16, 12, 13, 14, 24, 25, 5] {
            let mut module = fast().speaking(protocol);
            let mut relay = Relay {
                stale_before_read_back: Some(id),
                ..Relay::default()
            };
            let none = &mut Single(usize::MAX, Fault::None);
            let r = run_relayed(&mut module, none, ClientConfig::default(), &mut relay);
            let what = format!("protocol {protocol}, a stale copy of id {id}");
            assert_eq!(relay.injected, 1, "{what}");
            check(&r, &what);
            assert!(
                matches!(r.outcome, Some(WriteOutcome::NewInForce { .. })),
                "{what}: {:?}",
                r.outcome
            );
        }
    }
}

/// Issue 31, item 2: after COMMIT_DONE OK (the new CRC), a link passes the baseline's answers for every
/// committed slot and loses the module's own. A 1.1 or 1.0 module cannot name its replies, so every reading is
/// the previous image and nothing contradicts it from inside: compassd reported "the previous calibration is in
/// force (verified)" (exit 79) while the flash held the new image. A reading that contradicts COMMIT_DONE OK is
/// now a dispute, and the write ends "unknown" with the readings listed. A 1.2 module's replies name their
/// requests, so the replayed ones answer nothing and the write ends unknown too (no answer).
#[test]
fn replayed_answers_contradicting_commit_done_end_unknown_with_the_readings() {
    for protocol in [Version::new(1, 0), V1_1, V1_2] {
        let mut module = fast().speaking(protocol);
        let mut relay = Relay {
            substitute_after_commit: true,
            ..Relay::default()
        };
        let none = &mut Single(usize::MAX, Fault::None);
        let r = run_relayed(&mut module, none, ClientConfig::default(), &mut relay);
        let what = format!("protocol {protocol}");
        assert!(relay.injected >= PARAM_COUNT, "{what}: {}", relay.injected);
        assert_eq!(
            r.flash_crc, r.new_crc,
            "{what}: the module holds the new image"
        );
        check(&r, &what);
        match r.outcome {
            Some(WriteOutcome::Unknown {
                reason:
                    UnknownReason::Contradicted {
                        commit_reported,
                        readings,
                    },
            }) if protocol != V1_2 => {
                assert_eq!(commit_reported, Some(r.new_crc), "{what}");
                assert_eq!(readings.len(), MAX_READ_PASSES as usize, "{what}");
                assert!(
                    readings.iter().all(|x| x.crc == r.baseline_crc),
                    "{what}: {readings:?}"
                );
            }
            Some(WriteOutcome::Unknown {
                reason: UnknownReason::NoAnswer { error, .. },
            }) if protocol == V1_2 => {
                // The replayed answers named the baseline's requests: counted, not taken.
                let RequestError::NoReply { heard, .. } = error else {
                    panic!("{what}: {error:?}");
                };
                assert!(heard.other_request > 0, "{what}: {heard}");
            }
            other => panic!("{what}: {other:?}"),
        }
    }
}

fn slow() -> Module {
    Module::new(Duration::from_millis(700))
}

/// One exchange by hand: the client's transmitted frames, decoded.
fn sent_frames(client: &mut Client) -> Vec<compassd_protocol::Frame> {
    let mut d = compassd_protocol::Decoder::new();
    let mut out = Vec::new();
    while let Some(bytes) = client.poll_transmit() {
        out.extend(d.feed(&bytes).filter_map(Result::ok));
    }
    out
}

fn named(msg: Message, seq: u16, version: Version) -> Vec<u8> {
    compassd_protocol::Frame {
        header: compassd_protocol::Header {
            version,
            msg_type: msg.msg_type(),
            flags: if version.names_requests() {
                compassd_protocol::Header::REPLY
            } else {
                0
            },
            seq,
        },
        message: msg,
    }
    .to_bytes()
    .unwrap()
}

/// Issue 31, item 1 (`docs/protocol.md` 3): the first frame of a session goes with the first sequence number
/// the caller drew, and the count wraps from 65535 to 0; a reply naming a number from before it is another
/// session's.
#[test]
fn a_session_starts_at_its_first_sequence_number() {
    let t0 = Instant::now();
    let mut client = Client::new(ClientConfig::default(), 0xFFFF);
    assert_eq!(client.first_seq(), 0xFFFF);
    client.send(Message::ParamDiscard, t0);
    let first = sent_frames(&mut client);
    assert_eq!(first[0].header.seq, 0xFFFF);
    // An ACK of an earlier session that began at 1 (what every session did before): another session's.
    let old = named(
        Message::Ack(compassd_protocol::Ack {
            msg_type: 0x35,
            seq: 1,
        }),
        1,
        V1_2,
    );
    client.handle_bytes(&old, t0);
    assert_eq!(client.link_faults().other_session, 1);
    assert!(
        !client.is_idle(),
        "an earlier session's ACK answered this one"
    );
    let ack = named(
        Message::Ack(compassd_protocol::Ack {
            msg_type: 0x35,
            seq: 0xFFFF,
        }),
        0xFFFF,
        V1_2,
    );
    client.handle_bytes(&ack, t0);
    assert!(client.is_idle());
    client.send(Message::ParamDiscard, t0);
    assert_eq!(sent_frames(&mut client)[0].header.seq, 0);
}

/// `docs/protocol.md` 3.1: a module is known to name its replies from a DEVICE_INFO reporting 1.2 or from any
/// named reply, until a later DEVICE_INFO reports an older minor.
#[test]
fn known_to_speak_1_2_until_a_device_info_says_otherwise() {
    let t0 = Instant::now();
    let mut m = fast();
    let mut client = Client::new(ClientConfig::default(), FIRST_SEQ);
    assert!(!client.peer_names_requests());
    client.send(Message::DeviceInfoRequest, t0);
    for cmd in std::iter::from_fn(|| client.poll_transmit()).collect::<Vec<_>>() {
        for reply in m.handle_bytes(&cmd, t0) {
            client.handle_bytes(&reply, t0);
        }
    }
    assert!(client.peer_names_requests(), "a 1.2 DEVICE_INFO");
    // Another module on the port, a 1.1 one.
    let mut older = fast().speaking(V1_1);
    client.send(Message::DeviceInfoRequest, t0);
    for cmd in std::iter::from_fn(|| client.poll_transmit()).collect::<Vec<_>>() {
        for reply in older.handle_bytes(&cmd, t0) {
            client.handle_bytes(&reply, t0);
        }
    }
    assert!(!client.peer_names_requests(), "a 1.1 DEVICE_INFO");
    // Any named reply says so again.
    let ack = named(
        Message::Ack(compassd_protocol::Ack {
            msg_type: 0x35,
            seq: 3,
        }),
        3,
        V1_2,
    );
    client.handle_bytes(&ack, t0);
    assert!(client.peer_names_requests(), "a named reply");
}

/// `docs/protocol.md` 3.1: a DEVICE_INFO naming another request, and an ACK whose header and payload name
/// different requests, answer nothing: they are counted, and the command stays in flight until its own answer.
#[test]
fn named_replies_that_name_another_request_answer_nothing() {
    let t0 = Instant::now();
    let mut m = fast();
    let mut client = Client::new(ClientConfig::default(), FIRST_SEQ);
    let id = client.send(Message::DeviceInfoRequest, t0);
    let seq = sent_frames(&mut client)[0].header.seq;
    assert_eq!(seq, FIRST_SEQ);
    let info = match m.handle_bytes(&encode(&Message::DeviceInfoRequest, seq).unwrap(), t0)[..] {
        [ref reply] => {
            compassd_protocol::Decoder::new()
                .feed(reply)
                .find_map(Result::ok)
                .unwrap()
                .message
        }
        ref other => panic!("{other:?}"),
    };
    // Named for a sequence number this session sent for nothing yet: it never sent FIRST_SEQ + 5.
    client.handle_bytes(&named(info.clone(), seq.wrapping_add(5), V1_2), t0);
    assert!(!client.is_idle());
    assert_eq!(client.link_faults().other_session, 1);
    client.handle_bytes(&named(info.clone(), seq, V1_2), t0);
    let events: Vec<_> = std::iter::from_fn(|| client.poll_event()).collect();
    // The discarded one is only a frame event; the named one is the reply.
    assert!(
        matches!(events[..], [Event::Frame(_), Event::Reply { id: got, .. }] if got == id),
        "{events:?}"
    );
    // A PARAM_DISCARD: a named ACK whose payload names the request before it is not its answer.
    client.send(Message::ParamDiscard, t0);
    let seq = sent_frames(&mut client)[0].header.seq;
    let bad = named(
        Message::Ack(compassd_protocol::Ack {
            msg_type: 0x35,
            seq: seq.wrapping_sub(1),
        }),
        seq,
        V1_2,
    );
    client.handle_bytes(&bad, t0);
    assert!(!client.is_idle(), "an ACK naming two requests answered one");
    assert_eq!(client.link_faults().other_request, 1);
    let good = named(
        Message::Ack(compassd_protocol::Ack {
            msg_type: 0x35,
            seq,
        }),
        seq,
        V1_2,
    );
    client.handle_bytes(&good, t0);
    assert!(client.is_idle());
}

#[test]
fn a_clean_write_back_is_verified() {
    let r = run(
        &mut fast(),
        &mut Single(usize::MAX, Fault::None),
        ClientConfig::default(),
    );
    check(&r, "clean");
    assert!(matches!(r.outcome, Some(WriteOutcome::NewInForce { .. })));
    assert_eq!(r.flash_crc, r.new_crc);
    // Baseline 26 + discard 1 + stage 26 + verify 26 + COMMIT_DONE 1 + read-back 26.
    assert_eq!(r.replies, 4 * PARAM_COUNT + 2);
}

#[test]
fn every_single_fault_at_every_reply_is_survived_and_never_misreported() {
    let patient = ClientConfig::default();
    // With 3 attempts a 3 s stall outlasts every retry: the doubt path runs.
    let impatient = ClientConfig {
        write_back_attempts: 3,
        ..patient
    };
    let (mut doubts, mut verified_previous) = (0, 0);
    for (name, module) in [
        ("fast flash", fast as fn() -> Module),
        ("0.7 s flash", slow),
    ] {
        for config in [patient, impatient] {
            let clean = run(&mut module(), &mut Single(usize::MAX, Fault::None), config);
            let faults = [
                Fault::Lose,
                Fault::Duplicate,
                Fault::Delay(Duration::from_millis(700)),
                Fault::Delay(Duration::from_millis(3000)),
            ];
            let mut runs = 0;
            for k in 0..clean.replies + 2 {
                for fault in faults {
                    let what = format!(
                        "{name}, {} attempts: {fault:?} at reply {k}",
                        config.write_back_attempts
                    );
                    let r = run(&mut module(), &mut Single(k, fault), config);
                    check(&r, &what);
                    runs += 1;
                    let long = matches!(fault, Fault::Delay(d)
                        if d >= config.reply_timeout * config.write_back_attempts);
                    if !long {
                        assert!(
                            matches!(r.outcome, Some(WriteOutcome::NewInForce { .. })),
                            "{what}: {:?}",
                            r.outcome
                        );
                        continue;
                    }
                    // The write may end early; the invariant (`check`) holds
                    // whatever the outcome, and the doubt path usually ends
                    // with a verified answer.
                    doubts += 1;
                    if matches!(r.outcome, Some(WriteOutcome::PreviousInForce { .. })) {
                        verified_previous += 1;
                    }
                }
            }
            assert!(runs > 400, "{runs}");
        }
    }
    assert!(doubts > 200, "{doubts}");
    assert!(verified_previous > 50, "{verified_previous} of {doubts}");
}

#[test]
fn many_random_faults_never_misreport() {
    // Per p: [new, previous, unknown after writing, unknown before writing].
    let mut tally = [[0usize; 4]; 3];
    let ps = [0.02, 0.05, 0.15];
    let config = ClientConfig::default();
    for seed in 0..600u64 {
        let which = (seed % 3) as usize;
        let p = ps[which];
        let mut plan = Random { rng: Rng(seed), p };
        let module = if seed % 2 == 0 { fast() } else { slow() };
        // Half of the runs against 1.1 firmware (replies matched by kind, the doubt rules of 5.5.1).
        let mut module = module.speaking(if seed % 4 < 2 { V1_1 } else { V1_2 });
        let r = run(&mut module, &mut plan, config);
        check(&r, &format!("seed {seed}, p {p}"));
        tally[which][match r.outcome {
            Some(WriteOutcome::NewInForce { .. }) => 0,
            Some(WriteOutcome::PreviousInForce { .. }) => 1,
            Some(WriteOutcome::Unknown {
                reason:
                    UnknownReason::NoAnswer {
                        step: Step::Baseline { .. },
                        ..
                    },
            }) => 3,
            _ => 2,
        }] += 1;
    }
    eprintln!(
        "per fault rate {ps:?}: [new, previous, unknown, no answer before writing] {tally:?}"
    );
    // Each command and each reply lost with probability p (and duplicated or
    // delayed less often): up to 5 % every write goes through, and at 15 %
    // (about the frame loss of a 10⁻² byte error rate) at least 90 %.
    assert!(tally[0][0] == 200 && tally[1][0] == 200, "{tally:?}");
    assert!(tally[2][0] >= 180, "{tally:?}");
    // Once something was written, the answer is almost never "unknown".
    assert!(tally[0][2] + tally[1][2] <= 2, "{tally:?}");
}

#[test]
fn every_commit_done_lost_still_reports_the_new_image() {
    // The first case: the module commits, but no COMMIT_DONE arrives.
    struct LoseCommitDone;
    impl Plan for LoseCommitDone {
        fn reply(&mut self, k: usize) -> Fault {
            // Reply 53 is the first COMMIT_DONE (after 26 + 1 + 26 + 26 - 26 ...);
            // lose every reply from there until the retries are exhausted.
            if (2 * PARAM_COUNT + PARAM_COUNT + 1..2 * PARAM_COUNT + PARAM_COUNT + 4).contains(&k) {
                Fault::Lose
            } else {
                Fault::None
            }
        }
    }
    let r = run(&mut fast(), &mut LoseCommitDone, ClientConfig::default());
    check(&r, "commit done lost");
    assert!(
        matches!(r.outcome, Some(WriteOutcome::NewInForce { .. })),
        "{:?}",
        r.outcome
    );
}

#[test]
fn a_slow_flash_answering_busy_reports_the_new_image() {
    let r = run(
        &mut Module::new(Duration::from_millis(2500)),
        &mut Single(usize::MAX, Fault::None),
        ClientConfig::default(),
    );
    check(&r, "2.5 s flash");
    assert!(
        matches!(r.outcome, Some(WriteOutcome::NewInForce { .. })),
        "{:?}",
        r.outcome
    );
}

#[test]
fn a_refused_parameter_leaves_the_previous_image_verified() {
    let mut m = fast();
    m.refuse = Some((5, ErrorCode::WriteProtected));
    let r = run(
        &mut m,
        &mut Single(usize::MAX, Fault::None),
        ClientConfig::default(),
    );
    check(&r, "refused");
    match r.outcome {
        Some(WriteOutcome::PreviousInForce { why, .. }) => assert_eq!(
            why,
            WriteFailure::Staging {
                id: 5,
                error: RequestError::Nak {
                    code: ErrorCode::WriteProtected
                }
            }
        ),
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_module_that_dies_after_the_commit_is_unknown() {
    let mut m = slow();
    // Alive through staging, dead before it could answer the read-back.
    m.dies_at = Some(Instant::now() + Duration::from_millis(400));
    let r = run(
        &mut m,
        &mut Single(usize::MAX, Fault::None),
        ClientConfig::default(),
    );
    assert!(
        matches!(
            r.outcome,
            Some(WriteOutcome::Unknown {
                reason: UnknownReason::NoAnswer { .. }
            })
        ),
        "{:?}",
        r.outcome
    );
    let mut m = fast();
    m.dies_at = Some(Instant::now());
    let r = run(
        &mut m,
        &mut Single(usize::MAX, Fault::None),
        ClientConfig::default(),
    );
    // Nothing at all came back: the cause the host saw.
    match r.outcome {
        Some(WriteOutcome::Unknown {
            reason:
                UnknownReason::NoAnswer {
                    step: Step::Baseline { id: 0 },
                    error:
                        RequestError::NoReply {
                            attempts: 10,
                            heard,
                        },
                },
        }) => {
            assert_eq!(heard.frames, 0, "{heard}");
            assert_eq!(heard.unanswered, 10, "{heard}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn single_requests_match_replies_retry_and_fail() {
    let t0 = Instant::now();
    let mut m = fast();
    let mut client = Client::new(ClientConfig::default(), FIRST_SEQ);
    let id = client.send(Message::DeviceInfoRequest, t0);
    let bytes = client.poll_transmit().unwrap();
    assert_eq!(client.poll_transmit(), None);
    assert_eq!(client.poll_timeout(), Some(t0 + Duration::from_millis(500)));
    // Lost: resent at the deadline with a new sequence number.
    client.handle_timeout(t0 + Duration::from_millis(500));
    let again = client.poll_transmit().unwrap();
    assert_ne!(bytes, again);
    let t = t0 + Duration::from_millis(510);
    for reply in m.handle_bytes(&again, t) {
        client.handle_bytes(&reply, t);
    }
    match client.poll_event() {
        Some(Event::Reply {
            id: got,
            message: Message::DeviceInfo(info),
        }) => {
            assert_eq!(got, id);
            assert_eq!(info.check_compatible(), Ok(()));
        }
        other => panic!("{other:?}"),
    }
    assert!(client.is_idle());

    // A NAK for the command's type and sequence fails it; nothing answers the next.
    m.refuse = Some((3, ErrorCode::OutOfRange));
    let id = client.send(
        Message::ParamSet(compassd_protocol::ParamSet {
            id: ParamId(3),
            value_bits: 0,
        }),
        t,
    );
    let cmd = client.poll_transmit().unwrap();
    for reply in m.handle_bytes(&cmd, t) {
        client.handle_bytes(&reply, t);
    }
    assert_eq!(
        client.poll_event(),
        Some(Event::Failed {
            id,
            error: RequestError::Nak {
                code: ErrorCode::OutOfRange
            }
        })
    );
    let id = client.send(Message::ParamDiscard, t);
    let mut now = t;
    while let Some(deadline) = client.poll_timeout() {
        now = deadline;
        client.handle_timeout(now);
    }
    // Every command gets the handshake's 10 tries (issue 31).
    assert_eq!(now, t + Duration::from_millis(5000));
    match client.poll_event() {
        Some(Event::Failed {
            id: got,
            error:
                RequestError::NoReply {
                    attempts: 10,
                    heard,
                },
        }) => {
            assert_eq!(got, id);
            assert_eq!(heard.unanswered, 10, "{heard}");
            assert_eq!(heard.frames, 0, "{heard}");
        }
        other => panic!("{other:?}"),
    }
    let mut sent = 0;
    while client.poll_transmit().is_some() {
        sent += 1;
    }
    assert_eq!(sent, 10);
}

#[test]
fn unsolicited_frames_and_foreign_majors_are_events() {
    let t0 = Instant::now();
    let mut client = Client::new(ClientConfig::default(), FIRST_SEQ);
    let sample = encode(
        &Message::StreamControl(compassd_protocol::StreamControl {
            command: compassd_protocol::StreamCommand::Start,
            streams: compassd_protocol::StreamSet::SAMPLE,
            rate_hz: 50,
        }),
        1,
    )
    .unwrap();
    client.handle_bytes(&sample, t0);
    assert!(matches!(client.poll_event(), Some(Event::Frame(_))));
    let foreign = compassd_protocol::Frame {
        header: compassd_protocol::Header {
            version: Version::new(2, 0),
            msg_type: 0x02,
            flags: 0,
            seq: 9,
        },
        message: Message::Nak(Nak {
            msg_type: 0x10,
            seq: 1,
            code: ErrorCode::UnsupportedVersion,
        }),
    };
    client.handle_bytes(&foreign.to_bytes().unwrap(), t0);
    assert_eq!(
        client.poll_event(),
        Some(Event::ForeignVersion {
            version: Version::new(2, 0)
        })
    );
    // A pending request answered in 2.0 fails at once, not after the retries.
    let id = client.send(Message::DeviceInfoRequest, t0);
    while client.poll_transmit().is_some() {}
    client.handle_bytes(&foreign.to_bytes().unwrap(), t0);
    assert_eq!(
        client.poll_event(),
        Some(Event::ForeignVersion {
            version: Version::new(2, 0)
        })
    );
    assert_eq!(
        client.poll_event(),
        Some(Event::Failed {
            id,
            error: RequestError::ForeignVersion {
                version: Version::new(2, 0)
            }
        })
    );
    assert!(client.is_idle());
    // During a write-back, a foreign frame is only an event: the write goes on.
    client.write_back(ParamImage::factory(1670.7, 100.0), t0);
    client.handle_bytes(&foreign.to_bytes().unwrap(), t0);
    assert!(!client.is_idle());
    assert!(client.poll_timeout().is_some());
}

#[test]
fn read_committed_reports_what_the_module_holds() {
    let t0 = Instant::now();
    let mut m = fast();
    let mut client = Client::new(ClientConfig::default(), FIRST_SEQ);
    let id = client.read_committed(t0);
    let mut now = t0;
    let mut replies = 0;
    loop {
        while let Some(cmd) = client.poll_transmit() {
            // Lose every fifth reply: the read retries and still completes.
            for reply in m.handle_bytes(&cmd, now) {
                replies += 1;
                if replies % 5 != 0 {
                    client.handle_bytes(&reply, now);
                }
            }
        }
        match client.poll_timeout() {
            Some(t) => {
                now = t;
                client.handle_timeout(now);
            }
            None => break,
        }
    }
    assert!(replies > PARAM_COUNT, "{replies}");
    match client.poll_event() {
        Some(Event::Committed {
            id: got,
            image,
            crc,
            calibration_id,
        }) => {
            assert_eq!(got, id);
            assert_eq!(image, m.committed);
            assert_eq!(crc, m.committed.crc32c());
            assert_eq!(calibration_id, 0x1111_1111);
        }
        other => panic!("{other:?}"),
    }
}
