//! A small, independent checkerboard renderer for the detector and calibration tests: each pixel
//! is inverse-mapped onto the board plane through a pinhole camera with distortion and
//! supersampled 16 x 16 where it straddles an edge, then noise is added. The board coordinates at
//! a pixel's sub-samples are interpolated bilinearly from exact values at the pixel's corners
//! (the mapping is smooth over one pixel; its second-order error is ~1e-5 px here).

#![allow(dead_code)]

use gelstereo::detect::checkerboard::Board;
use gelstereo::geometry::{Camera, Distortion, Rng, StereoRig, Undistorter, Vec2, Vec3};
use image::GrayImage;
use nalgebra::{Rotation3, Vector3};

pub const DARK: f64 = 30.0;
pub const BRIGHT: f64 = 220.0;
pub const BACKGROUND: f64 = 110.0;

/// A board pose: `X_cam = rot * X_board + t`.
#[derive(Clone, Copy, Debug)]
pub struct Pose {
    pub rot: Rotation3<f64>,
    pub t: Vector3<f64>,
}

impl Pose {
    pub fn apply(&self, p: Vec3) -> Vec3 {
        self.rot * p + self.t
    }
    /// The same pose seen from the right camera of `rig`.
    pub fn in_right(&self, rig: &StereoRig) -> Pose {
        let rt = rig.rotation.transpose();
        Pose {
            rot: Rotation3::from_matrix_unchecked(rt * self.rot.matrix()),
            t: rt * (self.t - rig.translation),
        }
    }
}

/// Grey level of board-plane point (x, y) (mm): squares, a one-square white margin, background.
fn shade(board: &Board, x: f64, y: f64) -> f64 {
    let s = board.square;
    let a = (x / s).floor() as i64 + 1; // square column, 0..=corners_x
    let b = (y / s).floor() as i64 + 1;
    if a >= 0 && b >= 0 && a <= board.corners_x as i64 && b <= board.corners_y as i64 {
        if (a + b) % 2 == 0 {
            DARK
        } else {
            BRIGHT
        }
    } else if a >= -1
        && b >= -1
        && a <= board.corners_x as i64 + 1
        && b <= board.corners_y as i64 + 1
    {
        BRIGHT
    } else {
        BACKGROUND
    }
}

/// Renders the board; `blur` (px, sigma) smooths the noiseless image before the noise.
pub fn render(
    cam: &Camera,
    board: &Board,
    pose: &Pose,
    noise: f64,
    blur: f64,
    rng: &mut Rng,
) -> GrayImage {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let inv = pose.rot.inverse();
    let n = pose.rot * Vector3::z();
    // Board coordinates at the pixel corners (u - 0.5, v - 0.5).
    let und = Undistorter::new(cam);
    let mut grid = vec![None::<(f64, f64)>; (w + 1) * (h + 1)];
    for j in 0..=h {
        for i in 0..=w {
            let (u, v) = (i as f64 - 0.5, j as f64 - 0.5);
            let ray = und.undistort(u, v).map(|n| Vector3::new(n.x, n.y, 1.0));
            grid[j * (w + 1) + i] = ray.and_then(|d| {
                let den = n.dot(&d);
                if den.abs() < 1e-12 {
                    return None;
                }
                let s = n.dot(&pose.t) / den;
                (s > 0.0).then(|| {
                    let b = inv * (d * s - pose.t);
                    (b.x, b.y)
                })
            });
        }
    }
    let key = |x: f64, y: f64| {
        let s = board.square;
        ((x / s).floor() as i64, (y / s).floor() as i64)
    };
    let mut img = vec![0.0f64; w * h];
    const SS: usize = 16;
    for j in 0..h {
        for i in 0..w {
            let c = [
                grid[j * (w + 1) + i],
                grid[j * (w + 1) + i + 1],
                grid[(j + 1) * (w + 1) + i],
                grid[(j + 1) * (w + 1) + i + 1],
            ];
            let (Some(a), Some(b), Some(cc), Some(d)) = (c[0], c[1], c[2], c[3]) else {
                img[j * w + i] = BACKGROUND;
                continue;
            };
            let k0 = key(a.0, a.1);
            if [b, cc, d].iter().all(|p| key(p.0, p.1) == k0) {
                img[j * w + i] = shade(board, a.0, a.1);
                continue;
            }
            let mut acc = 0.0;
            for sy in 0..SS {
                let fy = (sy as f64 + 0.5) / SS as f64;
                for sx in 0..SS {
                    let fx = (sx as f64 + 0.5) / SS as f64;
                    let x = (a.0 * (1.0 - fx) + b.0 * fx) * (1.0 - fy)
                        + (cc.0 * (1.0 - fx) + d.0 * fx) * fy;
                    let y = (a.1 * (1.0 - fx) + b.1 * fx) * (1.0 - fy)
                        + (cc.1 * (1.0 - fx) + d.1 * fx) * fy;
                    acc += shade(board, x, y);
                }
            }
            img[j * w + i] = acc / (SS * SS) as f64;
        }
    }
    if blur > 0.0 {
        img = gaussian(&img, w, h, blur);
    }
    let data: Vec<u8> = img
        .iter()
        .map(|&v| (v + noise * rng.normal()).round().clamp(0.0, 255.0) as u8)
        .collect();
    GrayImage::from_raw(w as u32, h as u32, data).expect("buffer size")
}

