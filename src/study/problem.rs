//! The built-in systems as learning problems for the study: exactly the
//! problems of `pilcod experiment` ([`crate::experiment::learning_problem`]:
//! simulated plant, dynamics-model training, sine-saturated policy, the
//! system's learning cost), with the run's method, Σ_κ option, budgets,
//! sparse settings and seed.

use super::RunSpec;
use crate::core::CoreError;
use crate::core::pilco::LearningProblem;
use crate::experiment::{ExperimentSpec, learning_problem};

/// Builds the runs' learning problems (plant, trainer, policy, cost).
pub trait ProblemFactory: Sync {
    fn build(&self, spec: &RunSpec) -> Result<crate::core::pilco::LearningProblem, CoreError>;
}

/// Builds every run from `crate::sim::by_name` (the paper's parameters).
pub struct BuiltinFactory;

/// One study run as an experiment (the system's own policy size).
pub fn experiment_spec(spec: &RunSpec) -> ExperimentSpec {
    ExperimentSpec {
        system: spec.settings.system.clone(),
        method: spec.method,
        iterations: spec.settings.iterations,
        seed: spec.seed,
        horizon: spec.settings.horizon,
        initial_rollouts: spec.settings.initial_rollouts,
        centres: None,
        policy_budget: spec.settings.policy_budget.budget(),
        train_budget: spec
            .settings
            .train_budget
            .budget_over(crate::core::dynamics::TrainOptions::default().budget),
        sigma_kappa: spec.sigma_kappa,
        relation: spec.relation.clone(),
        sparse: spec.settings.sparse,
        fresh_starts: spec.settings.fresh_starts,
        evaluation: spec.evaluation(),
    }
}

impl ProblemFactory for BuiltinFactory {
    fn build(&self, spec: &RunSpec) -> Result<LearningProblem, CoreError> {
        learning_problem(&experiment_spec(spec))
    }
}
