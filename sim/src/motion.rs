//! An endless measurement source on the device clock, built from the truth model's finite streams.
//!
//! [`SampleStream`] ends after its last station and runs at one fixed rate. The device must stream forever
//! and may be told to change rate, so this wrapper chains streams: when one runs out, the next is a fresh
//! stream of the same script with a seed derived from the previous one, preceded by a short hold at the
//! last pose so the module never jumps; on a rate change the remaining stations continue at the new rate.
//! Device time is kept here, in integer microseconds, so it is strictly monotonic across every restart.

use compassd_truth::{MotionScript, SampleStream, Station, TruthModule, TruthSample};

use crate::scenario::Scenario;
use crate::seed::next_seed;
use crate::travel::TravelSource;

/// How long the module is held at the last pose of a finished script before the next run starts, s.
const CONTINUATION_HOLD_S: f64 = 0.5;

/// Measurements of the truth module on the device clock.
#[derive(Debug)]
pub(crate) struct MotionSource {
    module: TruthModule,
    scenario: Scenario,
    seed: u64,
    rate_hz: u16,
    stream: SampleStream,
    /// Device time of the current stream's `t = 0`, µs.
    base_us: u64,
    /// Samples taken from the current stream.
    index: u64,
    /// Script index (0-based station of the scenario's motion) of every station of the current stream.
    pose_map: Vec<usize>,
    /// Segment cursor over the current stream, replicating [`SampleStream`]'s own: station, start of the
    /// segment (s), moving towards the next station.
    cursor: (usize, f64, bool),
    /// A travelling vehicle (the scenario's `[travel]`): samples come from it instead of the stations.
    travel: Option<TravelSource>,
}

impl MotionSource {
    pub(crate) fn new(scenario: &Scenario, seed: u64, rate_hz: u16) -> Self {
        let module = scenario.truth_module();
        let stream = SampleStream::new(
            module.clone(),
            &scenario.motion,
            scenario.motion_settings(rate_hz),
            seed,
        );
        Self {
            module,
            scenario: scenario.clone(),
            seed,
            rate_hz,
            pose_map: (0..stream.stations().len()).collect(),
            stream,
            base_us: 0,
            index: 0,
            cursor: (0, 0.0, false),
            travel: TravelSource::new(scenario, seed),
        }
    }

    /// The simulated module.
    pub(crate) fn module(&self) -> &TruthModule {
        &self.module
    }

    /// Device time of the next measurement, µs.
    pub(crate) fn next_time_us(&self) -> u64 {
        self.base_us + self.index * 1_000_000 / u64::from(self.rate_hz.max(1))
    }

    /// The next measurement and its device time.
    pub(crate) fn next(&mut self) -> (u64, TruthSample) {
        let (t_us, s, _) = self.next_with_pose();
        (t_us, s)
    }

    /// The next measurement, its device time, and the script index of the station the module is held
    /// still at (`None` while moving).
    pub(crate) fn next_with_pose(&mut self) -> (u64, TruthSample, Option<usize>) {
        if let Some(travel) = self.travel.as_mut() {
            // A function of device time: no stations to follow, no pose to be held at.
            let t_us = self.base_us + self.index * 1_000_000 / u64::from(self.rate_hz.max(1));
            self.index += 1;
            return (t_us, travel.sample_at(t_us as f64 / 1e6).sample, None);
        }
        loop {
            let t_us = self.next_time_us();
            if let Some(s) = self.stream.next_sample() {
                let pose = self.pose_at(self.index as f64 / f64::from(self.rate_hz.max(1)));
                self.index += 1;
                return (t_us, s, pose);
            }
            // Script finished: hold the last pose, then run the script again with a fresh seed.
            let hold = self
                .stream
                .stations()
                .last()
                .copied()
                .unwrap_or_else(|| Station::new(0.0, 0.0, 0.0, 0.0));
            self.seed = next_seed(self.seed);
            let fresh = SampleStream::new(
                self.module.clone(),
                &self.scenario.motion,
                self.scenario
                    .motion_settings_from(self.rate_hz, t_us as f64 / 1e6),
                self.seed,
            );
            let mut stations = vec![Station {
                still_s: CONTINUATION_HOLD_S,
                ..hold
            }];
            stations.extend_from_slice(fresh.stations());
            let mut map = vec![self.pose_map.last().copied().unwrap_or(0)];
            map.extend(0..fresh.stations().len());
            self.restart(stations, map, t_us);
        }
    }

