//! Running the [`Simulator`] on a pseudo-terminal, driven by tokio.
//!
//! The simulator owns the pty *master*; a host opens the *slave* path (`/dev/pts/N`) exactly as it would
//! open a USB serial adapter. The slave is also kept open here for the simulator's whole life: on Linux a
//! master whose slave has no open file descriptor reads as EIO, so without it the simulator could not run
//! before a host connects or after one disconnects. Bytes written while no host reads pile up in the tty
//! buffer until writes would block; the simulator then drops stream frames (counted in STATUS) rather than
//! queue without bound, like a device whose link cannot keep up.
//!
//! Time: device time = wall time since start × `speed`. Every [`TICK`] of wall time the simulator produces
//! every frame due up to the new device time, so at speed 100 a 10 ms tick carries one second of samples
//! in a burst. Host commands are answered as soon as they arrive, at the device time of the last tick.

use std::path::{Path, PathBuf};
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::task::JoinHandle;
use tokio_serial::{SerialPort, SerialStream};
use tokio_util::sync::CancellationToken;

use super::device::{DeviceStatus, Simulator};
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
}

/// A simulator running in a tokio task.
#[derive(Debug)]
pub struct SimHandle {
    device_path: PathBuf,
    task: JoinHandle<Result<SimSummary, SimError>>,
}

impl SimHandle {
    /// The serial device path a host opens (the pty slave).
    pub fn device_path(&self) -> &Path {
        &self.device_path
    }

    /// Waits for the simulator to stop (after its shutdown token was cancelled, or on an I/O error).
    pub async fn join(self) -> Result<SimSummary, SimError> {
        self.task.await.map_err(|e| SimError::Task(e.to_string()))?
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
    let device_path = pair.host_path.clone();
    let task = tokio::spawn(run_loop(sim, pair, config.speed, shutdown));
    Ok(SimHandle { device_path, task })
}

async fn run_loop(
    mut sim: Simulator,
    pair: PtyPair,
    speed: f64,
    shutdown: CancellationToken,
) -> Result<SimSummary, SimError> {
    let PtyPair {
        device,
        keepalive: _keepalive,
        ..
    } = pair;
    let (mut rx, mut tx) = tokio::io::split(device);
    let start = tokio::time::Instant::now();
    let mut ticker = tokio::time::interval(TICK);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut pending: Vec<u8> = Vec::new();
    let mut bytes_sent = 0u64;
    let mut buf = vec![0u8; 4096];
    let result = loop {
        tokio::select! {
            biased;
            () = shutdown.cancelled() => break Ok(()),
            r = rx.read(&mut buf) => match r {
                Ok(0) => {
                    // A pty master does not normally report end of file; wait a tick instead of spinning.
                    ticker.tick().await;
                }
                Ok(n) => pending.extend(sim.handle_bytes(buf.get(..n).unwrap_or_default())),
                Err(e) if is_transient(&e) => {}
                Err(e) => break Err(SimError::Io(e)),
            },
            r = tx.write(&pending), if !pending.is_empty() => match r {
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
            }
        }
    };
    // Best effort: hand over what is queued (the host may be gone), then flush the truth file.
    if !pending.is_empty() {
        let _ = tokio::time::timeout(Duration::from_millis(200), tx.write_all(&pending)).await;
    }
    let truth = sim.flush_truth();
    result?;
    truth.map_err(SimError::Io)?;
    Ok(SimSummary {
        status: sim.status(),
        device_time_us: sim.now_us(),
        bytes_sent,
    })
}

fn is_transient(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::Interrupted
    )
}
