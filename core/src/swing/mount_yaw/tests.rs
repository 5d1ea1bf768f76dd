//! Known answers: the truth model's road drives with the module turned 90°, 180°, 270° (and 2-6°) about the
//! vertical, declared `None`. Seeds looked at while writing: 1-4; held out: 201-204.
#![allow(clippy::unwrap_used)]

use super::*;
use compassd_truth::alignment::{alignment_case, TurnedBracket};

fn bracket(yaw_deg: f64, duration_s: f64) -> TurnedBracket {
    let mut draw = TurnedBracket::issue_29();
    draw.yaw_deg = (yaw_deg - 0.5)..(yaw_deg + 0.5);
    draw.drive.duration_s = duration_s;
    draw
}

/// The mount that fits a case turned `yaw` (vehicle from module), declared `None`.
fn expected(yaw_deg: f64) -> Mount {
    mount_turned(&Mount::default(), yaw_deg)
}

fn told(
    seed: u64,
    draw: &TurnedBracket,
) -> (f64, Result<Option<String>, MountYawMismatch>, MountYaw) {
    let case = alignment_case(seed, draw).unwrap();
    let c = case.bench.corrector().unwrap();
    let found = mount_yaw_from_drive(&c, &case.samples);
    eprintln!(
        "seed {seed}: true yaw {:+.1}°, found {:+.1}° ± {:.1}° over {:.0}° turning, {:.1} m/s",
        case.mount_ypr_deg[0],
        found.yaw_off_deg,
        found.sigma_deg,
        found.turned_deg,
        found.speed_mps
    );
    (
        case.mount_ypr_deg[0],
        check_mount_yaw(&c, &case.samples, &Mount::default()),
        found,
    )
}

fn check_told(seeds: &[u64]) {
    for &seed in seeds {
        for yaw in [90.0, 180.0] {
            let (true_yaw, verdict, found) = told(seed, &bracket(yaw, 900.0));
            let err = verdict.unwrap_err();
            assert_eq!(err.fits, expected(true_yaw), "seed {seed}: {err}");
            assert!(
                wrap_deg(found.yaw_off_deg - true_yaw).abs() < 3.0 * found.sigma_deg + 2.0,
                "seed {seed}: {found:?} against {true_yaw}"
            );
            let text = err.to_string();
            assert!(
                text.contains("--mount") && text.contains("x arrow"),
                "{text}"
            );
        }
        // A few degrees in the bracket is the heading offset A's, not a wrong mount.
        let (_, verdict, _) = told(seed, &bracket(4.0, 900.0));
        assert_eq!(verdict.unwrap(), None, "seed {seed}");
    }
}

#[test]
fn a_mount_turned_about_the_vertical_is_told_from_the_drive_on_the_seeds_looked_at() {
    check_told(&[1, 2, 3, 4]);
}

#[test]
fn a_mount_turned_about_the_vertical_is_told_from_the_drive_on_held_out_seeds() {
    check_told(&[201, 202, 203, 204]);
}

/// A drive of a few seconds' driving (before its first bend is done) cannot tell: it says so, it does not
/// guess.
#[test]
fn a_drive_with_too_few_turns_cannot_tell() {
    let case = alignment_case(5, &bracket(90.0, 300.0)).unwrap();
    let c = case.bench.corrector().unwrap();
    let short: Vec<Sample> = case.samples.iter().take(50 * 40).copied().collect();
    let found = mount_yaw_from_drive(&c, &short);
    assert!(!found.tells(), "{found:?}");
    let note = check_mount_yaw(&c, &short, &Mount::default())
        .unwrap()
        .unwrap();
    assert!(
        note.contains("NOT checked") && note.contains("cannot be told"),
        "{note}"
    );
}

#[test]
fn the_mount_that_fits_is_named() {
    let none = Mount::default();
    assert_eq!(mount_turned(&none, 88.0).to_string(), "Yaw90");
    assert_eq!(mount_turned(&none, -91.0).to_string(), "Yaw270");
    assert_eq!(mount_turned(&none, 179.0).to_string(), "Yaw180");
    let roll = Mount::parse("Roll180").unwrap();
    assert_eq!(mount_turned(&roll, 90.0).to_string(), "Roll180Yaw90");
}

/// Through `swing_drive` (as `compassd swing --gnss` runs it): the module turned 90° and declared `None` is
/// refused naming the mount (before: swung, A −90° from the course, the mount left `None`); a 2-6° bracket swings.
#[test]
fn the_swing_refuses_a_mount_turned_about_the_vertical() {
    use crate::swing::alignment_tests::swing_case;
    for seed in [1u64, 2] {
        let draw = bracket(90.0, 900.0);
        let true_yaw = alignment_case(seed, &draw).unwrap().mount_ypr_deg[0];
        match swing_case(seed, &draw) {
            Err(crate::swing::SwingError::MountYaw(e)) => {
                assert_eq!(e.fits, expected(true_yaw), "seed {seed}: {e}");
            }
            Err(e) => panic!("seed {seed}: {e}"),
            Ok(a) => panic!("seed {seed}: swung, A {}", a.offset_deg),
        }
    }
    assert!(swing_case(1, &TurnedBracket::issue_29()).is_ok());
}
