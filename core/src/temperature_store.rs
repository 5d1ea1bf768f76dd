//! The static poses the service keeps, over days and restarts, for re-estimating the temperature coefficients
//! of the calibration in force (issue 14 §3).
//!
//! Only poses that fit the calibration in force are kept (a disturbed or changed module is the health monitor's
//! business), spread over temperature: per [`BIN_C`] °C of temperature at most [`PER_BIN`] poses, the oldest
//! giving way, so that a summer of 25 °C stops does not push out the one cold morning. The store belongs to one
//! calibration: it is discarded when another calibration comes into force (its poses were judged against the
//! old one), and kept when only the temperature model was re-estimated (the module's 24 parameters, and so the
//! calibration id, are unchanged).
//!
//! It lives in the state directory as `temperature_poses-<id>.csv` (first line `# calibration <id>`), written
//! atomically every [`SAVE_EVERY`] poses, after a write and when the monitor ends (the module disconnects, the
//! service stops), so that a vehicle PC that is switched off every day still accumulates its temperatures;
//! up to `SAVE_EVERY − 1` poses are lost at a power cut. Files of calibrations no longer in force stay (a few
//! tens of kB each) until removed by hand.

use std::path::{Path, PathBuf};

use compassd_model::pose::Pose;
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::calsetup::write_atomic;

/// File name in the state directory for the calibration `id`: one file per calibration, so that another
/// calibration in force for a while (a bench test, a swapped module) does not end the poses of this one.
pub fn file_name(id: &str) -> String {
    let safe: String = id.chars().filter(char::is_ascii_alphanumeric).collect();
    format!("temperature_poses-{safe}.csv")
}

/// The temperature bin of a pose (`None` temperatures share one bin that is never filled: they are not kept).
pub fn bin_of(pose: &Pose) -> i64 {
    pose.temperature_c
        .filter(|t| t.is_finite())
        .map_or(i64::MIN, |t| (t / BIN_C).floor() as i64)
}

/// Width of a temperature bin, °C.
pub const BIN_C: f64 = 2.0;

/// Poses kept per bin.
pub const PER_BIN: usize = 24;

/// Poses added between two saves.
pub const SAVE_EVERY: usize = 25;

/// One pose as a CSV row.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
struct Row {
    t_start_s: f64,
    t_end_s: f64,
    samples: usize,
    accel_x: f64,
    accel_y: f64,
    accel_z: f64,
    accel_sigma_x: f64,
    accel_sigma_y: f64,
    accel_sigma_z: f64,
    mag_x: f64,
    mag_y: f64,
    mag_z: f64,
    mag_sigma_x: f64,
    mag_sigma_y: f64,
    mag_sigma_z: f64,
    temperature_c: f64,
}

impl Row {
    fn of(p: &Pose, temperature_c: f64) -> Self {
        Self {
            t_start_s: p.t_start_s,
            t_end_s: p.t_end_s,
            samples: p.samples,
            accel_x: p.accel.x,
            accel_y: p.accel.y,
            accel_z: p.accel.z,
            accel_sigma_x: p.accel_sigma.x,
            accel_sigma_y: p.accel_sigma.y,
            accel_sigma_z: p.accel_sigma.z,
            mag_x: p.mag.x,
            mag_y: p.mag.y,
            mag_z: p.mag.z,
            mag_sigma_x: p.mag_sigma.x,
            mag_sigma_y: p.mag_sigma.y,
            mag_sigma_z: p.mag_sigma.z,
            temperature_c,
        }
    }

    fn pose(&self) -> Option<Pose> {
        let p = Pose {
            t_start_s: self.t_start_s,
            t_end_s: self.t_end_s,
            samples: self.samples,
            accel: Vector3::new(self.accel_x, self.accel_y, self.accel_z),
            accel_sigma: Vector3::new(self.accel_sigma_x, self.accel_sigma_y, self.accel_sigma_z),
            mag: Vector3::new(self.mag_x, self.mag_y, self.mag_z),
            mag_sigma: Vector3::new(self.mag_sigma_x, self.mag_sigma_y, self.mag_sigma_z),
            bridge_offset: None,
            temperature_c: Some(self.temperature_c),
        };
        let finite = [p.accel, p.accel_sigma, p.mag, p.mag_sigma]
            .iter()
            .flat_map(|v| v.iter())
            .chain([&self.temperature_c])
            .all(|v| v.is_finite());
        finite.then_some(p)
    }
}

