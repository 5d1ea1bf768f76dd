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

/// Where the control socket is, in the order it is looked for, when `service.control_socket` is left at its
/// default ([`compassd_config::DEFAULT_CONTROL_SOCKET`]): `$RUNTIME_DIRECTORY` (systemd's
/// `RuntimeDirectory=`), the default `/run/compassd` itself, `$XDG_RUNTIME_DIR/compassd` (run by hand in a
/// login session), then the state directory. Another configured path is the only place; `None` (disabled)
/// is none. The service binds the first it can use, `compassd status` asks the first that exists.
pub(crate) fn socket_candidates(configured: Option<&Path>, state_dir: &Path) -> Vec<PathBuf> {
    const NAME: &str = "control.sock";
    let Some(configured) = configured else {
        return Vec::new();
    };
    if configured != Path::new(compassd_config::DEFAULT_CONTROL_SOCKET) {
        return vec![configured.to_owned()];
    }
    let env_dir = |name: &str| {
        std::env::var_os(name)
            .filter(|v| !v.is_empty())
            // systemd lists several directories separated by ':' when the unit names several.
            .and_then(|v| {
                v.to_str()
                    .and_then(|v| v.split(':').next())
                    .map(PathBuf::from)
            })
    };
    let mut out = Vec::new();
    if let Some(d) = env_dir("RUNTIME_DIRECTORY") {
        out.push(d.join(NAME));
    }
    out.push(configured.to_owned());
    if let Some(d) = env_dir("XDG_RUNTIME_DIR") {
        out.push(d.join("compassd").join(NAME));
    }
    out.push(state_dir.join(NAME));
    out.dedup();
    out
}

/// The first candidate whose directory exists or can be made (private to the user: mode 0700), for the
/// service to bind; the default `/run/compassd` only when it exists (systemd makes it).
pub(crate) fn socket_to_bind(candidates: &[PathBuf]) -> Option<PathBuf> {
    use std::os::unix::fs::DirBuilderExt as _;
    let default = Path::new(compassd_config::DEFAULT_CONTROL_SOCKET);
    candidates.iter().find_map(|c| {
        let dir = c.parent()?;
        if dir.is_dir() {
            return Some(c.clone());
        }
        if candidates.len() > 1 && c == default {
            return None;
        }
        std::fs::DirBuilder::new()
            .recursive(true)
            .mode(0o700)
            .create(dir)
            .ok()
            .map(|()| c.clone())
    })
}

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
        "true_heading_warning": status.true_heading_warning,
        "heading": status.heading,
        "antenna": status.antenna,
        "antenna_declared_m": status.antenna_declared_m,
        "course_mismatch": status.course_mismatch,
    });
    if let (Some(d), serde_json::Value::Object(o)) = (doc.as_object_mut(), outputs.report()) {
        d.extend(o);
    }
    doc
}

/// Binds `path` and serves the document to every client until `token` is cancelled (the outputs as they are
/// now, the uptime from `started`, the service's start); the socket file is removed when the returned task ends.
pub(crate) fn start(
    path: &Path,
    board: StatusBoard,
    outputs: tokio::sync::watch::Receiver<std::sync::Arc<super::Outputs>>,
    started: Instant,
    token: CancellationToken,
) -> Result<(PathBuf, tokio::task::JoinHandle<()>), ServeError> {
    let bound = unix_socket::bind("service.control_socket", path)?;
    let path = bound.path.clone();
    let task = tokio::spawn(async move {
        let (listener, file) = bound.into_parts();
        loop {
            let accepted = tokio::select! {
                () = token.cancelled() => break,
                a = listener.accept() => a,
            };
            match accepted {
                Ok((mut stream, _)) => {
                    let view = outputs.borrow().view();
                    let mut text = document(&board, &view, started).to_string();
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
