//! The truth file: what really happened at every measurement, for tests and for scoring a calibration.
//!
//! CSV with a header: `sample_counter,t,heading_deg,roll_deg,pitch_deg,still,disturbed,temperature_c,boot`.
//! `sample_counter` is the SAMPLE `counter` of the same measurement (joins rows to received frames exactly),
//! `t` the device timestamp in seconds (not wrapped), angles the true magnetic attitude in degrees, `still` = 1
//! inside a static interval, `disturbed` = 1 while a magnet (a station's `disturbance_ut` or an injected
//! `faults.magnet`) is near, `boot` the number of reboots and power losses before the measurement (counter
//! and timestamp restart at each: join rows to frames by `boot` and `sample_counter`), `deviation_deg` the
//! deviation that the scenario's `[vehicle]` iron causes at that attitude (magnetic − compass heading with a
//! perfect module calibration and no installation layer; 0 without a vehicle). Flushed at least once per second of device time and on shutdown, so a reader
//! never waits long for rows of samples it has already received.

use std::path::Path;

use compassd_truth::{Environment, TruthSample};

use crate::scenario::VehicleSpec;
use serde::{Serialize, Serializer};

/// The CSV header line (without newline).
pub const TRUTH_HEADER: &str =
    "sample_counter,t,heading_deg,roll_deg,pitch_deg,still,disturbed,temperature_c,boot,deviation_deg,\
moving,vel_n_mps,vel_e_mps,vel_d_mps";

/// A number written with a fixed number of decimals (the column's precision).
#[derive(Debug, Clone, Copy)]
struct Fixed(f64, usize);

impl Serialize for Fixed {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(&format_args!("{:.*}", self.1, self.0))
    }
}

/// One row of the truth file, in [`TRUTH_HEADER`]'s order.
#[derive(Debug, Clone, Copy, Serialize)]
struct TruthRecord {
    sample_counter: u32,
    t: Fixed,
    heading_deg: Fixed,
    roll_deg: Fixed,
    pitch_deg: Fixed,
    still: u8,
    disturbed: u8,
    temperature_c: Fixed,
    boot: u32,
    deviation_deg: Fixed,
    moving: u8,
    vel_n_mps: Fixed,
    vel_e_mps: Fixed,
    vel_d_mps: Fixed,
}

fn io_error(e: csv::Error) -> std::io::Error {
    if !e.is_io_error() {
        return std::io::Error::other(e);
    }
    match e.into_kind() {
        csv::ErrorKind::Io(e) => e,
        // `is_io_error` said it is one.
        _ => std::io::ErrorKind::Other.into(),
    }
}

/// Flush period in device time, µs.
const FLUSH_EVERY_US: u64 = 1_000_000;

/// Writer of the truth file.
#[derive(Debug)]
pub(crate) struct TruthLog {
    out: csv::Writer<std::fs::File>,
    last_flush_us: u64,
    /// The vehicle's iron and the field it distorts, for the deviation column.
    vehicle: Option<(VehicleSpec, Environment)>,
}

impl TruthLog {
    pub(crate) fn create(
        path: &Path,
        vehicle: Option<(VehicleSpec, Environment)>,
    ) -> std::io::Result<Self> {
        let mut out = csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(std::fs::File::create(path)?);
        out.write_record(TRUTH_HEADER.split(','))
            .map_err(io_error)?;
        out.flush()?;
        Ok(Self {
            out,
            last_flush_us: 0,
            vehicle,
        })
    }

    pub(crate) fn write(
        &mut self,
        counter: u32,
        t_us: u64,
        s: &TruthSample,
        boot: u32,
    ) -> std::io::Result<()> {
        self.out
            .serialize(TruthRecord {
                sample_counter: counter,
                t: Fixed(t_us as f64 / 1e6, 6),
                heading_deg: Fixed(s.heading_deg, 4),
                roll_deg: Fixed(s.roll_deg, 4),
                pitch_deg: Fixed(s.pitch_deg, 4),
                still: u8::from(s.still),
                disturbed: u8::from(s.disturbed),
                temperature_c: Fixed(s.raw.temperature_c, 2),
                boot,
                deviation_deg: Fixed(
                    self.vehicle
                        .as_ref()
                        .map_or(0.0, |(v, env)| v.deviation_deg(&s.body_from_ned, env)),
                    4,
                ),
                moving: u8::from(s.moving),
                vel_n_mps: Fixed(s.velocity_ned_mps.x, 4),
                vel_e_mps: Fixed(s.velocity_ned_mps.y, 4),
                vel_d_mps: Fixed(s.velocity_ned_mps.z, 4),
            })
            .map_err(io_error)?;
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
