//! The host side of the module's protocol over any byte transport: a thin tokio driver of the sans-IO
//! [`compassd_protocol::Client`], which owns request/reply matching, retries, timeouts, the decoder's idle
//! flush and the whole verified write-back.
//!
//! One task owns the client and the transport: it feeds every read to the client with its arrival time,
//! sleeps until the client's next deadline, writes what the client transmits, hands each reply to the caller
//! waiting for it (by [`RequestId`]) and each stream frame to the [`EventReceiver`]. It reads promptly: no
//! caller can hold it up, which the idle flush (`docs/protocol.md` 2.2) relies on. Stream events go to a bounded queue, [`EventReceiver`]; when the consumer falls behind, the
//! **oldest** events are dropped (and counted), so a slow consumer never stalls the link and, once it catches
//! up, it reads the freshest samples: for a heading service a stale heading is worth less than a new one.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use compassd_protocol::{
    Client, ClientConfig, CommitDone, DeviceInfo, ErrorCode, Event, Heading, Incompatibility,
    LinkFaults, Message, ParamBank, ParamCommit, ParamGet, ParamId, ParamImage, ParamSet,
    RequestError, RequestId, Sample, Status, StreamCommand, StreamControl, StreamSet, Version,
    WriteOutcome,
};
use thiserror::Error;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::sync::{mpsc, oneshot, Notify};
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
    /// The link closed (unplugged, read error), for this reason.
    Closed(CloseCause),
}

/// Why a link closed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CloseCause {
    /// The transport reached end of stream: the device was unplugged, or the other end closed.
    #[error("end of stream (device unplugged?)")]
    EndOfStream,
    /// Reading the transport failed.
    #[error("read error: {0}")]
    Read(IoFailure),
    /// Writing to the transport failed.
    #[error("write error: {0}")]
    Write(IoFailure),
    /// The [`DeviceLink`] was dropped, so its driver stopped.
    #[error("the link was dropped")]
    Dropped,
    /// The link's driver task is gone and left no reason (it panicked or was aborted).
    #[error("the link's driver stopped")]
    DriverStopped,
}

/// An I/O error of the transport, shared so that a [`CloseCause`] can be cloned (as [`DeviceEvent`] and
/// [`LinkError`] are) and compared (by kind, OS error and text: `std::io::Error` is neither `Clone` nor
/// `PartialEq`). Its `Display` is the error's; the error itself is [`IoFailure::error`].
#[derive(Debug, Clone)]
pub struct IoFailure(Arc<std::io::Error>);

impl IoFailure {
    /// The I/O error.
    pub fn error(&self) -> &std::io::Error {
        &self.0
    }

    /// Its kind.
    pub fn kind(&self) -> std::io::ErrorKind {
        self.0.kind()
    }
}

impl From<std::io::Error> for IoFailure {
    fn from(e: std::io::Error) -> Self {
        Self(Arc::new(e))
    }
}

impl PartialEq for IoFailure {
    fn eq(&self, other: &Self) -> bool {
        self.0.kind() == other.0.kind()
            && self.0.raw_os_error() == other.0.raw_os_error()
            && self.0.to_string() == other.0.to_string()
    }
}

impl std::fmt::Display for IoFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

/// The request a [`LinkError`] is about; displays as the errors name it ("PARAM_SET 5").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    /// DEVICE_INFO_REQUEST.
    DeviceInfo,
    /// STREAM_CONTROL start.
    StreamStart,
    /// STREAM_CONTROL stop.
    StreamStop,
    /// PARAM_SET of one parameter.
    ParamSet(ParamId),
    /// PARAM_GET of one parameter.
    ParamGet(ParamId),
    /// PARAM_COMMIT.
    Commit,
    /// PARAM_DISCARD.
    Discard,
    /// The PARAM_GETs that read the committed bank.
    ReadCommitted,
    /// STATUS_REQUEST.
    Status,
}

impl std::fmt::Display for Request {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Request::DeviceInfo => f.write_str("the device-info request"),
            Request::StreamStart => f.write_str("stream start"),
            Request::StreamStop => f.write_str("stream stop"),
            Request::ParamSet(id) => write!(f, "PARAM_SET {}", id.0),
            Request::ParamGet(id) => write!(f, "PARAM_GET {}", id.0),
            Request::Commit => f.write_str("PARAM_COMMIT"),
            Request::Discard => f.write_str("PARAM_DISCARD"),
            Request::ReadCommitted => f.write_str("reading the committed parameters"),
            Request::Status => f.write_str("the STATUS request"),
        }
    }
}

