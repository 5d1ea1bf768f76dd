//! A truth model of the module for simulation and tests: chosen (or seeded random) errors of both triads,
//! hard and soft iron, a bridge offset that drifts with temperature, first-order temperature coefficients of
//! both triads' sensitivity and bias ([`TriadTempco`]), noise and quantisation, motion scripts made of static
//! intervals joined by motion with linear acceleration, and temperature scripts ([`TemperatureScript`]).
//!
//! The simulator drives the same code, so what the tests score is what the simulator streams.
//!
//! Its own crate (`compassd-truth`): the simulator, the tests, the benchmarks and `compassd synth` use it; no
//! library that serves a user depends on it (it brings the random-number crates, which the maths does not
//! need). compassd-model's own unit tests compile this source as a module of theirs (see model's `lib.rs`).

// `!(x > y)` is deliberate, as in compassd-model: a NaN must fail every range check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, StandardNormal};
use serde::{Deserialize, Serialize};

// The frame helpers and the nominal scales were born here; re-exported so callers keep one path.
pub use compassd_model::frame::{body_from_ned, euler_deg, field_ned};
use compassd_model::geo::STANDARD_GRAVITY_MPS2;
use compassd_model::setreset::SetResetPair;
use compassd_model::triad::{nearest_rotation, ScalarParams, TriadParams};
pub use compassd_model::triad::{NOMINAL_ACCEL_COUNTS_PER_MPS2, NOMINAL_MAG_COUNTS_PER_UT};

pub mod alignment;
pub mod drive;
pub mod evaluate;
pub mod iron;
pub mod seaway;
mod vehicle;

/// The temperature at which a [`TruthModule`]'s scales and biases are given, °C.
pub const TRUTH_REFERENCE_TEMPERATURE_C: f64 = 25.0;

/// First-order temperature coefficients of one triad about [`TRUTH_REFERENCE_TEMPERATURE_C`] (`T₀`):
///
/// ```text
/// S(T) = S·(I + diag(k_s)·(T − T₀))        b(T) = b + k_b·(T − T₀)
/// ```
///
/// so that the reading at temperature `T` is `y = S(T)·T·M·u + b(T)` (paper eq. 2 with `S` and `b` drifting).
/// For the magnetometer `u` includes the hard iron, so the hard iron's share of the bias follows the sensitivity,
/// and `k_b` is the electrical bias drift that survives set/reset.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TriadTempco {
    /// `k_s` per axis, fraction per °C (−0.003 is −0.3 %/°C).
    pub scale_per_c: Vector3<f64>,
    /// `k_b` per axis, counts per °C.
    pub bias_counts_per_c: Vector3<f64>,
}

impl TriadTempco {
    /// The triad's parameters at `temperature_c`.
    pub fn apply(&self, params: &TriadParams, temperature_c: f64) -> TriadParams {
        let dt = temperature_c - TRUTH_REFERENCE_TEMPERATURE_C;
        let mut p = *params;
        p.scalar.scale = params
            .scalar
            .scale
            .component_mul(&self.scale_per_c.map(|k| 1.0 + k * dt));
        p.scalar.bias = params.scalar.bias + self.bias_counts_per_c * dt;
        p
    }
}

/// How the module's temperature evolves, as a function of device time `t` (seconds since power-on).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum TemperatureScript {
    /// Self-heating after power-on: `T = ambient + rise·(1 − e^(−t/τ))`.
    WarmUp {
        /// Temperature at power-on, °C.
        ambient_c: f64,
        /// Rise at equilibrium, °C.
        rise_c: f64,
        /// Time constant τ, seconds.
        time_constant_s: f64,
    },
    /// Sun on the dashboard from `start_s` on: `ambient` until then, then
    /// `ambient + rise·(1 − e^(−(t − start)/τ))`.
    Sun {
        /// Temperature before the sun, °C.
        ambient_c: f64,
        /// Rise at equilibrium, °C.
        rise_c: f64,
        /// When the sun comes out, seconds.
        start_s: f64,
        /// Time constant τ, seconds.
        time_constant_s: f64,
    },
    /// A heater or climate chamber: linear from `start_c` at `rate_c_per_s` until `end_c`, then held.
    Heater {
        /// Temperature at power-on, °C.
        start_c: f64,
        /// Temperature held at the end, °C.
        end_c: f64,
        /// Rate, °C per second (its sign is taken from `end_c − start_c`).
        rate_c_per_s: f64,
    },
}

