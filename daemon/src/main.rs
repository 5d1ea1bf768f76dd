//! The `compassd` binary: parse the command line, run it, report errors with their causes and exit with the
//! code `compassd::exit` assigns them.

use std::io::IsTerminal;

use clap::Parser;

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "warn,compassd=info".into()),
        )
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr)
        .init();
    let cli = match compassd::cli::Cli::try_parse() {
        Ok(cli) => cli,
        // --help and --version are not errors; a wrong command line is EX_USAGE, not clap's 2.
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() {
                std::process::ExitCode::from(compassd::exit::USAGE)
            } else {
                std::process::ExitCode::SUCCESS
            };
        }
    };
    match compassd::cli::run_cli(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::from(compassd::exit::code_for(&e))
        }
    }
}
