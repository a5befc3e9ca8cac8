//! The daemon's start-up on simulated recordings as a user runs them: a press recording without
//! a rest lead-in is not calibrated on (the run says why and exits 1), one with the default
//! lead-in calibrates; `calibrate mbsc` refuses a press recording unless --force; a bad `sensor`
//! is one line; the health line's residual for nominal values.

use gelstereo::pipeline::log::residual_text;
use gelstereo::pipeline::output::{CalibrationSource, CalibrationStatus};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::SystemTime;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gelstereo"))
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gelstereo-startup-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn err(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A simulated tip press recording of `frames` frames with `lead_in` (None: the default).
fn press(name: &str, frames: usize, lead_in: Option<&str>) -> PathBuf {
    let out = tmp(name);
    let mut c = bin();
    c.args([
        "simulate", "--config", "tip", "--scene", "press", "--fast", "--force",
    ])
    .args(["--frames", &frames.to_string()]);
    if let Some(l) = lead_in {
        c.args(["--lead-in", l]);
    }
    let o = c.arg("--out").arg(&out).output().unwrap();
    assert!(o.status.success(), "simulate: {}", err(&o));
    out
}

fn replay(rec: &Path, cal: &Path) -> Output {
    bin()
        .args([
            "run",
            "--no-ros",
            "--source",
            "replay",
            "--fast",
            "--calibration",
        ])
        .arg(cal)
        .arg(rec)
        .output()
        .unwrap()
}

#[test]
fn a_press_without_lead_in_is_not_calibrated_on_and_the_run_exits_1() {
    let rec = press("press-no-lead-in", 24, Some("0"));
    let cal = tmp("no-lead-in-cal.json");
    let _ = std::fs::remove_file(&cal);
    let o = replay(&rec, &cal);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("gel appears to be in contact at start-up"),
        "{e}"
    );
    assert!(e.contains("no point cloud was published"), "{e}");
    assert!(!cal.exists(), "a touched gel was calibrated on: {e}");
}

#[test]
fn a_press_with_the_default_lead_in_calibrates_and_publishes() {
    // 0.5 s at 30 fps: 15 rest frames, more than the 10 the start-up averages.
    let rec = press("press-lead-in", 30, None);
    let cal = tmp("lead-in-cal.json");
    let _ = std::fs::remove_file(&cal);
    let o = replay(&rec, &cal);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(0), "{e}");
    assert!(!e.contains("in contact at start-up"), "{e}");
    assert!(e.contains("30 frames captured"), "{e}");
    assert!(cal.exists(), "no calibration saved: {e}");
}

/// Issue 14, bug 2: markers near BioTip's rim that a candidate geometry cannot project were
/// counted in the reported reprojection RMS as 10 px penalties (0.75 px), so the gate fell back
/// to the nominal values. The start-up must calibrate, save the file with its predicted error,
/// and say so.
#[test]
fn the_biotip_start_up_calibrates_fresh() {
    let rec = tmp("biotip-rest");
    let o = bin()
        .args([
            "simulate", "--config", "biotip", "--scene", "rest", "--frames", "14", "--seed", "1",
            "--fast", "--force", "--out",
        ])
        .arg(&rec)
        .output()
        .unwrap();
    assert!(o.status.success(), "simulate: {}", err(&o));
    let cal = tmp("biotip-cal.json");
    let _ = std::fs::remove_file(&cal);
    let o = bin()
        .args([
            "run", "--no-ros", "--source", "replay", "--fast", "--sensor", "biotip",
        ])
        .arg("--calibration")
        .arg(&cal)
        .arg(&rec)
        .output()
        .unwrap();
    let e = err(&o);
    assert_eq!(o.status.code(), Some(0), "{e}");
    assert!(e.contains("self-calibration passed the gate"), "{e}");
    assert!(!e.contains("NOMINAL"), "{e}");
    let f: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cal).expect("calibration saved")).unwrap();
    let rms = f["residuals"]["reprojection_rms_px"].as_f64().unwrap();
    assert!(rms < 0.05, "reprojection RMS {rms} px: {f}");
    let predicted = f["predicted_error"]["calibration_mm"].as_f64().unwrap();
    assert!(predicted > 0.0 && predicted < 0.05, "{f}");
}

