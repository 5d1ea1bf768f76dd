//! Pose detection on a sample stream: finds static intervals, averages each into one pose with its noise, and
//! keeps only poses that add information. Bounded memory: a sliding window, a half-window of pending samples
//! and the accepted poses; never the whole log.
//!
//! Stillness is judged against the sensor's own noise: the noise floor of each triad is the smallest windowed
//! spread seen so far (or a configured value), and a window is still when both triads' spread is within a
//! factor of it. Because the floor is only known once the module has been still, an interval is judged again
//! when it closes, against the floor as it is then, and rejected if it was motion after all; a slow drift
//! through the interval (a hand creeping, a slow turn) is caught by the spread of the whole interval.

use std::collections::VecDeque;

use nalgebra::Vector3;

/// One sample as the detector sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// Time, seconds.
    pub t_s: f64,
    /// Accelerometer reading, counts (or any unit, consistently).
    pub accel: Vector3<f64>,
    /// Offset-free magnetometer reading (set/reset half-difference), counts.
    pub mag: Vector3<f64>,
    /// Bridge offset (set/reset half-sum), counts, when the source has set/reset pairs.
    pub bridge_offset: Option<Vector3<f64>>,
    /// Temperature, °C, when known.
    pub temperature_c: Option<f64>,
}

/// One static interval averaged into a pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// First sample time, seconds.
    pub t_start_s: f64,
    /// Last sample time, seconds.
    pub t_end_s: f64,
    /// Samples averaged.
    pub samples: usize,
    /// Mean accelerometer reading.
    pub accel: Vector3<f64>,
    /// 1σ of that mean per axis.
    pub accel_sigma: Vector3<f64>,
    /// Mean magnetometer reading.
    pub mag: Vector3<f64>,
    /// 1σ of that mean per axis.
    pub mag_sigma: Vector3<f64>,
    /// Mean bridge offset, when known.
    pub bridge_offset: Option<Vector3<f64>>,
    /// Mean temperature, when known.
    pub temperature_c: Option<f64>,
}

/// Tuning of the detector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectorSettings {
    /// Sliding window for the stillness test, seconds.
    pub window_s: f64,
    /// Minimum still time kept after trimming, seconds.
    pub min_still_s: f64,
    /// A window is still when its spread is at most this many times the noise floor.
    pub stillness_factor: f64,
    /// Known accelerometer noise per sample (1σ, reading units); learned from the data when `None`.
    pub accel_noise: Option<f64>,
    /// Known magnetometer noise per sample (1σ, reading units); learned from the data when `None`.
    pub mag_noise: Option<f64>,
    /// A pose is new when its gravity or field direction is at least this far from every accepted pose, degrees.
    pub min_separation_deg: f64,
    /// … or when its temperature is at least this far from that of every accepted pose in the same direction,
    /// °C: it then carries information on the temperature coefficients.
    pub min_temperature_separation_c: f64,
}

impl Default for DetectorSettings {
    fn default() -> Self {
        Self {
            window_s: 0.5,
            min_still_s: 1.0,
            stillness_factor: 2.5,
            accel_noise: None,
            mag_noise: None,
            min_separation_deg: 8.0,
            min_temperature_separation_c: 5.0,
        }
    }
}

/// What became of a static interval.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PoseEvent {
    /// A new pose, kept.
    Accepted(Pose),
    /// Still, but too close to an accepted pose to add information.
    Duplicate {
        /// The pose.
        pose: Pose,
        /// Index of the accepted pose it repeats.
        of: usize,
    },
    /// Judged again on closing: it was motion, or a slow drift, not a static pose.
    Moving {
        /// The interval's spread over the noise floor (accelerometer, magnetometer).
        spread_ratio: (f64, f64),
    },
    /// Still for less than the minimum time.
    TooShort {
        /// Still time, seconds.
        still_s: f64,
    },
}