    /// The station held still at stream time `t_s` (same segment arithmetic as [`SampleStream`]).
    fn pose_at(&mut self, t_s: f64) -> Option<usize> {
        let move_s = self.scenario.motion_settings.move_s;
        let stations = self.stream.stations();
        let (seg, start, moving) = &mut self.cursor;
        loop {
            let station = stations.get(*seg)?;
            let length = if *moving { move_s } else { station.still_s };
            if t_s < *start + length {
                break;
            }
            *start += length;
            if *moving {
                *moving = false;
                *seg += 1;
            } else if *seg + 1 < stations.len() {
                *moving = true;
            } else {
                return None;
            }
        }
        if *moving {
            None
        } else {
            self.pose_map.get(*seg).copied()
        }
    }

    /// Changes the measurement rate. The stations not yet visited continue at the new rate from the next
    /// measurement time: a still interval keeps its remaining time; a move in progress restarts from the
    /// station it left (a small jump back, which the truth file records).
    pub(crate) fn set_rate(&mut self, rate_hz: u16) {
        if rate_hz == self.rate_hz || rate_hz == 0 {
            return;
        }
        self.restart_at(rate_hz, self.next_time_us());
    }

    /// Restarts the sampling grid at `t_us` (after the last measurement, at most the next one's time) at
    /// `rate_hz`, as a device does when it boots: the first measurement is at `t_us`. Nothing changes when
    /// the grid already has a measurement at `t_us` at that rate.
    pub(crate) fn restart_at(&mut self, rate_hz: u16, t_us: u64) {
        let t_next = self.next_time_us();
        if rate_hz == 0 || (rate_hz == self.rate_hz && t_next == t_us) {
            return;
        }
        let t_us = t_us.min(t_next);
        if self.travel.is_some() {
            self.rate_hz = rate_hz;
            self.base_us = t_us;
            self.index = 0;
            return;
        }
        let elapsed_s = t_us.saturating_sub(self.base_us) as f64 / 1e6;
        let (first, stations) = remaining_stations(
            self.stream.stations(),
            self.scenario.motion_settings.move_s,
            elapsed_s,
        );
        let map = self
            .pose_map
            .get(first..first + stations.len())
            .map(<[usize]>::to_vec)
            .unwrap_or_else(|| vec![self.pose_map.last().copied().unwrap_or(0); stations.len()]);
        self.rate_hz = rate_hz;
        self.seed = next_seed(self.seed);
        self.restart(stations, map, t_us);
    }

    fn restart(&mut self, stations: Vec<Station>, pose_map: Vec<usize>, base_us: u64) {
        self.pose_map = pose_map;
        self.cursor = (0, 0.0, false);
        self.stream = SampleStream::new(
            self.module.clone(),
            &MotionScript::Stations { stations },
            self.scenario
                .motion_settings_from(self.rate_hz, base_us as f64 / 1e6),
            self.seed,
        );
        self.base_us = base_us;
        self.index = 0;
    }
}

