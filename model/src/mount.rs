//! How the module sits in the vehicle: its mounting orientation, by the names ArduPilot's `AHRS_ORIENTATION`
//! uses (ArduPilot, `libraries/AP_Math/rotations.h`, `enum Rotation` and its `@Values` list; the matrices
//! follow from `Vector3::rotate` in `libraries/AP_Math/vector3.cpp`), or as a custom roll, pitch and yaw.
//!
//! ## Which way the rotation maps
//! A mount is the rotation `R` that takes a vector written in the **module's** axes to the same vector written
//! in the **vehicle's** axes:
//!
//! ```text
//! v_vehicle = R · v_module,        R = Rz(yaw) · Ry(pitch) · Rx(roll)
//! ```
//!
//! with `Rx`, `Ry`, `Rz` right-handed rotations about the vehicle's x (forward), y (right) and z (down) axes:
//! the module is first rolled, then pitched, then yawed, each about the vehicle's axes (as ArduPilot composes
//! `Roll180Yaw90`: roll 180° first, then yaw 90°). `R`'s columns are the module's axes in vehicle axes: with
//! `Yaw90` the module's x axis is the vehicle's y (right): the module is turned 90° clockwise seen from above.
//! `None` is the identity.
//!
//! The residual yaw (deviation coefficient A, the lubber line) is a further rotation about the vehicle's
//! vertical ([`heading_offset_rotation`]); both are applied to both triads in one place (the calibration file's
//! corrector and device image), so that heading, pitch, roll and every output are the vehicle's.

use nalgebra::{Matrix3, Rotation3, Vector3};
use thiserror::Error;

/// ArduPilot's named orientations: `(name, number in AHRS_ORIENTATION, roll°, pitch°, yaw°)`.
///
/// ArduPilot's 38 (`Roll90Pitch68Yaw293`, a particular board's approximate mount) is left out: its angles are
/// not round numbers in ArduPilot either, and a custom mount says the same thing exactly.
pub const NAMED_MOUNTS: [(&str, u8, f64, f64, f64); 41] = [
    ("None", 0, 0.0, 0.0, 0.0),
    ("Yaw45", 1, 0.0, 0.0, 45.0),
    ("Yaw90", 2, 0.0, 0.0, 90.0),
    ("Yaw135", 3, 0.0, 0.0, 135.0),
    ("Yaw180", 4, 0.0, 0.0, 180.0),
    ("Yaw225", 5, 0.0, 0.0, 225.0),
    ("Yaw270", 6, 0.0, 0.0, 270.0),
    ("Yaw315", 7, 0.0, 0.0, 315.0),
    ("Roll180", 8, 180.0, 0.0, 0.0),
    ("Roll180Yaw45", 9, 180.0, 0.0, 45.0),
    ("Roll180Yaw90", 10, 180.0, 0.0, 90.0),
    ("Roll180Yaw135", 11, 180.0, 0.0, 135.0),
    ("Pitch180", 12, 0.0, 180.0, 0.0),
    ("Roll180Yaw225", 13, 180.0, 0.0, 225.0),
    ("Roll180Yaw270", 14, 180.0, 0.0, 270.0),
    ("Roll180Yaw315", 15, 180.0, 0.0, 315.0),
    ("Roll90", 16, 90.0, 0.0, 0.0),
    ("Roll90Yaw45", 17, 90.0, 0.0, 45.0),
    ("Roll90Yaw90", 18, 90.0, 0.0, 90.0),
    ("Roll90Yaw135", 19, 90.0, 0.0, 135.0),
    ("Roll270", 20, 270.0, 0.0, 0.0),
    ("Roll270Yaw45", 21, 270.0, 0.0, 45.0),
    ("Roll270Yaw90", 22, 270.0, 0.0, 90.0),
    ("Roll270Yaw135", 23, 270.0, 0.0, 135.0),
    ("Pitch90", 24, 0.0, 90.0, 0.0),
    ("Pitch270", 25, 0.0, 270.0, 0.0),
    ("Pitch180Yaw90", 26, 0.0, 180.0, 90.0),
    ("Pitch180Yaw270", 27, 0.0, 180.0, 270.0),
    ("Roll90Pitch90", 28, 90.0, 90.0, 0.0),
    ("Roll180Pitch90", 29, 180.0, 90.0, 0.0),
    ("Roll270Pitch90", 30, 270.0, 90.0, 0.0),
    ("Roll90Pitch180", 31, 90.0, 180.0, 0.0),
    ("Roll270Pitch180", 32, 270.0, 180.0, 0.0),
    ("Roll90Pitch270", 33, 90.0, 270.0, 0.0),
    ("Roll180Pitch270", 34, 180.0, 270.0, 0.0),
    ("Roll270Pitch270", 35, 270.0, 270.0, 0.0),
    ("Roll90Pitch180Yaw90", 36, 90.0, 180.0, 90.0),
    ("Roll90Yaw270", 37, 90.0, 0.0, 270.0),
    ("Pitch315", 39, 0.0, 315.0, 0.0),
    ("Roll90Pitch315", 40, 90.0, 315.0, 0.0),
    ("Pitch7", 41, 0.0, 7.0, 0.0),
];