impl TemperatureScript {
    /// The temperature at device time `t_s`, °C.
    pub fn temperature_at(&self, t_s: f64) -> f64 {
        let t = t_s.max(0.0);
        let rise = |rise_c: f64, tau_s: f64, t: f64| {
            if tau_s > 0.0 {
                rise_c * (1.0 - (-t / tau_s).exp())
            } else {
                rise_c
            }
        };
        match *self {
            Self::WarmUp {
                ambient_c,
                rise_c,
                time_constant_s,
            } => ambient_c + rise(rise_c, time_constant_s, t),
            Self::Sun {
                ambient_c,
                rise_c,
                start_s,
                time_constant_s,
            } => {
                if t < start_s {
                    ambient_c
                } else {
                    ambient_c + rise(rise_c, time_constant_s, t - start_s)
                }
            }
            Self::Heater {
                start_c,
                end_c,
                rate_c_per_s,
            } => {
                let span = end_c - start_c;
                let done = rate_c_per_s.abs() * t;
                if done >= span.abs() {
                    end_c
                } else {
                    start_c + done * span.signum()
                }
            }
        }
    }

    /// Whether every number is finite and every time constant and rate is non-negative.
    pub fn is_valid(&self) -> bool {
        match *self {
            Self::WarmUp {
                ambient_c,
                rise_c,
                time_constant_s,
            } => ambient_c.is_finite() && rise_c.is_finite() && time_constant_s >= 0.0,
            Self::Sun {
                ambient_c,
                rise_c,
                start_s,
                time_constant_s,
            } => {
                ambient_c.is_finite()
                    && rise_c.is_finite()
                    && start_s.is_finite()
                    && time_constant_s >= 0.0
            }
            Self::Heater {
                start_c,
                end_c,
                rate_c_per_s,
            } => start_c.is_finite() && end_c.is_finite() && rate_c_per_s.is_finite(),
        }
    }
}

/// Where the module is: the reference magnitudes and directions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Environment {
    /// Local gravity, m/s².
    pub gravity_mps2: f64,
    /// Local field intensity, µT.
    pub field_ut: f64,
    /// Dip, degrees (positive down).
    pub dip_deg: f64,
    /// Declination, degrees (positive east).
    pub declination_deg: f64,
}

impl Default for Environment {
    fn default() -> Self {
        Self {
            gravity_mps2: STANDARD_GRAVITY_MPS2,
            field_ut: 50.0,
            dip_deg: 60.0,
            declination_deg: 0.0,
        }
    }
}

/// A simulated module: every error of the paper's model and the environment around it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthModule {
    /// Accelerometer triad, counts per m/s².
    pub accel: TriadParams,
    /// Magnetometer triad (differential reading), counts per µT; its bias is the electrical bias that survives
    /// set/reset (cross-axis coupling lumped in, as the notes say).
    pub mag: TriadParams,
    /// Body-fixed field of permanently magnetised parts, µT.
    pub hard_iron_ut: Vector3<f64>,
    /// Soft-iron distortion of the field, `h = soft_iron · m + hard_iron`.
    pub soft_iron: Matrix3<f64>,
    /// Bridge offset at 25 °C, counts.
    pub bridge_offset_counts: Vector3<f64>,
    /// Bridge-offset temperature coefficient, counts per °C.
    pub bridge_offset_tempco_counts_per_c: Vector3<f64>,
    /// Accelerometer scale and bias temperature coefficients (zero: no drift).
    #[serde(default)]
    pub accel_tempco: TriadTempco,
    /// Magnetometer sensitivity and (post-set/reset) bias temperature coefficients.
    #[serde(default)]
    pub mag_tempco: TriadTempco,
    /// Accelerometer noise per sample, counts (1σ).
    pub accel_noise_counts: f64,
    /// Noise of each set or reset reading, counts (1σ).
    pub mag_noise_counts: f64,
    /// Where the module is.
    pub environment: Environment,
}

impl TruthModule {
    /// A module with no errors at all at the nominal scales (noise still present).
    pub fn ideal() -> Self {
        Self {
            accel: TriadParams::ideal(NOMINAL_ACCEL_COUNTS_PER_MPS2),
            mag: TriadParams::ideal(NOMINAL_MAG_COUNTS_PER_UT),
            hard_iron_ut: Vector3::zeros(),
            soft_iron: Matrix3::identity(),
            bridge_offset_counts: Vector3::zeros(),
            bridge_offset_tempco_counts_per_c: Vector3::zeros(),
            accel_tempco: TriadTempco::default(),
            mag_tempco: TriadTempco::default(),
            accel_noise_counts: 40.0,
            mag_noise_counts: 1.5,
            environment: Environment::default(),
        }
    }

