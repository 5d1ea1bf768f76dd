//! What a road drive and a boat in a seaway share: the smooth pulses their speeds, yaw rates and attitudes are
//! made of, and the state of a travelling vehicle at one time. Its own module so that neither motion model
//! imports the other.

use std::f64::consts::TAU;

use nalgebra::{Matrix3, Vector3};

/// A vehicle counts as moving above this speed, m/s.
pub const MOVING_SPEED_MPS: f64 = 0.1;
/// … or above this acceleration, m/s².
pub const MOVING_ACCEL_MPS2: f64 = 0.2;

/// A raised-cosine (Hann) pulse: `peak·(1 − cos 2πτ)/2` for `τ = (t − start)/duration` in [0, 1]: smooth
/// (zero value and slope at both ends), so accelerations and yaw rates have no jumps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Pulse {
    pub(crate) start_s: f64,
    pub(crate) duration_s: f64,
    pub(crate) peak: f64,
}

impl Pulse {
    pub(crate) fn tau(&self, t: f64) -> f64 {
        ((t - self.start_s) / self.duration_s).clamp(0.0, 1.0)
    }

    pub(crate) fn value(&self, t: f64) -> f64 {
        self.peak * 0.5 * (1.0 - (TAU * self.tau(t)).cos())
    }

    /// The pulse's integral from its start to `t`.
    pub(crate) fn integral(&self, t: f64) -> f64 {
        let tau = self.tau(t);
        self.peak * 0.5 * self.duration_s * (tau - (TAU * tau).sin() / TAU)
    }

    pub(crate) fn area(&self) -> f64 {
        self.peak * 0.5 * self.duration_s
    }
}

/// A quantity made of non-overlapping pulses in time order, and its integral from `initial` on.
#[derive(Debug, Clone, Default, PartialEq)]
pub(crate) struct Channel {
    pub(crate) pulses: Vec<Pulse>,
    /// Integral of all pulses before pulse `k`.
    before: Vec<f64>,
    pub(crate) initial: f64,
}

impl Channel {
    /// No pulses yet; the integral starts at `initial`.
    pub(crate) fn starting_at(initial: f64) -> Self {
        Self {
            initial,
            ..Self::default()
        }
    }

    pub(crate) fn push(&mut self, p: Pulse) {
        let before = self.before.last().copied().unwrap_or(0.0)
            + self.pulses.last().map_or(0.0, Pulse::area);
        self.pulses.push(p);
        self.before.push(before);
    }

    /// The pulse in force at `t` (the last one started), if any.
    pub(crate) fn at(&self, t: f64) -> Option<usize> {
        self.pulses
            .partition_point(|p| p.start_s <= t)
            .checked_sub(1)
    }

    pub(crate) fn value(&self, t: f64) -> f64 {
        self.at(t).map_or(0.0, |k| self.pulses[k].value(t))
    }

    /// Derivative of the value.
    pub(crate) fn rate(&self, t: f64) -> f64 {
        self.at(t).map_or(0.0, |k| {
            let p = &self.pulses[k];
            let tau = (t - p.start_s) / p.duration_s;
            if (0.0..=1.0).contains(&tau) {
                p.peak * 0.5 * TAU / p.duration_s * (TAU * tau).sin()
            } else {
                0.0
            }
        })
    }

    pub(crate) fn integral(&self, t: f64) -> f64 {
        self.initial
            + self
                .at(t)
                .map_or(0.0, |k| self.before[k] + self.pulses[k].integral(t))
    }
}

/// The state of a travelling vehicle at one time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    /// Time, s.
    pub t_s: f64,
    /// Position of the vehicle's reference point (where the GNSS antenna is), NED metres from the start.
    pub position_ned_m: Vector3<f64>,
    /// Velocity of the reference point, NED m/s (what the GNSS measures).
    pub velocity_ned_mps: Vector3<f64>,
    /// Acceleration of the reference point, NED m/s² (the derivative of `velocity_ned_mps`).
    pub accel_ned_mps2: Vector3<f64>,
    /// Acceleration at the module, NED m/s²: the reference point's plus the lever arm's (a boat's mast).
    pub module_accel_ned_mps2: Vector3<f64>,
    /// Body-from-NED rotation.
    pub body_from_ned: Matrix3<f64>,
    /// Speed above [`MOVING_SPEED_MPS`] or acceleration above [`MOVING_ACCEL_MPS2`].
    pub moving: bool,
    /// Vibration on the accelerometer now, m/s² RMS per axis.
    pub vibration_mps2: f64,
}
