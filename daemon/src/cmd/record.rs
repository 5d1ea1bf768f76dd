//! `compassd record`: record the module's raw stream in the format `calibrate` and `apply` read; with a gpsd
//! position source (`location.source = "gpsd"`), the GNSS velocity beside it on the same clock
//! (`compassd_core::gnss_csv`), so a drive recorded once can be replayed with `compassd apply --gnss`.

use std::io::{IsTerminal, Write as _};
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use anyhow::Context;
use compassd_host::link::{DeviceEvent, DeviceLink};
use compassd_host::transport::TransportSpec;
use compassd_model::gnss::GnssFix;
use tokio::sync::watch;

use super::{connect, load_settings, shutdown_on_signals, DeviceOptions};
use crate::exit::UsageError;
use crate::gnss_velocity::{ClockMap, VelocityFix};
use crate::live::RestartFollower;
use compassd_core::stream::{DeviceClock, RawRecorder};

/// Options of `compassd record`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct RecordOptions {
    /// The module.
    pub device: DeviceOptions,
    /// CSV to write.
    pub output: PathBuf,
    /// Stop after this many seconds of device time (until Ctrl-C when `None`).
    pub seconds: Option<f64>,
    /// The GNSS recording to write (with `location.source = "gpsd"`; default [`default_gnss_output`]).
    pub gnss_output: Option<PathBuf>,
}

/// The GNSS recording beside the raw CSV: `<raw stem>-gnss.csv` (`drive.csv` → `drive-gnss.csv`).
pub(crate) fn default_gnss_output(raw: &Path) -> PathBuf {
    let stem = raw
        .file_stem()
        .map_or_else(|| "record".into(), |s| s.to_string_lossy().into_owned());
    raw.with_file_name(format!("{stem}-gnss.csv"))
}

/// How long without a fix before saying (once) that gpsd gives none.
const NO_FIX_NOTICE: Duration = Duration::from_secs(5);

/// The GNSS recording as it is made: whole rows appended to `<path>.part` as the fixes come (each flushed,
/// so a crash leaves only whole lines), renamed to `path` at the end; nothing at `path` without a fix.
struct GnssRecording {
    path: PathBuf,
    part: PathBuf,
    file: std::fs::File,
    clock: ClockMap,
    /// The latest fix's validity time (UTC), to drop gpsd's repeats of an epoch.
    last_utc: Option<SystemTime>,
    /// Device times of the first and the latest fix written.
    span: Option<(f64, f64)>,
    fixes: u64,
    /// Device time of the latest fix taken (written or pending).
    last_t_s: Option<f64>,
    /// Fixes ahead of the latest sample, written once a sample reaches them: when the samples' processing lags
    /// gpsd's (a loaded machine) a fix can map past the last sample, and one taken as the recording ends would
    /// lie outside the raw CSV's span. Those left at the end are dropped.
    pending: std::collections::VecDeque<GnssFix>,
    /// Device time of the latest sample written.
    latest_sample_s: Option<f64>,
}

impl GnssRecording {
    fn create(path: PathBuf) -> anyhow::Result<Self> {
        let mut part = path.clone().into_os_string();
        part.push(".part");
        let part = PathBuf::from(part);
        let mut file = std::fs::File::create(&part)
            .with_context(|| format!("{}: cannot create", part.display()))?;
        let mut header = Vec::new();
        compassd_core::gnss_csv::write_gnss_header(&mut header)?;
        file.write_all(&header)
            .with_context(|| format!("{}: cannot write", part.display()))?;
        Ok(Self {
            path,
            part,
            file,
            clock: ClockMap::default(),
            last_utc: None,
            span: None,
            fixes: 0,
            last_t_s: None,
            pending: std::collections::VecDeque::new(),
            latest_sample_s: None,
        })
    }

