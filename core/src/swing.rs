//! `compassd swing`'s computation, sans printing: the installation layer (the vehicle's hard and soft iron)
//! from a recorded drive, on top of a module calibration, judged by the installation's one pipeline
//! (`compassd_model::install_pipeline`), with the mount and the heading offset A (by hand, or from the
//! drive's GNSS course through the attitude estimator's headings).

use std::fmt::Write as _;
use std::path::PathBuf;

use compassd_model::calibrate::Corrector;
use compassd_model::gnss::GnssFix;
use compassd_model::heading_offset::{
    estimate_heading_offset_weighted, HeadingOffset, HeadingOffsetSettings,
};
use compassd_model::install::{
    drive_poses, hard_iron_from_known_heading, vehicle_poses, DeviationCard, Installation,
    LocalFieldRef,
};
use compassd_model::install::{missing_heading_sectors_in, Held, InstallError};
use compassd_model::install_pipeline::InstallationSettings;
use compassd_model::mount::Mount;
use compassd_model::pose::{DetectorSettings, Pose, PoseDetector, Sample};
use nalgebra::Vector3;

use crate::calfile::{CalibrationFile, InstallationSection};
use crate::calsetup::{installation_settings, load_calibration, ArgumentError, SetupError};
use crate::csvio::RawReader;
use crate::gnss_csv::GnssCsvError;
use compassd_config::CalibrationPolicy;
use compassd_model::attitude::AttitudeError;
use compassd_model::heading_offset::HeadingOffsetError;
use compassd_model::install_pipeline::{
    calibrate_installation, check_down, check_tilt, judge_installation, InstallationGateFailure,
    InstallationOutcome, MountMismatch,
};

/// Options of `compassd swing`.
#[derive(Debug, Clone, PartialEq)]
pub struct SwingOptions {
    /// The drive (raw CSV).
    pub input: PathBuf,
    /// The module's calibration file (its installation layer, if any, is replaced).
    pub calibration: PathBuf,
    /// The local field and dip.
    pub reference: LocalFieldRef,
    /// A known magnetic heading of the vehicle during the whole recording: hard iron only.
    pub known_heading_deg: Option<f64>,
    /// Where the calibration with both layers goes.
    pub output: PathBuf,
    /// How the module sits in the vehicle; `None`: the calibration file's, else `None` (the vehicle's axes).
    pub mount: Option<Mount>,
    /// The residual heading offset A: from the drive's GNSS course, or by hand.
    pub heading_offset: HeadingOffsetSource,
    /// The declination at the drive, degrees east (for the GNSS course: true heading against course).
    pub declination_deg: Option<f64>,
    /// Write even when a gate fails.
    pub force: bool,
    /// The stop rule and the gates (`[calibration]`).
    pub gates: CalibrationPolicy,
}

/// Where the residual heading offset A comes from.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum HeadingOffsetSource {
    /// Not measured: kept from the file's installation, else held at 0.
    #[default]
    Unknown,
    /// `--heading-offset-deg`.
    ByHand(f64),
    /// `--gnss FILE`: the drive's GNSS recording on the raw CSV's clock.
    Gnss(PathBuf),
}

/// Why a swing cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum SwingError {
    /// The recording.
    #[error("{path}")]
    Csv {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        #[source]
        source: crate::csvio::CsvError,
    },
    /// The estimate.
    #[error("{path}")]
    Install {
        /// The drive.
        path: PathBuf,
        /// Why.
        #[source]
        source: compassd_model::install::InstallError,
    },
    /// The drive cannot be opened.
    #[error("{path}: cannot open")]
    Open {
        /// The drive.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The calibration file, or what `--gnss` needs.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// The stops contradict the declared mount.
    #[error(transparent)]
    Mount(#[from] MountMismatch),
    /// The recording is not a vehicle's drive: its stops' downs scatter like a module turned in the hand.
    #[error(
        "{path}: not a vehicle's drive: its {stops} stops' down scatters by {spread_deg:.0}° RMS about their mean \
         (a vehicle's stops, on level-ish ground, within {MAX_DRIVE_DOWN_SPREAD_DEG:.0}°), so no mount or \
         installation iron can be had from it and nothing was written; `swing` needs a drive of the vehicle with \
         the module bolted in: turns through every heading on level-ish ground, with stops of a few seconds \
         (a recording of the module turned in the hand is for `compassd calibrate --input`)"
    )]
    NotADrive {
        /// The recording.
        path: PathBuf,
        /// Stops found.
        stops: usize,
        /// The RMS angle of the stops' down from their mean down, degrees.
        spread_deg: f64,
    },
    /// The drive's turns contradict the declared mount's yaw.
    #[error(transparent)]
    MountYaw(#[from] mount_yaw::MountYawMismatch),
    /// The GNSS course puts the heading offset A beyond what a bracket turns: the mount's yaw is wrong.
    #[error(
        "the GNSS course puts the heading offset A at {offset_deg:+.1}° ± {sigma_deg:.1}° (1σ), beyond ±{limit_deg:.0}°: \
         the module is turned about the vertical from the mount {declared} (the stops' down cannot tell it); \
         nothing was written: check the module's x arrow and give --mount {fits}"
    )]
    CourseMountYaw {
        /// A from the course, degrees.
        offset_deg: f64,
        /// Its 1σ, degrees.
        sigma_deg: f64,
        /// The most A may be ([`mount_yaw::MAX_YAW_OFF_DEG`]), degrees.
        limit_deg: f64,
        /// The mount declared.
        declared: Mount,
        /// The declared mount turned by −A.
        fits: Mount,
    },
    /// The GNSS recording.
    #[error(transparent)]
    Gnss(#[from] GnssCsvError),
    /// The attitude estimator for the GNSS course refused its settings.
    #[error("the attitude estimator for the GNSS course")]
    Attitude(#[source] AttitudeError),
    /// The GNSS recording is not of this drive.
    #[error(
        "{path}: its fixes ({gnss_from_s:.1}-{gnss_to_s:.1} s) cover {overlap_pct:.0} % of the drive \
         ({drive_from_s:.1}-{drive_to_s:.1} s, the raw CSV's clock); nothing was written: give the GNSS \
         recording made with this drive, on the same clock (`compassd record` with location.source = \"gpsd\" \
         writes it beside the raw CSV)"
    )]
    GnssNotOverlapping {
        /// The GNSS recording.
        path: PathBuf,
        /// Its first and last fix, s.
        gnss_from_s: f64,
        /// Last fix, s.
        gnss_to_s: f64,
        /// The drive's first and last sample, s.
        drive_from_s: f64,
        /// Last sample, s.
        drive_to_s: f64,
        /// The share of the drive's span the fixes cover, %.
        overlap_pct: f64,
    },
    /// No heading offset from the GNSS course.
    #[error("{path}: the heading offset from the GNSS course")]
    HeadingOffset {
        /// The GNSS recording.
        path: PathBuf,
        /// Why.
        #[source]
        source: HeadingOffsetError,
    },
    /// The installation failed its quality gates; nothing was written.
    #[error(
        "{path}: the installation layer does not pass the quality gates, nothing was written to {output} \
         (--force writes it anyway): {}",
        .gates.iter().map(ToString::to_string).collect::<Vec<_>>().join("; ")
    )]
    GatesFailed {
        /// The drive.
        path: PathBuf,
        /// Where it would have gone.
        output: PathBuf,
        /// The gates failed.
        gates: Vec<InstallationGateFailure>,
    },
}

