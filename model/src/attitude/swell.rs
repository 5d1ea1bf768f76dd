//! A hull in a seaway told from the accelerometer and the magnetometer alone (no GNSS).
//!
//! The road model without GNSS carries its tilt through what looks accelerated: right for a vehicle whose
//! accelerometer turns because it accelerates, wrong for a hull whose accelerometer turns because the hull
//! rolls. The two differ in what the field does. A real rotation turns the field in body axes with the
//! accelerometer and keeps the angle between them (the apparent dip): an acceleration turns the
//! accelerometer alone, and changes that angle by its component in the plane of the field. So a seaway is:
//! the accelerometer's direction swinging about its mean by degrees for many seconds, the field's direction
//! moving as fast as the accelerometer's (not much faster: a turn; not much slower: an acceleration), and
//! the apparent dip steady against the swing. Statistics on 0.1 s blocks, running means over
//! [`VAR_TIME_S`].

use nalgebra::Vector3;

/// Length of a block, seconds.
const BLOCK_S: f64 = 0.1;
/// Time constant of the mean direction and mean dip that the swing is measured from, seconds.
const MEAN_TIME_S: f64 = 10.0;
/// Time constant of the mean squares (the swing, the dip's variation, the rates), seconds.
pub(super) const VAR_TIME_S: f64 = 20.0;
/// The swing's correlation needs this much of the statistics, seconds: the warm-up and a full
/// [`VAR_TIME_S`] of mean squares. Over less, one braking with the body's pitch correlates: an estimator
/// started while a car drove said seaway after 5-16 s (truth-model roads started at 15-60 s, up to 0.85).
const DETECT_AGE_S: f64 = 22.0;
/// The means' warm-up before the swing about them is counted, seconds.
const WARM_S: f64 = 2.0;
/// The down's swing along the field that a seaway has at least (RMS), radians.
const SWING_MIN_RAD: f64 = 2.0 * std::f64::consts::PI / 180.0;
/// Above this correlation of the field's elevation with the down's swing, the swing is the hull's rotation.
/// Measured on the truth model (seeds 1-6, 20 s running means, from 30 s on): 0.72-1.0 in its seaways but
/// one (0.33-0.89), at most 0.65 on its roads, at most 0.21 in its yards; but 0.74 at 22 s on a road whose
/// estimator started while it moved (seed 21-25 set, started at 15 s): 0.8 (the rates below tell most
/// hulls within 10 s anyway).
const CORRELATION_ON: f64 = 0.8;
/// Time constant of the field's elevation rate's mean square, seconds.
const TILT_RATE_TIME_S: f64 = 5.0;
/// Above this RMS rate of the field's elevation from the plane normal to the mean down the body really
/// rotates about a horizontal axis, as a hull rolls and pitches in waves, radians per second. A land
/// vehicle's floor turns slowly (a road's slope changing by a few degrees over tens of metres, the
/// suspension): measured on the truth model (seeds 1-6, 5 s running means) at most 1.8°/s on its roads, 2.8°/s
/// in its yards (in the first seconds, between stops), 2.1-15°/s in its seaways (median 4.2-6.9°/s).
const TILT_RATE_ON: f64 = 3.0 * std::f64::consts::PI / 180.0;
/// The rate tests need this much of the statistics, seconds: the warm-up and 8 s of rates, one to two wave
/// periods. With a second of rates (3 s) one turn of an estimator started while moving said seaway (truth-model
/// roads, yards and cycles started at 15-60 s: at 3.0-4.2 s); with 4 s (6 s) a car restarted mid-drive in
/// compassd-core's session test still did (3.5°/s at 6 s); none from 10 s.
const TILT_RATE_AGE_S: f64 = 10.0;
/// Above this correlation of the field's rate across its vertical plane with the down's (see
/// [`Swell::cross_rate_correlation`]), with the down turning across it faster than [`CROSS_RATE_ON`], the hull
/// rolls about magnetic north (a heading along the field's meridian, where the field's elevation stays put and
/// the tests above see only the pitch). Measured on the truth model without GNSS (from 3 s on, the running
/// means so far): its roads at most 0.86 (seeds 1-6, 21-25), its seaways 0.96-1.0 on seeds heading along
/// the meridian (seed 22 for the first 60 s) and 0.6-1.0 elsewhere; its yards and cycles up to 1.0 in their
/// first seconds (the moves from their first stop: a stop keeps a seaway off for 30 s).
const CROSS_CORRELATION_ON: f64 = 0.95;
/// The down's RMS rate across the field's vertical plane that the cross test needs, radians per second: on
/// the truth model's roads at most 3.3°/s where the correlation was highest, 4.3-6.4°/s on seaway seed 22.
const CROSS_RATE_ON: f64 = 3.0 * std::f64::consts::PI / 180.0;
/// Span of the directions' rates, seconds (shorter: the vibration's noise looks like a rate).
const RATE_SPAN_S: f64 = 0.5;
/// The field's elevation turns back by this much from its last extreme to count as a reversal, radians
/// (above the vibration's noise on 0.1 s blocks; a wave's swing of the elevation is 3-10°).
const REVERSAL_RAD: f64 = 2.0 * std::f64::consts::PI / 180.0;
/// Before the rate tests may latch ([`TILT_RATE_AGE_S`]) the swing is taken as a seaway's only while it
/// turns back: a reversal within this time (half a wave period is 2-5 s), s.
const REVERSAL_WITHIN_S: f64 = 6.0;
/// The repeated swing's rate test needs this much of the statistics, seconds (the warm-up and a second of
/// rates).
const SWINGING_AGE_S: f64 = 3.0;
/// Time constant of the rigid swing's mean squares ([`Swell::rigid_swing`]), seconds.
const RIGID_TIME_S: f64 = 5.0;
/// The down's swing along the field that the rigid-swing test needs (RMS over [`RIGID_TIME_S`]), radians:
/// above the vibration's noise on 0.1 s blocks, below a wave's roll of 3° and more.
const RIGID_MIN_RAD: f64 = 1.0 * std::f64::consts::PI / 180.0;
/// At most this share (RMS) of the down's swing along the field is left once the field's elevation's is
/// taken off for a rigid swing: a rotation of the body moves both by the same angle, an acceleration the
/// down alone. Measured on the truth model without GNSS over 5 s (from 5 s after the estimator's start, the
/// swing above [`RIGID_MIN_RAD`]): its roads started moving at 15-60 s at least 0.30 (seeds 1-6, 21-30: a car
/// cruising over a crest, the road's slope turning it), its yards and cycles 0.83; a weak swell under the rate
/// tests 0.16-0.22 (seaway seed 23), a hull's orbit in the waves leaving 0.4-0.9 on others (the rate tests
/// tell most of those).
const RIGID_RESIDUAL: f64 = 0.2;
/// Once rigid, the swing stays so until what the elevation leaves exceeds this share (a wave's share wanders
/// about [`RIGID_RESIDUAL`]: each time the road model served again it brought back the tilt it had carried
/// meanwhile; below the 0.30 of the roads).
const RIGID_RESIDUAL_OFF: f64 = 0.28;
/// The rigid swing's cross pair needs at least this sine of the dip (the field's move across its plane is
/// sin(dip) of the roll's).
const RIGID_MIN_SIN_DIP: f64 = 0.3;
/// The rigid swing's statistics need this much of the warm-up and of [`RIGID_TIME_S`], seconds.
const RIGID_AGE_S: f64 = 5.0;

