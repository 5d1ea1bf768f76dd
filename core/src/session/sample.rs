//! A frame's path through the session: a SAMPLE (estimator, learner, health, the host's heading), the
//! module's HEADING, a GNSS velocity fix.

use std::time::{Instant, SystemTime};

use compassd_model::attitude::AttitudeSample;
use compassd_model::pose::Sample;
use compassd_protocol::{HeadingFlags, Sample as WireSample};

use super::connect::Link;
use super::{estimator_serves, Command, Event, Pending, Session, WriteReason, DIP_LEARNING_POSES};
use crate::gpsd_json::VelocityFix;
use crate::health::{HealthMonitor, Plan};
use crate::output::{AttitudeInfo, HeadingOutput, HeadingSource};
use crate::stream::detector_sample;

impl Session {
    /// The module's SAMPLE frame, arrived at `arrived`, `now` on the wall clock (gpsd's fixes are mapped onto
    /// the device clock with it).
    pub fn handle_sample(&mut self, s: WireSample, arrived: Instant, now: SystemTime) {
        let Some(link) = self.link.as_mut() else {
            return;
        };
        // A single sample that jumps against both neighbours is a corruption the CRC let through: dropped
        // (and counted), at the cost of one sample of delay.
        // Each sample keeps its own arrival (monotonic and wall): the filter hands back the one before, and
        // pairing it with this one's wall time put every GNSS fix a sample period late on the device clock.
        let Some((t, s, (arrived, now))) = link.input.push(s, (arrived, now)) else {
            if link.input.dropped().is_power_of_two() {
                tracing::warn!(
                    dropped = link.input.dropped(),
                    "SAMPLE frames dropped as single-sample jumps (corrupted on the link)"
                );
            }
            return;
        };
        if let Some(before) = link.last_sample_t_s.replace(t).filter(|&b| restarted(b, t)) {
            tracing::warn!(
                device_time_before_s = before,
                device_time_now_s = t,
                "the module restarted (its device time went back to {t:.1} s from {before:.1} s without \
                 an unplug): a reset or a brown-out; check its power if this repeats"
            );
        }
        let sample = detector_sample(&s, t);
        link.last_temperature_c = sample.temperature_c;
        link.estimate(t, &sample, now);
        if let Some(c) = link.course_news.take() {
            self.events.push_back(Event::CourseMismatch(c));
        }
        link.learn(t, &sample);
        let pending = Pending {
            t_s: t,
            sample,
            status: s.status.0,
            arrived,
            now,
        };
        let write = self.judge(pending.clone());
        let Some(l) = self.link.as_mut() else {
            return;
        };
        // After health judged the sample: without the calibration's record its predicted error is what the
        // judged poses imply, this sample's pose too.
        l.plain_sigma_at(t, &pending.sample);
        if write {
            // The heading of this sample waits for the write's result.
            l.pending = Some(pending);
            return;
        }
        self.serve_sample(&pending);
    }

    /// Health on a sample (with the dip learnt when no position gives it, the residuals on the board and
    /// the plan); `true` when the plan asks for a write.
    fn judge(&mut self, p: Pending) -> bool {
        let Some(link) = self.link.as_mut() else {
            return false;
        };
        let was = link.health.state;
        let pushed = link.health.push(p.sample, link.cal.as_ref());
        let changed = link.health.state != was;
        let Some(pose) = pushed else {
            // Judged on every sample too (an installation never swung, while driving).
            if changed {
                self.health_event();
            }
            return false;
        };
        let learnt = link.learn_dip_from(&pose);
        // The latest judged pose's residuals, for telemetry and `compassd status`.
        let residuals = link.health.last;
        if let Some((field_pct, dip_dev)) = residuals {
            let round = |v: f64| (v * 100.0).round() / 100.0;
            self.events.push_back(Event::Residuals {
                field_pct: round(field_pct),
                dip_deviation_deg: round(dip_dev),
            });
        }
        if learnt || changed {
            self.health_event();
        }
        let Some(link) = self.link.as_mut().filter(|l| !l.writing) else {
            return false;
        };
        let plan = match link.cal.as_ref() {
            Some(c) => link
                .health
                .plan(p.t_s, link.auto.as_ref(), c, link.file.as_ref()),
            None => Plan::Idle,
        };
        let Plan::Write(candidate) = plan else {
            return false;
        };
        link.writing = true;
        self.commands.push_back(Command::Write {
            file: Box::new(candidate.file.clone()),
            reason: WriteReason::Recalibration(candidate),
        });
        true
    }

