//! Turntable recordings: raw samples with the turntable's reference attitude, for the heading-error panel
//! (the paper's Figs. 4 and 5).
//!
//! # Format
//!
//! CSV with a header. The columns of a raw recording (see [`compassd_core::csvio`]): either the set/reset form
//! `t,ax,ay,az,mx_set,my_set,mz_set,mx_reset,my_reset,mz_reset` or the offset-free form `t,ax,ay,az,mx,my,mz`,
//! optionally followed by `temperature_c`, and then always the three reference columns
//! `ref_heading_deg,ref_roll_deg,ref_pitch_deg`:
//!
//! ```text
//! t,ax,ay,az,mx_set,my_set,mz_set,mx_reset,my_reset,mz_reset,ref_heading_deg,ref_roll_deg,ref_pitch_deg
//! 0.000,-123,456,-16012,2301,-410,1220,-1899,812,-790,0.000,0.000,0.000
//! 3.000,-130,470,-15990,2290,-400,1210,-1890,800,-780,,,
//! ```
//!
//! * `t` in seconds, increasing; sensor columns in counts, as in a raw recording;
//! * `ref_heading_deg`: the turntable's magnetic heading of the body x axis, degrees clockwise from magnetic
//!   north; `ref_roll_deg` (right side down positive) and `ref_pitch_deg` (nose up positive), degrees;
//! * rows while the table moves between stations keep their samples but leave all three reference fields
//!   **empty** (they are ignored); a row has either all three reference fields or none;
//! * consecutive rows with the same reference form one station: their readings are averaged and one heading is
//!   computed per station.
//!
//! [`write_turntable_recording`] writes this format from [`TurntableRow`]s (`compassd synth turntable` gives it
//! the truth model's paper turntable: 8 headings × rolls of 0°, 10°, 20°, 30°, 100 Hz).

use std::io::{Read, Write};

use compassd_model::heading::{attitude, heading_difference_deg};
use compassd_model::setreset::SetResetPair;
use compassd_model::triad::{NOMINAL_ACCEL_COUNTS_PER_MPS2, NOMINAL_MAG_COUNTS_PER_UT};
use nalgebra::Vector3;
use thiserror::Error;

use compassd_core::calfile::CalibrationFile;
pub use compassd_core::csvio::REFERENCE_COLUMNS;
use compassd_core::csvio::{
    io_error, writer_with_header, CsvError, Fixed, RawReader, ReadFailure, Shown, TurntableRecord,
    FIELD_HEADER, SET_RESET_HEADER, TEMPERATURE_COLUMN,
};

/// What is wrong with a turntable recording.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TurntableError {
    /// The file could not be read.
    #[error("cannot read the turntable recording: {0}")]
    Io(ReadFailure),
    /// The header is not the turntable format.
    #[error(
        "line 1: the header `{found}` is not a turntable recording; expected the raw recording's columns \
         (`{}` or `{}`, optionally `,{TEMPERATURE_COLUMN}`) followed by `,{}`",
        SET_RESET_HEADER.join(","),
        FIELD_HEADER.join(","),
        REFERENCE_COLUMNS.join(",")
    )]
    Header {
        /// The header found.
        found: String,
    },
    /// A row whose raw columns cannot be used (the raw recording's own checks).
    #[error("{0}; fix or remove the row")]
    Raw(CsvError),
    /// A row whose reference columns cannot be used.
    #[error("line {line}: {problem}; fix or remove the row")]
    Row {
        /// Line.
        line: u64,
        /// What is wrong.
        problem: RowProblem,
    },
    /// No row carries a reference.
    #[error(
        "no row has a reference attitude (`{}`): fill them in for the rows where the turntable stands still",
        REFERENCE_COLUMNS.join(",")
    )]
    NoStations,
}

/// What is wrong with a row's reference columns (shown inside [`TurntableError::Row`]).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RowProblem {
    /// A reference that is not a number.
    #[error("column `{column}`: `{text}` is not a finite number")]
    Reference {
        /// The column.
        column: &'static str,
        /// What it holds.
        text: String,
    },
    /// One or two of the three references.
    #[error(
        "give all three of `{}` (the table is still) or none (it is moving)",
        REFERENCE_COLUMNS.join(",")
    )]
    Partial,
}

/// One static turntable position: the reference and the averaged raw readings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TurntableStation {
    /// Time of the first row, seconds.
    pub t_start_s: f64,
    /// Rows averaged.
    pub samples: usize,
    /// Reference magnetic heading, degrees.
    pub ref_heading_deg: f64,
    /// Reference roll, degrees.
    pub ref_roll_deg: f64,
    /// Reference pitch, degrees.
    pub ref_pitch_deg: f64,
    /// Mean accelerometer reading, counts.
    pub accel: Vector3<f64>,
    /// Mean offset-free magnetometer reading, counts.
    pub mag: Vector3<f64>,
}

