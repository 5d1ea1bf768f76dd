//! The host's sans-IO client against the simulated module through a byte-level noisy serial line in both
//! directions (issue 22's targets): the handshake (DEVICE_INFO and the compatibility check) and the whole
//! verified write-back, on schemas 1 and 2, against firmware of protocol 1.2, 1.1 and 1.0, optionally through
//! a link that replays PARAM_VALUEs after the commit and slips in late copies. Every run's claim is checked
//! against the module's committed image once everything has settled.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use compassd_protocol::{
    Client, ClientConfig, Event, Message, ParamId, ParamImage, ParamImageV2, RequestId,
    WriteOutcome, PARAM_SCHEMA_VERSION_V2,
};

use super::*;

/// One byte at 115200 baud, 8N1.
const BYTE: Duration = Duration::from_nanos(86_806);

/// SplitMix64, for the line's seeded byte faults.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn unit(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// One direction of a serial line: bytes leave back to back, each replaced by another value with probability
/// 0.8·p or lost with 0.2·p; a chunk is read when its last byte is in, plus a 1 ms driver latency.
struct Line {
    queue: VecDeque<(Instant, Vec<u8>)>,
    free_at: Instant,
    rng: Rng,
    p: f64,
}

impl Line {
    fn new(seed: u64, p: f64, t0: Instant) -> Self {
        Self {
            queue: VecDeque::new(),
            free_at: t0,
            rng: Rng(seed),
            p,
        }
    }

    fn send(&mut self, bytes: &[u8], now: Instant) {
        if bytes.is_empty() {
            return;
        }
        let start = now.max(self.free_at);
        let end = start + BYTE * bytes.len() as u32;
        self.free_at = end;
        let mut out = Vec::with_capacity(bytes.len());
        for &b in bytes {
            let u = self.rng.unit();
            if u < 0.2 * self.p {
                continue;
            }
            if u < self.p {
                out.push(b ^ (1 + (self.rng.next() % 255) as u8));
            } else {
                out.push(b);
            }
        }
        self.queue.push_back((end + Duration::from_millis(1), out));
    }

    fn next_time(&self) -> Option<Instant> {
        self.queue.front().map(|(t, _)| *t)
    }

