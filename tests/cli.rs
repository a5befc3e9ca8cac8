//! The `gelstereo` binary as a user runs it: `project` then `reconstruct` round-trips points, bad
//! rows are reported with their line, unsolvable rows stay aligned, and bad input exits with 2.

use std::path::PathBuf;
use std::process::{Command, Output};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gelstereo"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gelstereo-cli-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn run(cmd: &mut Command) -> Output {
    cmd.output().expect("run gelstereo")
}

fn rows(text: &str) -> Vec<Vec<Option<f64>>> {
    text.lines()
        .skip(1)
        .map(|l| l.split(',').map(|f| f.parse().ok()).collect())
        .collect()
}

#[test]
fn project_then_reconstruct_round_trips_marker_positions() {
    for design in ["tip", "biotip"] {
        let points = tmp(&format!("{design}-points.csv"));
        // Points on and inside the gel, plus one far outside the field of view.
        let xyz: &[[f64; 3]] = match design {
            "tip" => &[
                [4.0, 0.5, 27.0],
                [1.0, -2.0, 26.0],
                [6.5, 3.0, 25.5],
                [400.0, 0.0, 27.0],
            ],
            _ => &[
                [3.4, 0.0, 27.5],
                [6.0, 2.0, 26.0],
                [1.0, -3.0, 26.5],
                [400.0, 0.0, 27.0],
            ],
        };
        let mut text = String::from("x,y,z\n");
        for p in xyz {
            text += &format!("{},{},{}\n", p[0], p[1], p[2]);
        }
        std::fs::write(&points, text).unwrap();
        let pixels = tmp(&format!("{design}-pixels.csv"));
        let out = run(bin()
            .args(["project", "--config", design, "-o"])
            .arg(&pixels)
            .arg(&points));
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let px = std::fs::read_to_string(&pixels).unwrap();
        assert!(px.starts_with("ul,vl,ur,vr\n"));
        assert!(
            px.lines().last().unwrap() == ",,,",
            "out of view: empty fields\n{px}"
        );
        let out = run(bin().args(["reconstruct", "--config", design]).arg(&pixels));
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let back = rows(&String::from_utf8(out.stdout).unwrap());
        assert_eq!(back.len(), xyz.len(), "one output row per input row");
        for (p, r) in xyz.iter().zip(&back).take(3) {
            for k in 0..3 {
                let v = r[k].expect("visible point has a solution");
                assert!((v - p[k]).abs() < 2e-6, "{design}: {v} vs {}", p[k]);
            }
            assert!(r[3].unwrap() < 1e-5, "gap");
        }
        assert!(
            back[3].iter().all(|f| f.is_none()),
            "unsolvable row kept as empty fields"
        );
    }
}

#[test]
fn ttm_method_gives_the_millimetre_error_of_ignoring_refraction() {
    let pixels = tmp("ttm-pixels.csv");
    let points = tmp("ttm-points.csv");
    std::fs::write(&points, "x,y,z\n4.0,0.5,27.0\n").unwrap();
    assert!(run(bin()
        .args(["project", "-c", "tip", "-o"])
        .arg(&pixels)
        .arg(&points))
    .status
    .success());
    let out = run(bin()
        .args(["reconstruct", "-c", "tip", "--method", "ttm"])
        .arg(&pixels));
    let r = &rows(&String::from_utf8(out.stdout).unwrap())[0];
    let err = ((r[0].unwrap() - 4.0).powi(2)
        + (r[1].unwrap() - 0.5).powi(2)
        + (r[2].unwrap() - 27.0).powi(2))
    .sqrt();
    assert!(err > 1.0, "TTM error {err} mm");
}

#[test]
fn a_bad_row_is_reported_with_its_line_number_and_exit_code_2() {
    let pixels = tmp("bad.csv");
    std::fs::write(&pixels, "ul,vl,ur,vr\n300,200,250,200\n300,abc,250,200\n").unwrap();
    let out = run(bin().args(["reconstruct", "-c", "tip"]).arg(&pixels));
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.csv:3") && err.contains("not a number"),
        "{err}"
    );
    std::fs::write(&pixels, "ul,vl,ur,vr\n300,200,250\n").unwrap();
    let out = run(bin().args(["reconstruct", "-c", "tip"]).arg(&pixels));
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr)
        .contains("bad.csv:2: expected 4 comma-separated columns"));
}

