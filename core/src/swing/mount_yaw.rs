//! The mount's yaw from the drive itself: the stops' down cannot tell a module turned about the vertical (a
//! `Yaw90` mount declared `None`), the drive's turns can. A land vehicle's lateral specific force is its speed
//! times its yaw rate (`a_y = v·ω`, body x forward, y right, z down: turning right while driving forward pushes
//! the accelerometer's +y), its longitudinal one is not correlated with the yaw rate (braking before a bend and
//! accelerating out of it are the same for left and right bends). So the horizontal axis of the mounted frame
//! along which the specific force follows the yaw rate is the vehicle's lateral axis, and its sign (forward
//! driving dominates) tells right from left: `b = Σ f·ω / Σ ω²` points to the vehicle's right, `|b|` is the
//! ω²-weighted mean forward speed (m/s). The regression alone leaves up to 11° (truth-model drives of 300 s, a
//! handful of bends): the braking into a bend and the accelerating out of it follow ω within each bend. So the
//! axis is taken across the one along which the straights' specific force varies (accelerating and braking,
//! the principal axis of its scatter where |ω| < 1°/s), and only its sign from `b`; its 1σ is the jackknife's
//! over 30 s pieces of the drive (left out one at a time). On seeds 1-8 (looked at): within 3.4° of the truth,
//! every error within 2.2σ.
//!
//! The yaw rate is the field's: the heading of the horizontal field in the mounted frame, which a turn of the
//! module about the vertical does not change. Only the drive's horizontal plane is used (a land vehicle is level
//! within a few degrees; its slopes' gravity is taken out as a slow baseline).

use compassd_model::calibrate::Corrector;
use compassd_model::mount::{Mount, NAMED_MOUNTS};
use compassd_model::pose::Sample;
use nalgebra::{Matrix3, Rotation3, Vector2, Vector3};

/// Length of the blocks the drive is averaged over, s.
const BLOCK_S: f64 = 0.5;
/// Half-length of the baseline (slopes, bias) taken out of the horizontal specific force, blocks.
const BASELINE_BLOCKS: usize = 30;
/// Length of the clusters whose residuals are taken as correlated within, blocks (30 s: a bend with its braking before and its accelerating after).
const CLUSTER_BLOCKS: usize = 60;
/// A block turns when its yaw rate is above this, °/s.
const TURNING_DEG_S: f64 = 3.0;
/// A block is straight when its yaw rate is below this, °/s.
const STRAIGHT_DEG_S: f64 = 1.0;
/// Least turning (the sum of the turns' angles) for the drive to tell the mount's yaw, degrees.
pub const MIN_TURNED_DEG: f64 = 180.0;
/// Largest 1σ of the lateral axis's direction for the drive to tell the mount's yaw, degrees.
pub const MAX_SIGMA_DEG: f64 = 10.0;
/// A declared mount is off when the drive's yaw is beyond this (the heading offset A's learning accepts ±20°).
pub const MAX_YAW_OFF_DEG: f64 = 20.0;

/// What the drive says of the mount's yaw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MountYaw {
    /// The yaw to add to the declared mount (about the vehicle's down) for its y axis to be the vehicle's
    /// right, degrees in (−180, 180].
    pub yaw_off_deg: f64,
    /// Its 1σ, degrees.
    pub sigma_deg: f64,
    /// The drive's turning: the sum of the turns' angles, degrees.
    pub turned_deg: f64,
    /// The yaw-rate-weighted mean forward speed the turns imply, m/s.
    pub speed_mps: f64,
}

impl MountYaw {
    /// Enough turning and a direction known to [`MAX_SIGMA_DEG`].
    pub fn tells(&self) -> bool {
        self.turned_deg >= MIN_TURNED_DEG && self.sigma_deg <= MAX_SIGMA_DEG && self.speed_mps > 0.5
    }

    /// The declared mount is off: beyond [`MAX_YAW_OFF_DEG`] by more than 3σ.
    pub fn off(&self) -> bool {
        self.tells() && self.yaw_off_deg.abs() - 3.0 * self.sigma_deg > MAX_YAW_OFF_DEG
    }
}