/// What a swing gives: the calibration with both layers, the judged installation, its method, and what to tell
/// the user besides the card.
#[derive(Debug, Clone)]
pub struct SwingOutcome {
    /// The module's calibration with the new `[installation]`.
    pub file: CalibrationFile,
    /// The installation judged by the stop rule and the gates.
    pub judged: InstallationOutcome,
    /// `swing` or `known_heading`.
    pub method: &'static str,
    /// Notes for the user (what was held, what could not be tested, A from the GNSS course).
    pub notes: Vec<String>,
}

/// Finds the stops of a drive, estimates the installation and judges it; the caller writes the file unless a
/// gate failed ([`SwingOutcome::judged`]).
pub fn swing(a: &SwingOptions) -> Result<SwingOutcome, SwingError> {
    let module = load_calibration(&a.calibration)?;
    let drive = read_drive(&a.input)?;
    let fixes = match &a.heading_offset {
        HeadingOffsetSource::Gnss(path) => Some(read_gnss_for_drive(path, &drive)?),
        _ => None,
    };
    swing_drive(&module, &drive, fixes.as_deref(), a)
}

/// [`swing`] on a drive already read: `module` the calibration file, `drive` its samples, `fixes` the GNSS
/// recording when `a.heading_offset` names one (its path is only for the messages).
pub fn swing_drive(
    module: &CalibrationFile,
    drive: &[Sample],
    fixes: Option<&[GnssFix]>,
    a: &SwingOptions,
) -> Result<SwingOutcome, SwingError> {
    let mut notes = Vec::new();
    let mount = a
        .mount
        .or_else(|| module.installation.as_ref().map(|i| i.mount()))
        .unwrap_or_default();
    let corrector = mount.mounted_corrector(&module.bench_corrector());
    let (stops, driving) = find_stops(&corrector, drive, &mount, a)?;
    let (judged, method) = fit_installation(module, &stops, a, &mut notes)?;
    // A tilt within the gross limit is told only once the stops fit one installation: the coverage and χ²
    // refusals come first (a wrong module's calibration tilts the stops' down as well).
    if judged.consistent() {
        let kept: Vec<_> = (0..stops.len().saturating_sub(driving))
            .filter(|i| !judged.rejected.contains(i))
            .map(|i| stops[i])
            .collect();
        check_tilt(&kept, &judged.installation, &mount)?;
    }
    let (inst, card) = (&judged.installation, &judged.card);
    let mut section = InstallationSection::from_estimate(inst, card, method);
    section.mount = Some(mount.to_string());
    match check_drive_mount_yaw(module, &section, drive, &mount) {
        Ok(None) => {}
        Ok(Some(note)) => notes.push(note),
        Err(e) if a.force => notes.push(forced(&e)),
        Err(e) => return Err(SwingError::MountYaw(e)),
    }
    if inst.hard_iron_dominates() {
        notes.push(format!(
            "note: the vehicle's hard iron ({:.1} µT horizontally) exceeds the horizontal field ({:.1} µT): \
             the heading without this installation layer was meaningless; with it, it is the vehicle's",
            inst.hard_iron_ut.xy().norm(),
            inst.reference.field_ut * inst.reference.dip_deg.to_radians().cos()
        ));
    }
    match &a.heading_offset {
        HeadingOffsetSource::Unknown => {}
        HeadingOffsetSource::ByHand(deg) => {
            section.heading_offset_deg = Some(*deg);
            section.heading_offset_sigma_deg = None;
            section.heading_offset_source = Some("by_hand".into());
        }
        HeadingOffsetSource::Gnss(path) => {
            let declination = a
                .declination_deg
                .ok_or(SetupError::Usage(ArgumentError::GnssWithoutDeclination))?;
            let est = heading_offset_from_course(
                module,
                &section,
                drive,
                fixes.unwrap_or_default(),
                declination,
            )
            .map_err(|e| match e {
                CourseError::Attitude(e) => SwingError::Attitude(e),
                CourseError::HeadingOffset(source) => SwingError::HeadingOffset {
                    path: path.clone(),
                    source,
                },
            })?;
            notes.push(course_offset_note(&est, declination));
            // The course sees the module's yaw in the vehicle whole (the stops do not): more than a bracket
            // turns is a wrong mount (`δ = magnetic − compass`: a Yaw90 module reads 90° more, A ≈ −90°).
            let limit_deg = mount_yaw::MAX_YAW_OFF_DEG;
            if est.offset_deg.abs() - 3.0 * est.sigma_deg > limit_deg {
                let err = SwingError::CourseMountYaw {
                    offset_deg: est.offset_deg,
                    sigma_deg: est.sigma_deg,
                    limit_deg,
                    declared: mount,
                    fits: mount_yaw::mount_turned(&mount, -est.offset_deg),
                };
                if !a.force {
                    return Err(err);
                }
                notes.push(forced(&err));
            }
            // The course checked the mount's yaw: a note that the drive could not is now wrong.
            notes.retain(|n| !n.contains("mount's yaw was NOT checked"));
            set_course_offset(&mut section, &est);
        }
    }
    if driving > 0 {
        notes.push(format!(
            "the stops do not go round: {driving} readings taken while driving fill the headings they miss \
             (intensity only; the vertical comes from the {} stops)",
            inst.poses - driving
        ));
    }
    if let Some((predicted, target)) = judged.short_of_target {
        notes.push(format!(
            "note: the predicted residual deviation {predicted:.2}° (1σ) is above the target {target:.2}° that a \
             live --calibrate --vehicle stops at: stop at more headings for a better card"
        ));
    }
    let file = module.clone().with_installation(section);
    Ok(SwingOutcome {
        file,
        judged,
        method,
        notes,
    })
}

