//! The attitude of a moving vehicle from an accelerometer and a magnetometer, aided by GNSS velocity when there
//! is one: heading, pitch and roll, each with a 1σ and a quality state. Sans-IO: samples and fixes in, with
//! their times; no clock.
//!
//! # Why an estimator at all
//! The plain tilt compensation ([`crate::heading::attitude`]) takes the accelerometer's direction for "down".
//! A vehicle that accelerates by `a` reads a tilt of `a/g` radians, which becomes `a/g · tan(dip)` of heading
//! error (about 1.7° per 0.1 g at 60° dip). There is no gyro, so the attitude cannot be carried through a
//! manoeuvre by integrating rates; what can be done is to know the acceleration (from GNSS) or to notice it
//! and hold the tilt (without GNSS).
//!
//! # The design: an error-state Kalman filter on the tilt, with the GNSS velocity as the second vector
//! The heading needs only the direction "down" in body axes; given down and the field, the attitude follows
//! by the two-vector (TRIAD) construction, as in [`crate::heading::attitude`]. So the filter estimates
//! down and what moves it, and computes the heading from each sample's field with that down:
//!
//! * `d̂` — the down unit vector in body axes (the road's slope and the vehicle's trim); its error is a
//!   2-vector `δ` in the tangent plane (basis `e₁, e₂`, `e₁` along the body x axis projected, `e₂ = d̂ × e₁`);
//!   a random walk, faster while moving than at rest, plus the road's curvature over the way travelled.
//! * `K` — 2×2 compliance: the body's pitch and roll with the vehicle's horizontal acceleration (a
//!   suspension), `δ_body = K · lp(a_t)`, low-passed with time constant
//!   [`AttitudeSettings::compliance_time_constant_s`]. `a_t` is the tangent specific force less gravity's share
//!   of the body's tilt `K·lp`, and, GNSS-aided, across the direction of travel the centripetal acceleration
//!   (speed × the heading's rate): the accelerometer's sideways force also holds `g·δ` of the road down's own
//!   error, and `K` fed with it learnt to follow the accelerometer's roll (see `Kinematics`). A general 2×2 so
//!   that a module turned in the vehicle needs no declared mount.
//! * `ψ₀` — the angle from the magnetometer's north to the GNSS's (true) north: declination plus the
//!   module's yaw in the vehicle. Only the acceleration matching uses it; the heading served stays the
//!   magnetometer's (the installation layer owns a yaw offset).
//! * `v` — the horizontal velocity (north, east), integrated from the specific force rotated to the level
//!   frame, `v̇ = (C_nb(d, m) · f)_horizontal` (gravity has no horizontal component), and measured by GNSS.
//! * `τ` — the constant offset between the GNSS's validity times and the samples' clock: a fix stamped `t`
//!   is the velocity at sample time `t + τ`. Observable whenever the acceleration changes; its prior is
//!   `0 ± 0.15 s`, bounded by [`AttitudeSettings::max_time_offset_s`].
//! * `μ` — the elevation of the velocity out of the body's xy plane (the module's pitch in the vehicle and
//!   the vehicle's trim, along the direction of travel), prior `0 ± 3°`.
//! * `κ` — the road's curvature: the rate of `d̂` along the way, rad/m in the tangent basis (`δ̇ = κ·|v|`), a
//!   first-order Gauss-Markov process along the way (1σ 0.05°/m, correlation 20 m), driven only in the
//!   slope along the direction of travel (the climb's; the bank's changes are not modelled). A road's slope is
//!   spatial: its rate scales with the speed, and where it changes steadily (a crest, a sag) a random walk on
//!   `d̂` lags it and under-predicts it (the climb's guard then took the road's own slope for a boat's waves,
//!   and the 1σ was too small). It moves `d̂` only where the climb says the vehicle moves along its floor
//!   (a climb used within the last second, its excess below the guard's bound); elsewhere (a boat, a
//!   receiver without climb, below 3 m/s, without GNSS) it is forgotten and `d̂` is the random walk alone.
//! * `r` — the GNSS antenna's offset from the module (body axes), when it is not declared: constant, prior
//!   `0 ± 2 m` per axis. Declared ([`AttitudeSettings::antenna_m`] `Some`, zero too), it is taken as given and its
//!   states stay out of every update: a tape measure is better than what the fixes tell (on the truth
//!   model's yard the estimate's 1σ after 4 min is 3 cm in x and y but 0.3 m in z, and on its roads, with
//!   slow yaw rates, `r_x` ends 0.7-1.0 m from the truth with a 1σ of 0.15 m).
//!
//! The 16 error states `[δ₁, δ₂, K₁₁, K₁₂, K₂₁, K₂₂, ψ₀, v_N, v_E, τ, μ, κ₁, κ₂, r_x, r_y, r_z]` are
//! propagated at every sample with the Jacobian of `v̇` (a tilt error `δ` becomes `g·δ` of horizontal
//! acceleration and velocity drift: that is how the GNSS velocity observes the tilt) and corrected by every
//! fix, with a χ² gate (99.9 %).
//!
//! A fix with a climb, above 3 m/s, also measures the road's slope along the direction of
//! travel directly: a wheeled vehicle moves along its own floor, so the velocity's angle above the level
//! plane, `atan2(climb, speed)`, is `−asin(d̂ · ŵ)` with `ŵ` the velocity's direction in body axes (azimuth
//! from the track, the heading and `ψ₀`; elevation `μ`). Without it the slope is seen only through the
//! integral of the velocity error, about a second late: on a road whose slope changes (wavelengths of 80-400 m
//! at 25 m/s) that lag was most of the heading error's tail. `d̂` here is the road's down, without the
//! compliance (the body pitches against the road; the velocity does not). Its noise is the velocity's 1σ over
//! the speed; the χ² gate (99.9 %) refuses a climb that disagrees (a boat's pitch in waves is not the slope
//! of its track).
//! A fix is the GNSS antenna's velocity: the module's plus `ω × r`, `r` = [`AttitudeSettings::antenna_m`] (a roof
//! antenna 1.2 m behind the module is 1.3 m/s off the module's velocity at a yard's 60°/s). `ω` is the heading's
//! rate about down and the tilt's rate (compliance and road), by central differences over the samples around
//! the fix (the filter runs behind, so those after it are buffered); the prediction's Jacobian in `δ`, `K`,
//! `ψ₀` and (estimated) `r` enters the fix's update, and the climb is taken at the module (its angle's
//! derivative in `r` in the climb's update). `ω × r` is linear in `r`: a turn observes `r_x` and `r_y`, the
//! body's roll and pitch rates `r_z`. While `r` is uncertain the fixes constrain the tilt less, so the tilt's
//! covariance (and the heading's 1σ) carries what the offset does not yet explain; where nothing observes it
//! (a straight drive) it stays near its prior with a 1σ that says so. The module's own offset from the
//! vehicle's turning centre needs nothing: its specific force is integrated as it is, and nothing assumes its
//! velocity along the body's x axis (the climb's direction of travel is the track's).
//!
//! This was chosen over a two-vector solution with smoothed references because the velocity is measured
//! directly (no differentiation of a noisy GNSS velocity), the time offset and the compliance enter as states
//! with their own uncertainty, and the same filter carries the tilt through an outage with a 1σ that grows.
//!
//! # Delay
//! The filter runs [`AttitudeSettings::lag_s`] behind the newest sample, so that every fix (late by the
//! receiver's latency and the time offset) is applied at its own time. The heading of the newest sample uses
//! the lagged `d̂` and `K` with the newest sample's specific force and field: no sample is delayed; the lag
//! only adds its process noise to the 1σ (and the curvature's uncertainty over the lag's distance). While
//! GNSS-aided and moving, the filter's `d̂` is carried over the lag (the road's slope changes during the lag:
//! at 20-25 m/s on 80-400 m wavelengths, by up to a degree): by the curvature over the lag's distance on the
//! floor, else at its own rate of the last second. The served `d̂` follows that at most 5°/s (a correction after an
//! outage turns the heading smoothly; a fix's small correction passes at once), the served `K` with a 0.3 s
//! time constant.
//!
//! # At sea
//! A hull in a seaway (declared, or detected: see [`VehicleModel`]) rolls by the waves faster than the road
//! model's random walk follows. There the marine filter ([`marine`]) serves while there are fixes: the
//! accelerometer less the module's acceleration, the antenna's from the velocity fixes predicted to the newest
//! sample, less the lever arm's to the antenna ([`AttitudeSettings::antenna_m`]); without a fix, the plain
//! tilt compensation.
//!
//! # Without GNSS
//! Without a fix for [`AttitudeSettings::gnss_timeout_s`], the velocity is dropped and the tilt is corrected
//! only by the pseudo-measurement "no horizontal acceleration" on 0.1 s blocks that look unaccelerated:
//! `| |f| − g |`, the heading rate, the rate of the accelerometer's direction and (when the dip is known) the
//! dip all small. A block that looks accelerated is not used: the tilt is carried as it was, its 1σ growing
//! by the random walk, and the heading follows the field with the carried tilt (never a jump: the output is
//! continuous in the state). Quiet blocks of a vehicle cruising still hide a small steady acceleration; their
//! measurement noise (0.25 m/s²) says so. They do not move the compliance `K`: without a velocity to tell
//! the body's tilt from the acceleration, a `K` learnt from them tilted the served down with the specific
//! force, i.e. served the acceleration as tilt. A steady acceleration passes the quiet tests (`| |f| − g |`
//! is of second order), so its onset is watched for: the accelerometer leaving the tilt while the field stays
//! put in body axes is no rotation (a rotation about any horizontal axis turns the field at least `sin(dip)`
//! as far), and the tilt is held until the accelerometer agrees with it again, the field's elevation says
//! the body did rotate, the vehicle stops, or 20 s pass.

use std::collections::VecDeque;

use nalgebra::{Matrix2, SMatrix, SVector, Vector2, Vector3};
use thiserror::Error;

use crate::gnss::GnssFix;
use crate::heading::wrap_360;

/// Number of error states.
const N: usize = 16;
const I_D1: usize = 0;
const I_K: usize = 2;
const I_PSI: usize = 6;
const I_V: usize = 7;
const I_TAU: usize = 9;
const I_MU: usize = 10;
const I_W: usize = 11;
const I_R: usize = 13;

type Mat = SMatrix<f64, N, N>;
type VecN = SVector<f64, N>;

/// χ² with 2 degrees of freedom at 99.9 %.
const CHI2_2_999: f64 = 13.8155;
/// χ² with 1 degree of freedom at 99.9 %.
const CHI2_1_999: f64 = 10.828;
/// Below this horizontal speed the climb angle is not used (its noise grows as 1/speed), m/s.
const CLIMB_MIN_SPEED_MPS: f64 = 3.0;
/// Time over which the climb's innovations are averaged to find noise beyond the predicted, seconds.
const CLIMB_EXCESS_TIME_S: f64 = 5.0;
/// Above this RMS excess of the climb's innovations the vehicle does not move along its floor (a wheeled
/// vehicle's bumps and heave are far smaller), radians.
const CLIMB_EXCESS_MAX_RAD: f64 = 1.0 * std::f64::consts::PI / 180.0;
/// Prior 1σ of `μ`, the velocity's elevation out of the body's xy plane (mount pitch and trim), radians.
const MU_PRIOR_RAD: f64 = 0.05;
/// χ² with 2 degrees of freedom at 99 % (the pseudo-measurement's gate: a doubtful block is not used).
const CHI2_2_99: f64 = 9.2103;
/// Time constant with which the served compliance follows the filter's, seconds.
const OUTPUT_TIME_CONSTANT_S: f64 = 0.3;
/// The span over which the filter's down gives the rate that carries it over the lag, seconds (0.5 s: noisier,
/// measured 0.768° against 0.744° moving RMS on the truth model's drives, seeds 1-12; 1.5 s: 0.749°).
const D_RATE_SPAN_S: f64 = 1.0;
/// The fastest the served down follows the filter's, degrees per second.
const OUTPUT_MAX_TILT_RATE_DEG_S: f64 = 5.0;
/// Stationary 1σ of the road's curvature `κ` (the rate of its slope along the way), degrees per metre: a
/// slope of 3° over a quarter wavelength of 20-100 m changes by 0.03-0.15°/m.
const CURVATURE_SIGMA_DEG_PER_M: f64 = 0.05;
/// Correlation length of the road's curvature (first-order Gauss-Markov along the way), metres. Measured on
/// the truth model's drives, seeds 1-12 (moving RMS): 12 m 0.737°, 18 m 0.719°, 25 m 0.723°, 50 m 0.739°,
/// 100 m 0.762°; 1σ 0.04°/m 0.721°, 0.06°/m 0.725° (at 18 m).
const CURVATURE_LENGTH_M: f64 = 20.0;
/// The curvature moves the down only while the climb was used this recently (a fix with a climb above
/// CLIMB_MIN_SPEED_MPS and a small excess: the vehicle moves along its floor), seconds.
const CLIMB_RECENT_S: f64 = 1.0;
/// Half the span of the central differences that give the body's rates for the antenna's lever arm, seconds
/// (the filter runs behind the newest sample, so the samples after a fix's time are at hand). Measured on the
/// truth model's yard with the antenna 1.2 m behind and 1 m above the module, the module at the rear axle
/// (seeds 1-6, GNSS 5 Hz, moving RMS): 0.05 s
/// 0.41°, 0.1 s 0.39°, 0.15 s 0.31°, 0.2 s 0.30°, 0.3 s 0.30° (the heading's noise over a short span); on
/// its road 0.71-0.78° without a trend.
const LEVER_RATE_HALF_SPAN_S: f64 = 0.2;
/// Length of a detector block, seconds.
const BLOCK_S: f64 = 0.1;
/// The pseudo-measurement's noise on a quiet block while moving (a steady acceleration hides in it), m/s².
const QUIET_SIGMA_MPS2: f64 = 0.25;
/// An acceleration's onset: a block's horizontal specific force at the state above [`HOLD_RELEASE_MPS2`]
/// while the field has turned by less than this fraction of the accelerometer's angle from the state's down
/// since the last block that agreed (a rotation about a horizontal axis turns it at least `sin(dip)` as far).
const ONSET_FIELD_FRACTION: f64 = 0.3;
/// A block agrees with the tilt, and a held tilt is released, below this horizontal specific force at the
/// state, m/s².
const HOLD_RELEASE_MPS2: f64 = 0.25;
/// ... or when the field's elevation from the plane normal to the held down has changed by this, degrees.
const HOLD_RELEASE_ELEVATION_DEG: f64 = 1.5;
/// ... and the accelerometer's angle from the held tilt is at most this many times that rotation (a
/// rotation about an axis near the field's horizontal direction hides from the elevation: twice allows 60°).
const HOLD_EXPLAINED_FACTOR: f64 = 2.0;
/// A hold's tail (see `take_block`) lasts at most this long after the release, seconds.
const HOLD_TAIL_S: f64 = 5.0;
/// ... and ends once a run of still blocks has lasted this long (a stop), seconds.
const TAIL_STOP_S: f64 = 0.5;
/// ... or after this long (a land vehicle's acceleration does not last longer), seconds.
const HOLD_MAX_S: f64 = 20.0;
/// Blocks the detector's rates span.
const HISTORY_BLOCKS: usize = 5;
/// Fixes rejected in a row after which the velocity is re-initialised from the fix.
const REJECTS_BEFORE_RESET: u32 = 5;
/// A gap in the samples longer than this drops the velocity (it was not integrated).
const MAX_SAMPLE_GAP_S: f64 = 0.5;
/// The newest samples over which the output sees a stop, seconds (two halves: the rates compare them).
const STILL_WINDOW_S: f64 = 0.4;
/// The newest samples over which the output sees a stop sooner, seconds: the specific force's magnitude and
/// spread as over [`STILL_WINDOW_S`], and instead of the accelerometer's and the field's own rates (a body
/// settling on its suspension after a braking turns both for half a second) the dip's and the tilt-compensated
/// heading's, which a rotation at rest leaves still and a specific force turning against the field does not.
const STILL_SHORT_WINDOW_S: f64 = 0.2;
/// The sd of `|f|` below which the short window judges a stop, m/s² (its rates' noise from 0.1 s halves at
/// 50 Hz: about 1.5°/s for the dip, twice that for the heading).
const STILL_SHORT_MAX_SD_MPS2: f64 = 0.04;
/// The dip's rate over [`STILL_SHORT_WINDOW_S`] at a stop below this, degrees per second.
const STILL_SHORT_MAX_DIP_RATE_DEG_S: f64 = 4.0;
/// The tilt-compensated heading's rate over [`STILL_SHORT_WINDOW_S`] at a stop below this, degrees per second.
const STILL_SHORT_MAX_HEADING_RATE_DEG_S: f64 = 8.0;
/// A stop's specific force: `| |mean f| − g |` below this, m/s².
const STILL_MAX_FORCE_ERR_MPS2: f64 = 0.05;
/// A stop's vibration: the sd of `|f|` below this without GNSS (an idling engine; a rolling vehicle shakes
/// more), m/s². With a GNSS speed that agrees, [`STILL_MAX_SD_GNSS_MPS2`].
const STILL_MAX_SD_MPS2: f64 = 0.08;
/// The sd of `|f|` tolerated at a stop that the GNSS speed confirms, m/s².
const STILL_MAX_SD_GNSS_MPS2: f64 = 0.3;
/// A stop's accelerometer direction changes slower than this (the suspension settling), degrees per second.
const STILL_MAX_TILT_RATE_DEG_S: f64 = 1.5;
/// A stop's field direction changes slower than this (no turn), degrees per second.
const STILL_MAX_FIELD_RATE_DEG_S: f64 = 1.0;
/// A GNSS speed that agrees with a stop: below this, m/s, plus what braking at [`STOP_DECEL_MPS2`] removes
/// since the fix.
const STILL_MAX_GNSS_SPEED_MPS: f64 = 0.3;
/// The hardest braking assumed when a fix's speed is judged against a stop after it, m/s².
const STOP_DECEL_MPS2: f64 = 4.0;
/// A stop counts once the window has shown it this long (a braking's end can pass the tests for a sample or
/// two), seconds.
const STOP_CONFIRM_S: f64 = 0.1;
/// The output keeps a stop's own down at most this long when the filter takes no still block of it, s.
const STOP_HOLD_MAX_S: f64 = 5.0;
/// At a stop the served down turns to the accelerometer's this fast at most, degrees per second: a tenth of a
/// second for the 5-10° of tilt a fast turn carries without GNSS (it was 30°/s: the stop's heading was the
/// turn's for a third of a second more).
const STILL_MAX_TILT_RATE_OUT_DEG_S: f64 = 100.0;
/// The compliance's share of the served down fades out at a stop and in after it over this time, seconds.
const STOP_FADE_S: f64 = 0.2;
/// A stop's horizontal acceleration that the window's tests cannot see (a braking's last creep), 1σ, m/s²,
/// as the stop is first seen; it fades out as the window moves past the stop's first [`STILL_WINDOW_S`]
/// (see [`AttitudeEstimator::rest_tilt_cov`]).
const STOP_HIDDEN_ACCEL_MPS2: f64 = 0.02;
/// Time constant of the velocity innovations' normalised square's running mean (the hull detector), s.
const NIS_TIME_S: f64 = 5.0;
/// Above this running mean of the velocity fixes' normalised innovation square (2 degrees of freedom: 2 when
/// the model holds) the road model does not hold: a hull in a seaway. Measured on the truth model: see the
/// README's "Heading in motion".
const SEAWAY_NIS_ON: f64 = 12.0;
/// The velocity fixes' NIS's expected mean where the road model holds (its 2 degrees of freedom): above it
/// an undecided swing with GNSS is served by the seaway path ([`AttitudeEstimator::undecided_swing_aided`]).
const ROAD_FIT_NIS: f64 = 2.0;
/// How many fixes the road model's estimate of the receiver's noise averages ([`AttitudeEstimator::fix_noise_var`]).
const FIX_NOISE_FIXES: u32 = 20;
/// Still blocks must run this long to be a stop that ends a seaway (a hull at sea looks still for a block or
/// two at the turn of a wave; a vehicle's stop lasts seconds), s.
const SEAWAY_STOP_S: f64 = 1.0;
/// A seaway is not detected within this time of a stop, s.
const SEAWAY_NO_STOP_S: f64 = 30.0;
/// The fixes' innovations say a seaway only if the down swung as a hull's does ([`swell::Swell::swinging`])
/// within this time (a few wave periods: a sea's swing pauses in a lull), s.
const SEAWAY_WAVE_RECENT_S: f64 = 30.0;
/// Above this RMS excess of the climb's innovations (see [`CLIMB_EXCESS_MAX_RAD`]; measured 5-19° in the
/// truth model's seaway, below 0.6° on its roads) the vehicle is a hull in a seaway, radians.
const SEAWAY_CLIMB_EXCESS_RAD: f64 = 3.0 * std::f64::consts::PI / 180.0;
/// Without GNSS, moving: the horizontal acceleration that the accelerometer cannot tell from a slope (the
/// quiet blocks admit up to 1.7 m/s² of it, `| |f| − g |` being of second order), 1σ, m/s².
const UNAIDED_HIDDEN_ACCEL_MPS2: f64 = 0.6;
/// The time after a stop over which that acceleration's share of the tilt's variance builds up, seconds.
const UNAIDED_HIDDEN_RAMP_S: f64 = 30.0;
/// Time over which the served down turns from the road model's to the accelerometer's when a seaway is
/// detected (no jump of the heading), seconds.
const SEAWAY_BLEND_S: f64 = 2.0;
/// The same when a swing serves the plain tilt compensation before the vehicle's kind is known
/// ([`AttitudeEstimator::undecided_swing`]), seconds: the road model without a velocity has then carried its
/// tilt through the first seconds of waves (truth-model seaway seed 29: 38° off at 5 s, its 1σ 9°), and what
/// is faded in is that error (seeds 21-30 without GNSS, 2 s: 3.456°, 0.5 s: see docs/estimator.md).
const UNDECIDED_BLEND_S: f64 = 0.5;
/// The plain tilt compensation's weight in the undecided mix ([`AttitudeEstimator::undecided_mix`], measuring
/// only): the road model and the hull's are equally likely.
const UNDECIDED_MIX_W: f64 = 0.5;
/// Time constant of the specific force's low-pass in that mix, s.
const UNDECIDED_MIX_LP_S: f64 = 0.05;
/// Time constant of the accelerometer's mean direction in a seaway (the waves average out), s.
const SEAWAY_MEAN_TIME_S: f64 = 10.0;
/// The marine model takes a fix this long after its stamp (see [`AttitudeEstimator::feed_marine`]), s.
/// Shorter predicts less far (measured on the truth model's seaway, GNSS 5 Hz arriving 0.2 s after the stamp,
/// tuning seeds 1-6: on arrival 1.738°, 0.3 s 1.857°, 0.5 s (the road filter's lag) 2.036° moving RMS).
const MARINE_HOLD_S: f64 = 0.3;
/// How many of the newest fixes' stamps are kept to tell a repeat (a fix may arrive after a later one).
const RECENT_FIX_STAMPS: usize = 32;
/// The marine model retrodicts a fix due up to this long before the newest sample (see
/// [`marine::Retrodicted`]): with the hold, a fix up to [`MARINE_FIX_TIMEOUT_S`] late is taken at its stamp; a
/// later one could not have served a sample anyway. Seconds.
const MARINE_RETRODICT_S: f64 = MARINE_FIX_TIMEOUT_S - MARINE_HOLD_S;

