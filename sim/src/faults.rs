//! Fault injection: the `[faults]` table of a scenario, the deterministic fault process, and the
//! counters of everything injected.
//!
//! Every fault draws from its own random stream, derived from the stream seed and the fault's name, so
//! enabling, disabling or retuning one fault changes neither the motion and noise (the truth model has its
//! own generators) nor the decisions of any other fault. Times are **simulation time**: seconds since the
//! simulator started, which is the device timestamp until the first reboot or power loss (those restart the
//! device's clock, not the simulation's).

use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::invalid::InvalidScenario;
use crate::seed::{next_seed, SplitMix64};

/// Probability of a per-event fault: a number in `0 ..= 1`, or `"always"` / `"never"`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum FaultRate {
    /// Never injected (the default).
    #[default]
    Never,
    /// Injected with this probability per event.
    Probability(f64),
    /// Injected every time.
    Always,
}

impl FaultRate {
    /// The probability, 0 ..= 1.
    pub fn probability(self) -> f64 {
        match self {
            FaultRate::Never => 0.0,
            FaultRate::Probability(p) => p,
            FaultRate::Always => 1.0,
        }
    }

    fn is_valid(self) -> bool {
        let p = self.probability();
        p.is_finite() && (0.0..=1.0).contains(&p)
    }
}

impl Serialize for FaultRate {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            FaultRate::Never => s.serialize_str("never"),
            FaultRate::Probability(p) => s.serialize_f64(*p),
            FaultRate::Always => s.serialize_str("always"),
        }
    }
}

impl<'de> Deserialize<'de> for FaultRate {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Repr {
            Number(f64),
            Word(String),
        }
        match Repr::deserialize(d)? {
            Repr::Number(p) => Ok(FaultRate::Probability(p)),
            Repr::Word(w) if w == "always" => Ok(FaultRate::Always),
            Repr::Word(w) if w == "never" => Ok(FaultRate::Never),
            Repr::Word(word) => Err(serde::de::Error::custom(NotARate { word })),
        }
    }
}

/// A fault rate given as a word that is not one.
#[derive(Debug, thiserror::Error)]
#[error("`{word}` is not a rate: give a probability 0 ..= 1, \"always\" or \"never\"")]
struct NotARate {
    word: String,
}

/// Random events in time: a Poisson process of `rate_per_s` events per second.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StallFault {
    /// Mean stalls per second of simulation time.
    pub rate_per_s: f64,
    /// How long each stall lasts, seconds.
    pub duration_s: f64,
}

/// Bursts of random bytes between frames.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GarbageFault {
    /// Mean bursts per second of simulation time.
    pub rate_per_s: f64,
    /// Longest burst, bytes (each burst is 1 ..= `max_len` bytes, uniformly).
    pub max_len: usize,
    /// Probability that a burst contains a fake sync pair `0xC0 0x4D` (default 0.5).
    #[serde(default = "default_sync_probability")]
    pub sync_probability: f64,
}

fn default_sync_probability() -> f64 {
    0.5
}

/// A window of simulation time, optionally repeated.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Window {
    /// Start, seconds of simulation time.
    pub at_s: f64,
    /// Length, seconds.
    pub duration_s: f64,
    /// Repeat period, seconds (must exceed `duration_s`); once when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub every_s: Option<f64>,
}

/// The link goes away for a while.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnplugFault {
    /// Start, seconds of simulation time.
    pub at_s: f64,
    /// How long the link is gone, seconds.
    pub duration_s: f64,
    /// Repeat period, seconds (must exceed `duration_s`); once when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub every_s: Option<f64>,
    /// The module is bus powered: it reboots when plugged back in (default false: it kept running).
    #[serde(default)]
    pub reboot: bool,
}

impl UnplugFault {
    fn window(&self) -> Window {
        Window {
            at_s: self.at_s,
            duration_s: self.duration_s,
            every_s: self.every_s,
        }
    }
}

