//! The image renderer: every pixel traced through the layer stack to where its ray ends (the
//! contact surface, deformed or not, or a board), shaded, supersampled where it matters, then blur,
//! exposure, Gaussian sensor noise and 8-bit quantisation.
//!
//! # Shading
//! Intensity = lighting(pixel) x exposure x albedo(surface point) x relief(normal). Lighting is a
//! smooth vignetting (`1 / (1 + k r^2)^2`, r the distance from the image centre over the half
//! diagonal) times a linear illumination gradient. Albedo is the paint: markers are dark disks ON
//! the surface, shaded by the 3D distance of the material (rest) point seen from the marker's
//! centre, so an obliquely seen dot images as an ellipse; boards are checkerboards with a white
//! border. Relief brightens or darkens a deformed surface by how its normal turns towards or away
//! from a light (exactly 1 at rest).
//!
//! # Anti-aliasing
//! A first pass traces each pixel centre; the footprint of a pixel on the painted surface is the
//! largest distance between its point and its four neighbours'. A pixel whose point is farther than
//! that from any paint edge is uniform and keeps its centre value. Other pixels are supersampled on
//! an S x S grid, each sample's paint edge smoothed over its own footprint (a linear ramp, the box
//! filter of a straight edge). With S = 1 (fast mode) the centre's edge is smoothed over the whole
//! pixel footprint: analytic anti-aliasing.
//!
//! # Fast mode
//! The rest image (noise-free, full quality) is rendered once per side and paint. A frame then
//! re-renders only the pixels whose ray in the gel passes near the indentation (the displacement has
//! compact support, so the others see exactly the rest surface), at S = 1.

use super::deform::{affected, intersect_deformed_warm, segment_distance, Indentation, Warm};
use super::sensor::{RestShape, SimSensor};
use crate::config::sensor::BoardSpec;
use crate::geometry::math::{Iso3, Ray, Real, Rng, Vec3};
use crate::geometry::Side;
use crate::recording::GrayImage;
use crate::sensor::Marker;
use rayon::prelude::*;
use std::sync::{Arc, Mutex};

/// Albedo of unpainted gel (the bright background).
const GEL: Real = 1.0;
/// Albedo of a marker.
const MARKER: Real = 0.16;
/// Albedo of a board's black squares and its white paper.
const BOARD_BLACK: Real = 0.1;
const BOARD_WHITE: Real = 0.97;
/// Albedo seen beyond a board (through the gel, or the room in air).
const BEYOND_BOARD: Real = 0.42;
/// Intensity of pixels whose ray does not get through the layers (the housing).
const HOUSING: Real = 6.0;

/// Renderer settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderOptions {
    /// Supersampling grid S (S x S samples in edge pixels); 1 is analytic anti-aliasing only.
    pub supersample: u32,
    /// Gaussian sensor noise (grey levels).
    pub noise_sigma: Real,
    /// Gaussian blur (pixels), 0 for none.
    pub blur_sigma: Real,
    /// Exposure multiplier.
    pub exposure: Real,
    /// Fast mode: cached rest image, S = 1 where the gel deforms.
    pub fast: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            supersample: 3,
            noise_sigma: 2.0,
            blur_sigma: 0.0,
            exposure: 1.0,
            fast: false,
        }
    }
}

/// Illumination of one camera's view.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Lighting {
    /// Grey level of unpainted gel at the image centre at exposure 1.
    pub level: Real,
    /// Vignetting strength k.
    pub vignette: Real,
    /// Illumination gradient per half image (x, y).
    pub gradient: [Real; 2],
    /// Direction from the surface towards the light (camera frame), for relief.
    pub light: Vec3,
    /// Strength of the relief shading.
    pub relief: Real,
}

impl Lighting {
    pub fn for_side(side: Side) -> Self {
        let gradient = match side {
            Side::Left => [0.10, -0.06],
            Side::Right => [-0.08, -0.07],
        };
        Self {
            level: 218.0,
            vignette: 0.32,
            gradient,
            light: Vec3::new(0.35, -0.45, -1.0).normalize(),
            relief: 1.3,
        }
    }

    fn at(&self, u: Real, v: Real, w: u32, h: u32) -> Real {
        let (cx, cy) = (0.5 * (w as Real - 1.0), 0.5 * (h as Real - 1.0));
        let hd = (cx * cx + cy * cy).sqrt();
        let (x, y) = ((u - cx) / hd, (v - cy) / hd);
        let r2 = x * x + y * y;
        let vig = 1.0 / (1.0 + self.vignette * r2).powi(2);
        let grad = 1.0 + self.gradient[0] * (u - cx) / cx + self.gradient[1] * (v - cy) / cy;
        self.level * vig * grad
    }

    fn relief(&self, rest: &Vec3, deformed: &Vec3) -> Real {
        let c0 = (-rest).dot(&self.light);
        let c1 = (-deformed).dot(&self.light);
        (1.0 + self.relief * (c1 - c0)).clamp(0.25, 1.8)
    }
}

