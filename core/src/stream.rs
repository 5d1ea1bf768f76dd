//! The module's SAMPLE stream on the host, shared by every command that reads it (live calibration,
//! `record`, the service): the device clock unwrapped into seconds, the pose detector's view of a sample, and
//! the raw recording writer.

use std::fs::File;

use compassd_protocol::Sample as WireSample;

use crate::csvio::{
    io_error, set_reset_temperature_header, writer_with_header, Fixed, SetResetRecord,
};

/// The longest forward step, µs, across the 32-bit µs counter's wrap that is still taken for the wrap: the
/// STATUS period (docs/protocol.md 4.13), the longest a running, connected module stays silent. A counter that
/// went back by any other amount is a restart of the module (its clock starts again at 0), whatever its uptime
/// was: reading it as a wrap would move the time forward by 2³² µs less the uptime (31.6 min after 40 min up).
/// Only a reboot within this much of 2³² µs of uptime is then mistaken for a wrap, and that moves the time on
/// by no more than a gap the stream can have.
pub const MAX_WRAP_STEP_US: u32 = 10_000_000;

/// Unwraps the device's 32-bit µs clock into seconds.
#[derive(Debug, Default)]
pub struct DeviceClock {
    last: Option<u32>,
    wraps: u64,
}

impl DeviceClock {
    /// Seconds since the clock's zero, counting wraps ([`MAX_WRAP_STEP_US`]; any other step back is left a step
    /// back, for the caller to see the module restarted): the double nearest to the µs count / 10⁶, which is
    /// what a recording's 6-decimal `t` reads back as, so that the service and `apply` on its recording see
    /// the very same sample times (`× 1e-6` was an ulp off for 3 in 10: 0.56 s became 0.5599999999999999, and the
    /// attitude estimator's lag, a whole number of sample periods, then took a sample one step later live than
    /// in the replay).
    pub fn seconds(&mut self, timestamp_us: u32) -> f64 {
        if let Some(last) = self.last {
            // Gone back, but a short step on modulo 2³²: the previous count near 2³², this one near 0.
            if timestamp_us < last && timestamp_us.wrapping_sub(last) <= MAX_WRAP_STEP_US {
                self.wraps += 1;
            }
        }
        self.last = Some(timestamp_us);
        ((self.wraps << 32) + u64::from(timestamp_us)) as f64 / 1e6
    }
}

/// The pose detector's view of a wire sample.
pub fn detector_sample(s: &WireSample, t_s: f64) -> compassd_model::pose::Sample {
    let a = s.accel_raw.map(f64::from);
    compassd_model::pose::Sample {
        t_s,
        accel: nalgebra::Vector3::from(a),
        mag: nalgebra::Vector3::from(s.mag_raw()),
        bridge_offset: Some(nalgebra::Vector3::from(s.mag_offset_raw())),
        // A sample with TEMPERATURE_INVALID adds nothing to the pose's mean temperature.
        temperature_c: s.valid_temperature_c(),
    }
}

/// Writes raw samples in the set/reset CSV format that `calibrate` and `apply` read.
pub struct RawRecorder {
    out: csv::Writer<File>,
}

impl RawRecorder {
    /// Creates the file and writes the header.
    pub fn create(path: &std::path::Path) -> std::io::Result<Self> {
        let out = writer_with_header(File::create(path)?, set_reset_temperature_header())
            .map_err(io_error)?;
        Ok(Self { out })
    }

    /// Appends one sample; its temperature cell is empty when the module flagged TEMPERATURE_INVALID.
    pub fn write(&mut self, t_s: f64, s: &WireSample) -> std::io::Result<()> {
        let counts = |v: [i16; 3]| v.map(f64::from);
        self.out
            .serialize(SetResetRecord::new(
                Fixed(t_s, 6),
                counts(s.accel_raw),
                counts(s.mag_set_raw),
                counts(s.mag_reset_raw),
                // Empty for TEMPERATURE_INVALID: the raw field is then no reading (often out of range).
                s.valid_temperature_c(),
            ))
            .map_err(io_error)
    }

