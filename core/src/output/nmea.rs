//! NMEA 0183 sentences, sans-IO: `HDG` (magnetic heading, variation), `HDT` (true heading), `THS` (true
//! heading and its mode, when the attitude estimator made the report) and `$PTNTHTM` (attitude and its
//! quality for gpsd; `output.nmea_ptnthtm`, on by default).
//!
//! Layout (talker `HC`, "heading – magnetic compass", by default):
//!
//! ```text
//! $HCHDG,<heading>,<deviation>,<dev E/W>,<variation>,<var E/W>*hh\r\n
//! $HCHDT,<true heading>,T*hh\r\n
//! $HCTHS,<true heading>,<mode A/E/V>*hh\r\n
//! ```
//!
//! - `HDG` heading is compassd's magnetic heading (already tilt-compensated and deviation
//!   corrected), so the deviation fields are always empty. Variation is the declination,
//!   `E` when east (positive) and `W` when west; both fields are empty when it is unknown.
//! - `HDT` is sent only when the declination is known. `THS` carries the same true heading as `HDT` (HDG's
//!   heading plus its variation, each as written), so a listener taking either sees one value.
//! - Who reads `THS` (checked in their sources): OpenCPN from 5.14 (mode `A` only; its heading priority
//!   keeps the first heading sentence of a connection, our `HDG`, unless the user raises `THS`), Signal K's
//!   nmea0183-signalk after 3.20.1 (every mode but `V`, to `navigation.headingTrue`), gpsd from 3.24 (parsed
//!   and logged, not reported); gpsd 3.22/3.23 and older OpenCPN and Signal K ignore it.
//! - When the heading itself is unknown nothing is sent at all: an `HDG` with an empty
//!   heading field is legal NMEA but gpsd, OpenCPN and Signal K's parser treat it as an error
//!   or as a heading of 0, so silence (their usual "no data" timeout) is the safer signal.
//! - Angles carry one decimal and are normalised to `[0, 360)` after rounding (never `360.0`).
//! - The checksum is the XOR of the bytes between `$` and `*`, two uppercase hex digits.
//!   Every sentence ends in `\r\n` and is at most [`NMEA_MAX_SENTENCE_LEN`] characters.

use std::fmt::{self, Write as _};

use super::heading::{finite, HeadingOutput};

/// Longest sentence NMEA 0183 allows, including `$` and the final `\r\n`.
pub const NMEA_MAX_SENTENCE_LEN: usize = 82;

/// A two-character NMEA talker ID (upper-case letters or digits), `HC` by default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Talker([u8; 2]);

/// Error for a talker ID that is not two upper-case ASCII letters or digits.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("NMEA talker ID must be two upper-case ASCII letters or digits, got {0:?}")]
pub struct InvalidTalker(pub String);

impl Talker {
    /// `HC`: heading, magnetic compass.
    pub const COMPASS: Self = Self(*b"HC");

    /// Validate a talker ID such as `"HC"` or `"II"`.
    pub fn new(id: &str) -> Result<Self, InvalidTalker> {
        match id.as_bytes() {
            &[a, b]
                if [a, b]
                    .iter()
                    .all(|c| c.is_ascii_uppercase() || c.is_ascii_digit()) =>
            {
                Ok(Self([a, b]))
            }
            _ => Err(InvalidTalker(id.to_owned())),
        }
    }

    /// The ID as text.
    pub fn as_str(&self) -> &str {
        // Only ASCII bytes are ever stored.
        std::str::from_utf8(&self.0).unwrap_or("HC")
    }
}

impl Default for Talker {
    fn default() -> Self {
        Self::COMPASS
    }
}

