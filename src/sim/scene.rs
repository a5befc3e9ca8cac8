//! Scenes: scripted frame sequences (what presses where, where a board lies) and their ground truth.

use super::deform::{Indentation, Indenter};
use super::render::{Board, FrameSpec, Paint, RenderOptions, RenderedPair, Renderer, View};
use super::sensor::{tangent_basis, RestShape, SimSensor};
use super::SimError;
use crate::config::SensorConfig;
use crate::geometry::math::{Iso3, Mat3, Real, Rng, Rot3, UnitQuat, Vec2, Vec3};
use crate::geometry::{Side, StereoModel};
use crate::recording::{
    CornerTruth, FrameTruth, GrayImage, ImageSize, IndenterTruth, Layout, MarkerTruth, PoseTruth,
    ProbeTruth, RecordingHeader,
};
use crate::sensor::{PaperDesign, Values};
use nalgebra::Translation3;
use std::sync::Arc;

/// The simulator's scenes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Scene {
    /// The undeformed gel with its markers (for marker-based self-calibration).
    Rest,
    /// Indenters pressing and sliding over the markers.
    Press,
    /// A checkerboard pressed into the unpainted gel at random poses, tilted on a flat gel (UMMR
    /// calibration).
    Checkerboard,
    /// The same board seen by the bare cameras in air (in-air stereo calibration).
    Air,
    /// A probe with a dark dot pressed on a grid of points at the paper's depth steps.
    Probe,
}

impl Scene {
    pub const ALL: [Scene; 5] = [
        Scene::Rest,
        Scene::Press,
        Scene::Checkerboard,
        Scene::Air,
        Scene::Probe,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Scene::Rest => "rest",
            Scene::Press => "press",
            Scene::Checkerboard => "checkerboard",
            Scene::Air => "air",
            Scene::Probe => "probe",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|x| x.name() == s)
    }

    /// Frames a scene has when not told otherwise (`None`: the probe's whole grid).
    pub fn default_frames(self) -> Option<usize> {
        match self {
            // More than the daemon's start-up takes (`startup.rest_frames`, 10), so that a
            // default rest recording can be replayed into `gelstereo run`.
            Scene::Rest => Some(30),
            Scene::Press => Some(90),
            Scene::Checkerboard => Some(15),
            Scene::Air => Some(20),
            Scene::Probe => None,
        }
    }
}

/// Settings of a simulation run.
#[derive(Clone, Debug, PartialEq)]
pub struct SimConfig {
    pub scene: Scene,
    /// Number of frames (default: the scene's).
    pub frames: Option<usize>,
    pub seed: u64,
    /// Draw the true geometry values inside the calibration bounds instead of the nominal ones.
    pub perturb: bool,
    /// Fraction of each bound's half-width kept clear of the edges when perturbing (0..1).
    pub perturb_margin: Real,
    /// RMS deviation (mm) of curved shells from their design shape; 0 for none.
    pub shell_error: Real,
    pub render: RenderOptions,
    pub frame_rate: Real,
    /// Relative standard deviation of a per-frame exposure change.
    pub exposure_jitter: Real,
    /// Seconds of rest frames before a press scene's first press (counted in `frames`): a
    /// recording a daemon can start up on, as it would on a sensor not yet touched.
    pub lead_in_s: Real,
    /// Checkerboard scene on a flat contact: largest tilt (degrees) of a board pressed into the
    /// gel (`None`: the design's, [`default_board_tilt`]; 0: boards laid flat on the contact).
    pub board_tilt_deg: Option<Real>,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            scene: Scene::Rest,
            frames: None,
            seed: 1,
            perturb: false,
            perturb_margin: 0.5,
            shell_error: 0.0,
            render: RenderOptions::default(),
            frame_rate: 30.0,
            exposure_jitter: 0.0,
            lead_in_s: 0.0,
            board_tilt_deg: None,
        }
    }
}

/// The deepest press of a design (mm): the paper's probe depths.
pub fn max_depth(cfg: &SensorConfig) -> Real {
    match cfg.design_kind {
        Some(PaperDesign::Tip) | Some(PaperDesign::Palm2) => 3.0,
        Some(PaperDesign::Palm1) => 2.8,
        Some(PaperDesign::Biotip) => 1.2,
        None => 1.0,
    }
}

