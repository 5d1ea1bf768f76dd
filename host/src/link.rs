//! The host side of the module's protocol over any byte transport: a reader task that decodes frames and
//! sorts them into replies and stream events, and a request/reply client with timeouts and retries.
//!
//! One command is outstanding at a time (the protocol's replies to DEVICE_INFO, PARAM_GET and PARAM_COMMIT
//! carry no sequence number, so they are matched by kind; ACK/NAK echo type and sequence and are matched
//! exactly). Stream events go to a bounded queue, [`EventReceiver`]; when the consumer falls behind, the
//! **oldest** events are dropped (and counted), so a slow consumer never stalls the link and, once it catches
//! up, it reads the freshest samples: for a heading service a stale heading is worth less than a new one.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use compassd_protocol::{
    encode, CommitDone, Decoder, DeviceInfo, ErrorCode, Heading, Message, ParamBank, ParamCommit,
    ParamGet, ParamId, ParamSet, Sample, Status, StreamCommand, StreamControl, StreamSet,
};
use thiserror::Error;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::sync::{mpsc, Notify};
use tokio::time::Instant;

/// Anything frames can travel over: a serial port, a pty, a HID bridge, an in-memory duplex.
pub trait ByteTransport: AsyncRead + AsyncWrite + Send + Unpin {}
impl<T: AsyncRead + AsyncWrite + Send + Unpin> ByteTransport for T {}

/// A boxed transport.
pub type BoxedTransport = Box<dyn ByteTransport>;

/// What the module streams.
#[derive(Debug, Clone, PartialEq)]
pub enum DeviceEvent {
    /// A raw sample, with the host time it arrived.
    Sample(Sample, Instant),
    /// The module's own corrected output, with the host time it arrived.
    Heading(Heading, Instant),
    /// A status report.
    Status(Status),
    /// The link closed (unplugged, read error); the text says why.
    Closed(String),
}

/// Why a command failed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LinkError {
    /// No reply in time, after the retries.
    #[error("the module did not answer {what} ({attempts} attempts of {timeout_ms} ms each): check the cable, the port and that nothing else has it open")]
    Timeout {
        /// The command.
        what: String,
        /// Timeout per attempt.
        timeout_ms: u64,
        /// Attempts made.
        attempts: u32,
    },
    /// The module refused the command.
    #[error("the module refused {what}: {}", nak_text(*.code))]
    Nak {
        /// The command.
        what: String,
        /// Its reason.
        code: ErrorCode,
    },
    /// The link is gone.
    #[error("the link to the module is closed: {0}")]
    Closed(String),
    /// A command could not be encoded (a host bug, not a link failure: the link is still up).
    #[error("cannot encode {what}")]
    Encode {
        /// The command.
        what: String,
        /// Why.
        #[source]
        source: compassd_protocol::EncodeError,
    },
    /// The module replied something that does not fit.
    #[error("unexpected reply to {what}: {reply}")]
    Unexpected {
        /// The command.
        what: String,
        /// The reply.
        reply: String,
    },
}

/// A readable reason for a NAK code: the protocol's meaning in words, then the code's name and number (the
/// protocol crate gives the codes no `Display`).
fn nak_text(code: ErrorCode) -> String {
    let words = match code {
        ErrorCode::Ok => "no error",
        ErrorCode::UnknownMessage => "the message type is not implemented",
        ErrorCode::MalformedPayload => "the payload is malformed",
        ErrorCode::UnknownParam => "unknown parameter id",
        ErrorCode::OutOfRange => "value outside the parameter's range",
        ErrorCode::Busy => "the module is busy",
        ErrorCode::WriteProtected => "the parameters are write-protected",
        ErrorCode::CrcMismatch => "the CRC does not match the staged image",
        ErrorCode::InvalidArgument => "a field holds a value that is not allowed",
        ErrorCode::StorageFailure => {
            "the module's storage failed (its previous image is still in force)"
        }
        ErrorCode::UnsupportedVersion => "the protocol version is not supported",
        ErrorCode::Other(_) => "an unassigned error code",
    };
    format!("{words} ({code:?}, code {})", code.to_u8())
}

/// The queue shared by the reader task and the [`EventReceiver`].
#[derive(Debug)]
struct EventQueue {
    events: Mutex<VecDeque<DeviceEvent>>,
    ready: Notify,
    closed: AtomicBool,
    dropped: AtomicU64,
}

/// The reader task's end of the event queue: pushing never blocks; a full queue loses its oldest event.
#[derive(Debug)]
struct EventSender(Arc<EventQueue>);