    /// The host's heading for a sample, when the module has no calibration of its own or cannot apply its
    /// temperature model (schema 1): at the module's temperature. So does the estimator's while the vehicle
    /// moves.
    pub(super) fn serve_sample(&mut self, p: &Pending) {
        let Some(link) = self.link.as_ref() else {
            return;
        };
        let serves = link.last_estimate.filter(estimator_serves);
        let Some(c) = link
            .cal
            .as_ref()
            .filter(|c| !c.in_module || serves.is_some())
        else {
            return;
        };
        let sample = &p.sample;
        let Some((at, extrapolated)) =
            c.attitude_at(&sample.accel, &sample.mag, sample.temperature_c)
        else {
            return;
        };
        let mut r = c.report(
            p.t_s,
            p.now,
            HeadingSource::Host,
            p.arrived,
            link.health.state,
        );
        if extrapolated.is_some() {
            r.temperature_c = sample.temperature_c;
        }
        r.temperature_extrapolated = extrapolated;
        r.health_reason = link.health.reason().map(str::to_owned);
        r.heading_deg = Some(at.heading_deg);
        r.roll_deg = Some(at.roll_deg);
        r.pitch_deg = Some(at.pitch_deg);
        if let Some(e) = link.last_estimate.as_ref() {
            r.heading_deg = Some(e.heading_deg);
            r.roll_deg = Some(e.roll_deg);
            r.pitch_deg = Some(e.pitch_deg);
            r.attitude = link.said;
        }
        r.field_ut = c.field_ut.map(|_| at.field);
        r.dip_deg = Some(at.dip_deg);
        r.predicted_heading_error_deg = link.predicted_error_deg();
        r.device_flags = u32::from(p.status);
        r.plain_heading_sigma_deg = link.plain_sigma_deg.filter(|_| r.attitude.is_none());
        widen_for_unswung(&mut r, &link.health);
        self.publish(r);
    }
}

impl Link {
    /// The calibration's predicted heading error, degrees: its record's; without the record (a module that
    /// applies its calibration itself, its file not in the state directory) the error the static poses judged
    /// against the configured place imply ([`HealthMonitor::implied_heading_error_deg`]). `None` while neither
    /// is known: no record and no pose judged yet (no field or dip known, or no static pose yet).
    pub(super) fn predicted_error_deg(&self) -> Option<f64> {
        let c = self.cal.as_ref()?;
        c.predicted_heading_error_deg
            .or_else(|| self.health.implied_heading_error_deg(c.dip_deg?))
    }

    /// The plain heading's 1σ on a sample ([`compassd_model::plain_sigma`]): the calibration's predicted
    /// heading error ([`Self::predicted_error_deg`]), the sample's noise and the tilt an unseen acceleration
    /// can cause. Unknown without the predicted error or a solution.
    fn plain_sigma_at(&mut self, t: f64, sample: &Sample) {
        let predicted = self.predicted_error_deg();
        let Some(c) = self.cal.as_ref() else {
            self.plain_sigma_deg = None;
            return;
        };
        let solved = c
            .corrected_at(&sample.accel, &sample.mag, sample.temperature_c)
            .zip(c.attitude_at(&sample.accel, &sample.mag, sample.temperature_c));
        self.plain_sigma_deg = solved.and_then(|((a, m), (at, _))| {
            let parts = self
                .plain_sigma
                .push(t, &a, &m, at.dip_deg, predicted.unwrap_or(f64::NAN));
            Some(parts.heading_sigma_deg).filter(|s| s.is_finite())
        });
    }

