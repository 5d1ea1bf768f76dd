//! compassd protocol crate.
