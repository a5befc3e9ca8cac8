//! The daemon's calibration decisions: the quality gate a self-calibration must pass (its
//! predicted reconstruction error and its residual against the noise floor), the choice between
//! it and the fallbacks (last good file, reference, nominal values) by what each predicts, and
//! persisting a good result atomically. The rest frames it calibrates on come from the marker
//! front end's one averaging rule ([`crate::track::frontend::average_rest`]).

use super::config::QualityGate;
use crate::calibration::mbsc::{self, MbscOptions, Method, Observation, Outcome};
use crate::calibration::predict::{self, PredictedError};
use crate::calibration::{CalibrationFile, CalibrationFileError, Cancel};
use crate::config::SensorConfig;
use crate::geometry::StereoModel;
use crate::pipeline::output::{CalibrationSource, CalibrationStatus};
use crate::sensor::design::DesignError;
use crate::sensor::Values;
use crate::track::RestMarkers;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

/// Why calibrated values cannot be used: they do not make a sensor the design can build.
#[derive(Debug, thiserror::Error)]
#[error("the calibrated values do not give a valid sensor: {0}")]
pub struct InvalidValues(#[source] pub DesignError);

/// Why there is no usable last good calibration.
#[derive(Debug, thiserror::Error)]
pub enum LastGoodError {
    /// The file is missing, unreadable, or not for this configuration.
    #[error("{0}")]
    File(#[source] CalibrationFileError),
    /// The file's values do not give a valid sensor.
    #[error("{}: {source}", path.display())]
    Values {
        path: PathBuf,
        #[source]
        source: InvalidValues,
    },
}

/// The calibration the pipeline reconstructs with: the model and where it came from.
#[derive(Clone, Debug)]
pub struct Active {
    pub values: Values,
    pub model: StereoModel,
    pub status: CalibrationStatus,
}

/// Our MBSC with the weak prior towards the nominal design: on flat designs one direction of
/// (mu1, mu2, d) is barely seen by the markers, and without the prior it runs into a bound,
/// where the gate would reject the calibration for a pinned parameter.
/// With an `anchor` (the daemon's `[startup] reference`) it refines that calibration.
/// `cancel` ends it early (the daemon's shutdown) with [`mbsc::MbscError::Cancelled`].
pub fn self_calibrate(
    cfg: &SensorConfig,
    obs: &[Observation],
    noise_floor_px: Option<f64>,
    anchor: Option<&mbsc::Anchor>,
    cancel: &Cancel,
) -> Result<Outcome, mbsc::MbscError> {
    let opts = MbscOptions {
        prior: true,
        anchor: anchor.cloned(),
        noise_floor_px,
        ..MbscOptions::default()
    }
    .with_cancel(cancel);
    mbsc::calibrate(cfg, obs, Method::Absolute, &opts, |_, _| {})
}

/// What the gate makes of a self-calibration.
#[derive(Clone, Debug, PartialEq)]
pub enum Verdict {
    /// Good: used and saved.
    Pass,
    /// It fits the rest markers, but its predicted error is above the gate's (or a parameter is
    /// pinned at a bound): used (and saved) only where it still predicts better than the
    /// fallback.
    Doubtful(String),
    /// It does not describe the markers (too few, residuals far above the noise floor): never
    /// used.
    Unfit(String),
}

/// A self-calibration with what the gate found.
#[derive(Clone, Debug)]
pub struct Judged {
    pub outcome: Outcome,
    /// Its predicted reconstruction error, `None` where the model cannot give it.
    pub predicted: Option<PredictedError>,
    /// The residual a perfect model would leave (px): one frame's detection noise over the
    /// square root of the frames averaged; NaN if unknown (one frame).
    pub noise_floor_px: f64,
    pub verdict: Verdict,
}

impl Judged {
    /// The predicted calibration error (mm), infinite where unknown.
    pub fn predicted_mm(&self) -> f64 {
        self.predicted
            .map_or(f64::INFINITY, |p| p.calibration_mm)
            .max(0.0)
    }
}

/// `x <= max`, false for NaN (a missing figure fails the gate).
fn within(x: f64, max: f64) -> bool {
    x <= max
}

/// Judges a self-calibration made from `rest`: it must use enough markers and fit them (the
/// reprojection RMS under the gate's, and within `max_residual_excess` of the noise floor), and
/// then its predicted reconstruction error must be within the gate's and no parameter pinned at
/// its bound. Per-parameter deviations are not judged alone: a direction the markers cannot see
/// that moves no point is harmless, one that moves points in depth shows in the prediction.
pub fn judge(cfg: &SensorConfig, o: Outcome, rest: &RestMarkers, gate: &QualityGate) -> Judged {
    let noise_floor_px = rest.noise_floor_px().unwrap_or(f64::NAN);
    let predicted = predict::of_outcome(cfg, &o, rest.noise_px);
    let verdict = verdict(&o, predicted.as_ref(), noise_floor_px, gate);
    Judged {
        outcome: o,
        predicted,
        noise_floor_px,
        verdict,
    }
}

// `!(x <= limit)` on purpose: a NaN residual fails the gate.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
fn verdict(
    o: &Outcome,
    predicted: Option<&PredictedError>,
    noise_floor_px: f64,
    gate: &QualityGate,
) -> Verdict {
    if o.markers_used < gate.min_markers {
        return Verdict::Unfit(format!(
            "only {} markers used (the gate needs {})",
            o.markers_used, gate.min_markers
        ));
    }
    let get = |k: &str| o.residuals.get(k).copied().unwrap_or(f64::NAN);
    let rms = get("reprojection_rms_px");
    if !within(rms, gate.max_reprojection_px) {
        return Verdict::Unfit(format!(
            "reprojection RMS {rms:.4} px is above the gate's {} px",
            gate.max_reprojection_px
        ));
    }
    if noise_floor_px.is_finite() && !within(rms, gate.max_residual_excess * noise_floor_px) {
        return Verdict::Unfit(format!(
            "reprojection RMS {rms:.4} px is {:.0} times the noise floor of {noise_floor_px:.4} px \
             (the gate allows {}): the model does not describe these markers",
            rms / noise_floor_px,
            gate.max_residual_excess
        ));
    }
    let dist = get("marker_distance_mm");
    if !within(dist, gate.max_marker_distance_mm) {
        return Verdict::Unfit(format!(
            "mean marker distance {dist:.4} mm is above the gate's {} mm",
            gate.max_marker_distance_mm
        ));
    }
    for (k, p) in o.parameterisation.params.iter().enumerate() {
        let width = p.upper - p.lower;
        let x = o.x.get(k).copied().unwrap_or(f64::NAN);
        let margin = gate.bound_margin * width;
        if !(x - p.lower > margin && p.upper - x > margin) {
            return Verdict::Doubtful(format!(
                "`{}` = {x:.5} is pinned at its bound [{}, {}]",
                p.name, p.lower, p.upper
            ));
        }
    }
    match predicted {
        None => Verdict::Doubtful("its reconstruction error cannot be predicted".into()),
        Some(p) if !p.calibration_mm.is_finite() => Verdict::Doubtful(
            "a parameter that moves the points is not determined by the markers: the predicted \
             error is unbounded"
                .into(),
        ),
        Some(p) if !within(p.calibration_mm, gate.max_predicted_error_mm) => {
            Verdict::Doubtful(format!(
                "predicted reconstruction error {:.4} mm is above the gate's {} mm",
                p.calibration_mm, gate.max_predicted_error_mm
            ))
        }
        Some(_) => Verdict::Pass,
    }
}

/// Whether to use a judged self-calibration rather than the fallback the daemon would take
/// instead (whose predicted error is `fallback_mm`: the last good file's, the reference's, or
/// the nominal values' from the design's prior; NaN when a file does not say): a pass always, a
/// doubtful one only where it predicts a smaller error, so that the daemon never publishes with a
/// worse calibration than the one it has, nor falls back to nominal values its fit beats.
pub fn use_fresh(j: &Judged, fallback_mm: f64) -> bool {
    match &j.verdict {
        Verdict::Pass => true,
        Verdict::Unfit(_) => false,
        Verdict::Doubtful(_) => j.predicted_mm() < fallback_mm,
    }
}

/// The calibration the start-up would fall back to, named, and its predicted error (mm): the
/// last good file (NaN if it does not say), else the reference, else the nominal values.
pub fn fallback_prediction(cfg: &crate::pipeline::config::DaemonConfig) -> (String, f64) {
    let s = &cfg.sensor;
    if let Ok((a, _)) = last_good_file(s, &cfg.calibration_file) {
        return (
            format!(
                "the last good calibration {}",
                cfg.calibration_file.display()
            ),
            a.status.predicted_error_mm,
        );
    }
    if let Some(r) = &cfg.reference {
        return (
            format!("the reference calibration {}", r.path.display()),
            r.predicted_error_mm,
        );
    }
    ("the nominal values".to_string(), nominal_predicted_mm(s))
}

/// The predicted error (mm) of the nominal values, their uncertainty the design's prior.
pub fn nominal_predicted_mm(cfg: &SensorConfig) -> f64 {
    predict::of_nominal(cfg, 0.0).map_or(f64::INFINITY, |p| p.calibration_mm)
}

/// The residual the daemon reports for a calibration (mean marker distance, mm).
pub fn residual_of(residuals: &std::collections::BTreeMap<String, f64>) -> f64 {
    residuals
        .get("marker_distance_mm")
        .copied()
        .unwrap_or(f64::NAN)
}

/// The model at values layered over the configuration's nominal ones.
pub fn active(
    cfg: &SensorConfig,
    over: &Values,
    status: CalibrationStatus,
) -> Result<Active, InvalidValues> {
    let mut values = cfg.values.clone();
    for (k, x) in over.iter() {
        values.set(k, *x);
    }
    let model = cfg.model_at(&values).map_err(InvalidValues)?;
    Ok(Active {
        values,
        model,
        status,
    })
}

/// The configuration's nominal values.
pub fn nominal(cfg: &SensorConfig) -> Active {
    Active {
        values: cfg.values.clone(),
        model: cfg.model(),
        status: CalibrationStatus {
            source: CalibrationSource::Nominal,
            method: "nominal".into(),
            residual: f64::NAN,
            predicted_error_mm: nominal_predicted_mm(cfg),
            created: SystemTime::now(),
        },
    }
}

/// What decides between equally good self-calibrations: another calibration's values.
pub struct Reference<'a> {
    pub values: &'a Values,
    /// Named in the log: `the last good calibration (PATH)`, `--near PATH`.
    pub name: String,
    /// The reference is itself a self-calibration that could not choose (its file lists other
    /// solutions): taking the solution nearest it keeps the answer steady from run to run, but
    /// decides nothing.
    pub undecided: bool,
}

/// How a user decides an ambiguous self-calibration.
const DECIDE_HINT: &str = "boards pressed into the gel at a tilt with a long rest recording \
     (`gelstereo calibrate ummr --rest`; boards laid flat on a flat gel do not decide it), handed \
     over as the reference to refine (`gelstereo run --reference FILE`, `calibrate mbsc --anchor \
     FILE`), or just to choose the floor (`run --calibration FILE`, `calibrate mbsc --near FILE`)";

/// Where the rest markers fit other solutions as well as the best ([`Outcome::alternatives`]),
/// takes the one nearest `reference` (the last good calibration: the sensor has not changed its
/// indices since), in units of each parameter's bound interval. Without a reference the best
/// fit stays, with a warning; either way the choice is logged.
pub fn resolve_ambiguity(mut o: Outcome, reference: Option<Reference>) -> Outcome {
    // An alternative of another length (the design solution, without shape-deviation terms the
    // best one carries) cannot stand in for it.
    let len = o.x.len();
    o.alternatives.retain(|a| a.x.len() == len);
    if o.alternatives.is_empty() {
        return o;
    }
    let names: Vec<String> = o.parameterisation.names().map(String::from).collect();
    let describe = |x: &[f64]| -> String {
        names
            .iter()
            .zip(x)
            .map(|(n, v)| format!("{n} {v:.4}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let Some(reference) = reference else {
        tracing::warn!(
            "self-calibration is ambiguous: {} other solution(s) fit the rest markers as well \
             (first: {}), and clouds from the wrong one can be several times less accurate in \
             depth; keeping the best fit ({}). What decides it: {DECIDE_HINT}",
            o.alternatives.len(),
            describe(&o.alternatives[0].x),
            describe(&o.x)
        );
        return o;
    };
    if reference.undecided {
        tracing::warn!(
            "self-calibration is still ambiguous: {} is itself a self-calibration that could not \
             choose; taking the solution nearest it, so the answer stays the same from run to \
             run, but nothing has decided it. What decides it: {DECIDE_HINT}",
            reference.name
        );
    }
    let distance = |x: &[f64]| -> f64 {
        o.parameterisation
            .params
            .iter()
            .zip(x)
            .map(|(p, v)| {
                let r = reference.values.get_or(&p.name, *v);
                ((v - r) / (p.upper - p.lower).max(1e-12)).powi(2)
            })
            .sum()
    };
    let nearest = o
        .alternatives
        .iter()
        .enumerate()
        .map(|(k, a)| (k, distance(&a.x)))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    match nearest {
        Some((k, d)) if d < distance(&o.x) => {
            let alt = o.alternatives.remove(k);
            tracing::warn!(
                "self-calibration is ambiguous: taking the solution nearest {} ({}) over the \
                 best fit ({}, chi-square {:.1} lower)",
                reference.name,
                describe(&alt.x),
                describe(&o.x),
                alt.delta_chi2
            );
            let old_x = std::mem::replace(&mut o.x, alt.x);
            let old_values = std::mem::replace(&mut o.values, alt.values);
            let old_std = std::mem::replace(&mut o.std, alt.std);
            // The others' chi-square is now counted from the solution taken.
            for other in &mut o.alternatives {
                other.delta_chi2 -= alt.delta_chi2;
            }
            o.alternatives.insert(
                0,
                crate::calibration::mbsc::Alternative {
                    x: old_x,
                    values: old_values,
                    std: old_std,
                    delta_chi2: -alt.delta_chi2,
                },
            );
        }
        _ => tracing::info!(
            "self-calibration is ambiguous; the best fit ({}) is also the solution nearest {}",
            describe(&o.x),
            reference.name
        ),
    }
    o
}

/// The last good calibration file, if there is a usable one.
pub fn last_good(cfg: &SensorConfig, path: &Path) -> Result<Active, LastGoodError> {
    last_good_file(cfg, path).map(|(a, _)| a)
}

/// [`last_good`] and the file it came from (read once).
pub fn last_good_file(
    cfg: &SensorConfig,
    path: &Path,
) -> Result<(Active, CalibrationFile), LastGoodError> {
    let (f, values) = CalibrationFile::read_checked(path, cfg).map_err(LastGoodError::File)?;
    let mut status = file_status(
        path,
        &f.method,
        residual_of(&f.residuals),
        CalibrationSource::LastGood,
    );
    status.predicted_error_mm = f.predicted_calibration_mm();
    let a = active(cfg, &values, status).map_err(|source| LastGoodError::Values {
        path: path.to_path_buf(),
        source,
    })?;
    Ok((a, f))
}

/// The status of a calibration read from `path`: created when the file was last written.
pub fn file_status(
    path: &Path,
    method: &str,
    residual: f64,
    source: CalibrationSource,
) -> CalibrationStatus {
    CalibrationStatus {
        source,
        method: method.to_string(),
        residual,
        predicted_error_mm: f64::NAN,
        created: std::fs::metadata(path)
            .and_then(|m| m.modified())
            .unwrap_or_else(|_| SystemTime::now()),
    }
}
