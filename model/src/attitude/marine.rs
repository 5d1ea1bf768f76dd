//! A boat in a seaway with GNSS velocity: the module's acceleration from the fixes, so that "down" is the
//! accelerometer's less that acceleration (issue 28 item 4).
//!
//! The module reads `f_b = R (a_n − g_n)` and `m_b = R m_n` (`R` body from NED). Without a gyro the plain tilt
//! compensation lacks only the module's acceleration `a_n`: at sea the waves' orbits (0.1-0.3 Hz, about
//! 1 m/s²) and, for a module up a mast, the rolling's tangential and centripetal terms. A GNSS velocity at
//! 1-5 Hz resolves a wave band that slow, so:
//!
//! * [`WaveAccel`] — the antenna's acceleration from its velocity fixes: per NED axis a Kalman filter on
//!   `[v, a, j, s]`, `v̇ = a + s`, the wave band `a` a second-order resonator (`ȧ = j`,
//!   `j̇ = −ω² a − 2ζω j + w`, damping `WAVE_DAMPING`) and `s` a random walk (a manoeuvre's slow
//!   acceleration: a turn, a change of speed). `ω` is the hull's own swing ([`LeverArm::omega2`]: the hull
//!   rolls at the waves' encounter period), or before it swings, from the fixes themselves
//!   (`E|v(t) − v(t−T)|² = 2 E|v − v̄|² (1 − cos ωT)`). Each fix updates the filter at its stamp (the fixes'
//!   time offset is not observable at sea: 0 ± `TIME_OFFSET_SIGMA_S` in the 1σ); the acceleration is
//!   predicted from there to the newest sample (a fix arrives late by the receiver's latency: the served
//!   heading is for the newest sample). The vertical axis is used only when the fixes carry a climb (else the
//!   vertical acceleration is taken as zero with the resonator's stationary variance).
//! * [`LeverArm`] — the lever arm to the antenna, `a_module = a_antenna − L̈` with `L = Rᵀ r` (`r` the antenna
//!   from the module in body axes). In a narrow-band sea the hull's rotation `θ` from its mean attitude
//!   (`R L̄ − r = r × θ`, `L̄` the mean of `L` over `OMEGA_MEAN_TIME_S`, kept in the heading's frame) has
//!   `θ̈ ≈ −W θ`, `W` each body axis's ω² (roll and pitch at their own periods, from the attitudes served;
//!   about z the field's swing), so `R L̈ ≈ −(W θ) × r`. A loop through the served attitude would have a gain
//!   `ω² |r| / g` (above 1 for a short sea on a tall mast): the part of `θ` that depends on the down being
//!   solved for (through `L̄`'s vertical) is linear in it and is solved for, not iterated.
//! * [`Marine::down`] — down in body axes, the direction of `R a_module − f_b`: `R` from the field and the
//!   down itself (TRIAD, as in `super::solve`) with `ψ₀` (the angle from magnetic to GNSS north, the
//!   caller's prior: the road filter's estimate is not observable at sea), iterated three times from the
//!   accelerometer's own down. Its variance per tilt axis: the predicted acceleration's (horizontal, from the
//!   filter's covariance), the lever term's (`LEVER_MODEL_ERROR` of it), `|a_h|² σ²(ψ₀)` and
//!   `ω² |a_h|² σ²(τ)`, over the effective gravity, plus the accelerometer's own noise (a quarter of the
//!   running mean square of the per-sample down's change: white noise of variance `σ²` per axis gives `4σ²`
//!   over the two axes). The down served is that per-sample down smoothed by a constant-acceleration filter
//!   well above the wave band (`Smooth`), its noise term the smoothing's variance.
//! * At rest ([`Marine::at_rest`]: the land model's stop test on the accelerometer and a fix's speed at most
//!   0.3 m/s) the module does not accelerate: the down is the accelerometer's, its variance the still spread's,
//!   and the wave filter's acceleration restarts at zero (a stop's braking does not ring on in the resonator).

use std::collections::VecDeque;
use std::f64::consts::TAU;

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};
use thiserror::Error;

/// Damping ratio of the wave band's resonator (the waves are a narrow band: the prediction over the fixes'
/// latency keeps their phase).
pub(super) const WAVE_DAMPING: f64 = 0.1;
/// Stationary 1σ of the wave band's acceleration per axis (the resonator's forcing), m/s²: the prior, and
/// the most the sea's own ([`WaveAccel::sea_sigma`]) is taken at.
const WAVE_ACCEL_SIGMA_MPS2: f64 = 1.0;
/// Fixes further apart than this take the sea's own stationary 1σ ([`WaveAccel::sea_sigma`]), seconds.
const SLOW_FIX_S: f64 = 0.5;
/// The least the sea's own stationary 1σ is taken at, m/s².
const WAVE_ACCEL_SIGMA_MIN_MPS2: f64 = 0.05;
/// Random walk of a manoeuvre's slow acceleration, m/s² per √s.
const SLOW_ACCEL_WALK_MPS2_PER_SQRT_S: f64 = 0.1;
/// The wave band's angular frequency: initial, lowest and highest, rad/s (periods 7 s, 25 s, 2 s).
const OMEGA_INIT_RAD_S: f64 = TAU / 7.0;
const OMEGA_MIN_RAD_S: f64 = TAU / 25.0;
const OMEGA_MAX_RAD_S: f64 = TAU / 2.0;
/// Time constant of the mean squares that give `ω`, seconds.
pub(super) const OMEGA_TIME_S: f64 = 30.0;
/// Time constant of the horizontal velocity's mean that the waves' velocity is taken about, seconds.
const OMEGA_MEAN_TIME_S: f64 = 10.0;
/// The velocity's change that gives `ω` is taken over at least this, seconds (`ωT < π` for periods > 2 s).
const OMEGA_LAG_S: f64 = 0.9;
/// `ω` in the model changes only when the estimate moved by more than this fraction (the discretisation is
/// then reused from fix to fix).
const OMEGA_STEP: f64 = 0.01;
/// A gap between fixes longer than this restarts the filter, seconds.
const MAX_FIX_GAP_S: f64 = 5.0;
/// A fix whose normalised innovation square (its velocity against the one predicted, over the prediction's
/// and the fix's variance; 2 degrees of freedom, 3 with a climb) exceeds these (χ² at 99.9 %) is refused
/// and counted, not applied: a wild fix (a jump of the receiver's velocity, multipath) would otherwise go
/// into the wave band's acceleration and tilt the served down for seconds.
const CHI2_2_999: f64 = 13.8155;
const CHI2_3_999: f64 = 16.2662;
/// After this many fixes refused in a row the filter restarts from the next one (the sea changed faster
/// than the model: refusing it for ever would leave the heading on a stale prediction).
const MAX_GATED_IN_ROW: u32 = 5;
/// Weight of each taken fix in the running mean of the normalised innovation square that scales the gate.
const NIS_RATIO_FRAC: f64 = 0.05;
/// Weight of each taken fix in the running means of its innovation's square beyond the prediction's variance
/// (the fixes' own noise, see [`WaveAccel::noise_var`]).
const NOISE_FRAC: f64 = 0.05;
/// Length of the field's blocks whose directions give the hull's swing, seconds.
const SWING_BLOCK_S: f64 = 0.1;
/// Length of the blocks of the hull's rotation whose means give each axis's ω (the accelerometer's noise
/// averaged: 0.1° per block where a sample has 0.5°), seconds.
const THETA_BLOCK_S: f64 = 0.2;
/// Below this RMS swing of the field the hull is taken not to roll (no lever-arm term), radians.
const SWING_MIN_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;
/// The narrow-band lever-arm term's relative error (the roll, pitch and yaw at frequencies of their own), 1σ.
const LEVER_MODEL_ERROR: f64 = 0.3;
/// Time constant of the accelerometer noise's running mean square, seconds.
const NOISE_TIME_S: f64 = 10.0;
/// 1σ of the fixes' time offset from the samples' clock at sea, seconds (the road filter's prior).
const TIME_OFFSET_SIGMA_S: f64 = 0.15;
/// White-jerk density of the served down's smoothing, rad²/s⁵. Measured on the truth model's seaway (GNSS 5
/// Hz, tuning seeds 1-6, moving RMS and largest step): off 1.766°, 11.2°; 1: 1.751°, 2.4°; 3: 1.738°, 2.8°;
/// 10: 1.727°, 3.4°.
const SMOOTH_JERK_PSD: f64 = 3.0;
/// Iterations of the down with the acceleration rotated by the down itself.
const ITERATIONS: usize = 3;
/// Time constant of the undeclared antenna's weight statistics ([`UndeclaredWeight`]), seconds.
const UNDECLARED_FIT_TIME_S: f64 = 30.0;
/// Those statistics are used once they span this, seconds (before: the aided down, as with an antenna at
/// the module).
const UNDECLARED_FIT_MIN_S: f64 = 10.0;

/// A constant, or under test the environment's value of `name` (for measuring one change at a time).
fn knob(name: &str, value: f64) -> f64 {
    #[cfg(test)]
    if let Some(v) = std::env::var(name).ok().and_then(|v| v.parse().ok()) {
        return v;
    }
    let _ = name;
    value
}

type M4 = SMatrix<f64, 4, 4>;
type V4 = SVector<f64, 4>;
type M8 = SMatrix<f64, 8, 8>;

/// What the marine filter cannot do with its input.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MarineError {
    /// A setting is out of range.
    #[error("marine filter setting `{name}` is not a finite number in range")]
    Setting {
        /// The setting.
        name: &'static str,
    },
    /// A fix's time or velocity is not finite.
    #[error("the velocity fix at t = {t_s} s has a non-finite time or velocity")]
    NotFinite {
        /// The fix's time.
        t_s: f64,
    },
    /// Fixes must come in time order.
    #[error(
        "the velocity fix at t = {t_s} s does not come after the previous one at {previous_s} s"
    )]
    TimeOrder {
        /// This fix's time.
        t_s: f64,
        /// The previous fix's time.
        previous_s: f64,
    },
}

