//! The test vectors of `docs/protocol.md`.
//!
//! The vector section of the spec is generated from [`vectors`] below, and
//! this test fails if the document differs from what the crate produces.
//! After an intentional change, regenerate it with
//! `UPDATE_PROTOCOL_DOC=1 cargo test -p compassd-protocol --test vectors`.
//! Independently of the generator, every `hex` block anywhere in the spec is
//! parsed, its CRC checked with a bit-at-a-time CRC, and decoded.

#![allow(clippy::unwrap_used)]

mod common;

use std::fmt::Write as _;

use compassd_protocol::{
    Ack, CommitDone, DecodeError, Decoder, DeviceError, DeviceInfo, ErrorCode, FactoryReset,
    FirmwareVersion, Frame, Header, Heading, HeadingFlags, Message, MessageType, Nak, ParamBank,
    ParamCommit, ParamGet, ParamId, ParamImage, ParamImageV2, ParamSet, ParamValue, RateSet,
    Sample, SampleStatus, Status, StreamCommand, StreamControl, StreamSet, Version, PARAM_COUNT,
    PARAM_COUNT_V2, PARAM_SCHEMA_VERSION, PARAM_SCHEMA_VERSION_V2,
};

const DOC: &str = include_str!("../../docs/protocol.md");
const BEGIN: &str = "<!-- BEGIN GENERATED TEST VECTORS -->\n";
const END: &str = "<!-- END GENERATED TEST VECTORS -->";

const ACCEL_SCALE: f32 = 1670.7; // counts per m/s² (16384 counts/g)
const MAG_SCALE: f32 = 100.0; // counts per µT

fn factory_image() -> ParamImage {
    ParamImage::factory(ACCEL_SCALE, MAG_SCALE)
}

fn factory_image_v2() -> ParamImageV2 {
    ParamImageV2::factory(ACCEL_SCALE, MAG_SCALE)
}

/// The worked example of the schema-2 correction: the factory image with a temperature model.
fn example_image_v2() -> ParamImageV2 {
    let mut image = factory_image_v2();
    let mut set = |id: ParamId, v: f32| image.set(id, v).unwrap();
    set(ParamId::TEMPERATURE_REFERENCE_C, 20.0);
    for k in 0..3 {
        set(ParamId(ParamId::ACCEL_SCALE_TEMPCO_X.0 + k), 1e-4);
        set(ParamId(ParamId::ACCEL_BIAS_TEMPCO_X.0 + k), 2.0);
        set(ParamId(ParamId::MAG_SCALE_TEMPCO_X.0 + k), -0.003);
        set(ParamId(ParamId::MAG_BIAS_TEMPCO_X.0 + k), 5.0);
    }
    image
}

struct Vector {
    title: &'static str,
    note: String,
    frame: Frame,
    /// `Some` when a receiver must *reject* these bytes with this error
    /// item instead of delivering the frame.
    rejected: Option<DecodeError>,
}

fn v(title: &'static str, note: &str, seq: u16, message: Message) -> Vector {
    Vector {
        title,
        note: note.to_string(),
        frame: Frame::new(seq, message),
        rejected: None,
    }
}

/// A 1.2 reply to the command sent with `request_seq`: header flag REPLY,
/// the header's sequence is the request's (3.1).
fn reply(title: &'static str, note: &str, request_seq: u16, message: Message) -> Vector {
    Vector {
        title,
        note: note.to_string(),
        frame: Frame {
            header: Header {
                version: Version::CURRENT,
                msg_type: message.msg_type(),
                flags: Header::REPLY,
                seq: request_seq,
            },
            message,
        },
        rejected: None,
    }
}

/// A vector whose header is given in full (another version, flags).
fn raw(title: &'static str, note: &str, header: Header, message: Message) -> Vector {
    Vector {
        title,
        note: note.to_string(),
        frame: Frame { header, message },
        rejected: None,
    }
}

