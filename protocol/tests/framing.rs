//! Framing, resynchronisation, message layouts and the parameter image,
//! checked against the hand-written builder in `common`.

#![allow(clippy::unwrap_used)]

mod common;

use common::*;
use compassd_protocol::{
    crc32c as crate_crc32c, encode, encode_into, frame_crc, Ack, CommitDone, DecodeError, Decoder,
    DeviceError, DeviceInfo, EncodeError, ErrorCode, FactoryReset, FirmwareVersion, Frame, Heading,
    HeadingFlags, Message, MessageType, Nak, ParamBank, ParamCommit, ParamGet, ParamId, ParamImage,
    ParamSet, ParamValue, RateSet, Sample, SampleStatus, Status, StreamCommand, StreamControl,
    StreamSet, Version, MAX_FRAME_LEN, MAX_PAYLOAD_LEN, PARAM_COUNT, PARAM_IMAGE_LEN, PARAM_SCHEMA,
};

fn decode_all(bytes: &[u8]) -> (Vec<Result<Frame, DecodeError>>, Decoder) {
    let mut decoder = Decoder::new();
    let items = decoder.feed(bytes).collect();
    (items, decoder)
}

fn messages(items: &[Result<Frame, DecodeError>]) -> Vec<Message> {
    items
        .iter()
        .filter_map(|r| r.as_ref().ok().map(|f| f.message.clone()))
        .collect()
}

fn sample_message(f: &SampleFields) -> Message {
    Message::Sample(Sample {
        timestamp_us: f.timestamp_us,
        counter: f.counter,
        accel_raw: f.accel,
        mag_set_raw: f.set,
        mag_reset_raw: f.reset,
        temperature_raw: f.temperature,
        status: SampleStatus(f.status),
    })
}

#[test]
fn crcs_match_catalogue_check_values() {
    assert_eq!(crc16_xmodem(b"123456789"), 0x31C3);
    assert_eq!(frame_crc(b"123456789"), 0x31C3);
    assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    assert_eq!(crate_crc32c(b"123456789"), 0xE306_9283);
}