    /// A module with random errors of realistic size drawn from `seed`: scale ±5 %, axes off by up to 1°,
    /// accelerometer bias up to 50 mg, hard iron up to 30 µT, soft iron up to 3 %, magnetometer misaligned to
    /// the accelerometer by up to 1.5°, bridge offset up to 100 µT with 2 counts/°C of drift; and, datasheet-like,
    /// AMR sensitivity tempco −0.30 ± 0.03 %/°C per axis, magnetometer bias drift after set/reset up to
    /// 0.005 µT/°C, accelerometer scale tempco up to ±0.02 %/°C and bias tempco up to ±0.5 mg/°C per axis.
    /// The accelerometer defines the package axes (its misalignment is zero), as the notes' conventions assume.
    ///
    /// The temperature coefficients come from a second generator seeded from `seed`, so every other parameter
    /// of a seed is what it was before they existed.
    pub fn random(seed: u64) -> Self {
        let mut module = Self::random_at_reference(seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7e3c_0de5_7e3c_0de5);
        let mut uniform_vec = |lo: f64, hi: f64| Vector3::from_fn(|_, _| rng.random_range(lo..=hi));
        let mg_counts = 1e-3 * STANDARD_GRAVITY_MPS2 * NOMINAL_ACCEL_COUNTS_PER_MPS2;
        module.mag_tempco = TriadTempco {
            scale_per_c: uniform_vec(-0.0033, -0.0027),
            bias_counts_per_c: uniform_vec(-0.005, 0.005) * NOMINAL_MAG_COUNTS_PER_UT,
        };
        module.accel_tempco = TriadTempco {
            scale_per_c: uniform_vec(-0.0002, 0.0002),
            bias_counts_per_c: uniform_vec(-0.5, 0.5) * mg_counts,
        };
        module
    }

    /// The module with no temperature coefficients at all (the bridge offset still drifts).
    pub fn without_tempco(mut self) -> Self {
        self.accel_tempco = TriadTempco::default();
        self.mag_tempco = TriadTempco::default();
        self
    }

    /// The module as it is at `temperature_c`: scales and biases moved by the temperature coefficients (the
    /// coefficients kept), so that `at_temperature(t)` read at the reference temperature gives what this module
    /// reads at `t`.
    pub fn at_temperature(&self, temperature_c: f64) -> Self {
        let mut m = self.clone();
        m.accel = self.accel_tempco.apply(&self.accel, temperature_c);
        m.mag = self.mag_tempco.apply(&self.mag, temperature_c);
        m.accel_tempco = TriadTempco::default();
        m.mag_tempco = TriadTempco::default();
        m
    }

    fn random_at_reference(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut uniform_vec = |r: f64| Vector3::from_fn(|_, _| rng.random_range(-r..=r));
        let accel = TriadParams {
            scalar: ScalarParams {
                scale: uniform_vec(0.05).map(|e| NOMINAL_ACCEL_COUNTS_PER_MPS2 * (1.0 + e)),
                nonorthogonality_cos: uniform_vec(1.0_f64.to_radians().sin()),
                bias: uniform_vec(0.05 * STANDARD_GRAVITY_MPS2 * NOMINAL_ACCEL_COUNTS_PER_MPS2),
            },
            misalignment_rad: Vector3::zeros(),
        };
        let mag = TriadParams {
            scalar: ScalarParams {
                scale: uniform_vec(0.05).map(|e| NOMINAL_MAG_COUNTS_PER_UT * (1.0 + e)),
                nonorthogonality_cos: uniform_vec(1.0_f64.to_radians().sin()),
                bias: uniform_vec(2.0 * NOMINAL_MAG_COUNTS_PER_UT),
            },
            misalignment_rad: uniform_vec(1.5_f64.to_radians()),
        };
        let hard_iron_ut = uniform_vec(30.0);
        let s = uniform_vec(0.03);
        let o = uniform_vec(0.015);
        let soft_iron = Matrix3::new(
            1.0 + s.x,
            o.x,
            o.y,
            o.x,
            1.0 + s.y,
            o.z,
            o.y,
            o.z,
            1.0 + s.z,
        );
        let bridge_offset_counts = uniform_vec(100.0 * NOMINAL_MAG_COUNTS_PER_UT);
        let bridge_offset_tempco_counts_per_c = uniform_vec(2.0);
        Self {
            accel,
            mag,
            hard_iron_ut,
            soft_iron,
            bridge_offset_counts,
            bridge_offset_tempco_counts_per_c,
            ..Self::ideal()
        }
    }