/// A refusal that `--force` overrode, as the warning it becomes: its "nothing was written" is no longer true.
fn forced(e: &dyn std::fmt::Display) -> String {
    let text = e
        .to_string()
        .replace("nothing was written", "written anyway (--force)");
    format!("warning (--force): {text}")
}

/// The declared mount's yaw against the drive's turns ([`mount_yaw::check_mount_yaw`]), read through the
/// module layer and the new installation `section` (its mount `mount`): the stops' down cannot tell a module
/// turned about the vertical, the drive's turns can. A is left out: it is a few degrees, the mount's yaw is
/// checked against ±20°. One check for `swing` and the live `--calibrate --vehicle`.
pub fn check_drive_mount_yaw(
    module: &CalibrationFile,
    section: &InstallationSection,
    drive: &[Sample],
    mount: &Mount,
) -> Result<Option<String>, mount_yaw::MountYawMismatch> {
    let mut unturned = section.clone();
    unturned.mount = Some(mount.to_string());
    unturned.heading_offset_deg = None;
    unturned.heading_offset_sigma_deg = None;
    unturned.heading_offset_source = Some("unknown".into());
    let mut base = module.clone();
    base.installation = None;
    let layered = base.with_installation(unturned).corrector();
    mount_yaw::check_mount_yaw(&layered, drive, mount)
}

/// The drive's samples, as `compassd record` wrote them.
fn read_drive(path: &std::path::Path) -> Result<Vec<Sample>, SwingError> {
    let file = std::fs::File::open(path).map_err(|source| SwingError::Open {
        path: path.to_path_buf(),
        source,
    })?;
    let csv_err = |source| SwingError::Csv {
        path: path.to_path_buf(),
        source,
    };
    RawReader::new(std::io::BufReader::new(file))
        .map_err(csv_err)?
        .map(|row| row.map(|r| r.sample()).map_err(csv_err))
        .collect()
}

/// The most the stops of a vehicle's drive scatter in down about their mean, RMS degrees: road slopes and
/// camber are a few degrees, a steep ramp 15°; a module turned in the hand spreads its poses over the faces
/// (60° and more). The scatter does not depend on the mount (it is the stops' own), so a wrong mount is still
/// [`check_down`]'s to name.
pub const MAX_DRIVE_DOWN_SPREAD_DEG: f64 = 25.0;

/// The RMS angle between each stop's down and the stops' mean down, degrees (`None` without a stop, or when the
/// downs cancel: then they scatter over every direction, reported as 90°).
fn down_spread_deg(stops: &[compassd_model::install::VehiclePose]) -> Option<f64> {
    if stops.is_empty() {
        return None;
    }
    let sum = stops.iter().map(|p| p.down).sum::<Vector3<f64>>();
    let Some(mean) = sum.try_normalize(1e-9) else {
        return Some(90.0);
    };
    let ms = stops
        .iter()
        .map(|p| {
            let c = p.down.normalize().dot(&mean).clamp(-1.0, 1.0);
            c.acos().to_degrees().powi(2)
        })
        .sum::<f64>()
        / stops.len() as f64;
    Some(ms.sqrt())
}