/// Each message type laid out by hand from the spec, decoded by the crate
/// and re-encoded by the crate to the very same bytes.
#[test]
fn every_message_type_matches_hand_written_layout() {
    let model = *b"AMRC-3\0\0\0\0\0\0\0\0\0\0";
    let cases: Vec<(u8, Vec<u8>, Message)> = vec![
        (
            T_ACK,
            Payload::default().u8(0x30).u16(0x1234).0,
            Message::Ack(Ack {
                msg_type: 0x30,
                seq: 0x1234,
            }),
        ),
        (
            T_NAK,
            Payload::default().u8(0x33).u16(7).u8(7).0,
            Message::Nak(Nak {
                msg_type: 0x33,
                seq: 7,
                code: ErrorCode::CrcMismatch,
            }),
        ),
        (T_DEVICE_INFO_REQUEST, vec![], Message::DeviceInfoRequest),
        (
            T_DEVICE_INFO,
            Payload::default()
                .bytes(&model)
                .u32(0xDEAD_BEEF)
                .u8(1)
                .u8(2)
                .u8(3)
                .u8(0x10)
                .f32(1670.7)
                .f32(100.0)
                .u16(1)
                .u16(26)
                .0,
            Message::DeviceInfo(DeviceInfo {
                model,
                serial: 0xDEAD_BEEF,
                firmware: FirmwareVersion {
                    major: 1,
                    minor: 2,
                    patch: 3,
                },
                protocol_version: Version::new(1, 0),
                accel_counts_per_ms2: 1670.7,
                mag_counts_per_ut: 100.0,
                param_schema_version: 1,
                param_count: 26,
                supported_rates: None,
            }),
        ),
        (
            T_DEVICE_INFO,
            Payload::default()
                .bytes(&model)
                .u32(0xDEAD_BEEF)
                .u8(1)
                .u8(2)
                .u8(3)
                .u8(0x11)
                .f32(1670.7)
                .f32(100.0)
                .u16(1)
                .u16(26)
                .u16(0b0000_0010_1000_0000) // 50 and 100 Hz (bits 7 and 9)
                .0,
            Message::DeviceInfo(DeviceInfo {
                model,
                serial: 0xDEAD_BEEF,
                firmware: FirmwareVersion {
                    major: 1,
                    minor: 2,
                    patch: 3,
                },
                protocol_version: Version::new(1, 1),
                accel_counts_per_ms2: 1670.7,
                mag_counts_per_ut: 100.0,
                param_schema_version: 1,
                param_count: 26,
                supported_rates: Some(RateSet::from_hz(&[50, 100])),
            }),
        ),
        (
            T_STREAM_CONTROL,
            Payload::default().u8(1).u8(3).u16(50).0,
            Message::StreamControl(StreamControl {
                command: StreamCommand::Start,
                streams: StreamSet::SAMPLE | StreamSet::HEADING,
                rate_hz: 50,
            }),
        ),
        (
            T_PARAM_SET,
            Payload::default().u16(12).f32(-3.5).0,
            Message::ParamSet(ParamSet::new(ParamId::MAG_BIAS_X, -3.5)),
        ),
        (
            T_PARAM_GET,
            Payload::default().u16(24).u8(1).0,
            Message::ParamGet(ParamGet {
                id: ParamId::DECLINATION_DEG,
                bank: ParamBank::Committed,
            }),
        ),
        (
            T_PARAM_VALUE,
            Payload::default().u16(25).u8(0).u32(0xFFFF_FFFF).0,
            Message::ParamValue(ParamValue {
                id: ParamId::CALIBRATION_ID,
                bank: ParamBank::Staged,
                value_bits: 0xFFFF_FFFF,
            }),
        ),
        (
            T_PARAM_COMMIT,
            Payload::default().u32(0x0102_0304).0,
            Message::ParamCommit(ParamCommit {
                image_crc: 0x0102_0304,
            }),
        ),
        (
            T_COMMIT_DONE,
            Payload::default().u8(9).u32(0xA0B0_C0D0).0,
            Message::CommitDone(CommitDone {
                status: ErrorCode::StorageFailure,
                stored_crc: 0xA0B0_C0D0,
            }),
        ),
        (T_PARAM_DISCARD, vec![], Message::ParamDiscard),
        (
            T_FACTORY_RESET,
            b"FRST".to_vec(),
            Message::FactoryReset(FactoryReset::confirmed()),
        ),
        (
            T_SAMPLE,
            SampleFields::example(3).payload(),
            sample_message(&SampleFields::example(3)),
        ),
        (
            T_HEADING,
            Payload::default()
                .u32(1_000_000)
                .u32(100)
                .u16(35_999)
                .u16(0xFFFF)
                .i16(-18_000)
                .i16(9_000)
                .u16(4_873)
                .i16(-6_210)
                .u16(0x0009)
                .0,
            Message::Heading(Heading {
                timestamp_us: 1_000_000,
                counter: 100,
                heading_raw: 35_999,
                true_heading_raw: 0xFFFF,
                roll_raw: -18_000,
                pitch_raw: 9_000,
                field_raw: 4_873,
                dip_raw: -6_210,
                flags: HeadingFlags::HEADING_VALID | HeadingFlags::CALIBRATION_VALID,
            }),
        ),
        (
            T_STATUS,
            Payload::default()
                .u8(3)
                .u32(86_400)
                .u32(10)
                .u32(2)
                .u32(1)
                .u32(0)
                .0,
            Message::Status(Status {
                error: DeviceError::ParamStoreCorrupt,
                uptime_s: 86_400,
                rx_frames_ok: 10,
                rx_bad_crc: 2,
                rx_framing_errors: 1,
                samples_dropped: 0,
            }),
        ),
        (0x51, Vec::new(), Message::StatusRequest),
    ];
    assert_eq!(
        cases.len(),
        MessageType::ALL.len() + 1,
        "one case per message type, two for DEVICE_INFO (1.0 and 1.1)"
    );
    for (i, (msg_type, payload, expected)) in cases.into_iter().enumerate() {
        let known = MessageType::from_u8(msg_type).unwrap();
        // The minimum, or DEVICE_INFO's 1.1 length with `supported_rates`.
        let full = match known {
            MessageType::DeviceInfo => DeviceInfo::WIRE_LEN_V1_1,
            _ => known.wire_len(),
        };
        assert!(
            payload.len() == known.wire_len() || payload.len() == full,
            "{known:?} wire length"
        );
        let bytes = frame(msg_type, i as u16, &payload);
        let (items, decoder) = decode_all(&bytes);
        assert_eq!(items.len(), 1, "{known:?}");
        let frame = items[0].clone().unwrap();
        assert_eq!(frame.message, expected, "{known:?}");
        assert_eq!(frame.header.seq, i as u16);
        assert_eq!(frame.header.msg_type, msg_type);
        assert_eq!(
            encode(&expected, i as u16).unwrap(),
            bytes,
            "{known:?} re-encode"
        );
        assert_eq!(decoder.stats().frames_ok(), 1);
        assert_eq!(decoder.stats().errors(), 0);
    }
}

