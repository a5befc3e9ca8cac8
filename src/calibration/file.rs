//! The calibration file: versioned JSON with the method, the geometry values, residuals, markers
//! used, a timestamp and the sensor id. Written atomically (temporary file, fsync, rename, fsync of
//! the directory) and the previous good file is kept beside it as `<name>.prev`, so a crash or a
//! power cut never leaves a torn file and a bad calibration can be rolled back by hand.

use crate::config::SensorConfig;
use crate::limits::MAX_LENGTH_MM;
use crate::sensor::params::Parameterisation;
use crate::sensor::values::Values;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

pub const FORMAT: &str = "gelstereo-calibration";
pub const VERSION: u32 = 1;

/// One calibrated parameter with its bounds and, where known, its standard deviation (`null` in
/// the file where the data does not determine the parameter: an infinite deviation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParameterEstimate {
    pub name: String,
    pub value: f64,
    pub lower: f64,
    pub upper: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub std: Option<f64>,
    /// The parameter's value in other solutions that fit the data about as well (an ambiguity
    /// the standard deviation, which describes one basin, does not show).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub alternatives: Vec<f64>,
}

/// A calibration result as stored on disk.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationFile {
    pub format: String,
    pub version: u32,
    pub sensor_id: String,
    /// `nominal`, `ummr`, `mbsc-paper`, `mbsc`, ...
    pub method: String,
    /// UTC, RFC 3339.
    pub created: String,
    /// Every geometry value of the sensor (free and fixed) at the calibrated point.
    pub values: Values,
    #[serde(default)]
    pub parameters: Vec<ParameterEstimate>,
    /// Named residuals (objective value, RMS distances in mm, ...).
    #[serde(default)]
    pub residuals: std::collections::BTreeMap<String, f64>,
    #[serde(default)]
    pub markers_used: usize,
    /// The reconstruction error this calibration predicts for points of the gel (mm; see
    /// [`crate::calibration::predict`]): absent where it was not computed or is unbounded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub predicted_error: Option<crate::calibration::predict::PredictedError>,
    /// The covariance of the design's parameters (the first rows of `parameters`, in their
    /// order), rows of the matrix; absent where a parameter is undetermined.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub covariance: Vec<Vec<f64>>,
}

#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    #[error("{}: cannot read: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not a valid calibration file: {message}", path.display())]
    Parse { path: PathBuf, message: String },
    #[error("{}: calibration is for sensor `{found}`, not `{expected}`", path.display())]
    WrongSensor {
        path: PathBuf,
        found: String,
        expected: String,
    },
    /// The file does not fit the configuration it is applied to.
    #[error("{}: does not fit the sensor configuration {}: {}", path.display(), config.display(), problems.join("; "))]
    Mismatch {
        path: PathBuf,
        config: PathBuf,
        problems: Vec<String>,
    },
    #[error("{}: cannot write: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// A hint when `text` is the report `calibrate stereo` writes (`calibration.json`), which is easily
/// taken for a calibration file by its name but holds only quality figures.
fn stereo_report_hint(text: &str, path: &Path) -> String {
    let Ok(serde_json::Value::Object(o)) = serde_json::from_str::<serde_json::Value>(text) else {
        return String::new();
    };
    if o.contains_key("format") || !(o.contains_key("rms_px") && o.contains_key("views")) {
        return String::new();
    }
    let stereo = path.with_file_name("stereo.yaml");
    format!(
        " (this looks like the quality report of `calibrate stereo`, not a calibration file: \
         its cameras are in {}, which a sensor configuration imports under [cameras] with \
         `import = \"opencv\"`; calibration files for --calibration come from `calibrate mbsc` \
         or `calibrate ummr`)",
        stereo.display()
    )
}

impl CalibrationFile {
    pub fn new(sensor_id: &str, method: &str, values: Values) -> Self {
        Self {
            format: FORMAT.into(),
            version: VERSION,
            sensor_id: sensor_id.into(),
            method: method.into(),
            created: now_rfc3339(),
            values,
            parameters: Vec::new(),
            residuals: Default::default(),
            markers_used: 0,
            predicted_error: None,
            covariance: Vec::new(),
        }
    }

    /// Fills `parameters` from a parameterisation, with optional standard deviations.
    pub fn with_parameters(mut self, p: &Parameterisation, std: Option<&[f64]>) -> Self {
        self.parameters = p
            .params
            .iter()
            .enumerate()
            .map(|(i, q)| ParameterEstimate {
                name: q.name.clone(),
                value: self.values.get_or(&q.name, f64::NAN),
                lower: q.lower,
                upper: q.upper,
                std: std.map(|s| s[i]),
                alternatives: Vec::new(),
            })
            .collect();
        self
    }

