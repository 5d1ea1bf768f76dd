//! The travelling vehicle's GNSS receiver as NMEA 0183 on a second pty (`compassd simulate --gnss-link`):
//! RMC, GGA and VTG per fix at the scenario's `[travel.gnss]` rate, checksummed, talker `GP`.
//!
//! Fix `k` is stamped device time `t_k = k / rate_hz` and sent when the device clock reaches `t_k`; it
//! carries the velocity (plus `noise_mps` per NED axis) and the position of device time `t_k − offset_s`, of
//! the antenna (`[travel] antenna_m` from the vehicle's reference point; the reference point by default).
//! Its UTC time is the UTC at the simulator's start plus `t_k` (device seconds, so at `--speed 1` it is the
//! wall clock's). The position moves with the trajectory from `start_lat_deg`/`start_lon_deg` (a sphere of
//! 6371 km: metres to degrees), the GGA altitude is `start_alt_m` minus the down position (to 1 mm, so that
//! gpsd's climb, which it derives from the altitude, follows the vertical speed), speed over ground in knots
//! and km/h to 0.001, track true (magnetic + the module's declination) to 0.01°, empty below 0.5 m/s.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use compassd_truth::drive::{fix_from_state, gnss_noise, GnssSettings};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_util::sync::CancellationToken;

use crate::pty::open_pty_pair;
use crate::scenario::Scenario;
use crate::travel::TravelSource;
use crate::SimError;

/// Mean Earth radius for metres → degrees, m.
const EARTH_RADIUS_M: f64 = 6_371_000.0;
/// Metres per second in a knot.
const MPS_PER_KNOT: f64 = 1852.0 / 3600.0;

/// The NMEA generator: fixes of a scenario's travelling vehicle.
#[derive(Debug, Clone)]
pub struct GnssLink {
    source: TravelSource,
    settings: GnssSettings,
    declination_deg: f64,
    rng: ChaCha8Rng,
    k: u64,
}

impl GnssLink {
    /// The receiver of `scenario`'s `[travel]` (`None` without one); `seed` is the simulator's.
    pub fn new(scenario: &Scenario, seed: u64) -> Option<Self> {
        let source = TravelSource::new(scenario, seed)?;
        Some(Self {
            settings: source.spec().gnss,
            declination_deg: scenario.truth_module().environment.declination_deg,
            source,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x6e55_f1c5_6e55_f1c5),
            k: 0,
        })
    }

    /// Device time of the next fix, s.
    pub fn next_stamp_s(&self) -> f64 {
        self.k as f64 / self.settings.rate_hz
    }

    /// The next fix's sentences (RMC, GGA, VTG, each ending in CR LF), its UTC `utc_start_s` + stamp (Unix
    /// seconds of the simulator's device time 0).
    pub fn next_sentences(&mut self, utc_start_s: f64) -> String {
        let stamp = self.next_stamp_s();
        self.k += 1;
        let state = self.source.antenna_state_at(stamp - self.settings.offset_s);
        let noise = gnss_noise(&mut self.rng, self.settings.noise_mps);
        let fix = fix_from_state(&state, stamp, &noise, self.declination_deg);
        let spec = *self.source.spec();
        let p = state.position_ned_m;
        let lat = spec.start_lat_deg + (p.x / EARTH_RADIUS_M).to_degrees();
        let lon = spec.start_lon_deg
            + (p.y / (EARTH_RADIUS_M * spec.start_lat_deg.to_radians().cos())).to_degrees();
        let alt = spec.start_alt_m - p.z;
        nmea_sentences(
            utc_start_s + stamp,
            lat,
            lon,
            alt,
            fix.speed_mps,
            fix.track_deg,
        )
    }
}

/// RMC, GGA and VTG for one fix: UTC `unix_s`, position (degrees, metres), speed over ground m/s, track true
/// (`None`: empty fields).
pub fn nmea_sentences(
    unix_s: f64,
    lat_deg: f64,
    lon_deg: f64,
    alt_m: f64,
    speed_mps: f64,
    track_deg: Option<f64>,
) -> String {
    // Centiseconds, rounded once, so the time fields never read 60 s.
    let cs = (unix_s * 100.0).round().max(0.0) as u64;
    let (days, day_cs) = (cs / 8_640_000, cs % 8_640_000);
    let (y, m, d) = civil_from_days(days as i64);
    let time = format!(
        "{:02}{:02}{:02}.{:02}",
        day_cs / 360_000,
        day_cs / 6000 % 60,
        day_cs / 100 % 60,
        day_cs % 100
    );
    let date = format!("{d:02}{m:02}{:02}", y.rem_euclid(100));
    let angle = |v: f64, width: usize, pos: char, neg: char| {
        let a = v.abs();
        let mut deg = a.floor();
        let mut min = (a - deg) * 60.0;
        if min >= 59.999_999_5 {
            deg += 1.0;
            min = 0.0;
        }
        (
            format!("{:0width$}{:09.6}", deg as u32, min, width = width),
            if v < 0.0 { neg } else { pos },
        )
    };
    let (lat, ns) = angle(lat_deg, 2, 'N', 'S');
    let (lon, ew) = angle(lon_deg, 3, 'E', 'W');
    let knots = speed_mps / MPS_PER_KNOT;
    let track = track_deg.map(|t| format!("{t:.2}")).unwrap_or_default();
    let bodies = [
        format!("GPRMC,{time},A,{lat},{ns},{lon},{ew},{knots:.3},{track},{date},,,A"),
        format!("GPGGA,{time},{lat},{ns},{lon},{ew},1,12,0.8,{alt_m:.3},M,0.0,M,,"),
        format!("GPVTG,{track},T,,M,{knots:.3},N,{:.3},K,A", speed_mps * 3.6),
    ];
    bodies
        .iter()
        .map(|b| format!("${b}*{:02X}\r\n", checksum(b)))
        .collect()
}

