//! Parameter schema v1 and the parameter image whose CRC-32C a commit carries.
//!
//! Every parameter is a 32-bit slot. Most slots hold an `f32`; the
//! calibration id holds a `u32` stored as its bit pattern in the same slot,
//! so one PARAM_SET/PARAM_VALUE layout serves every parameter. Values are
//! kept as raw bits (never as `f32`) so that NaN payloads and the
//! calibration id survive untouched and the image CRC is reproducible.
//!
//! The correction model the parameters define (body frame = accelerometer
//! frame):
//!
//! ```text
//! a = C_a (y_a - b_a)            y_a: raw accel counts, a in m/s²
//! y_m = (set - reset) / 2        offset of the AMR bridge cancels here
//! m = C_m (y_m - b_m)            m in µT, already rotated into the body frame
//! ```

use crc::{Crc, CRC_32_ISCSI};

use crate::code::ErrorCode;

/// Version of the parameter schema described here; reported in DEVICE_INFO.
pub const PARAM_SCHEMA_VERSION: u16 = 1;

/// Number of parameters in schema v1; ids are `0..PARAM_COUNT`.
pub const PARAM_COUNT: usize = 26;

/// Version number of schema v2 (docs/protocol.md 5.6), as DEVICE_INFO reports it.
pub const PARAM_SCHEMA_VERSION_V2: u16 = 2;

/// Temperature slots schema v2 adds after v1's.
pub const TEMPERATURE_SLOTS: usize = 13;

/// Number of parameters in schema v2; ids are `0..PARAM_COUNT_V2`.
pub const PARAM_COUNT_V2: usize = PARAM_COUNT + TEMPERATURE_SLOTS;

/// Bytes in a serialised parameter image: one 4-byte LE slot per id.
pub const PARAM_IMAGE_LEN: usize = PARAM_COUNT * 4;

/// Largest magnitude accepted for a bias (counts): the i16 range.
pub const MAX_BIAS_COUNTS: f32 = 32768.0;

/// Largest magnitude accepted for a correction-matrix element. Generous on
/// purpose: it only rejects values that are clearly corrupt.
pub const MAX_MATRIX_ELEMENT: f32 = 1.0e3;

static CRC32C: Crc<u32> = Crc::<u32>::new(&CRC_32_ISCSI);

/// CRC-32C (Castagnoli, the `crc` crate's `CRC_32_ISCSI`) of `bytes`.
pub fn crc32c(bytes: &[u8]) -> u32 {
    CRC32C.checksum(bytes)
}

/// A parameter id. Named constants cover every id of schema v1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ParamId(pub u16);

impl ParamId {
    /// First of 3 accelerometer bias ids (x, y, z), counts.
    pub const ACCEL_BIAS_X: ParamId = ParamId(0);
    /// First of 9 accelerometer correction-matrix ids, row-major, (m/s²)/count.
    pub const ACCEL_MATRIX_00: ParamId = ParamId(3);
    /// First of 3 magnetometer bias ids (x, y, z), counts of `(set-reset)/2`.
    pub const MAG_BIAS_X: ParamId = ParamId(12);
    /// First of 9 magnetometer correction-matrix ids, row-major, µT/count.
    pub const MAG_MATRIX_00: ParamId = ParamId(15);
    /// Magnetic declination in degrees east; NaN means unknown.
    pub const DECLINATION_DEG: ParamId = ParamId(24);
    /// Opaque calibration id (u32 bit pattern in the slot); 0 = factory.
    pub const CALIBRATION_ID: ParamId = ParamId(25);

    /// Accelerometer bias id for `axis` (0 = x, 1 = y, 2 = z).
    pub const fn accel_bias(axis: u16) -> ParamId {
        ParamId(Self::ACCEL_BIAS_X.0 + axis)
    }