/// A block's accelerometer and field directions.
type BlockDirections = (Vector3<f64>, Vector3<f64>);

/// Per-block statistics of the accelerometer's and the field's directions.
#[derive(Debug, Clone, Default)]
pub(super) struct Swell {
    /// Sums over the current block: samples, specific force, field.
    n: u32,
    t0: f64,
    f_sum: Vector3<f64>,
    m_sum: Vector3<f64>,
    /// Since when the statistics run, seconds.
    since: Option<f64>,
    last_t: f64,
    /// Slow mean of the accelerometer's direction, and of the apparent dip (radians).
    f_mean: Option<Vector3<f64>>,
    dip_mean: f64,
    /// The last `RATE_SPAN_S` of blocks (see [`BlockDirections`]), oldest first.
    recent: std::collections::VecDeque<BlockDirections>,
    /// Running mean squares: the accelerometer's angle from its mean, the dip's deviation from its mean,
    /// the accelerometer's and the field's rates (rad², rad²/s²).
    pub(super) swing2: f64,
    pub(super) dip2: f64,
    pub(super) f_rate2: f64,
    pub(super) m_rate2: f64,
    /// Slow mean of the field's direction.
    m_mean: Option<Vector3<f64>>,
    /// Slow means of the field's elevation from the plane normal to the mean down, and of the down's
    /// angle towards magnetic north from the mean down (radians).
    em_mean: f64,
    ed_mean: f64,
    /// Slow means of the down's and the field's components towards magnetic east about the mean down.
    ee_mean: f64,
    me_mean: f64,
    /// Running mean squares of their deviations and of their product.
    pub(super) em2: f64,
    pub(super) ed2: f64,
    pub(super) emd: f64,
    /// Running mean square of the rate of the field's elevation from the plane normal to the mean down,
    /// rad²/s², over [`TILT_RATE_TIME_S`].
    pub(super) em_rate2: f64,
    /// Running mean squares of the rates across the field's vertical plane (towards magnetic east about the
    /// mean down): the down's, the field's, and their product (rad²/s²), over [`VAR_TIME_S`].
    pub(super) ee_rate2: f64,
    pub(super) me_rate2: f64,
    pub(super) eme_rate: f64,
    /// Running mean squares over [`RIGID_TIME_S`] of the down's swing along the field and of what the
    /// field's elevation leaves of it (their sum: 0 for a rotation), rad².
    pub(super) ed2_short: f64,
    pub(super) res2_short: f64,
    /// The same across the field's vertical plane: the down's swing towards magnetic east and what the
    /// field's move that way, over the dip's sine, leaves of it (a roll about magnetic north moves the down by
    /// φ and the field by sin(dip)·φ the same way), rad².
    pub(super) ee2_short: f64,
    pub(super) resx2_short: f64,
    /// Whether the swing is rigid ([`Swell::rigid_swing`]), with its hysteresis.
    rigid: bool,
    /// The reversals of the field's elevation and of the down across the field's vertical plane.
    em_back: Reversals,
    ee_back: Reversals,
}

