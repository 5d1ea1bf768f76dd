//! `compassd run`: the heading service.

use std::net::SocketAddr;
use std::path::PathBuf;

use compassd_host::transport::TransportSpec;

use super::{load_config, shutdown_on_signals, DeviceOptions};
use crate::service::serve_heading;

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
    /// State directory (calibration history).
    pub state_dir: Option<PathBuf>,
}

/// `compassd run`: the heading service until SIGINT or SIGTERM.
pub(crate) async fn run_service(a: RunOptions) -> anyhow::Result<()> {
    let (mut config, path) = load_config(&a.device)?;
    if a.nmea_tcp.is_some() {
        config.output.nmea_tcp = a.nmea_tcp;
    }
    if a.nmea_udp.is_some() {
        config.output.nmea_udp = a.nmea_udp;
    }
    if a.json_tcp.is_some() {
        config.output.json_tcp = a.json_tcp;
    }
    if let Some(d) = a.state_dir {
        config.service.state_dir = d;
    }
    config.validate()?;
    for (name, addr) in config.output.non_loopback_listeners() {
        tracing::warn!(output = name, %addr, "listening beyond loopback, as configured");
    }
    let spec = TransportSpec::from(config.device.transport());
    let shutdown = shutdown_on_signals();
    serve_heading(spec, config, path, shutdown).await?;
    Ok(())
}