/// [`MARINE_HOLD_S`], or under test `ATT_MARINE_HOLD`.
fn marine_hold_s() -> f64 {
    #[cfg(test)]
    if let Some(v) = std::env::var("ATT_MARINE_HOLD")
        .ok()
        .and_then(|v| v.parse().ok())
    {
        return v;
    }
    MARINE_HOLD_S
}
/// Prior 1σ of `ψ₀` when the declination is known (the module's yaw in the vehicle left), and when not, degrees.
const PSI_PRIOR_KNOWN_DEG: f64 = 5.0;
const PSI_PRIOR_UNKNOWN_DEG: f64 = 30.0;
/// Prior 1σ per axis of the GNSS antenna's offset from the module when it is not declared
/// ([`AttitudeSettings::antenna_m`] `None`), m: a car's roof antenna is within 1-3 m of a module on its floor.
const ANTENNA_PRIOR_SIGMA_M: f64 = 2.0;
/// In a seaway the marine model ([`marine`]) serves while the newest fix's validity time is at most this far
/// behind the sample (half a wave period at the shortest: a prediction further ahead loses the phase), s.
const MARINE_FIX_TIMEOUT_S: f64 = 1.5;

/// Settings of the estimator; [`AttitudeSettings::road_vehicle`] gives the defaults.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeSettings {
    /// Local gravity, m/s² (the accelerometer's calibrated magnitude).
    pub gravity_mps2: f64,
    /// The local field's dip, degrees, when known (the calibration's): used by the dynamic detector and, with
    /// [`AttitudeSettings::field_ut`], by the heading's 1σ for a disturbed field ([`disturbance_heading_sigma_rad`]).
    pub dip_deg: Option<f64>,
    /// The local field's magnitude in the samples' unit, when known (the calibration's or the installation's
    /// reference, µT; 1 for a calibration in relative units): a sample whose `|m|` or dip departs from it
    /// beyond their noise widens the heading's 1σ ([`disturbance_heading_sigma_rad`]).
    pub field_ut: Option<f64>,
    /// Magnetic declination, degrees east, when known: the prior of `ψ₀` (else `0 ± 30°`).
    pub declination_deg: Option<f64>,
    /// How far the filter runs behind the newest sample, seconds (≥ the GNSS latency plus the time offset).
    pub lag_s: f64,
    /// 1σ of a GNSS velocity component, m/s.
    pub gnss_velocity_sigma_mps: f64,
    /// Without a fix for this long (filter time), the estimator runs unaided, seconds.
    pub gnss_timeout_s: f64,
    /// The largest |time offset| between GNSS and samples that is estimated, seconds.
    pub max_time_offset_s: f64,
    /// Random walk of the tilt while moving, degrees per √s.
    pub tilt_walk_moving_deg_per_sqrt_s: f64,
    /// Random walk of the tilt at rest, degrees per √s.
    pub tilt_walk_still_deg_per_sqrt_s: f64,
    /// Time constant of the specific force's low-pass for the compliance, seconds.
    pub compliance_time_constant_s: f64,
    /// Density of the unmodelled horizontal acceleration error (vibration, scale errors), m/s² per √Hz.
    pub accel_noise_mps2_per_sqrt_hz: f64,
    /// The heading's own 1σ from the calibration and the field (added in quadrature), degrees.
    pub base_heading_sigma_deg: f64,
    /// Which motion model serves: detected from the road model's innovations, or declared.
    pub vehicle: VehicleModel,
    /// Where the GNSS antenna is from the module, in the samples' axes (the vehicle's after the installation
    /// correction: x forward, y starboard, z down), m. The receiver reports the antenna's velocity, which is
    /// the module's plus `ω × r` in a turn or a roll. `None`: not declared; the offset is then estimated online
    /// from the fixes (prior `0 ± 2 m` per axis; [`AttitudeEstimator::antenna_m`]). A declared offset is taken
    /// as it is, zero (the antenna at the module) too.
    pub antenna_m: Option<Vector3<f64>>,
}

/// Which motion model serves the heading.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum VehicleModel {
    /// The road model, until the velocity fixes' innovations (or, without GNSS, the swing) say a hull in a
    /// seaway (then the seaway model, [`AttitudeQuality::SeawayGnss`] or [`AttitudeQuality::Seaway`], until
    /// a stop).
    #[default]
    Auto,
    /// The road model always.
    Land,
    /// A boat: the seaway model always (`installation.vehicle = "boat"`): the marine filter while there are
    /// fixes ([`marine`]), else the plain tilt compensation.
    Boat,
}

impl AttitudeSettings {
    /// Defaults for a road vehicle (also sound for a boat).
    pub fn road_vehicle(gravity_mps2: f64) -> Self {
        Self {
            gravity_mps2,
            dip_deg: None,
            field_ut: None,
            declination_deg: None,
            lag_s: 0.5,
            gnss_velocity_sigma_mps: 0.08,
            gnss_timeout_s: 2.5,
            max_time_offset_s: 0.5,
            tilt_walk_moving_deg_per_sqrt_s: 0.5,
            tilt_walk_still_deg_per_sqrt_s: 0.02,
            compliance_time_constant_s: 0.3,
            accel_noise_mps2_per_sqrt_hz: 0.1,
            base_heading_sigma_deg: 0.2,
            vehicle: VehicleModel::Auto,
            antenna_m: None,
        }
    }

    fn check(&self) -> Result<(), AttitudeError> {
        let positive = [
            ("gravity_mps2", self.gravity_mps2),
            ("gnss_velocity_sigma_mps", self.gnss_velocity_sigma_mps),
            ("gnss_timeout_s", self.gnss_timeout_s),
            (
                "compliance_time_constant_s",
                self.compliance_time_constant_s,
            ),
            (
                "accel_noise_mps2_per_sqrt_hz",
                self.accel_noise_mps2_per_sqrt_hz,
            ),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(AttitudeError::Setting { name });
            }
        }
        if self.field_ut.is_some_and(|f| !(f.is_finite() && f > 0.0)) {
            return Err(AttitudeError::Setting { name: "field_ut" });
        }
        let non_negative = [
            ("lag_s", self.lag_s),
            ("max_time_offset_s", self.max_time_offset_s),
            (
                "tilt_walk_moving_deg_per_sqrt_s",
                self.tilt_walk_moving_deg_per_sqrt_s,
            ),
            (
                "tilt_walk_still_deg_per_sqrt_s",
                self.tilt_walk_still_deg_per_sqrt_s,
            ),
            ("base_heading_sigma_deg", self.base_heading_sigma_deg),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(AttitudeError::Setting { name });
            }
        }
        if self
            .antenna_m
            .is_some_and(|r| !r.iter().all(|x| x.is_finite() && x.abs() <= 100.0))
        {
            return Err(AttitudeError::Setting {
                name: "antenna_m (each component finite, within ±100 m)",
            });
        }
        if self.max_time_offset_s > self.lag_s {
            return Err(AttitudeError::Setting {
                name: "max_time_offset_s (must not exceed lag_s)",
            });
        }
        Ok(())
    }
}

/// What the estimator cannot do with its input.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum AttitudeError {
    /// A setting is out of range.
    #[error("attitude estimator setting `{name}` is not a finite number in range")]
    Setting {
        /// The setting.
        name: &'static str,
    },
    /// A sample has a non-finite or zero vector.
    #[error(
        "the sample at t = {t_s} s has a non-finite or zero accelerometer or magnetometer vector"
    )]
    NotFinite {
        /// The sample's time.
        t_s: f64,
    },
    /// Samples must come in time order.
    #[error("the sample at t = {t_s} s does not come after the previous one at {previous_s} s")]
    TimeOrder {
        /// This sample's time.
        t_s: f64,
        /// The previous sample's time.
        previous_s: f64,
    },
    /// The field is along gravity: there is no heading.
    #[error("the field is parallel to gravity at t = {t_s} s: heading is undefined")]
    NoHeading {
        /// The sample's time.
        t_s: f64,
    },
}

/// One sample: corrected vectors in body axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeSample {
    /// Time, seconds (the clock the fixes are stamped on).
    pub t_s: f64,
    /// Specific force, m/s² (level and still: `(0, 0, −g)`).
    pub accel_mps2: Vector3<f64>,
    /// Field, any unit (only its direction is used).
    pub field: Vector3<f64>,
}

/// How the heading is being made.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AttitudeQuality {
    /// The first second: the tilt is the accelerometer's, not yet filtered.
    Initialising,
    /// At rest: the tilt is the accelerometer's, averaged.
    Still,
    /// Moving, GNSS velocity removes the acceleration.
    GnssAided,
    /// Moving without GNSS, the accelerometer looks unaccelerated: the tilt follows it, slowly.
    Unaided,
    /// Moving without GNSS and accelerating: the tilt is carried, its 1σ growing.
    Carried,
    /// A boat in a seaway (declared, or the road model's innovations say so) without GNSS: the plain tilt
    /// compensation, its 1σ from the accelerometer's spread about its mean direction.
    Seaway,
    /// A boat in a seaway with GNSS velocity: the accelerometer less the module's acceleration from the
    /// fixes (the waves' orbits and the antenna's lever arm, [`marine`]).
    SeawayGnss,
    /// On the road model, the GNSS course on straights persistently disagrees with the served heading beyond
    /// what the heading offset A can be (a module mounted otherwise than declared): the heading's 1σ covers
    /// the disagreement (`model/src/attitude/course.rs`).
    CourseMismatch,
    /// Moving, the GNSS's time does not fit the motion (a clock step of seconds, not a latency): its fixes
    /// are refused and the heading is the no-GNSS one (`model/src/attitude/timefit.rs`).
    GnssTimeMisfit,
}

impl AttitudeQuality {
    /// The name used in the outputs.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Initialising => "initialising",
            Self::Still => "still",
            Self::GnssAided => "gnss_aided",
            Self::Unaided => "unaided",
            Self::Carried => "carried",
            Self::Seaway => "seaway",
            Self::SeawayGnss => "seaway_gnss",
            Self::CourseMismatch => "course_mismatch",
            Self::GnssTimeMisfit => "gnss_time_misfit",
        }
    }
}

/// The attitude of one sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeEstimate {
    /// The sample's time, seconds.
    pub t_s: f64,
    /// Magnetic heading, degrees in [0, 360).
    pub heading_deg: f64,
    /// Pitch, nose up positive, degrees.
    pub pitch_deg: f64,
    /// Roll, right side down positive, degrees.
    pub roll_deg: f64,
    /// 1σ of the heading, degrees.
    pub heading_sigma_deg: f64,
    /// 1σ of the pitch, degrees.
    pub pitch_sigma_deg: f64,
    /// 1σ of the roll, degrees.
    pub roll_sigma_deg: f64,
    /// How it was made.
    pub quality: AttitudeQuality,
    /// The accelerometer disagrees with the estimated attitude (the vehicle accelerates or turns).
    pub dynamic: bool,
    /// A GNSS velocity fix was used within the last [`AttitudeSettings::gnss_timeout_s`].
    pub gnss_aided: bool,
}

/// What happened to a fix handed to [`AttitudeEstimator::push_fix`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FixDisposition {
    /// Queued: it will be applied at its time.
    Queued,
    /// Not plausible (see [`GnssFix::implausible`]).
    Implausible(&'static str),
    /// A repeat of a fix's stamp, or older than the newest 32 fixes' stamps.
    OutOfOrder,
    /// Its time has already passed the filter (later than the lag allows).
    TooLate,
    /// Moving without a track: no velocity vector.
    NoVelocity,
    /// The GNSS's time does not fit the motion (its velocity follows the accelerometer's seconds late or
    /// early: a clock step): refused until it fits again.
    TimeMisfit,
}

/// Counters of what the estimator did with the fixes.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FixCounts {
    /// Fixes applied.
    pub used: u64,
    /// Fixes refused by the χ² gate.
    pub gated: u64,
    /// Fixes that arrived too late, were out of order, implausible or without a velocity.
    pub dropped: u64,
    /// Times the velocity was re-initialised after fixes refused in a row.
    pub resets: u64,
    /// Fixes the marine model refused as due before what it retrodicts (see [`marine::Retrodicted`]).
    pub marine_late: u64,
    /// Fixes the marine model took by re-running the samples since their stamp (they arrived after it).
    pub marine_retrodicted: u64,
    /// Fixes the marine model's χ² gate refused (a velocity far outside its prediction; see
    /// [`marine::WaveAccel::push`]).
    pub marine_gated: u64,
    /// Fixes refused because the GNSS's time does not fit the motion ([`FixDisposition::TimeMisfit`]).
    pub time_misfit: u64,
    /// Road model: fixes that came while the accelerometer alone (the no-GNSS stop test) said the module
    /// stood still.
    pub at_rest: u64,
    /// Of those, the fixes that said it moved (faster than a stop's fix can be, the window and the latency
    /// allowed): most of them is a GNSS recording of another drive ([`Self::foreign`]).
    pub moving_at_rest: u64,
    /// Whether the fixes' accelerations follow the accelerometer's norm (attitude-free; every vehicle, with
    /// or without stops): [`belongs::MotionVerdict::Foreign`] is another drive's file.
    pub motion: belongs::MotionMatch,
}

impl FixCounts {
    /// Least fixes at rest for [`Self::foreign`] to say anything (a few seconds of stops at 1-5 Hz).
    pub const MIN_AT_REST: u64 = 10;

    /// Most fixes that came while the module stood still said it moved: these fixes were not made with this
    /// module's motion (another drive's file on the same time base). A genuine receiver's fixes at a stop
    /// say a stop; a smooth cruise that the accelerometer takes for one is a minority beside the stops.
    pub fn foreign(&self) -> bool {
        self.at_rest >= Self::MIN_AT_REST && 2 * self.moving_at_rest > self.at_rest
    }
}

#[derive(Debug, Clone, Copy)]
struct Buffered {
    t_s: f64,
    f: Vector3<f64>,
    m: Vector3<f64>,
}

/// Geometry of one sample at a tilt: horizontal acceleration in the true level frame and the attitude.
#[derive(Debug, Clone, Copy)]
struct Solved {
    a_ne: Vector2<f64>,
    heading_rad: f64,
    /// The down the solution was made at: roll and pitch follow from it alone (computed when asked, since
    /// most solutions are Jacobian columns that need only `a_ne` and the heading).
    down: Vector3<f64>,
}

impl Solved {
    fn roll_rad(&self) -> f64 {
        self.down.y.atan2(self.down.z)
    }

    fn pitch_rad(&self) -> f64 {
        (-self.down.x).atan2(self.down.y.hypot(self.down.z))
    }
}

/// The GNSS antenna's velocity relative to the module at a filter time (its lever arm turning with the
/// body), and the Jacobian of its horizontal part with respect to the error states.
#[derive(Debug, Clone, Copy)]
struct Lever {
    /// North and east (GNSS north), m/s.
    ne: Vector2<f64>,
    /// Down, m/s.
    down: f64,
    /// ∂ne/∂x (columns δ, K, ψ₀ and the offset `r`; the others zero).
    j: SMatrix<f64, 2, N>,
    /// ∂down/∂r (the lever's velocity is linear in `r`).
    j_down_r: Vector3<f64>,
}

/// What the lever arm's velocity is made from at one filter time: the body's rotation rates and the sample.
#[derive(Debug, Clone, Copy)]
struct LeverInput {
    /// The heading's rate, rad/s (about down).
    heading_rate: f64,
    /// The rate of the low-passed tangent force (the compliance's input), m/s³.
    lp_rate: Vector2<f64>,
    /// The road down's rate in its tangent basis (its curvature times the speed), rad/s.
    road_rate: Vector2<f64>,
    /// The sample's field (for north and east in body axes).
    m: Vector3<f64>,
}

/// The antenna's velocity relative to the module, `ω × r` in the level frame (north and east rotated by `psi`
/// to the GNSS's north; down), for the road down `d`, the compliance `k` with its input `lp`, the arm `r`
/// (body axes) and the rates `inp`. The body's rotation is the heading's rate about down plus the tilt's rate
/// (`ω_h = ḋ × d`, with `ḋ` the road's rate and the compliance's `K·l̇p` in the tangent basis: a body pitching
/// on its suspension or over a crest moves an antenna above it, by up to 0.1 m/s at 1 m and 25 m/s).
fn lever_velocity(
    d: &Vector3<f64>,
    k: &Matrix2<f64>,
    lp: &Vector2<f64>,
    psi: f64,
    r: &Vector3<f64>,
    inp: &LeverInput,
) -> Option<Vector3<f64>> {
    let e = basis(d);
    let body = tilted(d, &e, &(k * lp));
    let rate = k * inp.lp_rate + inp.road_rate;
    let d_dot = e.0 * rate.x + e.1 * rate.y;
    let omega = body * inp.heading_rate + d_dot.cross(&body);
    let v = omega.cross(r);
    let east = body.cross(&inp.m).try_normalize(1e-9 * inp.m.norm())?;
    let north = east.cross(&body);
    let (vn, ve) = (v.dot(&north), v.dot(&east));
    let (sp, cp) = psi.sin_cos();
    Some(Vector3::new(
        vn * cp - ve * sp,
        vn * sp + ve * cp,
        v.dot(&body),
    ))
}

/// The vehicle's own acceleration across its direction of travel, for the compliance's input: a suspension
/// leans with the centripetal acceleration, not with the accelerometer's sideways reading, which also holds
/// gravity's share of every tilt error of the road's down (`g·δ`). Fed with that share, `K` learnt on a
/// straight road to follow the accelerometer's roll (towards `−1/g`, the plain tilt compensation: truth-model
/// road seed 24, GNSS 5 Hz, `K₂₂` from −0.009 at 15 s to −0.061 rad/(m/s²) at 150 s, the truth's −0.0087),
/// and served the next fast corner's lateral acceleration as roll (151-155 s: 6° of roll off, 10.8° of
/// heading). Only GNSS-aided (the speed is the filter's velocity's); without it the force serves as before.
#[derive(Debug, Clone, Copy)]
struct Kinematics {
    /// The direction of travel in the tangent basis (unit).
    along: Vector2<f64>,
    /// Speed times the heading's rate: the centripetal acceleration, to the right of `along` positive, m/s².
    lateral_mps2: f64,
}

/// The compliance's input in the tangent basis, m/s²: the tangent specific force, with its component across
/// the direction of travel replaced by the centripetal acceleration when the motion gives it (along the way
/// the climb measures the road's slope directly, so the tangent force's share of the pitch error stays small).
fn compliance_input(ft: &Vector2<f64>, kin: Option<&Kinematics>) -> Vector2<f64> {
    match kin {
        None => *ft,
        Some(k) => {
            let across = Vector2::new(-k.along.y, k.along.x);
            k.along * ft.dot(&k.along) + across * k.lateral_mps2
        }
    }
}

/// The heading's rate about `down` (body axes) from the field `m0` to `m1`, `dt_s` apart, rad/s. Both at the
/// same down: a rate from headings each solved at its own served tilt fed the compliance's own tilt back into
/// its input (a roll turns the heading by up to `tan(dip)` as far), which oscillated and diverged at 20 m/s
/// (truth-model road seed 23 at 126 s). What it leaves out is the true tilt's rate over `dt_s`, which the
/// single field cannot tell from a turn.
fn yaw_rate(down: &Vector3<f64>, m0: &Vector3<f64>, m1: &Vector3<f64>, dt_s: f64) -> Option<f64> {
    if !(dt_s > 0.0) {
        return None;
    }
    let (e0, n0) = level_axes(down, m0)?;
    let (e1, n1) = level_axes(down, m1)?;
    Some(angle_diff(e1.x.atan2(n1.x), e0.x.atan2(n0.x)) / dt_s)
}

/// The direction of travel in the tangent basis of `d` (unit): the velocity's azimuth `v` (north, east, m/s)
/// less `ψ₀` and the magnetic heading `heading_rad`; body x where there is no velocity.
fn travel_direction(
    d: &Vector3<f64>,
    v: &Vector2<f64>,
    psi: f64,
    heading_rad: f64,
) -> Vector2<f64> {
    if !(v.norm() > 0.0) {
        return Vector2::x();
    }
    let beta = v.y.atan2(v.x) - psi - heading_rad;
    let wb = Vector3::new(beta.cos(), beta.sin(), 0.0);
    let e = basis(d);
    Vector2::new(wb.dot(&e.0), wb.dot(&e.1))
        .try_normalize(1e-9)
        .unwrap_or_else(Vector2::x)
}

/// `(P + Pᵀ)/2` in place.
fn symmetrise(p: &mut Mat) {
    for r in 0..N {
        for c in r + 1..N {
            let m = 0.5 * (p[(r, c)] + p[(c, r)]);
            p[(r, c)] = m;
            p[(c, r)] = m;
        }
    }
}

/// The module's velocity (north, east, climb) from a fix's antenna velocity, less the lever's (the climb is
/// up, the lever's down).
fn climb_at_module(n: f64, e: f64, climb: f64, lever: Option<&Lever>) -> (f64, f64, f64) {
    match lever {
        Some(l) => (n - l.ne.x, e - l.ne.y, climb + l.down),
        None => (n, e, climb),
    }
}

