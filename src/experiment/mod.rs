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

use std::path::Path;
use std::time::Instant;

use anyhow::Context;
use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::core::CoreError;
use crate::core::augmented::{selection_moments, trig_inputs};
use crate::core::dynamics::{DynamicsModel, TrainOptions};
use crate::core::moments::saturate::SineSaturation;
use crate::core::moments::{Gaussian, ParametricBlock};
use crate::core::pilco::{
    Episode, LearningProblem, LoopReport, ModelTrainer, Plant, PlantState, PolicyFn, PolicySampler,
    Progress, RngState, Stage, TrainedModel, resume_learning_loop,
};
use crate::core::policy::linear::LinearPolicy;
use crate::core::policy::rbf::RbfPolicy;
use crate::core::propagate::{BoxedPolicy, Controller};
use crate::core::relations::{
    Kappa, LearnedFit, Method, ModelSpec, PositionVelocityPair, Relation, RelationDiagnostics,
};
use crate::sim::{self, PolicyClass, System, Variant};

mod args;
mod spec;

pub use args::{ExperimentArgs, parse_method, parse_relation};
pub use spec::{ExperimentSpec, RunIdentity};

// ---------------------------------------------------------------------------
// Adapters.

/// A built-in system as a [`Plant`]: rollouts with measurement noise from one
/// seeded generator (`crate::sim::rollout`).
pub struct SimPlant {
    system: Box<dyn System>,
    rng: ChaCha8Rng,
}

