//! Fuzzing every reader (issue 16): sensor and daemon TOML, calibration JSON, manifests and truth
//! JSON, PNG frames, OpenCV, ROS and Kalibr imports in process (proptest drives the mutations of
//! `common/mutate.rs` over real files, and shrinks a failure to its fewest mutations); CSV,
//! configurations, calibrations, recordings and the daemon through the binary, for its exit codes.
//!
//! The target of each case: no panic, no abort, at most 1 GB (this binary's heap, counted by its
//! allocator; the child's peak resident memory) and 10 s, and the exit codes README gives (0, 1
//! for a failure while working, 2 for bad input; never 101 or a signal). A daemon given SIGTERM
//! must be gone within 2 s.
//!
//! `GELSTEREO_FUZZ_CASES` (default 1700) sets the cases of each in-process reader,
//! `GELSTEREO_FUZZ_CLI_CASES` (default 24) those of each binary target, `GELSTEREO_FUZZ_SEED`
//! (default 0) the generator's seed; each target prints its cases, slowest case and peak memory
//! (`cargo test --release --test fuzz -- --nocapture`). CI runs the defaults, 10,296 cases (6
//! readers of 1700, 4 binary targets of 24; about 30 s of one core); BENCHMARKS.md ("Bounded
//! inputs") has a longer run.

mod common;
use common::configs;
use common::exec;
use common::mutate;

use gelstereo::calibration::CalibrationFile;
use gelstereo::config::SensorConfig;
use gelstereo::pipeline::config::{DaemonConfig, RawDaemonConfig};
use gelstereo::recording::Recording;
use mutate::{mutate_bytes, mutate_text, ops, Op, Syntax};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestRng, TestRunner};
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

// ---- the memory and time of a case ------------------------------------------------------------

/// The heap in use and its peak since the last reset: every allocation of this test binary.
struct Counting;
static IN_USE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
/// An allocation beyond this fails (so the process aborts, a failed case) rather than taking the
/// machine; a case must stay below [`MAX_BYTES`] anyway.
const REFUSE_BYTES: usize = 3 << 30;
const MAX_BYTES: usize = 1 << 30;
const MAX_TIME: Duration = Duration::from_secs(10);

