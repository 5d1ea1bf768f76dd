//! The device's SAMPLE rate limits, shared by the scenario checks and the device (below both).

/// Lowest SAMPLE rate STREAM_CONTROL accepts, Hz.
pub const MIN_RATE_HZ: u16 = 1;
/// Highest SAMPLE rate STREAM_CONTROL accepts, Hz (what the simulated sensors can produce).
pub const MAX_RATE_HZ: u16 = 1000;

/// The rates the simulator announces in DEVICE_INFO (protocol 1.1): every rate of the protocol's table
/// between [`MIN_RATE_HZ`] and [`MAX_RATE_HZ`]. STREAM_CONTROL refuses any other with INVALID_ARGUMENT.
pub(crate) fn supported_rates() -> compassd_protocol::RateSet {
    let rates: Vec<u16> = compassd_protocol::RATE_TABLE_HZ
        .into_iter()
        .filter(|hz| (MIN_RATE_HZ..=MAX_RATE_HZ).contains(hz))
        .collect();
    compassd_protocol::RateSet::from_hz(&rates)
}
