//! The daemon's calibration decisions: averaging rest frames into MBSC observations, the quality
//! gate a self-calibration must pass, the fallbacks (last good file, nominal values), and
//! persisting a good result atomically.

use crate::calibration::mbsc::{self, MbscOptions, Method, Observation, Outcome};
use crate::calibration::{CalibrationFile, Cancel};
use crate::config::daemon::QualityGate;
use crate::config::SensorConfig;
use crate::geometry::{PixelPair, StereoModel, Vec2};
use crate::pipeline::output::{CalibrationSource, CalibrationStatus};
use crate::sensor::Values;
use std::path::Path;
use std::time::SystemTime;

/// A marker must be found in this fraction of the rest frames to be used.
const SEEN_FRACTION: f64 = 0.8;
/// A marker whose centre moves more than this between rest frames (px, RMS) is not at rest.
pub const MAX_REST_JITTER_PX: f64 = 0.5;

/// The calibration the pipeline reconstructs with: the model and where it came from.
#[derive(Clone, Debug)]
pub struct Active {
    pub values: Values,
    pub model: StereoModel,
    pub status: CalibrationStatus,
}

/// Per-id mean pixel pairs of rest frames (`frames[k][id]`), for markers seen in most frames and
/// steady across them.
pub fn average_rest(frames: &[Vec<Option<PixelPair>>]) -> Vec<Option<PixelPair>> {
    let ids = frames.iter().map(Vec::len).max().unwrap_or(0);
    let need = ((frames.len() as f64 * SEEN_FRACTION).ceil() as usize).max(1);
    (0..ids)
        .map(|id| {
            let seen: Vec<&PixelPair> = frames
                .iter()
                .filter_map(|f| f.get(id).and_then(Option::as_ref))
                .collect();
            if seen.len() < need {
                return None;
            }
            let n = seen.len() as f64;
            let mut mean = [0.0; 4];
            for p in &seen {
                for k in 0..4 {
                    mean[k] += p[k] / n;
                }
            }
            let var = seen
                .iter()
                .map(|p| (0..4).map(|k| (p[k] - mean[k]).powi(2)).sum::<f64>())
                .sum::<f64>()
                / n;
            (var.sqrt() <= MAX_REST_JITTER_PX).then_some(mean)
        })
        .collect()
}

/// Ids of markers seen in most frames whose centres move more than the rest jitter across
/// them: markers that are not at rest, which over several markers means the gel is touched.
pub fn moving_markers(frames: &[Vec<Option<PixelPair>>]) -> Vec<u32> {
    let steady = average_rest(frames);
    let seen = seen_in_most(frames);
    (0..seen.len())
        .filter(|&id| seen[id].is_some() && steady.get(id).is_none_or(Option::is_none))
        .map(|id| id as u32)
        .collect()
}

/// Per-id pixel pairs of the latest frame that saw each marker, for markers seen in most
/// frames: a rest shape when there is no still one (the gel stayed in contact), so that every
/// marker is published and displacements are at least continuous.
pub fn seen_in_most(frames: &[Vec<Option<PixelPair>>]) -> Vec<Option<PixelPair>> {
    let ids = frames.iter().map(Vec::len).max().unwrap_or(0);
    let need = ((frames.len() as f64 * SEEN_FRACTION).ceil() as usize).max(1);
    (0..ids)
        .map(|id| {
            let mut seen = frames.iter().filter_map(|f| f.get(id).copied().flatten());
            let count = seen.clone().count();
            (count >= need).then(|| seen.next_back()).flatten()
        })
        .collect()
}

/// MBSC observations from averaged rest pixels.
pub fn observations(rest: &[Option<PixelPair>]) -> Vec<Observation> {
    rest.iter()
        .enumerate()
        .filter_map(|(id, p)| {
            p.map(|p| Observation {
                id: id as u32,
                left: Vec2::new(p[0], p[1]),
                right: Vec2::new(p[2], p[3]),
            })
        })
        .collect()
}