    /// One fix from gpsd, put on the samples' clock; dropped before the first sample (`start_s`), when it
    /// repeats an epoch, would not come after the previous row, or is implausible.
    fn fix(&mut self, fix: &VelocityFix, start_s: Option<f64>) -> anyhow::Result<()> {
        if self.last_utc.is_some_and(|t| fix.time <= t) {
            return Ok(());
        }
        self.last_utc = Some(fix.time);
        let (Some(start), Some(g)) = (start_s, self.clock.to_device(fix)) else {
            return Ok(());
        };
        // Written to 1 µs: a fix that would not come after the previous row's written time is not written.
        let us = |t: f64| (t * 1e6).round();
        if g.t_s < start || self.last_t_s.is_some_and(|last| us(g.t_s) <= us(last)) {
            return Ok(());
        }
        if g.implausible().is_some() {
            return Ok(());
        }
        self.last_t_s = Some(g.t_s);
        self.pending.push_back(g);
        self.release()
    }

    /// The samples reached device time `t_s`: the fixes up to it are written.
    fn sample_written(&mut self, t_s: f64) -> anyhow::Result<()> {
        self.latest_sample_s = Some(t_s);
        self.release()
    }

    /// Writes the pending fixes that the latest sample has reached.
    fn release(&mut self) -> anyhow::Result<()> {
        let Some(reached) = self.latest_sample_s else {
            return Ok(());
        };
        while let Some(g) = self.pending.front().copied().filter(|g| g.t_s <= reached) {
            self.pending.pop_front();
            self.write(&g)
                .with_context(|| format!("{}: cannot write", self.part.display()))?;
            self.span = Some((self.span.map_or(g.t_s, |(first, _)| first), g.t_s));
            self.fixes += 1;
        }
        Ok(())
    }

    /// One whole row, in one write.
    fn write(&mut self, g: &GnssFix) -> std::io::Result<()> {
        let mut row = Vec::new();
        compassd_core::gnss_csv::write_gnss_fix(&mut row, g)?;
        self.file.write_all(&row)?;
        self.file.flush()
    }

    /// The file in place (with its fixes), or nothing written (none); the line that says which (for stderr),
    /// with the count of fixes still pending past the last sample, which are dropped (every fix written lies in
    /// the raw CSV's span).
    fn finish(self, addr: std::net::SocketAddr) -> anyhow::Result<String> {
        let Self {
            path,
            part,
            file,
            span,
            fixes,
            pending,
            ..
        } = self;
        let dropped = match pending.len() {
            0 => String::new(),
            1 => "; 1 GNSS fix past the last sample dropped".to_owned(),
            n => format!("; {n} GNSS fixes past the last sample dropped"),
        };
        if fixes == 0 {
            drop(file);
            let _ = std::fs::remove_file(&part);
            return Ok(format!(
                "no GNSS fix from gpsd at {addr}: no GNSS recording written{dropped}"
            ));
        }
        file.sync_all()
            .with_context(|| format!("{}: cannot write", part.display()))?;
        drop(file);
        std::fs::rename(&part, &path)
            .with_context(|| format!("{}: cannot rename to {}", part.display(), path.display()))?;
        let (first, last) = span.unwrap_or_default();
        let rate = if last > first {
            format!(", {:.1} Hz", (fixes - 1) as f64 / (last - first))
        } else {
            String::new()
        };
        Ok(format!(
            "{fixes} GNSS fixes from gpsd at {addr} ({first:.3} to {last:.3} s{rate}) written to {}{dropped}",
            path.display()
        ))
    }
}

/// Why gpsd gives no fix, for the one notice.
async fn why_no_fix(addr: std::net::SocketAddr) -> String {
    match tokio::time::timeout(Duration::from_secs(1), tokio::net::TcpStream::connect(addr)).await {
        Ok(Ok(_)) => "gpsd answers but reports no velocity fix (mode ≥ 2 with a speed)".into(),
        Ok(Err(e)) => format!("gpsd does not answer: {e}"),
        Err(_) => "gpsd does not answer (connection timed out)".into(),
    }
}

