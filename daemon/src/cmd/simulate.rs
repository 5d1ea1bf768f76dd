//! `compassd simulate`: the module simulator on a pseudo-terminal.

use compassd_sim::{simulate_command, SimulateOptions};

use super::shutdown_on_signals;

/// `compassd simulate`: the simulator crate's command, stopped by SIGINT or SIGTERM.
pub(crate) async fn simulate(opts: SimulateOptions) -> anyhow::Result<()> {
    let shutdown = shutdown_on_signals();
    simulate_command(opts, shutdown).await?;
    Ok(())
}
