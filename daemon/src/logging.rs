//! Where the log goes, and how.
//!
//! * Under systemd (`$JOURNAL_STREAM` names our stderr) events go to journald's native protocol with their
//!   priority (error 3, warn 4, info 5, debug 6, trace 7) and their fields, and no timestamp of ours: the
//!   journal has its own.
//! * Otherwise text on stderr (colours only on a terminal), or one JSON object per line with
//!   `service.log_format = "json"`.
//!
//! A log that cannot be written (stderr a closed pipe: `compassd run 2>&1 | head`) is dropped without a
//! word: nothing may fail, block or panic because of it, the shutdown on SIGTERM least of all.

use std::io::{self, IsTerminal as _, Write};
use std::os::unix::fs::MetadataExt as _;
use std::sync::OnceLock;

use compassd_config::LogFormat;
use tracing_subscriber::layer::SubscriberExt as _;
use tracing_subscriber::util::SubscriberInitExt as _;
use tracing_subscriber::{reload, EnvFilter, Layer, Registry};

type BoxedLayer = Box<dyn Layer<Registry> + Send + Sync>;

static HANDLE: OnceLock<reload::Handle<BoxedLayer, Registry>> = OnceLock::new();

/// stderr, with every write error swallowed (a closed pipe is EPIPE; SIGPIPE is ignored by Rust programs).
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct QuietStderr;

impl Write for QuietStderr {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let _ = io::stderr().write_all(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> io::Result<()> {
        let _ = io::stderr().flush();
        Ok(())
    }
}

/// Whether stderr is the journal stream systemd connected (`$JOURNAL_STREAM` = `device:inode` of it).
fn stderr_is_journal() -> bool {
    let Some(value) = std::env::var_os("JOURNAL_STREAM") else {
        return false;
    };
    let Some((dev, ino)) = value.to_str().and_then(|v| v.split_once(':')) else {
        return false;
    };
    // The link's target is the socket itself: its device and inode are what systemd wrote.
    match std::fs::metadata("/proc/self/fd/2") {
        Ok(m) => dev.parse() == Ok(m.dev()) && ino.parse() == Ok(m.ino()),
        Err(_) => false,
    }
}

/// The layer for `format` (journald when stderr is the journal).
fn layer(format: LogFormat) -> BoxedLayer {
    let journal = stderr_is_journal();
    if journal {
        if let Ok(j) = tracing_journald::layer() {
            return Box::new(j.with_syslog_identifier("compassd".to_owned()));
        }
    }
    let ansi = !journal && io::stderr().is_terminal();
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(|| QuietStderr)
        .with_ansi(ansi)
        .log_internal_errors(false);
    match (format, journal) {
        (LogFormat::Json, _) => Box::new(fmt.json().flatten_event(true)),
        // journald could not be reached natively: the stream still adds its own timestamps.
        (LogFormat::Text, true) => Box::new(fmt.without_time()),
        (LogFormat::Text, false) => Box::new(fmt),
    }
}

/// Starts logging (text, or journald under systemd) with `$RUST_LOG` or `warn,compassd=info`.
pub(crate) fn init() {
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("warn,compassd=info"));
    let (layer, handle) = reload::Layer::new(layer(LogFormat::Text));
    if tracing_subscriber::registry()
        .with(layer)
        .with(filter)
        .try_init()
        .is_ok()
    {
        let _ = HANDLE.set(handle);
    }
}

/// Switches to the configured `service.log_format` (once the configuration is read).
pub(crate) fn set_format(format: LogFormat) {
    if format == LogFormat::Text {
        return;
    }
    if let Some(h) = HANDLE.get() {
        let _ = h.reload(layer(format));
    }
}
