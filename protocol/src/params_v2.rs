//! Parameter schema v2: schema v1's 26 slots unchanged, then 13 slots of first-order temperature
//! coefficients (`docs/protocol.md` 5.6).
//!
//! The module applies them to each raw reading before the v1 correction, with `T` the temperature it reports
//! in SAMPLE and `ΔT = T − temperature_reference_c`, per axis:
//!
//! ```text
//! y₀ = (y − k_b·ΔT) / (1 + k_s·ΔT)      then v1:  a = C_a (y₀_a − b_a),  m = C_m (y₀_m − b_m)
//! ```
//!
//! so v1's `b` and `C` hold at the reference temperature. Factory values (reference 25 °C, every coefficient
//! 0) make a v2 module correct exactly as a v1 module with the same first 26 slots. A SAMPLE with
//! TEMPERATURE_INVALID is corrected with `ΔT = 0`, and a denominator `1 + k_s·ΔT` at or below
//! [`MIN_TEMPERATURE_DENOMINATOR`] on any axis of either triad leaves no solution
//! ([`ParamImageV2::correct_sample`]).

use crate::code::ErrorCode;
use crate::message::Sample;
use crate::params::{crc32c, ParamId, ParamImage, PARAM_COUNT, PARAM_IMAGE_LEN};

// The schema's numbers live with schema 1's (`params`), which DEVICE_INFO's compatibility check reads
// without depending on this module.
pub use crate::params::{PARAM_COUNT_V2, PARAM_SCHEMA_VERSION_V2, TEMPERATURE_SLOTS};

/// Bytes in a serialised v2 image.
pub const PARAM_IMAGE_LEN_V2: usize = PARAM_COUNT_V2 * 4;

/// Reference temperature of the factory image, °C.
pub const FACTORY_REFERENCE_C: f32 = 25.0;

/// Accepted reference temperatures, °C.
pub const REFERENCE_RANGE_C: (f32, f32) = (-60.0, 100.0);

/// Largest accepted sensitivity tempco magnitude, fraction per °C (2 %/°C: ten times an AMR bridge's).
pub const MAX_SCALE_TEMPCO_PER_C: f32 = 0.02;

/// Largest accepted bias tempco magnitude, counts per °C.
pub const MAX_BIAS_TEMPCO_COUNTS_PER_C: f32 = 100.0;

/// A sample whose denominator `d_i = 1 + k_s,i·ΔT` is at or below this on any axis of either triad has no
/// valid solution (`docs/protocol.md` 5.6): HEADING_VALID clear, FIELD_ANOMALY set. Within the ranges
/// (`|k_s| ≤ 0.02`, reference −60 ..= 100 °C) `d` reaches 0 at 50 °C from the reference and then goes
/// negative, which would blow the reading up or flip its sign; a real sensor losing half its sensitivity is
/// outside any first-order model anyway.
pub const MIN_TEMPERATURE_DENOMINATOR: f64 = 0.5;

/// The ids schema v2 adds.
impl ParamId {
    /// `temperature_reference_c`, °C: the temperature v1's slots hold at.
    pub const TEMPERATURE_REFERENCE_C: ParamId = ParamId(26);
    /// First of 3 accelerometer sensitivity tempco ids (x, y, z), fraction per °C.
    pub const ACCEL_SCALE_TEMPCO_X: ParamId = ParamId(27);
    /// First of 3 accelerometer bias tempco ids, counts per °C.
    pub const ACCEL_BIAS_TEMPCO_X: ParamId = ParamId(30);
    /// First of 3 magnetometer sensitivity tempco ids, fraction per °C.
    pub const MAG_SCALE_TEMPCO_X: ParamId = ParamId(33);
    /// First of 3 magnetometer bias tempco ids, counts of `(set − reset)/2` per °C.
    pub const MAG_BIAS_TEMPCO_X: ParamId = ParamId(36);
}

/// Names of the v2 slots, by id − 26.
pub const TEMPERATURE_SLOT_NAMES: [&str; TEMPERATURE_SLOTS] = [
    "temperature_reference_c",
    "accel_scale_tempco_x",
    "accel_scale_tempco_y",
    "accel_scale_tempco_z",
    "accel_bias_tempco_x",
    "accel_bias_tempco_y",
    "accel_bias_tempco_z",
    "mag_scale_tempco_x",
    "mag_scale_tempco_y",
    "mag_scale_tempco_z",
    "mag_bias_tempco_x",
    "mag_bias_tempco_y",
    "mag_bias_tempco_z",
];

