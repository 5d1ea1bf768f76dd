//! The CSV formats compassd reads and writes: the raw recordings, read as a stream (one row in memory at a
//! time), and one serde record type per written format (raw, synthetic truth, `apply` output, turntable),
//! written with `csv::Writer` after the format's header constant.
//!
//! * `t,ax,ay,az,mx_set,my_set,mz_set,mx_reset,my_reset,mz_reset` — the module's raw counts with its
//!   magnetometer set/reset pair;
//! * `t,ax,ay,az,mx,my,mz` — an offset-free field reading from any other magnetometer.
//!
//! Either may end with a `temperature_c` column (`calibrate` then fits the temperature model, `apply` corrects
//! each row at its temperature and adds `temperature_extrapolated`). `t` is in seconds and must increase; the
//! accelerometer reports specific force. A row that does not parse is an error naming its line and column: nothing is guessed.

use std::io::{Read, Write};

use compassd_model::pose::Sample;
use compassd_model::setreset::SetResetPair;
use nalgebra::Vector3;
use serde::{Serialize, Serializer};
use thiserror::Error;

/// Header of the set/reset format.
pub const SET_RESET_HEADER: [&str; 10] = [
    "t", "ax", "ay", "az", "mx_set", "my_set", "mz_set", "mx_reset", "my_reset", "mz_reset",
];
/// Header of the offset-free field format.
pub const FIELD_HEADER: [&str; 7] = ["t", "ax", "ay", "az", "mx", "my", "mz"];
/// Optional last column.
pub const TEMPERATURE_COLUMN: &str = "temperature_c";

/// The largest raw count of the module's set/reset columns (16-bit signed).
pub const MODULE_COUNT_LIMIT: f64 = 32_768.0;
/// The largest raw count of the field format (any magnetometer: no ADC gives more than 24 bits).
pub const WIDE_COUNT_LIMIT: f64 = 16_777_216.0;
/// The largest |t| of a recording, seconds (a Unix time fits; 1e300 does not).
pub const MAX_TIME_S: f64 = 1e10;
/// The temperatures a recording may hold, °C (beyond any electronics' survival range).
pub const MIN_TEMPERATURE_C: f64 = -100.0;
/// See [`MIN_TEMPERATURE_C`].
pub const MAX_TEMPERATURE_C: f64 = 200.0;

/// The magnetometer part of a row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MagReading {
    /// Raw set/reset pair.
    Pair(SetResetPair),
    /// Offset-free reading.
    Field(Vector3<f64>),
}

/// One row of a raw recording.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawRow {
    /// 1-based line number in the file.
    pub line: u64,
    /// Time, seconds.
    pub t_s: f64,
    /// Accelerometer, counts.
    pub accel: Vector3<f64>,
    /// Magnetometer.
    pub mag: MagReading,
    /// Temperature, °C, when the file has it.
    pub temperature_c: Option<f64>,
}

impl RawRow {
    /// The offset-free field reading.
    pub fn field_reading(&self) -> Vector3<f64> {
        match self.mag {
            MagReading::Pair(p) => p.field_reading(),
            MagReading::Field(f) => f,
        }
    }

    /// The row as the pose detector sees it.
    pub fn sample(&self) -> Sample {
        Sample {
            t_s: self.t_s,
            accel: self.accel,
            mag: self.field_reading(),
            bridge_offset: match self.mag {
                MagReading::Pair(p) => Some(p.bridge_offset()),
                MagReading::Field(_) => None,
            },
            temperature_c: self.temperature_c,
        }
    }
}

/// Why the reader could not read on (an OS error, bytes that are not UTF-8), shared so that [`CsvError`] stays
/// `Clone`; two are equal when they are the same failure.
#[derive(Debug, Clone)]
pub struct ReadFailure(std::sync::Arc<csv::Error>);

impl ReadFailure {
    pub(crate) fn new(e: csv::Error) -> Self {
        Self(std::sync::Arc::new(e))
    }

    /// The reader's error.
    pub fn csv_error(&self) -> &csv::Error {
        &self.0
    }
}

impl PartialEq for ReadFailure {
    fn eq(&self, other: &Self) -> bool {
        std::sync::Arc::ptr_eq(&self.0, &other.0)
    }
}

impl std::fmt::Display for ReadFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

