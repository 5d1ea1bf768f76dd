//! Config errors with file, line, column and key.

use std::fmt;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use crate::rule::{Number, Rule};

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
/// Displays as `ORIGIN:LINE:COLUMN: KEY: PROBLEM`, for example
/// `config.toml:7:8: device.baud: expected an integer between 1200 and 4000000, found "fast"`.
/// Parts that are unknown are left out (I/O errors have no location or key; syntax errors
/// may have no key; [`crate::Config::validate`] errors have no origin or location).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub struct ConfigError {
    /// File name (or the name given to [`crate::parse_with_origin`]); `None` for [`crate::Config::validate`].
    pub origin: Option<PathBuf>,
    /// Where in the text; `None` for I/O errors and for values not written in the text.
    pub location: Option<Location>,
    /// Dotted key path such as `device.baud`; `None` if the error is not about one key.
    pub key: Option<String>,
    /// Error category.
    pub kind: ErrorKind,
    /// What is wrong and what is expected, e.g. `expected an integer between 1 and 1000, found 0` (boxed: a
    /// `Result` carrying it stays small).
    pub problem: Box<Problem>,
}

/// What is wrong with a configuration, and what it should be.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Problem {
    /// The file could not be read.
    #[error("cannot read config file: {0}")]
    Unreadable(IoFailure),
    /// The text is not TOML (the TOML parser's words).
    #[error("{}", .0.message())]
    Syntax(toml::de::Error),
    /// A key (or, at the top level, a table) the schema does not know.
    #[error(
        "unknown {} `{name}`, expected one of {}",
        if *.top_level { "table" } else { "key" },
        .expected.iter().map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", ")
    )]
    UnknownKey {
        /// The key as written.
        name: String,
        /// Whether it is a table at the top level.
        top_level: bool,
        /// The keys valid there.
        expected: Vec<&'static str>,
    },
    /// A value that is not what its key accepts.
    #[error("expected {expected}, found {found}")]
    Expected {
        /// What the key accepts.
        expected: Rule,
        /// The value as written (shortened), or its kind ("a table").
        found: String,
    },
    /// A value that does not fit the schema's types, in the TOML deserializer's words (where no key's rule says
    /// more).
    #[error("{}", .0.message())]
    Mistyped(toml::de::Error),
    /// Two keys of which only one may be set.
    #[error("`{first}` and `{second}` are mutually exclusive; set only one")]
    Exclusive {
        /// One key.
        first: &'static str,
        /// The other.
        second: &'static str,
    },
    /// A key set without the one it needs.
    #[error("`{missing}` must be set together with `{set}`")]
    Together {
        /// The key that is set.
        set: &'static str,
        /// The key that is not.
        missing: &'static str,
    },
    /// A value below the one of another key that it may not be less than.
    #[error("expected a value not less than {other} ({bound}), found {found}")]
    NotLessThan {
        /// The other key.
        other: &'static str,
        /// Its value.
        bound: Number,
        /// This key's value.
        found: Number,
    },
    /// A value above the one of another key that it may not exceed.
    #[error("expected a value not greater than {other} ({bound}), found {found}")]
    NotGreaterThan {
        /// The other key.
        other: &'static str,
        /// Its value.
        bound: Number,
        /// This key's value.
        found: Number,
    },
    /// Two listeners on the same address and port.
    #[error("\"{addr}\" conflicts with {other} (\"{other_addr}\"); use a different port")]
    SameListener {
        /// This key's address.
        addr: SocketAddr,
        /// The other key.
        other: &'static str,
        /// Its address.
        other_addr: SocketAddr,
    },
}

/// An I/O error that can be cloned and compared (by kind, OS code and text), so [`ConfigError`] can.
#[derive(Debug, Clone)]
pub struct IoFailure(pub Arc<std::io::Error>);

impl PartialEq for IoFailure {
    fn eq(&self, other: &Self) -> bool {
        self.0.kind() == other.0.kind()
            && self.0.raw_os_error() == other.0.raw_os_error()
            && self.0.to_string() == other.0.to_string()
    }
}

impl fmt::Display for IoFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.0.fmt(f)
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut prefix = false;
        if let Some(origin) = &self.origin {
            write!(f, "{}", origin.display())?;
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
        write!(f, "{}", self.problem)
    }
}
