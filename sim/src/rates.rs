//! The device's SAMPLE rate limits, shared by the scenario checks and the device (below both).

/// Lowest SAMPLE rate STREAM_CONTROL accepts, Hz.
pub const MIN_RATE_HZ: u16 = 1;
/// Highest SAMPLE rate STREAM_CONTROL accepts, Hz (what the simulated sensors can produce).
pub const MAX_RATE_HZ: u16 = 1000;