/// Why a command failed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LinkError {
    /// No reply in time, after the retries; `heard` is what arrived meanwhile, which names the cause.
    #[error("{}", no_reply_text(what, &format!("{attempts} attempts of {timeout_ms} ms each"), heard))]
    Timeout {
        /// The command.
        what: Request,
        /// Timeout per attempt.
        timeout_ms: u64,
        /// Attempts made.
        attempts: u32,
        /// What the link delivered while the host waited.
        heard: LinkFaults,
    },
    /// The module refused the command.
    #[error("the module refused {what}: {}", nak_text(*.code))]
    Nak {
        /// The command.
        what: Request,
        /// Its reason.
        code: ErrorCode,
    },
    /// The link is gone.
    #[error("the link to the module is closed: {0}")]
    Closed(CloseCause),
    /// A command could not be encoded (a host bug, not a link failure: the link is still up).
    #[error("cannot encode {what}")]
    Encode {
        /// The command.
        what: Request,
        /// Why.
        #[source]
        source: compassd_protocol::EncodeError,
    },
    /// The module answered in another protocol major: it is incompatible.
    #[error("the module answered {what} in protocol {version}, which this compassd does not speak: upgrade compassd or the module's firmware")]
    ForeignVersion {
        /// The command.
        what: Request,
        /// The version of its answer.
        version: Version,
    },
    /// DEVICE_INFO says the module speaks another protocol major, schema or parameter count
    /// (`docs/protocol.md` 4.4): no other command may be sent.
    #[error("the module is not compatible: upgrade compassd or the module's firmware (it reports protocol {}, parameter schema {}, {} parameters)", info.protocol_version, info.param_schema_version, info.param_count)]
    Incompatible {
        /// What the module reported.
        info: Box<DeviceInfo>,
        /// The first check that failed.
        #[source]
        why: Incompatibility,
    },
    /// The module does not produce the requested output rate.
    #[error("the module does not produce {rate_hz} Hz: {}", rates_advice(*rate_hz, supported.as_deref()))]
    RateNotSupported {
        /// The rate asked for, Hz.
        rate_hz: u16,
        /// The rates it announces (protocol 1.1), Hz; `None` when it does not say (1.0).
        supported: Option<Vec<u16>>,
    },
    /// The module replied something that does not fit.
    #[error("unexpected reply to {what}: {reply:?}")]
    Unexpected {
        /// The command.
        what: Request,
        /// The reply.
        reply: Box<Message>,
    },
}

/// A request that got no accepted reply, with the cause the host saw (`heard`) and what to do about it: nothing
/// arrived; only damaged frames; frames but no reply; replies naming other requests (late, duplicated) or
/// another session (replayed by a buffering link).
pub fn no_reply_text(what: &dyn std::fmt::Display, tries: &str, heard: &LinkFaults) -> String {
    let LinkFaults {
        frames,
        rejected,
        other_request,
        other_session,
        unmatched,
        ..
    } = *heard;
    if other_session > 0 {
        return format!(
            "no reply to {what} was accepted ({tries}): {other_session} replies named requests of an earlier \
             session, so a link that buffers and replays frames (a radio, a USB-serial bridge, a relay) sits \
             between the module and this host; connect the module directly or power-cycle the adapter"
        );
    }
    if other_request > 0 {
        return format!(
            "no reply to {what} was accepted ({tries}): the module answered, but its {other_request} replies named \
             other requests (late or duplicated: the link delays frames); connect the module directly, or raise \
             device.request_timeout_ms"
        );
    }
    if unmatched > 0 {
        return format!(
            "no reply to {what} was accepted ({tries}): {unmatched} replies arrived that answered no request in \
             flight (late copies: the link delays or repeats frames); connect the module directly"
        );
    }
    if rejected > 0 {
        return format!(
            "the module did not answer {what} ({tries}): {rejected} damaged frames arrived ({frames} good ones, \
             none a reply), so the line corrupts or loses bytes; check the cable (length, connectors, shielding) \
             and the baud rate"
        );
    }
    if frames > 0 {
        return format!(
            "the module did not answer {what} ({tries}) although it is sending ({frames} frames arrived): the link \
             loses the replies or the module ignores the request; check the cable, then the module's firmware"
        );
    }
    format!(
        "the module did not answer {what} ({tries}): nothing arrived from it; check the cable, the port and that \
         nothing else has it open"
    )
}

