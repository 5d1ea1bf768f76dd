//! The vehicle's position from a running gpsd, for the World Magnetic Model's declination and field.
//!
//! gpsd's JSON protocol: after `?WATCH={"enable":true,"json":true}` on its TCP port, it sends one JSON object
//! per line; `TPV` objects carry `mode` (2 = 2-D fix, 3 = 3-D fix), `lat`, `lon` and `altHAE` (or `alt`).
//! Only fixes with `mode ≥ 2` are used. The parsing and the decision to recompute the model are pure and
//! compassd-core's (`compassd_core::gpsd_json`); [`watch_gpsd`] is the thin async client around them.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

pub use compassd_core::gpsd_json::{
    distance_km, parse_tpv, position_note, ConfiguredPlace, FieldHere, Fix, PositionState,
    PositionTracker, DEFAULT_GPSD, WATCH_REQUEST,
};

/// Streams fixes from gpsd at `addr` into `tx` until `shutdown`, reconnecting with a back-off of 1 s doubling
/// to 30 s. A lost connection is logged once per outage, not at every retry.
pub async fn watch_gpsd(
    addr: SocketAddr,
    tx: watch::Sender<Option<Fix>>,
    shutdown: CancellationToken,
) {
    let mut delay = Duration::from_secs(1);
    let mut reported = false;
    loop {
        let result = tokio::select! {
            () = shutdown.cancelled() => return,
            r = session(addr, &tx) => r,
        };
        match result {
            Ok(()) => {
                delay = Duration::from_secs(1);
                if !reported {
                    tracing::warn!(%addr, "gpsd closed the connection; keeping the last position");
                    reported = true;
                }
            }
            Err(e) => {
                if !reported {
                    tracing::warn!(%addr, error = %e, retry_in_s = delay.as_secs(), "gpsd is not reachable; keeping the last position and retrying");
                    reported = true;
                }
            }
        }
        tokio::select! {
            () = shutdown.cancelled() => return,
            () = tokio::time::sleep(delay) => {}
        }
        delay = (delay * 2).min(Duration::from_secs(30));
    }
}

/// Follows gpsd at `addr` and keeps the World Magnetic Model's field at the vehicle's position in the returned
/// channel, starting from `start` (the configured position, if any) until the first fix. When gpsd goes
/// away the last value stays (and the watcher says so once).
pub fn follow_position(
    addr: SocketAddr,
    start: Option<Fix>,
    shutdown: CancellationToken,
) -> watch::Receiver<Option<FieldHere>> {
    let model = |fix: Fix| {
        compassd_model::geo::local_field(
            fix.latitude_deg,
            fix.longitude_deg,
            fix.altitude_m,
            compassd_core::calsetup::today(),
        )
        .ok()
        .map(|w| FieldHere {
            fix,
            declination_deg: w.declination_deg,
            field_ut: w.intensity_ut,
            dip_deg: w.inclination_deg,
            position_lost: false,
        })
    };
    let (field_tx, field_rx) = watch::channel(start.and_then(model).map(|h| FieldHere {
        // Configured, not measured: the status says so until gpsd gives a fix.
        position_lost: true,
        ..h
    }));
    let (fix_tx, mut fix_rx) = watch::channel(None);
    tokio::spawn(watch_gpsd(addr, fix_tx, shutdown.clone()));
    tokio::spawn(async move {
        let stale_after = Duration::from_secs(10);
        let mut tracker = PositionTracker::new(5.0, stale_after);
        // The position's freshness is checked on a tick as well: a gpsd that goes silent sends nothing.
        let mut tick = tokio::time::interval(stale_after / 2);
        let mut lost = false;
        loop {
            tokio::select! {
                () = shutdown.cancelled() => return,
                _ = tick.tick() => {
                    if let PositionState::Stale { fix, age_s } = tracker.state(Instant::now()) {
                        if !lost {
                            lost = true;
                            tracing::warn!(
                                last_latitude_deg = fix.latitude_deg,
                                last_longitude_deg = fix.longitude_deg,
                                age_s,
                                "position from gpsd lost: keeping the last one for declination and field"
                            );
                            field_tx.send_modify(|h| {
                                if let Some(h) = h.as_mut() {
                                    h.position_lost = true;
                                }
                            });
                        }
                    }
                    continue;
                }
                r = fix_rx.changed() => if r.is_err() { return },
            }
            let Some(fix) = *fix_rx.borrow_and_update() else {
                continue;
            };
            let recompute = tracker.update(fix, Instant::now());
            if lost {
                lost = false;
                tracing::info!("position from gpsd back");
            }
            match recompute.and_then(model) {
                Some(here) => {
                    tracing::info!(
                        latitude_deg = fix.latitude_deg,
                        longitude_deg = fix.longitude_deg,
                        declination_deg = here.declination_deg,
                        "magnetic model recomputed for the position from gpsd"
                    );
                    let _ = field_tx.send(Some(here));
                }
                None => {
                    field_tx.send_if_modified(|h| match h.as_mut() {
                        Some(h) if h.position_lost => {
                            h.position_lost = false;
                            true
                        }
                        _ => false,
                    });
                }
            }
        }
    });
    field_rx
}

