//! Write-back through a byte-level noisy link: every byte in both directions
//! is corrupted or dropped with probability 10⁻², at 115200 baud, with the
//! module emulator on the other end. This is issue 11's target: at least 90 %
//! of write-backs verify, and none misreports. A false header on the quiet
//! line (a dropped length byte, a fake sync) is cleared by the idle flush of
//! both receivers (`docs/protocol.md` 2.2); the comparison run without it
//! shows what it is worth.
#![allow(clippy::unwrap_used)]

mod emulator;

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use compassd_protocol::{Client, ClientConfig, Decoder, Event, ParamId, ParamImage, WriteOutcome};
use emulator::{Module, Rng};

/// One byte at 115200 baud, 8N1.
const BYTE: Duration = Duration::from_nanos(86_806);

/// One direction of a serial line: bytes leave back to back, each corrupted
/// with probability `p_sub` or lost with `p_drop`; a frame is read as one
/// chunk when its last byte is in, plus a 1 ms driver latency.
struct Line {
    queue: VecDeque<(Instant, Vec<u8>)>,
    free_at: Instant,
    rng: Rng,
    p_sub: f64,
    p_drop: f64,
}

impl Line {
    fn new(seed: u64, p: f64, t0: Instant) -> Self {
        Self {
            queue: VecDeque::new(),
            free_at: t0,
            rng: Rng(seed),
            p_sub: 0.8 * p,
            p_drop: 0.2 * p,
        }
    }

    fn send(&mut self, bytes: &[u8], now: Instant) {
        let start = now.max(self.free_at);
        let end = start + BYTE * bytes.len() as u32;
        self.free_at = end;
        let mut out = Vec::with_capacity(bytes.len());
        for &b in bytes {
            let u = self.rng.unit();
            if u < self.p_drop {
                continue;
            }
            if u < self.p_drop + self.p_sub {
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

fn image() -> ParamImage {
    let mut image = ParamImage::factory(1670.7, 100.0);
    for i in 0..3u16 {
        image
            .set(ParamId::mag_bias(i), 100.0 + f32::from(i))
            .unwrap();
    }
    image.set_calibration_id(0xCA11_0001);
    image
}

/// One write-back; the outcome and whether it matches the flash.
fn write_back(seed: u64, p: f64, idle_flush: bool) -> (WriteOutcome, bool) {
    let t0 = Instant::now();
    let mut now = t0;
    let idle = if idle_flush {
        compassd_protocol::DEFAULT_IDLE_TIMEOUT
    } else {
        Duration::from_secs(3600)
    };
    let mut module = Module::new(Duration::from_millis(300));
    module.decoder = Decoder::with_idle_timeout(idle);
    let baseline = module.committed.crc32c();
    let config = ClientConfig {
        idle_timeout: idle,
        ..ClientConfig::default()
    };
    // A different first sequence number per run, as a host draws one per session.
    let mut client = Client::new(config, (seed as u16).wrapping_mul(40_503));
    let image = image();
    client.write_back(image, now);
    let mut down = Line::new(seed.wrapping_mul(2) + 1, p, t0);
    let mut up = Line::new(seed.wrapping_mul(2) + 2, p, t0);
    let mut outcome = None;
    for _ in 0..1_000_000 {
        while let Some(bytes) = client.poll_transmit() {
            down.send(&bytes, now);
        }
        while let Some(e) = client.poll_event() {
            if let Event::WriteBack { outcome: o, .. } = e {
                outcome = Some(o);
            }
        }
        let next = [
            client.poll_timeout(),
            module.next_deadline(),
            module.decoder.poll_timeout(),
            down.next_time(),
            up.next_time(),
        ]
        .into_iter()
        .flatten()
        .min();
        let Some(next) = next else { break };
        now = next;
        for bytes in down.due(now) {
            for reply in module.handle_bytes(&bytes, now) {
                up.send(&reply, now);
            }
        }
        // The module's own idle flush may release a command.
        for reply in module.handle_bytes(&[], now) {
            up.send(&reply, now);
        }
        for reply in module.poll(now) {
            up.send(&reply, now);
        }
        for bytes in up.due(now) {
            client.handle_bytes(&bytes, now);
        }
        client.handle_timeout(now);
    }
    assert!(module.writing.is_none());
    let outcome = outcome.expect("the write-back ended");
    let flash = module.committed.crc32c();
    let truthful = match outcome {
        WriteOutcome::NewInForce { crc, .. } => crc == image.crc32c() && flash == crc,
        WriteOutcome::PreviousInForce { crc, .. } => crc == baseline && flash == crc,
        WriteOutcome::Unknown { .. } => true,
    };
    (outcome, truthful)
}

fn verified(runs: &[(WriteOutcome, bool)]) -> usize {
    runs.iter()
        .filter(|(o, _)| matches!(o, WriteOutcome::NewInForce { .. }))
        .count()
}

#[test]
fn write_back_at_byte_error_rate_1e_2_verifies_and_never_misreports() {
    let with: Vec<_> = (0..60).map(|s| write_back(s, 1e-2, true)).collect();
    let without: Vec<_> = (0..60).map(|s| write_back(s, 1e-2, false)).collect();
    eprintln!(
        "byte error rate 1e-2 both ways: verified {}/60 with the idle flush, {}/60 without",
        verified(&with),
        verified(&without)
    );
    for (i, (o, truthful)) in with.iter().chain(&without).enumerate() {
        assert!(truthful, "run {i} misreported: {o:?}");
    }
    assert!(verified(&with) >= 54, "{} of 60", verified(&with));
    // The link does produce false headers on a quiet line: without the flush
    // they cost whole write-backs.
    assert!(verified(&without) < verified(&with));
}
