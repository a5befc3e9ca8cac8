//! The marker detector: sub-pixel centres of dark round markers on a bright, unevenly lit gel.
//!
//! A [`Detector`] is built once for an image size ([`Detector::new`]) and owns all its scratch
//! buffers; [`Detector::detect`] then runs the steps below on each frame, allocating nothing once
//! its buffers have grown to the frame's content (they are sized for a few thousand markers up
//! front), and writes [`Blob`]s into a vector the caller owns and reuses.
//!
//! # Steps
//! 1. **Background.** The brightest 2 x 2 mean in each block of `block` x `block` pixels (in every
//!    other pair of rows). A block
//!    is wider than a marker, so it always sees bare gel; the 2 x 2 mean keeps sensor noise from
//!    lifting the maximum. A block that a marker (or a shadow) covers entirely is darker than its
//!    neighbours and is raised to the median of its 3 x 3 neighbourhood.
//! 2. **Threshold.** A pixel belongs to a marker when it is darker than `(1 - threshold)` times the
//!    background there. Vignetting and uneven light scale the gel and the paint alike, so a
//!    relative threshold holds across the image. The background is interpolated bilinearly
//!    between block centres, once per row and 16-pixel chunk (a grey level or two from the
//!    per-pixel value: the pixel set only seeds step 6). Blocks darker than `min_background` (the
//!    housing around the gel) detect nothing, and a blob that reaches one is dropped (it may be
//!    cut there).
//! 3. **Runs.** Each chunk of a row is compared with its threshold in one vector compare and one
//!    mask extraction, into a bit mask of the row; a word of the mask without members costs one
//!    test, and the runs of the others are read off it with bit scans.
//! 4. **Components.** Runs of consecutive rows that touch (8-connectivity) are joined by
//!    union-find; each component's pixel count and first and second moments are sums over its
//!    runs in closed form.
//! 5. **Filters.** A component is kept when its area, its contrast (`1 - darkest / background`),
//!    its elongation (from its second moments) and its fill (area over the area of the ellipse with
//!    the same moments) are in range, and it does not touch the image border (a marker cut by the
//!    frame has no unbiased centre).
//! 6. **Centre.** The centroid of the pixel set is within a few tenths of a pixel; the centre is
//!    then the centroid of the relative darkness `1 - value / background` over a window: the
//!    blob's ellipse grown by `refine_margin`, centred on the estimate, with a soft edge. Relative
//!    darkness is linear in how much of a pixel the paint covers, so anti-aliased edge pixels
//!    count exactly, and it does not lean towards the brighter side of a lighting gradient. The
//!    window is symmetric about the estimate, so a slightly wrong background adds weight evenly on
//!    both sides. The window clips a blurred dot's edge, so one pass leans towards its start;
//!    the second, centred where the first ended, is at the fixed point. On simulated frames this
//!    takes the centre error from about 0.045 px (a thresholded centroid) to about 0.005 px.
//!
//! Obliquely seen markers near the rim have a centroid that is not the projection of their centre;
//! that bias depends on the sensor's geometry and is corrected after identification
//! (`crate::track::bias`).

use super::lanes::{below_mask16, below_mask64, F4};
use image::GrayImage;

/// Pixels tested at once in the scan for member pixels (one threshold each).
const CHUNK: usize = 16;
/// Chunks per word of a row's member bit mask.
const CHUNKS_PER_WORD: usize = 64 / CHUNK;
/// Lanes of the refinement's inner loop (one SSE vector of f32; wider wastes more on the edges
/// of windows about a dozen pixels wide).
const LANES: usize = 4;
/// Rows between the starts of the row pairs the background samples (every other pair: a block
/// still sees bare gel in several of them, at half the cost).
const BACKGROUND_ROW_STEP: usize = 4;
/// A block is repaired when it is darker than this fraction of its brightest 4-neighbour.
const REPAIR_FRACTION: f32 = 0.8;
/// Run capacity reserved up front: enough for a few thousand markers of typical size.
const RESERVED_RUNS: usize = 1 << 15;
/// Blob capacity reserved up front.
const RESERVED_BLOBS: usize = 1 << 12;

