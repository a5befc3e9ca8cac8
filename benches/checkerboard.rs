//! Checkerboard detection and stereo calibration: accuracy against the truth, and time.
//!
//! `cargo bench --bench checkerboard -- [--out DIR] [--views N] [--seed S] [--noise SIGMA]`
//! renders N stereo views of a 9x6 board (20 mm squares) through a distorted 640x480 stereo pair
//! with the independent test renderer (`tests/common/render.rs`), writes them as PNGs into DIR
//! (default `target/checkerboard-bench`) with `truth.json` (rig, board, exact corner projections),
//! runs our detector and calibration on them, prints a table and writes `ours.json`. The
//! calibration is `gelstereo calibrate stereo`'s: with `REFINE_ROUNDS` rounds of corner refinement
//! with the calibrated lenses (timed with it); `ours.json` holds the refined corners, and both the
//! detector's corner RMS and the refined corners'.
//! `benches/opencv_checkerboard.py DIR` runs OpenCV on the same PNGs and compares.
//! Times are medians of several repetitions, since the machine is shared.

#[path = "../tests/common/render.rs"]
mod render;

use gelstereo::calibration::zhang::{calibrate_stereo, StereoView, ZhangOptions, REFINE_ROUNDS};
use gelstereo::detect::checkerboard::{detect, detect_stereo, Board, DetectOptions};
use gelstereo::geometry::{Camera, Rng, StereoRig, Vec2};
use image::GrayImage;
use nalgebra::Rotation3;
use render::*;
use serde_json::json;
use std::path::PathBuf;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn arg<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn cam_json(c: &Camera) -> serde_json::Value {
    json!({
        "width": c.width, "height": c.height,
        "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
        "dist": c.distortion.to_array(),
    })
}

fn rig_json(r: &StereoRig) -> serde_json::Value {
    let m = |i: usize| [r.rotation[(i, 0)], r.rotation[(i, 1)], r.rotation[(i, 2)]];
    json!({
        "left": cam_json(&r.left), "right": cam_json(&r.right),
        "R": [m(0), m(1), m(2)],
        "T": [r.translation.x, r.translation.y, r.translation.z],
        "convention": "X_left = R X_right + T, mm",
    })
}

fn pts_json(p: &[Vec2]) -> serde_json::Value {
    json!(p.iter().map(|q| [q.x, q.y]).collect::<Vec<_>>())
}

/// Calibration errors against the truth, in the units of the comparison table.
pub fn calib_errors(est: &StereoRig, truth: &StereoRig) -> serde_json::Value {
    let cam = |e: &Camera, t: &Camera| {
        json!({
            "f_rel": ((e.fx - t.fx) / t.fx).abs().max(((e.fy - t.fy) / t.fy).abs()),
            "c_px": (e.cx - t.cx).abs().max((e.cy - t.cy).abs()),
        })
    };
    let rot = Rotation3::from_matrix_unchecked(est.rotation.transpose() * truth.rotation)
        .angle()
        .to_degrees();
    json!({
        "left": cam(&est.left, &truth.left),
        "right": cam(&est.right, &truth.right),
        "T_mm": (est.translation - truth.translation).norm(),
        "R_deg": rot,
    })
}

type Views = (
    StereoRig,
    Board,
    Vec<(GrayImage, GrayImage)>,
    Vec<serde_json::Value>,
    Vec<[String; 2]>,
);

/// Views rendered by the test renderer and written as PNGs into `out`.
fn rendered(out: &std::path::Path, n: usize, seed: u64, noise: f64) -> Views {
    let truth = rig();
    let board = board();
    let mut rng = Rng::new(seed);
    let poses: Vec<Pose> = (0..n)
        .map(|_| random_pose(&truth, &board, &mut rng, 15.0))
        .collect();
    let mut images = Vec::new();
    let mut views_truth = Vec::new();
    let mut files = Vec::new();
    for (i, p) in poses.iter().enumerate() {
        let pr = p.in_right(&truth);
        let l = render(&truth.left, &board, p, noise, 0.0, &mut rng);
        let r = render(&truth.right, &board, &pr, noise, 0.0, &mut rng);
        let names = [
            format!("view_{i:02}_left.png"),
            format!("view_{i:02}_right.png"),
        ];
        for (img, name) in [(&l, &names[0]), (&r, &names[1])] {
            img.save(out.join(name)).expect("write PNG");
        }
        files.push(names);
        views_truth.push(json!({
            "left": pts_json(&render::truth(&truth.left, &board, p)),
            "right": pts_json(&render::truth(&truth.right, &board, &pr)),
        }));
        images.push((l, r));
    }
    (truth, board, images, views_truth, files)
}

