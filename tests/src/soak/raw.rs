//! The raw link: a bare [`Decoder`] on the faulty pty, every accepted frame checked against the frames a
//! fault-free twin of the simulator emits.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use compassd_protocol::{Decoder, Frame, Message};
use compassd_sim::{FaultCounters, Scenario, SimConfig, Simulator};
use tokio::io::AsyncReadExt;

use super::report::Percentiles;
use super::svc::MainSim;
use super::{vm_rss_kb, without_link_faults, SoakError};

/// How far the twin runs ahead of the faulty simulator's device time, µs.
const TWIN_LEAD_US: u64 = 2_000_000;
/// Most twin frames kept for matching (older ones count as lost).
const TWIN_WINDOW: usize = 50_000;

/// One resynchronisation episode: from the first skipped byte (or decode error) after a valid frame to the
/// next valid frame.
#[derive(Debug, Clone, Default)]
pub struct ResyncStats {
    /// Episodes.
    pub episodes: u64,
    /// Of those, episodes in which no frame the device sent was lost (pure junk between frames: garbage).
    pub episodes_no_frame_lost: u64,
    /// Bytes the decoder skipped per episode.
    pub bytes_skipped: Percentiles,
    /// Wall ms from the read that brought the first skipped byte to the read that completed the next valid
    /// frame (resolution: one read, i.e. one simulator tick of 10 ms wall).
    pub wall_ms: Percentiles,
    /// Frames the device sent that were lost within an episode.
    pub frames_lost: Percentiles,
}

/// What the raw phase measured.
#[derive(Debug, Clone, Default)]
pub struct RawReport {
    /// Wall time of the phase, s.
    pub wall_s: f64,
    /// Bytes read from the pty.
    pub bytes_read: u64,
    /// Frames the decoder accepted (valid CRC).
    pub frames_accepted: u64,
    /// Of those, SAMPLE frames.
    pub samples_accepted: u64,
    /// Decode errors (bad CRC, bad length, version, short payload).
    pub decode_errors: u64,
    /// Bytes the decoder skipped looking for a frame.
    pub bytes_skipped: u64,
    /// Accepted frames equal to a frame the twin emitted (header and every message field).
    pub frames_matched: u64,
    /// Accepted frames that the device never sent: corrupted frames taken as valid. Must be 0.
    pub corrupted_accepted: u64,
    /// The first few of them, described.
    pub corrupted_examples: Vec<String>,
    /// Frames the twin emitted that were never accepted (up to the last matched one).
    pub frames_lost: u64,
    /// Times the pty went away and was reopened.
    pub reopens: u64,
    /// The simulator's counters over the phase (difference end − start).
    pub faults: FaultCounters,
    /// Resynchronisation episodes.
    pub resync: ResyncStats,
}

impl RawReport {
    /// Frames the decoder should accept by the simulator's own accounting (scenarios/README.md):
    /// frames_transmitted − frames_corrupted + frames_corrupted_decodable − frames_lost_queued (frames lost in
    /// stalls or while unplugged are not transmitted; those still queued when an unplug destroyed the pty were,
    /// and a reader slower than the simulator leaves up to its 256 KiB queue there). Frames in the kernel's pty
    /// buffer at an unplug, and frames in flight at the end of the phase, make a small difference.
    pub fn expected_accepted(&self) -> i64 {
        let f = &self.faults;
        f.frames_transmitted as i64 - f.frames_corrupted as i64
            + f.frames_corrupted_decodable as i64
            - f.frames_lost_queued as i64
    }

    /// Accepted frames agree with the simulator's counters within the frames lost at pty destruction and at
    /// the phase boundaries (0.5 % or 200 frames, whichever is more), and never exceed them by more than
    /// the boundary frames.
    pub fn accepted_vs_counters_consistent(&self) -> bool {
        let diff = self.frames_accepted as i64 - self.expected_accepted();
        let tol = (self.expected_accepted() / 200).max(200);
        diff.abs() <= tol
    }

    /// The comparison, as text.
    pub fn consistency_text(&self) -> String {
        format!(
            "accepted {} vs expected {} (difference {})",
            self.frames_accepted,
            self.expected_accepted(),
            self.frames_accepted as i64 - self.expected_accepted()
        )
    }
}

/// The fault-free twin: the same scenario and seed without link faults, ticked ahead lazily.
struct Twin {
    sim: Simulator,
    decoder: Decoder,
    frames: VecDeque<Frame>,
    now_us: u64,
    dropped_from_window: u64,
}