/// Detector settings. Defaults suit markers of a few to about fifteen pixels across on 8-bit
/// frames of a well-lit gel.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DetectorParams {
    /// Background block size (pixels); must exceed the largest marker's diameter.
    pub block: usize,
    /// Relative darkness for a pixel to belong to a marker: darker than `(1 - threshold)` x
    /// background.
    pub threshold: f32,
    /// Blocks whose background is darker than this grey level detect nothing (the housing).
    pub min_background: u8,
    /// Least peak contrast `1 - darkest / background` of a marker.
    pub min_contrast: f32,
    /// Pixel count of a marker's blob.
    pub min_area: u32,
    pub max_area: u32,
    /// Largest ratio of the blob's ellipse axes (obliquely seen markers near the rim are
    /// elongated; two merged markers more so).
    pub max_elongation: f64,
    /// Least ratio of the pixel count to the area of the ellipse with the blob's second moments
    /// (1 for a filled ellipse; irregular or hollow shapes fall below).
    pub min_fill: f64,
    /// Passes of the windowed centroid (step 6), each centred where the last ended; 0 keeps the
    /// centroid of the pixel set.
    pub refine_passes: u32,
    /// How far the refinement window reaches beyond the blob's ellipse (pixels).
    pub refine_margin: f64,
}

impl Default for DetectorParams {
    fn default() -> Self {
        Self {
            block: 16,
            threshold: 0.35,
            min_background: 24,
            min_contrast: 0.45,
            min_area: 8,
            max_area: 1500,
            max_elongation: 3.5,
            min_fill: 0.7,
            // The window is centred on the previous estimate and clips a blurred dot's edge, which
            // pulls one pass towards its start (the pixel set's centroid): 0.009 px per axis with
            // a 0.5 px blur. A second pass, centred where the first ended, is at the window's
            // fixed point to within 0.0005 px.
            refine_passes: 2,
            refine_margin: 1.0,
        }
    }
}

/// Why a detector cannot be built or run.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum DetectError {
    #[error("the detector was built for {expected_w}x{expected_h} images, got {got_w}x{got_h}")]
    Size {
        expected_w: u32,
        expected_h: u32,
        got_w: u32,
        got_h: u32,
    },
    #[error("image size {w}x{h} is too small (at least {min}x{min})")]
    TooSmall { w: u32, h: u32, min: u32 },
    #[error("detector parameter `{name}`: {reason}")]
    Param {
        name: &'static str,
        reason: &'static str,
    },
}

/// One detected marker blob.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Blob {
    /// Centre (raw pixels).
    pub x: f64,
    pub y: f64,
    /// Pixels in the blob.
    pub area: u32,
    /// Peak contrast `1 - darkest / background`.
    pub contrast: f32,
    /// Second central moments of the blob's pixel set: `[xx, xy, yy]` (pixels^2).
    pub cov: [f64; 3],
    /// Bounding box `[x0, y0, x1, y1]`, inclusive.
    pub bbox: [u16; 4],
}

impl Blob {
    /// The centre as a vector.
    pub fn center(&self) -> crate::geometry::Vec2 {
        crate::geometry::Vec2::new(self.x, self.y)
    }

    /// Semi-axes of the ellipse with the blob's second moments (a >= b) and the angle of the major
    /// axis (radians, from +u towards +v). A filled ellipse's own semi-axes.
    pub fn ellipse(&self) -> (f64, f64, f64) {
        let [a, b, c] = self.cov;
        let (l1, l2) = eigen2(a, b, c);
        let angle = 0.5 * (2.0 * b).atan2(a - c);
        (2.0 * l1.max(0.0).sqrt(), 2.0 * l2.max(0.0).sqrt(), angle)
    }
}

/// Step 6's weight of four pixels, the one place the refinement's weighting is written: the
/// window's soft edge (1 inside the blob's grown ellipse, falling to 0 over about a pixel of its
/// minor axis; `r2` is the squared normalised radius, `half_edge` half the minor semi-axis) times
/// the relative darkness `1 - value / background` (`inv_bg` is 1 / background at each pixel).
#[inline(always)]
fn centre_weight(r2: F4, half_edge: f32, value: F4, inv_bg: F4) -> F4 {
    let window = ((1.0 - r2) * half_edge + 0.5).clamp(0.0, 1.0);
    window * (1.0 - value * inv_bg)
}

/// Eigenvalues (descending) of the symmetric 2 x 2 matrix [[a, b], [b, c]].
fn eigen2(a: f64, b: f64, c: f64) -> (f64, f64) {
    let m = 0.5 * (a + c);
    let d = (0.25 * (a - c) * (a - c) + b * b).sqrt();
    (m + d, m - d)
}

/// A run of member pixels in one row, with the sums of its weights.
#[derive(Clone, Copy, Debug, Default)]
struct Run {
    y: u32,
    x0: u32,
    /// One past the last pixel.
    x1: u32,
    vmin: u8,
}

/// Moments of one component.
#[derive(Clone, Copy, Debug, Default)]
/// The sums are exact integers (twice the sums of x, which are half-integers), so they convert to
/// exactly the f64 sums of the same terms.
struct Acc {
    n: u64,
    sx2: u64,
    sy: u64,
    sxx: u64,
    sxy2: u64,
    syy: u64,
    vmin: u8,
    x0: u32,
    y0: u32,
    x1: u32,
    y1: u32,
}

