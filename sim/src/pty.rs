//! Running the [`Simulator`] on a pseudo-terminal, driven by tokio.
//!
//! The simulator owns the pty *master*; a host opens the *slave* path (`/dev/pts/N`) exactly as it would
//! open a USB serial adapter. The slave is also kept open here for the simulator's whole life: on Linux a
//! master whose slave has no open file descriptor reads as EIO, so without it the simulator could not run
//! before a host connects or after one disconnects. Bytes written while no host reads pile up in the tty
//! buffer until writes would block; the simulator then drops stream frames (counted in STATUS) rather than
//! queue without bound, like a device whose link cannot keep up.
//!
//! Unplug (`faults.unplug`): when the simulator's link goes down the master and the keepalive descriptor
//! are closed, so the pty pair is destroyed. A host reading the slave then gets end of file (read returns
//! 0) or `EIO`, a poll reports `POLLHUP`, writes fail with `EIO`, and the `/dev/pts/N` node disappears.
//! Bytes queued for the host are lost. When the link comes back a **new** pty pair is opened (its number
//! may differ: the old one stays allocated while a host still holds it), [`SimHandle::device_path`] and
//! [`SimHandle::plug_state`] report it, and `compassd simulate --link` re-points its symlink, so a host
//! that reopens the symlink reconnects. While unplugged the device keeps running (unless the unplug says
//! `reboot = true`); its frames are lost and counted.
//!
//! Time: device time = wall time since start × `speed`. Every [`TICK`] of wall time the simulator produces
//! every frame due up to the new device time, so at speed 100 a 10 ms tick carries one second of samples
//! in a burst. Host commands are answered as soon as they arrive, at the device time of the last tick.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tokio_serial::{SerialPort, SerialStream};
use tokio_util::sync::CancellationToken;

use super::device::{DeviceStatus, Simulator};
use super::faults::FaultCounters;
use super::{SimConfig, SimError};

/// Wall-clock period of the simulator's tick.
pub const TICK: Duration = Duration::from_millis(10);

/// Most bytes queued for the host before stream frames are dropped. Large enough for one tick at the
/// highest supported rate × speed in tests, small enough that a host that stops reading never causes
/// unbounded memory use.
pub const MAX_PENDING_BYTES: usize = 256 * 1024;

/// Highest accepted `speed`.
pub const MAX_SPEED: f64 = 10_000.0;

/// A pseudo-terminal pair, in raw mode: the master for the device, the slave's path for a host.
#[derive(Debug)]
pub struct PtyPair {
    /// The master: the simulated device reads and writes here.
    pub device: SerialStream,
    /// A plain descriptor of the slave, held so the master never sees a hang-up (see the module docs).
    /// It takes no lock, so a host may open the slave exclusively.
    pub keepalive: std::fs::File,
    /// Path of the slave, the serial device a host opens.
    pub host_path: PathBuf,
}

/// Opens a raw pseudo-terminal pair. Must be called inside a tokio runtime (the master registers with it).
pub fn open_pty_pair() -> Result<PtyPair, SimError> {
    use std::os::unix::fs::OpenOptionsExt;
    let (device, host) = SerialStream::pair().map_err(SimError::Pty)?;
    // serialport's `pair()` opens the master with posix_openpt(O_RDWR), without O_CLOEXEC: every process
    // forked meanwhile (gpsd, mosquitto, compassd started by another test or by the service) kept it open, so
    // an unplug (the master dropped) never hung the slave up and a host's read waited for ever (the short
    // soak's raw link stopped at its first unplug, 3135-3157 frames, when run beside the other tests).
    {
        use nix::fcntl::{fcntl, FcntlArg, FdFlag};
        use std::os::unix::io::AsRawFd;
        fcntl(device.as_raw_fd(), FcntlArg::F_SETFD(FdFlag::FD_CLOEXEC))
            .map_err(|e| SimError::Io(e.into()))?;
    }
    let host_path = host.name().map(PathBuf::from).ok_or_else(|| {
        SimError::Pty(tokio_serial::Error::new(
            tokio_serial::ErrorKind::Unknown,
            "the pty slave has no path",
        ))
    })?;
    // The serial-port slave holds TIOCEXCL and an flock, which would keep a host (opening exclusively, as
    // serial libraries do) out. Replace it by a lock-free descriptor before letting it go, so the slave is
    // never without an open descriptor; the tty keeps the raw mode `pair()` set.
    let keepalive = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .custom_flags(libc::O_NOCTTY)
        .open(&host_path)
        .map_err(SimError::Io)?;
    drop(host);
    Ok(PtyPair {
        device,
        keepalive,
        host_path,
    })
}