/// Counters of what the detector saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DetectorStats {
    /// Samples pushed.
    pub samples: u64,
    /// Samples rejected as not finite.
    pub bad_samples: u64,
    /// Static intervals accepted as poses.
    pub accepted: u64,
    /// Static intervals that repeated an accepted pose.
    pub duplicates: u64,
    /// Intervals found to be motion when closed.
    pub moving: u64,
    /// Intervals too short.
    pub too_short: u64,
}

/// Running mean and variance of three channels (Welford).
#[derive(Debug, Clone, Copy, Default)]
struct Welford3 {
    n: usize,
    mean: Vector3<f64>,
    m2: Vector3<f64>,
}

impl Welford3 {
    fn push(&mut self, x: &Vector3<f64>) {
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d.component_mul(&(x - self.mean));
    }

    fn std(&self) -> Vector3<f64> {
        if self.n < 2 {
            return Vector3::zeros();
        }
        (self.m2 / (self.n - 1) as f64).map(|v| v.max(0.0).sqrt())
    }
}

/// RMS over axes of a per-axis spread.
fn rms(v: &Vector3<f64>) -> f64 {
    (v.norm_squared() / 3.0).sqrt()
}

#[derive(Debug, Clone, Default)]
struct Interval {
    t_start_s: f64,
    t_end_s: f64,
    accel: Welford3,
    mag: Welford3,
    offset: Welford3,
    has_offset: bool,
    temperature_sum: f64,
    temperature_n: usize,
}

impl Interval {
    fn push(&mut self, s: &Sample) {
        if self.accel.n == 0 {
            self.t_start_s = s.t_s;
        }
        self.t_end_s = s.t_s;
        self.accel.push(&s.accel);
        self.mag.push(&s.mag);
        if let Some(o) = s.bridge_offset {
            self.offset.push(&o);
            self.has_offset = true;
        }
        if let Some(t) = s.temperature_c {
            self.temperature_sum += t;
            self.temperature_n += 1;
        }
    }

    fn pose(&self) -> Pose {
        let n = (self.accel.n as f64).sqrt();
        Pose {
            t_start_s: self.t_start_s,
            t_end_s: self.t_end_s,
            samples: self.accel.n,
            accel: self.accel.mean,
            accel_sigma: self.accel.std() / n,
            mag: self.mag.mean,
            mag_sigma: self.mag.std() / n,
            bridge_offset: self.has_offset.then_some(self.offset.mean),
            temperature_c: (self.temperature_n > 0)
                .then(|| self.temperature_sum / self.temperature_n as f64),
        }
    }
}

/// The streaming pose detector.
#[derive(Debug, Clone)]
pub struct PoseDetector {
    settings: DetectorSettings,
    window: VecDeque<Sample>,
    /// Samples of the current interval not yet trusted (the last half-window, which may hold motion onset).
    pending: VecDeque<Sample>,
    interval: Option<Interval>,
    /// Learned noise floors (windowed spread), accelerometer and magnetometer.
    floor: (f64, f64),
    /// Reading centres used for direction comparisons (a provisional bias estimate), if known.
    centers: (Vector3<f64>, Vector3<f64>),
    accepted: Vec<Pose>,
    stats: DetectorStats,
    sample_period_s: Option<f64>,
    last_t_s: Option<f64>,
}

impl PoseDetector {
    /// A detector with the given settings.
    pub fn new(settings: DetectorSettings) -> Self {
        Self {
            settings,
            window: VecDeque::new(),
            pending: VecDeque::new(),
            interval: None,
            floor: (f64::INFINITY, f64::INFINITY),
            centers: (Vector3::zeros(), Vector3::zeros()),
            accepted: Vec::new(),
            stats: DetectorStats::default(),
            sample_period_s: None,
            last_t_s: None,
        }
    }

    /// The poses accepted so far.
    pub fn poses(&self) -> &[Pose] {
        &self.accepted
    }