    /// The file of a calibration's outcome: its values, parameters with deviations, other
    /// solutions, residuals and markers used.
    pub fn from_outcome(sensor_id: &str, o: &crate::calibration::mbsc::Outcome) -> Self {
        let alternatives: Vec<Vec<f64>> = o.alternatives.iter().map(|a| a.x.clone()).collect();
        let mut f = Self::new(sensor_id, o.method, o.values.clone())
            .with_parameters(&o.parameterisation, Some(&o.std))
            .with_alternatives(&alternatives);
        f.residuals = o.residuals.clone();
        f.markers_used = o.markers_used;
        if o.covariance.iter().all(|v| v.is_finite()) {
            f.covariance = o
                .covariance
                .row_iter()
                .map(|r| r.iter().copied().collect())
                .collect();
        }
        f
    }

    /// The calibration error the file predicts (mm), NaN where it does not say.
    pub fn predicted_calibration_mm(&self) -> f64 {
        self.predicted_error.map_or(f64::NAN, |p| p.calibration_mm)
    }

    /// Records the predicted error, where it is bounded.
    pub fn with_prediction(
        mut self,
        p: Option<crate::calibration::predict::PredictedError>,
    ) -> Self {
        self.predicted_error = p.filter(|p| p.total_mm.is_finite());
        self
    }

    /// Records other solutions (parameter vectors in the order of `parameters`) that fit as well.
    pub fn with_alternatives(mut self, alternatives: &[Vec<f64>]) -> Self {
        for (i, p) in self.parameters.iter_mut().enumerate() {
            p.alternatives = alternatives
                .iter()
                .filter_map(|a| a.get(i).copied())
                .collect();
        }
        self
    }

    /// Reads a calibration file (a regular file of at most [`crate::limits::MAX_CONFIG_BYTES`])
    /// and checks its format. Fields this build does not know are ignored, so that files of a
    /// newer minor revision (more figures) stay readable.
    pub fn read(path: &Path) -> Result<Self, CalibrationFileError> {
        let text = crate::limits::read_to_string(path, crate::limits::MAX_CONFIG_BYTES).map_err(
            |source| CalibrationFileError::Read {
                path: path.to_path_buf(),
                source,
            },
        )?;
        let f: CalibrationFile =
            crate::limits::json_from_str(&text).map_err(|e| CalibrationFileError::Parse {
                path: path.to_path_buf(),
                message: format!("{e}{}", stereo_report_hint(&text, path)),
            })?;
        if f.format != FORMAT || f.version == 0 || f.version > VERSION {
            return Err(CalibrationFileError::Parse {
                path: path.to_path_buf(),
                message: format!(
                    "format `{}` version {} (this build reads `{FORMAT}` up to version {VERSION})",
                    f.format, f.version
                ),
            });
        }
        if let Some((k, v)) = f.values.iter().find(|(_, v)| !v.is_finite()) {
            return Err(CalibrationFileError::Parse {
                path: path.to_path_buf(),
                message: format!("value `{k}` = {v} is not finite"),
            });
        }
        Ok(f)
    }

    /// Reads and checks the file belongs to this sensor.
    pub fn read_for(path: &Path, sensor_id: &str) -> Result<Self, CalibrationFileError> {
        let f = Self::read(path)?;
        if f.sensor_id != sensor_id {
            return Err(CalibrationFileError::WrongSensor {
                path: path.to_path_buf(),
                found: f.sensor_id,
                expected: sensor_id.into(),
            });
        }
        Ok(f)
    }

    /// Reads a calibration file for `cfg`'s sensor and checks it against that configuration
    /// ([`check`](Self::check)); each value outside the configuration's bounds is warned about in
    /// the log, naming it. Returns the file and the configuration's values with the file's over
    /// them.
    pub fn read_checked(
        path: &Path,
        cfg: &SensorConfig,
    ) -> Result<(Self, Values), CalibrationFileError> {
        let f = Self::read_for(path, &cfg.id)?;
        let (values, warnings) =
            f.check(cfg)
                .map_err(|problems| CalibrationFileError::Mismatch {
                    path: path.to_path_buf(),
                    config: cfg.path.clone(),
                    problems,
                })?;
        for w in warnings {
            tracing::warn!("{}: {w}", path.display());
        }
        Ok((f, values))
    }

