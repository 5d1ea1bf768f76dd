//! What a configuration key accepts, shared by the schema (which declares it per key) and the checks (below
//! both: it knows neither).

use std::net::SocketAddr;
use std::path::PathBuf;

/// What a key accepts; displays as the words an error says it expected ("an integer between 1 and 1000").
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rule {
    /// A table (`[name]`).
    Table,
    /// An integer in `min..=max`.
    Int {
        /// The lowest value accepted.
        min: i64,
        /// The highest value accepted.
        max: i64,
    },
    /// A number (integer or float) in `min..=max`.
    Float {
        /// The lowest value accepted.
        min: f64,
        /// The highest value accepted.
        max: f64,
    },
    /// Anything else, described in words.
    Text(&'static str),
}

impl std::fmt::Display for Rule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Rule::Table => f.write_str("a table"),
            Rule::Int { min, max } => write!(f, "an integer between {min} and {max}"),
            Rule::Float { min, max } => write!(f, "a number between {min} and {max}"),
            Rule::Text(text) => f.write_str(text),
        }
    }
}

/// A numeric key's value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Number {
    /// An integer key's value.
    Int(i128),
    /// A float key's value.
    Float(f64),
}

impl std::fmt::Display for Number {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Number::Int(v) => v.fmt(f),
            Number::Float(v) => v.fmt(f),
        }
    }
}

/// A key's value as a [`Number`], when it is one.
pub(crate) trait AsNumber {
    fn number(&self) -> Option<Number> {
        None
    }
}

macro_rules! int_number {
    ($($t:ty),*) => {
        $(impl AsNumber for $t {
            fn number(&self) -> Option<Number> {
                i128::try_from(*self).ok().map(Number::Int)
            }
        })*
    };
}
int_number!(u32, u64, usize);

impl AsNumber for f64 {
    fn number(&self) -> Option<Number> {
        Some(Number::Float(*self))
    }
}

impl AsNumber for Option<f64> {
    fn number(&self) -> Option<Number> {
        self.map(Number::Float)
    }
}

impl AsNumber for bool {}
impl AsNumber for String {}
impl AsNumber for PathBuf {}
impl AsNumber for Option<PathBuf> {}
impl AsNumber for Option<SocketAddr> {}
