//! Config errors with file, line, column and key.

use std::fmt;

/// A 1-based line and column (column counted in characters) in the config text.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Location {
    /// 1-based line number.
    pub line: usize,
    /// 1-based column, in Unicode scalar values.
    pub column: usize,
}

impl Location {
    /// The location of byte offset `offset` in `text` (clamped to the text and to a char boundary).
    pub fn from_offset(text: &str, offset: usize) -> Self {
        let mut offset = offset.min(text.len());
        while !text.is_char_boundary(offset) {
            offset -= 1;
        }
        let before = &text[..offset];
        let line_start = before.rfind('\n').map_or(0, |i| i + 1);
        Self {
            line: before.matches('\n').count() + 1,
            column: before[line_start..].chars().count() + 1,
        }
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}:{}", self.line, self.column)
    }
}

/// What kind of problem a [`ConfigError`] describes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ErrorKind {
    /// The file could not be read.
    Io,
    /// The text is not valid TOML.
    Syntax,
    /// A key or table that the schema does not know.
    UnknownKey,
    /// A value of the wrong type or shape (e.g. a string where an integer is expected).
    WrongType,
    /// A well-typed value that fails validation (range, exclusivity, address syntax, ...).
    Invalid,
}

/// A config error.
///
/// Displays as `ORIGIN:LINE:COLUMN: KEY: MESSAGE`, for example
/// `config.toml:7:8: device.baud: expected an integer between 1200 and 4000000, found "fast"`.
/// Parts that are unknown are left out (I/O errors have no location or key; syntax errors
/// may have no key; [`crate::Config::validate`] errors have no origin or location).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct ConfigError {
    /// File name (or the name given to [`crate::parse_with_origin`]); empty if none.
    pub origin: String,
    /// Where in the text; `None` for I/O errors and for values not written in the text.
    pub location: Option<Location>,
    /// Dotted key path such as `device.baud`; `None` if the error is not about one key.
    pub key: Option<String>,
    /// Error category.
    pub kind: ErrorKind,
    /// What is wrong and what is expected, e.g. `expected an integer between 1 and 1000, found 0`.
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut prefix = false;
        if !self.origin.is_empty() {
            f.write_str(&self.origin)?;
            prefix = true;
        }
        if let Some(loc) = self.location {
            if prefix {
                f.write_str(":")?;
            }
            write!(f, "{loc}")?;
            prefix = true;
        }
        if let Some(key) = &self.key {
            if prefix {
                f.write_str(": ")?;
            }
            f.write_str(key)?;
            prefix = true;
        }
        if prefix {
            f.write_str(": ")?;
        }
        f.write_str(&self.message)
    }
}
