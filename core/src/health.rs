//! Calibration health, judged on the static poses the service sees (|field| against Q, dip against the
//! calibration's dip, bridge-offset drift), and the decision to recalibrate automatically.
//!
//! * **Temperature.** Field and dip are judged against the temperature-compensated expectation
//!   ([`health_at`]): the calibration's own temperature model, or, for a calibration without one, the
//!   `[calibration]` prior about the first pose's temperature (the calibration is taken to hold there). The
//!   field limit widens by what the model's own uncertainty allows at the pose's temperature. A healthy module
//!   then reads ok across a 60 °C swing, where |field| against Q alone is off by over 10 %.
//!
//! * **Hysteresis.** The state changes only when `health.confirm_poses` consecutive poses disagree with it
//!   *and* they span at least `health.confirm_s` of device time. One pose near a steel object, or two poses
//!   taken in the same breath, never flip it; a hard-iron change shows at almost every orientation, so the run
//!   of disagreeing poses builds up within a few poses.
//! * **Change point.** When degraded, the pose sequence is split where the per-pose verdict changes from
//!   "fits" to "off" (the maximum of the CUSUM of ±1 per pose: the split that leaves the fewest poses on the
//!   wrong side; ties go to the later split). Only poses after the split are used, less the one at the split
//!   (it may straddle the change). Poses from before and after a change are never mixed.
//! * **Persistence.** Nothing is written before the change has lasted `health.persist_s`: a disturbance that
//!   goes away again (a truck parked alongside) must not leave its calibration in the module.
//! * **Never worse.** A candidate is calibrated by the one pipeline ([`calibrate_poses`]: the stop rule and
//!   gates of `--calibrate`) from the post-change poses less the most recent [`HOLDOUT_POSES`], and judged
//!   against the calibration in force on those held-out poses: it is written only if it fits them better
//!   (field residual, dip, and the heading error the residual field-vector error implies) and within the
//!   warning limits, and passes the gates.
//! * **No flood.** "Not yet" is logged at most once per [`NOT_YET_INTERVAL_S`] of device time, as one line
//!   with the count of times it applied; each refusal is logged once per episode.
//! * **Rate limit.** At most one automatic write per `health.min_interval_s` of device time (within one
//!   connection: the monitor starts afresh when the module reconnects).
//! * **A vehicle** (issue 10 §4). When every post-change pose is level (within [`LEVEL_SPREAD_DEG`]: yaw
//!   only), the 24-parameter calibration is not determined, and only the installation layer is re-estimated
//!   ([`fit_installation`], as `compassd swing`) on the module layer of the calibration in force, with the
//!   residual deviation as the predicted heading error, the same field-residual gate and a χ² test at 99.9 %.
//!   A vehicle parked beside a disturbance sees one heading and never gets there ("too few headings": a
//!   disturbed place, not a changed vehicle); stops whose field changes from place to place fail the χ² test.
//!   In `suggest` mode the deviation the calibration in force now leaves is logged once per episode.
//! * **An installation never swung** (issue 29 §4). A module in a vehicle whose calibration has no
//!   installation layer ([`HealthSettings::in_vehicle`]) has its field judged on every sample, driving too
//!   (the magnetometer does not feel the vehicle's acceleration): once the median of `(|field| − Q)/Q` over
//!   [`UNSWUNG_WINDOW_S`] (or a static pose's dip) is beyond the warning limits, health is degraded at once,
//!   "installation not calibrated", with the swing as the advice; the heading's 1σ covers the deviation such
//!   iron can cause ([`unswung_heading_sigma_deg`]), and before any evidence the deviation of the largest iron
//!   the limits would not show ([`HealthMonitor::field_sigma_deg`]; [`FieldCheck`], the rule `apply` widens by too). A module in a vehicle is never advised
//!   the hand-held calibration.
//! * **Temperature over days** (issue 14 §3). While health is ok, the poses that fit are kept, spread over
//!   temperature and across restarts ([`TemperatureStore`]). Every [`TEMPERATURE_TRY_EVERY`] new poses, with
//!   `health.mode = "auto"`, the temperature coefficients are re-estimated from them with the rest of the
//!   calibration held ([`refine_temperature`]: only the coefficients these poses determine better than the
//!   calibration in force knows them; on a vehicle's level stops, what yaw-only data can see). Every
//!   [`TEMPERATURE_HOLDOUT_EVERY`]-th 2 °C bin of temperature, and the coldest and the warmest, are held out
//!   whole; only if, temperature-compensated, the candidate's implied heading error on those is below
//!   [`TEMPERATURE_MARGIN`] × the model in force's is the model fitted on every kept pose written (same
//!   verified write, same rate limit). A pose is kept only while health is ok and
//!   once `health.confirm_poses` later poses agree. The calibration id is unchanged (it names the 24 parameters); the file's
//!   `[temperature]` and a schema-2 module's temperature slots change.

use std::collections::VecDeque;
use std::path::Path;

use compassd_config::{HealthMode, HealthPolicy};
use compassd_model::calibrate::{Corrector, MIN_CALIBRATION_POSES};
use compassd_model::install::{deviation_card, fit_installation, vehicle_poses, LocalFieldRef};
use compassd_model::install_pipeline::{
    calibrate_installation, InstallationGateFailure, InstallationSettings,
};
use compassd_model::pipeline::{calibrate_poses, PipelineSettings};
use compassd_model::pose::{DetectorSettings, Pose, PoseDetector, PoseEvent, Sample};
use compassd_model::temperature::{health_at, TemperatureModel, TemperatureSettings};
use compassd_model::temperature_model::corrector_at_temperature;
use compassd_model::temperature_refine::{
    refine_temperature, PlaceReference, RefineSettings, Refinement,
};
use nalgebra::Vector3;

use crate::active::ActiveCalibration;
use crate::calfile::{CalibrationFile, InstallationSection, TemperatureSection};
use crate::calsetup::References;
use crate::output::{CalibrationHealth, InstallationState};
use crate::temperature_store::TemperatureStore;

/// The pose detector of the health monitor: every static interval is a pose, including one at an orientation
/// seen before. Health is judged over time, and a vehicle stops at the same headings again and again; the
/// calibration pipeline applies its own repeat rule to the poses it is given.
fn detector_settings() -> DetectorSettings {
    DetectorSettings {
        min_separation_deg: 0.0,
        ..DetectorSettings::default()
    }
}

/// Poses kept for the health judgement and the change-point search.
const HISTORY_POSES: usize = 240;

/// Most recent post-change poses held out of the candidate's fit to compare it with the calibration in force.
pub const HOLDOUT_POSES: usize = 4;

/// `conditions.source` of an automatic recalibration's file.
pub const AUTO_SOURCE: &str = "compassd run (automatic)";

/// `conditions.source` of a file whose temperature model alone was re-estimated automatically (its 24
/// parameters are those of the calibration before).
pub const AUTO_TEMPERATURE_SOURCE: &str =
    "compassd run (automatic: temperature model re-estimated over days)";

/// A temperature re-estimate is written only when its implied heading error on the held-out poses is below
/// this fraction of the model in force's.
pub const TEMPERATURE_MARGIN: f64 = 0.9;

/// Device time between two "not yet" lines, seconds.
pub const NOT_YET_INTERVAL_S: f64 = 60.0;

/// New poses kept between two tries of the temperature re-estimation.
pub const TEMPERATURE_TRY_EVERY: usize = 20;

/// Every this-many-th kept pose, in order of temperature, is held out of the temperature re-estimation.
pub const TEMPERATURE_HOLDOUT_EVERY: usize = 5;

/// One static pose judged against the calibration in force.
#[derive(Debug, Clone, Copy)]
pub struct Judged {
    /// The pose.
    pub pose: Pose,
    /// (|field| − Q) / Q, %.
    pub field_pct: f64,
    /// Dip − the calibration's dip, degrees.
    pub dip_dev_deg: f64,
    /// What the temperature model's own uncertainty adds to the field limit at this pose's temperature, %.
    pub field_tolerance_pct: f64,
}

/// How well a calibration fits a set of poses: RMS field residual (% of Q), RMS dip deviation (°), and the RMS
/// heading error that the smallest field-vector error explaining both would cause if it lay across the
/// horizontal field (°).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fit {
    /// RMS of (|field| − Q) / Q, %.
    pub field_rms_pct: f64,
    /// RMS dip deviation, degrees.
    pub dip_rms_deg: f64,
    /// RMS heading error those imply, degrees.
    pub heading_rms_deg: f64,
}

/// The fit of `corrector` to `poses` against the field `field_ut` and dip `dip_deg`, each pose corrected at its
/// temperature with `model` when there is one (the comparison is of calibrations as they are applied); `None`
/// when no pose gives an attitude.
pub fn fit(
    corrector: &Corrector,
    model: Option<&TemperatureModel>,
    field_ut: f64,
    dip_deg: f64,
    poses: &[Pose],
) -> Option<Fit> {
    let (mut f2, mut d2, mut h2, mut n) = (0.0, 0.0, 0.0, 0usize);
    let horizontal_ut = field_ut * dip_deg.to_radians().cos().abs().max(0.05);
    for p in poses {
        // A pose where the model has no solution is left out.
        let at_t = corrector_at_temperature(corrector, model, p.temperature_c);
        let Some(at) = at_t.and_then(|at_t| at_t.corrector.attitude(&p.accel, &p.mag)) else {
            continue;
        };
        let ef = at.field - field_ut;
        let ed = (at.dip_deg - dip_deg).to_radians() * field_ut;
        f2 += (100.0 * ef / field_ut).powi(2);
        d2 += (at.dip_deg - dip_deg).powi(2);
        h2 += ((ef * ef + ed * ed).sqrt() / horizontal_ut)
            .atan()
            .to_degrees()
            .powi(2);
        n += 1;
    }
    (n > 0).then(|| {
        let k = n as f64;
        Fit {
            field_rms_pct: (f2 / k).sqrt(),
            dip_rms_deg: (d2 / k).sqrt(),
            heading_rms_deg: (h2 / k).sqrt(),
        }
    })
}

/// Why the health of `cal` cannot be judged, with what to do; `None` when it can.
pub fn cannot_judge(cal: Option<&ActiveCalibration>, state_dir: &Path) -> Option<String> {
    let current = state_dir.join("calibration.toml");
    let Some(cal) = cal else {
        return Some(
            "no calibration: the module holds none and the state directory has none; run `compassd --calibrate`"
                .into(),
        );
    };
    let id = cal.id.as_deref().unwrap_or("?");
    if cal.dip_deg.is_none() {
        return Some(format!(
            "the module's calibration {id} is not in the state directory ({}): its field and dip are unknown; \
             run `compassd --calibrate` with this configuration (it records it there), or copy the \
             calibration.toml of that run to {}",
            state_dir.display(),
            current.display()
        ));
    }
    if cal.field_ut.is_none() {
        return Some(format!(
            "calibration {id} was made without the local field: calibrate again with --field-ut or a location \
             (--lat/--lon, or [location] in the configuration)"
        ));
    }
    None
}

/// The `[health]` settings the monitor uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HealthSettings {
    /// `health.mode`: off, report, suggest or auto.
    pub mode: HealthMode,
    /// `health.field_residual_warn_pct`: the field-intensity limit, % of Q.
    pub field_residual_warn_pct: f64,
    /// `health.dip_warn_deg`: the dip limit, degrees.
    pub dip_warn_deg: f64,
    /// `health.bridge_offset_drift_warn_counts`: the bridge-offset drift limit, counts.
    pub offset_warn_counts: f64,
    /// `health.confirm_poses`: consecutive poses that must agree before the state changes (at least 1).
    pub confirm_poses: usize,
    /// `health.confirm_s`: and the time they must span, seconds.
    pub confirm_s: f64,
    /// `health.persist_s`: how long degraded must last before a recalibration, seconds.
    pub persist_s: f64,
    /// `health.min_interval_s`: the least time between automatic writes, seconds.
    pub min_interval_s: f64,
    /// The temperature prior a calibration without a temperature model is judged with (about the first pose's
    /// temperature); `None`: such a calibration is judged uncompensated.
    pub prior: Option<TemperatureSettings>,
    /// The module sits in a vehicle (a mount, or `installation.vehicle`): the advice is the swing, never the
    /// hand-held calibration.
    pub vehicle: bool,
    /// In a vehicle, and the calibration in force has no installation layer: the field is judged on every
    /// sample, driving too ([`HealthMonitor::unswung`]).
    pub unswung_check: bool,
}

impl HealthSettings {
    /// The settings of a `[health]` section's policy (no temperature prior).
    pub fn new(c: &HealthPolicy) -> Self {
        Self {
            mode: c.mode,
            field_residual_warn_pct: c.field_residual_warn_pct,
            dip_warn_deg: c.dip_warn_deg,
            offset_warn_counts: c.offset_warn_counts,
            confirm_poses: c.confirm_poses,
            confirm_s: c.confirm.as_secs_f64(),
            persist_s: c.persist.as_secs_f64(),
            min_interval_s: c.min_interval.as_secs_f64(),
            prior: None,
            vehicle: false,
            unswung_check: false,
        }
    }

    /// For a module in a vehicle (`vehicle`), whose calibration in force has an installation layer
    /// (`swung`) or not: without one, the check of an installation never swung.
    pub fn in_vehicle(mut self, vehicle: bool, swung: bool) -> Self {
        self.vehicle = vehicle;
        self.unswung_check = vehicle && !swung;
        self
    }

