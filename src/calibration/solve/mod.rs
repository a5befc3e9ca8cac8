//! The least-squares machinery every calibration shares: the one bounded Levenberg-Marquardt
//! ([`minimise`], behind the [`Problem`] trait, in the shape of OpenCV calib3d's `LMSolver`),
//! the one finite-difference Jacobian ([`forward_differences`], column-sparse where the problem
//! says which residual rows a parameter moves; [`central_differences`] for a plain function,
//! which the predicted error differentiates), and the parameters' covariance from the
//! information matrix ([`covariance`]), with the directions the data leaves open flagged rather
//! than reported as a silently small number, and its widening by other floors of the cost.
//!
//! Zhang's stereo calibration, the refractive polishes (MBSC, UMMR and the ambiguity scan of
//! [`super::polish`]), the joint bundle adjustment ([`super::bundle`], its board poses on their
//! manifold) and the Cramer-Rao bound ([`super::crb`]) all go through here.

mod covariance;
mod differences;
mod minimise;

pub use covariance::{covariance, intersect_shared, weaken_data, widened, Covariance};
pub use differences::{central_differences, forward_differences};
pub use minimise::{minimise, Block, Bounded, Damping, LmOptions, LmResult, Problem};