/// Why a mount cannot be used.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MountError {
    /// Neither a name of [`NAMED_MOUNTS`] nor `roll=…,pitch=…,yaw=…`.
    #[error(
        "`{given}` is not a mount: give an ArduPilot AHRS_ORIENTATION name (None, Yaw90, Roll180, Roll180Yaw90, \
         Pitch90, …) or a custom `roll=DEG,pitch=DEG,yaw=DEG`"
    )]
    Unknown {
        /// What was given.
        given: String,
    },
    /// An angle is not a finite number.
    #[error("the mount's {axis} angle `{value}` is not a finite number of degrees")]
    NotFinite {
        /// `roll`, `pitch` or `yaw`.
        axis: &'static str,
        /// What was given.
        value: String,
    },
}

/// A mounting orientation: module axes → vehicle axes (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mount {
    /// Roll of the module about the vehicle's x axis, degrees (applied first).
    pub roll_deg: f64,
    /// Pitch about the vehicle's y axis, degrees (second).
    pub pitch_deg: f64,
    /// Yaw about the vehicle's z axis (down: positive clockwise seen from above), degrees (last).
    pub yaw_deg: f64,
    /// The ArduPilot name, when it is one.
    pub name: Option<&'static str>,
}

impl Default for Mount {
    fn default() -> Self {
        Self::NONE
    }
}

impl Mount {
    /// The module's axes are the vehicle's.
    pub const NONE: Self = Self {
        roll_deg: 0.0,
        pitch_deg: 0.0,
        yaw_deg: 0.0,
        name: Some("None"),
    };

    /// A custom mount, degrees.
    pub fn custom(roll_deg: f64, pitch_deg: f64, yaw_deg: f64) -> Result<Self, MountError> {
        for (axis, v) in [("roll", roll_deg), ("pitch", pitch_deg), ("yaw", yaw_deg)] {
            if !v.is_finite() {
                return Err(MountError::NotFinite {
                    axis,
                    value: v.to_string(),
                });
            }
        }
        Ok(Self {
            roll_deg,
            pitch_deg,
            yaw_deg,
            name: None,
        })
    }