/// Refusing, not picking the nearest rate silently: a recording's or a calibration's timing follows the
/// configured rate, so the user chooses (the nearest is named).
fn rates_advice(rate_hz: u16, supported: Option<&[u16]>) -> String {
    let list = |r: &mut dyn Iterator<Item = u16>| {
        r.map(|hz| hz.to_string()).collect::<Vec<_>>().join(", ")
    };
    match supported {
        Some(r) => {
            let nearest = r
                .iter()
                .copied()
                .min_by_key(|hz| (hz.abs_diff(rate_hz), u16::MAX - hz));
            format!(
                "it supports {} Hz; set device.sample_rate_hz to one of them{}",
                list(&mut r.iter().copied()),
                nearest.map_or(String::new(), |n| format!(" (the nearest is {n} Hz)"))
            )
        }
        None => format!(
            "it does not announce its rates (protocol 1.0); try one of the protocol's rates, {} Hz",
            list(&mut compassd_protocol::RATE_TABLE_HZ.into_iter())
        ),
    }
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

/// What a caller asks the driver task for; the answer comes back on the oneshot.
enum Command {
    Send(Message, oneshot::Sender<Result<Message, RequestError>>),
    WriteBack(WriteImage, oneshot::Sender<(WriteOutcome, LinkFaults)>),
    ReadCommitted(bool, oneshot::Sender<Result<Committed, RequestError>>),
}

/// The image a write-back writes: schema 1's 26 slots, or schema 2's 39 (`docs/protocol.md` 5.6).
enum WriteImage {
    V1(ParamImage),
    V2(Box<compassd_protocol::ParamImageV2>),
}

/// A waiting caller, by the [`RequestId`] the client gave its request.
enum Waiter {
    Reply(oneshot::Sender<Result<Message, RequestError>>),
    WriteBack(oneshot::Sender<(WriteOutcome, LinkFaults)>),
    Committed(oneshot::Sender<Result<Committed, RequestError>>),
}

/// The module's committed bank as read by [`DeviceLink::read_committed`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Committed {
    /// The 26 slots.
    pub image: ParamImage,
    /// CRC-32C of the image (what COMMIT_DONE reports).
    pub crc: u32,
    /// The `calibration_id` slot (0 = factory values).
    pub calibration_id: u32,
    /// A schema-2 module's whole image, temperature slots included (then `crc` is the 156-byte image's).
    pub v2: Option<compassd_protocol::ParamImageV2>,
}

/// The host end of a module link: a handle to the driver task, which owns the sans-IO
/// [`compassd_protocol::Client`] and the transport.
pub struct DeviceLink {
    commands: mpsc::Sender<Command>,
    /// The last DEVICE_INFO answer: its rates decide what [`DeviceLink::start_stream`] may ask for.
    info: Option<DeviceInfo>,
    /// Why the driver stopped, once it has.
    closed: Arc<Mutex<Option<CloseCause>>>,
    timeout: Duration,
    attempts: u32,
    handshake_attempts: u32,
    /// What the link delivered during the last write-back.
    last_write_link: Option<LinkFaults>,
    driver: Option<tokio::task::JoinHandle<()>>,
}

impl std::fmt::Debug for DeviceLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DeviceLink")
            .field("timeout", &self.timeout)
            .finish_non_exhaustive()
    }
}

impl Drop for DeviceLink {
    fn drop(&mut self) {
        if let Some(d) = &self.driver {
            d.abort();
        }
    }
}

/// Capacity of the event channel: about 10 s of samples at 100 Hz.
pub const EVENT_CAPACITY: usize = 1024;

impl DeviceLink {
    /// Starts the driver task on `io`, with `timeout` per reply and 10 attempts per command (the handshake, the
    /// STATUS request, a stream start, each step of a write-back), and a first sequence number from the OS RNG;
    /// returns the link and the stream of events.
    pub fn new(io: BoxedTransport, timeout: Duration) -> (Self, EventReceiver) {
        let config = ClientConfig {
            reply_timeout: timeout,
            ..ClientConfig::default()
        };
        let (tx, rx) = mpsc::channel(16);
        let queue = Arc::new(EventQueue {
            events: Mutex::new(VecDeque::with_capacity(EVENT_CAPACITY)),
            ready: Notify::new(),
            closed: AtomicBool::new(false),
            dropped: AtomicU64::new(0),
        });
        let events = EventReceiver(queue.clone());
        let closed = Arc::new(Mutex::new(None));
        let driver = tokio::spawn(drive(
            io,
            Client::new(config, first_seq()),
            rx,
            EventSender(queue),
            closed.clone(),
        ));
        (
            Self {
                commands: tx,
                info: None,
                closed,
                timeout,
                attempts: config.attempts,
                handshake_attempts: config.write_back_attempts,
                last_write_link: None,
                driver: Some(driver),
            },
            events,
        )
    }

    fn closed_error(&self) -> LinkError {
        let why = self
            .closed
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone();
        LinkError::Closed(why.unwrap_or(CloseCause::DriverStopped))
    }

