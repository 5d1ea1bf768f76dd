//! `compassd score`: the heading error of an `apply` output against a truth CSV.
//!
//! With a truth that has `moving` (a drive or a seaway: `synth --script drive|seaway`, `simulate --truth`) and
//! an output that has `heading_sigma_deg`, it also prints the error on the moving samples (RMS, p95, max) and
//! the fraction of moving samples whose error is within 2σ; the still samples' line is printed once.

use std::path::{Path, PathBuf};

use anyhow::Context;
use compassd_model::score::{score_moving, HeadingOutput, HeadingTruth};

use compassd_core::offline::score;

/// Options of `compassd score`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct ScoreOptions {
    /// Output of `compassd apply`.
    pub heading: PathBuf,
    /// Truth CSV with `t,heading_deg,...,still`.
    pub truth: PathBuf,
}

/// A heading or truth file that `score` cannot use: bad input (exit 65), naming the file, the line, the column
/// and what was found.
#[derive(Debug, thiserror::Error)]
#[error(
    "{file}: line {line}, column `{column}`: `{}` is not a number; correct or remove the line",
    .value.escape_debug()
)]
pub(crate) struct ScoreInputError {
    /// The file.
    file: String,
    /// Its line (the header is line 1).
    line: usize,
    /// The column.
    column: &'static str,
    /// The text found.
    value: String,
}

/// A `--heading` file that is not `apply`'s output: bad input (exit 65), with the command that makes one.
#[derive(Debug, thiserror::Error)]
pub(crate) enum ScoreHeadingError {
    /// A raw recording (`compassd record`'s or `synth`'s) where apply's output belongs.
    #[error(
        "{heading}: a raw recording (its header has the sensor's counts and no heading_deg column), but \
         --heading wants `compassd apply`'s output of it: run `compassd apply --calibration CALIBRATION.toml \
         --input {heading} --output applied.csv`, then `compassd score --heading applied.csv --truth {truth}`"
    )]
    RawRecording {
        /// The file given as `--heading`.
        heading: String,
        /// The truth given.
        truth: String,
    },
}

/// Refuses a raw recording given as `--heading` (it was "no `heading_deg` column" and nothing more).
fn check_is_applied(heading: &Path, truth: &Path) -> anyhow::Result<()> {
    let (_, header) = csv_with_header(heading)?;
    let has = |n: &str| header.iter().any(|c| c == n);
    let raw = !has("heading_deg")
        && has("ax")
        && (has("mx_set") || (has("mx") && !has("field_ut") && !has("field_rel")));
    if raw {
        return Err(ScoreHeadingError::RawRecording {
            heading: heading.display().to_string(),
            truth: truth.display().to_string(),
        }
        .into());
    }
    Ok(())
}

