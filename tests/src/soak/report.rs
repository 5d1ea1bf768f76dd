//! Figures and checks, and the printed report.

use std::fmt::Write as _;

use super::SoakReport;

/// Summary of a list of values.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Percentiles {
    /// Values.
    pub n: usize,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub p50: f64,
    /// 95th percentile.
    pub p95: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Largest.
    pub max: f64,
    /// Smallest.
    pub min: f64,
}

impl Percentiles {
    /// Of `v` (sorted in place); all zero when empty.
    pub fn of(v: &mut [f64]) -> Self {
        if v.is_empty() {
            return Self::default();
        }
        v.sort_by(f64::total_cmp);
        let at = |q: f64| {
            let i = ((v.len() - 1) as f64 * q).round() as usize;
            v.get(i).copied().unwrap_or(0.0)
        };
        Self {
            n: v.len(),
            mean: v.iter().sum::<f64>() / v.len() as f64,
            p50: at(0.5),
            p95: at(0.95),
            p99: at(0.99),
            max: at(1.0),
            min: at(0.0),
        }
    }

    fn show(&self, unit: &str) -> String {
        if self.n == 0 {
            return "none".into();
        }
        format!(
            "n {} | min {:.1} | mean {:.1} | p50 {:.1} | p95 {:.1} | p99 {:.1} | max {:.1} {unit}",
            self.n, self.min, self.mean, self.p50, self.p95, self.p99, self.max
        )
    }
}

/// One pass/fail check.
#[derive(Debug, Clone)]
pub struct Check {
    /// What is checked.
    pub name: &'static str,
    /// Passed.
    pub ok: bool,
    /// The figure.
    pub value: String,
}

impl Check {
    pub(crate) fn new(name: &'static str, ok: bool, value: String) -> Self {
        Self { name, ok, value }
    }
}

