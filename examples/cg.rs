//! Instruction-count harness for one Tip reconstruction loop: `valgrind --tool=callgrind target/release/examples/cg` (load-independent, see BENCHMARKS.md).
use gelstereo::config::SensorConfig;
use gelstereo::geometry::*;
use std::hint::black_box;
fn main() {
    let cfg = SensorConfig::builtin("tip").unwrap();
    let model = cfg.model();
    let mut rng = Rng::new(1);
    let px: Vec<[f64; 4]> = (0..4096)
        .map(|_| {
            let u = rng.range(200.0, 400.0);
            let v = rng.range(150.0, 330.0);
            [u, v, u - 60.0, v]
        })
        .collect();
    let mut acc = 0.0;
    for i in 0..200_000 {
        if let Some(p) = model.reconstruct(black_box(&px[i % 4096])) {
            acc += p.point.x;
        }
    }
    println!("{acc}");
}
