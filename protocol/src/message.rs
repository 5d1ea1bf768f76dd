//! Typed messages and their payload layouts.
//!
//! Every known message has a fixed minimum payload length (`WIRE_LEN`).
//! A shorter payload is an error; a longer one is accepted and the extra
//! trailing bytes are ignored, so a later minor version can append fields
//! without breaking older hosts. Raw integer fields are public as they came
//! off the wire (`*_raw`); scaled accessors (`*_deg`, `*_c`, ...) sit next to
//! them so no caller has to remember a scale factor.

use crate::code::ErrorCode;
use crate::macros::{code_enum, flag_set};
use crate::params::ParamId;
use crate::version::Version;
use crate::wire::{Reader, Writer};

/// Message type codes. The high nibble groups related messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum MessageType {
    Ack = 0x01,
    Nak = 0x02,
    DeviceInfoRequest = 0x10,
    DeviceInfo = 0x11,
    StreamControl = 0x20,
    ParamSet = 0x30,
    ParamGet = 0x31,
    ParamValue = 0x32,
    ParamCommit = 0x33,
    CommitDone = 0x34,
    ParamDiscard = 0x35,
    FactoryReset = 0x36,
    Sample = 0x40,
    Heading = 0x41,
    Status = 0x50,
}

impl MessageType {
    /// Every known type, in code order.
    pub const ALL: [MessageType; 15] = [
        MessageType::Ack,
        MessageType::Nak,
        MessageType::DeviceInfoRequest,
        MessageType::DeviceInfo,
        MessageType::StreamControl,
        MessageType::ParamSet,
        MessageType::ParamGet,
        MessageType::ParamValue,
        MessageType::ParamCommit,
        MessageType::CommitDone,
        MessageType::ParamDiscard,
        MessageType::FactoryReset,
        MessageType::Sample,
        MessageType::Heading,
        MessageType::Status,
    ];

    pub const fn from_u8(code: u8) -> Option<Self> {
        Some(match code {
            0x01 => MessageType::Ack,
            0x02 => MessageType::Nak,
            0x10 => MessageType::DeviceInfoRequest,
            0x11 => MessageType::DeviceInfo,
            0x20 => MessageType::StreamControl,
            0x30 => MessageType::ParamSet,
            0x31 => MessageType::ParamGet,
            0x32 => MessageType::ParamValue,
            0x33 => MessageType::ParamCommit,
            0x34 => MessageType::CommitDone,
            0x35 => MessageType::ParamDiscard,
            0x36 => MessageType::FactoryReset,
            0x40 => MessageType::Sample,
            0x41 => MessageType::Heading,
            0x50 => MessageType::Status,
            _ => return None,
        })
    }

    /// Minimum payload length; longer payloads are accepted.
    pub const fn wire_len(self) -> usize {
        match self {
            MessageType::Ack => Ack::WIRE_LEN,
            MessageType::Nak => Nak::WIRE_LEN,
            MessageType::DeviceInfoRequest | MessageType::ParamDiscard => 0,
            MessageType::DeviceInfo => DeviceInfo::WIRE_LEN,
            MessageType::StreamControl => StreamControl::WIRE_LEN,
            MessageType::ParamSet => ParamSet::WIRE_LEN,
            MessageType::ParamGet => ParamGet::WIRE_LEN,
            MessageType::ParamValue => ParamValue::WIRE_LEN,
            MessageType::ParamCommit => ParamCommit::WIRE_LEN,
            MessageType::CommitDone => CommitDone::WIRE_LEN,
            MessageType::FactoryReset => FactoryReset::WIRE_LEN,
            MessageType::Sample => Sample::WIRE_LEN,
            MessageType::Heading => Heading::WIRE_LEN,
            MessageType::Status => Status::WIRE_LEN,
        }
    }
}

code_enum! {
    /// Device condition reported in STATUS.
    DeviceError {
        None = 0,
        /// Accelerometer or magnetometer stopped answering.
        SensorNotResponding = 1,
        /// A set/reset strap pulse failed (open strap, weak supply).
        SetResetFault = 2,
        /// Committed parameters failed their CRC at boot; factory values in use.
        ParamStoreCorrupt = 3,
        /// Die temperature outside the rated range.
        OverTemperature = 4,
        /// Sample buffer overran; samples were dropped.
        TxOverrun = 5,
    }
}