/// What a finished run reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimSummary {
    /// The device's counters at shutdown.
    pub status: DeviceStatus,
    /// Device time at shutdown, µs.
    pub device_time_us: u64,
    /// Bytes written to the host.
    pub bytes_sent: u64,
    /// Bytes that were queued for the host when the link was unplugged (lost with the pty).
    pub bytes_lost_unplugged: u64,
    /// Everything injected (see [`FaultCounters`]).
    pub faults: FaultCounters,
}

/// Whether the simulated module is plugged in (its USB connection), as [`SimHandle`] reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlugState {
    /// The pty slave a host opens: the current one while connected, the last one while unplugged.
    pub path: PathBuf,
    /// A pty pair exists (false while unplugged).
    pub connected: bool,
    /// Pty pairs opened so far: 1 at start, +1 at every replug.
    pub connections: u64,
}

/// A simulator running in a tokio task.
#[derive(Debug)]
pub struct SimHandle {
    plug: watch::Receiver<PlugState>,
    counters: Arc<Mutex<FaultCounters>>,
    task: JoinHandle<Result<SimSummary, SimError>>,
    epoch: (std::time::Instant, f64),
}

impl SimHandle {
    /// The simulator's time 0 (device time before any reboot), as a monotonic instant and as UTC (Unix
    /// seconds): for a GNSS link on the same clock ([`crate::gnss::run_gnss_link_at`]).
    pub fn epoch(&self) -> (std::time::Instant, f64) {
        self.epoch
    }

    /// The serial device path a host opens (the current pty slave; it changes at a replug).
    pub fn device_path(&self) -> PathBuf {
        self.plug.borrow().path.clone()
    }

    /// The plug state now.
    pub fn plug_state(&self) -> PlugState {
        self.plug.borrow().clone()
    }

    /// A receiver that sees every change of the plug state (to follow unplugs without polling).
    pub fn subscribe_plug(&self) -> watch::Receiver<PlugState> {
        self.plug.clone()
    }

    /// Waits until the module is unplugged (at once if it is).
    pub async fn wait_unplugged(&self) -> Result<PlugState, SimError> {
        self.wait_plug(|s| !s.connected).await
    }

    /// Waits until a pty pair number `connections` (1 = the first, 2 = after the first replug...) is
    /// connected, and returns it (its path is what a host opens).
    pub async fn wait_replugged(&self, connections: u64) -> Result<PlugState, SimError> {
        self.wait_plug(|s| s.connected && s.connections >= connections)
            .await
    }

    async fn wait_plug(&self, f: impl FnMut(&PlugState) -> bool) -> Result<PlugState, SimError> {
        let mut rx = self.plug.clone();
        let state = rx.wait_for(f).await.map_err(|_| SimError::Stopped)?;
        Ok(state.clone())
    }

