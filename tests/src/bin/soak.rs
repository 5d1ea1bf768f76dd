//! `soak`: compassd against the faulty module simulator for a bounded time (issue 5).
//!
//! ```text
//! cargo run --release -p compassd-tests --bin soak -- --minutes 5 --scenario scenarios/soak.toml [--speed 10] [--seed S]
//! ```
//! Prints the report; exits 1 when a must-be-zero check fails, 2 when the soak could not run.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use compassd_tests::soak::{soak, SoakOptions};

/// Soak test of compassd against the faulty in-process simulator.
#[derive(Debug, Parser)]
#[command(name = "soak")]
struct Args {
    /// Wall time, minutes (split 30 % calibrations, 30 % raw link, 40 % service).
    #[arg(long)]
    minutes: f64,
    /// Scenario file with the [faults] table.
    #[arg(long, default_value = "scenarios/soak.toml")]
    scenario: PathBuf,
    /// Simulator speed: device time runs this many times faster than wall time.
    #[arg(long, default_value_t = 10.0)]
    speed: f64,
    /// Stream seed (default: the scenario's).
    #[arg(long)]
    seed: Option<u64>,
    /// Keep flash, truth and calibration files here (default: a temporary directory).
    #[arg(long)]
    work_dir: Option<PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("soak: cannot start the runtime: {e}");
            return ExitCode::from(2);
        }
    };
    let opts = SoakOptions {
        minutes: args.minutes,
        scenario: args.scenario,
        speed: args.speed,
        seed: args.seed,
        work_dir: args.work_dir,
    };
    match runtime.block_on(soak(&opts)) {
        Ok(report) => {
            println!("{report}");
            if report.passed() {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(1)
            }
        }
        Err(e) => {
            eprintln!("soak: {e}");
            ExitCode::from(2)
        }
    }
}