/// The marker detector for one image size. See the module documentation for the steps.
#[derive(Clone, Debug)]
pub struct Detector {
    width: usize,
    height: usize,
    params: DetectorParams,
    /// Background grid size (blocks across and down).
    gw: usize,
    gh: usize,
    /// Block centres along x and y.
    cx: Vec<f32>,
    cy: Vec<f32>,

    /// Background per block (grey levels), and its repaired copy.
    bg_raw: Vec<f32>,
    bg: Vec<f32>,
    /// Membership threshold per block (grey levels).
    thr_grid: Vec<f32>,
    /// Scratch: sums of two rows; the block thresholds interpolated to the current row.
    pair: Vec<i16>,
    quad: Vec<i16>,
    colmax: Vec<i16>,
    /// Per chunk of the scan: the block interval and fraction of its centre column; its
    /// threshold in the current row.
    chunk_block: Vec<usize>,
    chunk_frac: Vec<f32>,
    /// The block thresholds each chunk interpolates between, gathered per chunk for the current
    /// interval of block rows: left and right block of the top row, then of the bottom row.
    chunk_corners: [Vec<f32>; 4],
    /// The current row's member pixels, one bit each.
    bits: Vec<u64>,
    runs: Vec<Run>,
    parent: Vec<u32>,
    slot: Vec<u32>,
    accs: Vec<Acc>,
}

impl Detector {
    /// A detector for `width` x `height` frames.
    pub fn new(width: u32, height: u32, params: DetectorParams) -> Result<Self, DetectError> {
        check_params(&params)?;
        let min = 2 * params.block as u32;
        if width < min || height < min {
            return Err(DetectError::TooSmall {
                w: width,
                h: height,
                min,
            });
        }
        let (w, h, b) = (width as usize, height as usize, params.block);
        let gw = w.div_ceil(b);
        let gh = h.div_ceil(b);
        let centres = |n: usize, len: usize| -> Vec<f32> {
            (0..n)
                .map(|i| {
                    let lo = i * b;
                    let hi = ((i + 1) * b).min(len);
                    0.5 * (lo + hi - 1) as f32
                })
                .collect()
        };
        let cx = centres(gw, w);
        let cy = centres(gh, h);
        let chunk_at: Vec<(usize, f32)> = (0..w.div_ceil(CHUNK))
            .map(|c| {
                let mid = (c * CHUNK) as f32 + 0.5 * ((CHUNK.min(w - c * CHUNK)) as f32 - 1.0);
                locate(&cx, mid)
            })
            .collect();
        Ok(Self {
            width: w,
            height: h,
            params,
            gw,
            gh,
            cx,
            cy,
            bg_raw: vec![0.0; gw * gh],
            bg: vec![0.0; gw * gh],
            thr_grid: vec![0.0; gw * gh],
            pair: vec![0; w],
            quad: vec![0; w],
            colmax: vec![0; gw],
            chunk_corners: std::array::from_fn(|_| vec![0.0; chunk_at.len()]),
            chunk_block: chunk_at.iter().map(|c| c.0).collect(),
            chunk_frac: chunk_at.iter().map(|c| c.1).collect(),
            bits: vec![0; w.div_ceil(64)],
            runs: Vec::with_capacity(RESERVED_RUNS),
            parent: Vec::with_capacity(RESERVED_RUNS),
            slot: Vec::with_capacity(RESERVED_RUNS),
            accs: Vec::with_capacity(RESERVED_BLOBS),
        })
    }

    pub fn params(&self) -> &DetectorParams {
        &self.params
    }

    pub fn width(&self) -> u32 {
        self.width as u32
    }

    pub fn height(&self) -> u32 {
        self.height as u32
    }

    /// The background (grey level) at a pixel, as the last [`detect`](Self::detect) estimated it.
    pub fn background_at(&self, x: f64, y: f64) -> f32 {
        let (k, fx) = locate(&self.cx, x as f32);
        let (j, fy) = locate(&self.cy, y as f32);
        let g = |j: usize, k: usize| self.bg[j * self.gw + k];
        let top = g(j, k) + (g(j, k + 1) - g(j, k)) * fx;
        let bot = g(j + 1, k) + (g(j + 1, k + 1) - g(j + 1, k)) * fx;
        top + (bot - top) * fy
    }