/// A checkerboard: the configuration's board (`spec`: squares and their size) with a white
/// border `border` mm wide.
/// Board frame: origin at the top-left corner of the squares, x along columns, y along rows, z the
/// board normal. Inner corner (row, col) is at ((col + 1) square, (row + 1) square, 0).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Board {
    pub spec: BoardSpec,
    pub border: Real,
}

impl Board {
    fn size(&self) -> (Real, Real) {
        (self.width(), self.height())
    }
    pub fn width(&self) -> Real {
        self.spec.squares_x as Real * self.square()
    }
    pub fn height(&self) -> Real {
        self.spec.squares_y as Real * self.square()
    }
    /// The side of a square (mm).
    pub fn square(&self) -> Real {
        self.spec.square
    }

    /// Inner corners as (row, col, board-frame point).
    pub fn corners(&self) -> Vec<(u32, u32, Vec3)> {
        let mut out = Vec::new();
        let (nx, ny) = self.spec.inner_corners();
        for r in 0..ny {
            for c in 0..nx {
                out.push((
                    r,
                    c,
                    Vec3::new(
                        (c + 1) as Real * self.square(),
                        (r + 1) as Real * self.square(),
                        0.0,
                    ),
                ));
            }
        }
        out
    }
    /// The outline of the board including its border (board frame).
    pub fn outline(&self) -> [Vec3; 4] {
        let b = self.border;
        let (w, h) = (self.width(), self.height());
        [
            Vec3::new(-b, -b, 0.0),
            Vec3::new(w + b, -b, 0.0),
            Vec3::new(w + b, h + b, 0.0),
            Vec3::new(-b, h + b, 0.0),
        ]
    }

    /// Albedo at a board-frame point with edges smoothed over `w` mm, and the distance to the
    /// nearest edge.
    fn shade(&self, x: Real, y: Real, w: Real) -> (Real, Real) {
        let (bw, bh) = (self.width(), self.height());
        let b = self.border;
        // Near the horizon of a tilted board the footprint explodes; no edge is wider than a square.
        let w = w.min(self.square());
        // Box-filtered indicator of an interval, and the distance to its ends.
        let ramp = |d: Real| {
            if w <= 0.0 {
                if d >= 0.0 {
                    1.0
                } else {
                    0.0
                }
            } else {
                (0.5 + d / w).clamp(0.0, 1.0)
            }
        };
        let din = |x: Real, lo: Real, hi: Real| (x - lo).min(hi - x);
        let (ox, oy) = (din(x, -b, bw + b), din(y, -b, bh + b));
        let (ix, iy) = (din(x, 0.0, bw), din(y, 0.0, bh));
        let outer = ramp(ox) * ramp(oy);
        let inner = ramp(ix) * ramp(iy);
        // |min(dx, dy)| is a lower bound of the distance to a rectangle's outline.
        let mut edge = ox.min(oy).abs().min(ix.min(iy).abs());
        // Smoothed square wave along one axis: +-1 by the parity of the square.
        let wave = |x: Real| -> (Real, Real) {
            let s = x / self.square();
            let k = s.floor();
            let f = s - k;
            let p = if (k as i64).rem_euclid(2) == 0 {
                1.0
            } else {
                -1.0
            };
            let dist = f.min(1.0 - f) * self.square();
            let v = if w <= 0.0 {
                p
            } else {
                p * (2.0 * dist / w).min(1.0)
            };
            (v, dist)
        };
        // The squares' parity is taken inside the squares area, so its boundary with the white
        // border is a single edge (no half-grey line where a white square meets the border).
        let inside = |x: Real, hi: Real| x.clamp(0.5 * w.min(hi), hi - 0.5 * w.min(hi));
        let (sx, ex) = wave(inside(x, bw));
        let (sy, ey) = wave(inside(y, bh));
        if ix > 0.0 && iy > 0.0 {
            edge = edge.min(ex).min(ey);
        }
        // Square (i, j) is black when i + j is even: sx sy = +1.
        let checker = BOARD_BLACK + (BOARD_WHITE - BOARD_BLACK) * 0.5 * (1.0 - sx * sy);
        let on_board = inner * checker + (1.0 - inner) * BOARD_WHITE;
        (
            outer * on_board + (1.0 - outer) * BEYOND_BOARD,
            edge.max(0.0),
        )
    }
}

/// Where the rays of a frame end.
#[derive(Clone, Debug, PartialEq)]
pub enum View {
    /// The outer gel surface, pressed by an indenter or not.
    Contact { indentation: Option<Indentation> },
    /// A board pressed onto the gel (`in_air = false`: rays end on the board plane where the
    /// board touches, on the gel elsewhere), or seen by the bare cameras (`in_air = true`).
    Board {
        board: Board,
        /// Board frame to left camera frame.
        pose: Iso3,
        in_air: bool,
    },
}

fn board_of(view: &View) -> Board {
    match view {
        View::Board { board, .. } => *board,
        View::Contact { .. } => Board {
            spec: BoardSpec {
                squares_x: 0,
                squares_y: 0,
                square: 1.0,
            },
            border: 0.0,
        },
    }
}