/// `compassd record`: the module's raw stream to CSV until Ctrl-C or `seconds` of device time; with
/// `location.source = "gpsd"` the GNSS recording beside it.
pub(crate) async fn record(a: RecordOptions) -> anyhow::Result<()> {
    let settings = load_settings(&a.device)?;
    let gpsd = settings.location.gpsd;
    let gnss_path = gnss_destination(&a, gpsd.is_some())?;
    let spec = TransportSpec::from(settings.device.transport.clone());
    let shutdown = shutdown_on_signals();
    let (mut link, mut events) = connect(&spec, &settings).await?;
    // Nothing is recorded from a module this compassd cannot describe (docs/protocol.md 4.4).
    let info = link.device_info_compatible().await?;
    let mut rec = Recording {
        raw: RawRecorder::create(&a.output)
            .with_context(|| format!("{}: cannot create", a.output.display()))?,
        output: &a.output,
        seconds: a.seconds,
        gnss: gnss_path.map(GnssRecording::create).transpose()?.zip(gpsd),
        clock: DeviceClock::default(),
        restarts: RestartFollower::new(settings.device.sample_rate_hz),
        rate_hz: settings.device.sample_rate_hz,
        samples: 0,
        t0: None,
        terminal: std::io::stderr().is_terminal(),
    };
    let follower_stop = shutdown.child_token();
    let _follower_guard = follower_stop.clone().drop_guard();
    let velocity = gpsd.map(|addr| crate::gnss_velocity::follow_velocity(addr, follower_stop));
    link.start_stream(
        compassd_protocol::StreamSet::SAMPLE,
        settings.device.sample_rate_hz,
    )
    .await?;
    eprintln!(
        "recording {} serial {} to {}{} (Ctrl-C to stop)",
        info.model_str().unwrap_or("?"),
        info.serial,
        a.output.display(),
        match &rec.gnss {
            Some((g, addr)) => format!(", GNSS from gpsd at {addr} to {}", g.path.display()),
            None => String::new(),
        }
    );
    let result = rec.run(&mut link, &shutdown, &mut events, velocity).await;
    let _ = link.stop_stream().await;
    rec.finish(result)
}

/// Where the GNSS recording goes, when gpsd is the position source; `--gnss-output` without gpsd, or naming
/// the raw CSV itself, is a usage error.
fn gnss_destination(a: &RecordOptions, gpsd: bool) -> anyhow::Result<Option<PathBuf>> {
    if a.gnss_output.is_some() && !gpsd {
        return Err(UsageError(
            "--gnss-output needs gpsd as the position source: `[location] source = \"gpsd\"` (and `gpsd = \
             \"IP:port\"`) in the configuration file"
                .into(),
        )
        .into());
    }
    let path = gpsd.then(|| {
        a.gnss_output
            .clone()
            .unwrap_or_else(|| default_gnss_output(&a.output))
    });
    if path.as_deref() == Some(a.output.as_path()) {
        return Err(UsageError("--gnss-output is the raw CSV --output".into()).into());
    }
    Ok(path)
}

/// A recording under way: the raw CSV, the GNSS one beside it (with gpsd's address), the device clock.
struct Recording<'a> {
    raw: RawRecorder,
    output: &'a Path,
    seconds: Option<f64>,
    gnss: Option<(GnssRecording, std::net::SocketAddr)>,
    clock: DeviceClock,
    /// The recording's time through restarts of the module (its clock going back), as `--calibrate`'s.
    restarts: RestartFollower,
    /// The stream's rate, Hz (to start it again after a restart).
    rate_hz: u16,
    samples: u64,
    /// Device time of the first sample, s.
    t0: Option<f64>,
    /// Whether stderr shows the running count.
    terminal: bool,
}

