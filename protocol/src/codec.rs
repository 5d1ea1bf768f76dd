//! `tokio_util::codec` adapter (feature `codec`).
//!
//! Decode errors are yielded as `Ok(Some(Err(e)))` items rather than as the
//! codec's `Err`, because a `FramedRead` stops at the first `Err` and a
//! corrupted byte on a serial line must not end the session.

use bytes::{Buf, BufMut, BytesMut};

use crate::decoder::{DecodeError, DecodeStats, Decoder};
use crate::frame::{EncodeError, Frame};

/// Codec for `FramedRead`/`FramedWrite`/`Framed` over a byte stream.
#[derive(Debug, Clone, Default)]
pub struct FrameCodec {
    decoder: Decoder,
    scratch: Vec<u8>,
}

impl FrameCodec {
    pub fn new() -> Self {
        Self::default()
    }

    /// Counters of the inner decoder.
    pub fn stats(&self) -> &DecodeStats {
        self.decoder.stats()
    }
}

impl tokio_util::codec::Decoder for FrameCodec {
    type Item = Result<Frame, DecodeError>;
    type Error = std::io::Error;

    fn decode(&mut self, src: &mut BytesMut) -> Result<Option<Self::Item>, Self::Error> {
        loop {
            if let Some(item) = self.decoder.next_frame() {
                return Ok(Some(item));
            }
            if src.is_empty() {
                return Ok(None);
            }
            let taken = self.decoder.push(src);
            src.advance(taken);
        }
    }
}

impl tokio_util::codec::Encoder<&Frame> for FrameCodec {
    type Error = std::io::Error;

    fn encode(&mut self, frame: &Frame, dst: &mut BytesMut) -> Result<(), Self::Error> {
        self.scratch.clear();
        frame
            .encode_into(&mut self.scratch)
            .map_err(|e: EncodeError| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
        dst.put_slice(&self.scratch);
        Ok(())
    }
}

impl tokio_util::codec::Encoder<Frame> for FrameCodec {
    type Error = std::io::Error;

    fn encode(&mut self, frame: Frame, dst: &mut BytesMut) -> Result<(), Self::Error> {
        tokio_util::codec::Encoder::<&Frame>::encode(self, &frame, dst)
    }
}