/// Prints the RMS, maximum and mean heading error on the still rows; with `moving` and `heading_sigma_deg`,
/// the moving and still statistics and the 2σ coverage too; and how many rows with a heading had no truth row
/// at their time (they are not scored: a score of a part of the file must say so).
pub(crate) fn score_heading(a: &ScoreOptions) -> anyhow::Result<()> {
    check_is_applied(&a.heading, &a.truth)?;
    compassd_core::offline::check_same_recording(&a.heading, &a.truth)?;
    let moving = moving_columns(&a.heading, &a.truth)?;
    // The still rows are the truth's `still` ones, scored once (the moving score printed them a second time,
    // without the mean); with a `moving` column the moving ones follow.
    match (score(&a.heading, &a.truth), moving.is_some()) {
        (Ok(s), _) => println!(
            "heading error on {} still samples: RMS {:.3}°, p95 {:.3}°, max {:.3}°, mean {:+.3}°",
            s.rows, s.rms_deg, s.p95_deg, s.max_deg, s.mean_deg
        ),
        (Err(e), false) => return Err(e.into()),
        // A drive may have no still sample with a heading; the moving score follows.
        (Err(_), true) => println!(
            "heading error on still samples: none (the truth has no still row with a heading)"
        ),
    }
    if let Some((outputs, truth)) = moving {
        let s = score_moving(&outputs, &truth)
            .with_context(|| format!("{} against {}", a.heading.display(), a.truth.display()))?;
        match s.moving {
            Some(e) => println!(
                "heading error on {} moving samples: RMS {:.3}°, p95 {:.3}°, max {:.3}°",
                e.samples, e.rms_deg, e.p95_deg, e.max_deg
            ),
            None => println!("heading error on 0 moving samples"),
        }
        if let Some(f) = s.moving_within_2sigma {
            println!("moving samples with |error| ≤ 2σ: {:.1} %", 100.0 * f);
        }
    }
    if let Some((n, f)) = still_within_2sigma(&a.heading, &a.truth)? {
        println!(
            "still samples with |error| ≤ 2σ: {:.1} % (of {n})",
            100.0 * f
        );
    }
    let u = unmatched(&a.heading, &a.truth)?;
    if u.unmatched > 0 {
        println!(
            "not scored: {} of {} rows of {} with a heading have no truth row at their t (within 1 ms; \
             the truth spans {:.3} … {:.3} s): another recording's truth, a clock step, or rows the truth lacks",
            u.unmatched,
            u.with_heading,
            a.heading.display(),
            u.truth_span_s.0,
            u.truth_span_s.1
        );
    }
    Ok(())
}

/// The rows of an `apply` output that have a heading, how many of them have no truth row at their time
/// (within 1 ms, as the scores pair them), and the span of the truth's times.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Unmatched {
    with_heading: usize,
    unmatched: usize,
    truth_span_s: (f64, f64),
}

/// A CSV file (cells trimmed) and its header, each failure naming the file.
fn csv_with_header(p: &Path) -> anyhow::Result<(csv::Reader<std::fs::File>, csv::StringRecord)> {
    let f = std::fs::File::open(p).with_context(|| format!("{}: cannot open", p.display()))?;
    let mut r = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(f);
    let header = r
        .headers()
        .with_context(|| format!("{}: cannot read the header", p.display()))?
        .clone();
    Ok((r, header))
}

fn unmatched(heading: &Path, truth: &Path) -> anyhow::Result<Unmatched> {
    let times = |p: &Path, with_heading: bool| -> anyhow::Result<Vec<f64>> {
        let (mut r, header) = csv_with_header(p)?;
        let col = |n: &str| header.iter().position(|c| c == n);
        let (Some(t), h) = (col("t"), col("heading_deg")) else {
            return Ok(Vec::new());
        };
        let mut out = Vec::new();
        for (line, rec) in r.records().enumerate() {
            let rec = rec.with_context(|| format!("{}: line {}", p.display(), line + 2))?;
            let number = |i: usize| rec.get(i).and_then(|x| x.parse::<f64>().ok());
            let has_heading = h.and_then(number).is_some_and(f64::is_finite);
            if let Some(t) = number(t).filter(|t| t.is_finite() && (has_heading || !with_heading)) {
                out.push(t);
            }
        }
        Ok(out)
    };
    let (out, mut truth) = (times(heading, true)?, times(truth, false)?);
    truth.sort_by(f64::total_cmp);
    let unmatched = out
        .iter()
        .filter(|&&t| {
            let i = truth.partition_point(|&x| x < t - 1e-3);
            truth.get(i).is_none_or(|&x| (x - t).abs() > 1e-3)
        })
        .count();
    Ok(Unmatched {
        with_heading: out.len(),
        unmatched,
        truth_span_s: (
            truth.first().copied().unwrap_or(f64::NAN),
            truth.last().copied().unwrap_or(f64::NAN),
        ),
    })
}

