//! `calibrate ummr` and `calibrate mbsc`: the refractive calibrations from recordings, with
//! progress bars, a final table (parameters, bounds, uncertainties, residuals) and the calibration
//! file written atomically (the previous good one kept as `<name>.prev`).

use crate::calibration::mbsc::{self, MbscOptions, Method, Outcome};
use crate::calibration::observe;
use crate::calibration::predict::PredictedError;
use crate::calibration::ummr::{self, UmmrOptions, Weights};
use crate::calibration::CalibrationFile;
use crate::cli::common::{bar, check_scene, config_for, warn_if_other_sensor};
use crate::cli::{CliResult, Failure};
use crate::config::SensorConfig;
use crate::pipeline::calibrate::Verdict;
use crate::recording::Recording;
use anyhow::anyhow;
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
pub struct UmmrArgs {
    /// Sensor configuration: a TOML file or a built-in design name (default: the recording's).
    #[arg(long, short = 'c')]
    pub config: Option<String>,
    /// Checkerboard recording (`simulate --scene checkerboard`, or boards pressed on a sensor).
    pub recording: PathBuf,
    /// Terms of the objective: `full` (the design's weights), `f1` (distances only) or `f2`
    /// (perpendicularity only): the paper's ablations.
    #[arg(long, default_value = "full")]
    pub terms: String,
    /// The boards lie on the flat contact surface (laid fully onto a flat gel, not pressed in:
    /// `simulate --board-tilt 0`): hold every corner to the contact plane too, which pins the
    /// shift in depth that distances and angles cannot see. Refused on a recording whose manifest
    /// says its boards are pressed in.
    #[arg(long)]
    pub on_contact: bool,
    /// Rest recording to calibrate jointly with (the boards and our MBSC's marker terms).
    #[arg(long)]
    pub rest: Option<PathBuf>,
    /// Average the rest markers over at most this many frames (the flat designs need about
    /// 256 to pin the plate's distance against its index).
    #[arg(long, default_value_t = 256, value_parser = crate::cli::rest_frame_count)]
    pub rest_frames: usize,
    /// Use recordings whose manifests name another scene (the boards' not `checkerboard`, the
    /// rest's not `rest`).
    #[arg(long)]
    pub force: bool,
    /// Seed of the differential evolution.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Calibration file to write (the previous one is kept as `<name>.prev`).
    #[arg(long, default_value = "calib.json")]
    pub out: PathBuf,
}

#[derive(clap::Args, Debug)]
pub struct MbscArgs {
    /// Sensor configuration: a TOML file or a built-in design name (default: the recording's).
    #[arg(long, short = 'c')]
    pub config: Option<String>,
    /// Calibration file whose values identify the markers (default: the nominal values).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Rest recording (`simulate --scene rest`, or the undeformed sensor).
    pub recording: PathBuf,
    /// `ours` (absolute positions and a reprojection bundle adjustment) or `paper` (pairwise
    /// distances of key markers).
    #[arg(long, default_value = "ours")]
    pub method: String,
    /// Average the markers over at most this many frames (more pin a flat design better).
    #[arg(long, default_value_t = 256, value_parser = crate::cli::rest_frame_count)]
    pub frames: usize,
    /// Where the rest markers fit several solutions equally well (behind a flat plate, or
    /// Palm1.0's two indices), take the one nearest this calibration file (an earlier
    /// `calibrate ummr`, say), as the daemon does with its last good calibration.
    #[arg(long, value_name = "FILE")]
    pub near: Option<PathBuf>,
    /// Refine this calibration file rather than replace it (ours only): its values and
    /// deviations are a prior, as the daemon's `[startup] reference` is. A calibration from
    /// pressed boards and many rest frames (`calibrate ummr --rest`) pins what a few rest frames
    /// of a flat design cannot.
    #[arg(long, value_name = "FILE")]
    pub anchor: Option<PathBuf>,
    /// Seed of the differential evolution.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Calibration file to write (the previous one is kept as `<name>.prev`).
    #[arg(long, default_value = "calib.json")]
    pub out: PathBuf,
    /// Also estimate low-order shape deviations (spherical harmonics of degrees 2 and 3) of every
    /// curved refracting surface, each coefficient within +-BOUND mm (ours only; overrides the
    /// configuration's `[calibration] shell_deviation`).
    #[arg(long, value_name = "BOUND")]
    pub shell_deviation: Option<crate::geometry::Real>,
    /// Use a recording whose manifest names a scene other than `rest` (pressed markers are
    /// no rest shape, and bias the calibration).
    #[arg(long)]
    pub force: bool,
    /// Write the calibration even where it does not describe the markers (too few of them, or
    /// residuals far above the noise floor: the daemon's default gate refuses it, and so does
    /// this command without the flag). Ours only: the paper's method is not judged.
    #[arg(long)]
    pub no_gate: bool,
}