// The csv error's text already holds its cause (the OS error), so the chain ends here.
impl std::error::Error for ReadFailure {}

/// What is wrong with a recording.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CsvError {
    /// The file could not be read (the reader's text names the line: shown, not a separate cause).
    #[error("cannot read the recording: {0}")]
    Io(ReadFailure),
    /// The header is not one of the formats.
    #[error(
        "line 1: the header `{found}` is not a compassd recording; expected `{}` or `{}` (optionally followed by `,{TEMPERATURE_COLUMN}`)",
        SET_RESET_HEADER.join(","),
        FIELD_HEADER.join(",")
    )]
    Header {
        /// The header found.
        found: String,
    },
    /// A row has the wrong number of fields.
    #[error("line {line}: {found} fields, the header has {expected}")]
    FieldCount {
        /// Line.
        line: u64,
        /// Fields expected.
        expected: usize,
        /// Fields found.
        found: usize,
    },
    /// A value is not a finite number. The text is shown escaped: a damaged byte (a control character from a
    /// noisy link) would otherwise print as nothing, and `-13\u{14}7` read as "`-137` is not a number".
    #[error(
        "line {line}, column `{column}`: `{}` is not a finite number; correct or remove the line",
        .value.escape_debug()
    )]
    NotANumber {
        /// Line.
        line: u64,
        /// Column name.
        column: String,
        /// The text found.
        value: String,
    },
    /// A value is a number, but not one the column can hold (a raw count beyond any ADC, an impossible
    /// temperature): the wrong file, a unit other than counts, or a corrupted row.
    #[error(
        "line {line}, column `{column}`: {} {unit} is out of range; expected {range}: is this the right file, \
         in raw counts?",
        shown_number(*.value)
    )]
    OutOfRange {
        /// Line.
        line: u64,
        /// Column name.
        column: String,
        /// The value read.
        value: f64,
        /// Its unit.
        unit: &'static str,
        /// What the column holds.
        range: &'static str,
    },
    /// The file ends inside a row: its last line has no line end, so its last number may be cut.
    #[error(
        "line {line}: the file ends inside this row (no line end after it), so the recording was cut off and its \
         last number may be cut too; delete that line, or record again"
    )]
    Truncated {
        /// Line.
        line: u64,
    },
    /// Time does not increase.
    #[error("line {line}: t = {t_s} s does not come after the previous row's {previous_s} s; rows must be in time order: \
             a repeated or swapped line, or a clock that stepped back (split the recording there, or remove the line)")]
    TimeOrder {
        /// Line.
        line: u64,
        /// This row's time.
        t_s: f64,
        /// The previous row's time.
        previous_s: f64,
    },
}

/// A number as a message shows it: as written for ordinary sizes, in exponent form beyond (1e300, not 301 digits).
fn shown_number(v: f64) -> String {
    if v.abs() >= 1e9 {
        format!("{v:e}")
    } else {
        v.to_string()
    }
}

/// Passes bytes through and remembers where the line ends are, so a record's line is counted from the bytes
/// themselves (the csv crate's own line count is off with CRLF line ends and blank lines). A line end is what
/// the csv parser takes for one: LF, CR, or CR LF (counted once); each is kept as the offsets of its first
/// and last byte. Only line ends not yet passed by the parser are kept: memory stays bounded by the parser's
/// buffer.
#[derive(Debug)]
struct LineCounter<R> {
    inner: R,
    offset: u64,
    /// Offset of the last byte read when it was a CR (a following LF belongs to the same line end).
    last_cr: Option<u64>,
    newlines: LineEnds,
}

/// Line ends `(first byte, last byte)` not yet passed by the parser, shared by the counter and the reader.
type LineEnds = std::rc::Rc<std::cell::RefCell<std::collections::VecDeque<(u64, u64)>>>;

impl<R: Read> Read for LineCounter<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        let mut nl = self.newlines.borrow_mut();
        for (i, b) in buf.iter().take(n).enumerate() {
            let at = self.offset + i as u64;
            match *b {
                b'\r' => {
                    nl.push_back((at, at));
                    self.last_cr = Some(at);
                }
                b'\n' => {
                    if self.last_cr.is_some_and(|cr| cr + 1 == at) {
                        // CR LF: one line end; extend it unless the parser has passed it already.
                        if let Some(end) = nl.back_mut().filter(|e| e.0 + 1 == at) {
                            end.1 = at;
                        }
                    } else {
                        nl.push_back((at, at));
                    }
                    self.last_cr = None;
                }
                _ => self.last_cr = None,
            }
        }
        self.offset += n as u64;
        Ok(n)
    }
}

