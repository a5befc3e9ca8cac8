//! `detect`: markers of a recording, detected, identified and tracked, as CSV and overlay images.

use super::{CliResult, Failure};
use crate::geometry::{Side, Vec2};
use crate::recording::{FrameTruth, Recording};
use crate::track::frontend::FrontEnd;
use crate::track::overlay::Overlay;
use crate::track::TrackedMarker;
use anyhow::{anyhow, Context};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct DetectArgs {
    /// Sensor configuration: a TOML file or a built-in design name (default: the one the
    /// recording carries).
    #[arg(long, short = 'c')]
    pub config: Option<String>,
    /// Calibration file to apply over the configuration's nominal values.
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// Output CSV `frame,id,ul,vl,ur,vr` (default: standard output). A marker found in one image
    /// only has empty fields for the other.
    #[arg(long, short = 'o')]
    pub output: Option<PathBuf>,
    /// Write an overlay PNG per frame into this directory (both images side by side at twice
    /// their size, under a legend): blobs (red: not identified), ids, lost markers and left/right
    /// matches.
    #[arg(long)]
    pub overlay: Option<PathBuf>,
    /// Report raw blob centroids, without the model's rim-bias correction.
    #[arg(long)]
    pub no_bias_correction: bool,
    /// Recording directory.
    pub recording: PathBuf,
}

/// Ground-truth tallies, when the recording has truth.
#[derive(Default)]
struct TruthTally {
    frames: usize,
    right: usize,
    wrong: usize,
    missing: usize,
    sum_sq: f64,
}

/// A tracked centre this far from its marker's true projection is counted wrong (pixels).
const WRONG_PX: f64 = 1.0;
/// Markers this close to the frame are not expected to be found (pixels).
const BORDER_PX: f64 = 8.0;