#[test]
fn a_bad_configuration_exits_with_code_2_and_names_file_and_key() {
    let cfg = tmp("bad.toml");
    let text = std::fs::read_to_string("config/tip.toml")
        .unwrap()
        .replace("mu1 = 1.468", "mu1 = 0.5");
    std::fs::write(&cfg, text).unwrap();
    let out = run(bin().args(["info", "--config"]).arg(&cfg));
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("bad.toml") && err.contains("refraction.values.mu1"),
        "{err}"
    );
    let out = run(bin().args(["info", "--config", "no-such-design"]));
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn a_calibration_file_overrides_the_nominal_values() {
    let cal = tmp("cal.json");
    let c = gelstereo::calibration::CalibrationFile::new(
        "tip-sim-0001",
        "manual",
        gelstereo::sensor::Values::from([("mu2", 1.45)]),
    );
    c.write_atomic(&cal).unwrap();
    let out = run(bin().args(["info", "-c", "tip", "--calibration"]).arg(&cal));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("mu2      = 1.450000"));
    let wrong = gelstereo::calibration::CalibrationFile::new("other", "manual", Default::default());
    wrong.write_atomic(&cal).unwrap();
    let out = run(bin().args(["info", "-c", "tip", "--calibration"]).arg(&cal));
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not `tip-sim-0001`"));
}

