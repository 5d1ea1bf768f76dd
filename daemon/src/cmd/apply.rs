//! `compassd apply`: apply a calibration to a recorded CSV.

use std::path::PathBuf;

use super::{create, name_gnss_file};
use compassd_core::calsetup::load_calibration;
use compassd_core::offline::apply;

/// Options of `compassd apply`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ApplyOptions {
    /// Calibration file (TOML).
    pub calibration: PathBuf,
    /// Raw recording (CSV).
    pub input: PathBuf,
    /// Output CSV; standard output when `None`.
    pub output: Option<PathBuf>,
    /// Magnetic declination, degrees east, for true heading (the calibration's, if known, when `None`).
    pub declination_deg: Option<f64>,
    /// GNSS velocity recording (`t,speed_mps,track_deg,climb_mps`) that aids the attitude estimator.
    pub gnss: Option<PathBuf>,
    /// Who makes the heading.
    pub mode: compassd_core::offline::AttitudeMode,
    /// Where the GNSS antenna was from the module, vehicle axes, m.
    pub antenna_m: [f64; 3],
}

/// Writes the corrected vectors, heading, roll, pitch, dip and field of every row.
pub(crate) fn apply_file(a: &ApplyOptions) -> anyhow::Result<()> {
    let cal = load_calibration(&a.calibration)?;
    // The whole GNSS file is read and checked before anything is written.
    let gnss = match &a.gnss {
        Some(p) => compassd_core::gnss_csv::read_gnss_file(p).map_err(|e| name_gnss_file(e, p))?,
        None => Vec::new(),
    };
    for g in &cal.quality.failed_gates {
        eprintln!(
            "warning: {} was written with --force and fails the quality gate {}: {}",
            a.calibration.display(),
            g.gate,
            g.reason
        );
    }
    let n = match &a.output {
        Some(p) => {
            let mut f = create(p)?;
            apply(
                &cal,
                &a.input,
                &mut f,
                a.declination_deg,
                &gnss,
                a.mode,
                a.antenna_m,
            )?
        }
        None => {
            let stdout = std::io::stdout();
            let mut lock = stdout.lock();
            apply(
                &cal,
                &a.input,
                &mut lock,
                a.declination_deg,
                &gnss,
                a.mode,
                a.antenna_m,
            )?
        }
    };
    if cal.relative_field {
        eprintln!("note: {} is a relative calibration: field columns are in units of the local field, not µT", a.calibration.display());
    }
    if let Some(p) = &a.output {
        eprintln!("{n} rows written to {}", p.display());
    }
    Ok(())
}
