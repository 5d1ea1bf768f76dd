//! The commands, one file each. Every command takes typed, validated options (built from the command line by
//! [`crate::cli`], the only module that knows clap), runs the library functions and reports to the user.
//!
//! This module holds what the device-facing commands share: the runtime, the shutdown signals, the
//! configuration with the device flags applied, and the connection to the module.

pub(crate) mod apply;
pub(crate) mod calibrate;
pub(crate) mod calibrate_device;
pub(crate) mod calibrate_vehicle;
pub(crate) mod config;
pub(crate) mod devices;
pub(crate) mod record;
pub(crate) mod report;
pub(crate) mod run;
pub(crate) mod score;
pub(crate) mod simulate;
pub(crate) mod status;
pub(crate) mod swing;
pub(crate) mod synth;
pub(crate) mod write;

use std::path::PathBuf;

use anyhow::Context;
use compassd_config::{Config, HidId, Settings};
use compassd_host::link::{DeviceLink, EventReceiver};
use compassd_host::transport::{self, TransportSpec};
use tokio_util::sync::CancellationToken;

/// Where the module is, from the command line (overriding the configuration file).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub(crate) struct DeviceOptions {
    /// Serial device (or symlink, or pty), absolute.
    pub port: Option<PathBuf>,
    /// USB HID module.
    pub hid: Option<HidId>,
    /// Configuration file; the default path when it exists, else the defaults.
    pub config: Option<PathBuf>,
}

/// Runs a future on a fresh multi-threaded runtime.
pub(crate) fn block_on<F: std::future::Future<Output = anyhow::Result<()>>>(
    f: F,
) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?
        .block_on(f)
}

/// Starts the built-in simulator of `scenario` on a pty at `speed` × real time, its truth (and, when given, its
/// flash) in `output_dir`; it runs until `shutdown`. Returns the serial transport to open and the handle.
async fn start_simulator(
    scenario: compassd_sim::Scenario,
    speed: f64,
    output_dir: &std::path::Path,
    flash: bool,
    shutdown: CancellationToken,
) -> anyhow::Result<(TransportSpec, compassd_sim::SimHandle)> {
    std::fs::create_dir_all(output_dir)
        .with_context(|| format!("{}: cannot create", output_dir.display()))?;
    let truth = output_dir.join("simulator-truth.csv");
    let mut sim = compassd_sim::SimConfig::new(scenario, 1);
    sim.speed = speed;
    sim.flash_path = flash.then(|| output_dir.join("simulator-flash.bin"));
    sim.truth_path = Some(truth.clone());
    let handle = compassd_sim::run_on_pty(sim, shutdown).await?;
    eprintln!(
        "simulator on {} at {speed}x real time (truth in {})",
        handle.device_path().display(),
        truth.display()
    );
    let path = handle.device_path().to_path_buf();
    Ok((
        TransportSpec::Serial {
            path,
            baud: 115_200,
        },
        handle,
    ))
}

/// A token cancelled by SIGINT or SIGTERM; a second signal exits (see [`crate::signals`]).
fn shutdown_on_signals() -> CancellationToken {
    crate::signals::shutdown_on_signals(None)
}

/// The `[calibration]` settings of `path`, or of the default configuration file when it exists, or the
/// defaults.
pub(crate) fn calibration_policy(
    path: Option<&std::path::Path>,
) -> anyhow::Result<compassd_config::CalibrationPolicy> {
    let default = PathBuf::from(compassd_config::DEFAULT_CONFIG_PATH);
    let path = path
        .map(std::path::Path::to_path_buf)
        .or_else(|| default.exists().then_some(default));
    Ok(match path {
        Some(p) => compassd_config::CalibrationPolicy::new(&compassd_config::load(&p)?.calibration),
        None => compassd_config::CalibrationPolicy::default(),
    })
}

/// The settings of a device-facing command: the config file (given, or the default path when it exists, or
/// the defaults) with the device flags applied, checked, typed.
pub(crate) fn load_settings(device: &DeviceOptions) -> anyhow::Result<Settings> {
    let (config, _) = load_config(device)?;
    Ok(Settings::new(&config)?)
}

/// The config file (given, or the default path when it exists, or the defaults) with the device flags
/// applied and checked, and its path: what the service reloads from.
pub(crate) fn load_config(device: &DeviceOptions) -> anyhow::Result<(Config, Option<PathBuf>)> {
    let path = device.config.clone().or_else(|| {
        let p = PathBuf::from(compassd_config::DEFAULT_CONFIG_PATH);
        p.exists().then_some(p)
    });
    let mut config = match &path {
        Some(p) => compassd_config::load(p)?,
        None => Config::default(),
    };
    if let Some(port) = &device.port {
        config.device.port = Some(port.clone());
        config.device.hid = None;
    }
    if let Some(id) = device.hid {
        config.device.hid = Some(id);
        config.device.port = None;
    }
    config.validate()?;
    check_mount(&config, path.as_deref())?;
    Ok((config, path))
}

/// `installation.mount` that names no mount: the configuration checks cannot parse a mount (that is
/// `compassd_model::mount`), so the commands that read the file do.
#[derive(Debug, thiserror::Error)]
// The reason is in the message, not a `#[source]`: the error is printed with its chain (`{:#}`), which said
// the reason twice.
#[error("{file}: installation.mount: {reason}")]
pub(crate) struct MountConfigError {
    /// The configuration file (or "the built-in defaults").
    file: String,
    /// Why it is not a mount.
    reason: compassd_model::mount::MountError,
}

