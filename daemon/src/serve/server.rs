//! The tokio servers: NMEA over TCP and UDP, JSON lines over TCP and a Unix socket.

use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::BytesMut;
use compassd_config::OutputSettings;
use tokio::io::{AsyncRead, AsyncReadExt as _, AsyncWrite, AsyncWriteExt as _};
use tokio::net::{TcpListener, UdpSocket, UnixListener};
use tokio::sync::broadcast::{self, error::RecvError};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use super::decimate::Decimator;
use super::unix_socket::{self, SocketFile};
use super::ServeError;
use crate::repeat_log::{Occurrence, RateLimitedLog};
use compassd_core::output::json::format_json_line;
use compassd_core::output::nmea::{format_nmea_with, Talker};
use compassd_core::output::HeadingOutput;

/// Messages the broadcast channel holds before a receiver that has not caught up loses lines.
const CHANNEL_CAPACITY: usize = 1024;
/// Bytes read (and discarded) from a client at a time.
const DISCARD_BUF: usize = 256;
/// Pause after a failed `accept` (e.g. out of file descriptors) before trying again.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);

/// One published message: one or more complete lines.
/// A formatted line and when its frame arrived from the device.
type Line = (Arc<str>, Option<Instant>);

/// Latency histogram: quarter-octave buckets of microseconds, from frame arrival to the line handed to the
/// socket (written to the kernel). Lock-free, fixed size.
#[derive(Debug)]
struct Latency {
    buckets: [AtomicU64; LATENCY_BUCKETS],
    max_us: AtomicU64,
}

const LATENCY_BUCKETS: usize = 128;

impl Default for Latency {
    fn default() -> Self {
        Self {
            buckets: std::array::from_fn(|_| AtomicU64::new(0)),
            max_us: AtomicU64::new(0),
        }
    }
}

impl Latency {
    /// The non-empty buckets as (upper bound µs, count), in order.
    fn histogram(&self) -> Vec<(u64, u64)> {
        self.buckets
            .iter()
            .enumerate()
            .map(|(i, b)| (Self::upper_us(i), b.load(Ordering::Relaxed)))
            .filter(|(_, n)| *n > 0)
            .collect()
    }

    fn bucket(us: u64) -> usize {
        // 4 buckets per doubling: index = floor(4·log2(us + 1)).
        let v = (us + 1) as f64;
        ((v.log2() * 4.0) as usize).min(LATENCY_BUCKETS - 1)
    }

    fn upper_us(bucket: usize) -> u64 {
        (2f64.powf((bucket + 1) as f64 / 4.0) - 1.0).ceil() as u64
    }

    fn record(&self, since: Instant) {
        let us = u64::try_from(since.elapsed().as_micros()).unwrap_or(u64::MAX);
        self.buckets[Self::bucket(us)].fetch_add(1, Ordering::Relaxed);
        self.max_us.fetch_max(us, Ordering::Relaxed);
    }

    /// (samples, p50, p99) with the percentiles as bucket upper bounds, µs.
    fn summary(&self) -> (u64, u64, u64) {
        let counts: Vec<u64> = self
            .buckets
            .iter()
            .map(|b| b.load(Ordering::Relaxed))
            .collect();
        let n: u64 = counts.iter().sum();
        let pct = |q: f64| {
            let target = (q * n as f64).ceil() as u64;
            let mut acc = 0;
            for (i, c) in counts.iter().enumerate() {
                acc += c;
                if acc >= target.max(1) {
                    return Self::upper_us(i);
                }
            }
            0
        };
        if n == 0 {
            return (0, 0, 0);
        }
        (n, pct(0.5), pct(0.99))
    }
}

/// The addresses the outputs actually use (useful with port 0).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LocalAddrs {
    /// NMEA TCP listen address.
    pub nmea_tcp: Option<SocketAddr>,
    /// Local address of the NMEA UDP sending socket.
    pub nmea_udp_local: Option<SocketAddr>,
    /// Destination of the NMEA UDP datagrams.
    pub nmea_udp_peer: Option<SocketAddr>,
    /// JSON-lines TCP listen address.
    pub json_tcp: Option<SocketAddr>,
    /// JSON-lines Unix socket path.
    pub json_unix: Option<PathBuf>,
}

