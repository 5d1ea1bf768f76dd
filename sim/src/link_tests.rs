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

/// One session: DEVICE_INFO (with the client's retries), the compatibility check, then the write-back of the
/// module's schema; `p` is the byte error rate of each direction.
fn session(protocol: &str, schema: u16, faults: &str, p: f64, seed: u64) -> RunResult {
    let text = format!(
        "[device]\nautostart = false\nparam_schema = {schema}\nprotocol = \"{protocol}\"\n[faults]\n{faults}"
    );
    let scenario = Scenario::from_toml_str(&text).unwrap_or_else(|e| panic!("{e}"));
    let mut sim = Simulator::new(&SimConfig::new(scenario, seed)).unwrap_or_else(|e| panic!("{e}"));
    let baseline = *sim.committed_v2();
    let t0 = Instant::now();
    let mut now = t0;
    let mut client = Client::new(ClientConfig::default());
    let handshake = client.send(Message::DeviceInfoRequest, now);
    let mut write: Option<(RequestId, u32)> = None;
    let mut down = Line::new(seed.wrapping_mul(2).wrapping_add(11), p, t0);
    let mut up = Line::new(seed.wrapping_mul(2).wrapping_add(12), p, t0);
    let mut end = None;
    let tick = Duration::from_millis(1);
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
                    } else if info.param_schema_version == PARAM_SCHEMA_VERSION_V2 {
                        let image = ParamImageV2::from_v1(new_image());
                        write = Some((client.write_back_v2(&image, now), image.crc32c()));
                    } else {
                        let image = new_image();
                        write = Some((client.write_back(image, now), image.crc32c()));
                    }
                }
                Event::Failed { id, .. } if id == handshake => end = Some(End::Handshake),
                Event::WriteBack { id, outcome } if Some(id) == write.map(|w| w.0) => {
                    end = Some(End::Write(outcome));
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
        let now_us = now.duration_since(t0).as_micros() as u64;
        up.send(&sim.tick(now_us), now);
        for bytes in down.due(now) {
            let reply = sim.handle_bytes(&bytes);
            up.send(&reply, now);
        }
        for bytes in up.due(now) {
            client.handle_bytes(&bytes, now);
        }
        client.handle_timeout(now);
    }
    let end = end.unwrap_or(End::Handshake);
    // Let a write the module is still doing finish before comparing.
    let t_end = now.duration_since(t0).as_micros() as u64;
    let _ = sim.tick(t_end + 60_000_000);
    let flash = sim.committed_v2();
    let flash_crc = if schema == PARAM_SCHEMA_VERSION_V2 {
        flash.crc32c()
    } else {
        flash.v1.crc32c()
    };
    let baseline_crc = if schema == PARAM_SCHEMA_VERSION_V2 {
        baseline.crc32c()
    } else {
        baseline.v1.crc32c()
    };
    let truthful = match end {
        End::Handshake => flash_crc == baseline_crc,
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
    RunResult { end, truthful }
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
    eprintln!(
        "protocol {protocol}, schema {schema}, byte error rate {p:e} both ways, faults {faults:?}: verified {}/{n}, \
         handshake failed {handshakes}, 0 misreports",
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
