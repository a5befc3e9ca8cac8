//! The evaluation probe's dot: one dark dot on the probe tip, pressed into the gel (MODEL.md,
//! evaluation protocol), found in each image.
//!
//! It is the marker detector with stricter darkness settings: the probe presses the gel, and the
//! relief it raises shades the gel around it, from a bright halo (often clipped at white) to a dark
//! crescent. The crescent is darker than the threshold markers use but far lighter than the painted
//! dot, so the probe's threshold and contrast floor sit between the two. Of what remains, the dot
//! is the darkest blob; near the rim it is stretched into an ellipse, which the elongation limit
//! allows.
//!
//! On simulated probe frames the dot is found in every image; its centre is within 0.04 px of the
//! exact projection of the dot's centre when the probe only touches the gel, and 0.11-0.17 px RMS
//! when it presses (the dimple's shading leaks into the centroid, and the dot wraps round the
//! probe's 2 mm sphere, so the centroid of its image is not the image of its centre). A narrower
//! refinement window trades the first against the second (0.5 px: 0.14 and 0.09-0.13).

use super::markers::{Blob, DetectError, Detector, DetectorParams};
use image::GrayImage;

/// Defaults for the probe dot: darker than the shading of a press, up to strongly elongated.
pub fn probe_params() -> DetectorParams {
    DetectorParams {
        threshold: 0.7,
        min_contrast: 0.8,
        min_area: 4,
        max_area: 6000,
        max_elongation: 5.0,
        // A pressed dot is stretched, and its centroid is off its centre's projection by up to
        // 0.2 px anyway: a second pass, which the small round markers need, follows the stretch
        // (Palm1.0's probe frames: RMS 0.20 to 0.21 px).
        refine_passes: 1,
        ..DetectorParams::default()
    }
}

/// The probe dot in both images.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProbePair {
    pub left: Blob,
    pub right: Blob,
}

impl ProbePair {
    /// `[ul, vl, ur, vr]`.
    pub fn pixel_pair(&self) -> [f64; 4] {
        [self.left.x, self.left.y, self.right.x, self.right.y]
    }
}

/// Finds the probe dot; built once for an image size, like [`Detector`].
#[derive(Clone, Debug)]
pub struct ProbeDetector {
    detector: Detector,
    blobs: Vec<Blob>,
}

impl ProbeDetector {
    pub fn new(width: u32, height: u32, params: DetectorParams) -> Result<Self, DetectError> {
        Ok(Self {
            detector: Detector::new(width, height, params)?,
            blobs: Vec::with_capacity(64),
        })
    }

    /// With [`probe_params`].
    pub fn with_defaults(width: u32, height: u32) -> Result<Self, DetectError> {
        Self::new(width, height, probe_params())
    }

    /// The dot in one image: the darkest blob (then the largest), `None` if there is none.
    pub fn find(&mut self, image: &GrayImage) -> Result<Option<Blob>, DetectError> {
        self.detector.detect(image, &mut self.blobs)?;
        Ok(self
            .blobs
            .iter()
            .copied()
            .max_by(|a, b| a.contrast.total_cmp(&b.contrast).then(a.area.cmp(&b.area))))
    }

    /// The dot in both images, `None` unless found in each.
    pub fn find_pair(
        &mut self,
        left: &GrayImage,
        right: &GrayImage,
    ) -> Result<Option<ProbePair>, DetectError> {
        let l = self.find(left)?;
        let r = self.find(right)?;
        Ok(l.zip(r).map(|(left, right)| ProbePair { left, right }))
    }

    /// Every blob the last [`find`](Self::find) considered.
    pub fn candidates(&self) -> &[Blob] {
        &self.blobs
    }
}