/// Largest tilt (degrees) of a board pressed into a flat gel when not told otherwise: a hand
/// pressing a rigid board holds it within a few degrees of the plate (the unit tests'
/// `tests/common::board_views` use the same: Tip 10, Palm2.0 8).
pub fn default_board_tilt(cfg: &SensorConfig) -> Real {
    match cfg.design_kind {
        Some(PaperDesign::Tip) => 10.0,
        _ => 8.0,
    }
}

/// Deepest point (mm) of a board pressed into a flat gel: the design's deepest probe press (Tip
/// 3.0, Palm2.0 3.5), within the scene's guard of 0.85 gel thicknesses. Every square touching
/// the gel needs the depth: a board tilted by 8 degrees spans 2.2-3.6 mm across Palm2.0's 20 x 16
/// mm of squares.
pub fn board_max_depth(cfg: &SensorConfig) -> Real {
    probe_depths(cfg).last().copied().unwrap_or(1.0)
}

/// How far (mm) the shallowest square corner of a tilted board is pressed in at most: boards
/// are seen at several depths, not all just touching.
const BOARD_PRESS_MM: Real = 1.0;

/// The probe depths of a design: the paper's steps.
pub fn probe_depths(cfg: &SensorConfig) -> Vec<Real> {
    let (max, step): (Real, Real) = match cfg.design_kind {
        Some(PaperDesign::Tip) => (3.0, 0.5),
        Some(PaperDesign::Palm2) => (3.5, 0.5),
        Some(PaperDesign::Palm1) => (2.8, 0.4),
        Some(PaperDesign::Biotip) => (1.2, 0.4),
        None => (1.0, 0.25),
    };
    let n = (max / step + 1e-9).floor() as usize;
    (0..=n).map(|k| k as Real * step).collect()
}

/// One rendered frame with its truth.
#[derive(Clone, Debug)]
pub struct SimFrame {
    pub index: usize,
    pub stamp_s: Real,
    pub left: GrayImage,
    pub right: GrayImage,
    pub truth: FrameTruth,
}

/// A simulation run: the true sensor, the renderer and the scripted frames.
#[derive(Debug)]
pub struct Simulation {
    pub sensor: Arc<SimSensor>,
    pub renderer: Renderer,
    pub config: SimConfig,
    frames: Vec<(Real, FrameSpec)>,
    air: StereoModel,
}