/// The continuous model of one axis, `ẋ = F x + w`, `x = [v, a, j, s]`, and its discretisation over `dt`
/// (Van Loan: `exp([[−F, Qc], [0, Fᵀ]] dt)` gives `Φ = E₂₂ᵀ` and `Q = Φ E₁₂`).
fn discretise(omega: f64, sigma_a: f64, dt: f64) -> (M4, M4) {
    let mut f = M4::zeros();
    f[(0, 1)] = 1.0;
    f[(0, 3)] = 1.0;
    f[(1, 2)] = 1.0;
    f[(2, 1)] = -omega * omega;
    let (zeta, sw, walk) = (
        knob("ATT_MARINE_ZETA", WAVE_DAMPING),
        knob("ATT_MARINE_SIGMA_W", sigma_a),
        knob("ATT_MARINE_WALK", SLOW_ACCEL_WALK_MPS2_PER_SQRT_S),
    );
    f[(2, 2)] = -2.0 * zeta * omega;
    let mut qc = M4::zeros();
    // Stationary variance of the resonator's `a` is q / (4 ζ ω³).
    qc[(2, 2)] = 4.0 * zeta * omega.powi(3) * sw * sw;
    qc[(3, 3)] = walk * walk;
    let mut m = M8::zeros();
    m.fixed_view_mut::<4, 4>(0, 0).copy_from(&(-f * dt));
    m.fixed_view_mut::<4, 4>(0, 4).copy_from(&(qc * dt));
    m.fixed_view_mut::<4, 4>(4, 4)
        .copy_from(&(f.transpose() * dt));
    let e = m.exp();
    let phi: M4 = e.fixed_view::<4, 4>(4, 4).transpose();
    let q: M4 = phi * e.fixed_view::<4, 4>(0, 4);
    (phi, 0.5 * (q + q.transpose()))
}

/// A discretisation kept for the interval and `ω` it was made for.
#[derive(Debug, Clone, Copy)]
struct Cached {
    omega: f64,
    sigma_a: f64,
    dt: f64,
    phi: M4,
    q: M4,
}

impl Cached {
    fn get(slot: &mut Option<Cached>, omega: f64, sigma_a: f64, dt: f64) -> (M4, M4) {
        match slot {
            Some(c)
                if c.omega == omega
                    && c.sigma_a == sigma_a
                    && (c.dt - dt).abs() <= 1e-9 * dt.max(1.0) =>
            {
                (c.phi, c.q)
            }
            _ => {
                let (phi, q) = discretise(omega, sigma_a, dt);
                *slot = Some(Cached {
                    omega,
                    sigma_a,
                    dt,
                    phi,
                    q,
                });
                (phi, q)
            }
        }
    }
}

/// One axis's state and covariance.
#[derive(Debug, Clone, Copy)]
struct Axis {
    x: V4,
    p: M4,
}

impl Axis {
    fn start(v: f64, sigma_v: f64, omega: f64) -> Self {
        let mut p = M4::zeros();
        p[(0, 0)] = sigma_v * sigma_v;
        p[(1, 1)] = WAVE_ACCEL_SIGMA_MPS2.powi(2);
        p[(2, 2)] = (omega * WAVE_ACCEL_SIGMA_MPS2).powi(2);
        p[(3, 3)] = 0.5f64.powi(2);
        Self {
            x: V4::new(v, 0.0, 0.0, 0.0),
            p,
        }
    }

    fn predict(&mut self, phi: &M4, q: &M4) {
        self.x = phi * self.x;
        self.p = phi * self.p * phi.transpose() + q;
    }

    /// A velocity measurement `z` with variance `r`.
    fn update(&mut self, z: f64, r: f64) {
        let s = self.p[(0, 0)] + r;
        let k: V4 = self.p.column(0) / s;
        let y = z - self.x[0];
        self.x += k * y;
        // Joseph form with H = e₀ᵀ: (I − K H) P (I − K H)ᵀ + K r Kᵀ.
        let mut ikh = M4::identity();
        for i in 0..4 {
            ikh[(i, 0)] -= k[i];
        }
        self.p = ikh * self.p * ikh.transpose() + k * k.transpose() * r;
    }

    /// The acceleration `a + s` and its variance.
    fn accel(&self) -> (f64, f64) {
        (
            self.x[1] + self.x[3],
            (self.p[(1, 1)] + self.p[(3, 3)] + 2.0 * self.p[(1, 3)]).max(0.0),
        )
    }
}

/// The antenna's acceleration from its GNSS velocity fixes (see the module documentation).
#[derive(Debug, Clone)]
pub struct WaveAccel {
    sigma_v: f64,
    /// Validity time of the last fix, and the axes there (north, east, down; true north).
    t: Option<f64>,
    /// Validity time of the last fix seen, taken or refused by the gate (the order of the fixes).
    seen_t: Option<f64>,
    /// The last fix seen's velocity (north, east, down; m/s).
    seen_v: Vector3<f64>,
    /// Fixes taken (a restart's first included); fixes refused by the χ² gate, in all and in a row.
    taken: u64,
    gated: u64,
    gated_in_row: u32,
    /// Running mean of the taken fixes' normalised innovation square per degree of freedom (1 when the
    /// model's covariance is right).
    nis_ratio: f64,
    /// The fixes' noise variance as their innovations show it (covariance matching: the running mean of the
    /// innovation's square less the prediction's variance), horizontal per component and vertical, m²/s².
    noise_h: f64,
    noise_v: f64,
    axes: [Axis; 3],
    /// Whether the vertical axis is measured (the fixes carry a climb).
    vertical: bool,
    /// `ω` in the model; the horizontal velocity's slow mean; the running means of its square about that
    /// mean and of the square of its change over about `OMEGA_LAG_S` (the measurement noise removed); the
    /// recent fixes (time, horizontal velocity) that change is taken over.
    omega: f64,
    /// The hull's own swing's `ω`, when it swings (see [`LeverArm::omega2`]): it takes precedence (the
    /// velocity's slow changes, a turn or a change of speed, pull the fixes' own estimate low).
    omega_hint: Option<f64>,
    v_mean: Option<[f64; 2]>,
    v2: f64,
    dv2: f64,
    lag_sum: f64,
    /// The running mean of the wave band's `a² + P_aa` after each fix (horizontal, per axis), and the weight it
    /// has gathered (`1 − Π(1 − w)`: its start from 0 is divided out).
    a2: f64,
    a2_weight: f64,
    /// The wave band's stationary 1σ in the model, m/s² (see [`Self::sea_sigma`]).
    sigma_a: f64,
    recent: std::collections::VecDeque<(f64, [f64; 2])>,
    /// The prediction carried forward to the newest sample time.
    ahead: Option<(f64, [Axis; 3])>,
    fix_cache: Option<Cached>,
    step_cache: Option<Cached>,
}

impl WaveAccel {
    /// A filter for fixes whose velocity components have the 1σ `sigma_v_mps`.
    pub fn new(sigma_v_mps: f64) -> Result<Self, MarineError> {
        if !(sigma_v_mps.is_finite() && sigma_v_mps > 0.0) {
            return Err(MarineError::Setting {
                name: "gnss_velocity_sigma_mps",
            });
        }
        let sigma_v_mps = knob("ATT_MARINE_SIGMA_V", sigma_v_mps);
        let axis = Axis::start(0.0, sigma_v_mps, OMEGA_INIT_RAD_S);
        Ok(Self {
            sigma_v: sigma_v_mps,
            t: None,
            seen_t: None,
            seen_v: Vector3::zeros(),
            taken: 0,
            gated: 0,
            gated_in_row: 0,
            nis_ratio: 1.0,
            noise_h: sigma_v_mps * sigma_v_mps,
            noise_v: sigma_v_mps * sigma_v_mps,
            axes: [axis; 3],
            vertical: false,
            omega: OMEGA_INIT_RAD_S,
            omega_hint: None,
            v_mean: None,
            v2: 0.0,
            dv2: 0.0,
            lag_sum: 0.0,
            a2: 0.0,
            a2_weight: 0.0,
            sigma_a: WAVE_ACCEL_SIGMA_MPS2,
            recent: std::collections::VecDeque::new(),
            ahead: None,
            fix_cache: None,
            step_cache: None,
        })
    }

    /// The wave band's angular frequency in use, rad/s.
    pub fn omega_rad_s(&self) -> f64 {
        self.omega
    }

    /// Validity time of the last fix taken, seconds.
    pub fn last_fix_s(&self) -> Option<f64> {
        self.t
    }

    /// Validity time of the last fix seen (taken or refused by the χ² gate), seconds.
    pub fn last_seen_s(&self) -> Option<f64> {
        self.seen_t
    }

    /// Fixes refused by the χ² gate.
    pub fn gated(&self) -> u64 {
        self.gated
    }

    /// Fixes taken.
    pub fn taken(&self) -> u64 {
        self.taken
    }

    /// The variance a fix's velocity component is taken with (axis 0-1 horizontal, 2 vertical), m²/s²: the
    /// declared noise (`gnss_velocity_sigma_mps`), or what the fixes' innovations show beyond their
    /// prediction where that is more. A receiver noisier than declared (1 Hz, 0.3 m/s against 0.08 m/s
    /// declared) was taken as exact: the wave band's acceleration was the difference of noisy velocities, the
    /// heading worse than the plain tilt compensation's (truth-model seaways 21-30: 5.19° against 3.26°).
    /// At 1 Hz the excess also holds the prediction's own error over a second (the resonator's covariance
    /// is too small there: see the gate), which weighs the fixes as they deserve too.
    pub fn noise_var(&self, axis: usize) -> f64 {
        let declared = self.sigma_v * self.sigma_v;
        #[cfg(test)]
        if super::test_toggles() & 4194304 != 0 {
            return declared;
        }
        let seen = if axis < 2 { self.noise_h } else { self.noise_v };
        declared.max(seen)
    }