code_enum! {
    /// STREAM_CONTROL command byte.
    StreamCommand {
        Stop = 0,
        Start = 1,
    }
}

code_enum! {
    /// Which of the two parameter banks a PARAM_GET/PARAM_VALUE refers to.
    ParamBank {
        /// RAM copy edited by PARAM_SET; not used until committed.
        Staged = 0,
        /// Non-volatile copy the device computes HEADING with.
        Committed = 1,
    }
}

flag_set! {
    /// SAMPLE status bits.
    SampleStatus: u16 {
        /// An accelerometer axis is at full scale.
        ACCEL_SATURATED = 0,
        /// A magnetometer axis (set or reset reading) is at full scale.
        MAG_SATURATED = 1,
        /// The set/reset pulse for this sample failed; mag values unreliable.
        SET_RESET_FAULT = 2,
        /// Staged parameters differ from committed ones (uncommitted edit).
        PARAMS_STAGED = 3,
        /// Committed parameters hold a calibration (not factory values).
        CALIBRATION_VALID = 4,
        /// One or more samples were dropped before this one.
        SAMPLES_DROPPED = 5,
        /// Temperature reading is unavailable or invalid.
        TEMPERATURE_INVALID = 6,
    }
}

flag_set! {
    /// HEADING flag bits.
    HeadingFlags: u16 {
        /// Heading, roll and pitch are meaningful.
        HEADING_VALID = 0,
        /// Tilt is beyond what the device can compensate.
        TILT_LIMIT = 1,
        /// Field magnitude or dip far from expected: local disturbance.
        FIELD_ANOMALY = 2,
        /// Computed with a real calibration, not factory parameters.
        CALIBRATION_VALID = 3,
        /// Acceleration magnitude differs from g: tilt may be wrong.
        ACCEL_DYNAMIC = 4,
    }
}

flag_set! {
    /// Streams selected by STREAM_CONTROL.
    StreamSet: u8 {
        SAMPLE = 0,
        HEADING = 1,
    }
}

/// ACK: the command `msg_type` with sequence `seq` was carried out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Ack {
    pub msg_type: u8,
    pub seq: u16,
}

impl Ack {
    pub const WIRE_LEN: usize = 3;
}

/// NAK: the command `msg_type`/`seq` was refused, for reason `code`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Nak {
    pub msg_type: u8,
    pub seq: u16,
    pub code: ErrorCode,
}

impl Nak {
    pub const WIRE_LEN: usize = 4;
}

/// Firmware version triple.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct FirmwareVersion {
    pub major: u8,
    pub minor: u8,
    pub patch: u8,
}

/// Length of the NUL-padded model string in DEVICE_INFO.
pub const MODEL_LEN: usize = 16;

/// DEVICE_INFO response.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeviceInfo {
    /// ASCII model name, NUL padded.
    pub model: [u8; MODEL_LEN],
    pub serial: u32,
    pub firmware: FirmwareVersion,
    /// Protocol version the device speaks; a host refuses a different major.
    pub protocol_version: Version,
    /// Nominal accelerometer sensitivity, counts per m/s².
    pub accel_counts_per_ms2: f32,
    /// Nominal magnetometer sensitivity of `(set-reset)/2`, counts per µT.
    pub mag_counts_per_ut: f32,
    pub param_schema_version: u16,
    pub param_count: u16,
}

impl DeviceInfo {
    pub const WIRE_LEN: usize = MODEL_LEN + 4 + 3 + 1 + 4 + 4 + 2 + 2;

    /// Packs `name` into the NUL-padded model field, truncating at 16 bytes.
    pub fn model_field(name: &str) -> [u8; MODEL_LEN] {
        let mut out = [0u8; MODEL_LEN];
        for (dst, src) in out.iter_mut().zip(name.bytes()) {
            *dst = src;
        }
        out
    }

