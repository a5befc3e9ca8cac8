//! `reconstruct`, `project` and `info`: the model on CSV files, and a configuration summary.

use super::csv::{self, Row};
use super::{CliResult, SensorArgs};
use crate::geometry::{PixelPair, ProjectionGuide, Side, StereoModel, StereoPoint, Vec2, Vec3};
use anyhow::{anyhow, Context};
use std::io::{BufWriter, Write};
use std::path::PathBuf;

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// Refractive stereo ray tracing (the paper's GU-RSRT).
    Rsrt,
    /// Plain triangulation ignoring refraction (the TTM baseline).
    Ttm,
}

#[derive(clap::Args, Debug)]
pub struct ReconstructArgs {
    #[command(flatten)]
    pub sensor: SensorArgs,
    #[arg(long, value_enum, default_value = "rsrt")]
    pub method: Method,
    /// Output CSV (default: standard output).
    #[arg(long, short = 'o')]
    pub output: Option<PathBuf>,
    /// Input CSV with a header line and rows `ul,vl,ur,vr` (raw pixels; `-` for standard input).
    pub pixels: PathBuf,
}

#[derive(clap::Args, Debug)]
pub struct ProjectArgs {
    #[command(flatten)]
    pub sensor: SensorArgs,
    #[arg(long, short = 'o')]
    pub output: Option<PathBuf>,
    /// Input CSV with a header line and rows `x,y,z` (mm, left camera frame; `-` for stdin).
    pub points: PathBuf,
}

#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    #[command(flatten)]
    pub sensor: SensorArgs,
    /// Print the configuration's TOML instead of the summary (a built-in design's embedded
    /// file), as a starting point for a sensor configuration of one's own.
    #[arg(long, conflicts_with = "calibration")]
    pub toml: bool,
}

fn output(path: &Option<PathBuf>) -> CliResult<Box<dyn Write>> {
    const CAPACITY: usize = 1 << 16;
    Ok(match path {
        None => Box::new(BufWriter::with_capacity(CAPACITY, std::io::stdout().lock())),
        Some(p) => Box::new(BufWriter::with_capacity(
            CAPACITY,
            std::fs::File::create(p).with_context(|| format!("{}: cannot create", p.display()))?,
        )),
    })
}

/// `reconstruct`: streamed ([`csv::stream`]), rows reconstructed in parallel chunks. Empty input
/// rows become NaN pixels, which reconstruct to no point: the row stays, empty.
pub fn reconstruct(a: ReconstructArgs) -> CliResult {
    let (_, _, model) = a.sensor.load_model()?;
    let model = match a.method {
        Method::Rsrt => model,
        Method::Ttm => model.without_refraction(),
    };
    let input = csv::open(&a.pixels)?;
    let mut w = output(&a.output)?;
    writeln!(w, "x,y,z,gap")?;
    let (rows, missing) = csv::stream::<4, _>(input, &mut w, |chunk, text| {
        let pixels: Vec<PixelPair> = chunk
            .iter()
            .map(|r| match r {
                Row::Values(v) => *v,
                _ => [f64::NAN; 4],
            })
            .collect();
        let mut out = vec![None; pixels.len()];
        model.reconstruct_batch(&pixels, &mut out);
        text.reserve(out.len() * 48);
        let mut none = 0;
        for p in &out {
            match p {
                Some(StereoPoint { point, gap }) => {
                    for (k, v) in [point.x, point.y, point.z, *gap].into_iter().enumerate() {
                        if k > 0 {
                            text.push(b',');
                        }
                        csv::push_fixed(text, v, 6);
                    }
                    text.push(b'\n');
                }
                None => {
                    none += 1;
                    text.extend_from_slice(b",,,\n");
                }
            }
        }
        none
    })?;
    w.flush()?;
    if missing > 0 {
        tracing::warn!("{missing} of {rows} rows have no solution (written as empty fields)");
    }
    Ok(())
}

/// `project`: streamed like [`reconstruct`], each camera's Gauss-Newton started from a table over
/// the gel the markers move in ([`ProjectionGuide`]).
pub fn project(a: ProjectArgs) -> CliResult {
    let (cfg, values, model) = a.sensor.load_model()?;
    let gel = crate::calibration::predict::gel_samples(&cfg, &model, &values);
    let guide = ProjectionGuide::new(&model, &gel);
    let input = csv::open(&a.points)?;
    let mut w = output(&a.output)?;
    writeln!(w, "ul,vl,ur,vr")?;
    let (total, unseen) = csv::stream::<3, _>(input, &mut w, |chunk, text| {
        text.reserve(chunk.len() * 64);
        let mut unseen = 0;
        let pixel = |text: &mut Vec<u8>, p: Option<Vec2>| {
            if let Some(p) = p {
                csv::push_fixed(text, p.x, 9);
                text.push(b',');
                csv::push_fixed(text, p.y, 9);
            } else {
                text.push(b',');
            }
        };
        for r in chunk {
            let Row::Values(v) = r else {
                text.extend_from_slice(b",,,\n");
                continue;
            };
            let (l, rr) = guide.project_pair(&Vec3::new(v[0], v[1], v[2]));
            if l.is_none() || rr.is_none() {
                unseen += 1;
            }
            pixel(text, l);
            text.push(b',');
            pixel(text, rr);
            text.push(b'\n');
        }
        unseen
    })?;
    w.flush()?;
    if unseen > 0 {
        tracing::warn!(
            "{unseen} of {total} points have no image in one or both cameras (outside the view, \
             not in the gel, or behind total internal reflection; written as empty fields)"
        );
    }
    Ok(())
}

