//! The report of an experiment ([`ExperimentReport`], `--report` and
//! the API's `report`): the serialisable form of the core's
//! [`LoopReport`], one [`IterationDto`] per iteration.

use nalgebra::DMatrix;
use serde::Serialize;

use super::ExperimentSpec;
use crate::core::pilco::LoopReport;
use crate::core::relations::{LearnedFit, RelationDiagnostics};
use crate::sim::System;

// The report's types repeat the fields of the core's report types
// (`core::pilco::IterationReport`, `RelationDiagnostics`) on purpose: they
// are the stored and documented JSON (experiments' `report`, the API's
// `RelationReport` schema), whose field names and order must not follow
// a change of the core's types; `study::run::IterationRecord` is the
// study's run-file form of the same iteration, versioned by
// `study::FORMAT`.

/// One iteration of [`ExperimentReport`].
#[derive(Debug, Clone, Serialize)]
pub struct IterationDto {
    pub iteration: usize,
    pub training_set_size: usize,
    pub actual_cost_to_go: f64,
    pub predicted_cost_to_go: f64,
    /// Σ_t std[c(x_t)], an upper bound on the predicted spread.
    pub predicted_cost_to_go_std: f64,
    pub solved: bool,
    pub train_seconds: f64,
    pub optimise_seconds: f64,
    pub rollout_seconds: f64,
    /// Per GP output: [log ℓ (A); log α; log σ_ε].
    pub hyperparameters: Vec<Vec<f64>>,
    /// Σ_κ diagonal of the reconstructed states (empty for standard).
    pub sigma_kappa: Vec<f64>,
    pub nlml: Vec<f64>,
    /// Per reconstructed state: how its relation fits the training data.
    pub relations: Vec<RelationReport>,
    /// The relations' warnings (empty when every relation fits).
    pub warnings: Vec<String>,
    pub optimiser: OptimiserDto,
    pub policy_params: Vec<f64>,
    /// E[c(x_t)], t = 0 … H.
    pub predicted_cost_mean: Vec<f64>,
    /// std[c(x_t)], t = 0 … H.
    pub predicted_cost_std: Vec<f64>,
    /// E[x_t] (H + 1 rows of D).
    pub predicted_state_mean: Vec<Vec<f64>>,
    /// sqrt(diag Σ_t) (H + 1 rows of D).
    pub predicted_state_std: Vec<Vec<f64>>,
    /// True states of the rollout (T + 1 rows of D).
    pub actual_states: Vec<Vec<f64>>,
    /// Applied actions (T rows of U).
    pub actual_actions: Vec<Vec<f64>>,
    /// True costs c(x_t), t = 0 … T.
    pub actual_costs: Vec<f64>,
}

/// The optimiser's account of one policy optimisation.
#[derive(Debug, Clone, Serialize)]
pub struct OptimiserDto {
    /// Of the kept start.
    pub initial_value: f64,
    pub value: f64,
    pub evaluations: u64,
    pub line_searches: u64,
    pub restarts: usize,
    pub stop: &'static str,
    /// 0: the warm start was kept; k: the k-th fresh start.
    pub chosen_start: usize,
    /// The J every start reached, warm start first.
    pub start_values: Vec<f64>,
    /// Evaluations over all starts.
    pub total_evaluations: u64,
}

/// A whole experiment, as written to `--report`.
#[derive(Debug, Clone, Serialize)]
pub struct ExperimentReport {
    pub system: String,
    pub method: String,
    /// The pairs' relation (unused by the standard method).
    pub relation: String,
    pub seed: u64,
    pub horizon: usize,
    pub dt: f64,
    pub state_names: Vec<String>,
    /// Mean actual cost-to-go of the random rollouts.
    pub random_cost_to_go: f64,
    pub iterations: Vec<IterationDto>,
}

/// How one reconstructed state's relation fits the training data
/// ([`crate::core::relations::diagnostics`]), as reports and the API show it.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct RelationReport {
    /// The reconstructed state.
    pub state: usize,
    pub state_name: String,
    /// Its position–velocity pair (index into the pairs), if any.
    pub pair: Option<usize>,
    /// trapezoid | semi_implicit_euler | euler | linear | learned.
    pub relation: String,
    /// Transitions judged (all the model's training data).
    pub n: usize,
    /// Mean and standard deviation of the relation's residual
    /// Δr − M_r ξ at the observed ξ = [x_t; u_t; Δs].
    pub residual_mean: f64,
    pub residual_std: f64,
    /// Standard deviation of the state's change Δr itself.
    pub change_std: f64,
    /// Share of the residual's mean square that a least-squares regression
    /// on [1, GP inputs] explains (0: none, 1: all), and the same
    /// adjusted for the regressors' number (≈ 0 for an exact relation).
    pub explained: f64,
    pub explained_adjusted: f64,
    /// σ_κ the model uses, and σ_κ / std(Δr).
    pub sigma_kappa: f64,
    pub sigma_kappa_relative: f64,
    /// For a pair's law Δp = a Δt v_t + b Δt Δv + …: the RMS of its
    /// residual in position units, the RMS a least-squares refit of the
    /// same terms leaves, and the share of the residual's mean square the
    /// refit removes (the warning's test).
    pub law_residual_rms: Option<f64>,
    pub learned_residual_rms: Option<f64>,
    pub learned_improvement: Option<f64>,
    /// A learned relation's law: term names (`a` on Δt v_t, `b` on Δt Δv,
    /// then `x<i>`, `u<j>`), coefficients and standard errors.
    pub learned: Option<LearnedReport>,
    /// When the relation is systematically violated, why.
    pub warnings: Vec<String>,
}