    /// Whether a host built on this crate may talk to the device: same
    /// protocol major version and a parameter schema it knows.
    pub fn is_compatible(&self) -> bool {
        self.protocol_version.is_supported()
            && self.param_schema_version == crate::params::PARAM_SCHEMA_VERSION
    }

    /// Model name up to the first NUL; `None` if it is not UTF-8.
    pub fn model_str(&self) -> Option<&str> {
        let end = self.model.iter().position(|b| *b == 0).unwrap_or(MODEL_LEN);
        std::str::from_utf8(self.model.get(..end)?).ok()
    }
}

/// STREAM_CONTROL: start or stop the periodic streams.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct StreamControl {
    pub command: StreamCommand,
    /// Streams to start (ignored by `Stop`, which stops all streams).
    pub streams: StreamSet,
    /// Output rate in Hz; 0 keeps the current rate.
    pub rate_hz: u16,
}

impl StreamControl {
    pub const WIRE_LEN: usize = 4;
}

/// PARAM_SET: stage one value in RAM. The slot's raw bits are carried so a
/// `u32` parameter (calibration id) and NaN survive bit-exactly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ParamSet {
    pub id: ParamId,
    pub value_bits: u32,
}

impl ParamSet {
    pub const WIRE_LEN: usize = 6;

    pub fn new(id: ParamId, value: f32) -> Self {
        Self {
            id,
            value_bits: value.to_bits(),
        }
    }

    pub fn value(&self) -> f32 {
        f32::from_bits(self.value_bits)
    }
}

/// PARAM_GET: read one value from the staged or committed bank.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ParamGet {
    pub id: ParamId,
    pub bank: ParamBank,
}

impl ParamGet {
    pub const WIRE_LEN: usize = 3;
}

/// PARAM_VALUE: answer to PARAM_GET.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ParamValue {
    pub id: ParamId,
    pub bank: ParamBank,
    pub value_bits: u32,
}

impl ParamValue {
    pub const WIRE_LEN: usize = 7;

    pub fn value(&self) -> f32 {
        f32::from_bits(self.value_bits)
    }
}

/// PARAM_COMMIT: make the staged image permanent, if its CRC-32C matches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ParamCommit {
    /// CRC-32C of the staged image as the host believes it to be.
    pub image_crc: u32,
}

impl ParamCommit {
    pub const WIRE_LEN: usize = 4;
}

/// COMMIT_DONE: result of a commit that was accepted for writing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CommitDone {
    /// `Ok`, or why the write failed (the old image is still in force).
    pub status: ErrorCode,
    /// CRC-32C of the committed image now in force.
    pub stored_crc: u32,
}

impl CommitDone {
    pub const WIRE_LEN: usize = 5;
}

/// FACTORY_RESET: replace the committed image with factory values. The key
/// guards against a corrupted or stray command wiping a calibration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FactoryReset {
    pub key: u32,
}

impl FactoryReset {
    pub const WIRE_LEN: usize = 4;
    /// ASCII "FRST" as a little-endian u32 (bytes 46 52 53 54).
    pub const KEY: u32 = u32::from_le_bytes(*b"FRST");

    /// A reset request carrying the correct key.
    pub const fn confirmed() -> Self {
        Self { key: Self::KEY }
    }

    pub const fn is_confirmed(&self) -> bool {
        self.key == Self::KEY
    }
}

/// SAMPLE: one raw measurement. The magnetometer is read twice, right after
/// a SET pulse and right after a RESET pulse; half their difference is the
/// field with the bridge offset removed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Sample {
    /// Device clock in µs; wraps every ~71.6 minutes.
    pub timestamp_us: u32,
    /// Increments by one per measurement, including dropped ones.
    pub counter: u32,
    /// Accelerometer, counts.
    pub accel_raw: [i16; 3],
    /// Magnetometer after a SET pulse, counts.
    pub mag_set_raw: [i16; 3],
    /// Magnetometer after a RESET pulse, counts.
    pub mag_reset_raw: [i16; 3],
    /// Temperature in 0.01 °C.
    pub temperature_raw: i16,
    pub status: SampleStatus,
}

