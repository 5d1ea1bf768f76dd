//! What arrives at the port, judged by the protocol's own decoder: a port that is not the module (another
//! device, the wrong baud rate) sends bytes of which no frame decodes, and that is said as such instead of
//! "the module did not answer, check the cable".
//!
//! [`Watched`] wraps the transport the link reads: it counts the bytes read and feeds a copy to a
//! [`compassd_protocol::Decoder`] of its own (the link's decoder is inside the host's driver task), counting
//! the frames that decode.

use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};

use compassd_protocol::Decoder;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};

/// What came in on one opening of the port.
#[derive(Debug, Default)]
pub(crate) struct Seen {
    bytes: AtomicU64,
    frames: AtomicU64,
    decoder: Mutex<Decoder>,
}

impl Seen {
    /// Bytes read.
    pub(crate) fn bytes(&self) -> u64 {
        self.bytes.load(Ordering::Relaxed)
    }

    /// Valid frames decoded (CRC and header right), of any message type.
    pub(crate) fn frames(&self) -> u64 {
        self.frames.load(Ordering::Relaxed)
    }

    fn observe(&self, data: &[u8]) {
        if data.is_empty() {
            return;
        }
        self.bytes.fetch_add(data.len() as u64, Ordering::Relaxed);
        let mut d = self
            .decoder
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let ok = d.feed(data).filter(Result::is_ok).count();
        self.frames.fetch_add(ok as u64, Ordering::Relaxed);
    }

    /// Why nothing answered, from what arrived: nothing at all, or bytes in which no frame decodes. `None`
    /// once a frame decoded (the module is there: the failure is something else).
    pub(crate) fn diagnosis(&self, baud: u32) -> Option<String> {
        match (self.bytes(), self.frames()) {
            (_, f) if f > 0 => None,
            (0, _) => Some(
                "nothing arrives from the port: is the module powered and plugged in, and is this its port? \
                 check the cable"
                    .into(),
            ),
            (n, _) => Some(format!(
                "bytes arrive but no valid frame in {n} bytes (wrong baud rate or not a compassd module?): check \
                 device.baud ({baud}) and that the port is the compass module's (`compassd devices`)"
            )),
        }
    }
}

/// A transport whose reads are counted and decoded into [`Seen`].
pub(crate) struct Watched<T> {
    inner: T,
    seen: Arc<Seen>,
}

impl<T> Watched<T> {
    /// Wraps `inner`; what it reads is counted in `seen`.
    pub(crate) fn new(inner: T, seen: Arc<Seen>) -> Self {
        Self { inner, seen }
    }
}

impl<T: AsyncRead + Unpin> AsyncRead for Watched<T> {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let r = Pin::new(&mut self.inner).poll_read(cx, buf);
        if let Poll::Ready(Ok(())) = &r {
            self.seen
                .observe(buf.filled().get(before..).unwrap_or_default());
        }
        r
    }
}

impl<T: AsyncWrite + Unpin> AsyncWrite for Watched<T> {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        data: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.inner).poll_write(cx, data)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.inner).poll_shutdown(cx)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use tokio::io::{AsyncReadExt as _, AsyncWriteExt as _};

    #[tokio::test]
    async fn noise_is_bytes_without_a_frame_and_a_frame_is_the_module() {
        let seen = Arc::new(Seen::default());
        let (a, mut b) = tokio::io::duplex(4096);
        let mut w = Watched::new(a, seen.clone());
        assert!(seen
            .diagnosis(115_200)
            .unwrap()
            .starts_with("nothing arrives"));
        // A fixed pseudo-random stream (xorshift): no valid frame by chance (CRC-protected).
        let mut x = 0x2545_f491_4f6c_dd1d_u64;
        let noise: Vec<u8> = (0..3000)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                x as u8
            })
            .collect();
        b.write_all(&noise).await.unwrap();
        let mut buf = vec![0u8; 4096];
        let mut got = 0;
        while got < noise.len() {
            got += w.read(&mut buf).await.unwrap();
        }
        let why = seen.diagnosis(115_200).unwrap();
        assert!(
            why.contains("no valid frame in 3000 bytes") && why.contains("wrong baud rate"),
            "{why}"
        );
        let frame =
            compassd_protocol::encode(&compassd_protocol::Message::DeviceInfoRequest, 7).unwrap();
        b.write_all(&frame).await.unwrap();
        while seen.frames() == 0 {
            let _ = w.read(&mut buf).await.unwrap();
        }
        assert_eq!(seen.diagnosis(115_200), None);
    }
}
