//! `detect`: markers of a recording, detected, identified and tracked, as CSV and overlay images.

use super::{CliResult, Failure, SensorArgs};
use crate::detect::markers::{Blob, Detector, DetectorParams};
use crate::geometry::{Side, Vec2};
use crate::recording::{FrameTruth, Recording};
use crate::track::{
    Identifier, IdentifyParams, RimBias, TrackState, TrackedMarker, Tracker, TrackerParams,
};
use anyhow::{anyhow, Context};
use image::{GrayImage, Rgb, RgbImage};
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
    let (cfg, values) = match &args.config {
        Some(c) => {
            let sa = SensorArgs {
                config: c.clone(),
                calibration: args.calibration.clone(),
            };
            let cfg = sa.load_config()?;
            super::calibrate::warn_if_other_sensor(&cfg, &rec);
            let v = sa.values(&cfg)?;
            (cfg, v)
        }
        None => {
            let cfg = rec.config();
            let sa = SensorArgs {
                config: String::new(),
                calibration: args.calibration.clone(),
            };
            let v = sa.values(&cfg)?;
            (cfg, v)
        }
    };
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
    let identifier = Identifier::new(&cfg, &model, &values, IdentifyParams::default())
        .map_err(Failure::usage)?;
    let bias = if args.no_bias_correction {
        RimBias::none()
    } else {
        RimBias::new(&cfg, &model, &values).map_err(Failure::usage)?
    };
    let mut tracker = Tracker::new(identifier, bias, TrackerParams::default());
    let mut detector = Detector::new(size.width, size.height, DetectorParams::default())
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
    let (mut bl, mut br): (Vec<Blob>, Vec<Blob>) = (Vec::new(), Vec::new());
    let mut detect_s = 0.0;
    let (mut pairs, mut reidentified, mut failed) = (0usize, 0usize, 0usize);
    let mut tally = TruthTally::default();
    let mut no_truth = Vec::new();
    for i in 0..rec.len() {
        // A frame or truth file that is missing, corrupt or of the wrong size is bad input.
        let frame = rec.frame(i).map_err(Failure::usage)?;
        let truth = rec.truth(i).map_err(Failure::usage)?;
        let t = Instant::now();
        detector.detect(&frame.left, &mut bl)?;
        detector.detect(&frame.right, &mut br)?;
        detect_s += t.elapsed().as_secs_f64();
        let markers = match tracker.update(&bl, &br) {
            Ok(_) => tracker.markers(),
            Err(e) => {
                tracing::warn!("frame {i}: {e}");
                failed += 1;
                if truth.is_none() {
                    no_truth.push(i);
                }
                continue;
            }
        };
        if tracker.report().reidentified {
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
            let img = overlay(i, &frame.left, &frame.right, &bl, &br, &tracker, markers);
            let path = dir.join(format!("{i:06}.png"));
            img.save(&path)
                .with_context(|| format!("{}: cannot write", path.display()))?;
        }
    }
    out.flush()?;
    let n = rec.len().max(1) as f64;
    eprintln!(
        "{} frames: {:.1} markers per frame in both images, {} identifications, {} frames \
         failed; detection {:.3} ms per image",
        rec.len(),
        pairs as f64 / n,
        reidentified,
        failed,
        detect_s * 1e3 / (2.0 * n)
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

/// A colour per id (hashed hues, avoiding red), the same in both images.
fn id_colour(id: u32) -> Rgb<u8> {
    let hash = (id as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
    let h = 0.7 + (hash as f64 / (1u64 << 24) as f64) * 4.6;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    let s = |v: f64| (60.0 + 195.0 * v) as u8;
    Rgb([s(r), s(g), s(b)])
}

const RED: Rgb<u8> = Rgb([255, 40, 40]);
const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
const SHADOW: Rgb<u8> = Rgb([0, 0, 0]);

/// Overlays are drawn at twice the image size, so that ids (3 x 5 glyphs, doubled) fit between
/// neighbouring markers and centres show their sub-pixel position.
const SCALE: f64 = 2.0;
/// Height of the legend strip above the images (overlay pixels).
const LEGEND_PX: u32 = 28;
/// A left/right match line is drawn for the markers whose id is a multiple of this: all of them
/// would hide the images.
const MATCH_EVERY: u32 = 16;

/// 3 x 5 glyphs, one row of three bits per entry, top row first; unknown characters are blank.
fn glyph(ch: char) -> [u8; 5] {
    match ch.to_ascii_uppercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        ':' => [0, 2, 0, 2, 0],
        '.' => [0, 0, 0, 0, 2],
        ',' => [0, 0, 0, 2, 4],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        '/' => [1, 1, 2, 4, 4],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        _ => [0; 5],
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// Text with its top-left at (x, y), glyph pixels `px` wide, on a one-pixel dark outline so it
/// reads on bright gel and dark markers alike. Returns the x after the text.
fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, px: i64, c: Rgb<u8>) -> i64 {
    for pass in 0..2 {
        for (k, ch) in s.chars().enumerate() {
            let x0 = x + 4 * px * k as i64;
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..3 {
                    if bits >> (2 - col) & 1 == 0 {
                        continue;
                    }
                    let (gx, gy) = (x0 + col * px, y + row as i64 * px);
                    for dy in 0..px {
                        for dx in 0..px {
                            if pass == 0 {
                                for (ox, oy) in [(-1, 0), (1, 0), (0, -1), (0, 1)] {
                                    put(img, gx + dx + ox, gy + dy + oy, SHADOW);
                                }
                            } else {
                                put(img, gx + dx, gy + dy, c);
                            }
                        }
                    }
                }
            }
        }
    }
    x + 4 * px * s.chars().count() as i64
}

fn line(img: &mut RgbImage, a: Vec2, b: Vec2, c: Rgb<u8>) {
    let n = (b - a).abs().max().ceil().max(1.0) as usize;
    for k in 0..=n {
        let p = a + (b - a) * (k as f64 / n as f64);
        put(img, p.x.round() as i64, p.y.round() as i64, c);
    }
}

/// An image point (pixel centres at integers) in the overlay of the image at column offset `dx`.
fn to_overlay(p: Vec2, dx: f64) -> Vec2 {
    Vec2::new(
        (p.x + 0.5) * SCALE - 0.5 + dx,
        (p.y + 0.5) * SCALE - 0.5 + LEGEND_PX as f64,
    )
}

fn ellipse(img: &mut RgbImage, b: &Blob, dx: f64, c: Rgb<u8>) {
    let (a, bb, angle) = b.ellipse();
    let (s, co) = angle.sin_cos();
    let centre = to_overlay(b.center(), dx);
    let steps = ((a + bb) * 4.0 * SCALE).max(24.0) as usize;
    for k in 0..steps {
        let t = std::f64::consts::TAU * k as f64 / steps as f64;
        let (u, v) = ((a + 1.0) * t.cos(), (bb + 1.0) * t.sin());
        let p = centre + Vec2::new(u * co - v * s, u * s + v * co) * SCALE;
        put(img, p.x.round() as i64, p.y.round() as i64, c);
    }
}

/// Left and right images side by side at twice their size, dimmed, under a legend: every blob's
/// outline (red where no marker was identified), each marker's centre (a cross) and id in its
/// colour, a red x with the id where a marker was lost, and a line between the two images'
/// centres of every 16th marker.
fn overlay(
    frame: usize,
    left: &GrayImage,
    right: &GrayImage,
    bl: &[Blob],
    br: &[Blob],
    tracker: &Tracker,
    markers: &[TrackedMarker],
) -> RgbImage {
    let (w, h) = (left.width(), left.height());
    let s = SCALE as u32;
    let (ow, top) = (w * s, LEGEND_PX);
    let mut img = RgbImage::from_pixel(2 * ow, h * s + top, Rgb([24, 24, 24]));
    for (k, src) in [left, right].into_iter().enumerate() {
        for (x, y, p) in src.enumerate_pixels() {
            let v = (p[0] as u32 * 3 / 4) as u8;
            for j in 0..s {
                for i in 0..s {
                    img.put_pixel(x * s + i + k as u32 * ow, y * s + j + top, Rgb([v, v, v]));
                }
            }
        }
    }
    // Which id each blob was given, per image.
    let ids = |blobs: &[Blob], side: Side| {
        let mut identified = vec![None; blobs.len()];
        for m in markers {
            if let Some(slot) = tracker
                .blob_of(m.id, side)
                .and_then(|i| identified.get_mut(i))
            {
                *slot = Some(m.id);
            }
        }
        identified
    };
    let (mut found, mut lost) = ([0usize; 2], [0usize; 2]);
    for (k, (blobs, side)) in [(bl, Side::Left), (br, Side::Right)]
        .into_iter()
        .enumerate()
    {
        let dx = (k as u32 * ow) as f64;
        for (b, id) in blobs.iter().zip(&ids(blobs, side)) {
            ellipse(&mut img, b, dx, id.map_or(RED, id_colour));
        }
        // Crosses and ids after all outlines, so that no outline covers a label.
        for m in markers {
            let (p, state) = match side {
                Side::Left => (m.left, m.left_state),
                Side::Right => (m.right, m.right_state),
            };
            let (Some(p), TrackState::Tracked) = (p, state) else {
                // A marker lost in this image: a red x where its neighbours put it.
                if let Some((q, TrackState::Missing(_))) = tracker.estimate(m.id, side) {
                    if q.x >= 0.0 && q.y >= 0.0 && q.x < w as f64 && q.y < h as f64 {
                        lost[k] += 1;
                        let o = to_overlay(q, dx);
                        let (x, y) = (o.x.round() as i64, o.y.round() as i64);
                        for d in -4..=4 {
                            put(&mut img, x + d, y + d, RED);
                            put(&mut img, x + d, y - d, RED);
                        }
                        text(&mut img, x + 6, y - 14, &m.id.to_string(), 2, RED);
                    }
                }
                continue;
            };
            found[k] += 1;
            let c = id_colour(m.id);
            let o = to_overlay(p, dx);
            let (x, y) = (o.x.round() as i64, o.y.round() as i64);
            for d in -2..=2 {
                put(&mut img, x + d, y, c);
                put(&mut img, x, y + d, c);
            }
            text(&mut img, x + 6, y - 14, &m.id.to_string(), 2, c);
        }
    }
    for m in markers.iter().filter(|m| m.id % MATCH_EVERY == 0) {
        if let (Some(l), Some(r)) = (m.left, m.right) {
            line(
                &mut img,
                to_overlay(l, 0.0),
                to_overlay(r, ow as f64),
                id_colour(m.id),
            );
        }
    }
    // The legend: what is shown, and the counts per image.
    let y = 4;
    let mut x = text(&mut img, 6, y, &format!("FRAME {frame}"), 2, WHITE) + 24;
    x = text(
        &mut img,
        x,
        y,
        "ID + CENTRE, OUTLINE: BLOB",
        2,
        id_colour(1),
    ) + 24;
    x = text(&mut img, x, y, "RED OUTLINE: NO ID, RED X: LOST", 2, RED) + 24;
    text(
        &mut img,
        x,
        y,
        &format!("LINES: LEFT-RIGHT MATCHES (EVERY {MATCH_EVERY}TH ID)"),
        2,
        WHITE,
    );
    for (k, name) in ["LEFT", "RIGHT"].into_iter().enumerate() {
        let x0 = (k as u32 * ow) as i64 + 6;
        text(
            &mut img,
            x0,
            y + 13,
            &format!("{name}: {} MARKERS, {} LOST", found[k], lost[k]),
            2,
            WHITE,
        );
    }
    img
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