/// Counters of the outputs, a snapshot.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OutputStats {
    /// Stream clients connected now (all listeners).
    pub clients: usize,
    /// Stream clients accepted since start.
    pub accepted: u64,
    /// Connections refused (closed at once) because a listener had `max_clients` clients.
    pub refused: u64,
    /// Clients disconnected because their output buffer was full.
    pub slow_disconnects: u64,
    /// Messages lost by receivers that fell behind the broadcast channel.
    pub lagged_messages: u64,
    /// UDP datagrams sent.
    pub udp_datagrams: u64,
    /// UDP send errors.
    pub udp_errors: u64,
    /// Largest number of bytes any client had buffered.
    pub max_buffered_bytes: usize,
    /// Lines whose latency was measured (frame arrival → line written to the socket).
    pub latency_samples: u64,
    /// Median of that latency, µs (upper bound of a quarter-octave bucket).
    pub latency_p50_us: u64,
    /// 99th percentile, µs (bucket upper bound).
    pub latency_p99_us: u64,
    /// Largest, µs.
    pub latency_max_us: u64,
}

/// The stream outputs, in the order of [`Counters::per_output`].
pub(crate) const STREAM_OUTPUTS: [&str; 3] = ["nmea_tcp", "json_tcp", "json_unix"];

#[derive(Debug, Default)]
struct Counters {
    clients: AtomicUsize,
    /// Clients connected now, per stream output ([`STREAM_OUTPUTS`]).
    per_output: [AtomicUsize; 3],
    accepted: AtomicU64,
    refused: AtomicU64,
    slow_disconnects: AtomicU64,
    lagged_messages: AtomicU64,
    udp_datagrams: AtomicU64,
    udp_errors: AtomicU64,
    max_buffered_bytes: AtomicUsize,
    latency: Latency,
}

impl Counters {
    fn output(&self, name: &str) -> Option<&AtomicUsize> {
        let i = STREAM_OUTPUTS.iter().position(|o| *o == name)?;
        Some(&self.per_output[i])
    }
}

/// What the control socket reports of the outputs; outlives no one (a shared handle on the counters).
#[derive(Debug, Clone)]
pub(crate) struct OutputsView {
    counters: Arc<Counters>,
    addrs: LocalAddrs,
}

impl OutputsView {
    /// The outputs' addresses, clients, counters and latency histogram, as JSON.
    pub(crate) fn report(&self) -> serde_json::Value {
        let c = &self.counters;
        let addr = |name: &str| -> Option<String> {
            match name {
                "nmea_tcp" => self.addrs.nmea_tcp.map(|a| a.to_string()),
                "json_tcp" => self.addrs.json_tcp.map(|a| a.to_string()),
                _ => self
                    .addrs
                    .json_unix
                    .as_ref()
                    .map(|p| p.display().to_string()),
            }
        };
        let mut outputs = serde_json::Map::new();
        for (name, clients) in STREAM_OUTPUTS.iter().zip(&c.per_output) {
            if let Some(a) = addr(name) {
                outputs.insert(
                    (*name).to_owned(),
                    serde_json::json!({ "address": a, "clients": clients.load(Ordering::Relaxed) }),
                );
            }
        }
        if let Some(dest) = self.addrs.nmea_udp_peer {
            outputs.insert(
                "nmea_udp".to_owned(),
                serde_json::json!({
                    "destination": dest.to_string(),
                    "datagrams": c.udp_datagrams.load(Ordering::Relaxed),
                    "errors": c.udp_errors.load(Ordering::Relaxed),
                }),
            );
        }
        let (samples, p50, p99) = c.latency.summary();
        let histogram: Vec<serde_json::Value> = c
            .latency
            .histogram()
            .into_iter()
            .map(|(le, n)| serde_json::json!({ "le_us": le, "count": n }))
            .collect();
        serde_json::json!({
            "outputs": outputs,
            "counters": {
                "clients": c.clients.load(Ordering::Relaxed),
                "accepted": c.accepted.load(Ordering::Relaxed),
                "refused": c.refused.load(Ordering::Relaxed),
                "slow_disconnects": c.slow_disconnects.load(Ordering::Relaxed),
                "lagged_messages": c.lagged_messages.load(Ordering::Relaxed),
                "max_buffered_bytes": c.max_buffered_bytes.load(Ordering::Relaxed),
            },
            "latency_us": {
                "from": "frame arrival to line written to the socket",
                "samples": samples,
                "p50": p50,
                "p99": p99,
                "max": c.latency.max_us.load(Ordering::Relaxed),
                "histogram": histogram,
            },
        })
    }
}

