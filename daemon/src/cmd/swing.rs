//! `compassd swing`: the installation layer (the vehicle's hard and soft iron) from a recorded drive, on top of
//! a module calibration, with the classic deviation card before and after.

use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use compassd_model::install::{
    deviation_card, drive_poses, fit_installation, hard_iron_from_known_heading, vehicle_poses,
    DeviationCard, Held, Installation, LocalFieldRef,
};
use compassd_model::pose::{DetectorSettings, PoseDetector};

use crate::calfile::InstallationSection;
use crate::calsetup::{load_calibration, write_atomic};
use crate::csvio::RawReader;

/// Options of `compassd swing`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct SwingOptions {
    /// The drive (raw CSV).
    pub input: PathBuf,
    /// The module's calibration file (its installation layer, if any, is replaced).
    pub calibration: PathBuf,
    /// The local field and dip.
    pub reference: LocalFieldRef,
    /// A known magnetic heading of the vehicle during the whole recording: hard iron only.
    pub known_heading_deg: Option<f64>,
    /// Where the calibration with both layers goes.
    pub output: PathBuf,
    /// Print the result and the deviation card as JSON.
    pub json: bool,
}

/// Why a swing cannot be made.
#[derive(Debug, thiserror::Error)]
pub(crate) enum SwingError {
    /// The recording.
    #[error("{path}")]
    Csv {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        #[source]
        source: crate::csvio::CsvError,
    },
    /// The estimate.
    #[error("{path}")]
    Install {
        /// The drive.
        path: PathBuf,
        /// Why.
        #[source]
        source: compassd_model::install::InstallError,
    },
}

/// Finds the stops of a drive, estimates the installation, prints the deviation card and writes the file.
pub(crate) fn swing(a: &SwingOptions) -> anyhow::Result<()> {
    let module = load_calibration(&a.calibration)?;
    let corrector = module.module_corrector();
    let file = std::fs::File::open(&a.input)
        .with_context(|| format!("{}: cannot open", a.input.display()))?;
    let csv_err = |source| SwingError::Csv {
        path: a.input.clone(),
        source,
    };
    let rows = RawReader::new(std::io::BufReader::new(file)).map_err(csv_err)?;
    // A stop repeats another only when its heading is within 2°: a vehicle gives few attitudes.
    let mut detector = PoseDetector::new(DetectorSettings {
        min_separation_deg: 2.0,
        ..DetectorSettings::default()
    });
    // Every magnetometer reading too: where the stops do not go round, readings taken while driving fill in.
    let mut samples = Vec::new();
    for row in rows {
        let sample = row.map_err(csv_err)?.sample();
        samples.push((sample.t_s, sample.mag));
        detector.push(sample);
    }
    detector.finish();
    let (stops, driving) = match a.known_heading_deg {
        Some(_) => (vehicle_poses(&corrector, detector.poses()), 0),
        None => drive_poses(&corrector, detector.poses(), &samples),
    };
    let install_err = |source| SwingError::Install {
        path: a.input.clone(),
        source,
    };
    let (inst, method) = match a.known_heading_deg {
        Some(h) => (
            hard_iron_from_known_heading(&stops, a.reference, h).map_err(install_err)?,
            "known_heading",
        ),
        None => (
            fit_installation(&stops, a.reference).map_err(install_err)?,
            "swing",
        ),
    };
    let card = deviation_card(&inst);
    let section = section(&inst, &card, method);
    if driving > 0 {
        eprintln!(
            "the stops do not go round: {driving} readings taken while driving fill the headings they miss \
             (intensity only; the vertical comes from the {} stops)",
            inst.poses - driving
        );
    }
    let out = module.with_installation(section.clone());
    write_atomic(&a.output, out.to_toml()?.as_bytes())?;
    if a.json {
        let json = card_json(&out.id, &section, &card);
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        print!("{}", summary(&inst, &card, method));
        println!(
            "calibration {} (module and installation) written to {}",
            out.id,
            a.output.display()
        );
    }
    Ok(())
}

/// The result and the deviation card as JSON (`swing --json`, `deviation.json` of `--calibrate --vehicle`).
pub(crate) fn card_json(
    calibration_id: &str,
    section: &InstallationSection,
    card: &DeviationCard,
) -> serde_json::Value {
    serde_json::json!({
        "calibration_id": calibration_id,
        "installation": section,
        "deviation_card": {
            "compass_heading_deg": card.compass_heading_deg,
            "before_deg": card.before_deg,
            "after_deg": card.after_deg,
            "after_sigma_deg": card.after_sigma_deg,
            "coefficients_before_deg": card.coefficients_before,
            "coefficients_before_sigma_deg": card.coefficients_before_sigma,
            "coefficients_after_deg": card.coefficients_after,
            "coefficients_after_sigma_deg": card.coefficients_after_sigma,
            "a_observed": card.a_observed,
        },
    })
}

