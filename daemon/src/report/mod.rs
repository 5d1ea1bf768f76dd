//! The calibration report (in progress).
