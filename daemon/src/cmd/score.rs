//! `compassd score`: the heading error of an `apply` output against a truth CSV.

use std::path::PathBuf;

use crate::offline::score;

/// Options of `compassd score`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct ScoreOptions {
    /// Output of `compassd apply`.
    pub heading: PathBuf,
    /// Truth CSV with `t,heading_deg,...,still`.
    pub truth: PathBuf,
}

/// Prints the RMS, maximum and mean heading error on the still rows.
pub(crate) fn score_heading(a: &ScoreOptions) -> anyhow::Result<()> {
    let s = score(&a.heading, &a.truth)?;
    println!(
        "heading error on {} still samples: RMS {:.3}°, max {:.3}°, mean {:+.3}°",
        s.rows, s.rms_deg, s.max_deg, s.mean_deg
    );
    Ok(())
}