fn example_info() -> DeviceInfo {
    DeviceInfo {
        model: DeviceInfo::model_field("AMRC-3"),
        serial: 0x00C0_FFEE,
        firmware: FirmwareVersion {
            major: 1,
            minor: 2,
            patch: 3,
        },
        protocol_version: Version::CURRENT,
        accel_counts_per_ms2: ACCEL_SCALE,
        mag_counts_per_ut: MAG_SCALE,
        param_schema_version: PARAM_SCHEMA_VERSION,
        param_count: PARAM_COUNT as u16,
        supported_rates: Some(RateSet::from_hz(&[10, 25, 50, 100])),
    }
}

fn example_sample(status: SampleStatus) -> Sample {
    Sample {
        timestamp_us: 1_000_000,
        counter: 100,
        accel_raw: [12, -34, -16_384],
        mag_set_raw: [1200, -800, 2100],
        mag_reset_raw: [-1100, 900, -1900],
        temperature_raw: 2345,
        status,
    }
}

fn vectors() -> Vec<Vector> {
    let image_crc = factory_image().crc32c();
    let image_crc_v2 = factory_image_v2().crc32c();
    vec![
        reply(
            "ACK",
            "Device accepts the PARAM_SET that the host sent with sequence 5: a 1.2 reply, so \
             header flag REPLY (bit 0) is set and the header's sequence is 5, the request's, \
             as is the payload's.",
            5,
            Message::Ack(Ack { msg_type: MessageType::ParamSet as u8, seq: 5 }),
        ),
        reply(
            "NAK",
            "Device refuses the PARAM_SET with sequence 6: value out of range (code 4).",
            6,
            Message::Nak(Nak {
                msg_type: MessageType::ParamSet as u8,
                seq: 6,
                code: ErrorCode::OutOfRange,
            }),
        ),
        v("DEVICE_INFO_REQUEST", "Empty payload.", 1, Message::DeviceInfoRequest),
        reply(
            "DEVICE_INFO",
            "The answer to the DEVICE_INFO_REQUEST above (sequence 1). Model \"AMRC-3\", \
             serial 0x00C0FFEE, firmware 1.2.3, protocol 1.2, \
             1670.7 counts per m/s², 100.0 counts per µT, schema 1 with 26 parameters, \
             supported rates 10, 25, 50 and 100 Hz (bits 3, 5, 7, 9: `0x02a8`).",
            1,
            Message::DeviceInfo(example_info()),
        ),
        v(
            "DEVICE_INFO_REQUEST opening a session",
            "The first frame of a session whose host drew the sequence number 0x9D2E (3: every \
             session starts at a random one, so no reply of an earlier session names a request of \
             this one); its next command goes with 0x9D2F.",
            0x9D2E,
            Message::DeviceInfoRequest,
        ),
        reply(
            "DEVICE_INFO naming the session's first request",
            "The 1.2 answer to the request above: REPLY set, the header's sequence 0x9D2E. The \
             DEVICE_INFO above (naming sequence 1), replayed into this session by a buffering link, \
             names a sequence number this session never sent: the host discards it and counts it \
             as another session's (3.2).",
            0x9D2E,
            Message::DeviceInfo(example_info()),
        ),
        reply(
            "ACK whose header and payload name different requests",
            "A 1.2 ACK with REPLY set, header sequence 5, payload sequence 6. A genuine reply names \
             its request twice, alike; this one answers neither request: the host discards it and \
             counts it as a reply to another request (3.1).",
            5,
            Message::Ack(Ack { msg_type: MessageType::ParamSet as u8, seq: 6 }),
        ),
        raw(
            "DEVICE_INFO from a 1.1 device",
            "The same device on firmware that speaks protocol 1.1: header and `protocol_version` \
             `0x11`, no REPLY flag, the header's sequence is the device's own counter (256), so \
             a host matches it by its type alone.",
            Header { version: Version::new(1, 1), msg_type: 0x11, flags: 0, seq: 0x0100 },
            Message::DeviceInfo(DeviceInfo {
                protocol_version: Version::new(1, 1),
                ..example_info()
            }),
        ),
        raw(
            "A 36-byte DEVICE_INFO in a 1.1 frame",
            "A 1.1 frame whose DEVICE_INFO ends after `param_count` (a 1.1 firmware that omits \
             `supported_rates`, 4.4). Accepted: what a receiver decodes depends on the payload \
             length, never on the header's minor, so the rates are unknown (`None`), as from a \
             1.0 device, and the host tries the rate it wants.",
            Header { version: Version::new(1, 1), msg_type: 0x11, flags: 0, seq: 0x0100 },
            Message::DeviceInfo(DeviceInfo {
                protocol_version: Version::new(1, 1),
                supported_rates: None,
                ..example_info()
            }),
        ),
        raw(
            "DEVICE_INFO from a 1.0 device",
            "The same device on firmware that speaks protocol 1.0: the payload ends after \
             `param_count`, so `supported_rates` is `None` (unknown), and the host accepts it.",
            Header { version: Version::new(1, 0), msg_type: 0x11, flags: 0, seq: 0x0100 },
            Message::DeviceInfo(DeviceInfo {
                protocol_version: Version::new(1, 0),
                supported_rates: None,
                ..example_info()
            }),
        ),
        v(
            "STREAM_CONTROL",
            "Start SAMPLE and HEADING streams at 50 Hz.",
            2,
            Message::StreamControl(StreamControl {
                command: StreamCommand::Start,
                streams: StreamSet::SAMPLE | StreamSet::HEADING,
                rate_hz: 50,
            }),
        ),
        v(
            "PARAM_SET",
            "Stage mag_bias_x (id 12) = 12.5 counts.",
            5,
            Message::ParamSet(ParamSet::new(ParamId::MAG_BIAS_X, 12.5)),
        ),
        v(
            "PARAM_GET",
            "Read declination_deg (id 24) from the committed bank.",
            7,
            Message::ParamGet(ParamGet { id: ParamId::DECLINATION_DEG, bank: ParamBank::Committed }),
        ),
        reply(
            "PARAM_VALUE",
            "The answer to the PARAM_GET above (sequence 7): committed declination_deg is NaN \
             (0x7FC00000): unknown, so true heading is unknown.",
            7,
            Message::ParamValue(ParamValue {
                id: ParamId::DECLINATION_DEG,
                bank: ParamBank::Committed,
                value_bits: f32::NAN.to_bits(),
            }),
        ),
        raw(
            "PARAM_VALUE from a 1.1 device",
            "The same answer from a 1.1 device: no REPLY flag, its own sequence 259. Nothing in \
             it names the PARAM_GET, so a late copy of an earlier answer for the same id and bank \
             looks the same (5.5.1).",
            Header { version: Version::new(1, 1), msg_type: 0x32, flags: 0, seq: 0x0103 },
            Message::ParamValue(ParamValue {
                id: ParamId::DECLINATION_DEG,
                bank: ParamBank::Committed,
                value_bits: f32::NAN.to_bits(),
            }),
        ),
        v(
            "PARAM_COMMIT",
            &format!(
                "Commit a staged image equal to the factory image below; its CRC-32C is 0x{image_crc:08X}."
            ),
            8,
            Message::ParamCommit(ParamCommit { image_crc }),
        ),
        reply(
            "COMMIT_DONE",
            "The answer to the PARAM_COMMIT above (sequence 8), once the write is done: status 0, \
             the stored image has the CRC that was sent.",
            8,
            Message::CommitDone(CommitDone { status: ErrorCode::Ok, stored_crc: image_crc }),
        ),
        v("PARAM_DISCARD", "Empty payload.", 9, Message::ParamDiscard),
        v(
            "FACTORY_RESET",
            "Key \"FRST\" (0x54535246).",
            10,
            Message::FactoryReset(FactoryReset::confirmed()),
        ),
        v(
            "SAMPLE",
            "t = 1.000000 s, counter 100, accel (12, -34, -16384) (level, at rest), set (1200, -800, 2100), \
             reset (-1100, 900, -1900) so y_m = (1150, -850, 2000), 23.45 °C, \
             status CALIBRATION_VALID.",
            100,
            Message::Sample(Sample {
                timestamp_us: 1_000_000,
                counter: 100,
                accel_raw: [12, -34, -16_384],
                mag_set_raw: [1200, -800, 2100],
                mag_reset_raw: [-1100, 900, -1900],
                temperature_raw: 2345,
                status: SampleStatus::CALIBRATION_VALID,
            }),
        ),
        v(
            "HEADING",
            "Heading 123.45°, true heading 127.70°, roll -1.50°, pitch 2.25°, field 48.73 µT, \
             dip 62.10°, flags HEADING_VALID | CALIBRATION_VALID.",
            101,
            Message::Heading(Heading {
                timestamp_us: 1_000_000,
                counter: 100,
                heading_raw: 12_345,
                true_heading_raw: 12_770,
                roll_raw: -150,
                pitch_raw: 225,
                field_raw: 4_873,
                dip_raw: 6_210,
                flags: HeadingFlags::HEADING_VALID | HeadingFlags::CALIBRATION_VALID,
            }),
        ),
        v(
            "STATUS_REQUEST",
            "Protocol 1.2: empty payload; a 1.1 device answers NAK `UNKNOWN_MESSAGE`.",
            13,
            Message::StatusRequest,
        ),
        reply(
            "STATUS in answer to STATUS_REQUEST",
            "The answer to the STATUS_REQUEST above (sequence 13): PARAM_STORE_CORRUPT (3), \
             up 12 s, 3 frames received, none bad, 0 framing errors, 0 samples dropped.",
            13,
            Message::Status(Status {
                error: DeviceError::ParamStoreCorrupt,
                uptime_s: 12,
                rx_frames_ok: 3,
                rx_bad_crc: 0,
                rx_framing_errors: 0,
                samples_dropped: 0,
            }),
        ),
        v(
            "STATUS",
            "Sent every 10 s and on a change of `error` (not a reply: no REPLY flag, the device's \
             own sequence 261). No error, up 3600 s, 42 frames received, 1 with bad CRC, 0 framing \
             errors, 0 samples dropped.",
            0x0105,
            Message::Status(Status {
                error: DeviceError::None,
                uptime_s: 3600,
                rx_frames_ok: 42,
                rx_bad_crc: 1,
                rx_framing_errors: 0,
                samples_dropped: 0,
            }),
        ),
        raw(
            "Unknown type (forward compatibility)",
            "Version 1.3, type 0x7E, flag bit 7 set, payload 01 02 03. A 1.2 host yields it \
             as `Message::Unknown` and ignores the flag: it cannot know what a newer minor \
             defines.",
            Header { version: Version::new(1, 3), msg_type: 0x7E, flags: 0x80, seq: 11 },
            Message::Unknown { msg_type: 0x7E, payload: vec![1, 2, 3] },
        ),
        Vector {
            rejected: Some(DecodeError::UnsupportedVersion {
                version: Version::new(2, 0),
                msg_type: 0x10,
                seq: 12,
            }),
            ..raw(
                "Another major version (2.0)",
                "A protocol 2.0 DEVICE_INFO_REQUEST. The envelope is the same in every major, \
                 so its CRC verifies: a 1.x receiver reports it (`UnsupportedVersion` with its \
                 type and sequence, counted as `unsupported_version`) instead of treating it \
                 as noise. A 1.x device answers with the NAK below.",
                Header { version: Version::new(2, 0), msg_type: 0x10, flags: 0, seq: 12 },
                Message::DeviceInfoRequest,
            )
        },
        reply(
            "NAK UNSUPPORTED_VERSION",
            "The 1.2 device's answer to the 2.0 request above: type 0x10, sequence 12, \
             code 10, in its own version, naming the request.",
            12,
            Message::Nak(Nak {
                msg_type: MessageType::DeviceInfoRequest as u8,
                seq: 12,
                code: ErrorCode::UnsupportedVersion,
            }),
        ),
        Vector {
            rejected: Some(DecodeError::ReservedBits {
                msg_type: 0x40,
                seq: 102,
                field: "SAMPLE status",
                bits: 0x8000,
            }),
            ..v(
                "SAMPLE with a reserved status bit",
                "The SAMPLE above with status bit 15 (reserved) set and a valid CRC, as a \
                 corruption the CRC missed could leave it. A 1.2 receiver rejects it \
                 (`ReservedBits`, counted as `reserved_bits`) and resynchronises one byte on.",
                102,
                Message::Sample(example_sample(SampleStatus(
                    SampleStatus::CALIBRATION_VALID.0 | 0x8000,
                ))),
            )
        },
        Vector {
            rejected: Some(DecodeError::ReservedBits {
                msg_type: 0x40,
                seq: 103,
                field: "header flags",
                bits: 0x02,
            }),
            ..raw(
                "Reserved header bit and a too-short payload",
                "A CRC-valid 1.2 frame of type SAMPLE with header flag bit 1 (reserved) set and \
                 a 29-byte payload (one short). The header is checked before the payload \
                 (2.1 step 5): the receiver reports `ReservedBits` (`reserved_bits`, one byte \
                 dropped, the rest rescanned), not `PayloadTooShort`, and a device does not \
                 answer it (a too-short payload alone gets NAK `MALFORMED_PAYLOAD`).",
                Header { version: Version::CURRENT, msg_type: 0x40, flags: 0x02, seq: 103 },
                Message::Unknown { msg_type: 0x40, payload: vec![0; 29] },
            )
        },
        reply(
            "DEVICE_INFO of a schema-2 module",
            "The DEVICE_INFO above from a module with the temperature slots of 5.6: schema 2 with \
             39 parameters (bytes 41..45 `02 00 27 00`), everything else unchanged.",
            1,
            Message::DeviceInfo(DeviceInfo {
                param_schema_version: PARAM_SCHEMA_VERSION_V2,
                param_count: PARAM_COUNT_V2 as u16,
                ..example_info()
            }),
        ),
        v(
            "PARAM_SET of a schema-2 slot",
            "Stage mag_scale_tempco_y (id 34) = -0.003 per °C (`0xBB449BA6`).",
            5,
            Message::ParamSet(ParamSet::new(ParamId(34), -0.003)),
        ),
        v(
            "PARAM_COMMIT of the schema-2 factory image",
            &format!(
                "Commit a staged image equal to the schema-2 factory image below; its CRC-32C (all \
                 156 bytes) is 0x{image_crc_v2:08X}."
            ),
            8,
            Message::ParamCommit(ParamCommit { image_crc: image_crc_v2 }),
        ),
    ]
}