/// The share of the still rows whose error is within twice the row's own `heading_sigma_deg`, and how many
/// were scored: the 1σ a user reads on a row held against that row's error (a turntable or a hand-held
/// recording has no `moving` column, and its rows' σ was never checked). `None` without a σ column or a
/// still row.
fn still_within_2sigma(heading: &Path, truth: &Path) -> anyhow::Result<Option<(usize, f64)>> {
    let read = |p: &Path, names: [&str; 3]| -> anyhow::Result<Option<Vec<[f64; 3]>>> {
        let (mut r, header) = csv_with_header(p)?;
        let Some(cols) = names
            .iter()
            .map(|n| header.iter().position(|c| c == *n))
            .collect::<Option<Vec<usize>>>()
        else {
            return Ok(None);
        };
        let mut rows = Vec::new();
        for (line, rec) in r.records().enumerate() {
            let rec = rec.with_context(|| format!("{}: line {}", p.display(), line + 2))?;
            // An empty or unreadable cell is no value: that row is not scored (the still score above said
            // what was wrong with the file, if anything).
            let v = |i: usize| {
                rec.get(cols[i])
                    .and_then(|x| x.parse::<f64>().ok())
                    .unwrap_or(f64::NAN)
            };
            rows.push([v(0), v(1), v(2)]);
        }
        Ok(Some(rows))
    };
    let (Some(out), Some(truth)) = (
        read(heading, ["t", "heading_deg", "heading_sigma_deg"])?,
        read(truth, ["t", "heading_deg", "still"])?,
    ) else {
        return Ok(None);
    };
    let (mut n, mut within, mut j) = (0usize, 0usize, 0usize);
    for [t, h, sigma] in out.into_iter().filter(|r| r[1].is_finite()) {
        while j < truth.len() && truth[j][0] < t - 1e-3 {
            j += 1;
        }
        let Some(&[_, true_deg, still]) = truth.get(j).filter(|r| (r[0] - t).abs() <= 1e-3) else {
            continue;
        };
        if still != 1.0 {
            continue;
        }
        n += 1;
        let e = compassd_model::heading::heading_difference_deg(h, true_deg);
        // A NaN σ never covers the error.
        if e.abs() <= 2.0 * sigma {
            within += 1;
        }
    }
    Ok((n > 0).then(|| (n, within as f64 / n as f64)))
}