#[test]
fn scaled_accessors() {
    let s = match sample_message(&SampleFields::example(1)) {
        Message::Sample(s) => s,
        _ => unreachable!(),
    };
    assert!((s.temperature_c() - 23.45).abs() < 1e-9);
    assert_eq!(s.mag_raw(), [1150.0, -850.0, 2000.0]);
    assert_eq!(s.mag_offset_raw(), [50.0, 50.0, 100.0]);
    let h = Heading {
        timestamp_us: 0,
        counter: 0,
        heading_raw: 12_345,
        true_heading_raw: 0xFFFF,
        roll_raw: -150,
        pitch_raw: 225,
        field_raw: 4_873,
        dip_raw: 6_210,
        flags: HeadingFlags::EMPTY,
    };
    assert!((h.heading_deg() - 123.45).abs() < 1e-9);
    assert_eq!(h.true_heading_deg(), None);
    assert!((h.roll_deg() + 1.5).abs() < 1e-9);
    assert!((h.pitch_deg() - 2.25).abs() < 1e-9);
    assert!((h.field_ut() - 48.73).abs() < 1e-9);
    assert!((h.dip_deg() - 62.10).abs() < 1e-9);
    let info = DeviceInfo {
        model: DeviceInfo::model_field("AMRC-3"),
        serial: 0,
        firmware: FirmwareVersion {
            major: 0,
            minor: 0,
            patch: 0,
        },
        protocol_version: Version::CURRENT,
        accel_counts_per_ms2: 1.0,
        mag_counts_per_ut: 1.0,
        param_schema_version: 1,
        param_count: 26,
        supported_rates: None,
    };
    assert_eq!(info.model_str(), Some("AMRC-3"));
    assert!(info.is_compatible());
    assert!(!DeviceInfo {
        protocol_version: Version::new(2, 0),
        ..info
    }
    .is_compatible());
    assert!(!DeviceInfo {
        param_schema_version: 2,
        ..info
    }
    .is_compatible());
}

fn mixed_stream() -> (Vec<u8>, Vec<Message>) {
    let mut bytes = Vec::new();
    let mut expected = Vec::new();
    for counter in 0..3 {
        let f = SampleFields::example(counter);
        bytes.extend(f.frame());
        expected.push(sample_message(&f));
    }
    bytes.extend(frame(T_ACK, 9, &Payload::default().u8(0x20).u16(4).0));
    expected.push(Message::Ack(Ack {
        msg_type: 0x20,
        seq: 4,
    }));
    bytes.extend(frame(T_PARAM_DISCARD, 10, &[]));
    expected.push(Message::ParamDiscard);
    (bytes, expected)
}