/// How the module's climb angle `atan2(climb, |v_h|)` (`n`, `e`, `climb` the module's, [`climb_at_module`])
/// moves with the antenna's offset `r`, through the lever's climb and speed (the track's share moves only the
/// direction of travel, at second order, and is left out).
fn climb_angle_dr(n: f64, e: f64, climb: f64, l: &Lever) -> nalgebra::RowVector3<f64> {
    let vh = n.hypot(e);
    let q = vh * vh + climb * climb;
    let dvh_dr = -(l.j.fixed_view::<1, 3>(0, I_R) * n + l.j.fixed_view::<1, 3>(1, I_R) * e) / vh;
    (l.j_down_r.transpose() * vh - dvh_dr * climb) / q
}

/// What the detector makes of a block.
#[derive(Debug, Clone, Copy)]
struct BlockLook {
    /// At rest: the accelerometer measures the down.
    still: bool,
    /// Moving but without a sign of acceleration.
    quiet: bool,
    /// The variance of `|f|` over the block's samples, m²/s⁴.
    var_norm: f64,
}

/// The detector's accumulation over one block.
#[derive(Debug, Clone, Copy, Default)]
struct Block {
    n: u32,
    t0: f64,
    f_sum: Vector3<f64>,
    f_norm_sum: f64,
    f_norm_sq: f64,
    a_sum: Vector2<f64>,
    h_sum: SMatrix<f64, 2, N>,
    m_sum: Vector3<f64>,
}

/// The estimator. See the module documentation.
#[derive(Debug, Clone)]
pub struct AttitudeEstimator {
    s: AttitudeSettings,
    // Newest sample (output side).
    last_t: Option<f64>,
    first_t: f64,
    out_lp: Vector2<f64>,
    out_d: Option<Vector3<f64>>,
    out_k: Matrix2<f64>,
    out_prev_heading: Option<(f64, f64)>,
    out_heading_rate: f64,
    /// The GNSS course against the served heading.
    course: course::CourseCheck,
    /// The GNSS's time against the motion.
    timefit: timefit::TimeFit,
    /// The served down's tilt error against the fixes, see [`xtrack`].
    xtrack: xtrack::ForceFit,
    /// The newest samples, for the output's stop detector.
    recent: Recent,
    /// The newest [`STILL_SHORT_WINDOW_S`]: a stop seen sooner (see [`AttitudeEstimator::stop_at_output`]).
    recent_short: Recent,
    /// The newest fix pushed: its time on the samples' clock and its speed.
    newest_fix: Option<(f64, f64)>,
    /// Running mean of the velocity fixes' normalised innovation square, and whether a seaway is detected.
    nis_mean: f64,
    seaway: bool,
    nis_t: Option<f64>,
    /// The same NIS's running mean for the 1σ ([`Self::road_misfit`]): over all fixes so far until it spans
    /// [`NIS_TIME_S`] (the seaway's mean starts at its expected 2, which hid the first seconds' misfit), and
    /// since when it runs (filter time).
    misfit_mean: f64,
    /// An undecided swing with GNSS whose road model did not fit is served by the seaway path until the swing
    /// stops or the kind is decided ([`AttitudeEstimator::undecided_swing_aided`]).
    swing_misfit: bool,
    misfit_since: Option<f64>,
    /// The plain tilt compensation's weight in the served down while an undecided kind swings without GNSS
    /// under `ATT_TOGGLES` 1073741824 ([`Self::undecided_mix`]), 0 … [`UNDECIDED_MIX_W`].
    hull_w: f64,
    /// The specific force low-passed for that mix, m/s².
    mix_f: Option<Vector3<f64>>,
    /// Filter time of the last slow fix (a stop: a hull at sea does not stop).
    slow_fix_t: Option<f64>,
    /// Test-only switches (bits) that turn single changes off, for measuring each (`ATT_TOGGLES`; 4: the lever
    /// arm's tilt rates, 8: its share of the climb, 16: its heading rate, 32: its compliance rate, 64: its road
    /// rate; 128 turns one on: the seaway's plain down projected on the dip's cone, see [`on_dip_cone`]; 256:
    /// the swell's roll-about-north test, see [`swell`]; 512: the swell's detection with GNSS; 1024: the antenna's
    /// offset not estimated; 2048: no 0.2 s stop window; 4096: no plain while the kind is undecided, see
    /// `undecided_swing`; 8192: no χ² gate on the marine filter's fixes; 16384: the aided filter's still blocks
    /// from the 0.2 s window's stop; 32768: those blocks from 0.1 s into the stop; 65536: no 1σ for a stop not
    /// yet seen, see [`AttitudeEstimator::stop_begun_var`]; 131072: a stop's down followed at 30°/s; 262144: a
    /// stop served only until the filter has it; 1048576: no 1σ from the road model's NIS while the kind is
    /// undecided, see `road_misfit`; 134217728: no 1σ from the served down's misfit against the fixes while
    /// the kind is undecided, see `force_misfit_cov`; 268435456: without GNSS, no rigid swing ([`swell::Swell::rigid_swing`])
    /// served as plain while undecided, see `undecided_swing`; 1073741824: without GNSS, an undecided kind
    /// served as before the rate tests alone served the plain and a stop had to last to decide it, see
    /// `undecided_swing` and `undecided_mix`).
    #[cfg(test)]
    toggles: u32,
    /// Filter time of the last still block taken.
    still_block_t: Option<f64>,
    /// Since when (filter time) the still blocks have run without a break, and the last time they had run
    /// for [`SEAWAY_STOP_S`] (a stop: it ends a seaway).
    still_run_since: Option<f64>,
    stood_t: Option<f64>,
    /// The compliance's share of the served down (faded at a stop).
    out_body_w: f64,
    /// Since when the output sees a stop (sample time of the first sample that saw it).
    stop_since: Option<f64>,
    /// The last sample time at which the output saw a stop.
    last_stop_t: Option<f64>,
    /// The last sample time at which the output's stop had lasted [`SEAWAY_STOP_S`]: a stop that decides the
    /// vehicle's kind (see [`AttitudeEstimator::kind_undecided`]).
    kind_stop_t: Option<f64>,
    /// Since when the output's [`STILL_WINDOW_S`] window has seen the stop (its tilt and field rates
    /// steady), without a break: the GNSS-aided filter takes still blocks only from then on.
    long_stop_since: Option<f64>,
    /// When that window last saw a stop of [`SEAWAY_STOP_S`] (a hull at sea does not stop; unlike the
    /// filter's still blocks it does not need the dip, see [`AttitudeEstimator::track_swell`]).
    long_stood_t: Option<f64>,
    /// In a seaway: the accelerometer's mean direction (slow) and the mean square angle from it, rad².
    sea_down: Option<Vector3<f64>>,
    sea_spread: f64,
    /// Entering a seaway: the road model's served down less the accelerometer's, faded out over
    /// SEAWAY_BLEND_S, and how far that fade is (0 … 1).
    sea_offset: Vector3<f64>,
    sea_blend: f64,
    /// The time over which that fade runs ([`SEAWAY_BLEND_S`], or [`UNDECIDED_BLEND_S`]), s.
    sea_blend_s: f64,
    /// In a seaway: the marine model (GNSS velocity's acceleration and the lever arm), and whether it served
    /// the last sample.
    marine: marine::Retrodicted,
    sea_aided: bool,
    /// The down served last (with the body's tilt).
    out_served: Option<Vector3<f64>>,
    // Lagged filter.
    buffer: VecDeque<Buffered>,
    filter_t: Option<f64>,
    d: Vector3<f64>,
    k: Matrix2<f64>,
    psi: f64,
    v: Option<Vector2<f64>>,
    tau: f64,
    mu: f64,
    /// The road's curvature: the rate of the down along the way, in its tangent basis, rad/m.
    w: Vector2<f64>,
    /// The GNSS antenna's offset from the module (body axes, m): declared, or estimated (`r_estimated`).
    r: Vector3<f64>,
    r_estimated: bool,
    /// The filter's down at past filter times (one per detector block), for its rate.
    d_history: VecDeque<(f64, Vector3<f64>)>,
    /// The heading and the compliance's low-passed input at the filter's recent samples (time, rad, m/s²),
    /// for the antenna's lever arm and the direction of travel.
    heading_history: VecDeque<(f64, f64, Vector2<f64>)>,
    /// The field at the filter's recent samples (time, body axes), for the heading's rate in the compliance's
    /// input.
    m_history: VecDeque<(f64, Vector3<f64>)>,
    /// The road model's velocity fixes: their innovations' variance beyond the predicted, per horizontal
    /// component (running mean, m²/s²; [`Self::fix_noise_var`]), and how many fixes it averages so far.
    fix_excess: f64,
    fix_excess_n: u32,
    /// Running mean of the fixes' NIS with that noise, for the 1σ ([`Self::road_misfit`]).
    misfit_matched_mean: f64,
    /// The climb's innovation variance beyond the predicted (running mean, rad²) and when it was updated.
    climb_excess: f64,
    climb_t: Option<f64>,
    /// The first climb's time (the excess's running mean is an average over all climbs until
    /// [`CLIMB_EXCESS_TIME_S`], and says a seaway only after that).
    climb_since: Option<f64>,
    p: Mat,
    lp: Vector2<f64>,
    fixes: VecDeque<GnssFix>,
    /// The newest fixes' stamps, in order (repeats are refused).
    recent_fix_t: VecDeque<f64>,
    last_fix_t: Option<f64>,
    last_fix_used_filter_t: Option<f64>,
    rejected_in_row: u32,
    counts: FixCounts,
    /// The attitude-free test of the fixes against the accelerometer's norm ([`FixCounts::motion`]).
    motion: belongs::MotionTest,
    block: Block,
    /// The last blocks' mean specific force and heading, newest last (the detector's rates span them).
    history: VecDeque<(Vector3<f64>, f64)>,
    /// Without GNSS: since when (filter time) the accelerometer's down has left the tilt while the field stayed
    /// put (an acceleration's onset), and the field's elevation from the plane normal to the down then.
    hold: Option<(f64, f64)>,
    /// The field's direction at the last block that agreed with the tilt (the onset's reference).
    agree_m: Option<Vector3<f64>>,
    /// The largest horizontal specific force at the state over the current hold, m/s².
    hold_peak_mps2: f64,
    /// A hold's end while moving (time, its peak, m/s²): the braking's tail that may remain.
    tail: Option<(f64, f64)>,
    moving: bool,
    carried: bool,
    /// The accelerometer's and the field's swing (a hull in a seaway without GNSS).
    swell: swell::Swell,
    /// When (filter time) the swing last turned back as a hull's does ([`swell::Swell::swinging`]) once the
    /// swell had settled: with the swing now, the wave evidence the fixes' innovations need to say a seaway
    /// ([`Self::track_nis`]).
    wave_t: Option<f64>,
}

/// One half of the output's window: samples and their sums.
#[derive(Debug, Clone, Default)]
struct Half {
    q: VecDeque<(f64, Vector3<f64>, Vector3<f64>)>,
    f: Vector3<f64>,
    m: Vector3<f64>,
    norm: f64,
    norm_sq: f64,
    /// Sums of `|m|` and `|m|²`.
    m_norm: f64,
    m_norm_sq: f64,
}

impl Half {
    /// The mean specific force and the sd of `|f|` over the half, m/s² (`None` below 3 samples).
    fn force(&self) -> Option<(Vector3<f64>, f64)> {
        let n = self.q.len() as f64;
        if n < 3.0 {
            return None;
        }
        let mean = self.norm / n;
        let sd = (self.norm_sq / n - mean * mean).max(0.0).sqrt();
        Some((self.f / n, sd))
    }

    fn push(&mut self, x: (f64, Vector3<f64>, Vector3<f64>)) {
        let n = x.1.norm();
        self.f += x.1;
        self.m += x.2;
        self.norm += n;
        self.norm_sq += n * n;
        let nm = x.2.norm();
        self.m_norm += nm;
        self.m_norm_sq += nm * nm;
        self.q.push_back(x);
    }

    fn pop(&mut self) -> Option<(f64, Vector3<f64>, Vector3<f64>)> {
        let x = self.q.pop_front()?;
        let n = x.1.norm();
        self.f -= x.1;
        self.m -= x.2;
        self.norm -= n;
        self.norm_sq -= n * n;
        let nm = x.2.norm();
        self.m_norm -= nm;
        self.m_norm_sq -= nm * nm;
        if self.q.is_empty() {
            // No rounding left behind.
            *self = Self::default();
        }
        Some(x)
    }
}

/// The newest `window_s` of samples in two halves, with running sums (constant cost per sample).
#[derive(Debug, Clone)]
struct Recent {
    window_s: f64,
    new: Half,
    old: Half,
}

/// What the newest samples say about a stop.
#[derive(Debug, Clone, Copy)]
struct RecentStats {
    /// Mean specific force, m/s².
    f: Vector3<f64>,
    /// The sd of `|f|`, m/s².
    sd: f64,
    /// The sd of `|m|` (the field's per-sample noise, in its units).
    field_sd: f64,
    /// Rates of the accelerometer's and the field's directions between the halves, rad/s.
    tilt_rate: f64,
    field_rate: f64,
    /// Samples in the window.
    n: f64,
    /// The window's first sample time, s.
    t0: f64,
    /// Rates of the dip (the angle between the accelerometer's down and the field) and of the heading that
    /// each half's own down gives, between the halves, rad/s: both stay still while the body only rotates
    /// (a suspension settling), and one of them moves when the specific force turns against the field.
    dip_rate: f64,
    heading_rate: f64,
}

impl Recent {
    fn new(window_s: f64) -> Self {
        Self {
            window_s,
            new: Half::default(),
            old: Half::default(),
        }
    }

    fn push(&mut self, t: f64, f: Vector3<f64>, m: Vector3<f64>) {
        self.new.push((t, f, m));
        while self
            .new
            .q
            .front()
            .is_some_and(|x| x.0 <= t - 0.5 * self.window_s)
        {
            if let Some(x) = self.new.pop() {
                self.old.push(x);
            }
        }
        while self.old.q.front().is_some_and(|x| x.0 <= t - self.window_s) {
            self.old.pop();
        }
    }

    fn stats(&self) -> Option<RecentStats> {
        let (a, b) = (&self.old, &self.new);
        let (na, nb) = (a.q.len() as f64, b.q.len() as f64);
        let t0 = a.q.front()?.0;
        let t1 = b.q.back()?.0;
        if na < 2.0 || nb < 2.0 || t1 - t0 < 0.8 * self.window_s {
            return None;
        }
        let n = na + nb;
        let mean_norm = (a.norm + b.norm) / n;
        let sd = ((a.norm_sq + b.norm_sq) / n - mean_norm * mean_norm)
            .max(0.0)
            .sqrt();
        let mean_m = (a.m_norm + b.m_norm) / n;
        let field_sd = ((a.m_norm_sq + b.m_norm_sq) / n - mean_m * mean_m)
            .max(0.0)
            .sqrt();
        let angle = |x: &Vector3<f64>, y: &Vector3<f64>| {
            (x.dot(y) / (x.norm() * y.norm()).max(1e-300))
                .clamp(-1.0, 1.0)
                .acos()
        };
        let half = 0.5 * (t1 - t0);
        let dip = |h: &Half| {
            let d = -h.f.normalize();
            (d.dot(&h.m) / h.m.norm().max(1e-300))
                .clamp(-1.0, 1.0)
                .asin()
        };
        let heading = |h: &Half| level_axes(&-h.f.normalize(), &h.m).map(|(e, n)| e.x.atan2(n.x));
        let heading_rate = match (heading(a), heading(b)) {
            (Some(x), Some(y)) => angle_diff(y, x).abs() / half,
            _ => f64::INFINITY,
        };
        Some(RecentStats {
            f: (a.f + b.f) / n,
            sd,
            field_sd,
            tilt_rate: angle(&a.f, &b.f) / half,
            field_rate: angle(&a.m, &b.m) / half,
            n,
            t0,
            dip_rate: (dip(b) - dip(a)).abs() / half,
            heading_rate,
        })
    }
}

/// The tangent basis of a down vector: `e₁` is the body x axis (or y, when down is near x) projected on the
/// plane normal to down, `e₂ = d × e₁`.
fn basis(d: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let r = if d.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = (r - d * r.dot(d)).normalize();
    let e2 = d.cross(&e1);
    (e1, e2)
}

/// Down tilted by `delta` (radians, in the tangent basis).
fn tilted(
    d: &Vector3<f64>,
    e: &(Vector3<f64>, Vector3<f64>),
    delta: &Vector2<f64>,
) -> Vector3<f64> {
    (d + e.0 * delta.x + e.1 * delta.y).normalize()
}

/// The two-vector solution at a down vector: the specific force in the true level frame and the attitude
/// (eq. of [`crate::heading::attitude`], with down given instead of taken from the accelerometer).
fn solve(down: &Vector3<f64>, f: &Vector3<f64>, m: &Vector3<f64>, psi: f64) -> Option<Solved> {
    let (east, north) = level_axes(down, m)?;
    let (fnorth, feast) = (f.dot(&north), f.dot(&east));
    let (s, c) = psi.sin_cos();
    Some(Solved {
        a_ne: Vector2::new(fnorth * c - feast * s, fnorth * s + feast * c),
        heading_rad: east.x.atan2(north.x),
        down: *down,
    })
}

/// `down` moved onto the cone of the downs that the field `m` allows at the dip `dip_rad` (positive down):
/// in the earth frame the down and the field are `90° + dip` apart, so `d̂ · m̂ = sin(dip)` whatever the
/// attitude. The move is in the plane of `down` and `m` (the radial part of an error; the azimuth about `m`
/// is left as it is: the field does not see a rotation about itself). None when `down` is along the field.
/// Test-only: the dip as a tilt measurement, tried (`ATT_TOGGLES` bit 128 on the seaway's plain path) and
/// not kept: to first order the part of the tilt it measures leaves the heading (docs/estimator.md, "The
/// field's dip is no tilt measurement for the heading").
#[cfg(test)]
fn on_dip_cone(down: &Vector3<f64>, m: &Vector3<f64>, dip_rad: f64) -> Option<Vector3<f64>> {
    let mh = m.try_normalize(1e-12)?;
    let u = (down - mh * down.dot(&mh)).try_normalize(1e-9)?;
    let (s, c) = dip_rad.sin_cos();
    Some(mh * s + u * c)
}

/// The level frame's east and north in body axes at a down vector and a field (none when they are parallel).
fn level_axes(down: &Vector3<f64>, m: &Vector3<f64>) -> Option<(Vector3<f64>, Vector3<f64>)> {
    let east = down.cross(m);
    let en = east.norm();
    if !(en > 1e-9 * m.norm()) {
        return None;
    }
    let east = east / en;
    Some((east, east.cross(down)))
}

/// The specific force in the true level frame at a down vector: [`solve`]'s `a_ne` alone (a Jacobian column
/// needs no angles).
fn level_accel(
    down: &Vector3<f64>,
    f: &Vector3<f64>,
    m: &Vector3<f64>,
    psi: f64,
) -> Option<Vector2<f64>> {
    let (east, north) = level_axes(down, m)?;
    let (fnorth, feast) = (f.dot(&north), f.dot(&east));
    let (s, c) = psi.sin_cos();
    Some(Vector2::new(fnorth * c - feast * s, fnorth * s + feast * c))
}

/// Sensitivities of heading, roll and pitch (rows) to the tilt (columns, tangent basis `e` of `base`) at
/// the tilt `body` from `base`, by central differences.
fn sensitivities(
    base: &Vector3<f64>,
    e: &(Vector3<f64>, Vector3<f64>),
    body: &Vector2<f64>,
    s: &AttitudeSample,
) -> Option<SMatrix<f64, 3, 2>> {
    let h = 1e-5;
    let mut j = SMatrix::<f64, 3, 2>::zeros();
    for c in 0..2 {
        let mut dp = *body;
        dp[c] += h;
        let mut dm = *body;
        dm[c] -= h;
        let sp = solve(&tilted(base, e, &dp), &s.accel_mps2, &s.field, 0.0)?;
        let sm = solve(&tilted(base, e, &dm), &s.accel_mps2, &s.field, 0.0)?;
        j[(0, c)] = angle_diff(sp.heading_rad, sm.heading_rad) / (2.0 * h);
        j[(1, c)] = angle_diff(sp.roll_rad(), sm.roll_rad()) / (2.0 * h);
        j[(2, c)] = (sp.pitch_rad() - sm.pitch_rad()) / (2.0 * h);
    }
    Some(j)
}

/// 1σ of a moving sample's `|m|` about the calibration's field, as a fraction of it (the sensor's noise, the
/// vehicle's own currents, the calibration's residual): a departure within [`DISTURBANCE_GATE`] of these is
/// taken for noise.
const FIELD_NOISE_FRACTION: f64 = 0.01;
/// 1σ of a sample's dip apart from the served tilt's own error (the field's direction noise, the alignment's
/// residual), degrees.
const DIP_NOISE_DEG: f64 = 0.5;
/// A departure of `|m|` or of the dip beyond this many of its 1σ is a disturbance, not noise.
const DISTURBANCE_GATE: f64 = 3.0;

/// The heading's 1σ, radians, that a field departing from the calibration's can cause: `field` and `dip_rad`
/// are the sample's `|m|` and dip (against the served down), `field_ref` and `dip_ref_rad` the calibration's,
/// `field_sigma` and `dip_sigma_rad` their noise (the dip's including the served tilt's 1σ). A departure
/// within [`DISTURBANCE_GATE`]σ counts as none.
///
/// A disturbance `b` added to the field changes `|m|` by its component along the field, `b∥ = δF`, and turns
/// the dip by its component across the field in the vertical plane, `b⊥ = F·δdip` (first order), so
/// `|b| ≥ √(δF² + (F·δdip)²)`; the same size turned into the horizontal across the field moves the heading by
/// `|b|/H`, `H = F·cos(dip)` (first order). That lower bound is what is known, so it is the 1σ. A disturbance across the field in the horizontal changes
/// neither `|m|` nor the dip to first order: it cannot be seen here, and the 1σ does not claim to.
/// Capped at `π/√3`, the 1σ of a heading uniform on the circle (nothing known).
pub fn disturbance_heading_sigma_rad(
    field: f64,
    dip_rad: f64,
    field_ref: f64,
    dip_ref_rad: f64,
    field_sigma: f64,
    dip_sigma_rad: f64,
) -> f64 {
    let unknown = std::f64::consts::PI / 3f64.sqrt();
    let d_field = field - field_ref;
    let d_dip = dip_rad - dip_ref_rad;
    let d_field = if d_field.abs() > DISTURBANCE_GATE * field_sigma {
        d_field
    } else {
        0.0
    };
    let d_dip = if d_dip.abs() > DISTURBANCE_GATE * dip_sigma_rad {
        d_dip
    } else {
        0.0
    };
    let b = d_field.hypot(field_ref * d_dip);
    let h = field_ref * dip_ref_rad.cos().abs();
    if !(b.is_finite() && h.is_finite()) {
        return unknown;
    }
    if b == 0.0 {
        return 0.0;
    }
    if h <= 0.0 {
        return unknown;
    }
    (b / h).min(unknown)
}

