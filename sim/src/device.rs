//! The device state machine: host bytes in, device bytes out, simulated time advanced explicitly.
//!
//! Nothing here touches a port or a clock, so every behaviour of docs/protocol.md can be tested by calling
//! [`Simulator::handle_bytes`] and [`Simulator::tick`] directly; the pty runner only moves bytes and maps
//! wall time to device time. The two parameter files it does touch (flash and truth) are small and written
//! synchronously, as a device's own flash write would block its main loop.

use compassd_model::heading::{attitude, wrap_360};
use compassd_protocol::{
    encode_as, frame_crc, Ack, CommitDone, DecodeError, Decoder, DeviceError, DeviceInfo,
    ErrorCode, FirmwareVersion, Frame, Header, Heading, HeadingFlags, Message, Nak, ParamBank,
    ParamGet, ParamImage, ParamImageV2, ParamValue, Sample, SampleStatus, Status, StreamCommand,
    StreamSet, Version, FRAME_OVERHEAD, MAX_FRAME_LEN, PARAM_COUNT, PARAM_COUNT_V2,
    PARAM_SCHEMA_VERSION, PARAM_SCHEMA_VERSION_V2, SYNC, TRUE_HEADING_UNKNOWN,
};
use compassd_truth::{
    TruthModule, TruthSample, NOMINAL_ACCEL_COUNTS_PER_MPS2, NOMINAL_MAG_COUNTS_PER_UT,
};
use nalgebra::Vector3;

use super::faults::{CommandFault, FaultCounters, FaultEvent, FaultState, PowerLossPoint};
use super::flash::{BootImage, FlashStore};
use super::motion::MotionSource;
use super::truthlog::TruthLog;
use super::{SimConfig, SimError};
use crate::rates::{MAX_RATE_HZ, MIN_RATE_HZ};

/// HEADING_VALID is cleared when |pitch| is within this of 90°: heading is undefined there (4.12.1).
const PITCH_UNDEFINED_DEG: f64 = 0.5;

/// Snapshot of the device's counters, as STATUS reports them.
pub type DeviceStatus = Status;

/// The simulated module.
#[derive(Debug)]
pub struct Simulator {
    info: DeviceInfo,
    /// The images as schema v2 holds them; a schema-1 device keeps the temperature slots at factory values
    /// and reports, checks and stores only the first 26.
    factory: ParamImageV2,
    committed: ParamImageV2,
    staged: ParamImageV2,
    /// The parameter schema the device implements (1 or 2, `device.param_schema`).
    schema: u16,
    generation: u64,
    flash: Option<FlashStore>,
    error: DeviceError,
    write_protected: bool,
    /// Duration of a commit's flash write, µs (0: synchronous).
    flash_write_us: u64,
    /// A commit being written: the image, when the write ends (µs), whether COMMIT_DONE is sent (an injected
    /// silence keeps it).
    writing: Option<(ParamImageV2, u64, bool)>,
    /// The decoder's clock: device time `now_us` is `epoch + now_us` for its idle flush (docs/protocol.md 2.2).
    epoch: std::time::Instant,
    /// T_idle in device time: 50 ms of wall time × the runner's speed, so that a host's frame split across two
    /// reads at a high speed-up is not taken for an idle gap.
    idle_timeout: std::time::Duration,

    decoder: Decoder,
    /// The protocol version it speaks (`device.protocol`): 1.2 names the request in every reply.
    protocol: Version,
    /// The sequence number of the PARAM_COMMIT being written, for its COMMIT_DONE (1.2).
    commit_seq: u16,
    /// Last received bytes, to recover the sequence number of a frame with a too-short payload (the
    /// decoder's error does not carry it, but the NAK must echo it).
    recent_rx: Vec<u8>,
    tx_seq: u16,

    streams: StreamSet,
    rate_hz: u16,
    heading_rate_hz: f64,
    heading_every: u32,
    motion: MotionSource,
    counter: u32,
    now_us: u64,
    status_interval_us: u64,
    next_status_us: u64,
    samples_dropped: u32,
    dropped_since_sent: bool,
    truth: Option<TruthLog>,

    /// Injected faults and their counters.
    faults: FaultState,
    /// Simulation time of the last boot, µs (device timestamps and uptime count from here).
    boot_us: u64,
    /// Reboots and power losses so far.
    boots: u32,
    /// Powered off until this simulation time (µs), then it boots.
    off_until_us: Option<u64>,
    /// Power-up streaming configuration, restored at every boot.
    boot_streams: StreamSet,
    boot_rate_hz: u16,
    /// Encoding buffer of one frame.
    scratch: Vec<u8>,
    /// |a| (m/s², committed parameters) of the samples of the last second, for ACCEL_DYNAMIC (4.12.1).
    accel_window: std::collections::VecDeque<(u64, f64)>,
    /// The running references (F_ref µT, dip_ref °) of FIELD_ANOMALY, from the first sample without
    /// ACCEL_DYNAMIC after power-up.
    field_reference: Option<(f64, f64)>,
    /// Sequence numbers of the last DEVICE_INFO_REQUESTs (`handshake_seqs`).
    handshake_seqs: Vec<u16>,
}

/// Reads the committed image as the device does at boot: (image, generation, error). A schema-2 device that
/// finds a v1 image (its firmware was upgraded) keeps it with factory temperature slots; a schema-1 device
/// keeps the first 26 slots of a v2 image.
fn boot_image(
    flash: Option<&FlashStore>,
    factory: ParamImageV2,
    schema: u16,
) -> (ParamImageV2, u64, DeviceError) {
    match flash.map(FlashStore::boot) {
        None | Some(BootImage::Empty) => (factory, 0, DeviceError::None),
        Some(BootImage::Valid {
            image,
            v2,
            generation,
        }) => {
            let image = match v2 {
                Some(v2) if schema >= PARAM_SCHEMA_VERSION_V2 => *v2,
                _ => ParamImageV2::from_v1(image),
            };
            (image, generation, DeviceError::None)
        }
        Some(BootImage::Corrupt) => {
            tracing::warn!("simulated flash is corrupt: factory parameters in use");
            (factory, 0, DeviceError::ParamStoreCorrupt)
        }
    }
}