    /// The bridge offset at a temperature, counts.
    pub fn bridge_offset_at(&self, temperature_c: f64) -> Vector3<f64> {
        self.bridge_offset_counts
            + self.bridge_offset_tempco_counts_per_c
                * (temperature_c - TRUTH_REFERENCE_TEMPERATURE_C)
    }

    /// The noise-free differential field reading, counts, for the Earth's field `field_body_ut` plus an external
    /// disturbance `disturbance_ut` (both in body axes).
    pub fn mag_reading(
        &self,
        field_body_ut: &Vector3<f64>,
        disturbance_ut: &Vector3<f64>,
    ) -> Vector3<f64> {
        let h = self.soft_iron * (field_body_ut + disturbance_ut) + self.hard_iron_ut;
        self.mag.reading(&h)
    }

    /// The magnetometer as the calibration sees it: the effective scalar parameters and the rotation from the
    /// body (accelerometer) frame into the magnetometer's orthogonal frame, with hard and soft iron folded in.
    ///
    /// `S·T·M·(A·m + h) + b = L·R·m + b'` where `L·R` is the LQ decomposition of `S·T·M·A` (L lower triangular,
    /// R a rotation) and `b' = S·T·M·h + b`. Scalar calibration can at best recover `L` and `b'`; alignment `R`.
    pub fn effective_mag(&self) -> Option<(ScalarParams, Matrix3<f64>)> {
        let n = self.mag.scalar.sensitivity() * self.mag.m_matrix();
        let k = n * self.soft_iron;
        // LQ of k is the transpose of QR of kᵀ.
        let qr = k.transpose().qr();
        let (q, r) = (qr.q(), qr.r());
        // Make L's diagonal positive.
        let signs = Matrix3::from_diagonal(&r.diagonal().map(|d| if d < 0.0 { -1.0 } else { 1.0 }));
        let l = (signs * r).transpose();
        let rot = (q * signs).transpose();
        let rot = nearest_rotation(&rot)?;
        let scale = Vector3::new(l.row(0).norm(), l.row(1).norm(), l.row(2).norm());
        let t0 = l.row(1) / scale.y;
        let t1 = l.row(2) / scale.z;
        let scalar = ScalarParams {
            scale,
            nonorthogonality_cos: Vector3::new(t0[0], t1[0], t1[1]),
            bias: n * self.hard_iron_ut + self.mag.scalar.bias,
        };
        Some((scalar, rot))
    }

    /// The accelerometer as the calibration sees it (its own scalar parameters; it defines the body frame).
    pub fn effective_accel(&self) -> ScalarParams {
        self.accel.scalar
    }
}

/// One raw sample as the module reports it: integer counts (held as `f64`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawSample {
    /// Time, seconds.
    pub t_s: f64,
    /// Accelerometer, counts.
    pub accel: Vector3<f64>,
    /// Magnetometer set/reset pair, counts.
    pub mag: SetResetPair,
    /// Temperature, °C.
    pub temperature_c: f64,
}

/// What really happened at one sample: the raw sample and the truth behind it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthSample {
    /// The sample the module reports.
    pub raw: RawSample,
    /// Body-from-NED rotation.
    pub body_from_ned: Matrix3<f64>,
    /// True magnetic heading, degrees.
    pub heading_deg: f64,
    /// True roll, degrees.
    pub roll_deg: f64,
    /// True pitch, degrees.
    pub pitch_deg: f64,
    /// Inside a static interval.
    pub still: bool,
    /// A magnet is near (the field is disturbed).
    pub disturbed: bool,
    /// The vehicle (or the hand) moves: speed above 0.1 m/s or acceleration above 0.2 m/s²; for the station
    /// scripts, the complement of `still`.
    pub moving: bool,
    /// Velocity of the module (a travelling vehicle's reference point), NED m/s.
    pub velocity_ned_mps: Vector3<f64>,
}

/// One static orientation of a motion script.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Station {
    /// ZYX Euler angles (yaw, pitch, roll), degrees, of the body in magnetic NED.
    pub yaw_pitch_roll_deg: [f64; 3],
    /// How long the module stays still there, seconds.
    pub still_s: f64,
    /// Extra field near the module while it is there (a magnet, a phone), µT in body axes.
    pub disturbance_ut: [f64; 3],
}

impl Station {
    /// A station held still for `still_s` without disturbance.
    pub fn new(yaw_deg: f64, pitch_deg: f64, roll_deg: f64, still_s: f64) -> Self {
        Self {
            yaw_pitch_roll_deg: [yaw_deg, pitch_deg, roll_deg],
            still_s,
            disturbance_ut: [0.0; 3],
        }
    }

