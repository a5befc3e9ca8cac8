//! Sensor designs: the named geometry values, surface shapes in the refracting-surface frame {S},
//! how {S} is posed, the marker layout, and the calibration parameterisations (MODEL.md Tables 2-3).

pub mod design;
pub mod markers;
pub mod params;
pub mod shape;
pub mod values;

pub use design::{Design, FrameKind};
pub use markers::{Marker, MarkerSpec};
pub use params::{PaperDesign, Parameterisation};
pub use values::Values;
