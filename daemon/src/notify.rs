//! systemd service notifications (`sd_notify(3)`) through the `sd-notify` crate.
//!
//! Every function is a no-op returning `Ok(())` when `$NOTIFY_SOCKET` is unset (not run by systemd with
//! `Type=notify`). The protocol is checked end to end by the integration tests, which bind the notification
//! socket and read what a running `compassd run` sends.

use std::io;
use std::time::Duration;

use sd_notify::NotifyState;
use tokio_util::sync::{CancellationToken, DropGuard};

/// `STATUS=` text on one line: systemd takes a newline as the end of the assignment.
fn one_line(text: &str) -> String {
    text.replace(['\n', '\r'], " ")
}

/// `READY=1` with the status text.
pub(crate) fn ready(status_text: &str) -> io::Result<()> {
    let text = one_line(status_text);
    sd_notify::notify(&[NotifyState::Ready, NotifyState::Status(&text)])
}

/// `STATUS=<text>`.
pub(crate) fn status(text: &str) -> io::Result<()> {
    let text = one_line(text);
    sd_notify::notify(&[NotifyState::Status(&text)])
}

/// `WATCHDOG=1`.
pub(crate) fn watchdog() -> io::Result<()> {
    sd_notify::notify(&[NotifyState::Watchdog])
}

/// `STOPPING=1`.
pub(crate) fn stopping() -> io::Result<()> {
    sd_notify::notify(&[NotifyState::Stopping])
}

/// `RELOADING=1` with `MONOTONIC_USEC=` (what `Type=notify-reload` requires).
pub(crate) fn reloading() -> io::Result<()> {
    sd_notify::notify(&[NotifyState::Reloading, NotifyState::monotonic_usec_now()?])
}

/// How often to send `WATCHDOG=1`: half of `$WATCHDOG_USEC`, or `None` when the watchdog is off or meant for
/// another process (`$WATCHDOG_PID` set and not ours).
pub(crate) fn watchdog_interval() -> Option<Duration> {
    sd_notify::watchdog_enabled()
        .filter(|d| !d.is_zero())
        .map(|d| d / 2)
}

/// Pings `WATCHDOG=1` every [`watchdog_interval`] from a task of its own until the guard is dropped (or
/// `token` cancelled); nothing when the watchdog is off. The pings come from the runtime's liveness, not from
/// the module: a service that waits for an unplugged module is alive.
pub(crate) fn spawn_watchdog(token: CancellationToken) -> DropGuard {
    if let Some(every) = watchdog_interval() {
        let t = token.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tokio::select! {
                    () = t.cancelled() => return,
                    _ = tick.tick() => { let _ = watchdog(); }
                }
            }
        });
    }
    token.drop_guard()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_text_stays_on_one_line() {
        assert_eq!(one_line("calibrating\nstep 2\r"), "calibrating step 2 ");
    }
}