/// Mixes a seed with a stream number (SplitMix64's finaliser).
pub fn mix(seed: u64, stream: u64) -> u64 {
    let mut z = seed ^ stream.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The true geometry values of a run: nominal, or drawn inside the calibration bounds.
pub fn true_values(
    cfg: &SensorConfig,
    perturb: bool,
    margin: Real,
    seed: u64,
) -> Result<Values, SimError> {
    if !perturb {
        return Ok(cfg.values.clone());
    }
    if cfg.parameterisation.is_empty() {
        return Err(SimError::Unsupported(
            "--perturb needs calibration bounds ([calibration.bounds] or a paper design)".into(),
        ));
    }
    let mut rng = Rng::new(mix(seed, 1));
    let mut last = None;
    for _ in 0..50 {
        let x = cfg
            .parameterisation
            .sample(&mut rng, margin.clamp(0.0, 0.99));
        let v = cfg.parameterisation.apply(&cfg.values, &x);
        match cfg.model_at(&v) {
            Ok(model) => {
                // Keep a draw that lets most markers be seen by both cameras.
                let markers = cfg.markers_at(&v)?;
                let seen = markers
                    .iter()
                    .filter(|m| {
                        let (l, r) = model.project_pair(&m.position);
                        l.is_some() && r.is_some()
                    })
                    .count();
                if seen * 2 >= markers.len() {
                    return Ok(v);
                }
                last = Some(SimError::Unsupported(format!(
                    "a perturbed sensor shows only {seen} of {} markers",
                    markers.len()
                )));
            }
            Err(e) => last = Some(e.into()),
        }
    }
    Err(last.unwrap_or_else(|| SimError::Unsupported("no valid perturbed sensor".into())))
}

impl Simulation {
    pub fn new(cfg: &SensorConfig, config: SimConfig) -> Result<Self, SimError> {
        let values = true_values(cfg, config.perturb, config.perturb_margin, config.seed)?;
        let mut dev_rng = Rng::new(mix(config.seed, 2));
        let sensor = Arc::new(SimSensor::new(
            cfg,
            &values,
            config.shell_error,
            &mut dev_rng,
        )?);
        if let Some(t) = config.board_tilt_deg {
            if !(0.0..=30.0).contains(&t) {
                return Err(SimError::Unsupported(format!(
                    "board tilt {t} degrees: must be 0 to 30"
                )));
            }
            if t > 0.0 && !matches!(sensor.contact, RestShape::Plane { .. }) {
                return Err(SimError::Unsupported(
                    "a board tilt applies to flat contact surfaces; on a curved one the board \
                     is tangent to the surface (use 0 or leave it out)"
                        .into(),
                ));
            }
        }
        let air = sensor.model.without_refraction();
        let mut sim = Self {
            renderer: Renderer::new(sensor.clone(), config.render),
            sensor,
            frames: Vec::new(),
            air,
            config,
        };
        sim.frames = sim.script()?;
        Ok(sim)
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Largest tilt (degrees) of the boards pressed into a flat gel by this run's checkerboard
    /// scene (0: laid flat on the contact); `None` for other scenes and curved contacts, whose
    /// boards are tangent to the surface.
    pub fn board_tilt(&self) -> Option<Real> {
        (self.config.scene == Scene::Checkerboard
            && matches!(self.sensor.contact, RestShape::Plane { .. }))
        .then(|| {
            self.config
                .board_tilt_deg
                .unwrap_or_else(|| default_board_tilt(&self.sensor.config))
        })
    }

    pub fn frame_spec(&self, index: usize) -> Option<&FrameSpec> {
        self.frames.get(index).map(|f| &f.1)
    }

    /// Renders frame `index` (noise seeded from the run's seed and the index).
    pub fn render(&self, index: usize) -> Option<SimFrame> {
        let (stamp_s, spec) = self.frames.get(index)?;
        let RenderedPair { left, right } = self
            .renderer
            .render(spec, mix(self.config.seed, 1000 + index as u64));
        Some(SimFrame {
            index,
            stamp_s: *stamp_s,
            left,
            right,
            truth: self.truth(spec, index),
        })
    }

    /// The recording header for this run (`config_text`: the configuration's TOML text).
    pub fn header(&self, config_text: String, layout: Layout) -> RecordingHeader {
        let cam = self.sensor.model.camera(Side::Left);
        let (faces, contact) = self.sensor.deviations();
        let o = &self.config.render;
        let mut simulation = serde_json::json!({
            "seed": self.config.seed,
            "perturbed": self.config.perturb,
            "perturb_margin": self.config.perturb_margin,
            "noise_sigma": o.noise_sigma,
            "blur_sigma": o.blur_sigma,
            "exposure": o.exposure,
            "exposure_jitter": self.config.exposure_jitter,
            "lead_in_s": self.config.lead_in_s,
            "supersample": o.supersample,
            "fast": o.fast,
            "shell_error_rms_mm": self.sensor.deviation_rms,
            "shell_deviation": {
                "basis": "real spherical harmonics of degrees 2 and 3 (mean square 1), about each dome's centre in {S} axes",
                "surfaces": faces,
                "contact": contact,
            },
            "marker_radius_mm": self.sensor.config.markers.dot_radius(),
        });
        // What `calibrate ummr --on-contact` checks: whether the boards lie on the contact.
        if let Some(tilt) = self.board_tilt() {
            simulation["board_tilt_max_deg"] = tilt.into();
            simulation["board_depth_max_mm"] = if tilt > 0.0 {
                board_max_depth(&self.sensor.config).into()
            } else {
                0.0.into()
            };
            simulation["boards_on_contact"] = (tilt == 0.0).into();
        } else if self.config.scene == Scene::Checkerboard {
            simulation["boards_on_contact"] = false.into();
        }
        RecordingHeader {
            sensor_config: config_text,
            image: ImageSize {
                width: cam.width,
                height: cam.height,
            },
            frame_rate: self.config.frame_rate,
            layout,
            scene: Some(self.config.scene.name().to_string()),
            true_values: Some(self.sensor.values.clone()),
            simulation: Some(simulation),
        }
    }

    fn project(&self, x: &Vec3, in_air: bool) -> (Option<Vec2>, Option<Vec2>) {
        if in_air {
            self.air.project_pair(x)
        } else {
            (
                self.sensor.project(Side::Left, x),
                self.sensor.project(Side::Right, x),
            )
        }
    }

    /// The ground truth of a frame.
    pub fn truth(&self, spec: &FrameSpec, index: usize) -> FrameTruth {
        let s = &self.sensor;
        let mut t = FrameTruth {
            index,
            ..FrameTruth::default()
        };
        match &spec.view {
            View::Contact { indentation } => {
                if let Some(ind) = indentation {
                    t.indenters.push(IndenterTruth {
                        kind: ind.indenter.name().to_string(),
                        size_mm: ind.indenter.size(),
                        contact_point: ind.contact,
                        normal: ind.normal,
                        depth_mm: ind.depth,
                        shear: ind.shear,
                    });
                }
                match &spec.paint {
                    Paint::Markers => {
                        t.markers = s
                            .markers
                            .iter()
                            .map(|m| {
                                let p = indentation.as_ref().map_or(m.position, |ind| {
                                    ind.displace(&s.contact, &m.position)
                                });
                                let (left, right) = self.project(&p, false);
                                MarkerTruth {
                                    id: m.id,
                                    position: p,
                                    left,
                                    right,
                                }
                            })
                            .collect();
                    }
                    Paint::ProbeDot { center, .. } => {
                        let (left, right) = self.project(center, false);
                        let (surface_point, depth_mm) = indentation
                            .as_ref()
                            .map_or((*center, 0.0), |i| (i.contact, i.depth));
                        t.probe = Some(ProbeTruth {
                            position: *center,
                            left,
                            right,
                            depth_mm,
                            surface_point,
                        });
                    }
                    Paint::Nothing => {}
                }
            }
            View::Board {
                board,
                pose,
                in_air,
            } => {
                t.board_pose = Some(PoseTruth::new(
                    pose.rotation.to_rotation_matrix().matrix(),
                    pose.translation.vector,
                ));
                t.corners = board
                    .corners()
                    .into_iter()
                    .map(|(row, col, p)| {
                        let x = pose.transform_point(&p.into()).coords;
                        let (left, right) = self.project(&x, *in_air);
                        CornerTruth {
                            row,
                            col,
                            position: x,
                            left,
                            right,
                        }
                    })
                    .collect();
            }
        }
        t
    }

    fn frame_count(&self, natural: usize) -> usize {
        self.config
            .frames
            .or(self.config.scene.default_frames())
            .unwrap_or(natural)
    }

    /// Markers visible in both cameras at rest, for choosing positions.
    fn visible_markers(&self) -> Vec<Vec3> {
        self.sensor
            .markers
            .iter()
            .filter(|m| {
                let (l, r) = self.project(&m.position, false);
                l.is_some() && r.is_some()
            })
            .map(|m| m.position)
            .collect()
    }

    fn script(&self) -> Result<Vec<(Real, FrameSpec)>, SimError> {
        let fps = self.config.frame_rate;
        let mut rng = Rng::new(mix(self.config.seed, 3));
        let specs: Vec<FrameSpec> = match self.config.scene {
            Scene::Rest => {
                let n = self.frame_count(5);
                (0..n)
                    .map(|_| FrameSpec {
                        view: View::Contact { indentation: None },
                        paint: Paint::Markers,
                        exposure: 1.0,
                    })
                    .collect()
            }
            Scene::Press => self.script_press(&mut rng)?,
            Scene::Checkerboard => self.script_board(&mut rng, false)?,
            Scene::Air => self.script_board(&mut rng, true)?,
            Scene::Probe => self.script_probe()?,
        };
        let jitter = self.config.exposure_jitter;
        let mut erng = Rng::new(mix(self.config.seed, 4));
        Ok(specs
            .into_iter()
            .enumerate()
            .map(|(i, mut s)| {
                if jitter > 0.0 {
                    s.exposure = (1.0 + jitter * erng.normal()).max(0.05);
                }
                (i as Real / fps, s)
            })
            .collect())
    }

    /// The size of the painted region: RMS distance of the visible markers from their mean.
    fn extent(&self, pts: &[Vec3]) -> Real {
        let mean = pts.iter().sum::<Vec3>() / pts.len().max(1) as Real;
        (pts.iter().map(|p| (p - mean).norm_squared()).sum::<Real>() / pts.len().max(1) as Real)
            .sqrt()
    }

    /// Points well inside the visible marker region (within `frac` of the extent of its centre).
    fn central(&self, pts: &[Vec3], frac: Real) -> Vec<Vec3> {
        let mean = pts.iter().sum::<Vec3>() / pts.len().max(1) as Real;
        let ext = self.extent(pts);
        let c: Vec<Vec3> = pts
            .iter()
            .copied()
            .filter(|p| (p - mean).norm() <= frac * ext)
            .collect();
        if c.is_empty() {
            pts.to_vec()
        } else {
            c
        }
    }

    fn script_press(&self, rng: &mut Rng) -> Result<Vec<FrameSpec>, SimError> {
        let shape = &self.sensor.contact;
        let visible = self.visible_markers();
        if visible.is_empty() {
            return Err(SimError::Unsupported(
                "no marker is visible in both cameras".into(),
            ));
        }
        let ext = self.extent(&visible);
        let spots = self.central(&visible, 1.1);
        let dmax = max_depth(&self.sensor.config);
        let n = self.frame_count(90);
        let mut out: Vec<FrameSpec> = Vec::with_capacity(n);
        let rest = |out: &mut Vec<FrameSpec>| {
            out.push(FrameSpec {
                view: View::Contact { indentation: None },
                paint: Paint::Markers,
                exposure: 1.0,
            })
        };
        let lead_in = (self.config.lead_in_s.max(0.0) * self.config.frame_rate).round() as usize;
        for _ in 0..lead_in.max(1) {
            rest(&mut out);
        }
        let mut k = 0usize;
        while out.len() < n {
            let indenter = if k % 3 == 2 {
                let r = ext * rng.range(0.12, 0.2);
                Indenter::Flat {
                    radius: r,
                    fillet: 0.3 * r,
                }
            } else {
                Indenter::Sphere {
                    radius: ext * rng.range(0.3, 0.6),
                }
            };
            let at = spots[rng.below(spots.len())];
            let depth = dmax * rng.range(0.5, 1.0);
            // Every third press is fast (two frames down); others ease in over 6 to 12 frames.
            let fast = k % 3 == 1;
            let down = if fast { 2 } else { 6 + rng.below(7) };
            let hold = 3 + rng.below(6);
            let up = if fast { 2 } else { 4 + rng.below(5) };
            let (e1, e2) = tangent_basis(&shape.normal(&shape.retract(&at)));
            let ang = rng.range(0.0, std::f64::consts::TAU);
            let slide_dir = e1 * ang.cos() + e2 * ang.sin();
            let slide = if k % 2 == 0 { 1.0 } else { 0.0 };
            let total = down + hold + up;
            for f in 0..total {
                if out.len() >= n {
                    break;
                }
                let (d, sh) = if f < down {
                    (depth * ease((f + 1) as Real / down as Real), 0.0)
                } else if f < down + hold {
                    (depth, slide * ((f - down + 1) as Real / hold as Real))
                } else {
                    let g = (f - down - hold + 1) as Real / (up + 1) as Real;
                    (depth * (1.0 - ease(g)), slide)
                };
                let probe = Indentation::new(shape, indenter, at, d, Vec3::zeros())?;
                let shear = slide_dir * (sh * 0.35 * probe.contact_radius());
                let ind = Indentation::new(shape, indenter, at, d, shear)?;
                out.push(FrameSpec {
                    view: View::Contact {
                        indentation: Some(ind),
                    },
                    paint: Paint::Markers,
                    exposure: 1.0,
                });
            }
            // A fast move: the next press starts elsewhere right away, or after a rest frame.
            if k % 3 != 1 && out.len() < n {
                rest(&mut out);
            }
            k += 1;
        }
        out.truncate(n);
        Ok(out)
    }

    /// The board pressed into the gel, or (`in_air`) the one held before the bare cameras.
    fn board(&self, in_air: bool) -> Result<Board, SimError> {
        let cfg = &self.sensor.config;
        let b = if in_air { cfg.air_board } else { cfg.board }.ok_or_else(|| {
            SimError::Unsupported(
                "this configuration has no [calibration] board = { cols, rows, square }".into(),
            )
        })?;
        Ok(Board {
            squares_x: b.squares_x,
            squares_y: b.squares_y,
            square: b.square,
            border: b.square,
        })
    }

    fn corners_visible(&self, board: &Board, pose: &Iso3, in_air: bool) -> bool {
        board.corners().iter().all(|(_, _, p)| {
            let x = pose.transform_point(&(*p).into()).coords;
            let (l, r) = self.project(&x, in_air);
            l.is_some() && r.is_some()
        })
    }

    /// Whether a board pose (in air, or pressed into the gel) gives a view the checkerboard
    /// detector takes in both images:
    /// image around the outermost corners for `AIR_MARGIN_SQUARES` squares every way (a board
    /// cut by the image edge is rejected as partial), and, for a half-turn symmetric board, one
    /// candidate for corner (0,0) clearly nearer the image's top-left than the other (the
    /// detector's ordering rule; else it rejects the view as ambiguous).
    fn pose_usable(&self, board: &Board, pose: &Iso3, in_air: bool) -> bool {
        // From the pattern's edge, which is one square beyond the outermost corners.
        let e = (AIR_MARGIN_SQUARES - 1.0) * board.square;
        let (w, h) = (board.width(), board.height());
        let k = 8;
        let outline = (0..=k).flat_map(|i| {
            let t = i as Real / k as Real;
            let (x, y) = (-e + t * (w + 2.0 * e), -e + t * (h + 2.0 * e));
            [
                Vec3::new(x, -e, 0.0),
                Vec3::new(x, h + e, 0.0),
                Vec3::new(-e, y, 0.0),
                Vec3::new(w + e, y, 0.0),
            ]
        });
        let project = |p: Vec3| self.project(&pose.transform_point(&p.into()).coords, in_air);
        if !outline.into_iter().all(|p| {
            let (l, r) = project(p);
            l.is_some() && r.is_some()
        }) {
            return false;
        }
        // Symmetric under a half turn when the inner corners' sum is even.
        let (nc, nr) = board.inner_corners();
        if (nc + nr) % 2 == 1 {
            return true;
        }
        // The candidates for corner (0,0): the grid's two ends (all four corners for a square
        // grid, which is symmetric under a quarter turn too).
        let sq = board.square;
        let at = |c: u32, r: u32| Vec3::new(c as Real * sq, r as Real * sq, 0.0);
        let mut candidates = vec![at(1, 1), at(nc, nr)];
        if nc == nr {
            candidates.extend([at(nc, 1), at(1, nr)]);
        }
        for side in 0..2 {
            let px = |p: Vec3| {
                let (l, r) = project(p);
                if side == 0 {
                    l
                } else {
                    r
                }
            };
            let (Some(a), Some(b)) = (px(at(1, 1)), px(at(2, 1))) else {
                return false;
            };
            let spacing = (b - a).norm();
            let mut d: Vec<Real> = candidates
                .iter()
                .filter_map(|c| px(*c).map(|q| q.norm()))
                .collect();
            d.sort_by(Real::total_cmp);
            if d.len() < candidates.len() || d[1] - d[0] < AIR_ORDER_CLEARANCE * spacing {
                return false;
            }
        }
        true
    }

    fn script_board(&self, rng: &mut Rng, in_air: bool) -> Result<Vec<FrameSpec>, SimError> {
        let board = self.board(in_air)?;
        let n = self.frame_count(if in_air { 20 } else { 15 });
        let centre_b = Vec3::new(0.5 * board.width(), 0.5 * board.height(), 0.0);
        let mut out = Vec::with_capacity(n);
        let shape = &self.sensor.contact;
        let visible = if in_air {
            Vec::new()
        } else {
            self.visible_markers()
        };
        if !in_air && visible.is_empty() {
            return Err(SimError::Unsupported(
                "the contact surface is not visible in both cameras".into(),
            ));
        }
        if !in_air && !shape.can_deform() {
            return Err(SimError::Unsupported(
                "a board can only be pressed onto plane, sphere or ellipsoid contact surfaces"
                    .into(),
            ));
        }
        let cam = *self.sensor.model.camera(Side::Left);
        let flat = matches!(shape, RestShape::Plane { .. });
        let tilt_max = self.board_tilt().unwrap_or(0.0).to_radians();
        let (mut tries, max_tries) = (0usize, 400 * n.max(1));
        while out.len() < n {
            tries += 1;
            if tries > max_tries {
                return Err(SimError::Unsupported(format!(
                    "found only {} of {n} board poses with every corner visible in both cameras",
                    out.len()
                )));
            }
            let spin = rng.range(0.0, std::f64::consts::TAU);
            let pose = if in_air {
                // A person waving the board in front of the cameras: filling much of the image,
                // its centre up to 30% of the image off-centre (views towards the edges, where the
                // distortion shows, decouple it from the stereo rotation: with centres within
                // 12.5%, the Tip's 7 x 5 board gave the rotation to only 0.013 degrees), tilted by
                // 10 to 40 degrees about a random in-plane axis. Poses the detector would reject
                // are drawn again (`pose_usable`), so every view counts in both cameras.
                // Wider ranges did not pay on the Tip (measured with a margin of four squares):
                // tilts of 25 to 55 degrees cost corner accuracy (up to 0.07 px) for no better
                // rotation, and offsets up to 45% with boards of 35 to 60% gave the same
                // rotation std (0.013 to 0.017 degrees), the margin in both images keeping the
                // accepted centres within about 40%.
                let frac = rng.range(0.55, 0.85);
                let diag =
                    (board.width() + 2.0 * board.border).hypot(board.height() + 2.0 * board.border);
                let z = cam.fx * diag / (frac * cam.width.min(cam.height) as Real * 1.3);
                let off = Vec3::new(
                    rng.range(-0.3, 0.3) * z * cam.width as Real / cam.fx,
                    rng.range(-0.3, 0.3) * z * cam.height as Real / cam.fy,
                    0.0,
                );
                let tilt_axis = rng.range(0.0, std::f64::consts::TAU);
                let tilt = rng.range(10.0f64, 40.0).to_radians();
                let rot = Rot3::from_axis_angle(
                    &nalgebra::Unit::new_normalize(Vec3::new(
                        tilt_axis.cos(),
                        tilt_axis.sin(),
                        0.0,
                    )),
                    tilt,
                ) * Rot3::from_axis_angle(&Vec3::z_axis(), spin);
                let base = self.sensor.model.rig().translation * 0.5;
                let centre = Vec3::new(base.x, base.y, 0.0) + off + Vec3::new(0.0, 0.0, z);
                let q = UnitQuat::from_rotation_matrix(&rot);
                Iso3::from_parts(Translation3::from(centre - q * centre_b), q)
            } else {
                let at = visible[rng.below(visible.len())];
                let c = shape.retract(&at);
                let nrm = shape.normal(&c);
                let (e1, e2) = tangent_basis(&nrm);
                let ex = e1 * spin.cos() + e2 * spin.sin();
                let ey = nrm.cross(&ex);
                let rot = Mat3::from_columns(&[ex, ey, nrm]);
                let mut q = UnitQuat::from_rotation_matrix(&Rot3::from_matrix_unchecked(rot));
                let (w, h) = (board.width(), board.height());
                let squares = [
                    Vec3::zeros(),
                    Vec3::new(w, 0.0, 0.0),
                    Vec3::new(w, h, 0.0),
                    Vec3::new(0.0, h, 0.0),
                ];
                let guard = 0.85 * self.gel_thickness(&c, &nrm);
                let mut depth: Real = 0.0;
                if flat && tilt_max > 0.0 {
                    // Pressed in at a tilt, as a hand does: a board parallel to the plate cannot
                    // show the gel's index, a tilted one spans depths a wrong index stretches.
                    let phi = rng.range(0.0, std::f64::consts::TAU);
                    let axis = nalgebra::Unit::new_normalize(e1 * phi.cos() + e2 * phi.sin());
                    let mut tilt = rng.range(0.0, tilt_max);
                    let limit = board_max_depth(&self.sensor.config).min(guard);
                    // Depths below the rest plane at no press: every square corner in contact
                    // needs the shallowest at 0 or deeper, the border's deepest within `limit`.
                    let below = |q: &UnitQuat, p: &Vec3| -(q * (p - centre_b)).dot(&nrm);
                    let span = |q: &UnitQuat| {
                        let deepest = board
                            .outline()
                            .iter()
                            .map(|p| below(q, p))
                            .fold(Real::NEG_INFINITY, Real::max);
                        let shallowest = squares
                            .iter()
                            .map(|p| below(q, p))
                            .fold(Real::INFINITY, Real::min);
                        (deepest - shallowest, shallowest)
                    };
                    let mut tilted = UnitQuat::from_axis_angle(&axis, tilt) * q;
                    let (mut sp, _) = span(&tilted);
                    if sp > limit {
                        // Depths about an in-plane axis grow as sin(tilt): the largest that fits.
                        tilt = (limit / sp * tilt.sin()).min(1.0).asin();
                        tilted = UnitQuat::from_axis_angle(&axis, tilt) * q;
                        sp = span(&tilted).0;
                    }
                    let press = rng.range(0.0, (limit - sp).clamp(0.0, BOARD_PRESS_MM));
                    q = tilted;
                    depth = press - span(&q).1;
                } else {
                    // Press deep enough that the squares (all corners) touch the gel.
                    for p in squares {
                        let x = c + q * (p - centre_b);
                        let below = shape.retract(&x);
                        depth = depth.max((x - below).dot(&nrm));
                    }
                    if !flat {
                        depth += 0.02;
                    }
                }
                if depth > guard {
                    continue;
                }
                let origin = c - nrm * depth - q * centre_b;
                Iso3::from_parts(Translation3::from(origin), q)
            };
            // Tilted boards are posed for the detector as in-air ones are (boards laid flat keep
            // today's poses, of which the detector rejects about one in fifteen).
            let checked = in_air || (flat && tilt_max > 0.0);
            if !self.corners_visible(&board, &pose, in_air)
                || (checked && !self.pose_usable(&board, &pose, in_air))
            {
                continue;
            }
            out.push(FrameSpec {
                view: View::Board {
                    board,
                    pose,
                    in_air,
                },
                paint: Paint::Nothing,
                exposure: 1.0,
            });
        }
        // How often the drawn poses pass: a board too large for the margin shows here first.
        tracing::debug!(
            "{} board poses: {n} of {tries} drawn usable",
            if in_air { "in-air" } else { "pressed" }
        );
        Ok(out)
    }

    /// Thickness of the gel at a contact point: distance along the inward normal to the last
    /// refracting interface (infinite if it cannot be found).
    fn gel_thickness(&self, c: &Vec3, n: &Vec3) -> Real {
        self.sensor
            .model
            .stack
            .interfaces
            .last()
            .and_then(|i| {
                i.surface
                    .intersect(&crate::geometry::Ray::new(*c, -n))
                    .map(|h| h.t)
            })
            .unwrap_or(Real::INFINITY)
    }

    /// The probe grid: points over the visible surface, each pressed through the paper's depths.
    pub fn probe_points(&self) -> Vec<Vec3> {
        let shape = &self.sensor.contact;
        let visible = self.visible_markers();
        if visible.is_empty() {
            return Vec::new();
        }
        let mean = visible.iter().sum::<Vec3>() / visible.len() as Real;
        let c = shape.retract(&mean);
        let n = shape.normal(&c);
        let (e1, e2) = tangent_basis(&n);
        // Spread of the visible region along the two tangent directions.
        let spread = |e: &Vec3| {
            visible
                .iter()
                .map(|p| (p - c).dot(e).abs())
                .fold(0.0, Real::max)
        };
        let (sx, sy) = (spread(&e1), spread(&e2));
        let mut pts = Vec::new();
        let (nx, ny) = (5, 4);
        for j in 0..ny {
            for i in 0..nx {
                let fx = (i as Real / (nx - 1) as Real - 0.5) * 1.4;
                let fy = (j as Real / (ny - 1) as Real - 0.5) * 1.4;
                let p = shape.retract(&(c + e1 * (fx * sx) + e2 * (fy * sy)));
                pts.push(p);
            }
        }
        let dmax = *probe_depths(&self.sensor.config).last().unwrap_or(&0.0);
        pts.into_iter()
            .filter(|p| {
                let nrm = shape.normal(p);
                [0.0, dmax].iter().all(|d| {
                    let (l, r) = self.project(&(p - nrm * *d), false);
                    l.is_some() && r.is_some()
                })
            })
            .collect()
    }

    fn script_probe(&self) -> Result<Vec<FrameSpec>, SimError> {
        let shape = &self.sensor.contact;
        let pts = self.probe_points();
        if pts.is_empty() {
            return Err(SimError::Unsupported(
                "no probe point is visible in both cameras".into(),
            ));
        }
        let depths = probe_depths(&self.sensor.config);
        let mut out = Vec::new();
        for p in &pts {
            for &d in &depths {
                let ind = Indentation::new(
                    shape,
                    Indenter::Sphere { radius: 2.0 },
                    *p,
                    d,
                    Vec3::zeros(),
                )?;
                let center = ind.contact - ind.normal * d;
                out.push(FrameSpec {
                    view: View::Contact {
                        indentation: Some(ind),
                    },
                    paint: Paint::ProbeDot {
                        center,
                        radius: 0.3,
                    },
                    exposure: 1.0,
                });
            }
        }
        let n = self.frame_count(out.len()).min(out.len());
        out.truncate(n);
        Ok(out)
    }
}

/// Image around an in-air board's outermost corners, in squares: two, the outer squares and the
/// board's one-square white border, so the whole board is in both images. More costs the views
/// the image's edges, where `reconstruct` needs the distortion: on Palm2.0 (seed 1, 20 views) the
/// calibrated rig then reconstructs points in the gel to 0.044 mm with 3 squares and 0.119 mm
/// with 4, against 0.017 mm with 2, and the rotation's std rises from 0.0075 to 0.0095 degrees.
const AIR_MARGIN_SQUARES: Real = 2.0;

/// How much nearer the image's top-left (in grid spacings) one candidate for a symmetric board's
/// corner (0,0) must be than the others; the detector rejects views under one spacing.
const AIR_ORDER_CLEARANCE: Real = 2.0;

/// Smooth 0 -> 1 ease (cubic).
fn ease(x: Real) -> Real {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}