/// The stops of the drive on the module layer `corrector` (mounted), checked against the declared mount, and
/// (without a known heading) the readings taken while driving where the stops do not go round: the poses and
/// how many of them were taken while driving.
fn find_stops(
    corrector: &Corrector,
    drive: &[Sample],
    mount: &Mount,
    a: &SwingOptions,
) -> Result<(Vec<compassd_model::install::VehiclePose>, usize), SwingError> {
    // A stop repeats another only when its heading is within 2°: a vehicle gives few attitudes.
    let mut detector = PoseDetector::new(DetectorSettings {
        min_separation_deg: 2.0,
        ..DetectorSettings::default()
    });
    for sample in drive {
        detector.push(*sample);
    }
    detector.finish();
    let stops = vehicle_poses(corrector, detector.poses());
    if let Some(spread_deg) = down_spread_deg(&stops).filter(|s| *s > MAX_DRIVE_DOWN_SPREAD_DEG) {
        return Err(SwingError::NotADrive {
            path: a.input.clone(),
            stops: stops.len(),
            spread_deg,
        });
    }
    check_down(&stops, mount)?;
    Ok(match a.known_heading_deg {
        Some(_) => (vehicle_poses(corrector, detector.poses()), 0),
        None => {
            // Every magnetometer reading too: where the stops do not go round, readings taken while driving
            // fill in.
            let samples: Vec<(f64, Vector3<f64>)> = drive.iter().map(|s| (s.t_s, s.mag)).collect();
            drive_poses(corrector, detector.poses(), &samples, a.reference)
        }
    })
}

/// The installation from the stops, judged by the gates: the one pipeline (as `--calibrate --vehicle` and the
/// service run it), or the hard iron at a known heading (only the deviation gate applies). Notes what was left
/// out or cannot be tested.
fn fit_installation(
    module: &CalibrationFile,
    stops: &[compassd_model::install::VehiclePose],
    a: &SwingOptions,
    notes: &mut Vec<String>,
) -> Result<(InstallationOutcome, &'static str), SwingError> {
    let install_err = |source| SwingError::Install {
        path: a.input.clone(),
        source,
    };
    if let Some(h) = a.known_heading_deg {
        let mut judged = judge_installation(
            &installation_settings(&a.gates),
            hard_iron_from_known_heading(stops, a.reference, h).map_err(install_err)?,
        );
        // One heading's stops fit the hard iron exactly: there is no redundancy to test, no χ² and no field
        // residual to gate. Only the predicted deviation is judged; say what is not.
        judged
            .failed_gates
            .retain(|g| matches!(g, InstallationGateFailure::HeadingError { .. }));
        notes.push(
            "note: a known-heading quick calibration fits the hard iron to one heading exactly: its consistency \
             cannot be tested (no χ², no field residual); swing a full circle for a checked installation"
                .into(),
        );
        return Ok((judged, "known_heading"));
    }
    let settings = installation_settings(&a.gates).with_module_field_sigma_ut(
        crate::calsetup::module_field_sigma_ut(module, a.reference.field_ut),
    );
    let o = calibrate_installation(&settings, stops, a.reference).map_err(install_err)?;
    if !o.rejected.is_empty() {
        let at: Vec<String> = o
            .rejected
            .iter()
            .map(|&i| format!("{:.1} s", stops[i].t_start_s))
            .collect();
        notes.push(format!(
            "{} stop(s) left out as disturbed (beyond their own noise against the others): at {}",
            o.rejected.len(),
            at.join(", ")
        ));
    }
    Ok((o, "swing"))
}