impl Simulator {
    /// Powers the device up: reads the flash (staged = committed), opens the truth file.
    pub fn new(config: &SimConfig) -> Result<Self, SimError> {
        let scenario = &config.scenario;
        let dev = &scenario.device;
        let (major, minor, patch) = dev.firmware_version();
        let protocol = match dev.protocol.as_str() {
            "1.0" => Version::new(1, 0),
            "1.1" => Version::new(1, 1),
            _ => Version::CURRENT,
        };
        let info = DeviceInfo {
            model: DeviceInfo::model_field(&dev.model),
            serial: dev.serial,
            firmware: FirmwareVersion {
                major,
                minor,
                patch,
            },
            protocol_version: protocol,
            accel_counts_per_ms2: NOMINAL_ACCEL_COUNTS_PER_MPS2 as f32,
            mag_counts_per_ut: NOMINAL_MAG_COUNTS_PER_UT as f32,
            param_schema_version: if dev.param_schema == PARAM_SCHEMA_VERSION_V2 {
                PARAM_SCHEMA_VERSION_V2
            } else {
                PARAM_SCHEMA_VERSION
            },
            param_count: if dev.param_schema == PARAM_SCHEMA_VERSION_V2 {
                PARAM_COUNT_V2 as u16
            } else {
                PARAM_COUNT as u16
            },
            // A 1.0 device's DEVICE_INFO ends after `param_count`.
            supported_rates: (protocol.minor() >= 1).then(crate::rates::supported_rates),
        };
        let factory = ParamImageV2::factory(info.accel_counts_per_ms2, info.mag_counts_per_ut);
        let schema = info.param_schema_version;
        // 1.0 firmware has no idle flush (docs/protocol.md 2.2 came with 1.1): an hour is never.
        let idle_timeout = if protocol.minor() >= 1 {
            compassd_protocol::DEFAULT_IDLE_TIMEOUT.mul_f64(config.speed.clamp(1.0, 10_000.0))
        } else {
            std::time::Duration::from_secs(3600)
        };
        let flash = config.flash_path.as_ref().map(FlashStore::new);
        let (committed, generation, error) = boot_image(flash.as_ref(), factory, schema);
        let truth = match &config.truth_path {
            Some(p) => Some(
                TruthLog::create(
                    p,
                    scenario
                        .vehicle
                        .map(|v| (v, scenario.truth_module().environment)),
                )
                .map_err(|source| SimError::TruthFile {
                    path: p.clone(),
                    source,
                })?,
            ),
            None => None,
        };
        let rate_hz = dev.rate_hz.clamp(MIN_RATE_HZ, MAX_RATE_HZ);
        let boot_streams = if dev.autostart {
            StreamSet::SAMPLE | StreamSet::HEADING
        } else {
            StreamSet::EMPTY
        };
        let mut sim = Self {
            info,
            factory,
            committed,
            staged: committed,
            schema,
            generation,
            flash,
            error,
            write_protected: dev.write_protected,
            flash_write_us: us_of(dev.flash_write_s),
            writing: None,
            epoch: std::time::Instant::now(),
            idle_timeout,
            decoder: Decoder::with_idle_timeout(idle_timeout),
            protocol,
            commit_seq: 0,
            recent_rx: Vec::new(),
            tx_seq: 0,
            streams: boot_streams,
            rate_hz,
            heading_rate_hz: dev.heading_rate_hz,
            heading_every: 1,
            motion: MotionSource::new(scenario, config.seed, rate_hz),
            counter: 0,
            now_us: 0,
            status_interval_us: (dev.status_interval_s * 1e6).round().max(1.0) as u64,
            next_status_us: 0,
            samples_dropped: 0,
            dropped_since_sent: false,
            truth,
            faults: FaultState::new(&scenario.faults, config.seed),
            boot_us: 0,
            boots: 0,
            off_until_us: None,
            boot_streams,
            boot_rate_hz: rate_hz,
            scratch: Vec::with_capacity(MAX_FRAME_LEN),
            accel_window: std::collections::VecDeque::new(),
            field_reference: None,
            handshake_seqs: Vec::new(),
        };
        sim.update_heading_decimation();
        Ok(sim)
    }

    /// What DEVICE_INFO reports.
    pub fn device_info(&self) -> &DeviceInfo {
        &self.info
    }

    /// The factory image of this device (section 5.4).
    pub fn factory_image(&self) -> &ParamImage {
        &self.factory.v1
    }

    /// The committed image (used for HEADING).
    pub fn committed(&self) -> &ParamImage {
        &self.committed.v1
    }

    /// The committed image with the temperature slots of schema v2 (factory values on a schema-1 device).
    pub fn committed_v2(&self) -> &ParamImageV2 {
        &self.committed
    }

    /// The staged image (edited by PARAM_SET).
    pub fn staged(&self) -> &ParamImage {
        &self.staged.v1
    }

    /// The image's CRC as this device's schema defines it (docs/protocol.md 5.3, 5.6).
    fn image_crc(&self, image: &ParamImageV2) -> u32 {
        if self.schema >= PARAM_SCHEMA_VERSION_V2 {
            image.crc32c()
        } else {
            image.v1.crc32c()
        }
    }

    /// The simulated module (the truth behind the samples).
    pub fn module(&self) -> &TruthModule {
        self.motion.module()
    }

    /// Simulation time of the last [`tick`](Self::tick), µs since the simulator started (not reset by
    /// reboots; see [`uptime_us`](Self::uptime_us) for the device's own clock).
    pub fn now_us(&self) -> u64 {
        self.now_us
    }

