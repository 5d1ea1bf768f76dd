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