/// Reads a turntable recording into its stations (streaming; one station in memory at a time). The raw
/// columns are read by [`RawReader`], the reference columns here.
pub fn read_turntable(input: impl Read) -> Result<Vec<TurntableStation>, TurntableError> {
    let from_csv = |e: CsvError| match e {
        CsvError::Io(e) => TurntableError::Io(e),
        CsvError::Header { found } => TurntableError::Header { found },
        other => TurntableError::Raw(other),
    };
    let mut reader = RawReader::with_extra_columns(input, &REFERENCE_COLUMNS).map_err(from_csv)?;
    let mut stations = Vec::new();
    let mut current: Option<(TurntableStation, Vector3<f64>, Vector3<f64>)> = None;
    while let Some(row) = reader.next() {
        let row = row.map_err(from_csv)?;
        let (t, line, accel, mag) = (row.t_s, row.line, row.accel, row.field_reading());
        let row_err = |problem| TurntableError::Row { line, problem };
        let fields: Vec<&str> = reader.extra_fields().collect();
        let empty = fields.iter().filter(|f| f.is_empty()).count();
        let reference = match empty {
            3 => None,
            0 => {
                let mut r = [0.0; 3];
                for ((v, text), name) in r.iter_mut().zip(&fields).zip(REFERENCE_COLUMNS) {
                    *v = match text.parse::<f64>() {
                        Ok(v) if v.is_finite() => v,
                        _ => {
                            return Err(row_err(RowProblem::Reference {
                                column: name,
                                text: (*text).to_owned(),
                            }))
                        }
                    };
                }
                Some(r)
            }
            _ => return Err(row_err(RowProblem::Partial)),
        };
        let same = |s: &TurntableStation, r: &[f64; 3]| {
            s.ref_heading_deg == r[0] && s.ref_roll_deg == r[1] && s.ref_pitch_deg == r[2]
        };
        match (reference, current.as_mut()) {
            (Some(r), Some((s, sa, sm))) if same(s, &r) => {
                s.samples += 1;
                *sa += accel;
                *sm += mag;
            }
            (reference, _) => {
                if let Some(done) = current.take() {
                    stations.push(finish(done));
                }
                current = reference.map(|r| {
                    (
                        TurntableStation {
                            t_start_s: t,
                            samples: 1,
                            ref_heading_deg: r[0],
                            ref_roll_deg: r[1],
                            ref_pitch_deg: r[2],
                            accel: Vector3::zeros(),
                            mag: Vector3::zeros(),
                        },
                        accel,
                        mag,
                    )
                });
            }
        }
    }
    if let Some(done) = current.take() {
        stations.push(finish(done));
    }
    if stations.is_empty() {
        return Err(TurntableError::NoStations);
    }
    Ok(stations)
}

fn finish(
    (mut s, sum_a, sum_m): (TurntableStation, Vector3<f64>, Vector3<f64>),
) -> TurntableStation {
    let n = s.samples.max(1) as f64;
    s.accel = sum_a / n;
    s.mag = sum_m / n;
    s
}

/// A reference angle for the file: 3 decimals, never `-0.000` or `360.000`.
fn ref_angle(v: f64) -> String {
    let r = (v * 1000.0).round() / 1000.0;
    let r = if r.abs() < 5e-4 { 0.0 } else { r };
    let r = if r >= 360.0 { r - 360.0 } else { r };
    format!("{r:.3}")
}

/// One row of a turntable recording: the module's raw sample and, while the table stands at a station, its
/// attitude.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TurntableRow {
    /// Time, s.
    pub t_s: f64,
    /// Accelerometer, counts.
    pub accel: Vector3<f64>,
    /// Magnetometer after a set and after a reset pulse, counts.
    pub mag: SetResetPair,
    /// The table's magnetic heading, roll and pitch, degrees; `None` while it moves.
    pub reference_deg: Option<[f64; 3]>,
}

/// Writes a turntable recording of `rows` (in time order). Only rows with a reference carry one; the others
/// have empty reference fields. Returns the rows written.
pub fn write_turntable_recording(
    rows: impl IntoIterator<Item = TurntableRow>,
    out: &mut dyn Write,
) -> std::io::Result<u64> {
    let mut out = writer_with_header(out, SET_RESET_HEADER.into_iter().chain(REFERENCE_COLUMNS))
        .map_err(io_error)?;
    let mut n = 0;
    for row in rows {
        let (a, p) = (row.accel, row.mag);
        let reference = |k: usize| row.reference_deg.map(|r| ref_angle(r[k]));
        out.serialize(TurntableRecord {
            t: Fixed(row.t_s, 3),
            ax: Shown(a.x),
            ay: Shown(a.y),
            az: Shown(a.z),
            mx_set: Shown(p.set.x),
            my_set: Shown(p.set.y),
            mz_set: Shown(p.set.z),
            mx_reset: Shown(p.reset.x),
            my_reset: Shown(p.reset.y),
            mz_reset: Shown(p.reset.z),
            ref_heading_deg: reference(0),
            ref_roll_deg: reference(1),
            ref_pitch_deg: reference(2),
        })
        .map_err(io_error)?;
        n += 1;
    }
    out.flush()?;
    Ok(n)
}

