//! The refractive calibration and evaluation commands as a user runs them, on small simulated
//! recordings of a perturbed Tip sensor: `calibrate mbsc` writes a calibration file (keeping the
//! last good one) that `reconstruct --calibration` uses; `calibrate ummr` too; `evaluate` prints
//! the paper's table with every method and the oracle, by depth and region, and writes the plots;
//! bad input exits with 2 and says what is wrong.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gelstereo"))
}

fn run(cmd: &mut Command) -> Output {
    cmd.output().expect("run gelstereo")
}

fn ok(out: &Output) -> String {
    assert!(
        out.status.success(),
        "exit {:?}\nstdout:\n{}\nstderr:\n{}",
        out.status.code(),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The recordings, simulated once: a perturbed Tip at rest, with boards, and probed.
fn recordings() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = std::env::temp_dir().join(format!("gelstereo-evaluate-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        for (scene, frames) in [("rest", "2"), ("checkerboard", "5"), ("probe", "14")] {
            simulate_tip(scene, frames, &[], &d.join(scene));
        }
        d
    })
}

/// A recording of the perturbed Tip of seed 3 (the sensor every test here evaluates), with any
/// further `simulate` flags.
fn simulate_tip(scene: &str, frames: &str, extra: &[&str], out: &Path) {
    ok(&run(bin()
        .args([
            "simulate",
            "--config",
            "tip",
            "--scene",
            scene,
            "--perturb",
            "--seed",
            "3",
            "--frames",
            frames,
            "--force",
        ])
        .args(extra)
        .arg("--out")
        .arg(out)));
}

/// MEDE of a method's row in the evaluate table.
fn mede(table: &str, method: &str) -> f64 {
    let row = table
        .lines()
        .find(|l| l.split_whitespace().next() == Some(method))
        .unwrap_or_else(|| panic!("no row {method} in\n{table}"));
    row.split_whitespace().nth(4).unwrap().parse().unwrap()
}

fn truth_pairs(dir: &Path) -> Vec<([f64; 4], [f64; 3])> {
    let mut out = Vec::new();
    for i in 0..14 {
        let t: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.join(format!("truth/{i:06}.json"))).unwrap(),
        )
        .unwrap();
        let p = &t["probe"];
        let f = |v: &serde_json::Value, k: usize| v[k].as_f64().unwrap();
        out.push((
            [
                f(&p["left"], 0),
                f(&p["left"], 1),
                f(&p["right"], 0),
                f(&p["right"], 1),
            ],
            [
                f(&p["position"], 0),
                f(&p["position"], 1),
                f(&p["position"], 2),
            ],
        ));
    }
    out
}