    /// Counters.
    pub fn stats(&self) -> DetectorStats {
        self.stats
    }

    /// The learned noise floors (windowed spread per sample, RMS over axes): accelerometer, magnetometer.
    pub fn noise_floor(&self) -> (f64, f64) {
        self.floor
    }

    /// Sets the reading centres (provisional biases) used to compare directions; raw readings are used until
    /// then, which is fine for the accelerometer and rough for a magnetometer with much hard iron.
    pub fn set_centers(&mut self, accel: Vector3<f64>, mag: Vector3<f64>) {
        self.centers = (accel, mag);
    }

    /// Feeds one sample; returns what became of a static interval that ended with it.
    pub fn push(&mut self, s: Sample) -> Option<PoseEvent> {
        self.stats.samples += 1;
        let finite = s.t_s.is_finite() && s.accel.iter().chain(s.mag.iter()).all(|v| v.is_finite());
        if !finite || self.last_t_s.is_some_and(|t| s.t_s <= t) {
            // A bad or out-of-order sample breaks stillness: never average across it.
            self.stats.bad_samples += 1;
            return self.break_interval();
        }
        if let Some(last) = self.last_t_s {
            let dt = s.t_s - last;
            self.sample_period_s = Some(self.sample_period_s.map_or(dt, |p| 0.95 * p + 0.05 * dt));
            // A gap of several sample periods (dropped data) also breaks the interval.
            if self.sample_period_s.is_some_and(|p| dt > 5.0 * p.max(1e-6)) {
                self.last_t_s = Some(s.t_s);
                let ev = self.break_interval();
                self.window.push_back(s);
                return ev;
            }
        }
        self.last_t_s = Some(s.t_s);
        self.window.push_back(s);
        while self
            .window
            .front()
            .is_some_and(|f| s.t_s - f.t_s > self.settings.window_s)
        {
            self.window.pop_front();
        }
        let period = self.sample_period_s.unwrap_or(self.settings.window_s);
        let full = self.window.len() >= 5
            && (self.window.len() as f64) * period >= 0.8 * self.settings.window_s;
        if !full {
            return None;
        }
        let (sa, sm) = self.window_spread();
        self.learn_floor(sa, sm, &s);
        let k = self.settings.stillness_factor;
        let still = sa <= k * self.floor.0 && sm <= k * self.floor.1;
        if still {
            let half = self.window.len() / 2;
            match &mut self.interval {
                None => {
                    // The older half of the first still window may hold the end of the motion: skip it.
                    self.interval = Some(Interval::default());
                    self.pending = self.window.iter().skip(half).copied().collect();
                }
                Some(iv) => {
                    self.pending.push_back(s);
                    while self.pending.len() > half.max(1) {
                        if let Some(old) = self.pending.pop_front() {
                            iv.push(&old);
                        }
                    }
                }
            }
            None
        } else {
            self.break_interval()
        }
    }

    /// Closes the current interval at the end of the stream.
    pub fn finish(&mut self) -> Option<PoseEvent> {
        // At the end of a log nothing follows, so the pending half-window is still time.
        if let Some(iv) = &mut self.interval {
            for s in self.pending.drain(..) {
                iv.push(&s);
            }
        }
        self.close_interval()
    }

    fn break_interval(&mut self) -> Option<PoseEvent> {
        self.pending.clear();
        self.close_interval()
    }

