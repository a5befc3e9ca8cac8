//! Helpers the integration tests share, one module each. A test binary declares `mod common;`
//! and uses the modules it needs; the rest are compiled and unused, hence `dead_code` allowed.
//!
//! - `calibration`: ground-truth fixtures for the calibration tests (true sensors inside the
//!   bounds, noisy observations from the true model, board views, probe points, MEDE);
//! - `render`: a small checkerboard renderer independent of the simulator, with exact corners;
//! - `simulated`: recordings of the simulator (`gelstereo::sim`) with their exact corners;
//! - `synth`: synthetic marker images drawn in pixel space with exact centres, and simulated
//!   rest frames for the marker detector and tracker;
//! - `alloc`: a per-thread counting allocator, installed by the binaries that count;
//! - `configs`: sensor configurations the tests change;
//! - `exec`: runs the `gelstereo` binary as a user or systemd would, and measures it;
//! - `mutate`: the mutation fuzzer's operators over the readers' text and bytes.
#![allow(dead_code)]

pub mod alloc;
pub mod calibration;
pub mod configs;
pub mod exec;
pub mod mutate;
pub mod render;
pub mod simulated;
pub mod synth;