    fn rotation(&self) -> UnitQuaternion<f64> {
        let [y, p, r] = self.yaw_pitch_roll_deg;
        UnitQuaternion::from_euler_angles(r.to_radians(), p.to_radians(), y.to_radians())
    }
}

/// Motion scripts: where the module goes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MotionScript {
    /// A person turning the module by hand to random orientations (uniform over all attitudes).
    HandHeld {
        /// Number of static poses.
        poses: usize,
    },
    /// The paper's cube: 6 faces down × 4 headings = 24 positions.
    Cube24,
    /// A car turning circles on flat ground, stopping now and then: yaw only, with small road tilts.
    CarCircles {
        /// Number of stops.
        stops: usize,
    },
    /// A turntable: each heading at each roll (the paper's Figs. 4 and 5).
    Turntable {
        /// Headings, degrees.
        headings_deg: Vec<f64>,
        /// Roll angles, degrees.
        rolls_deg: Vec<f64>,
    },
    /// Explicit stations.
    Stations {
        /// The stations in order.
        stations: Vec<Station>,
    },
}

impl MotionScript {
    /// The paper's turntable experiment: 8 headings level, then rolled 10°, 20°, 30°.
    pub fn paper_turntable() -> Self {
        Self::Turntable {
            headings_deg: (0..8).map(|i| f64::from(i) * 45.0).collect(),
            rolls_deg: vec![0.0, 10.0, 20.0, 30.0],
        }
    }

    /// The stations of the script, drawn from `rng` where the script is random.
    pub fn stations(&self, rng: &mut ChaCha8Rng) -> Vec<Station> {
        match self {
            Self::HandHeld { poses } => (0..*poses)
                .map(|_| {
                    let q = random_rotation(rng);
                    let (r, p, y) = q.euler_angles();
                    Station::new(
                        y.to_degrees(),
                        p.to_degrees(),
                        r.to_degrees(),
                        rng.random_range(2.0..4.0),
                    )
                })
                .collect(),
            Self::Cube24 => {
                // Face down given by (pitch, roll); then four headings about the vertical.
                let faces = [
                    (0.0, 0.0),
                    (0.0, 180.0),
                    (0.0, 90.0),
                    (0.0, -90.0),
                    (90.0, 0.0),
                    (-90.0, 0.0),
                ];
                let mut out = Vec::new();
                for &(p, r) in &faces {
                    for k in 0..4 {
                        out.push(Station::new(f64::from(k) * 90.0 + 10.0, p, r, 3.0));
                    }
                }
                out
            }
            Self::CarCircles { stops } => (0..*stops)
                .map(|i| {
                    let yaw = (f64::from(i as u32) * 137.5) % 360.0;
                    Station::new(
                        yaw,
                        rng.random_range(-0.5..0.5),
                        rng.random_range(-0.5..0.5),
                        3.0,
                    )
                })
                .collect(),
            Self::Turntable {
                headings_deg,
                rolls_deg,
            } => rolls_deg
                .iter()
                .flat_map(|&r| {
                    headings_deg
                        .iter()
                        .map(move |&h| Station::new(h, 0.0, r, 3.0))
                })
                .collect(),
            Self::Stations { stations } => stations.clone(),
        }
    }
}

/// A uniformly distributed random rotation.
pub fn random_rotation(rng: &mut ChaCha8Rng) -> UnitQuaternion<f64> {
    let v: [f64; 4] = std::array::from_fn(|_| StandardNormal.sample(rng));
    let q = nalgebra::Quaternion::new(v[0], v[1], v[2], v[3]);
    UnitQuaternion::try_new(q, 1e-9).unwrap_or_else(UnitQuaternion::identity)
}

/// How samples are generated from a script.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MotionSettings {
    /// Sample rate, Hz.
    pub rate_hz: f64,
    /// Duration of each move between stations, seconds.
    pub move_s: f64,
    /// Peak linear acceleration during moves, m/s².
    pub move_accel_mps2: f64,
    /// Temperature at the start, °C.
    pub temperature_c: f64,
    /// Temperature ramp, °C per second.
    pub temperature_ramp_c_per_s: f64,
    /// A temperature script; replaces `temperature_c` and the ramp when given.
    #[serde(default)]
    pub temperature_script: Option<TemperatureScript>,
    /// Device time at the stream's `t = 0`, seconds: where a chained stream starts on the temperature script.
    #[serde(default)]
    pub time_offset_s: f64,
}

impl MotionSettings {
    /// The temperature at stream time `t_s`, °C.
    pub fn temperature_at(&self, t_s: f64) -> f64 {
        let t = self.time_offset_s + t_s;
        match &self.temperature_script {
            Some(script) => script.temperature_at(t),
            None => self.temperature_c + self.temperature_ramp_c_per_s * t,
        }
    }
}

