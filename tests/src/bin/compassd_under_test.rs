//! `compassd` itself, built with the suite so the process tests (signals, closed pipes, sd_notify, systemd
//! unit checks) can run it: the `compassd` binary belongs to another package, whose binaries a test of this
//! one cannot name.

fn main() -> std::process::ExitCode {
    compassd::cli::main()
}