/// A complete schema-v2 image: v1's image and the temperature slots, as raw bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ParamImageV2 {
    /// Slots 0..26, meaning as in schema v1.
    pub v1: ParamImage,
    temperature: [u32; TEMPERATURE_SLOTS],
}

impl ParamImageV2 {
    /// Factory: v1's factory image, reference 25 °C, every coefficient 0.
    pub fn factory(accel_counts_per_ms2: f32, mag_counts_per_ut: f32) -> Self {
        Self::from_v1(ParamImage::factory(accel_counts_per_ms2, mag_counts_per_ut))
    }

    /// A v1 image with factory temperature slots: it corrects exactly as the v1 image does.
    pub fn from_v1(v1: ParamImage) -> Self {
        let mut temperature = [0f32.to_bits(); TEMPERATURE_SLOTS];
        temperature[0] = FACTORY_REFERENCE_C.to_bits();
        Self { v1, temperature }
    }

    /// Checks a value (raw bits) for any v2 id; v1's ids as v1 checks them.
    pub fn validate(id: ParamId, bits: u32) -> Result<(), ErrorCode> {
        let Some(k) = temperature_index(id) else {
            return id.validate(bits);
        };
        let v = f32::from_bits(bits);
        let ok = match k {
            0 => v >= REFERENCE_RANGE_C.0 && v <= REFERENCE_RANGE_C.1,
            1..=3 | 7..=9 => v.is_finite() && v.abs() <= MAX_SCALE_TEMPCO_PER_C,
            _ => v.is_finite() && v.abs() <= MAX_BIAS_TEMPCO_COUNTS_PER_C,
        };
        if ok {
            Ok(())
        } else {
            Err(ErrorCode::OutOfRange)
        }
    }

    /// Validates and stores raw bits (PARAM_SET on a v2 device).
    pub fn set_bits(&mut self, id: ParamId, bits: u32) -> Result<(), ErrorCode> {
        match temperature_index(id) {
            Some(k) => {
                Self::validate(id, bits)?;
                self.temperature[k] = bits;
                Ok(())
            }
            None => self.v1.set_bits(id, bits),
        }
    }

    /// Validates and stores an `f32`.
    pub fn set(&mut self, id: ParamId, value: f32) -> Result<(), ErrorCode> {
        self.set_bits(id, value.to_bits())
    }

    /// Raw bits of any v2 slot.
    pub fn get_bits(&self, id: ParamId) -> Option<u32> {
        match temperature_index(id) {
            Some(k) => Some(self.temperature[k]),
            None => self.v1.get_bits(id),
        }
    }

    fn f32_at(&self, k: usize) -> f32 {
        f32::from_bits(self.temperature[k])
    }

    /// `temperature_reference_c`, °C.
    pub fn reference_c(&self) -> f32 {
        self.f32_at(0)
    }

    /// `(k_s, k_b)` of the accelerometer.
    pub fn accel_tempco(&self) -> ([f32; 3], [f32; 3]) {
        (
            [1, 2, 3].map(|k| self.f32_at(k)),
            [4, 5, 6].map(|k| self.f32_at(k)),
        )
    }

    /// `(k_s, k_b)` of the magnetometer.
    pub fn mag_tempco(&self) -> ([f32; 3], [f32; 3]) {
        (
            [7, 8, 9].map(|k| self.f32_at(k)),
            [10, 11, 12].map(|k| self.f32_at(k)),
        )
    }

    /// `ΔT = T − temperature_reference_c` for a SAMPLE, °C, with `T = temperature_raw / 100` of that same
    /// sample; 0 when it has TEMPERATURE_INVALID (5.6), so the image's first 26 slots apply as they are.
    pub fn delta_t_c(&self, sample: &Sample) -> f64 {
        sample
            .valid_temperature_c()
            .map_or(0.0, |t| t - f64::from(self.reference_c()))
    }