impl Twin {
    /// The twin boots from a copy of the faulty simulator's flash (the same committed image: the same
    /// CALIBRATION_VALID flags and HEADING values); it is never written to.
    fn new(scenario: &Scenario, seed: u64, flash: &std::path::Path) -> Result<Self, SoakError> {
        let mut config = SimConfig::new(without_link_faults(scenario), seed);
        if flash.exists() {
            let copy = flash.with_file_name("twin-flash.bin");
            std::fs::copy(flash, &copy)
                .map_err(|e| SoakError::Io(format!("{}: {e}", copy.display())))?;
            config.flash_path = Some(copy);
        }
        Ok(Self {
            sim: Simulator::new(&config)?,
            decoder: Decoder::new(),
            frames: VecDeque::new(),
            now_us: 0,
            dropped_from_window: 0,
        })
    }

    fn advance_to(&mut self, until_us: u64) {
        while self.now_us < until_us {
            self.now_us = (self.now_us + 10_000).min(until_us);
            let bytes = self.sim.tick(self.now_us);
            // The twin's link is clean: every item is a frame.
            self.frames.extend(self.decoder.feed(&bytes).flatten());
            while self.frames.len() > TWIN_WINDOW {
                self.frames.pop_front();
                self.dropped_from_window += 1;
            }
        }
    }

    /// Finds `f` among the twin's frames: `Some(frames skipped before it)`, which are dropped with it.
    fn take(&mut self, f: &Frame) -> Option<u64> {
        let i = self.frames.iter().position(|g| g == f)?;
        self.frames.drain(..=i);
        Some(i as u64)
    }
}

pub(crate) fn sub_counters(a: &FaultCounters, b: &FaultCounters) -> FaultCounters {
    FaultCounters {
        frames_transmitted: a.frames_transmitted - b.frames_transmitted,
        bytes_flipped: a.bytes_flipped - b.bytes_flipped,
        bytes_dropped: a.bytes_dropped - b.bytes_dropped,
        bytes_duplicated: a.bytes_duplicated - b.bytes_duplicated,
        garbage_bursts: a.garbage_bursts - b.garbage_bursts,
        garbage_bytes: a.garbage_bytes - b.garbage_bytes,
        garbage_fake_syncs: a.garbage_fake_syncs - b.garbage_fake_syncs,
        frames_corrupted: a.frames_corrupted - b.frames_corrupted,
        frames_corrupted_decodable: a.frames_corrupted_decodable - b.frames_corrupted_decodable,
        stalls: a.stalls - b.stalls,
        frames_dropped_stall: a.frames_dropped_stall - b.frames_dropped_stall,
        unplugs: a.unplugs - b.unplugs,
        frames_dropped_unplugged: a.frames_dropped_unplugged - b.frames_dropped_unplugged,
        reboots: a.reboots - b.reboots,
        power_losses: a.power_losses - b.power_losses,
        param_set_naks: a.param_set_naks - b.param_set_naks,
        param_set_silenced: a.param_set_silenced - b.param_set_silenced,
        commit_naks: a.commit_naks - b.commit_naks,
        commit_silenced: a.commit_silenced - b.commit_silenced,
        magnet_samples: a.magnet_samples - b.magnet_samples,
        frames_lost_queued: a.frames_lost_queued - b.frames_lost_queued,
    }
}

fn describe(f: &Frame) -> String {
    let kind = match &f.message {
        Message::Sample(s) => format!("SAMPLE counter {} t {} µs", s.counter, s.timestamp_us),
        Message::Heading(h) => format!("HEADING counter {} t {} µs", h.counter, h.timestamp_us),
        m => format!("type 0x{:02X}", m.msg_type()),
    };
    format!("seq {} {kind}", f.header.seq)
}

struct Episode {
    start: Instant,
    skipped_at_start: u64,
}