/// The frames of a simulated recording (layout `pair`), its true cameras and exact corners.
fn from_recording(dir: &std::path::Path) -> Views {
    use gelstereo::recording::Recording;
    let rec = Recording::open(dir).expect("recording");
    let cfg = rec.config();
    // The board the recording was made with, as `gelstereo calibrate stereo` takes it.
    let spec = if rec.scene() == Some("checkerboard") {
        cfg.board
    } else {
        cfg.air_board
    }
    .expect("the recording's configuration has a board");
    let board = Board::new(
        spec.squares_x as usize - 1,
        spec.squares_y as usize - 1,
        spec.square,
    )
    .expect("board");
    let mut images = Vec::new();
    let mut views_truth = Vec::new();
    let mut files = Vec::new();
    for i in 0..rec.len() {
        let f = rec.frame(i).expect("frame");
        let t = rec.truth(i).expect("truth").expect("simulated recording");
        let side = |left: bool| {
            let pts: Vec<[f64; 2]> = (0..board.len())
                .map(|k| {
                    t.corners
                        .iter()
                        .find(|q| {
                            q.row as usize == k / board.corners_x
                                && q.col as usize == k % board.corners_x
                        })
                        .and_then(|q| if left { q.left } else { q.right })
                        .map_or([f64::NAN, f64::NAN], |p| [p.x, p.y])
                })
                .collect();
            json!(pts)
        };
        views_truth.push(json!({ "left": side(true), "right": side(false) }));
        let paths = rec.frame_files(i);
        let name = |k: usize| {
            paths
                .get(k)
                .map(|p| {
                    std::fs::canonicalize(p)
                        .unwrap_or(p.clone())
                        .display()
                        .to_string()
                })
                .expect("pair layout")
        };
        files.push([name(0), name(1)]);
        images.push((f.left, f.right));
    }
    (cfg.rig, board, images, views_truth, files)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out: PathBuf = arg(&args, "--out", PathBuf::from("target/checkerboard-bench"));
    let n: usize = arg(&args, "--views", 20);
    let seed: u64 = arg(&args, "--seed", 21);
    let noise: f64 = arg(&args, "--noise", 2.0);
    let reps: usize = arg(&args, "--reps", 5);
    std::fs::create_dir_all(&out).expect("output directory");

    let recording: Option<PathBuf> = args
        .iter()
        .position(|a| a == "--recording")
        .and_then(|i| args.get(i + 1))
        .map(PathBuf::from);
    let (truth, board, images, views_truth, files) = match &recording {
        Some(dir) => from_recording(dir),
        None => rendered(&out, n, seed, noise),
    };
    let n = images.len();
    let size = (truth.left.width, truth.left.height);
    let truth_doc = json!({
        "board": { "cols": board.corners_x, "rows": board.corners_y, "square_mm": board.square },
        "rig": rig_json(&truth),
        "noise_sigma": noise,
        "source": recording.as_ref().map_or("benches/checkerboard.rs renderer".to_string(), |d| d.display().to_string()),
        "views": views_truth,
        "files": files,
    });
    std::fs::write(
        out.join("truth.json"),
        serde_json::to_string_pretty(&truth_doc).expect("json"),
    )
    .expect("write truth.json");

    // Detection: accuracy and the median time per image (one thread).
    let opts = DetectOptions::default();
    let mut sq = 0.0;
    let mut count = 0usize;
    let mut found = 0usize;
    let mut times = Vec::new();
    let mut views = Vec::new();
    for (i, (l, r)) in images.iter().enumerate() {
        let mut got = [None, None];
        // Time one image at a time on one thread; keep the pair's detections (which agree on
        // the ordering of symmetric boards).
        for img in [l, r] {
            let mut t = Vec::new();
            for _ in 0..reps {
                let t0 = Instant::now();
                let _ = std::hint::black_box(detect(img, &board, &opts));
                t.push(t0.elapsed().as_secs_f64());
            }
            times.push(median(t));
        }
        let (dl, dr) = detect_stereo(l, r, &board, &opts);
        for (s, res) in [dl, dr].into_iter().enumerate() {
            if let Ok(c) = res {
                let key = if s == 0 { "left" } else { "right" };
                let tr = &views_truth[i][key];
                let q = |k: usize| {
                    Vec2::new(
                        tr[k][0].as_f64().unwrap_or(f64::NAN),
                        tr[k][1].as_f64().unwrap_or(f64::NAN),
                    )
                };
                // Symmetric boards: the ordering (as is or half a turn) that fits the truth's.
                let m = c.points.len();
                let err = |rev: bool| -> f64 {
                    (0..m)
                        .map(|k| (c.points[k] - q(if rev { m - 1 - k } else { k })).norm_squared())
                        .sum()
                };
                sq += err(false).min(err(true));
                count += m;
                found += 1;
                got[s] = Some(c.points);
            }
        }
        let [a, b] = got;
        views.push(StereoView { left: a, right: b });
    }
    let corner_rms = (sq / count.max(1) as f64).sqrt();
    let detect_ms = median(times) * 1e3;

    // Calibration as `gelstereo calibrate stereo` does it: calibrated, then `REFINE_ROUNDS` times
    // the corners refined with the calibrated lenses and calibrated again; timed as a whole.
    let zo = ZhangOptions::default();
    let calibrate = |views: &[StereoView]| {
        let mut views = views.to_vec();
        let mut c = calibrate_stereo(&board, &views, size, size, &zo);
        for _ in 0..REFINE_ROUNDS {
            let Ok(rig) = c.as_ref().map(|c| c.rig) else {
                break;
            };
            views = images
                .iter()
                .zip(&views)
                .map(|((l, r), v)| v.refined(&board, l, r, &rig, &opts))
                .collect();
            c = calibrate_stereo(&board, &views, size, size, &zo);
        }
        (c, views)
    };
    let mut t = Vec::new();
    let mut calib = None;
    for _ in 0..reps.min(3) {
        let t0 = Instant::now();
        calib = Some(calibrate(&views));
        t.push(t0.elapsed().as_secs_f64());
    }
    let calib_ms = median(t) * 1e3;
    let (calib, views) = calib.expect("at least one repetition");
    let calib = calib.ok();
    // One calibration alone on the final corners: what compares with OpenCV's stereoCalibrate,
    // which refines no corners.
    let mut t = Vec::new();
    for _ in 0..reps.min(3) {
        let t0 = Instant::now();
        let _ = std::hint::black_box(calibrate_stereo(&board, &views, size, size, &zo));
        t.push(t0.elapsed().as_secs_f64());
    }
    let single_ms = median(t) * 1e3;
    // The refined corners' error, matched to the truth as the detections were.
    let (mut sq, mut count) = (0.0, 0usize);
    for (i, v) in views.iter().enumerate() {
        for (key, pts) in [("left", &v.left), ("right", &v.right)] {
            let Some(p) = pts else { continue };
            let tr = &views_truth[i][key];
            let q = |k: usize| {
                Vec2::new(
                    tr[k][0].as_f64().unwrap_or(f64::NAN),
                    tr[k][1].as_f64().unwrap_or(f64::NAN),
                )
            };
            let m = p.len();
            let err = |rev: bool| -> f64 {
                (0..m)
                    .map(|k| (p[k] - q(if rev { m - 1 - k } else { k })).norm_squared())
                    .sum()
            };
            sq += err(false).min(err(true));
            count += m;
        }
    }
    let refined_rms = (sq / count.max(1) as f64).sqrt();
    let errors = calib.as_ref().map(|c| calib_errors(&c.rig, &truth));
    let corners: Vec<serde_json::Value> = views
        .iter()
        .map(|v| {
            json!({
                "left": v.left.as_deref().map(pts_json),
                "right": v.right.as_deref().map(pts_json),
            })
        })
        .collect();
    let doc = json!({
        "detector": "gelstereo",
        "corners": corners,
        "images": 2 * n,
        "found": found,
        "corner_rms_px": corner_rms,
        "refined_corner_rms_px": refined_rms,
        "refine_rounds": REFINE_ROUNDS,
        "detect_ms_per_image": detect_ms,
        "calibration": calib.as_ref().map(|c| json!({
            "rms_px": c.rms_px,
            "rig": rig_json(&c.rig),
            "errors": errors,
            "rotation_std_deg": c.rotation_std_deg.iter().map(|s| s * s).sum::<f64>().sqrt(),
            "ms": calib_ms,
            "ms_one_calibration": single_ms,
        })),
    });
    std::fs::write(
        out.join("ours.json"),
        serde_json::to_string_pretty(&doc).expect("json"),
    )
    .expect("write ours.json");
    println!("views: {n} stereo pairs in {}", out.display());
    println!(
        "gelstereo detect: {found}/{} found, corner RMS {corner_rms:.4} px, {detect_ms:.2} ms/image",
        2 * n
    );
    println!(
        "gelstereo refine ({REFINE_ROUNDS} rounds with the calibrated lenses): corner RMS {refined_rms:.4} px"
    );
    if let (Some(c), Some(e)) = (&calib, &errors) {
        println!(
            "gelstereo calibrate: rms {:.4} px, f rel err {:.2e}/{:.2e}, c err {:.3}/{:.3} px, T err {:.4} mm, R err {:.5} deg (std {:.5}), {calib_ms:.0} ms with the refinement, {single_ms:.0} ms one calibration",
            c.rms_px,
            e["left"]["f_rel"].as_f64().unwrap_or(f64::NAN),
            e["right"]["f_rel"].as_f64().unwrap_or(f64::NAN),
            e["left"]["c_px"].as_f64().unwrap_or(f64::NAN),
            e["right"]["c_px"].as_f64().unwrap_or(f64::NAN),
            e["T_mm"].as_f64().unwrap_or(f64::NAN),
            e["R_deg"].as_f64().unwrap_or(f64::NAN),
            c.rotation_std_deg.iter().map(|s| s * s).sum::<f64>().sqrt(),
        );
    }
}
