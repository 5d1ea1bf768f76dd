//! compassd config crate.