impl SimPlant {
    pub fn new(system: Box<dyn System>, seed: u64) -> Self {
        Self {
            system,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    pub fn system(&self) -> &dyn System {
        self.system.as_ref()
    }

    fn episode(&self, r: sim::Rollout) -> Result<Episode, CoreError> {
        Ok(Episode {
            transitions: r.transitions()?,
            solved: self.system.solved(&r),
            true_states: r.states,
            actions: r.actions,
            costs: r.costs,
        })
    }
}

impl Plant for SimPlant {
    fn state_dim(&self) -> usize {
        self.system.state_dim()
    }
    fn action_dim(&self) -> usize {
        self.system.action_dim()
    }
    fn horizon(&self) -> usize {
        self.system.default_horizon()
    }
    fn initial_state(&self) -> Gaussian {
        sim::initial_gaussian(self.system.as_ref())
    }
    fn rollout(&mut self, policy: &mut PolicyFn<'_>, horizon: usize) -> Result<Episode, CoreError> {
        // The simulator's policy is infallible: keep the first error and act
        // with zeros until the rollout ends, then report it.
        let mut failure: Option<CoreError> = None;
        let u_dim = self.system.action_dim();
        let mut act = |y: &DVector<f64>| match policy(y) {
            Ok(u) => u,
            Err(e) => {
                failure.get_or_insert(e);
                DVector::zeros(u_dim)
            }
        };
        let r = sim::rollout(self.system.as_ref(), &mut act, horizon, &mut self.rng)?;
        if let Some(e) = failure {
            return Err(e);
        }
        self.episode(r)
    }
    fn random_rollout(&mut self, horizon: usize) -> Result<Episode, CoreError> {
        let r = sim::random_rollout(self.system.as_ref(), horizon, &mut self.rng)?;
        self.episode(r)
    }
    fn state(&self) -> PlantState {
        PlantState {
            rng: Some(RngState::of(&self.rng)),
        }
    }
    fn restore(&mut self, state: &PlantState) -> Result<(), CoreError> {
        let rng = state.rng.as_ref().ok_or_else(|| {
            CoreError::InvalidSpec("checkpoint: a simulator's random state is missing".into())
        })?;
        self.rng = rng.rng();
        Ok(())
    }
}

/// Trains a [`DynamicsModel`] of one method on all data (MATH.md §1, §7).
pub struct MethodTrainer {
    pub spec: ModelSpec,
    pub options: TrainOptions,
}

impl ModelTrainer for MethodTrainer {
    fn train(
        &mut self,
        data: &crate::core::data::Transitions,
        cancel: &dyn Fn() -> bool,
    ) -> Result<TrainedModel, CoreError> {
        let model =
            DynamicsModel::train_with_cancel(self.spec.clone(), data, &self.options, cancel)?;
        Ok(TrainedModel {
            method: self.spec.method.name().to_string(),
            hyperparameters: model
                .gp()
                .outputs
                .iter()
                .map(|o| o.hyper.to_vec().iter().copied().collect())
                .collect(),
            sigma_kappa: model.kappa_var().iter().copied().collect(),
            nlml: model.metrics().output_nlml.clone(),
            relations: model.metrics().relations.clone(),
            learned: model.metrics().learned.clone(),
            dynamics: Box::new(model),
        })
    }
}

/// The model specification of `method` for a system (its angles, known
/// position–velocity pairs and the states it leaves out of the GP input),
/// with Σ_κ chosen by `sigma_kappa` and the relation `relation` for every
/// reconstructed state.
pub fn model_spec(
    system: &dyn System,
    method: Method,
    sigma_kappa: Kappa,
    relation: &Relation,
) -> Result<ModelSpec, CoreError> {
    let (d, u, dt, angles) = (
        system.state_dim(),
        system.action_dim(),
        system.dt(),
        system.angle_states(),
    );
    let pairs = || {
        system
            .position_velocity_pairs()
            .into_iter()
            .map(|(position, velocity)| PositionVelocityPair { position, velocity })
            .collect()
    };
    let mut spec = if method == Method::Standard {
        ModelSpec::standard(d, u, dt, angles)
    } else {
        let mut spec = ModelSpec::with_pairs(method, d, u, dt, angles, pairs());
        spec.kappa = vec![sigma_kappa];
        spec.relations = vec![relation.clone()];
        spec
    };
    spec.excluded_inputs = system.gp_input_exclusions();
    Ok(spec)
}

/// The learning cost of a system as a block: the system's own
/// ([`System::learning_cost`]; e.g. the pendulum's (1 + cos θ)/2, paper
/// VI-A, MATH.md §5; the cart-pole's pole-tip cost; the unicycle's PILCO
/// loss).
pub fn learning_cost(system: &dyn System) -> Result<crate::core::cost::Cost, CoreError> {
    system.learning_cost()?.build(system.state_dim())
}

/// The controller of a system, PILCO-style: the policy sees the non-angle
/// states and sin/cos of the angles; an RBF network (centres drawn from the
/// initial state's feature distribution, pseudo-targets N(0, 0.1²),
/// length-scales 1 for non-angle inputs and 0.7 for sin/cos, as in the
/// scenarios' settings files) for the pendulum and cart-pole, a linear
/// policy u = W x + b on the raw state (W ~ N(0, 0.01²), b = 0; paper VI-B)
/// for the unicycle; sine-saturated to the bounds.
pub fn controller(
    system: &dyn System,
    centres: Option<usize>,
    seed: u64,
) -> Result<Controller, CoreError> {
    let d = system.state_dim();
    let angles = system.angle_states();
    let keep: Vec<usize> = (0..d).filter(|i| !angles.contains(i)).collect();
    let inputs = trig_inputs(d, &angles);
    let u = system.action_dim();
    let bounds: Vec<f64> = system.action_bounds().iter().copied().collect();
    let policy: BoxedPolicy = match policy_class(system, centres) {
        PolicyClass::Linear => Box::new(LinearPolicy::random(d, u, 0.01, seed)?),
        PolicyClass::Rbf { centres: n } => {
            let x0m = system.initial_mean();
            let x0s = system.initial_covariance();
            let Gaussian { mean: fm, cov: fs } = selection_moments(&inputs, &x0m, &x0s)?;
            // Feature covariances of sin/cos can be near-singular: a floor keeps
            // the centre distribution proper.
            let fs = fs + DMatrix::identity(fm.len(), fm.len()) * 1e-6;
            let ell = DVector::from_fn(
                fm.len(),
                |i, _| {
                    if i < keep.len() { 0.0 } else { 0.7f64.ln() }
                },
            );
            Box::new(RbfPolicy::random(n, u, &fm, &fs, &ell, 0.1, seed)?)
        }
    };
    Controller::new(
        d,
        inputs,
        policy,
        Some(Box::new(SineSaturation::new(&bounds)?)),
    )
}

/// The policy class [`controller`] builds for `system`: the system's own
/// ([`System::policy_class`]), an RBF network's centre count replaced by
/// `centres` when given.
pub fn policy_class(system: &dyn System, centres: Option<usize>) -> PolicyClass {
    match (system.policy_class(), centres) {
        (PolicyClass::Rbf { .. }, Some(n)) => PolicyClass::Rbf { centres: n },
        (class, _) => class,
    }
}

/// The learning problem of an experiment: plant, trainer, policy, cost
/// (training on all cores, [`TrainOptions::default`]).
pub fn learning_problem(spec: &ExperimentSpec) -> Result<LearningProblem, CoreError> {
    learning_problem_with_threads(spec, TrainOptions::default().threads)
}

/// As [`learning_problem`], the model trained on up to `threads` threads.
pub fn learning_problem_with_threads(
    spec: &ExperimentSpec,
    threads: usize,
) -> Result<LearningProblem, CoreError> {
    let system = sim::by_name(&spec.system, Variant::Paper)?;
    let model = model_spec(
        system.as_ref(),
        spec.method,
        spec.sigma_kappa,
        &spec.relation,
    )?;
    let cost = learning_cost(system.as_ref())?;
    let policy = controller(system.as_ref(), spec.centres, spec.seed)?;
    let (name, centres, seed) = (spec.system.clone(), spec.centres, spec.seed);
    let fresh_policy: PolicySampler = Box::new(move |k| {
        let system = sim::by_name(&name, Variant::Paper)?;
        let policy = controller(system.as_ref(), centres, fresh_policy_seed(seed, k))?;
        Ok(policy.params())
    });
    Ok(LearningProblem {
        plant: Box::new(SimPlant::new(system, spec.seed)),
        trainer: Box::new(MethodTrainer {
            spec: model,
            options: TrainOptions {
                budget: spec.train_budget.clone(),
                sparse: spec.sparse.map(|s| s.seeded_by(spec.seed)),
                threads,
            },
        }),
        policy,
        cost: Box::new(cost),
        fresh_policy: Some(fresh_policy),
    })
}

/// The seed of the `k`-th fresh policy of a run with `seed`: a SplitMix64
/// mix, so that fresh policies differ from every run's initial policy.
fn fresh_policy_seed(seed: u64, k: u64) -> u64 {
    let mut z = seed ^ k.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

// ---------------------------------------------------------------------------
// The report.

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

// ---------------------------------------------------------------------------
// The plot.

/// Writes the SVG: (top) actual cost-to-go per iteration against the
/// predicted mean ± 2 std; (bottom) the last rollout's trajectory of
/// `state` (the first angle, else the first position of a known pair)
/// against its predicted mean ± 2 std.
pub fn write_plot(path: &Path, report: &ExperimentReport, state: usize) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (900, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let (top, bottom) = root.split_vertically(450);
    let its = &report.iterations;
    let n = its.len().max(1) as f64;
    let hi = its
        .iter()
        .map(|i| {
            i.actual_cost_to_go
                .max(i.predicted_cost_to_go + 2.0 * i.predicted_cost_to_go_std)
        })
        .chain(std::iter::once(report.random_cost_to_go))
        .fold(1e-9, f64::max)
        * 1.05;
    let lo = its
        .iter()
        .map(|i| {
            (i.predicted_cost_to_go - 2.0 * i.predicted_cost_to_go_std).min(i.actual_cost_to_go)
        })
        .fold(0.0, f64::min);
    let mut chart = ChartBuilder::on(&top)
        .caption(
            format!(
                "{} ({}): cost-to-go per iteration",
                report.system, report.method
            ),
            ("sans-serif", 20),
        )
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(0.5..n + 0.5, lo..hi)?;
    chart
        .configure_mesh()
        .x_desc("iteration")
        .y_desc("cost-to-go")
        .draw()?;
    chart
        .draw_series(LineSeries::new(
            [
                (0.5, report.random_cost_to_go),
                (n + 0.5, report.random_cost_to_go),
            ],
            BLACK.mix(0.4),
        ))?
        .label("random rollout")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.mix(0.4)));
    let pred: Vec<(f64, f64)> = its
        .iter()
        .map(|i| (i.iteration as f64, i.predicted_cost_to_go))
        .collect();
    for i in its {
        let x = i.iteration as f64;
        let (m, s) = (i.predicted_cost_to_go, i.predicted_cost_to_go_std);
        chart.draw_series(std::iter::once(PathElement::new(
            [(x, m - 2.0 * s), (x, m + 2.0 * s)],
            BLUE.mix(0.5).stroke_width(2),
        )))?;
    }
    chart
        .draw_series(LineSeries::new(pred.clone(), BLUE))?
        .label("predicted (mean ± 2 std bound)")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE));
    chart.draw_series(pred.iter().map(|&p| Circle::new(p, 4, BLUE.filled())))?;
    let act: Vec<(f64, f64)> = its
        .iter()
        .map(|i| (i.iteration as f64, i.actual_cost_to_go))
        .collect();
    chart
        .draw_series(LineSeries::new(act.clone(), RED))?
        .label("actual")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED));
    chart.draw_series(act.iter().map(|&p| Cross::new(p, 5, RED.stroke_width(2))))?;
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;

    if let Some(last) = its.last() {
        let dt = report.dt;
        let name = report
            .state_names
            .get(state)
            .cloned()
            .unwrap_or_else(|| format!("x[{state}]"));
        let actual: Vec<(f64, f64)> = last
            .actual_states
            .iter()
            .enumerate()
            .filter_map(|(t, x)| x.get(state).map(|v| (t as f64 * dt, *v)))
            .collect();
        let band: Vec<(f64, f64, f64)> = last
            .predicted_state_mean
            .iter()
            .zip(&last.predicted_state_std)
            .enumerate()
            .filter_map(|(t, (m, s))| Some((t as f64 * dt, *m.get(state)?, *s.get(state)?)))
            .collect();
        let ys = actual
            .iter()
            .map(|p| p.1)
            .chain(band.iter().flat_map(|b| [b.1 - 2.0 * b.2, b.1 + 2.0 * b.2]));
        let (ymin, ymax) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
            (a.min(y), b.max(y))
        });
        let (ymin, ymax) = if ymin.is_finite() && ymax > ymin {
            (ymin - 0.05 * (ymax - ymin), ymax + 0.05 * (ymax - ymin))
        } else {
            (-1.0, 1.0)
        };
        let tmax = band.last().map_or(1.0, |b| b.0).max(dt);
        let mut chart = ChartBuilder::on(&bottom)
            .caption(
                format!(
                    "iteration {}: {name}, rollout vs prediction",
                    last.iteration
                ),
                ("sans-serif", 20),
            )
            .margin(15)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..tmax, ymin..ymax)?;
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .y_desc(name.as_str())
            .draw()?;
        let mut poly: Vec<(f64, f64)> = band.iter().map(|b| (b.0, b.1 + 2.0 * b.2)).collect();
        poly.extend(band.iter().rev().map(|b| (b.0, b.1 - 2.0 * b.2)));
        chart
            .draw_series(std::iter::once(Polygon::new(poly, BLUE.mix(0.2))))?
            .label("predicted ± 2 std")
            .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], BLUE.mix(0.2).filled()));
        chart
            .draw_series(LineSeries::new(band.iter().map(|b| (b.0, b.1)), BLUE))?
            .label("predicted mean")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE));
        chart
            .draw_series(LineSeries::new(actual, RED))?
            .label("actual")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

