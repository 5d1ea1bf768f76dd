//! The control socket that `compassd status` asks: a Unix socket (mode 0660, the unit's group) on which the
//! service writes one JSON object — device and link state, calibration id and health, clients per output,
//! counters and the latency histogram — and closes.
//!
//! Read-only by construction: nothing a client sends is ever read, so nothing on it can change the service
//! or the module.

use std::path::{Path, PathBuf};
use std::time::Instant;

use tokio::io::AsyncWriteExt as _;
use tokio_util::sync::CancellationToken;

use super::server::OutputsView;
use super::unix_socket;
use super::ServeError;
use crate::status_board::StatusBoard;

/// The document served, as JSON.
pub(crate) fn document(
    board: &StatusBoard,
    outputs: &OutputsView,
    started: Instant,
) -> serde_json::Value {
    let status = board.get();
    let mut doc = serde_json::json!({
        "service": {
            "pid": std::process::id(),
            "version": env!("CARGO_PKG_VERSION"),
            "uptime_s": started.elapsed().as_secs(),
            "status": status.text(),
            "serving": status.serving(),
            "idle_reason": status.idle_reason(),
        },
        "device": status.device,
        "link": status.link,
        "link_error": status.link_error,
        "module": status.module,
        "calibration": status.calibration,
        "state_dir": status.state_dir,
        "position": status.position,
    });
    if let (Some(d), serde_json::Value::Object(o)) = (doc.as_object_mut(), outputs.report()) {
        d.extend(o);
    }
    doc
}

/// Binds `path` and serves the document to every client until `token` is cancelled; the socket file is
/// removed when the returned task ends.
pub(crate) fn start(
    path: &Path,
    board: StatusBoard,
    outputs: OutputsView,
    token: CancellationToken,
) -> Result<(PathBuf, tokio::task::JoinHandle<()>), ServeError> {
    let bound = unix_socket::bind("service.control_socket", path)?;
    let path = bound.path.clone();
    let started = Instant::now();
    let task = tokio::spawn(async move {
        let (listener, file) = bound.into_parts();
        loop {
            let accepted = tokio::select! {
                () = token.cancelled() => break,
                a = listener.accept() => a,
            };
            match accepted {
                Ok((mut stream, _)) => {
                    let mut text = document(&board, &outputs, started).to_string();
                    text.push('\n');
                    // One small write per client; a client that does not read is dropped with it.
                    tokio::spawn(async move {
                        let _ = tokio::time::timeout(
                            std::time::Duration::from_secs(5),
                            stream.write_all(text.as_bytes()),
                        )
                        .await;
                        let _ = stream.shutdown().await;
                    });
                }
                Err(e) => {
                    tracing::debug!(error = %e, "control socket: accept failed");
                    tokio::time::sleep(std::time::Duration::from_millis(100)).await;
                }
            }
        }
        drop(listener);
        drop(file);
    });
    Ok((path, task))
}