    /// Flushes to disk.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

/// Drops a single SAMPLE that jumps against both its neighbours: what a corruption that escaped the CRC looks
/// like (`docs/protocol.md` 2.3 states that rate: about one in half a million corrupted frames), since a real
/// motion is continuous over 10 ms. It delays the stream by one sample to see the next one.
///
/// A sample `c` between `p` and `n` is dropped when, on any of the nine raw channels (accelerometer, set and
/// reset magnetometer), `|c − (p + n)/2| > 8·|n − p| + floor`: a jump far beyond the motion the neighbours
/// show. `floor` is 2 % of the channel's full scale (655 counts), or [`SPIKE_NOISE_FACTOR`] times the
/// channel's own recent RMS of `c − (p + n)/2` when that is larger: a road's vibration is not smooth over
/// 10 ms, and the fixed floor alone dropped 2.7-3.4 % of a drive's samples as "corrupted". A jump that persists (the module really
/// moved, or a magnet came) is a step, not a spike: it is kept. A counter gap between the three (lost frames)
/// disables the test for them, since the neighbours are then not 10 ms apart.
/// `T` travels with each sample (e.g. its arrival time).
#[derive(Debug)]
pub struct SpikeFilter<T = ()> {
    prev: Option<WireSample>,
    held: Option<(WireSample, T)>,
    dropped: u64,
    /// Per channel, the running mean of `(c − (p + n)/2)²` over the samples kept, counts².
    noise: [f64; 9],
}

impl<T> Default for SpikeFilter<T> {
    fn default() -> Self {
        Self {
            prev: None,
            held: None,
            dropped: 0,
            noise: [0.0; 9],
        }
    }
}

/// Floor of the spike test, counts (2 % of an i16 channel's full scale).
pub const SPIKE_FLOOR_COUNTS: f64 = 655.0;

/// The floor is at least this many times a channel's recent RMS of `c − (p + n)/2`.
pub const SPIKE_NOISE_FACTOR: f64 = 6.0;

/// Weight of each kept sample in the running noise (about the last 100 samples).
const NOISE_WEIGHT: f64 = 0.01;

fn channels(s: &WireSample) -> [f64; 9] {
    let mut out = [0.0; 9];
    for (k, v) in s
        .accel_raw
        .iter()
        .chain(&s.mag_set_raw)
        .chain(&s.mag_reset_raw)
        .enumerate()
    {
        out[k] = f64::from(*v);
    }
    out
}

impl<T> SpikeFilter<T> {
    /// Takes the next sample; gives back the one before it, unless that one was a spike.
    pub fn push(&mut self, next: WireSample, with: T) -> Option<(WireSample, T)> {
        let (held, held_with) = self.held.replace((next, with))?;
        if let Some(prev) = self.prev {
            match self.deviations(&prev, &held) {
                Some(d) if self.is_spike(&d) => {
                    self.dropped += 1;
                    return None;
                }
                Some(d) => {
                    for (n, (dk, _)) in self.noise.iter_mut().zip(d) {
                        *n += NOISE_WEIGHT * (dk * dk - *n);
                    }
                }
                None => {}
            }
        }
        self.prev = Some(held);
        Some((held, held_with))
    }

    /// Per channel, `c − (p + n)/2` and `|n − p|`, when `p`, `c` and the held next sample are consecutive
    /// frames.
    fn deviations(&self, p: &WireSample, c: &WireSample) -> Option<[(f64, f64); 9]> {
        let (n, _) = self.held.as_ref()?;
        let consecutive =
            c.counter.wrapping_sub(p.counter) == 1 && n.counter.wrapping_sub(c.counter) == 1;
        if !consecutive {
            return None;
        }
        let (p, c, n) = (channels(p), channels(c), channels(n));
        Some(std::array::from_fn(|k| {
            (c[k] - 0.5 * (p[k] + n[k]), (n[k] - p[k]).abs())
        }))
    }

    fn is_spike(&self, d: &[(f64, f64); 9]) -> bool {
        (0..9).any(|k| {
            let floor = SPIKE_FLOOR_COUNTS.max(SPIKE_NOISE_FACTOR * self.noise[k].sqrt());
            d[k].0.abs() > 8.0 * d[k].1 + floor
        })
    }

    /// Samples dropped as spikes so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// The one input path of SAMPLE frames, live and in the service: the spike filter, then the device clock.
/// `T` travels with each sample (e.g. its arrival time).
#[derive(Debug)]
pub struct SampleInput<T = ()> {
    spikes: SpikeFilter<T>,
    clock: DeviceClock,
}

impl<T> Default for SampleInput<T> {
    fn default() -> Self {
        Self {
            spikes: SpikeFilter::default(),
            clock: DeviceClock::default(),
        }
    }
}

impl<T> SampleInput<T> {
    /// Takes the next frame's sample; gives back the one before it with its device time, seconds, unless that
    /// one was a spike ([`SpikeFilter`]: one sample of delay).
    #[must_use = "a sample given back and not used is lost"]
    pub fn push(&mut self, next: WireSample, with: T) -> Option<(f64, WireSample, T)> {
        let (s, with) = self.spikes.push(next, with)?;
        Some((self.clock.seconds(s.timestamp_us), s, with))
    }