/// The running outputs. Dropping it stops them (like cancelling the token given to
/// [`Outputs::start`]); [`Outputs::shutdown`] also waits until every task has ended and the
/// Unix socket file is removed.
#[derive(Debug)]
pub struct Outputs {
    talker: Talker,
    /// `output.nmea_ptnthtm`: `$PTNTHTM` (attitude for gpsd) after HDG and HDT.
    ptnthtm: bool,
    /// `output.nmea_rate_hz` and `output.json_rate_hz`, by device time.
    nmea_rate: Mutex<Decimator>,
    json_rate: Mutex<Decimator>,
    nmea: Option<broadcast::Sender<Line>>,
    json: Option<broadcast::Sender<Line>>,
    addrs: LocalAddrs,
    counters: Arc<Counters>,
    token: CancellationToken,
    tasks: TaskTracker,
}

impl Outputs {
    /// Bind every configured output and start serving; must run inside a tokio runtime.
    ///
    /// Everything is bound before anything is spawned, so on error nothing keeps running.
    /// Cancelling `shutdown` stops all outputs and closes every client.
    pub async fn start(
        cfg: &OutputSettings,
        shutdown: CancellationToken,
    ) -> Result<Self, ServeError> {
        let talker = Talker::new(&cfg.talker)?;
        for (key, addr) in cfg.non_loopback_listeners() {
            tracing::warn!(output = key, %addr, "listening on a non-loopback address");
        }

        let nmea_tcp = match cfg.nmea_tcp {
            Some(addr) => Some(bind_tcp("output.nmea_tcp", addr).await?),
            None => None,
        };
        let json_tcp = match cfg.json_tcp {
            Some(addr) => Some(bind_tcp("output.json_tcp", addr).await?),
            None => None,
        };
        let udp = match cfg.nmea_udp {
            Some(dest) => Some(bind_udp(dest).await?),
            None => None,
        };
        let unix = cfg
            .json_unix
            .as_deref()
            .map(|p| unix_socket::bind("output.json_unix", p))
            .transpose()?;

        let mut addrs = LocalAddrs {
            nmea_udp_peer: cfg.nmea_udp,
            ..LocalAddrs::default()
        };
        let token = shutdown.child_token();
        let tasks = TaskTracker::new();
        let counters = Arc::new(Counters::default());
        let channel =
            |enabled: bool| enabled.then(|| broadcast::channel::<Line>(CHANNEL_CAPACITY).0);
        let nmea = channel(nmea_tcp.is_some() || udp.is_some());
        let json = channel(json_tcp.is_some() || unix.is_some());
        let max_clients = cfg.max_clients.min(Semaphore::MAX_PERMITS);
        let ctx = |output: &'static str, tx: &broadcast::Sender<Line>| ClientCtx {
            output,
            tx: tx.clone(),
            slots: Arc::new(Semaphore::new(max_clients)),
            max_clients,
            buffer_bytes: cfg.client_buffer_bytes,
            counters: Arc::clone(&counters),
            token: token.clone(),
            tasks: tasks.clone(),
        };

        if let (Some((listener, addr)), Some(tx)) = (nmea_tcp, &nmea) {
            addrs.nmea_tcp = Some(addr);
            tracing::info!(output = "nmea_tcp", %addr, "listening");
            tasks.spawn(tcp_accept_loop(listener, ctx("nmea_tcp", tx)));
        }
        if let (Some((listener, addr)), Some(tx)) = (json_tcp, &json) {
            addrs.json_tcp = Some(addr);
            tracing::info!(output = "json_tcp", %addr, "listening");
            tasks.spawn(tcp_accept_loop(listener, ctx("json_tcp", tx)));
        }
        if let (Some(bound), Some(tx)) = (unix, &json) {
            addrs.json_unix = Some(bound.path.clone());
            tracing::info!(output = "json_unix", path = %bound.path.display(), "listening");
            let (listener, file) = bound.into_parts();
            tasks.spawn(unix_accept_loop(listener, file, ctx("json_unix", tx)));
        }
        if let (Some((sock, local)), Some(tx), Some(dest)) = (udp, &nmea, cfg.nmea_udp) {
            addrs.nmea_udp_local = Some(local);
            tracing::info!(output = "nmea_udp", %local, %dest, "sending");
            tasks.spawn(udp_loop(
                sock,
                dest,
                tx.subscribe(),
                token.clone(),
                Arc::clone(&counters),
            ));
        }
        tasks.close();

