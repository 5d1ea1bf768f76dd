//! Recordings made from the truth model: the sample recordings the repository ships, and test data.

use std::io::Write;

use compassd_model::truth::{MotionScript, MotionSettings, SampleStream, TruthModule};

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
    mut truth: Option<&mut dyn Write>,
) -> std::io::Result<u64> {
    writeln!(
        raw,
        "t,ax,ay,az,mx_set,my_set,mz_set,mx_reset,my_reset,mz_reset,temperature_c"
    )?;
    if let Some(t) = truth.as_deref_mut() {
        writeln!(t, "t,heading_deg,roll_deg,pitch_deg,still,disturbed")?;
    }
    let mut n = 0;
    for s in SampleStream::new(module.clone(), script, settings, seed) {
        let r = s.raw;
        let (a, p) = (r.accel, r.mag);
        writeln!(
            raw,
            "{:.3},{},{},{},{},{},{},{},{},{},{:.2}",
            r.t_s,
            a.x,
            a.y,
            a.z,
            p.set.x,
            p.set.y,
            p.set.z,
            p.reset.x,
            p.reset.y,
            p.reset.z,
            r.temperature_c
        )?;
        if let Some(t) = truth.as_deref_mut() {
            writeln!(
                t,
                "{:.3},{:.4},{:.4},{:.4},{},{}",
                r.t_s,
                s.heading_deg,
                s.roll_deg,
                s.pitch_deg,
                u8::from(s.still),
                u8::from(s.disturbed)
            )?;
        }
        n += 1;
    }
    Ok(n)
}