    /// Hands `command` to the driver and waits for its answer.
    async fn ask<T>(
        &self,
        command: impl FnOnce(oneshot::Sender<T>) -> Command,
    ) -> Result<T, LinkError> {
        let (tx, rx) = oneshot::channel();
        if self.commands.send(command(tx)).await.is_err() {
            return Err(self.closed_error());
        }
        rx.await.map_err(|_| self.closed_error())
    }

    /// Sends `msg` and waits for the reply the client matched to it.
    async fn request(&mut self, what: Request, msg: Message) -> Result<Message, LinkError> {
        self.ask(|tx| Command::Send(msg, tx))
            .await?
            .map_err(|e| self.request_error(what, e))
    }

    fn request_error(&self, what: Request, e: RequestError) -> LinkError {
        match e {
            RequestError::Nak { code } => LinkError::Nak { what, code },
            RequestError::NoReply { attempts, heard } => LinkError::Timeout {
                what,
                timeout_ms: self.timeout.as_millis() as u64,
                attempts,
                heard,
            },
            RequestError::ForeignVersion { version } => LinkError::ForeignVersion { what, version },
        }
    }

    fn unexpected(what: Request, reply: Message) -> LinkError {
        LinkError::Unexpected {
            what,
            reply: Box::new(reply),
        }
    }

    async fn ack(&mut self, what: Request, msg: Message) -> Result<(), LinkError> {
        match self.request(what, msg).await? {
            Message::Ack(_) => Ok(()),
            other => Err(Self::unexpected(what, other)),
        }
    }

    /// DEVICE_INFO.
    pub async fn device_info(&mut self) -> Result<DeviceInfo, LinkError> {
        let what = Request::DeviceInfo;
        match self.request(what, Message::DeviceInfoRequest).await? {
            Message::DeviceInfo(i) => {
                self.info = Some(i);
                Ok(i)
            }
            other => Err(Self::unexpected(what, other)),
        }
    }

    /// DEVICE_INFO and the compatibility check every opener makes before any other command
    /// (`docs/protocol.md` 4.4): [`LinkError::Incompatible`] for another protocol major, schema or parameter
    /// count, [`LinkError::ForeignVersion`] when the answer comes in another major.
    pub async fn device_info_compatible(&mut self) -> Result<DeviceInfo, LinkError> {
        let info = self.device_info().await?;
        info.check_compatible()
            .map_err(|why| LinkError::Incompatible {
                info: Box::new(info),
                why,
            })?;
        Ok(info)
    }

    /// Stops the driver and waits until it has let the transport go, so the port can be opened again at once
    /// (a serial port is opened exclusively).
    pub async fn close(mut self) {
        self.close_in_place().await;
    }

    /// [`DeviceLink::close`] on a link held by reference, to be replaced by one opened anew (a calibration
    /// that waits for a module to be plugged back in); the link answers nothing after it.
    pub async fn close_in_place(&mut self) {
        if let Some(d) = self.driver.take() {
            d.abort();
            let _ = d.await;
        }
    }

    /// Starts `streams` at `rate_hz`. A rate the module does not announce (protocol 1.1) is refused here,
    /// without asking; a module that announces nothing (1.0) and answers NAK `INVALID_ARGUMENT` gets the same
    /// error: [`LinkError::RateNotSupported`], naming the rates to try.
    pub async fn start_stream(
        &mut self,
        streams: StreamSet,
        rate_hz: u16,
    ) -> Result<(), LinkError> {
        let announced = self
            .info
            .and_then(|i| i.supported_rates)
            .filter(|r| !r.is_empty());
        let supported = announced.map(|r| r.iter_hz().collect::<Vec<_>>());
        if rate_hz != 0 && announced.is_some_and(|r| !r.contains_hz(rate_hz)) {
            return Err(LinkError::RateNotSupported { rate_hz, supported });
        }
        let msg = Message::StreamControl(StreamControl {
            command: StreamCommand::Start,
            streams,
            rate_hz,
        });
        match self.ack(Request::StreamStart, msg).await {
            Err(LinkError::Nak {
                code: ErrorCode::InvalidArgument,
                ..
            }) if rate_hz != 0 => Err(LinkError::RateNotSupported { rate_hz, supported }),
            other => other,
        }
    }

    /// Stops all streams.
    pub async fn stop_stream(&mut self) -> Result<(), LinkError> {
        let msg = Message::StreamControl(StreamControl {
            command: StreamCommand::Stop,
            streams: StreamSet::EMPTY,
            rate_hz: 0,
        });
        self.ack(Request::StreamStop, msg).await
    }

