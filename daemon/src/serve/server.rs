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
    addrs: Arc<Mutex<LocalAddrs>>,
}

impl OutputsView {
    /// The outputs' addresses, clients, counters and latency histogram, as JSON.
    pub(crate) fn report(&self) -> serde_json::Value {
        let c = &self.counters;
        let addrs = self
            .addrs
            .lock()
            .map_or_else(|p| p.into_inner().clone(), |a| a.clone());
        let addr = |name: &str| -> Option<String> {
            match name {
                "nmea_tcp" => addrs.nmea_tcp.map(|a| a.to_string()),
                "json_tcp" => addrs.json_tcp.map(|a| a.to_string()),
                _ => addrs.json_unix.as_ref().map(|p| p.display().to_string()),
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
        if let Some(dest) = addrs.nmea_udp_peer {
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
/// Unix socket file is removed. [`Outputs::reconfigure`] applies a reload in place.
#[derive(Debug)]
pub struct Outputs {
    /// What each report becomes: talker, sentence set, rates; changed in place by a reload.
    format: Mutex<Format>,
    /// The NMEA and JSON channels: made once, so a reload's new listener joins the same stream.
    nmea: broadcast::Sender<Line>,
    json: broadcast::Sender<Line>,
    /// The listeners and the UDP sender, one token each; a reload stops only those whose address changed.
    units: tokio::sync::Mutex<Units>,
    /// The settings in force.
    settings: Mutex<OutputSettings>,
    addrs: Arc<Mutex<LocalAddrs>>,
    limits: Arc<Limits>,
    counters: Arc<Counters>,
    token: CancellationToken,
    tasks: TaskTracker,
}

/// What a report becomes, per the settings in force.
#[derive(Debug)]
struct Format {
    talker: Talker,
    /// `output.nmea_ptnthtm`: `$PTNTHTM` (attitude for gpsd) after HDG and HDT.
    ptnthtm: bool,
    /// `output.nmea_rate_hz` and `output.json_rate_hz`, by device time.
    nmea_rate_hz: f64,
    json_rate_hz: Option<f64>,
    nmea_rate: Decimator,
    json_rate: Decimator,
}

/// The client limits every listener reads at each new client (`max_clients`: clients connected beyond a
/// lowered limit stay) and each line (`client_buffer_bytes`, for the clients already connected too; their
/// kernel send buffer keeps its size): a reload changes them in place.
#[derive(Debug)]
struct Limits {
    max_clients: AtomicUsize,
    buffer_bytes: AtomicUsize,
}

/// One running output (a listener with its clients, or the UDP sender): stopped by its own token.
#[derive(Debug)]
struct Unit {
    token: CancellationToken,
}

impl Drop for Unit {
    fn drop(&mut self) {
        self.token.cancel();
    }
}

#[derive(Debug, Default)]
struct Units {
    nmea_tcp: Option<Unit>,
    json_tcp: Option<Unit>,
    json_unix: Option<Unit>,
    nmea_udp: Option<Unit>,
}

/// The sockets of the outputs a (re)configuration starts, bound before anything running is touched.
#[derive(Default)]
struct Bound {
    nmea_tcp: Option<(TcpListener, SocketAddr)>,
    json_tcp: Option<(TcpListener, SocketAddr)>,
    json_unix: Option<unix_socket::BoundUnix>,
    nmea_udp: Option<(UdpSocket, SocketAddr, SocketAddr)>,
}

/// Which outputs a new configuration starts anew: those whose address changed (or that appear).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Moved {
    nmea_tcp: bool,
    json_tcp: bool,
    json_unix: bool,
    nmea_udp: bool,
}

impl Moved {
    fn between(old: Option<&OutputSettings>, new: &OutputSettings) -> Self {
        match old {
            None => Self {
                nmea_tcp: true,
                json_tcp: true,
                json_unix: true,
                nmea_udp: true,
            },
            Some(o) => Self {
                nmea_tcp: o.nmea_tcp != new.nmea_tcp,
                json_tcp: o.json_tcp != new.json_tcp,
                json_unix: o.json_unix != new.json_unix,
                nmea_udp: o.nmea_udp != new.nmea_udp,
            },
        }
    }
}

/// Binds the outputs of `cfg` that `moved` names, all or none.
async fn bind_moved(cfg: &OutputSettings, moved: Moved) -> Result<Bound, ServeError> {
    let mut b = Bound::default();
    if let (true, Some(addr)) = (moved.nmea_tcp, cfg.nmea_tcp) {
        b.nmea_tcp = Some(bind_tcp("output.nmea_tcp", addr).await?);
    }
    if let (true, Some(addr)) = (moved.json_tcp, cfg.json_tcp) {
        b.json_tcp = Some(bind_tcp("output.json_tcp", addr).await?);
    }
    if let (true, Some(dest)) = (moved.nmea_udp, cfg.nmea_udp) {
        let (sock, local) = bind_udp(dest).await?;
        b.nmea_udp = Some((sock, local, dest));
    }
    if let (true, Some(path)) = (moved.json_unix, cfg.json_unix.as_deref()) {
        b.json_unix = Some(unix_socket::bind("output.json_unix", path)?);
    }
    Ok(b)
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
        let moved = Moved::between(None, cfg);
        let bound = bind_moved(cfg, moved).await?;
        let outputs = Self {
            format: Mutex::new(Format {
                talker,
                ptnthtm: cfg.nmea_ptnthtm,
                nmea_rate_hz: cfg.nmea_rate_hz,
                json_rate_hz: cfg.json_rate_hz,
                nmea_rate: Decimator::new(Some(cfg.nmea_rate_hz)),
                json_rate: Decimator::new(cfg.json_rate_hz),
            }),
            nmea: broadcast::channel::<Line>(CHANNEL_CAPACITY).0,
            json: broadcast::channel::<Line>(CHANNEL_CAPACITY).0,
            units: tokio::sync::Mutex::new(Units::default()),
            settings: Mutex::new(cfg.clone()),
            addrs: Arc::new(Mutex::new(LocalAddrs::default())),
            limits: Arc::new(Limits {
                max_clients: AtomicUsize::new(cfg.max_clients),
                buffer_bytes: AtomicUsize::new(cfg.client_buffer_bytes),
            }),
            counters: Arc::new(Counters::default()),
            token: shutdown.child_token(),
            tasks: TaskTracker::new(),
        };
        for (key, addr) in cfg.non_loopback_listeners() {
            tracing::warn!(output = log_name(key), %addr, "listening on a non-loopback address");
        }
        let mut units = outputs.units.lock().await;
        outputs.spawn_moved(&mut units, cfg, moved, bound);
        drop(units);
        outputs.tasks.close();
        Ok(outputs)
    }

    /// Applies new output settings in place (a reload): an output whose address did not change keeps its
    /// listener and its clients; the talker, the sentence set, the rates and the client limits change for
    /// every client at the next line. An output whose address changed is bound anew first and its old
    /// listener closed with its clients; an output removed is closed. On an error (an address in use)
    /// nothing was changed. Returns what was restarted, as config keys (empty: everything kept).
    pub async fn reconfigure(&self, new: &OutputSettings) -> Result<Vec<&'static str>, ServeError> {
        let talker = Talker::new(&new.talker)?;
        let mut units = self.units.lock().await;
        let old = self
            .settings
            .lock()
            .map_or_else(|p| p.into_inner().clone(), |s| s.clone());
        let moved = Moved::between(Some(&old), new);
        // All or nothing: every new socket is bound before a running output is stopped.
        let bound = bind_moved(new, moved).await?;
        let mut restarted = Vec::new();
        for (key, was, now) in [
            ("output.nmea_tcp", moved.nmea_tcp, new.nmea_tcp.is_some()),
            ("output.json_tcp", moved.json_tcp, new.json_tcp.is_some()),
            ("output.json_unix", moved.json_unix, new.json_unix.is_some()),
            ("output.nmea_udp", moved.nmea_udp, new.nmea_udp.is_some()),
        ] {
            if was {
                restarted.push(key);
                if now {
                    tracing::info!(
                        output = log_name(key),
                        "address changed: the old one closes with its clients"
                    );
                }
            }
        }
        for (key, addr) in new.non_loopback_listeners() {
            if (key == "output.nmea_tcp" && moved.nmea_tcp)
                || (key == "output.json_tcp" && moved.json_tcp)
            {
                tracing::warn!(output = log_name(key), %addr, "listening on a non-loopback address");
            }
        }
        self.spawn_moved(&mut units, new, moved, bound);
        self.limits
            .max_clients
            .store(new.max_clients, Ordering::Relaxed);
        self.limits
            .buffer_bytes
            .store(new.client_buffer_bytes, Ordering::Relaxed);
        if let Ok(mut f) = self.format.lock() {
            f.talker = talker;
            f.ptnthtm = new.nmea_ptnthtm;
            // A rate that did not change keeps its grid.
            if f.nmea_rate_hz != new.nmea_rate_hz {
                f.nmea_rate_hz = new.nmea_rate_hz;
                f.nmea_rate = Decimator::new(Some(new.nmea_rate_hz));
            }
            if f.json_rate_hz != new.json_rate_hz {
                f.json_rate_hz = new.json_rate_hz;
                f.json_rate = Decimator::new(new.json_rate_hz);
            }
        }
        if let Ok(mut s) = self.settings.lock() {
            *s = new.clone();
        }
        Ok(restarted)
    }

    /// Stops the outputs `moved` names and starts those of them `bound` holds.
    fn spawn_moved(&self, units: &mut Units, cfg: &OutputSettings, moved: Moved, bound: Bound) {
        let mut addrs = self
            .addrs
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let ctx = |output: &'static str,
                   tx: &broadcast::Sender<Line>,
                   token: &CancellationToken| ClientCtx {
            output,
            tx: tx.clone(),
            connected: Arc::new(AtomicUsize::new(0)),
            limits: Arc::clone(&self.limits),
            counters: Arc::clone(&self.counters),
            token: token.clone(),
            tasks: self.tasks.clone(),
        };
        if moved.nmea_tcp {
            units.nmea_tcp = None;
            addrs.nmea_tcp = None;
            if let Some((listener, addr)) = bound.nmea_tcp {
                let token = self.token.child_token();
                addrs.nmea_tcp = Some(addr);
                tracing::info!(output = "nmea_tcp", %addr, "listening");
                self.tasks.spawn(tcp_accept_loop(
                    listener,
                    ctx("nmea_tcp", &self.nmea, &token),
                ));
                units.nmea_tcp = Some(Unit { token });
            }
        }
        if moved.json_tcp {
            units.json_tcp = None;
            addrs.json_tcp = None;
            if let Some((listener, addr)) = bound.json_tcp {
                let token = self.token.child_token();
                addrs.json_tcp = Some(addr);
                tracing::info!(output = "json_tcp", %addr, "listening");
                self.tasks.spawn(tcp_accept_loop(
                    listener,
                    ctx("json_tcp", &self.json, &token),
                ));
                units.json_tcp = Some(Unit { token });
            }
        }
        if moved.json_unix {
            units.json_unix = None;
            addrs.json_unix = None;
            if let Some(b) = bound.json_unix {
                let token = self.token.child_token();
                addrs.json_unix = Some(b.path.clone());
                tracing::info!(output = "json_unix", path = %b.path.display(), "listening");
                let (listener, file) = b.into_parts();
                self.tasks.spawn(unix_accept_loop(
                    listener,
                    file,
                    ctx("json_unix", &self.json, &token),
                ));
                units.json_unix = Some(Unit { token });
            }
        }
        if moved.nmea_udp {
            units.nmea_udp = None;
            addrs.nmea_udp_local = None;
            addrs.nmea_udp_peer = cfg.nmea_udp;
            if let Some((sock, local, dest)) = bound.nmea_udp {
                let token = self.token.child_token();
                addrs.nmea_udp_local = Some(local);
                tracing::info!(output = "nmea_udp", %local, %dest, "sending");
                self.tasks.spawn(udp_loop(
                    sock,
                    dest,
                    self.nmea.subscribe(),
                    token.clone(),
                    Arc::clone(&self.counters),
                ));
                units.nmea_udp = Some(Unit { token });
            }
        }
    }

    /// Send one report to every output. Never blocks: it formats the lines and puts them in
    /// the broadcast channels; outputs without a consumer are skipped.
    pub fn publish(&self, report: &HeadingOutput) {
        let Ok(mut f) = self.format.lock() else {
            return;
        };
        // The rate gates run whether or not anyone listens, so a client that connects joins the grid.
        let nmea_due = f.nmea_rate.admit(report.device_time_s);
        let json_due = f.json_rate.admit(report.device_time_s);
        if nmea_due && self.nmea.receiver_count() > 0 {
            let sentences = format_nmea_with(f.talker, report, f.ptnthtm);
            if !sentences.is_empty() {
                // An error only means that every receiver went away meanwhile.
                let _ = self.nmea.send((Arc::from(sentences), report.received));
            }
        }
        drop(f);
        if json_due && self.json.receiver_count() > 0 {
            let _ = self
                .json
                .send((Arc::from(format_json_line(report)), report.received));
        }
    }

    /// `output.attitude_estimator` now (a reload changes it; the module link reads it at every sample).
    pub fn attitude_estimator(&self) -> bool {
        self.settings.lock().map_or(true, |s| s.attitude_estimator)
    }

    /// The addresses actually bound (the real port when the config said port 0).
    pub fn local_addrs(&self) -> LocalAddrs {
        self.addrs
            .lock()
            .map_or_else(|p| p.into_inner().clone(), |a| a.clone())
    }

    /// A handle for the control socket on the live counters.
    pub(crate) fn view(&self) -> OutputsView {
        OutputsView {
            counters: Arc::clone(&self.counters),
            addrs: Arc::clone(&self.addrs),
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
    /// This listener's clients now.
    connected: Arc<AtomicUsize>,
    limits: Arc<Limits>,
    counters: Arc<Counters>,
    /// The listener's: its clients close with it.
    token: CancellationToken,
    tasks: TaskTracker,
}

impl ClientCtx {
    /// `client_buffer_bytes` now.
    fn buffer_bytes(&self) -> usize {
        self.limits.buffer_bytes.load(Ordering::Relaxed)
    }

    /// Start serving a client, or refuse it (return `false`) when the listener is full.
    fn admit<R, W>(&self, peer: String, reader: R, writer: W) -> bool
    where
        R: AsyncRead + Unpin + Send + 'static,
        W: AsyncWrite + Unpin + Send + 'static,
    {
        let max_clients = self.limits.max_clients.load(Ordering::Relaxed);
        if self.connected.fetch_add(1, Ordering::AcqRel) >= max_clients {
            self.connected.fetch_sub(1, Ordering::AcqRel);
            self.counters.refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(output = self.output, %peer, max_clients, "refusing client: too many clients");
            return false;
        }
        // Subscribe before counting the client: once `clients` shows it, it gets every line.
        let rx = self.tx.subscribe();
        self.counters.accepted.fetch_add(1, Ordering::Relaxed);
        let guard = ClientGuard {
            counters: Arc::clone(&self.counters),
            output: self.output,
            connected: Arc::clone(&self.connected),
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
                        limit = ctx.buffer_bytes(),
                        "disconnecting slow client: output buffer full"
                    );
                }
            }
        });
        true
    }
}

/// Holds a client's place and keeps `clients` right, even if the task panics.
struct ClientGuard {
    counters: Arc<Counters>,
    output: &'static str,
    connected: Arc<AtomicUsize>,
}

impl Drop for ClientGuard {
    fn drop(&mut self) {
        self.connected.fetch_sub(1, Ordering::AcqRel);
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
    let mut pending = BytesMut::with_capacity(ctx.buffer_bytes().min(4096));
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
                    if !pending.is_empty() && pending.len() + line.len() > ctx.buffer_bytes() {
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

/// An output as the log names it: `json_tcp`, as the listener's and the clients' lines do (a config key
/// such as `output.json_tcp`, as errors and a reload's answer name it, loses its table).
fn log_name(key: &str) -> &str {
    key.strip_prefix("output.").unwrap_or(key)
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
                limit_kernel_buffer(&stream, ctx.output, ctx.buffer_bytes());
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
                limit_kernel_buffer(&stream, ctx.output, ctx.buffer_bytes());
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
