//! The service's outputs: heading as NMEA 0183 and JSON lines, plus systemd notifications.
//!
//! - [`HeadingOutput`]: one sample, the input of every output; its sans-IO formats (NMEA 0183 sentences,
//!   JSON lines) are `compassd_core::output`'s.
//! - [`Outputs`]: the tokio servers built from [`OutputSettings`](compassd_config::OutputSettings):
//!   NMEA over TCP (many clients) and UDP (to one destination), JSON lines over TCP and a Unix
//!   socket. [`Outputs::publish`] never blocks the heading loop.
//!
//! # Client policy
//!
//! Listeners bind exactly the configured address. Each listener accepts at most
//! `max_clients` clients at once; further connections are accepted and closed at once.
//! Bytes received from clients are read into a fixed 256-byte buffer and discarded, never
//! interpreted; a client that closes its sending side (EOF) is taken as gone.
//!
//! Slow clients: each client has an output buffer of `client_buffer_bytes`, and its kernel
//! send buffer (`SO_SNDBUF`) is capped at the same size instead of TCP autotuning's
//! megabytes. A client that falls so far behind that the next line does not fit its buffer is
//! **disconnected** (it can reconnect and gets current data), so it can neither stall the
//! stream for the others nor grow memory: at most about `3 × client_buffer_bytes` per client
//! counting the kernel. If the daemon itself falls behind the internal broadcast channel
//! (1024 messages), the messages missed are dropped for that receiver only (counted in
//! [`OutputStats::lagged_messages`]); the UDP output likewise drops, never blocks.

pub(crate) mod control;
mod decimate;
mod server;
mod unix_socket;

#[cfg(test)]
mod tests;

use std::io;
use std::net::SocketAddr;
use std::path::PathBuf;

pub use compassd_core::output::{
    AttitudeInfo, CalibrationHealth, HeadingOutput, HeadingSource, InvalidTalker,
};
pub use server::{OutputStats, Outputs};

/// Errors starting the outputs.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// `output.talker` is not a valid NMEA talker ID.
    #[error("output.talker")]
    Talker(#[from] InvalidTalker),
    /// A TCP listener or the UDP socket could not be bound.
    #[error("{output}: cannot bind {addr}")]
    Bind {
        /// Config key of the output, e.g. `output.nmea_tcp`.
        output: &'static str,
        /// The address.
        addr: SocketAddr,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// A Unix socket could not be created.
    #[error("{key}: cannot create socket {path}")]
    Unix {
        /// Config key of the socket (`output.json_unix`, `service.control_socket`).
        key: &'static str,
        /// The socket path.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// The Unix socket path is in use by a live server (another compassd?).
    #[error("{key}: {path} is in use by a running server (another compassd?)")]
    UnixInUse {
        /// Config key of the socket.
        key: &'static str,
        /// The socket path.
        path: PathBuf,
    },
    /// The Unix socket path exists and is not a socket; it is never removed.
    #[error("{key}: {path} exists and is not a socket")]
    NotASocket {
        /// Config key of the socket.
        key: &'static str,
        /// The path.
        path: PathBuf,
    },
}
