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
    assert!(String::from_utf8_lossy(&out.stderr).contains("bad.csv:2: expected 4 columns"));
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
