//! Recordings made from the truth model: the sample recordings the repository ships, and test data; a
//! travelling vehicle's with its truth and GNSS fixes.

use std::io::Write;

use compassd_truth::drive::{gnss_fixes, GnssSettings, Trajectory, VehicleStream};
use compassd_truth::{MotionScript, MotionSettings, SampleStream, TruthModule};

use compassd_core::csvio::{
    io_error, set_reset_temperature_header, writer_with_header, Fixed, SetResetRecord,
    SynthTruthRecord, SYNTH_TRUTH_HEADER,
};

/// Writes a raw recording (set/reset format, with temperature) and optionally the truth per sample.
///
/// The truth CSV has `t,heading_deg,roll_deg,pitch_deg,still,disturbed`: true magnetic heading and attitude in
/// degrees, `still` = 1 inside a static interval.
pub(crate) fn write_recording(
    module: &TruthModule,
    script: &MotionScript,
    settings: MotionSettings,
    seed: u64,
    raw: &mut dyn Write,
    truth: Option<&mut dyn Write>,
) -> std::io::Result<u64> {
    let mut raw = writer_with_header(raw, set_reset_temperature_header()).map_err(io_error)?;
    let mut truth = truth
        .map(|t| writer_with_header(t, SYNTH_TRUTH_HEADER))
        .transpose()
        .map_err(io_error)?;
    let mut n = 0;
    for s in SampleStream::new(module.clone(), script, settings, seed) {
        let r = s.raw;
        let (a, p) = (r.accel, r.mag);
        raw.serialize(SetResetRecord::new(
            Fixed(r.t_s, 3),
            a.into(),
            p.set.into(),
            p.reset.into(),
            r.temperature_c,
        ))
        .map_err(io_error)?;
        if let Some(t) = truth.as_mut() {
            t.serialize(SynthTruthRecord {
                t: Fixed(r.t_s, 3),
                heading_deg: Fixed(s.heading_deg, 4),
                roll_deg: Fixed(s.roll_deg, 4),
                pitch_deg: Fixed(s.pitch_deg, 4),
                still: u8::from(s.still),
                disturbed: u8::from(s.disturbed),
            })
            .map_err(io_error)?;
        }
        n += 1;
    }
    raw.flush()?;
    if let Some(t) = truth.as_mut() {
        t.flush()?;
    }
    Ok(n)
}

/// Header of the truth file of a travelling vehicle (`synth --script drive|seaway --truth`): the columns of
/// [`SYNTH_TRUTH_HEADER`] (`still` = not moving), then `moving` (speed > 0.1 m/s or acceleration > 0.2 m/s²)
/// and the vehicle's NED velocity, m/s.
pub(crate) const TRAVEL_TRUTH_HEADER: [&str; 10] = [
    "t",
    "heading_deg",
    "roll_deg",
    "pitch_deg",
    "still",
    "disturbed",
    "moving",
    "vel_n_mps",
    "vel_e_mps",
    "vel_d_mps",
];

/// One row of [`TRAVEL_TRUTH_HEADER`].
#[derive(Debug, Clone, Copy, serde::Serialize)]
struct TravelTruthRecord {
    t: Fixed,
    heading_deg: Fixed,
    roll_deg: Fixed,
    pitch_deg: Fixed,
    still: u8,
    disturbed: u8,
    moving: u8,
    vel_n_mps: Fixed,
    vel_e_mps: Fixed,
    vel_d_mps: Fixed,
}

/// What a travelling recording writes besides the raw CSV.
pub(crate) struct TravelOutputs<'a> {
    /// The truth per sample ([`TRAVEL_TRUTH_HEADER`]).
    pub(crate) truth: Option<&'a mut dyn Write>,
    /// The GNSS recording (`compassd::gnss_csv`) and how the receiver reports.
    pub(crate) gnss: Option<(&'a mut dyn Write, GnssSettings)>,
}

