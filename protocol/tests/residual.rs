//! The framing's residual undetected-error rate (`docs/protocol.md` 2.3),
//! measured: valid SAMPLE frames back to back, every byte replaced by a
//! random other byte with probability 10⁻² (and, in a second mix, bytes
//! dropped or duplicated), decoded as a stream. A delivered frame that was
//! never sent is an undetected error. Seeded, so the figures repeat.
//!
//! The quick test runs in CI and fails if the rate is far above the model;
//! `cargo test -p compassd-protocol --test residual -- --ignored --nocapture`
//! runs the long measurement quoted in the spec.
#![allow(clippy::unwrap_used)]

use compassd_protocol::{Decoder, Frame, Message, Sample, SampleStatus};

/// SplitMix64: a small, well-known generator, so the test needs no crate.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// True with probability `p`.
    fn chance(&mut self, p: f64) -> bool {
        ((self.next() >> 11) as f64 / (1u64 << 53) as f64) < p
    }
}

/// Frame `i` of the stream; its content depends on `i` alone, so a
/// delivered frame can be checked against what was sent without keeping it.
fn sample_frame(i: u32) -> Vec<u8> {
    let r = Rng(u64::from(i)).next();
    let noise = |k: u32| ((r >> (8 * k)) & 0x3F) as i16 - 32;
    let message = Message::Sample(Sample {
        timestamp_us: i.wrapping_mul(10_000),
        counter: i,
        accel_raw: [12 + noise(0), -34 + noise(1), -16_384 + noise(2)],
        mag_set_raw: [1200 + noise(3), -800 + noise(4), 2100 + noise(5)],
        mag_reset_raw: [-1100 + noise(6), 900 + noise(7), -1900],
        temperature_raw: 2345,
        status: SampleStatus::CALIBRATION_VALID,
    });
    Frame::new(i as u16, message).to_bytes().unwrap()
}

fn genuine(frame: &Frame) -> bool {
    match &frame.message {
        Message::Sample(s) => frame.to_bytes().unwrap() == sample_frame(s.counter),
        _ => false,
    }
}

#[derive(Debug, Default, Clone, Copy)]
struct Tally {
    sent: u64,
    /// Frames with at least one byte changed, dropped or duplicated.
    corrupted: u64,
    /// Delivered frames that were never sent.
    undetected: u64,
    /// Corruptions that passed the CRC but were caught below it.
    reserved_bits: u64,
    foreign_major: u64,
    too_short: u64,
}

impl Tally {
    fn rate(&self) -> f64 {
        self.undetected as f64 / self.corrupted.max(1) as f64
    }
}

fn measure(frames: u32, seed: u64, p_sub: f64, p_drop_dup: f64) -> Tally {
    let mut rng = Rng(seed);
    let mut tally = Tally::default();
    let mut decoder = Decoder::new();
    let mut stream = Vec::with_capacity(66 * 1024);
    let check = |stream: &mut Vec<u8>, decoder: &mut Decoder, tally: &mut Tally| {
        for f in decoder.feed(stream).filter_map(Result::ok) {
            if !genuine(&f) {
                tally.undetected += 1;
                eprintln!("undetected: {f:?}");
            }
        }
        stream.clear();
    };
    for i in 0..frames {
        let frame = sample_frame(i);
        tally.sent += 1;
        let mut hit = false;
        for &b in &frame {
            if p_drop_dup > 0.0 && rng.chance(p_drop_dup) {
                hit = true;
                if rng.next() & 1 == 0 {
                    continue; // dropped
                }
                stream.push(b); // duplicated
            }
            if rng.chance(p_sub) {
                hit = true;
                stream.push(b ^ (1 + (rng.next() % 255) as u8)); // any other value
            } else {
                stream.push(b);
            }
        }
        tally.corrupted += u64::from(hit);
        if stream.len() > 64 * 1024 {
            check(&mut stream, &mut decoder, &mut tally);
        }
    }
    check(&mut stream, &mut decoder, &mut tally);
    let st = decoder.stats();
    tally.reserved_bits = st.reserved_bits();
    tally.foreign_major = st.unsupported_version();
    tally.too_short = st.payload_too_short();
    tally
}

/// The model of spec 2.3 for a 41-byte SAMPLE frame at byte error rate `p`
/// (substitutions only): the fraction of corrupted frames whose error
/// pattern is not guaranteed to be caught (two or more byte errors not
/// within one 16-bit burst, or a single error in the length field, which
/// moves the CRC), times 2⁻¹⁶.
fn model(p: f64) -> f64 {
    let covered = 39.0; // version .. CRC
    let q: f64 = 1.0 - p;
    let corrupted = 1.0 - q.powi(41);
    let one = covered * p * q.powf(covered - 1.0) * q.powi(2);
    let length_hit = one * 2.0 / covered;
    let two_or_more = 1.0 - q.powf(covered) - covered * p * q.powf(covered - 1.0);
    let adjacent_pair = (covered - 1.0) * p * p * q.powf(covered - 2.0);
    (length_hit + two_or_more - adjacent_pair) / corrupted * 2f64.powi(-16)
}

#[test]
fn a_clean_stream_is_delivered_whole() {
    let t = measure(20_000, 1, 0.0, 0.0);
    assert_eq!(t.corrupted, 0);
    assert_eq!(t.undetected, 0);
    let mut d = Decoder::new();
    let bytes: Vec<u8> = (0..100).flat_map(sample_frame).collect();
    let n = d
        .feed(&bytes)
        .filter(|i| i.as_ref().is_ok_and(genuine))
        .count();
    assert_eq!(n, 100);
}

#[test]
fn undetected_errors_stay_near_the_model_at_byte_error_rate_1e_2() {
    // 300 000 frames, ~100 000 corrupted: the model expects ~0.3 undetected.
    let t = measure(300_000, 0x5EED, 1e-2, 0.0);
    eprintln!("{t:?} rate {:.2e} model {:.2e}", t.rate(), model(1e-2));
    assert!(t.corrupted > 90_000, "{t:?}");
    // 6 would be 20 times the model: a decoder that accepted bad CRCs, or
    // a framing weakness, shows up as hundreds.
    assert!(t.undetected <= 6, "{t:?}");
}

/// The long measurement quoted in `docs/protocol.md` 2.3.
#[test]
#[ignore = "long: run with --ignored --nocapture to reproduce the spec's figures"]
fn measure_residual_rate() {
    for (name, p_sub, p_dd, frames) in [
        ("substitutions 1e-2", 1e-2, 0.0, 30_000_000u32),
        (
            "substitutions 1e-2 + drops/duplicates 1e-3",
            1e-2,
            1e-3,
            10_000_000,
        ),
    ] {
        let t = measure(frames, 0xC0_4D, p_sub, p_dd);
        eprintln!(
            "{name}: {t:?}\n  undetected per corrupted frame {:.2e} (1 in {:.0}); model {:.2e}",
            t.rate(),
            1.0 / t.rate(),
            model(p_sub)
        );
    }
}