    /// Device time since the last boot, µs: what SAMPLE timestamps and STATUS uptime count.
    pub fn uptime_us(&self) -> u64 {
        self.now_us.saturating_sub(self.boot_us)
    }

    /// Reboots and power losses so far (the truth file's `boot` column).
    pub fn boots(&self) -> u32 {
        self.boots
    }

    /// Whether the device is powered (false between a power loss or reboot with `off_s` and its boot).
    pub fn powered(&self) -> bool {
        self.off_until_us.is_none()
    }

    /// Whether the link is plugged in (false during a `faults.unplug` window). The pty runner closes the
    /// pseudo-terminal while it is false.
    pub fn plugged_in(&self) -> bool {
        !self.faults.unplugged()
    }

    /// Everything injected so far.
    pub fn fault_counters(&self) -> FaultCounters {
        self.faults.counters
    }

    /// Counts `frames` transmitted frames that an unplug destroyed in the host-side queue.
    pub fn count_frames_lost_queued(&mut self, frames: u64) {
        self.faults.counters.frames_lost_queued += frames;
    }

    /// Running streams.
    pub fn streams(&self) -> StreamSet {
        self.streams
    }

    /// The FIELD_ANOMALY references (|m| µT, dip °) as they stand (4.12.1); `None` before the first sample
    /// without ACCEL_DYNAMIC since power-up.
    pub fn field_reference(&self) -> Option<(f64, f64)> {
        self.field_reference
    }