    /// What to run to recalibrate: the swing for a module in a vehicle, else the hand-held calibration.
    fn advice(&self) -> &'static str {
        if self.vehicle {
            "swing the vehicle: `compassd --calibrate --vehicle` or `compassd swing`"
        } else {
            "run `compassd --calibrate`"
        }
    }

    /// With the temperature prior of `[calibration]` for calibrations that have no temperature model.
    pub fn with_prior(mut self, prior: TemperatureSettings) -> Self {
        self.prior = Some(prior);
        self
    }
}

/// What the monitor decided about an automatic recalibration at a new pose.
#[derive(Debug)]
pub enum Plan {
    /// Nothing to do (not degraded, not `auto`, or waiting quietly).
    Idle,
    /// Write this candidate (it passed the gates and fits the held-out poses better).
    Write(Box<Candidate>),
}

/// Which layers an automatic recalibration re-estimated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layer {
    /// The module's calibration (the 24 parameters), from poses at many orientations.
    Full,
    /// Only the vehicle's installation layer, from level stops at many headings (the module layer kept).
    Installation,
    /// Only the temperature coefficients, from the poses kept over days (the 24 parameters kept).
    Temperature,
}

impl Layer {
    /// What the layer is, for logs and the status board.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Full => "module calibration",
            Self::Installation => "installation layer only (level stops: a vehicle)",
            Self::Temperature => "temperature coefficients only (poses kept over days)",
        }
    }
}

/// A calibration to write, and what it was made from.
#[derive(Debug)]
pub struct Candidate {
    /// The calibration file to write and record.
    pub file: CalibrationFile,
    /// The layers it re-estimated.
    pub layer: Layer,
    /// Its field Q, µT, and dip, degrees: the health reference from now on.
    pub field_ut: f64,
    /// Its dip, degrees.
    pub dip_deg: f64,
    /// Its predicted 1σ heading error, degrees.
    pub predicted_heading_error_deg: f64,
    /// Device time of the first and last pose fitted, seconds.
    pub first_pose_t_s: f64,
    /// Device time of the last pose fitted, seconds.
    pub last_pose_t_s: f64,
    /// Poses fitted.
    pub poses: usize,
    /// The fit on the held-out poses: of the calibration in force and of the candidate.
    pub before: Fit,
    /// The candidate's fit on the same held-out poses.
    pub after: Fit,
}

/// The calibration in force as the comparison sees it.
#[derive(Debug, Clone, Copy)]
struct Reference<'a> {
    corrector: &'a Corrector,
    temperature: Option<&'a TemperatureModel>,
    field_ut: f64,
    dip_deg: f64,
}

/// A calibration proposed from `poses`, before the held-out comparison.
struct Proposal<'a> {
    file: CalibrationFile,
    layer: Layer,
    field_ut: f64,
    dip_deg: f64,
    predicted_heading_error_deg: f64,
    poses: &'a [Pose],
}

/// Fewest stops for the installation fit (its eight parameters, with room to judge them).
const INSTALLATION_MIN_STOPS: usize = 12;

/// Largest spread of the down direction over poses that are "level" (a vehicle on roads of a few degrees of
/// slope), degrees; hand-held poses spread over every orientation.
const LEVEL_SPREAD_DEG: f64 = 12.0;

/// Whether every pose's down direction is within [`LEVEL_SPREAD_DEG`] of their mean: a yaw-only vehicle.
fn level(corrector: &Corrector, poses: &[Pose]) -> bool {
    let downs: Vec<Vector3<f64>> = poses
        .iter()
        .filter_map(|p| corrector.accel(&p.accel).try_normalize(1e-12))
        .collect();
    let Some(mean) = downs.iter().sum::<Vector3<f64>>().try_normalize(1e-12) else {
        return false;
    };
    let cos = LEVEL_SPREAD_DEG.to_radians().cos();
    downs.len() >= 2 && downs.iter().all(|d| d.dot(&mean) >= cos)
}

/// One episode of degraded health: from the state turning degraded to it turning ok again.
#[derive(Debug, Default)]
struct Episode {
    /// Refusals already logged ("gates", "not better", "rate"), once per episode each.
    logged: Vec<&'static str>,
    /// `suggest`: the warning was given.
    suggested: bool,
}

/// "Not yet" messages, folded: the first is logged, then at most one line per [`NOT_YET_INTERVAL_S`].
#[derive(Debug, Default)]
struct NotYet {
    last_logged_t: Option<f64>,
    since: u64,
}

impl NotYet {
    fn note(&mut self, t: f64, why: &str) {
        self.since += 1;
        if self
            .last_logged_t
            .is_some_and(|last| t - last < NOT_YET_INTERVAL_S)
        {
            return;
        }
        tracing::info!(target: "compassd::health", times_since_last_line = self.since,
            "automatic recalibration not yet possible: {why}"
        );
        self.last_logged_t = Some(t);
        self.since = 0;
    }
}

/// Device time over which the field of every sample (driving too: the magnetometer does not feel the
/// vehicle's acceleration) is judged for an installation never swung, seconds.
pub const UNSWUNG_WINDOW_S: f64 = 10.0;

/// Fewest samples in [`UNSWUNG_WINDOW_S`] for a judgement.
const UNSWUNG_MIN_SAMPLES: usize = 20;

/// The 1σ of a heading that could be anywhere (uniform on the circle: 180°/√3), degrees.
pub const UNKNOWN_HEADING_SIGMA_DEG: f64 = 103.92;

/// A module in a vehicle whose installation was never swung, and whose field disagrees with its calibration's:
/// the vehicle's own iron is there and uncorrected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Unswung {
    /// Median of (|field| − Q)/Q over the latest [`UNSWUNG_WINDOW_S`], %.
    pub field_pct: f64,
    /// The latest static pose's dip − the calibration's, degrees (0 before any).
    pub dip_dev_deg: f64,
    /// The 1σ heading error such iron can cause, degrees ([`unswung_heading_sigma_deg`]).
    pub heading_sigma_deg: f64,
}

/// The heading error an uncorrected iron can cause when the field disagrees with the calibration's by
/// `field_pct` % in intensity and `dip_dev_deg` in dip, against `field_ut` and `dip_deg`: the smallest field
/// error explaining both (`√(ΔF² + (F·Δdip)²)`, µT) is a hard iron at least that large, which turns a compass
/// by up to `asin(h/H)` wherever it lies across the horizontal field `H`. Beyond `H` the heading is not known
/// at all: [`UNKNOWN_HEADING_SIGMA_DEG`].
pub fn unswung_heading_sigma_deg(
    field_ut: f64,
    dip_deg: f64,
    field_pct: f64,
    dip_dev_deg: f64,
) -> f64 {
    let horizontal = field_ut * dip_deg.to_radians().cos().abs();
    let h = (field_pct / 100.0 * field_ut).hypot(field_ut * dip_dev_deg.to_radians());
    // NaN too: not known at all.
    match (h / horizontal).partial_cmp(&1.0) {
        Some(std::cmp::Ordering::Less) => (h / horizontal).asin().to_degrees(),
        _ => UNKNOWN_HEADING_SIGMA_DEG,
    }
}

/// The field of every sample against the calibration's, over [`UNSWUNG_WINDOW_S`]: the one rule the service
/// and `apply` widen a heading's 1σ by (the same samples give the same σ). Once the window's median of
/// `(|field| − Q)/Q` (or a static pose's dip) is beyond the warning limits, the iron (or the place) the
/// calibration does not correct is at least that large ([`unswung_heading_sigma_deg`]), and the σ follows the
/// largest disagreement seen. For an installation never swung (`unswung`) the σ is never below the deviation
/// of the largest iron the limits would not show, evidence or not; elsewhere (hand-held, or swung) it is
/// widened only once the field shows it.
#[derive(Debug, Clone)]
pub struct FieldCheck {
    /// `health.field_residual_warn_pct`, %.
    warn_pct: f64,
    /// `health.dip_warn_deg`, degrees.
    dip_warn_deg: f64,
    /// An installation never swung.
    unswung: bool,
    /// `(t_s, (|field| − Q)/Q %)`, oldest first.
    window: VecDeque<(f64, f64)>,
    /// The latest static pose's dip deviation, degrees.
    dip_dev_deg: Option<f64>,
    /// The calibration's field Q, µT, and dip, degrees, as last judged against.
    reference: Option<(f64, f64)>,
    /// The largest disagreement seen, once flagged.
    flagged: Option<Unswung>,
    /// The window's own while it is off the limits (`None` once back within them).
    current: Option<Unswung>,
}

impl FieldCheck {
    /// A check with the warning limits of `settings`; the floor when `settings.unswung_check`.
    pub fn new(settings: &HealthSettings) -> Self {
        Self {
            warn_pct: settings.field_residual_warn_pct,
            dip_warn_deg: settings.dip_warn_deg,
            unswung: settings.unswung_check,
            window: VecDeque::new(),
            dip_dev_deg: None,
            reference: None,
            flagged: None,
            current: None,
        }
    }

    /// The window's median, % (`None` while it spans less than the window or has too few samples).
    fn median_pct(&self) -> Option<f64> {
        let (first, last) = (self.window.front()?, self.window.back()?);
        if self.window.len() < UNSWUNG_MIN_SAMPLES || last.0 - first.0 < 0.9 * UNSWUNG_WINDOW_S {
            return None;
        }
        let mut v: Vec<f64> = self.window.iter().map(|w| w.1).collect();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied()
    }

    /// A static pose's dip − the calibration's, degrees.
    pub fn pose_dip(&mut self, dip_dev_deg: f64) {
        self.dip_dev_deg = Some(dip_dev_deg);
    }

    /// One sample's corrected field magnitude `field` (the calibration's unit) at device time `t_s`, against
    /// the calibration's field `q` and dip `dip0_deg`. `Some(first)` when the field is off the limits now
    /// (`first`: for the first time); `None` when it is not (or not judged yet).
    pub fn push(&mut self, t_s: f64, field: f64, q: f64, dip0_deg: f64) -> Option<bool> {
        self.reference = Some((q, dip0_deg));
        let pct = 100.0 * (field - q) / q;
        if !pct.is_finite() {
            return None;
        }
        self.window.push_back((t_s, pct));
        while self
            .window
            .front()
            .is_some_and(|w| t_s - w.0 > UNSWUNG_WINDOW_S)
        {
            self.window.pop_front();
        }
        let field_pct = self.median_pct()?;
        let dip_dev_deg = self.dip_dev_deg.unwrap_or(0.0);
        let off = field_pct.abs() > self.warn_pct || dip_dev_deg.abs() > self.dip_warn_deg;
        if !off {
            self.current = None;
            return None;
        }
        let now = Unswung {
            field_pct,
            dip_dev_deg,
            heading_sigma_deg: unswung_heading_sigma_deg(q, dip0_deg, field_pct, dip_dev_deg),
        };
        self.current = Some(now);
        let first = self.flagged.is_none();
        if self
            .flagged
            .is_none_or(|f| now.heading_sigma_deg > f.heading_sigma_deg)
        {
            self.flagged = Some(now);
        }
        Some(first)
    }

    /// What the field showed, once off the limits.
    pub fn flagged(&self) -> Option<Unswung> {
        self.flagged
    }

    /// The 1σ a heading is widened by (in quadrature), degrees. An installation never swung: the largest the
    /// field has shown (the vehicle's iron does not go away while driving), never below the deviation of the
    /// largest iron the warning limits would not show (5° at the defaults and a dip of 60°). Elsewhere (swung,
    /// hand-held): what the window shows while it is off the limits (a magnet taken away, the σ is the
    /// calibration's again). `None`: nothing shown, or no sample judged yet.
    pub fn sigma_deg(&self) -> Option<f64> {
        if !self.unswung {
            return self.current.map(|f| f.heading_sigma_deg);
        }
        let shown = self.flagged.map(|f| f.heading_sigma_deg);
        let (q, dip) = self.reference?;
        let floor = unswung_heading_sigma_deg(q, dip, self.warn_pct, self.dip_warn_deg);
        Some(shown.map_or(floor, |s| s.max(floor)))
    }

    /// `sigma_deg` widened by [`Self::sigma_deg`] (in quadrature), degrees.
    pub fn widened_deg(&self, sigma_deg: f64) -> f64 {
        self.sigma_deg().map_or(sigma_deg, |u| sigma_deg.hypot(u))
    }
}

/// [`FieldCheck`] as `apply` runs it over a recording's rows: the static poses found as the service's health
/// finds them (its detector on the rows' own samples) and each pose's dip judged as the service judges it
/// ([`health_at`], with the calibration's own temperature model), so that a recording gives the σ the service
/// gave on the same samples.
#[derive(Debug)]
pub struct RecordingFieldCheck {
    check: FieldCheck,
    detector: PoseDetector,
}

impl RecordingFieldCheck {
    /// For a run with `settings` (`apply` has no configuration: `[health]`'s defaults, in a vehicle or not).
    pub fn new(settings: &HealthSettings) -> Self {
        Self {
            check: FieldCheck::new(settings),
            detector: PoseDetector::new(detector_settings()),
        }
    }