impl Sample {
    pub const WIRE_LEN: usize = 4 + 4 + 6 + 6 + 6 + 2 + 2;

    pub fn temperature_c(&self) -> f64 {
        f64::from(self.temperature_raw) / 100.0
    }

    /// `y_m = (set - reset) / 2` in counts: the input to the mag correction.
    pub fn mag_raw(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| (f64::from(self.mag_set_raw[i]) - f64::from(self.mag_reset_raw[i])) / 2.0)
    }

    /// `(set + reset) / 2` in counts: bridge offset, useful for diagnostics.
    pub fn mag_offset_raw(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| (f64::from(self.mag_set_raw[i]) + f64::from(self.mag_reset_raw[i])) / 2.0)
    }

    /// Accelerometer in m/s² using only the nominal scale (no calibration).
    pub fn accel_nominal_ms2(&self, counts_per_ms2: f32) -> [f64; 3] {
        self.accel_raw
            .map(|c| f64::from(c) / f64::from(counts_per_ms2))
    }
}

/// Marker for "true heading unknown" (declination not set).
pub const TRUE_HEADING_UNKNOWN: u16 = 0xFFFF;

/// HEADING: the module's own solution from its committed parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Heading {
    /// Timestamp of the sample this was computed from, µs.
    pub timestamp_us: u32,
    /// Counter of the sample this was computed from.
    pub counter: u32,
    /// Magnetic heading, 0.01°, 0..=35999.
    pub heading_raw: u16,
    /// True heading, 0.01°, or [`TRUE_HEADING_UNKNOWN`].
    pub true_heading_raw: u16,
    /// Roll, 0.01°, -18000..=18000.
    pub roll_raw: i16,
    /// Pitch, 0.01°, -9000..=9000.
    pub pitch_raw: i16,
    /// Field magnitude, 0.01 µT.
    pub field_raw: u16,
    /// Dip (inclination), 0.01°, positive down.
    pub dip_raw: i16,
    pub flags: HeadingFlags,
}

impl Heading {
    pub const WIRE_LEN: usize = 4 + 4 + 2 + 2 + 2 + 2 + 2 + 2 + 2;

    pub fn heading_deg(&self) -> f64 {
        f64::from(self.heading_raw) / 100.0
    }

    pub fn true_heading_deg(&self) -> Option<f64> {
        (self.true_heading_raw != TRUE_HEADING_UNKNOWN)
            .then(|| f64::from(self.true_heading_raw) / 100.0)
    }

    pub fn roll_deg(&self) -> f64 {
        f64::from(self.roll_raw) / 100.0
    }

    pub fn pitch_deg(&self) -> f64 {
        f64::from(self.pitch_raw) / 100.0
    }

    pub fn field_ut(&self) -> f64 {
        f64::from(self.field_raw) / 100.0
    }

    pub fn dip_deg(&self) -> f64 {
        f64::from(self.dip_raw) / 100.0
    }
}

/// STATUS: device health, sent periodically and whenever `error` changes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Status {
    pub error: DeviceError,
    pub uptime_s: u32,
    /// Frames the device received and accepted.
    pub rx_frames_ok: u32,
    /// Frames the device received with a bad CRC.
    pub rx_bad_crc: u32,
    /// Other receive errors: oversize length, bad version, short payload.
    pub rx_framing_errors: u32,
    /// Samples lost because the host link could not keep up.
    pub samples_dropped: u32,
}

impl Status {
    pub const WIRE_LEN: usize = 1 + 4 * 5;
}

/// Why a CRC-valid payload could not be decoded. The frame decoder turns
/// it into a [`DecodeError`](crate::DecodeError) with the header attached;
/// this layer knows nothing about frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum PayloadError {
    /// Shorter than the type's fixed wire length.
    TooShort { len: usize, expected: usize },
}