/// The module reboots by itself.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RebootFault {
    /// When, seconds of simulation time.
    pub at_s: f64,
    /// How long it is off (silent, deaf, not measuring) before it boots, seconds (default 0).
    #[serde(default)]
    pub off_s: f64,
    /// Repeat period, seconds; once when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub every_s: Option<f64>,
}

/// Where a power loss strikes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PowerLossPoint {
    /// Right after the `param_set`-th PARAM_SET has been handled (and answered).
    AfterStage,
    /// While the `commit`-th PARAM_COMMIT is being written, before COMMIT_DONE.
    DuringCommit,
}

/// A single power loss during a parameter write.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PowerLossFault {
    /// `"after_stage"` or `"during_commit"`.
    pub at: PowerLossPoint,
    /// For `after_stage`: the N-th PARAM_SET received since the simulator started (1 = the first).
    #[serde(default = "one")]
    pub param_set: u32,
    /// For `during_commit`: the N-th PARAM_COMMIT that starts a flash write (1 = the first).
    #[serde(default = "one")]
    pub commit: u32,
    /// How long the device is off before it boots again, seconds (default 0.5).
    #[serde(default = "default_off_s")]
    pub off_s: f64,
}

fn one() -> u32 {
    1
}

fn default_off_s() -> f64 {
    0.5
}

/// A magnet near the module.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MagnetFault {
    /// The extra field, µT in body axes.
    pub field_ut: [f64; 3],
    /// Start of a time window, seconds of simulation time (with `duration_s`); or give `poses`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub at_s: Option<f64>,
    /// Length of the time window, seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// Repeat period of the time window, seconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub every_s: Option<f64>,
    /// Station indices of the motion script (0-based, in every run of the script) during whose still
    /// interval the magnet is there.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub poses: Vec<usize>,
}

/// The `[faults]` table: every key optional, nothing injected by default.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Faults {
    /// Probability per byte sent that one of its bits is flipped.
    pub bit_error_rate: f64,
    /// Probability per byte sent that it is lost.
    pub drop_byte_rate: f64,
    /// Probability per byte sent that it is sent twice.
    pub duplicate_byte_rate: f64,
    /// Random bytes between frames.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub garbage_burst: Option<GarbageFault>,
    /// The device stops sending for a while (keeps measuring; frames in between are lost).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stall: Option<StallFault>,
    /// The link goes away and comes back.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub unplug: Vec<UnplugFault>,
    /// PARAM_SET answered NAK `BUSY` without being applied.
    pub nak_param_set: FaultRate,
    /// PARAM_SET not answered at all (not applied either, unless `silent_applies`).
    pub silent_param_set: FaultRate,
    /// PARAM_COMMIT answered NAK `BUSY` without writing.
    pub nak_commit: FaultRate,
    /// PARAM_COMMIT not answered at all (nothing written either, unless `silent_applies`).
    pub silent_commit: FaultRate,
    /// A silenced PARAM_SET / PARAM_COMMIT is carried out and only the reply is lost.
    pub silent_applies: bool,
    /// One power loss during a parameter write.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub power_loss: Option<PowerLossFault>,
    /// Spontaneous reboots.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub reboot: Vec<RebootFault>,
    /// Magnets near the module.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub magnet: Vec<MagnetFault>,
    /// Temperature ramp, °C per second, replacing `motion_settings.temperature_ramp_c_per_s`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub temperature_ramp_c_per_s: Option<f64>,
    /// A buffering link (a radio, a USB-serial bridge): after each COMMIT_DONE it sends again every
    /// PARAM_VALUE reply it carried since the previous COMMIT_DONE (issue 22, item 1).
    pub replay_after_commit: bool,
    /// Probability per PARAM_VALUE reply that a late copy of an earlier PARAM_VALUE reply (one of the last
    /// 64, uniformly) goes just before it (issue 22, item 2).
    pub stale_reply_rate: f64,
}

fn positive(x: f64) -> bool {
    x.is_finite() && x > 0.0
}

fn non_negative(x: f64) -> bool {
    x.is_finite() && x >= 0.0
}