    /// One row's sample (uncorrected, as the module sends it), against the calibration `cal`; judged only when
    /// `cal` knows its field and dip, as the service's.
    pub fn push(&mut self, sample: Sample, cal: &ActiveCalibration) {
        let (Some(q), Some(dip0)) = (cal.field_ut, cal.dip_deg) else {
            return;
        };
        if let Some((_, m)) = cal.corrected_at(&sample.accel, &sample.mag, sample.temperature_c) {
            self.check.push(sample.t_s, m.norm(), q, dip0);
        }
        let Some(PoseEvent::Accepted(pose)) = self.detector.push(sample) else {
            return;
        };
        if self.detector.poses().len() > HISTORY_POSES {
            self.detector = PoseDetector::new(detector_settings());
        }
        if let Some(e) = health_at(&cal.corrector, cal.temperature.as_ref(), &pose, q, dip0) {
            self.check.pose_dip(e.dip_deviation_deg);
        }
    }

    /// The check so far.
    pub fn check(&self) -> &FieldCheck {
        &self.check
    }
}

/// The reason before the first judged pose.
const WAITING_FOR_POSES: &str = "judging: waiting for static poses";
/// The same in a vehicle never swung, whose field is judged while it moves too.
const WAITING_UNSWUNG: &str =
    "judging: the field on every sample (an installation never swung), the \
                               calibration's health at static poses (none yet)";

/// Health of the calibration judged on the static poses the service sees.
#[derive(Debug)]
pub struct HealthMonitor {
    settings: HealthSettings,
    detector: PoseDetector,
    history: VecDeque<Judged>,
    offset_baseline: Option<Vector3<f64>>,
    /// The health the outputs report.
    pub state: CalibrationHealth,
    /// Why the state is unknown (what to do), or what was measured when degraded.
    reason: Option<String>,
    /// Consecutive poses disagreeing with the state: how many, the first one's start time, and whether they
    /// are off.
    run: Option<(usize, f64, bool)>,
    /// The latest judged pose's residuals: field in %, dip deviation in degrees.
    pub last: Option<(f64, f64)>,
    episode: Option<Episode>,
    not_yet: NotYet,
    /// Device time of the last automatic write, seconds.
    last_write_t: Option<f64>,
    /// How long ago the calibration in force was written automatically (before this connection), seconds.
    written_ago_s: Option<f64>,
    /// The temperature a calibration without a temperature model is taken to hold at (the first pose's), °C.
    assumed_reference_c: Option<f64>,
    /// The poses that fit the calibration in force, kept over temperature for its temperature model.
    temperature: Option<TemperatureStore>,
    /// Temperature re-estimation messages already logged at info level (then at debug).
    temperature_logged: Vec<&'static str>,
    /// Poses that fit, waiting for `confirm_poses` later ones to agree before they are kept.
    pending: VecDeque<Pose>,
    /// The field of every sample against the calibration's (off with `health.mode = "off"`).
    field: Option<FieldCheck>,
}

impl HealthMonitor {
    /// A monitor for `cal`; `cannot` is why its health cannot be judged ([`cannot_judge`]).
    pub fn new(settings: HealthSettings, cannot: Option<String>) -> Self {
        let cannot = if settings.mode == HealthMode::Off {
            Some("health monitoring is off (health.mode = \"off\")".to_owned())
        } else {
            cannot
        };
        Self {
            settings,
            detector: PoseDetector::new(detector_settings()),
            history: VecDeque::new(),
            offset_baseline: None,
            state: CalibrationHealth::Unknown,
            reason: Some(cannot.unwrap_or_else(|| WAITING_FOR_POSES.into())),
            run: None,
            last: None,
            episode: None,
            not_yet: NotYet::default(),
            last_write_t: None,
            written_ago_s: None,
            assumed_reference_c: None,
            temperature: None,
            temperature_logged: Vec::new(),
            pending: VecDeque::new(),
            field: (settings.mode != HealthMode::Off).then(|| FieldCheck::new(&settings)),
        }
    }

    /// The installation was never swung and the field disagrees with the calibration's beyond its limits:
    /// what was measured and the heading's 1σ that the vehicle's iron can cause (served headings widen their
    /// σ by it).
    pub fn unswung(&self) -> Option<Unswung> {
        self.field
            .as_ref()
            .filter(|_| self.settings.unswung_check)
            .and_then(FieldCheck::flagged)
    }

    /// The 1σ a served heading is widened by, degrees ([`FieldCheck::sigma_deg`]): what the field shows
    /// against the calibration's; for an installation never swung never below the deviation of the largest iron
    /// the warning limits would not show (an unswung installation is never confident). `None`: nothing shown
    /// (swung or not in a vehicle), health off, or no sample judged yet.
    pub fn field_sigma_deg(&self) -> Option<f64> {
        self.field.as_ref()?.sigma_deg()
    }

    /// The RMS heading error that the judged poses' residuals imply against a calibration dip `dip_deg`,
    /// degrees: at each pose the smallest field-vector error explaining its field residual and dip deviation,
    /// taken across the horizontal field ([`fit`]'s rule, the largest heading error it can cause). The
    /// calibration's predicted heading error when its record, which has the fit's own, is not here (a module
    /// that applies its calibration itself). `None` before a pose is judged (no field or dip known, or no
    /// static pose yet).
    pub fn implied_heading_error_deg(&self, dip_deg: f64) -> Option<f64> {
        if self.history.is_empty() {
            return None;
        }
        let horizontal = dip_deg.to_radians().cos().abs().max(0.05);
        let sum: f64 = self
            .history
            .iter()
            .map(|j| {
                ((j.field_pct / 100.0).hypot(j.dip_dev_deg.to_radians()) / horizontal)
                    .atan()
                    .to_degrees()
                    .powi(2)
            })
            .sum();
        Some((sum / self.history.len() as f64).sqrt()).filter(|e| e.is_finite())
    }

    /// What a served heading says of the installation layer: `None` when the module is not in a vehicle;
    /// `NotCalibrated` once the field has flagged an installation never swung ([`HealthMonitor::unswung`]).
    pub fn installation_state(&self) -> Option<InstallationState> {
        if !self.settings.vehicle {
            return None;
        }
        Some(if self.unswung().is_some() {
            InstallationState::NotCalibrated
        } else if self.settings.unswung_check {
            InstallationState::Unswung
        } else {
            InstallationState::Swung
        })
    }

    /// A served heading's 1σ, degrees, widened by [`HealthMonitor::field_sigma_deg`] (in quadrature).
    pub fn widened_heading_sigma_deg(&self, sigma_deg: f64) -> f64 {
        self.field
            .as_ref()
            .map_or(sigma_deg, |f| f.widened_deg(sigma_deg))
    }

    /// New settings (the vehicle known only once the calibration file is): the check of an installation never
    /// swung starts afresh, or stops.
    pub fn set_settings(&mut self, settings: HealthSettings) {
        self.settings = settings;
        self.field = (settings.mode != HealthMode::Off).then(|| FieldCheck::new(&settings));
        // In a vehicle never swung the field is judged on every sample, not only at a stop (a boat has none).
        if settings.unswung_check
            && self.field.is_some()
            && self.reason.as_deref() == Some(WAITING_FOR_POSES)
        {
            self.reason = Some(WAITING_UNSWUNG.to_owned());
        }
    }

    /// Judges the field of one sample ([`FieldCheck`]); an installation never swung is degraded once it is off
    /// the limits, "installation not calibrated".
    fn check_field(&mut self, sample: &Sample, cal: Option<&ActiveCalibration>) {
        let (Some(u), Some(c)) = (self.field.as_mut(), cal) else {
            return;
        };
        let (Some(q), Some(dip0)) = (c.field_ut, c.dip_deg) else {
            return;
        };
        // No solution at this temperature (docs/protocol.md 5.6): nothing to judge.
        let Some((_, m)) = c.corrected_at(&sample.accel, &sample.mag, sample.temperature_c) else {
            return;
        };
        let Some(first) = u.push(sample.t_s, m.norm(), q, dip0) else {
            return;
        };
        let Some(f) = u.flagged() else {
            return;
        };
        let (field_pct, dip_dev_deg, sigma) = (f.field_pct, f.dip_dev_deg, f.heading_sigma_deg);
        if !self.settings.unswung_check {
            // Swung or hand-held: the static poses judge health; the σ covers what the field shows.
            if first {
                tracing::warn!(target: "compassd::health", field_residual_pct = field_pct,
                    dip_deviation_deg = dip_dev_deg, heading_sigma_deg = sigma,
                    "the field is {field_pct:+.1} % off the calibration's (median over {UNSWUNG_WINDOW_S:.0} s): \
                     iron or a place the calibration does not correct; the heading's 1σ covers the {sigma:.1}° \
                     it can cause"
                );
            }
            return;
        }
        if first {
            tracing::warn!(target: "compassd::health", field_residual_pct = field_pct,
                dip_deviation_deg = dip_dev_deg, heading_sigma_deg = sigma,
                "installation not calibrated: the field is {field_pct:+.1} % off the calibration's while the \
                 vehicle drives (its own iron, never swung); the heading's error from that iron is not measured \
                 (the field's mismatch alone implies {sigma:.0}° 1σ, the iron can deviate more; the served 1σ \
                 carries it): swing the vehicle with `compassd --calibrate --vehicle` (live) or `compassd swing` (a recorded drive)"
            );
        }
        self.state = CalibrationHealth::Degraded;
        self.reason = Some(self.unswung_reason());
        if self.episode.is_none() {
            self.episode = Some(Episode::default());
        }
    }

    /// The reason of an unswung installation, with what to do.
    fn unswung_reason(&self) -> String {
        match self.unswung() {
            Some(u) => format!(
                "installation not calibrated: field residual {:+.1} % while driving, dip off by {:+.1}° (the \
                 vehicle's own iron, never swung, its heading error not measured: the field's mismatch alone implies \
                 {:.0}° 1σ): swing the vehicle, `compassd --calibrate \
                 --vehicle` or `compassd swing`",
                u.field_pct, u.dip_dev_deg, u.heading_sigma_deg
            ),
            None => self.measured(),
        }
    }

    /// Keeps the poses that fit in `store` (that of the calibration in force) for its temperature model.
    pub fn with_temperature_store(mut self, store: TemperatureStore) -> Self {
        self.temperature = Some(store);
        self
    }

    /// The poses kept for the temperature model.
    #[cfg(test)]
    pub fn temperature_store(&self) -> Option<&TemperatureStore> {
        self.temperature.as_ref()
    }

    /// Logs a temperature re-estimation message at info level the first time for `key`, at debug after.
    fn temperature_note(&mut self, key: &'static str, why: &str) {
        if self.temperature_logged.contains(&key) {
            tracing::debug!(target: "compassd::health", "temperature model not re-estimated: {why}");
        } else {
            self.temperature_logged.push(key);
            tracing::info!(target: "compassd::health", "temperature model not re-estimated: {why}");
        }
    }

    /// Why the state is what it is, for the outputs and STATUS.
    pub fn reason(&self) -> Option<&str> {
        self.reason.as_deref()
    }

    /// `state` with its reason, for STATUS.
    #[cfg(test)]
    pub fn status_text(&self) -> String {
        match self.reason() {
            Some(r) => format!("health {}: {r}", self.state.as_str()),
            None => format!("health {}", self.state.as_str()),
        }
    }

    fn degraded(&self) -> bool {
        matches!(
            self.state,
            CalibrationHealth::Degraded | CalibrationHealth::RecalibrationSuggested
        )
    }

    /// Whether `j` is off by the warning limits (the field's widened by the temperature model's uncertainty).
    fn is_off(&self, j: &Judged) -> bool {
        j.field_pct.abs() > self.settings.field_residual_warn_pct + j.field_tolerance_pct
            || j.dip_dev_deg.abs() > self.settings.dip_warn_deg
    }

    /// Feeds a sample; returns the newly accepted pose (judged against `cal` when it can be judged).
    pub fn push(&mut self, sample: Sample, cal: Option<&ActiveCalibration>) -> Option<Pose> {
        self.check_field(&sample, cal);
        let Some(PoseEvent::Accepted(pose)) = self.detector.push(sample) else {
            return None;
        };
        // The detector's own list is bounded by resetting it.
        if self.detector.poses().len() > HISTORY_POSES {
            self.detector = PoseDetector::new(detector_settings());
        }
        if self.settings.mode == HealthMode::Off {
            return Some(pose);
        }
        self.check_offset(&pose);
        let cal = cal?;
        let (Some(q), Some(dip0)) = (cal.field_ut, cal.dip_deg) else {
            return Some(pose);
        };
        // Against the temperature-compensated expectation: the calibration's own model, else the prior about
        // the temperature of the first pose seen (the calibration is taken to hold there).
        if self.assumed_reference_c.is_none() {
            self.assumed_reference_c = pose.temperature_c;
        }
        let prior = match (&cal.temperature, self.settings.prior, cal.scales) {
            (Some(_), _, _) => None,
            (None, Some(prior), Some((accel_scale, mag_scale))) => {
                self.assumed_reference_c.map(|reference_c| {
                    TemperatureModel::from_prior(reference_c, &prior, &accel_scale, &mag_scale, 1.0)
                })
            }
            _ => None,
        };
        let model = cal.temperature.as_ref().or(prior.as_ref());
        let Some(e) = health_at(&cal.corrector, model, &pose, q, dip0) else {
            return Some(pose);
        };
        let j = Judged {
            pose,
            field_pct: e.field_residual_pct,
            dip_dev_deg: e.dip_deviation_deg,
            field_tolerance_pct: e.field_tolerance_pct,
        };
        self.last = Some((j.field_pct, j.dip_dev_deg));
        if let Some(u) = self.field.as_mut() {
            u.pose_dip(j.dip_dev_deg);
        }
        self.history.push_back(j);
        if self.history.len() > HISTORY_POSES {
            self.history.pop_front();
        }
        self.hysteresis(&j);
        // Only poses of a healthy module that fit the calibration in force tell its temperature behaviour, and
        // only once `confirm_poses` later poses agree (a change too small to show at this pose's heading shows
        // at the next ones; `enter` drops what is pending when health turns degraded).
        if self.temperature.is_some() {
            if self.state == CalibrationHealth::Ok && self.run.is_none() && !self.is_off(&j) {
                self.pending.push_back(pose);
                if self.pending.len() > self.settings.confirm_poses {
                    if let (Some(p), Some(store)) =
                        (self.pending.pop_front(), self.temperature.as_mut())
                    {
                        store.add(p);
                    }
                }
            } else if self.state != CalibrationHealth::Ok {
                self.pending.clear();
            }
        }
        Some(pose)
    }