impl Recording<'_> {
    /// Records until Ctrl-C, the end of the stream, or `seconds` of device time; `Err` when a write fails
    /// or the module goes away.
    async fn run(
        &mut self,
        link: &mut DeviceLink,
        shutdown: &tokio_util::sync::CancellationToken,
        events: &mut compassd_host::link::EventReceiver,
        mut velocity: Option<watch::Receiver<Option<VelocityFix>>>,
    ) -> anyhow::Result<()> {
        let no_fix_notice = tokio::time::sleep(NO_FIX_NOTICE);
        tokio::pin!(no_fix_notice);
        let mut noticed = self.gnss.is_none();
        loop {
            let ev = tokio::select! {
                () = shutdown.cancelled() => return Ok(()),
                e = events.recv() => e,
                changed = async {
                    match velocity.as_mut() {
                        Some(rx) => rx.changed().await.map(|()| *rx.borrow_and_update()),
                        None => std::future::pending().await,
                    }
                } => {
                    match (changed, self.gnss.as_mut()) {
                        (Ok(Some(fix)), Some((g, _))) => g.fix(&fix, self.t0)?,
                        (Ok(_), _) => {}
                        // The follower ended (shutdown): no more fixes.
                        (Err(_), _) => velocity = None,
                    }
                    continue;
                }
                () = &mut no_fix_notice, if !noticed => {
                    noticed = true;
                    self.notice_no_fix().await;
                    continue;
                }
            };
            match ev {
                Some(DeviceEvent::Sample(s, arrived)) => {
                    let (done, restart) = self.sample(&s, arrived)?;
                    if restart {
                        crate::live::restart_stream(link, self.rate_hz).await;
                    }
                    if done {
                        return Ok(());
                    }
                }
                Some(DeviceEvent::Status(st)) => {
                    if self.restarts.status(st.uptime_s) {
                        crate::live::restart_stream(link, self.rate_hz).await;
                    }
                }
                // The link's own error (exit 69, the module unavailable; it was 70), with what is kept.
                Some(DeviceEvent::Closed(why)) => {
                    return Err(anyhow::Error::new(compassd_host::link::LinkError::Closed(why))
                        .context(format!(
                            "the module went away after {} samples (those are kept in {}): plug it back in \
                             and record again",
                            self.samples,
                            self.output.display()
                        )))
                }
                None => return Ok(()),
                Some(_) => {}
            }
        }
    }

    /// One sample written: whether `seconds` of the recording's time are recorded, and whether the module
    /// restarted and its stream is to be started again. After a restart (the device's clock went back) the
    /// recording's time goes on (said), and the GNSS fixes are put on that time.
    fn sample(
        &mut self,
        s: &compassd_protocol::Sample,
        arrived: tokio::time::Instant,
    ) -> anyhow::Result<(bool, bool)> {
        let timed = self
            .restarts
            .sample(self.clock.seconds(s.timestamp_us), arrived);
        if let Some(note) = &timed.note {
            // On its own line: the running count (on a terminal) is cleared first and drawn again.
            if self.terminal {
                eprint!("\r\x1b[K");
            }
            eprintln!("{note}");
        }
        let t = timed.t_s;
        if let Some((g, _)) = self.gnss.as_mut() {
            g.clock
                .sample(t, crate::service::arrival_wall_time(arrived));
        }
        let start = *self.t0.get_or_insert(t);
        self.raw
            .write(t, s)
            .with_context(|| format!("{}: cannot write", self.output.display()))?;
        if let Some((g, _)) = self.gnss.as_mut() {
            g.sample_written(t)?;
        }
        self.samples += 1;
        if self.terminal && self.samples % 100 == 0 {
            eprint!("\r{} samples, {:.1} s", self.samples, t - start);
        }
        Ok((
            self.seconds.is_some_and(|limit| t - start >= limit),
            timed.restart_stream,
        ))
    }

    /// Says once, when gpsd has given no fix for [`NO_FIX_NOTICE`], why.
    async fn notice_no_fix(&self) {
        if let Some((g, addr)) = &self.gnss {
            if g.fixes == 0 {
                eprintln!(
                    "no GNSS fix from gpsd at {addr} in {} s ({}); recording continues, fixes are \
                     written when they come",
                    NO_FIX_NOTICE.as_secs(),
                    why_no_fix(*addr).await
                );
            }
        }
    }

    /// The raw CSV flushed and the GNSS recording put in place, whatever ended the recording (`result`): the
    /// fixes so far lie on the raw CSV's clock. Then the recording's own error, if any.
    fn finish(mut self, result: anyhow::Result<()>) -> anyhow::Result<()> {
        let flushed = self
            .raw
            .flush()
            .with_context(|| format!("{}: cannot write", self.output.display()));
        if self.terminal {
            eprintln!();
        }
        eprintln!(
            "{} samples written to {}",
            self.samples,
            self.output.display()
        );
        if let Some((g, addr)) = self.gnss {
            eprintln!("{}", g.finish(addr)?);
        }
        result?;
        flushed?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn the_gnss_recording_goes_beside_the_raw_csv() {
        assert_eq!(
            default_gnss_output(Path::new("/data/drive.csv")),
            Path::new("/data/drive-gnss.csv")
        );
        assert_eq!(
            default_gnss_output(Path::new("raw")),
            Path::new("raw-gnss.csv")
        );
    }

    /// Fixes before the first sample, repeats of an epoch and fixes out of order are not written; what is
    /// written reads back with `read_gnss`, and without a fix nothing is left at the path.
    #[test]
    fn the_gnss_recording_reads_back_and_is_never_half_written() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("drive-gnss.csv");
        let mut g = GnssRecording::create(path.clone()).unwrap();
        let utc0 = SystemTime::UNIX_EPOCH + Duration::from_secs(1_800_000_000);
        let fix = |ms: u64, speed: f64, track: Option<f64>| VelocityFix {
            time: utc0 + Duration::from_millis(ms),
            speed_mps: speed,
            track_deg: track,
            climb_mps: None,
        };
        // No sample yet: no clock, nothing written.
        g.fix(&fix(0, 1.0, None), None).unwrap();
        // The device clock is 5 s behind UTC 0 + 10 ms.
        g.clock.sample(5.0, utc0 + Duration::from_millis(10));
        g.fix(&fix(200, 2.0, Some(10.0)), Some(5.0)).unwrap();
        g.fix(&fix(200, 2.0, Some(10.0)), Some(5.0)).unwrap();
        g.fix(&fix(100, 2.0, Some(10.0)), Some(5.0)).unwrap();
        g.fix(&fix(400, 0.1, None), Some(5.0)).unwrap();
        // Ahead of the latest sample (5.0 s): held until a sample reaches it.
        assert_eq!((g.fixes, g.pending.len()), (0, 2));
        g.sample_written(5.5).unwrap();
        assert_eq!((g.fixes, g.pending.len()), (2, 0));
        // Past the last sample when the recording ends: dropped, so every fix lies in the raw CSV's span.
        g.fix(&fix(800, 3.0, Some(20.0)), Some(5.0)).unwrap();
        assert_eq!(g.pending.len(), 1);
        // Before the recording's first sample: dropped.
        let mut early = GnssRecording::create(dir.path().join("early.csv")).unwrap();
        early.clock.sample(5.0, utc0 + Duration::from_millis(10));
        early.sample_written(5.0).unwrap();
        early.fix(&fix(0, 1.0, None), Some(5.0)).unwrap();
        assert_eq!(early.fixes, 0);
        let said = early.finish(compassd_config::DEFAULT_GPSD).unwrap();
        assert!(
            said.starts_with("no GNSS fix") && !said.contains("dropped"),
            "{said}"
        );
        assert!(!dir.path().join("early.csv").exists());
        assert!(!dir.path().join("early.csv.part").exists());
        // While recording, the rows so far are whole lines in the .part file.
        let part = std::fs::read_to_string(dir.path().join("drive-gnss.csv.part")).unwrap();
        assert!(part.ends_with('\n'), "{part:?}");
        assert!(!path.exists());
        // The last line counts the fix dropped past the last sample.
        let said = g.finish(compassd_config::DEFAULT_GPSD).unwrap();
        assert!(
            said.starts_with("2 GNSS fixes from gpsd")
                && said.ends_with("; 1 GNSS fix past the last sample dropped"),
            "{said}"
        );
        let fixes = compassd_core::gnss_csv::read_gnss_file(&path).unwrap();
        assert_eq!(fixes.len(), 2, "{fixes:?}");
        assert!((fixes[0].t_s - 5.19).abs() < 1e-6, "{}", fixes[0].t_s);
        assert_eq!(fixes[0].track_deg, Some(10.0));
        assert_eq!(fixes[1].track_deg, None);
        assert!(!dir.path().join("drive-gnss.csv.part").exists());
    }
}