    /// The correction of 5.6 for one SAMPLE: `(a` in m/s², `m` in µT`)`, body frame, at
    /// [`delta_t_c`](Self::delta_t_c). `None` when a denominator `1 + k_s,i·ΔT` of either triad is at or
    /// below [`MIN_TEMPERATURE_DENOMINATOR`]: the device then sends HEADING with HEADING_VALID clear and
    /// FIELD_ANOMALY set.
    pub fn correct_sample(&self, sample: &Sample) -> Option<([f64; 3], [f64; 3])> {
        let dt = self.delta_t_c(sample);
        let (ks_a, _) = self.accel_tempco();
        let (ks_m, _) = self.mag_tempco();
        let ok = ks_a
            .iter()
            .chain(&ks_m)
            .all(|k| 1.0 + f64::from(*k) * dt > MIN_TEMPERATURE_DENOMINATOR);
        ok.then(|| {
            (
                self.accel_at_dt(sample.accel_raw, dt),
                self.mag_at_dt(sample.mag_set_raw, sample.mag_reset_raw, dt),
            )
        })
    }

    /// Corrected acceleration, m/s², at the module's temperature (5.6), without the denominator check of
    /// [`correct_sample`](Self::correct_sample).
    pub fn correct_accel_at(&self, raw: [i16; 3], temperature_c: f64) -> [f64; 3] {
        self.accel_at_dt(raw, self.dt(temperature_c))
    }

    fn accel_at_dt(&self, raw: [i16; 3], dt: f64) -> [f64; 3] {
        let (ks, kb) = self.accel_tempco();
        let y0 = to_reference(raw.map(f64::from), ks, kb, dt);
        correct(self.v1.accel_matrix(), self.v1.accel_bias(), y0)
    }

    /// Corrected field, µT, at the module's temperature, from a set/reset pair (5.6), without the denominator
    /// check of [`correct_sample`](Self::correct_sample). `(set − reset)/2` is formed in real arithmetic.
    pub fn correct_mag_at(&self, set: [i16; 3], reset: [i16; 3], temperature_c: f64) -> [f64; 3] {
        self.mag_at_dt(set, reset, self.dt(temperature_c))
    }

    fn mag_at_dt(&self, set: [i16; 3], reset: [i16; 3], dt: f64) -> [f64; 3] {
        let (ks, kb) = self.mag_tempco();
        let y = [0, 1, 2].map(|i| (f64::from(set[i]) - f64::from(reset[i])) / 2.0);
        let y0 = to_reference(y, ks, kb, dt);
        correct(self.v1.mag_matrix(), self.v1.mag_bias(), y0)
    }

    fn dt(&self, temperature_c: f64) -> f64 {
        temperature_c - f64::from(self.reference_c())
    }

    /// The image as transmitted and CRC'd: v1's 104 bytes, then slots 26..39, 4 bytes LE each.
    pub fn to_bytes(&self) -> [u8; PARAM_IMAGE_LEN_V2] {
        let mut out = [0u8; PARAM_IMAGE_LEN_V2];
        out[..PARAM_IMAGE_LEN].copy_from_slice(&self.v1.to_bytes());
        for (chunk, slot) in out[PARAM_IMAGE_LEN..]
            .chunks_exact_mut(4)
            .zip(self.temperature.iter())
        {
            chunk.copy_from_slice(&slot.to_le_bytes());
        }
        out
    }

    /// Inverse of [`to_bytes`](Self::to_bytes); does not validate ranges.
    pub fn from_bytes(bytes: &[u8; PARAM_IMAGE_LEN_V2]) -> Self {
        let mut v1 = [0u8; PARAM_IMAGE_LEN];
        v1.copy_from_slice(&bytes[..PARAM_IMAGE_LEN]);
        let mut temperature = [0u32; TEMPERATURE_SLOTS];
        for (slot, chunk) in temperature
            .iter_mut()
            .zip(bytes[PARAM_IMAGE_LEN..].chunks_exact(4))
        {
            let mut b = [0u8; 4];
            b.copy_from_slice(chunk);
            *slot = u32::from_le_bytes(b);
        }
        Self {
            v1: ParamImage::from_bytes(&v1),
            temperature,
        }
    }

    /// CRC-32C of [`to_bytes`](Self::to_bytes): what PARAM_COMMIT carries on a v2 device.
    pub fn crc32c(&self) -> u32 {
        crc32c(&self.to_bytes())
    }
}