pub(crate) fn parse_method(s: &str) -> CliResult<Method> {
    match s {
        "ours" | "absolute" => Ok(Method::Absolute),
        "paper" => Ok(Method::Paper),
        _ => Err(Failure::usage(anyhow!(
            "--method `{s}`: expected `ours` or `paper`"
        ))),
    }
}

pub(crate) fn parse_terms(s: &str, cfg: &SensorConfig) -> CliResult<Weights> {
    match s {
        "full" => Ok(Weights::full(cfg)),
        "f1" => Ok(Weights::F1_ONLY),
        "f2" => Ok(Weights::F2_ONLY),
        _ => Err(Failure::usage(anyhow!(
            "--terms `{s}`: expected `full`, `f1` or `f2`"
        ))),
    }
}

/// Rest markers of a recording, with a progress bar.
pub(crate) fn rest_observations(
    rec: &Recording,
    cfg: &SensorConfig,
    values: &crate::sensor::Values,
    frames: usize,
) -> CliResult<crate::track::RestMarkers> {
    let model = cfg.model_at(values).map_err(|e| {
        Failure::usage(anyhow!(
            "the calibrated values do not give a valid sensor: {e}"
        ))
    })?;
    let n = rec.len().min(frames.max(1));
    let b = bar(n as u64, "rest markers", "frames");
    let found = observe::rest_markers(rec, cfg, values, &model, frames, |_| b.inc(1))
        .map_err(|e| Failure::usage(anyhow!("{}: {e}", rec.dir().display())))?;
    b.finish_and_clear();
    let rest = found.rest;
    eprintln!(
        "{}: {} markers at rest in both images, averaged over {} of {} frames (detection noise \
         {:.4} px per frame)",
        rec.dir().display(),
        rest.observations.len(),
        found.frames_used,
        found.frames,
        rest.noise_px
    );
    // Markers that move are pressed (or mistracked): their means are no rest shape. Three are
    // the daemon's default contact threshold; one or two are usually a marker at the rim.
    if rest.moving.len() >= MOVING_WARN {
        let ids: Vec<String> = rest.moving.iter().take(8).map(u32::to_string).collect();
        eprintln!(
            "warning: {}: {} markers moved more than {} px between frames (ids {}{}): the gel \
             does not look at rest: they are left out",
            rec.dir().display(),
            rest.moving.len(),
            crate::track::frontend::MAX_REST_MOTION_PX,
            ids.join(", "),
            if rest.moving.len() > ids.len() {
                ", ..."
            } else {
                ""
            }
        );
    }
    Ok(rest)
}

/// Moving markers that make a warning: the daemon's default contact threshold.
const MOVING_WARN: usize = 3;

/// MBSC with a progress bar over the generations.
pub(crate) fn run_mbsc(
    cfg: &SensorConfig,
    rest: &crate::track::RestMarkers,
    method: Method,
    seed: u64,
    anchor: Option<mbsc::Anchor>,
) -> CliResult<Outcome> {
    let obs = &rest.observations;
    let mut opts = MbscOptions {
        anchor,
        noise_floor_px: rest.noise_floor_px(),
        ..MbscOptions::default()
    };
    opts.de.seed = seed;
    let b = bar(opts.de.max_generations as u64, method.name(), "generations");
    let out = mbsc::calibrate(cfg, obs, method, &opts, |g, _| b.set_position(g as u64))
        .map_err(|e| Failure::usage(anyhow!("{}: {e}", method.name())))?;
    b.finish_and_clear();
    Ok(out)
}

