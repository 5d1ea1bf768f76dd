//! `compassd report`: write the HTML report of a calibration.

use compassd_report::{write_report, ReportOptions};

/// `compassd report`: the HTML report of a calibration.
pub(crate) fn write_report_command(opts: ReportOptions) -> anyhow::Result<()> {
    write_report(&opts)?;
    println!("report written to {}", opts.output.display());
    Ok(())
}
