//! `compassd apply`: apply a calibration to a recorded CSV.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;

use super::name_gnss_file;
use compassd_core::calsetup::load_calibration;
use compassd_core::offline::{apply, ApplySettings};

/// Options of `compassd apply`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct ApplyOptions {
    /// Calibration file (TOML).
    pub calibration: PathBuf,
    /// Raw recording (CSV).
    pub input: PathBuf,
    /// Output CSV; standard output when `None`.
    pub output: Option<PathBuf>,
    /// Magnetic declination, degrees east, for true heading (the calibration's, if known, when `None`).
    pub declination_deg: Option<f64>,
    /// GNSS velocity recording (`t,speed_mps,track_deg,climb_mps`) that aids the attitude estimator.
    pub gnss: Option<PathBuf>,
    /// Who makes the heading.
    pub mode: compassd_core::offline::AttitudeMode,
    /// Where the GNSS antenna was from the module, vehicle axes, m; `None`: not declared, estimated.
    pub antenna_m: Option<[f64; 3]>,
    /// What the vehicle is (`installation.vehicle`).
    pub vehicle: compassd_config::VehicleKind,
}

/// A GNSS recording that `apply` cannot use for this raw recording.
#[derive(Debug, thiserror::Error)]
pub(crate) enum ApplyGnssError {
    /// No fix falls within the raw recording's span: another drive's file, or another clock.
    #[error(
        "{gnss}: its fixes ({gnss_from_s:.1}-{gnss_to_s:.1} s) do not overlap {raw} ({raw_from_s:.1}-{raw_to_s:.1} s, \
         the raw CSV's clock), so no row could be GNSS-aided; nothing was written: give the GNSS recording made \
         with this drive, on the same clock (`compassd record` with location.source = \"gpsd\" writes it beside \
         the raw CSV), or leave --gnss out"
    )]
    NotOverlapping {
        /// The GNSS recording.
        gnss: PathBuf,
        /// Its first fix, s.
        gnss_from_s: f64,
        /// Its last fix, s.
        gnss_to_s: f64,
        /// The raw recording.
        raw: PathBuf,
        /// Its first sample, s.
        raw_from_s: f64,
        /// Its last sample, s.
        raw_to_s: f64,
    },
    /// Most fixes that came while the module stood still said it moved: not this drive's fixes.
    #[error(
        "{gnss}: {moving_at_rest} of the {at_rest} GNSS fixes that came while the module stood still (its \
         accelerometer at rest) say it was moving: the GNSS recording was not made on this drive (another \
         drive's file on the same clock), and a heading aided by it cannot be trusted; {kept}: give \
         the GNSS recording made with this drive (`compassd record` with location.source = \"gpsd\" writes it \
         beside the raw CSV), or leave --gnss out"
    )]
    NotThisDrive {
        /// The GNSS recording.
        gnss: PathBuf,
        /// Fixes while the module stood still.
        at_rest: u64,
        /// Of those, fixes saying it moved.
        moving_at_rest: u64,
        /// What became of the output.
        kept: String,
    },
    /// Most fixes were refused because their time does not fit the motion: not this drive's fixes, or a
    /// clock seconds off throughout; the fixes that fitted by chance aided the heading wrongly.
    #[error(
        "{gnss}: {time_misfit} of its {fixes} fixes were refused because their time does not fit the motion (the \
         acceleration they give does not match the accelerometer's at any latency the estimator takes): the GNSS \
         recording was not made on this drive (another drive's file on the same clock) or its clock is seconds \
         off, and a heading aided by the rest cannot be trusted; {kept}: give the GNSS recording made \
         with this drive on the raw CSV's clock (`compassd record` with location.source = \"gpsd\" writes it \
         beside the raw CSV), or leave --gnss out"
    )]
    TimeMisfit {
        /// The GNSS recording.
        gnss: PathBuf,
        /// Fixes refused by the time fit.
        time_misfit: u64,
        /// Fixes the estimator was handed (used, gated, dropped or refused).
        fixes: u64,
        /// What became of the output.
        kept: String,
    },
    /// The fixes' accelerations do not follow the accelerometer's norm though they say the vehicle
    /// accelerated: another motion's fixes, also on a drive with few stops or a boat (never at rest).
    #[error(
        "{gnss}: the accelerations its fixes give (velocity differences over {windows} windows of \
         {window_s:.0} s or more, {excited} of them accelerated beyond 2 m/s²) do not follow the accelerometer's \
         (|f|² − g², which needs no attitude): correlation {correlation:+.2}, slope {slope:+.2} (this drive's own \
         fixes give 0.3 to 1; {what}): the GNSS recording was not made with this motion (another drive's or \
         boat's file on the same clock), and a heading aided by it cannot be trusted; {kept}: give the GNSS \
         recording made with this drive (`compassd record` with location.source = \"gpsd\" writes it beside the \
         raw CSV), or leave --gnss out"
    )]
    NotThisMotion {
        /// The GNSS recording.
        gnss: PathBuf,
        /// The shortest window, s.
        window_s: f64,
        /// Windows compared.
        windows: u64,
        /// Of those, windows the fixes say were accelerated.
        excited: u64,
        /// Their correlation.
        correlation: f64,
        /// The regression slope of the accelerometer's on the fixes'.
        slope: f64,
        /// Which statistic.
        what: &'static str,
        /// What became of the output.
        kept: String,
    },
}

