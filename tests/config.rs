//! Sensor configurations: the shipped ones load and are plausible; bad values are reported with
//! file, key and reason; parameterisations map vectors to geometry and back; a custom design can
//! free any of its numbers and tie indices.

use gelstereo::config::{ConfigError, SensorConfig};
use gelstereo::geometry::Side;
use gelstereo::sensor::PaperDesign;
use std::path::Path;

fn tip_text() -> String {
    std::fs::read_to_string("config/tip.toml").unwrap()
}

/// Loads modified text and returns the error message.
fn error_of(text: &str) -> String {
    match SensorConfig::from_toml(text, Path::new("bad.toml")) {
        Ok(_) => panic!("configuration should have been rejected"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn shipped_configurations_load_with_paper_bounds_and_enough_markers() {
    for d in PaperDesign::ALL {
        let path = format!("config/{}.toml", d.name());
        let cfg = SensorConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cfg.design_kind, Some(d));
        assert_eq!(
            cfg.parameterisation,
            d.parameterisation(),
            "{path}: Table 3 bounds"
        );
        assert!(cfg
            .parameterisation
            .contains(&cfg.parameterisation.to_vector(&cfg.values)));
        assert_eq!(cfg.ummr_weights, d.ummr_weights());
        let model = cfg.model();
        let visible = cfg
            .markers_at(&cfg.values)
            .unwrap()
            .iter()
            .filter(|m| {
                model.project(Side::Left, &m.position).is_some()
                    && model.project(Side::Right, &m.position).is_some()
            })
            .count();
        assert!(
            (100..=420).contains(&visible),
            "{path}: {visible} markers visible in both"
        );
        assert!(cfg.board.is_some(), "{path}: a checkerboard for UMMR");
    }
}

#[test]
fn the_in_air_board_defaults_to_the_pressed_board_and_is_validated_with_its_key() {
    // The Tip's own: a board filling the bare cameras' view, larger than the one for its gel.
    let tip = SensorConfig::from_toml(&tip_text(), Path::new("tip.toml")).unwrap();
    let (board, air) = (tip.board.unwrap(), tip.air_board.unwrap());
    assert!(
        air.squares_x * air.squares_y > board.squares_x * board.squares_y,
        "{air:?} vs {board:?}"
    );
    // Without the key, the in-air board is the pressed one.
    let text = tip_text()
        .lines()
        .filter(|l| !l.starts_with("air_board"))
        .collect::<Vec<_>>()
        .join("\n");
    let cfg = SensorConfig::from_toml(&text, Path::new("tip.toml")).unwrap();
    assert_eq!(cfg.air_board, cfg.board);
    let bad = tip_text().replace(
        "air_board = { cols = 12, rows = 9, square = 1.5 }",
        "air_board = { cols = 12, rows = 2, square = 1.5 }",
    );
    let e = error_of(&bad);
    assert!(
        e.contains("bad.toml")
            && e.contains("calibration.air_board.rows")
            && e.contains("outside 3 to 64"),
        "{e}"
    );
    let e = error_of(&tip_text().replace(
        "air_board = { cols = 12, rows = 9, square = 1.5 }",
        "air_board = { cols = 12, rows = 9, side = 1.5 }",
    ));
    assert!(e.contains("bad.toml") && e.contains("side"), "{e}");
}

#[test]
fn an_index_below_one_is_reported_with_its_key() {
    let e = error_of(&tip_text().replace("mu2 = 1.405", "mu2 = 0.9"));
    assert!(
        e.contains("bad.toml") && e.contains("refraction.values.mu2") && e.contains("below 1"),
        "{e}"
    );
}

/// A value of the wrong type is said in words, not in the deserialiser's Rust type names.
#[test]
fn a_value_of_the_wrong_type_is_said_in_words() {
    let e = error_of(&tip_text().replacen("width = 640", "width = -640", 1));
    assert!(
        e.contains("line 15: width") && e.contains("expected a whole number from 0 to"),
        "{e}"
    );
    let e = error_of(&tip_text().replacen("fx = 452.0", "fx = \"452\"", 1));
    assert!(
        e.contains("fx") && e.contains("expected a number") && !e.contains("f64"),
        "{e}"
    );
}

#[test]
fn a_non_unit_clip_normal_is_reported() {
    let text = std::fs::read_to_string("config/palm1.toml")
        .unwrap()
        .replace(
            "shape = { type = \"sphere\", radius = 34.0, hemisphere = true }",
            "shape = { type = \"sphere\", radius = 34.0, clips = [{ normal = [0.0, 0.0, -2.0] }] }",
        );
    let e = error_of(&text);
    assert!(
        e.contains("contact.shape.clips[0].normal") && e.contains("not a unit vector"),
        "{e}"
    );
}

#[test]
fn an_unknown_surface_type_is_reported_with_its_location() {
    let e = error_of(&tip_text().replace(
        "{ type = \"plane\", offset = 2.0 }",
        "{ type = \"torus\", offset = 2.0 }",
    ));
    assert!(
        e.contains("bad.toml") && e.contains("torus") && e.contains("line"),
        "{e}"
    );
}

/// `[markers]` is read as a tagged enum, whose errors the TOML crate places at the table's
/// header: the message names the unknown key's own line.
#[test]
fn an_unknown_marker_key_is_reported_at_its_own_line() {
    let text = tip_text().replace("[markers]\n", "[markers]\nbogus_key = 3\n");
    let line = 1 + text
        .lines()
        .position(|l| l.starts_with("bogus_key"))
        .unwrap();
    let e = error_of(&text);
    assert!(
        e.contains(&format!(
            "line {line}: bogus_key: unknown field `bogus_key`"
        )),
        "{e}"
    );
}

#[test]
fn bounds_that_exclude_the_nominal_value_are_reported() {
    let text = tip_text().replace(
        "[calibration]",
        "[calibration]\nbounds = { mu1 = [1.21, 1.4], mu2 = [1.21, 1.61] }",
    );
    let e = error_of(&text);
    assert!(
        e.contains("calibration.bounds.mu1") && e.contains("exclude the nominal value"),
        "{e}"
    );
}

#[test]
fn a_missing_camera_is_reported() {
    let text = tip_text();
    let start = text.find("[cameras.right]").unwrap();
    let end = text.find("[cameras.extrinsics]").unwrap();
    let e = error_of(&format!("{}{}", &text[..start], &text[end..]));
    assert!(
        e.contains("cameras.right") && e.contains("missing camera"),
        "{e}"
    );
}

#[test]
fn several_problems_are_reported_together() {
    let text = tip_text()
        .replace("fx = 452.0", "fx = -452.0")
        .replace("z_x = -0.011", "z_x = -0.5")
        .replace("pitch = 1.0", "pitch = 0.0");
    let e = error_of(&text);
    assert!(e.contains("cameras.left.fx"), "{e}");
    assert!(e.contains("calibration.bounds.z_x"), "{e}");
    assert!(e.contains("markers.pitch"), "{e}");
    assert!(e.contains("3 invalid values"), "{e}");
}

#[test]
fn an_unreadable_file_names_the_path() {
    let e = SensorConfig::load("config/does-not-exist.toml").unwrap_err();
    assert!(matches!(e, ConfigError::Read { .. }));
    assert!(e.to_string().contains("config/does-not-exist.toml"));
}

#[test]
fn parameter_vectors_move_the_model() {
    let cfg = SensorConfig::builtin("palm1").unwrap();
    let p = &cfg.parameterisation;
    let x0 = p.to_vector(&cfg.values);
    let mut x = x0.clone();
    x[0] += 0.05; // mu1 moves two interfaces at once: the tie mu3 = mu1
    let stack = cfg.design.stack(&p.apply(&cfg.values, &x)).unwrap();
    let mus: Vec<f64> = stack.interfaces.iter().map(|i| i.mu).collect();
    assert!((mus[0] - (x0[0] + 0.05)).abs() < 1e-15 && (mus[2] - mus[0]).abs() < 1e-15);
    assert_eq!(p.to_vector(&p.apply(&cfg.values, &x)), x);
}

#[test]
fn a_custom_capsule_design_can_free_a_shape_value() {
    // A capsule fingertip (cylinder capped by a hemisphere) whose inner shell radius is a free
    // value: not one of the paper's parameter sets, declared entirely in the file.
    let text = r#"
[sensor]
name = "capsule tip"

[cameras.left]
width = 640
height = 480
fx = 300.0
fy = 300.0
cx = 320.0
cy = 240.0
[cameras.right]
width = 640
height = 480
fx = 300.0
fy = 300.0
cx = 320.0
cy = 240.0
[cameras.extrinsics]
translation = [6.0, 0.0, 0.0]

[refraction]
frame = "origin"
[refraction.values]
d_x = 3.0
d_y = 0.0
d_z = 12.0
r_shell = 8.0
mu_shell = 1.49
mu_gel = 1.40

[[refraction.surfaces]]
name = "shell inner"
medium = "mu_shell"
shape = { type = "patches", patches = [
  { type = "cylinder", radius = "r_shell", clips = [{ normal = [0.0, 0.0, 1.0], offset = 0.0 }] },
  { type = "sphere", radius = "r_shell", hemisphere = true },
] }

[[refraction.surfaces]]
name = "shell outer"
medium = "mu_gel"
shape = { type = "patches", patches = [
  { type = "cylinder", radius = 9.5, clips = [{ normal = [0.0, 0.0, 1.0], offset = 0.0 }] },
  { type = "sphere", radius = 9.5, hemisphere = true },
] }

[contact]
shape = { type = "sphere", radius = 11.5, hemisphere = true }

[markers]
layout = "dome"
pitch = 1.5
max_angle_deg = 60.0
reference_radius = 11.5
dot_radius = 0.25

[calibration]
bounds = { r_shell = [7.5, 8.5], mu_gel = [1.3, 1.5], d_z = [11.0, 13.0] }
"#;
    let cfg =
        SensorConfig::from_toml(text, Path::new("capsule.toml")).unwrap_or_else(|e| panic!("{e}"));
    let names: Vec<&str> = cfg.parameterisation.names().collect();
    assert_eq!(names, ["d_z", "mu_gel", "r_shell"]);
    let m0 = cfg.model();
    let mut v = cfg.values.clone();
    v.set("r_shell", 8.3);
    let m1 = cfg.model_at(&v).unwrap();
    let ray0 = m0.back_project(Side::Left, 200.0, 150.0).unwrap();
    let ray1 = m1.back_project(Side::Left, 200.0, 150.0).unwrap();
    assert!(
        (ray1.dir - ray0.dir).norm() > 1e-4,
        "the free radius changes the ray in the gel"
    );
    let visible = cfg
        .markers_at(&cfg.values)
        .unwrap()
        .iter()
        .filter(|m| m0.project_pair(&m.position).0.is_some())
        .count();
    assert!(visible > 50, "{visible}");
}

#[test]
fn a_contact_surface_inside_the_plate_is_rejected() {
    // Regression: this was accepted and `info` printed a NaN error with no marker in view.
    let e = error_of(&tip_text().replace(
        "shape = { type = \"plane\", offset = 6.0 }",
        "shape = { type = \"plane\", offset = 1.0 }",
    ));
    assert!(
        e.contains("contact.shape") && e.contains("visible in both cameras"),
        "{e}"
    );
}

#[test]
fn an_unknown_design_name_lists_the_built_in_ones() {
    let e = SensorConfig::load_or_builtin("tipp")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("neither a file nor a built-in") && e.contains("palm1"),
        "{e}"
    );
}

/// `[calibration] tolerance` states a value's manufacturing tolerance: the weak prior's width for
/// it (MBSC's MAP estimate, the nominal values' predicted error), else half its bound interval.
#[test]
fn stated_tolerances_narrow_the_prior_and_unknown_ones_are_refused_by_name() {
    let with = |t: &str| {
        tip_text().replace(
            "ummr_weights = [0.6, 0.4]",
            &format!("ummr_weights = [0.6, 0.4]\ntolerance = {{ {t} }}"),
        )
    };
    let tip = SensorConfig::from_toml(&tip_text(), Path::new("tip.toml")).unwrap();
    let tight = SensorConfig::from_toml(
        &with("mu1 = 0.005, mu2 = 0.005, d_xy = 0.05"),
        Path::new("tip.toml"),
    )
    .unwrap();
    let mu1 = |c: &SensorConfig| {
        c.parameterisation
            .params
            .iter()
            .find(|p| p.name == "mu1")
            .unwrap()
            .tolerance
    };
    assert_eq!((mu1(&tip), mu1(&tight)), (None, Some(0.005)));
    let nominal = gelstereo::pipeline::calibrate::nominal_predicted_mm;
    assert!(
        nominal(&tight) < 0.5 * nominal(&tip),
        "{} vs {}",
        nominal(&tight),
        nominal(&tip)
    );
    let e = error_of(&with("mu3 = 0.01"));
    assert!(
        e.contains("calibration.tolerance.mu3") && e.contains("mu1, mu2"),
        "{e}"
    );
    let e = error_of(&with("mu1 = -0.01"));
    assert!(e.contains("calibration.tolerance.mu1"), "{e}");
}
