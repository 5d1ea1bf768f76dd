//! The calibration file: a documented, versioned TOML schema (see the README, "Calibration file").
//!
//! Both triads are stored in the paper's form (scale, non-orthogonality angles, bias) and in the equivalent
//! matrix-and-bias form `u = C·(y − b)` that any consumer can apply without knowing the paper; the loader checks
//! that the two agree, so a hand-edited file cannot silently mean two things.

use compassd_model::calibrate::{Calibration, Corrector, RejectReason, TriadCalibration};
use compassd_model::install::{DeviationCard, Held, Installation};
use compassd_model::temperature::{
    Coefficient, CoefficientSource, TemperatureModel, TriadTemperature,
};
use compassd_model::temperature_model::corrector_at_temperature;
use compassd_model::triad::{misalignment_matrix, ScalarParams};
use compassd_protocol::{
    crc32c, ErrorCode, ParamId, ParamImage, ParamImageV2, PARAM_SCHEMA_VERSION_V2,
};
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why a calibration cannot become a device image.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ImageError {
    /// The calibration is relative (no local field was given); the module reports the field in µT.
    #[error(
        "the calibration cannot be written to the module: it is a relative calibration (no local field was \
         given), and the module reports the field in µT: calibrate again with --field-ut or --lat/--lon"
    )]
    RelativeField,
    /// A parameter of the schema-v1 image is refused by its range check (`ParamImage::set`).
    #[error("the calibration cannot be written to the module: parameter {} = {value} is outside the module's range ({code:?})", id.0)]
    OutOfRange {
        /// The parameter.
        id: ParamId,
        /// Its value.
        value: f64,
        /// The image's verdict.
        code: ErrorCode,
    },
    /// A temperature slot of the schema-v2 image is refused by its range check (`ParamImageV2::set`).
    #[error("the calibration cannot be written to the module: temperature parameter {} = {value} is outside the module's range ({code:?})", id.0)]
    TemperatureOutOfRange {
        /// The parameter.
        id: ParamId,
        /// Its value.
        value: f64,
        /// The image's verdict.
        code: ErrorCode,
    },
    /// The file's calibration id is not a 32-bit hexadecimal number.
    #[error(
        "the calibration cannot be written to the module: calibration id `{id}` is not 8 hex digits"
    )]
    BadId {
        /// The file's id.
        id: String,
    },
}

/// The value of `schema`.
pub const SCHEMA: &str = "compassd-calibration";
/// The version this build writes and reads.
pub const VERSION: u32 = 1;

/// The whole file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    /// Always [`SCHEMA`].
    pub schema: String,
    /// Schema version, [`VERSION`].
    pub version: u32,
    /// Identifier of this calibration: CRC-32C of its parameters, hex.
    pub id: String,
    /// When it was computed, RFC 3339 UTC.
    pub created_utc: String,
    /// The field magnitude was unknown: field values are relative (unit = local field), headings are not affected.
    pub relative_field: bool,
    /// Where and against what it was computed.
    pub conditions: Conditions,
    /// Accelerometer, m/s².
    pub accel: TriadSection,
    /// Magnetometer, µT (or relative); `correction_matrix` includes the alignment into body axes.
    pub mag: TriadSection,
    /// Magnetometer-to-accelerometer alignment.
    pub alignment: AlignmentSection,
    /// Quality figures.
    pub quality: QualitySection,
    /// Poses left out, and why.
    #[serde(default)]
    pub rejected: Vec<RejectedPose>,
    /// The installation layer (the vehicle's hard and soft iron) on top of the module's calibration, when a
    /// swing estimated it; applied after `[mag]` everywhere (`apply`, the device image, the service).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub installation: Option<InstallationSection>,
    /// The temperature model (`[accel]` and `[mag]` hold at its `reference_c`), when the recording had
    /// temperatures.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temperature: Option<TemperatureSection>,
}

/// The first-order temperature model of both triads (`compassd_model::temperature`): per axis,
/// `y = (1 + k_s·ΔT)·(N·u + b) + k_b·ΔT` with `ΔT = T − reference_c`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TemperatureSection {
    /// `T₀`, °C.
    pub reference_c: f64,
    /// The lowest and highest temperature of the poses used, °C: outside, results are extrapolated.
    pub range_c: [f64; 2],
    /// Accelerometer coefficients.
    pub accel: TempcoSection,
    /// Magnetometer coefficients.
    pub mag: TempcoSection,
}

/// One triad's coefficients, per axis x, y, z.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TempcoSection {
    /// Sensitivity tempco `k_s`, ppm per °C (−3000 = −0.3 %/°C).
    pub scale_ppm_per_c: [f64; 3],
    /// Its 1σ, ppm per °C.
    pub scale_sigma_ppm_per_c: [f64; 3],
    /// `"fitted"` (from the poses) or `"prior"` (the poses did not determine it: the configured prior).
    pub scale_source: [String; 3],
    /// Bias tempco beyond the sensitivity's `k_b`, counts per °C.
    pub bias_counts_per_c: [f64; 3],
    /// Its 1σ, counts per °C.
    pub bias_sigma_counts_per_c: [f64; 3],
    /// `"fitted"` or `"prior"`.
    pub bias_source: [String; 3],
}

impl TempcoSection {
    fn new(t: &TriadTemperature) -> Self {
        let c = t.coefficients();
        Self {
            scale_ppm_per_c: std::array::from_fn(|i| c[i].value * 1e6),
            scale_sigma_ppm_per_c: std::array::from_fn(|i| c[i].sigma * 1e6),
            scale_source: std::array::from_fn(|i| c[i].source.key().to_owned()),
            bias_counts_per_c: std::array::from_fn(|i| c[3 + i].value),
            bias_sigma_counts_per_c: std::array::from_fn(|i| c[3 + i].sigma),
            bias_source: std::array::from_fn(|i| c[3 + i].source.key().to_owned()),
        }
    }

    fn model(&self) -> Result<TriadTemperature, CalFileError> {
        let source = |s: &str| match s {
            "fitted" => Ok(CoefficientSource::Fitted),
            "prior" => Ok(CoefficientSource::Prior),
            other => Err(CalFileError::Inconsistent(
                Inconsistency::TemperatureSource {
                    found: other.to_owned(),
                },
            )),
        };
        let coefficient = |value: f64, sigma: f64, s: &str| -> Result<Coefficient, CalFileError> {
            if !(value.is_finite() && sigma >= 0.0) {
                return Err(CalFileError::Inconsistent(
                    Inconsistency::TemperatureCoefficient,
                ));
            }
            Ok(Coefficient {
                value,
                sigma,
                source: source(s)?,
                predicted_sigma: f64::NAN,
                span_needed_c: None,
            })
        };
        let mut c = Vec::with_capacity(6);
        for i in 0..3 {
            c.push(coefficient(
                self.scale_ppm_per_c[i] * 1e-6,
                self.scale_sigma_ppm_per_c[i] * 1e-6,
                &self.scale_source[i],
            )?);
        }
        for i in 0..3 {
            c.push(coefficient(
                self.bias_counts_per_c[i],
                self.bias_sigma_counts_per_c[i],
                &self.bias_source[i],
            )?);
        }
        Ok(TriadTemperature {
            scale_per_c: [c[0], c[1], c[2]],
            bias_counts_per_c: [c[3], c[4], c[5]],
        })
    }
}