/// `ATT_TOGGLES` (test-only switches, see [`AttitudeEstimator::toggles`]; 1024: the antenna's offset not
/// estimated when it is not declared, the estimator before that was added; 16777216: the antenna's height
/// `r_z` moved by every update as before, [`AttitudeEstimator::hold_unseen`]).
#[cfg(test)]
fn test_toggles() -> u32 {
    std::env::var("ATT_TOGGLES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0)
}

impl AttitudeEstimator {
    /// Whether the test-only switch `bit` of `ATT_TOGGLES` is set (never outside tests).
    fn toggle(&self, bit: u32) -> bool {
        #[cfg(test)]
        return self.toggles & bit != 0;
        #[cfg(not(test))]
        {
            let _ = bit;
            false
        }
    }
}

/// Smallest signed difference of two angles in radians.
fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    if d > std::f64::consts::PI {
        d - std::f64::consts::TAU
    } else {
        d
    }
}

impl AttitudeEstimator {
    /// A new estimator; the first sample sets the initial tilt.
    pub fn new(settings: AttitudeSettings) -> Result<Self, AttitudeError> {
        settings.check()?;
        let mut p = Mat::zeros();
        let tilt0 = 5f64.to_radians();
        p[(0, 0)] = tilt0 * tilt0;
        p[(1, 1)] = tilt0 * tilt0;
        for i in I_K..I_K + 4 {
            p[(i, i)] = 0.02f64.powi(2);
        }

        let psi_sigma = if settings.declination_deg.is_some() {
            PSI_PRIOR_KNOWN_DEG.to_radians()
        } else {
            PSI_PRIOR_UNKNOWN_DEG.to_radians()
        };
        p[(I_PSI, I_PSI)] = psi_sigma * psi_sigma;
        let tau_sigma = 0.15f64.min(settings.max_time_offset_s.max(1e-3));
        p[(I_TAU, I_TAU)] = tau_sigma * tau_sigma;
        p[(I_MU, I_MU)] = MU_PRIOR_RAD * MU_PRIOR_RAD;
        let w0 = CURVATURE_SIGMA_DEG_PER_M.to_radians();
        p[(I_W, I_W)] = w0 * w0;
        p[(I_W + 1, I_W + 1)] = w0 * w0;
        // Not declared: the antenna's offset is a state (constant, no process noise); declared, it is taken as
        // given (its rows stay zero, so no fix moves it).
        #[cfg(test)]
        let estimate_off = test_toggles() & 1024 != 0;
        #[cfg(not(test))]
        let estimate_off = false;
        let r_estimated = settings.antenna_m.is_none() && !estimate_off;
        if r_estimated {
            for i in I_R..I_R + 3 {
                p[(i, i)] = ANTENNA_PRIOR_SIGMA_M * ANTENNA_PRIOR_SIGMA_M;
            }
        }
        let marine = marine::Marine::new(
            settings.gnss_velocity_sigma_mps,
            settings.antenna_m,
            settings.gravity_mps2,
            MARINE_FIX_TIMEOUT_S,
        )
        .and_then(|m| marine::Retrodicted::new(m, marine_hold_s(), MARINE_RETRODICT_S))
        .map_err(|e| match e {
            marine::MarineError::Setting { name } => AttitudeError::Setting { name },
            _ => AttitudeError::Setting { name: "marine" },
        })?;
        Ok(Self {
            s: settings,
            last_t: None,
            first_t: 0.0,
            out_lp: Vector2::zeros(),
            out_d: None,
            out_k: Matrix2::zeros(),
            out_prev_heading: None,
            course: course::CourseCheck::new(settings.declination_deg.is_some()),
            timefit: timefit::TimeFit::default(),
            xtrack: xtrack::ForceFit::default(),
            out_heading_rate: 0.0,
            recent: Recent::new(STILL_WINDOW_S),
            recent_short: Recent::new(STILL_SHORT_WINDOW_S),
            newest_fix: None,
            nis_mean: 2.0,
            seaway: settings.vehicle == VehicleModel::Boat,
            nis_t: None,
            misfit_mean: 2.0,
            swing_misfit: false,
            hull_w: 0.0,
            mix_f: None,
            misfit_since: None,
            slow_fix_t: None,
            stop_since: None,
            long_stop_since: None,
            long_stood_t: None,
            last_stop_t: None,
            kind_stop_t: None,
            out_body_w: 1.0,
            still_block_t: None,
            still_run_since: None,
            stood_t: None,
            #[cfg(test)]
            toggles: test_toggles(),
            sea_down: None,
            sea_spread: 0.0,
            sea_offset: Vector3::zeros(),
            sea_blend: 1.0,
            sea_blend_s: SEAWAY_BLEND_S,
            marine,
            sea_aided: false,
            out_served: None,
            buffer: VecDeque::new(),
            filter_t: None,
            d: Vector3::z(),
            k: Matrix2::zeros(),
            psi: settings.declination_deg.unwrap_or(0.0).to_radians(),
            v: None,
            tau: 0.0,
            mu: 0.0,
            w: Vector2::zeros(),
            r: settings.antenna_m.unwrap_or_else(Vector3::zeros),
            r_estimated,
            d_history: VecDeque::new(),
            heading_history: VecDeque::new(),
            m_history: VecDeque::new(),
            fix_excess: 0.0,
            fix_excess_n: 0,
            misfit_matched_mean: 2.0,
            climb_excess: 0.0,
            climb_t: None,
            climb_since: None,
            p,
            lp: Vector2::zeros(),
            fixes: VecDeque::new(),
            recent_fix_t: VecDeque::new(),
            last_fix_t: None,
            last_fix_used_filter_t: None,
            rejected_in_row: 0,
            counts: FixCounts::default(),
            motion: belongs::MotionTest::new(settings.gravity_mps2),
            block: Block::default(),
            history: VecDeque::new(),
            hold: None,
            agree_m: None,
            hold_peak_mps2: 0.0,
            tail: None,
            moving: false,
            carried: false,
            swell: swell::Swell::default(),
            wave_t: None,
        })
    }

    /// The settings in use.
    pub fn settings(&self) -> &AttitudeSettings {
        &self.s
    }

    /// The GNSS antenna moved (a reload of `installation.antenna_m`): the lever arm from the next sample on,
    /// the rest of the state kept (`None`: not declared, the offset estimated afresh from its prior; zero:
    /// declared at the module). The marine model's swing statistics of the old arm restart, and a fix is not
    /// retrodicted across the change (its samples were seen with the old arm).
    pub fn set_antenna_m(&mut self, antenna_m: Option<Vector3<f64>>) -> Result<(), AttitudeError> {
        let s = AttitudeSettings {
            antenna_m,
            ..self.s
        };
        s.check()?;
        self.marine
            .set_antenna_m(antenna_m)
            .map_err(|_| AttitudeError::Setting {
                name: "antenna_m (each component finite, within ±100 m)",
            })?;
        self.s = s;
        self.heading_history.clear();
        // The road model's lever: a declared arm is taken as given (its rows and columns of P cleared, so no
        // fix moves it); not declared, estimated afresh from the prior.
        for i in I_R..I_R + 3 {
            self.p.row_mut(i).fill(0.0);
            self.p.column_mut(i).fill(0.0);
        }
        self.r_estimated = antenna_m.is_none();
        self.r = antenna_m.unwrap_or_else(Vector3::zeros);
        if self.r_estimated {
            for i in I_R..I_R + 3 {
                self.p[(i, i)] = ANTENNA_PRIOR_SIGMA_M * ANTENNA_PRIOR_SIGMA_M;
            }
        }
        Ok(())
    }

    /// The estimated GNSS time offset `τ` and its 1σ, seconds (a fix stamped `t` is the velocity at `t + τ`).
    pub fn time_offset_s(&self) -> (f64, f64) {
        (self.tau, self.p[(I_TAU, I_TAU)].sqrt())
    }

    /// The estimated angle from magnetic to GNSS north (declination plus the module's yaw in the vehicle) and
    /// its 1σ, degrees. Meaningful only after GNSS-aided manoeuvres.
    pub fn heading_offset_deg(&self) -> (f64, f64) {
        (
            self.psi.to_degrees(),
            self.p[(I_PSI, I_PSI)].sqrt().to_degrees(),
        )
    }

    /// The GNSS antenna's offset from the module (body axes: x forward, y starboard, z down) and its 1σ per
    /// axis, m: the declared [`AttitudeSettings::antenna_m`] with a 1σ of 0, or, not declared, the online
    /// estimate (turns observe `x` and `y`, roll and pitch rates `z`; where the drive cannot tell it, it stays
    /// near its prior `0 ± 2 m` and the 1σ says so).
    pub fn antenna_m(&self) -> (Vector3<f64>, Vector3<f64>) {
        // (See [`Self::antenna_estimated`]: a declared boat's marine model does not estimate it.)
        let sigma = Vector3::from_fn(|i, _| self.p[(I_R + i, I_R + i)].max(0.0).sqrt());
        (self.r, sigma)
    }

    /// Whether [`Self::antenna_m`] is an estimate from the drive: not declared, and a model that estimates it (a
    /// declared boat's marine model takes the antenna at the module, so its `0 ± 2 m` would be the prior, not
    /// a measurement).
    pub fn antenna_estimated(&self) -> bool {
        // An undeclared hull told by its swing is served by the marine model, which takes the antenna at the
        // module too; the road model's lever beside it fits waves it does not model (a reviewer's seaway seed
        // 83: +1.22, −1.54, +2.17 ± 0.14, 0.09, 0.29 m against the truth's −1, 0, +2.5 m).
        self.r_estimated && self.s.vehicle != VehicleModel::Boat && !self.seaway
    }

    /// The compliance `K` (radians of tilt per m/s² of horizontal specific force, tangent basis).
    pub fn compliance(&self) -> Matrix2<f64> {
        self.k
    }

    /// What was done with the fixes so far.
    pub fn fix_counts(&self) -> FixCounts {
        let (marine_late, marine_retrodicted) = self.marine.late_and_retrodicted();
        // A declared boat's fixes go to the marine model alone: those it took are the ones used.
        let used = if self.declared_boat() {
            self.marine.taken()
        } else {
            self.counts.used
        };
        FixCounts {
            used,
            marine_late,
            marine_retrodicted,
            marine_gated: self.marine.gated(),
            motion: self.motion.result(),
            ..self.counts
        }
    }

    /// Hands a GNSS fix to the estimator; it is applied when the filter reaches its time.
    pub fn push_fix(&mut self, fix: GnssFix) -> FixDisposition {
        self.motion.fix(&fix);
        if self.declared_boat() {
            return self.push_boat_fix(fix);
        }
        if self.quiet_at(fix.t_s) {
            self.counts.at_rest += 1;
            // A vehicle at rest over the window was at most this fast at the fix's time (its latency).
            let stop_max = STILL_MAX_GNSS_SPEED_MPS
                + STOP_DECEL_MPS2 * (STILL_WINDOW_S + self.s.max_time_offset_s);
            if fix.speed_mps > stop_max {
                self.counts.moving_at_rest += 1;
            }
        }
        if let (None, Some((n, e))) = (fix.implausible(), fix.velocity_ne_mps()) {
            self.timefit.fix(fix.t_s, Vector2::new(n, e));
            self.xtrack.fix(
                fix.t_s + self.tau,
                Vector2::new(n, e),
                self.s.accel_noise_mps2_per_sqrt_hz.powi(2),
            );
        }
        // At sea the waves are periodic: their acceleration also correlates with the fixes' at a lag of a wave
        // period, which is no evidence of a clock (measured: 210 fixes of truth-model seaway seed 5 refused).
        if !self.seaway && self.timefit.misfit_lag_s().is_some() {
            // Not a latency: the road model must not read its innovations as a seaway either.
            self.counts.time_misfit += 1;
            return FixDisposition::TimeMisfit;
        }
        let disposition = self.queue_fix(fix);
        if disposition == FixDisposition::Queued {
            self.course.fix(fix);
        } else {
            self.counts.dropped += 1;
        }
        disposition
    }

    /// The accelerometer alone says the module stands still at `t_s`: the no-GNSS stop test of
    /// [`Self::stop_at_output`] on the newest samples, when they reach within a second of `t_s`.
    fn quiet_at(&self, t_s: f64) -> bool {
        let Some(&(newest, _, _)) = self.recent.new.q.back() else {
            return false;
        };
        (t_s - newest).abs() <= 1.0
            && self.recent.stats().is_some_and(|st| {
                (st.f.norm() - self.s.gravity_mps2).abs() < STILL_MAX_FORCE_ERR_MPS2
                    && st.sd < STILL_MAX_SD_MPS2
                    && st.tilt_rate < STILL_MAX_TILT_RATE_DEG_S.to_radians()
                    && st.field_rate < STILL_MAX_FIELD_RATE_DEG_S.to_radians()
            })
    }

    /// A declared boat's fix: the marine model's alone (the road filter, the course and the time-fit checks
    /// do not run for a declared boat, see [`Self::declared_boat`]); refused as the road's queue refuses
    /// (implausible, no velocity, a repeated or older stamp) or as later than the marine model's window.
    fn push_boat_fix(&mut self, fix: GnssFix) -> FixDisposition {
        let disposition = self.take_boat_fix(&fix);
        if disposition != FixDisposition::Queued {
            self.counts.dropped += 1;
        }
        disposition
    }

    fn take_boat_fix(&mut self, fix: &GnssFix) -> FixDisposition {
        if let Some(why) = fix.implausible() {
            return FixDisposition::Implausible(why);
        }
        let Some(v) = fix.velocity_ned_mps() else {
            return FixDisposition::NoVelocity;
        };
        if !self.note_fix_stamp(fix.t_s) {
            return FixDisposition::OutOfOrder;
        }
        match self.marine.push_fix(fix.t_s, v, fix.climb_mps.is_some()) {
            Ok(marine::FixTaken::OnTime | marine::FixTaken::Retrodicted) => FixDisposition::Queued,
            Ok(marine::FixTaken::TooLate) => FixDisposition::TooLate,
            Ok(marine::FixTaken::Repeated) => FixDisposition::OutOfOrder,
            Err(_) => FixDisposition::Implausible("the time or the velocity is not finite"),
        }
    }

    /// Keeps a fix's stamp among the newest ones; false (not kept) when it repeats one of them or is older
    /// than all of them (a fix may come after a later one, taken while the filters have not passed it).
    fn note_fix_stamp(&mut self, t_s: f64) -> bool {
        let pos = self.recent_fix_t.partition_point(|t| *t < t_s);
        let older = pos == 0 && self.recent_fix_t.len() >= RECENT_FIX_STAMPS;
        if older || self.recent_fix_t.get(pos) == Some(&t_s) {
            return false;
        }
        self.recent_fix_t.insert(pos, t_s);
        if self.recent_fix_t.len() > RECENT_FIX_STAMPS {
            self.recent_fix_t.pop_front();
        }
        true
    }

    /// A declared boat (`installation.vehicle = "boat"`) is served by the seaway model on every sample, which
    /// reads nothing of the road filter's (nor of the stop windows, the course or the time-fit checks): for
    /// it they do not run. Its `time_offset_s`, `heading_offset_deg` and `antenna_m` stay at their priors,
    /// which are what the marine model takes.
    fn declared_boat(&self) -> bool {
        self.s.vehicle == VehicleModel::Boat
    }

    fn queue_fix(&mut self, fix: GnssFix) -> FixDisposition {
        if let Some(why) = fix.implausible() {
            return FixDisposition::Implausible(why);
        }
        if fix.velocity_ne_mps().is_none() {
            return FixDisposition::NoVelocity;
        }
        if !self.note_fix_stamp(fix.t_s) {
            return FixDisposition::OutOfOrder;
        }
        // The marine model retrodicts (its own window and count), whatever the road filter's lag allows.
        if let Some(v) = fix.velocity_ned_mps() {
            let _ = self.marine.push_fix(fix.t_s, v, fix.climb_mps.is_some());
        }
        if self
            .filter_t
            .is_some_and(|ft| fix.t_s + self.s.max_time_offset_s < ft)
        {
            return FixDisposition::TooLate;
        }
        if self.last_fix_t.is_none_or(|p| fix.t_s > p) {
            self.last_fix_t = Some(fix.t_s);
            self.newest_fix = Some((fix.t_s + self.tau, fix.speed_mps));
        }
        let pos = self.fixes.partition_point(|f| f.t_s < fix.t_s);
        self.fixes.insert(pos, fix);
        FixDisposition::Queued
    }

    /// One sample in, its attitude out.
    pub fn push_sample(&mut self, s: AttitudeSample) -> Result<AttitudeEstimate, AttitudeError> {
        let finite = s.t_s.is_finite()
            && s.accel_mps2.iter().all(|x| x.is_finite())
            && s.field.iter().all(|x| x.is_finite())
            && s.accel_mps2.norm() > 0.0
            && s.field.norm() > 0.0;
        if !finite {
            return Err(AttitudeError::NotFinite { t_s: s.t_s });
        }
        if let Some(prev) = self.last_t {
            if !(s.t_s > prev) {
                return Err(AttitudeError::TimeOrder {
                    t_s: s.t_s,
                    previous_s: prev,
                });
            }
        }
        self.motion.sample(s.t_s, &s.accel_mps2);
        let first = self.last_t.is_none();
        if first {
            let d0 = -s.accel_mps2.normalize();
            if solve(&d0, &s.accel_mps2, &s.field, 0.0).is_none() {
                return Err(AttitudeError::NoHeading { t_s: s.t_s });
            }
            self.d = d0;
            self.first_t = s.t_s;
        }
        let dt = self.last_t.map_or(0.0, |p| s.t_s - p);
        self.last_t = Some(s.t_s);
        // The marine model takes each fix at its stamp plus MARINE_HOLD_S, whenever it arrived (retrodicted
        // within MARINE_RETRODICT_S): the service, whose fixes come late by the receiver's latency and the
        // host's load, and a replay of its recording, whose fixes come at their stamps, serve the same heading
        // once a fix has arrived. Each at its stamp: the road filter's τ is not observable at sea (measured on
        // the truth model's seaway: it wanders to ±0.5 s with a 1σ of 0.01 s), so the marine model's 1σ carries
        // the offset's prior instead.
        self.marine.sample(s.t_s, &s.accel_mps2, &s.field);
        if self.declared_boat() {
            return self
                .output_seaway(&s, dt)
                .ok_or(AttitudeError::NoHeading { t_s: s.t_s });
        }
        if let Some(a_ne) = self
            .out_served
            .and_then(|d| level_accel(&d, &s.accel_mps2, &s.field, self.psi))
        {
            self.timefit.sample(s.t_s, a_ne);
            self.xtrack.sample(s.t_s, a_ne);
        }
        self.buffer.push_back(Buffered {
            t_s: s.t_s,
            f: s.accel_mps2,
            m: s.field,
        });
        while let Some(b) = self.buffer.front().copied() {
            if b.t_s > s.t_s - self.s.lag_s {
                break;
            }
            self.buffer.pop_front();
            self.filter_step(&b);
        }
        self.output(&s, dt)
            .ok_or(AttitudeError::NoHeading { t_s: s.t_s })
    }

    /// The newest sample's attitude from the lagged state.
    fn output(&mut self, s: &AttitudeSample, dt: f64) -> Option<AttitudeEstimate> {
        self.recent.push(s.t_s, s.accel_mps2, s.field);
        self.recent_short.push(s.t_s, s.accel_mps2, s.field);
        self.swing_misfit = self.undecided_swing_aided();
        if self.seaway || self.undecided_swing() || self.swing_misfit {
            // The seaway model serves from the mixed down served last (its own blend, no jump).
            self.hull_w = 0.0;
            self.course.reset();
            return self.output_seaway(s, dt);
        }
        self.sea_down = None;
        let (at_rest, stop) = self.served_stop(s.t_s);
        let target = self.target_down(s.t_s, stop.as_ref());
        let (out_d, behind) = self.follow_down(&target, stop.is_some(), dt);
        let (e, body, behind) = self.served_body(s, &out_d, stop.is_some(), dt, behind);
        let down = tilted(&out_d, &e, &body);
        let (down, mix_var) = self.undecided_mix(s, &down, dt);
        self.out_served = Some(down);
        let at = solve(&down, &s.accel_mps2, &s.field, 0.0)?;
        let j = sensitivities(&out_d, &e, &body, s)?;
        let tilt_cov = match at_rest {
            Some(st) => self.rest_tilt_cov(&st, &down, behind, s.t_s),
            None => {
                self.force_misfit_cov(
                    s,
                    &e,
                    self.moving_tilt_cov(s.t_s, behind) * self.road_misfit(),
                ) + Matrix2::identity() * self.stop_begun_var(&down)
            }
        } + Matrix2::identity() * mix_var;
        let cov = j * tilt_cov * j.transpose();
        let base = self.s.base_heading_sigma_deg.to_radians();
        let disturbed = self.disturbance_sigma(s, &down, cov[(1, 1)] + cov[(2, 2)]);
        // At rest the tilt is the window's mean, the field each sample's own: its noise across the horizontal
        // field (taken as its spread along the field, which the window measures) turns the heading.
        let field_noise = at_rest.map_or(0.0, |st| {
            let horizontal = (s.field - down * down.dot(&s.field)).norm();
            st.field_sd / horizontal.max(1e-300)
        });
        let heading_sigma =
            (cov[(0, 0)] + base * base + disturbed * disturbed + field_noise * field_noise).sqrt();
        let dynamic = self.dynamic(s, &down, &at);
        let quality = self.quality(s.t_s, at_rest.is_some(), dynamic);
        let true_heading = at.heading_rad + self.s.declination_deg.unwrap_or(0.0).to_radians();
        let mismatch = self.course.sample(s.t_s, true_heading);
        let (heading_sigma, quality) = course::cover(heading_sigma, quality, mismatch);
        let quality = timefit::said(quality, self.timefit.misfit_lag_s());
        Some(AttitudeEstimate {
            t_s: s.t_s,
            heading_deg: wrap_360(at.heading_rad.to_degrees()),
            pitch_deg: at.pitch_rad().to_degrees(),
            roll_deg: at.roll_rad().to_degrees(),
            heading_sigma_deg: heading_sigma.to_degrees(),
            pitch_sigma_deg: cov[(2, 2)].max(0.0).sqrt().to_degrees(),
            roll_sigma_deg: cov[(1, 1)].max(0.0).sqrt().to_degrees(),
            quality,
            dynamic,
            gnss_aided: self.v.is_some(),
        })
    }