    /// Samples dropped as spikes so far.
    pub fn dropped(&self) -> u64 {
        self.spikes.dropped()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(counter: u32, ax: i16) -> WireSample {
        WireSample {
            timestamp_us: counter * 10_000,
            counter,
            accel_raw: [ax, 100, -16_000],
            mag_set_raw: [300, -200, 500],
            mag_reset_raw: [-280, 220, -480],
            temperature_raw: 2500,
            status: compassd_protocol::SampleStatus(0),
        }
    }

    /// A sample the module flags TEMPERATURE_INVALID carries no reading in its temperature field (here the
    /// i16 maximum, 327.67 °C, past the range a recording may hold): the recorder leaves the cell empty, and the
    /// recording reads back whole, that row without a temperature.
    #[test]
    fn an_invalid_temperature_is_recorded_empty_and_read_back_as_none() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("tempdir: {e}"));
        let path = dir.path().join("raw.csv");
        let mut invalid = sample(1, 12);
        invalid.temperature_raw = i16::MAX;
        invalid.status = compassd_protocol::SampleStatus::TEMPERATURE_INVALID;
        let mut r = RawRecorder::create(&path).unwrap_or_else(|e| panic!("create: {e}"));
        for (t, s) in [(0.0, sample(0, 10)), (0.01, invalid)] {
            r.write(t, &s).unwrap_or_else(|e| panic!("write: {e}"));
        }
        r.flush().unwrap_or_else(|e| panic!("flush: {e}"));
        let file = File::open(&path).unwrap_or_else(|e| panic!("open: {e}"));
        let rows: Vec<_> = crate::csvio::RawReader::new(file)
            .unwrap_or_else(|e| panic!("header: {e}"))
            .collect::<Result<_, _>>()
            .unwrap_or_else(|e| panic!("rows: {e}"));
        let temperatures: Vec<Option<f64>> = rows.iter().map(|r| r.temperature_c).collect();
        assert_eq!(temperatures, [Some(25.0), None]);
    }