/// Which of the motion test's statistics a message's figures are.
fn motion_statistic(vertical: bool) -> &'static str {
    if vertical {
        "|a|² − 2 g·a_down, with the fixes' climb"
    } else {
        "horizontal |a|²"
    }
}

/// What the motion test found, said after the run (a refusal is [`ApplyGnssError::NotThisMotion`]): fixes that
/// follow the accelerometer's norm less than a drive's own do are kept with a warning (their 1σ is not widened
/// for it, so it is said), and a drive with too little acceleration to tell says so.
fn motion_warning(end: &compassd_core::offline::EstimatorEnd) -> Option<String> {
    use compassd_model::attitude::belongs::MotionVerdict;
    let m = end.fixes.motion;
    let figures = format!(
        "correlation {:+.2}, slope {:+.2} over {} windows of {:.0} s or more ({} accelerated beyond 2 m/s² by \
         the fixes, {} by the accelerometer; {})",
        m.stat.correlation,
        m.stat.slope,
        m.stat.windows,
        m.stat.window_s,
        m.stat.excited,
        m.stat.excited_accel,
        motion_statistic(m.vertical)
    );
    match m.verdict {
        MotionVerdict::Foreign => None,
        MotionVerdict::Belongs => Some(format!(
            "note: the GNSS fixes' accelerations follow the accelerometer's (|f|² − g²): {figures}"
        )),
        MotionVerdict::Undecided => Some(format!(
            "note: the GNSS fixes could not be checked against the accelerometer (|f|² − g²): too little \
             acceleration or too few windows to tell ({figures}; it takes {} windows, {} accelerated)",
            compassd_model::attitude::belongs::MIN_WINDOWS,
            compassd_model::attitude::belongs::MIN_EXCITED
        )),
        MotionVerdict::Weak => Some(format!(
            "warning: the GNSS fixes' accelerations follow the accelerometer's (|f|² − g²) less than this \
             drive's own fixes should: {figures}; this drive's own give 0.3 to 1, another's about 0: check that \
             the GNSS recording was made with this drive; the heading's 1σ does not include it"
        )),
    }
}

/// What `apply --gnss` says when the antenna was neither declared nor estimated (at sea).
const ANTENNA_AT_SEA_NOTE: &str = "note: the GNSS antenna's place was not declared and is not estimated at sea (the \
    waves hide it): the fixes were taken as the module's own velocity; declare it with --antenna-m FORWARD,STARBOARD,DOWN \
    (installation.antenna_m, metres from the module) or --antenna-at-module";