/// A recording from `gelstereo simulate` (fast renderer), made once per name.
fn simulated(name: &str, args: &[&str]) -> PathBuf {
    let dir = tmp(name);
    if !dir.join("manifest.json").exists() {
        let out = run(bin()
            .args(["simulate", "--fast", "--force", "--out"])
            .arg(&dir)
            .args(args));
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    dir
}

/// A copy of a recording to break.
fn copy_recording(from: &std::path::Path, name: &str) -> PathBuf {
    let to = tmp(name);
    let _ = std::fs::remove_dir_all(&to);
    for sub in ["", "frames", "truth"] {
        let dir = from.join(sub);
        std::fs::create_dir_all(to.join(sub)).unwrap();
        for e in std::fs::read_dir(&dir).unwrap() {
            let e = e.unwrap();
            if e.file_type().unwrap().is_file() {
                std::fs::copy(e.path(), to.join(sub).join(e.file_name())).unwrap();
            }
        }
    }
    to
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Output to a pipe whose reader is already gone, as `... | head` after head has exited.
fn closed_pipe() -> std::fs::File {
    use std::os::fd::FromRawFd;
    let mut fds = [0; 2];
    // SAFETY: pipe() fills in two new descriptors, each then owned by exactly one File.
    assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
    let (reader, writer) = unsafe {
        (
            std::fs::File::from_raw_fd(fds[0]),
            std::fs::File::from_raw_fd(fds[1]),
        )
    };
    drop(reader);
    writer
}

fn killed_by_sigpipe(status: std::process::ExitStatus) -> bool {
    use std::os::unix::process::ExitStatusExt;
    status.signal() == Some(13)
}

#[test]
fn a_closed_pipe_ends_the_tools_quietly_like_a_unix_filter() {
    // `reconstruct ... | head -1`: more output than a pipe holds, the reader gone after a line.
    let pixels = tmp("many-pixels.csv");
    let mut text = String::from("ul,vl,ur,vr\n");
    for k in 0..40_000 {
        text += &format!("{},200,250,200\n", 300.0 + (k % 50) as f64 * 0.1);
    }
    std::fs::write(&pixels, text).unwrap();
    let mut child = bin()
        .args(["reconstruct", "-c", "tip"])
        .arg(&pixels)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(child.stdout.take().unwrap()),
        &mut first,
    )
    .unwrap();
    assert_eq!(first, "x,y,z,gap\n");
    let out = child.wait_with_output().unwrap();
    assert!(
        killed_by_sigpipe(out.status) && out.stderr.is_empty(),
        "{:?}: {}",
        out.status,
        stderr(&out)
    );
    // `... 2>&1 | head` with both streams closed, for tools that print to either.
    let air = simulated("pipe-air", &["--scene", "air", "--frames", "3"]);
    let cal = tmp("pipe-cal");
    let cases: Vec<Vec<std::ffi::OsString>> = vec![
        vec!["info".into(), "-c".into(), "palm2".into()],
        vec![
            "calibrate".into(),
            "stereo".into(),
            "--out".into(),
            cal.into_os_string(),
            air.clone().into_os_string(),
        ],
        vec!["detect".into(), air.into_os_string()],
    ];
    for args in cases {
        let w = closed_pipe();
        let status = bin()
            .args(&args)
            .stdout(w.try_clone().unwrap())
            .stderr(w)
            .status()
            .unwrap();
        assert!(
            killed_by_sigpipe(status),
            "{args:?}: {status:?}, not SIGPIPE"
        );
    }
}

#[test]
fn detect_exits_2_for_corrupt_frames_truth_and_a_wrong_configuration() {
    let rest = simulated("detect-rest", &["--scene", "rest", "--frames", "3"]);
    let good = run(bin().arg("detect").arg(&rest));
    assert!(good.status.success(), "{}", stderr(&good));
    type Breaker = fn(&std::path::Path);
    let cases: [(&str, Breaker, &str); 5] = [
        (
            "truncated",
            |d| {
                let f = d.join("frames/000001_left.png");
                let bytes = std::fs::read(&f).unwrap();
                std::fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
            },
            "frame 1",
        ),
        (
            "random",
            |d| {
                let mut rng = gelstereo::geometry::math::Rng::new(5);
                let bytes: Vec<u8> = (0..4096).map(|_| (rng.uniform() * 256.0) as u8).collect();
                std::fs::write(d.join("frames/000002_right.png"), bytes).unwrap();
            },
            "frame 2",
        ),
        (
            "wrong-size",
            |d| {
                image::GrayImage::new(320, 240)
                    .save(d.join("frames/000000_left.png"))
                    .unwrap();
            },
            "frame 0",
        ),
        (
            "broken-truth",
            |d| std::fs::write(d.join("truth/000001.json"), "{\"index\": 1, \"mark").unwrap(),
            "truth of frame 1",
        ),
        ("fine", |_| {}, ""),
    ];
    for (name, breaker, want) in cases {
        let d = copy_recording(&rest, &format!("detect-{name}"));
        breaker(&d);
        let mut cmd = bin();
        cmd.arg("detect").arg(&d);
        if name == "fine" {
            // Markers found, but never identified with another design's layout.
            cmd.args(["--config", "palm1"]);
        }
        let csv = d.join("markers.csv");
        cmd.arg("-o").arg(&csv);
        let out = run(&mut cmd);
        let err = stderr(&out);
        assert_eq!(out.status.code(), Some(2), "{name}: {err}");
        if name == "truncated" {
            // The rows of the frames before the bad one are written (README), none after.
            let text = std::fs::read_to_string(&csv).unwrap();
            let frames: Vec<&str> = text
                .lines()
                .skip(1)
                .filter_map(|l| l.split(',').next())
                .collect();
            assert!(
                !frames.is_empty() && frames.iter().all(|f| *f == "0"),
                "{text}"
            );
        }
        let want = if want.is_empty() {
            "right configuration"
        } else {
            want
        };
        assert!(err.contains(want), "{name}: {err}");
        assert!(!err.contains("panicked"), "{name}: {err}");
    }
    // A lost truth file is named, not silently left out of the comparison.
    let d = copy_recording(&rest, "detect-no-truth");
    std::fs::remove_file(d.join("truth/000002.json")).unwrap();
    let out = run(bin().arg("detect").arg(&d));
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("frame 2") && err.contains("left out of the truth comparison"),
        "{err}"
    );
    // A recording of a scene without markers is named as the wrong kind of recording, not as
    // the wrong configuration.
    let probe = simulated(
        "detect-probe",
        &["--config", "tip", "--scene", "probe", "--frames", "2"],
    );
    let out = run(bin()
        .arg("detect")
        .arg(&probe)
        .arg("-o")
        .arg(tmp("probe.csv")));
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(2), "{err}");
    let error = err.lines().find(|l| l.starts_with("error:")).unwrap_or("");
    assert!(
        error.contains("`probe` recording") && !error.contains("right configuration"),
        "{err}"
    );
}