impl Counting {
    fn grow(size: usize) -> bool {
        let now = IN_USE.fetch_add(size, Ordering::Relaxed) + size;
        if now > REFUSE_BYTES {
            IN_USE.fetch_sub(size, Ordering::Relaxed);
            return false;
        }
        PEAK.fetch_max(now, Ordering::Relaxed);
        true
    }
}

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if !Self::grow(l.size()) {
            return std::ptr::null_mut();
        }
        let p = System.alloc(l);
        if p.is_null() {
            IN_USE.fetch_sub(l.size(), Ordering::Relaxed);
        }
        p
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        if !Self::grow(l.size()) {
            return std::ptr::null_mut();
        }
        let p = System.alloc_zeroed(l);
        if p.is_null() {
            IN_USE.fetch_sub(l.size(), Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l);
        IN_USE.fetch_sub(l.size(), Ordering::Relaxed);
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        if new > l.size() && !Self::grow(new - l.size()) {
            return std::ptr::null_mut();
        }
        let q = System.realloc(p, l, new);
        if q.is_null() {
            if new > l.size() {
                IN_USE.fetch_sub(new - l.size(), Ordering::Relaxed);
            }
        } else if new < l.size() {
            IN_USE.fetch_sub(l.size() - new, Ordering::Relaxed);
        }
        q
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// One case at a time, so that the peak belongs to it.
static CASE: Mutex<()> = Mutex::new(());

fn env_u64(key: &str, default: u64) -> u64 {
    std::env::var(key)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn runner(cases: u32) -> TestRunner {
    let seed = env_u64("GELSTEREO_FUZZ_SEED", 0);
    let mut bytes = [0u8; 32];
    bytes[..8].copy_from_slice(&seed.to_le_bytes());
    TestRunner::new_with_rng(
        Config {
            cases,
            failure_persistence: None,
            // A failing case is shrunk for at most this long: enough to drop the mutations that
            // do not matter.
            max_shrink_time: 60_000,
            ..Config::default()
        },
        TestRng::from_seed(RngAlgorithm::ChaCha, &bytes),
    )
}

/// Figures of a target, printed at its end.
#[derive(Default)]
struct Stats {
    cases: u64,
    slowest: Duration,
    peak: usize,
    accepted: u64,
    /// The binary's slowest exit after our SIGTERM.
    slowest_term: Duration,
}

/// Runs `check` on every generated value, each case timed and its heap peak measured.
/// `check` returns whether the reader accepted the input (for the statistics).
fn fuzz<S: Strategy>(name: &str, cases: u32, strategy: S, check: impl Fn(&S::Value) -> bool)
where
    S::Value: std::fmt::Debug,
{
    let stats = Mutex::new(Stats::default());
    let result = runner(cases).run(&strategy, |v| {
        let _one = CASE.lock().unwrap_or_else(|e| e.into_inner());
        PEAK.store(IN_USE.load(Ordering::Relaxed), Ordering::Relaxed);
        let t = Instant::now();
        let accepted = check(&v);
        let dt = t.elapsed();
        let peak = PEAK.load(Ordering::Relaxed);
        let mut s = stats.lock().unwrap_or_else(|e| e.into_inner());
        s.cases += 1;
        s.accepted += u64::from(accepted);
        s.slowest = s.slowest.max(dt);
        s.peak = s.peak.max(peak);
        prop_assert!(dt < MAX_TIME, "{name}: a case took {dt:?}");
        prop_assert!(peak < MAX_BYTES, "{name}: a case peaked at {peak} bytes");
        Ok(())
    });
    let s = stats.into_inner().unwrap_or_else(|e| e.into_inner());
    println!(
        "fuzz {name}: {} cases ({} accepted), 0 panics, slowest {:.3} s, heap peak {:.1} MB",
        s.cases,
        s.accepted,
        s.slowest.as_secs_f64(),
        s.peak as f64 / 1e6
    );
    if let Err(e) = result {
        panic!("{name}: {e}");
    }
}

fn in_process_cases() -> u32 {
    env_u64("GELSTEREO_FUZZ_CASES", 1700) as u32
}

fn cli_cases() -> u32 {
    env_u64("GELSTEREO_FUZZ_CLI_CASES", 24) as u32
}

// ---- fixtures ---------------------------------------------------------------------------------

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir()
        .join(format!("gelstereo-fuzz-{}", std::process::id()))
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn read(rel: &str) -> String {
    std::fs::read_to_string(root().join(rel)).unwrap()
}

fn builtin_tomls() -> Vec<String> {
    ["tip", "palm2", "palm1", "biotip"]
        .iter()
        .map(|d| read(&format!("config/{d}.toml")))
        .collect()
}

/// A three-frame simulated Tip recording (rest), made once by the binary.
fn recording() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("gelstereo-fuzz-rec-{}", std::process::id()));
        exec::rest_recording(&dir);
        dir
    })
}

/// A recording directory for one case: the fixture's frames and truth (linked), and `manifest`.
fn case_recording(dir: &Path, manifest: &str, truth0: Option<&str>) {
    let rec = recording();
    std::fs::write(dir.join("manifest.json"), manifest).unwrap();
    let _ = std::os::unix::fs::symlink(rec.join("frames"), dir.join("frames"));
    match truth0 {
        None => {
            let _ = std::os::unix::fs::symlink(rec.join("truth"), dir.join("truth"));
        }
        Some(t) => {
            std::fs::create_dir_all(dir.join("truth")).unwrap();
            std::fs::write(dir.join("truth/000000.json"), t).unwrap();
        }
    }
}

fn tip() -> &'static SensorConfig {
    static TIP: OnceLock<SensorConfig> = OnceLock::new();
    TIP.get_or_init(|| SensorConfig::builtin("tip").unwrap())
}

/// Calibration files as `calibrate mbsc` writes them: every parameter with a deviation, an
/// alternative, residuals.
fn calibration_seeds() -> Vec<String> {
    ["tip", "palm1"]
        .iter()
        .map(|d| {
            let cfg = SensorConfig::builtin(d).unwrap();
            let n = cfg.parameterisation.len();
            let alt: Vec<f64> = cfg
                .parameterisation
                .params
                .iter()
                .map(|p| 0.5 * (p.lower + p.upper))
                .collect();
            let mut f = CalibrationFile::new(&cfg.id, "mbsc", cfg.values.clone())
                .with_parameters(&cfg.parameterisation, Some(&vec![1e-3; n]))
                .with_alternatives(&[alt]);
            f.residuals.insert("reprojection_rms_px".into(), 0.05);
            f.residuals.insert("marker_distance_mm".into(), 0.002);
            f.markers_used = 300;
            serde_json::to_string_pretty(&f).unwrap()
        })
        .collect()
}

