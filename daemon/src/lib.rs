//! compassd: the application of the AMR compass module — the commands, the heading service and its outputs,
//! the calibration file and the calibration report.
//!
//! The binary is a thin `main` over [`run_cli`]. The device link, transports and write-back are
//! `compassd-host`'s; the simulator is `compassd-sim`'s; the maths is `compassd-model`'s. See
//! `docs/architecture.md`.
//!
//! The public surface is the list below plus the modules the integration tests and the fuzz targets reach
//! into ([`calfile`], [`calsetup`], [`csvio`], [`live`], [`live_vehicle`], [`offline`], [`service`], [`stream`]). The commands (`cmd`),
//! the outputs (`serve`) and the HTML report (`report`) are internal.

#![warn(missing_docs)]

pub mod cli;
mod cmd;
pub mod exit;
pub mod exit_code;
pub mod gnss_velocity;
pub mod gpsd;
pub mod live;
pub mod live_vehicle;
mod logging;
mod port_watch;
mod rate;
mod repeat_log;
mod serve;
pub mod service;
mod signals;
mod status_board;
mod telemetry;

pub use cli::{run_cli, Cli};
pub use cmd::status::module_status;
pub use live::{calibrate_live, LiveError, LiveOptions, LiveOutcome, WriteFailed};
pub use serve::{
    AttitudeInfo, CalibrationHealth, HeadingOutput, HeadingSource, InvalidTalker, OutputStats,
    Outputs, ServeError,
};
pub use service::{serve_heading, ServiceError, StateDir};
