//! `evaluate`: the paper's accuracy table on a probe recording. The probe dot is found in both
//! images of every frame; each method reconstructs the same detections and is compared with the
//! recorded truth: X, Y, Z mean absolute error and MEDE, by depth and by radial region, and SVG
//! plots of them.
//!
//! Methods: TTM (in-air cameras, no refraction), CPAM (cameras calibrated through the gel) and
//! UMMR with its F1-only and F2-only ablations from `--checkerboard`, the paper's MBSC and ours
//! from `--rest`, any `--calibration name=file`, and the oracle (the recording's true parameters).

use super::calibrate::{
    boards_on_contact, checkerboard_views, rest_observations, run_mbsc, run_ummr,
};
use super::common::config_for;
use super::{CliResult, Failure};
use crate::calibration::cpam::calibrate_cpam;
use crate::calibration::mbsc::Method;
use crate::calibration::observe;
use crate::calibration::ummr::{BoardView, Weights};
use crate::calibration::zhang::{calibrate_stereo, StereoView, ZhangOptions};
use crate::calibration::CalibrationFile;
use crate::detect::probe::ProbeDetector;
use crate::eval::{self, svg, MethodErrors, ProbeSample};
use crate::geometry::{StereoModel, Vec2};
use crate::recording::Recording;
use anyhow::{anyhow, Context};
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
pub struct EvaluateArgs {
    /// Sensor configuration: a TOML file or a built-in design name (default: the recording's).
    #[arg(long, short = 'c')]
    pub config: Option<String>,
    /// Probe recording with truth (`simulate --scene probe`, or a CNC probe run with positions).
    pub recording: PathBuf,
    /// A calibration file to evaluate, as NAME=FILE (repeatable).
    #[arg(long = "calibration", value_name = "NAME=FILE")]
    pub calibrations: Vec<String>,
    /// Checkerboard recording through the gel: CPAM, UMMR and its ablations.
    #[arg(long)]
    pub checkerboard: Option<PathBuf>,
    /// Rest recording: the paper's MBSC and ours.
    #[arg(long)]
    pub rest: Option<PathBuf>,
    /// Average the rest markers over at most this many frames.
    #[arg(long, default_value_t = 256, value_parser = crate::cli::rest_frame_count)]
    pub rest_frames: usize,
    /// In-air checkerboard recording: TTM with cameras calibrated from it (default: the
    /// configuration's in-air cameras).
    #[arg(long)]
    pub air: Option<PathBuf>,
    /// Write SVG plots into this directory.
    #[arg(long)]
    pub plots: Option<PathBuf>,
    /// Write the figures as JSON to this file: each method's MEDE and its ratio to the oracle,
    /// and each calibration's predicted error and its largest parameter error in deviations.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Seed of the calibrations' differential evolution.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// The probe samples of a recording: truth and detections of every frame where the dot is found.
fn probe_samples(rec: &Recording) -> CliResult<(Vec<ProbeSample>, usize)> {
    let size = rec.image_size();
    let mut det = ProbeDetector::with_defaults(size.width, size.height).map_err(Failure::usage)?;
    let (mut out, mut missed) = (Vec::new(), 0);
    let b = super::common::bar(rec.len() as u64, "probe dot", "frames");
    for i in 0..rec.len() {
        b.inc(1);
        let truth = rec.truth(i).map_err(Failure::usage)?;
        let Some(p) = truth.and_then(|t| t.probe) else {
            return Err(Failure::usage(anyhow!(
                "{}: frame {i} has no probe truth (truth/{i:06}.json with `probe`); evaluation \
                 needs the true probe positions",
                rec.dir().display()
            )));
        };
        let f = rec.frame(i).map_err(Failure::usage)?;
        match det
            .find_pair(&f.left, &f.right)
            .map_err(|e| Failure::usage(anyhow!("frame {i}: {e}")))?
        {
            Some(pair) => out.push(ProbeSample {
                pixels: pair.pixel_pair(),
                truth: p.position,
                depth: p.depth_mm,
                surface_point: p.surface_point,
            }),
            None => missed += 1,
        }
    }
    b.finish_and_clear();
    Ok((out, missed))
}

fn stereo_views(views: &[BoardView]) -> Vec<StereoView> {
    views
        .iter()
        .map(|v| StereoView {
            left: Some(v.corners.iter().map(|c| c.left).collect::<Vec<Vec2>>()),
            right: Some(v.corners.iter().map(|c| c.right).collect()),
        })
        .collect()
}

/// Rows the evaluation names itself; `-alt<k>` rows follow the MBSC ones.
const BUILT_IN_ROWS: [&str; 10] = [
    "ttm",
    "nominal",
    "cpam",
    "ummr",
    "ummr-f1",
    "ummr-f2",
    "mbsc-paper",
    "mbsc",
    "ummr+mbsc",
    "oracle",
];

/// The `--calibration NAME=FILE` arguments, read: each name its own row, each file this sensor's.
fn calibration_args(
    specs: &[String],
    cfg: &crate::config::SensorConfig,
) -> CliResult<Vec<(String, String, CalibrationFile)>> {
    let mut out: Vec<(String, String, CalibrationFile)> = Vec::new();
    for spec in specs {
        let (name, file) = spec
            .split_once('=')
            .filter(|(n, f)| !n.is_empty() && !f.is_empty())
            .ok_or_else(|| Failure::usage(anyhow!("--calibration `{spec}`: expected NAME=FILE")))?;
        if BUILT_IN_ROWS.contains(&name) || name.contains("-alt") {
            return Err(Failure::usage(anyhow!(
                "--calibration `{spec}`: `{name}` is the name of one of the evaluation's own rows; \
                 choose another (e.g. `my-{name}`)"
            )));
        }
        if out.iter().any(|(n, _, _)| n == name) {
            return Err(Failure::usage(anyhow!(
                "--calibration `{spec}`: the name `{name}` is given twice"
            )));
        }
        let f = CalibrationFile::read_checked(Path::new(file), cfg)
            .map_err(Failure::usage)?
            .0;
        out.push((name.to_string(), file.to_string(), f));
    }
    Ok(out)
}

fn open(p: &Path) -> CliResult<Recording> {
    Recording::open(p).map_err(Failure::usage)
}

/// A further recording (rest, boards, air), with a warning when another sensor made it.
fn open_for(p: &Path, cfg: &crate::config::SensorConfig) -> CliResult<Recording> {
    let rec = open(p)?;
    super::common::warn_if_other_sensor(cfg, &rec);
    Ok(rec)
}

pub fn evaluate(a: EvaluateArgs) -> CliResult {
    let rec = open(&a.recording)?;
    let (cfg, _) = config_for(&a.config, &None, &rec)?;
    // Checked before the minutes of detection and calibration.
    let extra = calibration_args(&a.calibrations, &cfg)?;
    // The report's folder, created first so that one that cannot be fails at once (exit 1).
    if let Some(dir) = a.json.as_deref().and_then(Path::parent) {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("--json: {}: cannot create", dir.display()))?;
        }
    }
    let (samples, missed) = probe_samples(&rec)?;
    if samples.is_empty() {
        return Err(Failure::usage(anyhow!(
            "{}: the probe dot was found in no frame",
            a.recording.display()
        )));
    }
    println!(
        "{}: probe dot found in both images of {} of {} frames",
        a.recording.display(),
        samples.len(),
        samples.len() + missed
    );
    let size = rec.image_size();
    let size = (size.width, size.height);
    let mut models: Vec<(String, StereoModel)> = Vec::new();
    let mut notes: Vec<String> = Vec::new();
    let mut outcomes: Vec<(String, crate::calibration::mbsc::Outcome, f64)> = Vec::new();

    // TTM: the in-air cameras, from --air or the configuration.
    let ttm_rig = match &a.air {
        Some(dir) => {
            let air = open_for(dir, &cfg)?;
            let board = observe::air_board_of(&cfg).map_err(Failure::usage)?;
            let found = observe::board_views(&air, &board, observe::CornerFloor::Skip, || {})
                .map_err(|e| Failure::usage(anyhow!("{}: {e}", dir.display())))?;
            let c = calibrate_stereo(
                &board,
                &stereo_views(&found.views),
                size,
                size,
                &ZhangOptions::default(),
            )
            .map_err(|e| Failure::usage(anyhow!("{}: in-air calibration: {e}", dir.display())))?;
            c.rig
        }
        None => cfg.rig,
    };
    models.push((
        "ttm".into(),
        StereoModel::new(ttm_rig, crate::geometry::trace::LayerStack::air()),
    ));
    // What a start-up without any calibration would give: the baseline a calibration must beat.
    models.push(("nominal".into(), cfg.model()));

    let mut flat_contact = cfg
        .contact_at(&cfg.values)
        .ok()
        .and_then(|s| s.as_plane())
        .is_some();
    let rest_obs = match &a.rest {
        Some(dir) => Some(rest_observations(
            &open_for(dir, &cfg)?,
            &cfg,
            &cfg.values,
            a.rest_frames,
        )?),
        None => None,
    };
    let mut board_views = None;
    match &a.checkerboard {
        Some(dir) => {
            let board_rec = open_for(dir, &cfg)?;
            if flat_contact && boards_on_contact(&board_rec) == Some(false) {
                // Pressed, tilted boards: the joint fit must not hold them to the contact plane.
                flat_contact = false;
                notes
                    .push("ummr+mbsc: boards pressed into the gel, not held to the contact".into());
            }
            let views = checkerboard_views(&board_rec, &cfg)?;
            board_views = Some(views.clone());
            let board = observe::board_of(&cfg).map_err(Failure::usage)?;
            match calibrate_cpam(
                &board,
                &stereo_views(&views),
                size,
                size,
                &ZhangOptions::default(),
                Some(&cfg.rig),
            ) {
                Ok((_, m)) => models.push(("cpam".into(), m)),
                Err(e) => notes.push(format!("cpam skipped: {e}")),
            }
            for (name, w) in [
                ("ummr", Weights::full(&cfg)),
                ("ummr-f1", Weights::F1_ONLY),
                ("ummr-f2", Weights::F2_ONLY),
            ] {
                let o = run_ummr(&cfg, &views, w, false, &[], None, a.seed)?;
                eprintln!("{name}: {:.2} s", o.seconds);
                models.push((name.into(), model_at(&cfg, &o.values, name)?));
                outcomes.push((name.to_string(), o, 0.0));
            }
        }
        None => notes.push("cpam, ummr, ummr-f1, ummr-f2 skipped: no --checkerboard".into()),
    }
    match &rest_obs {
        Some(rest) => {
            for m in [Method::Paper, Method::Absolute] {
                let o = run_mbsc(&cfg, rest, m, a.seed, None)?;
                eprintln!("{}: {:.2} s", m.name(), o.seconds);
                models.push((m.name().into(), model_at(&cfg, &o.values, m.name())?));
                // A second solution that fits the rest markers as well gets its own row: the
                // probe shows which of the two the sensor is, which the markers could not.
                for (k, alt) in o.alternatives.iter().enumerate() {
                    let name = format!("{}-alt{}", m.name(), k + 1);
                    let model = model_at(&cfg, &alt.values, &name)?;
                    models.push((name, model));
                }
                outcomes.push((m.name().to_string(), o, rest.noise_px));
            }
        }
        None => notes.push("mbsc-paper, mbsc skipped: no --rest".into()),
    }
    // Beyond the paper: boards and markers together (held to a flat contact plane they lie on).
    match (&board_views, &rest_obs) {
        (Some(views), Some(rest)) => {
            let o = run_ummr(
                &cfg,
                views,
                Weights::full(&cfg),
                flat_contact,
                &rest.observations,
                rest.noise_floor_px(),
                a.seed,
            )?;
            eprintln!("ummr+mbsc: {:.2} s", o.seconds);
            models.push(("ummr+mbsc".into(), model_at(&cfg, &o.values, "ummr+mbsc")?));
            outcomes.push(("ummr+mbsc".into(), o, rest.noise_px));
        }
        _ => notes.push("ummr+mbsc skipped: needs --checkerboard and --rest".into()),
    }
    for (name, file, f) in &extra {
        let mut v = cfg.values.clone();
        for (k, x) in f.values.iter() {
            v.set(k, *x);
        }
        models.push((name.clone(), model_at(&cfg, &v, file)?));
    }
    let oracle = match rec.true_values() {
        Some(v) => {
            let mut all = cfg.values.clone();
            for (k, x) in v.iter() {
                all.set(k, *x);
            }
            models.push(("oracle".into(), model_at(&cfg, &all, "oracle")?));
            Some("oracle")
        }
        None => {
            notes.push("oracle skipped: the recording carries no true parameters".into());
            None
        }
    };

    let methods: Vec<MethodErrors> = models
        .iter()
        .map(|(n, m)| MethodErrors::compute(n, m, &samples))
        .collect();
    println!("\n{}", eval::table(&methods, oracle));
    let claims = claims(&cfg, &outcomes, &extra, &mut notes);
    let mut checks = self_checks(&cfg, &claims, &methods, &samples, rec.true_values());
    if let (Some(t), Some(rest), Some((_, mbsc, _))) = (
        rec.true_values(),
        &rest_obs,
        outcomes.iter().find(|(n, _, _)| n == "mbsc"),
    ) {
        checks.extend(bound_check(&cfg, t, rest, mbsc, &methods, &samples));
    }
    println!("{}", self_check_table(&checks));
    let depths = eval::depth_levels(&samples);
    let depth_labels: Vec<String> = depths.iter().map(|d| format!("{d:.2}")).collect();
    let regions = eval::regions(&samples);
    if let Some(path) = &a.json {
        // MEDE and point count of a group, null where no point of it was reconstructed.
        let group = |m: &MethodErrors, member: &dyn Fn(usize) -> bool| {
            let d = m.distances(member);
            serde_json::json!({
                "mede_mm": (!d.is_empty()).then(|| eval::mean(&d)).and_then(finite),
                "points": d.len(),
            })
        };
        let oracle_mede = methods
            .iter()
            .find(|m| m.name == "oracle")
            .map(|m| m.summary().mede);
        let report = serde_json::json!({
            "sensor": cfg.name,
            "probe_samples": samples.len(),
            "methods": methods.iter().map(|m| {
                let r = m.summary();
                serde_json::json!({
                    "name": m.name,
                    "mede_mm": finite(r.mede),
                    "ratio_to_oracle": oracle_mede.and_then(|o| finite(r.mede / o)),
                    "mae_mm": {"x": finite(r.x), "y": finite(r.y), "z": finite(r.z)},
                    "reconstructed": r.reconstructed,
                    "failed": r.failed,
                    "by_depth": depths.iter().map(|&level| {
                        let mut g = group(m, &|i| eval::at_depth(&samples, i, level));
                        g["depth_mm"] = serde_json::json!(level);
                        g
                    }).collect::<Vec<_>>(),
                    "by_region": eval::REGIONS.iter().enumerate().map(|(k, name)| {
                        let mut g = group(m, &|i| regions[i] == k);
                        g["region"] = serde_json::json!(name);
                        g
                    }).collect::<Vec<_>>(),
                })
            }).collect::<Vec<_>>(),
            "calibrations": checks,
        });
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, text + "\n")
            .map_err(|e| anyhow!("{}: cannot write: {e}", path.display()))?;
    }
    for n in &notes {
        println!("note: {n}");
    }
    println!(
        "\nMEDE (mm) by depth (mm):\n{}",
        eval::group_table(&methods, "depth", &depth_labels, |g, i| {
            eval::at_depth(&samples, i, depths[g])
        })
    );
    let region_labels: Vec<String> = eval::REGIONS.iter().map(|s| s.to_string()).collect();
    println!(
        "MEDE (mm) by radial region:\n{}",
        eval::group_table(&methods, "region", &region_labels, |g, i| regions[i] == g)
    );
    if let Some(dir) = &a.plots {
        write_plots(dir, &cfg.name, &methods, &samples, &depths, &regions)?;
        println!("plots in {}", dir.display());
    }
    Ok(())
}

