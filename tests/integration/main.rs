//! compassd end to end, over the module simulator on a pseudo-terminal (one test binary).
#![allow(clippy::unwrap_used, unreachable_pub)]

mod bad_gnss;
mod calibrate;
mod common;
mod config;
mod control;
mod drive;
mod errors;
mod health;
mod nasty;
mod process;
mod progress;
mod qa_cli;
mod record;
mod scenarios;
mod service;
mod soak;
mod systemd;
mod telemetry;
mod temperature;
mod vehicle;
mod wire;
mod write;
mod writeback;