/// The poses of one calibration, spread over temperature.
#[derive(Debug)]
pub struct TemperatureStore {
    /// The calibration the poses fit.
    pub calibration_id: String,
    poses: Vec<Pose>,
    /// Poses added since the last re-estimation was tried.
    pub since_attempt: usize,
    unsaved: usize,
    path: Option<PathBuf>,
}

impl TemperatureStore {
    /// An empty store for `calibration_id`, saved under `state_dir` when given.
    pub fn new(calibration_id: &str, state_dir: Option<&Path>) -> Self {
        Self {
            calibration_id: calibration_id.to_owned(),
            poses: Vec::new(),
            since_attempt: 0,
            unsaved: 0,
            path: state_dir.map(|d| d.join(file_name(calibration_id))),
        }
    }

    /// The store of `state_dir` when it belongs to `calibration_id`; otherwise (none, another calibration's,
    /// unreadable: said in the log) an empty one.
    pub fn load(state_dir: &Path, calibration_id: &str) -> Self {
        let mut store = Self::new(calibration_id, Some(state_dir));
        let path = state_dir.join(file_name(calibration_id));
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return store,
            Err(e) => {
                tracing::warn!(target: "compassd::temperature_store", path = %path.display(), error = %e, "cannot read the poses kept for the temperature model; starting afresh");
                return store;
            }
        };
        let (first, body) = text.split_once('\n').unwrap_or((&text, ""));
        let owner = first.strip_prefix("# calibration ").map(str::trim);
        if owner != Some(calibration_id) {
            tracing::info!(target: "compassd::temperature_store", path = %path.display(),
                kept_for = owner.unwrap_or("unknown"),
                in_force = calibration_id,
                "the poses kept for the temperature model belong to another calibration: starting afresh"
            );
            return store;
        }
        let mut bad = 0usize;
        for row in csv::Reader::from_reader(body.as_bytes()).deserialize::<Row>() {
            match row.ok().and_then(|r| r.pose()) {
                Some(p) => store.insert(p),
                None => bad += 1,
            }
        }
        if bad > 0 {
            tracing::warn!(target: "compassd::temperature_store", path = %path.display(), bad_rows = bad, "rows of the kept poses could not be read and were dropped");
        }
        store.unsaved = 0;
        // A service that is switched off before 20 new poses each time still gets to try.
        store.since_attempt = store.len();
        tracing::info!(target: "compassd::temperature_store", poses = store.len(),
            range_c = ?store.range_c(),
            "poses kept for the temperature model loaded"
        );
        store
    }

    fn insert(&mut self, pose: Pose) {
        if pose.temperature_c.is_none_or(|t| !t.is_finite()) {
            return;
        }
        let bin = bin_of(&pose);
        let in_bin: Vec<usize> = (0..self.poses.len())
            .filter(|&i| bin_of(&self.poses[i]) == bin)
            .collect();
        if in_bin.len() >= PER_BIN {
            self.poses.remove(in_bin[0]);
        }
        self.poses.push(pose);
    }

    /// Keeps `pose` (one with a temperature); saves every [`SAVE_EVERY`] poses.
    pub fn add(&mut self, pose: Pose) {
        if pose.temperature_c.is_none_or(|t| !t.is_finite()) {
            return;
        }
        self.insert(pose);
        self.since_attempt += 1;
        self.unsaved += 1;
        if self.unsaved >= SAVE_EVERY {
            self.save();
        }
    }

    /// Writes the store to the state directory (atomically) when something is unsaved; failures are logged.
    pub fn save(&mut self) {
        let Some(path) = &self.path else {
            return;
        };
        if self.unsaved == 0 {
            return;
        }
        let mut w = csv::Writer::from_writer(Vec::new());
        let mut ok = true;
        for p in &self.poses {
            if let Some(t) = p.temperature_c {
                ok &= w.serialize(Row::of(p, t)).is_ok();
            }
        }
        let body = w.into_inner().unwrap_or_default();
        let mut text = format!("# calibration {}\n", self.calibration_id).into_bytes();
        text.extend(body);
        match (ok, write_atomic(path, &text)) {
            (true, Ok(())) => self.unsaved = 0,
            (_, Err(e)) => {
                tracing::warn!(target: "compassd::temperature_store", path = %path.display(), error = %e, "cannot save the poses kept for the temperature model")
            }
            (false, Ok(())) => {}
        }
    }

    /// Starts an empty store for another calibration, `calibration_id` (its own file; this one's stays).
    pub fn reset_for(&mut self, calibration_id: &str) {
        if self.unsaved > 0 {
            self.save();
        }
        calibration_id.clone_into(&mut self.calibration_id);
        self.path = self
            .path
            .as_ref()
            .and_then(|p| p.parent())
            .map(|d| d.join(file_name(calibration_id)));
        self.poses.clear();
        self.since_attempt = 0;
        self.unsaved = 0;
    }

    /// Forgets `poses` (found to be outliers), and saves.
    pub fn remove(&mut self, poses: &[Pose]) {
        let before = self.poses.len();
        self.poses.retain(|p| !poses.contains(p));
        if self.poses.len() != before {
            self.unsaved += 1;
            self.save();
        }
    }

    /// The poses, oldest first within each temperature.
    pub fn poses(&self) -> &[Pose] {
        &self.poses
    }

    /// How many poses are kept.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// Whether no pose is kept.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Lowest and highest temperature kept, °C.
    pub fn range_c(&self) -> Option<(f64, f64)> {
        let t = self.poses.iter().filter_map(|p| p.temperature_c);
        let (lo, hi) = t.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
            (lo.min(t), hi.max(t))
        });
        (lo <= hi).then_some((lo, hi))
    }
}

