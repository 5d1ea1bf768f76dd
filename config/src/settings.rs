//! The configuration's second stage (ripgrep's LowArgs → HiArgs): the file, with the command line's
//! overrides already applied to it, becomes one validated, typed value once, at start and at each reload.
//! Durations are [`Duration`]s, counts are `usize`, the sample rate is the protocol's `u16`: a key reaches its
//! user in two hops (file → [`Settings`] → user), and nothing downstream converts or clamps again.

use std::time::Duration;

use thiserror::Error;

use crate::schema::{Config, DeviceConfig, HealthConfig, HealthMode, ServiceConfig};

/// `device.sample_rate_hz` does not fit the protocol's rate field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
#[error("device.sample_rate_hz = {0} is not a rate the module accepts: give 1 to 1000 Hz")]
pub struct RateError(pub u32);

/// The validated settings of a configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    /// `[device]`'s timing and rate.
    pub device: DeviceSettings,
    /// `[health]`.
    pub health: HealthPolicy,
    /// `[service]`'s timing.
    pub service: ServiceSettings,
}

impl Settings {
    /// The settings of `config` (already checked by [`crate::parse`]'s rules).
    ///
    /// # Errors
    /// A sample rate the protocol cannot carry.
    pub fn new(config: &Config) -> Result<Self, RateError> {
        Ok(Self {
            device: DeviceSettings::new(&config.device)?,
            health: HealthPolicy::new(&config.health),
            service: ServiceSettings::new(&config.service),
        })
    }
}

/// `[device]`: the sample rate as the protocol carries it and the link's timing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceSettings {
    /// `sample_rate_hz`, 1 ..= 1000 Hz.
    pub sample_rate_hz: u16,
    /// The link's timing.
    pub timing: LinkTiming,
}

impl DeviceSettings {
    /// The settings of a `[device]` table.
    ///
    /// # Errors
    /// A sample rate the protocol cannot carry (the file's rule allows 1 ..= 1000 Hz; this refuses rather than
    /// clamps).
    pub fn new(d: &DeviceConfig) -> Result<Self, RateError> {
        let sample_rate_hz = u16::try_from(d.sample_rate_hz)
            .ok()
            .filter(|r| *r >= 1)
            .ok_or(RateError(d.sample_rate_hz))?;
        Ok(Self {
            sample_rate_hz,
            timing: LinkTiming::new(d),
        })
    }
}

/// `[device]`'s timing of the link to the module.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinkTiming {
    /// `reconnect_initial_ms`: the first reconnect delay.
    pub reconnect_initial: Duration,
    /// `reconnect_max_ms`: the reconnect delay's upper bound (never below the first).
    pub reconnect_max: Duration,
    /// `request_timeout_ms`: one request/response exchange.
    pub request_timeout: Duration,
}

impl LinkTiming {
    /// The timing of a `[device]` table.
    pub fn new(d: &DeviceConfig) -> Self {
        // The rules keep these at 10 ms or more; the floor stands for a Config built in code.
        let ms = |v: u64| Duration::from_millis(v.max(10));
        Self {
            reconnect_initial: ms(d.reconnect_initial_ms),
            reconnect_max: ms(d.reconnect_max_ms.max(d.reconnect_initial_ms)),
            request_timeout: ms(d.request_timeout_ms),
        }
    }
}

/// `[health]`, typed: what the health monitor and the service's automatic writes use.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HealthPolicy {
    /// `mode`.
    pub mode: HealthMode,
    /// `field_residual_warn_pct`, % of the field.
    pub field_residual_warn_pct: f64,
    /// `dip_warn_deg`, degrees.
    pub dip_warn_deg: f64,
    /// `bridge_offset_drift_warn_counts`, counts.
    pub offset_warn_counts: f64,
    /// `confirm_poses`, at least 1.
    pub confirm_poses: usize,
    /// `confirm_s`.
    pub confirm: Duration,
    /// `persist_s`.
    pub persist: Duration,
    /// `min_interval_s`: the least time between two automatic writes (a recalibration, a learnt heading
    /// offset).
    pub min_interval: Duration,
}

impl HealthPolicy {
    /// The policy of a `[health]` table.
    pub fn new(h: &HealthConfig) -> Self {
        let secs = |v: f64| Duration::try_from_secs_f64(v.max(0.0)).unwrap_or(Duration::MAX);
        Self {
            mode: h.mode,
            field_residual_warn_pct: h.field_residual_warn_pct,
            dip_warn_deg: h.dip_warn_deg,
            offset_warn_counts: f64::from(h.bridge_offset_drift_warn_counts),
            confirm_poses: usize::try_from(h.confirm_poses).unwrap_or(1).max(1),
            confirm: secs(h.confirm_s),
            persist: secs(h.persist_s),
            min_interval: secs(h.min_interval_s),
        }
    }
}

/// `[service]`'s timing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServiceSettings {
    /// `log_repeat_s`: a repeating warning is summarised at most once per this.
    pub log_repeat: Duration,
}

impl ServiceSettings {
    /// The settings of a `[service]` table.
    pub fn new(s: &ServiceConfig) -> Self {
        Self {
            log_repeat: Duration::from_secs(s.log_repeat_s),
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn the_defaults_become_typed_settings() {
        let s = Settings::new(&Config::default()).unwrap();
        assert_eq!(s.device.sample_rate_hz, 100);
        assert_eq!(
            s.device.timing.reconnect_initial,
            Duration::from_millis(250)
        );
        assert_eq!(s.device.timing.reconnect_max, Duration::from_secs(5));
        assert_eq!(s.device.timing.request_timeout, Duration::from_millis(500));
        assert_eq!(s.health.confirm_poses, 3);
        assert_eq!(s.health.confirm, Duration::from_secs(10));
        assert_eq!(s.health.persist, Duration::from_secs(60));
        assert_eq!(s.health.min_interval, Duration::from_secs(3600));
        assert_eq!(s.service.log_repeat, Duration::from_secs(60));
    }

    #[test]
    fn a_rate_the_protocol_cannot_carry_is_refused_not_clamped() {
        let mut c = Config::default();
        c.device.sample_rate_hz = 70_000;
        assert_eq!(Settings::new(&c), Err(RateError(70_000)));
        c.device.sample_rate_hz = 0;
        assert_eq!(Settings::new(&c), Err(RateError(0)));
    }

    #[test]
    fn a_reconnect_bound_below_the_first_delay_is_the_first_delay() {
        let mut c = Config::default();
        c.device.reconnect_initial_ms = 2000;
        c.device.reconnect_max_ms = 500;
        assert_eq!(
            LinkTiming::new(&c.device).reconnect_max,
            Duration::from_secs(2)
        );
    }
}
