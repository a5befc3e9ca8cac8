//! The sensor configuration file: raw TOML structs, and the validated [`SensorConfig`] built from
//! them. Validation collects every bad value with its key before giving up, so a user fixes a file
//! in one pass.

use super::error::{ConfigError, InvalidValue};
use super::import;
use crate::geometry::camera::{Camera, Distortion, StereoRig};
use crate::geometry::math::{check_rotation, Iso3, Mat3, Real, Rot3, Vec3};
use crate::geometry::stereo::StereoModel;
use crate::geometry::surface::Surface;
use crate::limits::{
    MAX_BOARD_SQUARES, MAX_DISTORTION, MAX_FOCAL_PX, MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE, MAX_INDEX,
    MAX_LENGTH_MM, MAX_MARKERS, MAX_PARAMETERS, MAX_SURFACES, MAX_VALUES, MIN_PITCH_MM,
};
use crate::sensor::design::{Design, DesignError, FrameKind, SurfaceSpec};
use crate::sensor::markers::{Marker, MarkerSpec};
use crate::sensor::params::{PaperDesign, Parameter, Parameterisation};
use crate::sensor::shape::ShapeSpec;
use crate::sensor::values::Values;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    sensor: RawSensor,
    cameras: Option<RawCameras>,
    refraction: RawRefraction,
    contact: RawContact,
    markers: MarkerSpec,
    #[serde(default)]
    calibration: RawCalibration,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSensor {
    name: String,
    #[serde(default)]
    id: Option<String>,
    #[serde(default)]
    design: Option<String>,
}