impl Drop for TemperatureStore {
    /// The poses since the last save are saved when the monitor ends (the module disconnected, the service
    /// stops), so that only a crash or a power cut loses them.
    fn drop(&mut self) {
        if self.unsaved > 0 {
            self.save();
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn pose(t_s: f64, temperature_c: f64) -> Pose {
        Pose {
            t_start_s: t_s,
            t_end_s: t_s + 2.0,
            samples: 200,
            accel: Vector3::new(1.0, 2.0, -9.8),
            accel_sigma: Vector3::repeat(0.01),
            mag: Vector3::new(20.0, -3.0, 40.0),
            mag_sigma: Vector3::repeat(0.05),
            bridge_offset: None,
            temperature_c: Some(temperature_c),
        }
    }

    #[test]
    fn keeps_every_temperature_and_lets_the_oldest_of_a_crowded_one_go() {
        let mut s = TemperatureStore::new("abc", None);
        for k in 0..100 {
            s.add(pose(f64::from(k), 25.3));
        }
        s.add(pose(1000.0, -12.0));
        assert_eq!(s.len(), PER_BIN + 1);
        assert_eq!(s.range_c(), Some((-12.0, 25.3)));
        // The oldest 25 °C poses went; the newest stayed.
        assert!(s.poses().iter().any(|p| p.t_start_s == 99.0));
        assert!(!s.poses().iter().any(|p| p.t_start_s == 0.0));
        assert_eq!(s.since_attempt, 101);
    }

    #[test]
    fn survives_a_restart_for_the_same_calibration_only() {
        let dir = std::env::temp_dir().join(format!("compassd-tstore-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut s = TemperatureStore::new("0badc0de", Some(&dir));
        for k in 0..(2 * SAVE_EVERY + 3) {
            s.add(pose(k as f64, -10.0 + k as f64));
        }
        // Saved at 10 and 20 poses; the 3 since are not yet on disk.
        let back = TemperatureStore::load(&dir, "0badc0de");
        assert_eq!(back.len(), 2 * SAVE_EVERY);
        assert_eq!(back.poses()[3].mag, s.poses()[3].mag);
        assert_eq!(back.poses()[3].temperature_c, Some(-7.0));
        drop(back);
        // Saved when the monitor ends.
        drop(s);
        assert_eq!(
            TemperatureStore::load(&dir, "0badc0de").len(),
            2 * SAVE_EVERY + 3
        );
        // Another calibration in force for a while has its own file: this one's poses stay.
        let mut other = TemperatureStore::load(&dir, "12345678");
        assert_eq!(other.len(), 0);
        other.add(pose(1.0, 5.0));
        drop(other);
        assert_eq!(
            TemperatureStore::load(&dir, "0badc0de").len(),
            2 * SAVE_EVERY + 3
        );
        assert_eq!(TemperatureStore::load(&dir, "12345678").len(), 1);
        std::fs::write(
            dir.join(file_name("0badc0de")),
            "# calibration 0badc0de\nnot,a,csv\n1,2\n",
        )
        .unwrap();
        assert_eq!(TemperatureStore::load(&dir, "0badc0de").len(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
