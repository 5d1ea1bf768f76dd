//! gpsd's JSON reports, sans-IO: the position for the World Magnetic Model ([`parse_tpv`],
//! [`PositionTracker`]: when to recompute it), the velocity for the attitude estimator
//! ([`parse_tpv_velocity`]) and the host-UTC → device-clock mapping that puts a fix on the samples' clock
//! ([`ClockMap`]). The application's clients (`compassd::gpsd`, `compassd::gnss_velocity`) carry the bytes.
//!
//! gpsd's JSON protocol: after [`WATCH_REQUEST`] on its TCP port, it sends one JSON object per line; `TPV`
//! objects carry `mode` (2 = 2-D fix, 3 = 3-D fix), `lat`, `lon` and `altHAE` (or `alt`), `time` (the fix's
//! validity time, RFC 3339 UTC), `speed` (m/s), `track` (degrees true, absent when slow) and `climb` (m/s).
//! Only fixes with `mode ≥ 2` are used.

use std::time::{Duration, Instant, SystemTime};

use compassd_model::gnss::GnssFix;

/// gpsd's default address.
pub const DEFAULT_GPSD: &str = "127.0.0.1:2947";

/// The request that makes gpsd stream JSON reports.
pub const WATCH_REQUEST: &[u8] = b"?WATCH={\"enable\":true,\"json\":true}\n";

/// A position fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fix {
    /// Latitude, degrees north.
    pub latitude_deg: f64,
    /// Longitude, degrees east.
    pub longitude_deg: f64,
    /// Height above the ellipsoid (or above mean sea level when gpsd gives no other), metres; 0 for a 2-D fix.
    pub altitude_m: f64,
}

/// The fix in one line of gpsd's JSON, if the line is a `TPV` report with a 2-D or 3-D fix.
pub fn parse_tpv(line: &str) -> Option<Fix> {
    let v: serde_json::Value = serde_json::from_str(line).ok()?;
    if v.get("class")?.as_str()? != "TPV" || v.get("mode")?.as_i64()? < 2 {
        return None;
    }
    let latitude_deg = v.get("lat")?.as_f64()?;
    let longitude_deg = v.get("lon")?.as_f64()?;
    if !((-90.0..=90.0).contains(&latitude_deg) && (-180.0..=180.0).contains(&longitude_deg)) {
        return None;
    }
    let altitude_m = v
        .get("altHAE")
        .or_else(|| v.get("alt"))
        .and_then(serde_json::Value::as_f64)
        .filter(|a| a.is_finite())
        .unwrap_or(0.0);
    Some(Fix {
        latitude_deg,
        longitude_deg,
        altitude_m,
    })
}

/// Great-circle distance, km (haversine on a 6371 km sphere: plenty for "has the vehicle moved").
pub fn distance_km(a: &Fix, b: &Fix) -> f64 {
    let (la1, la2) = (a.latitude_deg.to_radians(), b.latitude_deg.to_radians());
    let dla = la2 - la1;
    let dlo = (b.longitude_deg - a.longitude_deg).to_radians();
    let h = (dla / 2.0).sin().powi(2) + la1.cos() * la2.cos() * (dlo / 2.0).sin().powi(2);
    2.0 * 6371.0 * h.sqrt().min(1.0).asin()
}

/// What is known of the position, for the status.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PositionState {
    /// No fix yet.
    None,
    /// A fix within the staleness limit.
    Fresh(Fix),
    /// The last fix is older than the limit: kept, and said so.
    Stale {
        /// The last fix.
        fix: Fix,
        /// Its age, seconds.
        age_s: f64,
    },
}

/// Keeps the last fix and says when the magnetic model must be recomputed: at the first fix, and whenever the
/// vehicle has moved more than `recompute_km` from where the model was last computed (the declination changes
/// by about 0.1° per 10 km at mid latitudes).
#[derive(Debug, Clone)]
pub struct PositionTracker {
    recompute_km: f64,
    stale_after: Duration,
    last: Option<(Fix, Instant)>,
    modelled_at: Option<Fix>,
}

impl PositionTracker {
    /// A tracker that recomputes after `recompute_km` and calls a fix stale after `stale_after`.
    pub fn new(recompute_km: f64, stale_after: Duration) -> Self {
        Self {
            recompute_km,
            stale_after,
            last: None,
            modelled_at: None,
        }
    }

    /// Takes a fix; `Some(fix)` when the model should be computed for it.
    pub fn update(&mut self, fix: Fix, now: Instant) -> Option<Fix> {
        self.last = Some((fix, now));
        let moved = self
            .modelled_at
            .is_none_or(|at| distance_km(&at, &fix) > self.recompute_km);
        moved.then(|| {
            self.modelled_at = Some(fix);
            fix
        })
    }

    /// The position as known at `now`.
    pub fn state(&self, now: Instant) -> PositionState {
        match self.last {
            None => PositionState::None,
            Some((fix, at)) => {
                let age = now.saturating_duration_since(at);
                if age > self.stale_after {
                    PositionState::Stale {
                        fix,
                        age_s: age.as_secs_f64(),
                    }
                } else {
                    PositionState::Fresh(fix)
                }
            }
        }
    }
}

