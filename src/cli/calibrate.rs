//! `calibrate stereo`: checkerboard corners in every frame of a recording, then Zhang's stereo
//! calibration; writes `left.yaml`, `right.yaml` (ROS camera_info), `stereo.yaml` (OpenCV, the file
//! a sensor configuration imports) and `calibration.json` (quality figures).

use super::{CliResult, Failure};
use crate::calibration::cpam::{calibrate_cpam, cpam_model};
use crate::calibration::report::{summary_table, write_outputs};
use crate::calibration::zhang::{
    calibrate_stereo, StereoCalibration, StereoView, ZhangOptions, REFINE_ROUNDS,
};
use crate::detect::checkerboard::{detect_stereo, Board, Corners, DetectError, DetectOptions};
use crate::geometry::{Real, StereoRig};
use crate::recording::{CornerTruth, FrameTruth, Recording};
use anyhow::{anyhow, Context};
use rayon::prelude::*;
use std::path::PathBuf;

mod refractive;
pub(crate) use refractive::{
    boards_on_contact, checkerboard_views, rest_observations, run_mbsc, run_ummr,
};
pub use refractive::{MbscArgs, UmmrArgs};

#[derive(clap::Subcommand, Debug)]
pub enum CalibrateCommand {
    /// In-air stereo calibration (Zhang's method) from checkerboard views; with --cpam, the CPAM
    /// baseline from views through the gel.
    Stereo(StereoArgs),
    /// UMMR refractive calibration from a checkerboard recording (boards pressed onto the gel);
    /// writes a calibration file.
    Ummr(UmmrArgs),
    /// Marker-based self-calibration from a rest recording; writes a calibration file.
    Mbsc(MbscArgs),
}

#[derive(clap::Args, Debug)]
// clap's usage line in an error lists the options given, so `--board` would look required.
#[command(override_usage = "gelstereo calibrate stereo [OPTIONS] --out <DIR> <RECORDING>")]
pub struct StereoArgs {
    /// The recording directory.
    pub recording: PathBuf,
    /// Inner corners and square size, COLSxROWSxSQUARE (mm), e.g. 9x6x20 (default: the board of
    /// the recording's configuration, whose `cols x rows` count squares).
    #[arg(long, value_name = "COLSxROWSxSQUARE")]
    pub board: Option<Board>,
    /// Output directory (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// The views are through the gel (board pressed on the sensor): the result is the CPAM
    /// baseline, refraction absorbed into the cameras, for plain triangulation.
    #[arg(long)]
    pub cpam: bool,
    /// Keep k3 at zero.
    #[arg(long)]
    pub fix_k3: bool,
    /// Keep p1 and p2 at zero.
    #[arg(long)]
    pub fix_tangential: bool,
    /// Keep the principal points at the image centres.
    #[arg(long)]
    pub fix_principal_point: bool,
    /// Reject views whose edges are blurred more than this (px, Gaussian sigma).
    #[arg(long, default_value_t = 3.0)]
    pub max_blur: Real,
    /// Use only every n-th frame.
    #[arg(long, default_value_t = 1)]
    pub every: usize,
}

pub fn calibrate(cmd: CalibrateCommand) -> CliResult {
    match cmd {
        CalibrateCommand::Stereo(a) => stereo(a),
        CalibrateCommand::Ummr(a) => refractive::ummr(a),
        CalibrateCommand::Mbsc(a) => refractive::mbsc(a),
    }
}

/// One frame's detections, and its truth if the recording has any.
struct FrameResult {
    index: usize,
    left: Result<Corners, DetectError>,
    right: Result<Corners, DetectError>,
    truth: Option<FrameTruth>,
}