    /// [`disturbance_heading_sigma_rad`] for the sample against the served `down` (unit, body axes), the tilt's
    /// variance `tilt_var_rad2` (roll's plus pitch's) part of the dip's noise; 0 without the calibration's
    /// field and dip.
    fn disturbance_sigma(
        &self,
        s: &AttitudeSample,
        down: &Vector3<f64>,
        tilt_var_rad2: f64,
    ) -> f64 {
        let (Some(field_ref), Some(dip_ref)) = (self.s.field_ut, self.s.dip_deg) else {
            return 0.0;
        };
        let field = s.field.norm();
        let dip = (down.dot(&s.field) / field).clamp(-1.0, 1.0).asin();
        let dip_noise = DIP_NOISE_DEG.to_radians();
        disturbance_heading_sigma_rad(
            field,
            dip,
            field_ref,
            dip_ref.to_radians(),
            FIELD_NOISE_FRACTION * field_ref,
            (tilt_var_rad2.max(0.0) + dip_noise * dip_noise).sqrt(),
        )
    }

    /// A stop seen on the newest samples (not the lagged filter's): the accelerometer then measures down
    /// itself, and the served down turns to it within a fraction of a second. Returns the window's
    /// statistics at rest, and those the served down takes: only until the lagged filter has seen the stop
    /// too (it then takes still blocks of its own, and its down is the accelerometer's at rest): at a start
    /// the output must not keep the accelerometer's down, which then includes the first acceleration the
    /// window does not yet see.
    fn served_stop(&mut self, now_s: f64) -> (Option<RecentStats>, Option<RecentStats>) {
        let (stop, long) = self.stop_at_output(now_s);
        self.long_stop_since = match (long, self.long_stop_since) {
            (false, _) => None,
            (true, None) => Some(now_s),
            (true, since @ Some(_)) => since,
        };
        let at_rest = stop;
        if at_rest.is_some() {
            self.last_stop_t = Some(now_s);
        }
        self.stop_since = match (stop, self.stop_since) {
            (None, _) => None,
            (Some(_), None) => Some(now_s),
            (Some(_), since @ Some(_)) => since,
        };
        if self
            .stop_since
            .is_some_and(|t0| now_s - t0 >= SEAWAY_STOP_S)
        {
            self.kind_stop_t = Some(now_s);
        }
        // A hull at sea does not stop: a stop of the long window (its tilt and field steady, which a pure roll
        // about magnetic north is not, though the short window's dip and heading keep still) ends a seaway as
        // the filter's still blocks do.
        if self
            .long_stop_since
            .is_some_and(|t0| now_s - t0 >= SEAWAY_STOP_S)
        {
            self.long_stood_t = Some(now_s);
            self.leave_seaway();
        }
        let filter_has_it = |t0: f64| self.still_block_t.is_some_and(|t| t >= t0);
        let stop = stop.filter(|_| {
            self.stop_since.is_some_and(|t0| {
                let held = now_s - t0;
                if self.toggle(262144) {
                    return held >= STOP_CONFIRM_S
                        && (held < self.s.lag_s + STILL_WINDOW_S || !filter_has_it(t0))
                        && held < STOP_HOLD_MAX_S;
                }
                held >= STOP_CONFIRM_S && (held < STOP_HOLD_MAX_S || filter_has_it(t0))
            })
        });
        (at_rest, stop)
    }

    /// The down the served one moves to: a stop's own, else the filter's carried over its lag. The road's
    /// slope keeps changing over the filter's lag: the filter's down is carried forward to this sample by
    /// the road's curvature over the way, or at its own rate over the last D_RATE_SPAN_S, while GNSS-aided
    /// and moving (the aided down follows the road; unaided, its changes are corrections, not a trend).
    fn target_down(&self, now_s: f64, stop: Option<&RecentStats>) -> Vector3<f64> {
        let span = D_RATE_SPAN_S;
        match (self.filter_t, self.d_history.front()) {
            _ if stop.is_some() => stop.map_or(self.d, |st| -st.f.normalize()),
            (Some(ft), _) if self.speed() > 0.0 => tilted(
                &self.d,
                &basis(&self.d),
                &(self.w * (self.speed() * (now_s - ft))),
            ),
            (Some(ft), Some(&(t0, d0))) if self.v.is_some() && self.moving => {
                let old = self
                    .d_history
                    .iter()
                    .find(|(t, _)| ft - t <= span + 1e-9)
                    .copied()
                    .unwrap_or((t0, d0));
                if ft - old.0 >= 0.5 * span {
                    let rate = (self.d - old.1) / (ft - old.0);
                    (self.d + rate * (now_s - ft)).normalize()
                } else {
                    self.d
                }
            }
            _ => self.d,
        }
    }

    /// The served down follows the target at a bounded rate, so that a correction (a fix after an outage,
    /// the first still block after a manoeuvre) turns the heading smoothly instead of in one step; what is
    /// not yet followed (returned, radians) is counted in the 1σ. A bound on the rate rather than a time
    /// constant: the road's own slope changes (up to a few degrees per second) and the small corrections of
    /// every fix pass at once, where a low-pass delayed them all. The served compliance follows too.
    fn follow_down(&mut self, target: &Vector3<f64>, stop: bool, dt: f64) -> (Vector3<f64>, f64) {
        let frac = match self.out_d {
            Some(prev) if dt > 0.0 => {
                let apart = prev.dot(target).clamp(-1.0, 1.0).acos();
                // At a stop the accelerometer measures the down (to the window's noise, far below what a
                // turn carried): a standing compass goes to it within a tenth of a second.
                let rate = if stop && self.toggle(131072) {
                    30.0
                } else if stop {
                    STILL_MAX_TILT_RATE_OUT_DEG_S
                } else {
                    OUTPUT_MAX_TILT_RATE_DEG_S
                };
                let step = rate.to_radians() * dt;
                if apart > step {
                    step / apart
                } else {
                    1.0
                }
            }
            _ => 0.0,
        };
        let out_d = match self.out_d {
            None => *target,
            Some(prev) => (prev + (target - prev) * frac).normalize(),
        };
        // The compliance's corrections (large while it is learnt) follow with a time constant.
        let frac_k = if dt > 0.0 {
            dt / (OUTPUT_TIME_CONSTANT_S + dt)
        } else {
            0.0
        };
        self.out_k += (self.k - self.out_k) * frac_k;
        self.out_d = Some(out_d);
        (out_d, out_d.dot(target).clamp(-1.0, 1.0).acos())
    }

    /// The body's tilt on its suspension at this sample (the served compliance times the low-passed
    /// specific force, in the tangent basis `e` of the served down), with `behind` grown by what the
    /// served compliance has not yet followed.
    fn served_body(
        &mut self,
        s: &AttitudeSample,
        out_d: &Vector3<f64>,
        stop: bool,
        dt: f64,
        behind: f64,
    ) -> ((Vector3<f64>, Vector3<f64>), Vector2<f64>, f64) {
        let e = basis(out_d);
        let ft = Vector2::new(s.accel_mps2.dot(&e.0), s.accel_mps2.dot(&e.1));
        let alpha = if dt > 0.0 {
            dt / (self.s.compliance_time_constant_s + dt)
        } else {
            1.0
        };
        // The force, not the centripetal acceleration (see [`Kinematics`]): here the filter's velocity is a lag
        // old, and the force is on time (the yard's turns, GNSS 5 Hz, seeds 1-6: 0.338° moving RMS with the
        // centripetal acceleration served, 0.303° with the force).
        let input = self.less_body(&ft, &self.out_k, &self.out_lp);
        self.out_lp += (input - self.out_lp) * alpha;
        // At a stop the accelerometer's down includes the body's tilt: no compliance on top.
        // Faded out and in over STOP_FADE_S: a stop seen and lost again must not jump the heading.
        let fade = if dt > 0.0 { dt / STOP_FADE_S } else { 0.0 };
        self.out_body_w = if stop {
            (self.out_body_w - fade).max(0.0)
        } else {
            (self.out_body_w + fade).min(1.0)
        };
        let body = self.out_k * self.out_lp * self.out_body_w;
        let behind = behind + ((self.k - self.out_k) * self.out_lp).norm();
        (e, body, behind)
    }

    /// At a stop (the window's own down served, or the filter's after it has taken the stop): the tilt's
    /// covariance from the window's mean direction's noise (vibration and the accelerometer's own, over the
    /// samples averaged), what its tests cannot see, and how far the served down is from it. The filter's
    /// covariance after a manoeuvre says nothing of a down the accelerometer measures at rest.
    ///
    /// The acceleration the window's tests cannot see is a braking's end (a creep passes them for a moment): it
    /// is in the samples of the first window that saw the stop, and its share of the window falls to zero as
    /// the window moves on by its own length (then every sample in it was taken after the stop had already
    /// held a whole window). It was a constant 0.02 m/s² (0.12° of tilt, 0.2-0.3° of heading at the truth
    /// model's dips), where the tilt's share of the still heading error from 1 s on is 0.04° (truth-model
    /// harness, yard without GNSS, seeds 1-6): the rest σ was 2.03× the error.
    fn rest_tilt_cov(
        &self,
        st: &RecentStats,
        down: &Vector3<f64>,
        behind: f64,
        now_s: f64,
    ) -> Matrix2<f64> {
        let g2 = self.s.gravity_mps2.powi(2);
        let off = down.dot(&-st.f.normalize()).clamp(-1.0, 1.0).acos();
        let held = self.stop_since.map_or(0.0, |t0| now_s - t0);
        let creep = (1.0 - held / STILL_WINDOW_S).clamp(0.0, 1.0);
        let v = st.sd.powi(2) / st.n / g2
            + (STOP_HIDDEN_ACCEL_MPS2 * creep).powi(2) / g2
            + off * off
            + behind * behind;
        Matrix2::identity() * v
    }

    /// A stop that may have begun before the windows can see it: the newest half of the short window (its
    /// last 0.1 s) has gravity's specific force with little spread (and a fresh GNSS speed, if any, agrees).
    /// The accelerometer may then measure the down already, and the served down's angle from it (squared,
    /// rad²) is what the served down may be off by: after a fast turn without GNSS, 5-10° of heading that
    /// the moving 1σ (the filter's, which the turn's braking has just shrunk) does not hold. 0 otherwise.
    /// Moving on a smooth road this widens the 1σ by the acceleration's tilt: conservative, where the
    /// 1σ under-ran the error in the stop's first 0.2 s.
    fn stop_begun_var(&self, down: &Vector3<f64>) -> f64 {
        if self.toggle(65536) {
            return 0.0;
        }
        let half = &self.recent_short.new;
        let (Some((f, sd)), Some(&(t_first, _, _))) = (half.force(), half.q.front()) else {
            return 0.0;
        };
        let gnss_moving = self
            .newest_fix
            .filter(|(t, _)| t_first - t <= self.s.gnss_timeout_s)
            .is_some_and(|(t, v)| {
                v > STILL_MAX_GNSS_SPEED_MPS + STOP_DECEL_MPS2 * (t_first - t).max(0.0)
            });
        let quiet = (f.norm() - self.s.gravity_mps2).abs() < STILL_MAX_FORCE_ERR_MPS2
            && sd < STILL_SHORT_MAX_SD_MPS2;
        if gnss_moving || !quiet {
            return 0.0;
        }
        let off = down.dot(&-f.normalize()).clamp(-1.0, 1.0).acos();
        off * off
    }

    /// Moving: the state's tilt covariance (road and compliance, and the curvature over the way the lag
    /// spans), plus the random walk over the lag, what the served down has not yet followed, and without
    /// GNSS the acceleration that the accelerometer cannot tell from a slope.
    fn moving_tilt_cov(&self, now_s: f64, behind: f64) -> Matrix2<f64> {
        let ahead = self.filter_t.map_or(0.0, |ft| (now_s - ft) * self.speed());
        let mut g = SMatrix::<f64, 2, 8>::zeros();
        g[(0, 0)] = 1.0;
        g[(1, 1)] = 1.0;
        g[(0, 6)] = ahead;
        g[(1, 7)] = ahead;
        // ∂(K·lp)/∂K: row i takes lp into columns K_i1, K_i2.
        g[(0, 2)] = self.out_lp.x;
        g[(0, 3)] = self.out_lp.y;
        g[(1, 4)] = self.out_lp.x;
        g[(1, 5)] = self.out_lp.y;
        const IDX: [usize; 8] = [0, 1, 2, 3, 4, 5, I_W, I_W + 1];
        let p8 = SMatrix::<f64, 8, 8>::from_fn(|r, c| self.p[(IDX[r], IDX[c])]);
        let mut c = g * p8 * g.transpose();
        // Without GNSS a steady horizontal acceleration is a slope to the accelerometer: what the quiet
        // blocks cannot see is in the 1σ, not in the filter (it is not white: weighting the blocks by it
        // made the tilt worse). From a stop (where the accelerometer measured the down) it builds up as the
        // quiet blocks pull the tilt towards it: its 1σ in proportion to the time, up to
        // UNAIDED_HIDDEN_RAMP_S.
        let hidden = if self.v.is_none() && self.moving {
            let since = self.last_stop_t.map_or(1.0, |t0| {
                ((now_s - t0) / UNAIDED_HIDDEN_RAMP_S)
                    .clamp(0.0, 1.0)
                    .powi(2)
            });
            (UNAIDED_HIDDEN_ACCEL_MPS2 / self.s.gravity_mps2).powi(2) * since
        } else {
            0.0
        };
        let walk = self.walk_rad2_per_s() * self.s.lag_s + behind * behind + hidden;
        c[(0, 0)] += walk;
        c[(1, 1)] += walk;
        c
    }

    /// The accelerometer disagrees with the served down by more than 2°, the heading turns faster than
    /// 3°/s, or the specific force is 0.5 m/s² off gravity's.
    fn dynamic(&mut self, s: &AttitudeSample, down: &Vector3<f64>, at: &Solved) -> bool {
        let apparent = -s.accel_mps2.normalize();
        let disagreement = apparent.dot(down).clamp(-1.0, 1.0).acos();
        if let Some((t0, h0)) = self.out_prev_heading {
            let span = s.t_s - t0;
            if span >= BLOCK_S {
                self.out_heading_rate = angle_diff(at.heading_rad, h0) / span;
                self.out_prev_heading = Some((s.t_s, at.heading_rad));
            }
        } else {
            self.out_prev_heading = Some((s.t_s, at.heading_rad));
        }
        let f_err = (s.accel_mps2.norm() - self.s.gravity_mps2).abs();
        disagreement > 2f64.to_radians()
            || self.out_heading_rate.abs() > 3f64.to_radians()
            || f_err > 0.5
    }

    /// How the heading is being made (the road model's states; the seaway's is its own).
    fn quality(&self, now_s: f64, at_rest: bool, dynamic: bool) -> AttitudeQuality {
        if now_s - self.first_t < 1.0 {
            AttitudeQuality::Initialising
        // A stop the newest window sees (its whole 0.4 s steady, the GNSS speed agreeing) is standing still
        // whatever one sample's `dynamic` says: at idle that flag flips with the vibration, and the quality with it.
        } else if at_rest || (!self.moving && !dynamic) {
            AttitudeQuality::Still
        } else if self.v.is_some() {
            AttitudeQuality::GnssAided
        } else if self.carried || dynamic {
            AttitudeQuality::Carried
        } else {
            AttitudeQuality::Unaided
        }
    }

    /// A stop on the newest samples: the specific force is gravity's (its magnitude, little vibration, its
    /// direction and the field's steady over [`STILL_WINDOW_S`]) and a recent GNSS speed agrees (or there is
    /// none): the window's statistics, else `None`.
    ///
    /// Also whether the [`STILL_WINDOW_S`] window sees the stop (not only the short one).
    fn stop_at_output(&self, now_s: f64) -> (Option<RecentStats>, bool) {
        let gnss = self
            .newest_fix
            .filter(|(t, _)| now_s - t <= self.s.gnss_timeout_s);
        // The specific force is gravity's, and the GNSS speed (if any) agrees with a stop from the window's
        // start on.
        let force = |st: &RecentStats| {
            let agrees = gnss.map(|(t, v)| {
                v <= STILL_MAX_GNSS_SPEED_MPS + STOP_DECEL_MPS2 * (st.t0 - t).max(0.0)
            });
            let sd_max = match agrees {
                Some(false) => return false,
                Some(true) => STILL_MAX_SD_GNSS_MPS2,
                None => STILL_MAX_SD_MPS2,
            };
            (st.f.norm() - self.s.gravity_mps2).abs() < STILL_MAX_FORCE_ERR_MPS2 && st.sd < sd_max
        };
        // The short window judges only a quiet stop: from 0.1 s halves a rough idle's or a GNSS-confirmed
        // stop's vibration makes rates of several degrees per second.
        let short_ok = |st: &RecentStats| {
            force(st)
                && st.sd < STILL_SHORT_MAX_SD_MPS2
                && st.dip_rate < STILL_SHORT_MAX_DIP_RATE_DEG_S.to_radians()
                && st.heading_rate < STILL_SHORT_MAX_HEADING_RATE_DEG_S.to_radians()
        };
        let short = self.recent_short.stats().filter(|_| !self.toggle(2048));
        // A start shows in the short window first: the long one's mean then holds its first acceleration.
        if short.is_some_and(|st| st.sd < STILL_SHORT_MAX_SD_MPS2 && !short_ok(&st)) {
            return (None, false);
        }
        let long = self.recent.stats().filter(|st| {
            force(st)
                && st.tilt_rate < STILL_MAX_TILT_RATE_DEG_S.to_radians()
                && st.field_rate < STILL_MAX_FIELD_RATE_DEG_S.to_radians()
        });
        // Else the short window alone: a stop seen within a quarter of a second, its body still settling.
        (long.or(short.filter(short_ok)), long.is_some())
    }

    /// A boat in a seaway: each sample's own tilt compensation (the road model's random walk cannot follow
    /// the waves' roll, and a hull does not move along its floor), less the module's acceleration from the
    /// GNSS velocity while there are fixes ([`marine`], quality `seaway_gnss`). Without them (quality
    /// `seaway`) the tilt's 1σ is the accelerometer's spread about its slow mean direction (the waves' tilt
    /// and their acceleration: an upper bound). A change of what serves turns the served down over
    /// SEAWAY_BLEND_S, as entering the seaway does.
    fn output_seaway(&mut self, s: &AttitudeSample, dt: f64) -> Option<AttitudeEstimate> {
        let plain = -s.accel_mps2.normalize();
        #[cfg(test)]
        let plain = match self.s.dip_deg.filter(|_| self.toggles & 128 != 0) {
            Some(dip) => on_dip_cone(&plain, &s.field, dip.to_radians()).unwrap_or(plain),
            None => plain,
        };
        // ψ₀ from its prior (the declination; the samples are in the vehicle's axes): the road filter's
        // estimate is not observable at sea either (measured: −23° to +15° on the truth model's seaway with
        // a declination of 0, its 1σ claiming 1°).
        let (psi, psi_sigma) = match self.s.declination_deg {
            Some(d) => (d.to_radians(), PSI_PRIOR_KNOWN_DEG.to_radians()),
            None => (0.0, PSI_PRIOR_UNKNOWN_DEG.to_radians()),
        };
        let aided = self
            .marine
            .down(s.t_s, &s.accel_mps2, &s.field, psi, psi_sigma * psi_sigma);
        let target = aided.map_or(plain, |a| a.down);
        if self.sea_down.is_none() || aided.is_some() != self.sea_aided {
            // Entering, or the GNSS came or went: from the down served last, without a jump.
            self.sea_offset = self.out_served.map_or(Vector3::zeros(), |d| d - target);
            self.sea_blend = 0.0;
            self.sea_blend_s = if self.seaway {
                SEAWAY_BLEND_S
            } else {
                UNDECIDED_BLEND_S
            };
            self.sea_aided = aided.is_some();
        }
        self.sea_blend = (self.sea_blend + dt / self.sea_blend_s).min(1.0);
        let down = (target + self.sea_offset * (1.0 - self.sea_blend)).normalize();
        self.out_served = Some(down);
        let frac = (dt / SEAWAY_MEAN_TIME_S).clamp(0.0, 1.0);
        let mean = match self.sea_down {
            None => plain,
            Some(m) => (m + (plain - m) * frac).normalize(),
        };
        let off = mean.dot(&plain).clamp(-1.0, 1.0).acos();
        let blending = (self.sea_offset * (1.0 - self.sea_blend)).norm();
        self.sea_spread = if self.sea_down.is_none() {
            off * off
        } else {
            self.sea_spread + (off * off - self.sea_spread) * frac
        };
        self.sea_down = Some(mean);
        self.out_d = Some(down);
        let at = solve(&down, &s.accel_mps2, &s.field, 0.0)?;
        let j = sensitivities(&down, &basis(&down), &Vector2::zeros(), s)?;
        let tilt_var = aided.map_or(self.sea_spread, |a| a.tilt_var_rad2);
        let cov = j * (Matrix2::identity() * (tilt_var + blending * blending)) * j.transpose();
        let base = self.s.base_heading_sigma_deg.to_radians();
        let disturbed = self.disturbance_sigma(s, &down, cov[(1, 1)] + cov[(2, 2)]);
        Some(AttitudeEstimate {
            t_s: s.t_s,
            heading_deg: wrap_360(at.heading_rad.to_degrees()),
            pitch_deg: at.pitch_rad().to_degrees(),
            roll_deg: at.roll_rad().to_degrees(),
            heading_sigma_deg: (cov[(0, 0)] + base * base + disturbed * disturbed)
                .sqrt()
                .to_degrees(),
            pitch_sigma_deg: cov[(2, 2)].max(0.0).sqrt().to_degrees(),
            roll_sigma_deg: cov[(1, 1)].max(0.0).sqrt().to_degrees(),
            quality: if aided.is_some() {
                AttitudeQuality::SeawayGnss
            } else {
                AttitudeQuality::Seaway
            },
            dynamic: true,
            gnss_aided: aided.is_some() || self.v.is_some(),
        })
    }