    /// Everything injected so far (updated every tick).
    pub fn fault_counters(&self) -> FaultCounters {
        *self.counters.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Waits for the simulator to stop (after its shutdown token was cancelled, or on an I/O error).
    pub async fn join(self) -> Result<SimSummary, SimError> {
        self.task.await.map_err(SimError::Task)?
    }
}

/// Checks a speed factor.
pub fn check_speed(speed: f64) -> Result<(), SimError> {
    if speed.is_finite() && (1.0..=MAX_SPEED).contains(&speed) {
        Ok(())
    } else {
        Err(SimError::InvalidSpeed(speed))
    }
}

/// Powers up a simulator from `config` on a new pty pair and runs it in a task until `shutdown` is
/// cancelled. Returns once the device is ready: the host may open [`SimHandle::device_path`] at once.
pub async fn run_on_pty(
    config: SimConfig,
    shutdown: CancellationToken,
) -> Result<SimHandle, SimError> {
    check_speed(config.speed)?;
    let sim = Simulator::new(&config)?;
    let pair = open_pty_pair()?;
    let (plug_tx, plug) = watch::channel(PlugState {
        path: pair.host_path.clone(),
        connected: true,
        connections: 1,
    });
    let counters = Arc::new(Mutex::new(FaultCounters::default()));
    // Device time 0, on the monotonic clock and on UTC, taken together: a GNSS link given them stamps and
    // sends its fixes on this very clock (`run_gnss_link_at`).
    let start = tokio::time::Instant::now();
    let start_utc_s = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());
    let task = tokio::spawn(run_loop(
        sim,
        pair,
        (start, config.speed),
        shutdown,
        plug_tx,
        counters.clone(),
    ));
    Ok(SimHandle {
        plug,
        counters,
        task,
        epoch: (start.into_std(), start_utc_s),
    })
}

/// The open pty: the master's halves and the slave keepalive.
type Halves = (
    tokio::io::ReadHalf<SerialStream>,
    tokio::io::WriteHalf<SerialStream>,
    std::fs::File,
);

fn halves(pair: PtyPair) -> Halves {
    let (rx, tx) = tokio::io::split(pair.device);
    (rx, tx, pair.keepalive)
}

async fn read_port(
    rx: &mut Option<tokio::io::ReadHalf<SerialStream>>,
    buf: &mut [u8],
) -> std::io::Result<usize> {
    match rx {
        Some(r) => r.read(buf).await,
        None => std::future::pending().await,
    }
}

async fn write_port(
    tx: &mut Option<tokio::io::WriteHalf<SerialStream>>,
    data: &[u8],
) -> std::io::Result<usize> {
    match tx {
        Some(t) => t.write(data).await,
        None => std::future::pending().await,
    }
}