    /// Stages one parameter (raw bits).
    pub async fn param_set(&mut self, id: ParamId, value_bits: u32) -> Result<(), LinkError> {
        let msg = Message::ParamSet(ParamSet { id, value_bits });
        self.ack(Request::ParamSet(id), msg).await
    }

    /// Reads one parameter's raw bits from a bank.
    pub async fn param_get(&mut self, id: ParamId, bank: ParamBank) -> Result<u32, LinkError> {
        let what = Request::ParamGet(id);
        match self
            .request(what, Message::ParamGet(ParamGet { id, bank }))
            .await?
        {
            Message::ParamValue(v) => Ok(v.value_bits),
            other => Err(Self::unexpected(what, other)),
        }
    }

    /// Commits the staged image, which must have CRC-32C `image_crc`. A bare commit: a write-back goes
    /// through [`write_back`](Self::write_back), which never misreports what the module holds.
    pub async fn commit(&mut self, image_crc: u32) -> Result<CommitDone, LinkError> {
        let what = Request::Commit;
        match self
            .request(what, Message::ParamCommit(ParamCommit { image_crc }))
            .await?
        {
            Message::CommitDone(d) => Ok(d),
            other => Err(Self::unexpected(what, other)),
        }
    }

    /// Drops the staged values (staged := committed).
    pub async fn discard(&mut self) -> Result<(), LinkError> {
        self.ack(Request::Discard, Message::ParamDiscard).await
    }

    /// The whole verified write-back of `image` ([`compassd_protocol::Client::write_back`]): its outcome says
    /// exactly what the module holds. `Err` only when the link closed (then nothing is known either).
    ///
    /// To a schema-2 module (its DEVICE_INFO, once read) the image goes as a v2 image with factory temperature
    /// slots (`docs/protocol.md` 5.6, rule 3), since a 26-slot image's CRC is not what such a module checks.
    pub async fn write_back(&mut self, image: ParamImage) -> Result<WriteOutcome, LinkError> {
        let image = if self.schema_2() {
            WriteImage::V2(Box::new(compassd_protocol::ParamImageV2::from_v1(image)))
        } else {
            WriteImage::V1(image)
        };
        self.write(image).await
    }

    async fn write(&mut self, image: WriteImage) -> Result<WriteOutcome, LinkError> {
        let (outcome, link) = self.ask(|tx| Command::WriteBack(image, tx)).await?;
        self.last_write_link = Some(link);
        Ok(outcome)
    }

    /// What the link delivered during the last write-back (`None` before one ended): with a 1.2 module, replies
    /// that named no request of the session are a link fault worth reporting even when the write verified.
    pub fn last_write_back_link(&self) -> Option<LinkFaults> {
        self.last_write_link
    }

    /// The verified write-back of a schema-v2 image, temperature coefficients included. To a schema-1 module
    /// only its first 26 slots can go (the calibration at the reference temperature): the host must then
    /// correct the temperature itself (rule 2 of 5.6), which [`DeviceLink::module_schema`] tells.
    pub async fn write_back_v2(
        &mut self,
        image: compassd_protocol::ParamImageV2,
    ) -> Result<WriteOutcome, LinkError> {
        let image = if self.schema_2() {
            WriteImage::V2(Box::new(image))
        } else {
            WriteImage::V1(image.v1)
        };
        self.write(image).await
    }

    /// The parameter schema the module reported in DEVICE_INFO, once read.
    pub fn module_schema(&self) -> Option<u16> {
        self.info.as_ref().map(|i| i.param_schema_version)
    }

    fn schema_2(&self) -> bool {
        self.module_schema() == Some(compassd_protocol::PARAM_SCHEMA_VERSION_V2)
    }

    /// Reads the committed bank: what the module holds (all 39 slots of a schema-2 module, whose CRC then
    /// covers them, as its COMMIT_DONE does).
    pub async fn read_committed(&mut self) -> Result<Committed, LinkError> {
        let what = Request::ReadCommitted;
        let v2 = self.schema_2();
        self.ask(|tx| Command::ReadCommitted(v2, tx))
            .await?
            .map_err(|e| self.request_error(what, e))
    }

    /// Attempts per command (each waits the reply timeout): the same for every command, the handshake's
    /// (`docs/protocol.md` 3).
    pub fn attempts(&self) -> u32 {
        self.attempts
    }

    /// Attempts for DEVICE_INFO and STATUS requests, and per step of a write-back (10).
    pub fn handshake_attempts(&self) -> u32 {
        self.handshake_attempts
    }