/// What is painted on the contact surface.
#[derive(Clone, Debug, PartialEq)]
pub enum Paint {
    /// The configuration's markers.
    Markers,
    /// A dark dot of `radius` mm on the probe tip, centred at a deformed-frame point.
    ProbeDot { center: Vec3, radius: Real },
    /// Nothing (an unpainted gel).
    Nothing,
}

/// One frame to render.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameSpec {
    pub view: View,
    pub paint: Paint,
    /// Exposure multiplier for this frame (times the renderer's).
    pub exposure: Real,
}

/// A rendered stereo pair.
#[derive(Clone, Debug)]
pub struct RenderedPair {
    pub left: GrayImage,
    pub right: GrayImage,
}

/// Spatial index of marker centres: a dense grid of cells twice the search radius, so every
/// centre within the search radius of a point lies in the 2 x 2 x 2 block of cells nearest it.
#[derive(Clone, Debug)]
struct MarkerIndex {
    radius: Real,
    search: Real,
    cell: Real,
    min: Vec3,
    dims: [usize; 3],
    starts: Vec<u32>,
    points: Vec<Vec3>,
}

impl MarkerIndex {
    fn new(markers: &[Marker], radius: Real) -> Self {
        // Edge distances beyond 0.5 mm only need to say "more than any pixel footprint".
        let search = radius + 0.5;
        let cell = 2.0 * search;
        let mut min = Vec3::repeat(Real::INFINITY);
        let mut max = Vec3::repeat(Real::NEG_INFINITY);
        for m in markers {
            min = min.inf(&m.position);
            max = max.sup(&m.position);
        }
        if markers.is_empty() {
            min = Vec3::zeros();
            max = Vec3::zeros();
        }
        min -= Vec3::repeat(cell);
        let dims: [usize; 3] =
            std::array::from_fn(|i| (((max[i] + cell - min[i]) / cell).ceil() as usize).max(1) + 1);
        let idx = |p: &Vec3| -> usize {
            let c: [usize; 3] = std::array::from_fn(|i| ((p[i] - min[i]) / cell) as usize);
            (c[2] * dims[1] + c[1]) * dims[0] + c[0]
        };
        let n = dims[0] * dims[1] * dims[2];
        let mut counts = vec![0u32; n + 1];
        for m in markers {
            counts[idx(&m.position) + 1] += 1;
        }
        for i in 0..n {
            counts[i + 1] += counts[i];
        }
        let mut fill = counts.clone();
        let mut points = vec![Vec3::zeros(); markers.len()];
        for m in markers {
            let k = idx(&m.position);
            points[fill[k] as usize] = m.position;
            fill[k] += 1;
        }
        Self {
            radius,
            search,
            cell,
            min,
            dims,
            starts: counts,
            points,
        }
    }

    /// Distance to the nearest centre, capped at the search radius.
    #[inline]
    fn nearest(&self, p: &Vec3) -> Real {
        let mut best2 = self.search * self.search;
        let mut base = [0usize; 3];
        for i in 0..3 {
            let g = (p[i] - self.min[i]) / self.cell - 0.5;
            if g.is_nan() || g <= -1.0 || g >= self.dims[i] as Real {
                return self.search;
            }
            base[i] = g.max(0.0) as usize;
        }
        for dz in 0..2 {
            let z = base[2] + dz;
            if z >= self.dims[2] {
                continue;
            }
            for dy in 0..2 {
                let y = base[1] + dy;
                if y >= self.dims[1] {
                    continue;
                }
                let row = (z * self.dims[1] + y) * self.dims[0];
                let x0 = base[0];
                let x1 = (base[0] + 2).min(self.dims[0]);
                let (s, e) = (
                    self.starts[row + x0] as usize,
                    self.starts[row + x1] as usize,
                );
                for q in &self.points[s..e] {
                    best2 = best2.min((q - p).norm_squared());
                }
            }
        }
        best2.sqrt()
    }

    /// Albedo with the edge smoothed over `w`, and the distance to the nearest dot edge.
    #[inline]
    fn shade(&self, p: &Vec3, w: Real) -> (Real, Real) {
        let d = self.nearest(p);
        (
            dot_albedo(d, self.radius, w, GEL, MARKER),
            (d - self.radius).abs(),
        )
    }
}

#[inline]
fn dot_albedo(d: Real, radius: Real, w: Real, bright: Real, dark: Real) -> Real {
    let cov = if w <= 0.0 {
        if d < radius {
            1.0
        } else {
            0.0
        }
    } else {
        (0.5 - (d - radius) / w).clamp(0.0, 1.0)
    };
    bright + (dark - bright) * cov
}

/// Fast mode: exact solves on every `NODE_STRIDE`-th pixel of every `NODE_STRIDE`-th row.
const NODE_STRIDE: usize = 2;
/// A pixel whose seen point is farther than this many rest footprints (about a pixel's step on
/// the surface) from one of its nodes' is solved itself. At rest the farthest node is about 1.4
/// footprints away, so this solves where the press stretches the map more than ~1.8 times (the
/// interpolation error grows with the square of the stretch), folds, and the edge of the view.
const NODE_REACH_FOOTPRINTS: Real = 2.5;

