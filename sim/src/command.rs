//! `compassd simulate`: the simulator as a command.

use std::io::Write;
use std::path::{Path, PathBuf};

use tokio_util::sync::CancellationToken;

use super::pty::{run_on_pty, SimHandle, SimSummary};
use super::scenario::Scenario;
use super::{SimConfig, SimError};

/// Options of `compassd simulate` (the CLI maps its flags onto this; no clap here on purpose).
#[derive(Debug, Clone, PartialEq)]
pub struct SimulateOptions {
    /// Scenario TOML file; the built-in default scenario when `None`.
    pub scenario: Option<PathBuf>,
    /// Stream seed; the scenario's `seed`, else 1, when `None`.
    pub seed: Option<u64>,
    /// Symlink to create to the device path (replacing a stale symlink; removed on shutdown).
    pub device_symlink: Option<PathBuf>,
    /// Device time runs this many times faster than wall time (1 ..= 10000).
    pub speed: f64,
    /// Truth CSV to write.
    pub truth: Option<PathBuf>,
    /// Flash file keeping committed parameters across runs; RAM only when `None`.
    pub flash: Option<PathBuf>,
}

impl Default for SimulateOptions {
    fn default() -> Self {
        Self {
            scenario: None,
            seed: None,
            device_symlink: None,
            speed: 1.0,
            truth: None,
            flash: None,
        }
    }
}

/// Runs the simulator until `shutdown` is cancelled. The first line of stdout is the serial device path a
/// host opens (flushed at once, so a script can read it); `--link` makes a stable name for it, which
/// follows the device across simulated unplugs (removed while unplugged, re-pointed at the new pty at the
/// replug, whose path is printed as a new line).
pub async fn simulate_command(
    args: SimulateOptions,
    shutdown: CancellationToken,
) -> Result<(), SimError> {
    let scenario = match &args.scenario {
        Some(p) => Scenario::load(p)?,
        None => Scenario::default(),
    };
    let seed = args.seed.or(scenario.seed).unwrap_or(1);
    let config = SimConfig {
        scenario,
        seed,
        speed: args.speed,
        flash_path: args.flash.clone(),
        truth_path: args.truth.clone(),
    };
    let handle = run_on_pty(config, shutdown.clone()).await?;
    let device = handle.device_path().to_path_buf();
    let symlinked = match &args.device_symlink {
        Some(device_symlink) => match make_device_symlink(device_symlink, &device) {
            Ok(()) => Some(device_symlink.clone()),
            Err(e) => {
                shutdown.cancel();
                let _ = handle.join().await;
                return Err(e);
            }
        },
        None => None,
    };
    {
        let mut out = std::io::stdout().lock();
        let printed = writeln!(out, "{}", device.display()).and_then(|()| out.flush());
        if let Err(e) = printed {
            // Without the path nobody can connect; still run (the symlink may be enough) but say so.
            tracing::warn!("cannot print the device path: {e}");
        }
    }
    tracing::info!(
        device = %device.display(),
        seed,
        speed = args.speed,
        "simulator running; stop with Ctrl-C"
    );
    let result = match &symlinked {
        Some(device_symlink) => follow_device_symlink(handle, device_symlink).await,
        None => handle.join().await,
    };
    result.map(|_| ())
}

/// Runs until the simulator stops, keeping `link` on the current pty: removed while unplugged (as udev
/// removes a by-id link), re-pointed at the new pty at a replug, removed at the end.
async fn follow_device_symlink(
    handle: SimHandle,
    device_symlink: &Path,
) -> Result<SimSummary, SimError> {
    let mut states = handle.subscribe_plug();
    let mut current = handle.device_path();
    let join = handle.join();
    tokio::pin!(join);
    loop {
        tokio::select! {
            result = &mut join => {
                remove_device_symlink(device_symlink, &current);
                return result;
            }
            changed = states.changed() => {
                if changed.is_err() {
                    // The simulator is stopping; the join arm finishes.
                    let result = (&mut join).await;
                    remove_device_symlink(device_symlink, &current);
                    return result;
                }
                let state = states.borrow_and_update().clone();
                if !state.connected {
                    remove_device_symlink(device_symlink, &current);
                } else if state.path != current || std::fs::symlink_metadata(device_symlink).is_err() {
                    current = state.path.clone();
                    if let Err(e) = repoint_device_symlink(device_symlink, &current) {
                        tracing::warn!("cannot re-point the link {}: {e}", device_symlink.display());
                    }
                    println!("{}", current.display());
                }
            }
        }
    }
}

/// Points `link` at `target` atomically (a new symlink renamed over the old name).
fn repoint_device_symlink(device_symlink: &Path, target: &Path) -> std::io::Result<()> {
    let name = device_symlink
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "link".into());
    let tmp = device_symlink.with_file_name(format!(".{name}.new"));
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp)?;
    std::fs::rename(&tmp, device_symlink)
}

/// Creates `link` → `target`, replacing an existing symlink but never a regular file or directory.
fn make_device_symlink(device_symlink: &Path, target: &Path) -> Result<(), SimError> {
    match std::fs::symlink_metadata(device_symlink) {
        Ok(m) if m.file_type().is_symlink() => {
            std::fs::remove_file(device_symlink).map_err(|source| SimError::Symlink {
                path: device_symlink.to_path_buf(),
                source,
            })?;
        }
        Ok(_) => return Err(SimError::SymlinkOccupied(device_symlink.to_path_buf())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(source) => {
            return Err(SimError::Symlink {
                path: device_symlink.to_path_buf(),
                source,
            })
        }
    }
    std::os::unix::fs::symlink(target, device_symlink).map_err(|source| SimError::Symlink {
        path: device_symlink.to_path_buf(),
        source,
    })
}

/// Removes `link` if it still points at `target` (another simulator may have taken the name over).
fn remove_device_symlink(device_symlink: &Path, target: &Path) {
    if std::fs::read_link(device_symlink).is_ok_and(|t| t == target) {
        if let Err(e) = std::fs::remove_file(device_symlink) {
            tracing::warn!("cannot remove the link {}: {e}", device_symlink.display());
        }
    }
}