    /// Checks the file against the configuration it is applied to: a non-empty set of values,
    /// every one a name the configuration (or its calibration's extra terms) knows, within
    /// [`MAX_LENGTH_MM`], giving a valid sensor that sees some marker in both cameras; every
    /// parameter's bounds ordered and its deviation, where given, finite and positive. Returns
    /// the values over the configuration's nominal ones and the warnings: each value outside the
    /// configuration's bounds. `Err` lists every problem.
    pub fn check(&self, cfg: &SensorConfig) -> Result<(Values, Vec<String>), Vec<String>> {
        let mut problems = Vec::new();
        let mut warnings = Vec::new();
        if self.values.0.is_empty() {
            problems.push("it holds no values (`\"values\": {}`)".to_string());
        }
        let known = known_value_names(cfg);
        let unknown: Vec<&str> = self
            .values
            .0
            .keys()
            .filter(|k| !known.contains(k.as_str()))
            .map(String::as_str)
            .collect();
        if !unknown.is_empty() {
            problems.push(format!(
                "unknown value name{} {} (the configuration's values are {})",
                if unknown.len() == 1 { "" } else { "s" },
                unknown.join(", "),
                cfg.values.0.keys().cloned().collect::<Vec<_>>().join(", ")
            ));
        }
        for (k, v) in self.values.iter() {
            if v.is_nan() || v.abs() > MAX_LENGTH_MM {
                problems.push(format!(
                    "value `{k}` = {v:?} is outside -{MAX_LENGTH_MM} to {MAX_LENGTH_MM}"
                ));
            }
        }
        for p in &self.parameters {
            if p.lower.partial_cmp(&p.upper) != Some(std::cmp::Ordering::Less) {
                problems.push(format!(
                    "parameter `{}`: lower bound {} is not below upper bound {}",
                    p.name, p.lower, p.upper
                ));
            }
            if let Some(sd) = p.std.filter(|sd| !(*sd > 0.0 && sd.is_finite())) {
                problems.push(format!(
                    "parameter `{}`: standard deviation {sd:?} is not a positive number",
                    p.name
                ));
            }
        }
        for p in cfg.parameterisation.params.iter().chain(
            cfg.shell_deviation
                .iter()
                .flat_map(|d| d.parameters())
                .collect::<Vec<_>>()
                .iter(),
        ) {
            if let Some(v) = self.values.0.get(&p.name) {
                if !(*v >= p.lower && *v <= p.upper) {
                    warnings.push(format!(
                        "{} = {v} is outside the configuration's bounds [{}, {}]: the sensor is \
                         not what the configuration describes, or the calibration is wrong",
                        p.name, p.lower, p.upper
                    ));
                }
            }
        }
        if !problems.is_empty() {
            return Err(problems);
        }
        let mut values = cfg.values.clone();
        for (k, x) in self.values.iter() {
            values.set(k, *x);
        }
        if let Err(e) = cfg.check_values(&values) {
            return Err(vec![e]);
        }
        Ok((values, warnings))
    }

    /// Writes atomically, keeping the previous file as `<path>.prev` (itself written atomically:
    /// a crash at any moment leaves the calibration and its predecessor whole), and warns where
    /// a file there that was not a calibration went.
    pub fn write_atomic(&self, path: &Path) -> Result<(), CalibrationFileError> {
        if let Some(Kept::Unreadable(kept)) = self.write_atomic_keeping(path)? {
            tracing::warn!(
                "{}: was not a calibration file; kept as {}",
                path.display(),
                kept.display()
            );
        }
        Ok(())
    }

    /// [`Self::write_atomic`], saying where the file it replaced was kept (`None` if there was
    /// none) and leaving it to the caller to say so.
    pub fn write_atomic_keeping(&self, path: &Path) -> Result<Option<Kept>, CalibrationFileError> {
        let err = |source| CalibrationFileError::Write {
            path: path.to_path_buf(),
            source,
        };
        let text = serde_json::to_string_pretty(self).expect("calibration serialises") + "\n";
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&dir).map_err(err)?;
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "calibration.json".into());
        let mut kept = None;
        if path.exists() {
            // Keep the last good file (a copy, not a link: the new file must not share it).
            let old = crate::limits::read(path, crate::limits::MAX_CONFIG_BYTES).map_err(err)?;
            if Self::read(path).is_ok() {
                let prev = format!("{name}.prev");
                replace_file(&dir, &prev, &old).map_err(err)?;
                kept = Some(Kept::Prev(dir.join(prev)));
            } else {
                // Not a calibration (a wrong path, someone's notes): not the last good one, but
                // not ours to destroy either.
                let keep = format!("{name}.unreadable");
                replace_file(&dir, &keep, &old).map_err(err)?;
                kept = Some(Kept::Unreadable(dir.join(keep)));
            }
        }
        replace_file(&dir, &name, text.as_bytes()).map_err(err)?;
        Ok(kept)
    }
}

/// Where [`CalibrationFile::write_atomic_keeping`] kept the file it replaced.
#[derive(Clone, Debug, PartialEq)]
pub enum Kept {
    /// The last good calibration, as `<path>.prev`.
    Prev(PathBuf),
    /// A file that was not a calibration (a wrong path, someone's notes), as `<path>.unreadable`.
    Unreadable(PathBuf),
}