        Ok(Self {
            talker,
            ptnthtm: cfg.nmea_ptnthtm,
            nmea_rate: Mutex::new(Decimator::new(Some(cfg.nmea_rate_hz))),
            json_rate: Mutex::new(Decimator::new(cfg.json_rate_hz)),
            nmea,
            json,
            addrs,
            counters,
            token,
            tasks,
        })
    }

    /// Send one report to every output. Never blocks: it formats the lines and puts them in
    /// the broadcast channels; outputs without a consumer are skipped.
    pub fn publish(&self, report: &HeadingOutput) {
        let due = |rate: &Mutex<Decimator>| {
            rate.lock()
                .map_or(true, |mut d| d.admit(report.device_time_s))
        };
        // The rate gates run whether or not anyone listens, so a client that connects joins the grid.
        let nmea_due = due(&self.nmea_rate);
        let json_due = due(&self.json_rate);
        if let Some(tx) = self
            .nmea
            .as_ref()
            .filter(|tx| nmea_due && tx.receiver_count() > 0)
        {
            let sentences = format_nmea_with(self.talker, report, self.ptnthtm);
            if !sentences.is_empty() {
                // An error only means that every receiver went away meanwhile.
                let _ = tx.send((Arc::from(sentences), report.received));
            }
        }
        if let Some(tx) = self
            .json
            .as_ref()
            .filter(|tx| json_due && tx.receiver_count() > 0)
        {
            let _ = tx.send((Arc::from(format_json_line(report)), report.received));
        }
    }

    /// The addresses actually bound (the real port when the config said port 0).
    pub fn local_addrs(&self) -> &LocalAddrs {
        &self.addrs
    }

    /// A handle for the control socket on the live counters.
    pub(crate) fn view(&self) -> OutputsView {
        OutputsView {
            counters: Arc::clone(&self.counters),
            addrs: self.addrs.clone(),
        }
    }

    /// A snapshot of the counters.
    pub fn stats(&self) -> OutputStats {
        let c = &self.counters;
        let (latency_samples, latency_p50_us, latency_p99_us) = c.latency.summary();
        OutputStats {
            clients: c.clients.load(Ordering::Relaxed),
            accepted: c.accepted.load(Ordering::Relaxed),
            refused: c.refused.load(Ordering::Relaxed),
            slow_disconnects: c.slow_disconnects.load(Ordering::Relaxed),
            lagged_messages: c.lagged_messages.load(Ordering::Relaxed),
            udp_datagrams: c.udp_datagrams.load(Ordering::Relaxed),
            udp_errors: c.udp_errors.load(Ordering::Relaxed),
            max_buffered_bytes: c.max_buffered_bytes.load(Ordering::Relaxed),
            latency_samples,
            latency_p50_us,
            latency_p99_us,
            latency_max_us: c.latency.max_us.load(Ordering::Relaxed),
        }
    }

    /// Stop every output and wait until all tasks have ended (clients closed, Unix socket removed).
    pub async fn shutdown(self) {
        self.token.cancel();
        self.tasks.wait().await;
    }
}

impl Drop for Outputs {
    fn drop(&mut self) {
        self.token.cancel();
    }
}

async fn bind_tcp(
    output: &'static str,
    addr: SocketAddr,
) -> Result<(TcpListener, SocketAddr), ServeError> {
    let err = |source| ServeError::Bind {
        output,
        addr,
        source,
    };
    let listener = TcpListener::bind(addr).await.map_err(err)?;
    let local = listener.local_addr().map_err(err)?;
    Ok((listener, local))
}