/// The stations from time `t_s` of a stream on, and the index of the first of them in `stations`: see
/// [`MotionSource::set_rate`].
fn remaining_stations(stations: &[Station], move_s: f64, t_s: f64) -> (usize, Vec<Station>) {
    let mut start = 0.0;
    for (k, s) in stations.iter().enumerate() {
        let rest = stations.get(k + 1..).unwrap_or_default();
        if t_s < start + s.still_s {
            let mut out = vec![Station {
                still_s: start + s.still_s - t_s,
                ..*s
            }];
            out.extend_from_slice(rest);
            return (k, out);
        }
        start += s.still_s;
        if !rest.is_empty() {
            if t_s < start + move_s {
                let mut out = vec![Station { still_s: 0.0, ..*s }];
                out.extend_from_slice(rest);
                return (k, out);
            }
            start += move_s;
        }
    }
    // Past the end: hold the last pose; the next run of the script follows.
    let last = stations
        .last()
        .map(|s| {
            vec![Station {
                still_s: CONTINUATION_HOLD_S,
                ..*s
            }]
        })
        .unwrap_or_default();
    (stations.len().saturating_sub(1), last)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn never_stops_and_time_is_monotonic() {
        let scenario = Scenario {
            motion: MotionScript::Stations {
                stations: vec![
                    Station::new(10.0, 0.0, 0.0, 0.2),
                    Station::new(90.0, 0.0, 0.0, 0.2),
                ],
            },
            ..Scenario::default()
        };
        let mut src = MotionSource::new(&scenario, 3, 100);
        let mut last = None;
        let mut saw_second_run = false;
        for i in 0..2000 {
            if i == 700 {
                src.set_rate(50);
            }
            let (t, s) = src.next();
            if let Some(prev) = last {
                assert!(t > prev, "time went from {prev} to {t}");
            }
            last = Some(t);
            // The script lasts 0.2 + 1.5 + 0.2 s = 190 samples: the heading 10° recurs after the end.
            if t > 3_000_000 && s.still && (s.heading_deg - 10.0).abs() < 1e-6 {
                saw_second_run = true;
            }
        }
        assert!(saw_second_run);
    }

    #[test]
    fn the_temperature_script_runs_on_device_time_across_restarts() -> Result<(), String> {
        let scenario = Scenario::from_toml_str(
            "[motion]\nkind = \"stations\"\n[[motion.stations]]\nyaw_pitch_roll_deg = [0.0, 0.0, 0.0]\n\
             still_s = 0.5\ndisturbance_ut = [0.0, 0.0, 0.0]\n\
             [motion_settings.temperature]\nkind = \"heater\"\nstart_c = -20.0\nend_c = 60.0\n\
             rate_c_per_s = 2.0\n",
        )
        .map_err(|e| e.to_string())?;
        let mut src = MotionSource::new(&scenario, 3, 100);
        let mut last = (0, f64::NAN);
        for i in 0..1000 {
            if i == 333 {
                src.set_rate(50);
            }
            let (t_us, s) = src.next();
            let want = (-20.0 + 2.0 * t_us as f64 / 1e6).min(60.0);
            assert!(
                (s.raw.temperature_c - want).abs() < 1e-9,
                "at {t_us} µs: {} °C, want {want}",
                s.raw.temperature_c
            );
            last = (t_us, s.raw.temperature_c);
        }
        // Several runs of the script (0.5 s each plus holds) and a rate change went by.
        assert!(last.0 > 10_000_000 && last.1 > 0.0, "{last:?}");
        Ok(())
    }

    #[test]
    fn remaining_keeps_the_rest_of_a_still_interval() {
        let st = [
            Station::new(0.0, 0.0, 0.0, 2.0),
            Station::new(90.0, 0.0, 0.0, 2.0),
        ];
        let (k, r) = remaining_stations(&st, 1.0, 0.5);
        assert_eq!((k, r.len()), (0, 2));
        assert!((r[0].still_s - 1.5).abs() < 1e-12);
        let (k, r) = remaining_stations(&st, 1.0, 2.5);
        assert_eq!((k, r.len(), r[0].still_s), (0, 2, 0.0));
        let (k, r) = remaining_stations(&st, 1.0, 3.5);
        assert_eq!((k, r.len()), (1, 1));
        assert!((r[0].still_s - 1.5).abs() < 1e-12);
    }
}