/// The local field at the vehicle's position, from gpsd: the World Magnetic Model at each fix that moved far
/// enough (see [`PositionTracker`]), today's date.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldHere {
    /// Where it was computed.
    pub fix: Fix,
    /// Declination, degrees east.
    pub declination_deg: f64,
    /// Intensity, µT.
    pub field_ut: f64,
    /// Dip, degrees.
    pub dip_deg: f64,
    /// The position is no longer current: gpsd has sent no fix for longer than the staleness limit (or only
    /// the configured start position is known). The last one is kept; this says so.
    pub position_lost: bool,
}

/// What the configuration gives while gpsd has sent no position: `location.declination_deg` and
/// `location.field_ut` (the service uses them until the first fix).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ConfiguredPlace {
    /// `location.declination_deg`, degrees east.
    pub declination_deg: Option<f64>,
    /// `location.field_ut`, µT.
    pub field_ut: Option<f64>,
}

/// The status line's note on the position, when the position comes from gpsd: `None` while it is current.
/// Before the first fix it says what is served meanwhile: the configured declination and field where
/// `[location]` has them (a true heading is served with a configured declination), else that they are not known.
pub fn position_note(here: Option<&FieldHere>, configured: ConfiguredPlace) -> Option<String> {
    match here {
        None => Some(match (configured.declination_deg, configured.field_ut) {
            (Some(d), Some(f)) => format!(
                "no position from gpsd yet: the configured declination ({d:+.1}°) and field ({f:.1} µT) are \
                 used until its first fix"
            ),
            (Some(d), None) => format!(
                "no position from gpsd yet: true heading uses the configured declination ({d:+.1}°); the \
                 expected field is not known"
            ),
            (None, Some(f)) => format!(
                "no position from gpsd yet: true heading is not known; the expected field is the configured \
                 {f:.1} µT"
            ),
            (None, None) => {
                "no position from gpsd yet: true heading and the expected field are not known".into()
            }
        }),
        Some(h) if h.position_lost => Some(format!(
            "no current fix from gpsd: using the last known position ({:.4}° N, {:.4}° E)",
            h.fix.latitude_deg, h.fix.longitude_deg
        )),
        Some(_) => None,
    }
}

#[cfg(test)]
mod position_note_tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// Before gpsd's first fix the note says what is used meanwhile: a configured declination gives a true
    /// heading (qa6: the note said "true heading … not known" while HDT was served with 1.5°).
    #[test]
    fn the_note_before_the_first_fix_names_what_the_configuration_gives() {
        let both = ConfiguredPlace {
            declination_deg: Some(1.5),
            field_ut: Some(48.5),
        };
        let note = position_note(None, both).unwrap();
        assert!(note.contains("+1.5°") && note.contains("48.5 µT"), "{note}");
        assert!(!note.contains("not known"), "{note}");
        let decl = ConfiguredPlace {
            field_ut: None,
            ..both
        };
        let note = position_note(None, decl).unwrap();
        assert!(
            note.contains("true heading uses the configured declination (+1.5°)"),
            "{note}"
        );
        assert!(note.contains("expected field is not known"), "{note}");
        let none = position_note(None, ConfiguredPlace::default()).unwrap();
        assert!(
            none.contains("true heading and the expected field are not known"),
            "{none}"
        );
    }
}

/// A velocity fix at its validity time on the host's (UTC) clock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelocityFix {
    /// Validity time, UTC.
    pub time: SystemTime,
    /// Speed over ground, m/s.
    pub speed_mps: f64,
    /// Course over ground, degrees true, when gpsd gives one.
    pub track_deg: Option<f64>,
    /// Vertical speed, m/s up, when gpsd gives one.
    pub climb_mps: Option<f64>,
}

/// The velocity in one line of gpsd's JSON, if it is a `TPV` with `mode ≥ 2`, a `time` and a `speed`.
pub fn parse_tpv_velocity(line: &str) -> Option<VelocityFix> {
    let v: serde_json::Value = serde_json::from_str(line).ok()?;
    if v.get("class")?.as_str()? != "TPV" || v.get("mode")?.as_i64()? < 2 {
        return None;
    }
    let time = time::OffsetDateTime::parse(
        v.get("time")?.as_str()?,
        &time::format_description::well_known::Rfc3339,
    )
    .ok()?;
    let time = SystemTime::from(time);
    let number = |k: &str| {
        v.get(k)
            .and_then(serde_json::Value::as_f64)
            .filter(|x| x.is_finite())
    };
    Some(VelocityFix {
        time,
        speed_mps: number("speed")?,
        track_deg: number("track"),
        climb_mps: number("climb"),
    })
}

/// Seconds since the Unix epoch (negative before it).
fn unix_s(t: SystemTime) -> f64 {
    match t.duration_since(SystemTime::UNIX_EPOCH) {
        Ok(d) => d.as_secs_f64(),
        Err(e) => -e.duration().as_secs_f64(),
    }
}

