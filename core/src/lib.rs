//! The sans-IO core of compassd, under every command: the calibration file and its device image, the
//! calibration in force, calibration health and its plans, the stream's clock and spike filter, the CSV
//! formats (raw samples, set/reset, GNSS), the temperature store's logic, offline calibration of a
//! recording, the outputs' formats (NMEA 0183, JSON lines), and the service's session with a module
//! (`session`: frames, fixes and link events in; headings to publish, status and writes out).
//!
//! No sockets, no tasks, no clock: time comes in as device seconds or a `now` argument. Files are read and
//! written only by the functions that take a path (a recording, the state directory's calibration and
//! temperature store), never behind the caller's back. The application (`compassd`) owns the device link,
//! the servers, the signals and the printing. See `docs/architecture.md`.

#![warn(missing_docs)]

pub mod active;
pub mod attitude_setup;
pub mod calfile;
pub mod calsetup;
pub mod csvio;
pub mod gnss_csv;
pub mod gpsd_json;
pub mod heading_offset_learning;
pub mod health;
pub mod offline;
pub mod output;
pub mod session;
pub mod status;
pub mod stream;
pub mod swing;
pub mod temperature_store;

pub use active::ActiveCalibration;
pub use calfile::{CalibrationFile, ImageError};
pub use calsetup::{FieldSource, SetupError};
pub use offline::{calibrate_recording, CalibrateOutcome, OfflineError};
pub use output::{AttitudeInfo, CalibrationHealth, HeadingOutput, HeadingSource};
pub use session::{Command, Connected, Event, Reload, Session, WriteReason, WriteResult};
pub use stream::{detector_sample, DeviceClock, RawRecorder};