impl Default for MotionSettings {
    fn default() -> Self {
        Self {
            rate_hz: 100.0,
            move_s: 1.5,
            move_accel_mps2: 1.5,
            temperature_c: 25.0,
            temperature_ramp_c_per_s: 0.0,
            temperature_script: None,
            time_offset_s: 0.0,
        }
    }
}

/// A stream of samples of a module following stations; bounded memory (the station list only).
#[derive(Debug, Clone)]
pub struct SampleStream {
    module: TruthModule,
    stations: Vec<Station>,
    settings: MotionSettings,
    rng: ChaCha8Rng,
    index: u64,
    /// Current segment: station `k` still, or the move from `k` to `k + 1`.
    segment: usize,
    segment_start_s: f64,
    moving: bool,
    move_accel_dir: Vector3<f64>,
}

impl SampleStream {
    /// A stream for `module` following `script`; `seed` draws the script's random stations and the noise.
    pub fn new(
        module: TruthModule,
        script: &MotionScript,
        settings: MotionSettings,
        seed: u64,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let stations = script.stations(&mut rng);
        Self::from_stations(module, stations, settings, rng)
    }

    /// A stream over explicit stations; `seed` draws the noise and the motion between stations.
    pub fn from_stations_seeded(
        module: TruthModule,
        stations: Vec<Station>,
        settings: MotionSettings,
        seed: u64,
    ) -> Self {
        Self::from_stations(module, stations, settings, ChaCha8Rng::seed_from_u64(seed))
    }

    fn from_stations(
        module: TruthModule,
        stations: Vec<Station>,
        settings: MotionSettings,
        rng: ChaCha8Rng,
    ) -> Self {
        Self {
            module,
            stations,
            settings,
            rng,
            index: 0,
            segment: 0,
            segment_start_s: 0.0,
            moving: false,
            move_accel_dir: Vector3::x(),
        }
    }

    /// The stations this stream visits.
    pub fn stations(&self) -> &[Station] {
        &self.stations
    }

    /// The module being simulated.
    pub fn module(&self) -> &TruthModule {
        &self.module
    }

    /// Total duration, seconds.
    pub fn duration_s(&self) -> f64 {
        let still: f64 = self.stations.iter().map(|s| s.still_s).sum();
        still + self.settings.move_s * self.stations.len().saturating_sub(1) as f64
    }

    /// The next sample, or `None` after the last station.
    pub fn next_sample(&mut self) -> Option<TruthSample> {
        let t = self.index as f64 / self.settings.rate_hz;
        // Advance segments whose time is over.
        loop {
            let station = self.stations.get(self.segment)?;
            let length = if self.moving {
                self.settings.move_s
            } else {
                station.still_s
            };
            if t < self.segment_start_s + length {
                break;
            }
            self.segment_start_s += length;
            if self.moving {
                self.moving = false;
                self.segment += 1;
            } else if self.segment + 1 < self.stations.len() {
                self.moving = true;
                let d: [f64; 3] = std::array::from_fn(|_| StandardNormal.sample(&mut self.rng));
                self.move_accel_dir = Vector3::from(d)
                    .try_normalize(1e-9)
                    .unwrap_or_else(Vector3::x);
            } else {
                return None;
            }
        }
        self.index += 1;
        let station = self.stations[self.segment];
        let tau = (t - self.segment_start_s) / self.settings.move_s;
        let (q, lin_accel_ned, disturbance, velocity_ned_mps) = if self.moving {
            let next = self.stations[self.segment + 1];
            let s = tau * tau * (3.0 - 2.0 * tau);
            let q = station.rotation().slerp(&next.rotation(), s);
            // Zero velocity at both ends: a full sine period of acceleration.
            let a = self.move_accel_dir
                * self.settings.move_accel_mps2
                * (2.0 * std::f64::consts::PI * tau).sin();
            // Its integral over the move: zero at both ends.
            let v = self.move_accel_dir
                * self.settings.move_accel_mps2
                * self.settings.move_s
                * (1.0 - (2.0 * std::f64::consts::PI * tau).cos())
                / (2.0 * std::f64::consts::PI);
            (q, a, Vector3::zeros(), v)
        } else {
            (
                station.rotation(),
                Vector3::zeros(),
                Vector3::from(station.disturbance_ut),
                Vector3::zeros(),
            )
        };
        let body_from_ned = q.to_rotation_matrix().matrix().transpose();
        let env = self.module.environment;
        let gravity_ned = Vector3::new(0.0, 0.0, env.gravity_mps2);
        let specific_force = body_from_ned * (lin_accel_ned - gravity_ned);
        let field_body = body_from_ned * field_ned(env.field_ut, env.dip_deg);
        let raw = sense(
            &self.module,
            &self.settings,
            &mut self.rng,
            t,
            &specific_force,
            &field_body,
            &disturbance,
        );
        let (heading_deg, pitch_deg, roll_deg) = euler_deg(&body_from_ned);
        Some(TruthSample {
            raw,
            body_from_ned,
            heading_deg,
            roll_deg,
            pitch_deg,
            still: !self.moving,
            disturbed: disturbance.norm() > 0.0,
            moving: self.moving,
            velocity_ned_mps,
        })
    }
}