#[test]
fn simulate_refuses_a_directory_that_is_not_a_recording_without_force() {
    let dir = tmp("user-files");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("notes.txt"), "mine").unwrap();
    let args = [
        "simulate", "--fast", "--scene", "rest", "--frames", "1", "--out",
    ];
    let out = run(bin().args(args).arg(&dir));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("not empty"), "{}", stderr(&out));
    assert!(!dir.join("manifest.json").exists() && !dir.join("frames").exists());
    let out = run(bin().args(args).arg(&dir).arg("--force"));
    assert!(out.status.success(), "{}", stderr(&out));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(said.starts_with("wrote 1 frame of scene rest"), "{said}");
    assert_eq!(
        std::fs::read_to_string(dir.join("notes.txt")).unwrap(),
        "mine"
    );
    // A folder that cannot be created is a failure while working, exit 1 as for every tool.
    let out = run(bin().args(args).arg(dir.join("notes.txt/rec")));
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    assert!(stderr(&out).contains("notes.txt"), "{}", stderr(&out));
}

#[test]
fn the_default_rest_recording_is_enough_for_the_daemons_start_up() {
    let daemon: toml::Value =
        toml::from_str(&std::fs::read_to_string("config/daemon.toml").unwrap()).unwrap();
    let need = daemon["startup"]["rest_frames"].as_integer().unwrap() as usize;
    let have = gelstereo::sim::Scene::Rest.default_frames().unwrap();
    assert!(
        have >= 3 * need,
        "rest default {have} frames, start-up takes {need}"
    );
    let help = run(bin().args(["simulate", "--help"]));
    assert!(String::from_utf8_lossy(&help.stdout).contains(&format!("rest {have}")));
}

#[test]
fn calibrate_stereo_explains_a_transposed_board_and_its_report_is_not_a_calibration() {
    let air = simulated(
        "air",
        &["--config", "palm2", "--scene", "air", "--frames", "8"],
    );
    let out_dir = tmp("air-cal");
    let out = run(bin()
        .args(["calibrate", "stereo", "--board", "7x9x2", "--out"])
        .arg(&out_dir)
        .arg(&air));
    let (said, err) = (String::from_utf8_lossy(&out.stdout), stderr(&out));
    assert!(out.status.success(), "{err}");
    assert!(err.contains("columns and rows swapped"), "{err}");
    // The corners are compared with the truth turned a quarter, so the error is sub-pixel.
    let rms: f64 = said
        .split("corner RMS error ")
        .nth(1)
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no corner error in\n{said}"));
    assert!(rms < 0.5, "corner RMS {rms} px\n{said}");
    // The report is not a calibration file: the error says which file to use instead.
    let out = run(bin()
        .args(["info", "-c", "palm2", "--calibration"])
        .arg(out_dir.join("calibration.json")));
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("stereo.yaml"), "{}", stderr(&out));
    // An optional --board is not shown as required in the usage of an error.
    let out = run(bin()
        .args(["calibrate", "stereo", "--board", "7x9x2"])
        .arg(&air));
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("Usage: gelstereo calibrate stereo [OPTIONS] --out <DIR>"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn calibrate_stereo_defaults_to_the_board_the_recording_was_made_with() {
    // The Tip's air scene draws its in-air board (11 x 8 inner corners), not the 7 x 5 one
    // pressed into its gel; without --board the calibration finds the one in the images.
    let air = simulated(
        "tip-air",
        &["--config", "tip", "--scene", "air", "--frames", "6"],
    );
    let out = run(bin()
        .args(["calibrate", "stereo", "--out"])
        .arg(tmp("tip-air-cal"))
        .arg(&air));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        said.contains("board 11x8x1.5") && said.contains("corners in both images of 6"),
        "{said}"
    );
    let out = run(bin().args(["info", "-c", "tip"]));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(
        said.contains(
            "8 x 6 squares of 1.5 mm pressed into the gel, 12 x 9 squares of 1.5 mm in air"
        ),
        "{said}"
    );
}