    /// The module's STATUS now (`docs/protocol.md` 4.13): asked for with a STATUS_REQUEST, which a 1.2 module
    /// answers. `Ok(None)` from a 1.0 or 1.1 module, which does not know the request (NAK
    /// `UNKNOWN_MESSAGE`): its STATUS comes only every 10 s and when its error changes.
    pub async fn status(&mut self) -> Result<Option<Status>, LinkError> {
        let what = Request::Status;
        match self.request(what, Message::StatusRequest).await {
            Ok(Message::Status(s)) => Ok(Some(s)),
            Ok(other) => Err(Self::unexpected(what, other)),
            Err(LinkError::Nak {
                code: ErrorCode::UnknownMessage,
                ..
            }) => Ok(None),
            Err(e) => Err(e),
        }
    }
}

/// A session's first sequence number, drawn from the OS RNG so that no reply of an earlier session (replayed by
/// a buffering link) names a request of this one (`docs/protocol.md` 3).
fn first_seq() -> u16 {
    match getrandom::u32() {
        Ok(r) => (r >> 16) as u16,
        Err(e) => {
            // No OS RNG (never seen on Linux): the clock's nanoseconds still differ between sessions.
            tracing::warn!(error = %e, "no OS random numbers: the session's first sequence number comes from the clock");
            let nanos = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.subsec_nanos() ^ (d.as_secs() as u32));
            (nanos ^ (nanos >> 16) ^ std::process::id()) as u16
        }
    }
}

/// Read buffer of the driver: more than a tick of samples at the highest rates.
const READ_BUF: usize = 4096;

/// The driver task: feeds the client every read with its arrival time, sleeps until the client's next
/// deadline, writes what it transmits and dispatches its events. Reads are never held up by a caller: the
/// only awaits besides the read are the client's (small) writes.
async fn drive(
    io: BoxedTransport,
    mut client: Client,
    mut commands: mpsc::Receiver<Command>,
    events: EventSender,
    closed: Arc<Mutex<Option<CloseCause>>>,
) {
    let (mut rd, mut wr) = tokio::io::split(io);
    let mut waiters: HashMap<RequestId, Waiter> = HashMap::new();
    let mut buf = vec![0u8; READ_BUF];
    let why = 'run: loop {
        while let Some(bytes) = client.poll_transmit() {
            if let Err(e) = write_frame(&mut wr, &bytes).await {
                break 'run CloseCause::Write(e.into());
            }
        }
        let now = Instant::now();
        while let Some(event) = client.poll_event() {
            dispatch(event, now, &mut waiters, &events);
        }
        let deadline = client.poll_timeout().map(Instant::from_std);
        tokio::select! {
            r = rd.read(&mut buf) => {
                let n = match r {
                    Ok(0) => break 'run CloseCause::EndOfStream,
                    Ok(n) => n,
                    Err(e) => break 'run CloseCause::Read(e.into()),
                };
                let chunk = buf.get(..n).unwrap_or_default();
                client.handle_bytes(chunk, Instant::now().into_std());
            }
            () = sleep_until(deadline), if deadline.is_some() => {
                client.handle_timeout(Instant::now().into_std());
            }
            command = commands.recv() => {
                let Some(command) = command else {
                    break 'run CloseCause::Dropped;
                };
                let now = Instant::now().into_std();
                let (id, waiter) = match command {
                    Command::Send(msg, tx) => (client.send(msg, now), Waiter::Reply(tx)),
                    Command::WriteBack(WriteImage::V1(image), tx) => {
                        (client.write_back(image, now), Waiter::WriteBack(tx))
                    }
                    Command::WriteBack(WriteImage::V2(image), tx) => {
                        (client.write_back_v2(&image, now), Waiter::WriteBack(tx))
                    }
                    Command::ReadCommitted(false, tx) => (client.read_committed(now), Waiter::Committed(tx)),
                    Command::ReadCommitted(true, tx) => (client.read_committed_v2(now), Waiter::Committed(tx)),
                };
                waiters.insert(id, waiter);
            }
        }
    };
    tracing::debug!(%why, "link driver stopped");
    *closed
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner) = Some(why.clone());
    // Waiters see their oneshot dropped, hence `Closed(why)`.
    drop(waiters);
    // The newest event: a full queue drops an old sample for it, never this.
    events.push(DeviceEvent::Closed(why));
}

