//! The marker detector on synthetic images with exact centres.

mod synth;

use gelstereo::detect::markers::{Blob, Detector, DetectorParams};
use synth::{marker_field, render, Light};

/// Nearest blob to each truth centre within `gate` px: (errors of matched, unmatched truths, blobs matched to nothing).
fn score(truth: &[synth::Ellipse], blobs: &[Blob], gate: f64) -> (Vec<f64>, usize, usize) {
    let mut used = vec![false; blobs.len()];
    let mut errs = Vec::new();
    let mut missed = 0;
    for t in truth {
        let best = blobs
            .iter()
            .enumerate()
            .map(|(i, b)| (i, ((b.x - t.x).powi(2) + (b.y - t.y).powi(2)).sqrt()))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        match best {
            Some((i, d)) if d < gate => {
                used[i] = true;
                errs.push(d);
            }
            _ => missed += 1,
        }
    }
    (errs, missed, used.iter().filter(|u| !**u).count())
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

#[test]
fn synthetic_field_is_found_with_subpixel_centres() {
    for (r_lo, r_hi, stretch) in [(3.0, 4.0, 1.0), (4.0, 6.0, 1.3), (5.0, 7.0, 2.0)] {
        let truth = marker_field(640, 480, 18.0, r_lo, r_hi, stretch, 1);
        let img = render(640, 480, &Light::default(), &truth, 2.0, 7);
        let mut det = Detector::new(640, 480, DetectorParams::default()).unwrap();
        let mut blobs = Vec::new();
        det.detect(&img, &mut blobs).unwrap();
        let (errs, missed, false_pos) = score(&truth, &blobs, 2.0);
        let e = rms(&errs);
        println!("r {r_lo}-{r_hi} stretch {stretch}: {} truths, missed {missed}, false {false_pos}, rms {e:.4}", truth.len());
        assert_eq!(missed, 0);
        assert_eq!(false_pos, 0);
        assert!(e < 0.05, "rms {e}");
    }
}