/// A UDP socket connected to `dest` (so only datagrams from `dest` could ever be queued),
/// bound to loopback for a loopback destination, else to the unspecified address.
async fn bind_udp(dest: SocketAddr) -> Result<(UdpSocket, SocketAddr), ServeError> {
    let err = |source| ServeError::Bind {
        output: "output.nmea_udp",
        addr: dest,
        source,
    };
    let local_ip = match dest.ip() {
        IpAddr::V4(ip) if ip.is_loopback() => IpAddr::V4(Ipv4Addr::LOCALHOST),
        IpAddr::V4(_) => IpAddr::V4(Ipv4Addr::UNSPECIFIED),
        IpAddr::V6(ip) if ip.is_loopback() => IpAddr::V6(Ipv6Addr::LOCALHOST),
        IpAddr::V6(_) => IpAddr::V6(Ipv6Addr::UNSPECIFIED),
    };
    let sock = UdpSocket::bind(SocketAddr::new(local_ip, 0))
        .await
        .map_err(err)?;
    if dest.is_ipv4() {
        // Needed for a broadcast destination such as 192.168.1.255, harmless otherwise.
        sock.set_broadcast(true).map_err(err)?;
    }
    sock.connect(dest).await.map_err(err)?;
    let local = sock.local_addr().map_err(err)?;
    Ok((sock, local))
}

/// What every client task of one listener shares.
#[derive(Clone)]
struct ClientCtx {
    output: &'static str,
    tx: broadcast::Sender<Line>,
    slots: Arc<Semaphore>,
    max_clients: usize,
    buffer_bytes: usize,
    counters: Arc<Counters>,
    token: CancellationToken,
    tasks: TaskTracker,
}

impl ClientCtx {
    /// Start serving a client, or refuse it (return `false`) when the listener is full.
    fn admit<R, W>(&self, peer: String, reader: R, writer: W) -> bool
    where
        R: AsyncRead + Unpin + Send + 'static,
        W: AsyncWrite + Unpin + Send + 'static,
    {
        let Ok(permit) = Arc::clone(&self.slots).try_acquire_owned() else {
            self.counters.refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(output = self.output, %peer, max_clients = self.max_clients, "refusing client: too many clients");
            return false;
        };
        // Subscribe before counting the client: once `clients` shows it, it gets every line.
        let rx = self.tx.subscribe();
        self.counters.accepted.fetch_add(1, Ordering::Relaxed);
        let guard = ClientGuard {
            counters: Arc::clone(&self.counters),
            output: self.output,
            _permit: permit,
        };
        self.counters.clients.fetch_add(1, Ordering::Relaxed);
        if let Some(n) = self.counters.output(self.output) {
            n.fetch_add(1, Ordering::Relaxed);
        }
        tracing::info!(output = self.output, %peer, "client connected");
        let ctx = self.clone();
        self.tasks.spawn(async move {
            let _guard = guard;
            let (end, sent) = pump(&ctx, reader, writer, rx).await;
            match end {
                End::Shutdown => tracing::info!(output = ctx.output, %peer, sent, "client closed: shutting down"),
                End::ClientClosed => tracing::info!(output = ctx.output, %peer, sent, "client disconnected"),
                End::WriteError(e) => {
                    tracing::info!(output = ctx.output, %peer, sent, error = %e, "client disconnected")
                }
                End::Slow { buffered } => {
                    ctx.counters.slow_disconnects.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(
                        output = ctx.output,
                        %peer,
                        sent,
                        buffered,
                        limit = ctx.buffer_bytes,
                        "disconnecting slow client: output buffer full"
                    );
                }
            }
        });
        true
    }
}

/// Holds a client's slot and keeps `clients` right, even if the task panics.
struct ClientGuard {
    counters: Arc<Counters>,
    output: &'static str,
    _permit: OwnedSemaphorePermit,
}

impl Drop for ClientGuard {
    fn drop(&mut self) {
        self.counters.clients.fetch_sub(1, Ordering::Relaxed);
        if let Some(n) = self.counters.output(self.output) {
            n.fetch_sub(1, Ordering::Relaxed);
        }
    }
}

/// Why a client's session ended.
enum End {
    Shutdown,
    ClientClosed,
    WriteError(std::io::Error),
    Slow { buffered: usize },
}