/// The module's reading of a specific force and an Earth field (both in body axes) plus a disturbance at
/// stream time `t`: the temperature of `settings` applied, noise drawn from `rng` (accelerometer x, y, z, then
/// set x, y, z, then reset x, y, z), rounded to counts. Every motion (stations, drives, seaways) reads through
/// this one sensor model.
pub(crate) fn sense(
    module: &TruthModule,
    settings: &MotionSettings,
    rng: &mut ChaCha8Rng,
    t: f64,
    specific_force: &Vector3<f64>,
    field_body: &Vector3<f64>,
    disturbance: &Vector3<f64>,
) -> RawSample {
    let temperature_c = settings.temperature_at(t);
    let at = module.at_temperature(temperature_c);
    let accel_noise = Normal::new(0.0, module.accel_noise_counts.max(0.0)).ok();
    let mag_noise = Normal::new(0.0, module.mag_noise_counts.max(0.0)).ok();
    let mut noisy = |v: Vector3<f64>, n: Option<Normal<f64>>| {
        v.map(|x| (x + n.map_or(0.0, |n| n.sample(rng))).round())
    };
    let accel = noisy(at.accel.reading(specific_force), accel_noise);
    let field_counts = at.mag_reading(field_body, disturbance);
    let offset = module.bridge_offset_at(temperature_c);
    let pair = SetResetPair {
        set: noisy(offset + field_counts, mag_noise),
        reset: noisy(offset - field_counts, mag_noise),
    };
    RawSample {
        t_s: t,
        accel,
        mag: pair,
        temperature_c,
    }
}