    /// Finds the markers of one frame. `out` is cleared and filled, in raster order of the blobs'
    /// first pixels.
    pub fn detect(&mut self, image: &GrayImage, out: &mut Vec<Blob>) -> Result<(), DetectError> {
        if image.width() as usize != self.width || image.height() as usize != self.height {
            return Err(DetectError::Size {
                expected_w: self.width as u32,
                expected_h: self.height as u32,
                got_w: image.width(),
                got_h: image.height(),
            });
        }
        out.clear();
        let px: &[u8] = image.as_raw();
        self.background(px);
        self.runs_and_components(px);
        self.blobs(out);
        if self.params.refine_passes > 0 {
            for b in out.iter_mut() {
                self.refine(px, b);
            }
        }
        Ok(())
    }

    /// Step 6: the windowed centroid of the relative darkness (module documentation); each pass
    /// recentres the window on the last estimate.
    #[inline(never)]
    fn refine(&self, px: &[u8], blob: &mut Blob) {
        let p = &self.params;
        // The blob's axes from its second moments, without trigonometry.
        let [a, b, c] = blob.cov;
        let (l1, l2) = eigen2(a, b, c);
        let (ex, ey) = if b.abs() > 1e-12 {
            let (x, y) = (l1 - c, b);
            let n = (x * x + y * y).sqrt();
            (x / n, y / n)
        } else if a >= c {
            (1.0, 0.0)
        } else {
            (0.0, 1.0)
        };
        let big_a = 2.0 * l1.max(0.0).sqrt() + p.refine_margin;
        let big_b = 2.0 * l2.max(0.0).sqrt() + p.refine_margin;
        let (ia, ib) = (1.0 / (big_a * big_a), 1.0 / (big_b * big_b));
        let (qxx, qxy, qyy) = (
            ia * ex * ex + ib * ey * ey,
            (ia - ib) * ex * ey,
            ia * ey * ey + ib * ex * ex,
        );
        // Soft edge on the squared normalised radius r2: near r = 1, (1 - r) ~ (1 - r2) / 2, so
        // the window falls from 1 to 0 over about one pixel of the minor axis; it is 0 from
        // r2 = 1 + 1 / B outwards, which also zeroes the corners of the window's bounding box.
        let half_edge = 0.5 * big_b as f32;
        let outer = 1.0 + 1.0 / big_b;
        let det = qxx * qyy - qxy * qxy;
        let (hx, hy) = ((outer * qyy / det).sqrt(), (outer * qxx / det).sqrt());
        let (qxx, qxy2, qyy) = (qxx as f32, 2.0 * qxy as f32, qyy as f32);
        let (w, h) = (self.width, self.height);
        let (bx, by) = (blob.x, blob.y);
        let (b0, gx, gy) = self.background_gradient(bx, by);
        // 1 / background, to first order in the offset from the blob (the gradient over a window
        // is a few per cent at most).
        let ib0 = 1.0 / b0.max(1.0);
        let (igx, igy) = (-gx * ib0 * ib0, -gy * ib0 * ib0);
        let (mut cx, mut cy) = (bx, by);
        for _ in 0..p.refine_passes {
            let x_lo = ceil_index(cx - hx);
            let x_hi = floor_index(cx + hx).min(w - 1);
            let y_lo = ceil_index(cy - hy);
            let y_hi = floor_index(cy + hy).min(h - 1);
            if x_lo > x_hi || y_lo > y_hi {
                return;
            }
            // Whole lane blocks, shifted left where the row would end first (pixels outside the
            // window weigh nothing).
            let len = ((x_hi - x_lo + 1).div_ceil(LANES) * LANES).min(w);
            let xs = x_lo.min(w - len);
            let dx0 = (xs as f64 - cx) as f32;
            let ibg_x = ib0 + igx * (xs as f64 - bx) as f32;
            let (mut sw, mut sx, mut sy) = (0.0f32, 0.0f32, 0.0f32);
            for y in y_lo..=y_hi {
                let dy = (y as f64 - cy) as f32;
                let row = &px[y * w + xs..y * w + xs + len];
                let ibg0 = ibg_x + igy * (y as f64 - by) as f32;
                let (qa, qb) = (qxy2 * dy, qyy * dy * dy);
                let (mut rw, mut rx) = (F4::splat(0.0), F4::splat(0.0));
                for (blk, chunk) in row.chunks_exact(LANES).enumerate() {
                    // Lane offsets from the block's start, exact in f32.
                    let fi = F4::ramp((blk * LANES) as f32);
                    let dx = dx0 + fi;
                    let r2 = (qxx * dx + qa) * dx + qb;
                    let value = F4::from_u8(chunk.try_into().expect("a whole lane block"));
                    let wgt = centre_weight(r2, half_edge, value, ibg0 + igx * fi);
                    rw += wgt;
                    rx += wgt * dx;
                }
                let (rw, rx) = (rw.sum(), rx.sum());
                sw += rw;
                sx += rx;
                sy += rw * dy;
            }
            if sw.is_nan() || sw <= 0.0 {
                return;
            }
            cx += (sx / sw) as f64;
            cy += (sy / sw) as f64;
        }
        if (cx - blob.x).abs() < 1.0 && (cy - blob.y).abs() < 1.0 {
            blob.x = cx;
            blob.y = cy;
        }
    }