/// What a calibration says of itself, beside what the probe measured.
#[derive(Clone, Debug, serde::Serialize)]
struct SelfCheck {
    name: String,
    /// Its predicted calibration error at rest and through the gel (mm,
    /// [`crate::calibration::predict`]).
    predicted_mm: Option<f64>,
    /// The MEDE it predicts on the probe: the oracle's errors there (the probe's detection
    /// errors) plus its own predicted calibration error.
    predicted_mede_mm: Option<f64>,
    mede_mm: Option<f64>,
    /// Where the recording knows the true values, the design parameter with the largest error in
    /// units of its reported deviation (an honest deviation keeps this at 3 or less), and that
    /// ratio.
    worst_parameter: Option<String>,
    worst_z: Option<f64>,
}

fn finite(x: f64) -> Option<f64> {
    x.is_finite().then_some(x)
}

/// What a calibration says of itself, in the configuration's parameterisation: its design
/// parameters, their covariance and deviations, and its predicted calibration error (mm).
struct Claim {
    name: String,
    x: Vec<f64>,
    covariance: nalgebra::DMatrix<f64>,
    std: Vec<f64>,
    predicted_mm: Option<f64>,
}

/// The claims of the calibrations run here and of the files given (a file's only where its
/// design parameters are the configuration's, in its order, with their covariance).
fn claims(
    cfg: &crate::config::SensorConfig,
    outcomes: &[(String, crate::calibration::mbsc::Outcome, f64)],
    files: &[(String, String, CalibrationFile)],
    notes: &mut Vec<String>,
) -> Vec<Claim> {
    use crate::calibration::predict;
    let nd = cfg.parameterisation.len();
    let mut out: Vec<Claim> = outcomes
        .iter()
        .filter_map(|(name, o, noise)| {
            Some(Claim {
                name: name.clone(),
                x: o.x.get(..nd)?.to_vec(),
                covariance: o.covariance.clone(),
                std: o.std.clone(),
                predicted_mm: predict::of_outcome(cfg, o, *noise).map(|p| p.calibration_mm),
            })
        })
        .collect();
    for (name, file, f) in files {
        let names: Vec<&str> = f
            .parameters
            .iter()
            .take(nd)
            .map(|p| p.name.as_str())
            .collect();
        let same = names.iter().copied().eq(cfg.parameterisation.names());
        if !same || f.covariance.len() != nd || f.covariance.iter().any(|r| r.len() != nd) {
            notes.push(format!(
                "{name}: no predicted MEDE ({file} holds no covariance of this configuration's \
                 parameters)"
            ));
            continue;
        }
        let mut v = cfg.values.clone();
        for (k, x) in f.values.iter() {
            v.set(k, *x);
        }
        out.push(Claim {
            name: name.clone(),
            x: cfg.parameterisation.to_vector(&v),
            covariance: nalgebra::DMatrix::from_fn(nd, nd, |i, j| f.covariance[i][j]),
            std: f
                .parameters
                .iter()
                .take(nd)
                .map(|p| p.std.unwrap_or(f64::INFINITY))
                .collect(),
            predicted_mm: f.predicted_error.map(|p| p.calibration_mm),
        });
    }
    out
}

