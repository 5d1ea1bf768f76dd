//! A travelling vehicle on the device clock: legs of a drive or a seaway chained for ever, each drawn from
//! the next seed and starting where (position, heading) the previous one ended. The device's samples and the
//! GNSS link's fixes both come from a `TravelSource` built from the same scenario and seed, so they agree.
//!
//! At a leg's join the new leg's road profile (or wave phases) starts afresh: a drive's pitch and roll may step
//! there by up to the slope limits, while the vehicle stands still (every drive ends with a stop).

use std::collections::VecDeque;

use compassd_model::frame::euler_deg;
use compassd_truth::drive::{Drive, Trajectory, VehicleSample, VehicleState, VehicleStream};
use compassd_truth::seaway::Seaway;
use compassd_truth::TruthModule;
use nalgebra::Vector3;

use crate::scenario::{Scenario, TravelKind, TravelSpec};
use crate::seed::next_seed;

/// Legs kept: the current one and two before it (the GNSS looks back by its latency).
const LEGS_KEPT: usize = 3;

#[derive(Debug, Clone)]
struct Leg {
    start_s: f64,
    end_s: f64,
    seed: u64,
    origin_ned_m: Vector3<f64>,
    stream: VehicleStream,
}

/// The vehicle's state and the module's samples at any device time.
#[derive(Debug, Clone)]
pub struct TravelSource {
    spec: TravelSpec,
    module: TruthModule,
    scenario: Scenario,
    legs: VecDeque<Leg>,
}

impl TravelSource {
    /// The source of `scenario`'s `[travel]` (`None` without one), legs drawn from `seed` on.
    pub fn new(scenario: &Scenario, seed: u64) -> Option<Self> {
        let spec = scenario.travel?;
        let mut s = Self {
            spec,
            module: scenario.truth_module(),
            scenario: scenario.clone(),
            legs: VecDeque::new(),
        };
        let first = s.leg(0.0, seed, 0.0, Vector3::zeros());
        s.legs.push_back(first);
        Some(s)
    }

    /// The travel description.
    pub fn spec(&self) -> &TravelSpec {
        &self.spec
    }

    fn leg(&self, start_s: f64, seed: u64, heading_deg: f64, origin_ned_m: Vector3<f64>) -> Leg {
        let trajectory = match self.spec.vehicle {
            TravelKind::Drive(p) => Trajectory::Drive(Drive::new(p, seed, heading_deg)),
            TravelKind::Seaway(p) => Trajectory::Seaway(Seaway::new(p, seed, heading_deg)),
        };
        let end_s = start_s + trajectory.duration_s();
        let settings = self
            .scenario
            .motion_settings_from(self.scenario.device.rate_hz, start_s);
        Leg {
            start_s,
            end_s,
            seed,
            origin_ned_m,
            stream: VehicleStream::new(self.module.clone(), trajectory, settings, seed),
        }
    }

    /// The leg covering `t_s`, adding legs as time goes on (a time before the oldest kept leg gets it).
    fn leg_at(&mut self, t_s: f64) -> &mut Leg {
        while self.legs.back().is_some_and(|l| t_s >= l.end_s) {
            let Some(last) = self.legs.back() else { break };
            let end = last.stream.trajectory().state_at(f64::INFINITY);
            let (heading, _, _) = euler_deg(&end.body_from_ned);
            let next = self.leg(
                last.end_s,
                next_seed(last.seed),
                heading,
                last.origin_ned_m + end.position_ned_m,
            );
            self.legs.push_back(next);
            if self.legs.len() > LEGS_KEPT {
                self.legs.pop_front();
            }
        }
        let k = self
            .legs
            .iter()
            .rposition(|l| l.start_s <= t_s)
            .unwrap_or(0);
        &mut self.legs[k]
    }

    /// The vehicle's state at device time `t_s` (position from the start of the first leg).
    pub fn state_at(&mut self, t_s: f64) -> VehicleState {
        let leg = self.leg_at(t_s);
        let mut s = leg.stream.trajectory().state_at(t_s - leg.start_s);
        s.t_s = t_s;
        s.position_ned_m += leg.origin_ned_m;
        s
    }

    /// The GNSS antenna's state at device time `t_s`: [`Self::state_at`] with the position and velocity of the
    /// point `antenna_m` (body axes) from the reference point, `p + R_nbᵀ·r` and `v + d(R_nbᵀ·r)/dt` (a central
    /// difference of the attitude over ±1 ms; the drive's and seaway's attitudes are smooth). The same state
    /// when the antenna is at the reference point.
    pub fn antenna_state_at(&mut self, t_s: f64) -> VehicleState {
        let r = Vector3::from(self.spec.antenna_m);
        let mut s = self.state_at(t_s);
        if r == Vector3::zeros() {
            return s;
        }
        const H_S: f64 = 1e-3;
        let arm = |b: &VehicleState| b.body_from_ned.transpose() * r;
        let (before, after) = (self.state_at(t_s - H_S), self.state_at(t_s + H_S));
        s.position_ned_m += arm(&s);
        s.velocity_ned_mps += (arm(&after) - arm(&before)) / (2.0 * H_S);
        s
    }

