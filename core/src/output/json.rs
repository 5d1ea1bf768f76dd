//! JSON lines, sans-IO: one object per line, unknown values `null`.
//!
//! ```text
//! {"t":12.5,"time":"2024-05-01T12:00:00.123Z","heading_deg":123.4,"true_heading_deg":120.2,
//!  "declination_deg":-3.2,"roll_deg":1.0,"pitch_deg":-0.5,"field_ut":49.1,"dip_deg":66.2,
//!  "calibration_id":"c-7","predicted_heading_error_deg":0.8,"health":"ok","health_reason":null,"source":"host",
//!  "temperature_c":31.25,"temperature_extrapolated":false,"device_status":"ok","device_flags":0}
//! ```
//! (on one line). `time` is the host time in RFC 3339 UTC with milliseconds; `t` the device
//! time in seconds. `heading_deg` is magnetic; `true_heading_deg` is `null` unless the
//! declination is known. Headings are normalised to `[0, 360)`. `source` says who computed the heading: the
//! module (its HEADING frame) or the host (from SAMPLE frames, e.g. for a schema-1 module whose calibration
//! has a temperature model it cannot apply); `temperature_c` and `temperature_extrapolated` (outside the
//! calibration's temperature range) are given when the host applied a temperature model, `null` otherwise.
//! `heading_sigma_deg`, `pitch_sigma_deg`, `roll_sigma_deg` (1σ, degrees), `attitude_quality` (`initialising`,
//! `still`, `gnss_aided`, `unaided`, `carried`), `dynamic` (the vehicle accelerates or turns) and
//! `gnss_aided` follow from the attitude estimator, `null` when it did not make the heading; then (the plain
//! tilt compensation) `heading_sigma_deg` is the plain heading's 1σ (the calibration's predicted error, the
//! sample's noise, the tilt an unseen acceleration can cause), `null` only when the calibration's predicted
//! error is not known (no record of it and no static pose judged yet: docs/consumers.md). `installation`, for a
//! module in a vehicle (a mount or `installation.vehicle`): `swung` (the calibration in force has an installation
//! layer), `unswung` (it has none; the 1σ covers the iron the health limits would not show) or `not_calibrated`
//! (it has none and the field shows the vehicle's iron: swing the vehicle); `null` otherwise.

use serde::Serialize;
use time::format_description::well_known::Rfc3339;
use time::OffsetDateTime;

use super::heading::{finite, CalibrationHealth, HeadingOutput, HeadingSource, InstallationState};

#[derive(Serialize)]
struct JsonLine<'a> {
    t: Option<f64>,
    time: Option<String>,
    heading_deg: Option<f64>,
    true_heading_deg: Option<f64>,
    declination_deg: Option<f64>,
    roll_deg: Option<f64>,
    pitch_deg: Option<f64>,
    field_ut: Option<f64>,
    dip_deg: Option<f64>,
    calibration_id: Option<&'a str>,
    predicted_heading_error_deg: Option<f64>,
    health: CalibrationHealth,
    health_reason: Option<&'a str>,
    source: HeadingSource,
    temperature_c: Option<f64>,
    temperature_extrapolated: Option<bool>,
    device_status: &'a str,
    device_flags: u32,
    heading_sigma_deg: Option<f64>,
    pitch_sigma_deg: Option<f64>,
    roll_sigma_deg: Option<f64>,
    attitude_quality: Option<&'static str>,
    dynamic: Option<bool>,
    gnss_aided: Option<bool>,
    installation: Option<&'static str>,
}

/// The host time as RFC 3339 UTC with millisecond precision, e.g. `2024-05-01T12:00:00.123Z`.
pub fn rfc3339_utc(time: std::time::SystemTime) -> Option<String> {
    let dt = OffsetDateTime::from(time);
    let ms = dt.millisecond();
    let dt = dt.replace_millisecond(ms).ok()?;
    dt.format(&Rfc3339).ok()
}

