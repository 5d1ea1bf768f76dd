//! Wire protocol between compassd and the AMR compass module.
//!
//! The module is a 3-axis accelerometer plus a 3-axis AMR magnetometer with
//! set/reset straps. This crate is *sans-IO*: it turns bytes into typed
//! [`Frame`]s and back, and knows the parameter schema, but never touches a
//! port, a clock or a thread, so the daemon, the simulator and the fuzzer
//! all share exactly the same code. The normative description of the format
//! is `docs/protocol.md`; its test vectors are checked against this crate.
//!
//! Guarantees relied upon by callers:
//! * no panic on any input, and memory bounded by [`MAX_FRAME_LEN`] per
//!   decoder regardless of length fields;
//! * decode errors are items, never the end of a stream: the decoder
//!   resynchronises one byte after a false sync, so no valid frame is lost;
//! * every rejected candidate is counted in [`DecodeStats`];
//! * time is an argument: the decoder's idle flush
//!   ([`Decoder::handle_bytes`], [`Decoder::poll_timeout`]) and the host
//!   [`Client`] (request/reply matching, retries, the verified write-back
//!   whose [`WriteOutcome`] never misreports the committed image) take `now`
//!   and return deadlines; nothing here reads a clock.
//!
//! ```
//! use compassd_protocol::{encode, Decoder, Message, ParamCommit};
//!
//! let bytes = encode(&Message::ParamCommit(ParamCommit { image_crc: 0x1234_5678 }), 7)?;
//! let mut decoder = Decoder::new();
//! let frames: Vec<_> = decoder.feed(&bytes).collect();
//! assert_eq!(frames.len(), 1);
//! # Ok::<(), compassd_protocol::EncodeError>(())
//! ```

// Modules in dependency order: each uses only those above it.
//
// * `macros`, `wire`, `version`, `code`: the bottom layer (coded-enum macros,
//   little-endian field access, the version byte, the wire error code).
// * `params`: schema v1 and the parameter image (validation answers with an
//   `ErrorCode`).
// * `message`: typed payloads; knows nothing of frames.
// * `frame`: the frame layout in both directions: `Frame`, its encoder, the
//   header reader and the CRC check.
// * `decoder`: the streaming, resynchronising receiver built on `frame`.
// * `client`: the sans-IO host client (request/reply, retries, write-back).
// * `hid`, `codec`: transports and adapters on top.
mod macros;

mod code;
mod version;
mod wire;

mod params;
// * `params_v2`: schema v2, v1 plus the temperature coefficients (docs/protocol.md 5.6).
mod params_v2;

mod message;

mod frame;

mod decoder;

mod client;
#[cfg(feature = "codec")]
mod codec;
mod hid;

pub use client::{
    Client, ClientConfig, Event, LinkFaults, Reading, ReadingDoubt, Readings, RequestError,
    RequestId, Step, UnknownReason, WriteFailure, WriteOutcome, MAX_READ_PASSES,
};
pub use code::ErrorCode;
#[cfg(feature = "codec")]
pub use codec::FrameCodec;
pub use decoder::{DecodeError, DecodeStats, Decoder, Feed, DEFAULT_IDLE_TIMEOUT};
pub use frame::{
    encode, encode_as, encode_into, encode_reply, frame_crc, EncodeError, Frame, Header,
    FRAME_OVERHEAD, HEADER_LEN, MAX_FRAME_LEN, MAX_PAYLOAD_LEN, SYNC,
};
pub use hid::{
    hid_report_stream_bytes, hid_reports, HID_MAX_CHUNK, HID_REPORT_ID_IN, HID_REPORT_ID_OUT,
    HID_REPORT_LEN,
};
pub use message::{
    Ack, CommitDone, DeviceError, DeviceInfo, FactoryReset, FirmwareVersion, Heading, HeadingFlags,
    Incompatibility, Message, MessageType, Nak, ParamBank, ParamCommit, ParamGet, ParamSet,
    ParamValue, RateSet, Sample, SampleStatus, Status, StreamCommand, StreamControl, StreamSet,
    MODEL_LEN, RATE_TABLE_HZ, TRUE_HEADING_UNKNOWN,
};
pub use params::{
    crc32c, ParamId, ParamImage, ParamInfo, ParamKind, MAX_BIAS_COUNTS, MAX_MATRIX_ELEMENT,
    PARAM_COUNT, PARAM_IMAGE_LEN, PARAM_SCHEMA, PARAM_SCHEMA_VERSION,
};
pub use params_v2::{
    ParamImageV2, FACTORY_REFERENCE_C, MAX_BIAS_TEMPCO_COUNTS_PER_C, MAX_SCALE_TEMPCO_PER_C,
    MIN_TEMPERATURE_DENOMINATOR, PARAM_COUNT_V2, PARAM_IMAGE_LEN_V2, PARAM_SCHEMA_VERSION_V2,
    REFERENCE_RANGE_C, TEMPERATURE_SLOTS, TEMPERATURE_SLOT_NAMES,
};
pub use version::Version;