    /// The module's sample at device time `t_s`.
    pub fn sample_at(&mut self, t_s: f64) -> VehicleSample {
        let leg = self.leg_at(t_s);
        let (start, origin) = (leg.start_s, leg.origin_ned_m);
        let mut s = leg.stream.sample_at(t_s - start);
        s.sample.raw.t_s = t_s;
        s.state.t_s = t_s;
        s.state.position_ned_m += origin;
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use compassd_truth::drive::DriveParams;

    #[test]
    fn legs_chain_without_a_jump_in_position_or_heading() {
        let scenario = Scenario {
            travel: Some(TravelSpec {
                vehicle: TravelKind::Drive(DriveParams {
                    duration_s: 60.0,
                    ..DriveParams::default()
                }),
                gnss: Default::default(),
                antenna_m: [0.0; 3],
                start_lat_deg: 52.37,
                start_lon_deg: 4.9,
                start_alt_m: 0.0,
            }),
            ..Scenario::default()
        };
        let mut src = TravelSource::new(&scenario, 5).unwrap_or_else(|| panic!("no travel"));
        let mut previous = src.state_at(0.0);
        let mut joins = 0;
        let mut t = 0.0;
        while t < 600.0 {
            t += 0.05;
            let s = src.state_at(t);
            let step = (s.position_ned_m - previous.position_ned_m).norm();
            assert!(step < 0.05 * 30.0, "at {t} s the vehicle jumped {step} m");
            let (h0, _, _) = euler_deg(&previous.body_from_ned);
            let (h1, _, _) = euler_deg(&s.body_from_ned);
            let dh = compassd_model::heading::heading_difference_deg(h1, h0).abs();
            assert!(dh < 2.0, "at {t} s the heading jumped {dh}°");
            previous = s;
            joins = src
                .legs
                .back()
                .map_or(0, |l| (l.start_s / 60.0) as usize)
                .max(joins);
        }
        assert!(joins >= 3, "{joins}");
        // The same scenario and seed give the same vehicle (the GNSS link's copy agrees with the device's).
        let mut again = TravelSource::new(&scenario, 5).unwrap_or_else(|| panic!("no travel"));
        assert_eq!(
            again.state_at(590.0).position_ned_m,
            src.state_at(590.0).position_ned_m
        );
    }
}

#[cfg(test)]
mod scenario_tests {
    use super::*;

    #[test]
    fn the_shipped_travel_scenarios_load_and_a_typo_is_refused() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios");
        for name in ["drive.toml", "seaway.toml", "yard.toml"] {
            let s = Scenario::load(&dir.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
            let mut src = TravelSource::new(&s, 1).unwrap_or_else(|| panic!("{name}: no travel"));
            assert!(src.sample_at(100.0).state.velocity_ned_mps.norm() >= 0.0);
        }
        let text = std::fs::read_to_string(dir.join("drive.toml")).unwrap_or_default();
        let typo = text.replace("max_slope_deg", "max_slop_deg");
        assert!(Scenario::from_toml_str(&typo).is_err());
        let bad = text.replace("rate_hz = 5.0", "rate_hz = 500.0");
        let e = match Scenario::from_toml_str(&bad) {
            Ok(_) => String::from("accepted"),
            Err(e) => e.to_string(),
        };
        assert!(e.contains("GNSS rate"), "{e}");
        let far = text.replace(
            "start_alt_m = 2.0",
            "start_alt_m = 2.0\nantenna_m = [0.0, 0.0, -80.0]",
        );
        let e = match Scenario::from_toml_str(&far) {
            Ok(_) => String::from("accepted"),
            Err(e) => e.to_string(),
        };
        assert!(e.contains("antenna_m"), "{e}");
    }

    #[test]
    fn the_yard_scenario_is_the_truth_models_yard() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/yard.toml");
        let s = Scenario::load(&path).unwrap_or_else(|e| panic!("{e}"));
        let vehicle = s.travel.map(|t| t.vehicle);
        assert_eq!(
            vehicle,
            Some(TravelKind::Drive(compassd_truth::drive::DriveParams::yard()))
        );
    }

    #[test]
    fn the_seaways_antenna_reports_the_velocity_of_its_own_point() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/seaway.toml");
        let s = Scenario::load(&path).unwrap_or_else(|e| panic!("{e}"));
        let arm = s.travel.map(|t| t.antenna_m);
        assert_eq!(arm, Some([1.0, 0.0, -2.5]), "the antenna beside the module");
        let mut src = TravelSource::new(&s, 3).unwrap_or_else(|| panic!("no travel"));
        let (mut worst, mut swing_sq, mut n) = (0.0_f64, 0.0, 0.0);
        let mut t = 1.0;
        while t < 120.0 {
            let (a, b, c) = (
                src.antenna_state_at(t - 0.01),
                src.antenna_state_at(t),
                src.antenna_state_at(t + 0.01),
            );
            // The antenna's velocity is its position's derivative.
            let num = (c.position_ned_m - a.position_ned_m) / 0.02;
            worst = worst.max((num - b.velocity_ned_mps).norm());
            swing_sq += (b.velocity_ned_mps - src.state_at(t).velocity_ned_mps).norm_squared();
            n += 1.0;
            t += 0.37;
        }
        assert!(worst < 0.01, "{worst} m/s");
        // 2.7 m up, rolling ±5-15° at 4-10 s: the antenna swings by tenths of a m/s more than the hull.
        let swing = (swing_sq / n).sqrt();
        assert!((0.05..2.0).contains(&swing), "{swing} m/s");
    }
}