    fn check_offset(&mut self, pose: &Pose) {
        let drift = match (pose.bridge_offset, self.offset_baseline) {
            (Some(o), Some(base)) => (o - base).abs().max(),
            (Some(o), None) => {
                self.offset_baseline = Some(o);
                0.0
            }
            _ => 0.0,
        };
        if drift > self.settings.offset_warn_counts {
            tracing::warn!(target: "compassd::health", offset_drift_counts = drift,
                "bridge offset drifted (temperature?); the set/reset reading removes it"
            );
            // Warned once per drift: the new level is the baseline from now on.
            self.offset_baseline = pose.bridge_offset;
        }
    }

    /// Changes the state only on evidence that persists over `confirm_poses` poses and `confirm_s` seconds.
    fn hysteresis(&mut self, j: &Judged) {
        // An installation never swung stays flagged: a pose at a heading where its iron happens to fit is no
        // evidence that it went away.
        if self.unswung().is_some() {
            self.run = None;
            self.state = CalibrationHealth::Degraded;
            self.reason = Some(self.unswung_reason());
            return;
        }
        let off = self.is_off(j);
        let agrees = self.state != CalibrationHealth::Unknown && off == self.degraded();
        if agrees {
            self.run = None;
            if off {
                self.reason = Some(self.measured());
            }
            return;
        }
        let (n, t0) = match self.run {
            Some((n, t0, dir)) if dir == off => (n + 1, t0),
            _ => (1, j.pose.t_start_s),
        };
        if n >= self.settings.confirm_poses && j.pose.t_end_s - t0 >= self.settings.confirm_s {
            self.run = None;
            self.enter(off);
        } else {
            self.run = Some((n, t0, off));
        }
    }

    fn measured(&self) -> String {
        let (f, d) = self.evidence();
        format!("field residual {f:+.1} %, dip off by {d:+.1}° (median of the latest poses)")
    }