impl Swell {
    /// One sample (specific force and field, body axes); the statistics move once per block.
    pub(super) fn push(&mut self, t: f64, f: &Vector3<f64>, m: &Vector3<f64>) {
        if self.n == 0 {
            self.t0 = t;
        }
        self.n += 1;
        self.f_sum += f;
        self.m_sum += m;
        let Some((fh, mh)) = self.close_block(t) else {
            return;
        };
        // The apparent dip: the field's angle below the plane normal to the accelerometer's down.
        let dip = (-fh).dot(&mh).clamp(-1.0, 1.0).asin();
        let dt = if self.since.is_some() {
            (t - self.last_t).clamp(0.0, 1.0)
        } else {
            0.0
        };
        self.last_t = t;
        let since = *self.since.get_or_insert(t);
        let mean = match self.f_mean {
            None => {
                self.dip_mean = dip;
                fh
            }
            Some(p) => {
                let frac = self.mean_frac(dt, t - since);
                self.dip_mean += (dip - self.dip_mean) * frac;
                (p + (fh - p) * frac).normalize()
            }
        };
        self.f_mean = Some(mean);
        let m_mean = match self.m_mean {
            None => mh,
            Some(p) => (p + (mh - p) * self.mean_frac(dt, t - since)).normalize(),
        };
        self.m_mean = Some(m_mean);
        // About the mean down: the field's elevation changes only with a rotation about the horizontal axis
        // normal to the field (not with a yaw, not with an acceleration); the down's angle along the field's
        // horizontal direction changes with that rotation too, and with an acceleration along it.
        let down_mean = -mean;
        let north = (m_mean - down_mean * m_mean.dot(&down_mean)).try_normalize(1e-9);
        // The field's elevation, the down's angle towards magnetic north and the down's and the field's towards
        // magnetic east, all about the mean down as it is now.
        let about_mean = |f: &Vector3<f64>, m: &Vector3<f64>| match north {
            Some(n) => {
                let e = down_mean.cross(&n);
                (
                    m.dot(&down_mean).clamp(-1.0, 1.0).asin(),
                    (-f).dot(&n),
                    (-f).dot(&e),
                    m.dot(&e),
                )
            }
            None => (0.0, 0.0, 0.0, 0.0),
        };
        let (em, ed, ee, me) = about_mean(&fh, &mh);
        self.em_back.push(t, em);
        self.ee_back.push(t, ee);
        let first = self.em2 == 0.0 && self.ed2 == 0.0 && t - since < BLOCK_S * 1.5;
        if first {
            self.em_mean = em;
            self.ed_mean = ed;
            self.ee_mean = ee;
            self.me_mean = me;
        } else {
            let frac = self.mean_frac(dt, t - since);
            self.em_mean += (em - self.em_mean) * frac;
            self.ed_mean += (ed - self.ed_mean) * frac;
            self.ee_mean += (ee - self.ee_mean) * frac;
            self.me_mean += (me - self.me_mean) * frac;
        }
        let (dem, ded) = (em - self.em_mean, ed - self.ed_mean);
        let angle = |a: &Vector3<f64>, b: &Vector3<f64>| a.dot(b).clamp(-1.0, 1.0).acos();
        let k = ((RATE_SPAN_S / BLOCK_S).round() as usize).max(1);
        let rates = (self.recent.len() >= k).then(|| {
            // The older block in the frame of the mean down as it is now: in a frame of its own time the mean's
            // move (fast in the first seconds, when it averages a few seconds of a drive's accelerations) was a
            // rate of the field's elevation and across its plane too, and a land vehicle started while moving
            // looked like a rolling hull.
            let (f0, m0) = self.recent[self.recent.len() - k];
            let (em0, _, ee0, me0) = about_mean(&f0, &m0);
            let span = k as f64 * BLOCK_S;
            (
                angle(&fh, &f0) / span,
                angle(&mh, &m0) / span,
                (em - em0) / span,
                (ee - ee0) / span,
                (me - me0) / span,
            )
        });
        self.recent.push_back((fh, mh));
        while self.recent.len() > k {
            self.recent.pop_front();
        }
        // The means need a few seconds before the swing about them means anything; then the mean squares
        // average over all blocks so far until that span reaches VAR_TIME_S.
        let age = t - since;
        let frac = if age < WARM_S {
            0.0
        } else {
            (dt / VAR_TIME_S.min(age - WARM_S + dt)).min(1.0)
        };
        let swing = angle(&fh, &mean);
        let ddip = dip - self.dip_mean;
        self.swing2 += (swing * swing - self.swing2) * frac;
        self.dip2 += (ddip * ddip - self.dip2) * frac;
        self.em2 += (dem * dem - self.em2) * frac;
        self.ed2 += (ded * ded - self.ed2) * frac;
        self.emd += (dem * ded - self.emd) * frac;
        let frac_r = if age < WARM_S {
            0.0
        } else {
            (dt / RIGID_TIME_S.min(age - WARM_S + dt)).min(1.0)
        };
        self.ed2_short += (ded * ded - self.ed2_short) * frac_r;
        self.res2_short += ((dem + ded).powi(2) - self.res2_short) * frac_r;
        // Near the magnetic equator the field hardly moves across its plane: no cross pair there.
        let sin_dip = self.dip_mean.sin();
        let dee = ee - self.ee_mean;
        if sin_dip.abs() > RIGID_MIN_SIN_DIP {
            let rx = dee - (me - self.me_mean) / sin_dip;
            self.ee2_short += (dee * dee - self.ee2_short) * frac_r;
            self.resx2_short += (rx * rx - self.resx2_short) * frac_r;
        }
        let share = if self.rigid {
            RIGID_RESIDUAL_OFF
        } else {
            RIGID_RESIDUAL
        };
        let pair = |swing2: f64, res2: f64| {
            swing2 > RIGID_MIN_RAD * RIGID_MIN_RAD && res2 < share * share * swing2
        };
        self.rigid = age >= RIGID_AGE_S
            && (pair(self.ed2_short, self.res2_short) || pair(self.ee2_short, self.resx2_short));
        if let Some((rf, rm, re, rde, rme)) = rates {
            self.f_rate2 += (rf * rf - self.f_rate2) * frac;
            self.m_rate2 += (rm * rm - self.m_rate2) * frac;
            self.ee_rate2 += (rde * rde - self.ee_rate2) * frac;
            self.me_rate2 += (rme * rme - self.me_rate2) * frac;
            self.eme_rate += (rde * rme - self.eme_rate) * frac;
            let frac_e = if age < WARM_S {
                0.0
            } else {
                (dt / TILT_RATE_TIME_S.min(age - WARM_S + dt)).min(1.0)
            };
            self.em_rate2 += (re * re - self.em_rate2) * frac_e;
        }
    }