fn check_window(w: &Window, table: &'static str) -> Result<(), InvalidScenario> {
    let bad = |field, requirement| InvalidScenario::WindowValue {
        table,
        field,
        requirement,
    };
    if !non_negative(w.at_s) {
        return Err(bad("at_s", "a time >= 0 s"));
    }
    if !positive(w.duration_s) {
        return Err(bad("duration_s", "a positive number of seconds"));
    }
    if let Some(e) = w.every_s {
        if !(e.is_finite() && e > w.duration_s) {
            return Err(bad("every_s", "longer than duration_s"));
        }
    }
    Ok(())
}

impl Faults {
    /// Whether any byte-level fault (bit errors, drops, duplicates, garbage) is enabled: a host decoder
    /// will see errors.
    pub fn corrupts_bytes(&self) -> bool {
        self.bit_error_rate > 0.0
            || self.drop_byte_rate > 0.0
            || self.duplicate_byte_rate > 0.0
            || self.garbage_burst.is_some_and(|g| g.rate_per_s > 0.0)
    }

    /// Value checks serde cannot express.
    pub(crate) fn check(&self) -> Result<(), InvalidScenario> {
        let value = |key, requirement| InvalidScenario::Value { key, requirement };
        for (key, p) in [
            ("faults.bit_error_rate", self.bit_error_rate),
            ("faults.drop_byte_rate", self.drop_byte_rate),
            ("faults.duplicate_byte_rate", self.duplicate_byte_rate),
        ] {
            if !(p.is_finite() && (0.0..=1.0).contains(&p)) {
                return Err(value(key, "a probability 0 ..= 1 per byte"));
            }
        }
        let p = self.stale_reply_rate;
        if !(p.is_finite() && (0.0..=1.0).contains(&p)) {
            return Err(value(
                "faults.stale_reply_rate",
                "a probability 0 ..= 1 per PARAM_VALUE",
            ));
        }
        for (key, r) in [
            ("faults.nak_param_set", self.nak_param_set),
            ("faults.silent_param_set", self.silent_param_set),
            ("faults.nak_commit", self.nak_commit),
            ("faults.silent_commit", self.silent_commit),
        ] {
            if !r.is_valid() {
                return Err(value(key, "a probability 0 ..= 1, \"always\" or \"never\""));
            }
        }
        if let Some(g) = &self.garbage_burst {
            if !non_negative(g.rate_per_s) {
                return Err(value("faults.garbage_burst.rate_per_s", ">= 0"));
            }
            if !(1..=4096).contains(&g.max_len) {
                return Err(value("faults.garbage_burst.max_len", "1 ..= 4096 bytes"));
            }
            if !(g.sync_probability.is_finite() && (0.0..=1.0).contains(&g.sync_probability)) {
                return Err(value("faults.garbage_burst.sync_probability", "0 ..= 1"));
            }
        }
        if let Some(s) = &self.stall {
            if !non_negative(s.rate_per_s) {
                return Err(value("faults.stall.rate_per_s", ">= 0"));
            }
            if !positive(s.duration_s) {
                return Err(value(
                    "faults.stall.duration_s",
                    "a positive number of seconds",
                ));
            }
        }
        for u in &self.unplug {
            check_window(&u.window(), "faults.unplug")?;
        }
        for r in &self.reboot {
            if !non_negative(r.at_s) {
                return Err(value("faults.reboot.at_s", "a time >= 0 s"));
            }
            if !non_negative(r.off_s) {
                return Err(value("faults.reboot.off_s", "a time >= 0 s"));
            }
            if let Some(e) = r.every_s {
                if !(e.is_finite() && e > r.off_s && e > 0.0) {
                    return Err(value("faults.reboot.every_s", "longer than off_s"));
                }
            }
        }
        if let Some(p) = &self.power_loss {
            if !non_negative(p.off_s) {
                return Err(value("faults.power_loss.off_s", "a time >= 0 s"));
            }
            if p.param_set == 0 {
                return Err(value("faults.power_loss.param_set", "counted from 1"));
            }
            if p.commit == 0 {
                return Err(value("faults.power_loss.commit", "counted from 1"));
            }
        }
        for m in &self.magnet {
            if m.field_ut.iter().any(|x| !x.is_finite()) {
                return Err(value("faults.magnet.field_ut", "3 finite numbers (µT)"));
            }
            match (m.at_s, m.duration_s, m.poses.is_empty()) {
                (Some(at_s), Some(duration_s), true) => check_window(
                    &Window {
                        at_s,
                        duration_s,
                        every_s: m.every_s,
                    },
                    "faults.magnet",
                )?,
                (None, None, false) if m.every_s.is_none() => {}
                _ => return Err(InvalidScenario::MagnetWhen),
            }
        }
        if let Some(r) = self.temperature_ramp_c_per_s {
            if !r.is_finite() {
                return Err(value("faults.temperature_ramp_c_per_s", "a finite number"));
            }
        }
        Ok(())
    }
}