/// Runs the raw monitor on `sim` for `budget` of wall time. Sets `rss_warm_kb` after 5 s.
pub(crate) async fn run(
    sim: &MainSim,
    scenario: &Scenario,
    seed: u64,
    speed: f64,
    budget: Duration,
    rss_warm_kb: &mut u64,
) -> Result<RawReport, SoakError> {
    let mut twin = Twin::new(scenario, seed, &sim.flash)?;
    let phase_start = Instant::now();
    let deadline = phase_start + budget;
    let counters_start = sim.handle.fault_counters();
    let mut rep = RawReport::default();
    let mut link = sim.handle.subscribe_plug();
    let mut wall_ms = Vec::new();
    let mut skipped = Vec::new();
    let mut lost = Vec::new();
    let mut warm_done = false;
    while Instant::now() < deadline {
        // Wait for a connected link, then open it.
        let state = {
            let s = link.borrow_and_update().clone();
            if s.connected {
                s
            } else {
                match tokio::time::timeout_at(deadline.into(), link.wait_for(|s| s.connected)).await
                {
                    Ok(Ok(s)) => s.clone(),
                    Ok(Err(_)) => return Err(SoakError::Run("the simulator stopped".into())),
                    Err(_) => break,
                }
            }
        };
        let Ok(mut io) = compassd_host::transport::open_serial(&state.path, 115_200) else {
            tokio::time::sleep(Duration::from_millis(20)).await;
            continue;
        };
        let mut decoder = Decoder::new();
        let mut episode: Option<Episode> = None;
        // The decoder's running totals at the last valid frame.
        let (mut last_sk, mut last_er) = (0u64, 0u64);
        let mut buf = vec![0u8; 8192];
        let ended_by_deadline = loop {
            let now = Instant::now();
            if now >= deadline {
                break true;
            }
            if !warm_done && now.duration_since(phase_start) >= Duration::from_secs(5) {
                *rss_warm_kb = vm_rss_kb();
                warm_done = true;
            }
            let n = match tokio::time::timeout_at(deadline.into(), io.read(&mut buf)).await {
                Err(_) => break true,
                Ok(Ok(0) | Err(_)) => break false,
                Ok(Ok(n)) => n,
            };
            let arrived = Instant::now();
            rep.bytes_read += n as u64;
            let device_now_us =
                (arrived.duration_since(sim.start).as_secs_f64() * speed * 1e6) as u64;
            twin.advance_to(device_now_us + TWIN_LEAD_US);
            let mut rest = buf.get(..n).unwrap_or_default();
            loop {
                let taken = decoder.push(rest);
                rest = rest.get(taken..).unwrap_or_default();
                while let Some(item) = decoder.next_frame() {
                    let (sk, er) = (decoder.stats().bytes_skipped(), decoder.stats().errors());
                    if episode.is_none() && (sk > last_sk || er > last_er) {
                        episode = Some(Episode {
                            start: arrived,
                            skipped_at_start: last_sk,
                        });
                    }
                    let Ok(frame) = item else {
                        continue;
                    };
                    rep.frames_accepted += 1;
                    if matches!(frame.message, Message::Sample(_)) {
                        rep.samples_accepted += 1;
                    }
                    let gap = if let Some(gap) = twin.take(&frame) {
                        rep.frames_matched += 1;
                        rep.frames_lost += gap;
                        gap
                    } else {
                        rep.corrupted_accepted += 1;
                        if rep.corrupted_examples.len() < 5 {
                            rep.corrupted_examples.push(describe(&frame));
                        }
                        0
                    };
                    if let Some(ep) = episode.take() {
                        skipped.push((sk - ep.skipped_at_start) as f64);
                        wall_ms.push(arrived.duration_since(ep.start).as_secs_f64() * 1e3);
                        lost.push(gap as f64);
                        rep.resync.episodes += 1;
                        if gap == 0 {
                            rep.resync.episodes_no_frame_lost += 1;
                        }
                    }
                    (last_sk, last_er) = (sk, er);
                }
                if rest.is_empty() {
                    break;
                }
            }
        };
        rep.bytes_skipped += decoder.stats().bytes_skipped();
        rep.decode_errors += decoder.stats().errors();
        if ended_by_deadline {
            break;
        }
        // The pty went away (unplug): reopen the new one.
        rep.reopens += 1;
    }
    if !warm_done {
        *rss_warm_kb = vm_rss_kb();
    }
    rep.wall_s = phase_start.elapsed().as_secs_f64();
    rep.faults = sub_counters(&sim.handle.fault_counters(), &counters_start);
    rep.resync.bytes_skipped = Percentiles::of(&mut skipped);
    rep.resync.wall_ms = Percentiles::of(&mut wall_ms);
    rep.resync.frames_lost = Percentiles::of(&mut lost);
    Ok(rep)
}
