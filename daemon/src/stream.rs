//! The module's SAMPLE stream on the host, shared by every command that reads it (live calibration,
//! `record`, the service): the device clock unwrapped into seconds, the pose detector's view of a sample, and
//! the raw recording writer.

use std::fs::File;

use compassd_protocol::Sample as WireSample;

use crate::csvio::{
    io_error, set_reset_temperature_header, writer_with_header, Fixed, SetResetRecord,
};

/// Unwraps the device's 32-bit µs clock into seconds.
#[derive(Debug, Default)]
pub struct DeviceClock {
    last: Option<u32>,
    wraps: u64,
}

impl DeviceClock {
    /// Seconds since the clock's zero, counting wraps.
    pub fn seconds(&mut self, timestamp_us: u32) -> f64 {
        if let Some(last) = self.last {
            if timestamp_us < last && last - timestamp_us > u32::MAX / 2 {
                self.wraps += 1;
            }
        }
        self.last = Some(timestamp_us);
        ((self.wraps << 32) + u64::from(timestamp_us)) as f64 * 1e-6
    }
}

/// The pose detector's view of a wire sample.
pub fn detector_sample(s: &WireSample, t_s: f64) -> compassd_model::pose::Sample {
    let a = s.accel_raw.map(f64::from);
    compassd_model::pose::Sample {
        t_s,
        accel: nalgebra::Vector3::from(a),
        mag: nalgebra::Vector3::from(s.mag_raw()),
        bridge_offset: Some(nalgebra::Vector3::from(s.mag_offset_raw())),
        temperature_c: Some(s.temperature_c()),
    }
}

/// Writes raw samples in the set/reset CSV format that `calibrate` and `apply` read.
pub struct RawRecorder {
    out: csv::Writer<File>,
}

impl RawRecorder {
    /// Creates the file and writes the header.
    pub fn create(path: &std::path::Path) -> std::io::Result<Self> {
        let out = writer_with_header(File::create(path)?, set_reset_temperature_header())
            .map_err(io_error)?;
        Ok(Self { out })
    }

    /// Appends one sample.
    pub fn write(&mut self, t_s: f64, s: &WireSample) -> std::io::Result<()> {
        let counts = |v: [i16; 3]| v.map(f64::from);
        self.out
            .serialize(SetResetRecord::new(
                Fixed(t_s, 6),
                counts(s.accel_raw),
                counts(s.mag_set_raw),
                counts(s.mag_reset_raw),
                s.temperature_c(),
            ))
            .map_err(io_error)
    }

    /// Flushes to disk.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}