/// The heading outputs and truth rows when the output has `heading_sigma_deg` and the truth `moving`.
fn moving_columns(
    heading: &Path,
    truth: &Path,
) -> anyhow::Result<Option<(Vec<HeadingOutput>, Vec<HeadingTruth>)>> {
    let open = |p: &Path| -> anyhow::Result<csv::Reader<std::fs::File>> {
        let f = std::fs::File::open(p).with_context(|| format!("{}: cannot open", p.display()))?;
        Ok(csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .from_reader(f))
    };
    let (mut h, mut t) = (open(heading)?, open(truth)?);
    let index = |r: &mut csv::Reader<std::fs::File>, p: &Path, names: &[&str]| {
        let header = r
            .headers()
            .with_context(|| format!("{}: cannot read the header", p.display()))?
            .clone();
        anyhow::Ok(
            names
                .iter()
                .map(|n| header.iter().position(|c| c == *n))
                .collect::<Option<Vec<usize>>>(),
        )
    };
    let (Some(hc), Some(tc)) = (
        index(&mut h, heading, &["t", "heading_deg", "heading_sigma_deg"])?,
        index(&mut t, truth, &["t", "heading_deg", "moving"])?,
    ) else {
        return Ok(None);
    };
    // An empty cell is no value (NaN); anything else must be a number.
    let number = |p: &Path, r: &csv::StringRecord, line: usize, i: usize, column: &'static str| {
        let text = r.get(i).unwrap_or("");
        if text.is_empty() {
            return Ok(f64::NAN);
        }
        text.parse::<f64>().map_err(|_| ScoreInputError {
            file: p.display().to_string(),
            line,
            column,
            value: text.to_owned(),
        })
    };
    let mut outputs = Vec::new();
    for (line, r) in h.records().enumerate() {
        let r = r.with_context(|| format!("{}: line {}", heading.display(), line + 2))?;
        let n = |i: usize, c: &'static str| number(heading, &r, line + 2, hc[i], c);
        outputs.push(HeadingOutput {
            t_s: n(0, "t")?,
            heading_deg: n(1, "heading_deg")?,
            heading_sigma_deg: n(2, "heading_sigma_deg")?,
        });
    }
    let mut rows = Vec::new();
    for (line, r) in t.records().enumerate() {
        let r = r.with_context(|| format!("{}: line {}", truth.display(), line + 2))?;
        let n = |i: usize, c: &'static str| number(truth, &r, line + 2, tc[i], c);
        rows.push(HeadingTruth {
            t_s: n(0, "t")?,
            heading_deg: n(1, "heading_deg")?,
            moving: r.get(tc[2]) == Some("1"),
        });
    }
    Ok(Some((outputs, rows)))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn moving_columns_are_read_only_when_both_files_have_them() {
        let dir = tempfile::tempdir().unwrap();
        let (h, t, old) = (
            dir.path().join("h.csv"),
            dir.path().join("t.csv"),
            dir.path().join("old.csv"),
        );
        std::fs::write(
            &h,
            "t,heading_deg,heading_sigma_deg\n0.00,10,1\n0.02,,1\n0.04,14,1\n",
        )
        .unwrap();
        std::fs::write(
            &t,
            "t,heading_deg,still,moving\n0.00,10.5,1,0\n0.02,11,0,1\n0.04,11,0,1\n",
        )
        .unwrap();
        std::fs::write(&old, "t,heading_deg,still\n0.00,10.5,1\n").unwrap();
        let (outputs, truth) = moving_columns(&h, &t).unwrap().unwrap();
        assert_eq!((outputs.len(), truth.len()), (3, 3));
        assert!(outputs[1].heading_deg.is_nan() && truth[1].moving && !truth[0].moving);
        let s = score_moving(&outputs, &truth).unwrap();
        // One moving sample scored (3° off, σ 1°: outside 2σ), one still (0.5° off).
        assert_eq!(s.moving.map(|m| m.samples), Some(1));
        assert_eq!(s.moving_within_2sigma, Some(0.0));
        assert!(moving_columns(&h, &old).unwrap().is_none());
        std::fs::write(&h, "t,heading_deg,heading_sigma_deg\n0.00,x,1\n").unwrap();
        let e = format!("{:#}", moving_columns(&h, &t).unwrap_err());
        assert!(
            e.contains("line 2, column `heading_deg`: `x` is not a number"),
            "{e}"
        );
    }

    /// The still rows' σ is checked too, with or without a `moving` column: a turntable row whose 1σ is the
    /// calibration's 0.044° while its error is the sample's noise (0.3°) was never shown as such.
    #[test]
    fn the_still_rows_sigma_is_held_against_their_error() {
        let dir = tempfile::tempdir().unwrap();
        let (h, t) = (dir.path().join("h.csv"), dir.path().join("t.csv"));
        std::fs::write(
            &h,
            "t,heading_deg,heading_sigma_deg\n0.00,10.1,0.1\n0.04,10.5,0.1\n0.08,,0.1\n0.12,359.9,0.1\n0.16,20,0.1\n",
        )
        .unwrap();
        // A turntable truth: no `moving`; the last row moves.
        std::fs::write(
            &t,
            "t,heading_deg,roll_deg,pitch_deg,still,disturbed\n0.00,10,0,0,1,0\n0.04,10,0,0,1,0\n0.08,10,0,0,1,0\n0.12,0.05,0,0,1,0\n0.16,25,0,0,0,0\n",
        )
        .unwrap();
        // Scored: 0.1° (within 0.2°), 0.5° (not), 0.15° across north (within); the empty heading and the
        // moving row are not.
        let (n, f) = still_within_2sigma(&h, &t).unwrap().unwrap();
        assert_eq!(n, 3);
        assert!((f - 2.0 / 3.0).abs() < 1e-12, "{f}");
        std::fs::write(&h, "t,heading_deg\n0.00,10.1\n").unwrap();
        assert!(still_within_2sigma(&h, &t).unwrap().is_none());
    }
}
