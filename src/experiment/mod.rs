//! `pilcod experiment`: the PILCO learning loop on a built-in simulated
//! system, with progress lines, a JSON report and an SVG plot.
//!
//! ```text
//! pilcod experiment pendulum --method integral --iterations 10 --seed 1 \
//!     [--report out.json] [--plot out.svg]
//! ```
//!
//! This module is the edge between the numerical core and the simulators:
//! [`SimPlant`] adapts a [`crate::sim::System`] to [`Plant`],
//! [`MethodTrainer`] adapts the model methods (standard / integral /
//! derivative, `core::dynamics`) to [`ModelTrainer`], and
//! [`learning_problem`] sets up the policy and cost of each system the way
//! the PILCO scenarios do. An experiment's options are one
//! [`ExperimentSpec`] (`spec.rs`): the command line ([`ExperimentArgs`],
//! `args.rs`: the spec plus where the outputs go) and `POST
//! /v1/experiments` each convert into it once, and the job worker runs the
//! stored spec as it is ([`learning_problem`],
//! [`ExperimentSpec::loop_config`], [`ExperimentSpec::identity`] for its
//! checkpoint). [`ExperimentReport`] is the serialisable form of a
//! [`LoopReport`].

mod args;
mod plot;
mod problem;
mod report;
mod run;
mod spec;

pub use args::{EvaluationArgs, ExperimentArgs, parse_method, parse_relation};
pub use plot::{plotted_state, write_plot};
pub use problem::{
    MethodTrainer, SimPlant, controller, learning_cost, learning_problem,
    learning_problem_with_threads, model_spec, policy_class,
};
pub use report::{ExperimentReport, IterationDto, LearnedReport, OptimiserDto, RelationReport};
pub use run::{progress_line, run};
pub use spec::{DEFAULT_PARTICLES, ExperimentSpec, RunIdentity};

#[cfg(test)]
mod core_tests;
#[cfg(test)]
mod tests;