/// A camera written inline in the TOML file.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RawCamera {
    pub width: u32,
    pub height: u32,
    pub fx: Real,
    pub fy: Real,
    pub cx: Real,
    pub cy: Real,
    /// k1, k2, p1, p2, k3 (plumb_bob); shorter lists are padded with zeros.
    #[serde(default)]
    pub distortion: Vec<Real>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawExtrinsics {
    /// Right-to-left rotation as roll, pitch, yaw in degrees (about x, y, z; R = Rz Ry Rx).
    rotation_rpy_deg: Option<[Real; 3]>,
    /// Right-to-left rotation as a Rodrigues vector (radians).
    rodrigues: Option<[Real; 3]>,
    /// Right-to-left rotation matrix, row-major.
    rotation: Option<[[Real; 3]; 3]>,
    /// Right camera centre in the left frame (mm).
    translation: Option<[Real; 3]>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCameras {
    left: Option<RawCamera>,
    right: Option<RawCamera>,
    extrinsics: Option<RawExtrinsics>,
    /// Import instead of inline: "opencv", "ros" or "kalibr".
    import: Option<String>,
    /// The OpenCV or Kalibr file (relative to this configuration file).
    file: Option<PathBuf>,
    /// ROS camera_info files.
    left_info: Option<PathBuf>,
    right_info: Option<PathBuf>,
    /// Optional extrinsics file for ROS imports (OpenCV-style R and T).
    extrinsics_file: Option<PathBuf>,
    /// Unit of translations in an OpenCV file: "mm" (default) or "m".
    unit: Option<String>,
    /// Image size for OpenCV files that do not store it.
    width: Option<u32>,
    height: Option<u32>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRefraction {
    frame: FrameKind,
    values: BTreeMap<String, Real>,
    surfaces: Vec<SurfaceSpec>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawContact {
    shape: ShapeSpec,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCalibration {
    /// Free values and their bounds; defaults to the paper's Table 3 for a paper design.
    bounds: Option<BTreeMap<String, [Real; 2]>>,
    ummr_weights: Option<[Real; 2]>,
    board: Option<BoardSpec>,
    /// The board for in-air stereo calibration (default: `board`).
    air_board: Option<BoardSpec>,
    /// Shape-deviation terms of the curved refracting surfaces for MBSC to estimate.
    shell_deviation: Option<RawShellDeviation>,
    /// How the marker layout sits on the contact surface: `free` (its in-plane shift and turn on
    /// a flat gel, its turn on a sphere, estimated with the calibration) or `fixed` (where the
    /// design draws it). Default: free on flat designs, fixed on curved ones.
    layout_placement: Option<String>,
    /// Manufacturing tolerances of free values (a standard deviation about the nominal value,
    /// in the value's unit): the weak prior's width for those (default: half the bound interval).
    tolerance: Option<BTreeMap<String, Real>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawShellDeviation {
    /// Bound (mm) on every coefficient: each lies in [-bound, bound].
    bound: Real,
    /// Indices of the refracting surfaces (0-based); default: every sphere and ellipsoid.
    surfaces: Option<Vec<usize>>,
    /// Also the contact surface's deviation, which moves the markers (default: true when the
    /// contact is a sphere or ellipsoid).
    contact: Option<bool>,
}

/// Low-order shape-deviation terms ([`crate::geometry::deviation`]) that MBSC estimates with the
/// other parameters: twelve per listed surface, each in `[-bound, bound]` mm, nominal 0.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShellDeviationSpec {
    pub surfaces: Vec<usize>,
    pub bound: Real,
    /// Also the contact surface's terms (`devc_k`): the markers sit on it, so its deviation
    /// moves them off the design layout.
    pub contact: bool,
}

impl ShellDeviationSpec {
    /// The deviation parameters, surface by surface, term by term.
    pub fn parameters(&self) -> Vec<Parameter> {
        use crate::geometry::deviation::TERMS;
        use crate::sensor::design::{contact_value_name, deviation_value_name};
        let p = |name| Parameter {
            name,
            lower: -self.bound,
            upper: self.bound,
            tolerance: None,
        };
        let mut out: Vec<Parameter> = self
            .surfaces
            .iter()
            .flat_map(|&i| (0..TERMS).map(move |k| deviation_value_name(i, k)))
            .map(p)
            .collect();
        if self.contact {
            out.extend((0..TERMS).map(|k| p(contact_value_name(k))));
        }
        out
    }
}

/// A checkerboard: `squares_x x squares_y` squares of `square` mm (the keys `cols`, `rows`), so one
/// fewer inner corners each way ([`BoardSpec::inner_corners`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoardSpec {
    /// Squares along a row (the board's x axis); the key users write is `cols`.
    #[serde(rename = "cols")]
    pub squares_x: u32,
    /// Squares along a column (y); the key is `rows`.
    #[serde(rename = "rows")]
    pub squares_y: u32,
    pub square: Real,
}

impl BoardSpec {
    /// Inner corners along a row and a column: one fewer than the squares.
    pub fn inner_corners(&self) -> (u32, u32) {
        (
            self.squares_x.saturating_sub(1),
            self.squares_y.saturating_sub(1),
        )
    }
}

/// A validated sensor configuration.
#[derive(Clone, Debug)]
pub struct SensorConfig {
    /// Where it was read from (for messages, and to resolve relative paths).
    pub path: PathBuf,
    pub name: String,
    pub id: String,
    pub design_kind: Option<PaperDesign>,
    pub rig: StereoRig,
    pub design: Design,
    /// Nominal geometry values.
    pub values: Values,
    pub markers: MarkerSpec,
    /// The reference markers in {S} at the nominal values.
    pub reference_markers: Vec<Marker>,
    pub parameterisation: Parameterisation,
    pub ummr_weights: (Real, Real),
    pub board: Option<BoardSpec>,
    /// The board of in-air stereo calibration (`[calibration] air_board`, else `board`): held in
    /// front of the bare cameras rather than pressed into the gel, it can fill their view.
    pub air_board: Option<BoardSpec>,
    /// Shape-deviation terms for MBSC (`[calibration] shell_deviation`), off when `None`.
    pub shell_deviation: Option<ShellDeviationSpec>,
    /// The layout's placement is estimated with the calibration (`[calibration] layout_placement
    /// = "free"`): behind flat layers an in-plane shift or turn of the printed pattern changes no
    /// ray, so its position against the cameras is not known from the design, only measured.
    pub layout_free: bool,
}

/// Largest dot radius of a marker (mm).
const MAX_DOT_RADIUS_MM: Real = 10.0;
/// Largest checkerboard square (mm).
const MAX_SQUARE_MM: Real = 100.0;
/// Largest bound of a shell-deviation coefficient (mm): a shape error, not a new shape.
const MAX_SHELL_DEVIATION_MM: Real = 10.0;
/// Largest UMMR weight (they are relative).
const MAX_UMMR_WEIGHT: Real = 1e3;
/// Longest sensor id.
const MAX_ID_LEN: usize = 128;

impl SensorConfig {
    /// Reads and validates a configuration file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, ConfigError> {
        let path = path.as_ref();
        let text = ConfigError::read_text(path)?;
        Self::from_toml(&text, path)
    }

    /// Parses and validates configuration text; `path` names it in messages and anchors relative
    /// paths.
    pub fn from_toml(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| ConfigError::toml(path, text, &e))?;
        validate(raw, path)
    }

    /// The TOML text of a built-in configuration (`tip`, `palm2`, `palm1`, `biotip`).
    pub fn builtin_text(name: &str) -> Option<&'static str> {
        Some(match name {
            "tip" => include_str!("../../config/tip.toml"),
            "palm2" => include_str!("../../config/palm2.toml"),
            "palm1" => include_str!("../../config/palm1.toml"),
            "biotip" => include_str!("../../config/biotip.toml"),
            _ => return None,
        })
    }

    /// One of the embedded default configurations by design name (`tip`, `palm2`, `palm1`,
    /// `biotip`), so the binary runs without any file.
    pub fn builtin(name: &str) -> Option<Self> {
        let text = Self::builtin_text(name)?;
        let path = PathBuf::from(format!("<builtin config/{name}.toml>"));
        Some(Self::from_toml(text, &path).expect("embedded configurations are valid (tested)"))
    }

    /// Loads a path, or a built-in name when no such file exists.
    pub fn load_or_builtin(arg: &str) -> Result<Self, ConfigError> {
        let p = Path::new(arg);
        if !p.exists() {
            if let Some(c) = Self::builtin(arg) {
                return Ok(c);
            }
            if !arg.contains(['/', '.']) {
                return Err(ConfigError::invalid(
                    arg,
                    "--config",
                    format!("`{arg}` is neither a file nor a built-in configuration (tip, palm2, palm1, biotip)"),
                ));
            }
        }
        Self::load(p)
    }

    /// The refracting surfaces that can carry a shape deviation (spheres and ellipsoids).
    pub fn curved_surfaces(&self) -> Vec<usize> {
        curved_surfaces(&self.design)
    }

    /// Turns shape-deviation terms on with coefficient bound `bound` mm (the `--shell-deviation`
    /// flag of `calibrate mbsc`): for the surfaces the configuration's `shell_deviation` lists,
    /// or else every curved refracting surface and a dome-shaped contact.
    pub fn enable_shell_deviation(&mut self, bound: Real) -> Result<(), ConfigError> {
        if let Some(p) =
            InvalidValue::positive("--shell-deviation", bound, MAX_SHELL_DEVIATION_MM, "mm")
        {
            return Err(ConfigError::Invalid {
                file: self.path.clone(),
                problems: vec![p],
            });
        }
        if let Some(spec) = &mut self.shell_deviation {
            spec.bound = bound;
            return Ok(());
        }
        let surfaces = self.curved_surfaces();
        if surfaces.is_empty() {
            return Err(ConfigError::invalid(
                self.path.clone(),
                "--shell-deviation",
                "the design has no curved (sphere or ellipsoid) refracting surface",
            ));
        }
        self.shell_deviation = Some(ShellDeviationSpec {
            surfaces,
            bound,
            contact: contact_is_dome(&self.design),
        });
        Ok(())
    }

    /// Whether geometry values (a calibration's, over the nominal ones) give a sensor: its layer
    /// stack and contact surface build, and some marker is visible in both cameras. Why not,
    /// otherwise.
    pub fn check_values(&self, values: &Values) -> Result<(), String> {
        for s in &self.design.surfaces {
            if let Some(n) = s.medium.name() {
                let x = values.get_or(n, Real::NAN);
                if let Some(p) = index_problem(n.to_string(), x) {
                    return Err(format!("{}: {}", p.key, p.reason));
                }
            }
        }
        self.design
            .stack(values)
            .map_err(|e| format!("the values do not give a valid sensor: {e}"))?;
        self.design
            .contact_surface(values)
            .map_err(|e| format!("the values do not give a valid contact surface: {e}"))?;
        let markers = self.markers_at(values).map_err(|e| e.to_string())?;
        let model = self.model_at(values).map_err(|e| e.to_string())?;
        if !markers.iter().any(|m| {
            let (l, r) = model.project_pair(&m.position);
            l.is_some() && r.is_some()
        }) {
            return Err(format!(
                "at these values none of the {} markers is visible in both cameras (every \
                 reconstruction would be empty)",
                markers.len()
            ));
        }
        Ok(())
    }

    /// The refractive stereo model at some geometry values.
    pub fn model_at(&self, values: &Values) -> Result<StereoModel, DesignError> {
        Ok(StereoModel::new(self.rig, self.design.stack(values)?))
    }

    /// The refractive stereo model at the nominal values.
    pub fn model(&self) -> StereoModel {
        self.model_at(&self.values)
            .expect("nominal values were validated")
    }

    /// The contact surface at rest, in the camera frame, at some geometry values.
    pub fn contact_at(&self, values: &Values) -> Result<Surface, DesignError> {
        self.design.contact_surface(values)
    }

    /// Pose of {S} in the left camera frame at some geometry values.
    pub fn s_pose_at(&self, values: &Values) -> Result<Iso3, DesignError> {
        self.design.s_pose(values)
    }

    /// The reference markers in the left camera frame at some geometry values (the layout placed
    /// by them where the calibration estimated its placement).
    pub fn markers_at(&self, values: &Values) -> Result<Vec<Marker>, DesignError> {
        let pose = self.design.s_pose(values)? * crate::sensor::markers::placement(values);
        Ok(self
            .reference_markers
            .iter()
            .map(|m| Marker {
                id: m.id,
                position: pose.transform_point(&m.position.into()).coords,
            })
            .collect())
    }

    /// The reference markers' layout positions (in {S}, at the nominal values) by id.
    pub fn reference_positions(&self) -> BTreeMap<u32, Vec3> {
        self.reference_markers
            .iter()
            .map(|m| (m.id, m.position))
            .collect()
    }
}