/// Any message. `Unknown` carries a type this crate does not know (a newer
/// minor version) with its raw payload, so callers can log or relay it.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    Ack(Ack),
    Nak(Nak),
    DeviceInfoRequest,
    DeviceInfo(DeviceInfo),
    StreamControl(StreamControl),
    ParamSet(ParamSet),
    ParamGet(ParamGet),
    ParamValue(ParamValue),
    ParamCommit(ParamCommit),
    CommitDone(CommitDone),
    ParamDiscard,
    FactoryReset(FactoryReset),
    Sample(Sample),
    Heading(Heading),
    Status(Status),
    Unknown { msg_type: u8, payload: Vec<u8> },
}

impl Message {
    /// The type code written in the header.
    pub fn msg_type(&self) -> u8 {
        let t = match self {
            Message::Ack(_) => MessageType::Ack,
            Message::Nak(_) => MessageType::Nak,
            Message::DeviceInfoRequest => MessageType::DeviceInfoRequest,
            Message::DeviceInfo(_) => MessageType::DeviceInfo,
            Message::StreamControl(_) => MessageType::StreamControl,
            Message::ParamSet(_) => MessageType::ParamSet,
            Message::ParamGet(_) => MessageType::ParamGet,
            Message::ParamValue(_) => MessageType::ParamValue,
            Message::ParamCommit(_) => MessageType::ParamCommit,
            Message::CommitDone(_) => MessageType::CommitDone,
            Message::ParamDiscard => MessageType::ParamDiscard,
            Message::FactoryReset(_) => MessageType::FactoryReset,
            Message::Sample(_) => MessageType::Sample,
            Message::Heading(_) => MessageType::Heading,
            Message::Status(_) => MessageType::Status,
            Message::Unknown { msg_type, .. } => return *msg_type,
        };
        t as u8
    }

    /// Appends the payload bytes (no header, no CRC).
    pub(crate) fn write_payload(&self, out: &mut Vec<u8>) {
        let mut w = Writer::new(out);
        match self {
            Message::Ack(m) => {
                w.u8(m.msg_type).u16(m.seq);
            }
            Message::Nak(m) => {
                w.u8(m.msg_type).u16(m.seq).u8(m.code.to_u8());
            }
            Message::DeviceInfoRequest | Message::ParamDiscard => {}
            Message::DeviceInfo(m) => {
                w.bytes(&m.model)
                    .u32(m.serial)
                    .u8(m.firmware.major)
                    .u8(m.firmware.minor)
                    .u8(m.firmware.patch)
                    .u8(m.protocol_version.0)
                    .f32(m.accel_counts_per_ms2)
                    .f32(m.mag_counts_per_ut)
                    .u16(m.param_schema_version)
                    .u16(m.param_count);
            }
            Message::StreamControl(m) => {
                w.u8(m.command.to_u8()).u8(m.streams.0).u16(m.rate_hz);
            }
            Message::ParamSet(m) => {
                w.u16(m.id.0).u32(m.value_bits);
            }
            Message::ParamGet(m) => {
                w.u16(m.id.0).u8(m.bank.to_u8());
            }
            Message::ParamValue(m) => {
                w.u16(m.id.0).u8(m.bank.to_u8()).u32(m.value_bits);
            }
            Message::ParamCommit(m) => {
                w.u32(m.image_crc);
            }
            Message::CommitDone(m) => {
                w.u8(m.status.to_u8()).u32(m.stored_crc);
            }
            Message::FactoryReset(m) => {
                w.u32(m.key);
            }
            Message::Sample(m) => {
                w.u32(m.timestamp_us)
                    .u32(m.counter)
                    .i16x3(m.accel_raw)
                    .i16x3(m.mag_set_raw)
                    .i16x3(m.mag_reset_raw)
                    .i16(m.temperature_raw)
                    .u16(m.status.0);
            }
            Message::Heading(m) => {
                w.u32(m.timestamp_us)
                    .u32(m.counter)
                    .u16(m.heading_raw)
                    .u16(m.true_heading_raw)
                    .i16(m.roll_raw)
                    .i16(m.pitch_raw)
                    .u16(m.field_raw)
                    .i16(m.dip_raw)
                    .u16(m.flags.0);
            }
            Message::Status(m) => {
                w.u8(m.error.to_u8())
                    .u32(m.uptime_s)
                    .u32(m.rx_frames_ok)
                    .u32(m.rx_bad_crc)
                    .u32(m.rx_framing_errors)
                    .u32(m.samples_dropped);
            }
            Message::Unknown { payload, .. } => {
                w.bytes(payload);
            }
        }
    }