async fn run_loop(
    mut sim: Simulator,
    pair: PtyPair,
    (start, speed): (tokio::time::Instant, f64),
    shutdown: CancellationToken,
    plug: watch::Sender<PlugState>,
    counters: Arc<Mutex<FaultCounters>>,
) -> Result<SimSummary, SimError> {
    let (rx, tx, keepalive) = halves(pair);
    let (mut rx, mut tx, mut keepalive) = (Some(rx), Some(tx), Some(keepalive));
    let mut ticker = tokio::time::interval(TICK);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut pending: Vec<u8> = Vec::new();
    let mut bytes_sent = 0u64;
    let mut bytes_lost_unplugged = 0u64;
    let mut buf = vec![0u8; 4096];
    let result = loop {
        tokio::select! {
            biased;
            () = shutdown.cancelled() => break Ok(()),
            r = read_port(&mut rx, &mut buf) => match r {
                Ok(0) => {
                    // A pty master does not normally report end of file; wait a tick instead of spinning.
                    ticker.tick().await;
                }
                Ok(n) => pending.extend(sim.handle_bytes(buf.get(..n).unwrap_or_default())),
                Err(e) if is_transient(&e) => {}
                Err(e) => break Err(SimError::Io(e)),
            },
            r = write_port(&mut tx, &pending), if !pending.is_empty() => match r {
                Ok(n) => {
                    pending.drain(..n.min(pending.len()));
                    bytes_sent += n as u64;
                }
                Err(e) if is_transient(&e) => {}
                Err(e) => break Err(SimError::Io(e)),
            },
            _ = ticker.tick() => {
                let now_us = (start.elapsed().as_secs_f64() * speed * 1e6) as u64;
                let budget = MAX_PENDING_BYTES.saturating_sub(pending.len());
                pending.extend(sim.tick_with_budget(now_us, budget));
                *counters.lock().unwrap_or_else(|p| p.into_inner()) = sim.fault_counters();
                match (rx.is_some(), sim.plugged_in()) {
                    (true, false) => {
                        // Unplugged: destroy the pty pair; what was queued is lost with it.
                        (rx, tx, keepalive) = (None, None, None);
                        bytes_lost_unplugged += pending.len() as u64;
                        sim.count_frames_lost_queued(whole_frames(&pending));
                        pending.clear();
                        plug.send_modify(|s| s.connected = false);
                        tracing::info!("simulated unplug: the pty is closed");
                    }
                    (false, true) => {
                        let pair = match open_pty_pair() {
                            Ok(p) => p,
                            Err(e) => break Err(e),
                        };
                        let path = pair.host_path.clone();
                        let (r, t, k) = halves(pair);
                        (rx, tx, keepalive) = (Some(r), Some(t), Some(k));
                        tracing::info!(device = %path.display(), "simulated replug: a new pty");
                        plug.send_modify(|s| {
                            s.path = path;
                            s.connected = true;
                            s.connections += 1;
                        });
                    }
                    _ => {}
                }
            }
        }
    };
    // Best effort: hand over what is queued (the host may be gone), then flush the truth file.
    if let (false, Some(t)) = (pending.is_empty(), tx.as_mut()) {
        let _ = tokio::time::timeout(Duration::from_millis(200), t.write_all(&pending)).await;
    }
    drop(keepalive);
    let truth = sim.flush_truth();
    result?;
    truth.map_err(SimError::Io)?;
    Ok(SimSummary {
        status: sim.status(),
        device_time_us: sim.now_us(),
        bytes_sent,
        bytes_lost_unplugged,
        faults: sim.fault_counters(),
    })
}

/// The frames a decoder accepts in `bytes`: what of a destroyed queue the host would have read (a frame cut by
/// an earlier partial write is no frame to it either).
fn whole_frames(bytes: &[u8]) -> u64 {
    let mut decoder = compassd_protocol::Decoder::new();
    let mut rest = bytes;
    let mut frames = 0;
    loop {
        let taken = decoder.push(rest);
        rest = rest.get(taken..).unwrap_or_default();
        while let Some(item) = decoder.next_frame() {
            frames += u64::from(item.is_ok());
        }
        if rest.is_empty() || taken == 0 {
            break frames;
        }
    }
}

fn is_transient(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::io::AsRawFd;

    /// The pty master is closed in every process the test binary or the service forks (gpsd, compassd): one that
    /// inherited it kept an unplugged pty alive, and a host's read on its slave never ended.
    #[tokio::test]
    async fn the_pty_master_is_not_inherited_by_child_processes() {
        let pair = open_pty_pair().unwrap_or_else(|e| panic!("a pty pair: {e}"));
        let flags = nix::fcntl::fcntl(pair.device.as_raw_fd(), nix::fcntl::FcntlArg::F_GETFD)
            .unwrap_or_else(|e| panic!("F_GETFD: {e}"));
        assert!(
            nix::fcntl::FdFlag::from_bits_truncate(flags).contains(nix::fcntl::FdFlag::FD_CLOEXEC),
            "the master is inherited: fd flags {flags:#x}"
        );
        let flags = nix::fcntl::fcntl(pair.keepalive.as_raw_fd(), nix::fcntl::FcntlArg::F_GETFD)
            .unwrap_or_else(|e| panic!("F_GETFD: {e}"));
        assert!(
            nix::fcntl::FdFlag::from_bits_truncate(flags).contains(nix::fcntl::FdFlag::FD_CLOEXEC),
            "the slave keepalive is inherited: fd flags {flags:#x}"
        );
    }
}
