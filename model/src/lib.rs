//! compassd model crate.
