#![allow(clippy::unwrap_used)]

use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::*;
use crate::frame::{body_from_ned, field_ned};

const SIGMA_UT: f64 = 0.05;

fn reference() -> LocalFieldRef {
    LocalFieldRef {
        field_ut: 50.0,
        dip_deg: 60.0,
    }
}

/// `n` stops round the circle on ±`tilt_deg` slopes through a known installation, with seeded noise of
/// `SIGMA_UT` per axis; `disturb(k)` adds a field of the place at stop `k`.
fn stops(
    seed: u64,
    n: usize,
    tilt_deg: f64,
    disturb: impl Fn(usize) -> Vector3<f64>,
) -> Vec<VehiclePose> {
    // Soft iron the stops can observe: a symmetric horizontal part (no rotation, which is the heading offset
    // A, and no vertical column, which level stops hold).
    let a = Matrix3::new(1.03, 0.01, 0.0, 0.01, 0.98, 0.0, 0.0, 0.0, 1.0);
    let h = Vector3::new(8.0, -5.0, 12.0);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, SIGMA_UT).unwrap();
    (0..n)
        .map(|k| {
            let heading = k as f64 * 360.0 / n as f64 + 3.0;
            let c = body_from_ned(
                heading,
                tilt_deg * (k as f64 * 1.7).sin(),
                tilt_deg * (k as f64 * 2.3).cos(),
            );
            let r = reference();
            let f = c * (field_ned(r.field_ut, r.dip_deg) + disturb(k));
            let e = Vector3::from_fn(|_, _| noise.sample(&mut rng));
            VehiclePose {
                t_start_s: k as f64,
                down: c * Vector3::z(),
                field_ut: a * f + h + e,
                field_sigma_ut: SIGMA_UT,
                down_sigma_rad: 1e-4,
            }
        })
        .collect()
}

fn settings() -> InstallationSettings {
    InstallationSettings::from_pipeline(&PipelineSettings::new(CalibrationSettings::default()))
}

#[test]
fn the_chi2_limit_is_the_tabulated_quantile() {
    // χ²(0.999) per dof: 20 dof 45.315, 50 dof 86.661 (tables); Wilson-Hilferty within 1 %.
    for (dof, table) in [(20, 45.315), (50, 86.661)] {
        let got = settings().chi2_limit_per_dof(dof) * dof as f64;
        assert!((got / table - 1.0).abs() < 0.01, "{dof}: {got} vs {table}");
    }
}

#[test]
fn a_clean_swing_meets_the_stop_rule_and_every_gate() {
    for seed in 0..5 {
        let o = calibrate_installation(
            &settings(),
            &stops(seed, 24, 4.0, |_| Vector3::zeros()),
            reference(),
        )
        .unwrap();
        assert!(
            o.ready(),
            "seed {seed}: {:?} {:?}",
            o.short_of_target,
            o.failed_gates
        );
        assert!(
            (o.installation.hard_iron_ut - Vector3::new(8.0, -5.0, 12.0)).norm() < 0.3,
            "{seed}: {:?} held {:?}",
            o.installation.hard_iron_ut,
            o.installation.held
        );
        assert!(
            o.predicted_deg > 0.0 && o.predicted_deg < 0.2,
            "{}",
            o.predicted_deg
        );
        assert!(o.residual_pct < 0.5, "{}", o.residual_pct);
    }
}

#[test]
fn a_disturbed_place_fails_the_chi2_gate_first() {
    // A third of the stops next to a steel hall: 2 µT more field there.
    let o = calibrate_installation(
        &settings(),
        &stops(3, 24, 4.0, |k| {
            if k % 3 == 0 {
                Vector3::new(2.0, -1.0, 1.0)
            } else {
                Vector3::zeros()
            }
        }),
        reference(),
    )
    .unwrap();
    assert!(!o.consistent());
    assert!(
        matches!(
            o.failed_gates[0],
            InstallationGateFailure::Inconsistent { stops: 22, .. }
        ),
        "{:?}",
        o.failed_gates
    );
    assert!(o.failed_gates[0].to_string().contains("disturbed place"));
    // Only a tenth of the stops may be left out: 2 of 24, and the other 6 disturbed ones still disagree.
    assert_eq!(o.rejected.len(), 2);
}