/// Refuses an `installation.mount` that is not a mount (exit 78). The service took `"Yaw91"` or
/// `"upside down"` for no mount at all, silently, and `config check` said ok.
pub(crate) fn check_mount(
    config: &Config,
    path: Option<&std::path::Path>,
) -> Result<(), MountConfigError> {
    compassd_model::mount::Mount::parse(&config.installation.mount)
        .map(drop)
        .map_err(|reason| MountConfigError {
            file: path.map_or_else(
                || "the built-in defaults".to_owned(),
                |p| p.display().to_string(),
            ),
            reason,
        })
}

async fn connect(
    spec: &TransportSpec,
    settings: &Settings,
) -> anyhow::Result<(DeviceLink, EventReceiver)> {
    let io = transport::open(spec)?;
    Ok(DeviceLink::new(io, settings.device.timing.request_timeout))
}

/// A GNSS recording's error names the file: its rows' errors say only the line (`apply` and `swing` each
/// read two recordings, and `line 202: ... NaN` did not say which); an unreadable file already names itself.
fn name_gnss_file(
    e: compassd_core::gnss_csv::GnssCsvError,
    path: &std::path::Path,
) -> anyhow::Error {
    match e {
        compassd_core::gnss_csv::GnssCsvError::Io { .. } => e.into(),
        _ => anyhow::Error::new(e).context(path.display().to_string()),
    }
}

/// Creates (truncating) an output file, buffered. An output that cannot be created exits 73 (77 for a permission) as the README's classes say, not 66: a
/// missing directory in `--output no-dir/out.csv` is not a missing input.
fn create(path: &PathBuf) -> anyhow::Result<std::io::BufWriter<std::fs::File>> {
    let f = std::fs::File::create(path).map_err(|source| {
        compassd_core::calsetup::SetupError::File {
            path: path.clone(),
            action: "cannot create the file",
            source,
        }
    })?;
    Ok(std::io::BufWriter::new(f))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::exit::{CANTCREAT, CONFIG, DATAERR, NOINPUT};
    use crate::exit_code::code_for;

    /// `apply --output no-dir/out.csv` and `synth --output no-dir/raw.csv` exited 66 (an input that does not
    /// exist); an output that cannot be created is 73, and the message still names the file.
    #[test]
    fn an_output_in_a_missing_directory_exits_73() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("no-dir").join("out.csv");
        let e = create(&path).unwrap_err();
        assert_eq!(code_for(&e), CANTCREAT, "{e:#}");
        let text = format!("{e:#}");
        assert!(
            text.starts_with(&format!("{}: cannot create the file: ", path.display())),
            "{text}"
        );
    }

    /// A bad row of a GNSS recording is named by file and line (it said `line 3, column ...` alone) and exits
    /// 65; a missing recording names itself once and exits 66.
    #[test]
    fn a_bad_gnss_row_names_its_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("drive-gnss.csv");
        std::fs::write(
            &path,
            "t,speed_mps,track_deg,climb_mps\n0.0,1.0,10.0,0.0\n0.2,NaN,10.0,0.0\n",
        )
        .unwrap();
        let read = |p: &std::path::Path| {
            compassd_core::gnss_csv::read_gnss_file(p).map_err(|e| name_gnss_file(e, p))
        };
        let e = read(&path).unwrap_err();
        let text = format!("{e:#}");
        assert!(
            text.starts_with(&format!("{}: line 3", path.display())),
            "{text}"
        );
        assert_eq!(code_for(&e), DATAERR, "{text}");
        let missing = dir.path().join("none.csv");
        let e = read(&missing).unwrap_err();
        let text = format!("{e:#}");
        assert_eq!(text.matches("none.csv").count(), 1, "{text}");
        assert_eq!(code_for(&e), NOINPUT, "{text}");
    }

    /// `installation.mount = "Yaw91"` passed `config check` and the service ran it as no mount; every
    /// command that reads the file refuses it (78) naming the file and the key. Names and custom angles pass.
    #[test]
    fn a_mount_that_is_no_mount_is_a_configuration_error() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("compassd.toml");
        let device = DeviceOptions {
            port: Some("/dev/null".into()),
            hid: None,
            config: Some(file.clone()),
        };
        for good in ["None", "Yaw90", "Roll180", "roll=0,pitch=20,yaw=0"] {
            std::fs::write(&file, format!("[installation]\nmount = \"{good}\"\n")).unwrap();
            assert!(load_config(&device).is_ok(), "{good}");
        }
        for bad in ["Yaw91", "upside down", "roll=x"] {
            std::fs::write(&file, format!("[installation]\nmount = \"{bad}\"\n")).unwrap();
            let e = load_config(&device).unwrap_err();
            let text = format!("{e:#}");
            assert!(
                text.starts_with(&format!("{}: installation.mount: ", file.display())),
                "{text}"
            );
            // Said once: the reason was both the message's and its chain's.
            assert_eq!(text.matches("is not a").count(), 1, "{text}");
            assert_eq!(code_for(&e), CONFIG, "{text}");
        }
    }
}