    /// Accelerometer matrix element id for `row`, `col` (each 0..3).
    pub const fn accel_matrix(row: u16, col: u16) -> ParamId {
        ParamId(Self::ACCEL_MATRIX_00.0 + 3 * row + col)
    }

    /// Magnetometer bias id for `axis` (0 = x, 1 = y, 2 = z).
    pub const fn mag_bias(axis: u16) -> ParamId {
        ParamId(Self::MAG_BIAS_X.0 + axis)
    }

    /// Magnetometer matrix element id for `row`, `col` (each 0..3).
    pub const fn mag_matrix(row: u16, col: u16) -> ParamId {
        ParamId(Self::MAG_MATRIX_00.0 + 3 * row + col)
    }

    /// Index into the image, or `None` for an id outside schema v1.
    pub fn index(self) -> Option<usize> {
        let i = usize::from(self.0);
        (i < PARAM_COUNT).then_some(i)
    }

    /// Schema entry for this id.
    pub fn info(self) -> Option<&'static ParamInfo> {
        self.index().and_then(|i| PARAM_SCHEMA.get(i))
    }

    /// Checks a value (raw slot bits) against the schema: the check a device
    /// runs before staging a PARAM_SET, and the NAK code it answers with.
    pub fn validate(self, bits: u32) -> Result<(), ErrorCode> {
        let info = self.info().ok_or(ErrorCode::UnknownParam)?;
        let v = f32::from_bits(bits);
        let ok = match info.kind {
            ParamKind::AccelBias | ParamKind::MagBias => {
                v.is_finite() && v.abs() <= MAX_BIAS_COUNTS
            }
            ParamKind::AccelMatrix | ParamKind::MagMatrix => {
                v.is_finite() && v.abs() <= MAX_MATRIX_ELEMENT
            }
            ParamKind::Declination => v.is_nan() || (-180.0..=180.0).contains(&v),
            ParamKind::CalibrationId => true,
        };
        if ok {
            Ok(())
        } else {
            Err(ErrorCode::OutOfRange)
        }
    }
}

/// What a parameter slot means; decides its valid range and encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ParamKind {
    AccelBias,
    AccelMatrix,
    MagBias,
    MagMatrix,
    Declination,
    /// The only slot holding a `u32` rather than an `f32`.
    CalibrationId,
}

/// One row of the schema table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParamInfo {
    pub id: ParamId,
    /// Stable snake_case name, used in logs and config files.
    pub name: &'static str,
    pub unit: &'static str,
    pub kind: ParamKind,
}

const fn entry(id: u16, name: &'static str, unit: &'static str, kind: ParamKind) -> ParamInfo {
    ParamInfo {
        id: ParamId(id),
        name,
        unit,
        kind,
    }
}

const ACC_M: &str = "(m/s^2)/count";
const MAG_M: &str = "uT/count";