#[test]
fn every_chunk_size_yields_the_same_frames() {
    let (bytes, expected) = mixed_stream();
    for chunk in 1..=bytes.len() {
        let mut decoder = Decoder::new();
        let mut items = Vec::new();
        for piece in bytes.chunks(chunk) {
            items.extend(decoder.feed(piece));
        }
        assert!(items.iter().all(Result::is_ok), "chunk {chunk}: {items:?}");
        assert_eq!(messages(&items), expected, "chunk size {chunk}");
        assert_eq!(decoder.buffered_len(), 0);
    }
}

#[test]
fn push_and_next_frame_api_with_partial_input() {
    let bytes = SampleFields::example(5).frame();
    let mut decoder = Decoder::new();
    assert_eq!(decoder.push(&bytes[..10]), 10);
    assert!(
        decoder.next_frame().is_none(),
        "partial input is not an error"
    );
    assert_eq!(decoder.push(&bytes[10..]), bytes.len() - 10);
    assert!(decoder.next_frame().unwrap().is_ok());
    assert!(decoder.next_frame().is_none());
    assert_eq!(decoder.stats().errors(), 0);
}

#[test]
fn garbage_between_frames_is_skipped_and_counted() {
    let garbage: Vec<u8> = (0u8..=255).filter(|b| *b != 0xC0).collect();
    let (frames, expected) = mixed_stream();
    let mut bytes = garbage.clone();
    bytes.extend(&frames);
    bytes.extend(&garbage);
    bytes.extend(&frames);
    bytes.extend([0x4D, 0xC0]); // lone sync byte at the end: kept, not counted yet
    let (items, decoder) = decode_all(&bytes);
    assert!(items.iter().all(Result::is_ok));
    let mut twice = expected.clone();
    twice.extend(expected);
    assert_eq!(messages(&items), twice);
    assert_eq!(
        decoder.stats().bytes_skipped(),
        2 * garbage.len() as u64 + 1
    );
    assert_eq!(decoder.buffered_len(), 1);
}

#[test]
fn false_sync_in_garbage_does_not_hide_a_frame() {
    // Garbage that looks like a frame start with a plausible length, then a
    // real frame well inside that claimed length.
    let real = SampleFields::example(7).frame();
    let mut bytes = vec![0xC0, 0x4D, 0x10, 0x40, 0x00, 0x00, 0x00, 0x40, 0x00, 0x55];
    bytes.extend(&real);
    bytes.extend(vec![0x11; 80]);
    let (items, decoder) = decode_all(&bytes);
    assert!(
        matches!(items[0], Err(DecodeError::BadCrc { .. })),
        "{items:?}"
    );
    assert_eq!(
        messages(&items),
        vec![sample_message(&SampleFields::example(7))]
    );
    assert_eq!(decoder.stats().bad_crc(), 1);
    assert_eq!(decoder.stats().frames_ok(), 1);
}

#[test]
fn frame_embedded_in_a_corrupted_frame_is_recovered() {
    // A long frame whose payload was overwritten by a complete valid frame
    // (e.g. the sender was reset mid-frame): the outer CRC fails, the inner
    // frame must still come out.
    let inner = SampleFields::example(9).frame();
    let mut outer = frame(0x7E, 1, &[0x22; 100]);
    outer[20..20 + inner.len()].copy_from_slice(&inner);
    let trailer = frame(T_PARAM_DISCARD, 2, &[]);
    let mut bytes = outer;
    bytes.extend(&trailer);
    let (items, decoder) = decode_all(&bytes);
    assert!(
        matches!(items[0], Err(DecodeError::BadCrc { .. })),
        "{items:?}"
    );
    assert_eq!(
        messages(&items),
        vec![
            sample_message(&SampleFields::example(9)),
            Message::ParamDiscard
        ]
    );
    assert_eq!(decoder.stats().bad_crc(), 1);
    assert_eq!(decoder.stats().frames_ok(), 2);
}

#[test]
fn truncated_frame_followed_by_frames_loses_only_itself() {
    let first = SampleFields::example(1).frame();
    let (rest, expected) = mixed_stream();
    let mut bytes = first[..first.len() - 5].to_vec();
    bytes.extend(&rest);
    let (items, decoder) = decode_all(&bytes);
    assert_eq!(messages(&items), expected);
    assert_eq!(decoder.stats().bad_crc(), 1);
}

