//! Frame encoder: sync, header, payload, CRC.

use crate::decoder::Frame;
use crate::frame::{
    Header, Version, FRAME_CRC, MAX_PAYLOAD_LEN, PAYLOAD_LEN_OFFSET, PAYLOAD_OFFSET, SYNC, SYNC_LEN,
};
use crate::message::Message;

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
