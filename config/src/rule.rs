//! What a configuration key accepts, shared by the schema (which declares it per key) and the checks (below
//! both: it knows neither).

use std::net::SocketAddr;
use std::path::PathBuf;

/// What a key accepts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Rule {
    /// A table (`[name]`).
    Table,
    /// An integer in `min..=max`.
    Int { min: i64, max: i64 },
    /// A number (integer or float) in `min..=max`.
    Float { min: f64, max: f64 },
    /// Anything else, described in words.
    Text(&'static str),
}

impl Rule {
    pub(crate) fn describe(&self) -> String {
        match self {
            Rule::Table => "a table".to_owned(),
            Rule::Int { min, max } => format!("an integer between {min} and {max}"),
            Rule::Float { min, max } => format!("a number between {min} and {max}"),
            Rule::Text(text) => (*text).to_owned(),
        }
    }
}

/// A value the range rules check.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Number {
    /// An integer key's value.
    Int(i128),
    /// A float key's value.
    Float(f64),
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