    /// A name of [`NAMED_MOUNTS`] (case-insensitive, `_` and `-` ignored, so `ROLL_180_YAW_90` is
    /// `Roll180Yaw90`), or `roll=R,pitch=P,yaw=Y` in degrees (any of the three may be left out: 0).
    pub fn parse(text: &str) -> Result<Self, MountError> {
        let key: String = text
            .chars()
            .filter(|c| !matches!(c, '_' | '-' | ' '))
            .collect::<String>()
            .to_ascii_lowercase();
        let key = key.strip_prefix("rotation").unwrap_or(&key);
        if let Some(&(name, _, r, p, y)) = NAMED_MOUNTS
            .iter()
            .find(|m| m.0.to_ascii_lowercase() == key)
        {
            return Ok(Self {
                roll_deg: r,
                pitch_deg: p,
                yaw_deg: y,
                name: Some(name),
            });
        }
        if !text.contains('=') {
            return Err(MountError::Unknown {
                given: text.to_owned(),
            });
        }
        let (mut roll, mut pitch, mut yaw) = (0.0, 0.0, 0.0);
        for part in text.split(',') {
            let (k, v) = part.split_once('=').ok_or_else(|| MountError::Unknown {
                given: text.to_owned(),
            })?;
            let axis = match k.trim().to_ascii_lowercase().as_str() {
                "roll" | "roll_deg" => "roll",
                "pitch" | "pitch_deg" => "pitch",
                "yaw" | "yaw_deg" => "yaw",
                _ => {
                    return Err(MountError::Unknown {
                        given: text.to_owned(),
                    })
                }
            };
            let value: f64 = v.trim().parse().map_err(|_| MountError::NotFinite {
                axis,
                value: v.trim().to_owned(),
            })?;
            match axis {
                "roll" => roll = value,
                "pitch" => pitch = value,
                _ => yaw = value,
            }
        }
        Self::custom(roll, pitch, yaw)
    }

    /// `R`: `v_vehicle = R · v_module`.
    pub fn vehicle_from_module(&self) -> Matrix3<f64> {
        // nalgebra's `from_euler_angles(r, p, y)` is Rz(y)·Ry(p)·Rx(r): roll first, about fixed axes.
        *Rotation3::from_euler_angles(
            self.roll_deg.to_radians(),
            self.pitch_deg.to_radians(),
            self.yaw_deg.to_radians(),
        )
        .matrix()
    }

    /// A corrector whose outputs are in the vehicle's axes: both triads turned by `R` (`v_vehicle = R·v_module`);
    /// the biases (in counts, before the matrices) are unchanged.
    pub fn mounted_corrector(
        &self,
        module: &crate::calibrate::Corrector,
    ) -> crate::calibrate::Corrector {
        let r = self.vehicle_from_module();
        crate::calibrate::Corrector {
            accel_matrix: r * module.accel_matrix,
            mag_matrix: r * module.mag_matrix,
            ..*module
        }
    }

    /// Whether the module's axes are the vehicle's.
    pub fn is_none(&self) -> bool {
        (self.vehicle_from_module() - Matrix3::identity()).norm() < 1e-12
    }
}

impl std::fmt::Display for Mount {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.name {
            Some(n) => f.write_str(n),
            None => write!(
                f,
                "roll={},pitch={},yaw={}",
                self.roll_deg, self.pitch_deg, self.yaw_deg
            ),
        }
    }
}

impl std::str::FromStr for Mount {
    type Err = MountError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::parse(s)
    }
}

/// The rotation that applies a residual heading offset `A` (deviation coefficient A, degrees, `δ = magnetic −
/// compass`): the corrected heading is the compass heading plus `A`. A module turned clockwise by `a` reads
/// `a` too much (`A = −a`): this is `Rz(−A)` about the vehicle's down axis, applied after the mount.
pub fn heading_offset_rotation(heading_offset_deg: f64) -> Matrix3<f64> {
    *Rotation3::from_axis_angle(&Vector3::z_axis(), -heading_offset_deg.to_radians()).matrix()
}

/// The named mounts that are whole quarter turns (the 24 rotations of a cube; ArduPilot lists some twice):
/// the first name of each distinct rotation.
pub fn standard_mounts() -> Vec<Mount> {
    let mut out: Vec<Mount> = Vec::new();
    for &(name, _, r, p, y) in &NAMED_MOUNTS {
        if [r, p, y].iter().any(|a| a % 90.0 != 0.0) {
            continue;
        }
        let m = Mount {
            roll_deg: r,
            pitch_deg: p,
            yaw_deg: y,
            name: Some(name),
        };
        if !out
            .iter()
            .any(|o| (o.vehicle_from_module() - m.vehicle_from_module()).norm() < 1e-9)
        {
            out.push(m);
        }
    }
    out
}