    /// Median of the latest `confirm_poses` residuals: field %, dip °.
    fn evidence(&self) -> (f64, f64) {
        let n = self.settings.confirm_poses.max(3);
        let mut f: Vec<f64> = self
            .history
            .iter()
            .rev()
            .take(n)
            .map(|j| j.field_pct)
            .collect();
        let mut d: Vec<f64> = self
            .history
            .iter()
            .rev()
            .take(n)
            .map(|j| j.dip_dev_deg)
            .collect();
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(0.0)
        };
        (median(&mut f), median(&mut d))
    }

    fn enter(&mut self, off: bool) {
        if !off {
            if self.degraded() {
                tracing::info!(target: "compassd::health", "calibration health ok again: the field fits the calibration");
            } else {
                tracing::info!(target: "compassd::health", health = "ok", "calibration health");
            }
            self.state = CalibrationHealth::Ok;
            self.reason = None;
            self.episode = None;
            return;
        }
        let (f, d) = self.evidence();
        self.reason = Some(self.measured());
        self.pending.clear();
        let mut episode = Episode::default();
        if self.settings.mode == HealthMode::Suggest {
            self.state = CalibrationHealth::RecalibrationSuggested;
            episode.suggested = true;
            tracing::warn!(target: "compassd::health", field_residual_pct = f,
                dip_deviation_deg = d,
                "calibration degraded (field residual {f:+.1} %, dip off by {d:+.1}°): recalibration suggested: \
                 {}, or set health.mode = \"auto\"", self.settings.advice()
            );
        } else {
            self.state = CalibrationHealth::Degraded;
            tracing::warn!(target: "compassd::health", field_residual_pct = f,
                dip_deviation_deg = d,
                mode = ?self.settings.mode,
                "calibration degraded (field residual {f:+.1} %, dip off by {d:+.1}°)"
            );
        }
        self.episode = Some(episode);
    }

    /// The index of the first pose after the change point in `history` (see the module doc).
    fn change_point(&self) -> usize {
        // prefix(k) = Σ_{i<k} (+1 fits, −1 off); the split maximising it leaves the fewest poses misjudged.
        let (mut best_k, mut best, mut sum) = (0usize, 0i64, 0i64);
        for (i, j) in self.history.iter().enumerate() {
            sum += if self.is_off(j) { -1 } else { 1 };
            if sum >= best {
                best = sum;
                best_k = i + 1;
            }
        }
        best_k
    }

    /// The poses after the change point, less the one at it when there are poses before (it may straddle).
    pub fn post_change(&self) -> Vec<Pose> {
        let k = self.change_point();
        let skip = if k > 0 { k + 1 } else { 0 };
        self.history.iter().skip(skip).map(|j| j.pose).collect()
    }

    /// Logs `why` once per episode under `key`.
    fn refuse_once(&mut self, key: &'static str, why: &str) {
        if let Some(e) = self.episode.as_mut() {
            if !e.logged.contains(&key) {
                e.logged.push(key);
                tracing::info!(target: "compassd::health", "automatic recalibration refused: {why}");
            }
        }
    }

    /// At a new pose (`now_s`, device time): whether to write an automatic recalibration, and which. `auto` is
    /// the pipeline of `--calibrate` with its references; `file` the calibration file of the calibration in
    /// force (its module layer is kept when only the installation is re-estimated).
    pub fn plan(
        &mut self,
        now_s: f64,
        auto: Option<&(PipelineSettings, References)>,
        cal: &ActiveCalibration,
        file: Option<&CalibrationFile>,
    ) -> Plan {
        // An automatic write before this connection counts against the rate limit, whatever is written next.
        if let (None, Some(age)) = (self.last_write_t, self.written_ago_s.take()) {
            self.last_write_t = Some(now_s - age);
        }
        if self.state == CalibrationHealth::RecalibrationSuggested {
            self.suggest_deviation(cal, file);
            return Plan::Idle;
        }
        if self.settings.mode == HealthMode::Auto && self.state == CalibrationHealth::Ok {
            return self.plan_temperature(now_s, auto, cal, file);
        }
        if self.settings.mode != HealthMode::Auto || self.state != CalibrationHealth::Degraded {
            return Plan::Idle;
        }
        self.plan_recalibration(now_s, auto, cal, file)
    }

    /// How long until the rate limit (`health.min_interval_s`) allows the next automatic write, s; `None`
    /// when it allows one now.
    fn rate_limit_wait_s(&self, now_s: f64) -> Option<f64> {
        let last = self.last_write_t?;
        let wait = self.settings.min_interval_s - (now_s - last);
        (wait > 0.0).then_some(wait)
    }

    /// With health degraded: once the change has lasted `health.persist_s`, the installation re-estimated (a
    /// level vehicle) or the whole calibration from the poses since the change.
    fn plan_recalibration(
        &mut self,
        now_s: f64,
        auto: Option<&(PipelineSettings, References)>,
        cal: &ActiveCalibration,
        file: Option<&CalibrationFile>,
    ) -> Plan {
        let (Some(q), Some(dip0)) = (cal.field_ut, cal.dip_deg) else {
            return Plan::Idle;
        };
        let Some((settings, refs)) = auto else {
            self.refuse_once(
                "field",
                "the local field is not known: set location.field_ut or latitude_deg/longitude_deg",
            );
            return Plan::Idle;
        };
        if let Some(wait) = self.rate_limit_wait_s(now_s) {
            self.not_yet.note(
                now_s,
                &format!(
                    "at most one per health.min_interval_s = {:.0} s; the next in {wait:.0} s",
                    self.settings.min_interval_s
                ),
            );
            return Plan::Idle;
        }
        let post = self.post_change();
        let Some(first) = post.first() else {
            self.not_yet.note(now_s, "no pose after the change yet");
            return Plan::Idle;
        };
        let lasted = now_s - first.t_start_s;
        if lasted < self.settings.persist_s {
            self.not_yet.note(
                now_s,
                &format!(
                    "the change has lasted {lasted:.0} s of the {:.0} s it must last (health.persist_s)",
                    self.settings.persist_s
                ),
            );
            return Plan::Idle;
        }
        let reference = Reference {
            corrector: &cal.corrector,
            temperature: cal.temperature.as_ref(),
            field_ut: q,
            dip_deg: dip0,
        };
        if level(&cal.corrector, &post) {
            return self.plan_installation(now_s, settings, &post, reference, file);
        }
        self.plan_full(now_s, settings, refs, &post, reference)
    }

    /// The whole calibration from the poses since the change (`post`), as `--calibrate` makes it, the latest
    /// [`HOLDOUT_POSES`] held out to judge it against the calibration in force.
    fn plan_full(
        &mut self,
        now_s: f64,
        settings: &PipelineSettings,
        refs: &References,
        post: &[Pose],
        reference: Reference<'_>,
    ) -> Plan {
        let need = settings.stop.min_poses.max(MIN_CALIBRATION_POSES) + HOLDOUT_POSES;
        if post.len() < need {
            self.not_yet.note(
                now_s,
                &format!(
                    "{} static poses since the change, {need} needed ({HOLDOUT_POSES} held out to check the result); \
                     turn the module to new orientations",
                    post.len()
                ),
            );
            return Plan::Idle;
        }
        let (fit_poses, held_out) = post.split_at(post.len() - HOLDOUT_POSES);
        let outcome = match calibrate_poses(settings, fit_poses) {
            Ok(o) => o,
            Err(e) => {
                self.not_yet.note(
                    now_s,
                    &format!("{} poses since the change: {e}", fit_poses.len()),
                );
                return Plan::Idle;
            }
        };
        if let Some(why) = &outcome.missing {
            self.not_yet.note(
                now_s,
                &format!(
                    "the {} poses since the change do not meet the stop rule of --calibrate yet: {why}",
                    fit_poses.len()
                ),
            );
            return Plan::Idle;
        }
        if !outcome.passes() {
            let why: Vec<String> = outcome
                .failed_gates
                .iter()
                .map(ToString::to_string)
                .collect();
            self.refuse_once("gates", &format!("the quality gates: {}", why.join("; ")));
            return Plan::Idle;
        }
        let c = &outcome.calibration;
        let Some(new_file) = CalibrationFile::stamped(c, refs.conditions.clone()) else {
            return Plan::Idle;
        };
        let new_q = refs.conditions.field_ut.unwrap_or(reference.field_ut);
        self.judge(
            reference,
            Proposal {
                file: new_file,
                layer: Layer::Full,
                field_ut: new_q,
                dip_deg: c.alignment.dip_deg,
                predicted_heading_error_deg: c.predicted_heading_error_deg,
                poses: fit_poses,
            },
            held_out,
        )
    }

    /// `suggest` on a level vehicle: once the stops since the change go round, logs (once per episode) the
    /// deviation that the calibration in force now leaves: the installation those stops imply, against the one
    /// in force (none: a neutral one), as the coefficients of δ(ψ) = A + B sin ψ + C cos ψ + D sin 2ψ + E cos 2ψ.
    fn suggest_deviation(&mut self, cal: &ActiveCalibration, file: Option<&CalibrationFile>) {
        let (Some(q), Some(dip0), Some(file)) = (cal.field_ut, cal.dip_deg, file) else {
            return;
        };
        if self
            .episode
            .as_ref()
            .is_none_or(|e| e.logged.contains(&"deviation"))
        {
            return;
        }
        let post = self.post_change();
        if post.len() < INSTALLATION_MIN_STOPS || !level(&cal.corrector, &post) {
            return;
        }
        let stops = vehicle_poses(&file.module_corrector(), &post);
        let local = LocalFieldRef {
            field_ut: q,
            dip_deg: dip0,
        };
        let Ok(inst) = fit_installation(&stops, local) else {
            return;
        };
        let now = deviation_card(&inst).coefficients_before;
        // A hard iron beyond the horizontal field: the module layer's heading does not go round, no card.
        if !now.iter().all(|v| v.is_finite()) {
            return;
        }
        let in_force = file
            .installation
            .as_ref()
            .map_or([0.0; 5], |i| i.deviation_before_deg);
        let d: Vec<f64> = now.iter().zip(in_force).map(|(n, f)| n - f).collect();
        let max_deg = (0..360)
            .map(|k| {
                let psi = f64::from(k).to_radians();
                (d[0]
                    + d[1] * psi.sin()
                    + d[2] * psi.cos()
                    + d[3] * (2.0 * psi).sin()
                    + d[4] * (2.0 * psi).cos())
                .abs()
            })
            .fold(0.0, f64::max);
        if let Some(e) = self.episode.as_mut() {
            e.logged.push("deviation");
        }
        tracing::warn!(target: "compassd::health", stops = stops.len(),
            max_deviation_deg = max_deg,
            b_deg = d[1],
            c_deg = d[2],
            d_deg = d[3],
            e_deg = d[4],
            "the vehicle's deviation has changed: the calibration in force now leaves up to {max_deg:.1}° \
             (B {:+.2}°, C {:+.2}°, D {:+.2}°, E {:+.2}°; A needs a known heading); run `compassd swing`, or set \
             health.mode = \"auto\"",
            d[1],
            d[2],
            d[3],
            d[4]
        );
    }

    /// A yaw-only vehicle: only the installation layer is re-estimated (issue 10), on top of the module layer of
    /// the calibration in force, from the stops after the change, with the stop rule and gates of `--calibrate`
    /// in the installation's terms (the largest residual deviation 1σ as the predicted heading error, the
    /// field residual, the χ² test).
    fn plan_installation(
        &mut self,
        now_s: f64,
        settings: &PipelineSettings,
        post: &[Pose],
        reference: Reference<'_>,
        file: Option<&CalibrationFile>,
    ) -> Plan {
        let Some(file) = file else {
            self.refuse_once(
                "module file",
                "the poses are level (a vehicle): only the installation can be re-estimated, and that needs the \
                 calibration file of the module's calibration in the state directory",
            );
            return Plan::Idle;
        };
        let need = INSTALLATION_MIN_STOPS + HOLDOUT_POSES;
        if post.len() < need {
            self.not_yet.note(
                now_s,
                &format!(
                    "{} stops since the change, {need} needed ({HOLDOUT_POSES} held out to check the result); \
                     stop at more headings",
                    post.len()
                ),
            );
            return Plan::Idle;
        }
        let (fit_poses, held_out) = post.split_at(post.len() - HOLDOUT_POSES);
        let module = file.module_corrector();
        let stops = vehicle_poses(&module, fit_poses);
        let local = LocalFieldRef {
            field_ut: reference.field_ut,
            dip_deg: reference.dip_deg,
        };
        let outcome = match calibrate_installation(
            &InstallationSettings::from_pipeline(settings).with_module_field_sigma_ut(
                crate::calsetup::module_field_sigma_ut(file, reference.field_ut),
            ),
            &stops,
            local,
        ) {
            Ok(o) => o,
            Err(e) => {
                // Too few headings is also what a vehicle parked next to a disturbance sees: a disturbed place,
                // not a changed vehicle, until it turns.
                self.not_yet.note(
                    now_s,
                    &format!("{} stops since the change: {e}", stops.len()),
                );
                return Plan::Idle;
            }
        };
        // Stops that no one installation explains (the χ² gate): a disturbed place, not a changed vehicle.
        // Nothing is written however many stops follow.
        if let Some(g) = outcome
            .failed_gates
            .iter()
            .find(|g| matches!(g, InstallationGateFailure::Inconsistent { .. }))
        {
            self.refuse_once("disturbed place", &g.to_string());
            return Plan::Idle;
        }
        if let Some((predicted, target)) = outcome.short_of_target {
            self.not_yet.note(
                now_s,
                &format!(
                    "the installation from the {} stops since the change has a residual deviation of {predicted:.2}° \
                     (1σ), above the target {target:.2}°: stop at more headings",
                    stops.len(),
                ),
            );
            return Plan::Idle;
        }
        if !outcome.passes() {
            let failed: Vec<String> = outcome
                .failed_gates
                .iter()
                .map(ToString::to_string)
                .collect();
            self.refuse_once(
                "gates",
                &format!("the installation's quality gates: {}", failed.join("; ")),
            );
            return Plan::Idle;
        }
        let (inst, card, predicted) = (outcome.installation, outcome.card, outcome.predicted_deg);
        let new_file = file
            .clone()
            .with_installation(InstallationSection::from_estimate(
                &inst,
                &card,
                "automatic",
            ));
        self.judge(
            reference,
            Proposal {
                file: new_file,
                layer: Layer::Installation,
                field_ut: reference.field_ut,
                dip_deg: reference.dip_deg,
                predicted_heading_error_deg: predicted,
                poses: fit_poses,
            },
            held_out,
        )
    }

    /// Compares a proposal with the calibration in force on the held-out poses: a write only if it fits them
    /// better and within the health limits; otherwise says why, once per episode.
    fn judge(&mut self, reference: Reference<'_>, p: Proposal<'_>, held_out: &[Pose]) -> Plan {
        let candidate = p.file.corrector();
        let candidate_model = p.file.temperature_model();
        let (Some(before), Some(after)) = (
            fit(
                reference.corrector,
                reference.temperature,
                reference.field_ut,
                reference.dip_deg,
                held_out,
            ),
            fit(
                &candidate,
                candidate_model.as_ref(),
                p.field_ut,
                p.dip_deg,
                held_out,
            ),
        ) else {
            return Plan::Idle;
        };
        let better = after.field_rms_pct < before.field_rms_pct
            && after.dip_rms_deg < before.dip_rms_deg
            && after.heading_rms_deg < before.heading_rms_deg;
        let healthy = after.field_rms_pct <= self.settings.field_residual_warn_pct
            && after.dip_rms_deg <= self.settings.dip_warn_deg;
        if !(better && healthy) {
            self.refuse_once(
                "worse",
                &format!(
                    "on the {HOLDOUT_POSES} latest poses (held out) the candidate fits with field residual {:.2} %, \
                     dip {:.2}°, implied heading error {:.2}° RMS against {:.2} %, {:.2}°, {:.2}° for the \
                     calibration in force: {}",
                    after.field_rms_pct,
                    after.dip_rms_deg,
                    after.heading_rms_deg,
                    before.field_rms_pct,
                    before.dip_rms_deg,
                    before.heading_rms_deg,
                    if better {
                        "better, but not within the health limits"
                    } else {
                        "not better"
                    }
                ),
            );
            return Plan::Idle;
        }
        Plan::Write(Box::new(Candidate {
            first_pose_t_s: p.poses.first().map_or(f64::NAN, |x| x.t_start_s),
            last_pose_t_s: p.poses.last().map_or(f64::NAN, |x| x.t_end_s),
            poses: p.poses.len(),
            file: p.file,
            layer: p.layer,
            field_ut: p.field_ut,
            dip_deg: p.dip_deg,
            predicted_heading_error_deg: p.predicted_heading_error_deg,
            before,
            after,
        }))
    }

    /// With health ok: every [`TEMPERATURE_TRY_EVERY`] kept poses, the temperature coefficients re-estimated
    /// from the kept poses (module docs), and a write when the held-out poses say it is better.
    fn plan_temperature(
        &mut self,
        now_s: f64,
        auto: Option<&(PipelineSettings, References)>,
        cal: &ActiveCalibration,
        file: Option<&CalibrationFile>,
    ) -> Plan {
        let Some(store) = self.temperature.as_mut() else {
            return Plan::Idle;
        };
        if store.since_attempt < TEMPERATURE_TRY_EVERY {
            return Plan::Idle;
        }
        store.since_attempt = 0;
        let poses = store.poses().to_vec();
        let range = store.range_c();
        let (Some((settings, _)), Some(file), Some(model), Some(q), Some(dip0)) = (
            auto,
            file,
            cal.temperature.as_ref(),
            cal.field_ut,
            cal.dip_deg,
        ) else {
            self.temperature_note(
                "needs",
                "it needs the calibration's file with its temperature model (a calibration made from poses with \
                 temperatures) and the local field",
            );
            return Plan::Idle;
        };
        if let Some(wait) = self.rate_limit_wait_s(now_s) {
            self.temperature_note(
                "rate",
                &format!(
                    "at most one automatic write per health.min_interval_s = {:.0} s; the next in {wait:.0} s",
                    self.settings.min_interval_s
                ),
            );
            return Plan::Idle;
        }
        let Some((held_out, fit_poses)) = hold_out_temperature_bins(poses) else {
            return Plan::Idle;
        };
        let place = PlaceReference {
            gravity_mps2: settings.calibration.gravity_mps2,
            field: q,
            dip_deg: dip0,
        };
        let refine = RefineSettings {
            determined_ratio: settings.temperature.determined_ratio,
            ..RefineSettings::default()
        };
        let refined = match refine_temperature(&cal.corrector, model, &fit_poses, place, &refine) {
            Ok(r) => r,
            Err(e) => {
                let (lo, hi) = range.unwrap_or((f64::NAN, f64::NAN));
                self.temperature_note(
                    "undetermined",
                    &format!(
                        "{} poses kept ({lo:.1} to {hi:.1} °C; the calibration covers {:.1} to {:.1} °C): {e}",
                        fit_poses.len() + held_out.len(),
                        model.range_c.0,
                        model.range_c.1
                    ),
                );
                return Plan::Idle;
            }
        };
        // Poses the re-estimate left out as outliers are not kept.
        if !refined.rejected.is_empty() {
            let out: Vec<Pose> = refined.rejected.iter().map(|&i| fit_poses[i]).collect();
            if let Some(store) = self.temperature.as_mut() {
                store.remove(&out);
            }
        }
        let Some((before, after)) =
            self.judge_temperature(cal, model, &refined, settings, &held_out, (q, dip0))
        else {
            return Plan::Idle;
        };
        // It carries: the model written is fitted on every kept pose, held-out ones included.
        let all: Vec<Pose> = fit_poses.iter().chain(&held_out).copied().collect();
        let refined = match refine_temperature(&cal.corrector, model, &all, place, &refine) {
            Ok(r) => r,
            Err(e) => {
                self.temperature_note("final", &format!("the fit on all {} poses: {e}", all.len()));
                return Plan::Idle;
            }
        };
        let t = |f: fn(&Pose) -> f64| fit_poses.iter().map(f);
        Plan::Write(Box::new(Candidate {
            first_pose_t_s: t(|p| p.t_start_s).fold(f64::INFINITY, f64::min),
            last_pose_t_s: t(|p| p.t_end_s).fold(f64::NEG_INFINITY, f64::max),
            poses: refined.poses_used,
            predicted_heading_error_deg: cal
                .predicted_heading_error_deg
                .unwrap_or(file.quality.predicted_heading_error_deg),
            file: with_temperature_model(file, &refined),
            layer: Layer::Temperature,
            field_ut: q,
            dip_deg: dip0,
            before,
            after,
        }))
    }

    /// The model in force and the re-estimate (`refined`) on the same held-out poses, those both can correct:
    /// `(before, after)` when the re-estimate is better by the margin and healthy; otherwise says why (once).
    /// `place` is the local field, µT, and dip, degrees.
    fn judge_temperature(
        &mut self,
        cal: &ActiveCalibration,
        model: &TemperatureModel,
        refined: &Refinement,
        settings: &PipelineSettings,
        held_out: &[Pose],
        (q, dip0): (f64, f64),
    ) -> Option<(Fit, Fit)> {
        let both: Vec<Pose> = held_out
            .iter()
            .filter(|p| {
                p.temperature_c.is_some()
                    && [model, &refined.model].into_iter().all(|m| {
                        corrector_at_temperature(&cal.corrector, Some(m), p.temperature_c).is_some()
                    })
            })
            .copied()
            .collect();
        let before = fit(&cal.corrector, Some(model), q, dip0, &both)?;
        let after = fit(&cal.corrector, Some(&refined.model), q, dip0, &both)?;
        // Better where it matters, by a margin: the heading error that the field-vector error (magnitude and dip
        // together) implies. A held z-axis combination may leave the magnitude a little worse while the dip, and
        // with it the tilt and the heading, becomes much better.
        let better = after.heading_rms_deg < TEMPERATURE_MARGIN * before.heading_rms_deg;
        // Within the health limits and the field-residual gate of `--calibrate`.
        let healthy = after.field_rms_pct <= self.settings.field_residual_warn_pct
            && after.dip_rms_deg <= self.settings.dip_warn_deg
            && after.field_rms_pct <= settings.gates.max_residual_pct;
        if better && healthy {
            return Some((before, after));
        }
        self.temperature_note(
            "worse",
            &format!(
                "re-estimated {} from {} poses, but on the {} held out (the coldest, the warmest and every \
                 {TEMPERATURE_HOLDOUT_EVERY}th 2 °C bin) it fits with field residual {:.3} %, dip {:.3}°, implied heading error {:.3}° RMS \
                 against {:.3} %, {:.3}°, {:.3}° for the model in force: not better (or not within the health limits); kept",
                refined.estimated_names().join(", "),
                refined.poses_used,
                held_out.len(),
                after.field_rms_pct,
                after.dip_rms_deg,
                after.heading_rms_deg,
                before.field_rms_pct,
                before.dip_rms_deg,
                before.heading_rms_deg
            ),
        );
        None
    }

    /// After a verified automatic write at `now_s` of `layer`: judge the new calibration afresh (its poses are
    /// those after the change; the history judged the old one), unless only the temperature model was
    /// re-estimated. The poses kept for the temperature model stay in that case (they fit the same 24
    /// parameters), and start afresh otherwise.
    pub fn written(&mut self, now_s: f64, layer: Layer, id: &str) {
        self.last_write_t = Some(now_s);
        if layer == Layer::Temperature {
            // The health of a module whose temperature model was refined stays what it was: its 24 parameters,
            // field and dip are those judged so far.
            if let Some(s) = self.temperature.as_mut() {
                s.since_attempt = 0;
                s.save();
            }
            return;
        }
        let mut store = self.temperature.take();
        if let Some(s) = store.as_mut() {
            s.reset_for(id);
        }
        if layer == Layer::Installation {
            // The installation is in force now: swung.
            self.settings.unswung_check = false;
        }
        *self = Self::new(self.settings, None);
        self.last_write_t = Some(now_s);
        self.temperature = store;
    }

    /// The calibration in force was written automatically `age_s` seconds ago (wall clock, from its file): the
    /// rate limit holds across a reconnection.
    pub fn written_ago(&mut self, age_s: f64) {
        self.written_ago_s = Some(age_s.max(0.0));
    }

    /// A write that failed: counts against the rate limit too, so a module that refuses is not hammered.
    pub fn write_failed(&mut self, now_s: f64) {
        self.last_write_t = Some(now_s);
    }
}

