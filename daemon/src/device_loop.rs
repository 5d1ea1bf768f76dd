//! The one device event loop: the link's events (and a handler's own inputs, gpsd's fixes) pumped into a
//! handler until it is done, the link closes or shutdown comes. `run` (the service), `--calibrate` and
//! `--calibrate --vehicle` are each a [`DeviceHandler`].

use std::future::Future;

use compassd_host::link::{CloseCause, DeviceEvent, DeviceLink, EventReceiver, LinkError};
use tokio_util::sync::CancellationToken;

/// Whether the loop goes on.
pub(crate) enum Flow<T> {
    /// Next event.
    Go,
    /// The handler is done, with its result.
    Done(T),
}

/// What the device loop feeds (see the module's text).
pub(crate) trait DeviceHandler {
    /// What a handler that is done gives.
    type Done: Send;
    /// Why it stopped otherwise.
    type Error: From<LinkError> + Send;
    /// An input of the handler's own besides the link's events.
    type Side;

    /// The next input of the handler's own; pending for ever when it has none.
    fn side(&mut self) -> impl Future<Output = Self::Side> + Send {
        std::future::pending()
    }

    /// One event from the link (not `Closed`: the loop ends with [`DeviceHandler::closed`]).
    fn on_event(
        &mut self,
        link: &mut DeviceLink,
        event: DeviceEvent,
    ) -> impl Future<Output = Result<Flow<Self::Done>, Self::Error>> + Send;

    /// One input of the handler's own.
    fn on_side(
        &mut self,
        link: &mut DeviceLink,
        side: Self::Side,
    ) -> impl Future<Output = Result<Flow<Self::Done>, Self::Error>> + Send {
        let _ = (link, side);
        std::future::ready(Ok(Flow::Go))
    }

    /// Shutdown came: stop the stream, and what to return.
    fn cancelled(
        &mut self,
        link: &mut DeviceLink,
    ) -> impl Future<Output = Result<Self::Done, Self::Error>> + Send;

    /// The link closed for `why`.
    fn closed(&mut self, why: CloseCause) -> Self::Error {
        LinkError::Closed(why).into()
    }
}

enum Next<S> {
    Shutdown,
    Event(Option<DeviceEvent>),
    Side(S),
}

/// Pumps `events` (and the handler's own inputs) into `handler` until it is done, the link closes or
/// `shutdown` is cancelled.
pub(crate) async fn run<H: DeviceHandler>(
    link: &mut DeviceLink,
    events: &mut EventReceiver,
    shutdown: &CancellationToken,
    handler: &mut H,
) -> Result<H::Done, H::Error> {
    loop {
        let next = tokio::select! {
            () = shutdown.cancelled() => Next::Shutdown,
            e = events.recv() => Next::Event(e),
            s = handler.side() => Next::Side(s),
        };
        let flow = match next {
            Next::Shutdown => return handler.cancelled(link).await,
            Next::Event(None) => return Err(handler.closed(CloseCause::DriverStopped)),
            Next::Event(Some(DeviceEvent::Closed(why))) => return Err(handler.closed(why)),
            Next::Event(Some(e)) => handler.on_event(link, e).await?,
            Next::Side(s) => handler.on_side(link, s).await?,
        };
        if let Flow::Done(done) = flow {
            return Ok(done);
        }
    }
}