/// A streaming reader of raw recordings.
#[derive(Debug)]
pub struct RawReader<R> {
    reader: csv::Reader<LineCounter<R>>,
    newlines: LineEnds,
    /// Newlines the parser has passed.
    lines_passed: u64,
    set_reset: bool,
    has_temperature: bool,
    /// Columns after the raw ones (and the temperature), e.g. a turntable recording's reference.
    extra_columns: usize,
    columns: Vec<String>,
    record: csv::StringRecord,
    previous_t_s: Option<f64>,
    failed: bool,
}

impl<R: Read> RawReader<R> {
    /// Reads and checks the header.
    pub fn new(input: R) -> Result<Self, CsvError> {
        Self::with_extra_columns(input, &[])
    }

    /// Reads and checks the header of a recording whose raw columns (and temperature) are followed by
    /// `extra` columns, such as a turntable recording's reference; a row's extra fields are
    /// [`RawReader::extra_fields`]. A header without them is a [`CsvError::Header`].
    pub fn with_extra_columns(input: R, extra: &[&str]) -> Result<Self, CsvError> {
        let newlines = LineEnds::default();
        let counter = LineCounter {
            inner: input,
            offset: 0,
            last_cr: None,
            newlines: newlines.clone(),
        };
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(true)
            .flexible(true)
            .trim(csv::Trim::All)
            .from_reader(counter);
        let header = reader
            .headers()
            .map_err(|e| CsvError::Io(ReadFailure::new(e)))?
            .clone();
        let columns: Vec<String> = header.iter().map(str::to_owned).collect();
        let names: Vec<&str> = columns.iter().map(String::as_str).collect();
        let bad_header = || CsvError::Header {
            found: names.join(","),
        };
        let Some(raw) = names.strip_suffix(extra) else {
            return Err(bad_header());
        };
        let (body, has_temperature) = match raw.split_last() {
            Some((&last, body)) if last == TEMPERATURE_COLUMN => (body, true),
            _ => (raw, false),
        };
        let set_reset = if body == SET_RESET_HEADER {
            true
        } else if body == FIELD_HEADER {
            false
        } else {
            return Err(bad_header());
        };
        let extra_columns = extra.len();
        Ok(Self {
            reader,
            newlines,
            lines_passed: 0,
            set_reset,
            has_temperature,
            extra_columns,
            columns,
            record: csv::StringRecord::new(),
            previous_t_s: None,
            failed: false,
        })
    }

    /// Whether rows carry set/reset pairs.
    pub fn has_set_reset(&self) -> bool {
        self.set_reset
    }