/// Counts of everything injected, for comparing with what a host detected.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FaultCounters {
    /// Frames handed to the link (after stalls, unplugs and power-off, before byte faults).
    pub frames_transmitted: u64,
    /// Bytes with one bit flipped.
    pub bytes_flipped: u64,
    /// Bytes lost.
    pub bytes_dropped: u64,
    /// Bytes sent twice.
    pub bytes_duplicated: u64,
    /// Garbage bursts inserted between frames.
    pub garbage_bursts: u64,
    /// Garbage bytes inserted.
    pub garbage_bytes: u64,
    /// Of the garbage bursts, those containing a fake sync pair.
    pub garbage_fake_syncs: u64,
    /// Frames of which at least one byte was flipped, dropped or duplicated.
    pub frames_corrupted: u64,
    /// Of the corrupted frames, those whose only damage is a duplicated first or last byte: the frame
    /// itself arrives intact and a decoder accepts it (the extra byte is skipped). A host decoder
    /// therefore accepts `frames_transmitted - frames_corrupted + frames_corrupted_decodable` frames.
    pub frames_corrupted_decodable: u64,
    /// Stalls started.
    pub stalls: u64,
    /// Frames not sent because of a stall.
    pub frames_dropped_stall: u64,
    /// Unplugs started.
    pub unplugs: u64,
    /// Frames produced while unplugged (lost).
    pub frames_dropped_unplugged: u64,
    /// Spontaneous reboots (the `reboot` schedule and unplugs with `reboot = true`).
    pub reboots: u64,
    /// Power losses (`power_loss`).
    pub power_losses: u64,
    /// PARAM_SETs answered with an injected NAK.
    pub param_set_naks: u64,
    /// PARAM_SETs left unanswered.
    pub param_set_silenced: u64,
    /// PARAM_COMMITs answered with an injected NAK.
    pub commit_naks: u64,
    /// PARAM_COMMITs left unanswered.
    pub commit_silenced: u64,
    /// Measurements taken with an injected magnet near the module.
    pub magnet_samples: u64,
    /// Of the frames transmitted, the whole ones still queued for the host when an unplug destroyed the pty
    /// (the pty runner counts them): a host that reads slower than the simulator sends never sees them.
    pub frames_lost_queued: u64,
}

/// A small deterministic generator (SplitMix64): one per fault, seeded from the stream seed and the
/// fault's name.
#[derive(Debug, Clone)]
pub(crate) struct FaultRng(SplitMix64);

impl FaultRng {
    pub(crate) fn new(seed: u64, name: &str) -> Self {
        let mut s = next_seed(seed ^ 0xFA17_FA17_FA17_FA17);
        for b in name.bytes() {
            s = next_seed(s ^ u64::from(b));
        }
        Self(SplitMix64::new(s))
    }

    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [0, 1).
    pub(crate) fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// `true` with probability `p`.
    pub(crate) fn chance(&mut self, p: f64) -> bool {
        p > 0.0 && (p >= 1.0 || self.unit() < p)
    }

    /// Uniform in `0 .. n` (`n` > 0).
    pub(crate) fn below(&mut self, n: u64) -> u64 {
        self.next_u64() % n.max(1)
    }