    /// True if the blob's box, grown by a pixel, reaches a block too dark to detect in: the blob
    /// may be cut there.
    fn touches_dark_block(&self, a: &Acc) -> bool {
        let b = self.params.block;
        let min_bg = self.params.min_background as f32;
        let (x0, y0) = (
            (a.x0 as usize).saturating_sub(1) / b,
            (a.y0 as usize).saturating_sub(1) / b,
        );
        let x1 = ((a.x1 as usize + 1) / b).min(self.gw - 1);
        let y1 = ((a.y1 as usize + 1) / b).min(self.gh - 1);
        (y0..=y1).any(|j| (x0..=x1).any(|i| self.bg[j * self.gw + i] < min_bg))
    }

    /// The background at a pixel and its gradient (grey levels per pixel), from the bilinear
    /// patch of the block grid.
    fn background_gradient(&self, x: f64, y: f64) -> (f32, f32, f32) {
        let (k, fx) = locate(&self.cx, x as f32);
        let (j, fy) = locate(&self.cy, y as f32);
        let g = |j: usize, k: usize| self.bg[j * self.gw + k];
        let (g00, g01, g10, g11) = (g(j, k), g(j, k + 1), g(j + 1, k), g(j + 1, k + 1));
        let top = g00 + (g01 - g00) * fx;
        let bot = g10 + (g11 - g10) * fx;
        let v = top + (bot - top) * fy;
        // Zero slope where the position is clamped outside the block centres.
        let inside = |f: f32| if f > 0.0 && f < 1.0 { 1.0 } else { 0.0 };
        let dx = ((g01 - g00) * (1.0 - fy) + (g11 - g10) * fy) / (self.cx[k + 1] - self.cx[k]);
        let dy = (bot - top) / (self.cy[j + 1] - self.cy[j]);
        (v, dx * inside(fx), dy * inside(fy))
    }