fn self_checks(
    cfg: &crate::config::SensorConfig,
    claims: &[Claim],
    methods: &[MethodErrors],
    samples: &[crate::eval::ProbeSample],
    truth: Option<&crate::sensor::Values>,
) -> Vec<SelfCheck> {
    use crate::calibration::predict;
    // The oracle's errors and their pixels, once for every calibration.
    let oracle = methods
        .iter()
        .find(|m| m.name == "oracle")
        .map(|or| oracle_samples(samples, or));
    claims
        .iter()
        .map(|c| {
            let mede = methods
                .iter()
                .find(|m| m.name == c.name)
                .map(|m| m.summary().mede);
            let predicted_mede = oracle.as_ref().and_then(|(px, err)| {
                predict::predicted_mede(cfg, &cfg.parameterisation, &c.x, &c.covariance, px, err)
            });
            let worst = truth.and_then(|t| {
                cfg.parameterisation
                    .params
                    .iter()
                    .enumerate()
                    .filter_map(|(k, q)| {
                        let sd = c.covariance.get((k, k))?.sqrt().max(*c.std.get(k)?);
                        Some((q.name.clone(), (c.x[k] - t.get(&q.name).ok()?) / sd))
                    })
                    .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
            });
            SelfCheck {
                name: c.name.clone(),
                predicted_mm: c.predicted_mm.and_then(finite),
                predicted_mede_mm: predicted_mede.and_then(finite),
                mede_mm: mede.and_then(finite),
                worst_z: worst.as_ref().map(|w| w.1),
                worst_parameter: worst.map(|w| w.0),
            }
        })
        .collect()
}