/// A fast-mode node: what its pixel centre sees, how far that is from the rest surface point
/// its ray meets, and its paint there at zero footprint.
#[derive(Clone, Copy, Debug)]
struct Node {
    seen: Seen,
    shift: Vec3,
    albedo: Real,
    edge: Real,
}

/// Squared distance of a point from a segment.
#[inline]
fn segment_distance2(a: &Vec3, b: &Vec3, p: &Vec3) -> Real {
    let ab = b - a;
    let l2 = ab.norm_squared();
    let t = if l2 > 0.0 {
        ((p - a).dot(&ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (a + ab * t - p).norm_squared()
}

/// The pixel coordinate of node `i` along an axis of `n` pixels (the last node is the last pixel).
#[inline]
fn node_pixel(i: usize, n: usize) -> usize {
    (i * NODE_STRIDE).min(n - 1)
}

/// The nodes on either side of pixel `p` along an axis of `n` pixels and the weight of the second.
#[inline]
fn node_span(p: usize, n: usize) -> (usize, usize, Real) {
    let i0 = p / NODE_STRIDE;
    let (p0, p1) = (node_pixel(i0, n), node_pixel(i0 + 1, n));
    if p == p0 || p1 == p0 {
        (i0, i0, 0.0)
    } else if p1 - p0 == NODE_STRIDE {
        (i0, i0 + 1, (p - p0) as Real * (1.0 / NODE_STRIDE as Real))
    } else {
        (i0, i0 + 1, (p - p0) as Real / (p1 - p0) as Real)
    }
}

/// What a pixel whose ray meets the rest surface at `rest` sees, from the weighted nodes: its
/// rest point moved by the bilinear interpolation of the nodes' shifts (the rest map is exact
/// per pixel, so only the deformation's part is interpolated), if the nodes all exist and lie
/// close together. Also the albedo there when every node has it and is farther from a paint
/// edge than from the point (plus half the pixel's footprint `foot`).
#[inline]
fn interpolate(
    nodes: &[Option<Node>],
    corners: &[(usize, Real); 4],
    rest: Vec3,
    foot: Real,
) -> Option<(Seen, Option<Real>)> {
    let mut coord = rest;
    let mut relief = 0.0;
    for &(k, wt) in corners {
        if wt != 0.0 {
            let n = nodes[k].as_ref()?;
            coord += n.shift * wt;
            relief += n.seen.relief * wt;
        }
    }
    // The paint's distance to an edge changes by at most the distance moved (it is 1-Lipschitz),
    // and its edge ramp is half a footprint wide on either side. Squared distances: no roots.
    let reach2 = (NODE_REACH_FOOTPRINTS * foot).powi(2);
    let mut albedo: Option<Real> = None;
    let mut uniform = true;
    for &(k, wt) in corners {
        if let (true, Some(n)) = (wt != 0.0, nodes[k].as_ref()) {
            let d2 = (coord - n.seen.coord).norm_squared();
            if d2 > reach2 {
                return None;
            }
            let clear = n.edge - 0.5 * foot;
            uniform &= albedo.is_none_or(|a| a == n.albedo) && clear >= 0.0 && d2 <= clear * clear;
            albedo = Some(n.albedo);
        }
    }
    let uniform = albedo.filter(|_| uniform);
    Some((Seen { coord, relief }, uniform))
}

/// What a ray sees: where on the paint it ends, how the relief shades it.
#[derive(Clone, Copy, Debug)]
struct Seen {
    /// Point at which the paint is evaluated (material point, deformed point or board point).
    coord: Vec3,
    relief: Real,
}

/// Per-pixel rays in the gel at the pixel centres and their rest hits.
#[derive(Debug)]
struct RayCache {
    rays: Vec<Option<(Ray, Real)>>,
}

/// Fast-mode cache of the noise-free rest image and its footprints.
#[derive(Debug)]
struct RestImage {
    paint_key: u8,
    values: Vec<f32>,
    footprint: Vec<f32>,
    /// The lighting of every pixel (a frame re-renders many; it costs a square root and four
    /// divisions each).
    lit: Vec<f32>,
}

/// The renderer for one simulated sensor.
#[derive(Debug)]
pub struct Renderer {
    sensor: Arc<SimSensor>,
    pub options: RenderOptions,
    pub lighting: [Lighting; 2],
    markers: MarkerIndex,
    caches: [RayCache; 2],
    air_caches: [std::sync::OnceLock<Vec<Option<Ray>>>; 2],
    rest: [Mutex<Option<Arc<RestImage>>>; 2],
}

fn side_index(side: Side) -> usize {
    match side {
        Side::Left => 0,
        Side::Right => 1,
    }
}

impl Renderer {
    pub fn new(sensor: Arc<SimSensor>, options: RenderOptions) -> Self {
        let markers = MarkerIndex::new(&sensor.markers, sensor.config.markers.dot_radius());
        let caches = [Side::Left, Side::Right].map(|side| {
            let cam = *sensor.model.camera(side);
            let (w, h) = (cam.width as usize, cam.height as usize);
            let mut rays = vec![None; w * h];
            rays.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
                for (u, slot) in row.iter_mut().enumerate() {
                    *slot = sensor
                        .gel_ray(side, u as Real, v as Real)
                        .and_then(|r| sensor.contact.intersect(&r).map(|hit| (r, hit.t)));
                }
            });
            RayCache { rays }
        });
        Self {
            sensor,
            options,
            lighting: [
                Lighting::for_side(Side::Left),
                Lighting::for_side(Side::Right),
            ],
            markers,
            caches,
            air_caches: Default::default(),
            rest: [Mutex::new(None), Mutex::new(None)],
        }
    }

    pub fn sensor(&self) -> &SimSensor {
        &self.sensor
    }

    /// Where a ray in the gel (or in air, for an in-air board) ends, and how it is shaded.
    #[inline]
    fn see(
        &self,
        frame: &FrameSpec,
        ray: &Ray,
        rest_t: Option<Real>,
        warm: &mut Option<Warm>,
    ) -> Option<Seen> {
        // Pixel centres come in evenly spaced rows (extrapolate the Newton start); sub-pixel
        // samples do not.
        let predict = rest_t.is_some();
        let s = &self.sensor;
        match &frame.view {
            View::Contact { indentation } => {
                let t = match rest_t {
                    Some(t) => t,
                    None => s.contact.intersect(ray)?.t,
                };
                let rest_point = ray.at(t);
                let (material, point, relief) = match indentation {
                    Some(ind) if affected(ind, ray, t) => {
                        let Some((hit, next)) = intersect_deformed_warm(
                            &s.contact,
                            ind,
                            ray,
                            rest_point,
                            t,
                            warm.as_ref(),
                            predict,
                        ) else {
                            *warm = None;
                            return None;
                        };
                        *warm = Some(next);
                        let n0 = s.contact.normal(&hit.material);
                        let relief = self.lighting[0].relief(&n0, &hit.normal);
                        (hit.material, hit.point, relief)
                    }
                    _ => {
                        *warm = None;
                        (rest_point, rest_point, 1.0)
                    }
                };
                let coord = match frame.paint {
                    Paint::ProbeDot { .. } => point,
                    _ => material,
                };
                Some(Seen { coord, relief })
            }
            View::Board { pose, in_air, .. } => {
                let n = pose.rotation * Vec3::z();
                let o = pose.translation.vector;
                let dn = n.dot(&ray.dir);
                let tp = if dn.abs() > 1e-12 {
                    n.dot(&(o - ray.origin)) / dn
                } else {
                    Real::NAN
                };
                if *in_air {
                    let p = if tp > 0.0 { ray.at(tp) } else { ray.at(1e6) };
                    return Some(Seen {
                        coord: pose.inverse_transform_point(&p.into()).coords,
                        relief: 1.0,
                    });
                }
                let t_rest = match rest_t {
                    Some(t) => Some(t),
                    None => s.contact.intersect(ray).map(|h| h.t),
                };
                // The board ends the ray where it lies in the gel (before the rest surface).
                // The ray ends on the board where it meets it (where the board does not touch
                // the gel the thin air gap between them is neglected), on the gel elsewhere.
                let on_board = tp > 0.0 && {
                    let q = pose.inverse_transform_point(&ray.at(tp).into()).coords;
                    let b = board_of(&frame.view).border;
                    let (bw, bh) = board_of(&frame.view).size();
                    q.x >= -b && q.y >= -b && q.x <= bw + b && q.y <= bh + b
                };
                let t = match t_rest {
                    _ if on_board => tp,
                    Some(tr) => tr,
                    None => return None,
                };
                let p = ray.at(t);
                Some(Seen {
                    coord: pose.inverse_transform_point(&p.into()).coords,
                    relief: 1.0,
                })
            }
        }
    }

    /// Albedo at a seen point with edges smoothed over `w` mm, and the distance to the nearest
    /// paint edge.
    #[inline]
    fn paint(&self, frame: &FrameSpec, seen: &Seen, w: Real) -> (Real, Real) {
        match &frame.view {
            View::Board { board, .. } => board.shade(seen.coord.x, seen.coord.y, w),
            View::Contact { .. } => match &frame.paint {
                Paint::Markers => self.markers.shade(&seen.coord, w),
                Paint::ProbeDot { center, radius } => {
                    let d = (seen.coord - center).norm();
                    (dot_albedo(d, *radius, w, GEL, MARKER), (d - radius).abs())
                }
                Paint::Nothing => (GEL, Real::INFINITY),
            },
        }
    }

    /// The ray of a sub-pixel position for this frame.
    #[inline]
    fn ray_at(&self, frame: &FrameSpec, side: Side, u: Real, v: Real) -> Option<Ray> {
        match frame.view {
            View::Board { in_air: true, .. } => {
                let n = self.sensor.undistort(side, u, v)?;
                Some(self.sensor.air_ray(side, n))
            }
            _ => self.sensor.gel_ray(side, u, v),
        }
    }

    /// Pixel-centre rays in air, computed on first use.
    fn air_rays(&self, side: Side) -> &[Option<Ray>] {
        self.air_caches[side_index(side)].get_or_init(|| {
            let cam = *self.sensor.model.camera(side);
            let w = cam.width as usize;
            let mut rays = vec![None; w * cam.height as usize];
            rays.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
                for (u, slot) in row.iter_mut().enumerate() {
                    *slot = self
                        .sensor
                        .undistort(side, u as Real, v as Real)
                        .map(|n| self.sensor.air_ray(side, n));
                }
            });
            rays
        })
    }

    /// The pixel-centre ray and its rest hit, from the cache.
    #[inline]
    fn centre_ray(
        &self,
        frame: &FrameSpec,
        side: Side,
        k: usize,
        u: Real,
        v: Real,
    ) -> Option<(Ray, Option<Real>)> {
        match frame.view {
            View::Board { in_air: true, .. } => {
                let _ = (u, v);
                self.air_rays(side)[k].map(|r| (r, None))
            }
            _ => self.caches[side_index(side)].rays[k].map(|(r, t)| (r, Some(t))),
        }
    }

    /// Noise-free intensities of one side (before exposure), rendering every pixel with
    /// supersampling `ss` (1 = analytic anti-aliasing).
    fn render_values(&self, frame: &FrameSpec, side: Side, ss: u32) -> (Vec<f32>, Vec<f32>) {
        let cam = *self.sensor.model.camera(side);
        let (w, h) = (cam.width as usize, cam.height as usize);
        // Pass 1: pixel centres.
        let mut centre: Vec<Option<(Seen, Real, Real)>> = vec![None; w * h];
        centre.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
            let mut warm = None;
            for (u, slot) in row.iter_mut().enumerate() {
                let k = v * w + u;
                *slot = self
                    .centre_ray(frame, side, k, u as Real, v as Real)
                    .and_then(|(ray, t)| self.see(frame, &ray, t, &mut warm))
                    .map(|seen| {
                        let (alb, edge) = self.paint(frame, &seen, 0.0);
                        (seen, alb, edge)
                    });
            }
        });
        // Pass 2: footprints, then supersampling where an edge may cross the pixel.
        let mut values = vec![0f32; w * h];
        let mut foot = vec![0f32; w * h];
        let light = self.lighting[side_index(side)];
        values
            .par_chunks_mut(w)
            .zip(foot.par_chunks_mut(w))
            .enumerate()
            .for_each(|(v, (row, frow))| {
                let mut warm = None;
                for u in 0..w {
                    let k = v * w + u;
                    let mut f: Real = 0.0;
                    let mut mixed = false;
                    let me = centre[k].as_ref();
                    let nbs = [
                        (u > 0).then(|| k - 1),
                        (u + 1 < w).then(|| k + 1),
                        (v > 0).then(|| k - w),
                        (v + 1 < h).then(|| k + w),
                    ];
                    for nb in nbs.into_iter().flatten() {
                        match (me, centre[nb].as_ref()) {
                            (Some(a), Some(b)) => f = f.max((a.0.coord - b.0.coord).norm()),
                            (None, None) => {}
                            _ => mixed = true,
                        }
                    }
                    if f == 0.0 {
                        f = 0.05;
                    }
                    frow[u] = f as f32;
                    let lit = light.at(u as Real, v as Real, cam.width, cam.height);
                    let uniform = !mixed && me.is_some_and(|c| c.2 > f);
                    let val = if uniform {
                        let c = me.map_or((1.0, 1.0), |c| (c.1, c.0.relief));
                        lit * c.0 * c.1
                    } else if me.is_none() && !mixed {
                        HOUSING
                    } else if ss <= 1 {
                        match me {
                            Some(c) => lit * self.paint(frame, &c.0, f).0 * c.0.relief,
                            None => HOUSING,
                        }
                    } else {
                        let mut acc = 0.0;
                        let n = ss as Real;
                        for j in 0..ss {
                            for i in 0..ss {
                                let su = u as Real + (i as Real + 0.5) / n - 0.5;
                                let sv = v as Real + (j as Real + 0.5) / n - 0.5;
                                let sample = self
                                    .ray_at(frame, side, su, sv)
                                    .and_then(|r| self.see(frame, &r, None, &mut warm));
                                acc += match sample {
                                    Some(s) => {
                                        light.at(su, sv, cam.width, cam.height)
                                            * self.paint(frame, &s, f / n).0
                                            * s.relief
                                    }
                                    None => HOUSING,
                                };
                            }
                        }
                        acc / (n * n)
                    };
                    row[u] = val as f32;
                }
            });
        (values, foot)
    }

    /// Fast mode: the cached rest image with the deformed region re-rendered at S = 1.
    ///
    /// Solving a ray against the deformed surface is what a press costs (a few thousand
    /// instructions a pixel), so it is solved only at nodes on every other pixel of every other
    /// row; the seen point and relief of the pixels between are interpolated bilinearly. The map
    /// from pixel to seen point is smooth (C1) wherever the nodes around a pixel agree, so the
    /// error of that is a few thousandths of a pixel; where they do not (a node without a hit,
    /// nodes far apart: a fold or the edge of the view) the pixel is solved itself. A pixel whose
    /// nodes are all well clear of a paint edge takes their albedo without evaluating the paint.
    fn render_values_fast(&self, frame: &FrameSpec, side: Side) -> Vec<f32> {
        let (ind, key) = match (&frame.view, &frame.paint) {
            (View::Contact { indentation }, Paint::Markers) => (indentation, 1u8),
            (View::Contact { indentation }, _) => (indentation, 2u8),
            _ => return self.render_values(frame, side, 1).0,
        };
        let rest = self.rest_image(side, key, frame);
        let Some(ind) = ind else {
            return rest.values.clone();
        };
        let cam = *self.sensor.model.camera(side);
        let (w, h) = (cam.width as usize, cam.height as usize);
        let cache = &self.caches[side_index(side)];
        // Pass 1: the nodes near the influence ball, solved exactly, with their paint at zero
        // footprint; and per node row the span of such nodes. A pixel the deformation can reach
        // has all its nodes within this margin of the ball: they are at most two pixels away,
        // which moves a ray's gel segment by under three rest footprints.
        let (centre, radius) = ind.influence();
        // `affected`, without the square root.
        let radius2 = radius * radius;
        let (nw, nh) = (w / NODE_STRIDE + 1, h / NODE_STRIDE + 1);
        let mut nodes: Vec<Option<Node>> = vec![None; nw * nh];
        let mut spans = vec![(usize::MAX, 0usize); nh];
        nodes
            .par_chunks_mut(nw)
            .zip(spans.par_iter_mut())
            .enumerate()
            .for_each(|(j, (row, span))| {
                let v = node_pixel(j, h);
                let mut warm = None;
                for (i, slot) in row.iter_mut().enumerate() {
                    let k = v * w + node_pixel(i, w);
                    let Some((ray, t)) = cache.rays[k] else {
                        warm = None;
                        continue;
                    };
                    let margin = 4.0 * rest.footprint[k] as Real;
                    if segment_distance(&ray.origin, &ray.at(t), &centre) >= radius + margin {
                        warm = None;
                        continue;
                    }
                    *span = (span.0.min(i), span.1.max(i));
                    *slot = self.see(frame, &ray, Some(t), &mut warm).map(|seen| {
                        let (albedo, edge) = self.paint(frame, &seen, 0.0);
                        Node {
                            seen,
                            shift: seen.coord - ray.at(t),
                            albedo,
                            edge,
                        }
                    });
                }
            });
        // Pass 2: every pixel the deformation can reach, interpolated or solved.
        let mut out = rest.values.clone();
        out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
            let mut warm = None;
            let (j0, j1, tv) = node_span(v, h);
            let (a, b) = (spans[j0], spans[j1]);
            let (lo, hi) = (a.0.min(b.0), a.1.max(b.1));
            if lo > hi {
                return;
            }
            let (u_lo, u_hi) = (
                node_pixel(lo, w),
                (node_pixel(hi, w) + NODE_STRIDE).min(w - 1),
            );
            for (u, px) in row.iter_mut().enumerate().take(u_hi + 1).skip(u_lo) {
                let k = v * w + u;
                let Some((ray, t)) = cache.rays[k] else {
                    warm = None;
                    continue;
                };
                if segment_distance2(&ray.origin, &ray.at(t), &centre) >= radius2 {
                    warm = None;
                    continue;
                }
                let foot = rest.footprint[k] as Real;
                let lit = rest.lit[k] as Real;
                let (i0, i1, tu) = node_span(u, w);
                let corners = [
                    (j0 * nw + i0, (1.0 - tu) * (1.0 - tv)),
                    (j0 * nw + i1, tu * (1.0 - tv)),
                    (j1 * nw + i0, (1.0 - tu) * tv),
                    (j1 * nw + i1, tu * tv),
                ];
                if let Some((seen, uniform)) = interpolate(&nodes, &corners, ray.at(t), foot) {
                    // The solved rays are no longer consecutive: no prediction from them.
                    warm = None;
                    let albedo = uniform.unwrap_or_else(|| self.paint(frame, &seen, foot).0);
                    *px = (lit * albedo * seen.relief) as f32;
                    continue;
                }
                *px = match self.see(frame, &ray, Some(t), &mut warm) {
                    Some(s) => (lit * self.paint(frame, &s, foot).0 * s.relief) as f32,
                    None => HOUSING as f32,
                };
            }
        });
        out
    }

    fn rest_image(&self, side: Side, key: u8, frame: &FrameSpec) -> Arc<RestImage> {
        let slot = &self.rest[side_index(side)];
        if let Ok(g) = slot.lock() {
            if let Some(r) = g.as_ref().filter(|r| r.paint_key == key) {
                return r.clone();
            }
        }
        let rest_frame = FrameSpec {
            view: View::Contact { indentation: None },
            paint: if key == 1 {
                Paint::Markers
            } else {
                Paint::Nothing
            },
            exposure: 1.0,
        };
        let _ = frame;
        let (values, footprint) =
            self.render_values(&rest_frame, side, self.options.supersample.max(1));
        let cam = *self.sensor.model.camera(side);
        let light = self.lighting[side_index(side)];
        let w = cam.width as usize;
        let mut lit = vec![0f32; values.len()];
        lit.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
            for (u, l) in row.iter_mut().enumerate() {
                *l = light.at(u as Real, v as Real, cam.width, cam.height) as f32;
            }
        });
        let img = Arc::new(RestImage {
            paint_key: key,
            values,
            footprint,
            lit,
        });
        if let Ok(mut g) = slot.lock() {
            *g = Some(img.clone());
        }
        img
    }

    /// Noise-free intensities (grey levels, exposure applied, blur applied) of one side.
    pub fn render_clean(&self, frame: &FrameSpec, side: Side) -> Vec<f32> {
        let mut vals = if self.options.fast {
            self.render_values_fast(frame, side)
        } else {
            self.render_values(frame, side, self.options.supersample.max(1))
                .0
        };
        let gain = (self.options.exposure * frame.exposure) as f32;
        let cam = self.sensor.model.camera(side);
        if self.options.blur_sigma > 0.0 {
            blur(
                &mut vals,
                cam.width as usize,
                cam.height as usize,
                self.options.blur_sigma,
            );
        }
        if gain != 1.0 {
            vals.par_iter_mut().for_each(|x| *x *= gain);
        }
        vals
    }

    /// Renders a stereo pair with sensor noise drawn from `seed` (deterministic for a seed,
    /// whatever the number of threads).
    pub fn render(&self, frame: &FrameSpec, seed: u64) -> RenderedPair {
        let [left, right] = [Side::Left, Side::Right].map(|side| {
            let cam = self.sensor.model.camera(side);
            let vals = self.render_clean(frame, side);
            quantise(
                &vals,
                cam.width,
                cam.height,
                self.options.noise_sigma,
                seed ^ (side_index(side) as u64).wrapping_mul(0xA24B_AED4_963E_E407),
            )
        });
        RenderedPair { left, right }
    }
}