impl EventSender {
    fn push(&self, event: DeviceEvent) {
        let q = &self.0;
        {
            let mut events = q
                .events
                .lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner);
            if events.len() >= EVENT_CAPACITY {
                events.pop_front();
                q.dropped.fetch_add(1, Ordering::Relaxed);
            }
            events.push_back(event);
        }
        q.ready.notify_one();
    }
}

impl Drop for EventSender {
    fn drop(&mut self) {
        self.0.closed.store(true, Ordering::Release);
        self.0.ready.notify_one();
    }
}

/// The stream events of a [`DeviceLink`], oldest first. Bounded at [`EVENT_CAPACITY`]: a consumer that falls
/// behind loses the oldest events, never the newest (see [`EventReceiver::dropped`]).
#[derive(Debug)]
pub struct EventReceiver(Arc<EventQueue>);

impl EventReceiver {
    /// The next event; `None` once the reader task has stopped and every event was read. Cancel-safe (an
    /// event is only taken when it is returned), so it can sit in a `select!`.
    pub async fn recv(&mut self) -> Option<DeviceEvent> {
        loop {
            if let Some(e) = self.try_recv() {
                return Some(e);
            }
            if self.0.closed.load(Ordering::Acquire) {
                // The sender may have pushed its last event just before closing.
                return self.try_recv();
            }
            self.0.ready.notified().await;
        }
    }

    /// The next event if one is queued now.
    pub fn try_recv(&mut self) -> Option<DeviceEvent> {
        self.0
            .events
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .pop_front()
    }

    /// Events dropped so far because this receiver was behind (the oldest went).
    pub fn dropped(&self) -> u64 {
        self.0.dropped.load(Ordering::Relaxed)
    }
}

/// The host end of a module link.
pub struct DeviceLink {
    writer: tokio::io::WriteHalf<BoxedTransport>,
    replies: mpsc::Receiver<Message>,
    seq: u16,
    timeout: Duration,
    attempts: u32,
    reader: tokio::task::JoinHandle<()>,
}

impl std::fmt::Debug for DeviceLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DeviceLink")
            .field("seq", &self.seq)
            .finish_non_exhaustive()
    }
}

impl Drop for DeviceLink {
    fn drop(&mut self) {
        self.reader.abort();
    }
}

/// Capacity of the event channel: about 10 s of samples at 100 Hz.
pub const EVENT_CAPACITY: usize = 1024;

impl DeviceLink {
    /// Starts the reader task on `io`; returns the link and the stream of events.
    pub fn new(io: BoxedTransport, timeout: Duration) -> (Self, EventReceiver) {
        let (mut rd, writer) = tokio::io::split(io);
        let (reply_tx, replies) = mpsc::channel(64);
        let queue = Arc::new(EventQueue {
            events: Mutex::new(VecDeque::with_capacity(EVENT_CAPACITY)),
            ready: Notify::new(),
            closed: AtomicBool::new(false),
            dropped: AtomicU64::new(0),
        });
        let events = EventReceiver(queue.clone());
        let event_tx = EventSender(queue);
        let reader = tokio::spawn(async move {
            let mut decoder = Decoder::new();
            let mut buf = vec![0u8; 4096];
            let why = loop {
                let n = match rd.read(&mut buf).await {
                    Ok(0) => break "end of stream (device unplugged?)".to_owned(),
                    Ok(n) => n,
                    Err(e) => break format!("read error: {e}"),
                };
                let now = Instant::now();
                let chunk = buf.get(..n).unwrap_or_default();
                for item in decoder.feed(chunk) {
                    let frame = match item {
                        Ok(f) => f,
                        Err(e) => {
                            // The decoder's own stats count these.
                            tracing::debug!(error = %e, "frame rejected");
                            continue;
                        }
                    };
                    let event = match frame.message {
                        Message::Sample(s) => DeviceEvent::Sample(s, now),
                        Message::Heading(h) => DeviceEvent::Heading(h, now),
                        Message::Status(s) => DeviceEvent::Status(s),
                        Message::Unknown { msg_type, .. } => {
                            tracing::debug!(msg_type, "unknown message type ignored");
                            continue;
                        }
                        reply => {
                            // A reply nobody waits for (a late one after a timeout) is dropped.
                            let _ = reply_tx.try_send(reply);
                            continue;
                        }
                    };
                    event_tx.push(event);
                }
            };
            // The newest event: a full queue drops an old sample for it, never this.
            event_tx.push(DeviceEvent::Closed(why));
        });
        (
            Self {
                writer,
                replies,
                seq: 0,
                timeout,
                attempts: 3,
                reader,
            },
            events,
        )
    }