impl TemperatureSection {
    /// The section of a calibration's model.
    pub fn new(m: &TemperatureModel) -> Self {
        Self {
            reference_c: m.reference_c,
            range_c: [m.range_c.0, m.range_c.1],
            accel: TempcoSection::new(&m.accel),
            mag: TempcoSection::new(&m.mag),
        }
    }

    /// The model back; an error names what is wrong.
    pub fn model(&self) -> Result<TemperatureModel, CalFileError> {
        if !(self.reference_c.is_finite()
            && self.range_c.iter().all(|t| t.is_finite())
            && self.range_c[0] <= self.range_c[1])
        {
            return Err(CalFileError::Inconsistent(Inconsistency::TemperatureRange));
        }
        Ok(TemperatureModel {
            reference_c: self.reference_c,
            range_c: (self.range_c[0], self.range_c[1]),
            accel: self.accel.model()?,
            mag: self.mag.model()?,
        })
    }
}

/// The installation layer: `m = A⁻¹·(m_sensor − h)` after the module's own correction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InstallationSection {
    /// `swing` (stops at many headings) or `known_heading` (hard iron only, from a known heading).
    pub method: String,
    /// Soft iron `A`, rows.
    pub soft_iron: [[f64; 3]; 3],
    /// Hard iron `h`, µT, body axes.
    pub hard_iron_ut: [f64; 3],
    /// Parameter groups held at neutral values because the data did not determine them, and why.
    pub held: Vec<String>,
    /// The local field it was estimated against, µT.
    pub reference_field_ut: f64,
    /// The local dip it was estimated against, degrees.
    pub reference_dip_deg: f64,
    /// Static stops used.
    pub poses: usize,
    /// Largest tilt among the stops, degrees.
    pub max_tilt_deg: f64,
    /// RMS of `|m| − F` over the stops, µT (absent for `known_heading`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field_rms_ut: Option<f64>,
    /// χ² per degree of freedom against the stops' own noise (absent for `known_heading`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chi2_reduced: Option<f64>,
    /// Deviation coefficients A, B, C, D, E before (module layer alone), degrees.
    pub deviation_before_deg: [f64; 5],
    /// Their 1σ, degrees.
    pub deviation_before_sigma_deg: [f64; 5],
    /// Largest 1σ of the residual deviation after, over the headings, degrees.
    pub residual_deviation_sigma_deg: f64,
    /// 1σ of the soft iron's rotation about the vertical where the stops' slopes measured it but it was held at
    /// 0 (not beyond 3σ of its noise): `√(r² + σ²)` of the measurement, degrees, an error of every heading that
    /// the residual deviation's covariance does not hold. Absent where it was estimated or not measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held_rotation_sigma_deg: Option<f64>,
    /// How the module sits in the vehicle ([`compassd_model::mount`]): an ArduPilot `AHRS_ORIENTATION` name
    /// (`Yaw90`: the module's x axis to the vehicle's right) or `roll=R,pitch=P,yaw=Y` in degrees; it maps the
    /// module's axes to the vehicle's and applies to both triads before `soft_iron` and `hard_iron_ut` (which are
    /// in the vehicle's axes). Absent: kept from the section this one replaces ([`CalibrationFile::with_installation`]),
    /// else `None`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mount: Option<String>,
    /// The residual heading offset, deviation coefficient A (the lubber line), degrees: added to the heading
    /// after everything else (`δ = magnetic − compass`; a module turned 3° clockwise has A = −3°). Absent: kept
    /// from the section this one replaces, else 0 (unknown).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading_offset_deg: Option<f64>,
    /// 1σ of `heading_offset_deg`, degrees (absent when set by hand).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading_offset_sigma_deg: Option<f64>,
    /// Where `heading_offset_deg` comes from: `gnss_course` (the drive's GNSS course while straight) or `by_hand`
    /// (`--heading-offset-deg`); absent: unknown, held at 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub heading_offset_source: Option<String>,
}

impl InstallationSection {
    /// The result and the deviation card as JSON (`swing --json`, `deviation.json` of `--calibrate --vehicle`).
    pub fn card_json(&self, calibration_id: &str, card: &DeviationCard) -> serde_json::Value {
        serde_json::json!({
            "calibration_id": calibration_id,
            "installation": self,
            "deviation_card": {
                "compass_heading_deg": card.compass_heading_deg,
                "before_deg": card.before_deg,
                "after_deg": card.after_deg,
                "after_sigma_deg": card.after_sigma_deg,
                "coefficients_before_deg": card.coefficients_before,
                "coefficients_before_sigma_deg": card.coefficients_before_sigma,
                "coefficients_after_deg": card.coefficients_after,
                "coefficients_after_sigma_deg": card.coefficients_after_sigma,
                "a_observed": card.a_observed,
            },
        })
    }

    /// The mount (`None` when the section has none). A section that does not parse is refused by `load`.
    pub fn mount(&self) -> compassd_model::mount::Mount {
        self.mount
            .as_deref()
            .and_then(|m| compassd_model::mount::Mount::parse(m).ok())
            .unwrap_or_default()
    }

    /// Whether A is measured: from the GNSS course, with its 1σ.
    pub fn heading_offset_measured(&self) -> bool {
        self.heading_offset_source.as_deref() == Some("gnss_course")
            && self.measured_heading_offset_sigma_deg().is_some()
    }

    fn measured_heading_offset_sigma_deg(&self) -> Option<f64> {
        self.heading_offset_sigma_deg
            .filter(|s| s.is_finite() && *s >= 0.0)
    }

    /// A's 1σ as an error of every heading, degrees: the course's 1σ where measured, else (unknown, held at 0,
    /// or set by hand without a 1σ) [`UNMEASURED_HEADING_OFFSET_SIGMA_DEG`].
    pub fn heading_offset_heading_sigma_deg(&self) -> f64 {
        match self.measured_heading_offset_sigma_deg() {
            Some(s) if self.heading_offset_measured() => s,
            _ => UNMEASURED_HEADING_OFFSET_SIGMA_DEG,
        }
    }

    /// A and where it comes from, for messages: `-3.10° ± 0.20° (GNSS course)`, `+2.00° (by hand; …)` or
    /// `unknown (held at 0°; …)`, the unmeasured ones saying what their 1σ carries and how to measure A.
    pub fn heading_offset_text(&self) -> String {
        match (
            self.heading_offset_deg,
            self.heading_offset_source.as_deref(),
        ) {
            (Some(a), Some(src)) => {
                let source = match src {
                    "gnss_course" => "GNSS course",
                    "by_hand" => "by hand",
                    other => other,
                };
                match self.heading_offset_sigma_deg {
                    Some(s) => format!("{a:+.2}° ± {s:.2}° ({source})"),
                    None => format!(
                        "{a:+.2}° ({source}; not measured: the heading's 1σ includes \
                         {UNMEASURED_HEADING_OFFSET_SIGMA_DEG:.1}° for it, {HOW_TO_MEASURE_A})"
                    ),
                }
            }
            _ => format!(
                "unknown (held at 0°; the heading's 1σ includes {UNMEASURED_HEADING_OFFSET_SIGMA_DEG:.1}° for \
                 it, {HOW_TO_MEASURE_A})"
            ),
        }
    }
}

