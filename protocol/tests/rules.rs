//! Protocol 1.1 rules below and beside the CRC: reserved bits, foreign
//! majors, device compatibility, supported rates and the HEADING flag
//! thresholds. Frames are built by hand (`common`), not by the crate.
#![allow(clippy::unwrap_used)]

mod common;

use common::{raw_frame, Payload, SampleFields, T_HEADING, T_SAMPLE, T_STREAM_CONTROL};
use compassd_protocol::{
    DecodeError, Decoder, DeviceInfo, FirmwareVersion, Frame, HeadingFlags, Incompatibility,
    RateSet, Version, PARAM_COUNT, PARAM_SCHEMA_VERSION, RATE_TABLE_HZ,
};

fn decode(bytes: &[u8]) -> (Vec<Result<Frame, DecodeError>>, Decoder) {
    let mut d = Decoder::new();
    let items = d.feed(bytes).collect();
    (items, d)
}

fn heading_payload(flags: u16) -> Vec<u8> {
    Payload::default()
        .u32(1)
        .u32(2)
        .u16(100)
        .u16(0xFFFF)
        .i16(0)
        .i16(0)
        .u16(4800)
        .i16(6000)
        .u16(flags)
        .0
}

#[test]
fn reserved_bits_are_rejected_for_known_minors_and_tolerated_for_newer_ones() {
    let mut sample = SampleFields::example(1);
    sample.status = 0x0010 | 0x0080; // bit 7: reserved
                                     // (what, type, payload, field, reserved bits, header flags)
    type Case = (&'static str, u8, Vec<u8>, &'static str, u16, u8);
    let cases: Vec<Case> = vec![
        (
            "sample",
            T_SAMPLE,
            sample.payload(),
            "SAMPLE status",
            0x0080,
            0,
        ),
        (
            "heading",
            T_HEADING,
            heading_payload(0x0021),
            "HEADING flags",
            0x0020,
            0,
        ),
        (
            "streams",
            T_STREAM_CONTROL,
            Payload::default().u8(1).u8(0x05).u16(50).0,
            "STREAM_CONTROL streams",
            0x04,
            0,
        ),
        (
            "header flags",
            T_SAMPLE,
            SampleFields::example(2).payload(),
            "header flags",
            0x02,
            0x02,
        ),
    ];
    for (what, msg_type, payload, field, bits, flags) in cases {
        for version in [0x10u8, 0x11, 0x12] {
            let bytes = raw_frame(version, msg_type, flags, 9, &payload);
            let (items, d) = decode(&bytes);
            assert_eq!(
                items,
                vec![Err(DecodeError::ReservedBits {
                    msg_type,
                    seq: 9,
                    field,
                    bits
                })],
                "{what} in version {version:#04x}"
            );
            assert_eq!(d.stats().reserved_bits(), 1);
            assert_eq!(d.stats().frames_ok(), 0);
            // Rejected like a false sync: one byte, then the rest is rescanned.
            assert_eq!(
                d.stats().bytes_skipped() + d.buffered_len() as u64,
                bytes.len() as u64
            );
        }
        // A newer minor may define the bit: delivered.
        let bytes = raw_frame(0x13, msg_type, flags, 9, &payload);
        let (items, d) = decode(&bytes);
        assert!(items[0].is_ok(), "{what} in 1.3: {items:?}");
        assert_eq!(d.stats().reserved_bits(), 0);
    }
}

/// Header flag bit 0 (REPLY) is defined from 1.2 on (docs/protocol.md 3.1):
/// reserved, hence rejected, in a 1.0 or 1.1 frame; in a 1.2 frame it makes
/// the header's sequence the request's.
#[test]
fn the_reply_flag_is_defined_in_1_2_only() {
    let payload = Payload::default().u16(12).u8(1).u32(0x4148_0000).0;
    for version in [0x10u8, 0x11] {
        let (items, d) = decode(&raw_frame(version, 0x32, 0x01, 7, &payload));
        assert!(
            matches!(
                items.as_slice(),
                [Err(DecodeError::ReservedBits {
                    field: "header flags",
                    bits: 0x01,
                    ..
                })]
            ),
            "{version:#04x}: {items:?}"
        );
        assert_eq!(d.stats().reserved_bits(), 1);
    }
    let (items, _) = decode(&raw_frame(0x12, 0x32, 0x01, 7, &payload));
    let frame = items[0].clone().unwrap();
    assert!(frame.header.is_reply());
    assert_eq!(frame.header.seq, 7);
    let (items, _) = decode(&raw_frame(0x12, 0x32, 0x00, 7, &payload));
    assert!(!items[0].clone().unwrap().header.is_reply());
}

