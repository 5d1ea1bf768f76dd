//! SIGINT and SIGTERM end the process within the unit's stop timeout, whatever else happens.
//!
//! The first signal cancels the shutdown token *before* anything is logged (a log write is the one thing that
//! can go wrong on the way: stderr may be a closed pipe). For the service, a thread outside the runtime then
//! gives the orderly shutdown [`STOP_GRACE`]; past it, or at a second signal, the process exits at once.
//! Commands that may be writing the module's flash (`--calibrate`) get no deadline: only a second signal
//! cuts their write-back short.

use std::time::Duration;

use tokio_util::sync::CancellationToken;

/// Time the orderly shutdown gets: less than the unit's `TimeoutStopSec=10s`, so systemd never has to
/// SIGKILL.
pub(crate) const STOP_GRACE: Duration = Duration::from_secs(8);

/// A token cancelled by SIGINT or SIGTERM; a second one, or `grace` (when given) after the first, exits.
pub(crate) fn shutdown_on_signals(grace: Option<Duration>) -> CancellationToken {
    use tokio::signal::unix::{signal, SignalKind};
    let token = CancellationToken::new();
    // Installed here, before the caller starts anything: a SIGTERM during start-up is handled too.
    let (Ok(mut term), Ok(mut int)) = (
        signal(SignalKind::terminate()),
        signal(SignalKind::interrupt()),
    ) else {
        tracing::error!(
            "cannot install the SIGTERM/SIGINT handlers; stop the service with SIGKILL"
        );
        return token;
    };
    let t = token.clone();
    tokio::spawn(async move {
        let name = tokio::select! {
            _ = term.recv() => "SIGTERM",
            _ = int.recv() => "SIGINT",
        };
        t.cancel();
        if let Some(grace) = grace {
            std::thread::spawn(move || {
                std::thread::sleep(grace);
                // The orderly shutdown is stuck: end the process all the same.
                std::process::exit(i32::from(crate::exit::SOFTWARE));
            });
        }
        tracing::info!("{name}: shutting down");
        tokio::select! {
            _ = term.recv() => {}
            _ = int.recv() => {}
        }
        // A second signal: the user (or systemd) does not want to wait.
        std::process::exit(i32::from(crate::exit::SOFTWARE));
    });
    token
}