/// Writes the raw recording of `module` riding `trajectory` (same format as [`write_recording`]), the truth
/// and the GNSS fixes (track true: the module's declination added); returns (samples, fixes).
pub(crate) fn write_travel_recording(
    module: &TruthModule,
    trajectory: Trajectory,
    settings: MotionSettings,
    seed: u64,
    raw: &mut dyn Write,
    outputs: TravelOutputs<'_>,
) -> std::io::Result<(u64, u64)> {
    let mut fixes_written = 0;
    if let Some((mut out, gnss)) = outputs.gnss {
        let fixes = gnss_fixes(&trajectory, &gnss, module.environment.declination_deg, seed);
        compassd_core::gnss_csv::write_gnss_header(&mut out)?;
        for f in &fixes {
            compassd_core::gnss_csv::write_gnss_fix(&mut out, f)?;
        }
        out.flush()?;
        fixes_written = fixes.len() as u64;
    }
    let mut raw = writer_with_header(raw, set_reset_temperature_header()).map_err(io_error)?;
    let mut truth = outputs
        .truth
        .map(|t| writer_with_header(t, TRAVEL_TRUTH_HEADER))
        .transpose()
        .map_err(io_error)?;
    let mut n = 0;
    for vs in VehicleStream::new(module.clone(), trajectory, settings, seed) {
        let (s, r) = (vs.sample, vs.sample.raw);
        raw.serialize(SetResetRecord::new(
            Fixed(r.t_s, 3),
            r.accel.into(),
            r.mag.set.into(),
            r.mag.reset.into(),
            r.temperature_c,
        ))
        .map_err(io_error)?;
        if let Some(t) = truth.as_mut() {
            let v = vs.state.velocity_ned_mps;
            t.serialize(TravelTruthRecord {
                t: Fixed(r.t_s, 3),
                heading_deg: Fixed(s.heading_deg, 4),
                roll_deg: Fixed(s.roll_deg, 4),
                pitch_deg: Fixed(s.pitch_deg, 4),
                still: u8::from(s.still),
                disturbed: u8::from(s.disturbed),
                moving: u8::from(vs.state.moving),
                vel_n_mps: Fixed(v.x + 0.0, 4),
                vel_e_mps: Fixed(v.y + 0.0, 4),
                vel_d_mps: Fixed(v.z + 0.0, 4),
            })
            .map_err(io_error)?;
        }
        n += 1;
    }
    raw.flush()?;
    if let Some(t) = truth.as_mut() {
        t.flush()?;
    }
    Ok((n, fixes_written))
}

/// The paper's turntable ([`MotionScript::paper_turntable`]) as turntable rows for
/// [`compassd_report::write_turntable_recording`]: `seed` draws the noise and the motion.
pub(crate) fn turntable_rows(
    module: &TruthModule,
    seed: u64,
) -> impl Iterator<Item = compassd_report::TurntableRow> {
    SampleStream::new(
        module.clone(),
        &MotionScript::paper_turntable(),
        MotionSettings::default(),
        seed,
    )
    .map(|s| compassd_report::TurntableRow {
        t_s: s.raw.t_s,
        accel: s.raw.accel,
        mag: s.raw.mag,
        reference_deg: s.still.then_some([s.heading_deg, s.roll_deg, s.pitch_deg]),
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use compassd_truth::drive::{Drive, DriveParams};

    #[test]
    fn a_drive_writes_raw_truth_and_gnss_on_one_clock() {
        let params = DriveParams {
            duration_s: 30.0,
            ..DriveParams::default()
        };
        let trajectory = Trajectory::Drive(Drive::new(params, 3, 0.0));
        let duration_s = trajectory.duration_s();
        let settings = MotionSettings {
            rate_hz: 25.0,
            ..MotionSettings::default()
        };
        let (mut raw, mut truth, mut gnss) = (Vec::new(), Vec::new(), Vec::new());
        let (n, fixes) = write_travel_recording(
            &TruthModule::random(3),
            trajectory,
            settings,
            3,
            &mut raw,
            TravelOutputs {
                truth: Some(&mut truth),
                gnss: Some((&mut gnss, GnssSettings::default())),
            },
        )
        .unwrap();
        assert_eq!(n, (duration_s * 25.0).floor() as u64 + 1);
        let truth = String::from_utf8(truth).unwrap();
        let mut lines = truth.lines();
        assert_eq!(lines.next().unwrap(), TRAVEL_TRUTH_HEADER.join(","));
        let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
        assert_eq!(rows.len() as u64, n);
        // Moving and still both occur, and `still` is the complement of `moving`.
        assert!(rows.iter().any(|r| r[6] == "1") && rows.iter().any(|r| r[6] == "0"));
        assert!(rows.iter().all(|r| (r[4] == "1") != (r[6] == "1")));
        let read = compassd_core::gnss_csv::read_gnss(&gnss[..]).unwrap();
        assert_eq!(read.len() as u64, fixes);
        assert!((read[read.len() - 1].t_s - duration_s).abs() <= 0.2);
        assert!(read
            .iter()
            .any(|f| f.speed_mps > 4.0 && f.track_deg.is_some()));
        assert_eq!(
            String::from_utf8(raw).unwrap().lines().count() as u64,
            n + 1
        );
    }
}