#[test]
fn info_prints_a_built_in_configuration_that_loads_as_a_file() {
    let out = run(bin().args(["info", "--config", "palm2", "--toml"]));
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8(out.stdout).unwrap();
    assert_eq!(text, std::fs::read_to_string("config/palm2.toml").unwrap());
    let file = tmp("my-sensor.toml");
    std::fs::write(&file, text).unwrap();
    let out = run(bin().args(["info", "--config"]).arg(&file));
    assert!(out.status.success(), "{}", stderr(&out));
}

#[test]
fn every_method_of_a_full_evaluation_gets_its_own_colour() {
    let names: Vec<String> = (0..12).map(|k| format!("method{k}")).collect();
    let data = vec![vec![vec![0.1, 0.2, 0.3]; names.len()]];
    let svg = gelstereo::eval::svg::box_plot("t", &["g".to_string()], &names, &data);
    let fills: std::collections::BTreeSet<&str> = svg
        .split("fill=\"")
        .skip(1)
        .filter_map(|s| s.split('"').next())
        // Method colours are #RRGGBB; the caption's grey is a short #RGB.
        .filter(|c| c.starts_with('#') && c.len() == 7)
        .collect();
    assert_eq!(fills.len(), names.len(), "{fills:?}");
}

#[test]
fn another_sensors_configuration_is_named_in_a_warning() {
    // A Palm2.0 recording read with the Tip configuration: its markers may be "identified",
    // wrongly, and the results would mislead without a word.
    let rec = simulated(
        "other-sensor",
        &["--config", "palm2", "--scene", "rest", "--frames", "2"],
    );
    let out = run(bin().args(["detect", "--config", "tip"]).arg(&rec));
    let err = stderr(&out);
    assert!(
        err.contains("the recording was made with sensor `palm2-sim-0001`") && err.contains("tip"),
        "{err}"
    );
    assert!(!err.contains("RMS 0.0000 px"), "{err}");
    // Its own configuration gives no such warning.
    let own = run(bin().args(["detect", "--config", "palm2"]).arg(&rec));
    assert!(
        !stderr(&own).contains("was made with sensor"),
        "{}",
        stderr(&own)
    );
}

#[test]
fn calibrate_mbsc_near_a_file_takes_that_floor_of_an_ambiguous_fit() {
    use gelstereo::calibration::CalibrationFile;
    // Behind Palm2.0's flat plate the rest markers fit two (mu1, mu2) pairs equally well.
    let rest = simulated(
        "near-rest",
        &[
            "--config",
            "palm2",
            "--scene",
            "rest",
            "--frames",
            "8",
            "--perturb",
            "--seed",
            "1",
        ],
    );
    let first = tmp("near-first.json");
    let out = run(bin()
        .args(["calibrate", "mbsc", "--out"])
        .arg(&first)
        .arg(&rest));
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        text.contains("another solution fits the data as well"),
        "{text}"
    );
    let a = CalibrationFile::read(&first).unwrap();
    let mu1 = a.parameters.iter().find(|p| p.name == "mu1").unwrap();
    let (best, other) = (mu1.value, mu1.alternatives[0]);
    // A reference at the other floor (an earlier UMMR, say) picks it...
    let mut reference = a.clone();
    for p in &reference.parameters {
        reference.values.set(&p.name, p.alternatives[0]);
    }
    let near = tmp("near-reference.json");
    reference.write_atomic(&near).unwrap();
    let second = tmp("near-second.json");
    let out = run(bin()
        .args(["calibrate", "mbsc", "--near"])
        .arg(&near)
        .arg("--out")
        .arg(&second)
        .arg(&rest));
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("took the solution nearest"),
        "{}",
        stderr(&out)
    );
    let b = CalibrationFile::read(&second).unwrap();
    let got = b.values.get("mu1").unwrap();
    assert!((got - other).abs() < 1e-6, "{got} vs {other} (best {best})");
    // ...keeping the best fit as the other solution.
    let mu1 = b.parameters.iter().find(|p| p.name == "mu1").unwrap();
    assert!((mu1.alternatives[0] - best).abs() < 1e-6);
    // A missing reference is a usage error, before any calibration.
    let out = run(bin()
        .args(["calibrate", "mbsc", "--near", "/nonexistent/calib.json"])
        .arg(&rest));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("/nonexistent/calib.json"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn run_names_another_sensors_recording_in_a_warning() {
    let rec = simulated(
        "other-sensor-run",
        &["--config", "palm2", "--scene", "rest", "--frames", "2"],
    );
    let out = run(bin()
        .args([
            "run",
            "--no-ros",
            "--fast",
            "--sensor",
            "tip",
            "--calibration",
        ])
        .arg(tmp("other-sensor-run.json"))
        .args(["--source", "replay"])
        .arg(&rec));
    let err = stderr(&out);
    assert!(
        err.contains("the recording was made with sensor `palm2-sim-0001`") && err.contains("tip"),
        "{err}"
    );
}

#[test]
fn run_refuses_to_replace_another_sensors_calibration_file() {
    use gelstereo::calibration::CalibrationFile;
    use gelstereo::config::SensorConfig;
    let palm2 = SensorConfig::builtin("palm2").unwrap();
    let path = tmp("other-sensor-calib.json");
    let _ = std::fs::remove_file(&path);
    CalibrationFile::new(&palm2.id, "mbsc", palm2.values.clone())
        .write_atomic(&path)
        .unwrap();
    let before = std::fs::read(&path).unwrap();
    // The embedded default is the simulated Tip.
    let out = run(bin().args(["run", "--no-ros", "--calibration"]).arg(&path));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains(&format!("is for sensor `{}`", palm2.id)),
        "{}",
        stderr(&out)
    );
    assert_eq!(
        std::fs::read(&path).unwrap(),
        before,
        "the file was touched"
    );
}