fn validate(raw: RawFile, path: &Path) -> Result<SensorConfig, ConfigError> {
    let mut problems = Vec::new();
    let base = path.parent().unwrap_or(Path::new("."));

    let design_kind = match raw.sensor.design.as_deref() {
        None | Some("custom") => None,
        Some(d) => match PaperDesign::from_name(d) {
            Some(k) => Some(k),
            None => {
                problems.push(InvalidValue::new(
                    "sensor.design",
                    format!("unknown design `{d}` (expected tip, palm2, palm1, biotip or custom)"),
                ));
                None
            }
        },
    };

    let rig = match raw.cameras {
        None => {
            problems.push(InvalidValue::new(
                "cameras",
                "missing: the stereo cameras are required",
            ));
            None
        }
        Some(c) => cameras(c, base, &mut problems),
    };

    check_id(&raw.sensor, &mut problems);
    let values = Values(raw.refraction.values);
    problems.extend(InvalidValue::count(
        "refraction.values",
        values.0.len(),
        0,
        MAX_VALUES,
    ));
    for (k, v) in values.iter() {
        problems.extend(InvalidValue::range(
            format!("refraction.values.{k}"),
            *v,
            -MAX_LENGTH_MM,
            MAX_LENGTH_MM,
            "",
        ));
    }
    if raw.refraction.surfaces.is_empty() {
        problems.push(InvalidValue::new(
            "refraction.surfaces",
            "at least one refracting surface is required",
        ));
    }
    problems.extend(InvalidValue::count(
        "refraction.surfaces",
        raw.refraction.surfaces.len(),
        1,
        MAX_SURFACES,
    ));
    let design = Design {
        frame: raw.refraction.frame,
        surfaces: raw.refraction.surfaces,
        contact: raw.contact.shape,
    };
    let required: &[&str] = match design.frame {
        FrameKind::Plane => &["d_xy", "z_x", "z_y"],
        FrameKind::Origin => &["d_x", "d_y", "d_z"],
    };
    for name in required {
        if !values.contains(name) {
            problems.push(InvalidValue::new(
                format!("refraction.values.{name}"),
                format!("missing: a `{:?}` frame needs it", design.frame).to_lowercase(),
            ));
        }
    }
    for (i, s) in design.surfaces.iter().enumerate() {
        let key = format!("refraction.surfaces[{i}].medium");
        match &s.medium {
            crate::sensor::shape::Num::Name(n) => match values.get_or(n, Real::NAN) {
                x if x.is_nan() => problems.push(InvalidValue::new(
                    key,
                    format!("names `{n}`, which is not in [refraction.values]"),
                )),
                x => problems.extend(index_problem(format!("refraction.values.{n}"), x)),
            },
            crate::sensor::shape::Num::Lit(x) => problems.extend(index_problem(key, *x)),
        }
        check_shape(
            &s.shape,
            &format!("refraction.surfaces[{i}].shape"),
            &mut problems,
        );
    }
    check_shape(&design.contact, "contact.shape", &mut problems);
    if problems.is_empty() {
        if let Err(e) = design.stack(&values) {
            problems.push(InvalidValue::new("refraction", e.to_string()));
        }
        if let Err(e) = design.contact_surface(&values) {
            problems.push(InvalidValue::new("contact.shape", e.to_string()));
        }
    }

    check_markers(&raw.markers, &mut problems);

    // Calibration bounds: explicit, or the paper's for a paper design.
    let parameterisation = match (&raw.calibration.bounds, design_kind) {
        (Some(b), _) => Parameterisation {
            params: b
                .iter()
                .map(|(k, &[lo, hi])| Parameter {
                    name: k.clone(),
                    lower: lo,
                    upper: hi,
                    tolerance: None,
                })
                .collect(),
        },
        (None, Some(k)) => k.parameterisation(),
        (None, None) => Parameterisation::default(),
    };
    // Keep a paper design's canonical order when the file lists the same names.
    let mut parameterisation = match design_kind {
        Some(k) => reorder_like(parameterisation, &k.parameterisation()),
        None => parameterisation,
    };
    for (name, &t) in raw.calibration.tolerance.iter().flatten() {
        let key = format!("calibration.tolerance.{name}");
        match parameterisation.params.iter_mut().find(|p| &p.name == name) {
            None => problems.push(InvalidValue::new(
                &key,
                format!(
                    "`{name}` is not a calibrated value (the free values are those of \
                     calibration.bounds: {})",
                    parameterisation.names().collect::<Vec<_>>().join(", ")
                ),
            )),
            Some(p) => match InvalidValue::positive(&key, t, MAX_LENGTH_MM, "") {
                Some(bad) => problems.push(bad),
                None => p.tolerance = Some(t),
            },
        }
    }
    problems.extend(InvalidValue::count(
        "calibration.bounds",
        parameterisation.params.len(),
        0,
        MAX_PARAMETERS,
    ));
    for p in &parameterisation.params {
        let key = format!("calibration.bounds.{}", p.name);
        for x in [p.lower, p.upper] {
            problems.extend(InvalidValue::range(
                &key,
                x,
                -MAX_LENGTH_MM,
                MAX_LENGTH_MM,
                "",
            ));
        }
        if p.lower.is_nan() || p.upper.is_nan() || p.lower >= p.upper {
            problems.push(InvalidValue::new(
                &key,
                format!(
                    "lower bound {} is not below upper bound {}",
                    p.lower, p.upper
                ),
            ));
        }
        let needs_default = matches!(p.name.as_str(), "x_y" | "x_z");
        match values.get_or(&p.name, if needs_default { 0.0 } else { Real::NAN }) {
            v if v.is_nan() => problems.push(InvalidValue::new(
                &key,
                format!(
                    "`{}` is not a geometry value in [refraction.values]",
                    p.name
                ),
            )),
            v if v < p.lower || v > p.upper => problems.push(InvalidValue::new(
                &key,
                format!(
                    "bounds [{}, {}] exclude the nominal value {} = {v}",
                    p.lower, p.upper, p.name
                ),
            )),
            _ => {}
        }
    }
    let ummr_weights = raw
        .calibration
        .ummr_weights
        .map(|[a, b]| (a, b))
        .or(design_kind.map(|k| k.ummr_weights()))
        .unwrap_or((0.5, 0.5));
    for (k, w) in ["calibration.ummr_weights[0]", "calibration.ummr_weights[1]"]
        .into_iter()
        .zip([ummr_weights.0, ummr_weights.1])
    {
        problems.extend(InvalidValue::range(k, w, 0.0, MAX_UMMR_WEIGHT, ""));
    }
    if ummr_weights.0 + ummr_weights.1 <= 0.0 {
        problems.push(InvalidValue::new(
            "calibration.ummr_weights",
            "at least one of the two weights must be above 0",
        ));
    }
    for (key, b) in [
        ("calibration.board", raw.calibration.board),
        ("calibration.air_board", raw.calibration.air_board),
    ] {
        if let Some(b) = b {
            for (k, n) in [("cols", b.squares_x), ("rows", b.squares_y)] {
                problems.extend(InvalidValue::count(
                    format!("{key}.{k}"),
                    n as usize,
                    3,
                    MAX_BOARD_SQUARES as usize,
                ));
            }
            problems.extend(InvalidValue::positive(
                format!("{key}.square"),
                b.square,
                MAX_SQUARE_MM,
                "mm",
            ));
        }
    }

    let shell_deviation = raw.calibration.shell_deviation.map(|d| {
        let curved = curved_surfaces(&design);
        problems.extend(InvalidValue::positive(
            "calibration.shell_deviation.bound",
            d.bound,
            MAX_SHELL_DEVIATION_MM,
            "mm",
        ));
        let surfaces = d.surfaces.unwrap_or_else(|| curved.clone());
        if (1..surfaces.len()).any(|i| surfaces[..i].contains(&surfaces[i])) {
            problems.push(InvalidValue::new(
                "calibration.shell_deviation.surfaces",
                format!("{surfaces:?} lists a surface twice"),
            ));
        }
        for &i in &surfaces {
            if !curved.contains(&i) {
                problems.push(InvalidValue::new(
                    "calibration.shell_deviation.surfaces",
                    format!(
                        "surface {i} is not a sphere or ellipsoid refracting surface (curved ones: {curved:?})"
                    ),
                ));
            }
        }
        if surfaces.is_empty() {
            problems.push(InvalidValue::new(
                "calibration.shell_deviation.surfaces",
                "no curved (sphere or ellipsoid) refracting surface to deviate",
            ));
        }
        let dome = contact_is_dome(&design);
        if d.contact == Some(true) && !dome {
            problems.push(InvalidValue::new(
                "calibration.shell_deviation.contact",
                "the contact surface is not a sphere or ellipsoid",
            ));
        }
        ShellDeviationSpec {
            surfaces,
            bound: d.bound,
            contact: d.contact.unwrap_or(dome),
        }
    });

    let reference_markers = if problems.is_empty() {
        match raw.markers.generate(&design, &values) {
            Ok(m) if m.is_empty() => {
                problems.push(InvalidValue::new(
                    "markers",
                    "the layout produces no marker on the contact surface",
                ));
                Vec::new()
            }
            Ok(m) if !any_marker_visible(rig.as_ref(), &design, &values, &m) => {
                problems.push(InvalidValue::new(
                    "contact.shape",
                    format!(
                        "none of the {} markers is visible in both cameras at the nominal values: \
                         is the contact surface beyond the last refracting surface, and in view?",
                        m.len()
                    ),
                ));
                Vec::new()
            }
            Ok(m) => m,
            Err(e) => {
                problems.push(InvalidValue::new("markers", e.to_string()));
                Vec::new()
            }
        }
    } else {
        Vec::new()
    };

    let layout_free = match raw.calibration.layout_placement.as_deref() {
        None => design.frame == FrameKind::Plane,
        Some("free") => true,
        Some("fixed") => false,
        Some(other) => {
            problems.push(InvalidValue::new(
                "calibration.layout_placement",
                format!("`{other}` is neither \"free\" nor \"fixed\""),
            ));
            false
        }
    };
    if !problems.is_empty() {
        return Err(ConfigError::Invalid {
            file: path.to_path_buf(),
            problems,
        });
    }
    let name = raw.sensor.name;
    Ok(SensorConfig {
        path: path.to_path_buf(),
        id: raw.sensor.id.unwrap_or_else(|| name.clone()),
        name,
        design_kind,
        rig: rig.expect("no problems means the rig was built"),
        design,
        values,
        markers: raw.markers,
        reference_markers,
        parameterisation,
        ummr_weights,
        board: raw.calibration.board,
        air_board: raw.calibration.air_board.or(raw.calibration.board),
        shell_deviation,
        layout_free,
    })
}

