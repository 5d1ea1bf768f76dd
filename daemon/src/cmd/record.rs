//! `compassd record`: record the module's raw stream in the format `calibrate` and `apply` read.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use compassd_host::link::DeviceEvent;
use compassd_host::transport::TransportSpec;

use super::{connect, load_config, shutdown_on_signals, DeviceOptions};
use crate::rate::sample_rate_hz;
use compassd_core::stream::{DeviceClock, RawRecorder};

/// Options of `compassd record`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct RecordOptions {
    /// The module.
    pub device: DeviceOptions,
    /// CSV to write.
    pub output: PathBuf,
    /// Stop after this many seconds of device time (until Ctrl-C when `None`).
    pub seconds: Option<f64>,
}

/// `compassd record`: the module's raw stream to CSV until Ctrl-C or `seconds` of device time.
pub(crate) async fn record(a: RecordOptions) -> anyhow::Result<()> {
    let (config, _) = load_config(&a.device)?;
    let spec = TransportSpec::from(config.device.transport());
    let shutdown = shutdown_on_signals();
    let (mut link, mut events) = connect(&spec, &config).await?;
    // Nothing is recorded from a module this compassd cannot describe (docs/protocol.md 4.4).
    let info = link.device_info_compatible().await?;
    let mut recorder = RawRecorder::create(&a.output)
        .with_context(|| format!("{}: cannot create", a.output.display()))?;
    link.start_stream(
        compassd_protocol::StreamSet::SAMPLE,
        sample_rate_hz(&config.device)?,
    )
    .await?;
    let terminal = std::io::stderr().is_terminal();
    eprintln!(
        "recording {} serial {} to {} (Ctrl-C to stop)",
        info.model_str().unwrap_or("?"),
        info.serial,
        a.output.display()
    );
    let mut clock = DeviceClock::default();
    let (mut n, mut t0) = (0u64, None);
    loop {
        let ev = tokio::select! {
            () = shutdown.cancelled() => break,
            e = events.recv() => e,
        };
        match ev {
            Some(DeviceEvent::Sample(s, _)) => {
                let t = clock.seconds(s.timestamp_us);
                let start = *t0.get_or_insert(t);
                recorder
                    .write(t, &s)
                    .with_context(|| format!("{}: cannot write", a.output.display()))?;
                n += 1;
                if terminal && n % 100 == 0 {
                    eprint!("\r{n} samples, {:.1} s", t - start);
                }
                if a.seconds.is_some_and(|limit| t - start >= limit) {
                    break;
                }
            }
            Some(DeviceEvent::Closed(why)) => {
                anyhow::bail!("the module went away after {n} samples: {why}")
            }
            None => break,
            Some(_) => {}
        }
    }
    let _ = link.stop_stream().await;
    recorder
        .flush()
        .with_context(|| format!("{}: cannot write", a.output.display()))?;
    if terminal {
        eprintln!();
    }
    eprintln!("{n} samples written to {}", a.output.display());
    Ok(())
}