    /// A stop ends a detected seaway (a hull at sea does not stop): the road model restarts from the
    /// accelerometer's mean down, its tilt uncertain again.
    fn leave_seaway(&mut self) {
        if !(self.seaway && self.s.vehicle == VehicleModel::Auto) {
            return;
        }
        self.seaway = false;
        self.nis_mean = 2.0;
        if let Some(d) = self.sea_down {
            self.d = d;
        }
        let tilt0 = 5f64.to_radians();
        for k in 0..N {
            for r in 0..2 {
                self.p[(r, k)] = 0.0;
                self.p[(k, r)] = 0.0;
            }
        }
        self.p[(0, 0)] = tilt0 * tilt0;
        self.p[(1, 1)] = tilt0 * tilt0;
    }

    /// While the vehicle's kind is not known (not declared; no stop seen, no velocity fix, no seaway yet
    /// detected: the swell's latched tests need 10 s), a rotation about a horizontal axis
    /// ([`swell::Swell::rotating`], the rate tests from 3 s, whether or not the swing has turned back yet) is
    /// served by the plain tilt compensation, as a seaway: the road model without a velocity carries its tilt
    /// while a hull rolls (truth-model seaways without GNSS, seeds 1-6: 14.4° RMS before the detection, the
    /// plain 5.3°; seeds 21, 22, 29 20-38° off at 5 s before the first turn back, when only a turn back served
    /// the plain). Not latched: the road model serves again when the swing stops; a vehicle that started
    /// stopped has seen a stop and is never here (`ATT_TOGGLES=4096` turns it off; 1073741824: the turn back
    /// needed, the rate tests alone mixing the plain in at half weight, see `undecided_mix`). The rate tests
    /// never fire on the truth model's roads, yards and cycles without GNSS (started at 0-60 s). A weak swell
    /// under them is served so too where the swing is rigid ([`swell::Swell::rigid_swing`]: the field's
    /// elevation follows the down, whatever the swing's size; truth-model seaway seed 23, 1.5-2°/s: the road
    /// model 4.38° RMS over 5-22.7 s against the plain's 1.8°; `ATT_TOGGLES=268435456` turns it off).
    fn undecided_swing(&self) -> bool {
        #[cfg(test)]
        if self.toggles & 4096 != 0 {
            return false;
        }
        let rotating = if self.toggle(1073741824) {
            self.swell.swinging()
        } else {
            self.swell.rotating() || (!self.toggle(268435456) && self.swell.rigid_swing())
        };
        self.kind_undecided() && self.nis_t.is_none() && self.v.is_none() && rotating
    }

    /// The same swing with GNSS, while the kind is undecided: the seaway path serves (the marine filter, which
    /// takes every fix from the start, once it is aided; else the plain tilt compensation), not the road
    /// model. Since an estimator started while moving must not be a hull, the swell's latched tests wait 10 s
    /// and the fixes' innovations say a seaway only with the swing; at 1 Hz they take longer still, and the
    /// road model served the first 5-10 s of waves (truth-model seaways held out, GNSS 1 Hz 0.3 s: 8.4° RMS
    /// on those samples, the pooled RMS 1.563° → 2.022°). Only while the road model's fixes do not fit (their
    /// NIS's mean over all fixes so far above its 2 degrees of freedom): a car restarted mid-drive swings so
    /// for a moment too (compassd-core's session test, 6.5-9 s), its road model fitting (0.8-1.0), where the
    /// seas' measured 4.5-25 at 1 Hz and 2.1-35 at 5 Hz when the swing is first seen (truth-model seaways 1-6,
    /// 21-30). Once entered it holds while the swing does, whatever the NIS's mean does meanwhile: a dip below
    /// 2 switched the road model back for a moment, and with it its tilt (held out, GNSS 5 Hz: a step of
    /// 18.7°). `ATT_TOGGLES=2097152` turns it off.
    fn undecided_swing_aided(&self) -> bool {
        !self.toggle(2097152)
            && self.kind_undecided()
            && self.nis_t.is_some()
            && (self.swing_misfit || self.misfit_mean > ROAD_FIT_NIS)
            && self.swell.swinging()
    }

    /// The former service of an undecided swing without GNSS, kept for measuring (`ATT_TOGGLES` 1073741824,
    /// never otherwise): while the swell's rate tests say a rotation, the road model's down and the plain tilt
    /// compensation's are mixed with weights `1 − w`, `w`; the mixture's variance adds `w (1 − w) θ²` (θ the
    /// angle between the two) to the tilt's, per axis. The weight turns to [`UNDECIDED_MIX_W`] over
    /// [`UNDECIDED_BLEND_S`] (no jump of the heading) and back when the rotation stops or the kind is decided.
    /// (Its branch with GNSS was removed: the seaway path serves that swing, [`Self::undecided_swing_aided`],
    /// and the branch changed no harness figure to the digit.) Returns the served down and the variance to
    /// add, rad².
    fn undecided_mix(
        &mut self,
        s: &AttitudeSample,
        down: &Vector3<f64>,
        dt: f64,
    ) -> (Vector3<f64>, f64) {
        if !self.toggle(1073741824) {
            return (*down, 0.0);
        }
        // The accelerometer low-passed over UNDECIDED_MIX_LP_S: a sample's own vibration moved the heading by
        // 5° from one sample to the next; a wave's roll moves it by a few tenths of a degree over that time.
        let a = if dt > 0.0 {
            dt / (UNDECIDED_MIX_LP_S + dt)
        } else {
            1.0
        };
        let f = self
            .mix_f
            .map_or(s.accel_mps2, |p| p + (s.accel_mps2 - p) * a);
        self.mix_f = Some(f);
        let plain = -f.try_normalize(1e-12).unwrap_or(s.accel_mps2.normalize());
        let on = self.kind_undecided()
            && self.v.is_none()
            && self.nis_t.is_none()
            && self.swell.rotating();
        let step = if dt > 0.0 {
            UNDECIDED_MIX_W * dt / UNDECIDED_BLEND_S
        } else {
            0.0
        };
        self.hull_w = if on {
            (self.hull_w + step).min(UNDECIDED_MIX_W)
        } else {
            (self.hull_w - step).max(0.0)
        };
        let w = self.hull_w;
        if w <= 0.0 {
            return (*down, 0.0);
        }
        let theta = down.dot(&plain).clamp(-1.0, 1.0).acos();
        let mixed = (down * (1.0 - w) + plain * w)
            .try_normalize(1e-12)
            .unwrap_or(*down);
        (mixed, w * (1.0 - w) * theta * theta)
    }

    /// Whether the vehicle's kind is not known: not declared, no seaway latched, no stop seen (by the output
    /// for [`SEAWAY_STOP_S`], by the filter's still blocks, or by a slow fix). A land vehicle that started
    /// stopped is decided from its first stop on. The output's stop must last as the still blocks' does: a
    /// hull looks still for a moment at the turn of a wave (truth-model seaway seed 24 without GNSS, 0.04 s at
    /// 0.81 s: decided, the road model then served 5-10.9 s at 5.8° RMS against the plain's 1.5°;
    /// `ATT_TOGGLES` 1073741824: any stop).
    fn kind_undecided(&self) -> bool {
        self.s.vehicle == VehicleModel::Auto
            && !self.seaway
            && if self.toggle(1073741824) {
                self.last_stop_t.is_none()
            } else {
                self.kind_stop_t.is_none()
            }
            && self.stood_t.is_none()
            && self.slow_fix_t.is_none()
    }

    /// While the vehicle's kind is undecided ([`Self::kind_undecided`]) and the road model is GNSS-aided: how
    /// far its velocity innovations exceed their prediction, the running mean of their normalised square over
    /// its 2 degrees of freedom (1 where they fit). The moving tilt's covariance is scaled by it (covariance
    /// matching). A hull whose swing is not yet seen shows there (the road model does not follow the waves'
    /// roll, and its own covariance says nothing of it); so does a poor receiver, which is then served with
    /// the 1σ its innovations say. The 1σ only: a high NIS is no evidence of a hull, the seaway's entry needs
    /// the waves' swing ([`Self::track_nis`]). `ATT_TOGGLES=1048576` turns it off.
    fn road_misfit(&self) -> f64 {
        if self.toggle(1048576)
            || !self.kind_undecided()
            || self.v.is_none()
            || self.nis_t.is_none()
        {
            return 1.0;
        }
        (self.misfit_matched_mean / 2.0).max(1.0)
    }

    /// The moving tilt's covariance `model` (tangent basis `e` of the served down) where the served down's
    /// misfit against the fixes ([`xtrack`]: the levelled force against the fixes' change of velocity) says
    /// more, while the kind is undecided and the road model is GNSS-aided: the part of the measured covariance
    /// beyond the model's is added. A hull's roll that the road model does not follow shows there (truth-model
    /// seaways: 0 → 6° off over 5-8 s with a 1σ of 1.5°), where its NIS stays low for a calm sea's first
    /// seconds. On land the misfit is the fixes' and the accelerometer's noise, which the measurement takes out:
    /// the model's covariance stands. `ATT_TOGGLES=134217728` turns it off.
    fn force_misfit_cov(
        &self,
        s: &AttitudeSample,
        e: &(Vector3<f64>, Vector3<f64>),
        model: Matrix2<f64>,
    ) -> Matrix2<f64> {
        if self.toggle(134217728)
            || !self.kind_undecided()
            || self.v.is_none()
            || self.nis_t.is_none()
        {
            return model;
        }
        let Some(c_ne) = self.xtrack.tilt_cov_ne(s.t_s, self.s.gravity_mps2) else {
            return model;
        };
        let Some(down) = self.out_served else {
            return model;
        };
        let Some((east, north)) = level_axes(&down, &s.field) else {
            return model;
        };
        // The true NE axes in the body (as `level_accel` turns them by ψ₀); a tilt error ε (body, across the
        // down) puts g·ε into the levelled force.
        let (sn, cs) = self.psi.sin_cos();
        let n_b = north * cs - east * sn;
        let e_b = north * sn + east * cs;
        let m = Matrix2::new(e.0.dot(&n_b), e.0.dot(&e_b), e.1.dot(&n_b), e.1.dot(&e_b));
        let c_e = m * c_ne * m.transpose();
        model + xtrack::psd(&(c_e - model))
    }

    /// The variance a velocity fix's horizontal component is taken with by the road model, m²/s²: the
    /// declared noise, or what the fixes' innovations show beyond their prediction where that is more
    /// (covariance matching over about [`FIX_NOISE_FIXES`] fixes). A receiver noisier than declared (1 Hz,
    /// 0.3 m/s against 0.08 m/s) was taken as exact: a quarter of its fixes fell outside the χ² gate at
    /// 99.9 %, `τ` and the antenna's offset ended confidently wrong (`r_y` 2.6 ± 0.5 m, truth 0), and the
    /// heading with GNSS was worse than without (truth-model roads 21-30 from 30 s: 2.77° against 2.17°).
    /// `ATT_TOGGLES=2147483648`: the declared noise only.
    fn fix_noise_var(&self) -> f64 {
        let declared = self.s.gnss_velocity_sigma_mps.powi(2);
        if self.toggle(2147483648) {
            return declared;
        }
        declared.max(self.fix_excess)
    }

    /// Whether the plain tilt compensation serves (a boat, declared or detected; see [`VehicleModel`]).
    pub fn seaway(&self) -> bool {
        self.seaway
    }

    /// Follows the velocity fixes' normalised innovation square and switches the seaway model on or off
    /// (with hysteresis), unless the vehicle is declared.
    /// `chi2` is the fix's NIS with the declared noise (the seaway's and the undecided kind's tests: a hull's
    /// misfit must not be taken for a receiver's noise), `chi2_matched` with the noise its innovations show
    /// ([`Self::fix_noise_var`]; the 1σ's [`Self::road_misfit`]).
    fn track_nis(&mut self, chi2: f64, chi2_matched: f64, dt_s: f64) {
        if !(chi2.is_finite() && chi2_matched.is_finite()) {
            return;
        }
        let frac = (dt_s / NIS_TIME_S).clamp(0.0, 1.0);
        // One wild fix must not count for ten seconds: each is capped at the gate's χ².
        self.nis_mean += (chi2.min(4.0 * CHI2_2_999) - self.nis_mean) * frac;
        if let Some(now) = self.nis_t {
            let since = *self.misfit_since.get_or_insert(now);
            let w = if dt_s > 0.0 {
                (dt_s / NIS_TIME_S.min(now - since + dt_s)).min(1.0)
            } else {
                1.0
            };
            self.misfit_mean += (chi2.min(4.0 * CHI2_2_999) - self.misfit_mean) * w;
            self.misfit_matched_mean +=
                (chi2_matched.min(4.0 * CHI2_2_999) - self.misfit_matched_mean) * w;
        }
        // A hull at sea does not stop: no seaway within SEAWAY_NO_STOP_S of a slow fix (a yard's tight
        // manoeuvres between stops also strain the road model).
        let stopped = match (self.slow_fix_t, self.nis_t) {
            (Some(a), Some(b)) => b - a < SEAWAY_NO_STOP_S,
            _ => false,
        };
        match self.s.vehicle {
            // Latched until a stop (`leave_seaway`): in a seaway the road model's own innovations stay
            // large, whatever the sea does.
            VehicleModel::Auto => {
                // The excess says a seaway only once it averages CLIMB_EXCESS_TIME_S of climbs: the first
                // climb of an estimator started while moving set it alone and said seaway at once (truth-model
                // roads started at 30 or 60 s, GNSS 5 Hz).
                let climb_off = self.climb_excess
                    > SEAWAY_CLIMB_EXCESS_RAD * SEAWAY_CLIMB_EXCESS_RAD
                    && self
                        .climb_since
                        .zip(self.climb_t)
                        .is_some_and(|(a, b)| b - a >= CLIMB_EXCESS_TIME_S);
                // A high NIS or climb excess says only that the road model does not fit (a poor receiver, a
                // clock step, a wrong mount do as well as a hull): it says a seaway only with the waves' own
                // evidence, a swing that turns back within SEAWAY_WAVE_RECENT_S (`ATT_TOGGLES=524288`: without).
                let waves = self.toggle(524288)
                    || self.swell.swinging()
                    || self
                        .wave_t
                        .zip(self.filter_t)
                        .is_some_and(|(w, f)| f - w <= SEAWAY_WAVE_RECENT_S);
                if (self.nis_mean > SEAWAY_NIS_ON || climb_off) && !stopped && waves {
                    #[cfg(test)]
                    if !self.seaway && std::env::var("ATT_DEBUG_WHY").is_ok() {
                        println!(
                            "WHY nis {:?} nis {:.1} climb {climb_off}",
                            self.nis_t, self.nis_mean
                        );
                    }
                    self.seaway = true;
                }
            }
            VehicleModel::Land => self.seaway = false,
            VehicleModel::Boat => self.seaway = true,
        }
    }

    /// A hull in a seaway is told by its swing (the field turning with the accelerometer, see
    /// [`swell`]): the plain tilt compensation then serves until the vehicle stops (a hull at sea does not;
    /// as with the GNSS's detection, a calm spell does not end it: the road model then has no tilt to
    /// carry). With GNSS too: the swing is the samples' and says a hull as well with fixes as without, often
    /// sooner than the fixes' innovations ([`Self::track_nis`]) do (truth-model seaways 21-30, GNSS 5 Hz: the
    /// seaway model on 86.4 % → 99.9 % of moving, 1.684° → 1.499°; never on its roads, yards and cycles,
    /// seeds 1-6 and 21-30; `ATT_TOGGLES=512` leaves the swell to the unaided as before).
    fn track_swell(&mut self, now_s: f64) {
        #[cfg(test)]
        let with_gnss = self.toggles & 512 == 0;
        #[cfg(not(test))]
        let with_gnss = true;
        if self.s.vehicle != VehicleModel::Auto || (self.v.is_some() && !with_gnss) {
            return;
        }
        #[cfg(test)]
        if self.toggles & 2 != 0 {
            return;
        }
        // The output's long stop counts too ([`Self::served_stop`]): the filter's still blocks also
        // need the apparent dip within 1° of the local one, which a car whose own iron was never swung does not
        // keep (the vehicle scenario: 56-80° against 62°), and its yaws between stops then move the field's
        // elevation as a hull's roll does.
        let stopped = self
            .stood_t
            .into_iter()
            .chain(self.slow_fix_t)
            .chain(self.long_stood_t)
            .any(|t| now_s - t < SEAWAY_NO_STOP_S);
        if !self.seaway && !stopped && self.swell.looks_like_a_seaway() {
            #[cfg(test)]
            if std::env::var("ATT_DEBUG_WHY").is_ok() {
                println!(
                    "WHY swell {now_s:.1} age {:.1} {}",
                    self.swell.age_s(),
                    self.swell.why()
                );
            }
            self.seaway = true;
        }
    }

    /// The speed that moves the down along the road's curvature: the horizontal velocity's while moving
    /// and GNSS-aided, else zero.
    fn speed(&self) -> f64 {
        match self.v {
            Some(v) if self.moving && self.on_floor() => v.norm(),
            _ => 0.0,
        }
    }

    /// Whether the vehicle moves along its floor, by the climb's innovations (see [`Self::apply_climb`]).
    fn on_floor(&self) -> bool {
        let recent = match (self.climb_t, self.filter_t) {
            (Some(c), Some(f)) => f - c <= CLIMB_RECENT_S,
            _ => false,
        };
        recent && self.climb_excess <= CLIMB_EXCESS_MAX_RAD * CLIMB_EXCESS_MAX_RAD
    }

    /// Off a road (a boat in waves) the road's curvature means nothing: it is forgotten.
    fn forget_curvature(&mut self) {
        self.w = Vector2::zeros();
        for k in 0..N {
            for r in I_W..I_W + 2 {
                self.p[(r, k)] = 0.0;
                self.p[(k, r)] = 0.0;
            }
        }
        let w0 = CURVATURE_SIGMA_DEG_PER_M.to_radians();
        self.p[(I_W, I_W)] = w0 * w0;
        self.p[(I_W + 1, I_W + 1)] = w0 * w0;
    }

    fn walk_rad2_per_s(&self) -> f64 {
        // A larger walk while moving unaided (1.5°/√s while carried) brought the truth model's road drives
        // without GNSS from 76 % to 90 % within 2σ, but this file's car seed 1 from 3.77° to 4.60° moving
        // RMS (the quiet blocks then weigh more, steady accelerations hidden in them too): not taken.
        let w = if self.moving {
            self.s.tilt_walk_moving_deg_per_sqrt_s
        } else {
            self.s.tilt_walk_still_deg_per_sqrt_s
        };
        w.to_radians().powi(2)
    }

    /// The horizontal acceleration of a buffered sample at the state, and its Jacobian with respect to the
    /// error states `δ`, `K` and `ψ₀` (columns 0-6; the others are zero).
    fn accel_and_jacobian(&self, b: &Buffered) -> Option<(Solved, SMatrix<f64, 2, N>)> {
        let e = basis(&self.d);
        let body = self.k * self.lp;
        let s0 = solve(&tilted(&self.d, &e, &body), &b.f, &b.m, self.psi)?;
        let h = 1e-5;
        let mut j = SMatrix::<f64, 2, N>::zeros();
        for c in 0..2 {
            let mut dp = body;
            dp[c] += h;
            let ap = level_accel(&tilted(&self.d, &e, &dp), &b.f, &b.m, self.psi)?;
            let col = (ap - s0.a_ne) / h;
            j[(0, I_D1 + c)] = col.x;
            j[(1, I_D1 + c)] = col.y;
        }
        // δ_body = δ + K·lp: ∂a/∂K_ij = ∂a/∂δ_i · lp_j.
        for i in 0..2 {
            for jj in 0..2 {
                let col = I_K + 2 * i + jj;
                j[(0, col)] = j[(0, I_D1 + i)] * self.lp[jj];
                j[(1, col)] = j[(1, I_D1 + i)] * self.lp[jj];
            }
        }
        j[(0, I_PSI)] = -s0.a_ne.y;
        j[(1, I_PSI)] = s0.a_ne.x;
        Some((s0, j))
    }

    /// `ATT_DEBUG_SWELL` (a diagnosis in the tests): the swell detector's terms once a second.
    #[cfg(test)]
    fn debug_swell(&self, t_s: f64) {
        if std::env::var("ATT_DEBUG_SWELL").is_ok() && (t_s * 100.0).round() as i64 % 100 == 0 {
            let sw = &self.swell;
            println!(
            "swell {:.0} s: swing {:.2}° dip {:.2}° rf {:.2}°/s rm {:.2}°/s ratio dip {:.2} rates {:.2} v {} em {:.2}° ed {:.2}° rho {:.3} corr {:.2} since_stop {:.1} emrate {:.2} xcorr {:.2} ee {:.2}°/s me {:.2}°/s swinging {}",
            t_s,
            sw.swing2.sqrt().to_degrees(),
            sw.dip2.sqrt().to_degrees(),
            sw.f_rate2.sqrt().to_degrees(),
            sw.m_rate2.sqrt().to_degrees(),
            (sw.dip2 / sw.swing2.max(1e-12)).sqrt(),
            (sw.m_rate2 / sw.f_rate2.max(1e-12)).sqrt(),
            self.v.is_some(),
            sw.em2.sqrt().to_degrees(),
            sw.ed2.sqrt().to_degrees(),
            sw.em2 / sw.ed2.max(1e-12),
            sw.emd / (sw.em2 * sw.ed2).sqrt().max(1e-12),
            self.still_block_t.map_or(t_s, |t| t_s - t),
            sw.em_rate2.sqrt().to_degrees(),
            sw.cross_rate_correlation(),
            sw.ee_rate2.sqrt().to_degrees(),
            sw.me_rate2.sqrt().to_degrees(),
            sw.swinging()
        );
            let (ed, res, ee, resx) = sw.rigid_parts();
            println!(
                "rigid {t_s:.0} s: ed {ed:.2}° res {res:.2} ee {ee:.2}° resx {resx:.2} rigid {} undecided {} v {}",
                sw.rigid_swing(),
                self.kind_undecided(),
                self.v.is_some()
            );
        }
    }

