//! The recording format: written and read back, without truth, side by side, colour frames, and
//! corrupted recordings rejected with errors that name the frame and the file.

use gelstereo::geometry::{Vec2, Vec3};
use gelstereo::recording::{
    frame_path, stamp_time, truth_path, FrameTruth, GrayImage, ImageSize, Layout, MarkerTruth,
    Recording, RecordingError, RecordingHeader, RecordingWriter,
};
use gelstereo::sensor::Values;
use std::path::{Path, PathBuf};
use std::process::Command;

const TIP: &str = include_str!("../config/tip.toml");

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gelstereo-rec-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn image(seed: u8) -> GrayImage {
    GrayImage::from_fn(640, 480, |x, y| {
        image::Luma([((x * 7 + y * 3) as u8).wrapping_add(seed)])
    })
}

fn header(layout: Layout) -> RecordingHeader {
    RecordingHeader {
        sensor_config: TIP.to_string(),
        image: ImageSize {
            width: 640,
            height: 480,
        },
        frame_rate: 30.0,
        layout,
        scene: Some("rest".into()),
        true_values: Some(Values::from([("mu1", 1.47), ("d_xy", 21.0)])),
        simulation: None,
    }
}

fn truth(id: u32) -> FrameTruth {
    FrameTruth {
        markers: vec![MarkerTruth {
            id,
            position: Vec3::new(1.0, 2.0, 27.0),
            left: Some(Vec2::new(300.25, 200.5)),
            right: None,
        }],
        ..FrameTruth::default()
    }
}