impl Iterator for SampleStream {
    type Item = TruthSample;
    fn next(&mut self) -> Option<TruthSample> {
        self.next_sample()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_round_trip() {
        for &(y, p, r) in &[(10.0, 20.0, 30.0), (350.0, -45.0, 170.0), (0.0, 0.0, -90.0)] {
            let (y2, p2, r2) = euler_deg(&body_from_ned(y, p, r));
            assert!((y2 - y).abs() < 1e-9 && (p2 - p).abs() < 1e-9 && (r2 - r).abs() < 1e-9);
        }
    }

    #[test]
    fn level_still_accelerometer_reads_minus_g_on_z() {
        let c = body_from_ned(123.0, 0.0, 0.0);
        let f = c * (Vector3::zeros() - Vector3::new(0.0, 0.0, STANDARD_GRAVITY_MPS2));
        assert!((f - Vector3::new(0.0, 0.0, -STANDARD_GRAVITY_MPS2)).norm() < 1e-12);
    }

    #[test]
    fn effective_mag_reproduces_the_readings() {
        let m = TruthModule::random(7);
        let (scalar, rot) = m
            .effective_mag()
            .unwrap_or_else(|| (ScalarParams::ideal(1.0), Matrix3::identity()));
        assert!(scalar.is_valid());
        for &(y, p, r) in &[(0.0, 0.0, 0.0), (100.0, 30.0, -60.0), (250.0, -70.0, 120.0)] {
            let field = body_from_ned(y, p, r) * field_ned(50.0, 60.0);
            let want = m.mag_reading(&field, &Vector3::zeros());
            let got = scalar.sensitivity() * rot * field + scalar.bias;
            assert!((want - got).norm() < 1e-9, "{want} vs {got}");
        }
    }

    #[test]
    fn stream_is_deterministic_and_marks_stillness() {
        let script = MotionScript::HandHeld { poses: 3 };
        let a: Vec<_> = SampleStream::new(
            TruthModule::random(1),
            &script,
            MotionSettings::default(),
            5,
        )
        .collect();
        let b: Vec<_> = SampleStream::new(
            TruthModule::random(1),
            &script,
            MotionSettings::default(),
            5,
        )
        .collect();
        assert_eq!(a, b);
        assert!(a.iter().any(|s| s.still) && a.iter().any(|s| !s.still));
        let stream = SampleStream::new(
            TruthModule::random(1),
            &script,
            MotionSettings::default(),
            5,
        );
        let expected = (stream.duration_s() * 100.0).round() as usize;
        assert!(a.len().abs_diff(expected) <= 1, "{} vs {expected}", a.len());
    }

    #[test]
    fn random_tempcos_are_datasheet_like() {
        for seed in 0..50 {
            let m = TruthModule::random(seed);
            let mg_counts = 1e-3 * STANDARD_GRAVITY_MPS2 * NOMINAL_ACCEL_COUNTS_PER_MPS2;
            assert!(m
                .mag_tempco
                .scale_per_c
                .iter()
                .all(|k| (-0.0033..=-0.0027).contains(k)));
            assert!(m
                .accel_tempco
                .bias_counts_per_c
                .iter()
                .all(|k| k.abs() <= 0.5 * mg_counts));
            // The other parameters are those of the generator without temperature coefficients.
            assert_eq!(
                m.clone().without_tempco(),
                TruthModule::random_at_reference(seed)
            );
        }
    }

    #[test]
    fn a_warm_module_reads_a_smaller_field_and_a_moved_accelerometer_bias() {
        let mut m = TruthModule::random(3);
        m.accel_noise_counts = 0.0;
        m.mag_noise_counts = 0.0;
        let script = MotionScript::Stations {
            stations: vec![Station::new(30.0, 10.0, -20.0, 1.0)],
        };
        let reading_at = |t_c: f64| {
            let settings = MotionSettings {
                temperature_c: t_c,
                ..MotionSettings::default()
            };
            let s = SampleStream::new(m.clone(), &script, settings, 1)
                .next()
                .unwrap_or_else(|| panic!("no sample"));
            (s.raw.accel, s.raw.mag.field_reading())
        };
        let (a25, m25) = reading_at(25.0);
        let (a65, m65) = reading_at(65.0);
        let (mag, _) = m.effective_mag().unwrap_or_else(|| panic!("singular"));
        for k in 0..3 {
            // Field part of the reading scales by (1 + k_s·40 °C); the bias (hard iron included) likewise,
            // apart from the electrical bias: compare the de-biased readings.
            let want = (m25[k] - m.mag.scalar.bias[k]) * (1.0 + 40.0 * m.mag_tempco.scale_per_c[k])
                + m.mag.scalar.bias[k]
                + 40.0 * m.mag_tempco.bias_counts_per_c[k];
            assert!(
                (m65[k] - want).abs() <= 1.5,
                "axis {k}: {} vs {want}",
                m65[k]
            );
            let want = (a25[k] - m.accel.scalar.bias[k])
                * (1.0 + 40.0 * m.accel_tempco.scale_per_c[k])
                + m.accel.scalar.bias[k]
                + 40.0 * m.accel_tempco.bias_counts_per_c[k];
            assert!(
                (a65[k] - want).abs() <= 1.5,
                "axis {k}: {} vs {want}",
                a65[k]
            );
        }
        assert!(mag.is_valid());
    }

    #[test]
    fn temperature_scripts() {
        let warm = TemperatureScript::WarmUp {
            ambient_c: 20.0,
            rise_c: 10.0,
            time_constant_s: 100.0,
        };
        assert_eq!(warm.temperature_at(0.0), 20.0);
        assert!(
            (warm.temperature_at(100.0) - (20.0 + 10.0 * (1.0 - (-1.0f64).exp()))).abs() < 1e-12
        );
        let sun = TemperatureScript::Sun {
            ambient_c: 20.0,
            rise_c: 40.0,
            start_s: 60.0,
            time_constant_s: 0.0,
        };
        assert_eq!(sun.temperature_at(59.0), 20.0);
        assert_eq!(sun.temperature_at(61.0), 60.0);
        let heater = TemperatureScript::Heater {
            start_c: -20.0,
            end_c: 0.0,
            rate_c_per_s: 0.5,
        };
        assert_eq!(heater.temperature_at(10.0), -15.0);
        assert_eq!(heater.temperature_at(100.0), 0.0);
        // A chained stream continues the script from its device time.
        let settings = MotionSettings {
            temperature_script: Some(heater),
            time_offset_s: 20.0,
            ..MotionSettings::default()
        };
        assert_eq!(settings.temperature_at(2.0), -9.0);
        assert!(warm.is_valid() && sun.is_valid() && heater.is_valid());
    }

    #[test]
    fn cube_has_24_stations() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        assert_eq!(MotionScript::Cube24.stations(&mut rng).len(), 24);
        assert_eq!(MotionScript::paper_turntable().stations(&mut rng).len(), 32);
    }
}