    /// Exponential waiting time for a Poisson process of `rate_per_s`, µs (`u64::MAX` for rate 0).
    pub(crate) fn wait_us(&mut self, rate_per_s: f64) -> u64 {
        if !positive(rate_per_s) {
            return u64::MAX;
        }
        let u = 1.0 - self.unit(); // (0, 1]
        let s = -u.ln() / rate_per_s;
        (s * 1e6).round().clamp(1.0, 1e18) as u64
    }
}

fn us(s: f64) -> u64 {
    (s * 1e6).round().max(0.0) as u64
}

/// Start of the first occurrence of a (possibly repeated) window whose end is after `after_us`:
/// returns `(start, end)` µs, or `None` when every occurrence is over.
fn window_occurrence(
    at_s: f64,
    duration_s: f64,
    every_s: Option<f64>,
    after_us: u64,
) -> Option<(u64, u64)> {
    let (at, d) = (us(at_s), us(duration_s));
    match every_s.map(us) {
        None => (at + d > after_us).then_some((at, at + d)),
        Some(e) if e > 0 => {
            let k = if after_us < at + d {
                0
            } else {
                (after_us - at - d) / e + 1
            };
            let start = at + k * e;
            Some((start, start + d))
        }
        Some(_) => None,
    }
}

/// Whether `t_us` is inside a window.
pub(crate) fn in_window(at_s: f64, duration_s: f64, every_s: Option<f64>, t_us: u64) -> bool {
    window_occurrence(at_s, duration_s, every_s, t_us).is_some_and(|(s, e)| s <= t_us && t_us < e)
}

/// What the device must do at a fault event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum FaultEvent {
    /// Power off now for this long (µs), then boot.
    Reboot { off_us: u64 },
    /// The link is back; reboot if the module is bus powered.
    Replug { reboot: bool },
}

/// The running fault process of one simulator.
#[derive(Debug)]
pub(crate) struct FaultState {
    pub(crate) config: Faults,
    pub(crate) counters: FaultCounters,
    bit_rng: FaultRng,
    drop_rng: FaultRng,
    dup_rng: FaultRng,
    garbage_rng: FaultRng,
    stall_rng: FaultRng,
    command_rng: FaultRng,
    /// Next garbage burst, µs of simulation time.
    next_garbage_us: u64,
    /// Current or next stall `[start, end)`, µs; `started` once it was counted.
    stall: (u64, u64),
    stall_started: bool,
    /// Next start of every unplug entry, µs.
    next_unplug: Vec<Option<u64>>,
    /// Unplugged until this time (µs), and whether the module reboots at replug.
    unplugged: Option<(u64, bool)>,
    /// Next occurrence of every reboot entry, µs.
    next_reboot: Vec<Option<u64>>,
    /// PARAM_SETs received and PARAM_COMMIT writes started, for `power_loss`.
    pub(crate) param_sets_seen: u32,
    pub(crate) commits_started: u32,
    pub(crate) power_loss_done: bool,
    stale_rng: FaultRng,
    /// PARAM_VALUE frames since the last COMMIT_DONE (`replay_after_commit`).
    replay_log: Vec<Vec<u8>>,
    /// The last PARAM_VALUE frames (`stale_reply_rate`).
    stale_ring: std::collections::VecDeque<Vec<u8>>,
    /// Frames sent again by `replay_after_commit` or `stale_reply_rate`.
    pub(crate) frames_replayed: u64,
}

/// PARAM_VALUE frames a stale copy is drawn from.
const STALE_RING: usize = 64;

/// Whether an injected command fault applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum CommandFault {
    /// Handle normally.
    None,
    /// NAK `BUSY`, do nothing.
    Nak,
    /// Do nothing, no reply.
    Silent,
    /// Do it, but send no reply.
    SilentApplied,
}

/// The next occurrence after `t` of an event first at `at_s`, repeated every `every_s`.
fn next_occurrence(at_us: u64, every_s: Option<f64>) -> Option<u64> {
    let e = us(every_s?);
    (e > 0).then(|| at_us.saturating_add(e))
}