    fn filter_step(&mut self, b: &Buffered) {
        let dt = match self.filter_t {
            None => 0.0,
            Some(t) => b.t_s - t,
        };
        if dt > MAX_SAMPLE_GAP_S {
            self.drop_velocity();
        }
        let dt = dt.min(MAX_SAMPLE_GAP_S);
        self.filter_t = Some(b.t_s);
        self.swell.push(b.t_s, &b.f, &b.m);
        // Only once the swell has settled: in its first seconds a land vehicle's turn swings as a hull does
        // (truth-model road seed 22 started at 30 s, a poor receiver: the climb's excess said seaway at 7.7 s).
        if self.swell.settled() && self.swell.swinging() {
            self.wave_t = Some(b.t_s);
        }
        #[cfg(test)]
        self.debug_swell(b.t_s);
        self.track_swell(b.t_s);
        if !self.on_floor() {
            self.forget_curvature();
        }
        // The road's slope changes along the way: the down moves by the curvature over the distance.
        let ds = self.speed() * dt;
        if ds > 0.0 {
            let e = basis(&self.d);
            self.d = tilted(&self.d, &e, &(self.w * ds));
            self.w *= (-ds / CURVATURE_LENGTH_M).exp();
        }
        if self
            .d_history
            .back()
            .is_none_or(|(t, _)| b.t_s - t >= BLOCK_S)
        {
            self.d_history.push_back((b.t_s, self.d));
            while self.d_history.len() > (D_RATE_SPAN_S / BLOCK_S) as usize + 2 {
                self.d_history.pop_front();
            }
        }
        let e = basis(&self.d);
        let ft = Vector2::new(b.f.dot(&e.0), b.f.dot(&e.1));
        let alpha = if dt > 0.0 {
            dt / (self.s.compliance_time_constant_s + dt)
        } else {
            1.0
        };
        self.m_history.push_back((b.t_s, b.m));
        while self
            .m_history
            .front()
            .is_some_and(|(t, _)| *t < b.t_s - 2.0 * LEVER_RATE_HALF_SPAN_S)
        {
            self.m_history.pop_front();
        }
        let kin = self.filter_kinematics(b);
        let input = compliance_input(&self.less_body(&ft, &self.k, &self.lp), kin.as_ref());
        self.lp += (input - self.lp) * alpha;
        let Some((s0, j)) = self.accel_and_jacobian(b) else {
            return;
        };
        let lever_on = self.r_estimated || self.r != Vector3::zeros();
        // Propagation: v̇ = a(x); F = I + dt·∂v̇/∂x on the velocity rows.
        if let Some(v) = self.v.as_mut() {
            *v += s0.a_ne * dt;
        }
        if dt > 0.0 {
            // The direction of travel in the tangent basis (azimuth from the velocity, the heading and ψ₀).
            let u = self.v.map_or_else(Vector2::x, |v| {
                travel_direction(&self.d, &v, self.psi, s0.heading_rad)
            });
            self.propagate(&j, dt, &u);
        }
        // Fixes whose time (with the estimated offset) has come: the antenna's velocity, the module's plus the
        // lever arm's.
        let due = self
            .fixes
            .front()
            .is_some_and(|fix| fix.t_s + self.tau <= b.t_s);
        while self
            .heading_history
            .front()
            .is_some_and(|(t, _, _)| *t < b.t_s - 2.0 * LEVER_RATE_HALF_SPAN_S)
        {
            self.heading_history.pop_front();
        }
        let lever = if lever_on && due {
            self.lever_input(b, &s0, kin.as_ref())
                .and_then(|inp| self.lever(&inp))
        } else {
            None
        };
        // Always: the compliance's input takes the direction of travel from its newest heading.
        self.heading_history
            .push_back((b.t_s, s0.heading_rad, self.lp));
        while let Some(fix) = self.fixes.front().copied() {
            if fix.t_s + self.tau > b.t_s {
                break;
            }
            self.fixes.pop_front();
            self.apply_fix(&fix, b.t_s, &s0, lever.as_ref());
        }
        if self
            .last_fix_used_filter_t
            .is_some_and(|t| b.t_s - t > self.s.gnss_timeout_s)
        {
            self.drop_velocity();
        }
        // GNSS-aided, a still block is taken only inside a stop that the newest samples still see (the
        // lag looks ahead): at a start the first second rolls below the track's speed with an acceleration
        // that a block cannot see (measured on the truth model's roads, seeds 1-6, with every slow aided
        // block taken: moving RMS 0.805° against 0.668° without them; still 0.379° against 0.196°).
        // The stop is the 0.4 s window's (its tilt and field rates steady), not the 0.2 s one's, which serves
        // the output sooner but passes a braking's last creep and a start's first roll (road seeds 1-6, GNSS
        // 5 Hz: 38 still blocks taken at a true acceleration above 0.02 m/s² against 28; moving RMS 0.711° ->
        // 0.682°; `ATT_TOGGLES` 16384 takes the short window's stop as before). The road's figure is that
        // sensitive to which blocks a stop gives: starting them 0.1 s later (32768) moves seed 5 by 0.24°.
        let since = if self.toggle(16384) {
            self.stop_since
        } else {
            self.long_stop_since
        };
        let shift = if self.toggle(32768) { 0.1 } else { 0.0 };
        let in_stop = since.is_some_and(|t0| b.t_s >= t0 + shift);
        if self.v.is_none() {
            self.detector(b, &s0, &j, false);
        } else if !self.moving && in_stop {
            self.carried = false;
            self.detector(b, &s0, &j, true);
        } else {
            self.carried = false;
            self.block = Block::default();
            self.history.clear();
        }
    }

    /// The tangent specific force `ft` less gravity's share of the body's own tilt on its suspension `k·lp`
    /// (m/s², tangent basis of the road's down): the vehicle's acceleration, which is what a suspension leans
    /// with (in a steady corner the force is `1 + g·|K|`, about 9 %, larger). A land vehicle's only
    /// ([`Self::land_compliance`]).
    fn less_body(&self, ft: &Vector2<f64>, k: &Matrix2<f64>, lp: &Vector2<f64>) -> Vector2<f64> {
        if self.land_compliance() {
            ft + k * lp * self.s.gravity_mps2
        } else {
            *ft
        }
    }

    /// Whether the compliance's input is a land vehicle's acceleration ([`Self::less_body`],
    /// [`Kinematics`]): declared so, or seen to stop and not a seaway. Until then (and for a hull) it is the
    /// tangent force as it is: the road model that serves an undecided hull follows the accelerometer's roll
    /// a little through it, which the waves' roll needs (truth-model seaways 21-30, GNSS 5 Hz, undecided:
    /// 69 % within 2σ with the body's share taken out, 55 % with the centripetal acceleration too, 84 % with
    /// the force). `ATT_TOGGLES` 33554432: never.
    fn land_compliance(&self) -> bool {
        !self.toggle(33554432)
            && match self.s.vehicle {
                VehicleModel::Land => true,
                VehicleModel::Boat => false,
                VehicleModel::Auto => !self.seaway && !self.kind_undecided(),
            }
    }

    /// The motion at the filter's sample `b` for the compliance's input (see [`Kinematics`]): the direction of
    /// travel at the previous sample's heading, the speed times the heading's rate by central differences over
    /// ±[`LEVER_RATE_HALF_SPAN_S`] (the field of the sample before and of a buffered one after, both at the
    /// present tilt: [`yaw_rate`]). None but for a land vehicle ([`Self::land_compliance`]), without a
    /// velocity (the tangent force serves), or with `ATT_TOGGLES` 67108864 (the centripetal acceleration off).
    fn filter_kinematics(&self, b: &Buffered) -> Option<Kinematics> {
        if !self.land_compliance() || self.toggle(67108864) {
            return None;
        }
        let v = self.v?;
        let &(_, heading, _) = self.heading_history.back()?;
        let h = LEVER_RATE_HALF_SPAN_S;
        let &(t0, m0) = self
            .m_history
            .iter()
            .rev()
            .find(|(t, _)| *t <= b.t_s - h)
            .or(self.m_history.front())?;
        let e = basis(&self.d);
        let body = tilted(&self.d, &e, &(self.k * self.lp));
        let rate = self
            .buffer
            .iter()
            .find(|x| x.t_s >= b.t_s + h)
            .or(self.buffer.back())
            .and_then(|x| yaw_rate(&body, &m0, &x.m, x.t_s - t0))
            .unwrap_or(0.0);
        Some(Kinematics {
            along: travel_direction(&self.d, &v, self.psi, heading),
            lateral_mps2: v.norm() * rate,
        })
    }

    /// The body's rates at the filter's sample `b` for the antenna's lever arm, by central differences over
    /// ±[`LEVER_RATE_HALF_SPAN_S`] (the filter runs behind: the samples after `b` are buffered): the heading's
    /// (the headings the filter solved before, and a buffered sample's after, solved at the present tilt), and
    /// the compliance input's (the low-pass run on over the buffered samples: one sample's vibration would be
    /// its noise).
    fn lever_input(
        &self,
        b: &Buffered,
        s0: &Solved,
        kin: Option<&Kinematics>,
    ) -> Option<LeverInput> {
        let h = LEVER_RATE_HALF_SPAN_S;
        let past = self
            .heading_history
            .iter()
            .rev()
            .find(|(t, _, _)| *t <= b.t_s - h)
            .or(self.heading_history.front())
            .copied()
            .unwrap_or((b.t_s, s0.heading_rad, self.lp));
        let e = basis(&self.d);
        let body = tilted(&self.d, &e, &(self.k * self.lp));
        let tc = self.s.compliance_time_constant_s;
        let (mut t, mut lp, mut last) = (b.t_s, self.lp, None);
        for x in self.buffer.iter() {
            let dt = x.t_s - t;
            let ft = Vector2::new(x.f.dot(&e.0), x.f.dot(&e.1));
            lp +=
                (compliance_input(&self.less_body(&ft, &self.k, &lp), kin) - lp) * (dt / (tc + dt));
            t = x.t_s;
            last = Some(x);
            if x.t_s >= b.t_s + h {
                break;
            }
        }
        let future = match last {
            Some(x) => (x.t_s, solve(&body, &x.f, &x.m, 0.0)?.heading_rad, lp),
            None => (b.t_s, s0.heading_rad, self.lp),
        };
        let span = future.0 - past.0;
        let (heading_rate, lp_rate) = if span > 0.0 {
            (
                angle_diff(future.1, past.1) / span,
                (future.2 - past.2) / span,
            )
        } else {
            (0.0, Vector2::zeros())
        };
        #[allow(unused_mut)]
        let mut inp = LeverInput {
            heading_rate,
            lp_rate,
            road_rate: self.road_rate(b.t_s),
            m: b.m,
        };
        #[cfg(test)]
        if self.toggles & 4 != 0 {
            inp.lp_rate = Vector2::zeros();
            inp.road_rate = Vector2::zeros();
        }
        #[cfg(test)]
        if self.toggles & 32 != 0 {
            inp.lp_rate = Vector2::zeros();
        }
        #[cfg(test)]
        if self.toggles & 64 != 0 {
            inp.road_rate = Vector2::zeros();
        }
        #[cfg(test)]
        if self.toggles & 16 != 0 {
            inp.heading_rate = 0.0;
        }
        Some(inp)
    }

    /// The road down's rate at filter time `now_s` in its tangent basis, rad/s: the curvature times the speed
    /// on the floor, else (GNSS-aided and moving) the filter's down's own rate over the last
    /// [`D_RATE_SPAN_S`], as [`Self::target_down`] carries it.
    fn road_rate(&self, now_s: f64) -> Vector2<f64> {
        if self.speed() > 0.0 {
            return self.w * self.speed();
        }
        let old = self
            .d_history
            .iter()
            .find(|(t, _)| now_s - t <= D_RATE_SPAN_S + 1e-9);
        match old {
            Some(&(t0, d0))
                if self.v.is_some() && self.moving && now_s - t0 >= 0.5 * D_RATE_SPAN_S =>
            {
                let e = basis(&self.d);
                let rate = (self.d - d0) / (now_s - t0);
                Vector2::new(rate.dot(&e.0), rate.dot(&e.1))
            }
            _ => Vector2::zeros(),
        }
    }

    /// The antenna's velocity relative to the module at the state ([`lever_velocity`]) and its Jacobian (the
    /// tilt and the compliance by forward differences, as an injection moves them; `ψ₀` in closed form).
    fn lever(&self, inp: &LeverInput) -> Option<Lever> {
        let r = self.r;
        let at =
            |d: &Vector3<f64>, k: &Matrix2<f64>| lever_velocity(d, k, &self.lp, self.psi, &r, inp);
        let l0 = at(&self.d, &self.k)?;
        let ne = l0.xy();
        let h = 1e-6;
        let mut j = SMatrix::<f64, 2, N>::zeros();
        let e = basis(&self.d);
        for c in 0..2 {
            let mut dp = Vector2::zeros();
            dp[c] = h;
            let col = (at(&tilted(&self.d, &e, &dp), &self.k)?.xy() - ne) / h;
            j[(0, I_D1 + c)] = col.x;
            j[(1, I_D1 + c)] = col.y;
        }
        for c in 0..4 {
            let mut k = self.k;
            k[(c / 2, c % 2)] += h;
            let col = (at(&self.d, &k)?.xy() - ne) / h;
            j[(0, I_K + c)] = col.x;
            j[(1, I_K + c)] = col.y;
        }
        j[(0, I_PSI)] = -ne.y;
        j[(1, I_PSI)] = ne.x;
        // The offset: ω × r is linear in r, so each column is the lever of a unit arm.
        let mut j_down_r = Vector3::zeros();
        if self.r_estimated {
            for c in 0..3 {
                let col = lever_velocity(
                    &self.d,
                    &self.k,
                    &self.lp,
                    self.psi,
                    &Vector3::ith(c, 1.0),
                    inp,
                )?;
                j[(0, I_R + c)] = col.x;
                j[(1, I_R + c)] = col.y;
                j_down_r[c] = col.z;
            }
        }
        Some(Lever {
            ne,
            down: l0.z,
            j,
            j_down_r,
        })
    }

    /// Propagates the covariance over `dt`; `u` is the direction of travel in the tangent basis (unit).
    fn propagate(&mut self, j: &SMatrix<f64, 2, N>, dt: f64, u: &Vector2<f64>) {
        let aided = self.v.is_some();
        // F·P·Fᵀ with F = I + A: the velocity rows A[v, c] = dt·J[c] for c in δ, K, ψ (when aided); the tilt
        // rows A[δ, κ] = ds·I; the curvature's rows A[κ, κ] = (φ − 1)·I, φ = exp(−ds/L), ds the way travelled.
        let ds = self.speed() * dt;
        let phi = (-ds / CURVATURE_LENGTH_M).exp();
        // In place (P is 16×16: a copy per sample showed in the profile); the velocity's Jacobian has only the
        // columns δ, K, ψ (0..I_V).
        let jd = j.fixed_columns::<I_V>(0) * dt;
        let walk = self.walk_rad2_per_s() * dt;
        let q_accel = self.s.accel_noise_mps2_per_sqrt_hz.powi(2) * dt;
        let p = &mut self.p;
        // Rows: P₁ = F·P (the velocity rows from P's δ, K, ψ rows; then the tilt's from the curvature's, which
        // the velocity rows did not change).
        if aided {
            let rows = jd * p.fixed_rows::<I_V>(0); // 2×N
            for r in 0..2 {
                for c in 0..N {
                    p[(I_V + r, c)] += rows[(r, c)];
                }
            }
        }
        if ds > 0.0 {
            for r in 0..2 {
                for c in 0..N {
                    let w = p[(I_W + r, c)];
                    p[(I_D1 + r, c)] += ds * w;
                    p[(I_W + r, c)] = w * phi;
                }
            }
        }
        // Columns: P₂ = P₁·Fᵀ.
        if aided {
            let cols = p.fixed_columns::<I_V>(0) * jd.transpose(); // N×2
            for r in 0..N {
                for c in 0..2 {
                    p[(r, I_V + c)] += cols[(r, c)];
                }
            }
        }
        if ds > 0.0 {
            for r in 0..N {
                for c in 0..2 {
                    let w = p[(r, I_W + c)];
                    p[(r, I_D1 + c)] += ds * w;
                    p[(r, I_W + c)] = w * phi;
                }
            }
        }
        // The curvature's noise along the way, 2σ²/L per metre (keeps its 1σ at σ), and only in the slope
        // along the direction of travel (the one the climb sees): a noise across it too, i.e. in the road's
        // bank, took the body's roll in a fast corner for the road's (truth-model drives seeds 1-12, moving
        // RMS: 0.720° with it isotropic, 0.719° with 30 % of it across, 0.708° without).
        let qw = 2.0 * CURVATURE_SIGMA_DEG_PER_M.to_radians().powi(2) / CURVATURE_LENGTH_M * ds;
        let qm = u * u.transpose();
        for r in 0..2 {
            for c in 0..2 {
                p[(I_W + r, I_W + c)] += qw * qm[(r, c)];
            }
        }
        p[(0, 0)] += walk;
        p[(1, 1)] += walk;
        for i in I_K..I_K + 4 {
            p[(i, i)] += 1e-8 * dt;
        }
        p[(I_PSI, I_PSI)] += 1e-3f64.to_radians().powi(2) * dt;
        if aided {
            p[(I_V, I_V)] += q_accel;
            p[(I_V + 1, I_V + 1)] += q_accel;
        }
        p[(I_TAU, I_TAU)] += 1e-6 * dt;
        p[(I_MU, I_MU)] += 1e-3f64.to_radians().powi(2) * dt;
        symmetrise(p);
    }

    fn drop_velocity(&mut self) {
        if self.v.take().is_some() {
            for k in 0..N {
                for r in I_V..I_V + 2 {
                    self.p[(r, k)] = 0.0;
                    self.p[(k, r)] = 0.0;
                }
            }
        }
        self.last_fix_used_filter_t = None;
    }

    /// The velocity started from a fix, `v` the antenna's less the lever's: its 1σ the fix's, and, while the
    /// antenna's offset is estimated, the lever's share of it (`v = z − J_r·r`: correlated with `r`).
    fn start_velocity(&mut self, v: Vector2<f64>, lever: Option<&Lever>) {
        self.v = Some(v);
        for k in 0..N {
            for r in I_V..I_V + 2 {
                self.p[(r, k)] = 0.0;
                self.p[(k, r)] = 0.0;
            }
        }
        if let Some(l) = lever.filter(|_| self.r_estimated) {
            let jr = l.j.fixed_view::<2, 3>(0, I_R).into_owned();
            let cross = -jr * self.p.fixed_view::<3, N>(I_R, 0);
            for r in 0..2 {
                for c in 0..N {
                    self.p[(I_V + r, c)] = cross[(r, c)];
                    self.p[(c, I_V + r)] = cross[(r, c)];
                }
            }
            let pvv = jr * self.p.fixed_view::<3, 3>(I_R, I_R) * jr.transpose();
            self.p.fixed_view_mut::<2, 2>(I_V, I_V).copy_from(&pvv);
        }
        let var = self.fix_noise_var();
        self.p[(I_V, I_V)] += var;
        self.p[(I_V + 1, I_V + 1)] += var;
    }

    /// A fix of the antenna's velocity: `lever`, its velocity relative to the module (none: at the module).
    fn apply_fix(&mut self, fix: &GnssFix, now_s: f64, s0: &Solved, lever: Option<&Lever>) {
        let Some((n, e)) = fix.velocity_ne_mps() else {
            return;
        };
        let z = Vector2::new(n, e);
        let lever_ne = lever.map_or_else(Vector2::zeros, |l| l.ne);
        let sigma = self.s.gnss_velocity_sigma_mps;
        // The fix's velocity at the filter's time: back by the acceleration over the little way past it.
        let since = now_s - (fix.t_s + self.tau);
        let Some(v) = self.v else {
            // First fix (or after an outage): the velocity starts from it.
            self.start_velocity(z - lever_ne + s0.a_ne * since, lever);
            self.last_fix_used_filter_t = Some(now_s);
            self.counts.used += 1;
            self.moving = fix.speed_mps >= crate::gnss::TRACK_MIN_SPEED_MPS;
            return;
        };
        let hx = v - s0.a_ne * since + lever_ne;
        let mut hm = lever.map_or_else(SMatrix::<f64, 2, N>::zeros, |l| l.j);
        hm[(0, I_V)] = 1.0;
        hm[(1, I_V + 1)] = 1.0;
        hm[(0, I_TAU)] = s0.a_ne.x;
        hm[(1, I_TAU)] = s0.a_ne.y;
        #[cfg(test)]
        let speed_only = self.toggles & 1 == 0;
        #[cfg(not(test))]
        let speed_only = true;
        if speed_only
            && (fix.track_deg.is_none() || fix.speed_mps < crate::gnss::TRACK_MIN_SPEED_MPS)
        {
            self.apply_slow_fix(fix.speed_mps, now_s, &hx, &hm);
            return;
        }
        if fix.speed_mps < crate::gnss::TRACK_MIN_SPEED_MPS {
            self.leave_seaway();
        }
        let r = Matrix2::identity() * self.fix_noise_var();
        let y = z - hx;
        let predicted = hm * self.p * hm.transpose();
        let s = predicted + r;
        let Some(s_inv) = s.try_inverse() else {
            return;
        };
        let chi2 = (y.transpose() * s_inv * y)[(0, 0)];
        let chi2_declared = (predicted + Matrix2::identity() * (sigma * sigma))
            .try_inverse()
            .map_or(f64::INFINITY, |si| (y.transpose() * si * y)[(0, 0)]);
        let since_nis = self.nis_t.map_or(0.0, |t| now_s - t);
        self.nis_t = Some(now_s);
        self.track_nis(chi2_declared, chi2, since_nis);
        // The receiver's noise as the innovations show it, counted from the next fix on; each component's
        // square capped at the gate (a wild fix must not count in full), gated fixes included (else a noise
        // too small would never grow).
        let excess = 0.5
            * (0..2)
                .map(|i| y[i].powi(2).min(CHI2_2_999 * s[(i, i)]) - predicted[(i, i)])
                .sum::<f64>();
        if excess.is_finite() {
            self.fix_excess_n = (self.fix_excess_n + 1).min(FIX_NOISE_FIXES);
            self.fix_excess += (excess - self.fix_excess) / f64::from(self.fix_excess_n);
        }
        let sigma = r[(0, 0)].sqrt();
        self.moving = fix.speed_mps >= crate::gnss::TRACK_MIN_SPEED_MPS;
        if !(chi2 <= CHI2_2_999) {
            self.counts.gated += 1;
            self.rejected_in_row += 1;
            if self.rejected_in_row >= REJECTS_BEFORE_RESET {
                self.counts.resets += 1;
                self.rejected_in_row = 0;
                self.drop_velocity();
                self.start_velocity(z - lever_ne + s0.a_ne * since, lever);
                self.last_fix_used_filter_t = Some(now_s);
            }
            return;
        }
        self.rejected_in_row = 0;
        let mut gain = self.p * hm.transpose() * s_inv;
        let h_rz = hm.column(I_R + 2).norm();
        self.hold_unseen(&mut gain, h_rz, sigma);
        let dx = gain * y;
        let ikh = Mat::identity() - gain * hm;
        self.p = ikh * self.p * ikh.transpose() + gain * r * gain.transpose();
        self.inject(&dx);
        self.last_fix_used_filter_t = Some(now_s);
        self.counts.used += 1;
        self.apply_climb(fix, now_s, s0, lever);
    }

