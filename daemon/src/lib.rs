//! compassd: the application of the AMR compass module — argument parsing, the commands, the heading
//! service's tasks and its servers, the device link's use, printing.
//!
//! The binary is a thin `main` over [`run_cli`]. The decisions are the libraries': the calibration file,
//! the calibration in force, health, the stream's clock and filters, the CSV formats, offline calibration,
//! the swing and the output formats are `compassd-core`'s (sans-IO); the maths `compassd-model`'s; the
//! device link, transports and write-back `compassd-host`'s; the HTML report `compassd-report`'s; the
//! simulator `compassd-sim`'s. See `docs/architecture.md`.
//!
//! The public surface is the list below plus the modules the integration tests reach into ([`exit`],
//! [`exit_code`], [`gpsd`], [`gnss_velocity`], [`live`], [`live_vehicle`], [`service`]). The commands (`cmd`)
//! and the servers (`serve`) are internal.

#![warn(missing_docs)]

pub mod cli;
mod cmd;
mod device_loop;
pub mod exit;
pub mod exit_code;
pub mod gnss_velocity;
pub mod gpsd;
pub mod live;
pub mod live_vehicle;
mod logging;
mod notify;
mod port_watch;
mod repeat_log;
mod serve;
pub mod service;
mod signals;
mod status_board;
mod synth;
mod telemetry;

pub use cli::{run_cli, Cli};
pub use cmd::status::module_status;
pub use live::{calibrate_live, LiveError, LiveOptions, LiveOutcome, WriteFailed};
pub use serve::{
    AttitudeInfo, CalibrationHealth, HeadingOutput, HeadingSource, InvalidTalker, OutputStats,
    Outputs, ServeError,
};
pub use service::{serve_heading, ServiceError, StateDir};
