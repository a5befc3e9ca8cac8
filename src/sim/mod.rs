//! The sensor simulator: renders what a GelStereo-type sensor's two cameras see, with exact ground
//! truth, for tests, benchmarks, accuracy studies and users without hardware.
//!
//! - [`SimSensor`]: the "true" sensor (the configuration at true geometry values, optionally with
//!   low-order shell deviations the model cannot represent), with exact tracing and projection.
//! - [`deform`]: indenters and the gel's displacement field, rays against the deformed surface.
//! - [`Renderer`]: per-pixel refractive ray tracing, shading, anti-aliasing, noise; a fast mode for
//!   live simulation.
//! - [`Simulation`]: scripted scenes (`rest`, `press`, `checkerboard`, `air`, `probe`) and their
//!   per-frame ground truth ([`crate::recording::FrameTruth`]).
//!
//! Physics errors would cancel between renderer and reconstruction since both share the tracer;
//! the tracer is tested on its own in `tests/model.rs`.

pub mod deform;
pub mod measure;
pub mod render;
pub mod scene;
pub mod sensor;

pub use deform::{Indentation, Indenter};
pub use render::{Board, FrameSpec, Lighting, Paint, RenderOptions, RenderedPair, Renderer, View};
pub use scene::{Scene, SimConfig, SimFrame, Simulation};
pub use sensor::{Deviation, RestShape, SimSensor};

use crate::sensor::design::DesignError;
use crate::sensor::values::ValuesError;

/// Why a simulation cannot be set up.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("the true sensor is invalid: {0}")]
    Design(#[from] DesignError),
    #[error(transparent)]
    Value(#[from] ValuesError),
    #[error("{0}")]
    Unsupported(String),
}