/// A fit that does not describe the markers (here: another sensor's configuration) is not
/// written, as the daemon's gate would not use it; `--no-gate` writes it anyway.
#[test]
fn calibrate_mbsc_does_not_write_a_fit_the_gate_refuses() {
    let d = recordings();
    let cal = d.join("other-sensor.json");
    let _ = std::fs::remove_file(&cal);
    let mbsc = |extra: &[&str]| {
        run(bin()
            .args(["calibrate", "mbsc", "--config", "palm2"])
            .args(extra)
            .arg(d.join("rest"))
            .arg("--out")
            .arg(&cal))
    };
    let out = mbsc(&[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("not written")
            && err.contains("--no-gate")
            && err.contains("other-sensor.json"),
        "{err}"
    );
    assert!(!cal.exists(), "a refused calibration is not written");
    let out = mbsc(&["--no-gate"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("written anyway (--no-gate)"), "{err}");
    assert!(cal.exists());
    // The paper's method is not judged, so the flag would do nothing there: refused by name.
    let out = mbsc(&["--no-gate", "--method", "paper"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("--no-gate needs --method ours"), "{err}");
}

#[test]
fn calibrate_mbsc_writes_a_file_that_reconstruct_uses() {
    let d = recordings();
    let cal = d.join("mbsc.json");
    let _ = std::fs::remove_file(&cal);
    for _ in 0..2 {
        let table = ok(&run(bin()
            .args(["calibrate", "mbsc", "--config", "tip"])
            .arg(d.join("rest"))
            .arg("--out")
            .arg(&cal)));
        for p in ["mu1", "mu2", "d_xy", "z_x", "z_y", "reprojection_rms_px"] {
            assert!(table.contains(p), "{p} missing from\n{table}");
        }
        assert!(table.contains("std") && table.contains("lower"));
    }
    assert!(
        d.join("mbsc.json.prev").exists(),
        "the last good file is kept"
    );
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    assert_eq!(file["method"], "mbsc");
    // The design's five, then the layout's placement behind a flat plate (free by default).
    let names: Vec<&str> = file["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names[..5],
        ["mu1", "mu2", "d_xy", "z_x", "z_y"],
        "{names:?}"
    );
    assert!(
        names[5..].iter().all(|n| n.starts_with("layout_")),
        "{names:?}"
    );
    assert!(
        file["predicted_error"]["calibration_mm"].as_f64().unwrap() > 0.0,
        "{file}"
    );
    // A deviation is a positive number, or null where the data does not determine the parameter.
    for p in file["parameters"].as_array().unwrap() {
        assert!(
            p["std"].is_null() || p["std"].as_f64().unwrap() > 0.0,
            "{p}"
        );
    }
    assert!(file["parameters"][3]["std"].as_f64().unwrap() < 1e-3);

    // `evaluate --calibration NAME=FILE` checks the file's own claims too: its predicted error
    // and the MEDE its covariance predicts on the probe, beside the measured one.
    let json = d.join("evaluate-file.json");
    ok(&run(bin()
        .args(["evaluate", "--config", "tip", "--calibration"])
        .arg(format!("mine={}", cal.display()))
        .arg("--json")
        .arg(&json)
        .arg(d.join("probe"))));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let mine = report["calibrations"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == "mine")
        .unwrap_or_else(|| panic!("{report}"));
    assert_eq!(
        mine["predicted_mm"].as_f64(),
        file["predicted_error"]["calibration_mm"].as_f64(),
        "{mine}"
    );
    let (pred, meas) = (
        mine["predicted_mede_mm"].as_f64().unwrap(),
        mine["mede_mm"].as_f64().unwrap(),
    );
    assert!(pred > 0.0 && meas > 0.0, "{mine}");
    assert!(mine["worst_z"].as_f64().unwrap().abs() < 10.0, "{mine}");
    // A report's missing folders are created; one under a regular file cannot be: exit 1.
    let nested = d.join("reports/of/today.json");
    ok(&run(bin()
        .args(["evaluate", "--config", "tip", "--json"])
        .arg(&nested)
        .arg(d.join("probe"))));
    assert!(nested.exists());
    let out = run(bin()
        .args(["evaluate", "--config", "tip", "--json"])
        .arg(json.join("x.json"))
        .arg(d.join("probe")));
    assert_eq!(
        out.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    // Exact probe pixels through the calibrated and the nominal model.
    let pairs = truth_pairs(&d.join("probe"));
    let csv = d.join("probe-pixels.csv");
    let text: String = pairs
        .iter()
        .map(|(p, _)| format!("{},{},{},{}\n", p[0], p[1], p[2], p[3]))
        .collect();
    std::fs::write(&csv, text).unwrap();
    let err = |out: String| -> f64 {
        let rows: Vec<Vec<f64>> = out
            .lines()
            .skip(1)
            .map(|l| l.split(',').map(|f| f.parse().unwrap()).collect())
            .collect();
        rows.iter()
            .zip(&pairs)
            .map(|(r, (_, t))| {
                ((r[0] - t[0]).powi(2) + (r[1] - t[1]).powi(2) + (r[2] - t[2]).powi(2)).sqrt()
            })
            .sum::<f64>()
            / rows.len() as f64
    };
    let calibrated = err(ok(&run(bin()
        .args(["reconstruct", "--config", "tip", "--calibration"])
        .arg(&cal)
        .arg(&csv))));
    let nominal = err(ok(&run(bin()
        .args(["reconstruct", "--config", "tip"])
        .arg(&csv))));
    assert!(
        calibrated < 0.1 && calibrated * 3.0 < nominal,
        "calibrated {calibrated} mm, nominal {nominal} mm"
    );
}

#[test]
fn evaluate_prints_the_table_for_every_method_and_writes_plots() {
    let d = recordings();
    let plots = d.join("plots");
    let out = ok(&run(bin()
        .args(["evaluate", "--config", "tip"])
        .arg(d.join("probe"))
        .arg("--rest")
        .arg(d.join("rest"))
        .arg("--checkerboard")
        .arg(d.join("checkerboard"))
        .arg("--plots")
        .arg(&plots)));
    let rows = [
        "ttm",
        "cpam",
        "ummr",
        "ummr-f1",
        "ummr-f2",
        "mbsc-paper",
        "mbsc",
        "ummr+mbsc",
        "oracle",
        "nominal",
    ];
    let m: Vec<f64> = rows.iter().map(|r| mede(&out, r)).collect();
    assert!(m[9] > m[6], "nominal {} vs our MBSC {}", m[9], m[6]);
    eprintln!("{out}");
    let (ttm, ours, oracle) = (m[0], m[6], m[8]);
    assert!(ttm >= 5.0 * ours, "TTM {ttm} vs our MBSC {ours}");
    assert!(m[1] >= 5.0 * ours, "CPAM {} vs our MBSC {ours}", m[1]);
    assert!(ours <= 3.0 * oracle, "our MBSC {ours} vs oracle {oracle}");
    assert!(out.contains("by depth") && out.contains("by radial region"));
    assert!(out.contains("outer") && out.contains("3.00"));
    for f in [
        "error_by_depth.svg",
        "error_by_region.svg",
        "points_by_error.svg",
    ] {
        let s = std::fs::read_to_string(plots.join(f)).unwrap();
        assert!(s.starts_with("<svg") && s.contains("oracle"), "{f}");
    }
}

#[test]
fn evaluate_skips_rows_without_inputs_and_rejects_bad_input() {
    let d = recordings();
    let out = ok(&run(bin()
        .args(["evaluate", "--config", "tip"])
        .arg(d.join("probe"))));
    assert!(out.contains("note: cpam, ummr") && out.contains("no --checkerboard"));
    assert!(mede(&out, "ttm") > 0.5 && mede(&out, "oracle") < 0.1);

    // A rest recording has no probe truth.
    let bad = run(bin()
        .args(["evaluate", "--config", "tip"])
        .arg(d.join("rest")));
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("probe truth"));
    let bad = run(bin()
        .args(["evaluate", "--config", "tip", "--calibration", "nofile"])
        .arg(d.join("probe")));
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("NAME=FILE"));
    // A name of one of the evaluation's own rows would make two rows of that name.
    let bad = run(bin()
        .args([
            "evaluate",
            "--config",
            "tip",
            "--calibration",
            "ummr=x.json",
        ])
        .arg(d.join("probe")));
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("own rows"));
    let bad = run(bin()
        .args(["calibrate", "mbsc", "--method", "best"])
        .arg(d.join("rest")));
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--method"));
    // A board-less scene gives no board views.
    let bad = run(bin()
        .args(["calibrate", "ummr", "--config", "tip"])
        .arg(d.join("rest"))
        .arg("--out")
        .arg(d.join("never.json")));
    assert_eq!(bad.status.code(), Some(2));
    assert!(!d.join("never.json").exists());
}

#[test]
fn calibrate_ummr_on_the_contact_plane_writes_a_file() {
    let d = recordings();
    let cal = d.join("ummr.json");
    // The scene's boards are pressed in at a tilt: holding them to the contact plane is refused.
    let out = run(bin()
        .args(["calibrate", "ummr", "--config", "tip", "--on-contact"])
        .arg(d.join("checkerboard"))
        .arg("--out")
        .arg(&cal));
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--board-tilt 0"), "{err}");
    assert!(!cal.exists());
    // Boards laid flat on the contact.
    let flat = d.join("checkerboard-flat");
    simulate_tip("checkerboard", "5", &["--board-tilt", "0"], &flat);
    let table = ok(&run(bin()
        .args(["calibrate", "ummr", "--config", "tip", "--on-contact"])
        .arg(&flat)
        .arg("--out")
        .arg(&cal)));
    assert!(table.contains("contact_plane_mean_distance_mm"), "{table}");
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cal).unwrap()).unwrap();
    assert_eq!(file["method"], "ummr");
    assert_eq!(file["sensor_id"], "tip-sim-0001");
}
