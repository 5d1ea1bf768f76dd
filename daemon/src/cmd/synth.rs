//! `compassd synth`: a recording made by the project's truth model (trying compassd without hardware).

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use compassd_model::truth::{MotionScript, MotionSettings, TruthModule};

use super::create;

/// What `compassd synth` writes.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum SynthOutput {
    /// A raw recording of `script`, and the truth per sample when `truth` is given.
    Recording {
        /// The motion.
        script: MotionScript,
        /// Rate and temperature (rate checked at the edge: 0 < rate ≤ 10000 Hz).
        settings: MotionSettings,
        /// Truth CSV to write.
        truth: Option<PathBuf>,
        /// Bolt the module into a simulated vehicle (installation iron from the seed) first.
        vehicle: bool,
    },
    /// The turntable format for `compassd report --turntable`.
    Turntable,
}

/// Options of `compassd synth`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct SynthOptions {
    /// Module file (TOML written by `module_out`); random from `seed` when `None`.
    pub module: Option<PathBuf>,
    /// Seed of the module's random errors, the motion and the noise.
    pub seed: u64,
    /// What to write.
    pub what: SynthOutput,
    /// Raw recording to write.
    pub output: PathBuf,
    /// Where to write the simulated module's parameters (TOML).
    pub module_out: Option<PathBuf>,
}

/// Writes the recording (and the truth and module files asked for).
pub(crate) fn synthesize(a: &SynthOptions) -> anyhow::Result<()> {
    let mut module = match &a.module {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("{}: cannot read", p.display()))?;
            toml::from_str::<TruthModule>(&text)
                .with_context(|| format!("{}: not a module file", p.display()))?
        }
        None => TruthModule::random(a.seed),
    };
    let (script, settings, truth_path) = match &a.what {
        SynthOutput::Turntable => {
            let mut out = create(&a.output)?;
            let n = crate::report::write_turntable_recording(&module, a.seed, &mut out)
                .and_then(|n| out.flush().map(|()| n))
                .with_context(|| format!("{}: cannot write", a.output.display()))?;
            eprintln!("{n} turntable samples written to {}", a.output.display());
            return Ok(());
        }
        SynthOutput::Recording {
            script,
            settings,
            truth,
            vehicle,
        } => {
            if *vehicle {
                let (installed, a, h) =
                    compassd_model::evaluate::vehicle_installation(a.seed, &module);
                eprintln!(
                    "vehicle: hard iron {:.2}, {:.2}, {:.2} µT; soft iron diagonal {:.4}, {:.4}, {:.4}",
                    h.x,
                    h.y,
                    h.z,
                    a[(0, 0)],
                    a[(1, 1)],
                    a[(2, 2)]
                );
                module = installed;
            }
            (script, *settings, truth)
        }
    };
    let mut raw = create(&a.output)?;
    let mut truth = truth_path.as_ref().map(create).transpose()?;
    let n = crate::synth::write_recording(
        &module,
        script,
        settings,
        a.seed,
        &mut raw,
        truth.as_mut().map(|t| t as &mut dyn Write),
    )
    .with_context(|| format!("{}: cannot write", a.output.display()))?;
    raw.flush()?;
    if let Some(t) = truth.as_mut() {
        t.flush()?;
    }
    if let Some(p) = &a.module_out {
        std::fs::write(p, toml::to_string(&module)?)
            .with_context(|| format!("{}: cannot write", p.display()))?;
    }
    eprintln!("{n} samples written to {}", a.output.display());
    Ok(())
}