/// Our MBSC with the weak prior towards the nominal design: on flat designs one direction of
/// (mu1, mu2, d) is barely seen by the markers, and without the prior it runs into a bound,
/// where the gate would reject the calibration for a pinned parameter.
/// With an `anchor` (the daemon's `[startup] reference`) it refines that calibration.
/// `cancel` ends it early (the daemon's shutdown) with [`mbsc::MbscError::Cancelled`].
pub fn self_calibrate(
    cfg: &SensorConfig,
    obs: &[Observation],
    anchor: Option<&mbsc::Anchor>,
    cancel: &Cancel,
) -> Result<Outcome, mbsc::MbscError> {
    let opts = MbscOptions {
        prior: true,
        anchor: anchor.cloned(),
        ..MbscOptions::default()
    }
    .with_cancel(cancel);
    mbsc::calibrate(cfg, obs, Method::Absolute, &opts, |_, _| {})
}

/// `x <= max`, false for NaN (a missing figure fails the gate).
fn within(x: f64, max: f64) -> bool {
    x <= max
}

/// Checks a self-calibration against the gate; the error says which test failed and by how much.
// `!(x <= limit)` on purpose: a NaN residual fails the gate.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
pub fn check_gate(o: &Outcome, gate: &QualityGate) -> Result<(), String> {
    if o.markers_used < gate.min_markers {
        return Err(format!(
            "only {} markers used (the gate needs {})",
            o.markers_used, gate.min_markers
        ));
    }
    let get = |k: &str| o.residuals.get(k).copied().unwrap_or(f64::NAN);
    let rms = get("reprojection_rms_px");
    if !within(rms, gate.max_reprojection_px) {
        return Err(format!(
            "reprojection RMS {rms:.4} px is above the gate's {} px",
            gate.max_reprojection_px
        ));
    }
    let dist = get("marker_distance_mm");
    if !within(dist, gate.max_marker_distance_mm) {
        return Err(format!(
            "mean marker distance {dist:.4} mm is above the gate's {} mm",
            gate.max_marker_distance_mm
        ));
    }
    for (k, p) in o.parameterisation.params.iter().enumerate() {
        let width = p.upper - p.lower;
        let x = o.x.get(k).copied().unwrap_or(f64::NAN);
        let margin = gate.bound_margin * width;
        if !(x - p.lower > margin && p.upper - x > margin) {
            return Err(format!(
                "`{}` = {x:.5} is pinned at its bound [{}, {}]",
                p.name, p.lower, p.upper
            ));
        }
        let s = o.std.get(k).copied().unwrap_or(f64::NAN);
        if !within(s, gate.max_std_fraction * width) {
            return Err(format!(
                "`{}` is undetermined: standard deviation {s:.4} is above {} of its bound interval",
                p.name, gate.max_std_fraction
            ));
        }
    }
    Ok(())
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
) -> Result<Active, String> {
    let mut values = cfg.values.clone();
    for (k, x) in over.iter() {
        values.set(k, *x);
    }
    let model = cfg
        .model_at(&values)
        .map_err(|e| format!("the calibrated values do not give a valid sensor: {e}"))?;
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
pub fn last_good(cfg: &SensorConfig, path: &Path) -> Result<Active, String> {
    last_good_file(cfg, path).map(|(a, _)| a)
}

/// [`last_good`] and the file it came from (read once).
pub fn last_good_file(
    cfg: &SensorConfig,
    path: &Path,
) -> Result<(Active, CalibrationFile), String> {
    let (f, values) = CalibrationFile::read_checked(path, cfg).map_err(|e| e.to_string())?;
    let status = file_status(
        path,
        &f.method,
        residual_of(&f.residuals),
        CalibrationSource::LastGood,
    );
    let a = active(cfg, &values, status).map_err(|e| format!("{}: {e}", path.display()))?;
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
        created: std::fs::metadata(path)
            .and_then(|m| m.modified())
            .unwrap_or_else(|_| SystemTime::now()),
    }
}
