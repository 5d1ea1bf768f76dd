//! Calibration health, judged on the static poses the service sees: |field| against Q, dip against the
//! calibration's dip, bridge-offset drift.

use compassd_config::Config;
use compassd_model::pose::{DetectorSettings, Pose, PoseDetector, PoseEvent};
use nalgebra::Vector3;

use crate::serve::CalibrationHealth;
use crate::service::ActiveCalibration;

/// Health of the calibration judged on the static poses the service sees.
#[derive(Debug)]
pub(crate) struct HealthMonitor {
    detector: PoseDetector,
    pub(crate) recent: Vec<Pose>,
    field_residual_warn_pct: f64,
    dip_warn_deg: f64,
    offset_warn_counts: f64,
    offset_baseline: Option<Vector3<f64>>,
    pub(crate) state: CalibrationHealth,
    /// Median-of-recent residuals: |field| − Q in % and dip deviation in degrees.
    pub(crate) last: Option<(f64, f64)>,
}

/// Poses kept for health and automatic recalibration.
const HEALTH_POSES: usize = 60;

impl HealthMonitor {
    pub(crate) fn new(config: &Config) -> Self {
        Self {
            detector: PoseDetector::new(DetectorSettings::default()),
            recent: Vec::new(),
            field_residual_warn_pct: config.health.field_residual_warn_pct,
            dip_warn_deg: config.health.dip_warn_deg,
            offset_warn_counts: f64::from(config.health.bridge_offset_drift_warn_counts),
            offset_baseline: None,
            state: CalibrationHealth::Unknown,
            last: None,
        }
    }

    /// Feeds a sample; returns true when the health state changed.
    pub(crate) fn push(
        &mut self,
        sample: compassd_model::pose::Sample,
        cal: Option<&ActiveCalibration>,
    ) -> bool {
        let Some(PoseEvent::Accepted(pose)) = self.detector.push(sample) else {
            return false;
        };
        // Keep a bounded window of poses; the detector's own list is bounded by resetting it.
        self.recent.push(pose);
        if self.recent.len() > HEALTH_POSES {
            self.recent.remove(0);
        }
        if self.detector.poses().len() > 4 * HEALTH_POSES {
            self.detector = PoseDetector::new(DetectorSettings::default());
        }
        let Some(cal) = cal else { return false };
        let (Some(q), Some(dip0)) = (cal.field_ut, cal.dip_deg) else {
            return false;
        };
        let mut field_pct = Vec::new();
        let mut dip_dev = Vec::new();
        for p in self.recent.iter().rev().take(5) {
            if let Some(at) = cal.corrector.attitude(&p.accel, &p.mag) {
                field_pct.push(100.0 * (at.field - q) / q);
                dip_dev.push(at.dip_deg - dip0);
            }
        }
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(0.0)
        };
        let (f, d) = (median(&mut field_pct), median(&mut dip_dev));
        self.last = Some((f, d));
        let offset_drift = match (pose.bridge_offset, self.offset_baseline) {
            (Some(o), Some(base)) => (o - base).abs().max(),
            (Some(o), None) => {
                self.offset_baseline = Some(o);
                0.0
            }
            _ => 0.0,
        };
        if offset_drift > self.offset_warn_counts {
            tracing::warn!(
                offset_drift_counts = offset_drift,
                "bridge offset drifted (temperature?); the set/reset reading removes it"
            );
        }
        let degraded = f.abs() > self.field_residual_warn_pct || d.abs() > self.dip_warn_deg;
        let new = if degraded {
            CalibrationHealth::Degraded
        } else {
            CalibrationHealth::Ok
        };
        let changed = new != self.state;
        self.state = new;
        changed
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use compassd_model::calibrate::Corrector;
    use compassd_model::truth::{MotionScript, MotionSettings, SampleStream, TruthModule};

    /// The module's true calibration as the service would know it, with the field reference `field_ut`.
    fn true_calibration(module: &TruthModule, field_ut: f64) -> ActiveCalibration {
        let (mag, rot) = module.effective_mag().unwrap();
        let accel = module.effective_accel();
        ActiveCalibration {
            corrector: Corrector {
                accel_matrix: accel.correction().unwrap(),
                accel_bias: accel.bias,
                mag_matrix: rot.transpose() * mag.correction().unwrap(),
                mag_bias: mag.bias,
            },
            in_module: true,
            id: Some("test".into()),
            declination_deg: None,
            predicted_heading_error_deg: None,
            field_ut: Some(field_ut),
            dip_deg: Some(module.environment.dip_deg),
        }
    }

    fn health_after(
        module: &TruthModule,
        cal: &ActiveCalibration,
    ) -> (CalibrationHealth, Option<(f64, f64)>) {
        let mut h = HealthMonitor::new(&Config::default());
        let stream = SampleStream::new(
            module.clone(),
            &MotionScript::HandHeld { poses: 8 },
            MotionSettings::default(),
            3,
        );
        for s in stream {
            let raw = s.raw;
            h.push(
                compassd_model::pose::Sample {
                    t_s: raw.t_s,
                    accel: raw.accel,
                    mag: raw.mag.field_reading(),
                    bridge_offset: Some(raw.mag.bridge_offset()),
                    temperature_c: Some(raw.temperature_c),
                },
                Some(cal),
            );
        }
        (h.state, h.last)
    }

    #[test]
    fn health_is_ok_for_the_right_calibration_and_degraded_when_the_field_no_longer_fits() {
        let module = TruthModule::random(3);
        let q = module.environment.field_ut;
        let (ok, _) = health_after(&module, &true_calibration(&module, q));
        assert_eq!(ok, CalibrationHealth::Ok);
        // New hard iron after the calibration (a steel bracket fitted): the field no longer fits.
        let mut changed = module.clone();
        changed.hard_iron_ut += nalgebra::Vector3::new(4.0, -3.0, 2.0);
        let (bad, last) = health_after(&changed, &true_calibration(&module, q));
        assert_eq!(bad, CalibrationHealth::Degraded, "{last:?}");
    }
}
