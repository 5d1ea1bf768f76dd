//! The truth file: what really happened at every measurement, for tests and for scoring a calibration.
//!
//! CSV with a header: `sample_counter,t,heading_deg,roll_deg,pitch_deg,still,disturbed,temperature_c,boot`.
//! `sample_counter` is the SAMPLE `counter` of the same measurement (joins rows to received frames exactly),
//! `t` the device timestamp in seconds (not wrapped), angles the true magnetic attitude in degrees, `still` = 1
//! inside a static interval, `disturbed` = 1 while a magnet (a station's `disturbance_ut` or an injected
//! `faults.magnet`) is near, `boot` the number of reboots and power losses before the measurement (counter
//! and timestamp restart at each: join rows to frames by `boot` and `sample_counter`). Flushed at least once per second of device time and on shutdown, so a reader
//! never waits long for rows of samples it has already received.

use std::io::{BufWriter, Write};
use std::path::Path;

use compassd_model::truth::TruthSample;

/// The CSV header line (without newline).
pub const TRUTH_HEADER: &str =
    "sample_counter,t,heading_deg,roll_deg,pitch_deg,still,disturbed,temperature_c,boot";

/// Flush period in device time, µs.
const FLUSH_EVERY_US: u64 = 1_000_000;

/// Writer of the truth file.
#[derive(Debug)]
pub(crate) struct TruthLog {
    out: BufWriter<std::fs::File>,
    last_flush_us: u64,
}

impl TruthLog {
    pub(crate) fn create(path: &Path) -> std::io::Result<Self> {
        let mut out = BufWriter::new(std::fs::File::create(path)?);
        writeln!(out, "{TRUTH_HEADER}")?;
        out.flush()?;
        Ok(Self {
            out,
            last_flush_us: 0,
        })
    }

    pub(crate) fn write(
        &mut self,
        counter: u32,
        t_us: u64,
        s: &TruthSample,
        boot: u32,
    ) -> std::io::Result<()> {
        writeln!(
            self.out,
            "{},{:.6},{:.4},{:.4},{:.4},{},{},{:.2},{}",
            counter,
            t_us as f64 / 1e6,
            s.heading_deg,
            s.roll_deg,
            s.pitch_deg,
            u8::from(s.still),
            u8::from(s.disturbed),
            s.raw.temperature_c,
            boot
        )?;
        // The device clock restarts at a reboot.
        self.last_flush_us = self.last_flush_us.min(t_us);
        if t_us - self.last_flush_us >= FLUSH_EVERY_US {
            self.last_flush_us = t_us;
            self.out.flush()?;
        }
        Ok(())
    }

    pub(crate) fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}
