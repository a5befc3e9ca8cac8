//! Small synthetic marker images drawn directly in pixel space, with exact centres: dark
//! anti-aliased ellipses (supersampled coverage) on a vignetted, unevenly lit bright background
//! with Gaussian noise, like the simulator's renderer but without any geometry.

#![allow(dead_code)]

use gelstereo::geometry::Rng;
use image::GrayImage;

/// Albedo of a marker against the gel's 1.
pub const MARKER_ALBEDO: f64 = 0.16;
/// Grey level of bare gel at the image centre.
pub const LEVEL: f64 = 218.0;
/// Supersampling grid of edge pixels.
const SS: usize = 8;

/// An ellipse: centre, semi-axes, angle of the first axis (radians), albedo.
#[derive(Clone, Copy, Debug)]
pub struct Ellipse {
    pub x: f64,
    pub y: f64,
    pub a: f64,
    pub b: f64,
    pub angle: f64,
    pub albedo: f64,
}

impl Ellipse {
    pub fn disk(x: f64, y: f64, r: f64) -> Self {
        Self {
            x,
            y,
            a: r,
            b: r,
            angle: 0.0,
            albedo: MARKER_ALBEDO,
        }
    }
    fn inside(&self, u: f64, v: f64) -> bool {
        let (s, c) = self.angle.sin_cos();
        let (du, dv) = (u - self.x, v - self.y);
        let p = (du * c + dv * s) / self.a;
        let q = (-du * s + dv * c) / self.b;
        p * p + q * q <= 1.0
    }
}

/// Lighting of the background: vignetting 1 / (1 + k r^2)^2 and a linear gradient.
#[derive(Clone, Copy, Debug)]
pub struct Light {
    pub level: f64,
    pub vignette: f64,
    pub gradient: [f64; 2],
}

impl Default for Light {
    fn default() -> Self {
        Self {
            level: LEVEL,
            vignette: 0.32,
            gradient: [0.10, -0.06],
        }
    }
}

impl Light {
    pub fn at(&self, u: f64, v: f64, w: u32, h: u32) -> f64 {
        let (cx, cy) = (0.5 * (w as f64 - 1.0), 0.5 * (h as f64 - 1.0));
        let hd = (cx * cx + cy * cy).sqrt();
        let (x, y) = ((u - cx) / hd, (v - cy) / hd);
        let vig = 1.0 / (1.0 + self.vignette * (x * x + y * y)).powi(2);
        let grad = 1.0 + self.gradient[0] * (u - cx) / cx + self.gradient[1] * (v - cy) / cy;
        self.level * vig * grad
    }
}

/// Renders ellipses (which must not overlap) with noise `sigma` (grey levels).
pub fn render(
    w: u32,
    h: u32,
    light: &Light,
    ellipses: &[Ellipse],
    sigma: f64,
    seed: u64,
) -> GrayImage {
    let mut albedo = vec![1.0f64; (w * h) as usize];
    for e in ellipses {
        let r = e.a.max(e.b) + 1.5;
        let (u0, u1) = (
            (e.x - r).floor().max(0.0) as u32,
            ((e.x + r).ceil() as u32).min(w - 1),
        );
        let (v0, v1) = (
            (e.y - r).floor().max(0.0) as u32,
            ((e.y + r).ceil() as u32).min(h - 1),
        );
        for v in v0..=v1 {
            for u in u0..=u1 {
                let mut cover = 0usize;
                for sy in 0..SS {
                    for sx in 0..SS {
                        let du = (sx as f64 + 0.5) / SS as f64 - 0.5;
                        let dv = (sy as f64 + 0.5) / SS as f64 - 0.5;
                        cover += e.inside(u as f64 + du, v as f64 + dv) as usize;
                    }
                }
                let c = cover as f64 / (SS * SS) as f64;
                albedo[(v * w + u) as usize] -= c * (1.0 - e.albedo);
            }
        }
    }
    let mut rng = Rng::new(seed);
    let mut img = GrayImage::new(w, h);
    for v in 0..h {
        for u in 0..w {
            let val = light.at(u as f64, v as f64, w, h) * albedo[(v * w + u) as usize]
                + sigma * rng.normal();
            img.put_pixel(u, v, image::Luma([val.round().clamp(0.0, 255.0) as u8]));
        }
    }
    img
}