#[test]
fn a_frame_hidden_behind_a_reserved_bit_rejection_is_still_found() {
    // A CRC-valid "frame" with reserved bits whose payload contains a genuine frame:
    // the one-byte rejection finds it.
    let inner = raw_frame(0x11, T_SAMPLE, 0, 5, &SampleFields::example(5).payload());
    let mut payload = inner.clone();
    payload.extend([0u8; 2]);
    let outer = raw_frame(0x11, 0x7E, 0x40, 4, &payload);
    let (items, _) = decode(&outer);
    assert!(matches!(items[0], Err(DecodeError::ReservedBits { .. })));
    let frames: Vec<_> = items.iter().filter_map(|i| i.as_ref().ok()).collect();
    assert_eq!(frames.len(), 1);
    assert_eq!(frames[0].header.seq, 5);
}

#[test]
fn versions_recognised_are_one_up_to_the_next_major() {
    for byte in 0..=255u8 {
        let v = Version(byte);
        assert_eq!(v.is_recognised(), (1..=2).contains(&v.major()), "{v}");
        assert_eq!(v.is_supported(), v.major() == 1);
    }
    // Major 3: noise; major 2: genuine but foreign.
    let p = [1u8, 2, 3];
    let (items, d) = decode(&raw_frame(0x30, 0x10, 0, 1, &p));
    assert!(matches!(items[0], Err(DecodeError::BadVersion { .. })));
    assert_eq!(d.stats().unsupported_version(), 0);
    let (items, d) = decode(&raw_frame(0x25, 0x10, 0xFF, 1, &p));
    assert_eq!(
        items,
        vec![Err(DecodeError::UnsupportedVersion {
            version: Version::new(2, 5),
            msg_type: 0x10,
            seq: 1
        })]
    );
    assert_eq!(d.stats().unsupported_version(), 1);
    assert_eq!(d.stats().bytes_skipped(), 14);
    // A corrupted 2.0 frame is just a bad CRC.
    let mut bad = raw_frame(0x20, 0x10, 0, 1, &p);
    bad[10] ^= 1;
    let (items, _) = decode(&bad);
    assert!(matches!(items[0], Err(DecodeError::BadCrc { .. })));
}

fn info() -> DeviceInfo {
    DeviceInfo {
        model: DeviceInfo::model_field("AMRC-3"),
        serial: 1,
        firmware: FirmwareVersion {
            major: 1,
            minor: 0,
            patch: 0,
        },
        protocol_version: Version::CURRENT,
        accel_counts_per_ms2: 1670.7,
        mag_counts_per_ut: 100.0,
        param_schema_version: PARAM_SCHEMA_VERSION,
        param_count: PARAM_COUNT as u16,
        supported_rates: Some(RateSet::from_hz(&[50])),
    }
}

#[test]
fn check_compatible_names_the_reason() {
    assert_eq!(info().check_compatible(), Ok(()));
    let old_minor = DeviceInfo {
        protocol_version: Version::new(1, 0),
        supported_rates: None,
        ..info()
    };
    assert_eq!(old_minor.check_compatible(), Ok(()));
    let newer_minor = DeviceInfo {
        protocol_version: Version::new(1, 9),
        ..info()
    };
    assert!(newer_minor.is_compatible());

    let v2 = DeviceInfo {
        protocol_version: Version::new(2, 0),
        ..info()
    };
    assert_eq!(
        v2.check_compatible(),
        Err(Incompatibility::ProtocolMajor {
            device: Version::new(2, 0),
            host: Version::CURRENT
        })
    );
    // Schema 2 (5.6) is known, with its own count; schema 3 is not.
    let schema2 = DeviceInfo {
        param_schema_version: 2,
        ..info()
    };
    assert_eq!(
        schema2.check_compatible(),
        Err(Incompatibility::ParamCount {
            schema: 2,
            device: 26,
            expected: 39
        })
    );
    let schema2 = DeviceInfo {
        param_schema_version: 2,
        param_count: 39,
        ..info()
    };
    assert_eq!(schema2.check_compatible(), Ok(()));
    let schema3 = DeviceInfo {
        param_schema_version: 3,
        ..info()
    };
    assert_eq!(
        schema3.check_compatible(),
        Err(Incompatibility::Schema { device: 3, host: 2 })
    );
    let count27 = DeviceInfo {
        param_count: 27,
        ..info()
    };
    assert_eq!(
        count27.check_compatible(),
        Err(Incompatibility::ParamCount {
            schema: 1,
            device: 27,
            expected: 26
        })
    );
    assert!(!count27.is_compatible());
    assert_eq!(
        count27.check_compatible().unwrap_err().to_string(),
        "the module reports 27 parameters under schema 1, which has 26"
    );
}