#[test]
fn calibrate_mbsc_refuses_a_press_recording_unless_forced() {
    let rec = press("press-mbsc", 12, Some("0"));
    let cal = tmp("mbsc-press.json");
    let o = bin()
        .args(["calibrate", "mbsc"])
        .arg(&rec)
        .arg("--out")
        .arg(&cal)
        .output()
        .unwrap();
    let e = err(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(
        e.contains("scene = \"press\"") && e.contains("--force"),
        "{e}"
    );
    assert!(!cal.exists());
    let o = bin()
        .args(["calibrate", "mbsc", "--force"])
        .arg(&rec)
        .arg("--out")
        .arg(&cal)
        .output()
        .unwrap();
    let e = err(&o);
    assert_eq!(o.status.code(), Some(0), "{e}");
    assert!(e.contains("is not a rest recording (--force)"), "{e}");
    assert!(e.contains("markers moved more than"), "{e}");
}

#[test]
fn a_bad_sensor_is_one_line_naming_file_and_key() {
    let conf = tmp("bad-sensor.toml");
    std::fs::write(&conf, "sensor = \"nonesuch\"\n").unwrap();
    let o = bin().args(["run", "--config"]).arg(&conf).output().unwrap();
    let e = err(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    let lines: Vec<&str> = e.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{e}");
    assert!(
        lines[0].contains("bad-sensor.toml: sensor: `nonesuch` is neither a built-in sensor"),
        "{e}"
    );
}

#[test]
fn the_residual_of_nominal_values_reads_n_a() {
    let status = |source, residual| CalibrationStatus {
        source,
        method: "x".into(),
        residual,
        predicted_error_mm: f64::NAN,
        created: SystemTime::now(),
    };
    assert_eq!(
        residual_text(&status(CalibrationSource::Nominal, f64::NAN)),
        "n/a (nominal)"
    );
    assert_eq!(
        residual_text(&status(CalibrationSource::LastGood, f64::NAN)),
        "n/a"
    );
    assert_eq!(
        residual_text(&status(CalibrationSource::Fresh, 0.0014)),
        "0.0014 mm"
    );
}

#[test]
fn a_real_time_replay_drops_no_start_up_frame() {
    // README's rest example: 12 frames, of which the start-up needs 10; in real time the
    // pipeline is slower than 30 fps at first, and a replay can wait for it.
    let rec = tmp("rest-12");
    let o = bin()
        .args([
            "simulate", "--config", "tip", "--scene", "rest", "--frames", "12",
        ])
        .args(["--fast", "--force", "--out"])
        .arg(&rec)
        .output()
        .unwrap();
    assert!(o.status.success(), "simulate: {}", err(&o));
    let o = bin()
        .args(["run", "--no-ros", "--source", "replay", "--calibration"])
        .arg(tmp("rest-12-cal.json"))
        .arg(&rec)
        .output()
        .unwrap();
    let e = err(&o);
    assert_eq!(o.status.code(), Some(0), "{e}");
    assert!(
        e.contains("12 frames captured, 2 published, 0 dropped"),
        "{e}"
    );
    assert!(e.contains("calibration mbsc (fresh)"), "{e}");
}

#[test]
fn a_missing_replay_directory_is_blamed_on_the_command_line() {
    let o = bin()
        .args([
            "run",
            "--no-ros",
            "--source",
            "replay",
            "/nonexistent/recording",
        ])
        .output()
        .unwrap();
    let e = err(&o);
    assert_eq!(o.status.code(), Some(2), "{e}");
    assert!(
        e.contains("--source replay /nonexistent/recording: no such recording directory"),
        "{e}"
    );
    assert!(!e.contains("<embedded default>"), "{e}");
}