/// XOR of the bytes between `$` and `*`.
fn checksum(body: &str) -> u8 {
    body.bytes().fold(0, |c, b| c ^ b)
}

/// Year, month, day of a day count since 1970-01-01 (H. Hinnant's `civil_from_days`).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

/// Runs the GNSS link of `scenario` on a new pty with a symlink at `link` until `shutdown`: fixes at the
/// device clock (`speed` × wall time from now, which is when the simulator starts too, to within a few ms).
pub async fn run_gnss_link(
    scenario: &Scenario,
    seed: u64,
    speed: f64,
    link: &Path,
    shutdown: CancellationToken,
) -> Result<(), SimError> {
    let utc_start_s = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64());
    run_gnss_link_from(scenario, seed, speed, link, utc_start_s, shutdown).await
}

/// [`run_gnss_link`] with the UTC of device time 0 given (Unix seconds): a test knows which fix is which.
pub async fn run_gnss_link_from(
    scenario: &Scenario,
    seed: u64,
    speed: f64,
    link: &Path,
    utc_start_s: f64,
    shutdown: CancellationToken,
) -> Result<(), SimError> {
    let epoch = Instant::now();
    run_gnss_link_at(scenario, seed, speed, link, (epoch, utc_start_s), shutdown).await
}

/// [`run_gnss_link`] on a given clock: device time 0 is `epoch` (monotonic) and `utc_start_s` (Unix
/// seconds), as a simulator's [`crate::SimHandle::epoch`] gives them, so that every fix is sent and stamped
/// exactly on that simulator's device clock (started apart, the two clocks differ by the scheduling of the
/// two tasks: tens of ms, a different time error in each run).
pub async fn run_gnss_link_at(
    scenario: &Scenario,
    seed: u64,
    speed: f64,
    link: &Path,
    (epoch, utc_start_s): (Instant, f64),
    shutdown: CancellationToken,
) -> Result<(), SimError> {
    crate::pty::check_speed(speed)?;
    let mut gnss = GnssLink::new(scenario, seed).ok_or(SimError::NoTravel)?;
    let pair = open_pty_pair()?;
    replace_symlink(link, &pair.host_path)?;
    let (mut rx, mut tx) = tokio::io::split(pair.device);
    let _keepalive = pair.keepalive;
    let mut discard = [0u8; 256];
    let result = loop {
        let due = epoch + Duration::from_secs_f64(gnss.next_stamp_s() / speed);
        tokio::select! {
            () = shutdown.cancelled() => break Ok(()),
            // A host may write (probes); read and drop it so its writes never block.
            r = rx.read(&mut discard) => {
                if let Err(e) = r {
                    break Err(SimError::Io(e));
                }
            }
            () = tokio::time::sleep_until(due.into()) => {
                let text = gnss.next_sentences(utc_start_s);
                // A host that does not read loses fixes rather than stalling the link.
                let written =
                    tokio::time::timeout(Duration::from_millis(200), tx.write_all(text.as_bytes()))
                        .await;
                if let Ok(Err(e)) = written {
                    break Err(SimError::Io(e));
                }
            }
        }
    };
    if std::fs::symlink_metadata(link).is_ok_and(|m| m.file_type().is_symlink()) {
        let _ = std::fs::remove_file(link);
    }
    result
}

/// Points `link` at `target`, replacing a symlink there but nothing else.
fn replace_symlink(link: &Path, target: &Path) -> Result<(), SimError> {
    let err = |source| SimError::Symlink {
        path: PathBuf::from(link),
        source,
    };
    match std::fs::symlink_metadata(link) {
        Ok(m) if m.file_type().is_symlink() => std::fs::remove_file(link).map_err(err)?,
        Ok(_) => return Err(SimError::SymlinkOccupied(link.to_path_buf())),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
        Err(e) => return Err(err(e)),
    }
    std::os::unix::fs::symlink(target, link).map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sentences_are_checksummed_and_carry_time_position_and_velocity() {
        // 2026-12-19 00:30:05.20 UTC.
        let t = 1_797_640_205.2;
        let s = nmea_sentences(t, 52.37, -4.9, 12.5, 10.0, Some(271.5));
        let lines: Vec<&str> = s.split("\r\n").filter(|l| !l.is_empty()).collect();
        assert_eq!(lines.len(), 3);
        for l in &lines {
            let (body, cs) = l[1..].split_once('*').unwrap_or(("", ""));
            assert_eq!(format!("{:02X}", checksum(body)), cs, "{l}");
        }
        assert!(
            lines[0].starts_with(
                "$GPRMC,003005.20,A,5222.200000,N,00454.000000,W,19.438,271.50,191226,,,A*"
            ),
            "{}",
            lines[0]
        );
        assert!(lines[1].contains(",1,12,0.8,12.500,M,"), "{}", lines[1]);
        assert!(
            lines[2].starts_with("$GPVTG,271.50,T,,M,19.438,N,36.000,K,A*"),
            "{}",
            lines[2]
        );
        let slow = nmea_sentences(t, 52.37, 4.9, 0.0, 0.1, None);
        assert!(slow.contains(",0.194,,191226,"), "{slow}");
    }

    #[test]
    fn the_calendar_is_right() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(19_723), (2024, 1, 1));
        assert_eq!(civil_from_days(19_782), (2024, 2, 29));
    }
}
