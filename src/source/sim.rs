//! The live simulated sensor: the simulator's fast renderer ([`crate::sim`]) playing a script of
//! rest frames (enough for the daemon's start-up self-calibration) followed by the press scene,
//! looped, at a set rate or as fast as it renders. Also writes the same script as a recording.

use super::{sleep_until, Frame, Next, Source, SourceError};
use crate::config::SensorConfig;
use crate::recording::{Layout, RecordingError, RecordingWriter};
use crate::sim::scene::mix;
use crate::sim::{FrameSpec, Paint, RenderOptions, Scene, SimConfig, SimError, Simulation, View};
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

/// The simulated source's script and pace.
#[derive(Clone, Debug, PartialEq)]
pub struct SimSourceConfig {
    /// Rest frames at the start (and never again): the start-up calibration's input.
    pub rest_frames: usize,
    /// Frames of the press scene, played in a loop after the rest frames.
    pub press_frames: usize,
    /// Frames per second; `None` renders as fast as it can.
    pub rate_hz: Option<f64>,
    pub seed: u64,
    /// Sensor noise (grey levels).
    pub noise_sigma: f64,
    /// Render a "true" sensor drawn inside the calibration bounds (assembly error).
    pub perturb: bool,
}

impl Default for SimSourceConfig {
    fn default() -> Self {
        Self {
            rest_frames: 30,
            press_frames: 90,
            rate_hz: Some(30.0),
            seed: 1,
            noise_sigma: 2.0,
            perturb: false,
        }
    }
}

/// The simulation and its script: frame `k` of the stream is a rest frame for `k < rest_frames`,
/// then press frame `(k - rest_frames) % press_frames`.
#[derive(Debug)]
pub struct SimScript {
    pub sim: Simulation,
    pub config: SimSourceConfig,
    rest: FrameSpec,
}

impl SimScript {
    pub fn new(cfg: &SensorConfig, config: SimSourceConfig) -> Result<Self, SimError> {
        let sim = Simulation::new(
            cfg,
            SimConfig {
                scene: Scene::Press,
                frames: Some(config.press_frames.max(1)),
                seed: config.seed,
                perturb: config.perturb,
                render: RenderOptions {
                    fast: true,
                    noise_sigma: config.noise_sigma,
                    ..RenderOptions::default()
                },
                frame_rate: config.rate_hz.unwrap_or(30.0),
                ..SimConfig::default()
            },
        )?;
        Ok(Self {
            sim,
            config,
            rest: FrameSpec {
                view: View::Contact { indentation: None },
                paint: Paint::Markers,
                exposure: 1.0,
            },
        })
    }

    /// The spec of stream frame `k`.
    pub fn spec(&self, k: u64) -> &FrameSpec {
        let r = self.config.rest_frames as u64;
        if k < r {
            return &self.rest;
        }
        let n = self.sim.len().max(1) as u64;
        self.sim
            .frame_spec(((k - r) % n) as usize)
            .unwrap_or(&self.rest)
    }

    /// Renders stream frame `k` (noise seeded by the run's seed and `k`).
    pub fn render(&self, k: u64) -> crate::sim::RenderedPair {
        self.sim
            .renderer
            .render(self.spec(k), mix(self.config.seed, 5000 + k))
    }

    /// Writes the first `frames` stream frames as a recording with ground truth.
    pub fn write_recording(
        &self,
        cfg_text: String,
        dir: &Path,
        frames: usize,
    ) -> Result<PathBuf, RecordingError> {
        let mut header = self.sim.header(cfg_text, Layout::Pair);
        header.scene = Some("press".into());
        let mut w = RecordingWriter::create(dir, header, true)?;
        let fps = self.sim.config.frame_rate;
        for k in 0..frames as u64 {
            let pair = self.render(k);
            let truth = self.sim.truth(self.spec(k), k as usize);
            w.write_frame(k as f64 / fps, &pair.left, &pair.right, Some(&truth))?;
        }
        w.finish()
    }
}

/// The simulated sensor as a live source.
#[derive(Debug)]
pub struct SimSource {
    script: SimScript,
    name: String,
    next: u64,
    start: Option<Instant>,
    stop: Arc<AtomicBool>,
}

impl SimSource {
    pub fn new(
        cfg: &SensorConfig,
        config: SimSourceConfig,
        stop: Arc<AtomicBool>,
    ) -> Result<Self, SimError> {
        Ok(Self {
            name: format!("sim {}", cfg.id),
            script: SimScript::new(cfg, config)?,
            next: 0,
            start: None,
            stop,
        })
    }
}

impl Source for SimSource {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn held_back(&mut self, by: Duration) {
        if let Some(s) = self.start.as_mut() {
            *s += by;
        }
    }

    fn can_wait_at_startup(&self) -> bool {
        // A script's frames exist only when rendered: holding it back loses none of its rest.
        true
    }

    fn image_size(&self) -> (u32, u32) {
        let cam = self
            .script
            .sim
            .sensor
            .model
            .camera(crate::geometry::Side::Left);
        (cam.width, cam.height)
    }

    fn next(&mut self) -> Result<Next, SourceError> {
        let k = self.next;
        self.next += 1;
        if let Some(hz) = self.script.config.rate_hz.filter(|h| *h > 0.0) {
            let start = *self.start.get_or_insert_with(Instant::now);
            // A late frame is rendered at once; the schedule does not drift from the start.
            let due = start + Duration::from_secs_f64(k as f64 / hz);
            if !sleep_until(due, &self.stop, Duration::from_millis(50)) {
                return Ok(Next::End);
            }
        }
        let pair = self.script.render(k);
        Ok(Next::Frame(Frame {
            seq: k,
            capture: SystemTime::now(),
            stamp: None,
            left: pair.left,
            right: pair.right,
        }))
    }

    fn reopen(&mut self) -> Result<(), SourceError> {
        Ok(())
    }
}
