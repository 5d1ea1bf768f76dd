//! Connect, serve, reconnect — until shutdown: the port opened anew each time, with the back-off and the
//! log's summaries while the module is away, the incompatible module waited out, the session core kept
//! across links.

use std::time::{Duration, Instant};

use compassd_config::Settings;
use compassd_core::Session;
use compassd_host::link::{DeviceLink, LinkError};
use compassd_host::transport::{self, TransportSpec};
use tokio_util::sync::CancellationToken;

use super::driver::{serve_link, Context};
use super::{chain_text, AntennaRx, FieldHereRx, OutputsRx, StateDir};
use crate::notify;
use crate::repeat_log::{Occurrence, RateLimitedLog};
use crate::status_board::{LinkState, StatusBoard};

/// Connect, serve, reconnect — until `shutdown`.
// The service's parts, each handed down from `serve_heading`; a struct would only rename them.
#[allow(clippy::too_many_arguments)]
pub(super) async fn serve_device(
    transport: TransportSpec,
    settings: Settings,
    state: StateDir,
    outputs: OutputsRx,
    antenna: AntennaRx,
    here: Option<FieldHereRx>,
    board: StatusBoard,
    shutdown: CancellationToken,
) {
    // The watchdog pings while this task lives: a panic or a wedged runtime stops them, and systemd restarts us.
    let _watchdog = notify::spawn_watchdog(shutdown.child_token());
    let ctx = Context {
        gpsd_first_fix: settings.location.gpsd.map(|a| (a, Instant::now())),
        settings,
        here,
        state,
        outputs,
        antenna,
        shutdown,
        board,
    };
    serve_until_shutdown(&transport, &ctx).await;
}

/// What the back-off and the log remember between attempts.
struct Retry {
    initial: Duration,
    max: Duration,
    backoff: Duration,
    /// The incompatibility being waited out: logged once when it starts, not at every poll.
    incompatible: Option<String>,
    /// A module that stays away: the first failure in full, then a summary per service.log_repeat_s.
    absent: RateLimitedLog,
}

async fn serve_until_shutdown(transport: &TransportSpec, ctx: &Context) {
    let timing = ctx.settings.device.timing;
    let mut retry = Retry {
        initial: timing.reconnect_initial,
        max: timing.reconnect_max,
        backoff: timing.reconnect_initial,
        incompatible: None,
        absent: RateLimitedLog::new(),
    };
    // One session core for the service's life: each link starts afresh in it.
    let mut session = Session::new(ctx.settings.clone(), compassd_core::calsetup::today());
    loop {
        if ctx.shutdown.is_cancelled() {
            return;
        }
        let io = match transport::open(transport) {
            Ok(io) => io,
            Err(e) => {
                retry.log_absent(transport, &e.to_string(), None);
                if !retry.wait(ctx, e.to_string()).await {
                    return;
                }
                continue;
            }
        };
        // Opened is not answered: "connected" is said once the module answers ("streaming").
        tracing::debug!(device = %transport, "port opened");
        let seen = std::sync::Arc::new(crate::port_watch::Seen::default());
        let io: compassd_host::link::BoxedTransport =
            Box::new(crate::port_watch::Watched::new(io, seen.clone()));
        let (mut link, mut events) = DeviceLink::new(io, timing.request_timeout);
        let result = serve_link(&mut session, ctx, &mut link, &mut events).await;
        session.handle_unplugged();
        // The link's last words: its antenna estimate (a heading of a link gone is not served).
        while let Some(e) = session.poll_event() {
            if let compassd_core::session::Event::Antenna(a) = e {
                super::driver::say_antenna(&ctx.board, a);
            }
        }
        if events.dropped() > 0 {
            // The link keeps the freshest events when the service falls behind; say how many went.
            tracing::warn!(
                dropped = events.dropped(),
                "stream events dropped (oldest first) while the service lagged"
            );
        }
        // Let the port go before it is opened again (it is opened exclusively).
        link.close().await;
        let go_on = match result {
            Ok(()) => return,
            Err(e) => {
                retry
                    .after(ctx, transport, &e, seen.diagnosis(ctx.settings.device.baud))
                    .await
            }
        };
        if !go_on {
            return;
        }
    }
}

