//! The log: an output that logs one line per health snapshot (about once a second), so a daemon
//! without ROS still shows that it is alive (frame rate, markers, latency, drops, calibration),
//! and the writer every log line goes through ([`LogWriter`]), which never fails.

use super::output::{
    CalibrationSource, CalibrationStatus, Health, Level, MarkerCloud, Output, OutputError,
};

/// Log writes that failed (standard error closed, `| head`, a full disk) since start: dropped and
/// counted rather than stopping, or panicking in, the thread that logged.
static DROPPED_WRITES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// How many log writes have failed and been dropped.
pub fn dropped_writes() -> u64 {
    DROPPED_WRITES.load(std::sync::atomic::Ordering::Relaxed)
}

/// Standard error for the log, whose writes always succeed: a write that fails is dropped and
/// counted ([`dropped_writes`]). A closed log must not stop a sensor (and tracing's own fallback,
/// `eprintln!`, would panic on it).
#[derive(Clone, Copy, Debug, Default)]
pub struct LogWriter;

/// Writes `buf` whole to `to`, or counts it in [`dropped_writes`]; says whether it was written.
fn write_or_count(to: &mut impl std::io::Write, buf: &[u8]) -> bool {
    let written = to.write_all(buf).is_ok();
    if !written {
        DROPPED_WRITES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }
    written
}

impl std::io::Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        write_or_count(&mut std::io::stderr(), buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        let _ = std::io::stderr().flush();
        Ok(())
    }
}

/// A line for a person on standard error, outside the log (a summary, an error at exit): like
/// `eprintln!`, but a closed standard error is counted, not a panic.
pub fn print_err(line: &str) {
    use std::io::Write;
    let _ = LogWriter.write_all(format!("{line}\n").as_bytes());
}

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

#[cfg(test)]
mod tests {
    use super::*;

    /// A log whose reader has gone: every write fails as a closed pipe does.
    struct Closed;
    impl std::io::Write for Closed {
        fn write(&mut self, _: &[u8]) -> std::io::Result<usize> {
            Err(std::io::ErrorKind::BrokenPipe.into())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn a_failed_log_write_is_dropped_and_counted() {
        let before = dropped_writes();
        assert!(!write_or_count(&mut Closed, b"a line\n"));
        assert!(!write_or_count(&mut Closed, b"another\n"));
        // Other tests may log through a closed stderr meanwhile: at least these two.
        assert!(dropped_writes() >= before + 2);
        let mut open = Vec::new();
        assert!(write_or_count(&mut open, b"kept\n"));
        assert_eq!(open, b"kept\n");
    }
}
