//! The raw-recording CSV formats, read as a stream (one row in memory at a time).
//!
//! * `t,ax,ay,az,mx_set,my_set,mz_set,mx_reset,my_reset,mz_reset` — the module's raw counts with its
//!   magnetometer set/reset pair;
//! * `t,ax,ay,az,mx,my,mz` — an offset-free field reading from any other magnetometer.
//!
//! Either may end with a `temperature_c` column. `t` is in seconds and must increase; the accelerometer reports
//! specific force. A row that does not parse is an error naming its line and column: nothing is guessed.

use std::io::Read;

use compassd_model::pose::Sample;
use compassd_model::setreset::SetResetPair;
use nalgebra::Vector3;
use thiserror::Error;

/// Header of the set/reset format.
pub const SET_RESET_HEADER: [&str; 10] = [
    "t", "ax", "ay", "az", "mx_set", "my_set", "mz_set", "mx_reset", "my_reset", "mz_reset",
];
/// Header of the offset-free field format.
pub const FIELD_HEADER: [&str; 7] = ["t", "ax", "ay", "az", "mx", "my", "mz"];
/// Optional last column.
pub const TEMPERATURE_COLUMN: &str = "temperature_c";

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

/// What is wrong with a recording.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CsvError {
    /// The file could not be read.
    #[error("cannot read the recording: {0}")]
    Io(String),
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
    /// A value is not a finite number.
    #[error("line {line}, column `{column}`: `{value}` is not a finite number")]
    NotANumber {
        /// Line.
        line: u64,
        /// Column name.
        column: String,
        /// The text found.
        value: String,
    },
    /// Time does not increase.
    #[error("line {line}: t = {t_s} s does not come after the previous row's {previous_s} s; rows must be in time order")]
    TimeOrder {
        /// Line.
        line: u64,
        /// This row's time.
        t_s: f64,
        /// The previous row's time.
        previous_s: f64,
    },
}

/// Passes bytes through and remembers where the newlines are, so a record's line is counted from the bytes
/// themselves (the csv crate's own line count is off with CRLF line ends and blank lines). Only newlines not
/// yet passed by the parser are kept: memory stays bounded by the parser's buffer.
#[derive(Debug)]
struct LineCounter<R> {
    inner: R,
    offset: u64,
    newlines: std::rc::Rc<std::cell::RefCell<std::collections::VecDeque<u64>>>,
}

impl<R: Read> Read for LineCounter<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        let mut nl = self.newlines.borrow_mut();
        for (i, b) in buf.iter().take(n).enumerate() {
            if *b == b'\n' {
                nl.push_back(self.offset + i as u64);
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
    newlines: std::rc::Rc<std::cell::RefCell<std::collections::VecDeque<u64>>>,
    /// Newlines the parser has passed.
    lines_passed: u64,
    set_reset: bool,
    has_temperature: bool,
    columns: Vec<String>,
    record: csv::StringRecord,
    previous_t_s: Option<f64>,
    failed: bool,
}

impl<R: Read> RawReader<R> {
    /// Reads and checks the header.
    pub fn new(input: R) -> Result<Self, CsvError> {
        let newlines = std::rc::Rc::new(std::cell::RefCell::new(std::collections::VecDeque::new()));
        let counter = LineCounter {
            inner: input,
            offset: 0,
            newlines: newlines.clone(),
        };
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(true)
            .flexible(true)
            .trim(csv::Trim::All)
            .from_reader(counter);
        let header = reader
            .headers()
            .map_err(|e| CsvError::Io(e.to_string()))?
            .clone();
        let columns: Vec<String> = header.iter().map(str::to_owned).collect();
        let names: Vec<&str> = columns.iter().map(String::as_str).collect();
        let (body, has_temperature) = match names.split_last() {
            Some((&last, body)) if last == TEMPERATURE_COLUMN => (body, true),
            _ => (names.as_slice(), false),
        };
        let set_reset = if body == SET_RESET_HEADER {
            true
        } else if body == FIELD_HEADER {
            false
        } else {
            return Err(CsvError::Header {
                found: names.join(","),
            });
        };
        Ok(Self {
            reader,
            newlines,
            lines_passed: 0,
            set_reset,
            has_temperature,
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

    /// Bytes consumed so far (for progress).
    pub fn position_bytes(&self) -> u64 {
        self.reader.position().byte()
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
        let v3 = |i: usize| -> Result<Vector3<f64>, CsvError> {
            Ok(Vector3::new(value(i)?, value(i + 1)?, value(i + 2)?))
        };
        let t_s = value(0)?;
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
            Some(value(self.columns.len() - 1)?)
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
                while nl.front().is_some_and(|&o| o < end) {
                    last = nl.pop_front();
                    self.lines_passed += 1;
                }
                drop(nl);
                let terminated = last.is_some_and(|o| o + 1 == end);
                let line = self.lines_passed + u64::from(!terminated);
                self.parse_row(line)
            }
            Err(e) => Err(CsvError::Io(e.to_string())),
        };
        match &result {
            Ok(row) => self.previous_t_s = Some(row.t_s),
            Err(_) => self.failed = true,
        }
        Some(result)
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
}