/// `v` rounded to `1 / per_unit`: the value's resolution, so that a time of 807.1 s is written `807.1`, not
/// `807.0999999999999` (the shortest decimal that reads back as the rounded value is what serde_json writes).
fn at_resolution(v: Option<f64>, per_unit: f64) -> Option<f64> {
    finite(v).map(|x| (x * per_unit).round() / per_unit)
}

/// Device time: the module stamps microseconds.
const PER_SECOND: f64 = 1e6;
/// Angles: the module's HEADING frame carries hundredths of a degree.
const PER_DEGREE: f64 = 100.0;
/// Field intensity: hundredths of a microtesla, as in the HEADING frame.
const PER_MICROTESLA: f64 = 100.0;

/// Temperature: hundredths of a degree Celsius, as in the SAMPLE frame.
const PER_CELSIUS: f64 = 100.0;

/// The JSON line for the report, ending in `\n`.
pub fn format_json_line(report: &HeadingOutput) -> String {
    let line = JsonLine {
        t: at_resolution(Some(report.device_time_s), PER_SECOND),
        time: rfc3339_utc(report.host_time),
        // A heading that rounds up to 360.00 is 0.00.
        heading_deg: at_resolution(report.magnetic_heading(), PER_DEGREE).map(|h| h % 360.0),
        true_heading_deg: at_resolution(report.true_heading(), PER_DEGREE).map(|h| h % 360.0),
        declination_deg: at_resolution(report.declination(), PER_DEGREE),
        roll_deg: at_resolution(report.roll_deg, PER_DEGREE),
        pitch_deg: at_resolution(report.pitch_deg, PER_DEGREE),
        field_ut: at_resolution(report.field_ut, PER_MICROTESLA),
        dip_deg: at_resolution(report.dip_deg, PER_DEGREE),
        calibration_id: report.calibration_id.as_deref(),
        predicted_heading_error_deg: at_resolution(report.predicted_heading_error_deg, PER_DEGREE),
        health: report.health,
        health_reason: report.health_reason.as_deref(),
        source: report.source,
        temperature_c: at_resolution(report.temperature_c, PER_CELSIUS),
        temperature_extrapolated: report.temperature_extrapolated,
        device_status: &report.device_status,
        device_flags: report.device_flags,
        heading_sigma_deg: at_resolution(
            report
                .attitude
                .map(|a| a.heading_sigma_deg)
                .or(report.plain_heading_sigma_deg),
            PER_DEGREE,
        ),
        pitch_sigma_deg: at_resolution(report.attitude.map(|a| a.pitch_sigma_deg), PER_DEGREE),
        roll_sigma_deg: at_resolution(report.attitude.map(|a| a.roll_sigma_deg), PER_DEGREE),
        attitude_quality: report.attitude.map(|a| a.quality.as_str()),
        dynamic: report.attitude.map(|a| a.dynamic),
        gnss_aided: report.attitude.map(|a| a.gnss_aided),
        installation: report.installation.map(InstallationState::as_str),
    };
    // Serialising this struct (plain fields, no maps) cannot fail; keep a valid line regardless.
    let mut s = serde_json::to_string(&line).unwrap_or_else(|_| "{}".to_owned());
    s.push('\n');
    s
}

#[cfg(test)]
mod tests {
    use std::time::{Duration, SystemTime};

    use serde_json::Value;

    use super::*;