/// Board views of a checkerboard recording, with a progress bar.
pub(crate) fn checkerboard_views(
    rec: &Recording,
    cfg: &SensorConfig,
) -> CliResult<Vec<ummr::BoardView>> {
    let board = observe::board_of(cfg).map_err(Failure::usage)?;
    let b = bar(rec.len() as u64, "board corners", "frames");
    let found = observe::board_views(rec, &board, observe::CornerFloor::Measure, || b.inc(1))
        .map_err(|e| Failure::usage(anyhow!("{}: {e}", rec.dir().display())))?;
    b.finish_and_clear();
    eprintln!(
        "{}: the board in both images of {} of {} frames",
        rec.dir().display(),
        found.views.len(),
        rec.len()
    );
    for (i, why) in &found.rejected {
        eprintln!("  frame {i} not used: {why}");
    }
    Ok(found.views)
}

/// UMMR with a progress bar over the generations; with `on_contact` the corners are also held
/// to the contact plane, and with `markers` it is the joint UMMR + MBSC calibration.
pub(crate) fn run_ummr(
    cfg: &SensorConfig,
    views: &[ummr::BoardView],
    weights: Weights,
    on_contact: bool,
    markers: &[mbsc::Observation],
    noise_floor_px: Option<f64>,
    seed: u64,
) -> CliResult<Outcome> {
    let square = cfg.board.map(|b| b.square).unwrap_or(1.0);
    let mut opts = UmmrOptions {
        board_on_contact: on_contact,
        marker_noise_floor_px: noise_floor_px,
        ..UmmrOptions::default()
    };
    opts.de.seed = seed;
    let b = bar(opts.de.max_generations as u64, "ummr", "generations");
    let out = ummr::calibrate_joint(cfg, views, square, weights, markers, &opts, |g, _| {
        b.set_position(g as u64)
    })
    .map_err(|e| Failure::usage(anyhow!("ummr: {e}")))?;
    b.finish_and_clear();
    Ok(out)
}