fn hex_lines(bytes: &[u8]) -> String {
    bytes
        .chunks(16)
        .map(|line| {
            line.iter()
                .map(|b| format!("{b:02x}"))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn generate_section() -> String {
    let mut s = String::new();
    s.push_str(BEGIN);
    s.push_str(
        "<!-- Generated by `UPDATE_PROTOCOL_DOC=1 cargo test -p compassd-protocol --test vectors`; \
         do not edit by hand. -->\n",
    );
    for vector in vectors() {
        let bytes = vector.frame.to_bytes().unwrap();
        let crc = u16::from_le_bytes([bytes[bytes.len() - 2], bytes[bytes.len() - 1]]);
        let code = vector.frame.message.msg_type();
        writeln!(s, "\n#### {} (0x{code:02X})\n", vector.title).unwrap();
        writeln!(s, "{}\n", vector.note).unwrap();
        writeln!(s, "```hex\n{}\n```\n", hex_lines(&bytes)).unwrap();
        writeln!(
            s,
            "{} bytes, payload {} bytes, sequence {}, CRC-16/XMODEM over bytes 2..{} = 0x{crc:04X} (sent as `{:02x} {:02x}`).\n",
            bytes.len(),
            bytes.len() - 11,
            vector.frame.header.seq,
            bytes.len() - 2,
            crc & 0xFF,
            crc >> 8,
        )
        .unwrap();
        match &vector.rejected {
            None => writeln!(s, "Decoded:\n\n```text\n{:?}\n```", vector.frame).unwrap(),
            Some(e) => writeln!(
                s,
                "Rejected with:\n\n```text\n{e:?}\n```\n\nThe frame as encoded:\n\n```text\n{:?}\n```",
                vector.frame
            )
            .unwrap(),
        }
    }
    let image = factory_image();
    writeln!(
        s,
        "\n#### Parameter image: factory values for 1670.7 counts/(m/s²) and 100.0 counts/µT\n\n\
         104 bytes, slot *i* at offset 4*i*; CRC-32C = 0x{:08X}.\n\n```text\n{}\n```",
        image.crc32c(),
        hex_lines(&image.to_bytes())
    )
    .unwrap();
    let v2 = factory_image_v2();
    writeln!(
        s,
        "\n#### Schema-2 parameter image: factory values for 1670.7 counts/(m/s²) and 100.0 counts/µT\n\n\
         156 bytes: the schema-1 image above, then slot 26 = 25.0 (`00 00 c8 41`) and slots 27..38 = \
         +0.0; CRC-32C = 0x{:08X}.\n\n```text\n{}\n```",
        v2.crc32c(),
        hex_lines(&v2.to_bytes())
    )
    .unwrap();
    let ex = example_image_v2();
    let sample = example_sample(SampleStatus::CALIBRATION_VALID);
    let (a, m) = ex.correct_sample(&sample).unwrap();
    writeln!(
        s,
        "\n#### Schema-2 correction: a worked example\n\n\
         The schema-2 factory image above with temperature_reference_c = 20.0, \
         accel_scale_tempco = 1e-4 (`0x38D1B717`), accel_bias_tempco = 2.0, \
         mag_scale_tempco = -0.003 (`0xBB449BA6`) and mag_bias_tempco = 5.0 on every axis \
         (image CRC-32C = 0x{:08X}), applied to the SAMPLE vector above \
         (T = 2345 / 100 = 23.45 °C, ΔT = {:.2} °C; TEMPERATURE_INVALID clear), \
         in binary64 from the `f32` slot values:\n\n```text\n\
         a = ({:.6}, {:.6}, {:.6}) m/s²\nm = ({:.6}, {:.6}, {:.6}) µT\n```",
        ex.crc32c(),
        ex.delta_t_c(&sample),
        a[0],
        a[1],
        a[2],
        m[0],
        m[1],
        m[2],
    )
    .unwrap();
    s.push_str(END);
    s
}

fn doc_section(doc: &str) -> Option<(usize, usize)> {
    let start = doc.find(BEGIN)?;
    let end = doc[start..].find(END)? + start + END.len();
    Some((start, end))
}

#[test]
fn doc_vector_section_matches_the_crate() {
    let generated = generate_section();
    let (start, end) = doc_section(DOC).expect("docs/protocol.md has the vector markers");
    if std::env::var_os("UPDATE_PROTOCOL_DOC").is_some() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/protocol.md");
        let current = std::fs::read_to_string(path).unwrap();
        let (s, e) = doc_section(&current).unwrap();
        let updated = format!("{}{}{}", &current[..s], generated, &current[e..]);
        std::fs::write(path, updated).unwrap();
        return;
    }
    assert!(
        DOC[start..end] == generated,
        "docs/protocol.md test vectors are stale; regenerate with \
         UPDATE_PROTOCOL_DOC=1 cargo test -p compassd-protocol --test vectors"
    );
}

fn hex_blocks(doc: &str) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    let mut rest = doc;
    while let Some(i) = rest.find("```hex\n") {
        let body = &rest[i + 7..];
        let j = body.find("```").expect("closed hex block");
        out.push(common::parse_hex(&body[..j]));
        rest = &body[j + 3..];
    }
    out
}

#[test]
fn every_hex_block_in_the_doc_is_a_valid_frame_and_decodes_to_its_vector() {
    let blocks = hex_blocks(DOC);
    let vectors = vectors();
    assert_eq!(blocks.len(), vectors.len(), "one hex block per vector");
    for (bytes, vector) in blocks.iter().zip(&vectors) {
        // Independent check of the CRC printed in the doc.
        let n = bytes.len();
        assert_eq!(
            common::crc16_xmodem(&bytes[2..n - 2]),
            u16::from_le_bytes([bytes[n - 2], bytes[n - 1]]),
            "{}: CRC",
            vector.title
        );
        let mut decoder = Decoder::new();
        let items: Vec<_> = decoder.feed(bytes).collect();
        assert_eq!(items.len(), 1, "{}: {items:?}", vector.title);
        match &vector.rejected {
            None => assert_eq!(
                items[0].as_ref().unwrap(),
                &vector.frame,
                "{}",
                vector.title
            ),
            Some(e) => assert_eq!(items[0].as_ref().unwrap_err(), e, "{}", vector.title),
        }
        assert_eq!(decoder.buffered_len(), 0);
        assert_eq!(&vector.frame.to_bytes().unwrap(), bytes, "{}", vector.title);
    }
}

#[test]
fn every_message_type_has_a_vector() {
    let vectors = vectors();
    for t in MessageType::ALL {
        assert!(
            vectors
                .iter()
                .any(|v| v.frame.message.msg_type() == t as u8),
            "no vector for {t:?}"
        );
    }
}

#[test]
fn parameter_image_vector_crc_is_independent() {
    let image = factory_image();
    assert_eq!(image.crc32c(), common::crc32c(&image.to_bytes()));
    let marker = format!("CRC-32C = 0x{:08X}", image.crc32c());
    assert!(DOC.contains(&marker), "doc states the image CRC");
}

/// The schema-2 numbers of the spec against values computed independently of this crate (a Python
/// implementation written from docs/protocol.md alone, /tmp/specreview), and the image CRC by the
/// bit-at-a-time CRC-32C.
#[test]
fn schema_2_vectors_agree_with_an_independent_implementation() {
    let v2 = factory_image_v2();
    assert_eq!(v2.crc32c(), common::crc32c(&v2.to_bytes()));
    assert_eq!(v2.crc32c(), 0x8EFD_CFB5);
    assert_eq!(&v2.to_bytes()[..104], &factory_image().to_bytes()[..]);
    assert!(
        DOC.contains("CRC-32C = 0x8EFDCFB5"),
        "doc states the v2 image CRC"
    );
    let ex = example_image_v2();
    assert_eq!(ex.crc32c(), 0xA112_8C40);
    assert_eq!(ex.crc32c(), common::crc32c(&ex.to_bytes()));
    let (a, m) = ex
        .correct_sample(&example_sample(SampleStatus::CALIBRATION_VALID))
        .unwrap();
    let want_a = [0.003_052, -0.024_472, -9.807_415];
    let want_m = [11.445_965, -8.763_199, 20.034_860];
    for i in 0..3 {
        assert!((a[i] - want_a[i]).abs() < 1e-6, "a {a:?}");
        assert!((m[i] - want_m[i]).abs() < 1e-6, "m {m:?}");
    }
}