    /// The extra columns' fields of the row [`Iterator::next`] returned last (see
    /// [`RawReader::with_extra_columns`]), trimmed, possibly empty.
    pub fn extra_fields(&self) -> impl Iterator<Item = &str> + '_ {
        let start = self.columns.len() - self.extra_columns;
        (start..self.columns.len()).map(|i| self.record.get(i).unwrap_or(""))
    }

    /// The names of the extra columns.
    pub fn extra_column_names(&self) -> &[String] {
        &self.columns[self.columns.len() - self.extra_columns..]
    }

    /// Bytes consumed so far (for progress).
    pub fn position_bytes(&self) -> u64 {
        self.reader.position().byte()
    }

    /// Checks a temperature cell's value against the range a recording may hold.
    fn temperature(&self, line: u64, i: usize, t: f64) -> Result<f64, CsvError> {
        if !(MIN_TEMPERATURE_C..=MAX_TEMPERATURE_C).contains(&t) {
            return Err(CsvError::OutOfRange {
                line,
                column: self.columns[i].clone(),
                value: t,
                unit: "°C",
                range: "a temperature between -100 and 200 °C",
            });
        }
        Ok(t)
    }

    fn parse_row(&self, line: u64) -> Result<RawRow, CsvError> {
        if self.record.len() != self.columns.len() {
            return Err(CsvError::FieldCount {
                line,
                expected: self.columns.len(),
                found: self.record.len(),
            });
        }
        let value = |i: usize| -> Result<f64, CsvError> {
            let text = self.record.get(i).unwrap_or("");
            match text.parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(v),
                _ => Err(CsvError::NotANumber {
                    line,
                    column: self.columns[i].clone(),
                    value: text.to_owned(),
                }),
            }
        };
        // The module's set/reset columns are its 16-bit counts; another magnetometer's may be wider, but no
        // sensor's ADC gives more than 24 bits. A value past that is not a reading (the wrong file, µT scaled
        // to nT, a corrupted row) and would otherwise be misdiagnosed downstream as a motion problem.
        let (limit, range) = if self.set_reset {
            (MODULE_COUNT_LIMIT, "a 16-bit raw count, within ±32768")
        } else {
            (WIDE_COUNT_LIMIT, "a raw count within ±16777216 (24 bits)")
        };
        let counts = |i: usize| -> Result<f64, CsvError> {
            let v = value(i)?;
            if v.abs() > limit {
                return Err(CsvError::OutOfRange {
                    line,
                    column: self.columns[i].clone(),
                    value: v,
                    unit: "counts",
                    range,
                });
            }
            Ok(v)
        };
        let v3 = |i: usize| -> Result<Vector3<f64>, CsvError> {
            Ok(Vector3::new(counts(i)?, counts(i + 1)?, counts(i + 2)?))
        };
        let t_s = value(0)?;
        if t_s.abs() > MAX_TIME_S {
            return Err(CsvError::OutOfRange {
                line,
                column: self.columns[0].clone(),
                value: t_s,
                unit: "s",
                range: "a time in seconds within ±1e10 s (three centuries)",
            });
        }
        let accel = v3(1)?;
        let mag = if self.set_reset {
            MagReading::Pair(SetResetPair {
                set: v3(4)?,
                reset: v3(7)?,
            })
        } else {
            MagReading::Field(v3(4)?)
        };
        let temperature_c = if self.has_temperature {
            let i = self.columns.len() - 1 - self.extra_columns;
            // An empty cell is a sample the module flagged TEMPERATURE_INVALID (`RawRecorder` writes it so):
            // the row has no temperature, as in a file without the column.
            if self.record.get(i).is_some_and(str::is_empty) {
                None
            } else {
                Some(self.temperature(line, i, value(i)?)?)
            }
        } else {
            None
        };
        if let Some(previous_s) = self.previous_t_s {
            if t_s <= previous_s {
                return Err(CsvError::TimeOrder {
                    line,
                    t_s,
                    previous_s,
                });
            }
        }
        Ok(RawRow {
            line,
            t_s,
            accel,
            mag,
            temperature_c,
        })
    }
}

impl<R: Read> Iterator for RawReader<R> {
    type Item = Result<RawRow, CsvError>;

    /// The next row; after the first error the stream ends (the error names the line to fix).
    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        let result = match self.reader.read_record(&mut self.record) {
            Ok(false) => return None,
            Ok(true) => {
                // The parser now stands just past this record's line end (or at the end of input). Its line is
                // the number of newlines up to there, plus one if the last line has no newline.
                let end = self.reader.position().byte();
                let mut nl = self.newlines.borrow_mut();
                let mut last = None;
                while nl.front().is_some_and(|&(first, _)| first < end) {
                    last = nl.pop_front();
                    self.lines_passed += 1;
                }
                drop(nl);
                // The parser may stand after the CR of a CR LF or after its LF.
                let terminated = last.is_some_and(|(first, l)| end == first + 1 || end == l + 1);
                let line = self.lines_passed + u64::from(!terminated);
                if terminated {
                    self.parse_row(line)
                } else {
                    // Only the last line can lack its line end: a row the writer did not finish.
                    Err(CsvError::Truncated { line })
                }
            }
            Err(e) => Err(CsvError::Io(ReadFailure::new(e))),
        };
        match &result {
            Ok(row) => self.previous_t_s = Some(row.t_s),
            Err(_) => self.failed = true,
        }
        Some(result)
    }
}

/// Header of the synthetic truth file (`compassd synth --truth`).
pub const SYNTH_TRUTH_HEADER: [&str; 6] = [
    "t",
    "heading_deg",
    "roll_deg",
    "pitch_deg",
    "still",
    "disturbed",
];
/// Header of the reference columns that end every turntable recording.
pub const REFERENCE_COLUMNS: [&str; 3] = ["ref_heading_deg", "ref_roll_deg", "ref_pitch_deg"];

