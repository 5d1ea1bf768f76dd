//! JSON lines, sans-IO: one object per line, unknown values `null`.
//!
//! ```text
//! {"t":12.5,"time":"2024-05-01T12:00:00.123Z","heading_deg":123.4,"true_heading_deg":120.2,
//!  "declination_deg":-3.2,"roll_deg":1.0,"pitch_deg":-0.5,"field_ut":49.1,"dip_deg":66.2,
//!  "calibration_id":"c-7","predicted_heading_error_deg":0.8,"health":"ok","health_reason":null,"source":"host",
//!  "device_status":"ok","device_flags":0}
//! ```
//! (on one line). `time` is the host time in RFC 3339 UTC with milliseconds; `t` the device
//! time in seconds. `heading_deg` is magnetic; `true_heading_deg` is `null` unless the
//! declination is known. Headings are normalised to `[0, 360)`.

use serde::Serialize;
use time::format_description::well_known::Rfc3339;
use time::OffsetDateTime;

use super::heading::{finite, CalibrationHealth, HeadingOutput, HeadingSource};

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
    device_status: &'a str,
    device_flags: u32,
}

/// The host time as RFC 3339 UTC with millisecond precision, e.g. `2024-05-01T12:00:00.123Z`.
pub(crate) fn rfc3339_utc(time: std::time::SystemTime) -> Option<String> {
    let dt = OffsetDateTime::from(time);
    let ms = dt.millisecond();
    let dt = dt.replace_millisecond(ms).ok()?;
    dt.format(&Rfc3339).ok()
}

/// The JSON line for the report, ending in `\n`.
pub(crate) fn format_json_line(report: &HeadingOutput) -> String {
    let line = JsonLine {
        t: finite(Some(report.device_time_s)),
        time: rfc3339_utc(report.host_time),
        heading_deg: report.magnetic_heading(),
        true_heading_deg: report.true_heading(),
        declination_deg: report.declination(),
        roll_deg: finite(report.roll_deg),
        pitch_deg: finite(report.pitch_deg),
        field_ut: finite(report.field_ut),
        dip_deg: finite(report.dip_deg),
        calibration_id: report.calibration_id.as_deref(),
        predicted_heading_error_deg: finite(report.predicted_heading_error_deg),
        health: report.health,
        health_reason: report.health_reason.as_deref(),
        source: report.source,
        device_status: &report.device_status,
        device_flags: report.device_flags,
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
        assert_eq!(v["calibration_id"], "cal-7");
        assert_eq!(v["predicted_heading_error_deg"], 0.8);
        assert_eq!(v["health"], "ok");
        assert_eq!(v["source"], "host");
        assert_eq!(v["device_status"], "ok");
        assert_eq!(v["device_flags"], 5);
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
        ] {
            assert!(obj.get(key).is_some_and(Value::is_null), "{key}: {v}");
        }
        assert_eq!(v["time"], "1970-01-01T00:00:00Z");
        assert_eq!(v["health"], "unknown");
        assert_eq!(v["source"], "module");
        assert_eq!(obj.len(), 16);
    }
}