impl fmt::Display for Talker {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// XOR of all bytes (the bytes between `$` and `*` of a sentence).
pub fn nmea_checksum(body: &[u8]) -> u8 {
    body.iter().fold(0, |acc, b| acc ^ b)
}

/// `$<body>*hh\r\n` for a body such as `HCHDT,123.4,T`.
fn sentence(body: &str) -> String {
    let mut s = String::with_capacity(body.len() + 6);
    s.push('$');
    s.push_str(body);
    // Writing to a String cannot fail.
    let _ = write!(s, "*{:02X}\r\n", nmea_checksum(body.as_bytes()));
    debug_assert!(s.len() <= NMEA_MAX_SENTENCE_LEN, "sentence too long: {s:?}");
    s
}

/// A non-negative angle with one decimal, e.g. `7.0`, `359.9`. Rounds half away from zero.
fn tenths(deg: f64) -> String {
    let t = (deg.abs() * 10.0).round() as u64;
    format!("{}.{}", t / 10, t % 10)
}

/// A heading with one decimal in `[0.0, 359.9]` (359.96 becomes `0.0`).
fn heading_field(deg: f64) -> String {
    let t = (deg.rem_euclid(360.0) * 10.0).round() as u64 % 3600;
    format!("{}.{}", t / 10, t % 10)
}

/// `HDG` for the report, or `None` when the magnetic heading is unknown.
pub fn format_hdg(talker: Talker, report: &HeadingOutput) -> Option<String> {
    let heading = report.magnetic_heading()?;
    let variation = match finite(report.declination_deg) {
        Some(d) => {
            let text = tenths(d);
            // A declination that rounds to 0.0 is written "0.0,E", never "0.0,W".
            let hemisphere = if d < 0.0 && text != "0.0" { 'W' } else { 'E' };
            format!("{text},{hemisphere}")
        }
        None => ",".to_owned(),
    };
    Some(sentence(&format!(
        "{talker}HDG,{},,,{variation}",
        heading_field(heading)
    )))
}

/// `HDT` for the report, or `None` when the true heading is unknown (no declination or no heading).
///
/// With both HDG fields known, HDT is their sum as written (heading and variation each to 0.1°): a listener
/// that derives true heading from HDG (Signal K does) gets the same value as HDT's, not one 0.1° apart.
pub fn format_hdt(talker: Talker, report: &HeadingOutput) -> Option<String> {
    Some(sentence(&format!(
        "{talker}HDT,{},T",
        heading_field(written_true_heading(report)?)
    )))
}

/// The true heading as the sentences carry it: HDG's heading plus its variation, each as written, when both
/// are known; else the report's true heading.
fn written_true_heading(report: &HeadingOutput) -> Option<f64> {
    let true_heading = report.true_heading()?;
    let written = |deg: f64| (deg * 10.0).round() / 10.0;
    Some(
        match (report.magnetic_heading(), finite(report.declination_deg)) {
            (Some(m), Some(d)) => written(m.rem_euclid(360.0)) + d.signum() * written(d.abs()),
            _ => true_heading,
        },
    )
}

/// A signed angle with one decimal (`-4.3`, `12.0`; `-0.04` is `0.0`).
fn signed_tenths(deg: f64) -> String {
    let text = tenths(deg);
    if deg < 0.0 && text != "0.0" {
        format!("-{text}")
    } else {
        text
    }
}

/// `$PTNTHTM` (True North Technologies' attitude sentence, which gpsd's NMEA driver reads into its ATT
/// report): true heading, magnetometer status, pitch, its status, roll, its status, dip; the ninth field
/// (the horizontal field's relative magnitude, in the sensor's own units) is left empty. `None` unless the
/// true heading, pitch and roll are all known. Pitch is positive nose up and roll positive right side down,
/// as the report's.
///
/// The status letters are TNT's (gpsd's `processTNTHTM` copies them into ATT's `mag_st`, `pitch_st`,
/// `roll_st`): they carry the attitude's quality, as THS's mode does ([`ptnthtm_status`]):
///
/// | letter | TNT's meaning | compassd's |
/// |---|---|---|
/// | `N` | normal | good: the heading valid (1σ ≤ 5°) and, with the attitude estimator, at rest or aided by GNSS velocity (THS `A`); the plain tilt compensation without the estimator, its 1σ within 5° or not known |
/// | `M` | low warning | no GNSS: moving without GNSS velocity, the tilt carried by the estimator (THS `E`) |
/// | `L` | low alarm | degraded: the heading's 1σ above 5° (THS `V`), the estimator's or the plain heading's |
/// | `C` | calibration alarm | (heading status only, before the others) the calibration's health is degraded or recalibration is suggested, the module flags a field anomaly, or an installation never swung shows the vehicle's iron (`installation` `not_calibrated`) |
///
/// Who reads it (checked in their sources and, for Signal K, by running its parser): gpsd 3.22 (ATT heading,
/// pitch, roll, dip and the three status letters); Signal K's nmea0183-signalk 3.20.1 has no hook for it
/// and returns nothing (no path is set); OpenCPN dispatches NMEA 0183 by the sentence type after a
/// two-letter talker (`NTH` for `$PTNTHTM`), which none of its listeners takes, and its older parser files
/// every proprietary sentence under `P`, which it has no parser for: ignored.
pub fn format_ptnthtm(report: &HeadingOutput) -> Option<String> {
    let heading = written_true_heading(report)?;
    let pitch = finite(report.pitch_deg)?;
    let roll = finite(report.roll_deg)?;
    let alarm = matches!(
        report.health,
        super::CalibrationHealth::Degraded | super::CalibrationHealth::RecalibrationSuggested
    ) || report.device_status == "field_anomaly"
        || report.installation == Some(super::InstallationState::NotCalibrated);
    let quality = ptnthtm_status(report);
    let heading_status = if alarm { 'C' } else { quality };
    let dip = finite(report.dip_deg)
        .map(signed_tenths)
        .unwrap_or_default();
    Some(sentence(&format!(
        "PTNTHTM,{},{heading_status},{},{quality},{},{quality},{dip},",
        heading_field(heading),
        signed_tenths(pitch),
        signed_tenths(roll)
    )))
}

/// The TNT status letter of the report's attitude: `N` good, `M` not GNSS-aided (no GNSS, or a seaway's plain
/// tilt compensation), `L` degraded (see
/// [`format_ptnthtm`]); without the attitude estimator `N`, or `L` when the plain heading's 1σ is above 5°.
pub fn ptnthtm_status(report: &HeadingOutput) -> char {
    use compassd_model::attitude::AttitudeQuality as Q;
    let Some(a) = report.attitude else {
        // The plain heading's 1σ, by the estimator's rule (unknown: the calibration's word stands).
        return match report.plain_heading_sigma_deg {
            Some(s) if s.is_nan() || s > THS_VALID_SIGMA_DEG => 'L',
            _ => 'N',
        };
    };
    // A NaN 1σ is not valid either.
    if a.heading_sigma_deg.is_nan() || a.heading_sigma_deg > THS_VALID_SIGMA_DEG {
        return 'L';
    }
    match a.quality {
        // The seaway's marine model is GNSS-aided; its plain tilt compensation (no fix) is not.
        Q::Still | Q::GnssAided | Q::Initialising | Q::SeawayGnss => 'N',
        // The course disagrees with the heading: degraded (its 1σ covers the disagreement, so `L` above).
        Q::Unaided | Q::Carried | Q::Seaway | Q::GnssTimeMisfit => 'M',
        Q::CourseMismatch => 'L',
    }
}

/// `THS` (true heading and status) for a vehicle's report (the estimator's, or a plain heading's whose 1σ is
/// known: `output.attitude_estimator` off, or no estimate), or `None` without a true heading or off a vehicle
/// (the bench or hand-held module keeps HDG, HDT and PTNTHTM). The mode indicator: `A` (autonomous: at rest,
/// moving with GNSS velocity, or the plain tilt compensation), `E` (estimated: moving without GNSS, the tilt
/// carried) or `V` (not valid: the heading's 1σ, the estimator's or the plain heading's, is above 5°).
pub fn format_ths(talker: Talker, report: &HeadingOutput) -> Option<String> {
    // HDT's value, not the report's unrounded sum: the two sentences of one report never disagree.
    let Some(attitude) = report.attitude else {
        // A vehicle's plain heading by the estimator's rule: a 1σ above the limit (or not a number) is not
        // valid. `installation` is known exactly for a module in a vehicle.
        report.installation?;
        let sigma = report.plain_heading_sigma_deg?;
        let true_heading = written_true_heading(report)?;
        let mode = if sigma <= THS_VALID_SIGMA_DEG {
            'A'
        } else {
            'V'
        };
        return Some(sentence(&format!(
            "{talker}THS,{},{mode}",
            heading_field(true_heading)
        )));
    };
    let true_heading = written_true_heading(report)?;
    use compassd_model::attitude::AttitudeQuality as Q;
    // A NaN 1σ is not valid either.
    let valid = attitude.heading_sigma_deg <= THS_VALID_SIGMA_DEG;
    let mode = if !valid {
        'V'
    } else {
        match attitude.quality {
            // The seaway's plain tilt compensation is measured, not carried: its 1σ decides `V`.
            Q::Still | Q::GnssAided | Q::Initialising | Q::Seaway | Q::SeawayGnss => 'A',
            Q::Unaided | Q::Carried | Q::GnssTimeMisfit => 'E',
            Q::CourseMismatch => 'V',
        }
    };
    Some(sentence(&format!(
        "{talker}THS,{},{mode}",
        heading_field(true_heading)
    )))
}

/// Above this heading 1σ a THS says "not valid" (and the service says a change of quality at once).
pub const THS_VALID_SIGMA_DEG: f64 = 5.0;

/// Test support: an independent check of a sentence (also for other crates' tests, feature `test-support`).
#[cfg(any(test, feature = "test-support"))]
pub mod testing {
    use super::NMEA_MAX_SENTENCE_LEN;