    /// A fix: the antenna's velocity (north, east, down; m/s) valid at `t_s`; `vertical` when its down
    /// component is measured (a climb), else it is not used. `Ok(false)`: refused by the χ² gate
    /// ([`CHI2_2_999`]), the state left as it was.
    pub fn push(
        &mut self,
        t_s: f64,
        v_ned: Vector3<f64>,
        vertical: bool,
    ) -> Result<bool, MarineError> {
        if !(t_s.is_finite() && v_ned.iter().all(|x| x.is_finite())) {
            return Err(MarineError::NotFinite { t_s });
        }
        if let Some(p) = self.seen_t.filter(|p| !(t_s > *p)) {
            return Err(MarineError::TimeOrder { t_s, previous_s: p });
        }
        self.seen_t = Some(t_s);
        self.seen_v = v_ned;
        let dt = self.t.map_or(f64::INFINITY, |p| t_s - p);
        if dt > MAX_FIX_GAP_S || vertical != self.vertical || self.gated_in_row >= MAX_GATED_IN_ROW
        {
            self.ahead = None;
            self.vertical = vertical;
            for (i, a) in self.axes.iter_mut().enumerate() {
                *a = Axis::start(v_ned[i], self.sigma_v, self.omega);
            }
            self.t = Some(t_s);
            self.gated_in_row = 0;
            self.taken += 1;
            return Ok(true);
        }
        let (phi, q) = Cached::get(&mut self.fix_cache, self.omega, self.sigma_a, dt);
        let mut axes = self.axes;
        let mut nis = 0.0;
        // Per axis the innovation's square less the prediction's variance.
        let mut excess = [0.0; 3];
        for (i, a) in axes.iter_mut().enumerate() {
            a.predict(&phi, &q);
            if i < 2 || vertical {
                let y = v_ned[i] - a.x[0];
                nis += y * y / (a.p[(0, 0)] + self.noise_var(i));
                excess[i] = y * y - a.p[(0, 0)];
            }
        }
        // Scaled by how far the taken fixes' own normalised innovation square runs above its expectation
        // (the model's covariance is too small at 1 Hz: a second's prediction of the waves, NIS 16-25 on the
        // truth model's seaway with 2 degrees of freedom, where at 5 Hz it is about 2).
        let dof = if vertical { 3.0 } else { 2.0 };
        let gate = if vertical { CHI2_3_999 } else { CHI2_2_999 } * self.nis_ratio.max(1.0);
        // `ATT_TOGGLES=8192`: no gate (the filter before it).
        #[cfg(test)]
        let gate = if super::test_toggles() & 8192 != 0 {
            f64::INFINITY
        } else {
            gate
        };
        if !(nis <= gate) {
            // Refused: the state stays the last fix's (the prediction carried ahead too).
            #[cfg(test)]
            if std::env::var("ATT_DEBUG_GATE").is_ok() {
                println!(
                    "gated {t_s:.2} nis {nis:.1} dt {dt:.2} ratio {:.2}",
                    self.nis_ratio
                );
            }
            self.gated += 1;
            self.gated_in_row += 1;
            return Ok(false);
        }
        self.gated_in_row = 0;
        self.taken += 1;
        self.nis_ratio += (nis / dof - self.nis_ratio) * NIS_RATIO_FRAC;
        self.ahead = None;
        for (i, a) in axes.iter_mut().enumerate() {
            if i < 2 || vertical {
                a.update(v_ned[i], self.noise_var(i));
            }
        }
        #[cfg(test)]
        if std::env::var("ATT_DEBUG_NOISE").is_ok() && self.taken % 30 == 0 {
            println!(
                "noise {t_s:.0} s: h {:.3} v {:.3} m/s, nis ratio {:.2}, p00 {:.3}, sigma_a {:.3} omega {:.3} w {:.3}",
                self.noise_h.max(0.0).sqrt(),
                self.noise_v.max(0.0).sqrt(),
                self.nis_ratio,
                self.axes[0].p[(0, 0)].sqrt(),
                self.sigma_a,
                self.omega,
                self.a2_weight
            );
        }
        // The wave band's mean square as the filter has it (its estimate's square and variance, horizontal).
        let a2 = 0.5
            * (0..2)
                .map(|i| self.axes[i].x[1].powi(2) + self.axes[i].p[(1, 1)])
                .sum::<f64>();
        let wa = (dt / OMEGA_TIME_S).clamp(0.0, 1.0);
        self.a2 += (a2 - self.a2) * wa;
        self.a2_weight += (1.0 - self.a2_weight) * wa;
        // Fixes that resolve the wave band (faster than SLOW_FIX_S) track it best with the prior's forcing
        // (truth-model seaways at 5 Hz, seeds 1-6 and 21-30: 1.608°, 1.443° against 1.681°, 1.639° with the
        // sea's own); slower ones predict it over a good part of a period, and there the sea's own weighs them.
        let sea = if dt > SLOW_FIX_S {
            self.sea_sigma()
        } else {
            WAVE_ACCEL_SIGMA_MPS2
        };
        if (sea - self.sigma_a).abs() > OMEGA_STEP * self.sigma_a {
            self.sigma_a = sea;
        }
        // This fix's excess counts from the next fix on.
        let frac = knob("ATT_MARINE_NOISE_FRAC", NOISE_FRAC);
        self.noise_h += (0.5 * (excess[0] + excess[1]) - self.noise_h) * frac;
        if vertical {
            self.noise_v += (excess[2] - self.noise_v) * frac;
        }
        self.axes = axes;
        self.t = Some(t_s);
        self.track_omega(t_s, dt, [v_ned.x, v_ned.y]);
        if let Some(w) = self.omega_hint {
            self.set_omega(w);
        }
        Ok(true)
    }

    /// `ω` from the fixes themselves (not from the filter's estimates, which lean to the model's `ω`): for a
    /// narrow band `E[|v(t) − v(t − T)|²] = 2 E[|v − v̄|²] (1 − cos ωT)`, the change's mean square less the
    /// noise's `2σ²` per axis.
    fn track_omega(&mut self, t_s: f64, dt: f64, v: [f64; 2]) {
        let frac = (dt / OMEGA_MEAN_TIME_S).clamp(0.0, 1.0);
        let mean = match self.v_mean {
            None => v,
            Some(m) => [m[0] + (v[0] - m[0]) * frac, m[1] + (v[1] - m[1]) * frac],
        };
        self.v_mean = Some(mean);
        self.recent.push_back((t_s, v));
        while self
            .recent
            .front()
            .is_some_and(|(t, _)| t_s - t > 2.0 * OMEGA_LAG_S)
        {
            self.recent.pop_front();
        }
        let Some(&(t0, v0)) = self
            .recent
            .iter()
            .rev()
            .find(|(t, _)| t_s - t >= OMEGA_LAG_S)
        else {
            return;
        };
        let lag = t_s - t0;
        let w = (dt / OMEGA_TIME_S).clamp(0.0, 1.0);
        let r = self.noise_var(0);
        let d2 = (v[0] - v0[0]).powi(2) + (v[1] - v0[1]).powi(2) - 4.0 * r;
        let s2 = (v[0] - mean[0]).powi(2) + (v[1] - mean[1]).powi(2);
        self.dv2 += (d2 - self.dv2) * w;
        self.v2 += (s2 - self.v2) * w;
        self.lag_sum += (lag - self.lag_sum) * w;
        if self.v2 > 1e-4 && self.lag_sum > 0.0 && self.omega_hint.is_none() {
            let c = (1.0 - self.dv2 / (2.0 * self.v2)).clamp(-1.0, 1.0);
            self.set_omega(c.acos() / self.lag_sum);
        }
    }

    /// The sea's own stationary 1σ of the wave band's acceleration per axis, m/s²: in a narrow band `ω` times
    /// the velocity's 1σ about its slow mean (the fixes' noise removed), within
    /// [`WAVE_ACCEL_SIGMA_MIN_MPS2`, `WAVE_ACCEL_SIGMA_MPS2`]. A calm sea under a fixed 1 m/s² took a noisy
    /// receiver's velocity changes for waves (truth-model seaways 21-30 with 1 Hz fixes of 0.3 m/s noise, the
    /// calm seeds 22, 29: 3.7-4.2° against the plain tilt compensation's 1.7°); with the sea's own, the wave
    /// band's prediction shrinks towards no acceleration (the plain's) as far as the fixes say little.
    fn sea_sigma(&self) -> f64 {
        #[cfg(test)]
        if super::test_toggles() & 8388608 != 0 {
            return WAVE_ACCEL_SIGMA_MPS2;
        }
        if self.a2_weight < 0.05 {
            return WAVE_ACCEL_SIGMA_MPS2;
        }
        (self.a2 / self.a2_weight)
            .sqrt()
            .clamp(WAVE_ACCEL_SIGMA_MIN_MPS2, WAVE_ACCEL_SIGMA_MPS2)
    }

    /// The module stands still ([`Marine::at_rest`]): no wave band and no manoeuvre, so each axis's
    /// acceleration state restarts at zero with its prior's variance, as at the first fix (a start after the
    /// stop is then taken as fast as a first one); the velocity and its variance are kept. Without it the
    /// resonator rang on after a stop with what the braking put in (its decay time `1/(ζω)` is 10-20 s; a car
    /// declared a boat, qa5's seed 301: 7.8° of pitch 0.3 s into a stop, −6.3° 2 s later, the still RMS
    /// 1.679° against the plain's 0.425°). Measured on the truth model's roads driven by a declared boat
    /// (GNSS 5 Hz, seeds 1-6): moving 3.966° → 3.936° with the prior's variance, 4.008° with the still
    /// accelerometer's spread instead.
    fn rest(&mut self) {
        let omega = self.omega;
        let ahead = self.ahead.iter_mut().flat_map(|(_, a)| a.iter_mut());
        for a in self.axes.iter_mut().chain(ahead) {
            *a = Axis::start(a.x[0], a.p[(0, 0)].sqrt(), omega);
        }
    }

    fn set_omega(&mut self, w: f64) {
        let w = w.clamp(OMEGA_MIN_RAD_S, OMEGA_MAX_RAD_S);
        if (w - self.omega).abs() > OMEGA_STEP * self.omega {
            self.omega = w;
        }
    }

    /// The antenna's acceleration predicted to `t_s` (north, east, down; m/s²) and its variance per axis, or
    /// `None` before the first fix. Calls with increasing times are cheap (the prediction is carried forward).
    pub fn predict(&mut self, t_s: f64) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let t0 = self.t?;
        let (mut ta, mut axes) = self.ahead.unwrap_or((t0, self.axes));
        if t_s < ta {
            (ta, axes) = (t0, self.axes);
        }
        let dt = t_s - ta;
        if dt > 0.0 {
            // From the fix to the first sample: an interval of its own; sample to sample: the cached step.
            let (phi, q) = if self.ahead.is_some() {
                Cached::get(&mut self.step_cache, self.omega, self.sigma_a, dt)
            } else {
                discretise(self.omega, self.sigma_a, dt)
            };
            for a in &mut axes {
                a.predict(&phi, &q);
            }
        }
        self.ahead = Some((t_s.max(ta), axes));
        let mut acc = Vector3::zeros();
        let mut var = Vector3::zeros();
        for (i, a) in axes.iter().enumerate() {
            (acc[i], var[i]) = a.accel();
        }
        if !self.vertical {
            acc.z = 0.0;
            var.z = WAVE_ACCEL_SIGMA_MPS2.powi(2);
        }
        Some((acc, var))
    }
}