/// A recording of three frames, truth for frames 0 and 2 only.
fn write(dir: &Path, layout: Layout) {
    let mut w = RecordingWriter::create(dir, header(layout), false).unwrap();
    for i in 0..3u8 {
        let t = (i != 1).then(|| truth(i as u32));
        w.write_frame(i as f64 / 30.0, &image(i), &image(i + 100), t.as_ref())
            .unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn written_recordings_read_back_in_both_layouts() {
    for layout in [Layout::Pair, Layout::SideBySide] {
        let dir = tmp(&format!("rw-{layout:?}"));
        write(&dir, layout);
        let rec = Recording::open(&dir).unwrap();
        assert_eq!(rec.len(), 3);
        assert_eq!(rec.layout(), layout);
        assert_eq!(rec.config().name, "GelStereo Tip");
        assert_eq!(rec.scene(), Some("rest"));
        assert_eq!(rec.true_values().unwrap().get("mu1").unwrap(), 1.47);
        for i in 0..3 {
            let f = rec.frame(i).unwrap();
            assert_eq!(f.seq, i as u64);
            assert!((rec.stamp(i).unwrap() - i as f64 / 30.0).abs() < 1e-12);
            assert_eq!(f.stamp, stamp_time(i as f64 / 30.0));
            assert_eq!(f.left, image(i as u8));
            assert_eq!(f.right, image(i as u8 + 100));
        }
        let t0 = rec.truth(0).unwrap().unwrap();
        assert_eq!(t0.markers[0].id, 0);
        assert_eq!(t0.markers[0].left, Some(Vec2::new(300.25, 200.5)));
        assert_eq!(t0.markers[0].right, None);
        assert!(rec.truth(1).unwrap().is_none(), "frame 1 has no truth");
        assert!(matches!(
            rec.frame(3),
            Err(RecordingError::OutOfRange { index: 3, len: 3 })
        ));
        // An existing recording is not overwritten by accident.
        assert!(RecordingWriter::create(&dir, header(layout), false).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn a_real_sensor_recording_without_truth_reads() {
    let dir = tmp("notruth");
    let mut h = header(Layout::Pair);
    h.scene = None;
    h.true_values = None;
    let mut w = RecordingWriter::create(&dir, h, false).unwrap();
    w.write_frame(0.0, &image(1), &image(2), None).unwrap();
    w.finish().unwrap();
    std::fs::remove_dir_all(dir.join("truth")).unwrap();
    let text = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    assert!(!text.contains("true_values") && !text.contains("scene"));
    let rec = Recording::open(&dir).unwrap();
    assert!(rec.true_values().is_none());
    assert!(rec.truth(0).unwrap().is_none());
    assert_eq!(rec.frame(0).unwrap().left, image(1));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn colour_frames_are_read_as_grey() {
    let dir = tmp("colour");
    write(&dir, Layout::Pair);
    let rgb = image::RgbImage::from_fn(640, 480, |x, _| image::Rgb([(x % 256) as u8, 0, 0]));
    rgb.save(frame_path(&dir, 1, Some("left"))).unwrap();
    let f = Recording::open(&dir).unwrap().frame(1).unwrap();
    assert_eq!(f.left.dimensions(), (640, 480));
    // Pure red has luma 0.2126 (Rec. 709).
    let v = f.left.get_pixel(200, 10).0[0] as f64;
    assert!((v - 200.0 * 0.2126).abs() < 1.5, "grey {v}");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn err_text<T: std::fmt::Debug>(r: Result<T, RecordingError>) -> String {
    r.expect_err("must be rejected").to_string()
}

#[test]
fn corrupted_recordings_are_rejected_naming_the_frame_and_file() {
    // A deleted frame: open names it.
    let dir = tmp("deleted");
    write(&dir, Layout::Pair);
    std::fs::remove_file(frame_path(&dir, 1, Some("right"))).unwrap();
    let e = err_text(Recording::open(&dir));
    assert!(
        e.contains("frame 1") && e.contains("000001_right.png") && e.contains("missing"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();

    // A truncated PNG: the frame read names it.
    let dir = tmp("truncated");
    write(&dir, Layout::Pair);
    let p = frame_path(&dir, 2, Some("left"));
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() / 3]).unwrap();
    let rec = Recording::open(&dir).unwrap();
    rec.frame(1).unwrap();
    let e = err_text(rec.frame(2));
    assert!(
        e.contains("frame 2") && e.contains("000002_left.png") && e.contains("PNG"),
        "{e}"
    );
    // Not a PNG at all.
    std::fs::write(&p, b"hello").unwrap();
    let e = err_text(rec.frame(2));
    assert!(
        e.contains("frame 2") && e.contains("000002_left.png"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();

    // A frame of the wrong size.
    let dir = tmp("size");
    write(&dir, Layout::SideBySide);
    GrayImage::new(640, 480)
        .save(frame_path(&dir, 0, None))
        .unwrap();
    let e = err_text(Recording::open(&dir).unwrap().frame(0));
    assert!(
        e.contains("frame 0")
            && e.contains("000000.png")
            && e.contains("640x480")
            && e.contains("1280x480"),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();

    // Bad truth names the frame.
    let dir = tmp("badtruth");
    write(&dir, Layout::Pair);
    std::fs::write(truth_path(&dir, 2), "{\"index\": 2, \"markers\": 7}").unwrap();
    let e = err_text(Recording::open(&dir).unwrap().truth(2));
    assert!(e.contains("frame 2") && e.contains("000002.json"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_manifests_are_rejected_with_the_reason() {
    let dir = tmp("manifest");
    write(&dir, Layout::Pair);
    let file = dir.join("manifest.json");
    let good = std::fs::read_to_string(&file).unwrap();
    let cases: Vec<(String, &str)> = vec![
        ("{ not json".into(), "not a valid manifest"),
        (
            good.replace("gelstereo-recording", "something-else"),
            "format",
        ),
        (
            good.replace("\"version\": 1", "\"version\": 99"),
            "version 99",
        ),
        (
            good.replace("\"width\": 640", "\"width\": 320"),
            "differs from the left camera",
        ),
        (good.replace("\"index\": 1", "\"index\": 5"), "frames[1]"),
        (
            good.replace("[sensor]", "[sensr]"),
            "embedded sensor configuration",
        ),
        (
            good.replace("\"frame_rate\": 30.0", "\"frame_rate\": -1.0"),
            "frame_rate",
        ),
        // A value of the wrong type is named by its key path.
        (
            good.replace("\"frame_rate\": 30.0", "\"frame_rate\": \"fast\""),
            "not a valid manifest: frame_rate: invalid type: string \"fast\"",
        ),
        (
            good.replace("\"width\": 640", "\"width\": [640]"),
            "not a valid manifest: image.width: invalid type: sequence",
        ),
    ];
    for (text, want) in cases {
        std::fs::write(&file, text).unwrap();
        let e = err_text(Recording::open(&dir));
        assert!(
            e.contains(want) && e.contains("manifest.json"),
            "want `{want}` in: {e}"
        );
    }
    std::fs::remove_file(&file).unwrap();
    let e = err_text(Recording::open(&dir));
    assert!(e.contains("manifest.json is missing"), "{e}");
    let e = err_text(Recording::open(dir.join("nope")));
    assert!(e.contains("no such directory"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Frame stamps are bounded (README, "Limits of the inputs"): a stamp typed in the wrong unit
/// made a real-time replay wait silently for months.
#[test]
fn frame_stamps_are_bounded_and_in_order() {
    let dir = tmp("stamps");
    write(&dir, Layout::Pair);
    let file = dir.join("manifest.json");
    let good: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    let with = |stamps: [f64; 3]| {
        let mut m = good.clone();
        for (k, s) in stamps.iter().enumerate() {
            m["frames"][k]["stamp_s"] = serde_json::json!(s);
        }
        std::fs::write(&file, serde_json::to_string(&m).unwrap()).unwrap();
        Recording::open(&dir)
    };
    let cases: [([f64; 3], &str); 5] = [
        (
            [0.0, -1.0, 2.0],
            "frames[1].stamp_s -1.0 is outside 0 to 1e10 s",
        ),
        ([1e300, 1e300, 1e300], "frames[0].stamp_s 1e300 is outside"),
        (
            [0.0, 0.5, 0.4],
            "frames[2].stamp_s 0.4 is earlier than the previous frame's 0.5",
        ),
        (
            [0.0, 0.1, 1e7],
            "frames[2].stamp_s 10000000.0 is 9999999.9 s after",
        ),
        (
            [0.0, 3600.5, 3600.6],
            "more than the 3600 s a replay would wait",
        ),
    ];
    for (stamps, want) in cases {
        let e = err_text(with(stamps));
        assert!(
            e.contains(want) && e.contains("manifest.json"),
            "want `{want}` in: {e}"
        );
    }
    // Equal stamps, an hour's step and stamps from the Unix epoch are recordings.
    for stamps in [
        [0.0, 0.0, 0.0],
        [0.0, 3600.0, 3600.0],
        [1.7e9, 1.7e9 + 0.033, 1.7e9 + 0.067],
    ] {
        let rec = with(stamps).unwrap_or_else(|e| panic!("{stamps:?}: {e}"));
        assert_eq!(rec.stamp(2).unwrap(), stamps[2]);
    }
    // The writer refuses what the reader would.
    let dir2 = tmp("stamps-write");
    let mut w = RecordingWriter::create(&dir2, header(Layout::Pair), false).unwrap();
    w.write_frame(1.0, &image(0), &image(1), None).unwrap();
    let e = w
        .write_frame(0.5, &image(0), &image(1), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("frame 1: time stamp 0.5 is earlier"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&dir2).unwrap();
}

fn gelstereo(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_gelstereo"))
        .args(args)
        .output()
        .expect("run gelstereo")
}

#[test]
fn simulate_writes_a_recording_every_reader_can_open() {
    let dir = tmp("cli");
    let out = dir.to_str().unwrap();
    let run = gelstereo(&[
        "simulate",
        "--config",
        "biotip",
        "--scene",
        "press",
        "--frames",
        "3",
        "--seed",
        "5",
        "--perturb",
        "--fast",
        "--layout",
        "side-by-side",
        "--out",
        out,
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(String::from_utf8_lossy(&run.stdout).contains("wrote 3 frames"));
    let rec = Recording::open(&dir).unwrap();
    assert_eq!(rec.len(), 3);
    assert_eq!(rec.layout(), Layout::SideBySide);
    assert_eq!(rec.config().id, "biotip-sim-0001");
    let v = rec.true_values().unwrap();
    let cfg = rec.config();
    assert!(cfg
        .parameterisation
        .contains(&cfg.parameterisation.to_vector(v)));
    assert_ne!(v, &cfg.values, "--perturb moves the values off nominal");
    let t = rec.truth(2).unwrap().unwrap();
    assert!(t.markers.len() > 100);
    let f = rec.frame(2).unwrap();
    assert_eq!(f.left.dimensions(), (640, 480));
    assert!((rec.stamp(2).unwrap() - 2.0 / 30.0).abs() < 1e-12);
    assert_eq!(f.stamp, stamp_time(2.0 / 30.0));

    // Again: refused without --force, same bytes with it.
    let first = std::fs::read(frame_path(&dir, 2, None)).unwrap();
    let again = gelstereo(&[
        "simulate",
        "-c",
        "biotip",
        "--scene",
        "press",
        "--frames",
        "3",
        "--seed",
        "5",
        "--perturb",
        "--fast",
        "--layout",
        "side-by-side",
        "--out",
        out,
    ]);
    assert_eq!(again.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&again.stderr).contains("already holds a recording"));
    let forced = gelstereo(&[
        "simulate",
        "-c",
        "biotip",
        "--scene",
        "press",
        "--frames",
        "3",
        "--seed",
        "5",
        "--perturb",
        "--fast",
        "--layout",
        "side-by-side",
        "--force",
        "--out",
        out,
    ]);
    assert!(forced.status.success());
    assert_eq!(first, std::fs::read(frame_path(&dir, 2, None)).unwrap());
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn simulate_rejects_bad_input_with_exit_code_2() {
    let dir = tmp("cli-bad");
    let out = dir.to_str().unwrap();
    for args in [
        vec!["simulate", "--scene", "nonsense", "--out", out],
        vec!["simulate", "--scene", "rest", "--noise", "-1", "--out", out],
        vec!["simulate", "--scene", "rest", "--frames", "0", "--out", out],
        vec![
            "simulate",
            "--config",
            "no-such.toml",
            "--scene",
            "rest",
            "--out",
            out,
        ],
    ] {
        let r = gelstereo(&args);
        assert_eq!(
            r.status.code(),
            Some(2),
            "{args:?}: {}",
            String::from_utf8_lossy(&r.stderr)
        );
    }
    assert!(!dir.join("manifest.json").exists());
}
