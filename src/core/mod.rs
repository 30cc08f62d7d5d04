//! Pure numerics: no tokio, sqlx, axum or serde_json in here.
//!
//! Every Gaussian-input block (GP moment matching, angle features, policies,
//! sine saturation, reconstruction) shares the interface of [`moments`]:
//! an input Gaussian N(m, s) in; output mean, covariance,
//! C = s⁻¹ cov(in, out) and all Jacobians out.

pub mod augmented;
pub mod cost;
pub mod data;
pub mod dynamics;
pub mod error;
pub mod gp;
pub mod linalg;
pub mod moments;
pub mod optimize;
pub mod particles;
pub mod pilco;
pub mod policy;
pub mod propagate;
pub mod relations;

pub use error::CoreError;