/// Move lines from the channel to the client through a bounded buffer; discard its input.
/// Returns why it ended and how many bytes were written.
async fn pump<R, W>(
    ctx: &ClientCtx,
    mut reader: R,
    mut writer: W,
    mut rx: broadcast::Receiver<Line>,
) -> (End, u64)
where
    R: AsyncRead + Unpin,
    W: AsyncWrite + Unpin,
{
    let mut pending = BytesMut::with_capacity(ctx.buffer_bytes.min(4096));
    let mut discard = [0u8; DISCARD_BUF];
    let mut sent = 0u64;
    // Arrival time of the oldest line still (partly) in `pending`: its latency is taken when the buffer
    // empties into the socket.
    let mut oldest: Option<Instant> = None;
    loop {
        tokio::select! {
            biased;
            () = ctx.token.cancelled() => return (End::Shutdown, sent),
            res = writer.write_buf(&mut pending), if !pending.is_empty() => match res {
                Ok(0) => return (End::ClientClosed, sent),
                Ok(n) => {
                    sent += n as u64;
                    if pending.is_empty() {
                        if let Some(t) = oldest.take() {
                            ctx.counters.latency.record(t);
                        }
                    }
                }
                Err(e) => return (End::WriteError(e), sent),
            },
            msg = rx.recv() => match msg {
                Ok((line, received)) => {
                    // A line always fits an empty buffer; otherwise the client is too slow.
                    if !pending.is_empty() && pending.len() + line.len() > ctx.buffer_bytes {
                        return (End::Slow { buffered: pending.len() }, sent);
                    }
                    if pending.is_empty() {
                        oldest = received;
                    }
                    pending.extend_from_slice(line.as_bytes());
                    ctx.counters.max_buffered_bytes.fetch_max(pending.len(), Ordering::Relaxed);
                }
                Err(RecvError::Lagged(n)) => {
                    ctx.counters.lagged_messages.fetch_add(n, Ordering::Relaxed);
                    tracing::warn!(output = ctx.output, lost = n, "client fell behind the broadcast channel; lines dropped");
                }
                Err(RecvError::Closed) => return (End::Shutdown, sent),
            },
            // Input is discarded unread; end of input (or an error) means the client is gone.
            res = reader.read(&mut discard) => match res {
                Ok(0) | Err(_) => return (End::ClientClosed, sent),
                Ok(_) => {}
            },
        }
    }
}

/// Cap the kernel's send buffer of a client socket at `bytes` (Linux doubles it; its minimum is
/// a few KiB), instead of TCP autotuning's megabytes, so that a stalled client is detected
/// after about `3 × client_buffer_bytes` rather than after megabytes of heading.
fn limit_kernel_buffer(socket: &impl std::os::fd::AsFd, output: &'static str, bytes: usize) {
    if let Err(e) = rustix::net::sockopt::set_socket_send_buffer_size(socket, bytes) {
        tracing::debug!(output, error = %e, "cannot set SO_SNDBUF");
    }
}

/// Wait after an accept error, unless shutting down. Returns `false` on shutdown.
async fn accept_backoff(
    output: &'static str,
    error: &std::io::Error,
    token: &CancellationToken,
) -> bool {
    tracing::warn!(output, %error, "accept failed");
    tokio::select! {
        () = token.cancelled() => false,
        () = tokio::time::sleep(ACCEPT_BACKOFF) => true,
    }
}

async fn tcp_accept_loop(listener: TcpListener, ctx: ClientCtx) {
    loop {
        let accepted = tokio::select! {
            () = ctx.token.cancelled() => break,
            res = listener.accept() => res,
        };
        match accepted {
            Ok((stream, peer)) => {
                // Heading lines are small and latency matters.
                let _ = stream.set_nodelay(true);
                limit_kernel_buffer(&stream, ctx.output, ctx.buffer_bytes);
                let (reader, writer) = stream.into_split();
                // A refused client's stream is dropped here, which closes it.
                ctx.admit(peer.to_string(), reader, writer);
            }
            Err(e) => {
                if !accept_backoff(ctx.output, &e, &ctx.token).await {
                    break;
                }
            }
        }
    }
    tracing::debug!(output = ctx.output, "listener stopped");
}