/// Schema v1, indexed by id.
pub static PARAM_SCHEMA: [ParamInfo; PARAM_COUNT] = [
    entry(0, "accel_bias_x", "counts", ParamKind::AccelBias),
    entry(1, "accel_bias_y", "counts", ParamKind::AccelBias),
    entry(2, "accel_bias_z", "counts", ParamKind::AccelBias),
    entry(3, "accel_matrix_00", ACC_M, ParamKind::AccelMatrix),
    entry(4, "accel_matrix_01", ACC_M, ParamKind::AccelMatrix),
    entry(5, "accel_matrix_02", ACC_M, ParamKind::AccelMatrix),
    entry(6, "accel_matrix_10", ACC_M, ParamKind::AccelMatrix),
    entry(7, "accel_matrix_11", ACC_M, ParamKind::AccelMatrix),
    entry(8, "accel_matrix_12", ACC_M, ParamKind::AccelMatrix),
    entry(9, "accel_matrix_20", ACC_M, ParamKind::AccelMatrix),
    entry(10, "accel_matrix_21", ACC_M, ParamKind::AccelMatrix),
    entry(11, "accel_matrix_22", ACC_M, ParamKind::AccelMatrix),
    entry(12, "mag_bias_x", "counts", ParamKind::MagBias),
    entry(13, "mag_bias_y", "counts", ParamKind::MagBias),
    entry(14, "mag_bias_z", "counts", ParamKind::MagBias),
    entry(15, "mag_matrix_00", MAG_M, ParamKind::MagMatrix),
    entry(16, "mag_matrix_01", MAG_M, ParamKind::MagMatrix),
    entry(17, "mag_matrix_02", MAG_M, ParamKind::MagMatrix),
    entry(18, "mag_matrix_10", MAG_M, ParamKind::MagMatrix),
    entry(19, "mag_matrix_11", MAG_M, ParamKind::MagMatrix),
    entry(20, "mag_matrix_12", MAG_M, ParamKind::MagMatrix),
    entry(21, "mag_matrix_20", MAG_M, ParamKind::MagMatrix),
    entry(22, "mag_matrix_21", MAG_M, ParamKind::MagMatrix),
    entry(23, "mag_matrix_22", MAG_M, ParamKind::MagMatrix),
    entry(24, "declination_deg", "deg", ParamKind::Declination),
    entry(25, "calibration_id", "u32", ParamKind::CalibrationId),
];

/// A complete set of schema-v1 parameter values, as raw 32-bit slots.
///
/// Devices keep two of these (staged and committed); the host builds one to
/// compute the CRC-32C it sends with PARAM_COMMIT.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ParamImage {
    slots: [u32; PARAM_COUNT],
}

impl ParamImage {
    /// Factory parameters: zero biases, diagonal matrices that only undo the
    /// nominal scales, declination unknown, calibration id 0.
    ///
    /// `accel_counts_per_ms2` and `mag_counts_per_ut` are the nominal scales
    /// the device reports in DEVICE_INFO.
    pub fn factory(accel_counts_per_ms2: f32, mag_counts_per_ut: f32) -> Self {
        let mut slots = [0u32; PARAM_COUNT];
        for i in 0..3u16 {
            slots[usize::from(ParamId::accel_matrix(i, i).0)] =
                (1.0 / accel_counts_per_ms2).to_bits();
            slots[usize::from(ParamId::mag_matrix(i, i).0)] = (1.0 / mag_counts_per_ut).to_bits();
        }
        slots[usize::from(ParamId::DECLINATION_DEG.0)] = f32::NAN.to_bits();
        Self { slots }
    }

    /// Raw bits of a slot.
    pub fn get_bits(&self, id: ParamId) -> Option<u32> {
        id.index().and_then(|i| self.slots.get(i).copied())
    }

    /// A slot interpreted as `f32`.
    pub fn get(&self, id: ParamId) -> Option<f32> {
        self.get_bits(id).map(f32::from_bits)
    }

    /// Validates and stores raw bits: what a device does for PARAM_SET.
    pub fn set_bits(&mut self, id: ParamId, bits: u32) -> Result<(), ErrorCode> {
        id.validate(bits)?;
        let slot = id
            .index()
            .and_then(|i| self.slots.get_mut(i))
            .ok_or(ErrorCode::UnknownParam)?;
        *slot = bits;
        Ok(())
    }

    /// Validates and stores an `f32` value.
    pub fn set(&mut self, id: ParamId, value: f32) -> Result<(), ErrorCode> {
        self.set_bits(id, value.to_bits())
    }

    fn f32_at(&self, index: u16) -> f32 {
        self.slots
            .get(usize::from(index))
            .map_or(0.0, |b| f32::from_bits(*b))
    }

    fn vec3(&self, first: ParamId) -> [f32; 3] {
        [0, 1, 2].map(|i| self.f32_at(first.0 + i))
    }

    fn mat3(&self, first: ParamId) -> [[f32; 3]; 3] {
        [0, 1, 2].map(|r| [0, 1, 2].map(|c| self.f32_at(first.0 + 3 * r + c)))
    }