/// A number written with a fixed number of decimals, the precision of its column (`Fixed(t, 3)` → `1.250`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fixed(pub f64, pub usize);

impl Serialize for Fixed {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(&format_args!("{:.*}", self.1, self.0))
    }
}

/// A number written as `Display` shows it: counts (`-123`) and times copied from an input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shown(pub f64);

impl Serialize for Shown {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(&self.0)
    }
}

/// One row of the set/reset raw format with temperature ([`SET_RESET_HEADER`], then `temperature_c`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SetResetRecord {
    /// Time, seconds.
    pub t: Fixed,
    /// Accelerometer, counts.
    pub ax: Shown,
    /// Accelerometer, counts.
    pub ay: Shown,
    /// Accelerometer, counts.
    pub az: Shown,
    /// Magnetometer after the set pulse, counts.
    pub mx_set: Shown,
    /// Magnetometer after the set pulse, counts.
    pub my_set: Shown,
    /// Magnetometer after the set pulse, counts.
    pub mz_set: Shown,
    /// Magnetometer after the reset pulse, counts.
    pub mx_reset: Shown,
    /// Magnetometer after the reset pulse, counts.
    pub my_reset: Shown,
    /// Magnetometer after the reset pulse, counts.
    pub mz_reset: Shown,
    /// Temperature, °C (2 decimals); empty for a sample without one (TEMPERATURE_INVALID).
    pub temperature_c: Option<Fixed>,
}

impl SetResetRecord {
    /// A row from counts.
    pub fn new(
        t: Fixed,
        accel: [f64; 3],
        set: [f64; 3],
        reset: [f64; 3],
        temperature_c: impl Into<Option<f64>>,
    ) -> Self {
        let [ax, ay, az] = accel.map(Shown);
        let [mx_set, my_set, mz_set] = set.map(Shown);
        let [mx_reset, my_reset, mz_reset] = reset.map(Shown);
        Self {
            t,
            ax,
            ay,
            az,
            mx_set,
            my_set,
            mz_set,
            mx_reset,
            my_reset,
            mz_reset,
            temperature_c: temperature_c.into().map(|t| Fixed(t, 2)),
        }
    }
}

/// One row of a turntable recording: the set/reset columns without temperature, then the reference
/// ([`REFERENCE_COLUMNS`], all three empty while the table moves).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TurntableRecord {
    /// Time, seconds (3 decimals).
    pub t: Fixed,
    /// Accelerometer, counts.
    pub ax: Shown,
    /// Accelerometer, counts.
    pub ay: Shown,
    /// Accelerometer, counts.
    pub az: Shown,
    /// Magnetometer after the set pulse, counts.
    pub mx_set: Shown,
    /// Magnetometer after the set pulse, counts.
    pub my_set: Shown,
    /// Magnetometer after the set pulse, counts.
    pub mz_set: Shown,
    /// Magnetometer after the reset pulse, counts.
    pub mx_reset: Shown,
    /// Magnetometer after the reset pulse, counts.
    pub my_reset: Shown,
    /// Magnetometer after the reset pulse, counts.
    pub mz_reset: Shown,
    /// Reference magnetic heading, degrees.
    pub ref_heading_deg: Option<String>,
    /// Reference roll, degrees.
    pub ref_roll_deg: Option<String>,
    /// Reference pitch, degrees.
    pub ref_pitch_deg: Option<String>,
}

/// One row of the synthetic truth file ([`SYNTH_TRUTH_HEADER`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SynthTruthRecord {
    /// Time, seconds (3 decimals).
    pub t: Fixed,
    /// True magnetic heading, degrees (4 decimals).
    pub heading_deg: Fixed,
    /// True roll, degrees.
    pub roll_deg: Fixed,
    /// True pitch, degrees.
    pub pitch_deg: Fixed,
    /// 1 inside a static interval.
    pub still: u8,
    /// 1 while a magnet is near.
    pub disturbed: u8,
}