    fn close_interval(&mut self) -> Option<PoseEvent> {
        let iv = self.interval.take()?;
        self.pending.clear();
        let still_s = iv.t_end_s - iv.t_start_s;
        if iv.accel.n < 2 || still_s < self.settings.min_still_s {
            self.stats.too_short += 1;
            return Some(PoseEvent::TooShort {
                still_s: still_s.max(0.0),
            });
        }
        // Judge again against today's floor, by the spread of the whole interval: motion mistaken for
        // stillness before the floor was known, and slow drift, both show there.
        let k = self.settings.stillness_factor;
        let ra = rms(&iv.accel.std()) / self.floor.0;
        let rm = rms(&iv.mag.std()) / self.floor.1;
        if !(ra <= k && rm <= k) {
            self.stats.moving += 1;
            return Some(PoseEvent::Moving {
                spread_ratio: (ra, rm),
            });
        }
        let pose = iv.pose();
        if let Some(of) = self.repeats(&pose) {
            self.stats.duplicates += 1;
            return Some(PoseEvent::Duplicate { pose, of });
        }
        self.stats.accepted += 1;
        self.accepted.push(pose);
        Some(PoseEvent::Accepted(pose))
    }

    fn window_spread(&self) -> (f64, f64) {
        let mut a = Welford3::default();
        let mut m = Welford3::default();
        for s in &self.window {
            a.push(&s.accel);
            m.push(&s.mag);
        }
        (rms(&a.std()), rms(&m.std()))
    }

    fn learn_floor(&mut self, sa: f64, sm: f64, s: &Sample) {
        // Quantisation keeps a real sensor's spread above ~0.3 LSB; a relative floor stands in for unknown LSBs.
        let min_a = (1e-5 * s.accel.norm()).max(1e-12);
        let min_m = (1e-5 * s.mag.norm()).max(1e-12);
        let fa = self
            .settings
            .accel_noise
            .unwrap_or_else(|| self.floor.0.min(sa));
        let fm = self
            .settings
            .mag_noise
            .unwrap_or_else(|| self.floor.1.min(sm));
        self.floor = (fa.max(min_a), fm.max(min_m));
    }

    /// Index of an accepted pose whose gravity and field directions are both within the separation of `p`.
    fn repeats(&self, p: &Pose) -> Option<usize> {
        let cos_min = self.settings.min_separation_deg.to_radians().cos();
        let (ca, cm) = self.centers;
        let dir = |v: Vector3<f64>| v.try_normalize(1e-300).unwrap_or_else(Vector3::zeros);
        let (a, m) = (dir(p.accel - ca), dir(p.mag - cm));
        let min_dt = self.settings.min_temperature_separation_c;
        let same_temperature = |q: &Pose| match (p.temperature_c, q.temperature_c) {
            (Some(a), Some(b)) => !((a - b).abs() >= min_dt),
            _ => true,
        };
        self.accepted.iter().position(|q| {
            dir(q.accel - ca).dot(&a) > cos_min
                && dir(q.mag - cm).dot(&m) > cos_min
                && same_temperature(q)
        })
    }

    /// Takes a pose found elsewhere (another detector, a recording's poses) as if its interval had just closed
    /// here: accepted unless it repeats an accepted pose.
    pub fn accept(&mut self, pose: Pose) -> PoseEvent {
        if let Some(of) = self.repeats(&pose) {
            self.stats.duplicates += 1;
            return PoseEvent::Duplicate { pose, of };
        }
        self.stats.accepted += 1;
        self.accepted.push(pose);
        PoseEvent::Accepted(pose)
    }

    /// Which way of placing the module is still missing, judged from the gravity directions of the accepted
    /// poses in sensor axes; `None` once each of the six faces has been down at least once.
    pub fn missing_orientation(&self) -> Option<Orientation> {
        let downs = self.down_directions();
        Orientation::ALL
            .into_iter()
            .find(|o| !Self::covers(&downs, *o))
    }

    /// How many of the six faces have been down (within 45°) in some accepted pose.
    pub fn covered_orientations(&self) -> usize {
        let downs = self.down_directions();
        Orientation::ALL
            .into_iter()
            .filter(|o| Self::covers(&downs, *o))
            .count()
    }

    fn down_directions(&self) -> Vec<Vector3<f64>> {
        let (ca, _) = self.centers;
        self.accepted
            .iter()
            .filter_map(|p| (-(p.accel - ca)).try_normalize(1e-300))
            .collect()
    }

