//! The GNSS velocity recording: `t,speed_mps,track_deg,climb_mps`, one fix a row, `t` the fix's validity time
//! on the raw CSV's clock (seconds), `track_deg` empty when the receiver gives none (slow or stopped),
//! `climb_mps` empty when unknown. Read by `compassd apply --gnss` and `compassd swing --gnss`, written by
//! `compassd synth` and `compassd record` with a gpsd source.
//!
//! The whole file is read and checked before anything is used, so a bad file is refused with the line named
//! and nothing is half-written.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use compassd_model::gnss::GnssFix;
use thiserror::Error;

/// The header of the GNSS recording.
pub const GNSS_HEADER: [&str; 4] = ["t", "speed_mps", "track_deg", "climb_mps"];

/// What is wrong with a GNSS recording.
#[derive(Debug, Error)]
pub enum GnssCsvError {
    /// The file could not be opened or read.
    #[error(
        "cannot read the GNSS recording{}",
        .path.as_ref().map_or_else(String::new, |p| format!(" {}", p.display()))
    )]
    Io {
        /// The file (`None` for [`read_gnss`] on a stream).
        path: Option<PathBuf>,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The header is not the GNSS format.
    #[error("line 1: the header `{found}` is not a GNSS recording; expected `{}`", GNSS_HEADER.join(","))]
    Header {
        /// The header found.
        found: String,
    },
    /// A row has the wrong number of fields.
    #[error("line {line}: {found} field(s), the header has 4 (t,speed_mps,track_deg,climb_mps)")]
    FieldCount {
        /// Line.
        line: u64,
        /// Fields found.
        found: usize,
    },
    /// A value is not a number (or a required one is empty).
    #[error(
        "line {line}, column `{column}`: `{}` is not a finite number; correct or remove the line",
        .value.escape_debug()
    )]
    NotANumber {
        /// Line.
        line: u64,
        /// Column.
        column: &'static str,
        /// The text found.
        value: String,
    },
    /// A fix that no receiver on a vehicle reports.
    #[error("line {line}: {why} (`{row}`); correct or remove the line")]
    Implausible {
        /// Line.
        line: u64,
        /// What is wrong.
        why: &'static str,
        /// The row as read.
        row: String,
    },
    /// Time does not increase.
    #[error("line {line}: t = {t_s} s does not come after the previous fix's {previous_s} s; fixes must be in time order: \
             a repeated or swapped line, or a clock that stepped back (sort the file by t, or remove the line)")]
    TimeOrder {
        /// Line.
        line: u64,
        /// This fix's time.
        t_s: f64,
        /// The previous fix's time.
        previous_s: f64,
    },
    /// The last line was cut (no line end after a partial row).
    #[error("line {line}: the file ends inside a row (no line end after `{text}`); the recording was cut")]
    Truncated {
        /// Line.
        line: u64,
        /// The cut text.
        text: String,
    },
    /// No fix at all.
    #[error("the GNSS recording has no fixes")]
    Empty,
}

/// Reads a whole GNSS recording from a file.
pub fn read_gnss_file(path: &Path) -> Result<Vec<GnssFix>, GnssCsvError> {
    let f = std::fs::File::open(path).map_err(|source| GnssCsvError::Io {
        path: Some(path.to_owned()),
        source,
    })?;
    read_gnss(f).map_err(|e| match e {
        GnssCsvError::Io { source, .. } => GnssCsvError::Io {
            path: Some(path.to_owned()),
            source,
        },
        other => other,
    })
}

/// Reads a whole GNSS recording, checking every row: four fields, finite numbers, a plausible fix, times
/// strictly increasing, the last row ended by a line end.
pub fn read_gnss<R: Read>(mut input: R) -> Result<Vec<GnssFix>, GnssCsvError> {
    let mut text = String::new();
    input
        .read_to_string(&mut text)
        .map_err(|source| GnssCsvError::Io { path: None, source })?;
    let mut lines = text.split_inclusive('\n');
    let header = lines.next().unwrap_or("");
    let header_text = header.trim_end_matches(['\r', '\n']);
    let names: Vec<&str> = header_text.split(',').map(str::trim).collect();
    if names != GNSS_HEADER {
        return Err(GnssCsvError::Header {
            found: header_text.to_string(),
        });
    }
    let mut fixes = Vec::new();
    let mut previous: Option<f64> = None;
    for (i, raw) in lines.enumerate() {
        let line = i as u64 + 2;
        if !raw.ends_with('\n') && !raw.trim().is_empty() {
            return Err(GnssCsvError::Truncated {
                line,
                text: raw.to_string(),
            });
        }
        let row = raw.trim_end_matches(['\r', '\n']);
        if row.trim().is_empty() {
            continue;
        }
        let fields: Vec<&str> = row.split(',').map(str::trim).collect();
        if fields.len() != 4 {
            return Err(GnssCsvError::FieldCount {
                line,
                found: fields.len(),
            });
        }
        let number = |k: usize| -> Result<f64, GnssCsvError> {
            fields[k]
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| GnssCsvError::NotANumber {
                    line,
                    column: GNSS_HEADER[k],
                    value: fields[k].to_string(),
                })
        };
        let optional = |k: usize| -> Result<Option<f64>, GnssCsvError> {
            if fields[k].is_empty() {
                Ok(None)
            } else {
                number(k).map(Some)
            }
        };
        let fix = GnssFix {
            t_s: number(0)?,
            speed_mps: number(1)?,
            track_deg: optional(2)?,
            climb_mps: optional(3)?,
        };
        if let Some(why) = fix.implausible() {
            return Err(GnssCsvError::Implausible {
                line,
                why,
                row: row.to_owned(),
            });
        }
        if let Some(p) = previous {
            if fix.t_s.partial_cmp(&p) != Some(std::cmp::Ordering::Greater) {
                return Err(GnssCsvError::TimeOrder {
                    line,
                    t_s: fix.t_s,
                    previous_s: p,
                });
            }
        }
        previous = Some(fix.t_s);
        fixes.push(fix);
    }
    if fixes.is_empty() {
        return Err(GnssCsvError::Empty);
    }
    Ok(fixes)
}