    #[test]
    fn full_report() {
        let mut r = HeadingOutput::new(
            12.5,
            SystemTime::UNIX_EPOCH + Duration::from_millis(1_714_564_800_123),
            HeadingSource::Host,
        );
        r.heading_deg = Some(123.4);
        r.declination_deg = Some(-3.25);
        r.roll_deg = Some(1.0);
        r.pitch_deg = Some(-0.5);
        r.field_ut = Some(49.1);
        r.dip_deg = Some(66.2);
        r.calibration_id = Some("cal-7".to_owned());
        r.predicted_heading_error_deg = Some(0.8);
        r.health = CalibrationHealth::Ok;
        r.device_flags = 5;
        r.temperature_c = Some(61.234_5);
        r.temperature_extrapolated = Some(true);
        let line = format_json_line(&r);
        assert!(line.ends_with('\n'));
        assert_eq!(line.matches('\n').count(), 1);
        let v: Value = serde_json::from_str(&line).expect("json");
        assert_eq!(v["t"], 12.5);
        assert_eq!(v["time"], "2024-05-01T12:00:00.123Z");
        assert_eq!(v["heading_deg"], 123.4);
        let t = v["true_heading_deg"].as_f64().expect("true heading");
        assert!((t - 120.15).abs() < 1e-9);
        assert_eq!(v["declination_deg"], -3.25);
        assert_eq!(v["roll_deg"], 1.0);
        assert_eq!(v["pitch_deg"], -0.5);
        assert_eq!(v["field_ut"], 49.1);
        assert_eq!(v["dip_deg"], 66.2);
        assert_eq!(v["temperature_c"], 61.23);
        assert_eq!(v["temperature_extrapolated"], true);
        assert_eq!(v["calibration_id"], "cal-7");
        assert_eq!(v["predicted_heading_error_deg"], 0.8);
        assert_eq!(v["health"], "ok");
        assert_eq!(v["source"], "host");
        assert_eq!(v["device_status"], "ok");
        assert_eq!(v["device_flags"], 5);
    }

    #[test]
    fn values_are_written_at_their_resolution() {
        // 8071 samples at 100 Hz summed as floats: 80.70999999999..., the line says 80.71.
        let t = (0..8071).fold(0.0, |t: f64, _| t + 0.01);
        assert_ne!(t, 80.71);
        let mut r = HeadingOutput::new(t, SystemTime::UNIX_EPOCH, HeadingSource::Host);
        r.heading_deg = Some(359.996);
        r.roll_deg = Some(0.1 + 0.2);
        r.field_ut = Some(49.123_456);
        r.predicted_heading_error_deg = Some(0.123_456);
        let line = format_json_line(&r);
        assert!(line.contains("\"t\":80.71,"), "{line}");
        assert!(line.contains("\"heading_deg\":0.0,"), "{line}");
        assert!(line.contains("\"roll_deg\":0.3,"), "{line}");
        assert!(line.contains("\"field_ut\":49.12,"), "{line}");
        assert!(
            line.contains("\"predicted_heading_error_deg\":0.12,"),
            "{line}"
        );
        let r = HeadingOutput::new(
            807.099_999_999_999_9,
            SystemTime::UNIX_EPOCH,
            HeadingSource::Host,
        );
        assert!(format_json_line(&r).contains("\"t\":807.1,"));
    }

    #[test]
    fn unknowns_are_null() {
        let mut r = HeadingOutput::new(f64::NAN, SystemTime::UNIX_EPOCH, HeadingSource::Module);
        r.roll_deg = Some(f64::INFINITY);
        r.true_heading_deg = Some(10.0); // without declination it is not reported
        let v: Value = serde_json::from_str(&format_json_line(&r)).expect("json");
        let obj = v.as_object().expect("object");
        for key in [
            "t",
            "heading_deg",
            "true_heading_deg",
            "declination_deg",
            "roll_deg",
            "pitch_deg",
            "field_ut",
            "dip_deg",
            "calibration_id",
            "predicted_heading_error_deg",
            "health_reason",
            "temperature_c",
            "temperature_extrapolated",
            "heading_sigma_deg",
            "pitch_sigma_deg",
            "roll_sigma_deg",
            "attitude_quality",
            "dynamic",
            "gnss_aided",
            "installation",
        ] {
            assert!(obj.get(key).is_some_and(Value::is_null), "{key}: {v}");
        }
        assert_eq!(v["time"], "1970-01-01T00:00:00Z");
        assert_eq!(v["health"], "unknown");
        assert_eq!(v["source"], "module");
        assert_eq!(obj.len(), 25);
    }
}
