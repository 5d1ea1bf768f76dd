//! `compassd calibrate`: calibrate from a recorded CSV, through the same pipeline and gates as `--calibrate`.

use std::path::PathBuf;

use compassd_config::CalibrationPolicy;

use compassd_core::calfile::FailedGate;
use compassd_core::calsetup::{write_atomic, FieldSource};
use compassd_core::offline::{
    calibrate_recording_observed, quality_json, summary, OfflineError, ReadProgress,
};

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
    /// Write even when a gate fails (the file records which).
    pub force: bool,
    /// The stop rule and gates.
    pub calibration: CalibrationPolicy,
}

/// Calibrates a recording, writes the calibration file and prints the summary (or the JSON report). A
/// calibration that fails a quality gate is printed, not written, and the command fails, unless `force`.
pub(crate) fn calibrate_file(a: &CalibrateOptions) -> anyhow::Result<()> {
    let mut shown = TerminalProgress::default();
    let outcome = calibrate_recording_observed(&a.input, &a.field, &a.calibration, &mut |p| {
        shown.update(p);
    });
    shown.done();
    let mut outcome = outcome?;
    outcome.file.quality.failed_gates = outcome
        .failed_gates
        .iter()
        .map(FailedGate::from_gate)
        .collect();
    // The file first: a reader that closes standard output early (`| head -1`) must not cost the calibration.
    let refused = !outcome.failed_gates.is_empty() && !a.force;
    if !refused {
        let text = outcome.file.to_toml()?;
        write_atomic(&a.output, text.as_bytes())?;
    }
    if a.json {
        let json = quality_json(&outcome.file, a.calibration.operating_range_c)?;
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        print!("{}", summary(&outcome, a.calibration.operating_range_c));
    }
    if refused {
        return Err(OfflineError::GatesFailed {
            gates: outcome.failed_gates,
            output: a.output.clone(),
        }
        .into());
    }
    if !outcome.failed_gates.is_empty() {
        eprintln!(
            "warning: --force: calibration {} written to {} although it failed {} quality gate(s); the file \
             records them and `compassd apply` will warn",
            outcome.file.id,
            a.output.display(),
            outcome.failed_gates.len()
        );
    } else if !a.json {
        println!(
            "calibration {} written to {}",
            outcome.file.id,
            a.output.display()
        );
    }
    Ok(())
}

/// The reading's progress on a terminal, for large inputs (over 4 MiB): one line, the percentage and the
/// poses found.
#[derive(Debug, Default)]
struct TerminalProgress {
    shown_pct: u64,
    shown: bool,
}

impl TerminalProgress {
    fn update(&mut self, p: ReadProgress) {
        use std::io::IsTerminal;
        if p.total_bytes <= 4 << 20 || !std::io::stderr().is_terminal() {
            return;
        }
        let pct = p.bytes * 100 / p.total_bytes;
        if pct > self.shown_pct {
            self.shown_pct = pct;
            self.shown = true;
            eprint!("\rreading: {pct:3}% ({} poses)", p.poses);
        }
    }

    fn done(&self) {
        if self.shown {
            eprintln!();
        }
    }
}