impl FaultState {
    pub(crate) fn new(config: &Faults, seed: u64) -> Self {
        let mut garbage_rng = FaultRng::new(seed, "garbage_burst");
        let mut stall_rng = FaultRng::new(seed, "stall");
        let next_garbage_us =
            garbage_rng.wait_us(config.garbage_burst.map_or(0.0, |g| g.rate_per_s));
        let stall = match config.stall {
            Some(s) => {
                let start = stall_rng.wait_us(s.rate_per_s);
                (start, start.saturating_add(us(s.duration_s)))
            }
            None => (u64::MAX, u64::MAX),
        };
        Self {
            config: config.clone(),
            counters: FaultCounters::default(),
            bit_rng: FaultRng::new(seed, "bit_error_rate"),
            drop_rng: FaultRng::new(seed, "drop_byte_rate"),
            dup_rng: FaultRng::new(seed, "duplicate_byte_rate"),
            garbage_rng,
            stall_rng,
            command_rng: FaultRng::new(seed, "commands"),
            next_garbage_us,
            stall,
            stall_started: false,
            next_unplug: config.unplug.iter().map(|u| Some(us(u.at_s))).collect(),
            unplugged: None,
            next_reboot: config.reboot.iter().map(|r| Some(us(r.at_s))).collect(),
            param_sets_seen: 0,
            commits_started: 0,
            power_loss_done: false,
            stale_rng: FaultRng::new(seed, "stale_reply_rate"),
            replay_log: Vec::new(),
            stale_ring: std::collections::VecDeque::new(),
            frames_replayed: 0,
        }
    }

    /// Whether the link is unplugged now.
    pub(crate) fn unplugged(&self) -> bool {
        self.unplugged.is_some()
    }

    /// Whether the device is stalled at `t_us`.
    fn stalled(&self, t_us: u64) -> bool {
        self.stall.0 <= t_us && t_us < self.stall.1
    }

    /// Time of the next fault event (reboot, unplug, replug, stall start or end, garbage burst), µs.
    pub(crate) fn next_event_us(&self) -> u64 {
        let mut next = self.next_garbage_us;
        if let Some((until, _)) = self.unplugged {
            next = next.min(until);
        }
        for t in self.next_unplug.iter().chain(&self.next_reboot).flatten() {
            next = next.min(*t);
        }
        if self.config.stall.is_some() {
            next = next.min(if self.stall_started {
                self.stall.1
            } else {
                self.stall.0
            });
        }
        next
    }

    /// Handles every fault event due at or before `t_us` (call with the value of
    /// [`next_event_us`](Self::next_event_us)); garbage bursts are appended to `out`, what the device must
    /// do is returned.
    pub(crate) fn take_events(&mut self, t_us: u64, out: &mut Vec<u8>) -> Vec<FaultEvent> {
        let mut events = Vec::new();
        // Replug before unplug: a repeated unplug may start right when the previous one ends.
        if let Some((until, reboot)) = self.unplugged {
            if until <= t_us {
                self.unplugged = None;
                events.push(FaultEvent::Replug { reboot });
            }
        }
        for (k, u) in self.config.unplug.iter().enumerate() {
            let Some(slot) = self.next_unplug.get_mut(k) else {
                continue;
            };
            if let Some(start) = *slot {
                if start <= t_us {
                    *slot = next_occurrence(start, u.every_s);
                    if self.unplugged.is_none() {
                        self.unplugged = Some((start.saturating_add(us(u.duration_s)), u.reboot));
                        self.counters.unplugs += 1;
                    }
                }
            }
        }
        for (k, r) in self.config.reboot.iter().enumerate() {
            let Some(slot) = self.next_reboot.get_mut(k) else {
                continue;
            };
            if let Some(at) = *slot {
                if at <= t_us {
                    *slot = next_occurrence(at, r.every_s);
                    events.push(FaultEvent::Reboot {
                        off_us: us(r.off_s),
                    });
                }
            }
        }
        if let Some(cfg) = self.config.stall {
            if !self.stall_started && self.stall.0 <= t_us {
                self.stall_started = true;
                self.counters.stalls += 1;
            }
            if self.stall_started && self.stall.1 <= t_us {
                let start = self
                    .stall
                    .1
                    .saturating_add(self.stall_rng.wait_us(cfg.rate_per_s));
                self.stall = (start, start.saturating_add(us(cfg.duration_s)));
                self.stall_started = false;
            }
        }
        if self.next_garbage_us <= t_us {
            self.garbage_burst(out);
        }
        events
    }

