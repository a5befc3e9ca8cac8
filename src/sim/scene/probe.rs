//! The probe scene's script: a grid of points over the visible surface, each pressed by the
//! probe through the design's depths with the dark dot at its tip.

use super::probe_depths;
use super::Simulation;
use crate::geometry::math::{Real, Vec3};
use crate::sim::deform::{Indentation, Indenter};
use crate::sim::render::{FrameSpec, Paint, View};
use crate::sim::sensor::tangent_basis;
use crate::sim::SimError;

impl Simulation {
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

    pub(super) fn script_probe(&self) -> Result<Vec<FrameSpec>, SimError> {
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