    /// The swing of a hull, before the rate tests may latch: the field's elevation turns faster than a land
    /// vehicle's floor does ([`TILT_RATE_ON`]), or the field and the down turn across the field's vertical
    /// plane together (the cross test, a hull along the meridian), and the swing has turned back within
    /// [`REVERSAL_WITHIN_S`] (the field's elevation or the down across that plane, see [`Reversals`]). Not
    /// latched: while it holds the vehicle's kind is undecided and the plain tilt compensation serves (the
    /// road model without a velocity carries a tilt the waves keep moving: truth-model seaway seed 3 without
    /// GNSS, 24-46° off from 5 to 10 s).
    pub(super) fn swinging(&self) -> bool {
        let (back, rotating, rolling) = self.swing_parts();
        back && self.age_s() >= SWINGING_AGE_S && (rotating || rolling)
    }

    /// [`Self::swinging`]'s parts: turned back recently, the elevation's rate, the cross test.
    pub(super) fn swing_parts(&self) -> (bool, bool, bool) {
        let back = [self.em_back.t, self.ee_back.t]
            .into_iter()
            .flatten()
            .any(|t| self.last_t - t <= REVERSAL_WITHIN_S);
        let rotating = self.em_rate2 > TILT_RATE_ON * TILT_RATE_ON;
        let rolling = self.ee_rate2 > CROSS_RATE_ON * CROSS_RATE_ON
            && self.cross_rate_correlation() > CROSS_CORRELATION_ON;
        (back, rotating, rolling)
    }

