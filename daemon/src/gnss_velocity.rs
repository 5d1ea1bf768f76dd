//! The vehicle's velocity from a running gpsd, for the attitude estimator (`compassd_model::attitude`).
//!
//! gpsd's `TPV` carries `time` (the fix's validity time, RFC 3339 UTC), `speed` (m/s), `track` (degrees true,
//! absent when slow) and `climb` (m/s) with `mode ≥ 2`. The parsing and [`ClockMap`] are pure and
//! compassd-core's (`compassd_core::gpsd_json`); [`follow_velocity`] is the thin client (its own connection to gpsd, reconnecting with a back-off of 1 s doubling to 30 s).
//! The service puts a fix on the module's clock by the offset between that clock and the host's (see
//! [`ClockMap`]); what that leaves (the USB and gpsd's latency) is the constant offset the estimator
//! estimates.

use std::net::SocketAddr;
use std::time::Duration;

use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

pub use compassd_core::gpsd_json::{parse_tpv_velocity, ClockMap, VelocityFix};

/// Follows gpsd's velocity fixes until `shutdown`; the latest is in the receiver.
pub fn follow_velocity(
    addr: SocketAddr,
    shutdown: CancellationToken,
) -> watch::Receiver<Option<VelocityFix>> {
    let (tx, rx) = watch::channel(None);
    tokio::spawn(async move {
        let mut delay = Duration::from_secs(1);
        loop {
            let result = tokio::select! {
                () = shutdown.cancelled() => return,
                r = session(addr, &tx) => r,
            };
            if tx.is_closed() {
                return;
            }
            if let Err(e) = result {
                tracing::debug!(%addr, error = %e, "gpsd velocity: not reachable, retrying");
            }
            tokio::select! {
                () = shutdown.cancelled() => return,
                () = tokio::time::sleep(delay) => {}
            }
            delay = (delay * 2).min(Duration::from_secs(30));
        }
    });
    rx
}

async fn session(addr: SocketAddr, tx: &watch::Sender<Option<VelocityFix>>) -> std::io::Result<()> {
    let mut stream = TcpStream::connect(addr).await?;
    stream.write_all(crate::gpsd::WATCH_REQUEST).await?;
    let mut lines = BufReader::new(stream).lines();
    while let Some(line) = lines.next_line().await? {
        if let Some(fix) = parse_tpv_velocity(&line) {
            if tx.send(Some(fix)).is_err() {
                return Ok(());
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use std::time::SystemTime;

    #[test]
    fn tpv_velocity_with_and_without_track() {
        let moving = r#"{"class":"TPV","mode":3,"time":"2026-12-18T10:00:00.200Z","lat":52.0,"lon":4.0,"speed":12.5,"track":271.3,"climb":-0.2}"#;
        let f = parse_tpv_velocity(moving).unwrap();
        assert_eq!(f.speed_mps, 12.5);
        assert_eq!(f.track_deg, Some(271.3));
        assert_eq!(f.climb_mps, Some(-0.2));
        let stopped = r#"{"class":"TPV","mode":2,"time":"2026-12-18T10:00:00.400Z","speed":0.0}"#;
        let f = parse_tpv_velocity(stopped).unwrap();
        assert_eq!(f.track_deg, None);
        assert!(parse_tpv_velocity(
            r#"{"class":"TPV","mode":1,"time":"2026-12-18T10:00:00Z","speed":1.0}"#
        )
        .is_none());
        assert!(parse_tpv_velocity(r#"{"class":"TPV","mode":3,"speed":1.0}"#).is_none());
    }

    #[test]
    fn fixes_go_onto_the_device_clock() {
        let mut map = ClockMap::default();
        let t0 = SystemTime::UNIX_EPOCH + Duration::from_secs(1_800_000_000);
        // The device clock starts at 5 s; samples arrive 2-10 ms late.
        for (i, late_ms) in [(0u64, 10u64), (1, 2), (2, 7)] {
            map.sample(
                5.0 + i as f64 * 0.01,
                t0 + Duration::from_millis(i * 10 + late_ms),
            );
        }
        let fix = VelocityFix {
            time: t0 + Duration::from_millis(500),
            speed_mps: 3.0,
            track_deg: Some(10.0),
            climb_mps: None,
        };
        let g = map.to_device(&fix).unwrap();
        // The least-delayed sample (2 ms) sets the offset; the drift over 20 ms is 20 µs.
        assert!((g.t_s - 5.498).abs() < 1e-4, "{}", g.t_s);
    }
}
