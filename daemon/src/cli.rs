//! Command-line interface, the only module that knows clap. `main` parses and calls [`run_cli`].
//!
//! Two stages, like ripgrep's low-level and high-level arguments: [`flags`] holds the clap structs, what the
//! user typed; [`options`] turns them into a job with the typed, validated options of [`crate::cmd`] (parsed
//! dates and HID ids, checked ranges, resolved paths), and [`run_cli`] runs it. Nothing below this module sees
//! a clap type.

mod flags;
mod options;

pub use flags::{
    ApplyArgs, ApplyAttitude, CalibrateArgs, Cli, Command, ConfigAction, DeviceArgs, DevicesArgs,
    FieldArgs, LiveArgs, PositionArgs, RecordArgs, ReportArgs, RunArgs, ScoreArgs, Script,
    SimulateArgs, StatusArgs, SwingArgs, SynthArgs, WriteArgs,
};

use crate::cmd;
use options::Job;

/// Runs the command line: converts the arguments into a command's options, then runs it.
pub fn run_cli(cli: Cli) -> anyhow::Result<()> {
    match cli.job()? {
        Job::CalibrateVehicle(opts) => {
            cmd::block_on(cmd::calibrate_vehicle::calibrate_vehicle(opts))
        }
        Job::CalibrateDevice(opts) => cmd::block_on(cmd::calibrate_device::calibrate_device(opts)),
        Job::Simulate(opts, gnss_link) => cmd::block_on(cmd::simulate::simulate(opts, gnss_link)),
        Job::Record(opts) => cmd::block_on(cmd::record::record(opts)),
        Job::Run(opts) => cmd::block_on(cmd::run::run_service(opts)),
        Job::Devices { device, probe_all } => cmd::block_on(async move {
            let settings = cmd::load_settings(&device)?;
            cmd::devices::list_devices(cmd::devices::DevicesOptions {
                probe_all,
                settings,
            })
            .await
        }),
        Job::Status(opts) => cmd::block_on(cmd::status::status(opts)),
        Job::Config(action) => cmd::config::config_command(action),
        Job::Report(opts) => cmd::report::write_report_command(opts),
        Job::Calibrate(opts) => cmd::calibrate::calibrate_file(&opts),
        Job::Swing(opts, json) => cmd::swing::swing(&opts, json),
        Job::Apply(opts) => cmd::apply::apply_file(&opts),
        Job::Score(opts) => cmd::score::score_heading(&opts),
        Job::Synth(opts) => cmd::synth::synthesize(&opts),
        Job::Write(opts) => cmd::block_on(cmd::write::write_calibration(opts)),
    }
}

/// The `compassd` program: logging, the command line, the command, and the exit code
/// [`crate::exit_code::code_for`] assigns to its error. Nothing here fails because stdout or stderr is closed:
/// a reader that went away (`compassd calibrate … | head -1`) ends the command with exit 0, as `head` asked.
pub fn main() -> std::process::ExitCode {
    use clap::Parser as _;
    use std::io::Write as _;
    use std::process::ExitCode;
    crate::logging::init();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        // --help and --version are not errors; a wrong command line is EX_USAGE, not clap's 2.
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() {
                ExitCode::from(crate::exit::USAGE)
            } else {
                ExitCode::SUCCESS
            };
        }
    };
    // `println!` panics on a closed pipe (Rust ignores SIGPIPE, and `unsafe_code` is forbidden, so the default
    // action cannot be restored): that panic is the reader's choice, not a bug, so it is silent and exits 0.
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !is_closed_pipe_panic(info.payload()) {
            default_hook(info);
        }
    }));
    match std::panic::catch_unwind(move || run_cli(cli)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) if is_closed_pipe_error(&e) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            let _ = writeln!(std::io::stderr(), "error: {e:#}");
            ExitCode::from(crate::exit_code::code_for(&e))
        }
        Err(payload) if is_closed_pipe_panic(payload.as_ref()) => ExitCode::SUCCESS,
        Err(payload) => std::panic::resume_unwind(payload),
    }
}

/// The panic of `print!`/`eprint!` on a closed pipe ("failed printing to stdout: Broken pipe (os error 32)").
fn is_closed_pipe_panic(payload: &(dyn std::any::Any + Send)) -> bool {
    let text = payload
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| payload.downcast_ref::<&str>().copied())
        .unwrap_or("");
    text.starts_with("failed printing to std") && text.contains("Broken pipe")
}

/// An error that is a write to a closed pipe: the commands other than `run` write to no socket, so this is
/// their standard output (or error) closed by its reader (`compassd apply … | head`).
fn is_closed_pipe_error(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            || c.downcast_ref::<csv::Error>().is_some_and(|e| {
                matches!(e.kind(), csv::ErrorKind::Io(io) if io.kind() == std::io::ErrorKind::BrokenPipe)
            })
    })
}