    /// The ACCEL_DYNAMIC window (4.12.1): the samples of the last second, as (timestamp µs, |a| m/s²).
    pub fn accel_window(&self) -> impl Iterator<Item = (u64, f64)> + '_ {
        self.accel_window.iter().copied()
    }

    /// The sequence numbers of the DEVICE_INFO_REQUESTs received, oldest first (the last 64): each host session
    /// starts with one, at its own random sequence number (docs/protocol.md 3).
    pub fn handshake_seqs(&self) -> &[u16] {
        &self.handshake_seqs
    }

    /// Frames the link sent again (`faults.replay_after_commit`, `faults.stale_reply_rate`).
    pub fn frames_replayed(&self) -> u64 {
        self.faults.frames_replayed
    }

    /// The protocol version the device speaks (`device.protocol`).
    pub fn protocol_version(&self) -> Version {
        self.protocol
    }

    /// Measurement rate, Hz.
    pub fn rate_hz(&self) -> u16 {
        self.rate_hz
    }

    /// The counters STATUS would report now.
    pub fn status(&self) -> DeviceStatus {
        let st = self.decoder.stats();
        Status {
            error: self.error,
            uptime_s: (self.uptime_us() / 1_000_000) as u32,
            rx_frames_ok: st.frames_ok() as u32,
            rx_bad_crc: st.bad_crc() as u32,
            rx_framing_errors: (st.payload_too_long()
                + st.unsupported_version()
                + st.payload_too_short()) as u32,
            samples_dropped: self.samples_dropped,
        }
    }

    /// Flushes the truth file (also done once per second of device time and on drop).
    pub fn flush_truth(&mut self) -> std::io::Result<()> {
        self.truth.as_mut().map_or(Ok(()), TruthLog::flush)
    }

    /// Feeds bytes received from the host; returns the replies to send, in order. A device that is off or
    /// unplugged hears nothing.
    pub fn handle_bytes(&mut self, bytes: &[u8]) -> Vec<u8> {
        if !self.powered() || !self.plugged_in() {
            return Vec::new();
        }
        self.recent_rx.extend_from_slice(bytes);
        let keep = 2 * MAX_FRAME_LEN;
        if self.recent_rx.len() > keep {
            let cut = self.recent_rx.len() - keep;
            self.recent_rx.drain(..cut);
        }
        let now = self.decoder_now();
        let items: Vec<_> = self.decoder.handle_bytes(bytes, now).collect();
        let mut out = Vec::new();
        let boots = self.boots;
        for item in items {
            if !self.powered() || self.boots != boots {
                break; // a power loss: the rest of the input went to a device that was resetting
            }
            self.handle_item(item, &mut out);
        }
        out
    }

    /// The decoder's idea of now: device time on the fixed epoch.
    fn decoder_now(&self) -> std::time::Instant {
        self.epoch + std::time::Duration::from_micros(self.now_us)
    }

    /// One decoded item: a frame to act on, or a rejection to answer (too short, another major) or only
    /// count (bad CRC, oversize length, reserved bits, idle flush).
    fn handle_item(&mut self, item: Result<Frame, DecodeError>, out: &mut Vec<u8>) {
        match item {
            Ok(frame) => self.handle_frame(frame, out),
            Err(DecodeError::PayloadTooShort { msg_type, len, .. }) => {
                let seq = find_short_frame_seq(&self.recent_rx, msg_type, len).unwrap_or(0);
                self.reply(
                    seq,
                    &Message::Nak(Nak {
                        msg_type,
                        seq,
                        code: ErrorCode::MalformedPayload,
                    }),
                    out,
                );
            }
            // A CRC-valid frame of another major: answered in our own version, acted on in nothing
            // else (docs/protocol.md 6).
            Err(DecodeError::UnsupportedVersion { msg_type, seq, .. }) => {
                self.reply(
                    seq,
                    &Message::Nak(Nak {
                        msg_type,
                        seq,
                        code: ErrorCode::UnsupportedVersion,
                    }),
                    out,
                );
            }
            // Bad CRC, oversize length, reserved bits, idle flushes: counted by the decoder, never answered.
            Err(_) => {}
        }
    }

    /// Advances device time to `now_us` and returns every frame due up to then (samples, headings, status),
    /// in time order.
    pub fn tick(&mut self, now_us: u64) -> Vec<u8> {
        self.tick_with_budget(now_us, usize::MAX)
    }

    /// Like [`tick`](Self::tick), but SAMPLE and HEADING frames that would take the output beyond
    /// `budget` bytes are dropped (SAMPLEs are counted in STATUS `samples_dropped` and flagged on the next
    /// SAMPLE sent), as a device does when its link cannot keep up. STATUS is never dropped.
    pub fn tick_with_budget(&mut self, now_us: u64, budget: usize) -> Vec<u8> {
        let mut out = Vec::new();
        let now_us = now_us.max(self.now_us);
        loop {
            let t_meas = self.motion.next_time_us();
            let t_status = if self.powered() {
                self.next_status_us
            } else {
                u64::MAX
            };
            let t_fault = self.faults.next_event_us();
            let t_boot = self.off_until_us.unwrap_or(u64::MAX);
            let t_write = match self.writing {
                Some((_, done_us, _)) if self.powered() => done_us,
                _ => u64::MAX,
            };
            if t_meas.min(t_status).min(t_fault).min(t_boot).min(t_write) > now_us {
                break;
            }
            if t_write <= t_meas.min(t_status).min(t_fault).min(t_boot) {
                self.now_us = self.now_us.max(t_write);
                if let Some((image, _, reply)) = self.writing.take() {
                    self.finish_commit(image, reply, &mut out);
                }
            } else if t_fault <= t_meas.min(t_status).min(t_boot) {
                self.now_us = self.now_us.max(t_fault);
                for event in self.faults.take_events(t_fault, &mut out) {
                    match event {
                        FaultEvent::Reboot { off_us } => {
                            self.faults.counters.reboots += 1;
                            self.power_off(off_us, &mut out);
                        }
                        FaultEvent::Replug { reboot: true } => {
                            self.faults.counters.reboots += 1;
                            self.power_off(0, &mut out);
                        }
                        FaultEvent::Replug { reboot: false } => {}
                    }
                }
            } else if t_boot <= t_meas.min(t_status) {
                self.now_us = self.now_us.max(t_boot);
                self.boot(&mut out);
            } else if !self.powered() {
                // Off: the module moves on, nothing is measured.
                self.now_us = self.now_us.max(t_meas);
                self.motion.next();
            } else if t_status <= t_meas {
                self.now_us = self.now_us.max(t_status);
                self.next_status_us = t_status + self.status_interval_us;
                let status = self.status();
                self.send(&Message::Status(status), &mut out);
            } else {
                self.now_us = self.now_us.max(t_meas);
                self.measure(budget, &mut out);
            }
        }
        self.now_us = now_us;
        // The idle flush of the receiver (docs/protocol.md 2.2): a false header stops holding the host's
        // command once the line has been quiet for T_idle.
        if self.powered() && self.plugged_in() {
            self.decoder.handle_timeout(self.decoder_now());
            while let Some(item) = self.decoder.next_frame() {
                self.handle_item(item, &mut out);
            }
        }
        out
    }

    /// Power goes away: `off_us` later (at once for 0) the device boots. Staged values, counters and
    /// stream settings are lost; the flash keeps the committed image.
    fn power_off(&mut self, off_us: u64, out: &mut Vec<u8>) {
        if off_us == 0 {
            self.boot(out);
        } else {
            self.off_until_us = Some(self.now_us.saturating_add(off_us));
        }
    }

    /// Power-up after a reboot or power loss: the committed image is read back from flash (RAM keeps it
    /// when there is no flash file), staged = committed, sequence numbers, sample counter and device clock
    /// restart, streams restart at the power-up configuration, and a STATUS is sent at once.
    fn boot(&mut self, out: &mut Vec<u8>) {
        self.off_until_us = None;
        // A write cut by the power loss never switched slots: the old image stays in force.
        self.writing = None;
        self.boots = self.boots.wrapping_add(1);
        self.boot_us = self.now_us;
        if self.flash.is_some() {
            let (committed, generation, error) =
                boot_image(self.flash.as_ref(), self.factory, self.schema);
            self.committed = committed;
            self.generation = generation;
            self.error = error;
        } else if self.error != DeviceError::ParamStoreCorrupt {
            self.error = DeviceError::None;
        }
        self.staged = self.committed;
        self.decoder = Decoder::with_idle_timeout(self.idle_timeout);
        self.accel_window.clear();
        self.field_reference = None;
        self.recent_rx.clear();
        self.tx_seq = 0;
        self.counter = 0;
        self.streams = self.boot_streams;
        // The sampling timer starts at boot: the first measurement is now, at the power-up rate.
        self.motion.restart_at(self.boot_rate_hz, self.now_us);
        self.rate_hz = self.boot_rate_hz;
        self.update_heading_decimation();
        self.samples_dropped = 0;
        self.dropped_since_sent = false;
        self.next_status_us = self.now_us.saturating_add(self.status_interval_us);
        let status = self.status();
        self.send(&Message::Status(status), out);
    }

    /// One measurement: truth row, SAMPLE and maybe HEADING.
    fn measure(&mut self, budget: usize, out: &mut Vec<u8>) {
        let (t_us, mut truth, pose) = self.motion.next_with_pose();
        if let Some(field) = self.faults.magnet_ut(t_us, pose) {
            // The reading is affine in the field: the magnet adds the same counts at any attitude.
            let m = self.motion.module();
            let zero = Vector3::zeros();
            let delta = m.mag_reading(&zero, &Vector3::from(field)) - m.mag_reading(&zero, &zero);
            truth.raw.mag.set = (truth.raw.mag.set + delta).map(f64::round);
            truth.raw.mag.reset = (truth.raw.mag.reset - delta).map(f64::round);
            truth.disturbed = true;
            self.faults.counters.magnet_samples += 1;
        }
        let t_us = t_us.saturating_sub(self.boot_us);
        let counter = self.counter;
        self.counter = self.counter.wrapping_add(1);
        if let Some(log) = self.truth.as_mut() {
            if let Err(e) = log.write(counter, t_us, &truth, self.boots) {
                tracing::warn!("cannot write the truth file any more ({e}); truth logging stopped");
                self.truth = None;
            }
        }
        let sample = self.sample_of(t_us, counter, &truth);
        let conditions = self.update_conditions(&sample);
        if self.streams.contains(StreamSet::SAMPLE) {
            if self.send_within(&Message::Sample(sample), budget, out) {
                self.dropped_since_sent = false;
            } else {
                self.samples_dropped = self.samples_dropped.wrapping_add(1);
                self.dropped_since_sent = true;
            }
        }
        if self.streams.contains(StreamSet::HEADING) && counter % self.heading_every == 0 {
            let heading = self.heading_of(&sample, conditions);
            self.send_within(&Message::Heading(heading), budget, out);
        }
    }

    /// The SAMPLE the device reports for a truth sample: counts rounded to i16 with saturation.
    fn sample_of(&self, t_us: u64, counter: u32, truth: &TruthSample) -> Sample {
        let raw = &truth.raw;
        let (accel, accel_sat) = counts3(&raw.accel);
        let (set, set_sat) = counts3(&raw.mag.set);
        let (reset, reset_sat) = counts3(&raw.mag.reset);
        let mut status = SampleStatus::EMPTY;
        if accel_sat {
            status = status | SampleStatus::ACCEL_SATURATED;
        }
        if set_sat || reset_sat {
            status = status | SampleStatus::MAG_SATURATED;
        }
        if self.staged != self.committed {
            status = status | SampleStatus::PARAMS_STAGED;
        }
        if self.calibration_valid() {
            status = status | SampleStatus::CALIBRATION_VALID;
        }
        if self.dropped_since_sent {
            status = status | SampleStatus::SAMPLES_DROPPED;
        }
        let temperature_raw = (raw.temperature_c * 100.0)
            .round()
            .clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16;
        Sample {
            timestamp_us: t_us as u32,
            counter,
            accel_raw: accel,
            mag_set_raw: set,
            mag_reset_raw: reset,
            temperature_raw,
            status,
        }
    }

    /// CALIBRATION_VALID (4.12.1): the committed image passed its CRC check (the flash boot, or the commit
    /// that installed it) and its `calibration_id` is not 0.
    fn calibration_valid(&self) -> bool {
        self.committed.v1.calibration_id() != 0 && self.error != DeviceError::ParamStoreCorrupt
    }

    /// ACCEL_DYNAMIC for this sample, and the FIELD_ANOMALY references moved on (4.12.1): every sample
    /// counts, HEADING or not, with the committed parameters.
    fn update_conditions(&mut self, s: &Sample) -> (bool, Option<(f64, f64)>) {
        // No solution (5.6: a temperature denominator ≤ 0.5): nothing to measure conditions with.
        let Some((a, m)) = self.committed.correct_sample(s) else {
            return (false, self.field_reference);
        };
        let (a, m) = (Vector3::from(a), Vector3::from(m));
        let t_us = u64::from(s.timestamp_us);
        let window_us = (HeadingFlags::ACCEL_DYNAMIC_WINDOW_S * 1e6) as u64;
        self.accel_window.push_back((t_us, a.norm()));
        while self
            .accel_window
            .front()
            .is_some_and(|(t, _)| t_us.saturating_sub(*t) > window_us || *t > t_us)
        {
            self.accel_window.pop_front();
        }
        let n = self.accel_window.len() as f64;
        let mean = self.accel_window.iter().map(|(_, x)| x).sum::<f64>() / n;
        let var = self
            .accel_window
            .iter()
            .map(|(_, x)| (x - mean).powi(2))
            .sum::<f64>()
            / n;
        let dynamic = HeadingFlags::accel_dynamic(a.norm(), var.sqrt());
        let reference = self.field_reference;
        if !dynamic {
            if let Some(att) = attitude(&a, &m) {
                let alpha =
                    (1.0 / f64::from(self.rate_hz.max(1))) / HeadingFlags::FIELD_REFERENCE_TAU_S;
                self.field_reference = Some(match self.field_reference {
                    None => (att.field, att.dip_deg),
                    Some((f, d)) => (f + alpha * (att.field - f), d + alpha * (att.dip_deg - d)),
                });
            }
        }
        // The anomaly is judged against the references as they were before this sample.
        (dynamic, reference)
    }

    /// [`heading_of`](Self::heading_of) without condition history (no ACCEL_DYNAMIC, no references yet), for
    /// the tests of the solution's own rules.
    #[cfg(test)]
    pub(crate) fn heading_without_history(&self, s: &Sample) -> Heading {
        self.heading_of(s, (false, None))
    }

    /// The device's own solution for a sample, from the COMMITTED parameters only, with the condition flags
    /// of 4.12.1 (`conditions` from [`update_conditions`](Self::update_conditions)).
    fn heading_of(&self, s: &Sample, conditions: (bool, Option<(f64, f64)>)) -> Heading {
        let (dynamic, reference) = conditions;
        let p = &self.committed;
        let corrected = p.correct_sample(s);
        let mut flags = HeadingFlags::EMPTY;
        if self.calibration_valid() {
            flags = flags | HeadingFlags::CALIBRATION_VALID;
        }
        if dynamic {
            flags = flags | HeadingFlags::ACCEL_DYNAMIC;
        }
        let mut h = Heading {
            timestamp_us: s.timestamp_us,
            counter: s.counter,
            heading_raw: 0,
            true_heading_raw: TRUE_HEADING_UNKNOWN,
            roll_raw: 0,
            pitch_raw: 0,
            field_raw: 0,
            dip_raw: 0,
            flags,
        };
        // 5.6: a temperature denominator ≤ 0.5 leaves no solution: HEADING_VALID clear, FIELD_ANOMALY set.
        let Some((a, m)) = corrected else {
            h.flags = flags | HeadingFlags::FIELD_ANOMALY;
            return h;
        };
        let Some(att) = attitude(&Vector3::from(a), &Vector3::from(m)) else {
            return h;
        };
        if HeadingFlags::tilt_limit(att.roll_deg, att.pitch_deg) {
            flags = flags | HeadingFlags::TILT_LIMIT;
        }
        if 90.0 - att.pitch_deg.abs() > PITCH_UNDEFINED_DEG {
            flags = flags | HeadingFlags::HEADING_VALID;
        }
        if HeadingFlags::field_anomaly(att.field, att.dip_deg, reference) {
            flags = flags | HeadingFlags::FIELD_ANOMALY;
        }
        h.heading_raw = centideg_360(att.heading_deg);
        h.true_heading_raw = p.v1.declination_deg().map_or(TRUE_HEADING_UNKNOWN, |d| {
            centideg_360(att.heading_deg + f64::from(d))
        });
        h.roll_raw = centi_i16(att.roll_deg, 18000);
        h.pitch_raw = centi_i16(att.pitch_deg, 9000);
        h.field_raw = (att.field * 100.0).round().clamp(0.0, f64::from(u16::MAX)) as u16;
        h.dip_raw = centi_i16(att.dip_deg, 9000);
        h.flags = flags;
        h
    }

    fn update_heading_decimation(&mut self) {
        let every = (f64::from(self.rate_hz) / self.heading_rate_hz).round();
        self.heading_every = if every.is_finite() && every >= 1.0 {
            every.min(f64::from(u32::MAX)) as u32
        } else {
            1
        };
    }

    /// Encodes one frame with the next sequence number and hands it to the link (which may lose or
    /// corrupt it: see [`FaultState::transmit`]).
    fn send(&mut self, message: &Message, out: &mut Vec<u8>) {
        self.send_within(message, usize::MAX, out);
    }

    /// Like [`send`](Self::send), unless the frame would take `out` beyond `budget` bytes: then it is not
    /// sent and uses no sequence number (`false`).
    fn send_within(&mut self, message: &Message, budget: usize, out: &mut Vec<u8>) -> bool {
        let mut frame = std::mem::take(&mut self.scratch);
        frame.clear();
        // Only an oversize `Unknown` payload can fail, and the device never sends one.
        let sent = encode_as(self.protocol, 0, self.tx_seq, message, &mut frame).is_ok()
            && out.len().saturating_add(frame.len()) <= budget;
        if sent {
            self.tx_seq = self.tx_seq.wrapping_add(1);
            self.faults.transmit(self.now_us, &frame, out);
        }
        self.scratch = frame;
        sent
    }

    /// Sends the reply to the command sent with sequence `request_seq`: a 1.2 device names it (header flag
    /// REPLY, the header's sequence is the request's, docs/protocol.md 3.1) and spends none of its own
    /// sequence numbers on it; a 1.0 or 1.1 device sends it like any frame.
    fn reply(&mut self, request_seq: u16, message: &Message, out: &mut Vec<u8>) {
        if !self.protocol.names_requests() {
            self.send(message, out);
            return;
        }
        let mut frame = std::mem::take(&mut self.scratch);
        frame.clear();
        // Only an oversize `Unknown` payload can fail, and the device never sends one.
        if encode_as(
            self.protocol,
            Header::REPLY,
            request_seq,
            message,
            &mut frame,
        )
        .is_ok()
        {
            self.faults.transmit(self.now_us, &frame, out);
        }
        self.scratch = frame;
    }

    fn reply_ack(&mut self, frame: &Frame, out: &mut Vec<u8>) {
        let ack = Message::Ack(Ack {
            msg_type: frame.header.msg_type,
            seq: frame.header.seq,
        });
        self.reply(frame.header.seq, &ack, out);
    }

    fn reply_nak(&mut self, frame: &Frame, code: ErrorCode, out: &mut Vec<u8>) {
        let nak = Message::Nak(Nak {
            msg_type: frame.header.msg_type,
            seq: frame.header.seq,
            code,
        });
        self.reply(frame.header.seq, &nak, out);
    }

    /// Sets the device condition; a change is reported by an immediate STATUS (section 4.5).
    fn set_error(&mut self, error: DeviceError, out: &mut Vec<u8>) {
        if error != self.error {
            self.error = error;
            let status = self.status();
            self.send(&Message::Status(status), out);
        }
    }

    /// Writes `image` as the new committed image (flash first, then RAM: a failed write changes nothing).
    fn store(&mut self, image: ParamImageV2) -> Result<(), std::io::Error> {
        if image == self.committed && self.error != DeviceError::ParamStoreCorrupt {
            return Ok(()); // committing what is in force is a no-op write
        }
        if let Some(flash) = &self.flash {
            if self.schema >= PARAM_SCHEMA_VERSION_V2 {
                flash.write_v2(&image, self.generation + 1)?;
            } else {
                flash.write(&image.v1, self.generation + 1)?;
            }
        }
        self.generation += 1;
        self.committed = image;
        Ok(())
    }

    /// The end of a commit's flash write: the image is in force (or the write failed), COMMIT_DONE says so.
    fn finish_commit(&mut self, image: ParamImageV2, reply: bool, out: &mut Vec<u8>) {
        let status = match self.store(image) {
            Ok(()) => ErrorCode::Ok,
            Err(e) => {
                tracing::warn!("simulated flash write failed: {e}");
                ErrorCode::StorageFailure
            }
        };
        let done = Message::CommitDone(CommitDone {
            status,
            stored_crc: self.image_crc(&self.committed),
        });
        if reply {
            self.reply(self.commit_seq, &done, out);
        }
        if status == ErrorCode::Ok {
            self.set_error(DeviceError::None, out);
        }
    }

    fn handle_frame(&mut self, frame: Frame, out: &mut Vec<u8>) {
        // While a commit is being written, nothing may change the images (docs/protocol.md 5.5); reads and
        // DEVICE_INFO are still answered (the committed bank is the old image until the switch).
        if self.writing.is_some()
            && matches!(
                frame.message,
                Message::ParamSet(_)
                    | Message::ParamCommit(_)
                    | Message::ParamDiscard
                    | Message::FactoryReset(_)
            )
        {
            self.reply_nak(&frame, ErrorCode::Busy, out);
            return;
        }
        match &frame.message {
            Message::DeviceInfoRequest => {
                if self.handshake_seqs.len() == 64 {
                    self.handshake_seqs.remove(0);
                }
                self.handshake_seqs.push(frame.header.seq);
                let info = self.info;
                self.reply(frame.header.seq, &Message::DeviceInfo(info), out);
            }
            // 1.2: a STATUS now, naming the request; older firmware does not know the message.
            Message::StatusRequest if self.protocol.names_requests() => {
                let status = self.status();
                self.reply(frame.header.seq, &Message::Status(status), out);
            }
            Message::StreamControl(sc) => self.stream_control(&frame, sc, out),
            Message::ParamSet(ps) => {
                self.faults.param_sets_seen = self.faults.param_sets_seen.saturating_add(1);
                self.param_set(&frame, ps.id, ps.value_bits, out);
                let n = self.faults.param_sets_seen;
                if let Some(pl) = self.faults.config.power_loss {
                    if pl.at == PowerLossPoint::AfterStage
                        && !self.faults.power_loss_done
                        && n == pl.param_set
                    {
                        self.faults.power_loss_done = true;
                        self.faults.counters.power_losses += 1;
                        self.power_off(us_of(pl.off_s), out);
                    }
                }
            }
            Message::ParamGet(ParamGet { id, bank }) => self.param_get(&frame, *id, *bank, out),
            Message::ParamCommit(pc) => self.param_commit(&frame, pc.image_crc, out),
            Message::ParamDiscard => {
                self.staged = self.committed;
                self.reply_ack(&frame, out);
            }
            Message::FactoryReset(fr) => self.factory_reset(&frame, fr.is_confirmed(), out),
            // Device-to-host messages and types this device does not know.
            Message::Ack(_)
            | Message::Nak(_)
            | Message::DeviceInfo(_)
            | Message::ParamValue(_)
            | Message::CommitDone(_)
            | Message::Sample(_)
            | Message::Heading(_)
            | Message::Status(_)
            | Message::StatusRequest
            | Message::Unknown { .. } => self.reply_nak(&frame, ErrorCode::UnknownMessage, out),
        }
    }

    /// STREAM_CONTROL: stop, or start at a supported rate (0 keeps the rate).
    fn stream_control(
        &mut self,
        frame: &Frame,
        sc: &compassd_protocol::StreamControl,
        out: &mut Vec<u8>,
    ) {
        match sc.command {
            StreamCommand::Stop => {
                self.streams = StreamSet::EMPTY;
                self.reply_ack(frame, out);
            }
            StreamCommand::Start => {
                if sc.rate_hz != 0 && !crate::rates::supported_rates().contains_hz(sc.rate_hz) {
                    self.reply_nak(frame, ErrorCode::InvalidArgument, out);
                    return;
                }
                if sc.rate_hz != 0 && sc.rate_hz != self.rate_hz {
                    self.motion.set_rate(sc.rate_hz);
                    self.rate_hz = sc.rate_hz;
                    self.update_heading_decimation();
                }
                // Undefined stream bits are ignored (section 1).
                self.streams = StreamSet(sc.streams.0 & (StreamSet::SAMPLE | StreamSet::HEADING).0);
                self.reply_ack(frame, out);
            }
            StreamCommand::Other(_) => self.reply_nak(frame, ErrorCode::InvalidArgument, out),
        }
    }

    /// PARAM_GET: the value of `id` in `bank`; a schema-1 device knows only the first [`PARAM_COUNT`].
    fn param_get(
        &mut self,
        frame: &Frame,
        id: compassd_protocol::ParamId,
        bank: ParamBank,
        out: &mut Vec<u8>,
    ) {
        let image = match bank {
            ParamBank::Staged => self.staged,
            ParamBank::Committed => self.committed,
            ParamBank::Other(_) => {
                self.reply_nak(frame, ErrorCode::InvalidArgument, out);
                return;
            }
        };
        let known = self.schema >= PARAM_SCHEMA_VERSION_V2 || usize::from(id.0) < PARAM_COUNT;
        match image.get_bits(id).filter(|_| known) {
            Some(value_bits) => {
                let pv = Message::ParamValue(ParamValue {
                    id,
                    bank,
                    value_bits,
                });
                self.reply(frame.header.seq, &pv, out);
            }
            None => self.reply_nak(frame, ErrorCode::UnknownParam, out),
        }
    }

    /// PARAM_COMMIT of the staged image whose CRC the host gives, with the injected faults: a NAK, silence,
    /// a power loss during the write, a slow flash.
    fn param_commit(&mut self, frame: &Frame, image_crc: u32, out: &mut Vec<u8>) {
        if self.write_protected {
            self.reply_nak(frame, ErrorCode::WriteProtected, out);
            return;
        }
        let fault = self.faults.command_fault(true);
        match fault {
            CommandFault::Nak => {
                self.reply_nak(frame, ErrorCode::Busy, out);
                return;
            }
            CommandFault::Silent => return,
            CommandFault::None | CommandFault::SilentApplied => {}
        }
        if image_crc != self.image_crc(&self.staged) {
            if fault == CommandFault::None {
                self.reply_nak(frame, ErrorCode::CrcMismatch, out);
            }
            return;
        }
        self.faults.commits_started = self.faults.commits_started.saturating_add(1);
        self.commit_seq = frame.header.seq;
        if self.power_loss_during_commit(out) {
            return;
        }
        let reply = fault == CommandFault::None;
        if self.flash_write_us > 0 {
            // A slow flash: COMMIT_DONE comes from `tick` when the write is done.
            let done_us = self.now_us.saturating_add(self.flash_write_us);
            self.writing = Some((self.staged, done_us, reply));
            return;
        }
        self.finish_commit(self.staged, reply, out);
    }

    /// The configured power loss during this commit, if it is the one: the new image is half written to the
    /// spare slot when power goes, the old image stays in force and no COMMIT_DONE is ever sent. `true` when
    /// the power went.
    fn power_loss_during_commit(&mut self, out: &mut Vec<u8>) -> bool {
        let Some(pl) = self.faults.config.power_loss else {
            return false;
        };
        if pl.at != PowerLossPoint::DuringCommit
            || self.faults.power_loss_done
            || self.faults.commits_started != pl.commit
        {
            return false;
        }
        self.faults.power_loss_done = true;
        self.faults.counters.power_losses += 1;
        if let Some(flash) = &self.flash {
            let written = if self.schema >= PARAM_SCHEMA_VERSION_V2 {
                flash.write_interrupted_v2(&self.staged, self.generation + 1)
            } else {
                flash.write_interrupted(&self.staged.v1, self.generation + 1)
            };
            if let Err(e) = written {
                tracing::warn!("simulated interrupted flash write failed: {e}");
            }
        }
        self.power_off(us_of(pl.off_s), out);
        true
    }

    /// FACTORY_RESET (when `confirmed`): the factory image committed and staged.
    fn factory_reset(&mut self, frame: &Frame, confirmed: bool, out: &mut Vec<u8>) {
        if self.write_protected {
            self.reply_nak(frame, ErrorCode::WriteProtected, out);
            return;
        }
        if !confirmed {
            self.reply_nak(frame, ErrorCode::InvalidArgument, out);
            return;
        }
        match self.store(self.factory) {
            Ok(()) => {
                self.staged = self.committed;
                self.reply_ack(frame, out);
                self.set_error(DeviceError::None, out);
            }
            Err(e) => {
                tracing::warn!("simulated flash write failed: {e}");
                self.reply_nak(frame, ErrorCode::StorageFailure, out);
            }
        }
    }
}