/// True if some marker, placed in the camera frame, projects into both images.
fn any_marker_visible(
    rig: Option<&StereoRig>,
    design: &Design,
    values: &Values,
    markers: &[Marker],
) -> bool {
    let (Some(rig), Ok(stack), Ok(pose)) = (rig, design.stack(values), design.s_pose(values))
    else {
        return true; // reported elsewhere
    };
    let model = StereoModel::new(*rig, stack);
    markers.iter().any(|m| {
        let p = pose.transform_point(&m.position.into()).coords;
        let (l, r) = model.project_pair(&p);
        l.is_some() && r.is_some()
    })
}

fn curved_surfaces(design: &Design) -> Vec<usize> {
    design
        .surfaces
        .iter()
        .enumerate()
        .filter(|(_, s)| {
            matches!(
                s.shape,
                ShapeSpec::Sphere { .. } | ShapeSpec::Ellipsoid { .. }
            )
        })
        .map(|(i, _)| i)
        .collect()
}

fn contact_is_dome(design: &Design) -> bool {
    matches!(
        design.contact,
        ShapeSpec::Sphere { .. } | ShapeSpec::Ellipsoid { .. }
    )
}

fn reorder_like(p: Parameterisation, canonical: &Parameterisation) -> Parameterisation {
    let mut params = p.params;
    params.sort_by_key(|x| {
        canonical
            .params
            .iter()
            .position(|c| c.name == x.name)
            .unwrap_or(usize::MAX)
    });
    Parameterisation { params }
}

