//! `compassd synth`: a recording made by the project's truth model (trying compassd without hardware).

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use compassd_truth::drive::{Drive, DriveParams, GnssSettings, Trajectory};
use compassd_truth::seaway::{Seaway, SeawayParams};
use compassd_truth::{MotionScript, MotionSettings, TruthModule};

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
    /// A travelling vehicle (a road drive or a boat in a seaway), with the module bolted in (installation
    /// iron from the seed).
    Travel {
        /// The motion.
        motion: TravelMotion,
        /// Rate and temperature (the move settings do not apply).
        settings: MotionSettings,
        /// Truth CSV to write (with `moving` and the NED velocity).
        truth: Option<PathBuf>,
        /// GNSS recording to write, and how the receiver reports.
        gnss: Option<(PathBuf, GnssSettings)>,
    },
}

/// Which vehicle travels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum TravelMotion {
    /// A road vehicle.
    Drive(DriveParams),
    /// A boat in a seaway.
    Seaway(SeawayParams),
}

impl TravelMotion {
    /// The trajectory drawn from `seed`.
    fn trajectory(&self, seed: u64) -> Trajectory {
        match self {
            Self::Drive(p) => Trajectory::Drive(Drive::new(*p, seed, 0.0)),
            Self::Seaway(p) => Trajectory::Seaway(Seaway::new(*p, seed, 0.0)),
        }
    }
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
            let n = compassd_report::write_turntable_recording(
                crate::synth::turntable_rows(&module, a.seed),
                &mut out,
            )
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
                module = install(a.seed, &module);
            }
            (script, *settings, truth)
        }
        SynthOutput::Travel {
            motion,
            settings,
            truth,
            gnss,
        } => return synthesize_travel(a, module, motion, *settings, truth.as_ref(), gnss.as_ref()),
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

/// The module bolted into a vehicle whose iron is drawn from `seed` (said on stderr).
fn install(seed: u64, module: &TruthModule) -> TruthModule {
    let (installed, a, h) = compassd_truth::evaluate::vehicle_installation(seed, module);
    eprintln!(
        "vehicle: hard iron {:.2}, {:.2}, {:.2} µT; soft iron diagonal {:.4}, {:.4}, {:.4}",
        h.x,
        h.y,
        h.z,
        a[(0, 0)],
        a[(1, 1)],
        a[(2, 2)]
    );
    installed
}

/// `synth --script drive|seaway`: raw, truth and GNSS files of the installed module riding the trajectory.
fn synthesize_travel(
    a: &SynthOptions,
    module: TruthModule,
    motion: &TravelMotion,
    settings: MotionSettings,
    truth_path: Option<&PathBuf>,
    gnss: Option<&(PathBuf, GnssSettings)>,
) -> anyhow::Result<()> {
    let module = install(a.seed, &module);
    let trajectory = motion.trajectory(a.seed);
    let duration_s = trajectory.duration_s();
    let mut raw = create(&a.output)?;
    let mut truth = truth_path.map(create).transpose()?;
    let mut gnss_out = gnss.map(|(p, s)| create(p).map(|f| (f, *s))).transpose()?;
    let (n, fixes) = crate::synth::write_travel_recording(
        &module,
        trajectory,
        settings,
        a.seed,
        &mut raw,
        crate::synth::TravelOutputs {
            truth: truth.as_mut().map(|t| t as &mut dyn Write),
            gnss: gnss_out.as_mut().map(|(f, s)| (f as &mut dyn Write, *s)),
        },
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
    eprintln!(
        "{n} samples ({duration_s:.1} s) written to {}",
        a.output.display()
    );
    if let Some((p, _)) = gnss {
        eprintln!("{fixes} GNSS fixes written to {}", p.display());
    }
    Ok(())
}
