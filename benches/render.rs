//! Rendering speed per design: a full-quality 640x480 pair (3x3 adaptive supersampling, noise) at
//! rest and pressed, and a fast-mode pair (cached rest image, the pressed region re-rendered),
//! medians of several runs. Also the one-off cost of setting up a renderer (per-pixel ray cache).
//!
//! `cargo bench --bench render`

use gelstereo::config::SensorConfig;
use gelstereo::geometry::Vec3;
use gelstereo::sensor::PaperDesign;
use gelstereo::sim::{
    FrameSpec, Indentation, Indenter, Paint, RenderOptions, Scene, SimConfig, Simulation, View,
};
use std::hint::black_box;
use std::time::Instant;

const REPS: usize = 7;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn time(mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..REPS)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

fn simulation(cfg: &SensorConfig, fast: bool) -> Simulation {
    Simulation::new(
        cfg,
        SimConfig {
            scene: Scene::Rest,
            frames: Some(1),
            render: RenderOptions {
                fast,
                ..RenderOptions::default()
            },
            ..SimConfig::default()
        },
    )
    .expect("simulation")
}

/// A sphere pressed 80% of the design's depth near the middle of the markers.
fn pressed(s: &Simulation) -> FrameSpec {
    let m = &s.sensor.markers;
    let mean = m.iter().map(|m| m.position).sum::<Vec3>() / m.len() as f64;
    let at = m
        .iter()
        .map(|m| m.position)
        .min_by(|a, b| (a - mean).norm().total_cmp(&(b - mean).norm()))
        .expect("markers");
    let depth = 0.8 * gelstereo::sim::scene::max_depth(&s.sensor.config);
    FrameSpec {
        view: View::Contact {
            indentation: Some(
                Indentation::new(
                    &s.sensor.contact,
                    Indenter::Sphere { radius: 4.0 },
                    at,
                    depth,
                    Vec3::new(0.3, 0.0, 0.0),
                )
                .expect("indentation"),
            ),
        },
        paint: Paint::Markers,
        exposure: 1.0,
    }
}

fn main() {
    println!(
        "threads: {}; medians of {REPS} runs, milliseconds per 640x480 stereo pair",
        rayon::current_num_threads()
    );
    println!(
        "{:<8} {:>10} {:>12} {:>14} {:>12} {:>14}",
        "design", "setup", "full rest", "full pressed", "fast rest", "fast pressed"
    );
    for d in PaperDesign::ALL {
        let cfg = SensorConfig::builtin(d.name()).expect("builtin");
        let t = Instant::now();
        let full = simulation(&cfg, false);
        let setup = t.elapsed().as_secs_f64();
        let fast = simulation(&cfg, true);
        let rest = full.frame_spec(0).expect("frame").clone();
        let press = pressed(&full);
        let ms = |s: &Simulation, f: &FrameSpec| {
            1e3 * time(|| {
                black_box(s.renderer.render(black_box(f), 1));
            })
        };
        println!(
            "{:<8} {:>10.1} {:>12.1} {:>14.1} {:>12.1} {:>14.1}",
            d.name(),
            1e3 * setup,
            ms(&full, &rest),
            ms(&full, &press),
            ms(&fast, &rest),
            ms(&fast, &press)
        );
    }
}