    /// Decodes a payload whose frame CRC has already been checked.
    pub(crate) fn from_payload(msg_type: u8, payload: &[u8]) -> Result<Message, PayloadError> {
        let Some(known) = MessageType::from_u8(msg_type) else {
            return Ok(Message::Unknown {
                msg_type,
                payload: payload.to_vec(),
            });
        };
        let need = known.wire_len();
        if payload.len() < need {
            return Err(PayloadError::TooShort {
                len: payload.len(),
                expected: need,
            });
        }
        let mut r = Reader::new(payload);
        Ok(match known {
            MessageType::Ack => Message::Ack(Ack {
                msg_type: r.u8(),
                seq: r.u16(),
            }),
            MessageType::Nak => Message::Nak(Nak {
                msg_type: r.u8(),
                seq: r.u16(),
                code: ErrorCode::from_u8(r.u8()),
            }),
            MessageType::DeviceInfoRequest => Message::DeviceInfoRequest,
            MessageType::DeviceInfo => Message::DeviceInfo(DeviceInfo {
                model: r.bytes(),
                serial: r.u32(),
                firmware: FirmwareVersion {
                    major: r.u8(),
                    minor: r.u8(),
                    patch: r.u8(),
                },
                protocol_version: Version(r.u8()),
                accel_counts_per_ms2: r.f32(),
                mag_counts_per_ut: r.f32(),
                param_schema_version: r.u16(),
                param_count: r.u16(),
            }),
            MessageType::StreamControl => Message::StreamControl(StreamControl {
                command: StreamCommand::from_u8(r.u8()),
                streams: StreamSet(r.u8()),
                rate_hz: r.u16(),
            }),
            MessageType::ParamSet => Message::ParamSet(ParamSet {
                id: ParamId(r.u16()),
                value_bits: r.u32(),
            }),
            MessageType::ParamGet => Message::ParamGet(ParamGet {
                id: ParamId(r.u16()),
                bank: ParamBank::from_u8(r.u8()),
            }),
            MessageType::ParamValue => Message::ParamValue(ParamValue {
                id: ParamId(r.u16()),
                bank: ParamBank::from_u8(r.u8()),
                value_bits: r.u32(),
            }),
            MessageType::ParamCommit => Message::ParamCommit(ParamCommit { image_crc: r.u32() }),
            MessageType::CommitDone => Message::CommitDone(CommitDone {
                status: ErrorCode::from_u8(r.u8()),
                stored_crc: r.u32(),
            }),
            MessageType::ParamDiscard => Message::ParamDiscard,
            MessageType::FactoryReset => Message::FactoryReset(FactoryReset { key: r.u32() }),
            MessageType::Sample => Message::Sample(Sample {
                timestamp_us: r.u32(),
                counter: r.u32(),
                accel_raw: r.i16x3(),
                mag_set_raw: r.i16x3(),
                mag_reset_raw: r.i16x3(),
                temperature_raw: r.i16(),
                status: SampleStatus(r.u16()),
            }),
            MessageType::Heading => Message::Heading(Heading {
                timestamp_us: r.u32(),
                counter: r.u32(),
                heading_raw: r.u16(),
                true_heading_raw: r.u16(),
                roll_raw: r.i16(),
                pitch_raw: r.i16(),
                field_raw: r.u16(),
                dip_raw: r.i16(),
                flags: HeadingFlags(r.u16()),
            }),
            MessageType::Status => Message::Status(Status {
                error: DeviceError::from_u8(r.u8()),
                uptime_s: r.u32(),
                rx_frames_ok: r.u32(),
                rx_bad_crc: r.u32(),
                rx_framing_errors: r.u32(),
                samples_dropped: r.u32(),
            }),
        })
    }
}
