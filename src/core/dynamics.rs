//! Dynamics models as the propagation sees them.
//!
//! A dynamics model is a Gaussian-input block (see [`super::moments`]) whose
//! input is the joint Gaussian over [x_t; u_t] (A = D + U) and whose output is
//! x_{t+1} (E = D): mean, covariance, and
//! C = cov([x; u])⁻¹ cov([x; u], x_{t+1}) ((D + U) × D), with all Jacobians.
//! Standard, integral and derivative models (MATH.md §1–3, §7) implement it.

use super::moments::GaussianBlock;

pub mod model;
mod tangent;
pub mod training;

pub use model::{DynamicsModel, PairFit, TrainingMetrics};
pub use training::TrainOptions;

/// One-step dynamics over a Gaussian (state, action).
pub trait Dynamics: GaussianBlock + Send + Sync {
    /// D.
    fn state_dim(&self) -> usize;
    /// U.
    fn action_dim(&self) -> usize;
}
