//! Known state relationships (Hall, Rasmussen & Maciejowski, CDC 2012;
//! MATH.md §7): GPs model only the D − F changes Δs; the F remaining changes
//! follow from Δŝ = M ξ + κ, ξ = [x_t; u_t; Δs], κ ~ N(0, Σ_κ).
//!
//! - [`spec`]: the user's model description ([`ModelSpec`]) and its
//!   validation into a [`Structure`] (modelled/reconstructed states, M, the
//!   GP input layout).
//! - [`relation`]: the relation of one position–velocity pair — eq. 8's
//!   trapezoid, semi-implicit or explicit Euler, any linear row, or a law
//!   learned from the data by least squares.
//! - [`likelihood`]: the joint marginal likelihood of a position–velocity
//!   pair (paper eq. 9, generalised to any pair relation) with its analytic
//!   gradient, which learns σ_κ.
//! - [`diagnostics`]: whether a relation fits the training data, and a
//!   warning when it is systematically violated.
//! - [`reconstruct`]: the reconstruction as a linear map of Gaussians
//!   (paper eq. 7) and the resulting x_{t+1} = x_t + Δ map.

pub mod diagnostics;
pub mod likelihood;
pub mod reconstruct;
pub mod relation;
pub mod spec;

pub use diagnostics::{RelationDiagnostics, RelationWarning};
pub use likelihood::{JointHyper, JointNlml, JointObjective, PairData};
pub use reconstruct::Reconstruction;
pub use relation::{LearnedFit, LearnedTerms, LinearRow, PairLaw, Relation};
pub use spec::{Kappa, LinearRelation, Method, ModelSpec, PositionVelocityPair, Structure};