fn held_key(h: Held) -> &'static str {
    match h {
        Held::HeadingOffset => "heading_offset",
        Held::VerticalSoftIron => "vertical_soft_iron",
    }
}

/// The calibration file's `[installation]` section for an estimate and its card (also the service's automatic
/// re-estimation and `--calibrate --vehicle`).
pub(crate) fn section(
    inst: &Installation,
    card: &DeviationCard,
    method: &str,
) -> InstallationSection {
    let a = inst.soft_iron;
    InstallationSection {
        method: method.to_owned(),
        soft_iron: std::array::from_fn(|r| std::array::from_fn(|c| a[(r, c)])),
        hard_iron_ut: inst.hard_iron_ut.into(),
        held: inst
            .held
            .iter()
            .map(|h| format!("{}: {h}", held_key(*h)))
            .collect(),
        reference_field_ut: inst.reference.field_ut,
        reference_dip_deg: inst.reference.dip_deg,
        poses: inst.poses,
        max_tilt_deg: inst.max_tilt_deg,
        field_rms_ut: inst.field_rms_ut.is_finite().then_some(inst.field_rms_ut),
        chi2_reduced: inst.chi2_reduced.is_finite().then_some(inst.chi2_reduced),
        deviation_before_deg: card.coefficients_before,
        deviation_before_sigma_deg: card.coefficients_before_sigma,
        residual_deviation_sigma_deg: card.after_sigma_deg.iter().fold(0.0, |m, v| m.max(*v)),
    }
}

/// The human-readable result: the layer, what was held, and the deviation card.
pub(crate) fn summary(inst: &Installation, card: &DeviationCard, method: &str) -> String {
    let mut s = String::new();
    let h = inst.hard_iron_ut;
    let _ = writeln!(
        s,
        "installation ({method}) from {} poses (largest tilt {:.1}°), against F = {:.2} µT, dip {:.2}°",
        inst.poses, inst.max_tilt_deg, inst.reference.field_ut, inst.reference.dip_deg
    );
    if inst.field_rms_ut.is_finite() {
        let _ = writeln!(
            s,
            "  residuals: |m| − F RMS {:.3} µT, vertical RMS {:.3} µT, χ²/dof {:.2}",
            inst.field_rms_ut, inst.vertical_rms_ut, inst.chi2_reduced
        );
    }
    let _ = writeln!(
        s,
        "  hard iron {:.2}, {:.2}, {:.2} µT (body x forward, y right, z down)",
        h.x, h.y, h.z
    );
    let a = inst.soft_iron;
    for r in 0..3 {
        let _ = writeln!(
            s,
            "  soft iron row {}: {:.4} {:.4} {:.4}",
            r + 1,
            a[(r, 0)],
            a[(r, 1)],
            a[(r, 2)]
        );
    }
    for held in &inst.held {
        let _ = writeln!(s, "  held: {held}");
    }
    let _ = writeln!(
        s,
        "deviation card (δ = magnetic − compass heading, east positive, level):"
    );
    let _ = writeln!(s, "  compass °   before °   after ° (1σ)");
    for i in 0..card.compass_heading_deg.len() {
        let _ = writeln!(
            s,
            "  {:>9.0}   {:>+8.2}   {:>+6.2} ± {:.2}",
            card.compass_heading_deg[i],
            card.before_deg[i],
            card.after_deg[i],
            card.after_sigma_deg[i]
        );
    }
    let names = ["A", "B", "C", "D", "E"];
    let mut before = String::new();
    let mut after = String::new();
    for (k, name) in names.iter().enumerate() {
        let _ = write!(
            before,
            " {name} {:+.2} ± {:.2}°",
            card.coefficients_before[k], card.coefficients_before_sigma[k]
        );
        let _ = write!(
            after,
            " {name} {:+.2} ± {:.2}°",
            card.coefficients_after[k], card.coefficients_after_sigma[k]
        );
    }
    let _ = writeln!(s, "  before:{before}");
    let _ = writeln!(s, "  after: {after}");
    if !card.a_observed {
        let _ = writeln!(
            s,
            "  A (a constant heading offset, e.g. the module's yaw in the vehicle) is not observable from the \
             field alone: give --known-heading at a surveyed heading to measure it"
        );
    }
    s
}