impl Retry {
    /// After a link that ended with `e` (`why`: what the port's bytes say when no module ever answered):
    /// waits as the case needs; `false` when shutdown came.
    async fn after(
        &mut self,
        ctx: &Context,
        transport: &TransportSpec,
        e: &LinkError,
        why: Option<String>,
    ) -> bool {
        if matches!(
            e,
            LinkError::Incompatible { .. }
                | LinkError::ForeignVersion { .. }
                | LinkError::RateNotSupported { .. }
        ) {
            return self.incompatible(ctx, transport, e).await;
        }
        match why {
            // Nothing at the port ever answered: not a lost module but a wrong port, baud rate or a silent
            // one. Said from what the decoder saw, with the back-off and the summaries of a module that is
            // away.
            Some(why) => {
                self.log_absent(
                    transport,
                    &format!("no module answers at the port: {why}"),
                    Some(e),
                );
                self.wait(ctx, why).await
            }
            None => self.lost(ctx, transport, e).await,
        }
    }

    /// Nothing else is sent to an incompatible module; DEVICE_INFO is polled slowly until it changes.
    async fn incompatible(
        &mut self,
        ctx: &Context,
        transport: &TransportSpec,
        e: &LinkError,
    ) -> bool {
        let text = chain_text(e);
        if self.incompatible.as_deref() != Some(text.as_str()) {
            tracing::error!(device = %transport, error = %text, retry_every_ms = self.max.as_millis() as u64, "incompatible module: waiting for another one");
            ctx.board.update(|s| {
                s.link = LinkState::Incompatible;
                s.link_error = Some(text.clone());
                s.module = None;
                s.calibration = None;
            });
            self.incompatible = Some(text);
        }
        tokio::select! {
            () = ctx.shutdown.cancelled() => false,
            () = tokio::time::sleep(self.max) => true,
        }
    }

    /// A module that had answered is gone: said once, reconnected after the initial delay.
    async fn lost(&mut self, ctx: &Context, transport: &TransportSpec, e: &LinkError) -> bool {
        let failed = self.absent.reset();
        if failed > 0 {
            tracing::debug!(
                attempts = failed,
                "attempts not logged while the module was away"
            );
        }
        self.incompatible = None;
        tracing::warn!(device = %transport, error = %e, retry_in_ms = self.initial.as_millis() as u64, "lost the module; reconnecting");
        ctx.board.update(|s| {
            s.link = LinkState::Waiting;
            s.link_error = Some(format!("lost: {e}"));
            s.module = None;
            s.calibration = None;
        });
        self.backoff = self.initial;
        tokio::select! {
            () = ctx.shutdown.cancelled() => false,
            () = tokio::time::sleep(self.backoff) => true,
        }
    }

    /// A module not there (`what`: the port's error, or what its bytes say), logged in full the first time,
    /// then summarised. `link_error` is the link's own error, which a diagnosis refines.
    fn log_absent(
        &mut self,
        transport: &TransportSpec,
        what: &str,
        link_error: Option<&LinkError>,
    ) {
        let retry_in_ms = self.backoff.as_millis() as u64;
        match (self.absent.hit(Instant::now()), link_error) {
            (Occurrence::First, None) => {
                tracing::warn!(device = %transport, error = %what, retry_in_ms, "device not available; retrying with back-off")
            }
            (Occurrence::First, Some(e)) => {
                // The link's own error ("check the cable") is what the diagnosis refines.
                tracing::debug!(device = %transport, error = %e, "link error");
                tracing::warn!(device = %transport, retry_in_ms, "{what}")
            }
            (Occurrence::Summary { repeated }, None) => {
                tracing::warn!(device = %transport, error = %what, retry_in_ms, attempts = repeated, "device still not available")
            }
            (Occurrence::Summary { repeated }, Some(_)) => {
                tracing::warn!(device = %transport, retry_in_ms, attempts = repeated, "still {what}")
            }
            (Occurrence::Quiet, _) => {
                tracing::debug!(device = %transport, error = %what, retry_in_ms, "device not available")
            }
        }
    }

    /// The board says the service waits for the module (and why); then the back-off, which only shutdown
    /// cuts short, so that the delay is the one logged, and doubles. `false` when shutdown came.
    async fn wait(&mut self, ctx: &Context, why: String) -> bool {
        ctx.board.update(|s| {
            s.link = LinkState::Waiting;
            s.link_error = Some(why);
            s.module = None;
            s.calibration = None;
        });
        let go_on = tokio::select! {
            () = ctx.shutdown.cancelled() => false,
            () = tokio::time::sleep(self.backoff) => true,
        };
        self.backoff = (self.backoff * 2).min(self.max);
        go_on
    }
}