fn gaussian(img: &[f64], w: usize, h: usize, sigma: f64) -> Vec<f64> {
    let r = (3.0 * sigma).ceil() as isize;
    let k: Vec<f64> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let s: f64 = k.iter().sum();
    let k: Vec<f64> = k.iter().map(|v| v / s).collect();
    let mut tmp = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            tmp[y * w + x] = (-r..=r)
                .map(|d| {
                    k[(d + r) as usize]
                        * img[y * w + (x as isize + d).clamp(0, w as isize - 1) as usize]
                })
                .sum();
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            out[y * w + x] = (-r..=r)
                .map(|d| {
                    k[(d + r) as usize]
                        * tmp[(y as isize + d).clamp(0, h as isize - 1) as usize * w + x]
                })
                .sum();
        }
    }
    out
}

/// Exact projections of the board's corners, row-major.
pub fn truth(cam: &Camera, board: &Board, pose: &Pose) -> Vec<Vec2> {
    board
        .points()
        .iter()
        .map(|&p| cam.project(pose.apply(p)).expect("in front"))
        .collect()
}

pub fn left_camera() -> Camera {
    Camera {
        width: 640,
        height: 480,
        fx: 610.0,
        fy: 608.0,
        cx: 322.5,
        cy: 236.0,
        distortion: Distortion {
            k1: -0.21,
            k2: 0.08,
            p1: 0.0009,
            p2: -0.0006,
            k3: -0.01,
        },
    }
}

pub fn rig() -> StereoRig {
    let right = Camera {
        width: 640,
        height: 480,
        fx: 604.0,
        fy: 603.0,
        cx: 316.0,
        cy: 243.5,
        distortion: Distortion {
            k1: -0.19,
            k2: 0.06,
            p1: -0.0007,
            p2: 0.0011,
            k3: -0.005,
        },
    };
    StereoRig {
        left: left_camera(),
        right,
        rotation: *Rotation3::from_euler_angles(0.012, -0.035, 0.006).matrix(),
        translation: Vec3::new(60.0, 0.4, -0.8),
    }
}

pub fn board() -> Board {
    Board::new(9, 6, 20.0).expect("board")
}

/// A random pose in which every corner is at least `margin` px inside both images of the rig.
pub fn random_pose(rig: &StereoRig, board: &Board, rng: &mut Rng, margin: f64) -> Pose {
    let bw = (board.corners_x - 1) as f64 * board.square;
    let bh = (board.corners_y - 1) as f64 * board.square;
    for _ in 0..10_000 {
        let dist = rng.range(320.0, 520.0);
        let rot = Rotation3::from_euler_angles(
            rng.range(-0.6, 0.6),
            rng.range(-0.6, 0.6),
            rng.range(-0.5, 0.5),
        );
        // Board centre roughly in front of the rig's midpoint.
        let centre = Vector3::new(
            30.0 + rng.range(-0.25, 0.25) * dist,
            rng.range(-0.18, 0.18) * dist,
            dist,
        );
        let t = centre - rot * Vector3::new(bw / 2.0, bh / 2.0, 0.0);
        let pose = Pose { rot, t };
        let inside = |cam: &Camera, p: &Pose| {
            board.points().iter().all(|&q| {
                let x = p.apply(q);
                cam.project(x).is_some_and(|px| {
                    px.x > margin
                        && px.y > margin
                        && px.x < cam.width as f64 - margin
                        && px.y < cam.height as f64 - margin
                })
            })
        };
        if inside(&rig.left, &pose) && inside(&rig.right, &pose.in_right(rig)) {
            return pose;
        }
    }
    panic!("no pose fits")
}