/// The board: `--board`, checked against the recording's configuration, or the configuration's:
/// the board pressed into the gel for a `checkerboard` recording (or `--cpam` on one without a
/// scene, a real sensor's), else the in-air board (`air_board`, which defaults to `board`).
fn board_of(a: &StereoArgs, rec: &Recording) -> CliResult<Board> {
    let cfg = rec.config_ref();
    let through_gel = match rec.scene() {
        Some(scene) => scene == "checkerboard",
        None => a.cpam,
    };
    let spec = if through_gel {
        cfg.board
    } else {
        cfg.air_board
    };
    let configured = match spec {
        Some(spec) => Some(Board::of_spec(&spec).map_err(Failure::usage)?),
        None => None,
    };
    match (a.board, configured) {
        (Some(b), Some(c)) if !same_board(&b, &c) => {
            // A transposed board is the same physical board (its corners are found turned a
            // quarter), so the calibration is still right; any other difference may be a board
            // the configuration does not know about. Either way the user should hear of it.
            if (b.corners_x, b.corners_y) == (c.corners_y, c.corners_x)
                && (b.square - c.square).abs() < 1e-9
            {
                tracing::warn!(
                    "--board {b} is the board of the recording's configuration ({c}) with columns \
                     and rows swapped (COLS counts the inner corners along a row); the corners \
                     are found turned a quarter, which the calibration does not mind"
                );
            } else {
                tracing::warn!(
                    "--board {b} differs from the board of the recording's configuration ({c}, \
                     its [calibration] board counts squares); using --board {b}"
                );
            }
            Ok(b)
        }
        (Some(b), _) => Ok(b),
        (None, Some(c)) => Ok(c),
        (None, None) => Err(Failure::usage(anyhow!(
            "{}: the recording's configuration names no board; give --board COLSxROWSxSQUARE",
            a.recording.display()
        ))),
    }
}

fn same_board(a: &Board, b: &Board) -> bool {
    (a.corners_x, a.corners_y) == (b.corners_x, b.corners_y) && (a.square - b.square).abs() < 1e-9
}

fn stereo(a: StereoArgs) -> CliResult {
    if a.every == 0 {
        return Err(Failure::usage(anyhow!("--every must be at least 1")));
    }
    if !(a.max_blur > 0.0 && a.max_blur.is_finite()) {
        return Err(Failure::usage(anyhow!("--max-blur must be positive")));
    }
    let rec = Recording::open(&a.recording).map_err(Failure::usage)?;
    // A recording of markers has no board in it: said now, not as every frame's failed detection.
    super::common::check_scene(
        &rec,
        &["air", "checkerboard"],
        "stereo calibration, which needs checkerboard views in air or through the gel,",
        None,
    )?;
    let board = board_of(&a, &rec)?;
    let size = rec.image_size();
    let size = (size.width, size.height);
    let indices: Vec<usize> = (0..rec.len()).step_by(a.every).collect();
    if indices.is_empty() {
        return Err(Failure::usage(anyhow!(
            "{}: the recording has no frames",
            a.recording.display()
        )));
    }
    let opts = DetectOptions {
        max_blur_px: a.max_blur,
        ..DetectOptions::default()
    };

    let bar =
        super::common::bar_with_eta(indices.len() as u64, &format!("corners {board}"), "frames");
    let results: Vec<Result<FrameResult, crate::recording::RecordingError>> = indices
        .par_iter()
        .map(|&i| {
            let f = rec.frame(i)?;
            // Read now, so that a broken truth file is reported before the calibration runs.
            let truth = rec.truth(i)?;
            let (left, right) = detect_stereo(&f.left, &f.right, &board, &opts);
            bar.inc(1);
            Ok(FrameResult {
                index: i,
                left,
                right,
                truth,
            })
        })
        .collect();
    bar.finish_and_clear();
    let mut frames = results
        .into_iter()
        .collect::<Result<Vec<_>, _>>()
        .map_err(Failure::usage)?;

    let views: Vec<StereoView> = frames
        .iter()
        .map(|f| StereoView::from_detections(f.left.as_ref().ok(), f.right.as_ref().ok()))
        .collect();
    let count = |l: bool, r: bool| {
        views
            .iter()
            .filter(|v| v.left.is_some() == l && v.right.is_some() == r)
            .count()
    };
    println!(
        "{}: {} frames, board {board} ({} inner corners): corners in both images of {}, left only \
         {}, right only {}, neither {}",
        a.recording.display(),
        frames.len(),
        board.len(),
        count(true, true),
        count(true, false),
        count(false, true),
        count(false, false),
    );
    for f in &frames {
        for (side, r) in [("left", &f.left), ("right", &f.right)] {
            if let Err(e) = r {
                println!("  rejected frame {} {side}: {e}", f.index);
            }
        }
    }
    let zopts = ZhangOptions {
        fix_k3: a.fix_k3,
        fix_tangential: a.fix_tangential,
        fix_principal_point: a.fix_principal_point,
        fix_focal: false,
    };
    let calib = if a.cpam {
        // Views on a fronto-parallel plate cannot determine the focal lengths: those then stay at
        // the configuration's in-air cameras.
        let initial = rec.config_ref().rig;
        calibrate_cpam(&board, &views, size, size, &zopts, Some(&initial)).map(|(c, _)| c)
    } else {
        calibrate_stereo(&board, &views, size, size, &zopts)
    }
    // The views do not make a calibration: the recording's or the board's fault (exit 2).
    .map_err(|e| Failure::usage(anyhow!("calibration failed: {e}")))?;
    // In air, the lenses just calibrated straighten the board's edges for a second look at the
    // corners (through the gel the edges are not straight lines, so CPAM keeps the detections).
    let calib = if a.cpam {
        calib
    } else {
        refine_rounds(&rec, &board, &mut frames, views, calib, size, &zopts, &opts)?
    };
    let files = write_outputs(&calib, &a.out)
        .with_context(|| format!("{}: cannot write the calibration files", a.out.display()))?;
    println!();
    print!("{}", summary_table(&calib));
    truth_report(&rec, &frames, &calib, &board, a.cpam);
    println!(
        "\nwrote {}, {}, {}, {}",
        files.left.display(),
        files.right.display(),
        files.stereo.display(),
        files.report.display()
    );
    if a.cpam {
        println!(
            "CPAM baseline: triangulate with {} and no refracting layers",
            files.stereo.display()
        );
    }
    Ok(())
}