/// Why A cannot be had from the course.
#[derive(Debug, thiserror::Error)]
pub enum CourseError {
    /// The attitude estimator refused its settings.
    #[error("the attitude estimator for the GNSS course")]
    Attitude(#[source] AttitudeError),
    /// Too little straight driving, or a bad declination.
    #[error(transparent)]
    HeadingOffset(#[from] HeadingOffsetError),
}

/// The heading offset A from the GNSS course: the drive's headings with the new layers (`section`, its own A
/// left out) through the attitude estimator aided by the same fixes, against the course while straight.
pub fn heading_offset_from_course(
    module: &CalibrationFile,
    section: &InstallationSection,
    drive: &[Sample],
    fixes: &[GnssFix],
    declination_deg: f64,
) -> Result<HeadingOffset, CourseError> {
    let mut without = section.clone();
    without.heading_offset_deg = None;
    without.heading_offset_sigma_deg = None;
    without.heading_offset_source = Some("unknown".into());
    let mut base = module.clone();
    base.installation = None;
    let layered = base.with_installation(without);
    // The receiver's own velocity noise, never below the estimator's default (tuned on the simulator's
    // receiver): an estimator that trusts a noisy receiver's velocity more than it deserves reads its noise as
    // tilt, and the tilt as heading (issue 29: at 0.2 m/s that left up to 0.23° in A, seeds 1-10).
    let default_sigma = crate::attitude_setup::attitude_settings(&layered, Some(declination_deg))
        .gnss_velocity_sigma_mps;
    let velocity_sigma_mps = compassd_model::heading_offset::receiver_velocity_noise_mps(
        fixes,
        HeadingOffsetSettings::default().min_speed_mps,
    )
    .map_or(default_sigma, |s| s.max(default_sigma));
    let headings = aided_headings(&layered, drive, fixes, declination_deg, velocity_sigma_mps)?;
    // Each straight fix weighted by its residual's variance: the estimator's heading 1σ and the course's
    // noise at its speed.
    Ok(estimate_heading_offset_weighted(
        fixes,
        &headings,
        declination_deg,
        &HeadingOffsetSettings::default(),
        velocity_sigma_mps,
    )?)
}

/// The installation section with A from the GNSS course (`gnss_course`, with its 1σ).
pub fn set_course_offset(section: &mut InstallationSection, est: &HeadingOffset) {
    section.heading_offset_deg = Some(est.offset_deg);
    section.heading_offset_sigma_deg = Some(est.sigma_deg);
    section.heading_offset_source = Some("gnss_course".into());
}

/// What A from the course is, for the user: the value, its 1σ (from the stretches' scatter) and what it rests on.
pub fn course_offset_note(est: &HeadingOffset, declination_deg: f64) -> String {
    format!(
        "heading offset A {:+.2}° ± {:.2}° (1σ) from the GNSS course over {} straight fixes in {} stretches \
         (declination {declination_deg:+.2}°; course taken as heading: a land vehicle)",
        est.offset_deg, est.sigma_deg, est.fixes, est.stretches
    )
}

/// A GNSS recording for a drive: read, and refused unless it covers the drive ([`MIN_GNSS_OVERLAP`]).
pub fn read_gnss_for_drive(
    path: &std::path::Path,
    drive: &[Sample],
) -> Result<Vec<GnssFix>, SwingError> {
    let fixes = crate::gnss_csv::read_gnss_file(path)?;
    check_overlap(path, &fixes, drive)?;
    Ok(fixes)
}

/// The GNSS of a live drive (`--calibrate --vehicle --gpsd`): gpsd's fixes put on the module's clock as they
/// come (the offset between that clock and the host's, [`crate::gpsd_json::ClockMap`]), each epoch once, in
/// time order.
#[derive(Debug, Default)]
pub struct LiveGnss {
    clock: crate::gpsd_json::ClockMap,
    last_utc: Option<std::time::SystemTime>,
    /// The fixes so far, on the drive's clock.
    pub fixes: Vec<GnssFix>,
}

impl LiveGnss {
    /// A sample of the drive at device time `t_s`, received at host time `host`.
    pub fn sample(&mut self, t_s: f64, host: std::time::SystemTime) {
        self.clock.sample(t_s, host);
    }

    /// A fix from gpsd: kept when it is a new epoch, after a sample, later than the last and plausible.
    pub fn fix(&mut self, fix: &crate::gpsd_json::VelocityFix) {
        if self.last_utc.is_some_and(|t| fix.time <= t) {
            return;
        }
        self.last_utc = Some(fix.time);
        let Some(g) = self.clock.to_device(fix) else {
            return;
        };
        if self.fixes.last().is_some_and(|l| g.t_s <= l.t_s) || g.implausible().is_some() {
            return;
        }
        self.fixes.push(g);
    }
}

/// A from the GNSS course for a live drive (`--calibrate --vehicle`): the fixes gpsd gave during it and/or a
/// recording on its clock (`file`, refused unless it covers the drive), with the new installation `section`
/// (set to A with its 1σ). Returns what to tell the user.
pub fn course_offset_for_drive(
    module: &CalibrationFile,
    section: &mut InstallationSection,
    drive: &[Sample],
    live_fixes: &[GnssFix],
    file: Option<&std::path::Path>,
    declination_deg: f64,
) -> Result<String, SwingError> {
    let mut fixes = live_fixes.to_vec();
    if let Some(path) = file {
        fixes.extend(read_gnss_for_drive(path, drive)?);
        fixes.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        fixes.dedup_by(|a, b| (a.t_s - b.t_s).abs() < 1e-3);
    }
    let path = file.map_or_else(|| PathBuf::from("gpsd"), std::path::Path::to_path_buf);
    let est = heading_offset_from_course(module, section, drive, &fixes, declination_deg).map_err(
        |e| match e {
            CourseError::Attitude(e) => SwingError::Attitude(e),
            CourseError::HeadingOffset(source) => SwingError::HeadingOffset { path, source },
        },
    )?;
    set_course_offset(section, &est);
    Ok(course_offset_note(&est, declination_deg))
}

/// The attitude estimator's headings over the drive with `file`'s correction, aided by the fixes (as `apply
/// --gnss` and the service serve them): on a straight the plain tilt compensation reads the accelerating and
/// braking as tilt, degrees of heading that average out but widen the stretches' scatter, so A's 1σ.
pub(crate) fn aided_headings(
    file: &CalibrationFile,
    drive: &[Sample],
    fixes: &[GnssFix],
    declination_deg: f64,
    velocity_sigma_mps: f64,
) -> Result<Vec<(f64, f64, f64)>, CourseError> {
    let c = file.corrector();
    let mut settings = crate::attitude_setup::attitude_settings_without_heading_offset(
        file,
        Some(declination_deg),
    );
    settings.gnss_velocity_sigma_mps = velocity_sigma_mps;
    let mut estimator = compassd_model::attitude::AttitudeEstimator::new(settings)
        .map_err(CourseError::Attitude)?;
    let mut next_fix = fixes.iter().peekable();
    Ok(drive
        .iter()
        .filter_map(|s| {
            while let Some(f) = next_fix.next_if(|f| f.t_s <= s.t_s) {
                estimator.push_fix(*f);
            }
            let sample = compassd_model::attitude::AttitudeSample {
                t_s: s.t_s,
                accel_mps2: c.accel(&s.accel),
                field: c.mag(&s.mag),
            };
            estimator
                .push_sample(sample)
                .ok()
                .map(|e| (s.t_s, e.heading_deg, e.heading_sigma_deg))
        })
        .collect())
}

/// Least share of the drive's span a GNSS recording must cover to be the drive's.
pub const MIN_GNSS_OVERLAP: f64 = 0.5;

/// The GNSS recording `fixes` must be this drive's (`raw`: its samples): its fixes cover at least
/// [`MIN_GNSS_OVERLAP`] of the drive's span on the same clock. Another drive's file, or one on another clock
/// (wall time), would otherwise read as too little straight driving.
fn check_overlap(
    path: &std::path::Path,
    fixes: &[GnssFix],
    drive: &[Sample],
) -> Result<(), SwingError> {
    let span = |mut it: Box<dyn Iterator<Item = f64> + '_>| {
        let first = it.next().unwrap_or(f64::NAN);
        it.fold((first, first), |(a, b), t| (a.min(t), b.max(t)))
    };
    let (g0, g1) = span(Box::new(fixes.iter().map(|f| f.t_s)));
    let (d0, d1) = span(Box::new(drive.iter().map(|r| r.t_s)));
    // (f64::min and max pass a NaN over: no fixes cover nothing.)
    let covered = if fixes.is_empty() {
        0.0
    } else {
        (g1.min(d1) - g0.max(d0)).max(0.0)
    };
    let share = if d1 > d0 { covered / (d1 - d0) } else { 0.0 };
    if share >= MIN_GNSS_OVERLAP {
        return Ok(());
    }
    Err(SwingError::GnssNotOverlapping {
        path: path.to_path_buf(),
        gnss_from_s: g0,
        gnss_to_s: g1,
        drive_from_s: d0,
        drive_to_s: d1,
        overlap_pct: 100.0 * if share.is_finite() { share } else { 0.0 },
    })
}

/// How the module sits and its heading offset, for the summary.
pub fn mounting_summary(section: &InstallationSection) -> String {
    format!(
        "mount {} (module axes → vehicle axes); heading offset A {}\n",
        section.mount(),
        section.heading_offset_text()
    )
}

/// How `compassd swing` measures the heading offset A.
pub const SWING_A_ADVICE: &str =
    "not measured (heading offset A unknown, below): measure it from the GNSS course with --gnss FILE (a land \
     vehicle driving straight), or give it with --heading-offset-deg";

/// How A is measured after `compassd --calibrate --vehicle` given no GNSS.
pub const LIVE_A_ADVICE: &str = "not measured: give the GNSS to --calibrate --vehicle (--gpsd HOST:PORT, or --gnss FILE: a \
     recording on the drive's clock) to measure it from the course while the vehicle drives straight; else the \
     service learns it from gpsd's course while the vehicle drives straight \
     (location.source = \"gpsd\"; health.mode = \"auto\" writes it), or measure it with `compassd swing \
     --input drive.csv --gnss drive-gnss.csv` on a drive recorded with `compassd record` (with location.source = \
     \"gpsd\" it writes the GNSS beside the raw CSV, on its clock)";

/// The human-readable result: the layer, what was held, and the deviation card (A's advice: `compassd
/// swing`'s).
pub fn summary(inst: &Installation, card: &DeviationCard, method: &str) -> String {
    summary_with(inst, card, method, SWING_A_ADVICE)
}

/// [`summary`] with the advice on measuring A that the command can follow (`a_advice`).
pub fn summary_with(
    inst: &Installation,
    card: &DeviationCard,
    method: &str,
    a_advice: &str,
) -> String {
    let mut s = String::new();
    let h = inst.hard_iron_ut;
    let _ = writeln!(
        s,
        "installation ({method}) from {} poses (largest tilt {:.1}°), against F = {:.2} µT, dip {:.2}°",
        inst.poses, inst.max_tilt_deg, inst.reference.field_ut, inst.reference.dip_deg
    );
    if inst.field_rms_ut.is_finite() {
        let _ = writeln!(
            s,
            "  residuals: |m| − F RMS {:.3} µT, vertical RMS {:.3} µT, χ²/dof {:.2}",
            inst.field_rms_ut, inst.vertical_rms_ut, inst.chi2_reduced
        );
    }
    let _ = writeln!(
        s,
        "  hard iron {:.2}, {:.2}, {:.2} µT (body x forward, y right, z down)",
        h.x, h.y, h.z
    );
    let a = inst.soft_iron;
    for r in 0..3 {
        let _ = writeln!(
            s,
            "  soft iron row {}: {:.4} {:.4} {:.4}",
            r + 1,
            a[(r, 0)],
            a[(r, 1)],
            a[(r, 2)]
        );
    }
    for held in &inst.held {
        match held {
            // The model's text says A "needs a known heading": true of the field fit, but the command may
            // measure A from the course or take it by hand (`a_advice` says which); one line says both.
            Held::HeadingOffset => {
                let _ = writeln!(
                    s,
                    "  held: A (a constant heading offset, e.g. the module's yaw in the vehicle) at 0° in this \
                     iron fit and the card below: the field alone cannot see it; A is {a_advice}"
                );
            }
            Held::VerticalSoftIron => {
                let _ = writeln!(s, "  held: {held}");
            }
        }
    }
    // The iron's own A (an unsymmetric soft iron turns the field against the accelerometer) is seen by the
    // slopes; the module's yaw in the vehicle turns both and stays in the held offset.
    match (inst.soft_iron_rotation_deg(), inst.rotation_measured_rad) {
        (Some((r, sd)), _) => {
            let _ = writeln!(
                s,
                "  estimated from the slopes: the soft iron's rotation about the vertical (the iron's own A) \
                 {r:+.2}° ± {sd:.2}° (1σ, beyond {k:.0}σ of 0; in the card's A and every heading's 1σ); the \
                 module's yaw in the vehicle stays held",
                k = compassd_model::install::ROTATION_SIGNIFICANCE
            );
        }
        (None, Some((r, sd))) => {
            let _ = writeln!(
                s,
                "  held at 0: the soft iron's rotation about the vertical (the iron's own A), measured by the \
                 slopes at {:+.2}° ± {:.2}° (1σ), is not beyond {k:.0}σ of 0; {:.2}° (1σ) is added to every \
                 heading's 1σ",
                r.to_degrees(),
                sd.to_degrees(),
                inst.held_rotation_sigma_deg(),
                k = compassd_model::install::ROTATION_SIGNIFICANCE
            );
        }
        (None, None)
            if inst.parameter_names.len() > 3
                && inst
                    .held
                    .contains(&compassd_model::install::Held::HeadingOffset) =>
        {
            let _ = writeln!(
                s,
                "  the soft iron's rotation about the vertical (the iron's own A) is held with the offset: the \
                 stops' slopes ({:.1}° at most) do not fix it to {:.1}°",
                inst.max_tilt_deg,
                compassd_model::install::ROTATION_MAX_SIGMA_RAD.to_degrees()
            );
        }
        (None, None) => {}
    }
    let _ = writeln!(
        s,
        "deviation card (δ = magnetic − compass heading, east positive, level):"
    );
    let _ = writeln!(s, "  compass °   before °   after ° (1σ)");
    // A "before" that is NaN is a heading the uncorrected compass never reads (or reads twice): "—", not NaN.
    let or_dash = |v: f64, text: String| {
        if v.is_finite() {
            text
        } else {
            "—".to_owned()
        }
    };
    for i in 0..card.compass_heading_deg.len() {
        let _ = writeln!(
            s,
            "  {:>9.0}   {:>8}   {:>+6.2} ± {:.2}",
            card.compass_heading_deg[i],
            or_dash(card.before_deg[i], format!("{:+.2}", card.before_deg[i])),
            card.after_deg[i],
            card.after_sigma_deg[i]
        );
    }
    let names = ["A", "B", "C", "D", "E"];
    let mut before = String::new();
    let mut after = String::new();
    for (k, name) in names.iter().enumerate() {
        let (c, sd) = (
            card.coefficients_before[k],
            card.coefficients_before_sigma[k],
        );
        let _ = write!(
            before,
            " {name} {}",
            or_dash(c + sd, format!("{c:+.2} ± {sd:.2}°"))
        );
        let _ = write!(
            after,
            " {name} {:+.2} ± {:.2}°",
            card.coefficients_after[k], card.coefficients_after_sigma[k]
        );
    }
    let _ = writeln!(s, "  before:{before}");
    if card.before_deg.iter().any(|d| !d.is_finite()) {
        let _ = writeln!(
            s,
            "  (—: the vehicle's hard iron exceeds the horizontal field, so without the correction the compass reads \
             some headings twice and others never: there is no deviation to print)"
        );
    }
    let _ = writeln!(s, "  after: {after}");
    s
}

/// The state of the drive after a stop: what is missing, and the estimate when there is one.
#[derive(Debug)]
pub struct DriveState {
    /// Static stops (without the readings taken while driving).
    pub stops: usize,
    /// Readings taken while driving that fill the headings the stops miss.
    pub driving: usize,
    /// Heading sectors `[from, to)` with no stop, degrees.
    pub missing: Vec<(f64, f64)>,
    /// The installation judged by the stop rule and the gates, once the stops allow a fit.
    pub estimate: Option<InstallationOutcome>,
    /// The largest 1σ residual deviation over the card's headings, degrees.
    pub predicted_deg: Option<f64>,
}

impl DriveState {
    /// The state of a live swing after a stop: the stops so far (`poses`, on the module layer `module`), with
    /// the readings taken while driving where the stops do not go round, judged by the installation pipeline.
    pub fn after_stop(
        module: &Corrector,
        poses: &[Pose],
        samples: &[(f64, Vector3<f64>)],
        reference: LocalFieldRef,
        settings: &InstallationSettings,
    ) -> Self {
        // Where the stops do not go round, readings taken while driving fill in (intensity only).
        let (stops, driving) = drive_poses(module, poses, samples, reference);
        let mut missing = Vec::new();
        let estimate = match calibrate_installation(settings, &stops, reference) {
            Ok(o) => Some(o),
            // Judged in the installation-corrected frame (a large hard iron hides headings the vehicle drove).
            Err(InstallError::TooFewHeadings { missing: m, .. }) => {
                missing = m;
                None
            }
            Err(InstallError::TooFewPoses { .. }) => {
                missing = missing_heading_sectors_in(&stops, None);
                None
            }
            Err(e) => {
                tracing::debug!(error = %e, "installation fit not possible yet");
                None
            }
        };
        Self {
            stops: stops.len() - driving,
            driving,
            missing,
            predicted_deg: estimate.as_ref().map(|o| o.predicted_deg),
            estimate,
        }
    }