/// 2^16 standard normal deviates (fixed), drawn from by a per-pixel random index: as good as
/// fresh Gaussian noise for an image, and several times cheaper than Box-Muller per pixel.
fn normal_table() -> &'static [f32] {
    static TABLE: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let mut rng = Rng::new(0x005E_ED0F_6E15);
        (0..1 << 16).map(|_| rng.normal() as f32).collect()
    })
}

/// Adds Gaussian noise (one generator per row, seeded from `seed` and the row) and rounds to u8.
pub fn quantise(vals: &[f32], width: u32, height: u32, sigma: Real, seed: u64) -> GrayImage {
    let w = width as usize;
    let mut out = vec![0u8; w * height as usize];
    let table = normal_table();
    let sigma = sigma as f32;
    out.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        let mut rng =
            Rng::new(seed.wrapping_add((v as u64 + 1).wrapping_mul(0x9FB2_1C65_1E98_DF25)));
        for (u, px) in row.iter_mut().enumerate() {
            let mut x = vals[v * w + u];
            if sigma > 0.0 {
                x += sigma * table[(rng.next_u64() >> 48) as usize];
            }
            *px = x.round().clamp(0.0, 255.0) as u8;
        }
    });
    GrayImage::from_raw(width, height, out).unwrap_or_else(|| GrayImage::new(width, height))
}

/// Separable Gaussian blur in place (edges clamped).
pub fn blur(vals: &mut [f32], w: usize, h: usize, sigma: Real) {
    let r = (3.0 * sigma).ceil() as isize;
    let kernel: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as Real / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let sum: f32 = kernel.iter().sum();
    let kernel: Vec<f32> = kernel.iter().map(|k| k / sum).collect();
    let mut tmp = vec![0f32; w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        for (u, o) in row.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (i, k) in kernel.iter().enumerate() {
                let x = (u as isize + i as isize - r).clamp(0, w as isize - 1) as usize;
                acc += k * vals[v * w + x];
            }
            *o = acc;
        }
    });
    vals.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        for (u, o) in row.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (i, k) in kernel.iter().enumerate() {
                let y = (v as isize + i as isize - r).clamp(0, h as isize - 1) as usize;
                acc += k * tmp[y * w + u];
            }
            *o = acc;
        }
    });
}

/// Rest-surface helper for scenes: true if the shape is a plane.
pub fn is_flat(shape: &RestShape) -> bool {
    matches!(shape, RestShape::Plane { .. })
}