#[test]
fn the_gates_and_the_target_are_the_pipelines() {
    let s = stops(1, 24, 4.0, |_| Vector3::zeros());
    let mut tight = settings();
    tight.gates.max_heading_error_deg = 1e-4;
    tight.gates.max_residual_pct = 1e-6;
    tight.stop.target_heading_error_deg = 1e-4;
    let o = calibrate_installation(&tight, &s, reference()).unwrap();
    assert!(o.consistent());
    assert!(
        matches!(
            o.failed_gates[..],
            [
                InstallationGateFailure::HeadingError { .. },
                InstallationGateFailure::Residual { .. }
            ]
        ),
        "{:?}",
        o.failed_gates
    );
    assert_eq!(o.short_of_target, Some((o.predicted_deg, 1e-4)));
    assert!(!o.ready());
}

#[test]
fn a_nan_figure_fails_every_test() {
    let mut inst = fit_installation(&stops(2, 24, 4.0, |_| Vector3::zeros()), reference()).unwrap();
    inst.chi2_reduced = f64::NAN;
    inst.field_rms_ut = f64::NAN;
    let o = judge_installation(&settings(), inst);
    assert!(
        matches!(
            o.failed_gates[..],
            [
                InstallationGateFailure::Inconsistent { .. },
                InstallationGateFailure::Residual { .. }
            ]
        ),
        "{:?}",
        o.failed_gates
    );
}

#[test]
fn too_few_headings_is_what_the_fit_cannot_determine() {
    let half: Vec<VehiclePose> = stops(4, 24, 4.0, |_| Vector3::zeros())
        .into_iter()
        .take(12)
        .collect();
    assert!(matches!(
        calibrate_installation(&settings(), &half, reference()),
        Err(InstallError::TooFewHeadings { .. })
    ));
}

#[test]
fn one_disturbed_stop_is_left_out_and_the_rest_passes() {
    // A truck parked alongside one stop: 3 µT more field there.
    let s = stops(6, 24, 4.0, |k| {
        if k == 7 {
            Vector3::new(3.0, 1.0, -1.0)
        } else {
            Vector3::zeros()
        }
    });
    let all = judge_installation(&settings(), fit_installation(&s, reference()).unwrap());
    assert!(
        !all.consistent(),
        "the disturbed stop fails the χ² test for all"
    );
    let o = calibrate_installation(&settings(), &s, reference()).unwrap();
    assert_eq!(o.rejected, vec![7]);
    assert!(o.ready(), "{:?}", o.failed_gates);
    assert_eq!(o.installation.poses, 23);
    assert!((o.installation.hard_iron_ut - Vector3::new(8.0, -5.0, 12.0)).norm() < 0.3);
}

/// A module bolted at 25° of pitch (no standard mount levels it): the advice was "give --mount None" with None
/// declared; now the custom angles that level the stops.
#[test]
fn a_module_tilted_off_every_standard_mount_is_told_the_custom_angles_that_level_it() {
    let tilt = nalgebra::Rotation3::from_euler_angles(0.0, 25f64.to_radians(), 0.0);
    let poses: Vec<VehiclePose> = stops(7, 12, 2.0, |_| Vector3::zeros())
        .into_iter()
        .map(|p| VehiclePose {
            down: tilt * p.down,
            ..p
        })
        .collect();
    let err = check_down(&poses, &Mount::default()).unwrap_err();
    assert!((err.off_deg - 25.0).abs() < 2.0, "{}", err.off_deg);
    assert_ne!(err.fits, Mount::default(), "{err}");
    let mean = poses
        .iter()
        .map(|p| p.down)
        .sum::<Vector3<f64>>()
        .normalize();
    let level = err.fits.vehicle_from_module() * mean;
    assert!(level.z > 0.9999, "{level} with {}", err.fits);
    assert!(err.to_string().contains("pitch="), "{err}");
    // A standard mount that fits is still named as such.
    let flipped = nalgebra::Rotation3::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
    let poses: Vec<VehiclePose> = stops(7, 12, 2.0, |_| Vector3::zeros())
        .into_iter()
        .map(|p| VehiclePose {
            down: flipped * p.down,
            ..p
        })
        .collect();
    let err = check_down(&poses, &Mount::default()).unwrap_err();
    assert_eq!(err.fits.to_string(), "Roll180", "{err}");
}