    async fn send(&mut self, what: &str, msg: &Message) -> Result<u16, LinkError> {
        self.seq = self.seq.wrapping_add(1);
        let bytes = encode(msg, self.seq).map_err(|source| LinkError::Encode {
            what: what.to_owned(),
            source,
        })?;
        self.writer
            .write_all(&bytes)
            .await
            .map_err(|e| LinkError::Closed(format!("write error: {e}")))?;
        self.writer
            .flush()
            .await
            .map_err(|e| LinkError::Closed(format!("write error: {e}")))?;
        Ok(self.seq)
    }

    /// Sends `msg` and waits for the reply that `accept` recognises (it returns `None` for replies that belong
    /// to something else). Resends on timeout; every command of the protocol is idempotent.
    async fn request<T>(
        &mut self,
        what: &str,
        msg: Message,
        accept: impl Fn(&Message, u8, u16) -> Option<Result<T, LinkError>>,
    ) -> Result<T, LinkError> {
        let msg_type = msg.msg_type();
        // Stale replies from an earlier, timed-out command must not answer this one.
        while self.replies.try_recv().is_ok() {}
        for _ in 0..self.attempts {
            let seq = self.send(what, &msg).await?;
            let deadline = Instant::now() + self.timeout;
            loop {
                match tokio::time::timeout_at(deadline, self.replies.recv()).await {
                    Err(_) => break,
                    Ok(None) => return Err(LinkError::Closed("reader stopped".into())),
                    Ok(Some(reply)) => {
                        if let Message::Nak(n) = &reply {
                            if n.msg_type == msg_type && n.seq == seq {
                                return Err(LinkError::Nak {
                                    what: what.to_owned(),
                                    code: n.code,
                                });
                            }
                            continue;
                        }
                        if let Some(r) = accept(&reply, msg_type, seq) {
                            return r;
                        }
                    }
                }
            }
            tracing::debug!(what, "no reply, resending");
        }
        Err(LinkError::Timeout {
            what: what.to_owned(),
            timeout_ms: self.timeout.as_millis() as u64,
            attempts: self.attempts,
        })
    }

    fn ack(reply: &Message, msg_type: u8, seq: u16) -> Option<Result<(), LinkError>> {
        match reply {
            Message::Ack(a) if a.msg_type == msg_type && a.seq == seq => Some(Ok(())),
            _ => None,
        }
    }

    /// DEVICE_INFO.
    pub async fn device_info(&mut self) -> Result<DeviceInfo, LinkError> {
        self.request(
            "the device-info request",
            Message::DeviceInfoRequest,
            |r, _, _| match r {
                Message::DeviceInfo(i) => Some(Ok(*i)),
                _ => None,
            },
        )
        .await
    }

    /// Starts `streams` at `rate_hz`.
    pub async fn start_stream(
        &mut self,
        streams: StreamSet,
        rate_hz: u16,
    ) -> Result<(), LinkError> {
        let msg = Message::StreamControl(StreamControl {
            command: StreamCommand::Start,
            streams,
            rate_hz,
        });
        self.request("stream start", msg, Self::ack).await
    }

    /// Stops all streams.
    pub async fn stop_stream(&mut self) -> Result<(), LinkError> {
        let msg = Message::StreamControl(StreamControl {
            command: StreamCommand::Stop,
            streams: StreamSet::EMPTY,
            rate_hz: 0,
        });
        self.request("stream stop", msg, Self::ack).await
    }

    /// Stages one parameter (raw bits).
    pub async fn param_set(&mut self, id: ParamId, value_bits: u32) -> Result<(), LinkError> {
        let msg = Message::ParamSet(ParamSet { id, value_bits });
        self.request(&format!("PARAM_SET {}", id.0), msg, Self::ack)
            .await
    }

    /// Reads one parameter's raw bits from a bank.
    pub async fn param_get(&mut self, id: ParamId, bank: ParamBank) -> Result<u32, LinkError> {
        let msg = Message::ParamGet(ParamGet { id, bank });
        self.request(
            &format!("PARAM_GET {}", id.0),
            msg,
            move |r, _, _| match r {
                Message::ParamValue(v) if v.id == id && v.bank == bank => Some(Ok(v.value_bits)),
                _ => None,
            },
        )
        .await
    }

    /// Commits the staged image, which must have CRC-32C `image_crc`.
    pub async fn commit(&mut self, image_crc: u32) -> Result<CommitDone, LinkError> {
        let msg = Message::ParamCommit(ParamCommit { image_crc });
        self.request("PARAM_COMMIT", msg, |r, _, _| match r {
            Message::CommitDone(d) => Some(Ok(*d)),
            _ => None,
        })
        .await
    }