#[test]
fn oversize_length_is_rejected_from_the_header_alone() {
    for len in [MAX_PAYLOAD_LEN as u16 + 1, 0x8000, 0xFFFF] {
        let mut header = vec![0xC0, 0x4D, 0x10, 0x40, 0x00, 0x00, 0x00];
        header.extend(len.to_le_bytes());
        let mut decoder = Decoder::new();
        decoder.push(&header);
        assert_eq!(
            decoder.next_frame(),
            Some(Err(DecodeError::PayloadTooLong {
                len: usize::from(len)
            }))
        );
        assert!(
            decoder.buffered_len() < header.len(),
            "nothing waits for the payload"
        );
        assert_eq!(decoder.stats().payload_too_long(), 1);
        // and the stream goes on
        let next = SampleFields::example(2).frame();
        let items: Vec<_> = decoder.feed(&next).collect();
        assert_eq!(
            messages(&items),
            vec![sample_message(&SampleFields::example(2))]
        );
    }
}

#[test]
fn maximum_payload_is_accepted() {
    let payload = vec![0xA5; MAX_PAYLOAD_LEN];
    let bytes = frame(0x7F, 3, &payload);
    assert_eq!(bytes.len(), MAX_FRAME_LEN);
    let (items, decoder) = decode_all(&bytes);
    assert_eq!(
        messages(&items),
        vec![Message::Unknown {
            msg_type: 0x7F,
            payload
        }]
    );
    assert_eq!(decoder.stats().unknown_type(), 1);
}

#[test]
fn well_formed_frame_of_another_major_is_surfaced_with_its_type_and_sequence() {
    let sample = SampleFields::example(4);
    let mut bytes = raw_frame(0x20, T_SAMPLE, 0, 1, &sample.payload());
    bytes.extend(raw_frame(0x00, T_DEVICE_INFO_REQUEST, 0x80, 2, &[]));
    bytes.extend(raw_frame(0x1F, T_SAMPLE, 0, 3, &sample.payload())); // minor 15: fine
    let (items, decoder) = decode_all(&bytes);
    assert_eq!(
        items[0],
        Err(DecodeError::UnsupportedVersion {
            version: Version(0x20),
            msg_type: T_SAMPLE,
            seq: 1,
        })
    );
    // Major 0 is never assigned: noise, rejected from the header alone.
    assert_eq!(
        items[1],
        Err(DecodeError::BadVersion {
            version: Version(0x00)
        })
    );
    assert_eq!(decoder.stats().unsupported_version(), 1);
    assert_eq!(decoder.stats().bad_version(), 1);
    assert_eq!(decoder.stats().bad_crc(), 0);
    assert_eq!(messages(&items), vec![sample_message(&sample)]);
    let ok = items.iter().find_map(|r| r.as_ref().ok()).unwrap();
    assert_eq!(ok.header.version, Version::new(1, 15));
}

#[test]
fn unknown_type_unknown_flags_and_trailing_bytes_are_tolerated() {
    let sample = SampleFields::example(6);
    let mut longer = sample.payload();
    longer.extend([1, 2, 3, 4]);
    let mut bytes = raw_frame(0x10, 0x7E, 0, 1, &[9, 8, 7]);
    // Flags are reserved up to 1.2 (but bit 0 in 1.2), yet a 1.3 sender may define them.
    bytes.extend(raw_frame(0x13, T_SAMPLE, 0xFF, 2, &sample.payload()));
    bytes.extend(frame(T_SAMPLE, 3, &longer));
    let (items, decoder) = decode_all(&bytes);
    let frames: Vec<Frame> = items.into_iter().map(Result::unwrap).collect();
    assert_eq!(
        frames[0].message,
        Message::Unknown {
            msg_type: 0x7E,
            payload: vec![9, 8, 7]
        }
    );
    assert_eq!(frames[1].header.flags, 0xFF);
    assert_eq!(frames[1].message, sample_message(&sample));
    assert_eq!(frames[2].message, sample_message(&sample));
    assert_eq!(decoder.stats().frames_ok(), 3);
    assert_eq!(decoder.stats().unknown_type(), 1);
}