/// `stops(7, n, slope_deg)` read by a module mounted `roll=0,pitch=pitch_deg,yaw=0` (module → vehicle): its
/// own axes see the vehicle's down and field turned back.
fn pitched(n: usize, slope_deg: f64, pitch_deg: f64) -> Vec<VehiclePose> {
    let tilt = nalgebra::Rotation3::from_euler_angles(0.0, -pitch_deg.to_radians(), 0.0);
    stops(7, n, slope_deg, |_| Vector3::zeros())
        .into_iter()
        .map(|p| VehiclePose {
            down: tilt * p.down,
            field_ut: tilt * p.field_ut,
            ..p
        })
        .collect()
}

/// A module tilted 6° or 12° in the vehicle (within the gross 20° that `check_down` tells before the fit) is
/// refused once fitted, with the custom mount that levels it; read through that mount the same stops pass; 2°
/// is left to the estimator.
#[test]
fn a_module_tilted_beyond_what_the_slopes_explain_is_refused_with_the_mount_that_levels_it() {
    for pitch_deg in [6.0, 12.0] {
        let poses = pitched(12, 2.0, pitch_deg);
        assert!(check_down(&poses, &Mount::default()).is_ok());
        let inst = fit_installation(&poses, reference()).unwrap();
        let err = check_tilt(&poses, &inst, &Mount::default()).unwrap_err();
        // The stops' own slopes do not average to exactly 0 over 12 stops.
        assert!((err.off_deg - pitch_deg).abs() < 1.0, "{err}");
        // Twelve stops round the circle: the slopes' 3° over √12.
        assert!(
            (err.sigma_deg - SLOPE_SIGMA_DEG / 12f64.sqrt()).abs() < 1e-9,
            "{err}"
        );
        assert!((err.limit_deg - TILT_ABSORBED_DEG).abs() < 1e-9, "{err}");
        assert!(err.fits.name.is_none(), "{err}");
        assert!((err.fits.pitch_deg - pitch_deg).abs() < 1.0, "{err}");
        assert!(err.fits.roll_deg.abs() < 1.0, "{err}");
        assert!(err.fits.yaw_deg.abs() < 0.5, "{err}");
        let s = err.to_string();
        assert!(s.contains("--mount roll=") && s.contains("1σ"), "{s}");
        let r = err.fits.vehicle_from_module();
        let mounted: Vec<VehiclePose> = poses
            .iter()
            .map(|p| VehiclePose {
                down: r * p.down,
                field_ut: r * p.field_ut,
                ..*p
            })
            .collect();
        let inst = fit_installation(&mounted, reference()).unwrap();
        assert!(check_tilt(&mounted, &inst, &err.fits).is_ok(), "{err}");
    }
    let poses = pitched(12, 2.0, 2.0);
    let inst = fit_installation(&poses, reference()).unwrap();
    assert!(check_tilt(&poses, &inst, &Mount::default()).is_ok());
}

/// Stops at clustered headings do not average their slopes out, however little they scatter: three of them
/// 4° off are not refused (their σ stays one stop's slope, the limit 9°), where the same module's stops round
/// the circle are.
#[test]
fn stops_at_clustered_headings_are_not_refused_for_a_tilt_their_slopes_explain() {
    let poses = pitched(12, 0.5, 4.0);
    let inst = fit_installation(&poses, reference()).unwrap();
    let err = check_tilt(&poses, &inst, &Mount::default()).unwrap_err();
    assert!((err.off_deg - 4.0).abs() < 0.5, "{err}");
    // Headings 3°, 33°, 63°: one sector of eight covered thrice, the rest missing.
    let clustered = &poses[..3];
    let (_, sigma) = mean_down(clustered, false);
    assert!((sigma - SLOPE_SIGMA_DEG).abs() < 1e-9, "{sigma}");
    assert!(check_tilt(clustered, &inst, &Mount::default()).is_ok());
    assert!((tilt_limit_deg(f64::NAN) - TILT_ABSORBED_DEG).abs() < 1e-12);
    assert!((tilt_limit_deg(3.0) - 9.0).abs() < 1e-12);
}