impl Simulator {
    /// PARAM_SET, with the injected NAK / silence.
    fn param_set(
        &mut self,
        frame: &Frame,
        id: compassd_protocol::ParamId,
        bits: u32,
        out: &mut Vec<u8>,
    ) {
        if self.write_protected {
            self.reply_nak(frame, ErrorCode::WriteProtected, out);
            return;
        }
        let fault = self.faults.command_fault(false);
        match fault {
            CommandFault::Nak => self.reply_nak(frame, ErrorCode::Busy, out),
            CommandFault::Silent => {}
            CommandFault::SilentApplied => {
                let _ = self.set_staged(id, bits);
            }
            CommandFault::None => match self.set_staged(id, bits) {
                Ok(()) => self.reply_ack(frame, out),
                Err(code) => self.reply_nak(frame, code, out),
            },
        }
    }
}

impl Simulator {
    /// PARAM_SET on the staged image as this device's schema allows: a schema-1 device knows ids 0..26 only.
    fn set_staged(&mut self, id: compassd_protocol::ParamId, bits: u32) -> Result<(), ErrorCode> {
        if self.schema >= PARAM_SCHEMA_VERSION_V2 {
            self.staged.set_bits(id, bits)
        } else {
            self.staged.v1.set_bits(id, bits)
        }
    }
}