pub fn detect(args: DetectArgs) -> CliResult {
    let rec = Recording::open(&args.recording).map_err(Failure::usage)?;
    let (cfg, values) = super::common::config_for(&args.config, &args.calibration, &rec)?;
    let model = cfg.model_at(&values).map_err(|e| {
        Failure::usage(anyhow!(
            "the calibrated values do not give a valid sensor: {e}"
        ))
    })?;
    let size = rec.image_size();
    let cam = model.camera(Side::Left);
    if (cam.width, cam.height) != (size.width, size.height) {
        return Err(Failure::usage(anyhow!(
            "the recording's images are {}x{} but the configuration's cameras are {}x{}",
            size.width,
            size.height,
            cam.width,
            cam.height
        )));
    }
    // The daemon's and the calibrations' front end: the same detections, ids and rim bias.
    let mut fe = FrontEnd::new(
        &cfg,
        &model,
        &values,
        (size.width, size.height),
        args.no_bias_correction,
    )
    .map_err(Failure::usage)?;
    if let Some(dir) = &args.overlay {
        check_overlay_dir(dir)?;
        std::fs::create_dir_all(dir)
            .with_context(|| format!("{}: cannot create", dir.display()))?;
    }
    let mut out: Box<dyn Write> = match &args.output {
        Some(p) => Box::new(BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("{}: cannot create", p.display()))?,
        )),
        None => Box::new(BufWriter::new(std::io::stdout().lock())),
    };
    writeln!(out, "frame,id,ul,vl,ur,vr")?;
    let mut detect_s = 0.0;
    let (mut pairs, mut reidentified, mut failed) = (0usize, 0usize, 0usize);
    let mut tally = TruthTally::default();
    let mut no_truth = Vec::new();
    for i in 0..rec.len() {
        // A frame or truth file that is missing, corrupt or of the wrong size is bad input.
        let frame = rec.frame(i).map_err(Failure::usage)?;
        let truth = rec.truth(i).map_err(Failure::usage)?;
        let t = Instant::now();
        fe.detect(&frame.left, &frame.right)?;
        detect_s += t.elapsed().as_secs_f64();
        let markers = match fe.track() {
            Ok(_) => fe.tracker().markers(),
            Err(e) => {
                tracing::warn!("frame {i}: {e}");
                failed += 1;
                if truth.is_none() {
                    no_truth.push(i);
                }
                continue;
            }
        };
        if fe.report().reidentified {
            reidentified += 1;
        }
        for m in markers {
            if m.left.is_none() && m.right.is_none() {
                continue;
            }
            let f = |p: Option<Vec2>, c: usize| p.map_or(String::new(), |p| format!("{:.4}", p[c]));
            writeln!(
                out,
                "{i},{},{},{},{},{}",
                m.id,
                f(m.left, 0),
                f(m.left, 1),
                f(m.right, 0),
                f(m.right, 1)
            )?;
            pairs += m.pixel_pair().is_some() as usize;
        }
        match &truth {
            Some(t) => tally_truth(&mut tally, t, markers, size.width, size.height),
            None => no_truth.push(i),
        }
        if let Some(dir) = &args.overlay {
            let (bl, br) = (fe.blobs(Side::Left), fe.blobs(Side::Right));
            let snap = Overlay::capture(fe.tracker(), markers, bl, br, &[]);
            let img = snap.draw(&format!("FRAME {i}"), &frame.left, &frame.right);
            let path = dir.join(format!("{i:06}.png"));
            img.save(&path)
                .with_context(|| format!("{}: cannot write", path.display()))?;
        }
    }
    out.flush()?;
    let n = rec.len().max(1) as f64;
    eprintln!(
        "{} frames: {:.1} markers per frame in both images, {} identifications, {} frames \
         failed; detection {:.3} ms per stereo pair (both images at once)",
        rec.len(),
        pairs as f64 / n,
        reidentified,
        failed,
        detect_s * 1e3 / n
    );
    if tally.frames > 0 {
        // Truth for some frames only: a truth file was lost, and the comparison would silently
        // cover fewer frames than the user thinks.
        for &i in &no_truth {
            tracing::warn!(
                "frame {i}: {} is missing: the frame is left out of the truth comparison",
                crate::recording::truth_path(rec.dir(), i).display()
            );
        }
        // No centre near its marker: an RMS over none would read as perfect.
        let rms = if tally.right > 0 {
            format!("RMS {:.4} px", (tally.sum_sq / tally.right as f64).sqrt())
        } else {
            "RMS n/a".to_string()
        };
        eprintln!(
            "against the truth: {} centres within {WRONG_PX} px of their marker ({rms}), \
             {} farther, {} markers in view not found",
            tally.right, tally.wrong, tally.missing
        );
        if tally.right == 0 && tally.wrong > 0 {
            eprintln!(
                "warning: no detected centre is near its marker: is this the recording's sensor \
                 configuration?"
            );
        }
    }
    if failed == rec.len() && failed > 0 {
        // A simulated scene that paints no markers (the probe's dot, a board): the recording is
        // the wrong kind, not the configuration wrong.
        let scene = rec.scene().and_then(crate::sim::Scene::from_name);
        if let Some(scene) = scene.filter(|s| !s.shows_markers()).map(|s| s.name()) {
            return Err(Failure::usage(anyhow!(
                "{}: the markers of no frame could be identified, and this is a `{scene}` \
                 recording, whose frames show no markers (`detect` finds markers in `rest` and \
                 `press` recordings)",
                args.recording.display()
            )));
        }
        // Markers found but never matched to the layout: the configuration does not describe
        // this sensor, which the user must fix.
        return Err(Failure::usage(anyhow!(
            "{}: the markers of no frame could be identified with configuration `{}` ({}): is \
             this the right configuration? Without --config, detect uses the one the recording \
             carries",
            args.recording.display(),
            cfg.name,
            cfg.path.display()
        )));
    }
    Ok(())
}

fn tally_truth(t: &mut TruthTally, truth: &FrameTruth, markers: &[TrackedMarker], w: u32, h: u32) {
    t.frames += 1;
    let inside = |p: &Vec2| {
        p.x >= BORDER_PX
            && p.y >= BORDER_PX
            && p.x <= w as f64 - 1.0 - BORDER_PX
            && p.y <= h as f64 - 1.0 - BORDER_PX
    };
    for m in &truth.markers {
        let Some(tm) = markers.get(m.id as usize) else {
            continue;
        };
        for (want, got) in [(m.left, tm.left), (m.right, tm.right)] {
            match (want, got) {
                (Some(a), Some(b)) => {
                    let e = (a - b).norm();
                    if e <= WRONG_PX {
                        t.right += 1;
                        t.sum_sq += e * e;
                    } else {
                        t.wrong += 1;
                    }
                }
                (Some(a), None) if inside(&a) => t.missing += 1,
                _ => {}
            }
        }
    }
}

/// Checks that an overlay directory argument is usable before a long run (exit code 2 if not).
fn check_overlay_dir(dir: &Path) -> CliResult {
    if dir.exists() && !dir.is_dir() {
        return Err(Failure::usage(anyhow!(
            "{}: exists and is not a directory",
            dir.display()
        )));
    }
    Ok(())
}