    /// A sample's device time is the same double live and read back from the recording (`record`, then
    /// `apply`): every 50 Hz and 100 Hz sample time of the first hour, a stretch across the 32-bit wrap, and
    /// odd µs counts. With `× 1e-6`, 107 059 of these 364 000 differed by an ulp.
    #[test]
    fn device_time_reads_back_from_a_recording_bit_for_bit() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("tempdir: {e}"));
        let path = dir.path().join("raw.csv");
        let mut r = RawRecorder::create(&path).unwrap_or_else(|e| panic!("create: {e}"));
        let mut clock = DeviceClock::default();
        let mut live = Vec::new();
        let mut stamps: Vec<u32> = (0..360_000u32).map(|k| k * 10_000).collect();
        stamps.extend((0..2000u32).map(|k| (u32::MAX - 7_000_000).wrapping_add(k * 7_001)));
        stamps.extend((0..2000u32).map(|k| 7_000_000 + k * 20_011 + 13));
        for (i, us) in stamps.into_iter().enumerate() {
            let t = clock.seconds(us);
            // Only rows in time order are a recording; the second clock's stretches restart it.
            if live.last().is_some_and(|&p| t <= p) {
                continue;
            }
            live.push(t);
            r.write(t, &sample(i as u32, 10))
                .unwrap_or_else(|e| panic!("write: {e}"));
        }
        r.flush().unwrap_or_else(|e| panic!("flush: {e}"));
        let file = File::open(&path).unwrap_or_else(|e| panic!("open: {e}"));
        let read: Vec<f64> = crate::csvio::RawReader::new(file)
            .unwrap_or_else(|e| panic!("header: {e}"))
            .map(|row| row.map(|r| r.t_s))
            .collect::<Result<_, _>>()
            .unwrap_or_else(|e| panic!("rows: {e}"));
        assert_eq!(read.len(), live.len());
        let differ = live
            .iter()
            .zip(&read)
            .filter(|(a, b)| a.to_bits() != b.to_bits())
            .count();
        assert_eq!(differ, 0, "{differ} of {} sample times differ", live.len());
        assert!(live.len() > 360_000);
    }

    /// The device times of `stamps_us`, s, on one clock.
    fn device_times(stamps_us: &[u32]) -> Vec<f64> {
        let mut clock = DeviceClock::default();
        stamps_us.iter().map(|&us| clock.seconds(us)).collect()
    }

    /// The µs counter's wrap at 2³² µs (71.6 min): the time goes on by the 10 ms between the samples, and again
    /// at the second wrap.
    #[test]
    fn the_counter_wrap_at_2_pow_32_us_counts_forward() {
        let t = device_times(&[u32::MAX - 4_999, 5_000, 15_000]);
        assert_eq!(t, [4294.962296, 4294.972296, 4294.982296]);
        // A wrap across a gap of 9 s of lost samples is still the wrap.
        let t = device_times(&[u32::MAX - 4_999, 8_995_000]);
        assert_eq!(t, [4294.962296, 4303.962296]);
        let mut clock = DeviceClock::default();
        for us in [u32::MAX, 0, u32::MAX, 0] {
            let _ = clock.seconds(us);
        }
        assert_eq!(clock.seconds(1), 8589.934593);
    }

    /// A module that reboots after 40 min of uptime (more than half the counter's range) restarted: its time
    /// goes back to 0 s, as after a short uptime, and does not jump forward to 71.6 min (+31.6 min, the old
    /// rule's wrap). Likewise 30 s before the wrap, and after 80 min (past one wrap: back by the 8.4 min since
    /// the wrap).
    #[test]
    fn a_reboot_after_40_min_goes_back_and_is_not_a_wrap() {
        let t = device_times(&[2_399_990_000, 2_400_000_000, 0, 10_000]);
        assert_eq!(t, [2399.99, 2400.0, 0.0, 0.01]);
        let t = device_times(&[u32::MAX - 30_000_000, 0]);
        assert_eq!(t, [4264.967295, 0.0]);
        let t = device_times(&[u32::MAX, 0, 505_032_704, 0]);
        assert_eq!(t, [4294.967295, 4294.967296, 4800.0, 4294.967296]);
    }

    /// A reboot after 10 min of uptime goes back to 0 s (as it always did), and so does a frame out of order
    /// by a sample (a 10 ms step back, not a wrap either).
    #[test]
    fn a_reboot_after_10_min_goes_back() {
        let t = device_times(&[599_990_000, 600_000_000, 0, 10_000]);
        assert_eq!(t, [599.99, 600.0, 0.0, 0.01]);
        let t = device_times(&[600_000_000, 599_990_000, 600_010_000]);
        assert_eq!(t, [600.0, 599.99, 600.01]);
    }

    #[test]
    fn a_single_jump_is_dropped_a_step_and_a_motion_are_kept() {
        let mut f = SpikeFilter::<()>::default();
        let mut out = Vec::new();
        // Smooth motion, then one corrupted sample (bit 14 flipped), then a real step that persists.
        let ax = [0i16, 10, 20, 30, 30 + 16_384, 40, 50, 5000, 5010, 5020];
        for (i, &a) in ax.iter().enumerate() {
            out.extend(f.push(sample(i as u32, a), ()).map(|(s, ())| s));
        }
        let kept: Vec<i16> = out.iter().map(|s| s.accel_raw[0]).collect();
        assert_eq!(kept, [0, 10, 20, 30, 40, 50, 5000, 5010]);
        assert_eq!(f.dropped(), 1);
        // A gap in the counter (lost frames): no judgement.
        let mut g = SpikeFilter::<()>::default();
        let kept: Vec<i16> = [(0, 0), (1, 10), (5, 16_000), (6, 20), (7, 30)]
            .iter()
            .filter_map(|&(c, a)| g.push(sample(c, a), ()))
            .map(|(s, ())| s.accel_raw[0])
            .collect();
        assert_eq!(kept, [0, 10, 16_000, 20]);
        assert_eq!(g.dropped(), 0);
    }

    #[test]
    #[allow(clippy::unwrap_used)]
    fn road_vibration_is_not_a_spike_and_a_corruption_in_it_still_is() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        // 0.55 m/s² RMS at 1570 counts per m/s²: a truck's vibration on the accelerometer, white at 100 Hz.
        let vibration = Normal::new(0.0, 0.55 * 1570.0).unwrap();
        let mut f = SpikeFilter::<()>::default();
        let n = 20_000u32;
        let mut kept = 0;
        for i in 0..n {
            let v: f64 = vibration.sample(&mut rng);
            let mut ax = v.clamp(-30_000.0, 30_000.0) as i16;
            if i == 15_000 {
                // The sign bit flipped: a jump of 32 768 counts.
                ax ^= i16::MIN;
            }
            kept += usize::from(f.push(sample(i, ax), ()).is_some());
        }
        // Only the corrupted sample goes (and the last, still held).
        assert_eq!(f.dropped(), 1, "vibration taken for corruption");
        assert_eq!(kept, n as usize - 2);
    }
}