/// The mount's yaw from a drive: `corrector` maps raw readings to the declared mount's frame (the module layer,
/// the mount, and the installation's iron when known).
pub fn mount_yaw_from_drive(corrector: &Corrector, drive: &[Sample]) -> MountYaw {
    let blocks = blocks(corrector, drive);
    // The yaw rate at each block from its neighbours' headings (°/s → rad/s), and the horizontal specific force
    // less its slow baseline.
    let n = blocks.len();
    let mut rows: Vec<(usize, f64, Vector2<f64>)> = Vec::with_capacity(n);
    for k in 1..n.saturating_sub(1) {
        let (prev, next) = (&blocks[k - 1], &blocks[k + 1]);
        let dt = next.t_s - prev.t_s;
        // A gap in the recording: no rate across it.
        if !(dt > 0.0 && dt < 4.0 * BLOCK_S) {
            continue;
        }
        let omega = (next.heading_rad - prev.heading_rad) / dt;
        let lo = k.saturating_sub(BASELINE_BLOCKS);
        let hi = (k + BASELINE_BLOCKS + 1).min(n);
        let baseline =
            blocks[lo..hi].iter().map(|b| b.force).sum::<Vector2<f64>>() / (hi - lo) as f64;
        rows.push((k, omega, blocks[k].force - baseline));
    }
    let turned_deg: f64 = rows
        .iter()
        .map(|&(_, w, _)| w.abs().to_degrees())
        .filter(|w| *w > TURNING_DEG_S)
        .map(|w| w * BLOCK_S)
        .sum();
    let all = lateral_axis(rows.iter());
    // Jackknife over 30 s clusters (a bend with its braking before and its accelerating after is one piece of
    // evidence): leave each out, the spread of the direction is its 1σ.
    let clusters = rows.last().map_or(0, |r| r.0 / CLUSTER_BLOCKS + 1);
    let mut leave_out = Vec::new();
    for c in 0..clusters {
        let rest = rows.iter().filter(|r| r.0 / CLUSTER_BLOCKS != c);
        if rows.iter().any(|r| r.0 / CLUSTER_BLOCKS == c) {
            if let Some((theta, _)) = lateral_axis(rest) {
                leave_out.push(theta);
            }
        }
    }
    let (yaw_off_deg, sigma_deg, speed) = match all {
        Some((theta, speed)) if leave_out.len() >= 3 => {
            let g = leave_out.len() as f64;
            let var = leave_out
                .iter()
                .map(|t| wrap_rad(t - theta).powi(2))
                .sum::<f64>()
                * (g - 1.0)
                / g;
            (
                wrap_deg(90.0 - theta.to_degrees()),
                var.sqrt().min(std::f64::consts::PI).to_degrees(),
                speed,
            )
        }
        Some((theta, speed)) => (wrap_deg(90.0 - theta.to_degrees()), 180.0, speed),
        None => (0.0, 180.0, 0.0),
    };
    MountYaw {
        yaw_off_deg,
        sigma_deg,
        turned_deg,
        speed_mps: speed,
    }
}

/// The direction of the vehicle's right in the mounted frame (rad, from x towards y) and the ω²-weighted mean
/// speed, from rows `(block, ω rad/s, horizontal specific force less its baseline)`: the axis is across the
/// one the straights' specific force varies along (accelerating and braking), its sign the regression's on ω.
fn lateral_axis<'a>(
    rows: impl Iterator<Item = &'a (usize, f64, Vector2<f64>)>,
) -> Option<(f64, f64)> {
    let (mut sww, mut swf) = (0.0, Vector2::<f64>::zeros());
    let mut straight = nalgebra::Matrix2::<f64>::zeros();
    for &(_, w, f) in rows {
        sww += w * w;
        swf += f * w;
        if w.abs().to_degrees() < STRAIGHT_DEG_S {
            straight += f * f.transpose();
        }
    }
    if sww <= 0.0 {
        return None;
    }
    let b = swf / sww;
    let eig = straight.symmetric_eigen();
    let k = if eig.eigenvalues[0] >= eig.eigenvalues[1] {
        0
    } else {
        1
    };
    let along = eig.eigenvectors.column(k).into_owned();
    let mut across = Vector2::new(-along.y, along.x);
    if across.dot(&b) < 0.0 {
        across = -across;
    }
    Some((across.y.atan2(across.x), b.dot(&across)))
}

/// The declared mount turned by `yaw_deg` about the vehicle's down: a named mount when one is within 10°, else
/// custom angles to a degree (the advice a user types).
pub fn mount_turned(declared: &Mount, yaw_deg: f64) -> Mount {
    let turn = |deg: f64| -> Matrix3<f64> {
        *Rotation3::from_axis_angle(&Vector3::z_axis(), deg.to_radians()).matrix()
    };
    let rounded = (yaw_deg / 45.0).round() * 45.0;
    let deg = if (yaw_deg - rounded).abs() <= 10.0 {
        rounded
    } else {
        yaw_deg.round()
    };
    let r = turn(deg) * declared.vehicle_from_module();
    for &(name, ..) in &NAMED_MOUNTS {
        if let Ok(m) = Mount::parse(name) {
            if (m.vehicle_from_module() - r).norm() < 1e-6 {
                return m;
            }
        }
    }
    let (roll, pitch, yaw) = Rotation3::from_matrix(&r).euler_angles();
    let whole = |v: f64| v.to_degrees().round() + 0.0;
    Mount::custom(whole(roll), whole(pitch), whole(yaw)).unwrap_or(*declared)
}