    /// Step 1 and the threshold grid of step 2.
    #[inline(never)]
    fn background(&mut self, px: &[u8]) {
        let (w, h, b) = (self.width, self.height, self.params.block);
        for j in 0..self.gh {
            let y_lo = j * b;
            let y_hi = ((j + 1) * b).min(h);
            let cells = &mut self.bg_raw[j * self.gw..(j + 1) * self.gw];
            cells.iter_mut().for_each(|c| *c = 0.0);
            // The largest 2 x 2 sum at every column over the block row's sampled row pairs, in
            // i16 so the maximum is one instruction per eight on baseline x86-64; the blocks'
            // maxima are taken from it once per block row.
            self.quad.iter_mut().for_each(|q| *q = 0);
            let mut y = y_lo;
            while y < y_hi {
                let y2 = (y + 1).min(y_hi - 1);
                let (ra, rb) = (&px[y * w..(y + 1) * w], &px[y2 * w..(y2 + 1) * w]);
                for ((s, &a), &c) in self.pair.iter_mut().zip(ra).zip(rb) {
                    *s = a as i16 + c as i16;
                }
                // Sums of 2 x 2 pixels (every horizontal offset).
                for (q, s) in self.quad.iter_mut().zip(self.pair.windows(2)) {
                    *q = (*q).max(s[0] + s[1]);
                }
                self.quad[w - 1] = self.quad[w - 1].max(2 * self.pair[w - 1]);
                y += BACKGROUND_ROW_STEP;
            }
            for (m, seg) in self.colmax.iter_mut().zip(self.quad.chunks(b)) {
                *m = seg.iter().fold(0, |m, &q| m.max(q));
            }
            for (c, &m) in cells.iter_mut().zip(&self.colmax) {
                *c = m as f32;
            }
            cells.iter_mut().for_each(|c| *c *= 0.25);
        }
        // Repair blocks a marker or a shadow covered: darker than their brightest 4-neighbour by
        // more than a vignetting gradient gives, raised to their 3 x 3 median.
        let (gw, gh) = (self.gw, self.gh);
        self.bg.copy_from_slice(&self.bg_raw);
        for j in 0..gh {
            for i in 0..gw {
                let v = self.bg_raw[j * gw + i];
                let mut m4 = 0.0f32;
                for (dj, di) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                    let (jj, ii) = (j as i64 + dj, i as i64 + di);
                    if jj >= 0 && ii >= 0 && (jj as usize) < gh && (ii as usize) < gw {
                        m4 = m4.max(self.bg_raw[jj as usize * gw + ii as usize]);
                    }
                }
                if v < REPAIR_FRACTION * m4 {
                    let mut nb = [0.0f32; 9];
                    let mut n = 0;
                    for jj in j.saturating_sub(1)..(j + 2).min(gh) {
                        for ii in i.saturating_sub(1)..(i + 2).min(gw) {
                            nb[n] = self.bg_raw[jj * gw + ii];
                            n += 1;
                        }
                    }
                    let nb = &mut nb[..n];
                    nb.sort_unstable_by(f32::total_cmp);
                    self.bg[j * gw + i] = v.max(nb[n / 2]);
                }
            }
        }
        let keep = 1.0 - self.params.threshold;
        let min_bg = self.params.min_background as f32;
        for (t, &g) in self.thr_grid.iter_mut().zip(&self.bg) {
            *t = if g >= min_bg { g * keep } else { 0.0 };
        }
    }

    /// Steps 2-4: member runs of every row, joined into components.
    #[inline(never)]
    fn runs_and_components(&mut self, px: &[u8]) {
        let (w, gw) = (self.width, self.gw);
        self.runs.clear();
        self.parent.clear();
        let mut prev = 0..0;
        let mut corners_of = usize::MAX;
        for y in 0..self.height {
            let (j, fy) = locate(&self.cy, y as f32);
            if j != corners_of {
                let (top, bot) = (
                    &self.thr_grid[j * gw..(j + 1) * gw],
                    &self.thr_grid[(j + 1) * gw..(j + 2) * gw],
                );
                let [tl, tr, bl, br] = &mut self.chunk_corners;
                for (c, &k) in self.chunk_block.iter().enumerate() {
                    (tl[c], tr[c], bl[c], br[c]) = (top[k], top[k + 1], bot[k], bot[k + 1]);
                }
                corners_of = j;
            }
            let row = &px[y * w..(y + 1) * w];
            let first = self.runs.len();
            self.row_mask(row, fy);
            // The runs of set bits; a run still open at a word's end continues in the next.
            let mut open: Option<u32> = None;
            for (i, &word) in self.bits.iter().enumerate() {
                let base = (i * 64) as u32;
                let mut m = word;
                if let Some(x0) = open {
                    let n = (!m).trailing_zeros();
                    if n == 64 {
                        continue;
                    }
                    self.runs.push(run(row, y, x0, base + n));
                    open = None;
                    m &= !((1u64 << n) - 1);
                }
                while m != 0 {
                    let s = m.trailing_zeros();
                    // Zeros shift in from the top, so the run ends within the word or at its end.
                    let e = s + (!(m >> s)).trailing_zeros();
                    if e >= 64 {
                        open = Some(base + s);
                        break;
                    }
                    self.runs.push(run(row, y, base + s, base + e));
                    m &= !((1u64 << e) - 1);
                }
            }
            if let Some(x0) = open {
                self.runs.push(run(row, y, x0, w as u32));
            }
            let cur = first..self.runs.len();
            for i in cur.clone() {
                self.parent.push(i as u32);
            }
            // Join with the previous row's runs that touch (8-connectivity), by a merge walk.
            let (mut a, mut c) = (prev.start, cur.start);
            while a < prev.end && c < cur.end {
                let (ra, rc) = (&self.runs[a], &self.runs[c]);
                if ra.x0 <= rc.x1 && rc.x0 <= ra.x1 {
                    union(&mut self.parent, a as u32, c as u32);
                }
                if ra.x1 < rc.x1 {
                    a += 1;
                } else {
                    c += 1;
                }
            }
            prev = cur;
        }
    }

    /// The pixels of `row` darker than their chunk's threshold (the block thresholds of the
    /// current interval of block rows interpolated bilinearly: down each block column to the row,
    /// at `fy`, then across to the chunk), as a bit mask of 64 pixels a word in `bits` (bits
    /// past the row's end 0).
    #[inline]
    fn row_mask(&mut self, row: &[u8], fy: f32) {
        let [tl, tr, bl, br] = &self.chunk_corners;
        let f = &self.chunk_frac;
        let words = row.len() / 64;
        for (i, (word, px)) in self.bits.iter_mut().zip(row.chunks_exact(64)).enumerate() {
            let c = i * CHUNKS_PER_WORD;
            let lanes = |v: &[f32]| F4::load(v[c..c + 4].try_into().expect("four chunks"));
            let (tl, tr, bl, br) = (lanes(tl), lanes(tr), lanes(bl), lanes(br));
            let left = tl + (bl - tl) * fy;
            let right = tr + (br - tr) * fy;
            let t = left + (right - left) * lanes(f);
            *word = below_mask64(px.try_into().expect("a whole word"), t);
        }
        // The row's last, partial word, chunk by chunk, with the same arithmetic.
        if let Some(last) = self.bits.get_mut(words) {
            *last = 0;
            let start = words * CHUNKS_PER_WORD;
            for (k, pc) in row[words * 64..].chunks(CHUNK).enumerate() {
                let c = start + k;
                let left = tl[c] + (bl[c] - tl[c]) * fy;
                let right = tr[c] + (br[c] - tr[c]) * fy;
                // Thresholds lie in [0, 255): the cast only drops the fraction.
                let t = (left + (right - left) * f[c]) as i32 as u8;
                let m = match <&[u8; CHUNK]>::try_from(pc) {
                    Ok(full) => below_mask16(full, t),
                    Err(_) => pc
                        .iter()
                        .enumerate()
                        .fold(0, |m, (i, &v)| m | (u16::from(v < t) << i)),
                };
                *last |= (m as u64) << (CHUNK * k);
            }
        }
    }

    /// Steps 4-5: component moments, seed centres and filters.
    #[inline(never)]
    fn blobs(&mut self, out: &mut Vec<Blob>) {
        self.accs.clear();
        self.slot.clear();
        self.slot.resize(self.runs.len(), u32::MAX);
        for i in 0..self.runs.len() {
            let root = find(&mut self.parent, i as u32) as usize;
            let r = self.runs[i];
            if self.slot[root] == u32::MAX {
                self.slot[root] = self.accs.len() as u32;
                self.accs.push(Acc {
                    vmin: u8::MAX,
                    x0: u32::MAX,
                    y0: u32::MAX,
                    ..Acc::default()
                });
            }
            let a = &mut self.accs[self.slot[root] as usize];
            let n = (r.x1 - r.x0) as u64;
            let (x0, x1, y) = (r.x0 as u64, r.x1 as u64, r.y as u64);
            // Sums of x (twice) and x^2 over x0..x1 in closed form.
            let sx2 = n * (x0 + x1 - 1);
            let sq = |m: u64| m * (m + 1) * (2 * m + 1) / 6;
            let sxx = sq(x1 - 1) - if x0 > 0 { sq(x0 - 1) } else { 0 };
            a.n += n;
            a.sx2 += sx2;
            a.sy += y * n;
            a.sxx += sxx;
            a.sxy2 += y * sx2;
            a.syy += y * y * n;
            a.vmin = a.vmin.min(r.vmin);
            a.x0 = a.x0.min(r.x0);
            a.x1 = a.x1.max(r.x1 - 1);
            a.y0 = a.y0.min(r.y);
            a.y1 = a.y1.max(r.y);
        }
        let p = self.params;
        let (wmax, hmax) = (self.width as u32 - 1, self.height as u32 - 1);
        for i in 0..self.accs.len() {
            let a = self.accs[i];
            if a.n < p.min_area as u64 || a.n > p.max_area as u64 {
                continue;
            }
            if a.x0 == 0 || a.y0 == 0 || a.x1 >= wmax || a.y1 >= hmax {
                continue;
            }
            if self.touches_dark_block(&a) {
                continue;
            }
            let n = a.n as f64;
            let (sx, sxy) = (a.sx2 as f64 * 0.5, a.sxy2 as f64 * 0.5);
            let (mx, my) = (sx / n, a.sy as f64 / n);
            let cov = [
                a.sxx as f64 / n - mx * mx,
                sxy / n - mx * my,
                a.syy as f64 / n - my * my,
            ];
            let (l1, l2) = eigen2(cov[0], cov[1], cov[2]);
            // A one-pixel-wide blob has l2 = 0; the pixel's own extent (1/12) keeps it finite.
            let (l1, l2) = (l1 + 1.0 / 12.0, l2 + 1.0 / 12.0);
            if l1 > p.max_elongation * p.max_elongation * l2 {
                continue;
            }
            let fill = n / (4.0 * std::f64::consts::PI * (l1 * l2).sqrt());
            if fill < p.min_fill {
                continue;
            }
            let (x, y) = (mx, my);
            let bg = self.background_at(x, y);
            let contrast = 1.0 - a.vmin as f32 / bg.max(1.0);
            if contrast < p.min_contrast {
                continue;
            }
            out.push(Blob {
                x,
                y,
                area: a.n as u32,
                contrast,
                cov,
                bbox: [a.x0 as u16, a.y0 as u16, a.x1 as u16, a.y1 as u16],
            });
        }
    }
}

