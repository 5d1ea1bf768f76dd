//! compassd: the host daemon and library for an AMR compass module.
//!
//! The binary is a thin `main` over [`cli::run_cli`]; every command is a function here so tests can call it.

pub mod calfile;
pub mod calsetup;
pub mod cli;
pub mod cmd;
pub mod csvio;
pub mod live;
pub mod offline;
pub mod rate;
pub mod report;
pub mod serve;
pub mod service;
pub mod synth;