async fn unix_accept_loop(listener: UnixListener, file: SocketFile, ctx: ClientCtx) {
    loop {
        let accepted = tokio::select! {
            () = ctx.token.cancelled() => break,
            res = listener.accept() => res,
        };
        match accepted {
            Ok((stream, _addr)) => {
                let peer = match stream.peer_cred() {
                    Ok(cred) => match cred.pid() {
                        Some(pid) => format!("uid={} gid={} pid={pid}", cred.uid(), cred.gid()),
                        None => format!("uid={} gid={}", cred.uid(), cred.gid()),
                    },
                    Err(_) => "unknown".to_owned(),
                };
                limit_kernel_buffer(&stream, ctx.output, ctx.buffer_bytes);
                let (reader, writer) = stream.into_split();
                ctx.admit(peer, reader, writer);
            }
            Err(e) => {
                if !accept_backoff(ctx.output, &e, &ctx.token).await {
                    break;
                }
            }
        }
    }
    drop(listener);
    drop(file);
    tracing::debug!(output = ctx.output, "listener stopped, socket removed");
}

async fn udp_loop(
    sock: UdpSocket,
    dest: SocketAddr,
    mut rx: broadcast::Receiver<Line>,
    token: CancellationToken,
    counters: Arc<Counters>,
) {
    // Nobody listening at `dest` makes every other send fail (the ICMP error of the last datagram comes back
    // on the next one): the first failure is logged, then a count per service.log_repeat_s.
    let mut failures = RateLimitedLog::new();
    let mut last_error = Instant::now();
    loop {
        let msg = tokio::select! {
            () = token.cancelled() => break,
            msg = rx.recv() => msg,
        };
        match msg {
            // One sentence per datagram: what OpenCPN, Signal K and gpsd expect.
            Ok((text, received)) => {
                for sentence in text.split_inclusive('\n') {
                    match sock.send(sentence.as_bytes()).await {
                        Ok(_) => {
                            counters.udp_datagrams.fetch_add(1, Ordering::Relaxed);
                            if let Some(t) = received {
                                counters.latency.record(t);
                            }
                            // Recovered only once a whole summary interval went by without an error.
                            if failures.active() && last_error.elapsed() >= failures.interval() {
                                let unlogged = failures.reset();
                                tracing::info!(output = "nmea_udp", %dest, failures_not_logged = unlogged, "sending again");
                            }
                        }
                        Err(e) => {
                            counters.udp_errors.fetch_add(1, Ordering::Relaxed);
                            last_error = Instant::now();
                            match failures.hit(last_error) {
                                Occurrence::First => {
                                    tracing::warn!(output = "nmea_udp", %dest, error = %e, "send failed; further failures are counted")
                                }
                                Occurrence::Summary { repeated } => {
                                    tracing::warn!(output = "nmea_udp", %dest, error = %e, failures = repeated, "sends still failing")
                                }
                                Occurrence::Quiet => {}
                            }
                        }
                    }
                }
            }
            Err(RecvError::Lagged(n)) => {
                counters.lagged_messages.fetch_add(n, Ordering::Relaxed);
                tracing::warn!(
                    output = "nmea_udp",
                    lost = n,
                    "UDP output fell behind; lines dropped"
                );
            }
            Err(RecvError::Closed) => break,
        }
    }
    tracing::debug!(output = "nmea_udp", "stopped");
}

#[cfg(test)]
mod latency_tests {
    use super::*;

    #[test]
    fn buckets_bound_the_value_and_percentiles_come_from_the_counts() {
        for us in [0u64, 1, 7, 100, 999, 12_345, 1_000_000] {
            let b = Latency::bucket(us);
            assert!(
                Latency::upper_us(b) >= us,
                "{us} µs above its bucket's bound"
            );
            // Quarter-octave buckets: the bound is within 19 % (2^¼) of the value, plus rounding.
            assert!(
                Latency::upper_us(b) as f64 <= (us as f64 + 1.0) * 1.19 + 1.0,
                "{us}"
            );
        }
        let l = Latency::default();
        assert_eq!(l.summary(), (0, 0, 0));
        for _ in 0..99 {
            l.buckets[Latency::bucket(100)].fetch_add(1, Ordering::Relaxed);
        }
        l.buckets[Latency::bucket(50_000)].fetch_add(1, Ordering::Relaxed);
        let (n, p50, p99) = l.summary();
        assert_eq!(n, 100);
        assert!((100..=120).contains(&p50), "{p50}");
        assert!((100..=120).contains(&p99), "{p99}");
    }
}