/// Writes the GNSS recording's header.
pub fn write_gnss_header<W: Write>(out: &mut W) -> std::io::Result<()> {
    writeln!(out, "{}", GNSS_HEADER.join(","))
}

/// Writes one fix: time to 1 µs (as the raw recording's: a replay must see the fix times the service saw;
/// at 1 ms the rounding alone moved the road twin's replay by 0.02° RMS, 0.18° at worst), speed and climb to
/// 1 mm/s, track to 0.01° (empty when `None`).
pub fn write_gnss_fix<W: Write>(out: &mut W, fix: &GnssFix) -> std::io::Result<()> {
    let track = fix.track_deg.map(|t| format!("{t:.2}")).unwrap_or_default();
    let climb = fix.climb_mps.map(|c| format!("{c:.3}")).unwrap_or_default();
    writeln!(out, "{:.6},{:.3},{track},{climb}", fix.t_s, fix.speed_mps)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn a_written_recording_reads_back() {
        let fixes = vec![
            GnssFix {
                t_s: 0.2,
                speed_mps: 0.0,
                track_deg: None,
                climb_mps: Some(0.0),
            },
            GnssFix {
                t_s: 0.4,
                speed_mps: 12.345,
                track_deg: Some(271.25),
                climb_mps: None,
            },
        ];
        let mut out = Vec::new();
        write_gnss_header(&mut out).unwrap();
        for f in &fixes {
            write_gnss_fix(&mut out, f).unwrap();
        }
        assert_eq!(read_gnss(&out[..]).unwrap(), fixes);
    }

    /// A fix's time reads back to the µs (the service's fixes are on the device clock to far better than 1 ms).
    #[test]
    fn fix_times_read_back_to_the_microsecond() {
        let fixes: Vec<GnssFix> = (0..1000)
            .map(|k| GnssFix {
                t_s: 1.164_290_904_998 + f64::from(k) * 0.200_013_7,
                speed_mps: 5.0,
                track_deg: Some(10.0),
                climb_mps: None,
            })
            .collect();
        let mut out = Vec::new();
        write_gnss_header(&mut out).unwrap();
        for f in &fixes {
            write_gnss_fix(&mut out, f).unwrap();
        }
        let read = read_gnss(&out[..]).unwrap();
        let worst = fixes
            .iter()
            .zip(&read)
            .map(|(a, b)| (a.t_s - b.t_s).abs())
            .fold(0.0, f64::max);
        assert!(worst <= 0.5e-6 + 1e-9, "{worst} s");
    }

    #[test]
    fn bad_recordings_name_the_line() {
        let cases = [
            ("t,speed\n0,1\n", "line 1"),
            (
                "t,speed_mps,track_deg,climb_mps\n0,1,2\n",
                "line 2: 3 field(s)",
            ),
            (
                "t,speed_mps,track_deg,climb_mps\n0,NaN,,\n",
                "line 2, column `speed_mps`",
            ),
            (
                "t,speed_mps,track_deg,climb_mps\n0,300,10,\n",
                "above 150 m/s (`0,300,10,`); correct or remove",
            ),
            (
                "t,speed_mps,track_deg,climb_mps\n1,1,10,\n0.5,1,10,\n",
                "line 3: t = 0.5 s",
            ),
            (
                "t,speed_mps,track_deg,climb_mps\n1,1,10,\n2,1,1",
                "line 3: the file ends inside a row",
            ),
            ("t,speed_mps,track_deg,climb_mps\n", "no fixes"),
        ];
        for (text, want) in cases {
            let e = read_gnss(text.as_bytes()).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }
}