/// A refractive index (of a medium) must be in [1, MAX_INDEX].
fn index_problem(key: String, x: Real) -> Option<InvalidValue> {
    if x < 1.0 {
        return Some(InvalidValue::new(
            key,
            format!("refractive index {x} is below 1"),
        ));
    }
    InvalidValue::range(key, x, 1.0, MAX_INDEX, "(a refractive index)")
}

/// The sensor id names its calibration file (`<id>.json` in the state directory): a path
/// separator or a leading dot there would put the file elsewhere, or hide it.
fn check_id(s: &RawSensor, problems: &mut Vec<InvalidValue>) {
    let (key, id) = match &s.id {
        Some(id) => ("sensor.id", id),
        None => ("sensor.name", &s.name),
    };
    let ok = !id.is_empty()
        && id.len() <= MAX_ID_LEN
        && !id.starts_with('.')
        && id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.' | ' '));
    if !ok {
        problems.push(InvalidValue::new(
            key,
            format!(
                "{id:?}: the sensor id names its calibration file, so it must be 1 to \
                 {MAX_ID_LEN} letters, digits, spaces, `-`, `_` or `.`, not beginning with `.`{}",
                if s.id.is_none() {
                    " (without `id`, the name is the id: give an `id`)"
                } else {
                    ""
                }
            ),
        ));
    }
}