fn check_params(p: &DetectorParams) -> Result<(), DetectError> {
    let bad = |name, reason| Err(DetectError::Param { name, reason });
    if !(4..=256).contains(&p.block) {
        return bad("block", "must be 4 to 256 pixels");
    }
    if !(p.threshold > 0.0 && p.threshold < 1.0) {
        return bad("threshold", "must lie strictly between 0 and 1");
    }
    if !(0.0..1.0).contains(&p.min_contrast) {
        return bad("min_contrast", "must lie in [0, 1)");
    }
    if p.min_area == 0 || p.min_area > p.max_area {
        return bad("min_area", "must be positive and at most max_area");
    }
    if p.max_elongation.is_nan() || p.max_elongation < 1.0 {
        return bad("max_elongation", "must be at least 1");
    }
    if !(0.0..=1.0).contains(&p.min_fill) {
        return bad("min_fill", "must lie in [0, 1]");
    }
    if !(0.0..=16.0).contains(&p.refine_margin) {
        return bad("refine_margin", "must lie in [0, 16] pixels");
    }
    Ok(())
}

/// The interval of block centres holding `t` and the fraction along it, clamped at the ends.
#[inline]
fn locate(centres: &[f32], t: f32) -> (usize, f32) {
    let n = centres.len();
    let step = if n > 1 { centres[1] - centres[0] } else { 1.0 };
    let k = (((t - centres[0]) / step).max(0.0) as usize).min(n - 2);
    let f = ((t - centres[k]) / (centres[k + 1] - centres[k])).clamp(0.0, 1.0);
    (k, f)
}