/// The kept poses split `(held_out, fit)` by 2 °C bins of temperature, whole: the coldest and the warmest bin,
/// and every [`TEMPERATURE_HOLDOUT_EVERY`]th between, are held out, so the re-estimate must carry beyond the
/// temperatures it was fitted at, where the model in force was extrapolating too. `None` below 4 bins.
fn hold_out_temperature_bins(poses: Vec<Pose>) -> Option<(Vec<Pose>, Vec<Pose>)> {
    let mut bins: Vec<i64> = poses.iter().map(crate::temperature_store::bin_of).collect();
    bins.sort_unstable();
    bins.dedup();
    if bins.len() < 4 {
        return None;
    }
    let held_bins: Vec<i64> = bins
        .iter()
        .enumerate()
        .filter(|(i, _)| {
            *i == 0
                || *i + 1 == bins.len()
                || i % TEMPERATURE_HOLDOUT_EVERY == TEMPERATURE_HOLDOUT_EVERY / 2
        })
        .map(|(_, b)| *b)
        .collect();
    Some(
        poses
            .into_iter()
            .partition(|p| held_bins.contains(&crate::temperature_store::bin_of(p))),
    )
}

/// `file` with the re-estimated temperature model, stamped as made by the service now.
fn with_temperature_model(file: &CalibrationFile, refined: &Refinement) -> CalibrationFile {
    let mut new_file = file.clone();
    new_file.temperature = Some(TemperatureSection::new(&refined.model));
    new_file.conditions.source = AUTO_TEMPERATURE_SOURCE.to_owned();
    new_file.created_utc = time::OffsetDateTime::now_utc()
        .format(&time::format_description::well_known::Rfc3339)
        .unwrap_or_default();
    tracing::info!(target: "compassd::health", estimated = %refined.estimated_names().join(", "),
        poses = refined.poses_used,
        rejected = refined.rejected.len(),
        poses_from_c = refined.poses_range_c.0,
        poses_to_c = refined.poses_range_c.1,
        "temperature model re-estimated from the poses kept over days; writing it"
    );
    new_file
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use compassd_config::Config;
    use compassd_model::temperature::CoefficientSource;
    use compassd_truth::{MotionScript, MotionSettings, SampleStream, TruthModule};

    /// The module's true calibration as the service would know it, with the field reference `field_ut`.
    fn true_calibration(module: &TruthModule, field_ut: f64) -> ActiveCalibration {
        let (mag, rot) = module.effective_mag().unwrap();
        let accel = module.effective_accel();
        ActiveCalibration {
            corrector: Corrector {
                accel_matrix: accel.correction().unwrap(),
                accel_bias: accel.bias,
                mag_matrix: rot.transpose() * mag.correction().unwrap(),
                mag_bias: mag.bias,
            },
            in_module: true,
            id: Some("test".into()),
            declination_deg: None,
            predicted_heading_error_deg: None,
            field_ut: Some(field_ut),
            dip_deg: Some(module.environment.dip_deg),
            temperature: None,
            scales: Some((accel.scale, mag.scale)),
        }
    }

    fn samples(module: &TruthModule, poses: usize, seed: u64) -> Vec<Sample> {
        SampleStream::new(
            module.clone(),
            &MotionScript::HandHeld { poses },
            MotionSettings::default(),
            seed,
        )
        .map(|s| compassd_truth::evaluate::to_sample(&s))
        .collect()
    }

    fn settings() -> HealthSettings {
        HealthSettings::new(&HealthPolicy::new(&Config::default().health))
    }

    /// One rule for the service and `apply`: an installation never swung is widened by the floor before any
    /// evidence and by the largest the field showed after; elsewhere only while the field is off, and no more
    /// once it fits again (a magnet taken away).
    #[test]
    fn the_field_check_widens_an_unswung_installation_always_and_others_while_the_field_is_off() {
        let (q, dip) = (50.0, 60.0);
        let mut unswung = FieldCheck::new(&settings().in_vehicle(true, false));
        let mut hand_held = FieldCheck::new(&settings());
        let floor = unswung_heading_sigma_deg(q, dip, 3.0, 2.0);
        let mut t = 0.0;
        let mut run = |checks: &mut [&mut FieldCheck], field: f64, seconds: f64| {
            let end = t + seconds;
            while t < end {
                for c in checks.iter_mut() {
                    c.push(t, field, q, dip);
                }
                t += 0.02;
            }
        };
        run(&mut [&mut unswung, &mut hand_held], q, 12.0);
        assert_eq!(unswung.sigma_deg(), Some(floor));
        assert_eq!(hand_held.sigma_deg(), None);
        // 10 % off: what that implies, beyond the floor.
        run(&mut [&mut unswung, &mut hand_held], 1.1 * q, 12.0);
        let shown = unswung_heading_sigma_deg(q, dip, 10.0, 0.0);
        assert!(shown > floor);
        for c in [&unswung, &hand_held] {
            assert!(
                (c.sigma_deg().unwrap() - shown).abs() < 1e-9,
                "{:?}",
                c.sigma_deg()
            );
            assert!((c.widened_deg(1.0) - 1.0_f64.hypot(shown)).abs() < 1e-9);
        }
        // Back to the calibration's field: the hand-held heading is the calibration's again.
        run(&mut [&mut unswung, &mut hand_held], q, 12.0);
        assert!((unswung.sigma_deg().unwrap() - shown).abs() < 1e-9);
        assert_eq!(hand_held.sigma_deg(), None);
        assert_eq!(hand_held.widened_deg(1.0), 1.0);
    }

    /// The pipeline of `--calibrate` and its references for a known field `q`, µT (what `auto` writes with).
    fn auto_for(q: f64) -> (PipelineSettings, References) {
        let refs = crate::calsetup::references(
            &crate::calsetup::FieldSource {
                field_ut: Some(q),
                ..Default::default()
            },
            "test",
        )
        .unwrap();
        (
            crate::calsetup::pipeline_settings(
                &refs,
                &compassd_config::CalibrationPolicy::default(),
            ),
            refs,
        )
    }

    fn health_after(
        module: &TruthModule,
        cal: &ActiveCalibration,
    ) -> (CalibrationHealth, Option<(f64, f64)>) {
        let mut h = HealthMonitor::new(settings(), None);
        for s in samples(module, 8, 3) {
            h.push(s, Some(cal));
        }
        (h.state, h.last)
    }

    #[test]
    fn health_is_ok_for_the_right_calibration_and_degraded_when_the_field_no_longer_fits() {
        let module = TruthModule::random(3);
        let q = module.environment.field_ut;
        let (ok, _) = health_after(&module, &true_calibration(&module, q));
        assert_eq!(ok, CalibrationHealth::Ok);
        // New hard iron after the calibration (a steel bracket fitted): the field no longer fits.
        let mut changed = module.clone();
        changed.hard_iron_ut += nalgebra::Vector3::new(4.0, -3.0, 2.0);
        let (bad, last) = health_after(&changed, &true_calibration(&module, q));
        assert_eq!(bad, CalibrationHealth::RecalibrationSuggested, "{last:?}");
    }

    /// One pose off (a magnet near one pose) does not flip the state: the evidence must persist.
    #[test]
    fn one_disturbed_pose_does_not_change_the_state() {
        let module = TruthModule::random(4);
        let cal = true_calibration(&module, module.environment.field_ut);
        let mut h = HealthMonitor::new(settings(), None);
        let mut states = Vec::new();
        let mut poses = 0;
        for mut s in samples(&module, 16, 5) {
            // Pose 8 (by count of accepted poses) sees a magnet: its field is shifted by 10 µT worth of counts.
            if poses == 8 {
                s.mag += Vector3::new(800.0, -500.0, 300.0);
            }
            if h.push(s, Some(&cal)).is_some() {
                poses += 1;
                states.push(h.state);
            }
        }
        assert!(poses >= 12, "{poses}");
        let after_ok: Vec<_> = states
            .iter()
            .skip_while(|s| **s != CalibrationHealth::Ok)
            .collect();
        assert!(!after_ok.is_empty(), "{states:?}");
        assert!(
            after_ok.iter().all(|s| **s == CalibrationHealth::Ok),
            "{states:?}"
        );
    }

    /// The change point splits the poses where the verdict changes: only poses after it, never one from before.
    #[test]
    fn the_change_point_keeps_only_poses_after_the_change() {
        let module = TruthModule::random(5);
        let cal = true_calibration(&module, module.environment.field_ut);
        let mut changed = module.clone();
        changed.hard_iron_ut += nalgebra::Vector3::new(6.0, -4.0, 3.0);
        let mut h = HealthMonitor::new(
            HealthSettings {
                mode: HealthMode::Auto,
                ..settings()
            },
            None,
        );
        let before = samples(&module, 10, 6);
        let t_change = before.last().unwrap().t_s + 1.0;
        for s in before {
            h.push(s, Some(&cal));
        }
        assert_eq!(h.state, CalibrationHealth::Ok);
        for mut s in samples(&changed, 10, 7) {
            s.t_s += t_change;
            h.push(s, Some(&cal));
        }
        assert_eq!(h.state, CalibrationHealth::Degraded);
        let post = h.post_change();
        assert!(post.len() >= 6, "{}", post.len());
        assert!(
            post.iter().all(|p| p.t_start_s > t_change),
            "a pose from before the change"
        );
    }

    /// `auto`, driven pose by pose as the service drives it: the first write comes only after the change has
    /// lasted `persist_s`, from poses after it; a proposal that fits the held-out poses worse than the
    /// calibration in force is refused; a second write waits for `min_interval_s`.
    #[test]
    fn auto_writes_after_persistence_from_post_change_poses_never_worse_and_rate_limited() {
        let module = TruthModule::random(6);
        let q = module.environment.field_ut;
        let cal = true_calibration(&module, q);
        let mut changed = module.clone();
        changed.hard_iron_ut += nalgebra::Vector3::new(6.0, -4.0, 3.0);
        let hs = HealthSettings {
            mode: HealthMode::Auto,
            min_interval_s: 1000.0,
            ..settings()
        };
        let auto = auto_for(q);
        let mut h = HealthMonitor::new(hs, None);
        let before = samples(&module, 18, 8);
        let t_change = before.last().unwrap().t_s + 1.0;
        let mut before_poses = Vec::new();
        for s in before {
            if let Some(p) = h.push(s, Some(&cal)) {
                before_poses.push(p);
                assert!(matches!(
                    h.plan(p.t_end_s, Some(&auto), &cal, None),
                    Plan::Idle
                ));
            }
        }
        let mut written = None;
        let mut after = samples(&changed, 40, 9).into_iter();
        for mut s in after.by_ref() {
            s.t_s += t_change;
            if let Some(p) = h.push(s, Some(&cal)) {
                if let Plan::Write(c) = h.plan(p.t_end_s, Some(&auto), &cal, None) {
                    written = Some((p.t_end_s, c));
                    break;
                }
            }
        }
        let (t_write, c) = written.expect("no write after a persistent change");
        assert!(t_write - t_change >= hs.persist_s, "{t_write} {t_change}");
        assert!(c.first_pose_t_s > t_change, "{}", c.first_pose_t_s);
        assert!(
            c.after.field_rms_pct < 0.5 && c.before.field_rms_pct > 3.0,
            "{c:?}"
        );

        // The calibration of the module before the change, proposed against the new one: worse on the held-out
        // (post-change) poses, refused.
        let new_corrector = c.file.corrector();
        let old = calibrate_poses(&auto.0, &before_poses).unwrap();
        let old_file =
            CalibrationFile::stamped(&old.calibration, auto.1.conditions.clone()).unwrap();
        let post = h.post_change();
        let held = &post[post.len() - HOLDOUT_POSES..];
        h.episode = Some(Episode::default());
        let plan = h.judge(
            Reference {
                corrector: &new_corrector,
                temperature: None,
                field_ut: q,
                dip_deg: c.dip_deg,
            },
            Proposal {
                file: old_file,
                layer: Layer::Full,
                field_ut: q,
                dip_deg: old.calibration.alignment.dip_deg,
                predicted_heading_error_deg: old.calibration.predicted_heading_error_deg,
                poses: &before_poses,
            },
            held,
        );
        assert!(matches!(plan, Plan::Idle));

        // Written: a second automatic write waits for min_interval_s, however degraded the health.
        h.written(t_write, Layer::Full, "test");
        h.state = CalibrationHealth::Degraded;
        h.episode = Some(Episode::default());
        for mut s in after.take(3000) {
            s.t_s += t_change;
            if let Some(p) = h.push(s, Some(&cal)) {
                h.state = CalibrationHealth::Degraded;
                assert!(matches!(
                    h.plan(p.t_end_s, Some(&auto), &cal, None),
                    Plan::Idle
                ));
            }
        }
    }

    /// A vehicle whose every stop sees another disturbance (a disturbed place, not a changed vehicle): the health
    /// turns degraded, but no installation is ever written: the stops disagree with any one installation.
    #[test]
    fn a_disturbed_place_is_not_taken_for_a_changed_vehicle() {
        let module = TruthModule::random(7);
        let q = module.environment.field_ut;
        let auto = auto_for(q);
        // The module layer, from a hand-held calibration.
        let mut bench = PoseDetector::new(DetectorSettings::default());
        for s in samples(&module, 24, 10) {
            bench.push(s);
        }
        let outcome = calibrate_poses(&auto.0, bench.poses()).unwrap();
        assert!(outcome.passes(), "{:?}", outcome.failed_gates);
        let file =
            CalibrationFile::stamped(&outcome.calibration, auto.1.conditions.clone()).unwrap();
        let cal = ActiveCalibration {
            corrector: file.corrector(),
            in_module: true,
            id: Some(file.id.clone()),
            declination_deg: None,
            predicted_heading_error_deg: None,
            field_ut: Some(q),
            dip_deg: Some(outcome.calibration.alignment.dip_deg),
            temperature: file.temperature_model(),
            scales: Some((
                Vector3::from(file.accel.scale),
                Vector3::from(file.mag.scale),
            )),
        };
        let stream: Vec<Sample> = SampleStream::new(
            module.clone(),
            &MotionScript::CarCircles { stops: 60 },
            MotionSettings::default(),
            11,
        )
        .map(|s| compassd_truth::evaluate::to_sample(&s))
        .collect();
        let mut h = HealthMonitor::new(
            HealthSettings {
                mode: HealthMode::Auto,
                persist_s: 0.0,
                ..settings()
            },
            None,
        );
        // Another disturbance of some 10 µT at every stop (in counts: the module's scale is some 15 counts/µT).
        let mut stop = 0u32;
        let mut degraded = false;
        let mut refused = false;
        for mut s in stream {
            let k = f64::from(stop);
            s.mag += Vector3::new((k * 2.4).cos(), (k * 1.7).sin(), 0.6 * (k * 0.9).cos()) * 150.0;
            if let Some(p) = h.push(s, Some(&cal)) {
                stop += 1;
                degraded |= h.state == CalibrationHealth::Degraded;
                refused |= h
                    .episode
                    .as_ref()
                    .is_some_and(|e| e.logged.contains(&"disturbed place"));
                assert!(
                    matches!(
                        h.plan(p.t_end_s, Some(&auto), &cal, Some(&file)),
                        Plan::Idle
                    ),
                    "an installation was written for a disturbed place"
                );
            }
        }
        assert!(stop >= 40, "{stop}");
        assert!(degraded, "the disturbances were not seen");
        assert!(refused, "not recognised as a disturbed place");
    }

    /// What the served line says of the installation: nothing outside a vehicle, `swung` with an installation
    /// layer, `unswung` without one until the field shows iron (the test below: `not_calibrated` once flagged).
    #[test]
    fn the_installation_state_is_said_only_in_a_vehicle() {
        let state = |vehicle, swung| {
            HealthMonitor::new(settings().in_vehicle(vehicle, swung), None).installation_state()
        };
        assert_eq!(state(false, false), None);
        assert_eq!(state(false, true), None);
        assert_eq!(state(true, true), Some(InstallationState::Swung));
        assert_eq!(state(true, false), Some(InstallationState::Unswung));
    }

    /// Issue 29 §4: a module calibrated on the bench, bolted into a car (hard iron 2-20 µT, soft iron ±3 %) and
    /// never swung. Driving, the field disagrees with the calibration's: health flags "installation not
    /// calibrated" within 30 s of device time (not after minutes of static poses), the advice is the swing,
    /// and the heading 1σ it gives covers the car's deviation (level, every 15°) within 2σ at 90 % of the
    /// headings or more. The same module without the car's iron is never flagged.
    #[test]
    fn an_unswung_installation_is_flagged_while_driving_and_its_sigma_covers_the_deviation() {
        use compassd_truth::evaluate::{
            level_heading_errors_deg, vehicle_drive, vehicle_installation,
        };
        let (mut covered, mut flagged) = ((0usize, 0usize), 0);
        for seed in [3u64, 8, 21, 30] {
            let module = TruthModule::random(seed);
            let q = module.environment.field_ut;
            let auto = auto_for(q);
            let mut bench = PoseDetector::new(DetectorSettings::default());
            for s in samples(&module, 24, seed) {
                bench.push(s);
            }
            let outcome = calibrate_poses(&auto.0, bench.poses()).unwrap();
            let file =
                CalibrationFile::stamped(&outcome.calibration, auto.1.conditions.clone()).unwrap();
            let cal = ActiveCalibration {
                corrector: file.corrector(),
                in_module: true,
                id: Some(file.id.clone()),
                declination_deg: None,
                predicted_heading_error_deg: None,
                field_ut: Some(q),
                dip_deg: Some(outcome.calibration.alignment.dip_deg),
                temperature: file.temperature_model(),
                scales: None,
            };
            let (installed, _, h_ut) = vehicle_installation(seed, &module);
            let (stations, motion) = vehicle_drive(seed, 20, 3.0);
            for (truck, m) in [(true, installed.clone()), (false, module.clone())] {
                let mut h = HealthMonitor::new(settings().in_vehicle(true, false), None);
                let mut flagged_at = None;
                let mut t0 = None;
                for s in SampleStream::from_stations_seeded(m, stations.clone(), motion, seed) {
                    let sample = compassd_truth::evaluate::to_sample(&s);
                    let t = sample.t_s;
                    t0.get_or_insert(t);
                    h.push(sample, Some(&cal));
                    if flagged_at.is_none() && h.unswung().is_some() {
                        flagged_at = Some(t - t0.unwrap_or(t));
                    }
                }
                if !truck {
                    assert!(
                        flagged_at.is_none(),
                        "seed {seed}: the module without iron was flagged"
                    );
                    assert!(h.unswung().is_none());
                    assert_eq!(h.installation_state(), Some(InstallationState::Unswung));
                    continue;
                }
                assert_eq!(
                    h.installation_state(),
                    Some(InstallationState::NotCalibrated)
                );
                let sigma = h.field_sigma_deg().unwrap();
                let headings: Vec<f64> = (0..24).map(|k| f64::from(k) * 15.0).collect();
                let errors = level_heading_errors_deg(&installed, &headings, |a, m| {
                    cal.corrector.attitude(a, m).map(|x| x.heading_deg)
                });
                let within = errors.iter().filter(|e| e.abs() <= 2.0 * sigma).count();
                eprintln!(
                    "seed {seed}: |h| {:.1} µT, flagged after {flagged_at:?} s, σ {sigma:.1}°, level deviation \
                     RMS {:.1}° (largest {:.1}°), {within} of {} within 2σ",
                    h_ut.norm(),
                    compassd_truth::evaluate::rms(&errors),
                    errors.iter().fold(0.0, |m: f64, e| m.max(e.abs())),
                    errors.len()
                );
                covered.0 += within;
                covered.1 += errors.len();
                // Iron that shows beyond the warning limits is flagged; smaller iron keeps the σ floor.
                if h_ut.norm() < 10.0 {
                    continue;
                }
                flagged += 1;
                let at = flagged_at.unwrap_or_else(|| panic!("seed {seed}: never flagged"));
                assert!(at <= 30.0, "seed {seed}: flagged after {at:.1} s");
                assert_eq!(h.state, CalibrationHealth::Degraded);
                let why = h.reason().unwrap().to_owned();
                assert!(
                    why.contains("installation not calibrated")
                        && why.contains("compassd --calibrate --vehicle")
                        && why.contains("compassd swing"),
                    "{why}"
                );
                let u = h.unswung().unwrap();
                assert!(sigma >= u.heading_sigma_deg);
            }
        }
        assert!(flagged >= 1, "no seed had iron beyond the limits");
        assert!(
            covered.0 * 10 >= covered.1 * 9,
            "{} of {} headings within 2σ",
            covered.0,
            covered.1
        );
    }

    /// The "not yet" line is folded: at most one per minute of device time.
    #[test]
    fn not_yet_is_logged_at_most_once_a_minute() {
        let mut n = NotYet::default();
        let mut logged = 0;
        for i in 0..1000 {
            let before = n.last_logged_t;
            n.note(f64::from(i) * 0.5, "x");
            if n.last_logged_t != before {
                logged += 1;
            }
        }
        // 500 s of device time: the first line, then one per 60 s.
        assert_eq!(logged, 9);
    }

    /// STATUS and the outputs carry the reason; with health.mode = "off" nothing is judged, and it says so.
    #[test]
    fn the_status_says_why_and_off_judges_nothing() {
        let module = TruthModule::random(3);
        let cal = true_calibration(&module, module.environment.field_ut);
        let why = cannot_judge(None, Path::new("/var/lib/compassd"));
        let h = HealthMonitor::new(settings(), why);
        assert!(
            h.status_text()
                .starts_with("health unknown: no calibration"),
            "{}",
            h.status_text()
        );
        let mut off = HealthMonitor::new(
            HealthSettings {
                mode: HealthMode::Off,
                ..settings()
            },
            None,
        );
        let mut changed = module.clone();
        changed.hard_iron_ut += nalgebra::Vector3::new(6.0, -4.0, 3.0);
        for s in samples(&changed, 8, 3) {
            off.push(s, Some(&cal));
        }
        assert_eq!(off.state, CalibrationHealth::Unknown);
        assert!(
            off.status_text().contains("health.mode"),
            "{}",
            off.status_text()
        );
    }

    #[test]
    fn health_cannot_be_judged_without_the_calibration_file_and_says_what_to_do() {
        let dir = std::path::Path::new("/var/lib/compassd");
        let why = cannot_judge(None, dir).unwrap();
        assert!(why.contains("compassd --calibrate"), "{why}");
        let module = TruthModule::random(3);
        let mut cal = true_calibration(&module, 48.0);
        assert!(cannot_judge(Some(&cal), dir).is_none());
        cal.dip_deg = None;
        let why = cannot_judge(Some(&cal), dir).unwrap();
        assert!(why.contains("/var/lib/compassd/calibration.toml"), "{why}");
    }

    /// Samples of `module` held in `poses` hand-held poses while a heater takes it from `from_c` to `to_c`
    /// over the whole stream.
    fn samples_over(module: &TruthModule, poses: usize, from_c: f64, to_c: f64) -> Vec<Sample> {
        let duration_s = samples(module, poses, 21).last().map_or(1.0, |s| s.t_s);
        let settings = MotionSettings {
            temperature_script: Some(compassd_truth::TemperatureScript::Heater {
                start_c: from_c,
                end_c: to_c,
                rate_c_per_s: (to_c - from_c).abs() / duration_s,
            }),
            ..MotionSettings::default()
        };
        SampleStream::new(
            module.clone(),
            &MotionScript::HandHeld { poses },
            settings,
            21,
        )
        .map(|s| compassd_truth::evaluate::to_sample(&s))
        .collect()
    }

    /// Every state the monitor takes over `stream`, and the pose temperatures it judged, °C.
    fn states(
        settings: HealthSettings,
        cal: &ActiveCalibration,
        stream: &[Sample],
    ) -> (Vec<CalibrationHealth>, Vec<f64>, f64) {
        let mut h = HealthMonitor::new(settings, None);
        let (mut seen, mut temps, mut worst_pct) = (Vec::new(), Vec::new(), 0.0f64);
        for s in stream {
            if let Some(p) = h.push(*s, Some(cal)) {
                seen.push(h.state);
                temps.extend(p.temperature_c);
                worst_pct = worst_pct.max(h.last.map_or(0.0, |(f, _)| f.abs()));
            }
        }
        (seen, temps, worst_pct)
    }

    fn degraded(states: &[CalibrationHealth]) -> bool {
        states.iter().any(|s| {
            matches!(
                s,
                CalibrationHealth::Degraded | CalibrationHealth::RecalibrationSuggested
            )
        })
    }

    /// Issue 14 §5: a healthy module (AMR sensitivity −0.30 ± 0.03 %/°C per axis, accelerometer bias up to
    /// ±0.5 mg/°C) swung over 60 °C never reads "degraded" when judged against the temperature-compensated
    /// expectation; judged as before (|field| against Q through the corrector at the calibration's
    /// temperature) it does.
    #[test]
    fn a_healthy_module_is_never_degraded_across_a_60_c_swing() {
        let module = TruthModule::random(11);
        let q = module.environment.field_ut;
        let truth = true_calibration(&module, q);
        let (accel_scale, mag_scale) = truth.scales.unwrap();
        let prior =
            crate::calsetup::temperature_settings(&compassd_config::CalibrationPolicy::default());
        // Calibrated at the truth's reference (25 °C) with poses at one temperature: the prior only.
        let with_model = ActiveCalibration {
            temperature: Some(TemperatureModel::from_prior(
                compassd_truth::TRUTH_REFERENCE_TEMPERATURE_C,
                &prior,
                &accel_scale,
                &mag_scale,
                1.0,
            )),
            ..truth.clone()
        };
        let stream = samples_over(&module, 40, -5.0, 55.0);
        let compensated = settings().with_prior(prior);
        let (seen, temps, _) = states(compensated, &with_model, &stream);
        let (lo, hi) = temps
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &t| {
                (a.min(t), b.max(t))
            });
        assert!(hi - lo > 55.0, "poses from {lo:.1} to {hi:.1} °C");
        assert!(seen.contains(&CalibrationHealth::Ok), "{seen:?}");
        assert!(!degraded(&seen), "{seen:?} over {temps:?}");
        // A calibration file without a model: the prior about the first pose's temperature (the heater starts
        // at the calibration's temperature here, and swings 60 °C up).
        let stream_up = samples_over(&module, 40, 25.0, 85.0);
        let (seen, _, _) = states(compensated, &truth, &stream_up);
        assert!(seen.contains(&CalibrationHealth::Ok), "{seen:?}");
        assert!(!degraded(&seen), "{seen:?}");
        // The judgement without the temperature: the same healthy module reads degraded.
        let (seen, _, worst_pct) = states(settings(), &truth, &stream);
        assert!(
            degraded(&seen),
            "{seen:?}, largest |field residual| {worst_pct:.1} %"
        );
        let (seen, _, worst_pct) = states(settings(), &truth, &stream_up);
        assert!(
            degraded(&seen),
            "{seen:?}, largest |field residual| {worst_pct:.1} %"
        );
    }

    /// Samples of `module` on "days", each at one temperature, one after another in device time.
    fn days(
        module: &TruthModule,
        script: &MotionScript,
        temps_c: &[f64],
        seed: u64,
    ) -> Vec<Sample> {
        let mut out: Vec<Sample> = Vec::new();
        for (k, &t) in temps_c.iter().enumerate() {
            let settings = MotionSettings {
                temperature_c: t,
                ..MotionSettings::default()
            };
            let offset_s = out.last().map_or(0.0, |s| s.t_s + 60.0);
            out.extend(
                SampleStream::new(module.clone(), script, settings, seed + k as u64).map(|s| {
                    let mut sample = compassd_truth::evaluate::to_sample(&s);
                    sample.t_s += offset_s;
                    sample
                }),
            );
        }
        out
    }

    /// The calibration in force as the service holds it for `file` (the host applies it).
    fn active(file: &CalibrationFile, q: f64) -> ActiveCalibration {
        ActiveCalibration {
            corrector: file.corrector(),
            in_module: false,
            id: Some(file.id.clone()),
            declination_deg: None,
            predicted_heading_error_deg: Some(file.quality.predicted_heading_error_deg),
            field_ut: Some(q),
            dip_deg: Some(file.alignment.dip_deg),
            temperature: file.temperature_model(),
            scales: Some((
                Vector3::from(file.accel.scale),
                Vector3::from(file.mag.scale),
            )),
        }
    }

    /// Drives `stream` through an `auto` monitor as the service does, applying every write; returns the
    /// writes and the calibration file in force at the end.
    fn drive_auto(
        module: &TruthModule,
        file: CalibrationFile,
        stream: &[Sample],
    ) -> (Vec<Candidate>, CalibrationFile, Vec<CalibrationHealth>) {
        let q = module.environment.field_ut;
        let auto = auto_for(q);
        let hs = HealthSettings {
            mode: HealthMode::Auto,
            min_interval_s: 0.0,
            ..settings()
        };
        let mut h = HealthMonitor::new(hs, None)
            .with_temperature_store(TemperatureStore::new(&file.id, None));
        let (mut file, mut cal) = (file.clone(), active(&file, q));
        let (mut writes, mut seen) = (Vec::new(), Vec::new());
        for s in stream {
            if h.push(*s, Some(&cal)).is_none() {
                continue;
            }
            seen.push(h.state);
            if let Plan::Write(c) = h.plan(s.t_s, Some(&auto), &cal, Some(&file)) {
                file = c.file.clone();
                cal = active(&file, q);
                h.written(s.t_s, c.layer, &c.file.id);
                assert!(
                    !h.temperature_store().unwrap().is_empty(),
                    "the kept poses stay"
                );
                writes.push(*c);
            }
        }
        (writes, file, seen)
    }

    fn pipeline_file(module: &TruthModule, poses: &[Pose]) -> CalibrationFile {
        let (settings, refs) = auto_for(module.environment.field_ut);
        let outcome = calibrate_poses(&settings, poses).unwrap();
        assert!(outcome.passes(), "{:?}", outcome.failed_gates);
        CalibrationFile::stamped(&outcome.calibration, refs.conditions).unwrap()
    }

    /// Issue 14 §3: a module calibrated at 25 °C (the prior only), then used hand-held on days from −10 °C to
    /// 50 °C with health ok: `auto` re-estimates the temperature coefficients from the poses kept, writes them
    /// (same id: the 24 parameters are unchanged), never goes degraded, and the heading on the paper's
    /// turntable comes within 2× of the true parameters' inside the range it was re-estimated over, and is five
    /// times better than the prior's at −20 °C, −10 °C, 50 °C and 60 °C.
    #[test]
    fn days_at_many_temperatures_refine_the_temperature_model() {
        let module = TruthModule::random(21);
        let mut det = PoseDetector::new(DetectorSettings::default());
        for s in samples(&module, 40, 30) {
            det.push(s);
        }
        let file = pipeline_file(&module, det.poses());
        let start = file.temperature_model().unwrap();
        assert!(!start.any_fitted(), "one temperature: the prior only");
        let stream = days(
            &module,
            &MotionScript::HandHeld { poses: 12 },
            &[-10.0, 0.0, 10.0, 20.0, 30.0, 40.0, 50.0],
            31,
        );
        let (writes, end, seen) = drive_auto(&module, file.clone(), &stream);
        assert!(!degraded(&seen), "{seen:?}");
        assert!(
            !writes.is_empty() && writes.len() <= 4,
            "{} writes",
            writes.len()
        );
        assert!(writes.iter().all(|w| w.layer == Layer::Temperature));
        assert_eq!(end.id, file.id, "the 24 parameters are unchanged");
        let model = end.temperature_model().unwrap();
        assert!(model
            .mag
            .scale_per_c
            .iter()
            .all(|c| c.source == CoefficientSource::Fitted));
        assert!(
            model.range_c.0 < -5.0 && model.range_c.1 >= 25.0,
            "{:?}",
            model.range_c
        );
        let base = end.corrector();
        // Within 2× the true parameters inside the range the model was re-estimated over; beyond it (extrapolated),
        // still five times better than the prior.
        for t in [-20.0, -10.0, 50.0, 60.0] {
            let truth = compassd_truth::evaluate::oracle_corrector_at(&module, t).unwrap();
            let before = corrector_at_temperature(&base, Some(&start), Some(t))
                .unwrap()
                .corrector;
            let after = corrector_at_temperature(&base, Some(&model), Some(t))
                .unwrap()
                .corrector;
            let e = compassd_truth::evaluate::turntable_rms_at_deg(
                &module,
                &[&truth, &before, &after],
                5,
                t,
            );
            let (et, eb, ea) = (e[0], e[1], e[2]);
            eprintln!(
                "{t} °C: true parameters {et:.3}°, prior only {eb:.3}°, re-estimated {ea:.3}° ({} writes, range \
                 {:.1} to {:.1} °C)",
                writes.len(),
                model.range_c.0,
                model.range_c.1
            );
            if !model.is_extrapolated(t) {
                assert!(ea <= 2.0 * et.max(0.01), "{t} °C: {ea:.3}° vs {et:.3}°");
            }
            assert!(eb > 5.0 * ea, "{t} °C: prior {eb:.3}° vs {ea:.3}°");
        }
    }

    /// The same on a vehicle (issue 14 §3 with issue 10): level stops on days from 0 °C to 50 °C; the
    /// coefficients level stops determine are re-estimated, the others kept, and the level heading at 0 °C and
    /// 50 °C improves.
    #[test]
    fn a_vehicle_refines_what_level_stops_determine() {
        let bench = TruthModule::random(23);
        let mut det = PoseDetector::new(DetectorSettings::default());
        for s in samples(&bench, 40, 32) {
            det.push(s);
        }
        let mut file = pipeline_file(&bench, det.poses());
        let installed = compassd_truth::evaluate::install_in_vehicle(
            &bench,
            nalgebra::Matrix3::new(1.02, 0.01, 0.0, 0.01, 0.98, 0.005, 0.0, 0.005, 1.01),
            Vector3::new(8.0, -5.0, 3.0),
        );
        // The installation from a swing at 25 °C.
        let swing = days(
            &installed,
            &MotionScript::CarCircles { stops: 24 },
            &[25.0],
            33,
        );
        let mut det = PoseDetector::new(DetectorSettings::default());
        for s in &swing {
            det.push(*s);
        }
        let stops = vehicle_poses(&file.module_corrector(), det.poses());
        let local = LocalFieldRef {
            field_ut: installed.environment.field_ut,
            dip_deg: installed.environment.dip_deg,
        };
        let inst = fit_installation(&stops, local).unwrap();
        file = file.with_installation(InstallationSection::from_estimate(
            &inst,
            &deviation_card(&inst),
            "test",
        ));
        let start = file.temperature_model().unwrap();
        let stream = days(
            &installed,
            &MotionScript::CarCircles { stops: 16 },
            &[0.0, 10.0, 20.0, 30.0, 40.0, 50.0],
            34,
        );
        let (writes, end, seen) = drive_auto(&installed, file.clone(), &stream);
        assert!(!degraded(&seen), "{seen:?}");
        assert!(!writes.is_empty(), "no write");
        assert!(writes.iter().all(|w| w.layer == Layer::Temperature));
        let model = end.temperature_model().unwrap();
        let fitted = |t: &compassd_model::temperature::TriadTemperature| {
            t.coefficients()
                .map(|c| c.source == CoefficientSource::Fitted)
        };
        eprintln!(
            "fitted: accel {:?}, mag {:?}",
            fitted(&model.accel),
            fitted(&model.mag)
        );
        // Level: the accelerometer's x/y scale drift is invisible (those axes read about 0).
        assert!(!fitted(&model.accel)[0] && !fitted(&model.accel)[1]);
        assert!(
            fitted(&model.accel)[3] && fitted(&model.accel)[4],
            "accelerometer x/y bias drift"
        );
        let base = end.corrector();
        for t in [0.0, 50.0] {
            let m = installed.at_temperature(t);
            let headings: Vec<f64> = (0..24).map(|k| f64::from(k) * 15.0).collect();
            let err = |c: &Corrector| {
                compassd_truth::evaluate::rms(&compassd_truth::evaluate::level_heading_errors_deg(
                    &m,
                    &headings,
                    |a, y| Some(c.attitude(a, y)?.heading_deg),
                ))
            };
            let (eb, ea) = (
                err(&corrector_at_temperature(&base, Some(&start), Some(t))
                    .unwrap()
                    .corrector),
                err(&corrector_at_temperature(&base, Some(&model), Some(t))
                    .unwrap()
                    .corrector),
            );
            eprintln!("{t} °C: level heading, prior only {eb:.3}°, re-estimated {ea:.3}°");
            assert!(ea < 0.5 * eb, "{t} °C: {ea:.3}° vs {eb:.3}°");
        }
    }

    /// Over reconnections (a vehicle PC switched off each day): the kept poses survive in the state directory,
    /// a temperature-only write does not reset health, and the rate limit holds across the reconnection (the
    /// file's age, as the service passes it), so that one write is all there is within `min_interval_s`.
    #[test]
    fn kept_poses_and_the_rate_limit_survive_reconnections() {
        let module = TruthModule::random(21);
        let q = module.environment.field_ut;
        let mut det = PoseDetector::new(DetectorSettings::default());
        for s in samples(&module, 40, 30) {
            det.push(s);
        }
        let mut file = pipeline_file(&module, det.poses());
        let id = file.id.clone();
        let dir = tempfile::tempdir().unwrap();
        let auto = auto_for(q);
        let hs = HealthSettings {
            mode: HealthMode::Auto,
            ..settings()
        };
        assert_eq!(hs.min_interval_s, 3600.0);
        let (mut writes, mut kept) = (Vec::new(), Vec::new());
        for (day, t) in [-10.0, 0.0, 10.0, 20.0, 30.0, 40.0, 50.0]
            .into_iter()
            .enumerate()
        {
            let mut h = HealthMonitor::new(hs, None)
                .with_temperature_store(TemperatureStore::load(dir.path(), &id));
            if file.conditions.source == AUTO_TEMPERATURE_SOURCE {
                h.written_ago(0.0);
            }
            kept.push(h.temperature_store().unwrap().len());
            let cal = active(&file, q);
            for s in days(
                &module,
                &MotionScript::HandHeld { poses: 12 },
                &[t],
                40 + day as u64,
            ) {
                if h.push(s, Some(&cal)).is_none() {
                    continue;
                }
                assert!(!h.degraded(), "day {day}");
                if let Plan::Write(c) = h.plan(s.t_s, Some(&auto), &cal, Some(&file)) {
                    let was = h.state;
                    h.written(s.t_s, c.layer, &c.file.id);
                    assert_eq!(h.state, was, "a temperature-only write keeps the health");
                    file = c.file.clone();
                    writes.push(*c);
                    break;
                }
            }
        }
        assert_eq!(writes.len(), 1, "one write within min_interval_s: {kept:?}");
        assert_eq!(writes[0].layer, Layer::Temperature);
        assert_eq!(file.id, id);
        // The poses kept grew across the reconnections (saved when each monitor ended).
        assert!(kept.windows(2).take(2).all(|w| w[1] > w[0]), "{kept:?}");
    }
}
