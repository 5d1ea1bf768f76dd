//! Property tests: round trips of every message type, and the decoder's
//! behaviour on arbitrary garbage, chunking and corruption.

#![allow(clippy::unwrap_used)]

mod common;

use compassd_protocol::ParamSet;
use compassd_protocol::{
    encode, Ack, CommitDone, Decoder, DeviceError, DeviceInfo, ErrorCode, FactoryReset,
    FirmwareVersion, Frame, Heading, HeadingFlags, Message, MessageType, Nak, ParamBank,
    ParamCommit, ParamGet, ParamId, ParamValue, RateSet, Sample, SampleStatus, Status,
    StreamCommand, StreamControl, StreamSet, Version, MAX_FRAME_LEN, MAX_PAYLOAD_LEN,
};
use proptest::prelude::*;
use proptest::strategy::Union;

fn finite_f32() -> impl Strategy<Value = f32> {
    prop::num::f32::NORMAL | prop::num::f32::ZERO | prop::num::f32::SUBNORMAL
}

fn triad() -> impl Strategy<Value = [i16; 3]> {
    prop::array::uniform3(any::<i16>())
}

fn message() -> impl Strategy<Value = Message> {
    let error_code = any::<u8>().prop_map(ErrorCode::from_u8);
    Union::new(vec![
        (any::<u8>(), any::<u16>())
            .prop_map(|(msg_type, seq)| Message::Ack(Ack { msg_type, seq }))
            .boxed(),
        (any::<u8>(), any::<u16>(), error_code.clone())
            .prop_map(|(msg_type, seq, code)| {
                Message::Nak(Nak {
                    msg_type,
                    seq,
                    code,
                })
            })
            .boxed(),
        Just(Message::DeviceInfoRequest).boxed(),
        (
            prop::array::uniform16(any::<u8>()),
            any::<u32>(),
            prop::array::uniform3(any::<u8>()),
            any::<u8>(),
            finite_f32(),
            finite_f32(),
            any::<u16>(),
            any::<u16>(),
            any::<Option<u16>>(),
        )
            .prop_map(|(model, serial, fw, pv, acc, mag, schema, count, rates)| {
                Message::DeviceInfo(DeviceInfo {
                    model,
                    serial,
                    firmware: FirmwareVersion {
                        major: fw[0],
                        minor: fw[1],
                        patch: fw[2],
                    },
                    protocol_version: Version(pv),
                    accel_counts_per_ms2: acc,
                    mag_counts_per_ut: mag,
                    param_schema_version: schema,
                    param_count: count,
                    supported_rates: rates.map(RateSet),
                })
            })
            .boxed(),
        (any::<u8>(), any::<u8>(), any::<u16>())
            .prop_map(|(c, s, rate_hz)| {
                Message::StreamControl(StreamControl {
                    command: StreamCommand::from_u8(c),
                    streams: StreamSet(s & StreamSet::DEFINED.0),
                    rate_hz,
                })
            })
            .boxed(),
        (any::<u16>(), any::<u32>())
            .prop_map(|(id, value_bits)| {
                Message::ParamSet(ParamSet {
                    id: ParamId(id),
                    value_bits,
                })
            })
            .boxed(),
        (any::<u16>(), any::<u8>())
            .prop_map(|(id, b)| {
                Message::ParamGet(ParamGet {
                    id: ParamId(id),
                    bank: ParamBank::from_u8(b),
                })
            })
            .boxed(),
        (any::<u16>(), any::<u8>(), any::<u32>())
            .prop_map(|(id, b, value_bits)| {
                Message::ParamValue(ParamValue {
                    id: ParamId(id),
                    bank: ParamBank::from_u8(b),
                    value_bits,
                })
            })
            .boxed(),
        any::<u32>()
            .prop_map(|image_crc| Message::ParamCommit(ParamCommit { image_crc }))
            .boxed(),
        (error_code, any::<u32>())
            .prop_map(|(status, stored_crc)| Message::CommitDone(CommitDone { status, stored_crc }))
            .boxed(),
        Just(Message::ParamDiscard).boxed(),
        any::<u32>()
            .prop_map(|key| Message::FactoryReset(FactoryReset { key }))
            .boxed(),
        (
            any::<u32>(),
            any::<u32>(),
            triad(),
            triad(),
            triad(),
            any::<i16>(),
            any::<u16>(),
        )
            .prop_map(|(timestamp_us, counter, accel, set, reset, temp, status)| {
                Message::Sample(Sample {
                    timestamp_us,
                    counter,
                    accel_raw: accel,
                    mag_set_raw: set,
                    mag_reset_raw: reset,
                    temperature_raw: temp,
                    status: SampleStatus(status & SampleStatus::DEFINED.0),
                })
            })
            .boxed(),
        (
            any::<u32>(),
            any::<u32>(),
            any::<u16>(),
            any::<u16>(),
            any::<i16>(),
            any::<i16>(),
            any::<u16>(),
            any::<i16>(),
            any::<u16>(),
        )
            .prop_map(|(t, c, h, th, r, p, f, d, fl)| {
                Message::Heading(Heading {
                    timestamp_us: t,
                    counter: c,
                    heading_raw: h,
                    true_heading_raw: th,
                    roll_raw: r,
                    pitch_raw: p,
                    field_raw: f,
                    dip_raw: d,
                    flags: HeadingFlags(fl & HeadingFlags::DEFINED.0),
                })
            })
            .boxed(),
        (any::<u8>(), prop::array::uniform5(any::<u32>()))
            .prop_map(|(e, n)| {
                Message::Status(Status {
                    error: DeviceError::from_u8(e),
                    uptime_s: n[0],
                    rx_frames_ok: n[1],
                    rx_bad_crc: n[2],
                    rx_framing_errors: n[3],
                    samples_dropped: n[4],
                })
            })
            .boxed(),
        (
            any::<u8>().prop_filter("unknown type", |t| MessageType::from_u8(*t).is_none()),
            prop::collection::vec(any::<u8>(), 0..=MAX_PAYLOAD_LEN),
        )
            .prop_map(|(msg_type, payload)| Message::Unknown { msg_type, payload })
            .boxed(),
    ])
}