/// [`REFINE_ROUNDS`] times: every frame's corners refined with the calibrated lenses (the frames
/// read again), then the calibration repeated; `frames` get the refined corners.
#[allow(clippy::too_many_arguments)]
fn refine_rounds(
    rec: &Recording,
    board: &Board,
    frames: &mut [FrameResult],
    mut views: Vec<StereoView>,
    mut calib: StereoCalibration,
    size: (u32, u32),
    zopts: &ZhangOptions,
    opts: &DetectOptions,
) -> CliResult<StereoCalibration> {
    for _ in 0..REFINE_ROUNDS {
        let rig = calib.rig;
        views = frames
            .par_iter()
            .zip(&views)
            .map(|(f, v)| {
                let img = rec.frame(f.index)?;
                Ok(v.refined(board, &img.left, &img.right, &rig, opts))
            })
            .collect::<Result<Vec<_>, crate::recording::RecordingError>>()
            .map_err(Failure::usage)?;
        calib = calibrate_stereo(board, &views, size, size, zopts)
            .map_err(|e| anyhow!("calibration with refined corners failed: {e}"))?;
    }
    for (f, v) in frames.iter_mut().zip(&views) {
        for (res, pts) in [(&mut f.left, &v.left), (&mut f.right, &v.right)] {
            if let (Ok(c), Some(p)) = (res, pts) {
                c.points.clone_from(p);
            }
        }
    }
    Ok(calib)
}

/// The simulator's corner of row `row`, column `col`.
fn truth_corner(t: &FrameTruth, row: usize, col: usize) -> Option<&CornerTruth> {
    t.corners
        .iter()
        .find(|q| q.row as usize == row && q.col as usize == col)
}

/// The truth's (row, col) of detected corner `k` of a `cols x rows` grid, with the detected grid
/// turned by `quarter` quarter turns onto the truth's `truth_cols`-wide one; `None` if that turn
/// does not fit the truth's grid. The detector orders a symmetric board either way round, and a
/// transposed `--board` finds the board turned a quarter.
fn truth_cell(
    k: usize,
    (cols, rows): (usize, usize),
    (truth_cols, truth_rows): (usize, usize),
    quarter: usize,
) -> Option<(usize, usize)> {
    let (r, c) = (k / cols, k % cols);
    let fits = if quarter % 2 == 0 {
        (cols, rows) == (truth_cols, truth_rows)
    } else {
        (cols, rows) == (truth_rows, truth_cols)
    };
    if !fits {
        return None;
    }
    Some(match quarter % 4 {
        0 => (r, c),
        1 => (c, rows - 1 - r),
        2 => (rows - 1 - r, cols - 1 - c),
        _ => (cols - 1 - c, r),
    })
}

