//! `compassd calibrate`: calibrate from a recorded CSV.

use std::path::PathBuf;

use crate::calsetup::{write_atomic, FieldSource};
use crate::offline::{calibrate_recording, summary};

/// Options of `compassd calibrate`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct CalibrateOptions {
    /// Raw recording (CSV).
    pub input: PathBuf,
    /// The local field.
    pub field: FieldSource,
    /// Where to write the calibration file (TOML).
    pub output: PathBuf,
    /// Print the full quality report as JSON on standard output instead of the summary.
    pub json: bool,
}

/// Calibrates a recording, writes the calibration file and prints the summary (or the JSON report).
pub(crate) fn calibrate_file(a: &CalibrateOptions) -> anyhow::Result<()> {
    let outcome = calibrate_recording(&a.input, &a.field)?;
    let text = outcome.file.to_toml()?;
    write_atomic(&a.output, text.as_bytes())?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&outcome.file)?);
    } else {
        print!("{}", summary(&outcome));
        println!(
            "calibration {} written to {}",
            outcome.file.id,
            a.output.display()
        );
    }
    Ok(())
}