    /// What the driver should do next.
    pub fn instruction(&self) -> String {
        if !self.missing.is_empty() {
            let sectors: Vec<String> = self
                .missing
                .iter()
                .map(|(a, b)| format!("{a:.0}°-{b:.0}°"))
                .collect();
            return format!("drive and stop at headings {}", sectors.join(", "));
        }
        match &self.estimate {
            Some(o) if o.short_of_target.is_none() => "done: stay stopped".into(),
            _ => "stop at more headings (any)".into(),
        }
    }

    /// The progress line.
    pub fn line(&self, target_deg: f64) -> String {
        let predicted = self
            .predicted_deg
            .map_or("—".to_owned(), |p| format!("{p:.2}°"));
        let driving = if self.driving > 0 {
            format!(" (+{} while driving)", self.driving)
        } else {
            String::new()
        };
        format!(
            "{} | stops {}{driving} | residual deviation {predicted} (target {target_deg:.2}°)",
            self.instruction(),
            self.stops
        )
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use compassd_model::gnss::GnssFix;

    /// A refusal overridden by `--force` said "nothing was written" in its warning, though the file was written.
    #[test]
    fn a_forced_refusal_does_not_say_nothing_was_written() {
        let err = SwingError::CourseMountYaw {
            offset_deg: -88.8,
            sigma_deg: 0.4,
            limit_deg: mount_yaw::MAX_YAW_OFF_DEG,
            declared: Mount::NONE,
            fits: Mount::parse("Yaw90").unwrap(),
        };
        assert!(err.to_string().contains("nothing was written"));
        let warning = forced(&err);
        assert!(
            warning.starts_with("warning (--force): ")
                && !warning.contains("nothing was written")
                && warning.contains("written anyway (--force)")
                && warning.contains("--mount Yaw90"),
            "{warning}"
        );
    }

    fn fixes(from_s: f64, to_s: f64) -> Vec<GnssFix> {
        (0..)
            .map(|k| from_s + f64::from(k))
            .take_while(|t| *t <= to_s)
            .map(|t_s| GnssFix {
                t_s,
                speed_mps: 10.0,
                track_deg: Some(90.0),
                climb_mps: None,
            })
            .collect()
    }

    fn drive(from_s: f64, to_s: f64) -> Vec<Sample> {
        (0..)
            .map(|k| from_s + 0.1 * f64::from(k))
            .take_while(|t| *t <= to_s)
            .map(|t_s| Sample {
                t_s,
                accel: Vector3::z(),
                mag: Vector3::x(),
                bridge_offset: None,
                temperature_c: None,
            })
            .collect()
    }

    /// Issue 29 §5: a GNSS file that is not the drive's (another drive, or wall-clock times) is refused with
    /// the spans and the fix; the drive's own is taken.
    #[test]
    fn a_gnss_file_that_does_not_overlap_the_drive_is_refused_saying_why() {
        let path = std::path::Path::new("gnss.csv");
        let d = drive(100.0, 700.0);
        assert!(check_overlap(path, &fixes(110.0, 690.0), &d).is_ok());
        for (from, to) in [(800.0, 1400.0), (1.7e9, 1.7e9 + 600.0), (600.0, 1200.0)] {
            let err = check_overlap(path, &fixes(from, to), &d).unwrap_err();
            let text = err.to_string();
            assert!(
                matches!(err, SwingError::GnssNotOverlapping { .. })
                    && text.contains("nothing was written")
                    && text.contains("same clock"),
                "{text}"
            );
        }
        assert!(check_overlap(path, &[], &d).is_err());
    }

    /// A truck's hard iron beyond the horizontal field: the card's "before" has no value at some headings;
    /// it printed `NaN ± NaN°`, now a dash and the reason.
    #[test]
    fn a_card_whose_before_the_compass_never_reads_prints_a_dash_not_nan() {
        use compassd_model::install::{deviation_card, LocalFieldRef};
        let mut inst = Installation::neutral(LocalFieldRef {
            field_ut: 50.0,
            dip_deg: 60.0,
        });
        inst.hard_iron_ut = Vector3::new(30.0, 0.0, 0.0);
        let card = deviation_card(&inst);
        assert!(card.before_deg.iter().any(|d| d.is_nan()));
        let text = summary(&inst, &card, "test");
        assert!(!text.contains("NaN"), "{text}");
        assert!(
            text.contains('—') && text.contains("exceeds the horizontal field"),
            "{text}"
        );
    }

    /// `swing --gnss` printed "held at 0°, it needs a known heading" for A, then A from the course: one line
    /// now says that the iron fit holds A at 0° and where A comes from.
    #[test]
    fn the_held_heading_offset_says_where_a_comes_from_once() {
        use compassd_model::install::{deviation_card, LocalFieldRef};
        let inst = Installation::neutral(LocalFieldRef {
            field_ut: 50.0,
            dip_deg: 60.0,
        });
        assert!(inst.held.contains(&Held::HeadingOffset));
        let card = deviation_card(&inst);
        let text = summary_with(
            &inst,
            &card,
            "swing",
            "measured from the GNSS course (below)",
        );
        assert!(!text.contains("needs a known heading"), "{text}");
        let a_lines: Vec<&str> = text
            .lines()
            .filter(|l| l.contains("heading offset, e.g."))
            .collect();
        assert_eq!(a_lines.len(), 1, "{text}");
        assert!(
            a_lines[0].contains("at 0° in this iron fit")
                && a_lines[0].ends_with("A is measured from the GNSS course (below)"),
            "{text}"
        );
        // Without a source, the advice.
        let text = summary(&inst, &card, "swing");
        assert!(text.contains("A is not measured (heading offset A unknown, below): measure it from the GNSS course with --gnss FILE"), "{text}");
    }

    /// A hand-held recording's stops scatter over the faces; a vehicle's stay within a few degrees of level.
    #[test]
    fn the_stops_down_spread_tells_a_drive_from_a_hand_held_recording() {
        let pose = |down: Vector3<f64>| compassd_model::install::VehiclePose {
            t_start_s: 0.0,
            down: down.normalize(),
            field_ut: Vector3::zeros(),
            field_sigma_ut: 0.1,
            down_sigma_rad: 0.001,
        };
        let drive: Vec<_> = (0..8)
            .map(|k| pose(Vector3::new(0.05 * f64::from(k % 3) - 0.05, 0.03, 1.0)))
            .collect();
        let spread = down_spread_deg(&drive).unwrap();
        assert!(spread < 5.0, "{spread}");
        let faces = [
            Vector3::x(),
            -Vector3::x(),
            Vector3::y(),
            -Vector3::y(),
            Vector3::z(),
            -Vector3::z(),
        ];
        let hand: Vec<_> = faces.iter().map(|d| pose(*d)).collect();
        assert!(down_spread_deg(&hand).unwrap() > MAX_DRIVE_DOWN_SPREAD_DEG);
        assert_eq!(down_spread_deg(&[]), None);
    }
}

#[cfg(test)]
mod alignment_tests;
pub mod mount_yaw;
