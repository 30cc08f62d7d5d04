//! pilcod: Gaussian-process dynamics models with known position–velocity
//! relationships (Hall, Rasmussen & Maciejowski, CDC 2012) and PILCO policy
//! search, as a service.
//!
//! A tour of the layers, from the inside out (dependencies point inwards):
//!
//! - [`core`]: pure numerics. GP regression and training, exact moment
//!   matching at Gaussian inputs with Jacobians, known state relations
//!   (reconstruction with Σ_κ), policies, costs, multi-step propagation
//!   (optionally with the policy seeing the learned measurement noise), the
//!   value J(ψ) with its gradient, the policy evaluation by particles
//!   through the model (`core::particles`: J_P with its exact gradient),
//!   the optimiser and the PILCO learning loop.
//!   It knows nothing of HTTP, SQL or JSON, and imports nothing of the
//!   crate outside itself, its tests included. Its option types (method,
//!   Σ_κ, sparse settings, budgets, a policy's kind) are the one form of
//!   those options from a request to the core.
//! - [`sim`]: built-in simulated systems (pendulum, its semi-implicit
//!   Euler twin, cart-pole, unicycle) behind one `System` trait,
//!   integrated with Dormand–Prince (or stepped by their own map); each
//!   system names its scenario, learning cost and policy class.
//! - [`experiment`], [`study`], [`checkpoint`]: the learning loop on the
//!   built-in systems from the command line; a run checkpoints after every
//!   iteration and a killed run resumes from its last finished one. A
//!   study's options are one [`study::StudySpec`], an experiment's one
//!   [`experiment::ExperimentSpec`], from the command line or a request
//!   alike; the experiment job runs the stored spec as it is. Each is split
//!   by job: `experiment::{spec, args, problem, report, plot, run}` and
//!   `study::{spec, args, plan, problem, run, report, plot, stats}`; the
//!   core's tests on the built-in systems (training on simulated data, the
//!   propagation through trained models) are `experiment`'s `core_tests`.
//! - [`store`], [`jobs`], [`http`]: the service edge (repositories on
//!   SQLite or PostgreSQL, one set of statements through sqlx's `Any`
//!   driver, the durable job queue and worker pool, the axum API with its
//!   job event stream and the HTML dashboard, `http::dashboard`, that
//!   renders what the API answers).
//! - [`config`], [`startup`]: the command line and settings; `pilcod
//!   serve` (API and workers) and `pilcod worker` put together.
//! - [`stored`]: decoding the Σ_κ options of rows written by earlier
//!   versions.
//! - `golden` (tests only): the byte-for-byte check of a small study's and
//!   three experiments' outputs against `tests/golden`.
//!
//! `docs/ARCHITECTURE.md` names every folder and file group.

pub mod checkpoint;
pub mod config;
pub mod core;
pub mod experiment;
pub mod http;
pub mod jobs;
pub mod sim;
pub mod startup;
pub mod store;
pub mod stored;
pub mod study;

#[cfg(test)]
mod golden;