/// Applies a list of operators to a seed text.
fn mutated(seed: &str, list: &[Op], syntax: Syntax) -> String {
    let mut t = seed.to_string();
    for op in list {
        mutate_text(&mut t, *op, syntax);
    }
    t
}

/// A seed (by index) and its mutations.
fn seeded(n: usize, max_ops: usize) -> impl Strategy<Value = (usize, Vec<Op>)> {
    (0..n, ops(max_ops))
}

// ---- in-process readers -----------------------------------------------------------------------

#[test]
fn sensor_configurations() {
    let seeds = builtin_tomls();
    fuzz(
        "sensor TOML",
        in_process_cases(),
        seeded(seeds.len(), 3),
        |(k, list)| {
            let text = mutated(&seeds[*k], list, Syntax::Toml);
            match SensorConfig::from_toml(&text, Path::new("fuzz.toml")) {
                Ok(cfg) => {
                    // What every tool then does with it: the model, a marker there and back.
                    let model = cfg.model();
                    if let Some(m) = cfg.markers_at(&cfg.values).unwrap().first() {
                        if let (Some(l), Some(r)) = model.project_pair(&m.position) {
                            let _ = model.reconstruct(&[l.x, l.y, r.x, r.y]);
                        }
                    }
                    true
                }
                Err(e) => {
                    assert!(e.to_string().contains("fuzz.toml"), "{e}");
                    false
                }
            }
        },
    );
}

#[test]
fn daemon_configurations() {
    let example = read("config/daemon.toml");
    let rec = recording().display().to_string();
    let seeds = [
        example.clone(),
        format!("[source]\nkind = \"replay\"\npath = \"{rec}\"\npace = \"fast\"\n"),
        "[source]\nkind = \"v4l2\"\ndevice = \"/dev/video0\"\nformat = \"yuyv\"\nwidth = 640\nheight = 480\n".to_string(),
        "sensor = \"palm1\"\n[startup]\ncalibration = \"last_good\"\nrest_frames = 20\n[ros]\ndurability = \"transient_local\"\n".to_string(),
    ];
    fuzz(
        "daemon TOML",
        in_process_cases(),
        seeded(seeds.len(), 3),
        |(k, list)| {
            let text = mutated(&seeds[*k], list, Syntax::Toml);
            let p = Path::new("fuzz-daemon.toml");
            match RawDaemonConfig::from_toml(&text, p).and_then(|r| DaemonConfig::validate(r, p)) {
                Ok(_) => true,
                Err(e) => {
                    assert!(e.to_string().contains("fuzz-daemon.toml"), "{e}");
                    false
                }
            }
        },
    );
}

#[test]
fn calibration_files() {
    let seeds = calibration_seeds();
    let cfgs = [tip().clone(), SensorConfig::builtin("palm1").unwrap()];
    let dir = scratch("calibration");
    let file = dir.join("calibration.json");
    fuzz(
        "calibration JSON",
        in_process_cases(),
        seeded(seeds.len(), 3),
        |(k, list)| {
            std::fs::write(&file, mutated(&seeds[*k], list, Syntax::Json)).unwrap();
            match CalibrationFile::read_checked(&file, &cfgs[*k]) {
                Ok((_, values)) => {
                    // Accepted values give a model that reconstructs.
                    let model = cfgs[*k]
                        .model_at(&values)
                        .expect("checked values give a model");
                    let m = cfgs[*k].markers_at(&values).unwrap();
                    let (l, r) = model.project_pair(&m[m.len() / 2].position);
                    if let (Some(l), Some(r)) = (l, r) {
                        let _ = model.reconstruct(&[l.x, l.y, r.x, r.y]);
                    }
                    true
                }
                Err(e) => {
                    assert!(e.to_string().contains("calibration.json"), "{e}");
                    false
                }
            }
        },
    );
}