/// The lever arm's acceleration in a narrow-band sea (see the module documentation): the antenna's offset
/// from the module in the level frame, `L = Rᵀ r`, swings about its slow mean `L̄` at the hull's angular
/// frequency `ω_r`, so `L̈ ≈ −ω_r² (L − L̄)`. `ω_r` from the field's swing in body axes (a rotation turns
/// the field; an acceleration does not): `ω_r² = E[|ṁ|²] / E[|m − m̄|²]` on 0.1 s block means of the field's
/// direction.
#[derive(Debug, Clone)]
pub struct LeverArm {
    r_m: Vector3<f64>,
    /// `L̄` (level frame of the attitudes fed) and when it was updated, and the mean square of `L − L̄`.
    l_mean: Option<(f64, Vector3<f64>)>,
    l_dev2: f64,
    /// The field's current block (samples, start time, sum of directions), the previous block's mean and
    /// time, the slow mean direction, and the running mean squares of its deviation and rate.
    block: (u32, f64, Vector3<f64>),
    prev_block: Option<(f64, Vector3<f64>)>,
    m_mean: Option<Vector3<f64>>,
    m_dev2: f64,
    m_rate2: f64,
    /// The hull's rotation from its mean attitude (body axes, the attitudes served): the current block,
    /// the previous block's mean and time, and per axis the running mean squares of it and its rate.
    t_block: (u32, f64, Vector3<f64>),
    t_prev: Option<(f64, Vector3<f64>)>,
    t_dev2: Vector3<f64>,
    t_rate2: Vector3<f64>,
}

impl LeverArm {
    /// The antenna at `r_m` from the module, body axes, metres.
    pub fn new(r_m: Vector3<f64>) -> Result<Self, MarineError> {
        if !r_m.iter().all(|x| x.is_finite() && x.abs() <= 100.0) {
            return Err(MarineError::Setting { name: "antenna_m" });
        }
        Ok(Self {
            r_m,
            l_mean: None,
            l_dev2: 0.0,
            block: (0, 0.0, Vector3::zeros()),
            prev_block: None,
            m_mean: None,
            m_dev2: 0.0,
            m_rate2: 0.0,
            t_block: (0, 0.0, Vector3::zeros()),
            t_prev: None,
            t_dev2: Vector3::zeros(),
            t_rate2: Vector3::zeros(),
        })
    }

    /// Each body axis's ω² of the hull's rotation (roll about x, pitch about y: their own periods) from the
    /// attitudes served, where that axis swings by more than `SWING_MIN_RAD`; else (and about z, which a
    /// lever arm along z hardly sees) the field's.
    fn omega2_axes(&self) -> Option<Vector3<f64>> {
        let field = self.omega2()?;
        Some(Vector3::from_fn(|i, _| {
            if i < 2 && self.t_dev2[i] > SWING_MIN_RAD * SWING_MIN_RAD {
                (self.t_rate2[i] / self.t_dev2[i])
                    .clamp(OMEGA_MIN_RAD_S.powi(2), OMEGA_MAX_RAD_S.powi(2))
            } else {
                field
            }
        }))
    }

    /// The hull's rotation `θ` from its mean attitude at `t_s` (body axes, radians).
    fn push_theta(&mut self, t_s: f64, theta: &Vector3<f64>) {
        let (n, t0, sum) = &mut self.t_block;
        if *n == 0 {
            *t0 = t_s;
        }
        *n += 1;
        *sum += theta;
        if t_s - *t0 < THETA_BLOCK_S {
            return;
        }
        let mean = *sum / f64::from(*n);
        let tb = *t0 + 0.5 * (t_s - *t0);
        self.t_block = (0, 0.0, Vector3::zeros());
        if let Some((tp, mp)) = self.t_prev.filter(|(tp, _)| tb - tp < 1.0) {
            let dt = tb - tp;
            let frac = (dt / OMEGA_TIME_S).clamp(0.0, 1.0);
            let rate = (mean - mp) / dt;
            self.t_dev2 += (mean.component_mul(&mean) - self.t_dev2) * frac;
            self.t_rate2 += (rate.component_mul(&rate) - self.t_rate2) * frac;
        }
        self.t_prev = Some((tb, mean));
    }

    /// The hull's angular frequency squared from the field's swing, rad²/s², once it swings by more than
    /// `SWING_MIN_RAD`.
    pub fn omega2(&self) -> Option<f64> {
        (self.m_dev2 > SWING_MIN_RAD * SWING_MIN_RAD).then(|| {
            (self.m_rate2 / self.m_dev2).clamp(OMEGA_MIN_RAD_S.powi(2), OMEGA_MAX_RAD_S.powi(2))
        })
    }

    /// A sample's field (body axes, any unit).
    pub fn push_field(&mut self, t_s: f64, m: &Vector3<f64>) {
        let u = m.normalize();
        let (n, t0, sum) = &mut self.block;
        if *n == 0 {
            *t0 = t_s;
        }
        *n += 1;
        *sum += u;
        if t_s - *t0 < SWING_BLOCK_S {
            return;
        }
        let mean_dir = sum.normalize();
        let tb = *t0 + 0.5 * (t_s - *t0);
        self.block = (0, 0.0, Vector3::zeros());
        if let Some((tp, mp)) = self.prev_block.filter(|(tp, _)| tb - tp < 1.0) {
            let dt = tb - tp;
            let frac = (dt / OMEGA_TIME_S).clamp(0.0, 1.0);
            let mm = self.m_mean.map_or(mean_dir, |x| {
                (x + (mean_dir - x) * (dt / OMEGA_MEAN_TIME_S)).normalize()
            });
            self.m_mean = Some(mm);
            self.m_dev2 += ((mean_dir - mm).norm_squared() - self.m_dev2) * frac;
            self.m_rate2 += (((mean_dir - mp) / dt).norm_squared() - self.m_rate2) * frac;
        }
        self.prev_block = Some((tb, mean_dir));
    }

    /// `L̄`, when it is recent.
    fn mean(&self, t_s: f64) -> Option<Vector3<f64>> {
        self.l_mean
            .filter(|(t, _)| t_s - t < MAX_FIX_GAP_S)
            .map(|(_, l)| l)
    }

    /// The attitude served at `t_s`: the level frame's north, east and down axes in body axes. `L̄` is kept
    /// in the level frame turned to the heading (forward, starboard, down): a turn turns the level frame's
    /// `L` of a lever arm along x, and a mean in the level frame would lag it.
    fn push_served(&mut self, t_s: f64, frame: &[Vector3<f64>; 3]) {
        let l = Vector3::from_fn(|i, _| frame[i].dot(&self.r_m));
        let l = to_heading(&l, frame, 1.0);
        self.l_mean = Some(match self.mean(t_s).zip(self.l_mean) {
            Some((m, (t0, _))) => {
                let frac = ((t_s - t0) / OMEGA_MEAN_TIME_S).clamp(0.0, 1.0);
                self.l_dev2 += ((l - m).norm_squared() - self.l_dev2)
                    * (t_s - t0).min(OMEGA_TIME_S)
                    / OMEGA_TIME_S;
                (t_s, m + (l - m) * frac)
            }
            None => (t_s, l),
        });
    }
}

/// The served down smoothed: per component a constant-acceleration Kalman filter (white jerk of density
/// `SMOOTH_JERK_PSD`) on the marine model's per-sample down, whose noise is the accelerometer's vibration
/// (0.5° per sample in the truth model's hull). Its bandwidth (`(q/(r dt))^(1/6)`, about 13 rad/s at 100 Hz)
/// is far above the waves' (0.6-1.6 rad/s): the lag of a sinusoid there is of the order `(ω/ω_b)³`.
#[derive(Debug, Clone, Default)]
struct Smooth {
    t: Option<f64>,
    x: [Vector3<f64>; 3],
    p: Matrix3<f64>,
}

impl Smooth {
    /// A new down `z` at `t_s` with noise variance `r` per component; the smoothed down and its variance.
    fn push(&mut self, t_s: f64, z: &Vector3<f64>, r: f64) -> (Vector3<f64>, f64) {
        let q_psd = knob("ATT_MARINE_SMOOTH_Q", SMOOTH_JERK_PSD);
        let gap = self.t.map_or(f64::INFINITY, |t| t_s - t);
        let continues = gap > 0.0 && gap < 0.5 && q_psd > 0.0 && r > 0.0;
        if !continues {
            for (i, x) in self.x.iter_mut().enumerate() {
                *x = Vector3::new(z[i], 0.0, 0.0);
            }
            self.p = Matrix3::from_diagonal(&Vector3::new(r.max(1e-12), 1.0, 10.0));
            self.t = Some(t_s);
            return (*z, r);
        }
        let dt = gap;
        let phi = Matrix3::new(1.0, dt, 0.5 * dt * dt, 0.0, 1.0, dt, 0.0, 0.0, 1.0);
        let (d2, d3) = (dt * dt, dt * dt * dt);
        let q = Matrix3::new(
            d3 * d2 / 20.0,
            d2 * d2 / 8.0,
            d3 / 6.0,
            d2 * d2 / 8.0,
            d3 / 3.0,
            d2 / 2.0,
            d3 / 6.0,
            d2 / 2.0,
            dt,
        ) * q_psd;
        let p = phi * self.p * phi.transpose() + q;
        let k: Vector3<f64> = p.column(0) / (p[(0, 0)] + r);
        let mut ikh = Matrix3::<f64>::identity();
        for i in 0..3 {
            ikh[(i, 0)] -= k[i];
        }
        self.p = ikh * p * ikh.transpose() + k * k.transpose() * r;
        let mut out = Vector3::zeros();
        for (i, x) in self.x.iter_mut().enumerate() {
            let pred = phi * *x;
            *x = pred + k * (z[i] - pred.x);
            out[i] = x.x;
        }
        self.t = Some(t_s);
        (out.normalize(), self.p[(0, 0)])
    }
}

/// A level-frame vector turned to the heading of `frame` (`sign` 1: north-east-down to forward-starboard-
/// down; −1: back).
fn to_heading(v: &Vector3<f64>, frame: &[Vector3<f64>; 3], sign: f64) -> Vector3<f64> {
    let (s, c) = frame[1].x.atan2(frame[0].x).sin_cos();
    let s = s * sign;
    Vector3::new(c * v.x + s * v.y, -s * v.x + c * v.y, v.z)
}

/// The down a seaway's sample has once the module's acceleration is removed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarineDown {
    /// Down in body axes (unit).
    pub down: Vector3<f64>,
    /// Variance of each tilt axis, rad².
    pub tilt_var_rad2: f64,
}

/// The marine motion model: the antenna's acceleration, the lever arm and the accelerometer's noise.
#[derive(Debug, Clone)]
pub struct Marine {
    gravity_mps2: f64,
    /// Fixes older than this (validity time before the sample) are not used, seconds.
    timeout_s: f64,
    wave: WaveAccel,
    lever: LeverArm,
    noise_var: Option<f64>,
    last: Option<(f64, Vector3<f64>)>,
    smooth: Smooth,
    /// The newest samples, for the stop test ([`Self::at_rest`]).
    still: super::Recent,
    /// With the antenna not declared or declared at the module ([`weighed`]; `None` for another declared
    /// arm): how far the aided down is taken from the plain one.
    undeclared: Option<UndeclaredWeight>,
    /// The last sample's antenna acceleration (magnetic level frame) and lever-arm term (body axes), for
    /// the tests' look inside.
    #[cfg(test)]
    pub(super) probe: (Vector3<f64>, Vector3<f64>),
    /// The truth's antenna acceleration (magnetic level frame) and module-less-antenna acceleration (level
    /// frame), for the tests' look at what each part costs.
    #[cfg(test)]
    pub(super) oracle: (Option<Vector3<f64>>, Option<Vector3<f64>>),
}