/// The angle between two rotations, degrees.
fn angle_between_deg(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    nalgebra::Rotation3::from_matrix(&(a.transpose() * b))
        .angle()
        .to_degrees()
}

/// A module at roll 25°, pitch 10° (both large): the advice is those angles with the declared heading kept
/// (yaw 0 with None, 90 with Yaw90, the x arrow still aft with Pitch180), where the smallest rotation that
/// levels the stops added 2.3° of yaw that every heading then carried. Read through the advice the stops pass.
#[test]
fn a_module_tilted_in_roll_and_pitch_is_advised_its_tilt_without_an_invented_yaw() {
    let tilt = Mount::custom(25.0, 10.0, 0.0)
        .unwrap()
        .vehicle_from_module();
    for declared in ["None", "Yaw90", "Pitch180", "Roll180Yaw90"] {
        let declared = Mount::parse(declared).unwrap();
        let d = declared.vehicle_from_module();
        // The module as it sits: the declared mount, then tilted in the vehicle; its heading is the declared.
        let truth = if declared.pitch_deg == 0.0 {
            Mount::custom(declared.roll_deg + 25.0, 10.0, declared.yaw_deg)
                .unwrap()
                .vehicle_from_module()
        } else {
            tilt * d
        };
        // Level stops (no slopes): the mean down is the module's tilt exactly. Seen through the declared mount.
        let poses: Vec<VehiclePose> = stops(7, 12, 0.0, |_| Vector3::zeros())
            .into_iter()
            .map(|p| VehiclePose {
                down: d * truth.transpose() * p.down,
                ..p
            })
            .collect();
        let err = check_down(&poses, &declared).unwrap_err();
        assert!(err.fits.name.is_none(), "{err}");
        let advised = err.fits.vehicle_from_module();
        // Tenths of a degree per angle.
        assert!(
            angle_between_deg(&advised, &truth) < 0.1,
            "{declared}: {err}"
        );
        if declared.pitch_deg == 0.0 {
            assert!((err.fits.yaw_deg - declared.yaw_deg).abs() < 1e-9, "{err}");
            assert!((err.fits.pitch_deg - 10.0).abs() < 0.1, "{err}");
        }
        let mounted: Vec<VehiclePose> = poses
            .iter()
            .map(|p| VehiclePose {
                down: advised * d.transpose() * p.down,
                ..*p
            })
            .collect();
        assert!(check_down(&mounted, &err.fits).is_ok(), "{err}");
    }
}

/// An upside-down module declared `Yaw90` (its x arrow to the right) is advised `Roll180Yaw90`, which keeps that
/// heading: the least-yaw standard mount (`Roll180`) composed with `Yaw90` gave `Roll180Yaw270`, its x arrow to
/// the left, a heading the stops cannot see. Declared `None`, `Roll180` (not `Pitch180`, its x arrow aft). The
/// message says where the arrow should point, not always "forward".
#[test]
fn an_upside_down_module_is_advised_the_standard_mount_that_keeps_the_declared_heading() {
    for (declared, truth, advised, arrow) in [
        (
            "Yaw90",
            "Roll180Yaw90",
            "Roll180Yaw90",
            "x arrow points to the right",
        ),
        ("None", "Roll180", "Roll180", "x arrow points forward"),
        ("Yaw180", "Pitch180", "Pitch180", "x arrow points aft"),
    ] {
        let declared = Mount::parse(declared).unwrap();
        let d = declared.vehicle_from_module();
        let truth = Mount::parse(truth).unwrap().vehicle_from_module();
        let poses: Vec<VehiclePose> = stops(7, 12, 2.0, |_| Vector3::zeros())
            .into_iter()
            .map(|p| VehiclePose {
                down: d * truth.transpose() * p.down,
                ..p
            })
            .collect();
        let err = check_down(&poses, &declared).unwrap_err();
        assert_eq!(err.fits.to_string(), advised, "{declared}: {err}");
        let s = err.to_string();
        assert!(s.contains(arrow), "{declared}: {s}");
    }
}
