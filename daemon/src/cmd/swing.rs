//! `compassd swing`: prints and writes what `compassd_core::swing` computes — the installation layer, the
//! deviation card before and after, the mount and the heading offset A.

use compassd_core::calsetup::write_atomic;
use compassd_core::swing::{
    mounting_summary, summary, summary_with, HeadingOffsetSource, SwingError, SwingOptions,
};

/// Estimates the installation, prints the deviation card and writes the file (unless a gate failed and
/// `--force` was not given).
pub(crate) fn swing(a: &SwingOptions, json: bool) -> anyhow::Result<()> {
    let outcome = compassd_core::swing::swing(a).map_err(|e| match (e, &a.heading_offset) {
        (SwingError::Gnss(g), HeadingOffsetSource::Gnss(path)) => super::name_gnss_file(g, path),
        (e, _) => e.into(),
    })?;
    for note in &outcome.notes {
        eprintln!("{note}");
    }
    let judged = &outcome.judged;
    let (inst, card, method) = (&judged.installation, &judged.card, outcome.method);
    if !judged.passes() {
        eprintln!(
            "the installation fails its quality gates{}",
            if a.force {
                "; written anyway (--force)"
            } else {
                ""
            }
        );
        if !a.force {
            return Err(SwingError::GatesFailed {
                path: a.input.clone(),
                output: a.output.clone(),
                gates: judged.failed_gates.clone(),
            }
            .into());
        }
    }
    let out = &outcome.file;
    let Some(section) = out.installation.as_ref() else {
        anyhow::bail!("the swing made no installation section (a bug)");
    };
    write_atomic(&a.output, out.to_toml()?.as_bytes())?;
    if json {
        let json = section.card_json(&out.id, card);
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        match &a.heading_offset {
            // The field cannot see A; the course or the hand did (the line below says which).
            HeadingOffsetSource::Gnss(_) => print!(
                "{}",
                summary_with(inst, card, method, "measured from the GNSS course (below)")
            ),
            HeadingOffsetSource::ByHand(_) => {
                print!(
                    "{}",
                    summary_with(inst, card, method, "given by hand (below)")
                );
            }
            HeadingOffsetSource::Unknown => print!("{}", summary(inst, card, method)),
        }
        print!("{}", mounting_summary(section));
        println!(
            "calibration {} (module and installation) written to {}",
            out.id,
            a.output.display()
        );
    }
    Ok(())
}