/// 1σ of a heading offset A that nobody measured, degrees: a module fitted by eye to the vehicle's axis (a
/// bracket's edge against the centreline, a millimetre over a module's few centimetres) and the sensor's own axis
/// to its package (qa6's module: 1° from square) are each about this far off; the field cannot see it (the
/// swing holds A at 0) and only a known heading or the GNSS course measures it. A set by hand carries no 1σ
/// in the file, so it gets the same: nothing says how well it was measured.
pub const UNMEASURED_HEADING_OFFSET_SIGMA_DEG: f64 = 1.0;

/// How A is measured, for the messages that say it is not.
pub const HOW_TO_MEASURE_A: &str = "measure it from the GNSS course: `compassd swing --gnss FILE`, \
     `compassd --calibrate --vehicle --gpsd HOST:PORT`, or the service's learning with gpsd on a land vehicle";

/// Conditions of the calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct Conditions {
    /// `Q₁`, m/s².
    pub gravity_mps2: f64,
    /// `Q₂`, µT; absent for a relative calibration.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub field_ut: Option<f64>,
    /// Where `Q₂` came from: "given", "wmm" or "unknown".
    pub field_source: String,
    /// Latitude, degrees, when given.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub latitude_deg: Option<f64>,
    /// Longitude, degrees, when given.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub longitude_deg: Option<f64>,
    /// Altitude, metres above the WGS 84 ellipsoid, when given.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub altitude_m: Option<f64>,
    /// Date of the WMM evaluation, YYYY-MM-DD.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub date: Option<String>,
    /// Declination, degrees east, when known (WMM or given).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub declination_deg: Option<f64>,
    /// Dip the WMM predicts, degrees, when a location was given.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub wmm_dip_deg: Option<f64>,
    /// The recording or device it came from.
    pub source: String,
    /// Static poses found.
    pub poses_total: usize,
    /// Poses used.
    pub poses_used: usize,
}

/// One triad.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TriadSection {
    /// Unit of the corrected vector: "m/s^2", "uT" or "relative".
    pub unit: String,
    /// Paper form: scale `S`, counts per unit.
    pub scale: [f64; 3],
    /// Paper form: angles α = ∠(x,y), β = ∠(x,z), γ = ∠(y,z) of eq. 3, degrees (90 = orthogonal).
    pub nonorthogonality_deg: [f64; 3],
    /// Paper form: bias `b`, counts.
    pub bias_counts: [f64; 3],
    /// 1σ of scale (counts per unit), of the angles (degrees) and of the bias (counts).
    pub sigma: SigmaSection,
    /// Matrix form: `u = C·(y − b)`, rows; unit per count.
    pub correction_matrix: [[f64; 3]; 3],
}

/// 1σ of one triad's parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SigmaSection {
    /// Scale, counts per unit.
    pub scale: [f64; 3],
    /// Non-orthogonality angles, degrees.
    pub nonorthogonality_deg: [f64; 3],
    /// Bias, counts.
    pub bias_counts: [f64; 3],
}

/// Alignment of the magnetometer to the accelerometer (body) frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlignmentSection {
    /// Euler angles (φ, θ, ψ) of eq. 4, degrees: `M` takes body axes into the magnetometer's frame.
    pub misalignment_deg: [f64; 3],
    /// Their 1σ, degrees.
    pub misalignment_sigma_deg: [f64; 3],
    /// Local dip from the calibration, degrees.
    pub dip_deg: f64,
    /// Its 1σ, degrees.
    pub dip_sigma_deg: f64,
    /// How the alignment was found.
    pub method: String,
}

/// Quality of one triad.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TriadQualitySection {
    /// `Q` in the triad's unit.
    pub reference: f64,
    /// RMS of `|u| − Q`, triad unit.
    pub rms_residual: f64,
    /// The same, % of Q.
    pub rms_residual_pct: f64,
    /// Largest `||u| − Q|`, triad unit.
    pub max_residual: f64,
    /// RMS of `|u| − Q` on poses held out of a second fit, triad unit.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub held_out_rms: Option<f64>,
    /// Poses held out.
    pub held_out_poses: usize,
    /// χ² per degree of freedom against the poses' own noise.
    pub chi2_reduced: f64,
    /// Condition number of the column-scaled Jacobian.
    pub condition_number: f64,
}

/// Quality of the calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QualitySection {
    /// Predicted 1σ heading error, RMS over 12 headings level and at ±30° roll/pitch, degrees.
    pub predicted_heading_error_deg: f64,
    /// The same, level only, degrees.
    pub predicted_heading_error_level_deg: f64,
    /// RMS of the poses' dip about the local dip, degrees.
    pub dip_rms_residual_deg: f64,
    /// Accelerometer.
    pub accel: TriadQualitySection,
    /// Magnetometer.
    pub mag: TriadQualitySection,
    /// The smallest disturbance the rejection caught at every pose used (99.9 % power).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub detectable: Option<DetectableSection>,
    /// The largest heading error, degrees, that a disturbance the rejection misses one time in five could
    /// cause at one pose (external reliability).
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub undetected_heading_effect_deg: Option<f64>,
    /// χ² per degree of freedom of the dip residuals against the poses' own noise.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub dip_chi2_reduced: Option<f64>,
    /// The gates this calibration failed; it was written anyway (`--force`). `apply` warns.
    #[serde(skip_serializing_if = "Vec::is_empty", default)]
    pub failed_gates: Vec<FailedGate>,
}

/// The smallest disturbance the rejection catches, per criterion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectableSection {
    /// Change of `|a|`, m/s².
    pub gravity_mps2: f64,
    /// Change of `|m|`, µT (or relative).
    pub field: f64,
    /// Change of the dip, degrees.
    pub dip_deg: f64,
}

/// A quality gate a calibration failed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FailedGate {
    /// `predicted_heading_error`, `accelerometer_residual`, `magnetometer_residual` or `chi2_consistency`.
    pub gate: String,
    /// What failed, with the figures.
    pub reason: String,
}

impl FailedGate {
    /// The entry for a gate failure of the pipeline.
    pub fn from_gate(g: &compassd_model::pipeline::GateFailure) -> Self {
        Self {
            gate: g.key().to_owned(),
            reason: g.to_string(),
        }
    }
}

/// A rejected pose.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RejectedPose {
    /// Index among the static poses found.
    pub pose_index: usize,
    /// Start time of the pose, seconds.
    pub t_start_s: f64,
    /// "gravity_magnitude", "field_magnitude" or "dip".
    pub criterion: String,
    /// The offending residual: m/s², field unit, or degrees.
    pub residual: f64,
    /// Human-readable reason.
    pub reason: String,
}

