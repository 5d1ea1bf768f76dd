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
/// A step down of the offset (the host's clock stepped forward, or the module's went back) is taken once the
/// samples have shown it steadily over this long, s ([`ClockMap`]).
const STEP_WINDOW_S: f64 = 2.0;
/// A sample this far below the map counts toward a step down, s; one nearer (or above) is the map's own.
const STEP_S: f64 = 0.01;
/// The samples toward a step are taken in slices of this much host time, each slice's least delay (its
/// greatest offset) standing for it, s: one sample's own delay (a scheduling hiccup) says nothing.
const SLICE_S: f64 = 0.5;
/// The slices' least delays agree within this when the samples arrive steadily, s. A starved reader's delay
/// grows by more over [`STEP_WINDOW_S`] (a delay growing slower than this over the window is followed, a
/// part of it at a time).
const STEADY_S: f64 = 0.05;

/// The samples so far toward a step down of the map ([`ClockMap::sample`]).
#[derive(Debug, Clone, Copy)]
struct StepCandidate {
    /// Host time of its first sample, s.
    start_s: f64,
    /// Host time the current slice began, s, and its greatest offset.
    slice: (f64, f64),
    /// The least and greatest of the completed slices' greatest offsets, s.
    range: Option<(f64, f64)>,
}

impl StepCandidate {
    fn new(h: f64, seen: f64) -> Self {
        Self {
            start_s: h,
            slice: (h, seen),
            range: None,
        }
    }
}

/// The offset from the host's UTC clock to the module's sample clock, from the samples as they arrive: the
/// largest `t_device − t_host` seen recently (the sample that came with the least delay), drifting down by
/// [`DRIFT_S_PER_S`].
///
/// A step of either clock must be followed, and a reader that is starved (a loaded host) must not be taken
/// for one; from the samples alone they differ thus. An offset above the map can only be a step (no delay
/// makes a sample early): it is taken at once. Below the map, a step shifts the offset once and the samples go
/// on arriving as regularly as before, so the least delay of each [`SLICE_S`] of arrivals stays put; a starved
/// reader's delay grows while it is starved (the slices' least delays fall) and its backlog then comes in a
/// burst (they rise back, to the map). So a step down is taken when for [`STEP_WINDOW_S`] no sample came within
/// [`STEP_S`] of the map and the slices' least delays agreed within [`STEADY_S`]: with regular arrivals within
/// `STEP_WINDOW_S` + `SLICE_S` (2.5 s) of the step. A delay that grows and then holds for that long still looks
/// like a step, and is taken for one until the backlog clears.
#[derive(Debug, Clone, Copy, Default)]
pub struct ClockMap {
    offset_s: Option<f64>,
    last_host_s: f64,
    step: Option<StepCandidate>,
}

impl ClockMap {
    /// One sample at device time `device_s`, received at host time `host`.
    pub fn sample(&mut self, device_s: f64, host: SystemTime) {
        let h = unix_s(host);
        let seen = device_s - h;
        let offset = match self.offset_s {
            None => seen,
            Some(o) => {
                let drifted = o - DRIFT_S_PER_S * (h - self.last_host_s).max(0.0);
                if seen >= drifted - STEP_S {
                    self.step = None;
                    drifted.max(seen)
                } else {
                    self.toward_step(h, seen).unwrap_or(drifted)
                }
            }
        };
        self.offset_s = Some(offset);
        self.last_host_s = h;
    }