impl std::fmt::Display for SoakReport {
    fn fmt(&self, out: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut s = String::new();
        let w = &mut s;
        let _ = writeln!(
            w,
            "compassd soak: {} min wall, speed {}x, seed {}, scenario {} (ran {:.1} s wall)",
            self.minutes,
            self.speed,
            self.seed,
            self.scenario.display(),
            self.wall_s
        );
        let c = &self.cal;
        let _ = writeln!(w, "\n[1] one-shot calibration (calibrate_live) with magnets and write faults ({:.1} s wall)", c.wall_s);
        let _ = writeln!(
            w,
            "  attempts                                  {}",
            c.attempts
        );
        let _ = writeln!(
            w,
            "  written and verified (Ok)                 {}",
            c.written
        );
        let _ = writeln!(
            w,
            "  refused by the quality gate               {}",
            c.quality_refused
        );
        let _ = writeln!(
            w,
            "  write failed (NAK/timeout/power loss)     {}",
            c.write_failed
        );
        let _ = writeln!(
            w,
            "  other failures (timeout, link)            {}",
            c.other_failed
        );
        let _ = writeln!(
            w,
            "  flash = previous image after attempt      {}",
            c.flash_kept_previous
        );
        let _ = writeln!(
            w,
            "  flash = host's computed image             {}",
            c.flash_is_new
        );
        let _ = writeln!(
            w,
            "  flash = new image but host said failed    {}",
            c.new_image_but_host_failed
        );
        let _ = writeln!(
            w,
            "  flash partial/unverified/corrupt          {}  (must be 0)",
            c.bad_flash_states
        );
        let _ = writeln!(
            w,
            "  poses used by accepted calibrations       {}",
            c.poses_checked
        );
        let _ = writeln!(
            w,
            "  poses rejected by those calibrations      {} ({} of them disturbed in the truth)",
            c.poses_rejected, c.rejected_disturbed
        );
        let _ = writeln!(
            w,
            "  disturbed poses detected (truth)          {}",
            c.poses_disturbed_total
        );
        let _ = writeln!(
            w,
            "  accepted with a disturbed pose            {}  (must be 0)",
            c.accepted_with_disturbed_pose
        );
        let _ = writeln!(
            w,
            "  pose replay failures                      {}  (must be 0)",
            c.pose_replay_failures
        );
        let _ = writeln!(w, "  faults injected: param_set NAK {}, param_set silent {}, commit NAK {}, commit silent {}, power losses {}, magnet samples {}",
            c.faults.param_set_naks, c.faults.param_set_silenced, c.faults.commit_naks, c.faults.commit_silenced, c.faults.power_losses, c.faults.magnet_samples);
        for o in &c.outcomes {
            let _ = writeln!(w, "    - {o}");
        }
        let r = &self.raw;
        let _ = writeln!(
            w,
            "\n[2] raw link: bare decoder on the faulty pty vs a fault-free twin ({:.1} s wall)",
            r.wall_s
        );
        let _ = writeln!(
            w,
            "  bytes read                                {} B",
            r.bytes_read
        );
        let _ = writeln!(
            w,
            "  frames accepted (valid CRC)               {} ({} SAMPLE)",
            r.frames_accepted, r.samples_accepted
        );
        let _ = writeln!(
            w,
            "  accepted frames identical to a sent frame {}",
            r.frames_matched
        );
        let _ = writeln!(
            w,
            "  corrupted frames accepted as valid        {}  (must be 0)",
            r.corrupted_accepted
        );
        for e in &r.corrupted_examples {
            let _ = writeln!(w, "    - {e}");
        }
        let _ = writeln!(
            w,
            "  frames sent but not accepted              {}",
            r.frames_lost
        );
        let _ = writeln!(
            w,
            "  decode errors                             {}",
            r.decode_errors
        );
        let _ = writeln!(
            w,
            "  bytes skipped by the decoder              {} B",
            r.bytes_skipped
        );
        let _ = writeln!(
            w,
            "  pty reopened after unplug                 {}",
            r.reopens
        );
        let f = &r.faults;
        let _ = writeln!(w, "  simulator over the phase: frames_transmitted {}, frames_corrupted {}, frames_corrupted_decodable {}, bytes flipped/dropped/duplicated {}/{}/{}, garbage bursts {} ({} B, {} fake syncs), stalls {} ({} frames), unplugs {} ({} frames produced unplugged, {} queued frames lost), reboots {}",
            f.frames_transmitted, f.frames_corrupted, f.frames_corrupted_decodable, f.bytes_flipped, f.bytes_dropped, f.bytes_duplicated,
            f.garbage_bursts, f.garbage_bytes, f.garbage_fake_syncs, f.stalls, f.frames_dropped_stall, f.unplugs, f.frames_dropped_unplugged, f.frames_lost_queued, f.reboots);
        let _ = writeln!(
            w,
            "  accepted vs simulator accounting          {}",
            r.consistency_text()
        );
        let _ = writeln!(w, "  resync episodes (skipped bytes or decode error until the next valid frame): {} ({} with no frame lost)", r.resync.episodes, r.resync.episodes_no_frame_lost);
        let _ = writeln!(
            w,
            "    bytes skipped per episode               {}",
            r.resync.bytes_skipped.show("B")
        );
        let _ = writeln!(
            w,
            "    wall time to the next valid frame       {}",
            r.resync.wall_ms.show("ms")
        );
        let _ = writeln!(
            w,
            "    frames lost per episode                 {}",
            r.resync.frames_lost.show("frames")
        );
        let v = &self.service;
        let _ = writeln!(w, "\n[3] service (service::serve_heading) through a symlink that follows unplug/replug ({:.1} s wall)", v.wall_s);
        let _ = writeln!(
            w,
            "  NMEA sentences received                   {} ({} invalid)",
            v.nmea_sentences, v.nmea_invalid
        );
        let _ = writeln!(
            w,
            "  availability (100 ms windows with >= 1)   {:.2} % of {} windows",
            v.availability_pct, v.windows
        );
        let _ = writeln!(
            w,
            "  longest gap between sentences             {:.0} ms",
            v.longest_gap_ms
        );
        let _ = writeln!(
            w,
            "  unplugs / replugs seen                    {} / {}",
            v.unplugs, v.replugs
        );
        let _ = writeln!(
            w,
            "  reconnect: replug -> first sentence       {}",
            v.reconnect_ms.show("ms")
        );
        let _ = writeln!(
            w,
            "  reboots (scenario) in the phase           {}",
            v.reboots
        );
        let _ = writeln!(
            w,
            "  reboot: boot -> first sentence            {}",
            v.reboot_recovery_ms.show("ms")
        );
        let _ = writeln!(
            w,
            "  latency HEADING due at the device -> JSON line on the socket"
        );
        let _ = writeln!(
            w,
            "                                            {}",
            v.latency_ms.show("ms")
        );
        let _ = writeln!(
            w,
            "  JSON lines received                       {}",
            v.json_lines
        );
        let _ = writeln!(w, "\n[4] resident memory (VmRSS)");
        let _ = writeln!(
            w,
            "  start {} kB | after warm-up {} kB | end {} kB | growth warm-up -> end {:+} kB",
            self.rss_start_kb,
            self.rss_warm_kb,
            self.rss_end_kb,
            self.rss_end_kb as i64 - self.rss_warm_kb as i64
        );
        let _ = writeln!(w, "\nchecks");
        for c in self.checks() {
            let _ = writeln!(
                w,
                "  [{}] {}: {}",
                if c.ok { "ok" } else { "FAIL" },
                c.name,
                c.value
            );
        }
        let _ = writeln!(
            w,
            "\nresult: {}",
            if self.passed() { "PASS" } else { "FAIL" }
        );
        out.write_str(&s)
    }
}
