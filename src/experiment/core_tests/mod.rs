//! Tests of the core on the built-in systems: model training on simulated
//! pendulum data, and the propagation through trained models under the
//! experiment's controllers and costs. They need `crate::sim` and this
//! module's [`super::controller`] and [`super::learning_cost`], so they live
//! here rather than in `src/core`, whose code, tests included, imports
//! nothing outside the core. Each file keeps the references and tolerances
//! it had there:
//!
//! - `training.rs`: `core::dynamics::training` ([`DynamicsModel::train`]) on
//!   the paper's pendulum and its semi-implicit Euler variant;
//! - `propagate_model.rs`: the propagation through trained pendulum models
//!   (finite-difference gradients, Monte Carlo moments);
//! - `propagate_unicycle.rs`: the same for the unicycle (10 states, the
//!   linear policy);
//! - `propagate_reference.rs`: the propagation against the direct
//!   re-derivation of PILCO's equations (`core::propagate`'s test-only
//!   `reference`) on trained models of the pendulum, cart-pole and unicycle;
//! - `propagate_adjoint.rs`: the adjoint dJ/dψ against the forward
//!   accumulation through the trained pendulum and unicycle models;
//! - `particles_unicycle.rs`: the sampled evaluation's gradient
//!   (`core::particles`) through the unicycle's policy and cost, against
//!   central differences.
//!
//! [`DynamicsModel::train`]: crate::core::dynamics::DynamicsModel::train

mod particles_unicycle;
mod propagate_adjoint;
mod propagate_model;
mod propagate_reference;
mod propagate_unicycle;
pub(crate) mod training;
