//! A write's result: the calibration in force after it (a recalibration, a learnt heading offset A).

use super::connect::new_estimator;
use super::{CalibrationChange, Event, Session, WriteReason, WriteResult};
use crate::active::{in_force, ActiveCalibration};
use crate::calfile::CalibrationFile;
use crate::heading_offset_learning::HeadingOffsetProposal;
use crate::health::{Candidate, Layer};

impl Session {
    /// The result of a [`super::Command::Write`]: `file` and `reason` as the command had them. Verified,
    /// the file is the calibration in force (the estimator starts again on it); either way health (or the
    /// learner) counts the attempt against `health.min_interval_s`, and a sample that waited for the write
    /// has its heading served.
    pub fn handle_write_result(
        &mut self,
        file: &CalibrationFile,
        reason: &WriteReason,
        result: WriteResult,
    ) {
        let declination = self.declination_now();
        let Some(link) = self.link.as_mut() else {
            return;
        };
        link.writing = false;
        let schema = link.schema;
        let now = match reason {
            WriteReason::Recalibration(_) => link.pending.as_ref().map_or(0.0, |p| p.t_s),
            WriteReason::HeadingOffset { t_s, .. } => *t_s,
        };
        let verified = result == WriteResult::Verified;
        match (reason, verified) {
            (WriteReason::Recalibration(candidate), true) => {
                let c = recalibrated(file, candidate, schema, declination);
                self.put_in_force(c, file, candidate.layer, now);
            }
            (WriteReason::Recalibration(_), false) => link.health.write_failed(now),
            (WriteReason::HeadingOffset { proposal, .. }, true) => {
                let mut c = in_force(file, schema, declination);
                log_heading_offset(file, proposal);
                if let Some(old) = link.cal.as_ref() {
                    c.predicted_heading_error_deg = old.predicted_heading_error_deg;
                    c.field_ut = old.field_ut;
                    c.dip_deg = old.dip_deg;
                }
                if let Some(l) = link.learner.as_mut() {
                    l.written(now, proposal.offset_deg);
                }
                self.put_in_force(c, file, Layer::Installation, now);
            }
            (WriteReason::HeadingOffset { .. }, false) => {
                if let Some(l) = link.learner.as_mut() {
                    l.write_failed(now);
                }
            }
        }
        if let Some(p) = self.link.as_mut().and_then(|l| l.pending.take()) {
            self.serve_sample(&p);
        }
    }

    /// `c` (of `file`) serves heading from now on: the board, the estimator, health.
    fn put_in_force(
        &mut self,
        c: ActiveCalibration,
        file: &CalibrationFile,
        layer: Layer,
        now_s: f64,
    ) {
        let declination = self.declination_now();
        let Some(link) = self.link.as_mut() else {
            return;
        };
        self.events
            .push_back(Event::CalibrationChanged(CalibrationChange {
                id: c.id.clone(),
                applied_by: if c.in_module { "module" } else { "host" },
                predicted_heading_error_deg: c.predicted_heading_error_deg,
                temperature_applied_by: c.temperature_applied_by(),
                temperature_model: c
                    .temperature
                    .as_ref()
                    .map(crate::status::describe_temperature_model),
                installation: file
                    .installation
                    .as_ref()
                    .map(crate::status::installation_text),
            }));
        if link.estimator.is_some() {
            link.estimator = new_estimator(&self.settings, &c, Some(file), declination);
        }
        link.cal = Some(c);
        link.file = Some(file.clone());
        link.health.written(now_s, layer, &file.id);
        self.health_event();
    }
}

/// The recalibration `candidate` (its file `file`) in force in a module of schema `schema`, with the field,
/// dip and predicted heading error it was judged with.
fn recalibrated(
    file: &CalibrationFile,
    candidate: &Candidate,
    schema: u16,
    declination: Option<f64>,
) -> ActiveCalibration {
    tracing::info!(
        id = %file.id,
        layer = candidate.layer.as_str(),
        poses = candidate.poses,
        first_pose_t_s = candidate.first_pose_t_s,
        last_pose_t_s = candidate.last_pose_t_s,
        predicted_heading_error_deg = candidate.predicted_heading_error_deg,
        held_out_field_rms_pct = candidate.after.field_rms_pct,
        held_out_dip_rms_deg = candidate.after.dip_rms_deg,
        previous_field_rms_pct = candidate.before.field_rms_pct,
        previous_dip_rms_deg = candidate.before.dip_rms_deg,
        "automatic recalibration written and verified, {}",
        if candidate.layer == Layer::Temperature {
            "from the poses kept over temperature"
        } else {
            "from the poses after the change only"
        }
    );
    let mut c = in_force(file, schema, declination);
    c.predicted_heading_error_deg = Some(candidate.predicted_heading_error_deg);
    c.field_ut = Some(candidate.field_ut);
    c.dip_deg = Some(candidate.dip_deg);
    c
}

fn log_heading_offset(file: &CalibrationFile, p: &HeadingOffsetProposal) {
    tracing::info!(
        id = %file.id,
        heading_offset_deg = p.offset_deg,
        sigma_deg = p.sigma_deg,
        change_deg = p.change_deg,
        straight_fixes = p.estimate.fixes,
        stretches = p.estimate.stretches,
        "heading offset A learnt from the GNSS course while driving straight, written and verified"
    );
}