/// The final table: parameters with bounds and standard deviations, then the residuals.
pub(crate) fn outcome_table(o: &Outcome, predicted: Option<&PredictedError>) -> String {
    let mut s = format!(
        "{}: {} generations, {} evaluations, {:.3} s, {} observations used\n\n",
        o.method, o.generations, o.evaluations, o.seconds, o.markers_used
    );
    s += &format!(
        "{:<10} {:>11} {:>11} {:>11} {:>11}  note\n",
        "parameter", "value", "lower", "upper", "std"
    );
    let ambiguity = o.ambiguity();
    for (k, p) in o.parameterisation.params.iter().enumerate() {
        // A design parameter's deviation includes the other solutions' spread (the covariance's).
        let local = o.std.get(k).copied().unwrap_or(f64::INFINITY);
        let std = if k < o.covariance.nrows() {
            local.max(o.covariance[(k, k)].sqrt())
        } else {
            local
        };
        let width = p.upper - p.lower;
        let at_bound =
            (o.x[k] - p.lower).abs() < 1e-3 * width || (p.upper - o.x[k]).abs() < 1e-3 * width;
        let undetermined = !std.is_finite() || std > 0.25 * width;
        // Another solution further than three local deviations: the std alone would mislead.
        let ambiguous = ambiguity[k] > 3.0 * std && ambiguity[k] > 1e-6 * width;
        let mut note = match (at_bound, undetermined) {
            (true, true) => "at a bound; not determined by the data".to_string(),
            (true, false) => "at a bound".to_string(),
            (false, true) => "not determined by the data".to_string(),
            (false, false) => String::new(),
        };
        if ambiguous {
            if !note.is_empty() {
                note += "; ";
            }
            note += &format!("ambiguous: another solution {:+.5} away", {
                let a = &o.alternatives;
                a.iter()
                    .filter_map(|a| a.x.get(k).map(|v| v - o.x[k]))
                    .max_by(|x, y| x.abs().total_cmp(&y.abs()))
                    .unwrap_or(0.0)
            });
        }
        let std = if !std.is_finite() {
            "inf".into()
        } else if std < 1e-3 {
            format!("{std:.2e}")
        } else {
            format!("{std:.5}")
        };
        s += &format!(
            "{:<10} {:>11.5} {:>11.4} {:>11.4} {:>11}  {note}\n",
            p.name, o.x[k], p.lower, p.upper, std
        );
    }
    for a in &o.alternatives {
        s += &format!(
            "\nanother solution fits the data as well (chi-square {:+.1} from the one above): ",
            // No "-0.0".
            if a.delta_chi2.abs() < 0.05 {
                0.0
            } else {
                a.delta_chi2
            }
        );
        let vals: Vec<String> = o
            .parameterisation
            .params
            .iter()
            .zip(&a.x)
            .map(|(p, v)| format!("{} {v:.5}", p.name))
            .collect();
        s += &vals.join(", ");
        s += "\n  the rest markers cannot tell these apart. Boards pressed into the gel at a tilt \
              (`calibrate ummr --rest`; boards laid flat on a flat gel do not decide it) or \
              a calibration of the sensor's materials can: `calibrate mbsc --near <that file>`, \
              or the daemon's last good calibration, then takes the nearest\n";
    }
    s += &match predicted {
        // Without rest frames (boards alone) no marker noise was measured: say so, not zero.
        Some(p) if p.total_mm.is_finite() && p.noise_px <= 0.0 => format!(
            "\npredicted reconstruction error (mean 3D error of a point of the gel, at rest or \
             pressed): {:.4} mm from the calibration (the same in every frame); the markers' \
             detection noise is not known without rest frames and is not included\n",
            p.calibration_mm
        ),
        Some(p) if p.total_mm.is_finite() => format!(
            "\npredicted reconstruction error (mean 3D error of a point of the gel, at rest or \
             pressed): {:.4} mm from the calibration (the same in every frame), {:.4} mm from one \
             frame's detection noise ({:.4} px), {:.4} mm in all\n",
            p.calibration_mm, p.detection_mm, p.noise_px, p.total_mm
        ),
        Some(_) => "\npredicted reconstruction error: unbounded (a parameter that moves the \
                    points is not determined by the data)\n"
            .to_string(),
        None => "\npredicted reconstruction error: not available (the model at these values \
                 cannot reconstruct the gel's points)\n"
            .to_string(),
    };
    s += "\nresiduals:\n";
    for (k, v) in &o.residuals {
        s += &format!("  {k:<28} {v:.6}\n");
    }
    s
}

/// Writes an outcome as the calibration file (atomically, keeping the last good one).
pub(crate) fn write_calibration(
    cfg: &SensorConfig,
    o: &Outcome,
    predicted: Option<PredictedError>,
    path: &Path,
) -> CliResult {
    CalibrationFile::from_outcome(&cfg.id, o)
        .with_prediction(predicted)
        .write_atomic(path)?;
    Ok(())
}

/// What the boards determine of the refractive indices by themselves, and what would if they do
/// not (issue 14: boards pressed in at shallow tilts leave the gel's index open, and a fit must
/// then say so rather than return it with a small deviation).
fn determinacy_text(o: &Outcome) -> String {
    let rows = ummr::board_determinacy(o);
    if rows.is_empty() {
        return String::new();
    }
    let tilt = o.residuals.get("boards_max_tilt_deg").copied();
    let mut s = String::from("\nwhat the boards alone determine");
    if let Some(t) = tilt {
        s += &format!(" (boards tilted up to {t:.1} degrees against their mean plane)");
    }
    s += ":\n";
    for (name, sd, ok) in &rows {
        let sd = if sd.is_finite() && *sd < 1e8 {
            format!("{sd:.5}")
        } else {
            "inf".into()
        };
        s += &format!(
            "  {name:<6} standard deviation {sd:>9}  {}\n",
            if *ok {
                "determined"
            } else {
                "NOT determined by the boards"
            }
        );
    }
    if rows.iter().any(|r| !r.2) {
        s += &format!(
            "  an index the boards leave open is known only as well as the rest markers (and the \
             prior) fix it, above; to determine it press the boards in at larger tilts, in \
             different directions, or add poses, until its deviation here is below {}\n",
            ummr::INDEX_DETERMINED
        );
    }
    s
}