async fn session(addr: SocketAddr, tx: &watch::Sender<Option<Fix>>) -> std::io::Result<()> {
    let mut stream = TcpStream::connect(addr).await?;
    stream.write_all(WATCH_REQUEST).await?;
    let mut lines = BufReader::new(stream).lines();
    let mut first = true;
    while let Some(line) = lines.next_line().await? {
        if let Some(fix) = parse_tpv(&line) {
            if first {
                tracing::info!(
                    %addr,
                    latitude_deg = fix.latitude_deg,
                    longitude_deg = fix.longitude_deg,
                    "position from gpsd"
                );
                first = false;
            }
            // A receiver gone (the service stopping) ends the session.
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

    /// A gpsd that sends one fix and then goes silent (the receiver lost the sky): the field stays that of the
    /// last fix, and is marked lost after the staleness limit (10 s), which the status line then says.
    #[tokio::test]
    async fn a_silent_gpsd_keeps_the_last_position_and_says_it_is_lost() {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let server = tokio::spawn(async move {
            let (mut s, _) = listener.accept().await.unwrap();
            let mut buf = [0u8; 64];
            let _ = s.read(&mut buf).await;
            s.write_all(
                b"{\"class\":\"TPV\",\"mode\":3,\"lat\":52.37,\"lon\":4.9,\"altHAE\":0.0}\n",
            )
            .await
            .unwrap();
            // Silent from now on, connection open.
            tokio::time::sleep(Duration::from_secs(60)).await;
        });
        let shutdown = CancellationToken::new();
        let mut rx = follow_position(addr, None, shutdown.clone());
        assert!(
            position_note(rx.borrow().as_ref(), ConfiguredPlace::default()).is_some(),
            "no fix yet"
        );
        let fresh = tokio::time::timeout(Duration::from_secs(5), rx.wait_for(|h| h.is_some()))
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        assert!(!fresh.position_lost);
        assert!(position_note(Some(&fresh), ConfiguredPlace::default()).is_none());
        let lost = tokio::time::timeout(
            Duration::from_secs(20),
            rx.wait_for(|h| h.is_some_and(|h| h.position_lost)),
        )
        .await
        .unwrap()
        .unwrap()
        .unwrap();
        assert_eq!(
            lost.declination_deg, fresh.declination_deg,
            "the last position is kept"
        );
        let note = position_note(Some(&lost), ConfiguredPlace::default()).unwrap();
        assert!(note.contains("52.3700"), "{note}");
        shutdown.cancel();
        server.abort();
    }

    #[test]
    fn tpv_fixes_are_read_and_others_ignored() {
        let tpv = r#"{"class":"TPV","device":"tcp://x","mode":3,"lat":60.5,"lon":10.25,"altHAE":30.0,"alt":10.0}"#;
        assert_eq!(
            parse_tpv(tpv),
            Some(Fix {
                latitude_deg: 60.5,
                longitude_deg: 10.25,
                altitude_m: 30.0
            })
        );
        let two_d = r#"{"class":"TPV","mode":2,"lat":-33.0,"lon":151.0}"#;
        assert_eq!(parse_tpv(two_d).map(|f| f.altitude_m), Some(0.0));
        for line in [
            r#"{"class":"TPV","mode":1,"lat":60.5,"lon":10.25}"#,
            r#"{"class":"SKY","mode":3,"lat":60.5,"lon":10.25}"#,
            r#"{"class":"TPV","mode":3,"lat":95.0,"lon":10.25}"#,
            r#"{"class":"TPV","mode":3}"#,
            "not json",
        ] {
            assert_eq!(parse_tpv(line), None, "{line}");
        }
    }

    #[test]
    fn the_model_is_recomputed_only_after_moving() {
        let t0 = Instant::now();
        let mut t = PositionTracker::new(5.0, Duration::from_secs(10));
        assert_eq!(t.state(t0), PositionState::None);
        let a = Fix {
            latitude_deg: 60.0,
            longitude_deg: 10.0,
            altitude_m: 0.0,
        };
        assert_eq!(t.update(a, t0), Some(a));
        // 0.03° of latitude ≈ 3.3 km: not yet.
        let b = Fix {
            latitude_deg: 60.03,
            ..a
        };
        assert_eq!(t.update(b, t0), None);
        let c = Fix {
            latitude_deg: 60.06,
            ..a
        };
        assert_eq!(t.update(c, t0), Some(c));
        assert!((distance_km(&a, &c) - 6.67).abs() < 0.05);
        assert_eq!(
            t.state(t0 + Duration::from_secs(5)),
            PositionState::Fresh(c)
        );
        assert!(matches!(
            t.state(t0 + Duration::from_secs(11)),
            PositionState::Stale { .. }
        ));
    }
}
