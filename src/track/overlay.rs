//! The overlay of a frame's markers for a person to check: what `gelstereo detect --overlay`
//! writes and the daemon publishes on `~/markers/image`. [`Overlay::capture`] takes what is
//! needed from the tracker right after a frame (cheap: the blobs and marker centres), so that
//! [`Overlay::draw`] can run later on another thread.

use crate::detect::markers::Blob;
use crate::geometry::{Side, Vec2};
use crate::track::{TrackState, TrackedMarker, Tracker};
use image::{GrayImage, Rgb, RgbImage};

/// A blob as drawn.
#[derive(Clone, Debug, PartialEq)]
struct BlobView {
    centre: Vec2,
    /// Semi-axes (px).
    axes: (f64, f64),
    angle: f64,
    /// The marker it was identified as.
    id: Option<u32>,
}

/// One image's markers.
#[derive(Clone, Debug, Default, PartialEq)]
struct SideView {
    blobs: Vec<BlobView>,
    /// Found this frame: id and centre.
    tracked: Vec<(u32, Vec2)>,
    /// Lost: id and where its neighbours put it.
    lost: Vec<(u32, Vec2)>,
}

/// What one frame's overlay shows; see the module documentation.
#[derive(Clone, Debug, PartialEq)]
pub struct Overlay {
    sides: [SideView; 2],
    /// Left/right match lines: id, left and right centres.
    matches: Vec<(u32, Vec2, Vec2)>,
    /// Ids of markers in contact, sorted.
    pressed: Vec<u32>,
}