/// The Cramer-Rao bound of the rest markers with the weak prior, at the true values, for the
/// pixel error the MBSC fit left (its reprojection RMS, which holds the detection bias as well as
/// the noise): the MEDE an efficient estimator would reach on the probe with that data, as a
/// `crb` row (no parameter errors of its own).
fn bound_check(
    cfg: &crate::config::SensorConfig,
    truth: &crate::sensor::Values,
    rest: &crate::track::RestMarkers,
    mbsc: &crate::calibration::mbsc::Outcome,
    methods: &[MethodErrors],
    samples: &[crate::eval::ProbeSample],
) -> Option<SelfCheck> {
    use crate::calibration::{crb, predict};
    let mut values = cfg.values.clone();
    for (k, x) in truth.iter() {
        values.set(k, *x);
    }
    let x = cfg.parameterisation.to_vector(&values);
    let ids: Vec<u32> = rest.observations.iter().map(|o| o.id).collect();
    let sigma = *mbsc.residuals.get("reprojection_rms_px")?;
    let bound = crb::mbsc_bound(cfg, &x, &ids, Some(crate::calibration::mbsc::PRIOR_WIDTH)).ok()?;
    let nd = cfg.parameterisation.len();
    let cov = bound
        .covariance(sigma)
        .ok()?
        .view((0, 0), (nd, nd))
        .into_owned();
    let (px, err) = oracle_samples(samples, methods.iter().find(|m| m.name == "oracle")?);
    let mede = predict::predicted_mede(cfg, &cfg.parameterisation, &x, &cov, &px, &err)?;
    let points = predict::gel_points(cfg, &values);
    let p = predict::predicted_error(cfg, &values, &cfg.parameterisation, &x, &cov, 0.0, &points);
    Some(SelfCheck {
        name: "crb".into(),
        predicted_mm: p.and_then(|p| finite(p.calibration_mm)),
        predicted_mede_mm: finite(mede),
        mede_mm: None,
        worst_parameter: None,
        worst_z: None,
    })
}

