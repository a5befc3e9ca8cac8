//! Marker detection speed on one thread, and accuracy, on simulated frames of the four designs;
//! identification and tracking times.
//!
//! `cargo bench --bench detect` prints, per design: the thread's CPU time and the median time per
//! 640 x 480 image of `Detector::detect` (the median over images of the mean, respectively the
//! median, of repeated runs), the markers found,
//! false detections, the RMS centre error against the exact projections raw and with the
//! rim-bias correction; the time of one identification of a stereo frame; and the median and
//! slowest `Tracker::update` over a simulated press sequence. Last, the memory floor: the time one
//! read of an image from main memory takes at the machine's measured read bandwidth, and how many
//! times that detection takes.
//!
//! `-- --out DIR` also writes the rest images (`DIR/<design>_<frame>_<side>.png`), their exact
//! marker projections (`DIR/truth.json`) and our figures (`DIR/ours.json`) for
//! `benches/opencv_blobs.py` to run OpenCV's `SimpleBlobDetector` on the same pixels.

use gelstereo::detect::markers::{Blob, Detector, DetectorParams};
use gelstereo::geometry::{Side, Vec2};
use gelstereo::sensor::PaperDesign;
use gelstereo::sim::{RenderOptions, Scene, SimConfig, Simulation};
use gelstereo::track::identify::project_any;
use gelstereo::track::{Identifier, IdentifyParams, RimBias, Tracker, TrackerParams};
use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

const REST_FRAMES: usize = 3;
const PRESS_FRAMES: usize = 30;
const REPS: usize = 60;
/// A blob within this of a marker's exact projection is that marker's (px).
const MATCH_PX: f64 = 2.0;
/// Markers whose centre is this far inside the frame are wholly in view (px).
const IN_VIEW_PX: f64 = 8.0;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn sim(
    cfg: &gelstereo::config::SensorConfig,
    scene: Scene,
    frames: usize,
    fast: bool,
) -> Simulation {
    let sc = SimConfig {
        scene,
        frames: Some(frames),
        seed: 1,
        render: RenderOptions {
            fast,
            ..RenderOptions::default()
        },
        ..SimConfig::default()
    };
    Simulation::new(cfg, sc).expect("simulation")
}

#[derive(Default)]
struct Score {
    in_view: usize,
    found: usize,
    false_blobs: usize,
    sq_raw: f64,
    sq_cor: f64,
    matched: usize,
}

