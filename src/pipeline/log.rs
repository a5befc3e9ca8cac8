//! An output that logs one line per health snapshot (about once a second), so a daemon without ROS
//! still shows that it is alive: frame rate, markers, latency, drops, calibration.

use super::output::{
    CalibrationSource, CalibrationStatus, Health, Level, MarkerCloud, Output, OutputError,
};

/// See the module documentation.
#[derive(Debug, Default)]
pub struct LogOutput {
    contact: bool,
}

impl LogOutput {
    pub fn new() -> Self {
        Self::default()
    }
}

/// One line describing a health snapshot.
pub fn health_line(h: &Health, contact: bool) -> String {
    let c = &h.calibration;
    let source = source_text(c.source);
    if h.starting {
        // No rest shape nor calibration yet: rates, markers and residual would be 0 and NaN.
        return format!(
            "{}, {} frames captured, {} dropped, {} skipped",
            h.message, h.frames_captured, h.frames_dropped, h.frames_skipped
        );
    }
    let residual = residual_text(c);
    format!(
        "{:.1} fps, {}/{} markers{}, latency p50 {:.2} ms p99 {:.2} ms, {} dropped, {} skipped, \
         calibration {} ({source}, residual {residual}, predicted error {}){}",
        h.frame_rate_hz,
        h.markers_tracked,
        h.markers_total,
        if contact { ", in contact" } else { "" },
        h.latency_p50.as_secs_f64() * 1e3,
        h.latency_p99.as_secs_f64() * 1e3,
        h.frames_dropped,
        h.frames_skipped,
        c.method,
        predicted_text(c),
        if h.recalibrating {
            ", recalibrating"
        } else {
            ""
        },
    )
}

/// Where a calibration came from, for a person (the health line and the run's summary).
pub fn source_text(s: CalibrationSource) -> &'static str {
    match s {
        CalibrationSource::Fresh => "fresh",
        CalibrationSource::LastGood => "last good",
        CalibrationSource::Reference => "reference",
        CalibrationSource::Nominal => "NOMINAL",
    }
}

/// A calibration's residual for a person: "0.0014 mm", or why there is none (nominal values,
/// or a calibration file without one), never "NaN".
pub fn residual_text(c: &CalibrationStatus) -> String {
    if c.residual.is_finite() {
        format!("{:.4} mm", c.residual)
    } else if c.source == CalibrationSource::Nominal {
        "n/a (nominal)".into()
    } else {
        "n/a".into()
    }
}

/// A calibration's predicted error for a person: "0.0123 mm", "unbounded", or "n/a".
pub fn predicted_text(c: &CalibrationStatus) -> String {
    if c.predicted_error_mm.is_finite() {
        format!("{:.4} mm", c.predicted_error_mm)
    } else if c.predicted_error_mm.is_infinite() {
        "unbounded".into()
    } else {
        "n/a".into()
    }
}

impl Output for LogOutput {
    fn publish_cloud(&mut self, cloud: &MarkerCloud) -> Result<(), OutputError> {
        self.contact = cloud.contact;
        Ok(())
    }

    fn publish_health(&mut self, h: &Health) -> Result<(), OutputError> {
        let line = health_line(h, self.contact);
        match h.level {
            Level::Ok => tracing::info!("{line}"),
            // A start-up line is its message already.
            Level::Warn if h.starting => tracing::warn!("{line}"),
            Level::Error if h.starting => tracing::error!("{line}"),
            Level::Warn => tracing::warn!("{line}: {}", h.message),
            Level::Error => tracing::error!("{line}: {}", h.message),
        }
        Ok(())
    }
}