    /// One garbage burst (none while stalled or unplugged); draws the next one.
    fn garbage_burst(&mut self, out: &mut Vec<u8>) {
        let Some(cfg) = self.config.garbage_burst else {
            self.next_garbage_us = u64::MAX;
            return;
        };
        let at = self.next_garbage_us;
        self.next_garbage_us = at.saturating_add(self.garbage_rng.wait_us(cfg.rate_per_s));
        if self.unplugged() || self.stalled(at) {
            return;
        }
        let len = 1 + self.garbage_rng.below(cfg.max_len as u64) as usize;
        let mut burst: Vec<u8> = (0..len)
            .map(|_| self.garbage_rng.next_u64() as u8)
            .collect();
        if self.garbage_rng.chance(cfg.sync_probability) {
            let pos = self.garbage_rng.below(len as u64) as usize;
            burst.truncate(pos);
            burst.extend_from_slice(&compassd_protocol::SYNC);
            while burst.len() < len {
                burst.push(self.garbage_rng.next_u64() as u8);
            }
            self.counters.garbage_fake_syncs += 1;
        }
        self.counters.garbage_bursts += 1;
        self.counters.garbage_bytes += burst.len() as u64;
        out.extend_from_slice(&burst);
    }

    /// Passes one encoded frame through the link at simulation time `t_us`, with the replays of a buffering
    /// link (a late copy of an earlier PARAM_VALUE before it, every PARAM_VALUE since the last COMMIT_DONE
    /// after a COMMIT_DONE). Returns whether the frame itself was transmitted.
    pub(crate) fn transmit(&mut self, t_us: u64, frame: &[u8], out: &mut Vec<u8>) -> bool {
        let kind = frame.get(3).copied();
        let param_value = kind == Some(compassd_protocol::MessageType::ParamValue as u8);
        if param_value {
            let p = self.config.stale_reply_rate;
            if p > 0.0 {
                if !self.stale_ring.is_empty() && self.stale_rng.chance(p) {
                    let k = self.stale_rng.below(self.stale_ring.len() as u64) as usize;
                    if let Some(copy) = self.stale_ring.get(k).cloned() {
                        self.frames_replayed += 1;
                        self.transmit_one(t_us, &copy, out);
                    }
                }
                if self.stale_ring.len() == STALE_RING {
                    self.stale_ring.pop_front();
                }
                self.stale_ring.push_back(frame.to_vec());
            }
            if self.config.replay_after_commit {
                self.replay_log.push(frame.to_vec());
            }
        }
        let sent = self.transmit_one(t_us, frame, out);
        if kind == Some(compassd_protocol::MessageType::CommitDone as u8)
            && self.config.replay_after_commit
        {
            for copy in std::mem::take(&mut self.replay_log) {
                self.frames_replayed += 1;
                self.transmit_one(t_us, &copy, out);
            }
        }
        sent
    }

