//! The geometry and refraction model: cameras, refracting surfaces, Snell's law, tracing through a
//! layer stack, and the refractive stereo model (back- and forward projection). Pure math: no I/O.

pub mod camera;
pub mod deviation;
pub mod guide;
pub mod lanes;
pub mod math;
pub mod stereo;
pub mod surface;
pub mod trace;

pub use camera::{Camera, Distortion, StereoRig, Undistorter};
pub use guide::ProjectionGuide;
pub use math::{Iso3, Mat3, Ray, Real, Rng, Vec2, Vec3};
pub use stereo::{PixelPair, Side, StereoModel, StereoPoint};
pub use surface::{Clip, Patch, Primitive, Quadric, Surface};
pub use trace::{refract, Interface, LayerStack};