/// The drive turned the declared mount's frame off the vehicle's: refused naming the mount that fits.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error(
    "the drive (its turns, accelerating and braking) puts the vehicle's forward axis {:.0}° ± {:.0}° (1σ, over \
     {:.0}° of turning) about the vertical from the mount {declared}'s: the module is not mounted as declared (the stops' down cannot \
     tell a turn about the vertical); nothing was written: check the module's x arrow and give --mount {fits}",
    .found.yaw_off_deg, .found.sigma_deg, .found.turned_deg
)]
pub struct MountYawMismatch {
    /// The mount declared.
    pub declared: Mount,
    /// What the drive says.
    pub found: MountYaw,
    /// The mount that fits.
    pub fits: Mount,
}

/// What a drive that cannot tell the mount's yaw says: plainly that it was not checked, what a wrong one does,
/// and what checks it (the stops' down cannot: a turn about the vertical leaves it where it is).
pub fn cannot_tell_note(found: &MountYaw) -> String {
    format!(
        "warning: the mount's yaw was NOT checked (the module turned about the vertical, e.g. Yaw90 declared None, \
         cannot be told from these stops): {:.0}° of turning (at least {MIN_TURNED_DEG:.0}° needed), the forward \
         axis's 1σ {:.0}° (at most {MAX_SIGMA_DEG:.0}°); if the module's x arrow does not point where the declared \
         mount has it (forward for None, to the right for Yaw90) the heading is off by the turn (90° for a Yaw90): check the arrow and give --mount, or swing again with --gnss FILE \
         (the course checks it) or a drive with accelerating and braking on straights",
        found.turned_deg, found.sigma_deg
    )
}

/// Checks the declared mount's yaw against the drive: `Err` when it is off, `Ok(Some(note))` when the drive
/// cannot tell, `Ok(None)` when it fits.
pub fn check_mount_yaw(
    corrector: &Corrector,
    drive: &[Sample],
    declared: &Mount,
) -> Result<Option<String>, MountYawMismatch> {
    let found = mount_yaw_from_drive(corrector, drive);
    if !found.tells() {
        return Ok(Some(cannot_tell_note(&found)));
    }
    if found.off() {
        return Err(MountYawMismatch {
            declared: *declared,
            found,
            fits: mount_turned(declared, found.yaw_off_deg),
        });
    }
    Ok(None)
}

struct Block {
    t_s: f64,
    /// The horizontal field's heading, unwrapped, rad.
    heading_rad: f64,
    /// The mean horizontal specific force, m/s².
    force: Vector2<f64>,
}

/// The drive averaged over [`BLOCK_S`] blocks in the mounted frame.
fn blocks(corrector: &Corrector, drive: &[Sample]) -> Vec<Block> {
    let mut out: Vec<Block> = Vec::new();
    let mut acc: Option<(f64, f64, usize, f64, Vector2<f64>)> = None;
    let mut last_heading: Option<f64> = None;
    let mut unwrapped = 0.0;
    let flush = |acc: &mut Option<(f64, f64, usize, f64, Vector2<f64>)>, out: &mut Vec<Block>| {
        if let Some((_, sum_t, count, sum_h, sum_f)) = acc.take() {
            let c = count as f64;
            out.push(Block {
                t_s: sum_t / c,
                heading_rad: sum_h / c,
                force: sum_f / c,
            });
        }
    };
    for s in drive {
        let f = corrector.accel(&s.accel);
        let m = corrector.mag(&s.mag);
        if !(f.iter().all(|v| v.is_finite()) && m.iter().all(|v| v.is_finite())) {
            continue;
        }
        // Heading of the horizontal field, east of the x axis (z down): ψ = atan2(−m_y, m_x).
        let h = (-m.y).atan2(m.x);
        unwrapped += last_heading.map_or(h, |l| wrap_rad(h - l));
        last_heading = Some(h);
        if let Some((start, ..)) = acc {
            if s.t_s - start >= BLOCK_S || s.t_s < start {
                flush(&mut acc, &mut out);
            }
        }
        let a = acc.get_or_insert((s.t_s, 0.0, 0, 0.0, Vector2::zeros()));
        a.1 += s.t_s;
        a.2 += 1;
        a.3 += unwrapped;
        a.4 += Vector2::new(f.x, f.y);
    }
    flush(&mut acc, &mut out);
    out
}

fn wrap_rad(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

fn wrap_deg(a: f64) -> f64 {
    let w = (a + 180.0).rem_euclid(360.0) - 180.0;
    if w <= -180.0 {
        w + 360.0
    } else {
        w
    }
}

#[cfg(test)]
mod tests;