    fn covers(downs: &[Vector3<f64>], o: Orientation) -> bool {
        downs
            .iter()
            .any(|d| d.dot(&o.down_axis()) > 45.0_f64.to_radians().cos())
    }
}

/// The six ways of placing a box-shaped module on a table, named by what a person does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Orientation {
    /// Level, top up (+z down).
    Level,
    /// Upside down (−z down).
    UpsideDown,
    /// Rolled onto its right side (+y down).
    RightSideDown,
    /// Rolled onto its left side (−y down).
    LeftSideDown,
    /// Nose pointing down (+x down).
    NoseDown,
    /// Nose pointing up (−x down).
    NoseUp,
}

impl Orientation {
    /// All six, in the order a person is asked for them.
    pub const ALL: [Self; 6] = [
        Self::Level,
        Self::RightSideDown,
        Self::LeftSideDown,
        Self::NoseDown,
        Self::NoseUp,
        Self::UpsideDown,
    ];

    /// The body axis that points down in this orientation.
    pub fn down_axis(self) -> Vector3<f64> {
        match self {
            Self::Level => Vector3::z(),
            Self::UpsideDown => -Vector3::z(),
            Self::RightSideDown => Vector3::y(),
            Self::LeftSideDown => -Vector3::y(),
            Self::NoseDown => Vector3::x(),
            Self::NoseUp => -Vector3::x(),
        }
    }