#[test]
fn manifests_and_truth() {
    let manifest = std::fs::read_to_string(recording().join("manifest.json")).unwrap();
    let truth = std::fs::read_to_string(recording().join("truth/000000.json")).unwrap();
    let dir = scratch("manifest");
    let n = std::sync::atomic::AtomicUsize::new(0);
    fuzz(
        "manifest and truth JSON",
        in_process_cases(),
        (any::<bool>(), ops(3)),
        |(of_truth, list)| {
            let case = dir.join(n.fetch_add(1, Ordering::Relaxed).to_string());
            std::fs::create_dir_all(&case).unwrap();
            if *of_truth {
                case_recording(&case, &manifest, Some(&mutated(&truth, list, Syntax::Json)));
            } else {
                case_recording(&case, &mutated(&manifest, list, Syntax::Json), None);
            }
            let accepted = match Recording::open(&case) {
                Ok(rec) => {
                    for i in 0..rec.len().min(3) {
                        let _ = rec.frame(i);
                        let _ = rec.truth(i);
                    }
                    true
                }
                Err(e) => {
                    assert!(e.to_string().contains(&case.display().to_string()), "{e}");
                    false
                }
            };
            let _ = std::fs::remove_dir_all(&case);
            accepted
        },
    );
}

/// PNG bytes of a grey image in another encoding (16-bit RGBA, a size of its own).
fn png_of(img: &image::DynamicImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

#[test]
fn png_frames() {
    let png = std::fs::read(recording().join("frames/000000_left.png")).unwrap();
    let grey = image::load_from_memory(&png).unwrap();
    let seeds = [
        png.clone(),
        png_of(&image::DynamicImage::ImageRgba16(grey.to_rgba16())),
        png_of(&grey.crop_imm(0, 0, 320, 240)),
    ];
    let dir = scratch("png");
    let file = dir.join("frame.png");
    let (w, h) = (tip().rig.left.width, tip().rig.left.height);
    fuzz(
        "PNG frames",
        in_process_cases(),
        (0..seeds.len(), ops(4), any::<bool>()),
        |(k, list, fix)| {
            let mut bytes = seeds[*k].clone();
            for op in list {
                mutate_bytes(&mut bytes, *op);
            }
            if *fix {
                mutate::fix_png_crcs(&mut bytes);
            }
            std::fs::write(&file, &bytes).unwrap();
            match gelstereo::recording::read_frame_png(0, &file, w, h) {
                Ok(img) => {
                    assert_eq!((img.width(), img.height()), (w, h));
                    true
                }
                Err(e) => {
                    assert!(e.to_string().contains("frame.png"), "{e}");
                    false
                }
            }
        },
    );
}

#[test]
fn camera_imports() {
    let data = |f: &str| read(&format!("tests/data/camera/{f}"));
    // (import table, files it names, the seeds of those files)
    let kinds: Vec<(&str, Vec<(&str, String)>)> = vec![
        (
            "[cameras]\nimport = \"opencv\"\nfile = \"a.yaml\"",
            vec![("a.yaml", data("opencv_stereo.yaml"))],
        ),
        (
            "[cameras]\nimport = \"opencv\"\nfile = \"a.yaml\"",
            vec![("a.yaml", data("opencv_stereo.json"))],
        ),
        (
            "[cameras]\nimport = \"opencv\"\nfile = \"a.yaml\"\nunit = \"m\"",
            vec![("a.yaml", data("opencv_stereo_calib_m.yml"))],
        ),
        (
            "[cameras]\nimport = \"ros\"\nleft_info = \"a.yaml\"\nright_info = \"b.yaml\"",
            vec![("a.yaml", data("ros_left.yaml")), ("b.yaml", data("ros_right.yaml"))],
        ),
        (
            "[cameras]\nimport = \"ros\"\nleft_info = \"a.yaml\"\nright_info = \"b.yaml\"\nextrinsics_file = \"c.yaml\"",
            vec![
                ("a.yaml", data("ost_left.yaml")),
                ("b.yaml", data("ost_right.yaml")),
                ("c.yaml", data("stereo_plain.yaml")),
            ],
        ),
        (
            "[cameras]\nimport = \"kalibr\"\nfile = \"a.yaml\"",
            vec![("a.yaml", data("camchain-gelstereo.yaml"))],
        ),
    ];
    let dir = scratch("imports");
    fuzz(
        "OpenCV, ROS and Kalibr imports",
        in_process_cases(),
        (0..kinds.len(), any::<u8>(), ops(3)),
        |(k, which, list)| {
            let (table, files) = &kinds[*k];
            let target = *which as usize % files.len();
            for (i, (name, seed)) in files.iter().enumerate() {
                let text = if i == target {
                    mutated(seed, list, Syntax::Yaml)
                } else {
                    seed.clone()
                };
                std::fs::write(dir.join(name), text).unwrap();
            }
            let path = dir.join("sensor.toml");
            match SensorConfig::from_toml(&configs::tip_toml_with(table), &path) {
                Ok(cfg) => {
                    let _ = cfg.model();
                    true
                }
                Err(e) => {
                    assert!(e.to_string().contains("sensor.toml"), "{e}");
                    false
                }
            }
        },
    );
}

// ---- the binary -------------------------------------------------------------------------------

/// Runs one binary case and checks it against the contract; `codes` are the exit codes README
/// allows for it.
fn cli_case(
    name: &str,
    args: &[&str],
    dir: &Path,
    codes: &[i32],
    term_after: Option<Duration>,
) -> exec::Ran {
    let ran = exec::run(args, dir, term_after, MAX_TIME + Duration::from_secs(5));
    let what = format!("{name}: gelstereo {}: {}", args.join(" "), ran.describe());
    assert!(!ran.crashed() && !ran.timed_out, "{what}");
    assert!(ran.wall < MAX_TIME, "{what}");
    assert!(ran.max_rss < MAX_BYTES as u64, "{what}");
    assert!(ran.code.is_some_and(|c| codes.contains(&c)), "{what}");
    if let Some(t) = ran.after_term {
        assert!(t < Duration::from_secs(2), "{what}: SIGTERM took {t:?}");
    }
    ran
}

/// Runs a binary target: `make` writes the case's inputs into the directory and gives the
/// arguments and allowed exit codes.
fn fuzz_cli<S: Strategy>(
    name: &str,
    strategy: S,
    term_after: Option<Duration>,
    make: impl Fn(&S::Value, &Path) -> (Vec<String>, &'static [i32]),
) where
    S::Value: std::fmt::Debug,
{
    let dir = scratch(&name.replace(' ', "-"));
    let stats = Mutex::new(Stats::default());
    let result = runner(cli_cases()).run(&strategy, |v| {
        let (args, codes) = make(&v, &dir);
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        // Panics (a broken contract) are proptest's failures, shrunk to the fewest mutations.
        let ran = cli_case(name, &args, &dir, codes, term_after);
        let mut s = stats.lock().unwrap_or_else(|e| e.into_inner());
        s.cases += 1;
        s.accepted += u64::from(ran.code == Some(0));
        s.slowest = s.slowest.max(ran.wall);
        s.peak = s.peak.max(ran.max_rss as usize);
        s.slowest_term = s.slowest_term.max(ran.after_term.unwrap_or_default());
        Ok(())
    });
    let s = stats.into_inner().unwrap_or_else(|e| e.into_inner());
    println!(
        "fuzz {name}: {} runs ({} exit 0), 0 crashes, slowest {:.2} s, peak RSS {:.0} MB{}",
        s.cases,
        s.accepted,
        s.slowest.as_secs_f64(),
        s.peak as f64 / 1e6,
        if s.slowest_term > Duration::ZERO {
            format!(
                ", slowest exit after SIGTERM {:.2} s",
                s.slowest_term.as_secs_f64()
            )
        } else {
            String::new()
        }
    );
    if let Err(e) = result {
        panic!("{name}: {e}");
    }
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

#[test]
fn cli_csv() {
    let pixels = "ul,vl,ur,vr\n300.5,240.25,220.0,241.0\n,,,\n# a comment\n\n310,250,230,251\n";
    let points = "x,y,z\n4.0,0.5,27.0\n1.0,-2.0,26.0\n400,0,27\n";
    fuzz_cli(
        "CSV",
        (any::<bool>(), ops(5), any::<bool>()),
        None,
        |(reconstruct, list, raw), dir| {
            let seed = if *reconstruct { pixels } else { points };
            let file = dir.join("in.csv");
            if *raw {
                let mut b = seed.as_bytes().to_vec();
                for op in list {
                    mutate_bytes(&mut b, *op);
                }
                std::fs::write(&file, b).unwrap();
            } else {
                std::fs::write(&file, mutated(seed, list, Syntax::Csv)).unwrap();
            }
            let cmd = if *reconstruct {
                "reconstruct"
            } else {
                "project"
            };
            (
                vec![
                    cmd.into(),
                    "--config".into(),
                    "tip".into(),
                    "-o".into(),
                    s(&dir.join("out.csv")),
                    s(&file),
                ],
                &[0, 2],
            )
        },
    );
}

#[test]
fn cli_sensor_and_calibration() {
    let tomls = builtin_tomls();
    let cals = calibration_seeds();
    let csv = "ul,vl,ur,vr\n300.5,240.25,220.0,241.0\n";
    fuzz_cli(
        "sensor and calibration files",
        (any::<bool>(), seeded(4, 3)),
        None,
        |(calibration, (k, list)), dir| {
            if *calibration {
                let f = dir.join("cal.json");
                std::fs::write(&f, mutated(&cals[0], list, Syntax::Json)).unwrap();
                std::fs::write(dir.join("p.csv"), csv).unwrap();
                (
                    vec![
                        "reconstruct".into(),
                        "--config".into(),
                        "tip".into(),
                        "--calibration".into(),
                        s(&f),
                        "-o".into(),
                        s(&dir.join("out.csv")),
                        s(&dir.join("p.csv")),
                    ],
                    &[0, 2],
                )
            } else {
                let f = dir.join("sensor.toml");
                std::fs::write(&f, mutated(&tomls[*k], list, Syntax::Toml)).unwrap();
                (vec!["info".into(), "--config".into(), s(&f)], &[0, 2])
            }
        },
    );
}

#[test]
fn cli_recordings() {
    let manifest = std::fs::read_to_string(recording().join("manifest.json")).unwrap();
    let truth = std::fs::read_to_string(recording().join("truth/000000.json")).unwrap();
    let n = AtomicUsize::new(0);
    fuzz_cli("recordings", (0u8..3, ops(4)), None, |(what, list), dir| {
        let case = dir.join(n.fetch_add(1, Ordering::Relaxed).to_string());
        std::fs::create_dir_all(&case).unwrap();
        match what {
            0 => case_recording(&case, &mutated(&manifest, list, Syntax::Json), None),
            1 => case_recording(&case, &manifest, Some(&mutated(&truth, list, Syntax::Json))),
            _ => {
                // A damaged frame in a copy of the fixture's frames.
                std::fs::write(case.join("manifest.json"), &manifest).unwrap();
                std::fs::create_dir_all(case.join("frames")).unwrap();
                for e in std::fs::read_dir(recording().join("frames")).unwrap() {
                    let e = e.unwrap();
                    std::fs::copy(e.path(), case.join("frames").join(e.file_name())).unwrap();
                }
                let f = case.join("frames/000001_right.png");
                let mut b = std::fs::read(&f).unwrap();
                for op in list {
                    mutate_bytes(&mut b, *op);
                }
                std::fs::write(&f, b).unwrap();
            }
        }
        (
            vec![
                "detect".into(),
                "-o".into(),
                s(&case.join("m.csv")),
                s(&case),
            ],
            &[0, 2],
        )
    });
}

#[test]
fn cli_daemon() {
    let example = read("config/daemon.toml");
    let rec = s(recording());
    let seeds = [
        example,
        format!("[source]\nkind = \"replay\"\npath = \"{rec}\"\npace = \"fast\"\nloop = true\n[startup]\nrest_frames = 2\n"),
        "[source]\nrate_hz = 0\nrest_frames = 12\n[startup]\nrest_frames = 4\n[queues]\nframes = 16\nclouds = 64\n".to_string(),
    ];
    fuzz_cli(
        "daemon",
        seeded(seeds.len(), 3),
        Some(Duration::from_millis(2500)),
        |(k, list), dir| {
            let f = dir.join("daemon.toml");
            std::fs::write(&f, mutated(&seeds[*k], list, Syntax::Toml)).unwrap();
            // 0 after SIGTERM; 2 for a bad configuration; 1 when a replay ends before anything
            // was published (a fuzzed start-up can need more frames than the recording has).
            (
                vec!["run".into(), "--no-ros".into(), "--config".into(), s(&f)],
                &[0, 1, 2],
            )
        },
    );
}