/// Refuses GNSS fixes that do not belong to the recording: most of those that came while the estimator's
/// accelerometer said the module stood still said it moved ([`FixCounts::foreign`]), or most of all were
/// refused by the time fit (a verdict the estimator makes on 40 s windows; a clock step mid-drive is a
/// minority of the fixes and stays the estimator's to handle, row by row), or their accelerations do not
/// follow the accelerometer's norm though they say the vehicle accelerated ([`MotionVerdict::Foreign`]: the
/// test that needs no stops, for a drive with few and a boat).
///
/// [`FixCounts::foreign`]: compassd_model::attitude::FixCounts::foreign
/// [`MotionVerdict::Foreign`]: compassd_model::attitude::belongs::MotionVerdict::Foreign
fn check_gnss_belongs(
    gnss_path: Option<&std::path::Path>,
    end: Option<&compassd_core::offline::EstimatorEnd>,
    output: Option<&std::path::Path>,
) -> Result<(), ApplyGnssError> {
    let (Some(gnss), Some(end)) = (gnss_path, end) else {
        return Ok(());
    };
    let kept = output.map_or_else(
        || "the rows already on standard output are not to be used".to_owned(),
        |p| format!("nothing was written to {}", p.display()),
    );
    let c = &end.fixes;
    if c.foreign() {
        return Err(ApplyGnssError::NotThisDrive {
            gnss: gnss.to_path_buf(),
            at_rest: c.at_rest,
            moving_at_rest: c.moving_at_rest,
            kept,
        });
    }
    if c.motion.verdict == compassd_model::attitude::belongs::MotionVerdict::Foreign {
        return Err(ApplyGnssError::NotThisMotion {
            gnss: gnss.to_path_buf(),
            window_s: c.motion.stat.window_s,
            windows: c.motion.stat.windows,
            excited: c.motion.stat.excited,
            correlation: c.motion.stat.correlation,
            slope: c.motion.stat.slope,
            what: motion_statistic(c.motion.vertical),
            kept,
        });
    }
    let fixes = c.used + c.gated + c.dropped + c.time_misfit;
    if 2 * c.time_misfit > fixes {
        return Err(ApplyGnssError::TimeMisfit {
            gnss: gnss.to_path_buf(),
            time_misfit: c.time_misfit,
            fixes,
            kept,
        });
    }
    Ok(())
}

/// A raw recording `apply` has nothing to do with.
#[derive(Debug, thiserror::Error)]
pub(crate) enum ApplyInputError {
    /// A header and no row.
    #[error(
        "{input}: the recording has no rows, only its header; nothing was written: give a recording with samples \
         (`compassd record --seconds N` records N seconds)"
    )]
    NoRows {
        /// The raw recording.
        input: PathBuf,
    },
}

/// The first and last time of a raw recording, s, as far as it reads (a bad row is `apply`'s own error to
/// report, with its line); `None` without a row.
fn raw_span(path: &std::path::Path) -> Option<(f64, f64)> {
    let f = std::fs::File::open(path).ok()?;
    let rows = compassd_core::csvio::RawReader::new(std::io::BufReader::new(f)).ok()?;
    rows.map_while(Result::ok)
        .map(|r| r.t_s)
        .fold(None, |span, t| match span {
            None => Some((t, t)),
            Some((a, b)) => Some((f64::min(a, t), f64::max(b, t))),
        })
}

/// Refuses a GNSS recording none of whose fixes falls within the raw recording (the heading would be
/// unaided throughout while the user believes it aided); a partial cover (an outage, a receiver started
/// late) is the estimator's to handle, and each row's `gnss_aided` and `attitude_quality` say which it was.
fn check_gnss_overlap(
    gnss_path: &std::path::Path,
    fixes: &[compassd_model::gnss::GnssFix],
    raw_path: &std::path::Path,
) -> Result<(), ApplyGnssError> {
    let (Some(first), Some(last), Some((d0, d1))) =
        (fixes.first(), fixes.last(), raw_span(raw_path))
    else {
        return Ok(());
    };
    if fixes.iter().any(|f| (d0..=d1).contains(&f.t_s)) {
        return Ok(());
    }
    Err(ApplyGnssError::NotOverlapping {
        gnss: gnss_path.to_path_buf(),
        gnss_from_s: first.t_s,
        gnss_to_s: last.t_s,
        raw: raw_path.to_path_buf(),
        raw_from_s: d0,
        raw_to_s: d1,
    })
}

/// The warning for rows whose GNSS course disagreed with their heading, if any.
fn course_mismatch_warning(mismatched: u64, rows: u64) -> Option<String> {
    (mismatched > 0).then(|| {
        format!(
            "warning: {mismatched} of {rows} rows are course_mismatch: on the straights the GNSS course disagreed \
             with the heading by more than 30° (a module turned about the vertical in its mount that the swing was \
             not told, or a field the calibration does not describe); their headings are not corrected and their 1σ \
             includes the disagreement: check the module's x arrow and swing again with the right --mount \
             (`compassd swing --mount NAME`)"
        )
    })
}