/// The probe samples the oracle reconstructs: their pixels and the oracle's error there (the
/// probe's detection error, which a calibration's predicted MEDE adds its own error to).
fn oracle_samples(
    samples: &[crate::eval::ProbeSample],
    oracle: &MethodErrors,
) -> (Vec<[f64; 4]>, Vec<crate::geometry::Vec3>) {
    samples
        .iter()
        .zip(&oracle.errors)
        .filter_map(|(s, e)| e.map(|e| (s.pixels, e)))
        .unzip()
}

fn self_check_table(rows: &[SelfCheck]) -> String {
    let mut s = format!(
        "{:<12} {:>15} {:>15} {:>10} {:>7}  largest |error| / std\n",
        "calibration", "predicted (mm)", "pred. MEDE (mm)", "MEDE (mm)", "ratio"
    );
    let num = |x: Option<f64>| x.map_or("-".to_string(), |x| format!("{x:.5}"));
    for r in rows {
        let ratio = match (r.predicted_mede_mm, r.mede_mm) {
            (Some(p), Some(m)) => format!("{:.2}", p / m),
            _ => "-".into(),
        };
        let z = match (&r.worst_parameter, r.worst_z) {
            (Some(n), Some(z)) => format!("{z:+.2} ({n})"),
            _ => "-".into(),
        };
        s += &format!(
            "{:<12} {:>15} {:>15} {:>10} {ratio:>7}  {z}\n",
            r.name,
            num(r.predicted_mm),
            num(r.predicted_mede_mm),
            num(r.mede_mm)
        );
    }
    s
}

