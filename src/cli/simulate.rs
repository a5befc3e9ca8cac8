//! `simulate`: render a scene of a simulated sensor into a recording directory.

use super::{CliResult, Failure};
use crate::config::SensorConfig;
use crate::limits::MAX_RECORDING_FRAMES;
use crate::recording::{Layout, RecordingError, RecordingWriter};
use crate::sim::{RenderOptions, Scene, SimConfig, Simulation};
use anyhow::anyhow;
use std::path::PathBuf;

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum SceneArg {
    /// The undeformed gel with its markers (marker-based self-calibration).
    Rest,
    /// Scripted presses and slides of spherical and flat indenters.
    Press,
    /// A checkerboard pressed into the unpainted gel at random poses, tilted on flat gels (UMMR
    /// calibration; see --board-tilt).
    Checkerboard,
    /// The board seen by the bare cameras in air (in-air stereo calibration).
    Air,
    /// A probe dot pressed on a grid of points at the paper's depth steps.
    Probe,
}

impl From<SceneArg> for Scene {
    fn from(s: SceneArg) -> Self {
        match s {
            SceneArg::Rest => Scene::Rest,
            SceneArg::Press => Scene::Press,
            SceneArg::Checkerboard => Scene::Checkerboard,
            SceneArg::Air => Scene::Air,
            SceneArg::Probe => Scene::Probe,
        }
    }
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum LayoutArg {
    /// frames/NNNNNN_left.png and frames/NNNNNN_right.png
    Pair,
    /// one image frames/NNNNNN.png per frame, left half the left camera
    SideBySide,
}

#[derive(clap::Args, Debug)]
pub struct SimulateArgs {
    /// Sensor configuration: a TOML file, or a built-in design name (tip, palm2, palm1, biotip).
    #[arg(long, short = 'c', default_value = "tip")]
    pub config: String,
    #[arg(long, value_enum)]
    pub scene: SceneArg,
    /// Number of frames (default: rest 30, more than the daemon's start-up needs; press 90,
    /// checkerboard 15, air 20, probe the full grid).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Seed of everything random (same seed, same bytes).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Draw the true geometry inside the calibration bounds (assembly error) instead of nominal.
    #[arg(long)]
    pub perturb: bool,
    /// Gaussian sensor noise (grey levels).
    #[arg(long, default_value_t = 2.0)]
    pub noise: f64,
    /// Fast mode (cached rest image, no supersampling where the gel deforms).
    #[arg(long)]
    pub fast: bool,
    /// Supersampling grid S (S x S samples in pixels an edge crosses).
    #[arg(long, default_value_t = 3)]
    pub supersample: u32,
    /// Gaussian blur (pixels).
    #[arg(long, default_value_t = 0.0)]
    pub blur: f64,
    /// Exposure multiplier.
    #[arg(long, default_value_t = 1.0)]
    pub exposure: f64,
    /// Relative standard deviation of a random per-frame exposure change.
    #[arg(long, default_value_t = 0.0)]
    pub exposure_jitter: f64,
    /// RMS deviation (mm) of curved shells from their design shape (degree 2-3 harmonics).
    #[arg(long, default_value_t = 0.0)]
    pub shell_error: f64,
    /// Press scene: seconds of rest before the first press (default 0.5), part of --frames, so
    /// that a daemon replaying the recording starts up on an untouched gel.
    #[arg(long)]
    pub lead_in: Option<f64>,
    /// Checkerboard scene on a flat gel (Tip, Palm2.0): largest tilt in degrees of the boards,
    /// pressed in at a random tilt about a random in-plane axis with every square touching the
    /// gel and no point deeper than the design's deepest probe press (a tilt that would go
    /// deeper is reduced to the largest that fits; default: Tip 10, Palm2.0 and other flat
    /// sensors 8); 0 lays them flat on the contact, as `calibrate ummr --on-contact` needs.
    /// Tilted boards show the gel's index; flat ones do not. Curved designs press theirs tangent
    /// to the surface.
    #[arg(long, value_name = "DEG")]
    pub board_tilt: Option<f64>,
    /// Frame rate (frames per second) for the time stamps.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    #[arg(long, value_enum, default_value = "pair")]
    pub layout: LayoutArg,
    /// Replace a recording already in the output directory, or write into a non-empty directory
    /// that is not a recording.
    #[arg(long)]
    pub force: bool,
    /// Output recording directory.
    #[arg(long, short = 'o')]
    pub out: PathBuf,
}

/// Rest before a simulated press recording's first press (s).
const DEFAULT_LEAD_IN_S: f64 = 0.5;
/// Longest lead-in (s) and widest blur (px): the blur's kernel grows with it, per pixel.
const MAX_LEAD_IN_S: f64 = 600.0;
const MAX_BLUR_PX: f64 = 20.0;

pub fn simulate(a: SimulateArgs) -> CliResult {
    let cfg = SensorConfig::load_or_builtin(&a.config).map_err(Failure::usage)?;
    let text = super::config_text(&a.config)?;
    for (name, v, max, unit) in [
        ("--noise", a.noise, 255.0, "grey levels"),
        ("--blur", a.blur, MAX_BLUR_PX, "px"),
        ("--shell-error", a.shell_error, 10.0, "mm"),
        ("--exposure-jitter", a.exposure_jitter, 1.0, ""),
    ] {
        if !(v >= 0.0 && v <= max) {
            return Err(Failure::usage(anyhow!(
                "{name} {v} is outside 0 to {max} {unit}"
            )));
        }
    }
    for (name, v, max) in [("--exposure", a.exposure, 100.0), ("--fps", a.fps, 1000.0)] {
        if !(v > 0.0 && v <= max) {
            return Err(Failure::usage(anyhow!(
                "{name} {v} must be above 0, at most {max}"
            )));
        }
    }
    if let Some(n) = a.frames.filter(|&n| n > MAX_RECORDING_FRAMES) {
        return Err(Failure::usage(anyhow!(
            "--frames {n} is more than the {MAX_RECORDING_FRAMES} frames a recording may have"
        )));
    }
    if a.supersample == 0 || a.supersample > 8 {
        return Err(Failure::usage(anyhow!("--supersample must be 1 to 8")));
    }
    if a.lead_in.is_some() && !matches!(a.scene, SceneArg::Press) {
        return Err(Failure::usage(anyhow!(
            "--lead-in applies to --scene press"
        )));
    }
    let lead_in_s = a.lead_in.unwrap_or(DEFAULT_LEAD_IN_S);
    if !(0.0..=MAX_LEAD_IN_S).contains(&lead_in_s) {
        return Err(Failure::usage(anyhow!(
            "--lead-in {lead_in_s} is outside 0 to {MAX_LEAD_IN_S} s"
        )));
    }
    if a.board_tilt.is_some() && !matches!(a.scene, SceneArg::Checkerboard) {
        return Err(Failure::usage(anyhow!(
            "--board-tilt applies to --scene checkerboard"
        )));
    }
    if let Some(t) = a.board_tilt {
        if !(0.0..=30.0).contains(&t) {
            return Err(Failure::usage(anyhow!(
                "--board-tilt must be 0 to 30 degrees"
            )));
        }
    }
    if a.frames == Some(0) {
        return Err(Failure::usage(anyhow!("--frames must be at least 1")));
    }
    let sim_cfg = SimConfig {
        scene: a.scene.into(),
        frames: a.frames,
        seed: a.seed,
        perturb: a.perturb,
        shell_error: a.shell_error,
        render: RenderOptions {
            supersample: a.supersample,
            noise_sigma: a.noise,
            blur_sigma: a.blur,
            exposure: a.exposure,
            fast: a.fast,
        },
        frame_rate: a.fps,
        exposure_jitter: a.exposure_jitter,
        lead_in_s: if matches!(a.scene, SceneArg::Press) {
            lead_in_s
        } else {
            0.0
        },
        board_tilt_deg: a.board_tilt,
        ..SimConfig::default()
    };
    let sim = Simulation::new(&cfg, sim_cfg).map_err(Failure::usage)?;
    let layout = match a.layout {
        LayoutArg::Pair => Layout::Pair,
        LayoutArg::SideBySide => Layout::SideBySide,
    };
    super::check_out_dir(&a.out, a.force)?;
    // A directory that cannot be created is a failure while working (exit 1, as every tool's
    // unwritable output); a recording already there is the argument's problem.
    let mut writer = RecordingWriter::create(&a.out, sim.header(text, layout), a.force).map_err(
        |e| match e {
            RecordingError::Io { .. } => Failure::from(e),
            e => Failure::usage(e),
        },
    )?;
    let bar = super::common::bar_with_eta(
        sim.len() as u64,
        &format!("{} {}", cfg.name, a.scene_name()),
        "frames",
    );
    for i in 0..sim.len() {
        let f = sim
            .render(i)
            .ok_or_else(|| anyhow!("frame {i} is not in the script"))?;
        writer.write_frame(f.stamp_s, &f.left, &f.right, Some(&f.truth))?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let n = writer.len();
    let dir = writer.finish()?;
    println!(
        "wrote {n} frame{} of scene {} to {}",
        if n == 1 { "" } else { "s" },
        a.scene_name(),
        dir.display()
    );
    Ok(())
}

impl SimulateArgs {
    fn scene_name(&self) -> &'static str {
        Scene::from(self.scene).name()
    }
}
