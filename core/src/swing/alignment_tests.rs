//! Issue 29 item 3: a module turned 2-6° in its bracket (tilt up to 1.5°) in a car with its own iron, swung with
//! `--gnss` on a 900 s road drive of the truth model: the level heading error every 15° against the oracle (the
//! bench calibration with the true installation and the exact mount), and A's 1σ against its error.
#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use compassd_model::install::LocalFieldRef;
use compassd_truth::alignment::{alignment_case, AlignmentCase, TurnedBracket};
use compassd_truth::evaluate::rms;

use super::*;
use crate::calfile::Conditions;

/// One case swung as `compassd swing --gnss` does.
pub(super) struct Aligned {
    pub true_offset_deg: f64,
    pub offset_deg: f64,
    pub sigma_deg: f64,
    pub rms_deg: f64,
    pub oracle_rms_deg: f64,
    pub mount_ypr_deg: [f64; 3],
}

pub(super) fn bench_file(case: &AlignmentCase) -> CalibrationFile {
    let env = case.installed.environment;
    CalibrationFile::stamped(
        &case.bench,
        Conditions {
            gravity_mps2: env.gravity_mps2,
            field_ut: Some(env.field_ut),
            field_source: "given".into(),
            ..Conditions::default()
        },
    )
    .unwrap()
}

pub(super) fn swing_case(seed: u64, draw: &TurnedBracket) -> Result<Aligned, SwingError> {
    let case = alignment_case(seed, draw).unwrap();
    let env = case.installed.environment;
    let module = bench_file(&case);
    let options = SwingOptions {
        input: PathBuf::from("drive.csv"),
        calibration: PathBuf::from("module.toml"),
        reference: LocalFieldRef {
            field_ut: env.field_ut,
            dip_deg: env.dip_deg,
        },
        known_heading_deg: None,
        output: PathBuf::from("installed.toml"),
        mount: None,
        heading_offset: HeadingOffsetSource::Gnss(PathBuf::from("gnss.csv")),
        declination_deg: Some(case.declination_deg()),
        force: false,
        gates: CalibrationPolicy::default(),
    };
    let out = swing_drive(&module, &case.samples, Some(&case.fixes), &options)?;
    let headings: Vec<f64> = (0..24).map(|k| f64::from(k) * 15.0).collect();
    let c = out.file.corrector();
    let ours = case.level_errors_deg(&headings, |acc, m| {
        compassd_model::heading::attitude(&c.accel(acc), &c.mag(m)).map(|x| x.heading_deg)
    });
    let bench = case.bench.corrector().unwrap();
    let oracle = case.oracle_errors_deg(&bench, &headings);
    let inst = out.file.installation.as_ref().unwrap();
    Ok(Aligned {
        true_offset_deg: case.true_offset_deg,
        offset_deg: inst.heading_offset_deg.unwrap(),
        sigma_deg: inst.heading_offset_sigma_deg.unwrap(),
        rms_deg: rms(&ours),
        oracle_rms_deg: rms(&oracle),
        mount_ypr_deg: case.mount_ypr_deg,
    })
}

pub(super) fn batch(seeds: &[u64], draw: &TurnedBracket) -> Vec<Aligned> {
    seeds
        .iter()
        .filter_map(|&seed| {
            let a = match swing_case(seed, draw) {
                Ok(a) => a,
                Err(e) => {
                    eprintln!("seed {seed}: refused: {e:#}");
                    return None;
                }
            };
            eprintln!(
                "seed {seed}: mount yaw {:+.2}° pitch {:+.2}° roll {:+.2}°: A {:+.3}° ± {:.3}° (true {:+.3}°, \
                 error {:+.3}°), level RMS {:.3}° (oracle {:.3}°, target {:.3}°)",
                a.mount_ypr_deg[0],
                a.mount_ypr_deg[1],
                a.mount_ypr_deg[2],
                a.offset_deg,
                a.sigma_deg,
                a.true_offset_deg,
                a.offset_deg - a.true_offset_deg,
                a.rms_deg,
                a.oracle_rms_deg,
                1.5 * a.oracle_rms_deg + 0.1
            );
            Some(a)
        })
        .collect()
}

/// What a batch must show: at least `swung` swings (a 900 s drive's stops do not always go round: the swing
/// refuses it for its headings, before any A), every one at most 1.5× the oracle + 0.1° on the level stations,
/// and A's 1σ within 2× either way of its error over the batch (RMS over RMS).
fn check(out: &[Aligned], swung: usize) {
    assert!(out.len() >= swung, "{} swung", out.len());
    for a in out {
        assert!(
            a.rms_deg <= 1.5 * a.oracle_rms_deg + 0.1,
            "level RMS {} against oracle {}",
            a.rms_deg,
            a.oracle_rms_deg
        );
    }
    let err: Vec<f64> = out
        .iter()
        .map(|a| a.offset_deg - a.true_offset_deg)
        .collect();
    let sigma: Vec<f64> = out.iter().map(|a| a.sigma_deg).collect();
    let ratio = rms(&sigma) / rms(&err);
    eprintln!(
        "A error RMS {:.3}°, 1σ RMS {:.3}°: σ/error {ratio:.2}",
        rms(&err),
        rms(&sigma)
    );
    assert!((0.5..=2.0).contains(&ratio), "σ/error {ratio}");
}

fn noisy_receiver() -> TurnedBracket {
    let mut draw = TurnedBracket::issue_29();
    draw.gnss.noise_mps = 0.2;
    draw
}

/// The seeds looked at while finding the cause (tuning): 1-10.
#[test]
fn a_turned_module_is_aligned_on_the_tuning_seeds() {
    let seeds: Vec<u64> = (1..=10).collect();
    check(&batch(&seeds, &TurnedBracket::issue_29()), 8);
    check(&batch(&seeds, &noisy_receiver()), 8);
}

/// Held out of the tuning: seeds 101-120 (at least 10 of them swung), the receiver of the simulator (0.05 m/s)
/// and a noisy one (0.2 m/s).
#[test]
fn a_turned_module_is_aligned_to_the_limit_of_the_course() {
    let seeds: Vec<u64> = (101..=120).collect();
    check(&batch(&seeds, &TurnedBracket::issue_29()), 10);
    check(&batch(&seeds, &noisy_receiver()), 10);
}

/// The course alone (the true module headings against it) gives A to a few thousandths of a degree: what is
/// left after a swing is the compass headings' (the estimator's tilt on slopes), not the course's.
#[test]
fn the_course_alone_limits_a_to_a_few_thousandths() {
    for seed in [1u64, 2, 3] {
        let case = alignment_case(seed, &TurnedBracket::issue_29()).unwrap();
        let truth: Vec<(f64, f64, f64)> = case
            .samples
            .iter()
            .zip(&case.module_heading_deg)
            .map(|(s, h)| (s.t_s, *h, 0.0))
            .collect();
        let est = estimate_heading_offset_weighted(
            &case.fixes,
            &truth,
            case.declination_deg(),
            &HeadingOffsetSettings::default(),
            0.05,
        )
        .unwrap();
        let err = est.offset_deg - case.true_offset_deg;
        eprintln!(
            "seed {seed}: A from the true headings {:+.4}° ± {:.4}° (true {:+.4}°)",
            est.offset_deg, est.sigma_deg, case.true_offset_deg
        );
        assert!(
            err.abs() < 0.02 && err.abs() < 4.0 * est.sigma_deg,
            "{est:?} vs {}",
            case.true_offset_deg
        );
    }
}