#[test]
fn project_says_how_many_points_have_no_image() {
    let input = tmp("project-unseen.csv");
    // One point in the gel, one far outside either camera's view.
    std::fs::write(&input, "x,y,z\n4,0,25\n500,0,25\n").unwrap();
    let out = run(bin().args(["project", "--config", "tip"]).arg(&input));
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 3, "{text}");
    assert!(!lines[1].starts_with(','), "{text}");
    assert_eq!(lines[2], ",,,", "{text}");
    assert!(
        stderr(&out).contains("1 of 2 points have no image"),
        "{}",
        stderr(&out)
    );
}

/// A reference calibration (boards and many rest frames, here the recording's truth with the
/// deviations such a calibration reports) anchors `calibrate mbsc --anchor` and the daemon's
/// start-up; a missing or unusable one is a usage error before anything runs.
#[test]
fn a_reference_calibration_anchors_the_self_calibration() {
    use gelstereo::calibration::CalibrationFile;
    use gelstereo::recording::Recording;
    let rest = simulated(
        "anchor-rest",
        &[
            "--config",
            "tip",
            "--scene",
            "rest",
            "--frames",
            "12",
            "--perturb",
            "--seed",
            "2",
        ],
    );
    let rec = Recording::open(&rest).unwrap();
    let cfg = rec.config();
    let truth = rec.true_values().unwrap().clone();
    let std: Vec<f64> = cfg
        .parameterisation
        .names()
        .map(|n| if n.starts_with("mu") { 0.003 } else { 0.002 })
        .collect();
    let reference = CalibrationFile::new(&cfg.id, "ummr+mbsc", truth.clone())
        .with_parameters(&cfg.parameterisation, Some(&std));
    let path = tmp("anchor-reference.json");
    reference.write_atomic(&path).unwrap();

    let out_file = tmp("anchor-mbsc.json");
    let out = run(bin()
        .args(["calibrate", "mbsc", "--anchor"])
        .arg(&path)
        .arg("--out")
        .arg(&out_file)
        .arg(&rest));
    assert!(out.status.success(), "{}", stderr(&out));
    let got = CalibrationFile::read(&out_file).unwrap();
    for (n, s) in cfg.parameterisation.names().zip(&std) {
        let e = got.values.get(n).unwrap() - truth.get(n).unwrap();
        assert!(e.abs() < 3.0 * s, "{n}: {e}");
    }
    let out = run(bin()
        .args(["calibrate", "mbsc", "--method", "paper", "--anchor"])
        .arg(&path)
        .arg(&rest));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));

    let daemon = tmp("anchor-daemon.json");
    let _ = std::fs::remove_file(&daemon);
    let anchored_run = || {
        run(bin()
            .args(["run", "--no-ros", "--fast", "--reference"])
            .arg(&path)
            .arg("--calibration")
            .arg(&daemon)
            .args(["--source", "replay"])
            .arg(&rest))
    };
    let out = anchored_run();
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("anchored to the reference calibration"),
        "{err}"
    );
    // The reference is read only: the daemon saves to its own calibration file.
    assert_eq!(CalibrationFile::read(&path).unwrap().method, "ummr+mbsc");
    let saved = CalibrationFile::read(&daemon).unwrap();
    for (n, s) in cfg.parameterisation.names().zip(&std) {
        let e = saved.values.get(n).unwrap() - truth.get(n).unwrap();
        assert!(e.abs() < 3.0 * s, "daemon {n}: {e}");
    }
    // Run again: the daemon's file is replaced, and the log says so and where the old one went.
    let out = anchored_run();
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("the file it replaces kept as") && err.contains("anchor-daemon.json.prev"),
        "{err}"
    );
    assert!(daemon.with_extension("json.prev").exists());
    // A file there that is not a calibration is kept beside, said once.
    std::fs::write(&daemon, "my notes\n").unwrap();
    let out = anchored_run();
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    let said: Vec<&str> = err.lines().filter(|l| l.contains("kept as")).collect();
    assert_eq!(said.len(), 1, "{err}");
    assert!(
        said[0].contains("was not a calibration")
            && said[0].contains("anchor-daemon.json.unreadable"),
        "{err}"
    );
    let notes = daemon.with_extension("json.unreadable");
    assert_eq!(std::fs::read_to_string(&notes).unwrap(), "my notes\n");
    // With no last good calibration to fall back to, the reference is used, not the nominal
    // values.
    let missing = tmp("anchor-no-last-good.json");
    let _ = std::fs::remove_file(&missing);
    let toml = tmp("anchor-daemon.toml");
    std::fs::write(
        &toml,
        format!(
            "calibration_file = {:?}\n[startup]\ncalibration = \"last_good\"\nreference = {:?}\n",
            missing.display().to_string(),
            path.display().to_string()
        ),
    )
    .unwrap();
    let out = run(bin()
        .args(["run", "--no-ros", "--fast", "--config"])
        .arg(&toml)
        .args(["--source", "replay"])
        .arg(&rest));
    let err = stderr(&out);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("using the reference calibration") && !err.contains("NOMINAL"),
        "{err}"
    );
    // The reference as the daemon's own file would be overwritten: refused, untouched.
    let before = std::fs::read(&path).unwrap();
    let out = run(bin()
        .args(["run", "--no-ros", "--fast", "--reference"])
        .arg(&path)
        .arg("--calibration")
        .arg(&path)
        .args(["--source", "replay"])
        .arg(&rest));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("also the daemon's calibration file"));
    assert_eq!(std::fs::read(&path).unwrap(), before);
    // A reference from other bounds (a value outside this configuration's) is refused.
    let mut outside = reference.clone();
    outside.parameters[0].value = 1.9;
    let bad = tmp("anchor-outside.json");
    outside.write_atomic(&bad).unwrap();
    let out = run(bin()
        .args(["calibrate", "mbsc", "--anchor"])
        .arg(&bad)
        .arg(&rest));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("outside the configuration's bounds"));
    let out = run(bin()
        .args(["calibrate", "mbsc", "--frames", "0"])
        .arg(&rest));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    let out = run(bin().args(["run", "--no-ros", "--reference", "/nonexistent/ref.json"]));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("startup.reference")
            && stderr(&out).contains("/nonexistent/ref.json"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn calibrations_refuse_recordings_of_the_wrong_scene() {
    let rest = simulated(
        "ummr-scene-rest",
        &["--config", "tip", "--scene", "rest", "--frames", "2"],
    );
    let board = simulated(
        "ummr-scene-board",
        &[
            "--config",
            "tip",
            "--scene",
            "checkerboard",
            "--frames",
            "1",
        ],
    );
    let out = run(bin().args(["calibrate", "ummr"]).arg(&rest));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("needs a \"checkerboard\" recording"),
        "{}",
        stderr(&out)
    );
    // The rest recording is checked too, before the boards are detected.
    let out = run(bin()
        .args(["calibrate", "ummr", "--rest"])
        .arg(&board)
        .arg(&board));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("needs a \"rest\" recording"),
        "{}",
        stderr(&out)
    );
    let out = run(bin().args(["calibrate", "mbsc"]).arg(&board));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("needs a \"rest\" recording"),
        "{}",
        stderr(&out)
    );
    // Stereo calibration needs boards: a rest recording is refused before any detection.
    let out = run(bin()
        .args(["calibrate", "stereo", "--out"])
        .arg(tmp("stereo-of-rest"))
        .arg(&rest));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("scene = \"rest\", but stereo calibration")
            && stderr(&out).contains("needs a \"air\" or \"checkerboard\" recording")
            && !stderr(&out).contains("--force"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn convert_names_a_directory_that_is_not_a_harness_run() {
    let dir = tmp("not-a-harness-run");
    std::fs::create_dir_all(&dir).unwrap();
    for (input, want) in [
        (dir.clone(), "not-a-harness-run: not a run of the harness"),
        (dir.join("nothere"), "nothere: no such file or directory"),
    ] {
        let out = run(bin()
            .arg("convert")
            .arg(&input)
            .arg("-o")
            .arg(tmp("not-a-harness-run.rec")));
        assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
        assert!(stderr(&out).contains(want), "{}", stderr(&out));
    }
}

#[test]
fn convert_refuses_to_replace_a_recording_without_force() {
    let out_dir = tmp("convert-existing.rec");
    std::fs::create_dir_all(&out_dir).unwrap();
    std::fs::write(out_dir.join("manifest.json"), "{}").unwrap();
    let input = tmp("convert-existing-input");
    std::fs::create_dir_all(&input).unwrap();
    let out = run(bin().arg("convert").arg(&input).arg("-o").arg(&out_dir));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("already holds a recording (use --force"),
        "{}",
        stderr(&out)
    );
    assert_eq!(
        std::fs::read_to_string(out_dir.join("manifest.json")).unwrap(),
        "{}"
    );
}

