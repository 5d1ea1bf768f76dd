//! `compassd run`: the heading service.

use std::net::SocketAddr;
use std::path::PathBuf;

use compassd_host::transport::TransportSpec;

use super::{load_config, DeviceOptions};
use crate::service::{serve_heading_with, Overrides};

/// Options of `compassd run` (each output given here overrides the configuration's).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct RunOptions {
    /// The module.
    pub device: DeviceOptions,
    /// NMEA 0183 over TCP.
    pub nmea_tcp: Option<SocketAddr>,
    /// NMEA 0183 over UDP to this address.
    pub nmea_udp: Option<SocketAddr>,
    /// JSON lines over TCP.
    pub json_tcp: Option<SocketAddr>,
    /// Where the vehicle is (overrides `[location]`).
    pub location: RunLocation,
    /// State directory (calibration history).
    pub state_dir: Option<PathBuf>,
}

/// `--lat/--lon`, `--alt-m` and `--declination-deg` of `compassd run`, checked against the config's ranges.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct RunLocation {
    /// Latitude and longitude, degrees.
    pub position: Option<(f64, f64)>,
    /// Altitude, metres.
    pub altitude_m: Option<f64>,
    /// Declination, degrees east.
    pub declination_deg: Option<f64>,
}

/// `compassd run`: the heading service until SIGINT or SIGTERM.
pub(crate) async fn run_service(a: RunOptions) -> anyhow::Result<()> {
    // First of all: a SIGTERM while starting ends the service in order too, within the unit's stop timeout.
    let shutdown = crate::signals::shutdown_on_signals(Some(crate::signals::STOP_GRACE));
    let (mut config, path) = load_config(&a.device)?;
    apply_options(&a, &mut config);
    config.validate()?;
    let settings = compassd_config::Settings::new(&config)?;
    crate::logging::set_format(settings.service.log_format);
    // (The outputs warn of a listener beyond loopback whenever they start: here, and at a reload that
    // restarts them.)
    let spec = TransportSpec::from(settings.device.transport);
    // A reload (SIGHUP) reads the file again and puts the command line back over it.
    let overrides: Overrides = {
        let a = a.clone();
        std::sync::Arc::new(move |c: &mut compassd_config::Config| {
            apply_device(&a.device, c);
            apply_options(&a, c);
        })
    };
    serve_heading_with(spec, config, path, Some(overrides), shutdown).await?;
    Ok(())
}

/// `--port`/`--hid` over the configuration, as [`load_config`] applies them at start.
fn apply_device(d: &DeviceOptions, config: &mut compassd_config::Config) {
    if let Some(port) = &d.port {
        config.device.port = Some(port.clone());
        config.device.hid = None;
    }
    if let Some(id) = d.hid {
        config.device.hid = Some(id);
        config.device.port = None;
    }
}

/// The command line over the configuration: each option given replaces the config's key.
fn apply_options(a: &RunOptions, config: &mut compassd_config::Config) {
    if a.nmea_tcp.is_some() {
        config.output.nmea_tcp = a.nmea_tcp;
    }
    if a.nmea_udp.is_some() {
        config.output.nmea_udp = a.nmea_udp;
    }
    if a.json_tcp.is_some() {
        config.output.json_tcp = a.json_tcp;
    }
    if let Some(d) = &a.state_dir {
        config.service.state_dir = d.clone();
    }
    if let Some((lat, lon)) = a.location.position {
        config.location.latitude_deg = Some(lat);
        config.location.longitude_deg = Some(lon);
    }
    if let Some(alt) = a.location.altitude_m {
        config.location.altitude_m = alt;
    }
    if a.location.declination_deg.is_some() {
        config.location.declination_deg = a.location.declination_deg;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn location_options_mirror_the_config_keys() {
        let mut config = compassd_config::Config::default();
        config.location.declination_deg = Some(1.0);
        let a = RunOptions {
            device: DeviceOptions::default(),
            nmea_tcp: None,
            nmea_udp: None,
            json_tcp: None,
            location: RunLocation {
                position: Some((52.37, 4.9)),
                altitude_m: Some(12.0),
                declination_deg: None,
            },
            state_dir: None,
        };
        apply_options(&a, &mut config);
        assert_eq!(config.location.position(), Some((52.37, 4.9, 12.0)));
        assert_eq!(
            config.location.declination_deg,
            Some(1.0),
            "not given: the config's"
        );
        let a = RunOptions {
            location: RunLocation {
                declination_deg: Some(-3.5),
                ..RunLocation::default()
            },
            ..a
        };
        apply_options(&a, &mut config);
        assert_eq!(config.location.declination_deg, Some(-3.5));
        assert!(config.validate().is_ok());
    }
}
