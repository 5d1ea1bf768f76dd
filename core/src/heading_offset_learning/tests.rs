#![allow(clippy::unwrap_used)]

use compassd_model::heading::wrap_360;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::*;

const DECLINATION_DEG: f64 = 4.0;

/// A seeded drive of `legs` straight legs (8-20 m/s, 30-90 s, random courses) joined by turns at 10°/s:
/// GNSS at 5 Hz with course noise 0.3°·(10 m/s / speed), the served heading at 100 Hz reading
/// `true heading − declination − change` plus 0.3° of noise and a ±0.3° residual deviation (B sin ψ).
/// Fed into `learner` from `t0_s`; returns the end time.
fn drive(
    learner: &mut HeadingOffsetLearner,
    seed: u64,
    legs: usize,
    change_deg: f64,
    t0_s: f64,
) -> (f64, Vec<HeadingOffsetProposal>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = Normal::new(0.0, 1.0).unwrap();
    let mut t = t0_s;
    let mut psi: f64 = rng.random_range(0.0..360.0);
    let mut proposals = Vec::new();
    let mut next_fix = t;
    let mut step =
        |learner: &mut HeadingOffsetLearner, t: f64, psi: f64, speed: f64, rng: &mut ChaCha8Rng| {
            let compass = psi - DECLINATION_DEG - change_deg
                + 0.3 * n.sample(rng)
                + 0.3 * psi.to_radians().sin();
            learner.push_heading(t, wrap_360(compass));
            if t >= next_fix {
                next_fix += 0.2;
                learner.push_fix(GnssFix {
                    t_s: t,
                    speed_mps: speed,
                    track_deg: Some(wrap_360(psi + 0.3 * 10.0 / speed * n.sample(rng))),
                    climb_mps: Some(0.0),
                });
                if let Some(p) = learner.plan(t, DECLINATION_DEG) {
                    proposals.push(p);
                }
            }
        };
    for _ in 0..legs {
        let speed = rng.random_range(8.0..20.0);
        let end = t + rng.random_range(30.0..90.0);
        while t < end {
            step(learner, t, psi, speed, &mut rng);
            t += 0.01;
        }
        let turn: f64 =
            rng.random_range(40.0..140.0) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let end = t + turn.abs() / 10.0;
        while t < end {
            psi = wrap_360(psi + turn.signum() * 10.0 * 0.01);
            step(learner, t, psi, 10.0, &mut rng);
            t += 0.01;
        }
    }
    (t, proposals)
}

#[test]
fn a_turned_bracket_is_learnt_within_its_sigma() {
    for seed in 0..4 {
        let mut l = HeadingOffsetLearner::new(HeadingOffsetLearning::default(), 1.0);
        let (_, proposals) = drive(&mut l, seed, 20, 2.5, 0.0);
        let p = proposals
            .first()
            .unwrap_or_else(|| panic!("seed {seed}: nothing learnt: {:?}", l.waiting));
        assert!(
            (p.change_deg - 2.5).abs() < 0.3 && (p.change_deg - 2.5).abs() < 4.0 * p.sigma_deg,
            "seed {seed}: {p:?}"
        );
        assert!((p.offset_deg - 3.5).abs() < 0.3, "{p:?}");
        assert!(p.sigma_deg > 0.0 && p.sigma_deg <= 0.3, "{p:?}");
    }
}

#[test]
fn an_offset_in_force_that_agrees_is_left_alone() {
    let mut l = HeadingOffsetLearner::new(HeadingOffsetLearning::default(), 2.0);
    let (_, proposals) = drive(&mut l, 9, 14, 0.0, 0.0);
    assert!(proposals.is_empty(), "{proposals:?}");
    assert!(
        matches!(l.waiting, Some(Waiting::Agrees(_))),
        "{:?}",
        l.waiting
    );
}

#[test]
fn a_course_that_implies_a_wrong_mount_is_refused() {
    let mut l = HeadingOffsetLearner::new(HeadingOffsetLearning::default(), 0.0);
    let (_, proposals) = drive(&mut l, 3, 14, 35.0, 0.0);
    assert!(proposals.is_empty(), "{proposals:?}");
    assert!(
        matches!(l.waiting, Some(Waiting::TooLarge { offset_deg }) if (offset_deg - 35.0).abs() < 1.0),
        "{:?}",
        l.waiting
    );
}

#[test]
fn a_write_forgets_the_old_headings_and_the_rate_limit_holds() {
    let mut l = HeadingOffsetLearner::new(HeadingOffsetLearning::default(), 0.0);
    let (t, proposals) = drive(&mut l, 5, 14, 2.0, 0.0);
    let p = proposals[0];
    l.written(t, p.offset_deg);
    assert_eq!(l.offset_deg(), p.offset_deg);
    // The bracket moves again soon after (a knock): the change is seen but not written within the hour.
    let residual = 2.0 + 1.5 - l.offset_deg();
    let (_, again) = drive(&mut l, 6, 14, residual, t + 1.0);
    assert!(again.is_empty(), "{again:?}");
    assert!(
        matches!(l.waiting, Some(Waiting::RateLimited(e)) if (e.offset_deg - 1.5).abs() < 0.4),
        "{:?}",
        l.waiting
    );
}

#[test]
fn circling_is_not_straight_driving() {
    let mut l = HeadingOffsetLearner::new(HeadingOffsetLearning::default(), 0.0);
    for k in 0..6000 {
        let t = k as f64 * 0.01;
        let psi = wrap_360(10.0 * t);
        l.push_heading(t, wrap_360(psi - DECLINATION_DEG - 3.0));
        if k % 20 == 0 {
            l.push_fix(GnssFix {
                t_s: t,
                speed_mps: 10.0,
                track_deg: Some(psi),
                climb_mps: None,
            });
            assert!(l.plan(t, DECLINATION_DEG).is_none());
        }
    }
    assert!(
        matches!(l.waiting, Some(Waiting::Straight(_))),
        "{:?}",
        l.waiting
    );
}