/// Prints an outcome's table and writes its calibration file, with its predicted error for
/// detections of `noise_px` per frame.
fn report_and_write(cfg: &SensorConfig, o: &Outcome, noise_px: f64, path: &Path) -> CliResult {
    let predicted = crate::calibration::predict::of_outcome(cfg, o, noise_px);
    print!("{}", outcome_table(o, predicted.as_ref()));
    write_calibration(cfg, o, predicted, path)?;
    println!("\nwrote {}", path.display());
    Ok(())
}

/// Whether a checkerboard recording's boards lie on the contact, as `simulate` records it in the
/// manifest (`boards_on_contact`); `None` when the manifest does not say (a real sensor's).
pub(crate) fn boards_on_contact(rec: &Recording) -> Option<bool> {
    rec.manifest()
        .simulation
        .as_ref()?
        .get("boards_on_contact")?
        .as_bool()
}

pub fn ummr(a: UmmrArgs) -> CliResult {
    let rec = Recording::open(&a.recording).map_err(Failure::usage)?;
    check_scene(
        &rec,
        &["checkerboard"],
        "UMMR's board recording",
        Some(a.force),
    )?;
    // Checked before the minutes of board detection.
    let rest = match &a.rest {
        Some(dir) => {
            let r = Recording::open(dir).map_err(Failure::usage)?;
            check_scene(&r, &["rest"], "--rest", Some(a.force))?;
            Some(r)
        }
        None => None,
    };
    if a.on_contact && boards_on_contact(&rec) == Some(false) {
        // Holding pressed, tilted boards to the contact plane biases every parameter.
        return Err(Failure::usage(anyhow!(
            "{}: the recording's manifest says its boards are pressed into the gel, not laid on \
             the contact (simulation.boards_on_contact = false), so --on-contact does not apply: \
             leave it out, or record boards laid flat with `simulate --scene checkerboard \
             --board-tilt 0`",
            rec.dir().display()
        )));
    }
    if !a.on_contact && boards_on_contact(&rec) == Some(true) {
        eprintln!(
            "warning: {}: the recording's boards lie flat on the contact \
             (simulation.boards_on_contact = true): such boards cannot see the gel's index behind \
             a flat plate; press them in at a tilt (the checkerboard scene's default), or hold \
             these to the contact plane with --on-contact",
            rec.dir().display()
        );
    }
    let (cfg, _) = config_for(&a.config, &None, &rec)?;
    let weights = parse_terms(&a.terms, &cfg)?;
    let views = checkerboard_views(&rec, &cfg)?;
    let markers = match &rest {
        Some(rest) => {
            warn_if_other_sensor(&cfg, rest);
            rest_observations(rest, &cfg, &cfg.values, a.rest_frames)?
        }
        None => Default::default(),
    };
    let o = run_ummr(
        &cfg,
        &views,
        weights,
        a.on_contact,
        &markers.observations,
        markers.noise_floor_px(),
        a.seed,
    )?;
    report_and_write(&cfg, &o, markers.noise_px, &a.out)?;
    print!("{}", determinacy_text(&o));
    Ok(())
}