/// Why a calibration file cannot be used.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CalFileError {
    /// Not TOML, or not this schema.
    #[error("not a valid calibration file")]
    Parse(#[source] Box<toml::de::Error>),
    /// The calibration could not be written as TOML (a bug: the file's types always serialize).
    #[error("cannot write the calibration as TOML")]
    Serialize(#[source] toml::ser::Error),
    /// TOML without a `schema` key: some other file (a `synth --module-out` module, a config file).
    #[error("not a compassd calibration file (it has no `schema` key): give the file `calibrate`, `swing` or `--calibrate` wrote")]
    NotCalibration,
    /// Another schema or a newer version.
    #[error("calibration file schema `{schema}` version {version} is not supported (this compassd reads `{SCHEMA}` version {VERSION}); recalibrate or upgrade compassd")]
    Version {
        /// Schema found.
        schema: String,
        /// Version found.
        version: u32,
    },
    /// The paper form and the matrix form disagree, or the parameters are impossible.
    #[error("the calibration file is inconsistent: {0}; it was edited by hand or is corrupt: recalibrate")]
    Inconsistent(Inconsistency),
}

/// What in a calibration file contradicts itself or is impossible (shown inside [`CalFileError::Inconsistent`]).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum Inconsistency {
    /// A triad's scale or angles give no correction.
    #[error("[{section}] scale or angles are impossible")]
    ImpossibleTriad {
        /// `accel` or `mag`.
        section: &'static str,
    },
    /// A triad's matrix form is not its paper form.
    #[error(
        "[{section}] correction_matrix does not match scale, nonorthogonality_deg{}",
        if *.section == "mag" { " and the alignment" } else { "" }
    )]
    CorrectionMatrix {
        /// `accel` or `mag`.
        section: &'static str,
    },
    /// `[temperature]` names a source other than `fitted` or `prior`.
    #[error("[temperature] source `{found}` is neither \"fitted\" nor \"prior\"")]
    TemperatureSource {
        /// What the file says.
        found: String,
    },
    /// A temperature coefficient or its 1σ is not a finite number.
    #[error("[temperature] a coefficient or its sigma is not a finite number: calibrate again")]
    TemperatureCoefficient,
    /// The reference or the range of the temperature model.
    #[error("[temperature] reference_c or range_c is not a finite, ordered temperature: calibrate again")]
    TemperatureRange,
    /// The installation's soft iron.
    #[error(
        "[installation] soft_iron is singular, not finite or far from the identity: run `compassd swing` again"
    )]
    SoftIron,
    /// The installation's mount is not one.
    #[error("[installation] mount: {0}")]
    Mount(compassd_model::mount::MountError),
    /// The installation's heading offset A.
    #[error(
        "[installation] heading_offset_deg is not a number of degrees within ±180: set it again with \
         `compassd swing --heading-offset-deg` or `--gnss`"
    )]
    HeadingOffset,
}

fn triad_section(t: &TriadCalibration, unit: &str, correction: &Matrix3<f64>) -> TriadSection {
    let p = t.params;
    let s = t.quality.sigma;
    // σ of an angle from σ of its cosine: |d acos(c)/dc| = 1/sin.
    let angle_sigma = |c: f64, sc: f64| (sc / (1.0 - c * c).max(1e-12).sqrt()).to_degrees();
    let c = p.nonorthogonality_cos;
    TriadSection {
        unit: unit.to_owned(),
        scale: p.scale.into(),
        nonorthogonality_deg: p.nonorthogonality_deg().into(),
        bias_counts: p.bias.into(),
        sigma: SigmaSection {
            scale: [s[0], s[1], s[2]],
            nonorthogonality_deg: [
                angle_sigma(c.x, s[3]),
                angle_sigma(c.y, s[4]),
                angle_sigma(c.z, s[5]),
            ],
            bias_counts: [s[6], s[7], s[8]],
        },
        correction_matrix: rows(correction),
    }
}

fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [
        [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
        [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
        [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
    ]
}

fn from_rows(r: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| r[i][j])
}

fn quality_section(t: &TriadCalibration) -> TriadQualitySection {
    let q = &t.quality;
    TriadQualitySection {
        reference: q.reference,
        rms_residual: q.rms_residual,
        rms_residual_pct: q.rms_residual_pct,
        max_residual: q.max_residual,
        held_out_rms: q.held_out_rms,
        held_out_poses: q.held_out_poses,
        chi2_reduced: q.chi2_reduced,
        condition_number: q.condition_number,
    }
}

impl CalibrationFile {
    /// Builds the file for a calibration. `None` if the calibration has no inverse (never for one that
    /// `calibrate` returned).
    pub fn new(cal: &Calibration, conditions: Conditions, created_utc: String) -> Option<Self> {
        let corrector = cal.corrector()?;
        let mag_unit = if cal.is_relative() { "relative" } else { "uT" };
        let a = &cal.alignment;
        let mut file = Self {
            schema: SCHEMA.to_owned(),
            version: VERSION,
            id: String::new(),
            created_utc,
            relative_field: cal.is_relative(),
            conditions,
            accel: triad_section(&cal.accel, "m/s^2", &corrector.accel_matrix),
            mag: triad_section(&cal.mag, mag_unit, &corrector.mag_matrix),
            alignment: AlignmentSection {
                misalignment_deg: a.angles_rad.map(f64::to_degrees).into(),
                misalignment_sigma_deg: a.angles_sigma_rad.map(f64::to_degrees).into(),
                dip_deg: a.dip_deg,
                dip_sigma_deg: a.dip_sigma_deg,
                method: "dip invariance (no external reference)".to_owned(),
            },
            quality: QualitySection {
                predicted_heading_error_deg: cal.predicted_heading_error_deg,
                predicted_heading_error_level_deg: cal.predicted_heading_error_level_deg,
                dip_rms_residual_deg: cal.dip_rms_residual_deg,
                accel: quality_section(&cal.accel),
                mag: quality_section(&cal.mag),
                detectable: Some(DetectableSection {
                    gravity_mps2: cal.detectable.gravity_mps2,
                    field: cal.detectable.field,
                    dip_deg: cal.detectable.dip_deg,
                }),
                undetected_heading_effect_deg: Some(cal.undetected_heading_effect_deg),
                dip_chi2_reduced: Some(cal.dip_chi2_reduced),
                failed_gates: Vec::new(),
            },
            rejected: cal
                .rejected
                .iter()
                .map(|r| {
                    let (criterion, residual) = match r.reason {
                        RejectReason::GravityMagnitude { residual_mps2 } => {
                            ("gravity_magnitude", residual_mps2)
                        }
                        RejectReason::FieldMagnitude { residual, .. } => {
                            ("field_magnitude", residual)
                        }
                        RejectReason::Dip { residual_deg } => ("dip", residual_deg),
                    };
                    RejectedPose {
                        pose_index: r.pose_index,
                        t_start_s: r.t_start_s,
                        criterion: criterion.to_owned(),
                        residual,
                        reason: r.reason.to_string(),
                    }
                })
                .collect(),
            installation: None,
            temperature: cal.temperature.as_ref().map(TemperatureSection::new),
        };
        file.id = file.parameter_id();
        Some(file)
    }

    /// The matrix-form parameters in the device's image order (the parameter ids: accel bias, accel matrix,
    /// mag bias, mag matrix, row by row). The one place that maps this file onto the device's parameters.
    fn device_parameters(&self) -> Vec<(ParamId, f64)> {
        let (m, b) = self.mag_correction();
        let accel_matrix = rows(&self.accel_correction());
        let mag_matrix: [[f64; 3]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)]));
        let mag_bias: [f64; 3] = b.into();
        let mut out = Vec::with_capacity(24);
        for (bias, matrix, bias_id, matrix_id) in [
            (
                &self.accel.bias_counts,
                &accel_matrix,
                ParamId::accel_bias as fn(u16) -> ParamId,
                ParamId::accel_matrix as fn(u16, u16) -> ParamId,
            ),
            (
                &mag_bias,
                &mag_matrix,
                ParamId::mag_bias,
                ParamId::mag_matrix,
            ),
        ] {
            for (axis, b) in (0u16..).zip(bias) {
                out.push((bias_id(axis), *b));
            }
            for (row, r) in (0u16..).zip(matrix) {
                for (col, v) in (0u16..).zip(r) {
                    out.push((matrix_id(row, col), *v));
                }
            }
        }
        out.sort_by_key(|(id, _)| id.0);
        out
    }

    /// CRC-32C (the protocol's) over the matrix-form parameters as f32 LE in the device's image order, hex.
    fn parameter_id(&self) -> String {
        let bytes: Vec<u8> = self
            .device_parameters()
            .iter()
            .flat_map(|(_, v)| (*v as f32).to_le_bytes())
            .collect();
        format!("{:08x}", crc32c(&bytes))
    }

    /// Adds (or replaces) the installation layer; the id then names the combined correction.
    ///
    /// A section without a mount or heading offset keeps those of the section it replaces (the service's
    /// automatic re-estimate, estimated in the same mounted frame, changes the iron, not how the module sits).
    pub fn with_installation(mut self, mut installation: InstallationSection) -> Self {
        if let Some(old) = &self.installation {
            if installation.mount.is_none() {
                installation.mount.clone_from(&old.mount);
            }
            if installation.heading_offset_source.is_none() {
                installation.heading_offset_deg = old.heading_offset_deg;
                installation.heading_offset_sigma_deg = old.heading_offset_sigma_deg;
                installation
                    .heading_offset_source
                    .clone_from(&old.heading_offset_source);
            }
        }
        self.installation = Some(installation);
        self.id = self.parameter_id();
        self
    }

    /// The device image of this calibration, for a verified write-back.
    pub fn device_image(&self) -> Result<ParamImage, ImageError> {
        if self.relative_field {
            return Err(ImageError::RelativeField);
        }
        let mut image = ParamImage::factory(1.0, 1.0);
        let declination = (
            ParamId::DECLINATION_DEG,
            self.conditions.declination_deg.unwrap_or(f64::NAN),
        );
        for (id, v) in self.device_parameters().into_iter().chain([declination]) {
            image
                .set(id, v as f32)
                .map_err(|code| ImageError::OutOfRange { id, value: v, code })?;
        }
        let id = u32::from_str_radix(&self.id, 16).map_err(|_| ImageError::BadId {
            id: self.id.clone(),
        })?;
        image.set_calibration_id(id);
        Ok(image)
    }

    /// Builds the file for a calibration computed now: the pose counts go into the conditions and the creation
    /// time is the system clock's (UTC).
    pub fn stamped(cal: &Calibration, mut conditions: Conditions) -> Option<Self> {
        conditions.poses_total = cal.poses_total;
        conditions.poses_used = cal.poses_used;
        let created = time::OffsetDateTime::now_utc()
            .format(&time::format_description::well_known::Rfc3339)
            .unwrap_or_default();
        Self::new(cal, conditions, created)
    }

    /// TOML text with a header comment.
    pub fn to_toml(&self) -> Result<String, CalFileError> {
        let body = toml::to_string(self).map_err(CalFileError::Serialize)?;
        Ok(format!(
            "# compassd calibration (schema {SCHEMA} v{VERSION}); see README.md, \"Calibration file\".\n\
             # Apply either form: paper form u = M^-1 T^-1 S^-1 (y - b), or matrix form u = C (y - b).\n{body}"
        ))
    }

    /// Parses and checks a calibration file.
    pub fn from_toml(text: &str) -> Result<Self, CalFileError> {
        #[derive(Deserialize)]
        struct Head {
            schema: Option<String>,
            version: Option<u32>,
        }
        let head: Head = toml::from_str(text).map_err(|e| CalFileError::Parse(Box::new(e)))?;
        let Some(schema) = head.schema else {
            return Err(CalFileError::NotCalibration);
        };
        let version = head.version.unwrap_or(0);
        if schema != SCHEMA || version != VERSION {
            return Err(CalFileError::Version { schema, version });
        }
        let file: Self = toml::from_str(text).map_err(|e| CalFileError::Parse(Box::new(e)))?;
        file.check()?;
        Ok(file)
    }

    /// The paper-form parameters of a triad.
    fn scalar(t: &TriadSection) -> ScalarParams {
        ScalarParams {
            scale: Vector3::from(t.scale),
            nonorthogonality_cos: Vector3::from(t.nonorthogonality_deg)
                .map(|d| d.to_radians().cos()),
            bias: Vector3::from(t.bias_counts),
        }
    }

    fn check(&self) -> Result<(), CalFileError> {
        let misalignment = Vector3::from(self.alignment.misalignment_deg).map(f64::to_radians);
        let checks = [
            ("accel", &self.accel, Matrix3::identity()),
            (
                "mag",
                &self.mag,
                misalignment_matrix(&misalignment).transpose(),
            ),
        ];
        for (name, t, rotation) in checks {
            let p = Self::scalar(t);
            let correction = p.correction().ok_or(CalFileError::Inconsistent(
                Inconsistency::ImpossibleTriad { section: name },
            ))?;
            let expected = rotation * correction;
            let given = from_rows(&t.correction_matrix);
            if !given.iter().all(|v| v.is_finite())
                || (given - expected).norm() > 1e-6 * expected.norm()
            {
                return Err(CalFileError::Inconsistent(
                    Inconsistency::CorrectionMatrix { section: name },
                ));
            }
        }
        if let Some(t) = &self.temperature {
            t.model()?;
        }
        if let Some(inst) = &self.installation {
            let a = from_rows(&inst.soft_iron);
            let finite = a
                .iter()
                .chain(inst.hard_iron_ut.iter())
                .all(|v| v.is_finite());
            // A vehicle's soft iron is a few percent: a matrix far from the identity is a broken file.
            if !finite || a.try_inverse().is_none() || (a - Matrix3::identity()).norm() > 0.5 {
                return Err(CalFileError::Inconsistent(Inconsistency::SoftIron));
            }
            if let Some(m) = &inst.mount {
                compassd_model::mount::Mount::parse(m)
                    .map_err(|e| CalFileError::Inconsistent(Inconsistency::Mount(e)))?;
            }
            if inst
                .heading_offset_deg
                .is_some_and(|a| !(a.is_finite() && a.abs() <= 180.0))
            {
                return Err(CalFileError::Inconsistent(Inconsistency::HeadingOffset));
            }
        }
        Ok(())
    }

    /// The matrix-and-bias corrector, the installation layer included.
    pub fn corrector(&self) -> Corrector {
        let (mag_matrix, mag_bias) = self.mag_correction();
        Corrector {
            accel_matrix: self.accel_correction(),
            accel_bias: Vector3::from(self.accel.bias_counts),
            mag_matrix,
            mag_bias,
        }
    }

    /// The temperature model, when the file has one (checked on loading).
    pub fn temperature_model(&self) -> Option<TemperatureModel> {
        self.temperature.as_ref().and_then(|t| t.model().ok())
    }

    /// [`CalibrationFile::corrector`] at a temperature ([`corrector_at_temperature`]), and whether that
    /// temperature is outside the calibrated range (`None` when the file has no temperature model or no
    /// temperature is given: then the corrector is the file's at its reference temperature). `None` where the
    /// model has no solution (docs/protocol.md 5.6).
    pub fn corrector_at(&self, temperature_c: Option<f64>) -> Option<(Corrector, Option<bool>)> {
        let at = corrector_at_temperature(
            &self.corrector(),
            self.temperature_model().as_ref(),
            temperature_c,
        )?;
        Some((at.corrector, at.extrapolated))
    }

    /// The schema-v2 device image (docs/protocol.md 5.6): [`CalibrationFile::device_image`] and the temperature
    /// slots from `[temperature]` (factory slots, reference 25 °C, when the file has none).
    pub fn device_image_v2(&self) -> Result<ParamImageV2, ImageError> {
        let mut image = ParamImageV2::from_v1(self.device_image()?);
        let Some(m) = self.temperature_model() else {
            return Ok(image);
        };
        let mut slots = vec![(ParamId::TEMPERATURE_REFERENCE_C, m.reference_c)];
        for (k, v) in (0u16..).zip(m.accel.ks().iter()) {
            slots.push((ParamId(ParamId::ACCEL_SCALE_TEMPCO_X.0 + k), *v));
        }
        for (k, v) in (0u16..).zip(m.accel.kb().iter()) {
            slots.push((ParamId(ParamId::ACCEL_BIAS_TEMPCO_X.0 + k), *v));
        }
        for (k, v) in (0u16..).zip(m.mag.ks().iter()) {
            slots.push((ParamId(ParamId::MAG_SCALE_TEMPCO_X.0 + k), *v));
        }
        for (k, v) in (0u16..).zip(m.mag.kb().iter()) {
            slots.push((ParamId(ParamId::MAG_BIAS_TEMPCO_X.0 + k), *v));
        }
        for (id, v) in slots {
            image
                .set(id, v as f32)
                .map_err(|code| ImageError::TemperatureOutOfRange { id, value: v, code })?;
        }
        Ok(image)
    }

    /// Whether the host must compute heading from SAMPLE frames rather than forward the module's HEADING: the
    /// file has a temperature model and the module (its DEVICE_INFO schema) cannot apply it (schema 1).
    pub fn host_must_compensate(&self, device_schema: u16) -> bool {
        self.temperature.is_some() && device_schema < PARAM_SCHEMA_VERSION_V2
    }

    /// Health of one static pose against the temperature-compensated expectation
    /// ([`compassd_model::temperature::health_at`]): with the file's model, or, for a file without one, the
    /// prior about `assumed_reference_c` (the temperature the calibration is taken to hold at, e.g. the first
    /// pose's after the service started). `None` without a known field or an undefined attitude.
    pub fn pose_health(
        &self,
        pose: &compassd_model::pose::Pose,
        prior: &compassd_model::temperature::TemperatureSettings,
        assumed_reference_c: Option<f64>,
    ) -> Option<compassd_model::temperature::HealthExpectation> {
        let q = self.conditions.field_ut?;
        let model = self.temperature_model().or_else(|| {
            let reference_c = assumed_reference_c?;
            Some(TemperatureModel::from_prior(
                reference_c,
                prior,
                &Vector3::from(self.accel.scale),
                &Vector3::from(self.mag.scale),
                1.0,
            ))
        });
        compassd_model::temperature::health_at(
            &self.corrector(),
            model.as_ref(),
            pose,
            q,
            self.alignment.dip_deg,
        )
    }

    /// The module layer in the vehicle's axes (the file's mount applied, without the vehicle's iron and the
    /// heading offset): the frame the installation layer is estimated in.
    pub fn module_corrector(&self) -> Corrector {
        let r = self.mount_rotation();
        let bench = self.bench_corrector();
        Corrector {
            accel_matrix: r * bench.accel_matrix,
            mag_matrix: r * bench.mag_matrix,
            ..bench
        }
    }

    /// The module layer alone in the module's own axes (what the bench calibration gives).
    pub fn bench_corrector(&self) -> Corrector {
        Corrector {
            accel_matrix: from_rows(&self.accel.correction_matrix),
            accel_bias: Vector3::from(self.accel.bias_counts),
            mag_matrix: from_rows(&self.mag.correction_matrix),
            mag_bias: Vector3::from(self.mag.bias_counts),
        }
    }

    /// The mount's `R` (module axes → vehicle axes); the identity without one.
    fn mount_rotation(&self) -> Matrix3<f64> {
        self.installation
            .as_ref()
            .map_or_else(Matrix3::identity, |i| i.mount().vehicle_from_module())
    }

    /// `Rz(−A)` of the heading offset; the identity without one.
    fn heading_rotation(&self) -> Matrix3<f64> {
        self.installation
            .as_ref()
            .and_then(|i| i.heading_offset_deg)
            .map_or_else(
                Matrix3::identity,
                compassd_model::mount::heading_offset_rotation,
            )
    }

    /// The accelerometer's `C` with the mount and the heading offset: `Rz(−A)·R·C`.
    fn accel_correction(&self) -> Matrix3<f64> {
        self.heading_rotation() * self.mount_rotation() * from_rows(&self.accel.correction_matrix)
    }

    /// The magnetometer's `C` and `b` with the mount, the installation and the heading offset composed in:
    /// `m = Rz(−A)·S⁻¹(R·C(y − b) − h)` (`S` the soft iron) is `C' (y − b')` with `C' = Rz(−A)·S⁻¹·R·C` and
    /// `b' = b + C⁻¹Rᵀh`. The one place the layers meet: the corrector, the device image and so the module's
    /// own HEADING (its image holds full 3×3 matrices for both triads, so it carries the rotation) are the
    /// vehicle's.
    fn mag_correction(&self) -> (nalgebra::Matrix3<f64>, Vector3<f64>) {
        let c = from_rows(&self.mag.correction_matrix);
        let b = Vector3::from(self.mag.bias_counts);
        let Some(inst) = &self.installation else {
            return (c, b);
        };
        let r = self.mount_rotation();
        let turn = self.heading_rotation();
        let a = from_rows(&inst.soft_iron);
        let h = Vector3::from(inst.hard_iron_ut);
        match (a.try_inverse(), c.try_inverse()) {
            (Some(a_inv), Some(c_inv)) => (turn * a_inv * r * c, b + c_inv * r.transpose() * h),
            // `load` refuses a singular installation; a file built in memory keeps the module layer.
            _ => (turn * r * c, b),
        }
    }
}

