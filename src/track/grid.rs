//! A uniform grid over the image for nearest-neighbour queries on blob centres, rebuilt per frame
//! into buffers it keeps (compressed rows: a count per cell, then the items cell by cell).

use crate::geometry::math::{Real, Vec2};

/// A point found by a query: its index and its distance.
pub type Found = Option<(usize, Real)>;

/// Points indexed by cell.
#[derive(Clone, Debug, Default)]
pub struct PointGrid {
    cell: Real,
    inv: Real,
    nx: usize,
    ny: usize,
    starts: Vec<u32>,
    items: Vec<u32>,
    points: Vec<Vec2>,
}

impl PointGrid {
    /// An empty grid covering `width` x `height` pixels with square cells of `cell` pixels.
    pub fn new(width: u32, height: u32, cell: Real) -> Self {
        let cell = cell.max(1.0);
        let nx = (width as Real / cell).ceil().max(1.0) as usize;
        let ny = (height as Real / cell).ceil().max(1.0) as usize;
        Self {
            cell,
            inv: 1.0 / cell,
            nx,
            ny,
            starts: vec![0; nx * ny + 1],
            items: Vec::new(),
            points: Vec::new(),
        }
    }

    pub fn cell(&self) -> Real {
        self.cell
    }

    #[inline]
    fn cell_of(&self, p: &Vec2) -> (usize, usize) {
        let cx = (p.x * self.inv).max(0.0) as usize;
        let cy = (p.y * self.inv).max(0.0) as usize;
        (cx.min(self.nx - 1), cy.min(self.ny - 1))
    }

    /// Replaces the indexed points (positions outside the grid go to its border cells).
    pub fn rebuild(&mut self, points: impl IntoIterator<Item = Vec2>) {
        self.points.clear();
        self.points.extend(points);
        self.starts.iter_mut().for_each(|s| *s = 0);
        for p in &self.points {
            let (cx, cy) = self.cell_of(p);
            self.starts[cy * self.nx + cx + 1] += 1;
        }
        for i in 0..self.nx * self.ny {
            self.starts[i + 1] += self.starts[i];
        }
        self.items.clear();
        self.items.resize(self.points.len(), 0);
        // Fill with each cell's start as a moving cursor, then shift the starts back.
        for i in 0..self.points.len() {
            let (cx, cy) = self.cell_of(&self.points[i]);
            let k = cy * self.nx + cx;
            self.items[self.starts[k] as usize] = i as u32;
            self.starts[k] += 1;
        }
        for k in (1..=self.nx * self.ny).rev() {
            self.starts[k] = self.starts[k - 1];
        }
        self.starts[0] = 0;
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    pub fn point(&self, i: usize) -> Vec2 {
        self.points[i]
    }

    /// Calls `f(index, distance)` for every point within `radius` of `q`.
    pub fn for_each_within(&self, q: &Vec2, radius: Real, mut f: impl FnMut(usize, Real)) {
        let r = radius.max(0.0);
        let lo = self.cell_of(&Vec2::new(q.x - r, q.y - r));
        let hi = self.cell_of(&Vec2::new(q.x + r, q.y + r));
        let r2 = r * r;
        for cy in lo.1..=hi.1 {
            for cx in lo.0..=hi.0 {
                let k = cy * self.nx + cx;
                for &i in &self.items[self.starts[k] as usize..self.starts[k + 1] as usize] {
                    let d2 = (self.points[i as usize] - q).norm_squared();
                    if d2 <= r2 {
                        f(i as usize, d2.sqrt());
                    }
                }
            }
        }
    }

    /// The nearest and second-nearest points within `radius` of `q`, skipping those `skip` rejects:
    /// `(index, distance)` of each.
    pub fn nearest2(&self, q: &Vec2, radius: Real, skip: impl Fn(usize) -> bool) -> (Found, Found) {
        let mut best: Found = None;
        let mut second: Found = None;
        self.for_each_within(q, radius, |i, d| {
            if skip(i) {
                return;
            }
            if best.is_none_or(|b| d < b.1) {
                second = best;
                best = Some((i, d));
            } else if second.is_none_or(|s| d < s.1) {
                second = Some((i, d));
            }
        });
        (best, second)
    }

    /// The nearest point within `radius` of `q`.
    pub fn nearest(&self, q: &Vec2, radius: Real) -> Found {
        self.nearest2(q, radius, |_| false).0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Rng;

    #[test]
    fn grid_queries_agree_with_brute_force() {
        let mut rng = Rng::new(4);
        let pts: Vec<Vec2> = (0..500)
            .map(|_| Vec2::new(rng.range(-20.0, 660.0), rng.range(-20.0, 500.0)))
            .collect();
        let mut g = PointGrid::new(640, 480, 17.0);
        g.rebuild(pts.iter().copied());
        for _ in 0..300 {
            let q = Vec2::new(rng.range(0.0, 640.0), rng.range(0.0, 480.0));
            let r = rng.range(1.0, 60.0);
            let mut brute: Vec<(usize, f64)> = pts
                .iter()
                .enumerate()
                .map(|(i, p)| (i, (p - q).norm()))
                .filter(|x| x.1 <= r)
                .collect();
            brute.sort_by(|a, b| a.1.total_cmp(&b.1));
            let (b, s) = g.nearest2(&q, r, |_| false);
            assert_eq!(b.map(|x| x.0), brute.first().map(|x| x.0));
            assert_eq!(s.map(|x| x.0), brute.get(1).map(|x| x.0));
            let mut n = 0;
            g.for_each_within(&q, r, |_, _| n += 1);
            assert_eq!(n, brute.len());
        }
    }
}