/// Seconds to µs, rounded, never negative.
fn us_of(s: f64) -> u64 {
    (s * 1e6).round().max(0.0) as u64
}

impl Drop for Simulator {
    fn drop(&mut self) {
        let _ = self.flush_truth();
    }
}

/// Rounds to i16 counts with saturation; `true` when an axis is at full scale (or not a number).
fn counts3(v: &Vector3<f64>) -> ([i16; 3], bool) {
    let mut sat = false;
    let c = [v.x, v.y, v.z].map(|x| {
        let r = x.round();
        if r.is_nan() {
            sat = true;
            return 0;
        }
        let clamped = r.clamp(f64::from(i16::MIN), f64::from(i16::MAX));
        if clamped == f64::from(i16::MIN) || clamped == f64::from(i16::MAX) {
            sat = true;
        }
        clamped as i16
    });
    (c, sat)
}

/// Degrees to 0.01° in 0..=35999.
fn centideg_360(deg: f64) -> u16 {
    let c = (wrap_360(deg) * 100.0).round() as i64;
    c.rem_euclid(36000) as u16
}

/// Degrees to 0.01° clamped to ±`limit`.
fn centi_i16(deg: f64, limit: i16) -> i16 {
    let l = f64::from(limit);
    (deg * 100.0).round().clamp(-l, l) as i16
}

/// Finds, in recently received bytes, the CRC-valid frame of type `msg_type` with a `len`-byte payload
/// and returns its sequence number (the last such frame, the one just rejected).
fn find_short_frame_seq(recent: &[u8], msg_type: u8, len: usize) -> Option<u16> {
    let total = len + FRAME_OVERHEAD;
    (0..recent.len().checked_sub(total)? + 1)
        .rev()
        .find_map(|p| {
            let f = recent.get(p..p + total)?;
            let ok = f.get(..2)? == SYNC
                && Version(*f.get(2)?).is_supported()
                && *f.get(3)? == msg_type
                && usize::from(u16::from_le_bytes([*f.get(7)?, *f.get(8)?])) == len
                && frame_crc(f.get(2..total - 2)?).to_le_bytes() == *f.get(total - 2..)?;
            ok.then(|| u16::from_le_bytes([f[5], f[6]]))
        })
}