/// Every number of a shape is finite and within [`MAX_LENGTH_MM`] (a quadric's coefficients,
/// which carry up to mm^2, within its square); lists of patches and clips are bounded; clip
/// normals are unit vectors.
fn check_shape(shape: &ShapeSpec, key: &str, problems: &mut Vec<InvalidValue>) {
    match toml::Value::try_from(shape) {
        Ok(v) => check_numbers(&v, key, problems),
        Err(e) => problems.push(InvalidValue::new(key, e.to_string())),
    }
    check_clip_normals(shape, key, problems);
}

fn check_numbers(v: &toml::Value, key: &str, problems: &mut Vec<InvalidValue>) {
    let max = if key.contains("coefficients") {
        MAX_LENGTH_MM * MAX_LENGTH_MM
    } else {
        MAX_LENGTH_MM
    };
    match v {
        toml::Value::Float(x) => problems.extend(InvalidValue::range(key, *x, -max, max, "")),
        toml::Value::Integer(x) => {
            problems.extend(InvalidValue::range(key, *x as f64, -max, max, ""))
        }
        toml::Value::Array(a) => {
            if !key.ends_with("coefficients") {
                problems.extend(InvalidValue::count(key, a.len(), 0, MAX_SURFACES));
            }
            for (i, x) in a.iter().enumerate() {
                check_numbers(x, &format!("{key}[{i}]"), problems);
            }
        }
        toml::Value::Table(t) => {
            for (k, x) in t {
                check_numbers(x, &format!("{key}.{k}"), problems);
            }
        }
        _ => {}
    }
}

/// The layout's numbers, and its marker count before any is generated.
fn check_markers(m: &MarkerSpec, problems: &mut Vec<InvalidValue>) {
    let length = |problems: &mut Vec<InvalidValue>, key: &str, xs: &[Real]| {
        for (i, x) in xs.iter().enumerate() {
            let k = if xs.len() > 1 {
                format!("markers.{key}[{i}]")
            } else {
                format!("markers.{key}")
            };
            problems.extend(InvalidValue::range(
                k,
                *x,
                -MAX_LENGTH_MM,
                MAX_LENGTH_MM,
                "mm",
            ));
        }
    };
    let before = problems.len();
    let dot = m.dot_radius();
    problems.extend(InvalidValue::positive(
        "markers.dot_radius",
        dot,
        MAX_DOT_RADIUS_MM,
        "mm",
    ));
    match m {
        MarkerSpec::Grid {
            half_extent,
            center,
            ..
        } => {
            for (i, h) in half_extent.iter().enumerate() {
                problems.extend(InvalidValue::range(
                    format!("markers.half_extent[{i}]"),
                    *h,
                    0.0,
                    MAX_LENGTH_MM,
                    "mm",
                ));
            }
            length(problems, "center", center);
        }
        MarkerSpec::Dome {
            max_angle_deg,
            center,
            reference_radius,
            ..
        } => {
            problems.extend(InvalidValue::positive(
                "markers.max_angle_deg",
                *max_angle_deg,
                180.0,
                "degrees",
            ));
            problems.extend(InvalidValue::positive(
                "markers.reference_radius",
                *reference_radius,
                MAX_LENGTH_MM,
                "mm",
            ));
            length(problems, "center", center);
        }
        MarkerSpec::List { positions, .. } => {
            problems.extend(InvalidValue::count(
                "markers.positions",
                positions.len(),
                1,
                MAX_MARKERS,
            ));
            for (i, p) in positions.iter().enumerate().take(MAX_MARKERS) {
                length(problems, &format!("positions[{i}]"), p);
            }
        }
    }
    if let MarkerSpec::Grid { pitch, .. } | MarkerSpec::Dome { pitch, .. } = m {
        let bad_pitch =
            InvalidValue::range("markers.pitch", *pitch, MIN_PITCH_MM, MAX_LENGTH_MM, "mm");
        // Against a pitch out of its range the dot's size says nothing more.
        if let Some(p) = bad_pitch {
            problems.push(p);
        } else if dot > pitch / 2.0 {
            problems.push(InvalidValue::new(
                "markers.dot_radius",
                format!("{dot} mm is more than half the pitch {pitch} mm: the dots would touch"),
            ));
        }
    }
    let n = m.candidates();
    if problems.len() == before && (n.is_nan() || n > MAX_MARKERS as f64) {
        problems.push(InvalidValue::new(
            "markers",
            format!(
                "the layout gives {n} markers, more than the {MAX_MARKERS} allowed (a larger \
                 pitch, or a smaller extent)"
            ),
        ));
    }
}

