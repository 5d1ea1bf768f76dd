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
use crate::params::{ParamId, PARAM_COUNT, PARAM_SCHEMA_VERSION};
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
    /// Protocol 1.2: asks for a STATUS now.
    StatusRequest = 0x51,
}

impl MessageType {
    /// Every known type, in code order.
    pub const ALL: [MessageType; 16] = [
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
        MessageType::StatusRequest,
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
            0x51 => MessageType::StatusRequest,
            _ => return None,
        })
    }

    /// Minimum payload length; longer payloads are accepted.
    pub const fn wire_len(self) -> usize {
        match self {
            MessageType::Ack => Ack::WIRE_LEN,
            MessageType::Nak => Nak::WIRE_LEN,
            MessageType::DeviceInfoRequest
            | MessageType::ParamDiscard
            | MessageType::StatusRequest => 0,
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

/// The thresholds behind HEADING's condition flags (`docs/protocol.md`
/// 4.12.1), as functions so a device, the simulator and a host that
/// recomputes the flags from SAMPLEs all draw the same lines.
impl HeadingFlags {
    /// g, m/s² (standard gravity).
    pub const STANDARD_GRAVITY_MS2: f64 = 9.80665;
    /// ACCEL_DYNAMIC when `| |a| - g |` exceeds this, m/s² (≈ 0.05 g: a
    /// horizontal acceleration this large tilts the apparent vertical by
    /// about 3°, which moves the heading by up to 3° · tan(dip)).
    pub const ACCEL_DYNAMIC_MAGNITUDE_MS2: f64 = 0.5;
    /// ACCEL_DYNAMIC also when the standard deviation of `|a|` over the last
    /// [`ACCEL_DYNAMIC_WINDOW_S`](Self::ACCEL_DYNAMIC_WINDOW_S) exceeds this,
    /// m/s² (a boat in a seaway, a car on a rough road: the mean can be g
    /// while single samples are not).
    pub const ACCEL_DYNAMIC_STD_MS2: f64 = 0.3;
    /// Window of the `|a|` standard deviation, s.
    pub const ACCEL_DYNAMIC_WINDOW_S: f64 = 1.0;
    /// TILT_LIMIT when `|roll|` or `|pitch|` exceeds this, degrees: beyond
    /// it the horizontal field is a small difference of large terms and an
    /// error of 1° in tilt costs several degrees of heading.
    pub const TILT_LIMIT_DEG: f64 = 70.0;
    /// FIELD_ANOMALY when `| |m| - F_ref |` exceeds this fraction of `F_ref`.
    pub const FIELD_ANOMALY_FRACTION: f64 = 0.10;
    /// FIELD_ANOMALY when `|dip - dip_ref|` exceeds this, degrees.
    pub const FIELD_ANOMALY_DIP_DEG: f64 = 5.0;
    /// FIELD_ANOMALY whenever `|m|` is outside this range, µT (the
    /// geomagnetic field is 22 to 67 µT everywhere on the surface).
    pub const FIELD_PLAUSIBLE_UT: (f64, f64) = (20.0, 70.0);
    /// Time constant of the running references `F_ref` and `dip_ref`, s.
    pub const FIELD_REFERENCE_TAU_S: f64 = 60.0;

    /// TILT_LIMIT for a solution's roll and pitch.
    pub fn tilt_limit(roll_deg: f64, pitch_deg: f64) -> bool {
        roll_deg.abs() > Self::TILT_LIMIT_DEG || pitch_deg.abs() > Self::TILT_LIMIT_DEG
    }

    /// ACCEL_DYNAMIC from this sample's `|a|` and the window's standard
    /// deviation of `|a|` (both m/s²).
    pub fn accel_dynamic(accel_norm_ms2: f64, window_std_ms2: f64) -> bool {
        (accel_norm_ms2 - Self::STANDARD_GRAVITY_MS2).abs() > Self::ACCEL_DYNAMIC_MAGNITUDE_MS2
            || window_std_ms2 > Self::ACCEL_DYNAMIC_STD_MS2
    }

    /// FIELD_ANOMALY from this sample's `|m|` and dip against the running
    /// references (`None` until the device has one: only the plausible
    /// range applies then).
    pub fn field_anomaly(field_ut: f64, dip_deg: f64, reference: Option<(f64, f64)>) -> bool {
        let (lo, hi) = Self::FIELD_PLAUSIBLE_UT;
        if !(lo..=hi).contains(&field_ut) {
            return true;
        }
        reference.is_some_and(|(f_ref, dip_ref)| {
            (field_ut - f_ref).abs() > Self::FIELD_ANOMALY_FRACTION * f_ref
                || (dip_deg - dip_ref).abs() > Self::FIELD_ANOMALY_DIP_DEG
        })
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
    /// Output rates STREAM_CONTROL accepts (protocol 1.1). `None` when the
    /// payload ends before the field (a 1.0 device): the rates are then
    /// unknown, and a host learns them only from NAK `INVALID_ARGUMENT`.
    pub supported_rates: Option<RateSet>,
}

impl DeviceInfo {
    /// Minimum payload: the 1.0 layout. 1.1 appends `supported_rates`.
    pub const WIRE_LEN: usize = MODEL_LEN + 4 + 3 + 1 + 4 + 4 + 2 + 2;
    /// Payload length of a 1.1 DEVICE_INFO (with `supported_rates`).
    pub const WIRE_LEN_V1_1: usize = Self::WIRE_LEN + 2;

    /// Packs `name` into the NUL-padded model field, truncating at 16 bytes.
    pub fn model_field(name: &str) -> [u8; MODEL_LEN] {
        let mut out = [0u8; MODEL_LEN];
        for (dst, src) in out.iter_mut().zip(name.bytes()) {
            *dst = src;
        }
        out
    }

    /// Whether a host built on this crate may talk to the device; see
    /// [`check_compatible`](Self::check_compatible) for the reason.
    pub fn is_compatible(&self) -> bool {
        self.check_compatible().is_ok()
    }

    /// The check a host makes wherever it opens a device, before sending any
    /// other command (`docs/protocol.md` 4.4): the same protocol major, a
    /// parameter schema this crate knows (1, or 2 of 5.6), and the parameter
    /// count that schema defines. A device that reports 27 parameters under schema 1
    /// is not a schema-1 device, whatever it says, and writing a 26-slot
    /// image to it would commit something neither side can describe.
    pub fn check_compatible(&self) -> Result<(), Incompatibility> {
        if !self.protocol_version.is_supported() {
            return Err(Incompatibility::ProtocolMajor {
                device: self.protocol_version,
                host: Version::CURRENT,
            });
        }
        // Schema 2 (docs/protocol.md 5.6) is schema 1 with the temperature slots appended.
        let expected = match self.param_schema_version {
            PARAM_SCHEMA_VERSION => PARAM_COUNT,
            crate::params::PARAM_SCHEMA_VERSION_V2 => crate::params::PARAM_COUNT_V2,
            _ => {
                return Err(Incompatibility::Schema {
                    device: self.param_schema_version,
                    host: crate::params::PARAM_SCHEMA_VERSION_V2,
                })
            }
        };
        if usize::from(self.param_count) != expected {
            return Err(Incompatibility::ParamCount {
                schema: self.param_schema_version,
                device: self.param_count,
                expected: expected as u16,
            });
        }
        Ok(())
    }

    /// Whether the device produces `rate_hz`: `Some(true/false)` from a 1.1
    /// device's `supported_rates`, `None` when it did not say (1.0, or an
    /// empty set, which a 1.1 device must not send).
    pub fn supports_rate(&self, rate_hz: u16) -> Option<bool> {
        self.supported_rates
            .filter(|r| !r.is_empty())
            .map(|r| r.contains_hz(rate_hz))
    }

    /// Model name up to the first NUL; `None` if it is not UTF-8.
    pub fn model_str(&self) -> Option<&str> {
        let end = self.model.iter().position(|b| *b == 0).unwrap_or(MODEL_LEN);
        std::str::from_utf8(self.model.get(..end)?).ok()
    }
}

/// Why a host must not talk to a device (beyond DEVICE_INFO).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Incompatibility {
    /// The device speaks another protocol major version.
    #[error("the module speaks protocol {device}; this host speaks {host} (a different major)")]
    ProtocolMajor { device: Version, host: Version },
    /// The device's parameter schema is not one this host knows.
    #[error("the module's parameter schema is {device}; this host knows schemas 1 to {host}")]
    Schema { device: u16, host: u16 },
    /// The schema is known but the device reports a different parameter count.
    #[error("the module reports {device} parameters under schema {schema}, which has {expected}")]
    ParamCount {
        schema: u16,
        device: u16,
        expected: u16,
    },
}

/// The output rates a protocol 1.1 DEVICE_INFO can announce, in Hz, by bit
/// position (bit `i` of [`RateSet`] is `RATE_TABLE_HZ[i]`). A fixed table
/// keeps the field two bytes long and DEVICE_INFO of fixed length, so a
/// later minor version can still append fields after it.
pub const RATE_TABLE_HZ: [u16; 16] = [
    1, 2, 5, 10, 20, 25, 40, 50, 80, 100, 125, 200, 250, 400, 500, 1000,
];

/// The set of output rates a device supports (DEVICE_INFO, protocol 1.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct RateSet(pub u16);

impl RateSet {
    /// The set holding exactly the listed rates; rates not in
    /// [`RATE_TABLE_HZ`] are left out (they cannot be announced).
    pub fn from_hz(rates: &[u16]) -> Self {
        let mut bits = 0u16;
        for (i, hz) in RATE_TABLE_HZ.iter().enumerate() {
            if rates.contains(hz) {
                bits |= 1 << i;
            }
        }
        RateSet(bits)
    }

    pub const fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// Whether `rate_hz` is in the set.
    pub fn contains_hz(self, rate_hz: u16) -> bool {
        self.iter_hz().any(|hz| hz == rate_hz)
    }

    /// The rates in the set, ascending.
    pub fn iter_hz(self) -> impl Iterator<Item = u16> {
        RATE_TABLE_HZ
            .into_iter()
            .enumerate()
            .filter(move |(i, _)| self.0 & (1 << i) != 0)
            .map(|(_, hz)| hz)
    }

    /// The supported rate closest to `rate_hz` (the higher one on a tie), so
    /// a host can say what it will use instead of being refused.
    pub fn nearest(self, rate_hz: u16) -> Option<u16> {
        self.iter_hz()
            .min_by_key(|hz| (hz.abs_diff(rate_hz), std::cmp::Reverse(*hz)))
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

    /// [`temperature_c`](Self::temperature_c), or `None` when the sample has TEMPERATURE_INVALID: then no
    /// temperature correction applies (`docs/protocol.md` 5.6: `ΔT = 0`).
    pub fn valid_temperature_c(&self) -> Option<f64> {
        (!self.status.contains(SampleStatus::TEMPERATURE_INVALID)).then(|| self.temperature_c())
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
    /// A field has bits set that the frame's (known) minor version reserves.
    ReservedBits { field: &'static str, bits: u16 },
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
    /// Protocol 1.2: asks for a STATUS now (a 1.1 module answers NAK
    /// `UNKNOWN_MESSAGE`).
    StatusRequest,
    Unknown {
        msg_type: u8,
        payload: Vec<u8>,
    },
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
            Message::StatusRequest => MessageType::StatusRequest,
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
            Message::DeviceInfoRequest | Message::ParamDiscard | Message::StatusRequest => {}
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
                if let Some(rates) = m.supported_rates {
                    w.u16(rates.0);
                }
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

    /// Decodes a payload whose frame CRC has already been checked, sent in
    /// a frame of `version` (whose major is ours). Reserved bits are checked
    /// only for a minor version this crate knows: a newer minor may define
    /// them.
    pub(crate) fn from_payload(
        version: Version,
        msg_type: u8,
        payload: &[u8],
    ) -> Result<Message, PayloadError> {
        let message = Self::from_payload_unchecked(msg_type, payload)?;
        if version.minor() <= Version::CURRENT.minor() {
            if let Some((field, bits)) = message.reserved_bits() {
                return Err(PayloadError::ReservedBits { field, bits });
            }
        }
        Ok(message)
    }

    /// The first field with reserved bits set (as of this crate's version),
    /// by name, and those bits.
    fn reserved_bits(&self) -> Option<(&'static str, u16)> {
        let (field, bits) = match self {
            Message::Sample(m) => ("SAMPLE status", m.status.reserved_bits()),
            Message::Heading(m) => ("HEADING flags", m.flags.reserved_bits()),
            Message::StreamControl(m) => (
                "STREAM_CONTROL streams",
                u16::from(m.streams.reserved_bits()),
            ),
            _ => return None,
        };
        (bits != 0).then_some((field, bits))
    }

    fn from_payload_unchecked(msg_type: u8, payload: &[u8]) -> Result<Message, PayloadError> {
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
            MessageType::StatusRequest => Message::StatusRequest,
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
                supported_rates: (payload.len() >= DeviceInfo::WIRE_LEN_V1_1)
                    .then(|| RateSet(r.u16())),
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