    /// b_a, counts.
    pub fn accel_bias(&self) -> [f32; 3] {
        self.vec3(ParamId::ACCEL_BIAS_X)
    }

    /// C_a, row-major, (m/s²)/count.
    pub fn accel_matrix(&self) -> [[f32; 3]; 3] {
        self.mat3(ParamId::ACCEL_MATRIX_00)
    }

    /// b_m, counts.
    pub fn mag_bias(&self) -> [f32; 3] {
        self.vec3(ParamId::MAG_BIAS_X)
    }

    /// C_m, row-major, µT/count, includes the rotation into the body frame.
    pub fn mag_matrix(&self) -> [[f32; 3]; 3] {
        self.mat3(ParamId::MAG_MATRIX_00)
    }

    /// Declination in degrees east, `None` when unknown (NaN).
    pub fn declination_deg(&self) -> Option<f32> {
        Some(self.f32_at(ParamId::DECLINATION_DEG.0)).filter(|d| !d.is_nan())
    }

    /// Calibration id (the slot's bit pattern as `u32`).
    pub fn calibration_id(&self) -> u32 {
        self.slots
            .get(usize::from(ParamId::CALIBRATION_ID.0))
            .copied()
            .unwrap_or(0)
    }

    /// Sets the calibration id (any value is valid).
    pub fn set_calibration_id(&mut self, id: u32) {
        if let Some(slot) = self.slots.get_mut(usize::from(ParamId::CALIBRATION_ID.0)) {
            *slot = id;
        }
    }

    /// Corrected acceleration in m/s², body frame: `C_a (y_a - b_a)`.
    pub fn correct_accel(&self, raw: [i16; 3]) -> [f64; 3] {
        apply(self.accel_matrix(), self.accel_bias(), raw.map(f64::from))
    }

    /// Corrected magnetic field in µT, body frame, from a set/reset pair:
    /// `C_m ((set - reset)/2 - b_m)`.
    pub fn correct_mag(&self, set: [i16; 3], reset: [i16; 3]) -> [f64; 3] {
        let y = [0, 1, 2].map(|i| (f64::from(set[i]) - f64::from(reset[i])) / 2.0);
        apply(self.mag_matrix(), self.mag_bias(), y)
    }

    /// The image as transmitted and CRC'd: slot `i` at bytes `4i..4i+4`, LE.
    pub fn to_bytes(&self) -> [u8; PARAM_IMAGE_LEN] {
        let mut out = [0u8; PARAM_IMAGE_LEN];
        for (chunk, slot) in out.chunks_exact_mut(4).zip(self.slots.iter()) {
            chunk.copy_from_slice(&slot.to_le_bytes());
        }
        out
    }

    /// Inverse of [`to_bytes`](Self::to_bytes). Does not validate ranges:
    /// a stored image is trusted once its CRC has been checked.
    pub fn from_bytes(bytes: &[u8; PARAM_IMAGE_LEN]) -> Self {
        let mut slots = [0u32; PARAM_COUNT];
        for (slot, chunk) in slots.iter_mut().zip(bytes.chunks_exact(4)) {
            let mut b = [0u8; 4];
            b.copy_from_slice(chunk);
            *slot = u32::from_le_bytes(b);
        }
        Self { slots }
    }

    /// CRC-32C of [`to_bytes`](Self::to_bytes): the value PARAM_COMMIT
    /// carries and COMMIT_DONE reports.
    pub fn crc32c(&self) -> u32 {
        crc32c(&self.to_bytes())
    }
}

fn apply(m: [[f32; 3]; 3], bias: [f32; 3], y: [f64; 3]) -> [f64; 3] {
    let d = [0, 1, 2].map(|i| y[i] - f64::from(bias[i]));
    m.map(|row| (0..3).map(|c| f64::from(row[c]) * d[c]).sum())
}