    /// The down's swing along the field is the body's rotation, whatever its size (a weak swell under the
    /// rate tests): the field's elevation follows it to within [`RIGID_RESIDUAL`] of its RMS over
    /// [`RIGID_TIME_S`] (an acceleration moves the down alone; once rigid, within [`RIGID_RESIDUAL_OFF`]).
    /// Where it holds the plain tilt compensation is
    /// right (the accelerometer turns because the body does); a land vehicle's speed changes and turns leave
    /// more.
    pub(super) fn rigid_swing(&self) -> bool {
        self.rigid
    }

    /// [`Self::rigid_swing`]'s terms for a diagnosis: the down's swing along the field (degrees RMS) and the
    /// share the field's elevation leaves of it; the same across the field's plane.
    #[cfg(test)]
    pub(super) fn rigid_parts(&self) -> (f64, f64, f64, f64) {
        let share = |res2: f64, swing2: f64| (res2 / swing2.max(1e-300)).sqrt();
        (
            self.ed2_short.sqrt().to_degrees(),
            share(self.res2_short, self.ed2_short),
            self.ee2_short.sqrt().to_degrees(),
            share(self.resx2_short, self.ee2_short),
        )
    }

    /// [`Self::swinging`] but for the turn back: the rate tests alone, from [`SWINGING_AGE_S`].
    pub(super) fn rotating(&self) -> bool {
        let (_, rotating, rolling) = self.swing_parts();
        self.age_s() >= SWINGING_AGE_S && (rotating || rolling)
    }

    /// The block's mean directions of the specific force and the field once it spans [`BLOCK_S`] (its sums
    /// then restart, whether or not they have a direction), else `None`.
    fn close_block(&mut self, t: f64) -> Option<(Vector3<f64>, Vector3<f64>)> {
        if t - self.t0 < BLOCK_S {
            return None;
        }
        let directions = self
            .f_sum
            .try_normalize(1e-12)
            .zip(self.m_sum.try_normalize(1e-12));
        self.n = 0;
        self.f_sum = Vector3::zeros();
        self.m_sum = Vector3::zeros();
        directions
    }

    /// The means' weight of a new block: a running average over all blocks until MEAN_TIME_S is reached.
    fn mean_frac(&self, dt: f64, age: f64) -> f64 {
        (dt / MEAN_TIME_S.min(age + dt)).min(1.0)
    }

    /// Whether the statistics have run as long as the rate tests need ([`TILT_RATE_AGE_S`]): before, a turn of
    /// an estimator started while moving swings as a hull does (see [`Swell::swinging`]).
    pub(super) fn settled(&self) -> bool {
        self.age_s() >= TILT_RATE_AGE_S
    }

    /// How long the statistics have run, seconds.
    pub(super) fn age_s(&self) -> f64 {
        self.since.map_or(0.0, |s| self.last_t - s)
    }

    /// The correlation of the field's elevation with the down's swing along the field (1: every swing a
    /// rotation of the body; 0: accelerations, or the field moved by yaw alone). A rigid rotation of both
    /// vectors by φ towards the field's horizontal moves the down's angle by +φ and the field's elevation by
    /// −φ, whatever the dip's sign: hence the minus.
    pub(super) fn rotation_correlation(&self) -> f64 {
        let den = (self.em2 * self.ed2).sqrt();
        if den > 0.0 {
            -self.emd / den
        } else {
            0.0
        }
    }