/// One row of `compassd apply`'s output: corrected vectors, then the attitude (empty where the heading is
/// undefined). The header names the field unit (see [`applied_header`]); a `true_heading_deg` column follows
/// when a declination is known (the row is then written as `(record, true_heading_deg)`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AppliedRecord {
    /// Time, seconds, as read.
    pub t: Shown,
    /// Corrected specific force, m/s² (5 decimals); empty where the temperature model has no solution.
    pub ax: Option<Fixed>,
    /// Corrected specific force, m/s².
    pub ay: Option<Fixed>,
    /// Corrected specific force, m/s².
    pub az: Option<Fixed>,
    /// Corrected field, µT or relative (4 decimals); empty where the temperature model has no solution.
    pub mx: Option<Fixed>,
    /// Corrected field.
    pub my: Option<Fixed>,
    /// Corrected field.
    pub mz: Option<Fixed>,
    /// Magnetic heading, degrees (3 decimals).
    pub heading_deg: Option<Fixed>,
    /// Roll, degrees.
    pub roll_deg: Option<Fixed>,
    /// Pitch, degrees.
    pub pitch_deg: Option<Fixed>,
    /// Dip, degrees.
    pub dip_deg: Option<Fixed>,
    /// Field magnitude, µT or relative (4 decimals).
    pub field: Option<Fixed>,
}

/// The header of `apply`'s output: `mx..mz` and `field_ut`, or `mxrel..mzrel` and `field_rel` for a relative
/// calibration; `true_heading_deg` last when a declination is known.
pub fn applied_header(relative: bool, true_heading: bool) -> Vec<String> {
    let (m, field) = if relative {
        ("rel", "field_rel")
    } else {
        ("", "field_ut")
    };
    let mut h: Vec<String> = ["t", "ax", "ay", "az"].map(String::from).to_vec();
    h.extend(["mx", "my", "mz"].map(|c| format!("{c}{m}")));
    h.extend(["heading_deg", "roll_deg", "pitch_deg", "dip_deg", field].map(String::from));
    if true_heading {
        h.push("true_heading_deg".into());
    }
    h
}

/// A `csv::Writer` for one of the formats: writes `header` first (even if no row follows), then rows.
pub fn writer_with_header<W: Write, H: AsRef<[u8]>>(
    out: W,
    header: impl IntoIterator<Item = H>,
) -> csv::Result<csv::Writer<W>> {
    let mut w = csv::WriterBuilder::new()
        .has_headers(false)
        .from_writer(out);
    w.write_record(header)?;
    Ok(w)
}

/// The header of the set/reset format with temperature.
pub fn set_reset_temperature_header() -> impl Iterator<Item = &'static str> {
    SET_RESET_HEADER.into_iter().chain([TEMPERATURE_COLUMN])
}

/// One sample of a raw recording in the set/reset form, with its temperature.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SetResetSample {
    /// Time, s.
    pub t_s: f64,
    /// Accelerometer, counts.
    pub accel: Vector3<f64>,
    /// Magnetometer after a set and after a reset pulse, counts.
    pub mag: SetResetPair,
    /// Temperature, °C.
    pub temperature_c: f64,
}

/// Writes a raw recording of `samples` in the set/reset form with temperature (what `compassd record` writes
/// and [`RawReader`] reads); returns the rows written.
pub fn write_set_reset_recording(
    samples: impl IntoIterator<Item = SetResetSample>,
    out: &mut dyn Write,
) -> std::io::Result<u64> {
    let mut raw = writer_with_header(out, set_reset_temperature_header()).map_err(io_error)?;
    let mut n = 0;
    for s in samples {
        raw.serialize(SetResetRecord::new(
            Fixed(s.t_s, 3),
            s.accel.into(),
            s.mag.set.into(),
            s.mag.reset.into(),
            s.temperature_c,
        ))
        .map_err(io_error)?;
        n += 1;
    }
    raw.flush()?;
    Ok(n)
}

