//! `compassd write`: puts a calibration file made offline (`compassd calibrate`, `compassd swing`) in force on
//! the module, with the verified write-back every other path uses, and records it for the service.

use std::path::PathBuf;

use compassd_core::calfile::{FailedGate, ImageError};
use compassd_core::calsetup::load_calibration;
use compassd_host::transport::TransportSpec;
use compassd_host::writeback::write_image_v2;

use super::{connect, load_settings, DeviceOptions};

/// Options of `compassd write`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct WriteOptions {
    /// The module.
    pub device: DeviceOptions,
    /// The calibration file to write (TOML).
    pub calibration: PathBuf,
    /// The service's state directory (default: service.state_dir of the configuration).
    pub state_dir: Option<PathBuf>,
    /// Write a file that records failed quality gates (made with `--force`).
    pub force: bool,
}

/// Why a calibration file is not written: nothing was sent to the module.
#[derive(Debug, thiserror::Error)]
pub(crate) enum WriteFileError {
    /// The file was made with `--force` and fails quality gates.
    #[error(
        "{}: not written to the module: it was made with --force and fails its quality gates ({}); \
         calibrate again, or give --force to write it anyway",
        path.display(),
        gates.iter().map(|g| format!("{}: {}", g.gate, g.reason)).collect::<Vec<_>>().join("; ")
    )]
    GatesFailed {
        /// The file.
        path: PathBuf,
        /// The gates it records as failed.
        gates: Vec<FailedGate>,
    },
    /// The file has no device image (a relative calibration, a value out of the module's range).
    // The source says "cannot be written to the module" and why.
    #[error("{}", path.display())]
    Image {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: ImageError,
    },
}

/// Writes the calibration to the module, reads it back, and records it in the service's state directory.
pub(crate) async fn write_calibration(args: WriteOptions) -> anyhow::Result<()> {
    let mut settings = load_settings(&args.device)?;
    if let Some(dir) = &args.state_dir {
        settings.service.state_dir.clone_from(dir);
    }
    let file = load_calibration(&args.calibration)?;
    if !file.quality.failed_gates.is_empty() && !args.force {
        return Err(WriteFileError::GatesFailed {
            path: args.calibration.clone(),
            gates: file.quality.failed_gates.clone(),
        }
        .into());
    }
    // The image before the port is opened: a file the module cannot take is refused without touching it.
    let image = file
        .device_image_v2()
        .map_err(|source| WriteFileError::Image {
            path: args.calibration.clone(),
            source,
        })?;
    let spec = TransportSpec::from(settings.device.transport.clone());
    let (mut link, _events) = connect(&spec, &settings).await?;
    // The check every opener makes (docs/protocol.md 4.4); it also tells the module's schema, so a schema-2
    // module gets the temperature coefficients.
    let info = link.device_info_compatible().await?;
    let written = write_image_v2(&mut link, &image).await;
    let schema = link.module_schema();
    link.close().await;
    let w = written.map_err(|e| e.on_module(&spec))?;
    println!(
        "calibration {} from {} written to the module {} (serial {})",
        file.id,
        args.calibration.display(),
        info.model_str().unwrap_or("?"),
        info.serial
    );
    println!(
        "the new calibration is in force (verified): {} parameters read back, committed CRC-32C {:08x}, calibration id {:08x}",
        w.parameters, w.stored_crc, w.calibration_id
    );
    // As after `--calibrate`: verified regardless, but a link that replays or delays frames is worth knowing
    // about before the next write.
    if let Some(warning) = w.link_warning() {
        eprintln!("warning: {warning}");
    }
    if file.temperature_model().is_some()
        && schema != Some(compassd_protocol::PARAM_SCHEMA_VERSION_V2)
    {
        println!(
            "note: this module (parameter schema 1) holds the calibration at its reference temperature only; \
             `compassd run` applies the temperature model from the state directory"
        );
    }
    super::calibrate_device::record_for_the_service(
        &settings.service.state_dir,
        &file,
        &args.calibration,
    );
    Ok(())
}