/// What the level stops say about the mount: the module's mean "down" (unit, in the axes the readings are
/// in) against the vehicle's `(0, 0, 1)`. When it is off by more than `tolerance_deg`, the standard mount
/// whose down axis is nearest (the one to declare; its yaw is not seen by the down vector, so the candidate
/// with the least yaw is given) and the angle left. `None` when down agrees, or no down is given.
pub fn mount_from_down(down: &Vector3<f64>, tolerance_deg: f64) -> Option<(Mount, f64)> {
    let down = down.try_normalize(1e-12)?;
    let off = down.z.clamp(-1.0, 1.0).acos().to_degrees();
    if !(off > tolerance_deg) {
        return None;
    }
    // The module's down seen in its own axes is Rᵀ·e_z; pick the mount taking it closest to e_z.
    standard_mounts()
        .into_iter()
        .map(|m| {
            let d = m.vehicle_from_module() * down;
            (m, d.z.clamp(-1.0, 1.0).acos().to_degrees())
        })
        .min_by(|a, b| {
            (a.1 + 1e-6 * a.0.yaw_deg.abs()).total_cmp(&(b.1 + 1e-6 * b.0.yaw_deg.abs()))
        })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use nalgebra::Unit;

    /// The angles a name spells out (`Roll90Pitch180Yaw90` → 90, 180, 90), read from the name alone.
    fn angles_of_name(name: &str) -> (f64, f64, f64) {
        let (mut r, mut p, mut y) = (0.0, 0.0, 0.0);
        let mut rest = name;
        while !rest.is_empty() && rest != "None" {
            let (axis, tail) = ["Roll", "Pitch", "Yaw"]
                .iter()
                .find_map(|a| rest.strip_prefix(a).map(|t| (*a, t)))
                .unwrap();
            let digits: String = tail.chars().take_while(char::is_ascii_digit).collect();
            let v: f64 = digits.parse().unwrap();
            match axis {
                "Roll" => r = v,
                "Pitch" => p = v,
                _ => y = v,
            }
            rest = &tail[digits.len()..];
        }
        (r, p, y)
    }

    /// An independent construction: axis-angle rotations about the vehicle's fixed axes, composed in the order
    /// roll, pitch, yaw (each later one on the left).
    fn composed(r: f64, p: f64, y: f64) -> Matrix3<f64> {
        let about = |axis: Unit<Vector3<f64>>, deg: f64| {
            *Rotation3::from_axis_angle(&axis, f64::to_radians(deg)).matrix()
        };
        about(Vector3::z_axis(), y) * about(Vector3::y_axis(), p) * about(Vector3::x_axis(), r)
    }

    #[test]
    fn every_name_is_its_own_composition_of_axis_rotations() {
        for &(name, _, r, p, y) in &NAMED_MOUNTS {
            let (nr, np, ny) = angles_of_name(name);
            assert_eq!(
                (nr, np, ny),
                (r, p, y),
                "{name}: the table disagrees with the name"
            );
            let m = Mount::parse(name).unwrap();
            assert_eq!(m.name, Some(name));
            let d = (m.vehicle_from_module() - composed(nr, np, ny)).norm();
            assert!(d < 1e-12, "{name}: {d}");
            // Orthonormal, right-handed.
            let rm = m.vehicle_from_module();
            assert!((rm.transpose() * rm - Matrix3::identity()).norm() < 1e-12);
            assert!((rm.determinant() - 1.0).abs() < 1e-12);
        }
    }

    /// Known answers transcribed from ArduPilot's `Vector3::rotate` (what each case does to (x, y, z)).
    #[test]
    fn quarter_turns_match_ardupilots_rotate() {
        let v = Vector3::new(1.0, 2.0, 3.0);
        let cases: [(&str, [f64; 3]); 10] = [
            ("Yaw90", [-2.0, 1.0, 3.0]),
            ("Yaw180", [-1.0, -2.0, 3.0]),
            ("Yaw270", [2.0, -1.0, 3.0]),
            ("Roll180", [1.0, -2.0, -3.0]),
            ("Roll180Yaw90", [2.0, 1.0, -3.0]),
            ("Pitch180", [-1.0, 2.0, -3.0]),
            ("Roll180Yaw270", [-2.0, -1.0, -3.0]),
            ("Roll90", [1.0, -3.0, 2.0]),
            ("Pitch90", [3.0, 2.0, -1.0]),
            ("Pitch270", [-3.0, 2.0, 1.0]),
        ];
        for (name, want) in cases {
            let got = Mount::parse(name).unwrap().vehicle_from_module() * v;
            assert!((got - Vector3::from(want)).norm() < 1e-12, "{name}: {got}");
        }
        // Yaw45: (x+y)/√2 … rotated by +45° clockwise seen from above.
        let got = Mount::parse("Yaw45").unwrap().vehicle_from_module() * Vector3::x();
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!((got - Vector3::new(h, h, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn yaw90_puts_the_modules_x_to_the_vehicles_right() {
        let r = Mount::parse("yaw_90").unwrap().vehicle_from_module();
        assert!((r * Vector3::x() - Vector3::y()).norm() < 1e-12);
        // The module's heading is the vehicle's + 90°: a vehicle facing north has the module facing east.
        let f_vehicle = Vector3::new(20.0, 0.0, 40.0);
        let f_module = r.transpose() * f_vehicle;
        let level = Vector3::new(0.0, 0.0, -9.8);
        let h = crate::heading::attitude(&level, &f_module)
            .unwrap()
            .heading_deg;
        assert!((h - 90.0).abs() < 1e-9, "{h}");
    }

    #[test]
    fn the_quarter_turns_are_24_and_a_group() {
        let s = standard_mounts();
        assert_eq!(s.len(), 24);
        for a in &s {
            for b in &s {
                let p = a.vehicle_from_module() * b.vehicle_from_module();
                assert!(
                    s.iter()
                        .any(|c| (c.vehicle_from_module() - p).norm() < 1e-9),
                    "{a} · {b}"
                );
            }
        }
    }

    #[test]
    fn custom_mounts_parse_and_refuse() {
        let m = Mount::parse("roll=1.5, yaw=-4").unwrap();
        assert_eq!(
            (m.roll_deg, m.pitch_deg, m.yaw_deg, m.name),
            (1.5, 0.0, -4.0, None)
        );
        assert_eq!(Mount::parse(&m.to_string()).unwrap(), m);
        assert_eq!(
            Mount::parse("ROTATION_ROLL_180_YAW_90").unwrap().name,
            Some("Roll180Yaw90")
        );
        for bad in ["Yaw91", "roll=x", "spin=3", "yaw=inf"] {
            let e = Mount::parse(bad).unwrap_err();
            assert!(!e.to_string().is_empty(), "{bad}");
        }
    }

    #[test]
    fn the_heading_offset_adds_to_the_compass_heading() {
        let f = Vector3::new(20.0, 0.0, 40.0);
        let level = Vector3::new(0.0, 0.0, -9.8);
        let h = crate::heading::attitude(&level, &(heading_offset_rotation(3.0) * f))
            .unwrap()
            .heading_deg;
        assert!((h - 3.0).abs() < 1e-9, "{h}");
    }

    #[test]
    fn a_down_off_by_a_quarter_turn_names_the_mount() {
        // Level stops (here pitched 2° by the road) see the vehicle's down as Rᵀ·e_z in module axes.
        for m in standard_mounts() {
            let down_module = m.vehicle_from_module().transpose() * Vector3::z();
            let tilt = composed(0.0, 2.0, 0.0) * down_module;
            match mount_from_down(&tilt, 10.0) {
                None => assert!(m.vehicle_from_module()[(2, 2)] > 0.99, "{m}"),
                Some((fit, left)) => {
                    assert!(left < 3.0, "{m}: {fit} leaves {left}°");
                    let d = fit.vehicle_from_module() * down_module;
                    assert!((d - Vector3::z()).norm() < 1e-9, "{m} → {fit}");
                }
            }
        }
    }
}
