//! compassd-sim, the module simulator: a device that behaves like the AMR compass module on a pseudo-terminal.
//!
//! * [`Simulator`] is the device state machine, free of I/O: feed it host bytes with
//!   [`Simulator::handle_bytes`], advance device time with [`Simulator::tick`], send what they return. It
//!   answers the whole command set of `docs/protocol.md`, keeps staged and committed parameter images
//!   (committed ones in a flash file that survives a restart), streams SAMPLE frames from the truth model,
//!   and computes HEADING with the committed parameters only.
//! * [`run_on_pty`] runs it in a tokio task on a pty pair at `speed` × wall time; a host opens
//!   [`SimHandle::device_path`] like any serial port.
//! * [`simulate_command`] is `compassd simulate`.
//! * [`Scenario`] is the TOML description of the module, its motion and the device (see `scenarios/`),
//!   including the [`Faults`] to inject (byte errors, stalls, unplugs, reboots, parameter-write faults,
//!   magnets, temperature ramps), deterministic from the seed and counted in [`FaultCounters`].

mod command;
mod device;
mod faults;
mod flash;
mod gnss;
mod invalid;
mod motion;
mod pty;
mod rates;
mod scenario;
mod seed;
mod travel;
mod truthlog;

#[cfg(test)]
mod fault_tests;
#[cfg(test)]
mod link_tests;
#[cfg(test)]
mod spec_tests;
#[cfg(test)]
mod tests;

use std::path::PathBuf;

pub use command::{simulate_command, SimulateOptions};
pub use device::{DeviceStatus, Simulator};
pub use faults::{
    FaultCounters, FaultRate, Faults, GarbageFault, MagnetFault, PowerLossFault, PowerLossPoint,
    RebootFault, StallFault, UnplugFault, Window,
};
pub use flash::{BootImage, FlashStore};
pub use gnss::{nmea_sentences, run_gnss_link, run_gnss_link_at, run_gnss_link_from, GnssLink};
pub use invalid::InvalidScenario;
pub use pty::{
    check_speed, open_pty_pair, run_on_pty, PtyPair, SimHandle, SimSummary, MAX_PENDING_BYTES,
    MAX_SPEED, TICK,
};
pub use rates::{MAX_RATE_HZ, MIN_RATE_HZ};
pub use scenario::{
    DeviceSettings, ModuleSpec, MotionTiming, Scenario, ScenarioError, TravelKind, TravelSpec,
    VehicleSpec,
};
pub use travel::TravelSource;
pub use truthlog::TRUTH_HEADER;

/// How a simulator is set up.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Module, motion and device description.
    pub scenario: Scenario,
    /// Seed of the stream (motion randomness and noise); the module's own errors come from the scenario.
    pub seed: u64,
    /// Device time runs `speed` times faster than wall time (1 ..= [`MAX_SPEED`]). Only the pty runner
    /// uses it; a [`Simulator`] is ticked with explicit times.
    pub speed: f64,
    /// Flash file for the committed parameters; `None` keeps them in RAM (lost when the simulator stops).
    pub flash_path: Option<PathBuf>,
    /// Truth CSV (see [`TRUTH_HEADER`]); `None` writes none.
    pub truth_path: Option<PathBuf>,
}

impl SimConfig {
    /// A configuration for `scenario` at real time, no files.
    pub fn new(scenario: Scenario, seed: u64) -> Self {
        Self {
            scenario,
            seed,
            speed: 1.0,
            flash_path: None,
            truth_path: None,
        }
    }
}

/// Why the simulator could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The scenario file could not be read.
    #[error("cannot read the scenario file {} (check the path given to --scenario)", path.display())]
    ScenarioRead {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The scenario file is not a valid scenario.
    #[error("invalid scenario {} (see scenarios/README.md for the format)", path.display())]
    ScenarioParse {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: Box<ScenarioError>,
    },
    /// Speed out of range.
    #[error("--speed {0} is not supported: give a factor from 1 to {MAX_SPEED}")]
    InvalidSpeed(f64),
    /// The truth file could not be created.
    #[error("cannot create the truth file {} (check that its directory exists and is writable)", path.display())]
    TruthFile {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// No pseudo-terminal could be opened.
    #[error("cannot open a pseudo-terminal pair (is /dev/ptmx available and devpts mounted?)")]
    Pty(#[source] tokio_serial::Error),
    /// The `--link` symlink to the device could not be made or replaced.
    #[error("cannot create the link {} (choose a writable path for --link)", path.display())]
    Symlink {
        /// The symlink's path.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// `--link` names something that is not a symlink.
    #[error("{} exists and is not a symlink: refusing to replace it (remove it or choose another --link)", .0.display())]
    SymlinkOccupied(PathBuf),
    /// Reading or writing the pty failed.
    #[error("simulator I/O failed")]
    Io(#[from] std::io::Error),
    /// `--gnss-link` with a scenario that does not travel.
    #[error("the scenario has no [travel] table, so there is no GNSS to simulate (use scenarios/drive.toml or scenarios/seaway.toml, or drop --gnss-link)")]
    NoTravel,
    /// The simulator task panicked or was aborted.
    #[error("the simulator task failed")]
    Task(#[source] tokio::task::JoinError),
    /// The simulator stopped while its plug state was awaited.
    #[error("the simulator stopped")]
    Stopped,
}