/// How many reference markers both cameras see, and the TTM error on them.
pub fn marker_visibility(model: &StereoModel, markers: &[Vec3]) -> (usize, f64) {
    let ttm = model.without_refraction();
    let (mut n, mut err) = (0, 0.0);
    for m in markers {
        if let (Some(l), Some(r)) = (model.project(Side::Left, m), model.project(Side::Right, m)) {
            n += 1;
            if let Some(p) = ttm.reconstruct(&[l.x, l.y, r.x, r.y]) {
                err += (p.point - m).norm();
            }
        }
    }
    (n, if n > 0 { err / n as f64 } else { f64::NAN })
}

/// Six significant digits, written as short as they go: an imported calibration's coefficients
/// carry seventeen.
fn short(k: f64) -> String {
    format!("{}", format!("{k:.5e}").parse::<f64>().unwrap_or(k))
}

pub fn info(a: InfoArgs) -> CliResult {
    if a.toml {
        // Validated first, so that what is printed is a configuration that loads.
        a.sensor.load_config()?;
        print!("{}", super::config_text(&a.sensor.config)?);
        return Ok(());
    }
    let (cfg, values, model) = a.sensor.load_model()?;
    println!("{} (id {}) from {}", cfg.name, cfg.id, cfg.path.display());
    if let Some(d) = cfg.design_kind {
        println!("design: {}", d.title());
    }
    for (side, c) in [("left", &cfg.rig.left), ("right", &cfg.rig.right)] {
        let dist: Vec<String> = c.distortion.to_array().iter().map(|k| short(*k)).collect();
        println!(
            "{side:>5} camera: {}x{}  f = ({:.2}, {:.2})  c = ({:.2}, {:.2})  dist = [{}]",
            c.width,
            c.height,
            c.fx,
            c.fy,
            c.cx,
            c.cy,
            dist.join(", ")
        );
    }
    let t = cfg.rig.translation;
    println!(
        "baseline: {:.3} mm  (right centre at [{:.3}, {:.3}, {:.3}] in the left frame)",
        t.norm(),
        t.x,
        t.y,
        t.z
    );
    println!("refracting surfaces (from the cameras outwards):");
    for (i, s) in cfg.design.surfaces.iter().enumerate() {
        let mu = s.medium.resolve(&values).unwrap_or(f64::NAN);
        println!("  {i}: {:<32} then mu = {mu:.4}", s.name);
    }
    println!("values:");
    for (k, v) in values.iter() {
        println!("  {k:<8} = {v:.6}");
    }
    if !cfg.parameterisation.is_empty() {
        println!("calibration parameters (bounds; tolerance: the weak prior's deviation):");
        for p in &cfg.parameterisation.params {
            let t = crate::calibration::mbsc::prior_sigma(p, crate::calibration::mbsc::PRIOR_WIDTH);
            let stated = if p.tolerance.is_some() {
                ""
            } else {
                " (half the bounds)"
            };
            println!(
                "  {:<8} [{}, {}]  tolerance {}{stated}",
                p.name,
                p.lower,
                p.upper,
                short(t)
            );
        }
    }
    let markers: Vec<Vec3> = cfg
        .markers_at(&values)
        .map_err(|e| anyhow!("{e}"))?
        .iter()
        .map(|m| m.position)
        .collect();
    let (both, ttm) = marker_visibility(&model, &markers);
    println!(
        "markers: {} in the layout, {both} visible in both cameras; dot radius {} mm",
        markers.len(),
        cfg.markers.dot_radius()
    );
    println!("TTM (ignoring refraction) mean error on the markers: {ttm:.3} mm");
    let board = |b: Option<crate::config::sensor::BoardSpec>| {
        b.map_or("none".to_string(), |b| {
            format!(
                "{} x {} squares of {} mm",
                b.squares_x, b.squares_y, b.square
            )
        })
    };
    println!(
        "checkerboard: {} pressed into the gel, {} in air",
        board(cfg.board),
        board(cfg.air_board)
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn coefficients_are_shown_to_six_significant_digits() {
        assert_eq!(super::short(-0.15227222972653642), "-0.152272");
        assert_eq!(super::short(0.0005944763054859083), "0.000594476");
        assert_eq!(super::short(-0.011), "-0.011");
        assert_eq!(super::short(0.0), "0");
    }
}