/// About `n` markers on a jittered grid of `pitch` pixels over the image (away from the border),
/// radii in [r_lo, r_hi], elongation up to `max_stretch`, random sub-pixel offsets.
pub fn marker_field(
    w: u32,
    h: u32,
    pitch: f64,
    r_lo: f64,
    r_hi: f64,
    max_stretch: f64,
    seed: u64,
) -> Vec<Ellipse> {
    let mut rng = Rng::new(seed);
    let mut out = Vec::new();
    let margin = pitch * 0.75;
    let mut y = margin;
    while y < h as f64 - margin {
        let mut x = margin;
        while x < w as f64 - margin {
            let r = rng.range(r_lo, r_hi);
            let s = rng.range(1.0, max_stretch);
            out.push(Ellipse {
                x: x + rng.range(-0.5, 0.5),
                y: y + rng.range(-0.5, 0.5),
                a: r,
                b: r / s,
                angle: rng.range(0.0, std::f64::consts::PI),
                albedo: MARKER_ALBEDO,
            });
            x += pitch;
        }
        y += pitch;
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Simulated frames (the simulator's renderer, with exact truth).

use gelstereo::config::SensorConfig;
use gelstereo::geometry::{Side, Vec2};
use gelstereo::recording::FrameTruth;
use gelstereo::sensor::Values;
use gelstereo::sim::{RenderOptions, Scene, SimConfig, SimFrame, Simulation};
use gelstereo::track::identify::project_any;

/// A marker whose centre is at least this far inside the frame is wholly in view (the largest
/// dots of the four designs are under 6 px in semi-axis).
pub const FULLY_IN_VIEW_PX: f64 = 8.0;

pub fn config(design: &str) -> SensorConfig {
    SensorConfig::builtin(design).expect("built-in design")
}

/// A simulation of `scene` at the simulator's default rendering (noise 2 grey levels).
pub fn simulation(
    cfg: &SensorConfig,
    scene: Scene,
    frames: usize,
    seed: u64,
    perturb: bool,
    fast: bool,
) -> Simulation {
    let sc = SimConfig {
        scene,
        frames: Some(frames),
        seed,
        perturb,
        perturb_margin: 0.0,
        render: RenderOptions {
            fast,
            ..RenderOptions::default()
        },
        ..SimConfig::default()
    };
    Simulation::new(cfg, sc).expect("simulation")
}

/// One rest frame of a sensor whose true values are `values` (the configuration's nominal ones
/// when `None`).
pub fn rest_frame(
    cfg: &SensorConfig,
    values: Option<&Values>,
    seed: u64,
) -> (Simulation, SimFrame) {
    let mut c = cfg.clone();
    if let Some(v) = values {
        c.values = v.clone();
    }
    let sim = simulation(&c, Scene::Rest, 1, seed, false, false);
    let f = sim.render(0).expect("frame 0");
    (sim, f)
}

pub fn truth_px(m: &gelstereo::recording::MarkerTruth, side: Side) -> Option<Vec2> {
    match side {
        Side::Left => m.left,
        Side::Right => m.right,
    }
}

pub fn fully_in_view(p: &Vec2, w: u32, h: u32) -> bool {
    p.x >= FULLY_IN_VIEW_PX
        && p.y >= FULLY_IN_VIEW_PX
        && p.x <= w as f64 - 1.0 - FULLY_IN_VIEW_PX
        && p.y <= h as f64 - 1.0 - FULLY_IN_VIEW_PX
}

/// Every marker's centre in one image of a simulated frame: the truth's, and where the truth has
/// none (its forward projection did not converge, which happens for a few BioTip markers) the
/// projection found by search with the true model. Used to tell a false detection from a marker
/// the truth file omits.
pub fn all_marker_pixels(sim: &Simulation, truth: &FrameTruth, side: Side) -> Vec<(u32, Vec2)> {
    truth
        .markers
        .iter()
        .filter_map(|m| {
            truth_px(m, side)
                .or_else(|| project_any(&sim.sensor.model, side, &m.position))
                .map(|p| (m.id, p))
        })
        .collect()
}