#[test]
fn rate_sets() {
    assert_eq!(RATE_TABLE_HZ.len(), 16);
    assert!(RATE_TABLE_HZ.windows(2).all(|w| w[0] < w[1]));
    let r = RateSet::from_hz(&[10, 25, 50, 100, 33]);
    assert_eq!(r, RateSet(0x02A8));
    assert_eq!(r.iter_hz().collect::<Vec<_>>(), vec![10, 25, 50, 100]);
    assert!(r.contains_hz(50) && !r.contains_hz(33) && !r.contains_hz(0));
    assert_eq!(r.nearest(60), Some(50));
    assert_eq!(r.nearest(75), Some(100)); // a tie goes up
    assert_eq!(r.nearest(1), Some(10));
    assert_eq!(r.nearest(5000), Some(100));
    assert_eq!(RateSet(0).nearest(50), None);
    let only50 = info();
    assert_eq!(only50.supports_rate(50), Some(true));
    assert_eq!(only50.supports_rate(100), Some(false));
    let v10 = DeviceInfo {
        supported_rates: None,
        ..info()
    };
    assert_eq!(v10.supports_rate(50), None);
    let empty = DeviceInfo {
        supported_rates: Some(RateSet(0)),
        ..info()
    };
    assert_eq!(empty.supports_rate(50), None, "an empty set says nothing");
}

#[test]
fn heading_flag_thresholds() {
    let g = HeadingFlags::STANDARD_GRAVITY_MS2;
    assert!(!HeadingFlags::accel_dynamic(g + 0.49, 0.0));
    assert!(HeadingFlags::accel_dynamic(g + 0.51, 0.0));
    assert!(HeadingFlags::accel_dynamic(g - 0.51, 0.0));
    assert!(HeadingFlags::accel_dynamic(g, 0.31));
    assert!(!HeadingFlags::accel_dynamic(g, 0.29));
    assert!(!HeadingFlags::tilt_limit(69.9, -69.9));
    assert!(HeadingFlags::tilt_limit(70.1, 0.0));
    assert!(HeadingFlags::tilt_limit(0.0, -70.1));
    assert!(!HeadingFlags::field_anomaly(48.0, 62.0, None));
    assert!(HeadingFlags::field_anomaly(19.0, 62.0, None));
    assert!(HeadingFlags::field_anomaly(71.0, 62.0, None));
    let r = Some((48.0, 62.0));
    assert!(!HeadingFlags::field_anomaly(52.7, 66.9, r));
    assert!(HeadingFlags::field_anomaly(52.9, 62.0, r));
    assert!(HeadingFlags::field_anomaly(48.0, 67.1, r));
    assert_eq!(HeadingFlags::DEFINED, HeadingFlags(0x001F));
}

/// A lone trailing `C0` (docs/protocol.md 2.1 step 1): kept uncounted while it waits; discarded as one
/// skipped byte when the next byte is not `4D`; dropped by the idle flush after `T_idle` on a quiet line;
/// and a sync when its `4D` comes in the next read.
#[test]
fn a_lone_trailing_c0_waits_then_goes_one_byte_at_a_time() {
    use compassd_protocol::{encode, Message, DEFAULT_IDLE_TIMEOUT};
    let t0 = std::time::Instant::now();
    // Quiet line: the idle flush drops it.
    let mut d = Decoder::new();
    assert_eq!(d.handle_bytes(&[0x01, 0xC0], t0).count(), 0);
    assert_eq!((d.stats().bytes_skipped(), d.buffered_len()), (1, 1));
    d.handle_timeout(t0 + DEFAULT_IDLE_TIMEOUT);
    let items: Vec<_> = std::iter::from_fn(|| d.next_frame()).collect();
    assert!(
        matches!(
            items.as_slice(),
            [Err(DecodeError::IdleTimeout { buffered: 1 })]
        ),
        "{items:?}"
    );
    assert_eq!(
        (d.stats().bytes_skipped(), d.stats().idle_flushes()),
        (2, 1)
    );
    assert_eq!(d.buffered_len(), 0);
    // Another byte: discarded as one skipped byte, the frame behind it delivered.
    let mut d = Decoder::new();
    assert_eq!(d.handle_bytes(&[0xC0], t0).count(), 0);
    let frame = encode(&Message::ParamDiscard, 4).unwrap();
    let mut next = vec![0x00];
    next.extend(&frame);
    let items: Vec<_> = d.handle_bytes(&next, t0).collect();
    assert_eq!(items.len(), 1, "{items:?}");
    assert!(items[0].is_ok());
    assert_eq!(d.stats().bytes_skipped(), 2);
    // Its partner in the next read: a sync.
    let mut d = Decoder::new();
    assert_eq!(d.handle_bytes(&frame[..1], t0).count(), 0);
    let items: Vec<_> = d.handle_bytes(&frame[1..], t0).collect();
    assert!(items.len() == 1 && items[0].is_ok(), "{items:?}");
    assert_eq!(d.stats().bytes_skipped(), 0);
}