/// Whether the aided down is weighed against the plain one ([`UndeclaredWeight`]) for the antenna at `antenna_m`
/// (`None`: not declared): not declared, and declared at the module. At the module the aided down still carries
/// the wave acceleration's error from the fixes, which the weight trades against the plain down's: on the
/// harness seaways with the module at the antenna (`ATT_TRUTH_SEAWAY_AT_MODULE=1`, GNSS 5 Hz, seeds 21-30) 1.708°
/// RMS moving weighed, 1.893° taken as it is (not declared: 1.715°). Another declared arm is taken as it is (not
/// measured weighed).
fn weighed(antenna_m: Option<Vector3<f64>>) -> bool {
    antenna_m.is_none_or(|r| r == Vector3::zeros())
}

impl Marine {
    /// The model for a GNSS velocity of 1σ `sigma_v_mps` per component, the antenna at `antenna_m` from the
    /// module (body axes; `None`: not declared, taken at the module), the aided down weighed against the plain
    /// one when [`weighed`]; gravity `gravity_mps2`; fixes older than `timeout_s` are not used.
    pub fn new(
        sigma_v_mps: f64,
        antenna_m: Option<Vector3<f64>>,
        gravity_mps2: f64,
        timeout_s: f64,
    ) -> Result<Self, MarineError> {
        if !(gravity_mps2.is_finite() && gravity_mps2 > 0.0) {
            return Err(MarineError::Setting {
                name: "gravity_mps2",
            });
        }
        if !(timeout_s.is_finite() && timeout_s > 0.0) {
            return Err(MarineError::Setting { name: "timeout_s" });
        }
        Ok(Self {
            gravity_mps2,
            timeout_s,
            wave: WaveAccel::new(sigma_v_mps)?,
            lever: LeverArm::new(antenna_m.unwrap_or_else(Vector3::zeros))?,
            noise_var: None,
            last: None,
            smooth: Smooth::default(),
            still: super::Recent::new(super::STILL_WINDOW_S),
            undeclared: weighed(antenna_m).then(UndeclaredWeight::default),
            #[cfg(test)]
            probe: (Vector3::zeros(), Vector3::zeros()),
            #[cfg(test)]
            oracle: (None, None),
        })
    }

    /// The antenna's velocity filter.
    pub fn wave(&self) -> &WaveAccel {
        &self.wave
    }

    /// A fix's velocity (north, east, down, m/s; true north) valid at `t_s` on the samples' clock;
    /// `Ok(false)` when the χ² gate refused it (see [`WaveAccel::push`]).
    pub fn push_fix(
        &mut self,
        t_s: f64,
        v_ned: Vector3<f64>,
        vertical: bool,
    ) -> Result<bool, MarineError> {
        self.wave.omega_hint = self.lever.omega2().map(f64::sqrt);
        self.wave.push(t_s, v_ned, vertical)
    }

    /// Whether a fix recent enough serves the sample at `t_s`.
    pub fn aided(&self, t_s: f64) -> bool {
        self.wave
            .last_fix_s()
            .is_some_and(|t| t_s - t <= self.timeout_s)
    }

    /// The module stands still: the land model's stop test on the newest [`super::STILL_WINDOW_S`] of samples
    /// (the specific force's magnitude gravity's, little vibration, its direction and the field's steady) and
    /// the newest fix's horizontal speed at most [`super::STILL_MAX_GNSS_SPEED_MPS`]. A steady specific force
    /// leaves a constant acceleration, which the fixes' speed then bounds to zero: the module's acceleration is
    /// nil within the window's spread (the sd of `|f|`, returned, m/s²). A hull in a seaway is not still (its
    /// waves' heave shows in the spread, its roll in the rate), nor under way (the speed).
    fn at_rest(&self) -> Option<f64> {
        let st = self.still.stats()?;
        let v = self.wave.seen_v;
        let quiet = (st.f.norm() - self.gravity_mps2).abs() < super::STILL_MAX_FORCE_ERR_MPS2
            && st.sd < super::STILL_MAX_SD_MPS2
            && st.tilt_rate < super::STILL_MAX_TILT_RATE_DEG_S.to_radians()
            && st.field_rate < super::STILL_MAX_FIELD_RATE_DEG_S.to_radians();
        #[cfg(test)]
        if std::env::var("ATT_MARINE_NO_REST").is_ok() {
            return None;
        }
        (quiet && v.x.hypot(v.y) <= super::STILL_MAX_GNSS_SPEED_MPS).then_some(st.sd)
    }

    /// The down of the sample at `t_s` (specific force `f`, field `m`, body axes) with the module's
    /// acceleration removed, `ψ₀` the angle from magnetic to GNSS north (radians) and its variance; `None`
    /// without a recent fix or where the field is along the down.
    pub fn down(
        &mut self,
        t_s: f64,
        f: &Vector3<f64>,
        m: &Vector3<f64>,
        psi_rad: f64,
        psi_var_rad2: f64,
    ) -> Option<MarineDown> {
        self.lever.push_field(t_s, m);
        self.still.push(t_s, *f, *m);
        if !self.aided(t_s) {
            self.last = None;
            return None;
        }
        // At rest the module does not accelerate, the antenna neither (no rotation): the down is the
        // accelerometer's, and the wave filter carries no acceleration out of the stop.
        let rest = self.at_rest();
        if rest.is_some() {
            self.wave.rest();
        }
        let (a_true, var) = self.wave.predict(t_s)?;
        let (a_true, var) = match rest {
            Some(sd) => (Vector3::zeros(), Vector3::repeat(sd * sd)),
            None => (a_true, var),
        };
        let (s, c) = psi_rad.sin_cos();
        // True north to magnetic: the inverse of `solve`'s rotation by ψ₀.
        let a_ant = Vector3::new(
            a_true.x * c + a_true.y * s,
            -a_true.x * s + a_true.y * c,
            a_true.z,
        );
        #[cfg(test)]
        let a_ant = self.oracle.0.unwrap_or(a_ant);
        // The lever arm in a narrow band: R a_module = R a_antenna + ω_r² (r − R L̄). L̄'s down component
        // is along the down itself and only scales it (no loop through the served attitude there).
        let lever = self
            .lever
            .omega2_axes()
            .zip(self.lever.mean(t_s))
            .filter(|_| self.lever.r_m != Vector3::zeros() && rest.is_none());
        let r = self.lever.r_m;
        let r2 = r.norm_squared().max(1e-12);
        let mut down = -f.normalize();
        let mut frame = [Vector3::zeros(); 3];
        let mut scale = self.gravity_mps2 - a_ant.z;
        for _ in 0..ITERATIONS {
            let east = down.cross(m);
            let en = east.norm();
            if !(en > 1e-9 * m.norm()) {
                return None;
            }
            let east = east / en;
            let north = east.cross(&down);
            frame = [north, east, down];
            let lever = lever.map(|(w, lh)| (w, to_heading(&lh, &frame, -1.0)));
            let mut rhs = north * a_ant.x + east * a_ant.y - f;
            scale = self.gravity_mps2 - a_ant.z;
            #[cfg(test)]
            if let Some(d) = self.oracle.1 {
                rhs += north * d.x + east * d.y;
                scale -= d.z;
                down = rhs.normalize();
                continue;
            }
            let mut lhs = Matrix3::<f64>::identity() * scale;
            if let Some((w, lm)) = lever {
                // R L̄ − r = r × θ: the hull's rotation θ (body axes) from its mean attitude, and
                // R a_module = R a_antenna + (W θ) × r with W the axes' ω². The part of θ from L̄'s down
                // component is linear in the down being solved for: moved to the left (no loop through it).
                let theta0 = -r.cross(&(north * lm.x + east * lm.y - r)) / r2;
                rhs += w.component_mul(&theta0).cross(&r);
                let m_of =
                    |d: Vector3<f64>| -(w.component_mul(&r.cross(&d))).cross(&r) * (lm.z / r2);
                lhs -= Matrix3::from_columns(&[
                    m_of(Vector3::x()),
                    m_of(Vector3::y()),
                    m_of(Vector3::z()),
                ]);
                scale += w.mean() * lm.z;
            }
            if !(scale > 0.0) {
                return None;
            }
            down = lhs.lu().solve(&rhs)?.normalize();
        }
        // An antenna not declared is taken at the module: its lever arm's acceleration is then in the
        // aided down's error, and where the sea's is smaller the plain down is nearer (a module up a mast).
        // At rest the aided down is the plain one: nothing to weigh, and nothing learnt of the weight.
        let (down, undeclared_var) = match self.undeclared.as_mut().filter(|_| rest.is_none()) {
            Some(u) => u.weigh(t_s, f, m, &down),
            None => (down, 0.0),
        };
        // The accelerometer's own noise: the per-sample down's change (white: 4σ² over two axes); the down
        // served is smoothed, its variance the smoothing's.
        let noise = self.noise_var.unwrap_or(0.0);
        if let Some((t0, d0)) = self.last {
            let frac = ((t_s - t0) / NOISE_TIME_S).clamp(0.0, 1.0);
            let d2 = (down - d0).norm_squared() / 4.0;
            self.noise_var = Some(match self.noise_var {
                None => d2,
                Some(v) => v + (d2 - v) * frac,
            });
        }
        self.last = Some((t_s, down));
        let (down, noise) = self.smooth.push(t_s, &down, noise);
        frame[2] = down;
        let lever = lever.map(|(w, lh)| (w, to_heading(&lh, &frame, -1.0)));
        if let Some((_, lm)) = lever {
            let rl = frame[0] * lm.x + frame[1] * lm.y + down * lm.z;
            self.lever.push_theta(t_s, &(-r.cross(&(rl - r)) / r2));
        }
        #[cfg(test)]
        {
            let lt = lever.map_or(Vector3::zeros(), |(w, lm)| {
                let rl = frame[0] * lm.x + frame[1] * lm.y + down * lm.z;
                w.component_mul(&(-r.cross(&(rl - r)) / r2)).cross(&r)
            });
            self.probe = (a_ant, lt);
        }
        let var_h = 0.5 * (var.x + var.y);
        let a_h2 = a_ant.x * a_ant.x + a_ant.y * a_ant.y;
        let lever_var = lever.map_or(0.0, |(w, _)| {
            let w2 = w.mean();
            (knob("ATT_MARINE_LEVER_ERR", LEVER_MODEL_ERROR) * w2).powi(2) * self.lever.l_dev2
        });
        // The fixes' time offset from the samples is not known at sea (the road filter's τ is not
        // observable there): taken as 0 ± TIME_OFFSET_SIGMA_S, which moves the acceleration by ω |a| per s.
        let w = self.wave.omega_rad_s();
        let time_var = w * w * a_h2 * TIME_OFFSET_SIGMA_S * TIME_OFFSET_SIGMA_S;
        let tilt_var = ((var_h + lever_var + time_var + a_h2 * psi_var_rad2) / (scale * scale)
            + noise)
            .max(undeclared_var);
        self.lever.push_served(t_s, &frame);
        Some(MarineDown {
            down,
            tilt_var_rad2: tilt_var,
        })
    }
}