    /// The estimator on a sample, corrected at its temperature; the quality said, held.
    fn estimate(&mut self, t: f64, sample: &Sample, now: SystemTime) {
        let (Some(e), Some(c)) = (self.estimator.as_mut(), self.cal.as_ref()) else {
            return;
        };
        self.clock_map.sample(t, now);
        // No solution at this temperature (docs/protocol.md 5.6): no estimate, no heading.
        self.last_estimate = c
            .corrected_at(&sample.accel, &sample.mag, sample.temperature_c)
            .and_then(|(a, m)| {
                e.push_sample(AttitudeSample {
                    t_s: t,
                    accel_mps2: a,
                    field: m,
                })
                .ok()
            });
        crate::offline::trace_sample(t, self.last_estimate.as_ref());
        if let Some(e) = self.last_estimate.as_ref() {
            self.course_news = self.course.push(e.t_s, e.quality).or(self.course_news);
        }
        let hold = &mut self.hold;
        self.said = self.last_estimate.as_ref().map(|e| {
            let valid = e.heading_sigma_deg <= crate::output::nmea::THS_VALID_SIGMA_DEG;
            AttitudeInfo {
                quality: hold.push(e.t_s, e.quality, valid),
                ..AttitudeInfo::of(e)
            }
        });
        let said = self.last_estimate.as_ref().zip(self.said.as_ref());
        if let Some(news) = said.and_then(|(e, a)| self.hull.push(e.t_s, a.quality)) {
            let boat = self.estimator.as_ref().is_some_and(|e| {
                e.settings().vehicle == compassd_model::attitude::VehicleModel::Boat
            });
            super::hull::HullWatch::log(news, boat);
        }
    }

    /// The heading-offset learner takes the heading served.
    fn learn(&mut self, t: f64, sample: &Sample) {
        let (Some(l), Some(c)) = (self.learner.as_mut(), self.cal.as_ref()) else {
            return;
        };
        let served = self.last_estimate.map(|e| e.heading_deg).or_else(|| {
            c.attitude_at(&sample.accel, &sample.mag, sample.temperature_c)
                .map(|(at, _)| at.heading_deg)
        });
        if let Some(h) = served {
            l.push_heading(t, h);
        }
    }

    /// A static pose's dip while the dip is learnt; `true` when it was learnt now (health starts again
    /// against it).
    fn learn_dip_from(&mut self, pose: &compassd_model::pose::Pose) -> bool {
        let (Some(dips), Some(c)) = (self.learn_dip.as_mut(), self.cal.as_mut()) else {
            return false;
        };
        if let Some(at) = c.corrector.attitude(&pose.accel, &pose.mag) {
            dips.push(at.dip_deg);
        }
        if dips.len() < DIP_LEARNING_POSES {
            return false;
        }
        dips.sort_by(f64::total_cmp);
        let dip = dips[dips.len() / 2];
        c.dip_deg = Some(dip);
        tracing::info!(
            dip_deg = dip,
            poses = dips.len(),
            "calibration health: the dip was learnt from the first static poses (the median); \
             health now judges changes since this start against it, not the calibration \
             itself (give a position, [location] latitude_deg/longitude_deg, for the World \
             Magnetic Model's dip)"
        );
        self.learn_dip = None;
        self.health = HealthMonitor::new(self.health_settings, None);
        true
    }

