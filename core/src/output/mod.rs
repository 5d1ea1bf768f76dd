//! The outputs' formats, sans-IO: one heading sample ([`HeadingOutput`]) in, an NMEA 0183 sentence or a JSON
//! line out. The servers that carry them are the application's.

mod heading;
pub mod json;
pub mod nmea;

pub use heading::{
    AttitudeInfo, CalibrationHealth, HeadingOutput, HeadingSource, InstallationState,
};
pub use nmea::InvalidTalker;