#[test]
fn short_payload_for_known_type_is_an_error_item() {
    let sample = SampleFields::example(6);
    let payload = sample.payload();
    let mut bytes = frame(T_SAMPLE, 1, &payload[..payload.len() - 1]);
    bytes.extend(frame(T_PARAM_SET, 2, &[0, 0, 0]));
    bytes.extend(sample.frame());
    let (items, decoder) = decode_all(&bytes);
    assert_eq!(
        items[0],
        Err(DecodeError::PayloadTooShort {
            msg_type: T_SAMPLE,
            seq: 1,
            len: 29,
            expected: 30
        })
    );
    assert_eq!(
        items[1],
        Err(DecodeError::PayloadTooShort {
            msg_type: T_PARAM_SET,
            seq: 2,
            len: 3,
            expected: 6
        })
    );
    assert_eq!(messages(&items), vec![sample_message(&sample)]);
    assert_eq!(decoder.stats().payload_too_short(), 2);
}

#[test]
fn counters_match_injected_faults() {
    let good = SampleFields::example(11).frame();
    // Precondition: no false sync inside the frame, so each corrupted copy
    // yields exactly one error.
    assert!(!good[1..].windows(2).any(|w| w == [0xC0, 0x4D]));
    let mut bad_crc = good.clone();
    let last = bad_crc.len() - 1;
    bad_crc[last] ^= 0x01;
    let oversize = [0xC0, 0x4D, 0x10, 0x40, 0, 0, 0, 0x01, 0x02];
    let bad_version = raw_frame(0x30, T_SAMPLE, 0, 0, &SampleFields::example(11).payload());
    let short = frame(T_HEADING, 0, &[0; 4]);
    let garbage = [0x01, 0x02, 0x03];

    let mut bytes = Vec::new();
    let mut injected = [0u64; 6]; // good, crc, oversize, version, short, garbage bytes
    for i in 0..200usize {
        match i % 7 {
            0..=2 => {
                bytes.extend(&good);
                injected[0] += 1;
            }
            3 => {
                bytes.extend(&bad_crc);
                injected[1] += 1;
            }
            4 => {
                bytes.extend(oversize);
                injected[2] += 1;
            }
            5 => {
                bytes.extend(&bad_version);
                injected[3] += 1;
            }
            _ => {
                bytes.extend(&short);
                bytes.extend(garbage);
                injected[4] += 1;
                injected[5] += garbage.len() as u64;
            }
        }
    }
    let mut decoder = Decoder::new();
    let mut oks = 0u64;
    let mut errs = 0u64;
    for chunk in bytes.chunks(37) {
        for item in decoder.feed(chunk) {
            if item.is_ok() {
                oks += 1;
            } else {
                errs += 1;
            }
        }
    }
    let s = decoder.stats();
    assert_eq!(s.frames_ok(), injected[0]);
    assert_eq!(oks, injected[0]);
    assert_eq!(s.bad_crc(), injected[1]);
    assert_eq!(s.payload_too_long(), injected[2]);
    assert_eq!(s.bad_version(), injected[3]); // major 3: beyond the next one, so noise
    assert_eq!(s.payload_too_short(), injected[4]);
    assert_eq!(s.errors(), errs);
    // Every byte not in a yielded frame is counted as skipped.
    let rejected_bytes = injected[1] * bad_crc.len() as u64
        + injected[2] * oversize.len() as u64
        + injected[3] * bad_version.len() as u64
        + injected[4] * short.len() as u64
        + injected[5];
    assert_eq!(s.bytes_skipped(), rejected_bytes);
}