/// For simulated recordings: corner accuracy against the truth, the calibrated rig against the
/// recording's cameras, and how well plain triangulation with the result reconstructs the corners
/// (the CPAM comparison, for through-gel views).
fn truth_report(
    rec: &Recording,
    frames: &[FrameResult],
    calib: &StereoCalibration,
    board: &Board,
    cpam: bool,
) {
    let mut sq = 0.0;
    let mut n = 0usize;
    let mut rec_err = Vec::new();
    let mut grid_mismatch = None;
    let model = cpam_model(calib);
    for f in frames {
        let Some(t) = &f.truth else { continue };
        if t.corners.is_empty() {
            continue;
        }
        let truth_grid = (
            t.corners
                .iter()
                .map(|q| q.col as usize + 1)
                .max()
                .unwrap_or(0),
            t.corners
                .iter()
                .map(|q| q.row as usize + 1)
                .max()
                .unwrap_or(0),
        );
        // The turn of the detected grid onto the truth's that fits best, per image.
        let mut turn = [None, None];
        for (s, (res, left)) in [(&f.left, true), (&f.right, false)].into_iter().enumerate() {
            let Ok(c) = res else { continue };
            let err = |quarter: usize| {
                let (mut e, mut m) = (0.0, 0);
                for (k, p) in c.points.iter().enumerate() {
                    let (row, col) =
                        truth_cell(k, (c.corners_x, c.corners_y), truth_grid, quarter)?;
                    let q =
                        truth_corner(t, row, col).and_then(|q| if left { q.left } else { q.right });
                    if let Some(q) = q {
                        e += (p - q).norm_squared();
                        m += 1;
                    }
                }
                Some((e, m, quarter))
            };
            let best = (0..4).filter_map(err).min_by(|a, b| a.0.total_cmp(&b.0));
            match best {
                Some((e, m, quarter)) => {
                    turn[s] = Some(quarter);
                    sq += e;
                    n += m;
                }
                None => grid_mismatch = Some(((c.corners_x, c.corners_y), truth_grid)),
            }
        }
        if let (Ok(l), Ok(r), Some(quarter)) = (&f.left, &f.right, turn[0]) {
            for (k, (pl, pr)) in l.points.iter().zip(&r.points).enumerate() {
                let truth_pos = truth_cell(k, (l.corners_x, l.corners_y), truth_grid, quarter)
                    .and_then(|(row, col)| truth_corner(t, row, col))
                    .map(|q| q.position);
                let got = model.reconstruct(&[pl.x, pl.y, pr.x, pr.y]);
                if let (Some(x), Some(p)) = (truth_pos, got) {
                    rec_err.push((p.point - x).norm());
                }
            }
        }
    }
    if let Some(((c, r), (tc, tr))) = grid_mismatch {
        println!(
            "\nagainst the simulator's truth: board {board} ({c}x{r} inner corners) does not \
             match the recorded board's {tc}x{tr} inner corners, so corner errors are not \
             computed for those views"
        );
    }
    if n == 0 {
        return;
    }
    println!("\nagainst the simulator's truth:");
    println!(
        "  corner RMS error {:.4} px over {n} corners",
        (sq / n as Real).sqrt()
    );
    rig_errors(&calib.rig, &rec.config_ref().rig, cpam);
    if !rec_err.is_empty() {
        let mean = rec_err.iter().sum::<Real>() / rec_err.len() as Real;
        println!(
            "  plain triangulation of the corners with this calibration: mean error {mean:.4} mm \
             over {} corners{}",
            rec_err.len(),
            if cpam { " (CPAM)" } else { "" }
        );
    }
}

fn rig_errors(est: &StereoRig, truth: &StereoRig, cpam: bool) {
    let label = if cpam {
        "vs the configuration's in-air cameras (CPAM absorbs refraction, so these differ)"
    } else {
        "vs the true cameras"
    };
    println!("  {label}:");
    for (name, e, t) in [
        ("left", &est.left, &truth.left),
        ("right", &est.right, &truth.right),
    ] {
        println!(
            "    {name:<5} fx {:+.4}%  fy {:+.4}%  cx {:+.3} px  cy {:+.3} px",
            100.0 * (e.fx - t.fx) / t.fx,
            100.0 * (e.fy - t.fy) / t.fy,
            e.cx - t.cx,
            e.cy - t.cy
        );
    }
    let dr = nalgebra::Rotation3::from_matrix_unchecked(est.rotation.transpose() * truth.rotation)
        .angle()
        .to_degrees();
    println!(
        "    stereo translation error {:.4} mm, rotation error {:.5} deg",
        (est.translation - truth.translation).norm(),
        dr
    );
}