/// The state whose trajectory the plot shows: the first angle, else the
/// first position of a known pair, else state 0.
pub fn plotted_state(system: &dyn System) -> usize {
    system
        .angle_states()
        .first()
        .copied()
        .or_else(|| system.position_velocity_pairs().first().map(|p| p.0))
        .unwrap_or(0)
}

// ---------------------------------------------------------------------------
// The runner.

/// A progress line for a stage event, or `None` to stay quiet (optimiser
/// evaluations are reported every 25).
pub fn progress_line(p: &Progress) -> Option<String> {
    let head = if p.iteration == 0 {
        "random".to_string()
    } else {
        format!("iteration {}/{}", p.iteration, p.iterations)
    };
    match (p.stage, p.step) {
        (Stage::RandomRollout, _) => Some(format!(
            "{head}: rollout {}/{}: actual cost-to-go {:.3}",
            p.step,
            p.of,
            p.value.unwrap_or(f64::NAN)
        )),
        (Stage::Training, 0) => Some(format!("{head}: training the dynamics model")),
        (Stage::Training, _) => None,
        (Stage::Optimising, 0) => Some(format!("{head}: optimising the policy")),
        (Stage::Optimising, k) if k == 1 || k % 25 == 0 => Some(format!(
            "{head}: optimising: evaluation {k}/{}, J = {:.4}",
            p.of,
            p.value.unwrap_or(f64::NAN)
        )),
        (Stage::Optimising, _) => None,
        (Stage::Rollout, 0) => None,
        (Stage::Rollout, _) => Some(format!(
            "{head}: rollout: actual cost-to-go {:.3}",
            p.value.unwrap_or(f64::NAN)
        )),
    }
}

