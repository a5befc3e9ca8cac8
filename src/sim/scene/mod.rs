//! Scenes: scripted frame sequences (what presses where, where a board lies) and their ground truth.
//!
//! The runner is here: the scene names and settings, the true sensor of a run, rendering a
//! frame and its truth, and the choice of script. Each scene's script is a module of its own:
//! `press` (indenters pressing and sliding), `board` (a checkerboard pressed into the gel or held
//! in air) and `probe` (the probe dot over a grid at the paper's depths); the rest scene's script
//! is a run of untouched frames, written where the scripts are chosen.

mod board;
mod press;
mod probe;

pub use board::{board_max_depth, default_board_tilt};

use super::render::{FrameSpec, Paint, RenderOptions, RenderedPair, Renderer, View};
use super::sensor::{RestShape, SimSensor};
use super::SimError;
use crate::config::SensorConfig;
use crate::geometry::math::{Real, Rng, Vec2, Vec3};
use crate::geometry::{Side, StereoModel};
use crate::recording::{
    CornerTruth, FrameTruth, GrayImage, ImageSize, IndenterTruth, Layout, MarkerTruth, PoseTruth,
    ProbeTruth, RecordingHeader,
};
use crate::sensor::{PaperDesign, Values};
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

    /// Whether its frames show the configuration's markers (the gel unpainted under a board,
    /// no gel in air, the probe's dot instead).
    pub fn shows_markers(self) -> bool {
        match self {
            Scene::Rest | Scene::Press => true,
            Scene::Checkerboard | Scene::Air | Scene::Probe => false,
        }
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
}