fn held_key(h: Held) -> &'static str {
    match h {
        Held::HeadingOffset => "heading_offset",
        Held::VerticalSoftIron => "vertical_soft_iron",
    }
}

impl InstallationSection {
    /// The calibration file's `[installation]` section for an estimate and its card (also the service's automatic
    /// re-estimation and `--calibrate --vehicle`).
    pub fn from_estimate(inst: &Installation, card: &DeviationCard, method: &str) -> Self {
        let a = inst.soft_iron;
        Self {
            method: method.to_owned(),
            soft_iron: std::array::from_fn(|r| std::array::from_fn(|c| a[(r, c)])),
            hard_iron_ut: inst.hard_iron_ut.into(),
            held: inst
                .held
                .iter()
                .map(|h| format!("{}: {h}", held_key(*h)))
                .collect(),
            reference_field_ut: inst.reference.field_ut,
            reference_dip_deg: inst.reference.dip_deg,
            poses: inst.poses,
            max_tilt_deg: inst.max_tilt_deg,
            field_rms_ut: inst.field_rms_ut.is_finite().then_some(inst.field_rms_ut),
            chi2_reduced: inst.chi2_reduced.is_finite().then_some(inst.chi2_reduced),
            deviation_before_deg: card.coefficients_before,
            deviation_before_sigma_deg: card.coefficients_before_sigma,
            residual_deviation_sigma_deg: card.after_sigma_deg.iter().fold(0.0, |m, v| m.max(*v)),
            held_rotation_sigma_deg: Some(inst.held_rotation_sigma_deg()).filter(|s| *s > 0.0),
            // Kept from the section this one replaces unless the caller sets them (`with_installation`).
            mount: None,
            heading_offset_deg: None,
            heading_offset_sigma_deg: None,
            heading_offset_source: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use compassd_model::temperature::{CoefficientSource, TEMPCO_COUNT};

    fn model() -> TemperatureModel {
        let c = |value: f64, source: CoefficientSource| Coefficient {
            value,
            sigma: 1e-3,
            source,
            predicted_sigma: 1e-3,
            span_needed_c: None,
        };
        let triad = |k: f64| TriadTemperature {
            scale_per_c: [k, k * 1.1, k * 0.9].map(|v| c(v, CoefficientSource::Fitted)),
            bias_counts_per_c: [0.5, -0.25, 0.0].map(|v| c(v, CoefficientSource::Prior)),
        };
        TemperatureModel {
            reference_c: 20.0,
            range_c: (0.0, 40.0),
            accel: triad(1e-4),
            mag: triad(-3e-3),
        }
    }

    /// A calibration file computed from a recording made while the module warmed: the v2 image carries the
    /// model's coefficients, a v1 module needs the host's correction, and health holds across 60 °C.
    #[test]
    fn a_toml_without_a_schema_is_not_a_calibration_and_another_schema_is_a_version() {
        // A `synth --module-out` file or a config file said "schema `` version 0 is not supported": it is
        // not an old calibration, it is not one at all.
        let e = CalibrationFile::from_toml("[accel]\nscale = [1.0, 1.0, 1.0]\n")
            .expect_err("a module file is not a calibration");
        assert_eq!(e, CalFileError::NotCalibration);
        assert!(
            e.to_string().contains("not a compassd calibration file"),
            "{e}"
        );
        let e = CalibrationFile::from_toml("schema = \"other\"\nversion = 3\n")
            .expect_err("another schema");
        assert!(
            matches!(e, CalFileError::Version { version: 3, .. }),
            "{e:?}"
        );
    }

    #[test]
    fn v2_image_host_correction_and_health_from_a_warm_recording() {
        use compassd_truth::{MotionScript, MotionSettings, TemperatureScript, TruthModule};
        use std::io::Write;
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let raw = dir.path().join("warm.csv");
        let module = TruthModule::random(9);
        let mut f =
            std::io::BufWriter::new(std::fs::File::create(&raw).unwrap_or_else(|e| panic!("{e}")));
        let stream = compassd_truth::SampleStream::new(
            module.clone(),
            &MotionScript::HandHeld { poses: 40 },
            MotionSettings {
                rate_hz: 50.0,
                temperature_script: Some(TemperatureScript::Heater {
                    start_c: 0.0,
                    end_c: 40.0,
                    rate_c_per_s: 0.25,
                }),
                ..MotionSettings::default()
            },
            3,
        );
        crate::csvio::write_set_reset_recording(
            stream.map(|s| crate::csvio::SetResetSample {
                t_s: s.raw.t_s,
                accel: s.raw.accel,
                mag: s.raw.mag,
                temperature_c: s.raw.temperature_c,
            }),
            &mut f,
        )
        .unwrap_or_else(|e| panic!("{e}"));
        f.flush().unwrap_or_else(|e| panic!("{e}"));
        let outcome = crate::offline::calibrate_recording(
            &raw,
            &crate::calsetup::FieldSource {
                field_ut: Some(module.environment.field_ut),
                ..crate::calsetup::FieldSource::default()
            },
        )
        .unwrap_or_else(|e| panic!("{e}"));
        let file = outcome.file;
        let m = file
            .temperature_model()
            .unwrap_or_else(|| panic!("no model"));
        let image = file.device_image_v2().unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(image.reference_c(), m.reference_c as f32);
        assert_eq!(image.mag_tempco().0[1], m.mag.ks()[1] as f32);
        assert_eq!(
            image.v1,
            file.device_image().unwrap_or_else(|e| panic!("{e}"))
        );
        assert!(file.host_must_compensate(1) && !file.host_must_compensate(2));
        // The module's own v2 correction and the host's agree on a raw reading at 55 °C.
        let (accel, set, reset) = (
            [100i16, -200, -16000],
            [400i16, 150, 700],
            [-380i16, -170, -650],
        );
        let y_m = Vector3::from([0, 1, 2].map(|i| (f64::from(set[i]) - f64::from(reset[i])) / 2.0));
        let y_a = Vector3::from(accel.map(f64::from));
        // The service's path: the host's solution for a v1 module (docs/protocol.md 5.6 rule 2).
        let host_solution = crate::active::ActiveCalibration::from_file(&file, None);
        let (host, extrapolated) = host_solution
            .attitude_at(&y_a, &y_m, Some(55.0))
            .unwrap_or_else(|| panic!("no attitude"));
        assert_eq!(extrapolated, Some(true));
        let dev = compassd_model::heading::attitude(
            &Vector3::from(image.correct_accel_at(accel, 55.0)),
            &Vector3::from(image.correct_mag_at(set, reset, 55.0)),
        )
        .unwrap_or_else(|| panic!("no attitude"));
        assert!(
            (host.heading_deg - dev.heading_deg).abs() < 0.01,
            "{} vs {}",
            host.heading_deg,
            dev.heading_deg
        );
        // 5.6: no solution once 1 + k_s·ΔT ≤ 0.5 (k_s ≈ −0.3 %/°C: far above the reference); an invalid
        // temperature (None) is ΔT = 0, the calibration as it holds at its reference.
        assert!(host_solution
            .attitude_at(&y_a, &y_m, Some(m.reference_c + 1000.0))
            .is_none());
        let (at_reference, _) = host_solution
            .attitude_at(&y_a, &y_m, None)
            .unwrap_or_else(|| panic!("no attitude"));
        let base = file
            .corrector()
            .attitude(&y_a, &y_m)
            .unwrap_or_else(|| panic!("no attitude"));
        assert_eq!(at_reference.heading_deg, base.heading_deg);
    }

    /// The `[temperature]` section gives back the model it was written from, sources included, and refuses a
    /// source it does not know.
    #[test]
    fn temperature_section_round_trip() -> Result<(), CalFileError> {
        let m = model();
        let section = TemperatureSection::new(&m);
        let text = toml::to_string(&section).map_err(CalFileError::Serialize)?;
        let back: TemperatureSection =
            toml::from_str(&text).map_err(|e| CalFileError::Parse(Box::new(e)))?;
        let got = back.model()?;
        assert_eq!(got.reference_c, 20.0);
        assert_eq!(got.range_c, (0.0, 40.0));
        for (a, b) in got
            .mag
            .coefficients()
            .iter()
            .zip(m.mag.coefficients().iter())
            .take(TEMPCO_COUNT)
        {
            assert!((a.value - b.value).abs() < 1e-15 && a.source == b.source);
        }
        let mut bad = back;
        bad.mag.scale_source[1] = "guessed".into();
        assert!(matches!(bad.model(), Err(CalFileError::Inconsistent(_))));
        Ok(())
    }

    fn installation(mount: &str, offset: Option<f64>) -> InstallationSection {
        InstallationSection {
            method: "swing".into(),
            soft_iron: [[1.02, 0.01, 0.0], [0.01, 0.97, 0.0], [0.0, 0.0, 1.0]],
            hard_iron_ut: [6.0, -4.0, 3.0],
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
            mount: Some(mount.into()),
            heading_offset_deg: offset,
            heading_offset_sigma_deg: offset.map(|_| 0.2),
            heading_offset_source: offset.map(|_| "gnss_course".into()),
        }
    }

    /// A module turned 90° clockwise (`Yaw90`) and then 3° more (A = −3°) in a vehicle with iron: the file's
    /// corrector and its device image give the vehicle's heading, pitch and roll.
    #[test]
    #[allow(clippy::unwrap_used)]
    fn the_mount_and_heading_offset_make_the_vehicles_attitude() {
        use compassd_model::heading::{attitude, heading_difference_deg};
        use compassd_model::mount::{heading_offset_rotation, Mount};
        let bench = crate::offline::example_calibration();
        let inst = installation("Yaw90", Some(-3.0));
        let file = bench.clone().with_installation(inst.clone());
        let c_bench = bench.bench_corrector();
        // The physical module sits at yaw 93° in the vehicle: vehicle = Rz(93°)·module.
        let r_true =
            heading_offset_rotation(-3.0) * Mount::parse("Yaw90").unwrap().vehicle_from_module();
        let a = from_rows(&inst.soft_iron);
        let h = Vector3::from(inst.hard_iron_ut);
        let c = file.corrector();
        let image = file.device_image().unwrap();
        for (yaw, pitch, roll) in [(10.0, 2.0, -1.0), (135.0, -4.0, 3.0), (290.0, 0.5, 5.0)] {
            let nb = compassd_model::frame::body_from_ned(yaw, pitch, roll);
            let g_vehicle = nb * Vector3::new(0.0, 0.0, -9.80665);
            // The vehicle's iron acts in the mounted frame (before A), as the swing estimates it.
            let turn = heading_offset_rotation(-3.0);
            let f_mounted =
                a * (turn.transpose() * (nb * compassd_model::frame::field_ned(50.0, 60.0))) + h;
            let f_module = Mount::parse("Yaw90")
                .unwrap()
                .vehicle_from_module()
                .transpose()
                * f_mounted;
            let g_module = r_true.transpose() * g_vehicle;
            // Raw counts of the module for those readings.
            let y_a = c_bench.accel_matrix.try_inverse().unwrap() * g_module + c_bench.accel_bias;
            let y_m = c_bench.mag_matrix.try_inverse().unwrap() * f_module + c_bench.mag_bias;
            let att = c.attitude(&y_a, &y_m).unwrap();
            assert!(
                heading_difference_deg(att.heading_deg, yaw).abs() < 1e-6,
                "{yaw}: {att:?}"
            );
            assert!(
                (att.pitch_deg - pitch).abs() < 1e-6 && (att.roll_deg - roll).abs() < 1e-6,
                "{att:?}"
            );
            // The device image holds the same matrices (f32): the module's own HEADING is the vehicle's.
            let m = |id: ParamId| f64::from(image.get(id).unwrap());
            let ca = Matrix3::from_fn(|r, k| m(ParamId::accel_matrix(r as u16, k as u16)));
            let cm = Matrix3::from_fn(|r, k| m(ParamId::mag_matrix(r as u16, k as u16)));
            let ba = Vector3::from_fn(|r, _| m(ParamId::accel_bias(r as u16)));
            let bm = Vector3::from_fn(|r, _| m(ParamId::mag_bias(r as u16)));
            let dev = attitude(&(ca * (y_a - ba)), &(cm * (y_m - bm))).unwrap();
            assert!(
                heading_difference_deg(dev.heading_deg, yaw).abs() < 0.01,
                "{dev:?}"
            );
        }
        // A re-estimate without a mount keeps the declared one and A; a bad mount is refused on loading.
        let mut again = installation("None", None);
        again.mount = None;
        let kept = file.clone().with_installation(again);
        let k = kept.installation.as_ref().unwrap();
        assert_eq!(k.mount.as_deref(), Some("Yaw90"));
        assert_eq!(k.heading_offset_deg, Some(-3.0));
        assert!(
            k.heading_offset_text().contains("GNSS course"),
            "{}",
            k.heading_offset_text()
        );
        let mut bad = file.clone();
        if let Some(i) = bad.installation.as_mut() {
            i.mount = Some("Yaw91".into());
        }
        let text = bad.to_toml().unwrap();
        let err = CalibrationFile::from_toml(&text).unwrap_err();
        assert!(err.to_string().contains("mount"), "{err}");
        // Round trip.
        let back = CalibrationFile::from_toml(&file.to_toml().unwrap()).unwrap();
        assert_eq!(back, file);
    }
}