/// Runs `pilcod experiment`: the loop with progress lines on stderr, a
/// summary table on stdout, the JSON report and the SVG plot if asked. With
/// `--checkpoint FILE` the loop's state is written there after the random
/// rollouts and after every iteration ([`crate::checkpoint`]), and a run
/// whose file exists resumes from it: killed at any point, the same command
/// continues from the last finished iteration and ends with the report an
/// uninterrupted run writes (wall-clock timings aside).
pub fn run(args: ExperimentArgs) -> anyhow::Result<()> {
    let system = sim::by_name(&args.spec.system, Variant::Paper)?;
    let mut problem = learning_problem_with_threads(&args.spec, args.threads)?;
    let config = args.loop_config();
    let identity = args.spec.identity();
    let resume = match &args.checkpoint {
        Some(path) => crate::checkpoint::load::<RunIdentity, ()>(path, &identity)?,
        None => None,
    };
    let earlier_s = resume.as_ref().map_or(0.0, |r| r.elapsed_s);
    if let (Some(r), Some(path)) = (&resume, &args.checkpoint) {
        eprintln!(
            "resuming from {}: {} of {} iterations done ({:.1} s spent before)",
            path.display(),
            r.state.iterations_done(),
            args.spec.iterations,
            r.elapsed_s
        );
    }
    let start = Instant::now();
    let mut stage_start = Instant::now();
    let mut save = |c: &crate::core::pilco::LoopCheckpoint| -> Result<(), CoreError> {
        let Some(path) = &args.checkpoint else {
            return Ok(());
        };
        let elapsed = earlier_s + start.elapsed().as_secs_f64();
        crate::checkpoint::save(path, &identity, elapsed, &(), c)
            .map_err(|e| CoreError::Checkpoint(format!("{e:#}")))
    };
    let report = resume_learning_loop(
        &mut problem,
        &config,
        resume.map(|r| r.state),
        &mut |p| {
            if let Some(line) = progress_line(p) {
                eprintln!("[{:7.1} s] {line}", start.elapsed().as_secs_f64());
            }
            if p.step == 0 {
                stage_start = Instant::now();
            } else if p.stage == Stage::Training {
                eprintln!(
                    "[{:7.1} s] iteration {}/{}: trained in {:.1} s",
                    start.elapsed().as_secs_f64(),
                    p.iteration,
                    p.iterations,
                    stage_start.elapsed().as_secs_f64()
                );
            }
        },
        &mut save,
        &|| false,
    )
    .context("the learning loop failed")?;
    let dto = ExperimentReport::new(&args.spec, system.as_ref(), &report);
    println!(
        "{} / {} / seed {}: random rollout cost-to-go {:.3}",
        dto.system, dto.method, dto.seed, dto.random_cost_to_go
    );
    println!("iter      n   actual  predicted ± 2 std   solved  train s  optim s");
    for i in &dto.iterations {
        println!(
            "{:4} {:6} {:8.3} {:10.3} ± {:6.3} {:>8} {:8.1} {:8.1}",
            i.iteration,
            i.training_set_size,
            i.actual_cost_to_go,
            i.predicted_cost_to_go,
            2.0 * i.predicted_cost_to_go_std,
            i.solved,
            i.train_seconds,
            i.optimise_seconds
        );
    }
    for i in &dto.iterations {
        for w in &i.warnings {
            println!("iteration {}: warning: {w}", i.iteration);
        }
    }
    if let Some(path) = &args.report {
        let json = serde_json::to_string_pretty(&dto)?;
        std::fs::write(path, json).with_context(|| format!("writing {}", path.display()))?;
        eprintln!("report written to {}", path.display());
    }
    if let Some(path) = &args.plot {
        write_plot(path, &dto, plotted_state(system.as_ref()))
            .with_context(|| format!("writing {}", path.display()))?;
        eprintln!("plot written to {}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::moments::GaussianBlock;
    use crate::core::optimize::Budget;

    fn cost_at(cost: &crate::core::cost::Cost, x: &DVector<f64>) -> f64 {
        let d = x.len();
        cost.moments(x, &DMatrix::zeros(d, d)).unwrap().mean[0]
    }

    // Reference: the parameter count of each policy class (RBF, PILCO's
    // `conGauss`: P = N·A + N·U + A·U over the A policy inputs; linear
    // `conLin`: (D + 1)·U), against the controller actually built, for
    // every system, with and without a centre count.
    #[test]
    fn policy_class_describes_the_controller() {
        for name in sim::SYSTEM_NAMES {
            let system = sim::by_name(name, Variant::Paper).unwrap();
            for centres in [None, Some(7)] {
                let p = controller(system.as_ref(), centres, 3)
                    .unwrap()
                    .params()
                    .len();
                let (d, u) = (system.state_dim(), system.action_dim());
                let a = d + system.angle_states().len();
                let want = match policy_class(system.as_ref(), centres) {
                    PolicyClass::Linear => (d + 1) * u,
                    PolicyClass::Rbf { centres: n } => n * a + n * u + a * u,
                };
                assert_eq!(p, want, "{name} {centres:?}");
            }
        }
        let cartpole = sim::by_name("cartpole", Variant::Paper).unwrap();
        assert_eq!(cartpole.policy_class(), PolicyClass::Rbf { centres: 10 });
        assert_eq!(policy_class(cartpole.as_ref(), Some(7)).kind(), "rbf");
    }

    // Reference: the systems' own true costs (`sim`), written independently.
    // The pendulum's and PILCO's unicycle's learning costs are the same
    // functions; the earlier unicycle set-up's drops the second-order
    // vertical term of the top's distance, so it agrees to O(angle²)
    // relative error for small tilts and is exactly 0 upright.
    #[test]
    fn learning_costs_match_the_true_costs() {
        let pendulum = sim::by_name("pendulum", Variant::Paper).unwrap();
        let cost = learning_cost(pendulum.as_ref()).unwrap();
        let policy = controller(pendulum.as_ref(), None, 3).unwrap();
        assert_eq!((policy.input_dim(), policy.output_dim()), (2, 1));
        for th in [0.0, 0.5, 2.0, std::f64::consts::PI, -2.5] {
            let x = DVector::from_column_slice(&[0.3, th]);
            let (a, b) = (cost_at(&cost, &x), pendulum.true_cost(&x));
            assert!((a - b).abs() < 1e-12, "θ = {th}: {a} vs {b}");
        }
        use crate::sim::unicycle::{PITCH, ROLL, XC, YAW, YC};
        let unicycle = sim::by_name("unicycle", Variant::Paper).unwrap();
        let cost = learning_cost(unicycle.as_ref()).unwrap();
        for (i, v) in [
            (ROLL, 1.2),
            (PITCH, -0.05),
            (XC, 0.3),
            (YC, -0.2),
            (YAW, 2.0),
        ] {
            let mut x = DVector::zeros(10);
            x[i] = v;
            let (a, b) = (cost_at(&cost, &x), unicycle.true_cost(&x));
            assert!(b > 1e-4, "the true cost must see the offset");
            assert!((a - b).abs() < 1e-14, "state {i} = {v}: {a} vs {b}");
        }
        let unicycle = sim::by_name("unicycle-offset", Variant::Paper).unwrap();
        let cost = learning_cost(unicycle.as_ref()).unwrap();
        let upright = DVector::zeros(10);
        assert!(cost_at(&cost, &upright).abs() < 1e-12);
        for (i, v) in [(ROLL, 0.05), (PITCH, -0.05), (XC, 0.3), (YC, -0.2)] {
            let mut x = DVector::zeros(10);
            x[i] = v;
            let (a, b) = (cost_at(&cost, &x), unicycle.true_cost(&x));
            assert!(b > 1e-4, "the true cost must see the offset");
            assert!((a - b).abs() < 0.02 * b, "state {i} = {v}: {a} vs {b}");
        }
    }

    // Reference: PILCO's `settings_unicycle.m` policy: `conCat(@conlin,
    // @gSat)` on all ten states (poli = 1:10), W = 1e-2 randn(2, 10), b = 0,
    // saturated to maxU = (10, 50) N m.
    #[test]
    fn unicycle_policy_is_pilcos_linear_policy_with_bias() {
        for name in ["unicycle", "unicycle-offset"] {
            let system = sim::by_name(name, Variant::Paper).unwrap();
            assert_eq!(policy_class(system.as_ref(), Some(5)), PolicyClass::Linear);
            let policy = controller(system.as_ref(), None, 3).unwrap();
            assert_eq!((policy.input_dim(), policy.output_dim()), (10, 2));
            let psi = policy.params();
            // [vec(W) (2 × 10, column-major); b (2)].
            assert_eq!(psi.len(), 22);
            assert_eq!((psi[20], psi[21]), (0.0, 0.0));
            let w = psi.rows(0, 20);
            let sd = (w.norm_squared() / 20.0).sqrt();
            assert!(sd > 0.005 && sd < 0.02, "W spread {sd}");
            // Every state reaches the action: the policy reads all ten.
            for i in 0..10 {
                assert!(w[2 * i].abs() + w[2 * i + 1].abs() > 0.0, "state {i}");
            }
            // Sine saturation to the bounds, bias included.
            let mut big = psi.clone();
            big[20] = 100.0;
            big[21] = -7.0;
            let mut p = policy;
            p.set_params(&big).unwrap();
            let u = p
                .moments(&DVector::zeros(10), &DMatrix::zeros(10, 10))
                .unwrap()
                .mean;
            assert!(
                u[0].abs() <= 10.0 && u[1].abs() <= 50.0 && u[1] < -40.0,
                "{u}"
            );
        }
    }

    // Reference: PILCO's `dyni = [1 2 3 4 5 6 7 8 10]` over `dyno` (every
    // learner state but the yaw φ, index 9) plus the two torques: 11 GP
    // inputs, no sin/cos features, for every method; the earlier set-up has
    // all 12. A model trained that way predicts the same at any yaw.
    #[test]
    fn unicycle_gp_input_is_pilcos_dyni() {
        use crate::core::augmented::Source;
        use crate::sim::unicycle::{PILCO_STATE_ORDER, YAW};
        for method in [Method::Standard, Method::Integral, Method::Derivative] {
            let system = sim::by_name("unicycle", Variant::Paper).unwrap();
            let st = model_spec(
                system.as_ref(),
                method,
                Kappa::Variance(1e-8),
                &Relation::Trapezoid,
            )
            .unwrap()
            .validate()
            .unwrap();
            let dyni = [1, 2, 3, 4, 5, 6, 7, 8, 10].map(|k: usize| PILCO_STATE_ORDER[k - 1]);
            let mut want: Vec<Source> = dyni.iter().map(|&i| Source::State(i)).collect();
            want.sort_by_key(|s| match s {
                Source::State(i) => *i,
                _ => usize::MAX,
            });
            want.extend([Source::Action(0), Source::Action(1)]);
            assert_eq!(st.gp_inputs, want, "{method:?}");
            assert!(!st.gp_inputs.contains(&Source::State(YAW)));
            let old = sim::by_name("unicycle-offset", Variant::Paper).unwrap();
            let st = model_spec(
                old.as_ref(),
                method,
                Kappa::Variance(1e-8),
                &Relation::Trapezoid,
            )
            .unwrap()
            .validate()
            .unwrap();
            assert_eq!(st.gp_input_dim(), 12);
        }
        let system = sim::by_name("unicycle", Variant::Paper).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut data = crate::core::data::Transitions::empty(10, 2);
        for _ in 0..4 {
            let r = sim::random_rollout(system.as_ref(), 10, &mut rng).unwrap();
            data.extend(&r.transitions().unwrap()).unwrap();
        }
        let spec = model_spec(
            system.as_ref(),
            Method::Standard,
            Kappa::Learned,
            &Relation::Trapezoid,
        )
        .unwrap();
        let opts = TrainOptions {
            budget: Budget {
                max_line_searches: 5,
                max_evaluations: 10,
                ..Budget::default()
            },
            sparse: None,
            ..TrainOptions::default()
        };
        let model = DynamicsModel::train(spec, &data, &opts).unwrap();
        assert!(
            model
                .gp()
                .outputs
                .iter()
                .all(|o| o.hyper.to_vec().len() == 11 + 2)
        );
        let mut x: Vec<f64> = data.states.row(2).iter().copied().collect();
        let u: Vec<f64> = data.actions.row(2).iter().copied().collect();
        let a = model.predict_point(&x, &u).unwrap();
        x[YAW] += 1.0;
        let b = model.predict_point(&x, &u).unwrap();
        // Only the yaw itself moves (by the 1.0 added to it).
        let mut shift = DVector::zeros(10);
        shift[YAW] = 1.0;
        assert!((&b.mean - &a.mean - shift).amax() < 1e-12);
        assert!((&b.cov - &a.cov).amax() < 1e-12);
    }

    #[test]
    fn fresh_policies_are_new_draws_of_the_initial_policy() {
        // Reference: the controller's own initialisation — a fresh policy has
        // the initial policy's parameter layout, and its draws differ from
        // the initial policy and from one another, reproducibly.
        for name in ["pendulum", "unicycle"] {
            let args = ExperimentSpec::generic(name);
            let p = learning_problem(&args).unwrap();
            let draw = p.fresh_policy.as_ref().unwrap();
            let psi0 = p.policy.params();
            let (a, b) = (draw(0).unwrap(), draw(1).unwrap());
            assert_eq!(a.len(), psi0.len());
            assert!((&a - &psi0).norm() > 1e-6 && (&a - &b).norm() > 1e-6);
            assert_eq!(draw(1).unwrap(), b);
        }
    }

    #[test]
    fn every_system_gets_a_problem_whose_cost_matches_the_true_cost() {
        // Reference: each system's own true_cost at random states (the
        // earlier unicycle set-up's learning cost is a small-angle
        // approximation: compared near upright only).
        use crate::core::moments::testing::{random_vector, rng};
        let mut r = rng(4);
        for name in [
            "pendulum",
            "pendulum-euler",
            "cartpole",
            "unicycle",
            "unicycle-offset",
        ] {
            let args = ExperimentSpec::generic(name);
            let p = learning_problem(&args).unwrap();
            let system = sim::by_name(name, Variant::Paper).unwrap();
            let d = system.state_dim();
            let scale = if name == "unicycle-offset" { 0.01 } else { 1.0 };
            for _ in 0..5 {
                let x = random_vector(&mut r, d, scale);
                let c = p.cost.moments(&x, &DMatrix::zeros(d, d)).unwrap().mean[0];
                let tol = if name == "unicycle-offset" {
                    1e-3
                } else {
                    1e-12
                };
                assert!(
                    (c - system.true_cost(&x)).abs() < tol,
                    "{name}: {c} vs {}",
                    system.true_cost(&x)
                );
            }
            // The controller acts within the bounds.
            let u = p.policy.act(&system.initial_mean()).unwrap();
            let b = system.action_bounds();
            assert!(u.iter().zip(b.iter()).all(|(u, b)| u.abs() <= *b + 1e-12));
        }
    }

    #[test]
    fn a_pendulum_run_does_not_depend_on_the_thread_count() {
        // Reference: the same run on one thread. With 2 threads the GP
        // outputs train at once, the warm and the fresh start are optimised
        // at once on two controllers, and (between starts) the moment
        // matching may split its pairs; the report (timings aside) must be
        // identical, bit for bit.
        let args = ExperimentSpec {
            iterations: 1,
            seed: 4,
            horizon: Some(20),
            centres: Some(5),
            policy_budget: Budget {
                max_line_searches: 6,
                max_evaluations: 12,
                ..Budget::default()
            },
            train_budget: Budget {
                max_line_searches: 15,
                max_evaluations: 30,
                ..Budget::default()
            },
            fresh_starts: 1,
            ..ExperimentSpec::generic("pendulum")
        };
        let run_with = |threads: usize| {
            let mut problem = learning_problem_with_threads(&args, threads).unwrap();
            let config = args.loop_config(threads);
            let mut r =
                crate::core::pilco::run_learning_loop(&mut problem, &config, &mut |_| {}, &|| {
                    false
                })
                .unwrap();
            for it in &mut r.iterations {
                it.timings = Default::default();
            }
            r
        };
        let serial = run_with(1);
        assert_eq!(serial.iterations[0].start_values.len(), 2);
        assert_eq!(run_with(2), serial);
    }

    #[test]
    fn pendulum_learning_improves_on_the_random_policy() {
        // Reference: the random rollout's actual cost-to-go. A reduced budget
        // (H = 30, two iterations, short optimisations) on the paper's
        // pendulum, seeded: the learnt policy's actual cost-to-go must beat
        // the random policy's by a margin, and the run must write its report
        // and plot.
        let dir = tempfile::tempdir().unwrap();
        let spec = ExperimentSpec {
            iterations: 2,
            seed: 3,
            horizon: Some(30),
            centres: Some(10),
            policy_budget: Budget {
                max_line_searches: 25,
                max_evaluations: 50,
                ..Budget::default()
            },
            train_budget: Budget {
                max_line_searches: 40,
                max_evaluations: 80,
                ..Budget::default()
            },
            ..ExperimentSpec::generic("pendulum")
        };
        let args = ExperimentArgs {
            report: Some(dir.path().join("r.json")),
            plot: Some(dir.path().join("p.svg")),
            ..ExperimentArgs::new(spec)
        };
        let t = Instant::now();
        let mut problem = learning_problem(&args.spec).unwrap();
        let report = crate::core::pilco::run_learning_loop(
            &mut problem,
            &args.loop_config(),
            &mut |_| {},
            &|| false,
        )
        .unwrap();
        eprintln!("pendulum learning test: {:.1} s", t.elapsed().as_secs_f64());
        let random = report.random_cost_to_go();
        let best = report
            .iterations
            .iter()
            .map(|i| i.actual_cost_to_go)
            .fold(f64::INFINITY, f64::min);
        for i in &report.iterations {
            eprintln!(
                "iteration {}: actual {:.3}, predicted {:.3} ± {:.3}, J0 {:.3}, evals {}",
                i.iteration,
                i.actual_cost_to_go,
                i.predicted_cost_to_go,
                i.predicted_cost_to_go_std,
                i.optimisation.initial_value,
                i.optimisation.evaluations
            );
        }
        assert!(best < random - 1.0, "best {best} vs random {random}");
        run(args.clone()).unwrap();
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join("r.json")).unwrap())
                .unwrap();
        assert_eq!(json["iterations"].as_array().unwrap().len(), 2);
        let svg = std::fs::read_to_string(dir.path().join("p.svg")).unwrap();
        assert!(svg.contains("<svg") && svg.contains("cost-to-go"));
    }
}