/// One station's heading errors (measured − reference, degrees in (−180, 180]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TurntablePoint {
    /// The station.
    pub station: TurntableStation,
    /// Before calibration: counts over the nominal scale, no bias; `None` where heading is undefined.
    pub error_before_deg: Option<f64>,
    /// After calibration (the file's matrix form).
    pub error_after_deg: Option<f64>,
}

/// Heading errors at one roll angle, degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RollSummary {
    /// Roll, degrees (rounded to 0.1°).
    pub roll_deg: f64,
    /// Stations at this roll.
    pub stations: usize,
    /// RMS before calibration.
    pub rms_before_deg: f64,
    /// Largest |error| before calibration.
    pub max_before_deg: f64,
    /// RMS after calibration.
    pub rms_after_deg: f64,
    /// Largest |error| after calibration.
    pub max_after_deg: f64,
}

/// The turntable panel's numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct TurntableEvaluation {
    /// Per station.
    pub points: Vec<TurntablePoint>,
    /// Per roll, in increasing roll.
    pub per_roll: Vec<RollSummary>,
    /// RMS over all stations before calibration.
    pub rms_before_deg: f64,
    /// Largest |error| before calibration.
    pub max_before_deg: f64,
    /// RMS over all stations after calibration.
    pub rms_after_deg: f64,
    /// Largest |error| after calibration.
    pub max_after_deg: f64,
}

fn rms_max(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let rms = (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt();
    (rms, v.iter().fold(0.0, |m, e| m.max(e.abs())))
}

/// Heading errors of each station before (nominal scale: counts over
/// [`NOMINAL_ACCEL_COUNTS_PER_MPS2`] and [`NOMINAL_MAG_COUNTS_PER_UT`], no bias) and after calibration.
pub fn evaluate_turntable(
    cal: &CalibrationFile,
    stations: &[TurntableStation],
) -> TurntableEvaluation {
    let corrector = cal.corrector();
    let points: Vec<TurntablePoint> = stations
        .iter()
        .map(|s| {
            let err = |a: Vector3<f64>, m: Vector3<f64>| {
                attitude(&a, &m).map(|at| heading_difference_deg(at.heading_deg, s.ref_heading_deg))
            };
            TurntablePoint {
                station: *s,
                error_before_deg: err(
                    s.accel / NOMINAL_ACCEL_COUNTS_PER_MPS2,
                    s.mag / NOMINAL_MAG_COUNTS_PER_UT,
                ),
                error_after_deg: err(corrector.accel(&s.accel), corrector.mag(&s.mag)),
            }
        })
        .collect();
    let mut rolls: Vec<f64> = points
        .iter()
        .map(|p| (p.station.ref_roll_deg * 10.0).round() / 10.0)
        .collect();
    rolls.sort_by(f64::total_cmp);
    rolls.dedup();
    let per_roll = rolls
        .iter()
        .map(|&roll| {
            let at: Vec<&TurntablePoint> = points
                .iter()
                .filter(|p| (p.station.ref_roll_deg * 10.0).round() / 10.0 == roll)
                .collect();
            let before: Vec<f64> = at.iter().filter_map(|p| p.error_before_deg).collect();
            let after: Vec<f64> = at.iter().filter_map(|p| p.error_after_deg).collect();
            let (rms_before_deg, max_before_deg) = rms_max(&before);
            let (rms_after_deg, max_after_deg) = rms_max(&after);
            RollSummary {
                roll_deg: roll,
                stations: at.len(),
                rms_before_deg,
                max_before_deg,
                rms_after_deg,
                max_after_deg,
            }
        })
        .collect();
    let before: Vec<f64> = points.iter().filter_map(|p| p.error_before_deg).collect();
    let after: Vec<f64> = points.iter().filter_map(|p| p.error_after_deg).collect();
    let (rms_before_deg, max_before_deg) = rms_max(&before);
    let (rms_after_deg, max_after_deg) = rms_max(&after);
    TurntableEvaluation {
        points,
        per_roll,
        rms_before_deg,
        max_before_deg,
        rms_after_deg,
        max_after_deg,
    }
}