#[test]
fn memory_stays_bounded_on_endless_garbage() {
    let garbage: Vec<u8> = (0..1_000_000u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    let mut decoder = Decoder::new();
    let mut max_buffered = 0;
    for chunk in garbage.chunks(4096) {
        for _ in decoder.feed(chunk) {}
        max_buffered = max_buffered.max(decoder.buffered_len());
    }
    assert!(max_buffered <= 2 * MAX_FRAME_LEN);
    let s = decoder.stats();
    assert_eq!(
        s.bytes_skipped() + decoder.buffered_len() as u64,
        garbage.len() as u64
    );
}

#[test]
fn push_never_overfills() {
    let mut decoder = Decoder::new();
    let big = vec![0xC0; 10_000];
    let taken = decoder.push(&big);
    assert!(taken <= 2 * MAX_FRAME_LEN);
    assert_eq!(decoder.push(&big), 0, "full until next_frame runs");
    assert!(decoder.next_frame().is_none());
    assert!(decoder.push(&big) > 0);
}

#[test]
fn encoder_rejects_oversize_unknown_payload_and_leaves_buffer_alone() {
    let mut out = vec![1, 2, 3];
    let msg = Message::Unknown {
        msg_type: 0x7F,
        payload: vec![0; MAX_PAYLOAD_LEN + 1],
    };
    assert_eq!(
        encode_into(&msg, 0, &mut out),
        Err(EncodeError::PayloadTooLong {
            len: MAX_PAYLOAD_LEN + 1
        })
    );
    assert_eq!(out, vec![1, 2, 3]);
}

#[test]
fn relayed_frame_keeps_its_header() {
    let bytes = raw_frame(0x13, T_PARAM_DISCARD, 0x80, 77, &[]);
    let (items, _) = decode_all(&bytes);
    let frame = items[0].clone().unwrap();
    assert_eq!(frame.to_bytes().unwrap(), bytes);
    assert_eq!(
        Frame::new(77, Message::ParamDiscard).to_bytes().unwrap(),
        frame_current(77)
    );
}

fn frame_current(seq: u16) -> Vec<u8> {
    frame(T_PARAM_DISCARD, seq, &[])
}

#[test]
fn parameter_image_layout_and_crc() {
    let mut image = ParamImage::factory(1670.7, 100.0);
    let bytes = image.to_bytes();
    assert_eq!(bytes.len(), PARAM_IMAGE_LEN);
    assert_eq!(PARAM_IMAGE_LEN, 4 * PARAM_COUNT);
    // slot 7 = accel_matrix_11 = 1/1670.7
    assert_eq!(bytes[28..32], (1.0f32 / 1670.7).to_le_bytes());
    assert_eq!(bytes[0..4], [0, 0, 0, 0]);
    assert_eq!(bytes[96..100], f32::NAN.to_le_bytes()); // declination unknown
    assert_eq!(image.crc32c(), crc32c(&bytes));
    assert_eq!(ParamImage::from_bytes(&bytes), image);

    image.set_calibration_id(0x1234_5678);
    assert_eq!(image.to_bytes()[100..104], 0x1234_5678u32.to_le_bytes());
    assert_eq!(image.calibration_id(), 0x1234_5678);
    assert_eq!(image.declination_deg(), None);
    image.set(ParamId::DECLINATION_DEG, 4.25).unwrap();
    assert_eq!(image.declination_deg(), Some(4.25));

    assert_eq!(image.set(ParamId(26), 0.0), Err(ErrorCode::UnknownParam));
    assert_eq!(
        image.set(ParamId::MAG_BIAS_X, f32::NAN),
        Err(ErrorCode::OutOfRange)
    );
    assert_eq!(
        image.set(ParamId::mag_matrix(2, 2), 1.0e4),
        Err(ErrorCode::OutOfRange)
    );
    assert_eq!(
        image.set(ParamId::DECLINATION_DEG, 181.0),
        Err(ErrorCode::OutOfRange)
    );
    assert!(image.set(ParamId::DECLINATION_DEG, f32::NAN).is_ok());
    assert!(image.set_bits(ParamId::CALIBRATION_ID, 0x7FC0_0001).is_ok());

    for (i, info) in PARAM_SCHEMA.iter().enumerate() {
        assert_eq!(usize::from(info.id.0), i);
    }
    assert_eq!(ParamId::accel_matrix(2, 2), ParamId(11));
    assert_eq!(ParamId::mag_bias(2), ParamId(14));
}

#[test]
fn correction_model() {
    let mut image = ParamImage::factory(1000.0, 100.0);
    image.set(ParamId::mag_bias(0), 50.0).unwrap();
    image.set(ParamId::accel_bias(2), 100.0).unwrap();
    let a = image.correct_accel([1000, -2000, 9900]);
    assert!((a[0] - 1.0).abs() < 1e-6 && (a[1] + 2.0).abs() < 1e-6 && (a[2] - 9.8).abs() < 1e-5);
    // (set - reset)/2 = [1100, -900, 2000]; minus bias [50, 0, 0]; / 100
    let m = image.correct_mag([1200, -800, 2100], [-1000, 1000, -1900]);
    assert!((m[0] - 10.5).abs() < 1e-6 && (m[1] + 9.0).abs() < 1e-6 && (m[2] - 20.0).abs() < 1e-6);
}

#[cfg(feature = "codec")]
mod codec {
    use super::*;
    use bytes::BytesMut;
    use compassd_protocol::FrameCodec;
    use tokio_util::codec::{Decoder as _, Encoder as _};

    #[test]
    fn errors_are_items_and_the_stream_survives() {
        let mut corrupt = SampleFields::example(1).frame();
        corrupt[12] ^= 0xFF;
        let mut src = BytesMut::new();
        src.extend_from_slice(&corrupt);
        src.extend_from_slice(&SampleFields::example(2).frame());
        let mut codec = FrameCodec::new();
        assert!(matches!(
            codec.decode(&mut src),
            Ok(Some(Err(DecodeError::BadCrc { .. })))
        ));
        assert!(matches!(codec.decode(&mut src), Ok(Some(Ok(_)))));
        assert!(matches!(codec.decode(&mut src), Ok(None)));
        assert!(src.is_empty());
        assert_eq!(codec.stats().bad_crc(), 1);

        let mut dst = BytesMut::new();
        let frame = Frame::new(2, sample_message(&SampleFields::example(2)));
        codec.encode(&frame, &mut dst).unwrap();
        assert_eq!(&dst[..], &SampleFields::example(2).frame()[..]);
    }
}

#[test]
fn message_type_codes_round_trip() {
    for t in MessageType::ALL {
        assert_eq!(MessageType::from_u8(t as u8), Some(t));
    }
    let known = (0..=255u8)
        .filter(|c| MessageType::from_u8(*c).is_some())
        .count();
    assert_eq!(known, MessageType::ALL.len());
}

#[test]
fn hid_reports_reassemble_by_concatenation() {
    use compassd_protocol::{
        hid_report_stream_bytes, hid_reports, HID_REPORT_ID_IN, HID_REPORT_LEN,
    };
    let (stream, expected) = mixed_stream();
    let reports = hid_reports(HID_REPORT_ID_IN, &stream);
    assert_eq!(reports.len(), stream.len().div_ceil(62));
    let mut decoder = Decoder::new();
    let mut items = Vec::new();
    for report in &reports {
        assert_eq!(report.len(), HID_REPORT_LEN);
        assert_eq!(report[0], HID_REPORT_ID_IN);
        // Layout by hand: byte 1 is the length, the rest follows.
        let k = usize::from(report[1]);
        assert!(k <= 62);
        assert_eq!(hid_report_stream_bytes(report), Some(&report[2..2 + k]));
        items.extend(decoder.feed(hid_report_stream_bytes(report).unwrap()));
    }
    assert_eq!(messages(&items), expected);
    let mut bad = reports[0];
    bad[1] = 63;
    assert_eq!(hid_report_stream_bytes(&bad), None);
    assert_eq!(hid_report_stream_bytes(&[1]), None);
    assert!(hid_reports(1, &[]).is_empty());
}