fn model_at(
    cfg: &crate::config::SensorConfig,
    v: &crate::sensor::Values,
    what: &str,
) -> CliResult<StereoModel> {
    cfg.model_at(v).map_err(|e| {
        Failure::usage(anyhow!(
            "{what}: the values do not give a valid sensor: {e}"
        ))
    })
}

fn write_plots(
    dir: &Path,
    sensor: &str,
    methods: &[MethodErrors],
    samples: &[ProbeSample],
    depths: &[f64],
    regions: &[usize],
) -> CliResult {
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let names: Vec<String> = methods.iter().map(|m| m.name.clone()).collect();
    let by = |groups: usize, member: &dyn Fn(usize, usize) -> bool| -> Vec<Vec<Vec<f64>>> {
        (0..groups)
            .map(|g| {
                methods
                    .iter()
                    .map(|m| m.distances(|i| member(g, i)))
                    .collect()
            })
            .collect()
    };
    let depth_labels: Vec<String> = depths.iter().map(|d| format!("{d:.1} mm")).collect();
    let d = by(depths.len(), &|g, i| eval::at_depth(samples, i, depths[g]));
    let r = by(3, &|g, i| regions[i] == g);
    let region_labels: Vec<String> = eval::REGIONS.iter().map(|s| s.to_string()).collect();
    let write = |name: &str, text: String| -> CliResult {
        let p = dir.join(name);
        std::fs::write(&p, text).with_context(|| format!("{}: cannot write", p.display()))?;
        Ok(())
    };
    write(
        "error_by_depth.svg",
        svg::box_plot(
            &format!("{sensor}: error by indentation depth"),
            &depth_labels,
            &names,
            &d,
        ),
    )?;
    write(
        "error_by_region.svg",
        svg::box_plot(
            &format!("{sensor}: error by radial region"),
            &region_labels,
            &names,
            &r,
        ),
    )?;
    let panels: Vec<Vec<(f64, f64, f64)>> = methods
        .iter()
        .map(|m| {
            m.points
                .iter()
                .zip(&m.errors)
                .filter_map(|(p, e)| Some((p.as_ref()?.x, p.as_ref()?.z, e.as_ref()?.norm())))
                .collect()
        })
        .collect();
    write(
        "points_by_error.svg",
        svg::error_picture(
            &format!("{sensor}: reconstructed probe points seen from the side (x right, z away from the cameras), coloured by error"),
            &names,
            &panels,
        ),
    )?;
    Ok(())
}