fn check_clip_normals(shape: &ShapeSpec, key: &str, problems: &mut Vec<InvalidValue>) {
    let clips = match shape {
        ShapeSpec::Sphere { clips, .. }
        | ShapeSpec::Ellipsoid { clips, .. }
        | ShapeSpec::Cylinder { clips, .. }
        | ShapeSpec::Quadric { clips, .. } => clips.as_slice(),
        ShapeSpec::Patches { patches } => {
            for (i, p) in patches.iter().enumerate().take(MAX_SURFACES) {
                check_clip_normals(p, &format!("{key}.patches[{i}]"), problems);
            }
            return;
        }
        ShapeSpec::Plane { .. } => return,
    };
    for (i, c) in clips.iter().enumerate() {
        let n = Vec3::from(c.normal).norm();
        if (n - 1.0).abs() > 1e-6 {
            problems.push(InvalidValue::new(
                format!("{key}.clips[{i}].normal"),
                format!("normal {:?} is not a unit vector (length {n})", c.normal),
            ));
        }
    }
}

/// Validates one inline camera.
pub fn camera_from_raw(
    c: &RawCamera,
    key: &str,
    problems: &mut Vec<InvalidValue>,
) -> Option<Camera> {
    let before = problems.len();
    if c.width == 0 || c.height == 0 {
        problems.push(InvalidValue::new(
            format!("{key}.width"),
            "image size must be positive",
        ));
    }
    for (name, v) in [("fx", c.fx), ("fy", c.fy)] {
        if !(v > 0.0 && v.is_finite()) {
            problems.push(InvalidValue::new(
                format!("{key}.{name}"),
                format!("focal length {v} must be positive"),
            ));
        }
    }
    if !(c.cx >= 0.0 && c.cx <= c.width as Real) {
        problems.push(InvalidValue::new(
            format!("{key}.cx"),
            format!(
                "principal point {} is outside the image width {}",
                c.cx, c.width
            ),
        ));
    }
    if !(c.cy >= 0.0 && c.cy <= c.height as Real) {
        problems.push(InvalidValue::new(
            format!("{key}.cy"),
            format!(
                "principal point {} is outside the image height {}",
                c.cy, c.height
            ),
        ));
    }
    if c.distortion.len() > 5 || c.distortion.iter().any(|d| !d.is_finite()) {
        problems.push(InvalidValue::new(
            format!("{key}.distortion"),
            "expected up to five finite plumb_bob coefficients k1, k2, p1, p2, k3",
        ));
    }
    if problems.len() > before {
        return None;
    }
    let cam = Camera {
        width: c.width,
        height: c.height,
        fx: c.fx,
        fy: c.fy,
        cx: c.cx,
        cy: c.cy,
        distortion: Distortion::from_slice(&c.distortion),
    };
    camera_bounds(&cam, key, problems);
    (problems.len() == before).then_some(cam)
}

/// The caps every camera must meet however it was given (inline, imported): image size (which
/// scales the undistortion tables, the detector's buffers and every frame), focal length and
/// distortion coefficients. Checked before any table is built.
pub fn camera_bounds(cam: &Camera, key: &str, problems: &mut Vec<InvalidValue>) {
    for (k, n) in [("width", cam.width), ("height", cam.height)] {
        problems.extend(InvalidValue::count(
            format!("{key}.{k}"),
            n as usize,
            1,
            MAX_IMAGE_SIDE as usize,
        ));
    }
    let pixels = cam.width as u64 * cam.height as u64;
    if pixels > MAX_IMAGE_PIXELS {
        problems.push(InvalidValue::new(
            key,
            format!(
                "{} x {} is {pixels} pixels, more than the {MAX_IMAGE_PIXELS} allowed",
                cam.width, cam.height
            ),
        ));
    }
    for (k, f) in [("fx", cam.fx), ("fy", cam.fy)] {
        problems.extend(InvalidValue::positive(
            format!("{key}.{k}"),
            f,
            MAX_FOCAL_PX,
            "px",
        ));
    }
    for (i, d) in cam.distortion.to_array().iter().enumerate() {
        problems.extend(InvalidValue::range(
            format!("{key}.distortion[{i}]"),
            *d,
            -MAX_DISTORTION,
            MAX_DISTORTION,
            "",
        ));
    }
}