    /// Independent NMEA check: `$`, body, `*`, two upper-case hex digits equal to the XOR of
    /// the body, `\r\n`, at most 82 characters; and the `nmea` crate accepts it.
    pub fn check_sentence(s: &str) {
        assert!(s.len() <= NMEA_MAX_SENTENCE_LEN, "too long: {s:?}");
        let line = s.strip_suffix("\r\n").expect("ends in CRLF");
        assert!(!line.contains(['\r', '\n']), "one line: {s:?}");
        let body_hh = line.strip_prefix('$').expect("starts with $");
        let (body, hh) = body_hh.rsplit_once('*').expect("has *");
        assert_eq!(hh.len(), 2, "{s:?}");
        assert!(
            hh.bytes()
                .all(|c| c.is_ascii_digit() || (b'A'..=b'F').contains(&c)),
            "{s:?}"
        );
        let mut x = 0u8;
        for b in body.bytes() {
            assert!(
                b.is_ascii() && !b.is_ascii_control() && b != b'$' && b != b'*',
                "{s:?}"
            );
            x ^= b;
        }
        assert_eq!(u8::from_str_radix(hh, 16).expect("hex"), x, "{s:?}");
        // The nmea crate parses HDT and checks the framing and checksum of HDG (which it does not decode).
        // It has no THS in its list of sentence types (and the proprietary PTNTHTM is none): for those the
        // checks above are the whole check.
        let known = body
            .get(2..5)
            .is_some_and(|t| ::nmea::SentenceType::try_from(t).is_ok());
        if known {
            match ::nmea::parse_str(line) {
                Ok(_) | Err(::nmea::Error::Unsupported(_)) => {}
                Err(e) => panic!("nmea crate rejects {s:?}: {e:?}"),
            }
        }
    }
}

/// Every sentence for one report (`HDG`, then `HDT` when known, then `THS` when the attitude estimator made
/// it), concatenated, without the optional PTNTHTM; empty when the heading is unknown.
#[cfg(any(test, feature = "test-support"))]
pub fn format_nmea(talker: Talker, report: &HeadingOutput) -> String {
    format_nmea_with(talker, report, false)
}

/// [`format_nmea`], then `$PTNTHTM` when `ptnthtm` (`output.nmea_ptnthtm`) and it is known.
pub fn format_nmea_with(talker: Talker, report: &HeadingOutput, ptnthtm: bool) -> String {
    let mut out = String::new();
    if let Some(hdg) = format_hdg(talker, report) {
        out.push_str(&hdg);
        if let Some(hdt) = format_hdt(talker, report) {
            out.push_str(&hdt);
        }
        if let Some(ths) = format_ths(talker, report) {
            out.push_str(&ths);
        }
        if let Some(htm) = ptnthtm.then(|| format_ptnthtm(report)).flatten() {
            out.push_str(&htm);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use std::time::SystemTime;

    use super::*;
    use crate::output::nmea::testing::check_sentence;
    use crate::output::HeadingSource;

    fn report(heading: Option<f64>, declination: Option<f64>) -> HeadingOutput {
        let mut r = HeadingOutput::new(12.5, SystemTime::UNIX_EPOCH, HeadingSource::Host);
        r.heading_deg = heading;
        r.declination_deg = declination;
        r
    }

    #[test]
    fn checksum_of_known_sentences() {
        // Reference sentences from gpsd's and the nmea crate's documentation.
        assert_eq!(nmea_checksum(b"HEHDT,341.8,T"), 0x21);
        assert_eq!(
            nmea_checksum(b"GPGGA,092750.000,5321.6802,N,00630.3372,W,1,8,1.03,61.7,M,55.2,M,,"),
            0x76
        );
    }

    #[test]
    fn hdg_and_hdt_with_declination() {
        let r = report(Some(123.44), Some(-3.25));
        let hdg = format_hdg(Talker::default(), &r).expect("hdg");
        assert_eq!(hdg, "$HCHDG,123.4,,,3.3,W*3F\r\n");
        let hdt = format_hdt(Talker::default(), &r).expect("hdt");
        // HDG says 123.4 and 3.3 W: HDT is their difference as written, 120.1 (not 120.19 rounded to 120.2,
        // which a listener adding HDG's fields would see 0.1° apart).
        assert_eq!(hdt, "$HCHDT,120.1,T*2B\r\n");
        check_sentence(&hdg);
        check_sentence(&hdt);
        assert_eq!(format_nmea(Talker::default(), &r), format!("{hdg}{hdt}"));

        let east = report(Some(0.0), Some(10.0));
        let hdg = format_hdg(Talker::default(), &east).expect("hdg");
        assert_eq!(hdg, "$HCHDG,0.0,,,10.0,E*18\r\n");
        check_sentence(&hdg);
    }

    #[test]
    fn hdg_without_declination_has_empty_variation_and_no_hdt() {
        let r = report(Some(7.0), None);
        let hdg = format_hdg(Talker::default(), &r).expect("hdg");
        assert_eq!(hdg, "$HCHDG,7.0,,,,*45\r\n");
        check_sentence(&hdg);
        assert_eq!(format_hdt(Talker::default(), &r), None);
        assert_eq!(format_nmea(Talker::default(), &r), hdg);
    }

    #[test]
    fn unknown_heading_sends_nothing() {
        for r in [
            report(None, Some(2.0)),
            report(None, None),
            report(Some(f64::NAN), Some(1.0)),
            report(Some(f64::INFINITY), None),
        ] {
            assert_eq!(format_hdg(Talker::default(), &r), None);
            assert_eq!(format_nmea(Talker::default(), &r), "");
        }
    }

    #[test]
    fn rounding_and_wrapping() {
        let r = report(Some(359.96), Some(-0.04));
        let hdg = format_hdg(Talker::default(), &r).expect("hdg");
        assert!(hdg.starts_with("$HCHDG,0.0,,,0.0,E*"), "{hdg}");
        check_sentence(&hdg);
        let r = report(Some(-10.0), Some(20.0));
        assert!(format_hdg(Talker::default(), &r)
            .expect("hdg")
            .starts_with("$HCHDG,350.0,"));
        let hdt = format_hdt(Talker::default(), &r).expect("hdt");
        assert!(hdt.starts_with("$HCHDT,10.0,T*"), "{hdt}");
        check_sentence(&hdt);
        // The worst case length is far below the limit.
        let r = report(Some(359.9), Some(-179.9));
        let hdg = format_hdg(Talker::default(), &r).expect("hdg");
        check_sentence(&hdg);
    }

    #[test]
    fn talker_is_configurable_and_validated() {
        let ii = Talker::new("II").expect("II");
        let r = report(Some(45.0), Some(1.5));
        let out = format_nmea(ii, &r);
        let lines: Vec<&str> = out.split_inclusive("\r\n").collect();
        assert_eq!(lines.len(), 2);
        assert!(lines[0].starts_with("$IIHDG,45.0,,,1.5,E*"));
        assert!(lines[1].starts_with("$IIHDT,46.5,T*"));
        for l in lines {
            check_sentence(l);
        }
        for bad in ["", "H", "hc", "HCX", "H*", "H,", "É1"] {
            assert!(Talker::new(bad).is_err(), "{bad:?}");
        }
        assert_eq!(Talker::default().as_str(), "HC");
    }

    #[test]
    fn nmea_crate_reads_our_hdt_value() {
        let r = report(Some(200.0), Some(-12.3));
        let hdt = format_hdt(Talker::default(), &r).expect("hdt");
        match nmea::parse_str(hdt.trim_end()) {
            Ok(nmea::ParseResult::HDT(d)) => {
                let h = d.heading.expect("heading");
                assert!((h - 187.7).abs() < 1e-3, "{h}");
            }
            other => panic!("{other:?}"),
        }
    }

    /// gpsd's processTNTHTM (drivers/driver_nmea0183.c, 3.22) reads fields 1-8 as heading, its status
    /// character, pitch, status, roll, status, dip and the horizontal magnitude.
    #[test]
    fn ptnthtm_carries_true_heading_pitch_roll_dip_and_status() {
        let mut r = report(Some(123.44), Some(-3.25));
        assert_eq!(format_ptnthtm(&r), None, "no pitch and roll: nothing");
        r.pitch_deg = Some(-4.26);
        r.roll_deg = Some(12.04);
        r.dip_deg = Some(67.3);
        let s = format_ptnthtm(&r).expect("ptnthtm");
        // The nmea crate does not take proprietary sentences: framing and checksum checked here.
        assert!(
            s.len() <= NMEA_MAX_SENTENCE_LEN && s.ends_with("\r\n"),
            "{s:?}"
        );
        let (body, hh) = s.trim_end().split_once('*').unwrap_or_default();
        assert_eq!(body, "$PTNTHTM,120.1,N,-4.3,N,12.0,N,67.3,");
        assert_eq!(hh, format!("{:02X}", nmea_checksum(&body.as_bytes()[1..])));
        r.health = crate::output::CalibrationHealth::Degraded;
        assert!(format_ptnthtm(&r).is_some_and(|s| s.starts_with("$PTNTHTM,120.1,C,")));
        // Only with a true heading (the field gpsd takes as heading is true heading).
        let mut m = report(Some(10.0), None);
        m.pitch_deg = Some(1.0);
        m.roll_deg = Some(1.0);
        assert_eq!(format_ptnthtm(&m), None);
        // After HDG and HDT, and only when asked for.
        assert_eq!(
            format_nmea_with(Talker::default(), &r, false)
                .lines()
                .count(),
            2
        );
        let all = format_nmea_with(Talker::default(), &r, true);
        assert_eq!(all.lines().count(), 3);
        assert!(all
            .lines()
            .nth(2)
            .is_some_and(|l| l.starts_with("$PTNTHTM,")));
    }

    fn estimated(
        heading: f64,
        declination: f64,
        quality: compassd_model::attitude::AttitudeQuality,
        sigma_deg: f64,
    ) -> HeadingOutput {
        let mut r = report(Some(heading), Some(declination));
        r.attitude = Some(crate::output::heading::AttitudeInfo {
            heading_sigma_deg: sigma_deg,
            pitch_sigma_deg: 0.2,
            roll_sigma_deg: 0.2,
            quality,
            dynamic: true,
            gnss_aided: quality == compassd_model::attitude::AttitudeQuality::GnssAided,
        });
        r
    }

    #[test]
    fn ths_says_the_estimators_mode() {
        use compassd_model::attitude::AttitudeQuality as Q;
        let t = Talker::default();
        // Checksums from an independent XOR (Python: functools.reduce(operator.xor, b"HCTHS,120.1,A")).
        assert_eq!(
            format_ths(t, &estimated(123.44, -3.25, Q::GnssAided, 0.8)).as_deref(),
            Some("$HCTHS,120.1,A*29\r\n")
        );
        assert_eq!(
            format_ths(t, &estimated(123.44, -3.25, Q::Carried, 2.0)).as_deref(),
            Some("$HCTHS,120.1,E*2D\r\n")
        );
        for (q, mode) in [
            (Q::Still, 'A'),
            (Q::Initialising, 'A'),
            (Q::GnssAided, 'A'),
            (Q::Unaided, 'E'),
            (Q::Carried, 'E'),
            (Q::Seaway, 'A'),
            (Q::SeawayGnss, 'A'),
        ] {
            let s = format_ths(t, &estimated(10.0, 2.0, q, 1.0)).unwrap_or_default();
            check_sentence(&s);
            assert!(s.starts_with(&format!("$HCTHS,12.0,{mode}*")), "{q:?}: {s}");
        }
        // A 1σ above 5°, or none that is a number: not valid.
        for sigma in [5.01, f64::NAN] {
            let s = format_ths(t, &estimated(10.0, 2.0, Q::GnssAided, sigma)).unwrap_or_default();
            assert!(s.starts_with("$HCTHS,12.0,V*"), "{sigma}: {s}");
        }
        // Not the estimator's report and no plain 1σ, or no declination: no THS.
        assert_eq!(format_ths(t, &report(Some(10.0), Some(2.0))), None);
        let mut no_declination = estimated(10.0, 2.0, Q::GnssAided, 1.0);
        no_declination.declination_deg = None;
        no_declination.true_heading_deg = None;
        assert_eq!(format_ths(t, &no_declination), None);
    }

    /// The TNT status letters say the attitude's quality as THS's mode does (N good, M no GNSS, L degraded),
    /// the heading's letter C first when the calibration is in doubt.
    #[test]
    fn ptnthtm_status_letters_carry_the_quality() {
        use compassd_model::attitude::AttitudeQuality as Q;
        let with = |q: Q, sigma: f64| {
            let mut r = estimated(123.44, -3.25, q, sigma);
            r.pitch_deg = Some(1.0);
            r.roll_deg = Some(-1.0);
            r
        };
        let letters = |r: &HeadingOutput| {
            let s = format_ptnthtm(r).unwrap_or_default();
            let f: Vec<&str> = s.split([',', '*']).collect();
            (f[2].to_owned(), f[4].to_owned(), f[6].to_owned())
        };
        let n = |c: &str| (c.to_owned(), c.to_owned(), c.to_owned());
        for (q, sigma, want) in [
            (Q::GnssAided, 0.8, "N"),
            (Q::Still, 0.8, "N"),
            (Q::Initialising, 1.0, "N"),
            (Q::Unaided, 2.0, "M"),
            (Q::Carried, 3.0, "M"),
            (Q::Seaway, 3.0, "M"),
            (Q::SeawayGnss, 1.0, "N"),
            (Q::GnssAided, 5.5, "L"),
            (Q::Carried, f64::NAN, "L"),
        ] {
            let r = with(q, sigma);
            assert_eq!(letters(&r), n(want), "{q:?} {sigma}");
            assert_eq!(ptnthtm_status(&r), want.chars().next().unwrap_or('?'));
        }
        // The calibration in doubt: the heading's letter C, the tilt's its quality.
        let mut r = with(Q::Carried, 3.0);
        r.health = crate::output::CalibrationHealth::RecalibrationSuggested;
        assert_eq!(letters(&r), ("C".into(), "M".into(), "M".into()));
        // An installation never swung whose field shows the vehicle's iron: C too; merely unswung is not.
        let mut r = with(Q::GnssAided, 0.8);
        r.installation = Some(crate::output::InstallationState::Unswung);
        assert_eq!(letters(&r), n("N"));
        r.installation = Some(crate::output::InstallationState::NotCalibrated);
        assert_eq!(letters(&r), ("C".into(), "N".into(), "N".into()));
        // Without the estimator: N (the plain tilt compensation).
        let mut plain = report(Some(10.0), Some(1.0));
        plain.pitch_deg = Some(0.5);
        plain.roll_deg = Some(0.5);
        assert_eq!(letters(&plain), n("N"));
        // Its 1σ by the estimator's rule: within 5° N, above (or not a number) L.
        for (sigma, want) in [(0.4, "N"), (5.0, "N"), (5.01, "L"), (f64::NAN, "L")] {
            plain.plain_heading_sigma_deg = Some(sigma);
            assert_eq!(letters(&plain), n(want), "{sigma}");
        }
    }

    /// A vehicle's plain heading (the estimator did not make it) whose 1σ is known says its validity in THS
    /// as the estimator's does: `A` within 5°, `V` above or not a number; none while its 1σ is not known, nor
    /// off a vehicle.
    #[test]
    fn ths_says_a_plain_headings_validity_by_its_sigma() {
        let t = Talker::default();
        let mut r = report(Some(10.0), Some(2.0));
        r.plain_heading_sigma_deg = Some(7.5);
        assert_eq!(format_ths(t, &r), None, "not in a vehicle");
        r.installation = Some(crate::output::InstallationState::Swung);
        r.plain_heading_sigma_deg = None;
        assert_eq!(format_ths(t, &r), None, "no 1σ");
        for (sigma, mode) in [(0.6, 'A'), (5.0, 'A'), (7.5, 'V'), (f64::NAN, 'V')] {
            r.plain_heading_sigma_deg = Some(sigma);
            let s = format_ths(t, &r).unwrap_or_default();
            check_sentence(&s);
            assert!(
                s.starts_with(&format!("$HCTHS,12.0,{mode}*")),
                "{sigma}: {s}"
            );
            // After HDT, with its value.
            let all = format_nmea(t, &r);
            let lines: Vec<&str> = all.split_inclusive("\r\n").collect();
            assert_eq!(lines.len(), 3, "{all}");
            assert!(
                lines[1].starts_with("$HCHDT,12.0,") && lines[2] == s,
                "{all}"
            );
        }
        r.declination_deg = None;
        assert_eq!(format_ths(t, &r), None, "no true heading");
    }

    #[test]
    fn ths_and_hdt_of_one_report_carry_the_same_heading() {
        use compassd_model::attitude::AttitudeQuality as Q;
        for i in 0..3600 {
            let h = f64::from(i) * 0.1 + 0.049;
            let d = f64::from(i % 361) * 0.137 - 24.6;
            let text = format_nmea(Talker::default(), &estimated(h, d, Q::GnssAided, 1.0));
            let lines: Vec<&str> = text.split_inclusive("\r\n").collect();
            assert_eq!(lines.len(), 3, "{text}");
            for l in &lines {
                check_sentence(l);
            }
            let field = |l: &str| l.split([',', '*']).nth(1).map(str::to_owned);
            assert!(lines[1].starts_with("$HCHDT,") && lines[2].starts_with("$HCTHS,"));
            assert_eq!(field(lines[1]), field(lines[2]), "{text}");
        }
    }

    #[test]
    fn every_sentence_over_a_sweep_is_valid() {
        for i in 0..3600 {
            let h = f64::from(i) * 0.1 + 0.049;
            let d = f64::from(i % 361) - 180.0;
            let r = report(Some(h), Some(d));
            for s in format_nmea(Talker::default(), &r).split_inclusive("\r\n") {
                check_sentence(s);
            }
            // HDT is HDG's heading plus its variation as written.
            let text = format_nmea(Talker::default(), &r);
            let f: Vec<&str> = text.split([',', '*']).collect();
            let (hdg, var, ew, hdt): (f64, f64, &str, f64) = (
                f[1].parse().unwrap_or(f64::NAN),
                f[4].parse().unwrap_or(f64::NAN),
                f[5],
                f[7].parse().unwrap_or(f64::NAN),
            );
            let sum = (hdg + if ew == "W" { -var } else { var }).rem_euclid(360.0);
            let diff = (sum - hdt).abs();
            assert!(diff < 0.01 || (diff - 360.0).abs() < 0.01, "{text}");
        }
    }
}