/// Writes `dir/name` atomically: a temporary file in the same directory, fsync, rename over the
/// old one, fsync of the directory (which makes the rename durable; not every filesystem allows
/// it, so its failure is ignored).
fn replace_file(dir: &Path, name: &str, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, dir.join(name))
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// The value names a calibration of `cfg` may hold: the configuration's values, its free
/// parameters, the shape-deviation terms of its curved surfaces and dome contact (which
/// `calibrate mbsc --shell-deviation` adds), and MBSC's layout nuisance terms.
fn known_value_names(cfg: &SensorConfig) -> std::collections::BTreeSet<String> {
    use crate::geometry::deviation::TERMS;
    use crate::sensor::design::{contact_value_name, deviation_value_name};
    let mut known: std::collections::BTreeSet<String> = cfg.values.0.keys().cloned().collect();
    known.extend(cfg.parameterisation.names().map(String::from));
    known.extend(["x_y".to_string(), "x_z".to_string()]);
    for i in cfg.curved_surfaces() {
        known.extend((0..TERMS).map(|k| deviation_value_name(i, k)));
    }
    if matches!(
        cfg.design.contact,
        crate::sensor::shape::ShapeSpec::Sphere { .. }
            | crate::sensor::shape::ShapeSpec::Ellipsoid { .. }
    ) {
        known.extend((0..TERMS).map(contact_value_name));
    }
    known.extend(
        crate::calibration::mbsc::nuisance_parameters(cfg)
            .into_iter()
            .map(|p| p.name),
    );
    known
}

/// Current UTC time as RFC 3339, without a date-time dependency.
pub fn now_rfc3339() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Howard Hinnant's civil-from-days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_read_round_trip_keeps_previous() {
        let dir = std::env::temp_dir().join(format!("gelstereo-calfile-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("cal.json");
        let a = CalibrationFile::new("s1", "mbsc", Values::from([("mu1", 1.4)]));
        a.write_atomic(&path).unwrap();
        let b = CalibrationFile::new("s1", "ummr", Values::from([("mu1", 1.5)]));
        b.write_atomic(&path).unwrap();
        assert_eq!(CalibrationFile::read(&path).unwrap().method, "ummr");
        assert_eq!(
            CalibrationFile::read(&dir.join("cal.json.prev"))
                .unwrap()
                .method,
            "mbsc"
        );
        assert!(matches!(
            CalibrationFile::read_for(&path, "other"),
            Err(CalibrationFileError::WrongSensor { .. })
        ));
        std::fs::write(&path, "{\"format\": \"gelstereo-calibration\"").unwrap();
        let e = CalibrationFile::read(&path).unwrap_err().to_string();
        assert!(e.contains("cal.json") && e.contains("not a valid"), "{e}");
        // Writing over a file that is not a calibration keeps it beside, and the last good one.
        a.write_atomic(&path).unwrap();
        assert_eq!(
            std::fs::read_to_string(dir.join("cal.json.unreadable")).unwrap(),
            "{\"format\": \"gelstereo-calibration\""
        );
        assert_eq!(
            CalibrationFile::read(&dir.join("cal.json.prev"))
                .unwrap()
                .method,
            "mbsc"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_previous_file_is_replaced_by_a_rename_not_rewritten_in_place() {
        let dir = std::env::temp_dir().join(format!("gelstereo-calprev-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let path = dir.join("cal.json");
        let prev = dir.join("cal.json.prev");
        for (method, mu1) in [("mbsc", 1.40), ("ummr", 1.45)] {
            CalibrationFile::new("s1", method, Values::from([("mu1", mu1)]))
                .write_atomic(&path)
                .unwrap();
        }
        // A second name of the .prev file: a copy into the old file (O_TRUNC, then writing) would
        // change it too, and a crash between the two would leave it empty.
        let held = dir.join("held");
        std::fs::hard_link(&prev, &held).unwrap();
        let before = std::fs::read(&held).unwrap();
        CalibrationFile::new("s1", "mbsc", Values::from([("mu1", 1.5)]))
            .write_atomic(&path)
            .unwrap();
        assert_eq!(std::fs::read(&held).unwrap(), before);
        assert_eq!(CalibrationFile::read(&prev).unwrap().method, "ummr");
        assert_eq!(CalibrationFile::read(&path).unwrap().method, "mbsc");
        let mut names: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(
            names,
            ["cal.json", "cal.json.prev", "held"],
            "no temporary left"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn timestamp_looks_like_rfc3339() {
        let t = now_rfc3339();
        assert_eq!(t.len(), 20, "{t}");
        assert!(t.starts_with("20") && t.ends_with('Z'));
    }
}