    /// What to tell the person holding the module.
    pub fn instruction(self) -> &'static str {
        match self {
            Self::Level => "hold the module level, top up, and turn it to a few headings",
            Self::UpsideDown => "turn the module upside down and hold it still",
            Self::RightSideDown => "roll the module onto its right side and hold it still",
            Self::LeftSideDown => "roll the module onto its left side and hold it still",
            Self::NoseDown => "point the module's nose (x axis) straight down and hold it still",
            Self::NoseUp => "point the module's nose (x axis) straight up and hold it still",
        }
    }

    /// The orientation whose down axis is nearest to a direction in sensor axes.
    pub fn nearest(down: &Vector3<f64>) -> Self {
        let mut best = Self::Level;
        let mut best_dot = f64::NEG_INFINITY;
        for o in Self::ALL {
            let d = o.down_axis().dot(down);
            if d > best_dot {
                best_dot = d;
                best = o;
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::truth::{MotionScript, MotionSettings, SampleStream, Station, TruthModule};

    fn detect(
        stream: SampleStream,
    ) -> (PoseDetector, Vec<PoseEvent>, Vec<crate::truth::TruthSample>) {
        let mut d = PoseDetector::new(DetectorSettings::default());
        let mut events = Vec::new();
        let mut truth = Vec::new();
        for s in stream {
            let raw = s.raw;
            truth.push(s);
            if let Some(e) = d.push(Sample {
                t_s: raw.t_s,
                accel: raw.accel,
                mag: raw.mag.field_reading(),
                bridge_offset: Some(raw.mag.bridge_offset()),
                temperature_c: Some(raw.temperature_c),
            }) {
                events.push(e);
            }
        }
        events.extend(d.finish());
        (d, events, truth)
    }

    #[test]
    fn finds_every_static_pose_and_nothing_else() {
        let stream = SampleStream::new(
            TruthModule::random(3),
            &MotionScript::HandHeld { poses: 20 },
            MotionSettings::default(),
            11,
        );
        let (d, _, truth) = detect(stream);
        assert_eq!(d.poses().len(), 20, "{:?}", d.stats());
        // Every pose lies wholly inside a truly still interval.
        for p in d.poses() {
            let inside = truth
                .iter()
                .filter(|s| s.raw.t_s >= p.t_start_s && s.raw.t_s <= p.t_end_s)
                .all(|s| s.still);
            assert!(
                inside,
                "pose {:.2}-{:.2} s overlaps motion",
                p.t_start_s, p.t_end_s
            );
            assert!(p.samples >= 100);
        }
    }

    #[test]
    fn motion_with_linear_acceleration_never_becomes_a_pose() {
        // Stations too short to be poses: everything else is motion with linear acceleration.
        let stations: Vec<Station> = (0..30)
            .map(|i| Station::new(f64::from(i) * 23.0, 10.0, -5.0, 0.3))
            .collect();
        let settings = MotionSettings {
            move_s: 2.0,
            move_accel_mps2: 0.3,
            ..MotionSettings::default()
        };
        let mut script_stations = vec![Station::new(0.0, 0.0, 0.0, 3.0)];
        script_stations.extend(stations);
        let stream = SampleStream::new(
            TruthModule::random(4),
            &MotionScript::Stations {
                stations: script_stations,
            },
            settings,
            12,
        );
        let (d, _, _) = detect(stream);
        // Only the initial 3 s station is a pose.
        assert_eq!(d.poses().len(), 1, "{:?}", d.stats());
    }

    #[test]
    fn a_slow_creep_is_not_a_pose() {
        // A slow turn of 2°/s never looks still over a whole interval.
        let stations = vec![
            Station::new(0.0, 0.0, 0.0, 2.0),
            Station::new(16.0, 0.0, 0.0, 0.1),
        ];
        let settings = MotionSettings {
            move_s: 8.0,
            move_accel_mps2: 0.0,
            ..MotionSettings::default()
        };
        let (d, events, truth) = detect(SampleStream::new(
            TruthModule::random(5),
            &MotionScript::Stations { stations },
            settings,
            1,
        ));
        // The creep may swallow the still start (a lost pose is fine); a pose over the creep is not.
        assert!(d.poses().len() <= 1, "{events:?}");
        for p in d.poses() {
            assert!(truth
                .iter()
                .filter(|s| s.raw.t_s >= p.t_start_s && s.raw.t_s <= p.t_end_s)
                .all(|s| s.still));
        }
    }

    #[test]
    fn repeated_orientations_are_duplicates() {
        let stations: Vec<Station> = (0..6)
            .map(|i| Station::new(f64::from(i % 2) * 90.0, 0.0, 0.0, 2.0))
            .collect();
        let (d, _ev, _) = detect(SampleStream::new(
            TruthModule::random(6),
            &MotionScript::Stations { stations },
            MotionSettings::default(),
            2,
        ));
        assert_eq!(d.poses().len(), 2);
        assert_eq!(d.stats().duplicates, 4, "{:?} {:?}", d.stats(), _ev);
    }

    #[test]
    fn names_the_missing_orientation() {
        let (d, _, _) = detect(SampleStream::new(
            TruthModule::ideal(),
            &MotionScript::CarCircles { stops: 6 },
            MotionSettings::default(),
            3,
        ));
        assert_eq!(d.missing_orientation(), Some(Orientation::RightSideDown));
        let (d, _, _) = detect(SampleStream::new(
            TruthModule::ideal(),
            &MotionScript::Cube24,
            MotionSettings::default(),
            3,
        ));
        assert_eq!(d.missing_orientation(), None);
    }

    #[test]
    fn nan_samples_break_an_interval_and_are_counted() {
        let mut d = PoseDetector::new(DetectorSettings::default());
        let s = |t: f64, x: f64| Sample {
            t_s: t,
            accel: Vector3::new(x, 0.0, -1000.0),
            mag: Vector3::new(300.0, 0.0, 500.0),
            bridge_offset: None,
            temperature_c: None,
        };
        for i in 0..150 {
            let x = if i == 100 {
                f64::NAN
            } else {
                (f64::from(i) * 0.7).sin()
            };
            d.push(s(f64::from(i) * 0.01, x));
        }
        assert_eq!(d.stats().bad_samples, 1);
    }
}