/// With the antenna not declared (taken at the module), the served down is `d₀ + k (d₁ − d₀)`, `d₀` the
/// plain tilt compensation's, `d₁` the aided one's: the aided down's error is the lever arm's acceleration
/// (`ω² θ × r` at the waves' period: a module 2.5 m up a mast rolling by 10° is 0.4 m/s² off), the plain's the
/// module's own; neither is known, but the field tells part of the result. The apparent dip (the field's
/// angle below the plane normal to a down) is constant where the down is right, and a down's error in the
/// field's vertical plane moves it one for one: `k` minimises the variance of the combination's apparent
/// dip about its mean (`k = −cov(δ₀, δ₁ − δ₀) / var(δ₁ − δ₀)`, within 0 … 1; the accelerometer's and the
/// field's noise are the same in both downs and leave `δ₁ − δ₀`), over [`UNDECLARED_FIT_TIME_S`], and that
/// variance is the tilt's per axis at least. The dip sees one tilt axis, the heading the other: `k` is
/// taken for both.
#[derive(Debug, Clone, Default)]
struct UndeclaredWeight {
    since: Option<f64>,
    last_t: f64,
    /// Running means of `δ₀` and of `δ₁ − δ₀` (radians), and the (co)variances `δ₀δ₀`, `δ₀Δ`, `ΔΔ` (rad²).
    m0: f64,
    md: f64,
    c00: f64,
    c0d: f64,
    cdd: f64,
}

impl UndeclaredWeight {
    /// The sample's aided down `aided` (specific force `f`, field `m`, body axes): the down served and the
    /// tilt's variance it has at least (rad²; 0 until the statistics span [`UNDECLARED_FIT_MIN_S`]).
    fn weigh(
        &mut self,
        t_s: f64,
        f: &Vector3<f64>,
        m: &Vector3<f64>,
        aided: &Vector3<f64>,
    ) -> (Vector3<f64>, f64) {
        let (Some(plain), Some(mh)) = ((-f).try_normalize(1e-12), m.try_normalize(1e-12)) else {
            return (*aided, 0.0);
        };
        let dip = |d: &Vector3<f64>| d.dot(&mh).clamp(-1.0, 1.0).asin();
        let d0 = dip(&plain);
        let dd = dip(aided) - d0;
        let since = *self.since.get_or_insert(t_s);
        let dt = (t_s - self.last_t).clamp(0.0, 1.0);
        self.last_t = t_s;
        let age = t_s - since;
        if age <= 0.0 {
            self.m0 = d0;
            self.md = dd;
        } else {
            let w = (dt / UNDECLARED_FIT_TIME_S.min(age)).min(1.0);
            let (e0, ed) = (d0 - self.m0, dd - self.md);
            self.m0 += w * e0;
            self.md += w * ed;
            // Exponentially weighted covariances (West's update).
            self.c00 += w * ((1.0 - w) * e0 * e0 - self.c00);
            self.c0d += w * ((1.0 - w) * e0 * ed - self.c0d);
            self.cdd += w * ((1.0 - w) * ed * ed - self.cdd);
        }
        let fixed = knob("ATT_MARINE_UNDECLARED_K", -1.0);
        let k = if fixed >= 0.0 {
            fixed.min(1.0)
        } else if age >= UNDECLARED_FIT_MIN_S && self.cdd > 0.0 {
            (-self.c0d / self.cdd).clamp(0.0, 1.0)
        } else {
            return (*aided, 0.0);
        };
        let var = (self.c00 + 2.0 * k * self.c0d + k * k * self.cdd).max(0.0);
        let down = (plain + (aided - plain) * k)
            .try_normalize(1e-12)
            .unwrap_or(*aided);
        (
            down,
            if age >= UNDECLARED_FIT_MIN_S {
                var
            } else {
                0.0
            },
        )
    }
}

/// What [`Retrodicted::push_fix`] did with a fix.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FixTaken {
    /// Not yet due: it is taken at its stamp.
    OnTime,
    /// Due before samples already seen: the model was re-run from before its stamp with it.
    Retrodicted,
    /// Due before what the model keeps (its window): refused.
    TooLate,
    /// Its stamp is a fix's already held: refused.
    Repeated,
}

/// A sample as the model saw it, and the `ψ₀` (value, variance) its down was asked with, if it was.
#[derive(Debug, Clone, Copy)]
struct Logged {
    t_s: f64,
    f: Vector3<f64>,
    m: Vector3<f64>,
    down: Option<(f64, f64)>,
}

/// A restore point at least this often without fixes, seconds (a late first fix still finds one).
const SNAPSHOT_EVERY_S: f64 = 0.25;

/// The marine model with each fix taken at its stamp plus a hold, whatever its arrival (issue 28 item 5).
///
/// A fix reaches the service late by the receiver's latency and by the host's load (measured beside the whole
/// test suite on 2 cores: beyond the hold), where a replay of its recording hands it over at its stamp: the
/// wave filters keep the difference (1.09° RMS between the service and its offline twin). So the model's
/// state is kept before each sample at which it took fixes (and every `SNAPSHOT_EVERY_S`), with the samples
/// it saw, over a window; a fix due before samples already seen restores the last state without it and
/// re-runs those samples. What was served meanwhile stays served (the heading of a sample is for that
/// sample); from the fix's arrival on, the state is the one a fix on time gives, to the bit. A fix due before
/// the window is refused and counted: with the window the fix timeout less the hold, such a fix could not
/// have served a sample anyway.
#[derive(Debug, Clone)]
pub struct Retrodicted {
    /// The model, as of the last sample.
    pub(super) model: Marine,
    hold_s: f64,
    window_s: f64,
    /// Fixes by stamp (time, north-east-down velocity, whether the down is measured) from the oldest restore
    /// point's last fix on, those not yet due included.
    fixes: VecDeque<(f64, Vector3<f64>, bool)>,
    /// The samples from the oldest restore point on.
    log: VecDeque<Logged>,
    /// Restore points: the model before the sample at that time.
    snaps: VecDeque<(f64, Marine)>,
    late: u64,
    retrodicted: u64,
}

impl Retrodicted {
    /// `model` takes each fix at the first sample `hold_s` past its stamp; fixes due up to `window_s` before
    /// the newest sample are retrodicted.
    pub fn new(model: Marine, hold_s: f64, window_s: f64) -> Result<Self, MarineError> {
        if !(hold_s.is_finite() && hold_s >= 0.0) {
            return Err(MarineError::Setting { name: "hold_s" });
        }
        if !(window_s.is_finite() && window_s > 0.0) {
            return Err(MarineError::Setting { name: "window_s" });
        }
        Ok(Self {
            model,
            hold_s,
            window_s,
            fixes: VecDeque::new(),
            log: VecDeque::new(),
            snaps: VecDeque::new(),
            late: 0,
            retrodicted: 0,
        })
    }

    /// The model.
    pub fn model(&self) -> &Marine {
        &self.model
    }

    /// The antenna moved to `r_m` (body axes, m; `None`: not declared): the lever arm's statistics restart;
    /// no fix is retrodicted across the change.
    pub fn set_antenna_m(&mut self, r_m: Option<Vector3<f64>>) -> Result<(), MarineError> {
        self.model.lever = LeverArm::new(r_m.unwrap_or_else(Vector3::zeros))?;
        // Still not declared: the weight's statistics go on (they are the field's, not the arm's).
        self.model.undeclared = if weighed(r_m) {
            Some(self.model.undeclared.take().unwrap_or_default())
        } else {
            None
        };
        self.snaps.clear();
        self.log.clear();
        Ok(())
    }

    /// Fixes refused as later than the window, and fixes taken by re-running the model.
    pub fn late_and_retrodicted(&self) -> (u64, u64) {
        (self.late, self.retrodicted)
    }

    /// Fixes the model's χ² gate refused (see [`WaveAccel::push`]).
    pub fn gated(&self) -> u64 {
        self.model.wave.gated()
    }

    /// Fixes the model took (counted in its state: a re-run after a late fix counts each once).
    pub fn taken(&self) -> u64 {
        self.model.wave.taken()
    }

    /// A fix's velocity (north, east, down, m/s; true north) valid at `t_s`, whenever it arrives (in any
    /// order within the window).
    pub fn push_fix(
        &mut self,
        t_s: f64,
        v_ned: Vector3<f64>,
        vertical: bool,
    ) -> Result<FixTaken, MarineError> {
        if !(t_s.is_finite() && v_ned.iter().all(|x| x.is_finite())) {
            return Err(MarineError::NotFinite { t_s });
        }
        let pos = self.fixes.partition_point(|f| f.0 < t_s);
        if self.fixes.get(pos).is_some_and(|f| f.0 == t_s) {
            return Ok(FixTaken::Repeated);
        }
        let due = t_s + self.hold_s;
        let Some(due_at) = self.log.iter().find(|l| due <= l.t_s).map(|l| l.t_s) else {
            // Not due at any sample seen: taken at its time, unless the model already took a later one.
            if self.model.wave.last_seen_s().is_some_and(|lf| t_s <= lf) {
                self.late += 1;
                return Ok(FixTaken::TooLate);
            }
            self.fixes.insert(pos, (t_s, v_ned, vertical));
            return Ok(FixTaken::OnTime);
        };
        // The last restore point at or before the sample where it was due, whose model lacks it.
        let Some(i) = self
            .snaps
            .iter()
            .rposition(|(ts, m)| *ts <= due_at && m.wave.last_seen_s().is_none_or(|lf| lf < t_s))
        else {
            self.late += 1;
            return Ok(FixTaken::TooLate);
        };
        self.fixes.insert(pos, (t_s, v_ned, vertical));
        let from = self.snaps[i].0;
        self.snaps.truncate(i + 1);
        let Some((_, model)) = self.snaps.pop_back() else {
            return Ok(FixTaken::TooLate);
        };
        self.model = model;
        let start = self.log.partition_point(|l| l.t_s < from);
        let replay: Vec<Logged> = self.log.drain(start..).collect();
        for l in replay {
            self.sample(l.t_s, &l.f, &l.m);
            if let Some((psi, var)) = l.down {
                let _ = self.down(l.t_s, &l.f, &l.m, psi, var);
            }
        }
        self.retrodicted += 1;
        Ok(FixTaken::Retrodicted)
    }