/// The note on an installation's A that nobody measured (the rows' 1σ carries it), with what this drive's
/// course says A is when it can tell; `None` without an installation, with A measured, or with the plain rows.
fn heading_offset_note(
    cal: &compassd_core::calfile::CalibrationFile,
    estimator: bool,
    course: Option<&compassd_core::offline::CourseOffset>,
) -> Option<String> {
    use compassd_core::offline::CourseOffset;
    let inst = cal
        .installation
        .as_ref()
        .filter(|i| estimator && !i.heading_offset_measured())?;
    let mut note = format!("note: heading offset A {}", inst.heading_offset_text());
    match course {
        Some(CourseOffset::Measured(e)) => note.push_str(&format!(
            "; this drive's GNSS course says A = {:+.2}° ± {:.2}° (1σ, {} straight fixes in {} stretches): \
             swing with --gnss on a drive like it (`compassd swing --gnss FILE`) to put it in force",
            e.offset_deg, e.sigma_deg, e.fixes, e.stretches
        )),
        Some(CourseOffset::Unclear(why)) => {
            note.push_str(&format!("; this drive's GNSS course cannot tell it: {why}"));
        }
        None => {}
    }
    Some(note)
}

/// `path` created for writing, a failure named as `output`'s (the file the user asked for, in the same
/// directory: the same cause and exit class).
fn create_part(
    path: &std::path::Path,
    output: &std::path::Path,
) -> anyhow::Result<std::io::BufWriter<std::fs::File>> {
    let f = std::fs::File::create(path).map_err(|source| {
        compassd_core::calsetup::SetupError::File {
            path: output.to_path_buf(),
            action: "cannot create the file",
            source,
        }
    })?;
    Ok(std::io::BufWriter::new(f))
}