    /// Drops the staged values (staged := committed).
    pub async fn discard(&mut self) -> Result<(), LinkError> {
        self.request("PARAM_DISCARD", Message::ParamDiscard, Self::ack)
            .await
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use compassd_protocol::{Ack, FirmwareVersion, Frame, Nak, Version};

    /// A scripted device on an in-memory duplex: answers each command with `reply(msg, seq)`.
    fn scripted(
        reply: impl Fn(&Message, u16) -> Option<Message> + Send + 'static,
    ) -> (DeviceLink, EventReceiver) {
        let (host, mut dev) = tokio::io::duplex(4096);
        tokio::spawn(async move {
            let mut d = Decoder::new();
            let mut buf = [0u8; 512];
            let mut out_seq = 0u16;
            loop {
                let n = match dev.read(&mut buf).await {
                    Ok(0) | Err(_) => return,
                    Ok(n) => n,
                };
                let frames: Vec<Frame> = d.feed(&buf[..n]).filter_map(Result::ok).collect();
                for f in frames {
                    if let Some(r) = reply(&f.message, f.header.seq) {
                        out_seq = out_seq.wrapping_add(1);
                        let bytes = encode(&r, out_seq).unwrap();
                        if dev.write_all(&bytes).await.is_err() {
                            return;
                        }
                    }
                }
            }
        });
        DeviceLink::new(Box::new(host), Duration::from_millis(100))
    }

    #[tokio::test]
    async fn matches_acks_and_naks_by_type_and_sequence() {
        let (mut link, _ev) = scripted(|m, seq| match m {
            Message::ParamSet(p) if p.id.0 == 99 => Some(Message::Nak(Nak {
                msg_type: m.msg_type(),
                seq,
                code: ErrorCode::UnknownParam,
            })),
            Message::ParamSet(_) => Some(Message::Ack(Ack {
                msg_type: m.msg_type(),
                seq,
            })),
            _ => None,
        });
        assert_eq!(link.param_set(ParamId(1), 0).await, Ok(()));
        assert!(matches!(
            link.param_set(ParamId(99), 0).await,
            Err(LinkError::Nak {
                code: ErrorCode::UnknownParam,
                ..
            })
        ));
    }

    /// A consumer that falls behind loses the oldest events, keeps the newest, and the drops are counted.
    #[tokio::test]
    async fn a_full_queue_drops_the_oldest_event() {
        let queue = Arc::new(EventQueue {
            events: Mutex::new(VecDeque::new()),
            ready: Notify::new(),
            closed: AtomicBool::new(false),
            dropped: AtomicU64::new(0),
        });
        let mut rx = EventReceiver(queue.clone());
        let tx = EventSender(queue);
        let extra = 5;
        for i in 0..EVENT_CAPACITY + extra {
            tx.push(DeviceEvent::Closed(i.to_string()));
        }
        drop(tx);
        assert_eq!(rx.dropped(), extra as u64);
        assert_eq!(
            rx.recv().await,
            Some(DeviceEvent::Closed(extra.to_string()))
        );
        let mut last = None;
        while let Some(e) = rx.recv().await {
            last = Some(e);
        }
        assert_eq!(
            last,
            Some(DeviceEvent::Closed(
                (EVENT_CAPACITY + extra - 1).to_string()
            ))
        );
    }

    #[tokio::test]
    async fn silence_is_a_timeout_after_retries() {
        let (mut link, _ev) = scripted(|_, _| None);
        let e = link.device_info().await.unwrap_err();
        assert!(matches!(e, LinkError::Timeout { attempts: 3, .. }), "{e}");
        assert!(e.to_string().contains("did not answer"));
    }

    #[tokio::test]
    async fn device_info_round_trip_and_close_event() {
        let (mut link, mut ev) = scripted(|m, _| match m {
            Message::DeviceInfoRequest => Some(Message::DeviceInfo(DeviceInfo {
                model: DeviceInfo::model_field("TEST"),
                serial: 7,
                firmware: FirmwareVersion {
                    major: 1,
                    minor: 0,
                    patch: 0,
                },
                protocol_version: Version::CURRENT,
                accel_counts_per_ms2: 1.0,
                mag_counts_per_ut: 1.0,
                param_schema_version: 1,
                param_count: 26,
                supported_rates: None,
            })),
            _ => None,
        });
        let info = link.device_info().await.unwrap();
        assert_eq!(info.serial, 7);
        drop(link);
        // The reader task is aborted with the link; the event channel closes.
        assert!(tokio::time::timeout(Duration::from_secs(5), async {
            while ev.recv().await.is_some() {}
        })
        .await
        .is_ok());
    }
}