    /// One frame through the link: lost in a stall or while unplugged, else byte faults applied.
    fn transmit_one(&mut self, t_us: u64, frame: &[u8], out: &mut Vec<u8>) -> bool {
        if self.unplugged() {
            self.counters.frames_dropped_unplugged += 1;
            return false;
        }
        if self.stalled(t_us) {
            self.counters.frames_dropped_stall += 1;
            return false;
        }
        self.counters.frames_transmitted += 1;
        let (ber, drop, dup) = (
            self.config.bit_error_rate,
            self.config.drop_byte_rate,
            self.config.duplicate_byte_rate,
        );
        if ber <= 0.0 && drop <= 0.0 && dup <= 0.0 {
            out.extend_from_slice(frame);
            return true;
        }
        // Damage anywhere, and damage other than a duplicated first or last byte (which leaves the frame
        // itself intact: a decoder skips the extra byte and still accepts it).
        let (mut corrupted, mut destroyed) = (false, false);
        let last = frame.len().saturating_sub(1);
        for (i, &b) in frame.iter().enumerate() {
            if self.drop_rng.chance(drop) {
                self.counters.bytes_dropped += 1;
                corrupted = true;
                destroyed = true;
                continue;
            }
            let mut b = b;
            if self.bit_rng.chance(ber) {
                b ^= 1 << self.bit_rng.below(8);
                self.counters.bytes_flipped += 1;
                corrupted = true;
                destroyed = true;
            }
            out.push(b);
            if self.dup_rng.chance(dup) {
                out.push(b);
                self.counters.bytes_duplicated += 1;
                corrupted = true;
                destroyed |= i != 0 && i != last;
            }
        }
        if corrupted {
            self.counters.frames_corrupted += 1;
            if !destroyed {
                self.counters.frames_corrupted_decodable += 1;
            }
        }
        true
    }

    /// Decides the fault for a PARAM_SET or PARAM_COMMIT.
    pub(crate) fn command_fault(&mut self, commit: bool) -> CommandFault {
        let (nak, silent) = if commit {
            (self.config.nak_commit, self.config.silent_commit)
        } else {
            (self.config.nak_param_set, self.config.silent_param_set)
        };
        if self.command_rng.chance(nak.probability()) {
            if commit {
                self.counters.commit_naks += 1;
            } else {
                self.counters.param_set_naks += 1;
            }
            return CommandFault::Nak;
        }
        if self.command_rng.chance(silent.probability()) {
            if commit {
                self.counters.commit_silenced += 1;
            } else {
                self.counters.param_set_silenced += 1;
            }
            return if self.config.silent_applies {
                CommandFault::SilentApplied
            } else {
                CommandFault::Silent
            };
        }
        CommandFault::None
    }

    /// The injected magnet field at `t_us` in station `pose` (when still there), µT in body axes.
    pub(crate) fn magnet_ut(&self, t_us: u64, pose: Option<usize>) -> Option<[f64; 3]> {
        let mut sum = [0.0; 3];
        let mut any = false;
        for m in &self.config.magnet {
            let on = match (m.at_s, m.duration_s) {
                (Some(a), Some(d)) => in_window(a, d, m.every_s, t_us),
                _ => pose.is_some_and(|p| m.poses.contains(&p)),
            };
            if on {
                any = true;
                for (s, f) in sum.iter_mut().zip(m.field_ut) {
                    *s += f;
                }
            }
        }
        any.then_some(sum)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_repeat_and_end() {
        assert_eq!(
            window_occurrence(1.0, 0.5, None, 0),
            Some((1_000_000, 1_500_000))
        );
        assert_eq!(window_occurrence(1.0, 0.5, None, 1_500_000), None);
        assert_eq!(
            window_occurrence(1.0, 0.5, Some(2.0), 1_500_000),
            Some((3_000_000, 3_500_000))
        );
        assert!(in_window(1.0, 0.5, Some(2.0), 3_200_000));
        assert!(!in_window(1.0, 0.5, Some(2.0), 2_200_000));
    }

    #[test]
    fn rates_parse() -> Result<(), Box<dyn std::error::Error>> {
        #[derive(Deserialize)]
        struct T {
            a: FaultRate,
            b: FaultRate,
            c: FaultRate,
        }
        let t: T = toml::from_str("a = \"always\"\nb = 0.25\nc = \"never\"\n")?;
        assert_eq!(
            (t.a, t.b, t.c),
            (
                FaultRate::Always,
                FaultRate::Probability(0.25),
                FaultRate::Never
            )
        );
        assert!(toml::from_str::<T>("a = \"often\"\nb = 1\nc = 0\n").is_err());
        Ok(())
    }
}