async fn sleep_until(deadline: Option<Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

async fn write_frame(
    wr: &mut tokio::io::WriteHalf<BoxedTransport>,
    bytes: &[u8],
) -> std::io::Result<()> {
    wr.write_all(bytes).await?;
    wr.flush().await
}

fn dispatch(
    event: Event,
    now: Instant,
    waiters: &mut HashMap<RequestId, Waiter>,
    events: &EventSender,
) {
    // A caller that stopped waiting (its future was dropped) is not an error: its send fails quietly.
    match event {
        Event::Reply { id, message } => {
            if let Some(Waiter::Reply(tx)) = waiters.remove(&id) {
                let _ = tx.send(Ok(message));
            }
        }
        Event::Failed { id, error } => match waiters.remove(&id) {
            Some(Waiter::Reply(tx)) => {
                let _ = tx.send(Err(error));
            }
            Some(Waiter::Committed(tx)) => {
                let _ = tx.send(Err(error));
            }
            Some(Waiter::WriteBack(_)) | None => {}
        },
        Event::WriteBack { id, outcome, link } => {
            if let Some(Waiter::WriteBack(tx)) = waiters.remove(&id) {
                let _ = tx.send((outcome, link));
            }
        }
        Event::Committed {
            id,
            image,
            crc,
            calibration_id,
        } => {
            if let Some(Waiter::Committed(tx)) = waiters.remove(&id) {
                let _ = tx.send(Ok(Committed {
                    image,
                    crc,
                    calibration_id,
                    v2: None,
                }));
            }
        }
        Event::CommittedV2 {
            id,
            image,
            crc,
            calibration_id,
        } => {
            if let Some(Waiter::Committed(tx)) = waiters.remove(&id) {
                let _ = tx.send(Ok(Committed {
                    image: image.v1,
                    crc,
                    calibration_id,
                    v2: Some(image),
                }));
            }
        }
        Event::ForeignVersion { version } => {
            tracing::debug!(%version, "a frame of another major version");
        }
        Event::Frame(frame) => {
            let event = match frame.message {
                Message::Sample(s) => DeviceEvent::Sample(s, now),
                Message::Heading(h) => DeviceEvent::Heading(h, now),
                Message::Status(s) => DeviceEvent::Status(s),
                Message::Unknown { msg_type, .. } => {
                    tracing::debug!(msg_type, "unknown message type ignored");
                    return;
                }
                // A late reply nobody waits for.
                _ => return,
            };
            events.push(event);
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use compassd_protocol::{encode, Ack, Decoder, FirmwareVersion, Frame, Nak, Version};

    /// A scripted device on an in-memory duplex: answers each command with `reply(msg, seq)`.
    fn scripted(
        reply: impl Fn(&Message, u16) -> Option<Message> + Send + 'static,
    ) -> (DeviceLink, EventReceiver) {
        scripted_named(move |m, seq| reply(m, seq).map(|r| (r, None)))
    }

    /// [`scripted`], where a reply may be a 1.2 one naming the request of a given sequence number.
    fn scripted_named(
        reply: impl Fn(&Message, u16) -> Option<(Message, Option<u16>)> + Send + 'static,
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
                    if let Some((r, named)) = reply(&f.message, f.header.seq) {
                        out_seq = out_seq.wrapping_add(1);
                        let bytes = match named {
                            None => encode(&r, out_seq).unwrap(),
                            Some(seq) => Frame {
                                header: compassd_protocol::Header {
                                    version: Version::CURRENT,
                                    msg_type: r.msg_type(),
                                    flags: compassd_protocol::Header::REPLY,
                                    seq,
                                },
                                message: r,
                            }
                            .to_bytes()
                            .unwrap(),
                        };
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
        // Events told apart by a number in a read error's text.
        let token =
            |i: usize| CloseCause::Read(IoFailure::from(std::io::Error::other(i.to_string())));
        for i in 0..EVENT_CAPACITY + extra {
            tx.push(DeviceEvent::Closed(token(i)));
        }
        drop(tx);
        assert_eq!(rx.dropped(), extra as u64);
        assert_eq!(rx.recv().await, Some(DeviceEvent::Closed(token(extra))));
        let mut last = None;
        while let Some(e) = rx.recv().await {
            last = Some(e);
        }
        assert_eq!(
            last,
            Some(DeviceEvent::Closed(token(EVENT_CAPACITY + extra - 1)))
        );
    }

    #[tokio::test]
    async fn silence_is_a_timeout_after_retries() {
        let (mut link, _ev) = scripted(|_, _| None);
        let e = link
            .param_get(ParamId(3), ParamBank::Staged)
            .await
            .unwrap_err();
        // Every command has the handshake's patience (issue 31): a stream start too.
        assert!(matches!(e, LinkError::Timeout { attempts: 10, .. }), "{e}");
        assert!(e.to_string().contains("did not answer"));
        assert!(e.to_string().contains("nothing arrived from it"), "{e}");
        let e = link.device_info().await.unwrap_err();
        assert!(matches!(e, LinkError::Timeout { attempts: 10, .. }), "{e}");
        let e = link.start_stream(StreamSet::SAMPLE, 0).await.unwrap_err();
        assert!(matches!(e, LinkError::Timeout { attempts: 10, .. }), "{e}");
        assert_eq!(link.attempts(), 10);
        assert_eq!(link.handshake_attempts(), 10);
    }

    /// Issue 31, item 3: a module that answers, but with replies naming another request (late, or replayed from
    /// an earlier session), is not "did not answer": the message names what was seen.
    #[tokio::test]
    async fn replies_naming_other_requests_are_named_as_the_cause() {
        // Every DEVICE_INFO names a sequence number this session never sent (an earlier session's).
        let (mut link, _ev) = scripted_named(|m, seq| match m {
            Message::DeviceInfoRequest => Some((
                Message::DeviceInfo(info_with_rates(None)),
                Some(seq ^ 0x8000),
            )),
            _ => None,
        });
        let e = link.device_info().await.unwrap_err();
        let LinkError::Timeout { heard, .. } = &e else {
            panic!("{e:?}");
        };
        assert_eq!((heard.other_session, heard.other_request), (10, 0), "{e}");
        let text = e.to_string();
        assert!(!text.contains("did not answer"), "{text}");
        assert!(text.contains("earlier session"), "{text}");
        // Every DEVICE_INFO names the stream stop answered before it: a request of this session, not this one.
        let stop = Arc::new(std::sync::atomic::AtomicU32::new(u32::MAX));
        let seen = stop.clone();
        let (mut link, _ev) = scripted_named(move |m, seq| match m {
            Message::StreamControl(_) => {
                seen.store(u32::from(seq), Ordering::SeqCst);
                Some((
                    Message::Ack(Ack {
                        msg_type: m.msg_type(),
                        seq,
                    }),
                    Some(seq),
                ))
            }
            Message::DeviceInfoRequest => {
                let named = seen.load(Ordering::SeqCst) as u16;
                Some((Message::DeviceInfo(info_with_rates(None)), Some(named)))
            }
            _ => None,
        });
        link.stop_stream().await.unwrap();
        let e = link.device_info().await.unwrap_err();
        let LinkError::Timeout { heard, .. } = &e else {
            panic!("{e:?}");
        };
        assert_eq!((heard.other_session, heard.other_request), (0, 10), "{e}");
        let text = e.to_string();
        assert!(text.contains("the module answered"), "{text}");
        assert!(text.contains("named other requests"), "{text}");
        assert_ne!(stop.load(Ordering::SeqCst), u32::MAX);
    }

    #[tokio::test]
    async fn device_info_round_trip_and_close_event() {
        let (mut link, mut ev) = scripted(|m, _| match m {
            Message::DeviceInfoRequest => Some(Message::DeviceInfo(info_with_rates(None))),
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

    fn info_with_rates(rates: Option<compassd_protocol::RateSet>) -> DeviceInfo {
        DeviceInfo {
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
            supported_rates: rates,
        }
    }

    /// A 1.1 module that announces 50 Hz only: 100 Hz is refused without asking, naming 50 Hz; a 1.0 module
    /// that NAKs the rate gets the protocol's table as the rates to try.
    #[tokio::test]
    async fn an_unsupported_rate_names_the_rates_to_use() {
        let rates = Some(compassd_protocol::RateSet::from_hz(&[50]));
        let (mut link, _ev) = scripted(move |m, seq| match m {
            Message::DeviceInfoRequest => Some(Message::DeviceInfo(info_with_rates(rates))),
            Message::StreamControl(_) => Some(Message::Ack(Ack {
                msg_type: m.msg_type(),
                seq,
            })),
            _ => None,
        });
        link.device_info().await.unwrap();
        let e = link.start_stream(StreamSet::SAMPLE, 100).await.unwrap_err();
        assert!(
            e.to_string()
                .contains("does not produce 100 Hz: it supports 50 Hz"),
            "{e}"
        );
        link.start_stream(StreamSet::SAMPLE, 50).await.unwrap();

        let (mut link, _ev) = scripted(|m, seq| match m {
            Message::DeviceInfoRequest => Some(Message::DeviceInfo(info_with_rates(None))),
            Message::StreamControl(_) => Some(Message::Nak(Nak {
                msg_type: m.msg_type(),
                seq,
                code: ErrorCode::InvalidArgument,
            })),
            _ => None,
        });
        link.device_info().await.unwrap();
        let e = link.start_stream(StreamSet::SAMPLE, 30).await.unwrap_err();
        assert!(
            matches!(
                e,
                LinkError::RateNotSupported {
                    rate_hz: 30,
                    supported: None
                }
            ),
            "{e}"
        );
        assert!(
            e.to_string()
                .contains("try one of the protocol's rates, 1, 2, 5"),
            "{e}"
        );
    }
}
