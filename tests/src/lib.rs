//! Integration tests of compassd over a virtual serial port.

pub mod soak;
