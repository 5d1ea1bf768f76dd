//! compassd: the host daemon and library for an AMR compass module.
//!
//! The binary is a thin `main` over [`cli::run_cli`]; every command is a function here so tests can call it.

pub mod calfile;
pub mod cli;
pub mod csvio;
pub mod offline;
pub mod sim;
pub mod synth;
pub mod report;