/// `csv::Error` as the `std::io::Error` the writers return (the formats' fields never fail to serialize).
pub fn io_error(e: csv::Error) -> std::io::Error {
    if !e.is_io_error() {
        return std::io::Error::other(e);
    }
    match e.into_kind() {
        csv::ErrorKind::Io(e) => e,
        // `is_io_error` said it is one.
        _ => std::io::ErrorKind::Other.into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(text: &str) -> Result<Vec<RawRow>, CsvError> {
        RawReader::new(text.as_bytes())?.collect()
    }

    #[test]
    fn reads_both_formats() {
        let a = rows("t,ax,ay,az,mx_set,my_set,mz_set,mx_reset,my_reset,mz_reset\n0.0,1,2,3,10,20,30,-6,-16,-26\n");
        let a = a.unwrap_or_default();
        assert_eq!(a.len(), 1);
        assert_eq!(a[0].field_reading(), Vector3::new(8.0, 18.0, 28.0));
        assert_eq!(
            a[0].sample().bridge_offset,
            Some(Vector3::new(2.0, 2.0, 2.0))
        );
        let b = rows(
            "t,ax,ay,az,mx,my,mz,temperature_c\n0.0,1,2,3,4,5,6,25.5\n0.01,1,2,3,4,5,6,25.5\n",
        );
        let b = b.unwrap_or_default();
        assert_eq!(b.len(), 2);
        assert_eq!(b[1].temperature_c, Some(25.5));
        assert_eq!(b[1].line, 3);
    }

    /// The csv parser ends a line at LF, CR or CR LF: so do the line numbers (a fuzzer's find: a header ended
    /// by a lone CR gave its first row line 1).
    #[test]
    fn lone_cr_and_crlf_line_ends_count_once() {
        let lone =
            rows("t,ax,ay,az,mx,my,mz,temperature_c\r.01,1,2,3,4,5,6,20.5\r\n").unwrap_or_default();
        assert_eq!(lone.len(), 1);
        assert_eq!(lone[0].line, 2);
        let mixed =
            rows("t,ax,ay,az,mx,my,mz\r\n0,1,2,3,4,5,6\r0.1,1,2,3,4,5,6\n\n0.2,1,2,3,4,5,6\r")
                .unwrap_or_default();
        let lines: Vec<u64> = mixed.iter().map(|r| r.line).collect();
        assert_eq!(lines, [2, 3, 5]);
    }

    #[test]
    fn errors_name_the_line_and_column() {
        let e = rows("t,ax,ay,az,mx,my,mz\n0,1,2,3,4,5,6\n0.1,1,x,3,4,5,6\n");
        assert_eq!(
            e,
            Err(CsvError::NotANumber {
                line: 3,
                column: "ay".into(),
                value: "x".into()
            })
        );
        assert!(e
            .err()
            .is_some_and(|e| e.to_string().starts_with("line 3, column `ay`")));
        let e = rows("t,ax,ay,az,mx,my,mz\n0,1,2,3,4,5,6\n0.1,1,2,3,4,5\n");
        assert_eq!(
            e,
            Err(CsvError::FieldCount {
                line: 3,
                expected: 7,
                found: 6
            })
        );
        let e = rows("t,ax,ay,az,mx,my,mz\n0,1,2,3,4,5,6\n0,1,2,3,4,5,6\n");
        assert!(matches!(e, Err(CsvError::TimeOrder { line: 3, .. })));
        let e = rows("t,ax,ay,az,mx,my,mz\n0,1,2,3,4,5,NaN\n");
        assert!(matches!(e, Err(CsvError::NotANumber { line: 2, .. })));
        let e = rows("time,ax,ay,az\n");
        assert!(matches!(e, Err(CsvError::Header { .. })));
    }

    /// A recording cut while it was written ends without a line end, often inside a number (`12` of `1234`):
    /// refused, naming the line, instead of taking the cut number as it is.
    #[test]
    fn a_file_cut_inside_its_last_row_is_refused_naming_the_line() {
        let e = rows("t,ax,ay,az,mx,my,mz\n0,1,2,3,4,5,6\n0.1,1,2,3,4,5,6");
        assert_eq!(e, Err(CsvError::Truncated { line: 3 }));
        let text = e.err().map(|e| e.to_string()).unwrap_or_default();
        assert!(
            text.starts_with("line 3: the file ends inside this row")
                && text.contains("delete that line"),
            "{text}"
        );
        // The same rows, each ended: read.
        assert_eq!(
            rows("t,ax,ay,az,mx,my,mz\n0,1,2,3,4,5,6\n0.1,1,2,3,4,5,6\n").map(|r| r.len()),
            Ok(2)
        );
    }

    /// Numbers no sensor produces are refused with the column, the line and the range, instead of reaching
    /// the pose detector (which took 99999999 counts for a module turned about one axis).
    #[test]
    fn absurd_values_are_refused_naming_column_line_and_range() {
        let sr = "t,ax,ay,az,mx_set,my_set,mz_set,mx_reset,my_reset,mz_reset,temperature_c\n";
        let cases = [
            (
                format!(
                    "{sr}0,1,2,3,10,20,30,-6,-16,-26,20\n0.1,1,2,3,99999999,20,30,-6,-16,-26,20\n"
                ),
                3,
                "mx_set",
                "±32768",
            ),
            (
                format!("{sr}0,1e30,2,3,10,20,30,-6,-16,-26,20\n"),
                2,
                "ax",
                "±32768",
            ),
            (
                format!("{sr}0,1,2,3,10,20,30,-6,-16,-26,1e4\n"),
                2,
                "temperature_c",
                "-100 and 200 °C",
            ),
            (
                "t,ax,ay,az,mx,my,mz\n0,1,2,3,4,5,1e300\n".to_owned(),
                2,
                "mz",
                "±16777216",
            ),
            (
                "t,ax,ay,az,mx,my,mz\n1e300,1,2,3,4,5,6\n".to_owned(),
                2,
                "t",
                "1e10 s",
            ),
        ];
        for (text, line, column, range) in cases {
            match rows(&text) {
                Err(e @ CsvError::OutOfRange { .. }) => {
                    let m = e.to_string();
                    assert!(
                        m.starts_with(&format!("line {line}, column `{column}`: "))
                            && m.contains("out of range")
                            && m.contains(range),
                        "{m}"
                    );
                }
                other => panic!("{column}: {other:?}"),
            }
        }
        // The field format takes a wider magnetometer's counts.
        assert!(rows("t,ax,ay,az,mx,my,mz\n0,1,2,3,400000,5,6\n").is_ok());
    }
}

#[cfg(test)]
mod writer_tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn written(header: Vec<String>, f: impl FnOnce(&mut csv::Writer<&mut Vec<u8>>)) -> String {
        let mut buf = Vec::new();
        {
            let mut w = writer_with_header(&mut buf, header).unwrap();
            f(&mut w);
            w.flush().unwrap();
        }
        String::from_utf8(buf).unwrap()
    }

    /// The records write exactly what the hand-written `format!` strings they replace wrote.
    #[test]
    fn records_write_the_formats_bytes() {
        let (t, a, st, r, temp) = (
            1.5,
            [-123.0, 4.0, 16012.0],
            [2301.0, -410.0, 1220.0],
            [-1899.0, 812.0, -790.0],
            24.987,
        );
        let raw_header: Vec<String> = set_reset_temperature_header().map(String::from).collect();
        let text = written(raw_header.clone(), |w| {
            w.serialize(SetResetRecord::new(Fixed(t, 3), a, st, r, temp))
                .unwrap()
        });
        let old = format!(
            "{:.3},{},{},{},{},{},{},{},{},{},{:.2}",
            t, a[0], a[1], a[2], st[0], st[1], st[2], r[0], r[1], r[2], temp
        );
        assert_eq!(text, format!("{}\n{old}\n", raw_header.join(",")));
        let record = AppliedRecord {
            t: Shown(0.01),
            ax: Some(Fixed(0.1, 5)),
            ay: Some(Fixed(-0.2, 5)),
            az: Some(Fixed(-9.81, 5)),
            mx: Some(Fixed(20.0, 4)),
            my: Some(Fixed(0.0, 4)),
            mz: Some(Fixed(40.0, 4)),
            heading_deg: Some(Fixed(359.9996, 3)),
            roll_deg: None,
            pitch_deg: None,
            dip_deg: None,
            field: Some(Fixed(44.72136, 4)),
        };
        let text = written(applied_header(false, true), |w| {
            w.serialize((record, Some(Fixed(1.25, 3)))).unwrap()
        });
        assert_eq!(
            text,
            "t,ax,ay,az,mx,my,mz,heading_deg,roll_deg,pitch_deg,dip_deg,field_ut,true_heading_deg\n0.01,0.10000,-0.20000,-9.81000,20.0000,0.0000,40.0000,360.000,,,,44.7214,1.250\n"
        );
        let text = written(applied_header(false, false), |w| {
            w.serialize(record).unwrap()
        });
        assert!(text.ends_with(",,,44.7214\n"), "{text}");
        assert_eq!(
            applied_header(true, true).join(","),
            "t,ax,ay,az,mxrel,myrel,mzrel,heading_deg,roll_deg,pitch_deg,dip_deg,field_rel,true_heading_deg"
        );
    }
}