/// Index into the temperature slots of a v2 id, `None` for v1's ids (and for ids beyond v2, which
/// [`ParamId::validate`] then refuses as unknown).
fn temperature_index(id: ParamId) -> Option<usize> {
    let i = usize::from(id.0);
    (PARAM_COUNT..PARAM_COUNT_V2)
        .contains(&i)
        .then(|| i - PARAM_COUNT)
}

fn to_reference(y: [f64; 3], ks: [f32; 3], kb: [f32; 3], dt: f64) -> [f64; 3] {
    [0, 1, 2].map(|i| (y[i] - f64::from(kb[i]) * dt) / (1.0 + f64::from(ks[i]) * dt))
}

fn correct(m: [[f32; 3]; 3], bias: [f32; 3], y: [f64; 3]) -> [f64; 3] {
    let d = [0, 1, 2].map(|i| y[i] - f64::from(bias[i]));
    m.map(|row| (0..3).map(|c| f64::from(row[c]) * d[c]).sum())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::message::SampleStatus;

    #[test]
    fn factory_v2_corrects_as_v1_at_every_temperature() {
        let v2 = ParamImageV2::factory(1670.7, 100.0);
        let raw = [120, -3400, 16000];
        for t in [-40.0, 25.0, 85.0] {
            assert_eq!(v2.correct_accel_at(raw, t), v2.v1.correct_accel(raw));
            assert_eq!(
                v2.correct_mag_at([300, 10, -200], [-280, 30, 220], t),
                v2.v1.correct_mag([300, 10, -200], [-280, 30, 220])
            );
        }
        // Factory image of docs/protocol.md 5.6 (its vector in section 8): the v1 bytes, then 25.0 and twelve
        // +0.0.
        let bytes = v2.to_bytes();
        assert_eq!(&bytes[..PARAM_IMAGE_LEN], &v2.v1.to_bytes()[..]);
        assert_eq!(
            &bytes[PARAM_IMAGE_LEN..PARAM_IMAGE_LEN + 4],
            &[0x00, 0x00, 0xC8, 0x41]
        );
        assert!(bytes[PARAM_IMAGE_LEN + 4..].iter().all(|b| *b == 0));
        assert_eq!(ParamImageV2::from_bytes(&bytes), v2);
        assert_eq!(v2.crc32c(), FACTORY_V2_CRC);
    }

    /// CRC-32C of the factory v2 image for 1670.7 counts/(m/s²) and 100.0 counts/µT (docs/protocol.md 8).
    const FACTORY_V2_CRC: u32 = 0x8EFD_CFB5;

    #[test]
    fn the_coefficients_undo_a_drifting_reading() -> Result<(), ErrorCode> {
        let mut v2 = ParamImageV2::factory(1670.7, 15.0);
        v2.set(ParamId::TEMPERATURE_REFERENCE_C, 20.0)?;
        v2.set(ParamId(ParamId::MAG_SCALE_TEMPCO_X.0 + 1), -0.003)?;
        v2.set(ParamId(ParamId::ACCEL_BIAS_TEMPCO_X.0 + 2), 8.0)?;
        // At 60 °C the magnetometer's y axis reads 12 % less, the accelerometer's z 320 counts more.
        let cold_mag = v2.correct_mag_at([0, 1000, 0], [0, -1000, 0], 20.0);
        let warm_mag = v2.correct_mag_at([0, 880, 0], [0, -880, 0], 60.0);
        assert!((cold_mag[1] - warm_mag[1]).abs() < 1e-6 * cold_mag[1].abs());
        let cold = v2.correct_accel_at([0, 0, 16000], 20.0);
        let warm = v2.correct_accel_at([0, 0, 16320], 60.0);
        assert!((cold[2] - warm[2]).abs() < 1e-6 * cold[2].abs());
        Ok(())
    }

    fn sample(temperature_raw: i16, status: SampleStatus) -> Sample {
        Sample {
            timestamp_us: 0,
            counter: 0,
            accel_raw: [12, -34, -16_384],
            mag_set_raw: [1200, -800, 2100],
            mag_reset_raw: [-1100, 900, -1900],
            temperature_raw,
            status,
        }
    }

    #[test]
    fn no_solution_once_a_denominator_reaches_one_half() -> Result<(), ErrorCode> {
        let mut v2 = ParamImageV2::factory(1670.7, 100.0);
        // k_s = −0.02 /°C about 25 °C: d = 1 − 0.02·ΔT is 0.5 at 50 °C, 0 at 75 °C.
        v2.set(ParamId(ParamId::MAG_SCALE_TEMPCO_X.0 + 2), -0.02)?;
        let ok = SampleStatus::EMPTY;
        assert!(v2.correct_sample(&sample(4999, ok)).is_some());
        assert_eq!(v2.correct_sample(&sample(5001, ok)), None);
        assert_eq!(v2.correct_sample(&sample(7500, ok)), None);
        assert_eq!(v2.correct_sample(&sample(10_000, ok)), None);
        // The accelerometer's denominators count too.
        let mut v2 = ParamImageV2::factory(1670.7, 100.0);
        v2.set(ParamId::ACCEL_SCALE_TEMPCO_X, 0.02)?;
        // d = 1 + 0.02·ΔT is 0.5 at 0 °C.
        assert!(v2.correct_sample(&sample(1, ok)).is_some());
        assert_eq!(v2.correct_sample(&sample(-1, ok)), None);
        Ok(())
    }

    #[test]
    fn an_invalid_temperature_means_no_temperature_correction() -> Result<(), ErrorCode> {
        let mut v2 = ParamImageV2::factory(1670.7, 100.0);
        v2.set(ParamId::TEMPERATURE_REFERENCE_C, 20.0)?;
        v2.set(ParamId(ParamId::MAG_SCALE_TEMPCO_X.0 + 1), -0.02)?;
        v2.set(ParamId::ACCEL_BIAS_TEMPCO_X, 50.0)?;
        // 327.67 °C is what a broken sensor might send: ΔT = 0 is used instead, so no guard trips either.
        let s = sample(i16::MAX, SampleStatus::TEMPERATURE_INVALID);
        assert_eq!(v2.delta_t_c(&s), 0.0);
        let want = (
            v2.v1.correct_accel(s.accel_raw),
            v2.v1.correct_mag(s.mag_set_raw, s.mag_reset_raw),
        );
        assert_eq!(v2.correct_sample(&s), Some(want));
        assert_eq!(
            v2.correct_sample(&sample(i16::MAX, SampleStatus::EMPTY)),
            None
        );
        assert_ne!(
            v2.correct_sample(&sample(2345, SampleStatus::EMPTY)),
            Some(want)
        );
        Ok(())
    }

    #[test]
    fn ranges_and_unknown_ids() {
        let ok = |id: u16, v: f32| ParamImageV2::validate(ParamId(id), v.to_bits());
        assert_eq!(ok(26, 25.0), Ok(()));
        assert_eq!(ok(26, f32::NAN), Err(ErrorCode::OutOfRange));
        assert_eq!(ok(26, 150.0), Err(ErrorCode::OutOfRange));
        assert_eq!(ok(33, -0.003), Ok(()));
        assert_eq!(ok(33, 0.5), Err(ErrorCode::OutOfRange));
        assert_eq!(ok(36, 99.0), Ok(()));
        assert_eq!(ok(36, f32::INFINITY), Err(ErrorCode::OutOfRange));
        assert_eq!(ok(39, 0.0), Err(ErrorCode::UnknownParam));
        // Bounds compared in f32 (docs/protocol.md 5.6): 0.02f32 itself passes, the next f32 does not.
        assert_eq!(ok(27, f32::from_bits(0x3CA3_D70A)), Ok(()));
        assert_eq!(
            ok(27, f32::from_bits(0x3CA3_D70B)),
            Err(ErrorCode::OutOfRange)
        );
        assert_eq!(ok(26, f32::NEG_INFINITY), Err(ErrorCode::OutOfRange));
        assert_eq!(ok(30, -0.0), Ok(()));
        // v1's ids keep v1's checks.
        assert_eq!(ok(24, f32::NAN), Ok(()));
        assert_eq!(ok(0, 40000.0), Err(ErrorCode::OutOfRange));
        assert_eq!(TEMPERATURE_SLOT_NAMES.len(), PARAM_COUNT_V2 - PARAM_COUNT);
    }
}
