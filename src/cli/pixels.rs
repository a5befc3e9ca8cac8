//! `reconstruct`, `project` and `info`: the model on CSV files, and a configuration summary.

use super::{CliResult, Failure, SensorArgs};
use crate::geometry::{PixelPair, Side, StereoModel, StereoPoint, Vec3};
use crate::limits::MAX_CSV_VALUE;
use anyhow::{anyhow, Context};
use std::io::{BufRead, BufWriter, Write};
use std::path::{Path, PathBuf};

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

/// Reads a numeric CSV with `n` columns. The first line is a header unless it parses as numbers.
/// A row with empty fields (as `project` writes for a point out of view) is `None`, so rows stay
/// aligned through a chain of commands. Errors name the file and line.
pub fn read_csv(path: &Path, n: usize) -> CliResult<Vec<Option<Vec<f64>>>> {
    let name = path.display().to_string();
    // `-` is standard input; a device or a directory is refused, lines are capped.
    let reader: Box<dyn BufRead> = Box::new(std::io::BufReader::new(
        crate::limits::open_stream(path)
            .with_context(|| format!("{name}: cannot open"))
            .map_err(Failure::usage)?,
    ));
    let mut rows = Vec::new();
    for (i, line) in reader.lines().enumerate() {
        // Unreadable input (not text, say) is the user's to fix, like a bad row.
        let line = line
            .with_context(|| format!("{name}:{}: cannot read", i + 1))
            .map_err(Failure::usage)?;
        let t = line.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let fields: Vec<&str> = t.split(',').map(str::trim).collect();
        if fields.len() == n && fields.iter().any(|f| f.is_empty()) {
            if let Some(bad) = fields
                .iter()
                .find(|f| !f.is_empty() && f.parse::<f64>().is_err())
            {
                return Err(Failure::usage(anyhow!(
                    "{name}:{}: not a number: `{bad}`",
                    i + 1
                )));
            }
            rows.push(None);
            continue;
        }
        let parsed: Result<Vec<f64>, _> = fields.iter().map(|f| f.parse::<f64>()).collect();
        match parsed {
            Ok(v) if v.len() == n && v.iter().all(|x| x.abs() <= MAX_CSV_VALUE) => {
                rows.push(Some(v))
            }
            Ok(v) if v.len() != n => {
                return Err(Failure::usage(anyhow!(
                    "{name}:{}: expected {n} columns, found {}",
                    i + 1,
                    v.len()
                )))
            }
            Ok(_) => {
                return Err(Failure::usage(anyhow!(
                    "{name}:{}: values must be finite numbers within +-{MAX_CSV_VALUE}",
                    i + 1
                )))
            }
            Err(_) if rows.is_empty() && i == 0 => continue, // the header line
            Err(e) => {
                return Err(Failure::usage(anyhow!(
                    "{name}:{}: not a number ({e}) in `{t}`",
                    i + 1
                )))
            }
        }
    }
    Ok(rows)
}

fn output(path: &Option<PathBuf>) -> CliResult<Box<dyn Write>> {
    Ok(match path {
        None => Box::new(BufWriter::new(std::io::stdout().lock())),
        Some(p) => Box::new(BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("{}: cannot create", p.display()))?,
        )),
    })
}

pub fn reconstruct(a: ReconstructArgs) -> CliResult {
    let (_cfg, model) = a.sensor.load_model()?;
    let model = match a.method {
        Method::Rsrt => model,
        Method::Ttm => model.without_refraction(),
    };
    let rows = read_csv(&a.pixels, 4)?;
    // Empty input rows become NaN pixels, which reconstruct to no point: the row stays, empty.
    let pixels: Vec<PixelPair> = rows
        .iter()
        .map(|r| {
            r.as_ref()
                .map_or([f64::NAN; 4], |r| [r[0], r[1], r[2], r[3]])
        })
        .collect();
    let mut out = vec![None; pixels.len()];
    model.par_reconstruct_batch(&pixels, &mut out);
    let mut w = output(&a.output)?;
    writeln!(w, "x,y,z,gap")?;
    let mut missing = 0;
    for p in &out {
        match p {
            Some(StereoPoint { point, gap }) => {
                writeln!(w, "{:.6},{:.6},{:.6},{:.6}", point.x, point.y, point.z, gap)?
            }
            None => {
                missing += 1;
                writeln!(w, ",,,")?
            }
        }
    }
    w.flush()?;
    if missing > 0 {
        tracing::warn!(
            "{missing} of {} rows have no solution (written as empty fields)",
            out.len()
        );
    }
    Ok(())
}

pub fn project(a: ProjectArgs) -> CliResult {
    let (_cfg, model) = a.sensor.load_model()?;
    let rows = read_csv(&a.points, 3)?;
    let mut w = output(&a.output)?;
    writeln!(w, "ul,vl,ur,vr")?;
    let mut unseen = 0;
    let total = rows.len();
    for r in rows {
        let Some(r) = r else {
            writeln!(w, ",,,")?;
            continue;
        };
        let x = Vec3::new(r[0], r[1], r[2]);
        let (l, rr) = model.project_pair(&x);
        if l.is_none() || rr.is_none() {
            unseen += 1;
        }
        match (l, rr) {
            (Some(l), Some(rr)) => writeln!(w, "{:.9},{:.9},{:.9},{:.9}", l.x, l.y, rr.x, rr.y)?,
            (Some(l), None) => writeln!(w, "{:.9},{:.9},,", l.x, l.y)?,
            (None, Some(rr)) => writeln!(w, ",,{:.9},{:.9}", rr.x, rr.y)?,
            (None, None) => writeln!(w, ",,,")?,
        }
    }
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
    let (cfg, model) = a.sensor.load_model()?;
    let values = a.sensor.values(&cfg)?;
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
        println!("calibration parameters (bounds):");
        for p in &cfg.parameterisation.params {
            println!("  {:<8} [{}, {}]", p.name, p.lower, p.upper);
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
            format!("{} x {} squares of {} mm", b.cols, b.rows, b.square)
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
