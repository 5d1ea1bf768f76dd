//! The device's sample rate, converted once from the configuration to what the protocol carries.

use compassd_config::DeviceConfig;
use thiserror::Error;

/// `device.sample_rate_hz` does not fit the protocol's rate field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
#[error("device.sample_rate_hz = {0} is not a rate the module accepts: give 1 to 1000 Hz")]
pub struct RateError(pub u32);

/// The configured SAMPLE rate as the protocol's `u16` (the configuration validates 1 ..= 1000 Hz; this is
/// the one place the conversion happens, and it refuses rather than clamps).
pub(crate) fn sample_rate_hz(device: &DeviceConfig) -> Result<u16, RateError> {
    u16::try_from(device.sample_rate_hz)
        .ok()
        .filter(|r| *r >= 1)
        .ok_or(RateError(device.sample_rate_hz))
}