/// How fast the map's offset drifts down between least-delayed samples, s/s: 100 ppm, what two quartz clocks
/// drift apart by at most. At 1 ms/s (before) the map fell 8 ms between two least-delayed samples and jumped
/// back: a sawtooth on every fix time, of its own phase in each process (the service's and `record`'s fixes
/// 2-3 ms apart RMS on the same drive).
const DRIFT_S_PER_S: f64 = 1e-4;
/// A clock step is taken when no sample over this long came within [`STEP_S`] of the map, s.
const STEP_WINDOW_S: f64 = 2.0;
/// See [`STEP_WINDOW_S`], s.
const STEP_S: f64 = 0.01;

/// The offset from the host's UTC clock to the module's sample clock, from the samples as they arrive: the
/// largest `t_device − t_host` seen recently (the sample that came with the least delay), drifting down by
/// [`DRIFT_S_PER_S`]; a step of either clock (an NTP step, a reboot of the module) is followed within
/// [`STEP_WINDOW_S`] (the best offset seen over that window, when none came within [`STEP_S`] of the map).
#[derive(Debug, Clone, Copy, Default)]
pub struct ClockMap {
    offset_s: Option<f64>,
    last_host_s: f64,
    /// Host time the current window began and the largest offset seen in it.
    window: Option<(f64, f64)>,
}

impl ClockMap {
    /// One sample at device time `device_s`, received at host time `host`.
    pub fn sample(&mut self, device_s: f64, host: SystemTime) {
        let h = unix_s(host);
        let seen = device_s - h;
        let mut offset = match self.offset_s {
            None => seen,
            Some(o) => {
                let drifted = o - DRIFT_S_PER_S * (h - self.last_host_s).max(0.0);
                drifted.max(seen)
            }
        };
        self.window = match self.window {
            Some((start, best)) if (start..start + STEP_WINDOW_S).contains(&h) => {
                Some((start, best.max(seen)))
            }
            Some((_, best)) => {
                if offset - best > STEP_S {
                    offset = best.max(seen);
                }
                Some((h, seen))
            }
            None => Some((h, seen)),
        };
        self.offset_s = Some(offset);
        self.last_host_s = h;
    }

    /// A fix on the device's clock, once a sample has been seen.
    pub fn to_device(&self, fix: &VelocityFix) -> Option<GnssFix> {
        let offset = self.offset_s?;
        Some(GnssFix {
            t_s: unix_s(fix.time) + offset,
            speed_mps: fix.speed_mps,
            track_deg: fix.track_deg,
            climb_mps: fix.climb_mps,
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use std::time::Duration;

    fn fix_at(t: SystemTime) -> VelocityFix {
        VelocityFix {
            time: t,
            speed_mps: 1.0,
            track_deg: None,
            climb_mps: None,
        }
    }

    /// Samples at 50 Hz whose delay walks 1-9 ms, the least-delayed one every 8 s (a link that sends in
    /// ticks): the map stays within 1 ms of the least delay, where 1 ms/s of drift made an 8 ms sawtooth.
    #[test]
    fn the_map_holds_the_least_delay_between_rare_fast_samples() {
        let t0 = SystemTime::UNIX_EPOCH + Duration::from_secs(1_800_000_000);
        let mut map = ClockMap::default();
        let mut worst: f64 = 0.0;
        for k in 0..3000u32 {
            let device_s = 10.0 + f64::from(k) * 0.02;
            let delay_ms = 1.0 + f64::from(k % 400) * 0.02;
            let host = t0 + Duration::from_secs_f64(f64::from(k) * 0.02 + delay_ms * 1e-3);
            map.sample(device_s, host);
            // A fix stamped at the host time of device time 10 s + 1 ms after k samples.
            let g = map
                .to_device(&fix_at(t0 + Duration::from_millis(1)))
                .unwrap();
            if k > 400 {
                worst = worst.max((g.t_s - 10.0).abs());
            }
        }
        assert!(worst < 1e-3, "{} ms", worst * 1e3);
    }

    /// The host's clock stepped 1 s forward (an NTP step): the map follows within the window.
    #[test]
    fn a_clock_step_is_followed() {
        let t0 = SystemTime::UNIX_EPOCH + Duration::from_secs(1_800_000_000);
        let mut map = ClockMap::default();
        for k in 0..500u32 {
            let step = if k >= 200 { 1.0 } else { 0.0 };
            let host = t0 + Duration::from_secs_f64(f64::from(k) * 0.02 + 0.002 + step);
            map.sample(f64::from(k) * 0.02, host);
        }
        // 500 samples: device 9.98 s at host t0 + 10.982 s.
        let g = map
            .to_device(&fix_at(t0 + Duration::from_secs_f64(10.982)))
            .unwrap();
        assert!((g.t_s - 9.98).abs() < 1e-3, "{}", g.t_s);
    }
}