/// An imported rig's baseline: non-zero, finite, within [`MAX_LENGTH_MM`].
fn extrinsics_bounds(rig: &StereoRig, problems: &mut Vec<InvalidValue>) {
    let t = rig.translation;
    if !(t.norm() > 0.0 && t.iter().all(|x| x.abs() <= MAX_LENGTH_MM)) {
        problems.push(InvalidValue::new(
            "cameras (imported extrinsics)",
            format!(
                "translation [{}, {}, {}] mm: the stereo baseline must be non-zero, each \
                 component at most {MAX_LENGTH_MM} mm",
                t.x, t.y, t.z
            ),
        ));
    }
}

fn cameras(c: RawCameras, base: &Path, problems: &mut Vec<InvalidValue>) -> Option<StereoRig> {
    if let Some(kind) = c.import.as_deref() {
        let rel = |p: &Path| base.join(p);
        let result = match kind {
            "opencv" => match &c.file {
                Some(f) => {
                    let scale = match c.unit.as_deref() {
                        None | Some("mm") => 1.0,
                        Some("m") => 1000.0,
                        Some(u) => {
                            problems.push(InvalidValue::new(
                                "cameras.unit",
                                format!("unknown unit `{u}` (mm or m)"),
                            ));
                            return None;
                        }
                    };
                    let size = c.width.zip(c.height);
                    import::load_opencv(&rel(f), size, scale)
                }
                None => {
                    problems.push(InvalidValue::new(
                        "cameras.file",
                        "an OpenCV import needs `file`",
                    ));
                    return None;
                }
            },
            "kalibr" => match &c.file {
                Some(f) => import::load_kalibr(&rel(f)),
                None => {
                    problems.push(InvalidValue::new(
                        "cameras.file",
                        "a Kalibr import needs `file`",
                    ));
                    return None;
                }
            },
            "ros" => match (&c.left_info, &c.right_info) {
                (Some(l), Some(r)) => import::load_ros_pair(
                    &rel(l),
                    &rel(r),
                    c.extrinsics_file.as_deref().map(rel).as_deref(),
                ),
                _ => {
                    problems.push(InvalidValue::new(
                        "cameras.left_info",
                        "a ROS import needs `left_info` and `right_info` camera_info files",
                    ));
                    return None;
                }
            },
            other => {
                problems.push(InvalidValue::new(
                    "cameras.import",
                    format!("unknown import format `{other}` (opencv, ros or kalibr)"),
                ));
                return None;
            }
        };
        return match result {
            Ok(rig) => {
                let before = problems.len();
                camera_bounds(&rig.left, "cameras (imported left camera)", problems);
                camera_bounds(&rig.right, "cameras (imported right camera)", problems);
                extrinsics_bounds(&rig, problems);
                (problems.len() == before).then_some(rig)
            }
            Err(e) => {
                problems.push(InvalidValue::new("cameras", e.to_string()));
                None
            }
        };
    }
    let left = match &c.left {
        Some(l) => camera_from_raw(l, "cameras.left", problems),
        None => {
            problems.push(InvalidValue::new("cameras.left", "missing camera"));
            None
        }
    };
    let right = match &c.right {
        Some(r) => camera_from_raw(r, "cameras.right", problems),
        None => {
            problems.push(InvalidValue::new("cameras.right", "missing camera"));
            None
        }
    };
    let ex = c.extrinsics.unwrap_or_default();
    let given = [
        ex.rotation_rpy_deg.is_some(),
        ex.rodrigues.is_some(),
        ex.rotation.is_some(),
    ]
    .iter()
    .filter(|&&b| b)
    .count();
    if given > 1 {
        problems.push(InvalidValue::new(
            "cameras.extrinsics",
            "give one of rotation_rpy_deg, rodrigues or rotation, not several",
        ));
    }
    let rotation = if let Some([r, p, y]) = ex.rotation_rpy_deg {
        Rot3::from_euler_angles(r.to_radians(), p.to_radians(), y.to_radians()).into_inner()
    } else if let Some(v) = ex.rodrigues {
        Rot3::from_scaled_axis(Vec3::from(v)).into_inner()
    } else if let Some(m) = ex.rotation {
        let m = Mat3::from_fn(|i, j| m[i][j]);
        if let Err(e) = check_rotation(&m) {
            problems.push(InvalidValue::new("cameras.extrinsics.rotation", e));
        }
        m
    } else {
        Mat3::identity()
    };
    for (k, v) in [
        ("rotation_rpy_deg", ex.rotation_rpy_deg),
        ("rodrigues", ex.rodrigues),
    ] {
        if v.is_some_and(|v| v.iter().any(|x| x.is_nan() || x.abs() > 1e4)) {
            problems.push(InvalidValue::new(
                format!("cameras.extrinsics.{k}"),
                format!("{v:?}: the angles must be finite (at most 1e4 in magnitude)"),
            ));
        }
    }
    let translation = match ex.translation {
        Some(t) if Vec3::from(t).norm() > 0.0 && t.iter().all(|x| x.abs() <= MAX_LENGTH_MM) => {
            Vec3::from(t)
        }
        Some(_) => {
            problems.push(InvalidValue::new(
                "cameras.extrinsics.translation",
                format!("the stereo baseline must be non-zero, each component at most {MAX_LENGTH_MM} mm"),
            ));
            Vec3::x()
        }
        None => {
            problems.push(InvalidValue::new(
                "cameras.extrinsics.translation",
                "missing: the right camera centre in the left frame (mm)",
            ));
            Vec3::x()
        }
    };
    Some(StereoRig {
        left: left?,
        right: right?,
        rotation,
        translation,
    })
}