    /// A sample at `t_s` (specific force `f`, field `m`, body axes; increasing times): the fixes due there
    /// are handed to the model.
    pub fn sample(&mut self, t_s: f64, f: &Vector3<f64>, m: &Vector3<f64>) {
        let last = self.model.wave.last_seen_s();
        let next = self
            .fixes
            .partition_point(|x| last.is_some_and(|lf| x.0 <= lf));
        let due = self
            .fixes
            .get(next)
            .is_some_and(|x| x.0 + self.hold_s <= t_s);
        if due
            || self
                .snaps
                .back()
                .is_none_or(|(ts, _)| t_s - ts >= SNAPSHOT_EVERY_S)
        {
            self.snaps.push_back((t_s, self.model.clone()));
        }
        for &(tf, v, vertical) in self.fixes.range(next..) {
            if tf + self.hold_s > t_s {
                break;
            }
            // In order and finite (checked on the way in): only the χ² gate refuses (counted in the model's
            // state, so that a re-run after a late fix counts it once).
            let _ = self.model.push_fix(tf, v, vertical);
        }
        self.log.push_back(Logged {
            t_s,
            f: *f,
            m: *m,
            down: None,
        });
        // Keep the last restore point at or before the window's start, and what it needs.
        while self.snaps.len() >= 2 && self.snaps[1].0 <= t_s - self.window_s {
            self.snaps.pop_front();
        }
        if let Some((t0, m0)) = self.snaps.front() {
            while self.log.front().is_some_and(|l| l.t_s < *t0) {
                self.log.pop_front();
            }
            let lf0 = m0.wave.last_seen_s();
            while self
                .fixes
                .front()
                .is_some_and(|x| lf0.is_some_and(|lf| x.0 <= lf))
            {
                self.fixes.pop_front();
            }
        }
    }