/// A learned relation Δp = a Δt v_t + b Δt Δv (+ extra terms), fitted by
/// least squares.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct LearnedReport {
    pub terms: Vec<String>,
    pub coefficients: Vec<f64>,
    pub std_errors: Vec<f64>,
    /// RMS residual of Δp under the fitted law.
    pub residual_std: f64,
    pub n: usize,
}

impl RelationReport {
    /// One report per diagnosed relation, naming states by `names`.
    pub fn all(
        diags: &[RelationDiagnostics],
        learned: &[(usize, LearnedFit)],
        names: &[String],
    ) -> Vec<Self> {
        let name = |i: usize| names.get(i).cloned().unwrap_or_else(|| format!("x{i}"));
        diags
            .iter()
            .map(|d| Self {
                state: d.state,
                state_name: name(d.state),
                pair: d.pair,
                relation: d.relation.clone(),
                n: d.n,
                residual_mean: d.residual_mean,
                residual_std: d.residual_std,
                change_std: d.change_std,
                explained: d.explained,
                explained_adjusted: d.explained_adjusted,
                sigma_kappa: d.sigma_kappa,
                sigma_kappa_relative: d.sigma_kappa_relative,
                law_residual_rms: d.law_residual_rms,
                learned_residual_rms: d.learned_residual_rms,
                learned_improvement: d.learned_improvement,
                learned: learned
                    .iter()
                    .find(|(k, _)| Some(*k) == d.pair)
                    .map(|(_, f)| LearnedReport {
                        terms: f.terms.clone(),
                        coefficients: f.coefficients.clone(),
                        std_errors: f.std_errors.clone(),
                        residual_std: f.residual_std,
                        n: f.n,
                    }),
                warnings: d.warnings.iter().map(|w| w.message(&name)).collect(),
            })
            .collect()
    }

    /// Every warning of `diags`, naming states by `names`.
    pub fn warnings(diags: &[RelationDiagnostics], names: &[String]) -> Vec<String> {
        Self::all(diags, &[], names)
            .into_iter()
            .flat_map(|r| r.warnings)
            .collect()
    }
}

fn rows(m: &DMatrix<f64>) -> Vec<Vec<f64>> {
    m.row_iter().map(|r| r.iter().copied().collect()).collect()
}

impl ExperimentReport {
    /// The serialisable form of a loop's report.
    pub fn new(spec: &ExperimentSpec, system: &dyn System, report: &LoopReport) -> Self {
        let names: Vec<String> = system.state_names().iter().map(|s| s.to_string()).collect();
        let iterations = report
            .iterations
            .iter()
            .map(|it| IterationDto {
                iteration: it.iteration,
                training_set_size: it.training_set_size,
                actual_cost_to_go: it.actual_cost_to_go,
                predicted_cost_to_go: it.predicted_cost_to_go,
                predicted_cost_to_go_std: it.predicted_cost_to_go_std,
                solved: it.solved,
                train_seconds: it.timings.train_s,
                optimise_seconds: it.timings.optimise_s,
                rollout_seconds: it.timings.rollout_s,
                hyperparameters: it.hyperparameters.clone(),
                sigma_kappa: it.sigma_kappa.clone(),
                nlml: it.nlml.clone(),
                relations: RelationReport::all(&it.relations, &it.learned, &names),
                warnings: RelationReport::warnings(&it.relations, &names),
                optimiser: OptimiserDto {
                    initial_value: it.optimisation.initial_value,
                    value: it.optimisation.value,
                    evaluations: it.optimisation.evaluations,
                    line_searches: it.optimisation.line_searches,
                    restarts: it.optimisation.restarts,
                    stop: it.optimisation.stop.as_str(),
                    chosen_start: it.chosen_start,
                    start_values: it.start_values.clone(),
                    total_evaluations: it.total_evaluations,
                },
                policy_params: it.policy_params.iter().copied().collect(),
                predicted_cost_mean: it.predicted.cost_mean.clone(),
                predicted_cost_std: it
                    .predicted
                    .cost_var
                    .iter()
                    .map(|v| v.max(0.0).sqrt())
                    .collect(),
                predicted_state_mean: it
                    .predicted
                    .states
                    .iter()
                    .map(|g| g.mean.iter().copied().collect())
                    .collect(),
                predicted_state_std: it
                    .predicted
                    .states
                    .iter()
                    .map(|g| g.cov.diagonal().iter().map(|v| v.max(0.0).sqrt()).collect())
                    .collect(),
                actual_states: rows(&it.actual.true_states),
                actual_actions: rows(&it.actual.actions),
                actual_costs: it.actual.costs.clone(),
            })
            .collect();
        Self {
            system: spec.system.clone(),
            method: spec.method.name().to_string(),
            relation: spec.relation.name().to_string(),
            seed: spec.seed,
            horizon: report.horizon,
            dt: system.dt(),
            state_names: system.state_names().iter().map(|s| s.to_string()).collect(),
            random_cost_to_go: report.random_cost_to_go(),
            iterations,
        }
    }
}
