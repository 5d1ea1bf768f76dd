//! Frame layout: sync bytes, header, payload, CRC-16.
//!
//! ```text
//! offset  size  field
//! 0       2     sync            0xC0 0x4D (not covered by the CRC)
//! 2       1     version         major << 4 | minor
//! 3       1     message type
//! 4       1     flags           none defined in 1.x; send 0, ignore on receipt
//! 5       2     sequence        u16 LE
//! 7       2     payload length  u16 LE, at most MAX_PAYLOAD_LEN
//! 9       n     payload
//! 9+n     2     CRC-16/XMODEM   u16 LE over bytes 2 .. 9+n
//! ```
//!
//! Offsets are derived from the field lengths so that the table above, the
//! decoder and the encoder cannot drift apart.

use crc::{Crc, Table, CRC_16_XMODEM};

/// The two bytes that start every frame. 0xC0 is rare in small
/// little-endian sensor values and 0x4D is ASCII 'M' (magnetometer).
pub const SYNC: [u8; 2] = [0xC0, 0x4D];

pub(crate) const SYNC_LEN: usize = 2;
pub(crate) const VERSION_LEN: usize = 1;
pub(crate) const MSG_TYPE_LEN: usize = 1;
pub(crate) const FLAGS_LEN: usize = 1;
pub(crate) const SEQ_LEN: usize = 2;
pub(crate) const PAYLOAD_LEN_LEN: usize = 2;
pub(crate) const CRC_LEN: usize = 2;

pub(crate) const VERSION_OFFSET: usize = SYNC_LEN;
pub(crate) const MSG_TYPE_OFFSET: usize = VERSION_OFFSET + VERSION_LEN;
pub(crate) const FLAGS_OFFSET: usize = MSG_TYPE_OFFSET + MSG_TYPE_LEN;
pub(crate) const SEQ_OFFSET: usize = FLAGS_OFFSET + FLAGS_LEN;
pub(crate) const PAYLOAD_LEN_OFFSET: usize = SEQ_OFFSET + SEQ_LEN;
pub(crate) const PAYLOAD_OFFSET: usize = PAYLOAD_LEN_OFFSET + PAYLOAD_LEN_LEN;

/// Bytes covered by the CRC before the payload (version .. payload length).
pub const HEADER_LEN: usize = PAYLOAD_OFFSET - SYNC_LEN;

/// Largest payload a frame may carry. A receiver rejects a larger length
/// field as soon as it has read the header, before buffering the payload.
pub const MAX_PAYLOAD_LEN: usize = 512;

/// Bytes a frame adds around its payload (sync + header + CRC).
pub const FRAME_OVERHEAD: usize = SYNC_LEN + HEADER_LEN + CRC_LEN;

/// Largest possible frame; the decoder never buffers more than this
/// for one candidate frame.
pub const MAX_FRAME_LEN: usize = FRAME_OVERHEAD + MAX_PAYLOAD_LEN;

/// The frame CRC: CRC-16/XMODEM (poly 0x1021, init 0, no reflection,
/// no xor-out), slice-by-16 tables so a sample frame checks in tens of ns.
pub(crate) static FRAME_CRC: Crc<u16, Table<16>> = Crc::<u16, Table<16>>::new(&CRC_16_XMODEM);

/// CRC-16/XMODEM of `bytes`, as used for the frame check (header + payload).
pub fn frame_crc(bytes: &[u8]) -> u16 {
    FRAME_CRC.checksum(bytes)
}

/// Protocol version byte: major in the high nibble, minor in the low nibble.
///
/// A different major version means the framing or a message layout changed
/// incompatibly; a higher minor version only adds messages, fields at the
/// end of payloads or flag bits, all of which an older receiver ignores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Version(pub u8);

impl Version {
    /// The version this crate speaks: 1.0.
    pub const CURRENT: Version = Version::new(1, 0);

    /// Builds a version byte; `major` and `minor` are truncated to 4 bits.
    pub const fn new(major: u8, minor: u8) -> Self {
        Version(((major & 0x0F) << 4) | (minor & 0x0F))
    }

    pub const fn major(self) -> u8 {
        self.0 >> 4
    }

    pub const fn minor(self) -> u8 {
        self.0 & 0x0F
    }

    /// Whether frames of this version can be decoded by this crate.
    pub const fn is_supported(self) -> bool {
        self.major() == Self::CURRENT.major()
    }
}

impl std::fmt::Display for Version {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}.{}", self.major(), self.minor())
    }
}

/// The fields of a frame header that survive decoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Header {
    /// Version the sender wrote; its major always equals ours once decoded.
    pub version: Version,
    /// Raw message type code (see [`crate::MessageType`]).
    pub msg_type: u8,
    /// Flag bits; none are defined in 1.x. Kept so a newer minor version's
    /// bits are visible, but this crate attaches no meaning to them.
    pub flags: u8,
    /// Sender's sequence number; replies echo it in ACK/NAK.
    pub seq: u16,
}