    /// The correlation of the field's rate across its vertical plane with the down's (towards magnetic east),
    /// signed by the dip: a roll about magnetic north turns the down by `φ` and the field by `sin(dip)·φ`
    /// the same way; an acceleration turns the down alone, a yaw the field alone.
    pub(super) fn cross_rate_correlation(&self) -> f64 {
        let den = (self.ee_rate2 * self.me_rate2).sqrt();
        if den > 0.0 {
            self.eme_rate / den * self.dip_mean.signum()
        } else {
            0.0
        }
    }

    /// The hull-in-a-seaway test: for at least [`DETECT_AGE_S`] the down swings along the field by more than
    /// [`SWING_MIN_RAD`] RMS and the field's elevation follows it ([`CORRELATION_ON`]); or, sooner, the
    /// field's elevation turns faster than a land vehicle's floor does ([`TILT_RATE_ON`]): an acceleration
    /// leaves it, a yaw leaves it, only a rotation about the horizontal axis normal to the field moves it.
    /// The first test needs the swing's correlation over many waves (a full [`VAR_TIME_S`]) and, where the
    /// accelerometer's swing is mostly the hull's acceleration (a module up a mast), took up to 60 s
    /// (truth-model seaway seed 6); the second needs 8 s of rates ([`TILT_RATE_AGE_S`]). A hull heading along the field's meridian rolls about magnetic north,
    /// which neither sees (the elevation stays put, the down swings across the field's plane): there the
    /// field's rate across that plane correlating with the down's ([`CROSS_CORRELATION_ON`],
    /// [`CROSS_RATE_ON`]) says it, as fast as the elevation's rate.
    #[cfg(test)]
    pub(super) fn why(&self) -> String {
        format!(
            "ed {:.2}° corr {:.2} emrate {:.2}°/s ee {:.2}°/s xcorr {:.2}",
            self.ed2.sqrt().to_degrees(),
            self.rotation_correlation(),
            self.em_rate2.sqrt().to_degrees(),
            self.ee_rate2.sqrt().to_degrees(),
            self.cross_rate_correlation()
        )
    }

    pub(super) fn looks_like_a_seaway(&self) -> bool {
        let swing = self.age_s() >= DETECT_AGE_S
            && self.ed2 > SWING_MIN_RAD * SWING_MIN_RAD
            && self.rotation_correlation() > CORRELATION_ON;
        let rotating =
            self.age_s() >= TILT_RATE_AGE_S && self.em_rate2 > TILT_RATE_ON * TILT_RATE_ON;
        // `ATT_TOGGLES` bit 256 (tests only): this test off, for measuring what it changed.
        #[cfg(test)]
        let off = std::env::var("ATT_TOGGLES")
            .ok()
            .and_then(|v| v.parse::<u32>().ok())
            .is_some_and(|t| t & 256 != 0);
        #[cfg(not(test))]
        let off = false;
        let rolling = !off
            && self.age_s() >= TILT_RATE_AGE_S
            && self.ee_rate2 > CROSS_RATE_ON * CROSS_RATE_ON
            && self.cross_rate_correlation() > CROSS_CORRELATION_ON;
        swing || rotating || rolling
    }
}

/// When an angle last turned back by [`REVERSAL_RAD`] from its last extreme. A land vehicle's turn moves the
/// swell's angles one way (in the first seconds the mean down is tilted by the turn's acceleration, and a yaw
/// then moves the field's elevation about it); a hull's roll and pitch move them back and forth.
#[derive(Debug, Clone, Copy, Default)]
struct Reversals {
    /// The last extreme (radians) and which way the angle went since (+1, −1; 0 before it moved
    /// [`REVERSAL_RAD`]).
    extreme: Option<f64>,
    way: i8,
    /// The time of the last reversal, seconds.
    t: Option<f64>,
}

impl Reversals {
    fn push(&mut self, t: f64, angle: f64) {
        let Some(extreme) = self.extreme else {
            self.extreme = Some(angle);
            return;
        };
        let way = f64::from(self.way);
        if self.way == 0 {
            if (angle - extreme).abs() > REVERSAL_RAD {
                self.way = if angle > extreme { 1 } else { -1 };
                self.extreme = Some(angle);
            }
        } else if (angle - extreme) * way > 0.0 {
            self.extreme = Some(angle);
        } else if (extreme - angle) * way > REVERSAL_RAD {
            self.way = -self.way;
            self.extreme = Some(angle);
            self.t = Some(t);
        }
    }
}