/// Writes the corrected vectors, heading, roll, pitch, dip and field of every row.
pub(crate) fn apply_file(a: &ApplyOptions) -> anyhow::Result<()> {
    let cal = load_calibration(&a.calibration)?;
    // The whole GNSS file is read and checked before anything is written.
    let gnss = match &a.gnss {
        Some(p) => {
            let fixes =
                compassd_core::gnss_csv::read_gnss_file(p).map_err(|e| name_gnss_file(e, p))?;
            check_gnss_overlap(p, &fixes, &a.input)?;
            fixes
        }
        None => Vec::new(),
    };
    for g in &cal.quality.failed_gates {
        eprintln!(
            "warning: {} was written with --force and fails the quality gate {}: {}",
            a.calibration.display(),
            g.gate,
            g.reason
        );
    }
    // The rows go to `<output>.part`, renamed at the end: a refused input (missing, not a recording, no
    // rows) used to truncate an earlier output of the same name to nothing.
    let part = a.output.as_ref().map(|p| {
        let mut s = p.clone().into_os_string();
        s.push(".part");
        PathBuf::from(s)
    });
    let settings = ApplySettings {
        declination_deg: a.declination_deg,
        gnss: &gnss,
        mode: a.mode,
        antenna_m: a.antenna_m,
        vehicle: a.vehicle,
    };
    let applied = match (&a.output, &part) {
        (Some(p), Some(part)) => {
            let written = create_part(part, p).and_then(|mut f| {
                let r = apply(&cal, &a.input, &mut f, &settings)?;
                f.flush()
                    .with_context(|| format!("{}: cannot write", p.display()))?;
                Ok(r)
            });
            let written = written.and_then(|r| {
                check_gnss_belongs(a.gnss.as_deref(), r.estimator.as_ref(), Some(p))?;
                Ok(r)
            });
            match written {
                Ok(r) if r.rows > 0 => {
                    std::fs::rename(part, p).with_context(|| {
                        format!("{}: cannot rename {} to it", p.display(), part.display())
                    })?;
                    r
                }
                Ok(r) => {
                    let _ = std::fs::remove_file(part);
                    r
                }
                Err(e) => {
                    let _ = std::fs::remove_file(part);
                    return Err(e);
                }
            }
        }
        _ => {
            let stdout = std::io::stdout();
            let r = apply(&cal, &a.input, &mut stdout.lock(), &settings)?;
            check_gnss_belongs(a.gnss.as_deref(), r.estimator.as_ref(), None)?;
            r
        }
    };
    let (n, end) = (applied.rows, applied.estimator);
    if let Some(f) = applied.field {
        let unit = if f.relative { "" } else { " µT" };
        // The 1σ is widened as the service widens it (the field's median over 10 s beyond health's limits),
        // which needs the calibration's field in µT.
        let sigma = match applied.field_sigma_deg {
            Some(s) => format!(
                "their 1σ includes it as the service's does, from when 10 s of rows show it (widened by up to \
                 {s:.0}°)"
            ),
            None => "their 1σ does not include it: the calibration has no field in µT to judge against, as \
                     the service's health cannot judge it (calibrate with --field-ut or a location)"
                .to_owned(),
        };
        eprintln!(
            "warning: this recording's field is {:.1}{unit}, the calibration's {:.1}{unit} ({:+.0} %, median over \
             its rows): iron the calibration does not correct (a vehicle never swung: run `compassd swing` on a \
             drive), or a calibration made for another place's field. Its headings can be off by as much as {:.0}° \
             (more when the iron also lies across the field): {sigma}",
            f.median_field,
            f.reference_field,
            f.off_pct(),
            f.heading_sigma_deg()
        );
    }
    if let Some(end) = end.filter(|_| !gnss.is_empty()) {
        if let Some((r, s)) = end.antenna_m.filter(|_| a.antenna_m.is_none()) {
            let ((x, y, z), (sx, sy, sz)) = ((r[0], r[1], r[2]), (s[0], s[1], s[2]));
            // Not declared: the estimator's own, read back (as the service logs a reloaded one).
            eprintln!(
                "GNSS antenna from the module (estimated, not declared): {x:+.2}, {y:+.2}, {z:+.2} m \
                 (forward, starboard, down) ± {sx:.2}, {sy:.2}, {sz:.2} m (1σ); declare it with --antenna-m \
                 (installation.antenna_m) when it is known"
            );
        } else if end.antenna_m.is_none() && a.antenna_m.is_none() {
            // Nothing estimated and nothing declared: a hull (declared, or told by the waves), where the
            // estimator does not estimate the offset (qa6: apply said nothing of it at sea).
            eprintln!("{ANTENNA_AT_SEA_NOTE}");
        }
        for g in &applied.gnss_gaps {
            eprintln!(
                "note: no GNSS fix from t = {:.1} s for {:.1} s (to {:.1} s): the rows in it are served without \
                 GNSS, as the service serves them (gnss_aided 0; attitude_quality unaided or carried while \
                 moving, still at rest; their 1σ grows with it)",
                g.start_s,
                g.length_s,
                g.start_s + g.length_s
            );
        }
        if let Some(w) = motion_warning(&end) {
            eprintln!("{w}");
        }
        if end.fixes.time_misfit > 0 {
            eprintln!(
                "warning: {} GNSS fixes refused: their time does not fit the motion (a clock step of seconds, \
                 not a latency); those rows are the no-GNSS heading (quality gnss_time_misfit)",
                end.fixes.time_misfit
            );
        }
    }
    if let Some(w) = course_mismatch_warning(applied.course_mismatch, n) {
        eprintln!("{w}");
    }
    if let Some(note) = heading_offset_note(&cal, end.is_some(), applied.course_offset.as_ref()) {
        eprintln!("{note}");
    }
    if n == 0 {
        // A header alone (a recording stopped at once, the wrong file) was "0 rows written", exit 0; its
        // `.part` is already removed and an earlier output of that name is left as it was.
        return Err(ApplyInputError::NoRows {
            input: a.input.clone(),
        }
        .into());
    }
    if cal.relative_field {
        eprintln!("note: {} is a relative calibration: field columns are in units of the local field, not µT", a.calibration.display());
    }
    if let Some(p) = &a.output {
        eprintln!("{n} rows written to {}", p.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// qa6: A unknown, every row 1° off, nothing said. `apply` says A is not measured and in the 1σ, and what
    /// the drive's course makes it when that is clear; nothing once A is measured, nor without an installation.
    #[test]
    fn an_unmeasured_heading_offset_is_said_with_the_courses() {
        use compassd_core::offline::CourseOffset;
        let bench = compassd_core::offline::example_calibration();
        assert_eq!(heading_offset_note(&bench, true, None), None);
        let section = |source: Option<&str>| compassd_core::calfile::InstallationSection {
            method: "swing".into(),
            soft_iron: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            hard_iron_ut: [0.0; 3],
            held: Vec::new(),
            reference_field_ut: 50.0,
            reference_dip_deg: 60.0,
            poses: 20,
            max_tilt_deg: 2.0,
            field_rms_ut: None,
            chi2_reduced: None,
            deviation_before_deg: [0.0; 5],
            deviation_before_sigma_deg: [0.0; 5],
            residual_deviation_sigma_deg: 0.05,
            held_rotation_sigma_deg: None,
            mount: None,
            heading_offset_deg: source.map(|_| -1.0),
            heading_offset_sigma_deg: source.map(|_| 0.05),
            heading_offset_source: source.map(str::to_owned),
        };
        let unknown = bench.clone().with_installation(section(None));
        let est = compassd_model::heading_offset::HeadingOffset {
            offset_deg: -1.06,
            sigma_deg: 0.04,
            fixes: 546,
            stretches: 4,
        };
        let said = heading_offset_note(&unknown, true, Some(&CourseOffset::Measured(est))).unwrap();
        assert!(
            said.contains("unknown (held at 0°; the heading's 1σ includes 1.0°"),
            "{said}"
        );
        assert!(said.contains("course says A = -1.06° ± 0.04°"), "{said}");
        let plain = heading_offset_note(&unknown, true, None).unwrap();
        assert!(!plain.contains("course says"), "{plain}");
        assert_eq!(heading_offset_note(&unknown, false, None), None);
        let measured = bench.with_installation(section(Some("gnss_course")));
        assert_eq!(
            heading_offset_note(&measured, true, Some(&CourseOffset::Measured(est))),
            None
        );
    }

    /// A GNSS recording of another drive, or on another clock, was taken by `apply --gnss` and every row came
    /// out unaided, exit 0; it is refused (65) naming both spans. One fix inside the recording is enough.
    #[test]
    fn a_gnss_recording_that_misses_the_raw_recording_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let raw = dir.path().join("raw.csv");
        let mut text = String::from("t,ax,ay,az,mx,my,mz\n");
        for i in 0..=100 {
            text.push_str(&format!("{:.2},0,0,-16000,100,0,200\n", f64::from(i) * 0.1));
        }
        std::fs::write(&raw, text).unwrap();
        let gnss = dir.path().join("gnss.csv");
        let fix = |t_s: f64| compassd_model::gnss::GnssFix {
            t_s,
            speed_mps: 5.0,
            track_deg: Some(90.0),
            climb_mps: None,
        };
        let late: Vec<_> = (0..10).map(|i| fix(1000.0 + f64::from(i) * 0.2)).collect();
        let e = check_gnss_overlap(&gnss, &late, &raw).unwrap_err();
        let text = e.to_string();
        assert!(text.contains("(1000.0-1001.8 s) do not overlap"), "{text}");
        assert!(text.contains("(0.0-10.0 s, the raw CSV's clock)"), "{text}");
        assert_eq!(
            crate::exit_code::code_for(&anyhow::Error::new(e)),
            crate::exit::DATAERR
        );
        let mut one_inside = late.clone();
        one_inside.insert(0, fix(9.9));
        assert!(check_gnss_overlap(&gnss, &one_inside, &raw).is_ok());
        assert!(check_gnss_overlap(&gnss, &[], &raw).is_ok());
    }

    /// Another drive's GNSS file on the same clock was taken, exit 0, the heading worse than without it
    /// (qa5: moving 6.6° against 2.4°): refused (65) when most fixes at the module's stops say it moved, or
    /// most fixes were refused by the time fit; this drive's own counts (a few moving fixes at stops, a
    /// clock step over a minority of fixes) are not.
    #[test]
    fn another_drives_gnss_recording_is_refused() {
        use compassd_model::attitude::FixCounts;
        let end = |fixes: FixCounts| compassd_core::offline::EstimatorEnd {
            antenna_m: None,
            fixes,
        };
        let gnss = std::path::Path::new("s305-gnss.csv");
        let out = std::path::Path::new("x.csv");
        let at_stops = FixCounts {
            used: 1000,
            at_rest: 343,
            moving_at_rest: 343,
            ..FixCounts::default()
        };
        let e = check_gnss_belongs(Some(gnss), Some(&end(at_stops)), Some(out)).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("343 of the 343 GNSS fixes that came while the module stood still"),
            "{text}"
        );
        assert!(text.contains("nothing was written to x.csv"), "{text}");
        assert_eq!(
            crate::exit_code::code_for(&anyhow::Error::new(e)),
            crate::exit::DATAERR
        );
        let misfit = FixCounts {
            used: 400,
            gated: 40,
            time_misfit: 1458,
            ..FixCounts::default()
        };
        let e = check_gnss_belongs(Some(gnss), Some(&end(misfit)), None).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("1458 of its 1898 fixes were refused"),
            "{text}"
        );
        assert!(text.contains("standard output"), "{text}");
        assert_eq!(
            crate::exit_code::code_for(&anyhow::Error::new(e)),
            crate::exit::DATAERR
        );
        let own = FixCounts {
            used: 1800,
            time_misfit: 300,
            at_rest: 400,
            moving_at_rest: 30,
            ..FixCounts::default()
        };
        assert!(check_gnss_belongs(Some(gnss), Some(&end(own)), Some(out)).is_ok());
        // Too few fixes at stops to say anything, and no GNSS given: nothing refused.
        let few = FixCounts {
            used: 1800,
            at_rest: 5,
            moving_at_rest: 5,
            ..FixCounts::default()
        };
        assert!(check_gnss_belongs(Some(gnss), Some(&end(few)), Some(out)).is_ok());
        assert!(check_gnss_belongs(None, Some(&end(at_stops)), Some(out)).is_ok());
    }

    /// A drive with few stops or a boat: the stop test cannot say, the motion test does (refused, 65, its
    /// figures said); weaker evidence keeps the rows with a warning that has the figures; too little
    /// acceleration to tell refuses nothing and warns of nothing.
    #[test]
    fn another_motions_gnss_recording_is_refused_without_stops() {
        use compassd_model::attitude::belongs::{MotionMatch, MotionStat, MotionVerdict};
        use compassd_model::attitude::FixCounts;
        let end = |verdict, correlation| compassd_core::offline::EstimatorEnd {
            antenna_m: None,
            fixes: FixCounts {
                used: 1500,
                at_rest: 3,
                moving_at_rest: 3,
                motion: MotionMatch {
                    verdict,
                    vertical: true,
                    stat: MotionStat {
                        window_s: 1.0,
                        windows: 290,
                        excited: 120,
                        excited_accel: 40,
                        correlation,
                        slope: correlation * 0.8,
                    },
                },
                ..FixCounts::default()
            },
        };
        let gnss = std::path::Path::new("boat2-gnss.csv");
        let out = std::path::Path::new("x.csv");
        let foreign = end(MotionVerdict::Foreign, 0.02);
        let e = check_gnss_belongs(Some(gnss), Some(&foreign), Some(out)).unwrap_err();
        let text = e.to_string();
        assert!(text.contains("over 290 windows of 1 s or more"), "{text}");
        assert!(text.contains("120 of them accelerated"), "{text}");
        assert!(text.contains("correlation +0.02"), "{text}");
        assert!(text.contains("with the fixes' climb"), "{text}");
        assert!(text.contains("nothing was written to x.csv"), "{text}");
        assert_eq!(
            crate::exit_code::code_for(&anyhow::Error::new(e)),
            crate::exit::DATAERR
        );
        assert!(motion_warning(&foreign).is_none());
        let weak = end(MotionVerdict::Weak, 0.21);
        assert!(check_gnss_belongs(Some(gnss), Some(&weak), Some(out)).is_ok());
        let w = motion_warning(&weak).unwrap();
        assert!(w.starts_with("warning:"), "{w}");
        assert!(
            w.contains("correlation +0.21") && w.contains("290 windows"),
            "{w}"
        );
        for (v, says) in [
            (MotionVerdict::Belongs, "follow the accelerometer's"),
            (MotionVerdict::Undecided, "too little acceleration"),
        ] {
            assert!(check_gnss_belongs(Some(gnss), Some(&end(v, 0.9)), Some(out)).is_ok());
            let n = motion_warning(&end(v, 0.9)).unwrap();
            assert!(n.starts_with("note:") && n.contains(says), "{n}");
        }
    }
}