    /// [`Marine::down`] for the sample last given to [`Self::sample`].
    pub fn down(
        &mut self,
        t_s: f64,
        f: &Vector3<f64>,
        m: &Vector3<f64>,
        psi_rad: f64,
        psi_var_rad2: f64,
    ) -> Option<MarineDown> {
        if let Some(l) = self.log.back_mut().filter(|l| l.t_s == t_s) {
            l.down = Some((psi_rad, psi_var_rad2));
        }
        self.model.down(t_s, f, m, psi_rad, psi_var_rad2)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// A sinusoidal sea: velocity `A ω cos(ω t + φ)` per axis (true accel `−A ω² sin(ω t + φ)`).
    fn sea(t: f64, omega: f64) -> (Vector3<f64>, Vector3<f64>) {
        let amp = Vector3::new(0.6, 0.4, 0.5);
        let ph = Vector3::new(0.3, 1.9, 4.0);
        let course = Vector3::new(3.0, 0.0, 0.0);
        let v = course + Vector3::from_fn(|i, _| amp[i] * omega * (omega * t + ph[i]).cos());
        let a = Vector3::from_fn(|i, _| -amp[i] * omega * omega * (omega * t + ph[i]).sin());
        (v, a)
    }

    #[test]
    fn the_antenna_acceleration_of_a_sinusoidal_sea_is_predicted_over_the_latency() {
        let omega = TAU / 5.5;
        // Without noise the prediction is near exact; with a receiver's 0.05 m/s it is noise-limited (the
        // acceleration is the velocity's derivative).
        for (noise, limit_of_truth) in [(0.0, 0.12), (0.05, 0.45)] {
            let mut w = WaveAccel::new(0.05).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let n = Normal::new(0.0, noise).unwrap();
            let (mut e2, mut a2, mut var, mut k, mut within) = (0.0, 0.0, 0.0, 0.0, 0.0);
            for i in 0..1500 {
                let t = f64::from(i) * 0.2;
                let (v, _) = sea(t, omega);
                let noisy = v + Vector3::from_fn(|_, _| n.sample(&mut rng));
                w.push(t, noisy, true).unwrap();
                if t > 60.0 {
                    // Predicted 0.3 s past the fix (a receiver's latency and a sample in between).
                    let (a, vr) = w.predict(t + 0.3).unwrap();
                    let (_, truth) = sea(t + 0.3, omega);
                    let err = a - truth;
                    e2 += err.norm_squared() / 3.0;
                    a2 += truth.norm_squared() / 3.0;
                    var += vr.sum() / 3.0;
                    within += err
                        .iter()
                        .zip(vr.iter())
                        .filter(|(e, v)| e.abs() <= 2.0 * v.sqrt())
                        .count() as f64;
                    k += 1.0;
                }
            }
            let (rms, truth_rms) = ((e2 / k).sqrt(), (a2 / k).sqrt());
            println!(
                "noise {noise} m/s: error {rms:.4} m/s² RMS of {truth_rms:.3}, 1σ {:.4}, ω {:.4} for {omega:.4}",
                (var / k).sqrt(),
                w.omega_rad_s()
            );
            assert!(
                rms < limit_of_truth * truth_rms,
                "noise {noise}: RMS error {rms:.4} m/s² of {truth_rms:.3}"
            );
            assert!(
                (w.omega_rad_s() / omega - 1.0).abs() < 0.03,
                "ω {} for {omega}",
                w.omega_rad_s()
            );
            // The covariance holds the error.
            assert!(
                within / (3.0 * k) > 0.9,
                "within 2σ {:.3}",
                within / (3.0 * k)
            );
        }
    }

    #[test]
    fn a_receiver_noisier_than_declared_is_weighed_by_its_innovations() {
        // 1 Hz fixes with 0.3 m/s of noise, declared 0.08 m/s, in a calm sea (half of `sea`'s orbits):
        // taken as declared, the wave band was the noisy velocities' difference (measured 0.73 m/s² RMS of
        // error for an acceleration of 0.24 m/s² RMS); with the noise the innovations show and the sea's own
        // stationary 1σ, 0.31 m/s² (`ATT_TOGGLES` 4194304 and 8388608 turn the two off). Still above the
        // acceleration itself here, 0.5 s past a 1 Hz fix in so calm a sea: the sea's own 1σ comes out low
        // (0.11 m/s²), not yet understood.
        let omega = TAU / 5.5;
        let mut w = WaveAccel::new(0.08).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let n = Normal::new(0.0, 0.3).unwrap();
        let (mut e2, mut a2, mut k, mut within) = (0.0, 0.0, 0.0, 0.0);
        for i in 0..600 {
            let t = f64::from(i);
            let (v, _) = sea(t, omega);
            let calm = Vector3::new(3.0, 0.0, 0.0) + (v - Vector3::new(3.0, 0.0, 0.0)) * 0.5;
            let noisy = calm + Vector3::from_fn(|_, _| n.sample(&mut rng));
            w.push(t, noisy, true).unwrap();
            if t > 60.0 {
                let (a, vr) = w.predict(t + 0.5).unwrap();
                let truth = sea(t + 0.5, omega).1 * 0.5;
                for j in 0..2 {
                    let err = a[j] - truth[j];
                    e2 += err * err;
                    a2 += truth[j] * truth[j];
                    within += f64::from(u8::from(err.abs() <= 2.0 * vr[j].sqrt()));
                    k += 1.0;
                }
            }
        }
        let (rms, truth_rms) = ((e2 / k).sqrt(), (a2 / k).sqrt());
        println!(
            "error {rms:.3} m/s² RMS of {truth_rms:.3}, within 2σ {:.3}, noise {:.3} m/s, sea {:.3} m/s²",
            within / k,
            w.noise_var(0).sqrt(),
            w.sigma_a
        );
        assert!(rms < 0.4, "RMS error {rms:.3} m/s² of {truth_rms:.3}");
        assert!(w.noise_var(0).sqrt() > 0.2, "{}", w.noise_var(0).sqrt());
        assert!(within / k > 0.9, "within 2σ {:.3}", within / k);
    }

    #[test]
    fn fixes_out_of_order_or_not_finite_are_typed_errors() {
        let mut w = WaveAccel::new(0.05).unwrap();
        assert!(w.predict(0.0).is_none());
        w.push(1.0, Vector3::new(1.0, 0.0, 0.0), false).unwrap();
        assert_eq!(
            w.push(1.0, Vector3::zeros(), false),
            Err(MarineError::TimeOrder {
                t_s: 1.0,
                previous_s: 1.0
            })
        );
        assert_eq!(
            w.push(2.0, Vector3::new(f64::NAN, 0.0, 0.0), false),
            Err(MarineError::NotFinite { t_s: 2.0 })
        );
        assert!(WaveAccel::new(0.0).is_err());
        assert!(LeverArm::new(Vector3::new(f64::INFINITY, 0.0, 0.0)).is_err());
        assert!(Marine::new(0.05, None, -1.0, 1.0).is_err());
        // The aided down weighed against the plain one not declared and at the module, not for another arm.
        for (r, weighed) in [
            (None, true),
            (Some(Vector3::zeros()), true),
            (Some(Vector3::new(-1.0, 0.0, 2.5)), false),
        ] {
            let m = Marine::new(0.05, r, 9.81, 1.0).unwrap();
            assert_eq!(m.undeclared.is_some(), weighed, "{r:?}");
        }
        // Without a climb the vertical is not taken from the fix.
        let (a, v) = w.predict(1.2).unwrap();
        assert_eq!(a.z, 0.0);
        assert!(v.z > 0.5);
    }

    #[test]
    fn a_fix_far_outside_its_prediction_is_refused_until_five_in_a_row_restart_the_filter() {
        // A hull moving at 3 m/s north through a sinusoidal sea at 5 Hz: every fix taken. Then one 5 m/s off:
        // refused (Ok(false)), counted, the prediction unchanged; five in a row restart the filter from the
        // next (a sea the model lost must not leave the heading on a stale prediction).
        let omega = TAU / 6.0;
        let mut w = WaveAccel::new(0.05).unwrap();
        let v_at = |t: f64| Vector3::new(3.0 + 0.5 * (omega * t).sin(), 0.0, 0.0);
        let mut t = 0.0;
        while t < 60.0 {
            assert_eq!(w.push(t, v_at(t), false), Ok(true), "at {t} s");
            t += 0.2;
        }
        assert_eq!(w.gated(), 0);
        let before = w.predict(t).unwrap();
        assert_eq!(
            w.push(t, v_at(t) + Vector3::new(5.0, 0.0, 0.0), false),
            Ok(false)
        );
        assert_eq!(w.gated(), 1);
        assert!(
            w.last_fix_s().is_some_and(|lf| lf < t),
            "{:?}",
            w.last_fix_s()
        );
        let after = w.predict(t + 0.01).unwrap();
        assert!(
            (after.0 - before.0).norm() < 0.05,
            "{after:?} against {before:?}"
        );
        // A stamp already seen (refused or not) is out of order.
        assert!(w.push(t, v_at(t), false).is_err());
        for k in 1..5 {
            let tk = t + 0.2 * f64::from(k);
            assert_eq!(
                w.push(tk, v_at(tk) + Vector3::new(5.0, 0.0, 0.0), false),
                Ok(false)
            );
        }
        assert_eq!(w.gated(), 5);
        let tr = t + 1.0;
        assert_eq!(
            w.push(tr, v_at(tr) + Vector3::new(5.0, 0.0, 0.0), false),
            Ok(true)
        );
        assert_eq!(w.last_fix_s(), Some(tr));
    }

    #[test]
    fn the_discretisation_matches_small_steps() {
        // Φ over 0.2 s against ten Euler-free steps of 0.02 s (the same exponential, composed).
        let (phi, q) = discretise(1.1, WAVE_ACCEL_SIGMA_MPS2, 0.2);
        let (phi1, q1) = discretise(1.1, WAVE_ACCEL_SIGMA_MPS2, 0.02);
        let mut p = M4::identity();
        let mut qq = M4::zeros();
        for _ in 0..10 {
            p = phi1 * p;
            qq = phi1 * qq * phi1.transpose() + q1;
        }
        assert!((phi - p).norm() < 1e-10, "{}", (phi - p).norm());
        assert!(
            (q - qq).norm() < 1e-10 * q.norm().max(1.0),
            "{}",
            (q - qq).norm()
        );
        // A resonator without forcing turns its phase at ω: a(0) = 1, j(0) = 0 ⇒ a(t) ≈ e^{−ζωt} cos(ω_d t).
        let (phi, _) = discretise(1.0, WAVE_ACCEL_SIGMA_MPS2, 1.0);
        let a = phi[(1, 1)];
        let wd = (1.0 - WAVE_DAMPING * WAVE_DAMPING).sqrt();
        let expect = (-WAVE_DAMPING).exp() * (wd.cos() + WAVE_DAMPING / wd * wd.sin());
        assert!((a - expect).abs() < 1e-9, "{a} {expect}");
    }

    /// A hull rolling about x (and pitching about y) at `omega` with the antenna `r` from the module, the
    /// antenna on a sinusoidal orbit: the specific force and field the module reads, and the true down.
    /// A hull rolling by 0.2 rad and pitching by 0.07 rad at a 6 s period, its antenna on an `orbit_m` orbit
    /// and at `r` from the module (body axes: (−1, 0, 2.5) m, the module up a mast), GNSS 5 Hz, heading 30°;
    /// the marine model told the antenna at `declared`. Returns it and the RMS tilt errors after 60 s, plain
    /// and marine, degrees.
    fn rolling_hull(
        r: Vector3<f64>,
        orbit_m: f64,
        declared: Option<Vector3<f64>>,
    ) -> (Marine, f64, f64) {
        let omega = TAU / 6.0;
        let g = 9.81;
        let field_n = Vector3::new(20.0, 0.0, 40.0);
        let attitude = |t: f64| {
            let roll = 0.2 * (omega * t).sin();
            let pitch = 0.07 * (omega * 0.8 * t + 1.0).sin();
            crate::frame::body_from_ned(30.0, pitch.to_degrees(), roll.to_degrees())
        };
        let module_pos = |t: f64| {
            // Antenna on its orbit at the origin plus the course; the module at −Rᵀ r from it.
            let orbit = Vector3::new((omega * t).cos(), 0.0, (omega * t).sin()) * orbit_m;
            let ant = Vector3::new(3.0 * t, 0.0, 0.0) + orbit;
            (ant, ant - attitude(t).transpose() * r)
        };
        let mut m = Marine::new(0.05, declared, g, 1.5).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = Normal::new(0.0, 0.05).unwrap();
        let vib = Normal::new(0.0, 0.05).unwrap();
        let h = 1e-3;
        let (mut e_plain, mut e_marine, mut k) = (0.0, 0.0, 0.0);
        for i in 0..(200 * 100) {
            let t = f64::from(i) * 0.01;
            if i % 20 == 0 {
                // A fix stamped at its validity time, 0.2 s before it reaches the filter.
                let tf = t - 0.2;
                if tf >= 0.0 {
                    let v = (module_pos(tf + h).0 - module_pos(tf - h).0) / (2.0 * h);
                    let noisy = v + Vector3::from_fn(|_, _| n.sample(&mut rng));
                    m.push_fix(tf, noisy, true).unwrap();
                }
            }
            let rot = attitude(t);
            let acc = (module_pos(t + h).1 - 2.0 * module_pos(t).1 + module_pos(t - h).1) / (h * h);
            let f = rot * (acc - Vector3::new(0.0, 0.0, g))
                + Vector3::from_fn(|_, _| vib.sample(&mut rng));
            let fm = rot * field_n;
            let truth = rot * Vector3::z();
            let out = m.down(t, &f, &fm, 0.0, 0.0);
            if t > 60.0 {
                let out = out.unwrap();
                e_plain += (-f.normalize()).cross(&truth).norm_squared();
                e_marine += out.down.cross(&truth).norm_squared();
                k += 1.0;
            }
        }
        let (plain, marine) = (
            (e_plain / k).sqrt().to_degrees(),
            (e_marine / k).sqrt().to_degrees(),
        );
        (m, plain, marine)
    }

    #[test]
    fn the_module_down_of_a_rolling_hull_with_a_lever_arm_is_known() {
        let g = 9.81;
        let field_n = Vector3::new(20.0, 0.0, 40.0);
        let r = Vector3::new(-1.0, 0.0, 2.5);
        let (mut m, plain, marine) = rolling_hull(r, 0.5, Some(r));
        println!("tilt error plain {plain:.2}°, marine {marine:.2}°");
        // The fixes stop: 1.5 s after the last one's stamp the marine model no longer serves.
        let last = m.wave().last_fix_s().unwrap();
        let f_end = Vector3::new(0.0, 0.0, -g);
        assert!(m.aided(last + 1.4));
        assert!(!m.aided(last + 1.6));
        assert!(m.down(last + 1.6, &f_end, &field_n, 0.0, 0.0).is_none());
        assert!(plain > 2.5, "plain {plain:.2}°");
        assert!(
            marine < 0.5 * plain,
            "marine {marine:.2}° against plain {plain:.2}°"
        );
    }

    #[test]
    fn a_car_declared_a_boat_stands_on_the_accelerometer_down_at_a_stop() {
        // A car (a level road, pitch 2°, roll −1°) whose speed swings 8 ± 2 m/s, brakes at 1.5 m/s² from
        // 30 s and stands from 35.3 s; fixes at 5 Hz, 0.2 s late, below 0.5 m/s zero as a receiver's speed
        // without a track gives them. The old model's resonator rang on with the braking (`ATT_MARINE_NO_REST=1`:
        // RMS 0.875°, worst 7.06°; now 0.042°, 0.119°).
        let g = 9.81;
        let field_n = Vector3::new(20.0, 0.0, 40.0);
        let rot = crate::frame::body_from_ned(30.0, 2.0, -1.0);
        let heading = 30f64.to_radians();
        let dir = Vector3::new(heading.cos(), heading.sin(), 0.0);
        let (t_brake, decel) = (30.0f64, 1.5);
        let v_brake = 8.0 + 2.0 * (0.5 * t_brake).sin();
        let t_stop = t_brake + v_brake / decel;
        let speed_accel = |t: f64| {
            if t < t_brake {
                (8.0 + 2.0 * (0.5 * t).sin(), (0.5 * t).cos())
            } else if t < t_stop {
                (v_brake - decel * (t - t_brake), -decel)
            } else {
                (0.0, 0.0)
            }
        };
        let mut m = Marine::new(0.05, None, g, 1.5).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = Normal::new(0.0, 0.05).unwrap();
        let vib = Normal::new(0.0, 0.01).unwrap();
        let (mut e2, mut k, mut worst) = (0.0, 0.0, 0.0f64);
        for i in 0..(60 * 100) {
            let t = f64::from(i) * 0.01;
            let tf = t - 0.2;
            if i % 20 == 0 && tf >= 0.0 {
                let (v, _) = speed_accel(tf);
                let noisy = v + n.sample(&mut rng);
                let h = if noisy < 0.5 { 0.0 } else { noisy };
                let climb = n.sample(&mut rng);
                m.push_fix(tf, Vector3::new(h * dir.x, h * dir.y, climb), true)
                    .unwrap();
            }
            let (_, a) = speed_accel(t);
            let f = rot * (dir * a - Vector3::new(0.0, 0.0, g))
                + Vector3::from_fn(|_, _| vib.sample(&mut rng));
            let out = m.down(t, &f, &(rot * field_n), 0.0, 0.0);
            if t > t_stop + 1.0 {
                let err = out
                    .unwrap()
                    .down
                    .cross(&(rot * Vector3::z()))
                    .norm()
                    .to_degrees();
                e2 += err * err;
                k += 1.0;
                worst = worst.max(err);
            }
        }
        let rms = (e2 / k).sqrt();
        println!("standing: tilt error RMS {rms:.3}°, worst {worst:.3}°");
        assert!(rms < 0.1 && worst < 0.3, "RMS {rms:.3}°, worst {worst:.3}°");
    }

    #[test]
    fn an_undeclared_antenna_up_a_mast_is_not_worse_than_the_plain_down() {
        // The same hull, the antenna not declared (taken at the module): the aided down then carries the
        // lever arm's acceleration, which up a tall mast exceeds the module's own. The field's apparent dip
        // says how much of the aided down to take.
        for (r, orbit) in [
            ([-1.0, 0.0, 2.5], 0.5),
            ([-1.0, 0.0, 4.0], 0.2),
            ([0.0, 0.0, 4.0], 0.3),
        ] {
            let (_, plain, marine) = rolling_hull(Vector3::from(r), orbit, None);
            println!("r {r:?} m, orbit {orbit} m: tilt error plain {plain:.2}°, marine undeclared {marine:.2}°");
            // Measured 2.74, 3.77, 3.85° against the plain's 3.27, 3.80, 3.94°; the aided down alone
            // (`ATT_MARINE_UNDECLARED_K=1`, as before) 2.85, 4.00, 4.02°.
            assert!(
                marine <= plain,
                "r {r:?}: marine {marine:.2}° against plain {plain:.2}°"
            );
        }
    }
}
