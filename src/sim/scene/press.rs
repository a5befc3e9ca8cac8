//! The press scene's script: rest frames, then indenters (spheres, flat punches) pressing in,
//! sliding and lifting over the visible markers, with fast moves between presses.

use super::{max_depth, Simulation};
use crate::geometry::math::{Real, Rng, Vec3};
use crate::sim::deform::{Indentation, Indenter};
use crate::sim::render::{FrameSpec, Paint, View};
use crate::sim::sensor::tangent_basis;
use crate::sim::SimError;

impl Simulation {
    pub(super) fn script_press(&self, rng: &mut Rng) -> Result<Vec<FrameSpec>, SimError> {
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
}

/// Smooth 0 -> 1 ease (cubic).
fn ease(x: Real) -> Real {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}
