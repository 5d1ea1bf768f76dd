//! The `compassd` binary: [`compassd::cli::main`] (the suite runs the same function as its own binary).

fn main() -> std::process::ExitCode {
    compassd::cli::main()
}