    /// A sample below the map: the new offset once the samples show a step steadily.
    fn toward_step(&mut self, h: f64, seen: f64) -> Option<f64> {
        let Some(mut c) = self.step else {
            self.step = Some(StepCandidate::new(h, seen));
            return None;
        };
        let (slice_start, slice_best) = c.slice;
        if h - slice_start < SLICE_S {
            c.slice.1 = slice_best.max(seen);
            self.step = Some(c);
            return None;
        }
        // The slice is complete: its least delay joins the others.
        let (lo, hi) = c.range.map_or((slice_best, slice_best), |(lo, hi)| {
            (lo.min(slice_best), hi.max(slice_best))
        });
        if hi - lo > STEADY_S {
            // Not steady: the slices so far were a delay growing or a backlog clearing; what follows may yet
            // be a step.
            self.step = Some(StepCandidate::new(h, seen));
            return None;
        }
        if h - c.start_s >= STEP_WINDOW_S {
            self.step = None;
            return Some(hi.max(seen));
        }
        c.range = Some((lo, hi));
        c.slice = (h, seen);
        self.step = Some(c);
        None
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

    /// A simulated clock: samples at 100 Hz from device time 100 s, their arrival on the host 1-5 ms after
    /// (a walk), then read by a reader that is ready again `cost(h)` s of host time after each read. Each
    /// read's host time, the device time, and the offset the map must hold (`device − host` at the least delay,
    /// 1 ms), with the host clock stepped by `host_step(arrival)` and the device's by `device_time(k)`.
    struct SimClock {
        t0: SystemTime,
        host_s: f64,
        k: u32,
    }

    impl SimClock {
        fn new() -> Self {
            Self {
                t0: SystemTime::UNIX_EPOCH + Duration::from_secs(1_800_000_000),
                host_s: 0.0,
                k: 0,
            }
        }

        /// The next sample: (device time, arrival's true time since t0, the host time it is read at).
        fn next(&mut self, cost_s: impl Fn(f64) -> f64) -> (f64, f64, f64) {
            let k = self.k;
            self.k += 1;
            let true_s = f64::from(k) * 0.01;
            let arrival = true_s + 1e-3 + f64::from(k * 7 % 5) * 1e-3;
            self.host_s = arrival.max(self.host_s + cost_s(self.host_s));
            (100.0 + true_s, true_s, self.host_s)
        }

        fn at(&self, s: f64) -> SystemTime {
            if s >= 0.0 {
                self.t0 + Duration::from_secs_f64(s)
            } else {
                self.t0 - Duration::from_secs_f64(-s)
            }
        }
    }

    /// The map's device time for the host time `host_s`, against the truth `want_s`, s.
    fn map_error_s(map: &ClockMap, c: &SimClock, host_s: f64, want_s: f64) -> f64 {
        map.to_device(&fix_at(c.at(host_s))).unwrap().t_s - want_s
    }

    /// A reader starved for 3-5 s on a loaded host: it gets a fifth of the time it needs (its delay grows by
    /// 0.8 s/s), or none at all, then reads the backlog in a burst (0.1 ms a sample where they came 10 ms apart).
    /// Neither is a clock step: the map holds the least delay throughout (it took the window's best, seconds
    /// late, for a step and put the fixes up to 4 s early).
    #[test]
    fn a_starved_reader_and_its_backlog_are_no_clock_step() {
        for starved_s in [3.0, 4.0, 5.0] {
            for throttled in [true, false] {
                let (from, to) = (20.0, 20.0 + starved_s);
                let cost = |h: f64| {
                    if !(from..to).contains(&h) {
                        1e-4
                    } else if throttled {
                        0.05
                    } else {
                        to - h
                    }
                };
                let mut c = SimClock::new();
                let mut map = ClockMap::default();
                let (mut worst, mut most_behind): (f64, f64) = (0.0, 0.0);
                while c.k < 6000 {
                    let (device_s, true_s, host_s) = c.next(cost);
                    map.sample(device_s, c.at(host_s));
                    most_behind = most_behind.max(host_s - true_s);
                    if c.k > 100 {
                        // A fix stamped now is at the device time of now (the least delay is 1 ms).
                        let e = map_error_s(&map, &c, host_s, 100.0 + host_s - 1e-3);
                        worst = worst.max(e.abs());
                    }
                }
                assert!(
                    most_behind > 0.5 * starved_s,
                    "the reader fell {most_behind} s behind"
                );
                assert!(
                    worst < 2e-3,
                    "starved {starved_s} s (throttled {throttled}): {} ms",
                    worst * 1e3
                );
            }
        }
    }

    /// The host's clock stepped (an NTP step) by ±1 s and ±30 s at 20 s, the samples arriving as before: the map
    /// follows a step back at once and a step forward within 2.5 s (`STEP_WINDOW_S` + `SLICE_S`), and holds
    /// the least delay before and after.
    #[test]
    fn an_ntp_step_is_followed_within_the_bound() {
        for step_s in [1.0, -1.0, 30.0, -30.0] {
            let mut c = SimClock::new();
            let mut map = ClockMap::default();
            let mut wrong_until: Option<f64> = None;
            while c.k < 6000 {
                let (device_s, true_s, host_s) = c.next(|_| 1e-4);
                let stepped = if true_s >= 20.0 { step_s } else { 0.0 };
                map.sample(device_s, c.at(host_s + stepped));
                let e = map_error_s(&map, &c, host_s + stepped, 100.0 + host_s - 1e-3);
                if c.k > 100 && e.abs() > 2e-3 {
                    wrong_until = Some(true_s);
                }
            }
            let late = wrong_until.map_or(0.0, |t| t - 20.0 + 0.01);
            assert!(
                (0.0..=2.5).contains(&late),
                "step {step_s} s: wrong until {wrong_until:?}"
            );
            if step_s < 0.0 {
                assert!(late <= 0.011, "step {step_s} s: {late} s late");
            }
        }
    }

    /// The module rebooted at 20 s (off for 0.2 s): its clock starts again at 0, an offset 120 s lower, with the
    /// samples arriving as before. The map follows it within 2.5 s.
    #[test]
    fn a_module_reboot_is_followed() {
        let mut c = SimClock::new();
        let mut map = ClockMap::default();
        let mut wrong_until: Option<f64> = None;
        while c.k < 6000 {
            let (device_s, true_s, host_s) = c.next(|_| 1e-4);
            if (20.0..20.2).contains(&true_s) {
                continue;
            }
            let rebooted = |t: f64| if t >= 20.0 { t - 20.2 } else { 100.0 + t };
            map.sample(rebooted(device_s - 100.0), c.at(host_s));
            let e = map_error_s(&map, &c, host_s, rebooted(host_s - 1e-3));
            if c.k > 100 && e.abs() > 2e-3 {
                wrong_until = Some(true_s);
            }
        }
        let late = wrong_until.map_or(0.0, |t| t - 20.2);
        assert!((0.0..=2.5).contains(&late), "wrong until {wrong_until:?}");
    }
}