pub fn mbsc(a: MbscArgs) -> CliResult {
    let method = parse_method(&a.method)?;
    let rec = Recording::open(&a.recording).map_err(Failure::usage)?;
    // Pressed markers are no rest shape, and bias the calibration.
    check_scene(
        &rec,
        &["rest"],
        "MBSC, which calibrates on the rest shape (the gel untouched),",
        Some(a.force),
    )?;
    let (mut cfg, values) = config_for(&a.config, &a.calibration, &rec)?;
    if a.no_gate && method != Method::Absolute {
        return Err(Failure::usage(anyhow!(
            "--no-gate needs --method ours (the paper's method is not judged by the gate)"
        )));
    }
    if let Some(bound) = a.shell_deviation {
        if method != Method::Absolute {
            return Err(Failure::usage(anyhow!(
                "--shell-deviation needs --method ours (the bundle adjustment estimates them)"
            )));
        }
        cfg.enable_shell_deviation(bound)
            .map_err(|e| Failure::usage(anyhow!(e)))?;
    }
    // Read before the minutes of calibration, so that a wrong path fails at once.
    let near = match &a.near {
        Some(p) => Some(
            CalibrationFile::read_checked(p, &cfg)
                .map_err(|e| Failure::usage(anyhow!("--near: {e}")))?
                .0,
        ),
        None => None,
    };
    let anchor = match &a.anchor {
        Some(p) if method == Method::Absolute => Some(
            mbsc::Anchor::read(&cfg, p)
                .map_err(|e| Failure::usage(anyhow!("--anchor: {e}")))?
                .1,
        ),
        Some(_) => {
            return Err(Failure::usage(anyhow!(
                "--anchor needs --method ours (the paper's method has no prior)"
            )))
        }
        None => None,
    };
    if let (Some(an), Some(p)) = (&anchor, &a.anchor) {
        eprintln!(
            "--anchor {}: refining that calibration ({} of {} parameters with deviations)",
            p.display(),
            an.anchored(),
            an.std.len()
        );
    }
    let rest = rest_observations(&rec, &cfg, &values, a.frames)?;
    let mut o = run_mbsc(&cfg, &rest, method, a.seed, anchor)?;
    if let (Some(f), Some(p)) = (&near, &a.near) {
        let before = o.x.clone();
        let undecided = f.parameters.iter().any(|q| !q.alternatives.is_empty());
        o = crate::pipeline::calibrate::resolve_ambiguity(
            o,
            Some(crate::pipeline::calibrate::Reference {
                values: &f.values,
                name: format!("--near {}", p.display()),
                undecided,
            }),
        );
        if o.alternatives.is_empty() {
            eprintln!(
                "--near {}: the fit is not ambiguous; it decides nothing",
                p.display()
            );
        } else if o.x != before {
            eprintln!(
                "--near {}: took the solution nearest it (the best fit is listed below as \
                 another solution)",
                p.display()
            );
        } else {
            eprintln!(
                "--near {}: the best fit is also the solution nearest it",
                p.display()
            );
        }
    }
    let (o, predicted, verdict) = if method == Method::Paper {
        // The paper's method has no reprojection residual to judge (`--no-gate` is refused).
        let predicted = crate::calibration::predict::of_outcome(&cfg, &o, rest.noise_px);
        (o, predicted, Verdict::Pass)
    } else {
        let gate = crate::pipeline::config::QualityGate::default();
        let j = crate::pipeline::calibrate::judge(&cfg, o, &rest, &gate);
        (j.outcome, j.predicted, j.verdict)
    };
    print!("{}", outcome_table(&o, predicted.as_ref()));
    match &verdict {
        Verdict::Unfit(why) if !a.no_gate => {
            return Err(Failure::from(anyhow!(
                "{}: not written: {why} (the daemon's gate would refuse this calibration too; is \
                 the configuration this sensor's?); --no-gate writes it anyway",
                a.out.display()
            )))
        }
        Verdict::Unfit(why) => eprintln!("warning: {why}; written anyway (--no-gate)"),
        Verdict::Doubtful(why) => eprintln!(
            "warning: {why}: the daemon would use this calibration only where it predicts less \
             error than its fallback"
        ),
        Verdict::Pass => {}
    }
    write_calibration(&cfg, &o, predicted, &a.out)?;
    println!("\nwrote {}", a.out.display());
    Ok(())
}