#[test]
fn convert_refuses_to_replace_a_configuration_without_force() {
    // The configuration is checked before anything is converted: a user's edits are theirs.
    let cfg = tmp("convert-existing.toml");
    std::fs::write(&cfg, "# edited by hand\n").unwrap();
    let input = tmp("convert-existing-cfg-input");
    std::fs::create_dir_all(&input).unwrap();
    let out = run(bin()
        .arg("convert")
        .arg(&input)
        .arg("-o")
        .arg(tmp("convert-existing-cfg.rec"))
        .arg("--config-out")
        .arg(&cfg));
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("--config-out") && stderr(&out).contains("exists (use --force"),
        "{}",
        stderr(&out)
    );
    assert_eq!(std::fs::read_to_string(&cfg).unwrap(), "# edited by hand\n");
}

#[test]
fn run_names_its_sensor_argument_in_the_sensors_errors() {
    let out = run(bin().args(["run", "--no-ros", "--sensor", "tipp"]));
    let e = stderr(&out);
    assert_eq!(out.status.code(), Some(2), "{e}");
    assert!(
        e.contains("--sensor: `tipp` is neither a built-in sensor") && !e.contains("<embedded"),
        "{e}"
    );
}

#[test]
fn run_refuses_a_calibration_path_that_is_a_directory_or_a_device() {
    for p in ["/dev/zero", "/tmp"] {
        let out = run(bin().args(["run", "--no-ros", "--calibration", p]));
        let e = stderr(&out);
        assert_eq!(out.status.code(), Some(2), "{p}: {e}");
        assert!(e.contains(p) && e.contains("not a regular file"), "{e}");
    }
    assert!(!std::path::Path::new("/dev/zero.unreadable").exists());
}
