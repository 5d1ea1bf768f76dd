//! Frame layout: sync bytes, header, payload, CRC-16.
//!
//! ```text
//! offset  size  field
//! 0       2     sync            0xC0 0x4D (not covered by the CRC)
//! 2       1     version         major << 4 | minor
//! 3       1     message type
//! 4       1     flags           1.2: bit 0 REPLY (the sequence is the request's); others reserved, send 0 (spec 2.3)
//! 5       2     sequence        u16 LE
//! 7       2     payload length  u16 LE, at most MAX_PAYLOAD_LEN
//! 9       n     payload
//! 9+n     2     CRC-16/XMODEM   u16 LE over bytes 2 .. 9+n
//! ```
//!
//! Offsets are derived from the field lengths so that the table above, the
//! decoder and the encoder cannot drift apart. This module owns the layout
//! in both directions: [`Frame`] and its encoder, and [`RawHeader`], the
//! header as the decoder reads it from the front of a candidate.

use crc::{Crc, Table, CRC_16_XMODEM};

use crate::message::Message;
use crate::version::Version;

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

/// The fields of a frame header that survive decoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Header {
    /// Version the sender wrote; its major always equals ours once decoded.
    pub version: Version,
    /// Raw message type code (see [`crate::MessageType`]).
    pub msg_type: u8,
    /// Flag bits: 1.2 defines [`Header::REPLY`]; none are defined in 1.0 and
    /// 1.1, so a delivered frame of those versions has 0 here. A newer minor
    /// version's bits are kept visible, but this crate attaches no meaning
    /// to them.
    pub flags: u8,
    /// Sender's sequence number; in a 1.2 reply ([`Header::is_reply`]) the
    /// sequence of the request it answers.
    pub seq: u16,
}

impl Header {
    /// Header flag bit 0 (protocol 1.2): this frame answers the command
    /// whose sequence number is in `seq` (`docs/protocol.md` 3.1).
    pub const REPLY: u8 = 0x01;

    /// Whether this frame names the request it answers: a frame of 1.2 or a
    /// later minor with [`Header::REPLY`] set. Then `seq` is the request's
    /// sequence number, not the sender's own counter.
    pub const fn is_reply(&self) -> bool {
        self.version.names_requests() && self.flags & Self::REPLY != 0
    }
}

/// A decoded frame: the header fields and the typed message.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub header: Header,
    pub message: Message,
}

/// The header fields of a candidate frame, read from the first
/// [`PAYLOAD_OFFSET`] bytes before anything is known to be genuine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct RawHeader {
    pub(crate) version: Version,
    pub(crate) msg_type: u8,
    pub(crate) flags: u8,
    pub(crate) seq: u16,
    pub(crate) payload_len: usize,
}

impl RawHeader {
    /// Reads the header of the candidate at the front of `bytes`, which
    /// starts with the sync; `None` until [`PAYLOAD_OFFSET`] bytes are there.
    pub(crate) fn read(bytes: &[u8]) -> Option<Self> {
        let head = bytes.get(..PAYLOAD_OFFSET)?;
        let byte = |i: usize| head.get(i).copied().unwrap_or(0);
        let le16 = |i: usize| u16::from_le_bytes([byte(i), byte(i + 1)]);
        Some(Self {
            version: Version(byte(VERSION_OFFSET)),
            msg_type: byte(MSG_TYPE_OFFSET),
            flags: byte(FLAGS_OFFSET),
            seq: le16(SEQ_OFFSET),
            payload_len: usize::from(le16(PAYLOAD_LEN_OFFSET)),
        })
    }

    /// Length of the whole frame this header announces, sync to CRC.
    pub(crate) fn frame_len(&self) -> usize {
        FRAME_OVERHEAD + self.payload_len
    }

    pub(crate) fn header(&self) -> Header {
        Header {
            version: self.version,
            msg_type: self.msg_type,
            flags: self.flags,
            seq: self.seq,
        }
    }
}

/// The CRC check of a complete candidate `frame` (sync to CRC, exactly
/// `frame_len` bytes): `Err((received, computed))` on a mismatch.
pub(crate) fn check_crc(frame: &[u8]) -> Result<(), (u16, u16)> {
    let crc_offset = frame.len().saturating_sub(CRC_LEN);
    let covered = frame.get(SYNC_LEN..crc_offset).unwrap_or_default();
    let computed = FRAME_CRC.checksum(covered);
    let tail = frame.get(crc_offset..).unwrap_or_default();
    let received = match tail {
        [lo, hi] => u16::from_le_bytes([*lo, *hi]),
        _ => !computed,
    };
    if computed == received {
        Ok(())
    } else {
        Err((received, computed))
    }
}