    /// The module's own heading, served when the module applies the calibration, says it is valid, and the
    /// estimator does not serve.
    pub(super) fn module_heading(
        &mut self,
        h: &compassd_protocol::Heading,
        arrived: Instant,
        now: SystemTime,
    ) -> Option<HeadingOutput> {
        let c = self.cal.as_ref().filter(|c| c.in_module)?;
        if !h.flags.contains(HeadingFlags::HEADING_VALID)
            || self.last_estimate.is_some_and(|e| estimator_serves(&e))
        {
            return None;
        }
        let mut r = c.report(
            self.heading_clock.seconds(h.timestamp_us),
            now,
            HeadingSource::Module,
            arrived,
            self.health.state,
        );
        r.health_reason = self.health.reason().map(str::to_owned);
        r.heading_deg = Some(h.heading_deg());
        r.roll_deg = Some(h.roll_deg());
        r.pitch_deg = Some(h.pitch_deg());
        r.field_ut = Some(h.field_ut());
        r.dip_deg = Some(h.dip_deg());
        r.predicted_heading_error_deg = self.predicted_error_deg();
        r.true_heading_deg = h.true_heading_deg();
        if let (Some(m), Some(t)) = (&c.temperature, self.last_temperature_c) {
            r.temperature_c = Some(t);
            r.temperature_extrapolated = Some(m.is_extrapolated(t));
        }
        r.device_flags = u32::from(h.flags.0);
        r.device_status = if h.flags.contains(HeadingFlags::FIELD_ANOMALY) {
            "field_anomaly".into()
        } else {
            "ok".into()
        };
        r.attitude = self.said;
        r.plain_heading_sigma_deg = self.plain_sigma_deg.filter(|_| r.attitude.is_none());
        widen_for_unswung(&mut r, &self.health);
        Some(r)
    }

    /// A GNSS velocity fix: to the estimator on the device clock, and to the learner, whose proposal is a
    /// write with `auto` (else it is logged).
    pub(super) fn push_fix(
        &mut self,
        fix: &VelocityFix,
        declination: Option<f64>,
        auto: bool,
    ) -> Option<Command> {
        let f = self.clock_map.to_device(fix)?;
        if let Some(e) = self.estimator.as_mut() {
            let d = e.push_fix(f);
            crate::offline::trace_fix(&f, self.last_estimate.map(|e| e.t_s), &d);
        }
        if self.writing {
            return None;
        }
        let l = self.learner.as_mut()?;
        let p = l.plan(f.t_s, declination?)?;
        let old = self.file.as_ref()?;
        if !auto {
            l.write_failed(f.t_s);
            tracing::warn!(
                heading_offset_deg = p.offset_deg,
                sigma_deg = p.sigma_deg,
                change_deg = p.change_deg,
                stretches = p.estimate.stretches,
                "the GNSS course shows the heading offset A changed; with health.mode = \"auto\" it \
                 would be written (or: compassd swing --heading-offset-deg)"
            );
            return None;
        }
        let new_file = super::with_heading_offset(old, &p)?;
        self.writing = true;
        Some(Command::Write {
            file: Box::new(new_file),
            reason: WriteReason::HeadingOffset {
                proposal: p,
                t_s: f.t_s,
            },
        })
    }
}

/// A step back of the device time by more than a second: the module restarted (its clock starts at 0). A
/// wrap of the µs counter counts forward ([`crate::stream::DeviceClock`]); a frame a few samples out of order
/// is not a restart.
pub(super) fn restarted(before_s: f64, now_s: f64) -> bool {
    now_s < before_s - 1.0
}

/// A heading of an installation never swung is never confident: its σ and the predicted heading error widen by
/// the deviation the vehicle's iron can cause; any heading whose field is off the calibration's by what that
/// implies ([`HealthMonitor::field_sigma_deg`], the rule `apply` widens by).
fn widen_for_unswung(r: &mut HeadingOutput, health: &HealthMonitor) {
    r.installation = health.installation_state();
    if health.field_sigma_deg().is_none() {
        return;
    }
    if let Some(a) = r.attitude.as_mut() {
        a.heading_sigma_deg = health.widened_heading_sigma_deg(a.heading_sigma_deg);
    }
    if let Some(s) = r.plain_heading_sigma_deg.as_mut() {
        *s = health.widened_heading_sigma_deg(*s);
    }
    r.predicted_heading_error_deg =
        Some(health.widened_heading_sigma_deg(r.predicted_heading_error_deg.unwrap_or(0.0)));
}