fn decode_everything(decoder: &mut Decoder, bytes: &[u8], chunk: usize) -> Vec<Frame> {
    let mut frames = Vec::new();
    for piece in bytes.chunks(chunk.max(1)) {
        frames.extend(decoder.feed(piece).filter_map(Result::ok));
    }
    frames
}

proptest! {
    #[test]
    fn every_message_round_trips(msg in message(), seq in any::<u16>(), chunk in 1usize..64) {
        let bytes = encode(&msg, seq).unwrap();
        // Independent CRC over what the encoder produced.
        let n = bytes.len();
        prop_assert_eq!(
            common::crc16_xmodem(&bytes[2..n - 2]),
            u16::from_le_bytes([bytes[n - 2], bytes[n - 1]])
        );
        let mut decoder = Decoder::new();
        let frames = decode_everything(&mut decoder, &bytes, chunk);
        prop_assert_eq!(frames, vec![Frame::new(seq, msg)]);
        prop_assert_eq!(decoder.stats().errors(), 0);
        prop_assert_eq!(decoder.buffered_len(), 0);
    }

    #[test]
    fn garbage_never_panics_and_every_byte_is_accounted(
        garbage in prop::collection::vec(any::<u8>(), 0..4096),
        chunk in 1usize..600,
    ) {
        let mut decoder = Decoder::new();
        let frames = decode_everything(&mut decoder, &garbage, chunk);
        prop_assert!(decoder.buffered_len() <= 2 * MAX_FRAME_LEN);
        let reencoded: usize = frames.iter().map(|f| f.to_bytes().map_or(0, |b| b.len())).sum();
        let s = decoder.stats();
        prop_assert!(reencoded as u64 <= s.bytes_in_frames());
        prop_assert_eq!(
            s.bytes_skipped() as usize + decoder.buffered_len() + s.bytes_in_frames() as usize,
            garbage.len()
        );
    }

    #[test]
    fn frames_survive_interleaved_garbage(
        parts in prop::collection::vec(
            (message(), prop::collection::vec(any::<u8>(), 0..40)),
            1..12,
        ),
        chunk in 1usize..200,
    ) {
        let mut bytes = Vec::new();
        let mut expected = Vec::new();
        for (i, (msg, garbage)) in parts.into_iter().enumerate() {
            bytes.extend(garbage);
            bytes.extend(encode(&msg, i as u16).unwrap());
            expected.push(Frame::new(i as u16, msg));
        }
        // A false sync near the end may claim a long payload; padding lets
        // it fail its CRC so the frames behind it come out.
        bytes.extend(vec![0u8; MAX_FRAME_LEN]);
        let mut decoder = Decoder::new();
        let frames = decode_everything(&mut decoder, &bytes, chunk);
        // Garbage can, with negligible probability, form a CRC-valid frame;
        // every expected frame must be present, in order.
        let mut it = frames.iter();
        for want in &expected {
            prop_assert!(it.any(|f| f == want), "lost {:?}", want);
        }
    }

    #[test]
    fn one_corrupted_byte_loses_at_most_one_frame(
        msgs in prop::collection::vec(message(), 2..10),
        position in any::<prop::sample::Index>(),
        flip in 1u8..=255,
    ) {
        let mut bytes = Vec::new();
        let mut starts = Vec::new();
        for (i, msg) in msgs.iter().enumerate() {
            starts.push(bytes.len());
            bytes.extend(encode(msg, i as u16).unwrap());
        }
        let at = position.index(bytes.len());
        bytes[at] ^= flip;
        bytes.extend(vec![0u8; MAX_FRAME_LEN]);
        let hit = starts.iter().rposition(|s| *s <= at).unwrap();
        let mut decoder = Decoder::new();
        let frames = decode_everything(&mut decoder, &bytes, 97);
        let mut it = frames.iter();
        for (i, msg) in msgs.into_iter().enumerate() {
            if i != hit {
                let want = Frame::new(i as u16, msg);
                prop_assert!(it.any(|f| *f == want), "lost frame {}", i);
            }
        }
    }
}

proptest! {
    /// The decoder's output depends only on the bytes, not on how they were
    /// split into reads.
    #[test]
    fn chunking_does_not_change_the_result(
        parts in prop::collection::vec(
            (message(), prop::collection::vec(prop::sample::select(vec![0xC0u8, 0x4D, 0x10, 0x00, 0xFF]), 0..12)),
            1..6,
        ),
        chunk in 1usize..64,
    ) {
        let mut bytes = Vec::new();
        for (i, (msg, noise)) in parts.into_iter().enumerate() {
            bytes.extend(noise);
            bytes.extend(encode(&msg, i as u16).unwrap());
        }
        let mut whole = Decoder::new();
        let expected: Vec<_> = whole.feed(&bytes).collect();
        let mut split = Decoder::new();
        let mut got = Vec::new();
        for piece in bytes.chunks(chunk) {
            got.extend(split.feed(piece));
        }
        prop_assert_eq!(got, expected);
        prop_assert_eq!(split.stats(), whole.stats());
    }
}