/// The payload bytes of a complete frame.
pub(crate) fn payload_of(frame: &[u8]) -> &[u8] {
    frame
        .get(PAYLOAD_OFFSET..frame.len().saturating_sub(CRC_LEN))
        .unwrap_or_default()
}

/// Why a message could not be framed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// Only possible for `Message::Unknown` with an oversize raw payload.
    #[error("payload length {len} exceeds the maximum of {max}", max = MAX_PAYLOAD_LEN)]
    PayloadTooLong { len: usize },
}

impl Frame {
    /// A frame of the current protocol version with no flags set.
    pub fn new(seq: u16, message: Message) -> Self {
        Self {
            header: Header {
                version: Version::CURRENT,
                msg_type: message.msg_type(),
                flags: 0,
                seq,
            },
            message,
        }
    }

    /// Appends the encoded frame to `out` and returns its length. The type
    /// code comes from the message; version, flags and sequence from the
    /// header (so a received frame can be relayed unchanged).
    pub fn encode_into(&self, out: &mut Vec<u8>) -> Result<usize, EncodeError> {
        write_frame(
            self.header.version,
            self.header.flags,
            self.header.seq,
            &self.message,
            out,
        )
    }

    /// The encoded frame as a new vector.
    pub fn to_bytes(&self) -> Result<Vec<u8>, EncodeError> {
        let mut out = Vec::new();
        self.encode_into(&mut out)?;
        Ok(out)
    }
}

/// Encodes `message` as a current-version frame with no flags and sequence
/// `seq`, appending it to `out`; returns the frame length.
pub fn encode_into(message: &Message, seq: u16, out: &mut Vec<u8>) -> Result<usize, EncodeError> {
    write_frame(Version::CURRENT, 0, seq, message, out)
}

/// Encodes `message` as a current-version frame with sequence `seq`.
pub fn encode(message: &Message, seq: u16) -> Result<Vec<u8>, EncodeError> {
    let mut out = Vec::with_capacity(64);
    encode_into(message, seq, &mut out)?;
    Ok(out)
}

/// Encodes `message` as a current-version (1.2) **reply** to the command
/// sent with sequence `request_seq`: header flag [`Header::REPLY`] set and
/// the header's sequence equal to `request_seq` (`docs/protocol.md` 3.1).
pub fn encode_reply(message: &Message, request_seq: u16) -> Result<Vec<u8>, EncodeError> {
    let mut out = Vec::with_capacity(64);
    write_frame(
        Version::CURRENT,
        Header::REPLY,
        request_seq,
        message,
        &mut out,
    )?;
    Ok(out)
}

/// Encodes `message` with the given header fields, appending it to `out`;
/// returns the frame length. For a peer of an older version (a simulator of
/// 1.0 or 1.1 firmware) and for replies (`flags` = [`Header::REPLY`]).
pub fn encode_as(
    version: Version,
    flags: u8,
    seq: u16,
    message: &Message,
    out: &mut Vec<u8>,
) -> Result<usize, EncodeError> {
    write_frame(version, flags, seq, message, out)
}

/// On error `out` is left exactly as it was.
fn write_frame(
    version: Version,
    flags: u8,
    seq: u16,
    message: &Message,
    out: &mut Vec<u8>,
) -> Result<usize, EncodeError> {
    let begin = out.len();
    out.extend_from_slice(&SYNC);
    out.push(version.0);
    out.push(message.msg_type());
    out.push(flags);
    out.extend_from_slice(&seq.to_le_bytes());
    out.extend_from_slice(&[0, 0]); // payload length, patched below
    message.write_payload(out);

    let len = out.len() - begin - PAYLOAD_OFFSET;
    let len16 = match u16::try_from(len) {
        Ok(l) if len <= MAX_PAYLOAD_LEN => l,
        _ => {
            out.truncate(begin);
            return Err(EncodeError::PayloadTooLong { len });
        }
    };
    if let Some(field) = out.get_mut(begin + PAYLOAD_LEN_OFFSET..begin + PAYLOAD_OFFSET) {
        field.copy_from_slice(&len16.to_le_bytes());
    }
    let crc = FRAME_CRC.checksum(out.get(begin + SYNC_LEN..).unwrap_or_default());
    out.extend_from_slice(&crc.to_le_bytes());
    Ok(out.len() - begin)
}