    /// A fix without a track (slow: a receiver gives none below [`crate::gnss::TRACK_MIN_SPEED_MPS`]) measures
    /// the speed only, not a zero velocity: the vehicle starting or stopping rolls at up to that speed in a
    /// direction the fix does not give. `hx` is the predicted velocity at the fix, `hm` its Jacobian (2×N).
    /// Where the prediction is itself slow (within 2σ of zero) the direction is undefined and the fix is a
    /// zero velocity with its speed added to the noise.
    fn apply_slow_fix(
        &mut self,
        speed: f64,
        now_s: f64,
        hx: &Vector2<f64>,
        hm: &SMatrix<f64, 2, N>,
    ) {
        let sigma = self.fix_noise_var().sqrt();
        self.moving = false;
        self.last_fix_used_filter_t = Some(now_s);
        self.slow_fix_t = Some(now_s);
        self.leave_seaway();
        let pn = hx.norm();
        let (dx, ikh, gain_r) = if pn > 2.0 * sigma {
            let u = hx / pn;
            let h = u.transpose() * hm;
            let r = sigma * sigma;
            let y = speed - pn;
            let s = (h * self.p * h.transpose())[(0, 0)] + r;
            if !(s > 0.0) || !(y * y / s <= CHI2_1_999) {
                self.counts.gated += 1;
                return;
            }
            let mut gain = self.p * h.transpose() / s;
            self.hold_unseen(&mut gain, h[(0, I_R + 2)], sigma);
            (
                gain * y,
                Mat::identity() - gain * h,
                gain * gain.transpose() * r,
            )
        } else {
            let r = Matrix2::identity() * (sigma * sigma + 0.5 * speed * speed);
            let y = -hx;
            let s = hm * self.p * hm.transpose() + r;
            let Some(s_inv) = s.try_inverse() else {
                return;
            };
            if !((y.transpose() * s_inv * y)[(0, 0)] <= CHI2_2_999) {
                self.counts.gated += 1;
                return;
            }
            let mut gain = self.p * hm.transpose() * s_inv;
            self.hold_unseen(&mut gain, hm.column(I_R + 2).norm(), r[(0, 0)].sqrt());
            (
                gain * y,
                Mat::identity() - gain * hm,
                gain * r * gain.transpose(),
            )
        };
        self.p = ikh * self.p * ikh.transpose() + gain_r;
        self.inject(&dx);
        self.counts.used += 1;
    }

    /// The fix's climb angle against the road's: a wheeled vehicle moves along its own floor, so the angle of
    /// its velocity above the level plane is the pitch of the road along the velocity, `−asin(d̂ · ŵ)`, with
    /// `ŵ` the velocity's direction in body axes: its azimuth from the fix's track, the heading and `ψ₀`, its
    /// elevation out of the body's xy plane `μ` (the module's pitch in the vehicle and the vehicle's trim, a
    /// state). The road down `d̂` (without the compliance: the body pitches against the road, the velocity
    /// does not) is measured directly, instead of through the velocity's integral.
    fn apply_climb(&mut self, fix: &GnssFix, now_s: f64, s0: &Solved, lever: Option<&Lever>) {
        let (Some(climb), Some((n, e))) = (fix.climb_mps, fix.velocity_ne_mps()) else {
            return;
        };
        // The module's velocity: the antenna's less its lever arm's (the climb is up, the lever's down).
        #[cfg(test)]
        let lever = lever.filter(|_| self.toggles & 8 == 0);
        let (n, e, climb) = climb_at_module(n, e, climb, lever);
        let vh = n.hypot(e);
        if !(vh >= CLIMB_MIN_SPEED_MPS) {
            return;
        }
        let z = climb.atan2(vh);
        // The measured angle moves with the estimated offset (the module's climb and speed are the fix's less
        // the lever's).
        let dz_dr = lever
            .filter(|_| self.r_estimated)
            .map(|l| climb_angle_dr(n, e, climb, l));
        let beta = e.atan2(n) - self.psi - s0.heading_rad;
        let (sb, cb) = beta.sin_cos();
        let gamma = |d: &Vector3<f64>, mu: f64| {
            // μ tilts the forward direction; reversing, the velocity leaves the xy plane the other way.
            let w = Vector3::new(cb, sb, -mu * cb);
            -(d.dot(&w) / w.norm()).clamp(-1.0, 1.0).asin()
        };
        let hx = gamma(&self.d, self.mu);
        let basis_d = basis(&self.d);
        let h = 1e-6;
        let mut hm = SMatrix::<f64, 1, N>::zeros();
        for c in 0..2 {
            let mut dp = Vector2::zeros();
            dp[c] = h;
            hm[(0, I_D1 + c)] = (gamma(&tilted(&self.d, &basis_d, &dp), self.mu) - hx) / h;
        }
        hm[(0, I_MU)] = (gamma(&self.d, self.mu + h) - hx) / h;
        if let Some(dz) = dz_dr {
            // y = z(r) − h(x): the offset enters with the opposite sign.
            for c in 0..3 {
                hm[(0, I_R + c)] = -dz[c];
            }
        }
        // The receiver's own noise (as its horizontal innovations show it) is not the vehicle leaving its
        // floor: with the declared noise a poor receiver's climb (0.3 m/s: 1.1° at 15 m/s) was all excess and
        // refused (truth-model roads from 30 s, 1 Hz, 0.3 m/s: 2.108 → 2.070° on 1-6, 1.826 → 1.755° on 21-30;
        // from 0 s 1.872 → 1.716°).
        // Only once the kind is decided: an undecided hull's horizontal misfit is the waves', and taken for
        // the receiver's it hid the climb's excess (the seaways' undecided samples within 2σ 88.3 → 85.6 %).
        let noise_var = if self.kind_undecided() {
            self.s.gnss_velocity_sigma_mps.powi(2)
        } else {
            self.fix_noise_var()
        };
        let sigma = noise_var.sqrt() / vh;
        let y = z - hx;
        let predicted = (hm * self.p * hm.transpose())[(0, 0)];
        // Covariance matching: where the vehicle does not move along its floor (a boat in waves, whose track
        // is level while it pitches), the innovations are larger than predicted. Their excess, averaged over
        // CLIMB_EXCESS_TIME_S, is added to the noise; above CLIMB_EXCESS_MAX_RAD the climb is not used at all
        // (its error is not white: even a small weight would pull the tilt along with the waves). Measured:
        // on the truth model's road drives the excess stays below 0.6° but for moments, on its seaway it is
        // 5-19° RMS.
        // Until CLIMB_EXCESS_TIME_S of climbs, an average over all so far: one innovation (the first, a tilt
        // not yet known while moving) must not decide.
        let since = *self.climb_since.get_or_insert(now_s);
        let frac = self.climb_t.map_or(1.0, |t| {
            ((now_s - t) / CLIMB_EXCESS_TIME_S.min(now_s - since)).clamp(0.0, 1.0)
        });
        self.climb_t = Some(now_s);
        if y.is_finite() && predicted.is_finite() {
            self.climb_excess += (y * y - predicted - sigma * sigma - self.climb_excess) * frac;
        }
        if self.climb_excess > CLIMB_EXCESS_MAX_RAD * CLIMB_EXCESS_MAX_RAD {
            return;
        }
        let r = sigma * sigma + self.climb_excess.max(0.0);
        let s = predicted + r;
        if !(s > 0.0) || !(y * y / s <= CHI2_1_999) {
            return;
        }
        let mut gain = self.p * hm.transpose() / s;
        self.hold_unseen(&mut gain, hm[(0, I_R + 2)], r.sqrt());
        let dx = gain * y;
        let ikh = Mat::identity() - gain * hm;
        self.p = ikh * self.p * ikh.transpose() + gain * gain.transpose() * r;
        self.inject(&dx);
    }

    /// Adds an error-state correction to the nominal state (and resets the error to zero).
    fn inject(&mut self, dx: &VecN) {
        let e = basis(&self.d);
        self.d = tilted(&self.d, &e, &Vector2::new(dx[0], dx[1]));
        self.k += Matrix2::new(dx[I_K], dx[I_K + 1], dx[I_K + 2], dx[I_K + 3]);
        self.psi += dx[I_PSI];
        if let Some(v) = self.v.as_mut() {
            *v += Vector2::new(dx[I_V], dx[I_V + 1]);
        }
        let max = self.s.max_time_offset_s;
        self.tau = (self.tau + dx[I_TAU]).clamp(-max, max);
        self.mu += dx[I_MU];
        self.w += Vector2::new(dx[I_W], dx[I_W + 1]);
        self.r += Vector3::new(dx[I_R], dx[I_R + 1], dx[I_R + 2]);
        self.p = (self.p + self.p.transpose()) * 0.5;
    }

    /// Without GNSS: the pseudo-measurement "no horizontal acceleration" on blocks that look unaccelerated.
    /// `aided`: GNSS-aided (only still blocks are taken).
    fn detector(&mut self, b: &Buffered, s0: &Solved, j: &SMatrix<f64, 2, N>, aided: bool) {
        let Some(blk) = self.accumulate_block(b, s0, j) else {
            return;
        };
        let look = self.look_at_block(&blk, b.t_s, aided);
        if aided {
            // Inside a stop the GNSS confirms: only a still block is taken; the GNSS keeps `moving`.
            if !look.still {
                return;
            }
        } else {
            self.moving = !look.still;
            #[cfg(test)]
            let holds = self.toggles & 4 == 0;
            #[cfg(not(test))]
            let holds = true;
            if holds && self.held(&blk, &look, b.t_s) {
                self.carried = true;
                return;
            }
            if !(look.still || look.quiet) {
                self.carried = true;
                return;
            }
        }
        self.take_block(&blk, &look, b.t_s, aided);
    }

    /// Without GNSS: whether a quiet block is held back because an acceleration began. An accelerometer
    /// whose direction leaves the tilt while the field's stays put in body axes was not rotated (a rotation
    /// about any horizontal axis turns the field at least `sin(dip)` as far as the accelerometer: a slope's
    /// change, the body's pitch): it was accelerated. From such an onset (measured from the last block that
    /// agreed with the tilt, so that the vibration's noise is not a rate) the tilt is held until the
    /// accelerometer agrees with it again (the block's horizontal specific force at the state below
    /// [`HOLD_RELEASE_MPS2`]), the field's elevation from the plane normal to the held down says the body
    /// did rotate (by more than [`HOLD_RELEASE_ELEVATION_DEG`]), the vehicle stops, or [`HOLD_MAX_S`]
    /// passes. A steady acceleration otherwise passes the quiet tests (`| |f| − g |` is of second order) and
    /// the quiet blocks took it for a slope.
    fn held(&mut self, blk: &Block, look: &BlockLook, t_s: f64) -> bool {
        let n = f64::from(blk.n);
        let Some(m) = (blk.m_sum / n).try_normalize(1e-12) else {
            return false;
        };
        let a = (blk.a_sum / n).norm();
        let elevation = |m: &Vector3<f64>| self.d.dot(m).clamp(-1.0, 1.0).asin();
        if look.still {
            self.hold = None;
            self.agree_m = Some(m);
            return false;
        }
        let Some((since, e0)) = self.hold else {
            self.hold_peak_mps2 = a;
            if a < HOLD_RELEASE_MPS2 {
                self.agree_m = Some(m);
                return false;
            }
            let Some(mr) = self.agree_m else {
                return false;
            };
            let field_turn = m.dot(&mr).clamp(-1.0, 1.0).acos();
            let tilt_turn = a / self.s.gravity_mps2;
            if field_turn < ONSET_FIELD_FRACTION * tilt_turn {
                self.hold = Some((t_s, elevation(&mr)));
                return true;
            }
            return false;
        };
        // The body's rotation that the field's elevation sees (about the horizontal axis across the field)
        // releases the hold only where it explains the accelerometer's angle from the held tilt: a braking
        // over a slope's change kept its deceleration after the release, which quiet blocks then took for
        // a tilt (up to 8° of pitch, 15° of heading, before the stop).
        let rotation = (elevation(&m) - e0).abs();
        let explains = a / self.s.gravity_mps2 <= HOLD_EXPLAINED_FACTOR * rotation;
        let rotated = rotation > HOLD_RELEASE_ELEVATION_DEG.to_radians() && explains;
        #[cfg(test)]
        if std::env::var("ATT_DEBUG_HOLD").is_ok() {
            println!(
                "hold {t_s:.1}: since {since:.1} a {a:.3} elev {:.2}° quiet {}",
                (elevation(&m) - e0).to_degrees(),
                look.quiet
            );
        }
        self.hold_peak_mps2 = self.hold_peak_mps2.max(a);
        if a < HOLD_RELEASE_MPS2 || rotated || t_s - since > HOLD_MAX_S {
            self.hold = None;
            self.tail = Some((t_s, self.hold_peak_mps2));
            self.agree_m = (a < HOLD_RELEASE_MPS2).then_some(m);
            return false;
        }
        true
    }

    /// Adds a sample to the detector's block; the block when it is complete ([`BLOCK_S`]).
    fn accumulate_block(
        &mut self,
        b: &Buffered,
        s0: &Solved,
        j: &SMatrix<f64, 2, N>,
    ) -> Option<Block> {
        let blk = &mut self.block;
        if blk.n == 0 {
            blk.t0 = b.t_s;
        }
        blk.n += 1;
        blk.f_sum += b.f;
        let fnorm = b.f.norm();
        blk.f_norm_sum += fnorm;
        blk.f_norm_sq += fnorm * fnorm;
        blk.a_sum += s0.a_ne;
        blk.h_sum += j;
        blk.m_sum += b.m;
        if b.t_s - blk.t0 < BLOCK_S {
            return None;
        }
        Some(std::mem::take(&mut self.block))
    }

    /// Whether a block looks still or quiet: its specific force against gravity, its vibration, and the
    /// rates of its heading and of the accelerometer's direction over the last blocks, and the dip.
    fn look_at_block(&mut self, blk: &Block, t_s: f64, aided: bool) -> BlockLook {
        let n = f64::from(blk.n);
        let f = blk.f_sum / n;
        let m = blk.m_sum / n;
        let mean_norm = blk.f_norm_sum / n;
        let var_norm = (blk.f_norm_sq / n - mean_norm * mean_norm).max(0.0);
        let g = self.s.gravity_mps2;
        let f_err = (f.norm() - g).abs();
        // From the block alone (not the state), so that a correction of the state is not taken for a turn.
        let heading = solve(&(-f.normalize()), &f, &m, 0.0).map(|s| s.heading_rad);
        // Rates over the last half second: over one block the noise of a mean heading or force (vibration
        // while moving) would look like a turn.
        let (tilt_rate, heading_rate) = match (self.history.front(), heading) {
            (Some((fp, hp)), Some(h)) => {
                let span = BLOCK_S * self.history.len() as f64;
                let cosang = (f.dot(fp) / (f.norm() * fp.norm())).clamp(-1.0, 1.0);
                (cosang.acos() / span, angle_diff(h, *hp).abs() / span)
            }
            _ => (0.0, 0.0),
        };
        if let Some(h) = heading {
            self.history.push_back((f, h));
            if self.history.len() > HISTORY_BLOCKS {
                self.history.pop_front();
            }
        }
        let dip_err = self.s.dip_deg.map_or(0.0, |dip| {
            let apparent = (-f.normalize()).dot(&m.normalize()).clamp(-1.0, 1.0).asin();
            (apparent - dip.to_radians()).abs()
        });
        let deg = |x: f64| x.to_radians();
        let sd_max = if aided {
            STILL_MAX_SD_GNSS_MPS2
        } else {
            STILL_MAX_SD_MPS2
        };
        let still = f_err < STILL_MAX_FORCE_ERR_MPS2
            && var_norm.sqrt() < sd_max
            && heading_rate < deg(0.5)
            && tilt_rate < deg(1.0)
            && dip_err < deg(1.0);
        let quiet =
            f_err < 0.15 && heading_rate < deg(3.0) && tilt_rate < deg(3.0) && dip_err < deg(2.0);
        #[cfg(test)]
        if std::env::var("ATT_DEBUG_BLOCKS").is_ok() {
            println!(
                "block {t_s:.1}: still {still} quiet {quiet} f_err {f_err:.3} sd {:.3} hr {:.2} tr {:.2} dip {:.2}",
                var_norm.sqrt(),
                heading_rate.to_degrees(),
                tilt_rate.to_degrees(),
                dip_err.to_degrees()
            );
        }
        #[cfg(not(test))]
        let _ = t_s;
        BlockLook {
            still,
            quiet,
            var_norm,
        }
    }

    /// The pseudo-measurement "no horizontal acceleration" of a still or quiet block, gated (χ² 99 %).
    fn take_block(&mut self, blk: &Block, look: &BlockLook, t_s: f64, aided: bool) {
        let n = f64::from(blk.n);
        let still = look.still;
        // A still block's noise: its mean's, from the vibration over its samples, at least 0.02 m/s².
        let sigma = if still {
            (1.5 * look.var_norm.sqrt() / n.sqrt()).max(0.02)
        } else {
            QUIET_SIGMA_MPS2
        };
        // After a hold ended while moving, the acceleration that began it can remain below what the
        // release saw (a braking's tail: its deceleration fading to the stop, a slope's change cancelling
        // part of it): until a stop has lasted or the tail's time passes, a block counts with the hold's
        // peak as its noise. Taken as quiet, the tail tilted the state by up to 8° and its 1σ fell to 1.5°.
        if self.tail.is_some_and(|(t0, _)| t_s - t0 > HOLD_TAIL_S)
            || self.stood_for(t_s) >= TAIL_STOP_S
        {
            self.tail = None;
        }
        let sigma = match self.tail {
            Some((_, peak)) if !aided => sigma.max(peak),
            _ => sigma,
        };
        let hx = blk.a_sum / n;
        let mut hm = blk.h_sum / n;
        // ψ₀ does not enter a zero-acceleration measurement.
        hm[(0, I_PSI)] = 0.0;
        hm[(1, I_PSI)] = 0.0;
        #[cfg(test)]
        let k_free = self.toggles & 8 != 0;
        #[cfg(not(test))]
        let k_free = false;
        if !aided && !k_free {
            for c in I_K..I_K + 4 {
                hm[(0, c)] = 0.0;
                hm[(1, c)] = 0.0;
            }
        }
        let r = Matrix2::identity() * (sigma * sigma);
        let y = -hx;
        let mut s = hm * self.p * hm.transpose() + r;
        let Some(mut s_inv) = s.try_inverse() else {
            return;
        };
        let chi2 = (y.transpose() * s_inv * y)[(0, 0)];
        if !(chi2 <= CHI2_2_99) {
            if !still || !chi2.is_finite() {
                self.carried = !aided;
                return;
            }
            // At rest the accelerometer is right and the carried tilt is what was wrong, by more than its
            // 1σ said: widen the tilt's uncertainty to the disagreement and take the block.
            let widen = (y.norm() / self.s.gravity_mps2).powi(2);
            self.p[(0, 0)] += widen;
            self.p[(1, 1)] += widen;
            s = hm * self.p * hm.transpose() + r;
            let Some(inv) = s.try_inverse() else {
                return;
            };
            s_inv = inv;
        }
        self.carried = false;
        if still {
            // A run of still blocks (a gap of a block or two allowed).
            let run_on = self
                .still_block_t
                .is_some_and(|tp| t_s - tp <= 2.5 * BLOCK_S);
            if !run_on {
                self.still_run_since = Some(t_s);
            }
            self.still_block_t = Some(t_s);
            // A hull at sea does not stop, but at the turn of a wave it can look still for a block or two:
            // only a stop that lasts ends a seaway (and keeps one from being detected).
            if self
                .still_run_since
                .is_some_and(|t0| t_s - t0 >= SEAWAY_STOP_S)
            {
                self.stood_t = Some(t_s);
                self.leave_seaway();
            }
        }
        let mut gain = self.p * hm.transpose() * s_inv;
        // The block's pseudo-measurement has no column in `r`.
        self.hold_unseen(&mut gain, 0.0, sigma);
        let dx = gain * y;
        let ikh = Mat::identity() - gain * hm;
        self.p = ikh * self.p * ikh.transpose() + gain * r * gain.transpose();
        self.inject(&dx);
    }

    /// How long the run of still blocks up to `t_s` has lasted, seconds (0 without one).
    fn stood_for(&self, t_s: f64) -> f64 {
        match (self.still_block_t, self.still_run_since) {
            (Some(tp), Some(t0)) if t_s - tp <= 2.5 * BLOCK_S => tp - t0,
            _ => 0.0,
        }
    }

    /// The states an update must not move (a Schmidt "consider" state: its gain row zeroed, so it keeps its
    /// value and its covariance, which still widens the innovations it enters; the Joseph form keeps `P`
    /// right for any gain).
    /// Here: the antenna's height `r_z`, unless this update's own column sees it (`h_rz`, the measurement's
    /// change per metre of `r_z`, against its noise `sigma`): `r_z` enters a velocity fix only through the
    /// body's pitch and roll rates, which on a road are a fraction of a degree per second (truth-model roads:
    /// 0.33°/s RMS, 1 m of `r_z` moving a fix by 6 mm/s against its 80 mm/s), so what moved it were the
    /// other states' corrections through their correlations with it: `r_z` ended at +0.7 to +2.0 m with a
    /// 1σ of 0.5-0.9 m where the truth is 0 (and drifted up from the truth in the yard). A fix that the
    /// prior's spread of `r_z` moves by less than its noise says nothing of `r_z` and leaves it alone.
    fn hold_unseen<const C: usize>(&self, gain: &mut SMatrix<f64, N, C>, h_rz: f64, sigma: f64) {
        if self.r_estimated && !self.toggle(16777216) && h_rz.abs() * ANTENNA_PRIOR_SIGMA_M < sigma
        {
            gain.row_mut(I_R + 2).fill(0.0);
        }
    }
}

pub mod belongs;
mod course;
pub mod marine;
mod swell;
mod timefit;
mod xtrack;

#[cfg(test)]
mod tests;