/// A run of row `y` over `x0..x1`, with its darkest value.
#[inline]
fn run(row: &[u8], y: usize, x0: u32, x1: u32) -> Run {
    let vmin = row[x0 as usize..x1 as usize]
        .iter()
        .fold(u8::MAX, |m, &v| m.min(v));
    Run {
        y: y as u32,
        x0,
        x1,
        vmin,
    }
}

/// `ceil(t)` as an index, 0 for negative `t` (a cast, not the libm call baseline x86-64 makes).
#[inline]
fn ceil_index(t: f64) -> usize {
    if t <= 0.0 {
        return 0;
    }
    let f = t as usize;
    f + ((f as f64) < t) as usize
}

/// `floor(t)` as an index, 0 for negative `t`.
#[inline]
fn floor_index(t: f64) -> usize {
    if t <= 0.0 {
        0
    } else {
        t as usize
    }
}

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    let mut root = i;
    while parent[root as usize] != root {
        root = parent[root as usize];
    }
    while parent[i as usize] != root {
        let next = parent[i as usize];
        parent[i as usize] = root;
        i = next;
    }
    root
}

/// Joins two sets; the root is always the smaller index, so a component's root is its first run.
fn union(parent: &mut [u32], a: u32, b: u32) {
    let (ra, rb) = (find(parent, a), find(parent, b));
    if ra != rb {
        let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
        parent[hi as usize] = lo;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn union_find_keeps_the_smallest_index_as_root() {
        let mut p: Vec<u32> = (0..6).collect();
        union(&mut p, 4, 2);
        union(&mut p, 5, 4);
        union(&mut p, 1, 5);
        assert_eq!(find(&mut p, 5), 1);
        assert_eq!(find(&mut p, 2), 1);
        assert_eq!(find(&mut p, 3), 3);
    }

    #[test]
    fn row_masks_mark_the_pixels_below_their_chunks_threshold() {
        // 200 pixels: three whole words and a partial one with a short last chunk.
        let mut d = Detector::new(200, 40, DetectorParams::default()).unwrap();
        let mut rng = crate::geometry::Rng::new(3);
        let n = d.chunk_frac.len();
        for c in 0..n {
            for k in 0..4 {
                d.chunk_corners[k][c] = rng.range(0.0, 254.0) as f32;
            }
        }
        let row: Vec<u8> = (0..200).map(|_| rng.below(256) as u8).collect();
        for fy in [0.0f32, 0.3, 1.0] {
            d.row_mask(&row, fy);
            for (x, &v) in row.iter().enumerate() {
                let c = x / CHUNK;
                let [tl, tr, bl, br] = d.chunk_corners.each_ref().map(|v| v[c]);
                let (left, right) = (tl + (bl - tl) * fy, tr + (br - tr) * fy);
                let t = (left + (right - left) * d.chunk_frac[c]) as u8;
                let bit = d.bits[x / 64] >> (x % 64) & 1;
                assert_eq!(bit == 1, v < t, "pixel {x}");
            }
            assert_eq!(d.bits[3] >> 8, 0, "bits past the row's end");
        }
    }

    #[test]
    fn locate_clamps_outside_the_centres() {
        let c = [7.5f32, 23.5, 39.5];
        assert_eq!(locate(&c, 0.0), (0, 0.0));
        assert_eq!(locate(&c, 60.0), (1, 1.0));
        let (k, f) = locate(&c, 31.5);
        assert_eq!(k, 1);
        assert!((f - 0.5).abs() < 1e-6);
    }
}
