//! Process exit codes, sysexits-style, so scripts and systemd can tell failures apart.
//!
//! | code | name | when |
//! |------|------|------|
//! | 0  | OK | success |
//! | 64 | USAGE | wrong command line |
//! | 65 | DATAERR | bad input data: a bad CSV, a calibration refused, quality gates failed |
//! | 66 | NOINPUT | an input file does not exist |
//! | 69 | UNAVAILABLE | the module is not there, busy, not answering, or incompatible |
//! | 70 | SOFTWARE | anything else (a bug, or an error not classified here) |
//! | 73 | CANTCREAT | an output file or directory cannot be created |
//! | 74 | IOERR | another I/O error |
//! | 77 | NOPERM | permission denied (the port, a file) |
//! | 78 | CONFIG | the configuration file is invalid, or asks for a rate the module does not produce |
//! | 79 | PREVIOUS_IN_FORCE | a write-back failed; the module's previous calibration is in force (verified) |
//! | 80 | UNKNOWN_IN_FORCE | a write-back failed; what the module holds is unknown (it stopped answering, the link lost its replies, or its answers disagree) |
//!
//! 79 and 80 are outside the sysexits range (64–78) on purpose: they are this program's own verdicts, not
//! a reuse of a sysexits meaning. Which error gets which code is [`crate::exit_code::code_for`]'s.

/// Success.
pub const OK: u8 = 0;
/// Wrong command line.
pub const USAGE: u8 = 64;
/// Bad input data (CSV, calibration refused, quality gates).
pub const DATAERR: u8 = 65;
/// An input file does not exist.
pub const NOINPUT: u8 = 66;
/// The module is unavailable (absent, busy, silent, incompatible).
pub const UNAVAILABLE: u8 = 69;
/// Internal or unclassified error.
pub const SOFTWARE: u8 = 70;
/// An output cannot be created.
pub const CANTCREAT: u8 = 73;
/// Another I/O error.
pub const IOERR: u8 = 74;
/// Permission denied.
pub const NOPERM: u8 = 77;
/// Invalid configuration.
pub const CONFIG: u8 = 78;
/// Write-back failed, the previous calibration is in force (verified).
pub const PREVIOUS_IN_FORCE: u8 = 79;
/// Write-back failed, what the module holds is unknown.
pub const UNKNOWN_IN_FORCE: u8 = 80;

/// The table above, for `compassd --help`.
pub const HELP: &str = "\
Exit codes:
  0   success
  64  usage: wrong command line, or a declared mount that the stops contradict
  65  data error: bad CSV, calibration refused, quality gates failed
  66  no input: an input file does not exist
  69  device unavailable: not found, busy, not answering, or incompatible
  70  software error (anything not classified otherwise)
  73  cannot create an output file
  74  other I/O error
  77  permission denied
  78  configuration invalid, or a sample rate the module does not produce
  79  write-back failed: the previous calibration is in force (verified)
  80  write-back failed: unknown what the module holds (run `compassd status --port PORT`)";

/// A wrong command line found after parsing (clap's own errors exit 64 in `main`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct UsageError(pub String);
