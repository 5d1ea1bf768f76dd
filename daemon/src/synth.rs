//! Recordings made from the truth model: the sample recordings the repository ships, and test data.

use std::io::Write;

use compassd_model::truth::{MotionScript, MotionSettings, SampleStream, TruthModule};

use crate::csvio::{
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