    fn due(&mut self, now: Instant) -> Vec<Vec<u8>> {
        let mut out = Vec::new();
        while self.queue.front().is_some_and(|(t, _)| *t <= now) {
            out.extend(self.queue.pop_front().map(|(_, b)| b));
        }
        out
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum End {
    /// The handshake failed (no compatible DEVICE_INFO): nothing was written.
    Handshake,
    Write(WriteOutcome),
}

struct RunResult {
    end: End,
    /// The claim matches the module's committed image (or claims nothing).
    truthful: bool,
}

fn new_image() -> ParamImage {
    let mut image = ParamImage::factory(1670.7, 100.0);
    for i in 0..3u16 {
        let _ = image.set(ParamId::mag_bias(i), 100.0 + f32::from(i));
        let _ = image.set(ParamId::accel_bias(i), -2.0 * f32::from(i));
    }
    let _ = image.set(ParamId::DECLINATION_DEG, 3.5);
    image.set_calibration_id(0xCA11_0022);
    image
}

/// A link that records the replies of one session and plays them back in a later one (a buffering USB-serial
/// adapter, a relay, a recorded stream): in playback, each command the host sends is answered first by the
/// next reply the module sent in the recorded session, then by the module's own reply.
#[derive(Default)]
struct SessionRelay {
    recorded: VecDeque<Vec<u8>>,
    playing: bool,
    /// Recorded replies fed back.
    played: usize,
}

impl SessionRelay {
    /// The bytes to send up for one reply chunk of the module.
    fn pass(&mut self, reply: Vec<u8>) -> Vec<Vec<u8>> {
        if !self.playing {
            if !reply.is_empty() {
                self.recorded.push_back(reply.clone());
            }
            return vec![reply];
        }
        let mut out = Vec::new();
        if let Some(old) = self.recorded.pop_front() {
            self.played += 1;
            out.push(old);
        }
        out.push(reply);
        out
    }
}

/// What a session does after the handshake.
#[derive(Debug, Clone, Copy)]
enum Work {
    /// The verified write-back of this image (schema 1; a schema-2 module gets it with factory temperature
    /// slots).
    Write(ParamImage),
    /// FACTORY_RESET (key `FRST`), as another tool would between two sessions.
    FactoryReset,
}

/// One session on `sim` from simulation time `t_us0`: DEVICE_INFO (with the client's retries), the
/// compatibility check, then `work`; `p` is the byte error rate of each direction, `first_seq` the client's
/// first sequence number. Returns the result and the simulation time at its end.
fn session_on(
    sim: &mut Simulator,
    t_us0: u64,
    work: Work,
    first_seq: u16,
    relay: &mut SessionRelay,
    p: f64,
    seed: u64,
) -> (RunResult, u64) {
    let schema = sim.device_info().param_schema_version;
    let baseline = *sim.committed_v2();
    let t0 = Instant::now();
    let mut now = t0;
    let mut client = Client::new(ClientConfig::default(), first_seq);
    let handshake = client.send(Message::DeviceInfoRequest, now);
    let mut write: Option<(RequestId, u32)> = None;
    let mut down = Line::new(seed.wrapping_mul(2).wrapping_add(11), p, t0);
    let mut up = Line::new(seed.wrapping_mul(2).wrapping_add(12), p, t0);
    let mut end = None;
    let tick = Duration::from_millis(1);
    let sim_us = |now: Instant| t_us0 + now.duration_since(t0).as_micros() as u64;
    while end.is_none() && now < t0 + Duration::from_secs(900) {
        while let Some(bytes) = client.poll_transmit() {
            down.send(&bytes, now);
        }
        while let Some(event) = client.poll_event() {
            match event {
                Event::Reply {
                    id,
                    message: Message::DeviceInfo(info),
                } if id == handshake => {
                    if info.check_compatible().is_err() {
                        end = Some(End::Handshake);
                        continue;
                    }
                    let image = match work {
                        Work::Write(image) => image,
                        Work::FactoryReset => {
                            let key = compassd_protocol::FactoryReset::KEY;
                            let reset =
                                Message::FactoryReset(compassd_protocol::FactoryReset { key });
                            write = Some((client.send(reset, now), 0));
                            continue;
                        }
                    };
                    if info.param_schema_version == PARAM_SCHEMA_VERSION_V2 {
                        let image = ParamImageV2::from_v1(image);
                        write = Some((client.write_back_v2(&image, now), image.crc32c()));
                    } else {
                        write = Some((client.write_back(image, now), image.crc32c()));
                    }
                }
                Event::Failed { id, .. } if id == handshake => end = Some(End::Handshake),
                Event::WriteBack { id, outcome, .. } if Some(id) == write.map(|w| w.0) => {
                    end = Some(End::Write(outcome));
                }
                Event::Reply { id, .. } | Event::Failed { id, .. }
                    if Some(id) == write.map(|w| w.0) =>
                {
                    end = Some(End::Handshake);
                }
                _ => {}
            }
        }
        let next = [client.poll_timeout(), down.next_time(), up.next_time()]
            .into_iter()
            .flatten()
            .min()
            .unwrap_or(now + tick);
        // The module's clock advances in steps of at most 1 ms (its flash writes and idle flush).
        now = next.min(now + tick).max(now + Duration::from_micros(1));
        up.send(&sim.tick(sim_us(now)), now);
        for bytes in down.due(now) {
            let reply = sim.handle_bytes(&bytes);
            for chunk in relay.pass(reply) {
                up.send(&chunk, now);
            }
        }
        for bytes in up.due(now) {
            client.handle_bytes(&bytes, now);
        }
        client.handle_timeout(now);
    }
    let end = end.unwrap_or(End::Handshake);
    // Let a write the module is still doing finish before comparing.
    let t_end = sim_us(now) + 60_000_000;
    let _ = sim.tick(t_end);
    let flash = sim.committed_v2();
    let (flash_crc, baseline_crc) = if schema == PARAM_SCHEMA_VERSION_V2 {
        (flash.crc32c(), baseline.crc32c())
    } else {
        (flash.v1.crc32c(), baseline.v1.crc32c())
    };
    let truthful = match end {
        End::Handshake => true,
        End::Write(WriteOutcome::NewInForce { crc, .. }) => {
            Some(crc) == write.map(|w| w.1) && flash_crc == crc
        }
        End::Write(WriteOutcome::PreviousInForce { crc, .. }) => {
            crc == baseline_crc && flash_crc == crc
        }
        End::Write(WriteOutcome::Unknown { reason }) => match reason {
            compassd_protocol::UnknownReason::Neither { crc, .. } => {
                flash_crc == crc && crc != baseline_crc && Some(crc) != write.map(|w| w.1)
            }
            _ => true,
        },
    };
    (RunResult { end, truthful }, t_end)
}

/// One session on a new simulated module: the handshake and the write-back of [`new_image`].
fn session(protocol: &str, schema: u16, faults: &str, p: f64, seed: u64) -> RunResult {
    let text = format!(
        "[device]\nautostart = false\nparam_schema = {schema}\nprotocol = \"{protocol}\"\n[faults]\n{faults}"
    );
    let scenario = Scenario::from_toml_str(&text).unwrap_or_else(|e| panic!("{e}"));
    let mut sim = Simulator::new(&SimConfig::new(scenario, seed)).unwrap_or_else(|e| panic!("{e}"));
    let baseline = *sim.committed_v2();
    // A first sequence number per run, as a host draws one per session.
    let first_seq = (seed as u16).wrapping_mul(40_503).wrapping_add(7);
    let (r, _) = session_on(
        &mut sim,
        0,
        Work::Write(new_image()),
        first_seq,
        &mut SessionRelay::default(),
        p,
        seed,
    );
    // A failed handshake must have left the flash alone.
    let untouched = *sim.committed_v2() == baseline;
    let truthful = r.truthful && (r.end != End::Handshake || untouched);
    RunResult { truthful, ..r }
}

fn verified(runs: &[RunResult]) -> usize {
    runs.iter()
        .filter(|r| matches!(r.end, End::Write(WriteOutcome::NewInForce { .. })))
        .count()
}

fn runs(protocol: &str, schema: u16, faults: &str, p: f64, n: u64) -> Vec<RunResult> {
    let runs: Vec<_> = (0..n)
        .map(|s| session(protocol, schema, faults, p, s))
        .collect();
    for (seed, r) in runs.iter().enumerate() {
        assert!(
            r.truthful,
            "protocol {protocol}, schema {schema}, faults {faults:?}, seed {seed}: claim {:?} does not match the module",
            r.end
        );
    }
    let handshakes = runs.iter().filter(|r| r.end == End::Handshake).count();
    let previous = runs
        .iter()
        .filter(|r| matches!(r.end, End::Write(WriteOutcome::PreviousInForce { .. })))
        .count();
    let unknown = runs
        .iter()
        .filter(|r| matches!(r.end, End::Write(WriteOutcome::Unknown { .. })))
        .count();
    eprintln!(
        "protocol {protocol}, schema {schema}, byte error rate {p:e} both ways, faults {faults:?}: verified {}/{n}, \
         previous (verified) {previous}, unknown {unknown}, handshake failed {handshakes}, 0 misreports",
        verified(&runs)
    );
    runs
}

/// Issue 22's targets at a byte error rate of 10⁻² both ways, the handshake included: ≥ 90 % verified on
/// schemas 1 and 2 against 1.2 firmware, ≥ 5 of 6 against 1.1, and no claim that the module's flash
/// contradicts, also through a link that replays PARAM_VALUEs after the commit and slips in late copies.
#[test]
fn handshake_and_write_back_at_byte_error_rate_1e_2() {
    for schema in [1, 2] {
        let r = runs("1.2", schema, "", 1e-2, 60);
        assert!(
            verified(&r) >= 54,
            "schema {schema}: {} of 60",
            verified(&r)
        );
    }
    for schema in [1, 2] {
        let r = runs("1.1", schema, "", 1e-2, 30);
        assert!(
            verified(&r) >= 25,
            "1.1, schema {schema}: {} of 30",
            verified(&r)
        );
    }
    let replaying = "replay_after_commit = true\nstale_reply_rate = 0.05";
    for protocol in ["1.2", "1.1"] {
        runs(protocol, 1, replaying, 1e-2, 12);
        let r = runs(protocol, 2, replaying, 0.0, 3);
        assert_eq!(verified(&r), 3, "{protocol}: a clean replaying link");
    }
}

/// The same against 1.0 firmware (no idle flush on the module's side): only never misreporting is required.
#[test]
fn a_1_0_module_at_byte_error_rate_1e_2_never_misreports() {
    runs("1.0", 1, "", 1e-2, 12);
}

fn image_b() -> ParamImage {
    let mut image = new_image();
    let _ = image.set(ParamId::mag_bias(0), -55.0);
    image.set_calibration_id(0xCA11_00BB);
    image
}

/// Two sessions on one module, the second behind a link that plays back the first session's replies, each ahead
/// of the module's own (issue 31): (1) the first writes [`new_image`], the second [`image_b`]; (2) the first
/// writes [`new_image`], a factory reset follows (without the relay), and the second writes [`new_image`]
/// again, so that the recorded replies read back the very image it writes while the module holds the factory
/// one. Returns every write's result and the recorded replies played back.
fn replayed_sessions(
    protocol: &str,
    schema: u16,
    first_seqs: [u16; 2],
    p: f64,
    seed: u64,
) -> Vec<(String, RunResult, usize)> {
    let mut results = Vec::new();
    for case in 0..2 {
        let text = format!(
            "[device]\nautostart = false\nparam_schema = {schema}\nprotocol = \"{protocol}\"\n"
        );
        let scenario = Scenario::from_toml_str(&text).unwrap_or_else(|e| panic!("{e}"));
        let mut sim =
            Simulator::new(&SimConfig::new(scenario, seed)).unwrap_or_else(|e| panic!("{e}"));
        let mut relay = SessionRelay::default();
        let (first, t) = session_on(
            &mut sim,
            0,
            Work::Write(new_image()),
            first_seqs[0],
            &mut relay,
            p,
            seed,
        );
        let what = format!("protocol {protocol}, schema {schema}, case {case}, first sequence numbers {first_seqs:?}");
        assert!(
            first.truthful,
            "{what}: the recording session: {:?}",
            first.end
        );
        let mut t = t;
        let second_image = if case == 0 {
            image_b()
        } else {
            let (reset, t2) = session_on(
                &mut sim,
                t,
                Work::FactoryReset,
                first_seqs[0].wrapping_add(4000),
                &mut SessionRelay::default(),
                0.0,
                seed,
            );
            assert_eq!(reset.end, End::Handshake, "{what}: the factory reset");
            assert_eq!(
                sim.committed().calibration_id(),
                0,
                "{what}: the factory reset"
            );
            t = t2;
            new_image()
        };
        relay.playing = true;
        let (second, _) = session_on(
            &mut sim,
            t,
            Work::Write(second_image),
            first_seqs[1],
            &mut relay,
            p,
            seed + 1,
        );
        results.push((what, second, relay.played));
    }
    results
}

/// Issue 31: replies of an earlier session fed back by a replaying link are never taken for the module's, on
/// 1.2, 1.1 and 1.0 modules: no false "verified" (new or previous), no false "neither". Each session starts at
/// its own random sequence number, as the host draws them. Before, every session started at 1: then the replayed
/// replies named this session's requests (see the next test).
#[test]
fn replies_replayed_from_an_earlier_session_make_no_false_statement() {
    // Drawn once with the OS RNG for this test (any distinct values do; held fixed so the run repeats).
    let pairs = [[0x9D2Eu16, 0x41B7], [0x0001, 0xE3F0], [0x7A10, 0x7A90]];
    for protocol in ["1.2", "1.1", "1.0"] {
        for schema in [1, 2] {
            for (k, seqs) in pairs.iter().enumerate() {
                for (what, r, played) in replayed_sessions(protocol, schema, *seqs, 0.0, k as u64) {
                    assert!(played > 50, "{what}: the relay played {played} replies");
                    assert!(
                        r.truthful,
                        "{what}: claim {:?} does not match the module",
                        r.end
                    );
                    eprintln!("{what}: {:?}", r.end);
                }
            }
        }
    }
}

/// The same relay against sessions that share their sequence numbers (what compassd did: every session began at
/// 1): the replayed replies of a 1.2 module name this session's requests, and the host takes them for the
/// module's. This is what the random first sequence number prevents; the test shows the relay is a real threat.
#[test]
fn the_relay_fools_sessions_that_share_their_sequence_numbers() {
    let mut false_claims = 0;
    for schema in [1, 2] {
        for (what, r, _) in replayed_sessions("1.2", schema, [1, 1], 0.0, 0) {
            if !r.truthful {
                eprintln!("{what}: false claim {:?}", r.end);
                false_claims += 1;
            }
        }
    }
    assert!(
        false_claims > 0,
        "the relay made no false claim with shared sequence numbers"
    );
}

/// The measurement of issue 31: verified write-backs out of N at random byte error rates 10⁻³ and 10⁻² both
/// ways (each byte replaced with probability 0.8·p, lost with 0.2·p), handshake included, on 1.2, 1.1 and 1.0
/// modules, schemas 1 and 2; every claim is checked against the module (0 misreports or the test fails).
/// `cargo test -p compassd-sim --lib link_tests::byte_error_rate_measurement -- --ignored --nocapture`
#[test]
#[ignore = "a measurement (about a minute): run with --ignored --nocapture"]
fn byte_error_rate_measurement() {
    for p in [1e-3, 1e-2] {
        for protocol in ["1.2", "1.1", "1.0"] {
            for schema in [1, 2] {
                runs(protocol, schema, "", p, 30);
            }
        }
    }
}
