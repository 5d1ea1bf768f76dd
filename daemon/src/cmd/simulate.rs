//! `compassd simulate`: the module simulator on a pseudo-terminal, and with `--gnss-link` the travelling
//! vehicle's GNSS receiver on a second one.

use std::path::PathBuf;

use anyhow::Context;
use compassd_sim::{run_gnss_link, simulate_command, Scenario, SimulateOptions};

use super::shutdown_on_signals;

/// `compassd simulate`: the simulator crate's command, stopped by SIGINT or SIGTERM; the GNSS link beside it
/// when asked for (the same scenario and seed, so its fixes follow the simulated vehicle).
pub(crate) async fn simulate(
    opts: SimulateOptions,
    gnss_link: Option<PathBuf>,
) -> anyhow::Result<()> {
    let shutdown = shutdown_on_signals();
    let gnss = match gnss_link {
        Some(link) => {
            let scenario = match &opts.scenario {
                Some(p) => Scenario::load(p)?,
                None => Scenario::default(),
            };
            // The seed rule of `simulate_command`.
            let seed = opts.seed.or(scenario.seed).unwrap_or(1);
            let (speed, token) = (opts.speed, shutdown.clone());
            if scenario.travel.is_none() {
                return Err(compassd_sim::SimError::NoTravel.into());
            }
            if let Some(w) = gnss_speed_warning(speed) {
                eprintln!("{w}");
            }
            Some(tokio::spawn(async move {
                run_gnss_link(&scenario, seed, speed, &link, token)
                    .await
                    .with_context(|| format!("GNSS link {}", link.display()))
            }))
        }
        None => None,
    };
    let result = simulate_command(opts, shutdown.clone()).await;
    shutdown.cancel();
    if let Some(task) = gnss {
        task.await.context("the GNSS link task failed")??;
    }
    result?;
    Ok(())
}

/// What a GNSS link faster than wall time does to a host that reads it: the receiver's UTC is the simulator's
/// start plus device time, but compassd maps a fix to the module's clock at the host's rate (a real module runs
/// in real time), so at `--speed` 4 a fix lands 3× its age late and fixes fall after the recording's end.
fn gnss_speed_warning(speed: f64) -> Option<String> {
    ((speed - 1.0).abs() > 1e-9).then(|| {
        format!(
            "warning: --gnss-link at --speed {speed}: the receiver's UTC runs {speed}× wall time, and compassd \
             (through gpsd) maps a fix to the module's clock at wall time, so `record` and the service put its \
             fixes at the wrong samples; use --speed 1 for a recording or a service run aided by this GNSS"
        )
    })
}

#[cfg(test)]
mod tests {
    use super::gnss_speed_warning;

    #[test]
    fn a_gnss_link_faster_than_wall_time_is_warned_about() {
        assert!(gnss_speed_warning(1.0).is_none());
        let w = gnss_speed_warning(4.0).expect("a warning at --speed 4");
        assert!(w.contains("--speed 4") && w.contains("--speed 1"), "{w}");
    }
}