/// A colour per id (hashed hues, avoiding red), the same in both images.
fn id_colour(id: u32) -> Rgb<u8> {
    let hash = (id as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
    let h = 0.7 + (hash as f64 / (1u64 << 24) as f64) * 4.6;
    let x = 1.0 - (h % 2.0 - 1.0).abs();
    let (r, g, b) = match h as u32 {
        0 => (1.0, x, 0.0),
        1 => (x, 1.0, 0.0),
        2 => (0.0, 1.0, x),
        3 => (0.0, x, 1.0),
        4 => (x, 0.0, 1.0),
        _ => (1.0, 0.0, x),
    };
    let s = |v: f64| (60.0 + 195.0 * v) as u8;
    Rgb([s(r), s(g), s(b)])
}

const RED: Rgb<u8> = Rgb([255, 40, 40]);
const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
const SHADOW: Rgb<u8> = Rgb([0, 0, 0]);
const YELLOW: Rgb<u8> = Rgb([255, 230, 40]);

/// Overlays are drawn at twice the image size, so that ids (3 x 5 glyphs, doubled) fit between
/// neighbouring markers and centres show their sub-pixel position.
const SCALE: f64 = 2.0;
/// Height of the legend strip above the images (overlay pixels).
const LEGEND_PX: u32 = 28;
/// A left/right match line is drawn for the markers whose id is a multiple of this: all of them
/// would hide the images.
const MATCH_EVERY: u32 = 16;

/// 3 x 5 glyphs, one row of three bits per entry, top row first; unknown characters are blank.
fn glyph(ch: char) -> [u8; 5] {
    match ch.to_ascii_uppercase() {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        ':' => [0, 2, 0, 2, 0],
        '.' => [0, 0, 0, 0, 2],
        ',' => [0, 0, 0, 2, 4],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        '/' => [1, 1, 2, 4, 4],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        _ => [0; 5],
    }
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

/// Text with its top-left at (x, y), glyph pixels `px` wide, on a one-pixel dark outline so it
/// reads on bright gel and dark markers alike. Returns the x after the text.
fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, px: i64, c: Rgb<u8>) -> i64 {
    for pass in 0..2 {
        for (k, ch) in s.chars().enumerate() {
            let x0 = x + 4 * px * k as i64;
            for (row, bits) in glyph(ch).iter().enumerate() {
                for col in 0..3 {
                    if bits >> (2 - col) & 1 == 0 {
                        continue;
                    }
                    let (gx, gy) = (x0 + col * px, y + row as i64 * px);
                    for dy in 0..px {
                        for dx in 0..px {
                            if pass == 0 {
                                for (ox, oy) in [(-1, 0), (1, 0), (0, -1), (0, 1)] {
                                    put(img, gx + dx + ox, gy + dy + oy, SHADOW);
                                }
                            } else {
                                put(img, gx + dx, gy + dy, c);
                            }
                        }
                    }
                }
            }
        }
    }
    x + 4 * px * s.chars().count() as i64
}

fn line(img: &mut RgbImage, a: Vec2, b: Vec2, c: Rgb<u8>) {
    let n = (b - a).abs().max().ceil().max(1.0) as usize;
    for k in 0..=n {
        let p = a + (b - a) * (k as f64 / n as f64);
        put(img, p.x.round() as i64, p.y.round() as i64, c);
    }
}

/// An image point (pixel centres at integers) in the overlay of the image at column offset `dx`.
fn to_overlay(p: Vec2, dx: f64) -> Vec2 {
    Vec2::new(
        (p.x + 0.5) * SCALE - 0.5 + dx,
        (p.y + 0.5) * SCALE - 0.5 + LEGEND_PX as f64,
    )
}

fn ring(img: &mut RgbImage, centre: Vec2, radius: f64, c: Rgb<u8>) {
    let steps = (radius * 8.0).max(24.0) as usize;
    for k in 0..steps {
        let t = std::f64::consts::TAU * k as f64 / steps as f64;
        let p = centre + Vec2::new(t.cos(), t.sin()) * radius;
        put(img, p.x.round() as i64, p.y.round() as i64, c);
    }
}

fn ellipse(img: &mut RgbImage, b: &BlobView, dx: f64, c: Rgb<u8>) {
    let (a, bb) = b.axes;
    let (s, co) = b.angle.sin_cos();
    let centre = to_overlay(b.centre, dx);
    let steps = ((a + bb) * 4.0 * SCALE).max(24.0) as usize;
    for k in 0..steps {
        let t = std::f64::consts::TAU * k as f64 / steps as f64;
        let (u, v) = ((a + 1.0) * t.cos(), (bb + 1.0) * t.sin());
        let p = centre + Vec2::new(u * co - v * s, u * s + v * co) * SCALE;
        put(img, p.x.round() as i64, p.y.round() as i64, c);
    }
}

impl Overlay {
    /// What a frame's overlay shows, taken from the tracker right after its update on `bl` and
    /// `br`; `pressed` are the ids of the markers in contact (the daemon's contact region).
    pub fn capture(
        tracker: &Tracker,
        markers: &[TrackedMarker],
        bl: &[Blob],
        br: &[Blob],
        pressed: &[u32],
    ) -> Overlay {
        let mut sides: [SideView; 2] = Default::default();
        for (k, (blobs, side)) in [(bl, Side::Left), (br, Side::Right)]
            .into_iter()
            .enumerate()
        {
            // Which id each blob was given.
            let mut ids = vec![None; blobs.len()];
            for m in markers {
                if let Some(slot) = tracker.blob_of(m.id, side).and_then(|i| ids.get_mut(i)) {
                    *slot = Some(m.id);
                }
            }
            let v = &mut sides[k];
            v.blobs = blobs
                .iter()
                .zip(ids)
                .map(|(b, id)| {
                    let (a, bb, angle) = b.ellipse();
                    BlobView {
                        centre: b.center(),
                        axes: (a, bb),
                        angle,
                        id,
                    }
                })
                .collect();
            for m in markers {
                let (p, state) = match side {
                    Side::Left => (m.left, m.left_state),
                    Side::Right => (m.right, m.right_state),
                };
                match (p, state) {
                    (Some(p), TrackState::Tracked) => v.tracked.push((m.id, p)),
                    _ => {
                        if let Some((q, TrackState::Missing(_))) = tracker.estimate(m.id, side) {
                            v.lost.push((m.id, q));
                        }
                    }
                }
            }
        }
        let matches = markers
            .iter()
            .filter(|m| m.id % MATCH_EVERY == 0)
            .filter_map(|m| Some((m.id, m.left?, m.right?)))
            .collect();
        let mut pressed = pressed.to_vec();
        pressed.sort_unstable();
        Overlay {
            sides,
            matches,
            pressed,
        }
    }

    /// Left and right images side by side at twice their size, dimmed, under a legend headed
    /// `title`: every blob's outline (red where no marker was identified), each marker's centre
    /// (a cross) and id in its colour, a red x with the id where a marker was lost, a yellow ring
    /// around each marker in contact, and a line between the two images' centres of every 16th
    /// marker.
    pub fn draw(&self, title: &str, left: &GrayImage, right: &GrayImage) -> RgbImage {
        let (w, h) = (left.width(), left.height());
        let s = SCALE as u32;
        let (ow, top) = (w * s, LEGEND_PX);
        let mut img = RgbImage::from_pixel(2 * ow, h * s + top, Rgb([24, 24, 24]));
        for (k, src) in [left, right].into_iter().enumerate() {
            for (x, y, p) in src.enumerate_pixels() {
                let v = (p[0] as u32 * 3 / 4) as u8;
                for j in 0..s {
                    for i in 0..s {
                        img.put_pixel(x * s + i + k as u32 * ow, y * s + j + top, Rgb([v, v, v]));
                    }
                }
            }
        }
        let (mut found, mut lost) = ([0usize; 2], [0usize; 2]);
        for (k, v) in self.sides.iter().enumerate() {
            let dx = (k as u32 * ow) as f64;
            for b in &v.blobs {
                ellipse(&mut img, b, dx, b.id.map_or(RED, id_colour));
            }
            // Crosses and ids after all outlines, so that no outline covers a label.
            for &(id, q) in &v.lost {
                // A marker lost in this image: a red x where its neighbours put it.
                if q.x >= 0.0 && q.y >= 0.0 && q.x < w as f64 && q.y < h as f64 {
                    lost[k] += 1;
                    let o = to_overlay(q, dx);
                    let (x, y) = (o.x.round() as i64, o.y.round() as i64);
                    for d in -4..=4 {
                        put(&mut img, x + d, y + d, RED);
                        put(&mut img, x + d, y - d, RED);
                    }
                    text(&mut img, x + 6, y - 14, &id.to_string(), 2, RED);
                }
            }
            for &(id, p) in &v.tracked {
                found[k] += 1;
                let c = id_colour(id);
                let o = to_overlay(p, dx);
                let (x, y) = (o.x.round() as i64, o.y.round() as i64);
                for d in -2..=2 {
                    put(&mut img, x + d, y, c);
                    put(&mut img, x, y + d, c);
                }
                text(&mut img, x + 6, y - 14, &id.to_string(), 2, c);
                if self.pressed.binary_search(&id).is_ok() {
                    ring(&mut img, o, 7.0, YELLOW);
                    ring(&mut img, o, 8.0, YELLOW);
                }
            }
        }
        for &(id, l, r) in &self.matches {
            line(
                &mut img,
                to_overlay(l, 0.0),
                to_overlay(r, ow as f64),
                id_colour(id),
            );
        }
        // The legend: what is shown, and the counts per image.
        let y = 4;
        let mut x = text(&mut img, 6, y, title, 2, WHITE) + 24;
        x = text(
            &mut img,
            x,
            y,
            "ID + CENTRE, OUTLINE: BLOB",
            2,
            id_colour(1),
        ) + 24;
        x = text(&mut img, x, y, "RED OUTLINE: NO ID, RED X: LOST", 2, RED) + 24;
        if !self.pressed.is_empty() {
            x = text(&mut img, x, y, "YELLOW RING: IN CONTACT", 2, YELLOW) + 24;
        }
        text(
            &mut img,
            x,
            y,
            &format!("LINES: LEFT-RIGHT MATCHES (EVERY {MATCH_EVERY}TH ID)"),
            2,
            WHITE,
        );
        for (k, name) in ["LEFT", "RIGHT"].into_iter().enumerate() {
            let x0 = (k as u32 * ow) as i64 + 6;
            text(
                &mut img,
                x0,
                y + 13,
                &format!("{name}: {} MARKERS, {} LOST", found[k], lost[k]),
                2,
                WHITE,
            );
        }
        img
    }
}