/// Matches blobs to markers one to one (closest first) and scores them.
fn score(s: &mut Score, truth: &[(u32, Vec2)], blobs: &[Blob], bias: &RimBias, side: Side) {
    let mut pairs = Vec::new();
    for (t, (_, p)) in truth.iter().enumerate() {
        for (b, q) in blobs.iter().enumerate() {
            let d = (q.center() - p).norm();
            if d < MATCH_PX {
                pairs.push((d, t, b));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut tu, mut bu) = (vec![false; truth.len()], vec![false; blobs.len()]);
    for (d, t, b) in pairs {
        if tu[t] || bu[b] {
            continue;
        }
        tu[t] = true;
        bu[b] = true;
        s.matched += 1;
        s.sq_raw += d * d;
        let c = bias.correct(truth[t].0, side, blobs[b].center()) - truth[t].1;
        s.sq_cor += c.norm_squared();
    }
    for (t, (_, p)) in truth.iter().enumerate() {
        let inside = p.x >= IN_VIEW_PX
            && p.y >= IN_VIEW_PX
            && p.x <= 639.0 - IN_VIEW_PX
            && p.y <= 479.0 - IN_VIEW_PX;
        if inside {
            s.in_view += 1;
            s.found += tu[t] as usize;
        }
    }
    s.false_blobs += bu.iter().filter(|u| !**u).count();
}

/// This thread's CPU time in seconds (Linux; the wall clock elsewhere is no substitute, so NaN).
fn thread_cpu() -> f64 {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .map_or(f64::NAN, |ns| ns as f64 * 1e-9)
}

/// Milliseconds to read `bytes` from main memory: the best of several passes summing a 256 MB
/// buffer (far larger than any cache) in 64-bit words, eight independent sums at a time.
fn memory_floor_ms(bytes: usize) -> f64 {
    let words = vec![1u64; 32 << 20];
    let best = (0..5)
        .map(|_| {
            let t = Instant::now();
            let mut acc = [0u64; 8];
            for c in black_box(&words).chunks_exact(8) {
                for k in 0..8 {
                    acc[k] = acc[k].wrapping_add(c[k]);
                }
            }
            black_box(acc);
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min);
    let bandwidth = (words.len() * 8) as f64 / best;
    println!("read bandwidth: {:.1} GB/s", bandwidth * 1e-9);
    bytes as f64 / bandwidth * 1e3
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let out: Option<PathBuf> = args
        .iter()
        .position(|a| a == "--out")
        .and_then(|i| args.get(i + 1))
        .map(PathBuf::from);
    if let Some(d) = &out {
        std::fs::create_dir_all(d).expect("output directory");
    }
    let floor_ms = memory_floor_ms(640 * 480);
    let mut cpu_all = Vec::new();
    println!(
        "{:<7} {:>8} {:>8} {:>8} {:>9} {:>8} {:>6} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "design",
        "markers",
        "CPU ms",
        "ms/img",
        "min ms",
        "recall",
        "false",
        "rms raw",
        "rms corr",
        "ident ms",
        "track ms",
        "max ms"
    );
    let mut truth_json = serde_json::Map::new();
    let mut ours_json = serde_json::Map::new();
    for design in PaperDesign::ALL {
        let cfg = gelstereo::config::SensorConfig::builtin(design.name()).unwrap();
        let rest = sim(&cfg, Scene::Rest, REST_FRAMES, false);
        let frames: Vec<_> = (0..rest.len()).map(|i| rest.render(i).unwrap()).collect();
        let bias = RimBias::new(&cfg, &rest.sensor.model, &rest.sensor.values).unwrap();
        let mut det = Detector::new(640, 480, DetectorParams::default()).unwrap();
        let mut blobs: Vec<Blob> = Vec::with_capacity(2048);
        let (mut medians, mut mins, mut cpus) = (Vec::new(), Vec::new(), Vec::new());
        let mut sc = Score::default();
        let mut images = Vec::new();
        for f in &frames {
            for (side, img) in [(Side::Left, &f.left), (Side::Right, &f.right)] {
                det.detect(img, &mut blobs).unwrap();
                let c0 = thread_cpu();
                let ts: Vec<f64> = (0..REPS)
                    .map(|_| {
                        let t = Instant::now();
                        det.detect(black_box(img), &mut blobs).unwrap();
                        t.elapsed().as_secs_f64()
                    })
                    .collect();
                cpus.push((thread_cpu() - c0) / REPS as f64);
                mins.push(ts.iter().copied().fold(f64::INFINITY, f64::min));
                medians.push(median(ts));
                let with_ids: Vec<(u32, Vec2)> = f
                    .truth
                    .markers
                    .iter()
                    .filter_map(|m| {
                        let t = match side {
                            Side::Left => m.left,
                            Side::Right => m.right,
                        };
                        t.or_else(|| project_any(&rest.sensor.model, side, &m.position))
                            .map(|p| (m.id, p))
                    })
                    .collect();
                // Every marker's exact pixel: the truth's, or a search where the truth has none.
                score(&mut sc, &with_ids, &blobs, &bias, side);
                if let Some(d) = &out {
                    let name = format!(
                        "{}_{}_{}.png",
                        design.name(),
                        f.index,
                        match side {
                            Side::Left => "left",
                            Side::Right => "right",
                        }
                    );
                    img.save(d.join(&name)).expect("write png");
                    images.push(serde_json::json!({
                        "file": name,
                        "markers": with_ids.iter().map(|(_, p)| [p.x, p.y]).collect::<Vec<_>>(),
                    }));
                }
            }
        }
        // Identification of the first rest frame, and tracking through a press sequence.
        let model = cfg.model();
        let ident = Identifier::new(&cfg, &model, &cfg.values, IdentifyParams::default()).unwrap();
        let f0 = &frames[0];
        let (mut bl, mut br) = (Vec::new(), Vec::new());
        det.detect(&f0.left, &mut bl).unwrap();
        det.detect(&f0.right, &mut br).unwrap();
        let ident_ms = 1e3
            * median(
                (0..5)
                    .map(|_| {
                        let t = Instant::now();
                        black_box(ident.identify(&bl, &br).unwrap());
                        t.elapsed().as_secs_f64()
                    })
                    .collect(),
            );
        let press = sim(&cfg, Scene::Press, PRESS_FRAMES, true);
        let mut detections = Vec::new();
        for i in 0..press.len() {
            let f = press.render(i).unwrap();
            let (mut l, mut r) = (Vec::new(), Vec::new());
            det.detect(&f.left, &mut l).unwrap();
            det.detect(&f.right, &mut r).unwrap();
            detections.push((l, r));
        }
        let mut tracker = Tracker::new(ident, bias.clone(), TrackerParams::default());
        tracker.update(&detections[0].0, &detections[0].1).unwrap();
        let mut track_ts = Vec::new();
        for (l, r) in &detections[1..] {
            let t = Instant::now();
            tracker.update(l, r).unwrap();
            track_ts.push(t.elapsed().as_secs_f64());
        }
        let track_max = track_ts.iter().copied().fold(0.0, f64::max);
        let (ms, min_ms, cpu_ms) = (
            1e3 * median(medians),
            1e3 * median(mins),
            1e3 * median(cpus),
        );
        cpu_all.push(cpu_ms);
        let recall = sc.found as f64 / sc.in_view as f64;
        let rms_raw = (sc.sq_raw / sc.matched as f64).sqrt();
        let rms_cor = (sc.sq_cor / sc.matched as f64).sqrt();
        let per_image = sc.matched as f64 / (2 * frames.len()) as f64;
        println!(
            "{:<7} {:>8.0} {:>8.3} {:>8.3} {:>9.3} {:>8.4} {:>6} {:>9.4} {:>9.4} {:>9.1} {:>9.3} {:>9.3}",
            design.name(),
            per_image,
            cpu_ms,
            ms,
            min_ms,
            recall,
            sc.false_blobs,
            rms_raw,
            rms_cor,
            ident_ms,
            1e3 * median(track_ts),
            1e3 * track_max
        );
        truth_json.insert(design.name().into(), serde_json::Value::Array(images));
        ours_json.insert(
            design.name().into(),
            serde_json::json!({
                "ms_per_image": ms,
                "cpu_ms_per_image": cpu_ms,
                "min_ms_per_image": min_ms,
                "markers_per_image": per_image,
                "recall": recall,
                "false": sc.false_blobs,
                "rms_raw": rms_raw,
                "rms_corrected": rms_cor,
            }),
        );
    }
    println!(
        "memory floor: one read of a 640 x 480 image from memory takes {floor_ms:.4} ms at this \
         machine's read bandwidth; detection (CPU) takes {:.1}-{:.1} times that",
        cpu_all.iter().copied().fold(f64::INFINITY, f64::min) / floor_ms,
        cpu_all.iter().copied().fold(0.0, f64::max) / floor_ms
    );
    if let Some(d) = &out {
        std::fs::write(
            d.join("truth.json"),
            serde_json::to_string(&truth_json).unwrap(),
        )
        .unwrap();
        std::fs::write(
            d.join("ours.json"),
            serde_json::to_string_pretty(&ours_json).unwrap(),
        )
        .unwrap();
        println!("wrote images, truth.json and ours.json to {}", d.display());
    }
}
